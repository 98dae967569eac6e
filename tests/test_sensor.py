"""The sensor filter (sensor.py): depth-connected regions against a breadth-first search, the artefacts against
brute force, and the filter on rendered frames with a table and a wall: a clean mask keeps every pixel, a mask
that bleeds onto the wall loses what bled, and a frame beyond repair gets one line."""

from collections import deque

import numpy as np
import pytest

from legau_min.errors import BadInput
from legau_min.geometry import intrinsics
from legau_min.predict import opencv_to_ours
from legau_min.sensor import MIN_POINTS, add_background, apply_artefact, depth_regions, robust_point_mask


def bfs_regions(depth, sel, jump):
    """Regions by breadth-first search over 4-neighbours; label = the smallest flat index in the region."""
    H, W = sel.shape
    lab = np.full((H, W), -1)
    for r0 in range(H):
        for c0 in range(W):
            if not sel[r0, c0] or lab[r0, c0] >= 0:
                continue
            members, q = [(r0, c0)], deque([(r0, c0)])
            lab[r0, c0] = 0
            while q:
                r, c = q.popleft()
                for rr, cc in ((r + 1, c), (r - 1, c), (r, c + 1), (r, c - 1)):
                    if 0 <= rr < H and 0 <= cc < W and sel[rr, cc] and lab[rr, cc] < 0 and \
                            abs(depth[rr, cc] - depth[r, c]) <= jump:  # fmt: skip
                        lab[rr, cc] = 0
                        members.append((rr, cc))
                        q.append((rr, cc))
            first = min(r * W + c for r, c in members)
            for r, c in members:
                lab[r, c] = first
    return lab


def test_depth_regions_equal_a_breadth_first_search():
    rng = np.random.default_rng(0)
    for _ in range(5):
        depth = np.cumsum(rng.normal(0, 0.01, (23, 31)), 1) + rng.choice([0.0, 0.2], (23, 31), p=[0.9, 0.1])
        sel = rng.uniform(size=depth.shape) < 0.8
        assert np.array_equal(depth_regions(depth, sel, 0.015), bfs_regions(depth, sel, 0.015))


def test_artefacts_by_brute_force():
    rng = np.random.default_rng(1)
    mask = np.zeros((40, 50), bool)
    mask[10:30, 12:35] = True
    mask[18:22, 5:12] = True  # a thin part
    depth = np.where(mask, 0.6, 0.0)
    _, dil = apply_artefact(depth, mask, "dilate", 2, rng)
    _, ero = apply_artefact(depth, mask, "erode", 2, rng)
    rr, cc = np.mgrid[0:40, 0:50]
    pts = np.argwhere(mask)
    out = np.argwhere(~mask)
    for r in range(40):
        for c in range(50):
            near_in = ((pts - [r, c]) ** 2).sum(1).min() <= 4  # a disk of radius 2 (skimage's disk: d^2 <= r^2)
            assert dil[r, c] == near_in
            far_out = ((out - [r, c]) ** 2).sum(1).min() > 4
            assert ero[r, c] == (mask[r, c] and far_out)
    _, sh = apply_artefact(depth, mask, "shift", 3, np.random.default_rng(5))
    assert sh.sum() <= mask.sum() and sh.sum() > 0.8 * mask.sum()
    dy, dx = [(a, b) for a in range(-3, 4) for b in range(-3, 4) if np.array_equal(np.roll(mask, (a, b), (0, 1)), sh)][
        0
    ]
    assert round(np.hypot(dy, dx)) == 3  # a rigid shift by 3 px in some direction
    d, m = apply_artefact(depth, mask, "holes", 0.1, rng)
    assert np.array_equal(m, mask) and ((d == 0) & mask).sum() >= 0.1 * mask.sum()
    assert (d[ero] == 0).mean() < 0.5  # the edges lose all their depth, the inside only the holes


def test_unknown_artefact_is_named():
    with pytest.raises(ValueError, match="unknown artefact 'blur'"):
        apply_artefact(np.zeros((4, 4)), np.ones((4, 4), bool), "blur", 1, np.random.default_rng(0))


@pytest.fixture(scope="module")
def frames():
    from legau_min.robust_bench import make_frames

    return make_frames(per_category=1, foreign_poses=1, seed=3)


def test_a_clean_mask_keeps_every_pixel_and_a_bleeding_one_loses_the_wall(frames):
    K = opencv_to_ours(frames[0]["K_cv"])
    for f in frames:
        inst = f["inst"]
        mask = f["ids"] == inst["instance_id"]
        keep, rep = robust_point_mask(f["depth"], mask, K, inst["category"])
        # the rim, the handle, the cavity stay: at most 2 % of a clean mask goes (a laptop screen's far edge, seen
        # at a grazing angle, can step by more than the jump; the rim within 2 mm of the table goes with the table)
        assert not (keep & ~mask).any() and rep["kept"] >= 0.98 * mask.sum(), (f["name"], rep)
        d, m = apply_artefact(f["depth"], mask, "dilate", 3, np.random.default_rng(0))
        keep, rep = robust_point_mask(d, m, K, inst["category"])
        bled = m & ~mask
        behind = bled & (d > f["depth"][mask].max() + 0.05)  # what bled onto the wall or far table
        assert not (keep & behind).any(), f["name"]
        assert (keep & mask).sum() >= 0.98 * mask.sum()  # the object is kept (but its rim on the table)
        assert sum(rep["dropped"].values()) + rep["kept"] == rep["mask_pixels"]


def test_the_background_is_a_table_under_the_object_and_a_wall_behind_it():
    K = opencv_to_ours(intrinsics(577.5, 577.5, 319.5, 239.5))
    ids = np.full((480, 640), 255, np.uint8)
    ids[200:260, 300:340] = 1
    depth = np.where(ids == 1, 0.7, 0.0)
    inst = {"R": np.diag([1.0, -1.0, -1.0]).tolist(), "t": [0.0, 0.0, 0.7], "size": [0.1, 0.1, 0.1]}  # y up = image up
    bg = add_background(depth, ids, K, inst, np.random.default_rng(0))
    assert np.array_equal(bg[ids == 1], depth[ids == 1]) and (bg[ids == 255] > 0).all()
    # the camera y points down: the table (camera y = +0.05, the box bottom) lies below the object, at z = 0.05 / ray_y
    v = 470 + 0.5
    ray_y = (v - K[1, 2]) / K[1, 1]
    assert bg[470, 320] == pytest.approx(min(0.05 / ray_y, bg[470, 320]), rel=1e-9)
    assert bg[10, 320] > 0.8  # above the horizon: the wall, 10-25 cm behind the object


def test_a_frame_beyond_repair_gets_one_line():
    K = opencv_to_ours(intrinsics(577.5, 577.5, 319.5, 239.5))
    mask = np.zeros((480, 640), bool)
    mask[100:140, 100:140] = True
    with pytest.raises(BadInput, match=r"1600 frame pixels and all of them are 0 or NaN.*at least 16"):
        robust_point_mask(np.zeros((480, 640)), mask, K, "mug")
    depth = np.zeros((480, 640))
    depth[100:103, 100:104] = 0.6  # 12 valid pixels
    with pytest.raises(BadInput, match=rf"only 12 are valid.*at least {MIN_POINTS}"):
        robust_point_mask(depth, mask, K, "mug")
    with pytest.raises(BadInput, match="unknown category"):
        robust_point_mask(np.full((480, 640), 0.6), mask, K, "teapot")


def test_holes_on_a_mask_smaller_than_the_wanted_fraction_end():
    """A crop-sized mask whose interior (the mask less its 3 px edge band) holds fewer pixels than the wanted
    fraction of the mask: every interior pixel becomes a hole and the call returns (it used to loop for ever)."""
    from legau_min.sensor import apply_artefact

    m = np.zeros((64, 64), bool)
    m[20:34, 20:34] = True  # 196 pixels, an 8 x 8 interior
    out, mask = apply_artefact(np.where(m, 0.5, 0.0), m, "holes", 0.9, np.random.default_rng(0))
    assert (out[m] == 0).all() and (mask == m).all()


def test_the_val_frames_are_other_shapes_and_poses_than_the_reported_ones():
    from legau_min.data import instance_seed
    from legau_min.robust_bench import make_frames
    from legau_min.shapes import make_object

    val, test = make_frames(1, 0, seed=3, split="val"), make_frames(1, 0, seed=3, split="test")
    a, b = make_object("mug", instance_seed(0, "val")), make_object("mug", instance_seed(0, "test"))
    assert a.vertices.shape != b.vertices.shape or not np.allclose(a.vertices, b.vertices)  # the splits' own shapes
    for v, t in zip(val, test, strict=True):
        assert v["inst"]["category"] == t["inst"]["category"]
        assert not np.allclose(v["inst"]["t"], t["inst"]["t"])  # the poses: another stream
    with pytest.raises(ValueError, match="unknown split 'train'"):
        make_frames(1, 0, split="train")


@pytest.mark.parametrize("edge_px", [1, 3])
def test_the_holes_edge_band_is_every_pixel_within_edge_px_of_the_silhouette(edge_px):
    """Brute force: a pixel loses its depth when some pixel of the other side (mask / not mask) lies within
    edge_px of it (skimage's disk: Euclidean distance <= edge_px)."""
    jj, ii = np.mgrid[0:24, 0:24]
    mask = (jj - 11.5) ** 2 + (ii - 10.0) ** 2 < 7.3**2
    d, m = apply_artefact(np.ones((24, 24)), mask, "holes", 1e-9, np.random.default_rng(0), edge_px=edge_px)
    pix = np.stack([jj.ravel(), ii.ravel()], 1)
    dist = np.hypot(*(pix[:, None] - pix[None]).transpose(2, 0, 1))
    near = dist <= edge_px
    lab = mask.ravel()
    want = (near & (lab[None] != lab[:, None])).any(1).reshape(24, 24)
    assert np.array_equal(d == 0, want) and np.array_equal(m, mask)


def test_on_the_benchmarks_frames_the_object_stays_and_the_wall_goes():
    """On the benchmark's 27 frames an exact or eroded mask holds only object pixels (the renderer's ids), so the
    filter should keep all of them: a bowl seen from above shows its far inner wall a diameter behind its front
    wall, which a depth bound tied to the front region's depth dropped (39 % of a clean trimesh bowl). A mask
    dilated by 3 px must still lose every pixel on the wall or the table behind (a thin bottle's too)."""
    from legau_min.robust_bench import make_frames

    bled_total = bled_kept = 0
    for k, f in enumerate(make_frames(3, 3, seed=0)):
        inst = f["inst"]
        mask = f["ids"] == inst["instance_id"]
        K = opencv_to_ours(f["K_cv"])
        for px in (0, 1, 3):
            _, m = apply_artefact(f["depth"], mask, "erode" if px else "clean", px, np.random.default_rng([0, k]))
            keep, rep = robust_point_mask(f["depth"], m, K, inst["category"])
            assert not (keep & ~m).any() and rep["kept"] >= 0.97 * m.sum(), (f["name"], px, rep)
        _, m = apply_artefact(f["depth"], mask, "dilate", 3, np.random.default_rng([0, k]))
        keep, _ = robust_point_mask(f["depth"], m, K, inst["category"])
        behind = m & ~mask & (f["depth"] > f["depth"][mask].max() + 0.05)
        # at most a stray pixel (the trimesh mug keeps 1, next to its handle): 11 wall pixels moved a pose by 3.5 cm
        assert (keep & behind).sum() <= 2 and (keep & mask).sum() >= 0.97 * mask.sum(), f["name"]
        bled_total, bled_kept = bled_total + (m & ~mask).sum(), bled_kept + (keep & m & ~mask).sum()
    # and the table at the contact line goes too (rule 4: without it about a third of the bled pixels stayed)
    assert bled_kept <= 0.02 * bled_total, (bled_kept, bled_total)


def test_fit_plane_finds_the_plane_that_holds_most_points():
    """A tilted plane n . x = c with 1 mm noise, 40 % of the points elsewhere: RANSAC's plane is the true one
    (normal up to sign, offset), and its inliers are the plane's points."""
    from legau_min.sensor import fit_plane

    rng = np.random.default_rng(1)
    n = np.array([0.1, -0.9, 0.4]) / np.linalg.norm([0.1, -0.9, 0.4])
    u = np.cross(n, [1.0, 0, 0])
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    on = 0.7 * n + rng.uniform(-0.2, 0.2, (600, 1)) * u + rng.uniform(-0.2, 0.2, (600, 1)) * v
    on += rng.normal(0, 0.001, (600, 1)) * n
    off = rng.uniform(-0.3, 0.3, (400, 3)) + 0.7 * n + 0.05 * n  # a cloud in front of the plane
    P = np.concatenate([on, off])
    got_n, got_c, inl = fit_plane(P, tol=0.004)
    sign = np.sign(got_n @ n)
    assert np.allclose(sign * got_n, n, atol=0.02) and sign * got_c == pytest.approx(0.7, abs=0.003)
    assert inl[:600].mean() > 0.99 and inl[600:].mean() < 0.1
