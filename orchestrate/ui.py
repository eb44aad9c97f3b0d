"""``python -m orchestrate.ui SWEEP_FILE_OR_STORAGE [--smoke] [--port N]`` — the MLflow UI on a sweep's store.

Given a sweep file, the store is the file's ``mlflow.tracking_uri`` (default ``sqlite:///<storage>/mlflow.db``,
``--smoke`` for the smoke run's store); given a storage folder, its ``mlflow.db``. The UI is bound to 127.0.0.1
(reach it from another machine with an SSH tunnel: ``ssh -L 5000:127.0.0.1:5000 host``).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from acfnet.errors import ConfigError


def store_of(target: str | Path, *, smoke: bool = False) -> tuple[str, str | None]:
    """(backend store URI, artifact root or None) of a sweep file or storage folder."""
    path = Path(target).expanduser().resolve()
    if path.is_dir():
        db = path / "mlflow.db"
        if not db.is_file():
            raise ConfigError("<storage>", f"no mlflow.db in {path}; give the sweep file, or the storage folder of "
                              "a sweep that has run", str(path))
        return f"sqlite:///{db}", (path / "mlartifacts").as_uri()
    from orchestrate.spec import load_sweep

    spec = load_sweep(path, smoke=smoke)
    uri = spec.mlflow.tracking_uri
    if uri.startswith("sqlite:///") and not Path(uri[len("sqlite:///"):]).is_file():
        raise ConfigError("mlflow.tracking_uri", f"{uri} does not exist yet; run the sweep first "
                          f"(python -m orchestrate.sweep {path}{' --smoke' if smoke else ''})", str(path))
    return uri, spec.mlflow.artifact_location


def free_port(preferred: int) -> int:
    for port in (preferred, 0):
        with socket.socket() as sock:
            try:
                sock.bind(("127.0.0.1", port))
            except OSError:
                continue
            return sock.getsockname()[1]
    raise RuntimeError("no free port on 127.0.0.1")


def ui_command(uri: str, artifacts: str | None, port: int) -> list[str]:
    mlflow = shutil.which("mlflow", path=str(Path(sys.executable).parent)) or shutil.which("mlflow")
    base = [mlflow] if mlflow else [sys.executable, "-m", "mlflow"]
    cmd = [*base, "ui", "--backend-store-uri", uri, "--host", "127.0.0.1", "--port", str(port)]
    if artifacts:
        cmd += ["--default-artifact-root", artifacts]
    return cmd


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m orchestrate.ui", description=__doc__.split("\n\n")[0])
    parser.add_argument("target", help="a sweep file (sweeps/sigma.yaml) or a sweep's storage folder")
    parser.add_argument("--smoke", action="store_true", help="the smoke run's store of that sweep file")
    parser.add_argument("--port", type=int, default=5000, help="preferred port (a free one is used if taken)")
    parser.add_argument("--print-command", action="store_true", help="print the mlflow command and exit")
    args = parser.parse_args(argv)
    try:
        uri, artifacts = store_of(args.target, smoke=args.smoke)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    port = free_port(args.port)
    cmd = ui_command(uri, artifacts, port)
    if args.print_command:
        print(" ".join(cmd))
        return 0
    print(f"MLflow UI for {uri} at http://127.0.0.1:{port} (Ctrl+C to stop)", flush=True)
    return run_forwarding_signals(cmd)


#: Seconds the server gets to stop after SIGTERM before its process group is killed.
STOP_GRACE_S = 10.0


def run_forwarding_signals(cmd: Sequence[str]) -> int:
    """Run ``cmd`` (a server) until it exits or we are told to stop; never leave it running behind us.

    The server gets its own process group (``mlflow ui`` starts worker processes of its own). SIGINT (Ctrl+C),
    SIGTERM and SIGHUP sent to us are passed on as SIGTERM to that whole group; whatever has not exited
    :data:`STOP_GRACE_S` seconds later is killed. Returns the server's exit code, or 0 when we stopped it.
    """
    child = subprocess.Popen(list(cmd), start_new_session=True)
    stopping: list[int] = []

    def stop(signum: int, _frame: object) -> None:
        stopping.append(signum)
        with contextlib.suppress(ProcessLookupError):
            os.killpg(child.pid, signal.SIGTERM)

    previous = {sig: signal.signal(sig, stop) for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    deadline: float | None = None
    try:
        while True:
            try:
                code = child.wait(timeout=0.2)
                break
            except subprocess.TimeoutExpired:
                if stopping and deadline is None:
                    deadline = time.monotonic() + STOP_GRACE_S
                if deadline is not None and time.monotonic() > deadline:
                    with contextlib.suppress(ProcessLookupError):
                        os.killpg(child.pid, signal.SIGKILL)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        with contextlib.suppress(ProcessLookupError):  # workers the server left behind
            os.killpg(child.pid, signal.SIGKILL)
    return 0 if stopping else code


if __name__ == "__main__":
    sys.exit(main())
