"""Metrics (oracle vs torch, hand-computed cases) and the loss hyper-parameter validation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from acfnet import functional as AF
from acfnet import reference as R
from acfnet.errors import ConfigError


def test_metrics_hand_computed() -> None:
    gt = np.array([[[10.0, 100.0, 20.0, np.nan, 50.0]]])
    pred = np.array([[[13.0, 104.0, 23.5, 0.0, 52.0]]])
    mask = np.ones_like(gt, dtype=bool)
    # errors on finite gt: 3 (not > 3: strict), 4, 3.5, 2
    assert R.epe(pred, gt, mask) == pytest.approx((3 + 4 + 3.5 + 2) / 4)
    assert R.bad_pixel_rate(pred, gt, mask, 3.0) == pytest.approx(2 / 4)
    assert R.bad_pixel_rate(pred, gt, mask, 2.0) == pytest.approx(3 / 4)  # 2 is not > 2
    # D1: |e| > 3 and |e| > 5% of gt: 4 > 3 but 4 < 5 (5% of 100) -> not D1; 3.5 > 3 and > 1 -> D1
    assert R.d1_rate(pred, gt, mask) == pytest.approx(1 / 4)
    assert math.isnan(R.epe(pred, gt, np.zeros_like(mask)))
    for fn, args in ((AF.epe, ()), (AF.bad_pixel_rate, (3.0,)), (AF.d1_rate, ())):
        ref = getattr(R, fn.__name__)(pred, gt, mask, *args)
        assert fn(torch.from_numpy(pred), torch.from_numpy(gt), torch.from_numpy(mask), *args).item() == (
            pytest.approx(ref)
        )


def test_metrics_random_against_oracle() -> None:
    rng = np.random.default_rng(0)
    gt = rng.uniform(0, 100, size=(2, 8, 9))
    pred = gt + rng.normal(scale=4.0, size=gt.shape)
    mask = rng.uniform(size=gt.shape) > 0.3
    t = [torch.from_numpy(x) for x in (pred, gt, mask)]
    assert AF.epe(*t).item() == pytest.approx(R.epe(pred, gt, mask), rel=1e-12)
    for tau in (1, 2, 3, 4, 5):
        assert AF.bad_pixel_rate(*t, tau).item() == pytest.approx(R.bad_pixel_rate(pred, gt, mask, tau))
    assert AF.d1_rate(*t).item() == pytest.approx(R.d1_rate(pred, gt, mask))


@pytest.mark.parametrize(
    ("kwargs", "key"),
    [
        ({"sigma": 0.0}, "loss.sigma"),
        ({"sigma": -1.0}, "loss.sigma"),
        ({"eps": 0.0}, "loss.eps"),
        ({"s": -0.1}, "loss.s"),
        ({"alpha": -1.0}, "loss.alpha"),
        ({"sigma": float("nan")}, "loss.sigma"),
        ({"sigma": 0.05, "alpha": 5.0}, "loss.sigma"),  # focal weight overflows float32
        ({"eps": 0.05, "s": 1.0, "alpha": 5.0}, "loss.eps"),
    ],
)
def test_invalid_hyperparameters_are_rejected(kwargs: dict, key: str) -> None:
    with pytest.raises(ConfigError) as info:
        AF.validate_loss_hyperparameters(**kwargs)
    assert info.value.key == key
    assert key in str(info.value)


def test_valid_hyperparameters_pass_and_overflow_bound_is_honest() -> None:
    AF.validate_loss_hyperparameters(sigma=1.2, alpha=5.0)
    AF.validate_loss_hyperparameters(s=1.0, eps=1.0, alpha=5.0)
    AF.validate_loss_hyperparameters(sigma=0.05, alpha=0.0)  # cross-entropy never overflows
    AF.validate_loss_hyperparameters(sigma=0.05, alpha=5.0, dtype=torch.float64)  # fine in float64
    # The bound is the true largest weight: the oracle's weight at an integer gt on the border equals it.
    sigma, alpha, max_disp = 0.5, 3.0, 20
    labels = R.unimodal_labels(np.zeros((1, 1, 1)), sigma, max_disp)
    from acfnet.reference.losses import one_minus

    assert one_minus(labels).min() ** (-alpha) == pytest.approx(R.max_focal_weight(sigma, alpha, max_disp), rel=1e-9)
    # ... and an accepted setting really stays finite in float32 at that worst pixel.
    sigma = 0.1
    AF.validate_loss_hyperparameters(sigma=sigma, alpha=5.0)
    cost = torch.zeros(1, 192, 1, 1)
    loss = AF.stereo_focal_loss(cost, torch.zeros(1, 1, 1), sigma, 5.0)
    assert torch.isfinite(loss)
