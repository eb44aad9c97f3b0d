"""Smoke test of ``python -m acfnet.bench model`` pieces, in-process at a tiny size."""

from __future__ import annotations

import argparse

import pytest

from acfnet.bench.model import QUICK_MODEL, _parse_cases, run_case, run_cost_volume, summarise


def _spec(variant: str, mode: str) -> dict:
    return {"variant": variant, "precision": "fp32", "mode": mode, "device": "cpu", "size": [32, 64],
            "model": dict(QUICK_MODEL), "repeat": 1, "warmup": 0, "threads": None, "flops": True,
            "train_path": "eager"}


def test_cases_and_ratios() -> None:
    results = [run_case(_spec("baseline", "infer")), run_case(_spec("adaptive", "train1"))]
    assert results[0]["parameters"] < results[1]["parameters"]
    assert all(r["median_s"] > 0 and r["flops"] > 0 for r in results)
    # FLOPs are counted on the plain path; the result names the path that was timed
    assert results[0]["train_path"] is None and results[1]["train_path"] == "eager"
    results.append(run_case(_spec("baseline", "train1")))
    ratios = summarise(results)
    assert set(ratios) == {"adaptive/baseline fp32 train1"}
    cv = run_cost_volume({"device": "cpu", "size": [32, 64], "channels": 4, "max_disp": 16, "repeat": 1,
                          "warmup": 0, "threads": None})
    assert cv["loop_over_vectorised"] > 0 and cv["num_disp"] == 4
    assert cv["loop_over_vectorised_cl"] > 0 and cv["vectorised_cl_train_s"] > 0


def test_case_parsing() -> None:
    assert len(_parse_cases("*:*:*")) == 18
    assert _parse_cases("adaptive:bf16:train1,adaptive:*:train1") == [
        ("adaptive", "bf16", "train1"), ("adaptive", "fp32", "train1")]
    with pytest.raises(argparse.ArgumentTypeError, match="not in"):
        _parse_cases("fancy:fp32:infer")


def test_rounds_are_merged_per_case() -> None:
    from acfnet.bench.model import merge_rounds

    runs = [{"variant": "adaptive", "times_s": [3.0, 1.0], "median_s": 2.0, "peak_mib": 10.0},
            {"variant": "adaptive", "times_s": [5.0, 4.0], "median_s": 4.5, "peak_mib": 12.0},
            {"variant": "adaptive", "error": "killed"}]
    merged = merge_rounds(runs)
    assert merged["median_s"] == 3.5 and merged["min_s"] == 1.0 and merged["peak_mib"] == 12.0
    assert merged["rounds"] == 2 and merged["round_medians_s"] == [2.0, 4.5]
    assert merge_rounds([{"error": "x"}]) == {"error": "x"}
