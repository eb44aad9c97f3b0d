"""Sweeps tracked by a real ``mlflow server --serve-artifacts`` over HTTP, with a SQLite and a PostgreSQL backend.

The servers are started by the tests (``tests/orchestrate/servers.py``: 127.0.0.1, free port, own temporary
folder, stopped afterwards). The assertions read only what MLflow holds and what the sweep writes for the user
(summary, checkpoints), not the sweep's internal state files:

* one parent and one child per trial, FINISHED, with params, metric histories and artifacts (report plots, best
  checkpoint) that went through the server's artifact proxy: they lie under the server's
  ``--artifacts-destination``, not in a local folder, and download through the client byte for byte;
* a trial SIGKILLed after its first checkpoint is retried by Ray into the same child run;
* running the same command again makes no new run and logs nothing twice;
* a driver killed mid-sweep leaves RUNNING runs behind; the same command again finishes them in place, so no
  run stays RUNNING and none is duplicated;
* on a Ray cluster with token authentication, started without the MLflow credentials, trials log to a server
  behind ``--app-name basic-auth`` with the credentials the driver was given (``orchestrate.cluster``).
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest

from orchestrate.runs import TAG_PARENT, TAG_ROLE, TAG_TRIAL
from orchestrate.sweep import prepare, run_sweep
from tests.orchestrate.conftest import read_summary_csv, write_tiny_sweep
from tests.orchestrate.servers import MlflowServer, free_port, mlflow_server, postgres_bin_dir, postgres_cluster
from tests.orchestrate.test_ray_loopback import process_tree

pytestmark = [pytest.mark.ray, pytest.mark.slow]

REPO_ROOT = Path(__file__).resolve().parents[2]
#: The server's optional job runner (GenAI jobs, eight worker processes) is not needed to track sweeps.
SERVER_ENV = {"MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}


def _skip_or_fail(reason: str) -> None:
    """Skip locally; in CI (``CI=true``) a missing server is a failure, so a green run never hides it."""
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(f"{reason} (CI must run the tracking-server tests: install it in .ci/run)")
    pytest.skip(reason)


@contextlib.contextmanager
def _server(backend: str, root: Path) -> Iterator[MlflowServer]:
    if backend == "sqlite":
        with mlflow_server(root, f"sqlite:///{root / 'mlflow.db'}", env=SERVER_ENV) as server:
            yield server
        return
    if postgres_bin_dir() is None:
        _skip_or_fail("PostgreSQL binaries (initdb, pg_ctl) not found: apt-get install postgresql")
    try:
        import psycopg  # noqa: F401  (SQLAlchemy's driver for postgresql:// URIs)
    except ImportError:
        _skip_or_fail("the psycopg driver is not installed: pip install -e '.[server]'")
    with postgres_cluster() as pg, mlflow_server(root, pg.uri, env={**SERVER_ENV, **pg.env}) as server:
        yield server


@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def tracking_server(request, tmp_path_factory):
    """One server per backend for this module's tests (each test uses its own experiment)."""
    with _server(request.param, tmp_path_factory.mktemp(f"mlflow-{request.param}")) as server:
        yield server


def _runs(uri: str, experiment: str) -> tuple[list, list]:
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=uri)
    found = client.get_experiment_by_name(experiment)
    if found is None:
        return [], []
    runs = client.search_runs([found.experiment_id], max_results=1000)
    return ([r for r in runs if r.data.tags.get(TAG_ROLE) == "parent"],
            [r for r in runs if r.data.tags.get(TAG_ROLE) == "trial"])


def _history(uri: str, run_id: str, key: str) -> list[tuple[int, float]]:
    from mlflow.tracking import MlflowClient

    return sorted((m.step, m.value) for m in MlflowClient(tracking_uri=uri).get_metric_history(run_id, key))


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _sweep_command(path: Path) -> list[str]:
    return [sys.executable, "-m", "orchestrate.sweep", str(path), "--num-cpus", "2", "--progress-interval", "60"]


def _sweep_env() -> dict[str, str]:
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT)}
    env.pop("RAY_ADDRESS", None)
    env.pop("MLFLOW_TRACKING_URI", None)
    return env


def test_sweep_through_the_tracking_server(ray_session, tracking_server, tmp_path):
    uri = tracking_server.uri
    experiment = "http-sweep"
    path = write_tiny_sweep(tmp_path / "sweep", name="http", mlflow={"tracking_uri": uri, "experiment": experiment})
    spec, resolved = prepare(path)
    assert spec.mlflow.tracking_uri == uri and len(resolved) == 2
    victim = resolved[0].plan.trial_id
    outcome = run_sweep(spec, resolved, kill_after_checkpoint=[victim], progress_interval_s=60)
    assert outcome.ok, [(r.trial_id, r.status, r.error) for r in outcome.rows]

    from mlflow.artifacts import download_artifacts
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name(experiment)
    assert exp.artifact_location.startswith("mlflow-artifacts:"), exp.artifact_location  # the server's proxy
    parents, children = _runs(uri, experiment)
    assert len(parents) == 1 and parents[0].info.status == "FINISHED"
    parent_id = parents[0].info.run_id
    assert len(children) == 2 and {c.info.status for c in children} == {"FINISHED"}
    assert {c.data.tags[TAG_PARENT] for c in children} == {parent_id}
    by_trial = {c.data.tags[TAG_TRIAL]: c for c in children}
    assert set(by_trial) == {r.plan.trial_id for r in resolved}
    for item in resolved:
        child = by_trial[item.plan.trial_id]
        assert child.data.params["loss.sigma"] == item.flat["loss.sigma"]
        assert child.data.params["train.seed"] == str(item.plan.seed)
        assert [step for step, _ in _history(uri, child.info.run_id, "val/epe")][-1] == 4

    # artifacts went through the proxy into the server's destination, and come back byte for byte
    stored = tracking_server.artifacts_destination / exp.experiment_id
    report = {Path(a.path).name for a in client.list_artifacts(parent_id, "report")}
    assert {"summary.md", "summary.csv", "learning_curves.png"} <= report
    assert (stored / parent_id / "artifacts" / "report" / "learning_curves.png").is_file()
    rows = {row["trial_id"]: row for row in read_summary_csv(outcome.files["summary"][1])}
    for trial_id, child in by_trial.items():
        best_local = Path(rows[trial_id]["checkpoint"])
        assert best_local.is_file()
        on_server = stored / child.info.run_id / "artifacts" / "checkpoints" / "best" / best_local.name
        assert on_server.is_file(), sorted(p.name for p in stored.rglob("*.pt"))
        fetched = Path(download_artifacts(run_id=child.info.run_id, artifact_path=f"checkpoints/best/{best_local.name}",
                                          dst_path=str(tmp_path / "download" / trial_id), tracking_uri=uri))
        assert _sha256(fetched) == _sha256(best_local) == _sha256(on_server)
    assert not list(spec.storage.rglob("mlartifacts")) and not list(spec.storage.rglob("mlruns"))
    histories = {c.info.run_id: _history(uri, c.info.run_id, "val/epe") for c in children}

    # the same command again: nothing new, nothing logged twice
    again = subprocess.run(_sweep_command(path), capture_output=True, text=True, timeout=600, env=_sweep_env(),
                           cwd=REPO_ROOT)
    assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
    parents2, children2 = _runs(uri, experiment)
    assert [p.info.run_id for p in parents2] == [parent_id] and parents2[0].info.status == "FINISHED"
    assert {c.info.run_id for c in children2} == set(histories)
    assert {c.info.status for c in children2} == {"FINISHED"}
    assert {c.info.run_id: _history(uri, c.info.run_id, "val/epe") for c in children2} == histories


def _kill_tree(root: int) -> None:
    for pid in process_tree(root):
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)


@pytest.mark.parametrize("tracking_server", ["postgresql"], indirect=True)
def test_driver_killed_mid_sweep_resumes_without_zombie_runs(tracking_server, tmp_path):
    """On the PostgreSQL backend only (a cluster's choice; the HTTP path is the same for SQLite)."""
    uri = tracking_server.uri
    experiment = "http-crash"
    budget = {"train.max_steps": 24, "train.eval_every": 4, "train.checkpoint_every": 4}
    path = write_tiny_sweep(tmp_path / "sweep", name="crash", overrides=budget,
                            mlflow={"tracking_uri": uri, "experiment": experiment})
    driver = subprocess.Popen(_sweep_command(path), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              env=_sweep_env(), cwd=REPO_ROOT, start_new_session=True)
    try:
        deadline = time.monotonic() + 300
        while True:  # kill the driver (and its Ray) once a trial is running and has logged an evaluation
            assert driver.poll() is None, "the sweep ended before it could be killed mid-trial"
            assert time.monotonic() < deadline, "no trial logged an evaluation in time"
            _, children = _runs(uri, experiment)
            if any(c.info.status == "RUNNING" and "val/epe" in c.data.metrics for c in children):
                break
            time.sleep(0.5)
    finally:
        _kill_tree(driver.pid)
        driver.wait(timeout=60)
    parents, children = _runs(uri, experiment)
    zombies = [r.info.run_id for r in parents + children if r.info.status == "RUNNING"]
    assert zombies, "the kill left no RUNNING run: the test would not show that the resume ends them"

    again = subprocess.run(_sweep_command(path), capture_output=True, text=True, timeout=600, env=_sweep_env(),
                           cwd=REPO_ROOT)
    assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
    parents2, children2 = _runs(uri, experiment)
    assert len(parents2) == 1 and parents2[0].info.run_id == parents[0].info.run_id
    assert parents2[0].info.status == "FINISHED"
    assert len(children2) == 2 and {c.info.run_id for c in children2} == {c.info.run_id for c in children}
    assert {c.info.status for c in children2} == {"FINISHED"}
    for child in children2:
        assert _history(uri, child.info.run_id, "val/epe")[-1][0] == 24  # each trial trained to the end


@contextlib.contextmanager
def _ray_head(temp_dir: Path, env: dict[str, str]) -> Iterator[str]:
    """``ray start --head --block`` on 127.0.0.1 (one node, 2 CPUs) with ``env``; its process group is stopped and
    ``temp_dir`` (short, for Ray's socket paths, so not pytest's ``tmp_path``) removed."""
    port = free_port()
    ray_bin = Path(sys.executable).parent / "ray"
    head = subprocess.Popen([str(ray_bin), "start", "--head", "--node-ip-address", "127.0.0.1", "--port", str(port),
                             "--num-cpus", "2", "--include-dashboard=false", f"--temp-dir={temp_dir}", "--block"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, start_new_session=True)
    try:
        yield f"127.0.0.1:{port}"
    finally:
        for signum in (signal.SIGTERM, signal.SIGKILL):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(head.pid, signum)
            with contextlib.suppress(subprocess.TimeoutExpired):
                head.wait(timeout=60)
                break
        shutil.rmtree(temp_dir, ignore_errors=True)


def test_cluster_trials_log_to_a_server_behind_basic_auth(tmp_path):
    try:
        import flask_wtf  # noqa: F401  (MLflow's basic-auth app needs it)
    except ImportError:
        _skip_or_fail("MLflow's basic-auth app needs Flask-WTF: pip install -e '.[server]'")
    password = secrets.token_urlsafe(18)
    auth_ini = tmp_path / "basic_auth.ini"
    auth_ini.write_text("[mlflow]\ndefault_permission = READ\n"
                        f"database_uri = sqlite:///{tmp_path / 'basic_auth.db'}\nadmin_username = admin\n"
                        "authorization_function = mlflow.server.auth:authenticate_request_basic_auth\n")
    server_env = {**SERVER_ENV, "MLFLOW_AUTH_CONFIG_PATH": str(auth_ini), "MLFLOW_AUTH_ADMIN_PASSWORD": password,
                  "MLFLOW_FLASK_SERVER_SECRET_KEY": secrets.token_hex(16)}
    with mlflow_server(tmp_path / "server", f"sqlite:///{tmp_path / 'mlflow.db'}", env=server_env,
                       app_name="basic-auth") as server:
        with pytest.raises(urllib.error.HTTPError) as refused:  # the server really wants credentials
            urllib.request.urlopen(f"{server.uri}/api/2.0/mlflow/experiments/search?max_results=1", timeout=30)
        assert refused.value.code == 401
        token = secrets.token_hex(32)
        ray_auth = {"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": token}
        head_env = {k: v for k, v in _sweep_env().items() if not k.startswith("MLFLOW_TRACKING_")}
        with _ray_head(Path(tempfile.mkdtemp(prefix="ray-auth-", dir="/tmp")), {**head_env, **ray_auth}) as address:
            path = write_tiny_sweep(tmp_path / "sweep", name="auth", grid={"loss.sigma": [1.2]},
                                    mlflow={"tracking_uri": server.uri, "experiment": "auth-sweep"})
            driver_env = {**_sweep_env(), **ray_auth, "MLFLOW_TRACKING_USERNAME": "admin",
                          "MLFLOW_TRACKING_PASSWORD": password}
            deadline = time.monotonic() + 180
            while True:
                proc = subprocess.run([*_sweep_command(path), "--address", address], capture_output=True, text=True,
                                      timeout=600, env=driver_env, cwd=REPO_ROOT)
                output = proc.stdout + proc.stderr
                if proc.returncode == 0 or "Could not" not in output or time.monotonic() > deadline:
                    break
                time.sleep(2)  # the head node was not up yet
            assert proc.returncode == 0, output[-4000:]
            assert "warning: joining" not in output  # loopback, and token authentication on
        os.environ.update({"MLFLOW_TRACKING_USERNAME": "admin", "MLFLOW_TRACKING_PASSWORD": password})
        try:
            parents, children = _runs(server.uri, "auth-sweep")
            assert len(parents) == 1 and parents[0].info.status == "FINISHED"
            assert len(children) == 1 and children[0].info.status == "FINISHED"
            # params and metrics are logged by the trial, on the cluster: it had the credentials
            assert children[0].data.params.get("loss.sigma") == "1.2"
            assert _history(server.uri, children[0].info.run_id, "val/epe")[-1][0] == 4
        finally:
            os.environ.pop("MLFLOW_TRACKING_USERNAME", None)
            os.environ.pop("MLFLOW_TRACKING_PASSWORD", None)
