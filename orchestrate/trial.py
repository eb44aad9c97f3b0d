"""The Ray Tune function trainable: one trial = one acfnet training, reported to Tune by a trainer hook.

A trial receives a *payload* (``config["trial"]``, built by :mod:`orchestrate.sweep`): its stable id, the base
config path, the full list of ``key=value`` overrides (grid point, seed, absolute ``out_dir``, tracking wiring
with the pre-created MLflow child run id, device and threads), the metric, and its resources. It

1. loads and validates the config with :func:`acfnet.config.load_config` (already checked before Ray started);
2. calls :func:`acfnet.engine.train` with ``resume=True`` — so a retried trial (Ray restarts it after a
   crash / SIGKILL) or a resumed sweep continues from the latest checkpoint in its ``out_dir``;
3. forwards each evaluation to ``ray.tune.report`` through :class:`orchestrate.tune_glue.TuneReportHook` (with
   the checkpoint written at the same step attached, so Ray's checkpoint bookkeeping follows the trainer's), and
   appends them to ``<out_dir>/orchestrate_evals.jsonl``
   (one JSON object per evaluation: ``{"step": ..., "metrics": {...}, "time": ...}``);
4. on success writes ``<out_dir>/orchestrate_result.json`` atomically: the marker the driver reads to record the
   trial as finished.

With ``workers > 1`` the trial runs a Ray Train ``TorchTrainer`` (DDP: gloo on CPU, NCCL on GPU) inside the Tune
trial; the rank-0 worker's hook (the trainer has hooks on rank 0 only) sends its reports through a Ray queue
to the trial, which reports them to Tune: one set of metrics per trial, not one per worker.

Fault injection for tests: ``payload["kill_after_checkpoint"]`` makes the trial SIGKILL its own process right after
its first checkpoint, once (a marker file in ``out_dir`` records that it happened).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from orchestrate.tune_glue import TuneReportHook

RESULT_FILE = "orchestrate_result.json"
EVALS_FILE = "orchestrate_evals.jsonl"
INTERVALS_FILE = "orchestrate_intervals.jsonl"
KILL_MARKER = ".orchestrate_killed_once"


def _atomic_json(path: Path, data: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    with os.fdopen(fd, "w", encoding="utf-8") as handle:
        json.dump(data, handle, indent=2, default=str)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)


def _append_jsonl(path: Path, record: Mapping[str, Any]) -> None:
    with path.open("a", encoding="utf-8") as handle:
        handle.write(json.dumps(record, default=float) + "\n")
        handle.flush()
        os.fsync(handle.fileno())


def read_evals(out_dir: Path) -> list[dict[str, Any]]:
    """Evaluations recorded by a trial, one per step (a step evaluated twice across a resume keeps the last)."""
    path = Path(out_dir) / EVALS_FILE
    by_step: dict[int, dict[str, Any]] = {}
    if path.is_file():
        for line in path.read_text().splitlines():
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line cut by a SIGKILL
            by_step[int(record["step"])] = record
    return [by_step[s] for s in sorted(by_step)]


def read_result(out_dir: Path) -> dict[str, Any] | None:
    path = Path(out_dir) / RESULT_FILE
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def _tune_report(metrics: dict[str, float], checkpoint_path: str | None) -> None:
    """``ray.tune.report`` with the trainer's checkpoint file (hard-linked, else copied) as a Tune checkpoint."""
    from ray import tune

    if checkpoint_path is None or not Path(checkpoint_path).exists():
        tune.report(metrics)
        return
    source = Path(checkpoint_path)
    with tempfile.TemporaryDirectory(prefix="orchestrate-ckpt-") as tmp:
        if source.is_dir():
            shutil.copytree(source, Path(tmp) / source.name)
        else:
            try:
                os.link(source, Path(tmp) / source.name)
            except OSError:
                shutil.copy2(source, Path(tmp) / source.name)
        (Path(tmp) / "orchestrate_checkpoint.json").write_text(
            json.dumps({"source": str(source), "step": metrics.get("step")}))
        tune.report(metrics, checkpoint=tune.Checkpoint.from_directory(tmp))


def _record_interval(out_dir: Path, start: float, end: float) -> None:
    import sys

    torch = sys.modules.get("torch")
    _append_jsonl(out_dir / INTERVALS_FILE, {
        "start": start, "end": end, "pid": os.getpid(), "cuda_visible_devices": os.environ.get("CUDA_VISIBLE_DEVICES"),
        "torch_threads": torch.get_num_threads() if torch is not None else None,
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
    })


def _passive_openmp() -> None:
    """``OMP_WAIT_POLICY=PASSIVE`` for this trial process if nobody chose a policy: OpenMP reads it when torch
    loads, so it only helps before the first ``import torch`` (the driver also passes it through Ray's
    environment, :func:`orchestrate.sweep.trial_worker_env`). Spinning OpenMP threads of trials sharing cores
    slow each other down many times over."""
    import sys

    if "torch" not in sys.modules:
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def _result_fields(result: Any) -> dict[str, Any]:
    """The TrainResult's public fields as plain data (written into the result marker)."""
    fields: dict[str, Any] = {}
    for name in ("steps", "step", "global_step", "epochs", "best_checkpoint", "last_checkpoint", "checkpoint",
                 "best_metric", "best_step", "final_metrics", "metrics", "best_metrics", "out_dir", "run_id",
                 "resumed_from", "stopped_early"):
        if hasattr(result, name):
            value = getattr(result, name)
            fields[name] = str(value) if isinstance(value, Path) else value
    return json.loads(json.dumps(fields, default=str))


def _load_trial_config(payload: Mapping[str, Any]) -> Any:
    from acfnet.config import load_config

    return load_config(payload["base"], payload["overrides"])


def _finish(payload: Mapping[str, Any], events: TuneReportHook, result: Any, started: float) -> None:
    fields = _result_fields(result)
    best = fields.get("best_checkpoint") or fields.get("last_checkpoint") or fields.get("checkpoint")
    _atomic_json(Path(payload["out_dir"]) / RESULT_FILE, {
        "trial_id": payload["trial_id"], "metric": payload["metric"],
        "value": events.last_metrics.get(payload["metric"]), "final_metrics": events.last_metrics,
        "checkpoint": best or events.last_checkpoint, "last_checkpoint": events.last_checkpoint,
        "run_id": payload.get("run_id"), "train_result": fields, "finished_at": time.time(),
        "started_at": started,
    })


def run_trial(config: dict[str, Any]) -> None:
    """Ray Tune function trainable (``config["trial"]`` is the payload)."""
    _passive_openmp()
    payload = config["trial"]
    out_dir = Path(payload["out_dir"])
    out_dir.mkdir(parents=True, exist_ok=True)
    started = time.time()
    if int(payload.get("workers", 1)) > 1:
        events = _run_ddp(payload)
        result = events.train_result
    else:
        from acfnet.engine import train
        from orchestrate.tune_glue import TuneReportHook

        events = TuneReportHook(payload, _tune_report)
        cfg = _load_trial_config(payload)
        try:
            result = train(cfg, out_dir, resume=True, hooks=[events])
        finally:
            _record_interval(out_dir, started, time.time())
        events.flush()
    if not events.last_metrics:
        raise RuntimeError(f"trial {payload['trial_id']}: training ended without an evaluation; set "
                           "train.eval_every or make sure the trainer evaluates at the end")
    _finish(payload, events, result, started)


# ------------------------------------------------------------------------------------------------ DDP


def _ddp_worker_loop(loop_config: dict[str, Any]) -> None:
    """``train_loop_per_worker`` of the TorchTrainer: every rank trains; rank 0's hook reports."""
    import torch.distributed as dist

    from acfnet.engine import train
    from orchestrate.tune_glue import QueueReportHook

    payload, queue = loop_config["payload"], loop_config["queue"]
    events = QueueReportHook(payload, queue)
    cfg = _load_trial_config(payload)
    result = train(cfg, Path(payload["out_dir"]), resume=True, hooks=[events])
    events.flush()
    rank = dist.get_rank() if dist.is_available() and dist.is_initialized() else 0
    if rank == 0:
        queue.put(("done", _result_fields(result), events.last_checkpoint))


def _run_ddp(payload: Mapping[str, Any]) -> Any:
    """Run a data-parallel training (Ray Train TorchTrainer) inside this Tune trial and relay rank 0's reports."""
    import ray
    from ray.train import FailureConfig, RunConfig, ScalingConfig
    from ray.train.torch import TorchTrainer
    from ray.util.queue import Empty, Queue

    from orchestrate.bound_store import BoundStoreTorchConfig
    from orchestrate.tune_glue import TuneReportHook

    workers = int(payload["workers"])
    use_gpu = float(payload.get("gpu", 0)) > 0
    queue = Queue(actor_options={"num_cpus": 0})
    # The Tune trial itself holds a sliver of CPU (orchestrate.sweep.DDP_COORDINATOR_CPU): the workers take the
    # rest, so the whole trial needs exactly cpu × workers (e.g. 2 workers × 1 CPU on a 2-CPU machine).
    coordinator = float(payload.get("coordinator_cpu", 0.0))
    resources = {"CPU": max(0.01, float(payload.get("cpu", 1)) - coordinator / workers)}
    if use_gpu:
        resources["GPU"] = float(payload["gpu"])
    trainer = TorchTrainer(
        _ddp_worker_loop,
        train_loop_config={"payload": dict(payload), "queue": queue},
        scaling_config=ScalingConfig(num_workers=workers, use_gpu=use_gpu, resources_per_worker=resources),
        torch_config=BoundStoreTorchConfig(backend="nccl" if use_gpu else "gloo"),
        run_config=RunConfig(name=f"ddp-{payload['trial_id']}",
                             storage_path=str(Path(payload["out_dir"]) / "ray_train"),
                             failure_config=FailureConfig(max_failures=0)),
    )
    events = TuneReportHook(payload, _tune_report)
    events.train_result = None  # type: ignore[attr-defined]
    failure: list[BaseException] = []
    started = time.time()

    def fit() -> None:
        try:
            trainer.fit()
        except BaseException as exc:
            failure.append(exc)

    thread = threading.Thread(target=fit, name=f"ddp-{payload['trial_id']}", daemon=True)
    thread.start()
    done: tuple[dict[str, Any], str | None] | None = None
    while True:
        try:
            kind, data, ckpt = queue.get(timeout=0.5)
        except Empty:
            if not thread.is_alive():
                if queue.empty():
                    break
            continue
        if kind == "report":
            events.last_metrics = {k: v for k, v in data.items() if k != "step"}
            if ckpt:
                events.last_checkpoint = ckpt
            _tune_report(data, ckpt)
        elif kind == "done":
            done = (data, ckpt)
    thread.join()
    _record_interval(Path(payload["out_dir"]), started, time.time())
    try:
        ray.kill(queue.actor)
    except Exception:
        pass
    if failure:
        raise RuntimeError(f"trial {payload['trial_id']}: data-parallel training failed: {failure[0]}") from failure[0]
    if done is None:
        raise RuntimeError(f"trial {payload['trial_id']}: data-parallel training ended without rank 0's result")
    events.train_result = _DictResult(done[0])  # type: ignore[attr-defined]
    return events


class _DictResult:
    """A TrainResult-like view of the fields rank 0 sent back."""

    def __init__(self, fields: Mapping[str, Any]) -> None:
        for key, value in fields.items():
            setattr(self, key, value)
