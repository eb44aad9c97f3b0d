"""A small sweep through the command line, then its ablation in the real MLflow UI (headless Chromium).

* what ``python -m orchestrate.sweep`` prints (captured, i.e. not a TTY): the live table with every trial (pending
  ones first), its ETA, the summary with checkpoint and MLflow run-id columns and the grid values as the trial ids
  write them, and none of Ray's / MLflow's start-up chatter — which ``-v`` shows;
* ``python -m orchestrate.ui SWEEP`` prints the address of the sweep's runs view; Debian's ``chromium --headless
  --dump-dom`` on that address must show the children, with σ (the grid axis) and the metric, best first.
"""

from __future__ import annotations

import contextlib
import html
import itertools
import math
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.orchestrate.conftest import read_summary_csv, write_tiny_sweep

pytestmark = [pytest.mark.ray, pytest.mark.slow]

REPO_ROOT = Path(__file__).resolve().parents[2]
#: Lines that a default run must not print (and ``-v`` does): Tune's configuration box, results folder and
#: TensorBoard hint, Ray's start banner, Ray's C++ line of a new auth token (token auth on, a fresh HOME), MLflow's
#: SQLite schema creation.
NOISE = ("Configuration for experiment", "View detailed results here", "TensorBoard", "Started a local Ray instance",
         "Generated new authentication token", "Creating initial MLflow database tables")
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def _env() -> dict[str, str]:
    """The test session's environment without Tune's output switch: an in-process sweep earlier in the session
    set it (``run_sweep`` defaults it for its process), and the CLI must choose it from ``-v`` itself."""
    env = {k: v for k, v in os.environ.items() if k != "RAY_AIR_NEW_OUTPUT"}
    return {**env, "PYTHONPATH": str(REPO_ROOT), "RAY_ACCEL_ENV_VAR_OVERRIDE_ON_ZERO": "0"}


def _run_sweep_cli(path: Path, *extra: str) -> subprocess.CompletedProcess:
    """The sweep command, with Ray's token authentication on and a new HOME (Ray then creates a token)."""
    home = path.parent / "home"
    home.mkdir(exist_ok=True)
    env = {**_env(), "HOME": str(home), "RAY_AUTH_MODE": "token"}
    return subprocess.run([sys.executable, "-m", "orchestrate.sweep", str(path), "--num-cpus", "2", *extra],
                          cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=900)


@pytest.fixture(scope="module")
def cli_sweep(tmp_path_factory):
    """Two trials (σ = 0.8 and 2.0) run by the command line; (sweep file, its finished run)."""
    folder = tmp_path_factory.mktemp("cli_sweep")
    path = write_tiny_sweep(folder, name="clisweep", grid={"loss.sigma": [0.8, 2.0]})
    done = _run_sweep_cli(path)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return path, done


def test_cli_prints_every_trial_an_eta_and_the_promised_summary_without_chatter(cli_sweep):
    path, done = cli_sweep
    out = done.stdout
    first_table = out.split("[clisweep]")[1]
    assert re.search(r"sigma=0\.8_seed=0\s+PENDING", first_table) and re.search(r"sigma=2_seed=0\s+PENDING",
                                                                                 first_table)
    assert "0/2 done, 0 running, 2 pending  ETA —" in out
    assert re.search(r"2/2 done, 0 running, 0 pending  ETA 0s", out)
    assert "\x1b[" not in out  # not a terminal: copies, no cursor movement
    copies = re.findall(r"^\[clisweep\] \S+ elapsed.*\n((?:  .*\n)+)", out, flags=re.M)
    assert len(copies) >= 3 and all(a != b for a, b in itertools.pairwise(copies))  # printed on changes only
    summary = out.split("summary (val/epe")[1]
    header = summary.splitlines()[1]
    assert re.search(r"best trial\s+checkpoint\s+MLflow run$", header), header
    csv_rows = {r["trial_id"]: r for r in read_summary_csv(path.parent / "runs" / "clisweep" / "report" /
                                                               "summary.csv")}
    for trial_id, row in csv_rows.items():
        line = next(x for x in summary.splitlines() if trial_id in x)
        assert row["mlflow_run_id"] in line
        assert re.search(rf"tune/{re.escape(trial_id)}/checkpoint_\d+/best\.pt", line), line  # Tune's copy
        sigma = line.split()[1]
        assert f"sigma={sigma}_" in trial_id  # the summary writes σ as the trial id does (2, not 2.0)
    for noise in NOISE:
        assert noise not in out + done.stderr, noise


def test_verbose_shows_ray_and_mlflow_start_up_messages(tmp_path):
    path = write_tiny_sweep(tmp_path, name="loud", grid={"loss.sigma": [1.2]})
    done = _run_sweep_cli(path, "-v")
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    for noise in NOISE:
        assert noise in done.stdout + done.stderr, noise


def _accepts(port: int) -> bool:
    with socket.socket() as sock:
        sock.settimeout(0.5)
        return sock.connect_ex(("127.0.0.1", port)) == 0


def _dump_dom(url: str, tmp_path: Path) -> str:
    """The page's DOM once the app rendered it (a tall window: the table viewer sizes its pages to it)."""
    return subprocess.run(
        [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--virtual-time-budget=20000",
         "--window-size=1600,900", f"--user-data-dir={tmp_path / 'profile'}", "--dump-dom", url],
        capture_output=True, text=True, timeout=180).stdout


def _numbers(cells: list[str]) -> list[float]:
    found = []
    for cell in cells:
        with contextlib.suppress(ValueError):
            found.append(float(cell))
    return found


def _grid_rows(dom: str) -> dict[str, tuple[int, list[str]]]:
    """``{run id: (row index, texts)}`` of the runs table: the UI's grid (ag-grid) draws each run's row in several
    containers (pinned name column, scrolled columns), each ``<div role="row" row-index=N row-id=RUN_ID>``."""
    rows: dict[str, tuple[int, list[str]]] = {}
    for match in re.finditer(r'<div[^>]*role="row"[^>]*>', dom):
        run_id = re.search(r'row-id="([^"]+)"', match.group(0))
        index = re.search(r'row-index="(\d+)"', match.group(0))
        if not (run_id and index):
            continue
        depth, end = 1, match.end()
        for tag in re.finditer(r"<div\b|</div>", dom[match.end():]):  # up to the row's own closing tag
            depth += 1 if tag.group(0) == "<div" else -1
            if depth == 0:
                end = match.end() + tag.start()
                break
        segment = dom[match.end():end]
        entry = rows.setdefault(run_id.group(1), (int(index.group(1)), []))
        entry[1].extend(_dom_text(segment))
    return rows


def _dom_text(dom: str) -> list[str]:
    dom = re.sub(r"<(script|style)[^>]*>.*?</\1>", "", dom, flags=re.S)
    return [html.unescape(t).strip() for t in re.split(r"<[^>]+>", dom) if t.strip()]


@pytest.mark.skipif(CHROMIUM is None, reason="Debian's chromium is not installed (apt-get install chromium; "
                    ".ci/run installs it)")
def test_the_ui_url_shows_the_children_with_sigma_and_the_metric_best_first(cli_sweep, tmp_path):
    path, done = cli_sweep
    ui = subprocess.Popen([sys.executable, "-m", "orchestrate.ui", str(path), "--port", "0"], cwd=REPO_ROOT,
                          env=_env(), stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        banner = ui.stdout.readline() + ui.stdout.readline()
        port = int(re.search(r"127\.0\.0\.1:(\d+)", banner).group(1))
        url = re.search(r"(http://127\.0\.0\.1:\d+/#/experiments/\S+)", banner).group(1)
        deadline = time.monotonic() + 120
        while not _accepts(port):
            assert ui.poll() is None and time.monotonic() < deadline, f"the MLflow UI did not come up: {banner}"
            time.sleep(0.5)
        rows = read_summary_csv(path.parent / "runs" / "clisweep" / "report" / "summary.csv")
        table: dict[str, tuple[int, list[str]]] = {}
        for _ in range(3):  # the first load after start-up can be slow (the budget is virtual time): retry
            dom = _dump_dom(url, tmp_path)
            table = _grid_rows(dom)
            if len(table) >= len(rows):
                break
        texts = _dom_text(dom)
        assert "Model training" in texts and "loss.sigma" in texts and "val/epe" in texts, texts[:80]
        # exactly the children (not the parent), best first, each with its σ and its metric
        assert set(table) == {r["mlflow_run_id"] for r in rows}, (table, rows)
        ranked = sorted(rows, key=lambda r: float(r["val/epe"]))
        assert sorted(table, key=lambda run_id: table[run_id][0]) == [r["mlflow_run_id"] for r in ranked]
        for row in ranked:
            cells = table[row["mlflow_run_id"]][1]
            assert row["trial_id"] in cells, cells
            assert float(row["loss.sigma"]) in _numbers(cells) and repr(float(row["val/epe"])) in cells, cells
        # the parent run's ablation table, rendered by the UI's table viewer: σ and the mean of each point
        parent = re.search(r"parent run ([0-9a-f]{32})", done.stdout).group(1)
        experiment = re.search(r"#/experiments/(\w+)/", url).group(1)
        page = f"http://127.0.0.1:{port}/#/experiments/{experiment}/runs/{parent}/artifacts/report/ablation.json"
        for _ in range(5):  # the table viewer loads the artifact after the app: slower on a loaded host
            cells = _dom_text(_dump_dom(page, tmp_path))
            if "val/epe mean" in cells:
                break
        assert "sigma" in cells and "val/epe mean" in cells, cells
        for row in ranked:  # (MLflow's table JSON keeps 10 decimals)
            value = float(row["val/epe"])
            assert row["loss.sigma"] in cells, (row, cells)
            assert any(math.isclose(n, value, rel_tol=1e-9) for n in _numbers(cells)), (row, cells)
    finally:
        ui.send_signal(signal.SIGTERM)
        with contextlib.suppress(subprocess.TimeoutExpired):
            ui.wait(timeout=30)
        if ui.poll() is None:
            ui.kill()
            ui.wait()
