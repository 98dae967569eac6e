"""DDP on CPU with gloo: N processes equal one big batch, and runs move between world sizes.

The processes are spawned from the test (torch.multiprocessing.spawn, a file:// rendezvous, one torch thread
per rank, a timeout). Each check compares against an independent computation: the same step or run in one
process at the whole batch. Tolerances are pinned below: the ranks sum the same numbers in another order, so
float32 agreement to about 1e-6 relative is what is expected, and the loss curves of 20 Adam steps stay within
1e-4.
"""

import os
import signal
import time
from dataclasses import replace

import numpy as np
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from legau_min import data as data_mod
from legau_min import distributed
from legau_min.encoder import load_feature_pca, load_image_encoder
from legau_min.errors import BadInput
from legau_min.losses import depth_loss
from legau_min.model import LEGAU
from legau_min.train import (
    TrainConfig,
    TrainData,
    load_checkpoint,
    read_checkpoint,
    read_log,
    save_checkpoint,
    step_choices,
    train,
    train_step,
)

torch.set_num_threads(1)

STEP_ATOL = 2e-6  # one SGD step: parameter change of 2 ranks x 8 samples vs 1 x 16 (lr 0.05, changes ~1e-2)
CURVE_RTOL = 1e-4  # every logged loss term of a 20-step run, relative
WEIGHT_ATOL = 1e-4  # the final weights of 20-step runs (lr 1e-3 Adam steps of about 1e-3 each)
TIMEOUT_S = 600  # a hang guard: a spawned group that takes longer is killed and the test fails (~10-20 s each)


# --- helpers ----------------------------------------------------------------------------------------------


def _worker(rank, world, init_file, fn, args):
    """One spawned rank: 1 thread, the gloo group from a file:// rendezvous, then fn(rank, *args)."""
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    try:
        fn(rank, *args)
    finally:
        dist.destroy_process_group()


def spawn(fn, world, tmp_path, *args):
    """Run fn(rank, *args) on `world` processes; fail (and kill them) after TIMEOUT_S."""
    init_file = tmp_path / f"rendezvous_{time.monotonic_ns()}"
    ctx = mp.spawn(_worker, args=(world, str(init_file), fn, args), nprocs=world, join=False)
    deadline = time.monotonic() + TIMEOUT_S
    while not ctx.join(timeout=1):
        if time.monotonic() > deadline:
            for p in ctx.processes:
                p.kill()
            pytest.fail(f"the {world} spawned processes did not finish within {TIMEOUT_S} s")


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    """A tiny dataset (48 training samples) whose feature caches are built once, here: the ranks read them."""
    root = tmp_path_factory.mktemp("ddp") / "data"
    data_mod.make_dataset(root, None, 2, 4, 1, 2, seed=0, progress=False)
    TrainData(root, "train", load_image_encoder(), load_feature_pca(), cache=True)
    return root


def run_tc(root, out, **kw):
    """The runs' config: tiny model, global batch 4 of which 2 are rendered (per rank: 2 and 1 at world size 2)."""
    d = dict(config="tiny", data=str(root), out=str(out), steps=20, batch_size=4, warmup=2, render_objects=2,
             render_views=2, val_samples=0, val_every=0, log_every=1, ckpt_every=10, progress=False, device="cpu")  # fmt: skip
    d.update(kw)
    return TrainConfig(**d)


def one_step(model_or_net, root, tc):
    """One train_step with plain SGD: its update is -lr x the (clipped) gradient, so equal updates mean equal
    gradients (Adam's first step is about lr x sign(g), which flips on round-off where g is near 0)."""
    data = TrainData(root, "train", load_image_encoder(), load_feature_pca(), cache=True)
    opt = torch.optim.SGD(distributed.unwrap(model_or_net).parameters(), lr=tc.lr)
    return train_step(model_or_net, opt, data, 0, tc)


def fresh_model(tc):
    pca = load_feature_pca()
    torch.manual_seed(tc.seed)
    return LEGAU(tc.model_config(feature_dim=pca.out_dim), image_encoder=load_image_encoder())


def flat_params(model) -> torch.Tensor:
    return torch.cat([p.detach().reshape(-1) for p in distributed.unwrap(model).parameters()])


# --- the rank functions (module level: spawn pickles them by name) ---------------------------------------


def _step_rank(rank, root, tc, out_dir):
    # a batch that does not divide by the world size is refused before anything runs
    try:
        train(replace(tc, batch_size=9, out=f"{out_dir}/odd"), log=lambda *a, **k: None)
    except BadInput as e:
        assert "--batch-size 8 or 10" in str(e), e
    else:
        raise AssertionError("a batch of 9 on 2 ranks was accepted")
    model = fresh_model(tc)
    before = flat_params(model).clone()
    net = distributed.wrap(model, distributed.ranks_of_group(), torch.device("cpu"))
    res = one_step(net, root, tc)
    torch.save({"delta": flat_params(model) - before, "res": res}, f"{out_dir}/rank{rank}.pt")


def _train_rank(rank, root, tmp):
    """On every rank: a 20-step run; a run that rank 1 alone stops with SIGTERM after step 7; the resumption to
    step 20 of a run that one process stopped at step 10; a run whose time budget (6 ms) ends in step 1; and 3
    steps without rendered losses (the Gaussian decoder then gets no gradient: DDP's static graph)."""

    def sigterm_rank1_at_7(step, res):
        if rank == 1 and step == 7:
            os.kill(os.getpid(), signal.SIGTERM)

    quiet = lambda *a, **k: None  # noqa: E731
    train(run_tc(root, f"{tmp}/ddp"), log=quiet)
    train(run_tc(root, f"{tmp}/stop2"), log=quiet, callback=sigterm_rank1_at_7)
    train(run_tc(root, f"{tmp}/stop1"), resume=True, log=quiet)
    r = train(run_tc(root, f"{tmp}/budget", max_minutes=1e-4), log=quiet)
    assert r["budget_stop"] and r["step"] == 1, r
    train(run_tc(root, f"{tmp}/norender", render_objects=0, steps=3), log=quiet)


# --- tests ------------------------------------------------------------------------------------------------


def test_two_ranks_at_8_make_the_update_of_one_at_16(root, tmp_path):
    tc = run_tc(root, tmp_path, batch_size=16, render_objects=4, lr=0.05, grad_clip=0.0)
    model = fresh_model(tc)
    before = flat_params(model).clone()
    ref = one_step(model, root, tc)
    ref_delta = flat_params(model) - before
    spawn(_step_rank, 2, tmp_path, root, tc, str(tmp_path))
    assert not (tmp_path / "odd").exists()  # the refused run wrote nothing
    r0, r1 = (torch.load(tmp_path / f"rank{r}.pt") for r in (0, 1))
    assert ref_delta.abs().max() > 1e-3  # the step moved the weights
    torch.testing.assert_close(r0["delta"], r1["delta"], rtol=0, atol=0)  # the ranks stay identical
    torch.testing.assert_close(r0["delta"], ref_delta, rtol=0, atol=STEP_ATOL)
    for k in ref:  # the logged terms are the whole batch's (masked means over both ranks' pixels)
        assert r0["res"][k] == pytest.approx(ref[k], rel=1e-5, abs=1e-7), k


def test_two_rank_run_matches_one_process_and_resumes_at_other_world_sizes(root, tmp_path):
    quiet = lambda *a, **k: None  # noqa: E731

    def stop_at_10(step, res):
        if step == 10:
            raise KeyboardInterrupt

    # the references: 20 steps in one process, and 3 without rendered losses; a one-process run interrupted at 10
    train(run_tc(root, tmp_path / "single"), log=quiet)
    train(run_tc(root, tmp_path / "norender1", render_objects=0, steps=3), log=quiet)
    ref_log = [r for r in read_log(tmp_path / "single" / "log.jsonl") if r["kind"] == "train"]
    ref_w = flat_params(load_checkpoint(tmp_path / "single" / "last.pt")[0])
    train(run_tc(root, tmp_path / "stop1"), log=quiet, callback=stop_at_10)
    assert read_checkpoint(tmp_path / "stop1" / "last.pt")["step"] == 10

    spawn(_train_rank, 2, tmp_path, root, str(tmp_path))

    # 2 processes, 20 steps: one checkpoint (bare keys), one log, and the single-process curve and weights
    blob = read_checkpoint(tmp_path / "ddp" / "last.pt")
    assert blob["step"] == 20 and not any(k.startswith("module.") for k in blob["state_dict"])
    assert sorted(p.name for p in (tmp_path / "ddp").iterdir()) == ["curves.png", "last.pt", "log.jsonl"]
    log = [r for r in read_log(tmp_path / "ddp" / "log.jsonl") if r["kind"] == "train"]
    assert [r["step"] for r in log] == list(range(1, 21))  # rank 0 alone wrote it: every step once
    for a, b in zip(log, ref_log):
        for k in ("total", "nocs", "rot", "depth", "feature", "mask", "grad_norm"):
            assert a[k] == pytest.approx(b[k], rel=CURVE_RTOL), (a["step"], k)
    torch.testing.assert_close(flat_params(load_checkpoint(tmp_path / "ddp" / "last.pt")[0]), ref_w, rtol=0,
                               atol=WEIGHT_ATOL)  # fmt: skip

    # SIGTERM to rank 1 alone after step 7: both ranks stopped there (the agreed flag); one process resumes
    assert read_checkpoint(tmp_path / "stop2" / "last.pt")["step"] == 7
    train(run_tc(root, tmp_path / "stop2"), resume=True, log=quiet)
    torch.testing.assert_close(flat_params(load_checkpoint(tmp_path / "stop2" / "last.pt")[0]), ref_w, rtol=0,
                               atol=WEIGHT_ATOL)  # fmt: skip

    # the one-process run stopped at 10, resumed by 2 processes to 20
    torch.testing.assert_close(flat_params(load_checkpoint(tmp_path / "stop1" / "last.pt")[0]), ref_w, rtol=0,
                               atol=WEIGHT_ATOL)  # fmt: skip
    steps = [r["step"] for r in read_log(tmp_path / "stop1" / "log.jsonl") if r["kind"] == "train"]
    assert steps == list(range(1, 21))

    # the time budget: both ranks stopped after the same step, and rank 0 saved it
    assert read_checkpoint(tmp_path / "budget" / "last.pt")["step"] == 1
    assert not any((tmp_path / d / "train.lock").exists() for d in ("ddp", "stop1", "stop2", "budget"))

    # no rendered losses: the same 3 steps as one process
    for a, b in zip(*(read_log(tmp_path / d / "log.jsonl") for d in ("norender", "norender1")), strict=True):
        assert a["total"] == pytest.approx(b["total"], rel=CURVE_RTOL) and "depth" not in a


# --- single-process pieces --------------------------------------------------------------------------------


def test_shards_are_disjoint_and_make_the_batch():
    tc = TrainConfig(batch_size=12, render_objects=4, render_views=2, seed=3)
    idx, views = step_choices(5, tc, 100, 8)
    for world in (1, 2, 4):
        parts = [distributed.shard_step(idx, views, distributed.Ranks(r, world)) for r in range(world)]
        got = np.concatenate([p[0] for p in parts])
        assert sorted(got.tolist()) == sorted(idx.tolist()) and len(got) == 12  # each sample once
        rendered = np.concatenate([p[0][: len(p[1])] for p in parts])  # each rank renders its first S/N
        assert np.array_equal(rendered, idx[:4])
        assert np.array_equal(np.concatenate([p[1] for p in parts]), views)


def test_check_divisible_names_the_nearest_valid_sizes():
    distributed.check_divisible(16, 4, 2)
    with pytest.raises(BadInput, match=r"--batch-size 14 does not divide by the world size 4.*--batch-size 12 or 16"):
        distributed.check_divisible(14, 4, 4)
    with pytest.raises(BadInput, match=r"--batch-size 8$"):
        distributed.check_divisible(3, 0, 8)
    with pytest.raises(BadInput, match=r"--render-objects 2 or 4"):
        distributed.check_divisible(16, 3, 2)


def test_masked_mean_outside_ddp_is_unchanged():
    torch.manual_seed(0)
    r, t = torch.rand(2, 3, 1, 8, 8), torch.rand(2, 3, 1, 8, 8)
    m = torch.rand(2, 3, 1, 8, 8) > 0.5
    want = (r - t).abs()[m].mean()
    torch.testing.assert_close(depth_loss(r, t, m), want)
    with distributed.sharded_means(distributed.Ranks()):  # one process: the same
        torch.testing.assert_close(depth_loss(r, t, m), want)


def test_ddp_saved_checkpoint_loads_in_one_process(tmp_path):
    tc = TrainConfig(config="tiny")
    model = fresh_model(tc)
    save_checkpoint(tmp_path / "plain.pt", model, 3, tc)
    blob = torch.load(tmp_path / "plain.pt", weights_only=True)
    blob["state_dict"] = {"module." + k: v for k, v in blob["state_dict"].items()}  # as DDP's own state_dict
    torch.save(blob, tmp_path / "ddp.pt")
    loaded, _ = load_checkpoint(tmp_path / "ddp.pt")
    torch.testing.assert_close(flat_params(loaded), flat_params(model), rtol=0, atol=0)
    assert distributed.strip_module_prefix({"a": 1, "module.b": 2}) == {"a": 1, "module.b": 2}


def test_ranks_of_group_outside_a_group_is_one_process():
    r = distributed.ranks_of_group()
    assert (r.rank, r.world, r.enabled, r.main) == (0, 1, False, True)
    assert distributed.combine({"x": 1.5}, r) == {"x": 1.5}
