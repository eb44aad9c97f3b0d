"""evaluate_model with a fake model: unpadding, occlusion, metrics, JSON / table / plots."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from torch import nn
from torch.utils.data import DataLoader

from acfnet.data.synthetic import generate_stereo_sample
from acfnet.data.transforms import collate, pad_item
from acfnet.evaluation.occlusion import occlusion_from_disparities_np
from acfnet.evaluation.run import PER_SAMPLE_KEY, evaluate_model
from acfnet.reference import metrics as oracle

MAX_DISP = 16
HEIGHT, WIDTH = 20, 40  # padded to 32 × 48: pad (top, right) = (12, 8)


class FakeStereo(nn.Module):
    """Returns the contract's output list: disparity = left channel 0, σ = left channel 1, and a cost volume
    with its minimum at that disparity. Padding (zeros) therefore predicts disparity 0."""

    def __init__(self, adaptive: bool = True) -> None:
        super().__init__()
        self.adaptive = adaptive
        self.unused = nn.Parameter(torch.zeros(()))
        self.calls = 0

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> list[dict[str, torch.Tensor]]:
        assert not self.training, "evaluate_model must put the model in eval mode"
        self.calls += 1
        disp = left[:, 0]
        d = torch.arange(MAX_DISP, dtype=left.dtype).view(1, -1, 1, 1)
        output = {"disp": disp, "cost": 3.0 * (d - disp[:, None]).abs()}
        if self.adaptive:
            output["sigma"] = left[:, 1]
        return [{"disp": torch.full_like(disp, 99.0)}, output]  # only the last output counts


def _items(count: int, *, with_noc: bool, seed: int = 0) -> tuple[list[dict], list[dict[str, np.ndarray]]]:
    rng = np.random.default_rng(seed)
    items, truth = [], []
    for index in range(count):
        sample = generate_stereo_sample(index, height=HEIGHT, width=WIDTH, max_disp=MAX_DISP, min_shapes=1)
        gt = sample.disp.astype(np.float64)
        gt[rng.random(gt.shape) < 0.1] = np.nan
        pred = np.nan_to_num(sample.disp) + rng.normal(0, 1.5, gt.shape) * (rng.random(gt.shape) < 0.4)
        sigma = 1.0 + np.abs(pred - np.nan_to_num(sample.disp)) / 10.0  # σ ranks the error perfectly
        left = torch.zeros(3, HEIGHT, WIDTH)
        left[0], left[1] = torch.from_numpy(pred).float(), torch.from_numpy(sigma).float()
        item = {
            "left": left,
            "right": torch.zeros(3, HEIGHT, WIDTH),
            "disp": torch.from_numpy(gt).float(),
            "disp_right": torch.from_numpy(sample.disp_right),
            "pad": torch.zeros(2, dtype=torch.int64),
            "name": f"test/{index:03d}",
        }
        if with_noc:
            item["noc_mask"] = torch.from_numpy(sample.noc_mask)
        items.append(pad_item(item, 12, 8))
        truth.append(
            {
                "pred": left[0].double().numpy(),
                "gt": item["disp"].double().numpy(),
                "disp_right": sample.disp_right,
                "noc": sample.noc_mask,
            }
        )
    return items, truth


def _assert_png(path: Path, min_size: int = 100) -> None:
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    image = cv2.imread(str(path))
    assert image is not None and min(image.shape[:2]) >= min_size


def test_sceneflow_with_left_right_occlusion(tmp_path: Path) -> None:
    items, truth = _items(3, with_noc=False)
    loader = DataLoader(items, batch_size=2, collate_fn=collate)
    model = FakeStereo().train()
    result = evaluate_model(
        model, loader, benchmark="sceneflow", max_disp=MAX_DISP, device="cpu", out_dir=tmp_path, max_plot_samples=2
    )
    assert model.training and model.calls == 2

    per_image = {"epe": [], "noc/epe": [], "occ/bad3": []}
    for t in truth:
        gt = t["gt"]
        pred = t["pred"]
        occ, noc = occlusion_from_disparities_np(gt, t["disp_right"].astype(np.float64))
        scored = np.isfinite(gt) & (np.nan_to_num(gt, nan=-1) >= 0) & (np.nan_to_num(gt, nan=-1) < MAX_DISP)
        per_image["epe"].append(oracle.epe(pred, gt, scored))
        per_image["noc/epe"].append(oracle.epe(pred, gt, scored & noc))
        per_image["occ/bad3"].append(oracle.bad_pixel_rate(pred, gt, scored & occ, 3.0))
    for key, values in per_image.items():
        assert result[key] == pytest.approx(np.mean(values), rel=1e-6), key
        assert result[f"{key}/per_image"] == result[key]
    assert result["sparsification/ause"] == pytest.approx(0.0, abs=1e-6)  # σ ranks the error perfectly
    assert set(result[PER_SAMPLE_KEY]) == {"test/000", "test/001", "test/002"}
    assert result["num_images"] == 3 and 0 < result["occ/share"] < 0.5

    report = json.loads((tmp_path / "metrics.json").read_text())
    assert report["benchmark"] == "sceneflow" and report["official_averaging"] == "per_image"
    assert report["metrics"]["epe"] == pytest.approx(result["epe"])
    assert report["per_sample"]["test/001"]["epe"] == pytest.approx(per_image["epe"][1], rel=1e-6)
    assert len(report["sparsification"]["oracle_curve"]) == 100
    table = (tmp_path / "metrics.md").read_text()
    assert "| OCC EPE [px] |" in table and "official averaging: **per-image**" in table
    plots = sorted(p.name for p in (tmp_path / "plots").iterdir())
    assert plots == [
        "cost_test_000.png",
        "cost_test_001.png",
        "sample_test_000.png",
        "sample_test_001.png",
        "sigma_histogram.png",
        "sparsification.png",
    ]
    for name in plots:
        _assert_png(tmp_path / "plots" / name)
    assert sorted(report["plots"]) == sorted(str(tmp_path / "plots" / n) for n in plots)


def test_kitti_with_dataset_noc_mask_and_no_sigma(tmp_path: Path) -> None:
    items, truth = _items(2, with_noc=True, seed=1)
    loader = DataLoader(items, batch_size=1, collate_fn=collate)
    result = evaluate_model(
        FakeStereo(adaptive=False), loader, benchmark="kitti2015", max_disp=MAX_DISP, device="cpu", out_dir=tmp_path
    )
    errors, outliers, noc_outliers, noc_pixels = 0.0, 0, 0, 0
    pixels = 0
    for t in truth:
        gt, pred = t["gt"], t["pred"]
        scored = np.isfinite(gt)
        errors += np.abs(pred - gt)[scored].sum()
        pixels += scored.sum()
        outliers += oracle.d1_rate(pred, gt, scored) * scored.sum()
        noc_outliers += oracle.d1_rate(pred, gt, scored & t["noc"]) * (scored & t["noc"]).sum()
        noc_pixels += (scored & t["noc"]).sum()
    assert result["epe"] == pytest.approx(errors / pixels)  # pixel-pooled over the split
    assert result["d1_all"] == pytest.approx(outliers / pixels)
    assert result["d1_noc"] == pytest.approx(noc_outliers / noc_pixels)
    assert not any(key.startswith("sparsification/") for key in result)
    plots = sorted(p.name for p in (tmp_path / "plots").iterdir())
    assert plots == ["cost_test_000.png", "cost_test_001.png", "sample_test_000.png", "sample_test_001.png"]


def test_without_out_dir_nothing_is_written_and_bf16_runs(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    items, _ = _items(1, with_noc=False)
    fp32 = evaluate_model(FakeStereo(), [collate(items)], benchmark="synthetic", max_disp=MAX_DISP, device="cpu")
    bf16 = evaluate_model(
        FakeStereo(), [collate(items)], benchmark="synthetic", max_disp=MAX_DISP, device="cpu", precision="bf16"
    )
    assert list(tmp_path.iterdir()) == []
    assert bf16["epe"] == pytest.approx(fp32["epe"], rel=1e-6)  # the fake model has no autocast op


def test_bad_batches_are_explained() -> None:
    model = FakeStereo()
    with pytest.raises(KeyError, match="'left', 'right' and 'disp'"):
        evaluate_model(model, [{"left": torch.zeros(1, 3, 4, 4)}], benchmark="sceneflow", max_disp=8, device="cpu")
    batch = {
        "left": torch.zeros(1, 3, 8, 8),
        "right": torch.zeros(1, 3, 8, 8),
        "disp": torch.zeros(1, 5, 5),
        "pad": torch.tensor([[2, 2]]),
    }
    with pytest.raises(ValueError, match=r"batch\['disp'\] has size \(5, 5\)"):
        evaluate_model(model, [batch], benchmark="sceneflow", max_disp=8, device="cpu")
    with pytest.raises(ValueError, match="fp16 autocast needs CUDA"):
        evaluate_model(model, [batch], benchmark="sceneflow", max_disp=8, device="cpu", precision="fp16")
    assert model.calls == 1  # refused before running the model


def test_batch_names_are_checked_and_defaulted() -> None:
    """evaluate_model names samples as MetricAccumulator.update does: the batch's names, checked, or a count."""
    items, _ = _items(2, with_noc=True)
    batch = collate(items)
    common = {"benchmark": "sceneflow", "max_disp": MAX_DISP, "device": "cpu"}
    with pytest.raises(ValueError, match="1 names for a batch of 2"):
        evaluate_model(FakeStereo(), [{**batch, "name": ["only"]}], **common)
    with pytest.raises(ValueError, match="'twice' was scored twice"):
        evaluate_model(FakeStereo(), [{**batch, "name": ["twice", "twice"]}], **common)
    unnamed = {key: value for key, value in batch.items() if key != "name"}
    result = evaluate_model(FakeStereo(), [unnamed, unnamed], **common)
    assert list(result[PER_SAMPLE_KEY]) == ["000000", "000001", "000002", "000003"]
