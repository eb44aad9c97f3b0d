"""Smoke test of ``python -m acfnet.bench losses``: every (loss, implementation) case runs in-process at a tiny
size and reports a time and a peak; the pairs compute the same value."""

from __future__ import annotations

import pytest
import torch

from acfnet.bench.losses import IMPLS, LOSSES, main, run_case


@pytest.mark.parametrize("loss", LOSSES)
def test_every_case_runs_and_the_pair_agrees(loss: str) -> None:
    rows = []
    for impl in ("composed", "fused"):
        rows.append(run_case({"loss": loss, "impl": impl, "device": "cpu", "batch": 1, "max_disp": 12,
                              "height": 8, "width": 16, "alpha": 5.0, "repeat": 1, "threads": 1}))
    for row in rows:
        assert row["median_s"] > 0 and row["peak_extra_bytes"] >= 0
    cost = 3 * torch.randn(2, 12, 4, 6, dtype=torch.float64)
    gt = torch.rand(2, 4, 6, dtype=torch.float64) * 11
    third = 1.0 + torch.rand(2, 4, 6, dtype=torch.float64)  # σ map (focal) or confidence logit (output)
    values = [IMPLS[(loss, impl)](cost, gt, third, 5.0) for impl in ("composed", "fused")]
    torch.testing.assert_close(values[0], values[1], rtol=1e-10, atol=1e-12)


def test_the_report_names_the_threads_the_cases_ran_with(tmp_path, capsys) -> None:
    """``--threads N`` sets the cases' torch threads; the header and the JSON must say N, not the parent's count."""
    threads = torch.get_num_threads() + 1
    payload = main(["--quick", "--losses", "focal", "--threads", str(threads), "--json", str(tmp_path / "b.json")])
    assert payload["machine"]["torch_threads"] == threads
    assert f"{threads} torch threads" in capsys.readouterr().out
