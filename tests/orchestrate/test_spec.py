"""Sweep file schema: every kind of bad file gives its message (key path + file) and starts nothing."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import yaml

from orchestrate.spec import (
    SweepError,
    expand_trials,
    format_override,
    load_sweep,
    trial_id_for,
)

GOOD = {
    "name": "toy",
    "base": "base.yaml",
    "overrides": {"loss.s": 0, "data.root": "data/here"},
    "grid": {"loss.sigma": [0.8, 1.2], "loss.alpha": [0, 5]},
    "zip": {"model.backbone": ["psmnet", "gcnet"], "model.variant": ["baseline", "adaptive"]},
    "seeds": [0, 1],
    "metric": {"name": "val/epe", "mode": "min"},
    "resources": {"cpu": 1, "gpu": 0.5},
    "retries": 1,
    "checkpoint": {"keep": 2, "every": 5},
    "smoke": {"overrides": {"train.max_steps": 2}, "grid": {"loss.sigma": [1.2]}, "seeds": [0]},
}


def write_sweep(tmp_path: Path, data: dict | str, name: str = "sweep.yaml") -> Path:
    (tmp_path / "base.yaml").write_text("train: {max_steps: 10}\n")
    path = tmp_path / name
    path.write_text(data if isinstance(data, str) else yaml.safe_dump(data))
    return path


def with_change(**changes):
    data = yaml.safe_load(yaml.safe_dump(GOOD))
    for key, value in changes.items():
        if value is ...:
            data.pop(key, None)
        else:
            data[key] = value
    return data


def test_good_file_expands_and_makes_paths_absolute(tmp_path):
    spec = load_sweep(write_sweep(tmp_path, GOOD))
    trials = expand_trials(spec)
    assert len(trials) == 2 * 2 * 2 * 2  # sigma × alpha × zip(2) × seeds
    assert spec.base == (tmp_path / "base.yaml").resolve()
    assert spec.storage == (tmp_path / "runs" / "toy").resolve()
    assert spec.mlflow.tracking_uri == f"sqlite:///{spec.storage / 'mlflow.db'}"
    assert spec.overrides["data.root"] == str((tmp_path / "data" / "here").resolve())
    assert all(t.out_dir.is_absolute() and t.out_dir.parent == spec.trials_dir for t in trials)
    assert len({t.trial_id for t in trials}) == len(trials)
    # zip keys vary together: never a psmnet/adaptive or gcnet/baseline combination
    pairs = {(t.point["model.backbone"], t.point["model.variant"]) for t in trials}
    assert pairs == {("psmnet", "baseline"), ("gcnet", "adaptive")}
    assert all(t.overrides["train.checkpoint_every"] == 5 for t in trials)


def test_smoke_section_narrows_grid_and_moves_storage(tmp_path):
    spec = load_sweep(write_sweep(tmp_path, GOOD), smoke=True)
    trials = expand_trials(spec)
    assert len(trials) == 1 * 2 * 2 * 1
    assert spec.storage.name == "toy-smoke"
    assert spec.mlflow.experiment == "acfnet-toy-smoke"
    assert all(t.overrides["train.max_steps"] == 2 for t in trials)


def test_trial_ids_are_stable_and_position_independent():
    a = trial_id_for({"loss.sigma": 1.2, "model.variant": "uniform"}, 3)
    assert a == "sigma=1.2_variant=uniform_seed=3"
    assert trial_id_for({"loss.sigma": 1.2, "model.variant": "uniform"}, 3) == a
    long = trial_id_for({f"a.k{i}": "x" * 20 for i in range(6)}, 0)
    assert len(long) <= 80


def test_format_override_round_trips_through_yaml():
    for value in (1.2, 0, "uniform", [0.5, 0.7, 1.0], None, True, "1e-3"):
        text = format_override("k", value)
        assert yaml.safe_load(text.split("=", 1)[1]) == value


BAD_CASES = [
    ("name", with_change(name="bad name!"), "name"),
    ("missing base", with_change(base=...), "base"),
    ("unknown base", with_change(base="nope.yaml"), "base"),
    ("unknown top key", with_change(gird={"a.b": [1]}), "gird"),
    ("grid not list", with_change(grid={"loss.sigma": 1.2}), "grid.loss.sigma"),
    ("grid empty", with_change(grid={"loss.sigma": []}), "grid.loss.sigma"),
    ("grid bad key", with_change(grid={"loss..sigma": [1]}), "grid"),
    ("grid dup", with_change(grid={"loss.sigma": [1.2, 1.2]}), "grid.loss.sigma[1]"),
    ("grid nested value", with_change(grid={"loss.sigma": [{"a": 1}]}), "grid.loss.sigma[0]"),
    ("zip unequal", with_change(zip={"model.backbone": ["a", "b"], "model.variant": ["x"]}), "zip"),
    ("key twice", with_change(zip={"loss.sigma": [1, 2]}), "zip"),
    ("zip group not a mapping", with_change(zip=[{"model.backbone": ["a", "b"]}, 5]), "zip[1]"),
    ("zip group empty", with_change(zip=[{}]), "zip[0]"),
    ("zip key not text", with_change(zip={1: ["a", "b"]}), "zip.1"),
    ("overrides not a mapping", with_change(overrides=["loss.sigma=1"]), "overrides"),
    ("grid key not dotted", with_change(grid={"loss sigma": [1, 2]}), "grid.loss sigma"),
    ("reserved key", with_change(overrides={"train.seed": 3}), "overrides.train.seed"),
    ("seeds", with_change(seeds=[0, -1]), "seeds"),
    ("seeds dup", with_change(seeds=[1, 1]), "seeds"),
    ("seed item negative", with_change(seeds=[0, 1, -1]), "seeds[2]"),
    ("seed not a number", with_change(seeds=[0, "x"]), "seeds[1]"),
    ("override value nested", with_change(overrides={"loss.sigma": {"a": 1}}), "overrides.loss.sigma"),
    ("zip value nested", with_change(zip={"model.variant": ["a", {"b": 1}]}), "zip.model.variant[1]"),
    ("metric missing", with_change(metric=...), "metric"),
    ("metric mode", with_change(metric={"name": "val/epe", "mode": "lowest"}), "metric.mode"),
    ("metric unknown", with_change(metric={"name": "val/epe", "goal": "min"}), "metric.goal"),
    ("cpu", with_change(resources={"cpu": 0}), "resources.cpu"),
    ("gpu frac > 1", with_change(resources={"gpu": 1.5}), "resources.gpu"),
    ("workers", with_change(resources={"workers": 0}), "resources.workers"),
    ("workers frac gpu", with_change(resources={"workers": 2, "gpu": 0.5}), "resources.gpu"),
    ("resources unknown", with_change(resources={"gpus": 1}), "resources.gpus"),
    ("retries", with_change(retries=-1), "retries"),
    ("checkpoint keep", with_change(checkpoint={"keep": 0}), "checkpoint.keep"),
    ("mlflow uri", with_change(mlflow={"tracking_uri": "just/a/path"}), "mlflow.tracking_uri"),
    ("mlflow uri empty", with_change(mlflow={"tracking_uri": ""}), "mlflow.tracking_uri"),
    ("smoke unknown", with_change(smoke={"grids": {}}), "smoke.grids"),
    ("smoke new axis", with_change(smoke={"grid": {"loss.eps": [1]}}), "smoke.grid.loss.eps"),
    ("smoke base", with_change(smoke={"base": "missing.yaml"}), "smoke.base"),
]


@pytest.mark.parametrize(("label", "data", "key"), BAD_CASES, ids=[c[0] for c in BAD_CASES])
def test_bad_sweep_files_name_key_and_file(tmp_path, label, data, key):
    path = write_sweep(tmp_path, data)
    with pytest.raises(SweepError) as info:
        spec = load_sweep(path, smoke=label.startswith("smoke"))
        expand_trials(spec)
    assert info.value.key.startswith(key), (label, str(info.value))
    assert str(path) in str(info.value)


@pytest.mark.parametrize(("change", "message"), [
    ({"grid": {"loss.sigma": [1.2, 0.8, 1.2]}},
     "grid.loss.sigma[2] (in {path}): value 1.2 repeats grid.loss.sigma[0]; each grid value once (use 'seeds' for "
     "repetitions)"),
    ({"zip": {"model.backbone": ["a", "a"], "model.variant": ["x", "x"]}},
     "zip[1] (in {path}): value ['a', 'x'] repeats zip[0]; each grid value once (use 'seeds' for repetitions)"),
    ({"zip": [{"model.variant": ["x", "y"]}, {"model.backbone": ["a", "a"]}]},
     "zip[1][1] (in {path}): value ['a'] repeats zip[1][0]; each grid value once (use 'seeds' for repetitions)"),
], ids=["grid", "zip", "zip group of one key"])
def test_a_repeated_grid_value_or_zip_row_is_named_with_its_first_position(tmp_path, change, message):
    path = write_sweep(tmp_path, with_change(**change))
    with pytest.raises(SweepError) as info:
        load_sweep(path)
    assert str(info.value) == message.format(path=path)


def test_not_yaml_and_not_mapping(tmp_path):
    with pytest.raises(SweepError, match="not valid YAML"):
        load_sweep(write_sweep(tmp_path, "name: [unclosed\n"))
    with pytest.raises(SweepError, match="mapping at the top level"):
        load_sweep(write_sweep(tmp_path, "- a\n- b\n"))
    with pytest.raises(SweepError, match="not found"):
        load_sweep(tmp_path / "absent.yaml")


def test_cli_bad_file_exits_2_without_ray(tmp_path):
    path = write_sweep(tmp_path, with_change(metric={"name": "val/epe", "mode": "up"}))
    code = textwrap.dedent(f"""
        import sys
        from orchestrate.sweep import main
        rc = main([{str(path)!r}, "--dry-run"])
        assert "ray" not in sys.modules and "mlflow" not in sys.modules, "started something"
        sys.exit(rc)
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert "metric.mode" in proc.stderr and str(path) in proc.stderr
    assert not (tmp_path / "runs").exists()


SWEEPS = sorted((Path(__file__).resolve().parents[2] / "sweeps").glob("*.yaml"))


@pytest.mark.parametrize("path", SWEEPS, ids=[p.stem for p in SWEEPS])
def test_shipped_sweeps_validate_every_trial(path, capsys):
    from orchestrate.sweep import main

    assert main([str(path), "--smoke", "--dry-run"]) == 0
    out = capsys.readouterr().out
    spec = load_sweep(path, smoke=True)
    n = len(expand_trials(spec))
    assert f"{n} trials" in out and out.count("train.seed=") == n
    assert spec.metric.name == "val/epe" and spec.metric.mode == "min"
    smoke_base = "synthetic_study.yaml" if path.stem == "cpu_study" else "smoke.yaml"  # the study: its own, tiny
    assert spec.storage.name.endswith("-smoke") and spec.base.name == smoke_base and smoke_base in out
    from orchestrate.spec import resolve_trial_configs

    for item in resolve_trial_configs(spec, expand_trials(spec), check_data=False):
        flat = item.flat  # the shared smoke budget (acfnet/configs/smoke.yaml), not the real sweep's
        assert flat["data.dataset"] == "synthetic" and flat["train.device"] == "cpu", item.plan.trial_id
        assert flat["train.num_threads"] == "1" and int(flat["train.max_steps"]) <= 1000
        assert 0 < int(flat["train.checkpoint_every"]) < int(flat["train.max_steps"])  # not the real 'every'
        if flat["model.backbone"] == "gcnet":
            assert flat["model.gcnet_res_blocks"] == "1"  # the tiny GC-Net, not the paper's 8 blocks


def test_smoke_base_brings_its_own_checkpoint_interval(tmp_path):
    (tmp_path / "tiny.yaml").write_text("train: {max_steps: 40, checkpoint_every: 10}\n")
    path = write_sweep(tmp_path, {**GOOD, "checkpoint": {"keep": 3, "every": 5000},
                                  "smoke": {"base": "tiny.yaml"}})
    assert load_sweep(path).checkpoint.every == 5000
    smoke = load_sweep(path, smoke=True)
    assert smoke.checkpoint.every is None and smoke.checkpoint.keep == 3
    assert all("train.checkpoint_every" not in t.overrides for t in expand_trials(smoke))
    path = write_sweep(tmp_path, {**GOOD, "checkpoint": {"every": 5000},
                                  "smoke": {"base": "tiny.yaml", "checkpoint": {"every": 20}}})
    assert {t.overrides["train.checkpoint_every"] for t in expand_trials(load_sweep(path, smoke=True))} == {20}


def test_paper_setting_fails_at_once_without_the_dataset(capsys):
    from orchestrate.sweep import main

    sigma = next(p for p in SWEEPS if p.stem == "sigma")
    spec = load_sweep(sigma)
    assert [a.values for a in spec.axes] == [((0.8,), (1.0,), (1.2,), (1.5,), (2.0,))]
    assert spec.overrides["loss.s"] == 0
    root = Path("data/sceneflow").resolve()
    if root.exists():
        pytest.skip("a Scene Flow copy is present")
    assert main([str(sigma)]) == 2  # the real run; a dry run lists the plan and warns (test_sweep_notices.py)
    err = capsys.readouterr().err
    assert str(root) in err and "data.root" in err and "--smoke" in err


def test_bad_grid_value_fails_naming_trial_and_key(tmp_path):
    from orchestrate.spec import resolve_trial_configs
    from tests.orchestrate.conftest import write_tiny_sweep

    path = write_tiny_sweep(tmp_path, grid={"loss.sigma": [1.2, -1.0]})
    spec = load_sweep(path)
    with pytest.raises(SweepError) as info:
        resolve_trial_configs(spec, expand_trials(spec))
    text = str(info.value)
    assert "sigma=-1_seed=0" in text and "loss.sigma" in text and str(path) in text


def test_ui_command_is_bound_to_localhost(tmp_path, capsys):
    from orchestrate.ui import main as ui_main

    path = write_sweep(tmp_path, GOOD)
    assert ui_main([str(path)]) == 2  # nothing has run yet
    assert "run the sweep first" in capsys.readouterr().err
    storage = tmp_path / "runs" / "toy"
    storage.mkdir(parents=True)
    (storage / "mlflow.db").write_bytes(b"")
    assert ui_main([str(storage), "--print-command", "--port", "0"]) == 0
    cmd = capsys.readouterr().out
    assert f"--backend-store-uri sqlite:///{storage.resolve()}/mlflow.db" in cmd and "--host 127.0.0.1" in cmd


def test_retries_default_to_two_and_a_smoke_section_without_them_keeps_the_sweeps(tmp_path):
    spec = load_sweep(write_sweep(tmp_path, with_change(retries=..., smoke={"seeds": [0]})), smoke=True)
    assert spec.retries == 2
    assert load_sweep(write_sweep(tmp_path, with_change(retries=0, smoke={"seeds": [0]})), smoke=True).retries == 0
    path = write_sweep(tmp_path, with_change(smoke={"retries": 0}))
    assert load_sweep(path).retries == GOOD["retries"] == 1 and load_sweep(path, smoke=True).retries == 0


def test_trial_ids_up_to_80_characters_stay_readable_and_longer_ones_end_in_a_hash() -> None:
    def point(length: int) -> dict[str, str]:  # "sigma=" + value + "_seed=0" is `length` characters
        return {"loss.sigma": "x" * (length - len("sigma=_seed=0"))}

    assert trial_id_for(point(80), 0) == f"sigma={'x' * 67}_seed=0"
    long_id = trial_id_for(point(81), 0)
    assert len(long_id) == 79 and long_id.startswith(f"sigma={'x' * 64}-")
    assert long_id != trial_id_for({"loss.sigma": "x" * 68 + "y"}, 0)  # the hash tells them apart
