"""Where the pose comes from: the regression head, the NOCS, or both (`--pose-from` of eval and predict).

The network predicts the pose twice over: the pose head regresses R, t and s, and the NOCS map gives
correspondences from which a similarity fit recovers them (NOCS, Wang et al. 2019). The options:

    head           the pose head's R, t, s (the paper's output)
    nocs           RANSAC Umeyama on the predicted NOCS, size from its extent (geometry.pose_from_nocs; NOCS's
                   own estimator)
    nocs_weighted  one Umeyama fit with each point weighted by its learned confidence 1 / b^2
                   (geometry.weighted_pose_from_nocs; needs Config.nocs_confidence, a rejected variant)
    fused          the head's t and s, and the chordal mean of the head's rotation and nocs_weighted's
                   (geometry.mean_rotation; needs Config.nocs_confidence, a rejected variant)

The two that need confidences were measured on val (data_samples/results/front_pose.md): the weighted fit beats
RANSAC but both stay below the head on the objects with a front, and `tune-pose` chose the head on both seeds.

Which one ships is chosen on val by `tune-pose` (the rule: the highest val 5deg2cm among the estimators whose
IoU75 is not below the head's; the head if none beats it) and recorded in the checkpoint under RECORD_KEY;
`--pose-from auto` (eval's and predict's default) reads it, and a file without the record uses the head.
"""

from __future__ import annotations

import numpy as np

from .errors import BadInput
from .geometry import mean_rotation, pose_from_nocs, weighted_pose_from_nocs

POSE_FROM = ("head", "nocs", "nocs_weighted", "fused")
"""The estimators, in the order of the module docstring."""
NEEDS_CONFIDENCE = ("nocs_weighted", "fused")
"""Estimators that read the NOCS confidence (Config.nocs_confidence)."""
RECORD_KEY = "pose_from"
"""The checkpoint key `tune-pose --write` fills: {"chosen", "rule", "chosen_on", "candidates"}."""
RULE = "the highest val 5deg2cm among the estimators whose IoU75 is not below the head's; the head if none beats it"


def check_pose_from(pose_from: str, cfg=None) -> None:
    """One line (BadInput) for an unknown estimator, or one that needs confidences the model was trained without."""
    if pose_from not in POSE_FROM:
        raise BadInput(f"unknown --pose-from {pose_from!r}; choose one of {', '.join(POSE_FROM)} (or auto)")
    if cfg is not None and pose_from in NEEDS_CONFIDENCE and not getattr(cfg, "nocs_confidence", False):
        raise BadInput(f"--pose-from {pose_from} needs the NOCS confidences, and this checkpoint was trained without "
                       "them (Config.nocs_confidence is off); use head or nocs, or train with "
                       "--model '{\"nocs_confidence\": true}'")  # fmt: skip


def resolve_pose_from(pose_from: str, blob_or_model) -> str:
    """'auto' -> the estimator the checkpoint records (RECORD_KEY in the file; 'head' when it has none).
    blob_or_model: a loaded model (checkpoints.load_checkpoint sets `recommended_pose_from`) or the file's dict."""
    if pose_from != "auto":
        return pose_from
    if isinstance(blob_or_model, dict):
        rec = blob_or_model.get(RECORD_KEY)
    else:
        rec = getattr(blob_or_model, "recommended_pose_from", None)
    return rec["chosen"] if isinstance(rec, dict) and rec.get("chosen") in POSE_FROM else "head"


def choose(results: dict) -> str:
    """RULE applied to {estimator: {"5deg2cm", "IoU75", ...}} (fractions; "head" must be among them)."""
    head = results["head"]
    ok = [k for k, r in results.items() if r["IoU75"] >= head["IoU75"] and r["5deg2cm"] > head["5deg2cm"]]
    return max(ok, key=lambda k: results[k]["5deg2cm"]) if ok else "head"


def align_about_y(R, R_ref):
    """R turned about its own y axis to lie nearest R_ref (a y-cone object's turn about y is arbitrary):
    R R_y(theta) with theta = atan2(A02 - A20, A00 + A22), A = R^T R_ref, which maximises trace(R_ref^T R R_y)."""
    A = R.T @ R_ref
    th = np.arctan2(A[0, 2] - A[2, 0], A[0, 0] + A[2, 2])
    c, s = np.cos(th), np.sin(th)
    return R @ np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def estimate_pose(pose_from: str, head: tuple, nocs, points, log_b=None, seed=0, sym: str = "none") -> tuple:
    """(R (3, 3), t (3,), size (3,)) of one sample, numpy float64.

    head: the pose head's (R, t, size); nocs (N, 3) predicted NOCS (clipped to [0, 1] here: an unsure head may
    step outside the cube, which the fits reject); points (N, 3) camera-frame metres; log_b (N,) the confidence
    head's output (None without one); seed: the RANSAC's (pose_from="nocs"); sym: the sample's symmetry label.
    For a `y-cone` sample `fused` first turns the NOCS fit about its y axis onto the head's rotation (both turns
    about y are arbitrary, and averaging two unrelated ones would tilt the mean's y axis).
    """
    R_h, t_h, s_h = (np.asarray(x, dtype=np.float64) for x in head)
    if pose_from == "head":
        return R_h, t_h, s_h
    nocs = np.clip(np.asarray(nocs, dtype=np.float64), 0.0, 1.0)
    points = np.asarray(points, dtype=np.float64)
    if pose_from == "nocs":
        R, t, s, _, _ = pose_from_nocs(nocs, points, seed=seed)
        return np.asarray(R), np.asarray(t), np.asarray(s)
    if log_b is None:
        raise ValueError(f"pose_from={pose_from!r} needs log_b (the model's NOCS confidences)")
    R_w, t_w, s_w, _ = weighted_pose_from_nocs(nocs, points, log_b)
    if pose_from == "nocs_weighted":
        return R_w, t_w, s_w
    if pose_from == "fused":
        return mean_rotation(R_h, align_about_y(R_w, R_h) if sym == "y-cone" else R_w), t_h, s_h
    raise ValueError(f"pose_from must be one of {POSE_FROM}, got {pose_from!r}")
