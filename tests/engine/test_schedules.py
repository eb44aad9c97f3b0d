"""Learning-rate schedules: milestones in epochs, step decay, warm-up (schedules.py)."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from acfnet.config import TrainConfig
from acfnet.engine.schedules import build_scheduler, lr_factor, milestone_steps


def test_kitti_schedule_divides_by_three_at_epochs_100_and_300():
    # Paper: KITTI fine-tuning, lr 1e-3 ÷3 at epochs 100 and 300 (here 2 steps per epoch).
    param = torch.nn.Parameter(torch.zeros(1))
    optimizer = torch.optim.RMSprop([param], lr=1e-3)
    scheduler = build_scheduler(optimizer, TrainConfig(lr_milestones=(100, 300), lr_gamma=1 / 3), steps_per_epoch=2)
    lrs = []
    for _ in range(2 * 400):
        lrs.append(optimizer.param_groups[0]["lr"])
        optimizer.step()
        scheduler.step()
    assert lrs[0] == pytest.approx(1e-3)
    assert lrs[199] == pytest.approx(1e-3)  # last step of epoch 99
    assert lrs[200] == pytest.approx(1e-3 / 3)  # first step of epoch 100
    assert lrs[599] == pytest.approx(1e-3 / 3)
    assert lrs[600] == pytest.approx(1e-3 / 9)


def test_constant_schedule_is_constant():
    param = torch.nn.Parameter(torch.zeros(1))
    optimizer = torch.optim.RMSprop([param], lr=1e-3)
    scheduler = build_scheduler(optimizer, TrainConfig(lr_milestones=(), lr_gamma=1 / 3), steps_per_epoch=7)
    for _ in range(50):
        assert optimizer.param_groups[0]["lr"] == pytest.approx(1e-3)
        optimizer.step()
        scheduler.step()


def test_warmup_is_linear_then_flat():
    assert lr_factor(0, (), 0.5, warmup_steps=4) == pytest.approx(0.25)
    assert lr_factor(3, (), 0.5, warmup_steps=4) == pytest.approx(1.0)
    assert lr_factor(10, (), 0.5, warmup_steps=4) == pytest.approx(1.0)


def test_scheduler_state_dict_holds_only_plain_data():
    param = torch.nn.Parameter(torch.zeros(1))
    optimizer = torch.optim.RMSprop([param], lr=1e-3)
    scheduler = build_scheduler(optimizer, TrainConfig(lr_milestones=(1,), lr_gamma=0.5, warmup_steps=2), 3)
    state = scheduler.state_dict()
    assert all(not callable(v) for v in state["lr_lambdas"])


def test_milestone_steps_rejects_empty_epochs():
    with pytest.raises(ValueError, match="steps_per_epoch"):
        milestone_steps((1,), 0)


@given(
    step=st.integers(0, 10_000),
    milestones=st.lists(st.integers(1, 5000), unique=True, max_size=4).map(sorted),
    gamma=st.floats(0.01, 1.0),
)
def test_factor_is_gamma_power_of_passed_milestones(step, milestones, gamma):
    expected = gamma ** sum(1 for m in milestones if m <= step)
    assert lr_factor(step, milestones, gamma) == pytest.approx(expected)
