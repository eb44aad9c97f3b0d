"""Ray Tune pieces (imports Ray and torch): the driver's Ctrl+C relay and live table (:class:`ProgressTable`, the
board of :mod:`orchestrate.console`), and the trial's :class:`TuneReportHook`, the trainer hook that reports
evaluations to Tune.

They are module-level classes so that Tune pickles them by reference; the state they share with the driver
(the interrupt flag, the output stream) lives in module globals, not in the pickled objects. Only the Ray
parts of a sweep import this module, so ``--dry-run`` loads neither Ray nor torch.
"""

from __future__ import annotations

import os
import shutil
import signal
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ray import tune
from ray.tune.logger import JsonLoggerCallback

from acfnet.atomic import atomic_write_text
from acfnet.engine.hooks import HookBase
from orchestrate.console import TrialBoard

if TYPE_CHECKING:
    from acfnet.engine.trainer import Trainer

#: Set by the driver's SIGINT handler; :class:`InterruptRelay` then interrupts the Tune run.
INTERRUPTED = threading.Event()
#: Where the progress table is printed (the driver sets it; default stdout).
OUTPUT: dict[str, Any] = {"stream": None}


class InterruptRelay(tune.Callback):
    """Hands a Ctrl+C (:data:`INTERRUPTED`, set by the driver's handler) to Tune's own interruption, which saves
    the experiment with the unfinished trials pending so that ``Tuner.restore`` continues them (a stopper would
    mark them finished). Tune 2.61 listens for it on SIGUSR1 (the driver keeps SIGINT for its own message and
    second-Ctrl+C abort, through ``TUNE_DISABLE_SIGINT_HANDLER``): this callback raises SIGUSR1 at the next step
    of Tune's loop, only when a Python handler (Tune's) is installed for it, so it can never kill the driver."""

    relayed = False  # SIGUSR1 is raised once

    def on_step_begin(self, iteration: int, trials: list, **info: Any) -> None:
        if INTERRUPTED.is_set() and not self.relayed and callable(signal.getsignal(signal.SIGUSR1)):
            self.relayed = True
            signal.raise_signal(signal.SIGUSR1)


def trial_id_of(trial: Any) -> str:
    """A Tune trial's sweep trial id (its payload's): its name and folder in the experiment."""
    return str(trial.config["trial"]["trial_id"])


class ProgressTable(tune.Callback):
    """The Tune callback of a sweep's driver: keeps a :class:`~orchestrate.console.TrialBoard` of the run's trials
    (``trials``: their ids, listed as PENDING from the start) up to date."""

    def __init__(self, sweep: str, metric: str, mode: str, trials: Sequence[str], interval_s: float) -> None:
        # No stream is kept (Tune pickles its callbacks): the table goes to OUTPUT["stream"], or stdout.
        self.board = TrialBoard(sweep, metric, mode, trial_ids=[str(t) for t in trials], interval_s=interval_s)

    def _show(self, force: bool = False) -> None:
        self.board.refresh(force=force, stream=OUTPUT["stream"])

    def on_trial_start(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
        self.board.started(trial_id_of(trial))
        self._show()

    def on_trial_result(self, iteration: int, trials: list, trial: Any, result: Mapping[str, Any],
                        **info: Any) -> None:
        value, step = result.get(self.board.metric), result.get("step")
        self.board.result(trial_id_of(trial), None if step is None else int(step),
                          None if value is None else float(value))
        self._show()

    def on_trial_complete(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
        self.board.finished(trial_id_of(trial), "DONE")
        self._show(force=True)

    def on_trial_recover(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
        self.board.retried(trial_id_of(trial))
        self._show(force=True)

    def on_trial_error(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
        self.board.finished(trial_id_of(trial), "FAILED")
        self._show(force=True)

    def on_step_end(self, iteration: int, trials: list, **info: Any) -> None:
        self._show()  # on a TTY: the elapsed time and ETA tick; elsewhere: prints only what changed

    def on_experiment_end(self, trials: list, **info: Any) -> None:
        self._show(force=True)
        self.board.release()


class TuneReportHook(HookBase):
    """The trainer hook of one trial: evaluations go to ``report(metrics, checkpoint_path)``.

    ``report`` is :func:`orchestrate.trial.report_to_tune` in a single-process trial, a Ray queue in a DDP worker
    (:class:`QueueReportHook`). An evaluation is held until the trainer moves on (next step / checkpoint / end)
    so that a checkpoint saved at the same step travels with it. Every report carries ``step`` and
    ``start_step``, the step this attempt of the trial resumed from (0: it started from scratch), so Tune's
    results show where each retry began.
    """

    def __init__(self, payload: Mapping[str, Any], report: Callable[[dict[str, float], str | None], None]) -> None:
        self.payload = payload
        self.out_dir = Path(payload["out_dir"])
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.metric = payload["metric"]
        self._report = report
        self._pending: tuple[int, dict[str, float]] | None = None
        self.last_metrics: dict[str, float] = {}
        self.last_checkpoint: str | None = None
        self.start_step = 0
        self.stop_requested = False

    # ----------------------------------------------------------------------------------- hook events
    def before_train(self, trainer: Trainer) -> None:
        self.start_step = int(trainer.step)

    def after_step(self, trainer: Trainer, step: int, terms: Mapping[str, float]) -> None:
        if self._pending is not None and step > self._pending[0]:
            self.flush()

    def after_eval(self, trainer: Trainer, metrics: Mapping[str, float]) -> None:
        """Hold the evaluation (the trainer's scalar metrics, under ``val/`` as in MLflow) for reporting."""
        self.flush()
        clean = {(k if k.startswith("val/") else f"val/{k}"): float(v) for k, v in metrics.items()}
        if self.metric not in clean:
            raise KeyError(
                f"trial {self.payload['trial_id']}: the sweep's metric {self.metric!r} is not among the "
                f"evaluation metrics {sorted(clean)}; fix 'metric.name' in {self.payload['sweep_file']}"
            )
        self.last_metrics = clean
        self._pending = (int(trainer.step), clean)

    def on_checkpoint(self, trainer: Trainer, path: Path) -> None:
        """Report checkpoint ``path`` with the held evaluation of the same step; without one, report it at once
        with the step alone (every trainer checkpoint reaches Tune: it is what a retry resumes from)."""
        self.last_checkpoint = str(path)
        if self._pending is not None and self._pending[0] != trainer.step:
            self.flush()
        self._pending = self._pending or (int(trainer.step), {})
        self.flush(str(path))

    def should_stop(self, trainer: Trainer) -> bool:
        return self.stop_requested

    # ----------------------------------------------------------------------------------- internals

    def flush(self, checkpoint: str | None = None) -> None:
        """Report the held evaluation, with ``checkpoint`` (the one written at its step) when given."""
        if self._pending is None:
            return
        (step, metrics), self._pending = self._pending, None
        self._report({**metrics, "step": float(step), "start_step": float(self.start_step)}, checkpoint)
        if checkpoint is not None:
            self.maybe_kill_self()

    def maybe_kill_self(self) -> None:
        """Fault injection for tests (``payload["fault"]``, ``{"marker": path, "wipe_out_dir": bool}``): SIGKILL
        this process after its first reported checkpoint, once (the marker file, outside ``out_dir``, records it);
        ``wipe_out_dir`` first deletes ``out_dir``, as if the node's disk were lost."""
        fault = self.payload.get("fault")
        if not fault or (marker := Path(fault["marker"])).exists():
            return
        atomic_write_text(marker, f"killed at {time.time()}\n")
        if fault.get("wipe_out_dir"):
            shutil.rmtree(self.out_dir, ignore_errors=True)
        os.kill(os.getpid(), signal.SIGKILL)


class RetryKeepsResultsJsonLogger(JsonLoggerCallback):
    """Tune's ``result.json`` writer, except that a trial restarting from a checkpoint keeps the driver's staging
    copy (always the newer one within a driver) instead of replacing it by the lagging copy in storage, which loses
    the results reported since the last copy; a driver without one (a restored experiment) fetches it from storage.
    See docs/sweeps.md, "No evaluation lost to a crash"."""

    def _restore_from_remote(self, file_name: str, trial: Any) -> None:
        if trial.local_path and (Path(trial.local_path) / file_name).is_file():
            return
        super()._restore_from_remote(file_name, trial)


class QueueReportHook(TuneReportHook):
    """The rank-0 hook inside a Ray Train worker: reports go through a Ray queue to the Tune trial."""

    def __init__(self, payload: Mapping[str, Any], queue: Any) -> None:
        super().__init__(payload, lambda metrics, ckpt: queue.put(("report", metrics, ckpt)))

    def maybe_kill_self(self) -> None:
        """No fault injection here: a data-parallel trial's fault kills the Tune trial's process (the relay)."""
