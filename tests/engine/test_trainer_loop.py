"""The training loop on a fake model / dataset: resume exactness, NaN guard, hooks, checkpoints, best."""

from __future__ import annotations

import json

import pytest
import torch

from acfnet.engine.checkpoint import list_step_checkpoints, load_checkpoint, sidecar_path
from acfnet.engine.data_order import EpochSeededDataset, ResumableSampler
from acfnet.engine.hooks import HookBase
from acfnet.engine.results import BEST_CHECKPOINT, NonFiniteLossError
from acfnet.engine.runtime import seed_everything
from acfnet.engine.trainer import Trainer

from .fakes import FakeLoss, FakeStereoDataset, FakeStereoModel
from .fakes import fake_cfg as _cfg
from .fakes import fake_trainer as _trainer


def _losses(history):
    return {int(h["step"]): h["total"] for h in history}


class StopAt(HookBase):
    """A hook that asks the trainer to stop after ``step`` (like a Ray Tune scheduler)."""

    def __init__(self, step):
        self.step, self.now = step, 0
        self.checkpoints = []

    def after_step(self, trainer, step, terms):
        self.now = step

    def on_checkpoint(self, trainer, path):
        self.checkpoints.append((trainer.step, path))

    def should_stop(self, trainer):
        return self.now >= self.step


class CrashAt(HookBase):
    """A hook that raises at ``step`` (a crash / preemption between checkpoints)."""

    def __init__(self, step):
        self.step = step

    def after_step(self, trainer, step, terms):
        if step == self.step:
            raise KeyboardInterrupt("simulated crash")


def test_stop_and_resume_gives_the_losses_of_one_run(tmp_path):
    cfg = _cfg(max_steps=13)  # 5 steps per epoch: crosses two epoch boundaries
    reference = _trainer(cfg, tmp_path / "one").run()
    assert reference.steps == 13 and len(reference.history) == 13

    stop = StopAt(7)
    first = _trainer(cfg, tmp_path / "two", hooks=[stop]).run()
    assert first.stopped_early and first.steps == 7
    assert stop.checkpoints[-1][0] == 7  # a checkpoint is written when stopping
    second = _trainer(cfg, tmp_path / "two").run(resume=True)
    assert second.resumed_from is not None and second.resumed_from.name == "step-00000007.pt"
    assert sorted(_losses(second.history)) == list(range(8, 14))

    combined = {**_losses(first.history), **_losses(second.history)}
    assert combined == _losses(reference.history)  # bitwise equal
    # The final weights are identical too.
    final_a = load_checkpoint(reference.last_checkpoint)["model"]
    final_b = load_checkpoint(second.last_checkpoint)["model"]
    assert all(torch.equal(final_a[k], final_b[k]) for k in final_a)


def test_resume_after_a_crash_redoes_steps_after_the_last_checkpoint(tmp_path):
    cfg = _cfg(max_steps=10, checkpoint_every=5)  # checkpoint at the end of epoch 0
    reference = _losses(_trainer(cfg, tmp_path / "one").run().history)
    with pytest.raises(KeyboardInterrupt):
        _trainer(cfg, tmp_path / "two", hooks=[CrashAt(8)]).run()
    resumed = _trainer(cfg, tmp_path / "two").run()
    assert resumed.resumed_from.name == "step-00000005.pt"
    assert _losses(resumed.history) == {k: v for k, v in reference.items() if k > 5}
    # The metrics log was truncated at the checkpoint and continued: one record per step.
    steps = [json.loads(line)["step"] for line in (tmp_path / "two" / "metrics.jsonl").read_text().splitlines()]
    assert steps == list(range(1, 11))


def test_truncated_latest_checkpoint_is_not_resumed_from(tmp_path):
    cfg = _cfg(max_steps=8, checkpoint_every=4, keep_last=3)
    _trainer(cfg, tmp_path).run()
    newest = tmp_path / "checkpoints" / "step-00000008.pt"
    newest.write_bytes(newest.read_bytes()[:1000])
    longer = _cfg(max_steps=10, checkpoint_every=4, keep_last=3)
    with pytest.warns(RuntimeWarning, match="step-00000008.pt"):
        result = _trainer(longer, tmp_path).run()
    assert result.resumed_from.name == "step-00000004.pt"
    assert result.steps == 10


def test_fresh_start_moves_old_checkpoints_away(tmp_path):
    cfg = _cfg(max_steps=4)
    _trainer(cfg, tmp_path).run()
    result = _trainer(cfg, tmp_path).run(resume=False)
    assert result.resumed_from is None and len(result.history) == 4
    assert list(tmp_path.glob("checkpoints.old-*"))


def test_nan_guard_reports_step_term_and_lr_and_saves_nothing(tmp_path):
    cfg = _cfg(max_steps=10, checkpoint_every=2)
    trainer = _trainer(cfg, tmp_path, loss=FakeLoss(nan_at=5))
    with pytest.raises(NonFiniteLossError) as info:
        trainer.run()
    report = str(info.value)
    assert "step 5" in report and "level0/reg=nan" in report and "lr = 0.001" in report
    assert "last finite step 4" in report
    assert info.value.step == 5 and "level0/reg" in info.value.bad_terms
    saved = [step for step, _ in list_step_checkpoints(tmp_path / "checkpoints")]
    assert saved == [2, 4]  # nothing for the failing step
    for step in saved:
        weights = load_checkpoint(tmp_path / "checkpoints" / f"step-{step:08d}.pt")["model"]
        assert all(torch.isfinite(v).all() for v in weights.values() if v.is_floating_point())


def test_keep_last_and_sidecars(tmp_path):
    _trainer(_cfg(max_steps=12, checkpoint_every=2, keep_last=2), tmp_path).run()
    files = list_step_checkpoints(tmp_path / "checkpoints")
    assert [s for s, _ in files] == [10, 12]
    assert all(sidecar_path(p).is_file() for _, p in files)


def test_eval_hooks_and_best_checkpoint(tmp_path):
    values = iter([3.0, 1.0, 2.0, 5.0])
    seen = []

    def evaluate_fn(model, step, out_dir, final):
        assert not model.training
        return {"epe": next(values), "per_sample": {"a": {"epe": 1.0}}}

    class Recorder(HookBase):
        def after_eval(self, trainer, metrics):
            seen.append((trainer.step, metrics["epe"]))

    result = _trainer(_cfg(max_steps=9, eval_every=3), tmp_path, evaluate_fn=evaluate_fn, hooks=[Recorder()]).run()
    assert seen == [(3, 3.0), (6, 1.0), (9, 2.0)]  # periodic at 3, 6, final at 9
    assert result.best_metric == 1.0 and result.final_metrics == {"epe": 2.0}
    best = load_checkpoint(tmp_path / "checkpoints" / BEST_CHECKPOINT)
    assert best["step"] == 6 and best["best"]["value"] == 1.0


def test_lr_milestones_apply_per_epoch(tmp_path):
    cfg = _cfg(epochs=3, max_steps=None, lr_milestones=(1, 2), lr_gamma=0.5, checkpoint_every=0)
    result = _trainer(cfg, tmp_path).run()
    lrs = [h["lr"] for h in result.history]
    assert lrs == [1e-3] * 5 + [5e-4] * 5 + [2.5e-4] * 5


def test_grad_clip_bounds_the_update(tmp_path):
    result = _trainer(_cfg(max_steps=3, grad_clip=1e-3, checkpoint_every=0), tmp_path).run()
    assert all(h["grad_norm"] > 0 for h in result.history)


def test_bf16_autocast_runs_on_cpu(tmp_path):
    result = _trainer(_cfg(max_steps=2, precision="bf16", checkpoint_every=0), tmp_path).run()
    assert all(torch.isfinite(torch.tensor(h["total"])) for h in result.history)


def test_sampler_shards_and_skips():
    full = ResumableSampler(10, seed=3)
    order = full.indices(0)
    assert sorted(order) == list(range(10)) and order != list(range(10))
    assert full.indices(1) != order  # a new permutation per epoch
    shards = [ResumableSampler(10, seed=3, rank=r, world_size=3).indices(0) for r in range(3)]
    assert all(len(s) == 4 for s in shards) and {i for shard in shards for i in shard} == set(range(10))
    full.set_epoch(2, skip_samples=4)
    assert list(full) == [2 * 10 + i for i in full.indices(2)[4:]]


def test_epoch_seeded_dataset_is_a_pure_function_of_epoch_and_index():
    wrapped = EpochSeededDataset(FakeStereoDataset(4), seed=0)
    torch.manual_seed(0)
    a = wrapped[4 + 1]["left"]  # epoch 1, index 1
    torch.manual_seed(123)
    b = wrapped[4 + 1]["left"]
    assert torch.equal(a, b)  # independent of the caller's RNG
    assert not torch.equal(a, wrapped[1]["left"])  # epoch 0 vs 1 differ
    state = torch.get_rng_state()
    wrapped[2]
    assert torch.equal(torch.get_rng_state(), state)  # the caller's RNG state is restored


def test_final_checkpoint_is_written_even_if_the_final_evaluation_fails(tmp_path):
    def broken_evaluate(model, step, out_dir, final):
        raise RuntimeError("validation data unreadable")

    with pytest.raises(RuntimeError, match="unreadable"):
        _trainer(_cfg(max_steps=3, checkpoint_every=0), tmp_path, evaluate_fn=broken_evaluate).run()
    assert [s for s, _ in list_step_checkpoints(tmp_path / "checkpoints")] == [3]


def test_nan_gradient_is_caught_before_the_update(tmp_path):
    trainer = _trainer(_cfg(max_steps=5, checkpoint_every=0), tmp_path)
    calls = {"n": 0}

    def poison(grad):
        calls["n"] += 1
        return grad * float("nan") if calls["n"] == 3 else grad

    trainer.raw_model.head.weight.register_hook(poison)
    with pytest.raises(NonFiniteLossError, match=r"non-finite gradient norm at step 3") as info:
        trainer.run()
    assert "grad_norm" in info.value.bad_terms
    assert torch.isfinite(trainer.raw_model.head.weight).all()  # the update was not applied


def test_resume_is_exact_with_dataloader_workers(tmp_path):
    """Augmentation is seeded per (seed, epoch, index), so worker processes and the resume point do not matter."""
    cfg = _cfg(max_steps=8, checkpoint_every=3)

    def trainer(out, hooks=()):
        seed_everything(0)
        return Trainer(
            cfg,
            model=FakeStereoModel(),
            loss_fn=FakeLoss(),
            train_dataset=FakeStereoDataset(10),
            out_dir=out,
            hooks=hooks,
            num_workers=2,
        )

    reference = _losses(_trainer(cfg, tmp_path / "no-workers").run().history)  # 0 workers
    first = trainer(tmp_path / "workers", hooks=[StopAt(3)]).run()
    second = trainer(tmp_path / "workers").run()
    assert {**_losses(first.history), **_losses(second.history)} == reference
