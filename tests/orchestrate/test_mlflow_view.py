"""What the MLflow UI gets from a sweep (no Ray): a training experiment, a runs view of the children sorted by the
metric with the grid as columns, bookkeeping out of the params, the trials' own start / end times, the table."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from acfnet.engine.hooks.tracking import split_bookkeeping
from orchestrate.mlflow_view import (
    EXPERIMENT_KIND_TAG,
    SHARED_VIEW_PREFIX,
    TRAINING_KIND,
    publish_view,
    runs_view_url,
)
from orchestrate.runs import SweepRuns
from orchestrate.spec import expand_trials, load_sweep
from orchestrate.trial import INTERVALS_FILE
from tests.orchestrate.conftest import write_tiny_sweep

pytest.importorskip("mlflow")


@pytest.fixture(scope="module")
def sweep_runs(tmp_path_factory):
    """One store for the module (creating an MLflow SQLite store takes seconds); each test touches its own runs."""
    folder = tmp_path_factory.mktemp("view")
    spec = load_sweep(write_tiny_sweep(folder, grid={"loss.sigma": [0.8, 1.2]}, seeds=[0, 1]))
    runs = SweepRuns(spec, uid="test")
    parent = runs.parent()
    children = {p.trial_id: runs.child(p.trial_id, p.group_id, point=p.point, seed=p.seed)
                for p in expand_trials(spec)}
    return spec, runs, parent, children


def test_the_experiment_is_a_training_experiment(sweep_runs):
    _, runs, _, _ = sweep_runs
    assert runs.client.get_experiment(runs.experiment_id).tags[EXPERIMENT_KIND_TAG] == TRAINING_KIND


def test_an_experiment_kind_set_by_someone_else_is_kept(tmp_path):
    spec = load_sweep(write_tiny_sweep(tmp_path))
    from mlflow.tracking import MlflowClient

    spec.storage.mkdir(parents=True)
    client = MlflowClient(spec.mlflow.tracking_uri)
    experiment = client.create_experiment(spec.mlflow.experiment)
    client.set_experiment_tag(experiment, EXPERIMENT_KIND_TAG, "genai_development")
    SweepRuns(spec, uid="x")
    assert client.get_experiment(experiment).tags[EXPERIMENT_KIND_TAG] == "genai_development"


def test_the_runs_view_lists_the_children_sorted_by_the_metric_with_the_grid_as_columns(sweep_runs):
    _, runs, parent, children = sweep_runs
    key = publish_view(runs.client, runs.experiment_id, parent)
    tags = runs.client.get_experiment(runs.experiment_id).tags
    state = json.loads(tags[SHARED_VIEW_PREFIX + key])
    assert state["orderByKey"] == "metrics.`val/epe`" and state["orderByAsc"] is True  # min: best first
    assert "params.`loss.sigma`" in state["selectedColumns"] and "metrics.`val/epe`" in state["selectedColumns"]
    # the filter the UI sends selects exactly this sweep's children
    found = runs.client.search_runs([runs.experiment_id], filter_string=state["searchFilter"])
    assert {r.info.run_id for r in found} == set(children.values())
    url = runs_view_url("http://127.0.0.1:5123", runs.experiment_id, key)
    assert url == (f"http://127.0.0.1:5123/#/experiments/{runs.experiment_id}/runs?workflowType=machine_learning"
                   f"&viewStateShareKey={key}")


def test_bookkeeping_keys_become_tags_not_params():
    flat = {"out_dir": "/s/trials/a", "tracking.run_id": "abc", "tracking.experiment": "e", "loss.sigma": "1.2",
            "train.seed": "0", "data.root": "/data"}
    params, tags = split_bookkeeping(flat)
    assert params == {"loss.sigma": "1.2", "train.seed": "0", "data.root": "/data"}
    assert tags == {"acfnet.config.out_dir": "/s/trials/a", "acfnet.config.tracking.run_id": "abc",
                    "acfnet.config.tracking.experiment": "e"}


def test_a_child_run_gets_its_trials_own_start_and_end(sweep_runs):
    spec, runs, _, children = sweep_runs
    plan = expand_trials(spec)[0]
    run_id = children[plan.trial_id]
    created = runs.client.get_run(run_id).info.start_time
    first, second = time.time() + 100, time.time() + 200  # two attempts (a retry), later than the run's creation
    plan.out_dir.mkdir(parents=True)
    (plan.out_dir / INTERVALS_FILE).write_text(
        json.dumps({"start": first, "end": first + 30}) + "\n" + '{"start": ' + "\n"  # a line cut by a SIGKILL
        + json.dumps({"start": second, "end": second + 40}) + "\n")
    runs.set_status(run_id, "FINISHED")
    assert runs.set_trial_times(run_id, plan.out_dir)
    info = runs.client.get_run(run_id).info
    assert info.start_time == int(first * 1000) != created
    assert info.end_time == int((second + 40) * 1000)
    assert info.status == "FINISHED"
    other = runs.client.get_run(children[expand_trials(spec)[1].trial_id]).info
    assert other.start_time == pytest.approx(created, abs=60_000)  # the other runs are untouched


def test_a_trial_that_never_ran_keeps_its_times(sweep_runs):
    spec, runs, _, children = sweep_runs
    plan = expand_trials(spec)[1]
    before = runs.client.get_run(children[plan.trial_id]).info
    assert not runs.set_trial_times(children[plan.trial_id], plan.out_dir)
    after = runs.client.get_run(children[plan.trial_id]).info
    assert (after.start_time, after.end_time) == (before.start_time, before.end_time)


def test_the_parent_logs_the_ablation_as_a_table(sweep_runs):
    _, runs, parent, _ = sweep_runs
    table = {"rank": [1, 2], "loss.sigma": ["1.2", "0.8"], "val/epe mean": [2.5, 3.0], "best trial": ["a", None]}
    key = runs.log_ablation(parent, table)
    run = runs.client.get_run(parent)
    assert {"path": "report/ablation.json", "type": "table"} in json.loads(run.data.tags["mlflow.loggedArtifacts"])
    local = runs.client.download_artifacts(parent, "report/ablation.json")
    stored = json.loads(open(local).read())
    assert stored["columns"] == list(table) and stored["data"][0][:3] == [1, "1.2", 2.5]
    assert SHARED_VIEW_PREFIX + key in runs.client.get_experiment(runs.experiment_id).tags
    # a resumed sweep logs its table again: it replaces the earlier one (log_table alone would append to it)
    runs.log_ablation(parent, {**table, "val/epe mean": [2.0, 3.0]})
    stored = json.loads(open(runs.client.download_artifacts(parent, "report/ablation.json")).read())
    assert len(stored["data"]) == 2 and stored["data"][0][2] == 2.0


def test_ui_prints_the_runs_view_of_the_latest_sweep_run(sweep_runs, capsys):
    from orchestrate import ui

    spec, runs, parent, _ = sweep_runs
    for target in (spec.source, spec.storage):  # the sweep file, or its storage folder
        assert ui.main([str(target), "--print-url", "--port", "5123"]) == 0
        url = capsys.readouterr().out.strip()
        assert url.startswith("http://127.0.0.1:") and url.endswith(f"viewStateShareKey=sweep-{parent}")
        assert f"#/experiments/{runs.experiment_id}/runs?workflowType=machine_learning&" in url


def test_ui_print_url_without_a_sweep_run_says_so(tmp_path, capsys):
    from orchestrate import ui

    storage = tmp_path / "storage"
    storage.mkdir()
    (storage / "mlflow.db").touch()
    assert ui.main([str(storage), "--print-url"]) == 2
    assert "no sweep has run" in capsys.readouterr().err


def test_open_waits_for_the_server_then_opens_the_view(monkeypatch):
    import socket

    from orchestrate import ui

    opened: list[str] = []
    monkeypatch.setattr(ui.webbrowser, "open", opened.append)
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        port = server.getsockname()[1]
        thread = ui.open_when_up("http://view", port, timeout_s=20)
        time.sleep(0.8)
        assert opened == []  # nothing listens yet
        server.listen()
        thread.join(10)
    assert opened == ["http://view"]


def test_the_ui_takes_its_preferred_port_when_free_and_another_one_when_taken():
    import socket

    from orchestrate import ui

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        other = ui.free_port(port)
        assert other not in (port, 0)
    assert ui.free_port(other) == other


def test_the_runs_view_shows_the_evaluations_numbers_once_they_are_logged(sweep_runs):
    _, runs, parent, children = sweep_runs
    first = next(iter(children.values()))
    for key in ("test/epe", "test/sparsification/ause", "motorcycle/epe", "test/bad3", "train/total", "val/bad1"):
        runs.client.log_metric(first, key, 1.0)
    key = publish_view(runs.client, runs.experiment_id, parent)
    state = json.loads(runs.client.get_experiment(runs.experiment_id).tags[SHARED_VIEW_PREFIX + key])
    metrics = [c for c in state["selectedColumns"] if c.startswith("metrics.")]
    assert metrics == ["metrics.`val/epe`", "metrics.`motorcycle/epe`", "metrics.`test/epe`",
                       "metrics.`test/sparsification/ause`"]
    assert state["selectedColumns"][-1] == "attributes.`Duration`"


def test_a_server_store_skips_the_start_time_without_importing_the_database_models():
    """Behind an HTTP server the start time cannot be set; finding that out must not cost the import of MLflow's
    SQLAlchemy models (about a second, paid in every trial's finish at a sweep's end)."""
    import subprocess
    import sys

    code = (
        "import sys\n"
        "from mlflow.tracking import MlflowClient\n"
        "from orchestrate.runs import _set_start_time\n"
        "assert _set_start_time(MlflowClient('http://127.0.0.1:9'), 'run', 0) is False\n"
        "assert 'mlflow.store.tracking.sqlalchemy_store' not in sys.modules, 'the database models were imported'\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          cwd=Path(__file__).resolve().parents[2])
    assert done.returncode == 0, done.stderr
