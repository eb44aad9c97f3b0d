"""A DataLoader whose worker errors name the sample (:class:`NamedErrorDataset`), with seeded workers, never
more than the cores this process may use (:func:`cap_num_workers`). Errors, seeding and the cap:
docs/datasets.md, "Loader".
"""

from __future__ import annotations

import logging
import os
import random
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from acfnet.data.transforms import collate
from acfnet.errors import DataError

__all__ = ["NamedErrorDataset", "available_cpus", "cap_num_workers", "make_loader", "seed_worker"]

LOGGER = logging.getLogger(__name__)


def available_cpus() -> int:
    """The number of CPU cores this process may use: ``len(os.sched_getaffinity(0))`` where available (Linux),
    else ``os.cpu_count()``; at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # no sched_getaffinity outside Linux
        return max(1, os.cpu_count() or 1)


def cap_num_workers(requested: int) -> int:
    """``requested`` DataLoader workers, lowered to :func:`available_cpus` (logged at INFO when lowered)."""
    cores = available_cpus()
    if requested > cores:
        LOGGER.info("data.num_workers=%d lowered to %d: this process may use %d CPU cores", requested, cores, cores)
        return cores
    return requested


class NamedErrorDataset(Dataset):
    """Wraps ``dataset`` so that any exception in ``__getitem__`` becomes a DataError naming the sample.

    ``IndexError`` passes through unchanged (plain iteration over a Dataset relies on it).
    """

    def __init__(self, dataset: Dataset) -> None:
        self.dataset = dataset
        self.dataset_name = str(getattr(dataset, "dataset_name", None) or type(dataset).__name__)

    def __len__(self) -> int:
        return len(self.dataset)  # type: ignore[arg-type]

    def sample_name(self, index: int) -> str:
        """Best-effort name of item ``index`` without loading it (``dataset.names[index]``, else ``"?"``)."""
        try:
            return str(self.dataset.names[index])
        except Exception:  # naming must never mask the original error
            return "?"

    def __getitem__(self, index: int) -> Any:
        try:
            return self.dataset[index]
        except IndexError:
            raise
        except Exception as exc:
            raise DataError(
                f"{self.dataset_name}[{index}] (sample '{self.sample_name(index)}'): {type(exc).__name__}: {exc}"
            ) from exc

    def __getattr__(self, attribute: str) -> Any:
        # Forward dataset attributes (names, root, …) so callers can treat the wrapper as the dataset.
        if attribute == "dataset":
            raise AttributeError(attribute)
        return getattr(self.dataset, attribute)


class _Loader(DataLoader):
    """A DataLoader that stops its workers as soon as a batch fails.

    PyTorch otherwise leaves them running until the iterator is garbage-collected, and then waits up to
    5 s per worker (``MP_STATUS_CHECK_INTERVAL``) for them to join: a 10 s pause before the error surfaces.
    """

    def __iter__(self) -> Iterator[Any]:
        iterator = super().__iter__()
        try:
            yield from iterator
        except Exception:
            shutdown = getattr(iterator, "_shutdown_workers", None)
            if shutdown is not None:
                shutdown()
                if getattr(self, "_iterator", None) is iterator:  # persistent workers: start afresh next time
                    self._iterator = None
            raise


def seed_worker(worker_id: int) -> None:
    """``worker_init_fn``: seed ``random`` and ``numpy`` from the worker's torch seed."""
    seed = torch.initial_seed() % 2**32
    random.seed(seed)
    np.random.seed(seed)  # noqa: NPY002 - transforms may use the legacy global RNG


def make_loader(
    dataset: Dataset,
    batch_size: int,
    shuffle: bool,
    num_workers: int,
    seed: int,
    *,
    drop_last: bool = False,
    pin_memory: bool = False,
    persistent_workers: bool = False,
) -> DataLoader:
    """A ``DataLoader`` over ``dataset`` (item dicts, ``build_dataset`` output) with
    :func:`acfnet.data.transforms.collate` and named errors (module docstring).

    ``seed`` fixes the shuffling order and seeds the workers; ``num_workers`` (0: load in the main process) is
    lowered to :func:`available_cpus`; ``persistent_workers`` only applies with workers; the other arguments
    are ``DataLoader``'s.
    """
    if batch_size < 1:
        raise DataError(f"make_loader: batch_size must be ≥ 1, got {batch_size}")
    if num_workers < 0:
        raise DataError(f"make_loader: num_workers must be ≥ 0, got {num_workers}")
    num_workers = cap_num_workers(num_workers)
    generator = torch.Generator().manual_seed(int(seed))
    wrapped = dataset if isinstance(dataset, NamedErrorDataset) else NamedErrorDataset(dataset)
    return _Loader(
        wrapped,
        batch_size=batch_size,
        shuffle=shuffle,
        num_workers=num_workers,
        collate_fn=collate,
        worker_init_fn=seed_worker,
        generator=generator,
        drop_last=drop_last,
        pin_memory=pin_memory,
        persistent_workers=persistent_workers and num_workers > 0,
    )
