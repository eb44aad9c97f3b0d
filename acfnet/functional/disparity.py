"""Validity of ground truth and the soft argmin (Eq. 1) in torch; the oracle is :mod:`acfnet.reference`."""

from __future__ import annotations

from typing import NamedTuple

import torch

from acfnet.functional._precision import compute_dtype, no_autocast, upcast


def valid_mask(disp_gt: torch.Tensor, max_disp: int, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Bool ``[B, H, W]``: ground truth finite and in ``[0, max_disp − 1]`` (docs/conventions.md), and ``mask``."""
    valid = torch.isfinite(disp_gt) & (disp_gt >= 0) & (disp_gt <= max_disp - 1)
    if mask is not None:
        valid = valid & mask.to(torch.bool)
    return valid


def disparity_candidates(max_disp: int, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """``[1, D, 1, 1]`` tensor of ``0, 1, …, D − 1``."""
    return torch.arange(max_disp, device=device, dtype=dtype).view(1, max_disp, 1, 1)


#: Floor of the exponent of every ``exp`` in the banded soft-argmin and loss math, per compute dtype. Arguments below
#: it are raised to it: on x86, subnormal ``exp`` results (below ``e^-87`` in float32) and their products are far
#: slower than normal ones, and terms below ``e^-40`` are at most ``D·e^-40 ≈ 8e-16`` of their sums, far below
#: float32 resolution, so no value changes (docs/losses.md, "Exponent floor"). float64 floors at ``e^-600``.
EXP_FLOOR = {torch.float32: -40.0, torch.float64: -600.0}


def exp_floor(dtype: torch.dtype) -> float:
    """The exponent floor of :data:`EXP_FLOOR` for a compute dtype (float32's for anything but float64)."""
    return EXP_FLOOR.get(dtype, EXP_FLOOR[torch.float32])


class BandSoftmax(NamedTuple):
    """``P̂ = softmax_d(−c)`` of one band, unnormalised: ``exp_m_c = exp(m − c)`` ``[B, D, h, W]`` with
    ``m = min_d c``; ``z = Σ_d exp(m − c_d)`` and ``log_z_minus_m = log Z − m`` ``[B, 1, h, W]`` (so that
    ``−log P̂_d = c_d + log Z − m``)."""

    exp_m_c: torch.Tensor
    z: torch.Tensor
    log_z_minus_m: torch.Tensor


def band_softmax(cost: torch.Tensor) -> BandSoftmax:
    """The soft-argmin distribution of a band ``[B, D, h, W]`` (compute dtype) without normalising it."""
    c_min = cost.amin(1, keepdim=True)
    exp_m_c = torch.sub(c_min, cost).clamp_min_(exp_floor(cost.dtype)).exp_()
    z = exp_m_c.sum(1, keepdim=True)
    return BandSoftmax(exp_m_c, z, torch.log(z).sub_(c_min))


def band_soft_argmin(soft: BandSoftmax, d: torch.Tensor, inv_z: torch.Tensor) -> torch.Tensor:
    """Eq. 1 on a band: ``d̂ = Σ_d d · exp(m − c_d) / Z`` ``[B, 1, h, W]`` from :func:`band_softmax`, with
    candidates ``d`` ``[1, D, 1, 1]`` and ``inv_z = 1 / Z``."""
    return (soft.exp_m_c * d).sum(1, keepdim=True).mul_(inv_z)


#: elements of one band (B × D × rows × W) of the banded soft argmin and losses (1 MiB in float32, chosen by
#: measurement: docs/performance.md). Results do not depend on it.
DEFAULT_BAND_ELEMENTS = 1 << 18


def soft_argmin(cost: torch.Tensor, *, band_elements: int = DEFAULT_BAND_ELEMENTS) -> torch.Tensor:
    """Eq. 1: ``d̂ = Σ_d d · softmax_d(−c_d)``.

    Args:
        cost: ``[B, D, H, W]`` (low = good match); bf16/fp16 is computed in float32, autocast is off inside.
        band_elements: work size of a band when no gradient is needed (the result does not depend on it).

    Returns:
        disparity ``[B, H, W]`` in float32 (float64 for a float64 cost).

    With autograd (``cost.requires_grad`` and grad mode on) this is the composition ``softmax`` → weighted sum.
    Without (inference, evaluation) it runs over bands of rows (:func:`band_softmax`, with the exponent floor),
    upcasting one band at a time: no full-size float32 copy, negation or softmax of the volume.
    """
    dtype = compute_dtype(cost)
    with no_autocast(cost.device.type):
        d = torch.arange(cost.shape[1], device=cost.device, dtype=dtype)
        if torch.is_grad_enabled() and cost.requires_grad:
            prob = torch.softmax(-upcast(cost, dtype), dim=1)
            return torch.einsum("bdhw,d->bhw", prob, d)
        batch, max_disp, height, width = cost.shape
        rows = max(1, band_elements // max(1, batch * max_disp * width))
        out = torch.empty((batch, height, width), device=cost.device, dtype=dtype)
        d = d.view(1, max_disp, 1, 1)
        for r0 in range(0, height, rows):
            soft = band_softmax(upcast(cost[:, :, r0:r0 + rows], dtype))
            out[:, r0:r0 + rows] = band_soft_argmin(soft, d, soft.z.reciprocal()).squeeze(1)
        return out
