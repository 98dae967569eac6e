"""Atomic writes leave either the old file or the complete new one, never a part."""

import os

import pytest

from legau_min.files import atomic_write


def test_atomic_write_replaces_only_when_complete(tmp_path):
    path = tmp_path / "sub" / "f.bin"
    with atomic_write(path) as f:
        f.write(b"first")
    assert path.read_bytes() == b"first"
    assert (os.stat(path).st_mode & 0o777) != 0o600  # usual permissions, not mkstemp's private ones
    with pytest.raises(RuntimeError):
        with atomic_write(path) as f:
            f.write(b"half of the second")
            raise RuntimeError("interrupted")
    assert path.read_bytes() == b"first"
    assert sorted(p.name for p in path.parent.iterdir()) == ["f.bin"]  # no temporary file left behind
    with atomic_write(path, "w") as f:
        f.write("text")
    assert path.read_text() == "text"


def test_read_tagged_names_each_problem(tmp_path):
    import torch

    from legau_min.files import read_tagged

    good = tmp_path / "good.pt"
    torch.save({"format": "thing", "version": 2, "x": 1}, good)
    assert read_tagged(good, "thing", 2, "thing file", "rebuild it")["x"] == 1
    with pytest.raises(FileNotFoundError, match="thing file not found.*rebuild it"):
        read_tagged(tmp_path / "missing.pt", "thing", 2, "thing file", "rebuild it")
    cut = tmp_path / "cut.pt"
    cut.write_bytes(good.read_bytes()[:40])
    with pytest.raises(RuntimeError, match="cut.pt: truncated.*rebuild it"):
        read_tagged(cut, "thing", 2, "thing file", "rebuild it")
    with pytest.raises(RuntimeError, match="not a legau_min other"):
        read_tagged(good, "other", 2, "other", "rebuild it")
    with pytest.raises(RuntimeError, match="version 2; this code reads version 3 \\(stale"):
        read_tagged(good, "thing", 3, "thing file", "rebuild it")
