"""MLflow bookkeeping of a sweep: one parent run, one child run per trial, never duplicated.

MLflow is the record of the runs: no run id is kept anywhere else. Every run is looked up by its tags before a
new one is created:

    parent: orchestrate.role=parent, orchestrate.sweep=<name>, orchestrate.storage=<abs storage>,
            orchestrate.sweep_uid=<the Tune experiment's id> (a --fresh start, a new experiment, gets new runs)
    child:  orchestrate.role=trial,  orchestrate.trial_id=<id>, mlflow.parentRunId=<parent run id>

So retries and resumes log into the same runs. Children are created ``SCHEDULED`` before Ray starts, the trainer
logs into its child (``tracking.run_id``), and the driver ends each ``FINISHED``, ``FAILED`` (tag
``orchestrate.error``) or ``KILLED`` (interrupted): no run stays ``RUNNING`` (docs/sweeps.md, "The ablation in the
MLflow UI").

MLflow is imported inside the functions (``orchestrate.spec`` and ``--dry-run`` never import it).
"""

from __future__ import annotations

import contextlib
import json
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from orchestrate.spec import SweepSpec

TAG_ROLE = "orchestrate.role"
TAG_SWEEP = "orchestrate.sweep"
TAG_STORAGE = "orchestrate.storage"
TAG_TRIAL = "orchestrate.trial_id"
TAG_UID = "orchestrate.sweep_uid"
TAG_GROUP = "orchestrate.group"
TAG_ERROR = "orchestrate.error"
TAG_PARENT = "mlflow.parentRunId"
GRID_TAG_PREFIX = "grid."  # + the grid key, on a child run: its grid point
MAX_TAG_CHARS = 5000
#: The parent run's grid-point table (MLflow's table format, ``log_table``), beside the report's plots.
ABLATION_TABLE = "report/ablation.json"


class SweepRuns:
    """The MLflow runs of one sweep (a parent and its children), via ``MlflowClient`` (no global state)."""

    def __init__(self, spec: SweepSpec, uid: str = "") -> None:
        from mlflow.tracking import MlflowClient

        self.spec = spec
        self.uid = uid  # the Tune experiment's id: a --fresh start (new experiment) never reuses the old runs
        spec.workdir.mkdir(parents=True, exist_ok=True)
        self.client = MlflowClient(tracking_uri=spec.mlflow.tracking_uri)
        self.parent_id: str | None = None
        self.experiment_id = self._experiment()

    # --------------------------------------------------------------------------------------- lookup
    def _experiment(self) -> str:
        """The sweep's experiment (created or restored), tagged as a training experiment for the MLflow UI."""
        from orchestrate.mlflow_view import mark_training

        experiment = self.client.get_experiment_by_name(self.spec.mlflow.experiment)
        if experiment is not None:
            if experiment.lifecycle_stage == "deleted":
                self.client.restore_experiment(experiment.experiment_id)
            experiment_id = experiment.experiment_id
        else:
            experiment_id = self.client.create_experiment(self.spec.mlflow.experiment,
                                                          artifact_location=self.spec.mlflow.artifact_location)
        mark_training(self.client, experiment_id)
        return experiment_id

    def _find(self, tags: Mapping[str, str]) -> str | None:
        """The id of the oldest run of the experiment with these tags (None: no such run)."""
        clause = " and ".join(f"tags.`{k}` = '{v}'" for k, v in tags.items())
        found = self.client.search_runs([self.experiment_id], filter_string=clause, max_results=1,
                                        order_by=["attributes.start_time ASC"])
        return found[0].info.run_id if found else None

    # --------------------------------------------------------------------------------------- parent
    def parent(self) -> str:
        """The sweep's parent run id (created once); its status is set to RUNNING."""
        identity = {TAG_ROLE: "parent", TAG_SWEEP: self.spec.name, TAG_STORAGE: str(self.spec.storage),
                    TAG_UID: self.uid}
        run_id = self._find(identity)
        if run_id is None:
            run_id = self.client.create_run(
                self.experiment_id, run_name=self.spec.name,
                tags={**identity, "orchestrate.sweep_file": str(self.spec.source),
                      "orchestrate.smoke": str(self.spec.smoke),
                      "mlflow.note.content": self.spec.description},
            ).info.run_id
            self.client.log_param(run_id, "sweep.metric", self.spec.metric.name)
            self.client.log_param(run_id, "sweep.mode", self.spec.metric.mode)
            self.client.log_param(run_id, "sweep.axes", ",".join(a.label for a in self.spec.axes))
            self.client.log_param(run_id, "sweep.seeds", json.dumps(list(self.spec.seeds)))
        self.client.update_run(run_id, status="RUNNING")
        self.parent_id = run_id
        return run_id

    # --------------------------------------------------------------------------------------- children
    def child(self, trial_id: str, group_id: str, *, point: Mapping[str, Any], seed: int) -> str:
        """The child run of ``trial_id`` (created SCHEDULED on first use, then reused)."""
        parent_id = self.parent_id or self.parent()
        identity = {TAG_ROLE: "trial", TAG_TRIAL: trial_id, TAG_PARENT: parent_id}
        run_id = self._find(identity)
        if run_id is None:
            tags = {**identity, TAG_GROUP: group_id, TAG_SWEEP: self.spec.name, "orchestrate.seed": str(seed)}
            tags.update({f"{GRID_TAG_PREFIX}{k}": json.dumps(v) if isinstance(v, list) else str(v)
                         for k, v in point.items()})
            run_id = self.client.create_run(self.experiment_id, run_name=trial_id, tags=tags).info.run_id
            self.client.update_run(run_id, status="SCHEDULED")
        return run_id

    def status(self, run_id: str) -> str:
        """The run's status as MLflow records it (SCHEDULED, RUNNING, FINISHED, FAILED, KILLED)."""
        return self.client.get_run(run_id).info.status

    def set_status(self, run_id: str, status: str, *, error: str | None = None) -> None:
        """Terminal (FINISHED / FAILED / KILLED) or SCHEDULED; an error text goes into a tag."""
        if error:
            self.client.set_tag(run_id, TAG_ERROR, error[-MAX_TAG_CHARS:])
        elif status == "FINISHED":
            with contextlib.suppress(Exception):  # no error tag to delete
                self.client.delete_tag(run_id, TAG_ERROR)
        if status in ("FINISHED", "FAILED", "KILLED"):
            self.client.set_terminated(run_id, status=status)
        else:
            self.client.update_run(run_id, status=status)

    def log_artifacts(self, run_id: str, paths: list[Path], artifact_path: str | None = None) -> None:
        for path in paths:
            if path.is_file():
                self.client.log_artifact(run_id, str(path), artifact_path=artifact_path)

    def has_artifact(self, run_id: str, path: str) -> bool:
        """Whether the run holds the artifact ``path`` (``folder/name``): MLflow, not a local marker, says
        whether an upload already happened (the trial's own tracker ends its run FINISHED before the driver
        uploads the best checkpoint)."""
        return any(a.path == path for a in self.client.list_artifacts(run_id, path.rpartition("/")[0] or None))

    # --------------------------------------------------------------------------------------- what the UI shows
    def set_trial_times(self, run_id: str, out_dir: Path) -> bool:
        """Give a child run its trial's own span: the first attempt's start and the last attempt's end in
        ``<out_dir>/orchestrate_intervals.jsonl`` (the start only in a database store, :func:`_set_start_time`).
        Returns True if the start time was set."""
        from orchestrate.trial import INTERVALS_FILE

        intervals = []
        path = Path(out_dir) / INTERVALS_FILE
        if path.is_file():
            for line in path.read_text(encoding="utf-8").splitlines():
                try:
                    record = json.loads(line)
                    intervals.append((float(record["start"]), float(record["end"])))
                except (ValueError, KeyError, TypeError):
                    continue  # a line cut by a SIGKILL
        if not intervals:
            return False
        starts, ends = zip(*intervals)
        status = self.client.get_run(run_id).info.status
        if status in ("FINISHED", "FAILED", "KILLED"):
            self.client.set_terminated(run_id, status=status, end_time=int(max(ends) * 1000))
        return _set_start_time(self.client, run_id, int(min(starts) * 1000))

    def log_ablation(self, parent_id: str, table: Mapping[str, list[Any]]) -> str:
        """Log the grid-point table on the parent run (:data:`ABLATION_TABLE`, MLflow's table format, beside the
        plots in ``report/``; a second call replaces it) and publish the sweep's runs view; returns the view's share key
        (:mod:`orchestrate.mlflow_view`)."""
        from orchestrate.mlflow_view import publish_view

        if not self.has_artifact(parent_id, ABLATION_TABLE):
            self.client.log_table(parent_id, data=dict(table), artifact_file=ABLATION_TABLE)
        else:  # a resumed sweep: log_table would append its rows to the earlier table; replace the file instead
            import pandas as pd

            text = pd.DataFrame(dict(table)).to_json(orient="split", index=False, date_format="iso")
            self.client.log_text(parent_id, text, ABLATION_TABLE)
        return publish_view(self.client, self.experiment_id, parent_id)


def _set_start_time(client: Any, run_id: str, start_ms: int) -> bool:
    """Set a run's start time in a database store (MLflow has no API call for it); False for other stores."""
    if "mlflow.store.tracking.sqlalchemy_store" not in sys.modules:
        return False  # no database store exists yet; importing its ~1 s of SQLAlchemy models would tell us nothing
    from mlflow.store.tracking.dbmodels.models import SqlRun  # imported with the store module, so present
    from mlflow.store.tracking.sqlalchemy_store import SqlAlchemyStore

    store = getattr(getattr(client, "_tracking_client", None), "store", None)
    if not isinstance(store, SqlAlchemyStore):
        return False
    with store.ManagedSessionMaker() as session:
        updated = session.query(SqlRun).filter(SqlRun.run_uuid == run_id).update({SqlRun.start_time: start_ms})
    return bool(updated)
