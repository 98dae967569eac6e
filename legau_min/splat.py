"""A readable, differentiable, pure-torch Gaussian splatter for colour, depth, alpha and feature maps.

References: Kerbl et al. 2023, "3D Gaussian Splatting for Real-Time Radiance Field Rendering"; Zwicker et
al. 2001, "EWA Splatting" (the projection); gsplat 1.5.3 (its math and constants, GUIDE section 3; its
`_torch_impl.py` for the idea of a readable path beside a fast one).

What one call does, for each render:

1. Each Gaussian's 3D covariance R S S^T R^T (R from the quaternion, normalised here, S = diag(scales)).
2. EWA projection: the camera-frame covariance through the perspective Jacobian J at the centre, whose
   x/z and y/z are clamped to the view frustum widened by 30% (gsplat's `1.3 tan(fov)` clamp, asymmetric
   when the principal point is off-centre); the 2D mean itself is not clamped. Then + eps2d on the 2D
   covariance diagonal (a 0.3 px^2 low-pass), optionally the antialiasing compensation
   opacity * sqrt(det / det_blurred), and per-axis radii ceil(3.33 sigma).
3. Culling: a Gaussian is dropped (radii 0) when its depth is not beyond `near_plane` or its 3.33-sigma box
   misses the image.
4. Which Gaussian covers which pixel, front to back (depth = camera z of the centre), with
   alpha = min(0.999, o exp(-0.5 d^T Sigma^-1 d)) at the pixel centre (i + 0.5, j + 0.5); pairs with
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
a second call with detached geometry.

Two implementations of steps 4-5, tested against each other (and both against an independent brute-force
renderer in tests/test_splat.py):

- `rasterize_tiles`, the readable reference: gsplat's algorithm literally. Gaussians are listed per
  `tile_size` tile their box touches, sorted by (tile, depth), and every tile is evaluated densely as a
  (Gaussians in the tile, pixels in the tile) array with a cumulative product for the transmittance.
  Its memory grows as (tile, Gaussian) pairs x tile pixels.
- `rasterize`, the fast path used everywhere else. Most of a splatter's time goes into finding the pairs,
  so it lists only the pixel centres where alpha >= 1/255 can hold: each Gaussian's ellipse
  sigma <= log(255 o), row by row, each row a run of consecutive pixels whose ends are solved in closed
  form (`_ellipse_runs`; about half the pixels of the 3.33-sigma box). The pairs are listed in 4 depth
  slabs, front first, and a pixel that is already opaque (T <= 1e-4) gets no pairs from later slabs
  (exact: the stop would cut them; it removes 35-55% of the bench scenes' pairs). One stable sort by pixel of pairs
  listed in depth order gives every pixel's list front to back; the transmittance is a segmented
  cumulative sum of log(1 - alpha) in float64; the stop is applied; the kept pairs' weights (`_Weights`)
  and the compositing of all C + 2 channels (colour, depth, and a channel of ones whose sum is alpha) as
  one sparse (pixels x Gaussians) CSR product (`_Composite`) have hand-written backward passes.
  The image does not depend on `tile_size` (a pair outside a Gaussian's ellipse has alpha < 1/255 and is
  skipped in either scheme), so the fast path accepts it for the common signature and ignores it.
  Memory grows with the number of listed pairs (120-190 bytes per pair at its peak, bench-splat), i.e. with the
  Gaussians' total footprint in pixels summed over renders, never with N x pixels.

The discrete choices (which pairs, their order, the alpha skip and the transmittance stop) are made under
`torch.no_grad()`; the kept pairs' alphas and weights are then recomputed differentiably, so gradients
reach means, quaternions (through the normalisation), scales, opacities, colours and the background.

Defined behaviour for degenerate input (no NaN in outputs or gradients):
- a zero quaternion is the identity rotation (and gets zero gradient);
- zero scales give a point: its 2D covariance is eps2d I (a 0.3 px^2 blob, as in gsplat); with
  `antialiased=True` its compensation sqrt(det / det_blurred) is clamped to >= 1e-3, so it is invisible;
- a Gaussian at or behind the near plane, or whose box misses the image, draws nothing, has radii (0, 0),
  means2d (0, 0) if behind the near plane, and gets zero gradient.
"""

from __future__ import annotations

import math
import warnings
from typing import NamedTuple

import numpy as np
import torch

from .files import atomic_write
from .geometry import check_intrinsics

# --- constants (gsplat 1.5.3, GUIDE section 3) ----------------------------------------------------------

ALPHA_MIN = 1.0 / 255.0  # a pair whose alpha is below this is skipped
ALPHA_MAX = 0.999  # alpha is clamped here so that 1 - alpha (and log(1 - alpha)) stays finite
T_MIN = 1e-4  # a pixel stops before the Gaussian that would bring its transmittance to <= T_MIN
SIGMA_EXTENT = 3.33  # box half-side in standard deviations: beyond it alpha < 1/255 even at opacity 1
FOV_CLAMP = 0.3  # the Jacobian's x/z, y/z are clamped to the frustum widened by 0.3 tan(half fov)
COMPENSATION_MIN_RATIO = 1e-6  # det / det_blurred is clamped here before its square root (finite gradient)
DEPTH_SLABS = 4  # the fast path lists pairs slab by slab (depth quantiles), skipping pixels already opaque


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


def covariance_3d(quats: torch.Tensor, scales: torch.Tensor) -> torch.Tensor:
    """(..., 4) w-first quaternions (any norm; zero means identity) and (..., 3) scales -> (..., 3, 3) R S S^T R^T."""
    RS = _rot_scale(quats, scales)
    M = torch.stack([torch.stack(row, -1) for row in RS], -2)
    return M @ M.transpose(-1, -2)


def _rot_scale(quats: torch.Tensor, scales: torch.Tensor) -> list[list[torch.Tensor]]:
    """The entries of R S as a 3 x 3 nested list of (...) tensors: rotation column k times scale k.

    The quaternion is normalised here, with the gradient through the normalisation; a zero quaternion
    (0/0) is taken as the identity and gets zero gradient. Entries are kept as separate tensors because on
    a CPU elementwise work on contiguous (B, N) arrays is several times faster than batched 3 x 3 matmuls.
    """
    n = quats.norm(dim=-1)
    zero = n < 1e-12
    q = torch.where(zero[..., None], 0, quats / torch.where(zero, torch.ones_like(n), n)[..., None])
    w, x, y, z = q.unbind(-1)
    w = torch.where(zero, torch.ones_like(w), w)
    sx, sy, sz = scales.unbind(-1)
    return [
        [(1 - 2 * (y * y + z * z)) * sx, 2 * (x * y - w * z) * sy, 2 * (x * z + w * y) * sz],
        [2 * (x * y + w * z) * sx, (1 - 2 * (x * x + z * z)) * sy, 2 * (y * z - w * x) * sz],
        [2 * (x * z - w * y) * sx, 2 * (y * z + w * x) * sy, (1 - 2 * (x * x + y * y)) * sz],
    ]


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
    """
    # Every 3 x 3 product is written out entry by entry on (B, N) arrays (see `_rot_scale` for why).
    Rv = [[viewmat[:, i, j, None] for j in range(3)] for i in range(3)]  # (B, 1) each: broadcast over N
    tv = [viewmat[:, i, 3, None] for i in range(3)]
    m = means.unbind(-1)
    x, y, z = (Rv[i][0] * m[0] + Rv[i][1] * m[1] + Rv[i][2] * m[2] + tv[i] for i in range(3))  # camera frame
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
    RS = _rot_scale(quats, scales)
    M = [[Rv[i][0] * RS[0][k] + Rv[i][1] * RS[1][k] + Rv[i][2] * RS[2][k] for k in range(3)] for i in range(3)]
    j00, j02, j11, j12 = fx / zs, -fx * xz / zs, fy / zs, -fy * yz / zs
    T0 = [j00 * M[0][k] + j02 * M[2][k] for k in range(3)]  # the rows of T = J Rv R S; cov2d = T T^T
    T1 = [j11 * M[1][k] + j12 * M[2][k] for k in range(3)]
    a = T0[0] * T0[0] + T0[1] * T0[1] + T0[2] * T0[2]
    b = T0[0] * T1[0] + T0[1] * T1[1] + T0[2] * T1[2]
    c = T1[0] * T1[0] + T1[1] * T1[1] + T1[2] * T1[2]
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


# --- the fast path: a flat list of (Gaussian, pixel) pairs ------------------------------------------------
#
# Only pairs with alpha >= 1/255 matter, i.e. pixel centres inside the ellipse sigma <= L with
# L = log(o / (1/255)). Writing the pair's offset d = mean - pixel as (dx, dy), sigma splits into a
# row term and a column term (the conditional Gaussian; Sigma is the blurred 2D covariance):
#     sigma = 0.5 dy^2 / Syy + 0.5 (Syy / det) e^2,   e = dx - (Sxy / Syy) dy,
# so every row of the ellipse is one run of consecutive pixels whose ends we solve for. Listing the runs
# (not the whole box) visits about pi/4 of the box or less; the alpha test is still applied exactly.


class Runs(NamedTuple):
    """Rows of the drawn Gaussians' alpha >= 1/255 ellipses: R runs of consecutive pixels, over all renders.

    Gaussians are numbered by their position in `order`: culled ones left out, the others front to back per
    render and grouped into depth slabs (slab-major; within a slab, render by render).
    The float tables give a pair's alpha = min(0.999, o_row exp(-a_coef e^2)), e = centre - (column + 0.5).
    """

    order: torch.Tensor  # (G,) int64 flat (B * N) index of the g-th drawn Gaussian
    inverse: torch.Tensor  # (B * N,) int64 position of each Gaussian in `order` (G if it is not drawn)
    slab_runs: torch.Tensor  # (DEPTH_SLABS,) int64 first run of each depth slab
    gauss: torch.Tensor  # (R,) int64 Gaussian (position in `order`) of each run
    x0: torch.Tensor  # (R,) int64 first column
    x1: torch.Tensor  # (R,) int64 one past the last column (x1 <= x0: an empty run)
    pixel0: torch.Tensor  # (R,) int64 flat (B * H * W) pixel index of column 0 of the run's image row
    centre: torch.Tensor  # (R,) u (pixels) where the row's sigma is smallest
    a_coef: torch.Tensor  # (R,) 0.5 Syy / det: sigma grows as a_coef e^2 along the row
    o_row: torch.Tensor  # (R,) opacity times exp(-(the row's smallest sigma))


class _Take(torch.autograd.Function):
    """x.index_select(0, index) for an index without repeats (a permutation of a subset of x's rows).

    Autograd would back-propagate with index_add, which is slow on a CPU for 2D tensors; for an index without
    repeats the backward is a gather through the inverse permutation (~6x faster at B x N = 131k rows).
    """

    @staticmethod
    def forward(ctx, x, index, inverse):
        ctx.save_for_backward(inverse)
        return x.index_select(0, index)

    @staticmethod
    def backward(ctx, grad):
        (inverse,) = ctx.saved_tensors
        padded = torch.cat([grad, grad.new_zeros((1,) + grad.shape[1:])], 0)  # rows not taken get 0
        return padded.index_select(0, inverse), None, None


def _ellipse_runs(proj: Projection, width: int, height: int) -> Runs:
    """The runs of pixel centres with alpha >= 1/255 (a little wider: the exact test comes later).

    Differentiable in `proj` through the float tables; the integer bounds are computed without grad.
    """
    B, N = proj.depths.shape
    with torch.no_grad():
        # Front to back within each render, culled Gaussians left out, then grouped into DEPTH_SLABS slabs
        # (the k-th quantile of each render's depth order, all renders together): slab-major order.
        depth_order = torch.argsort(proj.depths, dim=1)  # (B, N)
        drawn = (proj.radii.reshape(B, N, 2).gather(1, depth_order[..., None].expand(B, N, 2)) > 0).any(-1)
        rank = torch.cumsum(drawn, 1) - 1  # position among the render's drawn Gaussians
        slab = rank * DEPTH_SLABS // drawn.sum(1, keepdim=True).clamp(min=1)
        flat = (depth_order + N * torch.arange(B)[:, None]).reshape(-1)[drawn.reshape(-1)]
        slab = slab.reshape(-1)[drawn.reshape(-1)]
        order = flat.index_select(0, torch.sort(slab, stable=True).indices)
        slab_starts = torch.cumsum(torch.bincount(slab, minlength=DEPTH_SLABS), 0) - torch.bincount(
            slab, minlength=DEPTH_SLABS
        )
        inverse = torch.full((B * N,), len(order), dtype=torch.long).scatter_(0, order, torch.arange(len(order)))
    per_gauss = torch.cat([proj.means2d, proj.cov2d, proj.opacities[..., None]], -1).reshape(B * N, 6)
    mx, my, sxx, sxy, syy, o = _Take.apply(per_gauss, order, inverse).unbind(-1)  # (G,) each, depth order
    det = sxx * syy - sxy * sxy
    slope = sxy / syy  # a row's centre moves by -slope per pixel of dy
    a_coef = 0.5 * syy / det
    tol = 1e-3  # pixels: widen every run a little so that rounding never loses a pair
    with torch.no_grad():
        L = torch.log((o / ALPHA_MIN).clamp(min=1.0))  # sigma <= L  <=>  alpha >= 1/255
        hy = torch.sqrt(2 * L * syy)  # the ellipse's half-height
        y0 = torch.ceil(my - hy - 0.5 - tol).clamp(0, height).long()
        y1 = (torch.floor(my + hy - 0.5 + tol).clamp(-1, height - 1) + 1).long()
        ny = (y1 - y0).clamp(min=0)
        gauss = torch.repeat_interleave(torch.arange(len(ny)), ny)
        first = torch.cumsum(ny, 0) - ny
        y = (y0 - first).index_select(0, gauss) + torch.arange(len(gauss))
        pixel0 = (order // N * height).index_select(0, gauss) * width + y * width
    dy = my.index_select(0, gauss) - (y.to(mx.dtype) + 0.5)
    centre = mx.index_select(0, gauss) - slope.index_select(0, gauss) * dy
    row_min = 0.5 * dy * dy / syy.index_select(0, gauss)
    a_row = a_coef.index_select(0, gauss)
    o_row = o.index_select(0, gauss) * torch.exp(-row_min)
    with torch.no_grad():
        Lr = L.index_select(0, gauss) - row_min
        hx = torch.sqrt((Lr / a_row).clamp(min=0))  # the run's half-width
        x0 = torch.ceil(centre - hx - 0.5 - tol).clamp(0, width).long()
        x1 = (torch.floor(centre + hx - 0.5 + tol).clamp(-1, width - 1) + 1).long()
        x1 = torch.where(Lr >= 0, x1, x0)  # a row the ellipse does not reach is empty
    slab_runs = torch.searchsorted(gauss, slab_starts)  # first run of each slab (runs are Gaussian-major)
    return Runs(order, inverse, slab_runs, gauss, x0, x1, pixel0, centre, a_row, o_row)


class Pairs(NamedTuple):
    """The (Gaussian, pixel) pairs that are composited: M pairs over all renders, sorted by (pixel, depth),
    plus the CSR structures of the (pixels x Gaussians) weight matrix and of its transpose."""

    run: torch.Tensor  # (M,) run of each pair (all index tensors: int32 when they fit, else int64)
    col: torch.Tensor  # (M,) image column of each pair
    gauss: torch.Tensor  # (M,) Gaussian (position in `Runs.order`) of each pair
    seg_start: torch.Tensor  # (M,) index of the first pair of the same pixel
    seg_end: torch.Tensor  # (M,) index of the last pair of the same pixel
    crow: torch.Tensor  # (B * H * W + 1,) CSR row pointers: pixel p's pairs are crow[p]:crow[p+1]
    t_order: torch.Tensor | None  # (M,) the pairs in Gaussian-major order (pixel ascending): W^T's entries
    t_crow: torch.Tensor | None  # (G + 1,) CSR row pointers of the transposed (Gaussians x pixels) matrix
    t_pixel: torch.Tensor | None  # (M,) pixel of each pair, in the transposed order (None: no backward)
    n_expanded: int  # pairs expanded from the runs (after the depth-slab culling, before the alpha skip)


@torch.no_grad()
def _pixel_pairs(runs: Runs, n_pixels: int, transpose: bool = True) -> Pairs:
    """List, skip, sort and stop: the pairs that carry weight, in compositing order.

    Pairs are listed slab by slab (depth quantiles, front first). A pixel whose transmittance has already
    reached 1e-4 in the earlier slabs gets no more pairs (the stop would cut every later pair anyway: this
    exact occlusion culling skips about half of the pairs of a dense scene before the sort), and a run
    with no live pixel is not even expanded. Pairs with alpha < 1/255 are dropped. The list is Gaussian
    major in `Runs.order`, i.e. front to back per render, so one stable sort by pixel leaves each pixel's
    pairs front to back; each pixel's list is then cut before its transmittance would reach 1e-4. Also
    builds the CSR structures that `_Composite` needs (the transposed one only if `transpose`, i.e. when a
    backward pass will need it). Indices are int32 when they fit (faster).
    """
    nx_all = (runs.x1 - runs.x0).clamp(min=0)
    idx = torch.int32 if max(int(nx_all.sum()), n_pixels) < 2**31 - 1 else torch.int64
    nx_all = nx_all.to(idx)
    bounds = runs.slab_runs.tolist() + [len(nx_all)]
    x0, start = runs.x0.to(idx), (runs.pixel0 + runs.x0).to(idx)
    tables = (runs.centre, runs.a_coef, runs.o_row)
    log_T = torch.zeros(n_pixels, dtype=torch.float64)  # per pixel: sum of log(1 - alpha) of earlier slabs
    pieces, n_skipped = [], 0
    for s in range(len(bounds) - 1):
        rid = torch.arange(bounds[s], bounds[s + 1], dtype=idx)
        nx = nx_all[bounds[s] : bounds[s + 1]]
        alive = None
        if s > 0:  # drop the runs whose pixels are all finished
            alive = log_T > math.log(T_MIN)
            alive_before = torch.cat([alive.new_zeros(1, dtype=idx), torch.cumsum(alive, 0, dtype=idx)])
            first = start.index_select(0, rid)
            n_alive = alive_before.index_select(0, first + nx) - alive_before.index_select(0, first)
            live = torch.nonzero(n_alive > 0)[:, 0]
            rid, nx = rid.index_select(0, live), nx.index_select(0, live)
        run, col, pixel, alpha = _expand_runs(rid, nx, x0, start, tables)
        ok = alpha >= ALPHA_MIN
        if alive is not None:
            ok &= alive.index_select(0, pixel)
        ok = torch.nonzero(ok)[:, 0]
        n_skipped += len(run) - len(ok)
        run, col, pixel, alpha = (x.index_select(0, ok) for x in (run, col, pixel, alpha))
        alpha = alpha.clamp(max=ALPHA_MAX)
        if s < len(bounds) - 2:
            log_T.index_add_(0, pixel, torch.log1p(-alpha).double())
        pieces.append((run, col, pixel, alpha))
    n_expanded = sum(len(p[0]) for p in pieces) + n_skipped
    run, col, pixel, alpha = (torch.cat(x) for x in zip(*pieces))

    # One stable sort by pixel keeps each pixel's pairs front to back.
    key, perm = torch.sort(pixel, stable=True)
    alpha = alpha.index_select(0, perm)

    # The stop: keep a pair while the transmittance after it stays above T_MIN (a prefix per pixel).
    counts = torch.bincount(key, minlength=n_pixels)
    seg_start = (torch.cumsum(counts, 0) - counts).index_select(0, key)
    log_T = _segment_cumsum(torch.log1p(-alpha).double(), seg_start)
    keep = torch.nonzero(log_T > math.log(T_MIN))[:, 0]
    listed = perm.index_select(0, keep)  # position of each kept pair in the listing order
    pixel = key.index_select(0, keep)
    run, col = run.index_select(0, listed), col.index_select(0, listed)
    gauss = runs.gauss.to(idx).index_select(0, run)
    crow = torch.cat([pixel.new_zeros(1), torch.cumsum(torch.bincount(pixel, minlength=n_pixels), 0).to(idx)])
    seg_start, seg_end = crow.index_select(0, pixel), crow.index_select(0, pixel + 1) - 1

    # The transposed order (Gaussian-major, pixel ascending) is the listing order, filtered the same way.
    t_order = t_crow = t_pixel = None
    if transpose:
        kept = torch.zeros(len(perm), dtype=torch.bool).index_fill_(0, listed, True)
        t_position = (torch.cumsum(kept, 0) - 1).index_select(0, listed)  # of each pair, in that order
        t_order = torch.empty_like(pixel).scatter_(0, t_position, torch.arange(len(pixel), dtype=idx))
        t_pixel = pixel.index_select(0, t_order)
        t_counts = torch.bincount(gauss, minlength=len(runs.order))
        t_crow = torch.cat([pixel.new_zeros(1), torch.cumsum(t_counts, 0).to(idx)])
    return Pairs(run, col, gauss, seg_start, seg_end, crow, t_order, t_crow, t_pixel, n_expanded)


def _expand_runs(rid: torch.Tensor, nx: torch.Tensor, x0: torch.Tensor, start: torch.Tensor, tables: tuple):
    """Every pixel of the runs `rid` (nx pixels each): (run, col, pixel, unclamped alpha) per pair.

    x0, start (R,): each run's first column and first flat pixel; tables: (centre, a_coef, o_row), (R,) each.
    The j-th pair of run r is column x0 + j, so the column and the pixel are "a per-run base + the pair's
    position in the list" (one gather each).
    """
    local = torch.repeat_interleave(torch.arange(len(rid), dtype=rid.dtype), nx)  # index into rid of each pair
    run = rid.index_select(0, local)
    first = torch.cumsum(nx, 0, dtype=nx.dtype) - nx
    position = torch.arange(len(run), dtype=rid.dtype)
    # 1D gathers throughout: on a CPU a (M, 3) row gather is ~1.7x slower than three column gathers.
    col = (x0.index_select(0, rid) - first).index_select(0, local) + position
    pixel = (start.index_select(0, rid) - first).index_select(0, local) + position
    centre, a_coef, o_row = (t.index_select(0, run) for t in tables)
    e = centre - (col + 0.5)
    return run, col, pixel, o_row * torch.exp(-a_coef * e * e)


def _segment_cumsum(x: torch.Tensor, seg_start: torch.Tensor) -> torch.Tensor:
    """Inclusive cumulative sum of x (M,) within each segment of a list sorted by segment (float64, so that
    the global running sum loses nothing)."""
    cs = torch.cumsum(x, 0)
    return cs - (cs - x).index_select(0, seg_start)


class _Weights(torch.autograd.Function):
    """The pairs' compositing weights w = alpha T (M,) from the run tables (R,), with a hand-written backward.

    alpha_k = min(0.999, o_row exp(-a_coef e^2)) and T_k = prod over the earlier pairs j of the same pixel
    of (1 - alpha_j), in log space: exp(segmented cumsum of log(1 - alpha)). Backward (gsplat's, vectorised):
        dL/dalpha_k = g_k T_k - (sum over later pairs j of the pixel of g_j w_j) / (1 - alpha_k),
    because every later w_j carries the factor (1 - alpha_k); the suffix sums are one float64 cumsum.
    Autograd through the same forward gives the same numbers (the tests check), about 3x slower.
    """

    @staticmethod
    def forward(ctx, centre, a_coef, o_row, pairs: Pairs):
        e = centre.index_select(0, pairs.run) - (pairs.col.to(centre.dtype) + 0.5)
        ae = a_coef.index_select(0, pairs.run)
        E = torch.exp(-ae * e * e)
        raw = o_row.index_select(0, pairs.run) * E
        alpha = raw.clamp(max=ALPHA_MAX)
        log_1m = torch.log1p(-alpha.double())
        T = torch.exp(_segment_cumsum(log_1m, pairs.seg_start) - log_1m).to(alpha.dtype)
        ctx.save_for_backward(e, ae, E, raw, alpha, T)
        ctx.pairs, ctx.n_runs = pairs, len(centre)
        return alpha * T

    @staticmethod
    def backward(ctx, grad_w):
        e, ae, E, raw, alpha, T = ctx.saved_tensors
        p = ctx.pairs
        cs = torch.cumsum((grad_w * alpha * T).double(), 0)
        later = cs.index_select(0, p.seg_end) - cs  # sum of g_j w_j over the later pairs of the same pixel
        g_alpha = grad_w * T - (later / (1 - alpha.double())).to(alpha.dtype)
        g_raw = torch.where(raw < ALPHA_MAX, g_alpha, torch.zeros_like(g_alpha))  # the clamp passes nothing
        g_raw_raw = g_raw * raw
        R = ctx.n_runs  # sums per run: three 1D index_adds (a 2D index_add is ~10x slower on a CPU)
        g_centre = raw.new_zeros(R).index_add_(0, p.run, -2 * ae * e * g_raw_raw)
        g_a = raw.new_zeros(R).index_add_(0, p.run, -(e * e) * g_raw_raw)
        g_o = raw.new_zeros(R).index_add_(0, p.run, E * g_raw)
        return g_centre, g_a, g_o, None


def _csr(crow, col, values, size):
    """A sparse CSR matrix from structures we built ourselves (sorted, in range): no invariant checks, and
    torch's one-time "sparse CSR is beta" warning silenced."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return torch.sparse_csr_tensor(crow, col, values, size, check_invariants=False)


class _Composite(torch.autograd.Function):
    """out = W @ feats for the sparse (pixels x Gaussians) weight matrix W whose M entries are the pairs' w.

    A sparse CSR product is ~20x faster on a CPU than gather + multiply + index_add over M x F values.
    Backward: d feats = W^T @ d out (the transposed CSR, built once in `_pixel_pairs`), and
    d w_k = d out[pixel_k] . feats[gauss_k] (a sampled dense-dense product on W's pattern).
    """

    @staticmethod
    def forward(ctx, w, feats, pairs: Pairs, n_pixels: int):
        ctx.save_for_backward(w, feats)
        ctx.pairs = pairs
        W = _csr(pairs.crow, pairs.gauss, w, (n_pixels, feats.shape[0]))
        return W @ feats

    @staticmethod
    def backward(ctx, grad_out):
        w, feats = ctx.saved_tensors
        p = ctx.pairs
        n_pixels, G = grad_out.shape[0], feats.shape[0]
        grad_w = grad_feats = None
        grad_out = grad_out.contiguous()
        if ctx.needs_input_grad[0]:
            pattern = _csr(p.crow, p.gauss, torch.zeros_like(w), (n_pixels, G))
            grad_w = torch.sparse.sampled_addmm(pattern, grad_out, feats.t(), beta=0.0).values()
        if ctx.needs_input_grad[1]:
            if p.t_order is None:
                raise RuntimeError("rasterize built no transposed pair list; enable grad before calling it")
            w_t = w.index_select(0, p.t_order)
            Wt = _csr(p.t_crow, p.t_pixel, w_t, (G, n_pixels))
            grad_feats = Wt @ grad_out
        return grad_w, grad_feats, None, None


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
    background=None, near_plane=0.01, eps2d=0.3, antialiased=False, tile_size=16,
) -> RasterOutput:  # fmt: skip
    """Render N 3D Gaussians into one image, or B sets of Gaussians into B images in one call.

    means (N, 3) world; quats (N, 4) w-first, any norm; scales (N, 3) linear, >= 0; opacities (N,) in [0, 1];
    colors (N, C), any C >= 1 (RGB, features, or both); viewmat (4, 4) world-to-camera, OpenCV axes; K (3, 3)
    pixels; width, height in pixels. Batched: a leading B on every Gaussian input, viewmat (B, 4, 4) or one
    (4, 4) for all, K (B, 3, 3) or one (3, 3) (`.expand` renders one set of Gaussians from several views
    without copies).
    background: (C,) (or (B, C)) added as T_final * background to every channel; None means zeros.
    near_plane: Gaussians whose centre has camera z <= near_plane are dropped. eps2d: px^2 added to the 2D
    covariance diagonal. antialiased: multiply opacity by sqrt(det / det_blurred) (gsplat's "antialiased"
    mode). tile_size: gsplat's tile side, used by `rasterize_tiles`; this fast path lists pairs per ellipse
    row instead and gives the same image for every tile size (see the module docstring).
    Returns `RasterOutput` (color (H, W, C), alpha, depth, depth_accum (H, W), radii, means2d (N, 2)).
    """
    B, C, viewmat, K, background = _check_inputs(
        means, quats, scales, opacities, colors, viewmat, K, width, height, background, near_plane, eps2d, tile_size
    )
    means, quats, scales, opacities, colors, viewmat, K, background = _batch(
        means, quats, scales, opacities, colors, viewmat, K, background, B
    )
    Bn, N = means.shape[:2]
    n_pixels = Bn * height * width
    proj = project_gaussians(means, quats, scales, opacities, viewmat, K, width, height, near_plane, eps2d, antialiased)
    runs = _ellipse_runs(proj, width, height)
    # Every channel, depth and a channel of ones (whose sum is alpha) are composited in one sparse product.
    feats = torch.cat([colors, proj.depths[..., None], torch.ones_like(proj.depths[..., None])], -1)
    feats = _Take.apply(feats.reshape(Bn * N, C + 2), runs.order, runs.inverse)
    backward = torch.is_grad_enabled() and (feats.requires_grad or runs.centre.requires_grad)
    pairs = _pixel_pairs(Runs(*(x.detach() for x in runs)), n_pixels, transpose=backward)
    w = _Weights.apply(runs.centre, runs.a_coef, runs.o_row, pairs)
    out = _Composite.apply(w, feats, pairs, n_pixels).reshape(Bn, height * width, C + 2)
    result = _finish(out, 1 - out[..., C + 1], background, C, width, height)
    return _unbatch(RasterOutput(*result, proj.radii, proj.means2d), B)


# --- .ply files (the standard 3D Gaussian Splatting layout) ------------------------------------------------

SH_C0 = 0.28209479177387814  # the degree-0 spherical harmonic, 1 / (2 sqrt(pi)): rgb = 0.5 + SH_C0 * f_dc
_PLY_FIELDS = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity"]
_PLY_FIELDS += ["scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]


def save_ply(path, means, quats, scales, opacities, colors) -> None:
    """Write Gaussians as a binary little-endian .ply in the layout of 3DGS (Kerbl et al.) and its viewers.

    means (N, 3); quats (N, 4) w-first (rot_0 = w; viewers normalise); scales (N, 3) linear (stored as logs,
    clamped at 1e-12 so that a zero scale stays finite); opacities (N,) in [0, 1] (stored as logits, clamped
    to [1e-7, 1 - 1e-7]); colors (N, C >= 3): RGB in [0, 1] stored as the SH DC term f_dc = (rgb - 0.5) /
    SH_C0, with no higher-order SH (f_rest_*); channels after the third (features) are stored as extra
    properties feat_0, feat_1, ..., which splat viewers ignore. Normals nx, ny, nz are 0.
    """
    arrays = [np.asarray(x.detach().cpu().double() if isinstance(x, torch.Tensor) else x, dtype=np.float64)
              for x in (means, quats, scales, opacities, colors)]  # fmt: skip
    means, quats, scales, opacities, colors = arrays
    N = len(means)
    expect = {"means": (means, (N, 3)), "quats": (quats, (N, 4)), "scales": (scales, (N, 3)),
              "opacities": (opacities, (N,))}  # fmt: skip
    for name, (x, shape) in expect.items():
        if x.shape != shape:
            raise ValueError(f"{name} must have shape {shape}, got {x.shape}")
    if colors.ndim != 2 or colors.shape[0] != N or colors.shape[1] < 3:
        raise ValueError(f"colors must have shape ({N}, C) with C >= 3 (RGB first), got {colors.shape}")
    o = np.clip(opacities, 1e-7, 1 - 1e-7)
    columns = [means, np.zeros((N, 3)), (colors[:, :3] - 0.5) / SH_C0, np.log(o / (1 - o))[:, None]]
    columns += [np.log(np.maximum(scales, 1e-12)), quats, colors[:, 3:]]
    data = np.concatenate(columns, 1).astype("<f4")
    names = _PLY_FIELDS + [f"feat_{i}" for i in range(colors.shape[1] - 3)]
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {N}"]
    header += [f"property float {n}" for n in names] + ["end_header"]
    with atomic_write(path) as f:  # a reader never sees half a file
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(data.tobytes())


def load_ply(path):
    """Read a 3DGS .ply (ours or a trainer's, float properties): (means, quats, scales, opacities, colors).

    Returns float32 tensors: means (N, 3), quats (N, 4) as stored, scales = exp(scale_*) (N, 3),
    opacities = sigmoid(opacity) (N,), colors (N, 3 + F) = 0.5 + SH_C0 f_dc, then any feat_* channels.
    Higher-order SH (f_rest_*) are ignored.
    """
    with open(path, "rb") as f:
        raw = f.read()
    head_end = raw.find(b"end_header\n")
    if not raw.startswith(b"ply\n") or head_end < 0:
        raise ValueError(f"{path} is not a .ply file (no 'ply' magic or no end_header)")
    header = raw[:head_end].decode("ascii").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise ValueError(f"{path}: only binary_little_endian .ply files are supported")
    n, names = None, []
    for line in header:
        parts = line.split()
        if parts[:2] == ["element", "vertex"]:
            n = int(parts[2])
        elif parts[:1] == ["element"] and n is not None:
            raise ValueError(f"{path}: only a single 'vertex' element is supported")
        elif parts[:1] == ["property"]:
            if parts[1] != "float":
                raise ValueError(f"{path}: property {parts[-1]} is {parts[1]}; a 3DGS .ply has float properties")
            names.append(parts[2])
    missing = [k for k in _PLY_FIELDS if k not in names and k not in ("nx", "ny", "nz")]
    if n is None or missing:
        raise ValueError(f"{path} is not a 3DGS .ply: missing {'the vertex element' if n is None else missing}")
    body = raw[head_end + len(b"end_header\n") :]
    if len(body) < 4 * n * len(names):
        raise ValueError(f"{path}: truncated .ply ({len(body)} bytes of vertex data, need {4 * n * len(names)})")
    rec = np.frombuffer(body[: 4 * n * len(names)], dtype="<f4").reshape(n, len(names))
    col = {k: rec[:, i] for i, k in enumerate(names)}

    def stack(keys):
        return torch.from_numpy(np.stack([col[k] for k in keys], 1).astype(np.float32))

    feats = sorted((k for k in names if k.startswith("feat_")), key=lambda k: int(k[5:]))
    rgb = 0.5 + SH_C0 * stack(["f_dc_0", "f_dc_1", "f_dc_2"])
    colors = torch.cat([rgb, stack(feats)], 1) if feats else rgb
    return (stack(["x", "y", "z"]), stack(["rot_0", "rot_1", "rot_2", "rot_3"]),
            torch.exp(stack(["scale_0", "scale_1", "scale_2"])), torch.sigmoid(stack(["opacity"])[:, 0]), colors)  # fmt: skip


# --- benchmark: `python -m legau_min bench-splat` ----------------------------------------------------------


def bench_scene(n: int, width: int, height: int, channels: int, seed: int = 0, dtype=torch.float32):
    """The benchmark's scene, shaped like LEGAU's decoded field: (means, quats, scales, opacities, colors,
    viewmat, K).

    n Gaussians with centres uniform in the cube of diagonal 1 (the NOCS frame), per-axis scales uniform in
    [1/3, 1] x cell with cell = side / n^(1/3) (so the object's coverage stays similar as n grows), random
    rotations, opacities uniform in [0.05, 0.95], random colours; a camera 1.9 units away with a 30 degree
    field of view, so the object covers about the middle 55% of the image. It is a dense scene: about 80
    listed and 33 composited (Gaussian, pixel) pairs per pixel at n = 4096, 64 x 64.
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


def _time(fn, repeats: int) -> tuple[float, float]:
    """(median, min) wall-clock seconds of fn() over `repeats` runs, after one warm-up run."""
    import time

    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), float(min(times))


def _bench_case(n, res, channels, batch, repeats):
    """Forward (no grad) and forward+backward timings of one configuration, plus its pair counts."""
    scenes = [bench_scene(n, res, res, channels, seed=s) for s in range(batch)]
    args = [torch.stack(x) for x in zip(*scenes)] if batch > 1 else list(scenes[0])
    params = [x.clone().requires_grad_() for x in args[:5]]

    def forward():
        with torch.no_grad():
            rasterize(*params, args[5], args[6], res, res)

    def forward_backward():
        out = rasterize(*params, args[5], args[6], res, res)
        (out.color.sum() + out.depth.sum()).backward()

    fwd = _time(forward, repeats)
    fwd_bwd = _time(forward_backward, repeats)
    return fwd, fwd_bwd, _pair_counts(args, res)


def _pair_counts(args, res):
    """(Gaussian, pixel) pair counts of a scene (batched, args[0] (B, N, 3), or not): (in the ellipses,
    expanded after the depth-slab culling, composited)."""
    with torch.no_grad():
        b = list(args) if args[0].ndim == 3 else [x[None] for x in args]
        proj = project_gaussians(*b[:4], b[5], b[6], res, res)
        runs = _ellipse_runs(proj, res, res)
        in_ellipses = int((runs.x1 - runs.x0).clamp(min=0).sum())
        pairs = _pixel_pairs(runs, b[0].shape[0] * res * res, transpose=False)
    return in_ellipses, pairs.n_expanded, len(pairs.run)


def _rss_kib(field: str) -> int:
    """A memory field of /proc/self/status (VmRSS: resident now, VmHWM: the resident peak), in KiB."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"no {field} in /proc/self/status")


def _memory_child(n, res, channels, batch):
    """Run in a subprocess: peak resident-memory growth (bytes) of one forward+backward over the state before.

    The kernel's resident peak (VmHWM) is reset first (writing 5 to /proc/self/clear_refs, Linux >= 4.0), so
    the peak of torch's import or of building the scene does not hide the render's.
    """
    torch.set_num_threads(1)
    scenes = [bench_scene(n, res, res, channels, seed=s) for s in range(batch)]
    args = [torch.stack(x) for x in zip(*scenes)] if batch > 1 else list(scenes[0])
    params = [x.clone().requires_grad_() for x in args[:5]]
    small = bench_scene(64, 16, 16, channels)  # touch every code path once, so lazy set-up is not counted
    out = rasterize(*[x.clone().requires_grad_() for x in small[:5]], small[5], small[6], 16, 16)
    out.color.sum().backward()
    del out
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")
    before = _rss_kib("VmRSS")
    out = rasterize(*params, args[5], args[6], res, res)
    (out.color.sum() + out.depth.sum()).backward()
    print((_rss_kib("VmHWM") - before) * 1024)


def _peak_memory(n, res, channels, batch) -> float:
    """Peak resident-memory growth (MiB) of one forward+backward, measured in a fresh subprocess."""
    import subprocess
    import sys

    code = f"from legau_min.splat import _memory_child; _memory_child({n}, {res}, {channels}, {batch})"
    res_ = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return int(res_.stdout.strip().splitlines()[-1]) / 2**20


def bench_main(argv=None) -> int:
    """`python -m legau_min bench-splat [--quick] [--threads 1 2] [--repeats 5] [--no-memory]`."""
    import os as _os

    from .errors import ArgumentParser

    p = ArgumentParser(prog="python -m legau_min bench-splat", description=bench_main.__doc__)
    p.add_argument("--sizes", type=int, nargs="+", default=[1024, 4096, 16384], help="numbers of Gaussians")
    p.add_argument("--res", type=int, nargs="+", default=[64, 128], help="square image sides in pixels")
    p.add_argument("--channels", type=int, nargs="+", default=[3, 19], help="C: 3 = RGB, 19 = RGB + 16 features")
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="torch thread counts to time")
    p.add_argument("--repeats", type=int, default=5, help="timed runs per measurement (the median is reported)")
    p.add_argument("--batch", type=int, default=32, help="renders per call in the batched (training) table")
    p.add_argument("--batch-sizes", type=int, nargs="+", default=[1024, 2048, 4096], help="Gaussians per render")
    p.add_argument("--batch-res", type=int, default=32, help="image side of the batched renders")
    p.add_argument("--no-memory", action="store_true", help="skip the peak-memory subprocesses")
    p.add_argument("--no-batched", action="store_true", help="skip the batched table")
    p.add_argument("--quick", action="store_true", help="a small smoke run (1k and 4k at 64 px, 3 repeats)")
    a = p.parse_args(argv)
    if a.quick:
        a.sizes, a.res, a.repeats, a.batch, a.batch_sizes = [1024, 4096], [64], 3, 4, [1024]
    load = _os.getloadavg()[0] if hasattr(_os, "getloadavg") else float("nan")
    print(f"bench-splat: torch {torch.__version__}, {_os.cpu_count()} CPUs, load average {load:.2f} at start")
    print(f"scene: legau_min.splat.bench_scene (see its docstring); medians of {a.repeats} runs (min in brackets)")
    print("fwd = rasterize under no_grad; fwd+bwd = rasterize + backward of color.sum() + depth.sum()")
    print("pairs: (Gaussian, pixel) pairs expanded (after the depth-slab culling) / composited (after the")
    print("alpha skip and the transmittance stop); mem: peak resident-memory growth of one fwd+bwd (1 thread)\n")
    header = f"{'N':>6} {'px':>4} {'C':>3} {'thr':>3} {'fwd ms':>15} {'fwd+bwd ms':>15} {'pairs':>17} {'mem MiB':>8}"
    print(header)
    print("-" * len(header))
    for res in a.res:
        for n in a.sizes:
            for channels in a.channels:
                mem = float("nan") if a.no_memory else _peak_memory(n, res, channels, 1)
                for threads in a.threads:
                    torch.set_num_threads(threads)
                    (fm, fmin), (bm, bmin), (_, listed, kept) = _bench_case(n, res, channels, 1, a.repeats)
                    print(f"{n:>6} {res:>4} {channels:>3} {threads:>3} {fm * 1e3:>7.1f} [{fmin * 1e3:>5.1f}]"
                          f" {bm * 1e3:>7.1f} [{bmin * 1e3:>5.1f}] {listed:>8}/{kept:<8} {mem:>8.1f}", flush=True)  # fmt: skip
    if not a.no_batched:
        print(f"\nbatched (training): B = {a.batch} renders per call, {a.batch_res} x {a.batch_res}, C = 19")
        print(header)
        print("-" * len(header))
        for n in a.batch_sizes:
            mem = float("nan") if a.no_memory else _peak_memory(n, a.batch_res, 19, a.batch)
            for threads in a.threads:
                torch.set_num_threads(threads)
                (fm, fmin), (bm, bmin), (_, listed, kept) = _bench_case(n, a.batch_res, 19, a.batch, a.repeats)
                print(f"{n:>6} {a.batch_res:>4} {19:>3} {threads:>3} {fm * 1e3:>7.1f} [{fmin * 1e3:>5.1f}]"
                      f" {bm * 1e3:>7.1f} [{bmin * 1e3:>5.1f}] {listed:>8}/{kept:<8} {mem:>8.1f}", flush=True)  # fmt: skip
    load = _os.getloadavg()[0] if hasattr(_os, "getloadavg") else float("nan")
    print(f"\nload average {load:.2f} at the end (the machine is shared: compare min and median)")
    return 0
