"""acfnet.evaluation — benchmark-exact metrics, occlusion, sparsification, KITTI colour maps, the paper's plots.

* :mod:`~acfnet.evaluation.benchmarks`: :class:`MetricAccumulator` (per-image rows, pixel-pooled and per-image
  averages, the official one per benchmark), :func:`format_table`, :func:`write_json`.
* :mod:`~acfnet.evaluation.occlusion`: the left-right check of docs/conventions.md (NumPy and torch).
* :mod:`~acfnet.evaluation.sparsification`: σ / oracle / random curves, AUSE, the share that halves the EPE.
* :mod:`~acfnet.evaluation.colormaps`: the KITTI devkit's disparity and error colour maps.
* :mod:`~acfnet.evaluation.plots`: Fig. 1, 7, 8, 9 as PNGs (matplotlib is imported only when plotting).
* :mod:`~acfnet.evaluation.run`: :func:`evaluate_model` over a DataLoader.

See docs/evaluation.md for every definition. The names below are imported on first use, except
:func:`~acfnet.evaluation.sparsification.sparsification`: its module has the same name, and importing that
module (``benchmarks`` does) sets the package attribute to the module, which would hide the function.
"""

from acfnet.evaluation.sparsification import sparsification as sparsification
from acfnet.lazy import lazy_exports

_EXPORTS = {
    "BENCHMARKS": "acfnet.evaluation.benchmarks",
    "PROTOCOLS": "acfnet.evaluation.benchmarks",
    "BenchmarkProtocol": "acfnet.evaluation.benchmarks",
    "MetricAccumulator": "acfnet.evaluation.benchmarks",
    "format_table": "acfnet.evaluation.benchmarks",
    "get_protocol": "acfnet.evaluation.benchmarks",
    "write_json": "acfnet.evaluation.benchmarks",
    "disp_error_image": "acfnet.evaluation.colormaps",
    "disp_to_color": "acfnet.evaluation.colormaps",
    "OcclusionMasks": "acfnet.evaluation.occlusion",
    "occlusion_from_disparities": "acfnet.evaluation.occlusion",
    "occlusion_from_disparities_np": "acfnet.evaluation.occlusion",
    "occlusion_from_disparities_torch": "acfnet.evaluation.occlusion",
    "PER_SAMPLE_KEY": "acfnet.evaluation.run",
    "evaluate_model": "acfnet.evaluation.run",
    "SparsificationAccumulator": "acfnet.evaluation.sparsification",
    "SparsificationCurve": "acfnet.evaluation.sparsification",
    "SparsificationResult": "acfnet.evaluation.sparsification",
    "area_between": "acfnet.evaluation.sparsification",
    "fraction_to_halve_epe": "acfnet.evaluation.sparsification",
    "oracle_curve": "acfnet.evaluation.sparsification",
    "random_curve": "acfnet.evaluation.sparsification",
    "sparsification": "acfnet.evaluation.sparsification",
    "sparsification_curve": "acfnet.evaluation.sparsification",
}


__getattr__, __all__ = lazy_exports(__name__, _EXPORTS)
