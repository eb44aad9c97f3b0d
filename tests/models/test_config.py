"""ModelConfig: defaults are the paper's model; bad values fail at construction naming the key."""

from __future__ import annotations

import re

import pytest

from acfnet.config import from_dict, to_dict
from acfnet.errors import ConfigError
from acfnet.models.config import ModelConfig
from acfnet.models.stereo import build_model, count_parameters

from .helpers import tiny_config


def test_defaults_are_the_paper_model() -> None:
    cfg = ModelConfig()
    assert (cfg.backbone, cfg.variant, cfg.max_disp) == ("psmnet", "adaptive", 192)
    assert cfg.spp_pools == (64, 32, 16, 8) and cfg.res_blocks == (3, 16, 3, 3)
    assert cfg.cenet_channels == 48 and cfg.upsample_mode == "deconv" and cfg.num_outputs == 3


@pytest.mark.parametrize(("variant", "backbone", "mode"), [
    ("baseline", "psmnet", "trilinear"), ("uniform", "psmnet", "deconv"), ("adaptive", "psmnet", "deconv"),
    ("baseline", "gcnet", "deconv"), ("adaptive", "gcnet", "deconv"),
])
def test_auto_upsampling(variant: str, backbone: str, mode: str) -> None:
    assert ModelConfig(variant=variant, backbone=backbone, max_disp=64).upsample_mode == mode


@pytest.mark.parametrize(("field", "value", "needle", "key"), [
    ("max_disp", 30, "divisible by 4", "model.max_disp"),
    ("max_disp", 40, "multiple of 16", "model.max_disp"),
    ("max_disp", 0, "expected an integer >= 1, got 0", "model.max_disp"),
    ("feature_channels", 0, "expected an integer >= 1", "model.feature_channels"),
    ("agg_channels", -1, "expected an integer >= 1", "model.agg_channels"),
    ("cenet_channels", 0, "expected an integer >= 1", "model.cenet_channels"),
    ("backbone", "resnet", "must be one of 'psmnet', 'gcnet'", "model.backbone"),
    ("variant", "fancy", "must be one of 'baseline', 'uniform', 'adaptive'", "model.variant"),
    ("upsample", "nearest", "must be one of 'auto', 'deconv', 'trilinear'", "model.upsample"),
    ("spp_pools", (8, 0), "expected an integer >= 1, got 0", "model.spp_pools[1]"),
    ("spp_pools", (), "expected a non-empty list", "model.spp_pools"),
    ("res_blocks", (1, 2, 3), "expected a list of 4 values", "model.res_blocks"),
    ("inference_chunk_rows", 0, "expected an integer >= 1 (or null), got 0", "model.inference_chunk_rows"),
    ("align_corners", "yes", "true or false", "model.align_corners"),
])
def test_bad_config_fails_at_construction(field: str, value: object, needle: str, key: str) -> None:
    cfg = tiny_config(**{field: value})
    with pytest.raises(ConfigError, match=re.escape(needle)) as info:
        build_model(cfg)
    assert info.value.key == key
    assert str(info.value).startswith(key)


def test_gcnet_accepts_a_multiple_of_4() -> None:
    build_model(tiny_config(backbone="gcnet", max_disp=20))


def test_from_dict_rejects_unknown_keys_and_roundtrips() -> None:
    with pytest.raises(ConfigError, match=r"unknown key in model \(did you mean 'max_disp'\?\)") as info:
        from_dict(ModelConfig, {"max_disparity": 192}, source="exp.yaml", prefix="model")
    assert info.value.key == "model.max_disparity" and "exp.yaml" in str(info.value)
    cfg = tiny_config(variant="uniform")
    again = from_dict(ModelConfig, to_dict(cfg), prefix="model")
    assert again == cfg and isinstance(again.spp_pools, tuple)


def test_paper_model_parameter_count() -> None:
    """The adaptive model = official PSMNet (5,224,768) + 3 deconvs (512 each) + 3 CENets."""
    model = build_model(ModelConfig())
    cenet = 192 * 48 * 9 + 2 * 48 + 48 + 1
    assert count_parameters(model) == 5_224_768 + 3 * 512 + 3 * cenet
