"""Training LEGAU on a CPU: `python -m legau_min train` and `python -m legau_min bench-train`.

Reading order (nanoGPT's train.py, with a real command line):
    1. TrainConfig              every knob, with a comment
    2. checkpoints              in checkpoints.py (save atomically, load with clear errors); re-exported here
    3. TrainData                the dataset plus the frozen encoder's cached image features and feature targets
    4. the step                 the NOCS and pose losses on the whole batch, the field's losses on a subset
    5. train                    the loop: data, model and AdamW (warm-up + cosine, clipping), the steps,
                                validation, save; its machinery (the run folder and its lock, exact --resume,
                                the JSON-lines log and progress bar, the time budget, Ctrl-C and SIGTERM, DDP
                                wrapping, last/best checkpoints, the curves PNG, --export) is runs.py
    6. bench-train              the step time and what dominates it

Choices the paper leaves open (or that a CPU forces), decided here:
- Field losses on a subset. Every sample gets the NOCS and pose losses; the Gaussians of the first
  `field_samples` samples of each (randomly drawn) batch are decoded for the 3D terms against the true surface
  (losses.shape_losses; not in the paper, which supervises the field by rendering alone), and the first
  `render_objects` of those are splatted, each from `render_views` of its instance's supervision views drawn at
  random (the paper samples 4 of 42 views of every object). Decoding costs: 8 samples' Gaussians took 42-46 ms of
  a 340 ms step (data_samples/results/step_cost.md), so all 16 would be about a quarter of it.
- The feature loss reaches the Gaussians' geometry and opacity (gsplat's behaviour, one splat of
  [rgb, features] per view) unless `LossWeights.feature_grad_to_geometry` is False, which costs a second
  splat with detached geometry (Feature 3DGS's behaviour); the default here is True: one splat serves the colour
  and feature losses, and a second would add its forward and backward to every step (`bench-train` times the
  phases).
- The loss balance (`LossWeights`, measured by `bench-train --grad-shares`): the rendered terms' gradient enters
  the shared trunk scaled by `render_to_trunk` (0.01; the Gaussian decoder gets all of it), the 3D terms' by
  `shape_to_trunk` (0.01: at 0.1 both pose and shape were worse on val, data_samples/results/field.md), and the decoder's gradient is
  clipped apart from the rest's. Under the paper's plain sum the rendered terms send the trunk many
  times the gradient of the NOCS and pose terms (the measured figure, with its command, is in
  data_samples/results/loss_balance.md), and the objects with a front were posed poorly.
- The field is watched: every step logs `opaque_min`, the fewest Gaussians with opacity >= 0.5 in a sample of the
  batch, and the log warns when a field has emptied (the collapse the first recipe showed in short runs).
- Translation and size losses are L1 in canonical units (metres divided by the object's diagonal): in metres
  a 1 cm error of a 15 cm mug would cost 0.01 and the pose terms would barely move the network.
- Feature-loss targets: the frozen image encoder's features of every supervision view, reduced by its
  shipped PCA and resized to the supervision resolution, computed once per instance. The encoder's features
  of the observed crops (the model's input) are computed once per sample too. Both are cached beside the
  dataset as fp16 .npy files keyed by a hash of the encoder and PCA weights (so a retrained encoder never
  reads a stale cache), or only in memory for the shipped data_samples/ set (kept within its size budget).
- Every random choice of step s (which samples, which views) comes from np.random.default_rng([seed, s]),
  and the model has no dropout, so `--resume` needs only the weights, the optimizer state and the step.
- The shipped checkpoint is `last.pt`, not `best.pt`: validation runs on held-out instances, and picking
  the best of several validations would select on the split the results are reported on.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import numpy as np
import torch

from . import distributed, runs
from .checkpoints import (  # noqa: F401 (re-exported: train.load_checkpoint and friends keep working)
    CKPT_FORMAT,
    CKPT_VERSION,
    SHIPPED_CHECKPOINT,
    load_checkpoint,
    read_checkpoint,
    save_checkpoint,
)
from .data import SAMPLES_DIR, LegauDataset
from .devices import add_device_arg, add_threads_arg, default_threads, module_device
from .errors import ArgumentParser, BadFile, BadInput, check_int
from .files import atomic_write, check_writable_dir, check_writable_file
from .losses import (
    FIELD_TERMS,
    LossWeights,
    _check_sym,
    confidence_loss,
    depth_loss,
    feature_loss,
    features_geometry,
    nocs_error,
    nocs_loss,
    pose_losses,
    rgb_losses,
    shape_losses,
    silhouette_loss,
    term_factors,
    total_loss,
)
from .model import LEGAU, Config, scale_grad
from .runs import (  # noqa: F401 (re-exported: train.read_log, train.export_model and friends keep working)
    RUN_FILES,
    claim_run_folder,
    export_model,
    plot_training_curves,
    read_log,
    val_score,
)
from .splat import drop_transparent
from .splat_gsplat import BACKENDS, check_backend
from .variants import build_model

# --------------------------------------------------------------------------------------------------
# 1. TrainConfig
# --------------------------------------------------------------------------------------------------

PRESETS = {"tiny": Config.tiny, "small": Config.small, "paper": Config.paper}


@dataclass
class TrainConfig:
    config: str = "small"  # model preset: tiny | small | paper (Config.<name>())
    data: str = str(SAMPLES_DIR)  # dataset root holding train/ and val/ (make-data writes one)
    out: str = "runs/small"  # run folder: last.pt, best.pt, log.jsonl, curves.png
    encoder: str | None = None  # frozen image encoder + PCA file; None = data_samples/image_encoder.pt
    steps: int = 2000  # optimiser steps
    batch_size: int = 16  # samples per step (every sample gets the NOCS and pose losses)
    lr: float = 1e-3  # peak AdamW learning rate (the paper's 2e-4 is for batch 64 and 200k steps)
    weight_decay: float = 0.01  # AdamW decoupled weight decay, on matrices only (not norms, biases, planes)
    warmup: int = 100  # linear warm-up steps (at most a tenth of `steps`), then cosine decay to min_lr_ratio * lr
    min_lr_ratio: float = 0.05  # final learning rate as a fraction of lr
    grad_clip: float = 1.0  # clip the gradient norm to this (0 = off)
    clip_per_branch: bool = True  # clip the Gaussian decoder's and the rest's gradients separately (False: globally)
    seed: int = 0  # model initialisation and every per-step random choice
    threads: int = field(default_factory=default_threads)  # torch threads: the cores, capped (devices.THREAD_CAP)
    render_objects: int = 4  # samples of each batch whose Gaussians are splatted (0 = no rendered losses)
    render_views: int = 2  # supervision views rendered per splatted sample
    field_samples: int = 8  # samples of each batch whose Gaussians are decoded (3D terms; the splatted ones among them)
    val_every: int = 250  # validate on held-out instances every this many steps (0 = only at the end)
    val_samples: int = 240  # held-out samples per validation (evenly spaced over the val split)
    log_every: int = 10  # write a JSON line (and refresh the bar) every this many steps
    ckpt_every: int = 100  # write last.pt every this many steps
    max_minutes: float = 0.0  # stop (and save) once training time exceeds this, a guard for a budget (0 = off)
    cache: bool = True  # write the feature caches beside the dataset (never for the shipped data_samples)
    progress: bool = True  # tqdm progress bar
    device: str = "auto"  # auto (CUDA when available) | cpu | cuda; under torchrun each process on cuda:LOCAL_RANK
    splat_backend: str = "torch"  # torch (splat.rasterize, any device) | gsplat (CUDA only, the [gsplat] extra)
    weights: LossWeights = field(default_factory=LossWeights)  # loss weights and balance (paper's: LossWeights.paper())
    model: dict = field(default_factory=dict)  # overrides of the preset's Config fields, e.g. {"width": 96}

    def model_config(self, feature_dim: int | None = None) -> Config:
        """The model Config: the preset, then `model` overrides, with the encoder file and PCA width."""
        if self.config not in PRESETS:
            raise BadInput(f"unknown model preset {self.config!r}; choose one of {', '.join(PRESETS)}")
        kw = dict(self.model)
        kw.setdefault("image_encoder", self.encoder)
        if feature_dim is not None:
            kw.setdefault("feature_dim", feature_dim)
        try:
            return PRESETS[self.config](**kw)
        except (TypeError, ValueError) as e:  # an unknown field, or a combination Config refuses
            raise BadInput(f"--model {json.dumps(self.model)}: {e}") from e


def warmup_steps(tc: TrainConfig) -> int:
    """The warm-up's length: `warmup`, but never more than a tenth of the run (and at least 1)."""
    return max(1, min(tc.warmup, tc.steps // 10))


def warmup_cosine(step: int, steps: int, lr: float, warmup: int, min_lr_ratio: float) -> float:
    """Learning rate of step `step` (0-based) of `steps`: a linear warm-up to `lr` over `warmup` steps, then a
    cosine from `lr` down to `min_lr_ratio * lr` at the last step (the schedule of every trainer here; the
    paper, sec. 4 "Implementation Details", names AdamW with a cosine decay, and no warm-up):
        lr_s = lr (s + 1) / warmup                                       for s < warmup,
        lr_s = lr (r + (1 - r) (1 + cos(pi p)) / 2),  p = (s - warmup) / (steps - warmup)   after.
    """
    if step < warmup:
        return lr * (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, steps - warmup))
    return lr * (min_lr_ratio + (1 - min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress)))


def lr_at(step: int, tc: TrainConfig) -> float:
    """Learning rate of step `step` (0-based): `warmup_cosine` with the run's TrainConfig.

    The warm-up lasts `warmup` steps but never more than a tenth of the run: a 50-step run with the default 100
    warm-up steps would otherwise end before reaching its learning rate (and its field before becoming opaque).
    """
    return warmup_cosine(step, tc.steps, tc.lr, warmup_steps(tc), tc.min_lr_ratio)


# --------------------------------------------------------------------------------------------------
# 2. Checkpoints: checkpoints.py (save_checkpoint, read_checkpoint, load_checkpoint, CKPT_VERSION, ...),
#    imported above, so evaluation and prediction read checkpoints without importing training
# --------------------------------------------------------------------------------------------------


# --------------------------------------------------------------------------------------------------
# 3. TrainData: the dataset plus the frozen encoder's cached features
# --------------------------------------------------------------------------------------------------


def _encoder_key(encoder, pca) -> str:
    """A short hash of the encoder's and PCA's weights: the cache files' name, so stale caches are never read."""
    h = hashlib.sha1()
    for t in list(encoder.state_dict().values()) + [pca.mean, pca.components]:
        h.update(t.detach().cpu().float().contiguous().numpy().tobytes())
    return h.hexdigest()[:12]


def _save_npy_atomic(path: Path, arr: np.ndarray) -> None:
    with atomic_write(path) as f:
        np.save(f, arr)


class TrainData:
    """One split of a dataset with the frozen encoder's outputs, cached.

    batch(indices) -> (Batch, image_features (B, C_img, H/4, W/4) float32, feature targets (B, V, C_f, h, w)
    float32). Targets are per instance (computed from the instance's supervision views), image features per
    sample. Both are fp16 in memory (and on disk when `cache` is set and the dataset is not the shipped one).
    """

    def __init__(self, root, split: str, encoder, pca, cache: bool = True, chunk: int = 64):
        self.ds = LegauDataset(root, split)
        self.encoder, self.pca = encoder, pca
        write = cache and Path(root).resolve() != SAMPLES_DIR.resolve()
        key = _encoder_key(encoder, pca)
        self.targets = self._cached(f"feature_targets_{key}.npy", self._make_targets, write, chunk)
        self.feats = self._cached(f"image_features_{key}.npy", self._make_features, write, chunk)

    def _cached(self, name: str, make, write: bool, chunk: int) -> np.ndarray:
        path = self.ds.root / name
        if path.exists():
            try:
                return np.load(path, mmap_mode="r")
            except (ValueError, OSError, EOFError) as e:  # truncated ("mmap length is greater than file size")
                raise BadFile(f"cannot read the feature cache {path} (truncated or corrupt: {e}); delete it, it is "
                              "rebuilt on the next run") from e  # fmt: skip
        arr = make(chunk)
        if write:
            try:
                _save_npy_atomic(path, arr)
                return np.load(path, mmap_mode="r")
            except OSError:
                pass  # a read-only dataset folder: keep the in-memory copy
        return arr

    @torch.no_grad()
    def _make_targets(self, chunk: int) -> np.ndarray:
        """(I, V, C_f, h, w) fp16: PCA(encoder(view)) of every supervision view, resized to the view size."""
        from .encoder import feature_targets

        rgb = self.ds.instances["sup_rgb"]  # (I, V, h, w, 3) uint8
        I, V, h, w, _ = rgb.shape
        flat = torch.from_numpy(rgb.reshape(I * V, h, w, 3)).permute(0, 3, 1, 2).float() / 255
        out = [
            feature_targets(self.encoder, self.pca, flat[i : i + chunk], out_hw=(h, w))
            for i in range(0, len(flat), chunk)
        ]
        return torch.cat(out).reshape(I, V, -1, h, w).half().numpy()

    @torch.no_grad()
    def _make_features(self, chunk: int) -> np.ndarray:
        """(n, C_img, H/4, W/4) fp16: the frozen encoder's features of every observed crop."""
        rgb = self.ds.arrays["rgb"]  # (n, H, W, 3) uint8, memory-mapped
        out = []
        for i in range(0, len(rgb), chunk):
            x = torch.from_numpy(np.array(rgb[i : i + chunk])).permute(0, 3, 1, 2).float() / 255
            out.append(self.encoder(x).half())
        return torch.cat(out).numpy()

    def __len__(self) -> int:
        return len(self.ds)

    def batch(self, indices):
        idx = np.asarray(indices, dtype=np.int64)
        b = self.ds.batch(idx)
        feats = torch.from_numpy(np.ascontiguousarray(self.feats[idx])).float()
        targets = torch.from_numpy(np.ascontiguousarray(self.targets[b.instance_id.numpy()])).float()
        return b, feats, targets


# --------------------------------------------------------------------------------------------------
# 4. The step
# --------------------------------------------------------------------------------------------------


def step_choices(step: int, tc: TrainConfig, n_samples: int, n_views: int) -> tuple[np.ndarray, np.ndarray]:
    """Step `step`'s random choices: batch indices (B,) without replacement and views (S, render_views)."""
    rng = np.random.default_rng([tc.seed, step])
    B = min(tc.batch_size, n_samples)
    idx = rng.choice(n_samples, B, replace=False)
    S = max(0, min(tc.render_objects, B))
    Vr = min(tc.render_views, n_views)
    views = [rng.choice(n_views, Vr, replace=False) for _ in range(S)]
    return idx, np.stack(views) if S else np.zeros((0, Vr), np.int64)


def field_count(tc: TrainConfig, batch: int, rendered: int) -> int:
    """How many of a step's `batch` samples have their Gaussians decoded: the `rendered` ones and as many more as
    make `field_samples` (the 3D terms use them all); 0 when neither the rendered nor the 3D terms are on."""
    if rendered == 0 and tc.field_samples == 0:
        return 0
    return max(rendered, min(tc.field_samples, batch))


def render_gaussians(out, rows, viewmats, Ks, width: int, height: int, channels: str = "rgb+feat",
                     detach_feature_geometry: bool = False, backend: str = "torch"):  # fmt: skip
    """Splat the canonical Gaussians of batch rows `rows` (S,) from S x Vr views in one batched call.

    out: LEGAUOutput; viewmats (S, Vr, 4, 4), Ks (S, Vr, 3, 3). Returns dict rgb (S, Vr, 3, h, w), depth
    (S, Vr, 1, h, w) expected depth, alpha (S, Vr, 1, h, w) and, if the model has features, feat
    (S, Vr, C_f, h, w). With detach_feature_geometry the features are splatted in a second call with
    detached geometry (the feature loss then trains only the feature channels). backend: "torch" | "gsplat"
    (splat_gsplat.rasterizer).
    """
    from .splat_gsplat import rasterizer

    rasterize = rasterizer(backend)

    S, Vr = viewmats.shape[:2]

    has_feat = out.features is not None and channels == "rgb+feat"
    attrs = [out.means, out.quats, out.scales, out.colors] + ([out.features] if has_feat else [])
    opac, *attrs = drop_transparent(out.opacities[rows], *(x[rows] for x in attrs))  # the same image, less work
    means, quats, scales, colors, *features = attrs

    def rep(x):  # (S, K', ...) -> repeated per view: (S * Vr, K', ...)
        return x[:, None].expand(S, Vr, *x.shape[1:]).reshape(S * Vr, *x.shape[1:])

    geom = [rep(means), rep(quats), rep(scales), rep(opac)]
    cols = rep(colors)
    if has_feat and not detach_feature_geometry:
        cols = torch.cat([cols, rep(features[0])], -1)
    vm, K = viewmats.reshape(S * Vr, 4, 4), Ks.reshape(S * Vr, 3, 3)
    r = rasterize(*geom, cols, vm, K, width, height)

    def img(x):  # (S * Vr, h, w, C) -> (S, Vr, C, h, w)
        return x.reshape(S, Vr, height, width, -1).permute(0, 1, 4, 2, 3)

    color = img(r.color)
    res = {"rgb": color[:, :, :3], "depth": img(r.depth[..., None]), "alpha": img(r.alpha[..., None])}
    if has_feat:
        if detach_feature_geometry:
            rf = rasterize(*features_geometry(*geom, grad_to_geometry=False), rep(features[0]), vm, K, width, height)
            res["feat"] = img(rf.color)
        else:
            res["feat"] = color[:, :, 3:]
    return res


def _redecode(model, out, S: int, factor: float) -> dict:
    """The Gaussians of the first S samples decoded again from the same refined planes, their gradient into the
    trunk scaled by `factor` (the same values; the decoder gets its full gradient)."""
    base = out.extras["base_colour"]
    planes = scale_grad(out.plane_tokens[:S], factor)
    pts = out.extras.get(
        "field_points"
    )  # ObservedPlanes (Config.observed_planes) reads them, as variants.PointsDecoder does
    pts = () if pts is None else ((pts[0][:S], scale_grad(pts[1][:S], factor)),)
    return distributed.unwrap(model).gaussians(planes, None if base is None else base[:S], *pts)


def loss_terms(model: LEGAU, b, feats, targets, views, tc: TrainConfig, timings: dict | None = None,
               stats: dict | None = None, n_field: int | None = None) -> dict:  # fmt: skip
    """All loss terms of one batch: forward, the NOCS and pose losses on every sample, the field's 3D terms on the
    first n_field samples (None: `field_count`), then the rendered losses on the first len(views) samples, from
    the views `views` (S, Vr). Returns {term: scalar}.
    timings (optional): gets 'forward' and 'render' seconds added. stats (optional): gets 'opaque_min', the
    fewest Gaussians with opacity >= 0.5 in any sample of the batch (-1 without a field), to detect a collapse.
    The rendered terms' gradient reaches the shared trunk scaled by `tc.weights.render_to_trunk`, the 3D terms'
    by `tc.weights.shape_to_trunk`: when the two differ, the splatted samples' Gaussians are decoded a second time
    from the same refined planes (the same values) behind the rendering factor (the decoder itself gets each
    term's full gradient either way). With `geometry_to_trunk` set apart from `render_to_trunk`, the depth and
    silhouette terms come from a render of their own, decoded behind that factor (a second splat)."""
    t0 = time.perf_counter()
    w = tc.weights
    if n_field is None:
        n_field = field_count(tc, len(b), len(views))  # the splatted samples are among the decoded ones
    shape_on = n_field > 0 and b.surface is not None and (w.occupancy > 0 or w.anchor > 0)
    split = shape_on and w.shape_to_trunk != w.render_to_trunk
    scale = w.shape_to_trunk if shape_on else w.render_to_trunk
    out = model(b, image_features=feats, field_grad_scale=scale, field_rows=n_field)
    t1 = time.perf_counter()
    on_object = getattr(b, "point_on_object", None)  # a bled point (a training artefact) has no NOCS target
    on_object = None if on_object is None or bool(on_object.all()) else on_object
    terms = {
        "nocs": nocs_loss(out.nocs, b.nocs, b.sym, on_object, beta=tc.weights.nocs_beta),
        # translation and size divided by one length (LossWeights.pose_length) or, with None, each object's diagonal
        **pose_losses(
            out.rot6d if w.rotation_form == "6d" else out.rotation,
            out.translation,
            out.size,
            b.R,
            b.t,
            b.size,
            b.sym,
            scale=b.scale if w.pose_length is None else w.pose_length,
            rotation_form=w.rotation_form,
        ),
    }
    if out.nocs_log_b is not None:  # Config.nocs_confidence: the Laplace NLL of the (detached) NOCS error
        err = nocs_error(out.nocs.detach(), b.nocs, _check_sym(b.sym, len(b)).to(b.nocs.device), on_object)
        terms["nocs_conf"] = confidence_loss(out.nocs_log_b, err, on_object)
    if "nocs_first" in out.extras:  # Config.nocs_from_field: both passes supervised, the mean keeps the weight
        first = nocs_loss(out.extras["nocs_first"], b.nocs, b.sym, on_object, beta=tc.weights.nocs_beta)
        terms["nocs"] = 0.5 * (terms["nocs"] + first)
    if stats is not None:
        stats["opaque_min"] = -1 if out.opacities is None else int((out.opacities.detach() >= 0.5).sum(1).min())
    if shape_on and out.means is not None:
        grid = distributed.unwrap(model).cfg.gaussian_grid
        terms.update(shape_losses(out.means, out.opacities, b.surface[:n_field], grid))
    S = len(views)
    if S and out.means is not None:
        decoded = out  # its Gaussians reach the trunk at `scale`
        if split:  # the splatted samples again, behind the rendering factor
            out = replace(out, **_redecode(model, out, S, w.render_to_trunk))
        live = out  # the Gaussians whose means keep the rendered gradient
        if w.means_from_shape or w.means_without_colour:  # the colour render stops at the means (LossWeights)
            out = replace(out, means=out.means.detach())
        rows = torch.arange(S, device=b.sup_rgb.device)
        v = torch.as_tensor(views, device=rows.device)
        h, w_ = b.sup_rgb.shape[-2:]
        vm, Ks = b.sup_viewmat[rows[:, None], v], b.sup_K[rows[:, None], v]
        r = render_gaussians(out, rows, vm, Ks, w_, h, detach_feature_geometry=not w.feature_grad_to_geometry,
                             backend=tc.splat_backend)  # fmt: skip
        g = w.render_to_trunk if w.geometry_to_trunk is None else w.geometry_to_trunk
        rg = r  # the render whose depth and silhouette are scored
        if g != w.render_to_trunk or w.means_without_colour:  # depth and silhouette from a render of their own
            if g == w.render_to_trunk:  # the same factor: the splatted Gaussians, their means' gradient kept
                geo = live
            else:  # behind the geometry's own factor
                geo = decoded if g == scale else replace(out, **_redecode(model, out, S, g))
            geo = replace(geo, means=geo.means.detach()) if w.means_from_shape else geo
            rg = render_gaussians(replace(geo, features=None), rows, vm, Ks, w_, h, backend=tc.splat_backend)
        mask = b.sup_mask[rows[:, None], v]
        terms.update(rgb_losses(r["rgb"], b.sup_rgb[rows[:, None], v]))
        terms["depth"] = depth_loss(rg["depth"], b.sup_depth[rows[:, None], v], mask)
        if "feat" in r:
            terms["feature"] = feature_loss(r["feat"], targets[:S][rows[:, None], v], mask)
        if w.mask:
            terms["mask"] = silhouette_loss(rg["alpha"], mask)
    if timings is not None:
        timings["forward"] = timings.get("forward", 0.0) + t1 - t0
        timings["render"] = timings.get("render", 0.0) + time.perf_counter() - t1
    return terms


def make_optimizer(model: LEGAU, tc: TrainConfig) -> torch.optim.AdamW:
    """AdamW with weight decay on weight matrices only (norm gains, biases and the learned planes are exempt)."""
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        (decay if p.ndim == 2 and "planes" not in name else no_decay).append(p)
    groups = [{"params": decay, "weight_decay": tc.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    return torch.optim.AdamW(groups, lr=tc.lr, betas=(0.9, 0.99))


FIELD_MODULES = ("gaussians",)
"""Top-level modules trained only by the rendered terms: the Gaussian decoder (clipped on its own)."""
OWN_CLIP = ("nocs_confidence",)
"""Top-level modules whose gradient is clipped on its own and left out of the others' norm: the NOCS confidence
reads detached inputs, so the rest of the network trains exactly as without it."""
SHARED_TRUNK = ("local", "text", "group_embed", "blocks", "norm")
"""Top-level modules every loss reaches: `bench-train --grad-shares` measures each term's gradient there."""


def _params_of(model: LEGAU, prefixes) -> list:
    return [p for n, p in model.named_parameters() if p.requires_grad and n.split(".")[0] in prefixes]


def clip_gradients(model: LEGAU, tc: TrainConfig) -> dict:
    """Clip the gradients in place; returns the norms before clipping: {"all"} (without OWN_CLIP's modules) and,
    per branch, {"field"} and {"confidence"} (the NOCS confidence variant, clipped on its own).

    With `clip_per_branch` the Gaussian decoder's gradient is clipped to `grad_clip` on its own and everything
    else (trunk, heads, planes) on its own: a large rendered gradient in the decoder then no longer shrinks the
    pose step (with one global norm, the version-2 model's norm stayed above the clip on every step, which scaled
    the trunk's gradient by 0.28 on average: data_samples/results/loss_balance.md).
    """
    clip = tc.grad_clip if tc.grad_clip > 0 else float("inf")
    field_p = _params_of(model, FIELD_MODULES)
    own = _params_of(model, OWN_CLIP)
    rest = [p for p in model.parameters() if p.requires_grad and all(p is not q for q in field_p + own)]
    extra = {"confidence": float(torch.nn.utils.clip_grad_norm_(own, clip))} if own else {}
    if not (tc.clip_per_branch and field_p):
        return {"all": float(torch.nn.utils.clip_grad_norm_(rest + field_p, clip)), **extra}
    n_rest = torch.nn.utils.clip_grad_norm_(rest, clip)
    n_field = torch.nn.utils.clip_grad_norm_(field_p, clip)
    return {"all": float(torch.sqrt(n_rest**2 + n_field**2)), "field": float(n_field), **extra}


def train_step(model, opt, data: TrainData, step: int, tc: TrainConfig, timings: dict | None = None) -> dict:
    """One optimiser step (step is 0-based); returns the float loss terms plus 'total', 'lr', 'grad_norm'.

    model: a LEGAU on any device, or its DDP wrapper (distributed.wrap): this rank then takes its share of the
    step's batch (distributed.shard_step), the masked means count every rank's pixels, DDP averages the
    gradients, and the returned numbers are combined over the ranks (the one-process values).
    """
    t0 = time.perf_counter()
    ranks, device = distributed.ranks_of(model), module_device(model)
    idx, views = step_choices(step, tc, len(data), data.targets.shape[1])
    n_field, n_rendered = field_count(tc, len(idx), len(views)), len(views)
    idx, views = distributed.shard_step(idx, views, ranks, n_field)
    n_field = len(views) + (n_field - n_rendered) // ranks.world  # this rank's decoded samples
    b, feats, targets = data.batch(idx)
    b, feats, targets = b.to(device), feats.to(device), targets.to(device)
    t1 = time.perf_counter()
    stats = {}
    with distributed.sharded_means(ranks):
        terms = loss_terms(model, b, feats, targets, views, tc, timings, stats, n_field)
    total, _ = total_loss(terms, tc.weights)
    t2 = time.perf_counter()
    opt.zero_grad(set_to_none=True)
    total.backward()
    t3 = time.perf_counter()
    gn = clip_gradients(distributed.unwrap(model), tc)  # the gradients DDP averaged: the same on every rank
    lr = lr_at(step, tc)
    for g in opt.param_groups:
        g["lr"] = lr
    opt.step()
    t4 = time.perf_counter()
    if timings is not None:
        for k, v in (("data", t1 - t0), ("losses", t2 - t1), ("backward", t3 - t2), ("optimizer", t4 - t3)):
            timings[k] = timings.get(k, 0.0) + v
    res = {k: float(v.detach()) for k, v in terms.items()}
    res.update(total=float(total.detach()), lr=lr, grad_norm=gn["all"], opaque_min=stats["opaque_min"])
    if "field" in gn:
        res["grad_norm_field"] = gn["field"]
    return distributed.combine(res, ranks)


# --------------------------------------------------------------------------------------------------
# 5. train
# --------------------------------------------------------------------------------------------------


def validate(model: LEGAU, data: TrainData, n: int) -> dict:
    """Head-pose metrics (pose_metrics keys) on n evenly spaced samples of the held-out split."""
    from .evaluate import evaluate_indices

    idx = np.unique(np.linspace(0, len(data) - 1, min(n, len(data))).round().astype(np.int64))
    return evaluate_indices(model, data.ds, idx, pose_from="head", features=data.feats)["overall"]


def train(tc: TrainConfig, resume: bool = False, log=print, data: TrainData | None = None,
          val: TrainData | None = None, callback=None, overwrite: bool = True) -> dict:  # fmt: skip
    """Train per `tc` into tc.out; returns {"step", "elapsed_s", "last", "interrupted", "budget_stop", "val",
    "model"}.

    resume: continue from tc.out/last.pt exactly (same weights as an uninterrupted run with the same config).
    overwrite: when not resuming, replace a run already in tc.out (False: refuse with a UserError; the command
    line's default). The folder is locked for the whole call (files.folder_lock): a second train on the same
    folder is refused. data, val: prebuilt TrainData of the training and held-out splits (default: built from
    tc.data; with tc.val_samples = 0 no validation runs). callback(step, result) runs after every step; raising
    KeyboardInterrupt in it stops the run like Ctrl-C (a checkpoint is saved). tc.max_minutes is the budget of
    this call (not of the run across resumes): reaching it saves, validates and returns with budget_stop True.
    Under torchrun (or in a process group the caller made) it trains with DDP (distributed.py): rank 0 alone
    takes the lock and writes; every rank returns once rank 0 has written its files. The machinery (folder,
    lock, log, budget, signals, checkpoints) is runs.py; the loop below is what trains.
    """
    with runs.hold_folder(Path(tc.out), tc.device, resume, overwrite, tc.batch_size, tc.render_objects) as (ranks, dev):
        return _train(tc, resume, log, data, val, callback, ranks, dev)


def _train(tc: TrainConfig, resume: bool, log, data, val, callback, ranks=None, device=None) -> dict:
    """The loop: data, model and optimiser, steps, validation, save (run while rank 0 holds the folder)."""
    from .devices import describe
    from .encoder import load_feature_pca, load_image_encoder

    ranks, device = ranks or distributed.Ranks(), device or torch.device("cpu")
    log = log if ranks.main else runs.silent  # only rank 0 prints and writes
    torch.set_num_threads(tc.threads)
    if ranks.enabled:
        log(f"ddp: world size {ranks.world}, backend {ranks.backend}, device {describe(device)}; batch "
            f"{tc.batch_size} = {tc.batch_size // ranks.world} per process")  # fmt: skip
    else:
        log(f"device: {describe(device)}")
    check_backend(tc.splat_backend, device)

    # data: the training split and (rank 0) the held-out one, with the frozen encoder's cached features
    encoder, pca = load_image_encoder(tc.encoder), load_feature_pca(tc.encoder)
    cfg = tc.model_config(feature_dim=pca.out_dim)
    if cfg.semantic_features and cfg.feature_dim != pca.out_dim:
        raise ValueError(f"model feature_dim {cfg.feature_dim} != the encoder PCA's {pca.out_dim} components")
    t_data = time.perf_counter()
    if data is None:  # rank 0 writes the caches, the others then read them
        data = ranks.rank0_first(lambda: TrainData(tc.data, "train", encoder, pca, cache=tc.cache))
    if val is None and ranks.main and tc.val_samples > 0 and (Path(tc.data) / "val").is_dir():
        val = TrainData(tc.data, "val", encoder, pca, cache=tc.cache)  # validation runs on rank 0 only
    run = runs.Run(tc, ranks, log, val, validate, warmup_steps(tc))  # the folder's log, budget, checkpoints
    log(f"data: {len(data)} training samples, {len(val) if val else 0} held-out ({time.perf_counter() - t_data:.1f} s)")

    # model and optimiser: fresh, or exactly as last.pt left them
    torch.manual_seed(tc.seed)
    model = build_model(cfg, image_encoder=encoder).to(device)
    opt = make_optimizer(model, tc)
    if resume:
        model, opt = run.resume(cfg, device, lambda m: make_optimizer(m, tc))
    else:
        run.start(model, opt)
    net = run.wrap(
        model, device, frozen=FIELD_MODULES if field_count(tc, tc.batch_size, tc.render_objects) == 0 else ()
    )
    log(f"model {tc.config}: {model.num_params() / 1e6:.3f} M trainable parameters; {tc.threads} thread(s)")
    model.train()

    # the loop
    with run.signals():  # Ctrl-C or SIGTERM: stop here, save last.pt
        while run.step < tc.steps:
            res = train_step(net, opt, data, run.step, tc)
            run.after_step(res)  # count, time, log line, progress bar, a warning if a field empties
            if callback is not None:
                callback(run.step, res)
            if run.should_stop():  # the time budget
                break
            run.checkpoint()  # last.pt every ckpt_every steps
            if tc.val_every and run.step % tc.val_every == 0 and run.step < tc.steps:
                run.validate()  # best.pt
    return run.finish()  # last.pt, the last validation, curves.png


def _add_train_args(ap, d: TrainConfig, bench: bool = False):
    ap.add_argument("--config", default=d.config, choices=list(PRESETS), help="model preset (default %(default)s)")
    ap.add_argument("--data", default=d.data,
                    help="dataset root with train/ and val/ (default: data_samples/legau_samples)")  # fmt: skip
    ap.add_argument("--encoder", default=d.encoder,
                    help="image encoder file (default: the shipped data_samples/image_encoder.pt)")  # fmt: skip
    steps_help = ("the run length the learning-rate schedule assumes (bench-train times --repeats steps; "
                  "default %(default)s)") if bench else "optimiser steps (default %(default)s)"  # fmt: skip
    ap.add_argument("--steps", type=int, default=d.steps, help=steps_help)
    ap.add_argument("--batch-size", type=int, default=d.batch_size, help="samples per step (default %(default)s)")
    ap.add_argument("--lr", type=float, default=d.lr, help="peak learning rate (default %(default)s)")
    ap.add_argument("--warmup", type=int, default=d.warmup, help="warm-up steps (default %(default)s)")
    ap.add_argument("--seed", type=int, default=d.seed,
                    help="seed of the initialisation and of every step's choices (default %(default)s)")  # fmt: skip
    add_threads_arg(ap)
    ap.add_argument("--render-objects", type=int, default=d.render_objects,
                    help="samples per batch splatted for the rendered losses (default %(default)s)")  # fmt: skip
    ap.add_argument("--render-views", type=int, default=d.render_views,
                    help="supervision views per splatted sample (default %(default)s)")  # fmt: skip
    ap.add_argument("--field-samples", type=int, default=d.field_samples,
                    help="samples per batch whose Gaussians are decoded for the 3D terms (default %(default)s)")  # fmt: skip
    ap.add_argument("--model", default="{}", help="JSON overrides of the preset, e.g. '{\"width\": 96}'")
    ap.add_argument("--paper-weights", action="store_true",
                    help="the paper's loss weights and plain sum (LossWeights.paper()) with one global clip")  # fmt: skip
    ap.add_argument("--weights", default="{}", help="JSON overrides of LossWeights, e.g. '{\"render_to_trunk\": 0.1}'")
    add_device_arg(ap, d.device)
    ap.add_argument("--splat-backend", default=d.splat_backend, choices=list(BACKENDS),
                    help="torch (readable, any device) or gsplat (CUDA kernels, the [gsplat] extra; default %(default)s)")  # fmt: skip


def _json_arg(text: str, flag: str, what: str) -> dict:
    try:
        d = json.loads(text)
    except json.JSONDecodeError as e:
        raise BadInput(f"{flag} must be a JSON object of {what} fields, got {text!r}: {e}") from e
    if not isinstance(d, dict):
        raise BadInput(f"{flag} must be a JSON object of {what} fields, got {text!r}")
    return d


def _tc_from_args(a, **kw) -> TrainConfig:
    if a.threads is None:
        a.threads = default_threads()
    for option, least in (("steps", 1), ("batch_size", 1), ("warmup", 0), ("threads", 1), ("render_objects", 0),
                          ("render_views", 1), ("field_samples", 0)):  # fmt: skip
        check_int(getattr(a, option), "--" + option.replace("_", "-"), least)
    if not (math.isfinite(a.lr) and a.lr > 0):
        raise BadInput(f"--lr must be a finite learning rate > 0, got {a.lr}")
    overrides = _json_arg(a.model, "--model", "Config")
    known_cfg = {f.name for f in fields(Config)}
    if set(overrides) - known_cfg:
        raise BadInput(
            f"--model: unknown Config fields {sorted(set(overrides) - known_cfg)}; known: {sorted(known_cfg)}"
        )
    w = _json_arg(a.weights, "--weights", "LossWeights")
    known = {f.name for f in fields(LossWeights)}
    if set(w) - known:
        raise BadInput(f"--weights: unknown LossWeights fields {sorted(set(w) - known)}; known: {sorted(known)}")
    weights = LossWeights.paper(**w) if a.paper_weights else LossWeights(**w)
    tc = TrainConfig(config=a.config, data=a.data, encoder=a.encoder, steps=a.steps, batch_size=a.batch_size,
                       lr=a.lr, warmup=a.warmup, seed=a.seed, threads=a.threads, render_objects=a.render_objects,
                       render_views=a.render_views, field_samples=a.field_samples, model=overrides, weights=weights,
                       clip_per_branch=not a.paper_weights, device=a.device, splat_backend=a.splat_backend,
                       **kw)  # fmt: skip
    tc.model_config()  # a Config it refuses fails now, before a run folder is made
    return tc


def main(argv=None) -> int:
    """`python -m legau_min train`: train LEGAU with progress, log, validation and checkpoints."""
    d = TrainConfig()
    ap = ArgumentParser(prog="python -m legau_min train", description=main.__doc__)
    _add_train_args(ap, d)
    ap.add_argument("--out", default=d.out, help="run folder (default %(default)s)")
    ap.add_argument("--resume", action="store_true", help="continue exactly from OUT/last.pt")
    ap.add_argument("--overwrite", action="store_true",
                    help="replace the run already in OUT (its last.pt, best.pt, log and curves); without it (or "
                         "--resume) a folder holding a run is refused")  # fmt: skip
    ap.add_argument("--val-every", type=int, default=d.val_every,
                    help="steps between validations (default %(default)s; 0: only at the end)")  # fmt: skip
    ap.add_argument("--val-samples", type=int, default=d.val_samples,
                    help="held-out samples per validation (default %(default)s; 0: none)")  # fmt: skip
    ap.add_argument("--ckpt-every", type=int, default=d.ckpt_every,
                    help="steps between last.pt writes (default %(default)s)")  # fmt: skip
    ap.add_argument("--log-every", type=int, default=d.log_every, help="steps between log lines (default %(default)s)")
    ap.add_argument("--max-minutes", type=float, default=d.max_minutes,
                    help="training-time budget of this invocation in minutes (a --resume gets its own): stop, save, "
                         "validate and --export, exit 0 (default 0: none)")  # fmt: skip
    ap.add_argument("--no-cache", action="store_true", help="do not write feature caches beside the dataset")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("--export", default=None, help="after training, copy last.pt without optimiser state here")
    a = ap.parse_args(argv)
    if a.resume and a.overwrite:
        raise BadInput("--resume and --overwrite contradict each other: --resume continues the run in OUT, "
                       "--overwrite replaces it; give one")  # fmt: skip
    for option, least in (("val_every", 0), ("val_samples", 0), ("ckpt_every", 1), ("log_every", 1)):
        check_int(getattr(a, option), "--" + option.replace("_", "-"), least)
    if not a.max_minutes >= 0:
        raise BadInput(f"--max-minutes must be >= 0 (0: no budget), got {a.max_minutes}")
    check_writable_dir(a.out, "--out")  # every output path is checked before the work, not after it
    if a.export:
        check_writable_file(a.export, "--export")
    tc = _tc_from_args(a, out=a.out, val_every=a.val_every, val_samples=a.val_samples, ckpt_every=a.ckpt_every,
                       log_every=a.log_every, max_minutes=a.max_minutes, cache=not a.no_cache, progress=not a.no_progress)  # fmt: skip
    r = train(tc, resume=a.resume, overwrite=a.overwrite)
    if a.export and not r["interrupted"]:
        export_model(r["last"], a.export)
        print(f"exported {r['last']} to {a.export}")
    return 130 if r["interrupted"] else 0


# --------------------------------------------------------------------------------------------------
# 6. bench-train
# --------------------------------------------------------------------------------------------------


def grad_shares(model: LEGAU, data: TrainData, tc: TrainConfig, steps=range(5)) -> dict:
    """Each loss term's share of the weighted loss and of the gradient norm in the shared trunk, over `steps`.

    For each step's batch (the training batches of those steps), every weighted term w_i L_i is differentiated
    on its own with respect to the shared trunk's parameters (SHARED_TRUNK: local embedding, text, group
    embedding, blocks, final norm), with the trainer's `render_to_trunk` factor in the graph, so the numbers are
    what that trunk receives. Returns {"loss": {term: mean weighted value}, "grad": {term: mean trunk gradient
    norm}, "grad_pose", "grad_render" (the norms of the summed NOCS + pose and rendered gradients),
    "grad_total" (trunk norm of the total), "clip_scale" (mean min(1, grad_clip / global norm) the clipping
    applies to the trunk)}.
    """
    trunk = _params_of(model, SHARED_TRUNK)
    factors = term_factors(tc.weights)
    acc: dict = {"loss": {}, "grad": {}, "grad_pose": [], "grad_render": [], "grad_total": [], "clip_scale": []}

    def norm(loss):
        g = torch.autograd.grad(loss, trunk, retain_graph=True, allow_unused=True)
        return g, math.sqrt(float(sum((x.double() ** 2).sum() for x in g if x is not None)))

    for step in steps:
        idx, views = step_choices(step, tc, len(data), data.targets.shape[1])
        b, feats, targets = data.batch(idx)
        dev = module_device(model)
        b, feats, targets = b.to(dev), feats.to(dev), targets.to(dev)
        terms = loss_terms(model, b, feats, targets, views, tc)
        terms.pop("nocs_conf", None)  # the NOCS confidence's NLL reaches only its own head (detached inputs): no share
        pose = sum(factors[k] * v for k, v in terms.items() if k not in FIELD_TERMS)
        render = [factors[k] * v for k, v in terms.items() if k in FIELD_TERMS]
        for k, v in terms.items():
            acc["loss"].setdefault(k, []).append(float(factors[k] * v.detach()))
            acc["grad"].setdefault(k, []).append(norm(factors[k] * v)[1])
        acc["grad_pose"].append(norm(pose)[1])
        acc["grad_render"].append(norm(sum(render))[1] if render else 0.0)
        total, _ = total_loss(terms, tc.weights)
        acc["grad_total"].append(norm(total)[1])
        model.zero_grad(set_to_none=True)
        total.backward()
        gn = clip_gradients(model, tc)  # only to read the norms; nothing steps
        rest = math.sqrt(max(gn["all"] ** 2 - gn.get("field", 0.0) ** 2, 0.0)) if tc.clip_per_branch else gn["all"]
        acc["clip_scale"].append(min(1.0, tc.grad_clip / rest) if tc.grad_clip > 0 else 1.0)
        model.zero_grad(set_to_none=True)
    mean = lambda v: float(np.mean(v))  # noqa: E731
    return {"loss": {k: mean(v) for k, v in acc["loss"].items()}, "grad": {k: mean(v) for k, v in acc["grad"].items()},
            **{k: mean(acc[k]) for k in ("grad_pose", "grad_render", "grad_total", "clip_scale")}}  # fmt: skip


def clip_effect(model: LEGAU, data: TrainData, tc: TrainConfig, steps: int = 20) -> dict:
    """What gradient clipping does to AdamW's steps: `steps` optimiser steps from `model`'s weights (a fresh AdamW
    each time, lr tc.lr held constant, the batches of steps 0..steps-1 of tc.seed) in four runs:

    - "clipped": as training clips (train.clip_gradients with tc's grad_clip and clip_per_branch);
    - "raw": no clipping;
    - "steady": no clipping, every gradient times the clipped run's mean factor min(1, grad_clip / norm) (per
      branch when tc clips per branch): a factor that does not vary;
    - "other_batches": no clipping, the batches of seed tc.seed + 1 (the yardstick: how different two runs are).

    Returns {"factor_mean", "factor_std", "factor_min", "factor_max"} of the clipped run's factor (the rest's, when
    per branch) and, for each run against "raw", the relative difference |d - d_raw| / |d_raw| and the cosine of
    the total weight change d, and "length": |d_clipped| / |d_raw|. Under Adam a constant factor cancels (up to
    eps and weight decay), so "steady" stays close to "raw"; clipping matters only through how its factor varies.
    """
    import copy

    start = copy.deepcopy(model.state_dict())

    def run(grad_clip: float, factors=None, seed: int = tc.seed):
        model.load_state_dict(start)
        model.train()
        t = replace(tc, grad_clip=grad_clip, seed=seed, warmup=0, steps=10**9, min_lr_ratio=1.0)
        opt = make_optimizer(model, t)
        field_ids = {id(p) for p in _params_of(model, FIELD_MODULES)}
        scale = lambda f: lambda g: g * f  # noqa: E731 (one hook per parameter, its branch's factor)
        hooks = [p.register_hook(scale(factors[id(p) in field_ids])) for p in model.parameters()
                 if p.requires_grad] if factors else []  # fmt: skip
        norms = []
        for step in range(steps):
            r = train_step(model, opt, data, step, t)
            norms.append((r["grad_norm"], r.get("grad_norm_field")))
        for h in hooks:
            h.remove()
        delta = torch.cat([(p.detach() - start[k]).flatten().double() for k, p in model.state_dict().items()
                           if p.dtype.is_floating_point])  # fmt: skip
        return delta, norms

    clipped, norms = run(tc.grad_clip)
    split = tc.clip_per_branch and norms[0][1] is not None
    rest = np.array([math.sqrt(max(a**2 - (f or 0.0) ** 2, 0.0)) if split else a for a, f in norms])
    f_rest = np.minimum(1.0, tc.grad_clip / rest)
    f_field = np.minimum(1.0, tc.grad_clip / np.array([f for _, f in norms])) if split else f_rest
    raw, _ = run(0.0)
    steady, _ = run(0.0, {False: float(f_rest.mean()), True: float(f_field.mean())})
    other, _ = run(0.0, seed=tc.seed + 1)
    out = {"factor_mean": float(f_rest.mean()), "factor_std": float(f_rest.std()), "factor_min": float(f_rest.min()),
           "factor_max": float(f_rest.max()), "length": float(clipped.norm() / raw.norm())}  # fmt: skip
    for name, d in (("clipped", clipped), ("steady", steady), ("other_batches", other)):
        out[name] = {"rel_diff": float((d - raw).norm() / raw.norm()), "cosine": float(d @ raw / d.norm() / raw.norm())}
    model.load_state_dict(start)
    return out


def format_grad_shares(r: dict) -> str:
    """The table `bench-train --grad-shares` prints: per term its weighted loss and trunk-gradient norm, with shares."""
    lt, gt = sum(r["loss"].values()), sum(r["grad"].values())
    lines = [f"{'term':<10}{'weighted loss':>14}{'share':>8}{'trunk grad norm':>17}{'share':>8}"]
    for k in r["loss"]:
        lines.append(f"{k:<10}{r['loss'][k]:>14.4f}{100 * r['loss'][k] / lt:>7.1f}%{r['grad'][k]:>17.4f}"
                     f"{100 * r['grad'][k] / gt:>7.1f}%")  # fmt: skip
    lines.append(f"{'total':<10}{lt:>14.4f}{'':>8}{r['grad_total']:>17.4f}")
    ratio = r["grad_render"] / max(r["grad_pose"], 1e-12)
    lines.append(f"trunk gradient norm: NOCS + pose terms {r['grad_pose']:.4f}, field terms (rendered and 3D) {r['grad_render']:.4f} "
                 f"(ratio {ratio:.2f}); the clipping scales the trunk's gradient by {r['clip_scale']:.3f} on average "
                 "(under Adam not its step: --clip-effect)")  # fmt: skip
    trunk = ", ".join(SHARED_TRUNK)
    lines.append(f"(shares of the gradient: each term's norm over the sum of the terms' norms; the trunk: {trunk})")
    return "\n".join(lines)


def bench_main(argv=None) -> int:
    """`python -m legau_min bench-train`: median time of a whole training step and its phases, or (--grad-shares)
    each loss term's share of the loss and of the gradient in the shared trunk."""
    d = TrainConfig()
    ap = ArgumentParser(prog="python -m legau_min bench-train", description=bench_main.__doc__)
    _add_train_args(ap, d, bench=True)
    ap.add_argument("--repeats", type=int, default=7, help="timed steps, after 2 warm-up steps (default %(default)s)")
    ap.add_argument("--grad-shares", action="store_true",
                    help="print each term's share of the loss and of the trunk's gradient norm (over --repeats batches)")  # fmt: skip
    ap.add_argument("--clip-effect", action="store_true",
                    help="compare --repeats AdamW steps clipped, unclipped and with a steady factor (train.clip_effect)")  # fmt: skip
    ap.add_argument("--checkpoint", default=None, help="start from this model's weights (e.g. the shipped one)")
    ap.add_argument("--compare", default=None, metavar="CHECKPOINT",
                    help="also time this checkpoint's steps, alternating with --checkpoint's step by step, and print "
                         "the ratio of the medians (both under the same load)")  # fmt: skip
    a = ap.parse_args(argv)
    from .devices import describe, peak_memory_bytes, reset_peak_memory, resolve_device, timer
    from .encoder import load_feature_pca, load_image_encoder

    check_int(a.repeats, "--repeats", 1)
    tc = _tc_from_args(a, out="/dev/null", progress=False)
    device = resolve_device(tc.device)
    check_backend(tc.splat_backend, device)
    torch.set_num_threads(tc.threads)
    encoder, pca = load_image_encoder(tc.encoder), load_feature_pca(tc.encoder)
    data = TrainData(tc.data, "train", encoder, pca, cache=False)
    torch.manual_seed(tc.seed)
    if a.checkpoint:
        model = load_checkpoint(a.checkpoint)[0].train()
    else:
        model = build_model(tc.model_config(feature_dim=pca.out_dim), image_encoder=encoder).train()
    model = model.to(device)
    opt = make_optimizer(model, tc)
    what = "the paper's loss weights, one global clip" if a.paper_weights else "the training loss balance"
    print(f"bench-train: preset {tc.config}, batch {tc.batch_size}, {tc.render_objects} samples x "
          f"{tc.render_views} views splatted at {data.targets.shape[-1]} px, K = {model.cfg.n_gaussians} Gaussians, "
          f"{model.num_params() / 1e6:.3f} M parameters, torch threads {tc.threads}, "
          f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; {what}"
          + (f"; weights of {a.checkpoint}" if a.checkpoint else "; fresh initialisation")
          + f"; device {describe(device)}, splat backend {tc.splat_backend}")  # fmt: skip
    if a.grad_shares:
        print(format_grad_shares(grad_shares(model, data, tc, range(a.repeats))))
        return 0
    if a.clip_effect:
        r = clip_effect(model, data, tc, a.repeats)
        print(
            f"clip factor min(1, {tc.grad_clip} / norm) over {a.repeats} steps: mean {r['factor_mean']:.3f}, "
            f"std {r['factor_std']:.3f}, range {r['factor_min']:.3f}-{r['factor_max']:.3f}"
        )
        for name, what in (("clipped", "clipped"), ("steady", f"a steady factor {r['factor_mean']:.3f}"),
                           ("other_batches", "unclipped, other batches (the yardstick)")):  # fmt: skip
            x = r[name]
            print(
                f"  weight change, {what:<42} vs unclipped: relative difference {x['rel_diff']:.3f}, "
                f"cosine {x['cosine']:.3f}"
            )
        print(f"  length of the clipped run's weight change / the unclipped one's: {r['length']:.3f}")
        return 0
    if a.compare:
        other = load_checkpoint(a.compare)[0].train().to(device)
        pairs = [(model, opt, []), (other, make_optimizer(other, tc), [])]
        for i in range(a.repeats + 2):  # A, B, A, B, ...: a change of load hits both alike
            for m, o, times in pairs:
                t0 = timer(device)
                train_step(m, o, data, i, tc)
                if i >= 2:
                    times.append(timer(device) - t0)
        (ta, tb) = (float(np.median(p[2])) for p in pairs)
        print(f"{a.checkpoint or 'fresh'}: median {1e3 * ta:.1f} ms; {a.compare}: median {1e3 * tb:.1f} ms; ratio {ta / tb:.2f} "
              f"(steps alternating, {a.repeats} each)")  # fmt: skip
        return 0
    totals, phases = [], []
    for i in range(a.repeats + 2):
        t = {}
        if i == 2:
            reset_peak_memory(device)  # the peak of the timed steps (the warm-up's allocations are cached)
        t0 = timer(device)
        train_step(model, opt, data, i, tc, timings=t)
        if i >= 2:
            totals.append(timer(device) - t0)
            phases.append(t)
    med = float(np.median(totals))
    print(f"whole step: median {med:.3f} s (min {min(totals):.3f}, max {max(totals):.3f}) over {a.repeats} steps")
    peak = peak_memory_bytes(device)
    if peak is not None:
        print(f"peak GPU memory: {peak / 2**30:.2f} GiB (torch.cuda.max_memory_allocated over the timed steps)")
        print("(phases not shown: CUDA runs asynchronously, so per-phase wall times would not add up)")
        return 0
    for k in ("data", "forward", "render", "backward", "optimizer"):
        v = float(np.median([p[k] for p in phases]))
        print(f"  {k:<10} {v:.3f} s  ({100 * v / med:.0f} %)")
    print("(data = batch decoding + cached features; forward = model; render = splats + rendered losses; "
          "backward = all gradients, the splatter's included)")  # fmt: skip
    return 0
