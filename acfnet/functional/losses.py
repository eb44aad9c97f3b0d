"""The paper's losses in torch (Eq. 2–3, 6, 8); the oracle is :mod:`acfnet.reference.losses`.

Every loss is the mean over the valid pixels of the whole batch (:func:`valid_mask`), computed in float32
(float64 for float64 inputs) with autocast off; a batch without a valid pixel gives 0 with zero gradients.
:func:`stereo_focal_loss` (Eq. 6) is a custom autograd function over bands of rows with closed-form gradients;
its band helpers and the smooth-L1 value and slope are shared with the training objective's fused pass
(:mod:`acfnet.objective.output`): docs/losses.md, "The production focal loss".
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch.autograd.function import once_differentiable

from acfnet.functional._precision import compute_dtype, no_autocast, upcast
from acfnet.functional.disparity import (
    DEFAULT_BAND_ELEMENTS,
    BandSoftmax,
    band_softmax,
    disparity_candidates,
    exp_floor,
    valid_mask,
)


class BandLabels(NamedTuple):
    """The unimodal labels (Eq. 4) of one band and the focal weights (Eq. 6), all ``[B, D, h, W]``.

    ``prob`` = ``P``; ``one_minus`` = ``1 − P`` without cancellation; ``target`` = ``A = (1 − P)^(−α)·P``;
    ``dist`` = ``|d − d_gt|``; ``inv_sigma`` ``[B, 1, h, W]``.
    """

    prob: torch.Tensor
    one_minus: torch.Tensor
    target: torch.Tensor
    dist: torch.Tensor
    inv_sigma: torch.Tensor


def band_labels(gt: torch.Tensor, sigma: torch.Tensor, cost: torch.Tensor, alpha: float) -> BandLabels:
    """Eq. 4 and the focal weights on one band: ``gt`` (made safe) and ``sigma`` ``[B, h, W]``; ``cost``: the
    band ``[B, D, h, W]`` they are for, whose D and memory layout the labels take (a channels_last cost's
    included, so that the band math does not mix layouts).

    The peak sits at ``k = clamp(round(d_gt))``; with ``e_d = exp((|k − d_gt| − |d − d_gt|)/σ)`` and
    ``R = Σ_{d≠k} e_d``: ``P_d = e_d / (1 + R)``, ``P_k = 1 / (1 + R)`` and ``1 − P_k = R / (1 + R)``.
    """
    max_disp = cost.shape[1]
    d = disparity_candidates(max_disp, gt.device, gt.dtype)
    dist = torch.sub(d, gt.unsqueeze(1), out=torch.empty_like(cost, dtype=gt.dtype)).abs_()
    k = gt.round().clamp_(0, max_disp - 1).long().unsqueeze(1)
    inv_sigma = sigma.reciprocal().unsqueeze(1)
    prob = (dist.gather(1, k) - dist).mul_(inv_sigma).clamp_min_(exp_floor(gt.dtype)).exp_()
    prob.scatter_(1, k, 0.0)
    rest = prob.sum(1, keepdim=True)  # R
    inv_norm = (1.0 + rest).reciprocal_()
    prob.mul_(inv_norm)
    prob.scatter_(1, k, inv_norm)
    one_minus = torch.rsub(prob, 1.0)
    one_minus.scatter_(1, k, rest * inv_norm)
    target = one_minus.pow(-alpha).mul_(prob) if alpha != 0 else prob.clone()  # A = w·P
    return BandLabels(prob, one_minus, target, dist, inv_sigma)


def focal_sigma_grad(labels: BandLabels, soft: BandSoftmax, cost: torch.Tensor, alpha: float) -> torch.Tensor:
    """``∂/∂σ`` ``[B, h, W]`` of the per-pixel Eq. 6 on a band (see :func:`_band_loss_and_grads`)."""
    target, prob, dist = labels.target, labels.prob, labels.dist
    u = torch.addcdiv(target, target * prob, labels.one_minus, value=alpha) if alpha != 0 else target
    u_dist = u * dist
    lzm = soft.log_z_minus_m
    sum_g = (u * cost).sum(1, keepdim=True).addcmul_(u.sum(1, keepdim=True), lzm)
    sum_g_dist = (u_dist * cost).sum(1, keepdim=True).addcmul_(u_dist.sum(1, keepdim=True), lzm)
    sum_p_dist = (prob * dist).sum(1, keepdim=True)
    return ((sum_g_dist - sum_g * sum_p_dist) * labels.inv_sigma * labels.inv_sigma).squeeze(1)


def _band_loss_and_grads(
    cost: torch.Tensor,
    gt: torch.Tensor,
    sigma: torch.Tensor,
    alpha: float,
    need_cost_grad: bool,
    need_sigma_grad: bool,
) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
    """Eq. 6 on one band of rows and, on request, its gradients in closed form.

    Shapes: ``cost`` ``[B, D, h, W]`` in the compute dtype, ``gt`` (already made safe) and ``sigma``
    ``[B, h, W]``. Returns the per-pixel loss ``[B, h, W]``, ``∂/∂cost`` ``[B, D, h, W]`` and ``∂/∂σ``
    ``[B, h, W]`` of that per-pixel loss.

    With the labels ``P`` (:func:`band_labels`), ``w = (1 − P)^(−α)``, ``A = w·P``, ``S = Σ_d A_d``,
    ``P̂ = softmax(−c)``, ``m = min_d c``, ``Z = Σ_d exp(m − c_d)`` (so ``−log P̂_d = c_d − m + log Z``):

    * loss ``= Σ_d A_d c_d + S (log Z − m)``
    * ``∂/∂c_d = A_d − P̂_d S``
    * ``∂/∂σ = (Σ_d g_d δ_d − (Σ_d g_d)(Σ_d P_d δ_d)) / σ²`` with ``δ_d = |d − d_gt|`` and
      ``g_d = −log P̂_d · u_d``, ``u_d = A_d (1 + α P_d / (1 − P_d))``.

    Reductions are written so that ``−log P̂`` is never materialised (fewer passes over the band).
    """
    labels = band_labels(gt, sigma, cost, alpha)
    soft = band_softmax(cost)
    target = labels.target
    target_sum = target.sum(1, keepdim=True)  # S
    per_pixel = (target * cost).sum(1, keepdim=True).addcmul_(target_sum, soft.log_z_minus_m).squeeze(1)
    grad_sigma = focal_sigma_grad(labels, soft, cost, alpha) if need_sigma_grad else None
    grad_cost = None
    if need_cost_grad:
        grad_cost = torch.addcmul(target, soft.exp_m_c, target_sum / soft.z, value=-1.0)  # A − P̂·S
    return per_pixel, grad_cost, grad_sigma


def stash_grads(ctx: torch.autograd.function.FunctionCtx, grad_cost: torch.Tensor | None,
                grad_sigma: torch.Tensor | None) -> None:
    """Keep the gradients a banded loss computed in forward for its backward (:func:`take_grads`)."""
    ctx.has_grads = (grad_cost is not None, grad_sigma is not None)
    ctx.save_for_backward(*(g for g in (grad_cost, grad_sigma) if g is not None))


def take_grads(ctx: torch.autograd.function.FunctionCtx, grad_out: torch.Tensor
               ) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """The stashed ``(∂/∂cost, ∂/∂σ)`` times the incoming scalar gradient; handed on as they are when it is 1
    (the callers fold their weights into the forward, so that no full-volume multiply is needed)."""
    saved = list(ctx.saved_tensors)
    grad_cost = saved.pop(0) if ctx.has_grads[0] else None
    grad_sigma = saved.pop(0) if ctx.has_grads[1] else None
    if not bool(grad_out == 1):
        grad_cost = None if grad_cost is None else grad_cost * grad_out.to(grad_cost.dtype)
        grad_sigma = None if grad_sigma is None else grad_sigma * grad_out
    return grad_cost, grad_sigma


class _StereoFocalLoss(torch.autograd.Function):
    """``Σ_p weight_px[p] · Eq. 6(p)`` (the caller passes ``valid / |P|``), banded over rows.

    One pass computes the loss and, when needed, the gradients in closed form (see
    :func:`_band_loss_and_grads`); the cost gradient is the only full volume kept (backward scales it).
    """

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: torch.autograd.function.FunctionCtx,
        cost: torch.Tensor,
        gt: torch.Tensor,
        sigma: torch.Tensor,
        weight_px: torch.Tensor,
        alpha: float,
        rows: int,
    ) -> torch.Tensor:
        need_cost, _, need_sigma = ctx.needs_input_grad[:3]
        dtype = sigma.dtype
        total = torch.zeros((), device=cost.device, dtype=dtype)
        ctx.cost_dtype = cost.dtype
        grad_cost = torch.empty(cost.shape, device=cost.device, dtype=dtype) if need_cost else None
        grad_sigma = torch.empty(sigma.shape, device=sigma.device, dtype=dtype) if need_sigma else None
        for r0 in range(0, cost.shape[2], rows):
            r1 = r0 + rows
            w_px = weight_px[:, r0:r1]
            per_pixel, g_cost, g_sigma = _band_loss_and_grads(
                upcast(cost[:, :, r0:r1], dtype), gt[:, r0:r1], sigma[:, r0:r1], alpha, need_cost, need_sigma
            )
            total = total + (per_pixel * w_px).sum()
            if grad_cost is not None and g_cost is not None:
                grad_cost[:, :, r0:r1] = g_cost.mul_(w_px.unsqueeze(1))
            if grad_sigma is not None and g_sigma is not None:
                grad_sigma[:, r0:r1] = g_sigma.mul_(w_px)
        # Saved tensors are released as soon as backward has run (unless retain_graph), so the gradient volume
        # is handed on without a copy and is not kept alive during the rest of the backward pass.
        stash_grads(ctx, grad_cost, grad_sigma)
        return total

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: torch.Tensor):  # type: ignore[override]
        grad_cost, grad_sigma = take_grads(ctx, grad_out)
        if grad_cost is not None:
            grad_cost = grad_cost.to(ctx.cost_dtype)
        return grad_cost, None, grad_sigma, None, None, None


def prepare_focal_inputs(
    cost: torch.Tensor, disp_gt: torch.Tensor, sigma: float | torch.Tensor, mask: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.dtype]:
    """``(valid, gt, sigma, dtype)`` for Eq. 6: the bool validity ``[B, H, W]``, the ground truth made safe (0
    at invalid pixels) and σ as a ``[B, H, W]`` map (1 at invalid pixels) in the compute ``dtype``."""
    tensors = [cost] + ([sigma] if isinstance(sigma, torch.Tensor) else [])
    dtype = compute_dtype(*tensors)
    valid = valid_mask(disp_gt, cost.shape[1], mask)
    gt = torch.where(valid, upcast(disp_gt, dtype), torch.zeros((), dtype=dtype, device=cost.device))
    if not isinstance(sigma, torch.Tensor):
        sigma = torch.tensor(float(sigma), device=cost.device, dtype=dtype)
    # A scalar σ broadcasts to [B, H, W] (its graph kept); invalid pixels get σ = 1 so that nothing there can
    # overflow, their weight is 0 anyway.
    sig = torch.where(valid, upcast(sigma, dtype), torch.ones((), dtype=dtype, device=cost.device))
    return valid, gt, sig, dtype


def stereo_focal_loss(
    cost: torch.Tensor,
    disp_gt: torch.Tensor,
    sigma: float | torch.Tensor,
    alpha: float,
    mask: torch.Tensor | None = None,
    *,
    band_elements: int = DEFAULT_BAND_ELEMENTS,
) -> torch.Tensor:
    """Eq. 6, the stereo focal loss, memory-lean: ``1/|P| Σ_p Σ_d (1 − P_p(d))^(−α) · (−P_p(d) log P̂_p(d))``.

    Args:
        cost: ``[B, D, H, W]`` cost volume (``P̂ = softmax_d(−cost)``); any float dtype, computed in float32
            (float64 stays float64). Differentiable.
        disp_gt: ``[B, H, W]`` ground truth, NaN = unknown; pixels outside ``[0, D − 1]`` are ignored.
        sigma: scalar or ``[B, H, W]`` σ of the labels (Eq. 4); a tensor σ receives gradients (not detached).
        alpha: ``α ≥ 0``; 0 is cross-entropy.
        mask: optional bool ``[B, H, W]`` excluding more pixels.
        band_elements: work size of one band of rows (memory/speed trade-off only; the result is the same).

    Returns:
        scalar loss (0 with zero gradients when no pixel is valid).
    """
    with no_autocast(cost.device.type):
        valid, gt, sig, dtype = prepare_focal_inputs(cost, disp_gt, sigma, mask)
        count = valid.sum().clamp(min=1).to(dtype)
        batch, max_disp, _, width = cost.shape
        rows = max(1, band_elements // max(1, batch * max_disp * width))
        # 1/|P| is folded into the per-pixel weights: the incoming gradient is then 1 and backward hands the
        # stored cost gradient on without another full-volume multiply (one volume less at the peak).
        return _StereoFocalLoss.apply(cost, gt, sig, valid.to(dtype) / count, float(alpha), rows)


def smooth_l1_value(residual: torch.Tensor) -> torch.Tensor:
    """Eq. 3 (β = 1) elementwise on ``r = d̂ − d_gt``: ``0.5 r²`` where ``|r| < 1``, else ``|r| − 0.5``."""
    abs_r = residual.abs()
    return torch.where(abs_r < 1.0, 0.5 * residual * residual, abs_r - 0.5)


def smooth_l1_slope(residual: torch.Tensor) -> torch.Tensor:
    """``∂ smooth_L1(r) / ∂r = clamp(r, −1, 1)`` (β = 1), elementwise; a new tensor."""
    return residual.clamp(-1.0, 1.0)


def smooth_l1_loss(
    disp: torch.Tensor, disp_gt: torch.Tensor, max_disp: int, mask: torch.Tensor | None = None
) -> torch.Tensor:
    """Eq. 2–3: mean over valid pixels of ``smooth_L1(d̂ − d_gt)`` (β = 1); ``[B, H, W]`` inputs."""
    with no_autocast(disp.device.type):
        dtype = compute_dtype(disp)
        valid = valid_mask(disp_gt, max_disp, mask)
        gt = torch.where(valid, upcast(disp_gt, dtype), torch.zeros((), dtype=dtype, device=disp.device))
        per_pixel = smooth_l1_value(upcast(disp, dtype) - gt)
        return (per_pixel * valid).sum() / valid.sum().clamp(min=1).to(dtype)


def confidence_loss(
    confidence_logit: torch.Tensor, disp_gt: torch.Tensor, max_disp: int, mask: torch.Tensor | None = None
) -> torch.Tensor:
    """Eq. 8: mean over valid pixels of ``−log f_p``, ``f = sigmoid(logit)``, via log-sigmoid; ``[B, H, W]``."""
    with no_autocast(confidence_logit.device.type):
        dtype = compute_dtype(confidence_logit)
        valid = valid_mask(disp_gt, max_disp, mask)
        per_pixel = -F.logsigmoid(upcast(confidence_logit, dtype))
        return (per_pixel * valid).sum() / valid.sum().clamp(min=1).to(dtype)
