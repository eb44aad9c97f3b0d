"""train.init_checkpoint with a converted official PSMNet file initialises uniform/adaptive backbones."""

from __future__ import annotations

from pathlib import Path

import torch

from acfnet.engine.init_weights import load_initial_weights
from acfnet.models.config import ModelConfig
from acfnet.models.psmnet_import import convert_psmnet_checkpoint
from acfnet.models.stereo import build_model


def official_file(path: Path) -> dict[str, torch.Tensor]:
    """A random checkpoint in the official layout ({"state_dict"}, module. prefixes) from our baseline's keys."""
    torch.manual_seed(1)
    baseline = build_model(ModelConfig(variant="baseline", upsample="trilinear", align_corners=True, max_disp=32))
    state = {}
    for key, value in baseline.state_dict().items():
        name = key.removeprefix("aggregation.")
        random = torch.randn_like(value.float()).to(value.dtype)
        state[f"module.{name}"] = random if value.is_floating_point() else value
    torch.save({"state_dict": state}, path)
    return state


def test_adaptive_model_starts_from_psmnet_backbone(tmp_path: Path) -> None:
    official = official_file(tmp_path / "official.tar")
    convert_psmnet_checkpoint(tmp_path / "official.tar", tmp_path / "psmnet.pt")
    torch.manual_seed(2)
    model = build_model(ModelConfig(variant="adaptive", max_disp=32))
    own_init = {k: v.clone() for k, v in model.state_dict().items()}
    load_initial_weights(model, str(tmp_path / "psmnet.pt"))
    state = model.state_dict()
    fe = "feature_extraction.firstconv.0.0.weight"
    torch.testing.assert_close(state[fe], official[f"module.{fe}"])
    # our cost = −their score: the last conv of each classifier is negated
    torch.testing.assert_close(state["aggregation.classif3.2.weight"], -official["module.classif3.2.weight"])
    new_layers = [k for k in state if not k.startswith(("feature_extraction.", "aggregation."))]
    assert new_layers, "adaptive has upsampling and CENet layers"
    for key in new_layers:
        torch.testing.assert_close(state[key], own_init[key])
