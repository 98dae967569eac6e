"""Training: the schedule, the cached encoder outputs, the rendered losses' indexing, checkpoints and --resume.

Every check compares against an independent computation: the closed-form schedule, the encoder run directly,
one `rasterize` call per (sample, view), and an uninterrupted run for --resume.
"""

import copy
import math
from dataclasses import replace

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from legau_min.data import SAMPLES_DIR
from legau_min.encoder import feature_targets, load_feature_pca, load_image_encoder
from legau_min.losses import LossWeights
from legau_min.model import LEGAU, Config
from legau_min.splat import rasterize
from legau_min.train import (
    CKPT_VERSION,
    SHARED_TRUNK,
    TrainConfig,
    TrainData,
    clip_effect,
    clip_gradients,
    export_model,
    field_count,
    grad_shares,
    load_checkpoint,
    loss_terms,
    lr_at,
    make_optimizer,
    read_checkpoint,
    read_log,
    render_gaussians,
    save_checkpoint,
    step_choices,
    train,
    train_step,
)

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def enc():
    return load_image_encoder(), load_feature_pca()


@pytest.fixture(scope="module")
def data(enc):
    return TrainData(SAMPLES_DIR, "train", *enc, cache=False)


def tiny_tc(tmp_path, **kw):
    d = dict(config="tiny", out=str(tmp_path), steps=4, batch_size=3, warmup=2, render_objects=2, render_views=2,
             val_samples=0, val_every=0, log_every=1, ckpt_every=100, progress=False)  # fmt: skip
    d.update(kw)
    return TrainConfig(**d)


def test_the_field_terms_reach_the_trunk_by_their_own_factors(tmp_path, enc, data):
    """With render_to_trunk = a and shape_to_trunk = b, the trunk's gradient of (rendered + 3D terms) is a times the
    rendered terms' plus b times the 3D terms' full-gradient ones (each measured alone at factor 1), and the
    decoder's gradient is the full one whatever a and b (the second decode of the splatted samples is the same
    values behind another factor)."""
    from legau_min.losses import RENDERED_TERMS, SHAPE_TERMS, total_loss

    torch.manual_seed(0)
    tc = tiny_tc(tmp_path, batch_size=4, render_objects=2, field_samples=3)
    model = LEGAU(tc.model_config(feature_dim=enc[1].out_dim), image_encoder=enc[0]).train()
    torch.nn.init.normal_(model.gaussians.out.weight, std=0.05)  # away from the zero start: every term has a gradient
    idx, views = step_choices(0, tc, len(data), 8)
    b, feats, targets = data.batch(idx)
    trunk = [p for n, p in model.named_parameters() if n.startswith("blocks.")]
    dec = list(model.gaussians.parameters())

    def grads(weights, names):
        terms = loss_terms(model, b, feats, targets, views, replace(tc, weights=weights))
        total, _ = total_loss({k: v for k, v in terms.items() if k in names}, weights)
        g = torch.autograd.grad(total, trunk + dec, allow_unused=True)
        return [torch.zeros_like(p) if x is None else x for p, x in zip(trunk + dec, g)]

    one = LossWeights(render_to_trunk=1.0, shape_to_trunk=1.0)
    g_r, g_s = grads(one, RENDERED_TERMS), grads(one, SHAPE_TERMS)
    both = grads(LossWeights(render_to_trunk=0.3, shape_to_trunk=0.05), RENDERED_TERMS + SHAPE_TERMS)
    n = len(trunk)
    for k, (r, sh, x) in enumerate(zip(g_r, g_s, both)):
        want = 0.3 * r + 0.05 * sh if k < n else r + sh
        assert torch.allclose(x, want, atol=1e-6, rtol=1e-4), k
    assert sum(float(x.abs().sum()) for x in g_s[:n]) > 0  # the 3D terms do reach the trunk


def test_geometry_terms_reach_the_trunk_by_their_own_factor(tmp_path, enc, data):
    """With render_to_trunk = a, shape_to_trunk = b and geometry_to_trunk = c, the trunk's gradient of every field
    term is a (colour, SSIM, feature) + b (3D) + c (depth, silhouette) times each group's full gradient (each
    measured alone at factor 1); the decoder gets the full gradient of each term, once."""
    from legau_min.losses import FIELD_TERMS, SHAPE_TERMS, total_loss

    torch.manual_seed(0)
    tc = tiny_tc(tmp_path, batch_size=4, render_objects=2, field_samples=3)
    model = LEGAU(tc.model_config(feature_dim=enc[1].out_dim), image_encoder=enc[0]).train()
    torch.nn.init.normal_(model.gaussians.out.weight, std=0.05)
    idx, views = step_choices(0, tc, len(data), 8)
    b, feats, targets = data.batch(idx)
    params = [p for n, p in model.named_parameters() if n.startswith("blocks.")] + list(model.gaussians.parameters())

    def grads(weights, names):
        terms = loss_terms(model, b, feats, targets, views, replace(tc, weights=weights))
        total, _ = total_loss({k: v for k, v in terms.items() if k in names}, weights)
        g = torch.autograd.grad(total, params, allow_unused=True)
        return [torch.zeros_like(p) if x is None else x for p, x in zip(params, g)]

    geometry, colour = ("depth", "mask"), ("rgb_l1", "rgb_ssim", "feature")
    one = LossWeights(render_to_trunk=1.0, shape_to_trunk=1.0)
    g_c, g_s, g_g = grads(one, colour), grads(one, SHAPE_TERMS), grads(one, geometry)
    for c_geo in (0.05, 0.3):  # 0.05 equals shape_to_trunk: the 3D terms' decode is reused
        w = LossWeights(render_to_trunk=0.01, shape_to_trunk=0.05, geometry_to_trunk=c_geo)
        got = grads(w, FIELD_TERMS)
        n = sum(1 for _ in model.blocks.parameters())
        for k, (c, sh, ge, x) in enumerate(zip(g_c, g_s, g_g, got)):
            want = 0.01 * c + 0.05 * sh + c_geo * ge if k < n else c + sh + ge
            assert torch.allclose(x, want, atol=1e-6, rtol=1e-4), (c_geo, k)
    assert sum(float(x.abs().sum()) for x in g_g[:n]) > 0  # depth and silhouette do reach the trunk


def test_lr_schedule_closed_form():
    tc = TrainConfig(lr=1e-3, warmup=10, steps=110, min_lr_ratio=0.1)
    assert lr_at(0, tc) == pytest.approx(1e-4)
    assert lr_at(9, tc) == pytest.approx(1e-3)
    assert lr_at(10, tc) == pytest.approx(1e-3)  # the cosine starts at the peak
    assert lr_at(60, tc) == pytest.approx(1e-4 + 0.9e-3 * 0.5)  # half-way: cos(pi / 2) = 0
    assert lr_at(110, tc) == pytest.approx(1e-4)
    for s in (20, 35, 80):
        p = (s - 10) / 100
        assert lr_at(s, tc) == pytest.approx(1e-3 * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * p))))
    short = TrainConfig(lr=1e-3, warmup=100, steps=50)  # the warm-up never takes more than a tenth of the run
    assert lr_at(0, short) == pytest.approx(2e-4) and lr_at(4, short) == pytest.approx(1e-3)


def test_step_choices_are_seeded_and_distinct():
    tc = TrainConfig(batch_size=8, render_objects=3, render_views=2, seed=5)
    a, va = step_choices(7, tc, 100, 8)
    b, vb = step_choices(7, tc, 100, 8)
    c, _ = step_choices(8, tc, 100, 8)
    assert np.array_equal(a, b) and np.array_equal(va, vb) and not np.array_equal(a, c)
    assert len(set(a.tolist())) == 8 and va.shape == (3, 2)
    assert all(len(set(r.tolist())) == 2 for r in va)


def test_cached_features_equal_the_encoder(enc, data):
    encoder, pca = enc
    b, feats, targets = data.batch([0, 17, 40])
    with torch.no_grad():
        direct = encoder(b.rgb)
        sup = b.sup_rgb.flatten(0, 1)  # (3 * V, 3, h, w)
        t_direct = feature_targets(encoder, pca, sup, out_hw=sup.shape[-2:]).view_as(targets)
    # fp16 storage: relative error ~ 1e-3
    assert torch.allclose(feats, direct, atol=2e-3 * direct.abs().max().item())
    assert torch.allclose(targets, t_direct, atol=2e-3 * t_direct.abs().max().item())


def test_render_gaussians_equals_one_call_per_view(enc, data):
    torch.manual_seed(0)
    model = LEGAU(Config.tiny(feature_dim=enc[1].out_dim), image_encoder=enc[0]).eval()
    b, feats, _ = data.batch([3, 50, 100])
    with torch.no_grad():
        out = model(b, image_features=feats)
        # give the Gaussians visible, distinct opacities so the comparison is not of empty images
        out.opacities = torch.rand_like(out.opacities) * 0.8 + 0.1
        rows = torch.tensor([2, 0])
        views = torch.tensor([[1, 5], [0, 3]])
        vm, K = b.sup_viewmat[rows[:, None], views], b.sup_K[rows[:, None], views]
        h, w = b.sup_rgb.shape[-2:]
        r = render_gaussians(out, rows, vm, K, w, h)
        for i, row in enumerate(rows.tolist()):
            for j in range(2):
                cols = torch.cat([out.colors[row], out.features[row]], -1)
                one = rasterize(out.means[row], out.quats[row], out.scales[row], out.opacities[row], cols,
                                vm[i, j], K[i, j], w, h)  # fmt: skip
                assert torch.allclose(r["rgb"][i, j], one.color[..., :3].permute(2, 0, 1), atol=1e-5)
                assert torch.allclose(r["feat"][i, j], one.color[..., 3:].permute(2, 0, 1), atol=1e-5)
                assert torch.allclose(r["depth"][i, j, 0], one.depth, atol=1e-5)


def test_loss_terms_all_present_finite_and_reach_the_field(tmp_path, enc, data):
    torch.manual_seed(0)
    tc = tiny_tc(tmp_path)
    model = LEGAU(tc.model_config(feature_dim=enc[1].out_dim), image_encoder=enc[0]).train()
    idx, views = step_choices(0, tc, len(data), 8)
    b, feats, targets = data.batch(idx)
    terms = loss_terms(model, b, feats, targets, views, tc)
    assert set(terms) == {
        "nocs",
        "rot",
        "trans",
        "size",
        "rgb_l1",
        "rgb_ssim",
        "depth",
        "feature",
        "mask",
        "occupancy",
        "anchor",
    }
    assert all(torch.isfinite(v) for v in terms.values())
    # the rendered terms alone must move the Gaussian decoder and the planes (the field)
    (terms["rgb_l1"] + terms["depth"]).backward()
    assert model.gaussians.out.weight.grad.abs().sum() > 0
    assert model.nocs_head.mlp[0].weight.grad is None or model.nocs_head.mlp[0].weight.grad.abs().sum() == 0
    # the pose terms, by hand: L1 on the 6D, translation and size in canonical units (|error| / diagonal), the
    # formulas loss_terms wrote inline before it called losses.pose_losses (the same values to 1e-6)
    with torch.no_grad():
        out = model(b, image_features=feats)
        hand_t = ((out.translation - b.t).abs() / b.scale[:, None]).mean()
        hand_s = ((out.size - b.size).abs() / b.scale[:, None]).mean()
        err6 = (out.rot6d - torch.cat([b.R[:, :, 0], b.R[:, :, 1]], -1)).abs()
        cone = torch.tensor([s == "y-cone" for s in b.sym])
        hand_r = torch.where(cone, err6[:, 3:].mean(-1), err6.mean(-1)).mean()
    for name, hand in (("trans", hand_t), ("size", hand_s), ("rot", hand_r)):
        assert float(terms[name].detach()) == pytest.approx(float(hand), rel=1e-6, abs=1e-7), name
    # the rendered terms, by hand: one `rasterize` per (sample i, view views[i][j]) against that sample's own
    # supervision image of that view, summed pixel by pixel (a wrong sample or view index changes the values)
    with torch.no_grad():
        out = model(b, image_features=feats, field_rows=field_count(tc, len(b), len(views)))
        sums = dict.fromkeys(("rgb", "depth", "n_in", "in", "out", "n_out", "feat"), 0.0)
        n_rgb = 0
        for i, vs in enumerate(views):
            for v in map(int, vs):
                cols = torch.cat([out.colors[i], out.features[i]], -1)
                one = rasterize(out.means[i], out.quats[i], out.scales[i], out.opacities[i], cols,
                                b.sup_viewmat[i, v], b.sup_K[i, v], *b.sup_rgb.shape[-2:][::-1])  # fmt: skip
                rgb, feat = one.color[..., :3].permute(2, 0, 1), one.color[..., 3:].permute(2, 0, 1)
                m = b.sup_mask[i, v, 0].bool()
                sums["rgb"] += float((rgb - b.sup_rgb[i, v]).abs().sum())
                n_rgb += rgb.numel()
                sums["depth"] += float((one.depth - b.sup_depth[i, v, 0]).abs()[m].sum())
                sums["n_in"] += int(m.sum())
                sums["in"] += float((1 - one.alpha)[m].sum())
                sums["out"] += float(one.alpha[~m].sum())
                sums["n_out"] += int((~m).sum())
                cos = F.cosine_similarity(feat, targets[i, v], dim=0, eps=1e-8)
                sums["feat"] += float((1 - cos)[m].sum())
    hand = {"rgb_l1": sums["rgb"] / n_rgb, "depth": sums["depth"] / sums["n_in"],
            "mask": 0.5 * (sums["in"] / sums["n_in"] + sums["out"] / sums["n_out"]), "feature": sums["feat"] / sums["n_in"]}  # fmt: skip
    for name, value in hand.items():
        assert float(terms[name].detach()) == pytest.approx(value, rel=1e-4, abs=1e-6), name


def test_resume_is_exact_and_ctrl_c_saves(tmp_path, enc, data):
    a = train(tiny_tc(tmp_path / "a"), data=data, log=lambda *_: None)
    assert not a["interrupted"] and a["step"] == 4

    def stop_at_2(step, res):
        if step == 2:
            raise KeyboardInterrupt

    tc_b = tiny_tc(tmp_path / "b")
    b = train(tc_b, data=data, callback=stop_at_2, log=lambda *_: None)
    assert b["interrupted"] and b["step"] == 2 and read_checkpoint(tmp_path / "b" / "last.pt")["step"] == 2
    ran = []  # the steps the resumed call trains: 3 and 4 only (a resume that started over would train all four)
    c = train(tc_b, resume=True, data=data, callback=lambda step, res: ran.append(step), log=lambda *_: None)
    assert c["step"] == 4 and ran == [3, 4]
    sa, sc = a["model"].state_dict(), c["model"].state_dict()
    assert sa.keys() == sc.keys()
    for k in sa:
        assert torch.equal(sa[k], sc[k]), k
    # the resumed run's log has each step once
    from legau_min.train import read_log

    steps = [r["step"] for r in read_log(tmp_path / "b" / "log.jsonl") if r["kind"] == "train"]
    assert steps == [1, 2, 3, 4]
    assert (tmp_path / "b" / "curves.png").exists()


def test_a_no_field_run_resumes_whatever_the_field_only_settings_say(tmp_path, enc, data):
    """A no-field run started when observed_planes defaulted to off resumes under today's default (on) to the
    weights of the uninterrupted run: the fields only the field reads build nothing without it. With the field the
    same difference is refused, naming the field."""
    no_field = {"use_field": False}
    a = train(tiny_tc(tmp_path / "a", model=no_field), data=data, log=lambda *_: None)

    def stop_at_2(step, res):
        if step == 2:
            raise KeyboardInterrupt

    old = {"use_field": False, "observed_planes": False, "observed_channels": 8}
    train(tiny_tc(tmp_path / "b", model=old), data=data, callback=stop_at_2, log=lambda *_: None)
    c = train(tiny_tc(tmp_path / "b", model=no_field), resume=True, data=data, log=lambda *_: None)
    assert c["step"] == 4
    sa, sc = a["model"].state_dict(), c["model"].state_dict()
    assert sa.keys() == sc.keys() and all(torch.equal(sa[k], sc[k]) for k in sa)
    # with the field, observed_planes builds a module: another value is another model
    field = LEGAU(Config.tiny(feature_dim=16), image_encoder=enc[0])
    save_checkpoint(tmp_path / "f.pt", field, step=1)
    with pytest.raises(ValueError, match="observed_planes: file True vs requested False"):
        load_checkpoint(tmp_path / "f.pt", expect_config=Config.tiny(feature_dim=16, observed_planes=False))


def test_checkpoint_round_trip_and_errors(tmp_path, enc):
    torch.manual_seed(1)
    model = LEGAU(Config.tiny(feature_dim=16), image_encoder=enc[0])
    p = tmp_path / "m.pt"
    save_checkpoint(p, model, step=3)
    loaded, blob = load_checkpoint(p)
    assert blob["step"] == 3
    for k, v in model.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k])

    # truncated file
    raw = p.read_bytes()
    (tmp_path / "trunc.pt").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(RuntimeError, match="truncated"):
        load_checkpoint(tmp_path / "trunc.pt")
    # a torch file that is not a checkpoint
    torch.save({"weights": torch.zeros(2)}, tmp_path / "other.pt")
    with pytest.raises(RuntimeError, match="not a legau_min checkpoint"):
        load_checkpoint(tmp_path / "other.pt")
    # another file version
    blob = torch.load(p, weights_only=True)
    blob["version"] = CKPT_VERSION + 1
    torch.save(blob, tmp_path / "v.pt")
    with pytest.raises(RuntimeError, match="version"):
        load_checkpoint(tmp_path / "v.pt")
    # a file from before the four groups and the upsampled field: one line naming its version and the retraining
    blob["version"] = 2
    del blob["model_config"]["plane_upsample"]
    torch.save(blob, tmp_path / "v2.pt")
    with pytest.raises(RuntimeError) as e:
        load_checkpoint(tmp_path / "v2.pt")
    msg = str(e.value)
    assert "\n" not in msg and "file version 2; this code reads version 3" in msg
    assert "python -m legau_min train --config small" in msg
    # another config than the one asked for
    with pytest.raises(ValueError, match="width"):
        load_checkpoint(p, expect_config=replace(Config.tiny(feature_dim=16), width=64))
    # weights that do not fit the config
    blob = torch.load(p, weights_only=True)
    blob["model_config"]["head_hidden"] = 48
    torch.save(blob, tmp_path / "mismatch.pt")
    with pytest.raises(RuntimeError, match="do not fit"):
        load_checkpoint(tmp_path / "mismatch.pt")
    # a config field this code does not know
    blob = torch.load(p, weights_only=True)
    blob["model_config"]["future_field"] = 1
    torch.save(blob, tmp_path / "future.pt")
    with pytest.raises(RuntimeError, match="future_field"):
        load_checkpoint(tmp_path / "future.pt")
    with pytest.raises(FileNotFoundError, match="train one"):
        load_checkpoint(tmp_path / "missing.pt")


def test_no_rendered_losses_with_render_objects_0(tmp_path, enc, data):
    tc = tiny_tc(tmp_path, render_objects=0, steps=2)
    idx, views = step_choices(0, tc, len(data), 8)
    assert len(idx) == 3 and views.shape == (0, 2)
    r = train(tc, data=data, log=lambda *_: None)
    assert r["step"] == 2
    rec = [x for x in read_log(tmp_path / "log.jsonl") if x["kind"] == "train"]
    assert {"nocs", "rot"} <= set(rec[-1]) and "rgb_l1" not in rec[-1]


def _trunk_grads(model, loss):
    trunk = [p for n, p in model.named_parameters() if p.requires_grad and n.split(".")[0] in SHARED_TRUNK]
    return torch.autograd.grad(loss, trunk, retain_graph=True, allow_unused=True)


def test_render_to_trunk_scales_only_the_trunks_share(tmp_path, enc, data):
    """The rendered terms' trunk gradient at render_to_trunk = 0.25 is 0.25 x the plain one; the decoder's and the
    pose terms' gradients are unchanged (two independent forward passes, compared entry by entry)."""
    torch.manual_seed(0)
    model = LEGAU(Config.tiny(feature_dim=enc[1].out_dim), image_encoder=enc[0]).train()
    with torch.no_grad():  # a decoder away from its zero initialisation, so rendered gradients reach the trunk
        model.gaussians.out.weight.normal_(std=0.05)
    idx, views = step_choices(0, tiny_tc(tmp_path), len(data), 8)
    b, feats, targets = data.batch(idx)
    res = {}
    for g in (1.0, 0.25):
        tc = tiny_tc(tmp_path, weights=LossWeights(render_to_trunk=g))
        t = loss_terms(model, b, feats, targets, views, tc)
        render = t["rgb_l1"] + t["rgb_ssim"] + t["depth"] + t["feature"] + t["mask"]
        dec = torch.autograd.grad(render, list(model.gaussians.parameters()), retain_graph=True)
        pose = _trunk_grads(model, t["nocs"] + t["rot"])
        res[g] = (_trunk_grads(model, render), dec, pose, float(t["rgb_l1"].detach()))
    assert res[1.0][3] == res[0.25][3]  # the forward value does not change
    n_checked = 0
    for a, q in zip(res[1.0][0], res[0.25][0]):
        if a is not None and a.abs().max() > 0:
            torch.testing.assert_close(q, 0.25 * a, rtol=1e-4, atol=1e-9)
            n_checked += 1
    assert n_checked > 5
    for a, q in zip(res[1.0][1], res[0.25][1]):
        torch.testing.assert_close(q, a, rtol=1e-5, atol=1e-9)
    for a, q in zip(res[1.0][2], res[0.25][2]):
        if a is not None:
            torch.testing.assert_close(q, a, rtol=1e-5, atol=1e-9)


def test_clip_per_branch_equals_separate_norms(tmp_path, enc):
    torch.manual_seed(0)
    model = LEGAU(Config.tiny(feature_dim=enc[1].out_dim), image_encoder=enc[0])
    for p in model.parameters():
        if p.requires_grad:
            p.grad = torch.randn_like(p)
    field = [p.grad.clone() for p in model.gaussians.parameters()]
    rest = [p.grad.clone() for n, p in model.named_parameters() if p.requires_grad and not n.startswith("gaussians.")]
    nf = float(torch.sqrt(sum((g**2).sum() for g in field)))
    nr = float(torch.sqrt(sum((g**2).sum() for g in rest)))
    gn = clip_gradients(model, TrainConfig(grad_clip=1.0, clip_per_branch=True))
    assert gn["field"] == pytest.approx(nf, rel=1e-5) and gn["all"] == pytest.approx(math.hypot(nf, nr), rel=1e-5)
    for g0, p in zip(field, model.gaussians.parameters()):
        torch.testing.assert_close(p.grad, g0 / nf, rtol=1e-5, atol=1e-8)  # each branch now has norm 1
    r = [p.grad for n, p in model.named_parameters() if p.requires_grad and not n.startswith("gaussians.")]
    assert float(torch.sqrt(sum((g**2).sum() for g in r))) == pytest.approx(1.0, rel=1e-5)


def test_grad_shares_equal_per_term_backward(tmp_path, enc, data):
    """bench-train --grad-shares: each term's trunk gradient norm equals a separate forward + backward of it."""
    torch.manual_seed(0)
    model = LEGAU(Config.tiny(feature_dim=enc[1].out_dim), image_encoder=enc[0]).train()
    with torch.no_grad():
        model.gaussians.out.weight.normal_(std=0.05)
    tc = tiny_tc(tmp_path, weights=LossWeights(render_to_trunk=0.5))
    r = grad_shares(model, data, tc, steps=[0])
    idx, views = step_choices(0, tc, len(data), 8)
    b, feats, targets = data.batch(idx)
    for name, factor in (("nocs", 2.0), ("rgb_ssim", 5.0), ("feature", 0.3)):
        t = loss_terms(model, b, feats, targets, views, tc)
        g = _trunk_grads(model, factor * t[name])
        want = float(torch.sqrt(sum((x.double() ** 2).sum() for x in g if x is not None)))
        assert r["grad"][name] == pytest.approx(want, rel=1e-6)
        assert r["loss"][name] == pytest.approx(factor * float(t[name].detach()), rel=1e-6)
    assert all(p.grad is None for p in model.parameters())  # it measures; it leaves no gradient behind


def test_clip_effect_against_adams_first_step(tmp_path, enc, data):
    """bench-train --clip-effect: a clip that never bites changes nothing (exactly); and AdamW's first step is
    lr g / (|g| + eps) per entry, so a gradient scaled by any factor, clipped or steady, takes (nearly) the same
    first step, while other batches take another."""
    torch.manual_seed(0)
    model = LEGAU(Config.tiny(feature_dim=enc[1].out_dim), image_encoder=enc[0]).train()
    before = [p.detach().clone() for p in model.parameters()]
    never = clip_effect(model, data, tiny_tc(tmp_path, grad_clip=1e9), steps=2)
    assert never["factor_mean"] == 1.0 and never["clipped"]["rel_diff"] == 0.0 and never["length"] == 1.0
    twin, one = copy.deepcopy(model), tiny_tc(tmp_path, clip_per_branch=False)
    norm = train_step(twin, make_optimizer(twin, one), data, 0, one)["grad_norm"]
    bites = clip_effect(model, data, replace(one, grad_clip=0.3 * norm), steps=1)
    assert bites["factor_mean"] == pytest.approx(0.3, rel=1e-3)  # the clip scaled the gradient by 0.3...
    assert bites["clipped"]["rel_diff"] < 0.02 and bites["steady"]["rel_diff"] < 0.02  # ...not Adam's first step
    assert bites["other_batches"]["rel_diff"] > 0.2
    assert all(torch.equal(p, q) for p, q in zip(model.parameters(), before))  # the model is left as it was


def test_export_embeds_the_training_log(tmp_path, data):
    r = train(tiny_tc(tmp_path / "run", steps=3), data=data, log=lambda *_: None)
    export_model(r["last"], tmp_path / "m.pt")
    blob = read_checkpoint(tmp_path / "m.pt")
    assert blob["optimizer"] is None
    assert blob["train_log"] == read_log(tmp_path / "run" / "log.jsonl")
    assert [x["step"] for x in blob["train_log"] if x["kind"] == "train"] == [1, 2, 3]


def test_field_never_collapses_in_a_short_tiny_run(tmp_path, data):
    """About 150 steps of `tiny` at the defaults: every held-out sample keeps Gaussians with opacity >= 0.5 (what
    evaluate counts as the surface), the log does not warn of a collapse in the last 100 steps, and the feature loss
    falls below its start. (With the observed planes, whose output starts at zero, one training sample's field was
    empty at step 29 and the log warned once; the 5,000-step `small` runs never warned.)"""
    warnings = []
    tc = tiny_tc(tmp_path, steps=150, batch_size=8, warmup=100, render_objects=4, log_every=10)
    r = train(tc, data=data, log=lambda m: warnings.append(m) if "collapsing" in m else None)
    feat = [x["feature"] for x in read_log(tmp_path / "log.jsonl") if x["kind"] == "train"]
    assert feat[-1] < feat[0] - 0.1
    assert not [w for w in warnings if int(w.split("step ")[1].split(":")[0]) > 50], warnings
    val = TrainData(SAMPLES_DIR, "val", load_image_encoder(), load_feature_pca(), cache=False)
    b, feats, _ = val.batch(np.arange(len(val)))
    with torch.no_grad():
        opaque = (r["model"].eval()(b, image_features=feats).opacities >= 0.5).sum(1)
    assert int(opaque.min()) > 0, opaque.tolist()


def test_curves_leave_the_pyplot_backend_alone(tmp_path, data):
    """A notebook's backend (here svg, standing in for inline) survives train(): the curves need no pyplot."""
    import matplotlib

    before = matplotlib.get_backend()
    matplotlib.use("svg", force=True)
    try:
        train(tiny_tc(tmp_path, steps=2), data=data, log=lambda *_: None)
        assert matplotlib.get_backend() == "svg"
    finally:
        matplotlib.use(before, force=True)
    assert (tmp_path / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_one_learning_rate_schedule():
    # train.lr_at and the encoder's pretraining both go through train.warmup_cosine, written out here
    from legau_min.train import warmup_cosine

    tc = TrainConfig(steps=200, lr=1e-3, warmup=100, min_lr_ratio=0.05)
    for s in (0, 5, 19, 20, 100, 199):
        assert lr_at(s, tc) == warmup_cosine(s, 200, 1e-3, 20, 0.05)  # the warm-up is capped at a tenth
    for s in range(0, 60, 7):  # the pretraining schedule as it was written in encoder.py
        warm, p = 3, (s - 3) / 57
        old = 2e-3 * (s + 1) / warm if s < warm else 2e-3 * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * p)))
        assert warmup_cosine(s, 60, 2e-3, warm, 0.05) == pytest.approx(old, rel=1e-15)


def test_bled_points_get_no_nocs_target_in_training(tmp_path, enc, data):
    """Batch.point_on_object False (a training artefact's bled pixel): loss_terms' NOCS term is the mean over the
    other points only; all True (exact masks) gives exactly the unmasked loss."""
    from legau_min.losses import nocs_loss

    torch.manual_seed(0)
    tc = tiny_tc(tmp_path, batch_size=3, render_objects=0, field_samples=0)
    model = LEGAU(tc.model_config(feature_dim=enc[1].out_dim), image_encoder=enc[0]).eval()
    idx, views = step_choices(0, tc, len(data), 8)
    b, feats, targets = data.batch(idx)
    assert bool(b.point_on_object.all())
    plain = loss_terms(model, b, feats, targets, views, tc)["nocs"]
    out = model(b, image_features=feats, field_rows=0)
    assert torch.equal(plain, nocs_loss(out.nocs, b.nocs, b.sym, beta=tc.weights.nocs_beta))
    flagged = replace(
        b, point_on_object=torch.rand(b.point_on_object.shape, generator=torch.Generator().manual_seed(1)) > 0.3
    )
    got = loss_terms(model, flagged, feats, targets, views, tc)["nocs"]
    want = nocs_loss(out.nocs, b.nocs, b.sym, flagged.point_on_object, beta=tc.weights.nocs_beta)
    assert torch.allclose(got, want) and not torch.allclose(got, plain)


def _output_row_grads(tmp_path, enc, data, weights) -> dict:
    """{term: (gradient norm on the decoder's three offset rows, on its opacity row)} of one tiny training batch
    (seed 0, the decoder's last layer randomised so that every row carries a gradient), for every field term."""
    tc = tiny_tc(tmp_path, weights=weights)
    torch.manual_seed(0)
    model = LEGAU(tc.model_config(feature_dim=enc[1].out_dim), image_encoder=enc[0]).train()
    torch.nn.init.normal_(model.gaussians.out.weight, std=0.05)
    idx, views = step_choices(0, tc, len(data), 8)
    b, feats, targets = data.batch(idx)
    terms = loss_terms(model, b, feats, targets, views, tc)
    w = model.gaussians.out.weight
    grads = {}
    for k in ("anchor", "rgb_l1", "rgb_ssim", "feature", "depth", "mask"):
        (g,) = torch.autograd.grad(terms[k], [w], retain_graph=True)
        grads[k] = (float(g[:3].norm()), float(g[10].norm()))
    return grads


def test_means_from_shape_stops_the_rendered_gradient_to_the_means_only(tmp_path, enc, data):
    """LossWeights.means_from_shape: each rendered term's gradient on the decoder's offset rows (the only output rows
    that move the means) is zero, the anchor's is not, and the rendered terms still reach the opacity row."""
    out_rows = {(on, k): v for on in (False, True)
                for k, v in _output_row_grads(tmp_path, enc, data,
                                              LossWeights(means_from_shape=on, means_without_colour=False)).items()}  # fmt: skip
    for k in ("rgb_ssim", "depth", "mask"):
        assert out_rows[False, k][0] > 0 and out_rows[True, k][0] == 0.0
        assert out_rows[True, k][1] == pytest.approx(out_rows[False, k][1], rel=1e-5)  # opacity: as before
    assert out_rows[True, "anchor"][0] == pytest.approx(out_rows[False, "anchor"][0], rel=1e-6)
    assert out_rows[True, "anchor"][0] > 0


def test_means_without_colour_stops_only_the_colour_terms_at_the_means(tmp_path, enc, data):
    """LossWeights.means_without_colour: the colour terms' gradient on the decoder's offset rows is zero, while the
    depth and silhouette terms give the offset rows and the opacity row the gradient they have in the plain recipe
    (their second splat renders the same Gaussians); the colour terms still reach the opacity row as before."""
    rows = {(on, k): v for on in (False, True)
            for k, v in _output_row_grads(tmp_path, enc, data, LossWeights(means_without_colour=on)).items()}  # fmt: skip
    for k in ("rgb_l1", "rgb_ssim", "feature"):
        assert rows[False, k][0] > 0 and rows[True, k][0] == 0.0
        assert rows[True, k][1] == pytest.approx(rows[False, k][1], rel=1e-5)
    for k in ("depth", "mask", "anchor"):
        assert rows[True, k][0] > 0
        assert rows[True, k] == pytest.approx(rows[False, k], rel=1e-5)
    with pytest.raises(ValueError, match="set means_without_colour=False"):
        LossWeights(means_from_shape=True)  # means_without_colour is on by default
    assert not LossWeights.paper().means_without_colour  # the paper's plain sum


def test_bench_train_compare_times_both_checkpoints_alternately(capsys, tiny_ckpt, monkeypatch):
    """bench-train --compare: both checkpoints' steps, alternating, each timed --repeats times after 2 warm-ups,
    and the ratio of the medians is the ratio of the printed medians."""
    from legau_min import train as tr

    calls = []
    real = tr.train_step
    monkeypatch.setattr(tr, "train_step", lambda m, *a, **k: (calls.append(id(m)), real(m, *a, **k))[1])
    assert tr.bench_main(["--config", "tiny", "--checkpoint", str(tiny_ckpt), "--compare", str(tiny_ckpt),
                          "--repeats", "2", "--threads", "1"]) == 0  # fmt: skip
    line = capsys.readouterr().out.strip().splitlines()[-1]
    a, b = sorted(set(calls), key=calls.index)
    assert calls == [a, b] * 4  # alternating, 2 warm-up + 2 timed steps each
    import re

    ta, tb = (float(x) for x in re.findall(r"median ([0-9.]+) ms", line))
    assert float(re.search(r"ratio ([0-9.]+)", line).group(1)) == pytest.approx(ta / tb, abs=0.006)


def test_val_records_count_a_resumes_repeated_step_once_and_fall_back_in_order(tmp_path):
    """A kill after step 30's save loses steps 31-40 (their validation at 40 included); the resume redoes them
    and validates at 40 again. The curve holds each step once (the later record) and nothing past the checkpoint;
    without a log of its own a run reads its origin's, then its checkpoint's train_log."""
    import json

    from legau_min.runs import val_records

    def val(step, x):
        return {"kind": "val", "step": step, "metrics": {"5deg2cm": x}}

    run, origin = tmp_path / "run", tmp_path / "origin"
    run.mkdir()
    origin.mkdir()
    lines = [val(20, 0.1), {"kind": "train", "step": 30}, val(40, 0.2), val(40, 0.3), val(60, 0.4), val(80, 0.5)]
    (run / "log.jsonl").write_text("\n".join(json.dumps(x) for x in lines) + '\n{"kind": "va')  # a torn last line
    got = val_records(run, {"step": 60, "train_log": [val(10, 0.9)]})
    assert [(e["step"], e["metrics"]["5deg2cm"]) for e in got] == [(20, 0.1), (40, 0.3), (60, 0.4)]
    (origin / "log.jsonl").write_text(json.dumps(val(50, 0.7)))
    bare = tmp_path / "bare"
    bare.mkdir()
    assert val_records(bare, {"step": 60}, [origin / "log.jsonl"]) == [val(50, 0.7)]
    assert val_records(run, {"step": 60}, [origin / "log.jsonl"])[-1] == val(60, 0.4)  # its own log first
    assert val_records(bare, {"step": 60, "train_log": [val(10, 0.9)]}) == [val(10, 0.9)]
    assert val_records(bare, {"step": 60}) == []
