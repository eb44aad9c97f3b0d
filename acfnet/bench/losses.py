"""``python -m acfnet.bench losses``: the stereo focal loss with its labels, and one output's Eq. 7.

Compares, in the same run, the production :func:`acfnet.functional.stereo_focal_loss` (banded, closed-form
backward) with the straightforward composition of torch ops
:func:`acfnet.reference.torch_composed.stereo_focal_loss_composed` (``focal``), and the training objective's
:func:`acfnet.objective.output.fused_output_loss` with the composed
:func:`acfnet.reference.torch_composed.output_loss` of the adaptive variant (``output``; the σ map is then a confidence
logit), at D = 192, 256×512, batch 1 and 3 (CPU, and CUDA when present). Each case runs in a fresh subprocess;
peak memory beyond the inputs is the resident-set high-water mark (CPU) or ``max_memory_allocated`` (CUDA)
after the inputs exist, reported in bytes and in volumes (one volume = B×D×H×W float32), the cost gradient
included. Prints a Markdown table and writes JSON.
"""

from __future__ import annotations

import argparse
import itertools
from collections.abc import Callable
from typing import Any

import torch

from acfnet.atomic import atomic_write_json
from acfnet.bench.common import format_table, machine_info, run_case_subprocess, synchronize, time_and_peak
from acfnet.functional import stereo_focal_loss
from acfnet.objective.output import fused_output_loss
from acfnet.reference import torch_composed

#: (loss, implementation) → callable(cost, gt, sigma-or-logit, alpha). "focal": Eq. 6 with a σ map; "output":
#: the adaptive Eq. 7 of one output (soft argmin, smooth L1, focal loss with σ from the logit, confidence).
IMPLS: dict[tuple[str, str], Callable[[torch.Tensor, torch.Tensor, torch.Tensor, float], torch.Tensor]] = {
    ("focal", "fused"): stereo_focal_loss, ("focal", "composed"): torch_composed.stereo_focal_loss_composed,
    ("output", "fused"): lambda cost, gt, logit, alpha: fused_output_loss(
        cost, gt, variant="adaptive", alpha=alpha, confidence_logit=logit)[0],
    ("output", "composed"): lambda cost, gt, logit, alpha: torch_composed.output_loss(
        cost, gt, variant="adaptive", alpha=alpha, confidence_logit=logit)["total"],
}
LOSSES = ("focal", "output")


def run_case(case: dict[str, Any]) -> dict[str, Any]:
    """One (impl, device, batch, D, H, W) case: time forward + backward, measure peak memory."""
    torch.manual_seed(0)
    torch.set_num_threads(case.get("threads") or torch.get_num_threads())
    device, b, d, h, w = case["device"], case["batch"], case["max_disp"], case["height"], case["width"]
    fn = IMPLS[(case.get("loss", "focal"), case["impl"])]
    # In place: a temporary volume here would raise the resident-set high-water mark before the baseline is
    # read and hide up to one volume of the case's own peak.
    cost = torch.randn(b, d, h, w, device=device).mul_(3).requires_grad_(True)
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
    timing, peak = time_and_peak(step, device, case["repeat"], over_allocated=True)
    volume = b * d * h * w * 4
    return {**case, **timing, "peak_extra_bytes": peak, "peak_extra_volumes": peak / volume}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(prog="python -m acfnet.bench losses", description=__doc__.splitlines()[0])
    parser.add_argument("--devices", nargs="*", default=None, help="default: cpu, and cuda when available")
    parser.add_argument("--batches", nargs="*", type=int, default=[1, 3])
    parser.add_argument("--max-disp", type=int, default=192)
    parser.add_argument("--size", nargs=2, type=int, default=[256, 512], metavar=("H", "W"))
    parser.add_argument("--alpha", type=float, default=5.0)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None, help="torch threads on CPU (default: torch's)")
    parser.add_argument("--quick", action="store_true", help="tiny sizes: checks the benchmark runs")
    parser.add_argument("--json", default="bench-losses.json", help="where to write the results")
    parser.add_argument("--losses", nargs="*", choices=LOSSES, default=list(LOSSES),
                        help="focal: Eq. 6 fused vs composed; output: fused_output_loss vs composed output_loss")
    args = parser.parse_args(argv)
    devices = args.devices or (["cpu", "cuda"] if torch.cuda.is_available() else ["cpu"])
    d, (h, w) = args.max_disp, args.size
    if args.quick:
        d, h, w, args.repeat = 48, 32, 64, 1
    rows = []
    for device, loss, b in itertools.product(devices, args.losses, args.batches):
        for impl in ("composed", "fused"):
            case = {"loss": loss, "impl": impl, "device": device, "batch": b, "max_disp": d, "height": h,
                    "width": w, "alpha": args.alpha, "repeat": args.repeat, "threads": args.threads}
            rows.append(run_case_subprocess("acfnet.bench.losses:run_case", case))
        composed, fused = rows[-2], rows[-1]
        if "error" not in composed and "error" not in fused:
            fused["speedup_vs_composed"] = composed["median_s"] / fused["median_s"]
            fused["memory_ratio_vs_composed"] = fused["peak_extra_bytes"] / max(1, composed["peak_extra_bytes"])
    for r in rows:
        r["peak_extra_mb"] = r.get("peak_extra_bytes", 0) / 2**20
    payload = {"benchmark": "stereo focal loss (Eq. 6) and adaptive per-output loss (Eq. 7), fwd+bwd with labels",
               "machine": {**machine_info(devices[0]), "torch_threads": args.threads or torch.get_num_threads()},
               "results": rows}
    cols = [("device", "device"), ("loss", "loss"), ("batch", "B"), ("impl", "impl"), ("median_s", "time [s]"),
            ("peak_extra_mb", "peak extra [MB]"), ("peak_extra_volumes", "peak extra [volumes]"),
            ("speedup_vs_composed", "speed-up"), ("memory_ratio_vs_composed", "memory ratio"), ("error", "error")]
    print(f"focal = stereo focal loss + labels (Eq. 6, σ map); output = adaptive Eq. 7 of one output (soft argmin, "
          f"smooth L1, focal, confidence); forward + backward, D={d}, {h}x{w}, alpha={args.alpha}")
    machine = payload["machine"]
    print(f"machine: {machine['cpu']}, {machine['torch_threads']} torch threads, torch {machine['torch']}"
          + (f", GPU {machine['gpu']}" if "gpu" in machine else ""))
    print(format_table(rows, cols))
    print(f"wrote {atomic_write_json(args.json, payload)}")
    return payload

