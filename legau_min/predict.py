"""Prediction for one RGB-D crop: `predict(...)` and `python -m legau_min predict`.

Input, the same as a training sample sees (README, "Conventions"): an RGB crop (H, W, 3), its depth (H, W) in metres,
the object's mask (H, W), the crop's intrinsics K (3, 3) and the category name. The points are the mask's
pixels with a valid depth, back-projected at their pixel centres (i + 0.5, j + 0.5); N = the model's
`n_points` of them are drawn (seeded, with replacement when fewer are valid, as the dataset does). Output:
the pose (R, t) mapping canonical coordinates to the camera, the bounding-box size, the NOCS of every point and
the Gaussians in the canonical frame (optionally saved as a 3DGS .ply), plus a figure.

Bad input gets a clear error (errors.BadInput, a ValueError): wrong shapes, an empty mask, an unknown category,
too few valid depth pixels (NaN, inf or <= 0 depth inside the mask are dropped with a warning), depth that is
not in metres (median above 10 m inside the mask), a full-frame K given with a crop (the principal point more
than 4 crop sides from the crop's centre; the training crops reach 2.7), a checkpoint that is not one (see
checkpoints.load_checkpoint).

A full RGB-D frame goes through `predict_frame` (`predict --rgb --depth --mask --intrinsics`): it crops the
object as the training crops were made (`crop_box`, `crop_frame`) and converts the sensor conventions (uint8 or
uint16 images, millimetre depth, 0/255 masks, instance-id masks, OpenCV intrinsics).
"""

from __future__ import annotations

import json
import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch

from .devices import (
    add_device_arg,
    add_threads_arg,
    batch_to,
    module_device,
    outputs_to_cpu,
    resolve_device,
    use_threads,
)
from .errors import ArgumentParser, BadInput, MissingFile, warn
from .files import atomic_write
from .refine import refine_arg

MIN_POINTS = 16  # fewest valid depth pixels in the mask that a prediction is attempted from
MAX_DEPTH_M = 10.0  # a median depth above this inside the mask is not in metres (millimetres, most likely)
MAX_PP_SIDES = 4.0  # a crop's principal point farther than this many crop sides from its centre: a full-frame K
MAX_CROP_RATIO = 4.0  # crop side / mask-box side above this warns (training crops: median 1.49, 10th-90th
# percentile 1.28-1.83, data_samples/results/your_own_data.md)


@dataclass
class Prediction:
    """One crop's prediction (numpy, float64 poses). N points, K Gaussians."""

    category: str  # the category name given
    R: np.ndarray  # (3, 3) rotation, canonical to camera (x_cam = R x + t)
    t: np.ndarray  # (3,) metres, camera frame: the bounding-box centre
    size: np.ndarray  # (3,) metres, bounding-box side lengths
    pose_from: str  # the estimator used (estimators.POSE_FROM): "head" (regressed), "nocs" (RANSAC Umeyama), ...
    nocs: np.ndarray  # (N, 3) predicted NOCS of the sampled points, ~[0, 1]
    points: np.ndarray  # (N, 3) camera-frame metres, the sampled back-projected points
    uv: np.ndarray  # (N, 2) their continuous pixel coordinates (pixel centre i + 0.5)
    n_valid: int  # mask pixels with a valid depth (the pool the N points were drawn from)
    n_dropped: int  # mask pixels dropped for NaN/inf/zero/negative depth
    gaussians: dict | None  # means (K, 3), quats (K, 4), scales (K, 3), opacities (K,), colors (K, 3),
    # features (K, C_f) or None, all canonical; None when the model has no field
    crop: dict | None = None  # predict_frame only: the crop taken from the frame, {"x0", "y0", "side", "K"}
    filter: dict | None = None  # predict_frame only: sensor.robust_point_mask's report (frame pixels kept, dropped)
    refine: int = 0  # test-time refinement steps through the field applied to the pose (0 = none)
    refined: bool = False  # the refinement moved the pose (False: the fit never improved, or refine = 0)


def _as_array(x, name: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    try:
        return np.asarray(x)
    except Exception as e:  # noqa: BLE001 (anything that is not array-like)
        raise TypeError(f"{name} must be an array, got {type(x).__name__}") from e


def check_depth_units(depth: np.ndarray, mask: np.ndarray, scale_hint: str = "--depth-scale 0.001") -> None:
    """BadInput when the median valid depth inside the mask is above MAX_DEPTH_M: it is not in metres."""
    d = depth[mask & np.isfinite(depth) & (depth > 0)]
    if len(d) and float(np.median(d)) > MAX_DEPTH_M:
        raise BadInput(f"the depth inside the mask has a median of {float(np.median(d)):.1f} m: it is not in metres "
                       f"(a sensor's millimetres?); scale it, e.g. {scale_hint} for millimetres")  # fmt: skip


MIN_DEPTH_M = 0.1  # a median depth nearer than this is not what a depth camera sees (wrong units, most likely)
SCALE_RANGE = (0.25, 2.5)  # the points' extent must lie within these multiples of the category's diagonal range
LIKELY_SCALES = (1.0, 0.001, 0.0002, 0.0001)  # metres per unit: metres, millimetres, TUM's 1/5000, 1/10000


def check_plausible_scale(depth, pixels, K, category: str, depth_scale: float = 1.0) -> None:
    """BadInput when the depth's scale makes the object implausible: its median depth nearer than MIN_DEPTH_M,
    or the extent of its points (the 2nd-98th percentile box diagonal) outside SCALE_RANGE times the category's
    diagonal range (a partial view is smaller than the object, so the lower bound is loose). The line names the
    --depth-scale that would make it plausible, if one of LIKELY_SCALES does.

    depth (H, W) metres (after depth_scale); pixels (H, W) bool, the points' pixels; K (3, 3) this project's.
    """
    from .categories import get_category

    try:
        lo, hi = get_category(category).diag_range
    except ValueError as e:
        raise BadInput(str(e)) from e
    pix = np.flatnonzero(pixels & np.isfinite(depth) & (depth > 0))
    if len(pix) < MIN_POINTS:
        return  # too few points: the point count's own check answers
    pts, _ = backproject_pixels(depth, K, pix)
    z = float(np.median(pts[:, 2]))
    extent = float(np.linalg.norm(np.subtract(*np.percentile(pts, [98, 2], axis=0))))

    def plausible(f):
        return z * f >= MIN_DEPTH_M and SCALE_RANGE[0] * lo <= extent * f <= SCALE_RANGE[1] * hi

    if plausible(1.0):
        return
    fits = [s for s in LIKELY_SCALES if plausible(s / depth_scale)]
    hint = f"; --depth-scale {fits[0]:g} would fit" if fits else "; check the depth's units and --depth-scale"
    raise BadInput(f"with --depth-scale {depth_scale:g} the {category} lies {100 * z:.1f} cm from the camera and its "
                   f"points span {100 * extent:.1f} cm, where a {category} is {100 * lo:.0f}-{100 * hi:.0f} cm across"
                   f"{hint}")  # fmt: skip


def check_inputs(rgb, depth, mask, K, category: str, check_principal_point: bool = True):
    """Validate and normalise the inputs -> rgb (H, W, 3) float32 in [0, 1], depth (H, W) float64 metres,
    mask (H, W) bool, K (3, 3) float64, category id. Raises BadInput (a ValueError) naming the problem and the fix.

    check_principal_point: refuse a K whose principal point lies more than MAX_PP_SIDES crop sides from the
    crop's centre (a full-frame K given with a crop; predict_frame computes its crop's K and skips this)."""
    from .categories import category_id

    try:
        cid = category_id(category)  # ValueError listing the known categories
    except ValueError as e:
        raise BadInput(str(e)) from e
    rgb, depth, mask, K = (_as_array(a, n) for a, n in ((rgb, "rgb"), (depth, "depth"), (mask, "mask"), (K, "K")))
    if rgb.ndim != 3 or rgb.shape[-1] != 3:
        raise BadInput(f"rgb must be an (H, W, 3) crop (channels last), got shape {rgb.shape}")
    H, W = rgb.shape[:2]
    if H % 4 or W % 4 or H < 8 or W < 8:
        raise BadInput(f"the crop must be at least 8 px with sides multiples of 4 (the encoder's stride), got {H} x {W}; "
                         "resize it (and scale K: geometry.crop_intrinsics)")  # fmt: skip
    if depth.shape != (H, W):
        raise BadInput(f"depth must be (H, W) = {(H, W)} metres like the crop, got shape {depth.shape}")
    if mask.shape != (H, W):
        raise BadInput(f"mask must be (H, W) = {(H, W)} like the crop, got shape {mask.shape}")
    if K.shape != (3, 3):
        raise BadInput(f"K must be the 3 x 3 intrinsics of the crop (pixels), got shape {K.shape}")
    K = K.astype(np.float64)
    if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise BadInput(f"K must be finite with positive focal lengths, got {K.tolist()}")
    if rgb.dtype == np.uint8:
        rgb = rgb.astype(np.float32) / 255
    else:
        rgb = rgb.astype(np.float32)
        if not np.isfinite(rgb).all() or rgb.min() < 0 or rgb.max() > 1:
            raise BadInput("a float rgb crop must be finite and in [0, 1] (pass uint8 0..255 images as uint8)")
    if mask.dtype.kind in "iu" and not set(np.unique(mask).tolist()) <= {0, 1, 255}:
        raise BadInput("the mask holds values other than 0, 1 and 255: an instance-id image? Pass mask == ID "
                       "(or the whole frame to predict_frame with instance=ID)")  # fmt: skip
    mask = mask.astype(bool)
    if not mask.any():
        raise BadInput("the mask is empty: no object pixel to predict from (check the segmentation)")
    pp_sides = float(np.hypot(K[0, 2] - W / 2, K[1, 2] - H / 2)) / max(H, W)
    if check_principal_point and pp_sides > MAX_PP_SIDES:
        raise BadInput(f"K's principal point ({K[0, 2]:.1f}, {K[1, 2]:.1f}) is {pp_sides:.1f} crop sides from the "
                       f"centre of this {W} x {H} crop: a full-frame K given with a crop? Give the crop's own K "
                       "(geometry.crop_intrinsics), or the whole frame to predict_frame (predict --rgb ...)")  # fmt: skip
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    ratio = max(H, W) / max(rows[-1] + 1 - rows[0], cols[-1] + 1 - cols[0])
    if ratio > MAX_CROP_RATIO:
        warn(
            f"the object's mask spans only 1/{ratio:.1f} of the crop; the model was trained on crops of about 1.5 "
            "times the mask (at most 2.9): a full frame? Use predict_frame (predict --rgb --depth --mask "
            "--intrinsics), which crops it"
        )
    depth = depth.astype(np.float64)
    check_depth_units(depth, mask, "depth * 0.001 for millimetres (predict --depth-scale 0.001)")
    return rgb, depth, mask, K, cid


def sample_points(depth, mask, K, n: int, seed=0, report: bool = True):
    """Back-project n mask pixels with valid depth -> points (n, 3), uv (n, 2), n_valid, n_dropped.

    Invalid depth (NaN, inf, <= 0) inside the mask is dropped with a warning (report=False: the caller reports it);
    fewer than MIN_POINTS valid pixels is an error. Pixels are drawn without replacement when enough are valid,
    else with replacement.
    """
    valid, n_dropped = _valid_pixels(depth, mask, report=report)
    rng = np.random.default_rng(seed)
    pix = rng.choice(valid, n, replace=len(valid) < n)
    pts, uv = backproject_pixels(depth, K, pix)
    return pts, uv, len(valid), n_dropped


def _valid_pixels(depth, mask, report: bool = True) -> tuple[np.ndarray, int]:
    """Flat indices of the mask pixels with a valid depth, and how many mask pixels were dropped (warned)."""
    valid = mask & np.isfinite(depth) & (depth > 0)
    n_dropped = int(mask.sum() - valid.sum())
    if n_dropped and report:
        warn(f"dropped {n_dropped} of {int(mask.sum())} mask pixels with NaN, inf or non-positive depth")
    pix = np.flatnonzero(valid)
    if len(pix) < MIN_POINTS:
        raise BadInput(f"only {len(pix)} mask pixels have a valid depth; at least {MIN_POINTS} are needed "
                         "(is depth in metres, with 0 or NaN only where there is no measurement?)")  # fmt: skip
    return pix, n_dropped


def backproject_pixels(depth, K, pix) -> tuple[np.ndarray, np.ndarray]:
    """Flat pixel indices (n,) of a depth map (H, W) -> camera points (n, 3) and pixel centres uv (n, 2):
    x = (u - cx) / fx z, y = (v - cy) / fy z at u = column + 0.5, v = row + 0.5 (README, "Conventions")."""
    W = depth.shape[1]
    rows, cols = pix // W, pix % W
    uv = np.stack([cols + 0.5, rows + 0.5], 1)
    z = depth[rows, cols]
    pts = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0] * z, (uv[:, 1] - K[1, 2]) / K[1, 1] * z, z], 1)
    return pts, uv


def load_model(model_or_path):
    """A LEGAU module as is, or a checkpoint path loaded with checkpoints.load_checkpoint (clear errors)."""
    from .checkpoints import load_checkpoint
    from .model import LEGAU

    if isinstance(model_or_path, LEGAU):
        return model_or_path.eval()
    if isinstance(model_or_path, (str, os.PathLike)):
        return load_checkpoint(model_or_path)[0]
    raise TypeError(f"model must be a LEGAU module or a checkpoint path, got {type(model_or_path).__name__}")


@torch.no_grad()
def predict(model, rgb, depth, mask, K, category: str, *, pose_from: str = "auto", seed: int = 0,
            check_principal_point: bool = True, refine=0, point_mask=None) -> Prediction:  # fmt: skip
    """Pose, size, NOCS and Gaussians of the object in one RGB-D crop (see the module docstring).

    model: a LEGAU module or a checkpoint path; rgb (H, W, 3) uint8 or float [0, 1]; depth (H, W) metres (0 or
    NaN = no measurement); mask (H, W) bool; K (3, 3) crop intrinsics; category: a registry name.
    pose_from: one of estimators.POSE_FROM ("head", "nocs", "nocs_weighted", "fused") or "auto", what the checkpoint
    records (estimators.py). seed: which points are drawn (and the RANSAC of pose_from="nocs").
    check_principal_point: see check_inputs (predict_frame turns it off for the crops it makes).
    refine: test-time refinement through the field (refine.refine_pose: the crop's own Gaussians rendered at the
    pose and matched to the crop): N steps, a refine.RefineConfig, or "auto" (the checkpoint's recommendation,
    `refine.resolve_refine`); 0 = none. A model without a field refuses all but 0.
    point_mask: (H, W) bool, the pixels the points are drawn from (default: the mask's pixels with a valid depth;
    predict_frame passes the pixels its sensor filter kept, while the mask still frames the crop and is what
    refinement compares with).
    """
    from .estimators import check_pose_from, estimate_pose, resolve_pose_from
    from .refine import resolve_refine

    if pose_from != "auto":
        check_pose_from(pose_from)
    model = load_model(model)
    pose_from = resolve_pose_from(pose_from, model)
    check_pose_from(pose_from, model.cfg)
    refine = resolve_refine(refine, model)  # 0 or a RefineConfig
    rgb, depth, mask, K, cid = check_inputs(rgb, depth, mask, K, category, check_principal_point)
    pool = mask if point_mask is None else np.asarray(point_mask, bool) & mask
    pts, uv, n_valid, n_dropped = sample_points(depth, pool, K, model.cfg.n_points, seed, report=point_mask is None)
    batch = _crop_batch(rgb, pts[None], uv[None], cid)
    out = outputs_to_cpu(model(batch_to(batch, module_device(model))))  # the model may sit on a GPU
    nocs = out.nocs[0].double().numpy()
    head = tuple(x[0].double().numpy() for x in (out.rotation, out.translation, out.size))
    log_b = None if out.nocs_log_b is None else out.nocs_log_b[0].double().numpy()
    from .categories import get_category

    R, t, size = estimate_pose(pose_from, head, nocs, pts, log_b, seed=seed, sym=get_category(category).sym)
    refined = False
    if refine:
        from .refine import refine_pose

        def one(a):  # a batch of one, float32
            return torch.as_tensor(np.asarray(a), dtype=torch.float32)[None]

        d = np.nan_to_num(np.asarray(depth, np.float64), nan=0.0, posinf=0.0, neginf=0.0)
        obs = SimpleNamespace(depth=one(np.clip(d, 0, None))[None], mask=torch.as_tensor(np.asarray(mask, bool))[None, None],
                              K=one(K))  # fmt: skip
        r = refine_pose(out, obs, one(R), one(t), one(size), refine)
        R, t, size = (r[k][0].double().numpy() for k in ("R", "t", "size"))
        refined = bool(r["improved"][0])
    g = None
    if out.means is not None:
        g = {k: (getattr(out, k)[0].numpy() if getattr(out, k) is not None else None)
             for k in ("means", "quats", "scales", "opacities", "colors", "features")}  # fmt: skip
    return Prediction(category, np.asarray(R), np.asarray(t), np.asarray(size), pose_from, nocs, pts, uv,
                      n_valid, n_dropped, g, refine=refine.steps if refine else 0, refined=refined)  # fmt: skip


def _crop_batch(rgb, pts, uv, cid: int) -> SimpleNamespace:
    """What LEGAU.forward reads, for P point sets of one crop: rgb (H, W, 3) float [0, 1], pts (P, N, 3), uv (P, N, 2)."""
    from .text import category_text_embeddings

    P = len(pts)
    f32 = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
    rgb_t = f32(rgb).permute(2, 0, 1)[None].expand(P, -1, -1, -1).contiguous()
    return SimpleNamespace(rgb=rgb_t, points=f32(pts), uv=f32(uv), category_id=torch.full((P,), cid),
                           text_emb=f32(category_text_embeddings()[cid])[None].expand(P, -1, -1))  # fmt: skip


@torch.no_grad()
def dense_nocs(model, rgb, depth, mask, K, category: str, *, seed: int = 0,
               check_principal_point: bool = True) -> np.ndarray:  # fmt: skip
    """The predicted NOCS of every mask pixel with a valid depth: (H, W, 3), NaN elsewhere.

    The model reads N = cfg.n_points points at a time, as in training, so the valid pixels are shuffled
    (`seed`) and cut into ceil(V / N) groups; the last is topped up with other valid pixels, and all groups
    go through the model as one batch. Every pixel's NOCS comes from the pass that holds it. A point's NOCS
    depends a little on the other points of its group (they make the local tokens), so neighbouring pixels of
    different groups can differ slightly: the map is a picture of the NOCS head, not a new estimate of it.
    Arguments as `predict`.
    """
    model = load_model(model)
    rgb, depth, mask, K, cid = check_inputs(rgb, depth, mask, K, category, check_principal_point)
    valid, _ = _valid_pixels(depth, mask)
    n = model.cfg.n_points
    rng = np.random.default_rng(seed)
    order = rng.permutation(valid)
    groups = -(-len(order) // n)
    pad = rng.choice(valid, groups * n - len(order), replace=groups * n - len(order) > len(valid))
    pix = np.concatenate([order, pad]).reshape(groups, n)
    pts, uv = backproject_pixels(depth, K, pix.reshape(-1))
    out = model(_crop_batch(rgb, pts.reshape(groups, n, 3), uv.reshape(groups, n, 2), cid))
    nocs = out.nocs.reshape(-1, 3).double().numpy()[: len(order)]
    H, W = mask.shape
    nocs_map = np.full((H * W, 3), np.nan)
    nocs_map[order] = nocs
    return nocs_map.reshape(H, W, 3)


# --- full RGB-D frames ------------------------------------------------------------------------------------

CROP_CONTEXT = 1.5
"""Crop side / the mask's bounding-box longer side. The training crops are squares of 1.15-1.35 times the
*projected 3D box* (the true pose, which a user does not have); measured against the *visible mask's* box, the
median ratio of crop side to mask-box longer side is 1.49 on data/legau_small/train (6,000 of its 15,360
samples) and 1.52 on data_samples/legau_samples/train (288): the mask is smaller than the 3D box's projection
(occluders, thin parts seen edge-on). 1.5 reproduces the training framing from a mask alone."""


def crop_box(mask: np.ndarray, context: float = CROP_CONTEXT) -> tuple[float, float, float]:
    """The crop rule: (x0, y0, side) in continuous frame pixels of the square to cut around the mask.

    mask: (H, W) bool. The mask's bounding box covers columns i_lo..i_hi and rows j_lo..j_hi, i.e. the continuous
    box [i_lo, i_hi + 1) x [j_lo, j_hi + 1) (pixel (i, j) covers [i, i + 1) x [j, j + 1); README, "Conventions"). The
    crop is the square centred on that box with side = context x its longer side; x0, y0 is its top-left corner
    (it may reach outside the frame: those pixels read as empty).
    """
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    if not len(rows):
        raise BadInput("the mask is empty: no object pixel to crop around (check the segmentation or --instance)")
    x_lo, x_hi, y_lo, y_hi = cols[0], cols[-1] + 1.0, rows[0], rows[-1] + 1.0
    side = context * max(x_hi - x_lo, y_hi - y_lo)
    return (x_lo + x_hi) / 2 - side / 2, (y_lo + y_hi) / 2 - side / 2, float(side)


def crop_frame(rgb, depth, mask, K, size: int = 64, context: float = CROP_CONTEXT, point_mask=None) -> dict:
    """Cut the crop_box square out of a full frame and resize it to size x size -> {"rgb", "depth", "mask", "K",
    "x0", "y0", "side"}, and "point_mask" when one is given (cut the same way).

    rgb (H, W, 3), depth (H, W) metres, mask (H, W) bool, K (3, 3) of the frame in this project's convention
    (pixel centres at i + 0.5). Every output pixel takes the frame pixel under its centre (nearest neighbour):
    crop pixel (i, j) has its centre at frame coordinate x0 + (i + 0.5) side / size, so it reads frame pixel
    floor(that). Nearest keeps depth and mask free of blends across the object's edge, and for colour it is what
    the training crops are (rendered with one ray per pixel centre, no anti-aliasing). Pixels outside the frame
    are empty (colour 0, depth 0 = no measurement, not in the mask). K of the crop: geometry.crop_intrinsics(K,
    x0, y0, size / side): a pixel of the crop sees the same ray as the frame point under it.
    """
    from .geometry import crop_intrinsics

    x0, y0, side = crop_box(mask, context)
    H, W = mask.shape
    centres = (np.arange(size) + 0.5) * side / size
    cols, rows = np.floor(x0 + centres).astype(np.int64), np.floor(y0 + centres).astype(np.int64)
    inside = ((rows >= 0) & (rows < H))[:, None] & ((cols >= 0) & (cols < W))[None, :]
    r, c = rows.clip(0, H - 1)[:, None], cols.clip(0, W - 1)[None, :]
    out = {
        "rgb": np.where(inside[..., None], rgb[r, c], 0).astype(rgb.dtype),
        "depth": np.where(inside, depth[r, c], 0.0),
        "mask": inside & mask[r, c],
        "K": crop_intrinsics(K, x0, y0, size / side),
        "x0": float(x0),
        "y0": float(y0),
        "side": float(side),
    }
    if point_mask is not None:
        out["point_mask"] = inside & np.asarray(point_mask, bool)[r, c]
    return out


def opencv_to_ours(K) -> np.ndarray:
    """A K in the OpenCV convention (pixel centres at integers: NOCS's 319.5, 239.5 for 640 x 480) in this
    project's (pixel centres at i + 0.5): cx + 0.5, cy + 0.5."""
    K = np.array(K, dtype=np.float64)
    K[0, 2] += 0.5
    K[1, 2] += 0.5
    return K


def frame_inputs(rgb, depth, mask, K, depth_scale: float = 1.0, instance: int | None = None,
                 k_convention: str = "opencv") -> tuple:  # fmt: skip
    """Sensor conventions to this project's -> rgb (H, W, 3), depth (H, W) float64 metres, mask (H, W) bool, K ours.

    rgb: uint8, uint16 or float in [0, 1]; an alpha channel is dropped. depth: (H, W) of any number type (an
    8- or 16-bit PNG, a float array), or (H, W, 3|4) in NOCS CAMERA's 3-channel encoding, G x 256 + R (in file
    RGB order; NOCS's loader reads BGR, channels 1 and 2); then times depth_scale (0.001 for millimetres).
    mask: {0, 1} or {0, 255} (or bool) is the object; any other image is instance ids and needs `instance`
    (NOCS: 255 = background). K: (3, 3), or (fx, fy, cx, cy); k_convention "opencv" (default: what sensors and
    NOCS give) or "legau" (this project's, pixel centres at i + 0.5).
    """
    rgb, depth, mask = (np.asarray(a) for a in (rgb, depth, mask))
    if rgb.ndim != 3 or rgb.shape[-1] not in (3, 4):
        raise BadInput(f"rgb must be an (H, W, 3) colour image, got shape {rgb.shape}")
    rgb = rgb[..., :3]
    if rgb.dtype == np.uint16:
        rgb = (rgb / 65535).astype(np.float32)
    H, W = rgb.shape[:2]
    if depth.ndim == 3 and depth.shape[-1] in (3, 4):  # NOCS CAMERA: two 8-bit channels of a 16-bit depth
        depth = depth[..., 1].astype(np.float64) * 256 + depth[..., 0]
    elif depth.dtype == np.uint8:
        raise BadInput("the depth is an 8-bit image (a JPEG, or a visualisation): 256 levels hold no metric depth. "
                       "Give the sensor's 16-bit PNG (millimetres: --depth-scale 0.001) or a float .npy in metres")  # fmt: skip
    if depth.shape != (H, W):
        raise BadInput(f"depth must be (H, W) = {(H, W)} like rgb (or CAMERA's (H, W, 3)), got shape {depth.shape}")
    if not depth_scale > 0:
        raise BadInput(f"--depth-scale must be > 0 (metres per depth unit, 0.001 for millimetres), got {depth_scale}")
    depth = depth.astype(np.float64) * depth_scale
    if mask.ndim == 3:
        if not (mask == mask[..., :1]).all():
            raise BadInput(f"mask must be a single-channel image, got {mask.shape[-1]} differing channels")
        mask = mask[..., 0]
    if mask.shape != (H, W):
        raise BadInput(f"mask must be (H, W) = {(H, W)} like rgb, got shape {mask.shape}")
    if instance is not None:
        if not (mask == instance).any():
            ids = np.unique(mask)
            raise BadInput(f"no pixel of the mask has instance id {instance}; its values are {ids[:20].tolist()}")
        mask = mask == instance
    elif mask.dtype != bool:
        values = set(np.unique(mask).tolist())
        if not (values <= {0, 1} or values <= {0, 255}):
            shown = sorted(values)[:12]
            raise BadInput(f"the mask has values {shown}{' ...' if len(values) > 12 else ''}: an instance-id image "
                           "(NOCS: 255 = background)? Pick the object with --instance ID (instance=ID); a binary "
                           "mask must be {0, 1} or {0, 255}")  # fmt: skip
        mask = mask > 0
    K = np.asarray(K, dtype=np.float64)
    if K.shape == (4,):
        from .geometry import intrinsics

        K = intrinsics(*K)
    if K.shape != (3, 3):
        raise BadInput(f"K must be (3, 3) or fx, fy, cx, cy, got shape {K.shape}")
    if k_convention not in ("opencv", "legau"):
        raise BadInput(f"k_convention must be 'opencv' or 'legau', got {k_convention!r}")
    if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise BadInput(f"K must be finite with positive focal lengths, got fx, fy, cx, cy = {K[0, 0]}, {K[1, 1]}, "
                       f"{K[0, 2]}, {K[1, 2]}")  # fmt: skip
    if not (0 <= K[0, 2] <= W and 0 <= K[1, 2] <= H):
        raise BadInput(f"the principal point ({K[0, 2]:g}, {K[1, 2]:g}) lies outside the {W} x {H} frame: "
                       "intrinsics in the wrong order? --intrinsics is fx,fy,cx,cy (e.g. 577.5,577.5,319.5,239.5)")  # fmt: skip
    return rgb, depth, mask, opencv_to_ours(K) if k_convention == "opencv" else K


def predict_frame(model, rgb, depth, mask, K, category: str, *, depth_scale: float = 1.0,
                  instance: int | None = None, k_convention: str = "opencv", pose_from: str = "auto", seed: int = 0,
                  crop_size: int = 64, context: float = CROP_CONTEXT, refine=0, robust: bool = True) -> Prediction:  # fmt: skip
    """Pose, size, NOCS and Gaussians of one object in a full RGB-D frame.

    The points come only from the mask's pixels that pass the sensor filter (sensor.robust_point_mask: a valid
    depth; in the mask's 4 px edge band, only pixels depth-continuous with the object; no region too far behind
    it or too large for the category; none on the table's or the wall's plane beside it); `filter` reports how
    many frame pixels each rule dropped. The whole mask still frames the crop and is what refinement compares with.
    robust=False turns the filter off (every mask pixel with a valid depth is a point: what bench-robust
    compares against).

    The inputs follow the sensors' conventions (frame_inputs: uint8/uint16/float rgb, depth x depth_scale in
    metres, a 0/1, 0/255 or instance-id mask with `instance`, K in the OpenCV convention by default). The
    object is cropped by the crop rule (crop_box: a square centred on the mask's bounding box, CROP_CONTEXT =
    1.5 x its longer side), resized to crop_size (the model's training crop, 64) nearest-neighbour, with the
    crop's K from geometry.crop_intrinsics, and predicted as `predict` does. R, t and size are in the frame's
    camera, metres (the crop is the same camera, so no change of frame is needed). refine: as in `predict`. `crop` holds x0, y0, side
    (frame pixels, pixel (i, j) covering [i, i + 1) x [j, j + 1)) and the crop's K (this project's convention).
    """
    from .sensor import robust_point_mask

    rgb, depth, mask, K = frame_inputs(rgb, depth, mask, K, depth_scale, instance, k_convention)
    check_depth_units(depth, mask)
    if robust:
        keep, report = robust_point_mask(depth, mask, K, category)  # the pixels that may become points (sensor.py)
    else:
        keep, report = mask, None
    check_plausible_scale(depth, keep & mask, K, category, depth_scale)
    c = crop_frame(rgb, depth, mask, K, crop_size, context, point_mask=keep)
    pp_sides = float(np.hypot(c["K"][0, 2] - crop_size / 2, c["K"][1, 2] - crop_size / 2)) / crop_size
    if pp_sides > MAX_PP_SIDES:  # not an error here (the K is ours), but outside what the model was trained on
        warn(
            f"the object is {pp_sides:.1f} crop sides off the optical axis (training crops: at most 2.7): small "
            "and far from the image centre, outside the training distribution"
        )
    pred = predict(model, c["rgb"], c["depth"], c["mask"], c["K"], category, pose_from=pose_from, seed=seed,
                   check_principal_point=False, refine=refine, point_mask=c["point_mask"])  # fmt: skip
    pred.crop = {k: c[k] for k in ("x0", "y0", "side", "K")}
    pred.filter = report
    return pred


def frame_figure(pred: Prediction, rgb, K, title: str = "", nocs_map=None):
    """The full frame with the crop square and the predicted box and axes (K: the frame's, this project's
    convention), and beside it the crop's NOCS map if given (`dense_nocs` of the crop). Returns a bare
    matplotlib Figure (no pyplot: nothing switches the caller's backend)."""
    from matplotlib.figure import Figure
    from matplotlib.patches import Rectangle

    from . import viz

    rgb = np.asarray(rgb)
    rgb = rgb / 65535 if rgb.dtype == np.uint16 else rgb
    H, W = rgb.shape[:2]
    w, h = 6.4 * min(1.0, W / max(H, W)), 6.4 * min(1.0, H / max(H, W))
    fig = Figure(figsize=(w + (h if nocs_map is not None else 0), h))
    axes = fig.subplots(1, 2 if nocs_map is not None else 1, squeeze=False)[0]
    ax = axes[0]
    ax.imshow(rgb, interpolation="nearest")
    if pred.crop is not None:
        x0, y0, side = pred.crop["x0"], pred.crop["y0"], pred.crop["side"]
        ax.add_patch(Rectangle((x0, y0), side, side, fill=False, ec="cyan", lw=1, ls="--"))
    viz.draw_pose(ax, pred.R, pred.t, pred.size, K, colour="magenta")
    ax.set_xlim(0, W), ax.set_ylim(H, 0), ax.axis("off")
    ax.set_title(title or f"{pred.category}: predicted box and axes (crop dashed)", fontsize=9)
    if nocs_map is not None:
        _show_nocs(axes[1], nocs_map, "predicted NOCS map of the crop")
    fig.tight_layout()
    return fig


def _show_nocs(ax, nocs_map, title: str) -> None:
    """A NOCS map (H, W, 3), NaN where there is none, as colour (x red, y green, z blue) on white."""
    ok = np.isfinite(nocs_map).all(-1)
    ax.imshow(np.where(ok[..., None], np.clip(np.nan_to_num(nocs_map), 0, 1), 1.0), interpolation="nearest")
    ax.set_title(title, fontsize=8)
    ax.axis("off")


def read_image(path, what: str) -> np.ndarray:
    """An image file as an array: PNG/JPEG/TIFF through skimage.io.imread (16-bit PNGs stay integers, where
    matplotlib.image.imread would rescale them to [0, 1]), or a .npy array."""
    path = Path(path)
    if not path.exists():
        raise MissingFile(f"{what}: no file {path}")
    try:
        if path.suffix.lower() == ".npy":
            return np.load(path)
        from skimage.io import imread

        return np.asarray(imread(path))
    except Exception as e:  # noqa: BLE001 (any reader failure means: not a readable image)
        raise BadInput(f"{what}: cannot read {path} as an image ({type(e).__name__}: {str(e)[:120]})") from e


def parse_intrinsics(text: str) -> np.ndarray:
    """--intrinsics: "fx,fy,cx,cy" or a file holding a 3 x 3 K (.npy, .json, or text) -> (3, 3), as given."""
    from .geometry import intrinsics

    p = Path(text)
    if p.exists():
        try:
            K = np.load(p) if p.suffix == ".npy" else np.array(json.loads(p.read_text())) if p.suffix == ".json" \
                else np.loadtxt(p)  # fmt: skip
        except Exception as e:  # noqa: BLE001
            raise BadInput(f"--intrinsics: cannot read a 3 x 3 K from {p} ({type(e).__name__})") from e
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3):
            raise BadInput(f"--intrinsics: {p} holds shape {K.shape}, not a 3 x 3 K")
        return K
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != 4:
        raise BadInput(f"--intrinsics must be fx,fy,cx,cy (pixels, OpenCV convention) or a K file, got {text!r}")
    if not all(np.isfinite(values)) or values[0] <= 0 or values[1] <= 0:
        raise BadInput(f"--intrinsics {text!r}: the focal lengths fx, fy must be finite and > 0 and cx, cy finite "
                       "(fx,fy,cx,cy in pixels, e.g. 577.5,577.5,319.5,239.5)")  # fmt: skip
    return intrinsics(*values)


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
def render_prediction(pred: Prediction, viewmats, Ks, res: int, depth: bool = False):
    """(V, res, res, 3) renders of the predicted Gaussians (black background) from the given canonical views; with
    depth=True also their expected depth and alpha, (V, res, res) each: (rgb, depth, alpha)."""
    from .splat import rasterize

    if pred.gaussians is None:
        raise ValueError("this model has no Gaussian field (use_field=False): nothing to render")
    g = {k: torch.as_tensor(v) for k, v in pred.gaussians.items() if v is not None}
    V = len(viewmats)
    rep = lambda x: x[None].expand(V, *x.shape)  # noqa: E731
    r = rasterize(rep(g["means"]), rep(g["quats"]), rep(g["scales"]), rep(g["opacities"]), rep(g["colors"]),
                  torch.as_tensor(viewmats, dtype=torch.float32), torch.as_tensor(Ks, dtype=torch.float32), res, res)  # fmt: skip
    rgb = r.color.clamp(0, 1).numpy()
    return (rgb, r.depth.numpy(), r.alpha.numpy()) if depth else rgb


def prediction_figure(pred: Prediction, rgb, K, truth: dict | None = None, views=None, title: str = "",
                      nocs_map=None):  # fmt: skip
    """A figure: the crop with the predicted (and true) box and axes, the predicted NOCS map (and the true
    one), and the Gaussians rendered from two canonical views (beside the true views if given).

    nocs_map: the predicted NOCS of the crop's pixels (H, W, 3), NaN elsewhere (`dense_nocs`); without it the
    panel shows the NOCS at pred's N points only, and says so. truth: optional {"R", "t", "size", "nocs"
    (H, W, 3) map (NaN off the object) or (N, 3) at pred's points}; views: optional (viewmats (2, 4, 4),
    Ks (2, 3, 3), true images (2, h, w, 3) or None, res[, true depths (2, h, w) canonical units, 0 off the
    object]). With the true depths a second row shows, per view, the true depth, the Gaussians' expected depth
    where their alpha > 0.5 (one colour scale) and |difference| inside the true mask. Returns a bare matplotlib
    Figure (no pyplot).
    """
    from matplotlib.figure import Figure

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
    true_depth = views[4] if has_g and views and len(views) > 4 else None
    fig = Figure(figsize=(2.6 * n_cols, 3.0 if true_depth is None else 5.8))
    grid = fig.subplots(1 if true_depth is None else 2, n_cols, squeeze=False)
    axes = grid[0]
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
    panels = (
        [("predicted NOCS map", nocs_map)] if nocs_map is not None else [("predicted NOCS, sampled points", pred.nocs)]
    )
    if truth is not None and "nocs" in truth:
        panels.append(("true NOCS map" if np.ndim(truth["nocs"]) == 3 else "true NOCS, sampled points", truth["nocs"]))
    for name, nocs in panels:
        if np.ndim(nocs) == 2:  # (N, 3) at the points: paint their pixels only
            img = np.full((H, W, 3), np.nan)
            c = np.floor(pred.uv).astype(int)
            img[c[:, 1].clip(0, H - 1), c[:, 0].clip(0, W - 1)] = nocs
            nocs = img
        _show_nocs(axes[k], nocs, name)
        k += 1
    if has_g:
        vm, Ks, true_imgs, res = views[:4] if views else (*canonical_cameras(2, 64), None, 64)
        imgs, depth, alpha = render_prediction(pred, vm, Ks, res, depth=True)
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
    if true_depth is not None:
        _depth_row(grid[1], np.asarray(true_depth), depth, alpha)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return fig


def _depth_row(axes, true_depth, depth, alpha) -> None:
    """Per view: true depth, the field's expected depth (alpha > 0.5), |difference| in the true mask (canonical
    units, object diagonal 1); the first two share one colour scale; unused axes are hidden."""
    k = 0
    for v in range(len(true_depth)):
        mask = true_depth[v] > 0
        shown = np.where(alpha[v] > 0.5, depth[v], np.nan)
        lo, hi = np.nanmin(true_depth[v][mask]), np.nanmax(true_depth[v][mask])
        err = np.where(mask & (alpha[v] > 0.5), np.abs(depth[v] - true_depth[v]), np.nan)
        top = float(np.nanmax(err)) if np.isfinite(err).any() else 0.1  # the scale holds every error shown
        for title, img, kw in ((f"true depth, view {v}", np.where(mask, true_depth[v], np.nan), dict(vmin=lo, vmax=hi)),
                               (f"field's depth, view {v}", shown, dict(vmin=lo, vmax=hi)),
                               (f"|error|, mean {np.nanmean(err):.3f}", err, dict(vmin=0, vmax=top, cmap="magma"))):  # fmt: skip
            im = axes[k].imshow(img, interpolation="nearest", **kw)
            axes[k].set_title(title, fontsize=8)
            axes[k].axis("off")
            if k % 3 != 0:  # the shared depth scale beside the field's depth, the error's own beside the error
                cb = axes[k].figure.colorbar(im, ax=axes[k], fraction=0.046, pad=0.02)
                cb.ax.tick_params(labelsize=7)
                cb.set_label("canonical units", fontsize=7)
            k += 1
    for ax in axes[k:]:
        ax.axis("off")


def save_figure(fig, path) -> None:
    """Save a figure atomically (temp file, os.replace)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path) as f:
        fig.savefig(f, format=path.suffix.lstrip(".") or "png", dpi=100)


# --- command line -----------------------------------------------------------------------------------------


def main(argv=None) -> int:
    """`python -m legau_min predict`: pose, size, NOCS and Gaussians for one RGB-D crop or one object in a full
    frame (--rgb --depth --mask --intrinsics --category), with a figure."""
    from .checkpoints import SHIPPED_CHECKPOINT

    ap = ArgumentParser(prog="python -m legau_min predict", description=main.__doc__)
    ap.add_argument("--checkpoint", default=str(SHIPPED_CHECKPOINT), help="default: data_samples/legau_small.pt")
    ap.add_argument("--rgb", default=None, help="a full frame: colour image (PNG/JPEG, uint8 or uint16, or .npy)")
    ap.add_argument("--depth", default=None,
                    help="with --rgb: depth image (8/16-bit PNG, NOCS CAMERA's 3-channel G x 256 + R, or a .npy "
                         "float array), times --depth-scale")  # fmt: skip
    ap.add_argument("--mask", default=None,
                    help="with --rgb: object mask, {0, 1} or {0, 255}; an instance-id image needs --instance")  # fmt: skip
    ap.add_argument("--instance", type=int, default=None, help="with --mask: the object's instance id in the mask")
    ap.add_argument("--intrinsics", default=None,
                    help="with --rgb: fx,fy,cx,cy of the frame in pixels, OpenCV convention (pixel centres at "
                         "integers: NOCS CAMERA's are 577.5,577.5,319.5,239.5), or a file with the 3 x 3 K")  # fmt: skip
    ap.add_argument("--depth-scale", type=float, default=1.0,
                    help="metres per depth unit (default 1: metres; 0.001 for millimetre PNGs)")  # fmt: skip
    ap.add_argument("--input", default=None,
                    help="or: a crop .npz with rgb (H, W, 3), depth (H, W) metres, mask (H, W), K (3, 3) of the "
                         "crop in this project's convention (pixel centres at i + 0.5)")  # fmt: skip
    ap.add_argument("--category", default=None, help="the object's category (required with --rgb and --input)")
    ap.add_argument("--data", default=None, help="or: a dataset root (default data_samples/legau_samples) and --index")
    ap.add_argument("--split", default="val", help="with --data: the split (default %(default)s)")
    ap.add_argument("--index", type=int, default=0, help="with --data: the sample's index (default %(default)s)")
    ap.add_argument("--pose-from", default="auto",
                    help="head (regressed), nocs (RANSAC Umeyama on the NOCS), nocs_weighted, fused (the NOCS "
                         "confidences; estimators.py) or auto, what the checkpoint records (default %(default)s)")  # fmt: skip
    ap.add_argument("--seed", type=int, default=0, help="which points are drawn, and the RANSAC's seed (default 0)")
    ap.add_argument("--refine", type=refine_arg, default=0,
                    help="test-time refinement steps N through the field, or 'auto': the checkpoint's recommended "
                         "refinement (default 0 = none; data_samples/results/refinement.md)")  # fmt: skip
    ap.add_argument("--json", default=None, help="also write the prediction record (R, t, size, ...) to this file")
    ap.add_argument("--out", default="legau_predict", help="output folder (default ./legau_predict)")
    ap.add_argument("--ply", action="store_true", help="also write the Gaussians as a 3DGS .ply (features as feat_*)")
    add_threads_arg(ap)
    add_device_arg(ap)
    a = ap.parse_args(argv)
    from .files import check_writable_dir, check_writable_file

    check_writable_dir(a.out, "--out")  # before the work: a bad output path fails now, and leaves nothing
    if a.json:
        check_writable_file(a.json, "--json")
    if a.pose_from != "auto":
        from .estimators import check_pose_from

        check_pose_from(a.pose_from)  # a typo is answered before the checkpoint is read
    a.threads = use_threads(a.threads)
    device = resolve_device(a.device)
    # on a GPU the model is read to the CPU (whatever device wrote it) and moved; on a CPU predict() reads it
    # after checking the inputs, so a wrong input is reported before a slow load
    model = load_model(a.checkpoint).to(device)
    truth, frame = None, None
    if a.rgb:
        missing = [f"--{k}" for k in ("depth", "mask", "intrinsics", "category") if getattr(a, k) is None]
        if missing:
            raise BadInput(f"--rgb (a full frame) needs {', '.join(missing)} too")
        K = parse_intrinsics(a.intrinsics)  # first: a typo in a number is answered before images are read
        rgb, depth, mask = (read_image(getattr(a, k), f"--{k}") for k in ("rgb", "depth", "mask"))
        p = predict_frame(model, rgb, depth, mask, K, a.category, depth_scale=a.depth_scale,
                          instance=a.instance, pose_from=a.pose_from, seed=a.seed, refine=a.refine)  # fmt: skip
        category, frame = a.category, (rgb, opencv_to_ours(K))
        c = crop_frame(*frame_inputs(rgb, depth, mask, K, a.depth_scale, a.instance))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # predict_frame has warned about the same pixels
            crop_nocs = dense_nocs(model, c["rgb"], c["depth"], c["mask"], c["K"], category, seed=a.seed,
                                   check_principal_point=False)  # fmt: skip
    else:
        if a.input:
            if a.category is None:
                raise BadInput("--input needs --category NAME")
            if not Path(a.input).exists():
                raise MissingFile(f"--input: no file {a.input}")
            with np.load(a.input) as f:
                missing = [k for k in ("rgb", "depth", "mask", "K") if k not in f.files]
                if missing:
                    raise BadInput(f"{a.input} lacks {missing}; it needs rgb, depth, mask and K")
                rgb, depth, mask, K = (f[k] for k in ("rgb", "depth", "mask", "K"))
            depth = depth * a.depth_scale
            category = a.category
        else:
            from .categories import CATEGORY_NAMES
            from .data import DEPTH_UNIT, NOCS_UNIT, SAMPLES_DIR, LegauDataset

            ds = LegauDataset(a.data or SAMPLES_DIR, a.split)
            if not 0 <= a.index < len(ds):
                raise BadInput(f"--index {a.index} is out of range: split {a.split!r} of {ds.root.parent} has "
                               f"{len(ds)} samples (0..{len(ds) - 1})")  # fmt: skip
            rec = ds.record(a.index)
            rgb, depth, mask, K = rec["rgb"], rec["depth"] * DEPTH_UNIT, rec["mask"], rec["K"]
            category = CATEGORY_NAMES[int(ds.instances["category_id"][rec["instance"]])]
            if a.category is not None and a.category != category:
                raise BadInput(f"sample {a.index} is a {category}, not a {a.category}")
            true_nocs = np.where(rec["mask"][..., None], rec["nocs"] * NOCS_UNIT, np.nan)
            truth = {"R": rec["R"], "t": rec["t"], "size": rec["size"], "nocs": true_nocs}
        p = predict(model, rgb, depth, mask, K, category, pose_from=a.pose_from, seed=a.seed, refine=a.refine)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # predict has warned about the same pixels
            crop_nocs = dense_nocs(model, rgb, depth, mask, K, category, seed=a.seed)
    np.set_printoptions(precision=4, suppress=True)
    how = f", refined {p.refine} steps ({'moved' if p.refined else 'unchanged: no better fit'})" if p.refine else ""
    if p.filter is not None:
        from .sensor import describe

        print(f"{category}: pose from {p.pose_from}{how}; {describe(p.filter)}")
    else:
        print(f"{category}: pose from {p.pose_from}{how}, {p.n_valid} valid depth pixels ({p.n_dropped} dropped)")
    print(f"  R =\n{p.R}\n  t (m) = {p.t}\n  size (m) = {p.size}")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    rec = {
        "category": category,
        "pose_from": p.pose_from,
        "refine": p.refine,
        "refined": p.refined,
        "R": p.R.tolist(),
        "t": p.t.tolist(),
        "size": p.size.tolist(),
    }
    if p.crop is not None:
        rec["crop"] = {"x0": p.crop["x0"], "y0": p.crop["y0"], "side": p.crop["side"], "K": p.crop["K"].tolist()}
    if p.filter is not None:
        rec["points"] = p.filter  # frame pixels of the mask kept, and why the others were dropped (sensor.py)
    for path in [out / "prediction.json"] + ([Path(a.json)] if a.json else []):
        with atomic_write(path, "w") as f:
            json.dump(rec, f, indent=1)
    if frame is not None:
        fig = frame_figure(p, frame[0][..., :3], frame[1], title=f"{category}, pose from {p.pose_from}",
                           nocs_map=crop_nocs)  # fmt: skip
        figures = [("predict.png", fig)]
    else:
        fig = prediction_figure(p, rgb, K, truth, title=f"{category}, pose from {p.pose_from}", nocs_map=crop_nocs)
        figures = [("predict.png", fig)]
    for name, fig in figures:
        save_figure(fig, out / name)
    print(f"wrote {out / 'prediction.json'}{' and ' + a.json if a.json else ''} and {out / 'predict.png'}")
    if a.ply and p.gaussians is not None:
        from .ply import save_ply

        g = p.gaussians
        cols = g["colors"] if g["features"] is None else np.concatenate([g["colors"], g["features"]], 1)
        save_ply(out / "gaussians.ply", g["means"], g["quats"], g["scales"], g["opacities"], cols)
        print(f"wrote {out / 'gaussians.ply'} (Gaussians in the canonical frame: bounding-box diagonal 1, "
              "centred, y up; multiply by the object's diagonal for metres)")  # fmt: skip
    return 0
