"""The torch functional layer: the same names and meaning as the NumPy oracle :mod:`acfnet.reference`.

CPU and CUDA; float64 and float32; bf16/fp16 inputs are computed in float32 with autocast off inside.
Layouts: cost ``[B, D, H, W]``; disparity / confidence / σ ``[B, H, W]``.
"""

from acfnet.functional.disparity import soft_argmin, valid_mask
from acfnet.functional.fused_loss import fused_output_loss
from acfnet.functional.hyper import max_focal_weight, validate_loss_hyperparameters
from acfnet.functional.labels import adaptive_sigma, unimodal_labels
from acfnet.functional.losses import (
    confidence_loss,
    multi_level_loss,
    output_loss,
    smooth_l1_loss,
    stereo_focal_loss,
    stereo_focal_loss_composed,
)
from acfnet.functional.metrics import bad_pixel_rate, d1_rate, epe

__all__ = [
    "adaptive_sigma",
    "bad_pixel_rate",
    "confidence_loss",
    "d1_rate",
    "epe",
    "fused_output_loss",
    "max_focal_weight",
    "multi_level_loss",
    "output_loss",
    "smooth_l1_loss",
    "soft_argmin",
    "stereo_focal_loss",
    "stereo_focal_loss_composed",
    "unimodal_labels",
    "valid_mask",
    "validate_loss_hyperparameters",
]
