"""The NOCS dataset layout (CAMERA / REAL275), both ways: `python -m legau_min export-nocs` writes it, and
`python -m legau_min eval --nocs-dir` scores a checkpoint on it.

The layout, as NOCS's own loader reads it (hughw19/NOCS_CVPR2019 `dataset.py`: load_depth, process_data,
load_mask), one frame = five files with a common prefix XXXX:
- `XXXX_color.png`   uint8 RGB.
- `XXXX_depth.png`   millimetres: REAL275 writes uint16 single channel (what we write); CAMERA writes 3 channels
                     that the loader decodes as channel 1 x 256 + channel 2 of cv2's BGR order, i.e. G x 256 + R.
- `XXXX_mask.png`    instance ids; 255 = background.
- `XXXX_coord.png`   the NOCS map. The loader reads BGR, reorders to RGB, divides by 255 and sets z = 1 - z: so
                     the file holds (x, y, 1 - z) x 255 in RGB order, and we write it so.
- `XXXX_meta.txt`    one line per instance: `instance_id class_id model` (REAL275) or `instance_id class_id
                     synset model` (CAMERA). Class 0 is a distractor (skipped); 1-6 follow NOCS's synset order.
Beside them this project writes `XXXX_pose.json`: {"K": 3 x 3 (OpenCV convention, pixel centres at integers),
"frame": "NOCS", "instances": [{"instance_id", "class_id", "category", "R", "t", "size", "handle_visible" (mugs)}]},
the ground truth in NOCS's canonical frame, like the coord maps (x_cam = R x + t, t the box centre in metres, size
the box sides in metres along NOCS's axes; NOCS value = canonical coordinate / diagonal + 0.5), so that a NOCS user
reads both without conversion. `read_frame` converts them to this project's frame (a pose file without "frame"
predates this and is in ours).

NOCS's canonical frames, and this project's (`NOCS_TO_OURS`, x_ours = C x_nocs):
- Up is +y for every category. ShapeNetCore v1's README: "up direction is the +Y axis, and the front is the +X
  axis"; NOCS flips z when it loads CAMERA's ShapeNet meshes and coord maps (hughw19/NOCS_CVPR2019 `utils.py`
  load_mesh, "flip mesh to unity rendering"; `dataset.py`), leaving x and y. NOCS scores bottle, bowl and can as
  symmetric about y (`utils.py` compute_RT_degree_cm_symmetry). Ours is y up too: C = I for them.
- Mug: the handle is +x (HS-Pose `datasets/load_data.py`: "Y axis points upwards, x axis pass through the
  handle"; SPD's mug mean shape, mentian/object-deformnet `assets/mean_points_emb.npy`, runs from x = -0.20 to
  +0.38 with the handle at +x). Ours is +x: C = I.
- Camera: the lens points to +x (SPD's camera mean shape has its barrel toward +x and a flat -x side; x is its
  thinnest extent, as in HS-Pose's size prior). Laptop: the user's side is +x (in SPD's laptop mean shape the
  hinge lies at x of about -0.2, the screen rises at -x and the base runs to +x). Ours is +z for both: C is the
  rotation about y by -90 degrees, which takes NOCS's +x to our +z (and NOCS's +z to our -x).

Frames of NOCS's own data have no pose file: the ground truth is then a similarity fit of the coord map to the
depth (geometry.pose_from_nocs, RANSAC Umeyama), as NOCS derives its own, turned into our frame by C. The fit's
size only covers the visible part, so IoU is left out in that case.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .categories import CATEGORY_NAMES, get_category
from .errors import ArgumentParser, BadFile, BadInput, MissingFile, check_int
from .files import atomic_write

CLASS_IDS = {"bottle": 1, "bowl": 2, "camera": 3, "can": 4, "laptop": 5, "mug": 6}  # NOCS's synset order
CLASS_NAMES = {v: k for k, v in CLASS_IDS.items()}
CAMERA_INTRINSICS = (577.5, 577.5, 319.5, 239.5)  # NOCS CAMERA, OpenCV convention (pixel centres at integers)
REAL275_INTRINSICS = (591.0125, 590.16775, 322.525, 244.11084)
_Y_MINUS_90 = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])  # NOCS +x -> our +z, y kept
NOCS_TO_OURS = {c: (_Y_MINUS_90 if c in ("camera", "laptop") else np.eye(3)) for c in CATEGORY_NAMES}
"""Rotation C taking NOCS's canonical frame of a category to ours: x_ours = C x_nocs (the module docstring gives
the sources). A pose x_cam = R x_ours + t is R C in NOCS's frame; the box sides are |C|^T size."""
MIN_PIXELS = 40  # an instance with fewer visible pixels is left out (the dataset's min_visible)


def coords_to_nocs_frame(nocs: np.ndarray, category: str) -> np.ndarray:
    """NOCS values (..., 3) in our canonical frame -> the same points' values in NOCS's frame (centre 0.5 kept)."""
    return (np.asarray(nocs, dtype=np.float64) - 0.5) @ NOCS_TO_OURS[category] + 0.5  # rows: x_nocs = C^T x_ours


def pose_to_nocs_frame(R, size, category: str) -> tuple:
    """A pose (R (3, 3), size (3,)) in our canonical frame -> (R C, |C|^T size): the same box in NOCS's frame."""
    C = NOCS_TO_OURS[category]
    return np.asarray(R) @ C, np.abs(C).T @ np.asarray(size)


def pose_from_nocs_frame(R, size, category: str) -> tuple:
    """The inverse of pose_to_nocs_frame: (R C^T, |C| size); size may be None (a coord fit)."""
    C = NOCS_TO_OURS[category]
    return np.asarray(R) @ C.T, None if size is None else np.abs(C) @ np.asarray(size)


# --- encoding one frame --------------------------------------------------------------------------------------


def encode_coord(nocs: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """NOCS (H, W, 3) in [0, 1] -> the coord.png array (H, W, 3) uint8: (x, y, 1 - z) x 255 (0 outside the mask)."""
    c = np.clip(nocs, 0, 1).copy()
    c[..., 2] = 1 - c[..., 2]  # NOCS's loader undoes this flip
    return np.where(mask[..., None], np.round(c * 255), 0).astype(np.uint8)


def decode_coord(png: np.ndarray) -> np.ndarray:
    """The coord.png array (H, W, 3) (RGB file order) -> NOCS (H, W, 3) float in [0, 1], as NOCS's loader does."""
    c = np.asarray(png)[..., :3].astype(np.float64) / 255
    c[..., 2] = 1 - c[..., 2]
    return c


def decode_depth(png: np.ndarray) -> np.ndarray:
    """depth.png -> metres (H, W): single channel millimetres, or CAMERA's 3 channels G x 256 + R millimetres."""
    d = np.asarray(png)
    if d.ndim == 3:
        d = d[..., 1].astype(np.float64) * 256 + d[..., 0]
    return d.astype(np.float64) / 1000


def read_meta(path) -> list[dict]:
    """meta.txt -> [{"instance_id", "class_id", "model", "synset"}] (3 fields: REAL275, synset None; 4: CAMERA)."""
    out = []
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        words = line.split()
        if not words:
            continue
        if len(words) not in (3, 4) or not (words[0].isdigit() and words[1].isdigit()):
            raise BadFile(f"{path} line {n}: expected `instance_id class_id model` (REAL275) or `instance_id "
                          f"class_id synset model` (CAMERA), got {line!r}")  # fmt: skip
        out.append({"instance_id": int(words[0]), "class_id": int(words[1]), "model": words[-1],
                    "synset": words[2] if len(words) == 4 else None})  # fmt: skip
    return out


def _write_png(path: Path, img: np.ndarray) -> None:
    import imageio.v3 as iio  # skimage's own image writer (a dependency of scikit-image), writes uint16 PNGs as such

    with atomic_write(path) as f:
        iio.imwrite(f, img, extension=".png")


def _read_png(path: Path) -> np.ndarray:
    from skimage.io import imread

    try:
        return np.asarray(imread(path))
    except Exception as e:  # noqa: BLE001 (any reader failure: a damaged or foreign file)
        raise BadFile(f"cannot read {path} as a PNG ({type(e).__name__}); re-export or re-download it") from e


# --- export-nocs: rendering frames ----------------------------------------------------------------------------


def render_frame(objects: list[dict], K: np.ndarray, rng, width: int = 640, height: int = 480) -> dict:
    """Render objects into one frame with a z-buffer -> {"rgb" uint8, "depth" metres, "ids" uint8, "nocs",
    "face", "categories", "instances"}, all in this project's canonical frame (write_frame turns it into NOCS's).

    objects: [{"mesh" (canonical, diagonal 1), "category", "model", "diag" (metres), "R", "t"}]; K: (3, 3) in this
    project's convention. Instance ids are 1, 2, ... in the order given (categories[k - 1] is id k's); face is the
    mesh face index seen at each pixel (-1: none). An object with fewer than MIN_PIXELS visible pixels is left out
    of the frame's instances (its pixels stay, as a distractor's would).
    """
    from .data import _background
    from .render import render_mesh

    depth = np.zeros((height, width))
    ids = np.full((height, width), 255, np.uint8)
    rgb = _background(rng, height, width)
    nocs = np.zeros((height, width, 3))
    face = np.full((height, width), -1, np.int64)
    for k, o in enumerate(objects, 1):
        r = render_mesh(o["mesh"], o["R"], o["t"], K, width, height, scale=o["diag"])
        near = r["mask"] & ((depth == 0) | (r["depth"] < depth))  # this object is in front
        depth[near], ids[near], rgb[near], nocs[near], face[near] = r["depth"][near], k, r["rgb"][near], \
            r["nocs"][near], r["face"][near]  # fmt: skip
    instances = []
    for k, o in enumerate(objects, 1):
        visible = ids == k
        if visible.sum() < MIN_PIXELS:
            continue
        rec = {"instance_id": k, "class_id": CLASS_IDS[o["category"]], "category": o["category"], "model": o["model"],
               "R": np.asarray(o["R"]).tolist(), "t": np.asarray(o["t"]).tolist(),
               "size": (o["mesh"].extents * o["diag"]).tolist()}  # fmt: skip
        names = list(o["mesh"].metadata.get("part_names", []))
        if o["category"] == "mug" and "handle" in names:
            handle = np.asarray(o["mesh"].metadata["face_part"]) == names.index("handle")
            rec["handle_visible"] = bool(handle[face[visible]].sum() >= 3)
        instances.append(rec)
    return {"rgb": np.round(rgb * 255).astype(np.uint8), "depth": depth, "ids": ids, "nocs": nocs, "face": face,
            "categories": [o["category"] for o in objects], "instances": instances}  # fmt: skip


def place_objects(meshes: list, rng, K: np.ndarray, width: int = 640, height: int = 480) -> list[dict]:
    """Tabletop poses for the given [(mesh, category, model, diag)], spread left to right across the frame."""
    from .data import DataConfig, _tabletop_rotation

    cfg, n, out = DataConfig(), len(meshes), []
    for k, (mesh, category, model, diag) in enumerate(meshes):
        u = width * (0.15 + 0.7 * (k + rng.uniform(0.35, 0.65)) / n)
        v = height * rng.uniform(0.35, 0.65)
        dist = rng.uniform(0.55, 0.9)
        t = np.array([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], 1.0]) * dist
        out.append({"mesh": mesh, "category": category, "model": model, "diag": diag, "R": _tabletop_rotation(rng, cfg),
                    "t": t})  # fmt: skip
    return out


def write_frame(out: Path, prefix: str, frame: dict, K_opencv: np.ndarray) -> None:
    """The five NOCS files of one frame plus its pose file, each written atomically, in NOCS's canonical frame.

    frame: render_frame's (our frame); each object's coord values and pose are turned into NOCS's frame here.
    """
    mask = frame["ids"] != 255
    nocs = np.array(frame["nocs"], dtype=np.float64)
    for k, cat in enumerate(frame["categories"], 1):
        on = frame["ids"] == k
        nocs[on] = coords_to_nocs_frame(nocs[on], cat)
    instances = []
    for inst in frame["instances"]:
        R, size = pose_to_nocs_frame(inst["R"], inst["size"], inst["category"])
        instances.append({**inst, "R": R.tolist(), "size": size.tolist()})
    _write_png(out / f"{prefix}_color.png", frame["rgb"])
    _write_png(out / f"{prefix}_depth.png", np.round(frame["depth"] * 1000).clip(0, 65535).astype(np.uint16))
    _write_png(out / f"{prefix}_mask.png", frame["ids"])
    _write_png(out / f"{prefix}_coord.png", encode_coord(nocs, mask))
    with atomic_write(out / f"{prefix}_meta.txt", "w") as f:
        f.write("".join(f"{i['instance_id']} {i['class_id']} {i['model']}\n" for i in instances))
    with atomic_write(out / f"{prefix}_pose.json", "w") as f:
        json.dump({"K": np.asarray(K_opencv).tolist(), "frame": "NOCS", "instances": instances}, f, indent=1)


def export_nocs(out, n_frames: int = 10, categories=None, objects_per_frame: int = 2, seed: int = 0,
                intrinsics=CAMERA_INTRINSICS, meshes=None, category: str | None = None, up: str = "z",
                front: str = "y", size: float | None = None, width: int = 640, height: int = 480) -> int:  # fmt: skip
    """Write n_frames frames in the NOCS layout to `out` (frames 0000, 0001, ...); returns the instances written.

    Objects: the procedural categories (cycled through `categories`, held-out test shape seeds 2,000,000 + i, so
    a model never trained on them) or the mesh files `meshes` (all of `category`, loaded with `up`/`front` as
    `eval --meshes` does). Diagonal: `size` metres, or uniform in the category's range. intrinsics: fx, fy, cx,
    cy in the OpenCV convention (converted to this project's for rendering; the pose file keeps OpenCV's).
    """
    from .data import instance_seed
    from .geometry import intrinsics as make_K
    from .predict import opencv_to_ours
    from .shapes import load_mesh, make_object

    check_int(n_frames, "--frames", 1)
    check_int(objects_per_frame, "--objects-per-frame", 1)
    check_int(seed, "--seed", 0)
    categories = list(categories or CATEGORY_NAMES)
    for c in categories + ([category] if category else []):
        if c not in CLASS_IDS:
            raise BadInput(f"unknown category {c!r}; the NOCS classes are {', '.join(CLASS_IDS)}")
    if size is not None and not size > 0:
        raise BadInput(f"--size is a bounding-box diagonal in metres (> 0), got {size}")
    pool = []  # (mesh, category, model name)
    if meshes:
        if category is None:
            raise BadInput("--meshes needs --category NAME (the category of every mesh)")
        try:
            pool = [(load_mesh(p, category, up=up, front=front), category, Path(p).stem) for p in meshes]
        except ValueError as e:  # an unreadable file, bad --up/--front
            raise BadInput(f"--meshes: {e}") from e
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    K_cv = make_K(*intrinsics)
    K = opencv_to_ours(K_cv)
    rng = np.random.default_rng([seed, 10])
    n_inst, counters = 0, {}
    for f in range(n_frames):
        chosen = []
        for k in range(objects_per_frame):
            if pool:
                mesh, cat, name = pool[(f * objects_per_frame + k) % len(pool)]
            else:
                cat = categories[(f * objects_per_frame + k) % len(categories)]
                j = counters[cat] = counters.get(cat, -1) + 1
                s = instance_seed(j, "test")
                mesh, name = make_object(cat, s), f"legau_{cat}_{s}"
            lo, hi = get_category(cat).diag_range
            chosen.append((mesh, cat, name, size if size else float(rng.uniform(lo, hi))))
        frame = render_frame(place_objects(chosen, rng, K, width, height), K, rng, width, height)
        write_frame(out, f"{f:04d}", frame, K_cv)
        n_inst += len(frame["instances"])
    return n_inst


# --- eval --nocs-dir: reading frames --------------------------------------------------------------------------


def find_frames(root) -> list[Path]:
    """Every frame prefix (path without `_color.png`) under `root`, sorted."""
    root = Path(root)
    if not root.is_dir():
        raise MissingFile(f"--nocs-dir: no folder {root}")
    frames = sorted(p.with_name(p.name[: -len("_color.png")]) for p in root.rglob("*_color.png"))
    if not frames:
        raise MissingFile(f"--nocs-dir: no XXXX_color.png frames under {root} (the NOCS layout: XXXX_color.png, "
                          "_depth.png, _mask.png, _coord.png, _meta.txt)")  # fmt: skip
    return frames


def read_frame(prefix: Path, intrinsics=None) -> dict:
    """One frame -> {"rgb", "depth" metres, "ids", "nocs" (the coord map as stored: NOCS's frame) or None,
    "K" (OpenCV), "instances"}.

    instances: the meta lines of a known class (1-6) whose id is in the mask, each with its ground truth in this
    project's canonical frame: from the pose file when there is one ("gt_from": "pose file"), else from the coord
    map fitted to the depth ("coord fit", size None: a partial view's fit underestimates it). intrinsics: fx, fy,
    cx, cy (OpenCV) when there is no pose file (default NOCS CAMERA's).
    """
    from .geometry import intrinsics as make_K
    from .geometry import pose_from_nocs
    from .predict import opencv_to_ours

    prefix = Path(prefix)
    paths = {k: Path(f"{prefix}_{k}") for k in ("color.png", "depth.png", "mask.png", "coord.png", "meta.txt",
                                                 "pose.json")}  # fmt: skip
    for k in ("depth.png", "mask.png", "meta.txt"):
        if not paths[k].exists():
            raise MissingFile(f"{prefix.name}: no {paths[k]} beside {paths['color.png'].name}")
    rgb = _read_png(paths["color.png"])[..., :3]
    depth = decode_depth(_read_png(paths["depth.png"]))
    ids = _read_png(paths["mask.png"])
    ids = ids[..., 0] if ids.ndim == 3 else ids  # NOCS's loader reads one channel of a 3-channel mask
    nocs = decode_coord(_read_png(paths["coord.png"])) if paths["coord.png"].exists() else None
    pose = None
    if paths["pose.json"].exists():
        try:
            pose = json.loads(paths["pose.json"].read_text())
            K = np.asarray(pose["K"], dtype=np.float64)
            in_nocs_frame = pose.get("frame", "ours") == "NOCS"  # files written before the fronts were fixed: ours
            by_id = {int(i["instance_id"]): i for i in pose["instances"]}
        except (ValueError, KeyError, TypeError) as e:
            raise BadFile(f"cannot read {paths['pose.json']}: {type(e).__name__}: {e}; re-export it") from e
    else:
        K = make_K(*(intrinsics or CAMERA_INTRINSICS))
    Ko = opencv_to_ours(K)
    present = set(np.unique(ids).tolist()) - {255}
    instances = []
    for m in read_meta(paths["meta.txt"]):
        cat = CLASS_NAMES.get(m["class_id"])
        if cat is None or m["instance_id"] not in present:  # class 0: a distractor; or not visible
            continue
        inst = {"instance_id": m["instance_id"], "category": cat, "model": m["model"], "handle_visible": True}
        if pose is not None:
            g = by_id.get(m["instance_id"])
            if g is None:
                raise BadFile(f"{paths['pose.json']} has no instance {m['instance_id']} of {paths['meta.txt']}")
            R, size = np.asarray(g["R"], dtype=np.float64), np.asarray(g["size"], dtype=np.float64)
            if in_nocs_frame:
                R, size = pose_from_nocs_frame(R, size, cat)
            inst.update(R=R, t=np.asarray(g["t"]), size=size, gt_from="pose file",
                        handle_visible=bool(g.get("handle_visible", True)))  # fmt: skip
        elif nocs is not None:
            sel = (ids == m["instance_id"]) & (depth > 0)
            if sel.sum() < MIN_PIXELS:
                continue
            rows, cols = np.nonzero(sel)
            z = depth[rows, cols]
            pts = np.stack([(cols + 0.5 - Ko[0, 2]) / Ko[0, 0] * z, (rows + 0.5 - Ko[1, 2]) / Ko[1, 1] * z, z], 1)
            R, t, _, _, _ = pose_from_nocs(nocs[rows, cols], pts, seed=0)
            R, _ = pose_from_nocs_frame(R, None, cat)  # x_cam = R x_nocs + t = (R C^T) x_ours + t
            inst.update(R=R, t=np.asarray(t), size=None, gt_from="coord fit")
        else:
            raise MissingFile(f"{prefix.name}: neither {paths['pose.json'].name} nor {paths['coord.png'].name}: no "
                              "ground truth to score against")  # fmt: skip
        instances.append(inst)
    return {"rgb": rgb, "depth": depth, "ids": ids, "nocs": nocs, "K": K, "instances": instances}


# --- command line ----------------------------------------------------------------------------------------------


def _four_floats(text: str, option: str) -> tuple:
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        v = ()
    if len(v) != 4:
        raise BadInput(f"{option} must be fx,fy,cx,cy in pixels (OpenCV convention), got {text!r}")
    return v


def export_main(argv=None) -> int:
    """`python -m legau_min export-nocs`: write frames in the NOCS CAMERA / REAL275 layout (color, depth, mask,
    coord, meta) plus the ground-truth poses (XXXX_pose.json), of procedural objects or your meshes."""
    ap = ArgumentParser(prog="python -m legau_min export-nocs", description=export_main.__doc__)
    ap.add_argument("--out", required=True, help="output folder (frames 0000_*, 0001_*, ...)")
    ap.add_argument("--frames", type=int, default=10, help="frames to write (default %(default)s)")
    ap.add_argument("--objects-per-frame", type=int, default=2, help="objects per frame (default %(default)s)")
    ap.add_argument("--categories", nargs="+", default=list(CLASS_IDS),
                    help="procedural categories, cycled (default: all six)")  # fmt: skip
    ap.add_argument("--meshes", default=None, help="a folder of your mesh files to render instead (needs --category)")
    ap.add_argument("--category", default=None, help="--meshes: the category of every mesh")
    ap.add_argument("--up", default="z", help="--meshes: the file axis pointing up (default z; y for GLB/glTF)")
    ap.add_argument("--front", default="y", help="--meshes: the file axis toward the category's front (default y)")
    ap.add_argument(
        "--size", type=float, default=None, help="bounding-box diagonal in metres (default: the category's range)"
    )
    ap.add_argument("--intrinsics", default=",".join(map(str, CAMERA_INTRINSICS)),
                    help="fx,fy,cx,cy, OpenCV convention (default NOCS CAMERA's %(default)s)")  # fmt: skip
    ap.add_argument("--width", type=int, default=640, help="frame width (default %(default)s)")
    ap.add_argument("--height", type=int, default=480, help="frame height (default %(default)s)")
    ap.add_argument("--seed", type=int, default=0, help="seed of poses, sizes and backgrounds (default %(default)s)")
    a = ap.parse_args(argv)
    from .files import check_writable_dir

    check_writable_dir(a.out, "--out")
    paths = None
    if a.meshes:
        from .shapes import mesh_files

        paths = mesh_files(a.meshes)
    n = export_nocs(a.out, a.frames, a.categories, a.objects_per_frame, a.seed,
                    _four_floats(a.intrinsics, "--intrinsics"), paths, a.category, a.up, a.front, a.size, a.width,
                    a.height)  # fmt: skip
    print(f"wrote {a.frames} frames ({n} instances) to {a.out} in the NOCS layout (+ XXXX_pose.json)")
    return 0
