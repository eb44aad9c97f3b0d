"""A local sweep's Ray listens on 127.0.0.1 only: no socket of the Ray session's processes on another address.

The sockets are read from Linux's ``/proc``: ``/proc/net/{tcp,tcp6,udp,udp6}`` (listening TCP sockets, bound
UDP sockets) joined with the socket inodes that ``/proc/<pid>/fd`` of each process of the session holds. The
session's processes are the driver and all its descendants (GCS, raylet, agents, workers).
"""

from __future__ import annotations

import ipaddress
import json
import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.skipif(not Path("/proc/net/tcp").is_file(), reason="reads Linux's /proc")

TCP_LISTEN = "0A"
UDP_UNCONNECTED = "07"
REPO_ROOT = Path(__file__).resolve().parents[2]


def _decode_address(hex_address: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address:
    """An address of /proc/net/{tcp,udp}{,6}: 32-bit words in host (little-endian) order, as hex."""
    raw = bytes.fromhex(hex_address)
    words = b"".join(raw[i : i + 4][::-1] for i in range(0, len(raw), 4))
    return ipaddress.ip_address(words)


def is_loopback(address: ipaddress.IPv4Address | ipaddress.IPv6Address) -> bool:
    """127.0.0.0/8, ::1, or an IPv4-mapped loopback (``::ffff:127.0.0.1``, how gRPC binds 127.0.0.1)."""
    if isinstance(address, ipaddress.IPv6Address) and address.ipv4_mapped is not None:
        return address.ipv4_mapped.is_loopback
    return address.is_loopback


def _bound_sockets() -> dict[int, tuple[str, str, int]]:
    """inode → (protocol, address, port) of every listening TCP and bound UDP socket of this namespace."""
    table = {}
    for protocol, wanted in (("tcp", TCP_LISTEN), ("tcp6", TCP_LISTEN), ("udp", UDP_UNCONNECTED),
                             ("udp6", UDP_UNCONNECTED)):
        path = Path("/proc/net") / protocol
        if not path.is_file():
            continue
        for line in path.read_text().splitlines()[1:]:
            fields = line.split()
            if fields[3] != wanted:
                continue
            hex_address, hex_port = fields[1].split(":")
            table[int(fields[9])] = (protocol, str(_decode_address(hex_address)), int(hex_port, 16))
    return table


def alive(pid: int) -> bool:
    """Whether process ``pid`` exists and is not a zombie."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def process_tree(root: int) -> list[int]:
    """``root`` and all its descendants (from the parent pid in /proc/<pid>/stat)."""
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            parent = int(stat.read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        children.setdefault(parent, []).append(int(stat.parent.name))
    found, todo = [], [root]
    while todo:
        pid = todo.pop()
        found.append(pid)
        todo.extend(children.get(pid, []))
    return found


def _socket_inodes(pid: int) -> set[int]:
    inodes = set()
    try:
        entries = list(Path(f"/proc/{pid}/fd").iterdir())
    except OSError:
        return inodes
    for entry in entries:
        try:
            match = re.fullmatch(r"socket:\[(\d+)\]", os.readlink(entry))
        except OSError:
            continue
        if match:
            inodes.add(int(match.group(1)))
    return inodes


def listening_sockets(root: int) -> list[dict]:
    """Every listening TCP / bound UDP socket held by ``root`` or a descendant: pid, command, address, port."""
    table = _bound_sockets()
    rows = []
    for pid in process_tree(root):
        try:
            command = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        for inode in _socket_inodes(pid) & table.keys():
            protocol, address, port = table[inode]
            rows.append({"pid": pid, "command": command[:120].strip(), "protocol": protocol, "address": address,
                         "port": port})
    return rows


def test_the_socket_scan_sees_a_socket_on_every_interface():
    """The check below can fail: a socket bound to 0.0.0.0 by this process is found and is not loopback."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as server:
        server.bind(("0.0.0.0", 0))
        server.listen()
        port = server.getsockname()[1]
        mine = [row for row in listening_sockets(os.getpid()) if row["port"] == port]
    assert mine and mine[0]["address"] == "0.0.0.0"
    assert not is_loopback(ipaddress.ip_address(mine[0]["address"]))
    assert is_loopback(ipaddress.ip_address("::ffff:127.0.0.1")) and is_loopback(ipaddress.ip_address("::1"))
    assert not is_loopback(ipaddress.ip_address("::"))


# The sweep's own start of a local Ray, one Tune trial (so a worker runs), then the scan of the session.
_SESSION_SCRIPT = """
import json, os, sys
from orchestrate.sweep import _init_ray
from tests.orchestrate.test_ray_loopback import listening_sockets
import ray
from ray import tune

assert _init_ray(None, 1, None, False)

@ray.remote
def worker_pid():
    return os.getpid()

def trainable(config):
    tune.report({"pid": os.getpid()})

pids = [ray.get(worker_pid.remote())]
grid = tune.Tuner(trainable, run_config=tune.RunConfig(storage_path=sys.argv[1], verbose=0)).fit()
pids.append(int(grid[0].metrics["pid"]))

# Idle task workers and finished trials' actors may be reaped before the scan: a live actor is a worker that
# surely exists (and serves its gRPC port) while the sockets are read.
@ray.remote(num_cpus=0)
class Alive:
    def pid(self):
        return os.getpid()

alive = Alive.remote()
pids.append(ray.get(alive.pid.remote()))
print("SOCKETS=" + json.dumps({"rows": listening_sockets(os.getpid()), "worker_pids": pids}))
ray.shutdown()
"""


@pytest.mark.ray
def test_local_sweep_ray_listens_on_loopback_only(tmp_path):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO_ROOT), os.environ.get("PYTHONPATH", "")])}
    env.pop("RAY_ADDRESS", None)
    done = subprocess.run([sys.executable, "-c", _SESSION_SCRIPT, str(tmp_path / "tune")], cwd=REPO_ROOT, env=env,
                          capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stderr[-3000:]
    line = next(text for text in done.stdout.splitlines() if text.startswith("SOCKETS="))
    found = json.loads(line.removeprefix("SOCKETS="))
    rows = found["rows"]
    commands = " ".join(row["command"] for row in rows)
    assert "gcs_server" in commands and "raylet" in commands, rows  # the scan saw Ray's servers...
    assert {row["pid"] for row in rows} & set(found["worker_pids"]), rows  # ...and the workers' own
    exposed = [row for row in rows if not is_loopback(ipaddress.ip_address(row["address"]))]
    assert not exposed, f"Ray sockets listening beyond the loopback: {exposed}"


# Two gloo workers under Ray Train, once with torch's default store and once with ours; rank 0 (which hosts the
# rendezvous store) writes the listening sockets of its own process, after the process group is up.
_DDP_SCRIPT = """
import json, os, sys
from pathlib import Path
from orchestrate.sweep import _init_ray
from orchestrate.bound_store import BoundStoreTorchConfig
from tests.orchestrate.test_ray_loopback import listening_sockets
import torch.distributed as dist
from ray.train import RunConfig, ScalingConfig
from ray.train.torch import TorchConfig, TorchTrainer

assert _init_ray(None, 2, None, False)
out = Path(sys.argv[1])

def loop(config):
    dist.barrier()
    if dist.get_rank() == 0:
        port = int(os.environ["MASTER_PORT"])
        rows = [row for row in listening_sockets(os.getpid()) if row["port"] == port]
        Path(config["file"]).write_text(json.dumps({"rows": rows, "master": os.environ["MASTER_ADDR"]}))
    dist.barrier()

for name, torch_config in (("default", TorchConfig(backend="gloo")), ("bound", BoundStoreTorchConfig(backend="gloo"))):
    TorchTrainer(loop, train_loop_config={"file": str(out / f"{name}.json")}, torch_config=torch_config,
                 scaling_config=ScalingConfig(num_workers=2, resources_per_worker={"CPU": 0.5}),
                 run_config=RunConfig(name=name, storage_path=str(out / "train"))).fit()
"""


@pytest.mark.ray
def test_ddp_rendezvous_store_listens_on_the_master_address_only(tmp_path):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO_ROOT), os.environ.get("PYTHONPATH", "")])}
    env.pop("RAY_ADDRESS", None)
    done = subprocess.run([sys.executable, "-c", _DDP_SCRIPT, str(tmp_path)], cwd=REPO_ROOT, env=env,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    default = json.loads((tmp_path / "default.json").read_text())
    bound = json.loads((tmp_path / "bound.json").read_text())
    assert default["master"] == bound["master"] == "127.0.0.1"
    # torch's own store: found, and on the wildcard address (this is what the bound config fixes)...
    assert default["rows"] and any(not is_loopback(ipaddress.ip_address(r["address"])) for r in default["rows"])
    # ...ours: the store is there, and every socket on its port is on the loopback.
    assert bound["rows"], "rank 0 hosts no store on MASTER_PORT"
    assert all(is_loopback(ipaddress.ip_address(r["address"])) for r in bound["rows"]), bound["rows"]


@pytest.mark.parametrize("init_fails", [False, True], ids=["started", "ray.init raised"])
def test_start_local_ray_sets_single_machine_mode_for_ray_init_only(monkeypatch, init_fails):
    """During ``ray.init`` (replaced here: no Ray starts) the raylet's ``env`` and single-machine mode are set; after
    it, started or not, the environment and ``ENABLE_RAY_CLUSTER`` are what they were."""
    ray = pytest.importorskip("ray")
    from ray._private import ray_constants

    from orchestrate import local_ray

    monkeypatch.setenv(local_ray.SINGLE_MACHINE_ENV, "1")
    monkeypatch.delenv("ACFNET_TEST_RAYLET_VAR", raising=False)
    before = ray_constants.ENABLE_RAY_CLUSTER
    seen: dict = {}

    def fake_init(**kwargs):
        seen.update(env=dict(os.environ), cluster=ray_constants.ENABLE_RAY_CLUSTER, node_ip=kwargs["_node_ip_address"])
        if init_fails:
            raise RuntimeError("no Ray here")

    monkeypatch.setattr(ray, "init", fake_init)
    monkeypatch.setattr(ray.util, "get_node_ip_address", lambda: local_ray.LOOPBACK)
    if init_fails:
        with pytest.raises(RuntimeError, match="no Ray here"):
            local_ray.start_local_ray(num_cpus=1, env={"ACFNET_TEST_RAYLET_VAR": "yes"})
    else:
        local_ray.start_local_ray(num_cpus=1, env={"ACFNET_TEST_RAYLET_VAR": "yes"})
    assert seen["env"]["ACFNET_TEST_RAYLET_VAR"] == "yes" and seen["env"][local_ray.SINGLE_MACHINE_ENV] == "0"
    assert seen["cluster"] is False and seen["node_ip"] == "127.0.0.1"
    assert "ACFNET_TEST_RAYLET_VAR" not in os.environ and os.environ[local_ray.SINGLE_MACHINE_ENV] == "1"
    assert ray_constants.ENABLE_RAY_CLUSTER == before
