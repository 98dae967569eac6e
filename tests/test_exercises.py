"""The notebooks' implement-it-yourself checks (notebooks/exercises.py) can fail: each one rejects plausible wrong
implementations with a message that names the problem, and passes the reference solution."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

_PATH = Path(__file__).resolve().parent.parent / "notebooks" / "exercises.py"
_spec = importlib.util.spec_from_file_location("exercises", _PATH)
E = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(E)

NAMES = [
    "bilinear_sample",
    "farthest_points",
    "similarity_fit",
    "symmetric_nocs_loss",
    "aligned_box_iou",
    "paired_bootstrap",
]


@pytest.fixture(autouse=True)
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.mark.parametrize("name", NAMES)
def test_every_check_passes_its_reference(name, capsys):
    getattr(E, "check_" + name)(getattr(E, "reference_" + name))
    assert capsys.readouterr().out.startswith("correct: ")


@pytest.mark.parametrize("name", NAMES)
def test_an_unwritten_stub_is_told_to_write_its_body(name):
    def stub(*args, **kwargs):
        raise NotImplementedError

    with pytest.raises(AssertionError, match="still raises NotImplementedError"):
        getattr(E, "check_" + name)(stub)


def fails(check, fn, message: str) -> str:
    """Run check on fn, assert it raises AssertionError whose text contains `message`; return the text."""
    with pytest.raises(AssertionError) as err:
        check(fn)
    assert message in str(err.value), str(err.value)
    return str(err.value)


# --- 1. bilinear sampling ----------------------------------------------------------------------------------


def _grid_sample(plane, uv, **kw):
    out = F.grid_sample(plane[None], (2 * uv).view(1, 1, -1, 2), mode="bilinear", **kw)
    return out[0, :, 0].T


def test_bilinear_rejects_align_corners_true():
    wrong = lambda plane, uv: _grid_sample(plane, uv, padding_mode="border", align_corners=True)
    fails(E.check_bilinear_sample, wrong, "(align_corners=False)")


def test_bilinear_rejects_u_and_v_swapped():
    wrong = lambda plane, uv: E.reference_bilinear_sample(plane.transpose(1, 2), uv)
    fails(E.check_bilinear_sample, wrong, "u (the first coordinate) picks the column")


def test_bilinear_rejects_zero_padding():
    wrong = lambda plane, uv: _grid_sample(plane, uv, padding_mode="zeros", align_corners=False)
    fails(E.check_bilinear_sample, wrong, "border padding holds the edge value")


def test_bilinear_rejects_an_unclamped_index_with_the_case_named():
    def wrong(plane, uv):  # forgets the clamp: the upper neighbour of the last texel is out of range
        C, R, _ = plane.shape
        s = (uv + 0.5) * R - 0.5
        lo = s.floor().long()
        a, b = (s - lo).unbind(-1)
        t = lambda j, i: plane[:, j, i].T
        a, b = a[:, None], b[:, None]
        i0, j0 = lo[:, 0], lo[:, 1]
        return (
            (1 - a) * (1 - b) * t(j0, i0)
            + a * (1 - b) * t(j0, i0 + 1)
            + (1 - a) * b * t(j0 + 1, i0)
            + a * b * t(j0 + 1, i0 + 1)
        )

    msg = fails(
        E.check_bilinear_sample, wrong, "your function raised IndexError on the centre of texel [row 0, column 3]"
    )
    assert "clamp the indices to [0, R - 1]" in msg


def test_bilinear_rejects_channels_first():
    wrong = lambda plane, uv: E.reference_bilinear_sample(plane, uv).T
    fails(E.check_bilinear_sample, wrong, "your function returns shape (3, 5); expected (5, 3)")


# --- 2. farthest point sampling ----------------------------------------------------------------------------


def _fps(points, m, start=None, update="min"):
    cur = int((points - points.mean(0)).square().sum(1).argmin()) if start is None else start
    dist = torch.full((len(points),), float("inf"), dtype=points.dtype)
    taken = []
    for _ in range(m):
        taken.append(cur)
        d = (points - points[cur]).square().sum(1)
        if update == "min":
            dist = torch.minimum(dist, d)
        elif update == "last":  # the distance to the last point taken only
            dist = d
        elif update == "sum":  # the total distance to the taken points
            dist = torch.where(torch.isinf(dist), d, dist + d)
        else:  # "centroid": the distance to the taken points' centroid, taken points left out
            dist = (points - points[taken].mean(0)).square().sum(1)
            dist[taken] = -1.0
        cur = int(dist.argmax())
    return torch.tensor(taken)


def test_fps_rejects_starting_at_index_0():
    fails(E.check_farthest_points, lambda p, m: _fps(p, m, start=0), "your first index is 0; expected")


def test_fps_rejects_the_distance_to_the_last_point_only():
    fails(E.check_farthest_points, lambda p, m: _fps(p, m, update="last"), "is taken twice")


def test_fps_rejects_the_sum_of_distances():
    fails(E.check_farthest_points, lambda p, m: _fps(p, m, update="sum"), "(a running minimum over all the points")


def test_fps_rejects_the_distance_to_the_taken_points_centroid():
    fails(E.check_farthest_points, lambda p, m: _fps(p, m, update="centroid"),
          "whose distance to its nearest taken point is largest (brute force)")  # fmt: skip


# --- 3. Umeyama --------------------------------------------------------------------------------------------


def _umeyama(src, dst, fix="svd", transpose=False, var="src"):
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xs.T @ xd / len(src) if transpose else xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    sign = {"svd": np.sign(np.linalg.det(U) * np.linalg.det(Vt)), "cov": np.sign(np.linalg.det(cov)), "none": 1.0}
    S = np.diag([1.0, 1.0, sign[fix]])
    R = U @ S @ Vt
    scale = np.trace(np.diag(D) @ S) / ((xs if var == "src" else xd) ** 2).sum(1).mean()
    return scale, R, mu_d - scale * R @ mu_s


def test_umeyama_rejects_a_transposed_rotation():
    fails(E.check_similarity_fit, lambda s, d: _umeyama(s, d, transpose=True), "your R is the transpose")


def test_umeyama_rejects_no_reflection_fix():
    fails(E.check_similarity_fit, lambda s, d: _umeyama(s, d, fix="none"), "a reflection, not a rotation")


def test_umeyama_rejects_the_sign_of_det_cov():
    msg = fails(E.check_similarity_fit, lambda s, d: _umeyama(s, d, fix="cov"), "your R has det 0.00")
    assert "plane z = 0" in msg


def test_umeyama_rejects_the_variance_of_dst():
    fails(E.check_similarity_fit, lambda s, d: _umeyama(s, d, var="dst"), "your scale is")


# --- 4. the symmetric NOCS loss ----------------------------------------------------------------------------


def _sym_loss(pred, gt, beta=0.1, angle="atan2", per_batch=False, reduce=True):
    p, g = pred - 0.5, gt - 0.5
    A = (p[..., 0] * g[..., 0] + p[..., 2] * g[..., 2]).sum(-1)
    B = (p[..., 0] * g[..., 2] - p[..., 2] * g[..., 0]).sum(-1)
    if per_batch:  # one angle for the whole batch
        A, B = A.sum().expand_as(A), B.sum().expand_as(B)
    theta = {"atan2": torch.atan2(B, A), "atan": torch.atan(B / A), "none": torch.zeros_like(A)}[angle][:, None]
    c, s = torch.cos(theta), torch.sin(theta)
    turned = torch.stack([c * g[..., 0] + s * g[..., 2], g[..., 1], -s * g[..., 0] + c * g[..., 2]], -1) + 0.5
    loss = F.smooth_l1_loss(pred, turned, beta=beta, reduction="none")
    return loss.mean() if reduce else loss.mean((1, 2))


def test_nocs_loss_rejects_no_symmetry_handling():
    fails(E.check_symmetric_nocs_loss, lambda p, g, beta=0.1: _sym_loss(p, g, beta, angle="none"),
          "the plain loss against the unturned ground truth")  # fmt: skip


def test_nocs_loss_rejects_atan_instead_of_atan2():
    msg = fails(E.check_symmetric_nocs_loss, lambda p, g, beta=0.1: _sym_loss(p, g, beta, angle="atan"), "atan2(B, A)")
    assert "150 degrees" in msg


def test_nocs_loss_rejects_one_angle_for_the_batch():
    fails(E.check_symmetric_nocs_loss, lambda p, g, beta=0.1: _sym_loss(p, g, beta, per_batch=True),
          "Each sample needs its own angle")  # fmt: skip


def test_nocs_loss_rejects_an_ignored_beta():
    msg = fails(E.check_symmetric_nocs_loss, lambda p, g, beta=0.1: _sym_loss(p, g, 1.0), "wrong value for a batch")
    assert "Smooth-L1 with this beta" in msg


def test_nocs_loss_rejects_a_loss_per_sample():
    fails(E.check_symmetric_nocs_loss, lambda p, g, beta=0.1: _sym_loss(p, g, beta, reduce=False),
          "your function returns shape (2,); expected ()")  # fmt: skip


# --- 5. IoU of axis-aligned boxes --------------------------------------------------------------------------


def _iou(c1, s1, c2, s2, union="right", clip=True, overlap="minmax"):
    if overlap == "minmax":
        ov = np.minimum(c1 + s1 / 2, c2 + s2 / 2) - np.maximum(c1 - s1 / 2, c2 - s2 / 2)
    else:  # half the summed sides minus the centres' distance: wrong when one box is inside the other
        ov = (s1 + s2) / 2 - np.abs(c1 - c2)
    inter = (np.clip(ov, 0, None) if clip else ov).prod(-1)
    v1, v2 = s1.prod(-1), s2.prod(-1)
    return inter / {"right": v1 + v2 - inter, "sum": v1 + v2, "first": v1}[union]


def test_iou_rejects_the_sum_of_the_volumes_as_the_union():
    fails(E.check_aligned_box_iou, lambda *a: _iou(*a, union="sum"),
          "wrong value for two aligned unit cubes offset by 0.5 along x: got 0.25, expected 1/3")  # fmt: skip


def test_iou_rejects_dividing_by_one_box():
    fails(E.check_aligned_box_iou, lambda *a: _iou(*a, union="first"), "wrong value for two aligned unit cubes")


def test_iou_rejects_unclipped_overlaps():
    fails(E.check_aligned_box_iou, lambda *a: _iou(*a, clip=False),
          "fails when the boxes do not overlap (two unit cubes 2 apart along both x and y")  # fmt: skip


def test_iou_rejects_an_overlap_that_ignores_nesting():
    fails(E.check_aligned_box_iou, lambda *a: _iou(*a, overlap="centres"), "never more than the smaller side")


def test_iou_rejects_per_axis_overlaps():
    wrong = lambda c1, s1, c2, s2: np.minimum(c1 + s1 / 2, c2 + s2 / 2) - np.maximum(c1 - s1 / 2, c2 - s2 / 2)
    fails(E.check_aligned_box_iou, wrong, "your function returns shape (5, 3); expected (5,)")


# --- 6. the paired bootstrap -------------------------------------------------------------------------------


def _bootstrap(ok_a, ok_b, instance, category, resamples=10_000, seed=0, unit="instance", mid="data", pct=95):
    rng = np.random.default_rng(seed)
    cats = np.unique(category)
    centre, boot = 0.0, np.zeros(resamples)
    if unit == "across":  # instances resampled from all categories together
        ids = np.unique(instance)
        d = np.array([ok_a[instance == i].mean() - ok_b[instance == i].mean() for i in ids])
        boot = d[rng.integers(0, len(d), (resamples, len(d)))].mean(1)
        centre = d.mean()
    for c in cats if unit != "across" else []:
        if unit == "sample":  # every sample its own unit
            d = ok_a[category == c].astype(float) - ok_b[category == c]
        else:
            ids = np.unique(instance[category == c])
            d = np.array([ok_a[instance == i].mean() - ok_b[instance == i].mean() for i in ids])
        centre += d.mean() / len(cats)
        boot += d[rng.integers(0, len(d), (resamples, len(d)))].mean(1) / len(cats)
    if mid == "pooled":  # the mean over all samples, every category weighted by its size
        centre = ok_a.mean() - ok_b.mean()
    elif mid == "boot":
        centre = boot.mean()
    lo, hi = np.percentile(boot, [(100 - pct) / 2, 100 - (100 - pct) / 2])
    return float(lo), float(centre), float(hi)


def test_bootstrap_rejects_resampling_samples():
    fails(E.check_paired_bootstrap, lambda *a, **k: _bootstrap(*a, **k, unit="sample"),
          "Do you resample samples instead of instances")  # fmt: skip


def test_bootstrap_rejects_resampling_across_categories():
    fails(E.check_paired_bootstrap, lambda *a, **k: _bootstrap(*a, **k, unit="across"), "wrong centre (mid)")


def test_bootstrap_rejects_the_pooled_mean_as_the_centre():
    fails(E.check_paired_bootstrap, lambda *a, **k: _bootstrap(*a, **k, mid="pooled"),
          "the mean over all samples would be")  # fmt: skip


def test_bootstrap_rejects_the_bootstrap_mean_as_the_centre():
    fails(E.check_paired_bootstrap, lambda *a, **k: _bootstrap(*a, **k, mid="boot"), "is not the observed difference")


def test_bootstrap_rejects_a_90_percent_interval():
    fails(E.check_paired_bootstrap, lambda *a, **k: _bootstrap(*a, **k, pct=90), "Is it the 95 % interval")


# --- the notebooks show the same reference and run the check -----------------------------------------------

IN_NOTEBOOKS = {  # notebook: (reference, the name the notebook gives the student's function)
    "02_triplane_field": ("bilinear_sample", "bilinear_sample"),
    "04_alternating_attention": ("farthest_points", "farthest_points"),
    "06_nocs_and_pose_heads": ("similarity_fit", "similarity_fit"),
    "07_losses": ("symmetric_nocs_loss", "symmetric_nocs_loss"),
    "09_evaluate": ("aligned_box_iou", "aligned_box_iou"),
    "11_does_the_field_help": ("paired_bootstrap", "bootstrap_interval"),
}


@pytest.mark.parametrize("notebook", sorted(IN_NOTEBOOKS))
def test_the_notebook_shows_the_reference_inline_and_runs_the_check(notebook):
    """The exercise cell holds exercises.py's reference, marked, under a markdown cell with the stub; the next
    cell runs the check and stored its "correct" line."""
    import inspect
    import json

    ref, name = IN_NOTEBOOKS[notebook]
    cells = json.loads((_PATH.parent / f"{notebook}.ipynb").read_text())["cells"]
    text = ["".join(c["source"]) for c in cells]
    k = next(i for i, t in enumerate(text) if f"def {name}(" in t and "# --- reference solution" in t)
    assert "raise NotImplementedError" in text[k - 1] and "delete the body and write your own" in text[k - 1]
    marker = "    # --- reference solution (replace with your own) ---\n"
    shown = text[k][text[k].index(f"def {name}(") :].replace(marker, "")
    assert shown.strip() == inspect.getsource(getattr(E, "reference_" + ref)).replace("reference_" + ref, name).strip()
    assert f"check_{ref}({name})" in text[k + 1]
    stored = "".join("".join(o.get("text", [])) for o in cells[k + 1].get("outputs", []))
    assert stored.startswith("correct: "), f"{notebook}: execute it with its outputs (the check's line is missing)"
