"""Ray Tune pieces (imports Ray and torch): the driver's Ctrl+C stopper, and the trial's :class:`TuneReportHook`,
the trainer hook that reports evaluations to Tune (the driver's live table is :mod:`orchestrate.console`).

They are module-level classes so that Tune pickles them by reference; the state they share with the driver
(the interrupt flag, the output stream) lives in module globals, not in the pickled objects. Only the Ray
parts of a sweep import this module, so ``--dry-run`` loads neither Ray nor torch.
"""

from __future__ import annotations

import os
import signal
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ray import tune

from acfnet.engine.hooks import HookBase
from orchestrate.trial import EVALS_FILE, KILL_MARKER, _append_jsonl

if TYPE_CHECKING:
    from acfnet.engine.trainer import Trainer

#: Set by the driver's SIGINT handler; the stopper then ends every trial.
INTERRUPTED = threading.Event()
#: Where the progress table is printed (the driver sets it; default stdout).
OUTPUT: dict[str, Any] = {"stream": None}


class StopOnInterrupt(tune.Stopper):
    """Stops every trial once Ctrl+C set :data:`INTERRUPTED` (Tune's own SIGINT handler is disabled)."""

    def __call__(self, trial_id: str, result: dict) -> bool:
        return INTERRUPTED.is_set()

    def stop_all(self) -> bool:
        return INTERRUPTED.is_set()


class TuneReportHook(HookBase):
    """The trainer hook of one trial: evaluations go to ``report(metrics, checkpoint_path)`` and to
    ``<out_dir>/orchestrate_evals.jsonl``.

    ``report`` is ``ray.tune.report`` in a single-process trial, a Ray queue in a DDP worker
    (:class:`QueueReportHook`). An evaluation is held until the trainer moves on (next step / checkpoint / end)
    so that a checkpoint saved at the same step travels with it.
    """

    def __init__(self, payload: Mapping[str, Any], report: Callable[[dict[str, float], str | None], None]) -> None:
        self.payload = payload
        self.out_dir = Path(payload["out_dir"])
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.metric = payload["metric"]
        self._report = report
        self._pending: tuple[int, dict[str, float]] | None = None
        self._pending_ckpt: tuple[int, str] | None = None
        self.last_metrics: dict[str, float] = {}
        self.last_checkpoint: str | None = None
        self.stop_requested = False

    # ----------------------------------------------------------------------------------- hook events
    def after_step(self, trainer: Trainer, step: int, terms: Mapping[str, float]) -> None:
        if self._pending is not None and step > self._pending[0]:
            self.flush()

    def after_eval(self, trainer: Trainer, metrics: Mapping[str, float]) -> None:
        self.record_eval(trainer.step, metrics)

    def on_checkpoint(self, trainer: Trainer, path: Path) -> None:
        self.record_checkpoint(trainer.step, path)

    def should_stop(self, trainer: Trainer) -> bool:
        return self.stop_requested

    # ----------------------------------------------------------------------------------- internals
    def record_eval(self, step: int, metrics: Mapping[str, Any]) -> None:
        """Hold the evaluation of ``step`` (validation metrics under ``val/``, as in MLflow) for reporting."""
        if self._pending is not None:
            self.flush()
        clean = {(str(k) if str(k).startswith("val/") else f"val/{k}"): float(v)
                 for k, v in metrics.items() if _is_number(v)}
        if self.metric not in clean:
            raise KeyError(
                f"trial {self.payload['trial_id']}: the sweep's metric {self.metric!r} is not among the "
                f"evaluation metrics {sorted(clean)}; fix 'metric.name' in {self.payload['sweep_file']}"
            )
        _append_jsonl(self.out_dir / EVALS_FILE, {"step": int(step), "metrics": clean, "time": time.time()})
        self.last_metrics = clean
        self._pending = (int(step), clean)
        if self._pending_ckpt is not None and self._pending_ckpt[0] == step:
            self.flush()

    def record_checkpoint(self, step: int, path: str | os.PathLike[str]) -> None:
        """Attach checkpoint ``path`` to the held evaluation of the same ``step``, else keep it for the next."""
        self.last_checkpoint = str(path)
        if self._pending is not None and self._pending[0] == step:
            self._pending_ckpt = (int(step), str(path))
            self.flush()
        else:
            if self._pending is not None:
                self.flush()
            self._pending_ckpt = (int(step), str(path))
        self._maybe_kill_self()

    def flush(self) -> None:
        """Report the held evaluation (with the checkpoint of its step, if one was written)."""
        if self._pending is None:
            return
        step, metrics = self._pending
        ckpt = self._pending_ckpt[1] if self._pending_ckpt and self._pending_ckpt[0] == step else None
        self._pending = None
        if ckpt is not None:
            self._pending_ckpt = None
        self._report({**metrics, "step": float(step)}, ckpt)

    def _maybe_kill_self(self) -> None:
        if not self.payload.get("kill_after_checkpoint"):
            return
        marker = self.out_dir / KILL_MARKER
        if marker.exists():
            return
        marker.write_text(f"killed at {time.time()}\n")
        with marker.open("a") as handle:
            os.fsync(handle.fileno())
        os.kill(os.getpid(), signal.SIGKILL)


class QueueReportHook(TuneReportHook):
    """The rank-0 hook inside a Ray Train worker: reports go through a Ray queue to the Tune trial."""

    def __init__(self, payload: Mapping[str, Any], queue: Any) -> None:
        super().__init__(payload, lambda metrics, ckpt: queue.put(("report", metrics, ckpt)))
        self.queue = queue


def _is_number(value: Any) -> bool:
    try:
        float(value)
    except (TypeError, ValueError):
        return False
    return True

