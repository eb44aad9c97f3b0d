"""The process a training runs in: threads, determinism, device, precision check and the DDP wrap.

Under ``torch.distributed`` ``train.batch_size`` is per process: the global batch is ``batch_size × world_size``
(the paper: batch 3 = 1 per GPU × 3 GPUs); docs/training.md, "Distributed training".
"""

from __future__ import annotations

import os
import random
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from acfnet.config import TrainConfig, check_device_name
from acfnet.errors import ConfigError
from acfnet.precision import check_precision


@dataclass
class Runtime:
    """Device and process-group facts of this process."""

    device: torch.device
    rank: int = 0
    world_size: int = 1

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        """Wait for every rank (a no-op in a single process)."""
        if self.distributed:
            torch.distributed.barrier()

    def any_rank(self, flag: bool) -> bool:
        """True on every rank if ``flag`` is True on any rank (one all-reduce MAX; ``flag`` itself when alone)."""
        if not self.distributed:
            return flag
        device = self.device if self.device.type == "cuda" else torch.device("cpu")
        tensor = torch.tensor([1.0 if flag else 0.0], device=device)
        torch.distributed.all_reduce(tensor, op=torch.distributed.ReduceOp.MAX)
        return bool(tensor.item() > 0)


def seed_everything(seed: int) -> None:
    """Seed Python, NumPy and torch (CPU and every CUDA device)."""
    random.seed(seed)
    np.random.seed(seed)  # noqa: NPY002
    torch.manual_seed(seed)


def resolve_device(name: str, key: str = "device", source: str | None = None) -> str:
    """``auto`` → ``cuda`` if available, else ``cpu``; ``cpu`` / ``cuda`` / ``cuda:N`` checked against this machine.

    Raises ConfigError naming ``key`` (and ``source``) for a malformed name or a device that is not there."""
    check_device_name(name, key, source)
    if name == "cpu":
        return name
    available = torch.cuda.is_available()
    if name == "auto":
        return "cuda" if available else "cpu"
    if not available:
        raise ConfigError(key, f"{name!r} requested but CUDA is not available here; use {key}=cpu", source)
    index = int(name.partition(":")[2] or 0)
    count = torch.cuda.device_count()
    if index >= count:
        raise ConfigError(key, f"{name!r}: this machine has {count} CUDA device(s) (cuda:0 .. cuda:{count - 1})",
                          source)
    return name


def setup_runtime(train_cfg: TrainConfig) -> Runtime:
    """Threads, determinism, device and distributed facts; raises ConfigError for an unusable device."""
    if train_cfg.num_threads is not None:
        torch.set_num_threads(train_cfg.num_threads)
    rank, world, local_rank = 0, 1, 0
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        rank, world = torch.distributed.get_rank(), torch.distributed.get_world_size()
        local_rank = int(os.environ.get("LOCAL_RANK", rank % (torch.cuda.device_count() or 1)))
    name = resolve_device(train_cfg.device, "train.device")
    if name == "cuda":
        name = f"cuda:{local_rank if world > 1 else torch.cuda.current_device()}"
    device = torch.device(name)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    check_precision(train_cfg.precision, device.type)
    # Set either way: a process that ran another trial first (a sweep reuses trial processes) keeps its flags.
    if train_cfg.deterministic:
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
        torch.backends.cudnn.benchmark = False
    torch.use_deterministic_algorithms(train_cfg.deterministic, warn_only=True)
    torch.backends.cudnn.deterministic = train_cfg.deterministic
    return Runtime(device=device, rank=rank, world_size=world)


def wrap_for_distributed(
    raw_model: nn.Module, step: nn.Module, runtime: Runtime, *, freeze_bn: bool, compiled: bool
) -> tuple[nn.Module, nn.Module]:
    """``(raw_model, module the loop calls)``: the training ``step`` unchanged in a single process; under
    torch.distributed DDP around ``step`` (DDP synchronises the gradients of what its own forward runs, and the
    step runs the model and the loss), with ``raw_model``'s BatchNorm → SyncBatchNorm first on CUDA unless
    ``freeze_bn`` (frozen BN has no batch statistics to sync; the conversion is in place, so the step keeps
    its model), compiled after wrapping as PyTorch recommends when the model was compiled."""
    if not runtime.distributed:
        return raw_model, step
    from torch.nn.parallel import DistributedDataParallel

    device = runtime.device
    if device.type == "cuda" and not freeze_bn:
        raw_model = nn.SyncBatchNorm.convert_sync_batchnorm(raw_model)
        wrapped = DistributedDataParallel(step, device_ids=[device.index], output_device=device.index)
    else:
        wrapped = DistributedDataParallel(step)
    return raw_model, (torch.compile(wrapped) if compiled else wrapped)
