"""The one "run a benchmark case in a fresh process" harness (acfnet.bench.common.run_case_subprocess)."""

from __future__ import annotations

from acfnet.bench.common import run_case_subprocess

TINY = {"impl": "FastDeconvUpsample", "shape": [1, 1, 2, 3, 4], "precision": "fp32", "backward": True,
        "repeat": 1, "threads": 1}


def test_a_case_runs_in_another_process_and_returns_its_result() -> None:
    row = run_case_subprocess("acfnet.bench.upsample:run_case", TINY, timeout=300)
    assert "error" not in row, row
    assert row["best_s"] > 0 and row["median_s"] >= row["best_s"] and row["peak_rss_growth_mib"] >= 0


def test_a_failing_case_gives_the_case_back_with_the_error() -> None:
    case = {"impl": "FastDeconvUpsample", "shape": [1, 1, 2, 3], "precision": "fp32", "backward": False,
            "repeat": 1}
    row = run_case_subprocess("acfnet.bench.upsample:run_case", case, timeout=300)
    assert row["shape"] == [1, 1, 2, 3] and row["impl"] == "FastDeconvUpsample"
    assert row["error"].startswith("subprocess failed (rc 1):")
    assert any("Error" in line for line in row["stderr_tail"])
