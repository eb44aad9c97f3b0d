"""The training objective in one place (Eq. 5–8 and the level sum); the oracle is :mod:`acfnet.reference`.

- :mod:`~acfnet.objective.config`: :class:`LossConfig` and its validation (run once, by :class:`AcfLoss`);
- :mod:`~acfnet.objective.sigma`: σ from the CENet logit (Eq. 5), also used by the model's heads;
- :mod:`~acfnet.objective.output`: the production Eq. 7 of one output, one fused banded pass;
- :mod:`~acfnet.objective.levels`: :class:`AcfLoss`, the level-weighted sum over a model's outputs.

Names are imported on first use: :mod:`acfnet.objective.config` imports no torch.
"""

from acfnet.lazy import lazy_exports

__getattr__, __all__ = lazy_exports(__name__, {
    "levels": ("AcfLoss",),
    "config": ("LossConfig", "check_against_model"),
    "output": ("fused_output_loss",),
    "sigma": ("sigma_from_logit",),
})
