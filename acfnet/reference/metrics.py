"""Per-pixel error metrics (docs/conventions.md "Metrics"), NumPy float64. Each returns the mean over ``mask``.

Rates are fractions in [0, 1] (multiply by 100 for %). Pixels are scored where ``mask`` is True and the
ground truth is finite; an empty selection gives NaN. Averaging over images or pixels is the caller's job
(see :mod:`acfnet.evaluation.benchmarks`).
"""

from __future__ import annotations

import numpy as np


def _errors(disp: np.ndarray, disp_gt: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    gt = np.asarray(disp_gt, dtype=np.float64)
    sel = np.asarray(mask, dtype=bool) & np.isfinite(gt)
    err = np.abs(np.asarray(disp, dtype=np.float64)[sel] - gt[sel])
    return err, gt[sel]


def epe(disp: np.ndarray, disp_gt: np.ndarray, mask: np.ndarray) -> float:
    """End-point error: mean ``|d̂ − d_gt|``."""
    err, _ = _errors(disp, disp_gt, mask)
    return float(err.mean()) if err.size else float("nan")


def bad_pixel_rate(disp: np.ndarray, disp_gt: np.ndarray, mask: np.ndarray, tau: float) -> float:
    """bad-τ: share of pixels with ``|d̂ − d_gt| > τ`` (strict)."""
    err, _ = _errors(disp, disp_gt, mask)
    return float((err > tau).mean()) if err.size else float("nan")


def d1_rate(disp: np.ndarray, disp_gt: np.ndarray, mask: np.ndarray) -> float:
    """KITTI 2015 D1: share of pixels with ``|e| > 3`` **and** ``|e| > 0.05 · |d_gt|``."""
    err, gt = _errors(disp, disp_gt, mask)
    return float(((err > 3.0) & (err > 0.05 * np.abs(gt))).mean()) if err.size else float("nan")
