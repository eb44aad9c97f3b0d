"""The trainer with MLflow: a run in a temporary SQLite store; an unreachable server never stops training."""

from __future__ import annotations

import pytest

from acfnet import tracking
from acfnet.config import TrackingConfig, TrainConfig
from acfnet.engine.hooks import TrackingHook
from acfnet.engine.runtime import seed_everything
from acfnet.engine.trainer import Trainer
from acfnet.tracking import Tracker

from .fakes import FakeExperiment, FakeLoss, FakeStereoDataset, FakeStereoModel


def _client(uri):
    from mlflow.tracking import MlflowClient

    return MlflowClient(tracking_uri=uri)


@pytest.fixture
def store(tmp_path):
    return f"sqlite:///{tmp_path / 'mlflow.db'}"


def _fake_trainer(tmp_path, tracking):
    cfg = FakeExperiment(
        train=TrainConfig(max_steps=4, batch_size=2, checkpoint_every=0, log_every=1, device="cpu", progress=False),
        tracking=tracking,
    )
    seed_everything(0)
    tracker = Tracker(tracking, out_dir=tmp_path, run_name="fake", flush_timeout_s=20)
    return tracker, Trainer(
        cfg,
        model=FakeStereoModel(),
        loss_fn=FakeLoss(),
        train_dataset=FakeStereoDataset(8),
        out_dir=tmp_path,
        evaluate_fn=lambda model, step, out, final: {"epe": 1.0 / step},
        hooks=[TrackingHook(tracker)],
    )


def test_training_run_is_recorded(tmp_path, store):
    tracker, trainer = _fake_trainer(tmp_path, TrackingConfig(tracking_uri=store, experiment="train"))
    result = trainer.run()
    run = _client(store).get_run(tracker.run_id)
    assert run.info.status == "FINISHED"
    assert run.data.params["train.max_steps"] == "4" and run.data.params["name"] == "fake"
    assert run.data.metrics["val/epe"] == 0.25
    history = _client(store).get_metric_history(run.info.run_id, "train/total")
    assert [m.step for m in history] == [1, 2, 3, 4]
    assert [m.value for m in history] == [h["total"] for h in result.history]
    artifacts = {a.path for a in _client(store).list_artifacts(run.info.run_id)}
    assert {"config.yaml", "metrics.jsonl", "checkpoints"} <= artifacts


def test_broken_tracking_uri_warns_and_training_goes_on(tmp_path, monkeypatch):
    monkeypatch.setattr(tracking, "SERVER_WAIT_S", 0.0)  # give up on the closed port at once
    tracker, trainer = _fake_trainer(tmp_path, TrackingConfig(tracking_uri="http://127.0.0.1:9"))
    with pytest.warns(RuntimeWarning, match="MLflow tracking disabled"):
        result = trainer.run()
    assert result.steps == 4 and result.last_checkpoint.is_file() and tracker.failed
