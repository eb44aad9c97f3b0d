"""Learning-rate schedules: step decay at epoch milestones (converted to steps) with an optional linear warm-up.

The scheduler steps once per optimizer step, so the factor of 0-based optimizer step ``t`` (the update from the
weights of step ``t`` to those of step ``t + 1``) is

    factor(t) = warmup(t) · gamma ** #{m : m · steps_per_epoch <= t},   warmup(t) = min(1, (t + 1) / warmup_steps)

a milestone at epoch ``m`` applies from the first step of epoch ``m`` (0-based), as PyTorch's ``MultiStepLR``
does when stepped per epoch. The paper's schedules: Scene Flow a constant lr 1e-3 (``lr_milestones = ()``); KITTI
fine-tuning 600 epochs, lr 1e-3 divided by 3 at epochs 100 and 300 (``lr_milestones = (100, 300)``,
``lr_gamma = 1/3``).
"""

from __future__ import annotations

import bisect
import functools
from collections.abc import Sequence

import torch
from torch.optim.lr_scheduler import LambdaLR

from acfnet.config import TrainConfig


def milestone_steps(milestones_epochs: Sequence[int], steps_per_epoch: int) -> tuple[int, ...]:
    """Epoch milestones → optimizer-step milestones (``epoch · steps_per_epoch``)."""
    if steps_per_epoch < 1:
        raise ValueError(f"steps_per_epoch must be >= 1, got {steps_per_epoch}")
    return tuple(int(m) * steps_per_epoch for m in milestones_epochs)


def lr_factor(step: int, milestones: Sequence[int], gamma: float, warmup_steps: int = 0) -> float:
    """Multiplier of the base lr at 0-based optimizer step ``step`` (see the module docstring)."""
    decays = bisect.bisect_right(list(milestones), step)
    factor = gamma**decays
    if warmup_steps > 0:
        factor *= min(1.0, (step + 1) / warmup_steps)
    return factor


def build_scheduler(optimizer: torch.optim.Optimizer, cfg: TrainConfig, steps_per_epoch: int) -> LambdaLR:
    """A per-step ``LambdaLR`` implementing :func:`lr_factor` with ``cfg.lr_milestones`` (in epochs),
    ``cfg.lr_gamma`` and ``cfg.warmup_steps``."""
    # A partial (not a plain function, not an object with state): LambdaLR stores nothing of it in its
    # state_dict, so a resumed run always follows the schedule of its current config.
    schedule = functools.partial(
        lr_factor,
        milestones=milestone_steps(cfg.lr_milestones, steps_per_epoch),
        gamma=float(cfg.lr_gamma),
        warmup_steps=int(cfg.warmup_steps),
    )
    return LambdaLR(optimizer, lr_lambda=schedule)
