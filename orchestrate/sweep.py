"""``python -m orchestrate.sweep FILE [--smoke] [--dry-run] [--fresh] [--max-trials N] [--address A]`` — run a sweep.

Flow: validate the sweep file and every trial's config (no Ray yet) → ``--dry-run`` stops here and prints the
trials → create / reuse the MLflow parent and child runs while Ray starts (local, or ``--address`` /
``RAY_ADDRESS``) → run (or restore) the Tune experiment with a live progress table → set the MLflow runs' final
statuses → write the summary (Markdown, CSV), plots, and log them to the parent run.

Resume (the same command again) restores the sweep's Tune experiment, ``<storage>/tune`` (a folder or an object
store, :mod:`orchestrate.storage`); ``--fresh`` deletes it and the workdir; Ctrl+C stops the trials so that the
same command continues them. See docs/sweeps.md, "Running, interrupting, resuming".
"""

from __future__ import annotations

import argparse
import logging
import os
import re
import signal
import sys
import threading
import time
import uuid
from collections import Counter
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from acfnet.errors import ConfigError
from orchestrate.cluster import TRACKING_CREDENTIAL_VARS, variables_set, warn_if_unauthenticated
from orchestrate.console import RAY_INIT_NOISE, hidden_native_lines, quiet_logs
from orchestrate.local_ray import start_local_ray
from orchestrate.report import TrialRow, ablation_columns, console_table, group_rows, write_report
from orchestrate.spec import (
    DEFAULT_MAX_TRIALS,
    MISSING_DATA_FIX,
    ResolvedTrial,
    SweepSpec,
    expand_trials,
    load_sweep,
    override_strings,
    resolve_trial_configs,
    tracking_overrides,
)
from orchestrate.storage import STORAGE_CREDENTIAL_VARS, delete_tree, is_folder, tune_location
from orchestrate.tune_record import (
    TUNE_EXPERIMENT,
    TrialOutcome,
    check_unchanged,
    experiment_path,
    outcomes_of,
    recorded_outcomes,
    recorded_trials,
)

#: Where a finished trial's best checkpoint goes in its MLflow run.
BEST_ARTIFACT = "checkpoints/best"
#: ``prepare`` says "validating N trial configs ..." from this many trials on.
ANNOUNCE_TRIALS = 100
#: CPU share reserved by a DDP trial's Tune process (it only relays rank 0's reports); its workers ask for
#: ``cpu - DDP_COORDINATOR_CPU / workers`` each, so a trial's total stays ``cpu × workers`` and fits the cluster.
DDP_COORDINATOR_CPU = 0.01


@dataclass
class SweepOutcome:
    """What :func:`run_sweep` did: rows per trial, files written, whether it was interrupted."""

    spec: SweepSpec
    rows: list[TrialRow]
    files: dict[str, Any] = field(default_factory=dict)
    parent_run_id: str | None = None
    interrupted: bool = False
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.interrupted and all(r.status == "finished" for r in self.rows)


# ------------------------------------------------------------------------------------------------ printing


def describe_trials(spec: SweepSpec, resolved: Sequence[ResolvedTrial], finished: frozenset[str] = frozenset()) -> str:
    """The ``--dry-run`` listing: every trial with its grid overrides and resources, and the total."""
    lines = [f"sweep {spec.name!r}{' (smoke)' if spec.smoke else ''}: {spec.source}",
             f"  base config: {spec.base}",
             f"  metric: {spec.metric.name} ({spec.metric.mode})   retries: {spec.retries}   "
             f"checkpoints kept: {spec.checkpoint.keep}",
             f"  storage: {spec.storage}" + (f"   workdir: {spec.workdir}" if spec.workdir != spec.storage else ""),
             f"  mlflow: {spec.mlflow.tracking_uri} (experiment {spec.mlflow.experiment!r})"]
    if spec.overrides:
        lines.append("  overrides (all trials): " + " ".join(override_strings(spec.overrides)))
    lines.append("")
    width = max((len(r.plan.trial_id) for r in resolved), default=5)
    for item in resolved:
        plan = item.plan
        grid = " ".join(override_strings(plan.point)) or "(base)"
        status = "  [finished]" if plan.trial_id in finished else ""
        lines.append(f"  {plan.index + 1:>3}. {plan.trial_id:<{width}}  {grid} train.seed={plan.seed}  "
                     f"[{spec.resources.describe()}]{status}")
    lines.append("")
    lines.append(f"{len(resolved)} trials ({len(resolved) // max(1, len(spec.seeds))} grid points × "
                 f"{len(spec.seeds)} seeds), {spec.resources.describe()} each")
    return "\n".join(lines)


def missing_data_warning(spec: SweepSpec, resolved: Sequence[ResolvedTrial]) -> str | None:
    """``--dry-run``'s warning when trials' dataset folders are missing (the real run refuses them), else None."""
    problems = Counter(trial.missing_data for trial in resolved if trial.missing_data)
    if not problems:
        return None
    lines = [f"warning: {problem} for {count} of {len(resolved)} trial(s)" for problem, count in problems.items()]
    return "\n".join([*lines, f"  {MISSING_DATA_FIX}; the real run ({spec.source}) refuses to start until then."])


def kept_trials_notice(count: int) -> str | None:
    """What a re-run of a sweep says about the trials an earlier run finished (None when there are none)."""
    if count < 1:
        return None
    return f"{count} trial{'s' if count != 1 else ''} finished earlier, kept; --fresh to start over"


# ------------------------------------------------------------------------------------------------ Ray glue


def _ray_resources(spec: SweepSpec) -> dict[str, float]:
    """Resources of the Tune trial itself. A DDP trial only coordinates (its workers ask for their own)."""
    if spec.resources.workers > 1:
        return {"cpu": DDP_COORDINATOR_CPU}
    resources = {"cpu": spec.resources.cpu, **spec.resources.custom}
    if spec.resources.gpu:
        resources["gpu"] = spec.resources.gpu
    return resources


def _max_concurrent(spec: SweepSpec, cluster: Mapping[str, float], n_trials: int) -> int:
    """Trials the cluster runs at once: each takes ``cpu × workers`` CPUs (> 0) and ``gpu × workers`` GPUs."""
    resources = spec.resources
    limits = [n_trials, int(cluster.get("CPU", 1) // (resources.cpu * resources.workers))]
    if resources.gpu:
        limits.append(int(cluster.get("GPU", 0) // (resources.gpu * resources.workers) + 1e-9))
    return max(1, min(limits))


def trial_worker_env() -> dict[str, str]:
    """Environment of the trial processes: ``OMP_WAIT_POLICY=PASSIVE`` (unless set here already), so that OpenMP
    threads of trials sharing cores sleep instead of spinning against each other (docs/performance.md)."""
    return {"OMP_WAIT_POLICY": os.environ.get("OMP_WAIT_POLICY", "PASSIVE")}


def _init_ray(address: str | None, num_cpus: int | None, num_gpus: float | None, verbose: bool,
              credential_vars: Sequence[str] = ()) -> bool:
    """Connect to a cluster or start a local Ray; returns True if this call started it (and must stop it).

    Trial processes get :func:`trial_worker_env`: on a cluster through the job's ``runtime_env`` (with the MLflow
    credential variables set here, and those of ``credential_vars``: the object store's of a URI storage; joining
    a non-loopback address without Ray's authentication prints a warning); on a local Ray through the environment
    the raylet is started with (no runtime env, so pre-started workers stay usable; they inherit ours).
    A local Ray listens on the loopback interface only (:func:`orchestrate.local_ray.start_local_ray`)."""
    # Tune's own output: its new engine prints a configuration box, the results folder and a TensorBoard hint
    # even at verbose=0; the classic engine at verbose=0 prints nothing (our table is orchestrate.console's).
    os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "1" if verbose else "0")
    os.environ.setdefault("TUNE_WARN_EXCESSIVE_EXPERIMENT_CHECKPOINT_SYNC_THRESHOLD_S", "0")
    import ray

    if ray.is_initialized():
        return False
    address = address or os.environ.get("RAY_ADDRESS") or None
    env = trial_worker_env()
    quiet = {} if verbose else {"logging_level": logging.WARNING}  # no "Started a local Ray instance." banner
    with hidden_native_lines(RAY_INIT_NOISE, enabled=not verbose):  # Ray's C++ auth-token line
        if address:
            warn_if_unauthenticated(address)
            # trials on other nodes do not inherit this environment
            env = {**env, **variables_set((*TRACKING_CREDENTIAL_VARS, *credential_vars))}
            ray.init(address=address, log_to_driver=verbose, runtime_env={"env_vars": env}, **quiet)
        else:  # a new local instance, never a cluster someone else started on this machine; 127.0.0.1 only
            start_local_ray(num_cpus=num_cpus or os.cpu_count() or 1, num_gpus=num_gpus, log_to_driver=verbose,
                            env=env, **quiet)
    return True


# ------------------------------------------------------------------------------------------------ sweep


def prepare(path: str | Path, *, smoke: bool = False, max_trials: int | None = None,
            stream: Any = None, check_data: bool = True) -> tuple[SweepSpec, list[ResolvedTrial]]:
    """Validate the sweep file and every trial config (no Ray, no MLflow). Raises ConfigError.

    ``max_trials`` replaces the file's limit on the number of trials; ``stream`` (e.g. stderr) gets one line
    saying how many trial configs are being validated when there are :data:`ANNOUNCE_TRIALS` or more (then
    validation takes seconds, so the user knows the command is working)."""
    spec = load_sweep(path, smoke=smoke, max_trials=max_trials)
    trials = expand_trials(spec)
    # The first trial's config loads the model, loss and data sections' modules (torch among them): done
    # before the announcement, so that a Ctrl+C after it lands in plain Python validation, not in an import.
    resolved = resolve_trial_configs(spec, trials[:1], check_data=check_data and not smoke)
    if stream is not None and len(trials) >= ANNOUNCE_TRIALS:
        print(f"[{spec.name}] validating {len(trials)} trial configs ...", file=stream, flush=True)
    resolved += resolve_trial_configs(spec, trials[1:], check_data=check_data and not smoke)
    return spec, resolved


#: What a sweep's folders hold (one of them makes a folder ours for ``--fresh``): the storage's Tune experiment,
#: the workdir's trials, report and default MLflow store.
_OURS = (TUNE_EXPERIMENT, "trials", "report", "mlflow.db")


def _fresh_start(spec: SweepSpec) -> None:
    """Delete the sweep's experiment and local folders: a folder storage and the workdir (each only if it is
    empty or holds what a sweep writes, :data:`_OURS`), and for a URI storage its ``tune/`` in the object store
    (nothing else under the URI)."""
    folders = {"storage": spec.storage} if isinstance(spec.storage, Path) else {}
    if spec.workdir != spec.storage:
        folders["workdir"] = spec.workdir
    for key, folder in folders.items():
        if folder.exists() and not (any((folder / name).exists() for name in _OURS) or not any(folder.iterdir())):
            raise ConfigError(key, f"--fresh would delete {folder}, which is not a sweep {key} folder (no "
                              f"{', '.join(_OURS)} inside); delete it yourself or choose another '{key}'",
                              str(spec.source))
    if spec.storage_is_uri:
        delete_tree(experiment_path(spec))
    for folder in folders.values():
        delete_tree(folder)


def _payload(spec: SweepSpec, item: ResolvedTrial, uid: str, run_id: str, parent_id: str, fault: bool,
             wipe: bool) -> dict[str, Any]:
    """What a trial runs with (``config["trial"]`` of :func:`orchestrate.trial.run_trial`; Tune records it)."""
    plan = item.plan
    return {
        "trial_id": plan.trial_id, "sweep_uid": uid, "base": str(spec.base), "sweep_file": str(spec.source),
        "overrides": item.override_strings(tracking_overrides(spec, plan, run_id, parent_id)), "config": item.flat,
        "out_dir": str(plan.out_dir), "metric": spec.metric.name, "mode": spec.metric.mode,
        "run_id": run_id, "parent_run_id": parent_id, "cpu": spec.resources.cpu, "gpu": spec.resources.gpu,
        "custom_resources": dict(spec.resources.custom), "workers": spec.resources.workers,
        "coordinator_cpu": DDP_COORDINATOR_CPU,
        "fault": {"marker": str(spec.workdir / "faults" / plan.trial_id), "wipe_out_dir": wipe} if fault else None,
    }


def run_sweep(
    spec: SweepSpec,
    resolved: Sequence[ResolvedTrial],
    *,
    fresh: bool = False,
    address: str | None = None,
    num_cpus: int | None = None,
    num_gpus: float | None = None,
    progress_interval_s: float = 10.0,
    verbose: bool = False,
    kill_after_checkpoint: Sequence[str] = (),
    wipe_out_dir_on_kill: bool = False,
    stream: Any = None,
) -> SweepOutcome:
    """Run the sweep as a new Tune experiment, or restore its experiment (the same command again); returns its
    outcome. ``kill_after_checkpoint``: trial ids that SIGKILL themselves once after their first checkpoint, with
    ``wipe_out_dir_on_kill`` deleting their ``out_dir`` first (fault injection for tests; a restored experiment
    keeps the payloads it recorded)."""
    stream = stream or sys.stdout
    quiet_logs(verbose)
    timings: dict[str, float] = {}
    t0 = time.time()
    if fresh:
        _fresh_start(spec)
    spec.workdir.mkdir(parents=True, exist_ok=True)
    recorded = recorded_trials(spec)
    if recorded is None and is_folder(experiment_path(spec)):
        raise ConfigError("storage", f"{experiment_path(spec)} holds no Tune experiment that can be restored (one "
                          "killed before Tune saved its state, or the folder of an older orchestrate). Run with "
                          "--fresh to start the sweep over, or set a new 'storage' folder", str(spec.source))
    if recorded is not None:
        check_unchanged(spec, resolved, recorded)
    needs_tune = recorded is None or not all(r.finished for r in recorded.values())
    uid = next(iter(recorded.values())).payload["sweep_uid"] if recorded else uuid.uuid4().hex

    interrupted = threading.Event()
    started_ray = False
    # MLflow's runs are prepared while Ray starts: both mostly wait for other processes (the tracking store, Ray's
    # servers), so side by side they take about as long as the slower one.
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="orchestrate-mlflow") as pool:
        tracking = pool.submit(_prepare_tracking, spec, resolved, recorded, uid, kill_after_checkpoint,
                               wipe_out_dir_on_kill, timings)
        pool.submit(_import_report_modules)  # then, while the trials run, what the report will need
        try:
            if needs_tune:
                t_ray = time.time()
                started_ray = _init_ray(address, num_cpus, num_gpus, verbose,
                                        STORAGE_CREDENTIAL_VARS if spec.storage_is_uri else ())
                timings["ray_init_s"] = time.time() - t_ray
                _print_cluster(spec, address or os.environ.get("RAY_ADDRESS"), stream)
            runs, parent_id, run_ids, payloads = tracking.result()
            if kept := kept_trials_notice(sum(r.finished for r in recorded.values()) if recorded else 0):
                print(kept, file=stream, flush=True)
            if needs_tune:
                outcomes = _run_tune(spec, None if recorded else payloads, interrupted,
                                     interval_s=progress_interval_s, verbose=verbose, stream=stream, timings=timings)
            else:
                outcomes = recorded_outcomes(spec)
            # The runs' statuses, uploads and the report go to MLflow while Ray stops (they do not need it).
            report = pool.submit(_finish, spec, resolved, outcomes, runs, parent_id, run_ids, interrupted.is_set(),
                                 timings)
        finally:
            tracking.cancel()
            if started_ray:
                import ray

                t_stop = time.time()
                ray.shutdown()
                timings["ray_shutdown_s"] = time.time() - t_stop
        rows, files = report.result()

    timings["total_s"] = time.time() - t0
    outcome = SweepOutcome(spec=spec, rows=rows, files=files, parent_run_id=parent_id,
                           interrupted=interrupted.is_set(), timings=timings)
    _print_outcome(outcome, stream)
    return outcome


def _finish(spec: SweepSpec, resolved: Sequence[ResolvedTrial], outcomes: Mapping[str, TrialOutcome], runs: Any,
            parent_id: str, run_ids: Mapping[str, str], interrupted: bool,
            timings: dict[str, float]) -> tuple[list[TrialRow], dict[str, list[Path]]]:
    """Every trial's final MLflow status (and its best checkpoint uploaded, its own time span), the summary and
    plots, logged to the parent run with its status; returns the summary rows and the files written."""
    t_end = time.time()
    trial_outcomes = [outcomes.get(item.plan.trial_id, TrialOutcome("interrupted")) for item in resolved]
    rows = [TrialRow(trial_id=item.plan.trial_id, group_id=item.plan.group_id, point=item.plan.point,
                     seed=item.plan.seed, status=outcome.status, value=outcome.value,
                     checkpoint=str(outcome.checkpoint) if outcome.checkpoint else None,
                     run_id=run_ids[item.plan.trial_id], error=outcome.error, curve=outcome.curve)
            for item, outcome in zip(resolved, trial_outcomes, strict=True)]

    def finish_trial(item: ResolvedTrial, outcome: TrialOutcome, row: TrialRow) -> None:
        if outcome.status == "finished":
            best = outcome.checkpoint
            if (best is not None and best.name == "best.pt"
                    and not runs.has_artifact(row.run_id, f"{BEST_ARTIFACT}/{best.name}")):
                runs.log_artifacts(row.run_id, [best], artifact_path=BEST_ARTIFACT)
            if runs.status(row.run_id) != "FINISHED":
                runs.set_status(row.run_id, "FINISHED")
        elif outcome.status == "failed":
            runs.set_status(row.run_id, "FAILED", error=outcome.error)
        else:
            runs.set_status(row.run_id, "KILLED")
        runs.set_trial_times(row.run_id, item.plan.out_dir)  # the child's span is its trial's, not the sweep's

    # The plots and each trial's MLflow calls side by side: over HTTP each call mostly waits for the server. One at
    # a time for a SQLite store (one writer at a time; threads would only queue for its lock).
    side_by_side = not str(spec.mlflow.tracking_uri).startswith("sqlite:")
    with ThreadPoolExecutor(max_workers=min(8, len(rows) + 1) if side_by_side else 1) as pool:
        report = pool.submit(write_report, spec, rows)
        for done in [pool.submit(finish_trial, *trial)
                     for trial in zip(resolved, trial_outcomes, rows, strict=True)]:
            done.result()
        files = report.result()
        uploads = [pool.submit(runs.log_artifacts, parent_id, [path], artifact_path="report")
                   for path in [*files["summary"], *files["plots"]]]
        for done in [*uploads, pool.submit(_log_parent_metrics, runs, parent_id, spec, rows)]:
            done.result()
    if interrupted:
        runs.set_status(parent_id, "KILLED")
    elif all(r.status == "finished" for r in rows):
        runs.set_status(parent_id, "FINISHED")
    else:
        runs.set_status(parent_id, "FAILED", error=f"{sum(r.status == 'failed' for r in rows)} trial(s) failed")
    timings["report_s"] = time.time() - t_end
    return rows, files


def _log_parent_metrics(runs: Any, parent_id: str, spec: SweepSpec, rows: Sequence[TrialRow]) -> None:
    """The parent run gets each trial's value (``trial/<id>``), the best grid point's mean (``best/<metric>``) and
    the grid-point table (``report/ablation.json``); the experiment gets the sweep's runs view."""
    for row in rows:
        if row.status == "finished" and row.value is not None:
            key = re.sub(r"[^A-Za-z0-9_\-./: ]", ":", f"trial/{row.trial_id}")
            runs.client.log_metric(parent_id, key, row.value)
    groups = [g for g in group_rows(spec, rows) if g.values]
    if groups:
        runs.client.log_metric(parent_id, f"best/{spec.metric.name}", groups[0].mean)
        runs.client.set_tag(parent_id, "orchestrate.best_point", groups[0].group_id)
    runs.log_ablation(parent_id, ablation_columns(spec, rows))  # the table beside the plots; the UI's runs view


def _run_tune(spec: SweepSpec, payloads: list[dict[str, Any]] | None, interrupted: threading.Event, *,
              interval_s: float, verbose: bool, stream: Any, timings: dict[str, float]) -> dict[str, TrialOutcome]:
    """Run ``payloads`` as the sweep's new Tune experiment, or (``payloads`` None) restore it: unfinished and
    errored trials continue from their checkpoints, finished ones are kept. Returns every trial's outcome.
    Ray is already running (:func:`_init_ray`)."""
    t0 = time.time()
    import ray
    from ray import tune

    from orchestrate.trial import run_trial
    from orchestrate.tune_glue import (
        INTERRUPTED,
        OUTPUT,
        InterruptRelay,
        ProgressTable,
        RetryKeepsResultsJsonLogger,
        trial_id_of,
    )

    INTERRUPTED.clear()
    OUTPUT["stream"] = stream
    previous = signal.getsignal(signal.SIGINT)
    previous_usr1 = signal.getsignal(signal.SIGUSR1)

    def on_sigint(signum: int, frame: Any) -> None:
        if interrupted.is_set():
            signal.signal(signal.SIGINT, previous if callable(previous) else signal.default_int_handler)
            raise KeyboardInterrupt
        interrupted.set()
        INTERRUPTED.set()
        print(f"\n[{spec.name}] Ctrl+C: stopping the trials (press again to abort at once) ...", file=stream,
              flush=True)

    in_main = threading.current_thread() is threading.main_thread()
    if in_main:
        signal.signal(signal.SIGINT, on_sigint)
    os.environ["TUNE_DISABLE_SIGINT_HANDLER"] = "1"
    try:
        trainable = tune.with_resources(run_trial, _ray_resources(spec))
        if payloads is None:
            path, filesystem = tune_location(experiment_path(spec))
            tuner = tune.Tuner.restore(path, trainable=trainable, resume_unfinished=True, resume_errored=True,
                                       restart_errored=False, storage_filesystem=filesystem)
        else:
            storage_path, filesystem = tune_location(spec.storage)
            tuner = tune.Tuner(
                trainable,
                param_space={"trial": tune.grid_search(payloads)},
                tune_config=tune.TuneConfig(
                    max_concurrent_trials=_max_concurrent(spec, ray.cluster_resources(), len(payloads)),
                    # A trial's process serves the next trial: it keeps Ray Tune and torch imported, so the next
                    # one starts at once instead of after a new process's start-up. The trainer sets every piece
                    # of process-wide state a run depends on (seeds, threads, determinism flags) at its start.
                    reuse_actors=True,
                    trial_name_creator=trial_id_of,
                    trial_dirname_creator=trial_id_of,
                ),
                run_config=tune.RunConfig(
                    name=TUNE_EXPERIMENT, storage_path=storage_path, storage_filesystem=filesystem,
                    failure_config=tune.FailureConfig(max_failures=spec.retries),
                    checkpoint_config=tune.CheckpointConfig(num_to_keep=spec.checkpoint.keep), verbose=int(verbose),
                    callbacks=[ProgressTable(spec.name, spec.metric.name, spec.metric.mode,
                                             [p["trial_id"] for p in payloads], interval_s), InterruptRelay(),
                               RetryKeepsResultsJsonLogger()],
                ),
            )
        timings["tune_setup_s"] = time.time() - t0
        t_fit = time.time()
        grid = tuner.fit()
        timings["fit_s"] = time.time() - t_fit
        return outcomes_of(spec, grid)
    finally:
        if in_main:
            signal.signal(signal.SIGINT, previous)
            signal.signal(signal.SIGUSR1, previous_usr1)
        os.environ.pop("TUNE_DISABLE_SIGINT_HANDLER", None)


def _prepare_tracking(spec: SweepSpec, resolved: Sequence[ResolvedTrial], recorded: Mapping[str, Any] | None,
                      uid: str, kill_after_checkpoint: Sequence[str], wipe_out_dir_on_kill: bool,
                      timings: dict[str, float]) -> tuple[Any, str, dict[str, str], list[dict[str, Any]]]:
    """The sweep's MLflow parent and child runs (created, or found again on a re-run) and the trials' payloads:
    ``(runs, parent run id, run id per trial, payloads)``. Raises ConfigError for a recorded trial whose run is
    gone from the tracking store."""
    t0 = time.time()
    from orchestrate.runs import SweepRuns

    runs = SweepRuns(spec, uid=uid)
    parent_id = runs.parent()
    payloads, run_ids = [], {}
    for item in resolved:
        plan = item.plan
        run_id = run_ids[plan.trial_id] = runs.child(plan.trial_id, plan.group_id, point=plan.point, seed=plan.seed)
        old = recorded[plan.trial_id] if recorded else None
        if old is not None and old.payload["run_id"] != run_id:
            raise ConfigError(f"trial {plan.trial_id!r}", f"its MLflow run {old.payload['run_id']}, recorded in "
                              f"{experiment_path(spec)}, is not in {spec.mlflow.tracking_uri} any more. Run with "
                              "--fresh to start the sweep over", str(spec.source))
        if old is None or not old.finished:
            runs.set_status(run_id, "SCHEDULED")
        payloads.append(_payload(spec, item, uid, run_id, parent_id, plan.trial_id in set(kill_after_checkpoint),
                                 wipe_out_dir_on_kill))
    timings["prepare_tracking_s"] = time.time() - t0
    return runs, parent_id, run_ids, payloads


def _import_report_modules() -> None:
    """Import the report's plotting and table libraries (matplotlib, pandas: about a second) ahead of time."""
    import matplotlib.figure  # noqa: F401
    import pandas  # noqa: F401


def _print_cluster(spec: SweepSpec, address: str | None, stream: Any) -> None:
    """One line on the cluster joined (Ray's own "Connecting to existing Ray cluster" needs -v)."""
    if not address:
        return
    import ray

    total = ray.cluster_resources()
    print(f"[{spec.name}] joined the Ray cluster at {address}: {sum(n['Alive'] for n in ray.nodes())} node(s), "
          f"{total.get('CPU', 0):g} CPU, {total.get('GPU', 0):g} GPU", file=stream, flush=True)


def _print_outcome(outcome: SweepOutcome, stream: Any) -> None:
    spec = outcome.spec
    print(f"\n[{spec.name}] summary ({spec.metric.name}, {spec.metric.mode}; mean ± std over seeds):", file=stream)
    print(console_table(spec, outcome.rows), file=stream)
    for label, key in (("wrote", "summary"), ("plot ", "plots")):
        for path in outcome.files.get(key, []):
            print(f"  {label} {path}", file=stream)
    print(f"  MLflow: {spec.mlflow.tracking_uri} experiment {spec.mlflow.experiment!r}, parent run "
          f"{outcome.parent_run_id}; browse with: {spec.command('ui')}", file=stream)
    failed = [r for r in outcome.rows if r.status == "failed"]
    for row in failed:
        last = (row.error or "").strip().splitlines()[-1:] or [""]
        print(f"  FAILED {row.trial_id}: {last[0][:300]}", file=stream)
    if outcome.interrupted or any(r.status == "interrupted" for r in outcome.rows):
        print(f"\nInterrupted. Finished trials are kept; resume with:\n  {spec.command()}", file=stream)
    elif failed:
        print(f"\n{len(failed)} trial(s) failed after {spec.retries} retries; fix the cause and run the same "
              f"command again to retry them:\n  {spec.command()}", file=stream)
    stream.flush()


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {value}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m orchestrate.sweep", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("sweep_file", help="the sweep YAML file, e.g. sweeps/sigma.yaml")
    parser.add_argument("--smoke", action="store_true",
                        help="apply the file's smoke section: synthetic data, tiny model and budget (CPU)")
    parser.add_argument("--dry-run", action="store_true", help="print the trials and exit (no Ray, no MLflow)")
    parser.add_argument("--fresh", action="store_true", help="delete the storage folder (a URI storage: its Tune "
                        "experiment) and the workdir, and start over")
    parser.add_argument("--max-trials", type=_positive_int, default=None, metavar="N",
                        help="refuse sweeps of more than N trials (default: the file's max_trials, else "
                        f"{DEFAULT_MAX_TRIALS})")
    parser.add_argument("--address", default=None, help="join an existing Ray cluster (default: $RAY_ADDRESS, "
                        "else a local Ray)")
    parser.add_argument("--num-cpus", type=int, default=None, help="CPUs of the local Ray (default: all)")
    parser.add_argument("--num-gpus", type=float, default=None, help="GPUs of the local Ray (default: detected)")
    parser.add_argument("--progress-interval", type=float, default=10.0,
                        help="not on a terminal: at most one new copy of the live table per this many seconds for "
                        "new results (status changes print at once; on a terminal the table is redrawn in place)")
    parser.add_argument("-v", "--verbose", action="store_true",
                        help="show the trials' own output (Ray log_to_driver) and Ray's / MLflow's start-up messages")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        spec, resolved = prepare(args.sweep_file, smoke=args.smoke, max_trials=args.max_trials, stream=sys.stderr,
                                 check_data=not args.dry_run)
        if args.dry_run:
            recorded = None if args.fresh else recorded_trials(spec)
            finished = frozenset(t for t, r in (recorded or {}).items() if r.finished)
            print(describe_trials(spec, resolved, finished))
            if warning := missing_data_warning(spec, resolved):
                print(warning, file=sys.stderr, flush=True)
            return 0
        outcome = run_sweep(spec, resolved, fresh=args.fresh, address=args.address, num_cpus=args.num_cpus,
                            num_gpus=args.num_gpus, progress_interval_s=args.progress_interval, verbose=args.verbose)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        # Ctrl+C outside the Tune run (which handles it itself): validation, MLflow setup, the report.
        print("interrupted (Ctrl+C); finished trials are kept, run the same command again to go on",
              file=sys.stderr)
        return 130
    if outcome.interrupted:
        return 130
    return 0 if outcome.ok else 1


if __name__ == "__main__":
    sys.exit(main())
