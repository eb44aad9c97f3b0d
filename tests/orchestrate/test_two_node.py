"""A two-node Ray cluster on this machine loses a node mid-trial; the sweep finishes on the other one.

Both nodes listen on 127.0.0.1 only, each with its own temp dir (Ray's sockets, logs, session). The trial asks
for the custom resource ``node2`` (``resources.custom`` in the sweep file). Both nodes offer one, as every node
of a real cluster would, so the trial can run anywhere and, after a node dies, on what is left; to make its
*first* placement land on node 2 deterministically, the head's ``node2`` is held by a placeholder actor (pinned
to the head by a helper driver) until node 2's raylet is SIGKILLed, after the trial's first checkpoints. Ray then
declares node 2 dead (health checks every 0.5 s here), Tune retries the trial, the freed slot on the head takes it,
and the trial resumes from the last checkpoint Tune persisted under ``storage``: its first report after the
restart says ``start_step > 0``. MLflow ends with exactly one FINISHED child.

Every process started here (the two ``ray start --block`` process groups with everything below them, the
placeholder driver, the sweep) is stopped in ``finally``, whatever happened; ``ray stop`` is never used (it would
stop every Ray of this machine). The time lost to the node death is printed (docs/performance.md).
"""

from __future__ import annotations

import contextlib
import ipaddress
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from orchestrate.runs import TAG_ROLE
from orchestrate.sweep import prepare
from tests.orchestrate.conftest import RAY_START_LOOPBACK, tune_reports, write_tiny_sweep
from tests.orchestrate.test_ray_loopback import alive, is_loopback, listening_sockets, process_tree

pytestmark = [pytest.mark.ray, pytest.mark.slow,
              pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads Linux's /proc")]

REPO_ROOT = Path(__file__).resolve().parents[2]
STEPS, EVERY = 16, 4  # the trial: 16 steps, an evaluation and a checkpoint every 4
#: GCS health checks of the nodes (Ray's defaults take ~30 s to declare a node dead).
HEALTH_CHECKS = {"RAY_health_check_initial_delay_ms": "500", "RAY_health_check_period_ms": "500",
                 "RAY_health_check_timeout_ms": "500", "RAY_health_check_failure_threshold": "3"}

PLACEHOLDER = """
import sys, time, ray
from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy
ray.init(address=sys.argv[1], log_to_driver=False)
deadline = time.time() + 120
while len([n for n in ray.nodes() if n["Alive"]]) < 2:
    assert time.time() < deadline, "node 2 did not join"
    time.sleep(0.2)
head = next(n["NodeID"] for n in ray.nodes() if n["Alive"] and "node:__internal_head__" in n["Resources"])

@ray.remote(num_cpus=0, resources={"node2": 1})
class Hold:
    def where(self):
        return ray.get_runtime_context().get_node_id()

hold = Hold.options(scheduling_strategy=NodeAffinitySchedulingStrategy(head, soft=False)).remote()
assert ray.get(hold.where.remote(), timeout=60) == head
print("HOLDING", flush=True)
sys.stdin.read()
"""


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _ports(*names: str) -> list[str]:
    return [arg for name in names for arg in (f"--{name}", str(_free_port()))]


def _start(args: list[str], env: dict[str, str], log: Path) -> subprocess.Popen:
    with log.open("w") as out:
        return subprocess.Popen(args, stdout=out, stderr=subprocess.STDOUT, env=env, start_new_session=True)


def _comm(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/comm").read_text().strip()
    except OSError:
        return ""


class Processes:
    """What the test started: process groups and every process seen below them, all killed at the end."""

    def __init__(self) -> None:
        self.groups: list[subprocess.Popen] = []
        self.seen: set[int] = set()

    def add(self, proc: subprocess.Popen) -> subprocess.Popen:
        self.groups.append(proc)
        return proc

    def note(self) -> None:
        for proc in self.groups:
            self.seen.update(process_tree(proc.pid))

    def stop(self) -> list[int]:
        """SIGTERM each group, then SIGKILL what is left; returns the pids still alive after that (none)."""
        self.note()
        for proc in reversed(self.groups):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGTERM)
        deadline = time.time() + 30
        while time.time() < deadline and any(alive(p) for p in self.seen):
            time.sleep(0.2)
        for proc in self.groups:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
        for pid in self.seen:
            if alive(pid):
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
        for proc in self.groups:
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=10)
        time.sleep(0.5)
        return [pid for pid in self.seen if alive(pid)]


def _note_checkpoints(trial_dir: Path, seen: dict[str, float]) -> None:
    """When each of the trial's Tune checkpoints was persisted (its folder's mtime: written in ``tune.report``)."""
    for folder in trial_dir.glob("checkpoint_*"):
        if folder.name not in seen:
            with contextlib.suppress(OSError):
                seen[folder.name] = folder.stat().st_mtime


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def test_a_sweep_survives_losing_the_node_its_trial_runs_on(tmp_path):
    port = _free_port()
    head_tmp, node_tmp = Path(f"/tmp/acf2n-{port}-head"), Path(f"/tmp/acf2n-{port}-node2")
    nodes_env = {**os.environ, "PYTHONPATH": str(REPO_ROOT), **HEALTH_CHECKS}
    nodes_env.pop("RAY_ADDRESS", None)
    nodes_env.pop("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", None)  # "0" makes `ray start --address` refuse to join
    env = {**nodes_env, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}  # drivers: 127.0.0.1 stays 127.0.0.1
    address = f"127.0.0.1:{port}"
    common = ["--node-ip-address", "127.0.0.1", "--num-cpus", "1", "--num-gpus", "0",
              "--resources", json.dumps({"node2": 1}), "--block"]
    path = write_tiny_sweep(tmp_path, name="twonode", grid={"loss.sigma": [1.2]}, retries=2,
                            resources={"cpu": 1, "custom": {"node2": 1}},
                            overrides={"train.max_steps": STEPS, "train.eval_every": EVERY,
                                       "train.checkpoint_every": EVERY})
    spec, resolved = prepare(path)
    trial_id = resolved[0].plan.trial_id
    trial_dir = spec.storage / "tune" / trial_id
    procs = Processes()
    try:
        ports = ("dashboard-agent-listen-port", "dashboard-agent-grpc-port", "runtime-env-agent-port",
                 "metrics-export-port")  # each node its own (the agent's listen port is fixed by default)
        ray_start = [sys.executable, "-c", RAY_START_LOOPBACK, "start"]
        head = procs.add(_start([*ray_start, "--head", "--port", str(port), "--include-dashboard=false",
                                 f"--temp-dir={head_tmp}", *_ports(*ports), *common], nodes_env, tmp_path / "head.log"))
        node2 = procs.add(_start([*ray_start, "--address", address, f"--temp-dir={node_tmp}", *_ports(*ports), *common],
                                 nodes_env, tmp_path / "node2.log"))
        with (tmp_path / "holder.log").open("w") as out:
            holder = procs.add(subprocess.Popen([sys.executable, "-c", PLACEHOLDER, address], stdin=subprocess.PIPE,
                                                stdout=out, stderr=subprocess.STDOUT, env=env, start_new_session=True))
        deadline = time.time() + 180
        while "HOLDING" not in (tmp_path / "holder.log").read_text():
            assert holder.poll() is None and time.time() < deadline, "\n".join(
                (tmp_path / name).read_text()[-2000:] for name in ("holder.log", "head.log", "node2.log"))
            time.sleep(0.2)

        with (tmp_path / "sweep.log").open("w") as out:
            sweep = procs.add(subprocess.Popen(
                [sys.executable, "-m", "orchestrate.sweep", str(path), "--address", address,
                 "--progress-interval", "60"], stdout=out, stderr=subprocess.STDOUT, env=env, cwd=REPO_ROOT,
                start_new_session=True))
        persisted: dict[str, float] = {}
        deadline = time.time() + 300
        # Kill once the second checkpoint is in storage: its report() returned only after Tune's driver took the
        # first report, so Tune knows at least the first checkpoint (a checkpoint persisted but not yet taken by
        # the driver when its process dies is not in Tune's record, and the retry starts from the one before).
        while "checkpoint_000001" not in persisted:
            assert sweep.poll() is None and time.time() < deadline, (tmp_path / "sweep.log").read_text()[-3000:]
            _note_checkpoints(trial_dir, persisted)
            time.sleep(0.05)
        node2_pids = set(process_tree(node2.pid))
        procs.note()
        assert any("ImplicitFunc" in _cmdline(pid) for pid in node2_pids), "the trial is not running on node 2"
        exposed = [row for proc in (head, node2) for row in listening_sockets(proc.pid)
                   if not is_loopback(ipaddress.ip_address(row["address"]))]
        assert not exposed, f"the cluster listens beyond 127.0.0.1: {exposed}"
        raylets = [pid for pid in node2_pids if _comm(pid) == "raylet"]
        assert len(raylets) == 1, raylets
        os.kill(raylets[0], signal.SIGKILL)
        killed_at = time.time()
        for pid in node2_pids - {raylets[0]}:  # the node is gone: its worker cannot finish the trial meanwhile
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        holder.stdin.close()  # the placeholder's driver exits: the head's node2 slot is free for the retry

        while sweep.poll() is None:
            assert time.time() < deadline + 300, (tmp_path / "sweep.log").read_text()[-3000:]
            _note_checkpoints(trial_dir, persisted)
            time.sleep(0.05)
        log = (tmp_path / "sweep.log").read_text()
        assert sweep.returncode == 0, log[-4000:]
        _note_checkpoints(trial_dir, persisted)

        reports = tune_reports(spec, trial_id)
        attempt1 = [r for r in reports if r["pid"] in node2_pids]
        attempt2 = [r for r in reports if r["pid"] not in node2_pids]
        assert attempt1 and attempt2 and reports == attempt1 + attempt2, reports
        resumed_from = attempt2[0]["start_step"]
        assert resumed_from > 0  # not from step 0: from the last checkpoint Tune had
        assert resumed_from == attempt1[-1]["step"] and {r["start_step"] for r in attempt2} == {resumed_from}
        assert [r["step"] for r in attempt2] == list(range(resumed_from + EVERY, STEPS + 1, EVERY))
        assert not any(alive(p) for p in node2_pids), "node 2 was not gone"

        from mlflow.tracking import MlflowClient

        client = MlflowClient(tracking_uri=spec.mlflow.tracking_uri)
        experiment = client.get_experiment_by_name(spec.mlflow.experiment)
        runs = client.search_runs([experiment.experiment_id], max_results=100)
        children = [r for r in runs if r.data.tags.get(TAG_ROLE) == "trial"]
        parents = [r for r in runs if r.data.tags.get(TAG_ROLE) == "parent"]
        assert [c.info.status for c in children] == ["FINISHED"]
        assert [p.info.status for p in parents] == ["FINISHED"]

        # Time lost to the node death: the second attempt persisted its first checkpoint this much later than the
        # first attempt, going on at the same pace, would have. It splits into the work redone (kill - last
        # checkpoint) and the restart (node declared dead, trial rescheduled, process, model and data built,
        # checkpoint loaded). Times are the checkpoint folders' mtimes (written in tune.report, same clock).
        at = {r["step"]: persisted[r["checkpoint_dir_name"]] for r in reports if r["checkpoint_dir_name"] in persisted}
        steps2 = [r["step"] for r in attempt2]
        pace = (at[steps2[1]] - at[steps2[0]]) / (steps2[1] - steps2[0]) if len(steps2) > 1 else float("nan")
        t_ckpt, t2 = at[resumed_from], at[steps2[0]]
        lost = t2 - (t_ckpt + (steps2[0] - resumed_from) * pace)
        redone, restart = killed_at - t_ckpt, t2 - (steps2[0] - resumed_from) * pace - killed_at
        interval = pace * EVERY
        print(f"\n[two-node] checkpoint interval {interval:.2f} s ({EVERY} steps at {pace:.3f} s/step); killed "
              f"{redone:.2f} s after the checkpoint of step {resumed_from}; time lost {lost:.2f} s = redone "
              f"{redone:.2f} s + restart {restart:.2f} s; the second attempt ran "
              f"{attempt2[0]['time_since_restore']:.2f} s to its first report")
        assert redone <= interval + 0.5  # at most one checkpoint interval of work is redone
    finally:
        left = procs.stop()
        for folder in (head_tmp, node_tmp):
            shutil.rmtree(folder, ignore_errors=True)
    assert not left, f"processes left running: {left}"
