"""A trial that exhausted its retries is not finished: the same command run again submits it again.

Unit test of the sweep's bookkeeping (:func:`orchestrate.sweep.run_sweep` with Tune and MLflow replaced by
recorders, no Ray), and one Ray test with a trial that really dies (``retries: 0``) and is resumed by the rerun.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, ClassVar

import pytest

import orchestrate.runs
import orchestrate.sweep as sweep_module
from orchestrate.sweep import SweepState, prepare, run_sweep
from orchestrate.trial import KILL_MARKER, RESULT_FILE, read_result
from tests.orchestrate.conftest import write_tiny_sweep


class RecordingClient:
    def log_metric(self, run_id: str, key: str, value: float) -> None:
        pass

    def set_tag(self, run_id: str, key: str, value: str) -> None:
        pass


class RecordingRuns:
    """Stands in for :class:`orchestrate.runs.SweepRuns`: one id per trial, the last status set on each."""

    status: ClassVar[dict[str, str]] = {}

    def __init__(self, spec: Any, uid: str = "") -> None:
        self.client = RecordingClient()

    def parent(self) -> str:
        return "parent"

    def child(self, trial_id: str, group_id: str, **_: Any) -> str:
        return f"run-{trial_id}"

    def set_status(self, run_id: str, status: str, error: str | None = None) -> None:
        RecordingRuns.status[run_id] = status

    def log_artifacts(self, run_id: str, paths: Any, artifact_path: str | None = None) -> None:
        pass


class FakeTune:
    """Stands in for ``_run_tune``: records the submitted trial ids; trials in ``failing`` fail (retries
    exhausted), the others write the result file that :func:`orchestrate.trial.run_trial` writes."""

    def __init__(self) -> None:
        self.submitted: list[list[str]] = []
        self.failing: set[str] = set()

    def __call__(self, spec: Any, payloads: list[dict[str, Any]], interrupted: Any, **_: Any) -> dict[str, str]:
        self.submitted.append([p["trial_id"] for p in payloads])
        errors = {}
        for payload in payloads:
            if payload["trial_id"] in self.failing:
                errors[payload["trial_id"]] = "RuntimeError: simulated failure after the last retry"
                continue
            out = Path(payload["out_dir"])
            out.mkdir(parents=True, exist_ok=True)
            (out / RESULT_FILE).write_text(json.dumps({"trial_id": payload["trial_id"], "value": 1.5,
                                                       "checkpoint": None, "train_result": {}}))
        return errors


@pytest.fixture
def fake_tune(monkeypatch: pytest.MonkeyPatch) -> FakeTune:
    tune = FakeTune()
    RecordingRuns.status = {}
    monkeypatch.setattr(sweep_module, "_run_tune", tune)
    monkeypatch.setattr(orchestrate.runs, "SweepRuns", RecordingRuns)
    monkeypatch.setattr(sweep_module, "write_report", lambda spec, rows: {"summary": [], "plots": []})
    return tune


def test_failed_trial_is_submitted_again_by_the_rerun(fake_tune: FakeTune, tmp_path: Path) -> None:
    path = write_tiny_sweep(tmp_path, name="rerun")
    spec, resolved = prepare(path)
    ok_id, failing_id = (r.plan.trial_id for r in resolved)
    fake_tune.failing = {failing_id}

    first = run_sweep(spec, resolved)
    assert fake_tune.submitted == [[ok_id, failing_id]]
    assert {r.trial_id: r.status for r in first.rows} == {ok_id: "finished", failing_id: "failed"}
    assert not first.ok
    state = SweepState(spec)
    assert state.finished(ok_id) and not state.finished(failing_id)
    assert state.trials[failing_id]["status"] == "failed" and "simulated failure" in state.trials[failing_id]["error"]
    assert RecordingRuns.status[f"run-{failing_id}"] == "FAILED"
    assert RecordingRuns.status["parent"] == "FAILED"

    fake_tune.failing = set()  # the cause was fixed; the same command again
    spec, resolved = prepare(path)
    second = run_sweep(spec, resolved)
    assert fake_tune.submitted[1] == [failing_id]  # the finished trial is kept, the failed one runs again
    assert second.ok and {r.status for r in second.rows} == {"finished"}
    assert SweepState(spec).finished(failing_id) and SweepState(spec).trials[failing_id]["error"] is None
    assert RecordingRuns.status[f"run-{failing_id}"] == "FINISHED"
    assert RecordingRuns.status["parent"] == "FINISHED"


def test_a_trial_failing_twice_stays_failed_and_is_retried_each_time(fake_tune: FakeTune, tmp_path: Path) -> None:
    path = write_tiny_sweep(tmp_path, name="twice", grid={"loss.sigma": [1.2]})
    _, resolved = prepare(path)
    trial_id = resolved[0].plan.trial_id
    fake_tune.failing = {trial_id}
    for attempt in range(2):
        outcome = run_sweep(*prepare(path))
        assert fake_tune.submitted[attempt] == [trial_id]
        assert [r.status for r in outcome.rows] == ["failed"] and not outcome.ok
    assert read_result(resolved[0].plan.out_dir) is None


@pytest.mark.ray
@pytest.mark.slow
def test_rerun_resumes_a_trial_that_died_with_no_retries_left(ray_session: Any, tmp_path: Path) -> None:
    """``retries: 0`` and a trial that SIGKILLs itself after its first checkpoint: it fails; the rerun runs it
    again (resuming from that checkpoint) and leaves the finished trial alone."""
    path = write_tiny_sweep(tmp_path, name="dies", retries=0)
    spec, resolved = prepare(path)
    survivor, victim = (r.plan for r in resolved)
    first = run_sweep(spec, resolved, kill_after_checkpoint=[victim.trial_id], progress_interval_s=60)
    assert (victim.out_dir / KILL_MARKER).is_file()
    assert {r.trial_id: r.status for r in first.rows} == {survivor.trial_id: "finished", victim.trial_id: "failed"}
    stamp = (survivor.out_dir / RESULT_FILE).stat().st_mtime_ns

    spec, resolved = prepare(path)
    second = run_sweep(spec, resolved, progress_interval_s=60)
    assert second.ok, [(r.trial_id, r.status, r.error) for r in second.rows]
    result = read_result(victim.out_dir)
    assert result is not None and (result["train_result"]["resumed_from"] or "").endswith("step-00000002.pt")
    assert (survivor.out_dir / RESULT_FILE).stat().st_mtime_ns == stamp  # not run again
