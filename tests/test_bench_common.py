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


def test_time_and_peak_on_cuda_reads_the_allocator_around_the_timed_runs(monkeypatch) -> None:
    """The CUDA branch without a GPU: the peak is max_memory_allocated after the reset, less the bytes allocated
    before the runs only with over_allocated."""
    import torch

    from acfnet.bench.common import time_and_peak

    calls: list[str] = []
    monkeypatch.setattr(torch.cuda, "synchronize", lambda device=None: None)
    monkeypatch.setattr(torch.cuda, "reset_peak_memory_stats", lambda device=None: calls.append(f"reset {device}"))
    monkeypatch.setattr(torch.cuda, "memory_allocated", lambda device=None: 100)
    monkeypatch.setattr(torch.cuda, "max_memory_allocated", lambda device=None: 1000)
    timing, peak = time_and_peak(lambda: calls.append("run"), "cuda:0", repeat=2, warmup=1)
    assert peak == 1000 and calls == ["reset cuda:0", "run", "run", "run"] and len(timing["times_s"]) == 2
    assert time_and_peak(lambda: None, "cuda", repeat=1, over_allocated=True)[1] == 900
