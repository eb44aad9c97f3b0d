"""SIGKILL at random (seeded) moments of a short training, over and over: every file left loads, the final
resume gives the losses of an uninterrupted run, the log holds each step once, no temporary file remains."""

from __future__ import annotations

import json
import os
import random
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest
import torch

from acfnet.engine.checkpoint import load_checkpoint
from acfnet.engine.results import BEST_CHECKPOINT, CHECKPOINT_DIR, METRICS_LOG

from .fakes import fake_cfg, fake_trainer

REPO_ROOT = Path(__file__).resolve().parents[2]
STEPS = 40
KILLS = 5


def _evaluate(model, step, out_dir, final):
    """Better at every evaluation, so best.pt is rewritten each time (many writes for a kill to land in)."""
    return {"epe": 100.0 - step + float(model.head.bias.detach().abs().sum())}


def train_in_this_process(out_dir: str, announce: bool = False) -> None:
    """The run under test: 40 steps, a step checkpoint every 2 (2 kept), an evaluation (and best.pt) every step."""
    torch.set_num_threads(1)
    cfg = fake_cfg(max_steps=STEPS, checkpoint_every=2, eval_every=1, keep_last=2)
    trainer = fake_trainer(cfg, out_dir, evaluate_fn=_evaluate)
    if announce:
        print("READY", flush=True)
    trainer.run()


_CHILD = "import sys; from tests.engine.test_kill_resume import train_in_this_process as t; t(sys.argv[1], True)"


def _records(out_dir: Path, kind: str) -> list[dict]:
    lines = (out_dir / METRICS_LOG).read_text().splitlines()
    return [r for r in map(json.loads, lines) if r["kind"] == kind]


def _last_logged_step(out_dir: Path) -> int:
    """The newest training step in the (possibly half-written) log; 0 before the first."""
    try:
        lines = (out_dir / METRICS_LOG).read_text().splitlines()
    except OSError:
        return 0
    steps = [0]
    for line in lines:
        try:
            record = json.loads(line)
        except ValueError:
            continue  # the line being written
        if record.get("kind") == "train":
            steps.append(int(record["step"]))
    return max(steps)


def _every_checkpoint_loads(folder: Path) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # "integrity unverified" would be an error too
        for path in sorted(folder.glob("*.pt")):
            assert isinstance(load_checkpoint(path), dict), path


def _start(out: Path) -> subprocess.Popen:
    """The run in a new process, returned once it announced that training starts."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO_ROOT), os.environ.get("PYTHONPATH", "")])}
    child = subprocess.Popen([sys.executable, "-c", _CHILD, str(out)], cwd=REPO_ROOT, env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert child.stdout.readline().strip() == "READY", child.communicate(timeout=60)[1][-3000:]
    return child


def _finish(child: subprocess.Popen) -> None:
    _, stderr = child.communicate(timeout=300)
    assert child.returncode == 0, stderr[-3000:]


@pytest.mark.slow
def test_sigkill_at_random_points_then_resume_matches_an_uninterrupted_run(tmp_path):
    child = _start(tmp_path / "reference")
    start = time.perf_counter()
    _finish(child)
    duration = time.perf_counter() - start  # from READY to the end: the window the kills fall in
    reference = {r["step"]: r["total"] for r in _records(tmp_path / "reference", "train")}
    assert sorted(reference) == list(range(1, STEPS + 1))

    out = tmp_path / "killed"
    folder = out / CHECKPOINT_DIR
    rng = random.Random(20240612)
    kills, temps_seen = 0, 0
    # increasing steps after which to kill, each run resuming below its own: every kill lands before the end
    targets = sorted(rng.sample(range(1, STEPS - 2), KILLS))
    for _ in range(KILLS):
        child = _start(out)
        try:  # once the log shows the target step (or the stale log of the last run does), up to a step later
            target = targets.pop(0)
            deadline = time.perf_counter() + 300
            while _last_logged_step(out) < target and child.poll() is None and time.perf_counter() < deadline:
                time.sleep(0.005)
            time.sleep(rng.uniform(0.0, duration / STEPS))
            if child.poll() is None:
                child.kill()
                kills += 1
        finally:
            child.kill()
            child.communicate()
        temps_seen += len(list(folder.glob(".*.tmp")))
        _every_checkpoint_loads(folder)  # best.pt and every step file, whatever the moment of the kill
    assert kills == KILLS, f"only {kills} of {KILLS} kills landed before the run ended"

    _finish(_start(out))
    resumed = {r["step"]: r["total"] for r in _records(out, "train")}
    assert [r["step"] for r in _records(out, "train")] == list(range(1, STEPS + 1))  # each step once, in order
    assert resumed == reference  # bitwise: every loss as in the uninterrupted run
    assert [r["step"] for r in _records(out, "eval")] == list(range(1, STEPS + 1))
    assert not list(folder.glob(".*.tmp")) and not list(out.glob(".*.tmp"))
    _every_checkpoint_loads(folder)
    assert load_checkpoint(folder / BEST_CHECKPOINT)["step"] == STEPS
    print(f"{kills} kills, {temps_seen} temporary files seen after them, reference run {duration:.2f} s")
