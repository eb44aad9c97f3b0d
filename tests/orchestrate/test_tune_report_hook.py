"""The trial's Tune reporting hook, without Ray running: an evaluation travels with the checkpoint of its step and
is reported once, a checkpoint without an evaluation is reported at once (a retry resumes from it), every report
says which step the attempt started from, and a stop request reaches the trainer."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import pytest

from orchestrate.tune_glue import TuneReportHook


def _hook(tmp_path: Path) -> tuple[TuneReportHook, list[tuple[dict, str | None]]]:
    reports: list[tuple[dict, str | None]] = []
    payload = {"out_dir": str(tmp_path), "metric": "val/epe", "trial_id": "t0", "sweep_file": "sweep.yaml"}
    return TuneReportHook(payload, lambda metrics, ckpt: reports.append((metrics, ckpt))), reports


def test_an_evaluation_is_reported_with_the_checkpoint_of_its_step(tmp_path):
    hook, reports = _hook(tmp_path)
    trainer = SimpleNamespace(step=2)
    hook.before_train(trainer)  # type: ignore[arg-type]
    hook.after_eval(trainer, {"epe": 1.5, "d1": 0.2})  # type: ignore[arg-type]
    assert reports == []  # held: a checkpoint of step 2 may follow
    hook.on_checkpoint(trainer, tmp_path / "step-00000002.pt")  # type: ignore[arg-type]
    assert reports == [({"val/epe": 1.5, "val/d1": 0.2, "step": 2.0, "start_step": 2.0},
                        str(tmp_path / "step-00000002.pt"))]

    trainer.step = 4
    hook.after_eval(trainer, {"epe": 1.0})  # type: ignore[arg-type]
    hook.after_step(trainer, 5, {"total": 0.1})  # type: ignore[arg-type]
    assert reports[-1] == ({"val/epe": 1.0, "step": 4.0, "start_step": 2.0}, None)  # no checkpoint at step 4
    hook.flush()
    assert len(reports) == 2  # reported once
    assert hook.last_metrics == {"val/epe": 1.0}


def test_a_checkpoint_without_an_evaluation_is_reported_at_once(tmp_path):
    hook, reports = _hook(tmp_path)
    trainer = SimpleNamespace(step=0)
    hook.before_train(trainer)  # type: ignore[arg-type]
    trainer.step = 2
    hook.after_eval(trainer, {"epe": 1.5})  # type: ignore[arg-type]
    trainer.step = 3
    hook.on_checkpoint(trainer, tmp_path / "step-00000003.pt")  # type: ignore[arg-type]
    assert reports == [({"val/epe": 1.5, "step": 2.0, "start_step": 0.0}, None),
                       ({"step": 3.0, "start_step": 0.0}, str(tmp_path / "step-00000003.pt"))]
    hook.flush()
    assert len(reports) == 2 and hook.last_checkpoint == str(tmp_path / "step-00000003.pt")


def test_a_missing_sweep_metric_names_the_sweep_file_and_stop_requests_reach_the_trainer(tmp_path):
    hook, _ = _hook(tmp_path)
    trainer = SimpleNamespace(step=1)
    with pytest.raises(KeyError, match=r"'val/epe'.*sweep\.yaml"):
        hook.after_eval(trainer, {"d1": 0.3})  # type: ignore[arg-type]
    assert hook.should_stop(trainer) is False  # type: ignore[arg-type]
    hook.stop_requested = True
    assert hook.should_stop(trainer) is True  # type: ignore[arg-type]


def test_the_fault_injection_kills_once_after_wiping_the_out_dir_if_asked(tmp_path, monkeypatch):
    from orchestrate import tune_glue

    killed: list[tuple[int, int]] = []
    monkeypatch.setattr(tune_glue.os, "kill", lambda pid, signum: killed.append((pid, signum)))
    hook, _ = _hook(tmp_path / "out")
    hook.maybe_kill_self()
    assert killed == []  # no fault in the payload
    marker = tmp_path / "faults" / "killed"
    hook.payload = {**hook.payload, "fault": {"marker": str(marker), "wipe_out_dir": True}}
    hook.maybe_kill_self()
    assert killed == [(tune_glue.os.getpid(), tune_glue.signal.SIGKILL)]
    assert marker.is_file() and not (tmp_path / "out").exists()
    hook.maybe_kill_self()
    assert len(killed) == 1  # the marker says it happened


def test_the_interrupt_relay_raises_sigusr1_once_and_only_to_a_python_handler(monkeypatch):
    import signal

    from orchestrate import tune_glue

    received: list[int] = []
    monkeypatch.setattr(tune_glue, "INTERRUPTED", tune_glue.threading.Event())
    relay = tune_glue.InterruptRelay()
    previous = signal.signal(signal.SIGUSR1, signal.SIG_DFL)
    try:
        relay.on_step_begin(0, [])
        tune_glue.INTERRUPTED.set()
        relay.on_step_begin(1, [])  # the default action would kill the driver: nothing is raised
        signal.signal(signal.SIGUSR1, lambda signum, frame: received.append(signum))
        relay.on_step_begin(2, [])
        relay.on_step_begin(3, [])
    finally:
        signal.signal(signal.SIGUSR1, previous)
    assert received == [signal.SIGUSR1]
    assert tune_glue.InterruptRelay().relayed is False  # a new relay has not relayed
