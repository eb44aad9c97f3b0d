"""``python -m acfnet.bench upsample``: ``FastDeconvUpsample`` against ``nn.ConvTranspose3d`` (CPU).

Both compute the same ×4 learned upsampling ``[B, 1, d, h, w] -> [B, 1, 4d, 4h, 4w]``
(:mod:`acfnet.models.upsample`). Each (implementation, precision) runs in a fresh process
(:func:`acfnet.bench.common.run_case_subprocess`), so the peak-RSS figure (growth of ``ru_maxrss`` over the
process baseline, i.e. the run's peak extra memory) is its own. The printed ratios are ConvTranspose3d / Fast;
timings on a shared CPU are indicative, the ratios from one run are what count. Recorded results:
``docs/performance.md`` and ``docs/notes/upsample-measurements.md``.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from typing import Any

import torch
from torch import nn

from acfnet.bench.common import run_case_subprocess, time_and_peak
from acfnet.models.upsample import FastDeconvUpsample

IMPLS = ("FastDeconvUpsample", "ConvTranspose3d")


def run_case(case: dict[str, Any]) -> dict[str, Any]:
    """Time one ``case`` = ``{impl, shape [B, 1, d, h, w], precision "fp32"|"bf16", backward, repeat, threads}``
    in this process; returns seconds (best and median over ``repeat`` runs after one warm-up) and the peak RSS
    growth in MiB."""
    if case.get("threads"):
        torch.set_num_threads(int(case["threads"]))
    torch.manual_seed(0)
    module: nn.Module = (nn.ConvTranspose3d(1, 1, 8, stride=4, padding=2, bias=False)
                         if case["impl"] == "ConvTranspose3d" else FastDeconvUpsample())
    backward = bool(case["backward"])
    x = torch.randn(*case["shape"], requires_grad=backward)

    def step() -> None:
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=case["precision"] == "bf16"), \
                torch.set_grad_enabled(backward):
            out = module(x)
        if backward:
            out.float().sum().backward()

    timing, peak = time_and_peak(step, "cpu", int(case["repeat"]))
    return {"best_s": timing["min_s"], "median_s": timing["median_s"], "peak_rss_growth_mib": peak / 2**20}


def benchmark_upsample(shape: Sequence[int] = (1, 1, 48, 64, 128), repeat: int = 3, backward: bool = False,
                       precisions: Sequence[str] = ("fp32", "bf16"), threads: int | None = None) -> list[dict]:
    """Both implementations on an input of ``shape`` ``[B, 1, d, h, w]``, per precision, each in a fresh process.

    ``backward``: time forward + backward (of ``out.sum()``) instead of forward under ``no_grad``. Prints one
    line per precision with the ratios ConvTranspose3d / Fast and returns the rows.
    """
    rows = []
    for precision in precisions:
        pair = {}
        for impl in IMPLS:
            case = {"impl": impl, "shape": list(shape), "precision": precision, "backward": backward,
                    "repeat": int(repeat), "threads": threads}
            result = run_case_subprocess("acfnet.bench.upsample:run_case", case)
            if "error" in result:
                tail = "\n".join(result["stderr_tail"])
                raise RuntimeError(f"benchmark case {impl} ({precision}) failed: {result['error']}\n{tail}")
            pair[impl] = result
        fast, ref = pair["FastDeconvUpsample"], pair["ConvTranspose3d"]
        row = {"shape": list(shape), "precision": precision, "mode": "fwd+bwd" if backward else "fwd",
               "fast": fast, "ConvTranspose3d": ref,
               "time_ratio": ref["best_s"] / fast["best_s"],
               "memory_ratio": ref["peak_rss_growth_mib"] / max(fast["peak_rss_growth_mib"], 1e-9)}
        rows.append(row)
        print(f"{row['mode']:8s} {precision:5s} in={list(shape)}  fast {fast['best_s']:.3f}s "
              f"{fast['peak_rss_growth_mib']:.0f} MiB | ConvTranspose3d {ref['best_s']:.3f}s "
              f"{ref['peak_rss_growth_mib']:.0f} MiB | ×{row['time_ratio']:.1f} time, "
              f"×{row['memory_ratio']:.1f} memory", flush=True)
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m acfnet.bench upsample",
                                     description="Micro-benchmark FastDeconvUpsample vs nn.ConvTranspose3d.")
    parser.add_argument("--shape", type=int, nargs=5, default=None, metavar=("B", "C", "d", "h", "w"),
                        help="one input shape [B, 1, d, h, w]; default: the two documented cases")
    parser.add_argument("--backward", action="store_true", help="with --shape: time forward + backward")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads in each run")
    args = parser.parse_args(argv)
    if args.shape is not None:
        benchmark_upsample(args.shape, args.repeat, args.backward, threads=args.threads)
        return 0
    print("inference, full 192x384x1248 output (forward, no_grad):")
    benchmark_upsample((1, 1, 48, 96, 312), args.repeat, backward=False, threads=args.threads)
    print("training crop 192x256x512 output (forward + backward):")
    benchmark_upsample((1, 1, 48, 64, 128), args.repeat, backward=True, threads=args.threads)
    return 0

