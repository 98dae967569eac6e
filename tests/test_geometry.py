"""Camera and rotation geometry against closed forms and round trips."""

import numpy as np
import pytest
import torch

from legau_min.geometry import (
    BOX_EDGES,
    axis_angle_to_matrix,
    backproject,
    box_corners,
    check_intrinsics,
    crop_intrinsics,
    intrinsics,
    look_at,
    matrix_to_quat,
    pixel_centres,
    project,
    quat_to_matrix,
    random_rotation,
    rotation_angle_deg,
    transform,
)

K = intrinsics(600.0, 590.0, 320.5, 241.0)


def test_project_backproject_identity_numpy_and_torch():
    rng = np.random.default_rng(0)
    p = rng.uniform([-0.3, -0.2, 0.4], [0.3, 0.2, 1.5], (100, 3))
    uv, z = project(p, K)
    assert np.allclose(backproject(uv, z, K), p, atol=1e-12)
    pt, Kt = torch.tensor(p), torch.tensor(K)
    uvt, zt = project(pt, Kt)
    assert torch.allclose(backproject(uvt, zt, Kt), pt, atol=1e-12)
    # batched K broadcasts over the points
    Kb = torch.stack([Kt, Kt * torch.tensor([[2, 1, 1], [1, 2, 1], [1, 1, 1.0]])])
    uvb, _ = project(torch.stack([pt, pt]), Kb)
    assert torch.allclose(uvb[0], uvt) and torch.allclose(uvb[1, :, 0] - Kt[0, 2], 2 * (uvt[:, 0] - Kt[0, 2]))


def test_pixel_centre_convention():
    """The optical axis hits (cx, cy); pixel (i, j) has its centre at (i + 0.5, j + 0.5)."""
    uv, _ = project(np.array([0.0, 0.0, 1.0]), K)
    assert np.allclose(uv, [320.5, 241.0])
    c = pixel_centres(4, 3)
    assert c.shape == (3, 4, 2) and np.allclose(c[0, 0], [0.5, 0.5]) and np.allclose(c[2, 3], [3.5, 2.5])


def test_crop_intrinsics_same_ray():
    """A pixel u in the full image and s (u - x0) in the crop see the same ray."""
    rng = np.random.default_rng(1)
    x0, y0, s = 101.3, 57.8, 64 / 173.0
    Kc = crop_intrinsics(K, x0, y0, s)
    uv = rng.uniform(0, 600, (50, 2))
    ray_full = backproject(uv, np.ones(50), K)
    ray_crop = backproject(s * (uv - [x0, y0]), np.ones(50), Kc)
    assert np.allclose(ray_full, ray_crop, atol=1e-12)


def test_quaternions_round_trip_and_closed_form():
    rng = np.random.default_rng(2)
    R = random_rotation(rng, 200)
    assert np.allclose(R @ np.swapaxes(R, 1, 2), np.eye(3), atol=1e-12) and np.allclose(np.linalg.det(R), 1)
    q = matrix_to_quat(R)
    assert np.allclose(quat_to_matrix(q), R, atol=1e-12)
    assert np.allclose(quat_to_matrix(-3.0 * q), R, atol=1e-12)  # sign and norm do not matter
    # closed form: q = (cos a/2, sin a/2 n) is the rotation by a about n (Rodrigues)
    n, a = np.array([1.0, -2.0, 0.5]) / np.linalg.norm([1.0, -2.0, 0.5]), 1.1
    assert np.allclose(quat_to_matrix(np.r_[np.cos(a / 2), np.sin(a / 2) * n]), axis_angle_to_matrix(n, a))
    qt = torch.tensor(q, requires_grad=True)
    assert torch.allclose(quat_to_matrix(qt), torch.tensor(R), atol=1e-12)


def test_random_rotations_are_uniform():
    """The mean of Haar-uniform rotations is 0 and the angle's density is (1 - cos a) / pi."""
    R = random_rotation(np.random.default_rng(3), 20000)
    assert np.abs(R.mean(0)).max() < 0.02
    ang = np.radians(rotation_angle_deg(np.eye(3), R))
    assert abs(np.mean(ang) - (np.pi / 2 + 2 / np.pi)) < 0.02  # E[a] = pi/2 + 2/pi


def test_rotation_angle_is_clipped_and_exact():
    R = axis_angle_to_matrix([0, 1, 0], np.radians(30))
    assert np.isclose(rotation_angle_deg(np.eye(3), R), 30)
    assert rotation_angle_deg(R, R + 1e-9) == pytest.approx(0, abs=1e-3)  # no NaN near identity


def test_transform_and_look_at():
    rng = np.random.default_rng(4)
    R, t = random_rotation(rng), rng.normal(size=3)
    p = rng.normal(size=(10, 3))
    assert np.allclose(transform(p, R, t), (R @ p.T).T + t)
    M = look_at([1.0, 2.0, 3.0], target=[0.1, 0.0, -0.2])
    target_cam = M[:3, :3] @ np.array([0.1, 0.0, -0.2]) + M[:3, 3]
    assert np.allclose(target_cam[:2], 0, atol=1e-12) and target_cam[2] > 0
    up_cam = M[:3, :3] @ np.array([0, 1.0, 0])
    assert up_cam[1] < 0  # world up appears upward in the image (OpenCV y points down)


def test_box_corners_and_edges():
    c = box_corners([1.0, 2.0, 3.0])
    assert np.allclose(c.min(0), [-0.5, -1, -1.5]) and np.allclose(c.max(0), [0.5, 1, 1.5])
    lengths = sorted(np.linalg.norm(c[a] - c[b]) for a, b in BOX_EDGES)
    assert len(BOX_EDGES) == 12 and np.allclose(lengths, [1] * 4 + [2] * 4 + [3] * 4)


@pytest.mark.parametrize(
    "bad, match",
    [(np.eye(4), "shape"), (intrinsics(0.0, 1, 0, 0), "positive"), (intrinsics(np.inf, 1, 0, 0), "NaN or inf")],
)
def test_bad_intrinsics(bad, match):
    with pytest.raises(ValueError, match=match):
        check_intrinsics(bad)
    with pytest.raises(ValueError, match=match):
        crop_intrinsics(bad, 0, 0, 1)
