"""Tests for legau_min.splat (and its fast path, splat_fast.py, and ply.py) against independent computations.

The oracle is `brute_force` below: written from the paper/gsplat formulas without the package's helpers,
per pixel over *all* Gaussians in depth order, no tiles, no boxes, no radius cut, the same alpha skip and
transmittance stop, a plain front-to-back loop with a running product.
"""

from __future__ import annotations

import math
from functools import partial

import numpy as np
import pytest
import torch

from legau_min import splat, splat_fast
from legau_min.ply import load_ply, save_ply
from legau_min.splat import rasterize, rasterize_tiles

torch.set_num_threads(1)
F64 = torch.float64


# --- the independent oracle ---------------------------------------------------------------------------------


def quat_matrix(q):
    """(N, 4) w-first, normalised here -> (N, 3, 3), written out independently of geometry.quat_to_matrix."""
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            torch.stack([w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            torch.stack([2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)], -1),
            torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z], -1),
        ],
        -2,
    )


def brute_force(means, quats, scales, opacities, colors, viewmat, K, W, H, background=None, near=0.01, eps2d=0.3,
                antialiased=False):  # fmt: skip
    """Reference (color (H, W, C), alpha, depth, depth_accum, stopped (H, W) bool: the pixel hit the
    transmittance stop), one pixel's list at a time (vectorised over pixels, looping over Gaussians front to
    back)."""
    R, t = viewmat[:3, :3], viewmat[:3, 3]
    cam = means @ R.T + t
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    Rq = quat_matrix(quats)
    cov3 = Rq @ torch.diag_embed(scales**2) @ Rq.transpose(1, 2)
    covc = R @ cov3 @ R.T
    u = torch.arange(W, dtype=means.dtype) + 0.5
    v = torch.arange(H, dtype=means.dtype) + 0.5
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    uu, vv = uu.reshape(-1), vv.reshape(-1)
    C = colors.shape[1]
    acc = torch.zeros(H * W, C, dtype=means.dtype)
    acc_z = torch.zeros(H * W, dtype=means.dtype)
    T = torch.ones(H * W, dtype=means.dtype)
    done = torch.zeros(H * W, dtype=torch.bool)
    for i in torch.argsort(cam[:, 2]).tolist():
        x, y, z = cam[i]
        if not z > near:
            continue
        limx_hi, limx_lo = (W - cx) / fx + 0.3 * W / (2 * fx), cx / fx + 0.3 * W / (2 * fx)
        limy_hi, limy_lo = (H - cy) / fy + 0.3 * H / (2 * fy), cy / fy + 0.3 * H / (2 * fy)
        tx = float(min(max(x / z, -limx_lo), limx_hi))
        ty = float(min(max(y / z, -limy_lo), limy_hi))
        J = torch.tensor([[fx / z, 0, -fx * tx / z], [0, fy / z, -fy * ty / z]], dtype=means.dtype)
        cov2 = J @ covc[i] @ J.T
        det0 = torch.linalg.det(cov2)
        cov2 = cov2 + eps2d * torch.eye(2, dtype=means.dtype)
        o = opacities[i]
        if antialiased:
            o = o * torch.sqrt(torch.clamp(det0 / torch.linalg.det(cov2), min=0))
        inv = torch.linalg.inv(cov2)
        mu = torch.stack([fx * x / z + cx, fy * y / z + cy])
        d = torch.stack([mu[0] - uu, mu[1] - vv], -1)
        sigma = 0.5 * torch.einsum("pi,ij,pj->p", d, inv, d)
        alpha = torch.clamp(o * torch.exp(-sigma), max=0.999)
        use = (sigma >= 0) & (alpha >= 1 / 255) & ~done
        next_T = T * (1 - alpha)
        stop = use & (next_T <= 1e-4)
        done = done | stop
        use = use & ~stop
        w = torch.where(use, alpha * T, 0)
        acc = acc + w[:, None] * colors[i]
        acc_z = acc_z + w * z
        T = torch.where(use, next_T, T)
    alpha_img = 1 - T
    color = acc + (T[:, None] * background if background is not None else 0)
    depth = acc_z / torch.clamp(alpha_img, min=1e-10)
    images = color.reshape(H, W, C), alpha_img.reshape(H, W), depth.reshape(H, W), acc_z.reshape(H, W)
    return images + (done.reshape(H, W),)


def look_at(eye, target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), dtype=F64):
    eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, -up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    M = np.eye(4)
    M[:3, :3] = np.stack([x, y, z])
    M[:3, 3] = -M[:3, :3] @ eye
    return torch.tensor(M, dtype=dtype)


def random_scene(seed, N=120, C=3, W=37, H=23, dtype=F64, spread=1.0):
    """Gaussians around the origin seen from ~2 units, some behind the camera and some off-screen."""
    g = torch.Generator().manual_seed(seed)
    means = (torch.rand(N, 3, generator=g, dtype=dtype) - 0.5) * spread
    # a few behind the camera (camera at +z 2 looking at the origin: behind means z_world > 2)
    means[:4] = torch.tensor([0.0, 0.0, 2.5], dtype=dtype) + 0.2 * torch.randn(4, 3, generator=g, dtype=dtype)
    means[4:8, 0] += 1.3  # partly or wholly off-screen to the side
    quats = torch.randn(N, 4, generator=g, dtype=dtype)
    scales = 0.01 + 0.08 * torch.rand(N, 3, generator=g, dtype=dtype)
    opac = 0.05 + 0.9 * torch.rand(N, generator=g, dtype=dtype)
    colors = torch.rand(N, C, generator=g, dtype=dtype)
    viewmat = look_at([0.3, 0.2, 2.0], dtype=dtype)
    f = 1.1 * W
    K = torch.tensor([[f, 0, 0.43 * W], [0, 0.9 * f, 0.6 * H], [0, 0, 1]], dtype=dtype)  # off-centre
    return means, quats, scales, opac, colors, viewmat, K


def assert_images_close(out, ref, atol):
    """Max abs error <= atol on color and alpha; on depth maps relative to the depth scale (z ~ 2 here)."""
    for name, r in zip(("color", "alpha", "depth", "depth_accum"), ref):
        got = getattr(out, name)
        assert got.shape == r.shape, (name, got.shape, r.shape)
        err = (got - r).abs().max().item()
        tol = atol * max(1.0, r.abs().max().item()) if name.startswith("depth") else atol
        assert err <= tol, f"{name}: max error {err:.3g} > {tol:.3g}"


# --- agreement with the brute force -------------------------------------------------------------------------


@pytest.mark.parametrize(
    "seed,C,bg,aa",
    [(0, 1, False, False), (1, 3, True, False), (2, 19, False, True), (3, 3, True, True), (4, 19, True, False)],
)
def test_matches_brute_force(seed, C, bg, aa):
    means, quats, scales, opac, colors, viewmat, K = random_scene(seed, C=C)
    background = torch.rand(C, dtype=F64, generator=torch.Generator().manual_seed(seed)) if bg else None
    out = rasterize(means, quats, scales, opac, colors, viewmat, K, 37, 23, background=background, antialiased=aa)
    ref = brute_force(means, quats, scales, opac, colors, viewmat, K, 37, 23, background=background, antialiased=aa)
    assert_images_close(out, ref, 1e-5)
    assert ref[1].max() > 0.5 and (ref[1] == 0).any()  # the scene draws something and leaves some sky
    assert (out.radii[:4] == 0).all()  # behind the camera: culled


def test_matches_brute_force_float32_and_opaque_stop():
    # Dense, nearly opaque layers so that many pixels hit the transmittance stop (and alpha's 0.999 clamp).
    means, quats, scales, opac, colors, viewmat, K = random_scene(5, N=300, C=3, W=24, H=20, spread=0.4)
    opac = torch.where(torch.arange(300) % 3 == 0, torch.ones(300, dtype=F64), opac)
    ref = brute_force(means, quats, scales * 2, opac, colors, viewmat, K, 24, 20)
    out64 = rasterize(means, quats, scales * 2, opac, colors, viewmat, K, 24, 20)
    assert_images_close(out64, ref, 1e-5)
    out32 = rasterize(*(x.float() for x in (means, quats, scales * 2, opac, colors, viewmat, K)), 24, 20)
    assert_images_close(out32, [r.float() for r in ref[:4]], 1e-5)
    assert ref[4].float().mean() > 0.1  # many pixels hit the transmittance stop


def test_fast_path_matches_tiled_reference_values_and_grads():
    means, quats, scales, opac, colors, viewmat, K = random_scene(6, N=150, C=4, W=40, H=35)
    params = [x.clone().requires_grad_() for x in (means, quats, scales, opac, colors)]
    weights = [torch.rand(s, dtype=F64, generator=torch.Generator().manual_seed(i)) for i, s in
               enumerate([(35, 40, 4), (35, 40), (35, 40)])]  # fmt: skip
    grads = []
    reference = partial(rasterize, reference=True)  # the public entry to the readable tiled renderer
    for fn in (rasterize, rasterize_tiles, reference):
        out = fn(*params, viewmat, K, 40, 35, background=torch.full((4,), 0.3, dtype=F64), tile_size=16)
        loss = (out.color * weights[0]).sum() + (out.depth * weights[1]).sum() + (out.alpha * weights[2]).sum()
        grads.append(torch.autograd.grad(loss, params) + tuple(out))
    for a, b, c in zip(*grads):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9)  # the fast path against the tiled renderer
        torch.testing.assert_close(c, b, rtol=0, atol=0)  # a dispatch check: reference=True is the tiled renderer


def test_image_does_not_depend_on_tile_size_or_depth_slabs(monkeypatch):
    args = random_scene(7, N=80, W=33, H=29)
    ref = rasterize_tiles(*args, 33, 29, tile_size=16)
    for ts in (3, 5, 64):
        out = rasterize_tiles(*args, 33, 29, tile_size=ts)
        torch.testing.assert_close(out.color, ref.color, rtol=0, atol=1e-12)
        torch.testing.assert_close(rasterize(*args, 33, 29, tile_size=ts).color, ref.color, rtol=0, atol=1e-12)
    # the fast path's occlusion culling by depth slabs is exact: any number of slabs, the same image
    dense = random_scene(8, N=250, W=20, H=18, spread=0.3)
    dense = dense[:2] + (dense[2] * 2, torch.ones(250, dtype=F64)) + dense[4:]  # opaque: many pixels stop
    images = []
    for slabs in (1, 3, 4, 9):
        monkeypatch.setattr(splat, "DEPTH_SLABS", slabs)
        images.append(rasterize(*dense, 20, 18))
    assert (images[0].alpha > 1 - 1e-3).float().mean() > 0.1
    for out in images[1:]:
        torch.testing.assert_close(out.color, images[0].color, rtol=0, atol=1e-12)
        torch.testing.assert_close(out.depth, images[0].depth, rtol=0, atol=1e-12)


# --- projection details --------------------------------------------------------------------------------------


def test_projection_constants_closed_form():
    # One isotropic Gaussian on the optical axis: cov2d = (f s / z)^2 + eps2d, radius ceil(3.33 sigma).
    f, s, z = 50.0, 0.02, 2.0
    K = torch.tensor([[f, 0, 16.0], [0, f, 16.0], [0, 0, 1]], dtype=F64)
    one = dict(quats=torch.tensor([[1.0, 0, 0, 0]], dtype=F64), scales=torch.full((1, 3), s, dtype=F64))
    proj = splat.project_gaussians(
        torch.tensor([[[0.0, 0, z]]], dtype=F64), one["quats"][None], one["scales"][None],
        torch.ones(1, 1, dtype=F64), torch.eye(4, dtype=F64)[None], K[None], 32, 32,
    )  # fmt: skip
    var = (f * s / z) ** 2 + 0.3
    torch.testing.assert_close(proj.cov2d[0, 0], torch.tensor([var, 0, var], dtype=F64))
    torch.testing.assert_close(proj.conics[0, 0], torch.tensor([1 / var, 0, 1 / var], dtype=F64))
    assert proj.radii[0, 0].tolist() == [math.ceil(3.33 * math.sqrt(var))] * 2
    torch.testing.assert_close(proj.means2d[0, 0], torch.tensor([16.0, 16.0], dtype=F64))


def test_jacobian_clamp_is_asymmetric_for_off_centre_principal_point():
    # A Gaussian far to the right: its Jacobian uses x/z clamped at (W - cx)/fx + 0.3 W/(2 fx).
    W, H, fx, cx = 40, 30, 20.0, 10.0
    K = torch.tensor([[fx, 0, cx], [0, fx, 15.0], [0, 0, 1]], dtype=F64)
    x, z, s = 5.0, 1.0, 0.05
    mean = torch.tensor([[[x, 0.0, z]]], dtype=F64)
    q = torch.tensor([[[1.0, 0, 0, 0]]], dtype=F64)
    proj = splat.project_gaussians(mean, q, torch.full((1, 1, 3), s, dtype=F64), torch.ones(1, 1, dtype=F64),
                                   torch.eye(4, dtype=F64)[None], K[None], W, H)  # fmt: skip
    xc = (W - cx) / fx + 0.3 * W / (2 * fx)  # 2.0, not x/z = 5
    J = torch.tensor([[fx / z, 0, -fx * xc / z], [0, fx / z, 0]], dtype=F64)
    cov = J @ (s**2 * torch.eye(3, dtype=F64)) @ J.T + 0.3 * torch.eye(2, dtype=F64)
    torch.testing.assert_close(proj.cov2d[0, 0], torch.stack([cov[0, 0], cov[0, 1], cov[1, 1]]))
    torch.testing.assert_close(proj.means2d[0, 0, 0], torch.tensor(fx * x / z + cx, dtype=F64))  # not clamped


# --- gradients -----------------------------------------------------------------------------------------------


def small_scene(seed=11):
    g = torch.Generator().manual_seed(seed)
    N = 6
    means = torch.randn(N, 3, generator=g, dtype=F64) * 0.15
    quats = torch.randn(N, 4, generator=g, dtype=F64)
    scales = 0.05 + 0.05 * torch.rand(N, 3, generator=g, dtype=F64)
    opac = 0.3 + 0.5 * torch.rand(N, generator=g, dtype=F64)
    colors = torch.rand(N, 3, generator=g, dtype=F64)
    K = torch.tensor([[14.0, 0, 6.5], [0, 14.0, 5.0], [0, 0, 1]], dtype=F64)
    return means, quats, scales, opac, colors, look_at([0.2, 0.3, 1.5]), K


@pytest.mark.parametrize("antialiased", [False, True])
def test_gradcheck_float64(antialiased):
    means, quats, scales, opac, colors, viewmat, K = small_scene()
    bg = torch.tensor([0.1, 0.2, 0.3], dtype=F64)

    def f(m, q, s, o, c):
        out = rasterize(m, q, s, o, c, viewmat, K, 12, 10, background=bg, antialiased=antialiased)
        return out.color, out.depth, out.alpha

    inputs = tuple(x.clone().requires_grad_() for x in (means, quats, scales, opac, colors))
    assert f(*inputs)[2].max() > 0.3  # the scene covers part of the image
    # the antialiased variant uses gradcheck's fast mode (random projections of the Jacobian) to stay quick
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=antialiased)


def test_custom_backwards_gradcheck():
    """_Weights and _Composite (hand-written backward passes) against finite differences."""
    means, quats, scales, opac, colors, viewmat, K = random_scene(8, N=40, C=2, W=15, H=12)
    b = [x[None] for x in (means, quats, scales, opac)]
    proj = splat.project_gaussians(*b, viewmat[None], K[None], 15, 12)
    th = splat.thresholds()
    runs = splat_fast._ellipse_runs(proj, 15, 12, th)
    runs = splat_fast.Runs(*(x.detach() for x in runs))
    pairs = splat_fast._pixel_pairs(runs, 15 * 12, th)
    assert len(pairs.run) > 100
    tables = tuple(x.clone().requires_grad_() for x in (runs.centre, runs.a_coef, runs.o_row))
    # keep alpha away from the 0.999 clamp kink: scale o_row down
    assert torch.autograd.gradcheck(
        lambda c, a, o: splat_fast._Weights.apply(c, a, o * 0.5, pairs, th.alpha_max), tables
    )
    w = torch.rand(len(pairs.run), dtype=F64, requires_grad=True)
    feats = torch.rand(len(runs.order), 3, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda w, f: splat_fast._Composite.apply(w, f, pairs, 15 * 12), (w, feats))


def test_weights_backward_equals_autograd_of_running_product():
    # Independent: per pixel, w_k = alpha_k prod_{j<k} (1 - alpha_j) with torch.cumprod, autograd backward.
    means, quats, scales, opac, colors, viewmat, K = random_scene(9, N=60, C=1, W=16, H=14)
    proj = splat.project_gaussians(*(x[None] for x in (means, quats, scales, opac)), viewmat[None], K[None], 16, 14)
    th = splat.thresholds()
    runs = splat_fast.Runs(*(x.detach() for x in splat_fast._ellipse_runs(proj, 16, 14, th)))
    pairs = splat_fast._pixel_pairs(runs, 16 * 14, th)
    tables = [x.clone().requires_grad_() for x in (runs.centre, runs.a_coef, runs.o_row)]
    g = torch.rand(len(pairs.run), dtype=F64)
    (grads_fast,) = [torch.autograd.grad((splat_fast._Weights.apply(*tables, pairs, th.alpha_max) * g).sum(), tables)]
    run, col = pairs.run.long(), pairs.col.long()
    alpha = tables[2][run] * torch.exp(-tables[1][run] * (tables[0][run] - col - 0.5) ** 2)
    alpha = alpha.clamp(max=0.999)
    w = []
    starts, ends = pairs.seg_start.long(), pairs.seg_end.long()
    for s in torch.unique(starts).tolist():
        e = int(ends[s]) + 1
        a = alpha[s:e]
        T = torch.cat([a.new_ones(1), torch.cumprod(1 - a, 0)[:-1]])
        w.append(a * T)
    grads_ref = torch.autograd.grad((torch.cat(w) * g).sum(), tables)
    for a, b in zip(grads_fast, grads_ref):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)


# --- invariances and batching --------------------------------------------------------------------------------


def test_quaternion_sign_and_norm_do_not_matter():
    means, quats, scales, opac, colors, viewmat, K = random_scene(10)
    ref = rasterize(means, quats, scales, opac, colors, viewmat, K, 37, 23)
    for q in (-quats, 3.7 * quats, -0.2 * quats):
        out = rasterize(means, q, scales, opac, colors, viewmat, K, 37, 23)
        torch.testing.assert_close(out.color, ref.color, rtol=0, atol=1e-12)


def quat_mul(a, b):
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        -1,
    )


def test_moving_the_camera_equals_moving_the_scene_back():
    means, quats, scales, opac, colors, viewmat, K = random_scene(12)
    # A rigid motion A of the world: x -> R_A x + t_A. Moving the scene by A and the camera by A too
    # (viewmat' = viewmat A^-1) leaves every camera-frame quantity, hence the image, unchanged.
    qa = torch.tensor([0.8, 0.3, -0.4, 0.2], dtype=F64)
    qa = qa / qa.norm()
    Ra = quat_matrix(qa[None])[0]
    ta = torch.tensor([0.3, -0.5, 1.2], dtype=F64)
    A = torch.eye(4, dtype=F64)
    A[:3, :3], A[:3, 3] = Ra, ta
    ref = rasterize(means, quats, scales, opac, colors, viewmat, K, 37, 23)
    out = rasterize(means @ Ra.T + ta, quat_mul(qa.expand_as(quats), quats), scales, opac, colors,
                    viewmat @ torch.linalg.inv(A), K, 37, 23)  # fmt: skip
    for name in ("color", "alpha", "depth", "means2d"):
        torch.testing.assert_close(getattr(out, name), getattr(ref, name), rtol=0, atol=1e-9)


def test_batched_equals_unbatched():
    scenes = [random_scene(20 + i, N=70, C=5, W=21, H=17) for i in range(3)]
    batched = [torch.stack(x) for x in zip(*scenes)]
    bgs = torch.rand(3, 5, dtype=F64)
    params = [x.clone().requires_grad_() for x in batched[:5]]
    out = rasterize(*params, batched[5], batched[6], 21, 17, background=bgs)
    loss = out.color.square().sum() + out.depth.sum()
    grads = torch.autograd.grad(loss, params)
    for i, sc in enumerate(scenes):
        p1 = [x.clone().requires_grad_() for x in sc[:5]]
        one = rasterize(*p1, sc[5], sc[6], 21, 17, background=bgs[i])
        for name in RasterFields:
            torch.testing.assert_close(getattr(out, name)[i], getattr(one, name), rtol=0, atol=1e-12)
        g1 = torch.autograd.grad(one.color.square().sum() + one.depth.sum(), p1)
        for a, b in zip(grads, g1):
            torch.testing.assert_close(a[i], b, rtol=1e-10, atol=1e-12)
    # one camera shared by every render: the same as passing it B times
    shared = rasterize(*batched[:5], scenes[0][5], scenes[0][6], 21, 17, background=bgs)
    torch.testing.assert_close(shared.color, out.color.detach(), rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="viewmat must have shape"):
        rasterize(*batched[:5], batched[5][:2], batched[6], 21, 17)


RasterFields = ("color", "alpha", "depth", "depth_accum", "radii", "means2d")


# --- degenerate input: defined behaviour, no NaN -------------------------------------------------------------


@pytest.mark.parametrize("antialiased", [False, True])
def test_degenerate_gaussians_are_finite(antialiased):
    means, quats, scales, opac, colors, viewmat, K = random_scene(13, N=30)
    scales[5:10] = 0.0  # points
    quats[10:15] = 0.0  # zero quaternions: identity rotation
    means[15] = torch.tensor([0.3, 0.2, 2.0], dtype=F64)  # exactly at the camera centre
    means[16] = torch.tensor([50.0, 0.0, 0.0], dtype=F64)  # far off-screen
    params = [x.clone().requires_grad_() for x in (means, quats, scales, opac, colors)]
    out = rasterize(*params, viewmat, K, 37, 23, antialiased=antialiased)
    loss = out.color.sum() + out.depth.sum() + out.alpha.sum()
    grads = torch.autograd.grad(loss, params)
    for x in list(out) + list(grads):
        assert torch.isfinite(x.double()).all()
    assert (out.radii[15] == 0).all() and (out.radii[16] == 0).all()
    for g in grads:
        assert (g[15] == 0).all() and (g[16] == 0).all()  # culled Gaussians get zero gradient
    assert (grads[1][10:15] == 0).all()  # zero quaternions get zero gradient
    # the zero quaternion renders as the identity rotation
    q_id = quats.clone()
    q_id[10:15] = torch.tensor([1.0, 0, 0, 0], dtype=F64)
    torch.testing.assert_close(rasterize(means, q_id, scales, opac, colors, viewmat, K, 37, 23,
                                         antialiased=antialiased).color, out.color.detach())  # fmt: skip
    # points: a 0.3 px^2 blob without antialiasing, invisible with it
    only_points = rasterize(means[5:10], quats[5:10], scales[5:10], opac[5:10], colors[5:10], viewmat, K, 37, 23,
                            antialiased=antialiased)  # fmt: skip
    assert (only_points.alpha.max() == 0) == antialiased


def test_culled_and_offscreen_gaussians_change_nothing():
    means, quats, scales, opac, colors, viewmat, K = random_scene(14, N=50)
    means[4:8, 0] += 20.0  # wholly off-screen now (0-3 are behind the camera)
    params = [x.clone().requires_grad_() for x in (means, quats, scales, opac, colors)]
    ref = rasterize(means[8:], quats[8:], scales[8:], opac[8:], colors[8:], viewmat, K, 37, 23)
    out = rasterize(*params, viewmat, K, 37, 23)
    for name in ("color", "alpha", "depth"):
        torch.testing.assert_close(getattr(out, name), getattr(ref, name), rtol=0, atol=1e-12)
    assert (out.radii[:8] == 0).all() and (out.means2d[:4] == 0).all()
    grads = torch.autograd.grad(out.color.sum() + out.depth.sum(), params)
    assert all((g[:8] == 0).all() for g in grads)
    empty = rasterize(means[:4], quats[:4], scales[:4], opac[:4], colors[:4], viewmat, K, 37, 23,
                      background=torch.tensor([0.2, 0.4, 0.6], dtype=F64))  # fmt: skip
    torch.testing.assert_close(empty.color, torch.tensor([0.2, 0.4, 0.6], dtype=F64).expand(23, 37, 3))
    assert (empty.alpha == 0).all() and (empty.depth == 0).all()


# --- bad input -----------------------------------------------------------------------------------------------


def test_bad_input_errors():
    means, quats, scales, opac, colors, viewmat, K = random_scene(15, N=10)
    ok = dict(means=means, quats=quats, scales=scales, opacities=opac, colors=colors, viewmat=viewmat, K=K)

    def call(**kw):
        a = {**ok, **kw}
        return rasterize(a["means"], a["quats"], a["scales"], a["opacities"], a["colors"], a["viewmat"], a["K"],
                         kw.get("width", 8), kw.get("height", 8), background=kw.get("background"),
                         eps2d=kw.get("eps2d", 0.3), near_plane=kw.get("near_plane", 0.01))  # fmt: skip

    cases = [
        (dict(means=means[:, :2]), "means must be"),
        (dict(quats=quats[:5]), "quats must have shape"),
        (dict(scales=scales[:, :2]), "scales must have shape"),
        (dict(opacities=opac[:, None]), "opacities must have shape"),
        (dict(colors=colors[:3]), "colors must have shape"),
        (dict(viewmat=viewmat[:3]), "viewmat must have shape"),
        (dict(K=K[:2]), "K must have shape"),
        (dict(K=torch.zeros(3, 3, dtype=F64)), "positive focal"),
        (dict(width=0), "width must be an integer >= 1"),
        (dict(height=-2), "height must be an integer >= 1"),
        (dict(background=torch.zeros(4, dtype=F64)), "background must have shape"),
        (dict(means=torch.where(torch.arange(10)[:, None] == 3, math.nan, means)), "means contains NaN"),
        (dict(colors=torch.where(torch.arange(10)[:, None] == 3, math.inf, colors)), "colors contains NaN"),
        (dict(K=torch.where(torch.eye(3, dtype=torch.bool), K, math.nan)), "K contains NaN"),
        (dict(scales=-scales), "scales must be >= 0"),
        (dict(opacities=opac + 1), "opacities must lie in"),
        (dict(colors=colors.float()), "colors has dtype"),
        (dict(eps2d=-0.1), "eps2d must be"),
        (dict(near_plane=math.nan), "near_plane must be"),
        (dict(means=means.long()), "floating-point"),
    ]
    for kw, msg in cases:
        with pytest.raises(ValueError, match=msg):
            call(**kw)


# --- .ply round trip -----------------------------------------------------------------------------------------


def test_ply_round_trip_and_layout(tmp_path):
    means, quats, scales, opac, colors, _, _ = random_scene(16, N=25)
    quats = quats / quats.norm(dim=-1, keepdim=True)
    path = tmp_path / "g.ply"
    save_ply(path, means, quats, scales, opac, colors)
    m2, q2, s2, o2, c2 = load_ply(path)
    for a, b in zip((means, quats, scales, opac, colors), (m2, q2, s2, o2, c2)):
        torch.testing.assert_close(b.double(), a, rtol=1e-5, atol=1e-6)
    # The standard 3DGS layout, read back independently with numpy.
    raw = path.read_bytes()
    header, body = raw.split(b"end_header\n", 1)
    names = [line.split()[-1].decode() for line in header.splitlines() if line.startswith(b"property")]
    expect = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
              "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]  # fmt: skip
    assert names == expect
    assert b"format binary_little_endian 1.0" in header and b"element vertex 25" in header
    rec = np.frombuffer(body, dtype="<f4").reshape(25, len(expect))
    o = opac.numpy()
    np.testing.assert_allclose(rec[:, 9], np.log(o / (1 - o)), rtol=1e-5, atol=1e-5)  # opacity as a logit
    np.testing.assert_allclose(rec[:, 10:13], np.log(scales.numpy()), rtol=1e-5, atol=1e-5)  # log scales
    np.testing.assert_allclose(rec[:, 6:9], (colors.numpy() - 0.5) / 0.28209479177387814, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(rec[:, 3:6], 0.0)


def test_ply_extra_channels_and_errors(tmp_path):
    means, quats, scales, opac, colors, _, _ = random_scene(17, N=5, C=7)
    path = tmp_path / "f.ply"
    save_ply(path, means, quats, scales, opac, colors)
    *_, c2 = load_ply(path)
    torch.testing.assert_close(c2.double(), colors, rtol=1e-5, atol=1e-6)  # RGB + 4 extra feature channels
    with pytest.raises(ValueError, match="colors"):
        save_ply(path, means, quats, scales, opac, colors[:, :2])
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"not a ply file")
    with pytest.raises(ValueError, match="ply"):
        load_ply(bad)


def test_dropping_transparent_gaussians_changes_no_pixel_and_no_gradient():
    """drop_transparent keeps the Gaussians with opacity >= 1/255: the image and every gradient equal the full splat's
    (a Gaussian below 1/255 has alpha below it at every pixel, so the rasterizer skips it), and the dropped ones are
    exactly those below the threshold (row 0 keeps its 50 visible ones, row 1 all it has, here 80)."""
    means, quats, scales, opac, colors, viewmat, K = random_scene(5, N=120)
    opac = opac.clone()
    opac[50:] = torch.linspace(0.0, 0.9 / 255, 70, dtype=opac.dtype)  # row 0: 50 visible, 70 never show
    rows = [opac, opac.clone()]
    rows[1][:80] = 0.5  # row 1: 80 visible
    O = torch.stack(rows).requires_grad_()
    M, Q, S, C = (x.expand(2, *x.shape).clone().requires_grad_() for x in (means, quats, scales, colors))
    kept = splat.drop_transparent(O, M, Q, S, C)
    assert kept[0].shape == (2, 80) and int((kept[0][0] >= splat.ALPHA_MIN).sum()) == 50
    full = [rasterize(M[i], Q[i], S[i], O[i], C[i], viewmat, K, 37, 23) for i in range(2)]
    cut = [rasterize(kept[1][i], kept[2][i], kept[3][i], kept[0][i], kept[4][i], viewmat, K, 37, 23) for i in range(2)]
    for a, b in zip(full, cut):
        assert torch.allclose(a.color, b.color, atol=1e-12) and torch.allclose(a.alpha, b.alpha, atol=1e-12)
        assert torch.allclose(a.depth, b.depth, atol=1e-12)
    loss = lambda outs: sum((o.color * torch.arange(3.0, dtype=o.color.dtype)).sum() + o.depth.sum() for o in outs)  # noqa: E731
    g_full = torch.autograd.grad(loss(full), (O, M, Q, S, C))
    g_cut = torch.autograd.grad(loss(cut), (O, M, Q, S, C))
    for a, b in zip(g_full, g_cut):
        assert torch.allclose(a, b, atol=1e-10)
