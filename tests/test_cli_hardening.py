"""Issue #12, the command line: predict checks its arguments before loading the model; one-line errors; Ctrl+C."""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from acfnet.__main__ import main
from tests.test_cli import _checkpoint, _pair

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def no_model_loading(monkeypatch):
    """Fail the test if predict gets as far as loading the model (the arguments must be refused first)."""

    def refuse(*args, **kwargs):
        raise AssertionError("the model was loaded before the arguments were checked")

    module = importlib.import_module("acfnet.engine.evaluate")  # the package re-exports a function of that name
    monkeypatch.setattr(module, "load_trained_model", refuse)


def _predict(tmp_path: Path, *extra: str, out: str | None = None) -> list[str]:
    left, right = _pair(tmp_path)
    checkpoint = tmp_path / "model.pt"
    if not checkpoint.exists():
        checkpoint.write_bytes(b"not read: the arguments are refused first")
    return ["predict", "--checkpoint", str(checkpoint), str(left), str(right), "--out",
            out if out is not None else str(tmp_path / "pred"), *extra]


def _error_line(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.count("\n") == 1 and err.startswith("error: "), err
    return err.strip()


def test_out_is_an_existing_file(tmp_path, capsys, no_model_loading):
    existing = tmp_path / "taken.txt"
    existing.write_text("mine")
    assert main(_predict(tmp_path, out=str(existing))) == 2
    line = _error_line(capsys)
    assert line.startswith("error: --out (in command line)") and "existing file, not a folder" in line
    assert existing.read_text() == "mine"


def test_out_under_a_file_cannot_be_created(tmp_path, capsys, no_model_loading):
    assert main(_predict(tmp_path, out="/dev/null/x")) == 2
    line = _error_line(capsys)
    assert "--out" in line and "cannot create the folder /dev/null/x" in line and "/dev/null is a file" in line


@pytest.mark.parametrize("device", ["bogus", "cuda:x", "gpu", "CPU"])
def test_malformed_device(tmp_path, capsys, no_model_loading, device):
    assert main(_predict(tmp_path, "--device", device)) == 2
    line = _error_line(capsys)
    assert line.startswith("error: --device (in command line)") and repr(device) in line and "'cuda:N'" in line


def test_unavailable_cuda_device(tmp_path, capsys, no_model_loading):
    name = f"cuda:{torch.cuda.device_count() + 3}"
    assert main(_predict(tmp_path, "--device", name)) == 2
    line = _error_line(capsys)
    assert "--device" in line and repr(name) in line


@pytest.mark.skipif(torch.cuda.is_available(), reason="fp16 works on CUDA")
def test_fp16_on_cpu_blames_the_precision_flag_not_train_precision(tmp_path, capsys, no_model_loading):
    assert main(_predict(tmp_path, "--precision", "fp16", "--device", "auto")) == 2
    line = _error_line(capsys)
    assert line.startswith("error: --precision (in command line)") and "train.precision" not in line
    assert "fp16 autocast needs CUDA" in line and "--device auto is cpu" in line


def test_missing_image(tmp_path, capsys, no_model_loading):
    args = _predict(tmp_path)
    args[4] = str(tmp_path / "nope.png")  # the right image
    assert main(args) == 2
    line = _error_line(capsys)
    assert "nope.png: the right image does not exist" in line


def test_valid_arguments_still_predict(tmp_path, capsys):
    _, _, checkpoint = _checkpoint(tmp_path)
    left, right = _pair(tmp_path)
    out = tmp_path / "new" / "folder"
    assert main(["predict", "--checkpoint", str(checkpoint), str(left), str(right), "--out", str(out),
                 "--device", "cpu"]) == 0
    assert (out / "disparity.pfm").is_file() and "wrote" in capsys.readouterr().out


def test_predict_subprocess_bad_out_is_one_line_without_traceback(tmp_path):
    existing = tmp_path / "file"
    existing.write_text("x")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, "-m", "acfnet", *_predict(tmp_path, out=str(existing))],
                          capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and proc.stderr.count("\n") == 1 and "--out" in proc.stderr


def test_ctrl_c_exits_130_with_one_line(monkeypatch, capsys):
    import acfnet.config

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(acfnet.config, "load_config", interrupted)
    assert main(["train", "smoke"]) == 130
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.strip() == "interrupted (Ctrl+C)"


def test_os_errors_are_one_line(monkeypatch, capsys, tmp_path):
    import acfnet.config

    def disk_full(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(acfnet.config, "load_config", disk_full)
    assert main(["train", "smoke"]) == 2
    assert "No space left on device" in _error_line(capsys)


def test_unknown_nested_override_on_the_cli_names_the_override(capsys):
    assert main(["train", "smoke", "train.bogus.x=1"]) == 2
    line = _error_line(capsys)
    assert "(in command-line override 'train.bogus.x=1')" in line and "smoke.yaml" not in line


def test_bad_tracking_uri_fails_before_training(capsys, tmp_path):
    assert main(["train", "smoke", "tracking.tracking_uri=notauri", "--out", str(tmp_path / "run")]) == 2
    line = _error_line(capsys)
    assert "tracking.tracking_uri" in line and "'notauri'" in line and "sqlite:///" in line
    assert not (tmp_path / "run").exists()
