"""The splatter backends: `--splat-backend torch|gsplat`, one signature (splat.rasterize's), one RasterOutput.

- `torch` (the default): splat.rasterize, the readable pure-torch splatter, on whatever device its inputs are.
- `gsplat`: nerfstudio's gsplat (>= 1.5, CUDA kernels; `pip install legau_min[gsplat]`), whose conventions
  splat.py follows: pixel centres at i + 0.5, w-first quaternions, linear scales, eps2d 0.3 px^2,
  the 3.33-sigma boxes, alpha < 1/255 skipped, the 1e-4 transmittance stop, premultiplied colours plus
  T * background, expected depth. So both give the same images and gradients within float tolerance
  (tests/test_devices.py checks it on a GPU); gsplat is what the paper preset needs on a GPU (K = 131,072
  Gaussians at 518 px is far beyond a pure-torch pair list).

gsplat compiles its CUDA code on first use (minutes) and has no CPU path: asking for it without CUDA, or
without the package, is a clear error (errors.BadInput).
"""

from __future__ import annotations

import torch

from .errors import BadInput

BACKENDS = ("torch", "gsplat")


def rasterize_torch(means, quats, scales, opacities, colors, viewmat, K, width, height, **kw):
    """splat.rasterize on the inputs' device.

    splat.py creates its index tensors (torch.arange, zeros, full) without a device argument, i.e. on the
    default device; torch's device context makes that default the Gaussians' device, so the same code runs on a
    GPU. On a CPU the call is splat.rasterize itself.
    """
    from .splat import rasterize

    if means.device.type == "cpu":
        return rasterize(means, quats, scales, opacities, colors, viewmat, K, width, height, **kw)
    with torch.device(means.device):
        return rasterize(means, quats, scales, opacities, colors, viewmat, K, width, height, **kw)


def gsplat_status() -> str | None:
    """None when the gsplat backend can run here, else why not (the message of the error)."""
    if not torch.cuda.is_available():
        return (
            "--splat-backend gsplat needs CUDA (gsplat has no CPU path) and CUDA is not available here; "
            "use --splat-backend torch"
        )
    try:
        import gsplat  # noqa: F401
    except ImportError as e:
        return (
            f"--splat-backend gsplat: the gsplat package is not installed ({e}); `pip install legau_min[gsplat]` "
            "(it compiles its CUDA kernels on first use) or use --splat-backend torch"
        )
    return None


def check_backend(backend: str, device: torch.device | None = None) -> None:
    """A clear error (BadInput) for an unknown backend, or gsplat where it cannot run."""
    if backend not in BACKENDS:
        raise BadInput(f"--splat-backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if backend == "gsplat":
        why = gsplat_status()
        if why is not None:
            raise BadInput(why)
        if device is not None and device.type != "cuda":
            raise BadInput(f"--splat-backend gsplat runs on CUDA only; the device is {device}: use --device cuda")


def rasterizer(backend: str = "torch"):
    """The rasterize function of `backend`, with splat.rasterize's signature and RasterOutput."""
    check_backend(backend)
    return rasterize_torch if backend == "torch" else rasterize_gsplat


def rasterize_gsplat(
    means, quats, scales, opacities, colors, viewmat, K, width, height, *,
    background=None, near_plane=0.01, eps2d=0.3, antialiased=False, tile_size=16,
):  # fmt: skip
    """splat.rasterize's inputs and outputs, rendered by gsplat.rasterization (CUDA).

    Shapes as in splat.rasterize: unbatched means (N, 3) ... colors (N, C), viewmat (4, 4), K (3, 3); or batched
    with a leading B on every Gaussian input and viewmat (B, 4, 4) or (4, 4), K (B, 3, 3) or (3, 3). gsplat 1.5
    takes leading batch dimensions [..., N, 3] with cameras [..., C, 4, 4]: render b is batch b with one camera.
    render_mode "RGB+ED" gives the colour channels and the expected depth; packed=False gives dense radii and
    means2d per Gaussian.
    """
    from gsplat import rasterization

    from .splat import RasterOutput

    batched = means.ndim == 3
    if not batched:
        means, quats, scales, opacities, colors = (x[None] for x in (means, quats, scales, opacities, colors))
    Bn, C = means.shape[0], colors.shape[-1]
    viewmat = torch.as_tensor(viewmat, dtype=means.dtype, device=means.device).expand(Bn, 4, 4)
    K = torch.as_tensor(K, dtype=means.dtype, device=means.device).expand(Bn, 3, 3)
    bg = None
    if background is not None:
        # (B, 1 camera, C); gsplat itself appends a zero background for the depth channel of "RGB+ED"
        bg = torch.as_tensor(background, dtype=means.dtype, device=means.device).expand(Bn, C)[:, None].contiguous()
    img, alpha, meta = rasterization(
        means, quats, scales, opacities, colors, viewmat[:, None].contiguous(), K[:, None].contiguous(),
        width, height, near_plane=near_plane, eps2d=eps2d, tile_size=tile_size, backgrounds=bg,
        render_mode="RGB+ED", packed=False, rasterize_mode="antialiased" if antialiased else "classic",
    )  # fmt: skip
    img, alpha = img[:, 0], alpha[:, 0, ..., 0]  # (B, H, W, C + 1), (B, H, W)
    depth = img[..., C]
    radii = meta["radii"][:, 0]
    if radii.shape[-1] != 2:  # gsplat < 1.5 gives one radius per Gaussian
        radii = radii[..., None].expand(*radii.shape, 2)
    out = RasterOutput(img[..., :C], alpha, depth, depth * alpha, radii.int(), meta["means2d"][:, 0])
    return out if batched else RasterOutput(*(x[0] for x in out))
