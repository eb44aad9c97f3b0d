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
