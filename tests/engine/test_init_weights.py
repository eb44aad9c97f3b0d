"""train.init_checkpoint with train.init_strict=false: tensors of equal name and shape load, the rest keep their
initialisation and are named in the log; a checkpoint with no fitting tensor is refused."""

from __future__ import annotations

import logging

import pytest
import torch
from torch import nn

from acfnet.engine.checkpoint import save_checkpoint
from acfnet.engine.init_weights import load_initial_weights
from acfnet.errors import CheckpointError


def _net(head_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(4, 3), nn.Linear(3, head_out))


def test_non_strict_loads_what_fits_and_names_the_rest(tmp_path, caplog) -> None:
    torch.manual_seed(0)
    source, target = _net(2), _net(5)
    path = save_checkpoint(tmp_path / "init.pt", {"model": source.state_dict()})
    head_before = target[1].weight.detach().clone()
    with caplog.at_level(logging.WARNING, logger="acfnet.engine.init_weights"):
        load_initial_weights(target, str(path), strict=False)
    torch.testing.assert_close(target[0].weight, source[0].weight)
    torch.testing.assert_close(target[1].weight, head_before)
    message = " ".join(record.getMessage() for record in caplog.records)
    assert "loaded 2 of 4 tensors; 2 keep their initialisation (1.bias, 1.weight)" in message
    with pytest.raises(CheckpointError, match="does not match the model architecture"):
        load_initial_weights(_net(5), str(path), strict=True)


def test_non_strict_refuses_a_checkpoint_with_nothing_that_fits(tmp_path) -> None:
    path = save_checkpoint(tmp_path / "other.pt", {"model": {"x.weight": torch.zeros(2)}})
    with pytest.raises(CheckpointError, match="no tensor of the checkpoint fits the model"):
        load_initial_weights(_net(2), str(path), strict=False)


def test_the_log_counts_the_kept_tensors_it_does_not_name(tmp_path, caplog) -> None:
    path = save_checkpoint(tmp_path / "init.pt", {"model": nn.Sequential(nn.Linear(4, 3)).state_dict()})
    target = nn.Sequential(nn.Linear(4, 3), *(nn.Linear(3, 3) for _ in range(4)))  # 8 tensors not in the file
    with caplog.at_level(logging.WARNING, logger="acfnet.engine.init_weights"):
        load_initial_weights(target, str(path), strict=False)
    assert "8 keep their initialisation (1.bias, 1.weight, 2.bias, 2.weight, 3.bias, 3.weight, … (2 more))" in \
        caplog.text
