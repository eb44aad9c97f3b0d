"""End-to-end sweeps on Ray with the real acfnet trainer (tiny model, synthetic data, CPU).

Ray is started once per session (``ray_session``: 2 CPUs, 1 declared GPU). Each sweep writes into tmp_path.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from orchestrate.runs import TAG_PARENT, TAG_ROLE, TAG_TRIAL
from orchestrate.sweep import prepare, run_sweep
from orchestrate.trial import INTERVALS_FILE
from tests.orchestrate.conftest import RAY_START_LOOPBACK, read_summary_csv, tune_reports, write_tiny_sweep

pytestmark = [pytest.mark.ray, pytest.mark.slow]


def mlflow_runs(spec):
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=spec.mlflow.tracking_uri)
    experiment = client.get_experiment_by_name(spec.mlflow.experiment)
    runs = client.search_runs([experiment.experiment_id], max_results=1000)
    parents = [r for r in runs if r.data.tags.get(TAG_ROLE) == "parent"]
    children = [r for r in runs if r.data.tags.get(TAG_ROLE) == "trial"]
    return parents, children


def test_smoke_sweep_four_trials_tracked_and_summarised(ray_session, tmp_path):
    path = write_tiny_sweep(tmp_path, seeds=[0, 1])
    spec, resolved = prepare(path, smoke=True)
    assert len(resolved) == 4
    outcome = run_sweep(spec, resolved, progress_interval_s=60)
    assert outcome.ok, [(r.trial_id, r.status, r.error) for r in outcome.rows]

    parents, children = mlflow_runs(spec)
    assert len(parents) == 1 and parents[0].info.status == "FINISHED"
    assert len(children) == 4
    assert {c.data.tags[TAG_PARENT] for c in children} == {parents[0].info.run_id}
    assert {c.info.status for c in children} == {"FINISHED"}
    by_trial = {c.data.tags[TAG_TRIAL]: c for c in children}
    assert set(by_trial) == {r.plan.trial_id for r in resolved}
    for item in resolved:
        child = by_trial[item.plan.trial_id]
        assert child.data.params["loss.sigma"] == item.flat["loss.sigma"]
        assert child.data.params["train.seed"] == str(item.plan.seed)
        assert child.data.tags["acfnet.config.out_dir"] == str(item.plan.out_dir)
        assert not [k for k in child.data.params if k == "out_dir" or k.startswith("tracking.")]
        assert "val/epe" in child.data.metrics

    md, csv_path = outcome.files["summary"]
    assert md.is_file() and csv_path.is_file()
    table = read_summary_csv(csv_path)
    assert len(table) == 4
    for line in table:
        child = by_trial[line["trial_id"]]
        assert float(line["val/epe"]) == pytest.approx(child.data.metrics["val/epe"], rel=1e-9)
        assert line["mlflow_run_id"] == child.info.run_id
        checkpoint = Path(line["checkpoint"])  # the best checkpoint, in the trial's last Tune checkpoint
        assert checkpoint.is_file() and checkpoint.name == "best.pt"
        assert checkpoint.parent.parent == spec.storage / "tune" / line["trial_id"]
    assert all(p.is_file() for p in outcome.files["plots"])
    from mlflow.tracking import MlflowClient

    artifacts = MlflowClient(spec.mlflow.tracking_uri).list_artifacts(parents[0].info.run_id, "report")
    assert {Path(a.path).name for a in artifacts} >= {"summary.md", "summary.csv", "learning_curves.png"}


def test_trial_in_a_reused_process_trains_exactly_as_in_a_fresh_one(ray_session, tmp_path):
    """With 2 CPUs a trial each, two trials run one after the other in ONE process (Tune reuses the actor, so the
    second skips a new process's start-up). The second trains as it does alone in a fresh process: the same
    validation EPE at every evaluation, to the bit. Nothing of the first trial (seeds, threads, torch flags,
    module state) leaks into it."""
    path = write_tiny_sweep(tmp_path / "both", name="reuse", resources={"cpu": 2})
    spec, resolved = prepare(path)
    assert run_sweep(spec, resolved, progress_interval_s=60).ok
    spans = {}
    for item in resolved:
        record = json.loads((item.plan.out_dir / INTERVALS_FILE).read_text().splitlines()[0])
        spans[item.plan.trial_id] = (record["start"], record["pid"], item.plan.point)
    (_, first_pid, _), (_, second_pid, point) = sorted(spans.values(), key=lambda span: span[0])
    assert first_pid == second_pid  # the second trial really ran in the first one's process
    second = next(t for t, span in spans.items() if span[2] == point)

    alone_path = write_tiny_sweep(tmp_path / "alone", name="alone", resources={"cpu": 2},
                                  grid={key: [value] for key, value in point.items()})
    alone_spec, alone_resolved = prepare(alone_path)
    assert run_sweep(alone_spec, alone_resolved, progress_interval_s=60).ok
    fresh = tune_reports(alone_spec, alone_resolved[0].plan.trial_id)
    reused = tune_reports(spec, second)
    assert fresh[0]["pid"] != second_pid
    assert [(r["step"], r["val/epe"]) for r in reused] == [(r["step"], r["val/epe"]) for r in fresh]
    assert len(fresh) >= 2


def test_killed_trial_is_retried_from_its_checkpoint_in_storage(ray_session, tmp_path):
    """The trial SIGKILLs itself after its first checkpoint, having deleted its out_dir (as if its node and disk
    were gone): Ray retries it, and it resumes from step 2 all the same: from the Tune checkpoint in storage."""
    path = write_tiny_sweep(tmp_path, name="fault", grid={"loss.sigma": [1.2]})
    spec, resolved = prepare(path)
    victim = resolved[0].plan
    outcome = run_sweep(spec, resolved, kill_after_checkpoint=[victim.trial_id], wipe_out_dir_on_kill=True,
                        progress_interval_s=60)
    assert outcome.ok, [(r.trial_id, r.status, r.error) for r in outcome.rows]
    assert (spec.storage / "faults" / victim.trial_id).is_file()  # it really was SIGKILLed once
    reports = tune_reports(spec, victim.trial_id)
    assert [(r["step"], r["start_step"]) for r in reports] == [(2, 0), (4, 2)]  # the retry began at step 2
    assert reports[0]["pid"] != reports[1]["pid"]
    # Its out_dir really was deleted: the log the retry wrote starts after the checkpoint.
    logged = [json.loads(line) for line in (victim.out_dir / "metrics.jsonl").read_text().splitlines()]
    assert min(int(r["step"]) for r in logged if "step" in r) > 2
    assert outcome.rows[0].curve == [(2, reports[0]["val/epe"]), (4, reports[1]["val/epe"])]
    parents, children = mlflow_runs(spec)
    assert len(parents) == 1 and len(children) == 1 and children[0].info.status == "FINISHED"
    from mlflow.tracking import MlflowClient

    history = MlflowClient(spec.mlflow.tracking_uri).get_metric_history(children[0].info.run_id, "val/epe")
    assert sorted(m.step for m in history) == [2, 4]  # flushed before the kill; not evaluated twice


def test_interrupted_sweep_resumes_without_rerunning_or_duplicating(ray_session, tmp_path, monkeypatch):
    path = write_tiny_sweep(tmp_path, name="resume", grid={"loss.sigma": [0.8, 1.2, 2.0]})
    spec, resolved = prepare(path)
    from orchestrate.tune_glue import ProgressTable

    complete = ProgressTable.on_trial_complete
    sent = []

    def interrupt_after_first_finished(self, *args, **kwargs) -> None:
        """Ctrl+C as soon as Tune has recorded the first trial as finished (a reused trial process starts the
        next trial at once, so no fixed delay after a trial's end would reliably find the others running)."""
        complete(self, *args, **kwargs)
        if not sent:
            sent.append(True)
            os.kill(os.getpid(), signal.SIGINT)  # what Ctrl+C does to the driver

    monkeypatch.setattr(ProgressTable, "on_trial_complete", interrupt_after_first_finished)
    first = run_sweep(spec, resolved, progress_interval_s=60)
    monkeypatch.setattr(ProgressTable, "on_trial_complete", complete)
    assert sent
    assert first.interrupted
    finished = {r.trial_id for r in first.rows if r.status == "finished"}
    assert 1 <= len(finished) < 3
    _, children = mlflow_runs(spec)
    status = {c.data.tags[TAG_TRIAL]: c.info.status for c in children}
    assert "RUNNING" not in status.values()
    assert all(status[t] == "FINISHED" for t in finished)
    assert all(status[r.trial_id] == "KILLED" for r in first.rows if r.trial_id not in finished)
    reported = {t: tune_reports(spec, t) for t in finished}

    spec, resolved = prepare(path)
    second = run_sweep(spec, resolved, progress_interval_s=60)
    assert second.ok
    for trial_id, reports in reported.items():  # not re-run: Tune's record of them is untouched
        assert tune_reports(spec, trial_id) == reports
    parents, children = mlflow_runs(spec)
    assert len(parents) == 1 and parents[0].info.status == "FINISHED"
    assert sorted(c.data.tags[TAG_TRIAL] for c in children) == sorted(r.plan.trial_id for r in resolved)
    assert {c.info.status for c in children} == {"FINISHED"}


def test_fractional_gpu_packs_two_trials_per_gpu(ray_session, tmp_path):
    path = write_tiny_sweep(tmp_path, name="gpu", resources={"cpu": 1, "gpu": 0.5},
                            overrides={"train.device": "cpu"})
    spec, resolved = prepare(path)
    assert ray_session.cluster_resources().get("GPU") == 1
    outcome = run_sweep(spec, resolved, progress_interval_s=60)
    assert outcome.ok, [(r.trial_id, r.status, r.error) for r in outcome.rows]
    intervals = []
    for item in resolved:
        lines = (item.plan.out_dir / "orchestrate_intervals.jsonl").read_text().splitlines()
        record = json.loads(lines[-1])
        intervals.append((record["start"], record["end"]))
        assert record["cuda_visible_devices"] == "0"  # Ray gave both trials the one (fake) GPU
    (a0, a1), (b0, b1) = intervals
    assert max(a0, b0) < min(a1, b1), f"trials did not overlap: {intervals}"


def test_ddp_trial_with_two_gloo_workers_reports_once(ray_session, tmp_path):
    path = write_tiny_sweep(tmp_path, name="ddp", grid={"loss.sigma": [1.2]}, resources={"cpu": 1, "workers": 2})
    spec, resolved = prepare(path)
    outcome = run_sweep(spec, resolved, progress_interval_s=60)
    assert outcome.ok, [(r.trial_id, r.status, r.error) for r in outcome.rows]
    import torch

    last = sorted(Path(outcome.rows[0].checkpoint).parent.glob("step-*.pt"))[-1]  # in Tune's storage
    ckpt = torch.load(last, weights_only=True, map_location="cpu")
    assert ckpt["world_size"] == 2 and ckpt["step"] == 4  # rank 0's final checkpoint
    # one set of metrics per evaluation (rank 0), not one per worker
    assert len(list((spec.storage / "tune").rglob("result.json"))) == 1
    assert [r["step"] for r in tune_reports(spec, resolved[0].plan.trial_id)] == [2, 4]
    _, children = mlflow_runs(spec)
    assert len(children) == 1 and children[0].data.tags.get("acfnet.world_size") == "2"


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_joins_an_existing_cluster(tmp_path):
    port = _free_port()
    temp_dir = Path("/tmp") / f"ray-orch-{port}"
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    env.pop("RAY_ADDRESS", None)
    env.pop("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", None)
    head = subprocess.Popen(  # a head node listening on 127.0.0.1 only (RAY_START_LOOPBACK)
        [sys.executable, "-c", RAY_START_LOOPBACK, "start", "--head", "--node-ip-address", "127.0.0.1", "--port",
         str(port), "--num-cpus", "1", "--include-dashboard=false", f"--temp-dir={temp_dir}", "--block"],
        stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT, start_new_session=True, env=env,
    )
    env["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"  # the driver keeps 127.0.0.1 as the address it joins
    try:
        path = write_tiny_sweep(tmp_path, name="cluster", grid={"loss.sigma": [1.2]})
        deadline = time.time() + 120
        proc = None
        while time.time() < deadline:
            proc = subprocess.run([sys.executable, "-m", "orchestrate.sweep", str(path), "--address",
                                   f"127.0.0.1:{port}", "--progress-interval", "60"],
                                  capture_output=True, text=True, timeout=400, env=env)
            if proc.returncode == 0 or "Could not" not in proc.stderr + proc.stdout:
                break
            time.sleep(2)  # the head node was not up yet
        assert proc is not None and proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
        spec, resolved = prepare(path)
        assert [r["step"] for r in tune_reports(spec, resolved[0].plan.trial_id)] == [2, 4]
        assert f"joined the Ray cluster at 127.0.0.1:{port}: 1 node(s), 1 CPU" in proc.stdout
    finally:
        # stop the cluster we started: its process group only (never `ray stop`, which would stop every Ray)
        try:
            os.killpg(head.pid, signal.SIGTERM)
            head.wait(timeout=60)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            try:
                os.killpg(head.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


@pytest.mark.timeout(300)
def test_ddp_trial_whose_process_is_killed_is_retried_from_its_checkpoint(ray_session, tmp_path):
    """The Tune trial's process of a 2-worker trial SIGKILLs itself after relaying its first checkpoint. Its Ray
    Train workers die with it, but their placement group (both CPUs) would stay reserved and the retry wait
    forever (orchestrate.placement_groups): the retry frees it and resumes from step 2."""
    path = write_tiny_sweep(tmp_path, name="ddp_kill", grid={"loss.sigma": [1.2]},
                            resources={"cpu": 1, "workers": 2})
    spec, resolved = prepare(path)
    victim = resolved[0].plan
    outcome = run_sweep(spec, resolved, kill_after_checkpoint=[victim.trial_id], progress_interval_s=60)
    assert outcome.ok, [(r.trial_id, r.status, r.error) for r in outcome.rows]
    assert (spec.storage / "faults" / victim.trial_id).is_file()  # it really was SIGKILLed once
    reports = tune_reports(spec, victim.trial_id)  # every report kept (orchestrate.tune_glue's JSON logger)
    assert [(r["step"], r["start_step"]) for r in reports] == [(2, 0), (4, 2)]  # the retry began at step 2
    assert reports[0]["pid"] != reports[1]["pid"]
    assert outcome.rows[0].curve == [(2, reports[0]["val/epe"]), (4, reports[1]["val/epe"])]
    _, children = mlflow_runs(spec)
    assert len(children) == 1 and children[0].info.status == "FINISHED"
    assert children[0].data.tags.get("acfnet.world_size") == "2"
    from mlflow.tracking import MlflowClient

    history = MlflowClient(spec.mlflow.tracking_uri).get_metric_history(children[0].info.run_id, "val/epe")
    assert sorted(m.step for m in history) == [2, 4]  # step 2 evaluated once: not trained again


def test_ddp_first_steps_match_one_worker_with_the_same_global_batch(ray_session, tmp_path):
    """2 gloo workers × batch 1 == 1 process × batch 2 when batch statistics are frozen (BN in eval mode).

    Needs a trainer switch that keeps BatchNorm in eval mode during training (``train.freeze_bn``); without it
    per-rank batch statistics differ from the global batch's and no equality can hold.

    lr 1e-4, not the paper's 1e-3: RMSprop's first steps are ``lr · g / (sqrt(0.01 g²) + 1e-8)`` ≈ ``10 lr ·
    sign(g)``, so for the few weights whose gradient is ~1e-7 (cancellation; the largest is ~70) the fp32
    round-off between a batch-2 and two batch-1 backward passes (2 % of such a gradient, measured; the step-1
    gradients agree to 1e-6 of their scale) becomes ``~0.04 lr`` in the weight: 4e-5 at lr 1e-3. The
    difference scales with lr; at 1e-4 it is 4e-6 while every weight still moves by ~1e-3 (checked below), so
    a sharding, averaging or BatchNorm error (differences of the order of the step) cannot pass.
    """
    from acfnet.config import TrainConfig, load_config
    from acfnet.engine import train

    if "freeze_bn" not in {f.name for f in __import__("dataclasses").fields(TrainConfig)}:
        pytest.skip("acfnet's TrainConfig has no freeze_bn switch yet (BN in eval mode during training)")
    import torch

    fixed = {"train.freeze_bn": True, "train.max_steps": 2, "train.eval_every": 0, "train.checkpoint_every": 2,
             "train.lr": 1e-4}
    path = write_tiny_sweep(tmp_path / "ddp", name="ddp_eq", grid={"loss.sigma": [1.2]},
                            resources={"cpu": 1, "workers": 2}, overrides=fixed)
    spec, resolved = prepare(path)
    outcome = run_sweep(spec, resolved, progress_interval_s=60)
    assert outcome.ok
    ddp_ckpt = sorted(Path(outcome.rows[0].checkpoint).parent.glob("step-*.pt"))[-1]

    single = load_config(spec.base, [*resolved[0].override_strings(), "train.batch_size=2", "tracking.enabled=false",
                                     f"out_dir={tmp_path / 'single'}"])
    result = train(single, tmp_path / "single", resume=False)
    a = torch.load(ddp_ckpt, weights_only=True, map_location="cpu")["model"]
    b = torch.load(result.last_checkpoint, weights_only=True, map_location="cpu")["model"]
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=1e-4, atol=1e-5, msg=key)

    from acfnet.engine.runtime import seed_everything
    from acfnet.models.stereo import build_model

    seed_everything(single.train.seed)  # the initial weights, as train() builds them
    initial = build_model(single.model, s=single.loss.s, eps=single.loss.eps).state_dict()
    weights = [k for k, v in initial.items() if k.endswith("weight") and v.dim() > 1]
    moved = [k for k in weights if float((b[k] - initial[k]).abs().max()) > 1e-4]
    assert len(moved) == len(weights), sorted(set(weights) - set(moved))[:5]  # the comparison is not vacuous
    running = [k for k in initial if k.endswith("running_mean")]
    assert running and all(torch.equal(a[k], initial[k]) and torch.equal(b[k], initial[k]) for k in running)
