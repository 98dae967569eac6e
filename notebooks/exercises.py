"""The checks of the notebooks' "implement it yourself" exercises.

Each `check_*` takes your function, runs it on a few named cases against an independent computation (a brute
force, a closed form, a known answer, or the package's own function where the exercise is to rebuild it) and
raises AssertionError with a message that says what is wrong; when every case passes it prints "correct: ...".
Each `reference_*` is one correct answer (the notebooks show the same code inline, to read after trying).
Every check takes well under a second on one CPU thread.

    exercise                          notebook                      check
    bilinear sampling of one plane    02_triplane_field             check_bilinear_sample
    farthest point sampling           04_alternating_attention      check_farthest_points
    Umeyama's similarity fit          06_nocs_and_pose_heads        check_similarity_fit
    the symmetric NOCS loss           07_losses                     check_symmetric_nocs_loss
    the IoU of axis-aligned boxes     09_evaluate                   check_aligned_box_iou
    the paired bootstrap              11_does_the_field_help        check_paired_bootstrap

The notebooks import this file from their own folder (they run with notebooks/ as the working directory).
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

# --------------------------------------------------------------------------------------------------
# Shared helpers
# --------------------------------------------------------------------------------------------------


def _call(fn, case: str, *args, _hint: str = "", **kwargs):
    """fn(*args, **kwargs); an exception inside it becomes an AssertionError that names the case (and _hint)."""
    try:
        return fn(*args, **kwargs)
    except NotImplementedError:
        raise AssertionError(
            "your function still raises NotImplementedError: delete that line and write its body"
        ) from None
    except Exception as e:  # the student's bug: say where it happened, keep the original error
        raise AssertionError(f"your function raised {type(e).__name__} on {case}: {e}{_hint}") from e


def _expect_shape(out, expected: tuple, what: str) -> None:
    got = tuple(np.shape(out))
    assert got == expected, f"your function returns shape {got}; expected {expected}: {what}"


def _np(x) -> np.ndarray:
    """x as a float64 numpy array (from a tensor, with or without grad, or anything array-like)."""
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def _fmt(x, digits: int = 4) -> str:
    a = _np(x)
    return f"{float(a):.{digits}f}" if a.ndim == 0 else np.array2string(a, precision=digits, suppress_small=True)


# --------------------------------------------------------------------------------------------------
# 1. Bilinear sampling of one plane (notebook 02)
# --------------------------------------------------------------------------------------------------


def reference_bilinear_sample(plane: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Bilinear read of one plane at K continuous points, with border padding.

    plane: (C, R, R), [channel, row j, column i]; texel [j, i] has its centre at
      (u, v) = ((i + 0.5)/R - 0.5, (j + 0.5)/R - 0.5): u picks the column, v the row.
    uv: (K, 2) the points' (u, v), any values (beyond the outermost texel centres the edge value is held).
    Returns (K, C).
    """
    C, R, _ = plane.shape
    s = ((uv + 0.5) * R - 0.5).clamp(0, R - 1)  # (K, 2) continuous (column, row); the clamp is border padding
    lo = s.floor().long()
    hi = (lo + 1).clamp(max=R - 1)  # at the last centre the upper neighbour is the texel itself
    a, b = (s - lo).unbind(-1)  # (K,) each: the weight of the upper column, of the upper row
    a, b = a[:, None], b[:, None]

    def texel(j, i):  # (K, C): texel [row j, column i] of every point
        return plane[:, j, i].T

    return (
        (1 - a) * (1 - b) * texel(lo[:, 1], lo[:, 0])
        + a * (1 - b) * texel(lo[:, 1], hi[:, 0])
        + (1 - a) * b * texel(hi[:, 1], lo[:, 0])
        + a * b * texel(hi[:, 1], hi[:, 0])
    )


def grid_sample_read(plane: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """The package's read (`model.sample_triplane` for one plane): grid_sample at grid coordinate 2 (u, v), the
    cube [-0.5, 0.5] mapped to [-1, 1], align_corners=False, padding_mode="border". plane (C, R, R), uv (K, 2)."""
    grid = (2 * uv).view(1, 1, -1, 2)  # grid x = u indexes the columns, grid y = v the rows
    out = F.grid_sample(plane[None], grid, mode="bilinear", padding_mode="border", align_corners=False)
    return out[0, :, 0].T  # (1, C, 1, K) -> (K, C)


def check_bilinear_sample(fn) -> None:
    """Check fn(plane (C, R, R), uv (K, 2)) -> (K, C) against grid_sample with the package's convention."""
    g = torch.Generator().manual_seed(0)
    R, C = 4, 3
    plane = torch.randn(C, R, R, generator=g, dtype=torch.float64)
    centre = lambda i: (i + 0.5) / R - 0.5  # texel i's centre along an axis
    clamp = "; at the last texel centre and beyond it the upper neighbour is the edge texel: clamp the indices to [0, R - 1]"
    uv = 0.7 * (torch.rand(5, 2, generator=g, dtype=torch.float64) - 0.5)  # inside the outermost centres
    out = _call(fn, "5 points", plane, uv, _hint=clamp)
    _expect_shape(out, (5, C), f"(K, C) = (5, {C}), one row of C channels per point")

    for j, i in [(1, 2), (0, 3), (3, 0)]:  # at a texel's centre the read is that texel, whatever the weights
        case = f"the centre of texel [row {j}, column {i}], (u, v) = ({centre(i)}, {centre(j)})"
        got = _np(_call(fn, case, plane, torch.tensor([[centre(i), centre(j)]], dtype=torch.float64), _hint=clamp)[0])
        if np.allclose(got, plane[:, j, i].numpy(), atol=1e-9):
            continue
        if np.allclose(got, plane[:, i, j].numpy(), atol=1e-9):
            hint = "that is texel [row i, column j]: u (the first coordinate) picks the column, v the row"
        else:
            hint = "texel [j, i] has its centre at ((i + 0.5)/R - 0.5, (j + 0.5)/R - 0.5) (align_corners=False)"
        raise AssertionError(f"wrong value at {case}: got {_fmt(got)}, expected that texel's value "
                             f"{_fmt(plane[:, j, i])}; {hint}")  # fmt: skip

    mid = torch.tensor([[0.0, 0.0]], dtype=torch.float64)  # the cube's centre: between texels 1 and 2 on both axes
    got, want = _np(_call(fn, "(u, v) = (0, 0)", plane, mid)[0]), plane[:, 1:3, 1:3].mean((1, 2)).numpy()
    assert np.allclose(got, want, atol=1e-9), (
        f"wrong value at (u, v) = (0, 0), midway between the centres of texels [1, 1], [1, 2], [2, 1], [2, 2]: "
        f"got {_fmt(got)}, expected their mean {_fmt(want)}"
    )

    for u, v, j, i, where in [
        (0.7, centre(1), 1, R - 1, "u = 0.7, outside the cube to the right"),
        (centre(2), -0.6, 0, 2, "v = -0.6, outside the cube above the first row"),
        (0.49, -0.49, 0, R - 1, "(u, v) = (0.49, -0.49), inside the cube but beyond the outermost centres"),
    ]:
        got = _np(_call(fn, where, plane, torch.tensor([[u, v]], dtype=torch.float64), _hint=clamp)[0])
        assert np.allclose(got, plane[:, j, i].numpy(), atol=1e-9), (
            f"fails at {where}: got {_fmt(got)}, expected the edge texel [{j}, {i}]'s value {_fmt(plane[:, j, i])}: "
            "border padding holds the edge value (clamp the continuous index to [0, R - 1] before splitting it)"
        )

    for R2 in (4, 7):  # random points, some outside the cube, and a second resolution
        plane2 = torch.randn(C, R2, R2, generator=g, dtype=torch.float64)
        uv = torch.rand(200, 2, generator=g, dtype=torch.float64) * 1.3 - 0.65
        got = _call(fn, f"200 random points on a {R2} x {R2} plane", plane2, uv, _hint=clamp)
        _expect_shape(got, (200, C), f"(K, C) = (200, {C})")
        err = float(np.abs(_np(got) - grid_sample_read(plane2, uv).numpy()).max())
        assert err < 1e-9, (
            f"wrong values at 200 random points of a {R2} x {R2} plane: largest difference from grid_sample "
            f"(align_corners=False, border padding, grid coordinate 2 (u, v)) is {err:.3g}"
        )
    print(
        "correct: your read equals grid_sample(plane, 2 (u, v), align_corners=False, padding_mode='border'), the "
        "package's convention, at texel centres, between them and outside the cube"
    )


# --------------------------------------------------------------------------------------------------
# 2. Farthest point sampling (notebook 04)
# --------------------------------------------------------------------------------------------------


def reference_farthest_points(points: torch.Tensor, m: int) -> torch.Tensor:
    """Farthest point sampling: the indices (m,) int64 of m of the points (N, 3), m <= N, in the order taken.

    Start from the point nearest the centroid (as `model.farthest_point_sample`); then repeatedly take the point
    whose distance to its nearest taken point is largest.
    """
    cur = int((points - points.mean(0)).square().sum(1).argmin())
    dist = torch.full((len(points),), float("inf"), dtype=points.dtype)  # squared distance to the nearest taken
    taken = []
    for _ in range(m):
        taken.append(cur)
        dist = torch.minimum(dist, (points - points[cur]).square().sum(1))  # the new point may be the nearest
        cur = int(dist.argmax())  # a taken point has distance 0, so it is never taken again
    return torch.tensor(taken)


def brute_force_farthest_points(points: np.ndarray, m: int) -> list[int]:
    """Greedy maximin written from its definition: all pairwise distances, then m times the candidate whose
    nearest taken point is farthest. points (N, 3); start: the point nearest the centroid."""
    D = np.sqrt(((points[:, None] - points[None]) ** 2).sum(-1))  # (N, N)
    taken = [int(np.argmin(((points - points.mean(0)) ** 2).sum(1)))]
    while len(taken) < m:
        rest = [j for j in range(len(points)) if j not in taken]
        taken.append(max(rest, key=lambda j: min(D[j, k] for k in taken)))
    return taken


def check_farthest_points(fn) -> None:
    """Check fn(points (N, 3), m) -> (m,) indices against a brute-force greedy maximin and the package."""
    from legau_min.model import farthest_point_sample

    rng = np.random.default_rng(0)
    blobs = np.concatenate([rng.normal(c, 0.05, (15, 3)) for c in ([0, 0, 0], [1, 0, 0], [0, 1, 0.5])])
    sphere = rng.normal(size=(30, 3))
    sphere /= np.linalg.norm(sphere, axis=1, keepdims=True)
    cases = [
        ("50 random points in a unit cube, m = 12", rng.uniform(size=(50, 3)), 12),
        ("three blobs of 15 points, m = 6", blobs, 6),
        ("30 points on a sphere, m = 10", sphere, 10),
    ]
    for name, P, m in cases:
        pts = torch.tensor(P)
        out = _call(fn, name, pts, m)
        _expect_shape(out, (m,), f"(m,) = ({m},), one index per point taken")
        got = np.asarray(out.detach().cpu() if isinstance(out, torch.Tensor) else out)
        assert got.dtype.kind in "iu", f"your function returns {got.dtype} values; expected integer indices"
        got = [int(k) for k in got]
        twice = [k for k in set(got) if got.count(k) > 1]
        assert not twice, (
            f"on {name}, point {twice[0]} is taken twice: a taken point is at distance 0 from the taken set and must "
            "never be farthest; keep, for every point, its distance to its NEAREST taken point (a running minimum "
            "over all the points taken, not the distance to the last one, nor a sum)"
        )
        want = brute_force_farthest_points(P, m)
        assert got[0] == want[0], (
            f"on {name}, your first index is {got[0]}; expected {want[0]}, the point nearest the centroid "
            "(the package's start, `model.farthest_point_sample`)"
        )
        k = next((k for k in range(m) if got[k] != want[k]), None)
        assert k is None, (
            f"on {name}, your point number {k} (counting from 0) is {got[k]}; expected {want[k]}, the point whose "
            f"distance to its nearest taken point is largest (brute force). Yours: {got}; expected: {want}"
        )
        pkg = farthest_point_sample(pts[None], m)[0].tolist()
        assert got == pkg, f"on {name}, yours {got} differs from model.farthest_point_sample's {pkg}"
    P = rng.uniform(size=(8, 3))
    got = _call(fn, "m = N = 8", torch.tensor(P), 8)
    assert sorted(int(k) for k in got) == list(range(8)), (
        f"with m = N = 8 every point must be taken exactly once; got {[int(k) for k in got]}"
    )
    print("correct: your points are the greedy maximin's (brute force) and the package's, in the same order")


# --------------------------------------------------------------------------------------------------
# 3. Umeyama's similarity fit (notebook 06)
# --------------------------------------------------------------------------------------------------


def reference_similarity_fit(src: np.ndarray, dst: np.ndarray):
    """Least-squares similarity dst ~ scale R src + t (Umeyama 1991), with the reflection fix.

    src, dst: (N, 3) corresponding points (src not all on one line). Returns scale (float), R (3, 3) with det +1,
    t (3,).
    """
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    U, D, Vt = np.linalg.svd(xd.T @ xs / len(src))  # the (3, 3) cross-covariance: dst rows against src columns
    # the reflection fix: det U det V^T, never det(cov), which is 0 for a planar src
    S = np.diag([1.0, 1.0, np.sign(np.linalg.det(U) * np.linalg.det(Vt))])
    R = U @ S @ Vt
    scale = np.trace(np.diag(D) @ S) / (xs**2).sum(1).mean()  # over src's variance
    return float(scale), R, mu_d - scale * R @ mu_s


def _similarity_errors(fit, s, R, t) -> tuple[float, float, float]:
    scale, R_f, t_f = fit
    return abs(float(scale) - s), float(np.abs(_np(R_f) - R).max()), float(np.abs(_np(t_f) - t).max())


def check_similarity_fit(fn) -> None:
    """Check fn(src (N, 3), dst (N, 3)) -> (scale, R (3, 3), t (3,)) on exact similarities, a planar src, a mirror
    image and noisy points (against `geometry.umeyama`)."""
    from legau_min.geometry import random_rotation, umeyama

    rng = np.random.default_rng(0)
    R0, t0, s0 = random_rotation(rng), np.array([0.1, -0.2, 1.5]), 0.3
    src = rng.normal(size=(50, 3)) * [0.3, 0.2, 0.1]
    out = _call(fn, "50 points", src, s0 * src @ R0.T + t0)
    assert isinstance(out, tuple | list) and len(out) == 3, "your function must return three things: scale, R, t"
    _expect_shape(out[0], (), "scale is one number")
    _expect_shape(out[1], (3, 3), "R is (3, 3)")
    _expect_shape(out[2], (3,), "t is (3,)")

    planar = np.c_[rng.uniform(-0.5, 0.5, (40, 2)), np.zeros(40)]  # z = 0 exactly: det of the covariance is 0
    for name, P in [("50 points in 3D", src), ("40 points in the plane z = 0, where det(covariance) = 0", planar)]:
        case = f"dst = {s0} R src + t exactly, {name}"
        fit = _call(fn, case, P, s0 * P @ R0.T + t0)
        det = float(np.linalg.det(_np(fit[1])))
        if abs(det - 1) > 1e-6:
            why = ("a reflection, not a rotation: apply the reflection fix, S = diag(1, 1, sign(det U det V^T))"
                   if det < -0.5 else
                   "a rotation has det +1. The fix is S = diag(1, 1, sign(det U det V^T)): the sign of det(covariance) "
                   "says nothing when src is planar (it is 0 here)")  # fmt: skip
            raise AssertionError(f"on {case}, your R has det {det:.2f}: {why}")
        ds, dR, dt = _similarity_errors(fit, s0, R0, t0)
        if dR > 1e-6 and np.abs(_np(fit[1]) - R0.T).max() < 1e-6:
            raise AssertionError(
                f"on {case}, your R is the transpose of the true rotation: for dst ~ s R src the cross-covariance "
                "is sum (dst - mu_dst)(src - mu_src)^T (dst on the left), and R = U S V^T"
            )
        assert dR < 1e-6, f"on {case}, your R is off by up to {dR:.3g} (entry-wise); it should be exact"
        assert ds < 1e-6, (
            f"on {case}, your scale is {float(fit[0]):.4f}; expected {s0}: trace(D S) over the variance of src "
            "(the mean squared distance of the centred src points)"
        )
        assert dt < 1e-6, f"on {case}, your t is {_fmt(fit[2])}; expected {_fmt(t0)} = mu_dst - scale R mu_src"

    mirror = src * [-1.0, 1.0, 1.0]  # no rotation maps src onto its mirror image
    fit = _call(fn, "a mirror image", src, mirror)
    det = float(np.linalg.det(_np(fit[1])))
    assert det > 0.5, (
        f"for dst = src mirrored in the plane x = 0, your R has det {det:.2f}: a reflection, not a rotation. When "
        "U V^T is a reflection, the best rotation flips the last singular direction: S = diag(1, 1, -1)"
    )
    s_p, R_p, t_p = umeyama(src, mirror)
    ds, dR, dt = _similarity_errors(fit, s_p, R_p, t_p)
    assert max(ds, dR, dt) < 1e-6, (
        f"for dst = src mirrored in the plane x = 0, your fit differs from geometry.umeyama's (scale by {ds:.3g}, "
        f"R by {dR:.3g}, t by {dt:.3g}): with S = diag(1, 1, -1), scale = trace(D S) / var(src)"
    )

    dst = 0.7 * src @ R0.T + t0 + rng.normal(0, 0.02, src.shape)
    fit = _call(fn, "noisy points", src, dst)
    s_p, R_p, t_p = umeyama(src, dst)
    ds, dR, dt = _similarity_errors(fit, s_p, R_p, t_p)
    assert max(ds, dR, dt) < 1e-8, (
        f"on noisy points (scale 0.7, noise 0.02), your fit differs from geometry.umeyama's: scale by {ds:.3g}, "
        f"R by {dR:.3g}, t by {dt:.3g}"
    )
    print("correct: exact on a 3D and a planar point set, a proper rotation for a mirror image, and "
          "geometry.umeyama's fit on noisy points")  # fmt: skip


# --------------------------------------------------------------------------------------------------
# 4. The symmetric NOCS loss (notebook 07)
# --------------------------------------------------------------------------------------------------


def reference_symmetric_nocs_loss(pred: torch.Tensor, gt: torch.Tensor, beta: float = 0.1) -> torch.Tensor:
    """Smooth-L1 NOCS loss of y-symmetric objects: a scalar.

    pred, gt: (B, N, 3) NOCS in [0, 1]. Each sample's ground truth is first turned about the y axis through NOCS
    0.5 by the angle that fits the prediction best (least squares, closed form), then compared by Smooth-L1
    (beta); the mean over samples, points and coordinates.
    """
    p, g = pred.detach() - 0.5, gt - 0.5  # the symmetry axis passes through the cube's centre
    A = (p[..., 0] * g[..., 0] + p[..., 2] * g[..., 2]).sum(-1)  # (B,): one angle per sample
    B = (p[..., 0] * g[..., 2] - p[..., 2] * g[..., 0]).sum(-1)
    theta = torch.atan2(B, A)[:, None]  # (B, 1); atan2 keeps the quadrant, atan(B / A) does not
    c, s = torch.cos(theta), torch.sin(theta)
    turned = torch.stack([c * g[..., 0] + s * g[..., 2], g[..., 1], -s * g[..., 0] + c * g[..., 2]], -1) + 0.5
    return F.smooth_l1_loss(pred, turned, beta=beta)


def turn_about_y(nocs: np.ndarray, degrees: float) -> np.ndarray:
    """NOCS (N, 3) turned about the y axis through NOCS 0.5: R_y g = (c gx + s gz, gy, -s gx + c gz)."""
    a = math.radians(degrees)
    R = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    return (nocs - 0.5) @ R.T + 0.5


def _turned_y(g: np.ndarray, th: np.ndarray) -> np.ndarray:
    """(k, N, 3): the centred NOCS g (N, 3) turned about y by each of the k angles th (radians)."""
    c, s = np.cos(th)[:, None], np.sin(th)[:, None]
    y = np.broadcast_to(g[:, 1], (len(th), len(g)))
    return np.stack([c * g[:, 0] + s * g[:, 2], y, -s * g[:, 0] + c * g[:, 2]], -1)


def brute_force_symmetric_loss(pred: np.ndarray, gt: np.ndarray, beta: float) -> float:
    """The loss by search: per sample, the angle minimising the summed squared distance (every 0.5 degrees, then
    every 0.0005 degrees around the best), the Smooth-L1 at that angle; the mean over samples. pred, gt (B, N, 3)."""
    losses = []
    for p, g in zip(pred - 0.5, gt - 0.5, strict=True):
        sq = lambda th, g=g, p=p: ((_turned_y(g, th) - p) ** 2).sum((1, 2))  # (k,) summed squared distances
        th = np.radians(np.arange(0, 360, 0.5))
        th = th[np.argmin(sq(th))] + np.radians(np.linspace(-0.5, 0.5, 2001))
        r = np.abs(_turned_y(g, th[[np.argmin(sq(th))]])[0] - p)
        losses.append(np.where(r < beta, 0.5 * r**2 / beta, r - 0.5 * beta).mean())
    return float(np.mean(losses))


def check_symmetric_nocs_loss(fn) -> None:
    """Check fn(pred (B, N, 3), gt (B, N, 3), beta) -> scalar against turned copies, a brute-force angle search
    and `losses.nocs_loss(..., ["y-cone"] * B)`."""
    from legau_min.losses import nocs_loss

    rng = np.random.default_rng(0)
    phi = rng.uniform(-0.6 * math.pi, 0.4 * math.pi, (2, 80))  # the visible half of a can, two samples
    gt = np.stack([0.3 * np.cos(phi), rng.uniform(-0.3, 0.3, phi.shape), 0.3 * np.sin(phi)], -1) + 0.5
    T = lambda x: torch.tensor(x)
    out = _call(fn, "two samples", T(gt), T(gt))
    _expect_shape(out, (), "a scalar (0-dim tensor): the mean over samples, points and 3 coordinates")

    plain = lambda pred: float(F.smooth_l1_loss(T(pred), T(gt[:1]), beta=0.1))
    for deg in (40.0, 150.0):
        pred = turn_about_y(gt[0], deg)[None]
        got = float(_call(fn, f"a turn of {deg:.0f} degrees", T(pred), T(gt[:1])))
        if abs(got) < 1e-9:
            continue
        if abs(got - plain(pred)) < 1e-9:
            hint = ("that is the plain loss against the unturned ground truth: for a y-symmetric object every turn "
                    "about y is correct, so turn the ground truth by the best angle first")  # fmt: skip
        elif deg > 90:
            hint = ("beyond 90 degrees A = sum(px gx + pz gz) < 0, and atan(B / A) is off by 180 degrees: use "
                    "atan2(B, A)")  # fmt: skip
        else:
            hint = ("turn the centred ground truth g = gt - 0.5 by theta = atan2(B, A) as R_y(theta) g = "
                    "(c gx + s gz, gy, -s gx + c gz), then add 0.5 back")  # fmt: skip
        raise AssertionError(
            f"wrong value for a prediction that is the ground truth turned by {deg:.0f} degrees about y (no noise): "
            f"got {got:.4g}, expected 0; {hint}"
        )

    pred = np.stack([turn_about_y(gt[0], 30.0), turn_about_y(gt[1], -100.0)]) + rng.normal(0, 0.03, gt.shape)
    for beta in (0.1, 0.02):
        case = f"a batch of two noisy samples turned by 30 and -100 degrees, beta = {beta}"
        got = float(_call(fn, case, T(pred), T(gt), beta=beta))
        want = brute_force_symmetric_loss(pred, gt, beta)
        assert abs(got - want) < 1e-4 * want, (
            f"wrong value for {case}: got {got:.6f}, expected {want:.6f} (a brute-force search over angles, per "
            "sample). Each sample needs its own angle (sums over its own points), and the loss is Smooth-L1 with "
            "this beta, the mean over samples, points and coordinates"
        )
        pkg = float(nocs_loss(T(pred), T(gt), ["y-cone"] * 2, beta=beta))
        assert abs(got - pkg) < 1e-9, f"on {case}, yours {got:.8f} differs from losses.nocs_loss's {pkg:.8f}"
    print("correct: zero for turned copies (also beyond 90 degrees), and the brute-force search's and "
          "losses.nocs_loss's value on a noisy batch")  # fmt: skip


# --------------------------------------------------------------------------------------------------
# 5. The exact IoU of two axis-aligned boxes (notebook 09)
# --------------------------------------------------------------------------------------------------


def reference_aligned_box_iou(c1: np.ndarray, s1: np.ndarray, c2: np.ndarray, s2: np.ndarray) -> np.ndarray:
    """Exact 3D IoU (B,) of B pairs of axis-aligned boxes.

    c1, c2: (B, 3) centres; s1, s2: (B, 3) side lengths (whole sides, not halves).
    """
    lo = np.maximum(c1 - s1 / 2, c2 - s2 / 2)
    hi = np.minimum(c1 + s1 / 2, c2 + s2 / 2)
    inter = np.clip(hi - lo, 0, None).prod(-1)  # per-axis overlap, 0 where the boxes are apart along that axis
    return inter / (s1.prod(-1) + s2.prod(-1) - inter)


def grid_count_iou(c1, s1, c2, s2, n: int = 80) -> float:
    """IoU estimated by counting the centres of an n^3 grid over the boxes' joint bounding box that fall in both
    against those in either. One pair: c, s (3,)."""
    lo, hi = np.minimum(c1 - s1 / 2, c2 - s2 / 2), np.maximum(c1 + s1 / 2, c2 + s2 / 2)
    axes = [lo[k] + (np.arange(n) + 0.5) * (hi[k] - lo[k]) / n for k in range(3)]
    inside = [
        (np.abs(a[:, None] - np.array([c1[k], c2[k]])) <= np.array([s1[k], s2[k]]) / 2) for k, a in enumerate(axes)
    ]
    a = inside[0][:, None, None, 0] & inside[1][None, :, None, 0] & inside[2][None, None, :, 0]
    b = inside[0][:, None, None, 1] & inside[1][None, :, None, 1] & inside[2][None, None, :, 1]
    return float((a & b).sum() / (a | b).sum())


def check_aligned_box_iou(fn) -> None:
    """Check fn(c1, s1, c2, s2) -> (B,) on named cases with known answers, a grid count and `metrics.iou_3d`."""
    from legau_min.metrics import iou_3d

    one = np.ones(3)
    cases = [  # name, c1, s1, c2, s2, expected, how the expected value comes about, a likely cause if wrong
        ("two aligned unit cubes offset by 0.5 along x", [0, 0, 0], one, [0.5, 0, 0], one, 1 / 3,
         "1/3: intersection 0.5 over union 1 + 1 - 0.5",
         "the union is vol1 + vol2 - intersection; the sizes are whole sides, so a half-extent is size / 2"),
        ("two identical boxes", [0.1, 0.2, 0.3], [0.2, 0.4, 0.1], [0.1, 0.2, 0.3], [0.2, 0.4, 0.1], 1.0, "1",
         "the union is vol1 + vol2 - intersection"),
        ("two unit cubes whose faces touch (1.0 apart along x)", [0, 0, 0], one, [1.0, 0, 0], one, 0.0,
         "0: they share a face, no volume", "the overlap along x is min(hi) - max(lo) = 0"),
        ("two unit cubes 2 apart along both x and y", [0, 0, 0], one, [2, 2, 0], one, 0.0,
         "0", "clip each axis's overlap at 0 before multiplying: two negative overlaps make a positive product"),
        ("a 0.2 x 0.3 x 0.1 box inside a unit cube, off its centre", [0.2, -0.1, 0.3], [0.2, 0.3, 0.1],
         [0, 0, 0], one, 0.006, "0.006: the small box's volume over the cube's",
         "the overlap along an axis is min(hi1, hi2) - max(lo1, lo2), never more than the smaller side"),
    ]  # fmt: skip
    c1, s1, c2, s2 = (np.array([c[k] for c in cases], dtype=np.float64) for k in (1, 2, 3, 4))
    out = _call(fn, f"{len(cases)} pairs of boxes", c1, s1, c2, s2)
    _expect_shape(out, (len(cases),), f"(B,) = ({len(cases)},), one IoU per pair of boxes")
    got = _np(out)
    for (name, *_, want, how, hint), g in zip(cases, got, strict=True):
        if abs(g - want) > 1e-9:
            msg = f"fails when the boxes do not overlap ({name})" if want == 0 else f"wrong value for {name}"
            raise AssertionError(f"{msg}: got {g:.4g}, expected {how}; {hint}")

    rng = np.random.default_rng(0)
    c1, c2 = rng.uniform(-0.1, 0.1, (6, 3)), rng.uniform(-0.1, 0.1, (6, 3))
    s1, s2 = rng.uniform(0.1, 0.3, (6, 3)), rng.uniform(0.1, 0.3, (6, 3))
    got = _np(_call(fn, "6 random pairs", c1, s1, c2, s2))
    eye = np.broadcast_to(np.eye(3), (6, 3, 3))
    exact = iou_3d(eye, c1, s1, eye, c2, s2)  # the package's oriented-box IoU with both rotations the identity
    for k in range(6):
        grid = grid_count_iou(c1[k], s1[k], c2[k], s2[k])
        assert abs(got[k] - grid) < 0.02, (
            f"wrong value for random pair {k} (centres {_fmt(c1[k], 3)}, {_fmt(c2[k], 3)}, sizes {_fmt(s1[k], 3)}, "
            f"{_fmt(s2[k], 3)}): got {got[k]:.4f}, a grid count of 80^3 points gives {grid:.4f}"
        )
        assert abs(got[k] - exact[k]) < 1e-9, (
            f"random pair {k}: yours {got[k]:.8f} is close to the grid count but not exactly metrics.iou_3d's "
            f"{exact[k]:.8f}"
        )
    print("correct: touching, disjoint, nested and identical boxes, and random pairs as metrics.iou_3d and a grid "
          "count give them")  # fmt: skip


# --------------------------------------------------------------------------------------------------
# 6. The paired bootstrap over instances (notebook 11)
# --------------------------------------------------------------------------------------------------


def reference_paired_bootstrap(ok_a, ok_b, instance, category, resamples: int = 10_000, seed: int = 0):
    """95 % paired bootstrap interval (lo, mid, hi) of arm a's success rate minus arm b's, instances the unit.

    ok_a, ok_b: (S,) bool, the success of each sample under each arm (the same samples); instance: (S,) int, the
    test instance each sample shows; category: (S,) str, its category. An instance's difference is its success
    rate under a minus under b; mid is the mean over categories of the mean difference of their instances. A
    resample draws, within each category, as many instances as it has, with replacement.
    """
    rng = np.random.default_rng(seed)
    cats = np.unique(category)
    mid, boot = 0.0, np.zeros(resamples)
    for c in cats:
        ids = np.unique(instance[category == c])
        d = np.array([ok_a[instance == i].mean() - ok_b[instance == i].mean() for i in ids])  # one per instance
        mid += d.mean() / len(cats)  # each category weighs the same, as the benchmark's mean over categories
        draw = rng.integers(0, len(d), (resamples, len(d)))  # instances of this category, with replacement
        boot += d[draw].mean(1) / len(cats)
    lo, hi = np.percentile(boot, [2.5, 97.5])
    return float(lo), float(mid), float(hi)


def bootstrap_study(rng, n_instances, samples: int = 10, cats=("camera", "laptop", "mug")):
    """A toy study (ok_a, ok_b, instance, category) with `samples` views per instance whose outcomes mostly agree
    within an instance (each instance is easy or hard for each arm): the case where samples are not the unit."""
    inst = np.repeat(np.arange(n_instances * len(cats)), samples)
    cat = np.repeat(np.array(cats), n_instances * samples)
    p_a = rng.choice([0.05, 0.95], n_instances * len(cats), p=[0.3, 0.7])[inst]
    p_b = rng.choice([0.05, 0.95], n_instances * len(cats), p=[0.4, 0.6])[inst]
    return rng.random(len(inst)) < p_a, rng.random(len(inst)) < p_b, inst, cat


def _as_rates(ok, inst, cat) -> dict:
    """{instance: (category, success rate)}: `ablate.paired_bootstrap`'s input."""
    return {int(i): (str(cat[inst == i][0]), float(ok[inst == i].mean())) for i in np.unique(inst)}


def _interval(fn, case, *args):
    out = _call(fn, case, *args)
    assert isinstance(out, tuple | list | np.ndarray) and len(out) == 3, (
        f"your function returns {type(out).__name__}; expected three numbers (lo, mid, hi)"
    )
    lo, mid, hi = (float(v) for v in out)
    assert np.isfinite([lo, mid, hi]).all() and lo <= hi, (
        f"on {case}, your (lo, mid, hi) = ({lo:.4f}, {mid:.4f}, {hi:.4f}) is not an interval: expected lo <= hi"
    )
    return lo, mid, hi


def check_paired_bootstrap(fn) -> None:
    """Check fn(ok_a, ok_b, instance, category, resamples, seed) -> (lo, mid, hi) on identical arms, a study with
    a fixed difference per category, and against `ablate.paired_bootstrap`."""
    from legau_min.ablate import paired_bootstrap

    rng = np.random.default_rng(0)
    ok, _, inst, cat = bootstrap_study(rng, 8)
    got = _interval(fn, "identical arms", ok, ok.copy(), inst, cat)
    assert max(abs(v) for v in got) < 1e-12, f"for two identical arms the interval must be [0, 0]; got {got}"

    # every instance of a category differs by the same amount: (camera 3 instances, +0.2), (laptop 5, -0.1), (mug 8, 0)
    sizes, diffs = {"camera": 3, "laptop": 5, "mug": 8}, {"camera": 0.2, "laptop": -0.1, "mug": 0.0}
    ok_a, ok_b, inst, cat = [], [], [], []
    for c, n in sizes.items():
        for _ in range(n):
            b = rng.permutation(10) < 4  # 4 of 10 views succeed under b, different views for every instance
            a = b.copy()
            a[rng.choice(np.flatnonzero(~b if diffs[c] >= 0 else b), round(10 * abs(diffs[c])), replace=False)] ^= True
            ok_a.append(a), ok_b.append(b), inst.append(np.full(10, len(inst))), cat.append(np.full(10, c))
    ok_a, ok_b, inst, cat = map(np.concatenate, (ok_a, ok_b, inst, cat))
    want = sum(diffs.values()) / 3
    case = "three categories of 3, 5 and 8 instances whose instances all differ by +0.2, -0.1 and 0"
    lo, mid, hi = _interval(fn, case, ok_a, ok_b, inst, cat)
    assert abs(mid - want) < 1e-12, (
        f"wrong centre (mid) for {case}: got {mid:.4f}, expected {want:.4f} = (0.2 - 0.1 + 0) / 3, the mean over "
        "categories (each weighs the same) of their instances' mean difference, computed on the data, not on a "
        f"resample (the mean over all samples would be {(ok_a.mean() - ok_b.mean()):.4f})"
    )
    assert hi - lo < 1e-12, (
        f"for {case}, the interval must be [mid, mid] = [{want:.4f}, {want:.4f}]: resampling instances within their "
        f"category cannot change the difference; yours is [{lo:.4f}, {hi:.4f}]. Do you resample samples instead "
        "of instances, or instances across categories?"
    )

    widths = []
    for n in (12, 48):
        ok_a, ok_b, inst, cat = bootstrap_study(np.random.default_rng(n), n)
        case = f"3 categories of {n} instances, 10 views each whose outcomes mostly agree within an instance"
        lo, mid, hi = _interval(fn, case, ok_a, ok_b, inst, cat)
        p_lo, p_mid, p_hi = paired_bootstrap(_as_rates(ok_a, inst, cat), _as_rates(ok_b, inst, cat))
        assert abs(mid - p_mid) < 1e-12, f"on {case}, your mid {mid:.4f} is not the observed difference {p_mid:.4f}"
        tol = 0.04 * (p_hi - p_lo)  # about 4 standard errors of two 10,000-resample percentiles
        assert abs(lo - p_lo) < tol and abs(hi - p_hi) < tol, (
            f"on {case}, your interval [{lo:.4f}, {hi:.4f}] is {(hi - lo) / (p_hi - p_lo):.2f} times as wide as "
            f"ablate.paired_bootstrap's [{p_lo:.4f}, {p_hi:.4f}] (the same seed gives the same interval to within "
            "a few percent of its width). Too narrow: are you resampling samples instead of instances? Is it the "
            "95 % interval (the 2.5th and 97.5th percentiles)?"
        )
        widths.append(hi - lo)
    assert 0.35 < widths[1] / widths[0] < 0.7, (
        f"with 4 times as many instances the interval should be about half as wide; yours goes from "
        f"{widths[0]:.4f} to {widths[1]:.4f}"
    )
    print("correct: [0, 0] for identical arms, the observed difference as mid, no width where resampling "
          "instances cannot move it, and ablate.paired_bootstrap's interval, which halves with 4x the instances")  # fmt: skip
