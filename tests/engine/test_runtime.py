"""Device names: one resolver (acfnet.engine.runtime.resolve_device) for train.device, predict --device and
load_trained_model(device=...), each error naming its key and the fix."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from acfnet.config import TrainConfig
from acfnet.engine.evaluate import load_trained_model
from acfnet.engine.runtime import resolve_device, setup_runtime
from acfnet.errors import ConfigError


def test_auto_and_cpu() -> None:
    assert resolve_device("cpu") == "cpu"
    assert resolve_device("auto") == ("cuda" if torch.cuda.is_available() else "cpu")


@pytest.mark.parametrize("name", ["gpu", "CPU", "cuda:x", "mps"])
def test_malformed_names_are_refused(name: str) -> None:
    with pytest.raises(ConfigError, match=rf"^device: must be 'auto', 'cpu', 'cuda' or 'cuda:N', got '{name}'"):
        resolve_device(name)


def test_a_missing_cuda_device_names_the_key_and_the_fix() -> None:
    missing = f"cuda:{torch.cuda.device_count() + 3}"
    expected = "this machine has" if torch.cuda.is_available() else "use train.device=cpu"
    with pytest.raises(ConfigError, match=expected) as info:
        setup_runtime(dataclasses.replace(TrainConfig(), device=missing))
    assert info.value.key == "train.device" and repr(missing) in str(info.value)


def test_load_trained_model_checks_the_device_before_anything(tmp_path) -> None:
    with pytest.raises(ConfigError, match=r"^device: must be"):
        load_trained_model(tmp_path / "absent.pt", device="gpu")
