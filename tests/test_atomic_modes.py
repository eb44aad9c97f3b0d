"""Atomic writes give the file mode a plain write would: the umask is honoured, an existing file keeps its mode."""

from __future__ import annotations

import os
import stat

import pytest

from acfnet.atomic import atomic_write_bytes, atomic_write_text, current_umask


@pytest.fixture
def umask():
    """Set the process umask for one test and restore it."""
    saved = os.umask(0o022)
    os.umask(saved)

    def set_mask(mask: int) -> None:
        os.umask(mask)

    yield set_mask
    os.umask(saved)


@pytest.mark.parametrize("mask", [0o022, 0o002, 0o077])
def test_a_new_file_gets_0666_less_the_umask(tmp_path, umask, mask):
    umask(mask)
    assert current_umask() == mask
    target = atomic_write_text(tmp_path / "report.md", "hello")
    assert stat.S_IMODE(target.stat().st_mode) == 0o666 & ~mask
    # what a plain write gives, for comparison
    plain = tmp_path / "plain.md"
    plain.write_text("hello")
    assert stat.S_IMODE(target.stat().st_mode) == stat.S_IMODE(plain.stat().st_mode)


def test_teammates_can_read_results_under_the_usual_umask(tmp_path, umask):
    umask(0o022)
    target = atomic_write_bytes(tmp_path / "best.pt", b"\0" * 8)
    assert target.stat().st_mode & stat.S_IRGRP and target.stat().st_mode & stat.S_IROTH


def test_an_existing_file_keeps_its_mode(tmp_path, umask):
    umask(0o022)
    target = tmp_path / "metrics.jsonl"
    target.write_text("old")
    target.chmod(0o640)
    atomic_write_text(target, "new")
    assert stat.S_IMODE(target.stat().st_mode) == 0o640 and target.read_text() == "new"
