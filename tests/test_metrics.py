"""Metrics against closed forms, brute force and Monte Carlo; hand-made error lists for the benchmark numbers."""

import numpy as np
import pytest
import torch

from legau_min import metrics as M
from legau_min.geometry import axis_angle_to_matrix, random_rotation, rot_x, rot_y, rot_z, rotation_angle_deg

torch.set_num_threads(1)
I3 = np.eye(3)


# --- symmetry and rotation error -------------------------------------------------------------------


def test_every_cutoop_label_is_known_and_finite_groups_are_groups():
    for name in ["none", "any", "box", "x-flip", "y-flip", "z-flip", "x-cone", "y-cone", "z-cone"]:
        assert name in M.SYMMETRIES
    assert {"x-cylinder", "y-cylinder", "z-cylinder", "cube"} <= set(M.SYMMETRIES)
    sizes = {"none": 1, "box": 4, "x-flip": 2, "cube": 24, "z-square-tube": 8, "y-square-pyramid": 4}
    for name, n in sizes.items():
        G, axis = M.symmetry_group(name)
        assert axis is None and len(G) == n
        for A in G:  # closed under products, and every element is a rotation
            assert np.allclose(A @ A.T, I3) and np.isclose(np.linalg.det(A), 1)
            for B in G:
                assert any(np.allclose(A @ B, C) for C in G)
        for i in range(n):  # no duplicates
            assert all(not np.allclose(G[i], G[j]) for j in range(i))
    with pytest.raises(ValueError, match="cutoop's labels"):
        M.symmetry_group("cylinder")


def test_y_cone_spun_is_zero_and_upside_down_is_180():
    rng = np.random.default_rng(0)
    R = random_rotation(rng, 5)
    spun = R @ rot_y(1.234)
    np.testing.assert_allclose(M.rotation_error_deg(spun, R, ["y-cone"] * 5), 0, atol=1e-5)
    flipped = R @ rot_x(np.pi)
    np.testing.assert_allclose(M.rotation_error_deg(flipped, R, "y-cone"), 180, atol=1e-5)
    np.testing.assert_allclose(M.rotation_error_deg(flipped @ rot_y(0.7), R, "y-cylinder"), 0, atol=1e-5)
    # a non-symmetric object spun about y has the spin angle as error
    np.testing.assert_allclose(M.rotation_error_deg(spun, R, "none"), np.degrees(1.234), atol=1e-9)


@pytest.mark.parametrize("axis", ["x", "y", "z"])
def test_cone_error_is_the_angle_between_axes_and_matches_brute_force(axis):
    rng = np.random.default_rng(1)
    Rp, Rg = random_rotation(rng, 6), random_rotation(rng, 6)
    e = {"x": 0, "y": 1, "z": 2}[axis]
    want = np.degrees(np.arccos(np.clip(np.einsum("bi,bi->b", Rp[:, :, e], Rg[:, :, e]), -1, 1)))
    got = M.rotation_error_deg(Rp, Rg, f"{axis}-cone")
    np.testing.assert_allclose(got, want, atol=1e-6)
    grid = np.linspace(0, 2 * np.pi, 3601)  # 0.1 degree steps, a search the code does not do
    ax = np.eye(3)[e]
    spins = np.stack([axis_angle_to_matrix(ax, a) for a in grid])
    for b in range(6):
        brute = rotation_angle_deg(Rp[b] @ spins, Rg[b][None]).min()
        assert got[b] <= brute + 1e-6 and brute - got[b] < 0.1
    # the cylinder adds the upside-down flip: the axis angle or its supplement, whichever is smaller
    cyl = M.rotation_error_deg(Rp, Rg, f"{axis}-cylinder")
    np.testing.assert_allclose(cyl, np.minimum(want, 180 - want), atol=1e-6)


def test_finite_groups_any_and_none():
    rng = np.random.default_rng(2)
    R = random_rotation(rng, 4)
    np.testing.assert_allclose(M.rotation_error_deg(R @ rot_z(np.pi), R, "box"), 0, atol=1e-5)
    np.testing.assert_allclose(M.rotation_error_deg(R @ rot_z(np.pi), R, "x-flip"), 180, atol=1e-5)
    np.testing.assert_allclose(M.rotation_error_deg(R @ rot_x(np.pi), R, "x-flip"), 0, atol=1e-5)
    np.testing.assert_allclose(M.rotation_error_deg(R @ rot_z(np.pi / 2) @ rot_x(np.pi / 2), R, "cube"), 0, atol=1e-5)
    # box: a small extra rotation d after the flip leaves exactly angle(d)
    d = axis_angle_to_matrix([1, 2, 3], np.radians(7.0))
    np.testing.assert_allclose(M.rotation_error_deg(R @ rot_y(np.pi) @ d, R, "box"), 7.0, atol=1e-6)
    np.testing.assert_allclose(M.rotation_error_deg(random_rotation(rng, 4), R, "any"), 0, atol=1e-6)
    Q = random_rotation(rng, 4)
    np.testing.assert_allclose(M.rotation_error_deg(Q, R, "none"), rotation_angle_deg(Q, R), atol=1e-9)
    # identical rotations: 0, not NaN (the clip)
    assert np.all(M.rotation_error_deg(R, R, "none") < 1e-5)
    # a single pair gives a scalar
    assert np.ndim(M.rotation_error_deg(R[0], R[0], "y-cone")) == 0


def test_snap_rotation_stays_in_the_symmetry_class():
    rng = np.random.default_rng(3)
    Rp, Rg = random_rotation(rng, 5), random_rotation(rng, 5)
    S = np.swapaxes(Rp, -1, -2) @ M.snap_rotation(Rp, Rg, "y-cone")
    np.testing.assert_allclose(S[:, :, 1], np.tile([0, 1, 0], (5, 1)), atol=1e-9)  # a rotation about y
    mixed = M.snap_rotation(Rp, Rg, ["none", "any", "y-cone", "box", "z-flip"])
    np.testing.assert_allclose(mixed[0], Rp[0])
    np.testing.assert_allclose(mixed[1], Rg[1])
    with pytest.raises(ValueError, match="one per sample"):
        M.snap_rotation(Rp, Rg, ["none"] * 4)
    with pytest.raises(ValueError, match="unknown symmetry"):
        M.rotation_error_deg(Rp, Rg, "y_cone")


def test_translation_error_cm():
    got = M.translation_error_cm([[0.0, 0.0, 0.5], [0.1, 0.0, 0.0]], [[0.03, 0.04, 0.5], [0.1, 0.0, 0.0]])
    np.testing.assert_allclose(got, [5.0, 0.0])
    with pytest.raises(ValueError, match="metres"):
        M.translation_error_cm([[0.0, 0.0]], [[0.0, 0.0]])


# --- IoU -------------------------------------------------------------------------------------------


def test_iou_closed_forms():
    rng = np.random.default_rng(4)
    R = random_rotation(rng)
    s = np.array([0.3, 0.5, 0.2])
    assert M.iou_3d(R, [0.1, 0.2, 0.3], s, R, [0.1, 0.2, 0.3], s) == pytest.approx(1.0, abs=1e-9)
    # two unit cubes shifted by half a side: 0.5 / 1.5, in any common orientation
    assert M.iou_3d(I3, [0.5, 0, 0], [1, 1, 1], I3, [0, 0, 0], [1, 1, 1]) == pytest.approx(1 / 3, abs=1e-12)
    assert M.iou_3d(R, R[:, 1] * 0.5, [1, 1, 1], R, [0, 0, 0], [1, 1, 1]) == pytest.approx(1 / 3, abs=1e-9)
    # a cube and itself turned 45 degrees about z: a regular octagon of area 2 (sqrt 2 - 1): IoU = 1 / sqrt 2
    assert M.iou_3d(rot_z(np.pi / 4), [0, 0, 0], [1, 1, 1], I3, [0, 0, 0], [1, 1, 1]) == pytest.approx(
        2**-0.5, abs=1e-9
    )
    # nested: an arbitrarily rotated small box inside a unit cube
    inner = np.array([0.3, 0.2, 0.1])
    got = M.iou_3d(R, [0.1, -0.1, 0.05], inner, I3, [0, 0, 0], [1, 1, 1])
    assert got == pytest.approx(np.prod(inner), abs=1e-9)
    # disjoint and face-touching boxes
    assert M.iou_3d(I3, [2, 0, 0], [1, 1, 1], I3, [0, 0, 0], [1, 1, 1]) == 0.0
    assert M.iou_3d(I3, [1, 0, 0], [1, 1, 1], I3, [0, 0, 0], [1, 1, 1]) == pytest.approx(0.0, abs=1e-12)


def test_iou_axis_aligned_boxes_match_the_overlap_product():
    rng = np.random.default_rng(5)
    B = 40
    R = np.repeat(random_rotation(rng)[None], B, 0)  # a common orientation: overlaps are per axis
    c1, c2 = rng.uniform(-0.3, 0.3, (B, 3)), rng.uniform(-0.3, 0.3, (B, 3))
    s1, s2 = rng.uniform(0.1, 0.8, (B, 3)), rng.uniform(0.1, 0.8, (B, 3))
    lo = np.maximum(c1 - s1 / 2, c2 - s2 / 2)
    hi = np.minimum(c1 + s1 / 2, c2 + s2 / 2)
    inter = np.prod(np.clip(hi - lo, 0, None), 1)
    want = inter / (np.prod(s1, 1) + np.prod(s2, 1) - inter)
    got = M.iou_3d(R, np.einsum("bij,bj->bi", R, c1), s1, R, np.einsum("bij,bj->bi", R, c2), s2)
    np.testing.assert_allclose(got, want, atol=1e-9)
    assert (want == 0).any() and (want > 0.3).any()  # the cases cover disjoint and heavily overlapping pairs


def test_iou_rotated_boxes_match_monte_carlo():
    rng = np.random.default_rng(6)
    n = 400_000
    for _ in range(3):
        R1, R2 = random_rotation(rng), random_rotation(rng)
        t1, t2 = rng.uniform(-0.1, 0.1, 3), rng.uniform(-0.1, 0.1, 3)
        s1, s2 = rng.uniform(0.2, 0.6, 3), rng.uniform(0.2, 0.6, 3)
        x = (rng.uniform(-0.5, 0.5, (n, 3)) * s1) @ R1.T + t1  # uniform in box 1
        local = (x - t2) @ R2  # box 2's frame
        frac = np.mean(np.all(np.abs(local) <= s2 / 2, axis=1))
        v1, v2 = np.prod(s1), np.prod(s2)
        inter = frac * v1
        mc = inter / (v1 + v2 - inter)
        got = M.iou_3d(R1, t1, s1, R2, t2, s2)
        sigma = np.sqrt(frac * (1 - frac) / n) * v1 / (v1 + v2 - inter) * (1 + mc)
        assert abs(got - mc) < 5 * sigma + 1e-6, (got, mc, sigma)
        assert M.iou_3d(R2, t2, s2, R1, t1, s1) == pytest.approx(got, abs=1e-9)  # symmetric


def test_iou_near_perfect_predictions_are_stable():
    # nearly coincident faces are where clipping double-counts if done naively: 1 - IoU must stay O(eps)
    rng = np.random.default_rng(10)
    for eps in [0.0, 1e-12, 1e-9, 1e-7, 1e-6, 3e-6, 1e-5, 1e-4]:
        for _ in range(10):
            R, s = random_rotation(rng), rng.uniform(0.1, 1.0, 3)
            tilt = axis_angle_to_matrix(rng.normal(size=3), eps)
            got = M.iou_3d(R @ tilt, rng.normal(size=3) * eps, s, R, [0, 0, 0], s)
            assert 0 <= 1 - got <= 100 * eps + 1e-5, (eps, got)
    # an inner box lying on the outer box's face, slightly tilted
    for eps in [0.0, 1e-9, 1e-5]:
        got = M.iou_3d(rot_z(eps), [0.35, 0, 0], [0.3, 0.2, 0.1], I3, [0, 0, 0], [1, 1, 1])
        assert got == pytest.approx(0.006, abs=1e-7)


def test_iou_symmetric_snapping_and_bad_input():
    rng = np.random.default_rng(7)
    R = random_rotation(rng)
    s = np.array([0.2, 0.4, 0.1])  # not square in xz, so a spin about y changes the box
    spun = R @ rot_y(0.6)
    assert M.iou_3d(spun, [0, 0, 0], s, R, [0, 0, 0], s) < 0.9
    assert M.iou_3d(spun, [0, 0, 0], s, R, [0, 0, 0], s, sym="y-cone") == pytest.approx(1.0, abs=1e-9)
    with pytest.raises(ValueError, match="positive"):
        M.iou_3d(I3, [0, 0, 0], [1, 0, 1], I3, [0, 0, 0], [1, 1, 1])
    with pytest.raises(ValueError, match="batch size"):
        M.iou_3d(np.stack([I3, I3]), np.zeros((2, 3)), np.ones((2, 3)), I3, np.zeros(3), np.ones(3))


# --- benchmark metrics -----------------------------------------------------------------------------


def _vus_brute(deg, cm, a, b):
    """VUS as cutoop writes it: the grid of midpoints, an explicit double loop over thresholds."""
    xs = (np.arange(100) + 0.5) * a / 100
    ys = (np.arange(100) + 0.5) * b / 100
    return np.mean([[np.mean((deg < x) & (cm < y)) for y in ys] for x in xs])


def test_accuracies_auc_and_vus_on_hand_made_errors():
    # class "a": four samples, class "b": one perfect sample
    iou = np.array([0.6, 0.8, 0.3, 0.1, 1.0])
    deg = np.array([1.0, 4.9, 6.0, 20.0, 0.0])
    cm = np.array([1.0, 3.0, 1.0, 1.0, 0.0])
    cls = ["a", "a", "a", "a", "b"]
    per = M.per_class_metrics(iou, deg, cm, cls)
    a = per["a"]
    assert (a["5deg2cm"], a["5deg5cm"], a["10deg2cm"], a["10deg5cm"]) == (0.25, 0.5, 0.5, 0.75)
    assert (a["IoU25"], a["IoU50"], a["IoU75"]) == (0.75, 0.5, 0.25)
    assert all(v == 1.0 for v in per["b"].values())
    for key, (da, cb) in M.POSE_THRESHOLDS.items():
        assert a[f"VUS@{key}"] == pytest.approx(_vus_brute(deg[:4], cm[:4], da, cb), abs=1e-12)
    # AUC@IoU by hand: IoU 0.6 beats 5 of the 10 IoU25 midpoints (0.2875 .. 0.5875) and 20 of the 100
    # IoU50 midpoints (0.5025 .. 0.5975); 0.8 beats 7/10 and 60/100; 0.3 beats 1/10; 0.1 none.
    assert a["AUC@IoU25"] == pytest.approx((5 + 7 + 1 + 0) / 40)
    assert a["AUC@IoU50"] == pytest.approx((20 + 60) / 400)
    assert a["AUC@IoU75"] == pytest.approx((0 + 20) / 400)  # 0.8 beats 20 of 0.75125 .. 0.99875
    # single-sample closed form: deg 2.5 of 5 and cm 1 of 2 pass half of each grid axis -> 1/4
    one = M.per_class_metrics([1.0], [2.5], [1.0], ["c"])["c"]
    assert one["VUS@5deg2cm"] == pytest.approx(0.25)
    # averaged over classes, not samples
    avg = M.metrics_from_errors(iou, deg, cm, cls)
    assert list(avg) == M.METRIC_KEYS
    assert avg["5deg2cm"] == pytest.approx((0.25 + 1.0) / 2)
    assert avg["IoU50"] == pytest.approx((0.5 + 1.0) / 2)


def test_pose_metrics_end_to_end_with_known_errors():
    rng = np.random.default_rng(8)
    B = 6
    gt_R = random_rotation(rng, B)
    gt_t = rng.uniform(-0.2, 0.2, (B, 3)) + [0, 0, 1]
    size = rng.uniform(0.1, 0.3, (B, 3))
    degs = np.array([1.0, 3.0, 7.0, 12.0, 0.0, 90.0])
    cms = np.array([0.5, 3.0, 1.0, 1.0, 0.0, 0.0])
    axes = rng.normal(size=(B, 3))
    pred_R = np.stack([gt_R[b] @ axis_angle_to_matrix(axes[b], np.radians(degs[b])) for b in range(B)])
    dirs = rng.normal(size=(B, 3))
    pred_t = gt_t + dirs / np.linalg.norm(dirs, axis=1, keepdims=True) * cms[:, None] / 100
    # sample 4 is a y-cone spun by 40 degrees: zero error after snapping
    pred_R[4] = gt_R[4] @ rot_y(np.radians(40))
    sym = ["none"] * 4 + ["y-cone", "none"]
    cls = ["mug", "mug", "mug", "can", "can", "laptop"]
    got = M.pose_metrics(pred_R, pred_t, size, gt_R, gt_t, size, sym, cls)
    e = M.pose_errors(pred_R, pred_t, size, gt_R, gt_t, size, sym)
    np.testing.assert_allclose(e["rot_deg"], degs, atol=1e-6)
    np.testing.assert_allclose(e["trans_cm"], cms, atol=1e-9)
    assert e["iou"][4] == pytest.approx(1.0, abs=1e-9)
    # mug: 5deg2cm passes sample 0 only (1/3); can: sample 4 (1/2); laptop: 90 degrees fails
    assert got["5deg2cm"] == pytest.approx((1 / 3 + 1 / 2 + 0) / 3)
    assert got["10deg5cm"] == pytest.approx((1.0 + 1 / 2 + 0) / 3)
    assert all(0.0 <= v <= 1.0 for v in got.values())


def test_metrics_bad_input():
    with pytest.raises(ValueError, match="NaN"):
        M.per_class_metrics([0.5], [np.nan], [1.0], ["a"])
    with pytest.raises(ValueError, match="no samples"):
        M.per_class_metrics([], [], [], [])
    with pytest.raises(ValueError, match="one entry per sample"):
        M.metrics_from_errors([0.5, 0.2], [1.0], [1.0], ["a"])


# --- Chamfer ---------------------------------------------------------------------------------------


def test_chamfer_l1_closed_form_and_brute_force():
    a = np.zeros((1, 3))
    b = np.array([[1.0, 0, 0], [3.0, 0, 0]])
    assert M.chamfer_l1(a, b) == pytest.approx((1.0 + (1.0 + 3.0) / 2) / 2)
    rng = np.random.default_rng(9)
    p, q = rng.normal(size=(2, 37, 3)), rng.normal(size=(2, 53, 3))
    got = M.chamfer_l1(p, q, chunk=8)
    for k in range(2):
        ab = np.mean([min(np.sqrt(np.sum((x - y) ** 2)) for y in q[k]) for x in p[k]])
        ba = np.mean([min(np.sqrt(np.sum((x - y) ** 2)) for y in p[k]) for x in q[k]])
        assert got[k] == pytest.approx((ab + ba) / 2, rel=1e-12)
        assert M.chamfer_l1(p[k], q[k]) == pytest.approx(got[k], rel=1e-12)
    assert M.chamfer_l1(p[0], p[0]) == 0.0
    with pytest.raises(ValueError, match="non-empty"):
        M.chamfer_l1(np.zeros((0, 3)), b)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        M.chamfer_l1(np.zeros((4, 2)), b)
