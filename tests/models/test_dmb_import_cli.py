"""A converted DMB AcfNet file through the commands a user runs: ``convert-dmb``, ``predict`` (the authors'
disparity), ``evaluate`` (the recorded options, refused config), ``train.init_checkpoint`` (every tensor)."""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from acfnet.__main__ import _pair_item, main
from acfnet.data import read_image, read_pfm, write_image, write_pfm
from acfnet.engine.init_weights import load_initial_weights
from acfnet.errors import CheckpointError
from acfnet.models.config import ModelConfig
from acfnet.models.dmb_import import convert_dmb_checkpoint
from acfnet.models.record import read_model_record
from acfnet.models.stereo import build_model

from .dmb_files import SMALL_POOLS, mmcv_payload, random_dmb_state
from .dmb_reference import dmb_forward

#: what a config must say to agree with the converted D = 48 file (the evaluate refusal names these keys).
AGREE = ["model.max_disp=48", "model.cenet_channels=16", "model.cenet_bias=false", "model.hourglass3_presqu=pre2",
         "model.align_corners=true", "model.spp_pools=[8,4,2,1]"]


@pytest.fixture(autouse=True)
def _one_torch_thread(one_torch_thread):
    """Every test here runs with one torch thread (tests/conftest.py)."""


@pytest.fixture
def converted(tmp_path: Path) -> tuple[Path, dict]:
    """A D = 48 DMB file with random tensors, converted (small SPP pools, so 32×64 pairs run)."""
    state = random_dmb_state(48)
    torch.save(mmcv_payload(state, prefix="module."), tmp_path / "dmb.pth")
    return convert_dmb_checkpoint(tmp_path / "dmb.pth", tmp_path / "acfnet.pt", spp_pools=SMALL_POOLS), state


def _predict(tmp_path: Path, ckpt: Path) -> tuple[Path, np.ndarray, Path, Path]:
    rng = np.random.default_rng(0)
    scene = tmp_path / "middlebury" / "Pair"
    scene.mkdir(parents=True)
    left, right = scene / "im0.png", scene / "im1.png"
    write_image(left, rng.integers(0, 255, (32, 64, 3), dtype=np.uint8))
    write_image(right, rng.integers(0, 255, (32, 64, 3), dtype=np.uint8))
    out = tmp_path / "pred"
    args = ["predict", "--checkpoint", str(ckpt), str(left), str(right), "--out", str(out), "--device", "cpu"]
    assert main(args) == 0
    return scene, read_pfm(out / "disparity.pfm"), left, right


def test_predict_gives_the_authors_disparity(tmp_path: Path, converted) -> None:
    ckpt, state = converted
    _, disp, left, right = _predict(tmp_path, ckpt)
    batch = _pair_item(left, right, 16)                       # the images as predict feeds them to the model
    with torch.no_grad():
        expected = dmb_forward(batch["left"], batch["right"], state, SMALL_POOLS)["disps"][0][0].numpy()
    assert disp.shape == expected.shape == (32, 64)
    assert float(np.abs(disp - expected).max()) <= 1e-2 and float(np.abs(disp - expected).mean()) <= 1e-3
    assert float(expected.std()) > 1.0
    info = json.loads((tmp_path / "pred" / "prediction.json").read_text())
    assert info["model"] == {"backbone": "psmnet", "variant": "adaptive", "max_disp": 48}
    assert (tmp_path / "pred" / "confidence.png").is_file() and (tmp_path / "pred" / "sigma.png").is_file()


def test_evaluate_uses_the_recorded_options(tmp_path: Path, converted, capsys) -> None:
    ckpt, _ = converted
    scene, disp, _, _ = _predict(tmp_path, ckpt)
    write_pfm(scene / "disp0GT.pfm", disp.astype(np.float32))   # ground truth: the prediction itself
    data = ["data.dataset=middlebury", f"data.root={scene.parent}", "data.num_workers=0", "tracking.enabled=false",
            "eval.plots=false", "eval.max_samples=null"]
    capsys.readouterr()
    refused = main(["evaluate", "sceneflow_acfnet_adaptive", *data, "--checkpoint", str(ckpt),
                    "--out", str(tmp_path / "refused")])
    err = capsys.readouterr().err
    assert refused == 2 and "model.hourglass3_presqu: checkpoint pre2, config pre1" in err
    assert "model.cenet_bias: checkpoint false, config true" in err
    out = tmp_path / "agreed"
    assert main(["evaluate", "sceneflow_acfnet_adaptive", *data, *AGREE, "--checkpoint", str(ckpt),
                 "--out", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())["metrics"]
    epe = [v for k, v in metrics.items() if k.split("/")[-1] == "epe"]
    assert epe and float(epe[0]) < 1e-4


def test_init_checkpoint_loads_every_tensor(tmp_path: Path, converted, caplog) -> None:
    ckpt, _ = converted
    payload = torch.load(ckpt, map_location="cpu", weights_only=True)
    cfg = read_model_record(payload, str(ckpt)).model_config
    model = build_model(cfg)
    load_initial_weights(model, str(ckpt), strict=True)
    loaded = model.state_dict()
    assert all(torch.equal(loaded[k], v) for k, v in payload["model"].items())   # the CENets and deconvs too
    assert any(k.startswith("cenet.") for k in payload["model"])
    # fine-tuning under the official PSMNet wiring: loads, and says that the function changes
    other = build_model(ModelConfig(**{**cfg.__dict__, "hourglass3_presqu": "pre1"}))
    with caplog.at_level(logging.WARNING):
        load_initial_weights(other, str(ckpt), strict=True)
    assert any("model.hourglass3_presqu: weights pre2, model pre1" in r.getMessage() for r in caplog.records)


def test_convert_dmb_command(tmp_path: Path, capsys) -> None:
    torch.save(mmcv_payload(random_dmb_state(48)), tmp_path / "dmb.pth")
    assert main(["convert-dmb", str(tmp_path / "dmb.pth"), str(tmp_path / "ours.pt")]) == 0
    said = capsys.readouterr().out
    assert "max_disp=48" in said and "model.hourglass3_presqu=pre2" in said
    torch.save({"state_dict": {"module.dres0.0.0.weight": torch.zeros(32, 64, 3, 3, 3)}}, tmp_path / "psmnet.tar")
    assert main(["convert-dmb", str(tmp_path / "psmnet.tar"), str(tmp_path / "bad.pt")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "psmnet.tar" in err and not (tmp_path / "bad.pt").exists()


def test_kitti_submit_runs_the_converted_model(tmp_path: Path, converted) -> None:
    from acfnet.data import read_kitti_disparity
    from acfnet.data.synthetic import write_kitti_layout

    ckpt, _ = converted
    root = tmp_path / "kitti"
    write_kitti_layout(root, num_train=1, num_test=1, height=32, width=64, max_disp=40)
    out = tmp_path / "submit"
    settings = [f"data.root={root}", "train.init_checkpoint=null", "data.num_workers=0", "tracking.enabled=false",
                *AGREE]
    assert main(["kitti-submit", "kitti2015_acfnet_adaptive", *settings, "--checkpoint", str(ckpt), "--out",
                 str(out), "--no-zip"]) == 0
    disp = read_kitti_disparity(out / "disp_0" / "000000_10.png")
    assert disp.shape == (32, 64) and np.isfinite(disp).all() and float(disp.max()) > 0


def test_a_raw_dmb_file_is_pointed_at_convert_dmb(tmp_path: Path, capsys) -> None:
    raw = tmp_path / "AcfNet_sceneflow.pth"
    torch.save(mmcv_payload(random_dmb_state(48)), raw)
    left, right = tmp_path / "l.png", tmp_path / "r.png"
    rng = np.random.default_rng(0)
    for path in (left, right):
        write_image(path, rng.integers(0, 255, (32, 64, 3), dtype=np.uint8))
    capsys.readouterr()
    assert main(["predict", "--checkpoint", str(raw), str(left), str(right), "--out", str(tmp_path / "p")]) == 2
    assert "convert-dmb" in capsys.readouterr().err
    model = build_model(ModelConfig(max_disp=48, spp_pools=SMALL_POOLS))
    with pytest.raises(CheckpointError, match="convert-dmb"):
        load_initial_weights(model, str(raw), strict=True)


@pytest.mark.slow
def test_full_size_pair_through_convert_dmb_and_predict(tmp_path: Path) -> None:
    """The issue's acceptance check: D = 192, the authors' SPP pools, a 368×448 pair through ``convert-dmb``
    and ``predict``, against the reference forward: ≤ 1e-2 px max, ≤ 1e-3 px mean (fp32; about 2 min on CPU)."""
    state = random_dmb_state(192)
    torch.save(mmcv_payload(state, prefix="module."), tmp_path / "dmb.pth")
    assert main(["convert-dmb", str(tmp_path / "dmb.pth"), str(tmp_path / "ours.pt")]) == 0
    rng = np.random.default_rng(0)
    left, right = tmp_path / "left.png", tmp_path / "right.png"
    for path in (left, right):
        write_image(path, rng.integers(0, 255, (368, 448, 3), dtype=np.uint8))
    start = time.perf_counter()
    out = tmp_path / "pred"
    assert main(["predict", "--checkpoint", str(tmp_path / "ours.pt"), str(left), str(right), "--out", str(out),
                 "--device", "cpu"]) == 0
    seconds = time.perf_counter() - start
    batch = _pair_item(left, right, 16)
    with torch.no_grad():
        expected = dmb_forward(batch["left"], batch["right"], state)
    disp = read_pfm(out / "disparity.pfm")
    error = np.abs(disp - expected["disps"][0][0].numpy())
    assert disp.shape == (368, 448) and float(expected["disps"][0].std()) > 1.0
    assert float(error.max()) <= 1e-2 and float(error.mean()) <= 1e-3
    confidence = read_image(out / "confidence.png")[..., 0].astype(np.float64) / 255.0   # v = round(255 f)
    assert float(np.abs(confidence - expected["confs"][0][0].numpy()).max()) <= 0.5 / 255 + 1e-4
    print(f"368x448 D=192 via predict: |Δdisp| max {error.max():.2e} px, mean {error.mean():.2e} px "
          f"(predict {seconds:.0f} s)")
