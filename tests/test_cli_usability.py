"""Issue #14, commands that say what they do: overrides anywhere on the line (3), a changed config refused on
resume (4), validations and a human summary from ``train`` (5), help texts, examples and "did you mean" (10)."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

import pytest

from acfnet.__main__ import build_parser, main, parse_args
from acfnet.config import shipped_configs
from tests.test_cli import TINY, _checkpoint

SUBCOMMANDS = ["train", "evaluate", "predict", "kitti-submit", "convert-psmnet"]


@pytest.fixture(autouse=True)
def _one_torch_thread(one_torch_thread):
    """Every test here runs with one torch thread (tests/conftest.py)."""


@pytest.mark.parametrize(("argv", "overrides"), [
    (["train", "smoke", "a.b=1", "--out", "o", "train.lr=0.01", "--fresh", "c=3"], ["a.b=1", "train.lr=0.01", "c=3"]),
    (["evaluate", "smoke", "--checkpoint", "c.pt", "eval.max_samples=2", "--split", "val"], ["eval.max_samples=2"]),
    (["kitti-submit", "k", "--checkpoint", "c.pt", "--out", "o", "data.root=/d", "--no-zip"], ["data.root=/d"]),
])
def test_overrides_are_accepted_after_options_in_command_line_order(argv, overrides):
    args = parse_args(build_parser(), argv)
    assert args.overrides == overrides


def test_positionals_after_options_and_stray_words_refused(capsys):
    args = parse_args(build_parser(), ["predict", "--checkpoint", "c.pt", "l.png", "--out", "o", "r.png"])
    assert (args.left, args.right, args.out) == ("l.png", "r.png", "o")
    args = parse_args(build_parser(), ["convert-psmnet", "--max-disp", "96", "in.tar", "out.pt"])
    assert (args.src, args.dst, args.max_disp) == ("in.tar", "out.pt", 96)
    for argv in (["predict", "--checkpoint", "c", "l", "r", "--out", "o", "model.max_disp=8"],
                 ["train", "smoke", "--out", "o", "--bogus"], ["train", "smoke", "--out", "o", "word"]):
        with pytest.raises(SystemExit) as exit_info:
            parse_args(build_parser(), argv)
        assert exit_info.value.code == 2 and "unrecognized arguments" in capsys.readouterr().err


def test_a_word_without_equals_among_the_overrides_is_one_config_error(capsys):
    """The override parser (acfnet.config.parse_override) is the one check of ``key=value``: the CLI says so in
    one line naming the word, the command line and the form to write."""
    assert main(["train", "synthetic_acfnet_adaptive", "train.max_steps=1", "oops"]) == 2
    err = capsys.readouterr().err
    assert "error: oops (in command line): override 'oops' must look like key.sub=value (e.g. train.lr=5e-4)" in err


def test_evaluate_with_an_override_after_the_checkpoint_runs(tmp_path, capsys):
    _, _, ckpt = _checkpoint(tmp_path)
    argv = ["evaluate", "synthetic_acfnet_adaptive", *TINY, "--checkpoint", str(ckpt), "eval.max_samples=1",
            "--out", str(tmp_path / "ev"), "--json"]
    assert main(argv) == 0
    assert json.loads(capsys.readouterr().out)["num_images"] == 1


def test_every_argument_of_every_subcommand_has_help_and_each_help_an_example_and_the_configs():
    parser = build_parser()
    subparsers = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    assert set(SUBCOMMANDS) <= set(subparsers.choices)
    names = [p.stem for p in shipped_configs()]
    for name, sub in subparsers.choices.items():
        for action in sub._actions:
            assert action.help and action.help != argparse.SUPPRESS, (name, action.dest)
        text = sub.format_help()
        assert f"python -m acfnet {name if name != 'convert' else 'convert-psmnet'} " in text, name
        if "config" in {a.dest for a in sub._actions}:
            assert all(config in text for config in names), name


def test_bench_help_exits_0():
    proc = subprocess.run([sys.executable, "-m", "acfnet.bench", "--help"], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0 and "losses" in proc.stdout


def test_a_misspelled_config_gets_did_you_mean(capsys):
    assert main(["train", "synthetic_acfnet_adaptve"]) == 2
    err = capsys.readouterr().err
    assert "(did you mean 'synthetic_acfnet_adaptive'?)" in err and "sceneflow_psmnet" in err


def test_train_prints_validations_a_summary_and_refuses_a_changed_config(tmp_path, capsys):
    out = tmp_path / "run"
    args = ["train", "synthetic_psmnet", *TINY, "train.max_steps=2", "train.eval_every=1", "train.progress=true",
            "eval.max_samples=1", "--out", str(out)]
    assert main([*args, f"tracking.tracking_uri=sqlite:///{tmp_path}/mlflow.db", "tracking.enabled=true"]) == 0
    printed = capsys.readouterr().out
    assert "step 1/2 validation: EPE " in printed and " px, bad-1 " in printed and "step 2/2 validation" in printed
    assert f"trained synthetic_psmnet to step 2 in {out}" in printed and "best epe: " in printed
    run_id = json.loads((out / "tracking.json").read_text())["run_id"]
    assert f"MLflow: sqlite:///{tmp_path}/mlflow.db run {run_id}" in printed
    assert str(out / "checkpoints" / "step-00000002.pt") in printed
    # A changed config is refused, naming the keys (old → new) and the ways out; nothing is changed.
    before = sorted(p.name for p in (out / "checkpoints").iterdir())
    assert main([*args, "train.lr=0.01", "loss.sigma=2.0"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: loss.sigma, train.lr") and "loss.sigma: 1.2 → 2.0; train.lr: 0.001 → 0.01" in err
    assert "--out DIR" in err and "--fresh" in err
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == before
    assert main([*args, "model.variant=adaptive"]) == 2
    err = capsys.readouterr().err
    assert "model.variant: baseline → adaptive" in err and "--out DIR" in err and "--fresh" in err
    (out / "config.yaml").unlink()  # without the run's config, the weights are what disagrees: same ways out
    assert main([*args, "model.variant=adaptive"]) == 2
    err = capsys.readouterr().err
    assert "does not match the model architecture" in err and "--out DIR" in err and "--fresh" in err
    (out / "config.yaml").unlink()
    # Keys that change where / how long it runs may differ; --json gives the machine-readable result.
    assert main([*args, "train.max_steps=3", "train.progress=false", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["steps"] == 3
    assert main([*args, "train.lr=0.01", "--fresh"]) == 0
