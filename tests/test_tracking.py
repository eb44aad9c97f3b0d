"""MLflow tracking: a run in a temporary SQLite store records params, metrics, tags and artifacts; an
unreachable server warns once and never stops training."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import socket
import threading
import time
import warnings

import pytest

from acfnet import tracking
from acfnet.config import TrackingConfig
from acfnet.tracking import (
    MAX_PARAM_VALUE_LENGTH,
    Tracker,
    resolve_tracking_uri,
    truncate_params,
)
from tests.fresh_process import heavy_modules_loaded_by


def _client(uri):
    from mlflow.tracking import MlflowClient

    return MlflowClient(tracking_uri=uri)


def test_import_acfnet_tracking_does_not_import_mlflow():
    assert heavy_modules_loaded_by(["acfnet.tracking", "acfnet.config"], heavy=["mlflow"]) == []


def test_default_uri_is_sqlite_beside_the_runs(tmp_path, monkeypatch):
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    uri, artifacts = resolve_tracking_uri(TrackingConfig(), tmp_path / "runs" / "exp1")
    assert uri == f"sqlite:///{tmp_path / 'runs' / 'mlflow.db'}"
    assert artifacts == (tmp_path / "runs" / "mlartifacts").as_uri()
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://example:5000")
    assert resolve_tracking_uri(TrackingConfig(), tmp_path)[0] == "http://example:5000"
    assert resolve_tracking_uri(TrackingConfig(tracking_uri="sqlite:///x.db"), tmp_path)[0] == "sqlite:///x.db"


def test_batches_respect_mlflow_per_call_limits(tmp_path):
    """Tags and params go in calls of at most 100, metrics of at most 1000, and none is lost."""
    calls = []

    class Client:
        def log_batch(self, run_id, **batch):
            calls.append((run_id, {kind: [item.key for item in items] for kind, items in batch.items()}))

        def get_run(self, run_id):
            return type("Run", (), {"data": type("Data", (), {"params": {"p0": "0"}})()})()

    tracker = Tracker(TrackingConfig(), out_dir=tmp_path)
    tracker._client, tracker.run_id = Client(), "r"
    tracker._set_tags({f"t{i}": "v" for i in range(150)})
    tracker._log_params({f"p{i}": str(i) for i in range(201)})  # p0 is already recorded
    tracker._log_metrics({f"m{i}": float(i) for i in range(2500)}, step=3)
    sizes = [(kind, len(keys)) for _, batch in calls for kind, keys in batch.items()]
    assert sizes == [("tags", 100), ("tags", 50), ("params", 100), ("params", 100),
                     ("metrics", 1000), ("metrics", 1000), ("metrics", 500)]
    logged = {kind: [key for _, batch in calls for key in batch.get(kind, [])] for kind in ("params", "metrics")}
    assert logged["params"] == [f"p{i}" for i in range(1, 201)] and len(set(logged["metrics"])) == 2500
    assert all(run_id == "r" for run_id, _ in calls)


def test_long_params_are_truncated_safely():
    safe = truncate_params({"a": "x" * 10_000, "k" * 300: 1})
    assert len(safe["a"]) == MAX_PARAM_VALUE_LENGTH and safe["a"].endswith("[truncated]")
    assert all(len(k) <= 250 for k in safe)


@pytest.fixture
def store(tmp_path):
    return f"sqlite:///{tmp_path / 'mlflow.db'}"


def test_run_records_params_metrics_tags_and_artifacts(tmp_path, store):
    artifact = tmp_path / "out" / "note.txt"
    artifact.parent.mkdir()
    artifact.write_text("hello")
    cfg = TrackingConfig(tracking_uri=store, experiment="unit", tags={"sweep": "sigma"})
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # no failure warning may be issued
        tracker = Tracker(cfg, out_dir=tmp_path / "out", run_name="r1")
        tracker.start({"loss.sigma": "1.2", "train.lr": "0.001"})
        for step in (1, 2, 3):
            tracker.log_metrics({"train/total": 1.0 / step, "train/lr": 1e-3}, step)
        tracker.log_metrics({"val/epe": 0.5}, 3)
        tracker.log_artifact(artifact)
        tracker.log_dict({"epe": 0.5}, "metrics.json")
        tracker.close("FINISHED")
    assert not tracker.failed and tracker.run_id
    client = _client(store)
    run = client.get_run(tracker.run_id)
    assert run.data.params == {"loss.sigma": "1.2", "train.lr": "0.001"}
    assert run.data.tags["sweep"] == "sigma" and run.info.run_name == "r1"
    assert run.info.status == "FINISHED"
    history = client.get_metric_history(tracker.run_id, "train/total")
    assert [(m.step, m.value) for m in history] == [(1, 1.0), (2, 0.5), (3, pytest.approx(1 / 3))]
    assert run.data.metrics["val/epe"] == 0.5
    names = sorted(a.path for a in client.list_artifacts(tracker.run_id))
    assert names == ["metrics.json", "note.txt"]
    experiment = client.get_experiment(run.info.experiment_id)
    assert experiment.artifact_location == (tmp_path / "mlartifacts").as_uri()
    state = json.loads((tmp_path / "out" / "tracking.json").read_text())
    assert state["run_id"] == tracker.run_id


def test_attach_to_existing_run_and_nest_under_parent(tmp_path, store):
    client = _client(store)
    experiment = client.create_experiment("orchestrated")
    parent = client.create_run(experiment).info.run_id
    child = client.create_run(experiment, tags={"mlflow.parentRunId": parent}).info.run_id
    tracker = Tracker(TrackingConfig(tracking_uri=store, run_id=child, parent_run_id=parent), out_dir=tmp_path)
    tracker.start({"a": 1})
    tracker.log_metrics({"m": 2.0}, 1)
    tracker.close("FINISHED")
    assert tracker.run_id == child and not tracker.failed
    run = client.get_run(child)
    assert run.data.params == {"a": "1"} and run.data.metrics == {"m": 2.0}
    assert run.data.tags["mlflow.parentRunId"] == parent

    # A new run nested under the parent.
    nested = Tracker(
        TrackingConfig(tracking_uri=store, experiment="orchestrated", parent_run_id=parent),
        out_dir=tmp_path / "n",
        run_name="child2",
    )
    nested.start({})
    nested.close()
    assert client.get_run(nested.run_id).data.tags["mlflow.parentRunId"] == parent


def test_resumed_run_continues_the_recorded_run(tmp_path, store):
    cfg = TrackingConfig(tracking_uri=store)
    first = Tracker(cfg, out_dir=tmp_path)
    first.start({"p": 1})
    first.close("KILLED")
    second = Tracker(cfg, out_dir=tmp_path, resume=True)
    second.start({"p": 1})
    second.close()
    assert second.run_id == first.run_id and not second.failed
    fresh = Tracker(cfg, out_dir=tmp_path, resume=False)
    fresh.start({"p": 1})
    fresh.close()
    assert fresh.run_id != first.run_id


def test_unreachable_server_warns_once_and_goes_on(tmp_path, monkeypatch):
    monkeypatch.setattr(tracking, "SERVER_WAIT_S", 0.0)  # no wait for a server to come up
    tracker = Tracker(TrackingConfig(tracking_uri="http://127.0.0.1:9"), out_dir=tmp_path, flush_timeout_s=20)
    with pytest.warns(RuntimeWarning, match="MLflow tracking disabled") as record:
        tracker.start({"a": 1})
        for step in range(5):
            tracker.log_metrics({"loss": 1.0}, step)  # returns at once, never raises
        tracker.close("FINISHED")
    assert tracker.failed and "127.0.0.1:9" in str(record[0].message)
    assert sum("MLflow tracking disabled" in str(w.message) for w in record) == 1


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_a_restarting_server_is_waited_for(monkeypatch):
    """A server that starts listening a second late (a restart during a sweep) is reached, not given up."""
    port = _free_port()
    listening = threading.Event()

    def listen_late() -> None:
        time.sleep(1.0)
        with socket.socket() as server:
            server.bind(("127.0.0.1", port))
            server.listen()
            listening.set()
            server.settimeout(30)
            with contextlib.suppress(OSError):
                server.accept()[0].close()

    thread = threading.Thread(target=listen_late, daemon=True)
    thread.start()
    start = time.monotonic()
    monkeypatch.setattr(tracking, "SERVER_WAIT_S", 20.0, raising=False)
    tracking._check_reachable(f"http://127.0.0.1:{port}")  # what a run's start calls
    assert listening.is_set() and time.monotonic() - start < 15
    thread.join(timeout=30)


def test_a_server_that_never_comes_gives_up_after_the_wait():
    port = _free_port()
    start = time.monotonic()
    with pytest.raises(OSError):
        tracking._check_reachable(f"http://127.0.0.1:{port}", wait_s=1.0)
    assert 0.5 <= time.monotonic() - start < 10
    start = time.monotonic()
    with pytest.raises(OSError):
        tracking._check_reachable(f"http://127.0.0.1:{port}", wait_s=0.0)  # one try
    assert time.monotonic() - start < 5


def test_disabled_tracker_is_a_no_op(tmp_path):
    tracker = Tracker(dataclasses.replace(TrackingConfig(), enabled=False), out_dir=tmp_path)
    tracker.start({"a": 1})
    tracker.log_metrics({"m": 1.0}, 1)
    tracker.close()
    assert tracker.run_id is None and not (tmp_path / "tracking.json").exists()


def test_git_commit_tags_name_the_commit_and_whether_tracked_files_changed(tmp_path):
    import subprocess

    assert tracking.git_commit_tags(tmp_path) == {}  # not a git checkout

    def git(*args):
        return subprocess.run(["git", "-C", str(tmp_path), *args], check=True, capture_output=True, text=True).stdout

    git("init", "-q")
    (tmp_path / "a.txt").write_text("1")
    git("add", "a.txt")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "x")
    sha = git("rev-parse", "HEAD").strip()
    assert tracking.git_commit_tags(tmp_path) == {"mlflow.source.git.commit": sha, "acfnet.git_dirty": "false"}
    (tmp_path / "untracked.txt").write_text("ignored")
    assert tracking.git_commit_tags(tmp_path)["acfnet.git_dirty"] == "false"
    (tmp_path / "a.txt").write_text("2")
    assert tracking.git_commit_tags(tmp_path)["acfnet.git_dirty"] == "true"
