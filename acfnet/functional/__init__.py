"""The torch functional layer: the same names and meaning as the NumPy oracle :mod:`acfnet.reference`.

CPU and CUDA; float64 and float32; bf16/fp16 inputs are computed in float32 with autocast off inside.
Layouts: cost ``[B, D, H, W]``; disparity / confidence / σ ``[B, H, W]``. The training objective built from
these (Eq. 7 fused, the level sum, σ from the logit) is :mod:`acfnet.objective`; the plain compositions used
as test references are :mod:`acfnet.reference.torch_composed`.
"""

from acfnet.functional.disparity import soft_argmin, valid_mask
from acfnet.functional.hyper import max_focal_weight, validate_loss_hyperparameters
from acfnet.functional.labels import adaptive_sigma, unimodal_labels
from acfnet.functional.losses import confidence_loss, smooth_l1_loss, stereo_focal_loss
from acfnet.functional.metrics import bad_pixel_rate, d1_rate, epe

__all__ = [
    "adaptive_sigma",
    "bad_pixel_rate",
    "confidence_loss",
    "d1_rate",
    "epe",
    "max_focal_weight",
    "smooth_l1_loss",
    "soft_argmin",
    "stereo_focal_loss",
    "unimodal_labels",
    "valid_mask",
    "validate_loss_hyperparameters",
]
