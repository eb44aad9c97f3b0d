"""Import of official PSMNet checkpoints: every key used, parameter count, same disparity as the official
forward (softmax(+score) on the un-negated weights), conversion to our file, initialisation of AcfNet."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import torch

import acfnet.models
from acfnet.__main__ import main as cli_main
from acfnet.errors import CheckpointError
from acfnet.models.psmnet_import import (
    convert_psmnet_checkpoint,
    load_psmnet_into,
    psmnet_baseline_config,
)
from acfnet.models.stereo import build_model, count_parameters

from .official_psmnet import official_disparity

#: parameter elements of the official PSMNet stackhourglass model (the tsv's total).
OFFICIAL_PARAMETER_COUNT = 5_224_768

# The official layout (name, shape, dtype of every tensor) ships with the package, from the official checkpoint.
TSV = Path(acfnet.models.__file__).resolve().parent / "psmnet_stackhourglass_state_dict.tsv"
POOLS = (8, 4, 2, 1)   # pools have no parameters; 8 fits the 8×16 feature map of a 32×64 input


def count_official_parameters(model: torch.nn.Module) -> int:
    """Parameter elements of ``model``'s PSMNet part (``feature_extraction`` + ``aggregation``)."""
    return sum(p.numel() for name, p in model.named_parameters()
               if name.startswith(("feature_extraction.", "aggregation.")))


def _official_layout() -> list[tuple[str, list[int]]]:
    assert TSV.is_file(), f"the packaged PSMNet layout is missing: {TSV}"
    rows = []
    for line in TSV.read_text().splitlines():
        name, shape, _ = line.split("\t")
        rows.append((name, [int(v) for v in re.findall(r"\d+", shape)]))
    return rows


def _random_official_state(seed: int = 0) -> dict[str, torch.Tensor]:
    """Random tensors with the official keys/shapes; BN statistics plausible, conv weights He-scaled."""
    gen = torch.Generator().manual_seed(seed)
    state = {}
    for name, shape in _official_layout():
        if name.endswith("running_var"):
            tensor = torch.rand(shape, generator=gen) + 0.5
        elif name.endswith(("running_mean", ".bias")):
            tensor = 0.1 * torch.randn(shape, generator=gen)
        elif len(shape) == 1:
            tensor = 1.0 + 0.1 * torch.randn(shape, generator=gen)
        else:
            fan_in = 1
            for v in shape[1:]:
                fan_in *= v
            tensor = torch.randn(shape, generator=gen) * (1.0 / fan_in) ** 0.5
        state[name] = tensor
    return state


def _official_file_payload(state: dict[str, torch.Tensor]) -> dict:
    return {"state_dict": {f"module.{k}": v for k, v in state.items()}}


def test_layout_total_is_the_official_count() -> None:
    total = sum(torch.Size(shape).numel() for name, shape in _official_layout()
                if not name.endswith(("running_mean", "running_var")))
    assert total == OFFICIAL_PARAMETER_COUNT == 5_224_768


def test_baseline_has_exactly_the_official_parameters() -> None:
    model = build_model(psmnet_baseline_config(192))
    assert count_parameters(model) == OFFICIAL_PARAMETER_COUNT
    ours = {k: list(v.shape) for k, v in model.state_dict().items() if not k.endswith("num_batches_tracked")}
    mapped = {(k if k.startswith("feature_extraction.") else f"aggregation.{k}"): s for k, s in _official_layout()}
    assert ours == mapped   # one to one, same shapes


def test_import_matches_the_official_forward() -> None:
    state = _random_official_state()
    model = build_model(psmnet_baseline_config(192, spp_pools=POOLS))
    report = load_psmnet_into(model, _official_file_payload(state))
    assert len(report.loaded) == len(state) and report.kept_own_init == []
    assert sorted(report.negated) == [f"aggregation.classif{k}.2.weight" for k in (1, 2, 3)]
    assert count_official_parameters(model) == OFFICIAL_PARAMETER_COUNT
    gen = torch.Generator().manual_seed(1)
    left, right = torch.randn(1, 3, 32, 64, generator=gen), torch.randn(1, 3, 32, 64, generator=gen)
    model.eval()
    with torch.no_grad():
        ours = model(left, right)[0]
        expected = official_disparity(left, right, state, 192, POOLS)
    assert float(expected.std()) > 1.0          # a non-trivial disparity map
    torch.testing.assert_close(ours["disp"], expected, rtol=0, atol=2e-3)


def test_mismatching_file_names_the_keys() -> None:
    state = _random_official_state()
    state.pop("dres0.0.0.weight")
    state["classif1.2.weight"] = torch.zeros(1, 32, 5, 5, 5)
    model = build_model(psmnet_baseline_config(64))
    with pytest.raises(CheckpointError, match=r"dres0\.0\.0\.weight") as info:
        load_psmnet_into(model, _official_file_payload(state), "psmnet.tar")
    assert "classif1.2.weight" in str(info.value) and "psmnet.tar" in str(info.value)
    with pytest.raises(CheckpointError, match="backbone 'psmnet'"):
        load_psmnet_into(build_model(psmnet_baseline_config(64, backbone="gcnet")), {})


def test_a_state_dict_with_a_non_string_key_is_refused_naming_the_file() -> None:
    model = build_model(psmnet_baseline_config(64))
    with pytest.raises(CheckpointError, match=r"psmnet\.tar: no state dict found"):
        load_psmnet_into(model, {"state_dict": {0: torch.zeros(1), "dres0.0.0.weight": torch.zeros(1)}}, "psmnet.tar")


def test_wrapper_prefixes_are_stripped_in_any_number_and_order() -> None:
    from acfnet.models.psmnet_import import strip_wrapper_prefixes

    state = {"module._orig_mod.module.a.b": 1, "_orig_mod.x": 2, "y.module.z": 3, "module.": 4, "modulex.w": 5}
    assert strip_wrapper_prefixes(state) == {"a.b": 1, "x": 2, "y.module.z": 3, "": 4, "modulex.w": 5}


def test_convert_and_initialise_adaptive(tmp_path: Path) -> None:
    state = _random_official_state()
    src, dst = tmp_path / "pretrained_sceneflow.tar", tmp_path / "psmnet.pt"
    torch.save(_official_file_payload(state), src)
    assert cli_main(["convert-psmnet", str(src), str(dst), "--max-disp", "64"]) == 0
    payload = torch.load(dst, map_location="cpu", weights_only=True)
    assert payload["model_config"]["align_corners"] is True and payload["model_config"]["max_disp"] == 64
    baseline = build_model(psmnet_baseline_config(64))
    baseline.load_state_dict(payload["model"])
    torch.testing.assert_close(baseline.state_dict()["aggregation.classif2.2.weight"], -state["classif2.2.weight"])
    # AcfNet (adaptive) initialised from the official file and from our converted file: same backbone,
    # new layers (deconv upsampling, CENet) keep their own initialisation
    for source in (_official_file_payload(state), payload):
        model = build_model(psmnet_baseline_config(64, variant="adaptive", upsample="auto"))
        own = {k: v.clone() for k, v in model.state_dict().items() if k.startswith(("upsample.", "cenet."))}
        report = load_psmnet_into(model, source)
        assert report.kept_own_init and set(report.kept_own_init) <= set(own)
        loaded = model.state_dict()
        assert all(torch.equal(loaded[key], value) for key, value in own.items())
        mismatched = [key for key, value in baseline.state_dict().items()
                      if not key.endswith("num_batches_tracked") and not torch.equal(loaded[key], value)]
        assert mismatched == []
    with pytest.raises(CheckpointError, match="not found"):
        convert_psmnet_checkpoint(tmp_path / "missing.tar", dst)


class _Pickled:
    """An arbitrary class: a file holding it is refused by torch.load(weights_only=True)."""


def test_a_file_with_python_objects_is_refused_without_torchs_advice(tmp_path):
    # torch's own refusal says how to load the file anyway ("can still be loaded ... if you trust the source"),
    # in ANSI bold; the converters' message names the file and the reason only.
    src = tmp_path / "evil.tar"
    torch.save({"state_dict": {}, "obj": _Pickled()}, src)
    with pytest.raises(CheckpointError, match="refused") as info:
        convert_psmnet_checkpoint(src, tmp_path / "out.pt")
    message = str(info.value)
    assert "evil.tar" in message and "_Pickled" in message
    for advice in ("weights_only=False", "can still be", "trust", "\x1b["):
        assert advice not in message
    assert not (tmp_path / "out.pt").exists()


def test_a_truncated_download_is_named_as_a_possible_cause(tmp_path):
    # The official PSMNet files are in torch's legacy (non-zip) format: cut short, their pickle may end in a
    # half-read global, which torch.load(weights_only=True) refuses like an unsafe object.
    whole = tmp_path / "whole.tar"
    torch.save({"state_dict": {"module.a": torch.zeros(3)}}, whole, _use_new_zipfile_serialization=False)
    data = whole.read_bytes()
    src = tmp_path / "pretrained_sceneflow.tar"
    refused = 0
    for length in range(1, len(data)):
        src.write_bytes(data[:length])
        with pytest.raises(CheckpointError, match=r"pretrained_sceneflow\.tar") as info:
            convert_psmnet_checkpoint(src, tmp_path / "out.pt")
        text = str(info.value).split("pretrained_sceneflow.tar: ", 1)[1]  # tmp_path itself says "truncated"
        assert "truncated" in text, (length, text)
        refused += text.startswith("refused")
    assert refused > 0   # the case this is about does occur


def test_running_out_of_memory_is_not_reported_as_a_bad_file(tmp_path, monkeypatch):
    src = tmp_path / "pretrained_sceneflow.tar"
    torch.save({"state_dict": {"module.a": torch.zeros(3)}}, src)

    def out_of_memory(*args, **kwargs):
        raise MemoryError

    monkeypatch.setattr(torch, "load", out_of_memory)
    with pytest.raises(MemoryError):
        convert_psmnet_checkpoint(src, tmp_path / "out.pt")
