"""End-to-end training of tiny real models (acfnet.models + acfnet.data.synthetic + acfnet.evaluation) through
``acfnet.engine.train`` — the same code path as the paper configs, at 32×64 with D = 16."""

from __future__ import annotations

import pytest

from acfnet.config import load_config
from acfnet.engine.build import build_eval_loader, train
from acfnet.engine.runtime import seed_everything
from acfnet.evaluation.run import evaluate_model
from acfnet.models.stereo import build_model

TINY = [
    "model.max_disp=16",
    "model.spp_pools=[8,4,2,1]",
    "data.crop=[32,64]",
    "data.synthetic.height=32",
    "data.synthetic.width=64",
    "data.synthetic.num_val=16",
    "tracking.enabled=false",
    "train.batch_size=2",
    "train.progress=false",
    "train.checkpoint_every=0",
    "eval.plots=false",
]


def _start_epe(cfg) -> float:
    """Validation EPE of the initial weights: train() seeds with train.seed before building the model."""
    seed_everything(cfg.train.seed)
    model = build_model(cfg.model, s=cfg.loss.s, eps=cfg.loss.eps)
    metrics = evaluate_model(
        model, build_eval_loader(cfg), benchmark="synthetic", max_disp=cfg.model.max_disp, device="cpu", plots=False
    )
    return metrics["epe"]


@pytest.mark.parametrize("name", ["synthetic_acfnet_adaptive", "synthetic_psmnet", "synthetic_gcnet_acf"])
def test_tiny_models_train_through_one_code_path(tmp_path, name):
    cfg = load_config(name, [*TINY, "train.max_steps=60", "train.eval_every=0"])
    start = _start_epe(cfg)
    result = train(cfg, tmp_path, resume=False)
    assert result.steps == 60 and result.last_checkpoint.is_file()
    assert result.final_metrics["epe"] < 0.8 * start, (start, result.final_metrics["epe"])
    first, last = result.history[0], result.history[-1]
    assert {"total", "lr", "grad_norm", "samples_per_s"} <= set(first)
    if name == "synthetic_acfnet_adaptive":  # the three hourglass outputs and all three loss terms
        assert {f"level{i}/{t}" for i in range(3) for t in ("focal", "reg", "conf")} <= set(first)
    assert last["total"] < first["total"]


@pytest.mark.slow
def test_tiny_acfnet_adaptive_halves_the_validation_epe(tmp_path):
    cfg = load_config(
        "synthetic_acfnet_adaptive", [*TINY, "train.max_steps=300", "train.batch_size=4", "train.eval_every=100"]
    )
    start = _start_epe(cfg)
    result = train(cfg, tmp_path, resume=False)
    assert result.final_metrics["epe"] < 0.5 * start, (start, result.final_metrics["epe"])
    assert result.best_checkpoint is not None and result.best_metric <= result.final_metrics["epe"]
