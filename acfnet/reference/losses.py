"""The losses of the paper in NumPy float64: stereo focal (Eq. 6), smooth L1 (Eq. 2–3), confidence (Eq. 8),
the per-output total (Eq. 7) and the three-level weighted sum (docs/conventions.md "Losses").

Every loss is a mean over the valid pixels of the whole batch (``valid_mask``); with no valid pixel it is 0.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from acfnet.reference.disparity import log_softmax, soft_argmin, valid_mask
from acfnet.reference.labels import adaptive_sigma, unimodal_labels


def one_minus(prob: np.ndarray) -> np.ndarray:
    """``1 − P(d)`` computed as ``Σ_{d' ≠ d} P(d')`` along axis 1, so a peak near 1 does not cancel."""
    out = np.empty_like(prob)
    for d in range(prob.shape[1]):
        out[:, d] = prob[:, :d].sum(axis=1) + prob[:, d + 1 :].sum(axis=1)
    return out


def stereo_focal_loss(
    cost: np.ndarray,
    disp_gt: np.ndarray,
    sigma: float | np.ndarray,
    alpha: float,
    mask: np.ndarray | None = None,
) -> float:
    """Eq. 6: ``L_SF = 1/|P| Σ_p Σ_d (1 − P_p(d))^(−α) · (−P_p(d) · log P̂_p(d))``.

    Args:
        cost: ``[B, D, H, W]`` cost volume; ``P̂ = softmax_d(−cost)``.
        disp_gt: ``[B, H, W]``, NaN = unknown.
        sigma: scalar or ``[B, H, W]`` σ of the unimodal labels (Eq. 4).
        alpha: focusing parameter ``α ≥ 0`` (0 = cross-entropy).
        mask: optional extra boolean ``[B, H, W]``.
    """
    cost = np.asarray(cost, dtype=np.float64)
    max_disp = cost.shape[1]
    valid = valid_mask(disp_gt, max_disp, mask)
    n = int(valid.sum())
    if n == 0:
        return 0.0
    labels = unimodal_labels(disp_gt, sigma, max_disp)
    log_prob = log_softmax(-cost, axis=1)
    # Invalid pixels have all-zero labels (weight 0^-α = inf); they are dropped before the sum.
    with np.errstate(divide="ignore", invalid="ignore"):
        weight = one_minus(labels) ** (-alpha)
        per_pixel = (weight * (-labels * log_prob)).sum(axis=1)
    return float(per_pixel[valid].sum() / n)


def smooth_l1(x: np.ndarray) -> np.ndarray:
    """Eq. 3 (β = 1): ``0.5 x²`` if ``|x| < 1`` else ``|x| − 0.5``."""
    ax = np.abs(x)
    return np.where(ax < 1.0, 0.5 * x * x, ax - 0.5)


def smooth_l1_loss(
    disp: np.ndarray, disp_gt: np.ndarray, max_disp: int, mask: np.ndarray | None = None
) -> float:
    """Eq. 2: mean over valid pixels of ``smooth_L1(d_gt − d̂)``; ``disp``, ``disp_gt``: ``[B, H, W]``."""
    valid = valid_mask(disp_gt, max_disp, mask)
    if not valid.any():
        return 0.0
    diff = np.asarray(disp, dtype=np.float64)[valid] - np.asarray(disp_gt, dtype=np.float64)[valid]
    return float(smooth_l1(diff).mean())


def log_sigmoid(x: np.ndarray) -> np.ndarray:
    """``log(sigmoid(x))`` without overflow."""
    x = np.asarray(x, dtype=np.float64)
    return np.minimum(x, 0.0) - np.log1p(np.exp(-np.abs(x)))


def confidence_loss(
    confidence_logit: np.ndarray, disp_gt: np.ndarray, max_disp: int, mask: np.ndarray | None = None
) -> float:
    """Eq. 8: mean over valid pixels of ``−log f_p`` with ``f = sigmoid(logit)``; logit ``[B, H, W]``."""
    valid = valid_mask(disp_gt, max_disp, mask)
    if not valid.any():
        return 0.0
    return float(-log_sigmoid(confidence_logit)[valid].mean())


def output_loss(
    cost: np.ndarray,
    disp_gt: np.ndarray,
    *,
    variant: str,
    alpha: float,
    sigma: float = 1.2,
    s: float = 1.0,
    eps: float = 1.0,
    lambda_reg: float = 0.1,
    lambda_conf: float = 8.0,
    confidence_logit: np.ndarray | None = None,
    disp: np.ndarray | None = None,
    mask: np.ndarray | None = None,
) -> dict[str, float]:
    """Eq. 7 for one output: ``L_SF + λ_reg · L_reg + λ_conf · L_conf``.

    ``variant`` is ``"adaptive"`` (σ from the confidence logit, Eq. 5), ``"uniform"`` (fixed ``sigma``, no
    confidence term) or ``"baseline"`` (PSMNet: smooth L1 only, weight 1). ``disp`` defaults to the soft
    argmin of ``cost``. Returns the terms (``focal``, ``reg``, ``conf`` where they apply) and ``total``.
    """
    max_disp = np.asarray(cost).shape[1]
    disp = soft_argmin(cost) if disp is None else disp
    reg = smooth_l1_loss(disp, disp_gt, max_disp, mask)
    if variant == "baseline":
        return {"reg": reg, "total": reg}
    terms: dict[str, float] = {"reg": reg}
    if variant == "adaptive":
        if confidence_logit is None:
            raise ValueError("variant 'adaptive' needs confidence_logit")
        confidence = 1.0 / (1.0 + np.exp(-np.asarray(confidence_logit, dtype=np.float64)))
        sig: float | np.ndarray = adaptive_sigma(confidence, s, eps)
        terms["conf"] = confidence_loss(confidence_logit, disp_gt, max_disp, mask)
    elif variant == "uniform":
        sig = sigma
    else:
        raise ValueError(f"unknown variant {variant!r}")
    terms["focal"] = stereo_focal_loss(cost, disp_gt, sig, alpha, mask)
    total = terms["focal"] + lambda_reg * reg + lambda_conf * terms.get("conf", 0.0)
    terms["total"] = total
    return terms


def multi_level_loss(
    outputs: Sequence[dict[str, np.ndarray]],
    disp_gt: np.ndarray,
    level_weights: Sequence[float],
    **kwargs: object,
) -> float:
    """The weighted sum of :func:`output_loss` over the outputs (first → last), e.g. weights (0.5, 0.7, 1.0).

    Each output is a dict with ``cost`` and optionally ``disp`` and ``confidence_logit``; ``kwargs`` go to
    :func:`output_loss`.
    """
    if len(outputs) != len(level_weights):
        raise ValueError(f"{len(outputs)} outputs but {len(level_weights)} level weights")
    total = 0.0
    for weight, out in zip(level_weights, outputs):
        terms = output_loss(
            out["cost"],
            disp_gt,
            confidence_logit=out.get("confidence_logit"),
            disp=out.get("disp"),
            **kwargs,  # type: ignore[arg-type]
        )
        total += weight * terms["total"]
    return total
