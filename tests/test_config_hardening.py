"""Issue #12, configs: duplicate keys, alias bombs, errors that name the right source, the tracking URI."""

from __future__ import annotations

import re
import time
from pathlib import Path

import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from acfnet.config import TrackingConfig, load_config, parse_override
from acfnet.errors import ConfigError
from acfnet.yaml_io import MAX_DEPTH, MAX_NODES, load_yaml
from tests.fuzz_yaml_inputs import BOMB

ROOT = Path(__file__).resolve().parents[1]


def _write(tmp_path: Path, text: str, name: str = "exp.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


# ------------------------------------------------------------------------------------------ the YAML loader


def test_every_yaml_read_of_the_project_goes_through_the_strict_loader():
    """No yaml.safe_load / yaml.load(...) outside acfnet/yaml_io.py (writers, safe_dump, are fine)."""
    offenders = []
    for folder in ("acfnet", "orchestrate", "scripts"):
        for path in (ROOT / folder).rglob("*.py"):
            if path.name == "yaml_io.py":
                continue
            text = path.read_text(encoding="utf-8")
            for match in re.finditer(r"yaml\.(safe_load|load|full_load|unsafe_load|load_all|safe_load_all)\(", text):
                offenders.append(f"{path.relative_to(ROOT)}: {match.group(0)}")
    assert not offenders, offenders


def test_duplicate_key_in_a_config_file_names_the_key_the_lines_and_the_file(tmp_path):
    path = _write(tmp_path, "base: smoke.yaml\ntrain:\n  lr: 0.001\n  batch_size: 2\n  lr: 0.01\n")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    text = str(info.value)
    assert info.value.key == "train.lr" and str(path) in text
    assert "duplicate key 'lr' at line 5 (first at line 3)" in text


def test_duplicate_top_level_section_is_refused(tmp_path):
    path = _write(tmp_path, "base: smoke.yaml\ntrain: {lr: 0.001}\neval: {split: val}\ntrain: {batch_size: 1}\n")
    with pytest.raises(ConfigError, match=r"duplicate key 'train' at line 4 \(first at line 2\)"):
        load_config(path)


def test_merge_keys_may_still_be_overridden():
    """YAML's merge key (<<) is how one overrides on purpose: not a duplicate."""
    data = load_yaml("defaults: &d {lr: 1, batch_size: 2}\ntrain:\n  <<: *d\n  lr: 5\n", "x.yaml")
    assert data["train"] == {"lr": 5, "batch_size": 2}


def test_alias_bomb_in_a_config_file_is_refused_quickly(tmp_path):
    """9 levels of 9 aliases: 9^9 = 387 million strings if expanded; refused from the node graph."""
    path = _write(tmp_path, "base: smoke.yaml\n" + BOMB)
    assert len(path.read_bytes()) < 600
    start = time.perf_counter()
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert time.perf_counter() - start < 2.0
    assert f"expands to more than {MAX_NODES:,} values" in str(info.value) and str(path) in str(info.value)
    assert info.value.key.startswith("bomb")


def test_aliases_of_ordinary_size_still_work():
    data = load_yaml("a: &a [1, 2, 3]\nb: *a\nc: *a\n", "x.yaml")
    assert data == {"a": [1, 2, 3], "b": [1, 2, 3], "c": [1, 2, 3]}


@pytest.mark.parametrize(
    ("text", "key", "message"),
    [
        ("a: &r [1, *r]\n", "a[1]", "recursive alias at line 1"),
        ("deep: " + "[" * (MAX_DEPTH + 5) + "]" * (MAX_DEPTH + 5) + "\n", "deep", f"nested deeper than {MAX_DEPTH}"),
        ("x: " + "7" * 5000 + "\n", "<yaml>", "cannot build the value '7777"),
        ("x: !!timestamp abc\n", "<yaml>", "cannot build the value 'abc' as tag:yaml.org,2002:timestamp"),
        ("x: !!bool maybe\n", "<yaml>", "cannot build the value 'maybe' as tag:yaml.org,2002:bool"),
        ("x: !!int ''\n", "<yaml>", "at line 1, column 4: cannot build the value ''"),
        ("x: !!python/object/apply:os.system ['true']\n", "<yaml>", "could not determine a constructor"),
        ("a: 1\nb: [unclosed\n", "<yaml>", "invalid YAML at line 3"),
    ],
    ids=["recursive", "deep", "huge-int", "bad-timestamp", "bad-bool", "empty-int", "python-tag", "syntax"],
)
def test_loader_refuses_with_a_config_error(text, key, message):
    with pytest.raises(ConfigError) as info:
        load_yaml(text, "f.yaml")
    assert info.value.key.startswith(key), str(info.value)
    assert message in str(info.value) and "(in f.yaml)" in str(info.value)


def test_deep_nesting_is_refused():
    """3000 levels: the parser's own recursion gives out; still one ConfigError (the fuzzer stays shallower)."""
    with pytest.raises(ConfigError, match=r"nested too deeply|nested deeper"):
        load_yaml("x: " + "[" * 3000 + "]" * 3000, "f.yaml")


def test_duplicate_key_in_an_override_value_is_refused():
    with pytest.raises(ConfigError) as info:
        parse_override("tracking.tags={a: 1, a: 2}")
    assert info.value.key == "tracking.tags.a"
    assert "command-line override 'tracking.tags={a: 1, a: 2}'" in str(info.value)
    assert "duplicate key 'a'" in str(info.value)


def test_unparsable_override_keeps_its_message():
    with pytest.raises(ConfigError) as info:
        parse_override("data.crop=[1,")
    assert "cannot parse the value '[1,' as YAML" in str(info.value) and "command-line override" in str(info.value)


# ------------------------------------------------------------------------------------ who gets the blame


@pytest.mark.parametrize("override", ["train.bogus.x=1", "bogus.x=1", "train.bogus=1"])
def test_unknown_key_from_the_command_line_blames_the_override_not_the_file(override):
    with pytest.raises(ConfigError) as info:
        load_config("smoke", [override])
    text = str(info.value)
    assert f"(in command-line override {override!r})" in text, text
    assert "smoke.yaml" not in text


def test_did_you_mean_is_kept():
    with pytest.raises(ConfigError, match=r"did you mean 'batch_size'\?"):
        load_config("smoke", ["train.bacth_size=2"])


def test_override_origins_replace_command_line_in_messages():
    origin = "sweeps/x.yaml, grid.loss.sigma"
    with pytest.raises(ConfigError) as info:
        load_config("smoke", ["loss.sigma=-1"], override_origins={"loss.sigma": origin})
    assert f"(in {origin})" in str(info.value) and "command-line" not in str(info.value)
    with pytest.raises(ConfigError) as info:
        load_config("smoke", ["loss.sigma=[1,"], override_origins={"loss.sigma": origin})
    assert f"(in {origin})" in str(info.value) and "command-line" not in str(info.value)


def test_a_file_key_is_still_blamed_on_the_file(tmp_path):
    path = _write(tmp_path, "base: smoke.yaml\ntrain:\n  bogus: 1\n")
    with pytest.raises(ConfigError) as info:
        load_config(path, ["train.lr=0.01"])
    assert f"(in {path})" in str(info.value)



def test_a_key_inside_a_mapping_override_is_blamed_on_the_override_not_on_the_file_it_replaced(tmp_path):
    """``train={batch_size: 0}`` replaces the file's train section: its keys come from the override."""
    path = _write(tmp_path, "base: smoke.yaml\ntrain:\n  batch_size: 2\n")
    override = "train={batch_size: 0, max_steps: 1}"
    with pytest.raises(ConfigError) as info:
        load_config(path, [override])
    assert info.value.key == "train.batch_size" and info.value.source == f"command-line override {override!r}"

# ------------------------------------------------------------------------------------------- tracking URI


@pytest.mark.parametrize(
    "uri",
    ["notauri", "just/a/path", "/abs/mlruns", "ftp://host/x", "htp://host:5000", "sqlite://rel.db", "https:host",
     ""],
)
def test_bad_tracking_uri_is_refused_at_validation(uri):
    with pytest.raises(ConfigError) as info:
        load_config("smoke", [f"tracking.tracking_uri={uri!r}" if uri else "tracking.tracking_uri=''"])
    text = str(info.value)
    assert info.value.key == "tracking.tracking_uri", text
    assert "command-line override" in text and ("sqlite:///" in text or "https://host:port" in text)  # the fix
    if uri:
        assert repr(uri) in text


@pytest.mark.parametrize(
    "uri",
    ["sqlite:///runs/mlflow.db", "sqlite:////abs/mlflow.db", "http://127.0.0.1:5000", "https://mlflow.example",
     "postgresql://u:p@host/db", "postgresql+psycopg2://host/db", "mysql+pymysql://host/db", "databricks",
     "databricks://profile", "file:///tmp/mlruns"],
)
def test_tracking_uris_mlflow_accepts_pass(uri):
    TrackingConfig(tracking_uri=uri).validate()
    assert load_config("smoke", [f"tracking.tracking_uri={uri}"]).tracking.tracking_uri == uri


def test_did_you_mean_for_a_misspelt_scheme():
    with pytest.raises(ConfigError, match=r"did you mean 'http'\?"):
        TrackingConfig(tracking_uri="htp://x:5000").validate()


def test_huge_value_in_a_validation_formula_is_a_config_error(tmp_path):
    """Found by the fuzzer: loss.alpha = 2**70 made the focal-weight check divide by zero."""
    path = _write(tmp_path, f"base: smoke.yaml\nloss:\n  alpha: {2**70}\n")
    with pytest.raises(ConfigError, match="far out of range"):
        load_config(path)


def test_base_with_an_impossible_file_name_is_a_config_error(tmp_path):
    """Found by the fuzzer: a 5000-character base name made is_file() raise 'File name too long'."""
    for base in ("x" * 5000, '"a\\0b"'):
        path = _write(tmp_path, f"base: {base}\n")
        with pytest.raises(ConfigError) as info:
            load_config(path)
        assert info.value.key == "base"


_SCALARS = st.none() | st.booleans() | st.integers(-(10**6), 10**6) | st.floats(allow_nan=False) | st.text(max_size=8)
_DATA = st.recursive(_SCALARS, lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner,
                                                                                           max_size=4), max_leaves=30)


@settings(max_examples=150, deadline=None)
@given(_DATA)
def test_the_strict_loader_reads_what_plain_yaml_reads(data):
    """On documents without duplicate keys and within the limits, load_yaml == yaml.safe_load."""
    text = yaml.safe_dump(data, allow_unicode=True)
    assert load_yaml(text, "x.yaml") == yaml.safe_load(text)
