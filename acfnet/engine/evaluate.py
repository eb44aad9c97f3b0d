"""Evaluate a checkpoint on a dataset split: :func:`evaluate` (config + checkpoint → metrics, files, MLflow).

Also the model-loading helpers of the CLI: :func:`load_trained_model` (from the checkpoint alone, so ``predict``
needs no config file) and :func:`build_checkpoint_model` (under a config: ``evaluate``, ``kitti-submit``). Both
build the model the checkpoint records (``acfnet.models.record``), never another one that merely has tensors of
the same shapes.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Collection
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from acfnet.config import ExperimentConfig, flatten, from_dict
from acfnet.engine.build import build_eval_loader, evaluate_under
from acfnet.engine.checkpoint import extract_model_state, load_checkpoint, load_model_state
from acfnet.engine.results import CHECKPOINT_DIR
from acfnet.engine.runtime import resolve_device, setup_runtime
from acfnet.errors import CheckpointError
from acfnet.models.config import ModelConfig
from acfnet.models.record import RUNTIME_FIELDS, ResolvedModel, format_value, read_model_record, resolve_model
from acfnet.tracking import read_tracking_state


@dataclass
class LoadedModel:
    """A model ready for inference and what it was built from."""

    model: nn.Module
    config: ExperimentConfig | None
    model_config: Any
    device: torch.device
    step: int | None
    s: float
    eps: float


@dataclass
class CheckpointModel:
    """A checkpoint's model built under a config: ``model`` (eval mode, on the device), ``config`` (the given
    config with the model actually built: its ``model`` section and ``loss.s`` / ``loss.eps`` as resolved by
    :func:`acfnet.models.record.resolve_model`), the loaded ``payload`` and the ``resolution``."""

    model: nn.Module
    config: ExperimentConfig
    payload: dict[str, Any]
    resolution: ResolvedModel


def build_checkpoint_model(
    cfg: ExperimentConfig,
    checkpoint: str | os.PathLike[str],
    device: torch.device,
    *,
    overridden: Collection[str] = (),
    config_name: str | None = None,
) -> CheckpointModel:
    """The model of ``checkpoint``, built from the checkpoint's model record, with ``cfg``'s runtime options.

    A recorded option (``acfnet.models.record``) on which ``cfg`` disagrees raises ConfigError naming the keys,
    both values and the fix, unless its key is in ``overridden`` (the command line's keys): then ``cfg``'s
    value is used, with a warning. A checkpoint without a record is built from ``cfg`` (with a warning).
    Raises CheckpointError for a missing / truncated file or tensors that do not fit (naming them).
    """
    payload = load_checkpoint(checkpoint)
    resolution = resolve_model(
        read_model_record(payload, str(checkpoint)),
        cfg.model,
        s=cfg.loss.s,
        eps=cfg.loss.eps,
        overridden=overridden,
        checkpoint=str(checkpoint),
        config_name=config_name or (f"the config {cfg.name!r}" if cfg.name else "the config"),
    )
    model = _built_model(resolution.model_config, resolution.s, resolution.eps, payload, str(checkpoint), device)
    loss = dataclasses.replace(cfg.loss, s=resolution.s, eps=resolution.eps)
    built = dataclasses.replace(cfg, model=resolution.model_config, loss=loss)
    return CheckpointModel(model, built, payload, resolution)


def load_trained_model(checkpoint: str | os.PathLike[str], *, device: str = "auto") -> LoadedModel:
    """Build the model recorded in ``checkpoint`` itself (:func:`acfnet.models.record.read_model_record`: its
    ``model_options``, else its stored ``config`` or a converted file's ``model_config``) and load its weights;
    eval mode on ``device`` (``auto`` = CUDA if available). The runtime options (``channels_last``,
    ``inference_chunk_rows``…) come from the stored config when there is one."""
    resolved = torch.device(resolve_device(device))  # a bad name fails before the file is read
    path = Path(checkpoint)
    payload = load_checkpoint(path)
    cfg: ExperimentConfig | None = None
    if isinstance(payload.get("config"), dict):
        cfg = from_dict(ExperimentConfig, payload["config"], source=f"the config stored in {path}")
    record = read_model_record(payload, str(path))
    if record is None:
        from acfnet.models.dmb_import import dmb_hint

        raise CheckpointError(
            f"{path}: the checkpoint records no model ('model_options', 'config' or 'model_config'); use "
            f"`python -m acfnet evaluate CONFIG --checkpoint` with the config it was trained with.{dmb_hint(payload)}"
        )
    model_cfg = record.model_config
    if cfg is not None:
        model_cfg = dataclasses.replace(model_cfg, **{name: getattr(cfg.model, name) for name in RUNTIME_FIELDS})
    model_cfg.validate()
    model = _built_model(model_cfg, record.s, record.eps, payload, str(path), resolved)
    step = payload.get("step")
    return LoadedModel(model, cfg, model_cfg, resolved, int(step) if step is not None else None, record.s, record.eps)


def _built_model(model_cfg: ModelConfig, s: float, eps: float, payload: dict[str, Any], source: str,
                 device: torch.device) -> nn.Module:
    """``model_cfg``'s model with the checkpoint's weights (mismatching tensors named), prepared on ``device``,
    in eval mode."""
    from acfnet.models.stereo import build_model, prepare_model

    model = build_model(model_cfg, s=s, eps=eps)
    load_model_state(model, extract_model_state(payload, source), source)
    return prepare_model(model, device).eval()


def evaluate(
    cfg: ExperimentConfig,
    checkpoint: str | os.PathLike[str],
    out_dir: str | os.PathLike[str] | None = None,
    *,
    split: str | None = None,
    overridden: Collection[str] = (),
    config_name: str | None = None,
) -> dict[str, Any]:
    """Evaluate ``checkpoint``'s model on ``split`` (default ``eval.split``) of ``cfg.data``.

    The model is the one the checkpoint records, built under ``cfg`` by :func:`build_checkpoint_model`
    (``overridden``: the command line's dotted keys, :func:`acfnet.models.record.overridden_keys`;
    ``config_name`` names ``cfg`` in its errors).

    Writes ``metrics.json``, ``metrics.md`` and ``plots/`` (``eval.plots``) to ``out_dir`` (default
    ``<run>/eval/<split>-<checkpoint stem>``, where ``<run>`` is the run folder holding the checkpoint, else the
    config's ``out_dir``) and, with tracking enabled, records the metrics (``<split>/<metric>`` at the
    checkpoint's step), the config and the files in an MLflow run named ``<name>-eval`` of the training run's
    store (tag ``acfnet.train_run_id``). Returns the metrics of :func:`acfnet.evaluation.run.evaluate_model`
    (flat ``str → float`` plus the nested ``per_sample`` rows).
    """
    from acfnet.tracking import Tracker

    cfg.validate()
    split = split or cfg.eval.split
    ckpt = Path(checkpoint)
    runtime = setup_runtime(cfg.train)
    built = build_checkpoint_model(cfg, ckpt, runtime.device, overridden=overridden, config_name=config_name)
    model, cfg = built.model, built.config
    step = int(built.payload.get("step") or 0)
    # A checkpoint inside a run folder (<run>/checkpoints/x.pt) evaluates into that run folder and tracks to
    # the same MLflow store as its training; otherwise the config's out_dir is used.
    run_dir = ckpt.resolve().parent.parent if ckpt.resolve().parent.name == CHECKPOINT_DIR else cfg.resolved_out_dir()
    out = Path(out_dir) if out_dir is not None else run_dir / "eval" / f"{split}-{ckpt.stem}"
    metrics = evaluate_under(cfg, model, build_eval_loader(cfg, split), runtime.device, out, plots=cfg.eval.plots)
    if cfg.tracking.enabled and runtime.is_main:
        tracker = Tracker(
            cfg.tracking,
            out_dir=out,
            run_name=f"{cfg.name}-eval",
            resume=False,
            uri_base=run_dir,
        )
        tags = {"acfnet.kind": "evaluation", "acfnet.checkpoint_step": str(step)}
        train_run = read_tracking_state(run_dir).get("run_id")
        if isinstance(train_run, str) and train_run:
            tags["acfnet.train_run_id"] = train_run
        if built.resolution.overridden:  # recorded options the command line replaced (key=value used)
            tags["acfnet.model_overrides"] = " ".join(
                f"{key}={format_value(value)}" for key, _, value in built.resolution.overridden
            )
        tracker.start({**flatten(cfg), "eval.checkpoint": str(ckpt.resolve()), "eval.split_used": split}, tags=tags)
        scalars = {f"{split}/{k}": v for k, v in metrics.items() if isinstance(v, (int, float))}
        tracker.log_metrics(scalars, step)
        for name in ("metrics.json", "metrics.md", "plots"):
            tracker.log_artifact(out / name, None if name != "plots" else "plots")
        tracker.close("FINISHED")
    return metrics
