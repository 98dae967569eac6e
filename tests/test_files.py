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
