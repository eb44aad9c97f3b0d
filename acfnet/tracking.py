"""MLflow tracking for one run — never fatal.

:class:`Tracker` records the resolved config (flattened into params), the git commit (tag), metrics per
training step and per evaluation, plots, metrics JSON and the final checkpoint (artifacts). All MLflow calls
run on one background thread; the first failure issues ONE ``RuntimeWarning`` and makes the tracker a no-op.
Which store (``tracking_uri``, ``$MLFLOW_TRACKING_URI``, else ``runs/mlflow.db``), which run (attached,
resumed, nested) and how long a starting run waits for a server: docs/training.md, "MLflow". ``mlflow`` is
imported on the background thread, on first use, so ``import acfnet`` stays cheap.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import socket
import subprocess
import threading
import time
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

from acfnet.atomic import atomic_write_json
from acfnet.config import TrackingConfig

# MLflow's limits (mlflow.utils.validation, 3.x): param values ≤ 6000 chars, keys ≤ 250, 100 params and 1000
# metrics per log_batch call.
MAX_PARAM_VALUE_LENGTH = 6000
MAX_KEY_LENGTH = 250
PARAMS_PER_BATCH = 100
METRICS_PER_BATCH = 1000
TRACKING_STATE_FILE = "tracking.json"
#: How long a run's start waits for an http(s) tracking server to accept connections (a restarting server).
SERVER_WAIT_S = 45.0
_TRUNCATION_MARK = "…[truncated]"


def resolve_tracking_uri(cfg: TrackingConfig, out_dir: str | os.PathLike[str]) -> tuple[str, str | None]:
    """``(tracking_uri, artifact_location)`` for a run writing to ``out_dir`` (docs/training.md, "MLflow").

    ``artifact_location`` is a ``file://`` URI beside the database for SQLite stores, else None (the
    server's default).
    """
    uri = (cfg.tracking_uri or os.environ.get("MLFLOW_TRACKING_URI")
           or f"sqlite:///{Path(out_dir).resolve().parent / 'mlflow.db'}")
    db_path = Path(uri.removeprefix("sqlite:///"))
    if uri.startswith("sqlite:///") and db_path.is_absolute():
        return uri, (db_path.parent / "mlartifacts").as_uri()
    return uri, None


def read_tracking_state(run_dir: str | os.PathLike[str]) -> dict[str, Any]:
    """``<run_dir>/tracking.json`` (``tracking_uri``, ``run_id``, ``experiment``), or ``{}`` if absent or unreadable."""
    try:
        state = json.loads((Path(run_dir) / TRACKING_STATE_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return state if isinstance(state, dict) else {}


def truncate_params(params: Mapping[str, Any]) -> dict[str, str]:
    """Params made safe for MLflow: keys ≤ 250 chars, values ≤ 6000 chars (cut with a visible mark)."""
    safe: dict[str, str] = {}
    for key, value in params.items():
        text = str(value)
        if len(text) > MAX_PARAM_VALUE_LENGTH:
            text = text[: MAX_PARAM_VALUE_LENGTH - len(_TRUNCATION_MARK)] + _TRUNCATION_MARK
        name = str(key)
        if len(name) > MAX_KEY_LENGTH:
            name = name[: MAX_KEY_LENGTH - 9] + "~" + format(abs(hash(name)) % 16**8, "08x")
        safe[name] = text
    return safe


def git_commit_tags(start: str | os.PathLike[str] | None = None) -> dict[str, str]:
    """``{"mlflow.source.git.commit": sha, "acfnet.git_dirty": "true"|"false"}`` of the repository holding
    ``start`` (default: this package), or ``{}`` outside a git checkout."""
    folder = Path(start) if start is not None else Path(__file__).resolve().parent

    def git(*args: str) -> str:
        command = ["git", "-C", str(folder), *args]
        return subprocess.run(command, capture_output=True, text=True, timeout=5, check=True).stdout.strip()

    try:
        sha, dirty = git("rev-parse", "HEAD"), git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):
        return {}
    return {"mlflow.source.git.commit": sha, "acfnet.git_dirty": "true" if dirty else "false"} if sha else {}


class Tracker:
    """MLflow for one run (docs/training.md, "MLflow"). Every public method returns at once and never raises.

    Use as ``tracker.start(params)`` … ``tracker.log_metrics({...}, step)`` … ``tracker.close("FINISHED")``
    (the training loop's TrackingHook closes with FAILED / KILLED on an error). ``out_dir`` receives
    ``tracking.json`` (the run id, for resuming); ``uri_base`` (default ``out_dir``) is the run folder whose
    parent holds the default SQLite store (an evaluation written elsewhere uses its training run's store).
    """

    def __init__(
        self,
        cfg: TrackingConfig,
        *,
        out_dir: str | os.PathLike[str],
        run_name: str | None = None,
        resume: bool = True,
        flush_timeout_s: float = 60.0,
        uri_base: str | os.PathLike[str] | None = None,
    ) -> None:
        self.cfg = cfg
        self.out_dir = Path(out_dir)
        self.run_name = cfg.run_name or run_name
        self.resume = resume
        self.flush_timeout_s = flush_timeout_s
        self.uri, self.artifact_location = resolve_tracking_uri(cfg, uri_base if uri_base is not None else out_dir)
        self.run_id: str | None = None
        self.failed = False
        self._client: Any = None
        self._queue: queue.Queue[tuple[Callable[[], None], str] | None] = queue.Queue()
        self._thread: threading.Thread | None = None
        self._closed = False
        self._lock = threading.Lock()

    # -- public API ------------------------------------------------------------------------------------
    @property
    def active(self) -> bool:
        """True while calls are still being recorded (enabled, not failed, not closed)."""
        return self.cfg.enabled and not self.failed and not self._closed

    def start(self, params: Mapping[str, Any] | None = None, tags: Mapping[str, str] | None = None) -> None:
        """Create or attach to the run, then record ``params`` (flattened config) and ``tags``."""
        self._submit(lambda: self._start(dict(params or {}), dict(tags or {})), "starting the run")

    def log_metrics(self, metrics: Mapping[str, Any], step: int) -> None:
        """Record scalar ``metrics`` (floats, ints or 0-d tensors) at ``step``; non-numbers are dropped."""
        values = {str(key): number for key, value in metrics.items() if (number := _as_float(value)) is not None}
        if values:
            self._submit(lambda: self._log_metrics(values, int(step)), f"logging metrics at step {step}")

    def set_tags(self, tags: Mapping[str, Any]) -> None:
        """Set run tags (values turned into strings)."""
        clean = {str(k): str(v) for k, v in tags.items()}
        if clean:
            self._submit(lambda: self._set_tags(clean), "setting tags")

    def log_artifact(self, path: str | os.PathLike[str], artifact_path: str | None = None) -> None:
        """Copy file or folder ``path`` into the run's artifacts (under ``artifact_path``). Missing paths are
        skipped."""
        local = Path(path)
        self._submit(lambda: self._log_artifact(local, artifact_path), f"logging artifact {local.name}")

    def log_dict(self, data: Mapping[str, Any], artifact_file: str) -> None:
        """Store ``data`` as a JSON / YAML artifact file (``metrics.json``)."""
        payload = json.loads(json.dumps(dict(data), default=str))
        self._submit(lambda: self._client.log_dict(self.run_id, payload, artifact_file), f"logging {artifact_file}")

    def flush(self, timeout_s: float | None = None) -> bool:
        """Wait until queued calls are done (at most ``timeout_s``); True if everything was processed."""
        if self._thread is None or not self._thread.is_alive():
            return True
        done = threading.Event()
        self._queue.put((done.set, "flushing"))
        return done.wait(self.flush_timeout_s if timeout_s is None else timeout_s)

    def close(self, status: str = "FINISHED", timeout_s: float | None = None) -> None:
        """End the run with ``status`` (FINISHED | FAILED | KILLED), flush, stop the background thread."""
        if self._closed:
            return
        self._submit(lambda: self._end(status), "ending the run")
        finished = self.flush(timeout_s)
        if not finished and self.active:
            self._warn_once("closing the run", TimeoutError("pending MLflow calls not done after the timeout"))
        self._closed = True
        if self._thread is not None:
            self._queue.put(None)

    # -- background machinery --------------------------------------------------------------------------
    def _submit(self, job: Callable[[], None], what: str) -> None:
        if not self.active:
            return
        with self._lock:
            if self._thread is None:
                self._thread = threading.Thread(target=self._work, name="acfnet-mlflow", daemon=True)
                self._thread.start()
        self._queue.put((job, what))

    def _work(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            job, what = item
            if self.failed and what != "flushing":
                continue
            try:
                job()
            except Exception as exc:  # an MLflow outage must never reach the training loop
                self._warn_once(what, exc)

    def _warn_once(self, what: str, exc: BaseException) -> None:
        if self.failed:
            return
        self.failed = True
        first_line = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:300]
        warnings.warn(
            f"MLflow tracking disabled after a failure while {what} (tracking URI {self.uri}): "
            f"{type(exc).__name__}: {first_line}. "
            "Training goes on without tracking.",
            RuntimeWarning,
            stacklevel=2,
        )

    # -- jobs (run on the background thread) -----------------------------------------------------------
    def _start(self, params: dict[str, Any], tags: dict[str, str]) -> None:
        _check_reachable(self.uri)
        import logging

        for chatty in ("alembic", "mlflow.store.db.utils"):  # SQLite schema creation / migration messages
            logging.getLogger(chatty).setLevel(logging.WARNING)
        from mlflow.tracking import MlflowClient

        client = self._client = MlflowClient(tracking_uri=self.uri)
        run_id = self.cfg.run_id or (self._recorded_run_id() if self.resume else None)
        all_tags = {**git_commit_tags(), **{str(k): str(v) for k, v in self.cfg.tags.items()}, **tags}
        if self.cfg.parent_run_id:
            all_tags["mlflow.parentRunId"] = self.cfg.parent_run_id
        attached = bool(run_id)
        if attached:
            client.get_run(run_id)  # raises if it does not exist
            client.update_run(run_id, status="RUNNING")
        else:
            run_id = client.create_run(self._experiment_id(client), run_name=self.run_name, tags=all_tags).info.run_id
        self.run_id = run_id
        self._record_run_id(run_id)
        if attached:  # an existing run: add our tags to it
            self._set_tags(all_tags)
        self._log_params(params)

    def _experiment_id(self, client: Any) -> str:
        experiment = client.get_experiment_by_name(self.cfg.experiment)
        if experiment is not None:
            return experiment.experiment_id
        try:
            return client.create_experiment(self.cfg.experiment, artifact_location=self.artifact_location)
        except Exception:
            experiment = client.get_experiment_by_name(self.cfg.experiment)  # created concurrently
            if experiment is None:
                raise
            return experiment.experiment_id

    def _set_tags(self, tags: Mapping[str, str]) -> None:
        from mlflow.entities import RunTag

        self._log_batch("tags", [RunTag(k, v[:MAX_PARAM_VALUE_LENGTH]) for k, v in tags.items()], PARAMS_PER_BATCH)

    def _log_batch(self, kind: str, items: list[Any], per_call: int) -> None:
        """``log_batch(run_id, <kind>=...)`` in chunks of MLflow's per-call limit ``per_call``."""
        for start in range(0, len(items), per_call):
            self._client.log_batch(self.run_id, **{kind: items[start : start + per_call]})

    def _log_params(self, params: Mapping[str, Any]) -> None:
        from mlflow.entities import Param

        safe = truncate_params(params)
        existing = self._client.get_run(self.run_id).data.params
        conflicts = sorted(k for k, v in safe.items() if k in existing and existing[k] != v)
        if conflicts:
            warnings.warn(
                f"MLflow run {self.run_id} already has different values for params {', '.join(conflicts[:5])}"
                f"{' …' if len(conflicts) > 5 else ''}; kept the recorded values (params are immutable)",
                RuntimeWarning,
                stacklevel=2,
            )
        self._log_batch("params", [Param(k, v) for k, v in safe.items() if k not in existing], PARAMS_PER_BATCH)

    def _log_metrics(self, values: Mapping[str, float], step: int) -> None:
        from mlflow.entities import Metric

        now = int(time.time() * 1000)
        self._log_batch("metrics", [Metric(key, value, now, step) for key, value in values.items()], METRICS_PER_BATCH)

    def _log_artifact(self, local: Path, artifact_path: str | None) -> None:
        if local.is_dir():
            self._client.log_artifacts(self.run_id, str(local), artifact_path)
        elif local.is_file():
            self._client.log_artifact(self.run_id, str(local), artifact_path)

    def _end(self, status: str) -> None:
        if self.run_id is not None:
            self._client.set_terminated(self.run_id, status=status)

    def _recorded_run_id(self) -> str | None:
        state = read_tracking_state(self.out_dir)
        run_id = state.get("run_id")
        return run_id if state.get("tracking_uri") == self.uri and isinstance(run_id, str) and run_id else None

    def _record_run_id(self, run_id: str) -> None:
        state = {"tracking_uri": self.uri, "run_id": run_id, "experiment": self.cfg.experiment}
        with contextlib.suppress(OSError):
            atomic_write_json(self.out_dir / TRACKING_STATE_FILE, state, indent=None)  # creates out_dir


def _as_float(value: Any) -> float | None:
    """``value`` (a number or a 0-d tensor / array) as a float, None if it is none; NaN / inf are kept (MLflow
    stores them), so a divergence is visible."""
    try:
        return float(value.item() if hasattr(value, "item") else value)
    except (TypeError, ValueError):
        return None


def _check_reachable(uri: str, timeout_s: float = 3.0, wait_s: float | None = None) -> None:
    """For http(s) URIs, a TCP connect to the server, retried for ``wait_s`` (default
    :data:`SERVER_WAIT_S`) before the last error is raised: a server that is restarting (seconds to a minute)
    is waited for, one that is gone fails well before MLflow's own HTTP retries (minutes) would give up."""
    parsed = urlparse(uri)
    if parsed.scheme not in ("http", "https"):
        return
    port = parsed.port or (443 if parsed.scheme == "https" else 80)
    deadline = time.monotonic() + (SERVER_WAIT_S if wait_s is None else wait_s)
    pause = 0.25
    while True:
        try:
            with socket.create_connection((parsed.hostname or "localhost", port), timeout=timeout_s):
                return
        except OSError:
            if time.monotonic() + pause > deadline:
                raise
        time.sleep(pause)
        pause = min(2 * pause, 4.0)
