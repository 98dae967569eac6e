"""Test-time refinement (refine.py): the rotation map, the pooled observation, and render-and-compare on a scene
whose field is exact, so the true pose is known and the start can be perturbed away from it."""

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from legau_min.errors import BadInput
from legau_min.geometry import rotation_angle_deg
from legau_min.refine import RefineConfig, _pool_observation, refine_pose, so3_exp
from legau_min.splat import rasterize


def test_so3_exp_is_the_matrix_exponential_of_the_skew_matrix():
    w = torch.randn(20, 3, dtype=torch.float64) * torch.tensor([[1.0], [1e-5], [0.3], [2.0]] * 5, dtype=torch.float64)
    z = torch.zeros(20, dtype=torch.float64)
    skew = torch.stack([z, -w[:, 2], w[:, 1], w[:, 2], z, -w[:, 0], -w[:, 1], w[:, 0], z], -1).reshape(20, 3, 3)
    torch.testing.assert_close(so3_exp(w), torch.linalg.matrix_exp(skew), atol=1e-10, rtol=0)
    w0 = torch.zeros(1, 3, dtype=torch.float64, requires_grad=True)
    so3_exp(w0)[0, 1, 0].backward()  # d R_10 / d w_z = 1 at the identity
    assert torch.isfinite(w0.grad).all() and abs(float(w0.grad[0, 2]) - 1.0) < 1e-9


def test_the_observation_is_pooled_block_by_block():
    g = torch.Generator().manual_seed(0)
    mask = torch.rand(2, 1, 8, 8, generator=g) > 0.3
    depth = torch.where(torch.rand(2, 1, 8, 8, generator=g) > 0.2, 0.5 + torch.rand(2, 1, 8, 8, generator=g), 0.0)
    obs = _pool_observation(SimpleNamespace(mask=mask, depth=depth), 4)
    for b in range(2):
        for i in range(4):
            for j in range(4):
                m = mask[b, 0, 2 * i : 2 * i + 2, 2 * j : 2 * j + 2]
                d = depth[b, 0, 2 * i : 2 * i + 2, 2 * j : 2 * j + 2]
                assert abs(float(obs["mask"][b, i, j]) - float(m.float().mean())) < 1e-6
                want = float(d[d > 0].mean()) if (d > 0).any() else 0.0
                assert abs(float(obs["depth"][b, i, j]) - want) < 1e-5
                assert bool(obs["full"][b, i, j]) == bool(m.all() and (d > 0).all())


def _scene(n_crops=2, seed=0):
    """An L-shaped cloud of small opaque Gaussians (an object with a front) in the canonical cube, its true
    poses in 64 px crop cameras, and the observation (mask, depth) rendered from the truth."""
    g = torch.Generator().manual_seed(seed)
    a = torch.linspace(-0.4, 0.4, 9)
    body = torch.stack(torch.meshgrid(a, a, torch.linspace(-0.1, 0.1, 3), indexing="ij"), -1).reshape(-1, 3)
    arm = torch.stack(torch.meshgrid(torch.linspace(0.1, 0.4, 4), torch.linspace(0.0, 0.4, 5), torch.linspace(0.1, 0.35, 3),
                                     indexing="ij"), -1).reshape(-1, 3)  # fmt: skip
    means = torch.cat([body, arm])[None].expand(n_crops, -1, -1).contiguous()
    k = means.shape[1]
    out = SimpleNamespace(means=means, quats=torch.tensor([1.0, 0, 0, 0]).expand(n_crops, k, 4).contiguous(),
                          scales=torch.full((n_crops, k, 3), 0.06), opacities=torch.full((n_crops, k), 0.95),
                          features=None)  # fmt: skip
    axes = torch.nn.functional.normalize(torch.randn(n_crops, 3, generator=g), dim=1)
    R = so3_exp(axes * torch.tensor([0.6, 1.2])[:n_crops, None])
    t = torch.tensor([[0.01, -0.02, 0.7], [-0.02, 0.01, 0.8]])[:n_crops]
    size = torch.tensor([[0.12, 0.12, 0.08], [0.1, 0.13, 0.09]])[:n_crops]
    K = torch.tensor([[110.0, 0, 32], [0, 110.0, 32], [0, 0, 1]]).expand(n_crops, 3, 3).contiguous()
    d = size.norm(dim=-1)
    vm = torch.zeros(n_crops, 4, 4)
    vm[:, :3, :3], vm[:, :3, 3], vm[:, 3, 3] = R, t, 1
    r = rasterize(means * d[:, None, None], out.quats, out.scales * d[:, None, None], out.opacities,
                  torch.ones(n_crops, k, 1), vm, K, 64, 64)  # fmt: skip
    mask = (r.alpha > 0.5)[:, None]
    obs = SimpleNamespace(mask=mask, depth=torch.where(mask, r.depth[:, None], 0.0), K=K)
    return out, obs, (R, t, size), axes


def _perturbed(truth, deg=4.0, shift=0.006):
    R, t, size = truth
    w = torch.nn.functional.normalize(torch.tensor([[0.3, 1.0, -0.5], [-1.0, 0.2, 0.4]]), dim=1)[: len(R)]
    return so3_exp(w * np.radians(deg)) @ R, t + torch.tensor([shift, -shift, 0.0]), size * 1.05


def test_refinement_moves_a_perturbed_pose_back_toward_the_truth():
    out, obs, truth, _ = _scene()
    R0, t0, s0 = _perturbed(truth)
    rc = RefineConfig(steps=40, lr_rot=0.01, lr_trans=0.01, lr_scale=0.01, w_depth=1.0, relative_depth=False)
    r = refine_pose(out, obs, R0, t0, s0, rc)
    before = rotation_angle_deg(R0.numpy(), truth[0].numpy())
    after = rotation_angle_deg(r["R"].numpy(), truth[0].numpy())
    assert np.all(after < 0.5 * before), (before, after)
    assert ((r["t"] - truth[1]).norm(dim=1) < 0.7 * (t0 - truth[1]).norm(dim=1)).all()
    assert np.all(np.abs((r["size"] / truth[2]).numpy() - 1) < 0.03)
    assert r["improved"].all() and (r["loss"][-1] < r["loss"][0]).all()


def test_the_best_iterate_is_kept_and_no_step_leaves_the_pose_unchanged():
    out, obs, truth, _ = _scene()
    R0, t0, s0 = _perturbed(truth)
    r = refine_pose(out, obs, R0, t0, s0, RefineConfig(steps=15, lr_rot=0.05, lr_trans=0.05, lr_scale=0.05))
    again = refine_pose(out, obs, r["R"], r["t"], r["size"], RefineConfig(steps=0))
    torch.testing.assert_close(again["loss"][0], r["loss"].min(0).values, atol=1e-5, rtol=1e-4)  # the returned pose
    same = refine_pose(out, obs, R0, t0, s0, RefineConfig(steps=0))
    assert not same["improved"].any()
    torch.testing.assert_close(same["R"], R0)


def test_the_update_is_bounded():
    out, obs, truth, _ = _scene()
    R0, t0, s0 = _perturbed(truth, deg=30.0)
    rc = RefineConfig(
        steps=30, lr_rot=0.2, lr_trans=0.2, lr_scale=0.2, max_rot_deg=2.0, max_trans=0.01, max_log_scale=0.02
    )
    r = refine_pose(out, obs, R0, t0, s0, rc)
    assert np.all(rotation_angle_deg(r["R"].numpy(), R0.numpy()) <= 2.0 * np.sqrt(3) + 1e-3)
    assert np.all(((r["t"] - t0).abs() <= 0.01 * s0.norm(dim=1, keepdim=True) + 1e-6).numpy())
    assert np.all(np.abs(np.log((r["size"] / s0).numpy())) <= 0.02 + 1e-6)
    # and the bounds bind: 30 degrees off, at these rates, each crop's update goes to the rotation's limit
    # (a refinement that never moved, or kept its start, would pass the bounds above)
    assert np.all(rotation_angle_deg(r["R"].numpy(), R0.numpy()) >= 0.9 * 2.0)


def test_a_batch_is_refined_as_its_crops_one_by_one():
    out, obs, truth, _ = _scene()
    R0, t0, s0 = _perturbed(truth)
    rc = RefineConfig(steps=5, lr_rot=0.01)
    both = refine_pose(out, obs, R0, t0, s0, rc)
    for i in range(2):
        one = refine_pose(SimpleNamespace(**{k: None if v is None else v[i : i + 1] for k, v in vars(out).items()}),
                          SimpleNamespace(**{k: v[i : i + 1] for k, v in vars(obs).items()}),
                          R0[i : i + 1], t0[i : i + 1], s0[i : i + 1], rc)  # fmt: skip
        torch.testing.assert_close(one["R"][0], both["R"][i], atol=1e-5, rtol=0)
        torch.testing.assert_close(one["t"][0], both["t"][i], atol=1e-6, rtol=0)


def test_occluded_pixels_do_not_count_against_the_render():
    out, obs, truth, _ = _scene(n_crops=1)
    # an occluder in front of the object's left half: the mask loses those pixels, the depth there is nearer
    occ = torch.zeros_like(obs.mask)
    occ[..., :, :30] = True
    hidden = obs.mask & occ
    occluded = SimpleNamespace(mask=obs.mask & ~occ, depth=torch.where(hidden, obs.depth - 0.05, obs.depth), K=obs.K)
    background = SimpleNamespace(mask=obs.mask & ~occ, depth=torch.where(hidden, 0.0, obs.depth), K=obs.K)
    rc = RefineConfig(steps=0, resolution=64)
    at_truth = float(refine_pose(out, occluded, *truth, rc)["loss"][0, 0])
    as_background = float(refine_pose(out, background, *truth, rc)["loss"][0, 0])
    # by hand: the balanced silhouette L1 with the hidden pixels left out of the background term
    d = truth[2].norm(dim=-1)
    vm = torch.eye(4)[None].clone()
    vm[:, :3, :3], vm[:, :3, 3] = truth[0], truth[1]
    alpha = rasterize(out.means * d, out.quats, out.scales * d, out.opacities, torch.ones(1, out.means.shape[1], 1), vm,
                      obs.K, 64, 64).alpha[0]  # fmt: skip
    m = occluded.mask[0, 0].float()
    pos, neg = m > 0, (m == 0) & ~hidden[0, 0]
    want = 0.5 * ((alpha - m).abs()[pos].mean() + (alpha - m).abs()[neg].mean())
    assert abs(at_truth - float(want)) < 1e-5
    assert as_background > 2 * at_truth  # treated as background, the hidden half would be penalised


def test_refinement_needs_a_field():
    out, obs, truth, _ = _scene(n_crops=1)
    out.means = None
    with pytest.raises(BadInput, match="needs a model with a field"):
        refine_pose(out, obs, *truth)


@pytest.mark.parametrize("command", ["eval", "predict"])
@pytest.mark.parametrize("value", ["5", "auto"])
def test_the_commands_refuse_refine_without_a_field(command, value, capsys, tmp_path):
    """A checkpoint without a field refuses `--refine auto` with the same line as any N."""
    from legau_min.__main__ import main

    nofield = "data_samples/legau_small_nofield.pt"
    argv = [command, "--checkpoint", nofield, "--refine", value, "--out", str(tmp_path)]
    assert main(argv[: 5 if command == "eval" else 7]) == 2
    assert "--refine needs a model with a field" in capsys.readouterr().err


def test_refine_auto_reads_the_checkpoints_record_and_bad_values_are_named(tmp_path):
    from types import SimpleNamespace

    from legau_min.refine import choose, refine_arg, resolve_refine

    assert refine_arg("auto") == "auto" and refine_arg(" AUTO ") == "auto" and refine_arg("7") == 7
    for bad in ("-1", "ten", "1.5"):
        with pytest.raises(BadInput, match="'auto'.*or an integer N >= 0"):
            refine_arg(bad)
    field = SimpleNamespace(cfg=SimpleNamespace(use_field=True), recommended_refine=None)
    with pytest.raises(BadInput, match="records no recommended refinement.*tune-refine"):
        resolve_refine("auto", field)
    field.recommended_refine = {"config": {"steps": 12, "w_depth": 0.3, "lr_trans": 0.0}}
    rc = resolve_refine("auto", field)
    assert (rc.steps, rc.w_depth, rc.lr_trans, rc.lr_rot) == (12, 0.3, 0.0, RefineConfig().lr_rot)
    field.recommended_refine = {"config": {"steps": 0}}  # val said: do not refine
    assert resolve_refine("auto", field) == 0 and resolve_refine(0, field) == 0
    assert resolve_refine(4, field).steps == 4
    # the rule: never below the unrefined IoU75, the best 5deg2cm, ties to fewer steps, else none
    r = {"none": {"5deg2cm": 0.70, "IoU75": 0.78, "steps": 0},
         "a": {"5deg2cm": 0.80, "IoU75": 0.70, "steps": 10},  # better pose, but IoU75 falls: excluded
         "b": {"5deg2cm": 0.74, "IoU75": 0.78, "steps": 20},
         "c": {"5deg2cm": 0.74, "IoU75": 0.79, "steps": 10}}  # fmt: skip
    assert choose(r) == "c"
    assert choose({"none": r["none"], "a": r["a"]}) == "none"
