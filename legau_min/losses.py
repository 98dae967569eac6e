"""The training losses of LEGAU (paper, sec. 3.8 "Training Objectives", eqs. 9-13), batched, differentiable.

In reading order:
- `nocs_loss`: Smooth-L1 on NOCS, symmetry-aware (the best rotation about y has a closed form), and
  `nocs_error`, the per-point L1 of the same residual.
- `rotation_loss` (L1 on the raw 6D output, the paper's) or `rotation_angle_loss` (the decoded rotation's geodesic
  angle), `translation_loss`, `size_loss` (L1, metres over one fixed length or over each object's diagonal),
  and `pose_losses`; `confidence_loss`, the Laplace NLL that trains the NOCS confidences.
- `ssim`: a torch SSIM equal to scikit-image's Wang et al. (2004) settings; `rgb_losses`: L1 + (1 - SSIM).
- `depth_loss`: masked L1 on rendered depth, canonical units; `silhouette_loss`: L1 of alpha against the mask.
- `feature_loss`: 1 - cosine between rendered and target features on the ground-truth mask, and
  `features_geometry`, the one place where the feature loss's gradient policy is applied.
- `LossWeights` and `total_loss`: the weights (the balanced ones training uses, and `LossWeights.paper()`)
  and their weighted sum.

The losses take tensors, not a model output object: the trainer (which also runs the splatter) calls them.
References: NOCS (Wang et al. 2019) for the Smooth-L1 NOCS loss and its symmetry handling, Zhou et al. 2019
for the 6D rotation, GPV-Pose / AG-Pose for supervising only the y column of y-symmetric objects, Wang et
al. 2004 and scikit-image for SSIM, Feature 3DGS for the feature loss.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from .distributed import mean_denominator
from .geometry import matrix_to_rotation_6d

LOSS_SYMMETRIES = ("none", "y-cone")
"""Symmetry labels the losses understand (the labels a `Batch` carries; see data.py)."""
ROTATION_FORMS = ("6d", "angle")
"""What the rotation loss compares: the raw 6D output (`rotation_loss`) or the decoded rotation's angle
(`rotation_angle_loss`)."""


def _check_sym(sym: list[str], batch: int) -> torch.Tensor:
    """(B,) bool: which samples are `y-cone`; a clear error for a wrong length or an unknown label."""
    if isinstance(sym, str) or len(sym) != batch:
        raise ValueError(f"sym must be a list of {batch} labels (one per sample), got {sym!r}")
    bad = sorted({s for s in sym if s not in LOSS_SYMMETRIES})
    if bad:
        raise ValueError(f"the losses support the symmetry labels {LOSS_SYMMETRIES}, got {bad}")
    return torch.tensor([s == "y-cone" for s in sym], dtype=torch.bool)


def _masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of x over the True entries of mask (broadcast to x); 0 (zero gradient) if there are none.
    Under DDP the count is summed over the ranks (distributed.mean_denominator), so N ranks give one big batch's mean."""
    m = mask.to(x.dtype).expand_as(x)
    return (x * m).sum() / mean_denominator(m.sum())


# --- NOCS ------------------------------------------------------------------------------------------


def best_y_angle(pred_nocs: torch.Tensor, gt_nocs: torch.Tensor, mask: torch.Tensor | None = None):
    """The angle theta (B,) about the canonical y axis that best aligns the ground truth to the prediction.

    pred_nocs, gt_nocs: (B, N, 3) NOCS in [0, 1];  mask: (B, N) bool of valid points, or None for all.
    Minimises sum_i |p_i - R_y(theta) g_i|^2 over the centred NOCS p = pred - 0.5, g = gt - 0.5 (the y axis
    of a y-symmetric object passes through the bounding-box centre, NOCS 0.5). With
    R_y(theta) g = (c gx + s gz, gy, -s gx + c gz), the objective is const - 2 (c A + s B) with
        A = sum_i (px gx + pz gz),   B = sum_i (px gz - pz gx),
    so theta = atan2(B, A): exact, where a search over k angles leaves up to 180/k degrees of error.
    The angle is a choice of target, so no gradient flows through it.
    """
    with torch.no_grad():
        p = pred_nocs - 0.5
        g = gt_nocs - 0.5
        w = torch.ones_like(p[..., 0]) if mask is None else mask.to(p.dtype)
        A = (w * (p[..., 0] * g[..., 0] + p[..., 2] * g[..., 2])).sum(-1)
        B = (w * (p[..., 0] * g[..., 2] - p[..., 2] * g[..., 0])).sum(-1)
        return torch.atan2(B, A)


def rotate_nocs_y(nocs: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
    """Rotate NOCS (B, N, 3) about the canonical y axis (through NOCS 0.5) by theta (B,) radians."""
    c, s = torch.cos(theta)[:, None], torch.sin(theta)[:, None]
    x, y, z = (nocs[..., i] - 0.5 for i in range(3))
    return torch.stack([c * x + s * z, y, -s * x + c * z], -1) + 0.5


def symmetric_target(pred_nocs: torch.Tensor, gt_nocs: torch.Tensor, cone: torch.Tensor, mask=None) -> torch.Tensor:
    """The NOCS target (B, N, 3) a prediction is scored against: the ground truth, turned about y by
    `best_y_angle` for the samples whose `cone` (B,) bool is set (y-symmetric: every such turn is correct)."""
    if not cone.any():
        return gt_nocs
    theta = best_y_angle(pred_nocs, gt_nocs, mask)
    return torch.where(cone[:, None, None], rotate_nocs_y(gt_nocs, theta), gt_nocs)


def nocs_error(pred_nocs: torch.Tensor, gt_nocs: torch.Tensor, cone: torch.Tensor, mask=None) -> torch.Tensor:
    """Per-point symmetry-aware L1 NOCS error (B, N): mean |pred - target| over the 3 coordinates, with
    `symmetric_target`'s target. What the image encoder's pretraining and its linear probe score; the NOCS
    head's loss (`nocs_loss`) is the Smooth-L1 of the same residual."""
    return (pred_nocs - symmetric_target(pred_nocs, gt_nocs, cone, mask)).abs().mean(-1)


def nocs_loss(
    pred_nocs: torch.Tensor,
    gt_nocs: torch.Tensor,
    sym: list[str],
    mask: torch.Tensor | None = None,
    beta: float = 0.1,
) -> torch.Tensor:
    """Smooth-L1 NOCS loss, symmetry-aware: a scalar.

    Paper, sec. 3.8, eq. 9: L_nocs = SmoothL1(X_hat, X*). Differences: for y-symmetric samples X* is first turned
    about y to match the prediction (the paper does not say how it treats symmetry), and beta = 0.1.

    Supervises the NOCS head: every observed point's coordinate in the canonical frame, which is what the
    NOCS + Umeyama pose baseline and the local tokens' geometry rest on.
    pred_nocs, gt_nocs: (B, N, 3) in [0, 1];  sym: B labels ("none" or "y-cone");  mask: (B, N) bool.
    For a `y-cone` sample every rotation of the ground truth about y is equally correct, so the target is
    the ground truth rotated by `best_y_angle` (closed form). beta = 0.1 is NOCS's threshold (quadratic
    below 0.1 NOCS units, linear above): with PyTorch's default beta = 1 the loss would be quadratic over
    the whole unit cube, i.e. plain L2. Mean over valid points and the 3 coordinates.
    """
    if pred_nocs.shape != gt_nocs.shape or pred_nocs.ndim != 3 or pred_nocs.shape[-1] != 3:
        raise ValueError(
            f"pred_nocs and gt_nocs must both be (B, N, 3), got {tuple(pred_nocs.shape)} and {tuple(gt_nocs.shape)}"
        )
    cone = _check_sym(sym, pred_nocs.shape[0]).to(pred_nocs.device)
    target = symmetric_target(pred_nocs, gt_nocs, cone, mask)
    err = F.smooth_l1_loss(pred_nocs, target, reduction="none", beta=beta)
    if mask is None:
        return err.mean()
    return _masked_mean(err, mask[..., None])


# --- pose ------------------------------------------------------------------------------------------


def rotation_loss(pred_rot: torch.Tensor, gt_R: torch.Tensor, sym: list[str]) -> torch.Tensor:
    """L1 on the 6D rotation: a scalar (the paper's form, eq. 10; `LossWeights.rotation_form = "6d"`).

    pred_rot: (B, 6) the network's 6D output [x column, y column] (or (B, 3, 3) matrices, whose 6D is taken);
    gt_R: (B, 3, 3);  sym: B labels. Supervises the rotation head. For a `y-cone` sample only the y column
    (the last 3 entries) is compared: its x column is arbitrary, and the y-first 6D decoding (README, "Conventions")
    makes the y column the symmetry axis exactly. Each sample's loss is the mean over the entries it
    supervises (6 or 3), so both kinds weigh the same; then the mean over the batch.
    On the raw output it also penalises what decoding discards: the vectors' norms and the part of the first
    vector along the second. `rotation_angle_loss` scores the decoded rotation instead.
    """
    if pred_rot.shape[-2:] == (3, 3):
        pred_rot = matrix_to_rotation_6d(pred_rot)
    if pred_rot.ndim != 2 or pred_rot.shape[-1] != 6 or gt_R.shape != (pred_rot.shape[0], 3, 3):
        raise ValueError(
            f"pred_rot must be (B, 6) or (B, 3, 3) and gt_R (B, 3, 3), got {tuple(pred_rot.shape)} and "
            f"{tuple(gt_R.shape)}"
        )
    cone = _check_sym(sym, pred_rot.shape[0]).to(pred_rot.device)
    err = (pred_rot - matrix_to_rotation_6d(gt_R)).abs()  # (B, 6)
    full = err.mean(-1)
    y_only = err[:, 3:].mean(-1)
    return torch.where(cone, y_only, full).mean()


def _angle(sin: torch.Tensor, cos: torch.Tensor) -> torch.Tensor:
    """atan2 of a non-negative sine and a cosine: an angle in [0, pi] whose gradient stays finite at 0 and pi,
    where arccos of the cosine alone has an infinite derivative."""
    return torch.atan2(sin, cos)


def rotation_angle_loss(pred_R: torch.Tensor, gt_R: torch.Tensor, sym: list[str], eps: float = 1e-12) -> torch.Tensor:
    """The geodesic angle between the decoded and the true rotation, in radians: a scalar (the mean over B).

    pred_R: (B, 3, 3) the decoded rotation (LEGAUOutput.rotation, y-first), gt_R: (B, 3, 3), sym: B labels.
    `none`: the angle of pred_R^T gt_R, atan2(|vee(M - M^T)| / 2, (tr M - 1) / 2), the error the metric counts.
    `y-cone`: the angle between the two y columns alone (the symmetry axis; a turn about it is no error),
    atan2(|y_p x y_g|, y_p . y_g). Both are what `metrics.rotation_error_deg` reports, in radians, and neither
    sees the raw 6D vectors' norms or the part of the first vector that decoding discards
    (`LossWeights.rotation_form = "angle"`). eps keeps the sine's square root differentiable at an exact 0.
    """
    if pred_R.shape[-2:] != (3, 3) or pred_R.ndim != 3 or gt_R.shape != pred_R.shape:
        raise ValueError(f"pred_R and gt_R must both be (B, 3, 3), got {tuple(pred_R.shape)} and {tuple(gt_R.shape)}")
    cone = _check_sym(sym, pred_R.shape[0]).to(pred_R.device)
    M = pred_R.transpose(-1, -2) @ gt_R  # (B, 3, 3)
    skew = torch.stack([M[:, 2, 1] - M[:, 1, 2], M[:, 0, 2] - M[:, 2, 0], M[:, 1, 0] - M[:, 0, 1]], -1)
    full = _angle(0.5 * torch.sqrt((skew * skew).sum(-1) + eps), 0.5 * (M.diagonal(0, -2, -1).sum(-1) - 1.0))
    yp, yg = pred_R[:, :, 1], gt_R[:, :, 1]
    c = torch.linalg.cross(yp, yg, dim=-1)
    y_only = _angle(torch.sqrt((c * c).sum(-1) + eps), (yp * yg).sum(-1))
    return torch.where(cone, y_only, full).mean()


def _per_object(x: torch.Tensor, scale) -> torch.Tensor:
    """x (B, 3) in metres; scale: None (metres), a float (one length for every object, metres) or (B,) metres
    per sample (each object's diagonal: canonical units)."""
    if scale is None:
        return x
    if np.ndim(scale) == 0:  # one length (a Python or numpy number, or a 0-d tensor)
        scale = float(scale)
        if not scale > 0:
            raise ValueError(f"a pose length must be > 0 metres, got {scale}")
        return x / scale
    return x / scale[:, None]


def translation_loss(pred_t: torch.Tensor, gt_t: torch.Tensor, scale=None) -> torch.Tensor:
    """L1 on translation (B, 3): mean over entries. Supervises the translation head.

    scale: how a metre is counted. None: metres, as the paper writes it. A float L (metres): metres / L, the same
    for every object, so a centimetre costs the same on a mug as on a laptop, as the 2 cm and 5 cm of the metrics
    count it (`LossWeights.pose_length`, e.g. 0.2 m: screened and left off, data_samples/results/front_pose.md).
    A (B,) tensor of each object's bounding-box diagonal: canonical units (metres / diagonal), which weighs a
    centimetre on a 0.44 m laptop at a third of one on a 0.15 m mug: what training uses (`pose_length=None`).
    """
    if pred_t.shape != gt_t.shape:
        raise ValueError(f"pred_t and gt_t shapes differ: {tuple(pred_t.shape)} vs {tuple(gt_t.shape)}")
    return (_per_object(pred_t, scale) - _per_object(gt_t, scale)).abs().mean()


def size_loss(pred_size: torch.Tensor, gt_size: torch.Tensor, scale=None) -> torch.Tensor:
    """L1 on the bounding-box side lengths (B, 3): mean over entries; scale as in `translation_loss`."""
    if pred_size.shape != gt_size.shape:
        raise ValueError(f"pred_size and gt_size shapes differ: {tuple(pred_size.shape)} vs {tuple(gt_size.shape)}")
    return (_per_object(pred_size, scale) - _per_object(gt_size, scale)).abs().mean()


def pose_losses(pred_rot, pred_t, pred_size, gt_R, gt_t, gt_size, sym, scale=None,
                rotation_form: str = "6d") -> dict[str, torch.Tensor]:  # fmt: skip
    """The three pose terms {"rot", "trans", "size"} (scalars); L_pose is their sum (see `total_loss`).

    Paper, sec. 3.8, eq. 10: L_pose = L1(R, R*) + L1(t, t*) + L1(s, s*), R in its 6D form. Differences: only the
    y column (or axis) for y-symmetric samples, and t and s divided by a length when `scale` is given.

    pred_rot: (B, 6) raw 6D with rotation_form "6d" (`rotation_loss`), (B, 3, 3) decoded with "angle"
    (`rotation_angle_loss`). scale: None for metres, a float length in metres (the `pose_length` option) or (B,)
    object diagonals (canonical units, what training passes by default); see `translation_loss`.
    """
    if rotation_form not in ROTATION_FORMS:
        raise ValueError(f"rotation_form must be one of {ROTATION_FORMS}, got {rotation_form!r}")
    rot = rotation_loss(pred_rot, gt_R, sym) if rotation_form == "6d" else rotation_angle_loss(pred_rot, gt_R, sym)
    return {"rot": rot, "trans": translation_loss(pred_t, gt_t, scale), "size": size_loss(pred_size, gt_size, scale)}


def confidence_loss(log_b: torch.Tensor, err: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """The Laplace negative log-likelihood of each point's NOCS error under its predicted scale: a scalar.

    log_b: (B, N) the confidence head's log b (variants.NOCSConfidence); err: (B, N) the per-point symmetric L1 NOCS
    error (`nocs_error`), detached: the confidence learns how wrong the NOCS is, the NOCS does not learn to look
    confident. mean(err / b + log b) is minimised at b = err's expected value, so exp(-log b) ranks the points
    by how far their NOCS can be trusted; `geometry.weighted_pose_from_nocs` weighs them by 1 / b^2 (a Laplace
    variance is 2 b^2).
    """
    if log_b.shape != err.shape:
        raise ValueError(
            f"log_b and err must have the same (B, N) shape, got {tuple(log_b.shape)} and {tuple(err.shape)}"
        )
    nll = err.detach() * torch.exp(-log_b) + log_b
    if mask is None:
        return nll.mean()
    return _masked_mean(nll, mask)


# --- SSIM and the RGB loss -------------------------------------------------------------------------


def _gaussian_kernel1d(sigma: float, radius: int, dtype, device) -> torch.Tensor:
    """scipy.ndimage's 1D Gaussian: exp(-x^2 / (2 sigma^2)) on x = -radius..radius, normalised to sum 1."""
    x = torch.arange(-radius, radius + 1, dtype=dtype, device=device)
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    return k / k.sum()


def ssim(
    x: torch.Tensor,
    y: torch.Tensor,
    data_range: float = 1.0,
    sigma: float = 1.5,
    K1: float = 0.01,
    K2: float = 0.03,
) -> torch.Tensor:
    """Mean structural similarity of images x, y (..., C, H, W) -> (...,), differentiable.

    Equal to scikit-image's `structural_similarity(a, b, gaussian_weights=True, sigma=1.5,
    use_sample_covariance=False, data_range=1, channel_axis=-1)` on (H, W, C) arrays (Wang et al. 2004):
    - local statistics come from a Gaussian window of std sigma truncated at 3.5 sigma (skimage's `truncate`),
      radius r = int(3.5 sigma + 0.5) = 5, i.e. an 11 x 11 window;
    - population covariances (no n / (n - 1) factor); C1 = (K1 L)^2, C2 = (K2 L)^2 with L = data_range;
    - skimage filters with reflect padding and then drops a border of r pixels before averaging, so only
      the pixels whose window lies inside the image count. A "valid" convolution (no padding) computes
      exactly those pixels, and no padding mode matters;
    - the mean is per channel, then over channels.
    Images must be at least (2r + 1) pixels on each side.
    """
    if x.shape != y.shape or x.ndim < 3:
        raise ValueError(f"ssim needs two images of the same shape (..., C, H, W), got {x.shape} and {y.shape}")
    radius = int(3.5 * sigma + 0.5)
    win = 2 * radius + 1
    H, W = x.shape[-2:]
    if H < win or W < win:
        raise ValueError(f"ssim's Gaussian window is {win} x {win} (sigma {sigma}); images are {H} x {W}")
    lead = x.shape[:-2]
    k = _gaussian_kernel1d(sigma, radius, x.dtype, x.device)
    kh, kw = k.view(1, 1, win, 1), k.view(1, 1, 1, win)

    def blur(a):  # separable valid Gaussian filter of (n, 1, H, W) -> (n, 1, H - 2r, W - 2r)
        return F.conv2d(F.conv2d(a, kh), kw)

    a = x.reshape(-1, 1, H, W)
    b = y.reshape(-1, 1, H, W)
    mu_a, mu_b = blur(a), blur(b)
    var_a = blur(a * a) - mu_a * mu_a
    var_b = blur(b * b) - mu_b * mu_b
    cov = blur(a * b) - mu_a * mu_b
    C1, C2 = (K1 * data_range) ** 2, (K2 * data_range) ** 2
    s_map = ((2 * mu_a * mu_b + C1) * (2 * cov + C2)) / ((mu_a**2 + mu_b**2 + C1) * (var_a + var_b + C2))
    per_channel = s_map.mean((-1, -2, -3)).reshape(lead)  # (..., C)
    return per_channel.mean(-1)


def _check_images(render: torch.Tensor, target: torch.Tensor, name: str) -> None:
    if render.shape != target.shape or render.ndim != 5:
        raise ValueError(
            f"{name}: rendered and target images must both be (B, V, C, h, w), got {tuple(render.shape)} and "
            f"{tuple(target.shape)}"
        )


def rgb_losses(render_rgb: torch.Tensor, target_rgb: torch.Tensor) -> dict[str, torch.Tensor]:
    """The photometric terms {"rgb_l1", "rgb_ssim"} (scalars): L1 and 1 - SSIM, over whole views.

    Paper, sec. 3.8, eq. 11: L_rgb = ||I~ - I||_1 + lambda_ssim SSIM(I~, I); here with 1 - SSIM (below).

    render_rgb, target_rgb: (B, V, 3, h, w) in [0, 1], the splatted canonical Gaussians and the ground-truth
    render of the same view (background 0 in both). Supervises the Gaussians' colour, and through alpha their
    opacity and geometry. No mask: the empty background is part of the target, so Gaussians that spill past
    the silhouette are penalised. The paper writes "L1 + lambda SSIM", which would reward dissimilarity; the
    working form (3DGS and every successor) is L1 + lambda (1 - SSIM), and `total_loss` adds it that way.
    """
    _check_images(render_rgb, target_rgb, "rgb_losses")
    return {
        "rgb_l1": (render_rgb - target_rgb).abs().mean(),
        "rgb_ssim": (1.0 - ssim(render_rgb, target_rgb, data_range=1.0)).mean(),
    }


# --- depth and features ----------------------------------------------------------------------------


def depth_loss(render_depth: torch.Tensor, target_depth: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Masked L1 depth loss, canonical units: a scalar.

    render_depth, target_depth: (B, V, 1, h, w) z in the view's camera, canonical units (object diagonal 1);
    mask: (B, V, 1, h, w) bool, the ground-truth silhouette. Supervises where the Gaussians sit along each
    ray. Only the silhouette counts: outside it the target depth is undefined (0) and the RGB loss already
    penalises stray opacity. Mean over the masked pixels of the whole batch (0 if the mask is empty).
    The trainer should pass expected depth sum(w z) / sum(w), not the accumulated sum,
    which is biased toward 0 at soft edges.
    """
    _check_images(render_depth, target_depth, "depth_loss")
    if mask.shape != render_depth.shape:
        raise ValueError(f"depth_loss: mask must be {tuple(render_depth.shape)}, got {tuple(mask.shape)}")
    return _masked_mean((render_depth - target_depth).abs(), mask.bool())


def silhouette_loss(render_alpha: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Balanced L1 between the rendered alpha and the ground-truth silhouette: a scalar.

    render_alpha: (B, V, 1, h, w) accumulated opacity sum(w) in [0, 1]; mask: (B, V, 1, h, w) bool or {0, 1}.
    The mean of (1 - alpha) over the silhouette's pixels plus the mean of alpha over the background's pixels,
    halved: in [0, 1], and the object pulls alpha up as hard as the background pushes it down, however small
    the object is in the view (a plain mean over the view is mostly background, and lowering every opacity
    would lower it too).
    Not in the paper (its RGB term sees the silhouette only through colour against a black background); added
    because the field otherwise collapses: at initialisation every Gaussian is the same grey, most of the cube
    is empty, and the RGB loss lowers every opacity until none is left (from step 70 on in a 2-minute run of the
    paper's sum: data_samples/results/shipped_model.md, "The collapse";
    once all opacities are ~0 the sigmoid has no gradient left and the feature loss sits at 1). LGM and
    TriplaneGaussian supervise alpha against the mask too.
    """
    m = mask.to(render_alpha.dtype)
    _check_images(render_alpha, m, "silhouette_loss")
    return 0.5 * (_masked_mean(1.0 - render_alpha, m > 0) + _masked_mean(render_alpha, m <= 0))


def feature_loss(
    render_feat: torch.Tensor, target_feat: torch.Tensor, mask: torch.Tensor, eps: float = 1e-8
) -> torch.Tensor:
    """1 - cosine similarity between rendered and target features, on ground-truth-mask pixels: a scalar.

    Paper, sec. 3.8, eq. 12: L_feat = 1 - cos(F~_i, F_i), F_i the DINOv2 features of the true view. Differences:
    F_i from the small frozen encoder reduced by its PCA (encoder.feature_targets), and only on mask pixels.

    render_feat, target_feat: (B, V, C_f, h, w), the splatted Gaussian features and the frozen image
    encoder's PCA-reduced features of the same ground-truth view; mask: (B, V, 1, h, w) bool. Supervises the
    Gaussians' semantic feature channels. Cosine ignores feature magnitude, which varies with the encoder's
    normalisation and with how many Gaussians a pixel blends. Mean over masked pixels (0 if none). Whether
    this loss reaches the Gaussians' opacity and geometry is decided where they are rendered: see
    `features_geometry` and `LossWeights.feature_grad_to_geometry`.
    """
    _check_images(render_feat, target_feat, "feature_loss")
    if mask.shape != render_feat.shape[:2] + (1,) + render_feat.shape[3:]:
        raise ValueError(f"feature_loss: mask must be (B, V, 1, h, w), got {tuple(mask.shape)}")
    cos = F.cosine_similarity(render_feat, target_feat, dim=2, eps=eps)  # (B, V, h, w)
    return _masked_mean(1.0 - cos, mask[:, :, 0].bool())


def features_geometry(*tensors: torch.Tensor, grad_to_geometry: bool = True) -> tuple[torch.Tensor, ...]:
    """The Gaussian geometry/opacity tensors to splat the *feature* channels with.

    Pass e.g. (means, quats, scales, opacities); returns them unchanged if grad_to_geometry, else detached.
    The default is what training uses (`LossWeights.feature_grad_to_geometry=True`, the shipped checkpoint too):
    one splat of [rgb, features] serves the colour and feature losses, where detaching needs a second splat of the
    features (depth and silhouette have a splat of their own under `means_without_colour`)
    (`train.render_gaussians` calls this function for it). The two behaviours:
    - grad_to_geometry=False: the feature loss trains only the feature channels, as in Feature 3DGS,
      whose splatting kernel the paper adapts (its backward pass drops the feature gradient to alpha). The
      target features are a low-resolution PCA of a small frozen CNN: blurry and view-inconsistent at the
      silhouette, so letting them move opacity and geometry would trade shape for feature agreement.
    - grad_to_geometry=True: gsplat's behaviour, every channel back-propagates into alpha and geometry.
    """
    if grad_to_geometry:
        return tensors
    return tuple(t.detach() for t in tensors)


# --- the field's 3D shape target (not in the paper) ---------------------------------------------------


def surface_cells(surface: torch.Tensor, grid: tuple) -> tuple[torch.Tensor, torch.Tensor]:
    """Which cells of the Gaussian grid the true surface passes through, and where, from surface samples.

    surface: (B, P, 3) points on the instance's true surface, canonical cube [-0.5, 0.5]^3; grid: (gx, gy, gz),
    the decoder's grid (cell k = (ix gy + iy) gz + iz, x slowest, as `GaussianDecoder.centres`).
    Returns occupied (B, K) bool, True where at least one point falls in the cell, and centroid (B, K, 3), the
    mean of those points (the cell's centre where the cell is empty). The cells the surface passes through
    are a shell one cell thick: the shape at the grid's resolution.
    """
    B, P, _ = surface.shape
    g = torch.tensor(grid, device=surface.device)
    cell = ((surface + 0.5) * g).floor().long().clamp_min(0).minimum(g - 1)  # (B, P, 3)
    k = (cell[..., 0] * grid[1] + cell[..., 1]) * grid[2] + cell[..., 2]  # (B, P)
    K = math.prod(grid)
    count = surface.new_zeros(B, K).scatter_add_(1, k, torch.ones_like(k, dtype=surface.dtype))
    total = surface.new_zeros(B, K, 3).scatter_add_(1, k[..., None].expand(-1, -1, 3), surface)
    axes = [(torch.arange(n, device=surface.device, dtype=surface.dtype) + 0.5) / n - 0.5 for n in grid]
    centres = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).view(1, K, 3)
    occupied = count > 0
    centroid = torch.where(occupied[..., None], total / count.clamp_min(1)[..., None], centres)
    return occupied, centroid


def shape_losses(means: torch.Tensor, opacities: torch.Tensor, surface: torch.Tensor, grid: tuple) -> dict:
    """The field's 3D terms against the instance's true surface (the data carries its mesh): a direct target for
    the shape, which eight 32 px views under-determine (a Gaussian that no view rejects can float).

    means (B, K, 3) and opacities (B, K) of the decoded Gaussians, in the decoder's grid order; surface (B, P, 3)
    true surface points (canonical); grid (gx, gy, gz). With `surface_cells`' shell:
      occupancy  balanced binary cross-entropy of the opacities against the shell: the mean over shell cells of
                 -log(alpha) plus the mean over the other cells of -log(1 - alpha), halved (the shell holds ~10 %
                 of the cells, and an unbalanced mean would learn "all transparent");
      anchor     L1 (canonical units) from each shell Gaussian's mean to the centroid of the surface points in
                 its cell: the Gaussians sit on the surface, not at the cell centres.
    Returns {"occupancy", "anchor"} scalars.
    """
    occupied, centroid = surface_cells(surface, grid)
    occ = occupied.to(opacities.dtype)
    a = opacities.clamp(1e-6, 1 - 1e-6)
    bce_in = -(a.log() * occ).sum() / mean_denominator(occ.sum())
    bce_out = -((1 - a).log() * (1 - occ)).sum() / mean_denominator((1 - occ).sum())
    anchor = _masked_mean((means - centroid).abs().sum(-1), occupied)
    return {"occupancy": 0.5 * (bce_in + bce_out), "anchor": anchor}


# --- the total -------------------------------------------------------------------------------------


@dataclass
class LossWeights:
    """Weights of the loss terms and how the rendered ones reach the network. The defaults are what training uses;
    `LossWeights.paper()` gives the paper's (section "Implementation Details").

    total = nocs L_nocs + pose (L_rot + L_trans + L_size) + rgb (L_rgb_l1 + ssim L_rgb_ssim)
            + depth L_depth + feature L_feature + mask L_mask + occupancy L_occupancy + anchor L_anchor,
    and the gradient of the rendered terms (rgb, depth, feature, mask) that reaches the shared trunk is multiplied
    by `render_to_trunk`, that of the 3D terms (occupancy, anchor: `shape_losses`) by `shape_to_trunk` (the
    Gaussian decoder itself gets all of both; see model.scale_grad); `geometry_to_trunk`, when set, gives the
    rendered depth and silhouette a factor of their own (a coupling of the field to pose, off: it changed
    nothing on val, data_samples/results/couplings.md).

    Why not the paper's plain sum: at this scale the weighted SSIM term was 86 % of the total loss and its gradient
    in the shared trunk many times that of rotation + NOCS (measured in data_samples/results/loss_balance.md), so the trunk
    learned to render and the pose of the objects with a front stalled (data_samples/results/loss_balance.md). Lowering
    the rgb weight alone also slows the decoder, whose parameters only the rendered terms train; a factor on
    the trunk's share leaves the decoder's learning untouched (Adam normalises its step) and sets the trunk's
    mixture directly. The factor was chosen from the measured trunk shares (bench-train --grad-shares) and short
    runs compared on the val split (data_samples/results/loss_balance.md). The depth weight is raised from 0.02 (at which nothing pulled the
    Gaussians onto the surface) and the silhouette term is new (it stops the field's collapse). The 3D terms are
    new too: eight 32 px views leave the shape under-determined, and with them the val Chamfer-L1 of the field
    halved at equal steps (data_samples/results/field.md); sending their gradient into the trunk at 0.1 instead of 0.01
    made pose and shape worse, so both factors are 0.01.

    The pose options: `pose_length` (metres) divides the translation and size errors by one length for every
    object, so a centimetre costs the same on a mug and on a laptop, as the metrics count it; None divides by
    each object's diagonal (canonical units), which weighs a laptop's centimetre at a third of a mug's. 0.2 m
    is the harmonic mean of the categories' middle diagonals: the average centimetre costs what it did.
    `rotation_form` "angle" scores the decoded rotation (`rotation_angle_loss`) instead of the raw 6D output.
    `confidence` weighs the NOCS confidences' NLL, which reaches only their own head (variants.NOCSConfidence).

    `means_from_shape` stops the rendered terms' gradient to the Gaussians' means (their opacities, scales,
    rotations and colours still get it), so the means learn from the anchor term alone, whose target is where they
    belong (the centroid of the surface in each cell). Without it the anchor does not move: in the template
    checkpoint (legau_small_template.pt) the SSIM term's gradient on the decoder's offset rows is 2.8 times the
    anchor's, and the learned offsets (anchor L1 0.0327 on 96 test samples) are barely better than none (0.0337)
    and far from the category's average offsets (0.0253; `python -m legau_min bench-field --checkpoint
    data_samples/legau_small_template.pt --data data/t --split test`, data_samples/results/field.md). Off: screened
    with the observed planes (model.ObservedPlanes) on val at 5,000 steps, the pair moved the anchor and the Chamfer-L1
    (-6 %) but cost 0.05 of silhouette IoU (field.md).
    `means_without_colour` (on) stops only the colour terms' gradient to the means (RGB L1, SSIM, feature): the
    depth and silhouette terms come from a second splat, without colours, whose means keep their gradient, so the
    mask term holds the object's rim while the anchor, no longer drowned by the SSIM gradient, moves the means
    towards the surface. On val at 5,000 steps over 2 seeds (field.md): Chamfer-L1 0.0296 -> 0.0281, the hidden
    part 0.0295 -> 0.0280, silhouette IoU 0.854 -> 0.837, pose unchanged, +7 % on the step; the best of the levers
    screened by the rule field.md states (the targets were out of reach). Files written before it was on lack the
    field: they trained with it off (`ADDED_WEIGHTS`).
    """

    nocs: float = 2.0  # lambda_nocs, on the Smooth-L1 NOCS loss (paper)
    pose: float = 0.3  # lambda_pose, on L1 rotation (6D) + translation + size (paper)
    rgb: float = 5.0  # lambda_a, on the photometric loss L1 + ssim (1 - SSIM) (paper)
    ssim: float = 1.0  # lambda_ssim, inside the photometric loss, on (1 - SSIM) (paper)
    depth: float = 1.0  # lambda_d, on the masked depth L1 (canonical units); the paper's 0.02 leaves shape unlearned
    feature: float = 0.3  # lambda_f, on 1 - cosine of the features (paper)
    mask: float = 5.0  # on the silhouette L1 of alpha (not in the paper: stops the field's collapse)
    occupancy: float = 1.0  # on the balanced BCE of opacity against the true surface's cells (not in the paper)
    anchor: float = 10.0  # on the L1 from a shell Gaussian's mean to the surface in its cell (not in the paper)
    render_to_trunk: float = 0.01  # factor on the rendered terms' gradient in the shared trunk (1 = paper's sum)
    shape_to_trunk: float = 0.01  # factor on the 3D terms' gradient in the shared trunk (occupancy, anchor)
    geometry_to_trunk: float | None = None  # factor for the rendered depth and silhouette (None: render_to_trunk)
    confidence: float = 0.1  # on the NOCS confidence's Laplace NLL (Config.nocs_confidence; it trains that head alone)
    # --- options (not weights) ---
    pose_length: float | None = None  # metres: translation and size L1 divided by this one length (None: each diagonal)
    rotation_form: str = "6d"  # "6d": L1 on the raw 6D output (paper); "angle": the decoded rotation's geodesic angle
    nocs_beta: float = 0.1  # Smooth-L1 threshold of the NOCS loss, NOCS units (NOCS's 0.1)
    feature_grad_to_geometry: bool = True  # the feature loss reaches opacity/geometry (one splat; features_geometry)
    means_from_shape: bool = False  # the Gaussians' means learn from the 3D terms alone (no rendered gradient)
    means_without_colour: bool = True  # the colour terms (rgb, SSIM, feature) do not move the means (a second splat)

    def __post_init__(self):
        if self.rotation_form not in ROTATION_FORMS:
            raise ValueError(f"LossWeights.rotation_form must be one of {ROTATION_FORMS}, got {self.rotation_form!r}")
        ok = isinstance(self.pose_length, (int, float)) and not isinstance(self.pose_length, bool)
        if self.pose_length is not None and not (ok and self.pose_length > 0):
            raise ValueError(f"LossWeights.pose_length is a length in metres (> 0) or None, got {self.pose_length!r}")
        if self.means_from_shape and self.means_without_colour:
            raise ValueError("LossWeights: means_from_shape already stops every rendered term at the means; "
                             "means_without_colour (on by default) stops the colour terms only: with "
                             "means_from_shape=True set means_without_colour=False")  # fmt: skip

    @classmethod
    def paper(cls, **kw) -> LossWeights:
        """The paper's weights (sec. 4: nocs 2.0, pose 0.3, rgb 5.0, ssim 1.0, depth 0.02, feature 0.3) and its plain
        sum: no silhouette term, no 3D terms, the full rendered gradient in the trunk and in the means."""
        d = dict(depth=0.02, mask=0.0, occupancy=0.0, anchor=0.0, render_to_trunk=1.0, means_without_colour=False)
        return cls(**{**d, **kw})


FIELD_WEIGHTS = ("rgb", "ssim", "depth", "feature", "mask", "occupancy", "anchor", "render_to_trunk", "shape_to_trunk",
                 "geometry_to_trunk", "feature_grad_to_geometry", "means_from_shape", "means_without_colour")  # fmt: skip
"""LossWeights fields that only the field's terms read: a model without a field trains the same whatever they are."""

ADDED_WEIGHTS = {"means_without_colour": False}
"""LossWeights fields whose default differs from the value used by files written before the field existed: a saved
recipe that lacks one trained with this value (the shipped recipe turned it on after the field was added off)."""

RENDERED_TERMS = ("rgb_l1", "rgb_ssim", "depth", "feature", "mask")
"""The terms computed from splatted Gaussians; with SHAPE_TERMS they form the field's branch."""
SHAPE_TERMS = ("occupancy", "anchor")
"""The field's 3D terms against the true surface (`shape_losses`)."""
FIELD_TERMS = RENDERED_TERMS + SHAPE_TERMS
"""Every term that reaches the network only through the Gaussian decoder; the others are the NOCS and pose terms."""
LOSS_TERMS = ("nocs", "rot", "trans", "size", "rgb_l1", "rgb_ssim", "depth", "feature", "mask", "occupancy", "anchor",
              "nocs_conf")  # fmt: skip
"""The names `total_loss` accepts, as returned by the loss functions above."""


def term_factors(w: LossWeights) -> dict[str, float]:
    """{term: the factor it enters the total with}, for every name in LOSS_TERMS."""
    return {"nocs": w.nocs, "rot": w.pose, "trans": w.pose, "size": w.pose, "rgb_l1": w.rgb,
            "rgb_ssim": w.rgb * w.ssim, "depth": w.depth, "feature": w.feature, "mask": w.mask,
            "occupancy": w.occupancy, "anchor": w.anchor, "nocs_conf": w.confidence}  # fmt: skip


def total_loss(
    terms: dict[str, torch.Tensor], weights: LossWeights | None = None
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Weighted sum of named loss terms -> (total scalar, the terms dict).

    Paper, sec. 3.8, eq. 13: L_total = lambda_nocs L_nocs + lambda_pose L_pose + lambda_a L_rgb + lambda_f L_feat
    (sec. 4 adds lambda_ssim and a depth weight lambda_d; `LossWeights.paper()` has the paper's values).
    Differences: a silhouette term, and the default `LossWeights` balance the terms (see its docstring).

    terms: any subset of LOSS_TERMS (a step that renders nothing passes only the NOCS and pose terms; a
    missing term adds nothing). An unknown name is an error rather than a silently ignored loss. A
    non-finite term is an error too: it would poison the weights at the next optimiser step.
    """
    w = LossWeights() if weights is None else weights
    unknown = sorted(set(terms) - set(LOSS_TERMS))
    if unknown:
        raise ValueError(f"unknown loss terms {unknown}; known terms: {LOSS_TERMS}")
    if not terms:
        raise ValueError("total_loss needs at least one term")
    factor = term_factors(w)
    total = None
    for name, value in terms.items():
        if not isinstance(value, torch.Tensor) or value.ndim != 0:
            raise ValueError(f"loss term {name!r} must be a scalar tensor, got {getattr(value, 'shape', value)}")
        if not math.isfinite(float(value.detach())):
            raise FloatingPointError(f"loss term {name!r} is {float(value.detach())}; check its inputs")
        total = factor[name] * value if total is None else total + factor[name] * value
    return total, terms
