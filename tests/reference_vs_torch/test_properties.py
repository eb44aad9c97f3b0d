"""Property tests (hypothesis) of the invariants the paper's math guarantees, on oracle and torch alike."""

from __future__ import annotations

import numpy as np
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from acfnet import functional as AF
from acfnet import reference as R

SETTINGS = settings(max_examples=40, deadline=None)
sigmas = st.floats(min_value=0.3, max_value=4.0)
alphas = st.floats(min_value=0.0, max_value=6.0)


@st.composite
def problems(draw: st.DrawFn, max_disp: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """A random cost [1, D, 2, 3] and gt [1, 2, 3] inside [0, D − 1]."""
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    cost = rng.normal(scale=draw(st.floats(0.1, 5.0)), size=(1, max_disp, 2, 3))
    gt = rng.uniform(0, max_disp - 1, size=(1, 2, 3))
    return cost, gt


@SETTINGS
@given(gt=st.floats(min_value=0.0, max_value=31.0), sigma=sigmas)
def test_labels_sum_to_one_and_peak_at_nearest_integer(gt: float, sigma: float) -> None:
    max_disp = 32
    g = np.full((1, 1, 1), gt)
    labels = R.unimodal_labels(g, sigma, max_disp)[0, :, 0, 0]
    torch_labels = AF.unimodal_labels(torch.from_numpy(g), sigma, max_disp)[0, :, 0, 0].numpy()
    for lab in (labels, torch_labels):
        assert abs(lab.sum() - 1.0) < 1e-9
        peak = int(np.argmax(lab))
        assert abs(peak - gt) <= 0.5 + 1e-9  # nearest integer (either one at an exact .5 tie)


@SETTINGS
@given(problem=problems(), sigma=sigmas)
def test_alpha_zero_is_cross_entropy(problem: tuple[np.ndarray, np.ndarray], sigma: float) -> None:
    cost, gt = problem
    labels = R.unimodal_labels(gt, sigma, cost.shape[1])
    log_prob = -cost - np.log(np.exp(-cost).sum(1, keepdims=True))
    cross_entropy = float(-(labels * log_prob).sum(1).mean())
    assert np.isclose(R.stereo_focal_loss(cost, gt, sigma, 0.0), cross_entropy, rtol=1e-10)
    got = AF.stereo_focal_loss(torch.from_numpy(cost), torch.from_numpy(gt), sigma, 0.0).item()
    assert np.isclose(got, cross_entropy, rtol=1e-10)


@SETTINGS
@given(problem=problems(), sigma=sigmas, alpha=alphas)
def test_focal_loss_is_nonnegative(problem: tuple[np.ndarray, np.ndarray], sigma: float, alpha: float) -> None:
    cost, gt = problem
    assert R.stereo_focal_loss(cost, gt, sigma, alpha) >= 0.0
    assert AF.stereo_focal_loss(torch.from_numpy(cost), torch.from_numpy(gt), sigma, alpha).item() >= 0.0


@SETTINGS
@given(disp=st.integers(0, 47), sharpness=st.floats(50.0, 1e4))
def test_soft_argmin_of_sharp_peak_returns_that_disparity(disp: int, sharpness: float) -> None:
    max_disp = 48
    cost = np.full((1, max_disp, 1, 1), sharpness)
    cost[0, disp] = 0.0
    assert abs(R.soft_argmin(cost)[0, 0, 0] - disp) < 1e-6
    assert abs(AF.soft_argmin(torch.from_numpy(cost))[0, 0, 0].item() - disp) < 1e-6


@SETTINGS
@given(problem=problems(), sigma=sigmas, alpha=alphas, shift=st.floats(-50.0, 50.0))
def test_losses_invariant_to_constant_added_along_d(
    problem: tuple[np.ndarray, np.ndarray], sigma: float, alpha: float, shift: float
) -> None:
    cost, gt = problem
    shifted = cost + shift
    assert np.isclose(R.stereo_focal_loss(cost, gt, sigma, alpha), R.stereo_focal_loss(shifted, gt, sigma, alpha),
                      rtol=1e-9)
    a = AF.stereo_focal_loss(torch.from_numpy(cost), torch.from_numpy(gt), sigma, alpha).item()
    b = AF.stereo_focal_loss(torch.from_numpy(shifted), torch.from_numpy(gt), sigma, alpha).item()
    assert np.isclose(a, b, rtol=1e-9)
    np.testing.assert_allclose(R.soft_argmin(cost), R.soft_argmin(shifted), rtol=1e-9)


@SETTINGS
@given(
    problem=problems(),
    sigma=sigmas,
    alpha=alphas,
    bad_gt=st.sampled_from([float("nan"), float("inf"), -float("inf"), -3.0, 12.5, 1e9, 11.5, 12.0 - 1e-6]),
    junk_seed=st.integers(0, 1000),
)
def test_losses_ignore_invalid_pixels(
    problem: tuple[np.ndarray, np.ndarray], sigma: float, alpha: float, bad_gt: float, junk_seed: int
) -> None:
    """Changing an invalid pixel's gt (NaN, inf, out of range) or its costs changes no loss."""
    cost, gt = problem
    gt = gt.copy()
    gt[0, 0, 0] = float("nan")
    logit = np.random.default_rng(junk_seed).normal(size=gt.shape)
    disp = R.soft_argmin(cost)

    def all_losses(c: np.ndarray, g: np.ndarray, lg: np.ndarray, dp: np.ndarray) -> list[float]:
        ct, gt_t = torch.from_numpy(c), torch.from_numpy(g)
        return [
            R.stereo_focal_loss(c, g, sigma, alpha),
            R.smooth_l1_loss(dp, g, c.shape[1]),
            R.confidence_loss(lg, g, c.shape[1]),
            AF.stereo_focal_loss(ct, gt_t, sigma, alpha).item(),
            AF.smooth_l1_loss(torch.from_numpy(dp), gt_t, c.shape[1]).item(),
            AF.confidence_loss(torch.from_numpy(lg), gt_t, c.shape[1]).item(),
        ]

    before = all_losses(cost, gt, logit, disp)
    cost2, gt2, logit2, disp2 = cost.copy(), gt.copy(), logit.copy(), disp.copy()
    gt2[0, 0, 0] = bad_gt
    rng = np.random.default_rng(junk_seed + 1)
    cost2[0, :, 0, 0] = rng.normal(scale=10.0, size=cost.shape[1])
    logit2[0, 0, 0] = rng.normal(scale=10.0)
    disp2[0, 0, 0] = rng.uniform(-100, 100)
    after = all_losses(cost2, gt2, logit2, disp2)
    np.testing.assert_allclose(before, after, rtol=1e-12)
