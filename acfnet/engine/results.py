"""What a training run leaves and hands back: the run folder's file names, :class:`TrainResult`, and
:class:`NonFiniteLossError` when the loss diverged.

They live outside :mod:`acfnet.engine.trainer` so that hooks (:mod:`acfnet.engine.hooks`) can name them without
importing the loop (or torch).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from acfnet.errors import AcfnetError

#: ``<out_dir>/checkpoints/``: ``step-XXXXXXXX.pt`` (the newest ``train.keep_last``) and ``best.pt``.
CHECKPOINT_DIR = "checkpoints"
BEST_CHECKPOINT = "best.pt"
#: ``<out_dir>/metrics.jsonl``: one JSON object per logged step and per evaluation (hooks.MetricsLog).
METRICS_LOG = "metrics.jsonl"
#: ``<out_dir>/config.yaml``: the resolved config of the run.
CONFIG_FILE = "config.yaml"


class NonFiniteLossError(AcfnetError, FloatingPointError):
    """Training produced a NaN / inf loss term or gradient; ``report`` says where (step, term, lr, history)."""

    def __init__(self, report: str, *, step: int, bad_terms: Mapping[str, float]) -> None:
        super().__init__(report)
        self.report = report
        self.step = step
        self.bad_terms = dict(bad_terms)


@dataclass
class TrainResult:
    """What :func:`acfnet.engine.train` (and :meth:`acfnet.engine.trainer.Trainer.run`) returns."""

    out_dir: Path
    last_checkpoint: Path | None
    best_checkpoint: Path | None
    final_metrics: dict[str, float]
    best_metric: float | None
    steps: int
    history: list[dict[str, float]] = field(default_factory=list)
    """Per-step records of this invocation: ``step``, ``epoch``, ``lr``, ``grad_norm``, ``samples_per_s`` and
    every loss term (``total``, ``level2/focal``, …)."""
    resumed_from: Path | None = None
    stopped_early: bool = False
