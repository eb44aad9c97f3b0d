"""The CPU-scale study (sweeps/cpu_study.yaml, docs/results.md): its plan, and its tiny-budget run through the
same path as the real one (the sweep on Ray, then ``python -m orchestrate.evaluate`` of every trial on the
held-out synthetic split and zero-shot on the Middlebury Motorcycle pair)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from orchestrate.evaluate import EVALUATION_DIR, EvalSet, TrialEntry, aggregate, compare, evaluate_sweep, main
from orchestrate.runs import TAG_PARENT, TAG_ROLE, TAG_TRIAL
from orchestrate.spec import expand_trials, load_sweep, resolve_trial_configs

STUDY = Path(__file__).resolve().parents[2] / "sweeps" / "cpu_study.yaml"
REPO = STUDY.parents[1]


def test_study_plan_is_three_variants_times_three_seeds_with_the_issue_settings(capsys):
    from orchestrate.sweep import main as sweep_main

    assert sweep_main([str(STUDY), "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "9 trials (3 grid points × 3 seeds)" in out
    spec = load_sweep(STUDY)
    assert spec.storage == REPO / "runs" / "cpu_study"  # checkpoints under the (git-ignored) run folder
    flats = {item.plan.trial_id: item.flat for item in resolve_trial_configs(spec, expand_trials(spec))}
    assert len(flats) == 9
    by_variant: dict[str, list[dict[str, str]]] = {}
    for flat in flats.values():
        by_variant.setdefault(flat["model.variant"], []).append(flat)
        assert flat["data.dataset"] == "synthetic" and flat["data.crop"] == "[128, 256]"
        assert flat["model.max_disp"] == "64" and flat["model.backbone"] == "psmnet"
        assert (flat["model.feature_channels"], flat["model.agg_channels"]) == ("16", "16")  # half width
        assert flat["train.precision"] == "bf16" and flat["train.num_threads"] == "1"
        assert flat["train.max_steps"] == "1000" and flat["train.eval_every"] == "100"
    assert sorted(by_variant) == ["adaptive", "baseline", "uniform"]
    for variant, flats_of in by_variant.items():
        assert sorted(int(f["train.seed"]) for f in flats_of) == [0, 1, 2], variant
    uniform, adaptive = by_variant["uniform"][0], by_variant["adaptive"][0]
    assert (uniform["loss.sigma"], uniform["loss.s"]) == ("1.2", "0.0")
    assert {k: adaptive[f"loss.{k}"] for k in ("s", "eps", "alpha", "lambda_conf", "lambda_reg")} == {
        "s": "1.0", "eps": "1.0", "alpha": "5.0", "lambda_conf": "8.0", "lambda_reg": "0.1"}


def test_evaluate_before_the_sweep_ran_says_how_to_run_it(tmp_path, capsys):
    path = _study_copy(tmp_path)
    assert main([str(path), "--smoke"]) == 2
    err = capsys.readouterr().err
    assert "summary.csv does not exist" in err and f"python -m orchestrate.sweep {path} --smoke" in err


def _study_copy(tmp_path: Path) -> Path:
    """The study's sweep file with only its storage moved into ``tmp_path`` (base: the shipped config)."""
    raw = yaml.safe_load(STUDY.read_text(encoding="utf-8"))
    raw["storage"] = str(tmp_path / "study")
    path = tmp_path / "cpu_study.yaml"
    path.write_text(yaml.safe_dump(raw, sort_keys=False), encoding="utf-8")
    return path


@pytest.mark.ray
@pytest.mark.slow
def test_tiny_study_runs_and_every_trial_is_evaluated_on_both_sets(ray_session, tmp_path):
    pytest.importorskip("skimage")
    from mlflow.tracking import MlflowClient

    from orchestrate.sweep import prepare, run_sweep

    spec, resolved = prepare(_study_copy(tmp_path), smoke=True)
    assert [item.flat["model.variant"] for item in resolved] == ["baseline", "uniform", "adaptive"]
    outcome = run_sweep(spec, resolved, progress_interval_s=60)
    assert outcome.ok, [(r.trial_id, r.status, r.error) for r in outcome.rows]

    sets = [EvalSet("test", "test"), EvalSet("motorcycle", "test", ("data.dataset=motorcycle",))]
    written = evaluate_sweep(spec, sets, overrides=["eval.max_samples=2"])
    folder = spec.workdir / EVALUATION_DIR
    summary = json.loads((folder / "summary.json").read_text(encoding="utf-8"))
    assert summary["checkpoint"] == "final" and len(summary["trials"]) == 3
    for trial_id, info in summary["trials"].items():
        assert Path(info["checkpoint"]).name == "step-00000004.pt", trial_id  # the final model, not best.pt
    client = MlflowClient(spec.mlflow.tracking_uri)
    for set_name, groups in summary["sets"].items():
        assert sorted(groups) == ["variant=adaptive_s=1", "variant=baseline_s=1", "variant=uniform_s=0"]
        # σ exists only in the adaptive model: only its rows carry the sparsification analysis
        assert {g for g, m in groups.items() if "sparsification/ause" in m} == {"variant=adaptive_s=1"}
        assert groups["variant=adaptive_s=1"]["sparsification/random_ause"]["n"] == 1
        for trial_id, info in summary["trials"].items():
            metrics = json.loads((folder / set_name / trial_id / "metrics.json").read_text(encoding="utf-8"))
            assert metrics["metrics"]["num_images"] == (1.0 if set_name == "motorcycle" else 2.0)
            assert groups[info["group"]]["epe"]["values"] == [metrics["metrics"]["epe"]]
            row = next(r for r in outcome.rows if r.trial_id == trial_id)
            assert client.get_run(row.run_id).data.metrics[f"{set_name}/epe"] == pytest.approx(
                metrics["metrics"]["epe"])
    assert {"summary.md", "summary.json", "sparsification_test.png", "sparsification_motorcycle.png"} <= {
        p.name for p in written["files"]}
    text = (folder / "summary.md").read_text(encoding="utf-8")
    assert "## test" in text and "## motorcycle" in text and "| variant=adaptive_s=1 | 1 |" in text
    children = client.search_runs([client.get_experiment_by_name(spec.mlflow.experiment).experiment_id])
    parent = {r.data.tags[TAG_PARENT] for r in children if r.data.tags.get(TAG_ROLE) == "trial"}
    assert len(parent) == 1 and len({r.data.tags[TAG_TRIAL] for r in children if TAG_TRIAL in r.data.tags}) == 3
    artifacts = {Path(a.path).name for a in client.list_artifacts(parent.pop(), EVALUATION_DIR)}
    assert {"summary.md", "summary.json", "sparsification_test.png"} <= artifacts

    # a second run keeps every finished evaluation (nothing re-run, nothing rewritten)
    stamps = {p: p.stat().st_mtime_ns for p in folder.glob("*/*/metrics.json")}
    assert len(stamps) == 6
    evaluate_sweep(spec, sets, overrides=["eval.max_samples=2"], mlflow=False)
    assert {p: p.stat().st_mtime_ns for p in folder.glob("*/*/metrics.json")} == stamps
    # other overrides are another evaluation: done again, not the old numbers kept
    evaluate_sweep(spec, sets[:1], overrides=["eval.max_samples=1"], mlflow=False)
    redone = {p for p in folder.glob("test/*/metrics.json") if p.stat().st_mtime_ns != stamps[p]}
    assert len(redone) == 3 and all(json.loads(p.read_text())["metrics"]["num_images"] == 1.0 for p in redone)


def test_compare_gives_the_difference_welch_p_and_whether_it_beats_the_seed_spread():
    results = {f"{g}{i}": {"metrics": {"epe": v}} for g, vals in (("a", [1.0, 2.0, 3.0]), ("b", [4.0, 5.0, 6.0]),
                                                                    ("c", [2.5])) for i, v in enumerate(vals)}
    trials = [TrialEntry(name, name[0], int(name[1:]), Path("/x.pt"), None) for name in results]
    groups = aggregate(results, trials)
    assert groups["a"]["epe"]["mean"] == 2.0 and groups["a"]["epe"]["std"] == 1.0 and groups["c"]["epe"]["n"] == 1
    pairs = {(r["first"], r["second"]): r for r in compare(groups)}
    assert sorted(pairs) == [("a", "b"), ("a", "c"), ("b", "c")]
    # Welch by hand: t = (2 - 5) / sqrt(1/3 + 1/3) = -3.674, df = 4 -> two-sided p = 0.0213
    assert pairs["a", "b"]["difference"] == -3.0 and pairs["a", "b"]["p"] == pytest.approx(0.02131, abs=1e-4)
    assert pairs["a", "b"]["exceeds_spread"] and not pairs["a", "c"]["exceeds_spread"]
    assert pairs["a", "c"]["p"] is None  # one seed: no test


def test_sparsification_plot_draws_each_points_mean_curves(tmp_path, monkeypatch):
    """Per grid point with σ: the σ / random / oracle curves averaged over its seeds, written as a PNG."""
    import orchestrate.evaluate as evaluate
    from orchestrate.evaluate import plot_sparsification

    def spars(scale: float) -> dict:
        return {"fractions": [0.0, 0.5], "sigma_curve": [1.0, 0.5 * scale], "random_curve": [1.0, 1.0],
                "oracle_curve": [1.0, 0.1 * scale]}

    results = {"a0": {"sparsification": spars(1.0)}, "a1": {"sparsification": spars(0.5)}, "b0": {}}
    trials = [TrialEntry(name, name[0], int(name[1:]), Path("/x.pt"), None) for name in results]
    path = plot_sparsification("test", results, trials, tmp_path / "sparsification_test.png")
    assert path == tmp_path / "sparsification_test.png" and path.stat().st_size > 1000
    assert plot_sparsification("test", {"b0": {}}, trials[2:], tmp_path / "none.png") is None
    assert not (tmp_path / "none.png").exists()
    figures = []
    monkeypatch.setattr(evaluate, "atomic_write_figure", lambda path, fig: figures.append(fig) or path)
    plot_sparsification("test", results, trials, tmp_path / "again.png")
    lines = {line.get_label(): list(line.get_ydata()) for line in figures[0].axes[0].get_lines()}
    assert lines["a: by σ (mean of 2)"] == [1.0, 0.375]
    assert lines["oracle (by error) (mean of 2)"] == pytest.approx([1.0, 0.075])
