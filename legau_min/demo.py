"""`python -m legau_min demo`: the README's main job.

With the shipped checkpoint (data_samples/legau_small.pt) the demo loads it and a shipped held-out sample (an
instance the network never saw), predicts, prints the pose, the size and their errors against the ground
truth (for the regressed pose and for the NOCS + Umeyama baseline), and writes a figure to --out: the input
crop, both boxes and axes on the image, the predicted NOCS map of the crop (the NOCS head over every mask
pixel, predict.dense_nocs) beside the true one, and the predicted Gaussians rendered in colour from two of the
instance's supervision views, each beside the true render of that view, with the view's silhouette IoU and masked PSNR (and the flat-colour oracle's PSNR, the floor to beat) in the titles
(evaluate.py defines the three; `eval` reports their means over all views and samples).

Without a checkpoint (a fresh clone before `train`, or --checkpoint pointing nowhere) it says so and falls
back to the data pipeline: the observed crop, its depth and visible mask, the ground-truth NOCS map, the
back-projected points coloured by NOCS, the pose (axes and 3D box) drawn on the image, and the canonical
supervision views; it also re-derives the pose from the true NOCS correspondences with Umeyama, the NOCS
baseline's geometry, and prints its error against the ground truth.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import ArgumentParser
from .files import atomic_write


def main(argv=None) -> int:
    from .checkpoints import SHIPPED_CHECKPOINT

    ap = ArgumentParser(prog="python -m legau_min demo", description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default=str(SHIPPED_CHECKPOINT), help="default: data_samples/legau_small.pt")
    ap.add_argument("--data", default=None, help="dataset folder (default: the shipped data_samples/legau_samples)")
    ap.add_argument("--split", default="val", help="split to draw from (default: val, the held-out instances)")
    ap.add_argument(
        "--index", type=int, default=None, help="sample index (default: the first mug with its handle in view)"
    )
    ap.add_argument("--out", default="legau_demo", help="output folder for the figure (default: ./legau_demo)")
    a = ap.parse_args(argv)
    from .data import SAMPLES_DIR, LegauDataset
    from .files import check_writable_dir

    check_writable_dir(a.out, "--out (the demo's figure folder; run it where you can write, or give --out)")
    try:  # a wrong --data or --split: say which splits there are, without a traceback
        LegauDataset(a.data or SAMPLES_DIR, a.split)
    except FileNotFoundError as e:
        ap.error(str(e))
    if not Path(a.checkpoint).exists():
        print(f"no checkpoint at {a.checkpoint}: showing the data pipeline only "
              "(train one with `python -m legau_min train`, see the README)")  # fmt: skip
        return pipeline_demo(a)
    return model_demo(a)


def _first_mug(ds) -> int:
    from .categories import CATEGORY_NAMES

    cats = ds.instances["category_id"][ds.arrays["instance"][:]]
    mugs = np.flatnonzero(cats == CATEGORY_NAMES.index("mug"))
    seen = mugs[ds.arrays["handle_visible"][:][mugs]]  # prefer a mug whose handle shows: its pose is defined
    return int(seen[0]) if len(seen) else int(mugs[0]) if len(mugs) else 0


DEMO_VIEWS = (0, 1)  # the supervision views drawn (of the instance's 8; view 0 looks from above, 1 from the side)


def field_view_scores(pred, views, true_rgb, true_mask, true_depth=None) -> dict:
    """Render `pred`'s Gaussians from the given views and score them like `eval` does, per view.

    views: (viewmats (V, 4, 4), Ks (V, 3, 3), res); true_rgb (V, 3, h, w) in [0, 1]; true_mask (V, 1, h, w)
    bool; true_depth (V, h, w) canonical units or None. Returns {"silhouette_iou", "psnr_masked",
    "psnr_flat_oracle"} and, with true_depth, "depth_err_masked": (V,) numpy each.
    """
    import torch

    from .evaluate import flat_colour_views, masked_depth_error, masked_psnr, silhouette_iou
    from .splat import rasterize

    vm, Ks, res = views
    g = {k: torch.as_tensor(v, dtype=torch.float32) for k, v in pred.gaussians.items() if v is not None}
    V = len(vm)
    rep = lambda x: x[None].expand(V, *x.shape)  # noqa: E731
    with torch.no_grad():
        r = rasterize(rep(g["means"]), rep(g["quats"]), rep(g["scales"]), rep(g["opacities"]), rep(g["colors"]),
                      vm, Ks, res, res)  # fmt: skip
    rgb = r.color.clamp(0, 1).permute(0, 3, 1, 2)
    res = {
        "silhouette_iou": silhouette_iou(r.alpha, true_mask[:, 0]).numpy(),
        "psnr_masked": masked_psnr(rgb, true_rgb, true_mask).numpy(),
        "psnr_flat_oracle": masked_psnr(flat_colour_views(true_rgb, true_mask), true_rgb, true_mask).numpy(),
    }
    if true_depth is not None:
        res["depth_err_masked"] = masked_depth_error(
            r.depth, torch.as_tensor(true_depth), r.alpha, true_mask[:, 0]
        ).numpy()
    return res


def _title_field_panels(fig, scores) -> None:
    """Put each view's scores in the titles of the panel pair that predict.prediction_figure drew for it."""
    for ax in fig.axes:
        t = ax.get_title()
        for v in range(len(scores["psnr_masked"])):
            if t == f"Gaussians, view {v}":
                ax.set_title(f"Gaussians, view {v}\nIoU {scores['silhouette_iou'][v]:.2f}, "
                             f"PSNR {scores['psnr_masked'][v]:.1f} dB", fontsize=8)  # fmt: skip
            elif t == f"true view {v}":
                ax.set_title(f"true view {v}\nflat colour {scores['psnr_flat_oracle'][v]:.1f} dB", fontsize=8)
    fig.tight_layout()  # two-line titles: make room under the figure's title again


def model_demo(a) -> int:
    """Predict on one shipped held-out sample with the checkpoint, print the errors, write the figure."""
    import torch

    from .categories import CATEGORY_NAMES, sample_symmetry
    from .checkpoints import load_checkpoint
    from .data import DEPTH_UNIT, NOCS_UNIT, SAMPLES_DIR, LegauDataset
    from .metrics import iou_3d, rotation_error_deg, translation_error_cm
    from .predict import dense_nocs, predict, prediction_figure, save_figure

    torch.set_num_threads(1)
    model, blob = load_checkpoint(a.checkpoint)
    ds = LegauDataset(a.data or SAMPLES_DIR, a.split)
    index = _first_mug(ds) if a.index is None else a.index
    rec = ds.record(index)
    inst = int(rec["instance"])
    name = CATEGORY_NAMES[int(ds.instances["category_id"][inst])]
    sym = sample_symmetry(name, bool(rec["handle_visible"]))
    R, t, size = (rec[k].astype(np.float64) for k in ("R", "t", "size"))
    scored = "up to a turn about its axis" if sym == "y-cone" else "in full (it has a front)"
    handle = "" if name != "mug" else f", its handle {'in view' if rec['handle_visible'] else 'hidden'}"
    print(f"checkpoint {a.checkpoint} (step {blob['step']}); sample {index} of {ds.root}: a held-out {name}"
          f"{handle}; its rotation is scored {scored}")  # fmt: skip
    np.set_printoptions(precision=3, suppress=True)
    print(f"  true       t (m) {t}  size (m) {size}")
    preds = {}
    for pose_from in ("head", "nocs"):
        p = predict(model, rec["rgb"], rec["depth"] * DEPTH_UNIT, rec["mask"], rec["K"], name, pose_from=pose_from)
        preds[pose_from] = p
        deg = float(rotation_error_deg(p.R[None], R[None], [sym])[0])
        cm = float(translation_error_cm(p.t[None], t[None])[0])
        iou = float(
            np.atleast_1d(iou_3d(p.R[None], p.t[None], p.size[None], R[None], t[None], size[None], sym=[sym]))[0]
        )
        print(f"  pose from {pose_from:<4} t (m) {p.t}  size (m) {p.size}   rotation error {deg:.1f} deg, "
              f"translation error {cm:.2f} cm, 3D IoU {iou:.3f}")  # fmt: skip
    p = preds["head"]
    depth, crop_mask = rec["depth"] * DEPTH_UNIT, rec["mask"]
    nocs_map = dense_nocs(model, rec["rgb"], depth, crop_mask, rec["K"], name)  # every mask pixel, not 1,024 dots
    true_nocs = np.where(crop_mask[..., None], rec["nocs"].astype(np.float64) * NOCS_UNIT, np.nan)
    sup, vs = ds.instances, list(DEMO_VIEWS)
    views = (torch.as_tensor(sup["sup_viewmat"][inst][vs]), torch.as_tensor(sup["sup_K"][inst][vs]),
             sup["sup_rgb"][inst][vs], sup["sup_rgb"].shape[2], sup["sup_depth"][inst][vs])  # fmt: skip
    fig = prediction_figure(p, rec["rgb"], rec["K"], truth={"R": R, "t": t, "size": size, "nocs": true_nocs},
                            views=views, title=f"legau_min: a held-out {name}, regressed pose",
                            nocs_map=nocs_map)  # fmt: skip
    if p.gaussians is not None:
        true_rgb = torch.as_tensor(sup["sup_rgb"][inst][vs]).permute(0, 3, 1, 2).float() / 255
        true_mask = torch.as_tensor(sup["sup_mask"][inst][vs])[:, None]
        scores = field_view_scores(p, (views[0], views[1], views[3]), true_rgb, true_mask, views[4])
        _title_field_panels(fig, scores)
        for v, view in enumerate(vs):
            iou, psnr, flat, de = (scores[k][v] for k in ("silhouette_iou", "psnr_masked", "psnr_flat_oracle",
                                                           "depth_err_masked"))  # fmt: skip
            print(f"  field, supervision view {view}: silhouette IoU {iou:.3f}, depth error {de:.4f} (canonical "
                  f"units), masked PSNR {psnr:.2f} dB (flat-colour oracle {flat:.2f} dB)")  # fmt: skip
    out = Path(a.out)
    save_figure(fig, out / "demo.png")
    print(f"wrote {out / 'demo.png'}")
    return 0


def pipeline_demo(a) -> int:
    """The fallback without a checkpoint: the data pipeline on one held-out sample (see the module docstring)."""

    import torch
    from matplotlib.figure import Figure

    from . import viz
    from .categories import CATEGORY_NAMES
    from .data import NOCS_UNIT, SAMPLES_DIR, LegauDataset
    from .geometry import rotation_angle_deg, umeyama

    torch.set_num_threads(1)
    ds = LegauDataset(a.data or SAMPLES_DIR, a.split)
    if a.index is None:
        a.index = _first_mug(ds)
    b = ds.batch([a.index])
    name = CATEGORY_NAMES[int(b.category_id[0])]
    R, t, size = b.R[0].numpy(), b.t[0].numpy(), b.size[0].numpy()
    print(f"sample {a.index} of {ds.root}: a {name} ({b.sym[0]}), handle visible: {bool(b.handle_visible[0])}")
    print(f"  true translation (m): {np.array2string(t, precision=3)}   size (m): {np.array2string(size, precision=3)}")

    # The NOCS baseline's geometry on the true correspondences: points ~ s R (nocs - 0.5) + t.
    s_fit, R_fit, t_fit = (
        np.asarray(v) for v in umeyama(b.nocs[0].double().numpy() - 0.5, b.points[0].double().numpy())
    )
    print(
        f"  Umeyama from the true NOCS and the noisy points: rotation error {rotation_angle_deg(R_fit, R):.2f} deg, "
        f"translation error {np.linalg.norm(t_fit - t) * 100:.2f} cm, scale {float(s_fit):.4f} m "
        f"(true {float(b.scale[0]):.4f})"
    )

    rec = ds.record(a.index)
    nocs_map = rec["nocs"] * NOCS_UNIT  # the stored per-pixel NOCS of the visible mask
    fig = Figure(figsize=(12, 4.4))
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
    with atomic_write(path) as f:
        fig.savefig(f, format="png", dpi=80)
    print(f"wrote {path}")
    return 0
