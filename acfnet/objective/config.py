"""The objective's hyper-parameters: :class:`LossConfig` and their validation, written once
(:class:`acfnet.objective.levels.AcfLoss` runs :func:`check_against_model` once, when it is built)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Annotated

from annotated_types import Ge, Lt

from acfnet.errors import ConfigError
from acfnet.reference.hyper import validate_loss_hyperparameters
from acfnet.schema import check_fields

if TYPE_CHECKING:  # the model package imports the objective (σ), not the other way round
    from acfnet.models.config import ModelConfig

#: A weight of the objective: a finite number >= 0.
Weight = Annotated[float, Ge(0), Lt(math.inf)]


@dataclass
class LossConfig:
    """Loss hyper-parameters (names of the paper / docs/conventions.md).

    ``sigma``: the uniform variant's fixed σ (paper's best 1.2). ``s``, ``eps``: Eq. 5 (σ ∈ [ε, s + ε]).
    ``alpha``: focal exponent (Eq. 6; 0 = cross-entropy). ``lambda_conf``, ``lambda_reg``: Eq. 7.
    ``level_weights``: weights of the outputs, first → last (three for PSMNet; GC-Net uses 1.0).
    """

    sigma: float = 1.2
    s: float = 1.0
    eps: float = 1.0
    alpha: float = 5.0
    lambda_conf: Weight = 8.0
    lambda_reg: Weight = 0.1
    level_weights: tuple[Weight, ...] = (0.5, 0.7, 1.0)

    def __post_init__(self) -> None:
        self.level_weights = tuple(self.level_weights)

    def validate(self, prefix: str = "loss", max_disp: int = 192) -> None:
        """Raise ConfigError for an invalid value (σ, ε > 0, s, α ≥ 0, focal weight overflow, λ ≥ 0 …)."""
        check_fields(self, prefix)
        validate_loss_hyperparameters(sigma=self.sigma, s=self.s, eps=self.eps, alpha=self.alpha,
                                      max_disp=max_disp, prefix=prefix)
        if len(self.level_weights) == 0:
            raise ConfigError(f"{prefix}.level_weights", "needs one weight per output, e.g. [0.5, 0.7, 1.0]")


def check_against_model(loss_cfg: LossConfig, model_cfg: ModelConfig) -> tuple[float, ...]:
    """Validate ``loss_cfg`` for ``model_cfg`` (its fields with the model's D, then one level weight per
    output) and return the weights of the outputs, first → last (``(1.0,)`` for a single-output model).

    Raises :class:`acfnet.errors.ConfigError` naming the ``loss.*`` key.
    """
    loss_cfg.validate(max_disp=model_cfg.max_disp)
    if model_cfg.num_outputs == 1:
        return (1.0,)
    if len(loss_cfg.level_weights) != model_cfg.num_outputs:
        raise ConfigError("loss.level_weights",
                          f"the {model_cfg.backbone} model has {model_cfg.num_outputs} outputs but "
                          f"{len(loss_cfg.level_weights)} weights were given: {list(loss_cfg.level_weights)}")
    return tuple(float(w) for w in loss_cfg.level_weights)
