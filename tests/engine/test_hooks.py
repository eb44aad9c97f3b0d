"""The trainer's hook interface: every event reaches every hook in the documented order, through HookBase only."""

from __future__ import annotations

import dataclasses

import pytest

from acfnet.config import TrackingConfig
from acfnet.engine.hooks import HookBase, ProgressBar, TrackingHook
from acfnet.engine.results import NonFiniteLossError

from .fakes import FakeLoss, fake_cfg, fake_trainer


class EventLog(HookBase):
    """Records ``(event, trainer.step)`` for every event of the interface."""

    def __init__(self, stop_at: int | None = None) -> None:
        self.events: list[tuple[str, int]] = []
        self.stop_at = stop_at
        self.result = None
        self.error: BaseException | None = None

    def before_train(self, trainer):
        self.events.append(("before_train", trainer.step))

    def after_step(self, trainer, step, terms):
        assert step == trainer.step and "total" in terms and "lr" in terms and "step" not in terms
        self.events.append(("after_step", step))

    def after_eval(self, trainer, metrics):
        self.events.append(("after_eval", trainer.step))

    def on_checkpoint(self, trainer, path):
        assert path.is_file() and path.name == f"step-{trainer.step:08d}.pt"
        self.events.append(("on_checkpoint", trainer.step))

    def should_stop(self, trainer):
        self.events.append(("should_stop", trainer.step))
        return self.stop_at is not None and trainer.step >= self.stop_at

    def after_train(self, trainer, result):
        self.result = result
        self.events.append(("after_train", trainer.step))

    def on_failure(self, trainer, error):
        self.error = error
        self.events.append(("on_failure", trainer.step))


def _evaluate(model, step, out_dir, final):
    return {"epe": 1.0 / step}


def test_every_event_reaches_the_hook_in_order(tmp_path):
    log = EventLog()
    cfg = fake_cfg(max_steps=4, eval_every=2, checkpoint_every=2)
    result = fake_trainer(cfg, tmp_path, hooks=[log], evaluate_fn=_evaluate).run()
    assert log.events == [
        ("before_train", 0),
        ("after_step", 1), ("should_stop", 1),
        ("after_step", 2), ("after_eval", 2), ("should_stop", 2), ("on_checkpoint", 2),
        ("after_step", 3), ("should_stop", 3),
        ("after_step", 4), ("should_stop", 4),
        ("after_eval", 4), ("on_checkpoint", 4),  # the final evaluation and checkpoint
        ("after_train", 4),
    ]
    assert log.result is result and log.error is None


def test_a_stop_request_checkpoints_and_ends_with_after_train(tmp_path):
    log = EventLog(stop_at=3)
    result = fake_trainer(fake_cfg(max_steps=8, checkpoint_every=0), tmp_path, hooks=[log]).run()
    assert result.stopped_early and result.steps == 3
    assert log.events[-3:] == [("should_stop", 3), ("on_checkpoint", 3), ("after_train", 3)]


def test_a_failure_goes_to_on_failure_not_after_train(tmp_path):
    log = EventLog()
    with pytest.raises(NonFiniteLossError):
        fake_trainer(fake_cfg(max_steps=6), tmp_path, hooks=[log], loss=FakeLoss(nan_at=3)).run()
    assert isinstance(log.error, NonFiniteLossError) and log.error.step == 3
    assert log.events[-1] == ("on_failure", 2) and ("after_train", 2) not in log.events


def test_an_object_that_is_not_a_hook_is_refused(tmp_path):
    class DuckTyped:
        def on_step(self, step, terms):
            pass

    with pytest.raises(TypeError, match=r"subclass acfnet.engine.hooks.HookBase; got DuckTyped"):
        fake_trainer(fake_cfg(), tmp_path, hooks=[DuckTyped()])


def test_a_hook_that_overrides_nothing_changes_nothing(tmp_path):
    cfg = fake_cfg(max_steps=4)
    plain = fake_trainer(cfg, tmp_path / "plain").run()
    hooked = fake_trainer(cfg, tmp_path / "hooked", hooks=[HookBase(), HookBase()]).run()
    assert [h["total"] for h in hooked.history] == [h["total"] for h in plain.history]
    assert hooked.steps == 4 and not hooked.stopped_early


class FakeTracker:
    """Records the calls TrackingHook makes (the real Tracker is tested in tests/test_tracking.py)."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def start(self, params, tags=None):
        self.calls.append(("start", params["train.max_steps"], tags["acfnet.world_size"]))

    def log_metrics(self, metrics, step):
        self.calls.append(("log_metrics", step, sorted(metrics)[0].split("/")[0]))

    def log_artifact(self, path, artifact_path=None):
        self.calls.append(("log_artifact", path.name, artifact_path))

    def set_tags(self, tags):
        self.calls.append(("set_tags", sorted(tags)))

    def flush(self, timeout_s=None):
        self.calls.append(("flush",))
        return True

    def close(self, status="FINISHED"):
        self.calls.append(("close", status))


def test_tracking_hook_records_a_finished_run(tmp_path):
    tracker = FakeTracker()
    cfg = fake_cfg(max_steps=4, log_every=2, checkpoint_every=0, eval_every=2)
    fake_trainer(cfg, tmp_path, hooks=[TrackingHook(tracker)], evaluate_fn=_evaluate).run()  # type: ignore[arg-type]
    assert tracker.calls == [
        ("start", "4", "1"),
        ("log_metrics", 2, "train"), ("log_metrics", 2, "val"),
        ("log_metrics", 4, "train"), ("log_metrics", 4, "val"),
        ("flush",),  # the final checkpoint: what a retry would resume from is all in MLflow
        ("log_artifact", "config.yaml", None), ("log_artifact", "metrics.jsonl", None),
        ("log_artifact", "step-00000004.pt", "checkpoints"),
        ("close", "FINISHED"),
    ]


def test_tracking_hook_closes_with_the_status_of_the_ending(tmp_path):
    tracker = FakeTracker()
    with pytest.raises(NonFiniteLossError):
        fake_trainer(fake_cfg(max_steps=4), tmp_path / "nan", hooks=[TrackingHook(tracker)],  # type: ignore[arg-type]
                     loss=FakeLoss(nan_at=2)).run()
    assert tracker.calls[-2:] == [("set_tags", ["acfnet.failure"]), ("close", "FAILED")]

    class Interrupt(HookBase):
        def after_step(self, trainer, step, terms):
            raise KeyboardInterrupt

    tracker = FakeTracker()
    with pytest.raises(KeyboardInterrupt):
        fake_trainer(fake_cfg(max_steps=4), tmp_path / "ctrl-c", hooks=[Interrupt(), TrackingHook(tracker)]).run()  # type: ignore[arg-type]
    assert tracker.calls[-1] == ("close", "KILLED")

    tracker = FakeTracker()
    cfg = fake_cfg(max_steps=4)
    cfg = dataclasses.replace(cfg, tracking=TrackingConfig(enabled=False, log_checkpoint=False))
    fake_trainer(cfg, tmp_path / "stop", hooks=[EventLog(stop_at=2), TrackingHook(tracker)]).run()  # type: ignore[arg-type]
    assert tracker.calls[-1] == ("close", "KILLED")  # stopped early
    assert not any(call[0] == "log_artifact" and call[2] == "checkpoints" for call in tracker.calls)


def test_progress_bar_counts_steps_and_closes(tmp_path, capsys):
    bar = ProgressBar()
    trainer = fake_trainer(fake_cfg(max_steps=3, checkpoint_every=0), tmp_path, hooks=[bar])
    trainer.run()
    assert bar.bar is None and bar.speed is not None and bar.speed > 0
    assert "3/3" in capsys.readouterr().err


def test_a_failing_before_train_still_closes_the_started_tracking_run(tmp_path):
    class Broken(HookBase):
        def before_train(self, trainer):
            raise OSError("disk full")

    tracker = FakeTracker()
    with pytest.raises(OSError, match="disk full"):
        fake_trainer(fake_cfg(max_steps=2), tmp_path, hooks=[TrackingHook(tracker), Broken()]).run()  # type: ignore[arg-type]
    assert tracker.calls == [("start", "2", "1"), ("close", "FAILED")]


def test_tracking_hook_flushes_before_later_hooks_hear_of_a_checkpoint(tmp_path):
    """A hook after the tracking one (Tune's report, in a sweep) is told of a checkpoint only once MLflow holds
    every metric logged before it, so a process killed right after that hook loses nothing to a retry."""
    tracker = FakeTracker()

    class Witness(HookBase):
        def on_checkpoint(self, trainer, path):
            tracker.calls.append(("witness", path.name))

    cfg = fake_cfg(max_steps=4, log_every=1, checkpoint_every=2, eval_every=2)
    fake_trainer(cfg, tmp_path, hooks=[TrackingHook(tracker), Witness()], evaluate_fn=_evaluate).run()  # type: ignore[arg-type]
    heard = [i for i, call in enumerate(tracker.calls) if call[0] == "witness"]
    assert [tracker.calls[i][1] for i in heard] == ["step-00000002.pt", "step-00000004.pt"]
    for i in heard:
        assert tracker.calls[i - 1] == ("flush",)
        assert ("log_metrics", int(tracker.calls[i][1][5:13]), "val") in tracker.calls[:i]
