"""`python -m legau_min eval`: score a checkpoint the way Omni6DPose (cutoop) and NOCS do, on held-out instances.

Reading order: inference over a dataset (`predict_batch`), per-sample errors (`evaluate_indices`), the shape
reference (`medoid_surfaces`), the tables (`format_tables`), the user's own meshes (`mesh_batch`), the CLI.

What is measured (metrics.py holds the definitions; GUIDE section 4):
- Pose: exact oriented-box IoU after symmetric snapping, symmetry-aware rotation error, translation error;
  the paper's table (AUC@IoU25/50/75, VUS@5deg2cm..10deg5cm) and the plain accuracies, computed per category
  and then averaged over the categories. Mugs are scored with the label of each sample: `none` when the handle
  is visible, `y-cone` when it is hidden (NOCS's protocol); the table also lists the two groups separately.
- `--pose-from head` scores the regressed pose; `--pose-from nocs` the NOCS + RANSAC-Umeyama baseline from
  the same network's NOCS (size from the 99th percentile of |NOCS - 0.5|, see geometry.pose_from_nocs).
- Shape: Chamfer-L1 (canonical units, object diagonal 1) between the centres of the Gaussians with opacity
  >= 0.5 and the 2048 stored true-surface points of the instance. When no Gaussian reaches 0.5 the 64 most
  opaque are used and the sample is counted in `empty_fields`. No alignment about y is searched for y-cone
  objects: the field lives in the canonical frame the network was trained in. The reference to beat is the
  category's medoid training shape (the training instance with the least mean Chamfer to the others),
  scored against the same held-out surfaces.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from .categories import CATEGORY_NAMES
from .files import atomic_write
from .metrics import METRIC_KEYS, chamfer_l1, metrics_from_errors, pose_errors

TABLE_KEYS = ["AUC@IoU25", "AUC@IoU50", "AUC@IoU75", "VUS@5deg2cm", "VUS@5deg5cm", "VUS@10deg2cm", "VUS@10deg5cm"]
"""The paper's table columns (Omni6DPose layout)."""
ACC_KEYS = ["IoU25", "IoU50", "IoU75", "5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm"]
OPACITY_MIN = 0.5  # Gaussians at or above this opacity count as the predicted surface
MIN_GAUSSIANS = 64  # fallback when no Gaussian reaches OPACITY_MIN


# --- inference --------------------------------------------------------------------------------------------


@torch.no_grad()
def predict_batch(model, b, pose_from: str = "head", image_features=None, seed: int = 0) -> dict:
    """Predictions for a Batch as numpy: R (B, 3, 3), t (B, 3), size (B, 3), nocs (B, N, 3), and the Gaussians'
    surface points (a list of (k_i, 3) canonical centres with opacity >= 0.5) when the model has a field.

    pose_from: "head" (regressed) or "nocs" (pose_from_nocs on the predicted NOCS clipped to [0, 1], seeded
    per sample).
    """
    from .geometry import pose_from_nocs

    if pose_from not in ("head", "nocs"):
        raise ValueError(f"pose_from must be 'head' or 'nocs', got {pose_from!r}")
    out = model(b, image_features=image_features)
    res = {"nocs": out.nocs.numpy(), "R": out.rotation.numpy(), "t": out.translation.numpy(),
           "size": out.size.numpy()}  # fmt: skip
    if pose_from == "nocs":
        R, t, s = [], [], []
        for i in range(len(b)):
            Ri, ti, si, _, _ = pose_from_nocs(
                out.nocs[i].double().clamp(0, 1).numpy(), b.points[i].double().numpy(), seed=[seed, i]
            )
            R.append(Ri), t.append(ti), s.append(si)
        res.update(R=np.stack(R), t=np.stack(t), size=np.stack(s))
    if out.means is not None:
        res["surface"], res["empty"] = [], []
        for i in range(len(b)):
            o = out.opacities[i]
            keep = o >= OPACITY_MIN
            res["empty"].append(not bool(keep.any()))
            if not keep.any():
                keep = torch.zeros_like(keep).index_fill_(0, o.topk(min(MIN_GAUSSIANS, len(o))).indices, True)
            res["surface"].append(out.means[i][keep].numpy())
    return res


def medoid_surfaces(train_instances: dict, max_instances: int = 16, n_select: int = 512) -> dict[int, np.ndarray]:
    """{category id: (2048, 3) surface of that category's medoid training instance}.

    train_instances: a split's instances.npz (category_id (I,), surface (I, 2048, 3)). The medoid minimises the
    mean Chamfer-L1 to the category's other training instances (the first `max_instances`), each compared on
    `n_select` of its points (the choice only; the reported distances use all 2048).
    """
    cats, surf = np.asarray(train_instances["category_id"]), np.asarray(train_instances["surface"])
    out = {}
    for c in np.unique(cats):
        idx = np.flatnonzero(cats == c)[:max_instances]
        if len(idx) == 1:
            out[int(c)] = surf[idx[0]]
            continue
        sub = surf[idx][:, :n_select]
        D = np.array(
            [[float(chamfer_l1(sub[i], sub[j])) if i != j else 0.0 for j in range(len(idx))] for i in range(len(idx))]
        )
        out[int(c)] = surf[idx[int(np.argmin(D.sum(1)))]]
    return out


def _group_metrics(iou, deg, cm) -> dict:
    m = metrics_from_errors(iou, deg, cm, np.zeros(len(iou), np.int64))
    m.update(n=int(len(iou)), rot_deg_mean=float(np.mean(deg)), rot_deg_median=float(np.median(deg)),
             trans_cm_mean=float(np.mean(cm)), iou_mean=float(np.mean(iou)))  # fmt: skip
    return m


def summarise(per: dict) -> dict:
    """Per-sample arrays -> {"overall", "per_category"} (metrics per category, then averaged over categories)."""
    cats = np.asarray(per["category"])
    names = [n for n in CATEGORY_NAMES if n in set(cats.tolist())]
    per_cat = {}
    for n in names:
        sel = cats == n
        m = _group_metrics(per["iou"][sel], per["rot_deg"][sel], per["trans_cm"][sel])
        if "chamfer_l1" in per:
            m["chamfer_l1"] = float(np.mean(per["chamfer_l1"][sel]))
            m["chamfer_l1_medoid"] = float(np.mean(per["chamfer_l1_medoid"][sel]))
            m["empty_fields"] = int(np.sum(per["empty"][sel]))
        per_cat[n] = m
        if n == "mug":
            hv = np.asarray(per["handle_visible"])
            for label, s in (("mug (handle visible)", sel & hv), ("mug (handle hidden)", sel & ~hv)):
                if s.any():
                    per_cat[label] = _group_metrics(per["iou"][s], per["rot_deg"][s], per["trans_cm"][s])
    overall = metrics_from_errors(per["iou"], per["rot_deg"], per["trans_cm"], cats)
    for k in ("rot_deg_mean", "trans_cm_mean", "iou_mean", "chamfer_l1", "chamfer_l1_medoid"):
        if k in per_cat[names[0]]:
            overall[k] = float(np.mean([per_cat[n][k] for n in names]))
    overall["n"] = int(len(cats))
    if "empty" in per:
        overall["empty_fields"] = int(np.sum(per["empty"]))
    return {"overall": overall, "per_category": per_cat}


def evaluate_batches(model, batches, pose_from: str = "head", medoids: dict | None = None, seed: int = 0) -> dict:
    """Score (Batch, image_features or None, instance surfaces (B, 2048, 3) or None) triples.

    Returns {"overall", "per_category", "per_sample"} (per_sample: numpy arrays, one entry per sample).
    """
    keys = ("category", "sym", "handle_visible", "iou", "rot_deg", "trans_cm", "chamfer_l1", "chamfer_l1_medoid",
            "empty", "R", "t", "size", "gt_R", "gt_t", "gt_size", "index")  # fmt: skip
    acc = {k: [] for k in keys}
    medoid_cache = {}
    n_done = 0
    model.eval()
    for b, feats, surfaces in batches:
        p = predict_batch(model, b, pose_from, feats, seed=seed + n_done)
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
                if medoids is not None:  # one value per instance: computed once, then reused
                    key = (int(b.category_id[i]), int(b.instance_id[i]))
                    if key not in medoid_cache:
                        medoid_cache[key] = float(chamfer_l1(medoids[key[0]], surfaces[i]))
                    acc["chamfer_l1_medoid"].append(medoid_cache[key])
            acc["empty"] += p["empty"]
        n_done += len(b)
    per = {k: np.asarray(v) for k, v in acc.items() if len(v)}
    if "chamfer_l1_medoid" not in per:
        per.pop("chamfer_l1", None)
    res = summarise(per)
    res["per_sample"] = per
    return res


def evaluate_indices(model, ds, indices, pose_from: str = "head", features=None, batch_size: int = 32,
                     medoids: dict | None = None, seed: int = 0) -> dict:  # fmt: skip
    """Score samples `indices` of a LegauDataset split (features: optional cached (n, C, h, w) image features)."""
    indices = np.asarray(indices, dtype=np.int64)
    surf = ds.instances["surface"]

    def gen():
        for i in range(0, len(indices), batch_size):
            idx = indices[i : i + batch_size]
            b = ds.batch(idx)
            f = None if features is None else torch.from_numpy(np.ascontiguousarray(features[idx])).float()
            yield b, f, surf[b.instance_id.numpy()]

    res = evaluate_batches(model, gen(), pose_from, medoids, seed)
    res["per_sample"]["index"] = indices
    return res


# --- tables -----------------------------------------------------------------------------------------------


def format_tables(res: dict, title: str = "") -> str:
    """Markdown: the paper's table (AUC@IoU, VUS), then accuracies, mean errors and Chamfer-L1, in percent/cm."""
    rows = list(res["per_category"].items()) + [("**mean (6 categories)**", res["overall"])]

    def table(cols, fmt):
        head = "| category | n | " + " | ".join(c for c, _ in cols) + " |"
        sep = "|" + "---|" * (len(cols) + 2)
        lines = [head, sep]
        for name, m in rows:
            vals = [fmt(m, k) for _, k in cols]
            lines.append(f"| {name} | {m.get('n', '')} | " + " | ".join(vals) + " |")
        return "\n".join(lines)

    pct = lambda m, k: f"{100 * m[k]:.1f}" if k in m else ""  # noqa: E731
    num = lambda m, k: f"{m[k]:.4f}" if k in m else ""  # noqa: E731
    cm = lambda m, k: f"{m[k]:.2f}" if k in m else ""  # noqa: E731
    out = [f"### {title}" if title else "", "Paper layout (%, per category, mean over categories):", "",
           table([(k, k) for k in TABLE_KEYS], pct), "", "Accuracies (%) and mean errors:", "",
           table([(k, k) for k in ACC_KEYS] + [("rot err (deg)", "rot_deg_mean"), ("rot median (deg)", "rot_deg_median"),
                                                 ("trans err (cm)", "trans_cm_mean")], lambda m, k: pct(m, k) if k in ACC_KEYS else cm(m, k))]  # fmt: skip
    if "chamfer_l1" in res["overall"]:
        out += ["", "Shape: Chamfer-L1 (canonical units, diagonal 1) of the opaque Gaussians vs the medoid training shape:",
                "", table([("Gaussians", "chamfer_l1"), ("medoid shape", "chamfer_l1_medoid"), ("empty fields", "empty_fields")],
                          lambda m, k: (str(m[k]) if k == "empty_fields" else num(m, k)) if k in m else "")]  # fmt: skip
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
        raise ValueError(f"--size is a bounding-box diagonal in metres (> 0), got {size}")
    cfg, cid = DataConfig(diag=size), category_id(category)
    text = category_text_embeddings()[cid]
    items, surfaces = [], []
    for m_i, path in enumerate(paths):
        mesh = load_mesh(path, category, up=up, front=front)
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


# --- command line -----------------------------------------------------------------------------------------


def main(argv=None) -> int:
    """`python -m legau_min eval`: pose and shape metrics of a checkpoint on held-out instances or your meshes."""
    from .data import SAMPLES_DIR, LegauDataset
    from .train import SHIPPED_CHECKPOINT, load_checkpoint

    ap = argparse.ArgumentParser(prog="python -m legau_min eval", description=main.__doc__)
    ap.add_argument("--checkpoint", default=str(SHIPPED_CHECKPOINT), help="default: data_samples/legau_small.pt")
    ap.add_argument("--data", default=str(SAMPLES_DIR), help="dataset root (default: data_samples/legau_samples)")
    ap.add_argument("--split", default="val", help="split to score (default: val, the held-out instances)")
    ap.add_argument("--pose-from", default="head", choices=["head", "nocs"], help="regressed pose or NOCS + Umeyama")
    ap.add_argument("--json", default=None, help="write the JSON here (and the markdown tables beside it, .md)")
    ap.add_argument("--max-samples", type=int, default=None, help="score only this many (evenly spaced) samples")
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--threads", type=int, default=1)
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
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    model, blob = load_checkpoint(a.checkpoint)
    train_root = Path(a.data) / "train"
    medoids = None
    if train_root.is_dir():
        with np.load(train_root / "instances.npz") as f:
            medoids = medoid_surfaces({"category_id": f["category_id"], "surface": f["surface"]})
    if a.meshes:
        if a.category is None:
            raise SystemExit("--meshes needs --category NAME (the category of every mesh in the folder)")
        exts = {".obj", ".ply", ".stl", ".glb", ".gltf", ".off"}
        paths = sorted(p for p in Path(a.meshes).iterdir() if p.suffix.lower() in exts)
        if not paths:
            raise SystemExit(f"no mesh files ({', '.join(sorted(exts))}) in {a.meshes}")
        res = evaluate_batches(model, mesh_batches(paths, a.category, a.up, a.front, a.samples, a.seed, a.size,
                                                   a.batch_size), a.pose_from, medoids, a.seed)  # fmt: skip
        where = f"{len(paths)} meshes in {a.meshes} x {a.samples} poses"
    else:
        ds = LegauDataset(a.data, a.split)
        idx = np.arange(len(ds))
        if a.max_samples is not None and a.max_samples < len(ds):
            idx = np.unique(np.linspace(0, len(ds) - 1, a.max_samples).round().astype(np.int64))
        res = evaluate_indices(model, ds, idx, a.pose_from, None, a.batch_size, medoids, a.seed)
        where = f"{len(idx)} samples of {ds.root}"
    res["meta"] = {"checkpoint": str(a.checkpoint), "step": blob["step"], "data": where, "pose_from": a.pose_from}
    title = f"{Path(a.checkpoint).name} (step {blob['step']}), pose from {a.pose_from}, {where}"
    print(format_tables(res, title))
    if a.json:
        write_results(res, a.json, title)
        print(f"wrote {a.json} and {Path(a.json).with_suffix('.md')}")
    return 0


__all__ = ["METRIC_KEYS", "TABLE_KEYS", "evaluate_batches", "evaluate_indices", "format_tables", "medoid_surfaces",
           "predict_batch", "summarise", "write_results"]  # fmt: skip
