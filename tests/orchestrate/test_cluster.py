"""Joining a Ray cluster: the unauthenticated-join warning (address parsing, auth modes) and the MLflow
credentials passed on to trials."""

from __future__ import annotations

import io
import os
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from orchestrate import cluster
from orchestrate.cluster import (
    TRACKING_CREDENTIAL_VARS,
    address_host,
    is_loopback_host,
    unauthenticated_join_warning,
    variables_set,
)

REPO_ROOT = Path(__file__).resolve().parents[2]
LOOPBACK = ["127.0.0.1:6379", "localhost:6379", "LOCALHOST:6379", "[::1]:6379", "::1", "127.0.0.2:6379",
            "ray://127.0.0.1:10001", "[::ffff:127.0.0.1]:6379", "localhost"]
REMOTE = ["10.0.0.5:6379", "ray://10.0.0.5:10001", "192.168.1.20", "[fd00::5]:6379", "head-node:6379",
          "head.cluster.example:6379", "0.0.0.0:6379"]


@pytest.mark.parametrize("address", LOOPBACK)
@pytest.mark.parametrize("mode", ["disabled", None, "token"])
def test_loopback_addresses_never_warn(address, mode):
    assert unauthenticated_join_warning(address, mode) is None


@pytest.mark.parametrize("address", ["auto", "local", "", "ray://"])
def test_no_named_host_no_warning(address):
    assert address_host(address) is None
    assert unauthenticated_join_warning(address, "disabled") is None


@pytest.mark.parametrize("address", REMOTE)
def test_remote_address_warns_unless_token_auth(address):
    assert unauthenticated_join_warning(address, "token") is None
    disabled = unauthenticated_join_warning(address, "disabled")
    assert disabled is not None and "\n" not in disabled
    assert address in disabled and "RAY_AUTH_MODE=token" in disabled and "ray get-auth-token" in disabled
    unsupported = unauthenticated_join_warning(address, None)
    assert unsupported is not None and "no token authentication" in unsupported
    for text in (disabled, unsupported):  # never advises an unsafe setting
        assert "set RAY_AUTH_MODE=disabled" not in text and "0.0.0.0" not in text.replace(address, "")


def test_address_hosts():
    assert address_host("10.0.0.5:6379") == "10.0.0.5"
    assert address_host("ray://head:10001") == "head"
    assert address_host("[fd00::5]:6379") == "fd00::5"
    assert address_host("fd00::5") == "fd00::5"
    assert address_host(" 10.0.0.5 ") == "10.0.0.5"


@given(st.ip_addresses(), st.integers(1, 65535))
def test_ip_literal_addresses_warn_exactly_when_not_loopback(ip, port):
    host = f"[{ip}]" if ip.version == 6 else str(ip)
    loopback = ip.is_loopback or (ip.version == 6 and ip.ipv4_mapped is not None and ip.ipv4_mapped.is_loopback)
    assert is_loopback_host(str(ip)) == loopback
    assert (unauthenticated_join_warning(f"{host}:{port}", "disabled") is None) == loopback


def test_warn_if_unauthenticated_prints_one_line(monkeypatch):
    monkeypatch.setattr(cluster, "ray_auth_mode", lambda: "disabled")
    out = io.StringIO()
    assert cluster.warn_if_unauthenticated("10.0.0.5:6379", stream=out)
    assert out.getvalue().count("\n") == 1 and out.getvalue().startswith("warning: joining the Ray cluster")
    quiet = io.StringIO()
    assert cluster.warn_if_unauthenticated("127.0.0.1:6379", stream=quiet) is None and quiet.getvalue() == ""
    monkeypatch.setattr(cluster, "ray_auth_mode", lambda: "token")
    assert cluster.warn_if_unauthenticated("10.0.0.5:6379", stream=quiet) is None and quiet.getvalue() == ""


@pytest.mark.parametrize("mode", ["disabled", "token"])
def test_ray_auth_mode_reads_rays_setting(mode):
    """Ray reads RAY_AUTH_MODE once per process, hence a fresh interpreter per mode."""
    pytest.importorskip("ray")
    env = {**os.environ, "RAY_AUTH_MODE": mode, "PYTHONPATH": str(REPO_ROOT)}
    code = "from orchestrate.cluster import ray_auth_mode; print(ray_auth_mode())"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120,
                          check=True)
    assert proc.stdout.strip() == mode


def test_tracking_credentials_are_the_set_mlflow_variables_only():
    environ = {"MLFLOW_TRACKING_USERNAME": "alice", "MLFLOW_TRACKING_PASSWORD": "s3cret", "MLFLOW_TRACKING_TOKEN": "",
               "HOME": "/root", "MLFLOW_TRACKING_URI": "http://10.0.0.5:5000"}
    assert variables_set(TRACKING_CREDENTIAL_VARS, environ) == {"MLFLOW_TRACKING_USERNAME": "alice",
                                                                "MLFLOW_TRACKING_PASSWORD": "s3cret"}
    everything = {k: "x" for k in TRACKING_CREDENTIAL_VARS}
    assert set(variables_set(TRACKING_CREDENTIAL_VARS, everything)) == set(TRACKING_CREDENTIAL_VARS)


def test_the_sweep_warns_on_join_and_passes_the_credentials_on(monkeypatch, capsys):
    """``orchestrate.sweep`` joining a remote cluster: one warning line, MLflow credentials in the runtime env."""
    ray = pytest.importorskip("ray")
    from orchestrate.sweep import _init_ray

    joined: dict = {}
    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    monkeypatch.setattr(ray, "init", lambda **kwargs: joined.update(kwargs))
    monkeypatch.setattr(cluster, "ray_auth_mode", lambda: "disabled")
    monkeypatch.setenv("MLFLOW_TRACKING_USERNAME", "alice")
    monkeypatch.setenv("MLFLOW_TRACKING_PASSWORD", "s3cret")
    assert _init_ray("10.0.0.5:6379", None, None, False)
    assert joined["address"] == "10.0.0.5:6379"
    env_vars = joined["runtime_env"]["env_vars"]
    assert env_vars["MLFLOW_TRACKING_USERNAME"] == "alice" and env_vars["MLFLOW_TRACKING_PASSWORD"] == "s3cret"
    assert env_vars["OMP_WAIT_POLICY"]
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "warning: joining the Ray cluster at 10.0.0.5:6379" in err
