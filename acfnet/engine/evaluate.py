"""Evaluate a checkpoint on a dataset split: :func:`evaluate` (config + checkpoint → metrics, files, MLflow).

Also the model-loading helpers shared by the CLI (``predict``, ``kitti-submit``): :func:`load_trained_model`
builds the model of a checkpoint's own config (so ``predict`` needs no config file) and
:func:`model_from_checkpoint` loads a checkpoint into a given config's model, naming the mismatching tensors
when the checkpoint belongs to another architecture.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from acfnet.config import ExperimentConfig, config_from_dict, flatten, from_dict
from acfnet.engine.checkpoint import extract_model_state, load_checkpoint, load_model_state
from acfnet.engine.trainer import CHECKPOINT_DIR, build_eval_loader, default_benchmark, setup_runtime
from acfnet.errors import CheckpointError, ConfigError
from acfnet.tracking import TRACKING_STATE_FILE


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


def model_from_checkpoint(cfg: ExperimentConfig, checkpoint: str | os.PathLike[str], device: torch.device) -> nn.Module:
    """``cfg``'s model with the weights of ``checkpoint``, in eval mode on ``device``.

    Raises CheckpointError for a missing / truncated file or a checkpoint of another architecture (naming the
    missing, unexpected and shape-mismatched tensors).
    """
    from acfnet.models.stereo import build_model, prepare_model

    payload = load_checkpoint(checkpoint)
    model = build_model(cfg.model, s=cfg.loss.s, eps=cfg.loss.eps)
    load_model_state(model, extract_model_state(payload, str(checkpoint)), str(checkpoint))
    model = prepare_model(model, device)
    model.eval()
    return model


def load_trained_model(
    checkpoint: str | os.PathLike[str], *, device: str = "auto", overrides: dict[str, Any] | None = None
) -> LoadedModel:
    """Build the model described by ``checkpoint`` itself (its stored ``config``, or ``model_config`` for a
    converted PSMNet file) and load its weights; eval mode on ``device`` (``auto`` = CUDA if available)."""
    from acfnet.models.config import ModelConfig
    from acfnet.models.stereo import build_model, prepare_model

    path = Path(checkpoint)
    payload = load_checkpoint(path)
    cfg: ExperimentConfig | None = None
    if isinstance(payload.get("config"), dict):
        cfg = config_from_dict(payload["config"], source=f"the config stored in {path}")
        model_cfg, s, eps = cfg.model, cfg.loss.s, cfg.loss.eps
    elif isinstance(payload.get("model_config"), dict):
        model_cfg = from_dict(ModelConfig, payload["model_config"], source=f"the model_config stored in {path}")
        s, eps = 1.0, 1.0
    else:
        raise CheckpointError(
            f"{path}: the checkpoint stores no config ('config' or 'model_config'); use "
            "`python -m acfnet evaluate CONFIG --checkpoint` with the config it was trained with"
        )
    for key, value in (overrides or {}).items():
        setattr(model_cfg, key, value)
    model_cfg.validate()
    model = build_model(model_cfg, s=s, eps=eps)
    load_model_state(model, extract_model_state(payload, str(path)), str(path))
    resolved = _resolve_device(device)
    model = prepare_model(model, resolved)
    model.eval()
    step = payload.get("step")
    return LoadedModel(model, cfg, model_cfg, resolved, int(step) if step is not None else None, s, eps)


def _recorded_run_id(run_dir: Path) -> str | None:
    """The MLflow run id that training recorded in ``<run_dir>/tracking.json``, if any."""
    try:
        run_id = json.loads((run_dir / TRACKING_STATE_FILE).read_text(encoding="utf-8")).get("run_id")
    except (OSError, ValueError, AttributeError):
        return None
    return run_id if isinstance(run_id, str) else None


def _resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError("device", f"{name!r} requested but CUDA is not available; use cpu")
    return torch.device(name)


def evaluate(
    cfg: ExperimentConfig,
    checkpoint: str | os.PathLike[str],
    out_dir: str | os.PathLike[str] | None = None,
    *,
    split: str | None = None,
    track: bool = True,
) -> dict[str, Any]:
    """Evaluate ``checkpoint`` with ``cfg``'s model on ``split`` (default ``eval.split``) of ``cfg.data``.

    Writes ``metrics.json``, ``metrics.md`` and ``plots/`` (``eval.plots``) to ``out_dir`` (default
    ``<run>/eval/<split>-<checkpoint stem>``, where ``<run>`` is the run folder holding the checkpoint, else the
    config's ``out_dir``) and, with tracking enabled, records the metrics (``<split>/<metric>`` at the
    checkpoint's step), the config and the files in an MLflow run named ``<name>-eval`` of the training run's
    store (tag ``acfnet.train_run_id``). Returns the metrics of :func:`acfnet.evaluation.run.evaluate_model`
    (flat ``str → float`` plus the nested ``per_sample`` rows).
    """
    from acfnet.evaluation.run import evaluate_model
    from acfnet.tracking import Tracker

    cfg.validate()
    split = split or cfg.eval.split
    ckpt = Path(checkpoint)
    if not ckpt.is_file():
        raise CheckpointError(f"{ckpt}: checkpoint not found")
    runtime = setup_runtime(cfg.train)
    model = model_from_checkpoint(cfg, ckpt, runtime.device)
    step = int(load_checkpoint(ckpt).get("step") or 0)
    # A checkpoint inside a run folder (<run>/checkpoints/x.pt) evaluates into that run folder and tracks to
    # the same MLflow store as its training; otherwise the config's out_dir is used.
    run_dir = ckpt.resolve().parent.parent if ckpt.resolve().parent.name == CHECKPOINT_DIR else cfg.resolved_out_dir()
    out = Path(out_dir) if out_dir is not None else run_dir / "eval" / f"{split}-{ckpt.stem}"
    loader = build_eval_loader(cfg, split)
    metrics = evaluate_model(
        model,
        loader,
        benchmark=default_benchmark(cfg),
        max_disp=cfg.model.max_disp,
        device=runtime.device,
        precision=cfg.train.precision,
        out_dir=out,
        plots=cfg.eval.plots,
    )
    if track and cfg.tracking.enabled and runtime.is_main:
        tracker = Tracker(
            cfg.tracking,
            out_dir=out,
            run_name=f"{cfg.name}-eval",
            resume=False,
            uri_base=run_dir,
        )
        tags = {"acfnet.kind": "evaluation", "acfnet.checkpoint_step": str(step)}
        train_run = _recorded_run_id(run_dir)
        if train_run:
            tags["acfnet.train_run_id"] = train_run
        tracker.start({**flatten(cfg), "eval.checkpoint": str(ckpt.resolve()), "eval.split_used": split}, tags=tags)
        scalars = {f"{split}/{k}": v for k, v in metrics.items() if isinstance(v, (int, float))}
        tracker.log_metrics(scalars, step)
        for name in ("metrics.json", "metrics.md", "plots"):
            tracker.log_artifact(out / name, None if name != "plots" else "plots")
        tracker.close("FINISHED")
    return metrics
