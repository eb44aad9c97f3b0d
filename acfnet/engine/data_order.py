"""The order of the training data: a seeded, resumable, distributed sampler (:class:`ResumableSampler`) and
per-sample seeding of augmentation (:class:`EpochSeededDataset`), so that the data a step sees depends neither
on the number of DataLoader workers nor on where a run was interrupted.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from acfnet.engine.checkpoint import capture_rng_state, restore_rng_state
from acfnet.engine.runtime import seed_everything


def _derive_seed(*parts: int) -> int:
    """A 32-bit seed from integers (NumPy's SeedSequence: well mixed, platform independent)."""
    return int(np.random.SeedSequence([int(p) & 0xFFFFFFFF for p in parts]).generate_state(1)[0])


class ResumableSampler(Sampler[int]):
    """Seeded per-epoch permutation, sharded over ``world_size`` ranks, that can start mid-epoch.

    Epoch ``e`` uses ``torch.randperm(n, generator=seed(seed, e))``, padded by wrap-around to a multiple of
    ``world_size`` like ``DistributedSampler``; rank ``r`` takes ``perm[r::world_size]``.
    ``set_epoch(e, skip_samples=k)`` skips the first ``k`` of the rank's samples.
    It yields ``epoch * n + index`` so that :class:`EpochSeededDataset` knows the epoch of each sample.
    """

    def __init__(self, num_samples: int, *, seed: int, rank: int = 0, world_size: int = 1):
        if num_samples < 1:
            raise ValueError("the training dataset is empty")
        self.num_samples = num_samples
        self.seed = seed
        self.rank = rank
        self.world_size = world_size
        self.epoch = 0
        self.skip = 0

    @property
    def per_rank(self) -> int:
        return math.ceil(self.num_samples / self.world_size)

    def set_epoch(self, epoch: int, skip_samples: int = 0) -> None:
        self.epoch = epoch
        self.skip = skip_samples

    def indices(self, epoch: int) -> list[int]:
        generator = torch.Generator().manual_seed(_derive_seed(self.seed, epoch, 0x5A3F))
        order = torch.randperm(self.num_samples, generator=generator).tolist()
        total = self.per_rank * self.world_size
        order += order[: total - len(order)]
        return order[self.rank : total : self.world_size]

    def __iter__(self) -> Iterator[int]:
        offset = self.epoch * self.num_samples
        for index in self.indices(self.epoch)[self.skip :]:
            yield offset + index

    def __len__(self) -> int:
        return max(0, self.per_rank - self.skip)


class EpochSeededDataset(Dataset):
    """Wraps a dataset so that item ``epoch * n + i`` is ``dataset[i]`` computed with the Python, NumPy and
    torch global RNGs seeded from ``(seed, epoch, i)``; the caller's RNG states are restored afterwards.

    Random augmentation (crops, flips) drawn from the global RNGs is thereby a pure function of
    ``(seed, epoch, i)``: identical with 0 or 8 workers, and after a resume.
    """

    def __init__(self, dataset: Dataset, seed: int) -> None:
        self.dataset = dataset
        self.seed = seed
        self.length = len(dataset)  # type: ignore[arg-type]

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, key: int) -> Any:
        epoch, index = divmod(int(key), self.length)
        sample_seed = _derive_seed(self.seed, epoch, index)
        saved = capture_rng_state()
        try:
            seed_everything(sample_seed)  # Python, NumPy (transforms may use its legacy global RNG), torch
            return self.dataset[index]
        finally:
            restore_rng_state(saved)
