"""``train.freeze_bn``: BatchNorm stays in eval mode during training (running statistics frozen, affine trained)."""

from __future__ import annotations

import dataclasses

import torch
from torch import nn

from acfnet.engine.hooks import HookBase
from acfnet.engine.runtime import seed_everything
from acfnet.engine.trainer import Trainer

from .fakes import FakeExperiment, FakeLoss, FakeStereoDataset, FakeStereoModel


def _cfg(**train):
    base = FakeExperiment()
    values = {"max_steps": 4, "batch_size": 2, "checkpoint_every": 0, "eval_every": 2, "log_every": 1,
              "progress": False, "device": "cpu", **train}
    return dataclasses.replace(base, train=dataclasses.replace(base.train, **values))


class ModeProbe(HookBase):
    """A hook recording, at every step, the ``training`` flag of each BatchNorm and of the other layers."""

    def __init__(self, model: nn.Module) -> None:
        self.model = model
        self.bn_modes: dict[int, set[bool]] = {}
        self.other_modes: dict[int, set[bool]] = {}

    def after_step(self, trainer, step, terms):
        norms = [m for m in self.model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
        others = [m for m in self.model.modules() if not isinstance(m, nn.modules.batchnorm._BatchNorm)]
        self.bn_modes[step] = {m.training for m in norms}
        self.other_modes[step] = {m.training for m in others}


def _run(tmp_path, freeze_bn: bool):
    cfg = _cfg(freeze_bn=freeze_bn)
    seed_everything(cfg.train.seed)
    model = FakeStereoModel()
    start = {k: v.clone() for k, v in model.state_dict().items()}
    probe = ModeProbe(model)
    evaluated_in_eval_mode = []

    def evaluate_fn(m, step, folder, final):
        evaluated_in_eval_mode.append(not m.training and not m.norm.training)
        return {"epe": float(step)}

    trainer = Trainer(cfg, model=model, loss_fn=FakeLoss(), train_dataset=FakeStereoDataset(10),
                      out_dir=tmp_path / ("frozen" if freeze_bn else "plain"), evaluate_fn=evaluate_fn,
                      hooks=[probe])
    trainer.run(resume=False)
    return model, start, probe, evaluated_in_eval_mode


def test_freeze_bn_keeps_running_stats_and_eval_mode_across_validation(tmp_path):
    model, start, probe, evaluated = _run(tmp_path, freeze_bn=True)
    end = model.state_dict()
    for key in ("norm.running_mean", "norm.running_var", "norm.num_batches_tracked"):
        torch.testing.assert_close(end[key], start[key], rtol=0, atol=0, msg=key)
    # the affine parameters (and everything else) still train
    assert not torch.equal(end["norm.weight"], start["norm.weight"])
    assert not torch.equal(end["norm.bias"], start["norm.bias"])
    assert not torch.equal(end["conv.weight"], start["conv.weight"])
    # steps 1-2 before the validation at step 2, steps 3-4 after it: BN in eval mode, the rest (dropout) training
    assert probe.bn_modes == {1: {False}, 2: {False}, 3: {False}, 4: {False}}
    assert probe.other_modes == {1: {True}, 2: {True}, 3: {True}, 4: {True}}
    assert evaluated and all(evaluated)  # validation itself still ran with the whole model in eval mode


def test_without_freeze_bn_running_stats_update_and_bn_trains(tmp_path):
    model, start, probe, _ = _run(tmp_path, freeze_bn=False)
    end = model.state_dict()
    assert not torch.equal(end["norm.running_mean"], start["norm.running_mean"])
    assert int(end["norm.num_batches_tracked"]) == 4
    assert probe.bn_modes == {1: {True}, 2: {True}, 3: {True}, 4: {True}}
