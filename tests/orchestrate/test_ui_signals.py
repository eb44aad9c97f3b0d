"""``orchestrate.ui`` never leaves its ``mlflow ui`` server behind: SIGTERM / SIGINT stop the whole server."""

from __future__ import annotations

import contextlib
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.orchestrate.test_ray_loopback import alive, process_tree

REPO_ROOT = Path(__file__).resolve().parents[2]


def _descendants(root: int) -> set[int]:
    return set(process_tree(root)) - {root}


def _accepts(port: int) -> bool:
    with socket.socket() as sock:
        sock.settimeout(0.5)
        return sock.connect_ex(("127.0.0.1", port)) == 0


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads Linux's /proc")
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_to_the_ui_stops_the_mlflow_server_it_started(tmp_path, signum):
    storage = tmp_path / "storage"
    storage.mkdir()
    (storage / "mlflow.db").touch()  # an empty sqlite file: mlflow creates its tables
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT)}
    ui = subprocess.Popen([sys.executable, "-m", "orchestrate.ui", str(storage), "--port", "0"], cwd=REPO_ROOT,
                          env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    server: set[int] = set()
    try:
        banner = ui.stdout.readline()
        port = int(re.search(r"127\.0\.0\.1:(\d+)", banner).group(1))
        deadline = time.monotonic() + 90
        while not _accepts(port):
            assert ui.poll() is None and time.monotonic() < deadline, "the MLflow UI did not come up"
            time.sleep(0.3)
        server = _descendants(ui.pid)
        assert server, "the UI runs the server as a child process"
        ui.send_signal(signum)
        assert ui.wait(timeout=30) == 0
        deadline = time.monotonic() + 15
        while any(map(alive, server)) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not [pid for pid in server if alive(pid)], "server processes left running"
        assert not _accepts(port)
    finally:  # a server left behind holds our stdout pipe open: kill it before reading to the end
        for pid in server | _descendants(ui.pid):
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)
        if ui.poll() is None:
            ui.kill()
        ui.communicate(timeout=30)
