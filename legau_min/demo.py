"""`python -m legau_min demo`: the README's main job.

Until a trained checkpoint ships (the training issue), the demo shows the data pipeline end to end on a shipped
held-out sample: the observed crop, its depth and visible mask, the ground-truth NOCS map, the back-projected
points coloured by NOCS, the pose (axes and 3D box) drawn on the image, and the canonical supervision views. It
also re-derives the pose from the NOCS correspondences with Umeyama, the NOCS baseline's geometry, and prints its
error against the ground truth.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m legau_min demo", description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default=None, help="dataset folder (default: the shipped data_samples/legau_samples)")
    ap.add_argument("--split", default="val", help="split to draw from (default: val, the held-out instances)")
    ap.add_argument("--index", type=int, default=None, help="sample index (default: the first mug)")
    ap.add_argument("--out", default="legau_demo", help="output folder for the figure (default: ./legau_demo)")
    a = ap.parse_args(argv)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    from . import viz
    from .categories import CATEGORY_NAMES
    from .data import NOCS_UNIT, SAMPLES_DIR, LegauDataset
    from .geometry import rotation_angle_deg, umeyama

    torch.set_num_threads(1)
    ds = LegauDataset(a.data or SAMPLES_DIR, a.split)
    if a.index is None:
        cats = ds.instances["category_id"][ds.arrays["instance"][:]]
        mugs = np.flatnonzero(cats == CATEGORY_NAMES.index("mug"))
        a.index = int(mugs[0]) if len(mugs) else 0
    b = ds.batch([a.index])
    name = CATEGORY_NAMES[int(b.category_id[0])]
    R, t, size = b.R[0].numpy(), b.t[0].numpy(), b.size[0].numpy()
    print(f"sample {a.index} of {ds.root}: a {name} ({b.sym[0]}), handle visible: {bool(b.handle_visible[0])}")
    print(f"  true translation (m): {np.array2string(t, precision=3)}   size (m): {np.array2string(size, precision=3)}")

    # The NOCS baseline's geometry on the true correspondences: points ~ s R (nocs - 0.5) + t.
    s_fit, R_fit, t_fit = (np.asarray(v) for v in umeyama(b.nocs[0].double().numpy() - 0.5, b.points[0].double().numpy()))
    print(
        f"  Umeyama from the true NOCS and the noisy points: rotation error {rotation_angle_deg(R_fit, R):.2f} deg, "
        f"translation error {np.linalg.norm(t_fit - t) * 100:.2f} cm, scale {float(s_fit):.4f} m "
        f"(true {float(b.scale[0]):.4f})"
    )

    rec = ds.record(a.index)
    nocs_map = rec["nocs"] * NOCS_UNIT  # the stored per-pixel NOCS of the visible mask
    fig = plt.figure(figsize=(12, 4.4))
    panels = [
        ("input crop", viz.to_image(b.rgb[0])),
        ("depth (m)", viz.to_image(b.depth[0])),
        ("visible mask", viz.to_image(b.mask[0])),
        ("true NOCS map", viz.nocs_image(nocs_map, rec["mask"])),
    ]
    for k, (title, img) in enumerate(panels):
        ax = fig.add_subplot(2, 6, k + 1)
        ax.imshow(img, interpolation="nearest", cmap="viridis" if img.ndim == 2 else None)
        ax.set_title(title, fontsize=8)
        ax.axis("off")
    viz.show_pose(b.rgb[0], R, t, size, b.K[0].numpy(), ax=fig.add_subplot(2, 6, 5), title="true pose and box")
    viz.plot_points(b.points[0], colours=b.nocs[0], ax=fig.add_subplot(2, 6, 6, projection="3d"), title="points")
    V = b.sup_rgb.shape[1]
    for v in range(min(V, 6)):
        ax = fig.add_subplot(2, 6, 7 + v)
        ax.imshow(viz.to_image(b.sup_rgb[0, v]), interpolation="nearest")
        ax.set_title(f"canonical view {v}", fontsize=8)
        ax.axis("off")
    fig.suptitle(f"legau_min data pipeline: one held-out {name}", fontsize=10)
    fig.tight_layout()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "demo.png"
    tmp = out / "demo.tmp.png"
    fig.savefig(tmp, dpi=80)
    os.replace(tmp, path)
    print(f"wrote {path}")
    return 0
