"""predict(): the points it builds round-trip through the pinhole model, its output is a valid pose, and every
bad input named in the issue gets a clear error (NaN/zero depth dropped with a warning, too few points, an
empty mask, an unknown category, wrong shapes, a truncated or foreign checkpoint)."""

import warnings

import numpy as np
import pytest
import torch

from legau_min.data import DEPTH_UNIT, SAMPLES_DIR, LegauDataset
from legau_min.geometry import project
from legau_min.predict import MIN_POINTS, predict, prediction_figure, sample_points
from legau_min.train import save_checkpoint

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def sample():
    ds = LegauDataset(SAMPLES_DIR, "val")
    rec = ds.record(5)
    return {"rgb": rec["rgb"], "depth": rec["depth"] * DEPTH_UNIT, "mask": rec["mask"], "K": rec["K"],
            "category": "bottle" if int(ds.instances["category_id"][rec["instance"]]) == 0 else None, "rec": rec}  # fmt: skip


def args(s, **kw):
    d = {k: s[k] for k in ("rgb", "depth", "mask", "K")}
    d.update(kw)
    return d


def test_points_round_trip_through_the_camera(sample):
    pts, uv, n_valid, n_dropped = sample_points(sample["depth"], sample["mask"], sample["K"].astype(np.float64), 500)
    uv2, z = project(pts, sample["K"].astype(np.float64))
    assert np.allclose(uv2, uv, atol=1e-9)
    rows, cols = np.floor(uv[:, 1]).astype(int), np.floor(uv[:, 0]).astype(int)
    assert np.allclose(z, sample["depth"][rows, cols]) and sample["mask"][rows, cols].all()
    assert n_valid == sample["mask"].sum() and n_dropped == 0
    assert np.allclose(uv % 1, 0.5)  # pixel centres


def test_predict_returns_a_pose(model, sample):
    assert sample["category"] == "bottle"
    p = predict(model, **args(sample), category="bottle")
    assert np.allclose(p.R.T @ p.R, np.eye(3), atol=1e-5) and np.linalg.det(p.R) == pytest.approx(1, abs=1e-5)
    assert p.t.shape == (3,) and p.size.shape == (3,) and p.nocs.shape == (model.cfg.n_points, 3)
    assert p.gaussians["means"].shape == (model.cfg.n_gaussians, 3)
    # the translation head is a residual from the points' centroid: within the object's reach of it
    assert np.linalg.norm(p.t - p.points.mean(0)) < 0.5
    q = predict(model, **args(sample), category="bottle", pose_from="nocs")
    assert q.pose_from == "nocs" and np.allclose(q.R.T @ q.R, np.eye(3), atol=1e-6)
    fig = prediction_figure(p, sample["rgb"], sample["K"])
    assert len(fig.axes) >= 5


def test_the_shipped_model_poses_a_held_out_sample_against_its_truth(sample):
    """The untrained model above checks the paths; the shipped one must get the pose of a held-out crop right: a
    bottle of the val split, whose true pose the dataset stores (y-cone: only its y axis is defined), by the head
    and by NOCS + Umeyama, within the benchmark's 5 degrees and 2 cm and its size within 5 %."""
    from legau_min.checkpoints import SHIPPED_CHECKPOINT, load_checkpoint

    shipped, _ = load_checkpoint(SHIPPED_CHECKPOINT)
    rec = sample["rec"]
    for pose_from in ("head", "nocs"):
        p = predict(shipped, **args(sample), category="bottle", pose_from=pose_from)
        y_deg = np.degrees(np.arccos(np.clip(p.R[:, 1] @ rec["R"][:, 1], -1, 1)))
        assert y_deg < 5 and np.linalg.norm(p.t - rec["t"]) < 0.02, (pose_from, y_deg, p.t - rec["t"])
        assert np.allclose(p.size, rec["size"], rtol=0.05), (pose_from, p.size, rec["size"])


def test_prediction_figure_shows_the_fields_depth_beside_the_truth(model, sample):
    """With the true depths of two views the figure gets a second row: true depth, the field's depth, |error|, per
    view; the |error| panel's mean is evaluate.masked_depth_error of the same render."""
    from legau_min.evaluate import masked_depth_error
    from legau_min.predict import render_prediction

    ds = LegauDataset(SAMPLES_DIR, "val")
    inst = int(sample["rec"]["instance"])
    sup = ds.instances
    vm, Ks = torch.as_tensor(sup["sup_viewmat"][inst][:2]), torch.as_tensor(sup["sup_K"][inst][:2])
    res, true_depth = sup["sup_rgb"].shape[2], sup["sup_depth"][inst][:2].astype(np.float32)
    p = predict(model, **args(sample), category="bottle")
    fig = prediction_figure(p, sample["rgb"], sample["K"], views=(vm, Ks, sup["sup_rgb"][inst][:2], res, true_depth))
    titles = [ax.get_title() for ax in fig.axes]
    assert "true depth, view 0" in titles and "field's depth, view 1" in titles
    _, depth, alpha = render_prediction(p, vm, Ks, res, depth=True)
    want = masked_depth_error(*(torch.as_tensor(x) for x in (depth, true_depth, alpha, true_depth > 0))).numpy()
    shown = [float(t.split("mean ")[1]) for t in titles if t.startswith("|error|")]
    assert np.allclose(shown, want, atol=5e-4)  # printed to 3 decimals


def test_invalid_depth_is_dropped_with_a_warning(model, sample):
    depth = sample["depth"].copy()
    where = np.flatnonzero(sample["mask"])
    depth.flat[where[:5]] = np.nan
    depth.flat[where[5:12]] = 0.0
    with pytest.warns(UserWarning, match="dropped 12 of"):
        p = predict(model, **args(sample, depth=depth), category="bottle")
    assert p.n_dropped == 12 and np.isfinite(p.points).all() and (p.points[:, 2] > 0).all()


def test_too_few_points_and_empty_mask(model, sample):
    mask = np.zeros_like(sample["mask"])
    with pytest.raises(ValueError, match="mask is empty"):
        predict(model, **args(sample, mask=mask), category="bottle")
    mask.flat[np.flatnonzero(sample["mask"])[: MIN_POINTS - 1]] = True
    with pytest.raises(ValueError, match=f"only {MIN_POINTS - 1} mask pixels"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            predict(model, **args(sample, mask=mask), category="bottle")


def test_bad_shapes_and_category(model, sample):
    with pytest.raises(ValueError, match="unknown category 'spoon'"):
        predict(model, **args(sample), category="spoon")
    with pytest.raises(ValueError, match=r"rgb must be an \(H, W, 3\)"):
        predict(model, **args(sample, rgb=sample["rgb"].transpose(2, 0, 1)), category="bottle")
    with pytest.raises(ValueError, match="depth must be"):
        predict(model, **args(sample, depth=sample["depth"][:-4]), category="bottle")
    with pytest.raises(ValueError, match="mask must be"):
        predict(model, **args(sample, mask=sample["mask"][:, :-1]), category="bottle")
    with pytest.raises(ValueError, match="K must be the 3 x 3"):
        predict(model, **args(sample, K=np.eye(4)), category="bottle")
    with pytest.raises(ValueError, match="multiples of 4"):
        s = {k: sample[k][:62, :62] for k in ("rgb", "depth", "mask")}
        predict(model, **args(sample, **s), category="bottle")
    with pytest.raises(ValueError, match=r"in \[0, 1\]"):
        predict(model, **args(sample, rgb=sample["rgb"].astype(np.float32)), category="bottle")
    with pytest.raises(ValueError, match="pose-from"):
        predict(model, **args(sample), category="bottle", pose_from="icp")


def test_bad_checkpoints(tmp_path, model, sample):
    p = tmp_path / "m.pt"
    save_checkpoint(p, model, step=0)
    raw = p.read_bytes()
    (tmp_path / "cut.pt").write_bytes(raw[:1000])
    with pytest.raises(RuntimeError, match="truncated"):
        predict(tmp_path / "cut.pt", **args(sample), category="bottle")
    torch.save({"state_dict": {}}, tmp_path / "other.pt")
    with pytest.raises(RuntimeError, match="not a legau_min checkpoint"):
        predict(tmp_path / "other.pt", **args(sample), category="bottle")
    # a checkpoint loaded from disk predicts exactly what the module does
    a = predict(p, **args(sample), category="bottle")
    b = predict(model, **args(sample), category="bottle")
    assert np.allclose(a.R, b.R, atol=1e-6) and np.allclose(a.t, b.t, atol=1e-7)


def test_cli_writes_json_figure_and_ply(tmp_path, model):
    import json

    from legau_min.ply import load_ply
    from legau_min.predict import main

    ck = tmp_path / "m.pt"
    save_checkpoint(ck, model, step=0)
    assert main(["--checkpoint", str(ck), "--index", "7", "--out", str(tmp_path / "o"), "--ply"]) == 0
    rec = json.loads((tmp_path / "o" / "prediction.json").read_text())
    assert np.allclose(np.array(rec["R"]).T @ np.array(rec["R"]), np.eye(3), atol=1e-5)
    assert (tmp_path / "o" / "predict.png").stat().st_size > 1000
    means, quats, scales, opacities, colors = load_ply(tmp_path / "o" / "gaussians.ply")
    assert len(means) == model.cfg.n_gaussians and colors.shape[1] == 3 + model.cfg.feature_dim


def test_dense_nocs_fills_every_valid_mask_pixel(sample):
    from types import SimpleNamespace

    from legau_min.encoder import load_image_encoder
    from legau_min.model import LEGAU, Config
    from legau_min.predict import dense_nocs
    from legau_min.text import category_text_embeddings

    torch.manual_seed(0)  # a model that reads 256 points, so that the crop takes several passes
    model = LEGAU(Config.tiny(feature_dim=16, n_points=256), image_encoder=load_image_encoder()).eval()

    depth = sample["depth"].copy()
    depth.flat[np.flatnonzero(sample["mask"])[:7]] = 0.0  # no measurement there: no NOCS either
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = dense_nocs(model, sample["rgb"], depth, sample["mask"], sample["K"], "bottle", seed=3)
        again = dense_nocs(model, sample["rgb"], depth, sample["mask"], sample["K"], "bottle", seed=3)
    valid = sample["mask"] & (depth > 0)
    assert valid.sum() > 2 * model.cfg.n_points  # several passes
    assert np.array_equal(np.isfinite(m).all(-1), valid) and np.isnan(m[~valid]).all()
    np.testing.assert_array_equal(m, again)
    # With exactly N valid pixels there is one pass: the map is the NOCS head's output for those points,
    # built here by hand (pinhole back-projection of the pixel centres, in the seed's order).
    mask = np.zeros_like(sample["mask"])
    mask.flat[np.flatnonzero(valid)[: model.cfg.n_points]] = True
    one = dense_nocs(model, sample["rgb"], depth, mask, sample["K"], "bottle", seed=5)
    pix = np.random.default_rng(5).permutation(np.flatnonzero(mask))
    W, K = mask.shape[1], sample["K"].astype(np.float64)
    u, v = pix % W + 0.5, pix // W + 0.5
    z = depth.flat[pix]
    pts = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)
    t = lambda a: torch.as_tensor(a, dtype=torch.float32)[None]  # noqa: E731
    rgb = torch.as_tensor(sample["rgb"], dtype=torch.float32).permute(2, 0, 1)[None] / 255
    b = SimpleNamespace(rgb=rgb, points=t(pts), uv=t(np.stack([u, v], 1)), category_id=torch.tensor([0]),
                        text_emb=t(category_text_embeddings()[0]))  # fmt: skip
    with torch.no_grad():
        expect = model(b).nocs[0].double().numpy()
    np.testing.assert_allclose(one.reshape(-1, 3)[pix], expect, atol=1e-6)
