"""Occlusion from ground truth: the left-right consistency check of docs/conventions.md ("Metrics").

A left pixel with known ``d_L`` is **occluded** if ``x − d_L < 0`` or
``|d_L − d_R(y, round(x − d_L))| > threshold`` (1 px); **non-occluded** if it lands in the right image and the
right ground truth agrees within ``threshold``; **unknown** (in neither mask, still in ALL) if ``d_L`` or the
right disparity it lands on is unknown, or it lands past the right border (only for an invalid ``d_L < 0``).
``round`` is half-to-even in both versions, so NumPy and torch agree bit for bit (docs/evaluation.md,
"Occlusion"). Layouts: ``[H, W]`` or ``[B, H, W]``; pixels, unknown = NaN.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

DEFAULT_THRESHOLD = 1.0
"""Left-right disagreement (pixels) above which a left pixel is occluded (docs/conventions.md)."""


class OcclusionMasks(NamedTuple):
    """Result of the left-right check; both masks are False where occlusion is unknown.

    ``occluded``: bool, True = occluded (the paper's OCC region).
    ``non_occluded``: bool, True = visible in both views (the NOC region).
    """

    occluded: np.ndarray | torch.Tensor
    non_occluded: np.ndarray | torch.Tensor


def _check_shapes(disp_left_shape: tuple[int, ...], disp_right_shape: tuple[int, ...]) -> None:
    if tuple(disp_left_shape) != tuple(disp_right_shape):
        raise ValueError(
            f"left-right occlusion check: disp_left has shape {tuple(disp_left_shape)} but disp_right has "
            f"{tuple(disp_right_shape)}; pass both views' ground truth at the same resolution ([H, W] or "
            "[B, H, W])"
        )
    if len(disp_left_shape) not in (2, 3):
        raise ValueError(
            f"left-right occlusion check: expected disparity maps [H, W] or [B, H, W], got shape "
            f"{tuple(disp_left_shape)}"
        )


def occlusion_from_disparities_np(
    disp_left: np.ndarray, disp_right: np.ndarray, *, threshold: float = DEFAULT_THRESHOLD
) -> OcclusionMasks:
    """Left-right check on NumPy arrays ``[H, W]`` or ``[B, H, W]`` (see the module docstring).

    Returns :class:`OcclusionMasks` of bool arrays with the input's shape.
    """
    disp_left = np.asarray(disp_left, dtype=np.float64)
    disp_right = np.asarray(disp_right, dtype=np.float64)
    _check_shapes(disp_left.shape, disp_right.shape)
    width = disp_left.shape[-1]
    left_known = np.isfinite(disp_left)
    columns = np.arange(width, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        target = columns - disp_left  # x − d_L, NaN where d_L unknown
        outside_left = left_known & (target < 0)
        target_index = np.rint(np.where(left_known, target, -1.0))
    inside = left_known & (target_index >= 0) & (target_index <= width - 1) & ~outside_left
    safe_index = np.clip(np.where(inside, target_index, 0.0), 0, width - 1).astype(np.int64)
    disp_right_at_target = np.take_along_axis(disp_right, safe_index, axis=-1)
    right_known = inside & np.isfinite(disp_right_at_target)
    with np.errstate(invalid="ignore"):
        disagree = np.abs(disp_left - disp_right_at_target) > threshold
    occluded = outside_left | (right_known & disagree)
    non_occluded = right_known & ~disagree
    return OcclusionMasks(occluded=occluded, non_occluded=non_occluded)


def occlusion_from_disparities_torch(
    disp_left: torch.Tensor, disp_right: torch.Tensor, *, threshold: float = DEFAULT_THRESHOLD
) -> OcclusionMasks:
    """Left-right check on tensors ``[B, H, W]`` or ``[H, W]`` (any device; computed in float32 or float64).

    Returns :class:`OcclusionMasks` of bool tensors with the input's shape, on the input's device.
    """
    _check_shapes(tuple(disp_left.shape), tuple(disp_right.shape))
    dtype = torch.float64 if disp_left.dtype == torch.float64 else torch.float32
    disp_left = disp_left.to(dtype)
    disp_right = disp_right.to(dtype)
    width = disp_left.shape[-1]
    left_known = torch.isfinite(disp_left)
    columns = torch.arange(width, device=disp_left.device, dtype=dtype)
    target = columns - disp_left
    outside_left = left_known & (target < 0)
    target_index = torch.round(torch.where(left_known, target, torch.full_like(target, -1.0)))
    inside = left_known & (target_index >= 0) & (target_index <= width - 1) & ~outside_left
    safe_index = torch.where(inside, target_index, torch.zeros_like(target_index)).clamp(0, width - 1).long()
    disp_right_at_target = torch.gather(disp_right, -1, safe_index)
    right_known = inside & torch.isfinite(disp_right_at_target)
    disagree = (disp_left - disp_right_at_target).abs() > threshold
    occluded = outside_left | (right_known & disagree)
    non_occluded = right_known & ~disagree
    return OcclusionMasks(occluded=occluded, non_occluded=non_occluded)


def occlusion_from_disparities(
    disp_left: np.ndarray | torch.Tensor,
    disp_right: np.ndarray | torch.Tensor,
    *,
    threshold: float = DEFAULT_THRESHOLD,
) -> OcclusionMasks:
    """Dispatch to the torch version for tensors and to the NumPy version otherwise."""
    if isinstance(disp_left, torch.Tensor) or isinstance(disp_right, torch.Tensor):
        left = torch.as_tensor(disp_left)
        right = torch.as_tensor(disp_right, device=left.device)
        return occlusion_from_disparities_torch(left, right, threshold=threshold)
    return occlusion_from_disparities_np(disp_left, disp_right, threshold=threshold)
