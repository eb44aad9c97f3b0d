"""The sweep's Ray Tune experiment as a record: which trials it holds, with which payloads and statuses, and
what each one's results say (status, value, final checkpoint, learning curve).

The sweep is one experiment, ``<storage>/tune`` (a folder, or read through the pyarrow file system of a URI
storage: :func:`orchestrate.storage.tune_location`); nothing else records a trial's status. These functions read the
experiment's files and start no Ray; Ray is imported only when an experiment folder exists.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from acfnet.errors import ConfigError
from orchestrate.spec import ResolvedTrial, SweepSpec
from orchestrate.storage import Storage, child, is_folder, tune_location

#: The sweep's Tune experiment: ``<storage>/<TUNE_EXPERIMENT>`` (its trials' checkpoints, results and state).
TUNE_EXPERIMENT = "tune"
#: Where a finished trial's final checkpoint from an object store is copied: ``<out_dir>/<FINAL_CHECKPOINT_DIR>``.
FINAL_CHECKPOINT_DIR = "final"


def experiment_path(spec: SweepSpec) -> Storage:
    """The sweep's Tune experiment: a folder, or a URI (as the sweep file writes it) for a URI storage."""
    return child(spec.storage, TUNE_EXPERIMENT)


@dataclass(frozen=True)
class RecordedTrial:
    """A trial as the sweep's Tune experiment records it: the payload it runs with and Tune's status."""

    payload: dict[str, Any]
    status: str

    @property
    def finished(self) -> bool:
        return self.status == "TERMINATED"  # no stopper ends a trial early: TERMINATED means it trained to the end


def recorded_trials(spec: SweepSpec) -> dict[str, RecordedTrial] | None:
    """The trials of the sweep's Tune experiment by trial id, or None when there is none to restore (reads the
    experiment's files with ``ray.tune.ExperimentAnalysis``; starts no Ray)."""
    if not is_folder(experiment_path(spec)):
        return None
    from ray import tune

    path, filesystem = tune_location(experiment_path(spec))
    if not tune.Tuner.can_restore(path, storage_filesystem=filesystem):
        return None
    analysis = tune.ExperimentAnalysis(path, storage_filesystem=filesystem)
    return {t.config["trial"]["trial_id"]: RecordedTrial(t.config["trial"], t.status) for t in analysis.trials}


def check_unchanged(spec: SweepSpec, resolved: Sequence[ResolvedTrial], recorded: Mapping[str, RecordedTrial]) -> None:
    """Refuse to resume a sweep whose trials or trial configs differ from those its Tune experiment recorded (the
    experiment's checkpoints belong to the old ones, and a restored experiment runs exactly its recorded trials)."""
    where, fix = experiment_path(spec), "Run with --fresh to start the sweep over, or set a new 'storage' folder"
    ids = {item.plan.trial_id for item in resolved}
    added, gone = sorted(ids - set(recorded)), sorted(set(recorded) - ids)
    if added or gone:
        raise ConfigError("grid", f"the sweep's trials changed since its experiment {where} ran (new: "
                          f"{', '.join(added[:5]) or 'none'}; gone: {', '.join(gone[:5]) or 'none'}). {fix}",
                          str(spec.source))
    for item in resolved:
        old = recorded[item.plan.trial_id].payload.get("config", {})
        changed = sorted(k for k in set(old) | set(item.flat) if old.get(k) != item.flat.get(k))
        if changed:
            details = "; ".join(f"{k}: {old.get(k)!r} -> {item.flat.get(k)!r}" for k in changed[:5])
            raise ConfigError(f"trial {item.plan.trial_id!r}",
                              f"its config changed since it ran in {where} ({details}). {fix}", str(spec.source))


@dataclass(frozen=True)
class TrialOutcome:
    """What Tune's results say of one trial after the run: status, last value, final checkpoint, curve."""

    status: str  # finished / failed / interrupted
    value: float | None = None
    checkpoint: Path | None = None
    error: str | None = None
    curve: list[tuple[int, float]] = field(default_factory=list)


def _curve(frame: Any, metric: str) -> list[tuple[int, float]]:
    """``(step, metric)`` of every reported evaluation (a step reported again after a retry keeps its last)."""
    if frame is None or "step" not in getattr(frame, "columns", ()) or metric not in frame.columns:
        return []
    reported = frame.dropna(subset=[metric])  # None or NaN: no value at that step (the metric may be "step")
    return sorted({int(step): float(value) for step, value in zip(reported["step"], reported[metric])}.items())


def _final_checkpoint(result: Any, download_to: Path | None = None) -> Path | None:
    """The trial's ``best.pt`` in its last Tune checkpoint (else that checkpoint's step file). In a local
    experiment that file itself; in an object store a copy (with its SHA-256 sidecar) written atomically into
    ``download_to`` (None: not copied, no local file)."""
    checkpoint = result.checkpoint
    if checkpoint is None:
        return None
    import pyarrow.fs

    from acfnet.atomic import atomic_write_bytes
    from acfnet.engine.checkpoint import sidecar_path
    from acfnet.engine.results import BEST_CHECKPOINT

    # a ray.tune.Checkpoint has a file system; None: a local folder
    filesystem = getattr(checkpoint, "filesystem", None) or pyarrow.fs.LocalFileSystem()
    local = isinstance(filesystem, pyarrow.fs.LocalFileSystem)
    if not local and download_to is None:
        return None
    infos = filesystem.get_file_info(pyarrow.fs.FileSelector(checkpoint.path, allow_not_found=local))
    names = {info.base_name for info in infos if info.type == pyarrow.fs.FileType.File}
    steps = sorted(name for name in names if name.startswith("step-") and name.endswith(".pt"))
    chosen = BEST_CHECKPOINT if BEST_CHECKPOINT in names else (steps[-1] if steps else None)
    if chosen is None:
        return None
    if local:
        return Path(checkpoint.path) / chosen
    for name in (sidecar_path(Path(chosen)).name, chosen):  # the file last: present means complete with its sidecar
        if name in names:
            with filesystem.open_input_stream(f"{checkpoint.path.rstrip('/')}/{name}") as stream:
                atomic_write_bytes(download_to / name, stream.readall())
    return download_to / chosen


def trial_outcome(result: Any, status: str, metric: str, download_to: Path | None = None) -> TrialOutcome:
    """A ``ray.tune.Result`` and the trial's status in Tune's experiment state as a :class:`TrialOutcome`:
    ``TERMINATED`` is finished (no stopper ends a trial early), ``ERROR`` (or an error) failed, anything else
    (pending, running when the run was interrupted) interrupted. (``Result.metrics["done"]`` is no guide: a
    restored experiment reads its trials' last results back without it.) ``download_to``: where a final checkpoint
    in an object store is copied (:func:`_final_checkpoint`)."""
    curve = _curve(result.metrics_dataframe, metric)
    value = curve[-1][1] if curve else None
    if result.error is not None or status == "ERROR":
        error = str(result.error).strip()[-4000:] if result.error is not None else "Tune recorded the trial as failed"
        return TrialOutcome("failed", value, error=error, curve=curve)
    if status == "TERMINATED":
        return TrialOutcome("finished", value, _final_checkpoint(result, download_to), curve=curve)
    return TrialOutcome("interrupted", value, curve=curve)


def outcomes_of(spec: SweepSpec, grid: Any) -> dict[str, TrialOutcome]:
    """Every trial's outcome: ``grid`` (a ``ResultGrid``) gives results, the saved experiment state statuses."""
    recorded = recorded_trials(spec) or {}
    results = {result.config["trial"]["trial_id"]: result for result in grid if result.config}
    return {trial_id: trial_outcome(result, recorded[trial_id].status, spec.metric.name,
                                    spec.trials_dir / trial_id / FINAL_CHECKPOINT_DIR)
            for trial_id, result in results.items() if trial_id in recorded}


def recorded_outcomes(spec: SweepSpec) -> dict[str, TrialOutcome]:
    """The outcomes of an experiment whose trials all finished (read from its files; no Ray started)."""
    from ray import tune

    from orchestrate.trial import run_trial

    path, filesystem = tune_location(experiment_path(spec))
    tuner = tune.Tuner.restore(path, trainable=run_trial, storage_filesystem=filesystem)
    return outcomes_of(spec, tuner.get_results())
