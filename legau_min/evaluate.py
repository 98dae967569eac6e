"""`python -m legau_min eval`: score a checkpoint the way Omni6DPose (cutoop) and NOCS do, on held-out instances.

Reading order: the field's per-view metrics (`silhouette_iou`, `masked_psnr`, `field_view_metrics`), inference over a
dataset (`predict_batch`), the shape reference (`medoid_surfaces`, `canonical_medoid_surfaces`), per-sample errors
and their summary (`evaluate_indices`, `summarise`), the tables (`format_tables`), the user's own meshes
(`mesh_batches`), the CLI.

What is measured (metrics.py holds the definitions, after cutoop):
- Pose: exact oriented-box IoU after symmetric snapping, symmetry-aware rotation error, translation error;
  the paper's table (AUC@IoU25/50/75, VUS@5deg2cm..10deg5cm) and the plain accuracies, computed per category
  and then averaged over the categories. Mugs are scored with the label of each sample: `none` when the handle
  is visible, `y-cone` when it is hidden (NOCS's protocol); the table also lists the two groups separately.
- `--pose-from head` scores the regressed pose; `--pose-from nocs` the NOCS + RANSAC-Umeyama baseline from
  the same network's NOCS (size from the 99th percentile of |NOCS - 0.5|, see geometry.pose_from_nocs);
  `nocs_weighted` and `fused` use the learned NOCS confidences (estimators.py); `auto` (the default) is what the
  checkpoint records, the head when it records nothing.
- Shape: Chamfer-L1 (canonical units, object diagonal 1) between the centres of the Gaussians with opacity
  >= 0.5 and the 2048 stored true-surface points of the instance. When no Gaussian reaches 0.5 the 64 most
  opaque are used and the sample is counted in `empty_fields`. No alignment about y is searched for y-cone
  objects: the field lives in the canonical frame the network was trained in. The reference to beat is the
  category's medoid training shape (among the training shape seeds 0-15, the one with the least mean Chamfer to
  the others; the same whatever dataset is evaluated), scored against the same held-out surfaces.
- Field (models with a Gaussian field): the canonical Gaussians rendered from each sample's V supervision views
  (black background, as the supervision renders) and compared with the true renders: `silhouette_iou`, the IoU
  of (rendered alpha > 0.5) with the true mask; `psnr_masked`, the RGB PSNR (dB, data range 1) over the true
  mask's pixels; `psnr_flat_oracle`, the same PSNR for the view painted in the object's true mean colour in that
  view, the floor a field must beat; `depth_err_masked`, the mean |rendered expected depth - true depth|
  (canonical units) over the pixels inside the true mask where alpha > 0.5, at the true pose: how far the field's
  surface sits from the object's. Each is a mean over views, then over samples.
"""

from __future__ import annotations

import json
import time
import warnings
from dataclasses import asdict
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch

from .categories import CATEGORY_NAMES
from .devices import (
    add_device_arg,
    add_threads_arg,
    batch_to,
    module_device,
    outputs_to_cpu,
    resolve_device,
    use_threads,
)
from .errors import ArgumentParser, BadInput, check_int
from .files import atomic_write
from .metrics import METRIC_KEYS, chamfer_l1, chamfer_parts, metrics_from_errors, pose_errors, seen_points
from .refine import refine_arg, resolve_refine

TABLE_KEYS = ["AUC@IoU25", "AUC@IoU50", "AUC@IoU75", "VUS@5deg2cm", "VUS@5deg5cm", "VUS@10deg2cm", "VUS@10deg5cm"]
"""The paper's table columns (Omni6DPose layout)."""
ACC_KEYS = ["IoU25", "IoU50", "IoU75", "5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm"]
OPACITY_MIN = 0.5  # Gaussians at or above this opacity count as the predicted surface
MIN_GAUSSIANS = 64  # fallback when no Gaussian reaches OPACITY_MIN
ALPHA_MIN = 0.5  # a rendered pixel with alpha above this is inside the predicted silhouette
FIELD_KEYS = ["silhouette_iou", "depth_err_masked", "psnr_masked", "psnr_flat_oracle"]
"""Per-sample field metrics (means over the supervision views), in per_sample, per_category and overall."""
SHAPE_KEYS = ["chamfer_l1", "chamfer_l1_medoid", "chamfer_l1_other", "chamfer_visible", "chamfer_hidden",
              "chamfer_visible_medoid", "chamfer_hidden_medoid"]  # fmt: skip
"""Per-sample shape metrics (Chamfer-L1, canonical units): the Gaussians against the instance's own surface, the
medoid shape against it, the Gaussians against another instance of the category (`other_instances`), and the
Gaussians' and the medoid's Chamfer to the seen and the hidden part of the surface (metrics.chamfer_parts)."""
MEDOID_SEEDS = 16  # the canonical medoid is chosen among the training shape seeds 0 .. MEDOID_SEEDS - 1


# --- the field's per-view metrics -------------------------------------------------------------------------


def silhouette_iou(alpha: torch.Tensor, mask: torch.Tensor, threshold: float = ALPHA_MIN) -> torch.Tensor:
    """IoU of the rendered silhouette (alpha > threshold) with the true mask, per view.

    alpha: (..., h, w) rendered opacity in [0, 1]; mask: (..., h, w) bool. Returns (...) float64; a view where
    both are empty scores 1.0 (nothing to see, nothing drawn).
    """
    pred, mask = alpha > threshold, mask.bool()
    inter = (pred & mask).sum((-2, -1)).double()
    union = (pred | mask).sum((-2, -1)).double()
    return torch.where(union > 0, inter / union.clamp(min=1), torch.ones_like(union))


def masked_psnr(rgb: torch.Tensor, true_rgb: torch.Tensor, mask: torch.Tensor, min_mse: float = 1e-10) -> torch.Tensor:
    """RGB PSNR in dB (data range 1: 10 log10(1 / MSE)) over the true mask's pixels x 3 channels, per view.

    rgb, true_rgb: (..., 3, h, w) in [0, 1]; mask: (..., 1, h, w) bool. Returns (...) float64, NaN where the
    mask is empty (no pixel to score; callers skip such views). MSE is clamped at min_mse so that a perfect
    render gives a finite 100 dB rather than inf.
    """
    m = mask.double().expand_as(rgb)
    se = ((rgb.double() - true_rgb.double()) ** 2 * m).sum((-3, -2, -1))
    n = m.sum((-3, -2, -1))
    psnr = 10 * torch.log10(1 / (se / n.clamp(min=1)).clamp(min=min_mse))
    return torch.where(n > 0, psnr, torch.full_like(psnr, float("nan")))


def masked_depth_error(depth: torch.Tensor, true_depth: torch.Tensor, alpha: torch.Tensor, mask: torch.Tensor,
                       threshold: float = ALPHA_MIN) -> torch.Tensor:  # fmt: skip
    """Mean |rendered depth - true depth| over the pixels inside the true mask where alpha > threshold, per view.

    depth: (..., h, w) the rendered expected depth sum(w z) / sum(w); true_depth: (..., h, w) the true z (canonical
    units, object diagonal 1); alpha: (..., h, w); mask: (..., h, w) bool. Returns (...) float64, NaN where no
    pixel qualifies. Only pixels that both the truth and the render cover are scored, so the number is the
    surface's position error, not the silhouette's (silhouette_iou measures that).
    """
    m = mask.bool() & (alpha > threshold)
    err = ((depth.double() - true_depth.double()).abs() * m).sum((-2, -1))
    n = m.sum((-2, -1))
    return torch.where(n > 0, err / n.clamp(min=1), torch.full_like(err, float("nan")))


def flat_colour_views(true_rgb: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(..., 3, h, w): each view painted in the true object's mean colour (per channel, over the mask's pixels
    of that view). The flat-colour oracle: `masked_psnr` of it is what a field with one right colour scores."""
    m = mask.to(true_rgb.dtype)
    mean = (true_rgb * m).sum((-2, -1), keepdim=True) / m.sum((-2, -1), keepdim=True).clamp(min=1)
    return mean.expand_as(true_rgb)


def _nanmean(x: torch.Tensor, dim: int) -> torch.Tensor:
    """Mean over `dim` ignoring NaN (NaN where every entry is NaN), without numpy's warning."""
    ok = ~torch.isnan(x)
    return torch.where(ok, x, 0).sum(dim) / ok.sum(dim)


@torch.no_grad()
def field_view_metrics(out, b, chunk_images: int = 32) -> dict[str, np.ndarray]:
    """Render each sample's canonical Gaussians from its V supervision views and score them against the truth.

    out: the model's output (means (B, K, 3), quats (B, K, 4), scales (B, K, 3), opacities (B, K), colors
    (B, K, 3)); b: the Batch (sup_rgb (B, V, 3, h, w), sup_mask (B, V, 1, h, w), sup_viewmat (B, V, 4, 4), sup_K
    (B, V, 3, 3)). Renders about `chunk_images` views per rasterizer call, so memory stays small. Returns
    {FIELD_KEYS: (B,) float64}: each the mean over views (psnr over the views with a non-empty mask).
    """
    from .splat import drop_transparent
    from .splat_gsplat import rasterize_torch as rasterize  # splat.rasterize on out's device (a GPU too)

    B, V, _, h, w = b.sup_rgb.shape
    per_view = {k: [] for k in FIELD_KEYS}
    step = max(1, chunk_images // V)  # whole samples per call
    for i in range(0, B, step):
        rows = slice(i, min(i + step, B))
        S = rows.stop - rows.start
        # (B, K, ...) -> (S * V, K, ...): each sample's Gaussians once per view
        kept = drop_transparent(
            out.opacities[rows], out.means[rows], out.quats[rows], out.scales[rows], out.colors[rows]
        )  # the same image: Gaussians below alpha 1/255 never show
        o, m, q, sc, c = (x[:, None].expand(S, V, *x.shape[1:]).reshape(S * V, *x.shape[1:]) for x in kept)
        r = rasterize(
            m, q, sc, o, c, b.sup_viewmat[rows].reshape(S * V, 4, 4), b.sup_K[rows].reshape(S * V, 3, 3), w, h
        )
        rgb = r.color.reshape(S, V, h, w, 3).permute(0, 1, 4, 2, 3).clamp(0, 1)
        true, mask = b.sup_rgb[rows], b.sup_mask[rows]
        alpha = r.alpha.reshape(S, V, h, w)
        per_view["silhouette_iou"].append(silhouette_iou(alpha, mask[:, :, 0]))
        depth = r.depth.reshape(S, V, h, w)
        per_view["depth_err_masked"].append(masked_depth_error(depth, b.sup_depth[rows][:, :, 0], alpha, mask[:, :, 0]))
        per_view["psnr_masked"].append(masked_psnr(rgb, true, mask))
        per_view["psnr_flat_oracle"].append(masked_psnr(flat_colour_views(true, mask), true, mask))
    return {k: _nanmean(torch.cat(v), 1).cpu().numpy() for k, v in per_view.items()}


# --- inference --------------------------------------------------------------------------------------------


@torch.no_grad()
def predict_batch(model, b, pose_from: str = "head", image_features=None, seed: int = 0,
                  field: bool = False, refine=0) -> dict:  # fmt: skip
    """Predictions for a Batch as numpy: R (B, 3, 3), t (B, 3), size (B, 3), nocs (B, N, 3), and, when the model
    has a field, the Gaussians' surface points (a list of (k_i, 3) canonical centres with opacity >= 0.5), the
    list `empty` (no Gaussian reached 0.5) and, with field=True, the FIELD_KEYS (B,) arrays (`field_view_metrics`).

    pose_from: one of estimators.POSE_FROM: "head" (regressed), "nocs" (pose_from_nocs on the predicted NOCS
    clipped to [0, 1], seeded per sample), "nocs_weighted" or "fused" (the NOCS confidences; estimators.py). refine: steps of test-time refinement through the field (an int, or a refine.RefineConfig),
    starting from that pose; 0 = none. With refinement `refine_s` (seconds spent refining this batch) and
    `refined` (B,) bool (the pose moved) are added.
    """
    from .estimators import POSE_FROM, estimate_pose

    if pose_from not in POSE_FROM:
        raise ValueError(f"pose_from must be one of {POSE_FROM}, got {pose_from!r}")
    dev = module_device(model)  # the model may sit on a GPU: the batch goes there, the numbers come back
    feats = None if image_features is None else image_features.to(dev)
    b_dev = batch_to(b, dev)
    out_dev = model(b_dev, image_features=feats)
    out = outputs_to_cpu(out_dev)
    res = {"nocs": out.nocs.numpy(), "R": out.rotation.numpy(), "t": out.translation.numpy(),
           "size": out.size.numpy()}  # fmt: skip
    if pose_from != "head":
        conf = getattr(out, "nocs_log_b", None)  # (B, N), or None without Config.nocs_confidence
        if pose_from != "nocs" and conf is None:
            raise ValueError(f"pose_from={pose_from!r} needs a model trained with Config.nocs_confidence")
        R, t, s = [], [], []
        for i in range(len(b)):
            log_b = None if conf is None else conf[i].double().numpy()
            Ri, ti, si = estimate_pose(pose_from, (res["R"][i], res["t"][i], res["size"][i]), out.nocs[i].double().numpy(),
                                       b.points[i].double().numpy(), log_b, seed=[seed, i], sym=b.sym[i])  # fmt: skip
            R.append(Ri), t.append(ti), s.append(si)
        res.update(R=np.stack(R), t=np.stack(t), size=np.stack(s))
    if refine:
        from .refine import RefineConfig, refine_pose

        rc = refine if isinstance(refine, RefineConfig) else RefineConfig(steps=int(refine))
        t0 = time.perf_counter()
        target = None
        if rc.w_feature > 0:
            from .encoder import feature_targets, load_feature_pca

            target = feature_targets(model.image_encoder, load_feature_pca(model.cfg.image_encoder), b.rgb,
                                     out_hw=(rc.resolution, rc.resolution))  # fmt: skip
        r = refine_pose(out, b, res["R"], res["t"], res["size"], rc, target)
        res.update(R=r["R"].numpy(), t=r["t"].numpy(), size=r["size"].numpy(), refined=r["improved"].numpy(),
                   refine_s=time.perf_counter() - t0)  # fmt: skip
    if out.means is not None:
        res["surface"], res["empty"] = [], []
        for i in range(len(b)):
            o = out.opacities[i]
            keep = o >= OPACITY_MIN
            res["empty"].append(not bool(keep.any()))
            if not keep.any():
                keep = torch.zeros_like(keep).index_fill_(0, o.topk(min(MIN_GAUSSIANS, len(o))).indices, True)
            res["surface"].append(out.means[i][keep].numpy())
        if field:
            res.update(field_view_metrics(out_dev, b_dev))  # rendered where the model runs
    return res


def medoid_surfaces(train_instances: dict, max_instances: int = 16, n_select: int = 512) -> dict[int, np.ndarray]:
    """{category id: (2048, 3) surface of that category's medoid among the given instances}.

    train_instances: a split's instances.npz or the like (category_id (I,), surface (I, 2048, 3)). The medoid
    minimises the mean Chamfer-L1 to the category's other instances (the first `max_instances`), each compared
    on `n_select` of its points (the choice only; the reported distances use all 2048). `eval` uses
    `canonical_medoid_surfaces()`, which is this function on the training shape seeds 0-15.
    """
    cats, surf = np.asarray(train_instances["category_id"]), np.asarray(train_instances["surface"])
    out = {}
    for c in np.unique(cats):
        idx = np.flatnonzero(cats == c)[:max_instances]
        if len(idx) == 1:
            out[int(c)] = surf[idx[0]]
            continue
        sub = surf[idx][:, :n_select]
        D = np.zeros((len(idx), len(idx)))
        for i in range(len(idx)):
            for j in range(i + 1, len(idx)):  # Chamfer-L1 is symmetric (bit for bit): half the pairs suffice
                D[i, j] = D[j, i] = float(chamfer_l1(sub[i], sub[j]))
        out[int(c)] = surf[idx[int(np.argmin(D.sum(1)))]]
    return out


@lru_cache(maxsize=4)
def _canonical_medoids(n_seeds: int) -> tuple:
    from .categories import category_id
    from .data import instance_surface
    from .shapes import make_object

    cats, surf = [], []
    for name in CATEGORY_NAMES:
        for seed in range(n_seeds):  # training shape seeds 0, 1, ... (data.instance_seed(i, "train") = i)
            cats.append(category_id(name))
            surf.append(instance_surface(make_object(name, seed), name, seed))
    med = medoid_surfaces({"category_id": np.array(cats), "surface": np.stack(surf)}, max_instances=n_seeds)
    for v in med.values():
        v.setflags(write=False)  # shared by every caller through the cache
    return tuple(sorted(med.items()))


def canonical_medoid_surfaces(n_seeds: int = MEDOID_SEEDS) -> dict[int, np.ndarray]:
    """{category id: (2048, 3) read-only surface of the category's medoid among the training shape seeds
    0 .. n_seeds - 1}, for all six categories, independent of any dataset on disk.

    The surfaces are exactly those make_data stores for these instances (data.instance_surface, seeded by
    (category, seed) alone), so on a dataset with >= 16 training instances per category this is the medoid of
    its training split. It costs 96 make_object calls and 6 x 120 Chamfer distances on 512 points, so it is
    computed once per process and cached in memory.
    """
    return dict(_canonical_medoids(int(n_seeds)))


def _group_metrics(iou, deg, cm) -> dict:
    m = metrics_from_errors(iou, deg, cm, np.zeros(len(iou), np.int64))
    m.update(n=int(len(iou)), rot_deg_mean=float(np.mean(deg)), rot_deg_median=float(np.median(deg)),
             trans_cm_mean=float(np.mean(cm)), iou_mean=float(np.mean(iou)))  # fmt: skip
    return m


def _group_means(per: dict, sel: np.ndarray) -> dict:
    """Shape and field metrics of the samples `sel`: means (NaN-skipping) of SHAPE_KEYS + FIELD_KEYS and the
    count of empty fields, for the keys `per` has."""
    m = {}
    for k in SHAPE_KEYS + FIELD_KEYS:
        if k in per:
            v = np.asarray(per[k], dtype=np.float64)[sel]
            m[k] = float(np.mean(v[~np.isnan(v)])) if (~np.isnan(v)).any() else float("nan")
    if "empty" in per:
        m["empty_fields"] = int(np.sum(np.asarray(per["empty"])[sel]))
    return m


def rear_views(gt_R, gt_t) -> np.ndarray:
    """(B,) bool: the camera is behind the object, on the -z side of its canonical frame (the laptop's hinge side).

    gt_R (B, 3, 3), gt_t (B, 3): object-to-camera poses. The camera centre in the object frame is -R^T t; a laptop's
    front is +z (the user's side, categories.py) and its lid stands at the back, so from a camera with a negative z
    there (behind the box centre) the lid's back hides the keyboard: the tilt of the base is then hard to see.
    """
    R, t = np.asarray(gt_R, np.float64), np.asarray(gt_t, np.float64)
    centre = -np.einsum("bji,bj->bi", R, t)  # R^T (-t), (B, 3)
    return centre[:, 2] < 0


def summarise(per: dict) -> dict:
    """Per-sample arrays -> {"overall", "per_category"} (metrics per category, then averaged over categories).

    Each category's (and each group's) shape and field values are means over its samples; `overall` takes the
    mean over the categories (not the groups), except `empty_fields`, a count summed over all samples. The groups:
    mugs with the handle visible and hidden (scored `none` and `y-cone`), and laptops seen from behind
    (`rear_views`) or not; each group also has its `share` of the category's samples.
    """
    cats = np.asarray(per["category"])
    names = [n for n in CATEGORY_NAMES if n in set(cats.tolist())]
    per_cat = {}
    for n in names:
        sel = cats == n
        per_cat[n] = {**_group_metrics(per["iou"][sel], per["rot_deg"][sel], per["trans_cm"][sel]),
                      **_group_means(per, sel)}  # fmt: skip
        groups = []
        if n == "mug":
            hv = np.asarray(per["handle_visible"])
            groups = [("mug (handle visible)", sel & hv), ("mug (handle hidden)", sel & ~hv)]
        if n == "laptop" and "gt_R" in per:
            rear = rear_views(per["gt_R"], per["gt_t"])
            groups = [("laptop (rear views)", sel & rear), ("laptop (other views)", sel & ~rear)]
        for label, s in groups:
            if s.any():
                per_cat[label] = {**_group_metrics(per["iou"][s], per["rot_deg"][s], per["trans_cm"][s]),
                                  **_group_means(per, s), "share": float(s.sum() / sel.sum())}  # fmt: skip
    for m in per_cat.values():  # how much closer the field is to its own instance than to another one
        if "chamfer_l1_other" in m:
            if np.isnan(m["chamfer_l1_other"]):  # the split holds one instance of the category: nothing to compare
                m["chamfer_l1_other"] = m["own_other_ratio"] = None
            else:
                m["own_other_ratio"] = m["chamfer_l1"] / m["chamfer_l1_other"]
    overall = metrics_from_errors(per["iou"], per["rot_deg"], per["trans_cm"], cats)
    for k in ["rot_deg_mean", "trans_cm_mean", "iou_mean"] + SHAPE_KEYS + ["own_other_ratio"] + FIELD_KEYS:
        vals = [per_cat[n][k] for n in names if per_cat[n].get(k) is not None and not np.isnan(per_cat[n][k])]
        if k in per_cat[names[0]] and vals:  # a category without another instance has no ratio: skipped
            overall[k] = float(np.mean(vals))
    overall["n"] = int(len(cats))
    if "empty" in per:
        overall["empty_fields"] = int(np.sum(per["empty"]))
    return {"overall": overall, "per_category": per_cat}


def other_instances(category_id) -> np.ndarray:
    """(I,) int64: for each instance of a split (category_id (I,)), the next instance id of the same category, after
    the last the first (deterministic: the split's own order); -1 where the category has no other instance."""
    cats = np.asarray(category_id)
    other = np.full(len(cats), -1, np.int64)
    for c in np.unique(cats):
        ids = np.flatnonzero(cats == c)
        if len(ids) > 1:
            other[ids] = np.roll(ids, -1)
    return other


def evaluate_batches(model, batches, pose_from: str = "head", medoids: dict | None = None, seed: int = 0,
                     field_metrics: bool = True, refine=0) -> dict:  # fmt: skip
    """Score (Batch, image_features or None, instance surfaces (B, 2048, 3) or None[, other surfaces]) tuples.

    The optional fourth entry: a list of B (2048, 3) surfaces of another instance of each sample's category, or
    None where the split has no other (`other_instances`); with it `chamfer_l1_other` is reported (NaN for None).
    medoids: {category id: (2048, 3)} shape reference (e.g. canonical_medoid_surfaces()); without it no Chamfer
    is reported. The seen and hidden parts of each surface (`chamfer_visible`, `chamfer_hidden`, and the medoid's)
    are defined by metrics.seen_points from the batch's NOCS targets of the points on the object. field_metrics:
    render the field from the supervision views for FIELD_KEYS (models with a field: one render per supervision view
    and sample; False skips it). refine: test-time refinement steps (or a
    refine.RefineConfig), see predict_batch.
    Returns {"overall", "per_category", "per_sample"} (per_sample: numpy arrays, one entry per sample), and with
    refinement "refine_s", the seconds spent refining (batched).
    """
    keys = ("category", "sym", "handle_visible", "iou", "rot_deg", "trans_cm", *SHAPE_KEYS,
            "empty", *FIELD_KEYS, "R", "t", "size", "gt_R", "gt_t", "gt_size", "index")  # fmt: skip
    acc = {k: [] for k in keys}
    medoid_cache = {}
    n_done, refine_s = 0, 0.0
    if refine and not model.cfg.use_field:
        raise BadInput("--refine needs a model with a field (Gaussians to render); this one has use_field=False")
    model.eval()
    for b, feats, surfaces, *rest in batches:
        others = rest[0] if rest else None
        p = predict_batch(model, b, pose_from, feats, seed=seed + n_done, field=field_metrics, refine=refine)
        refine_s += p.get("refine_s", 0.0)
        e = pose_errors(p["R"], p["t"], p["size"], b.R.numpy(), b.t.numpy(), b.size.numpy(), b.sym)
        acc["category"] += [CATEGORY_NAMES[int(c)] for c in b.category_id]
        acc["sym"] += list(b.sym)
        acc["handle_visible"] += b.handle_visible.tolist()
        for k in ("iou", "rot_deg", "trans_cm"):
            acc[k] += list(e[k])
        for k, g in (("R", "R"), ("t", "t"), ("size", "size")):
            acc[k] += list(p[k])
            acc["gt_" + k] += list(getattr(b, g).numpy())
        acc["index"] += list(range(n_done, n_done + len(b)))
        if "surface" in p and surfaces is not None:
            for i in range(len(b)):
                acc["chamfer_l1"].append(float(chamfer_l1(p["surface"][i], surfaces[i])))
                on = np.ones(b.nocs.shape[1], bool) if b.point_on_object is None else b.point_on_object[i].numpy()
                seen = (
                    seen_points(surfaces[i], b.nocs[i].numpy()[on] - 0.5)
                    if on.any()
                    else np.zeros(len(surfaces[i]), bool)
                )
                parts = chamfer_parts(p["surface"][i], surfaces[i], seen)
                acc["chamfer_visible"].append(parts["visible"])
                acc["chamfer_hidden"].append(parts["hidden"])
                if others is not None:
                    o = others[i]
                    acc["chamfer_l1_other"].append(float("nan") if o is None else float(chamfer_l1(p["surface"][i], o)))
                if medoids is not None:  # one value per instance: computed once, then reused
                    key = (int(b.category_id[i]), int(b.instance_id[i]))
                    if key not in medoid_cache:
                        medoid_cache[key] = float(chamfer_l1(medoids[key[0]], surfaces[i]))
                    acc["chamfer_l1_medoid"].append(medoid_cache[key])
                    mp = chamfer_parts(medoids[key[0]], surfaces[i], seen)  # the same seen points as the field's
                    acc["chamfer_visible_medoid"].append(mp["visible"])
                    acc["chamfer_hidden_medoid"].append(mp["hidden"])
            acc["empty"] += p["empty"]
        for k in FIELD_KEYS:
            if k in p:
                acc[k] += list(p[k])
        n_done += len(b)
    per = {k: np.asarray(v) for k, v in acc.items() if len(v)}
    if "chamfer_l1_medoid" not in per:
        for k in SHAPE_KEYS:
            per.pop(k, None)
    res = summarise(per)
    res["per_sample"] = per
    if refine:
        res["refine_s"] = refine_s
    return res


def evaluate_indices(model, ds, indices, pose_from: str = "head", features=None, batch_size: int = 32,
                     medoids: dict | None = None, seed: int = 0, field_metrics: bool = True, refine=0) -> dict:  # fmt: skip
    """Score samples `indices` of a LegauDataset split (features: optional cached (n, C, h, w) image features;
    medoids, field_metrics and refine as in `evaluate_batches`)."""
    indices = np.asarray(indices, dtype=np.int64)
    surf = ds.instances["surface"]
    other = other_instances(ds.instances["category_id"])

    def gen():
        for i in range(0, len(indices), batch_size):
            idx = indices[i : i + batch_size]
            b = ds.batch(idx)
            f = None if features is None else torch.from_numpy(np.ascontiguousarray(features[idx])).float()
            ids = b.instance_id.numpy()
            yield b, f, surf[ids], [None if other[j] < 0 else surf[other[j]] for j in ids]

    res = evaluate_batches(model, gen(), pose_from, medoids, seed, field_metrics, refine)
    res["per_sample"]["index"] = indices
    return res


# --- tables -----------------------------------------------------------------------------------------------


def format_tables(res: dict, title: str = "") -> str:
    """Markdown: the paper's table (AUC@IoU, VUS), then accuracies, mean errors and Chamfer-L1, in percent/cm."""
    n_cat = sum(k in CATEGORY_NAMES for k in res["per_category"])  # not the groups (mug (handle hidden), ...)
    rows = list(res["per_category"].items()) + [
        (f"**mean ({n_cat} categor{'y' if n_cat == 1 else 'ies'})**", res["overall"])
    ]

    def table(cols, fmt):
        head = "| category | n | " + " | ".join(c for c, _ in cols) + " |"
        sep = "|" + "---|" * (len(cols) + 2)
        lines = [head, sep]
        for name, m in rows:
            vals = [fmt(m, k) for _, k in cols]
            lines.append(f"| {name} | {m.get('n', '')} | " + " | ".join(vals) + " |")
        return "\n".join(lines)

    pct = lambda m, k: f"{100 * m[k]:.1f}" if k in m else ""  # noqa: E731
    cm = lambda m, k: f"{m[k]:.2f}" if k in m else ""  # noqa: E731
    have = lambda keys: [(k, k) for k in keys if k in res["overall"]]  # noqa: E731 (no IoU without a true size)
    out = [f"### {title}" if title else "", "Paper layout (%, per category, mean over categories):", "",
           table(have(TABLE_KEYS), pct), "", "Accuracies (%) and mean errors:", "",
           table(have(ACC_KEYS) + [("rot err (deg)", "rot_deg_mean"), ("rot median (deg)", "rot_deg_median"),
                                   ("trans err (cm)", "trans_cm_mean")], lambda m, k: pct(m, k) if k in ACC_KEYS else cm(m, k))]  # fmt: skip
    shape_cols = [("Chamfer Gaussians", "chamfer_l1"), ("Chamfer medoid shape", "chamfer_l1_medoid"),
                  ("Chamfer to another instance", "chamfer_l1_other"), ("own / other", "own_other_ratio"),
                  ("hidden part", "chamfer_hidden"), ("hidden part, medoid", "chamfer_hidden_medoid"),
                  ("seen part", "chamfer_visible"), ("seen part, medoid", "chamfer_visible_medoid"),
                  ("empty fields", "empty_fields"), ("silhouette IoU", "silhouette_iou"),
                  ("depth error masked", "depth_err_masked"),
                  ("PSNR masked (dB)", "psnr_masked"), ("PSNR flat oracle (dB)", "psnr_flat_oracle")]  # fmt: skip
    shape_cols = [(c, k) for c, k in shape_cols if k in res["overall"]]
    digits = {
        **{k: 4 for k in SHAPE_KEYS},
        "own_other_ratio": 2,
        "silhouette_iou": 3,
        "depth_err_masked": 4,
        "psnr_masked": 2,
        "psnr_flat_oracle": 2,
    }

    lonely = [n for n, m in res["per_category"].items() if "chamfer_l1_other" in m and m["chamfer_l1_other"] is None]

    def shape_fmt(m, k):
        if k not in m:
            return ""
        if m[k] is None:
            return "none (1)"
        return str(m[k]) if k == "empty_fields" else f"{m[k]:.{digits[k]}f}"

    if shape_cols:
        out += ["", "Shape and field: Chamfer-L1 (canonical units, diagonal 1) of the opaque Gaussians and of the "
                "category's medoid training shape to the true surface, of the Gaussians to the next instance of the "
                "category in the split (own / other: the ratio of the category's means; below 1 the field is closer "
                "to its own object than to another), and of both to the seen and the hidden part of the surface "
                "(seen: within 0.02 of an observed point); the field rendered from the supervision views: "
                "silhouette IoU (alpha > 0.5), the depth error (canonical units) inside the true mask where alpha > "
                "0.5, and RGB PSNR inside the true mask, against a flat-colour oracle (each view in the object's true "
                "mean colour):",
                "", table(shape_cols, shape_fmt)]  # fmt: skip
        if lonely:
            out += ["", f"(1) {', '.join(lonely)}: the split holds one instance of the category, so there is no other "
                    "instance to compare the field with."]  # fmt: skip
    return "\n".join(out).strip() + "\n"


def _to_json(res: dict) -> dict:
    return {"overall": res["overall"], "per_category": res["per_category"], **{k: res[k] for k in res if k == "meta"}}


def write_results(res: dict, path, title: str = "") -> None:
    """JSON {"overall", "per_category", "meta"} at `path` and its markdown tables at path with suffix .md."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    for p, text in ((path, json.dumps(_to_json(res), indent=1)), (path.with_suffix(".md"), format_tables(res, title))):
        with atomic_write(p, "w") as f:
            f.write(text)


# --- the user's own meshes --------------------------------------------------------------------------------


def mesh_batches(
    paths, category: str, up: str, front: str, samples: int, seed: int, size: float | None, batch: int = 32
):
    """Render each mesh file at `samples` seeded poses of the default distribution -> evaluate_batches input.

    A loaded mesh has one part ("body"), so a mug's handle cannot be located: data.make_sample then marks
    every mug sample handle-visible (`none`, the stricter label).
    """
    from .categories import category_id, get_category
    from .data import DataConfig, _sample_surface, collate, decode_sample, make_sample, supervision_views
    from .shapes import load_mesh
    from .text import category_text_embeddings

    get_category(category)
    if size is not None and not size > 0:
        raise BadInput(f"--size is a bounding-box diagonal in metres (> 0), got {size}")
    cfg, cid = DataConfig(diag=size), category_id(category)
    text = category_text_embeddings()[cid]
    items, surfaces = [], []
    for m_i, path in enumerate(paths):
        try:
            mesh = load_mesh(path, category, up=up, front=front)
        except ValueError as e:  # an unreadable file, bad --up/--front: the user's to fix
            raise BadInput(f"--meshes: {e}") from e
        inst = {f"sup_{k}": v[None] for k, v in supervision_views(mesh, cfg).items()}
        surf = _sample_surface(mesh, 2048, np.random.default_rng([seed, m_i])).astype(np.float32)
        for k in range(samples):
            rec = make_sample(mesh, category, np.random.default_rng([seed, m_i, k]), cfg)
            items.append(decode_sample(rec, text, cid, m_i, inst, 0))
            surfaces.append(surf)
            if len(items) == batch:
                yield collate(items), None, np.stack(surfaces)
                items, surfaces = [], []
    if items:
        yield collate(items), None, np.stack(surfaces)


# --- frames in the NOCS layout (nocs_format.py reads them) ------------------------------------------


def evaluate_nocs_dir(model, root, pose_from: str = "head", intrinsics=None, seed: int = 0, log=print,
                      refine: int = 0) -> dict:  # fmt: skip
    """Score `model` on every known-category instance of the NOCS-layout frames under `root`.

    The frames are read by nocs_format.read_frame; each instance is cropped from its mask and predicted by predict.predict_frame. Returns summarise's
    {"overall", "per_category"} plus "per_sample" and "meta" {"frames", "instances", "gt_from", "iou"}; without
    pose files (ground truth from the coord fit) the IoU metrics are left out.
    """
    from .categories import sample_symmetry
    from .errors import UserError
    from .metrics import iou_3d, rotation_error_deg, translation_error_cm
    from .nocs_format import CLASS_IDS, find_frames, read_frame
    from .predict import predict_frame

    frames = find_frames(root)
    per = {k: [] for k in ("category", "sym", "handle_visible", "iou", "rot_deg", "trans_cm", "R", "t", "size",
                           "gt_R", "gt_t", "frame", "instance_id")}  # fmt: skip
    has_size = True
    for prefix in frames:
        fr = read_frame(prefix, intrinsics)
        for inst in fr["instances"]:
            cat, sym = inst["category"], sample_symmetry(inst["category"], inst["handle_visible"])
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # dropped depth pixels, off-axis objects: not the scores' business
                p = predict_frame(model, fr["rgb"], fr["depth"], fr["ids"], fr["K"], cat, instance=inst["instance_id"],
                                  pose_from=pose_from, seed=seed, refine=refine)  # fmt: skip
            per["rot_deg"].append(float(rotation_error_deg(p.R[None], inst["R"][None], [sym])[0]))
            per["trans_cm"].append(float(translation_error_cm(p.t[None], inst["t"][None])[0]))
            if inst["size"] is None:
                has_size = False
                per["iou"].append(0.0)
            else:
                per["iou"].append(float(np.atleast_1d(iou_3d(p.R[None], p.t[None], p.size[None], inst["R"][None],
                                                             inst["t"][None], inst["size"][None], sym=[sym]))[0]))  # fmt: skip
            for k, v in (("category", cat), ("sym", sym), ("handle_visible", inst["handle_visible"]), ("R", p.R),
                         ("t", p.t), ("size", p.size), ("gt_R", inst["R"]), ("gt_t", inst["t"]),
                         ("frame", prefix.name), ("instance_id", inst["instance_id"])):  # fmt: skip
                per[k].append(v)
    if not per["category"]:
        raise UserError(f"--nocs-dir: no instance of a known category ({', '.join(CLASS_IDS)}) in {root}")
    per = {k: np.asarray(v) for k, v in per.items()}
    res = summarise(per)
    if not has_size:  # a coord fit sees only the visible part: its size, and so any IoU, would be wrong
        for m in [res["overall"], *res["per_category"].values()]:
            for k in [k for k in m if "IoU" in k or k == "iou_mean"]:
                del m[k]
    gt_from = "pose files" if has_size else "coord-map fits (no pose files: IoU left out)"
    res["per_sample"] = per
    res["meta"] = {"frames": len(frames), "instances": int(len(per["category"])), "gt_from": gt_from,
                   "iou": has_size}  # fmt: skip
    return res


# --- command line -----------------------------------------------------------------------------------------


def main(argv=None) -> int:
    """`python -m legau_min eval`: pose and shape metrics of a checkpoint on held-out instances or your meshes."""
    from .checkpoints import SHIPPED_CHECKPOINT, load_checkpoint
    from .data import SAMPLES_DIR, LegauDataset

    ap = ArgumentParser(prog="python -m legau_min eval", description=main.__doc__)
    ap.add_argument("--checkpoint", default=str(SHIPPED_CHECKPOINT), help="default: data_samples/legau_small.pt")
    ap.add_argument("--data", default=str(SAMPLES_DIR), help="dataset root (default: data_samples/legau_samples)")
    ap.add_argument("--split", default="val",
                    help="split to score: train, val (default, held-out shapes) or test (held-out shapes nobody "
                         "tunes on; make-data --test-instances-per-category writes it)")  # fmt: skip
    ap.add_argument("--pose-from", default="auto",
                    help="head (regressed), nocs (RANSAC Umeyama on the NOCS), nocs_weighted (Umeyama weighted by the "
                         "NOCS confidences), fused (the head's t, s and the mean of both rotations), or auto: what the "
                         "checkpoint records (default %(default)s; estimators.py)")  # fmt: skip
    ap.add_argument("--refine", type=refine_arg, default=0,
                    help="test-time refinement steps N through the field, or 'auto': the checkpoint's recommended "
                         "refinement (default 0 = none; data_samples/results/refinement.md)")  # fmt: skip
    ap.add_argument("--json", default=None, help="write the JSON here (and the markdown tables beside it, .md)")
    ap.add_argument("--max-samples", type=int, default=None,
                    help="score only this many (>= 1, evenly spaced) samples (default: all)")  # fmt: skip
    ap.add_argument("--batch-size", type=int, default=32, help="samples per forward pass (default %(default)s)")
    add_threads_arg(ap)
    add_device_arg(ap)
    ap.add_argument("--seed", type=int, default=0, help="RANSAC seed (nocs) and mesh poses (--meshes)")
    ap.add_argument(
        "--meshes", default=None, help="folder of your mesh files (obj, ply, stl, glb, ...) instead of --split"
    )
    ap.add_argument("--category", default=None, help="--meshes: the category of every mesh")
    ap.add_argument("--up", default="z", help="--meshes: the file axis pointing up (default z)")
    ap.add_argument("--front", default="y", help="--meshes: the file axis pointing to the category's front (default y)")
    ap.add_argument("--samples", type=int, default=50, help="--meshes: poses per mesh (default 50)")
    ap.add_argument(
        "--size",
        type=float,
        default=None,
        help="--meshes: bounding-box diagonal in metres (default: the category's range)",
    )
    ap.add_argument("--no-field-metrics", action="store_true", help="skip rendering the field (silhouette IoU, PSNR)")
    ap.add_argument("--nocs-dir", default=None,
                    help="a folder of frames in the NOCS layout (XXXX_color/depth/mask/coord.png, _meta.txt; "
                         "export-nocs writes one) instead of --split: every instance of a known category is scored")  # fmt: skip
    ap.add_argument("--intrinsics", default=None,
                    help="--nocs-dir without pose files: fx,fy,cx,cy, OpenCV convention (default NOCS CAMERA's "
                         "577.5,577.5,319.5,239.5; REAL275: 591.0125,590.16775,322.525,244.11084)")  # fmt: skip
    a = ap.parse_args(argv)
    from .estimators import check_pose_from, resolve_pose_from

    if a.pose_from != "auto":
        check_pose_from(a.pose_from)  # before any work: a typo fails fast
    if a.json:
        from .files import check_writable_file

        check_writable_file(a.json, "--json")
    check_int(a.max_samples, "--max-samples", 1)
    check_int(a.batch_size, "--batch-size", 1)
    check_int(a.samples, "--samples", 1)
    a.threads = use_threads(a.threads)
    device = resolve_device(a.device)
    ds = None
    if a.nocs_dir:
        from .nocs_format import _four_floats, find_frames

        find_frames(a.nocs_dir)  # before the checkpoint: a wrong folder fails fast
        K = _four_floats(a.intrinsics, "--intrinsics") if a.intrinsics else None
        model, blob = load_checkpoint(a.checkpoint)
        a.refine = resolve_refine(a.refine, model, a.checkpoint)
        a.pose_from = resolve_pose_from(a.pose_from, model)
        check_pose_from(a.pose_from, model.cfg)
        model = model.to(device)
        res = evaluate_nocs_dir(model, a.nocs_dir, a.pose_from, K, a.seed, refine=a.refine)
        m = res.pop("meta")
        where = (
            f"{m['instances']} instances in {m['frames']} NOCS-layout frames of {a.nocs_dir}, truth from {m['gt_from']}"
        )
        res["meta"] = {"checkpoint": str(a.checkpoint), "step": blob["step"], "data": where, "pose_from": a.pose_from,
                       **m}  # fmt: skip
        return _report(res, a, blob, where)
    if not a.meshes:
        try:  # before the checkpoint: a wrong --split should fail fast, naming the splits there are
            ds = LegauDataset(a.data, a.split)
        except FileNotFoundError as e:
            ap.error(str(e))
    if a.meshes:  # before the checkpoint and the medoids: a wrong folder or category fails fast
        from .categories import get_category

        if a.category is None:
            raise BadInput("--meshes needs --category NAME (the category of every mesh in the folder)")
        try:
            get_category(a.category)
        except ValueError as e:
            raise BadInput(f"--category: {e}") from e
        from .shapes import mesh_files

        paths = mesh_files(a.meshes)
    model, blob = load_checkpoint(a.checkpoint)
    a.refine = resolve_refine(a.refine, model, a.checkpoint)  # 0 or a RefineConfig
    a.pose_from = resolve_pose_from(a.pose_from, model)
    check_pose_from(a.pose_from, model.cfg)
    model = model.to(device)  # read to the CPU (whatever device wrote it), then moved
    t0 = time.perf_counter()
    medoids = canonical_medoid_surfaces()  # training shape seeds 0-15: the same reference for every dataset
    print(f"medoid shapes of training seeds 0-{MEDOID_SEEDS - 1}: {time.perf_counter() - t0:.1f} s")
    if a.meshes:
        res = evaluate_batches(model, mesh_batches(paths, a.category, a.up, a.front, a.samples, a.seed, a.size,
                                                   a.batch_size), a.pose_from, medoids, a.seed,
                               not a.no_field_metrics, a.refine)  # fmt: skip
        where = f"{len(paths)} meshes in {a.meshes} x {a.samples} poses"
    else:
        idx = np.arange(len(ds))
        if a.max_samples is not None and a.max_samples < len(ds):
            idx = np.unique(np.linspace(0, len(ds) - 1, a.max_samples).round().astype(np.int64))
        res = evaluate_indices(model, ds, idx, a.pose_from, None, a.batch_size, medoids, a.seed,
                               not a.no_field_metrics, a.refine)  # fmt: skip
        where = f"{len(idx)} samples of {ds.root}"
    steps = a.refine.steps if a.refine else 0
    if a.refine:
        n = res["overall"]["n"]
        print(f"refinement: {steps} steps, {1000 * res['refine_s'] / n:.0f} ms per crop (batches of {a.batch_size})")
        where += f", refined {steps} steps"
    res["meta"] = {"checkpoint": str(a.checkpoint), "step": blob["step"], "data": where, "pose_from": a.pose_from,
                   "refine": steps, "refine_config": asdict(a.refine) if a.refine else None}  # fmt: skip
    return _report(res, a, blob, where)


def _report(res: dict, a, blob: dict, where: str) -> int:
    """Print the tables of an `eval` result and write them to --json (and .md) if asked."""
    title = f"{Path(a.checkpoint).name} (step {blob['step']}), pose from {a.pose_from}, {where}"
    print(format_tables(res, title))
    if a.json:
        write_results(res, a.json, title)
        print(f"wrote {a.json} and {Path(a.json).with_suffix('.md')}")
    return 0


__all__ = ["FIELD_KEYS", "METRIC_KEYS", "TABLE_KEYS", "canonical_medoid_surfaces", "evaluate_batches",
           "evaluate_indices", "field_view_metrics", "flat_colour_views", "format_tables", "masked_psnr",
           "medoid_surfaces", "predict_batch", "silhouette_iou", "summarise", "write_results"]  # fmt: skip


def write_record(checkpoint, key: str, record: dict) -> None:
    """Store a tuner's `record` (JSON-able: it is round-tripped through JSON, so the file holds plain types) under
    `key` in the checkpoint file, rewritten atomically (what `--refine auto` and `--pose-from auto` read back)."""
    from .checkpoints import read_checkpoint

    blob = read_checkpoint(checkpoint)
    blob[key] = json.loads(json.dumps(record))
    with atomic_write(checkpoint) as f:
        torch.save(blob, f)


def tune_refine_main(argv=None) -> int:
    """`python -m legau_min tune-refine`: score refinement settings on the val split and (--write) record the best
    in the checkpoint, for `--refine auto`."""
    from .checkpoints import SHIPPED_CHECKPOINT, load_checkpoint
    from .data import LegauDataset
    from .refine import KINDS, NO_FIELD, RECORD_KEY, RefineConfig, choose

    ap = ArgumentParser(prog="python -m legau_min tune-refine", description=tune_refine_main.__doc__)
    ap.add_argument("--checkpoint", default=str(SHIPPED_CHECKPOINT), help="default: data_samples/legau_small.pt")
    ap.add_argument("--data", default="data/legau_small", help="dataset with the split (default %(default)s)")
    ap.add_argument("--split", default="val", help="choose on this split (default %(default)s; never test)")
    ap.add_argument("--steps", default="10,20", help="refinement steps to try for each kind (default %(default)s)")
    ap.add_argument("--kinds", default="all",
                    help="comma-separated indices into the kinds (0-based, " + "; ".join(
                        f"{i}: {k}" for i, k in enumerate(KINDS)) + ") or all (default)")  # fmt: skip
    ap.add_argument("--write", action="store_true", help="record the chosen refinement in the checkpoint")
    a = ap.parse_args(argv)
    if a.split == "test":
        raise BadInput("tune-refine chooses on val: the test split is for reporting, never for choosing")
    steps = [int(x) for x in a.steps.split(",") if x.strip()]
    for n in steps:
        check_int(n, "--steps", 1)
    kinds = list(KINDS) if a.kinds == "all" else [list(KINDS)[int(i)] for i in a.kinds.split(",")]
    torch.set_num_threads(1)
    model, blob = load_checkpoint(a.checkpoint)
    if not model.cfg.use_field:
        raise BadInput(NO_FIELD.format(what=a.checkpoint))
    ds = LegauDataset(a.data, a.split)
    medoids = canonical_medoid_surfaces()
    occluded = np.asarray(ds.arrays["occluded"]) > 0
    results = {}
    candidates = [("none", None)] + [(f"{k}, N={n}", RefineConfig(steps=n, **KINDS[k])) for k in kinds for n in steps]
    print(f"{a.checkpoint} on the {len(ds)} {a.split} samples of {a.data}, 1 thread")
    print("| refinement | 5deg2cm | 10deg5cm | IoU75 | camera | laptop | mug (handle visible) | occluded | ms/crop |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, rc in candidates:
        t0 = time.perf_counter()
        res = evaluate_indices(model, ds, np.arange(len(ds)), "head", None, 32, medoids, 0, False,
                               **({"refine": rc} if rc else {}))  # fmt: skip
        o, pc, per = res["overall"], res["per_category"], res["per_sample"]
        ok = (per["rot_deg"] < 5) & (per["trans_cm"] < 2)
        r = {"5deg2cm": o["5deg2cm"], "10deg5cm": o["10deg5cm"], "IoU75": o["IoU75"],
             "fronts": {g: pc[g]["5deg2cm"] for g in ("camera", "laptop", "mug (handle visible)") if g in pc},
             "occluded_5deg2cm": float(ok[occluded[per["index"]]].mean()), "steps": rc.steps if rc else 0,
             "config": asdict(rc) if rc else None,
             "ms_per_crop_batched": 1000 * res.get("refine_s", 0.0) / len(ds), "wall_s": time.perf_counter() - t0}  # fmt: skip
        results[name] = r
        fr = " | ".join(f"{100 * v:.1f}" for v in r["fronts"].values())
        print(f"| {name} | {100 * r['5deg2cm']:.1f} | {100 * r['10deg5cm']:.1f} | {100 * r['IoU75']:.1f} | {fr} | "
              f"{100 * r['occluded_5deg2cm']:.1f} | {r['ms_per_crop_batched']:.0f} |", flush=True)  # fmt: skip
    best = choose(results)
    rule = ("the highest val 5deg2cm among the settings whose IoU75 is not below the unrefined pose's; none if "
            "no setting beats it")  # fmt: skip
    print(f"chosen: {best} ({rule})")
    if a.write:
        record = {"config": results[best]["config"] or asdict(RefineConfig(steps=0)), "chosen": best, "rule": rule,
                  "chosen_on": f"{a.split} split of {a.data} ({len(ds)} samples)", "candidates": results}  # fmt: skip
        write_record(a.checkpoint, RECORD_KEY, record)
        print(f"wrote the recommendation into {a.checkpoint}: `--refine auto` = {best}")
    return 0


def tune_pose_main(argv=None) -> int:
    """`python -m legau_min tune-pose`: score every estimator the checkpoint supports on the val split and (--write)
    record the chosen one in the checkpoint, for `--pose-from auto`."""
    from .checkpoints import SHIPPED_CHECKPOINT, load_checkpoint
    from .data import LegauDataset
    from .estimators import NEEDS_CONFIDENCE, POSE_FROM, RECORD_KEY, RULE, choose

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
                             "occluded_5deg2cm": float(ok[occluded[per["index"]]].mean())
                             if occluded[per["index"]].any() else None,
                             "wall_s": time.perf_counter() - t0}  # fmt: skip
        fr = " | ".join(f"{100 * v:.1f}" for v in r["fronts"].values())
        occ = "-" if r["occluded_5deg2cm"] is None else f"{100 * r['occluded_5deg2cm']:.1f}"
        print(f"| {name} | {100 * r['5deg2cm']:.1f} | {100 * r['10deg5cm']:.1f} | {100 * r['IoU75']:.1f} | {fr} | "
              f"{occ} | {r['wall_s']:.0f} |", flush=True)  # fmt: skip
    best = choose(results)
    print(f"chosen: {best} ({RULE})")
    record = {"chosen": best, "rule": RULE, "chosen_on": f"{a.split} split of {a.data} ({len(ds)} samples)",
              "candidates": results}  # fmt: skip
    if a.json:
        with atomic_write(a.json, "w") as f:
            f.write(json.dumps(record, indent=1) + "\n")
    if a.write:
        write_record(a.checkpoint, RECORD_KEY, record)
        print(f"wrote the choice into {a.checkpoint}: `--pose-from auto` = {best}")
    return 0
