"""Samples, the on-disk dataset, and the `Batch` that the model and the losses read.

(Work in progress: the Batch contract below is fixed; the generator follows.)
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch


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
    K: torch.Tensor  # (B, 3, 3) intrinsics of the crop, pixels (GUIDE section 2)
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
