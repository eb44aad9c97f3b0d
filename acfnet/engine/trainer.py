"""The training loop: :class:`Trainer` runs optimizer steps over given components and calls its hooks.

The loop, per optimizer step ``t`` (``step = t + 1`` after it)::

    batch  = next(loader)                                   # left, right [B, 3, H, W]; disp [B, H, W]
    with autocast(train.precision):                         # acfnet.precision: fp32 | bf16 | fp16 (CUDA)
        outputs = model(left, right)                        # list of {"cost", "disp", ...} (first → last)
        total, terms = loss(outputs, disp)                  # Eq. 7 over the outputs (acfnet.objective.AcfLoss)
    NaN / inf guard on the loss terms → NonFiniteLossError (nothing saved)
    backward (GradScaler for fp16) → unscale → clip_grad_norm_(train.grad_clip) → guard on the gradient norm
    optimizer.step()  (RMSprop lr 1e-3 as in the paper, or Adam) → scheduler.step() (per step; schedules.py)
    hooks.after_step → evaluate every train.eval_every (hooks.after_eval) → hooks.should_stop
    → checkpoint every train.checkpoint_every or when stopping (hooks.on_checkpoint)

The Trainer owns the state a checkpoint holds and the files that make a run resumable (step checkpoints,
``best.pt``); whatever only watches the run is a hook (:mod:`acfnet.engine.hooks`: the metrics log, the progress
bar, MLflow tracking, the orchestrator's Tune reporting). :func:`acfnet.engine.build.train` builds the
components from a config.

Reproducibility (seeded data order and augmentation, RNG-isolated evaluation, bitwise resume on CPU) and
distributed training (DDP, rank 0 alone evaluates, writes and has hooks; ``should_stop`` agreed over ranks):
docs/training.md, "Checkpoints and resume" and "Distributed training".
"""

from __future__ import annotations

import logging
import math
import operator
import os
import re
import shutil
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset

from acfnet.atomic import remove_stale_temp_files
from acfnet.config import TrainConfig, dump_yaml, flatten, load_yaml_tree, to_dict
from acfnet.data.loader import cap_num_workers, seed_worker
from acfnet.engine.checkpoint import (
    CHECKPOINT_FILES,
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    capture_rng_state,
    extract_model_state,
    load_checkpoint,
    load_model_state,
    prune_step_checkpoints,
    restore_rng_state,
    save_checkpoint,
    scan_step_checkpoints,
    step_checkpoint_name,
)
from acfnet.engine.data_order import EpochSeededDataset, ResumableSampler, _derive_seed
from acfnet.engine.hooks import HookBase, MetricsLog, ProgressBar
from acfnet.engine.results import (
    BEST_CHECKPOINT,
    CHECKPOINT_DIR,
    CONFIG_FILE,
    METRICS_LOG,
    NonFiniteLossError,
    TrainResult,
)
from acfnet.engine.runtime import Runtime, setup_runtime, wrap_for_distributed
from acfnet.engine.schedules import build_scheduler
from acfnet.engine.step import EagerHeadStep, PlainStep, build_step
from acfnet.errors import CheckpointError, ConfigError
from acfnet.models.record import MODEL_OPTIONS_KEY, record_for
from acfnet.precision import autocast

LOGGER = logging.getLogger(__name__)

EvaluateFn = Callable[[nn.Module, int, Path, bool], Mapping[str, Any]]
"""``evaluate_fn(model, step, out_dir, final) -> metrics``: runs validation, returns scalar metrics."""


def build_optimizer(params: Sequence[nn.Parameter] | Iterator[nn.Parameter], cfg: TrainConfig) -> torch.optim.Optimizer:
    """RMSprop (paper: "standard settings", i.e. torch's alpha 0.99, eps 1e-8) or Adam, with ``cfg.lr``."""
    optimizers = {"rmsprop": torch.optim.RMSprop, "adam": torch.optim.Adam}
    if cfg.optimizer not in optimizers:
        raise ConfigError("train.optimizer", f"unknown optimizer {cfg.optimizer!r}; use rmsprop or adam")
    return optimizers[cfg.optimizer]([p for p in params if p.requires_grad], lr=cfg.lr, weight_decay=cfg.weight_decay)


def _float_terms(terms: Mapping[str, Any]) -> dict[str, float]:
    """Scalar loss terms as Python floats (one device sync for all tensor terms)."""
    values = {str(k): float(v) for k, v in terms.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}
    tensors = {str(k): v.detach().float().reshape(()) for k, v in terms.items()
               if isinstance(v, torch.Tensor) and v.numel() == 1}
    if tensors:
        one_device = len({t.device for t in tensors.values()}) == 1
        values.update(zip(tensors, torch.stack([t if one_device else t.cpu() for t in tensors.values()]).tolist()))
    return values


def _scalar_metrics(metrics: Mapping[str, Any]) -> dict[str, float]:
    """The scalar entries of an evaluation result (drops nested per-sample rows)."""
    values = {str(k): v.item() if isinstance(v, torch.Tensor) and v.numel() == 1 else v for k, v in metrics.items()}
    return {k: float(v) for k, v in values.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}


def _format_terms(terms: Mapping[str, float]) -> str:
    return ", ".join(f"{k}={v:.6g}" for k, v in terms.items())


# ---------------------------------------------------------------------------------------------- The trainer
#: Config keys a resumed run may change: where and how long it runs, not what one step computes.
RESUMABLE_KEYS = re.compile(
    r"(out_dir|name|tracking\..+|data\.(root|num_workers)|eval\.(plots|batch_size)"
    r"|train\.(max_steps|epochs|device|num_threads|progress|log_every|checkpoint_every|keep_last|deterministic"
    r"|memory_efficient|init_checkpoint)|model\.(compile|compile_mode|cudnn_benchmark|channels_last"
    r"|inference_chunk_rows))$"
)


class Trainer:
    """The training loop over given components (``train`` builds them from a config).

    ``cfg`` needs ``name``, ``train`` (:class:`TrainConfig`), ``eval`` and ``tracking`` sections and must be a
    dataclass (it is stored in checkpoints with :func:`acfnet.config.to_dict`). ``model(left, right)``
    returns the output list; ``loss_fn(outputs, disp)`` returns ``(total, terms)``. ``train_dataset`` items
    are dicts of tensors batched by ``collate_fn``. ``evaluate_fn`` (optional) validates the model.
    ``hooks`` (:class:`acfnet.engine.hooks.HookBase`, rank 0 only) run in the given order, followed by the
    built-in :class:`MetricsLog` and, with ``train.progress``, :class:`ProgressBar`.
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
        hooks: Sequence[HookBase] = (),
        runtime: Runtime | None = None,
        num_workers: int = 0,
    ) -> None:
        self.cfg = cfg
        self.tcfg: TrainConfig = cfg.train
        self.runtime = runtime or setup_runtime(self.tcfg)
        self.device = self.runtime.device
        self.out_dir = Path(out_dir)
        self.ckpt_dir = self.out_dir / CHECKPOINT_DIR
        # `model` may be torch.compile'd: checkpoints hold the original module's state (no "_orig_mod.").
        compiled = hasattr(model, "_orig_mod")
        self.raw_model: nn.Module = getattr(model, "_orig_mod", model).to(self.device)
        self.evaluate_fn = evaluate_fn
        self.hooks = self._hooks(hooks) if self.runtime.is_main else []
        num_workers = cap_num_workers(num_workers)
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
        # The smaller of train.epochs (in steps) and train.max_steps (the config sets at least one).
        epochs = self.tcfg.epochs * self.steps_per_epoch if self.tcfg.epochs is not None else None
        self.total_steps = min(limit for limit in (epochs, self.tcfg.max_steps) if limit is not None)
        self.loader_generator = torch.Generator()
        self.loader = DataLoader(
            EpochSeededDataset(train_dataset, self.tcfg.seed),
            batch_size=self.tcfg.batch_size,
            sampler=self.sampler,
            collate_fn=collate_fn,
            num_workers=num_workers,
            drop_last=True,
            generator=self.loader_generator,
            worker_init_fn=seed_worker if num_workers > 0 else None,
            pin_memory=self.device.type == "cuda",
        )

        # The training step (acfnet.engine.step): the memory-saving EagerHeadStep for a StereoModel with the
        # AcfLoss and train.memory_efficient, else loss(model(...)). DDP wraps the step, whose forward it runs
        # (and is compiled after wrapping); without DDP a compiled model's step is compiled here.
        step: nn.Module = build_step(self.raw_model, loss_fn, memory_efficient=self.tcfg.memory_efficient)
        if compiled and not self.runtime.distributed:
            step = torch.compile(step) if isinstance(step, EagerHeadStep) else PlainStep(model, loss_fn)
        self.raw_model, self.model = wrap_for_distributed(
            self.raw_model, step, self.runtime, freeze_bn=self.tcfg.freeze_bn, compiled=compiled
        )
        self.optimizer = build_optimizer(self.raw_model.parameters(), self.tcfg)
        self.scheduler = build_scheduler(self.optimizer, self.tcfg, self.steps_per_epoch)
        self.scaler = torch.amp.GradScaler("cuda") if self.tcfg.precision == "fp16" else None

        self.step = 0
        self.epoch = 0
        self.batch_in_epoch = 0
        self.best_value: float | None = None
        self.best_step: int | None = None
        self.last_metrics: dict[str, float] = {}
        self.history: list[dict[str, float]] = []
        self.last_checkpoint: Path | None = None
        self.resumed_from: Path | None = None

    # -- set-up helpers --------------------------------------------------------------------------------
    def _hooks(self, hooks: Sequence[HookBase]) -> list[HookBase]:
        """The given hooks (each a HookBase, else TypeError), then the metrics log and the progress bar."""
        for hook in hooks:
            if not isinstance(hook, HookBase):
                raise TypeError(
                    f"Trainer hooks must subclass acfnet.engine.hooks.HookBase; got {type(hook).__name__}"
                )
        return [*hooks, MetricsLog(), *([ProgressBar()] if self.tcfg.progress else [])]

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

    # -- checkpoints -----------------------------------------------------------------------------------
    def _payload(self) -> dict[str, Any]:
        epoch, batch_in_epoch = self.epoch, self.batch_in_epoch
        if batch_in_epoch >= self.steps_per_epoch:
            epoch, batch_in_epoch = epoch + 1, 0
        best = None if self.best_value is None else {"metric": self.tcfg.best_metric, "mode": self.tcfg.best_mode,
                                                      "value": self.best_value, "step": self.best_step}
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
            for hook in self.hooks:
                hook.on_checkpoint(self, path)
        self.runtime.barrier()
        self.last_checkpoint = path
        return path

    def _restore(self, path: Path, payload: Mapping[str, Any]) -> None:
        if payload.get("format") != CHECKPOINT_FORMAT:
            raise CheckpointError(f"{path}: not an acfnet training checkpoint (cannot resume from it)")
        try:
            load_model_state(self.raw_model, extract_model_state(payload, str(path)), str(path))
        except CheckpointError as exc:
            raise CheckpointError(f"{exc} Or train this config in a new run folder with --out DIR, or start "
                                  f"{self.out_dir} over with --fresh.") from None
        try:
            self.optimizer.load_state_dict(payload["optimizer"])
            self.scheduler.load_state_dict(payload["scheduler"])
        except (KeyError, ValueError, RuntimeError) as exc:
            raise CheckpointError(f"{path}: optimizer / scheduler state does not fit this run: {exc}") from None
        if self.scaler is not None and payload.get("scaler"):
            self.scaler.load_state_dict(payload["scaler"])
        self.step, self.epoch, self.batch_in_epoch = (int(payload[key]) for key in ("step", "epoch", "batch_in_epoch"))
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

    def _check_same_config(self) -> None:
        """Refuse (ConfigError) to resume a run folder whose ``config.yaml`` differs from this run's config in
        a key that changes what is trained (any key but :data:`RESUMABLE_KEYS`), naming each as ``old → new``."""
        saved = self.out_dir / CONFIG_FILE
        if not saved.is_file() or not any(self.ckpt_dir.glob("*.pt")):
            return
        old, new = flatten(load_yaml_tree(saved)), flatten(self.config_dict)
        keys = [k for k in new if k in old and old[k] != new[k] and not RESUMABLE_KEYS.match(k)]
        if keys:
            changes = "; ".join(f"{k}: {old[k]} → {new[k]}" for k in keys)
            raise ConfigError(", ".join(keys), f"{self.out_dir} holds a run of another config ({changes}); resuming "
                              "it would mix two configs in one run. Train this config in a new run folder with "
                              f"--out DIR, or start {self.out_dir} over with --fresh (train(..., resume=False); its "
                              "checkpoints and metrics log are moved aside)", str(saved))

    def _prepare_out_dir(self, resume: bool) -> None:
        """Create ``out_dir``, delete temporaries a killed writer left, move the old run aside for a fresh
        start (``checkpoints.old-<time>/``, ``metrics.old-<time>.jsonl``), write ``config.yaml``."""
        if resume:
            self._check_same_config()
        if self.runtime.is_main:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            run_files = "|".join(re.escape(name) for name in (CONFIG_FILE, METRICS_LOG))
            for folder, names in ((self.ckpt_dir, CHECKPOINT_FILES), (self.out_dir, run_files)):
                for stale_temp in remove_stale_temp_files(folder, names):
                    LOGGER.warning("deleted %s, the temporary file of a write that was killed", stale_temp)
            if not resume:
                stamp, log = time.strftime("%Y%m%d-%H%M%S"), self.out_dir / METRICS_LOG
                # checkpoints/ if it holds anything, the log if it is a file; anything else of those names is not
                # a run's to move: a FILE named checkpoints raises (NotADirectoryError), a folder metrics.jsonl stays
                previous = ((self.ckpt_dir, "checkpoints", self.ckpt_dir.exists() and any(self.ckpt_dir.iterdir())),
                            (log, "metrics log", log.is_file()))
                for old, what, present in previous:
                    if present:
                        aside = old.with_name(f"{old.stem}.old-{stamp}{old.suffix}")
                        shutil.move(old, aside)
                        LOGGER.warning("fresh start: moved the previous %s of %s to %s", what, self.out_dir, aside)
            dump_yaml(self.cfg, self.out_dir / CONFIG_FILE)
        self.runtime.barrier()

    def _resume(self) -> None:
        """Continue from the newest usable step checkpoint of ``checkpoints/`` (newer unusable ones are skipped
        with a warning). With no usable one, start at step 0 only if the folder holds no earlier result: if it
        has step checkpoints (all unusable) or a ``best.pt``, raise CheckpointError naming them and the choices,
        since starting over would overwrite ``best.pt`` and mix two runs in ``metrics.jsonl``."""
        found, rejected = scan_step_checkpoints(self.ckpt_dir)  # warns of each unusable one
        if found is not None:
            self._restore(*found)
            LOGGER.info("resumed %s from %s (step %d)", self.out_dir, found[0], self.step)
            return
        best = self.ckpt_dir / BEST_CHECKPOINT
        if rejected or best.is_file():
            raise CheckpointError(self._cannot_resume_message(rejected, best))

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

    # -- evaluation ------------------------------------------------------------------------------------
    def _is_better(self, value: float) -> bool:
        better = operator.lt if self.tcfg.best_mode == "min" else operator.gt
        return math.isfinite(value) and (self.best_value is None or better(value, self.best_value))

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
            for hook in self.hooks:
                hook.after_eval(self, metrics)
        self.runtime.barrier()
        return metrics

    # -- the guard -------------------------------------------------------------------------------------
    def _non_finite(self, what: str, bad: Mapping[str, float], terms: Mapping[str, float], lr: float) -> None:
        last = self.history[-1] if self.history else None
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

    # -- the loop --------------------------------------------------------------------------------------
    def _train_step(self, batch: Mapping[str, Any]) -> dict[str, float]:
        """One optimizer step on ``batch``; the loss comes from the training step (:mod:`acfnet.engine.step`,
        through DDP when distributed), which with fp16 gets the loss scale for the gradients of its forward."""
        left, right, disp = (batch[key].to(self.device, non_blocking=True) for key in ("left", "right", "disp"))
        lr = float(self.optimizer.param_groups[0]["lr"])
        self.optimizer.zero_grad(set_to_none=True)
        scale = float(self.scaler.get_scale()) if self.scaler is not None else 1.0
        with autocast(self.tcfg.precision, self.device.type):
            total, terms = self.model(left, right, disp, grad_scale=scale)
        values = _float_terms(terms)
        values.setdefault("total", float(total.detach().float().item()))
        bad = {k: v for k, v in values.items() if not math.isfinite(v)}
        if self.runtime.any_rank(bool(bad) or not math.isfinite(values["total"])):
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

    def run(self, resume: bool = True) -> TrainResult:
        """Train until ``total_steps`` (or a hook's ``should_stop``); resume from the latest valid checkpoint
        of ``out_dir`` when ``resume``. Hooks see ``before_train``, then ``after_train`` with the result, or
        ``on_failure`` with the error (also one raised by a hook's ``before_train``), which then propagates."""
        self._prepare_out_dir(resume)
        if resume:
            self._resume()
        try:
            for hook in self.hooks:
                hook.before_train(self)
            result = self._loop()
        except BaseException as error:  # every hook hears of it (a started MLflow run is closed as FAILED)
            for hook in self.hooks:
                hook.on_failure(self, error)
            raise
        for hook in self.hooks:
            hook.after_train(self, result)
        return result

    def _loop(self) -> TrainResult:
        global_batch = self.tcfg.batch_size * self.runtime.world_size
        stopped = False
        self._set_train_mode()
        while self.step < self.total_steps and not stopped:
            if self.batch_in_epoch >= self.steps_per_epoch:
                self.epoch, self.batch_in_epoch = self.epoch + 1, 0
            self.sampler.set_epoch(self.epoch, skip_samples=self.batch_in_epoch * self.tcfg.batch_size)
            self.loader_generator.manual_seed(_derive_seed(self.tcfg.seed, self.epoch, 0xDA7A))
            tick = time.perf_counter()
            for batch in self.loader:
                terms = {"epoch": float(self.epoch), **self._train_step(batch)}
                self.step += 1
                self.batch_in_epoch += 1
                terms["samples_per_s"] = global_batch / max(time.perf_counter() - tick, 1e-9)
                self.history.append({"step": float(self.step), **terms})
                for hook in self.hooks:
                    hook.after_step(self, self.step, terms)
                last_step = self.step >= self.total_steps
                if self.tcfg.eval_every and self.step % self.tcfg.eval_every == 0 and not last_step:
                    self.evaluate()
                stop = any([bool(hook.should_stop(self)) for hook in self.hooks])  # every hook is asked
                stopped = self.runtime.any_rank(stop) and not last_step  # on every rank, also at the last step
                periodic = bool(self.tcfg.checkpoint_every) and self.step % self.tcfg.checkpoint_every == 0
                if (periodic or stopped) and not last_step:
                    self.save_checkpoint()
                if last_step or stopped:
                    break
                tick = time.perf_counter()  # the throughput leaves out evaluation and checkpoints
        try:
            if not stopped:
                self.evaluate(final=True)
        finally:  # the trained weights are saved even if the final evaluation fails
            if self.last_checkpoint is None or self.last_checkpoint.name != step_checkpoint_name(self.step):
                self.save_checkpoint()
        best_path = self.ckpt_dir / BEST_CHECKPOINT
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
