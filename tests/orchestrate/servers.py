"""Real servers for the tests, on 127.0.0.1 only, each in its own temporary folder and stopped afterwards.

* :func:`mlflow_server` — ``mlflow server --serve-artifacts`` on a free loopback port with a given backend store
  (``sqlite:///...`` or ``postgresql://...``) and ``--artifacts-destination`` in its own folder; yields a
  :class:`MlflowServer` once ``/health`` answers.
* :func:`postgres_cluster` — a throw-away PostgreSQL cluster: ``initdb`` into a fresh temporary folder, run as an
  unprivileged user when we are root (PostgreSQL refuses to run as root; ``nobody`` here), password
  authentication (a random password, never on a command line: ``PGPASSWORD`` in the environment), TCP on
  127.0.0.1 only and the Unix socket in that folder; yields a :class:`Postgres` with an empty database.

Both stop what they started (the server's whole process group; ``pg_ctl stop``, then the postmaster's pid) and
delete their folder, also when the block raised. :func:`postgres_bin_dir` finds the PostgreSQL binaries (``PATH``,
then Debian's ``/usr/lib/postgresql/<version>/bin``); tests skip with the reason when there are none.
"""

from __future__ import annotations

import contextlib
import os
import pwd
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

LOOPBACK = "127.0.0.1"
#: The unprivileged account the PostgreSQL cluster runs as when the tests run as root.
POSTGRES_USER_WHEN_ROOT = "nobody"
POSTGRES_ROLE = "mlflow"
POSTGRES_DB = "mlflow"


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now (the OS picks it)."""
    with socket.socket() as sock:
        sock.bind((LOOPBACK, 0))
        return sock.getsockname()[1]


def _stop_group(process: subprocess.Popen, timeout_s: float = 30.0) -> None:
    """SIGTERM the process group of ``process`` (started with ``start_new_session``), SIGKILL it if it lingers."""
    for signum, wait_s in ((signal.SIGTERM, timeout_s), (signal.SIGKILL, 10.0)):
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signum)
        try:
            process.wait(timeout=wait_s)
            break
        except subprocess.TimeoutExpired:
            continue
    # workers of the group that outlived their parent (uvicorn's) are gone with the SIGKILL of the group
    with contextlib.suppress(ProcessLookupError):
        os.killpg(process.pid, signal.SIGKILL)


# ------------------------------------------------------------------------------------------------ MLflow


@dataclass(frozen=True)
class MlflowServer:
    """A running ``mlflow server``: its ``uri`` (``http://127.0.0.1:PORT``), backend store and artifact folder."""

    uri: str
    port: int
    backend_store_uri: str
    artifacts_destination: Path
    log: Path


def _wait_healthy(uri: str, process: subprocess.Popen, log: Path, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        if process.poll() is not None:
            raise RuntimeError(f"mlflow server exited with {process.returncode}:\n{log.read_text()[-4000:]}")
        try:
            with urllib.request.urlopen(f"{uri}/health", timeout=2) as answer:
                if answer.status == 200:
                    return
        except OSError:
            pass
        if time.monotonic() > deadline:
            raise RuntimeError(f"mlflow server not healthy after {timeout_s:.0f} s:\n{log.read_text()[-4000:]}")
        time.sleep(0.5)


@contextlib.contextmanager
def mlflow_server(root: Path, backend_store_uri: str, *, env: Mapping[str, str] | None = None,
                  app_name: str | None = None, timeout_s: float = 240.0) -> Iterator[MlflowServer]:
    """``mlflow server --serve-artifacts`` with ``backend_store_uri``, artifacts under ``root/artifacts``,
    one worker, bound to 127.0.0.1 on a free port; stopped (its process group) when the block ends.

    ``env`` is added to the server's environment (e.g. ``PGPASSWORD``, ``MLFLOW_AUTH_CONFIG_PATH``);
    ``app_name`` is ``--app-name`` (``basic-auth``). The first start creates the store's tables (schema
    migrations), which takes seconds on a busy machine, hence the generous ``timeout_s``."""
    root.mkdir(parents=True, exist_ok=True)
    artifacts = root / "artifacts"
    artifacts.mkdir(exist_ok=True)
    port = free_port()
    log = root / "mlflow-server.log"
    cmd = [sys.executable, "-m", "mlflow", "server", "--backend-store-uri", backend_store_uri,
           "--serve-artifacts", "--artifacts-destination", str(artifacts), "--host", LOOPBACK,
           "--port", str(port), "--workers", "1"]
    if app_name:
        cmd += ["--app-name", app_name]
    with log.open("wb") as sink:
        process = subprocess.Popen(cmd, cwd=root, stdout=sink, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                   env={**os.environ, **(env or {})}, start_new_session=True)
    uri = f"http://{LOOPBACK}:{port}"
    try:
        _wait_healthy(uri, process, log, timeout_s)
        yield MlflowServer(uri=uri, port=port, backend_store_uri=backend_store_uri,
                           artifacts_destination=artifacts, log=log)
    finally:
        _stop_group(process)


# ------------------------------------------------------------------------------------------------ PostgreSQL


def postgres_bin_dir() -> Path | None:
    """The folder holding ``initdb``, ``pg_ctl`` and ``createdb``: from ``PATH``, else the newest of Debian's
    ``/usr/lib/postgresql/<version>/bin`` (the ``postgresql`` package does not put them on ``PATH``)."""
    found = shutil.which("initdb")
    candidates = [Path(found).resolve().parent] if found else []
    debian = sorted(Path("/usr/lib/postgresql").glob("*/bin/initdb"),
                    key=lambda p: int(p.parent.parent.name) if p.parent.parent.name.isdigit() else 0, reverse=True)
    candidates += [p.parent for p in debian]
    for folder in candidates:
        if all((folder / tool).is_file() for tool in ("initdb", "pg_ctl", "createdb")):
            return folder
    return None


@dataclass(frozen=True)
class Postgres:
    """A running throw-away cluster. ``uri`` has no password: give :attr:`env` (``PGPASSWORD``) to its clients."""

    uri: str
    port: int
    password: str
    data_dir: Path

    @property
    def env(self) -> dict[str, str]:
        return {"PGPASSWORD": self.password}


def _account() -> tuple[int, int]:
    """(uid, gid) the cluster runs as: ``nobody`` when we are root, else ourselves."""
    if os.geteuid() != 0:
        return os.getuid(), os.getgid()
    entry = pwd.getpwnam(POSTGRES_USER_WHEN_ROOT)
    return entry.pw_uid, entry.pw_gid


def _run_as(cmd: list[str], uid: int, gid: int, cwd: Path, env: Mapping[str, str], timeout_s: float) -> None:
    as_other = uid != os.getuid()
    proc = subprocess.run(cmd, cwd=cwd, env={**os.environ, **env}, capture_output=True, text=True, timeout=timeout_s,
                          user=uid if as_other else None, group=gid if as_other else None,
                          extra_groups=[] if as_other else None, stdin=subprocess.DEVNULL, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stdout[-2000:]}{proc.stderr[-2000:]}")


@contextlib.contextmanager
def postgres_cluster(timeout_s: float = 120.0) -> Iterator[Postgres]:
    """A new PostgreSQL cluster with database ``mlflow`` owned by role ``mlflow`` (see the module docstring).

    The folder is a fresh ``tempfile.mkdtemp`` (not pytest's ``tmp_path``, whose parents are private to root)
    owned by the cluster's account, with a short path for the Unix socket (at most 107 bytes)."""
    bin_dir = postgres_bin_dir()
    if bin_dir is None:
        raise FileNotFoundError("PostgreSQL binaries (initdb, pg_ctl, createdb) not found")
    uid, gid = _account()
    root = Path(tempfile.mkdtemp(prefix="acfnet-pg-"))
    os.chown(root, uid, gid)
    root.chmod(0o700)
    password = secrets.token_urlsafe(24)
    pwfile = root / "pwfile"
    pwfile.write_text(password + "\n")
    os.chown(pwfile, uid, gid)
    pwfile.chmod(0o600)
    data = root / "data"
    port = free_port()
    env = {"PGPASSWORD": password, "LC_ALL": "C"}
    started = False
    try:
        _run_as([str(bin_dir / "initdb"), "-D", str(data), "-U", POSTGRES_ROLE, f"--pwfile={pwfile}",
                 "--auth=scram-sha-256", "-E", "UTF8", "--no-locale", "--no-instructions"], uid, gid, root, env,
                timeout_s)
        pwfile.unlink()
        options = f"-k {root} -c listen_addresses={LOOPBACK} -p {port}"
        started = True
        _run_as([str(bin_dir / "pg_ctl"), "-D", str(data), "-l", str(root / "postgres.log"), "-w", "-t",
                 str(int(timeout_s)), "-o", options, "start"], uid, gid, root, env, timeout_s + 10)
        _run_as([str(bin_dir / "createdb"), "-h", LOOPBACK, "-p", str(port), "-U", POSTGRES_ROLE, POSTGRES_DB],
                uid, gid, root, env, timeout_s)
        yield Postgres(uri=f"postgresql://{POSTGRES_ROLE}@{LOOPBACK}:{port}/{POSTGRES_DB}", port=port,
                       password=password, data_dir=data)
    finally:
        if started:
            _stop_postgres(bin_dir, data, uid, gid, root, env)
        shutil.rmtree(root, ignore_errors=True)


def _stop_postgres(bin_dir: Path, data: Path, uid: int, gid: int, root: Path, env: Mapping[str, str]) -> None:
    """``pg_ctl stop -m fast``; if that fails, SIGKILL the postmaster named in ``postmaster.pid``."""
    with contextlib.suppress(RuntimeError, subprocess.TimeoutExpired):
        _run_as([str(bin_dir / "pg_ctl"), "-D", str(data), "-m", "fast", "-w", "-t", "60", "stop"], uid, gid, root,
                env, 70)
        return
    with contextlib.suppress(OSError, ValueError, IndexError):
        pid = int((data / "postmaster.pid").read_text().splitlines()[0])
        os.kill(pid, signal.SIGKILL)
