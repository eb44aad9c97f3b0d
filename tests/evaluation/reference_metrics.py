"""Test reference for the benchmark aggregation: the direct per-(region, metric) path, the code before the
one-pass :mod:`acfnet.evaluation.pixel_stats` rewrite. Not production code; the tests compare against it."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch

from acfnet.evaluation.benchmarks import threshold_name
from acfnet.functional.metrics import bad_pixel_rate, d1_rate, epe


def reference_region_metrics(
    pred: torch.Tensor, gt: torch.Tensor, regions: Mapping[str, torch.Tensor], thresholds: Sequence[float]
) -> tuple[dict[str, int], dict[str, float]]:
    """The direct (slow) path: one :mod:`acfnet.functional.metrics` call per (region, metric) on the
    boolean-indexed region. Kept as the reference that :meth:`MetricAccumulator._region_metrics` (one pass,
    :mod:`acfnet.evaluation.pixel_stats`) is tested against; same return values."""
    counts = {prefix: int(mask.sum().item()) for prefix, mask in regions.items()}
    keys: list[str] = []
    values: list[torch.Tensor] = []
    for prefix, mask in regions.items():
        if counts[prefix] == 0:
            continue
        region_pred, region_gt = pred[mask], gt[mask]
        everything = torch.ones_like(region_gt, dtype=torch.bool)
        keys.append(f"{prefix}epe")
        values.append(epe(region_pred, region_gt, everything))
        for tau in thresholds:
            keys.append(f"{prefix}{threshold_name(tau)}")
            values.append(bad_pixel_rate(region_pred, region_gt, everything, tau))
        keys.append(f"{prefix}d1")
        values.append(d1_rate(region_pred, region_gt, everything))
    metric_values = torch.stack([v.to(torch.float64) for v in values]).cpu().tolist() if values else []
    return counts, dict(zip(keys, metric_values))
