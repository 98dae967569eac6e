"""Test-time refinement through the field: render the predicted Gaussians at the predicted pose, compare with
the observed crop, and move the pose so that they agree (render and compare).

The paper uses its Gaussians only as a training signal. Here the network's own canonical Gaussians of this
very crop are placed in the crop's camera by the predicted pose and size,

    x_cam = Exp(w) R0 (d e^s x) + t0 + d0 dt,        d = |size| (the box diagonal; canonical units are diagonals)

and the update (w, dt, s) (a rotation tangent vector about the object's centre in camera axes, a translation
in units of the first diagonal d0, a log scale) is optimised with Adam for N steps so that the splatted
silhouette matches the observed mask (and, when their weights are set, the splatted depth the observed depth
and the splatted features the frozen encoder's). Only inputs the model already has are read (depth, mask, K):
no ground truth. The defaults (silhouette only, steps of 0.003) were chosen on the val split: the field's surface
sits a few hundredths of a diagonal off the object's, so depth pulled the translation away, and larger steps
fitted the field's own errors (data_samples/results/refinement.md).

Robustness, each a choice written down:
- occluded pixels are ignored: outside the visible mask, an observed depth more than `occlusion_margin`
  diagonals in front of the rendered surface is an occluder hiding the object, so the render may cover it;
- the depth residual is robust (Cauchy, scale `depth_scale` diagonals) and counted only where the crop's
  2 x 2 block is wholly inside the mask with a measurement, and the render is opaque (alpha > 0.5);
- the update is bounded (tanh) to `max_rot_deg`, `max_trans` and `max_log_scale`;
- the best iterate by the loss is kept, the start included: when the fit only gets worse, the pose is
  returned unchanged (`improved` False).

Speed: Gaussians below `opacity_min` are pruned and the comparison runs at `resolution` px (the 64 px crop
2 x 2 pooled by default). Adam acts on each entry alone, so the crops of a batch are refined together in one
batched render with exactly the result of refining them one by one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from .errors import BadInput


@dataclass
class RefineConfig:
    steps: int = 10  # Adam steps (0 = no refinement)
    resolution: int = 32  # render and compare at this side in pixels (the crop is average-pooled to it)
    opacity_min: float = 0.05  # Gaussians below this opacity are pruned before rendering
    lr_rot: float = 0.003  # Adam step of the rotation tangent vector, radians (about 0.17 deg per step)
    lr_trans: float = 0.003  # Adam step of the translation, object diagonals
    lr_scale: float = 0.003  # Adam step of the log scale
    max_rot_deg: float = 15.0  # bound of the rotation update per axis (tanh)
    max_trans: float = 0.25  # bound of the translation update per axis, object diagonals (tanh)
    max_log_scale: float = 0.2  # bound of the log-scale update (tanh): the size moves by at most 22 %
    w_mask: float = 1.0  # weight of the balanced silhouette term
    w_depth: float = (
        0.0  # weight of the robust depth term (off: the field's surface is biased, data_samples/results/refinement.md)
    )
    depth_scale: float = 0.02  # Cauchy scale of the depth residual, object diagonals
    occlusion_margin: float = 0.02  # observed depth this far (diagonals) in front of the render = an occluder
    w_feature: float = 0.0  # weight of the semantic-feature term (1 - cosine against the frozen encoder's PCA)
    relative_depth: bool = True  # compare depth up to a per-crop offset (the field's surface is offset)


def so3_exp(w: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) of tangent vectors w (..., 3) (axis times angle, radians): Rodrigues,
    R = I + sin(a)/a [w]x + (1 - cos(a))/a^2 [w]x^2, with the series near a = 0 so the gradient stays finite."""
    a2 = (w * w).sum(-1, keepdim=True)[..., None]  # (..., 1, 1)
    a = torch.sqrt(a2.clamp_min(1e-12))
    small = a2 < 1e-8
    s = torch.where(small, 1 - a2 / 6, torch.sin(a) / a)
    c = torch.where(small, 0.5 - a2 / 24, (1 - torch.cos(a)) / a2.clamp_min(1e-12))
    z = torch.zeros_like(w[..., 0])
    k = torch.stack([z, -w[..., 2], w[..., 1], w[..., 2], z, -w[..., 0], -w[..., 1], w[..., 0], z], -1)
    k = k.reshape(*w.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand_as(k)
    return eye + s * k + c * (k @ k)


def _pool_observation(batch, res: int) -> dict:
    """The observed mask and depth at `res` px: mask (B, res, res) in [0, 1] (the fraction of each block inside
    the mask), depth (B, res, res) metres (the mean of the block's measurements, 0 without), full (B, res, res)
    bool (the block is wholly in the mask and wholly measured)."""
    f = batch.mask.shape[-1] // res
    m = batch.mask.float()
    valid = (batch.depth > 0).float()
    mask = F.avg_pool2d(m, f)[:, 0]
    n = F.avg_pool2d(valid, f)[:, 0]
    depth = torch.where(n > 0, F.avg_pool2d(batch.depth * valid, f)[:, 0] / n.clamp_min(1e-12), 0.0)
    full = (mask > 0.999) & (n > 0.999)
    return {"mask": mask, "depth": depth, "full": full}


def _pruned_gaussians(out, opacity_min: float) -> tuple:
    """The opaque Gaussians of every sample: (B, k, ...) tensors with k the largest count kept by any sample
    (the others' extra slots get opacity 0 and add nothing)."""
    o = out.opacities.detach()
    k = max(1, int((o >= opacity_min).sum(1).max()))
    idx = o.topk(k, dim=1).indices  # (B, k)

    def take(x):
        return torch.gather(x.detach(), 1, idx[..., None].expand(-1, -1, x.shape[-1]))

    op = torch.gather(o, 1, idx)
    op = torch.where(op >= opacity_min, op, torch.zeros_like(op))
    return take(out.means), take(out.quats), take(out.scales), op


def refine_pose(out, batch, R0, t0, size0, rc: RefineConfig | None = None, feature_target=None,
                trace: bool = False) -> dict:  # fmt: skip
    """Refine poses of a batch by render and compare through its predicted field.

    out: the model's LEGAUOutput for `batch` (needs its Gaussians); R0 (B, 3, 3), t0 (B, 3), size0 (B, 3) the
    starting pose (metres). feature_target (B, C_f, res, res): the frozen encoder's PCA features of the crop
    (needed when rc.w_feature > 0: `encoder.feature_targets(encoder, pca, batch.rgb, (res, res))`). Returns {"R", "t", "size"} (float32 tensors of the best iterate), "loss" (steps + 1,
    B) the loss of every iterate (row 0: the start), "improved" (B,) bool (the returned pose is not the start),
    and with trace=True "trace": the (R, t, size) of every iterate (a list of steps + 1 triples).
    """
    from .splat import rasterize

    rc = rc or RefineConfig()
    if out.means is None:
        raise BadInput("--refine needs a model with a field (Gaussians to render); this one has use_field=False")
    H = batch.mask.shape[-1]
    res = rc.resolution if H % rc.resolution == 0 and rc.resolution <= H else H  # a crop it does not divide: full
    obs = _pool_observation(batch, res)
    B = batch.mask.shape[0]
    f = res / H
    K = batch.K.float().clone()
    K[:, :2] *= f  # continuous pixel coordinates (centres at i + 0.5) scale exactly
    means, quats, scales, ops = (x.float() for x in _pruned_gaussians(out, rc.opacity_min))
    R0, t0, size0 = (torch.as_tensor(x, dtype=torch.float32) for x in (R0, t0, size0))
    d0 = size0.norm(dim=-1)  # (B,)
    colors = torch.ones_like(ops[..., None])
    use_feat = rc.w_feature > 0
    if use_feat:
        if out.features is None or feature_target is None:
            raise BadInput("refine: w_feature > 0 needs a model with semantic features and the crop's feature target")
        o = out.opacities.detach()
        idx = o.topk(means.shape[1], dim=1).indices
        colors = torch.gather(out.features.detach().float(), 1, idx[..., None].expand(-1, -1, out.features.shape[-1]))
    bounds = torch.tensor([math.radians(rc.max_rot_deg)] * 3 + [rc.max_trans] * 3 + [rc.max_log_scale], dtype=R0.dtype)
    lrs = [rc.lr_rot, rc.lr_trans, rc.lr_scale]
    p = torch.zeros(B, 7, dtype=torch.float32, requires_grad=True)
    opt = torch.optim.Adam([p], lr=1.0)  # per-entry steps: the gradient is scaled by lr_* below instead
    step_scale = torch.tensor([lrs[0]] * 3 + [lrs[1]] * 3 + [lrs[2]], dtype=R0.dtype)
    margin = rc.occlusion_margin * d0[:, None, None]

    def pose(q):
        u = bounds * torch.tanh(q * step_scale / bounds)  # the bounded update (B, 7)
        R = so3_exp(u[:, :3]) @ R0
        t = t0 + d0[:, None] * u[:, 3:6]
        s = torch.exp(u[:, 6])
        return R, t, s

    def loss_of(q):
        R, t, s = pose(q)
        d = d0 * s
        viewmat = torch.zeros(B, 4, 4, dtype=R.dtype)
        viewmat[:, :3, :3], viewmat[:, :3, 3], viewmat[:, 3, 3] = R, t, 1.0
        r = rasterize(means * d[:, None, None], quats, scales * d[:, None, None], ops, colors, viewmat, K, res, res)
        alpha, depth = r.alpha, r.depth
        feat_term = 0.0
        if use_feat:
            fsel = obs["full"] & (alpha.detach() > 0.5)
            cos = F.cosine_similarity(r.color.permute(0, 3, 1, 2), feature_target, dim=1, eps=1e-8)
            feat_term = ((1 - cos) * fsel).sum((1, 2)) / fsel.sum((1, 2)).clamp_min(1)
        occluded = (obs["mask"] == 0) & (obs["depth"] > 0) & (obs["depth"] < depth.detach() - margin)
        err = (alpha - obs["mask"]).abs()
        pos, neg = obs["mask"] > 0, (obs["mask"] == 0) & ~occluded
        sil = 0.5 * ((err * pos).sum((1, 2)) / pos.sum((1, 2)).clamp_min(1) +
                     (err * neg).sum((1, 2)) / neg.sum((1, 2)).clamp_min(1))  # fmt: skip
        sel = obs["full"] & (alpha.detach() > 0.5)
        z = depth - obs["depth"]
        if rc.relative_depth:
            z = z - (z * sel).sum((1, 2), keepdim=True) / sel.sum((1, 2), keepdim=True).clamp_min(1)
        z = z / (rc.depth_scale * d[:, None, None])
        dep = (torch.log1p(z * z) * sel).sum((1, 2)) / sel.sum((1, 2)).clamp_min(1)
        return rc.w_mask * sil + rc.w_depth * dep + rc.w_feature * feat_term  # (B,)

    with torch.enable_grad():
        best_loss = torch.full((B,), float("inf"), dtype=torch.float32)
        best_p = torch.zeros(B, 7, dtype=torch.float32)
        history, poses = [], []
        for i in range(rc.steps + 1):
            if trace:
                with torch.no_grad():
                    R_i, t_i, s_i = pose(p)
                    poses.append((R_i.float(), t_i.float(), (size0 * s_i[:, None]).float()))
            with torch.set_grad_enabled(i < rc.steps):
                loss = loss_of(p)
            lv = loss.detach()
            history.append(lv)
            better = lv < best_loss
            best_loss = torch.where(better, lv, best_loss)
            best_p = torch.where(better[:, None], p.detach(), best_p)
            if i == rc.steps:
                break
            opt.zero_grad()
            loss.sum().backward()
            opt.step()
    R, t, s = pose(best_p)
    res = {"R": R.float(), "t": t.float(), "size": (size0 * s[:, None]).float(), "loss": torch.stack(history),
           "improved": (best_p != 0).any(1)}  # fmt: skip
    if trace:
        res["trace"] = poses
    return res


# --------------------------------------------------------------------------------------------------
# The recommended refinement: chosen on val (`tune-refine`), recorded in the checkpoint, used by `--refine auto`
# --------------------------------------------------------------------------------------------------

NO_FIELD = "--refine needs a model with a field (Gaussians to render); {what} has none"
RECORD_KEY = "refine"
"""The checkpoint key of the recommended refinement: {"config": RefineConfig fields (steps 0: refinement did
not help on val), "chosen_on", "rule", "candidates": {name: val metrics}}. `load_checkpoint` puts it on the
model as `model.recommended_refine`."""


def refine_arg(text) -> int | str:
    """--refine's value: "auto" (the checkpoint's recommendation) or an integer N >= 0; a clear error otherwise."""
    t = str(text).strip().lower()
    if t == "auto":
        return "auto"
    try:
        n = int(t)
    except ValueError:
        n = -1
    if n < 0:
        raise BadInput(
            f"--refine takes 'auto' (the checkpoint's recommended refinement) or an integer N >= 0, got {text!r}"
        )
    return n


def resolve_refine(value, model, what: str = "this model") -> RefineConfig | int:
    """What to refine with: 0 (none), RefineConfig(steps=N) for an integer N, or for "auto" the RefineConfig the
    checkpoint records (`tune-refine`). A model without a field refuses any N > 0 and "auto" with one message;
    "auto" on a checkpoint that records nothing names the command that records it."""
    if isinstance(value, RefineConfig):
        value = value if value.steps else 0
    if value == "auto":
        if not model.cfg.use_field:
            raise BadInput(NO_FIELD.format(what=what))
        rec = getattr(model, "recommended_refine", None)
        if not rec:
            raise BadInput(f"{what} records no recommended refinement: choose one on val with `python -m legau_min "
                           "tune-refine --checkpoint FILE --data DIR --write`, or give --refine N")  # fmt: skip
        rc = RefineConfig(**rec["config"])
        return rc if rc.steps else 0
    if value and not model.cfg.use_field:
        raise BadInput(NO_FIELD.format(what=what))
    if isinstance(value, RefineConfig):
        return value
    return RefineConfig(steps=int(value)) if value else 0


KINDS = {  # what tune-refine tries: RefineConfig overrides (the steps are --steps)
    "silhouette": {},
    "silhouette, rotation only": {"lr_trans": 0.0, "lr_scale": 0.0},
    "silhouette + depth, rotation only": {"w_depth": 0.3, "lr_trans": 0.0, "lr_scale": 0.0},
    "silhouette + depth, rotation and translation": {"w_depth": 0.3, "relative_depth": False, "lr_scale": 0.0},
    "silhouette + depth, rotation, translation and size": {"w_depth": 0.3, "relative_depth": False},
}


def choose(results: dict) -> str:
    """The rule `tune-refine` applies: among the candidates whose IoU75 is not below the unrefined pose's
    ("none"), the one with the highest 5deg2cm, ties to fewer steps; "none" unless one beats it on 5deg2cm.
    results: {name: {"5deg2cm", "IoU75", "steps"}}."""
    base = results["none"]
    ok = [
        n for n, r in results.items() if n != "none" and r["IoU75"] >= base["IoU75"] and r["5deg2cm"] > base["5deg2cm"]
    ]
    return max(ok, key=lambda n: (results[n]["5deg2cm"], -results[n]["steps"])) if ok else "none"


__all__ = ["RefineConfig", "choose", "refine_arg", "refine_pose", "resolve_refine", "so3_exp"]
