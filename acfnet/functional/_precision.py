"""Helpers that run the numerically sensitive math in float32 (or float64) whatever the input dtype."""

from __future__ import annotations

import contextlib

import torch


def compute_dtype(*tensors: torch.Tensor) -> torch.dtype:
    """float64 if any input is float64, else float32 (bf16/fp16 inputs are computed in float32)."""
    return torch.float64 if any(t.dtype == torch.float64 for t in tensors) else torch.float32


def upcast(t: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """``t`` in ``dtype`` (no copy when it already is)."""
    return t if t.dtype == dtype else t.to(dtype)


def no_autocast(device_type: str) -> contextlib.AbstractContextManager[object]:
    """Disable autocast inside: the losses and the soft argmin are computed in float32 (docs/conventions.md)."""
    if torch.is_autocast_enabled(device_type):
        return torch.autocast(device_type=device_type, enabled=False)
    return contextlib.nullcontext()
