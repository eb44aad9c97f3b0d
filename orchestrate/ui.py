"""``python -m orchestrate.ui SWEEP_FILE_OR_STORAGE [--smoke] [--port N] [--open]`` — the MLflow UI on a sweep's store.

The store of a sweep file is its ``mlflow.tracking_uri`` (``--smoke``: the smoke run's), that of a storage folder
(or workdir) its ``mlflow.db``. The UI is bound to 127.0.0.1 (from another machine: ``ssh -L 5000:127.0.0.1:5000
host``); the address of the runs view of the sweep's latest run (:mod:`orchestrate.mlflow_view`) is printed first.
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
import threading
import time
import webbrowser
from collections.abc import Sequence
from pathlib import Path

from acfnet.errors import ConfigError
from orchestrate.mlflow_view import runs_view_url
from orchestrate.spec import SweepSpec, load_sweep


def store_of(target: str | Path, *, smoke: bool = False) -> tuple[str, str | None, SweepSpec | None]:
    """(backend store URI, artifact root or None, the sweep or None for a folder) of a sweep file or storage
    folder."""
    path = Path(target).expanduser().resolve()
    if path.is_dir():
        db = path / "mlflow.db"
        if not db.is_file():
            raise ConfigError("<storage>", f"no mlflow.db in {path}; give the sweep file, or the storage folder of "
                              "a sweep that has run", str(path))
        return f"sqlite:///{db}", (path / "mlartifacts").as_uri(), None
    spec = load_sweep(path, smoke=smoke)
    uri = spec.mlflow.tracking_uri
    if uri.startswith("sqlite:///") and not Path(uri[len("sqlite:///"):]).is_file():
        raise ConfigError("mlflow.tracking_uri", f"{uri} does not exist yet; run the sweep first "
                          f"({spec.command()})", str(path))
    return uri, spec.mlflow.artifact_location, spec


def sweep_view(uri: str, target: str | Path, spec: SweepSpec | None) -> tuple[str, str, str] | None:
    """``(experiment id, share key, sweep name)`` of the latest sweep run of ``spec`` (None: of the storage folder
    ``target``, in any experiment) in the store ``uri``, its runs view published
    (:func:`orchestrate.mlflow_view.publish_view`); None if no sweep has run there."""
    from mlflow.tracking import MlflowClient

    from orchestrate.console import quiet_logs
    from orchestrate.mlflow_view import publish_view
    from orchestrate.runs import TAG_ROLE, TAG_STORAGE

    quiet_logs(verbose=False)  # a store created by this call: MLflow's schema messages
    client = MlflowClient(tracking_uri=uri)
    if spec is None:
        storage = Path(target).expanduser().resolve()
        experiments = [e.experiment_id for e in client.search_experiments()]
    else:
        experiment = client.get_experiment_by_name(spec.mlflow.experiment)
        storage, experiments = spec.storage, [experiment.experiment_id] if experiment is not None else []
    if not experiments:
        return None
    parents = client.search_runs(experiments, filter_string=f"tags.`{TAG_ROLE}` = 'parent' and "
                                 f"tags.`{TAG_STORAGE}` = '{storage}'", max_results=1,
                                 order_by=["attributes.start_time DESC"])
    if not parents:
        return None
    parent = parents[0]
    key = publish_view(client, parent.info.experiment_id, parent.info.run_id)
    return parent.info.experiment_id, key, parent.info.run_name or ""


def open_when_up(url: str, port: int, timeout_s: float = 120.0) -> threading.Thread:
    """Open ``url`` in the default browser as soon as 127.0.0.1:``port`` accepts connections (background)."""

    def wait_and_open() -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with socket.socket() as sock:
                sock.settimeout(0.5)
                if sock.connect_ex(("127.0.0.1", port)) == 0:
                    webbrowser.open(url)
                    return
            time.sleep(0.5)

    thread = threading.Thread(target=wait_and_open, name="open-browser", daemon=True)
    thread.start()
    return thread


def free_port(preferred: int) -> int:
    """``preferred`` if it is free on 127.0.0.1, else a free port the system picks."""
    with socket.socket() as sock:
        try:
            sock.bind(("127.0.0.1", preferred))
        except OSError:
            sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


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
    parser.add_argument("--print-url", action="store_true", help="print the address of the sweep's runs view and "
                        "exit (no server)")
    parser.add_argument("--open", action="store_true", help="open the sweep's runs view in a browser")
    args = parser.parse_args(argv)
    try:
        uri, artifacts, spec = store_of(args.target, smoke=args.smoke)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    port = free_port(args.port)
    cmd = ui_command(uri, artifacts, port)
    if args.print_command:
        print(" ".join(cmd))
        return 0
    base = f"http://127.0.0.1:{port}"
    try:
        view = sweep_view(uri, args.target, spec)
    except Exception as exc:  # the UI still serves the store; only the view's address is missing
        print(f"warning: could not prepare the sweep's runs view in {uri}: {exc}", file=sys.stderr)
        view = None
    url = None if view is None else runs_view_url(base, view[0], view[1])
    if args.print_url:
        if url is None:
            print(f"error: no sweep has run in {uri}", file=sys.stderr)
            return 2
        print(url)
        return 0
    print(f"MLflow UI for {uri} at {base} (Ctrl+C to stop)", flush=True)
    if url is None:
        print("  no sweep run in this store yet: the runs view appears once a sweep has run", flush=True)
    else:
        print(f"  sweep {view[2]!r}, its trials sorted by the metric: {url}", flush=True)
        if args.open:
            open_when_up(url, port)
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
        while (code := child.poll()) is None:
            if stopping and deadline is None:
                deadline = time.monotonic() + STOP_GRACE_S
            if deadline is not None and time.monotonic() > deadline:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(child.pid, signal.SIGKILL)
            time.sleep(0.2)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        with contextlib.suppress(ProcessLookupError):  # workers the server left behind
            os.killpg(child.pid, signal.SIGKILL)
    return 0 if stopping else code


if __name__ == "__main__":
    sys.exit(main())
