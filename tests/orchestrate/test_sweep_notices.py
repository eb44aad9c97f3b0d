"""Issue #14 items 2, 4, 10 for sweeps: a dry run without the dataset lists the plan and warns; a re-run says what
it kept; a misspelled sweep file gets "did you mean" and the list of sweep files."""

from __future__ import annotations

import io
from pathlib import Path

import pytest

from orchestrate.spec import expand_trials, load_sweep
from orchestrate.sweep import kept_trials_notice, main, prepare, run_sweep
from tests.orchestrate.conftest import write_tiny_sweep
from tests.orchestrate.test_rerun_failed import FakeTune, fake_tune  # noqa: F401 (a fixture)

SWEEPS = sorted((Path(__file__).resolve().parents[2] / "sweeps").glob("*.yaml"))
#: The shipped sweeps on a downloaded dataset (the CPU study trains on the generator: it needs no data).
DATASET_SWEEPS = [p for p in SWEEPS if p.stem != "cpu_study"]


@pytest.mark.parametrize("path", DATASET_SWEEPS, ids=[p.stem for p in DATASET_SWEEPS])
def test_dry_run_without_the_dataset_lists_the_plan_warns_and_exits_0(path, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # the sweeps' relative data.root (data/sceneflow) is missing here for sure
    assert main([str(path), "--dry-run"]) == 0
    out, err = capsys.readouterr()
    n = len(expand_trials(load_sweep(path)))
    assert f"{n} trials" in out and out.count("train.seed=") == n
    assert f"warning: data.root = {tmp_path}" in err and "does not exist" in err and f"for {n} of {n} trial" in err
    assert "--smoke" in err and "refuses to start" in err
    # The real run still refuses at once, with the message of a real run.
    assert main([str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "data.root" in err and "does not exist" in err and "Download" in err
    assert not (tmp_path / "runs").exists()


def test_a_misspelled_sweep_file_gets_did_you_mean_and_the_list(capsys):
    assert main([str(SWEEPS[0].parent / "sigmaa.yaml"), "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert "(did you mean 'sigma.yaml'?)" in err and all(p.name in err for p in SWEEPS)


def test_a_misspelled_base_config_gets_did_you_mean(tmp_path):
    from orchestrate.spec import SweepError

    with pytest.raises(SweepError, match=r"\(did you mean 'sceneflow_acfnet_uniform.yaml'\?\)"):
        load_sweep(write_tiny_sweep(tmp_path, base="sceneflow_acfnet_unifrom.yaml"))


def test_kept_trials_notice_words():
    assert kept_trials_notice(0) is None
    assert kept_trials_notice(1) == "1 trial finished earlier, kept; --fresh to start over"
    assert kept_trials_notice(4) == "4 trials finished earlier, kept; --fresh to start over"


def test_a_rerun_says_how_many_finished_trials_it_kept(fake_tune: FakeTune, tmp_path: Path) -> None:  # noqa: F811
    path = write_tiny_sweep(tmp_path, name="kept")
    first, second = io.StringIO(), io.StringIO()
    run_sweep(*prepare(path), stream=first)
    assert "finished earlier" not in first.getvalue()
    run_sweep(*prepare(path), stream=second)
    assert "2 trials finished earlier, kept; --fresh to start over" in second.getvalue()


def test_one_seed_report_shows_no_zero_spread_and_no_mean_legend(tmp_path, monkeypatch):
    import yaml

    from orchestrate import report
    from orchestrate.report import TrialRow, console_table, summary_markdown

    (tmp_path / "base.yaml").write_text("train: {max_steps: 1}\n")
    (tmp_path / "s.yaml").write_text(yaml.safe_dump({"name": "one", "base": "base.yaml", "seeds": [0],
                                                     "grid": {"loss.sigma": [0.8, 1.2]},
                                                     "metric": {"name": "val/epe", "mode": "min"}}))
    spec = load_sweep(tmp_path / "s.yaml")
    rows = [TrialRow(p.trial_id, p.group_id, p.point, p.seed, "finished", 1.0 + p.point["loss.sigma"])
            for p in expand_trials(spec)]
    assert "0.0000" not in summary_markdown(spec, rows) and "0.0000" not in console_table(spec, rows)
    figures = []
    monkeypatch.setattr(report, "atomic_write_figure", lambda path, figure: figures.append(figure))
    report.plot_metric_vs_axes(spec, rows, tmp_path)
    (axes,) = figures[0].axes
    assert axes.get_legend() is None and axes.get_ylabel() == "val/epe [px] (min)"
    two_seeds = [*rows, TrialRow("x", rows[0].group_id, rows[0].point, 1, "finished", 2.5)]
    report.plot_metric_vs_axes(spec, two_seeds, tmp_path)
    assert [t.get_text() for t in figures[1].axes[0].get_legend().get_texts()] == ["mean"]
