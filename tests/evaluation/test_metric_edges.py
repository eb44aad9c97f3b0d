"""Edges of the evaluation code that mutation testing found untested: where the sparsification curve is
already halved at its first step or has an undefined step before the crossing, KITTI's 2/3/4/5 px aliases,
and an explicit σ range for the confidence image."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from acfnet.evaluation.benchmarks import MetricAccumulator
from acfnet.evaluation.colormaps import sigma_to_gray
from acfnet.evaluation.sparsification import SparsificationCurve, fraction_to_halve_epe


def _curve(values: list[float]) -> SparsificationCurve:
    fractions = np.linspace(0.0, 0.1 * (len(values) - 1), len(values))
    return SparsificationCurve(fractions=fractions, values=np.asarray(values, dtype=np.float64))


def test_fraction_to_halve_epe_when_the_first_step_is_already_at_the_level() -> None:
    curve = SparsificationCurve(fractions=np.array([0.05, 0.1, 0.2]), values=np.array([0.4, 0.3, 0.2]))
    assert fraction_to_halve_epe(curve) == pytest.approx(0.05)


def test_fraction_to_halve_epe_with_an_undefined_step_before_the_crossing() -> None:
    """No line to interpolate on: the crossing is the first step at or below the level."""
    assert fraction_to_halve_epe(_curve([1.0, float("nan"), 0.3])) == pytest.approx(0.2)


def test_kitti_aliases_cover_every_threshold() -> None:
    gt = torch.tensor([[[10.0, 10.0, 10.0, 10.0, 10.0]]])
    pred = gt + torch.tensor([[[0.5, 2.5, 3.5, 4.5, 5.5]]])                 # errors straddle 2, 3, 4, 5 px
    accumulator = MetricAccumulator("kitti2015", 192)
    accumulator.update(pred, gt, noc_mask=torch.ones_like(gt, dtype=torch.bool))
    result = accumulator.compute()
    expected = {2.0: 0.8, 3.0: 0.6, 4.0: 0.4, 5.0: 0.2}
    for tau, rate in expected.items():
        assert result[f"out_all/{tau:g}px"] == pytest.approx(rate), tau
        assert result[f"out_noc/{tau:g}px"] == pytest.approx(rate), tau
    assert result["out_all"] == pytest.approx(expected[3.0])


def test_sigma_to_gray_uses_the_given_range() -> None:
    """With ``low = 1, high = 2`` (s = 1, ε = 1), σ = 1.5 is mid-grey even when the map's maximum is 1.5."""
    sigma = np.array([[1.0, 1.5]])
    gray = sigma_to_gray(sigma, low=1.0, high=2.0)[..., 0]
    assert gray[0, 0] == 255 and gray[0, 1] == 127
    assert sigma_to_gray(sigma)[0, 1, 0] == 0  # default range: the map's own max is black


def test_only_an_occlusion_mask_makes_noc_its_complement() -> None:
    gt = np.array([[10.0, 20.0, 30.0, 40.0]])
    pred = gt + np.array([[0.0, 5.0, 0.0, 1.0]])
    occ = np.array([[False, True, False, False]])
    accumulator = MetricAccumulator("sceneflow", 192)
    accumulator.update(pred, gt, occ_mask=occ)
    result = accumulator.compute()
    assert result["occ/num_pixels"] == 1 and result["noc/num_pixels"] == 3
    assert result["occ/epe"] == pytest.approx(5.0) and result["noc/epe"] == pytest.approx(1 / 3)


def test_a_constant_sigma_map_is_all_bright_without_a_division_by_zero() -> None:
    """A uniform model's σ is one value everywhere (min = max): every pixel is at the low end, so all white, and
    no 0 / 0 reaches the cast to uint8 (which gives an undefined value and a RuntimeWarning)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        gray = sigma_to_gray(np.full((2, 3), 1.2))
    assert gray.shape == (2, 3, 3) and (gray == 255).all()
