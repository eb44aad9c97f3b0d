"""The training step: a batch → ``(total, terms)`` whose ``total.backward()`` completes every gradient.

Two steps with the same values (``tests/models/test_stereo.py`` checks the loss, every term, every parameter
gradient and the BatchNorm statistics):

* :class:`PlainStep` — ``objective(model(left, right), disp)``, for any model and objective with that contract;
  autograd keeps every output's full-resolution ``[B, D, H, W]`` cost until ``backward``.
* :class:`EagerHeadStep` — the memory-saving step for a :class:`~acfnet.models.stereo.StereoModel` and the
  :class:`~acfnet.objective.AcfLoss`: each output's full-resolution head and Eq. 7 are run and differentiated
  as soon as that output exists, keeping only the gradients of its low-resolution cost (1/k³ of the volume)
  and of the head's parameters, so at most one output's full-resolution activations are alive at a time;
  ``total.backward()`` then runs through the trunk only (docs/model.md, "Memory-saving design", *Training*).

Both are ``nn.Module`` s whose ``forward(left, right, disp_gt, grad_scale)`` is the step, so that
``DistributedDataParallel`` (which synchronises the gradients of what its ``forward`` ran) and
``torch.compile`` wrap the step itself; the model's own ``forward(left, right)`` stays a pure forward.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch
from torch import nn

from acfnet.errors import ConfigError
from acfnet.models.stereo import StereoModel
from acfnet.objective import AcfLoss

Terms = dict[str, torch.Tensor]
Objective = Callable[[Sequence[Mapping[str, torch.Tensor]], torch.Tensor], tuple[torch.Tensor, Mapping[str, Any]]]


class PlainStep(nn.Module):
    """``objective(model(left, right), disp_gt)`` → ``(total, terms)``; ``grad_scale`` is not needed here."""

    def __init__(self, model: nn.Module, objective: Objective) -> None:
        super().__init__()
        self.model = model
        self.objective = objective

    def forward(self, left: torch.Tensor, right: torch.Tensor, disp_gt: torch.Tensor,
                grad_scale: float = 1.0) -> tuple[torch.Tensor, Mapping[str, Any]]:
        return self.objective(self.model(left, right), disp_gt)


class EagerHeadStep(nn.Module):
    """The memory-saving step (module docstring): ``(total, terms)`` with :class:`PlainStep`'s values.

    ``left``, ``right`` ``[B, 3, H, W]``, ``disp_gt`` ``[B, H, W]`` (NaN = unknown). ``terms`` are detached
    (``level{i}/focal`` …, ``total``). ``grad_scale``: with fp16 autocast pass ``GradScaler.get_scale()`` and
    call ``scaler.scale(total).backward()`` as usual: the in-forward head gradients are computed on the loss
    multiplied by it (so fp16 gradients do not underflow) and stored divided by it. In eval mode this scores
    the last output only.
    """

    def __init__(self, model: StereoModel, objective: AcfLoss) -> None:
        super().__init__()
        self.model = model
        self.objective = objective

    def forward(self, left: torch.Tensor, right: torch.Tensor, disp_gt: torch.Tensor,
                grad_scale: float = 1.0) -> tuple[torch.Tensor, Terms]:
        model = self.model
        low = model.low_resolution_costs(left, right)
        size = model.full_size(left)
        indices = list(range(len(low))) if model.training else [len(low) - 1]
        total: torch.Tensor | None = None
        terms: Terms = {}
        for i in indices:
            x = low[i]
            level_terms: Terms = {}

            def head_loss(leaf: torch.Tensor, i: int = i, level_terms: Terms = level_terms) -> torch.Tensor:
                # the objective computes the soft argmin itself, in the same pass as Eq. 7
                out = model.head(i, leaf, size, compute_disp=False)
                loss, named = self.objective.output_loss(out, disp_gt, level=i)
                level_terms.update(named)
                return loss

            params = [p for p in model.head_parameters(i) if p.requires_grad]
            if torch.is_grad_enabled() and (x.requires_grad or params):
                loss = _EagerHeadLoss.apply(head_loss, float(grad_scale), x, *params)
            else:
                loss = head_loss(x)
            total = loss if total is None else total + loss
            terms.update(level_terms)
            del x
        low.clear()
        assert total is not None
        terms["total"] = total.detach()
        return total, terms


class _EagerHeadLoss(torch.autograd.Function):
    """Run a head + its loss and differentiate it at once; keep only the gradients.

    Inputs: ``head_loss`` (``leaf -> scalar loss``), ``grad_scale``, the low-resolution tensor and the head's
    parameters. Forward returns the (detached) loss and stores ``∂loss/∂low`` and ``∂loss/∂params``
    (computed on ``grad_scale · loss``, stored divided by it); backward multiplies them by the incoming
    gradient. BatchNorm running statistics are updated once (there is no recomputation). Not twice
    differentiable.
    """

    @staticmethod
    def forward(ctx: Any, head_loss: Callable[[torch.Tensor], torch.Tensor], grad_scale: float,
                low: torch.Tensor, *params: torch.Tensor) -> torch.Tensor:
        with torch.enable_grad():
            leaf = low.detach().requires_grad_(True)
            loss = head_loss(leaf)
            inputs = [leaf, *params]
            if loss.requires_grad:
                grads = torch.autograd.grad(loss * grad_scale, inputs, allow_unused=True)
            else:  # e.g. nothing valid and the loss is a constant 0
                grads = (None,) * len(inputs)
        ctx.grads = [None if g is None else g / grad_scale for g in grads]
        return loss.detach()

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, grad_loss: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        grads = [None if g is None else g * grad_loss.to(g.dtype) for g in ctx.grads]
        ctx.grads = None
        return (None, None, *grads)


def build_step(model: nn.Module, objective: Objective, *, memory_efficient: bool) -> PlainStep | EagerHeadStep:
    """The training step for ``model`` and ``objective``: :class:`EagerHeadStep` when ``memory_efficient``
    and the pair supports it (a :class:`StereoModel` with the :class:`AcfLoss`), else :class:`PlainStep`.

    Raises :class:`~acfnet.errors.ConfigError` when a :class:`StereoModel`'s ``s`` / ``eps`` (its reported σ)
    differ from the objective's (the σ it trains with).
    """
    if isinstance(model, StereoModel) and isinstance(objective, AcfLoss):
        if (model.s, model.eps) != (objective.s, objective.eps):
            # σ has one source, the loss config: the model reports the σ the objective trains with.
            raise ConfigError("loss.s", f"the model was built with s={model.s}, eps={model.eps} but the loss has "
                              f"s={objective.s}, eps={objective.eps}; build it with "
                              "build_model(cfg.model, s=cfg.loss.s, eps=cfg.loss.eps)")
        if memory_efficient:
            return EagerHeadStep(model, objective)
    return PlainStep(model, objective)
