"""acfnet.models: PSMNet / GC-Net stereo networks with the AcfNet heads (see docs/model.md).

``build_model(ModelConfig(...)) -> StereoModel``; ``model(left, right)`` returns the per-output dicts of
``docs/architecture.md``. Importing this package imports torch only.
"""

from acfnet.models.config import ModelConfig
from acfnet.models.stereo import StereoModel, build_model, count_parameters, prepare_model

__all__ = ["ModelConfig", "StereoModel", "build_model", "count_parameters", "prepare_model"]
