"""Experiment configs: inheritance, overrides, typed conversion, one clear error per bad input, shipped files."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import yaml

from acfnet.config import (
    PRECISIONS,
    EvalConfig,
    ExperimentConfig,
    TrainConfig,
    dump_yaml,
    flatten,
    from_dict,
    load_config,
    load_yaml_tree,
    shipped_configs,
    to_dict,
)
from acfnet.errors import ConfigError


# ---------------------------------------------------------------- the generic converter on small dataclasses
@dataclass
class Inner:
    size: tuple[int, ...] = (1, 2)
    pair: tuple[int, int] = (3, 4)
    ratio: float = 0.5
    label: str | None = None

    def validate(self, prefix: str = "inner") -> None:  # the sections' one form: full dotted keys
        if self.ratio > 1:
            raise ConfigError(f"{prefix}.ratio", f"must be <= 1, got {self.ratio}")


@dataclass
class Outer:
    name: str = "x"
    flag: bool = False
    count: int = 1
    tags: dict[str, str] = field(default_factory=dict)
    inner: Inner = field(default_factory=Inner)


def test_generic_conversion_handles_nested_tuples_optionals_and_dicts():
    obj = from_dict(
        Outer,
        {
            "flag": True,
            "count": 3.0,
            "tags": {"seed": 3},
            "inner": {"size": [5, 6, 7], "pair": [1, 2], "ratio": "1e-3", "label": None},
        },
    )
    assert obj == Outer(flag=True, count=3, tags={"seed": "3"}, inner=Inner(size=(5, 6, 7), pair=(1, 2), ratio=1e-3))


@pytest.mark.parametrize(
    ("data", "key", "fragment"),
    [
        ({"cuont": 1}, "cuont", "did you mean 'count'"),
        ({"inner": {"ratoi": 0.1}}, "inner.ratoi", "did you mean 'ratio'"),
        ({"count": "three"}, "count", "expected an integer"),
        ({"count": 1.5}, "count", "expected an integer"),
        ({"flag": "yes please"}, "flag", "true or false"),
        ({"inner": {"pair": [1, 2, 3]}}, "inner.pair", "a list of 2 values"),
        ({"inner": {"size": [1, "a"]}}, "inner.size[1]", "expected an integer"),
        ({"inner": 3}, "inner", "a mapping"),
        ({"inner": {"ratio": 2.0}}, "inner.ratio", "must be <= 1"),
    ],
)
def test_generic_errors_name_the_key_and_source(data, key, fragment):
    with pytest.raises(ConfigError) as info:
        from_dict(Outer, data, source="my.yaml")
    assert info.value.key == key
    assert fragment in str(info.value) and "my.yaml" in str(info.value)


# ---------------------------------------------------------------- files, inheritance, overrides
def _write(path: Path, data: dict) -> Path:
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.fixture
def chain(tmp_path):
    """grand.yaml ← parent.yaml (in a sub-folder) ← child.yaml."""
    (tmp_path / "sub").mkdir()
    _write(tmp_path / "sub" / "grand.yaml", {"base": "synthetic_acfnet_adaptive.yaml", "train": {"lr": 5.0e-4}})
    _write(tmp_path / "sub" / "parent.yaml", {"base": "grand.yaml", "train": {"batch_size": 5}, "loss": {"alpha": 2.0}})
    return _write(tmp_path / "child.yaml", {"base": "sub/parent.yaml", "train": {"seed": 7}, "loss": {"alpha": 3.0}})


def test_inheritance_chain_deep_merges(chain):
    cfg = load_config(chain)
    assert cfg.name == "child"
    assert (cfg.train.lr, cfg.train.batch_size, cfg.train.seed) == (5e-4, 5, 7)  # one key from each level
    assert cfg.loss.alpha == 3.0  # the child wins
    assert cfg.model.variant == "adaptive" and cfg.data.dataset == "synthetic"  # from the shipped base
    assert "base" not in load_yaml_tree(chain)


def test_overrides_are_yaml_scalars_and_lists(chain):
    cfg = load_config(
        chain,
        [
            "train.lr=1e-4",
            "data.crop=[32, 64]",
            "data.synthetic.height=32",
            "data.synthetic.width=64",
            "model.spp_pools=[8,4,2,1]",
            "train.grad_clip=null",
            "tracking.tags.sweep=sigma",
            "name=renamed",
        ],
    )
    assert cfg.train.lr == 1e-4 and cfg.data.crop == (32, 64) and cfg.train.grad_clip is None
    assert cfg.tracking.tags == {"sweep": "sigma"} and cfg.name == "renamed"


def test_unknown_key_suggests_the_closest_name(chain):
    with pytest.raises(ConfigError, match=r"train\.bacth_size.*did you mean 'batch_size'"):
        load_config(chain, ["train.bacth_size=2"])


def test_error_names_the_file_the_value_came_from(tmp_path):
    bad = _write(tmp_path / "bad.yaml", {"base": "synthetic_psmnet.yaml", "train": {"lr": -1.0}})
    with pytest.raises(ConfigError) as info:
        load_config(bad)
    assert info.value.key == "train.lr" and str(bad) in str(info.value) and "> 0" in str(info.value)
    with pytest.raises(ConfigError) as info:
        load_config(bad, ["train.lr=abc"])
    assert "command-line override 'train.lr=abc'" in str(info.value) and "a number" in str(info.value)


@pytest.mark.parametrize(
    ("override", "key", "fragment"),
    [
        ("train.batch_size=0", "train.batch_size", ">= 1"),
        ("train.optimizer=sgd", "train.optimizer", "'rmsprop'"),
        ("train.precision=fp8", "train.precision", "'bf16'"),
        ("train.lr_milestones=[300,100]", "train.lr_milestones", "increasing"),
        ("model.variant=adaptiv", "model.variant", "adaptive"),
        ("loss.eps=0", "loss.eps", "must be > 0"),
        ("data.crop=[60,128]", "data.crop", "multiples of 16"),
        ("eval.benchmark=kitti2016", "eval.benchmark", "did you mean 'kitti2015'"),
        ("data.max_disp=64", "data.max_disp", "model.max_disp"),
        ("model.spp_pools=[64,32]", "model.spp_pools", "largest SPP pool"),
        ("train.device=gpu", "train.device", "cuda"),
        # the objective's own rules with the model (acfnet.objective.config.check_against_model), at config time
        ("loss.level_weights=[0.5,1.0]", "loss.level_weights", "has 3 outputs but 2 weights"),
        ("loss.eps=0.02", "loss.eps", "overflows float32"),
    ],
)
def test_out_of_range_values_are_refused_before_anything_runs(override, key, fragment):
    with pytest.raises(ConfigError) as info:
        load_config("synthetic_acfnet_adaptive", [override])
    assert info.value.key == key and fragment in str(info.value)
    assert info.value.source == f"command-line override {override!r}"


def test_the_spp_rule_is_the_models_min_side():
    """data.crop and data.synthetic (64x128) must have each side >= ModelConfig.spp_min_side (4 x the largest
    pool), the bound predict checks too: pool 16 fits exactly, 17 does not."""
    cfg = load_config("synthetic_acfnet_adaptive", ["model.spp_pools=[16]"])
    assert cfg.model.spp_min_side == 64 == min(cfg.data.crop)
    with pytest.raises(ConfigError, match=r"largest SPP pool \(17\) exceeds .* use pools ≤ 16") as info:
        load_config("synthetic_acfnet_adaptive", ["model.spp_pools=[17]"])
    assert info.value.key == "model.spp_pools"


@pytest.mark.parametrize("benchmark", ["kitti2016", ""])
def test_an_eval_section_built_in_code_refuses_an_unknown_benchmark(benchmark):
    """The benchmark names are checked by EvalConfig itself, not only within a whole experiment."""
    with pytest.raises(ConfigError, match=r"must be one of 'sceneflow'") as info:
        EvalConfig(benchmark=benchmark).validate()
    assert info.value.key == "eval.benchmark" and f"got {benchmark!r}" in str(info.value)
    EvalConfig(benchmark="kitti2015").validate()


def test_bad_base_path_and_bad_yaml(tmp_path):
    missing = _write(tmp_path / "a.yaml", {"base": "nowhere.yaml"})
    with pytest.raises(ConfigError, match=r"base.*nowhere\.yaml.*not found"):
        load_config(missing)
    broken = tmp_path / "broken.yaml"
    broken.write_text("train:\n  lr: [1, 2\n")
    with pytest.raises(ConfigError, match=r"invalid YAML at line \d+") as info:
        load_config(broken)
    assert str(broken) in str(info.value)
    listing = tmp_path / "list.yaml"
    listing.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="top level must be a mapping"):
        load_config(listing)
    with pytest.raises(ConfigError, match="config file not found"):
        load_config(tmp_path / "absent.yaml")


def test_inheritance_cycle_is_refused(tmp_path):
    _write(tmp_path / "a.yaml", {"base": "b.yaml"})
    _write(tmp_path / "b.yaml", {"base": "a.yaml"})
    with pytest.raises(ConfigError, match="inheritance cycle"):
        load_config(tmp_path / "a.yaml")


def test_malformed_override():
    with pytest.raises(ConfigError, match=r"key\.sub=value"):
        load_config("synthetic_psmnet", ["train.lr"])
    with pytest.raises(ConfigError, match="not a section"):
        load_config("synthetic_psmnet", ["train.lr.x=1"])


# ---------------------------------------------------------------- round trips
def test_to_dict_round_trips_and_flatten_gives_strings(tmp_path):
    cfg = load_config("synthetic_acfnet_uniform")
    plain = to_dict(cfg)
    assert isinstance(plain["data"]["crop"], list)
    assert from_dict(ExperimentConfig, plain) == cfg
    path = dump_yaml(cfg, tmp_path / "resolved.yaml")
    assert load_config(path) == dataclasses.replace(cfg, name="synthetic_acfnet_uniform")
    flat = flatten(cfg)
    assert flat["loss.sigma"] == "1.2" and flat["data.crop"] == "[64, 128]" and flat["train.grad_clip"] == "null"
    assert all(isinstance(v, str) for v in flat.values())


def test_precision_names_match_acfnet_precision():
    from acfnet.precision import PRECISIONS as RUNTIME_PRECISIONS

    assert tuple(PRECISIONS) == tuple(RUNTIME_PRECISIONS)


def test_train_needs_an_end():
    with pytest.raises(ConfigError, match=r"epochs or train\.max_steps"):
        from_dict(TrainConfig, {})


# ---------------------------------------------------------------- the shipped configs
SHIPPED = shipped_configs()


def test_every_paper_config_is_shipped():
    names = {p.stem for p in SHIPPED}
    assert {
        "sceneflow_psmnet",
        "sceneflow_acfnet_uniform",
        "sceneflow_acfnet_adaptive",
        "kitti2015_acfnet_adaptive",
        "kitti2012_acfnet_adaptive",
        "sceneflow_gcnet",
        "sceneflow_gcnet_acf",
    } <= names
    assert any(n.startswith("synthetic_") for n in names)


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_shipped_config_loads_and_validates(path):
    cfg = load_config(path)
    assert isinstance(cfg, ExperimentConfig) and cfg.name == path.stem
    assert cfg.train.optimizer == "rmsprop" and cfg.train.lr == 1e-3  # the paper's optimiser
    cfg.validate()


def test_paper_schedules():
    sceneflow = load_config("sceneflow_acfnet_adaptive")
    assert (sceneflow.train.epochs, sceneflow.train.lr_milestones, sceneflow.train.batch_size) == (10, (), 3)
    assert sceneflow.data.crop == (256, 512) and sceneflow.model.max_disp == 192
    kitti = load_config("kitti2015_acfnet_adaptive")
    assert (kitti.train.epochs, kitti.train.lr_milestones) == (600, (100, 300))
    assert kitti.train.lr_gamma == pytest.approx(1 / 3) and kitti.train.init_checkpoint
    uniform = load_config("sceneflow_acfnet_uniform")
    assert uniform.model.variant == "uniform" and uniform.loss.sigma == 1.2
    assert load_config("sceneflow_gcnet_acf").model.backbone == "gcnet"
