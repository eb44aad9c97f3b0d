"""Paths the dataset readers are given: ``~`` expanded, with a DataError (not a raw RuntimeError) for a ``~user``
that names no user. Imports no torch or OpenCV (the sweep-file checks use it)."""

from __future__ import annotations

import os
from pathlib import Path

from acfnet.errors import DataError

__all__ = ["NO_HOME", "expand_home"]

NO_HOME = "'~' names no home directory on this machine; give the path without '~' or with an existing user"
"""Why and fix, for a ``~user`` path that :meth:`pathlib.Path.expanduser` cannot expand (a bare RuntimeError)."""


def expand_home(path: str | os.PathLike[str], what: str) -> Path:
    """``Path(path).expanduser()``; a ``~`` or ``~user`` with no home directory is a DataError naming ``what``."""
    try:
        return Path(path).expanduser()
    except RuntimeError:
        raise DataError(f"{what} {str(path)!r}: {NO_HOME}") from None
