"""Per-pixel error metrics in torch (docs/conventions.md "Metrics"); the oracle is :mod:`acfnet.reference.metrics`.

Each returns the mean over ``mask`` (and finite ground truth) as a 0-dim float64 tensor; rates are
fractions in [0, 1]; an empty selection gives NaN.
"""

from __future__ import annotations

import torch


def _errors(disp: torch.Tensor, disp_gt: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    sel = mask.to(torch.bool) & torch.isfinite(disp_gt)
    gt = disp_gt[sel].double()
    return (disp.detach()[sel].double() - gt).abs(), gt


def _mean(x: torch.Tensor) -> torch.Tensor:
    return x.double().mean() if x.numel() else torch.tensor(float("nan"), dtype=torch.float64)


def epe(disp: torch.Tensor, disp_gt: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """End-point error: mean ``|d̂ − d_gt|`` over ``mask``."""
    err, _ = _errors(disp, disp_gt, mask)
    return _mean(err)


def bad_pixel_rate(disp: torch.Tensor, disp_gt: torch.Tensor, mask: torch.Tensor, tau: float) -> torch.Tensor:
    """bad-τ: share of pixels with ``|d̂ − d_gt| > τ`` (strict)."""
    err, _ = _errors(disp, disp_gt, mask)
    return _mean(err > tau)


def d1_rate(disp: torch.Tensor, disp_gt: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """KITTI 2015 D1: share of pixels with ``|e| > 3`` and ``|e| > 0.05 · |d_gt|``."""
    err, gt = _errors(disp, disp_gt, mask)
    return _mean((err > 3.0) & (err > 0.05 * gt.abs()))
