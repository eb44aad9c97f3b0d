"""Orchestration overhead of a sweep: wall time minus the time during which at least one trial was running.

    python scripts/sweep_overhead.py sweeps/sigma.yaml --smoke [--tracking-uri http://127.0.0.1:5000]

Runs a copy of the sweep file (same grid and budget; storage in a fresh temporary folder, a new experiment, and
``mlflow.tracking_uri`` replaced when ``--tracking-uri`` is given) with ``--fresh`` on a local Ray, then prints
one JSON object: the wall time from validation to the written report, each trial's interval (its
``orchestrate_intervals.jsonl``, the trial function's start and end in its Ray worker), their union, the
overhead (wall − union: Ray start and stop, scheduling, MLflow runs and artifacts, the report) and its share of
the wall time, the sweep's own timings, the machine and the load average. Method: ``docs/performance.md``
("Orchestration").
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import yaml

from acfnet.bench.common import cpu_model
from acfnet.yaml_io import load_yaml


def _union_seconds(intervals: list[tuple[float, float]]) -> float:
    """Length of the union of ``[start, end]`` intervals (seconds)."""
    total, current_start, current_end = 0.0, None, None
    for start, end in sorted(intervals):
        if current_end is None or start > current_end:
            if current_end is not None:
                total += current_end - current_start
            current_start, current_end = start, end
        else:
            current_end = max(current_end, end)
    if current_end is not None:
        total += current_end - current_start
    return total


def _copy_sweep(source: Path, folder: Path, tracking_uri: str | None) -> Path:
    """The sweep file with absolute bases, its storage in ``folder`` and, if given, another tracking URI."""
    from orchestrate.spec import resolve_base

    raw = load_yaml(source.read_text(), str(source))
    raw["base"] = str(resolve_base(raw["base"], source))
    if isinstance(raw.get("smoke"), dict) and "base" in raw["smoke"]:
        raw["smoke"]["base"] = str(resolve_base(raw["smoke"]["base"], source, "smoke.base"))
    raw["storage"] = str(folder / "storage")
    mlflow = dict(raw.get("mlflow") or {})
    mlflow["experiment"] = f"{mlflow.get('experiment') or 'acfnet-' + raw['name']}-overhead-{int(time.time())}"
    if tracking_uri:
        mlflow["tracking_uri"] = tracking_uri
    raw["mlflow"] = mlflow
    copy = folder / source.name
    copy.write_text(yaml.safe_dump(raw, sort_keys=False))
    return copy


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("sweep_file", type=Path)
    parser.add_argument("--smoke", action="store_true")
    parser.add_argument("--tracking-uri", default=None, help="e.g. http://127.0.0.1:5000 (an MLflow server)")
    parser.add_argument("--num-cpus", type=int, default=2)
    args = parser.parse_args(argv)

    from orchestrate.sweep import prepare, run_sweep
    from orchestrate.trial import INTERVALS_FILE

    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="sweep-overhead-") as tmp:
        copy = _copy_sweep(args.sweep_file.resolve(), Path(tmp), args.tracking_uri)
        t0 = time.time()
        spec, resolved = prepare(copy, smoke=args.smoke)
        outcome = run_sweep(spec, resolved, fresh=True, num_cpus=args.num_cpus, progress_interval_s=60,
                            stream=sys.stderr)
        wall = time.time() - t0
        intervals = {}
        for item in resolved:
            lines = (item.plan.out_dir / INTERVALS_FILE).read_text().splitlines()
            intervals[item.plan.trial_id] = [tuple(json.loads(line)[k] for k in ("start", "end")) for line in lines]
    busy = _union_seconds([span for spans in intervals.values() for span in spans])
    import mlflow
    import ray
    import torch

    print(json.dumps({
        "sweep": str(args.sweep_file), "smoke": args.smoke, "tracking_uri": spec.mlflow.tracking_uri,
        "ok": outcome.ok, "trials": len(resolved), "wall_s": round(wall, 1),
        "trial_s": {t: [round(e - s, 1) for s, e in spans] for t, spans in intervals.items()},
        "busy_s": round(busy, 1), "overhead_s": round(wall - busy, 1),
        "overhead_pct": round(100 * (wall - busy) / wall, 1),
        "timings": {k: round(v, 2) for k, v in outcome.timings.items()},
        "machine": {"cpu": cpu_model(), "nproc": os.cpu_count(), "load_before": load_before,
                    "load_after": os.getloadavg()},
        "versions": {"ray": ray.__version__, "mlflow": mlflow.__version__, "torch": torch.__version__},
    }, indent=2))
    return 0 if outcome.ok else 1


if __name__ == "__main__":
    sys.exit(main())
