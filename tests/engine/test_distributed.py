"""DistributedDataParallel on CPU (gloo, 2 processes): sharded data, rank-0-only files, weights in sync."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from acfnet.engine.checkpoint import list_step_checkpoints, load_checkpoint
from acfnet.engine.hooks import HookBase
from acfnet.engine.runtime import seed_everything
from acfnet.engine.trainer import Trainer

from .fakes import FakeExperiment, FakeLoss, FakeStereoDataset, FakeStereoModel


class Recorder(HookBase):
    def __init__(self, folder: Path, rank: int) -> None:
        self.path = folder / f"hooks-rank{rank}.json"
        self.steps: list[int] = []

    def after_step(self, trainer, step, terms):
        self.steps.append(step)
        self.path.write_text(json.dumps(self.steps))


def _worker(rank: int, world: int, folder: str) -> None:
    os.environ["OMP_NUM_THREADS"] = "1"
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{folder}/rendezvous", rank=rank, world_size=world)
    try:
        base = FakeExperiment()
        cfg = dataclasses.replace(
            base,
            train=dataclasses.replace(
                base.train, max_steps=4, batch_size=2, checkpoint_every=2, log_every=1, device="cpu", progress=False
            ),
        )
        seed_everything(0)
        trainer = Trainer(
            cfg,
            model=FakeStereoModel(),
            loss_fn=FakeLoss(),
            train_dataset=FakeStereoDataset(10),
            out_dir=Path(folder) / "run",
            hooks=[Recorder(Path(folder), rank)],
        )
        result = trainer.run()
        # Parameters (not BatchNorm buffers: without SyncBatchNorm each rank's running statistics see its own
        # last batch; DDP re-broadcasts rank 0's at every forward).
        torch.save(
            {k: v.detach().clone() for k, v in trainer.raw_model.named_parameters()},
            Path(folder) / f"weights-rank{rank}.pt",
        )
        (Path(folder) / f"shard-rank{rank}.json").write_text(json.dumps(trainer.sampler.indices(0)))
        (Path(folder) / f"steps-rank{rank}.json").write_text(json.dumps(result.steps))
    finally:
        dist.destroy_process_group()


@pytest.mark.slow
def test_ddp_on_cpu_keeps_ranks_in_sync_and_only_rank0_writes(tmp_path):
    mp.spawn(_worker, args=(2, str(tmp_path)), nprocs=2, join=True)
    weights = [torch.load(tmp_path / f"weights-rank{r}.pt", weights_only=True) for r in range(2)]
    assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])  # DDP all-reduced gradients
    shards = [json.loads((tmp_path / f"shard-rank{r}.json").read_text()) for r in range(2)]
    assert not set(shards[0]) & set(shards[1]) and len(shards[0]) == len(shards[1]) == 5
    assert [json.loads((tmp_path / f"steps-rank{r}.json").read_text()) for r in range(2)] == [4, 4]
    assert [s for s, _ in list_step_checkpoints(tmp_path / "run" / "checkpoints")] == [2, 4]
    assert load_checkpoint(tmp_path / "run" / "checkpoints" / "step-00000004.pt")["world_size"] == 2
    assert (tmp_path / "hooks-rank0.json").is_file() and not (tmp_path / "hooks-rank1.json").exists()


TINY_REAL = [
    "model.max_disp=16",
    "model.spp_pools=[8,4,2,1]",
    "data.crop=[32,64]",
    "data.synthetic.height=32",
    "data.synthetic.width=64",
    "data.synthetic.num_train=8",
    "data.synthetic.num_val=2",
    "tracking.enabled=false",
    "train.progress=false",
    "train.batch_size=1",
    "train.max_steps=3",
    "train.checkpoint_every=0",
    "train.device=cpu",
    "eval.plots=false",
]


def _real_worker(rank: int, world: int, folder: str) -> None:
    from acfnet.config import load_config
    from acfnet.engine import train

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{folder}/rendezvous", rank=rank, world_size=world)
    run = Trainer.run

    def run_and_save_weights(self, *args, **kwargs):  # every rank's trained parameters, for the sync check
        out = run(self, *args, **kwargs)
        torch.save({k: v.detach().clone() for k, v in self.raw_model.named_parameters()},
                   Path(folder) / f"weights-rank{rank}.pt")
        return out

    Trainer.run = run_and_save_weights  # type: ignore[method-assign]  (a spawned process: no other test sees it)
    try:
        result = train(load_config("synthetic_acfnet_adaptive", TINY_REAL), Path(folder) / "run")
        (Path(folder) / f"result-rank{rank}.json").write_text(
            json.dumps({"steps": result.steps, "metrics": result.final_metrics})
        )
    finally:
        dist.destroy_process_group()


@pytest.mark.slow
def test_ddp_trains_a_real_model_through_train(tmp_path):
    """The memory-saving training step (EagerHeadStep) through DDP: ranks in sync, rank-0 evaluation and
    checkpoints."""
    mp.spawn(_real_worker, args=(2, str(tmp_path)), nprocs=2, join=True)
    results = [json.loads((tmp_path / f"result-rank{r}.json").read_text()) for r in range(2)]
    assert [r["steps"] for r in results] == [3, 3]
    assert "epe" in results[0]["metrics"] and results[1]["metrics"] == {}  # only rank 0 evaluates
    payload = load_checkpoint(tmp_path / "run" / "checkpoints" / "step-00000003.pt")
    assert payload["world_size"] == 2 and not any(k.startswith("module.") for k in payload["model"])
    # DDP wraps the training step itself, so the gradients EagerHeadStep computes are all-reduced: each rank saw
    # other samples, yet every parameter (trunk and heads) is the same on both
    weights = [torch.load(tmp_path / f"weights-rank{r}.pt", weights_only=True) for r in range(2)]
    assert weights[0].keys() == weights[1].keys()
    assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])
