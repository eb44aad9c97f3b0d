"""Checkpoint I/O: atomic write, SHA-256 sidecar, truncation detection, RNG round trip, mismatch messages."""

from __future__ import annotations

import random
import zipfile

import numpy as np
import pytest
import torch

from acfnet.engine.checkpoint import (
    capture_rng_state,
    describe_state_mismatch,
    extract_model_state,
    list_step_checkpoints,
    load_checkpoint,
    load_model_state,
    prune_step_checkpoints,
    restore_rng_state,
    save_checkpoint,
    scan_step_checkpoints,
    sidecar_path,
    step_checkpoint_name,
    verify_checkpoint,
)
from acfnet.errors import CheckpointError


def _payload() -> dict:
    model = torch.nn.Linear(3, 2)
    return {
        "format": "acfnet-checkpoint",
        "step": 3,
        "model": model.state_dict(),
        "config": {"name": "x"},
        "rng": capture_rng_state(),
    }


def test_round_trip_with_weights_only_and_sidecar(tmp_path):
    path = save_checkpoint(tmp_path / "a.pt", _payload())
    assert sidecar_path(path).read_text().split()[1] == "a.pt"
    assert verify_checkpoint(path) is True
    loaded = load_checkpoint(path)
    assert loaded["step"] == 3 and loaded["config"] == {"name": "x"}
    assert torch.load(path, weights_only=True)["step"] == 3  # a plain torch file
    assert not list(tmp_path.glob(".*.tmp"))  # no temp files left behind


@pytest.mark.parametrize("keep_sidecar", [True, False])
def test_truncated_checkpoint_is_detected_not_loaded(tmp_path, keep_sidecar):
    path = save_checkpoint(tmp_path / "a.pt", _payload())
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    if not keep_sidecar:
        sidecar_path(path).unlink()
    with pytest.raises(CheckpointError, match=r"a\.pt") as info:
        load_checkpoint(path)
    assert ("truncated" in str(info.value)) or ("cannot read" in str(info.value))


def test_flipped_byte_fails_the_hash(tmp_path):
    path = save_checkpoint(tmp_path / "a.pt", _payload())
    data = bytearray(path.read_bytes())
    data[-100] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="corrupt or truncated"):
        load_checkpoint(path)


def test_missing_checkpoint_names_the_file(tmp_path):
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "nope.pt")


class Custom:
    """An arbitrary class: weights_only=True must refuse to unpickle it."""


def test_non_tensor_objects_are_refused_by_weights_only(tmp_path):
    path = tmp_path / "evil.pt"
    torch.save({"obj": Custom()}, path)
    with pytest.raises(CheckpointError, match="refused") as info:
        load_checkpoint(path)
    message = str(info.value)
    assert "evil.pt" in message and "test_checkpoint.Custom" in message  # what the file is
    # torch's own text explains how to load the file anyway; none of that may reach the user.
    for advice in ("weights_only=False", "weights_only` set to `False", "safe_globals", "trust", "can still be"):
        assert advice not in message
    assert "\x1b[" not in message


def test_latest_valid_skips_a_corrupt_newest(tmp_path):
    for step in (1, 2, 3):
        save_checkpoint(tmp_path / step_checkpoint_name(step), {**_payload(), "step": step})
    newest = tmp_path / step_checkpoint_name(3)
    newest.write_bytes(newest.read_bytes()[:100])
    with pytest.warns(RuntimeWarning, match="step-00000003"):
        (path, payload), rejected = scan_step_checkpoints(tmp_path)
    assert payload["step"] == 2 and path.name == step_checkpoint_name(2)
    assert [p for p, _ in rejected] == [newest]


def test_prune_keeps_the_newest(tmp_path):
    for step in range(1, 6):
        save_checkpoint(tmp_path / step_checkpoint_name(step), {"step": step})
    removed = prune_step_checkpoints(tmp_path, keep_last=2)
    assert [p.name for p in removed] == [step_checkpoint_name(s) for s in (1, 2, 3)]
    assert [s for s, _ in list_step_checkpoints(tmp_path)] == [4, 5]
    assert not sidecar_path(tmp_path / step_checkpoint_name(1)).exists()


def test_prune_removes_step_checkpoints_that_have_no_sidecar(tmp_path):
    """Checkpoints of older code (or copied without their .sha256) have no sidecar: pruning must still work."""
    for step in range(1, 4):
        torch.save({"step": step}, tmp_path / step_checkpoint_name(step))
    removed = prune_step_checkpoints(tmp_path, keep_last=1)
    assert [p.name for p in removed] == [step_checkpoint_name(s) for s in (1, 2)]
    assert [s for s, _ in list_step_checkpoints(tmp_path)] == [3]


def test_rng_state_round_trip_through_a_checkpoint(tmp_path):
    random.seed(1)
    np.random.seed(2)  # noqa: NPY002
    torch.manual_seed(3)
    save_checkpoint(tmp_path / "r.pt", {"rng": capture_rng_state()})
    expected = (random.random(), np.random.rand(), torch.rand(1).item())  # noqa: NPY002
    random.seed(9)
    np.random.seed(9)  # noqa: NPY002
    torch.manual_seed(9)
    restore_rng_state(load_checkpoint(tmp_path / "r.pt")["rng"])
    assert (random.random(), np.random.rand(), torch.rand(1).item()) == expected  # noqa: NPY002


def test_architecture_mismatch_names_the_tensors():
    model = torch.nn.Sequential(torch.nn.Linear(3, 2), torch.nn.Linear(2, 1))
    other = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.Linear(4, 1), torch.nn.Linear(1, 1))
    with pytest.raises(CheckpointError) as info:
        load_model_state(model, other.state_dict(), "other.pt")
    message = str(info.value)
    assert "other.pt" in message
    assert "2.weight" in message and "unexpected" in message
    assert "0.weight: checkpoint [4, 3] vs model [2, 3]" in message
    assert describe_state_mismatch(model.state_dict(), model.state_dict()) is None
    expected = {name: torch.zeros(1) for name in ("a", "b", "c")}
    assert describe_state_mismatch(expected, {}, limit=2) == "3 missing in the checkpoint: a, b, … (1 more)"


def test_extract_strips_wrapper_prefixes():
    state = {"module.conv.weight": torch.zeros(1), "module._orig_mod.bias": torch.ones(1),
             "_orig_mod.module.head.weight": torch.ones(1)}  # a compiled DDP model: prefixes in any order
    assert sorted(extract_model_state({"state_dict": state})) == ["bias", "conv.weight", "head.weight"]
    with pytest.raises(CheckpointError, match="no model state"):
        extract_model_state({"model": {"a": 1}})


def test_extract_refuses_a_state_dict_with_a_non_string_key_naming_the_file():
    """A non-string key is no state dict: CheckpointError naming the file, not a TypeError from the prefixes."""
    with pytest.raises(CheckpointError, match=r"^run\.pt: no model state dict found"):
        extract_model_state({"model": {0: torch.zeros(1), "conv.weight": torch.zeros(1)}}, "run.pt")


def test_an_error_that_is_not_damage_propagates_from_the_zip_check(tmp_path, monkeypatch):
    """Only what a damaged archive raises makes a checkpoint 'corrupt'. Anything else (here MemoryError while
    the CRCs are read) must not: the scan would skip the newest good checkpoint, resume from an older one and
    later overwrite it."""
    for step in (1, 2):
        torch.save({**_payload(), "step": step}, tmp_path / step_checkpoint_name(step))  # no sidecar: zip CRCs

    def out_of_memory(self):
        raise MemoryError

    monkeypatch.setattr(zipfile.ZipFile, "testzip", out_of_memory)
    with pytest.raises(MemoryError):
        load_checkpoint(tmp_path / step_checkpoint_name(2))
    with pytest.raises(MemoryError):
        scan_step_checkpoints(tmp_path)


def test_an_error_that_is_not_damage_propagates_from_torch_load(tmp_path, monkeypatch):
    """Same as the zip check, for the unpickling after it: a MemoryError in torch.load of the newest (verified)
    checkpoint must not be reported as a corrupt file, which the scan would skip for an older one."""
    for step in (1, 2):
        save_checkpoint(tmp_path / step_checkpoint_name(step), {**_payload(), "step": step})

    def out_of_memory(*args, **kwargs):
        raise MemoryError

    monkeypatch.setattr(torch, "load", out_of_memory)
    with pytest.raises(MemoryError):
        load_checkpoint(tmp_path / step_checkpoint_name(2))
    with pytest.raises(MemoryError):
        scan_step_checkpoints(tmp_path)
