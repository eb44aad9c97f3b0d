"""Tiny configurations and inputs for the model tests (CPU, 2 cores: keep everything small)."""

from __future__ import annotations

import torch

from acfnet.models.config import ModelConfig

BACKBONES = ("psmnet", "gcnet")
VARIANTS = ("baseline", "uniform", "adaptive")


def tiny_config(**overrides: object) -> ModelConfig:
    """A tiny model for 32×64 inputs: max_disp 16, widths 4, one residual block per layer, SPP pools 4/2/1."""
    values: dict[str, object] = {
        "max_disp": 16, "feature_channels": 4, "agg_channels": 4, "cenet_channels": 4,
        "spp_pools": (4, 2, 1), "res_blocks": (1, 1, 1, 1), "gcnet_res_blocks": 1,
    }
    values.update(overrides)
    return ModelConfig(**values)  # type: ignore[arg-type]


def stereo_pair(batch: int = 1, height: int = 32, width: int = 64, seed: int = 0) -> tuple[torch.Tensor, ...]:
    """Random normalised images and a ground truth in [0, 15] with a few NaN (unknown) pixels."""
    gen = torch.Generator().manual_seed(seed)
    left = torch.randn(batch, 3, height, width, generator=gen)
    right = torch.randn(batch, 3, height, width, generator=gen)
    gt = torch.rand(batch, height, width, generator=gen) * 15.0
    gt[:, :2, :3] = float("nan")
    return left, right, gt
