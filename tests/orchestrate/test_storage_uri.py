"""Issue #13: a sweep whose ``storage`` is an S3 URI, on a real S3-protocol server (moto, 127.0.0.1, HTTP).

The tiny sweep (one trial, 4 steps, a checkpoint every 2) runs in its own process with the test credentials in
its environment (a local Ray it starts: its workers inherit them). Its trial SIGKILLs itself after the first
checkpoint, having deleted its local ``out_dir``: the retry must resume at step 2 from the Tune checkpoint in the
bucket. The same command again restores the experiment from the bucket through Tune and re-runs nothing; then
``--fresh``'s deletion removes the experiment from the bucket. Nothing of Tune's is written to local disk.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.orchestrate.conftest import read_summary_csv, write_tiny_sweep
from tests.orchestrate.s3_server import S3_TEST_ENV, s3_server

pytestmark = [pytest.mark.ray, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[2]
PREFIX = "sweeps/s3"
#: Run the sweep with the fault injection of orchestrate.sweep.run_sweep (not on the command line).
KILL_AND_WIPE = """
import sys
from orchestrate.sweep import prepare, run_sweep
spec, resolved = prepare(sys.argv[1])
outcome = run_sweep(spec, resolved, kill_after_checkpoint=[resolved[0].plan.trial_id], wipe_out_dir_on_kill=True,
                    num_cpus=1, progress_interval_s=60)
sys.exit(0 if outcome.ok else 1)
"""


def _env(home: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("RAY_AIR_NEW_OUTPUT", "RAY_ADDRESS")}
    return {**env, **S3_TEST_ENV, "PYTHONPATH": str(ROOT), "RAY_ACCEL_ENV_VAR_OVERRIDE_ON_ZERO": "0",
            "HOME": str(home)}


def _run(args: list[str], home: Path) -> subprocess.CompletedProcess:
    result = subprocess.run([sys.executable, *args], cwd=ROOT, env=_env(home), capture_output=True, text=True,
                            timeout=900)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return result


def _reports(s3, trial_id: str) -> list[dict]:
    body = s3.client().get_object(Bucket=s3.bucket, Key=f"{PREFIX}/tune/{trial_id}/result.json")["Body"].read()
    return [json.loads(line) for line in body.decode().splitlines() if line.strip()]


def test_a_sweep_on_s3_resumes_from_the_bucket_restores_through_tune_and_fresh_empties_it(tmp_path):
    from mlflow.tracking import MlflowClient

    from orchestrate.runs import TAG_ROLE
    from orchestrate.spec import expand_trials, load_sweep
    from orchestrate.sweep import _fresh_start

    home = tmp_path / "home"
    home.mkdir()
    (home / ".ray").mkdir()
    token = Path.home() / ".ray" / "auth_token"
    if token.is_file():
        (home / ".ray" / "auth_token").write_text(token.read_text())
    with s3_server() as s3:
        path = write_tiny_sweep(tmp_path / "sweep", name="s3", grid={"loss.sigma": [1.2]}, storage=s3.uri(PREFIX))
        spec = load_sweep(path)
        trial = expand_trials(spec)[0]

        _run(["-c", KILL_AND_WIPE, str(path)], home)
        assert (spec.workdir / "faults" / trial.trial_id).is_file()  # it really was SIGKILLed once
        reports = _reports(s3, trial.trial_id)
        steps = [(int(r["step"]), int(r["start_step"])) for r in reports]
        assert steps[-1] == (4, 2), steps  # the retry resumed at step 2 from the bucket's checkpoint, not at 0
        # (2, 0), the first attempt's report, comes first; Tune's result.json has been seen without it once, in
        # test_sweep_ray.py's folder-storage twin of this test on a loaded machine: tolerated, nothing else is.
        assert steps in ([(2, 0), (4, 2)], [(4, 2)]), steps
        assert len({r["pid"] for r in reports}) == len(reports)
        logged = [json.loads(line) for line in (trial.out_dir / "metrics.jsonl").read_text().splitlines()]
        assert min(int(r["step"]) for r in logged if "step" in r) > 2  # the local out_dir really was wiped
        keys = s3.keys(f"{PREFIX}/tune/")
        checkpoints = [k for k in keys if f"/{trial.trial_id}/checkpoint_" in k and k.endswith(".pt")]
        assert any(k.endswith("step-00000004.pt") for k in checkpoints), keys
        assert any(k.endswith("/best.pt") for k in checkpoints), keys
        assert any(k.endswith("/tune/tuner.pkl") for k in keys), keys
        assert not (spec.workdir / "tune").exists()  # Tune's experiment is in the bucket only

        row = read_summary_csv(spec.report_dir / "summary.csv")[0]
        local_best = spec.trials_dir / trial.trial_id / "final" / "best.pt"
        assert row["checkpoint"] == str(local_best) and local_best.is_file() and local_best.stat().st_size > 0
        client = MlflowClient(spec.mlflow.tracking_uri)
        experiment = client.get_experiment_by_name(spec.mlflow.experiment)
        runs = client.search_runs([experiment.experiment_id])
        child = next(r for r in runs if r.data.tags.get(TAG_ROLE) == "trial")
        assert child.info.status == "FINISHED"
        assert [a.path for a in client.list_artifacts(child.info.run_id, "checkpoints/best")] == \
            ["checkpoints/best/best.pt"]

        again = _run(["-m", "orchestrate.sweep", str(path), "--num-cpus", "1"], home)
        assert "1 trial finished earlier, kept" in again.stdout, again.stdout
        assert _reports(s3, trial.trial_id) == reports  # restored through Tune from the bucket: nothing re-ran
        assert len(client.search_runs([experiment.experiment_id])) == 2  # one parent, one child: no duplicates

        _fresh_start(spec)  # what --fresh does first
        assert not [k for k in s3.keys(f"{PREFIX}/") if k.startswith(f"{PREFIX}/tune")]
        assert not spec.workdir.exists()
