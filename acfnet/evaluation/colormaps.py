"""KITTI development-kit colour maps for disparity and disparity error (written from the devkit's tables).

:func:`disp_to_color` is the devkit's ``disp_to_color``: ``d / max_disp`` clamped to ``[0, 1]``, piecewise
linear through :data:`KITTI_DISP_COLOR_TABLE`. :func:`disp_error_image` is its log-colour
``disp_error_image``: the D1-normalised error ``E = min(|e| / 3 px, (|e| / |d_gt|) / 5 %)`` (``E > 1`` ⇔ D1
outlier) binned by :data:`KITTI_ERROR_COLOR_TABLE`. Details: docs/evaluation.md, "Colour maps".

All functions take NumPy arrays or tensors ``[H, W]`` and return ``uint8 [H, W, 3]`` **RGB** (convert with
``[..., ::-1]`` before ``cv2.imwrite``). Pixels with unknown ground truth (NaN) are black.
"""

from __future__ import annotations

import numpy as np
import torch

from acfnet.evaluation.pixel_stats import D1_ABSOLUTE_PX, D1_RELATIVE

KITTI_DISP_COLOR_TABLE = np.array(
    [
        [0, 0, 0, 114],
        [0, 0, 1, 185],
        [1, 0, 0, 114],
        [1, 0, 1, 174],
        [0, 1, 0, 114],
        [0, 1, 1, 185],
        [1, 1, 0, 114],
        [1, 1, 1, 0],
    ],
    dtype=np.float64,
)
"""The devkit's disparity colour table: rows ``(r, g, b, weight)``; row i's weight is the length of the
segment from node i to node i+1 (the last weight is unused)."""

KITTI_ERROR_COLOR_TABLE = np.array(
    [
        [0.0, 0.0625, 49, 54, 149],
        [0.0625, 0.125, 69, 117, 180],
        [0.125, 0.25, 116, 173, 209],
        [0.25, 0.5, 171, 217, 233],
        [0.5, 1.0, 224, 243, 248],
        [1.0, 2.0, 254, 224, 144],
        [2.0, 4.0, 253, 174, 97],
        [4.0, 8.0, 244, 109, 67],
        [8.0, 16.0, 215, 48, 39],
        [16.0, np.inf, 165, 0, 38],
    ],
    dtype=np.float64,
)
"""The devkit's log-colour error table: rows ``(E_low, E_high, r, g, b)`` for ``E_low ≤ E < E_high`` where
``E`` is the D1-normalised error (``E > 1`` ⇔ D1 outlier)."""

def as_numpy(array: np.ndarray | torch.Tensor) -> np.ndarray:
    """A tensor as a NumPy array (detached, float32, on the CPU); anything else through ``np.asarray``."""
    return array.detach().float().cpu().numpy() if isinstance(array, torch.Tensor) else np.asarray(array)


def _to_numpy(array: np.ndarray | torch.Tensor, name: str) -> np.ndarray:
    array = np.asarray(as_numpy(array), dtype=np.float64)
    if array.ndim != 2:
        raise ValueError(f"{name}: expected a disparity map [H, W], got shape {array.shape}")
    return array


def disp_to_color(disp: np.ndarray | torch.Tensor, max_disp: float | None = None) -> np.ndarray:
    """Colour a disparity map ``[H, W]`` with the KITTI devkit table; returns ``uint8 [H, W, 3]`` RGB.

    ``max_disp`` is the disparity mapped to white (default: the largest finite value, as the devkit does).
    Unknown (NaN) and non-positive disparities are black. Channels are truncated to uint8 as the devkit's
    ``(uint8_t)(x * 255)`` does.
    """
    values = _to_numpy(disp, "disp_to_color(disp)")
    known = np.isfinite(values)
    if max_disp is None:
        max_disp = float(values[known].max()) if known.any() else 1.0
    if not max_disp > 0:
        max_disp = 1.0
    normalised = np.clip(np.where(known, values, 0.0) / max_disp, 0.0, 1.0)

    weights = KITTI_DISP_COLOR_TABLE[:-1, 3]
    boundaries = np.concatenate([[0.0], np.cumsum(weights) / weights.sum()])  # 8 node positions, 0 … 1
    segment = np.clip(np.searchsorted(boundaries, normalised, side="right") - 1, 0, len(weights) - 1)
    start = boundaries[segment]
    length = boundaries[segment + 1] - start
    toward_next = np.clip((normalised - start) / length, 0.0, 1.0)[..., None]
    colours = KITTI_DISP_COLOR_TABLE[:, :3]
    rgb = (1.0 - toward_next) * colours[segment] + toward_next * colours[segment + 1]
    rgb[~known] = 0.0
    return (np.clip(rgb, 0.0, 1.0) * 255.0).astype(np.uint8)


def d1_normalised_error(disp: np.ndarray | torch.Tensor, disp_gt: np.ndarray | torch.Tensor) -> np.ndarray:
    """``E = min(|d − d_gt| / tau_px, (|d − d_gt| / |d_gt|) / tau_rel)`` ``[H, W]`` (NaN where gt unknown).

    ``E > 1`` ⇔ ``|e| > tau_px and |e| > tau_rel·|d_gt|`` (the D1 outlier rule). At ``d_gt = 0`` the relative
    term is undefined and ``E = |e| / tau_px`` (the devkit's ``std::min`` ignores the NaN the same way).
    """
    estimate = _to_numpy(disp, "d1_normalised_error(disp)")
    truth = _to_numpy(disp_gt, "d1_normalised_error(disp_gt)")
    if estimate.shape != truth.shape:
        raise ValueError(f"d1_normalised_error: disp {estimate.shape} and disp_gt {truth.shape} differ")
    error = np.abs(estimate - truth)
    with np.errstate(divide="ignore", invalid="ignore"):
        relative = error / np.abs(truth) / D1_RELATIVE
    normalised = np.fmin(error / D1_ABSOLUTE_PX, relative)
    normalised[~np.isfinite(truth)] = np.nan
    return normalised


def disp_error_image(
    disp: np.ndarray | torch.Tensor,
    disp_gt: np.ndarray | torch.Tensor,
    *,
    noc_mask: np.ndarray | torch.Tensor | None = None,
    dilate_radius: int = 0,
) -> np.ndarray:
    """Colour the disparity error ``[H, W]`` with the KITTI devkit's log-colour table; ``uint8 [H, W, 3]`` RGB.

    Pixels with unknown ground truth are black. ``noc_mask`` (bool ``[H, W]``, True = non-occluded), when
    given, halves the brightness of occluded pixels as the devkit's ``errorImage`` does. ``dilate_radius``
    (default 0 = off; the devkit uses 1 for KITTI's sparse ground truth) paints unknown pixels within that
    Chebyshev radius with the colour of a known neighbour so sparse LiDAR points stay visible; known pixels
    keep their own colour (the devkit lets later neighbours overwrite them).
    """
    normalised = d1_normalised_error(disp, disp_gt)
    known = np.isfinite(normalised)
    rgb = np.zeros((*normalised.shape, 3), dtype=np.float64)
    bins = np.searchsorted(KITTI_ERROR_COLOR_TABLE[1:, 0], np.where(known, normalised, 0.0), side="right")
    rgb[known] = KITTI_ERROR_COLOR_TABLE[bins[known], 2:5]
    if noc_mask is not None:
        noc = np.asarray(as_numpy(noc_mask), bool)
        if noc.shape != normalised.shape:
            raise ValueError(f"disp_error_image: noc_mask {noc.shape} and disp_gt {normalised.shape} differ")
        rgb[known & ~noc] *= 0.5
    if dilate_radius > 0:
        rgb = _fill_unknown_from_neighbours(rgb, known, dilate_radius)
    return rgb.astype(np.uint8)


def _fill_unknown_from_neighbours(rgb: np.ndarray, known: np.ndarray, radius: int) -> np.ndarray:
    """Give every unknown pixel within ``radius`` (Chebyshev) of a known one that neighbour's colour."""
    height, width = known.shape
    padded_known = np.pad(known, radius)  # padding is unknown: a neighbour outside the image gives nothing
    padded_rgb = np.pad(rgb, ((radius, radius), (radius, radius), (0, 0)))
    filled = rgb.copy()
    filled_known = known.copy()
    for dy in range(-radius, radius + 1):
        for dx in range(-radius, radius + 1):  # (0, 0) takes nothing: a known pixel is already filled
            rows, columns = slice(radius - dy, radius - dy + height), slice(radius - dx, radius - dx + width)
            take = padded_known[rows, columns] & ~filled_known  # the neighbour (y − dy, x − dx) is known
            filled[take] = padded_rgb[rows, columns][take]
            filled_known |= take
    return filled


def sigma_to_gray(
    sigma: np.ndarray | torch.Tensor, *, low: float | None = None, high: float | None = None
) -> np.ndarray:
    """Fig. 9's confidence map: bright = small σ, dark = large σ; ``uint8 [H, W, 3]`` (gray RGB).

    ``low``/``high`` default to the map's finite min / max (for AcfNet with ``s = 1, ε = 1`` pass 1 and 2).
    Non-finite σ is black.
    """
    values = _to_numpy(sigma, "sigma_to_gray(sigma)")
    finite = np.isfinite(values)
    if low is None:
        low = float(values[finite].min()) if finite.any() else 0.0
    if high is None:
        high = float(values[finite].max()) if finite.any() else 1.0
    span = high - low if high > low else 1.0
    brightness = 1.0 - np.clip((np.where(finite, values, high) - low) / span, 0.0, 1.0)
    brightness[~finite] = 0.0
    gray = (brightness * 255.0).astype(np.uint8)
    return np.repeat(gray[..., None], 3, axis=-1)
