"""Pose of objects with a front: the levers of the recipe, each against an independent computation.

- `rotation_angle_loss` equals the metric's angle (metrics.rotation_error_deg, numpy) in radians, for both
  symmetry labels, and its gradient is finite at zero error and matches finite differences;
- a fixed `pose_length` weighs a centimetre the same on every object; the diagonal did not;
- `confidence_loss` is minimised at b = the error (the Laplace NLL's closed form);
- `weighted_pose_from_nocs` recovers a known similarity, and with low confidence on corrupted points matches an
  Umeyama fit of the clean points alone; `mean_rotation` lies halfway along the geodesic;
- the three pose heads start with zero translation and size offsets; the confidence head leaves every other weight of a
  training step exactly as without it;
- `--pose-from`: an unknown name and a checkpoint without confidences each get one line and exit 2.
"""

import math

import numpy as np
import pytest
import torch

from legau_min import losses as L
from legau_min.estimators import POSE_FROM, check_pose_from, estimate_pose
from legau_min.geometry import (
    mean_rotation,
    random_rotation,
    rot_y,
    rotation_angle_deg,
    umeyama,
    weighted_pose_from_nocs,
)
from legau_min.metrics import rotation_error_deg
from legau_min.model import Config
from legau_min.variants import build_model

torch.set_num_threads(1)


def test_rotation_angle_loss_is_the_metrics_angle_in_radians():
    rng = np.random.default_rng(0)
    R_gt = random_rotation(rng, 8)
    # errors from 0.5 to 170 degrees about random axes
    angles = np.deg2rad(np.array([0.5, 3.0, 10.0, 30.0, 60.0, 90.0, 120.0, 170.0]))
    axes = rng.normal(size=(8, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    K = np.stack([np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]]) for a in axes])
    dR = np.eye(3) + np.sin(angles)[:, None, None] * K + (1 - np.cos(angles))[:, None, None] * K @ K  # Rodrigues
    R_pred = dR @ R_gt
    for sym in ("none", "y-cone"):
        want = np.deg2rad(rotation_error_deg(R_pred, R_gt, [sym] * 8))
        got = [float(L.rotation_angle_loss(torch.from_numpy(R_pred[i : i + 1]), torch.from_numpy(R_gt[i : i + 1]),
                                           [sym])) for i in range(8)]  # fmt: skip
        np.testing.assert_allclose(got, want, atol=1e-6)
    # a turn about the symmetry axis is no error for y-cone, and the full angle for none
    spun = R_gt @ rot_y(0.7)
    assert float(L.rotation_angle_loss(torch.from_numpy(spun), torch.from_numpy(R_gt), ["y-cone"] * 8)) < 1e-5
    assert float(L.rotation_angle_loss(torch.from_numpy(spun), torch.from_numpy(R_gt), ["none"] * 8)) == pytest.approx(
        0.7
    )


def test_rotation_angle_loss_gradient_is_finite_at_zero_and_matches_finite_differences():
    from legau_min.geometry import rotation_6d_to_matrix

    rng = np.random.default_rng(1)
    R = torch.from_numpy(random_rotation(rng, 3))
    x = (torch.cat([R[:, :, 0], R[:, :, 1]], -1)).clone().requires_grad_(True)  # the exact 6D of R
    for sym in ("none", "y-cone"):
        loss = L.rotation_angle_loss(rotation_6d_to_matrix(x, y_first=True), R, [sym] * 3)
        (g,) = torch.autograd.grad(loss, x)
        assert torch.isfinite(g).all()
    x0 = x.detach() + 0.05 * torch.from_numpy(rng.normal(size=(3, 6)))

    def f(v):
        return L.rotation_angle_loss(rotation_6d_to_matrix(v, y_first=True), R, ["none", "y-cone", "none"])

    assert torch.autograd.gradcheck(f, (x0.clone().requires_grad_(True),), eps=1e-6, atol=1e-5)


def test_a_fixed_pose_length_weighs_a_centimetre_the_same_on_every_object():
    gt = torch.zeros(2, 3)
    pred = torch.tensor([[0.01, 0.0, 0.0], [0.01, 0.0, 0.0]])  # 1 cm on both: a mug (0.15 m) and a laptop (0.45 m)
    diag = torch.tensor([0.15, 0.45])
    per_obj = [float(L.translation_loss(pred[i : i + 1], gt[i : i + 1], diag[i : i + 1])) for i in range(2)]
    assert per_obj[1] / per_obj[0] == pytest.approx(1 / 3)  # what the first recipe did
    fixed = [float(L.translation_loss(pred[i : i + 1], gt[i : i + 1], 0.2)) for i in range(2)]
    assert fixed[0] == fixed[1] == pytest.approx(0.01 / 0.2 / 3)
    assert float(L.size_loss(pred, gt, 0.2)) == pytest.approx(0.01 / 0.2 / 3)
    with pytest.raises(ValueError, match="> 0"):
        L.translation_loss(pred, gt, 0.0)
    # 0.2 m is the harmonic mean of the categories' middle diagonals: the average weight of a centimetre is kept
    from legau_min.categories import CATEGORY_NAMES, get_category

    mids = [np.mean(get_category(c).diag_range) for c in CATEGORY_NAMES]
    assert 1 / np.mean(1 / np.array(mids)) == pytest.approx(0.2, rel=0.02)
    assert L.LossWeights(pose_length=0.2).pose_length == 0.2
    with pytest.raises(ValueError, match="pose_length"):
        L.LossWeights(pose_length=-1.0)
    with pytest.raises(ValueError, match="rotation_form"):
        L.LossWeights(rotation_form="quaternion")


def test_confidence_loss_is_minimised_at_the_error():
    err = torch.tensor([[0.01, 0.05, 0.2]])
    log_b = torch.log(err).clone().requires_grad_(True)  # d/ds (e exp(-s) + s) = 1 - e exp(-s) = 0 at s = log e
    (g,) = torch.autograd.grad(L.confidence_loss(log_b, err), log_b)
    assert g.abs().max() < 1e-7
    for shift in (-0.3, 0.3):
        assert float(L.confidence_loss(log_b.detach() + shift, err)) > float(L.confidence_loss(log_b.detach(), err))
    err_g = err.clone().requires_grad_(True)
    L.confidence_loss(log_b.detach().requires_grad_(True), err_g).backward()
    assert err_g.grad is None  # the error is detached: the NOCS never learns to look confident


def _similarity(rng, n=400):
    R, t, s = random_rotation(rng), rng.normal(size=3) * 0.1 + [0, 0, 0.7], 0.25
    nocs = rng.uniform(0.1, 0.9, size=(n, 3))
    pts = s * (nocs - 0.5) @ R.T + t
    return R, t, s, nocs, pts


def test_weighted_pose_from_nocs_recovers_a_similarity_and_ignores_distrusted_points():
    rng = np.random.default_rng(2)
    R, t, s, nocs, pts = _similarity(rng)
    Rw, tw, size, scale = weighted_pose_from_nocs(nocs, pts, np.zeros(len(nocs)))
    assert rotation_angle_deg(Rw, R) < 1e-6 and np.allclose(tw, t) and scale == pytest.approx(s)
    assert np.all(size <= s * 0.8 + 1e-9) and np.all(size > s * 0.75)  # the 99th percentile of |nocs - 0.5| <= 0.4
    bad = rng.random(len(nocs)) < 0.2  # a fifth of the points corrupted, and distrusted (b 100 x larger)
    noisy = nocs.copy()
    noisy[bad] = rng.uniform(0, 1, size=(bad.sum(), 3))
    log_b = np.where(bad, np.log(1.0), np.log(0.01))
    Rw, tw, _, _ = weighted_pose_from_nocs(noisy, pts, log_b)
    s_ref, R_ref, t_ref = umeyama(noisy[~bad] - 0.5, pts[~bad])  # the clean points alone, unweighted
    assert rotation_angle_deg(Rw, R_ref) < 0.05 and np.abs(tw - t_ref).max() < 2e-4
    assert rotation_angle_deg(umeyama(noisy - 0.5, pts)[1], R) > 10 * rotation_angle_deg(Rw, R)


def test_mean_rotation_is_halfway_along_the_geodesic():
    rng = np.random.default_rng(3)
    Ra = random_rotation(rng)
    Rb = Ra @ rot_y(1.0)
    np.testing.assert_allclose(mean_rotation(Ra, Rb), Ra @ rot_y(0.5), atol=1e-12)
    np.testing.assert_allclose(mean_rotation(Ra, Rb, wa=1.0), Ra, atol=1e-12)


def test_estimators_agree_on_a_perfect_sample():
    rng = np.random.default_rng(4)
    R, t, s, nocs, pts = _similarity(rng)
    head = (R, t, np.full(3, 0.8 * s))
    for name in POSE_FROM:
        Re, te, _ = estimate_pose(name, head, nocs, pts, np.zeros(len(nocs)), seed=0)
        assert rotation_angle_deg(Re, R) < 1e-4 and np.allclose(te, t, atol=1e-6), name
    with pytest.raises(ValueError, match="log_b"):
        estimate_pose("fused", head, nocs, pts, None)


def test_three_heads_start_at_zero_offsets_and_the_confidence_is_detached():
    torch.manual_seed(0)
    m = build_model(Config.tiny(feature_dim=8, pose_heads="three", nocs_confidence=True, use_field=False),
                    image_encoder=_encoder()).eval()  # fmt: skip
    b = _batch(m.cfg)
    out = m(b)
    assert out.nocs_log_b.shape == (2, m.cfg.n_points)
    np.testing.assert_allclose(out.nocs_log_b.detach(), math.log(0.05), rtol=1e-6)
    np.testing.assert_allclose(out.size.detach(), m.mean_sizes[b.category_id], atol=1e-7)  # ds starts at 0
    L.confidence_loss(out.nocs_log_b, torch.rand(2, m.cfg.n_points)).backward()
    reached = {n.split(".")[0] for n, p in m.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}
    assert reached == {"nocs_confidence"}
    with pytest.raises(ValueError, match="pose_heads"):
        Config.tiny(pose_heads="two")


def test_a_training_step_with_the_confidence_leaves_every_other_weight_as_without_it(tmp_path):
    """The confidence head is an add-on: one optimiser step of the same recipe, with and without it, gives
    bit-identical weights everywhere else (the same initialisation, its own gradient clip, detached inputs)."""
    from legau_min import data
    from legau_min.train import TrainConfig, TrainData, make_optimizer, train_step

    root = tmp_path / "d"
    data.make_dataset(root, ["camera"], 1, 4, 1, 2, seed=0, progress=False)
    states = []
    for conf in (False, True):
        tc = TrainConfig(config="tiny", data=str(root), steps=2, batch_size=2, model={"nocs_confidence": conf},
                         render_objects=1, field_samples=1)  # fmt: skip
        from legau_min.encoder import load_feature_pca, load_image_encoder

        enc, pca = load_image_encoder(), load_feature_pca()
        td = TrainData(root, "train", enc, pca, cache=False)
        torch.manual_seed(tc.seed)
        model = build_model(tc.model_config(feature_dim=pca.out_dim), image_encoder=enc)
        opt = make_optimizer(model, tc)
        for step in range(2):
            r = train_step(model, opt, td, step, tc)
        assert ("nocs_conf" in r) == conf
        states.append({k: v.clone() for k, v in model.state_dict().items() if not k.startswith("nocs_confidence")})
    assert states[0].keys() == states[1].keys()
    for k in states[0]:
        assert torch.equal(states[0][k], states[1][k]), k


def test_pose_from_bad_input_is_one_line(capsys, tiny_ckpt):
    from legau_min.errors import BadInput

    with pytest.raises(BadInput, match="choose one of head, nocs, nocs_weighted, fused"):
        check_pose_from("umeyama")
    with pytest.raises(BadInput, match="trained without them"):
        check_pose_from("fused", Config.tiny())
    check_pose_from("fused", Config.tiny(nocs_confidence=True))
    from legau_min.__main__ import main

    for argv, expected in ((["eval", "--pose-from", "umeyama"], "choose one of head, nocs, nocs_weighted, fused"),
                           (["eval", "--checkpoint", str(tiny_ckpt), "--data", "data_samples/legau_samples",
                             "--split", "val", "--pose-from", "nocs_weighted"], "trained without them")):  # fmt: skip
        code = main(argv)
        err = capsys.readouterr().err
        lines = [x for x in err.splitlines() if x.strip() and not x.startswith("medoid")]
        assert code == 2 and len(lines) == 1 and expected in lines[0], err


def _encoder():
    from legau_min.encoder import load_image_encoder

    return load_image_encoder()


def _batch(cfg):
    from types import SimpleNamespace

    from legau_min.text import category_text_embeddings

    g = torch.Generator().manual_seed(0)
    B, N = 2, cfg.n_points
    emb = torch.as_tensor(category_text_embeddings(), dtype=torch.float32)
    return SimpleNamespace(rgb=torch.rand(B, 3, 64, 64, generator=g), points=0.1 * torch.randn(B, N, 3, generator=g)
                           + torch.tensor([0.0, 0.0, 0.7]), uv=64 * torch.rand(B, N, 2, generator=g),
                           category_id=torch.tensor([2, 4]), text_emb=emb[[2, 4]])  # fmt: skip


def test_the_choice_rule_and_auto_read_what_tune_pose_records(tmp_path, capsys):
    from legau_min.checkpoints import load_checkpoint, save_checkpoint
    from legau_min.estimators import choose, resolve_pose_from
    from legau_min.evaluate import main as eval_main
    from legau_min.evaluate import tune_pose_main

    r = {"head": {"5deg2cm": 0.70, "IoU75": 0.80}, "nocs": {"5deg2cm": 0.75, "IoU75": 0.60},
         "fused": {"5deg2cm": 0.74, "IoU75": 0.80}, "nocs_weighted": {"5deg2cm": 0.72, "IoU75": 0.81}}  # fmt: skip
    assert choose(r) == "fused"  # nocs is better at 5deg2cm but loses IoU75
    assert choose({"head": r["head"], "nocs": r["nocs"]}) == "head"
    torch.manual_seed(0)
    path = tmp_path / "conf.pt"
    save_checkpoint(
        # observed_planes off: its layers shift the random draws, and this seed's untrained NOCS then give RANSAC no
        # inliers at all (the test is about the record, not about an untrained model's pose)
        path,
        build_model(Config.tiny(feature_dim=16, nocs_confidence=True, observed_planes=False), image_encoder=_encoder()),
        step=0,  # fmt: skip
    )
    assert resolve_pose_from("auto", load_checkpoint(path)[0]) == "head"  # nothing recorded: the head
    assert tune_pose_main(["--checkpoint", str(path), "--data", "data_samples/legau_samples", "--write"]) == 0
    out = capsys.readouterr().out
    assert all(f"| {n} |" in out for n in POSE_FROM)
    model, blob = load_checkpoint(path)
    assert blob["pose_from"]["chosen"] in POSE_FROM and resolve_pose_from("auto", model) == blob["pose_from"]["chosen"]
    assert eval_main(["--checkpoint", str(path), "--data", "data_samples/legau_samples", "--split", "val",
                      "--max-samples", "12", "--no-field-metrics"]) == 0  # fmt: skip
    assert f"pose from {blob['pose_from']['chosen']}" in capsys.readouterr().out
    from legau_min.errors import BadInput

    with pytest.raises(BadInput, match="never for choosing"):
        tune_pose_main(["--checkpoint", str(path), "--split", "test"])


def test_bench_pose_times_every_estimator_the_checkpoint_supports(capsys, tiny_ckpt):
    from legau_min.model_bench import bench_pose_main

    assert bench_pose_main(["--checkpoint", str(tiny_ckpt), "--crops", "2"]) == 0
    out = capsys.readouterr().out
    assert "pose from head" in out and "pose from nocs " in out and "fused" not in out  # no confidences in it


def test_fused_turns_a_y_cone_fit_onto_the_head_before_averaging():
    from legau_min.estimators import align_about_y

    rng = np.random.default_rng(9)
    R_h = random_rotation(rng)
    np.testing.assert_allclose(align_about_y(R_h @ rot_y(2.5), R_h), R_h, atol=1e-12)  # any turn about y undone
    R, t, s, nocs, pts = _similarity(rng)
    head = (R @ rot_y(2.0), t, np.full(3, 0.8 * s))  # the head's turn about y: 2 rad from the fit's
    Rf, _, _ = estimate_pose("fused", head, nocs, pts, np.zeros(len(nocs)), sym="y-cone")
    assert rotation_angle_deg(Rf, head[0]) < 1e-6  # the same y axis: the mean is the head's rotation
    Rn, _, _ = estimate_pose("fused", head, nocs, pts, np.zeros(len(nocs)), sym="none")
    assert rotation_angle_deg(Rn, head[0]) > 45  # without the turn the mean is half-way (57 deg)


def test_auto_reads_a_recorded_choice_other_than_the_head(tmp_path, capsys):
    from legau_min.checkpoints import load_checkpoint, read_checkpoint, save_checkpoint
    from legau_min.estimators import RECORD_KEY, resolve_pose_from
    from legau_min.evaluate import main as eval_main
    from legau_min.variants import build_model

    torch.manual_seed(0)
    path = tmp_path / "conf.pt"
    save_checkpoint(
        # observed_planes off: its layers shift the random draws, and this seed's untrained NOCS then give RANSAC no
        # inliers at all (the test is about the record, not about an untrained model's pose)
        path,
        build_model(Config.tiny(feature_dim=16, nocs_confidence=True, observed_planes=False), image_encoder=_encoder()),
        step=0,  # fmt: skip
    )
    blob = read_checkpoint(path)
    blob[RECORD_KEY] = {"chosen": "nocs_weighted", "rule": "by hand", "chosen_on": "a test", "candidates": {}}
    torch.save(blob, path)
    assert resolve_pose_from("auto", load_checkpoint(path)[0]) == "nocs_weighted"
    assert resolve_pose_from("auto", blob) == "nocs_weighted" and resolve_pose_from("head", blob) == "head"
    assert eval_main(["--checkpoint", str(path), "--data", "data_samples/legau_samples", "--split", "val",
                      "--max-samples", "8", "--no-field-metrics"]) == 0  # fmt: skip
    assert "pose from nocs_weighted" in capsys.readouterr().out
