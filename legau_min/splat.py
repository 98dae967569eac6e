"""A readable, differentiable, pure-torch Gaussian splatter for colour, depth, alpha and feature maps.

References: Kerbl et al. 2023, "3D Gaussian Splatting for Real-Time Radiance Field Rendering"; Zwicker et
al. 2001, "EWA Splatting" (the projection); gsplat 1.5.3 (its math and constants; its
`_torch_impl.py` for the idea of a readable path beside a fast one).

What one call does, for each render:

1. Each Gaussian's 3D covariance Sigma = R S S^T R^T (R from the quaternion, normalised here, S = diag(scales)).
2. EWA projection: Sigma' = J W Sigma W^T J^T, with W the camera rotation and J the perspective Jacobian at the
   centre, whose x/z and y/z are clamped to the view frustum widened by 30% (gsplat's `1.3 tan(fov)` clamp,
   asymmetric when the principal point is off-centre); the 2D mean itself is not clamped. Then + eps2d on the
   2D covariance diagonal (a 0.3 px^2 low-pass), optionally the antialiasing compensation
   opacity * sqrt(det / det_blurred), and per-axis radii ceil(3.33 sigma).
3. Culling: a Gaussian is dropped (radii 0) when its depth is not beyond `near_plane` or its 3.33-sigma box
   misses the image.
4. Which Gaussian covers which pixel, front to back (depth = camera z of the centre), with
   alpha = min(0.999, o exp(-0.5 d^T Sigma'^-1 d)) at the pixel centre (i + 0.5, j + 0.5); pairs with
   alpha < 1/255 are skipped, and a pixel stops before the Gaussian that would bring its transmittance T
   to 1e-4 or below.
5. Compositing: weight w = alpha T; colour = sum(w c) + T_final * background (colours are
   premultiplied), alpha = sum(w) = 1 - T_final, depth_accum = sum(w z), depth = depth_accum / max(alpha,
   1e-10) (gsplat's "expected depth" ED).

Feature channels. `colors` may be RGB, feature channels, or both concatenated (C = 3 + 16 is what
training uses): every channel is composited with the same weights w, and `background` (C,) is added to
every channel exactly as given, so callers pass zeros for feature channels. As in gsplat (and unlike
Feature 3DGS, which stops the feature gradient at opacity and geometry), every channel back-propagates
into alpha, i.e. into means, scales, quaternions and opacities. LEGAU supervises the feature map to shape
the field, so we keep gsplat's choice; a caller that wants Feature 3DGS's behaviour renders the features in
a second call with detached geometry (losses.features_geometry).

This file, in reading order: the constants, the input checks, steps 1-3 (`covariance_3d`,
`project_gaussians`), then steps 4-5 twice:
- `rasterize_tiles`, the readable reference: gsplat's algorithm literally. Gaussians are listed per
  `tile_size` tile their box touches, sorted by (tile, depth), and every tile is evaluated densely as a
  (Gaussians in the tile, pixels in the tile) array with a cumulative product for the transmittance.
  Slow (a Python loop over tiles); its memory grows as (tile, Gaussian) pairs x tile pixels.
- `rasterize`, the public entry used everywhere else: the same checks and projection, then the fast path
  of splat_fast.py (only the pairs inside each Gaussian's alpha >= 1/255 ellipse, listed per row; sparse
  compositing with hand-written backward passes). The image does not depend on `tile_size` (a pair outside
  a Gaussian's ellipse has alpha < 1/255 and is skipped in either scheme), so it accepts it and ignores it.
tests/test_splat.py checks both against an independent brute-force renderer, and each against the other,
values and gradients. `.ply` files are in ply.py (re-exported here), the benchmark in splat_bench.py.

Defined behaviour for degenerate input (no NaN in outputs or gradients):
- a zero quaternion is the identity rotation (and gets zero gradient);
- zero scales give a point: its 2D covariance is eps2d I (a 0.3 px^2 blob, as in gsplat); with
  `antialiased=True` its compensation sqrt(det / det_blurred) is clamped to >= 1e-3, so it is invisible;
- a Gaussian at or behind the near plane, or whose box misses the image, draws nothing, has radii (0, 0),
  means2d (0, 0) if behind the near plane, and gets zero gradient.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch

from .geometry import check_intrinsics
from .ply import load_ply, save_ply  # noqa: F401 (re-exported: splat.save_ply / splat.load_ply keep working)
from .splat_fast import Thresholds, composite, pair_counts
from .splat_fast import _ellipse_runs as _fast_ellipse_runs

# --- constants (gsplat 1.5.3) ----------------------------------------------------------

ALPHA_MIN = 1.0 / 255.0  # a pair whose alpha is below this is skipped
ALPHA_MAX = 0.999  # alpha is clamped here so that 1 - alpha (and log(1 - alpha)) stays finite
T_MIN = 1e-4  # a pixel stops before the Gaussian that would bring its transmittance to <= T_MIN
SIGMA_EXTENT = 3.33  # box half-side in standard deviations: beyond it alpha < 1/255 even at opacity 1
FOV_CLAMP = 0.3  # the Jacobian's x/z, y/z are clamped to the frustum widened by 0.3 tan(half fov)
COMPENSATION_MIN_RATIO = 1e-6  # det / det_blurred is clamped here before its square root (finite gradient)
DEPTH_SLABS = 4  # the fast path lists pairs slab by slab (depth quantiles), skipping pixels already opaque


def thresholds() -> Thresholds:
    """The fast path's constants, read now (so that setting splat.DEPTH_SLABS, as a test does, takes effect)."""
    return Thresholds(ALPHA_MIN, ALPHA_MAX, T_MIN, DEPTH_SLABS)


def drop_transparent(opacities: torch.Tensor, *attrs: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """The Gaussians that can show, before a splat: the same image for less work (3DGS prunes them too).

    opacities (B, K) and any per-Gaussian attributes (B, K, ...) -> the same tensors cut to (B, K', ...), where
    K' is the largest count, over the batch, of Gaussians with opacity >= ALPHA_MIN, each row keeping its K' most
    opaque. A Gaussian below ALPHA_MIN has alpha < ALPHA_MIN at every pixel (alpha <= opacity), so the rasterizer
    skips it everywhere: the image and every gradient are unchanged (tested), and a field whose 3D term has made
    most of its grid transparent splats only its surface.
    """
    n = max(1, int((opacities.detach() >= ALPHA_MIN).sum(1).max()))
    if n >= opacities.shape[1]:
        return (opacities, *attrs)
    idx = opacities.detach().topk(n, dim=1, sorted=False).indices  # (B, K')
    take = lambda x: x.gather(1, idx.view(*idx.shape, *(1,) * (x.ndim - 2)).expand(-1, -1, *x.shape[2:]))  # noqa: E731
    return tuple(take(x) for x in (opacities, *attrs))


class RasterOutput(NamedTuple):
    """What `rasterize` returns; batched calls add a leading (B,) to every field."""

    color: torch.Tensor  # (H, W, C) premultiplied colour/features + T_final * background
    alpha: torch.Tensor  # (H, W) 1 - T_final = sum of the weights
    depth: torch.Tensor  # (H, W) expected depth sum(w z) / max(sum(w), 1e-10); 0 where nothing is drawn
    depth_accum: torch.Tensor  # (H, W) sum(w z), biased toward 0 at edges
    radii: torch.Tensor  # (N, 2) int32 box half-sides in pixels (x, y); (0, 0) for culled Gaussians
    means2d: torch.Tensor  # (N, 2) projected centres in pixels (u, v); (0, 0) behind the near plane


# --- input checks -----------------------------------------------------------------------------------------


def _as_tensor(x, like: torch.Tensor, name: str) -> torch.Tensor:
    if not isinstance(x, torch.Tensor):
        x = torch.as_tensor(np.asarray(x))
    if not x.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got dtype {x.dtype}")
    return x.to(device=like.device, dtype=like.dtype)


def _check_inputs(means, quats, scales, opacities, colors, viewmat, K, width, height, background, near_plane,
                  eps2d, tile_size):  # fmt: skip
    """Raise a ValueError naming the problem (and the fix) for any malformed input.

    Returns (B or None, C, viewmat, K, background) with the cameras and background as tensors of means' dtype;
    in a batch, viewmat (4, 4) and K (3, 3) are shared by every render.
    """
    if not isinstance(means, torch.Tensor) or means.ndim not in (2, 3) or means.shape[-1] != 3:
        raise ValueError(
            f"means must be a (N, 3) tensor, or (B, N, 3) for a batch, got "
            f"{tuple(means.shape) if isinstance(means, torch.Tensor) else type(means).__name__}"
        )
    if not means.is_floating_point():
        raise ValueError(f"means must be a floating-point tensor, got dtype {means.dtype}")
    lead = tuple(means.shape[:-1])  # (N,) or (B, N)
    batched = means.ndim == 3
    expect = {"quats": (quats, 4), "scales": (scales, 3), "colors": (colors, None)}
    for name, (x, last) in expect.items():
        if not isinstance(x, torch.Tensor) or x.ndim != len(lead) + 1 or tuple(x.shape[:-1]) != lead:
            got = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
            raise ValueError(f"{name} must have shape {lead + ('C' if last is None else last,)}, got {got}")
        if last is not None and x.shape[-1] != last:
            raise ValueError(f"{name} must have shape {lead + (last,)}, got {tuple(x.shape)}")
    if colors.shape[-1] < 1:
        raise ValueError("colors needs at least one channel: shape (N, C) with C >= 1")
    if not isinstance(opacities, torch.Tensor) or tuple(opacities.shape) != lead:
        got = tuple(opacities.shape) if isinstance(opacities, torch.Tensor) else type(opacities).__name__
        raise ValueError(f"opacities must have shape {lead} (one value per Gaussian, in [0, 1]), got {got}")
    for name, x in (("quats", quats), ("scales", scales), ("opacities", opacities), ("colors", colors)):
        if x.dtype != means.dtype:
            raise ValueError(f"{name} has dtype {x.dtype} but means has {means.dtype}; use one dtype for all")
    viewmat, K = _as_tensor(viewmat, means, "viewmat"), _as_tensor(K, means, "K")
    vshape = ((lead[0], 4, 4), (4, 4)) if batched else ((4, 4),)
    if tuple(viewmat.shape) not in vshape:
        raise ValueError(f"viewmat must have shape {' or '.join(map(str, vshape))} (world-to-camera), got "
                         f"{tuple(viewmat.shape)}")  # fmt: skip
    kshape = ((lead[0], 3, 3), (3, 3)) if batched else ((3, 3),)
    if tuple(K.shape) not in kshape:
        raise ValueError(f"K must have shape {' or '.join(map(str, kshape))} (pixels), got {tuple(K.shape)}")
    check_intrinsics(K)
    for name, v in (("width", width), ("height", height), ("tile_size", tile_size)):
        if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
    if not (isinstance(eps2d, (int, float)) and math.isfinite(eps2d) and eps2d >= 0):
        raise ValueError(f"eps2d must be a finite number >= 0 (px^2; gsplat uses 0.3), got {eps2d!r}")
    if not (isinstance(near_plane, (int, float)) and math.isfinite(near_plane)):
        raise ValueError(f"near_plane must be a finite number (camera z, metres), got {near_plane!r}")
    C = colors.shape[-1]
    if background is not None:
        background = _as_tensor(background, means, "background")
        bshape = tuple(background.shape)
        if not (bshape == (C,) or (batched and bshape == (lead[0], C))):
            raise ValueError(
                f"background must have shape ({C},) (one value per channel{', or (B, C)' if batched else ''}), "
                f"got {bshape}; pass zeros for feature channels"
            )
    named = dict(means=means, quats=quats, scales=scales, opacities=opacities, colors=colors)
    named.update(viewmat=viewmat, K=K)
    if background is not None:
        named["background"] = background
    for name, x in named.items():
        if not torch.isfinite(x).all():
            raise ValueError(f"{name} contains NaN or inf; every input must be finite")
    if (scales < 0).any():
        raise ValueError("scales must be >= 0 (linear standard deviations): pass exp(log_scales)")
    if ((opacities < 0) | (opacities > 1)).any():
        raise ValueError("opacities must lie in [0, 1]: pass sigmoid(logits)")
    return (lead[0] if batched else None), C, viewmat, K, background


# --- step 1-3: covariance, projection, culling ------------------------------------------------------------


class Projection(NamedTuple):
    """Per-Gaussian screen-space quantities, (B, N, ...) for B renders of N Gaussians."""

    means2d: torch.Tensor  # (B, N, 2) pixels; (0, 0) behind the near plane
    conics: torch.Tensor  # (B, N, 3) the inverse 2D covariance (a, b, c) = [[a, b], [b, c]]
    depths: torch.Tensor  # (B, N) camera z of the centre
    opacities: torch.Tensor  # (B, N) opacity, times the antialiasing compensation if asked
    cov2d: torch.Tensor  # (B, N, 3) the blurred 2D covariance (Sxx, Sxy, Syy), eps2d included
    radii: torch.Tensor  # (B, N, 2) int32 box half-sides (x, y) in pixels; 0 for culled Gaussians


def _rotation(quats: torch.Tensor) -> torch.Tensor:
    """(..., 4) w-first quaternions, any norm -> (..., 3, 3) rotation matrices.

    The quaternion is normalised here, with the gradient through the normalisation; a zero quaternion
    (0/0) is taken as the identity and gets zero gradient.
    """
    n = quats.norm(dim=-1)
    zero = n < 1e-12
    q = torch.where(zero[..., None], 0, quats / torch.where(zero, torch.ones_like(n), n)[..., None])
    w, x, y, z = q.unbind(-1)
    w = torch.where(zero, torch.ones_like(w), w)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return torch.stack([torch.stack(r, -1) for r in rows], -2)


def covariance_3d(quats: torch.Tensor, scales: torch.Tensor) -> torch.Tensor:
    """(..., 4) w-first quaternions (any norm; zero means identity) and (..., 3) scales -> (..., 3, 3) R S S^T R^T.

    The anisotropic covariance Sigma_k of the paper's sec. 3.3 (3DGS, Kerbl et al. 2023, eq. 6), from q_k, sigma_k."""
    M = _rotation(quats) * scales[..., None, :]  # R S: column k of R times scale k
    return M @ M.transpose(-1, -2)


def project_gaussians(
    means: torch.Tensor,
    quats: torch.Tensor,
    scales: torch.Tensor,
    opacities: torch.Tensor,
    viewmat: torch.Tensor,
    K: torch.Tensor,
    width: int,
    height: int,
    near_plane: float = 0.01,
    eps2d: float = 0.3,
    antialiased: bool = False,
) -> Projection:
    """EWA projection of B x N Gaussians (gsplat's `fully_fused_projection`, pinhole camera).

    means (B, N, 3), quats (B, N, 4), scales (B, N, 3), opacities (B, N), viewmat (B, 4, 4), K (B, 3, 3).
    The 2D covariance is Sigma' = J W Sigma W^T J^T + eps2d I (EWA splatting, Zwicker et al. 2001; 3DGS, Kerbl et al. 2023, eq. 5).
    """
    W, tv = viewmat[:, None, :3, :3], viewmat[:, None, :3, 3]  # (B, 1, 3, 3), (B, 1, 3): shared by the N
    x, y, z = ((W @ means[..., None])[..., 0] + tv).unbind(-1)  # camera frame, (B, N) each
    fx, fy = K[:, 0, 0, None], K[:, 1, 1, None]  # (B, 1) so they broadcast over N
    cx, cy = K[:, 0, 2, None], K[:, 1, 2, None]
    in_front = z > near_plane
    zs = torch.where(in_front, z, torch.ones_like(z))  # culled Gaussians must not divide by ~0 (NaN grads)

    # The perspective Jacobian J = [[fx/z, 0, -fx (x/z)/z], [0, fy/z, -fy (y/z)/z]], at x/z, y/z clamped to
    # the frustum widened by 30% (gsplat's clamp): a Gaussian far outside the view would otherwise be
    # smeared into a huge ellipse across the image.
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    xz = torch.minimum(torch.maximum(x / zs, -(cx / fx + FOV_CLAMP * tan_x)), (width - cx) / fx + FOV_CLAMP * tan_x)
    yz = torch.minimum(torch.maximum(y / zs, -(cy / fy + FOV_CLAMP * tan_y)), (height - cy) / fy + FOV_CLAMP * tan_y)
    zero = torch.zeros_like(zs)
    J = torch.stack([torch.stack([fx / zs, zero, -fx * xz / zs], -1),
                     torch.stack([zero, fy / zs, -fy * yz / zs], -1)], -2)  # fmt: skip
    JW = J @ W  # (B, N, 2, 3)
    cov = JW @ covariance_3d(quats, scales) @ JW.transpose(-1, -2)  # (B, N, 2, 2) = J W Sigma W^T J^T
    a, b, c = cov[..., 0, 0], cov[..., 0, 1], cov[..., 1, 1]
    det_orig = a * c - b * b
    a, c = a + eps2d, c + eps2d  # the low-pass: every Gaussian covers at least ~a pixel
    det = a * c - b * b
    valid = in_front & (det > 0)
    det = torch.where(valid, det, torch.ones_like(det))
    conics = torch.stack([c / det, -b / det, a / det], -1)
    if antialiased:
        # Blurring widened the Gaussian; scale its opacity so its integral is unchanged. Clamping the ratio
        # keeps sqrt's gradient finite at zero scale (a point then gets opacity <= 1e-3 and is not drawn).
        ratio = (det_orig / det).clamp(min=COMPENSATION_MIN_RATIO)
        opacities = opacities * ratio.sqrt()
    means2d = torch.stack([fx * x / zs + cx, fy * y / zs + cy], -1)
    means2d = torch.where(in_front[..., None], means2d, torch.zeros_like(means2d))

    with torch.no_grad():
        radii = torch.ceil(SIGMA_EXTENT * torch.stack([a, c], -1).clamp(min=0).sqrt())
        u, v = means2d.unbind(-1)
        rx, ry = radii.unbind(-1)
        on_screen = (u + rx > 0) & (u - rx < width) & (v + ry > 0) & (v - ry < height)
        radii = torch.where((valid & on_screen)[..., None], radii, torch.zeros_like(radii)).to(torch.int32)
    return Projection(means2d, conics, z, opacities, torch.stack([a, b, c], -1), radii)


# --- the readable reference: gsplat's tiles, literally ----------------------------------------------------


def _alpha(means2d, conics, opacities, px, py):
    """alpha = min(0.999, o exp(-sigma)) at pixel centres (px, py) (broadcasting); also returns sigma.

    sigma = 0.5 d^T Sigma^-1 d with d = mean - pixel centre; sigma < 0 only from rounding (then skipped).
    """
    dx = means2d[..., 0] - px
    dy = means2d[..., 1] - py
    sigma = 0.5 * (conics[..., 0] * dx * dx + conics[..., 2] * dy * dy) + conics[..., 1] * dx * dy
    alpha = (opacities * torch.exp(-sigma)).clamp(max=ALPHA_MAX)
    return alpha, sigma


def _tile_ranges(means2d, radii, width, height, tile_size):
    """Tiles [tx0, tx1) x [ty0, ty1) touched by each Gaussian's box (gsplat's `isect_tiles`), (..., 4) int64."""
    tiles_x, tiles_y = math.ceil(width / tile_size), math.ceil(height / tile_size)
    r = radii.to(means2d.dtype)
    lo = torch.floor((means2d - r) / tile_size)
    hi = torch.ceil((means2d + r) / tile_size)
    tx0, ty0 = lo[..., 0].clamp(0, tiles_x), lo[..., 1].clamp(0, tiles_y)
    tx1, ty1 = hi[..., 0].clamp(0, tiles_x), hi[..., 1].clamp(0, tiles_y)
    culled = (radii == 0).all(-1)
    tx1 = torch.where(culled, tx0, tx1)  # an empty range for culled Gaussians
    return torch.stack([tx0, tx1, ty0, ty1], -1).long()


def _render_tiles_one(proj: Projection, feats, width, height, tile_size):
    """One render (proj fields without the batch axis); returns (H*W, F) sums of w * feats and T_final."""
    tiles_x, tiles_y = math.ceil(width / tile_size), math.ceil(height / tile_size)
    ranges = _tile_ranges(proj.means2d.detach(), proj.radii, width, height, tile_size)
    # Intersections: one (tile, Gaussian) pair per touched tile, sorted by (tile id, depth).
    tile_ids, gauss_ids = [], []
    for g in range(len(ranges)):
        tx0, tx1, ty0, ty1 = ranges[g].tolist()
        for ty in range(ty0, ty1):
            for tx in range(tx0, tx1):
                tile_ids.append(ty * tiles_x + tx)
                gauss_ids.append(g)
    tile_ids = torch.tensor(tile_ids, dtype=torch.long)
    gauss_ids = torch.tensor(gauss_ids, dtype=torch.long)
    depth_rank = torch.argsort(torch.argsort(proj.depths.detach()))
    order = torch.argsort(tile_ids * (len(ranges) + 1) + depth_rank[gauss_ids])
    tile_ids, gauss_ids = tile_ids[order], gauss_ids[order]

    out = torch.zeros(height * width, feats.shape[-1], dtype=feats.dtype)
    T_final = torch.ones(height * width, dtype=feats.dtype)
    out_rows, T_rows = [], []
    for tile in range(tiles_x * tiles_y):
        ty, tx = divmod(tile, tiles_x)
        cols = torch.arange(tx * tile_size, min((tx + 1) * tile_size, width))
        rows = torch.arange(ty * tile_size, min((ty + 1) * tile_size, height))
        py, px = torch.meshgrid(rows, cols, indexing="ij")
        pix = (py * width + px).reshape(-1)  # the tile's pixels
        g = gauss_ids[tile_ids == tile]  # its Gaussians, front to back
        if len(g) == 0:
            continue
        # (Gaussians, pixels) alphas; skipped pairs become alpha 0 (they do not change T).
        alpha, sigma = _alpha(
            proj.means2d[g, None],
            proj.conics[g, None],
            proj.opacities[g, None],
            px.reshape(-1) + 0.5,
            py.reshape(-1) + 0.5,
        )
        alpha = torch.where((sigma >= 0) & (alpha >= ALPHA_MIN), alpha, torch.zeros_like(alpha))
        T_incl = torch.cumprod(1 - alpha, 0)  # transmittance after each Gaussian
        keep = T_incl > T_MIN  # the stop: a prefix of each pixel's list (T only decreases)
        alpha = alpha * keep
        T_excl = torch.cat([torch.ones_like(T_incl[:1]), torch.cumprod(1 - alpha, 0)[:-1]], 0)
        w = alpha * T_excl  # (Gaussians, pixels)
        out_rows.append((pix, w.transpose(0, 1) @ feats[g]))
        T_rows.append((pix, torch.prod(1 - alpha, 0)))
    for pix, v in out_rows:
        out = out.index_copy(0, pix, v)
    for pix, v in T_rows:
        T_final = T_final.index_copy(0, pix, v)
    return out, T_final


def rasterize_tiles(
    means, quats, scales, opacities, colors, viewmat, K, width, height, *,
    background=None, near_plane=0.01, eps2d=0.3, antialiased=False, tile_size=16,
) -> RasterOutput:  # fmt: skip
    """The readable reference renderer (gsplat's tiled algorithm, a Python loop over tiles).

    Same arguments and result as `rasterize`; slow (it exists to be read and to test the fast path).
    """
    B, C, viewmat, K, background = _check_inputs(
        means, quats, scales, opacities, colors, viewmat, K, width, height, background, near_plane, eps2d, tile_size
    )
    b_means, b_quats, b_scales, b_opac, b_colors, b_view, b_K, b_bg = _batch(
        means, quats, scales, opacities, colors, viewmat, K, background, B
    )
    proj = project_gaussians(
        b_means, b_quats, b_scales, b_opac, b_view, b_K, width, height, near_plane, eps2d, antialiased
    )
    results = []
    for b in range(b_means.shape[0]):
        one = Projection(*(f[b] for f in proj))
        feats = torch.cat([b_colors[b], one.depths[:, None], torch.ones_like(one.depths[:, None])], -1)
        out, T_final = _render_tiles_one(one, feats, width, height, tile_size)
        results.append(_finish(out[None], T_final[None], b_bg[b : b + 1], C, width, height))
    color, alpha, depth, depth_accum = (torch.cat(x, 0) for x in zip(*results))
    return _unbatch(RasterOutput(color, alpha, depth, depth_accum, proj.radii, proj.means2d), B)


def _batch(means, quats, scales, opacities, colors, viewmat, K, background, B):
    """Give every input a leading batch axis (B = None: unbatched -> a batch of one)."""
    C = colors.shape[-1]
    if B is None:
        means, quats, scales, opacities, colors = (x[None] for x in (means, quats, scales, opacities, colors))
    Bn = means.shape[0]
    viewmat = viewmat.expand(Bn, 4, 4)
    K = K.expand(Bn, 3, 3)
    if background is None:
        background = torch.zeros(C, dtype=means.dtype, device=means.device)
    background = background.expand(Bn, C)
    return means, quats, scales, opacities, colors, viewmat, K, background


def _finish(out, T_final, background, C, width, height):
    """Per-pixel sums (B, H*W, C + 2) of w * [colour, z, 1] -> color, alpha, depth, depth_accum images."""
    Bn = out.shape[0]
    color = out[..., :C] + T_final[..., None] * background[:, None, :]
    depth_accum = out[..., C]
    alpha = 1 - T_final
    depth = depth_accum / alpha.clamp(min=1e-10)
    shape = (Bn, height, width)
    return color.reshape(*shape, C), alpha.reshape(shape), depth.reshape(shape), depth_accum.reshape(shape)


def _unbatch(out: RasterOutput, B) -> RasterOutput:
    return out if B is not None else RasterOutput(*(x[0] for x in out))


def rasterize(
    means, quats, scales, opacities, colors, viewmat, K, width, height, *,
    background=None, near_plane=0.01, eps2d=0.3, antialiased=False, tile_size=16, reference=False,
) -> RasterOutput:  # fmt: skip
    """Render N 3D Gaussians into one image, or B sets of Gaussians into B images in one call.

    Paper, sec. 3.6 "Gaussians Decoder", eq. 4: (I~_i, D~_i, F~_i) = Render(G~, T_i), the features composited
    with the colours' weights; sec. 3.3 "Preliminary: Feature 3D Gaussians": G_k = (mu_k, Sigma_k, alpha_k,
    c_k, f_k). Here `colors` carries c_k and f_k together, and D~ is the expected depth (RasterOutput.depth).

    means (N, 3) world; quats (N, 4) w-first, any norm; scales (N, 3) linear, >= 0; opacities (N,) in [0, 1];
    colors (N, C), any C >= 1 (RGB, features, or both); viewmat (4, 4) world-to-camera, OpenCV axes; K (3, 3)
    pixels; width, height in pixels. Batched: a leading B on every Gaussian input, viewmat (B, 4, 4) or one
    (4, 4) for all, K (B, 3, 3) or one (3, 3) (`.expand` renders one set of Gaussians from several views
    without copies).
    background: (C,) (or (B, C)) added as T_final * background to every channel; None means zeros.
    near_plane: Gaussians whose centre has camera z <= near_plane are dropped. eps2d: px^2 added to the 2D
    covariance diagonal. antialiased: multiply opacity by sqrt(det / det_blurred) (gsplat's "antialiased"
    mode). reference: run the readable tiled renderer (`rasterize_tiles`, a Python loop over tiles: the code to
    read, slow) instead of the fast path; both give the same image and gradients (tests/test_splat.py).
    tile_size: the tile side of that reference path (gsplat's 16); the fast path has no tiles (it lists the
    (Gaussian, pixel) pairs per ellipse row), so there the value is only checked.
    Returns a `RasterOutput`: color (H, W, C) the premultiplied composited colours (plus T_final x background),
    alpha (H, W) = 1 - T_final, the summed weights; depth (H, W) the expected depth sum(w z) / sum(w), 0 where
    nothing is drawn; depth_accum (H, W) sum(w z); radii (N, 2) int32 and means2d (N, 2), the projected boxes
    and centres. Inside, the fast path composites [colour, depth, 1] as C + 2 channels in one pass with a
    hand-written backward (splat_fast.py): the channel of ones accumulates alpha.
    """
    if reference:
        return rasterize_tiles(means, quats, scales, opacities, colors, viewmat, K, width, height,
                               background=background, near_plane=near_plane, eps2d=eps2d, antialiased=antialiased,
                               tile_size=tile_size)  # fmt: skip
    B, C, viewmat, K, background = _check_inputs(
        means, quats, scales, opacities, colors, viewmat, K, width, height, background, near_plane, eps2d, tile_size
    )
    means, quats, scales, opacities, colors, viewmat, K, background = _batch(
        means, quats, scales, opacities, colors, viewmat, K, background, B
    )
    proj = project_gaussians(means, quats, scales, opacities, viewmat, K, width, height, near_plane, eps2d, antialiased)
    out = composite(proj, colors, width, height, thresholds())  # steps 4-5: splat_fast.py
    result = _finish(out, 1 - out[..., C + 1], background, C, width, height)
    return _unbatch(RasterOutput(*result, proj.radii, proj.means2d), B)


# --- a look inside the fast path (notebook 03 and the benchmark count its pairs) ----------------------------


def _ellipse_runs(proj: Projection, width: int, height: int):
    """splat_fast's ellipse runs of a projection, with this module's thresholds."""
    return _fast_ellipse_runs(proj, width, height, thresholds())


def _pair_counts(args, res):
    """(Gaussian, pixel) pair counts of a square scene (`bench_scene`'s tuple, batched (B, N, 3) or not):
    (in the alpha >= 1/255 ellipses, expanded after the depth-slab culling, composited)."""
    with torch.no_grad():
        b = list(args) if args[0].ndim == 3 else [x[None] for x in args]
        proj = project_gaussians(*b[:4], b[5], b[6], res, res)
        return pair_counts(proj, res, res, thresholds())


# --- a test scene (the tests, notebook 03 and splat_bench.py render it) -----------------------------------


def bench_scene(n: int, width: int, height: int, channels: int, seed: int = 0, dtype=torch.float32):
    """The benchmark's scene, shaped like LEGAU's decoded field: (means, quats, scales, opacities, colors,
    viewmat, K).

    n Gaussians with centres uniform in the cube of diagonal 1 (the NOCS frame), per-axis scales uniform in
    [1/3, 1] x cell with cell = side / n^(1/3) (so the object's coverage stays similar as n grows), random
    rotations, opacities uniform in [0.05, 0.95], random colours; a camera 1.9 units away with a 30 degree
    field of view, so the object covers about the middle 55% of the image: a dense scene, with many
    (Gaussian, pixel) pairs per pixel (bench-splat prints how many).
    """
    from .geometry import look_at

    g = torch.Generator().manual_seed(seed)
    side = 1 / math.sqrt(3)
    cell = side / n ** (1 / 3)
    means = (torch.rand(n, 3, generator=g) - 0.5) * side
    quats = torch.randn(n, 4, generator=g)
    scales = cell * (1 / 3 + 2 / 3 * torch.rand(n, 3, generator=g))
    opacities = 0.05 + 0.9 * torch.rand(n, generator=g)
    colors = torch.rand(n, channels, generator=g)
    viewmat = torch.tensor(look_at([0.8, 0.6, 1.6]), dtype=dtype)
    f = 0.5 * width / math.tan(math.radians(15))
    K = torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]], dtype=dtype)
    return tuple(x.to(dtype) for x in (means, quats, scales, opacities, colors)) + (viewmat, K)
