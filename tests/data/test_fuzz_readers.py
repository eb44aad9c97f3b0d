"""Fuzzing every public reader of ``acfnet.data``, and bounding their memory on small malformed files.

Each check runs ``python -m tests.data.fuzz_readers`` in a fresh process: a decoder that crashes the
interpreter fails the test instead of killing pytest, and the memory numbers are that process's own.

* ``test_fuzz_every_reader``: ``$ACFNET_FUZZ_EXAMPLES`` mutated inputs (default 3000, a few seconds);
  the only outcomes allowed are a result of the documented shape and dtype, or a DataError naming the file.
* ``test_no_reader_peaks_above_256_mb_on_small_malformed_files``: every bomb of ``bomb_cases`` and 60 fuzz
  inputs per reader, each read's peak resident memory measured on its own (``VmHWM`` reset before each).
* ``test_apng_that_crashed_opencv_is_refused``: a 472-byte animated PNG found by the fuzzer that made
  OpenCV 5.1 segfault.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
MALFORMED = Path(__file__).resolve().parent / "malformed"
FUZZ_EXAMPLES = int(os.environ.get("ACFNET_FUZZ_EXAMPLES", "3000"))
PEAK_LIMIT_MB = 256.0


def _python(*args: str, timeout: float) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run(
        [sys.executable, *args], cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout, check=False
    )


def test_fuzz_every_reader(tmp_path):
    report_path = tmp_path / "fuzz.json"
    run = _python(
        "-m", "tests.data.fuzz_readers", "--examples", str(FUZZ_EXAMPLES), "--seed", "0",
        "--json", str(report_path), "--keep-failures", str(tmp_path / "failures"),
        timeout=120 + FUZZ_EXAMPLES / 50,
    )  # fmt: skip
    assert run.returncode in (0, 1), f"the fuzzer itself crashed (exit {run.returncode}): {run.stderr[-2000:]}"
    report = json.loads(report_path.read_text())
    assert report["failures"] == 0, json.dumps(report["first_failures"], indent=1)
    assert run.returncode == 0
    outcomes = report["outcomes"]
    assert len(outcomes) == 11  # every public reader
    assert sum(sum(counts.values()) for counts in outcomes.values()) == FUZZ_EXAMPLES
    if FUZZ_EXAMPLES >= 2000:
        # The mutations must both break files and leave some readable: else the fuzzer tests nothing.
        for target, counts in outcomes.items():
            assert counts.get("ok", 0) > 0 and counts.get("DataError", 0) > 0, (target, counts)


@pytest.fixture(scope="module")
def memory_report(tmp_path_factory: pytest.TempPathFactory) -> dict:
    report_path = tmp_path_factory.mktemp("memory") / "memory.json"
    run = _python("-m", "tests.data.fuzz_readers", "--memory", "60", "--json", str(report_path), timeout=300)
    assert run.returncode == 0, f"exit {run.returncode}: {run.stderr[-2000:]}"
    return json.loads(report_path.read_text())


def test_no_reader_peaks_above_256_mb_on_small_malformed_files(memory_report):
    assert len(memory_report["worst_per_target"]) == 11
    assert all(count >= 60 for count in memory_report["inputs_per_target"].values())
    too_big = {
        target: (row["label"], row["peak_mb"])
        for target, row in memory_report["worst_per_target"].items()
        if row["peak_mb"] > PEAK_LIMIT_MB
    }
    assert not too_big, f"peak resident memory above {PEAK_LIMIT_MB} MB: {too_big}"


def test_bombs_are_refused_quickly(memory_report):
    """Every bomb gives a DataError (the 900 kB split list is valid and read), each in well under a second."""
    bombs = memory_report["bombs"]
    assert len(bombs) >= 40 and not memory_report["failures"], memory_report["failures"]
    for row in bombs:
        expected = "ok" if row["target"] == "read_split_file" else "DataError"
        assert row["outcome"] == expected, row
        assert row["seconds"] < 1.0, row  # OpenCV took 5 s for the 8192x8192 animated PNG


def test_apng_that_crashed_opencv_is_refused():
    path = MALFORMED / "apng_crashes_opencv.png"
    code = (
        "import sys\nfrom acfnet.data.io import read_image\nfrom acfnet.errors import DataError\n"
        f"try:\n    read_image({str(path)!r})\nexcept DataError as exc:\n    print('DataError:', exc)\n"
    )
    run = _python("-c", code, timeout=120)
    assert run.returncode == 0, f"exit {run.returncode} (-11 is a segfault inside OpenCV): {run.stderr[-1000:]}"
    assert run.stdout.startswith(f"DataError: image {path}")
