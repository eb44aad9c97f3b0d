"""The training objective over a model's outputs: ``Σ_i level_weights[i] · Eq. 7(output i)``.

Per output :func:`acfnet.objective.output.fused_output_loss` (oracle: :func:`acfnet.reference.losses.output_loss`)
with the model's variant: ``adaptive`` (σ from the output's ``confidence_logit``, not detached: the focal loss
trains the CENet through σ), ``uniform`` (``LossConfig.sigma``, no confidence term) or ``baseline`` (smooth L1
alone, weight 1). The disparity scored is the soft argmin of the output's ``cost``, computed in the same pass;
the output dicts are read, never written. Everything runs in float32 whatever the autocast dtype
(docs/losses.md, "The objective").
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

import torch

from acfnet.objective.config import LossConfig, check_against_model
from acfnet.objective.output import fused_output_loss

if TYPE_CHECKING:  # the model package imports the objective (σ), not the other way round
    from acfnet.models.config import ModelConfig


class AcfLoss:
    """Level-weighted Eq. 7 over a model's outputs: ``loss(outputs, disp_gt, mask=None) -> (total, terms)``.

    ``outputs``: per-output mappings with ``cost`` ``[B, D, H, W]`` (and ``confidence_logit`` ``[B, H, W]``
    for adaptive), as :class:`acfnet.models.stereo.StereoModel` returns them. ``disp_gt`` ``[B, H, W]``
    (NaN = unknown), ``mask`` optional bool ``[B, H, W]``. ``terms`` is a flat dict of detached scalars:
    ``level{i}/focal``, ``level{i}/reg``, ``level{i}/conf`` (where they apply), ``level{i}/total``
    (unweighted Eq. 7) and ``total``. ``D`` must be the model's ``max_disp``. The configs are validated once,
    here (:func:`acfnet.objective.config.check_against_model`).
    """

    def __init__(self, loss_cfg: LossConfig, model_cfg: ModelConfig) -> None:
        self.weights = check_against_model(loss_cfg, model_cfg)
        self.cfg = loss_cfg
        self.s, self.eps = float(loss_cfg.s), float(loss_cfg.eps)
        self.variant = model_cfg.variant
        self.max_disp = model_cfg.max_disp
        self.num_levels = model_cfg.num_outputs

    def output_loss(self, output: Mapping[str, torch.Tensor], disp_gt: torch.Tensor, level: int,
                    mask: torch.Tensor | None = None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """``level_weights[level] ·`` Eq. 7 for one output, and its detached terms (``level{level}/…``).

        One fused pass over ``output["cost"]`` computes the soft argmin and the loss together
        (:func:`~acfnet.objective.output.fused_output_loss`); the level weight is folded into its gradient.
        """
        if not 0 <= level < self.num_levels:
            raise ValueError(f"AcfLoss: level {level} out of range for {self.num_levels} outputs")
        cost = output["cost"]
        if cost.shape[1] != self.max_disp:
            raise ValueError(f"AcfLoss: the cost has {cost.shape[1]} disparity candidates, the model config "
                             f"says max_disp={self.max_disp}")
        cfg = self.cfg
        weighted, terms, _ = fused_output_loss(
            cost, disp_gt, variant=self.variant, alpha=cfg.alpha, sigma=cfg.sigma, s=self.s, eps=self.eps,
            lambda_reg=cfg.lambda_reg, lambda_conf=cfg.lambda_conf,
            confidence_logit=output.get("confidence_logit"), mask=mask, weight=self.weights[level])
        return weighted, {f"level{level}/{key}": value.detach() for key, value in terms.items()}

    def levels_of(self, num_outputs: int) -> list[int]:
        """The levels of ``num_outputs`` outputs: all of them, or the last one for a single (eval) output."""
        if num_outputs == self.num_levels:
            return list(range(self.num_levels))
        if num_outputs == 1:
            return [self.num_levels - 1]
        raise ValueError(f"AcfLoss: got {num_outputs} outputs; the model has {self.num_levels} "
                         "(training) or 1 (eval)")

    def __call__(self, outputs: Sequence[Mapping[str, torch.Tensor]], disp_gt: torch.Tensor,
                 mask: torch.Tensor | None = None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        total: torch.Tensor | None = None
        terms: dict[str, torch.Tensor] = {}
        for level, output in zip(self.levels_of(len(outputs)), outputs):
            loss, named = self.output_loss(output, disp_gt, level, mask)
            total = loss if total is None else total + loss
            terms.update(named)
        assert total is not None
        terms["total"] = total.detach()
        return total, terms
