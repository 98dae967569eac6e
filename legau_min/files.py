"""Atomic file writes: a reader (or a crash) never sees half a file.

Single files the project writes (checkpoints, the encoder, feature caches, logs, figures, JSON, .ply) go through
`atomic_write` (a dataset is made atomic as a whole instead: `data.make_dataset` writes a temporary folder and
renames it once complete): the data goes to a temporary file in the same folder, which is renamed over the target only once
it is complete (`os.replace` is atomic within a file system); on any error the temporary file is removed.

`folder_lock` keeps two training processes out of one run folder (a lock file with the owner's pid).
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


def _existing_ancestor(path: Path) -> Path:
    p = path.absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def check_writable_dir(folder, option: str) -> None:
    """BadInput now, before any work, unless `folder` is (or can be created as) a writable directory.

    The permission bits are not enough: root passes `os.access` everywhere, and a pseudo file system (/proc,
    /sys) or a read-only mount refuses a new folder whatever the bits say. So a probe folder is made in the
    nearest existing ancestor and removed at once; a run that fails later leaves no empty folder behind."""
    from .errors import BadInput

    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise BadInput(f"{option} {folder} is a file, not a folder: give a folder path")
    base = _existing_ancestor(folder)
    if not base.is_dir():
        raise BadInput(f"{option} {folder}: {base} is a file, so the folder cannot be made there")
    if not os.access(base, os.W_OK | os.X_OK):
        raise BadInput(f"{option} {folder}: {base} is not writable; choose a folder you can write to")
    try:
        probe = tempfile.mkdtemp(dir=base, prefix=".legau_probe.")
    except OSError as e:
        raise BadInput(
            f"{option} {folder}: the file system at {base} refuses a new folder ({e.strerror or type(e).__name__}); "
            f"choose a folder on a writable disk, e.g. ./legau_out"
        ) from None
    try:
        os.rmdir(probe)
    except OSError:
        pass  # made but not removable: the write test passed; a hidden empty probe folder is left


def check_writable_file(path, option: str) -> None:
    """BadInput now unless the file `path` can be written (its folder is, or can be made, writable; it is not a
    folder itself)."""
    from .errors import BadInput

    path = Path(path)
    if path.is_dir() or str(path).endswith(os.sep):
        raise BadInput(f"{option} {path} is a folder: give a file name, e.g. {path / 'out.json'}")
    if path.exists() and not os.access(path, os.W_OK):
        raise BadInput(f"{option} {path} exists and is not writable; choose another file")
    check_writable_dir(path.parent, option)


def read_tagged(path, fmt: str, version: int, what: str, fix: str) -> dict:
    """torch.load a legau_min file (weights only) and check its format tag and version.

    Each way it can be wrong gets an error that names the file and says how to fix it (`fix`, e.g. the command
    that rebuilds it): missing (errors.MissingFile, a FileNotFoundError), truncated or not a torch file, another
    kind of file, or a stale version (errors.BadFile, a RuntimeError). Returns the loaded dict.
    """
    import torch  # late: this module is also used where torch is not needed

    from .errors import BadFile, MissingFile

    path = Path(path)
    if not path.exists():
        raise MissingFile(f"{what} not found: {path}; {fix}")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # a truncated zip, a file of another kind, ...
        # not PyTorch's own text: it advises weights_only=False, which runs the file's code (never for a file
        # you did not make yourself)
        raise BadFile(f"cannot read {what} {path}: truncated, damaged or not a torch file ({type(e).__name__}; "
                      f"legau_min reads its files as weights only); {fix}") from e  # fmt: skip
    if not isinstance(blob, dict) or blob.get("format") != fmt:
        raise BadFile(f"{path} is not a legau_min {what} (no '{fmt}' tag); {fix}")
    if blob.get("version") != version:
        raise BadFile(
            f"{path} is a {what} of file version {blob.get('version')}; this code reads version {version} "
            f"(stale file); {fix}"
        )
    return blob


# --- a run folder's lock ---------------------------------------------------------------------------------

LOCK_NAME = "train.lock"


def _lock_owner(path: Path):
    """(pid, host) written in a lock file, or None when it cannot be read (being written, or garbled)."""
    try:
        pid, host = path.read_text().split()[:2]
        return int(pid), host
    except (OSError, ValueError):
        return None


def _owner_alive(pid: int, host: str) -> bool:
    """Whether the lock's owner may still run. On another host this cannot be told: assume it does."""
    import socket

    if host != socket.gethostname():
        return True
    try:
        os.kill(pid, 0)  # signal 0: only asks whether the process exists
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, as another user
        return True
    return True


@contextmanager
def folder_lock(folder, option: str = "--out"):
    """`with folder_lock(run_dir): ...` holds `run_dir/train.lock` (the owner's pid and host) for the block.

    A second holder gets errors.UserError naming the owning process. A lock whose process is gone (a kill -9,
    a crash) is stale: it is replaced. The lock is removed on exit, error or not. Creation is atomic
    (O_CREAT | O_EXCL), so two processes starting together cannot both win.
    """
    import socket
    import time

    from .errors import UserError

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / LOCK_NAME
    for _ in range(3):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            owner = _lock_owner(path)
            if owner is None:  # just created by another process that has not written it yet, or garbled
                try:
                    young = time.time() - path.stat().st_mtime < 5.0
                except FileNotFoundError:
                    continue
                if young:
                    raise UserError(
                        f"{folder} is being claimed by another process ({path}); use another {option}"
                    ) from None
            elif _owner_alive(*owner):
                raise UserError(
                    f"{folder} is in use by process {owner[0]} on {owner[1]} (lock file {path}); wait for it to "
                    f"finish or stop it, or use another {option} (delete the lock file only if that process is gone)"
                ) from None
            path.unlink(missing_ok=True)  # stale: its owner is gone
            continue
        with os.fdopen(fd, "w") as f:
            f.write(f"{os.getpid()} {socket.gethostname()}\n")
        break
    else:
        raise UserError(f"could not take the lock {path}; use another {option}")
    try:
        yield path
    finally:
        if _lock_owner(path) == (os.getpid(), socket.gethostname()):
            path.unlink(missing_ok=True)
