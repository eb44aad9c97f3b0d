"""The Ray Tune function trainable: one trial = one acfnet training, checkpointed through Tune.

A trial receives a *payload* (``config["trial"]``, built by :func:`orchestrate.sweep._payload`, recorded by Tune).
It puts the checkpoint Tune hands it (a retry, a restored experiment) into ``<out_dir>/checkpoints/``, replacing
what is there, so the trainer resumes from Tune's record, never from a folder that happens to be on this node;
trains with :func:`acfnet.engine.train`; and reports each evaluation, with the checkpoint of its step, through
:class:`orchestrate.tune_glue.TuneReportHook`. With ``workers > 1`` it runs a Ray Train ``TorchTrainer`` (DDP)
and relays rank 0's reports, which come through a Ray queue. Fault injection for tests: ``payload["fault"]``
(:meth:`~orchestrate.tune_glue.TuneReportHook.maybe_kill_self`). See docs/sweeps.md, "Running, interrupting,
resuming" (checkpoints, data-parallel trials).
"""

from __future__ import annotations

import contextlib
import json
import os
import posixpath
import re
import shutil
import sys
import tempfile
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from acfnet.config import load_config
from acfnet.engine.checkpoint import list_step_checkpoints, sidecar_path
from acfnet.engine.results import BEST_CHECKPOINT, CHECKPOINT_DIR
from acfnet.errors import CheckpointError

if TYPE_CHECKING:
    from orchestrate.tune_glue import TuneReportHook

INTERVALS_FILE = "orchestrate_intervals.jsonl"


# ------------------------------------------------------------------------------------------------ Tune checkpoints


def _checkpoint_files(step_file: Path) -> list[Path]:
    """Those that exist of ``step_file``, the ``best.pt`` beside it, and their sidecars: a Tune checkpoint's files."""
    best = step_file.parent / BEST_CHECKPOINT
    return [path for path in (step_file, sidecar_path(step_file), best, sidecar_path(best)) if path.is_file()]


def pack_checkpoint(step_file: Path, into: Path) -> None:
    """Put trainer checkpoint ``step_file`` (and its sidecar), and the run's ``best.pt`` (and sidecar) if there is
    one, into the folder ``into``: the contents of a Tune checkpoint. Files are hard-linked where possible."""
    into.mkdir(parents=True, exist_ok=True)
    for source in _checkpoint_files(step_file):
        try:
            os.link(source, into / source.name)
        except OSError:
            shutil.copy2(source, into / source.name)


def unpack_checkpoint(checkpoint_dir: Path, out_dir: Path) -> int:
    """Make ``<out_dir>/checkpoints/`` hold exactly the acfnet checkpoint of Tune checkpoint ``checkpoint_dir``
    (step file, sidecars, ``best.pt``), replacing the step checkpoints and ``best.pt`` found there. Returns the
    step. The trainer verifies the files (SHA-256 sidecar or zip CRCs) when it loads them."""
    found = list_step_checkpoints(checkpoint_dir)
    if len(found) != 1:
        raise CheckpointError(
            f"{checkpoint_dir}: a Tune checkpoint of this sweep holds exactly one step-XXXXXXXX.pt, found "
            f"{[p.name for _, p in found] or 'none'}; it was not written by orchestrate.trial. Run the sweep "
            "with --fresh to start over")
    step, step_file = found[0]
    target = out_dir / CHECKPOINT_DIR
    target.mkdir(parents=True, exist_ok=True)
    stale = [path for _, path in list_step_checkpoints(target)] + [target / BEST_CHECKPOINT]
    for path in stale:
        path.unlink(missing_ok=True)
        sidecar_path(path).unlink(missing_ok=True)
    for source in _checkpoint_files(step_file):
        shutil.copy2(source, target / source.name)
    return step


def restore_from_tune(out_dir: Path) -> bool:
    """Unpack the checkpoint Tune hands this trial into ``out_dir``; False when Tune has none (a first start)."""
    from ray import tune

    checkpoint = existing_checkpoint(tune.get_checkpoint())
    if checkpoint is None:
        return False
    with checkpoint.as_directory() as folder:
        unpack_checkpoint(Path(folder), out_dir)
    return True


def existing_checkpoint(checkpoint: Any) -> Any:
    """``checkpoint`` (a Tune checkpoint), or, when its folder is gone, the newest ``checkpoint_NNNNNN`` beside it.

    Tune saves its experiment state now and then, and prunes old checkpoints (``checkpoint.keep``) as new ones
    arrive: after a driver crash its saved state may name a checkpoint it has pruned since. The trial then resumes
    from the newest one still in storage, which is later, not earlier, than the one named."""
    if checkpoint is None:
        return None
    import pyarrow.fs as pafs
    from ray import tune

    fs = checkpoint.filesystem
    if fs.get_file_info(checkpoint.path).type != pafs.FileType.NotFound:
        return checkpoint
    parent = posixpath.dirname(checkpoint.path.rstrip("/"))
    found = [info.path for info in fs.get_file_info(pafs.FileSelector(parent, allow_not_found=True))
             if info.type == pafs.FileType.Directory and re.fullmatch(r"checkpoint_\d+", info.base_name)]
    if not found:
        return None
    newest = max(found, key=lambda path: int(posixpath.basename(path).rsplit("_", 1)[1]))
    print(f"[orchestrate] Tune's checkpoint {checkpoint.path} is gone (pruned after Tune last saved its state); "
          f"resuming from {newest}", file=sys.stderr, flush=True)
    return tune.Checkpoint(newest, filesystem=fs)


def report_to_tune(metrics: dict[str, float], checkpoint_path: str | None) -> None:
    """``ray.tune.report``, with trainer checkpoint ``checkpoint_path`` packed as a Tune checkpoint (Tune copies
    it into the experiment under ``storage`` before this returns)."""
    from ray import tune

    if checkpoint_path is None or not Path(checkpoint_path).is_file():
        tune.report(metrics)
        return
    with tempfile.TemporaryDirectory(prefix="orchestrate-ckpt-") as tmp:
        pack_checkpoint(Path(checkpoint_path), Path(tmp))
        tune.report(metrics, checkpoint=tune.Checkpoint.from_directory(tmp))


# ------------------------------------------------------------------------------------------------ the trial


def _record_interval(out_dir: Path, start: float, end: float) -> None:
    torch = sys.modules.get("torch")
    record = {
        "start": start, "end": end, "pid": os.getpid(), "cuda_visible_devices": os.environ.get("CUDA_VISIBLE_DEVICES"),
        "torch_threads": torch.get_num_threads() if torch is not None else None,
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
    }
    with (out_dir / INTERVALS_FILE).open("a", encoding="utf-8") as handle:
        handle.write(json.dumps(record, default=float) + "\n")
        handle.flush()
        os.fsync(handle.fileno())


def run_trial(config: dict[str, Any]) -> None:
    """Ray Tune function trainable (``config["trial"]`` is the payload)."""
    if "torch" not in sys.modules:  # OpenMP reads it when torch loads (orchestrate.sweep.trial_worker_env's policy)
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    payload = config["trial"]
    out_dir = Path(payload["out_dir"])
    out_dir.mkdir(parents=True, exist_ok=True)
    resume = restore_from_tune(out_dir)
    started = time.time()
    if int(payload.get("workers", 1)) > 1:
        events = _run_ddp(payload, resume)
    else:
        from acfnet.engine import train
        from orchestrate.tune_glue import TuneReportHook

        events = TuneReportHook(payload, report_to_tune)
        cfg = load_config(payload["base"], payload["overrides"])
        try:
            train(cfg, out_dir, resume=resume, hooks=[events])
        finally:
            _record_interval(out_dir, started, time.time())
        events.flush()
    if not events.last_metrics:
        raise RuntimeError(f"trial {payload['trial_id']}: training ended without an evaluation; set "
                           "train.eval_every or make sure the trainer evaluates at the end")


# ------------------------------------------------------------------------------------------------ DDP


def _ddp_worker_loop(loop_config: dict[str, Any]) -> None:
    """``train_loop_per_worker`` of the TorchTrainer: every rank trains; rank 0's hook reports."""
    import torch.distributed as dist

    from acfnet.engine import train
    from orchestrate.tune_glue import QueueReportHook

    payload, queue = loop_config["payload"], loop_config["queue"]
    events = QueueReportHook(payload, queue)
    cfg = load_config(payload["base"], payload["overrides"])
    train(cfg, Path(payload["out_dir"]), resume=loop_config["resume"], hooks=[events])
    events.flush()
    rank = dist.get_rank() if dist.is_available() and dist.is_initialized() else 0
    if rank == 0:
        queue.put(("done", {}, events.last_checkpoint))


def _free_dead_attempts(payload: Mapping[str, Any]) -> None:
    """Remove the placement groups a dead attempt's Ray Train controller left (see orchestrate.placement_groups),
    so that this attempt's workers can be scheduled; says so on stderr."""
    from orchestrate.placement_groups import remove_orphaned_placement_groups

    if removed := remove_orphaned_placement_groups():
        print(f"trial {payload['trial_id']}: removed {len(removed)} placement group(s) left by a dead attempt's "
              f"workers: {', '.join(removed)}", file=sys.stderr, flush=True)


def _run_ddp(payload: Mapping[str, Any], resume: bool) -> TuneReportHook:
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
    resources = {"CPU": max(0.01, float(payload.get("cpu", 1)) - coordinator / workers),
                 **payload.get("custom_resources", {})}
    if use_gpu:
        resources["GPU"] = float(payload["gpu"])
    trainer = TorchTrainer(
        _ddp_worker_loop,
        train_loop_config={"payload": dict(payload), "queue": queue, "resume": resume},
        scaling_config=ScalingConfig(num_workers=workers, use_gpu=use_gpu, resources_per_worker=resources),
        torch_config=BoundStoreTorchConfig(backend="nccl" if use_gpu else "gloo"),
        run_config=RunConfig(name=f"ddp-{payload['trial_id']}",
                             storage_path=str(Path(payload["out_dir"]) / "ray_train"),
                             failure_config=FailureConfig(max_failures=0)),
    )
    events = TuneReportHook(payload, report_to_tune)
    failure: list[BaseException] = []
    started = time.time()

    def fit() -> None:
        try:
            trainer.fit()
        except BaseException as exc:
            failure.append(exc)

    _free_dead_attempts(payload)
    thread = threading.Thread(target=fit, name=f"ddp-{payload['trial_id']}", daemon=True)
    thread.start()
    done, heard, polls = False, False, 0
    while True:
        try:
            kind, data, ckpt = queue.get(timeout=0.5)
            heard = True
        except Empty:
            if not thread.is_alive() and queue.empty():
                break
            polls += 1
            if not heard and polls % 10 == 0:  # a dead attempt's controller may die only after we started
                _free_dead_attempts(payload)
            continue
        if kind == "report":
            events.last_metrics = {k: v for k, v in data.items() if k.startswith("val/")}
            if ckpt:
                events.last_checkpoint = ckpt
            report_to_tune(data, ckpt)
            if ckpt:
                events.maybe_kill_self()
        elif kind == "done":
            done = True
    thread.join()
    _record_interval(Path(payload["out_dir"]), started, time.time())
    with contextlib.suppress(Exception):
        ray.kill(queue.actor)
    if failure:
        raise RuntimeError(f"trial {payload['trial_id']}: data-parallel training failed: {failure[0]}") from failure[0]
    if not done:
        raise RuntimeError(f"trial {payload['trial_id']}: data-parallel training ended without rank 0's result")
    return events
