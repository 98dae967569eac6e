"""The NOCS layout both ways (issue 10, section 2): a frame written by hand with numbers derived here is read back
to the pose it was made from; frames `export-nocs` writes read back to their pose files (through the coord map
alone, too); `eval --nocs-dir` scores them through the CLI, without IoU when only the coord map is there."""

import json

import numpy as np
import pytest
import torch
import trimesh
from skimage.io import imread, imsave

from legau_min.__main__ import main
from legau_min.errors import BadFile
from legau_min.metrics import rotation_error_deg
from legau_min.nocs_format import (
    CLASS_IDS,
    decode_coord,
    decode_depth,
    export_nocs,
    read_frame,
    read_meta,
    render_frame,
    write_frame,
)

torch.set_num_threads(1)
_X, _Y, _Z = np.eye(3)
NOCS_AXES_IN_OURS = {c: np.eye(3) for c in CLASS_IDS}  # column i: NOCS's axis i in our canonical frame
NOCS_AXES_IN_OURS["camera"] = NOCS_AXES_IN_OURS["laptop"] = np.stack([_Z, _Y, -_X], 1)  # NOCS +x (lens, user) = our +z
SMALL = dict(width=320, height=240, intrinsics=(288.75, 288.75, 159.5, 119.5))  # CAMERA's camera at half size


def test_a_frame_made_by_hand(tmp_path):
    """A cube (diagonal 0.2 m) at R = I, t = (0, 0, 1) seen face-on by fx = fy = 100, (cx, cy) = (31.5, 23.5)
    (OpenCV): its front face z = -a/2 (a = 0.2 / sqrt 3) lies at depth 1 - a/2; the pixel centre (i, j) (OpenCV
    coordinates i, j) sees x = (i - 31.5) / 100 z, so its NOCS is (x / 0.2 + 0.5, y / 0.2 + 0.5, 0.5 - a / 0.4)."""
    d, a = 0.2, 0.2 / np.sqrt(3)
    zf = 1 - a / 2
    H, W = 48, 64
    ids = np.full((H, W), 255, np.uint8)
    coord = np.zeros((H, W, 3), np.uint8)
    depth_mm = np.zeros((H, W), np.int64)
    for j in range(H):
        for i in range(W):
            x, y = (i - 31.5) / 100 * zf, (j - 23.5) / 100 * zf
            if abs(x) <= a / 2 and abs(y) <= a / 2:
                n = (x / d + 0.5, y / d + 0.5, 0.5 - a / 2 / d)
                ids[j, i], depth_mm[j, i] = 2, round(zf * 1000)
                coord[j, i] = np.round(np.array([n[0], n[1], 1 - n[2]]) * 255)  # the file holds 1 - z
    ids[0:3, 0:3] = 1  # a distractor (class 0 in meta)
    depth_mm[0:3, 0:3] = 500
    camera = np.stack([depth_mm % 256, depth_mm // 256, np.zeros_like(depth_mm)], -1).astype(np.uint8)  # G*256 + R
    p = tmp_path / "scene" / "0007"
    p.parent.mkdir()
    imsave(f"{p}_color.png", np.full((H, W, 3), 128, np.uint8), check_contrast=False)
    imsave(f"{p}_depth.png", camera, check_contrast=False)
    imsave(f"{p}_mask.png", ids, check_contrast=False)
    imsave(f"{p}_coord.png", coord, check_contrast=False)
    (tmp_path / "scene" / "0007_meta.txt").write_text("1 0 02876657 distractor\n2 4 02946921 cube_model\n3 6 x m\n")
    fr = read_frame(p, intrinsics=(100.0, 100.0, 31.5, 23.5))
    assert [i["instance_id"] for i in fr["instances"]] == [2]  # distractor and absent instance 3 skipped
    inst = fr["instances"][0]
    assert inst["category"] == "can" and inst["gt_from"] == "coord fit" and inst["size"] is None
    assert np.abs(fr["depth"][ids == 2] - round(zf * 1000) / 1000).max() == 0
    assert fr["nocs"][24, 32] == pytest.approx([(0.5 / 100 * zf) / d + 0.5, (0.5 / 100 * zf) / d + 0.5,
                                                0.5 - a / 2 / d], abs=0.5 / 255)  # fmt: skip
    assert float(rotation_error_deg(inst["R"][None], np.eye(3)[None], ["none"])[0]) < 1.0
    assert np.abs(inst["t"] - [0, 0, 1]).max() < 0.003
    assert read_meta(tmp_path / "scene" / "0007_meta.txt")[0]["synset"] == "02876657"
    (tmp_path / "bad_meta.txt").write_text("1 0\n")
    with pytest.raises(BadFile, match="line 1"):
        read_meta(tmp_path / "bad_meta.txt")


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = tmp_path_factory.mktemp("nocs") / "frames"
    n = export_nocs(out, n_frames=2, categories=["mug", "bowl", "laptop"], objects_per_frame=2, seed=1, **SMALL)
    return out, n


def test_export_round_trip(exported, tmp_path):
    out, n = exported
    assert n == 4 and len(list(out.glob("*_color.png"))) == 2
    for f in ("0000", "0001"):
        pose = json.loads((out / f"{f}_pose.json").read_text())
        assert np.allclose(pose["K"], [[288.75, 0, 159.5], [0, 288.75, 119.5], [0, 0, 1]])
        ids = imread(out / f"{f}_mask.png")
        depth = imread(out / f"{f}_depth.png")
        assert ids.dtype == np.uint8 and depth.dtype == np.uint16 and depth.ndim == 2  # uint16 millimetres
        assert set(np.unique(ids).tolist()) == {255} | {i["instance_id"] for i in pose["instances"]}
        meta = read_meta(out / f"{f}_meta.txt")
        assert all(CLASS_IDS[i["category"]] == m["class_id"] for i, m in zip(pose["instances"], meta))
        assert (depth[ids == 255] == 0).all() and (depth[ids != 255] > 0).all()
        # the reader with the pose file returns it; without, the coord map fitted to the depth gives the same pose
        with_pose = read_frame(out / f)["instances"]
        hidden = tmp_path / f
        for suffix in ("color.png", "depth.png", "mask.png", "coord.png", "meta.txt"):
            (tmp_path / f"{f}_{suffix}").write_bytes((out / f"{f}_{suffix}").read_bytes())
        fitted = read_frame(hidden, intrinsics=SMALL["intrinsics"])["instances"]
        assert len(with_pose) == len(fitted) == len(pose["instances"])
        assert pose["frame"] == "NOCS"
        for g, w, c in zip(pose["instances"], with_pose, fitted):
            C = NOCS_AXES_IN_OURS[g["category"]]  # the file is in NOCS's frame: R_file = R_ours C
            assert np.allclose(w["R"] @ C, g["R"]) and np.allclose(w["t"], g["t"])
            assert np.allclose(np.abs(C).T @ w["size"], g["size"])
            assert float(rotation_error_deg(c["R"][None], w["R"][None], ["none"])[0]) < 2.0, g["category"]
            assert np.linalg.norm(c["t"] - w["t"]) < 0.004, g["category"]
    # the coord map's z is stored flipped: decoding undoes it
    assert decode_coord(np.array([[[255, 0, 255]]], np.uint8)).tolist() == [[[1.0, 0.0, 0.0]]]
    assert decode_depth(np.array([[[232, 3, 0]]], np.uint8))[0, 0] == pytest.approx(1.0)  # 3 * 256 + 232 mm


@pytest.mark.parametrize("category, front, back", [("camera", "lens", "body"), ("laptop", "base", "lid"),
                                                   ("mug", "handle", "body")])  # fmt: skip
def test_exported_fronts_follow_nocs(tmp_path, category, front, back):
    """NOCS's fronts, found from the mesh's own parts in the written coord map: a camera's lens, a laptop's base
    (the user's side; its lid stands at the back) and a mug's handle all lie at high NOCS x (SPD's mean shapes,
    HS-Pose), and read_frame gives back the pose the frame was rendered with."""
    from legau_min.data import instance_seed
    from legau_min.geometry import intrinsics
    from legau_min.predict import opencv_to_ours
    from legau_min.shapes import make_object

    mesh = make_object(category, instance_seed(0, "test"))
    c, s = np.cos(np.radians(30)), np.sin(np.radians(30))
    R = np.array([[1, 0, 0], [0, c, -s], [0, s, c]]) @ np.diag(
        [1.0, -1.0, -1.0]
    )  # upright, our +z toward us, 30 deg down
    if category == "mug":  # turned by -45 deg about its up axis: the handle (our +x) comes half toward us
        h = np.sqrt(0.5)
        R = R @ np.array([[h, 0, -h], [0, 1, 0], [h, 0, h]])
    K_cv = intrinsics(*SMALL["intrinsics"])
    obj = {"mesh": mesh, "category": category, "model": "m", "diag": 0.3, "R": R, "t": np.array([0.0, 0.0, 0.8])}
    frame = render_frame([obj], opencv_to_ours(K_cv), np.random.default_rng(0), SMALL["width"], SMALL["height"])
    write_frame(tmp_path, "0000", frame, K_cv)
    coord = decode_coord(imread(tmp_path / "0000_coord.png"))
    names, face_part = mesh.metadata["part_names"], np.asarray(mesh.metadata["face_part"])
    seen = frame["ids"] == 1
    part = np.where(seen, face_part[np.maximum(frame["face"], 0)], -1)
    x_front, x_back = coord[part == names.index(front), 0], coord[part == names.index(back), 0]
    assert len(x_front) >= 30 and len(x_back) >= 30
    assert np.median(x_front) > 0.6 and np.median(x_front) > np.median(x_back) + 0.15, (category, np.median(x_front))
    back_read = read_frame(tmp_path / "0000")["instances"][0]
    assert np.allclose(back_read["R"], R) and np.allclose(back_read["size"], mesh.extents * 0.3)


def test_eval_nocs_dir_cli(capsys, exported, tmp_path):
    from legau_min.encoder import load_image_encoder
    from legau_min.model import LEGAU, Config
    from legau_min.train import save_checkpoint

    out, n = exported
    torch.manual_seed(0)
    ck = tmp_path / "m.pt"
    save_checkpoint(ck, LEGAU(Config.tiny(feature_dim=16), image_encoder=load_image_encoder()), step=3)
    assert main(["eval", "--checkpoint", str(ck), "--nocs-dir", str(out), "--json", str(tmp_path / "e.json")]) == 0
    j = json.loads((tmp_path / "e.json").read_text())
    assert j["overall"]["n"] == n and j["meta"]["iou"] and "IoU50" in j["overall"]
    assert set(j["per_category"]) >= {"mug", "bowl", "laptop"}
    nopose = tmp_path / "nopose"
    nopose.mkdir()
    for p in out.iterdir():
        if not p.name.endswith("_pose.json"):
            (nopose / p.name).write_bytes(p.read_bytes())
    capsys.readouterr()
    assert main(["eval", "--checkpoint", str(ck), "--nocs-dir", str(nopose), "--intrinsics",
                 "288.75,288.75,159.5,119.5", "--json", str(tmp_path / "f.json")]) == 0  # fmt: skip
    f = json.loads((tmp_path / "f.json").read_text())
    assert f["overall"]["n"] == n and not f["meta"]["iou"] and not any("IoU" in k for k in f["overall"])
    assert "caveat" not in f["meta"]
    assert "AUC@IoU" not in capsys.readouterr().out
    (tmp_path / "empty").mkdir()
    assert main(["eval", "--nocs-dir", str(tmp_path / "empty")]) == 2
    assert "no XXXX_color.png frames" in capsys.readouterr().err


def test_export_your_meshes(capsys, tmp_path):
    mesh_dir = tmp_path / "meshes"
    mesh_dir.mkdir()
    trimesh.creation.cylinder(radius=0.03, height=0.1, sections=24).export(mesh_dir / "tin.obj")
    out = tmp_path / "o"
    assert main(["export-nocs", "--out", str(out), "--meshes", str(mesh_dir), "--category", "can", "--frames", "1",
                 "--objects-per-frame", "1", "--size", "0.12", "--width", "320", "--height", "240", "--intrinsics",
                 "288.75,288.75,159.5,119.5"]) == 0  # fmt: skip
    assert read_meta(out / "0000_meta.txt") == [{"instance_id": 1, "class_id": 4, "model": "tin", "synset": None}]
    size = json.loads((out / "0000_pose.json").read_text())["instances"][0]["size"]
    assert np.linalg.norm(size) == pytest.approx(0.12)
    assert main(["export-nocs", "--out", str(out), "--meshes", str(mesh_dir)]) == 2
    assert "--meshes needs --category" in capsys.readouterr().err
