"""The plain compositions of torch ops for Eq. 6, Eq. 7 and the level sum: test references, not production.

Each composes the torch primitives of :mod:`acfnet.functional` the obvious way (labels, log-softmax, weights,
means), with the contract of the NumPy oracle of the same name (:mod:`acfnet.reference.losses`): the tests'
float32 second reference and the baseline of ``python -m acfnet.bench losses`` (docs/losses.md, "The
objective"). This module imports torch, so :mod:`acfnet.reference` (NumPy only) does not import it.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F

from acfnet.functional._precision import no_autocast, upcast
from acfnet.functional.disparity import soft_argmin
from acfnet.functional.labels import unimodal_labels
from acfnet.functional.losses import confidence_loss, prepare_focal_inputs, smooth_l1_loss, stereo_focal_loss
from acfnet.objective.sigma import sigma_from_logit


def stereo_focal_loss_composed(
    cost: torch.Tensor,
    disp_gt: torch.Tensor,
    sigma: float | torch.Tensor,
    alpha: float,
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """Eq. 6 as the straightforward composition of torch ops (labels, log-softmax, weights, mean).

    Same arguments and value as :func:`acfnet.functional.stereo_focal_loss`; autograd keeps about ten
    ``[B, D, H, W]`` volumes. ``1 − P`` is computed as ``1 − P`` (the naive way).
    """
    with no_autocast(cost.device.type):
        valid, safe_gt, sig, dtype = prepare_focal_inputs(cost, disp_gt, sigma, mask)
        labels = unimodal_labels(safe_gt, sig, cost.shape[1])
        log_prob = F.log_softmax(-upcast(cost, dtype), dim=1)
        weight = (1.0 - labels).clamp_min(torch.finfo(dtype).tiny).pow(-alpha)
        per_pixel = (weight * labels * -log_prob).sum(1)
        return (per_pixel * valid).sum() / valid.sum().clamp(min=1).to(dtype)


def output_loss(
    cost: torch.Tensor,
    disp_gt: torch.Tensor,
    *,
    variant: str,
    alpha: float,
    sigma: float | torch.Tensor = 1.2,
    s: float = 1.0,
    eps: float = 1.0,
    lambda_reg: float = 0.1,
    lambda_conf: float = 8.0,
    confidence_logit: torch.Tensor | None = None,
    disp: torch.Tensor | None = None,
    mask: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """Eq. 7 for one output composed from the separate losses: ``L_SF + λ_reg · L_reg + λ_conf · L_conf``.

    ``variant``: ``"adaptive"`` (σ from the logit, Eq. 5, not detached), ``"uniform"`` (fixed ``sigma``, no
    confidence term) or ``"baseline"`` (smooth L1 only, weight 1, as PSMNet). ``cost`` is ``[B, D, H, W]``;
    ``disp`` defaults to its soft argmin. Returns the terms and ``total``, as the oracle.
    """
    max_disp = cost.shape[1]
    disp = soft_argmin(cost) if disp is None else disp
    reg = smooth_l1_loss(disp, disp_gt, max_disp, mask)
    if variant == "baseline":
        return {"reg": reg, "total": reg}
    terms: dict[str, torch.Tensor] = {"reg": reg}
    if variant == "adaptive":
        if confidence_logit is None:
            raise ValueError("variant 'adaptive' needs confidence_logit")
        sig: float | torch.Tensor = sigma_from_logit(confidence_logit, s, eps)
        terms["conf"] = confidence_loss(confidence_logit, disp_gt, max_disp, mask)
    elif variant == "uniform":
        sig = sigma
    else:
        raise ValueError(f"unknown variant {variant!r}; use 'baseline', 'uniform' or 'adaptive'")
    terms["focal"] = stereo_focal_loss(cost, disp_gt, sig, alpha, mask)
    total = terms["focal"] + lambda_reg * reg
    if "conf" in terms:
        total = total + lambda_conf * terms["conf"]
    terms["total"] = total
    return terms


def multi_level_loss(
    outputs: Sequence[dict[str, torch.Tensor]],
    disp_gt: torch.Tensor,
    level_weights: Sequence[float],
    **kwargs: object,
) -> torch.Tensor:
    """Σ_i level_weights[i] · Eq. 7 over the outputs (first → last), composed, as in the oracle."""
    if len(outputs) != len(level_weights):
        raise ValueError(f"{len(outputs)} outputs but {len(level_weights)} level weights")
    total: torch.Tensor | float = 0.0
    for weight, out in zip(level_weights, outputs):
        terms = output_loss(
            out["cost"],
            disp_gt,
            confidence_logit=out.get("confidence_logit"),
            disp=out.get("disp"),
            **kwargs,  # type: ignore[arg-type]
        )
        total = total + weight * terms["total"]
    assert isinstance(total, torch.Tensor)
    return total
