"""Hooks of the training loop: :class:`HookBase` (the declared interface, no-op defaults) and the hooks the
trainer ships — :class:`MetricsLog` (``metrics.jsonl``), :class:`ProgressBar` (tqdm), :class:`TrackingHook`
(MLflow). The Ray Tune reporting hook of a sweep's trials is :class:`orchestrate.tune_glue.TuneReportHook`.

Importing it loads no MLflow (the tracker imports it on its own thread, on first use).
"""

from acfnet.engine.hooks.base import HookBase
from acfnet.engine.hooks.metrics_log import MetricsLog
from acfnet.engine.hooks.progress import ProgressBar
from acfnet.engine.hooks.tracking import TrackingHook

__all__ = ["HookBase", "MetricsLog", "ProgressBar", "TrackingHook"]
