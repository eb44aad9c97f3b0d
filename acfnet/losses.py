"""The training objective: ``LossConfig`` and ``AcfLoss``, the level-weighted sum of Eq. 7 over a model's outputs.

Per output (``acfnet.functional.output_loss``; the oracle is ``acfnet.reference.losses.output_loss``):

- ``adaptive``: ``L_SF(σ) + λ_reg·L_reg + λ_conf·L_conf`` with ``σ = s·(1 − sigmoid(logit)) + ε`` (Eq. 5)
  computed here from the output's ``confidence_logit`` with ``LossConfig.s`` / ``eps``, not detached (the focal
  loss trains the CENet through σ);
- ``uniform``: ``L_SF(σ = LossConfig.sigma) + λ_reg·L_reg`` (no CENet, no confidence term);
- ``baseline``: ``L_reg`` alone with weight 1 (PSMNet's smooth L1).

Over the outputs (first → last) the per-output totals are weighted by ``level_weights`` (0.5, 0.7, 1.0) for
PSMNet's three hourglass outputs. GC-Net has a single output, weighted 1. A single output given for a
three-level model (eval mode) is scored as the last level. ``L_SF`` and everything else run in float32
whatever the autocast dtype.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import torch

import acfnet.functional as AF
from acfnet.errors import ConfigError
from acfnet.functional.fused_loss import fused_output_loss
from acfnet.models.config import ModelConfig


@dataclass
class LossConfig:
    """Loss hyper-parameters (names of the paper / SPEC.md).

    ``sigma``: the uniform variant's fixed σ (paper's best 1.2). ``s``, ``eps``: Eq. 5 (σ ∈ [ε, s + ε]).
    ``alpha``: focal exponent (Eq. 6; 0 = cross-entropy). ``lambda_conf``, ``lambda_reg``: Eq. 7.
    ``level_weights``: weights of the outputs, first → last (three for PSMNet; GC-Net uses 1.0).
    """

    sigma: float = 1.2
    s: float = 1.0
    eps: float = 1.0
    alpha: float = 5.0
    lambda_conf: float = 8.0
    lambda_reg: float = 0.1
    level_weights: tuple[float, ...] = (0.5, 0.7, 1.0)

    def __post_init__(self) -> None:
        self.level_weights = tuple(self.level_weights)

    @classmethod
    def from_dict(cls, values: dict, prefix: str = "loss", source: str | None = None) -> LossConfig:
        """Build from a mapping (YAML section); unknown keys raise ConfigError naming the key."""
        names = {f.name for f in dataclasses.fields(cls)}
        for key in values:
            if key not in names:
                raise ConfigError(f"{prefix}.{key}", f"unknown loss field; valid fields: {', '.join(sorted(names))}",
                                  source)
        cfg = cls(**values)
        cfg.validate(prefix, source)
        return cfg

    def to_dict(self) -> dict:
        out = dataclasses.asdict(self)
        out["level_weights"] = list(self.level_weights)
        return out

    def validate(self, prefix: str = "loss", source: str | None = None, max_disp: int = 192) -> None:
        """Raise ConfigError for an invalid value (σ, ε > 0, s, α ≥ 0, focal weight overflow, λ ≥ 0 …)."""
        try:
            AF.validate_loss_hyperparameters(sigma=self.sigma, s=self.s, eps=self.eps, alpha=self.alpha,
                                             max_disp=max_disp, prefix=prefix)
        except ConfigError as err:
            if source is None:
                raise
            raise ConfigError(err.key, str(err).split(": ", 1)[-1], source) from None
        for name in ("lambda_conf", "lambda_reg"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value >= 0 \
                    or value == float("inf"):
                raise ConfigError(f"{prefix}.{name}", f"must be a finite number >= 0, got {value!r}", source)
        if len(self.level_weights) == 0:
            raise ConfigError(f"{prefix}.level_weights", "needs one weight per output, e.g. [0.5, 0.7, 1.0]",
                              source)
        for weight in self.level_weights:
            if isinstance(weight, bool) or not isinstance(weight, (int, float)) or not weight >= 0 \
                    or weight == float("inf"):
                raise ConfigError(f"{prefix}.level_weights",
                                  f"weights must be finite numbers >= 0, got {list(self.level_weights)}", source)


class AcfLoss:
    """Level-weighted Eq. 7 over a model's outputs: ``loss(outputs, disp_gt, mask=None) -> (total, terms)``.

    ``outputs``: the list of per-output dicts of :class:`acfnet.models.stereo.StereoModel` (``cost``
    ``[B, D, H, W]``, ``disp`` ``[B, H, W]``, ``confidence_logit`` for adaptive). ``disp_gt`` ``[B, H, W]``
    (NaN = unknown), ``mask`` optional bool ``[B, H, W]``. ``terms`` is a flat dict of detached scalars:
    ``level{i}/focal``, ``level{i}/reg``, ``level{i}/conf`` (where they apply), ``level{i}/total``
    (unweighted Eq. 7) and ``total``. ``D`` is the cost's channel count (the model's ``max_disp``).
    """

    #: an output given without ``disp`` gets its soft argmin from the loss (``StereoModel.forward_train_loss``
    #: then skips the model's own disparity head).
    computes_disparity = True

    def __init__(self, loss_cfg: LossConfig, model_cfg: ModelConfig) -> None:
        loss_cfg.validate(max_disp=model_cfg.max_disp)
        model_cfg.validate()
        self.cfg = loss_cfg
        self.variant = model_cfg.variant
        self.max_disp = model_cfg.max_disp
        self.num_levels = model_cfg.num_outputs
        if self.num_levels == 1:
            self.weights: tuple[float, ...] = (1.0,)
        else:
            if len(loss_cfg.level_weights) != self.num_levels:
                raise ConfigError("loss.level_weights",
                                  f"the {model_cfg.backbone} model has {self.num_levels} outputs but "
                                  f"{len(loss_cfg.level_weights)} weights were given: {list(loss_cfg.level_weights)}")
            self.weights = tuple(float(w) for w in loss_cfg.level_weights)

    def output_loss(self, output: dict[str, torch.Tensor], disp_gt: torch.Tensor, level: int,
                    mask: torch.Tensor | None = None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """``level_weights[level] ·`` Eq. 7 for one output, and its detached terms (``level{level}/…``).

        With a ``disp`` in ``output`` the terms are composed from it (:func:`acfnet.functional.output_loss`).
        Without one the disparity is the soft argmin of ``cost``, and :func:`acfnet.functional.fused_output_loss`
        computes it together with the loss in one pass over the volume (same values and gradients); it is
        stored, detached, as ``output["disp"]``. :meth:`StereoModel.forward_train_loss` takes that path.
        """
        if not 0 <= level < self.num_levels:
            raise ValueError(f"AcfLoss: level {level} out of range for {self.num_levels} outputs")
        cost = output["cost"]
        if cost.shape[1] != self.max_disp:
            raise ValueError(f"AcfLoss: the cost has {cost.shape[1]} disparity candidates, the model config "
                             f"says max_disp={self.max_disp}")
        cfg = self.cfg
        hyper = dict(variant=self.variant, alpha=cfg.alpha, sigma=cfg.sigma, s=cfg.s, eps=cfg.eps,
                     lambda_reg=cfg.lambda_reg, lambda_conf=cfg.lambda_conf,
                     confidence_logit=output.get("confidence_logit"), mask=mask)
        if "disp" in output:  # the output's own disparity (any head): the composed Eq. 7
            terms = AF.output_loss(cost, disp_gt, disp=output["disp"], **hyper)  # type: ignore[arg-type]
            weighted = self.weights[level] * terms["total"]
        else:  # disparity = soft argmin of the cost: one fused pass computes it with the loss
            weighted, terms, output["disp"] = fused_output_loss(
                cost, disp_gt, weight=self.weights[level], **hyper)  # type: ignore[arg-type]
        named = {f"level{level}/{key}": value.detach() for key, value in terms.items()}
        return weighted, named

    def __call__(self, outputs: Sequence[dict[str, torch.Tensor]], disp_gt: torch.Tensor,
                 mask: torch.Tensor | None = None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        if len(outputs) == self.num_levels:
            levels = list(range(self.num_levels))
        elif len(outputs) == 1:
            levels = [self.num_levels - 1]
        else:
            raise ValueError(f"AcfLoss: got {len(outputs)} outputs; the model has {self.num_levels} "
                             "(training) or 1 (eval)")
        total: torch.Tensor | None = None
        terms: dict[str, torch.Tensor] = {}
        for level, output in zip(levels, outputs):
            loss, named = self.output_loss(output, disp_gt, level, mask)
            total = loss if total is None else total + loss
            terms.update(named)
        assert total is not None
        terms["total"] = total.detach()
        return total, terms
