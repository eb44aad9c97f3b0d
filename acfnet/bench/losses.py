"""``python -m acfnet.bench losses``: the stereo focal loss with its labels, forward + backward.

Compares the production :func:`acfnet.functional.stereo_focal_loss` (banded, closed-form backward) with the
straightforward composition of torch ops :func:`acfnet.functional.stereo_focal_loss_composed`, in the same
run, at D = 192, 256×512, batch 1 and 3 (CPU, and CUDA when present). Each case runs in a fresh subprocess;
peak memory beyond the inputs is the resident-set high-water mark (CPU) or ``max_memory_allocated`` (CUDA)
after the inputs exist, reported in bytes and in volumes (one volume = B×D×H×W float32), the cost gradient
included. Prints a Markdown table and writes JSON.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

import torch

from acfnet import functional as F
from acfnet.bench.common import (
    format_table,
    machine_info,
    max_rss_bytes,
    run_case_subprocess,
    synchronize,
    time_fn,
    write_json,
)

IMPLS = {"fused": F.stereo_focal_loss, "composed": F.stereo_focal_loss_composed}


def run_case(case: dict[str, Any]) -> dict[str, Any]:
    """One (impl, device, batch, D, H, W) case: time forward + backward, measure peak memory."""
    torch.manual_seed(0)
    torch.set_num_threads(case.get("threads") or torch.get_num_threads())
    device, b, d, h, w = case["device"], case["batch"], case["max_disp"], case["height"], case["width"]
    fn = IMPLS[case["impl"]]
    cost = (3 * torch.randn(b, d, h, w, device=device)).requires_grad_(True)
    gt = torch.rand(b, h, w, device=device) * (d - 1)
    gt[:, : h // 8] = float("nan")  # some unknown pixels, as in real data
    sigma = (1.0 + torch.rand(b, h, w, device=device)).requires_grad_(True)  # adaptive σ ∈ [1, 2]
    synchronize(device)

    def step() -> None:
        cost.grad = None
        sigma.grad = None
        loss = fn(cost, gt, sigma, case["alpha"])
        loss.backward()

    # Touch every code path once on a tiny problem, so lazy initialisation is not counted as the case's memory.
    tiny = (3 * torch.randn(1, d, 4, 8, device=device)).requires_grad_(True)
    fn(tiny, torch.rand(1, 4, 8, device=device) * (d - 1), torch.ones(1, 4, 8, device=device), case["alpha"]).backward()
    del tiny
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
    else:
        base = max_rss_bytes()
    timing = time_fn(step, device, repeat=case["repeat"], warmup=1)
    peak = (torch.cuda.max_memory_allocated() if device.startswith("cuda") else max_rss_bytes()) - base
    volume = b * d * h * w * 4
    return {**case, **timing, "peak_extra_bytes": peak, "peak_extra_volumes": peak / volume}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(prog="python -m acfnet.bench losses", description=__doc__.splitlines()[0])
    parser.add_argument("--case", help=argparse.SUPPRESS)
    parser.add_argument("--devices", nargs="*", default=None, help="default: cpu, and cuda when available")
    parser.add_argument("--batches", nargs="*", type=int, default=[1, 3])
    parser.add_argument("--max-disp", type=int, default=192)
    parser.add_argument("--size", nargs=2, type=int, default=[256, 512], metavar=("H", "W"))
    parser.add_argument("--alpha", type=float, default=5.0)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None, help="torch threads on CPU (default: torch's)")
    parser.add_argument("--quick", action="store_true", help="tiny sizes: checks the benchmark runs")
    parser.add_argument("--json", default="bench-losses.json", help="where to write the results")
    args = parser.parse_args(argv)
    if args.case:
        print(json.dumps(run_case(json.loads(args.case))))
        return {}
    devices = args.devices or (["cpu", "cuda"] if torch.cuda.is_available() else ["cpu"])
    d, (h, w) = args.max_disp, args.size
    if args.quick:
        d, h, w, args.repeat = 48, 32, 64, 1
    rows = []
    for device in devices:
        for b in args.batches:
            for impl in ("composed", "fused"):
                case = {"impl": impl, "device": device, "batch": b, "max_disp": d, "height": h, "width": w,
                        "alpha": args.alpha, "repeat": args.repeat, "threads": args.threads}
                rows.append(run_case_subprocess("acfnet.bench.losses", case))
            composed, fused = rows[-2], rows[-1]
            if "error" not in composed and "error" not in fused:
                fused["speedup_vs_composed"] = composed["median_s"] / fused["median_s"]
                fused["memory_ratio_vs_composed"] = fused["peak_extra_bytes"] / max(1, composed["peak_extra_bytes"])
    for r in rows:
        r["peak_extra_mb"] = r.get("peak_extra_bytes", 0) / 2**20
    payload = {"benchmark": "stereo_focal_loss fwd+bwd with labels", "machine": machine_info(devices[0]),
               "results": rows}
    cols = [("device", "device"), ("batch", "B"), ("impl", "impl"), ("median_s", "time [s]"),
            ("peak_extra_mb", "peak extra [MB]"), ("peak_extra_volumes", "peak extra [volumes]"),
            ("speedup_vs_composed", "speed-up"), ("memory_ratio_vs_composed", "memory ratio"), ("error", "error")]
    print(f"stereo focal loss + labels, forward + backward, D={d}, {h}x{w}, alpha={args.alpha}")
    print(f"machine: {payload['machine']['cpu']}, {payload['machine']['torch_threads']} torch threads, "
          f"torch {payload['machine']['torch']}" + (f", GPU {payload['machine'].get('gpu')}" if "gpu" in
                                                    payload["machine"] else ""))
    print(format_table(rows, cols))
    print(f"wrote {write_json(payload, args.json)}")
    return payload


if __name__ == "__main__":
    main()
