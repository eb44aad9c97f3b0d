"""The model record of a checkpoint (acfnet.models.record): what it holds, how old checkpoints are read, how a
config that disagrees is refused or overridden, the init_checkpoint warning, and the trainer writing it."""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Any, get_args

import pytest
import torch

from acfnet.config import load_config, to_dict
from acfnet.engine.checkpoint import load_checkpoint, save_checkpoint
from acfnet.engine.init_weights import load_initial_weights
from acfnet.engine.trainer import Trainer
from acfnet.errors import ConfigError
from acfnet.models.config import Backbone, Hourglass3Presqu, ModelConfig, UpsampleMode, Variant
from acfnet.models.psmnet_import import convert_psmnet_checkpoint
from acfnet.models.record import (
    MODEL_OPTIONS_KEY,
    RUNTIME_FIELDS,
    ModelRecord,
    import_differences,
    is_overridden,
    model_options,
    model_record,
    overridden_keys,
    read_model_record,
    resolve_model,
)
from acfnet.models.stereo import build_model
from tests.engine.fakes import FakeExperiment, FakeLoss, FakeStereoDataset
from tests.engine.test_init_from_psmnet import official_file
from tests.models.helpers import tiny_config

CASES = {
    "psmnet-baseline": dict(backbone="psmnet", variant="baseline"),
    "psmnet-adaptive": dict(backbone="psmnet", variant="adaptive"),
    "gcnet-uniform": dict(backbone="gcnet", variant="uniform"),
    "gcnet-adaptive-trilinear": dict(backbone="gcnet", variant="adaptive", upsample="trilinear"),
}


def _record(cfg: ModelConfig, s: float = 1.0, eps: float = 1.0) -> ModelRecord:
    return ModelRecord(cfg, s, eps, origin="test")


def _other_value(key: str, value: Any) -> Any:
    """A different valid value of ``key`` (a new ModelConfig field of these types is covered automatically)."""
    choices = {"model.backbone": get_args(Backbone), "model.variant": get_args(Variant),
               "model.upsample": get_args(UpsampleMode)[1:], "model.hourglass3_presqu": get_args(Hourglass3Presqu)}
    if key in choices:
        return next(c for c in choices[key] if c != value)
    if isinstance(value, bool):
        return not value
    if isinstance(value, int):
        return 2 * value
    if isinstance(value, float):
        return value + 0.5
    if isinstance(value, list):
        return [v + 1 for v in value]
    raise AssertionError(f"add a perturbation for {key} = {value!r}")


def _with(cfg: ModelConfig, s: float, eps: float, key: str, value: Any) -> tuple[ModelConfig, float, float]:
    section, name = key.split(".", 1)
    if section == "loss":
        return cfg, (value if name == "s" else s), (value if name == "eps" else eps)
    return dataclasses.replace(cfg, **{name: tuple(value) if isinstance(value, list) else value}), s, eps


# ---------------------------------------------------------------- what the record holds
def test_every_model_field_is_recorded_or_declared_runtime():
    names = {f.name for f in dataclasses.fields(ModelConfig)}
    assert set(RUNTIME_FIELDS) <= names
    everything = model_options(tiny_config(backbone="psmnet", variant="adaptive"), s=1.0, eps=1.0)
    gcnet = model_options(tiny_config(backbone="gcnet", upsample="trilinear"), s=1.0, eps=1.0)
    recorded = {k.split(".", 1)[1] for k in {*everything, *gcnet} if k.startswith("model.")}
    assert recorded == names - set(RUNTIME_FIELDS)


def test_the_record_holds_only_what_the_model_uses_with_upsampling_resolved():
    baseline = model_options(tiny_config(variant="baseline"), s=0.5, eps=0.25)
    assert baseline["model.upsample"] == "trilinear" and "model.gcnet_res_blocks" not in baseline
    assert "loss.s" not in baseline and "model.cenet_channels" not in baseline
    adaptive = model_options(tiny_config(variant="adaptive"), s=0.5, eps=0.25)
    assert adaptive["model.upsample"] == "deconv" and (adaptive["loss.s"], adaptive["loss.eps"]) == (0.5, 0.25)
    gcnet = model_options(tiny_config(backbone="gcnet"), s=1.0, eps=1.0)
    assert "model.align_corners" not in gcnet and "model.spp_pools" not in gcnet  # deconv GC-Net: no interpolation


# ---------------------------------------------------------------- refusing or overriding
@pytest.mark.parametrize("case", list(CASES), ids=list(CASES))
def test_a_config_differing_in_any_recorded_option_is_refused_naming_it(case):
    trained = tiny_config(**CASES[case])
    record = _record(trained, 0.5, 0.25)
    for key, value in record.options.items():
        cfg, s, eps = _with(trained, 0.5, 0.25, key, _other_value(key, value))
        with pytest.raises(ConfigError) as info:
            resolve_model(record, cfg, s=s, eps=eps, checkpoint="ckpt.pt")
        assert key in info.value.key.split(", "), key
        assert f"{key}: checkpoint " in str(info.value) and f"{key}=" in str(info.value)


@pytest.mark.parametrize("case", list(CASES), ids=list(CASES))
def test_an_option_given_on_the_command_line_wins_and_is_said(case, caplog):
    trained = tiny_config(**CASES[case])
    record = _record(trained, 0.5, 0.25)
    for key, value in record.options.items():
        other = _other_value(key, value)
        cfg, s, eps = _with(trained, 0.5, 0.25, key, other)
        caplog.clear()
        with caplog.at_level(logging.WARNING):
            # every recorded key on the command line: a backbone switch changes the resolved upsampling too
            resolved = resolve_model(record, cfg, s=s, eps=eps, overridden=set(record.options))
        assert (key, value, other) in resolved.overridden
        assert any(key in r.getMessage() and "from the command line" in r.getMessage() for r in caplog.records)
        section, name = key.split(".", 1)
        used = getattr(resolved, name) if section == "loss" else getattr(resolved.model_config, name)
        assert (list(used) if isinstance(used, tuple) else used) == other


def test_runtime_options_and_the_auto_upsampling_never_conflict():
    trained = tiny_config(variant="baseline", upsample="trilinear", align_corners=True)
    config = dataclasses.replace(trained, upsample="auto", channels_last=True, inference_chunk_rows=4,
                                 compile_mode="max-autotune", cudnn_benchmark=False)
    resolved = resolve_model(_record(trained), config, s=3.0, eps=2.0)  # s, eps: unused by the baseline
    assert resolved.overridden == [] and resolved.model_config.upsample == "trilinear"
    assert resolved.model_config.channels_last and resolved.model_config.inference_chunk_rows == 4


def test_command_line_keys_include_whole_sections():
    keys = overridden_keys(["model.align_corners=true", "loss={s: 2.0}", "train.lr=1e-4"])
    assert keys == {"model.align_corners", "loss", "train.lr"}
    assert is_overridden("model.align_corners", keys) and is_overridden("loss.eps", keys)
    assert not is_overridden("model.upsample", keys) and not is_overridden("model", keys)


# ---------------------------------------------------------------- old checkpoints
def test_old_checkpoints_are_read_from_their_config_or_model_config(caplog):
    cfg = load_config("synthetic_acfnet_adaptive", ["loss.s=0.5"])
    from_config = read_model_record({"config": to_dict(cfg)}, "old.pt")
    assert from_config is not None and from_config.origin == "config" and from_config.s == 0.5
    assert from_config.options == model_options(cfg.model, s=0.5, eps=cfg.loss.eps)
    converted = read_model_record({"model_config": to_dict(ModelConfig(variant="baseline", align_corners=True))}, "c")
    assert converted is not None and converted.options["model.align_corners"] is True
    assert read_model_record({"model": {}}, "bare.pt") is None
    with caplog.at_level(logging.WARNING):
        resolved = resolve_model(None, cfg.model, s=1.0, eps=1.0, checkpoint="bare.pt")
    assert resolved.model_config is cfg.model and "bare.pt records no model options" in caplog.text


def test_a_field_missing_from_a_record_takes_its_default():
    """A record written before an option existed: the option's default is the behaviour it was written with."""
    options = model_options(tiny_config(variant="baseline", align_corners=True), s=1.0, eps=1.0)
    del options["model.align_corners"]
    record = read_model_record({MODEL_OPTIONS_KEY: {"version": 1, "options": options}}, "older.pt")
    assert record is not None and record.options["model.align_corners"] is ModelConfig().align_corners


def test_an_unknown_record_version_is_refused():
    from acfnet.errors import CheckpointError

    with pytest.raises(CheckpointError, match="unsupported model record"):
        read_model_record({MODEL_OPTIONS_KEY: {"version": 99, "options": {}}}, "future.pt")


# ---------------------------------------------------------------- writing it
def test_the_trainer_writes_the_record_of_its_model(tmp_path):
    model = build_model(tiny_config(variant="adaptive", align_corners=True), s=0.5, eps=0.25)
    trainer = Trainer(FakeExperiment(), model=model, loss_fn=FakeLoss(), train_dataset=FakeStereoDataset(),
                      out_dir=tmp_path)
    path = save_checkpoint(tmp_path / "c.pt", trainer._payload())
    payload = load_checkpoint(path)  # weights_only=True reads the record
    assert payload[MODEL_OPTIONS_KEY] == model_record(model.cfg, s=0.5, eps=0.25)
    assert read_model_record(payload, str(path)).options["model.align_corners"] is True


# ---------------------------------------------------------------- train.init_checkpoint
def test_init_checkpoint_warns_when_fine_tuning_changes_the_imported_function(tmp_path: Path, caplog):
    official_file(tmp_path / "official.tar")
    convert_psmnet_checkpoint(tmp_path / "official.tar", tmp_path / "psmnet.pt")  # align_corners: true
    with caplog.at_level(logging.WARNING):
        load_initial_weights(build_model(ModelConfig(variant="adaptive", max_disp=32)), str(tmp_path / "psmnet.pt"))
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warned) == 1 and "model.align_corners: weights true, model false" in warned[0]
    assert "model.variant" not in warned[0] and "model.upsample" not in warned[0]  # new heads: on purpose
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        model = build_model(ModelConfig(variant="adaptive", max_disp=32, align_corners=True))
        load_initial_weights(model, str(tmp_path / "psmnet.pt"))
    assert not [r for r in caplog.records if r.levelno == logging.WARNING]


def test_init_checkpoint_warns_for_the_sigma_of_an_imported_cenet(tmp_path: Path, caplog):
    trained = build_model(tiny_config(variant="adaptive"), s=1.0, eps=1.0)
    save_checkpoint(tmp_path / "a.pt", {"model": trained.state_dict(),
                                        MODEL_OPTIONS_KEY: model_record(trained.cfg, s=1.0, eps=1.0)})
    with caplog.at_level(logging.WARNING):
        load_initial_weights(build_model(tiny_config(variant="adaptive"), s=0.5, eps=1.0), str(tmp_path / "a.pt"))
    assert "loss.s: weights 1.0, model 0.5" in caplog.text and "loss.eps" not in caplog.text


def test_import_differences_ignore_the_heads_and_options_only_one_side_has():
    psmnet = _record(ModelConfig(variant="baseline", upsample="trilinear", align_corners=True))
    assert import_differences(psmnet, ModelConfig(variant="adaptive", max_disp=96, align_corners=True),
                              s=0.5, eps=0.5) == []


def test_the_shipped_psmnet_fine_tuning_config_sets_what_the_released_weights_need():
    from acfnet.models.psmnet_import import psmnet_baseline_config

    cfg = load_config("kitti2015_psmnet")
    assert Path(cfg.train.init_checkpoint).name.startswith("psmnet")  # a convert-psmnet output
    released = _record(psmnet_baseline_config(cfg.model.max_disp))
    assert import_differences(released, cfg.model, s=cfg.loss.s, eps=cfg.loss.eps) == []
    resolve_model(released, cfg.model, s=cfg.loss.s, eps=cfg.loss.eps)  # no conflict at all: evaluates as is


def test_the_issue_case_is_fixed_in_torch_terms():
    """Same tensors, other align_corners: another disparity (why the record exists)."""
    trained = tiny_config(variant="baseline", align_corners=True)
    torch.manual_seed(0)
    model = build_model(trained).eval()
    other = build_model(dataclasses.replace(trained, align_corners=False)).eval()
    other.load_state_dict(model.state_dict())  # fits: no tensor depends on align_corners
    left, right = torch.randn(1, 3, 32, 64), torch.randn(1, 3, 32, 64)
    with torch.no_grad():
        gap = (model(left, right)[-1]["disp"] - other(left, right)[-1]["disp"]).abs().mean()
    assert gap > 1e-3
