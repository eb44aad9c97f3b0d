"""Sweep summaries: the grid points sorted by the metric (mean ± sample std over seeds) and every trial, as
``<workdir>/report/`` files (written atomically: ``summary.md``, ``summary.csv``, ``metric_vs_<axis>.png``,
``learning_curves.png``; see docs/sweeps.md, "Reading the results"), a terminal table and MLflow's table.

A trial's value is its **last** evaluation (the final model, as the paper reports), which is also the latest value
of that metric in its MLflow child run. matplotlib is imported inside the plotting functions (Agg backend).
"""

from __future__ import annotations

import csv
import io
import math
import statistics
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from acfnet.atomic import atomic_write_figure, atomic_write_text
from acfnet.markdown import markdown_cell, markdown_table
from orchestrate.spec import SweepSpec, short_labels


@dataclass
class TrialRow:
    """One trial's outcome, as the summary shows it."""

    trial_id: str
    group_id: str
    point: dict[str, Any]
    seed: int
    status: str  # finished | failed | interrupted | pending
    value: float | None = None
    checkpoint: str | None = None
    run_id: str | None = None
    error: str | None = None
    curve: list[tuple[int, float]] = field(default_factory=list)


@dataclass
class GroupRow:
    """A grid point over its seeds: its trials by seed, the finite values of the finished ones, the best of them."""

    group_id: str
    point: dict[str, Any]
    values: list[float]
    trials: list[TrialRow]
    best: TrialRow | None = None

    @property
    def mean(self) -> float | None:
        return statistics.fmean(self.values) if self.values else None

    @property
    def std(self) -> float | None:
        """Sample standard deviation over seeds (None, shown as "—", with fewer than two: there is no spread)."""
        return statistics.stdev(self.values) if len(self.values) >= 2 else None

    @property
    def seeds(self) -> str:
        """``finished/all`` seeds."""
        return f"{len(self.values)}/{len(self.trials)}"


def group_rows(spec: SweepSpec, rows: Sequence[TrialRow]) -> list[GroupRow]:
    """Grid points in metric order (best first; points without a finished trial last)."""
    groups: dict[str, GroupRow] = {}
    for row in rows:
        group = groups.setdefault(row.group_id, GroupRow(row.group_id, row.point, [], []))
        group.trials.append(row)
        if row.status == "finished" and row.value is not None and math.isfinite(row.value):
            group.values.append(row.value)
    better = min if spec.metric.mode == "min" else max
    for group in groups.values():
        done = (t for t in group.trials if t.status == "finished" and t.value is not None)
        group.best = better(done, key=lambda t: t.value, default=None)
        group.trials.sort(key=lambda t: t.seed)
    sign = 1.0 if spec.metric.mode == "min" else -1.0
    return sorted(groups.values(), key=lambda g: (1, 0.0) if g.mean is None else (0, sign * g.mean))


def _fmt(value: float | None) -> str:
    return "—" if value is None or math.isnan(value) else f"{value:.4f}"


def metric_axis_label(name: str, mode: str | None = None) -> str:
    """An axis label for a metric: its name, ``[px]`` for an end-point error (``val/epe``), the mode if given."""
    unit = " [px]" if name.rsplit("/", 1)[-1].startswith("epe") else ""
    return f"{name}{unit}" + (f" ({mode})" if mode else "")


def display_value(value: Any) -> str:
    """A grid value as trial ids write it (``sigma=2`` for 2.0, see :func:`orchestrate.spec.trial_id_for`), but
    exact: a float is written ``:g`` when that reads back as the same number, else in full (``repr``)."""
    if isinstance(value, list):
        return ",".join(display_value(v) for v in value)
    if isinstance(value, float):
        short = f"{value:g}"
        return short if float(short) == value else repr(value)
    return str(value)


def _short_path(path: str | None, root: Path) -> str:
    """``path`` relative to ``root`` when inside it (the sweep's storage), else as is; ``—`` for none."""
    if not path:
        return "—"
    resolved, root = Path(path).resolve(), root.resolve()
    return str(resolved.relative_to(root)) if resolved.is_relative_to(root) else str(path)


def summary_markdown(spec: SweepSpec, rows: Sequence[TrialRow]) -> str:
    """The Markdown summary (grid points, then trials), sorted by the metric."""
    metric, mode = spec.metric.name, spec.metric.mode
    keys = spec.grid_keys
    groups = group_rows(spec, rows)
    points = [[rank, *(display_value(group.point.get(k)) for k in keys), _fmt(group.mean), _fmt(group.std),
               group.seeds, group.best.trial_id if group.best else "—"] for rank, group in enumerate(groups, 1)]
    trials = [[trial.trial_id, trial.seed, _fmt(trial.value), trial.status,
               f"`{trial.checkpoint}`" if trial.checkpoint else "—", trial.run_id or "—"]
              for group in groups for trial in group.trials]
    lines = [f"# Sweep `{spec.name}`{' (smoke)' if spec.smoke else ''}", "",
             f"Metric: `{metric}` ({mode}; last evaluation of each trial), mean ± sample std over seeds "
             f"{list(spec.seeds)}. Sweep file: `{spec.source}`. Storage: `{spec.storage}`.", "",
             markdown_table(["rank", *keys, f"{metric} mean", "std", "seeds", "best trial"], points), "",
             "## Trials", "", markdown_table(["trial", "seed", metric, "status", "checkpoint", "MLflow run"], trials)]
    errors = [f"- `{row.trial_id}`: {markdown_cell(row.error.strip().splitlines()[-1][:500])}" for row in rows
              if row.error]
    if errors:
        lines += ["", "## Errors", "", *errors]
    return "\n".join(lines) + "\n"


def summary_csv(spec: SweepSpec, rows: Sequence[TrialRow]) -> str:
    """One row per trial, in summary order."""
    keys = spec.grid_keys
    out = io.StringIO()
    writer = csv.writer(out)
    writer.writerow(["rank", "trial_id", "group_id", *keys, "seed", spec.metric.name, "group_mean", "group_std",
                     "group_seeds", "status", "checkpoint", "mlflow_run_id", "error"])
    for rank, group in enumerate(group_rows(spec, rows), 1):
        for trial in group.trials:
            writer.writerow([rank, trial.trial_id, trial.group_id, *(display_value(trial.point.get(k)) for k in keys),
                             trial.seed, *("" if v is None else repr(v) for v in (trial.value, group.mean, group.std)),
                             len(group.values), trial.status, trial.checkpoint or "", trial.run_id or "",
                             (trial.error or "")[-2000:]])
    return out.getvalue()


def console_table(spec: SweepSpec, rows: Sequence[TrialRow]) -> str:
    """The grid-point table for the terminal, with the best seed's trial id, checkpoint (relative to the storage
    folder, the workdir for a URI storage) and MLflow run id."""
    keys = spec.grid_keys
    groups = group_rows(spec, rows)
    header = ["rank", *(k.rsplit(".", 1)[-1] for k in keys), spec.metric.name, "± std", "seeds", "best trial",
              "checkpoint", "MLflow run"]
    root = spec.workdir if spec.storage_is_uri else spec.storage
    table = [[str(rank), *(display_value(g.point.get(k)) for k in keys), _fmt(g.mean), _fmt(g.std), g.seeds,
              g.best.trial_id if g.best else "—", _short_path(g.best.checkpoint if g.best else None, root),
              (g.best.run_id if g.best else None) or "—"] for rank, g in enumerate(groups, 1)]
    widths = [max(map(len, column)) for column in zip(header, *table)]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in [header, *table])


def ablation_columns(spec: SweepSpec, rows: Sequence[TrialRow]) -> dict[str, list[Any]]:
    """The grid-point table as columns (``{"rank": [...], "sigma": [...], "val/epe mean": [...], ...}``), best
    first: what the parent MLflow run logs with ``log_table``. A grid key is named by its last component (as in
    the trial ids; the full key with ``_`` for ``.`` where that is ambiguous): the UI's table viewer reads a dot
    in a column name as a path and shows nothing. Grid values are written as in the trial ids; a point without a
    finished trial has None as mean / std."""
    keys = spec.grid_keys
    names = short_labels(keys, "_")
    header = ["rank", *(names[k] for k in keys), f"{spec.metric.name} mean", f"{spec.metric.name} std",
              "seeds finished", "best trial", "best run id"]
    points = [[rank, *(display_value(g.point.get(k)) for k in keys), g.mean, g.std, g.seeds,
               g.best.trial_id if g.best else None, g.best.run_id if g.best else None]
              for rank, g in enumerate(group_rows(spec, rows), 1)]
    return {name: [point[column] for point in points] for column, name in enumerate(header)}


def _axis_value(row: Sequence[Any]) -> Any:
    """A position on an axis: the value of a single key, the values joined by ``/`` for a zip group."""
    return row[0] if len(row) == 1 else "/".join(map(str, row))


def plot_metric_vs_axes(spec: SweepSpec, rows: Sequence[TrialRow], out_dir: Path | None = None) -> list[Path]:
    """One PNG per grid axis: every finished trial as a dot, the mean per axis value as a line."""
    from matplotlib.figure import Figure

    folder = out_dir or spec.report_dir
    done = [r for r in rows if r.status == "finished" and r.value is not None]
    paths = []
    for axis in spec.axes:
        values = [_axis_value(v) for v in axis.values]
        # numeric axes plot at their values; others (strings, lists, zipped tuples) at 0, 1, 2 … with labels
        numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)
        xs = [float(v) for v in values] if numeric else list(range(len(values)))
        labels = None if numeric else [display_value(v) for v in values]
        fig = Figure(figsize=(5.5, 3.8), dpi=110)
        ax = fig.subplots()
        means_x, means_y, averaged = [], [], False
        for x, value in zip(xs, values):
            ys = [r.value for r in done if str(_axis_value([r.point.get(k) for k in axis.keys])) == str(value)]
            ax.scatter([x] * len(ys), ys, color="tab:blue", alpha=0.6, s=18)
            if ys:
                means_x.append(x)
                means_y.append(statistics.fmean(ys))
                averaged |= len(ys) > 1
        # One trial per axis value (one seed, one axis): the line joins the dots, a "mean" would be no mean.
        ax.plot(means_x, means_y, color="tab:orange", marker="o", label="mean" if averaged else None)
        if labels is not None:
            ax.set_xticks(xs, labels, rotation=20 if max(map(len, labels)) > 8 else 0)
        ax.set(xlabel=axis.label, ylabel=metric_axis_label(spec.metric.name, spec.metric.mode),
               title=f"{spec.name}: {spec.metric.name} vs {axis.label}")
        ax.grid(alpha=0.3)
        if averaged:
            ax.legend()
        fig.tight_layout()
        safe = "".join(c if c.isalnum() or c in "._-" else "_" for c in axis.label)
        paths.append(atomic_write_figure(folder / f"metric_vs_{safe}.png", fig))
    return paths


def plot_learning_curves(spec: SweepSpec, rows: Sequence[TrialRow], out_dir: Path | None = None) -> Path:
    """The metric against the training step for every trial: one colour per grid point, a thin line per seed
    and, for a point with several seeds, a thick line through the mean at the steps all its seeds reported."""
    from matplotlib import colormaps
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.5, 4.2), dpi=110)
    ax = fig.subplots()
    groups: dict[str, list[TrialRow]] = {}
    for row in rows:
        if row.curve:
            groups.setdefault(row.group_id, []).append(row)
    colours = colormaps["tab10"]
    for index, (group_id, members) in enumerate(groups.items()):
        colour = colours(index % 10)
        several = len(members) > 1
        for row in members:
            steps, values = zip(*row.curve)
            ax.plot(steps, values, marker="." if not several else None, color=colour, alpha=0.35 if several else 1.0,
                    linewidth=0.8 if several else 1.0, label=None if several else row.trial_id)
        if several:
            by_step = [dict(row.curve) for row in members]
            common = sorted(set.intersection(*(set(curve) for curve in by_step)))
            ax.plot(common, [statistics.fmean(curve[step] for curve in by_step) for step in common], color=colour,
                    linewidth=2.0, label=f"{group_id} (mean of {len(members)})")
    ax.set(xlabel="step", ylabel=metric_axis_label(spec.metric.name), title=f"{spec.name}: learning curves")
    ax.grid(alpha=0.3)
    if 0 < len(ax.get_legend_handles_labels()[1]) <= 12:
        ax.legend(fontsize=7)
    fig.tight_layout()
    return atomic_write_figure((out_dir or spec.report_dir) / "learning_curves.png", fig)


def write_report(spec: SweepSpec, rows: Sequence[TrialRow]) -> dict[str, Any]:
    """Summary files and plots; returns ``{"summary": [md, csv], "plots": [png, ...]}``."""
    files = [atomic_write_text(spec.report_dir / "summary.md", summary_markdown(spec, rows)),
             atomic_write_text(spec.report_dir / "summary.csv", summary_csv(spec, rows))]
    plots = plot_metric_vs_axes(spec, rows) if spec.axes else []
    plots.append(plot_learning_curves(spec, rows))
    return {"summary": files, "plots": plots}
