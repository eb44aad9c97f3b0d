"""A checkpoint carries its model: ``evaluate`` / ``kitti-submit`` score the weights under the options they were
trained with, whatever the evaluating config's model section says (issue #16).

The check is end to end through the command line: ``predict`` writes the disparity of one pair; that disparity
becomes the ground truth of a one-scene Middlebury folder; ``evaluate`` of the same checkpoint on that folder
must then score (nearly) zero error. Under other model semantics (a different ``align_corners``) the same
weights give another disparity and a clearly non-zero error, so the check can fail.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest
import torch

from acfnet.__main__ import main
from acfnet.config import load_config, to_dict
from acfnet.data import read_pfm, write_image, write_pfm
from acfnet.engine.checkpoint import save_checkpoint
from acfnet.models.record import MODEL_OPTIONS_KEY, model_record
from acfnet.models.stereo import build_model

#: tiny models on 30×50 pairs (padded to 32×64): D = 16, SPP pools fit the 8×16 quarter-resolution features.
TINY = [
    "model.max_disp=16",
    "model.spp_pools=[8,4,2,1]",
    "model.gcnet_res_blocks=1",
    "data.crop=[32,64]",
    "data.synthetic.height=32",
    "data.synthetic.width=64",
    "data.num_workers=0",
    "tracking.enabled=false",
    "eval.plots=false",
]
#: the checkpoint's non-default options that change no tensor shape: a default config disagrees on them.
TRAINED_WITH = ["model.align_corners=true", "loss.s=0.5", "loss.eps=0.25"]
#: (config, backbone-specific overrides); each trained with TRAINED_WITH.
VARIANTS = {
    "psmnet-baseline": ("synthetic_psmnet", []),
    "psmnet-uniform": ("synthetic_acfnet_uniform", []),
    "psmnet-adaptive": ("synthetic_acfnet_adaptive", []),
    "gcnet-baseline": ("synthetic_gcnet_acf", ["model.variant=baseline", "model.upsample=trilinear"]),
    "gcnet-adaptive": ("synthetic_gcnet_acf", ["model.upsample=trilinear"]),
}


@pytest.fixture(autouse=True)
def _one_torch_thread(one_torch_thread):
    """Every test here runs with one torch thread (tests/conftest.py)."""


def _checkpoint(path: Path, config: str, overrides: list[str]) -> Path:
    """An untrained tiny model saved as a training checkpoint: its config and its model record."""
    cfg = load_config(config, [*TINY, *overrides])
    torch.manual_seed(0)
    model = build_model(cfg.model, s=cfg.loss.s, eps=cfg.loss.eps)
    payload = {
        "format": "acfnet-checkpoint",
        "step": 0,
        "model": model.state_dict(),
        "config": to_dict(cfg),
        MODEL_OPTIONS_KEY: model_record(cfg.model, s=cfg.loss.s, eps=cfg.loss.eps),
    }
    return save_checkpoint(path, payload)


def _predict_into_middlebury(tmp_path: Path, ckpt: Path, size: tuple[int, int] = (30, 50)) -> tuple[Path, np.ndarray]:
    """``predict`` one random pair of ``size`` (H, W), and a Middlebury scene folder whose ground truth is that
    prediction."""
    rng = np.random.default_rng(0)
    scene = tmp_path / "middlebury" / "Pair"
    scene.mkdir(parents=True)
    write_image(scene / "im0.png", rng.integers(0, 255, (*size, 3), dtype=np.uint8))
    write_image(scene / "im1.png", rng.integers(0, 255, (*size, 3), dtype=np.uint8))
    out = tmp_path / "pred"
    args = ["predict", "--checkpoint", str(ckpt), str(scene / "im0.png"), str(scene / "im1.png"), "--out", str(out)]
    assert main([*args, "--device", "cpu"]) == 0
    disp = read_pfm(out / "disparity.pfm")
    write_pfm(scene / "disp0GT.pfm", disp.astype(np.float32))
    return scene.parent, disp


def _evaluate(tmp_path: Path, config: str, overrides: list[str], ckpt: Path, root: Path, name: str,
              tiny: bool = True) -> dict:
    out = tmp_path / name
    data = ["data.dataset=middlebury", f"data.root={root}", "eval.max_samples=null"]
    base = TINY if tiny else []
    code = main(["evaluate", config, *base, *data, *overrides, "--checkpoint", str(ckpt), "--out", str(out)])
    assert code == 0
    return json.loads((out / "metrics.json").read_text())


def _epe(metrics: dict) -> float:
    found = [v for k, v in metrics["metrics"].items() if k.split("/")[-1] == "epe"]
    assert found, f"no EPE in {sorted(metrics['metrics'])}"
    return float(found[0])


@pytest.mark.parametrize("case", list(VARIANTS), ids=list(VARIANTS))
def test_evaluate_scores_the_disparity_predict_gives(tmp_path, capsys, case):
    config, extra = VARIANTS[case]
    ckpt = _checkpoint(tmp_path / "model.pt", config, [*extra, *TRAINED_WITH])
    root, disp = _predict_into_middlebury(tmp_path, ckpt)
    assert np.isfinite(disp).all() and disp.shape == (30, 50)
    # A config whose model section differs only in runtime options (layout, chunked inference) and which is
    # told the checkpoint's options on the command line: the same disparity.
    runtime = ["model.channels_last=false", "model.inference_chunk_rows=8"]
    same = _evaluate(tmp_path, config, [*extra, *runtime, *TRAINED_WITH], ckpt, root, "same")
    assert _epe(same) < 1e-4
    # The evaluating config disagrees on align_corners (its default): refused, naming the key and both values.
    capsys.readouterr()
    data = ["data.dataset=middlebury", f"data.root={root}"]
    refused = main(["evaluate", config, *TINY, *data, *extra, "--checkpoint", str(ckpt), "--out", str(tmp_path / "r")])
    err = capsys.readouterr().err
    assert refused == 2 and err.startswith("error: model.align_corners")
    assert "model.align_corners: checkpoint true, config false" in err and "model.align_corners=true" in err
    assert not (tmp_path / "r" / "metrics.json").exists()


def test_an_override_on_the_command_line_is_used_and_said(tmp_path, caplog):
    ckpt = _checkpoint(tmp_path / "model.pt", "synthetic_psmnet", TRAINED_WITH)
    root, _ = _predict_into_middlebury(tmp_path, ckpt)
    with caplog.at_level(logging.WARNING):
        other = _evaluate(tmp_path, "synthetic_psmnet", ["model.align_corners=false"], ckpt, root, "other")
    said = [r.getMessage() for r in caplog.records if "model.align_corners=false" in r.getMessage()]
    assert said and "from the command line replaces the checkpoint's true" in said[0]
    # Other semantics, other disparity: the error against the checkpoint's own prediction is far from zero.
    assert _epe(other) > 0.01


def test_a_converted_psmnet_file_evaluates_with_its_recorded_options(tmp_path, capsys):
    """The issue's case: PSMNet weights (align_corners true, trilinear) evaluated with sceneflow_psmnet
    (align_corners false): refused as it is, and the prediction's own score once the options agree."""
    from acfnet.models.psmnet_import import convert_psmnet_checkpoint, psmnet_baseline_config

    torch.manual_seed(0)
    ours = build_model(psmnet_baseline_config(16)).state_dict()
    official = {"module." + k.removeprefix("aggregation."): v for k, v in ours.items()}
    torch.save({"state_dict": official}, tmp_path / "official.tar")
    ckpt = convert_psmnet_checkpoint(tmp_path / "official.tar", tmp_path / "psmnet.pt", max_disp=16)
    record = torch.load(ckpt, weights_only=True)[MODEL_OPTIONS_KEY]["options"]  # convert-psmnet records it
    assert record["model.align_corners"] is True and record["model.upsample"] == "trilinear"
    root, _ = _predict_into_middlebury(tmp_path, ckpt, size=(256, 256))  # the official SPP pools need 256 px
    capsys.readouterr()
    data = ["model.max_disp=16", "data.num_workers=0", "tracking.enabled=false", "eval.plots=false",
            "data.dataset=middlebury", f"data.root={root}"]
    code = main(["evaluate", "sceneflow_psmnet", *data, "--checkpoint", str(ckpt), "--out", str(tmp_path / "e")])
    err = capsys.readouterr().err
    assert code == 2 and "model.align_corners: checkpoint true, config false" in err
    assert not (tmp_path / "e").exists()
    agreed = _evaluate(tmp_path, "sceneflow_psmnet", [*data, "model.align_corners=true"], ckpt, root, "agreed",
                       tiny=False)
    assert _epe(agreed) < 1e-4


def test_kitti_submit_builds_the_recorded_model(tmp_path, capsys):
    from acfnet.data import read_kitti_disparity
    from acfnet.data.synthetic import write_kitti_layout

    root = tmp_path / "kitti"
    write_kitti_layout(root, num_train=1, num_test=1, height=30, width=50, max_disp=15)
    kitti = ["data.dataset=kitti2015", f"data.root={root}", "train.init_checkpoint=null"]
    ckpt = _checkpoint(tmp_path / "model.pt", "kitti2015_acfnet_adaptive", [*kitti, *TRAINED_WITH])
    out = tmp_path / "submit"
    command = ["kitti-submit", "kitti2015_acfnet_adaptive", *TINY, *kitti]
    capsys.readouterr()
    assert main([*command, "--checkpoint", str(ckpt), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: model.align_corners, loss.s, loss.eps")
    assert "loss.s: checkpoint 0.5, config 1.0" in err
    assert not out.exists()
    assert main([*command, *TRAINED_WITH, "--checkpoint", str(ckpt), "--out", str(out)]) == 0
    # the submitted map is predict's disparity of the same pair (KITTI PNG: to 1/256 px)
    left = next((root / "testing" / "image_2").glob("*.png"))
    pred = tmp_path / "pred"
    right = root / "testing" / "image_3" / left.name
    predict = ["predict", "--checkpoint", str(ckpt), str(left), str(right), "--out", str(pred), "--device", "cpu"]
    assert main(predict) == 0
    submitted = read_kitti_disparity(out / "disp_0" / left.name)
    assert np.nanmax(np.abs(submitted - read_pfm(pred / "disparity.pfm"))) <= 1 / 512 + 1e-4
