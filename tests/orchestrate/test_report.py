"""Summary tables (mean ± std over seeds, sorted by the metric) and plots."""

from __future__ import annotations

import math
import statistics

import yaml

from orchestrate.report import TrialRow, group_rows, summary_markdown, write_report
from orchestrate.spec import expand_trials, load_sweep
from tests.orchestrate.conftest import read_summary_csv


def make_spec(tmp_path, mode="min"):
    (tmp_path / "base.yaml").write_text("train: {max_steps: 1}\n")
    data = {"name": "rep", "base": "base.yaml", "grid": {"loss.sigma": [0.8, 1.2, 2.0]},
            "zip": {"model.backbone": ["psmnet", "gcnet"], "model.variant": ["uniform", "adaptive"]},
            "seeds": [0, 1], "metric": {"name": "val/epe", "mode": mode}}
    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(data))
    return load_sweep(path)


def rows_for(spec):
    rows = []
    for plan in expand_trials(spec):
        value = plan.point["loss.sigma"] + (0.5 if plan.point["model.backbone"] == "gcnet" else 0) + 0.01 * plan.seed
        rows.append(TrialRow(plan.trial_id, plan.group_id, plan.point, plan.seed, "finished", value,
                             f"/ckpt/{plan.trial_id}.pt", f"run-{plan.index}",
                             curve=[(1, value + 1), (2, value)]))
    return rows


def test_groups_sorted_with_mean_and_sample_std(tmp_path):
    spec = make_spec(tmp_path)
    rows = rows_for(spec)
    rows[0].status, rows[0].value, rows[0].error = "failed", None, "boom\nValueError: bad"
    groups = group_rows(spec, rows)
    means = [g.mean for g in groups]
    assert means == sorted(means)
    best = groups[0]
    assert best.point["loss.sigma"] == 0.8 and best.point["model.backbone"] == "psmnet"
    assert len(best.values) == 1  # one seed failed
    full = next(g for g in groups if len(g.values) == 2)
    assert math.isclose(full.std, statistics.stdev(full.values))
    text = summary_markdown(spec, rows)
    assert "ValueError: bad" in text and "failed" in text
    spec_max = make_spec(tmp_path, mode="max")
    assert next(g.mean for g in group_rows(spec_max, rows)) == max(means)


def test_write_report_files_match_rows(tmp_path):
    spec = make_spec(tmp_path)
    rows = rows_for(spec)
    files = write_report(spec, rows)
    md, csv_path = files["summary"]
    assert md.is_file() and csv_path.is_file()
    table = read_summary_csv(csv_path)
    assert len(table) == len(rows)
    by_id = {r.trial_id: r for r in rows}
    for line in table:
        assert float(line["val/epe"]) == by_id[line["trial_id"]].value
        assert line["mlflow_run_id"] == by_id[line["trial_id"]].run_id
    assert [int(r["rank"]) for r in table] == sorted(int(r["rank"]) for r in table)
    names = sorted(p.name for p in files["plots"])
    assert names == ["learning_curves.png", "metric_vs_loss.sigma.png", "metric_vs_model.backbone_model.variant.png"]
    assert all(p.stat().st_size > 1000 for p in files["plots"])


def test_learning_curves_draw_each_point_once_in_colour_with_its_seed_mean(tmp_path, monkeypatch):
    import orchestrate.report as report

    spec = make_spec(tmp_path)
    rows = rows_for(spec)[:4]  # two grid points with two seeds each
    rows[1].curve = [(1, 9.0), (2, 5.0), (3, 4.0)]  # a seed with an extra evaluation: the mean skips step 3
    figures = []
    monkeypatch.setattr(report, "atomic_write_figure", lambda path, fig: figures.append(fig) or path)
    report.plot_learning_curves(spec, rows, tmp_path)
    lines = figures[0].axes[0].get_lines()
    means = {line.get_label(): line for line in lines if "(mean of 2)" in line.get_label()}
    assert len(lines) == 6 and len(means) == 2  # 4 thin seed lines, one thick mean per grid point
    first = means[f"{rows[0].group_id} (mean of 2)"]
    assert list(first.get_xdata()) == [1, 2]
    assert list(first.get_ydata()) == [statistics.fmean([rows[0].curve[0][1], 9.0]),
                                       statistics.fmean([rows[0].curve[1][1], 5.0])]
    seeds = [line for line in lines if line not in means.values()]
    assert {line.get_color() for line in seeds[:2]} == {first.get_color()}  # seeds share their point's colour
    assert seeds[2].get_color() != first.get_color()
