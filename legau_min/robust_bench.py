"""`python -m legau_min bench-robust`: the shipped model on full frames whose mask or depth is corrupted the way
real sensors and detectors corrupt them, with the sensor filter (sensor.py) on and off.

Frames: one object per 640 x 480 frame (NOCS CAMERA's intrinsics), at a tabletop pose 0.55-0.9 m away, standing on a
table with a wall 10-25 cm behind it (sensor.add_background), rendered by nocs_format.render_frame. The objects are held-out
procedural instances of every category (test shape seeds, never trained on; `--split val` takes val's shape seeds
and other poses instead, for choosing a recipe without touching the frames it is reported on) and three meshes this
project did not make, built from trimesh's own primitives: a can (a cylinder), a bowl (a revolved profile) and a mug (a
cylinder with a torus handle). Each frame is scored clean and under each artefact at each strength
(sensor.apply_artefact); the truth stays exact. Errors are the benchmarks': rotation symmetry-aware (about y for
bottle, bowl and can; the mug's handle is always visible here), translation of the box centre, size per axis.
"""

from __future__ import annotations

import json
import time
import warnings
from pathlib import Path

import numpy as np

STRENGTHS = {"clean": (0,), "dilate": (1, 2, 3, 4), "erode": (1, 2, 3), "shift": (1, 2, 3),
             "holes": (0.1, 0.2, 0.3)}  # fmt: skip
TARGET = {
    "trans_cm": 2.0,
    "size_rel": 0.20,
    "rot_deg": {"mug": 20.0, "camera": 20.0, "laptop": 20.0},
    "rot_round": 10.0,
}
"""The issue's bar on every frame (mask dilated <= 3 px or shifted <= 2 px, holes <= 10 % plus the edges): translation
< 2 cm, size within 20 %, rotation < 10 deg about the up axis for round objects, < 20 deg for the others."""
IN_TARGET = {"clean": 0, "dilate": 3, "erode": 3, "shift": 2, "holes": 0.1}


def foreign_meshes() -> list:
    """[(trimesh, category, name)]: a can, a bowl and a mug made from trimesh's primitives (not shapes.py), in the
    canonical frame (y up, mug handle +x, centred, diagonal 1)."""
    import trimesh

    def canon(m):
        m.apply_translation(-m.bounds.mean(0))
        m.apply_scale(1 / np.linalg.norm(m.extents))
        return m

    up = trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0])  # trimesh's z axis to y
    can = trimesh.creation.cylinder(radius=0.033, height=0.12, sections=48)
    can.apply_transform(up)
    profile = np.array(
        [
            [0.0, 0.0],
            [0.035, 0.0],
            [0.07, 0.03],
            [0.085, 0.065],
            [0.08, 0.066],
            [0.065, 0.032],
            [0.03, 0.006],
            [0.0, 0.006],
        ]
    )  # fmt: skip (radius, height) of a bowl's wall, outside then in
    bowl = trimesh.creation.revolve(profile, sections=48)
    bowl.apply_transform(up)
    body = trimesh.creation.cylinder(radius=0.04, height=0.095, sections=48)
    body.apply_transform(up)
    handle = trimesh.creation.torus(major_radius=0.025, minor_radius=0.007)
    handle.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))  # ring in the xy plane
    handle.apply_translation([0.045, 0.0, 0.0])
    mug = trimesh.util.concatenate([body, handle])
    out = []
    for m, c, n in ((can, "can", "trimesh_can"), (bowl, "bowl", "trimesh_bowl"), (mug, "mug", "trimesh_mug")):
        m = canon(m)
        m.visual.face_colors = np.tile([200, 170, 120, 255], (len(m.faces), 1)).astype(np.uint8)
        out.append((m, c, n))
    return out


def make_frames(per_category: int = 3, foreign_poses: int = 3, seed: int = 0, split: str = "test") -> list[dict]:
    """The benchmark's frames: {"rgb", "depth", "ids", "K_cv", "inst"} with one instance each.

    split "test" (the reported frames) or "val" (val's shapes, other poses and backgrounds: for choosing)."""
    if split not in ("val", "test"):
        raise ValueError(f"unknown split {split!r}: the benchmark's frames are 'val' (for choosing) or 'test'")
    from .categories import CATEGORY_NAMES, get_category
    from .data import instance_seed
    from .geometry import intrinsics
    from .nocs_format import CAMERA_INTRINSICS, place_objects, render_frame
    from .predict import opencv_to_ours
    from .sensor import add_background
    from .shapes import make_object

    K_cv = intrinsics(*CAMERA_INTRINSICS)
    K = opencv_to_ours(K_cv)
    rng = np.random.default_rng([seed, 19] if split == "test" else [seed, 19, 1])
    objects = [(make_object(c, instance_seed(j, split)), c, f"legau_{c}_{j}") for c in CATEGORY_NAMES
               for j in range(per_category)]  # fmt: skip
    objects += [o for o in foreign_meshes() for _ in range(foreign_poses)]
    frames = []
    for mesh, cat, name in objects:
        lo, hi = get_category(cat).diag_range
        placed = place_objects([(mesh, cat, name, float(rng.uniform(lo, hi)))], rng, K)
        fr = render_frame(placed, K, rng)
        if not fr["instances"]:
            continue
        fr["depth"] = add_background(fr["depth"], fr["ids"], K, fr["instances"][0], rng)
        frames.append({"rgb": fr["rgb"], "depth": fr["depth"], "ids": fr["ids"], "K_cv": K_cv,
                       "inst": fr["instances"][0], "name": name})  # fmt: skip
    return frames


def score(model, frames, kind: str, strength, robust: bool, seed: int = 0) -> list[dict]:
    """Per frame {"category", "name", "rot_deg", "trans_cm", "size_rel" (largest per-axis relative error),
    "error" (the one-line refusal, if any)} under one artefact."""
    from .categories import sample_symmetry
    from .errors import BadInput
    from .metrics import rotation_error_deg
    from .predict import predict_frame
    from .sensor import apply_artefact

    rows = []
    for k, fr in enumerate(frames):
        inst = fr["inst"]
        mask = fr["ids"] == inst["instance_id"]
        depth, mask = apply_artefact(fr["depth"], mask, kind, strength, np.random.default_rng([seed, k]))
        cat = inst["category"]
        row = {"category": cat, "name": fr["name"]}
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                p = predict_frame(model, fr["rgb"], depth, mask, fr["K_cv"], cat, seed=seed, robust=robust)
        except BadInput as e:
            rows.append({**row, "error": str(e)})
            continue
        R, t, size = np.asarray(inst["R"]), np.asarray(inst["t"]), np.asarray(inst["size"])
        sym = sample_symmetry(cat, inst.get("handle_visible", True))
        row["rot_deg"] = float(rotation_error_deg(p.R[None], R[None], [sym])[0])
        row["trans_cm"] = float(100 * np.linalg.norm(p.t - t))
        row["size_rel"] = float(np.max(np.abs(p.size - size) / size))
        if p.filter is not None:
            row["kept"] = p.filter["kept"] / max(p.filter["mask_pixels"], 1)
        rows.append(row)
    return rows


def meets_target(r: dict) -> bool:
    if "error" in r:
        return False
    rot = TARGET["rot_deg"].get(r["category"], TARGET["rot_round"])
    return r["trans_cm"] < TARGET["trans_cm"] and r["size_rel"] < TARGET["size_rel"] and r["rot_deg"] < rot


def summary(rows: list[dict]) -> dict:
    ok = [r for r in rows if "error" not in r]
    rot, tr = np.array([r["rot_deg"] for r in ok]), np.array([r["trans_cm"] for r in ok])
    size = np.array([r["size_rel"] for r in ok])
    return {"frames": len(rows), "refused": len(rows) - len(ok),
            "10deg5cm": float(np.mean((rot < 10) & (tr < 5))) if len(ok) else float("nan"),
            "5deg2cm": float(np.mean((rot < 5) & (tr < 2))) if len(ok) else float("nan"),
            "median_rot_deg": float(np.median(rot)) if len(ok) else float("nan"),
            "median_trans_cm": float(np.median(tr)) if len(ok) else float("nan"),
            "max_trans_cm": float(tr.max()) if len(ok) else float("nan"),
            "max_size_rel": float(size.max()) if len(ok) else float("nan"),
            "meets_target": int(sum(meets_target(r) for r in rows))}  # fmt: skip


def format_table(res: dict) -> str:
    lines = ["| artefact | strength | filter | frames meeting the bar | 10deg5cm | 5deg2cm | median rot (deg) | "
             "median trans (cm) | worst trans (cm) | worst size error | refused |", "|" + "---|" * 11]  # fmt: skip
    for key, s in res["rows"].items():
        kind, strength, filt = key.split("|")
        bar = f"{s['meets_target']}/{s['frames']}"
        lines.append(f"| {kind} | {strength} | {filt} | {bar} | {100 * s['10deg5cm']:.1f} | {100 * s['5deg2cm']:.1f} | "
                     f"{s['median_rot_deg']:.2f} | {s['median_trans_cm']:.2f} | {s['max_trans_cm']:.2f} | "
                     f"{100 * s['max_size_rel']:.0f} % | {s['refused']} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def plot(res: dict, path) -> None:
    """Median and worst translation error per artefact and strength, filter on and off."""
    from matplotlib.figure import Figure

    from .files import atomic_write

    kinds = [k for k in STRENGTHS if k != "clean"]
    fig = Figure(figsize=(10, 3.2), dpi=100, layout="constrained")
    axes = fig.subplots(1, len(kinds), sharey=True)
    for ax, kind in zip(axes, kinds, strict=True):
        xs = (0,) + STRENGTHS[kind]
        for filt, colour in (("on", "C0"), ("off", "C3")):
            if f"clean|0|{filt}" not in res["rows"]:
                continue  # --filter on
            keys = [f"{'clean' if x == 0 else kind}|{x}|{filt}" for x in xs]
            med = [res["rows"][k]["median_trans_cm"] for k in keys]
            worst = [res["rows"][k]["max_trans_cm"] for k in keys]
            ax.plot(xs, med, "o-", color=colour, label=f"filter {filt}: median")
            ax.plot(xs, worst, "^--", color=colour, alpha=0.6, label=f"filter {filt}: worst frame")
        ax.axhline(TARGET["trans_cm"], color="k", lw=0.8, ls=":")
        ax.set_yscale("log")
        ax.set_title(kind, fontsize=9)
        ax.set_xlabel("fraction of mask pixels" if kind == "holes" else "pixels", fontsize=8)
    axes[0].set_ylabel("translation error (cm)")
    axes[-1].legend(fontsize=7, loc="upper left")
    fig.suptitle("Corrupted masks and depth: translation error with the sensor filter on and off (dotted: 2 cm)",
                 fontsize=9)  # fmt: skip
    with atomic_write(Path(path)) as f:
        fig.savefig(f, format="png")


def main(argv=None) -> int:
    import torch

    from .checkpoints import SHIPPED_CHECKPOINT, load_checkpoint
    from .errors import ArgumentParser, check_int
    from .files import atomic_write

    ap = ArgumentParser(prog="python -m legau_min bench-robust", description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default=str(SHIPPED_CHECKPOINT), help="default: data_samples/legau_small.pt")
    ap.add_argument("--per-category", type=int, default=3, help="held-out instances per category (default 3)")
    ap.add_argument("--foreign-poses", type=int, default=3, help="frames of each trimesh-made mesh (default 3)")
    ap.add_argument("--seed", type=int, default=0, help="frames, artefacts and points (default 0)")
    ap.add_argument(
        "--split",
        default="test",
        choices=("test", "val"),
        help="test: the reported frames (default); val: val's shapes and other poses, for choosing",
    )
    ap.add_argument(
        "--filter",
        default="both",
        choices=("both", "on"),
        help="score with the sensor filter on and off (default), or on only (half the time)",
    )
    ap.add_argument("--out", default=None, help="write robust.json, robust.md and robust.png into this folder")
    a = ap.parse_args(argv)
    check_int(a.per_category, "--per-category", 0)
    check_int(a.foreign_poses, "--foreign-poses", 0)
    out = Path(a.out) if a.out else None
    if out is not None:  # before the work: an unwritable folder fails now, not after it
        from .files import check_writable_dir

        check_writable_dir(out, "--out")
    torch.set_num_threads(1)
    model, _ = load_checkpoint(a.checkpoint)
    t0 = time.perf_counter()
    frames = make_frames(a.per_category, a.foreign_poses, a.seed, a.split)
    print(f"{len(frames)} {a.split} frames rendered in {time.perf_counter() - t0:.0f} s; {a.checkpoint}, 1 thread")
    res = {"checkpoint": str(a.checkpoint), "split": a.split, "frames": len(frames), "target": TARGET, "rows": {},
           "per_frame": {}}  # fmt: skip
    for kind, strengths in STRENGTHS.items():
        for s in strengths:
            for robust in (True, False) if a.filter == "both" else (True,):
                key = f"{kind}|{s}|{'on' if robust else 'off'}"
                rows = score(model, frames, kind, s, robust, a.seed)
                res["rows"][key] = summary(rows)
                res["per_frame"][key] = rows
                print(f"{key}: {res['rows'][key]}", flush=True)
    inside = [k for k in res["rows"] if k.endswith("|on") and float(k.split("|")[1]) <= IN_TARGET[k.split("|")[0]]]
    res["bar"] = {"settings": inside, "frames_meeting": int(sum(res["rows"][k]["meets_target"] for k in inside)),
                  "frames": int(sum(res["rows"][k]["frames"] for k in inside))}  # fmt: skip
    table = format_table(res)
    print(table)
    print(f"within the targets' range, filter on: {res['bar']['frames_meeting']} of {res['bar']['frames']} frames meet "
          "the bar")  # fmt: skip
    if out is not None:
        with atomic_write(out / "robust.json", "w") as f:
            json.dump(res, f, indent=1)
        with atomic_write(out / "robust.md", "w") as f:
            f.write(table)
        plot(res, out / "robust.png")
        print(f"wrote {out / 'robust.json'}, {out / 'robust.md'}, {out / 'robust.png'}")
    return 0
