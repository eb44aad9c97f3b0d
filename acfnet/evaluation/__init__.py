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

__getattr__, __all__ = lazy_exports(__name__, {
    "benchmarks": ("BENCHMARKS", "PROTOCOLS", "BenchmarkProtocol", "MetricAccumulator", "format_table", "get_protocol",
                   "write_json"),
    "colormaps": ("disp_error_image", "disp_to_color"),
    "occlusion": ("OcclusionMasks", "occlusion_from_disparities", "occlusion_from_disparities_np",
                  "occlusion_from_disparities_torch"),
    "run": ("PER_SAMPLE_KEY", "evaluate_model"),
    "sparsification": ("SparsificationAccumulator", "SparsificationCurve", "SparsificationResult", "area_between",
                       "fraction_to_halve_epe", "oracle_curve", "random_curve", "sparsification",
                       "sparsification_curve"),
})
