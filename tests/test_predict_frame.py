"""predict_frame: a full RGB-D frame in the sensors' conventions (issue 10, section 1).

The crop rule is checked against a hand computation; the full-frame path against the crop path fed with crops cut
by independent code (same points, same pose within 1e-5); each sensor convention (uint16 millimetres, CAMERA's
3-channel depth, 0/255 and instance-id masks, OpenCV intrinsics) against the plain float input; the units and
crop guards through the CLI (exit status 2, one line naming the fix).
"""

import json

import numpy as np
import pytest
import torch
from skimage.io import imsave

from legau_min.__main__ import main
from legau_min.errors import BadInput
from legau_min.geometry import intrinsics, rot_x, rot_y
from legau_min.predict import CROP_CONTEXT, crop_box, crop_frame, predict, predict_frame
from legau_min.render import render_mesh
from legau_min.shapes import make_object
from legau_min.train import save_checkpoint

torch.set_num_threads(1)
K_CV = intrinsics(577.5, 577.5, 319.5, 239.5)  # NOCS CAMERA, OpenCV convention (pixel centres at integers)


@pytest.fixture(scope="module")
def frame():
    """A 640 x 480 frame of a 15 cm mug 0.6 m away, off-centre, rendered through NOCS CAMERA's camera."""
    K = K_CV.copy()
    K[:2, 2] += 0.5  # this project's convention, what the renderer takes
    R = rot_x(np.deg2rad(-30)) @ rot_y(np.deg2rad(40))
    t = np.array([0.08, -0.04, 0.6])
    r = render_mesh(make_object("mug", 0), R, t, K, 640, 480, scale=0.15)
    depth_mm = np.round(r["depth"] * 1000).astype(np.uint16)  # what a sensor stores
    rgb = np.round(np.where(r["mask"][..., None], r["rgb"], 0.3) * 255).astype(np.uint8)
    return {"rgb": rgb, "depth_mm": depth_mm, "depth": depth_mm / 1000.0, "mask": r["mask"], "K_ours": K}


def test_crop_rule_by_hand():
    mask = np.zeros((480, 640), bool)
    mask[40:50, 10:30] = True  # columns 10..29 and rows 40..49: the box [10, 30) x [40, 50)
    # centre (20, 45), longer side 20, crop side 1.5 x 20 = 30, top-left (20 - 15, 45 - 15)
    assert CROP_CONTEXT == 1.5
    assert crop_box(mask) == (5.0, 30.0, 30.0)
    K = intrinsics(600.0, 590.0, 320.0, 240.0)
    c = crop_frame(np.zeros((480, 640, 3)), np.zeros((480, 640)), mask, K, size=64)
    s = 64 / 30
    assert np.allclose(c["K"], [[600 * s, 0, (320 - 5) * s], [0, 590 * s, (240 - 30) * s], [0, 0, 1]])
    # crop pixel 0 reads frame pixel floor(5 + 0.5 * 30 / 64) = 5, crop pixel 63 floor(5 + 63.5 * 30 / 64) = 34
    rows, cols = np.nonzero(c["mask"])
    assert cols.min() == int(np.ceil((10 - 5) * s - 0.5)) and cols.max() == int(np.floor((30 - 5) * s - 0.5))
    assert rows.min() == int(np.ceil((40 - 30) * s - 0.5)) and rows.max() == int(np.floor((50 - 30) * s - 0.5))
    with pytest.raises(BadInput, match="mask is empty"):
        crop_box(np.zeros((4, 4), bool))


def hand_crop(f, size=64):
    """The crop rule and its nearest-neighbour resampling, written out pixel by pixel."""
    rows, cols = np.nonzero(f["mask"])
    w, h = cols.max() + 1 - cols.min(), rows.max() + 1 - rows.min()
    side = 1.5 * max(w, h)
    x0, y0 = (cols.min() + cols.max() + 1) / 2 - side / 2, (rows.min() + rows.max() + 1) / 2 - side / 2
    out = {
        "rgb": np.zeros((size, size, 3), np.uint8),
        "depth": np.zeros((size, size)),
        "mask": np.zeros((size, size), bool),
    }
    for j in range(size):
        for i in range(size):
            u, v = int(np.floor(x0 + (i + 0.5) * side / size)), int(np.floor(y0 + (j + 0.5) * side / size))
            if 0 <= u < 640 and 0 <= v < 480:
                out["rgb"][j, i], out["depth"][j, i], out["mask"][j, i] = (
                    f["rgb"][v, u],
                    f["depth"][v, u],
                    f["mask"][v, u],
                )
    s = size / side
    fx, cx, cy = 577.5, 319.5 + 0.5, 239.5 + 0.5
    out["K"] = np.array([[fx * s, 0, (cx - x0) * s], [0, fx * s, (cy - y0) * s], [0, 0, 1]])
    return out, (x0, y0, side)  # fmt: skip


def test_full_frame_agrees_with_the_crop_path(model, frame):
    p = predict_frame(model, frame["rgb"], frame["depth"], frame["mask"], K_CV, "mug")
    c, (x0, y0, side) = hand_crop(frame)
    assert (p.crop["x0"], p.crop["y0"], p.crop["side"]) == pytest.approx((x0, y0, side))
    assert np.allclose(p.crop["K"], c["K"])
    q = predict(model, c["rgb"], c["depth"], c["mask"], c["K"], "mug")
    assert np.allclose(p.points, q.points, atol=1e-9)
    for a, b in ((p.R, q.R), (p.t, q.t), (p.size, q.size), (p.nocs, q.nocs)):
        assert np.allclose(a, b, atol=1e-5)
    # the points are the frame's own measurements: each projects (full-frame K) onto a mask pixel of that depth
    K = frame["K_ours"]
    u = p.points[:, 0] / p.points[:, 2] * K[0, 0] + K[0, 2]
    v = p.points[:, 1] / p.points[:, 2] * K[1, 1] + K[1, 2]
    iu, iv = np.floor(u).astype(int), np.floor(v).astype(int)
    assert frame["mask"][iv, iu].mean() > 0.99
    assert np.mean(np.abs(frame["depth"][iv, iu] - p.points[:, 2]) < 1e-9) > 0.99


def test_sensor_conventions_give_the_same_prediction(model, frame):
    ref = predict_frame(model, frame["rgb"], frame["depth"], frame["mask"], K_CV, "mug")
    mm = frame["depth_mm"]
    camera = np.stack([mm % 256, mm // 256, np.zeros_like(mm)], -1).astype(np.uint8)  # CAMERA: G x 256 + R
    ids = np.where(frame["mask"], 3, 255).astype(np.uint8)  # NOCS: instance 3, 255 = background
    K_ours = frame["K_ours"]
    variants = [
        dict(depth=mm, depth_scale=0.001),
        dict(depth=camera, depth_scale=0.001),
        dict(mask=frame["mask"].astype(np.uint8) * 255),
        dict(mask=frame["mask"].astype(np.uint8)),
        dict(mask=ids, instance=3),
        dict(rgb=frame["rgb"] / 255.0),
        dict(K=[577.5, 577.5, 319.5, 239.5]),
        dict(K=K_ours, k_convention="legau"),
    ]
    for kw in variants:
        args = {"rgb": frame["rgb"], "depth": frame["depth"], "mask": frame["mask"], "K": K_CV, **kw}
        p = predict_frame(model, category="mug", **args)
        assert np.allclose(p.R, ref.R, atol=1e-5) and np.allclose(p.t, ref.t, atol=1e-6), list(kw)
    with pytest.raises(BadInput, match="--instance"):
        predict_frame(model, frame["rgb"], frame["depth"], ids, K_CV, "mug")
    with pytest.raises(BadInput, match="--depth-scale 0.001"):
        predict_frame(model, frame["rgb"], mm, frame["mask"], K_CV, "mug")


def test_a_full_frame_k_with_a_crop_is_refused(model, frame):
    c, _ = hand_crop(frame)
    with pytest.raises(BadInput, match="full-frame K given with a crop"):
        predict(model, c["rgb"], c["depth"], c["mask"], frame["K_ours"], "mug")
    with pytest.raises(BadInput, match="not in metres"):
        predict(model, c["rgb"], c["depth"] * 1000, c["mask"], c["K"], "mug")
    with pytest.raises(BadInput, match="instance-id image"):
        predict(model, c["rgb"], c["depth"], np.where(c["mask"], 3, 255).astype(np.uint8), c["K"], "mug")
    assert predict(model, c["rgb"], c["depth"], c["mask"].astype(np.uint8) * 255, c["K"], "mug").n_valid > 0
    # a whole frame given as the crop (with its own K, so no guard can tell from K): a warning that says what to use
    with pytest.warns(UserWarning, match="a full frame\\? Use predict_frame"):
        predict(model, frame["rgb"], frame["depth"], frame["mask"], frame["K_ours"], "mug")


def test_cli_on_frame_files(capsys, tmp_path, model, frame):
    ck = tmp_path / "m.pt"
    save_checkpoint(ck, model, step=0)
    imsave(tmp_path / "color.png", frame["rgb"], check_contrast=False)
    imsave(tmp_path / "depth.png", frame["depth_mm"], check_contrast=False)  # 16-bit PNG, millimetres
    imsave(tmp_path / "mask.png", frame["mask"].astype(np.uint8) * 255, check_contrast=False)
    imsave(tmp_path / "ids.png", np.where(frame["mask"], 3, 255).astype(np.uint8), check_contrast=False)
    base = ["predict", "--checkpoint", str(ck), "--rgb", str(tmp_path / "color.png"), "--depth",
            str(tmp_path / "depth.png"), "--intrinsics", "577.5,577.5,319.5,239.5", "--category", "mug"]  # fmt: skip
    out = tmp_path / "o"
    argv = base + ["--mask", str(tmp_path / "mask.png"), "--depth-scale", "0.001", "--json", str(tmp_path / "p.json")]
    assert main(argv + ["--out", str(out)]) == 0
    rec = json.loads((tmp_path / "p.json").read_text())
    assert set(rec) == {"R", "t", "size", "category", "pose_from", "refine", "refined", "crop", "points"}
    assert set(rec["crop"]) == {"x0", "y0", "side", "K"}
    # what the sensor filter did, in frame pixels: a clean rendered mask keeps every pixel
    n = int(frame["mask"].sum())
    assert rec["points"]["mask_pixels"] == n and rec["points"]["kept"] + sum(rec["points"]["dropped"].values()) == n
    assert json.loads((out / "prediction.json").read_text()) == rec and (out / "predict.png").stat().st_size > 1000
    ref = predict_frame(model, frame["rgb"], frame["depth"], frame["mask"], K_CV, "mug")
    assert np.allclose(rec["R"], ref.R, atol=1e-5) and np.allclose(rec["t"], ref.t, atol=1e-6)
    capsys.readouterr()

    def error(argv):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err
        return err

    assert "--depth-scale 0.001" in error(base + ["--mask", str(tmp_path / "mask.png"), "--out", str(out)])
    assert "--instance ID" in error(base + ["--mask", str(tmp_path / "ids.png"), "--depth-scale", "0.001"])
    assert main(base + ["--mask", str(tmp_path / "ids.png"), "--depth-scale", "0.001", "--instance", "3",
                        "--out", str(out)]) == 0  # fmt: skip
    assert "needs --mask" in error(base[:-2] + ["--category", "mug"])
    np.savez(tmp_path / "crop.npz", rgb=np.zeros((64, 64, 3), np.uint8), depth=np.full((64, 64), 0.6),
             mask=np.ones((64, 64), bool), K=frame["K_ours"])  # fmt: skip
    assert "full-frame K" in error(["predict", "--checkpoint", str(ck), "--input", str(tmp_path / "crop.npz"),
                                    "--category", "mug", "--out", str(out)])  # fmt: skip


def test_implausible_depth_units_and_intrinsics_are_refused_in_one_line(model, frame):
    """The defects a new user met: each returned a far-off pose with exit 0 before."""
    rgb, mask, mm = frame["rgb"], frame["mask"], frame["depth_mm"]
    with pytest.raises(BadInput, match=r"lies 0\.1 cm from the camera.*--depth-scale 1 would fit"):
        predict_frame(model, rgb, frame["depth"], mask, K_CV, "mug", depth_scale=0.001)  # metres as millimetres
    with pytest.raises(BadInput, match=r"--depth-scale 0\.0002 would fit"):
        predict_frame(model, rgb, mm * 5, mask, K_CV, "mug", depth_scale=0.001)  # TUM: 5 steps per mm
    with pytest.raises(BadInput, match="8-bit image"):
        predict_frame(model, rgb, (mm // 10).astype(np.uint8), mask, K_CV, "mug", depth_scale=0.01)
    with pytest.raises(BadInput, match=r"principal point \(577\.5, 577\.5\) lies outside the 640 x 480 frame"):
        predict_frame(model, rgb, frame["depth"], mask, [319.5, 239.5, 577.5, 577.5], "mug")
    for bad in ([0, 0, 319.5, 239.5], [-577.5, 577.5, 319.5, 239.5], [np.nan, 577.5, 319.5, 239.5]):
        with pytest.raises(BadInput, match="positive focal lengths"):
            predict_frame(model, rgb, frame["depth"], mask, bad, "mug")
    one = np.zeros_like(mask)
    one[tuple(np.argwhere(mask)[len(np.argwhere(mask)) // 2])] = True
    with pytest.raises(BadInput, match=r"the mask has 1 frame pixel and only 1 is valid.*at least 16"):
        predict_frame(model, rgb, frame["depth"], one, K_CV, "mug")  # not upsampled into 1,764 crop pixels
    with pytest.raises(BadInput, match=r"all of them are 0 or NaN"):
        predict_frame(model, rgb, np.zeros_like(frame["depth"]), mask, K_CV, "mug")
    p = predict_frame(model, rgb, frame["depth"], mask, K_CV, " Mug ")  # names match case- and space-insensitively
    assert p.filter["kept"] == mask.sum()


def test_warnings_name_the_callers_line_not_torch(model, frame):
    import warnings

    depth = frame["depth"].copy()
    c, _ = hand_crop({**frame, "depth": depth})
    c["depth"][c["mask"]] = np.where(np.arange(c["mask"].sum()) % 7 == 0, np.nan, c["depth"][c["mask"]])
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        predict(model, c["rgb"], c["depth"], c["mask"], c["K"], "mug")
    assert [x.filename for x in w] == [__file__] and "dropped" in str(w[0].message)
