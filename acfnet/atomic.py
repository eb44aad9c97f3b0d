"""Atomic file writes: nothing half-written is ever left under the final name.

Every writer of results, configs, checkpoints and data files in acfnet and orchestrate goes through these:
write a temporary file in the target's folder, flush and fsync it, ``os.replace`` it onto the target, then
fsync the folder (so the rename survives a crash). On any error the temporary file is removed; only a process
killed outright (SIGKILL, power loss) leaves one, named ``.<target name>.<8 random characters>.tmp``, which
:func:`remove_stale_temp_files` deletes on the next start.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import tempfile
import threading
from pathlib import Path
from typing import Any


def _fsync_dir(folder: Path) -> None:
    with contextlib.suppress(OSError):  # a folder that cannot be opened or synced: the rename stands as it is
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


#: The temporary file of target ``NAME``: ``.NAME.<tempfile's 8 random characters>.tmp``.
TEMP_PREFIX, TEMP_SUFFIX = ".", ".tmp"
_TEMP_RANDOM = r"[a-z0-9_]{8}"


_umask_lock = threading.Lock()


def current_umask() -> int:
    """The process's file-mode creation mask (``umask``), read without changing it where Linux allows."""
    with contextlib.suppress(OSError, ValueError, IndexError):
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    with _umask_lock:  # elsewhere: set and restore, under a lock
        mask = os.umask(0o022)
        os.umask(mask)
    return mask


def _final_mode(target: Path) -> int:
    """The mode ``open(target, "w")`` would give: an existing file's own, else ``0o666`` less the umask.
    (``mkstemp`` creates its file ``0o600`` whatever the umask, which would hide results from teammates.)"""
    try:
        return target.stat().st_mode & 0o7777
    except OSError:
        return 0o666 & ~current_umask()


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (parents are created), with the mode a plain write would give
    (the umask is honoured; an existing file keeps its mode). Returns the path."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    mode = _final_mode(target)
    fd, tmp = tempfile.mkstemp(prefix=f"{TEMP_PREFIX}{target.name}.", suffix=TEMP_SUFFIX, dir=target.parent)
    try:
        os.fchmod(fd, mode)
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_dir(target.parent)
    return target


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically. Returns the path."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike[str], data: Any, **dumps_kwargs: Any) -> Path:
    """Write ``json.dumps(data, **dumps_kwargs)`` (default ``indent=2``) to ``path`` atomically."""
    dumps_kwargs.setdefault("indent", 2)
    return atomic_write_text(path, json.dumps(data, **dumps_kwargs) + "\n")


def atomic_write_figure(path: str | os.PathLike[str], figure: Any, fmt: str = "png") -> Path:
    """Render a matplotlib ``figure`` (``figure.savefig``) as ``fmt`` and write it to ``path`` atomically."""
    buffer = io.BytesIO()
    figure.savefig(buffer, format=fmt)
    return atomic_write_bytes(path, buffer.getvalue())


def remove_durably(path: str | os.PathLike[str]) -> bool:
    """Delete ``path`` (if it exists) and fsync its folder, so the deletion is on disk before whatever the
    caller writes next. Returns whether a file was deleted."""
    target = Path(path)
    try:
        target.unlink()
    except FileNotFoundError:
        return False
    _fsync_dir(target.parent)
    return True


def remove_stale_temp_files(folder: str | os.PathLike[str], target_pattern: str) -> list[Path]:
    """Delete the temporary files that :func:`atomic_write_bytes` left in ``folder`` when it was killed while
    writing a file whose name matches the regular expression ``target_pattern`` (full match). Only files of
    exactly that form are touched. Call it when no writer is active in ``folder`` (e.g. when a run starts).
    Returns the deleted paths."""
    root = Path(folder)
    if not root.is_dir():
        return []
    temp = re.compile(rf"{re.escape(TEMP_PREFIX)}(?:{target_pattern})\.{_TEMP_RANDOM}{re.escape(TEMP_SUFFIX)}")
    removed = [child for child in sorted(root.iterdir())
               if temp.fullmatch(child.name) and child.is_file() and not child.is_symlink()]
    for child in removed:
        child.unlink(missing_ok=True)
    return removed
