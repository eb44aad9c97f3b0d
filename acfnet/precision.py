"""Numeric precision: one switch (``fp32`` | ``bf16`` | ``fp16``) turned into an autocast context.

bf16 autocast works on CPU and CUDA; fp16 autocast only on CUDA (on CPU it is refused with a clear error).
Losses and the soft argmin always run in float32 whatever the precision (see ``acfnet.functional``).
"""

from __future__ import annotations

import contextlib

import torch

from acfnet.config import PRECISIONS
from acfnet.errors import ConfigError


def check_precision(precision: str, device_type: str, key: str = "train.precision") -> None:
    """Raise ConfigError if ``precision`` is unknown or unsupported on ``device_type``."""
    if precision not in PRECISIONS:
        raise ConfigError(key, f"unknown precision {precision!r}; use one of {', '.join(PRECISIONS)}")
    if precision == "fp16" and device_type != "cuda":
        raise ConfigError(key, "fp16 autocast needs CUDA; on CPU use 'bf16' (fast on AMX/AVX-512) or 'fp32'")


def autocast(precision: str, device_type: str) -> contextlib.AbstractContextManager[object]:
    """Context manager: autocast to bf16/fp16 on ``device_type`` (``cpu`` | ``cuda``), or nothing for fp32."""
    check_precision(precision, device_type)
    if precision == "fp32":
        return contextlib.nullcontext()
    return torch.autocast(device_type=device_type, dtype={"bf16": torch.bfloat16, "fp16": torch.float16}[precision])
