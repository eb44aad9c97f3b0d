"""One trainer for every model: :func:`train` (config → checkpoints, metrics, MLflow run).

The loop, per optimizer step ``t`` (``step = t + 1`` after it)::

    batch  = next(loader)                                   # left, right [B, 3, H, W]; disp [B, H, W]
    with autocast(train.precision):                         # acfnet.precision: fp32 | bf16 | fp16 (CUDA)
        outputs = model(left, right)                        # list of {"cost", "disp", ...} (first → last)
        total, terms = loss(outputs, disp)                  # Eq. 7 over the outputs (acfnet.losses.AcfLoss)
    NaN / inf guard on the loss terms → NonFiniteLossError (nothing saved)
    backward (GradScaler for fp16) → unscale → clip_grad_norm_(train.grad_clip) → guard on the gradient norm
    optimizer.step()  (RMSprop lr 1e-3 as in the paper, or Adam) → scheduler.step() (per step; schedules.py)
    log every train.log_every, evaluate every train.eval_every, checkpoint every train.checkpoint_every

**Reproducibility.** Python / NumPy / torch are seeded with ``train.seed`` before the model is built. The
training order is a seeded permutation per epoch (:class:`ResumableSampler`, which is also the distributed
sampler); each sample's random augmentation runs with the global RNGs re-seeded from
``(seed, epoch, index)`` (:class:`EpochSeededDataset`), so the data a step sees depends neither on the number
of DataLoader workers nor on where a run was interrupted. Evaluation runs inside a saved/restored RNG state,
so it never perturbs training. A checkpoint holds model, optimizer, scheduler, GradScaler, every RNG state and
``(epoch, batch_in_epoch)``; a run stopped after step k and resumed yields the same per-step losses as an
uninterrupted run (tested on CPU, bitwise).

**Distributed.** When ``torch.distributed`` is initialised (the orchestrator's Ray Train / DDP workers), the
model is wrapped in ``DistributedDataParallel`` (BatchNorm → SyncBatchNorm on CUDA unless ``train.freeze_bn``
keeps BatchNorm in eval mode; gloo works on CPU), each
rank reads its shard of the same seeded permutation, and only rank 0 evaluates, writes checkpoints, tracks to
MLflow and calls the callbacks. ``train.batch_size`` is per process: the global batch is
``batch_size × world_size`` (the paper: batch 3 = 1 per GPU × 3 GPUs).
"""

from __future__ import annotations

import json
import logging
import math
import os
import random
import shutil
import time
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset, Sampler

from acfnet.atomic import atomic_write_text
from acfnet.config import ExperimentConfig, TrainConfig, dump_yaml, flatten, to_dict
from acfnet.data.loader import cap_num_workers
from acfnet.engine.checkpoint import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    capture_rng_state,
    extract_model_state,
    load_checkpoint,
    load_model_state,
    prune_step_checkpoints,
    remove_stale_checkpoint_temps,
    restore_rng_state,
    save_checkpoint,
    scan_step_checkpoints,
    step_checkpoint_name,
)
from acfnet.engine.schedules import build_scheduler
from acfnet.engine.step import EagerHeadStep, PlainStep, build_step
from acfnet.errors import AcfnetError, CheckpointError, ConfigError
from acfnet.models.record import MODEL_OPTIONS_KEY, record_for
from acfnet.precision import autocast, check_precision

LOGGER = logging.getLogger(__name__)

CHECKPOINT_DIR = "checkpoints"
BEST_CHECKPOINT = "best.pt"
METRICS_LOG = "metrics.jsonl"
CONFIG_FILE = "config.yaml"
#: data.dataset → the benchmark protocol used when eval.benchmark is null.
DATASET_BENCHMARKS = {"motorcycle": "middlebury"}

EvaluateFn = Callable[[nn.Module, int, Path, bool], Mapping[str, Any]]
"""``evaluate_fn(model, step, out_dir, final) -> metrics``: runs validation, returns scalar metrics."""


class NonFiniteLossError(AcfnetError, FloatingPointError):
    """Training produced a NaN / inf loss term or gradient; ``report`` says where (step, term, lr, history)."""

    def __init__(self, report: str, *, step: int, bad_terms: Mapping[str, float]) -> None:
        super().__init__(report)
        self.report = report
        self.step = step
        self.bad_terms = dict(bad_terms)


class Callback(Protocol):
    """What the trainer calls (every method optional; only rank 0 calls them).

    ``on_step(step, terms)`` after each optimizer step with the float loss terms (and ``lr``);
    ``on_eval(step, metrics)`` after each validation; ``on_checkpoint(step, path)`` after each checkpoint;
    ``should_stop() -> bool`` after each step: True ends training cleanly (a checkpoint is written first).
    """


@dataclass
class TrainResult:
    """What :func:`train` returns."""

    out_dir: Path
    last_checkpoint: Path | None
    best_checkpoint: Path | None
    final_metrics: dict[str, float]
    best_metric: float | None
    steps: int
    history: list[dict[str, float]] = field(default_factory=list)
    """Per-step records of this invocation: ``step``, ``epoch``, ``lr``, ``grad_norm``, ``samples_per_s`` and
    every loss term (``total``, ``level2/focal``, …)."""
    resumed_from: Path | None = None
    stopped_early: bool = False


# ----------------------------------------------------------------------------------------------------------
# Data order: a seeded, resumable, distributed sampler and per-sample seeding of augmentation
# ----------------------------------------------------------------------------------------------------------
def _derive_seed(*parts: int) -> int:
    """A 32-bit seed from integers (NumPy's SeedSequence: well mixed, platform independent)."""
    return int(np.random.SeedSequence([int(p) & 0xFFFFFFFF for p in parts]).generate_state(1)[0])


class ResumableSampler(Sampler[int]):
    """Seeded per-epoch permutation, sharded over ``world_size`` ranks, that can start mid-epoch.

    Epoch ``e`` uses ``torch.randperm(n, generator=seed(seed, e))`` (or ``range(n)`` without shuffling),
    padded by wrap-around to a multiple of ``world_size`` like ``DistributedSampler``; rank ``r`` takes
    ``perm[r::world_size]``. ``set_epoch(e, skip_samples=k)`` skips the first ``k`` of the rank's samples.
    It yields ``epoch * n + index`` so that :class:`EpochSeededDataset` knows the epoch of each sample.
    """

    def __init__(self, num_samples: int, *, seed: int, shuffle: bool = True, rank: int = 0, world_size: int = 1):
        if num_samples < 1:
            raise ValueError("the training dataset is empty")
        self.num_samples = num_samples
        self.seed = seed
        self.shuffle = shuffle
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
        if self.shuffle:
            generator = torch.Generator().manual_seed(_derive_seed(self.seed, epoch, 0x5A3F))
            order = torch.randperm(self.num_samples, generator=generator).tolist()
        else:
            order = list(range(self.num_samples))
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
            random.seed(sample_seed)
            np.random.seed(sample_seed)  # noqa: NPY002 - transforms may use the legacy global RNG
            torch.manual_seed(sample_seed)
            return self.dataset[index]
        finally:
            restore_rng_state(saved)


def _seed_worker(worker_id: int) -> None:
    """DataLoader worker init: seed Python and NumPy from torch's per-worker seed (torch seeds only itself)."""
    seed = torch.initial_seed() % 2**32
    random.seed(seed)
    np.random.seed(seed)  # noqa: NPY002


# ----------------------------------------------------------------------------------------------------------
# Runtime set-up
# ----------------------------------------------------------------------------------------------------------
@dataclass
class Runtime:
    """Device and process-group facts of this process."""

    device: torch.device
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def seed_everything(seed: int) -> None:
    """Seed Python, NumPy and torch (CPU and every CUDA device)."""
    random.seed(seed)
    np.random.seed(seed)  # noqa: NPY002
    torch.manual_seed(seed)


def setup_runtime(train_cfg: TrainConfig) -> Runtime:
    """Threads, determinism, device and distributed facts; raises ConfigError for an unusable device."""
    if train_cfg.num_threads is not None:
        torch.set_num_threads(train_cfg.num_threads)
    rank, world, local_rank = 0, 1, 0
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        rank, world = torch.distributed.get_rank(), torch.distributed.get_world_size()
        local_rank = int(os.environ.get("LOCAL_RANK", rank % max(1, torch.cuda.device_count() or 1)))
    name = train_cfg.device
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ConfigError("train.device", f"{train_cfg.device!r} requested but CUDA is not available; use cpu")
        if name == "cuda":
            name = f"cuda:{local_rank if world > 1 else torch.cuda.current_device()}"
        device = torch.device(name)
        torch.cuda.set_device(device)
    else:
        device = torch.device("cpu")
    check_precision(train_cfg.precision, device.type)
    if train_cfg.deterministic:
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
        torch.use_deterministic_algorithms(True, warn_only=True)
        torch.backends.cudnn.deterministic = True
        torch.backends.cudnn.benchmark = False
    return Runtime(device=device, rank=rank, world_size=world, local_rank=local_rank)


def build_optimizer(params: Sequence[nn.Parameter] | Iterator[nn.Parameter], cfg: TrainConfig) -> torch.optim.Optimizer:
    """RMSprop (paper: "standard settings", i.e. torch's alpha 0.99, eps 1e-8) or Adam, with ``cfg.lr``."""
    params = [p for p in params if p.requires_grad]
    if cfg.optimizer == "rmsprop":
        return torch.optim.RMSprop(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    if cfg.optimizer == "adam":
        return torch.optim.Adam(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    raise ConfigError("train.optimizer", f"unknown optimizer {cfg.optimizer!r}; use rmsprop or adam")


def _to_device(batch: Any, device: torch.device) -> Any:
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, Mapping):
        return {k: _to_device(v, device) for k, v in batch.items()}
    if isinstance(batch, list):
        return [_to_device(v, device) for v in batch]
    return batch


def _float_terms(terms: Mapping[str, Any]) -> dict[str, float]:
    """Scalar loss terms as Python floats (one device sync for all tensor terms)."""
    values: dict[str, float] = {}
    tensor_keys, tensors = [], []
    for key, value in terms.items():
        if isinstance(value, torch.Tensor):
            if value.numel() == 1:
                tensor_keys.append(str(key))
                tensors.append(value.detach().float().reshape(()))
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            values[str(key)] = float(value)
    if tensors:
        devices = {t.device for t in tensors}
        if len(devices) > 1:
            tensors = [t.cpu() for t in tensors]
        values.update(zip(tensor_keys, torch.stack(tensors).tolist()))
    return values


def _scalar_metrics(metrics: Mapping[str, Any]) -> dict[str, float]:
    """The scalar entries of an evaluation result (drops nested per-sample rows)."""
    out = {}
    for key, value in metrics.items():
        if isinstance(value, torch.Tensor) and value.numel() == 1:
            value = value.item()
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            out[str(key)] = float(value)
    return out


def _format_terms(terms: Mapping[str, float]) -> str:
    return ", ".join(f"{k}={v:.6g}" for k, v in terms.items())


# ----------------------------------------------------------------------------------------------------------
# The trainer
# ----------------------------------------------------------------------------------------------------------
class Trainer:
    """The training loop over given components (``train`` builds them from a config).

    ``cfg`` needs ``name``, ``train`` (:class:`TrainConfig`), ``eval`` and ``tracking`` sections and must be a
    dataclass (it is stored in checkpoints with :func:`acfnet.config.to_dict`). ``model(left, right)``
    returns the output list; ``loss_fn(outputs, disp)`` returns ``(total, terms)``. ``train_dataset`` items
    are dicts of tensors batched by ``collate_fn``. ``evaluate_fn`` (optional) validates the model.
    """

    def __init__(
        self,
        cfg: Any,
        *,
        model: nn.Module,
        loss_fn: Callable[..., tuple[torch.Tensor, Mapping[str, torch.Tensor]]],
        train_dataset: Dataset,
        out_dir: str | os.PathLike[str],
        collate_fn: Callable[[list[Any]], Any] | None = None,
        evaluate_fn: EvaluateFn | None = None,
        callbacks: Sequence[Any] | Any | None = None,
        runtime: Runtime | None = None,
        num_workers: int = 0,
        tracker: Any = None,
    ) -> None:
        self.cfg = cfg
        self.tcfg: TrainConfig = cfg.train
        self.runtime = runtime or setup_runtime(self.tcfg)
        self.device = self.runtime.device
        self.out_dir = Path(out_dir)
        self.ckpt_dir = self.out_dir / CHECKPOINT_DIR
        # `model` may be torch.compile'd: checkpoints hold the original module's state (no "_orig_mod.").
        self.compiled = hasattr(model, "_orig_mod")
        self.raw_model: nn.Module = getattr(model, "_orig_mod", model).to(self.device)
        self.forward_model = model
        self.loss_fn = loss_fn
        self.evaluate_fn = evaluate_fn
        if callbacks is None:
            callbacks = []
        elif not isinstance(callbacks, (list, tuple)):
            callbacks = [callbacks]
        self.callbacks = list(callbacks) if self.runtime.is_main else []
        self.num_workers = num_workers = cap_num_workers(num_workers)
        self.tracker = tracker
        self.config_dict = to_dict(cfg)
        # What the weights compute beyond their shapes (acfnet.models.record): every checkpoint carries it.
        self.model_record = record_for(self.raw_model, cfg)

        self.sampler = ResumableSampler(
            len(train_dataset),  # type: ignore[arg-type]
            seed=self.tcfg.seed,
            rank=self.runtime.rank,
            world_size=self.runtime.world_size,
        )
        per_rank = self.sampler.per_rank
        if per_rank < self.tcfg.batch_size:
            raise ConfigError(
                "train.batch_size",
                f"is {self.tcfg.batch_size} but each process only has {per_rank} training samples; lower it",
            )
        self.steps_per_epoch = per_rank // self.tcfg.batch_size  # drop_last: every batch is full
        self.total_steps = self._total_steps()
        self.loader_generator = torch.Generator()
        self.loader = DataLoader(
            EpochSeededDataset(train_dataset, self.tcfg.seed),
            batch_size=self.tcfg.batch_size,
            sampler=self.sampler,
            collate_fn=collate_fn,
            num_workers=num_workers,
            drop_last=True,
            generator=self.loader_generator,
            worker_init_fn=_seed_worker if num_workers > 0 else None,
            pin_memory=self.device.type == "cuda",
            persistent_workers=False,
        )

        # The training step (acfnet.engine.step): the memory-saving EagerHeadStep for a StereoModel with the
        # AcfLoss and train.memory_efficient, else loss(model(...)). DDP wraps the step, whose forward it runs
        # (and is compiled after wrapping); without DDP a compiled model's step is compiled here.
        step: nn.Module = build_step(self.raw_model, loss_fn, memory_efficient=self.tcfg.memory_efficient)
        if self.compiled and not self.runtime.distributed:
            step = torch.compile(step) if isinstance(step, EagerHeadStep) else PlainStep(self.forward_model, loss_fn)
        self.train_step = step
        self.model = self._wrap_model()
        self.optimizer = build_optimizer(self.raw_model.parameters(), self.tcfg)
        self.scheduler = build_scheduler(
            self.optimizer,
            lr_milestones=self.tcfg.lr_milestones,
            lr_gamma=self.tcfg.lr_gamma,
            warmup_steps=self.tcfg.warmup_steps,
            steps_per_epoch=self.steps_per_epoch,
        )
        self.use_scaler = self.tcfg.precision == "fp16"
        self.scaler = torch.amp.GradScaler("cuda") if self.use_scaler else None

        self.step = 0
        self.epoch = 0
        self.batch_in_epoch = 0
        self.best_value: float | None = None
        self.best_step: int | None = None
        self.last_metrics: dict[str, float] = {}
        self.last_eval_step: int | None = None
        self.history: list[dict[str, float]] = []
        self.last_checkpoint: Path | None = None
        self.resumed_from: Path | None = None

    # -- set-up helpers --------------------------------------------------------------------------------
    def _total_steps(self) -> int:
        limits = []
        if self.tcfg.epochs is not None:
            limits.append(self.tcfg.epochs * self.steps_per_epoch)
        if self.tcfg.max_steps is not None:
            limits.append(self.tcfg.max_steps)
        return min(limits)

    def _wrap_model(self) -> nn.Module:
        """The module the loop calls: the training step, or DDP around it (compiled after wrapping, as
        PyTorch recommends) when torch.distributed is initialised."""
        if not self.runtime.distributed:
            return self.train_step
        from torch.nn.parallel import DistributedDataParallel

        if self.device.type == "cuda" and not self.tcfg.freeze_bn:  # frozen BN has no batch statistics to sync
            self.raw_model = nn.SyncBatchNorm.convert_sync_batchnorm(self.raw_model)
            wrapped = DistributedDataParallel(
                self.train_step, device_ids=[self.device.index], output_device=self.device.index
            )
        else:
            wrapped = DistributedDataParallel(self.train_step)
        return torch.compile(wrapped) if self.compiled else wrapped

    def _set_train_mode(self) -> None:
        """``model.train()``; with ``train.freeze_bn`` every BatchNorm layer is then put back in eval mode
        (running statistics used and not updated, affine parameters still trained). Called at the start of
        the loop and after every evaluation, which switches the whole model to eval and back."""
        self.raw_model.train()
        self.model.train()
        if self.tcfg.freeze_bn:
            for module in self.raw_model.modules():
                if isinstance(module, nn.modules.batchnorm._BatchNorm):
                    module.eval()

    def _barrier(self) -> None:
        if self.runtime.distributed:
            torch.distributed.barrier()

    # -- checkpoints -----------------------------------------------------------------------------------
    def _payload(self) -> dict[str, Any]:
        epoch, batch_in_epoch = self.epoch, self.batch_in_epoch
        if batch_in_epoch >= self.steps_per_epoch:
            epoch, batch_in_epoch = epoch + 1, 0
        best = None
        if self.best_value is not None:
            best = {
                "metric": self.tcfg.best_metric,
                "mode": self.tcfg.best_mode,
                "value": self.best_value,
                "step": self.best_step,
            }
        return {
            "format": CHECKPOINT_FORMAT,
            "version": CHECKPOINT_VERSION,
            "step": self.step,
            "epoch": epoch,
            "batch_in_epoch": batch_in_epoch,
            "model": self.raw_model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "scaler": self.scaler.state_dict() if self.scaler is not None else None,
            "rng": capture_rng_state(),
            "config": self.config_dict,
            MODEL_OPTIONS_KEY: self.model_record,
            "metrics": dict(self.last_metrics),
            "best": best,
            "world_size": self.runtime.world_size,
            "torch_version": str(torch.__version__),
        }

    def save_checkpoint(self) -> Path:
        """Write ``checkpoints/step-XXXXXXXX.pt`` (rank 0), prune to ``keep_last``; returns its path."""
        path = self.ckpt_dir / step_checkpoint_name(self.step)
        if self.runtime.is_main:
            save_checkpoint(path, self._payload())
            prune_step_checkpoints(self.ckpt_dir, self.tcfg.keep_last)
            for callback in self.callbacks:
                if hasattr(callback, "on_checkpoint"):
                    callback.on_checkpoint(self.step, path)
        self._barrier()
        self.last_checkpoint = path
        return path

    def _restore(self, path: Path, payload: Mapping[str, Any]) -> None:
        if payload.get("format") != CHECKPOINT_FORMAT:
            raise CheckpointError(f"{path}: not an acfnet training checkpoint (cannot resume from it)")
        load_model_state(self.raw_model, extract_model_state(payload, str(path)), str(path))
        try:
            self.optimizer.load_state_dict(payload["optimizer"])
            self.scheduler.load_state_dict(payload["scheduler"])
        except (KeyError, ValueError, RuntimeError) as exc:
            raise CheckpointError(f"{path}: optimizer / scheduler state does not fit this run: {exc}") from None
        if self.scaler is not None and payload.get("scaler"):
            self.scaler.load_state_dict(payload["scaler"])
        self.step = int(payload["step"])
        self.epoch = int(payload["epoch"])
        self.batch_in_epoch = int(payload["batch_in_epoch"])
        self.last_metrics = dict(payload.get("metrics") or {})
        best = payload.get("best")
        if best and best.get("metric") == self.tcfg.best_metric:
            self.best_value, self.best_step = float(best["value"]), best.get("step")
        if int(payload.get("world_size", 1)) != self.runtime.world_size:
            LOGGER.warning(
                "%s was written with world size %s, resuming with %s: the data order changes",
                path,
                payload.get("world_size"),
                self.runtime.world_size,
            )
        restore_rng_state(payload["rng"])
        self.resumed_from = path
        self.last_checkpoint = path

    def _prepare_out_dir(self, resume: bool) -> None:
        """Create ``out_dir``, delete temporaries a killed writer left, move the old run aside for a fresh
        start (``checkpoints.old-<time>/``, ``metrics.old-<time>.jsonl``), write ``config.yaml``."""
        if self.runtime.is_main:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            for stale_temp in remove_stale_checkpoint_temps(self.ckpt_dir):
                LOGGER.warning("deleted %s, the temporary file of a write that was killed", stale_temp)
            if not resume:
                stamp = time.strftime("%Y%m%d-%H%M%S")
                if self.ckpt_dir.exists() and any(self.ckpt_dir.iterdir()):
                    stale = self.out_dir / f"{CHECKPOINT_DIR}.old-{stamp}"
                    shutil.move(str(self.ckpt_dir), stale)
                    LOGGER.warning("fresh start: moved the previous checkpoints of %s to %s", self.out_dir, stale)
                log = self.out_dir / METRICS_LOG
                if log.is_file():
                    old_log = log.with_name(f"{log.stem}.old-{stamp}{log.suffix}")
                    os.replace(log, old_log)
                    LOGGER.warning("fresh start: moved the previous metrics log of %s to %s", self.out_dir, old_log)
            dump_yaml(self.cfg, self.out_dir / CONFIG_FILE)
        self._barrier()

    def _resume(self) -> None:
        """Continue from the newest usable step checkpoint of ``checkpoints/`` (newer unusable ones are skipped
        with a warning). With no usable one, start at step 0 only if the folder holds no earlier result: if it
        has step checkpoints (all unusable) or a ``best.pt``, raise CheckpointError naming them and the choices,
        since starting over would overwrite ``best.pt`` and mix two runs in ``metrics.jsonl``."""
        scan = scan_step_checkpoints(self.ckpt_dir)
        for _, reason in scan.rejected:
            warnings.warn(f"skipping unusable checkpoint: {reason}", RuntimeWarning, stacklevel=3)
        if scan.found is not None:
            self._restore(*scan.found)
            self._truncate_log()
            LOGGER.info("resumed %s from %s (step %d)", self.out_dir, scan.found[0], self.step)
            return
        best = self.ckpt_dir / BEST_CHECKPOINT
        if scan.rejected or best.is_file():
            raise CheckpointError(self._cannot_resume_message(scan.rejected, best))
        self._truncate_log()  # step 0: drop the records of an attempt killed before its first checkpoint

    def _cannot_resume_message(self, rejected: Sequence[tuple[Path, str]], best: Path) -> str:
        found = "; ".join(reason for _, reason in rejected) or "there is no step checkpoint"
        if best.is_file():
            try:
                best_step = int(load_checkpoint(best)["step"])
                keep = (f"its {best.name} (step {best_step}) is a finished result that starting over would "
                        f"overwrite; to resume from it, copy it to {self.ckpt_dir / step_checkpoint_name(best_step)}")
            except (CheckpointError, KeyError, TypeError, ValueError) as exc:
                keep = f"its {best.name} is not usable either ({exc})"
        else:
            keep = "starting over here would mix two runs in its metrics log"
        return (
            f"{self.ckpt_dir}: no usable checkpoint to resume from ({found}). Nothing was changed: {keep}. "
            f"Either start over with --fresh (train(..., resume=False)), which moves the old checkpoints and "
            f"metrics log aside, or put a checkpoint to resume from into {self.ckpt_dir} as "
            f"step-<its step, 8 digits>.pt."
        )

    # -- logging ---------------------------------------------------------------------------------------
    def _append_log(self, record: Mapping[str, Any]) -> None:
        if not self.runtime.is_main:
            return
        with (self.out_dir / METRICS_LOG).open("a", encoding="utf-8") as handle:
            handle.write(json.dumps(record) + "\n")

    def _truncate_log(self) -> None:
        """After a resume at step k (0: a start): rewrite the log (atomically) without the records that will
        be written again — steps after k, and at k the final evaluation's if the run is already complete
        (it runs again) — and without a torn last line of a killed write. Each step then appears once."""
        log = self.out_dir / METRICS_LOG
        if not self.runtime.is_main or not log.is_file():
            return
        final_eval_again = self.step >= self.total_steps
        kept = []
        for line in log.read_text(encoding="utf-8").splitlines():
            try:
                record = json.loads(line)
                step = int(record.get("step", 0))
            except (ValueError, AttributeError, TypeError):
                continue
            if step > self.step or (final_eval_again and step == self.step and record.get("kind") == "eval"):
                continue
            kept.append(line)
        atomic_write_text(log, "".join(f"{line}\n" for line in kept))

    # -- evaluation ------------------------------------------------------------------------------------
    def _is_better(self, value: float) -> bool:
        if not math.isfinite(value):
            return False
        if self.best_value is None:
            return True
        return value < self.best_value if self.tcfg.best_mode == "min" else value > self.best_value

    def evaluate(self, final: bool = False) -> dict[str, float]:
        """Validate on rank 0 (RNG states saved and restored around it), update the best checkpoint."""
        metrics: dict[str, float] = {}
        if self.evaluate_fn is None:
            return metrics
        if self.runtime.is_main:
            rng = capture_rng_state()
            try:
                folder = self.out_dir / "eval" / ("final" if final else f"step-{self.step:08d}")
                self.raw_model.eval()
                metrics = _scalar_metrics(self.evaluate_fn(self.raw_model, self.step, folder, final))
            finally:
                restore_rng_state(rng)
                self._set_train_mode()
            self.last_metrics = metrics
            self.last_eval_step = self.step
            self._append_log({"kind": "eval", "step": self.step, **metrics})
            if self.tracker is not None:
                self.tracker.log_metrics({f"val/{k}": v for k, v in metrics.items()}, self.step)
            value = metrics.get(self.tcfg.best_metric)
            if value is None:
                LOGGER.warning(
                    "train.best_metric %r is not among the validation metrics (%s); no best checkpoint",
                    self.tcfg.best_metric,
                    ", ".join(sorted(metrics)[:12]),
                )
            elif self._is_better(value):
                self.best_value, self.best_step = value, self.step
                save_checkpoint(self.ckpt_dir / BEST_CHECKPOINT, self._payload())
            for callback in self.callbacks:
                if hasattr(callback, "on_eval"):
                    callback.on_eval(self.step, metrics)
        self._barrier()
        return metrics

    # -- the guard -------------------------------------------------------------------------------------
    def _non_finite(self, what: str, bad: Mapping[str, float], terms: Mapping[str, float], lr: float) -> None:
        last = next((h for h in reversed(self.history)), None)
        last_text = (
            f"last finite step {int(last['step'])}: {_format_terms({k: v for k, v in last.items() if k != 'step'})}"
            if last
            else "no finite step before it"
        )
        resume_hint = (
            f"the latest checkpoint is {self.last_checkpoint}" if self.last_checkpoint else "no checkpoint was written"
        )
        report = (
            f"non-finite {what} at step {self.step + 1} (epoch {self.epoch}, batch {self.batch_in_epoch} of the "
            f"epoch): {_format_terms(bad)}; all terms: {_format_terms(terms)}; lr = {lr:.6g}; {last_text}. "
            f"Nothing was saved for this step ({resume_hint}). Try a lower train.lr, train.grad_clip, "
            f"train.precision=fp32, or check the data of this batch."
        )
        raise NonFiniteLossError(report, step=self.step + 1, bad_terms=bad)

    def _any_rank(self, flag: bool) -> bool:
        if not self.runtime.distributed:
            return flag
        tensor = torch.tensor([1.0 if flag else 0.0], device=self.device if self.device.type == "cuda" else "cpu")
        torch.distributed.all_reduce(tensor, op=torch.distributed.ReduceOp.MAX)
        return bool(tensor.item() > 0)

    # -- the loop --------------------------------------------------------------------------------------
    def _forward_loss(self, batch: Mapping[str, Any]) -> tuple[torch.Tensor, Mapping[str, Any]]:
        """``(total, terms)`` of one batch from the training step (:mod:`acfnet.engine.step`; through DDP when
        distributed). With fp16 the step gets the loss scale for the gradients it computes in its forward."""
        scale = float(self.scaler.get_scale()) if self.scaler is not None else 1.0
        return self.model(batch["left"], batch["right"], batch["disp"], grad_scale=scale)

    def _train_step(self, batch: Mapping[str, Any]) -> dict[str, float]:
        batch = _to_device(batch, self.device)
        lr = float(self.optimizer.param_groups[0]["lr"])
        self.optimizer.zero_grad(set_to_none=True)
        with autocast(self.tcfg.precision, self.device.type):
            total, terms = self._forward_loss(batch)
        values = _float_terms(terms)
        values.setdefault("total", float(total.detach().float().item()))
        bad = {k: v for k, v in values.items() if not math.isfinite(v)}
        if self._any_rank(bool(bad) or not math.isfinite(values["total"])):
            self._non_finite("loss", bad or {"total": values["total"]}, values, lr)
        if self.scaler is not None:
            self.scaler.scale(total).backward()
            self.scaler.unscale_(self.optimizer)
        else:
            total.backward()
        max_norm = self.tcfg.grad_clip if self.tcfg.grad_clip is not None else math.inf
        grad_norm = float(torch.nn.utils.clip_grad_norm_(self.raw_model.parameters(), max_norm))
        if self.scaler is not None:
            # fp16: an inf/NaN gradient means the loss scale was too large; GradScaler skips the step.
            self.scaler.step(self.optimizer)
            self.scaler.update()
        else:
            if not math.isfinite(grad_norm):
                self._non_finite("gradient norm", {"grad_norm": grad_norm}, values, lr)
            self.optimizer.step()
        self.scheduler.step()
        return {**values, "lr": lr, "grad_norm": grad_norm}

    def _should_stop(self) -> bool:
        stop = any(bool(cb.should_stop()) for cb in self.callbacks if hasattr(cb, "should_stop"))
        return self._any_rank(stop)

    def run(self, resume: bool = True) -> TrainResult:
        """Train until ``total_steps`` (or a callback's ``should_stop``); resume from the latest valid
        checkpoint of ``out_dir`` when ``resume``."""
        self._prepare_out_dir(resume)
        if resume:
            self._resume()
        if self.tracker is not None:
            self.tracker.start(
                flatten(self.cfg),
                tags={"acfnet.out_dir": str(self.out_dir.resolve()), "acfnet.world_size": str(self.runtime.world_size)},
            )
        status = "FAILED"
        try:
            result = self._loop()
            status = "KILLED" if result.stopped_early else "FINISHED"
            return result
        except KeyboardInterrupt:
            status = "KILLED"
            raise
        except NonFiniteLossError as exc:
            if self.tracker is not None:
                self.tracker.set_tags({"acfnet.failure": exc.report[:5000]})
            raise
        finally:
            if self.tracker is not None:
                self.tracker.close(status)

    def _loop(self) -> TrainResult:
        progress = None
        if self.tcfg.progress and self.runtime.is_main:
            from tqdm.auto import tqdm

            progress = tqdm(
                total=self.total_steps, initial=self.step, unit="step", dynamic_ncols=True, desc=self.cfg.name
            )
        global_batch = self.tcfg.batch_size * self.runtime.world_size
        stopped = False
        speed: float | None = None
        self._set_train_mode()
        try:
            while self.step < self.total_steps and not stopped:
                if self.batch_in_epoch >= self.steps_per_epoch:
                    self.epoch, self.batch_in_epoch = self.epoch + 1, 0
                self.sampler.set_epoch(self.epoch, skip_samples=self.batch_in_epoch * self.tcfg.batch_size)
                self.loader_generator.manual_seed(_derive_seed(self.tcfg.seed, self.epoch, 0xDA7A))
                tick = time.perf_counter()
                for batch in self.loader:
                    record = self._train_step(batch)
                    self.step += 1
                    self.batch_in_epoch += 1
                    now = time.perf_counter()
                    rate = global_batch / max(now - tick, 1e-9)
                    tick = now
                    speed = rate if speed is None else 0.9 * speed + 0.1 * rate
                    record = {"step": float(self.step), "epoch": float(self.epoch), **record, "samples_per_s": rate}
                    self.history.append(record)
                    for callback in self.callbacks:
                        if hasattr(callback, "on_step"):
                            callback.on_step(self.step, {k: v for k, v in record.items() if k != "step"})
                    if self.step % self.tcfg.log_every == 0 or self.step == self.total_steps:
                        self._append_log({"kind": "train", **record, "step": self.step})
                        if self.tracker is not None:
                            self.tracker.log_metrics(
                                {f"train/{k}": v for k, v in record.items() if k not in ("step",)}, self.step
                            )
                    if progress is not None:
                        progress.update(1)
                        progress.set_postfix(loss=f"{record.get('total', float('nan')):.4g}", samples_s=f"{speed:.2f}")
                    last_step = self.step >= self.total_steps
                    if self.tcfg.eval_every and self.step % self.tcfg.eval_every == 0 and not last_step:
                        self.evaluate()
                    stopped = self._should_stop() and not last_step
                    if (self.tcfg.checkpoint_every and self.step % self.tcfg.checkpoint_every == 0) or stopped:
                        if not last_step:
                            self.save_checkpoint()
                    if last_step or stopped:
                        break
                    tick = time.perf_counter()
                else:
                    continue  # epoch exhausted: the while loop moves to the next epoch
        finally:
            if progress is not None:
                progress.close()
        try:
            if not stopped:
                self.evaluate(final=True)
        finally:  # the trained weights are saved even if the final evaluation fails
            if self.last_checkpoint is None or self.last_checkpoint.name != step_checkpoint_name(self.step):
                self.save_checkpoint()
        best_path = self.ckpt_dir / BEST_CHECKPOINT
        if self.tracker is not None and self.runtime.is_main:
            for name in (CONFIG_FILE, METRICS_LOG):
                self.tracker.log_artifact(self.out_dir / name)
            eval_dir = self.out_dir / "eval" / "final"
            if eval_dir.is_dir():
                self.tracker.log_artifact(eval_dir, "eval")
            if getattr(self.cfg.tracking, "log_checkpoint", True) and self.last_checkpoint is not None:
                self.tracker.log_artifact(self.last_checkpoint, "checkpoints")
        return TrainResult(
            out_dir=self.out_dir,
            last_checkpoint=self.last_checkpoint,
            best_checkpoint=best_path if best_path.is_file() else None,
            final_metrics=dict(self.last_metrics),
            best_metric=self.best_value,
            steps=self.step,
            history=self.history,
            resumed_from=self.resumed_from,
            stopped_early=stopped,
        )


# ----------------------------------------------------------------------------------------------------------
# From a config
# ----------------------------------------------------------------------------------------------------------
def default_benchmark(cfg: ExperimentConfig) -> str:
    """``eval.benchmark``, else the dataset's (``data.benchmark`` or the dataset name)."""
    if cfg.eval.benchmark:
        return cfg.eval.benchmark
    dataset = str(getattr(cfg.data, "dataset", "sceneflow"))
    return DATASET_BENCHMARKS.get(dataset, dataset)


def make_evaluator(cfg: ExperimentConfig, device: torch.device) -> EvaluateFn:
    """``evaluate_fn`` for :class:`Trainer`: ``evaluate_model`` on ``eval.split`` (built on first use; plots
    only at the final evaluation)."""
    state: dict[str, Any] = {}

    def run(model: nn.Module, step: int, out_dir: Path, final: bool) -> Mapping[str, Any]:
        from acfnet.evaluation.run import evaluate_model

        if "loader" not in state:
            state["loader"] = build_eval_loader(cfg)
        return evaluate_model(
            model,
            state["loader"],
            benchmark=default_benchmark(cfg),
            max_disp=cfg.model.max_disp,
            device=device,
            precision=cfg.train.precision,
            out_dir=out_dir,
            plots=cfg.eval.plots and final,
        )

    return run


def build_eval_loader(cfg: ExperimentConfig, split: str | None = None) -> Any:
    """The evaluation DataLoader of ``split`` (default ``eval.split``), limited to ``eval.max_samples``."""
    from torch.utils.data import Subset

    from acfnet.data import build_dataset, make_loader

    dataset = build_dataset(cfg.data, split or cfg.eval.split, max_disp=cfg.model.max_disp)
    if cfg.eval.max_samples is not None and cfg.eval.max_samples < len(dataset):
        dataset = Subset(dataset, range(cfg.eval.max_samples))
    return make_loader(
        dataset,
        batch_size=cfg.eval.batch_size,
        shuffle=False,
        num_workers=int(getattr(cfg.data, "num_workers", 0)),
        seed=cfg.train.seed,
    )


def _collate_fn() -> Callable[[list[Any]], Any] | None:
    try:
        from acfnet.data import collate
    except ImportError:
        return None
    return collate


def train(
    cfg: ExperimentConfig,
    out_dir: str | os.PathLike[str] | None = None,
    *,
    resume: bool = True,
    callbacks: Sequence[Any] | Any | None = None,
) -> TrainResult:
    """Train ``cfg`` into ``out_dir`` (default ``cfg.out_dir``); resume from its latest valid checkpoint.

    Returns a :class:`TrainResult`. Raises ConfigError before any work for an unusable setting,
    CheckpointError for a bad ``init_checkpoint`` / resume checkpoint and NonFiniteLossError (with a
    report) if the loss diverges.
    """
    from acfnet.data import NamedErrorDataset, build_dataset
    from acfnet.models.stereo import build_model
    from acfnet.objective import AcfLoss
    from acfnet.tracking import Tracker

    cfg.validate()
    runtime = setup_runtime(cfg.train)
    out = Path(out_dir) if out_dir is not None else cfg.resolved_out_dir()
    seed_everything(cfg.train.seed)
    model = build_model(cfg.model, s=cfg.loss.s, eps=cfg.loss.eps)
    if cfg.train.init_checkpoint:
        load_initial_weights(model, cfg.train.init_checkpoint, strict=cfg.train.init_strict)
    model = _prepare(model, cfg, runtime)
    loss_fn = AcfLoss(cfg.loss, cfg.model)
    train_dataset = NamedErrorDataset(build_dataset(cfg.data, "train", max_disp=cfg.model.max_disp))
    tracker = None
    if runtime.is_main and cfg.tracking.enabled:
        tracker = Tracker(cfg.tracking, out_dir=out, run_name=cfg.name, resume=resume)
    trainer = Trainer(
        cfg,
        model=model,
        loss_fn=loss_fn,
        train_dataset=train_dataset,
        out_dir=out,
        collate_fn=_collate_fn(),
        evaluate_fn=make_evaluator(cfg, runtime.device),
        callbacks=callbacks,
        runtime=runtime,
        num_workers=int(getattr(cfg.data, "num_workers", 0)),
        tracker=tracker,
    )
    return trainer.run(resume=resume)


def _prepare(model: nn.Module, cfg: ExperimentConfig, runtime: Runtime) -> nn.Module:
    """Runtime options of the model (channels_last, compile, cudnn.benchmark) via the model package."""
    from acfnet.models.stereo import prepare_model

    prepared = prepare_model(model, runtime.device)
    if cfg.train.deterministic:
        torch.backends.cudnn.benchmark = False
    return prepared


def _is_converted_psmnet(payload: Mapping[str, Any]) -> bool:
    """Whether ``payload`` is the output of :func:`acfnet.models.psmnet_import.convert_psmnet_checkpoint`."""
    from acfnet.models.psmnet_import import CONVERTED_FORMAT

    return payload.get("format") == CONVERTED_FORMAT and "imported_from" in payload and "model" in payload


def _warn_if_function_changes(payload: Mapping[str, Any], model: nn.Module, source: str) -> None:
    """Warn (naming each key and both values) where ``model`` would make the imported weights compute something
    else than they were trained for, e.g. PSMNet weights of ``align_corners: true`` in a model with ``false``."""
    from acfnet.models.config import ModelConfig
    from acfnet.models.record import format_value, import_differences, read_model_record

    target = getattr(model, "cfg", None)
    record = read_model_record(payload, source)
    if not isinstance(target, ModelConfig) or record is None:
        return
    differences = import_differences(record, target, s=float(getattr(model, "s", 1.0)),
                                     eps=float(getattr(model, "eps", 1.0)))
    if differences:
        pairs = "; ".join(f"{key}: weights {format_value(a)}, model {format_value(b)}" for key, a, b in differences)
        agree = " ".join(f"{key}={format_value(a)}" for key, a, _ in differences)
        LOGGER.warning(
            "%s: fine-tuning changes what the imported weights compute (%s); they start from a function they were "
            "not trained for. To keep it, set %s (on the command line or in the config)",
            source, pairs, agree,
        )


def load_initial_weights(model: nn.Module, path: str, *, strict: bool = True) -> None:
    """Initialise ``model`` from checkpoint ``path`` (``train.init_checkpoint``): any acfnet checkpoint or a
    converted PSMNet file. ``strict``: every tensor must match (else CheckpointError naming them); not
    strict: tensors of equal name and shape are loaded, the rest keep their initialisation (logged)."""
    source = f"train.init_checkpoint {path}"
    payload = load_checkpoint(path)
    _warn_if_function_changes(payload, model, source)
    if _is_converted_psmnet(payload) and getattr(getattr(model, "cfg", None), "backbone", None) == "psmnet":
        # PSMNet weights (``python -m acfnet convert-psmnet``) initialise the backbone one to one, whatever the
        # variant; the upsampling and CENet layers of uniform/adaptive keep their own initialisation.
        from acfnet.models.psmnet_import import load_psmnet_into

        report = load_psmnet_into(model, payload["model"], source=source)  # type: ignore[arg-type]
        LOGGER.info("%s: PSMNet backbone loaded (%d tensors, %d negated); %d tensors keep their initialisation",
                    source, len(report.loaded), len(report.negated), len(report.kept_own_init))
        return
    state = extract_model_state(payload, source)
    if strict:
        load_model_state(model, state, source)
        return
    own = model.state_dict()
    usable = {k: v for k, v in state.items() if k in own and tuple(v.shape) == tuple(own[k].shape)}
    if not usable:
        raise CheckpointError(f"{source}: no tensor of the checkpoint fits the model (wrong architecture?)")
    model.load_state_dict(usable, strict=False)
    kept = sorted(set(own) - set(usable))
    LOGGER.warning(
        "%s: loaded %d of %d tensors; %d keep their initialisation (%s%s)",
        source,
        len(usable),
        len(own),
        len(kept),
        ", ".join(kept[:6]),
        " …" if len(kept) > 6 else "",
    )


__all__ = [
    "BEST_CHECKPOINT",
    "CHECKPOINT_DIR",
    "Callback",
    "EpochSeededDataset",
    "NonFiniteLossError",
    "ResumableSampler",
    "TrainResult",
    "Trainer",
    "build_optimizer",
    "default_benchmark",
    "make_evaluator",
    "seed_everything",
    "setup_runtime",
    "train",
]
