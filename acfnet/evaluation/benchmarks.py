"""Benchmark-exact aggregation of the per-pixel metrics of :mod:`acfnet.functional.metrics`.

This module decides **which pixels** are scored and **how images are averaged**, per benchmark protocol
(:data:`PROTOCOLS`); an image's rows come from one pass over its maps
(:func:`acfnet.evaluation.pixel_stats.region_statistics`).

* **pixel-pooled**: ``Σ_images Σ_pixels value / Σ_images n_pixels`` (KITTI 2015's devkit);
* **per-image**: the metric of each image, then the unweighted mean over the images that have at least one
  scored pixel in that region.

The scored ground truth and official averaging of each benchmark, and every key of
:meth:`MetricAccumulator.compute`: docs/evaluation.md, "Metrics". Only per-image scalar rows and per-split
sums are kept, plus the bounded (σ, error) sample of
:class:`~acfnet.evaluation.sparsification.SparsificationAccumulator`.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from acfnet.atomic import atomic_write_json
from acfnet.evaluation.pixel_stats import absolute_error, region_statistics
from acfnet.evaluation.sparsification import (
    DEFAULT_MAX_PIXELS,
    SparsificationAccumulator,
    SparsificationResult,
)
from acfnet.markdown import markdown_table

Averaging = Literal["per_image", "pixel_pooled"]
GtRange = Literal["below_max_disp", "within_max_disp", "all_known"]
REGIONS = ("", "noc/", "occ/")


@dataclass(frozen=True)
class BenchmarkProtocol:
    """How one benchmark scores: which gt counts, the official averaging, thresholds and headline keys."""

    name: str
    averaging: Averaging
    gt_range: GtRange
    """``below_max_disp``: finite and ``0 ≤ d_gt < D``; ``within_max_disp``: ``0 ≤ d_gt ≤ D − 1`` (docs/conventions.md
    validity); ``all_known``: every finite ``d_gt ≥ 0`` whatever D (the benchmark's own devkit)."""
    headline: tuple[tuple[str, str], ...]
    """``(display name, metric key)`` in the order of the paper's tables."""
    thresholds: tuple[float, ...] = (1.0, 2.0, 3.0, 4.0, 5.0)
    aliases: tuple[tuple[str, str], ...] = ()
    """``(alias, metric key)``: the benchmark's own names of official metrics (set when the key was computed)."""


_KITTI_ALIASES = (
    *((f"out_{region}/{tau}px", f"{prefix}bad{tau}") for tau in (2, 3, 4, 5)
      for region, prefix in (("all", ""), ("noc", "noc/"))),
    ("out_all", "bad3"), ("out_noc", "noc/bad3"), ("d1_all", "d1"), ("d1_noc", "noc/d1"),
)


PROTOCOLS: dict[str, BenchmarkProtocol] = {
    "sceneflow": BenchmarkProtocol(
        name="sceneflow",
        averaging="per_image",
        gt_range="below_max_disp",
        headline=tuple((f"{region} {display}", f"{prefix}{key}")
                       for display, key in (("EPE [px]", "epe"), ("3PE [%]", "3pe"))
                       for region, prefix in (("ALL", ""), ("NOC", "noc/"), ("OCC", "occ/"))),
        aliases=tuple((f"{prefix}3pe", f"{prefix}bad3") for prefix in REGIONS),
    ),
    "kitti2015": BenchmarkProtocol(
        name="kitti2015",
        averaging="pixel_pooled",
        gt_range="all_known",
        headline=(
            ("D1-all (All) [%]", "d1_all"),
            ("D1-all (Noc) [%]", "d1_noc"),
            ("EPE (All) [px]", "epe"),
            ("EPE (Noc) [px]", "noc/epe"),
        ),
        aliases=_KITTI_ALIASES,
    ),
    "kitti2012": BenchmarkProtocol(
        name="kitti2012",
        averaging="per_image",
        gt_range="all_known",
        headline=(
            ("EPE (All) [px]", "epe"),
            ("EPE (Noc) [px]", "noc/epe"),
            *((f"{tau}px Out-{region.title()} [%]", f"out_{region}/{tau}px") for tau in (2, 3, 4, 5)
              for region in ("noc", "all")),
        ),
        aliases=_KITTI_ALIASES,
    ),
    "middlebury": BenchmarkProtocol(
        name="middlebury",
        averaging="per_image",
        gt_range="all_known",
        thresholds=(0.5, 1.0, 2.0, 3.0, 4.0, 5.0),
        headline=(("EPE (avgerr) [px]", "epe"), *((f"bad-{tau:g} [%]", f"bad{tau:g}") for tau in (0.5, 1, 2, 4))),
    ),
    "synthetic": BenchmarkProtocol(
        name="synthetic",
        averaging="per_image",
        gt_range="within_max_disp",
        headline=(("EPE [px]", "epe"), ("bad-1 [%]", "bad1"), ("bad-3 [%]", "bad3"), ("D1 [%]", "d1")),
    ),
}
BENCHMARKS = tuple(PROTOCOLS)


def get_protocol(benchmark: str) -> BenchmarkProtocol:
    """The protocol of ``benchmark``; a ValueError names the valid choices."""
    try:
        return PROTOCOLS[benchmark]
    except KeyError:
        raise ValueError(
            f"unknown benchmark {benchmark!r}; use one of {', '.join(BENCHMARKS)} (data.benchmark / "
            "evaluate --benchmark)"
        ) from None


def threshold_name(tau: float) -> str:
    """``bad{τ}`` key of a threshold: 3.0 → ``bad3``, 0.5 → ``bad0.5``."""
    return f"bad{tau:g}"


def _batched(array: np.ndarray | torch.Tensor, name: str) -> torch.Tensor:
    """``array`` ``[H, W]`` or ``[B, H, W]`` as a detached tensor ``[B, H, W]`` (NumPy arrays are not copied)."""
    tensor = array.detach() if isinstance(array, torch.Tensor) else torch.from_numpy(np.ascontiguousarray(array))
    if tensor.dim() == 2:
        return tensor.unsqueeze(0)
    if tensor.dim() == 3:
        return tensor
    raise ValueError(f"MetricAccumulator.update: {name} must be [H, W] or [B, H, W], got {tuple(tensor.shape)}")


class MetricAccumulator:
    """Accumulate per-image metric rows and split-level sums for one benchmark protocol.

    ``MetricAccumulator(benchmark, max_disp)`` with ``benchmark`` in :data:`BENCHMARKS` and ``max_disp``
    the number of disparity candidates D (used by the Scene Flow and synthetic gt ranges).
    ``sparsification_max_pixels`` bounds the pooled (σ, error) sample (None = keep all, exact).
    """

    def __init__(
        self,
        benchmark: str,
        max_disp: int,
        *,
        thresholds: Sequence[float] | None = None,
        sparsification_max_pixels: int | None = DEFAULT_MAX_PIXELS,
        seed: int = 0,
    ) -> None:
        self.protocol = get_protocol(benchmark)
        if max_disp < 1:
            raise ValueError(f"MetricAccumulator(max_disp={max_disp}): need at least one disparity candidate")
        self.benchmark = benchmark
        self.max_disp = int(max_disp)
        self.thresholds = tuple(float(t) for t in (thresholds or self.protocol.thresholds))
        self._rows: dict[str, dict[str, float]] = {}
        self._image_pixels: dict[str, int] = {}  # H·W of each image (for the pooled density)
        self._sparsification = SparsificationAccumulator(sparsification_max_pixels, seed=seed)
        self._has_sigma = False
        self._sparsification_cache: SparsificationResult | None = None

    # ------------------------------------------------------------------ scoring mask
    def scored_mask(self, disp_gt: torch.Tensor) -> torch.Tensor:
        """bool ``[B, H, W]``: pixels whose ground truth this benchmark scores (``BenchmarkProtocol.gt_range``)."""
        known = torch.isfinite(disp_gt) & (disp_gt >= 0)  # NaN compares False, so NaN gt is never scored
        if self.protocol.gt_range == "below_max_disp":
            return known & (disp_gt < self.max_disp)
        if self.protocol.gt_range == "within_max_disp":
            return known & (disp_gt <= self.max_disp - 1)
        return known

    # ------------------------------------------------------------------ update
    def update(
        self,
        pred: np.ndarray | torch.Tensor,
        gt: np.ndarray | torch.Tensor,
        *,
        noc_mask: np.ndarray | torch.Tensor | None = None,
        occ_mask: np.ndarray | torch.Tensor | None = None,
        sigma: np.ndarray | torch.Tensor | None = None,
        name: str | Sequence[str] | None = None,
    ) -> list[dict[str, float]]:
        """Score one image ``[H, W]`` or a batch ``[B, H, W]``; returns the new per-image rows.

        ``pred``/``gt``: disparity (gt NaN = unknown), same shape, already cropped to the original size.
        ``noc_mask``: bool, True = non-occluded (KITTI's ``disp_noc`` support, or the left-right check).
        ``occ_mask``: bool, True = occluded. With only one of the two, the other region is its complement;
        with both (the left-right check gives both, unknown pixels in neither), each defines its region.
        ``sigma``: per-pixel uncertainty (AcfNet's σ) for the pooled sparsification analysis.
        ``name``: a unique sample name (a list of B names for a batch); default ``"{index:06d}"``.
        """
        pred_t = _batched(pred, "pred")
        gt_t = _batched(gt, "gt")
        if pred_t.shape != gt_t.shape:
            raise ValueError(
                f"MetricAccumulator.update: pred {tuple(pred_t.shape)} and gt {tuple(gt_t.shape)} differ; crop "
                "the prediction back to the ground truth's size (undo the test-time padding) first"
            )
        extras: dict[str, torch.Tensor | None] = {}
        for key, value in (("noc_mask", noc_mask), ("occ_mask", occ_mask), ("sigma", sigma)):
            tensor = None if value is None else _batched(value, key).to(gt_t.device)
            if tensor is not None and tensor.shape != gt_t.shape:
                raise ValueError(
                    f"MetricAccumulator.update: {key} {tuple(tensor.shape)} does not match gt {tuple(gt_t.shape)}"
                )
            extras[key] = tensor if tensor is None or key == "sigma" else tensor.bool()
        pred_t = pred_t.to(gt_t.device)
        rows = []
        for index, sample_name in enumerate(self.sample_names(name, gt_t.shape[0])):
            one = {key: None if value is None else value[index : index + 1] for key, value in extras.items()}
            rows.append(self._update_one(pred_t[index : index + 1], gt_t[index : index + 1], name=sample_name, **one))
        return rows

    def sample_names(self, name: str | Sequence[str] | None, batch: int) -> list[str]:
        """The ``batch`` names :meth:`update` scores under: ``name`` checked (one per image, unique in the
        split), or ``"{index:06d}"`` counted from the images scored so far."""
        if name is None:
            names = [f"{len(self._rows) + i:06d}" for i in range(batch)]
        elif isinstance(name, str):
            if batch != 1:
                raise ValueError(f"MetricAccumulator.update: one name {name!r} for a batch of {batch}")
            names = [name]
        else:
            names = [str(n) for n in name]
            if len(names) != batch:
                raise ValueError(f"MetricAccumulator.update: {len(names)} names for a batch of {batch}")
        for n in names:
            if n in self._rows or names.count(n) > 1:
                raise ValueError(
                    f"MetricAccumulator.update: sample name {n!r} was scored twice; sample names must be "
                    "unique within a split (check the split list for duplicates)"
                )
        return names

    def _update_one(
        self,
        pred: torch.Tensor,
        gt: torch.Tensor,
        *,
        noc_mask: torch.Tensor | None,
        occ_mask: torch.Tensor | None,
        sigma: torch.Tensor | None,
        name: str,
    ) -> dict[str, float]:
        scored = self.scored_mask(gt)
        regions: dict[str, torch.Tensor] = {"": scored}
        if noc_mask is not None or occ_mask is not None:
            regions["noc/"] = scored & (noc_mask if noc_mask is not None else ~occ_mask)
            regions["occ/"] = scored & (occ_mask if occ_mask is not None else ~noc_mask)
        error = absolute_error(pred, gt)  # float64 [1, H, W], shared with the sparsification pairs
        counts, metrics = self._region_metrics(pred, gt, regions, error)

        row = {**metrics, "num_pixels": float(counts[""]), "density": counts[""] / float(gt.numel())}
        row.update({f"{prefix}num_pixels": float(count) for prefix, count in counts.items() if prefix})  # noc/, occ/
        self._rows[name] = row
        self._image_pixels[name] = int(gt.numel())

        if sigma is not None and counts[""] > 0:
            self._has_sigma = True
            self._sparsification_cache = None
            # masked_select = error[scored] (same row-major order), faster than boolean indexing on CPU
            self._sparsification.update(torch.masked_select(error, scored), torch.masked_select(sigma, scored))
        return row

    def _region_metrics(
        self, pred: torch.Tensor, gt: torch.Tensor, regions: Mapping[str, torch.Tensor], error: torch.Tensor
    ) -> tuple[dict[str, int], dict[str, float]]:
        """Pixel counts per region and the row's metrics ``{prefix}epe``, ``{prefix}bad{τ}`` …, ``{prefix}d1``
        for every non-empty region, from one pass over the ``[1, H, W]`` maps (:mod:`.pixel_stats`)."""
        statistics = region_statistics(pred, gt, regions, self.thresholds, abs_error=error)
        counts = {prefix: stats.num_pixels for prefix, stats in statistics.items()}
        metrics: dict[str, float] = {}
        for prefix, stats in statistics.items():
            if stats.num_pixels > 0:
                metrics.update(stats.metrics(self.thresholds, prefix))
        return counts, metrics

    # ------------------------------------------------------------------ results
    @property
    def num_images(self) -> int:
        return len(self._rows)

    def per_sample(self) -> dict[str, dict[str, float]]:
        """Per-image rows ``name → {metric: value}`` (the metrics of that image alone; regions it lacks are
        absent), in update order."""
        return {name: dict(row) for name, row in self._rows.items()}

    def metric_names(self) -> list[str]:
        """Per-image metric keys (without averaging suffix) in a stable order."""
        base = ["epe", *(threshold_name(t) for t in self.thresholds), "d1"]
        return [f"{prefix}{metric}" for prefix in REGIONS for metric in base]

    def compute(self) -> dict[str, float]:
        """The split's metrics (flat ``str → float``; keys: docs/evaluation.md). NaN where undefined."""
        rows = list(self._rows.values())
        results: dict[str, float] = {"num_images": float(len(rows))}
        for key in self.metric_names():
            prefix = key.rsplit("/", 1)[0] + "/" if "/" in key else ""
            count_key = f"{prefix}num_pixels"
            present = [row for row in rows if key in row]
            if not present and prefix:
                continue  # no image had this region
            total = sum(row[count_key] for row in present)
            results[f"{key}/per_image"] = float(np.mean([row[key] for row in present])) if present else math.nan
            results[f"{key}/pixel_pooled"] = (
                sum(row[key] * row[count_key] for row in present) / total if total > 0 else math.nan
            )
            results[key] = results[f"{key}/{self.protocol.averaging}"]

        total_pixels = sum(self._image_pixels.values())
        results["density/per_image"] = float(np.mean([row["density"] for row in rows])) if rows else math.nan
        results["density/pixel_pooled"] = (
            sum(row["num_pixels"] for row in rows) / total_pixels if total_pixels > 0 else math.nan
        )
        results["density"] = results[f"density/{self.protocol.averaging}"]
        results["num_pixels"] = float(sum(row["num_pixels"] for row in rows))
        if any("noc/num_pixels" in row for row in rows):
            for key in ("noc/num_pixels", "occ/num_pixels"):
                results[key] = sum(row.get(key, 0.0) for row in rows)
            known = results["noc/num_pixels"] + results["occ/num_pixels"]
            results["occ/share"] = results["occ/num_pixels"] / known if known > 0 else math.nan
        results.update(self._aliases(results))
        if self._has_sigma:
            results.update(self.sparsification().as_metrics())
        return results

    def _aliases(self, results: Mapping[str, float]) -> dict[str, float]:
        return {alias: results[key] for alias, key in self.protocol.aliases if key in results}

    def sparsification(self) -> SparsificationResult:
        """Pooled sparsification analysis of every scored pixel with a σ (raises if no σ was given)."""
        if not self._has_sigma:
            raise ValueError("MetricAccumulator.sparsification: no sigma map was passed to update()")
        if self._sparsification_cache is None:  # sorting a 2M-pair sample takes seconds: compute once
            self._sparsification_cache = self._sparsification.compute()
        return self._sparsification_cache

    def sigma_sample(self) -> np.ndarray:
        """The pooled uniform sample of σ over scored pixels (for the σ histogram, Fig. 7)."""
        return self._sparsification.pairs()[1]

    def to_json_dict(self) -> dict[str, object]:
        """Everything for ``results.json``: protocol, metrics, per-sample rows, sparsification curves."""
        return {
            "benchmark": self.benchmark,
            "max_disp": self.max_disp,
            "official_averaging": self.protocol.averaging,
            "scored_ground_truth": self.protocol.gt_range,
            "metrics": self.compute(),
            "per_sample": self.per_sample(),
            "sparsification": self.sparsification().as_dict() if self._has_sigma else None,
        }


# ---------------------------------------------------------------------- reporting
_RATE_PREFIXES = ("bad", "d1", "3pe", "out_noc", "out_all", "density", "share")


def _format_value(key: str, value: float) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "n/a"
    if key == "num_images" or key.endswith(("num_pixels", "num_pixels_seen")):
        return f"{int(value):d}"
    if any(part.startswith(_RATE_PREFIXES) for part in key.split("/")) or "fraction_to_halve" in key:
        return f"{100.0 * value:.2f} %"
    return f"{value:.4f}"


def format_table(results: Mapping[str, object], *, benchmark: str | None = None, title: str | None = None) -> str:
    """Markdown report of a metrics dict (the output of :meth:`MetricAccumulator.compute`, or a dict with a
    ``"metrics"`` entry such as :meth:`MetricAccumulator.to_json_dict`).

    With ``benchmark`` known (argument or the dict's ``"benchmark"``) the headline table of the paper comes
    first, and every table states the official averaging. Rates are shown in %, EPE in px.
    """
    metrics = results.get("metrics", results)
    if not isinstance(metrics, Mapping):
        raise ValueError("format_table: expected a flat metrics dict or a dict with a 'metrics' mapping")
    benchmark = benchmark or (results.get("benchmark") if isinstance(results.get("benchmark"), str) else None)
    protocol = get_protocol(benchmark) if benchmark else None
    lines: list[str] = []
    if title:
        lines += [f"## {title}", ""]
    if protocol is not None:
        lines += [
            f"Benchmark **{protocol.name}** — official averaging: **{protocol.averaging.replace('_', '-')}**; "
            f"scored ground truth: `{protocol.gt_range}`; images: {int(metrics.get('num_images', 0))}.",
            "",
        ]
        lines += _table(("metric", "value", "averaging"), [
            (display, _format_value(key, metrics[key]), protocol.averaging)
            for display, key in protocol.headline if key in metrics
        ])
    base_keys = [k[: -len("/per_image")] for k in metrics if isinstance(k, str) and k.endswith("/per_image")]
    if base_keys:
        suffixes = ("", "/per_image", "/pixel_pooled")
        lines += _table(("metric", "official", "per-image", "pixel-pooled"), [
            (key, *(_format_value(key, metrics.get(key + suffix, math.nan)) for suffix in suffixes))
            for key in base_keys
        ])
    other = [(k, _format_value(k, float(v))) for k, v in metrics.items() if isinstance(k, str)
             and isinstance(v, (int, float)) and not k.endswith(("/per_image", "/pixel_pooled")) and k not in base_keys]
    if other:
        lines += _table(("quantity", "value"), other)
    return "\n".join(lines)


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    return [markdown_table(header, rows), ""]  # a blank line after each table


def _json_ready(value: object) -> object:
    """Convert numpy / torch scalars and arrays to JSON types; NaN and ±inf become ``null``."""
    if isinstance(value, Mapping):
        return {str(k): _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    if isinstance(value, torch.Tensor):
        return _json_ready(value.detach().cpu().tolist())
    if isinstance(value, (np.ndarray, np.generic)):  # NumPy arrays and scalars → Python lists and numbers
        return _json_ready(value.tolist())
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Path):
        return str(value)
    return value


def write_json(results: Mapping[str, object], path: str | os.PathLike[str]) -> Path:
    """Write ``results`` as strict JSON (NaN → null), atomically (temporary file + rename). Returns the path."""
    return atomic_write_json(path, _json_ready(results), allow_nan=False)
