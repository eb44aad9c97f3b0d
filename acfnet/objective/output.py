"""The production Eq. 7 of one output: everything it needs from the full-resolution cost, in one banded pass.

:func:`fused_output_loss` is the only torch path of the training objective per output (Eq. 1, 2–3, 5–8; the
oracle is :func:`acfnet.reference.output_loss`, the plain composition of torch ops kept as a test reference
and benchmark baseline is :func:`acfnet.reference.torch_composed.output_loss`; same terms, values and
gradients). One custom autograd function walks the cost ``[B, D, H, W]`` in bands of rows, computing the soft
argmin (Eq. 1), the smooth L1 and the stereo focal loss with their closed-form gradients in float32, and writes
the weighted cost gradient into one volume in the cost's own dtype; the confidence term (Eq. 8) and σ (Eq. 5)
are ``[B, H, W]`` and stay ordinary autograd. Why and how: docs/losses.md, "The fused per-output loss (training)".
"""

from __future__ import annotations

import torch
from torch.autograd.function import once_differentiable

from acfnet.functional._precision import no_autocast, upcast
from acfnet.functional.disparity import DEFAULT_BAND_ELEMENTS, band_soft_argmin, band_softmax, disparity_candidates
from acfnet.functional.losses import (
    band_labels,
    confidence_loss,
    focal_sigma_grad,
    prepare_focal_inputs,
    smooth_l1_slope,
    smooth_l1_value,
    stash_grads,
    take_grads,
)
from acfnet.objective.sigma import sigma_from_logit

VARIANTS = ("baseline", "uniform", "adaptive")


class _FusedCostLoss(torch.autograd.Function):
    """``Σ_p w_f[p]·L_SF(p) + w_r[p]·L_reg(p)`` over a cost ``[B, D, H, W]``, banded; closed-form gradients.

    Outputs ``(loss, focal_sum, reg_sum, disp)``: ``loss`` is differentiable (w.r.t. the cost and σ); the
    unweighted per-term sums over the valid pixels and ``disp`` ``[B, H, W]`` are not.
    """

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: torch.autograd.function.FunctionCtx,
        cost: torch.Tensor,
        gt: torch.Tensor,
        sigma: torch.Tensor | None,
        valid: torch.Tensor,
        weight_focal: float,
        weight_reg: float,
        alpha: float,
        rows: int,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        need_cost = ctx.needs_input_grad[0]
        need_sigma = sigma is not None and ctx.needs_input_grad[2]
        dtype = gt.dtype
        batch, max_disp, height, width = cost.shape
        d = disparity_candidates(max_disp, cost.device, dtype)
        focal_sum = torch.zeros((), device=cost.device, dtype=dtype)
        reg_sum = torch.zeros((), device=cost.device, dtype=dtype)
        disp = torch.empty((batch, height, width), device=cost.device, dtype=dtype)
        grad_cost = torch.empty_like(cost) if need_cost else None  # the cost's layout (channels_last included)
        grad_sigma = torch.empty(gt.shape, device=cost.device, dtype=dtype) if need_sigma else None
        for r0 in range(0, height, rows):
            r1 = min(r0 + rows, height)
            c = upcast(cost[:, :, r0:r1], dtype)
            v = valid[:, r0:r1].unsqueeze(1)                                   # [B, 1, h, W] 0/1
            g = gt[:, r0:r1]
            soft = band_softmax(c)
            inv_z = soft.z.reciprocal()
            band_disp = band_soft_argmin(soft, d, inv_z)                       # Eq. 1, [B, 1, h, W]
            disp[:, r0:r1] = band_disp.squeeze(1)
            # Eq. 2–3, smooth L1 (β = 1): value and d/dd̂ = clamp(r, −1, 1)
            r = band_disp - g.unsqueeze(1)
            reg_sum = reg_sum + (smooth_l1_value(r) * v).sum()
            # ∂(w_r L_reg)/∂c_d = −b·e_d·(d − d̂) with e = exp(m − c), b = w_r · clamp(r) / Z
            b = smooth_l1_slope(r).mul_(v).mul_(inv_z).mul_(weight_reg)
            if sigma is not None:
                labels = band_labels(g, sigma[:, r0:r1], c, alpha)
                target = labels.target
                target_sum = target.sum(1, keepdim=True)                            # S
                focal_px = (target * c).sum(1, keepdim=True).addcmul_(target_sum, soft.log_z_minus_m)
                focal_sum = focal_sum + (focal_px * v).sum()
                if grad_sigma is not None:
                    grad_sigma[:, r0:r1] = focal_sigma_grad(labels, soft, c, alpha).mul_(v.squeeze(1) * weight_focal)
                if grad_cost is not None:
                    # w_f·v·(A − P̂ S) − b·e·(d − d̂) = w_f·v·A − e·(a + b·d), a = w_f·v·S/Z − b·d̂
                    wf = v * weight_focal
                    a = (target_sum * inv_z).mul_(wf).sub_(b * band_disp)
                    grad = target.mul_(wf).addcmul_(soft.exp_m_c, torch.addcmul(a, d, b), value=-1.0)
                    grad_cost[:, :, r0:r1] = grad
            elif grad_cost is not None:
                grad_cost[:, :, r0:r1] = soft.exp_m_c.mul_(torch.addcmul(-b * band_disp, d, b)).neg_()
        loss = weight_focal * focal_sum + weight_reg * reg_sum
        stash_grads(ctx, grad_cost, grad_sigma)
        ctx.mark_non_differentiable(focal_sum, reg_sum, disp)
        return loss, focal_sum, reg_sum, disp

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_loss: torch.Tensor, *_: torch.Tensor):  # type: ignore[override]
        grad_cost, grad_sigma = take_grads(ctx, grad_loss)
        return grad_cost, None, grad_sigma, None, None, None, None, None


def fused_output_loss(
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
    mask: torch.Tensor | None = None,
    weight: float = 1.0,
    band_elements: int = DEFAULT_BAND_ELEMENTS,
) -> tuple[torch.Tensor, dict[str, torch.Tensor], torch.Tensor]:
    """Eq. 7 for one output whose disparity is ``soft_argmin(cost)``, in one banded pass over ``cost``.

    Arguments as the oracle's :func:`acfnet.reference.output_loss` (``cost`` ``[B, D, H, W]`` of any float dtype;
    ``disp_gt``, ``confidence_logit``, ``mask`` ``[B, H, W]``), plus ``weight`` (the output's level weight,
    folded into the gradient so that backward needs no pass over the volume) and ``band_elements`` (work size
    of a band; the result does not depend on it).

    Returns:
        ``(weighted_total, terms, disp)``: ``weight ·`` Eq. 7 (differentiable w.r.t. ``cost``, and through σ
        and the confidence term w.r.t. ``confidence_logit``); the detached terms of ``output_loss``
        (``reg``, ``focal``, ``conf``, ``total``, unweighted); and the detached disparity ``[B, H, W]``
        (Eq. 1, float32; float64 for float64 inputs).
    """
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; use 'baseline', 'uniform' or 'adaptive'")
    if variant == "adaptive" and confidence_logit is None:
        raise ValueError("variant 'adaptive' needs confidence_logit")
    with no_autocast(cost.device.type):
        batch, max_disp, _, width = cost.shape
        conf: torch.Tensor | None = None
        if variant == "adaptive":
            assert confidence_logit is not None
            sigma = sigma_from_logit(confidence_logit, s, eps)  # in the logit's compute dtype, then upcast
            conf = confidence_loss(confidence_logit, disp_gt, max_disp, mask)
        valid, gt, sig_map, dtype = prepare_focal_inputs(cost, disp_gt, sigma, mask)  # the focal loss's own preparation
        sig = None if variant == "baseline" else sig_map
        count = valid.sum().clamp(min=1).to(dtype)
        inv_count = 1.0 / float(count)
        reg_weight = 1.0 if variant == "baseline" else float(lambda_reg)
        rows = max(1, band_elements // max(1, batch * max_disp * width))
        loss, focal_sum, reg_sum, disp = _FusedCostLoss.apply(
            cost, gt, sig, valid.to(dtype), weight * inv_count, weight * reg_weight * inv_count, float(alpha), rows)
        reg = reg_sum / count
        terms: dict[str, torch.Tensor] = {"reg": reg}
        total = reg
        if variant != "baseline":
            focal = focal_sum / count
            total = focal + lambda_reg * reg
            if conf is not None:
                terms["conf"] = conf.detach()
                total = total + lambda_conf * terms["conf"]
                loss = loss + (weight * lambda_conf) * conf
            terms["focal"] = focal
        terms["total"] = total
        return loss, terms, disp
