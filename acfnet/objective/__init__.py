"""The training objective in one place (Eq. 5–8 and the level sum); the oracle is :mod:`acfnet.reference`.

- :mod:`~acfnet.objective.config`: :class:`LossConfig` and its validation (run once, by :class:`AcfLoss`);
- :mod:`~acfnet.objective.sigma`: σ from the CENet logit (Eq. 5), also used by the model's heads;
- :mod:`~acfnet.objective.output`: the production Eq. 7 of one output, one fused banded pass;
- :mod:`~acfnet.objective.levels`: :class:`AcfLoss`, the level-weighted sum over a model's outputs.
"""

from acfnet.objective.config import LossConfig, check_against_model
from acfnet.objective.levels import AcfLoss
from acfnet.objective.output import fused_output_loss
from acfnet.objective.sigma import sigma_from_logit

__all__ = ["AcfLoss", "LossConfig", "check_against_model", "fused_output_loss", "sigma_from_logit"]
