"""Validation of the loss hyper-parameters, accepting torch dtypes; the rules live in the oracle
(:func:`acfnet.reference.hyper.validate_loss_hyperparameters`) so there is one source of truth."""

from __future__ import annotations

import torch

from acfnet.reference.hyper import max_focal_weight
from acfnet.reference.hyper import validate_loss_hyperparameters as _validate

__all__ = ["max_focal_weight", "validate_loss_hyperparameters"]


def validate_loss_hyperparameters(
    *,
    sigma: float | None = None,
    s: float | None = None,
    eps: float | None = None,
    alpha: float | None = None,
    max_disp: int = 192,
    dtype: torch.dtype | str = torch.float32,
    prefix: str = "loss",
) -> None:
    """Raise :class:`acfnet.errors.ConfigError` for σ ≤ 0, ε ≤ 0, s < 0, α < 0 or a focal weight that
    overflows ``dtype`` (bf16/fp16 losses are computed in float32, so those are checked as float32)."""
    if isinstance(dtype, torch.dtype):
        dtype = "float64" if dtype == torch.float64 else "float32"
    _validate(sigma=sigma, s=s, eps=eps, alpha=alpha, max_disp=max_disp, dtype=dtype, prefix=prefix)
