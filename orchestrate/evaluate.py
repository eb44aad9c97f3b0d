"""``python -m orchestrate.evaluate SWEEP_FILE [--smoke] [--dataset NAME ...]`` — score every trial of a sweep.

Each finished trial through ``python -m acfnet evaluate`` on each set, the grid points compared over seeds in
``<workdir>/evaluation/`` and the numbers in the sweep's MLflow runs: see docs/sweeps.md, "Every trial on a test set".
"""

from __future__ import annotations

import argparse
import csv
import itertools
import json
import math
import statistics
import subprocess
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from acfnet.atomic import atomic_write_figure, atomic_write_text
from acfnet.errors import ConfigError
from acfnet.markdown import markdown_table
from orchestrate.spec import SweepSpec, load_sweep

#: ``(column title, metrics.json key)`` of the summary tables; rates are shown in percent.
COLUMNS: tuple[tuple[str, str], ...] = (
    ("EPE [px]", "epe"),
    ("bad-1 [%]", "bad1"),
    ("bad-3 [%]", "bad3"),
    ("D1 [%]", "d1"),
    ("NOC EPE [px]", "noc/epe"),
    ("OCC EPE [px]", "occ/epe"),
    ("AUSE σ", "sparsification/ause"),
    ("AUSE random", "sparsification/random_ause"),
    ("removed to halve EPE [%]", "sparsification/fraction_to_halve_epe"),
)
_PERCENT = {key for title, key in COLUMNS if title.endswith("[%]")}
#: The metrics on which every pair of grid points is compared (difference, seed spread, Welch's t-test).
COMPARED = ("epe", "bad3")
EVALUATION_DIR = "evaluation"


@dataclass(frozen=True)
class TrialEntry:
    """A finished trial of the sweep's summary: where its model and run are."""

    trial_id: str
    group_id: str
    seed: int
    checkpoint: Path
    run_id: str | None


@dataclass(frozen=True)
class EvalSet:
    """One evaluation set: a name, the split and the config overrides that select it."""

    name: str
    split: str
    overrides: tuple[str, ...] = ()


def finished_trials(spec: SweepSpec, which: str = "final") -> list[TrialEntry]:
    """The finished trials in ``<storage>/report/summary.csv`` with their ``which`` (final / best) checkpoint."""
    summary = spec.report_dir / "summary.csv"
    if not summary.is_file():
        raise ConfigError("<storage>", f"{summary} does not exist: run the sweep first ({spec.command()})",
                          str(spec.source))
    entries = []
    with summary.open(newline="", encoding="utf-8") as handle:
        for row in csv.DictReader(handle):
            if row["status"] != "finished" or not row["checkpoint"]:
                continue
            checkpoint = Path(row["checkpoint"])
            if which == "final":
                steps = sorted(checkpoint.parent.glob("step-*.pt"))
                if not steps:
                    raise ConfigError("--checkpoint", f"trial {row['trial_id']}: no final step-*.pt beside "
                                      f"{checkpoint} (a storage URI's local copy holds best.pt only); use "
                                      "--checkpoint best", str(spec.source))
                checkpoint = steps[-1]
            entries.append(TrialEntry(row["trial_id"], row["group_id"], int(row["seed"]), checkpoint,
                                      row.get("mlflow_run_id") or None))
    if not entries:
        raise ConfigError("<storage>", f"{summary} lists no finished trial; finish the sweep first ({spec.command()})",
                          str(spec.source))
    return entries


def evaluate_trial(spec: SweepSpec, trial: TrialEntry, eval_set: EvalSet, overrides: Sequence[str]) -> dict[str, Any]:
    """``python -m acfnet evaluate`` of one trial on one set (kept when already done); its ``metrics.json``."""
    out = spec.workdir / EVALUATION_DIR / eval_set.name / trial.trial_id
    metrics, record = out / "metrics.json", out / "evaluated_with.json"
    config = spec.trials_dir / trial.trial_id / "config.yaml"
    arguments = ["evaluate", str(config), "--checkpoint", str(trial.checkpoint), "--split", eval_set.split,
                 "--out", str(out), *eval_set.overrides, "tracking.enabled=false", *overrides]
    # kept only when made from this checkpoint with these arguments (other overrides evaluate again)
    if not (metrics.is_file() and record.is_file() and metrics.stat().st_mtime >= trial.checkpoint.stat().st_mtime
            and json.loads(record.read_text(encoding="utf-8")) == arguments):
        command = [sys.executable, "-m", "acfnet", *arguments]
        print(f"evaluating {trial.trial_id} on {eval_set.name}", flush=True)
        done = subprocess.run(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, check=False)
        if done.returncode != 0:
            raise RuntimeError(f"{' '.join(command)} failed ({done.returncode}):\n{done.stderr.strip()[-2000:]}")
        atomic_write_text(record, json.dumps(arguments) + "\n")
    return json.loads(metrics.read_text(encoding="utf-8"))


def aggregate(results: Mapping[str, Mapping[str, Any]], trials: Sequence[TrialEntry]) -> dict[str, Any]:
    """``{group: {key: {"values", "mean", "std", "n"}}}`` of the metrics of ``results`` (trial id → metrics.json):
    a non-finite value (JSON writes NaN, e.g. an EPE never halved, as null) is None and left out of the mean and
    sample std, which are None without any finite value (JSON has no NaN)."""
    groups: dict[str, dict[str, Any]] = {}
    for trial in trials:
        metrics = results[trial.trial_id]["metrics"]
        group = groups.setdefault(trial.group_id, {})
        for _, key in COLUMNS:
            if key in metrics:
                finite = metrics[key] is not None and math.isfinite(metrics[key])
                group.setdefault(key, {"values": []})["values"].append(float(metrics[key]) if finite else None)
    for entry in (entry for group in groups.values() for entry in group.values()):
        finite = [v for v in entry["values"] if v is not None]
        entry["mean"] = statistics.fmean(finite) if finite else None
        entry["std"] = statistics.stdev(finite) if len(finite) > 1 else (0.0 if finite else None)
        entry["n"] = len(finite)
    return groups


def compare(groups: Mapping[str, Mapping[str, Any]], key: str = "epe") -> list[dict[str, Any]]:
    """Every pair of grid points on ``key``: the difference of the means, Welch's two-sided t-test p-value
    (``scipy.stats.ttest_ind(equal_var=False)``; None under two seeds a side) and whether the difference exceeds
    the larger of the two seed standard deviations."""
    from scipy import stats

    rows = []
    names = [name for name in groups if groups[name].get(key, {}).get("n", 0) > 0]
    for first, second in itertools.combinations(names, 2):
        a, b = groups[first][key], groups[second][key]
        p_value = None
        if a["n"] > 1 and b["n"] > 1 and (a["std"] > 0 or b["std"] > 0):
            values_a, values_b = ([v for v in side["values"] if v is not None] for side in (a, b))
            p_value = float(stats.ttest_ind(values_a, values_b, equal_var=False).pvalue)
        difference = a["mean"] - b["mean"]
        rows.append({"first": first, "second": second, "key": key, "difference": difference, "p": p_value,
                     "exceeds_spread": abs(difference) > max(a["std"], b["std"])})
    return rows


def _cell(entry: Mapping[str, Any] | None, key: str) -> str:
    if entry is None or entry["n"] == 0:
        return "–"
    scale = 100.0 if key in _PERCENT else 1.0
    digits = 1 if key in _PERCENT else (3 if key.startswith("sparsification") else 2)
    mean, std = entry["mean"] * scale, entry["std"] * scale
    return f"{mean:.{digits}f}" if entry["n"] == 1 else f"{mean:.{digits}f} ± {std:.{digits}f}"


def summary_markdown(spec: SweepSpec, tables: Mapping[str, Mapping[str, Any]],
                     pairs: Mapping[str, Sequence[Mapping[str, Any]]]) -> str:
    """Per evaluation set: the grid points, mean ± sample std over seeds (n seeds); then ``pairs[set]`` (the
    :func:`compare` rows of that set)."""
    lines = [f"# Evaluation of sweep '{spec.name}'", "",
             "Mean ± sample standard deviation over seeds (n); the final model of each trial.", ""]
    for set_name, groups in tables.items():
        keys = [(title, key) for title, key in COLUMNS if any(key in g for g in groups.values())]
        points = [[group_id, max((e["n"] for e in group.values()), default=0),
                   *(_cell(group.get(k), k) for _, k in keys)] for group_id, group in groups.items()]
        lines += [f"## {set_name}", "", markdown_table(["grid point", "n", *(t for t, _ in keys)], points)]
        cells = [[f"{pair['first']} − {pair['second']}", pair["key"],
                  f"{pair['difference'] * 100:+.2f} %" if pair["key"] in _PERCENT else f"{pair['difference']:+.2f} px",
                  "yes" if pair["exceeds_spread"] else "no", "–" if pair["p"] is None else f"{pair['p']:.3f}"]
                 for pair in pairs[set_name]]
        if cells:
            header = ["difference", "metric", "Δ mean", "beyond the seed spread", "Welch p"]
            lines += ["", markdown_table(header, cells)]
        lines.append("")
    return "\n".join(lines)


def plot_sparsification(set_name: str, results: Mapping[str, Mapping[str, Any]], trials: Sequence[TrialEntry],
                        path: Path) -> Path | None:
    """Mean σ / random / oracle sparsification curves over seeds, per grid point with σ; None without any."""
    import numpy as np
    from matplotlib.figure import Figure

    curves: dict[str, list[Mapping[str, Any]]] = {}  # grid point -> its trials' sparsification analyses
    for trial in trials:
        if results[trial.trial_id].get("sparsification"):
            curves.setdefault(trial.group_id, []).append(results[trial.trial_id]["sparsification"])
    if not curves:
        return None
    figure = Figure(figsize=(9.0, 4.2))  # a bare Figure: Agg renders it on savefig, no pyplot state to close
    axes = figure.subplots()
    figure.subplots_adjust(left=0.08, right=0.6, bottom=0.13)
    for group_id, analyses in curves.items():
        x = 100.0 * np.asarray(analyses[-1]["fractions"])
        for kind, style, label in (("sigma", "-", f"{group_id}: by σ"), ("random", ":", "random"),
                                   ("oracle", "--", "oracle (by error)")):
            mean = np.asarray([a[f"{kind}_curve"] for a in analyses], dtype=np.float64).mean(axis=0)
            axes.plot(x, mean, style, label=f"{label} (mean of {len(analyses)})")
    axes.set(xlabel="pixels removed, most uncertain first [%]", ylabel="EPE of the rest / full EPE",
             title=f"Sparsification on {set_name}")
    axes.axhline(0.5, color="0.6", linewidth=0.6)
    axes.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    axes.grid(alpha=0.3)
    return atomic_write_figure(path, figure)


def log_to_mlflow(spec: SweepSpec, set_results: Mapping[str, Mapping[str, Mapping[str, Any]]],
                  trials: Sequence[TrialEntry], files: Sequence[Path]) -> None:
    """Each trial's ``<set>/<key>`` metrics to its child run; the summary files to the parent run."""
    from mlflow.tracking import MlflowClient

    from orchestrate.mlflow_view import publish_view
    from orchestrate.runs import TAG_PARENT

    client = MlflowClient(tracking_uri=spec.mlflow.tracking_uri)
    tracked = [trial for trial in trials if trial.run_id is not None]
    for trial in tracked:
        for set_name, results in set_results.items():
            metrics = results[trial.trial_id]["metrics"]
            for _, key in COLUMNS:
                value = metrics.get(key)
                if value is not None and math.isfinite(float(value)):  # MLflow refuses NaN
                    client.log_metric(trial.run_id, f"{set_name}/{key}", float(value))
    parents = {client.get_run(trial.run_id).data.tags.get(TAG_PARENT) for trial in tracked} - {None, ""}
    for parent in parents:
        for path in files:
            client.log_artifact(parent, str(path), artifact_path=EVALUATION_DIR)
        publish_view(client, client.get_run(parent).info.experiment_id, parent)  # the view gains <set>/epe columns


def evaluate_sweep(spec: SweepSpec, eval_sets: Sequence[EvalSet], *, which: str = "final",
                   overrides: Sequence[str] = (), mlflow: bool = True) -> dict[str, Any]:
    """Evaluate every finished trial on every set, write the summary and plots; returns what was written."""
    trials = finished_trials(spec, which)
    set_results = {eval_set.name: {trial.trial_id: evaluate_trial(spec, trial, eval_set, overrides) for trial in trials}
                   for eval_set in eval_sets}
    tables = {name: aggregate(results, trials) for name, results in set_results.items()}
    pairs = {name: [pair for key in COMPARED for pair in compare(groups, key)] for name, groups in tables.items()}
    folder = spec.workdir / EVALUATION_DIR
    files = [atomic_write_text(folder / "summary.md", summary_markdown(spec, tables, pairs)),
             atomic_write_text(folder / "summary.json", json.dumps(
                 {"sweep": spec.name, "checkpoint": which, "sets": tables, "comparisons": pairs,
                  "trials": {t.trial_id: {"group": t.group_id, "seed": t.seed, "checkpoint": str(t.checkpoint)}
                             for t in trials}}, indent=2) + "\n")]
    plots = [plot_sparsification(name, results, trials, folder / f"sparsification_{name}.png")
             for name, results in set_results.items()]
    files += [plot for plot in plots if plot is not None]
    if mlflow:
        log_to_mlflow(spec, set_results, trials, files)
    return {"tables": tables, "files": files}


def main(argv: Sequence[str] | None = None) -> int:
    examples = ("examples:\n"
                "  python -m orchestrate.evaluate sweeps/cpu_study.yaml --dataset motorcycle\n"
                "  python -m orchestrate.evaluate sweeps/cpu_study.yaml --smoke eval.max_samples=2")
    parser = argparse.ArgumentParser(prog="python -m orchestrate.evaluate", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter, epilog=examples)
    parser.add_argument("sweep", help="the sweep file that ran (its storage holds the trials)")
    parser.add_argument("--smoke", action="store_true", help="the sweep's --smoke run")
    parser.add_argument("--split", default="test", choices=("train", "val", "test"),
                        help="split of the trials' own dataset (default: test)")
    parser.add_argument("--dataset", action="append", default=[], metavar="NAME",
                        help="also evaluate zero-shot on this dataset (data.dataset=NAME; repeatable)")
    parser.add_argument("--checkpoint", choices=("final", "best"), default="final",
                        help="the trial's final model (default) or its best.pt by the validation metric")
    parser.add_argument("--no-mlflow", action="store_true", help="do not log the results to the sweep's runs")
    parser.add_argument("overrides", nargs="*", metavar="key=value",
                        help="config overrides for every evaluation (eval.max_samples=8)")
    args = parser.parse_args(argv)
    try:
        spec = load_sweep(args.sweep, smoke=args.smoke)
        sets = [EvalSet(args.split, args.split)]
        sets += [EvalSet(name, "test", (f"data.dataset={name}",)) for name in args.dataset]
        written = evaluate_sweep(spec, sets, which=args.checkpoint, overrides=args.overrides,
                                 mlflow=not args.no_mlflow)
    except (ConfigError, RuntimeError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print((spec.workdir / EVALUATION_DIR / "summary.md").read_text(encoding="utf-8"))
    print("wrote " + ", ".join(str(path) for path in written["files"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
