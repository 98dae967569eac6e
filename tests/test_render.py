"""The renderer against independent oracles: trimesh ray casting (rtree) and back-projection."""

import numpy as np
import pytest
import trimesh

from legau_min.geometry import backproject, intrinsics, look_at, pixel_centres, random_rotation
from legau_min.render import render_mesh


def _coloured(mesh, seed=0):
    rng = np.random.default_rng(seed)
    mesh.visual.face_colors = rng.integers(0, 256, (len(mesh.faces), 4), dtype=np.uint8)
    return mesh


def _scene_mesh():
    """Two boxes and a sphere: concave overall, so faces occlude each other."""
    a = trimesh.creation.box((0.6, 0.3, 0.4))
    b = trimesh.creation.box((0.2, 0.5, 0.2))
    b.apply_translation((0.25, 0.2, 0.15))
    c = trimesh.creation.icosphere(subdivisions=2, radius=0.15)
    c.apply_translation((-0.2, 0.1, 0.25))
    m = trimesh.util.concatenate([a, b, c])
    m.apply_translation(-m.bounds.mean(0))
    return _coloured(m)


def _raycast(mesh, R, t, K, W, H):
    """Per-pixel-centre first hit by trimesh's ray-triangle intersector (independent of our z-buffer)."""
    uv = pixel_centres(W, H).reshape(-1, 2)
    d_cam = np.concatenate([(uv - K[:2, 2]) / np.diag(K)[:2], np.ones((len(uv), 1))], 1)
    origin = -R.T @ t
    d_obj = d_cam @ R  # R^T d for each row
    inter = trimesh.ray.ray_triangle.RayMeshIntersector(mesh)
    loc, ray_idx, _ = inter.intersects_location(np.repeat(origin[None], len(uv), 0), d_obj, multiple_hits=True)
    depth = np.full(len(uv), np.inf)
    point = np.zeros((len(uv), 3))
    z = (loc @ R.T + t)[:, 2]
    for r, zz, p in zip(ray_idx, z, loc):
        if zz < depth[r]:
            depth[r], point[r] = zz, p
    hit = np.isfinite(depth)
    return hit.reshape(H, W), np.where(hit, depth, 0).reshape(H, W), point.reshape(H, W, 3)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_ray_casting(seed):
    rng = np.random.default_rng(seed)
    mesh = _scene_mesh()
    R = random_rotation(rng)
    t = np.array([0.03, -0.02, 1.6]) + rng.uniform(-0.05, 0.05, 3)
    W, H = 61, 47  # not square, odd sizes
    K = intrinsics(70.0, 72.0, 29.3, 25.1)
    out = render_mesh(mesh, R, t, K, W, H)
    hit, depth, point = _raycast(mesh, R, t, K, W, H)
    both = hit & out["mask"]
    agree = (hit == out["mask"]).mean()
    assert hit.sum() > 300
    assert agree >= 0.98, agree
    size = np.linalg.norm(mesh.extents)
    assert np.abs(out["depth"][both] - depth[both]).max() < 1e-3 * size
    nocs_ray = point / size + 0.5
    assert np.abs(out["nocs"][both] - nocs_ray[both]).max() < 2e-3


def test_backprojection_recovers_surface():
    """Back-projecting each pixel centre with its rendered depth lands on the surface at the NOCS position."""
    mesh = _scene_mesh()
    R, t = random_rotation(np.random.default_rng(5)), np.array([0.0, 0.0, 1.5])
    K = intrinsics(90.0, 90.0, 32.0, 32.0)
    out = render_mesh(mesh, R, t, K, 64, 64)
    m = out["mask"]
    X_cam = backproject(pixel_centres(64, 64)[m], out["depth"][m].astype(np.float64), K)
    X_obj = (X_cam - t) @ R
    size = np.linalg.norm(mesh.extents)
    assert np.abs(X_obj / size + 0.5 - out["nocs"][m]).max() < 1e-5
    _, dist, _ = trimesh.proximity.closest_point(mesh, X_obj)
    assert dist.max() < 1e-4 * size


def test_occlusion_nearest_wins():
    """A small box in front of a big one: the front box's pixels carry its colour and depth."""
    back = trimesh.creation.box((1.0, 1.0, 0.1))
    front = trimesh.creation.box((0.3, 0.3, 0.1))
    front.apply_translation((0, 0, -0.5))  # nearer the camera (which looks along +z)
    mesh = trimesh.util.concatenate([back, front])
    mesh.visual.face_colors = np.r_[np.tile([255, 0, 0, 255], (12, 1)), np.tile([0, 0, 255, 255], (12, 1))]
    K = intrinsics(50.0, 50.0, 16.0, 16.0)
    out = render_mesh(mesh, np.eye(3), np.array([0, 0, 3.0]), K, 32, 32, shading=False)
    centre = out["rgb"][16, 16]
    assert np.allclose(centre, [0, 0, 1]) and np.isclose(out["depth"][16, 16], 3.0 - 0.55)
    assert np.allclose(out["rgb"][9, 9], [1, 0, 0]) and np.isclose(out["depth"][9, 9], 3.0 - 0.05)


def test_object_frame_light_is_view_independent():
    """With the light fixed in the object frame a face has the same colour from every view."""
    mesh = _coloured(trimesh.creation.box((0.5, 0.5, 0.5)), 3)
    K = intrinsics(60.0, 60.0, 16.0, 16.0)
    colours = {}
    for eye in [(0, 0.5, 2.0), (1.5, 1.0, 1.0), (-1.0, 1.2, 1.6)]:
        Vm = look_at(eye)
        out = render_mesh(mesh, Vm[:3, :3], Vm[:3, 3], K, 32, 32)
        for f in np.unique(out["face"][out["mask"]]):
            c = out["rgb"][out["face"] == f][0]
            if f in colours:
                assert np.allclose(colours[f], c, atol=1e-6)
            colours[f] = c
    assert len(colours) >= 6  # several faces were seen from more than one view


def test_albedo_mode_and_default_material():
    mesh = trimesh.creation.box((0.5, 0.5, 0.5))  # no colours
    K = intrinsics(60.0, 60.0, 16.0, 16.0)
    out = render_mesh(mesh, np.eye(3), np.array([0, 0, 2.0]), K, 32, 32, shading=False)
    assert np.allclose(out["rgb"][out["mask"]], 0.7, atol=1e-6)
    assert np.all(out["rgb"][~out["mask"]] == 0) and np.all(out["depth"][~out["mask"]] == 0)


def test_behind_camera_or_off_image_is_empty():
    mesh = _scene_mesh()
    K = intrinsics(60.0, 60.0, 16.0, 16.0)
    assert not render_mesh(mesh, np.eye(3), np.array([0, 0, -3.0]), K, 32, 32)["mask"].any()
    assert not render_mesh(mesh, np.eye(3), np.array([10.0, 0, 2.0]), K, 32, 32)["mask"].any()


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(K=np.eye(4)), "K must have shape"),
        (dict(K=intrinsics(-5.0, 50, 16, 16)), "positive focal"),
        (dict(K=intrinsics(np.nan, 50, 16, 16)), "NaN"),
        (dict(width=0), "width and height"),
        (dict(R=np.ones((3, 3))), "rotation"),
        (dict(t=np.array([0, 0, np.nan])), "finite"),
        (dict(t=np.zeros(2)), r"\(3,\)"),
    ],
)
def test_bad_input(kwargs, match):
    args = dict(
        mesh=_scene_mesh(),
        R=np.eye(3),
        t=np.array([0, 0, 2.0]),
        K=intrinsics(50.0, 50, 16, 16),
        width=32,
        height=32,
    )
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        render_mesh(**args)


def test_bad_mesh():
    K = intrinsics(50.0, 50, 16, 16)
    empty = trimesh.Trimesh(vertices=np.zeros((3, 3)), faces=np.zeros((0, 3), int))
    with pytest.raises(ValueError, match="no faces"):
        render_mesh(empty, np.eye(3), np.array([0, 0, 2.0]), K, 32, 32)
    bad = trimesh.creation.box()
    bad.vertices[0, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        render_mesh(bad, np.eye(3), np.array([0, 0, 2.0]), K, 32, 32)
