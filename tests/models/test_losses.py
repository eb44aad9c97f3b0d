"""AcfLoss equals the NumPy oracle (acfnet.reference, float64) on the model's own outputs; LossConfig checks."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from acfnet.errors import ConfigError
from acfnet.models.stereo import build_model
from acfnet.objective import AcfLoss, LossConfig
from acfnet.reference import losses as oracle

from .helpers import BACKBONES, VARIANTS, stereo_pair, tiny_config


def _oracle_total(outputs: list[dict[str, torch.Tensor]], gt: torch.Tensor, variant: str, weights: tuple,
                  cfg: LossConfig) -> tuple[float, list[dict[str, float]]]:
    total, per_level = 0.0, []
    for weight, out in zip(weights, outputs):
        logit = out.get("confidence_logit")
        terms = oracle.output_loss(
            out["cost"].detach().double().numpy(), gt.double().numpy(), variant=variant, alpha=cfg.alpha,
            sigma=cfg.sigma, s=cfg.s, eps=cfg.eps, lambda_reg=cfg.lambda_reg, lambda_conf=cfg.lambda_conf,
            confidence_logit=None if logit is None else logit.detach().double().numpy(),
        )  # the disparity is the soft argmin of the cost, in float64 (the objective computes it from the cost)
        per_level.append(terms)
        total += weight * terms["total"]
    return total, per_level


@pytest.mark.parametrize("backbone", BACKBONES)
@pytest.mark.parametrize("variant", VARIANTS)
def test_loss_equals_the_oracle_on_model_outputs(backbone: str, variant: str) -> None:
    cfg = tiny_config(backbone=backbone, variant=variant)
    loss_cfg = LossConfig(sigma=1.3, s=0.8, eps=1.1, alpha=2.0, lambda_conf=4.0, lambda_reg=0.3)
    model = build_model(cfg)
    left, right, gt = stereo_pair()
    outputs = model(left, right)
    # the torch loss on float64 copies of the outputs, against the float64 oracle
    outputs64 = [{k: v.detach().double() for k, v in out.items()} for out in outputs]
    total, terms = AcfLoss(loss_cfg, cfg)(outputs64, gt.double())
    weights = (0.5, 0.7, 1.0) if backbone == "psmnet" else (1.0,)
    expected, per_level = _oracle_total(outputs, gt, variant, weights, loss_cfg)
    np.testing.assert_allclose(float(total), expected, rtol=1e-9)
    for level, level_terms in enumerate(per_level):
        for key, value in level_terms.items():
            np.testing.assert_allclose(float(terms[f"level{level}/{key}"]), value, rtol=1e-9, err_msg=key)
    # and the float32 loss on the float32 outputs is within float32 accuracy
    total32, _ = AcfLoss(loss_cfg, cfg)(outputs, gt)
    np.testing.assert_allclose(float(total32.detach()), expected, rtol=2e-5)
    expected_keys = {"reg", "total"} | ({"focal"} if variant != "baseline" else set()) | (
        {"conf"} if variant == "adaptive" else set())
    assert {k.split("/")[1] for k in terms if "/" in k} == expected_keys
    assert all(not v.requires_grad for v in terms.values())


def test_the_loss_reads_the_outputs_and_never_writes_them() -> None:
    """The objective computes the soft argmin it needs itself: an output without "disp" stays without one, and
    a given dict is left exactly as it was (the old loss stored its disparity in output["disp"])."""
    cfg = tiny_config(variant="adaptive")
    model = build_model(cfg)
    left, right, gt = stereo_pair()
    outputs = [{k: v for k, v in out.items() if k != "disp"} for out in model(left, right)]
    before = [dict(out) for out in outputs]
    AcfLoss(LossConfig(), cfg)(outputs, gt)
    assert [set(out) for out in outputs] == [set(out) for out in before]
    assert all(out[k] is before[i][k] for i, out in enumerate(outputs) for k in out)


def test_single_output_is_scored_as_the_last_level() -> None:
    cfg = tiny_config(variant="uniform")
    model = build_model(cfg)
    left, right, gt = stereo_pair()
    outputs = model(left, right)
    loss = AcfLoss(LossConfig(), cfg)
    total, terms = loss(outputs[-1:], gt)
    assert set(terms) == {"level2/focal", "level2/reg", "level2/total", "total"}
    torch.testing.assert_close(total, 1.0 * terms["level2/total"])
    with pytest.raises(ValueError, match="2 outputs"):
        loss(outputs[:2], gt)


@pytest.mark.parametrize(("field", "value", "needle", "key"), [
    ("sigma", 0.0, "σ must be > 0", "loss.sigma"),
    ("eps", -1.0, "ε must be > 0", "loss.eps"),
    ("s", -0.5, "s must be >= 0", "loss.s"),
    ("alpha", -1.0, "α must be >= 0", "loss.alpha"),
    ("lambda_conf", -1.0, ">= 0", "loss.lambda_conf"),
    ("lambda_reg", float("nan"), ">= 0", "loss.lambda_reg"),
    ("lambda_reg", float("inf"), "< inf", "loss.lambda_reg"),
    ("level_weights", (), "one weight per output", "loss.level_weights"),
    ("level_weights", (0.5, -1.0, 1.0), ">= 0", "loss.level_weights[1]"),
])
def test_bad_loss_config(field: str, value: object, needle: str, key: str) -> None:
    with pytest.raises(ConfigError, match=needle) as info:
        LossConfig(**{field: value}).validate()
    assert info.value.key == key


def test_focal_overflow_is_refused_at_configuration_time() -> None:
    with pytest.raises(ConfigError, match="overflows") as info:
        LossConfig(sigma=0.05, alpha=20.0).validate()
    assert info.value.key == "loss.sigma"


def test_level_weights_must_match_the_outputs() -> None:
    with pytest.raises(ConfigError, match="3 outputs") as info:
        AcfLoss(LossConfig(level_weights=(1.0, 1.0)), tiny_config())
    assert info.value.key == "loss.level_weights"
    # GC-Net has one output: weight 1 whatever level_weights says
    assert AcfLoss(LossConfig(), tiny_config(backbone="gcnet")).weights == (1.0,)
