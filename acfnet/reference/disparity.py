"""Validity of ground truth and the soft argmin (Eq. 1), in NumPy float64."""

from __future__ import annotations

import numpy as np


def valid_mask(disp_gt: np.ndarray, max_disp: int, mask: np.ndarray | None = None) -> np.ndarray:
    """Pixels whose ground truth counts: finite and ``0 <= d_gt <= max_disp - 1`` (docs/conventions.md), and ``mask``.

    Args:
        disp_gt: ground-truth disparity ``[B, H, W]``, NaN = unknown.
        max_disp: number of disparity candidates ``D``.
        mask: optional extra boolean ``[B, H, W]`` (e.g. non-occluded pixels); False excludes a pixel.

    Returns:
        bool ``[B, H, W]``.
    """
    gt = np.asarray(disp_gt, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(gt) & (gt >= 0) & (gt <= max_disp - 1)
    if mask is not None:
        valid &= np.asarray(mask, dtype=bool)
    return valid


def softmax(x: np.ndarray, axis: int) -> np.ndarray:
    """Numerically stable softmax along ``axis`` (float64)."""
    x = np.asarray(x, dtype=np.float64)
    e = np.exp(x - x.max(axis=axis, keepdims=True))
    return e / e.sum(axis=axis, keepdims=True)


def log_softmax(x: np.ndarray, axis: int) -> np.ndarray:
    """Numerically stable log-softmax along ``axis`` (float64)."""
    x = np.asarray(x, dtype=np.float64)
    m = x.max(axis=axis, keepdims=True)
    return x - m - np.log(np.exp(x - m).sum(axis=axis, keepdims=True))


def soft_argmin(cost: np.ndarray) -> np.ndarray:
    """Eq. 1: ``d̂ = Σ_d d · softmax_d(−c_d)``.

    Args:
        cost: cost volume ``[B, D, H, W]`` (low = good match).

    Returns:
        disparity ``[B, H, W]`` in ``[0, D − 1]``.
    """
    cost = np.asarray(cost, dtype=np.float64)
    prob = softmax(-cost, axis=1)
    d = np.arange(cost.shape[1], dtype=np.float64).reshape(1, -1, 1, 1)
    return (prob * d).sum(axis=1)
