"""The command line: train / evaluate / predict / kitti-submit / convert-psmnet, and its one-line errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from acfnet.__main__ import main
from acfnet.config import load_config, to_dict
from acfnet.data import read_kitti_disparity, read_pfm, write_image
from acfnet.engine.checkpoint import save_checkpoint
from acfnet.models.stereo import build_model

TINY = [
    "model.max_disp=16",
    "model.spp_pools=[8,4,2,1]",
    "data.crop=[32,64]",
    "data.synthetic.height=32",
    "data.synthetic.width=64",
    "data.synthetic.num_train=4",
    "data.synthetic.num_val=2",
    "tracking.enabled=false",
    "train.batch_size=2",
    "train.progress=false",
    "eval.plots=false",
]


@pytest.fixture(autouse=True)
def _one_torch_thread(one_torch_thread):
    """Every test here runs with one torch thread (tests/conftest.py)."""


def _checkpoint(tmp_path, name="synthetic_acfnet_adaptive", overrides=()):
    """An untrained tiny model saved as a training checkpoint (it stores its config)."""
    cfg = load_config(name, [*TINY, *overrides])
    torch.manual_seed(0)
    model = build_model(cfg.model, s=cfg.loss.s, eps=cfg.loss.eps)
    path = save_checkpoint(
        tmp_path / f"{name}.pt",
        {"format": "acfnet-checkpoint", "step": 0, "model": model.state_dict(), "config": to_dict(cfg)},
    )
    return cfg, model, path


def _pair(tmp_path, height=30, width=50, right_width=None):
    rng = np.random.default_rng(0)
    left = rng.integers(0, 255, (height, width, 3), dtype=np.uint8)
    right = rng.integers(0, 255, (height, right_width or width, 3), dtype=np.uint8)
    write_image(tmp_path / "left.png", left)
    write_image(tmp_path / "right.png", right)
    return tmp_path / "left.png", tmp_path / "right.png"


def test_predict_outputs_read_back_to_the_same_disparity(tmp_path, capsys):
    cfg, model, ckpt = _checkpoint(tmp_path)
    left, right = _pair(tmp_path)  # 30x50: padded to 32x64 and cropped back
    out = tmp_path / "pred"
    assert (
        main(["predict", "--checkpoint", str(ckpt), str(left), str(right), "--out", str(out), "--device", "cpu"]) == 0
    )
    # The same prediction computed directly.
    from acfnet.__main__ import _pair_item
    from acfnet.data import unpad
    from acfnet.models.stereo import prepare_model

    batch = _pair_item(left, right, 16)
    # prepared as the CLI prepares it: the memory layouts (model.channels_last) change float rounding
    model = prepare_model(model, "cpu")
    model.eval()
    with torch.inference_mode():
        output = model(batch["left"], batch["right"])[-1]
    expected = unpad(output["disp"][0], batch["pad"][0]).numpy()
    assert expected.shape == (30, 50)
    np.testing.assert_array_equal(read_pfm(out / "disparity.pfm"), expected)  # PFM: exact
    png = read_kitti_disparity(out / "disparity.png")
    assert np.nanmax(np.abs(png - expected)) <= 1 / 512 + 1e-6  # PNG: to 1/256 (rounded)
    info = json.loads((out / "prediction.json").read_text())
    assert info["size"] == [30, 50] and "sigma.png" in info["files"] and "confidence.png" in info["files"]
    from acfnet.data import read_image

    sigma_png = read_image(out / "sigma.png")[..., 0].astype(np.float64)
    sigma = unpad(output["sigma"][0], batch["pad"][0]).numpy()
    np.testing.assert_allclose(cfg.loss.eps + cfg.loss.s * sigma_png / 255, sigma, atol=0.5 / 255 + 1e-6)
    for kind in ("disparity", "sigma", "confidence"):  # coloured previews with a colour bar beside the exact files
        assert f"{kind}_preview.png" in info["files"] and read_image(out / f"{kind}_preview.png").shape[1] == 600
    assert "wrote" in capsys.readouterr().out


def test_predict_refuses_images_of_different_sizes(tmp_path, capsys):
    _, _, ckpt = _checkpoint(tmp_path)
    left, right = _pair(tmp_path, right_width=52)
    code = main(["predict", "--checkpoint", str(ckpt), str(left), str(right), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("error: ") and err.count("\n") == 1
    assert "30x50" in err and "30x52" in err and "Traceback" not in err


def test_missing_checkpoint_is_one_line_exit_2(tmp_path, capsys):
    left, right = _pair(tmp_path)
    code = main(["predict", "--checkpoint", str(tmp_path / "none.pt"), str(left), str(right), "--out", "x"])
    err = capsys.readouterr().err
    assert code == 2 and "none.pt: checkpoint not found" in err and err.count("\n") == 1


def test_checkpoint_of_another_architecture_names_the_tensors(tmp_path, capsys):
    _, _, uniform_ckpt = _checkpoint(tmp_path, "synthetic_acfnet_uniform")
    options = ["--checkpoint", str(uniform_ckpt), "--out", str(tmp_path)]
    # The checkpoint records its variant: the adaptive config is refused before any tensor is compared ...
    assert main(["evaluate", "synthetic_acfnet_adaptive", *TINY, *options]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: model.variant") and "checkpoint uniform, config adaptive" in err
    # ... and forcing the variant on the command line leaves the tensors to disagree, named one by one.
    assert main(["evaluate", "synthetic_acfnet_adaptive", *TINY, "model.variant=adaptive", *options]) == 2
    err = capsys.readouterr().err
    assert "does not match the model architecture" in err
    assert "missing in the checkpoint" in err and "cenet." in err


def test_bad_config_is_one_line_and_debug_shows_the_traceback(tmp_path, capsys):
    assert main(["train", "synthetic_psmnet", "train.lr=-1", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: train.lr") and err.count("\n") == 1
    from acfnet.errors import ConfigError

    with pytest.raises(ConfigError):
        main(["--debug", "train", "synthetic_psmnet", "train.lr=-1", "--out", str(tmp_path)])


def test_train_then_evaluate_a_tiny_psmnet_through_the_cli(tmp_path, capsys):
    out = tmp_path / "run"
    args = ["synthetic_psmnet", *TINY, "train.max_steps=2", "train.checkpoint_every=1"]
    assert main(["train", *args, "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["steps"] == 2 and summary["last_checkpoint"].endswith("step-00000002.pt")
    assert "epe" in summary["final_metrics"] and summary["best_checkpoint"]
    assert (out / "config.yaml").is_file() and (out / "metrics.jsonl").is_file()
    assert main(["evaluate", *args, "--checkpoint", summary["last_checkpoint"], "--out", str(tmp_path / "ev")]) == 0
    printed = capsys.readouterr().out
    assert "EPE" in printed
    metrics = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    assert metrics  # written by evaluate_model
    # Running the same command again resumes: nothing left to do, same step count.
    assert main(["train", *args, "--out", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["steps"] == 2


def test_kitti_submit_refuses_other_datasets(tmp_path, capsys):
    _, _, ckpt = _checkpoint(tmp_path)
    code = main(["kitti-submit", "synthetic_acfnet_adaptive", *TINY, "--checkpoint", str(ckpt), "--out", str(tmp_path)])
    assert code == 2 and "kitti2015 or kitti2012" in capsys.readouterr().err


def test_kitti_submit_writes_disp_0_pngs_and_a_zip(tmp_path, capsys):
    import zipfile

    from acfnet.data.synthetic import write_kitti_layout

    root = tmp_path / "kitti"
    write_kitti_layout(root, num_train=2, num_test=2, height=30, width=50, max_disp=15)
    kitti = ["data.dataset=kitti2015", f"data.root={root}", "data.num_workers=0", "train.init_checkpoint=null"]
    _, _, ckpt = _checkpoint(tmp_path, "kitti2015_acfnet_adaptive", kitti)
    out = tmp_path / "submit"
    code = main(
        ["kitti-submit", "kitti2015_acfnet_adaptive", *TINY, *kitti, "--checkpoint", str(ckpt), "--out", str(out)]
    )
    assert code == 0, capsys.readouterr().err
    pngs = sorted(p.name for p in (out / "disp_0").iterdir())
    assert pngs == ["000000_10.png", "000001_10.png"]
    disp = read_kitti_disparity(out / "disp_0" / "000000_10.png")
    assert disp.shape == (30, 50) and np.isfinite(disp).all()  # full size, every pixel predicted
    with zipfile.ZipFile(out / "kitti2015_submission.zip") as bundle:
        assert sorted(bundle.namelist()) == ["disp_0/000000_10.png", "disp_0/000001_10.png"]
    assert sorted(p.name for p in out.iterdir()) == ["disp_0", "kitti2015_submission.zip"]  # no temp file left


def test_convert_psmnet_then_predict_without_a_config(tmp_path, capsys):
    from acfnet.models.psmnet_import import SCORE_KEYS, psmnet_baseline_config

    torch.manual_seed(0)
    ours = build_model(psmnet_baseline_config(192)).state_dict()
    # The official file layout: {"state_dict": {"module.<key>": tensor}}, aggregation keys at the top level.
    official = {
        "module." + (k[len("aggregation.") :] if k.startswith("aggregation.") else k): v for k, v in ours.items()
    }
    src, dst = tmp_path / "pretrained_sceneflow.tar", tmp_path / "psmnet.pt"
    torch.save({"state_dict": official}, src)
    assert main(["convert-psmnet", str(src), str(dst)]) == 0
    assert "init_checkpoint" in capsys.readouterr().out
    from acfnet.engine.evaluate import load_trained_model

    loaded = load_trained_model(dst, device="cpu")  # the converted file carries its model config
    assert loaded.model_config == psmnet_baseline_config(192) and loaded.config is None
    state = loaded.model.state_dict()
    negated = {f"aggregation.{k}" for k in SCORE_KEYS}  # score → cost (conventions "Importing PSMNet checkpoints")
    assert all(torch.equal(state[k], -ours[k] if k in negated else ours[k]) for k in ours)
    left, right = _pair(tmp_path, height=32, width=48)  # smaller than the official SPP pools allow
    assert main(["predict", "--checkpoint", str(dst), str(left), str(right), "--out", str(tmp_path / "p")]) == 2
    assert "needs at least 256 pixels per side" in capsys.readouterr().err
    assert main(["convert-psmnet", str(tmp_path / "missing.tar"), str(dst)]) == 2
    assert capsys.readouterr().err.startswith("error: ")
