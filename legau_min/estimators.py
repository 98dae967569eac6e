"""Where the pose comes from: the regression head, the NOCS, or both (`--pose-from` of eval and predict).

The network predicts the pose twice over: the pose head regresses R, t and s, and the NOCS map gives
correspondences from which a similarity fit recovers them (NOCS, Wang et al. 2019). The options:

    head           the pose head's R, t, s (the paper's output)
    nocs           RANSAC Umeyama on the predicted NOCS, size from its extent (geometry.pose_from_nocs; NOCS's
                   own estimator)
    nocs_weighted  one Umeyama fit with each point weighted by its learned confidence 1 / b^2
                   (geometry.weighted_pose_from_nocs; needs Config.nocs_confidence)
    fused          the head's t and s, and the chordal mean of the head's rotation and nocs_weighted's
                   (geometry.mean_rotation; needs Config.nocs_confidence)

Which one ships is chosen on val by `tune-pose` (the rule: the highest val 5deg2cm among the estimators whose
IoU75 is not below the head's; the head if none beats it) and recorded in the checkpoint under RECORD_KEY;
`--pose-from auto` (eval's and predict's default) reads it, and a file without the record uses the head.
"""

from __future__ import annotations

import json
import time

import numpy as np

from .errors import ArgumentParser, BadInput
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
    """'auto' -> the estimator the checkpoint records (`pose_from` in the file; 'head' when it has none)."""
    if pose_from != "auto":
        return pose_from
    rec = getattr(blob_or_model, "recommended_pose_from", None)  # checkpoints.load_checkpoint sets it
    return rec["chosen"] if isinstance(rec, dict) and rec.get("chosen") in POSE_FROM else "head"


def choose(results: dict) -> str:
    """RULE applied to {estimator: {"5deg2cm", "IoU75", ...}} (fractions; "head" must be among them)."""
    head = results["head"]
    ok = [k for k, r in results.items() if r["IoU75"] >= head["IoU75"] and r["5deg2cm"] > head["5deg2cm"]]
    return max(ok, key=lambda k: results[k]["5deg2cm"]) if ok else "head"


def estimate_pose(pose_from: str, head: tuple, nocs, points, log_b=None, seed=0) -> tuple:
    """(R (3, 3), t (3,), size (3,)) of one sample, numpy float64.

    head: the pose head's (R, t, size); nocs (N, 3) predicted NOCS (clipped to [0, 1] here: an unsure head may
    step outside the cube, which the fits reject); points (N, 3) camera-frame metres; log_b (N,) the confidence
    head's output (None without one); seed: the RANSAC's (pose_from="nocs").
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
        return mean_rotation(R_h, R_w), t_h, s_h
    raise ValueError(f"pose_from must be one of {POSE_FROM}, got {pose_from!r}")


def tune_pose_main(argv=None) -> int:
    """`python -m legau_min tune-pose`: score every estimator the checkpoint supports on the val split and (--write)
    record the chosen one in the checkpoint, for `--pose-from auto`."""
    import numpy as np
    import torch

    from .checkpoints import SHIPPED_CHECKPOINT, load_checkpoint, read_checkpoint
    from .data import LegauDataset
    from .evaluate import evaluate_indices
    from .files import atomic_write

    ap = ArgumentParser(prog="python -m legau_min tune-pose", description=tune_pose_main.__doc__)
    ap.add_argument("--checkpoint", default=str(SHIPPED_CHECKPOINT), help="default: data_samples/legau_small.pt")
    ap.add_argument("--data", default="data/legau_small", help="dataset with the split (default %(default)s)")
    ap.add_argument("--split", default="val", help="choose on this split (default %(default)s; never test)")
    ap.add_argument("--json", default=None, help="also write the table's numbers here")
    ap.add_argument("--write", action="store_true", help="record the chosen estimator in the checkpoint")
    a = ap.parse_args(argv)
    if a.split == "test":
        raise BadInput("tune-pose chooses on val: the test split is for reporting, never for choosing")
    if a.json:
        from .files import check_writable_file

        check_writable_file(a.json, "--json")
    torch.set_num_threads(1)
    model, _ = load_checkpoint(a.checkpoint)
    ds = LegauDataset(a.data, a.split)
    occluded = np.asarray(ds.arrays["occluded"]) > 0
    names = [n for n in POSE_FROM if model.cfg.nocs_confidence or n not in NEEDS_CONFIDENCE]
    print(f"{a.checkpoint} on the {len(ds)} {a.split} samples of {a.data}, 1 thread")
    print("| pose from | 5deg2cm | 10deg5cm | IoU75 | camera | laptop | mug (handle visible) | occluded | s |")
    print("|---|---|---|---|---|---|---|---|---|")
    results = {}
    for name in names:
        t0 = time.perf_counter()
        res = evaluate_indices(model, ds, np.arange(len(ds)), name, None, 32, None, 0, False)
        o, pc, per = res["overall"], res["per_category"], res["per_sample"]
        ok = (per["rot_deg"] < 5) & (per["trans_cm"] < 2)
        results[name] = r = {"5deg2cm": o["5deg2cm"], "10deg5cm": o["10deg5cm"], "IoU75": o["IoU75"],
                             "fronts": {g: pc[g]["5deg2cm"] for g in ("camera", "laptop", "mug (handle visible)")
                                        if g in pc},
                             "occluded_5deg2cm": float(ok[occluded[per["index"]]].mean()),
                             "wall_s": time.perf_counter() - t0}  # fmt: skip
        fr = " | ".join(f"{100 * v:.1f}" for v in r["fronts"].values())
        print(f"| {name} | {100 * r['5deg2cm']:.1f} | {100 * r['10deg5cm']:.1f} | {100 * r['IoU75']:.1f} | {fr} | "
              f"{100 * r['occluded_5deg2cm']:.1f} | {r['wall_s']:.0f} |", flush=True)  # fmt: skip
    best = choose(results)
    print(f"chosen: {best} ({RULE})")
    record = {"chosen": best, "rule": RULE, "chosen_on": f"{a.split} split of {a.data} ({len(ds)} samples)",
              "candidates": results}  # fmt: skip
    if a.json:
        with atomic_write(a.json, "w") as f:
            f.write(json.dumps(record, indent=1) + "\n")
    if a.write:
        blob = read_checkpoint(a.checkpoint)
        blob[RECORD_KEY] = json.loads(json.dumps(record))
        with atomic_write(a.checkpoint) as f:
            torch.save(blob, f)
        print(f"wrote the choice into {a.checkpoint}: `--pose-from auto` = {best}")
    return 0


def bench_pose_main(argv=None) -> int:
    """`python -m legau_min bench-pose`: the time per crop of each estimator (a batch of one, the model's forward
    included, medians over held-out crops after a warm-up each)."""
    import statistics

    import numpy as np
    import torch

    from .checkpoints import SHIPPED_CHECKPOINT, load_checkpoint
    from .data import SAMPLES_DIR, LegauDataset
    from .errors import check_int
    from .evaluate import predict_batch

    ap = ArgumentParser(prog="python -m legau_min bench-pose", description=bench_pose_main.__doc__)
    ap.add_argument("--checkpoint", default=str(SHIPPED_CHECKPOINT), help="default: data_samples/legau_small.pt")
    ap.add_argument("--crops", type=int, default=20, help="held-out crops timed one by one (default %(default)s)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default %(default)s)")
    a = ap.parse_args(argv)
    check_int(a.crops, "--crops", 1)
    check_int(a.threads, "--threads", 1)
    torch.set_num_threads(a.threads)
    model, _ = load_checkpoint(a.checkpoint)
    ds = LegauDataset(SAMPLES_DIR, "val")
    idx = np.linspace(0, len(ds) - 1, a.crops).round().astype(np.int64)
    names = [n for n in POSE_FROM if model.cfg.nocs_confidence or n not in NEEDS_CONFIDENCE]
    print(f"{a.checkpoint}, {a.threads} thread(s); medians over {a.crops} held-out crops, after one warm-up each")
    for name in names:
        times = []
        for i in idx:
            b = ds.batch([int(i)])
            predict_batch(model, b, name)  # warm-up
            t0 = time.perf_counter()
            predict_batch(model, b, name)
            times.append(time.perf_counter() - t0)
        print(f"pose from {name:<13} {1000 * statistics.median(times):6.1f} ms per crop")
    return 0
