"""Atomic file writes: a reader (or a crash) never sees half a file.

Every file the project writes (checkpoints, the encoder, datasets' side files, figures, JSON, .ply) goes through
`atomic_write`: the data goes to a temporary file in the same folder, which is renamed over the target only once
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
