"""σ from the CENet's logit (Eq. 5): ``σ = s·(1 − sigmoid(logit)) + ε``, the one place that computes it.

The model's heads (the reported ``sigma`` map) and the objective (the σ the focal loss is trained with) both
call :func:`sigma_from_logit`, with ``s`` and ``eps`` of :class:`acfnet.objective.config.LossConfig`
(the model is built with the same values, see :func:`acfnet.models.stereo.build_model`).
"""

from __future__ import annotations

import torch

from acfnet.functional._precision import compute_dtype, no_autocast, upcast
from acfnet.functional.labels import adaptive_sigma


def sigma_from_logit(confidence_logit: torch.Tensor, s: float, eps: float) -> torch.Tensor:
    """Eq. 5 on a logit ``[B, H, W]`` → σ ``[B, H, W]`` in ``[ε, s + ε]``; not detached (the focal loss trains
    the CENet through σ). Computed in float32 with autocast off (float64 stays float64)."""
    with no_autocast(confidence_logit.device.type):
        logit = upcast(confidence_logit, compute_dtype(confidence_logit))
        return adaptive_sigma(torch.sigmoid(logit), s, eps)
