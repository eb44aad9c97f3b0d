"""``python -m acfnet.bench model``: latency, training-step time, peak memory, parameters and FLOPs.

Cases ``variant:precision:mode`` (``--cases``; ``infer`` at 384×1248 batch 1, ``train1`` / ``train3`` at 256×512
batch 1 / 3), PSMNet backbone, paper widths, ``max_disp`` 192, each in a fresh subprocess
(:func:`~acfnet.bench.common.run_case_subprocess`: one case's allocations cannot hide another's); and the
concatenation cost volume, vectorised vs the official per-disparity loop. How each figure is measured:
docs/model.md, "Benchmark". Timings on a shared machine are indicative; compare ratios from one run, on one device.
"""

from __future__ import annotations

import argparse
import itertools
import statistics
import sys
from collections.abc import Sequence
from functools import partial
from pathlib import Path
from typing import Any

import torch

from acfnet.atomic import atomic_write_json
from acfnet.bench.common import machine_info, run_case_subprocess, time_and_peak, time_fn

VARIANTS = ("baseline", "uniform", "adaptive")
PRECISIONS = ("fp32", "bf16")
MODES = ("infer", "train1", "train3")
FULL_SIZES = {"infer": (384, 1248), "train": (256, 512)}
QUICK_SIZES = {"infer": (32, 64), "train": (32, 64)}
#: --quick's default cases (every variant in fp32, adaptive in bf16: all ratios have both of their terms).
QUICK_CASES = "*:fp32:infer,*:fp32:train1,baseline:bf16:infer,adaptive:bf16:infer,adaptive:bf16:train1"
QUICK_MODEL = {"max_disp": 16, "feature_channels": 4, "agg_channels": 4, "cenet_channels": 4,
               "spp_pools": [4, 2, 1], "res_blocks": [1, 1, 1, 1]}


# ------------------------------------------------------------------------------------------------ one case
def run_case(spec: dict[str, Any]) -> dict[str, Any]:
    """Run one case in this process (called in the subprocess); returns its measurements."""
    from acfnet.engine.step import EagerHeadStep, PlainStep
    from acfnet.models.config import ModelConfig
    from acfnet.models.stereo import build_model, count_parameters, prepare_model
    from acfnet.objective import AcfLoss, LossConfig
    from acfnet.precision import autocast

    if spec.get("threads"):
        torch.set_num_threads(int(spec["threads"]))
    device = torch.device(spec["device"])
    torch.manual_seed(0)
    cfg = ModelConfig(**dict(spec["model"], variant=spec["variant"]))
    model = prepare_model(build_model(cfg), device)
    loss_fn = AcfLoss(LossConfig(), cfg)
    plain_step, eager_step = PlainStep(model, loss_fn), EagerHeadStep(model, loss_fn)  # type: ignore[arg-type]
    mode, precision = spec["mode"], spec["precision"]
    batch = 1 if mode == "infer" else int(mode[len("train"):])
    height, width = spec["size"]
    gen = torch.Generator().manual_seed(0)
    left = torch.randn(batch, 3, height, width, generator=gen).to(device)
    right = torch.randn(batch, 3, height, width, generator=gen).to(device)
    gt = (torch.rand(batch, height, width, generator=gen) * (cfg.max_disp - 1)).to(device)
    optimizer = torch.optim.RMSprop(model.parameters(), lr=1e-3)
    plain = spec.get("train_path", "eager") == "plain"

    def step() -> None:
        nonlocal plain
        if mode == "infer":
            with torch.no_grad(), autocast(precision, device.type):
                model(left, right, keep_cost=False)
            return
        optimizer.zero_grad(set_to_none=True)
        with autocast(precision, device.type):
            total, _ = (plain_step if plain else eager_step)(left, right, gt)
        total.backward()
        optimizer.step()

    model.train(mode != "infer")
    timing, peak = time_and_peak(step, spec["device"], spec["repeat"], spec["warmup"])
    memory_kind = "cuda max_memory_allocated" if device.type == "cuda" else "cpu ru_maxrss growth"
    train_path = None if mode == "infer" else ("plain" if plain else "eager")  # the timed path, not the counted one
    flops = None
    if spec.get("flops", True):
        from torch.utils.flop_counter import FlopCounterMode

        # FlopCounterMode's module hooks cannot run inside the autograd.grad of EagerHeadStep; the plain
        # path executes the same operations, so training FLOPs are counted on it.
        plain = True
        counter = FlopCounterMode(display=False)
        with counter:
            step()
        flops = int(counter.get_total_flops())
    return {
        "variant": spec["variant"], "precision": precision, "mode": mode, "batch": batch,
        "size": [height, width], "device": str(device), "median_s": timing["median_s"],
        "min_s": timing["min_s"], "times_s": timing["times_s"], "peak_mib": peak / 2**20, "memory_kind": memory_kind,
        "parameters": count_parameters(model), "flops": flops, "upsample": cfg.upsample_mode,
        "train_path": train_path,
    }


def run_cost_volume(spec: dict[str, Any]) -> dict[str, Any]:
    """Vectorised vs per-disparity-loop cost volume at 1/4 resolution: forward (no grad), forward + backward."""
    from acfnet.models.cost_volume import concat_cost_volume, concat_cost_volume_loop

    if spec.get("threads"):
        torch.set_num_threads(int(spec["threads"]))
    device = torch.device(spec["device"])
    height, width = spec["size"]
    channels, num_disp = spec["channels"], spec["max_disp"] // 4
    left = torch.randn(1, channels, height // 4, width // 4, device=device)
    right = torch.randn_like(left)
    result: dict[str, Any] = {"shape": [1, channels, height // 4, width // 4], "num_disp": num_disp}
    # contiguous volumes, and the channels_last_3d volume the paper configuration builds (the loop then
    # needs a layout change)
    impls = {"vectorised": concat_cost_volume, "loop": concat_cost_volume_loop,
             "vectorised_cl": partial(concat_cost_volume, memory_format=torch.channels_last_3d),
             "loop_cl": lambda *args: concat_cost_volume_loop(*args).contiguous(memory_format=torch.channels_last_3d)}
    timing = (spec["device"], spec["repeat"], spec["warmup"])
    for name, fn in impls.items():
        with torch.no_grad():
            result[f"{name}_s"] = time_fn(lambda fn=fn: fn(left, right, num_disp), *timing)["median_s"]
        # forward + backward (training): the gradient flows back into both feature maps
        feats = [left.clone().requires_grad_(True), right.clone().requires_grad_(True)]
        grad = torch.randn(1, 2 * channels, num_disp, height // 4, width // 4, device=device)
        train = lambda fn=fn, feats=feats, grad=grad: fn(*feats, num_disp).backward(grad)  # noqa: E731
        result[f"{name}_train_s"] = time_fn(train, *timing)["median_s"]
    for suffix in ("", "_train", "_cl", "_cl_train"):
        loop, vectorised = result[f"loop{suffix}_s"], result[f"vectorised{suffix}_s"]
        result[f"loop_over_vectorised{suffix}"] = loop / max(vectorised, 1e-12)
    return result


# ------------------------------------------------------------------------------------------------ driver
def _parse_size(text: str) -> tuple[int, int]:
    try:
        height, width = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must look like 384x1248, got {text!r}") from None
    return height, width


def _parse_cases(text: str) -> list[tuple[str, str, str]]:
    """``variant:precision:mode`` items, comma separated, ``*`` as a wildcard (``adaptive:*:infer``)."""
    cases: list[tuple[str, str, str]] = []
    for item in text.split(","):
        parts = item.strip().split(":")
        if len(parts) != 3:
            raise argparse.ArgumentTypeError(f"case {item!r}: use variant:precision:mode, e.g. adaptive:bf16:train1")
        choices = list(zip(parts, (VARIANTS, PRECISIONS, MODES)))
        for part, allowed in choices:
            if part != "*" and part not in allowed:
                raise argparse.ArgumentTypeError(f"case {item!r}: {part!r} not in {', '.join(allowed)} (or *)")
        cases += itertools.product(*(allowed if part == "*" else (part,) for part, allowed in choices))
    return list(dict.fromkeys(cases))


def merge_rounds(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """One case's results over ``--rounds``: the median and min of all timed runs, the highest peak."""
    good = [r for r in runs if "error" not in r]
    if not good:
        return runs[0]
    merged = dict(good[0])
    times = [t for r in good for t in r["times_s"]]
    merged.update(times_s=times, median_s=statistics.median(times), min_s=min(times),
                  peak_mib=max(r["peak_mib"] for r in good), rounds=len(good),
                  round_medians_s=[r["median_s"] for r in good])
    return merged


def _ratios(row: dict[str, Any], base: dict[str, Any]) -> dict[str, float | None]:
    """``row``'s time and memory over ``base``'s (None where ``base``'s is not positive)."""
    return {what: row[key] / base[key] if base[key] > 0 else None
            for what, key in (("time", "median_s"), ("memory", "peak_mib"))}


def summarise(results: list[dict[str, Any]]) -> dict[str, Any]:
    """Ratios adaptive/baseline, uniform/baseline (per precision and mode) and bf16/fp32 (per variant, mode)."""
    index = {(r["variant"], r["precision"], r["mode"]): r for r in results if "error" not in r}
    ratios: dict[str, Any] = {}
    for (variant, precision, mode), row in index.items():
        base = index.get(("baseline", precision, mode))
        if variant != "baseline" and base is not None:
            ratios[f"{variant}/baseline {precision} {mode}"] = _ratios(row, base)
        fp32 = index.get((variant, "fp32", mode))
        if precision == "bf16" and fp32 is not None:
            ratios[f"{variant} bf16/fp32 {mode}"] = _ratios(row, fp32)
    return ratios


def _format_table(results: list[dict[str, Any]], ratios: dict[str, Any], cost_volume: dict[str, Any] | None
                  ) -> str:
    lines = [f"{'variant':9s} {'prec':5s} {'mode':6s} {'size':>9s} {'B':>2s} {'median s':>9s} {'min s':>8s} "
             f"{'peak MiB':>9s} {'params':>10s} {'GFLOP':>9s}"]
    for r in results:
        if "error" in r:
            lines.append(f"{r['variant']:9s} {r['precision']:5s} {r['mode']:6s} ERROR {r['error']}")
            continue
        gflop = "-" if r["flops"] is None else f"{r['flops'] / 1e9:.3f}"
        lines.append(f"{r['variant']:9s} {r['precision']:5s} {r['mode']:6s} {r['size'][0]:>4d}x{r['size'][1]:<4d} "
                     f"{r['batch']:>2d} {r['median_s']:9.4f} {r['min_s']:8.4f} {r['peak_mib']:9.1f} "
                     f"{r['parameters']:>10,d} {gflop:>9s}")
    if ratios:
        lines += ["", "ratios (same run): time, memory"]
        for key, value in sorted(ratios.items()):
            time_ratio, memory_ratio = ("-" if v is None else f"{v:.3f}" for v in (value["time"], value["memory"]))
            lines.append(f"  {key:34s} {time_ratio:>7s} {memory_ratio:>7s}")
    if cost_volume is not None and "error" not in cost_volume:
        lines += ["", f"cost volume {cost_volume['shape']} × {cost_volume['num_disp']} candidates "
                      "(loop / vectorised in parentheses):"]
        for suffix, layout in (("", "contiguous"), ("_cl", "channels_last_3d")):
            lines.append(
                f"  {layout:17s} forward: vectorised {cost_volume[f'vectorised{suffix}_s'] * 1e3:.2f} ms, loop "
                f"{cost_volume[f'loop{suffix}_s'] * 1e3:.2f} ms ({cost_volume[f'loop_over_vectorised{suffix}']:.2f}); "
                f"forward + backward: vectorised {cost_volume[f'vectorised{suffix}_train_s'] * 1e3:.2f} ms, loop "
                f"{cost_volume[f'loop{suffix}_train_s'] * 1e3:.2f} ms "
                f"({cost_volume[f'loop_over_vectorised{suffix}_train']:.2f})")
    return "\n".join(lines)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m acfnet.bench model", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=_parse_size, nargs=2, metavar=("INFER", "TRAIN"), default=None,
                        help="inference and training sizes HxW (default 384x1248 256x512; --quick 32x64 32x64)")
    parser.add_argument("--cases", type=_parse_cases, default=None,
                        help="comma list of variant:precision:mode with * wildcards (default all: *:*:*; "
                        f"--quick: {QUICK_CASES})")
    parser.add_argument("--repeat", type=int, default=None, help="timed runs per case (default 5; --quick 2)")
    parser.add_argument("--warmup", type=int, default=None, help="untimed runs first (default 2; --quick 1)")
    parser.add_argument("--quick", action="store_true", help="tiny model and sizes (CI smoke test)")
    parser.add_argument("--rounds", type=int, default=1,
                        help="run the whole list of cases this many times, interleaved; each case reports the "
                             "median of all its timed runs (robust to drifting machine conditions)")
    parser.add_argument("--device", default=None, help="cpu | cuda (default: cuda if available)")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads in each case")
    parser.add_argument("--train-path", choices=("eager", "plain"), default="eager",
                        help="training step: EagerHeadStep (eager, default) or PlainStep, loss(model(...))")
    parser.add_argument("--no-flops", action="store_true", help="skip the FLOP count")
    parser.add_argument("--memory-format", choices=["channels_last", "contiguous"], default="channels_last",
                        help="3D weights/activations layout for every variant (default channels_last: faster on CPU "
                             "in fp32 and bf16)")
    parser.add_argument("--timeout", type=float, default=None, help="seconds per case subprocess")
    parser.add_argument("--json", type=Path, default=None, help="write all results to this JSON file")
    return parser


def main_model(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m acfnet.bench model``; returns the exit code (1 if a case failed)."""
    args = _parser().parse_args(argv)
    if args.device is None:
        args.device = "cuda" if torch.cuda.is_available() else "cpu"
    sizes = dict(zip(("infer", "train"), args.sizes)) if args.sizes else dict(QUICK_SIZES if args.quick else FULL_SIZES)
    repeat = args.repeat if args.repeat is not None else (2 if args.quick else 5)
    warmup = args.warmup if args.warmup is not None else (1 if args.quick else 2)
    model_values: dict[str, Any] = dict(QUICK_MODEL) if args.quick else {}
    model_values["channels_last"] = args.memory_format == "channels_last"
    cases = args.cases if args.cases is not None else _parse_cases(QUICK_CASES if args.quick else "*:*:*")
    # Grouped by mode and precision, so that the variants a ratio compares run back to back (on a shared or
    # virtual machine, conditions drift over the minutes a full run takes).
    cases = sorted(cases, key=lambda c: (MODES.index(c[2]), PRECISIONS.index(c[1]), VARIANTS.index(c[0])))
    rounds: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for round_index in range(args.rounds):
        for variant, precision, mode in cases:
            spec = {"variant": variant, "precision": precision, "mode": mode, "device": args.device,
                    "size": list(sizes["infer" if mode == "infer" else "train"]), "model": model_values,
                    "repeat": repeat, "warmup": warmup, "threads": args.threads,
                    "flops": not args.no_flops and round_index == 0, "train_path": args.train_path}
            result = run_case_subprocess("acfnet.bench.model:run_case", spec, args.timeout)
            rounds.setdefault((variant, precision, mode), []).append(result)
            status = result.get("error") or f"{result['median_s']:.4f} s, {result['peak_mib']:.1f} MiB"
            print(f"  [{round_index + 1}/{args.rounds}] {variant}:{precision}:{mode}: {status}", file=sys.stderr,
                  flush=True)
    results = [merge_rounds(runs) for runs in rounds.values()]
    cv_spec = {"device": args.device, "size": list(sizes["infer"]),
               "channels": model_values.get("feature_channels", 32), "max_disp": model_values.get("max_disp", 192),
               "repeat": repeat, "warmup": warmup, "threads": args.threads}
    cost_volume = run_case_subprocess("acfnet.bench.model:run_cost_volume", cv_spec, args.timeout)
    ratios = summarise(results)
    print(_format_table(results, ratios, cost_volume))
    if args.json is not None:
        payload = {"device": args.device, "quick": args.quick, "memory_format": args.memory_format,
                   "rounds": args.rounds, "sizes": sizes, "repeat": repeat, "warmup": warmup,
                   "cases": results, "ratios": ratios, "cost_volume": cost_volume,
                   "host": machine_info(args.device)}
        atomic_write_json(args.json, payload)
    return 1 if any("error" in r for r in results) else 0

