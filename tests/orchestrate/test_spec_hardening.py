"""Issue #12, sweep files: huge grids counted first, duplicate keys, alias bombs, the right source, Ctrl+C."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from orchestrate.spec import (
    DEFAULT_MAX_TRIALS,
    SweepError,
    count_trials,
    expand_trials,
    load_sweep,
    resolve_trial_configs,
)
from tests.fuzz_yaml_inputs import BOMB
from tests.orchestrate.conftest import write_tiny_sweep

ROOT = Path(__file__).resolve().parents[2]
SIX_AXES = {f"loss.{k}": [round(0.1 * (i + 1), 2) for i in range(10)]
            for k in ("sigma", "alpha", "eps", "lambda_conf", "lambda_reg", "s")}  # 10^6 grid points


def _run_cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", "orchestrate.sweep", *args], capture_output=True, text=True,
                          timeout=timeout, env=env, cwd=ROOT)


def _one_error_line(stderr: str) -> str:
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert "Traceback" not in stderr, stderr
    assert len(lines) == 1, stderr
    return lines[0]


# ------------------------------------------------------------------------------------------------ huge grids


def test_million_point_grid_is_refused_from_its_count_before_any_trial_is_built(tmp_path):
    path = write_tiny_sweep(tmp_path, grid=SIX_AXES)
    start = time.perf_counter()
    with pytest.raises(SweepError) as info:
        load_sweep(path)
    assert time.perf_counter() - start < 1.0
    text = str(info.value)
    assert info.value.key == "grid" and str(path) in text
    assert "1,000,000 trials" in text and f"limit of {DEFAULT_MAX_TRIALS:,}" in text
    assert "max_trials" in text and "--max-trials" in text


def test_seeds_count_towards_the_limit(tmp_path):
    path = write_tiny_sweep(tmp_path, grid={"loss.sigma": [1.0, 1.2]}, seeds=list(range(DEFAULT_MAX_TRIALS)))
    with pytest.raises(SweepError, match=f"{2 * DEFAULT_MAX_TRIALS:,} trials"):
        load_sweep(path)


def test_the_limit_is_set_by_the_file_and_overridden_by_the_caller(tmp_path):
    path = write_tiny_sweep(tmp_path, grid={"loss.sigma": [0.8, 1.0, 1.2]}, seeds=[0, 1], max_trials=5)
    with pytest.raises(SweepError, match=r"6 trials .* limit of 5 \(max_trials in the sweep file\)"):
        load_sweep(path)
    spec = load_sweep(path, max_trials=6)
    assert count_trials(spec.axes, spec.seeds) == len(expand_trials(spec)) == 6
    with pytest.raises(SweepError, match=r"limit of 4 \(--max-trials\)"):
        load_sweep(path, max_trials=4)
    bad = write_tiny_sweep(tmp_path, name="bad", max_trials=0)
    for flag in (None, 100):  # the file's value is checked even when --max-trials replaces it
        with pytest.raises(SweepError) as info:
            load_sweep(bad, max_trials=flag)
        assert info.value.key == "max_trials"


def test_cli_dry_run_of_a_huge_grid_exits_2_at_once_with_one_line(tmp_path):
    path = write_tiny_sweep(tmp_path, grid=SIX_AXES)
    start = time.perf_counter()
    proc = _run_cli(str(path), "--dry-run")
    assert time.perf_counter() - start < 60
    assert proc.returncode == 2, proc.stderr
    line = _one_error_line(proc.stderr)
    assert line.startswith("error: grid") and "1,000,000 trials" in line
    assert proc.stdout == ""


def test_cli_max_trials_flag_raises_the_limit(tmp_path, capsys):
    from orchestrate.sweep import main

    path = write_tiny_sweep(tmp_path, grid={"loss.sigma": [0.8, 1.0, 1.2]}, max_trials=2)
    assert main([str(path), "--dry-run"]) == 2
    assert "limit of 2" in capsys.readouterr().err
    assert main([str(path), "--dry-run", "--max-trials", "3"]) == 0
    assert "3 trials" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main([str(path), "--dry-run", "--max-trials", "0"])


# ---------------------------------------------------------------------------------- YAML-level problems


def test_duplicate_key_in_a_sweep_file_names_key_line_and_file(tmp_path):
    path = tmp_path / "dup.yaml"
    (tmp_path / "base.yaml").write_text("train: {max_steps: 10}\n")
    path.write_text("name: dup\nbase: base.yaml\ngrid:\n  loss.sigma: [1.0, 1.2]\n  loss.sigma: [2.0]\n"
                    "metric: val/epe\n")
    with pytest.raises(SweepError) as info:
        load_sweep(path)
    assert info.value.key == "grid.loss.sigma" and str(path) in str(info.value)
    assert "duplicate key 'loss.sigma' at line 5 (first at line 4)" in str(info.value)


def test_alias_bomb_sweep_file_is_refused_without_memory_error(tmp_path):
    path = tmp_path / "bomb.yaml"
    path.write_text("name: bomb\nbase: smoke.yaml\nmetric: val/epe\n" + BOMB)
    assert len(path.read_bytes()) < 600
    start = time.perf_counter()
    with pytest.raises(SweepError) as info:
        load_sweep(path)
    assert time.perf_counter() - start < 2.0
    assert "expands to more than" in str(info.value) and str(path) in str(info.value)


def test_cli_alias_bomb_exits_2_with_one_line(tmp_path):
    path = tmp_path / "bomb.yaml"
    path.write_text("name: bomb\nbase: smoke.yaml\nmetric: val/epe\ngrid:\n  loss.sigma: &g [1.0, 1.2]\n" + BOMB)
    proc = _run_cli(str(path), "--dry-run")
    assert proc.returncode == 2
    assert "expands to more than" in _one_error_line(proc.stderr)


def test_syntax_error_keeps_its_message(tmp_path):
    path = tmp_path / "broken.yaml"
    path.write_text("name: [unclosed\n")
    with pytest.raises(SweepError, match="not valid YAML: invalid YAML at line 2"):
        load_sweep(path)


# ------------------------------------------------------------------------------------- who gets the blame


def test_a_grid_value_is_blamed_on_the_sweep_grid_not_the_command_line(tmp_path):
    path = write_tiny_sweep(tmp_path, grid={"loss.sigma": [1.2, -1.0]})
    spec = load_sweep(path)
    with pytest.raises(SweepError) as info:
        resolve_trial_configs(spec, expand_trials(spec))
    text = str(info.value)
    assert f"(in {path}, grid.loss.sigma)" in text and "command-line" not in text
    assert "sigma=-1_seed=0" in text


def test_a_sweep_override_is_blamed_on_the_overrides_section(tmp_path):
    path = write_tiny_sweep(tmp_path, overrides={"train.bacth_size": 2})
    spec = load_sweep(path)
    with pytest.raises(SweepError) as info:
        resolve_trial_configs(spec, expand_trials(spec))
    text = str(info.value)
    assert f"(in {path}, overrides.train.bacth_size)" in text and "command-line" not in text
    assert "did you mean 'batch_size'?" in text


def test_a_smoke_override_is_blamed_on_the_smoke_section(tmp_path):
    path = write_tiny_sweep(tmp_path, smoke={"overrides": {"train.lr": -1}})
    spec = load_sweep(path, smoke=True)
    with pytest.raises(SweepError) as info:
        resolve_trial_configs(spec, expand_trials(spec), check_data=False)
    assert f"(in {path}, smoke.overrides.train.lr)" in str(info.value)


def test_a_bad_mlflow_scheme_is_refused_in_the_sweep_file(tmp_path):
    path = write_tiny_sweep(tmp_path, mlflow={"tracking_uri": "ftp://host/x"})
    with pytest.raises(SweepError) as info:
        load_sweep(path)
    assert info.value.key == "mlflow.tracking_uri" and "'ftp'" in str(info.value)


# ------------------------------------------------------------------------------------------------- Ctrl+C


def test_ctrl_c_during_validation_exits_130_with_one_line(tmp_path, capsys, monkeypatch):
    import orchestrate.sweep as sweep

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(sweep, "resolve_trial_configs", interrupted)
    path = write_tiny_sweep(tmp_path)
    assert sweep.main([str(path), "--dry-run"]) == 130
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1 and "interrupted" in err


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")
def test_sigint_to_a_long_dry_run_exits_130_without_a_traceback(tmp_path):
    """A real Ctrl+C (SIGINT) while 5000 trial configs are being validated."""
    path = write_tiny_sweep(tmp_path, grid={"loss.sigma": [round(0.5 + 0.001 * i, 3) for i in range(5000)]})
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    # SIG_DFL in the child: a suite started in the background of a non-interactive shell inherits an ignored
    # SIGINT, and Python installs no Ctrl+C handler where SIGINT is ignored (the run would finish, exit 0)
    proc = subprocess.Popen([sys.executable, "-m", "orchestrate.sweep", str(path), "--dry-run", "--max-trials",
                             "5000"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        first = proc.stderr.readline()  # "[tiny] validating 5000 trial configs ...": validation has started
        assert "validating 5000 trial configs" in first, first
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "Traceback" not in err and err.strip().splitlines() == [err.strip()] and "interrupted" in err
    assert out == ""


def test_shipped_sweeps_have_no_duplicate_keys_and_fit_the_default_limit():
    for path in sorted((ROOT / "sweeps").glob("*.yaml")):
        for smoke in (False, True):
            spec = load_sweep(path, smoke=smoke)
            assert count_trials(spec.axes, spec.seeds) <= DEFAULT_MAX_TRIALS
        assert yaml.safe_load(path.read_text())  # and plain YAML reads them the same way


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(lengths=st.lists(st.integers(1, 4), min_size=0, max_size=3), seeds=st.integers(1, 3))
def test_the_arithmetic_count_equals_the_expanded_trials(tmp_path, lengths, seeds):
    keys = ["loss.sigma", "loss.alpha", "loss.eps"]
    grid = {keys[i]: [round(1.0 + 0.1 * j, 2) for j in range(n)] for i, n in enumerate(lengths)}
    path = write_tiny_sweep(tmp_path, grid=grid, seeds=list(range(seeds)))
    spec = load_sweep(path)
    assert count_trials(spec.axes, spec.seeds) == len(expand_trials(spec))
    count = count_trials(spec.axes, spec.seeds)
    assert count_trials(load_sweep(path, max_trials=count).axes, spec.seeds) == count  # exactly at the limit: ok
    if count > 1:
        with pytest.raises(SweepError, match=f"{count:,} trials .* exceed the limit of {count - 1:,}"):
            load_sweep(path, max_trials=count - 1)


# ------------------------------------------------------------------------------------- '~user' with no home

NO_SUCH_USER = "~acfnet-no-such-user-7f3a"


@pytest.mark.parametrize(
    ("fields", "key"),
    [
        ({"overrides": {"data.root": f"{NO_SUCH_USER}/kitti"}}, "overrides.data.root"),
        ({"grid": {"data.root": [f"{NO_SUCH_USER}/kitti", "/data/kitti"]}}, "grid.data.root"),
        ({"grid": {}, "zip": [{"data.root": [f"{NO_SUCH_USER}/kitti", "/data/kitti"], "loss.sigma": [1.0, 2.0]}]},
         "zip[0].data.root"),
        ({"storage": f"{NO_SUCH_USER}/runs"}, "storage"),
        ({"mlflow": {"tracking_uri": f"sqlite:///{NO_SUCH_USER}/mlflow.db"}}, "mlflow.tracking_uri"),
        ({"mlflow": {"artifact_location": f"{NO_SUCH_USER}/artifacts"}}, "mlflow.artifact_location"),
    ],
)
def test_a_path_whose_tilde_names_no_user_is_a_sweep_error_naming_its_key(tmp_path, fields, key):
    """``Path.expanduser`` raises a bare RuntimeError for ``~user`` with no home directory."""
    path = write_tiny_sweep(tmp_path, **fields)
    with pytest.raises(SweepError, match="no home directory") as info:
        load_sweep(path)
    assert info.value.key == key and str(path) in str(info.value)


def test_a_sweep_file_whose_tilde_names_no_user_is_a_sweep_error():
    with pytest.raises(SweepError, match=f"sweep file '{NO_SUCH_USER}/s.yaml'.*no home directory"):
        load_sweep(f"{NO_SUCH_USER}/s.yaml")


def test_a_base_config_root_whose_tilde_names_no_user_is_reported_missing(tmp_path):
    path = write_tiny_sweep(tmp_path)
    base = yaml.safe_load((tmp_path / "base.yaml").read_text())
    base["data"] = {**base.get("data", {}), "dataset": "kitti2015", "root": f"{NO_SUCH_USER}/kitti"}
    (tmp_path / "base.yaml").write_text(yaml.safe_dump(base))
    spec = load_sweep(path)
    resolved = resolve_trial_configs(spec, expand_trials(spec), check_data=False)
    assert all(f"{NO_SUCH_USER}/kitti" in (trial.missing_data or "") for trial in resolved)
