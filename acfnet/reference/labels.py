"""Unimodal ground-truth distributions (Eq. 4) and the adaptive σ (Eq. 5), in NumPy float64."""

from __future__ import annotations

import numpy as np

from acfnet.reference.disparity import softmax, valid_mask


def unimodal_labels(disp_gt: np.ndarray, sigma: float | np.ndarray, max_disp: int) -> np.ndarray:
    """Eq. 4: ``P(d) = softmax_d(−|d − d_gt| / σ)`` for ``d = 0 … D−1``, continuous ``d_gt`` (no rounding).

    Args:
        disp_gt: ``[B, H, W]`` ground truth; pixels that are not valid (``valid_mask``) get all-zero labels,
            so they contribute nothing to any loss.
        sigma: a positive scalar or a ``[B, H, W]`` map.
        max_disp: ``D``.

    Returns:
        ``[B, D, H, W]``; each valid pixel's labels sum to 1.
    """
    gt = np.asarray(disp_gt, dtype=np.float64)
    valid = valid_mask(gt, max_disp)
    gt_safe = np.where(valid, gt, 0.0)
    sig = np.broadcast_to(np.asarray(sigma, dtype=np.float64), gt.shape)
    d = np.arange(max_disp, dtype=np.float64).reshape(1, -1, 1, 1)
    logits = -np.abs(d - gt_safe[:, None]) / sig[:, None]
    return softmax(logits, axis=1) * valid[:, None]


def adaptive_sigma(confidence: np.ndarray, s: float, eps: float) -> np.ndarray:
    """Eq. 5: ``σ_p = s · (1 − f_p) + ε`` from the confidence ``f ∈ [0, 1]`` (after the sigmoid).

    Args:
        confidence: ``[B, H, W]`` confidence ``f``.
        s: sensitivity, ``s ≥ 0``.
        eps: lower bound, ``ε > 0``.

    Returns:
        σ ``[B, H, W]`` in ``[ε, s + ε]``.
    """
    return s * (1.0 - np.asarray(confidence, dtype=np.float64)) + eps
