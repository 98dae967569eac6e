"""Atomic file writes: a reader (or a crash) never sees half a file.

Single files the project writes (checkpoints, the encoder, feature caches, logs, figures, JSON, .ply) go through
`atomic_write` (a dataset is made atomic as a whole instead: `data.make_dataset` writes a temporary folder and
renames it once complete): the data goes to a temporary file in the same folder, which is renamed over the target only once
it is complete (`os.replace` is atomic within a file system); on any error the temporary file is removed.
"""

from __future__ import annotations

import os
import tempfile
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def atomic_write(path, mode: str = "wb"):
    """`with atomic_write(path) as f: ...` writes `path` all at once or not at all (the folder is created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, mode) as f:
            yield f
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes the file private (0600); give it the usual permissions
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def read_tagged(path, fmt: str, version: int, what: str, fix: str) -> dict:
    """torch.load a legau_min file (weights only) and check its format tag and version.

    Each way it can be wrong gets an error that names the file and says how to fix it (`fix`, e.g. the command
    that rebuilds it): missing (FileNotFoundError), truncated or not a torch file, another kind of file, or a
    stale version (RuntimeError). Returns the loaded dict.
    """
    import torch  # late: this module is also used where torch is not needed

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{what} not found: {path}; {fix}")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # a truncated zip, a file of another kind, ...
        raise RuntimeError(
            f"cannot read {what} {path}: truncated or not a torch file ({type(e).__name__}: {str(e)[:200]}); {fix}"
        ) from e
    if not isinstance(blob, dict) or blob.get("format") != fmt:
        raise RuntimeError(f"{path} is not a legau_min {what} (no '{fmt}' tag); {fix}")
    if blob.get("version") != version:
        raise RuntimeError(
            f"{path} is a {what} of file version {blob.get('version')}; this code reads version {version} "
            f"(stale file); {fix}"
        )
    return blob
