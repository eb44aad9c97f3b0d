"""Data that must never be lost: checkpoint integrity without a sidecar, the file/sidecar pair under a crash
at any point, stale temporary files, the refusal to start over a run whose checkpoints are all unusable, and a
metrics log that holds each step once after any resume."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import acfnet.engine.checkpoint as checkpoint_module
from acfnet.atomic import remove_stale_temp_files
from acfnet.engine.checkpoint import (
    load_checkpoint,
    save_checkpoint,
    sidecar_path,
    step_checkpoint_name,
    verify_checkpoint,
)
from acfnet.engine.results import BEST_CHECKPOINT, METRICS_LOG
from acfnet.errors import CheckpointError

from .fakes import fake_cfg, fake_trainer


def _payload(step: int) -> dict:
    torch.manual_seed(step)
    return {"format": "acfnet-checkpoint", "step": step, "model": torch.nn.Linear(4, 3).state_dict()}


def _same_payload(a: dict, b: dict) -> bool:
    return a["step"] == b["step"] and all(torch.equal(a["model"][k], b["model"][k]) for k in b["model"])


def _logged_steps(out_dir: Path, kind: str) -> list[int]:
    lines = (out_dir / METRICS_LOG).read_text().splitlines()
    return [json.loads(line)["step"] for line in lines if json.loads(line)["kind"] == kind]


# ---------------------------------------------------------------------------------------- integrity, no sidecar
def _tensor_record_offset(path: Path) -> int:
    """The file offset of the first byte of the first tensor's data (``archive/data/0``)."""
    with zipfile.ZipFile(path) as archive:
        info = next(i for i in archive.infolist() if i.filename.endswith("data/0"))
        with archive.open(info) as member:  # opening moves past the local header to the data
            member.read(0)
        raw = path.read_bytes()
        header_name_len = int.from_bytes(raw[info.header_offset + 26 : info.header_offset + 28], "little")
        header_extra_len = int.from_bytes(raw[info.header_offset + 28 : info.header_offset + 30], "little")
        return info.header_offset + 30 + header_name_len + header_extra_len


def test_a_flipped_bit_in_a_weight_is_caught_without_a_sidecar(tmp_path):
    path = save_checkpoint(tmp_path / "a.pt", _payload(1))
    sidecar_path(path).unlink()
    assert verify_checkpoint(path) is True  # verified by the zip CRCs
    data = bytearray(path.read_bytes())
    data[_tensor_record_offset(path) + 5] ^= 0x04  # one bit of the weight matrix
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=r"a\.pt: checkpoint is corrupt .*CRC-32"):
        load_checkpoint(path)


_ORIGINAL = _payload(7)


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(position=st.floats(0.0, 1.0, exclude_max=True), bit=st.integers(0, 7))
def test_any_single_bit_flip_is_refused_or_harmless(tmp_path, position, bit):
    """Without a sidecar a one-bit change anywhere in the file either raises CheckpointError or leaves every
    value loaded unchanged (a bit in zip padding or a timestamp); it never loads altered data."""
    path = save_checkpoint(tmp_path / "p.pt", _ORIGINAL)
    sidecar_path(path).unlink(missing_ok=True)
    data = bytearray(path.read_bytes())
    data[int(position * len(data))] ^= 1 << bit
    path.write_bytes(bytes(data))
    try:
        loaded = load_checkpoint(path)
    except CheckpointError:
        return
    assert loaded.keys() == _ORIGINAL.keys() and _same_payload(loaded, _ORIGINAL)


def test_a_legacy_format_file_without_sidecar_is_loaded_with_an_unverified_warning(tmp_path):
    path = tmp_path / "legacy.pt"
    torch.save(_payload(2), path, _use_new_zipfile_serialization=False)
    with pytest.warns(RuntimeWarning, match=r"legacy\.pt: integrity unverified"):
        assert load_checkpoint(path)["step"] == 2


# ----------------------------------------------------------------------------- the pair under a crash anywhere
class SimulatedCrash(BaseException):
    """The process dies here (BaseException: no handler of the code under test catches it)."""


def _crash_at(monkeypatch, crash_point: int) -> list[str]:
    """Make the ``crash_point``-th file operation of save_checkpoint (a durable delete or an atomic write, each
    counted before and after it happens) crash; returns the log of operations done."""
    done: list[str] = []
    counter = {"n": 0}

    def tick(label: str) -> None:
        if counter["n"] == crash_point:
            raise SimulatedCrash(label)
        counter["n"] += 1

    def wrap(function, name):
        def wrapped(path, *args):
            tick(f"before {name} {Path(path).name}")
            result = function(path, *args)
            done.append(f"{name} {Path(path).name}")
            tick(f"after {name} {Path(path).name}")
            return result

        return wrapped

    monkeypatch.setattr(checkpoint_module, "atomic_write_bytes", wrap(checkpoint_module.atomic_write_bytes, "write"))
    remove = getattr(checkpoint_module, "remove_durably", None)
    if remove is not None:
        monkeypatch.setattr(checkpoint_module, "remove_durably", wrap(remove, "remove"))
    return done


@pytest.mark.parametrize("crash_point", range(6))
def test_best_and_its_sidecar_agree_after_a_crash_at_any_point(tmp_path, monkeypatch, crash_point):
    """best.pt is rewritten while the process dies at each point of the write: it always loads, as the old
    or the new version (a crash between the file and its digest used to leave a valid file refused as
    corrupt)."""
    best = tmp_path / BEST_CHECKPOINT
    save_checkpoint(best, _payload(1))
    done = _crash_at(monkeypatch, crash_point)
    try:
        save_checkpoint(best, _payload(2))
    except SimulatedCrash:
        pass
    monkeypatch.undo()
    loaded = load_checkpoint(best)
    assert _same_payload(loaded, _payload(2) if f"write {best.name}" in done else _payload(1))


# ----------------------------------------------------------------------------------------- stale temporaries
def test_stale_temporaries_of_checkpoints_are_removed_and_nothing_else(tmp_path):
    ours = [".step-00000004.pt.k3j_9x2a.tmp", ".best.pt.sha256.abcdefgh.tmp", ".best.pt.0a1b2c3d.tmp"]
    others = [".step-00000004.pt.tmp", ".notes.txt.abcdefgh.tmp", "step-00000004.pt.abcdefgh.tmp",
              ".best.pt.ABCDEFGH.tmp", ".best.pt.abcdefgh.tmp.keep"]
    for name in ours + others:
        (tmp_path / name).write_bytes(b"x")
    removed = remove_stale_temp_files(tmp_path, checkpoint_module.CHECKPOINT_FILES)
    assert sorted(p.name for p in removed) == sorted(ours)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(others)
    assert remove_stale_temp_files(tmp_path / "missing", r"x") == []


def test_a_run_start_deletes_the_temporaries_a_killed_write_left(tmp_path):
    cfg = fake_cfg(max_steps=4)
    fake_trainer(cfg, tmp_path).run()
    folder = tmp_path / "checkpoints"
    left = [folder / ".step-00000006.pt.ab12cd34.tmp", folder / ".best.pt.sha256.zz99yy88.tmp",
            tmp_path / ".config.yaml.n6uu_a6l.tmp", tmp_path / ".metrics.jsonl.q1w2e3r4.tmp"]  # found by the kill test
    for path in left:
        path.write_bytes(b"half a checkpoint")
    unrelated = folder / "README.txt"
    unrelated.write_text("mine")
    someone_elses = tmp_path / ".notes.txt.ab12cd34.tmp"
    someone_elses.write_text("not ours")
    fake_trainer(fake_cfg(max_steps=6), tmp_path).run()
    assert not any(path.exists() for path in left)
    assert unrelated.read_text() == "mine" and someone_elses.read_text() == "not ours"
    assert not list(folder.glob(".*.tmp"))


# ----------------------------------------------------------------------- no silent restart over a finished run
def _evaluate_by_step(model, step, out_dir, final):
    return {"epe": float((step - 6) ** 2)}  # best at step 6


def test_unusable_step_checkpoints_are_refused_and_best_is_kept(tmp_path):
    cfg = fake_cfg(max_steps=12, checkpoint_every=4, eval_every=3, keep_last=3)
    fake_trainer(cfg, tmp_path, evaluate_fn=_evaluate_by_step).run()
    folder = tmp_path / "checkpoints"
    best, log = folder / BEST_CHECKPOINT, tmp_path / METRICS_LOG
    best_bytes, log_text = best.read_bytes(), log.read_text()
    assert load_checkpoint(best)["step"] == 6
    steps = [folder / step_checkpoint_name(s) for s in (4, 8, 12)]
    for path in steps:
        path.write_bytes(path.read_bytes()[:2000])  # every step checkpoint truncated
    with pytest.raises(CheckpointError) as info, pytest.warns(RuntimeWarning, match="skipping unusable"):
        fake_trainer(cfg, tmp_path, evaluate_fn=_evaluate_by_step).run()
    message = str(info.value)
    assert all(path.name in message for path in steps)
    assert "--fresh" in message and "resume=False" in message and "step-00000006.pt" in message
    assert best.read_bytes() == best_bytes and log.read_text() == log_text  # nothing was overwritten

    # The offered way out: --fresh moves the old run aside; the new log holds each step once.
    fake_trainer(cfg, tmp_path, evaluate_fn=_evaluate_by_step).run(resume=False)
    assert _logged_steps(tmp_path, "train") == list(range(1, 13))
    (old,) = tmp_path.glob("checkpoints.old-*")
    assert (old / BEST_CHECKPOINT).read_bytes() == best_bytes
    (old_log,) = tmp_path.glob("metrics.old-*.jsonl")
    assert old_log.read_text() == log_text


def test_fresh_start_moves_aside_only_a_run_s_checkpoint_folder_and_log_file(tmp_path):
    """--fresh moves a non-empty checkpoints/ FOLDER and a metrics log FILE; a file named checkpoints is not a
    run's checkpoints (refused, nothing moved) and a folder named metrics.jsonl stays where it is."""
    cfg = fake_cfg(max_steps=2)
    (tmp_path / "checkpoints").write_text("not a run's")
    with pytest.raises(NotADirectoryError):
        fake_trainer(cfg, tmp_path).run(resume=False)
    assert (tmp_path / "checkpoints").read_text() == "not a run's" and not list(tmp_path.glob("*.old-*"))

    run = tmp_path / "run"
    (run / METRICS_LOG).mkdir(parents=True)
    (run / METRICS_LOG / "keep").write_text("x")
    (run / "checkpoints").mkdir()
    with pytest.raises(OSError):  # the log cannot be written over a folder; the folder is left as it was
        fake_trainer(cfg, run).run(resume=False)
    assert (run / METRICS_LOG / "keep").read_text() == "x" and not list(run.glob("metrics.old-*"))
    assert (run / "checkpoints").is_dir()  # an empty checkpoints/ is not moved aside


def test_copying_best_to_a_step_name_resumes_from_it(tmp_path):
    """The other offered way out: best.pt is a full checkpoint; as step-00000006.pt the run resumes from it."""
    cfg = fake_cfg(max_steps=12, checkpoint_every=4, eval_every=3, keep_last=3)
    reference = fake_trainer(cfg, tmp_path / "one", evaluate_fn=_evaluate_by_step).run()
    run = tmp_path / "two"
    fake_trainer(cfg, run, evaluate_fn=_evaluate_by_step).run()
    folder = run / "checkpoints"
    for step in (4, 8, 12):
        (folder / step_checkpoint_name(step)).write_bytes(b"garbage")
    (folder / step_checkpoint_name(6)).write_bytes((folder / BEST_CHECKPOINT).read_bytes())
    with pytest.warns(RuntimeWarning, match="skipping unusable"):
        resumed = fake_trainer(cfg, run, evaluate_fn=_evaluate_by_step).run()
    assert resumed.resumed_from.name == step_checkpoint_name(6)
    assert {int(h["step"]): h["total"] for h in resumed.history} == {
        int(h["step"]): h["total"] for h in reference.history if h["step"] > 6
    }


# ------------------------------------------------------------------------------ metrics.jsonl: each step once
def test_a_finished_run_run_again_logs_each_step_once(tmp_path):
    cfg = fake_cfg(max_steps=6, checkpoint_every=3, eval_every=3)
    fake_trainer(cfg, tmp_path, evaluate_fn=_evaluate_by_step).run()
    again = fake_trainer(cfg, tmp_path, evaluate_fn=_evaluate_by_step).run()
    assert again.resumed_from.name == step_checkpoint_name(6) and again.history == []
    assert _logged_steps(tmp_path, "train") == [1, 2, 3, 4, 5, 6]
    assert _logged_steps(tmp_path, "eval") == [3, 6]


def test_a_start_after_a_kill_before_the_first_checkpoint_drops_that_attempts_records(tmp_path):
    cfg = fake_cfg(max_steps=6, checkpoint_every=4)
    log = tmp_path / METRICS_LOG
    tmp_path.mkdir(exist_ok=True)
    # What a run killed at step 3 leaves: three records and a torn fourth line, no checkpoint.
    log.write_text("".join(json.dumps({"kind": "train", "step": s, "total": 9.0}) + "\n" for s in (1, 2, 3))
                   + '{"kind": "train", "st')
    result = fake_trainer(cfg, tmp_path).run()
    assert result.resumed_from is None
    assert _logged_steps(tmp_path, "train") == [1, 2, 3, 4, 5, 6]
    assert all(json.loads(line)["total"] != 9.0 for line in log.read_text().splitlines())
