"""Fixtures of the orchestrator tests: one local Ray per session (2 CPUs, 1 *declared* GPU), tiny sweeps."""

from __future__ import annotations

import csv
import json
import os
import secrets
from pathlib import Path

import pytest
import yaml

TINY_BASE = {
    "name": "tiny",
    "model": {"backbone": "psmnet", "variant": "uniform", "max_disp": 16, "feature_channels": 4, "agg_channels": 4,
              "cenet_channels": 8, "spp_pools": [8, 4, 2, 1], "res_blocks": [1, 1, 1, 1]},
    "data": {"dataset": "synthetic", "crop": [32, 64], "num_workers": 0,
             "synthetic": {"height": 32, "width": 64, "num_train": 8, "num_val": 2, "num_test": 2}},
    "train": {"max_steps": 4, "batch_size": 1, "eval_every": 2, "checkpoint_every": 2, "log_every": 1,
              "progress": False},
    "eval": {"max_samples": 2, "plots": False},
}


#: ``python -c RAY_START_LOOPBACK start ...``: ``ray start`` that keeps the loopback address it is given. Ray 2.61's
#: CLI replaces 127.0.0.1 by the machine's address (``services.resolve_ip_for_localhost``), so its servers would
#: listen on every interface; its single-machine mode (``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``, what
#: orchestrate/local_ray.py uses) refuses a second node. Making that one function the identity keeps the nodes,
#: and the address they join, on 127.0.0.1. Drivers joining such a cluster need
#: ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`` (else ``ray.init`` swaps the address too).
RAY_START_LOOPBACK = """
import sys
import ray._private.services as services
services.resolve_ip_for_localhost = lambda host: host
from ray.scripts.scripts import main
sys.argv[0] = "ray"
main()
"""


@pytest.fixture(scope="session", autouse=True)
def ray_auth_token():
    """A token for every Ray process of the session where the machine has none yet. Ray 2.61's token
    authentication is on by default: ``ray.init`` makes ``~/.ray/auth_token`` when missing, but ``ray start``
    refuses to start without one, so on a fresh machine a test's first ``ray start`` would fail."""
    if os.environ.get("RAY_AUTH_TOKEN") or (Path.home() / ".ray" / "auth_token").is_file():
        yield
        return
    os.environ["RAY_AUTH_TOKEN"] = secrets.token_hex(32)
    try:
        yield
    finally:
        os.environ.pop("RAY_AUTH_TOKEN", None)


def read_summary_csv(path: Path) -> list[dict[str, str]]:
    """The rows of a sweep's summary.csv (orchestrate.report writes it), as dicts keyed by the header."""
    with path.open(newline="") as handle:
        return list(csv.DictReader(handle))


def tune_reports(spec, trial_id: str) -> list[dict]:
    """Every result the trial reported to Tune, in order, from its ``result.json`` in the sweep's experiment
    (``<storage>/tune/<trial id>/``); ``step`` and ``start_step`` as ints."""
    lines = (spec.storage / "tune" / trial_id / "result.json").read_text().splitlines()
    reports = [json.loads(line) for line in lines if line.strip()]
    for report in reports:
        report["step"], report["start_step"] = int(report["step"]), int(report["start_step"])
    return reports


def write_tiny_sweep(folder: Path, name: str = "tiny", **fields) -> Path:
    """A sweep over the tiny synthetic config (base.yaml beside it); ``fields`` override the sweep's keys."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "base.yaml").write_text(yaml.safe_dump(TINY_BASE))
    sweep = {"name": name, "base": "base.yaml", "grid": {"loss.sigma": [0.8, 1.2]}, "seeds": [0],
             "metric": {"name": "val/epe", "mode": "min"}, "resources": {"cpu": 1}, "retries": 1,
             "checkpoint": {"keep": 2}, **fields}
    path = folder / f"{name}.yaml"
    path.write_text(yaml.safe_dump(sweep))
    return path


@pytest.fixture(scope="session")
def ray_session():
    """A local Ray started once for the whole test session (2 CPUs, 1 fake GPU; trials never touch CUDA), the
    way the sweep starts it (loopback only)."""
    os.environ.setdefault("RAY_ACCEL_ENV_VAR_OVERRIDE_ON_ZERO", "0")
    ray = pytest.importorskip("ray")
    from orchestrate.local_ray import start_local_ray

    if not ray.is_initialized():
        start_local_ray(num_cpus=2, num_gpus=1, configure_logging=False)
    yield ray
    ray.shutdown()
