"""The fast path behind `splat.rasterize`: a flat list of (Gaussian, pixel) pairs, with hand-written backwards.

Read splat.py first: it holds the constants, the projection and the readable reference (`rasterize_tiles`);
this module replaces only steps 4-5 of its docstring (which Gaussian covers which pixel, and compositing),
and tests/test_splat.py checks it against the reference and a brute-force renderer with assert_close, values
and gradients.

Most of a splatter's time goes into finding the pairs, so this path lists only the pixel centres where
alpha >= 1/255 can hold: each Gaussian's ellipse sigma <= log(255 o), row by row, each row a run of
consecutive pixels whose ends are solved in closed form (`_ellipse_runs`). The pairs are listed in depth
slabs, front first, and a pixel that is already opaque (T <= 1e-4) gets no pairs from later slabs (exact: the
stop would cut them anyway). One stable sort by pixel of pairs listed in depth order gives every pixel's
list front to back; the transmittance is a segmented cumulative sum of log(1 - alpha) in float64; the stop
is applied; the kept pairs' weights (`_Weights`) and the compositing of all channels as one sparse
(pixels x Gaussians) CSR product (`_Composite`) have hand-written backward passes. Memory grows with the
number of listed pairs, never with N x pixels.

The discrete choices (which pairs, their order, the alpha skip and the transmittance stop) are made under
`torch.no_grad()`; the kept pairs' alphas and weights are then recomputed differentiably, so gradients reach
means, quaternions, scales, opacities, colours and the background.

splat.py imports this module, so this one imports nothing from it: the thresholds arrive as a `Thresholds`
(splat.thresholds() builds it from splat's constants) and the projection as splat.Projection's fields.
"""

from __future__ import annotations

import math
import warnings
from typing import NamedTuple

import torch


class Thresholds(NamedTuple):
    """The compositing constants the fast path needs (splat.thresholds() fills them from splat.py)."""

    alpha_min: float  # a pair whose alpha is below this is skipped (1/255)
    alpha_max: float  # alpha is clamped here (0.999)
    t_min: float  # a pixel stops before the Gaussian that would bring its transmittance to <= t_min (1e-4)
    depth_slabs: int  # pairs are listed slab by slab (depth quantiles), skipping pixels already opaque


# --- the ellipse runs --------------------------------------------------------------------------------------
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
    slab_runs: torch.Tensor  # (depth_slabs,) int64 first run of each depth slab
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
    repeats the backward is a gather through the inverse permutation, much cheaper.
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


def _ellipse_runs(proj, width: int, height: int, th: Thresholds) -> Runs:
    """The runs of pixel centres with alpha >= th.alpha_min (a little wider: the exact test comes later).

    proj: a splat.Projection of B renders of N Gaussians (B, N, ...). Differentiable in `proj` through the float tables; the integer bounds are computed without grad.
    """
    B, N = proj.depths.shape
    with torch.no_grad():
        # Front to back within each render, culled Gaussians left out, then grouped into th.depth_slabs slabs
        # (the k-th quantile of each render's depth order, all renders together): slab-major order.
        depth_order = torch.argsort(proj.depths, dim=1)  # (B, N)
        drawn = (proj.radii.reshape(B, N, 2).gather(1, depth_order[..., None].expand(B, N, 2)) > 0).any(-1)
        rank = torch.cumsum(drawn, 1) - 1  # position among the render's drawn Gaussians
        slab = rank * th.depth_slabs // drawn.sum(1, keepdim=True).clamp(min=1)
        flat = (depth_order + N * torch.arange(B)[:, None]).reshape(-1)[drawn.reshape(-1)]
        slab = slab.reshape(-1)[drawn.reshape(-1)]
        order = flat.index_select(0, torch.sort(slab, stable=True).indices)
        slab_starts = torch.cumsum(torch.bincount(slab, minlength=th.depth_slabs), 0) - torch.bincount(
            slab, minlength=th.depth_slabs
        )
        inverse = torch.full((B * N,), len(order), dtype=torch.long).scatter_(0, order, torch.arange(len(order)))
    per_gauss = torch.cat([proj.means2d, proj.cov2d, proj.opacities[..., None]], -1).reshape(B * N, 6)
    mx, my, sxx, sxy, syy, o = _Take.apply(per_gauss, order, inverse).unbind(-1)  # (G,) each, depth order
    det = sxx * syy - sxy * sxy
    slope = sxy / syy  # a row's centre moves by -slope per pixel of dy
    a_coef = 0.5 * syy / det
    tol = 1e-3  # pixels: widen every run a little so that rounding never loses a pair
    with torch.no_grad():
        L = torch.log((o / th.alpha_min).clamp(min=1.0))  # sigma <= L  <=>  alpha >= alpha_min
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
def _pixel_pairs(runs: Runs, n_pixels: int, th: Thresholds, transpose: bool = True) -> Pairs:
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
            alive = log_T > math.log(th.t_min)
            alive_before = torch.cat([alive.new_zeros(1, dtype=idx), torch.cumsum(alive, 0, dtype=idx)])
            first = start.index_select(0, rid)
            n_alive = alive_before.index_select(0, first + nx) - alive_before.index_select(0, first)
            live = torch.nonzero(n_alive > 0)[:, 0]
            rid, nx = rid.index_select(0, live), nx.index_select(0, live)
        run, col, pixel, alpha = _expand_runs(rid, nx, x0, start, tables)
        ok = alpha >= th.alpha_min
        if alive is not None:
            ok &= alive.index_select(0, pixel)
        ok = torch.nonzero(ok)[:, 0]
        n_skipped += len(run) - len(ok)
        run, col, pixel, alpha = (x.index_select(0, ok) for x in (run, col, pixel, alpha))
        alpha = alpha.clamp(max=th.alpha_max)
        if s < len(bounds) - 2:
            log_T.index_add_(0, pixel, torch.log1p(-alpha).double())
        pieces.append((run, col, pixel, alpha))
    n_expanded = sum(len(p[0]) for p in pieces) + n_skipped
    run, col, pixel, alpha = (torch.cat(x) for x in zip(*pieces))

    # One stable sort by pixel keeps each pixel's pairs front to back.
    key, perm = torch.sort(pixel, stable=True)
    alpha = alpha.index_select(0, perm)

    # The stop: keep a pair while the transmittance after it stays above t_min (a prefix per pixel).
    counts = torch.bincount(key, minlength=n_pixels)
    seg_start = (torch.cumsum(counts, 0) - counts).index_select(0, key)
    log_T = _segment_cumsum(torch.log1p(-alpha).double(), seg_start)
    keep = torch.nonzero(log_T > math.log(th.t_min))[:, 0]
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
    # 1D gathers throughout: on a CPU a (M, 3) row gather is slower than three column gathers.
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

    alpha_k = min(alpha_max, o_row exp(-a_coef e^2)) and T_k = prod over the earlier pairs j of the same pixel
    of (1 - alpha_j), in log space: exp(segmented cumsum of log(1 - alpha)). Backward (gsplat's, vectorised):
        dL/dalpha_k = g_k T_k - (sum over later pairs j of the pixel of g_j w_j) / (1 - alpha_k),
    because every later w_j carries the factor (1 - alpha_k); the suffix sums are one float64 cumsum.
    Autograd through the same forward gives the same numbers (the tests check), only slower.
    """

    @staticmethod
    def forward(ctx, centre, a_coef, o_row, pairs: Pairs, alpha_max: float):
        e = centre.index_select(0, pairs.run) - (pairs.col.to(centre.dtype) + 0.5)
        ae = a_coef.index_select(0, pairs.run)
        E = torch.exp(-ae * e * e)
        raw = o_row.index_select(0, pairs.run) * E
        alpha = raw.clamp(max=alpha_max)
        log_1m = torch.log1p(-alpha.double())
        T = torch.exp(_segment_cumsum(log_1m, pairs.seg_start) - log_1m).to(alpha.dtype)
        ctx.save_for_backward(e, ae, E, raw, alpha, T)
        ctx.pairs, ctx.n_runs, ctx.alpha_max = pairs, len(centre), alpha_max
        return alpha * T

    @staticmethod
    def backward(ctx, grad_w):
        e, ae, E, raw, alpha, T = ctx.saved_tensors
        p = ctx.pairs
        cs = torch.cumsum((grad_w * alpha * T).double(), 0)
        later = cs.index_select(0, p.seg_end) - cs  # sum of g_j w_j over the later pairs of the same pixel
        g_alpha = grad_w * T - (later / (1 - alpha.double())).to(alpha.dtype)
        g_raw = torch.where(raw < ctx.alpha_max, g_alpha, torch.zeros_like(g_alpha))  # the clamp passes nothing
        g_raw_raw = g_raw * raw
        R = ctx.n_runs  # sums per run: three 1D index_adds (a 2D index_add is much slower on a CPU)
        g_centre = raw.new_zeros(R).index_add_(0, p.run, -2 * ae * e * g_raw_raw)
        g_a = raw.new_zeros(R).index_add_(0, p.run, -(e * e) * g_raw_raw)
        g_o = raw.new_zeros(R).index_add_(0, p.run, E * g_raw)
        return g_centre, g_a, g_o, None, None


def _csr(crow, col, values, size):
    """A sparse CSR matrix from structures we built ourselves (sorted, in range): no invariant checks, and
    torch's one-time "sparse CSR is beta" warning silenced."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return torch.sparse_csr_tensor(crow, col, values, size, check_invariants=False)


class _Composite(torch.autograd.Function):
    """out = W @ feats for the sparse (pixels x Gaussians) weight matrix W whose M entries are the pairs' w.

    A sparse CSR product is much faster on a CPU than gather + multiply + index_add over M x F values.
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


def composite(proj, colors: torch.Tensor, width: int, height: int, th: Thresholds) -> torch.Tensor:
    """Steps 4-5 of splat.rasterize for B renders: (B, H*W, C + 2) per-pixel sums of w * [colour, z, 1].

    proj: splat.Projection (B, N, ...); colors (B, N, C). The last two channels are the accumulated depth
    sum(w z) and the alpha sum(w) = 1 - T_final (a channel of ones composited with the rest, one product).
    """
    Bn, N = proj.depths.shape
    C = colors.shape[-1]
    n_pixels = Bn * height * width
    runs = _ellipse_runs(proj, width, height, th)
    feats = torch.cat([colors, proj.depths[..., None], torch.ones_like(proj.depths[..., None])], -1)
    feats = _Take.apply(feats.reshape(Bn * N, C + 2), runs.order, runs.inverse)
    backward = torch.is_grad_enabled() and (feats.requires_grad or runs.centre.requires_grad)
    pairs = _pixel_pairs(Runs(*(x.detach() for x in runs)), n_pixels, th, transpose=backward)
    w = _Weights.apply(runs.centre, runs.a_coef, runs.o_row, pairs, th.alpha_max)
    return _Composite.apply(w, feats, pairs, n_pixels).reshape(Bn, height * width, C + 2)


@torch.no_grad()
def pair_counts(proj, width: int, height: int, th: Thresholds) -> tuple[int, int, int]:
    """(Gaussian, pixel) pair counts of B renders: (in the alpha >= alpha_min ellipses, expanded after the
    depth-slab culling, composited after the alpha skip and the transmittance stop)."""
    runs = _ellipse_runs(proj, width, height, th)
    in_ellipses = int((runs.x1 - runs.x0).clamp(min=0).sum())
    pairs = _pixel_pairs(runs, proj.depths.shape[0] * width * height, th, transpose=False)
    return in_ellipses, pairs.n_expanded, len(pairs.run)
