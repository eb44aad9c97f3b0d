"""The validity mask at its edges: a pixel counts iff its ground truth is finite and ``0 ≤ d_gt ≤ D − 1``.

The interval ``(D − 1, D)`` is where ``d_gt ≤ D − 1`` and ``d_gt < D`` differ; ``(−1, 0)`` is where ``≥ 0`` and
``> −1`` differ. Torch and the oracle must agree there, with the expected truth table written out here, and a
pixel there must not change any loss.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from acfnet import functional as AF
from acfnet import reference as R

D = 12
#: (ground truth, valid?) — the edges of [0, D − 1] from both sides.
EDGES = [
    (-1.0, False), (-0.5, False), (-1e-9, False), (0.0, True), (1e-9, True),
    (D - 1.0 - 1e-9, True), (D - 1.0, True), (D - 1.0 + 1e-9, False), (D - 0.5, False), (D - 1e-9, False),
    (float(D), False), (D + 0.5, False), (math.nan, False), (math.inf, False), (-math.inf, False),
]


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_valid_mask_truth_table_torch_and_oracle(dtype: torch.dtype) -> None:
    gt = torch.tensor([[value for value, _ in EDGES]], dtype=torch.float64)
    expected = [valid for _, valid in EDGES]
    if dtype == torch.float32:  # values a float32 cannot separate from the border are left out
        keep = [i for i, (v, _) in enumerate(EDGES) if not math.isfinite(v) or float(np.float32(v)) == v]
        gt, expected = gt[:, keep], [expected[i] for i in keep]
    gt_t = gt.to(dtype).unsqueeze(0)                                      # [1, 1, N]
    assert AF.valid_mask(gt_t, D)[0, 0].tolist() == expected
    assert R.valid_mask(gt_t.double().numpy(), D)[0, 0].tolist() == expected


@pytest.mark.parametrize("bad_gt", [D - 1.0 + 1e-6, D - 0.5, D - 1e-6, -1e-6, -0.5])
def test_a_pixel_just_outside_the_range_changes_no_loss(bad_gt: float) -> None:
    """Replacing a valid pixel's gt by one just outside ``[0, D − 1]`` equals masking that pixel out."""
    rng = np.random.default_rng(0)
    cost = rng.normal(scale=2.0, size=(1, D, 2, 3))
    gt = rng.uniform(0, D - 1, size=(1, 2, 3))
    logit = rng.normal(size=gt.shape)
    disp = R.soft_argmin(cost)
    outside = gt.copy()
    outside[0, 0, 0] = bad_gt
    masked = np.ones(gt.shape, dtype=bool)
    masked[0, 0, 0] = False

    def losses(g: np.ndarray, mask: np.ndarray | None) -> list[float]:
        ct, gt_t = torch.from_numpy(cost), torch.from_numpy(g)
        mt = None if mask is None else torch.from_numpy(mask)
        return [
            R.stereo_focal_loss(cost, g, 1.2, 2.0, mask=mask),
            R.smooth_l1_loss(disp, g, D, mask=mask),
            R.confidence_loss(logit, g, D, mask=mask),
            AF.stereo_focal_loss(ct, gt_t, 1.2, 2.0, mask=mt).item(),
            AF.smooth_l1_loss(torch.from_numpy(disp), gt_t, D, mask=mt).item(),
            AF.confidence_loss(torch.from_numpy(logit), gt_t, D, mask=mt).item(),
        ]

    np.testing.assert_allclose(losses(outside, None), losses(gt, masked), rtol=1e-12)


def test_no_valid_pixel_gives_zero_in_the_oracle_and_in_torch() -> None:
    """Every pixel just outside ``[0, D − 1]``: each loss is 0.0 (a float), in both implementations."""
    rng = np.random.default_rng(1)
    cost = rng.normal(size=(1, D, 1, 4))
    gt = np.array([[[D - 0.5, -0.5, D - 1.0 + 1e-6, math.nan]]])
    logit, disp = rng.normal(size=gt.shape), R.soft_argmin(cost)
    oracle = [R.stereo_focal_loss(cost, gt, 1.2, 2.0), R.smooth_l1_loss(disp, gt, D), R.confidence_loss(logit, gt, D)]
    assert oracle == [0.0, 0.0, 0.0] and all(isinstance(v, float) for v in oracle)
    gt_t = torch.from_numpy(gt)
    torch_values = [AF.stereo_focal_loss(torch.from_numpy(cost), gt_t, 1.2, 2.0).item(),
                    AF.smooth_l1_loss(torch.from_numpy(disp), gt_t, D).item(),
                    AF.confidence_loss(torch.from_numpy(logit), gt_t, D).item()]
    assert torch_values == [0.0, 0.0, 0.0]


@pytest.mark.parametrize("alpha", [3.0, 5.0])
def test_the_overflow_error_suggests_a_sigma_that_passes(alpha: float) -> None:
    """The advice ``use sigma >= X`` is honest: X (rounded up a little) validates; the refused σ is below X."""
    import re

    from acfnet.errors import ConfigError

    with pytest.raises(ConfigError) as info:
        AF.validate_loss_hyperparameters(sigma=0.02, alpha=alpha)
    safe = float(re.search(r"use sigma >= ([0-9.e+-]+)", str(info.value)).group(1))
    assert 0.02 < safe < 1.0
    AF.validate_loss_hyperparameters(sigma=safe * 1.01, alpha=alpha)
