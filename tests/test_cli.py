"""The command line never loses a run and never answers a user error with a traceback (issue 10, section 3).

Every bad input goes through the dispatcher (`python -m legau_min ...`, here `__main__.main` in-process, plus one
real subprocess) and must exit with status 2 and one line `error: ...` that names the problem. The run folder is
protected (refused without --resume/--overwrite, locked against a second process), --max-minutes is the budget
of one invocation, damaged dataset files are named, and a full disk leaves nothing behind.
"""

import errno
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from legau_min import data
from legau_min.__main__ import main
from legau_min.data import SAMPLES_DIR
from legau_min.errors import BadInput, UserError
from legau_min.files import LOCK_NAME, folder_lock
from legau_min.train import read_checkpoint

torch.set_num_threads(1)
REPO = Path(__file__).resolve().parent.parent


def run(capsys, *argv) -> tuple[int, str, str]:
    """Run `python -m legau_min ARGV` in-process -> (exit status, stderr, stdout)."""
    try:
        code = main(list(argv))
    except SystemExit as e:  # argparse's own errors
        code = e.code
    out, err = capsys.readouterr()
    return code, err, out


def assert_user_error(capsys, expected: str, *argv) -> str:
    code, err, _ = run(capsys, *argv)
    assert code == 2, (code, err)
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if line.strip() and not line.startswith("medoid")]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert expected in lines[0], lines[0]
    return lines[0]


@pytest.fixture(scope="module")
def small_data(tmp_path_factory):
    """2 training + 2 held-out samples of one can: a dataset a tiny train reads in a second."""
    root = tmp_path_factory.mktemp("d") / "d"
    data.make_dataset(root, ["can"], 1, 2, 1, 2, seed=0, progress=False)
    return root


# --- the listed bad inputs ---------------------------------------------------------------------------------


def test_bad_options_get_one_line_and_status_2(capsys, tmp_path, tiny_ckpt):
    assert_user_error(capsys, "--max-samples must be an integer >= 1, got 0", "eval", "--max-samples", "0")
    assert_user_error(capsys, "--batch-size must be an integer >= 1, got 0", "eval", "--batch-size", "0")
    line = assert_user_error(capsys, "--index 9999 is out of range", "predict", "--checkpoint", str(tiny_ckpt),
                             "--index", "9999", "--out", str(tmp_path / "p"))  # fmt: skip
    n_val = len(data.LegauDataset(SAMPLES_DIR, "val"))
    assert f"has {n_val} samples (0..{n_val - 1})" in line
    out = str(tmp_path / "never")
    assert_user_error(capsys, "(--seed) must be an integer >= 0, got -5", "make-data", "--out", out, "--seed", "-5")
    assert_user_error(capsys, "(--val-instances-per-category) must be an integer >= 0, got -1", "make-data",
                      "--out", out, "--val-instances-per-category", "-1")  # fmt: skip
    assert not Path(out).exists() and not Path(out + ".tmp").exists()
    # train-encoder never writes over the shipped encoder by default: --out is required
    assert_user_error(capsys, "the following arguments are required: --out", "train-encoder", "--data", out)
    assert_user_error(capsys, "--steps must be an integer >= 1, got 0", "train", "--steps", "0", "--out", out)
    assert_user_error(capsys, "--resume and --overwrite contradict", "train", "--resume", "--overwrite", "--out", out)
    assert_user_error(capsys, "unknown command 'trian'", "trian")
    # a typo in a coupling, in --model or --weights, lists the valid names
    line = assert_user_error(capsys, "--model: unknown Config fields ['nocs_from_feild']", "train", "--model",
                             '{"nocs_from_feild": true}', "--out", out)  # fmt: skip
    assert "'nocs_from_field'" in line and "'pose_reads_field'" in line
    line = assert_user_error(capsys, "--weights: unknown LossWeights fields ['geometry_to_trunc']", "train",
                             "--weights", '{"geometry_to_trunc": 0.1}', "--out", out)  # fmt: skip
    assert "'geometry_to_trunk'" in line
    assert_user_error(capsys, "they need use_field=True", "train", "--model",
                      '{"use_field": false, "pose_reads_field": true}', "--steps", "1", "--out", out)  # fmt: skip
    assert not Path(out).exists()
    # an unreadable --input and a missing --meshes folder are named
    assert_user_error(capsys, "--input: no file", "predict", "--input", str(tmp_path / "x.npz"), "--category", "can")


def test_debug_shows_the_traceback_and_programming_errors_still_raise(capsys):
    with pytest.raises(BadInput, match="--max-samples"):
        main(["--debug", "eval", "--max-samples", "0"])
    assert issubclass(BadInput, ValueError) and issubclass(BadInput, UserError)  # library callers keep ValueError


def test_a_real_process_exits_2_without_a_traceback():
    env = dict(os.environ, OMP_NUM_THREADS="1")
    r = subprocess.run([sys.executable, "-m", "legau_min", "eval", "--batch-size", "0"], capture_output=True,
                       text=True, cwd=REPO, env=env, timeout=120)  # fmt: skip
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip() == "error: --batch-size must be an integer >= 1, got 0"


def test_labels_and_gitignore():
    from legau_min.evaluate import format_tables

    res = {"per_category": {"can": {"n": 3}}, "overall": {"n": 3}}
    assert "mean (1 category)" in format_tables(res) and "6 categories" not in format_tables(res)
    assert "legau_predict/" in (REPO / ".gitignore").read_text().split()


def test_help_names_the_real_defaults(capsys):
    from legau_min.train import bench_main
    from legau_min.train import main as train_main

    with pytest.raises(SystemExit):
        train_main(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "default: data_samples/legau_samples" in text and "--overwrite" in text
    with pytest.raises(SystemExit):
        bench_main(["--help"])
    assert "bench-train times --repeats steps" in " ".join(capsys.readouterr().out.split())


# --- damaged dataset files ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "name, damage, expected",
    [("rgb.npy", "truncate", "rgb.npy: truncated or corrupt"), ("meta.json", "truncate", "meta.json: truncated"),
     ("instances.npz", "truncate", "instances.npz: truncated"), ("pix.npy", "delete", "pix.npy: missing")],
)  # fmt: skip
def test_a_damaged_dataset_file_is_named(capsys, tmp_path, tiny_ckpt, name, damage, expected):
    root = tmp_path / "d"
    shutil.copytree(SAMPLES_DIR / "val", root / "val")
    f = root / "val" / name
    if damage == "truncate":
        f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    else:
        f.unlink()
    line = assert_user_error(capsys, expected, "eval", "--checkpoint", str(tiny_ckpt), "--data", str(root))
    assert "regenerate" in line


# --- the run folder ------------------------------------------------------------------------------------------


def _train_args(small_data, out, *extra):
    return ["train", "--config", "tiny", "--data", str(small_data), "--out", str(out), "--steps", "3",
            "--batch-size", "2", "--warmup", "1", "--render-objects", "1", "--val-samples", "2", "--val-every", "0",
            "--no-progress", "--no-cache", *extra]  # fmt: skip


def test_train_refuses_a_run_folder_unless_resume_or_overwrite(capsys, tmp_path, small_data):
    out = tmp_path / "run"
    out.mkdir()
    (out / "best.pt").write_bytes(b"an old run's best model")
    (out / "log.jsonl").write_text('{"kind": "train", "step": 999}\n')
    assert_user_error(capsys, "already holds a run (best.pt, log.jsonl)", *_train_args(small_data, out))
    assert (out / "best.pt").read_bytes() == b"an old run's best model"  # untouched
    assert not (out / LOCK_NAME).exists()  # the lock went with the refusal
    code, _, _ = run(capsys, *_train_args(small_data, out, "--overwrite"))
    assert code == 0
    assert read_checkpoint(out / "best.pt")["step"] == 3  # the old best.pt is gone, not left beside the new run
    steps = [json.loads(x).get("step") for x in (out / "log.jsonl").read_text().splitlines()]
    assert 999 not in steps and not (out / LOCK_NAME).exists()
    # --resume of the finished run is allowed (and does nothing more)
    assert run(capsys, *_train_args(small_data, out, "--resume"))[0] == 0


def test_a_second_train_on_the_same_folder_is_refused_and_stale_locks_are_replaced(capsys, tmp_path, small_data):
    out = tmp_path / "run"
    with folder_lock(out):  # this process "is training" there
        line = assert_user_error(capsys, f"is in use by process {os.getpid()}", *_train_args(small_data, out))
        assert LOCK_NAME in line
        assert (out / LOCK_NAME).exists()  # the refused process left the owner's lock alone
    assert not (out / LOCK_NAME).exists()
    # a lock left by a process that is gone (kill -9) is stale: replaced, then removed at the end
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (out / LOCK_NAME).write_text(f"{dead.pid} {os.uname().nodename}\n")
    assert run(capsys, *_train_args(small_data, out))[0] == 0
    assert not (out / LOCK_NAME).exists()


def test_max_minutes_is_the_budget_of_this_invocation(capsys, tmp_path, small_data):
    out = tmp_path / "run"
    code, _, text = run(
        capsys, *_train_args(small_data, out, "--max-minutes", "1e-6", "--export", str(tmp_path / "m.pt"))
    )
    assert code == 0
    # the budget stop: not "interrupted"; the final validation and --export still run
    assert "stopped at the time budget" in text and "interrupted" not in text
    assert read_checkpoint(out / "last.pt")["step"] == 1
    assert read_checkpoint(tmp_path / "m.pt")["step"] == 1
    log = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log if r["kind"] == "val"] == [1]
    # a run that already used hours of training time still gets a resume's own budget
    blob = torch.load(out / "last.pt", weights_only=True)
    blob["elapsed_s"] = 1e6
    torch.save(blob, out / "last.pt")
    assert run(capsys, *_train_args(small_data, out, "--resume", "--max-minutes", "10"))[0] == 0
    assert read_checkpoint(out / "last.pt")["step"] == 3


# --- make-data and the disk ------------------------------------------------------------------------------------


def test_make_data_checks_free_space_first(capsys, tmp_path, monkeypatch):
    monkeypatch.setattr(shutil, "disk_usage", lambda p: shutil._ntuple_diskusage(10**9, 10**9 - 10**5, 10**5))
    out = tmp_path / "d"
    line = assert_user_error(capsys, "only 0.1 MB are free", "make-data", "--out", str(out), "--categories", "can",
                             "--instances-per-category", "1", "--samples-per-instance", "2", "--no-progress")  # fmt: skip
    assert "needs about" in line and "choose another --out" in line
    assert list(tmp_path.iterdir()) == []  # nothing written, no .tmp


def test_a_disk_that_fills_up_while_writing_leaves_nothing(capsys, tmp_path, monkeypatch):
    """ENOSPC from an ordinary write (what a full disk gives once the data is not memory-mapped)."""
    real_open, written = open, [0]

    class FillingFile:
        def __init__(self, f):
            self.f = f

        def write(self, b):
            written[0] += len(b)
            if written[0] > 200_000:
                raise OSError(errno.ENOSPC, "No space left on device")
            return self.f.write(b)

        def __getattr__(self, k):
            return getattr(self.f, k)

    monkeypatch.setattr(data, "open", lambda *a, **k: FillingFile(real_open(*a, **k)), raising=False)
    out = tmp_path / "d"
    line = assert_user_error(capsys, "the disk filled up while writing", "make-data", "--out", str(out),
                             "--categories", "can", "--instances-per-category", "1", "--samples-per-instance", "8",
                             "--no-progress")  # fmt: skip
    assert "nothing was kept" in line and written[0] > 200_000
    assert list(tmp_path.iterdir()) == []  # no dataset, no .tmp folder


def test_ordinary_writes_read_back_as_the_arrays(tmp_path):
    """The sequential .npy writer gives files np.load reads as the records make_sample drew."""
    data.make_dataset(tmp_path / "d", ["bowl"], 1, 2, 0, progress=False)
    ds = data.LegauDataset(tmp_path / "d", "train")
    mesh, _ = data.make_instance("bowl", 0, ds.cfg)
    rec = data.make_sample(mesh, "bowl", np.random.default_rng([0, 0, data.category_id("bowl"), 0, 1]), ds.cfg)
    for k in ("rgb", "depth", "mask", "pix", "K", "R"):
        assert np.array_equal(ds.record(1)[k], rec[k]), k


@pytest.mark.parametrize("command", ["demo", "bench-model", "bench-shapes", "bench-splat", "make-text", "bench-train",
                                     "train", "eval", "predict", "make-data", "export-nocs"])  # fmt: skip
def test_every_command_answers_a_bad_option_in_one_line(capsys, command):
    line = assert_user_error(capsys, f"python -m legau_min {command}", command, "--no-such-option")
    assert "--no-such-option" in line or "required" in line  # the bad option, or a missing required one first


def test_bad_output_paths_and_run_folders_get_one_line_before_the_work(capsys, tmp_path, tiny_ckpt, small_data):
    """Every output path is checked before the work starts (a failure leaves nothing behind), and the run-folder
    mistakes of --resume are named."""
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    under = str(blocker / "sub")
    assert_user_error(capsys, f"--out {under}: {blocker} is a file", "predict", "--checkpoint", str(tiny_ckpt),
                      "--out", under)  # fmt: skip
    assert_user_error(capsys, "--json", "predict", "--checkpoint", str(tiny_ckpt), "--out", str(tmp_path / "p"),
                      "--json", str(tmp_path))  # fmt: skip
    assert not (tmp_path / "p").exists()  # nothing half-written
    assert_user_error(capsys, "--json", "eval", "--checkpoint", str(tiny_ckpt), "--json", under + "/r.json")
    assert_user_error(capsys, "--export", "train", "--data", str(small_data), "--out", str(tmp_path / "r"),
                      "--export", under + "/m.pt", "--steps", "1")  # fmt: skip
    assert_user_error(capsys, "--out", "export-nocs", "--out", under)
    assert_user_error(capsys, "--out", "demo", "--out", under)
    assert_user_error(capsys, "--lr must be a finite learning rate > 0, got -1.0", "train", "--lr=-1", "--out",
                      str(tmp_path / "r"))  # fmt: skip
    assert_user_error(capsys, "focal lengths fx, fy must be finite and > 0", "predict", "--rgb", "x.png", "--depth",
                      "d.png", "--mask", "m.png", "--category", "mug", "--intrinsics", "0,0,319.5,239.5",
                      "--out", str(tmp_path / "p"))  # fmt: skip
    assert not (tmp_path / "r").exists() and not (tmp_path / "p").exists()
    # a run killed before its first checkpoint: --resume says to start it again with --overwrite
    run = tmp_path / "killed"
    run.mkdir()
    (run / "log.jsonl").write_text('{"kind": "train", "step": 10}\n')
    assert_user_error(capsys, "stopped before its first checkpoint", "train", "--data", str(small_data), "--config",
                      "tiny", "--out", str(run), "--resume")  # fmt: skip
    # --resume with other --data names both
    from legau_min.train import TrainConfig, train

    done = tmp_path / "done"
    train(TrainConfig(config="tiny", data=str(small_data), out=str(done), steps=1, batch_size=2, render_objects=1,
                      render_views=1, val_samples=0, val_every=0, progress=False), log=lambda m: None)  # fmt: skip
    line = assert_user_error(capsys, "was trained on --data", "train", "--data", str(SAMPLES_DIR), "--config",
                             "tiny", "--out", str(done), "--resume", "--steps", "2", "--batch-size", "2")  # fmt: skip
    assert str(small_data) in line and str(SAMPLES_DIR) in line
    # a garbage checkpoint: never PyTorch's advice to load it with weights_only=False
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint at all")
    line = assert_user_error(capsys, "truncated, damaged or not a torch file", "eval", "--checkpoint", str(junk))
    assert "weights_only=False" not in line
