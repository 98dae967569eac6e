"""Prediction for one RGB-D crop: `predict(...)` and `python -m legau_min predict`.

Input, the same as a training sample sees (GUIDE section 2): an RGB crop (H, W, 3), its depth (H, W) in metres,
the object's mask (H, W), the crop's intrinsics K (3, 3) and the category name. The points are the mask's
pixels with a valid depth, back-projected at their pixel centres (i + 0.5, j + 0.5); N = the model's
`n_points` of them are drawn (seeded, with replacement when fewer are valid, as the dataset does). Output:
the pose (R, t) mapping canonical coordinates to the camera, the bounding-box size, the NOCS of every point and
the Gaussians in the canonical frame (optionally saved as a 3DGS .ply), plus a figure.

Bad input gets a clear error: wrong shapes, an empty mask, an unknown category, too few valid depth
pixels (NaN, inf or <= 0 depth inside the mask are dropped with a warning), a checkpoint that is not one
(see train.load_checkpoint).
"""

from __future__ import annotations

import argparse
import json
import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch

from .files import atomic_write

MIN_POINTS = 16  # fewest valid depth pixels in the mask that a prediction is attempted from


@dataclass
class Prediction:
    """One crop's prediction (numpy, float64 poses). N points, K Gaussians."""

    category: str  # the category name given
    R: np.ndarray  # (3, 3) rotation, canonical to camera (x_cam = R x + t)
    t: np.ndarray  # (3,) metres, camera frame: the bounding-box centre
    size: np.ndarray  # (3,) metres, bounding-box side lengths
    pose_from: str  # "head" (regressed) or "nocs" (NOCS + RANSAC Umeyama)
    nocs: np.ndarray  # (N, 3) predicted NOCS of the sampled points, ~[0, 1]
    points: np.ndarray  # (N, 3) camera-frame metres, the sampled back-projected points
    uv: np.ndarray  # (N, 2) their continuous pixel coordinates (pixel centre i + 0.5)
    n_valid: int  # mask pixels with a valid depth (the pool the N points were drawn from)
    n_dropped: int  # mask pixels dropped for NaN/inf/zero/negative depth
    gaussians: dict | None  # means (K, 3), quats (K, 4), scales (K, 3), opacities (K,), colors (K, 3),
    # features (K, C_f) or None, all canonical; None when the model has no field


def _as_array(x, name: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    try:
        return np.asarray(x)
    except Exception as e:  # noqa: BLE001 (anything that is not array-like)
        raise TypeError(f"{name} must be an array, got {type(x).__name__}") from e


def check_inputs(rgb, depth, mask, K, category: str):
    """Validate and normalise the inputs -> rgb (H, W, 3) float32 in [0, 1], depth (H, W) float64 metres,
    mask (H, W) bool, K (3, 3) float64, category id. Raises ValueError naming the problem and the fix."""
    from .categories import category_id

    cid = category_id(category)  # ValueError listing the known categories
    rgb, depth, mask, K = (_as_array(a, n) for a, n in ((rgb, "rgb"), (depth, "depth"), (mask, "mask"), (K, "K")))
    if rgb.ndim != 3 or rgb.shape[-1] != 3:
        raise ValueError(f"rgb must be an (H, W, 3) crop (channels last), got shape {rgb.shape}")
    H, W = rgb.shape[:2]
    if H % 4 or W % 4 or H < 8 or W < 8:
        raise ValueError(f"the crop must be at least 8 px with sides multiples of 4 (the encoder's stride), got {H} x {W}; "
                         "resize it (and scale K: geometry.crop_intrinsics)")  # fmt: skip
    if depth.shape != (H, W):
        raise ValueError(f"depth must be (H, W) = {(H, W)} metres like the crop, got shape {depth.shape}")
    if mask.shape != (H, W):
        raise ValueError(f"mask must be (H, W) = {(H, W)} like the crop, got shape {mask.shape}")
    if K.shape != (3, 3):
        raise ValueError(f"K must be the 3 x 3 intrinsics of the crop (pixels), got shape {K.shape}")
    K = K.astype(np.float64)
    if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"K must be finite with positive focal lengths, got {K.tolist()}")
    if rgb.dtype == np.uint8:
        rgb = rgb.astype(np.float32) / 255
    else:
        rgb = rgb.astype(np.float32)
        if not np.isfinite(rgb).all() or rgb.min() < 0 or rgb.max() > 1:
            raise ValueError("a float rgb crop must be finite and in [0, 1] (pass uint8 0..255 images as uint8)")
    mask = mask.astype(bool)
    if not mask.any():
        raise ValueError("the mask is empty: no object pixel to predict from (check the segmentation)")
    return rgb, depth.astype(np.float64), mask, K, cid


def sample_points(depth, mask, K, n: int, seed=0):
    """Back-project n mask pixels with valid depth -> points (n, 3), uv (n, 2), n_valid, n_dropped.

    Invalid depth (NaN, inf, <= 0) inside the mask is dropped with a warning; fewer than MIN_POINTS valid
    pixels is an error. Pixels are drawn without replacement when enough are valid, else with replacement.
    """
    valid = mask & np.isfinite(depth) & (depth > 0)
    n_dropped = int(mask.sum() - valid.sum())
    if n_dropped:
        warnings.warn(f"dropped {n_dropped} of {int(mask.sum())} mask pixels with NaN, inf or non-positive depth",
                      stacklevel=3)  # fmt: skip
    pix = np.flatnonzero(valid)
    if len(pix) < MIN_POINTS:
        raise ValueError(f"only {len(pix)} mask pixels have a valid depth; at least {MIN_POINTS} are needed "
                         "(is depth in metres, with 0 or NaN only where there is no measurement?)")  # fmt: skip
    rng = np.random.default_rng(seed)
    pix = rng.choice(pix, n, replace=len(pix) < n)
    W = depth.shape[1]
    rows, cols = pix // W, pix % W
    uv = np.stack([cols + 0.5, rows + 0.5], 1)
    z = depth[rows, cols]
    pts = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0] * z, (uv[:, 1] - K[1, 2]) / K[1, 1] * z, z], 1)
    return pts, uv, int(valid.sum()), n_dropped


def load_model(model_or_path):
    """A LEGAU module as is, or a checkpoint path loaded with train.load_checkpoint (clear errors)."""
    from .model import LEGAU
    from .train import load_checkpoint

    if isinstance(model_or_path, LEGAU):
        return model_or_path.eval()
    if isinstance(model_or_path, (str, os.PathLike)):
        return load_checkpoint(model_or_path)[0]
    raise TypeError(f"model must be a LEGAU module or a checkpoint path, got {type(model_or_path).__name__}")


@torch.no_grad()
def predict(model, rgb, depth, mask, K, category: str, *, pose_from: str = "head", seed: int = 0) -> Prediction:
    """Pose, size, NOCS and Gaussians of the object in one RGB-D crop (see the module docstring).

    model: a LEGAU module or a checkpoint path; rgb (H, W, 3) uint8 or float [0, 1]; depth (H, W) metres (0 or
    NaN = no measurement); mask (H, W) bool; K (3, 3) crop intrinsics; category: a registry name.
    pose_from: "head" or "nocs". seed: which points are drawn (and the RANSAC of pose_from="nocs").
    """
    from .geometry import pose_from_nocs
    from .text import category_text_embeddings

    if pose_from not in ("head", "nocs"):
        raise ValueError(f"pose_from must be 'head' or 'nocs', got {pose_from!r}")
    model = load_model(model)
    rgb, depth, mask, K, cid = check_inputs(rgb, depth, mask, K, category)
    pts, uv, n_valid, n_dropped = sample_points(depth, mask, K, model.cfg.n_points, seed)
    f32 = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)[None]  # noqa: E731
    batch = SimpleNamespace(rgb=f32(rgb).permute(0, 3, 1, 2).contiguous(), points=f32(pts), uv=f32(uv),
                            category_id=torch.tensor([cid]), text_emb=f32(category_text_embeddings()[cid]))  # fmt: skip
    out = model(batch)
    nocs = out.nocs[0].double().numpy()
    if pose_from == "head":
        R, t, size = (x[0].double().numpy() for x in (out.rotation, out.translation, out.size))
    else:
        # NOCS live in the unit cube; an untrained or unsure head may step outside it, which the fit rejects
        R, t, size, _, _ = pose_from_nocs(np.clip(nocs, 0.0, 1.0), pts, seed=seed)
    g = None
    if out.means is not None:
        g = {k: (getattr(out, k)[0].numpy() if getattr(out, k) is not None else None)
             for k in ("means", "quats", "scales", "opacities", "colors", "features")}  # fmt: skip
    return Prediction(category, np.asarray(R), np.asarray(t), np.asarray(size), pose_from, nocs, pts, uv,
                      n_valid, n_dropped, g)  # fmt: skip


# --- rendering and the figure ----------------------------------------------------------------------------


def canonical_cameras(n: int = 2, res: int = 64, distance: float = 2.0):
    """viewmats (n, 4, 4) and K (n, 3, 3) looking at the canonical object from a Fibonacci sphere, like the
    dataset's supervision views (the unit-diagonal object's bounding sphere fills 90 % of the half-width)."""
    from .data import fibonacci_directions
    from .geometry import intrinsics, look_at

    f = (res / 2) * 0.9 / np.tan(np.arcsin(0.5 / distance))
    K = intrinsics(f, f, res / 2, res / 2)
    vms = np.stack([look_at(eye) for eye in fibonacci_directions(n) * distance])
    return torch.as_tensor(vms, dtype=torch.float32), torch.as_tensor(np.stack([K] * n), dtype=torch.float32)


@torch.no_grad()
def render_prediction(pred: Prediction, viewmats, Ks, res: int) -> np.ndarray:
    """(V, res, res, 3) renders of the predicted Gaussians (black background) from the given canonical views."""
    from .splat import rasterize

    if pred.gaussians is None:
        raise ValueError("this model has no Gaussian field (use_field=False): nothing to render")
    g = {k: torch.as_tensor(v) for k, v in pred.gaussians.items() if v is not None}
    V = len(viewmats)
    rep = lambda x: x[None].expand(V, *x.shape)  # noqa: E731
    r = rasterize(rep(g["means"]), rep(g["quats"]), rep(g["scales"]), rep(g["opacities"]), rep(g["colors"]),
                  torch.as_tensor(viewmats, dtype=torch.float32), torch.as_tensor(Ks, dtype=torch.float32), res, res)  # fmt: skip
    return r.color.clamp(0, 1).numpy()


def prediction_figure(pred: Prediction, rgb, K, truth: dict | None = None, views=None, title: str = ""):
    """A figure: the crop with the predicted (and true) box and axes, the predicted NOCS at the points (and the
    true NOCS), and the Gaussians rendered from two canonical views (beside the true views if given).

    truth: optional {"R", "t", "size", "nocs" (N, 3) at pred's points}; views: optional (viewmats (2, 4, 4),
    Ks (2, 3, 3), true images (2, h, w, 3) or None, res). Returns the matplotlib Figure.
    """
    import matplotlib.pyplot as plt

    from . import viz

    rgb = np.asarray(rgb)
    rgb = rgb.astype(np.float32) / 255 if rgb.dtype == np.uint8 else rgb
    H, W = rgb.shape[:2]
    has_g = pred.gaussians is not None
    n_cols = (
        3
        + (1 if truth is not None and "nocs" in truth else 0)
        + (2 if has_g else 0)
        + (2 if has_g and views and views[2] is not None else 0)
    )
    fig, axes = plt.subplots(1, n_cols, figsize=(1.9 * n_cols, 2.3))
    axes[0].imshow(rgb, interpolation="nearest")
    axes[0].set_title("input crop", fontsize=8)
    axes[0].axis("off")
    if truth is not None:
        viz.show_pose(rgb, truth["R"], truth["t"], truth["size"], K, ax=axes[1],
                      pred=(pred.R, pred.t, pred.size), title="true (green), predicted (magenta)")  # fmt: skip
    else:
        axes[1].imshow(rgb, interpolation="nearest")
        viz.draw_pose(axes[1], pred.R, pred.t, pred.size, K, colour="magenta")
        axes[1].set_xlim(0, W), axes[1].set_ylim(H, 0), axes[1].axis("off")
        axes[1].set_title("predicted box and axes", fontsize=8)
    k = 2
    for name, nocs in [("predicted NOCS", pred.nocs)] + (
        [("true NOCS", truth["nocs"])] if truth is not None and "nocs" in truth else []
    ):
        img = np.ones((H, W, 3))
        c = np.floor(pred.uv).astype(int)
        img[c[:, 1].clip(0, H - 1), c[:, 0].clip(0, W - 1)] = np.clip(nocs, 0, 1)
        axes[k].imshow(img, interpolation="nearest")
        axes[k].set_title(name, fontsize=8)
        axes[k].axis("off")
        k += 1
    if has_g:
        vm, Ks, true_imgs, res = views if views else (*canonical_cameras(2, 64), None, 64)
        imgs = render_prediction(pred, vm, Ks, res)
        for v in range(2):
            if true_imgs is not None:
                axes[k].imshow(np.asarray(true_imgs[v]), interpolation="nearest")
                axes[k].set_title(f"true view {v}", fontsize=8)
                axes[k].axis("off")
                k += 1
            axes[k].imshow(imgs[v], interpolation="nearest")
            axes[k].set_title(f"Gaussians, view {v}", fontsize=8)
            axes[k].axis("off")
            k += 1
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return fig


def save_figure(fig, path) -> None:
    """Save a figure atomically (temp file, os.replace)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path) as f:
        fig.savefig(f, format=path.suffix.lstrip(".") or "png", dpi=80)


# --- command line -----------------------------------------------------------------------------------------


def main(argv=None) -> int:
    """`python -m legau_min predict`: pose, size, NOCS and Gaussians for one RGB-D crop, with a figure."""
    import matplotlib

    matplotlib.use("Agg")
    from .train import SHIPPED_CHECKPOINT

    ap = argparse.ArgumentParser(prog="python -m legau_min predict", description=main.__doc__)
    ap.add_argument("--checkpoint", default=str(SHIPPED_CHECKPOINT), help="default: data_samples/legau_small.pt")
    ap.add_argument("--input", default=None, help=".npz with rgb (H, W, 3), depth (H, W) metres, mask (H, W), K (3, 3)")
    ap.add_argument("--category", default=None, help="the object's category (required with --input)")
    ap.add_argument("--data", default=None, help="or: a dataset root (default data_samples) and --index")
    ap.add_argument("--split", default="val")
    ap.add_argument("--index", type=int, default=0)
    ap.add_argument("--pose-from", default="head", choices=["head", "nocs"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="legau_predict", help="output folder (default ./legau_predict)")
    ap.add_argument("--ply", action="store_true", help="also write the Gaussians as a 3DGS .ply (features as feat_*)")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    truth = None
    if a.input:
        if a.category is None:
            raise SystemExit("--input needs --category NAME")
        with np.load(a.input) as f:
            missing = [k for k in ("rgb", "depth", "mask", "K") if k not in f.files]
            if missing:
                raise SystemExit(f"{a.input} lacks {missing}; it needs rgb, depth, mask and K")
            rgb, depth, mask, K = (f[k] for k in ("rgb", "depth", "mask", "K"))
        category = a.category
    else:
        from .categories import CATEGORY_NAMES
        from .data import DEPTH_UNIT, SAMPLES_DIR, LegauDataset

        ds = LegauDataset(a.data or SAMPLES_DIR, a.split)
        rec = ds.record(a.index)
        rgb, depth, mask, K = rec["rgb"], rec["depth"] * DEPTH_UNIT, rec["mask"], rec["K"]
        category = CATEGORY_NAMES[int(ds.instances["category_id"][rec["instance"]])]
        if a.category is not None and a.category != category:
            raise SystemExit(f"sample {a.index} is a {category}, not a {a.category}")
        truth = {"R": rec["R"], "t": rec["t"], "size": rec["size"]}
    p = predict(a.checkpoint, rgb, depth, mask, K, category, pose_from=a.pose_from, seed=a.seed)
    np.set_printoptions(precision=4, suppress=True)
    print(f"{category}: pose from {p.pose_from}, {p.n_valid} valid depth pixels ({p.n_dropped} dropped)")
    print(f"  R =\n{p.R}\n  t (m) = {p.t}\n  size (m) = {p.size}")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    rec = {
        "category": category,
        "pose_from": p.pose_from,
        "R": p.R.tolist(),
        "t": p.t.tolist(),
        "size": p.size.tolist(),
    }
    with atomic_write(out / "prediction.json", "w") as f:
        json.dump(rec, f, indent=1)
    fig = prediction_figure(p, rgb, K, truth, title=f"{category}, pose from {p.pose_from}")
    save_figure(fig, out / "predict.png")
    print(f"wrote {out / 'prediction.json'} and {out / 'predict.png'}")
    if a.ply and p.gaussians is not None:
        from .splat import save_ply

        g = p.gaussians
        cols = g["colors"] if g["features"] is None else np.concatenate([g["colors"], g["features"]], 1)
        save_ply(out / "gaussians.ply", g["means"], g["quats"], g["scales"], g["opacities"], cols)
        print(f"wrote {out / 'gaussians.ply'}")
    return 0
