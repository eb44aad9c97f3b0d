"""Import of the authors' AcfNet checkpoints (DenseMatchingBenchmark, issue #18): the layout converts and loads
strictly, every tensor is used, foreign files are refused by name, and the converted model's outputs equal an
independent functional forward of the authors' model (``dmb_reference.py``) on the raw DMB tensors."""

from __future__ import annotations

import re
from collections import OrderedDict
from pathlib import Path

import pytest
import torch

from acfnet.errors import CheckpointError, ConfigError
from acfnet.models.config import ModelConfig
from acfnet.models.dmb_import import (
    DmbImportReport,
    convert_dmb_checkpoint,
    dmb_config,
    dmb_to_ours,
    load_dmb_into,
    main,
)
from acfnet.models.record import MODEL_OPTIONS_KEY, read_model_record
from acfnet.models.stereo import build_model, count_parameters

from .dmb_files import BIASES_BEFORE_BN, SMALL_POOLS, dmb_layout, mmcv_payload, random_dmb_state
from .dmb_reference import dmb_forward

#: parameter elements of the authors' adaptive AcfNet at D = 192 (the layout tsv's total).
DMB_PARAMETER_COUNT = 5_559_264


@pytest.fixture(autouse=True)
def _one_torch_thread(one_torch_thread):
    """Every test here runs with one torch thread (tests/conftest.py)."""


def test_layout_total_is_the_authors_count() -> None:
    rows = dmb_layout()
    assert len(rows) == 548
    count = {part: 0 for part in ("backbone", "cost_processor", "cmn", "disp_predictor")}
    for name, shape, _ in rows:
        if not name.endswith(("running_mean", "running_var", "num_batches_tracked")):
            count[name.split(".")[0]] += torch.Size(shape).numel()
    assert count == {"backbone": 3_339_744, "cost_processor": 1_886_976, "cmn": 332_352, "disp_predictor": 192}
    assert sum(count.values()) == DMB_PARAMETER_COUNT
    assert sum(torch.Size(s).numel() for n, s, _ in rows if n in BIASES_BEFORE_BN) == 416


@pytest.mark.parametrize("legacy", [False, True], ids=["zip", "legacy-format"])
def test_layout_converts_and_loads_strictly(tmp_path: Path, legacy: bool) -> None:
    state = random_dmb_state(192)
    src, dst = tmp_path / "AcfNet_sceneflow.pth", tmp_path / "acfnet.pt"
    torch.save(mmcv_payload(state, prefix="module."), src, _use_new_zipfile_serialization=not legacy)
    assert convert_dmb_checkpoint(src, dst) == dst
    payload = torch.load(dst, map_location="cpu", weights_only=True)
    record = read_model_record(payload, str(dst))
    assert record is not None and record.origin == MODEL_OPTIONS_KEY
    cfg = record.model_config
    assert (cfg.variant, cfg.max_disp, cfg.cenet_channels, cfg.hourglass3_presqu, cfg.cenet_bias,
            cfg.align_corners, cfg.upsample_mode, cfg.spp_pools) == \
        ("adaptive", 192, 64, "pre2", False, True, "deconv", (64, 32, 16, 8))
    assert (record.s, record.eps) == (1.0, 1.0)
    model = build_model(cfg)
    model.load_state_dict(payload["model"], strict=True)
    # every parameter but the folded biases and the constant soft-argmin weight
    assert count_parameters(model) == DMB_PARAMETER_COUNT - 416 - 192
    ours = model.state_dict()
    torch.testing.assert_close(ours["aggregation.classif3.2.weight"],
                               -state["cost_processor.aggregator.classif3.1.weight"], rtol=0, atol=0)
    torch.testing.assert_close(ours["cenet.2.conv1.weight"], -state["cmn.conf_heads.0.conf_net.0.0.weight"],
                               rtol=0, atol=0)   # conf_heads[0] reads the final output
    torch.testing.assert_close(ours["feature_extraction.layer2.0.downsample.1.running_mean"],
                               state["backbone.layer2.0.downsample.1.running_mean"]
                               - state["backbone.layer2.0.downsample.0.bias"])
    assert torch.equal(ours["upsample.0.weight"], state["cost_processor.aggregator.deconv1.weight"])


def test_every_tensor_is_used() -> None:
    state = random_dmb_state(48)
    model = build_model(dmb_config(state, spp_pools=SMALL_POOLS))
    report = load_dmb_into(model, mmcv_payload(state))
    assert isinstance(report, DmbImportReport)
    used = set(report.loaded) | set(report.folded) | set(report.checked)
    assert used == set(state) and len(report.loaded) + len(report.folded) + len(report.checked) == len(state)
    assert sorted(report.folded) == sorted(BIASES_BEFORE_BN)
    assert len(report.negated) == 6
    targets = list(report.loaded.values())
    assert len(set(targets)) == len(targets)   # one to one
    missing = [k for k in model.state_dict() if k not in targets]
    assert missing == []                       # the file fills the whole model


@pytest.mark.parametrize("max_disp", [48, 96, 192])
def test_max_disp_and_widths_come_from_the_tensors(max_disp: int) -> None:
    cfg = dmb_config(mmcv_payload(random_dmb_state(max_disp)))
    assert (cfg.max_disp, cfg.cenet_channels, cfg.feature_channels, cfg.agg_channels, cfg.res_blocks) == \
        (max_disp, max_disp // 3, 32, 32, (3, 16, 3, 3))


def _small_pair(height: int = 32, width: int = 64) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(1)
    return torch.randn(1, 3, height, width, generator=gen), torch.randn(1, 3, height, width, generator=gen)


def _compare_with_reference(model: torch.nn.Module, state: dict, left: torch.Tensor, right: torch.Tensor,
                            pools: tuple[int, ...]) -> tuple[float, float]:
    """Every output of ``model`` (eval) against the reference; returns the final disparity's max, mean error."""
    model.eval()
    with torch.no_grad():
        expected = dmb_forward(left, right, state, pools)
        final = model(left, right)[0]
        low = model.low_resolution_costs(left, right)
        outputs = [model.head(i, x, model.full_size(left)) for i, x in enumerate(low)]
    assert float(expected["disps"][0].std()) > 1.0          # a non-trivial disparity map
    for i, out in enumerate([*outputs, final]):
        j = 0 if i == 3 else 2 - i                           # the reference lists the final output first
        error = (out["disp"] - expected["disps"][j]).abs()
        assert float(error.max()) <= 1e-2 and float(error.mean()) <= 1e-3, (i, float(error.max()))
        torch.testing.assert_close(torch.sigmoid(out["confidence_logit"]), expected["confs"][j], rtol=0,
                                   atol=1e-4)
        torch.testing.assert_close(out["sigma"], expected["variances"][j], rtol=0, atol=1e-4)
    return float(error.max()), float(error.mean())


def test_converted_model_gives_the_authors_outputs(tmp_path: Path) -> None:
    state = random_dmb_state(48)
    torch.save(mmcv_payload(state), tmp_path / "dmb.pth")
    dst = convert_dmb_checkpoint(tmp_path / "dmb.pth", tmp_path / "ours.pt", spp_pools=SMALL_POOLS)
    payload = torch.load(dst, map_location="cpu", weights_only=True)
    record = read_model_record(payload, str(dst))
    model = build_model(record.model_config, s=record.s, eps=record.eps)
    model.load_state_dict(payload["model"])
    _compare_with_reference(model, state, *_small_pair(), SMALL_POOLS)


@pytest.mark.parametrize("option", ["hourglass3_presqu", "align_corners", "bias_fold"])
def test_each_authors_option_matters(option: str) -> None:
    """Without any one of the conversion's choices the disparity differs: the reference test can fail."""
    state = random_dmb_state(48)
    cfg = dmb_config(state, spp_pools=SMALL_POOLS)
    model = build_model(cfg)
    load_dmb_into(model, state)
    model.eval()
    left, right = _small_pair()
    with torch.no_grad():
        reference = dmb_forward(left, right, state, SMALL_POOLS)["disps"][0]
        if option == "bias_fold":                            # the biases dropped instead of folded
            own = model.state_dict()
            for bias in BIASES_BEFORE_BN:
                own[dmb_to_ours(bias.replace(".0.bias", ".1.running_mean"))].add_(state[bias])
            other = model
        else:
            value = {"hourglass3_presqu": "pre1", "align_corners": False}[option]
            other = build_model(ModelConfig(**{**cfg.__dict__, option: value}))
            other.load_state_dict(model.state_dict())
            other.eval()
        disp = other(left, right)[0]["disp"]
    assert float((disp - reference).abs().max()) > 0.05


def test_uniform_files_become_the_uniform_variant() -> None:
    state = OrderedDict((k, v) for k, v in random_dmb_state(48).items() if not k.startswith("cmn."))
    cfg = dmb_config(state, spp_pools=SMALL_POOLS)
    assert cfg.variant == "uniform" and cfg.upsample_mode == "deconv"
    model = build_model(cfg)
    report = load_dmb_into(model, state)
    assert len(report.loaded) + len(report.folded) + len(report.checked) == len(state)


def test_another_models_file_is_refused_naming_the_tensors(tmp_path: Path) -> None:
    state = random_dmb_state(48)
    cfg = dmb_config(state, spp_pools=SMALL_POOLS)
    broken = OrderedDict(state)
    broken.pop("cost_processor.aggregator.dres3.conv2.0.weight")
    broken["cost_processor.aggregator.extra.0.weight"] = torch.zeros(3)
    broken["cost_processor.aggregator.classif2.1.weight"] = torch.zeros(1, 32, 5, 5, 5)
    with pytest.raises(CheckpointError) as info:
        load_dmb_into(build_model(cfg), broken, "foreign.pth")
    message = str(info.value)
    assert "foreign.pth" in message and "cost_processor.aggregator.extra.0.weight" in message
    assert "aggregation.dres3.conv2.0.weight" in message               # ours, missing in the file
    assert "cost_processor.aggregator.classif2.1.weight: file [1, 32, 5, 5, 5]" in message
    wrong_candidates = OrderedDict(state)
    wrong_candidates["disp_predictor.disp_regression.weight"] = torch.arange(1, 49.0).view(1, 1, 48, 1, 1)
    with pytest.raises(CheckpointError, match=re.escape("disp_regression.weight: must be 0, 1, …, 47")):
        load_dmb_into(build_model(cfg), wrong_candidates)
    # official PSMNet weights (no disp_predictor, no cost_processor): named, and pointed at convert-psmnet
    psmnet = {"state_dict": {"module.feature_extraction.firstconv.0.0.weight": torch.zeros(32, 3, 3, 3)}}
    torch.save(psmnet, tmp_path / "psmnet.tar")
    with pytest.raises(CheckpointError, match=re.escape("disp_predictor.disp_regression.weight is missing")):
        convert_dmb_checkpoint(tmp_path / "psmnet.tar", tmp_path / "out.pt")
    with pytest.raises(CheckpointError, match="convert-psmnet"):
        load_dmb_into(build_model(cfg), {**psmnet["state_dict"], **state})
    # a D that is no multiple of 16
    with pytest.raises(CheckpointError, match="multiple of 16"):
        dmb_config(random_dmb_state(36))
    assert not (tmp_path / "out.pt").exists()


def test_new_options_validate_and_default_to_psmnet() -> None:
    cfg = ModelConfig()
    assert cfg.hourglass3_presqu == "pre1" and cfg.cenet_bias is True
    with pytest.raises(ConfigError, match=r"model\.hourglass3_presqu.*'pre1', 'pre2'"):
        ModelConfig(hourglass3_presqu="pre3").validate()
    with pytest.raises(ConfigError, match=r"model\.cenet_bias"):
        ModelConfig(cenet_bias="no").validate()   # type: ignore[arg-type]
    assert "cenet.0.conv2.bias" not in build_model(ModelConfig(max_disp=48, cenet_bias=False)).state_dict()


def test_command_line_module(tmp_path: Path, capsys) -> None:
    torch.save(mmcv_payload(random_dmb_state(48)), tmp_path / "dmb.pth")
    assert main([str(tmp_path / "dmb.pth"), str(tmp_path / "ours.pt")]) == 0
    assert "max_disp=48" in capsys.readouterr().out
    assert main([str(tmp_path / "missing.pth"), str(tmp_path / "x.pt")]) == 2
    assert "missing.pth: file not found" in capsys.readouterr().err
