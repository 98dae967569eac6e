"""Synthetic samples, the on-disk dataset, and the `Batch` that the model and the losses read.

One *sample* is one observed crop of one *instance* (a procedural shape, `shapes.make_object(category, seed)`):

1. Pose. The instance gets a metric scale (its bounding-box diagonal, uniform in the category's range) and a
   pose in front of a 640 x 480 camera (f = 600 px). Default, tabletop-like: any rotation about the object's up
   axis, then a tilt toward the camera by an elevation uniform in [5, 60] deg, with a roll of at most
   +-10 deg (`full_so3=True`: uniform rotations instead). Distance uniform in [0.45, 1.0] m, image position
   uniform in the central 60 % of the frame. The elevation is measured from the optical axis, not from the
   line of sight: an object high in the frame (up to 13.5 deg above the axis) at a low elevation is seen
   slightly from below: 2.5 % of the 15,360 training samples of data/legau_small (the ray to the object's centre
   runs along its up axis; a known quirk of the shipped data, kept so that the
   shipped samples and checkpoint stay reproducible).
2. Crop. A square around the projected bounding box (side x 1.15-1.35, centre jittered by 5 %) is rendered
   *directly* at 64 x 64 through the crop's intrinsics (`geometry.crop_intrinsics`), so there is no resampling.
3. Occlusion (on by default in 30 % of samples): a half-plane occluder in front of the object (2-10 cm nearer
   than its nearest point) enters from a random direction and hides a fraction uniform in [0.1, 0.4] of the
   object's pixels. Occluded pixels get the occluder's colour and depth and leave the visible mask.
4. Depth noise (on by default): Gaussian, sigma 1.5 mm, on every measured pixel; the background has no depth (0).
5. Points. N = 1024 pixels of the *visible* mask (with replacement when fewer are visible) are back-projected
   with the noisy depth at their pixel centres: `points` (camera metres), `uv` (crop pixels), and their NOCS.
6. A pose is redrawn when fewer than `min_visible` pixels stay visible; after 50 tries the sampler raises.

The canonical multi-view supervision is rendered once per instance: V views (8 by default) of the canonical
object (diagonal 1, NOCS frame) at 32 x 32 from cameras on a Fibonacci sphere around it at distance 2.

On disk (`make_dataset`, `python -m legau_min make-data`), a split is a folder of one .npy file per field,
memory-mapped when read, in compact dtypes (uint8 colour, uint16 depth in 0.1 mm, uint16 NOCS in 1/65535, the
point pixels as uint16 indices): about 50 KB per sample, so a 30k-sample set is 1.5 GB on disk and only the
pages a batch touches are read.

Splits and their shape seeds (`SPLITS`): train/ uses shape seeds 0 + i, val/ (held out, for validation and model
selection) 1,000,000 + i, and the optional test/ (held out, scored once at the end, never tuned on)
2,000,000 + i, so no shape of one split occurs in another. Each split also draws its samples from its own stream
(the split code in the sample seed), so adding a test split leaves the train/ and val/ bytes unchanged.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import time
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import numpy as np
import torch

from .categories import CATEGORY_NAMES, HELD_OUT_SEED_OFFSET, category_id, get_category, sample_symmetry
from .errors import ArgumentParser, BadFile, BadInput, MissingFile, UserError
from .geometry import crop_intrinsics, intrinsics, look_at, random_rotation, rot_x, rot_y, rot_z
from .render import render_mesh


@dataclass
class Batch:
    """One mini-batch of observed crops plus their ground truth and canonical supervision.

    B samples, crop H x W (64 x 64 by default), N points (1024), V supervision views of h x w (32 x 32),
    T text prompts of D dims (4 x 384). All tensors are float32 unless said otherwise.
    """

    # --- the observation (what the network may read) ---
    rgb: torch.Tensor  # (B, 3, H, W) crop colour in [0, 1] (occluders and background included)
    depth: torch.Tensor  # (B, 1, H, W) metres, noisy, 0 where there is no measurement
    mask: torch.Tensor  # (B, 1, H, W) bool, the *visible* object (occluded pixels excluded)
    K: torch.Tensor  # (B, 3, 3) intrinsics of the crop, pixels (README, "Conventions")
    points: torch.Tensor  # (B, N, 3) camera-frame metres, back-projected from the noisy depth in the mask
    uv: torch.Tensor  # (B, N, 2) continuous crop pixel coordinates of each point (pixel centre = i + 0.5)
    category_id: torch.Tensor  # (B,) int64 index into categories.CATEGORY_NAMES
    text_emb: torch.Tensor  # (B, T, D) sentence embeddings of the category's T prompts (prompt 0 = paper's)
    # --- ground truth ---
    nocs: torch.Tensor  # (B, N, 3) NOCS of each point, in [0, 1] (canonical coordinate + 0.5)
    R: torch.Tensor  # (B, 3, 3) rotation, object (canonical) to camera: x_cam = R (s x_nocs_centred) + t
    t: torch.Tensor  # (B, 3) translation, metres: the camera-frame position of the bounding-box centre
    size: torch.Tensor  # (B, 3) bounding-box side lengths, metres
    scale: torch.Tensor  # (B,) metres per canonical unit = the metric bounding-box diagonal
    sym: list[str]  # B cutoop symmetry labels ("none", "y-cone"; a mug with its handle hidden is "y-cone")
    handle_visible: torch.Tensor  # (B,) bool: a mug's handle is visible in the crop (True for non-mugs)
    instance_id: torch.Tensor  # (B,) int64 index of the instance within its split
    # --- canonical multi-view supervision (the object at diagonal 1, NOCS frame, canonical units) ---
    sup_rgb: torch.Tensor  # (B, V, 3, h, w) in [0, 1], background 0
    sup_depth: torch.Tensor  # (B, V, 1, h, w) canonical units (z in the view's camera), 0 where empty
    sup_mask: torch.Tensor  # (B, V, 1, h, w) bool
    sup_viewmat: torch.Tensor  # (B, V, 4, 4) canonical-to-camera, OpenCV axes
    sup_K: torch.Tensor  # (B, V, 3, 3) intrinsics of the supervision views, pixels
    surface: torch.Tensor | None = None  # (B, 2048, 3) the instance's true-surface points, canonical (the 3D target)
    point_on_object: torch.Tensor | None = None  # (B, N) bool: the point's pixel is in the true visible mask
    # (False only where a training artefact, DataConfig.mask_artefacts, made the mask bleed: no NOCS target there)

    def to(self, device) -> Batch:
        """A copy with every tensor moved to `device`."""
        return Batch(
            **{
                f.name: (v.to(device) if isinstance(v := getattr(self, f.name), torch.Tensor) else v)
                for f in fields(self)
            }
        )

    def __len__(self) -> int:
        return self.rgb.shape[0]


# --- the sample distribution ----------------------------------------------------------------------------


@dataclass
class DataConfig:
    """How samples are drawn. Defaults are the project's default sample distribution."""

    crop: int = 64  # crop side in pixels (H = W)
    n_points: int = 1024  # points per sample (N)
    sup_views: int = 8  # canonical supervision views per instance (V)
    sup_res: int = 32  # supervision render side in pixels (h = w)
    sup_distance: float = 2.0  # supervision camera distance from the canonical origin, canonical units
    occlusion: float = 0.3  # fraction of samples with an occluder (0 turns occlusion off)
    occluded_range: tuple[float, float] = (0.1, 0.4)  # fraction of the object an occluder hides
    depth_noise: float = 0.0015  # depth noise sigma in metres (0 turns it off)
    full_so3: bool = False  # uniform rotations instead of the tabletop distribution
    elevation_deg: tuple[float, float] = (5.0, 60.0)  # tabletop: camera elevation above the object's horizon
    max_roll_deg: float = 10.0  # tabletop: camera roll about its optical axis
    distance: tuple[float, float] = (0.45, 1.0)  # camera-to-object distance, metres
    camera: tuple[int, int, float] = (640, 480, 600.0)  # full frame width, height, focal length (px)
    crop_scale: tuple[float, float] = (1.15, 1.35)  # crop side / projected bounding-box side
    diag: float | None = None  # a fixed metric bounding-box diagonal (metres) instead of the category's range
    min_visible: int = 40  # fewest visible pixels a sample may have (else the pose is redrawn)
    handle_min_pixels: int = 3  # a mug's handle counts as visible with at least this many visible pixels
    # --- real masks and depth, for the training split only (make_dataset leaves val and test exact); off in the
    # shipped recipe: on val they cost IoU75 and did not add robust frames (data_samples/results/real_frames.md) ---
    mask_artefacts: float = 0.0  # fraction of samples whose points come from a dilated, eroded or shifted mask
    mask_artefact_px: int = 2  # ... by 1 to this many crop pixels (a frame's 3 px is about 1.3 px of a 64 px crop)
    depth_holes: float = 0.0  # fraction of samples with depth holes (blobs over 0-20 % of the mask, and the edges)
    hole_edge_px: int = 1  # ... the edges: every pixel within this many crop pixels of the silhouette (a frame's 3)

    def __post_init__(self):
        if not 0 <= self.occlusion <= 1:
            raise ValueError(f"occlusion is a fraction of samples in [0, 1], got {self.occlusion}")
        for name in ("mask_artefacts", "depth_holes"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"{name} is a fraction of samples in [0, 1], got {getattr(self, name)}")
        if self.hole_edge_px < 1:
            raise ValueError(f"hole_edge_px must be >= 1 (crop pixels), got {self.hole_edge_px}")
        if self.mask_artefact_px < 1:
            raise ValueError(f"mask_artefact_px must be >= 1 (crop pixels), got {self.mask_artefact_px}")
        if self.depth_noise < 0:
            raise ValueError(f"depth_noise is a standard deviation in metres (>= 0), got {self.depth_noise}")
        if self.diag is not None and not (np.isfinite(self.diag) and self.diag > 0):
            raise ValueError(f"diag is a bounding-box diagonal in metres (> 0), got {self.diag}")
        if self.crop > 255:
            raise ValueError(f"crop must be <= 255 (point pixels are stored as uint16 flat indices), got {self.crop}")
        if self.crop < 8 or self.n_points < 1 or self.sup_views < 1 or self.sup_res < 4:
            raise ValueError("crop >= 8, n_points >= 1, sup_views >= 1 and sup_res >= 4 are required")


DEPTH_UNIT = 1e-4  # metres per stored depth step (uint16: 0.1 mm steps, up to 6.5 m)
NOCS_UNIT = 1 / 65535  # NOCS per stored step (uint16)


def fibonacci_directions(n: int) -> np.ndarray:
    """(n, 3) unit vectors spread evenly over the sphere (a Fibonacci lattice)."""
    i = np.arange(n) + 0.5
    y = 1 - 2 * i / n
    r = np.sqrt(1 - y * y)
    phi = np.pi * (3 - np.sqrt(5)) * i
    return np.stack([r * np.cos(phi), y, r * np.sin(phi)], 1)


def supervision_views(mesh, cfg: DataConfig) -> dict:
    """Render the canonical object from `cfg.sup_views` cameras on a sphere (canonical units, background 0).

    Returns rgb (V, h, w, 3) uint8, depth (V, h, w) float16, mask (V, h, w) bool, viewmat (V, 4, 4) float32
    (canonical-to-camera), K (V, 3, 3) float32.
    """
    V, res, d = cfg.sup_views, cfg.sup_res, cfg.sup_distance
    # The bounding sphere (radius 0.5) fills 90 % of the half-width.
    f = (res / 2) * 0.9 / np.tan(np.arcsin(0.5 / d))
    K = intrinsics(f, f, res / 2, res / 2)
    out = {k: [] for k in ("rgb", "depth", "mask", "viewmat", "K")}
    for eye in fibonacci_directions(V) * d:
        M = look_at(eye)
        r = render_mesh(mesh, M[:3, :3], M[:3, 3], K, res, res)
        out["rgb"].append(np.round(r["rgb"] * 255).astype(np.uint8))
        out["depth"].append(r["depth"].astype(np.float16))
        out["mask"].append(r["mask"])
        out["viewmat"].append(M.astype(np.float32))
        out["K"].append(K.astype(np.float32))
    return {k: np.stack(v) for k, v in out.items()}


def _tabletop_rotation(rng, cfg: DataConfig) -> np.ndarray:
    """Object-to-camera rotation: yaw about the object's up axis, then elevation and roll of the camera."""
    if cfg.full_so3:
        return random_rotation(rng)
    yaw = rng.uniform(0, 2 * np.pi)
    elev = np.radians(rng.uniform(*cfg.elevation_deg))
    roll = np.radians(rng.uniform(-cfg.max_roll_deg, cfg.max_roll_deg))
    upright = rot_x(np.pi)  # object +y (up) -> camera -y (image up), object +z -> camera -z (toward us)
    # Looking down at the object by `elev` = tilting the object's top toward the camera (about camera x).
    return rot_z(roll) @ rot_x(elev) @ upright @ rot_y(yaw)


def _background(rng, H, W) -> np.ndarray:
    """(H, W, 3) float: a random base colour, a linear gradient and mild noise (a plain, uninformative scene)."""
    base = rng.uniform(0.1, 0.9, 3)
    g = rng.normal(0, 0.15, 3)
    ramp = np.linspace(-0.5, 0.5, W)[None, :, None] * np.cos(rng.uniform(0, np.pi)) + np.linspace(-0.5, 0.5, H)[
        :, None, None
    ] * np.sin(rng.uniform(0, np.pi))
    img = base + ramp * g + rng.normal(0, 0.02, (H, W, 3))
    return np.clip(img, 0, 1)


def _real_mask_and_depth(depth, visible, K, R, t, size, rng, cfg: DataConfig):
    """A training crop as a real sensor and detector give it -> (the mask the points come from, the depth).

    The background gets the depth of a table under the object and a wall behind it (sensor.add_background), so
    that what a bleeding mask drags in lies where it would; then, with probability cfg.mask_artefacts, the mask is
    dilated, eroded or shifted by 1..mask_artefact_px pixels (one kind, drawn), and with probability
    cfg.depth_holes the depth loses 0-20 % of the mask's pixels in blobs and every pixel within cfg.hole_edge_px of
    the silhouette (sensor.apply_artefact). The ground truth stays exact: the stored mask and NOCS are the true
    visible ones, and a point on a pixel outside the true mask has no NOCS target (Batch.point_on_object).
    """
    from .sensor import add_background, apply_artefact

    S = visible.shape[0]
    ids = np.where(depth > 0, 1, 255).astype(np.uint8)  # the object and any occluder: rendered
    depth = add_background(depth, ids, K, {"R": R, "t": t, "size": size}, rng)
    mask = visible
    if rng.uniform() < cfg.mask_artefacts:
        kind = ("dilate", "erode", "shift")[int(rng.integers(3))]
        _, mask = apply_artefact(depth, visible, kind, int(rng.integers(1, cfg.mask_artefact_px + 1)), rng)
    if rng.uniform() < cfg.depth_holes:
        depth, _ = apply_artefact(depth, visible, "holes", float(rng.uniform(0.0, 0.2)), rng, cfg.hole_edge_px)
    assert mask.shape == (S, S)
    return mask, depth


def make_sample(mesh, category: str, rng: np.random.Generator, cfg: DataConfig) -> dict:
    """Draw one observed crop of `mesh` (canonical, diagonal 1) as a compact record (what the dataset stores).

    Returns rgb (H, W, 3) uint8, depth (H, W) uint16 [DEPTH_UNIT m], mask (H, W) bool (visible), nocs (H, W, 3)
    uint16 [NOCS_UNIT], pix (N,) uint16 flat indices of the sampled points' pixels, K (3, 3), R (3, 3), t (3,),
    size (3,), scale () float32, handle_visible bool, occluded (fraction of the object hidden) float32.
    """
    cat = get_category(category)
    Wf, Hf, ff = cfg.camera
    K_full = intrinsics(ff, ff, Wf / 2, Hf / 2)
    S = cfg.crop
    extents = mesh.extents
    for _ in range(50):
        scale = rng.uniform(*cat.diag_range)  # drawn even when fixed, so the rest of the stream stays the same
        scale = scale if cfg.diag is None else cfg.diag
        R = _tabletop_rotation(rng, cfg)
        dist = rng.uniform(*cfg.distance)
        u0, v0 = rng.uniform(0.2, 0.8) * Wf, rng.uniform(0.2, 0.8) * Hf
        t = np.array([(u0 - K_full[0, 2]) / ff, (v0 - K_full[1, 2]) / ff, 1.0]) * dist
        # Square crop around the projected bounding box.
        corners = (np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T * extents / 2) * scale
        cam = corners @ R.T + t
        if np.any(cam[:, 2] <= 0.05):
            continue
        uv = cam[:, :2] / cam[:, 2:] * ff + K_full[:2, 2]
        lo, hi = uv.min(0), uv.max(0)
        side = (hi - lo).max() * rng.uniform(*cfg.crop_scale)
        centre = (lo + hi) / 2 + rng.uniform(-0.05, 0.05, 2) * side
        K = crop_intrinsics(K_full, centre[0] - side / 2, centre[1] - side / 2, S / side)
        r = render_mesh(mesh, R, t, K, S, S, scale=scale)
        full = r["mask"]
        if full.sum() < cfg.min_visible:
            continue
        visible, occ_fraction = full.copy(), 0.0
        rgb = np.where(full[..., None], r["rgb"], _background(rng, S, S))
        depth = r["depth"].astype(np.float64)
        if rng.uniform() < cfg.occlusion:
            # A straight occluder edge from a random direction, placed at the quantile that hides the drawn fraction.
            frac = rng.uniform(*cfg.occluded_range)
            phi = rng.uniform(0, 2 * np.pi)
            jj, ii = np.mgrid[0:S, 0:S] + 0.5
            proj = ii * np.cos(phi) + jj * np.sin(phi)
            cut = np.quantile(proj[full], 1 - frac)
            occ = proj > cut
            colour = rng.uniform(0.05, 0.95, 3) * (1 + rng.normal(0, 0.04, (S, S, 1)))
            rgb = np.where(occ[..., None], np.clip(colour, 0, 1), rgb)
            depth = np.where(occ, depth[full].min() - rng.uniform(0.02, 0.1), depth)
            visible = full & ~occ
            occ_fraction = 1 - visible.sum() / full.sum()
            if visible.sum() < cfg.min_visible:
                continue
        points_mask = visible  # the pixels the points come from: a user's mask, exact unless an artefact is drawn
        if cfg.mask_artefacts or cfg.depth_holes:
            points_mask, depth = _real_mask_and_depth(depth, visible, K, R, t, extents * scale, rng, cfg)
        measured = depth > 0
        if cfg.depth_noise > 0:
            depth = np.where(measured, depth + rng.normal(0, cfg.depth_noise, depth.shape), 0.0)
        vis_idx = np.flatnonzero(points_mask & measured)
        if len(vis_idx) < cfg.min_visible:
            continue
        replace = len(vis_idx) < cfg.n_points
        pix = rng.choice(vis_idx, cfg.n_points, replace=replace)
        handle_visible = True
        names = list(mesh.metadata.get("part_names", []))
        if category == "mug" and "handle" in names:  # a user's mug (load_mesh) has no labelled handle: "none"
            handle_faces = np.asarray(mesh.metadata["face_part"]) == names.index("handle")
            handle_visible = bool(handle_faces[r["face"][visible]].sum() >= cfg.handle_min_pixels)
        return {
            "rgb": np.round(rgb * 255).astype(np.uint8),
            "depth": np.round(np.clip(depth, 0, None) / DEPTH_UNIT).clip(0, 65535).astype(np.uint16),
            "mask": visible,
            "nocs": np.round(np.where(visible[..., None], r["nocs"], 0) / NOCS_UNIT).astype(np.uint16),
            "pix": pix.astype(np.uint16),
            "K": K.astype(np.float32),
            "R": R.astype(np.float32),
            "t": t.astype(np.float32),
            "size": (extents * scale).astype(np.float32),
            "scale": np.float32(scale),
            "handle_visible": handle_visible,
            "occluded": np.float32(occ_fraction),
        }
    raise RuntimeError(
        f"could not place a visible {category} in 50 tries (min_visible={cfg.min_visible}); "
        "check the DataConfig's distance, crop and occlusion settings"
    )


# --- records to tensors and batches ----------------------------------------------------------------------


def decode_sample(rec: dict, text_emb: np.ndarray, category: int, instance: int, inst: dict, j: int) -> dict:
    """A stored record (plus its instance's supervision `inst`, row j) to the float tensors of one Batch row."""
    H, W = rec["mask"].shape
    pix = rec["pix"].astype(np.int64)
    rows, cols = pix // W, pix % W
    uv = np.stack([cols + 0.5, rows + 0.5], 1)
    depth = rec["depth"].astype(np.float32) * DEPTH_UNIT
    K = rec["K"].astype(np.float64)
    z = depth[rows, cols].astype(np.float64)
    pts = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0] * z, (uv[:, 1] - K[1, 2]) / K[1, 1] * z, z], 1)
    nocs = rec["nocs"][rows, cols].astype(np.float32) * NOCS_UNIT
    f = torch.from_numpy
    return {
        "rgb": f(np.ascontiguousarray(rec["rgb"].transpose(2, 0, 1))).float() / 255,
        "depth": f(depth)[None],
        "mask": f(np.ascontiguousarray(rec["mask"]))[None],
        "K": f(rec["K"].astype(np.float32)),
        "points": f(pts.astype(np.float32)),
        "uv": f(uv.astype(np.float32)),
        "category_id": torch.tensor(category, dtype=torch.int64),
        "text_emb": f(np.asarray(text_emb, dtype=np.float32)),
        "nocs": f(nocs),
        "point_on_object": f(np.ascontiguousarray(rec["mask"].reshape(-1)[pix])),
        "R": f(rec["R"].astype(np.float32)),
        "t": f(rec["t"].astype(np.float32)),
        "size": f(rec["size"].astype(np.float32)),
        "scale": torch.tensor(float(rec["scale"])),
        "sym": sample_symmetry(CATEGORY_NAMES[category], bool(rec["handle_visible"])),
        "handle_visible": torch.tensor(bool(rec["handle_visible"])),
        "instance_id": torch.tensor(instance, dtype=torch.int64),
        "sup_rgb": f(np.ascontiguousarray(inst["sup_rgb"][j].transpose(0, 3, 1, 2))).float() / 255,
        "sup_depth": f(inst["sup_depth"][j].astype(np.float32))[:, None],
        "sup_mask": f(np.ascontiguousarray(inst["sup_mask"][j]))[:, None],
        "sup_viewmat": f(inst["sup_viewmat"][j].astype(np.float32)),
        "sup_K": f(inst["sup_K"][j].astype(np.float32)),
        **({"surface": f(inst["surface"][j].astype(np.float32))} if "surface" in inst else {}),
    }


def collate(items: list[dict]) -> Batch:
    """Stack the rows made by `decode_sample` / `LegauDataset.__getitem__` into a Batch."""
    if not items:
        raise ValueError("collate needs at least one sample")
    out = {}
    for fdef in fields(Batch):
        vals = [it.get(fdef.name) for it in items]
        if fdef.name in ("surface", "point_on_object") and any(v is None for v in vals):
            out[fdef.name] = None  # optional: rows from frames without a mesh carry none
            continue
        out[fdef.name] = vals if fdef.name == "sym" else torch.stack(vals)
    return Batch(**out)


# --- instances, splits and the on-disk dataset -----------------------------------------------------------

SAMPLE_FIELDS = {  # name: (per-sample shape given crop S and points N, dtype)
    "rgb": (lambda S, N: (S, S, 3), np.uint8),
    "depth": (lambda S, N: (S, S), np.uint16),
    "mask": (lambda S, N: (S, S), np.bool_),
    "nocs": (lambda S, N: (S, S, 3), np.uint16),
    "pix": (lambda S, N: (N,), np.uint16),
    "K": (lambda S, N: (3, 3), np.float32),
    "R": (lambda S, N: (3, 3), np.float32),
    "t": (lambda S, N: (3,), np.float32),
    "size": (lambda S, N: (3,), np.float32),
    "scale": (lambda S, N: (), np.float32),
    "handle_visible": (lambda S, N: (), np.bool_),
    "occluded": (lambda S, N: (), np.float32),
    "instance": (lambda S, N: (), np.int32),
}
FORMAT_VERSION = 1
N_SURFACE = 2048  # true-surface points stored per instance (for Chamfer-L1 in evaluation)


TEST_SEED_OFFSET = 2_000_000  # shape seeds of the test split (val's are HELD_OUT_SEED_OFFSET + i, train's i)
SPLITS = {  # split folder: (shape seed offset, split code in each sample's seed)
    "train": (0, 0),
    "val": (HELD_OUT_SEED_OFFSET, 1),
    "test": (TEST_SEED_OFFSET, 3),  # code 2 is generate_batch's in-memory stream: keep the streams distinct
}
MAX_INSTANCES = HELD_OUT_SEED_OFFSET  # instances per category and split, so the splits' seed ranges never meet


def instance_seed(index: int, held_out: bool | str) -> int:
    """Shape seed of the index-th instance of a category in a split: index + the split's offset (`SPLITS`).

    held_out: a split name ("train", "val", "test"), or a bool (False = "train", True = "val") as before.
    """
    split = held_out if isinstance(held_out, str) else ("val" if held_out else "train")
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; the splits are {', '.join(SPLITS)}")
    return index + SPLITS[split][0]


def instance_surface(mesh, category: str, seed: int) -> np.ndarray:
    """(N_SURFACE, 3) float32 true-surface points of instance (category, seed), seeded by the pair alone (so any
    dataset, and evaluate's canonical medoids, get the same points for the same shape)."""
    rng = np.random.default_rng([7, category_id(category), seed])
    return _sample_surface(mesh, N_SURFACE, rng).astype(np.float32)


def make_instance(category: str, seed: int, cfg: DataConfig) -> tuple:
    """The canonical mesh of (category, seed) and its per-instance data (supervision views, surface points)."""
    from .shapes import make_object

    mesh = make_object(category, seed)
    sup = supervision_views(mesh, cfg)
    surface = instance_surface(mesh, category, seed)
    return mesh, {
        "category_id": category_id(category),
        "seed": seed,
        "extents": mesh.extents.astype(np.float32),
        "surface": surface,
        **{f"sup_{k}": v for k, v in sup.items()},
    }


def _sample_surface(mesh, n: int, rng) -> np.ndarray:
    """(n, 3) points uniform on the surface (area-weighted face choice, uniform barycentrics), seeded."""
    tri = np.asarray(mesh.vertices)[np.asarray(mesh.faces)]
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    f = rng.choice(len(tri), n, p=area / area.sum())
    a, b = rng.uniform(size=(2, n))
    flip = a + b > 1
    a, b = np.where(flip, 1 - a, a), np.where(flip, 1 - b, b)
    return tri[f, 0] + a[:, None] * (tri[f, 1] - tri[f, 0]) + b[:, None] * (tri[f, 2] - tri[f, 0])


def split_bytes(n_samples: int, n_instances: int, cfg: DataConfig) -> int:
    """Bytes a split takes on disk: the sample arrays exactly (plus headers), the instances file at most."""
    S, N, V, r = cfg.crop, cfg.n_points, cfg.sup_views, cfg.sup_res
    per_sample = sum(int(np.prod(shape(S, N), dtype=np.int64)) * np.dtype(dt).itemsize
                     for shape, dt in SAMPLE_FIELDS.values())  # fmt: skip
    per_instance = V * r * r * (3 + 4 + 1) + V * (16 + 9) * 4 + N_SURFACE * 3 * 4 + 64  # rgb, depth, mask, cameras
    return n_samples * per_sample + n_instances * per_instance + 128 * (len(SAMPLE_FIELDS) + 4)


def check_free_space(folder: Path, need: int, what: str) -> None:
    """UserError unless the file system of `folder` (or its nearest existing parent) has `need` bytes free (+5 %)."""
    p = Path(folder).resolve()
    while not p.exists():
        p = p.parent
    free = shutil.disk_usage(p).free
    if free < need * 1.05 + (1 << 20):
        raise UserError(f"{what} needs about {need / 1e6:.1f} MB but only {free / 1e6:.1f} MB are free on the disk of "
                        f"{p}; free some space or choose another --out")  # fmt: skip


def _write_split(out: Path, categories, n_instances, split, samples_per_instance, cfg, seed, progress):
    """Generate split `split` (a SPLITS name) into folder `out` (which must not exist); returns the sample count.

    Each field's .npy is written with ordinary sequential writes after its header (not through a memory map: a
    full disk then raises OSError(ENOSPC) at the write, where a memory map dies of SIGBUS with no message).
    """
    from tqdm.auto import tqdm

    out.mkdir(parents=True)
    n_total = len(categories) * n_instances * samples_per_instance
    S, N = cfg.crop, cfg.n_points
    files = {}
    try:
        for k, (shape, dt) in SAMPLE_FIELDS.items():
            files[k] = f = open(out / f"{k}.npy", "wb")  # noqa: SIM115 (closed in the finally below)
            header = {"descr": np.lib.format.dtype_to_descr(np.dtype(dt)), "fortran_order": False,
                      "shape": (n_total, *shape(S, N))}  # fmt: skip
            np.lib.format.write_array_header_1_0(f, header)  # the header np.save and open_memmap write
        insts = []
        split_code = SPLITS[split][1]
        bar = tqdm(total=n_total, desc=out.name, unit="sample", disable=not progress)
        for cat in categories:
            for j in range(n_instances):
                s = instance_seed(j, split)
                mesh, inst = make_instance(cat, s, cfg)
                for k in range(samples_per_instance):
                    rng = np.random.default_rng([seed, split_code, category_id(cat), s, k])
                    rec = make_sample(mesh, cat, rng, cfg)
                    for name, f in files.items():
                        value = len(insts) if name == "instance" else rec[name]
                        f.write(np.ascontiguousarray(value, dtype=SAMPLE_FIELDS[name][1]).tobytes())
                    bar.update(1)
                insts.append(inst)
        bar.close()
    finally:
        for f in files.values():
            f.close()
    np.savez(out / "instances.npz", **{k: np.stack([d[k] for d in insts]) for k in insts[0]})
    meta = {
        "format_version": FORMAT_VERSION,
        "split": out.name,
        "held_out": split != "train",
        "categories": list(categories),
        "instances_per_category": n_instances,
        "samples_per_instance": samples_per_instance,
        "n_samples": n_total,
        "seed": seed,
        "config": asdict(cfg),
    }
    (out / "meta.json").write_text(json.dumps(meta, indent=1))
    return n_total


def make_dataset(
    out,
    categories=None,
    instances_per_category: int = 4,
    samples_per_instance: int = 20,
    val_instances_per_category: int | None = None,
    val_samples_per_instance: int | None = None,
    cfg: DataConfig | None = None,
    seed: int = 0,
    progress: bool = True,
    test_instances_per_category: int = 0,
    test_samples_per_instance: int | None = None,
) -> dict:
    """Write a dataset to `out`/train, `out`/val (held-out shape seeds) and, with test_instances_per_category > 0,
    `out`/test (a second held-out set of shape seeds, for a final score nobody tunes on), atomically; returns a
    summary {"out", "train", "val", "test" (sample counts), "seconds", "samples_per_s"}.

    Everything is seeded: the same arguments give the same bytes, and train/ and val/ do not depend on the test
    arguments. val_/test_samples_per_instance default to samples_per_instance. The folder appears only once
    complete (it is written under a temporary name, then renamed). The free disk space is checked first
    (errors.UserError naming the need); if the disk fills anyway, the partial folder is removed and a UserError
    says so.
    """
    cfg = cfg or DataConfig()
    categories = list(categories or CATEGORY_NAMES)
    for c in categories:
        get_category(c)
    n_val = max(1, instances_per_category // 4) if val_instances_per_category is None else val_instances_per_category
    s_val = samples_per_instance if val_samples_per_instance is None else val_samples_per_instance
    s_test = samples_per_instance if test_samples_per_instance is None else test_samples_per_instance
    counts = [  # (keyword, value, least allowed): the error names both the keyword and its CLI option
        ("instances_per_category", instances_per_category, 1), ("samples_per_instance", samples_per_instance, 1),
        ("val_instances_per_category", n_val, 0), ("val_samples_per_instance", s_val, 1),
        ("test_instances_per_category", test_instances_per_category, 0), ("test_samples_per_instance", s_test, 1),
    ]  # fmt: skip
    counts.append(("seed", seed, 0))  # numpy's seeds are >= 0
    for name, v, least in counts:
        if not isinstance(v, (int, np.integer)) or v < least:
            raise BadInput(f"{name} (--{name.replace('_', '-')}) must be an integer >= {least}, got {v!r}")
        if "instances" in name and v >= MAX_INSTANCES:  # the next split's shape seeds start there
            raise BadInput(f"{name} (--{name.replace('_', '-')}) must be < {MAX_INSTANCES}, got {v}")
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out} exists and is not empty; choose a new --out or delete it first")
    n_cat = len(categories)
    need = (split_bytes(n_cat * instances_per_category * samples_per_instance, n_cat * instances_per_category, cfg)
            + split_bytes(n_cat * n_val * s_val, n_cat * n_val, cfg)
            + split_bytes(n_cat * test_instances_per_category * s_test, n_cat * test_instances_per_category, cfg))  # fmt: skip
    check_free_space(out.parent, need, f"the dataset {out}")
    tmp = out.with_name(out.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    t0 = time.perf_counter()
    try:
        n_train = _write_split(tmp / "train", categories, instances_per_category, "train", samples_per_instance,
                               cfg, seed, progress)  # fmt: skip
        n_v = n_t = 0
        exact = replace(cfg, mask_artefacts=0.0, depth_holes=0.0)  # held-out crops keep exact masks and depth
        if n_val > 0:
            n_v = _write_split(tmp / "val", categories, n_val, "val", s_val, exact, seed, progress)
        if test_instances_per_category > 0:
            n_t = _write_split(tmp / "test", categories, test_instances_per_category, "test", s_test, exact, seed,
                               progress)  # fmt: skip
    except BaseException as e:
        shutil.rmtree(tmp, ignore_errors=True)  # no half-written dataset, no .tmp folder, whatever went wrong
        if isinstance(e, OSError) and e.errno == errno.ENOSPC:
            raise UserError(f"the disk filled up while writing {out} (nothing was kept): free some space or choose "
                            f"another --out; the dataset needs about {need / 1e6:.1f} MB") from e  # fmt: skip
        raise
    if out.exists():
        out.rmdir()
    os.replace(tmp, out)
    secs = time.perf_counter() - t0
    return {
        "out": str(out),
        "train": n_train,
        "val": n_v,
        "test": n_t,
        "seconds": secs,
        "samples_per_s": (n_train + n_v + n_t) / secs,
    }


class LegauDataset(torch.utils.data.Dataset):
    """One split written by `make_dataset`, memory-mapped: items are Batch rows (dicts of tensors).

    `dataset.batch(indices)` returns a collated `Batch` directly; for a DataLoader use `collate_fn=collate`.
    """

    def __init__(self, root, split: str = "train"):
        root = Path(root)
        # `root` is a dataset (with split folders) or one split's folder itself.
        self.root = root / split if (root / split / "meta.json").exists() else root
        meta_path = self.root / "meta.json"
        if not meta_path.exists():
            present = dataset_splits(root)
            if present:
                hint = " (make-data --test-instances-per-category N writes one)" if split == "test" else ""
                raise MissingFile(f"no split {split!r} in {root}; the splits present are "
                                  f"{', '.join(present)}{hint}")  # fmt: skip
            raise MissingFile(
                f"no dataset split at {self.root} (missing meta.json); make one with "
                "`python -m legau_min make-data --out DIR`"
            )
        # Every file is checked here, so a damaged one is named now, not as a numpy or zip error mid-training.
        regen = ("regenerate the dataset (`python -m legau_min make-samples` for data_samples/, else make-data "
                 "--out DIR with its original options, recorded in meta.json)")  # fmt: skip
        try:
            self.meta = json.loads(meta_path.read_text())
            self.meta["config"]
        except (ValueError, KeyError, TypeError, OSError) as e:
            raise BadFile(f"cannot read {meta_path}: truncated or corrupt ({type(e).__name__}); {regen}") from e
        if self.meta.get("format_version") != FORMAT_VERSION:
            raise BadInput(
                f"{self.root} has dataset format {self.meta.get('format_version')}, this code reads "
                f"{FORMAT_VERSION}; regenerate it with make-data"
            )
        self.cfg = DataConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in self.meta["config"].items()})
        self.arrays = {}
        S, N = self.cfg.crop, self.cfg.n_points
        n = self.meta.get("n_samples")
        for k, (shape, dt) in SAMPLE_FIELDS.items():
            path = self.root / f"{k}.npy"
            try:
                a = np.load(path, mmap_mode="r")  # a short file: "mmap length is greater than file size"
            except (ValueError, OSError, EOFError) as e:
                why = "missing" if not path.exists() else f"truncated or corrupt ({e})"
                raise BadFile(f"cannot read {path}: {why}; {regen}") from e
            if a.dtype != dt or a.shape[1:] != shape(S, N) or (n is not None and len(a) != n):
                raise BadFile(f"{path} holds {a.dtype} {a.shape}, not the {n} x {shape(S, N)} {np.dtype(dt)} "
                              f"that meta.json describes; {regen}")  # fmt: skip
            self.arrays[k] = a
        inst_path = self.root / "instances.npz"
        try:
            with np.load(inst_path) as f:
                self.instances = {k: f[k] for k in f.files}
        except Exception as e:  # noqa: BLE001 (BadZipFile, EOFError, OSError, ValueError: all say "damaged")
            why = "missing" if not inst_path.exists() else f"truncated or corrupt ({type(e).__name__})"
            raise BadFile(f"cannot read {inst_path}: {why}; {regen}") from e
        from .text import category_text_embeddings

        self.text = category_text_embeddings()

    def __len__(self) -> int:
        return len(self.arrays["rgb"])

    def record(self, i: int) -> dict:
        """The stored (compact) record of sample i."""
        return {k: np.array(a[i]) for k, a in self.arrays.items()}  # a copy: memmaps are read-only

    def __getitem__(self, i: int) -> dict:
        if not -len(self) <= i < len(self):
            raise IndexError(f"sample {i} out of range for a split of {len(self)}")
        rec = self.record(int(i))
        j = int(rec["instance"])
        cat = int(self.instances["category_id"][j])
        return decode_sample(rec, self.text[cat], cat, j, self.instances, j)

    def batch(self, indices) -> Batch:
        return collate([self[int(i)] for i in indices])


def dataset_splits(root) -> list[str]:
    """Names of the split folders (those with a meta.json) in dataset folder `root`, sorted; [] if none."""
    root = Path(root)
    return sorted(p.name for p in root.iterdir() if (p / "meta.json").exists()) if root.is_dir() else []


def generate_batch(categories=None, n: int = 4, seed: int = 0, cfg: DataConfig | None = None,
                   held_out: bool = False) -> Batch:  # fmt: skip
    """A Batch drawn in memory (no disk): sample k uses category k mod len(categories), shape seed k // len.

    `instance_id` numbers the distinct (category, seed) instances in order of first use, as a split does.
    """
    from .text import category_text_embeddings

    cfg = cfg or DataConfig()
    categories = list(categories or CATEGORY_NAMES)
    text = category_text_embeddings()
    items, cache = [], {}
    for k in range(n):
        cat = categories[k % len(categories)]
        s = instance_seed(k // len(categories), held_out)
        if (cat, s) not in cache:
            cache[(cat, s)] = make_instance(cat, s, cfg)
        mesh, inst = cache[(cat, s)]
        rec = make_sample(mesh, cat, np.random.default_rng([seed, 2, category_id(cat), s, k]), cfg)
        one = {key: np.asarray(v)[None] for key, v in inst.items()}
        instance = list(cache).index((cat, s))  # unique per (category, seed), like a split's instance index
        items.append(decode_sample(rec, text[category_id(cat)], category_id(cat), instance, one, 0))
    return collate(items)


# --- command line ----------------------------------------------------------------------------------------


def _add_sample_args(ap):
    ap.add_argument(
        "--occlusion",
        type=float,
        default=DataConfig.occlusion,
        help="fraction of samples with an occluder (default %(default)s; 0 turns it off)",
    )
    ap.add_argument(
        "--depth-noise",
        type=float,
        default=DataConfig.depth_noise,
        help="depth noise sigma in metres (default %(default)s; 0 turns it off)",
    )
    ap.add_argument("--full-so3", action="store_true", help="uniform rotations instead of tabletop poses")
    ap.add_argument("--mask-artefacts", type=float, default=DataConfig.mask_artefacts,
                    help="training split: fraction of samples whose points come from a dilated, eroded or shifted "
                         "mask, over a table and a wall (default %(default)s)")  # fmt: skip
    ap.add_argument("--mask-artefact-px", type=int, default=DataConfig.mask_artefact_px,
                    help="... by 1 to this many crop pixels (default %(default)s)")  # fmt: skip
    ap.add_argument("--depth-holes", type=float, default=DataConfig.depth_holes,
                    help="training split: fraction of samples with depth holes, blobs and the edges (default %(default)s)")  # fmt: skip
    ap.add_argument("--hole-edge-px", type=int, default=DataConfig.hole_edge_px,
                    help="... the edges: crop pixels either side of the silhouette (default %(default)s)")  # fmt: skip
    ap.add_argument("--points", type=int, default=DataConfig.n_points, help="points per sample (default %(default)s)")
    ap.add_argument("--crop", type=int, default=DataConfig.crop, help="crop side in pixels (default %(default)s)")
    ap.add_argument("--sup-views", type=int, default=DataConfig.sup_views,
                    help="supervision views per instance (default %(default)s)")  # fmt: skip
    ap.add_argument("--sup-res", type=int, default=DataConfig.sup_res,
                    help="supervision render side in pixels (default %(default)s)")  # fmt: skip
    # fmt: skip


def _cfg_from_args(a) -> DataConfig:
    try:
        return DataConfig(crop=a.crop, n_points=a.points, sup_views=a.sup_views, sup_res=a.sup_res,
                          occlusion=a.occlusion, depth_noise=a.depth_noise, full_so3=a.full_so3,
                          mask_artefacts=a.mask_artefacts, mask_artefact_px=a.mask_artefact_px,
                          depth_holes=a.depth_holes, hole_edge_px=a.hole_edge_px)  # fmt: skip
    except ValueError as e:
        raise BadInput(str(e)) from e


def make_data_main(argv=None) -> int:
    """`python -m legau_min make-data`: write a synthetic dataset (train + held-out val, optionally a held-out
    test split) with a progress bar."""
    ap = ArgumentParser(prog="python -m legau_min make-data", description=make_data_main.__doc__)
    ap.add_argument("--out", required=True, help="output folder (must not exist or be empty)")
    ap.add_argument("--categories", nargs="+", default=CATEGORY_NAMES, help="default: all six")
    ap.add_argument(
        "--instances-per-category", type=int, default=8, help="training instances per category (default %(default)s)"
    )
    ap.add_argument(
        "--samples-per-instance", type=int, default=20, help="training samples per instance (default %(default)s)"
    )
    ap.add_argument(
        "--val-instances-per-category",
        type=int,
        default=None,
        help="held-out instances per category (default: a quarter of the training count, at least 1)",
    )
    ap.add_argument("--val-samples-per-instance", type=int, default=None, help="default: as for training")
    ap.add_argument(
        "--test-instances-per-category",
        type=int,
        default=0,
        help="instances per category of a held-out test split (shape seeds 2,000,000 + i; default 0: none)",
    )
    ap.add_argument("--test-samples-per-instance", type=int, default=None, help="default: as for training")
    ap.add_argument(
        "--seed", type=int, default=0, help="seed (>= 0) of poses, crops, occluders and noise (default %(default)s)"
    )
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    _add_sample_args(ap)
    a = ap.parse_args(argv)
    try:
        s = make_dataset(a.out, a.categories, a.instances_per_category, a.samples_per_instance,
                         a.val_instances_per_category, a.val_samples_per_instance, _cfg_from_args(a), a.seed,
                         progress=not a.no_progress, test_instances_per_category=a.test_instances_per_category,
                         test_samples_per_instance=a.test_samples_per_instance)  # fmt: skip
    except (ValueError, FileExistsError) as e:  # a bad option: say which, without a traceback
        ap.error(str(e))
    print(f"wrote {s['out']}: {s['train']} training + {s['val']} held-out + {s['test']} test samples in "
          f"{s['seconds']:.1f} s ({s['samples_per_s']:.0f} samples/s)")  # fmt: skip
    return 0


SAMPLES_DIR = Path(__file__).resolve().parent.parent / "data_samples" / "legau_samples"
SAMPLES_RECIPE = dict(instances_per_category=4, samples_per_instance=12, val_instances_per_category=2,
                      val_samples_per_instance=10, seed=0)  # fmt: skip
"""The committed data_samples/legau_samples: 6 categories x (4 training x 12 + 2 held-out x 10) samples."""


def make_samples_main(argv=None) -> int:
    """`python -m legau_min make-samples`: regenerate data_samples/legau_samples (the committed data), replacing it
    only once the new folder is complete."""
    ap = ArgumentParser(prog="python -m legau_min make-samples", description=make_samples_main.__doc__)
    ap.add_argument("--out", default=str(SAMPLES_DIR), help="output folder (default: data_samples/legau_samples)")
    a = ap.parse_args(argv)
    out = Path(a.out)
    new = out.with_name(out.name + ".new")  # built beside it: a failed run leaves the old samples in place
    if new.exists():
        shutil.rmtree(new)
    s = make_dataset(new, CATEGORY_NAMES, **SAMPLES_RECIPE, progress=False)
    if out.exists():
        shutil.rmtree(out)
    new.rename(out)
    print(f"wrote {out}: {s['train']} training + {s['val']} held-out samples in {s['seconds']:.1f} s")
    return 0


def bench_data_main(argv=None) -> int:
    """`python -m legau_min bench-data`: renderer views/s and sample-generation samples/s (medians)."""
    import trimesh

    from .shapes import make_object

    ap = ArgumentParser(prog="python -m legau_min bench-data", description=bench_data_main.__doc__)
    ap.add_argument("--repeats", type=int, default=5, help="timing runs; the median is printed (default %(default)s)")
    ap.add_argument("--views", type=int, default=120, help="views per timing run (default %(default)s)")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    print("renderer and sampler are numpy, one process; torch threads = 1 (not used)")
    rng = np.random.default_rng(0)
    K = intrinsics(110.0, 110.0, 32.0, 32.0)
    meshes = {c: make_object(c, 0) for c in CATEGORY_NAMES}
    big = make_object("mug", 0)
    while len(big.faces) < 5000:
        big = big.subdivide()
    big = trimesh.Trimesh(big.vertices, big.faces, process=False)
    meshes["mug subdivided"] = big
    print(f"{'mesh':<16}{'faces':>7}{'views/s 64x64':>15}")
    for name, m in meshes.items():
        Rs = random_rotation(rng, a.views)
        rates = []
        for _ in range(a.repeats):
            t0 = time.perf_counter()
            for R in Rs:
                render_mesh(m, R, np.array([0, 0, 1.25]), K, 64, 64)
            rates.append(a.views / (time.perf_counter() - t0))
        print(f"{name:<16}{len(m.faces):>7}{np.median(rates):>15.0f}")
    cfg = DataConfig()
    rates = []
    n_inst, n_per = 6, 10
    for r in range(a.repeats):
        t0 = time.perf_counter()
        for i, c in enumerate(CATEGORY_NAMES[:n_inst]):
            mesh, _ = make_instance(c, 100 + r, cfg)
            for k in range(n_per):
                make_sample(mesh, c, np.random.default_rng([r, i, k]), cfg)
        rates.append(n_inst * n_per / (time.perf_counter() - t0))
    print(f"samples/s (default distribution, {n_per} samples per instance incl. make_object + "
          f"{cfg.sup_views} supervision views): median {np.median(rates):.0f} over {a.repeats} runs")  # fmt: skip
    return 0
