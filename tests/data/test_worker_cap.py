"""A DataLoader never asks for more worker processes than the cores this process may use (issue #16)."""

from __future__ import annotations

import os
import warnings

import pytest
import torch

from acfnet.data import loader as loader_module
from acfnet.data.loader import available_cpus, cap_num_workers, make_loader
from acfnet.engine.trainer import Trainer
from tests.engine.fakes import FakeExperiment, FakeLoss, FakeStereoDataset, FakeStereoModel


class _Items(torch.utils.data.Dataset):
    def __len__(self) -> int:
        return 4

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        return {"x": torch.full((2,), float(index))}


@pytest.fixture
def two_cores(monkeypatch):
    """This process may run on cores 0 and 1 only (as under `taskset -c 0,1`), whatever os.cpu_count says."""
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)
    monkeypatch.setattr(os, "cpu_count", lambda: 64)


def test_available_cpus_follows_the_affinity_mask(two_cores):
    assert available_cpus() == 2
    assert cap_num_workers(4) == 2 and cap_num_workers(2) == 2 and cap_num_workers(0) == 0


def test_without_sched_getaffinity_the_cpu_count_is_used(monkeypatch):
    monkeypatch.delattr(os, "sched_getaffinity", raising=False)
    monkeypatch.setattr(os, "cpu_count", lambda: 3)
    assert available_cpus() == 3 and cap_num_workers(8) == 3
    monkeypatch.setattr(os, "cpu_count", lambda: None)
    assert available_cpus() == 1


def test_make_loader_and_the_trainer_cap_their_workers(two_cores, tmp_path):
    assert make_loader(_Items(), batch_size=2, shuffle=False, num_workers=4, seed=0).num_workers == 2
    trainer = Trainer(FakeExperiment(), model=FakeStereoModel(), loss_fn=FakeLoss(), train_dataset=FakeStereoDataset(),
                      out_dir=tmp_path, num_workers=4)
    assert trainer.loader.num_workers == 2  # the loader it trains from


def test_no_worker_warning_from_pytorch_on_this_machine():
    """The real check, on the real core count: PyTorch warns when num_workers exceeds the usable cores."""
    cores = loader_module.available_cpus()
    loader = make_loader(_Items(), batch_size=2, shuffle=False, num_workers=cores + 2, seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        loader.check_worker_number_rationality()
    assert loader.num_workers == cores
