"""The NumPy oracle: float64, plain, obviously right.

Every function here is the executable form of one rule of docs/conventions.md (or one equation of the paper); the torch
code in :mod:`acfnet.functional` has the same names and must agree with these to 1e-10 (float64).
Layouts: cost volumes ``[B, D, H, W]``; disparity, confidence and σ maps ``[B, H, W]``.
"""

from acfnet.reference.disparity import soft_argmin, valid_mask
from acfnet.reference.hyper import max_focal_weight, validate_loss_hyperparameters
from acfnet.reference.labels import adaptive_sigma, unimodal_labels
from acfnet.reference.losses import (
    confidence_loss,
    multi_level_loss,
    output_loss,
    smooth_l1_loss,
    stereo_focal_loss,
)
from acfnet.reference.metrics import bad_pixel_rate, d1_rate, epe

__all__ = [
    "adaptive_sigma",
    "bad_pixel_rate",
    "confidence_loss",
    "d1_rate",
    "epe",
    "max_focal_weight",
    "multi_level_loss",
    "output_loss",
    "smooth_l1_loss",
    "soft_argmin",
    "stereo_focal_loss",
    "unimodal_labels",
    "valid_mask",
    "validate_loss_hyperparameters",
]
