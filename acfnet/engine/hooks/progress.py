"""A tqdm progress bar of the optimizer steps (``train.progress``), with the loss and a smoothed throughput, and a
line per validation above it (``tqdm.write``, so the bar is redrawn below)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from acfnet.engine.hooks.base import HookBase
from acfnet.engine.results import TrainResult

if TYPE_CHECKING:
    from acfnet.engine.trainer import Trainer


def metrics_line(metrics: Mapping[str, float]) -> str:
    """``EPE 1.234 px, bad-1 12.3 %, bad-3 4.5 %, D1 4.4 %``: the headline validation metrics that are present
    (EPE in pixels; bad-k and D1 are fractions of the valid pixels, shown in percent)."""
    parts = [f"EPE {metrics['epe']:.3f} px"] if "epe" in metrics else []
    parts += [f"{label} {100 * metrics[key]:.1f} %" for key, label in (("bad1", "bad-1"), ("bad3", "bad-3"),
                                                                       ("d1", "D1")) if key in metrics]
    return ", ".join(parts)


class ProgressBar(HookBase):
    """One bar from the start (or resumed) step to ``trainer.total_steps``; samples/s is an exponential moving
    average ``speed ← 0.9·speed + 0.1·rate`` of the per-step rate."""

    def __init__(self) -> None:
        self.bar: Any = None
        self.speed: float | None = None

    def before_train(self, trainer: Trainer) -> None:
        from tqdm.auto import tqdm

        self.bar = tqdm(total=trainer.total_steps, initial=trainer.step, unit="step", dynamic_ncols=True,
                        desc=trainer.cfg.name)

    def after_step(self, trainer: Trainer, step: int, terms: Mapping[str, float]) -> None:
        if self.bar is None:
            return
        rate = terms["samples_per_s"]
        self.speed = rate if self.speed is None else 0.9 * self.speed + 0.1 * rate
        self.bar.update(1)
        self.bar.set_postfix(loss=f"{terms.get('total', float('nan')):.4g}", samples_s=f"{self.speed:.2f}")
        if step >= trainer.total_steps:
            self._close()

    def after_eval(self, trainer: Trainer, metrics: Mapping[str, float]) -> None:
        from tqdm.auto import tqdm

        best = "" if trainer.best_value is None else \
            f" (best {trainer.tcfg.best_metric} {trainer.best_value:.4g} at step {trainer.best_step})"
        tqdm.write(f"step {trainer.step}/{trainer.total_steps} validation: {metrics_line(metrics)}{best}")

    def after_train(self, trainer: Trainer, result: TrainResult) -> None:
        self._close()

    def on_failure(self, trainer: Trainer, error: BaseException) -> None:
        self._close()

    def _close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None
