"""acfnet.models: PSMNet / GC-Net stereo networks with the AcfNet heads (see docs/model.md).

``build_model(ModelConfig(...)) -> StereoModel``; ``model(left, right)`` returns the per-output dicts of
``docs/architecture.md``. Importing this package imports torch only, and only on first use of a name below:
reading :mod:`acfnet.models.config` (a sweep's ``--dry-run`` does) imports no torch.
"""

from acfnet.lazy import lazy_exports

__getattr__, __all__ = lazy_exports(__name__, {
    "config": ("ModelConfig",),
    "stereo": ("StereoModel", "build_model", "count_parameters", "prepare_model"),
})
