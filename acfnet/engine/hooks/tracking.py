"""MLflow tracking of a training run as a hook: params and tags at the start, train / val metrics as they come,
artifacts (config, metrics log, final evaluation, last checkpoint) and the run status at the end. The params
are the flattened config less its bookkeeping (:func:`split_bookkeeping`).

The :class:`acfnet.tracking.Tracker` it drives is never fatal (its calls run on a background thread and turn
into one warning on failure), so this hook never stops training.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

from acfnet.config import flatten
from acfnet.engine.hooks.base import HookBase
from acfnet.engine.hooks.metrics_log import is_logged_step
from acfnet.engine.results import CONFIG_FILE, METRICS_LOG, NonFiniteLossError, TrainResult
from acfnet.tracking import Tracker

if TYPE_CHECKING:
    from acfnet.engine.trainer import Trainer


#: Config keys that say where a run lives and which MLflow run it is (a path, run ids and names), not what it
#: trains: they differ from run to run, so as params they would be all MLflow's compare view shows; as tags,
#: runs of one sweep differ in their params only where their configs differ.
BOOKKEEPING_KEYS = re.compile(r"out_dir|tracking\..*")


def split_bookkeeping(flat: Mapping[str, str]) -> tuple[dict[str, str], dict[str, str]]:
    """``(params, tags)`` of a flattened config: :data:`BOOKKEEPING_KEYS` become tags ``acfnet.config.<key>``
    (``acfnet.config.tracking.run_id``), everything else stays a param."""
    params = {key: value for key, value in flat.items() if not BOOKKEEPING_KEYS.fullmatch(key)}
    tags = {f"acfnet.config.{key}": str(value) for key, value in flat.items() if BOOKKEEPING_KEYS.fullmatch(key)}
    return params, tags


class TrackingHook(HookBase):
    """Records the run in MLflow through ``tracker`` (which this hook starts and closes)."""

    def __init__(self, tracker: Tracker) -> None:
        self.tracker = tracker

    def before_train(self, trainer: Trainer) -> None:
        params, bookkeeping = split_bookkeeping(flatten(trainer.cfg))
        self.tracker.start(
            params,
            tags={**bookkeeping, "acfnet.out_dir": str(trainer.out_dir.resolve()),
                  "acfnet.world_size": str(trainer.runtime.world_size)},
        )

    def after_step(self, trainer: Trainer, step: int, terms: Mapping[str, float]) -> None:
        if is_logged_step(trainer, step):
            self.tracker.log_metrics({f"train/{k}": v for k, v in terms.items()}, step)

    def after_eval(self, trainer: Trainer, metrics: Mapping[str, float]) -> None:
        self.tracker.log_metrics({f"val/{k}": v for k, v in metrics.items()}, trainer.step)

    def on_checkpoint(self, trainer: Trainer, path: Path) -> None:
        # A checkpoint is what a retry resumes from, so MLflow must hold everything logged before it: a process
        # killed right after handing the checkpoint on (to Tune) would otherwise lose the metrics still queued,
        # and the retry, starting after them, would never log them again. The wait is bounded by the tracker's
        # flush_timeout_s: a server that does not answer delays the checkpoint's report, it never fails the run.
        self.tracker.flush()

    def after_train(self, trainer: Trainer, result: TrainResult) -> None:
        for name in (CONFIG_FILE, METRICS_LOG):
            self.tracker.log_artifact(trainer.out_dir / name)
        eval_dir = trainer.out_dir / "eval" / "final"
        if eval_dir.is_dir():
            self.tracker.log_artifact(eval_dir, "eval")
        if trainer.cfg.tracking.log_checkpoint and result.last_checkpoint is not None:
            self.tracker.log_artifact(result.last_checkpoint, "checkpoints")
        self.tracker.close("KILLED" if result.stopped_early else "FINISHED")

    def on_failure(self, trainer: Trainer, error: BaseException) -> None:
        if isinstance(error, NonFiniteLossError):
            self.tracker.set_tags({"acfnet.failure": error.report[:5000]})
        self.tracker.close("KILLED" if isinstance(error, KeyboardInterrupt) else "FAILED")
