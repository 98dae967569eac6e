"""The ablation study command (ablate.py): the statistics by hand, the bad inputs, and a tiny study end to end
(2 arms x 2 seeds x 3 steps) with its schema and --resume."""

import json

import numpy as np
import pytest
import torch

from legau_min import data
from legau_min.ablate import (
    SAMPLE_KEYS,
    arm_spec,
    decoder_trains,
    instance_rates,
    is_real,
    load_samples,
    main,
    paired_bootstrap,
    seed_bootstrap,
    write_outputs,
)
from legau_min.errors import BadInput, MissingFile


def _samples(rot, cm, inst, cat, hv=None):
    n = len(rot)
    return {"rot_deg": np.asarray(rot, float), "trans_cm": np.asarray(cm, float), "instance": np.asarray(inst),
            "category": np.asarray(cat), "handle_visible": np.ones(n, bool) if hv is None else np.asarray(hv)}  # fmt: skip


def test_instance_rates_pool_samples_and_seeds_per_instance():
    s0 = _samples([3, 12, 4, 4], [1, 1, 6, 1], [0, 0, 1, 2], ["can", "can", "mug", "mug"], [True, True, False, True])
    s1 = _samples([3, 3, 3, 20], [1, 1, 1, 1], [0, 0, 1, 2], ["can", "can", "mug", "mug"], [True, True, False, True])
    r = instance_rates([s0, s1], "10deg5cm")
    assert r == {0: ("can", 3 / 4), 1: ("mug", 1 / 2), 2: ("mug", 1 / 2)}
    assert instance_rates([s0, s1], "5deg2cm", "mug (handle visible)") == {2: ("mug", 1 / 2)}  # instance 1 hidden
    assert instance_rates([s0, s1], "10deg5cm", "can") == {0: ("can", 3 / 4)}


def test_the_paired_bootstrap_is_stratified_by_category_and_centred_on_the_observed_difference():
    rng = np.random.default_rng(1)
    base = {i: ("can" if i < 30 else "mug", float(rng.uniform())) for i in range(60)}
    shift = {i: 0.1 if i < 30 else -0.05 for i in range(60)}
    arm = {i: (c, v + shift[i]) for i, (c, v) in base.items()}
    lo, mid, hi = paired_bootstrap(arm, base)
    assert abs(mid - (0.1 - 0.05) / 2) < 1e-12 and lo == pytest.approx(mid) and hi == pytest.approx(mid)
    # noisy differences: the interval's half-width is close to 1.96 standard errors of the category-mean estimate
    noise = {i: float(rng.normal(0, 0.2)) for i in range(60)}
    arm = {i: (c, v + noise[i]) for i, (c, v) in base.items()}
    lo, mid, hi = paired_bootstrap(arm, base)
    d = np.array([noise[i] for i in range(60)])
    assert mid == pytest.approx((d[:30].mean() + d[30:].mean()) / 2)
    se = 0.5 * np.sqrt(d[:30].var() / 30 + d[30:].var() / 30)
    assert (hi - lo) / 2 == pytest.approx(1.96 * se, rel=0.1)
    assert paired_bootstrap(arm, base) == [lo, mid, hi]  # a fixed seed: the same interval every time


def test_the_seed_bootstrap_adds_the_spread_between_training_runs():
    """Its mid equals the pooled difference (every seed scores the same samples); with seeds that disagree it is
    wider than the paired interval that pools them, by about the spread of the seeds' means (brute force over the
    8 seed draws of 3 seeds); a difference the seeds agree on keeps a narrow interval."""
    rng = np.random.default_rng(0)
    n_inst, per = 40, 6  # instances, samples per instance
    inst = np.repeat(np.arange(n_inst), per)
    cat = np.where(inst < 20, "can", "mug")
    base = [_samples(rng.uniform(0, 12, len(inst)), np.ones(len(inst)), inst, cat) for _ in range(3)]
    offsets = [0.0, 2.0, 4.0]  # seed k of the arm is k*2 degrees worse: the runs disagree
    arm = [_samples(b["rot_deg"] + o, b["trans_cm"], inst, cat) for b, o in zip(base, offsets)]
    pooled = paired_bootstrap(instance_rates(arm, "10deg5cm"), instance_rates(base, "10deg5cm"))
    lo, mid, hi = seed_bootstrap(arm, base, "10deg5cm")
    assert mid == pytest.approx(pooled[1], abs=1e-12)

    # the seed means' differences, by brute force: each seed's category-mean success, arm minus base
    def rate(s):
        ok = (s["rot_deg"] < 10) & (s["trans_cm"] < 5)
        return np.mean([ok[cat == c].mean() for c in ("can", "mug")])

    per_seed = np.array([rate(a) - rate(b) for a, b in zip(arm, base)])
    assert per_seed.max() - per_seed.min() > 0.2  # the premise: the seeds differ a lot
    assert hi - lo > 1.5 * (pooled[2] - pooled[0])
    assert lo <= per_seed.min() + 0.05 and hi >= per_seed.max() - 0.05  # it covers what the seeds alone span
    # runs that agree exactly (every seed the same samples): resampling seeds adds nothing
    one = [base[0]] * 3
    same = [_samples(base[0]["rot_deg"] + 2.0, base[0]["trans_cm"], inst, cat)] * 3
    lo2, mid2, hi2 = seed_bootstrap(same, one, "10deg5cm")
    p2 = paired_bootstrap(instance_rates(same, "10deg5cm"), instance_rates(one, "10deg5cm"))
    assert mid2 == pytest.approx(p2[1]) and hi2 - lo2 == pytest.approx(p2[2] - p2[0], rel=0.15)
    # one run of an arm shows no spread between runs: no seed interval, and nothing it compares is real
    assert np.isnan(seed_bootstrap(arm[:1], base, "10deg5cm")).all()
    assert np.isnan(seed_bootstrap(arm, base[:1], "10deg5cm")).all()
    far = [_samples(b["rot_deg"] + 30.0, b["trans_cm"], inst, cat) for b in base[:1]]  # far worse, one seed
    p1 = paired_bootstrap(instance_rates(far, "10deg5cm"), instance_rates(base, "10deg5cm"))
    assert p1[2] < 0 and is_real(p1) and not is_real(p1, seed_bootstrap(far, base, "10deg5cm"))
    # an arm compared with itself: seed k drawn for both arms, every resample's difference is 0; labelled as
    # other seeds (a study half-way: seeds 0, 1 against 0, 2), the draws are independent and the interval opens
    ids = [{**b, "seed": k} for b, k in zip(base[:2], (0, 1))]
    assert seed_bootstrap(ids, ids, "10deg5cm") == [0.0, 0.0, 0.0]
    other = [{**b, "seed": k} for b, k in zip(base[:2], (0, 2))]
    lo3, mid3, hi3 = seed_bootstrap(ids, other, "10deg5cm")
    assert mid3 == 0.0 and lo3 < 0 < hi3


def test_a_degenerate_interval_is_never_real():
    assert is_real([0.01, 0.02, 0.03], [0.005, 0.02, 0.04])
    assert not is_real([0.01, 0.02, 0.03], [-0.01, 0.02, 0.04])  # the seed interval covers 0
    assert not is_real([-0.167, -0.167, -0.167])  # one instance per category: no spread
    assert not is_real([0.01, 0.02, 0.03], [-0.04, -0.02, -0.01])  # opposite sides
    assert is_real([-0.03, -0.02, -0.01], None)


def test_arm_names():
    assert arm_spec("no_field")["model"] == {"use_field": False}
    assert arm_spec("full_refine10") == {"kind": "derived", "arm": "full_refine10", "base": "full", "pose_from": "head",
                                         "refine": 10}  # fmt: skip
    with pytest.raises(BadInput, match="unknown arm 'nofield'"):
        arm_spec("nofield")
    with pytest.raises(BadInput, match="needs a field"):
        arm_spec("no_field_refine10")


def test_tokens_only_trains_the_plane_tokens_but_never_the_decoder_and_coupled_sets_both_factors(tiny_data):
    """The verdict's controls: tokens_only's step runs the plane tokens through the attention (their learned planes
    get a gradient) without decoding a Gaussian or scoring a field term; coupled's loss weights carry 0.1 twice."""
    from legau_min.encoder import load_feature_pca, load_image_encoder
    from legau_min.losses import LossWeights
    from legau_min.train import TrainConfig, TrainData, build_model, make_optimizer, train_step

    spec = arm_spec("tokens_only")
    assert spec["train"] == arm_spec("no_render")["train"] and spec["model"] == {}
    tc = TrainConfig(config="tiny", data=str(tiny_data), steps=1, batch_size=2, **spec["train"])
    enc, pca = load_image_encoder(), load_feature_pca()
    torch.manual_seed(0)
    model = build_model(tc.model_config(feature_dim=pca.out_dim), image_encoder=enc).train()
    res = train_step(model, make_optimizer(model, tc), TrainData(tiny_data, "train", enc, pca, cache=False), 0, tc)
    assert not {"occupancy", "anchor", "rgb_l1", "mask", "depth", "feature"} & set(res)
    assert all(p.grad is None for p in model.gaussians.parameters())  # the decoder never ran
    assert model.field.planes.grad is not None and model.field.planes.grad.abs().sum() > 0
    w = LossWeights(**arm_spec("coupled")["weights"])
    assert (w.render_to_trunk, w.shape_to_trunk) == (0.1, 0.1)
    # so the tables leave out its field metrics (an untrained decoder's renders), as they do for no_field
    assert [decoder_trains(a) for a in ("full", "coupled", "tokens_only", "no_render", "no_field", "nocs_pose")] == [
        True, True, False, False, False, True]  # fmt: skip


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("abl") / "d"
    data.make_dataset(root, ["can", "mug"], 2, 2, 1, 2, seed=0, progress=False, test_instances_per_category=2,
                      test_samples_per_instance=2)  # fmt: skip
    return root


def test_no_field_2x_trains_twice_the_steps_with_its_own_schedule(tiny_data, tmp_path):
    """The equal-wall-clock arm: its job (and run) has twice --steps, the table names its length, and arms without
    the factor keep the job.json of studies written before it existed (no steps_factor key: not stale)."""
    from legau_min.train import read_checkpoint

    assert "steps_factor" not in arm_spec("full") and arm_spec("no_field_2x")["steps_factor"] == 2
    out = tmp_path / "o"
    argv = ["--config", "tiny", "--data", str(tiny_data), "--out", str(out), "--arms", "full,no_field_2x", "--seeds",
            "0", "--steps", "3", "--val-samples", "2", "--parallel", "1"]  # fmt: skip
    assert main(argv) == 0
    run = out / "runs" / "no_field_2x" / "seed0"
    job = json.loads((run / "job.json").read_text())
    assert job["steps"] == 6 and job["model"] == {"use_field": False}
    blob = read_checkpoint(run / "last.pt")
    assert blob["step"] == 6 and json.loads((run / "result.json").read_text())["step"] == 6
    assert blob["train_config"]["steps"] == 6  # its schedule runs to zero at step 6, not 3
    assert json.loads((out / "runs" / "full" / "seed0" / "job.json").read_text())["steps"] == 3
    md = (out / "ablation.md").read_text()
    assert "| no_field_2x (6 steps) | 1 |" in md and "| full | 1 |" in md
    # the equal wall-clock comparison, stated: its training seconds against full's, from the two checkpoints
    t2x, t1x = blob["elapsed_s"], read_checkpoint(out / "runs" / "full" / "seed0" / "last.pt")["elapsed_s"]
    assert (f"no_field_2x (6 steps) {t2x / 60:.1f} min against {t1x / 60:.1f}, {t2x / t1x:.2f} of it") in md


def test_bad_study_options_are_named(tiny_data, tmp_path):
    base = ["--config", "tiny", "--data", str(tiny_data), "--out", str(tmp_path / "o"), "--steps", "3"]
    with pytest.raises(BadInput, match="unknown arm 'fullx'"):
        main([*base, "--arms", "fullx"])
    with pytest.raises(BadInput, match="too small for one training step"):
        main([*base, "--max-minutes", "0.01"])
    with pytest.raises(BadInput, match="add full to --arms"):
        main([*base, "--arms", "no_field,nocs_pose"])
    no_val = tmp_path / "nv"
    (no_val / "train").mkdir(parents=True)
    (no_val / "train" / "meta.json").write_text("{}")
    with pytest.raises(MissingFile, match="has no val split"):
        main([*base, "--data", str(no_val)])


def test_a_tiny_study_writes_the_schema_and_resume_skips_finished_runs(tiny_data, tmp_path, capsys):
    out = tmp_path / "o"
    argv = ["--config", "tiny", "--data", str(tiny_data), "--out", str(out), "--arms", "full,no_field", "--seeds", "0,1",
            "--steps", "3", "--val-samples", "2"]  # fmt: skip
    assert main(argv) == 0
    s = json.loads((out / "ablation.json").read_text())
    assert s["config"]["steps"] == 3 and s["config"]["seeds"] == {"full": [0, 1], "no_field": [0, 1]}
    assert s["config"]["data"] == str(tiny_data) and s["config"]["batch_size"] == 16
    for arm in ("full", "no_field"):
        a = s["arms"][arm]
        assert set(a["seeds"]) == {"0", "1"}
        for r in a["seeds"].values():
            assert {"overall", "per_category", "wall_s", "step_s"} <= set(r)
            assert 0 <= r["overall"]["10deg5cm"] <= 1 and r["step_s"] > 0
        for k in ("10deg5cm", "5deg2cm", "IoU75", "VUS@10deg5cm"):
            vals = [r["overall"][k] for r in a["seeds"].values()]
            assert a["mean"][k] == pytest.approx(np.mean(vals)) and a["std"][k] == pytest.approx(np.std(vals, ddof=1))
    assert "silhouette_iou" in s["arms"]["full"]["mean"] and "silhouette_iou" not in s["arms"]["no_field"]["mean"]
    lo, mid, hi = s["deltas"]["no_field"]["10deg5cm"]
    full = np.mean([r["overall"]["10deg5cm"] for r in s["arms"]["full"]["seeds"].values()])
    nof = np.mean([r["overall"]["10deg5cm"] for r in s["arms"]["no_field"]["seeds"].values()])
    assert lo <= mid <= hi and mid == pytest.approx(nof - full)  # equal samples per instance: the pooled difference
    d = s["deltas"]["no_field"]
    assert d["seeds"]["10deg5cm"][1] == pytest.approx(mid)  # the seed-resampling interval has the same centre
    assert set(d["real"]) == {"10deg5cm", "5deg2cm", "IoU75", "VUS@5deg2cm"} and set(d["fronts"]) >= {
        "occluded",
        "unoccluded",
    }
    assert s["small_categories"]  # one can instance: too few for an interval, and the tables say so
    assert not any(d["real"].values())
    assert "Too few test instances" in (out / "ablation.md").read_text()
    assert (out / "ablation.md").read_text().startswith("# Ablation: 3 steps")
    assert (out / "ablation.png").stat().st_size > 10_000
    runs = out / "runs"
    # the bundle of per-sample errors gives back each run's samples.npz, and with them the same statistics
    bundled = load_samples(out / "ablation_samples.npz")
    assert set(bundled) == {"full", "no_field"} and len(bundled["full"]) == 2
    for arm in ("full", "no_field"):
        for k in (0, 1):
            with np.load(runs / arm / f"seed{k}" / "samples.npz") as z:
                for key in ("instance", "category", "occluded", "rot_deg", "trans_cm", "iou"):
                    assert np.allclose(bundled[arm][k][key], z[key]) if key in SAMPLE_KEYS else \
                        np.array_equal(bundled[arm][k][key], z[key])  # fmt: skip
    again = paired_bootstrap(
        instance_rates(bundled["no_field"], "10deg5cm"), instance_rates(bundled["full"], "10deg5cm")
    )
    assert again == pytest.approx([lo, mid, hi])
    stamps = {p: p.stat().st_mtime_ns for p in runs.glob("*/seed*/result.json")}
    assert len(stamps) == 4
    capsys.readouterr()
    assert main([*argv, "--resume"]) == 0
    assert "4 finished run(s) skipped" in capsys.readouterr().out
    assert {p: p.stat().st_mtime_ns for p in runs.glob("*/seed*/result.json")} == stamps
    with pytest.raises(BadInput, match="already holds a run"):
        main(argv)
    with pytest.raises(BadInput, match=r"stale run of other settings \(steps: 3 vs 4"):  # it names the setting
        main([*argv[:-4], "--steps", "4", "--val-samples", "2", "--resume"])
    # screening on val, under another name: the same runs are stale for it (the split is part of a job)
    with pytest.raises(BadInput, match="stale run of other settings.*split"):
        main([*argv, "--split", "val", "--resume"])
    v = tmp_path / "v"
    assert main([*argv[:5], str(v), *argv[6:], "--split", "val", "--name", "screen"]) == 0
    sv = json.loads((v / "screen.json").read_text())
    assert sv["config"]["split"] == "val" and (v / "screen.md").read_text().startswith("# Ablation: 3 steps")
    assert "val samples of" in (v / "screen.md").read_text()


def test_resume_continues_a_half_finished_run_from_its_last_checkpoint(tiny_data, tmp_path, capsys):
    from legau_min.train import TrainConfig, read_checkpoint, train

    out = tmp_path / "o"
    argv = ["--config", "tiny", "--data", str(tiny_data), "--out", str(out), "--arms", "full,no_field", "--seeds", "0",
            "--steps", "4", "--val-samples", "2", "--parallel", "1"]  # fmt: skip
    assert main(argv) == 0
    run, done = out / "runs" / "full" / "seed0", out / "runs" / "no_field" / "seed0" / "result.json"
    stamp = done.stat().st_mtime_ns
    # make full/seed0 half-finished, as a stopped study leaves it: no result yet, last.pt at step 2 of 4
    (run / "result.json").unlink()
    s = json.loads((run / "job.json").read_text())

    def stop(step, _):
        if step == 2:
            raise KeyboardInterrupt

    tc = TrainConfig(config="tiny", data=s["data"], out=str(run), steps=4, seed=0, val_every=0, val_samples=2,
                     progress=False)  # fmt: skip
    train(tc, log=lambda *_: None, callback=stop, overwrite=True)
    assert read_checkpoint(run / "last.pt")["step"] == 2
    first_call = read_checkpoint(run / "last.pt")["elapsed_s"]
    # the summary of a study stopped here says what is missing (the tables hold the finished runs only)
    study = json.loads((out / "ablation.json").read_text())["config"]
    assert write_outputs(study, out / "runs", out)["missing"] == ["full/seed0"]
    md = (out / "ablation.md").read_text()
    assert "**Unfinished**: 1 of 2 planned runs have no score yet (full/seed0)" in md and "| full |" not in md
    capsys.readouterr()
    assert main([*argv, "--resume"]) == 0
    assert "Unfinished" not in (out / "ablation.md").read_text()
    assert "1 finished run(s) skipped: no_field/seed0" in capsys.readouterr().out
    assert done.stat().st_mtime_ns == stamp  # the finished run is untouched
    assert "resumed" in (run / "train.out").read_text() and read_checkpoint(run / "last.pt")["step"] == 4
    assert json.loads((run / "result.json").read_text())["step"] == 4
    # its training time is the checkpoint's, summed over both calls (wall_s.json knows only ablate's own calls)
    blob = read_checkpoint(run / "last.pt")
    seed = json.loads((out / "ablation.json").read_text())["arms"]["full"]["seeds"]["0"]
    assert seed["train_s"] == pytest.approx(blob["elapsed_s"]) and blob["elapsed_s"] > first_call > 0
    row = next(x for x in (out / "ablation.md").read_text().splitlines() if x.startswith("| full |"))
    assert row.endswith(f"| {blob['elapsed_s'] / 60:.1f} |") and "training (min)" in (out / "ablation.md").read_text()


def test_adopt_scores_a_run_trained_with_the_jobs_recipe_and_refuses_another(tiny_data, tmp_path):
    """--adopt: a finished run of exactly the job's recipe (trained apart, here with validation every step) is
    scored, not trained again; one of another recipe, or unfinished, is refused naming the difference."""
    from legau_min.train import TrainConfig, read_checkpoint, train

    ext = tmp_path / "ext"
    train(TrainConfig(config="tiny", data=str(tiny_data), out=str(ext), steps=3, batch_size=16, seed=0,
                      val_every=1, val_samples=2, progress=False), log=lambda m: None)  # fmt: skip
    out = tmp_path / "o"
    argv = ["--config", "tiny", "--data", str(tiny_data), "--out", str(out), "--arms", "full", "--seeds", "0",
            "--steps", "3", "--val-samples", "2"]  # fmt: skip
    steps4 = [x if x != "3" else "4" for x in argv]
    with pytest.raises(BadInput, match="stopped at step 3, the study runs 4"):
        main([*steps4, "--adopt", f"full/seed0={ext / 'last.pt'}"])
    coupled = [x if x != "full" else "nocs_from_field" for x in argv]
    with pytest.raises(BadInput, match=r"trained with another recipe \(model.nocs_from_field: False vs True"):
        main([*coupled, "--out", str(tmp_path / "o2"), "--adopt", f"nocs_from_field/seed0={ext / 'last.pt'}"])
    # the model's overrides count as the model they build: today's default spelled out is the same recipe
    ext2 = tmp_path / "ext2"
    train(TrainConfig(config="tiny", data=str(tiny_data), out=str(ext2), steps=3, batch_size=16, seed=0,
                      model={"observed_planes": True}, val_samples=2, progress=False), log=lambda m: None)  # fmt: skip
    assert main([*argv, "--out", str(tmp_path / "o3"), "--adopt", f"full/seed0={ext2 / 'last.pt'}"]) == 0
    assert main([*argv, "--adopt", f"full/seed0={ext / 'last.pt'}"]) == 0
    run = out / "runs" / "full" / "seed0"
    assert "step" not in (run / "train.out").read_text() if (run / "train.out").exists() else True  # not retrained
    a, b = read_checkpoint(run / "last.pt"), read_checkpoint(ext / "last.pt")
    assert all(torch.equal(a["state_dict"][k], b["state_dict"][k]) for k in b["state_dict"])
    assert json.loads((run / "result.json").read_text())["step"] == 3
    # its validations during training (one per step) are its val curve, drawn; its last one is its val
    logged = [json.loads(x) for x in (ext / "log.jsonl").read_text().splitlines()]
    logged = [e for e in logged if e.get("kind") == "val"]
    seed = json.loads((out / "ablation.json").read_text())["arms"]["full"]["seeds"]["0"]
    assert seed["val_curve"] == [[e["step"], e["metrics"]["5deg2cm"]] for e in logged] and len(logged) == 3
    assert seed["val"] == logged[-1]["metrics"] and logged[-1]["step"] == 3
    assert (out / "ablation_val.png").stat().st_size > 5_000
    r = json.loads((run / "result.json").read_text())  # its wall: the training it had elsewhere, then the scoring
    assert seed["wall_s"] == pytest.approx(r["wall_s"] + b["elapsed_s"]) and b["elapsed_s"] > 0
    assert "full seed 0 (3 validations), drawn in ablation_val.png" in (out / "ablation.md").read_text()


def test_compare_scores_two_recipes_from_a_bundle_as_eval_and_the_bootstrap_do(tmp_path, capsys):
    """ablate --compare: the per-seed scores are eval's (mean over categories of each category's hit rate, by
    hand here) and the observed difference is their difference (every instance has as many samples)."""
    from pathlib import Path

    from legau_min.ablate import bundle_samples, compare, main

    rng = np.random.default_rng(0)
    cats = np.repeat(["bowl", "mug", "can"], 24)  # 3 categories x 6 instances x 4 samples
    inst = np.repeat(np.arange(18), 4)
    for arm, p in (("a", 0.7), ("b", 0.5)):
        for k in (0, 1):
            f = tmp_path / arm / f"seed{k}"
            f.mkdir(parents=True)
            hit = rng.uniform(size=72) < p
            np.savez(f / "samples.npz", instance=inst, category=cats, handle_visible=np.ones(72, bool),
                     occluded=np.zeros(72), rot_deg=np.where(hit, 1.0, 30.0), trans_cm=np.full(72, 0.5),
                     iou=np.where(rng.uniform(size=72) < p, 0.9, 0.5))  # fmt: skip
    bundle_samples({"seeds": {"a": [0, 1], "b": [0, 1]}}, Path(tmp_path), tmp_path / "s.npz")
    runs = {arm: [dict(np.load(tmp_path / arm / f"seed{k}" / "samples.npz")) for k in (0, 1)] for arm in "ab"}
    res = compare(runs["a"], runs["b"])
    grid = np.meshgrid((np.arange(100) + 0.5) * 0.05, (np.arange(100) + 0.5) * 0.02, indexing="ij")  # VUS@5deg2cm

    def score(x, metric):  # a sample's success, by hand; VUS: its share of the whole 100 x 100 grid
        if metric == "IoU75":
            return x["iou"] > 0.75
        if metric == "VUS@5deg2cm":
            return ((x["rot_deg"][:, None, None] < grid[0]) & (x["trans_cm"][:, None, None] < grid[1])).mean((1, 2))
        return x["rot_deg"] < 5  # 1 or 30 degrees, 0.5 cm: 10deg5cm and 5deg2cm agree

    assert set(res) == {"10deg5cm", "5deg2cm", "IoU75", "VUS@5deg2cm"}
    for metric, r in res.items():
        hand = {arm: [np.mean([score(x, metric)[cats == c].mean() for c in ("bowl", "mug", "can")])
                      for x in runs[arm]] for arm in "ab"}  # fmt: skip
        assert np.allclose(r["arm"], hand["a"]) and np.allclose(r["base"], hand["b"])
        assert r["p"][1] == pytest.approx(np.mean(hand["a"]) - np.mean(hand["b"]))
        assert r["p"][0] < r["p"][1] < r["p"][2] and r["s"][0] <= r["s"][1] <= r["s"][2]
    assert main(["--compare", str(tmp_path / "s.npz"), "a", "b"]) == 0
    assert "IoU75: a " in capsys.readouterr().out
    with pytest.raises(BadInput, match="holds no arm 'c'; it holds a, b"):
        main(["--compare", str(tmp_path / "s.npz"), "c", "b"])


def test_the_other_pairs_are_the_difference_of_their_two_arms(tmp_path):
    """summary["pairs"]["tokens_only - no_field"]: the same statistics as the deltas, between two arms neither of
    which is full; its centre is the difference of the two arms' pooled rates (equal samples per instance), by hand,
    and a pair whose arm the study lacks is left out."""
    from legau_min.ablate import METRICS, format_markdown, summarise

    rng = np.random.default_rng(0)
    cats = np.repeat(["camera", "mug"], 24)
    inst = np.repeat(np.arange(12), 4)  # 6 instances per category, 4 samples each
    seeds = {"full": [0, 1], "no_field": [0, 1], "tokens_only": [0, 1]}
    rate = {"full": 0.6, "no_field": 0.4, "tokens_only": 0.7}  # each sample's chance of a 5deg2cm success
    hits = {}
    for arm, ks in seeds.items():
        for k in ks:
            ok = rng.random(48) < rate[arm]
            hits[arm, k] = ok
            f = tmp_path / arm / f"seed{k}"
            f.mkdir(parents=True)
            np.savez(f / "samples.npz", instance=inst, category=cats, occluded=np.zeros(48), handle_visible=np.ones(48),
                     rot_deg=np.where(ok, 1.0, 20.0), trans_cm=np.full(48, 0.5), iou=np.full(48, 0.9))  # fmt: skip
            row = dict.fromkeys(METRICS, 0.5)
            (f / "result.json").write_text(json.dumps({"overall": row, "per_category": {"camera": row, "mug": row},
                                                       "wall_s": 1.0, "train_s": 1.0, "step_s": 0.1, "step": 3}))  # fmt: skip
    study = {"seeds": seeds, "steps": 3, "val_samples": 2, "batch_size": 16, "data": "d", "test_data": "t", "n_test": 48,
             "split": "test", "resamples": 10_000, "bootstrap_seed": 0, "name": "ablation"}  # fmt: skip
    s = summarise(study, tmp_path)
    assert set(s["pairs"]) == {"tokens_only - no_field"}  # full_refine10 is not in this study
    d = s["pairs"]["tokens_only - no_field"]

    def pooled(arm, c):  # the category's success rate over every sample of both seeds
        return np.mean([hits[arm, k][cats == c].mean() for k in (0, 1)])

    want = np.mean([pooled("tokens_only", c) - pooled("no_field", c) for c in ("camera", "mug")])
    assert d["5deg2cm"][1] == pytest.approx(want) and d["5deg2cm"][0] < want < d["5deg2cm"][2]
    assert d["seeds"]["5deg2cm"][1] == pytest.approx(want) and set(d["fronts"]) >= {"camera", "occluded"}
    assert d["fronts"]["camera"]["5deg2cm"][1] == pytest.approx(
        pooled("tokens_only", "camera") - pooled("no_field", "camera")
    )
    assert d["real"]["5deg2cm"] and d["5deg2cm"][0] > 0 and d["seeds"]["5deg2cm"][0] > 0  # 0.7 against 0.4: real
    line = next(x for x in format_markdown(s).splitlines() if x.startswith("| tokens_only - no_field |"))
    assert f"{100 * want:+.1f} p[" in line


def test_the_time_column_and_line_read_training_seconds_not_wall():
    """A hand-made summary whose wall and training seconds differ: the table's last column is the training
    minutes (10.0, not the wall's 15.0) and the longer arm's line divides its training by full's (20 / 10 min)."""
    from legau_min.ablate import format_markdown

    def arm(steps, train_s, wall_s):
        mean = {"10deg5cm": 0.9, "train_s_median": train_s, "wall_s_median": wall_s, "step_s_median": 0.1}
        return {"doc": "d", "steps": steps, "seeds": {"0": {}}, "mean": mean, "std": {}, "per_category_mean": {},
                "per_category_std": {}}  # fmt: skip

    c = {"steps": 100, "batch_size": 16, "data": "d", "n_test": 6, "test_data": "t", "seeds": {"full": [0]},
         "resamples": 10, "bootstrap_seed": 0, "val_samples": 2}  # fmt: skip
    summary = {"config": c, "arms": {"full": arm(100, 600.0, 900.0), "no_field_2x": arm(200, 1200.0, 300.0)},
               "deltas": {}, "small_categories": []}  # fmt: skip
    md = format_markdown(summary)
    row = next(x for x in md.splitlines() if x.startswith("| full |"))
    assert row.endswith("| 0.10 | 10.0 |")
    assert "no_field_2x (200 steps) 20.0 min against 10.0, 2.00 of it" in md
