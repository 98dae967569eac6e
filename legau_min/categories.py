"""The category registry: one entry per object category, in a fixed order (a category id is an index).

Every fact the rest of the project needs about a category lives here: its symmetry label (cutoop's
names), where its canonical front points, its metric size range and its text prompts.
The shapes themselves (`make_object`) live in `shapes.py`.

Canonical frame (NOCS; README, "Conventions"): y up, centred at the tight bounding-box centre, bounding-box
diagonal 1. Fronts, fixed for every non-symmetric category:
- mug: the handle points toward +x.
- laptop: the hinge runs along x at the back (-z); the keyboard base lies in the xz plane at the bottom
  and the open screen rises from the hinge; a user sits on the +z side (front = +z).
- camera: the lens points toward +z (front = +z) and the shutter button is on top (+y); the body is
  wider along x than it is tall.
NOCS's own frame agrees on y up and on the mug's handle, but has the camera's lens and the laptop's user side at +x
(nocs_format.NOCS_TO_OURS converts, for export-nocs and eval --nocs-dir).
Symmetric categories (bottle, bowl, can: `y-cone`) have no front; their x axis is arbitrary and every
metric and loss treats them as symmetric about y. A `y-cone` object is *not* symmetric upside down
(bottles have a neck, bowls an open top, cans a rim and a tab), which is why they are not `y-cylinder`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Category:
    name: str  # registry key, e.g. "mug"
    sym: str  # cutoop symmetry label of a typical instance: "none" or "y-cone"
    front: str  # where the canonical front points ("+x", "+z"), or "" for y-symmetric categories
    diag_range: tuple[float, float]  # metric bounding-box diagonal range in metres (sampled uniformly)
    prompts: tuple[str, ...] = field(default=())  # text prompts; prompts[0] is the paper's single prompt


def prompts_for(name: str) -> tuple[str, ...]:
    """The T = 4 prompt variants for an object name (the first is the paper's single prompt)."""
    a = "an" if name[0] in "aeiou" else "a"
    return (f"a photo of {a} {name}", f"{a} {name}", f"a 3D model of {a} {name}", f"{a} {name} on a table")


CATEGORIES: dict[str, Category] = {
    c.name: c
    for c in [
        Category("bottle", "y-cone", "", (0.18, 0.34), prompts_for("bottle")),
        Category("bowl", "y-cone", "", (0.14, 0.24), prompts_for("bowl")),
        Category("camera", "none", "+z", (0.14, 0.22), prompts_for("camera")),
        Category("can", "y-cone", "", (0.12, 0.19), prompts_for("can")),
        Category("laptop", "none", "+z", (0.36, 0.52), prompts_for("laptop")),
        Category("mug", "none", "+x", (0.12, 0.18), prompts_for("mug")),
    ]
}
"""name -> Category, in the fixed order bottle, bowl, camera, can, laptop, mug (NOCS's six)."""

CATEGORY_NAMES: list[str] = list(CATEGORIES)

HELD_OUT_SEED_OFFSET = 1_000_000
"""Training instances use seeds [0, 1e6); held-out (evaluation) instances use 1e6 + i, so they never overlap."""


def get_category(name: str) -> Category:
    """The registry entry for `name` (case and surrounding spaces ignored: "Mug ", "MUG" and "mug" are one
    category), or a ValueError that lists the known categories."""
    key = name.strip().lower() if isinstance(name, str) else name
    if key not in CATEGORIES:
        raise ValueError(f"unknown category {name!r}; known categories: {', '.join(CATEGORY_NAMES)}")
    return CATEGORIES[key]


def category_id(name: str) -> int:
    """Index of `name` in the registry (matched as `get_category` does; ValueError listing the known names)."""
    return CATEGORY_NAMES.index(get_category(name).name)


def sample_symmetry(name: str, handle_visible: bool = True) -> str:
    """Symmetry label of one observed sample: a mug whose handle is hidden is scored as `y-cone` (NOCS)."""
    cat = get_category(name)
    if name == "mug" and not handle_visible:
        return "y-cone"
    return cat.sym


MEAN_SIZES: dict[str, tuple[float, float, float]] = {
    "bottle": (0.09489561950666783, 0.2222418762532203, 0.09489561950666783),
    "bowl": (0.1301169696905736, 0.04639386093722622, 0.1301169696905736),
    "camera": (0.11698626381285285, 0.08810127058494324, 0.10326404145106448),
    "can": (0.07977490473226737, 0.10416634053062444, 0.07977490473226737),
    "laptop": (0.2887744441328923, 0.17889676408515784, 0.27777076121294675),
    "mug": (0.10000740359724791, 0.08168388724879026, 0.07544192008241433),
}
"""name -> mean metric bounding-box size (x, y, z) in metres of the category's training shapes: the mean
extents of `shapes.make_object(name, seed)` for seeds 0-15, times the middle of its diagonal range
(`shapes.measured_mean_size` recomputes it; tests/test_shapes.py checks the two agree). A table, not a
computation, so that building a model (its size head predicts a residual from these) builds no meshes."""


def mean_size(name: str) -> np.ndarray:
    """Mean metric bounding-box size (3,) in metres of a category's training instances (MEAN_SIZES)."""
    get_category(name)
    return np.array(MEAN_SIZES[name])


def mean_sizes() -> np.ndarray:
    """(n_categories, 3) mean sizes in registry order, metres."""
    return np.stack([mean_size(n) for n in CATEGORY_NAMES])
