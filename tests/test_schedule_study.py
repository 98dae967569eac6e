"""The length study's summary (schedule_study): the choice of length by its rule, and the checks that each run
folder holds what its name says."""

import json

import pytest
import torch

from legau_min import schedule_study as ss
from legau_min.checkpoints import save_checkpoint
from legau_min.encoder import load_image_encoder
from legau_min.errors import BadInput
from legau_min.losses import LossWeights
from legau_min.model import LEGAU, Config
from legau_min.train import TrainConfig

torch.set_num_threads(1)


def tiny(**kw):
    torch.manual_seed(0)
    return LEGAU(Config.tiny(feature_dim=16, **kw), image_encoder=load_image_encoder()).eval()


@pytest.fixture(scope="module")
def nofield_model():
    return tiny(use_field=False)


@pytest.mark.parametrize("scores, want", [
    ({2500: 0.50, 5000: 0.60, 10000: 0.61, 20000: 0.62}, 5000),  # 5,000 -> 10,000 gains 1.0 point: enough
    ({2500: 0.50, 5000: 0.60, 10000: 0.70, 20000: 0.705}, 10000),
    ({2500: 0.50, 5000: 0.505, 10000: 0.70, 20000: 0.80}, 2500),  # the shortest, even if a later doubling gains
    ({2500: 0.50, 5000: 0.60, 10000: 0.70, 20000: 0.80}, 20000),  # every doubling gains: the longest planned
    ({2500: 0.50, 5000: 0.60}, None),  # 5,000 still gains, 10,000 is not trained: undecided
    ({2500: 0.50, 5000: 0.60, 10000: 0.70}, None),
    ({5000: 0.60, 10000: 0.6149}, 5000),  # a gain just under 1.5 points
    ({5000: 0.60, 10000: 0.6151, 20000: 0.62}, 10000),
])  # fmt: skip
def test_choose_the_shortest_length_whose_doubling_gains_under_the_bar(scores, want):
    assert ss.choose(scores) == want


@pytest.mark.parametrize("per_arm, want", [
    ({"full": 5000, "no_field": 10000}, 10000),  # both checkpoints ship at one length: the larger
    ({"full": None, "no_field": 10000}, None),  # full's pending runs may choose 20,000
    ({"full": None, "no_field": 20000}, 20000),  # nothing is longer than the longest planned
    ({"full": 20000}, 20000),
    ({}, None),
])  # fmt: skip
def test_the_study_takes_the_larger_arm_and_stops_waiting_at_the_longest(per_arm, want):
    assert ss.combine(per_arm) == want


def _run(
    root, arm, n, model, step=None, steps=None, use_field_model=None, lr=1e-3, adopted=False, score=0.5, weights=None
):
    """A run folder of the study; `model` is saved for a full_N folder, a no-field tiny model for no_field_N."""
    if arm == "no_field" and model.cfg.use_field:
        model = tiny(use_field=False)
    folder = root / f"{arm}_{n}"
    folder.mkdir()
    tc = TrainConfig(
        steps=steps or n,
        lr=lr,
        model=ss.ARMS[arm] if use_field_model is None else use_field_model,
        weights=weights or LossWeights(),
    )
    log = [{"kind": "val", "step": k, "metrics": {"5deg2cm": score * k / n}} for k in (n // 2, n)]
    path = (root / f"adopted_{arm}_{n}.pt") if adopted else folder / "last.pt"
    save_checkpoint(path, model, step=step or n, tc=tc, train_log=log, elapsed_s=60.0 * n)
    if adopted:
        (folder / "checkpoint.txt").write_text(f"{path}\n")
    else:  # a run folder: its log.jsonl holds the validations (train's last.pt may not)
        (folder / "log.jsonl").write_text("".join(json.dumps(e) + "\n" for e in [{"kind": "train", "step": 1}, *log]))
        save_checkpoint(path, model, step=step or n, tc=tc, elapsed_s=60.0 * n)
    cats = {c: {"5deg2cm": score} for c in ("camera", "laptop", "mug (handle visible)", "can")}
    overall = {k: score for k in ss.VAL_KEYS} | {"n": 576}
    res = {"overall": overall, "per_category": cats, "meta": {"step": step or n, "data": "576 samples of d/val"}}
    (folder / "eval_val.json").write_text(json.dumps(res))
    return folder


def test_summary_reads_every_run_and_writes_the_files(tmp_path, model, capsys):
    runs = tmp_path / "runs"
    runs.mkdir()
    for arm in ss.ARMS:
        for n, score in ((2, 0.40), (4, 0.50), (8, 0.51)):
            _run(runs, arm, n, model, adopted=(arm, n) == ("full", 4), score=score)
    (runs / "notes.txt").write_text("not a run")  # left alone
    assert ss.main(["--runs", str(runs), "--out", str(tmp_path / "out")]) == 0
    s = json.loads((tmp_path / "out" / "schedule_length.json").read_text())
    assert set(s["runs"]) == {"full", "no_field"} and list(s["runs"]["full"]) == ["2", "4", "8"]
    assert s["runs"]["no_field"]["4"]["5deg2cm"] == 0.50 and s["runs"]["full"]["8"]["5deg2cm camera"] == 0.51
    assert s["chosen_per_arm"] == {"full": 4, "no_field": 4} and s["chosen"] == 4  # 4 -> 8 gains 1 point
    assert s["curves"]["full"]["8"] == [[4, 0.255], [8, 0.51]]  # from the run's log.jsonl
    assert s["curves"]["full"]["4"] == [[2, 0.25], [4, 0.5]]  # from the adopted checkpoint's train_log
    assert s["checkpoints"]["full"]["4"].endswith("adopted_full_4.pt")
    page = (tmp_path / "out" / "schedule_length.md").read_text()
    assert "| full | 2 | 40.0 | +10.0 |" in page and "**Chosen: 4 steps.**" in page
    assert "| 2 | 40.0 | 4 | 50.0 | +10.0 |" in page and "| 4 | 50.0 | 8 | 51.0 | +1.0 |" in page  # full N, no_field 2N
    assert "| 8 | 51.0 | 16 |" not in page  # no no_field_16: no pair
    assert (tmp_path / "out" / "schedule_length.png").stat().st_size > 1000


@pytest.mark.parametrize("defect, message", [
    ({"step": 3}, "stopped at step 3"),  # an unfinished run
    ({"steps": 8}, "of a 8-step schedule"),  # a run of another length in this folder
    ({"no_field": True}, "use_field=False, not the arm full"),  # a no-field model in a full_N folder
])  # fmt: skip
def test_a_run_that_is_not_what_its_folder_says_is_refused(tmp_path, model, nofield_model, defect, message):
    if defect.pop("no_field", False):
        model = nofield_model
    _run(tmp_path, "full", 4, model, **defect)
    with pytest.raises(BadInput, match=message):
        ss.summarize(tmp_path)


def test_missing_evaluation_another_recipe_and_no_runs_are_refused(tmp_path, model):
    with pytest.raises(BadInput, match="no run folders"):
        ss.summarize(tmp_path)
    f = _run(tmp_path, "full", 4, model)
    _run(tmp_path, "no_field", 4, model, lr=2e-3)
    with pytest.raises(BadInput, match="differ in lr"):
        ss.summarize(tmp_path)
    (tmp_path / "no_field_4").rename(tmp_path / "lr_run")  # out of the study
    _run(tmp_path, "no_field", 4, model, weights=LossWeights(means_without_colour=False, mask=1.0))
    assert ss.summarize(tmp_path)["runs"]["no_field"]  # what only the field reads cannot tell no-field runs apart
    import shutil

    for other, what in ((dict(weights=LossWeights(means_without_colour=False)), "weights.means_without_colour"),
                        (dict(model=tiny(offset_cells=0.5)), "model.offset_cells")):  # fmt: skip
        g = _run(tmp_path, "full", 8, **{"model": model, **other})
        with pytest.raises(BadInput, match=f"differ in {what}"):
            ss.summarize(tmp_path)
        shutil.rmtree(g)
    (f / "eval_val.json").unlink()
    with pytest.raises(BadInput, match="no eval_val.json; write it with `python -m legau_min eval"):
        ss.summarize(tmp_path)
