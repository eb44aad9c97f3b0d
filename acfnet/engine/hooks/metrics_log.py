"""``<out_dir>/metrics.jsonl``: the run's own record of every logged step and every evaluation.

One JSON object a line: ``{"kind": "train", "step": k, "epoch": …, "lr": …, "grad_norm": …, "samples_per_s": …,
<loss terms>}`` every ``train.log_every`` steps and at the last step, ``{"kind": "eval", "step": k, <metrics>}``
after each evaluation. After a resume at step k the log is rewritten first so that each step appears once.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from acfnet.atomic import atomic_write_text
from acfnet.engine.hooks.base import HookBase
from acfnet.engine.results import METRICS_LOG

if TYPE_CHECKING:
    from acfnet.engine.trainer import Trainer


def is_logged_step(trainer: Trainer, step: int) -> bool:
    """Whether ``step`` is one the run logs: every ``train.log_every`` steps, and the last step."""
    return step % trainer.tcfg.log_every == 0 or step == trainer.total_steps


class MetricsLog(HookBase):
    """Appends train and eval records to ``<out_dir>/metrics.jsonl`` (see the module docstring)."""

    def before_train(self, trainer: Trainer) -> None:
        """After a resume at step k (0: a start): rewrite the log (atomically) without the records that will
        be written again — steps after k, and at k the final evaluation's if the run is already complete
        (it runs again) — and without a torn last line of a killed write. Each step then appears once."""
        log = trainer.out_dir / METRICS_LOG
        if not log.is_file():
            return
        final_eval_again = trainer.step >= trainer.total_steps
        kept = []
        for line in log.read_text(encoding="utf-8").splitlines():
            try:
                record = json.loads(line)
                step = int(record.get("step", 0))
            except (ValueError, AttributeError, TypeError):
                continue
            if step > trainer.step or (final_eval_again and step == trainer.step and record.get("kind") == "eval"):
                continue
            kept.append(line)
        atomic_write_text(log, "".join(f"{line}\n" for line in kept))

    def after_step(self, trainer: Trainer, step: int, terms: Mapping[str, float]) -> None:
        if is_logged_step(trainer, step):
            self._append(trainer, {"kind": "train", "step": step, **terms})

    def after_eval(self, trainer: Trainer, metrics: Mapping[str, float]) -> None:
        self._append(trainer, {"kind": "eval", "step": trainer.step, **metrics})

    @staticmethod
    def _append(trainer: Trainer, record: Mapping[str, Any]) -> None:
        with (trainer.out_dir / METRICS_LOG).open("a", encoding="utf-8") as handle:
            handle.write(json.dumps(record) + "\n")
