"""A trial's Tune checkpoint, without Ray: the trainer's checkpoint packed into it and unpacked into another
(empty or stale) run folder resumes the training exactly (bitwise-equal losses), and a checkpoint folder that is
not ours is refused with a clear error."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from acfnet.engine.checkpoint import sidecar_path
from acfnet.engine.hooks import HookBase
from acfnet.engine.results import BEST_CHECKPOINT, CHECKPOINT_DIR
from acfnet.errors import CheckpointError
from orchestrate.trial import pack_checkpoint, unpack_checkpoint
from tests.engine.fakes import fake_cfg, fake_trainer


class StopAfter(HookBase):
    def __init__(self, step: int) -> None:
        self.step = step

    def should_stop(self, trainer) -> bool:
        return trainer.step >= self.step


def _losses(history: list[dict[str, float]]) -> dict[int, float]:
    return {int(h["step"]): h["total"] for h in history}


def _evaluate(model, step, out_dir, final):
    return {"epe": 10.0 - step}  # better every time: best.pt is written at each evaluation


def test_a_packed_checkpoint_resumes_exactly_in_another_run_folder(tmp_path: Path) -> None:
    torch.set_num_threads(1)
    cfg = fake_cfg(max_steps=8, checkpoint_every=4, eval_every=2)
    reference = fake_trainer(cfg, tmp_path / "reference", evaluate_fn=_evaluate).run(resume=False)

    fake_trainer(cfg, tmp_path / "first", hooks=[StopAfter(4)], evaluate_fn=_evaluate).run(resume=False)
    step_file = tmp_path / "first" / CHECKPOINT_DIR / "step-00000004.pt"
    tune_dir = tmp_path / "tune_checkpoint"
    pack_checkpoint(step_file, tune_dir)
    assert sorted(p.name for p in tune_dir.iterdir()) == sorted(
        [step_file.name, sidecar_path(step_file).name, BEST_CHECKPOINT, f"{BEST_CHECKPOINT}.sha256"])

    # Another node's folder: a newer local checkpoint of some other run must not win over Tune's record.
    other = tmp_path / "other"
    (other / CHECKPOINT_DIR).mkdir(parents=True)
    (other / CHECKPOINT_DIR / "step-00000006.pt").write_bytes(b"not this run's checkpoint")
    assert unpack_checkpoint(tune_dir, other) == 4
    assert sorted(p.name for p in (other / CHECKPOINT_DIR).iterdir()) == sorted(p.name for p in tune_dir.iterdir())

    resumed = fake_trainer(cfg, other, evaluate_fn=_evaluate).run(resume=True)
    assert resumed.resumed_from is not None and resumed.resumed_from.name == "step-00000004.pt"
    expected = {s: v for s, v in _losses(reference.history).items() if s > 4}
    assert _losses(resumed.history) == expected and sorted(expected) == [5, 6, 7, 8]  # bitwise equal
    assert resumed.best_metric == reference.best_metric


def test_a_checkpoint_folder_without_one_step_file_is_refused(tmp_path: Path) -> None:
    folder = tmp_path / "checkpoint_000001"
    folder.mkdir()
    (folder / BEST_CHECKPOINT).write_bytes(b"x")
    with pytest.raises(CheckpointError, match=r"checkpoint_000001.*exactly one step-XXXXXXXX\.pt.*--fresh"):
        unpack_checkpoint(folder, tmp_path / "out")


def test_a_pruned_checkpoint_named_by_tunes_saved_state_gives_way_to_the_newest_in_storage(tmp_path: Path) -> None:
    """After a driver crash Tune's saved state may name a checkpoint it pruned later (``checkpoint.keep``): the
    trial resumes from the newest ``checkpoint_NNNNNN`` still in its storage folder, not from step 0."""
    from ray import tune

    from orchestrate.trial import existing_checkpoint

    trial_dir = tmp_path / "tune" / "sigma=0.8_seed=0"
    for index in (2, 10, 3):  # numeric order, not text order: 10 is the newest
        (trial_dir / f"checkpoint_{index:06d}").mkdir(parents=True)
    (trial_dir / "checkpoint_000011.tmp").mkdir()  # not a checkpoint folder
    present = tune.Checkpoint(str(trial_dir / "checkpoint_000003"))
    assert existing_checkpoint(present) is present
    newest = existing_checkpoint(tune.Checkpoint(str(trial_dir / "checkpoint_000001")))
    assert newest is not None and Path(newest.path) == trial_dir / "checkpoint_000010"
    assert existing_checkpoint(tune.Checkpoint(str(tmp_path / "elsewhere" / "checkpoint_000001"))) is None
    assert existing_checkpoint(None) is None
