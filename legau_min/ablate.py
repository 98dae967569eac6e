"""The ablation study: `python -m legau_min ablate`. What does each part of LEGAU add?

Every arm trains the same network recipe (`train.TrainConfig`'s defaults, the shipped recipe) with one thing
changed, for the same number of steps, batch size, schedule and seeds, on the same data, and is scored on the
same held-out `test` split (shapes nobody tuned on). A seed sets the model's initialisation and the batch
order (every random choice of step s comes from [seed, s]); the data stay fixed.

Arms (ARMS, trained; DERIVED, scored from another arm's checkpoints at no training cost):

    full          the shipped recipe
    no_field      use_field=False: no triplane tokens, no Gaussians, no rendered losses
    no_semantic   semantic_features=False: Gaussians without feature channels (no feature loss)
    no_text       use_text=False: no text embedding; the category enters only via its mean size
    text_cross1   the paper's text conditioning: cross-attention to the one prompt token
    no_render     the field's tokens kept, no rendered and no 3D losses (render_objects=0, field_samples=0): the
                  decoder never trains
    tokens_only   the same as no_render, under the name of the verdict's control: the plane tokens in the
                  attention, no decoder run, no field losses (full - tokens_only: what the field's losses add;
                  tokens_only - no_field: what the 3 plane_res^2 plane tokens add as learned tokens, 192 in small)
    coupled       both trunk factors 0.1 instead of 0.01 (render_to_trunk, shape_to_trunk)
    no_field_2x   no_field trained for twice --steps, with its own schedule: the full arm's wall time at most
                  (equal wall-clock; a field step costs 2.1 to 2.6 no-field steps)
    observed, observed_anchored, anchored, means_no_colour, observed_no_colour, template
                  the field of this object (data_samples/results/field.md): the observed points in the planes
                  (observed_planes), the means learning from the 3D terms alone (means_from_shape), both, the
                  means free of the colour terms only (means_without_colour), observed with that (the shipped
                  recipe since: `full`), and the recipe before it (`template`); each arm sets both switches as it
                  was screened
    nocs_pose     `full`'s checkpoints, pose by NOCS + RANSAC Umeyama instead of the pose head
    <arm>_refineN `<arm>`'s checkpoints, head pose refined for N steps through the field (refine.py)

Layout: the run folders are RUNS/<arm>/seed<k>/ (a `train` run folder: last.pt, log.jsonl, train.out, plus
job.json, the job's settings, result.json, its scores, and samples.npz, its per-sample errors). The summary
goes to OUT/ablation.json, OUT/ablation.md and OUT/ablation.png (OUT/ablation_val.png: the val curves of runs that
logged them, adopted ones), and every run's per-sample errors to
OUT/ablation_samples.npz (`bundle_samples`; `load_samples` reads it back). `--resume` skips finished runs (result.json
present), continues half-finished ones from last.pt (exact: train's resume) and refuses a run folder whose
job.json names other settings (a stale run).

Statistics (`paired_bootstrap`): for each arm against `full`, the difference (arm minus full) of 10deg5cm and
5deg2cm as fractions, with a 95 % paired bootstrap interval. The unit of resampling is the test instance (the
samples of one instance are correlated); each arm's seeds are pooled (an instance's value is its success rate
over all samples of all seeds of that arm), so an interval covers shape sampling, and seed noise through the
pooled rates. Instances are resampled within their category, so each resample keeps the benchmark's mean over
categories. 10,000 resamples with a fixed seed; `mid` is the observed difference.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import sys
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from .categories import CATEGORY_NAMES
from .errors import ArgumentParser, BadInput, MissingFile, check_int
from .files import atomic_write
from .metrics import vus_scores
from .model import FIELD_CONFIG

# --------------------------------------------------------------------------------------------------
# 1. Arms
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Arm:
    doc: str  # one line for the tables
    model: dict = field(default_factory=dict)  # Config overrides of the `small` preset
    train: dict = field(default_factory=dict)  # TrainConfig overrides
    weights: dict = field(default_factory=dict)  # LossWeights overrides
    steps_factor: int = 1  # trained for this many times the study's --steps (with its own schedule to zero)


ARMS = {
    "full": Arm("the shipped recipe"),
    "no_field": Arm("no triplane tokens, Gaussians or rendered losses", model={"use_field": False}),
    "no_semantic": Arm("Gaussians without feature channels", model={"semantic_features": False}),
    "no_text": Arm("no text embedding (mean size only)", model={"use_text": False}),
    "text_cross1": Arm("the paper's cross-attention to one text token", model={"text_mode": "cross1"}),
    "no_render": Arm("field tokens kept, no field losses", train={"render_objects": 0, "field_samples": 0}),
    # the verdict's controls (issue: trained until it stops improving): no_field removes the plane tokens and the
    # field's losses at once; tokens_only keeps the tokens in the attention without either (the decoder is built
    # but never run: no_render under the name the verdict uses), coupled lets the field's gradient into the trunk
    "tokens_only": Arm(
        "the plane tokens in the attention, no decoder, no field losses",
        train={"render_objects": 0, "field_samples": 0},
    ),  # fmt: skip
    "coupled": Arm(
        "both trunk factors 0.1 (the field's gradient 10x stronger in the trunk)",
        weights={"render_to_trunk": 0.1, "shape_to_trunk": 0.1},
    ),  # fmt: skip
    # equal wall-clock: a no-field step costs less than half a field step (2.1-2.6x, step_cost.md), so no_field
    # trained for twice the steps has at most the full arm's training time (the comparison leans towards full)
    "no_field_2x": Arm(
        "no_field trained for twice the steps (its own schedule): at most full's wall time",
        model={"use_field": False},
        steps_factor=2,
    ),  # fmt: skip
    # couplings of the field to pose (issue: does the field help pose?); the three model switches build the
    # rejected variants of variants.py (train builds every arm's model with variants.build_model)
    "geometry_to_trunk": Arm(
        "rendered depth and silhouette reach the trunk at 0.1 (colour stays at 0.01)",
        weights={"geometry_to_trunk": 0.1},
    ),  # fmt: skip
    "nocs_from_field": Arm("a second NOCS pass reads the field at the first estimate", model={"nocs_from_field": True}),
    "nocs_second_pass": Arm(
        "nocs_from_field's control: the second pass reads the first estimate, not the field",
        model={"nocs_second_pass": True},
    ),
    "pose_reads_field": Arm("the pose head reads the field over the whole cube", model={"pose_reads_field": True}),
    # the field of this object (issue: a field that reconstructs the instance, not its category's average)
    "observed": Arm(
        "the observed points at their predicted NOCS, scattered into planes by a U-Net of their own",
        model={"observed_planes": True},
        weights={"means_without_colour": False},
    ),  # fmt: skip
    "observed_anchored": Arm(
        "observed, and the means learn from the 3D terms alone (no rendered gradient)",
        model={"observed_planes": True},
        weights={"means_from_shape": True, "means_without_colour": False},
    ),  # fmt: skip
    "anchored": Arm(
        "the means learn from the 3D terms alone (no rendered gradient)",
        model={"observed_planes": False},
        weights={"means_from_shape": True, "means_without_colour": False},
    ),  # fmt: skip
    "means_no_colour": Arm(
        "the colour terms do not move the means; depth and silhouette still do (a second splat)",
        model={"observed_planes": False},
        weights={"means_without_colour": True},
    ),  # fmt: skip
    "template": Arm(
        "the recipe before version 4 of the field: no observed planes, every rendered term moves the means",
        model={"observed_planes": False},
        weights={"means_without_colour": False},
    ),  # fmt: skip
    "observed_no_colour": Arm(
        "observed, and the colour terms do not move the means (depth and silhouette still do)",
        model={"observed_planes": True},
        weights={"means_without_colour": True},
    ),  # fmt: skip
    # pose of objects with a front (issue: camera and laptop within 5 degrees and 2 centimetres)
    "front": Arm(
        "t and s in metres / 0.2 m, the rotation's angle, three pose heads, a NOCS confidence",
        model={"pose_heads": "three", "nocs_confidence": True},
        weights={"pose_length": 0.2, "rotation_form": "angle"},
    ),  # fmt: skip
    "no_field_front": Arm(
        "no_field with front's levers",
        model={"use_field": False, "pose_heads": "three", "nocs_confidence": True},
        weights={"pose_length": 0.2, "rotation_form": "angle"},
    ),  # fmt: skip
}
DERIVED = {"nocs_pose": ("full", "nocs", 0)}  # name: (base arm, pose_from, refine steps); plus <arm>_refineN
MAIN_ARMS = ("full", "no_field", "no_semantic", "no_text")  # the issue asks >= 3 seeds for these
FRONTS = ("camera", "laptop", "mug (handle visible)")  # categories (and the mug group) whose front matters
METRICS = ("10deg5cm", "5deg2cm", "IoU75", "VUS@10deg5cm", "VUS@5deg2cm")  # the tables' pose metrics, eval's keys
FIELD_METRICS = ("silhouette_iou", "psnr_masked", "psnr_flat_oracle", "chamfer_l1", "chamfer_l1_medoid")
DELTA_METRICS = {"10deg5cm": (10.0, 5.0), "5deg2cm": (5.0, 2.0), "IoU75": None, "VUS@5deg2cm": (5.0, 2.0, "vus")}
"""The metrics of the differences: (degrees, centimetres) a success threshold, None IoU75, (a, b, "vus") a sample's
share of the VUS@a deg b cm grid (metrics.vus_scores): it still has headroom where 10deg5cm is near 95 %."""
GROUPS = FRONTS + ("occluded", "unoccluded")  # the breakdowns of the deltas; occluded: an occluder hides part
RESAMPLES = 10_000
MIN_INSTANCES = 5  # fewer test instances in a category: its interval is (nearly) degenerate; the tables warn
BOOTSTRAP_SEED = 0

PAIRS = (("tokens_only", "no_field"), ("full_refine10", "no_field"))
"""The differences a study reports beside "arm minus full" when it has both arms: what the plane tokens add as
learned tokens (3 plane_res^2 of them, 192 in `small`, without the field's losses), and what the field offers at test
time against a network that has none (refinement). Written as "ARM - BASE", with the same intervals and groups as
the deltas."""

# The paper's Table 2 (LEGAU), 10deg5cm in points: (dataset, full, without). Its printed percentages are relative.
PAPER_TABLE2 = {
    "no_field": ("HouseCat6D", 57.4, 52.0),
    "no_semantic": ("HouseCat6D", 57.4, 55.1),
    "no_text": ("SOPE", 44.2, 40.7),
}


def arm_spec(name: str) -> dict:
    """{"kind": "train" | "derived", ...} for an arm name; an unknown name is a BadInput listing the known ones."""
    if name in ARMS:
        spec = {"kind": "train", "arm": name, **asdict(ARMS[name])}
        if spec["steps_factor"] == 1:
            del spec["steps_factor"]  # the job.json files of studies before the factor existed stay valid
        return spec
    m = re.fullmatch(r"(\w+?)_refine(\d+)", name)
    if name in DERIVED or (m and m.group(1) in ARMS):
        base, pose_from, refine = DERIVED[name] if name in DERIVED else (m.group(1), "head", int(m.group(2)))
        if refine and ARMS[base].model.get("use_field") is False:
            raise BadInput(f"arm {name}: refinement needs a field, and {base} has none")
        return {"kind": "derived", "arm": name, "base": base, "pose_from": pose_from, "refine": refine}
    known = ", ".join(list(ARMS) + list(DERIVED) + ["<arm>_refineN"])
    raise BadInput(f"unknown arm {name!r}; known arms: {known}")


# --------------------------------------------------------------------------------------------------
# 2. One job: train one (arm, seed), then score it on the test split
# --------------------------------------------------------------------------------------------------


def job_settings(spec: dict, seed: int, study: dict) -> dict:
    """What a run folder's job.json records: everything that must match for --resume to reuse the run."""
    keys = ("config", "data", "steps", "batch_size", "val_samples") if spec["kind"] == "train" else ()
    split = {"split": study["split"]} if study.get("split", "test") != "test" else {}  # old job.json files: test
    settings = {**spec, "seed": seed, "test_data": study["test_data"], **split, **{k: study[k] for k in keys}}
    if "steps" in settings:
        settings["steps"] *= spec.get("steps_factor", 1)
    return settings


def _tee(path: Path):
    """A log function that appends lines to `path` (one job's train.out)."""

    def log(msg: str) -> None:
        with open(path, "a") as f:
            f.write(str(msg) + "\n")

    return log


def score_checkpoint(ckpt, test_data, pose_from: str = "head", refine: int = 0, batch_size: int = 32,
                     split: str = "test") -> dict:  # fmt: skip
    """eval's tables of checkpoint `ckpt` on the whole `split` (test) of `test_data`, with per-sample errors.

    Returns {"overall", "per_category", "samples": {"instance", "category", "rot_deg", "trans_cm", "iou",
    "handle_visible", "occluded" (the hidden fraction)} (numpy arrays, one entry per sample), "eval_s", "refine_s_per_crop" (with refine)}.
    """
    import torch

    from .checkpoints import load_checkpoint
    from .data import LegauDataset
    from .evaluate import canonical_medoid_surfaces, evaluate_indices

    torch.set_num_threads(1)
    model, _ = load_checkpoint(ckpt)
    ds = LegauDataset(test_data, split)
    t0 = time.perf_counter()
    kw = {"refine": refine} if refine else {}
    res = evaluate_indices(model, ds, np.arange(len(ds)), pose_from, None, batch_size, canonical_medoid_surfaces(),
                           0, model.cfg.use_field, **kw)  # fmt: skip
    per = res["per_sample"]
    out = {"overall": res["overall"], "per_category": res["per_category"], "eval_s": time.perf_counter() - t0,
           "samples": {"instance": np.asarray(ds.arrays["instance"])[per["index"]], "category": per["category"],
                       "rot_deg": per["rot_deg"], "trans_cm": per["trans_cm"], "iou": per["iou"],
                       "handle_visible": per["handle_visible"],
                       "occluded": np.asarray(ds.arrays["occluded"])[per["index"]]}}  # fmt: skip
    if "refine_s" in res:
        out["refine_s_per_crop"] = res["refine_s"] / len(ds)
    return out


def _write_result(folder: Path, r: dict, extra: dict) -> None:
    with atomic_write(folder / "samples.npz") as f:
        np.savez(f, **{k: np.asarray(v) for k, v in r.pop("samples").items()})
    with atomic_write(folder / "result.json", "w") as f:
        json.dump({**r, **extra}, f, indent=1)


def run_job(job: dict) -> dict:
    """Train and score one job (in a worker process). Returns {"name", "status": done | unfinished}.

    A train job resumes its run folder's last.pt when there is one; a run stopped by its time budget
    (`budget_min`) returns "unfinished" and is continued by the next `ablate --resume`.
    """
    import torch

    from .losses import LossWeights
    from .train import TrainConfig, read_checkpoint, train

    torch.set_num_threads(1)
    folder, s = Path(job["folder"]), job["settings"]
    folder.mkdir(parents=True, exist_ok=True)
    log = _tee(folder / "train.out")
    t0 = time.perf_counter()
    if s["kind"] == "derived":
        r = score_checkpoint(
            job["checkpoint"], s["test_data"], s["pose_from"], s["refine"], split=s.get("split", "test")
        )
        _write_result(folder, r, {"wall_s": time.perf_counter() - t0, "checkpoint": job["checkpoint"]})
        return {"name": job["name"], "status": "done"}
    last = folder / "last.pt"
    step = read_checkpoint(last)["step"] if last.exists() else 0
    wall = job.get("wall_s_before", 0.0)
    if step < s["steps"]:
        tc = TrainConfig(config=s["config"], data=s["data"], out=str(folder), steps=s["steps"],
                         batch_size=s["batch_size"], seed=s["seed"], threads=1, val_every=0,
                         val_samples=s["val_samples"], progress=False, max_minutes=job.get("budget_min", 0.0),
                         model=dict(s["model"]), weights=LossWeights(**s.get("weights", {})), **s["train"])  # fmt: skip
        res = train(tc, resume=last.exists(), log=log, overwrite=not last.exists())  # no last.pt: start afresh
        wall += time.perf_counter() - t0
        with atomic_write(folder / "wall_s.json", "w") as f:  # a resumed run adds to it; a kill leaves the old one
            json.dump({"wall_s": wall}, f)
        if res["budget_stop"] or res["interrupted"]:
            return {"name": job["name"], "status": "unfinished"}
        val = res["val"]
    else:
        val = json.loads((folder / "val.json").read_text()) if (folder / "val.json").exists() else None
    with atomic_write(folder / "val.json", "w") as f:
        json.dump(val, f)
    blob = read_checkpoint(last)
    t1 = time.perf_counter()
    r = score_checkpoint(last, s["test_data"], split=s.get("split", "test"))
    wall += time.perf_counter() - t1
    step_s = blob.get("elapsed_s", float("nan")) / max(1, blob["step"])
    _write_result(folder, r, {"wall_s": wall, "step_s": step_s, "train_s": blob.get("elapsed_s"), "val": val,
                              "step": blob["step"]})  # fmt: skip
    return {"name": job["name"], "status": "done"}


# --------------------------------------------------------------------------------------------------
# 3. Statistics
# --------------------------------------------------------------------------------------------------


def success(s: dict, metric: str) -> np.ndarray:
    """Per-sample success of `metric` as eval counts it: rotation < a degrees and translation < b cm (strict), for
    IoU75 a 3D IoU > 0.75 (strict), or for a VUS its share of the grid (floats in [0, 1]; their mean is eval's VUS).
    s: one seed's sample arrays."""
    spec = DELTA_METRICS[metric]
    if spec is None:
        return np.asarray(s["iou"]) > 0.75
    if len(spec) == 3:
        return vus_scores(s["rot_deg"], s["trans_cm"], spec[0], spec[1])
    deg, cm = spec
    return (np.asarray(s["rot_deg"]) < deg) & (np.asarray(s["trans_cm"]) < cm)


def group_mask(s: dict, group: str | None) -> np.ndarray | None:
    """The samples of one seed's arrays in `group`: a category ("camera"), "mug (handle visible)", "occluded"
    (an occluder hides part of the object) or "unoccluded"; None: all. Returns None when the arrays do not record
    what the group needs (samples.npz of a study before occlusion was recorded)."""
    n = len(np.asarray(s["category"]))
    if group is None:
        return np.ones(n, bool)
    if group in ("occluded", "unoccluded"):
        if "occluded" not in s:
            return None
        occ = np.asarray(s["occluded"]) > 0
        return occ if group == "occluded" else ~occ
    sel = np.asarray(s["category"]) == ("mug" if group.startswith("mug") else group)
    if group == "mug (handle visible)":
        sel &= np.asarray(s["handle_visible"]).astype(bool)
    return sel


def instance_rates(samples: list[dict], metric: str, group: str | None = None) -> dict[int, tuple[str, float]]:
    """{instance: (category, success rate of `metric` over all samples of all the given seeds)}.

    samples: one per seed, the arrays of samples.npz. group: see `group_mask` (empty when it is not recorded).
    """
    hits, counts, cats = {}, {}, {}
    for s in samples:
        ok, sel = success(s, metric), group_mask(s, group)
        if sel is None:
            return {}
        for i, c, k in zip(np.asarray(s["instance"])[sel], np.asarray(s["category"])[sel], ok[sel], strict=True):
            hits[int(i)] = hits.get(int(i), 0.0) + float(k)
            counts[int(i)] = counts.get(int(i), 0) + 1
            cats[int(i)] = str(c)
    return {i: (cats[i], hits[i] / counts[i]) for i in hits}


def group_rate(s: dict, metric: str, group: str | None) -> float:
    """One seed's success rate of `metric` in `group` (None: all samples), averaged over categories (eval's mean);
    NaN if empty."""
    ok, sel = success(s, metric), group_mask(s, group)
    if sel is None or not sel.any():
        return float("nan")
    cat = np.asarray(s["category"])[sel]
    return float(np.mean([ok[sel][cat == c].mean() for c in np.unique(cat)]))


def paired_bootstrap(arm: dict, base: dict, resamples: int = RESAMPLES, seed: int = BOOTSTRAP_SEED) -> list[float]:
    """[lo, mid, hi]: the 95 % paired bootstrap interval of (arm - base), each {instance: (category, rate)}.

    Only instances both have are paired. A resample draws, within each category, as many instances as it has,
    with replacement, and averages the per-instance differences per category, then over categories (eval's
    mean over categories). mid is the difference on the data themselves, not a resample's.
    """
    common = sorted(set(arm) & set(base))
    if not common:
        return [float("nan")] * 3
    cats = sorted({base[i][0] for i in common})
    rng = np.random.default_rng(seed)
    mid, boot = 0.0, np.zeros(resamples)
    for c in cats:
        d = np.array([arm[i][1] - base[i][1] for i in common if base[i][0] == c])
        mid += d.mean() / len(cats)
        boot += d[rng.integers(0, len(d), (resamples, len(d)))].mean(axis=1) / len(cats)
    lo, hi = np.percentile(boot, [2.5, 97.5])
    return [float(lo), float(mid), float(hi)]


def seed_bootstrap(arm: list[dict], base: list[dict], metric: str, group: str | None = None,
                   resamples: int = RESAMPLES, seed: int = BOOTSTRAP_SEED) -> list[float]:  # fmt: skip
    """[lo, mid, hi]: the 95 % interval of (arm - base) that also resamples the training seeds.

    arm, base: the per-seed sample arrays (samples.npz) of each arm. A resample first draws as many training
    seeds as each arm has, with replacement (the same draw for both arms when they have the same seeds: seed k of
    every arm sees the same batches; the arrays' "seed" key names it, and arrays without one pair by position),
    then instances within their category as `paired_bootstrap`
    does; an instance's rate is its mean over the drawn seeds. This adds the spread between training runs, which
    pooling the seeds hides (three seeds of one recipe differ by about 2 points). mid is the observed difference.
    An arm with one seed gives [nan, nan, nan]: one run cannot show the spread between runs (its resamples would
    all draw the same run), so is_real never calls its differences real.
    """
    if len(arm) < 2 or len(base) < 2:
        return [float("nan")] * 3
    per = [[instance_rates([s], metric, group) for s in x] for x in (arm, base)]
    common = sorted(set.intersection(*(set(r) for x in per for r in x))) if per[0] and per[1] else []
    if not common:
        return [float("nan")] * 3
    cat_of = per[1][0]
    cats = sorted({cat_of[i][0] for i in common})
    rates = [np.array([[r[i][1] for i in common] for r in x]) for x in per]  # (seeds, instances) per arm
    rng = np.random.default_rng(seed)
    na, nb = len(rates[0]), len(rates[1])
    draw_a = rng.integers(0, na, (resamples, na))
    same = na == nb and [s.get("seed") for s in arm] == [s.get("seed") for s in base]  # a study half-way: {0, 2}
    draw_b = draw_a if same else rng.integers(0, nb, (resamples, nb))
    diff = rates[0][draw_a].mean(1) - rates[1][draw_b].mean(1)  # (resamples, instances)
    mid, boot = 0.0, np.zeros(resamples)
    for c in cats:
        cols = np.array([k for k, i in enumerate(common) if cat_of[i][0] == c])
        mid += (rates[0][:, cols].mean(0) - rates[1][:, cols].mean(0)).mean() / len(cats)
        pick = cols[rng.integers(0, len(cols), (resamples, len(cols)))]
        boot += np.take_along_axis(diff, pick, 1).mean(1) / len(cats)
    lo, hi = np.percentile(boot, [2.5, 97.5])
    return [float(lo), float(mid), float(hi)]


def is_real(*intervals) -> bool:
    """A difference is real when every given [lo, mid, hi] excludes 0 on the same side and none is degenerate
    (lo == hi: too few test instances, or seeds, to estimate a spread)."""
    ivs = [iv for iv in intervals if iv is not None]
    if not ivs or any(math.isnan(iv[1]) or not iv[2] > iv[0] for iv in ivs):
        return False
    return all(iv[0] > 0 for iv in ivs) or all(iv[2] < 0 for iv in ivs)


def _mean_std(values: list[float]) -> tuple[float, float]:
    v = np.asarray([x for x in values if x is not None and not math.isnan(x)], np.float64)
    if not len(v):
        return float("nan"), float("nan")
    return float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else float("nan")


# --------------------------------------------------------------------------------------------------
# 4. The summary: ablation.json, ablation.md, ablation.png
# --------------------------------------------------------------------------------------------------


def decoder_trains(name: str) -> bool:
    """Whether the arm's Gaussian decoder learns anything: a field, and a rendered or 3D term that reaches it
    (tokens_only and no_render build the decoder and never run it; their field metrics are not reported)."""
    from .train import TrainConfig, field_count

    base = ARMS[arm_spec(name).get("base", name)]
    tc = TrainConfig(**base.train)
    return base.model.get("use_field", True) is not False and field_count(tc, tc.batch_size, tc.render_objects) > 0


def val_log(folder: Path) -> tuple[list[dict], int | None]:
    """A train run's validations during training, ([{"step", "metrics"}, ...], the val samples each scored): the
    records of its log.jsonl, or of the folder an adopted run came from (adopted_from.txt), or those its checkpoint
    carries (an exported file's train_log). The runs an ablation trains validate once, at the end (val_every 0); an
    adopted run (a shipped or length-study run) may have logged one every 500 steps: the curve the val figure draws."""
    from .checkpoints import read_checkpoint
    from .runs import val_records

    last = folder / "last.pt"
    if not last.exists():
        return [], None  # a derived arm: it scores another arm's checkpoint
    blob = read_checkpoint(last)
    origin = folder / "adopted_from.txt"
    origins = [Path(origin.read_text().strip()).parent / "log.jsonl"] if origin.exists() else []
    return val_records(folder, blob, origins), (blob.get("train_config") or {}).get("val_samples")


def summarise(study: dict, runs: Path) -> dict:
    """Collect every finished run of the study into the ablation.json layout (see the issue)."""
    arms, samples = {}, {}
    for name, seeds in study["seeds"].items():
        per_seed, samples[name] = {}, []
        for k in seeds:
            f = runs / name / f"seed{k}"
            if not (f / "result.json").exists():
                continue
            r = json.loads((f / "result.json").read_text())
            cats = {c: r["per_category"][c] for c in list(CATEGORY_NAMES) + list(FRONTS) if c in r["per_category"]}
            vals, n_val = val_log(f)
            val = r.get("val")
            if val is None and vals and vals[-1]["step"] == r.get("step") and n_val == study["val_samples"]:
                val = vals[-1]["metrics"]  # an adopted run: its own end-of-run validation, from its log
            wall = r.get("wall_s")  # this machine's seconds in run_job; a run killed mid-way loses its killed part
            if (f / "adopted_from.txt").exists() and wall is not None and r.get("train_s") is not None:
                wall += r["train_s"]  # trained elsewhere: its training seconds, then the scoring here
            overall = r["overall"]
            if not decoder_trains(name):  # the decoder is built but never trained: its renders score nothing
                overall = {key: v for key, v in overall.items() if key not in FIELD_METRICS}
            per_seed[str(k)] = {"overall": overall, "per_category": cats, "wall_s": wall,
                                "train_s": r.get("train_s"), "step_s": r.get("step_s"), "val": val,
                                "val_curve": [[e["step"], e["metrics"]["5deg2cm"]] for e in vals],
                                "refine_s_per_crop": r.get("refine_s_per_crop")}  # fmt: skip
            with np.load(f / "samples.npz") as z:
                samples[name].append({"seed": k, **{key: z[key] for key in z.files}})  # seed: seed_bootstrap pairs
        if not per_seed:
            continue
        runs_ = list(per_seed.values())
        keys = [k for k in runs_[0]["overall"] if isinstance(runs_[0]["overall"][k], (int, float))]
        mean, std = {}, {}
        for k in keys:
            mean[k], std[k] = _mean_std([r["overall"].get(k) for r in runs_])
        for k in ("wall_s", "train_s", "step_s", "refine_s_per_crop"):
            if all(r.get(k) is not None for r in runs_):
                mean[k], std[k] = _mean_std([r[k] for r in runs_])
                mean[k + "_median"] = float(np.median([r[k] for r in runs_]))  # robust to one run on a loaded machine
        cat_mean, cat_std = {}, {}
        for c in runs_[0]["per_category"]:
            cat_mean[c], cat_std[c] = {}, {}
            for k in METRICS:
                cat_mean[c][k], cat_std[c][k] = _mean_std([r["per_category"][c][k] for r in runs_])
        groups = {g: {m: _mean_std([group_rate(x, m, g) for x in samples[name]]) for m in DELTA_METRICS}
                  for g in GROUPS}  # fmt: skip
        spec = arm_spec(name)
        steps = study["steps"] * ARMS[spec.get("base", name)].steps_factor
        arms[name] = {"doc": _doc(name), "steps": steps, "seeds": per_seed, "mean": mean, "std": std,
                      "per_category_mean": cat_mean, "per_category_std": cat_std,
                      "groups": {g: {m: v[0] for m, v in d.items()} for g, d in groups.items()},
                      "groups_std": {g: {m: v[1] for m, v in d.items()} for g, d in groups.items()}}  # fmt: skip
    deltas = {name: difference(samples[name], samples["full"]) for name in arms
              if name != "full" and samples[name] and samples.get("full")}  # fmt: skip
    pairs = {f"{a} - {b}": difference(samples[a], samples[b]) for a, b in PAIRS if samples.get(a) and samples.get(b)}
    small = []
    if any(samples.values()):
        first = next(x for x in samples.values() if x)[0]
        inst, cat = np.asarray(first["instance"]), np.asarray(first["category"])
        small = [f"{c} ({len(np.unique(inst[cat == c]))})" for c in np.unique(cat)
                 if len(np.unique(inst[cat == c])) < MIN_INSTANCES]  # fmt: skip
    missing = [f"{name}/seed{k}" for name, seeds in study["seeds"].items() for k in seeds
               if str(k) not in arms.get(name, {}).get("seeds", {})]  # fmt: skip
    return {"config": study, "arms": arms, "deltas": deltas, "pairs": pairs, "small_categories": small,
            "missing": missing}  # fmt: skip


def difference(a: list[dict], base: list[dict]) -> dict:
    """Arm a minus `base` (each a list of per-seed sample arrays): for every DELTA_METRICS the pooled instance
    interval, under "seeds" the one that resamples seeds too, under "fronts" / "fronts_seeds" both per GROUPS (each
    interval [lo, mid, hi], fractions), and under "real" whether both intervals exclude 0 (`is_real`)."""
    d = {m: paired_bootstrap(instance_rates(a, m), instance_rates(base, m)) for m in DELTA_METRICS}
    d["seeds"] = {m: seed_bootstrap(a, base, m) for m in DELTA_METRICS}
    d["fronts"] = {g: {m: paired_bootstrap(instance_rates(a, m, g), instance_rates(base, m, g))
                       for m in DELTA_METRICS} for g in GROUPS}  # fmt: skip
    d["fronts_seeds"] = {g: {m: seed_bootstrap(a, base, m, g) for m in DELTA_METRICS} for g in GROUPS}
    d["real"] = {m: is_real(d[m], d["seeds"][m]) for m in DELTA_METRICS}
    return d


def _doc(name: str) -> str:
    spec = arm_spec(name)
    if spec["kind"] == "train":
        return ARMS[name].doc
    if spec["refine"]:
        return f"{spec['base']}'s checkpoints, head pose refined {spec['refine']} steps through the field"
    return f"{spec['base']}'s checkpoints, pose by NOCS + RANSAC Umeyama"


def _pct(x: float) -> str:
    return "" if x is None or math.isnan(x) else f"{100 * x:.1f}"


def _pm(mean: dict, std: dict, k: str) -> str:
    if k not in mean or math.isnan(mean[k]):
        return ""
    s = std.get(k, float("nan"))
    return f"{100 * mean[k]:.1f}" + ("" if math.isnan(s) else f" ± {100 * s:.1f}")


def format_markdown(summary: dict) -> str:
    """The tables of ablation.md: per arm mean ± std over seeds (percent), then the deltas against full."""
    c, arms = summary["config"], summary["arms"]
    lines = [f"# Ablation: {c['steps']} steps, batch {c['batch_size']}, trained on {c['data']}, scored on the "
             f"{c['n_test']} {c.get('split', 'test')} samples of {c['test_data']}", "",
             *([f"**Unfinished**: {len(summary['missing'])} of {sum(map(len, c['seeds'].values()))} planned runs "
                f"have no score yet ({', '.join(summary['missing'])}); `ablate --resume` with the same options "
                "continues them, and the tables below hold the finished runs only.", ""]
               if summary.get("missing") else []),
             "Mean ± std over seeds (ddof 1), percent; the front columns are 10deg5cm; s/step and training (the "
             "checkpoint's training seconds, summed over resumes, validation and scoring excluded; the basis of an "
             "equal wall-clock comparison) are the median run's; no field metrics where the decoder never trains.",
             "", "| arm | seeds | 10deg5cm | 5deg2cm | IoU75 | VUS@10deg5cm | VUS@5deg2cm | camera | laptop "
             "| mug (handle visible) | silhouette IoU | PSNR (dB) | s/step | training (min) |", "|" + "---|" * 14]  # fmt: skip
    for name, a in arms.items():
        m, s, cm, cs = a["mean"], a["std"], a["per_category_mean"], a["per_category_std"]
        fronts = [_pm(cm[g], cs[g], "10deg5cm") if g in cm else "" for g in FRONTS]
        sil = _pm(m, s, "silhouette_iou")
        psnr = "" if math.isnan(m.get("psnr_masked", float("nan"))) else f"{m['psnr_masked']:.2f}"
        step = f"{m['step_s_median']:.2f}" if "step_s_median" in m else ""
        trained = f"{m['train_s_median'] / 60:.1f}" if "train_s_median" in m else ""
        label = name if a.get("steps", c["steps"]) == c["steps"] else f"{name} ({a['steps']:,} steps)"
        lines.append(f"| {label} | {len(a['seeds'])} | {_pm(m, s, '10deg5cm')} | {_pm(m, s, '5deg2cm')} | "
                     f"{_pm(m, s, 'IoU75')} | {_pm(m, s, 'VUS@10deg5cm')} | {_pm(m, s, 'VUS@5deg2cm')} | "
                     f"{' | '.join(fronts)} | {sil} | {psnr} | "
                     f"{step} | {trained} |")  # fmt: skip
    if any("groups" in a for a in arms.values()):
        lines += ["", "5deg2cm per group (mean ± std over seeds, percent; each group's mean over its categories):", "",
                  "| arm | " + " | ".join(GROUPS) + " |", "|" + "---|" * (len(GROUPS) + 1)]  # fmt: skip
        for name, a in arms.items():
            if "groups" in a:
                cells = [_pm(a["groups"][g], a["groups_std"][g], "5deg2cm") for g in GROUPS]
                lines.append(f"| {name} | " + " | ".join(cells) + " |")
    base = arms.get("full", {}).get("mean", {}).get("train_s_median")
    longer = [
        (n, a) for n, a in arms.items() if a.get("steps", c["steps"]) > c["steps"] and "train_s_median" in a["mean"]
    ]
    if base and longer:  # the equal wall-clock arms: how much of full's training time their longer schedule took
        lines += ["", "Training time against `full`'s (medians over seeds): " + "; ".join(
            f"{n} ({a['steps']:,} steps) {a['mean']['train_s_median'] / 60:.1f} min against {base / 60:.1f}, "
            f"{a['mean']['train_s_median'] / base:.2f} of it" for n, a in longer) + " (each run's own seconds, under "
            "whatever ran beside it; `bench-train --compare` times two recipes' steps side by side)."]  # fmt: skip
    curves = curves_of(summary)
    if curves:
        lines += ["", f"Val 5deg2cm during training ({c['val_samples']} val samples; the study's own runs validate "
                  f"once, at their end): {', '.join(curves)} ({len(next(iter(curves.values())))} validations), "
                  f"drawn in {c.get('name', 'ablation')}_val.png."]  # fmt: skip
    small = summary.get("small_categories")
    if small:
        lines += ["", f"**Too few test instances for an interval** in {', '.join(small)}: a bootstrap over so few "
                  "instances has (almost) no spread, and no difference is called real from it."]  # fmt: skip
    lines += ["", "Arm minus full, points (fraction x 100). Two 95 % bootstrap intervals for each difference: "
              f"**p**, paired over test instances with the seeds pooled, and **s**, which also resamples the training "
              f"seeds ({c['resamples']:,} resamples each, seed {c['bootstrap_seed']}; none where an arm has one seed, "
              "whose differences are then never called real); **real** = both exclude 0 on the same side.", "",
              "| arm | what it changes | " + " | ".join(DELTA_METRICS) + " | camera 5deg2cm | laptop 5deg2cm | "
              "mug (handle visible) 5deg2cm | occluded 5deg2cm | unoccluded 5deg2cm |",
              "|" + "---|" * (2 + len(DELTA_METRICS) + len(GROUPS))]  # fmt: skip
    for name, d in summary["deltas"].items():
        lines.append(f"| {name} | {arms[name]['doc']} | " + " | ".join(_delta_cells(d)) + " |")
    if summary.get("pairs"):
        lines += ["", "Other pairs, arm minus base (`ablate.PAIRS`; the same intervals):", "",
                  "| arm - base | " + " | ".join(DELTA_METRICS) + " | " + " | ".join(f"{g} 5deg2cm" for g in GROUPS)
                  + " |", "|" + "---|" * (1 + len(DELTA_METRICS) + len(GROUPS))]  # fmt: skip
        for name, d in summary["pairs"].items():
            lines.append(f"| {name} | " + " | ".join(_delta_cells(d)) + " |")
    if any(k in summary["deltas"] for k in PAPER_TABLE2):
        lines += ["", "Beside the paper's Table 2 (10deg5cm, points; the paper's datasets and scale, ours in miniature):",
                  "", "| ablation | paper: dataset, full -> without | paper: difference | here: difference [95 % interval] |",
                  "|---|---|---|---|"]  # fmt: skip
        for name, (ds, full, without) in PAPER_TABLE2.items():
            if name in summary["deltas"]:
                lines.append(f"| {name} | {ds}: {full} -> {without} | {without - full:+.1f} | "
                             f"{_delta(summary['deltas'][name]['10deg5cm'])} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def _delta_cells(d: dict) -> list[str]:
    """One row of a differences table: DELTA_METRICS overall, then 5deg2cm per GROUPS (`difference`'s layout)."""
    seeds = d.get("seeds", {})
    cells = [_delta(d[m], seeds.get(m)) for m in DELTA_METRICS]
    return cells + [_delta(d["fronts"][g]["5deg2cm"], d.get("fronts_seeds", {}).get(g, {}).get("5deg2cm"))
                    if g in d["fronts"] else "" for g in GROUPS]  # fmt: skip


def _delta(iv: list[float], seeds: list[float] | None = None) -> str:
    """'mid [lo, hi]' in points, with the seed-resampling interval after it when given; **real** per `is_real`."""
    lo, mid, hi = iv
    if math.isnan(mid):
        return ""
    text = f"{100 * mid:+.1f} p[{100 * lo:+.1f}, {100 * hi:+.1f}]"
    if seeds is not None and not math.isnan(seeds[1]):
        text += f" s[{100 * seeds[0]:+.1f}, {100 * seeds[2]:+.1f}]"
    return text + (" **real**" if is_real(iv, seeds) else "")


def plot_summary(summary: dict, path) -> None:
    """ablation.png: one panel per metric (arms on x, a dot per seed, the mean as a bar), and the deltas
    against full with their intervals. Drawn on a bare Figure (no pyplot, no backend switch)."""
    from matplotlib.figure import Figure

    arms = list(summary["arms"])
    panels = [("overall", k) for k in METRICS] + [(g, "10deg5cm") for g in FRONTS]
    fig = Figure(figsize=(18, 8.5), dpi=80, layout="constrained")
    axes = fig.subplots(3, 4).ravel()  # 8 panels of scores, then one of differences per DELTA_METRICS
    x = np.arange(len(arms))
    for ax, (where, k) in zip(axes, panels, strict=False):
        for j, name in enumerate(arms):
            a = summary["arms"][name]
            vals = [r["overall"][k] if where == "overall" else r["per_category"].get(where, {}).get(k, np.nan)
                    for r in a["seeds"].values()]  # fmt: skip
            vals = 100 * np.asarray(vals, np.float64)
            if not np.isfinite(vals).any():
                continue  # this category is not in the test split
            ax.bar(j, np.nanmean(vals), color="C0" if name == "full" else "C7", alpha=0.6)
            ax.plot(np.full(len(vals), j) + np.linspace(-0.15, 0.15, len(vals)), vals, "ko", ms=4)
        ax.set_title(f"{k} ({'mean over classes' if where == 'overall' else where})")
        ax.set_ylabel("percent")
        ax.set_xticks(x, arms, rotation=30, ha="right", fontsize=8)
        lo = min(100 * np.nanmin([r["overall"][k] for a in summary["arms"].values() for r in a["seeds"].values()])
                 if where == "overall" else 0, 100)  # fmt: skip
        ax.set_ylim(max(0, lo - 10) if where == "overall" else 0, 100)
    for ax, m in zip(axes[len(panels) :], DELTA_METRICS, strict=False):
        names = [n for n in arms if n in summary["deltas"]]
        kinds = (
            ("paired over instances, seeds pooled", False, "C3", -0.1),
            ("also resampling the seeds", True, "C0", 0.1),
        )
        for label, seeds, colour, dx in kinds:
            ivs = [summary["deltas"][n].get("seeds", {}).get(m) if seeds else summary["deltas"][n][m] for n in names]
            if not len(names) or any(v is None for v in ivs):
                continue
            iv = 100 * np.asarray(ivs, np.float64).reshape(-1, 3)
            if np.isnan(iv).all():
                continue  # one seed per arm: no seed interval to draw (nor a legend entry for it)
            ax.errorbar(np.arange(len(names)) + dx, iv[:, 1], yerr=[iv[:, 1] - iv[:, 0], iv[:, 2] - iv[:, 1]],
                        fmt="o", color=colour, capsize=4, label=f"95 % interval: {label}")  # fmt: skip
        if len(names):
            ax.set_xticks(np.arange(len(names)), names, rotation=30, ha="right", fontsize=8)
        ax.axhline(0, color="k", lw=0.8)
        ax.set_title(f"{m}: arm minus full")
        ax.set_ylabel("points")
    handles, labels = axes[len(panels)].get_legend_handles_labels()
    if handles:  # one legend for the row of differences, below it: inside a panel it hid an arm's interval
        fig.legend(handles, labels, loc="outside lower center", ncol=len(handles), fontsize=9)
    for ax in axes[len(panels) + len(DELTA_METRICS) :]:
        ax.set_visible(False)
    c = summary["config"]
    left = f"; unfinished: {len(summary['missing'])} planned runs missing" if summary.get("missing") else ""
    fig.suptitle(f"Ablation: {c['steps']} steps, batch {c['batch_size']}, {c.get('split', 'test')} split of {c['test_data']} "
                 f"(dots: seeds; bars: their mean{left})")  # fmt: skip
    with atomic_write(Path(path)) as f:
        fig.savefig(f, format="png")


def curves_of(summary: dict) -> dict[str, list]:
    """{"ARM seed K": [[step, val 5deg2cm], ...]} for every run that validated more than once during training."""
    return {f"{name} seed {k}": r["val_curve"] for name, a in summary["arms"].items() for k, r in a["seeds"].items()
            if len(r.get("val_curve") or []) > 1}  # fmt: skip


def plot_val_curves(summary: dict, path) -> None:
    """NAME_val.png: val 5deg2cm against the step of every run that logged validations during training (`curves_of`),
    the arms on one figure; the arms' own runs validate only at their end, so their points are in the json."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 3.6), dpi=100, layout="constrained")
    ax = fig.subplots()
    for label, curve in curves_of(summary).items():
        x, y = zip(*curve)
        ax.plot(x, [100 * v for v in y], "-" if label.startswith("full ") else "--", label=label)
    ax.set_xlabel("step")
    ax.set_ylabel(f"val 5deg2cm (%), {summary['config']['val_samples']} samples")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    with atomic_write(Path(path)) as f:
        fig.savefig(f, format="png")


SAMPLE_KEYS = ("rot_deg", "trans_cm", "iou")  # what differs between runs; the rest describes the test samples


def bundle_samples(study: dict, runs: Path, path) -> int:
    """Every finished run's per-sample errors in one small .npz (what a reader needs to redo the statistics
    without the run folders): "instance", "category", "handle_visible", "occluded" once (every run scores the
    same test samples in the same order: checked), and "ARM/seedK/rot_deg", ".../trans_cm", ".../iou" (float32)
    per run. Returns the number of runs written."""
    arrays, first = {}, None
    for name, seeds in study["seeds"].items():
        for k in seeds:
            f = runs / name / f"seed{k}" / "samples.npz"
            if not f.exists():
                continue
            with np.load(f) as z:
                s = {key: z[key] for key in z.files}
            if first is None:
                first = s
                arrays.update({key: np.asarray(s[key]) for key in ("instance", "category", "handle_visible",
                                                                     "occluded") if key in s})  # fmt: skip
            elif not np.array_equal(s["instance"], first["instance"]):
                raise BadInput(f"{f}: its test samples are not those of the other runs; score every arm on one split")
            for key in SAMPLE_KEYS:
                arrays[f"{name}/seed{k}/{key}"] = np.asarray(s[key], np.float32)
    with atomic_write(Path(path)) as fh:
        np.savez_compressed(fh, **arrays)
    return sum(key.endswith("/iou") for key in arrays)


def load_samples(path) -> dict[str, list[dict]]:
    """bundle_samples's file -> {arm: [one dict per seed, in seed order, with the sample arrays]}, the `samples`
    that instance_rates, paired_bootstrap and seed_bootstrap take."""
    with np.load(path) as z:
        shared = {key: z[key] for key in z.files if "/" not in key}
        runs = {}
        for key in z.files:
            if "/" in key:
                arm, seed, what = key.split("/")
                runs.setdefault(arm, {}).setdefault(int(seed[4:]), dict(shared))[what] = z[key]
    return {arm: [by_seed[k] for k in sorted(by_seed)] for arm, by_seed in runs.items()}


def compare(arm: list[dict], base: list[dict]) -> dict:
    """Two recipes' per-seed sample arrays (load_samples's lists, scored on the same samples) -> {metric: {"arm",
    "base" (per-seed scores, eval's mean over categories), "p", "s" (the two intervals of arm - base), "real"}}:
    what a study's table says of one arm against full, for runs that no single study trained (other data)."""
    out = {}
    for metric in DELTA_METRICS:
        score = [[group_rate(x, metric, None) for x in runs] for runs in (arm, base)]  # eval's mean over categories
        p = paired_bootstrap(instance_rates(arm, metric), instance_rates(base, metric))
        sb = seed_bootstrap(arm, base, metric)
        out[metric] = {"arm": score[0], "base": score[1], "p": p, "s": sb, "real": is_real(p, sb)}
    return out


def _compare_main(path: str, arm: str, base: str) -> int:
    bundle = load_samples(path)
    for name in (arm, base):
        if name not in bundle:
            raise BadInput(f"--compare: {path} holds no arm {name!r}; it holds {', '.join(sorted(bundle))}")
    res = compare(bundle[arm], bundle[base])
    print(f"{arm} - {base}, points; p: paired over instances, seeds pooled; s: also resampling seeds")
    for metric, r in res.items():
        print(f"{metric}: {arm} {' / '.join(_pct(x) for x in r['arm'])}, {base} {' / '.join(_pct(x) for x in r['base'])};"
              f" difference {_delta(r['p'], r['s'])}")  # fmt: skip
    return 0


def write_outputs(study: dict, runs: Path, out: Path) -> dict:
    """OUT/NAME.json (the summary), NAME.md (its tables), NAME.png (its figure), NAME_samples.npz (bundle_samples),
    and NAME_val.png (`plot_val_curves`) when a run logged validations during training."""
    summary = summarise(study, runs)
    out.mkdir(parents=True, exist_ok=True)
    name = study.get("name", "ablation")
    with atomic_write(out / f"{name}.json", "w") as f:
        json.dump(summary, f, indent=1)
    if summary["arms"]:
        bundle_samples(study, runs, out / f"{name}_samples.npz")
    with atomic_write(out / f"{name}.md", "w") as f:
        f.write(format_markdown(summary))
    if summary["arms"]:
        plot_summary(summary, out / f"{name}.png")
    if curves_of(summary):
        plot_val_curves(summary, out / f"{name}_val.png")
    return summary


# --------------------------------------------------------------------------------------------------
# 5. The command
# --------------------------------------------------------------------------------------------------


def _ints(text: str, flag: str) -> list[int]:
    try:
        v = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise BadInput(f"{flag} takes comma-separated integers, e.g. 0,1,2; got {text!r}") from None
    if not v or len(set(v)) != len(v) or min(v) < 0:
        raise BadInput(f"{flag} needs distinct integers >= 0, got {text!r}")
    return v


def plan(study: dict, runs: Path) -> list[dict]:
    """The jobs in the order they should run: seed by seed (so a stopped study has whole seeds), the slow
    field arms first within a seed; a derived job after the base run it scores."""
    jobs = []
    slow_first = sorted(study["arms"], key=lambda n: ARMS[n].model.get("use_field") is False if n in ARMS else False)
    for k in sorted({s for seeds in study["seeds"].values() for s in seeds}):
        for name in slow_first:
            if k not in study["seeds"][name]:
                continue
            spec = arm_spec(name)
            job = {"name": f"{name}/seed{k}", "folder": str(runs / name / f"seed{k}"),
                   "settings": job_settings(spec, k, study), "after": None}  # fmt: skip
            if spec["kind"] == "derived":
                job["after"] = f"{spec['base']}/seed{k}"
                job["checkpoint"] = str(runs / spec["base"] / f"seed{k}" / "last.pt")
            jobs.append(job)
    return jobs


TRAJECTORY_FREE = ("out", "threads", "val_every", "val_samples", "log_every", "ckpt_every", "max_minutes", "cache",
                   "progress", "device", "splat_backend")  # fmt: skip
"""TrainConfig fields that cannot change the weights a run ends with (every random choice of step s comes from
[seed, s]; validation reads no training state); `--adopt` ignores them."""
FIELD_ONLY = ("render_objects", "render_views", "field_samples")
"""TrainConfig fields (with the field terms' LossWeights) that a model without a field never reads."""


def adopt_differences(blob_tc: dict, settings: dict) -> list[str]:
    """The recipe differences between a finished checkpoint's TrainConfig (as saved) and a train job's settings,
    ignoring TRAJECTORY_FREE, and for a no-field job FIELD_ONLY and the field terms' weights; [] = the same run.
    The model overrides are not compared as written (`{"observed_planes": true}` and `{}` build one model now that
    it is the default): `model_differences` compares the Config they build."""
    from dataclasses import asdict

    from .losses import ADDED_WEIGHTS, FIELD_TERMS, FIELD_WEIGHTS, LossWeights
    from .train import TrainConfig

    want = asdict(TrainConfig(config=settings["config"], data=settings["data"], steps=settings["steps"],
                              batch_size=settings["batch_size"], seed=settings["seed"], model=dict(settings["model"]),
                              weights=LossWeights(**settings.get("weights", {})), **settings["train"]))  # fmt: skip
    no_field = settings["model"].get("use_field") is False
    field_w = {*FIELD_WEIGHTS, *FIELD_TERMS}
    diffs = []
    for k, v in want.items():
        if k in TRAJECTORY_FREE or k == "model" or (no_field and k in FIELD_ONLY):
            continue
        theirs = blob_tc.get(k)
        if k == "weights":
            defaults = asdict(LossWeights())
            for wk, wv in v.items():
                if no_field and wk in field_w:
                    continue
                tv = (theirs or {}).get(wk, ADDED_WEIGHTS.get(wk, defaults[wk]))  # added later: the value it had
                if tv != wv:
                    diffs.append(f"weights.{wk}: {tv!r} vs {wv!r}")
        elif k == "data":
            if theirs is None or Path(theirs).resolve() != Path(v).resolve():
                diffs.append(f"data: {theirs!r} vs {v!r}")
        elif theirs != v:
            diffs.append(f"{k}: {theirs!r} vs {v!r}")
    return diffs


def model_differences(saved: dict, settings: dict) -> list[str]:
    """The differences between a checkpoint's model Config (as saved) and the Config the job's preset and
    overrides build today (a preset whose defaults changed since the file was written shows here, where the
    job's overrides alone would look the same)."""
    from dataclasses import asdict

    from .checkpoints import ADDED_SWITCHES
    from .train import TrainConfig

    want = asdict(TrainConfig(config=settings["config"], model=dict(settings["model"])).model_config())
    skip = {"mean_sizes", "image_encoder", "feature_dim"}  # filled in when built (registry sizes, encoder, its PCA)
    if not want["use_field"]:
        skip |= set(FIELD_CONFIG)
    diffs = []
    for k, v in want.items():
        if k in skip:
            continue
        theirs = saved.get(k, ADDED_SWITCHES.get(k))
        norm = lambda x: list(x) if isinstance(x, (list, tuple)) else x  # noqa: E731
        if norm(theirs) != norm(v):
            diffs.append(f"model.{k}: {theirs!r} vs {v!r}")
    return diffs


def adopt(jobs: list[dict], specs: list[str]) -> None:
    """--adopt ARM/seedK=CHECKPOINT: a run already trained with exactly the job's recipe becomes that job's run
    (its last.pt; the job then only scores it). The checkpoint must have finished the job's steps and have been
    trained with the same recipe (`adopt_differences`), else a BadInput names what differs."""
    from .train import read_checkpoint

    by_name = {j["name"]: j for j in jobs}
    for spec in specs:
        name, _, path = spec.partition("=")
        if name not in by_name or not path:
            raise BadInput(f"--adopt {spec!r}: give ARM/seedK=CHECKPOINT with a job of this study "
                           f"({', '.join(by_name)})")  # fmt: skip
        j = by_name[name]
        if j["settings"]["kind"] != "train":
            raise BadInput(f"--adopt {spec!r}: {name} is scored from another arm's checkpoints, not trained")
        blob = read_checkpoint(path)
        if blob["step"] != j["settings"]["steps"]:
            raise BadInput(f"--adopt {spec!r}: the checkpoint stopped at step {blob['step']}, the study runs "
                           f"{j['settings']['steps']}")  # fmt: skip
        diffs = adopt_differences(blob.get("train_config") or {}, j["settings"])
        diffs += model_differences(blob["model_config"], j["settings"])
        if diffs:
            raise BadInput(f"--adopt {spec!r}: trained with another recipe ({'; '.join(diffs)})")
        folder = Path(j["folder"])
        if (folder / "job.json").exists():
            continue  # adopted (or run) before: --resume goes on from it
        folder.mkdir(parents=True, exist_ok=True)
        with open(path, "rb") as src, atomic_write(folder / "last.pt") as dst:  # whole or not at all
            shutil.copyfileobj(src, dst)
        with atomic_write(folder / "adopted_from.txt", "w") as f:
            f.write(f"{Path(path).resolve()}\n")
        with atomic_write(folder / "job.json", "w") as f:  # last: job.json marks the folder as a run of the study
            json.dump({**j["settings"]}, f, indent=1)


def _check_folders(jobs: list[dict], resume: bool, overwrite: bool) -> list[dict]:
    """Refuse stale or unexpected run folders; returns the jobs still to run."""
    todo = []
    for j in jobs:
        f = Path(j["folder"])
        if overwrite and f.exists():
            shutil.rmtree(f)
        settings = f / "job.json"
        if settings.exists():
            if not resume:
                raise BadInput(f"{f} already holds a run of a study; --resume continues the study, --overwrite "
                               "starts these runs again")  # fmt: skip
            old = json.loads(settings.read_text())
            if old != json.loads(json.dumps(j["settings"])):
                diff = ", ".join(f"{k}: {old.get(k)!r} vs {v!r}" for k, v in j["settings"].items() if old.get(k) != v)
                raise BadInput(f"{f} is a stale run of other settings ({diff}); use another --runs or --overwrite")
        elif f.exists() and any(f.iterdir()):
            raise BadInput(f"{f} is not empty but holds no job.json; move it away or use --overwrite")
        if (f / "result.json").exists():
            continue  # finished: --resume skips it
        todo.append(j)
    return todo


def run_study(study: dict, runs: Path, out: Path, parallel: int, resume: bool, overwrite: bool,
              max_minutes: float = 0.0, log=print, adopted=()) -> dict:  # fmt: skip
    """Run every unfinished job of the study, `parallel` at a time, then write the summary. Returns it.
    adopted: --adopt specs (runs already trained with a job's recipe; see `adopt`)."""
    jobs = plan(study, runs)
    if adopted:
        adopt(jobs, adopted)
        resume = True  # an adopted run is continued (scored), like a half-finished one
    todo = _check_folders(jobs, resume, overwrite)
    done = {j["name"] for j in jobs} - {j["name"] for j in todo}
    if done:
        log(f"--resume: {len(done)} finished run(s) skipped: {', '.join(sorted(done))}")
    for j in todo:
        Path(j["folder"]).mkdir(parents=True, exist_ok=True)
        with atomic_write(Path(j["folder"]) / "job.json", "w") as f:
            json.dump(j["settings"], f, indent=1)
        wall = Path(j["folder"]) / "wall_s.json"
        j["wall_s_before"] = json.loads(wall.read_text())["wall_s"] if wall.exists() else 0.0
    t0, unfinished, running = time.perf_counter(), [], {}
    pending = list(todo)
    ctx = get_context("spawn")  # fresh interpreters: no torch thread pools or locks inherited
    with ProcessPoolExecutor(max_workers=parallel, mp_context=ctx) as pool:
        try:
            while pending or running:
                left = max_minutes - (time.perf_counter() - t0) / 60 if max_minutes else 0.0
                out_of_time = bool(max_minutes) and left <= 0
                started = {r["name"] for r in running.values()}
                for j in list(pending):
                    if len(running) >= parallel or out_of_time:
                        break
                    if j["after"] is not None and (j["after"] in started or j["after"] in {p["name"] for p in pending}):
                        continue  # its base run is not finished yet
                    if j["after"] is not None and not (Path(j["checkpoint"]).parent / "result.json").exists():
                        unfinished.append(j["name"])  # its base run stopped before the end: score it later
                        pending.remove(j)
                        continue
                    j["budget_min"] = max(left, 1e-3) if max_minutes else 0.0
                    log(f"[{time.perf_counter() - t0:7.0f} s] start {j['name']} -> {j['folder']}/train.out")
                    running[pool.submit(run_job, j)] = j
                    pending.remove(j)
                if out_of_time and not running:
                    unfinished += [j["name"] for j in pending]
                    break
                if not running:
                    break
                finished, _ = wait(running, return_when=FIRST_COMPLETED)
                for fut in finished:
                    j = running.pop(fut)
                    r = fut.result()
                    log(f"[{time.perf_counter() - t0:7.0f} s] {r['status']} {j['name']}")
                    if r["status"] != "done":
                        unfinished.append(j["name"])
        except KeyboardInterrupt:
            log("interrupted: the runs save their last.pt; `ablate --resume` continues")
            pool.shutdown(wait=True, cancel_futures=True)
            write_outputs(study, runs, out)
            raise
    summary = write_outputs(study, runs, out)
    if unfinished:
        log(f"unfinished (time budget): {', '.join(unfinished)}; `ablate --resume` with the same options continues")
    name = study.get("name", "ablation")
    log(f"wrote {out / (name + '.json')}, {out / (name + '.md')}, {out / (name + '.png')}")
    summary["unfinished"] = unfinished
    return summary


def main(argv=None) -> int:
    ap = ArgumentParser(prog="python -m legau_min ablate", description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--data", default="data/legau_small", help="training data with train/ and val/ (default %(default)s)"
    )
    ap.add_argument("--test-data", default=None,
                    help="dataset holding the test/ split to score on (default: --data)")  # fmt: skip
    ap.add_argument("--out", default="runs/ablation", help="where ablation.json/.md/.png go (default %(default)s)")
    ap.add_argument("--split", default="test", choices=("test", "val"),
                    help="the split of --test-data that scores the arms: test (the verdict) or val (screening; "
                         "choose there, report on test; default %(default)s)")  # fmt: skip
    ap.add_argument("--name", default="ablation",
                    help="file stem of the summary: OUT/NAME.json, .md, .png (default %(default)s)")  # fmt: skip
    ap.add_argument("--runs", default=None, help="where the run folders go (default: OUT/runs)")
    ap.add_argument("--arms", default="full,no_field,no_semantic,no_text,text_cross1,no_render,nocs_pose",
                    help="comma-separated arms (default %(default)s); see the module docstring")  # fmt: skip
    ap.add_argument("--seeds", default="0,1,2", help="training seeds of every arm (default %(default)s)")
    ap.add_argument("--seeds-per-arm", default="",
                    help="fewer seeds for some arms, e.g. text_cross1=2,no_render=2: the first K of --seeds")  # fmt: skip
    ap.add_argument(
        "--config", default="small", help="model preset of every arm (default %(default)s; tiny for a smoke test)"
    )
    ap.add_argument("--steps", type=int, default=1200, help="training steps of every arm (default %(default)s)")
    ap.add_argument("--batch-size", type=int, default=16, help="samples per step (default %(default)s)")
    ap.add_argument("--val-samples", type=int, default=240,
                    help="held-out val samples scored once at the end of each run (default %(default)s)")  # fmt: skip
    ap.add_argument("--parallel", type=int, default=2, help="runs side by side, one thread each (default %(default)s)")
    ap.add_argument(
        "--max-minutes",
        type=float,
        default=0.0,
        help="wall-time budget of this invocation; unfinished runs continue with --resume (0 = none)",
    )
    ap.add_argument("--resume", action="store_true", help="skip finished runs, continue half-finished ones")
    ap.add_argument("--adopt", action="append", default=[],
                    help="ARM/seedK=CHECKPOINT: a run already trained with exactly that job's recipe (checked) is "
                         "scored instead of trained again; repeatable")  # fmt: skip
    ap.add_argument("--overwrite", action="store_true", help="delete this study's run folders and start again")
    ap.add_argument("--compare", nargs=3, metavar=("SAMPLES", "ARM", "BASE"), default=None,
                    help="no training: ARM - BASE with both intervals, from a bundle of per-sample errors "
                         "(NAME_samples.npz)")  # fmt: skip
    a = ap.parse_args(argv)
    if a.compare:
        return _compare_main(*a.compare)
    check_int(a.steps, "--steps", 1)
    check_int(a.batch_size, "--batch-size", 1)
    check_int(a.parallel, "--parallel", 1)
    check_int(a.val_samples, "--val-samples", 0)
    if a.max_minutes < 0 or (a.max_minutes and a.max_minutes * 60 < 5):
        raise BadInput(f"--max-minutes {a.max_minutes} is too small for one training step and its scoring "
                       "(give at least 0.1, or 0 for no budget)")  # fmt: skip
    if a.resume and a.overwrite:
        raise BadInput("--resume and --overwrite contradict each other: choose one")
    if not re.fullmatch(r"[\w.-]+", a.name):
        raise BadInput(f"--name {a.name!r} must be a plain file stem (letters, digits, _ . -), e.g. ablation_5000")
    arms = [x.strip() for x in a.arms.split(",") if x.strip()]
    for name in arms:
        arm_spec(name)
    for name in arms:
        spec = arm_spec(name)
        if spec["kind"] == "derived" and spec["base"] not in arms:
            raise BadInput(f"arm {name} scores {spec['base']}'s checkpoints: add {spec['base']} to --arms")
    seeds = _ints(a.seeds, "--seeds")
    per_arm = {name: list(seeds) for name in arms}
    for item in filter(None, (x.strip() for x in a.seeds_per_arm.split(","))):
        name, _, k = item.partition("=")
        if name not in per_arm or not k.isdigit() or not 1 <= int(k) <= len(seeds):
            raise BadInput(f"--seeds-per-arm {item!r}: give ARM=K with ARM in --arms and 1 <= K <= {len(seeds)}")
        per_arm[name] = seeds[: int(k)]
    for name in arms:  # a derived arm has the seeds of its base
        spec = arm_spec(name)
        if spec["kind"] == "derived":
            per_arm[name] = [k for k in per_arm[name] if k in per_arm[spec["base"]]]
    data = Path(a.data)
    test_data = Path(a.test_data) if a.test_data else data
    for split, root in (("train", data), ("val", data), (a.split, test_data)):
        if not (root / split / "meta.json").exists():
            fix = ("make one with `python -m legau_min make-data --out DIR --test-instances-per-category 10 ...` "
                   "or name one with --test-data") if split == "test" else "make one with `python -m legau_min make-data`"  # fmt: skip
            raise MissingFile(f"{root} has no {split} split ({root / split / 'meta.json'} is missing); {fix}")
    out = Path(a.out)
    runs = Path(a.runs) if a.runs else out / "runs"
    from .files import check_writable_dir

    check_writable_dir(out, "--out")  # before any run: a study's summary must have somewhere to go
    check_writable_dir(runs, "--runs")
    n_test = json.loads((test_data / a.split / "meta.json").read_text()).get("n_samples")
    study = {"config": a.config, "data": str(data), "test_data": str(test_data), "split": a.split, "n_test": n_test,
             "steps": a.steps,
             "batch_size": a.batch_size, "val_samples": a.val_samples, "arms": arms, "seeds": per_arm,
             "resamples": RESAMPLES, "bootstrap_seed": BOOTSTRAP_SEED, "threads_per_run": 1, "parallel": a.parallel,
             "runs": str(runs), "name": a.name, "recipe": f"train.TrainConfig defaults, config {a.config} (small: the shipped recipe)"}  # fmt: skip
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        s = run_study(study, runs, out, a.parallel, a.resume, a.overwrite, a.max_minutes, adopted=a.adopt)
    except KeyboardInterrupt:
        return 130
    print(format_markdown(s))
    return 0


if __name__ == "__main__":
    sys.exit(main())
