"""The interface between the training loop and everything that watches it.

A hook subclasses :class:`HookBase` and overrides the events it cares about; every method has a no-op default,
so the loop calls each event on every hook without asking whether it is there. The loop (rank 0 only; other
ranks have no hooks) calls, in this order::

    before_train(trainer)                      after out_dir is prepared and a resume restored its state
    per optimizer step:
        after_step(trainer, step, terms)       terms: epoch, lr, grad_norm, samples_per_s, every loss term
        after_eval(trainer, metrics)           after a periodic evaluation (trainer.step is its step)
        should_stop(trainer) -> bool           any True (on any rank) ends the run cleanly, with a checkpoint
        on_checkpoint(trainer, path)           after each step checkpoint is written (trainer.step)
    after_eval(trainer, metrics)               the final evaluation (not after a stop)
    on_checkpoint(trainer, path)               the final checkpoint (unless that step already had one)
    after_train(trainer, result)               the run completed or stopped: result is its TrainResult
    on_failure(trainer, error)                 instead of after_train when the loop raised; error propagates

Hooks run in the order given. An exception from a hook ends the run like one from the loop (a hook that must
never stop training, such as MLflow tracking, catches its own errors).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from acfnet.engine.results import TrainResult
    from acfnet.engine.trainer import Trainer


class HookBase:
    """A no-op observer of the training loop; subclasses override the events they need (see the module)."""

    def before_train(self, trainer: Trainer) -> None:
        """The loop is about to start at ``trainer.step`` (0, or the resumed step)."""

    def after_step(self, trainer: Trainer, step: int, terms: Mapping[str, float]) -> None:
        """Optimizer step ``step`` (1-based) is done; ``terms`` are its float loss terms and ``epoch``, ``lr``,
        ``grad_norm``, ``samples_per_s``."""

    def after_eval(self, trainer: Trainer, metrics: Mapping[str, float]) -> None:
        """An evaluation at ``trainer.step`` returned the scalar ``metrics`` (best.pt is already updated)."""

    def on_checkpoint(self, trainer: Trainer, path: Path) -> None:
        """The step checkpoint ``path`` of ``trainer.step`` was written (and older ones pruned)."""

    def should_stop(self, trainer: Trainer) -> bool:
        """Asked after every step: True ends training cleanly (a checkpoint is written first)."""
        return False

    def after_train(self, trainer: Trainer, result: TrainResult) -> None:
        """Training ended without an error (``result.stopped_early`` if a hook asked to stop)."""

    def on_failure(self, trainer: Trainer, error: BaseException) -> None:
        """Training raised ``error`` (a NonFiniteLossError, a KeyboardInterrupt, …); it propagates afterwards."""
