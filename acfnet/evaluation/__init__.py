"""acfnet.evaluation — benchmark-exact metrics, occlusion, sparsification, KITTI colour maps, the paper's plots.

* :mod:`~acfnet.evaluation.benchmarks`: :class:`MetricAccumulator` (per-image rows, pixel-pooled and per-image
  averages, the official one per benchmark), :func:`format_table`, :func:`write_json`.
* :mod:`~acfnet.evaluation.occlusion`: the left-right check of docs/conventions.md (NumPy and torch).
* :mod:`~acfnet.evaluation.sparsification`: σ / oracle / random curves, AUSE, the share that halves the EPE.
* :mod:`~acfnet.evaluation.colormaps`: the KITTI devkit's disparity and error colour maps.
* :mod:`~acfnet.evaluation.plots`: Fig. 1, 7, 8, 9 as PNGs (matplotlib is imported only when plotting).
* :mod:`~acfnet.evaluation.run`: :func:`evaluate_model` over a DataLoader.

See docs/evaluation.md for every definition.
"""

from acfnet.evaluation.benchmarks import (
    BENCHMARKS,
    PROTOCOLS,
    BenchmarkProtocol,
    MetricAccumulator,
    format_table,
    get_protocol,
    write_json,
)
from acfnet.evaluation.colormaps import disp_error_image, disp_to_color
from acfnet.evaluation.occlusion import (
    OcclusionMasks,
    occlusion_from_disparities,
    occlusion_from_disparities_np,
    occlusion_from_disparities_torch,
)
from acfnet.evaluation.run import PER_SAMPLE_KEY, evaluate_model
from acfnet.evaluation.sparsification import (
    SparsificationAccumulator,
    SparsificationCurve,
    SparsificationResult,
    ause,
    fraction_to_halve_epe,
    oracle_curve,
    random_curve,
    sparsification,
    sparsification_curve,
)

__all__ = [
    "BENCHMARKS",
    "PER_SAMPLE_KEY",
    "PROTOCOLS",
    "BenchmarkProtocol",
    "MetricAccumulator",
    "OcclusionMasks",
    "SparsificationAccumulator",
    "SparsificationCurve",
    "SparsificationResult",
    "ause",
    "disp_error_image",
    "disp_to_color",
    "evaluate_model",
    "format_table",
    "fraction_to_halve_epe",
    "get_protocol",
    "occlusion_from_disparities",
    "occlusion_from_disparities_np",
    "occlusion_from_disparities_torch",
    "oracle_curve",
    "random_curve",
    "sparsification",
    "sparsification_curve",
    "write_json",
]
