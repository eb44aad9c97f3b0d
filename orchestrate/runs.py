"""MLflow bookkeeping of a sweep: one parent run, one child run per trial, never duplicated.

MLflow is the record of the runs: no run id is kept anywhere else. Every run is looked up by its tags before a
new one is created:

    parent: orchestrate.role=parent, orchestrate.sweep=<name>, orchestrate.storage=<abs storage>,
            orchestrate.sweep_uid=<the Tune experiment's id> (a --fresh start makes a new experiment with a new
            id, hence new runs; the id is recorded in every trial's payload, i.e. in the Tune experiment)
    child:  orchestrate.role=trial,  orchestrate.trial_id=<id>, mlflow.parentRunId=<parent run id>

So retries (Ray restarts the trial process) and resumes (the same command run again) log into the same runs.
Children are created ``SCHEDULED`` before Ray starts; the acfnet trainer attaches to its child (``tracking.run_id``)
and logs params (the flattened resolved config) and metrics per evaluation; at the end of the sweep the driver
sets every child to ``FINISHED`` (trial done), ``FAILED`` with tag ``orchestrate.error`` (retries exhausted) or
``KILLED`` (interrupted; resumed later), so no run stays ``RUNNING``.

MLflow is imported inside the functions (``orchestrate.spec`` and ``--dry-run`` never import it).
"""

from __future__ import annotations

import json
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
MAX_TAG_CHARS = 5000


class SweepRuns:
    """The MLflow runs of one sweep (a parent and its children), via ``MlflowClient`` (no global state)."""

    def __init__(self, spec: SweepSpec, uid: str = "") -> None:
        from mlflow.tracking import MlflowClient

        self.spec = spec
        self.uid = uid  # the Tune experiment's id: a --fresh start (new experiment) never reuses the old runs
        spec.storage.mkdir(parents=True, exist_ok=True)
        self.client = MlflowClient(tracking_uri=spec.mlflow.tracking_uri)
        self.parent_id: str | None = None
        self.experiment_id = self._experiment()

    # --------------------------------------------------------------------------------------- lookup
    def _experiment(self) -> str:
        experiment = self.client.get_experiment_by_name(self.spec.mlflow.experiment)
        if experiment is not None:
            if experiment.lifecycle_stage == "deleted":
                self.client.restore_experiment(experiment.experiment_id)
            return experiment.experiment_id
        return self.client.create_experiment(self.spec.mlflow.experiment,
                                             artifact_location=self.spec.mlflow.artifact_location)

    def _search(self, filters: Mapping[str, str]) -> list[Any]:
        clause = " and ".join(f"tags.`{k}` = '{v}'" for k, v in filters.items())
        return self.client.search_runs([self.experiment_id], filter_string=clause, max_results=50,
                                       order_by=["attributes.start_time ASC"])

    # --------------------------------------------------------------------------------------- parent
    def parent(self, *, description: str = "") -> str:
        """The sweep's parent run id (created once); its status is set to RUNNING."""
        found = self._search({TAG_ROLE: "parent", TAG_SWEEP: self.spec.name, TAG_STORAGE: str(self.spec.storage),
                              TAG_UID: self.uid})
        run_id = found[0].info.run_id if found else None
        if run_id is None:
            run = self.client.create_run(
                self.experiment_id, run_name=self.spec.name,
                tags={TAG_ROLE: "parent", TAG_SWEEP: self.spec.name, TAG_STORAGE: str(self.spec.storage),
                      TAG_UID: self.uid,
                      "orchestrate.sweep_file": str(self.spec.source), "orchestrate.smoke": str(self.spec.smoke),
                      "mlflow.note.content": description or self.spec.description},
            )
            run_id = run.info.run_id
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
        found = self._search({TAG_ROLE: "trial", TAG_TRIAL: trial_id, TAG_PARENT: parent_id})
        run_id = found[0].info.run_id if found else None
        if run_id is None:
            tags = {TAG_ROLE: "trial", TAG_TRIAL: trial_id, TAG_GROUP: group_id, TAG_PARENT: parent_id,
                    TAG_SWEEP: self.spec.name, "orchestrate.seed": str(seed)}
            tags.update({f"grid.{k}": json.dumps(v) if isinstance(v, list) else str(v) for k, v in point.items()})
            run = self.client.create_run(self.experiment_id, run_name=trial_id, tags=tags)
            run_id = run.info.run_id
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
            try:
                self.client.delete_tag(run_id, TAG_ERROR)
            except Exception:
                pass
        if status in ("FINISHED", "FAILED", "KILLED"):
            self.client.set_terminated(run_id, status=status)
        else:
            self.client.update_run(run_id, status=status)

    def log_artifacts(self, run_id: str, paths: list[Path], artifact_path: str | None = None) -> None:
        for path in paths:
            if path.is_file():
                self.client.log_artifact(run_id, str(path), artifact_path=artifact_path)
