"""Validity of ground truth and the soft argmin (Eq. 1) in torch; the oracle is :mod:`acfnet.reference`."""

from __future__ import annotations

import torch

from acfnet.functional._precision import compute_dtype, no_autocast, upcast


def valid_mask(disp_gt: torch.Tensor, max_disp: int, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Bool ``[B, H, W]``: ground truth finite and in ``[0, max_disp − 1]`` (SPEC.md), and ``mask``."""
    valid = torch.isfinite(disp_gt) & (disp_gt >= 0) & (disp_gt <= max_disp - 1)
    if mask is not None:
        valid = valid & mask.to(torch.bool)
    return valid


def disparity_candidates(max_disp: int, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """``[1, D, 1, 1]`` tensor of ``0, 1, …, D − 1``."""
    return torch.arange(max_disp, device=device, dtype=dtype).view(1, max_disp, 1, 1)


def soft_argmin(cost: torch.Tensor) -> torch.Tensor:
    """Eq. 1: ``d̂ = Σ_d d · softmax_d(−c_d)``.

    Args:
        cost: ``[B, D, H, W]`` (low = good match); bf16/fp16 is computed in float32, autocast is off inside.

    Returns:
        disparity ``[B, H, W]`` in float32 (float64 for a float64 cost).
    """
    dtype = compute_dtype(cost)
    with no_autocast(cost.device.type):
        prob = torch.softmax(-upcast(cost, dtype), dim=1)
        d = torch.arange(cost.shape[1], device=cost.device, dtype=dtype)
        return torch.einsum("bdhw,d->bhw", prob, d)
