"""Validation of the loss hyper-parameters (σ, s, ε, α) before anything runs.

The stereo focal weight ``(1 − P(d))^(−α)`` is largest at the label's peak. For a unimodal label with
``q = exp(−1/σ)`` the peak is highest when ``d_gt`` is an integer at the border of the range (one-sided
tail), where ``1 − P_peak = q (1 − q^(D−1)) / (1 − q^D)`` — so the largest weight is that to the power −α,
about ``exp(α / σ)``. If it comes within ``headroom`` of the dtype's largest value the loss would overflow to
inf/NaN at some step; we refuse such settings at configuration time.
"""

from __future__ import annotations

import math

import numpy as np

from acfnet.errors import ConfigError

#: orders of magnitude kept free below the dtype's max for the sums over D and pixels and the CE factor.
DEFAULT_HEADROOM = 1e10


def max_focal_weight(sigma_min: float, alpha: float, max_disp: int = 192) -> float:
    """The largest focal weight ``(1 − P_peak)^(−α)`` any pixel can get with σ ≥ ``sigma_min`` (may be inf)."""
    log_q = -1.0 / sigma_min
    # log(1 - P_peak) = log q + log(1 - q^(D-1)) - log(1 - q^D), computed without underflow.
    log_one_minus_peak = log_q + math.log1p(-math.exp(log_q * (max_disp - 1))) - math.log1p(
        -math.exp(log_q * max_disp)
    )
    log_w = -alpha * log_one_minus_peak
    return math.inf if log_w > 709.0 else math.exp(log_w)


def validate_loss_hyperparameters(
    *,
    sigma: float | None = None,
    s: float | None = None,
    eps: float | None = None,
    alpha: float | None = None,
    max_disp: int = 192,
    dtype: str | np.dtype = "float32",
    prefix: str = "loss",
    headroom: float = DEFAULT_HEADROOM,
) -> None:
    """Raise :class:`ConfigError` naming the key if a value is invalid or its focal weight overflows ``dtype``.

    Rules: ``sigma > 0``, ``eps > 0``, ``s >= 0``, ``alpha >= 0``, all finite; and the largest focal weight
    (with σ_min = ``sigma``, or ``eps`` for the adaptive σ ∈ [ε, s + ε]) times ``headroom`` must stay below
    the largest finite value of ``dtype`` (float32 by default: the loss is computed in float32 at least).
    """
    values = {"sigma": sigma, "s": s, "eps": eps, "alpha": alpha}
    for name, value in values.items():
        if value is None:
            continue
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ConfigError(f"{prefix}.{name}", f"must be a finite number, got {value!r}")
    if sigma is not None and sigma <= 0:
        raise ConfigError(f"{prefix}.sigma", f"σ must be > 0, got {sigma}")
    if eps is not None and eps <= 0:
        raise ConfigError(f"{prefix}.eps", f"ε must be > 0 (it bounds σ from below), got {eps}")
    if s is not None and s < 0:
        raise ConfigError(f"{prefix}.s", f"s must be >= 0, got {s}")
    if alpha is not None and alpha < 0:
        raise ConfigError(f"{prefix}.alpha", f"α must be >= 0 (0 = cross-entropy), got {alpha}")
    if alpha is None or alpha == 0:
        return
    limit = float(np.finfo(np.dtype(dtype)).max) / headroom
    for name, sigma_min in (("sigma", sigma), ("eps", eps)):
        if sigma_min is None:
            continue
        weight = max_focal_weight(sigma_min, alpha, max_disp)
        if weight > limit:
            safe = 1.0 / (-math.log(limit ** (-1.0 / alpha)))
            raise ConfigError(
                f"{prefix}.{name}",
                f"with alpha={alpha} the stereo focal weight (1 - P)^(-alpha) reaches {weight:.3g} for "
                f"{name}={sigma_min}, which overflows {np.dtype(dtype).name} (max {limit:.3g} with headroom); "
                f"use {name} >= {safe:.3g} or a smaller alpha",
            )
