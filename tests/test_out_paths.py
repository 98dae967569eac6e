"""An output folder that cannot be made is a user error: one line `error: ...`, exit status 2, before any work.

`os.access` alone does not tell: as root it says yes everywhere, and a pseudo file system (/proc, /sys) refuses a
new folder whatever its permission bits say (`mkdir /proc/x` is FileNotFoundError, `mkdir /sys/x` PermissionError).
`files.check_writable_dir` therefore makes (and removes) a probe folder; each command with a folder output goes
through it (or through its own check), in-process via the dispatcher as in tests/test_cli.py.
"""

import os
from pathlib import Path

import pytest
import torch
from test_cli import assert_user_error  # the dispatcher in-process: one line `error: ...`, exit 2

from legau_min.data import SAMPLES_DIR
from legau_min.errors import BadInput
from legau_min.files import check_writable_dir, check_writable_file

torch.set_num_threads(1)

PROC = "/proc/legau_x"  # /proc exists and passes os.access as root, but holds no new folder
needs_proc = pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs a /proc pseudo file system")


def _folder_commands(ckpt) -> dict:
    """command -> argv, each with its folder output under /proc (and the least else it needs)."""
    return {
        "predict": ["predict", "--checkpoint", str(ckpt), "--out", PROC],
        "demo": ["demo", "--checkpoint", str(ckpt), "--out", PROC],
        "train": ["train", "--steps", "1", "--out", PROC],
        "export-nocs": ["export-nocs", "--frames", "1", "--out", PROC],
        "bench-robust": ["bench-robust", "--checkpoint", str(ckpt), "--out", PROC],
        "make-data": ["make-data", "--out", PROC],
        "make-samples": ["make-samples", "--out", PROC],
    }


@needs_proc
@pytest.mark.parametrize("command", list(_folder_commands("ck")))
def test_a_folder_output_under_proc_is_one_line(capsys, tiny_ckpt, command):
    argv = _folder_commands(tiny_ckpt)[command]
    line = assert_user_error(capsys, PROC, *argv)
    assert "choose" in line  # and says what to do
    assert not Path(PROC).exists()


@needs_proc
def test_the_message_names_the_path_and_the_fix(capsys, tiny_ckpt):
    line = assert_user_error(capsys, "--out /proc/legau_x", "predict", "--checkpoint", str(tiny_ckpt), "--out", PROC)
    assert line.startswith("error: --out /proc/legau_x: the file system at /proc refuses a new folder")
    assert line.endswith("choose a folder on a writable disk, e.g. ./legau_out")


@needs_proc
def test_a_file_output_under_proc_is_one_line(capsys, tiny_ckpt, tmp_path):
    assert_user_error(capsys, "--json /proc", "predict", "--checkpoint", str(tiny_ckpt), "--out",
                      str(tmp_path / "p"), "--json", "/proc/legau_x.json")  # fmt: skip
    assert_user_error(capsys, "--export /proc/legau_x", "train", "--steps", "1", "--out", str(tmp_path / "r"),
                      "--export", "/proc/legau_x/model.pt")  # fmt: skip
    assert not (tmp_path / "p").exists() and not (tmp_path / "r").exists()  # refused before any work


@pytest.mark.skipif(not Path("/sys").is_dir(), reason="needs a /sys pseudo file system")
def test_sys_refuses_too():
    if os.access("/sys", os.W_OK):  # as root: the bits say yes, the probe says no
        with pytest.raises(BadInput, match="the file system at /sys refuses a new folder"):
            check_writable_dir("/sys/legau_x", "--out")
    else:
        with pytest.raises(BadInput, match="/sys is not writable"):
            check_writable_dir("/sys/legau_x", "--out")


def test_a_writable_path_passes_and_leaves_nothing(tmp_path):
    check_writable_dir(tmp_path / "a" / "b", "--out")  # not there yet: can be made
    check_writable_dir(tmp_path, "--out")  # there already
    check_writable_file(tmp_path / "c" / "x.json", "--json")
    assert list(tmp_path.iterdir()) == []  # the probe folders are gone, nothing was made
    (tmp_path / "f").write_text("x")
    with pytest.raises(BadInput, match="is a file, not a folder"):
        check_writable_dir(tmp_path / "f", "--out")
    with pytest.raises(BadInput, match="is a file, so the folder cannot be made there"):
        check_writable_dir(tmp_path / "f" / "sub", "--out")


# ablate (--out, --runs) and train-encoder (--out, a file) check their outputs before the work too.


@needs_proc
def test_ablate_out_under_proc(capsys):
    assert_user_error(capsys, PROC, "ablate", "--data", str(SAMPLES_DIR), "--split", "val", "--config", "tiny",
                      "--steps", "1", "--arms", "full", "--seeds", "0", "--val-samples", "1", "--parallel", "1",
                      "--out", PROC)  # fmt: skip


@needs_proc
def test_train_encoder_out_under_proc(capsys):
    assert_user_error(capsys, PROC, "train-encoder", "--data", str(SAMPLES_DIR), "--steps", "1", "--max-samples",
                      "2", "--out", PROC + "/encoder.pt")  # fmt: skip
