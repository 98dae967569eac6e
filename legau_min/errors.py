"""User errors: what the command line reports in one line (`error: ...`, exit status 2) instead of a traceback.

A *user error* is a wrong option, a missing or damaged file, input in the wrong units: something the user can
fix, and the message says how. Such errors are raised as `UserError` (or one of the subclasses below, which are
also the matching built-in exception, so library callers that catch ValueError or FileNotFoundError still
do). Anything else is a programming error and keeps its traceback. `python -m legau_min --debug COMMAND`
shows the traceback of user errors too.

`ArgumentParser` is argparse's parser whose errors (a bad option value, a missing required option) print the
same one line, `error: PROG: MESSAGE (see PROG --help)`, and exit with status 2 as argparse does.
"""

from __future__ import annotations

import argparse
import sys


def warn(message: str) -> None:
    """warnings.warn, attributed to the first caller outside legau_min and torch (a decorator such as
    torch.no_grad adds frames, so a fixed stacklevel would name torch/utils/_contextlib.py)."""
    import os
    import sys
    import warnings

    here = os.path.dirname(os.path.abspath(__file__))
    frame, level = sys._getframe(1), 2
    while frame is not None and (os.path.abspath(frame.f_code.co_filename).startswith(here) or
                                 f"{os.sep}torch{os.sep}" in frame.f_code.co_filename):  # fmt: skip
        frame, level = frame.f_back, level + 1
    warnings.warn(message, UserWarning, stacklevel=level)


class UserError(Exception):
    """An error the user can fix; the message names the option or file and the fix."""


class BadInput(UserError, ValueError):
    """A wrong value (an option, an array, a setting)."""


class MissingFile(UserError, FileNotFoundError):
    """A file or folder that is not there."""


class BadFile(UserError, RuntimeError):
    """A file that is there but truncated, corrupt, of another kind or of a stale version."""


class ArgumentParser(argparse.ArgumentParser):
    """argparse.ArgumentParser, but an error is one line on stderr (no usage block), then exit status 2."""

    def error(self, message: str):
        print(f"error: {self.prog}: {message} (see {self.prog} --help)", file=sys.stderr)
        raise SystemExit(2)


def check_int(value, option: str, least: int) -> None:
    """Raise BadInput naming `option` unless `value` is None or an integer >= least."""
    if value is not None and value < least:
        raise BadInput(f"{option} must be an integer >= {least}, got {value}")
