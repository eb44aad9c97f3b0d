"""The shared schema layer (acfnet/schema.py): pydantic converts configs and sweep files, one translator names
the key, the source and the fix."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from acfnet.config import TrackingConfig, TrainConfig, from_dict, load_config
from acfnet.data.config import DataConfig
from acfnet.errors import ConfigError
from acfnet.objective.config import LossConfig
from acfnet.schema import Sources, check_fields, convert, translate
from orchestrate.spec import SweepError, load_sweep
from tests.orchestrate.conftest import write_tiny_sweep

ROOT = Path(__file__).resolve().parents[1]


@dataclass
class Leaf:
    flag: bool = False
    count: int = 1
    ratio: float = 0.5
    pair: tuple[int, int] = (1, 2)


@dataclass
class Tree:
    leaf: Leaf = field(default_factory=Leaf)
    tags: dict[str, str] = field(default_factory=dict)


def test_an_item_of_a_list_names_the_override_that_gave_the_list():
    """data.crop[1] came with the override data.crop=[...]: the error names it, not the base file."""
    with pytest.raises(ConfigError) as info:
        load_config("synthetic_psmnet", ["train.lr_milestones=[a]"])
    assert info.value.key == "train.lr_milestones[0]"
    assert info.value.source == "command-line override 'train.lr_milestones=[a]'"
    sources = Sources("base.yaml")
    sources.by_key["data.crop"] = "override"
    assert sources.of("data.crop[1]") == "override" and sources.of("data.root") == "base.yaml"


def test_a_short_fixed_length_list_says_how_many_values():
    with pytest.raises(ConfigError, match=r"expected a list of 4 values, got \[1, 2\]") as info:
        load_config("synthetic_psmnet", ["model.res_blocks=[1,2]"])
    assert info.value.key == "model.res_blocks" and "command-line override" in str(info.value)


def test_numbers_written_as_text_are_numbers_and_fractions_are_not_integers():
    assert load_config("synthetic_psmnet", ["train.epochs=1e2"]).train.epochs == 100
    with pytest.raises(ConfigError, match=r"expected an integer, got 1\.5"):
        load_config("synthetic_psmnet", ["train.epochs=1.5e0"])


@settings(max_examples=40, deadline=None)
@given(st.integers(-5, 5))
def test_an_integer_is_never_a_boolean(number):
    with pytest.raises(ConfigError, match="expected true or false") as info:
        convert(Tree, {"leaf": {"flag": number}}, sources=Sources("t.yaml"))
    assert info.value.key == "leaf.flag" and info.value.source == "t.yaml"


@settings(max_examples=10, deadline=None)
@given(st.booleans(), st.sampled_from(["count", "ratio"]))
def test_a_boolean_is_never_a_number(flag, name):
    with pytest.raises(ConfigError, match=r"expected (an integer|a number), got (True|False) \(bool\)") as info:
        convert(Tree, {"leaf": {name: flag}}, sources=Sources("t.yaml"))
    assert info.value.key == f"leaf.{name}"


def test_tag_values_become_text():
    tree = convert(Tree, {"tags": {"seed": 3, "on": True}})
    assert tree.tags == {"seed": "3", "on": "true"}


def test_sweep_files_get_the_same_translation_as_configs(tmp_path):
    """One translator: an unknown key in a sweep file gets the config loader's 'did you mean' and key list."""
    path = write_tiny_sweep(tmp_path, resources={"gpus": 1})
    with pytest.raises(SweepError) as info:
        load_sweep(path)
    text = str(info.value)
    assert info.value.key == "resources.gpus" and str(path) in text
    assert "unknown key in resources (did you mean 'gpu'?); valid keys: cpu, gpu, workers" in text
    with pytest.raises(ConfigError) as config_info:
        from_dict(TrainConfig, {"bacth_size": 2}, prefix="train", source="x.yaml")
    assert "unknown key in train (did you mean 'batch_size'?); valid keys: epochs" in str(config_info.value)


@pytest.mark.parametrize(("fields", "key", "fragment"), [
    ({"max_trials": 0}, "max_trials", "expected an integer >= 1 (or null), got 0"),
    ({"checkpoint": {"keep": 2, "every": 0}}, "checkpoint.every", "expected an integer >= 1 (or null), got 0"),
    ({"resources": {"cpu": 0}}, "resources.cpu", "expected a number > 0, got 0"),
    ({"retries": True}, "retries", "expected an integer, got True"),
    ({"metric": 5}, "metric", "expected a mapping of MetricSpec fields"),
])
def test_sweep_bounds_and_types_say_the_fix(tmp_path, fields, key, fragment):
    with pytest.raises(SweepError) as info:
        load_sweep(write_tiny_sweep(tmp_path, **fields))
    assert info.value.key == key and fragment in str(info.value)


def test_a_missing_sweep_key_says_what_to_write(tmp_path):
    path = write_tiny_sweep(tmp_path)
    path.write_text("name: x\nbase: base.yaml\n")
    with pytest.raises(SweepError, match=r"metric .*required key is missing; e\.g\. 'metric: \{name: val/epe"):
        load_sweep(path)


def test_translate_takes_the_first_pydantic_error():
    from pydantic import TypeAdapter, ValidationError

    with pytest.raises(ValidationError) as info:
        TypeAdapter(Leaf).validate_python({"count": "x", "ratio": "y"})
    error = translate(info.value, Leaf, prefix="leaf", sources=Sources("f.yaml"))
    assert isinstance(error, ConfigError) and error.key == "leaf.count" and error.source == "f.yaml"


def test_importing_the_config_module_does_not_import_pydantic():
    """pydantic is imported when the first schema is built, so ``import acfnet.config`` stays cheap."""
    code = "import sys, acfnet.config, acfnet.schema; print('pydantic' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True,
                         env={"PYTHONPATH": str(ROOT), "PATH": ""})
    assert out.stdout.strip() == "False"


def test_a_wrong_mapping_key_is_reported_as_a_wrong_key():
    """``true: 1`` under a mapping of names: the key is what is wrong (a string expected), not its value."""
    with pytest.raises(ConfigError, match=r"expected a string, got True \(bool\)") as info:
        convert(Tree, {"tags": {True: "x"}}, sources=Sources("t.yaml"))
    assert info.value.key.startswith("tags.") and "[key]" not in info.value.key


@pytest.mark.parametrize(("section", "key", "fragment"), [
    (TrainConfig(epochs=1, batch_size=0), "train.batch_size", "expected an integer >= 1, got 0"),
    (TrainConfig(epochs=1, lr_gamma=1.5), "train.lr_gamma", "expected a number > 0 and <= 1, got 1.5"),
    (TrainConfig(epochs=1, lr=float("inf")), "train.lr", "< inf"),
    (TrainConfig(epochs=1, lr_milestones=(2, 0)), "train.lr_milestones[1]", ">= 1, got 0"),
    (TrainConfig(epochs=1, optimizer="sgd"), "train.optimizer", "must be one of 'rmsprop', 'adam', got 'sgd'"),
    # values the conversion would change are refused in code: no numbers as text, no mapping for a section
    (TrainConfig(epochs=1, batch_size="3"), "train.batch_size", "expected an integer, got '3' (str)"),
    (TrainConfig(epochs=1, batch_size=3.0), "train.batch_size", "expected an integer, got 3.0 (float)"),
    (TrackingConfig(tags={"seed": 3}), "tracking.tags.seed", "expected a string, got 3 (int)"),
    (DataConfig(synthetic={"height": 32}), "data.synthetic", "expected a SyntheticConfig, got {'height': 32}"),
    (DataConfig(crop=("16", 32)), "data.crop[0]", "expected an integer, got '16' (str)"),
])
def test_validate_checks_the_field_types_of_a_section_built_in_code(section, key, fragment):
    """validate() applies the bounds and choices of the field types (acfnet.schema.check_fields) to values set
    in code, as the schema does to YAML; a ConfigError names the dotted key and the fix."""
    with pytest.raises(ConfigError) as info:
        section.validate()
    assert info.value.key == key and fragment in str(info.value)


def test_check_fields_accepts_what_the_schema_leaves_unchanged():
    """An int for a float, a list for a tuple and NaN where no bound refuses it are no change."""
    check_fields(TrainConfig(epochs=1, lr=1, lr_milestones=[1]), "train")
    check_fields(LossConfig(sigma=float("nan")), "loss")  # sigma's own rules are LossConfig.validate's
    check_fields(DataConfig(crop=[16, 32]), "data")
    with pytest.raises(ConfigError, match="finite"):
        LossConfig(sigma=float("nan")).validate()


_CODE_VALUES = st.one_of(st.integers(-2, 40), st.floats(allow_nan=True), st.booleans(), st.none(),
                         st.sampled_from(["3", "", "adam", "min", "fp16", "cpu"]))


@settings(max_examples=60, deadline=None)
@given(values=st.dictionaries(st.sampled_from(["epochs", "batch_size", "lr", "lr_gamma", "optimizer", "seed",
                                                "grad_clip", "best_mode", "precision", "num_threads"]),
                              _CODE_VALUES, max_size=4))
def test_validate_in_code_says_what_loading_the_same_values_says(values):
    """TrainConfig(**values).validate() and from_dict(TrainConfig, values) agree: both pass, or both raise the
    same key and message; only a value the conversion changes ("3" or 3.0 for an integer) is refused in code
    (first, naming its key) where loading accepts it."""
    values = {"epochs": 1, **values}

    def error_of(build):
        try:
            build()
        except ConfigError as exc:
            return exc.key, str(exc)
        return None

    loaded = error_of(lambda: from_dict(TrainConfig, values, prefix="train"))
    in_code = error_of(lambda: TrainConfig(**values).validate())
    try:
        converted = convert(TrainConfig, values, prefix="train", validate=False)
    except ConfigError:
        converted = None  # the schema refuses a value: both ways say so in the same words
    changed = converted is not None and (converted != TrainConfig(**values) or any(
        type(getattr(converted, k)) is not type(v) and not (type(v) is int and type(getattr(converted, k)) is float)
        for k, v in values.items()))
    if changed:
        assert in_code is not None and in_code[0] in {f"train.{k}" for k in values} and "expected" in in_code[1]
    else:
        assert in_code == loaded
