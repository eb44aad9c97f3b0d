"""One-pass per-image pixel statistics behind the benchmark metrics (docs/conventions.md "Metrics").

Every per-image metric of :class:`~acfnet.evaluation.benchmarks.MetricAccumulator` is a ratio of a few
per-region sums over the scored pixels ``p`` of a region ``R`` (ALL / NOC / OCC), with ``e_p = |d̂_p − d_gt,p|``:

* ``n_R = |R|`` (pixel count),
* ``S_R = Σ_{p∈R} e_p`` (float64), so EPE ``= S_R / n_R``,
* ``B_R(τ) = #{p ∈ R : e_p > τ}`` (strict), so bad-τ ``= B_R(τ) / n_R``,
* ``D_R = #{p ∈ R : e_p > 3 ∧ e_p > 0.05·|d_gt,p|}``, so D1 ``= D_R / n_R``.

:func:`region_statistics` computes them all in one pass: one ``torch.bincount`` of a small integer code per
pixel and one masked float64 sum per region (docs/evaluation.md, "Speed"). Its predicates are the float64
expressions of :mod:`acfnet.functional.metrics`, so a NaN/inf prediction on a region pixel makes that region's
EPE NaN/inf and counts as "not bad" (every comparison with NaN is False).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch

D1_ABSOLUTE_PX = 3.0
"""KITTI 2015 D1: an outlier's error exceeds 3 px …"""
D1_RELATIVE = 0.05
"""… and 5 % of the true disparity."""

MAX_REGIONS = 8
"""Regions per call (the pixel code holds one membership bit per region)."""


def absolute_error(disp: torch.Tensor, disp_gt: torch.Tensor) -> torch.Tensor:
    """``|d̂ − d_gt|`` in float64, elementwise (any matching shapes, e.g. ``[1, H, W]``)."""
    return (disp.detach().double() - disp_gt.detach().double()).abs()


def bad_pixel_mask(abs_error: torch.Tensor, tau: float) -> torch.Tensor:
    """bool, same shape: the bad-τ predicate ``|e| > τ`` (strict; NaN → False)."""
    return abs_error > tau


def d1_outlier_mask(abs_error: torch.Tensor, disp_gt: torch.Tensor) -> torch.Tensor:
    """bool, same shape: the KITTI 2015 D1 predicate ``|e| > 3 ∧ |e| > 0.05·|d_gt|`` (float64; NaN → False)."""
    return (abs_error > D1_ABSOLUTE_PX) & (abs_error > D1_RELATIVE * disp_gt.detach().double().abs())


@dataclass(frozen=True)
class RegionStatistics:
    """The sums of one region of one image (module docstring): everything its per-image metrics need."""

    num_pixels: int
    """``n_R``: pixels in the region."""
    abs_error_sum: float
    """``S_R = Σ |e|`` (float64; NaN/inf if a region pixel has a non-finite prediction)."""
    num_bad: tuple[int, ...]
    """``B_R(τ)`` for each threshold, in the order the thresholds were given."""
    num_d1: int
    """``D_R``: D1 outliers."""

    def metrics(self, thresholds: Sequence[float], prefix: str = "") -> dict[str, float]:
        """``{prefix}epe``, ``{prefix}bad{τ:g}`` …, ``{prefix}d1`` (NaN for an empty region), in that order."""
        if len(thresholds) != len(self.num_bad):
            raise ValueError(
                f"RegionStatistics.metrics: {len(thresholds)} thresholds for {len(self.num_bad)} bad-pixel counts; "
                "pass the thresholds the statistics were computed with"
            )
        count = self.num_pixels
        if count == 0:
            values = [math.nan] * (len(thresholds) + 2)
        else:
            values = [self.abs_error_sum / count, *(bad / count for bad in self.num_bad), self.num_d1 / count]
        keys = [f"{prefix}epe", *(f"{prefix}bad{tau:g}" for tau in thresholds), f"{prefix}d1"]
        return dict(zip(keys, values))


def region_statistics(
    disp: torch.Tensor,
    disp_gt: torch.Tensor,
    regions: Mapping[str, torch.Tensor],
    thresholds: Sequence[float],
    *,
    abs_error: torch.Tensor | None = None,
) -> dict[str, RegionStatistics]:
    """Per-region sums (module docstring) of one image in one pass.

    ``disp``, ``disp_gt``: disparity maps of the same shape (``[1, H, W]`` or ``[H, W]``; any float dtype,
    evaluated in float64). ``regions``: name → bool mask of that shape (the scored pixels of each region;
    regions may overlap; a region's gt must be finite there, as the benchmark's scoring mask guarantees).
    ``thresholds``: the bad-τ thresholds (any order, duplicates allowed). ``abs_error``: the precomputed
    :func:`absolute_error` map, to share it with other consumers. Returns name → :class:`RegionStatistics`
    in the order of ``regions``. Counts are exact integers; sums are float64 (pairwise ``torch.sum``).
    """
    if disp.shape != disp_gt.shape:
        raise ValueError(f"region_statistics: disp {tuple(disp.shape)} and disp_gt {tuple(disp_gt.shape)} differ")
    names = list(regions)
    if len(names) > MAX_REGIONS:
        raise ValueError(f"region_statistics: at most {MAX_REGIONS} regions per call, got {len(names)}")
    for region_name, mask in regions.items():
        if mask.shape != disp_gt.shape or mask.dtype != torch.bool:
            raise ValueError(
                f"region_statistics: region {region_name!r} must be a bool mask of shape {tuple(disp_gt.shape)}, "
                f"got {mask.dtype} {tuple(mask.shape)}"
            )
    error = absolute_error(disp, disp_gt) if abs_error is None else abs_error
    thresholds = [float(tau) for tau in thresholds]
    levels = sorted(set(thresholds))  # ascending: e > levels[k] implies e > levels[j] for all j < k

    # Pixel code = membership bits (one per region) + 2^R · (d1 + 2 · number of levels exceeded), built in
    # the narrowest integer type that holds it (uint8 for ALL/NOC/OCC with up to 15 thresholds: fast).
    num_combos = 1 << len(names)
    num_codes = num_combos * 2 * (len(levels) + 1)
    code_dtype = torch.uint8 if num_codes <= 256 else torch.int32 if num_codes < 2**31 else torch.int64
    code = torch.zeros(disp_gt.shape, dtype=code_dtype, device=disp_gt.device)
    for tau in levels:
        code += bad_pixel_mask(error, tau).to(code_dtype)
    code *= 2
    code += d1_outlier_mask(error, disp_gt).to(code_dtype)
    code *= num_combos
    for bit, region_name in enumerate(names):
        code += regions[region_name].to(code_dtype) * (1 << bit)
    counts = torch.bincount(code.reshape(-1), minlength=num_codes)
    counts = counts.reshape(len(levels) + 1, 2, num_combos).cpu()
    zero = torch.zeros((), dtype=torch.float64, device=error.device)
    sums = torch.stack([torch.where(regions[n], error, zero).sum() for n in names]) if names else zero.reshape(0)
    sums_list = sums.cpu().tolist()

    per_combo_total = counts.sum(dim=(0, 1)).tolist()
    per_combo_d1 = counts[:, 1, :].sum(dim=0).tolist()
    # at_least[k][c] = pixels of combo c exceeding at least k levels (k = 0 … L)
    at_least = counts.sum(dim=1).flip(0).cumsum(0).flip(0).tolist()
    level_index = {tau: index for index, tau in enumerate(levels)}

    statistics: dict[str, RegionStatistics] = {}
    for bit, region_name in enumerate(names):
        members = [c for c in range(num_combos) if c >> bit & 1]  # counts from .tolist() are Python ints
        statistics[region_name] = RegionStatistics(
            num_pixels=sum(per_combo_total[c] for c in members),
            abs_error_sum=float(sums_list[bit]),
            num_bad=tuple(sum(at_least[level_index[tau] + 1][c] for c in members) for tau in thresholds),
            num_d1=sum(per_combo_d1[c] for c in members),
        )
    return statistics
