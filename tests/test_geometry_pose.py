"""6D rotations, Umeyama and RANSAC (geometry.py, issue 4), each checked against an independent computation:
plain Gram-Schmidt, noiseless synthetic data with known answers, duplicated points, finite differences and
local optimality of the least-squares cost."""

import numpy as np
import pytest
import torch

from legau_min.geometry import (
    axis_angle_to_matrix,
    matrix_to_rotation_6d,
    pose_from_nocs,
    random_rotation,
    ransac_umeyama,
    rotation_6d_to_matrix,
    rotation_angle_deg,
    umeyama,
)

torch.set_num_threads(1)


def _is_rotation(R, atol):
    R = np.asarray(R, dtype=np.float64)
    eye = np.broadcast_to(np.eye(3), R.shape)
    assert np.abs(np.swapaxes(R, -1, -2) @ R - eye).max() < atol
    assert np.abs(np.linalg.det(R) - 1).max() < atol


def _gram_schmidt(a, b):
    """Textbook Gram-Schmidt of (a, b) -> orthonormal (e1, e2), for one pair of 3-vectors."""
    e1 = a / np.linalg.norm(a)
    e2 = b - (b @ e1) * e1
    return e1, e2 / np.linalg.norm(e2)


# --- 6D ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("y_first", [False, True])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_6d_decodes_to_rotations_for_random_and_badly_scaled_inputs(y_first, dtype):
    rng = np.random.default_rng(0)
    x = rng.standard_normal((500, 6))
    badly = x.copy()
    badly[:100, :3] *= 1e-5  # tiny a1
    badly[100:200, 3:] *= 1e5  # huge a2
    badly[200:300, 3:] = badly[200:300, :3] * 3 + 1e-4 * rng.standard_normal((100, 3))  # nearly parallel
    badly[300:400] *= 1e4
    for inp in (x, badly):
        atol = 1e-5 if dtype == np.float32 else 1e-10
        _is_rotation(rotation_6d_to_matrix(inp.astype(dtype), y_first=y_first), atol)
        _is_rotation(rotation_6d_to_matrix(torch.tensor(inp, dtype=torch.float32), y_first=y_first), 1e-5)


def test_6d_matches_textbook_gram_schmidt_in_both_orders():
    rng = np.random.default_rng(1)
    for a1, a2 in rng.standard_normal((50, 2, 3)):
        R = rotation_6d_to_matrix(np.concatenate([a1, a2]))
        x, y = _gram_schmidt(a1, a2)  # Zhou: x exact, y from a2
        np.testing.assert_allclose(R[:, 0], x, atol=1e-12)
        np.testing.assert_allclose(R[:, 1], y, atol=1e-12)
        np.testing.assert_allclose(R[:, 2], np.cross(x, y), atol=1e-12)
        Ry = rotation_6d_to_matrix(np.concatenate([a1, a2]), y_first=True)
        y, x = _gram_schmidt(a2, a1)  # y exact, x from a1
        np.testing.assert_allclose(Ry[:, 1], a2 / np.linalg.norm(a2), atol=1e-12)  # the y column is exact
        np.testing.assert_allclose(Ry[:, 0], x, atol=1e-12)
        np.testing.assert_allclose(Ry[:, 2], np.cross(x, y), atol=1e-12)


def test_6d_round_trip_is_identity():
    R = random_rotation(np.random.default_rng(2), 200)
    six = matrix_to_rotation_6d(R)
    assert six.shape == (200, 6)
    np.testing.assert_allclose(six[:, :3], R[:, :, 0])  # the 6D is the first two columns
    for y_first in (False, True):
        np.testing.assert_allclose(rotation_6d_to_matrix(six, y_first=y_first), R, atol=1e-12)
        Rt = torch.tensor(R)
        torch.testing.assert_close(
            rotation_6d_to_matrix(matrix_to_rotation_6d(Rt), y_first=y_first), Rt, atol=1e-12, rtol=0
        )


def test_6d_per_sample_order_and_numpy_torch_agree():
    rng = np.random.default_rng(3)
    x = rng.standard_normal((4, 5, 6))
    flag = rng.random((4, 5)) < 0.5
    mixed = rotation_6d_to_matrix(torch.tensor(x), y_first=torch.tensor(flag))
    ref = np.where(flag[..., None, None], rotation_6d_to_matrix(x, True), rotation_6d_to_matrix(x, False))
    np.testing.assert_allclose(mixed.numpy(), ref, atol=1e-12)
    np.testing.assert_allclose(rotation_6d_to_matrix(x, y_first=flag), ref, atol=1e-12)
    with pytest.raises(ValueError, match="batch shape"):
        rotation_6d_to_matrix(x, y_first=flag[0])
    with pytest.raises(ValueError, match="last dimension of 6"):
        rotation_6d_to_matrix(x[..., :5])


def test_6d_is_differentiable():
    x = torch.randn(3, 6, dtype=torch.float64, requires_grad=True)
    for y_first in (False, True, torch.tensor([True, False, True])):
        assert torch.autograd.gradcheck(lambda v, yf=y_first: rotation_6d_to_matrix(v, y_first=yf), (x,))


# --- Umeyama ----------------------------------------------------------------------------------------


def _random_similarity(rng):
    return float(np.exp(rng.uniform(np.log(0.05), np.log(5.0)))), random_rotation(rng), rng.uniform(-1, 1, 3)


def test_umeyama_exact_on_noiseless_data_with_and_without_weights():
    rng = np.random.default_rng(4)
    for _ in range(20):
        s, R, t = _random_similarity(rng)
        src = rng.standard_normal((40, 3)) * rng.uniform(0.1, 2, 3)  # anisotropic cloud
        dst = s * src @ R.T + t
        s2, R2, t2 = umeyama(src, dst)
        assert abs(s2 - s) < 1e-10 * s and np.abs(R2 - R).max() < 1e-10 and np.abs(t2 - t).max() < 1e-10
        # Weights: corrupt 10 points and give them weight 0 -> still exact.
        w = rng.uniform(0.1, 3, 40)
        bad = dst.copy()
        bad[:10] += rng.standard_normal((10, 3))
        w[:10] = 0
        s3, R3, t3 = umeyama(src, bad, w)
        assert abs(s3 - s) < 1e-10 * s and np.abs(R3 - R).max() < 1e-10 and np.abs(t3 - t).max() < 1e-10


def test_umeyama_integer_weights_equal_duplicated_points():
    rng = np.random.default_rng(5)
    src, dst = rng.standard_normal((2, 30, 3))  # unrelated clouds: a genuine least-squares problem
    w = rng.integers(1, 4, 30)
    fit_w = umeyama(src, dst, w.astype(np.float64))
    fit_dup = umeyama(np.repeat(src, w, 0), np.repeat(dst, w, 0))
    for a, b in zip(fit_w, fit_dup):
        np.testing.assert_allclose(a, b, atol=1e-12)


def _cost(src, dst, s, R, t):
    return float(((dst - s * src @ R.T - t) ** 2).sum())


def test_umeyama_reflection_gives_best_proper_rotation():
    rng = np.random.default_rng(6)
    # Planar src mirrored through its own plane: the mirror image is the set itself, so R = I fits exactly;
    # without the det fix Umeyama returns the reflection diag(1, 1, -1).
    src = np.c_[rng.standard_normal((25, 2)), np.zeros(25)]
    dst = src * np.array([1.0, 1.0, -1.0])
    s, R, t = umeyama(src, dst)
    np.testing.assert_allclose(R, np.eye(3), atol=1e-12)
    assert abs(s - 1) < 1e-12 and np.abs(t).max() < 1e-12
    # A generic cloud under a reflection: the answer is a proper rotation and a local minimum of the cost
    # over rotations, scales and translations (checked by brute-force perturbation, not by a formula).
    src = rng.standard_normal((50, 3)) * [1.0, 0.6, 0.3]
    M = random_rotation(rng) @ np.diag([1.0, 1.0, -1.0])
    dst = 0.7 * src @ M.T + [0.1, 0.2, 0.3] + 0.01 * rng.standard_normal((50, 3))
    s, R, t = umeyama(src, dst)
    _is_rotation(R, 1e-12)
    c0 = _cost(src, dst, s, R, t)
    for _ in range(300):
        dR = axis_angle_to_matrix(rng.standard_normal(3), rng.uniform(-0.05, 0.05))
        c = _cost(src, dst, s * (1 + rng.uniform(-0.02, 0.02)), dR @ R, t + rng.uniform(-0.01, 0.01, 3))
        assert c >= c0 - 1e-12
    for R_other in random_rotation(rng, 300):  # and no far-away rotation does better either
        assert _cost(src, dst, s, R_other, t) >= c0


def test_umeyama_batched_torch_matches_numpy_and_is_differentiable():
    rng = np.random.default_rng(7)
    src, dst = rng.standard_normal((2, 3, 20, 3))
    w = rng.uniform(0.5, 2, (3, 20))
    sb, Rb, tb = umeyama(torch.tensor(src), torch.tensor(dst), torch.tensor(w))
    for i in range(3):
        s, R, t = umeyama(src[i], dst[i], w[i])
        np.testing.assert_allclose(sb[i].item(), s, atol=1e-12)
        np.testing.assert_allclose(Rb[i].numpy(), R, atol=1e-12)
        np.testing.assert_allclose(tb[i].numpy(), t, atol=1e-12)
    d = torch.tensor(dst[0], requires_grad=True)
    fn = lambda dd: torch.cat([v.reshape(-1) for v in umeyama(torch.tensor(src[0]), dd)])
    assert torch.autograd.gradcheck(fn, (d,))


def test_umeyama_bad_input_errors():
    rng = np.random.default_rng(8)
    a = rng.standard_normal((10, 3))
    with pytest.raises(ValueError, match="same shape"):
        umeyama(a, a[:9])
    with pytest.raises(ValueError, match="at least 3"):
        umeyama(a[:2], a[:2])
    with pytest.raises(ValueError, match="NaN"):
        umeyama(a, np.where(a > 1, np.nan, a))
    with pytest.raises(ValueError, match=">= 0"):
        umeyama(a, a, -np.ones(10))
    with pytest.raises(ValueError, match="collinear"):
        umeyama(np.outer(np.arange(10.0), [1, 2, 3]), a)
    with pytest.raises(TypeError, match="both"):
        umeyama(torch.tensor(a), a)


# --- RANSAC and the NOCS baseline -------------------------------------------------------------------


def _box_surface_nocs(rng, n, extents):
    """n points on the surface of a box with the given extents (bbox diagonal 1), as NOCS in [0, 1]."""
    half = np.asarray(extents) / 2
    p = rng.uniform(-1, 1, (n, 3)) * half
    face = rng.integers(0, 3, n)
    p[np.arange(n), face] = np.sign(rng.standard_normal(n)) * half[face]
    return p + 0.5


def _scene(seed, n=800, outlier_frac=0.3, kind="dst"):
    """A 0.2 m object at ~0.6 m, 1 mm noise on inliers, `outlier_frac` wrong correspondences."""
    rng = np.random.default_rng(seed)
    ext = rng.uniform(0.4, 1.0, 3)
    ext /= np.linalg.norm(ext)
    nocs = _box_surface_nocs(rng, n, ext)
    s, R, t = 0.2, random_rotation(rng), np.array([0.05, -0.03, 0.6])
    pts = s * (nocs - 0.5) @ R.T + t + 0.001 * rng.standard_normal((n, 3))
    bad = rng.permutation(n)[: int(outlier_frac * n)]
    if kind == "dst":  # points far from where the NOCS says (e.g. another object)
        pts[bad] = t + rng.uniform(-0.2, 0.2, (len(bad), 3))
    else:  # wrong predicted NOCS
        nocs[bad] = rng.uniform(0, 1, (len(bad), 3))
    inl = np.ones(n, bool)
    inl[bad] = False
    return nocs, pts, s, R, t, s * ext, inl


@pytest.mark.parametrize("kind", ["dst", "nocs"])
def test_ransac_recovers_pose_with_30_percent_outliers(kind):
    for seed in range(3):
        nocs, pts, s, R, t, size, inl = _scene(seed, kind=kind)
        s2, R2, t2, mask = ransac_umeyama(nocs - 0.5, pts, seed=seed)
        assert abs(s2 / s - 1) < 0.01
        assert rotation_angle_deg(R, R2) < 0.5
        assert np.linalg.norm(t2 - t) < 0.002
        assert (mask & inl).sum() / inl.sum() > 0.9  # most true inliers kept
        assert (mask & ~inl).sum() < 0.05 * (~inl).sum()  # few outliers let in
        # The plain least-squares fit on the same data misses at least one tolerance: RANSAC is needed.
        s3, R3, t3 = umeyama(nocs - 0.5, pts)
        assert abs(s3 / s - 1) > 0.01 or rotation_angle_deg(R, R3) > 0.5 or np.linalg.norm(t3 - t) > 0.002


def test_ransac_is_seeded_and_takes_torch():
    nocs, pts, *_ = _scene(10)
    a = ransac_umeyama(nocs - 0.5, pts, seed=3)
    b = ransac_umeyama(nocs - 0.5, pts, seed=3)
    for u, v in zip(a, b):
        np.testing.assert_array_equal(u, v)
    c = ransac_umeyama(torch.tensor(nocs - 0.5, dtype=torch.float32), torch.tensor(pts, dtype=torch.float32), seed=3)
    assert c[1].dtype == torch.float32 and c[3].dtype == torch.bool
    np.testing.assert_allclose(c[1].numpy(), a[1], atol=1e-4)
    with pytest.raises(ValueError, match="inliers"):
        ransac_umeyama(nocs - 0.5, pts, seed=0, threshold=1e-9)


def test_pose_from_nocs_recovers_pose_and_size():
    nocs, pts, s, R, t, size, _ = _scene(20, kind="nocs")
    R2, t2, size2, s2, mask = pose_from_nocs(nocs, pts, seed=0)
    assert rotation_angle_deg(R, R2) < 0.5 and np.linalg.norm(t2 - t) < 0.002
    np.testing.assert_allclose(size2, size, rtol=0.01)  # box faces: the 99th percentile is the extent
    np.testing.assert_allclose(np.linalg.norm(size2), s2, rtol=0.01)  # the diagonal is the scale
    with pytest.raises(ValueError, match="add 0.5"):
        pose_from_nocs(nocs - 0.5, pts, seed=0)
