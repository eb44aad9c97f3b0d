"""Tiny stand-ins for the model, loss, dataset and config, so the trainer can be tested on its own."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import torch
from torch import nn
from torch.utils.data import Dataset

from acfnet.config import EvalConfig, TrackingConfig, TrainConfig
from acfnet.engine.runtime import seed_everything
from acfnet.engine.trainer import Trainer


@dataclass
class FakeExperiment:
    """The sections of ExperimentConfig that the Trainer reads."""

    name: str = "fake"
    train: TrainConfig = field(default_factory=lambda: TrainConfig(max_steps=12, progress=False))
    eval: EvalConfig = field(default_factory=EvalConfig)
    tracking: TrackingConfig = field(default_factory=lambda: TrackingConfig(enabled=False))


class FakeStereoDataset(Dataset):
    """``n`` pairs of 8×16 images with a constant-disparity target; augmentation draws from the global torch
    RNG (noise), like a random crop would."""

    def __init__(self, n: int = 10) -> None:
        generator = torch.Generator().manual_seed(1234)
        self.left = torch.rand(n, 3, 8, 16, generator=generator)
        self.right = torch.rand(n, 3, 8, 16, generator=generator)
        self.disp = torch.rand(n, generator=generator) * 4.0

    def __len__(self) -> int:
        return len(self.left)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        noise = 0.05 * torch.randn(3, 8, 16)  # "augmentation": global RNG
        return {
            "left": self.left[index] + noise,
            "right": self.right[index],
            "disp": self.disp[index].expand(8, 16).clone(),
        }


class FakeStereoModel(nn.Module):
    """Conv + BatchNorm + dropout → a disparity map; returns the documented list of output dicts."""

    def __init__(self) -> None:
        super().__init__()
        self.conv = nn.Conv2d(6, 4, 3, padding=1)
        self.norm = nn.BatchNorm2d(4)
        self.drop = nn.Dropout(0.2)
        self.head = nn.Conv2d(4, 1, 1)

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> list[dict[str, torch.Tensor]]:
        features = self.drop(torch.relu(self.norm(self.conv(torch.cat([left, right], dim=1)))))
        return [{"disp": self.head(features)[:, 0]}]


class FakeLoss:
    """Smooth L1 on the last output; optionally returns NaN for the ``reg`` term from call ``nan_at``."""

    def __init__(self, nan_at: int | None = None) -> None:
        self.calls = 0
        self.nan_at = nan_at

    def __call__(self, outputs, disp_gt):
        self.calls += 1
        reg = nn.functional.smooth_l1_loss(outputs[-1]["disp"], disp_gt)
        if self.nan_at is not None and self.calls >= self.nan_at:
            reg = reg * float("nan")
        aux = outputs[-1]["disp"].abs().mean() * 0.0
        total = reg + aux
        return total, {"level0/reg": reg, "level0/aux": aux, "total": total}


def fake_cfg(**train) -> FakeExperiment:
    """A FakeExperiment on CPU: 12 steps of batch 2 (5 steps per epoch of 10 pairs), a checkpoint every 4
    steps, every step logged; ``train`` overrides TrainConfig fields."""
    base = FakeExperiment()
    values = {
        "max_steps": 12,
        "batch_size": 2,
        "checkpoint_every": 4,
        "log_every": 1,
        "progress": False,
        "device": "cpu",
        **train,
    }
    return dataclasses.replace(base, train=dataclasses.replace(base.train, **values))


def fake_trainer(cfg, out_dir, *, loss=None, hooks=(), evaluate_fn=None, dataset=None) -> Trainer:
    """A Trainer of FakeStereoModel on FakeStereoDataset(10), seeded with ``cfg.train.seed``."""
    seed_everything(cfg.train.seed)
    return Trainer(
        cfg,
        model=FakeStereoModel(),
        loss_fn=loss or FakeLoss(),
        train_dataset=dataset or FakeStereoDataset(10),
        out_dir=out_dir,
        evaluate_fn=evaluate_fn,
        hooks=hooks,
    )
