"""A trial that exhausted its retries is not finished: the same command run again resumes it; finished trials stay.

Unit tests of the sweep's bookkeeping (:func:`orchestrate.sweep.run_sweep` with Tune and MLflow replaced by
recorders, no Ray): Tune's record (a new experiment, then restores of it) decides what runs again, MLflow's
statuses follow it, a changed config is refused, ``--fresh`` starts a new experiment. One Ray test has a trial that
really dies (``retries: 0``) and is resumed by the rerun.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar

import pytest

import orchestrate.runs
import orchestrate.sweep as sweep_module
from acfnet.errors import ConfigError
from orchestrate.sweep import prepare, run_sweep
from orchestrate.tune_record import RecordedTrial, TrialOutcome, check_unchanged
from tests.orchestrate.conftest import tune_reports, write_tiny_sweep


class RecordingClient:
    def log_metric(self, run_id: str, key: str, value: float) -> None:
        pass

    def set_tag(self, run_id: str, key: str, value: str) -> None:
        pass


class RecordingRuns:
    """Stands in for :class:`orchestrate.runs.SweepRuns`: one id per trial and sweep uid, the last status set."""

    status_of: ClassVar[dict[str, str]] = {}
    uids: ClassVar[list[str]] = []

    def __init__(self, spec: Any, uid: str = "") -> None:
        self.client = RecordingClient()
        self.uid = uid
        RecordingRuns.uids.append(uid)

    def parent(self) -> str:
        return f"parent-{self.uid}"

    def child(self, trial_id: str, group_id: str, **_: Any) -> str:
        return f"run-{trial_id}-{self.uid}"

    def status(self, run_id: str) -> str:
        return RecordingRuns.status_of.get(run_id, "SCHEDULED")

    def set_status(self, run_id: str, status: str, error: str | None = None) -> None:
        RecordingRuns.status_of[run_id] = status

    def log_artifacts(self, run_id: str, paths: Any, artifact_path: str | None = None) -> None:
        pass

    def has_artifact(self, run_id: str, path: str) -> bool:
        return False

    def set_trial_times(self, run_id: str, out_dir: Any) -> bool:
        return False

    def log_ablation(self, parent_id: str, table: Any) -> str:
        return f"view-{parent_id}"


class FakeTune:
    """Stands in for Tune: ``recorded`` is the experiment (payloads and statuses); a new experiment records the
    payloads, a restore runs the unfinished ones. Trials in ``failing`` fail (retries exhausted)."""

    def __init__(self) -> None:
        self.submitted: list[list[str]] = []
        self.failing: set[str] = set()
        self.recorded: dict[str, RecordedTrial] = {}

    def __call__(self, spec: Any, payloads: list[dict[str, Any]] | None, interrupted: Any,
                 **_: Any) -> dict[str, TrialOutcome]:
        if payloads is not None:
            self.recorded = {p["trial_id"]: RecordedTrial(p, "PENDING") for p in payloads}
        todo = [t for t, r in self.recorded.items() if not r.finished]
        self.submitted.append(todo)
        outcomes = {t: TrialOutcome("finished", 1.5) for t in self.recorded}
        for trial_id in todo:
            payload = self.recorded[trial_id].payload
            if trial_id in self.failing:
                self.recorded[trial_id] = RecordedTrial(payload, "ERROR")
                outcomes[trial_id] = TrialOutcome("failed", error="RuntimeError: simulated failure, no retry left")
            else:
                self.recorded[trial_id] = RecordedTrial(payload, "TERMINATED")
        return outcomes


@pytest.fixture
def fake_tune(monkeypatch: pytest.MonkeyPatch) -> FakeTune:
    tune = FakeTune()
    RecordingRuns.status_of, RecordingRuns.uids = {}, []
    monkeypatch.setattr(sweep_module, "_run_tune", tune)
    monkeypatch.setattr(sweep_module, "_init_ray", lambda *args, **kwargs: False)  # no Ray for a fake Tune
    monkeypatch.setattr(sweep_module, "recorded_trials", lambda spec: dict(tune.recorded) or None)
    monkeypatch.setattr(sweep_module, "recorded_outcomes",
                        lambda spec: {t: TrialOutcome("finished", 1.5) for t in tune.recorded})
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
    uid = RecordingRuns.uids[0]
    failing_run = f"run-{failing_id}-{uid}"
    assert next(r.error for r in first.rows if r.trial_id == failing_id).endswith("no retry left")
    assert RecordingRuns.status_of[failing_run] == "FAILED" and RecordingRuns.status_of[f"parent-{uid}"] == "FAILED"

    fake_tune.failing = set()  # the cause was fixed; the same command again
    second = run_sweep(*prepare(path))
    assert fake_tune.submitted[1] == [failing_id]  # the finished trial is kept, the failed one runs again
    assert RecordingRuns.uids[1] == uid  # the same experiment, hence the same MLflow runs
    assert second.ok and {r.status for r in second.rows} == {"finished"}
    assert RecordingRuns.status_of[failing_run] == "FINISHED" and RecordingRuns.status_of[f"parent-{uid}"] == "FINISHED"

    third = run_sweep(*prepare(path))  # nothing left to run: Tune is not started, the summary is still written
    assert len(fake_tune.submitted) == 2 and third.ok


def test_a_trial_failing_twice_stays_failed_and_is_retried_each_time(fake_tune: FakeTune, tmp_path: Path) -> None:
    path = write_tiny_sweep(tmp_path, name="twice", grid={"loss.sigma": [1.2]})
    _, resolved = prepare(path)
    trial_id = resolved[0].plan.trial_id
    fake_tune.failing = {trial_id}
    for attempt in range(2):
        outcome = run_sweep(*prepare(path))
        assert fake_tune.submitted[attempt] == [trial_id]
        assert [r.status for r in outcome.rows] == ["failed"] and not outcome.ok
    assert fake_tune.recorded[trial_id].status == "ERROR"


def test_fresh_starts_a_new_experiment_with_new_runs(fake_tune: FakeTune, tmp_path: Path) -> None:
    path = write_tiny_sweep(tmp_path, name="fresh", grid={"loss.sigma": [1.2]})
    run_sweep(*prepare(path))
    spec, resolved = prepare(path)
    (spec.storage / "tune").mkdir()  # what a real experiment leaves (the fake keeps its record in memory)
    fake_tune.recorded = {}  # --fresh deletes the experiment with the storage folder
    run_sweep(spec, resolved, fresh=True)
    assert not (spec.storage / "tune").exists()
    assert fake_tune.submitted == [[resolved[0].plan.trial_id]] * 2
    assert len(set(RecordingRuns.uids)) == 2  # a new sweep uid: the old MLflow runs are not reused


def test_fresh_refuses_to_delete_a_folder_that_is_not_a_sweep_storage(fake_tune: FakeTune, tmp_path: Path) -> None:
    path = write_tiny_sweep(tmp_path, name="notours", grid={"loss.sigma": [1.2]}, storage="elsewhere")
    spec, resolved = prepare(path)
    spec.storage.mkdir()
    (spec.storage / "thesis.tex").write_text("precious")
    with pytest.raises(ConfigError, match=r"--fresh would delete .*elsewhere.*not a sweep storage folder"):
        run_sweep(spec, resolved, fresh=True)
    assert (spec.storage / "thesis.tex").is_file()


def test_an_experiment_folder_that_cannot_be_restored_is_left_alone(fake_tune: FakeTune, tmp_path: Path) -> None:
    spec, resolved = prepare(write_tiny_sweep(tmp_path, name="broken", grid={"loss.sigma": [1.2]}))
    (spec.storage / "tune").mkdir(parents=True)
    (spec.storage / "tune" / "tuner.pkl").write_bytes(b"")  # a driver killed before Tune saved its state
    with pytest.raises(ConfigError, match=r"tune holds no Tune experiment that can be restored.*--fresh"):
        run_sweep(spec, resolved)
    assert fake_tune.submitted == [] and (spec.storage / "tune" / "tuner.pkl").is_file()


def test_a_changed_config_or_trial_set_is_refused_on_resume(tmp_path: Path) -> None:
    path = write_tiny_sweep(tmp_path, name="changed")
    spec, resolved = prepare(path)
    recorded = {r.plan.trial_id: RecordedTrial({"config": dict(r.flat)}, "TERMINATED") for r in resolved}
    check_unchanged(spec, resolved, recorded)  # the same sweep: fine

    spec2, resolved2 = prepare(write_tiny_sweep(tmp_path, name="changed", overrides={"train.lr": 0.5}))
    with pytest.raises(ConfigError, match=r"its config changed since it ran .*train\.lr: .* -> '0\.5'.*--fresh"):
        check_unchanged(spec2, resolved2, recorded)

    spec3, resolved3 = prepare(write_tiny_sweep(tmp_path, name="changed", grid={"loss.sigma": [0.8, 1.2, 2.0]}))
    with pytest.raises(ConfigError, match=r"trials changed since .*new: sigma=2_seed=0; gone: none.*--fresh"):
        check_unchanged(spec3, resolved3, recorded)


@pytest.mark.ray
@pytest.mark.slow
def test_rerun_resumes_a_trial_that_died_with_no_retries_left(ray_session: Any, tmp_path: Path) -> None:
    """``retries: 0`` and a trial that SIGKILLs itself after its first checkpoint: it fails; the rerun restores the
    Tune experiment, resumes it from that checkpoint (step 2) and leaves the finished trial alone."""
    path = write_tiny_sweep(tmp_path, name="dies", retries=0)
    spec, resolved = prepare(path)
    survivor, victim = (r.plan for r in resolved)
    first = run_sweep(spec, resolved, kill_after_checkpoint=[victim.trial_id], progress_interval_s=60)
    assert (spec.storage / "faults" / victim.trial_id).is_file()  # it really was SIGKILLed
    assert {r.trial_id: r.status for r in first.rows} == {survivor.trial_id: "finished", victim.trial_id: "failed"}
    survivor_reports = tune_reports(spec, survivor.trial_id)

    spec, resolved = prepare(path)
    second = run_sweep(spec, resolved, progress_interval_s=60)
    assert second.ok, [(r.trial_id, r.status, r.error) for r in second.rows]
    assert [(r["step"], r["start_step"]) for r in tune_reports(spec, victim.trial_id)] == [(2, 0), (4, 2)]
    assert tune_reports(spec, survivor.trial_id) == survivor_reports  # not run again


def test_tunes_result_becomes_the_trials_outcome(tmp_path: Path) -> None:
    """Tune's status decides: TERMINATED is finished, ERROR (or an error) failed, anything else interrupted; the
    curve keeps one value per step (the retry's, for a step reported twice)."""
    from types import SimpleNamespace

    import pandas as pd

    from orchestrate.tune_record import trial_outcome

    folder = tmp_path / "checkpoint_000001"
    folder.mkdir()
    (folder / "step-00000004.pt").write_bytes(b"")
    frame = pd.DataFrame({"step": [2, 3, 2, 4], "val/epe": [3.0, float("nan"), 2.5, 2.0]})

    def result(**fields: Any) -> Any:
        base = {"error": None, "checkpoint": SimpleNamespace(path=str(folder)), "metrics_dataframe": frame}
        return SimpleNamespace(**{**base, **fields})

    done = trial_outcome(result(), "TERMINATED", "val/epe")
    assert done == TrialOutcome("finished", 2.0, folder / "step-00000004.pt", curve=[(2, 2.5), (4, 2.0)])
    (folder / "best.pt").write_bytes(b"")
    assert trial_outcome(result(), "TERMINATED", "val/epe").checkpoint == folder / "best.pt"
    failed = trial_outcome(result(error=RuntimeError("boom\n")), "ERROR", "val/epe")
    assert (failed.status, failed.error, failed.checkpoint) == ("failed", "boom", None)
    assert trial_outcome(result(), "ERROR", "val/epe").status == "failed"
    for status in ("RUNNING", "PENDING", "PAUSED"):
        assert trial_outcome(result(), status, "val/epe").status == "interrupted"
    assert trial_outcome(result(metrics_dataframe=None, checkpoint=None), "PENDING", "val/epe") == TrialOutcome(
        "interrupted")


def test_a_trial_failed_by_a_metric_named_step_still_gets_its_outcome() -> None:
    """A sweep metric named ``step`` (not a trainer metric: the trial's hook fails it, naming 'metric.name') is also
    the column of the steps of Tune's results: the outcome still says why the trial failed, and its curve is that
    column, as for any other metric."""
    from types import SimpleNamespace

    import pandas as pd

    from orchestrate.tune_record import trial_outcome

    frame = pd.DataFrame({"step": [2, 4], "start_step": [0, 0]})  # checkpoints reported without an evaluation
    result = SimpleNamespace(error=KeyError("the sweep's metric 'step' is not among the evaluation metrics"),
                             checkpoint=None, metrics_dataframe=frame)
    outcome = trial_outcome(result, "ERROR", "step")
    assert outcome == TrialOutcome("failed", 4.0, error=str(result.error), curve=[(2, 2.0), (4, 4.0)])


def test_the_result_grid_gives_the_outcome_of_every_recorded_trial_only(tmp_path: Path,
                                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    """Each result of the grid is matched to its trial by the payload's id, with the status the experiment
    recorded; a result without a config, or of a trial the experiment does not hold, is left out."""
    from types import SimpleNamespace

    import pandas as pd

    import orchestrate.tune_record as tune_record
    from orchestrate.spec import expand_trials, load_sweep

    spec = load_sweep(write_tiny_sweep(tmp_path))
    ids = [plan.trial_id for plan in expand_trials(spec)]
    monkeypatch.setattr(tune_record, "recorded_trials", lambda spec: {
        ids[0]: RecordedTrial({"trial_id": ids[0]}, "ERROR"), ids[1]: RecordedTrial({"trial_id": ids[1]}, "RUNNING")})

    def result(trial_id: str | None, value: float) -> Any:
        return SimpleNamespace(config={"trial": {"trial_id": trial_id}} if trial_id else {}, error=None,
                               checkpoint=None, metrics_dataframe=pd.DataFrame({"step": [1], "val/epe": [value]}))

    grid = [result(ids[1], 2.0), result(None, 9.0), result("not-a-trial", 8.0), result(ids[0], 1.0)]
    outcomes = tune_record.outcomes_of(spec, grid)
    assert list(outcomes) == [ids[1], ids[0]]
    assert outcomes[ids[0]] == TrialOutcome("failed", 1.0, error="Tune recorded the trial as failed",
                                            curve=[(1, 1.0)])
    assert outcomes[ids[1]] == TrialOutcome("interrupted", 2.0, curve=[(1, 2.0)])


def test_mlflow_runs_are_prepared_while_ray_starts_and_ray_stops_when_that_fails(
        fake_tune: FakeTune, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The driver creates the MLflow runs in a second thread while Ray starts (both wait on other processes); a
    failure there still stops the Ray this sweep started, and reaches the caller as the ConfigError it is."""
    import threading
    import time

    import ray

    events: list[tuple[str, str]] = []

    def slow_ray_start(*args: Any, **kwargs: Any) -> bool:
        events.append(("ray start", threading.current_thread().name))
        time.sleep(1.0)
        events.append(("ray started", threading.current_thread().name))
        return True

    def slow_ray_stop() -> None:
        events.append(("ray stop", threading.current_thread().name))
        time.sleep(1.0)
        events.append(("ray stopped", threading.current_thread().name))

    class SlowRuns(RecordingRuns):
        def parent(self) -> str:
            events.append(("mlflow parent", threading.current_thread().name))
            return super().parent()

        def set_status(self, run_id: str, status: str, error: str | None = None) -> None:
            if status != "SCHEDULED":
                events.append(("mlflow final status", threading.current_thread().name))
                time.sleep(0.3)
            super().set_status(run_id, status, error)

    monkeypatch.setattr(sweep_module, "_init_ray", slow_ray_start)
    monkeypatch.setattr(ray, "shutdown", slow_ray_stop)
    monkeypatch.setattr(orchestrate.runs, "SweepRuns", SlowRuns)
    spec, resolved = prepare(write_tiny_sweep(tmp_path))
    assert run_sweep(spec, resolved).ok
    names = [name for name, _ in events]
    assert names.index("mlflow parent") < names.index("ray started")  # side by side, not one after the other
    assert dict(events)["mlflow parent"] != dict(events)["ray start"]  # in another thread
    # The final statuses and the report go to MLflow while Ray stops, and the sweep returns when both are done.
    statuses = [i for i, name in enumerate(names) if name == "mlflow final status"]
    assert statuses[0] < names.index("ray stopped") and statuses[-1] > names.index("ray stop")
    assert names.count("mlflow final status") == 3  # two trials and the parent

    class GoneRuns(RecordingRuns):
        def parent(self) -> str:
            raise ConfigError("mlflow.tracking_uri", "the tracking store refused the run", "sweep.yaml")

    events.clear()
    fake_tune.recorded = {}  # a new experiment: Ray is needed
    monkeypatch.setattr(orchestrate.runs, "SweepRuns", GoneRuns)
    with pytest.raises(ConfigError, match="refused the run"):
        run_sweep(spec, resolved, fresh=True)
    assert [name for name, _ in events] == ["ray start", "ray started", "ray stop", "ray stopped"]
