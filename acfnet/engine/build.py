"""From a config to a training: :func:`train` builds the model, loss, data, evaluator and hooks of an
:class:`acfnet.config.ExperimentConfig` and runs the :class:`acfnet.engine.trainer.Trainer`."""

from __future__ import annotations

import functools
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn

from acfnet.config import ExperimentConfig
from acfnet.engine.hooks import HookBase, TrackingHook
from acfnet.engine.init_weights import load_initial_weights
from acfnet.engine.results import TrainResult
from acfnet.engine.runtime import seed_everything, setup_runtime
from acfnet.engine.trainer import EvaluateFn, Trainer

#: data.dataset → the benchmark protocol used when eval.benchmark is null.
DATASET_BENCHMARKS = {"motorcycle": "middlebury"}


def default_benchmark(cfg: ExperimentConfig) -> str:
    """``eval.benchmark``, else the dataset's (:data:`DATASET_BENCHMARKS`, else the dataset name)."""
    return cfg.eval.benchmark or DATASET_BENCHMARKS.get(cfg.data.dataset, cfg.data.dataset)


def evaluate_under(cfg: ExperimentConfig, model: nn.Module, loader: Any, device: torch.device, out_dir: Path,
                   *, plots: bool) -> dict[str, Any]:
    """:func:`acfnet.evaluation.run.evaluate_model` with ``cfg``'s benchmark, ``max_disp`` and precision."""
    from acfnet.evaluation.run import evaluate_model

    return evaluate_model(model, loader, benchmark=default_benchmark(cfg), max_disp=cfg.model.max_disp,
                          device=device, precision=cfg.train.precision, out_dir=out_dir, plots=plots)


def make_evaluator(cfg: ExperimentConfig, device: torch.device) -> EvaluateFn:
    """``evaluate_fn`` for :class:`Trainer`: ``evaluate_model`` on ``eval.split`` (built on first use; plots
    only at the final evaluation)."""
    loader = functools.cache(lambda: build_eval_loader(cfg))

    def run(model: nn.Module, step: int, out_dir: Path, final: bool) -> Mapping[str, Any]:
        return evaluate_under(cfg, model, loader(), device, out_dir, plots=cfg.eval.plots and final)

    return run


def build_eval_loader(cfg: ExperimentConfig, split: str | None = None) -> Any:
    """The evaluation DataLoader of ``split`` (default ``eval.split``), limited to ``eval.max_samples``."""
    from torch.utils.data import Subset

    from acfnet.data import build_dataset, make_loader

    dataset = build_dataset(cfg.data, split or cfg.eval.split, max_disp=cfg.model.max_disp)
    if cfg.eval.max_samples is not None and cfg.eval.max_samples < len(dataset):
        dataset = Subset(dataset, range(cfg.eval.max_samples))
    return make_loader(
        dataset,
        batch_size=cfg.eval.batch_size,
        shuffle=False,
        num_workers=cfg.data.num_workers,
        seed=cfg.train.seed,
    )


def train(
    cfg: ExperimentConfig,
    out_dir: str | os.PathLike[str] | None = None,
    *,
    resume: bool = True,
    hooks: Sequence[HookBase] = (),
) -> TrainResult:
    """Train ``cfg`` into ``out_dir`` (default ``cfg.out_dir``); resume from its latest valid checkpoint.

    ``hooks`` (:class:`acfnet.engine.hooks.HookBase`) watch the loop on rank 0, after MLflow tracking (when
    ``tracking.enabled``; it flushes at each checkpoint before the others hear of it) and before the metrics
    log and the progress bar. Returns a
    :class:`TrainResult`. Raises ConfigError before any work for an unusable setting, CheckpointError for a
    bad ``init_checkpoint`` / resume checkpoint and NonFiniteLossError (with a report) if the loss diverges.
    """
    from acfnet.data import NamedErrorDataset, build_dataset, collate
    from acfnet.models.stereo import build_model, prepare_model
    from acfnet.objective import AcfLoss
    from acfnet.tracking import Tracker

    cfg.validate()
    runtime = setup_runtime(cfg.train)
    out = Path(out_dir) if out_dir is not None else cfg.resolved_out_dir()
    seed_everything(cfg.train.seed)
    model = build_model(cfg.model, s=cfg.loss.s, eps=cfg.loss.eps)
    if cfg.train.init_checkpoint:
        load_initial_weights(model, cfg.train.init_checkpoint, strict=cfg.train.init_strict)
    model = prepare_model(model, runtime.device)  # channels_last, compile, cudnn.benchmark
    if cfg.train.deterministic:  # over model.cudnn_benchmark
        torch.backends.cudnn.benchmark = False
    loss_fn = AcfLoss(cfg.loss, cfg.model)
    train_dataset = NamedErrorDataset(build_dataset(cfg.data, "train", max_disp=cfg.model.max_disp))
    all_hooks = list(hooks)
    if runtime.is_main and cfg.tracking.enabled:  # first: it flushes MLflow before others hear of a checkpoint
        all_hooks.insert(0, TrackingHook(Tracker(cfg.tracking, out_dir=out, run_name=cfg.name, resume=resume)))
    return Trainer(
        cfg,
        model=model,
        loss_fn=loss_fn,
        train_dataset=train_dataset,
        out_dir=out,
        collate_fn=collate,
        evaluate_fn=make_evaluator(cfg, runtime.device),
        hooks=all_hooks,
        runtime=runtime,
        num_workers=cfg.data.num_workers,
    ).run(resume=resume)
