"""Unimodal labels (Eq. 4) and adaptive σ (Eq. 5) in torch; the oracle is :mod:`acfnet.reference.labels`."""

from __future__ import annotations

import torch

from acfnet.functional._precision import compute_dtype, no_autocast, upcast
from acfnet.functional.disparity import disparity_candidates, valid_mask


def unimodal_labels(disp_gt: torch.Tensor, sigma: float | torch.Tensor, max_disp: int) -> torch.Tensor:
    """Eq. 4: ``P(d) = softmax_d(−|d − d_gt| / σ)``, continuous ``d_gt``; invalid pixels get all-zero labels.

    Args:
        disp_gt: ``[B, H, W]``, NaN = unknown.
        sigma: positive scalar or ``[B, H, W]`` map (differentiable).
        max_disp: ``D``.

    Returns:
        ``[B, D, H, W]`` (float32, or float64 if ``disp_gt`` or ``sigma`` is float64).
    """
    tensors = [disp_gt] + ([sigma] if isinstance(sigma, torch.Tensor) else [])
    dtype = compute_dtype(*tensors)
    with no_autocast(disp_gt.device.type):
        valid = valid_mask(disp_gt, max_disp)
        gt = torch.where(valid, upcast(disp_gt, dtype), torch.zeros((), dtype=dtype, device=disp_gt.device))
        sig = upcast(sigma, dtype).unsqueeze(1) if isinstance(sigma, torch.Tensor) and sigma.dim() else sigma
        d = disparity_candidates(max_disp, disp_gt.device, dtype)
        labels = torch.softmax(-(d - gt.unsqueeze(1)).abs() / sig, dim=1)
        return labels * valid.unsqueeze(1)


def adaptive_sigma(confidence: torch.Tensor, s: float, eps: float) -> torch.Tensor:
    """Eq. 5: ``σ_p = s · (1 − f_p) + ε`` for confidence ``f = sigmoid(logit)`` ``[B, H, W]``; not detached."""
    return s * (1.0 - confidence) + eps
