"""The paper's figures are written atomically as valid PNGs of the expected size."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from acfnet.evaluation.plots import (
    choose_pixels,
    image_to_uint8,
    plot_cost_distributions,
    plot_sample,
    plot_sigma_histogram,
    plot_sparsification,
)
from acfnet.evaluation.sparsification import sparsification
from tests.fresh_process import heavy_modules_loaded_by

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _assert_png(path: Path, width: int, height: int) -> None:
    assert path.read_bytes()[:8] == PNG_SIGNATURE
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert image is not None and image.shape == (height, width, 3)
    assert image.std() > 1.0  # something was drawn
    assert not [p for p in path.parent.iterdir() if p.name.startswith(".")]  # no temporary left


@pytest.fixture()
def scene() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    gt = np.tile(np.linspace(2, 20, 16), (8, 1))
    gt[0, :3] = np.nan
    pred = gt + rng.normal(0, 1.0, gt.shape)
    d = np.arange(24, dtype=np.float64)[:, None, None]
    cost = np.abs(d - pred[None])  # [D, H, W], minimum at the prediction
    return {"gt": gt, "pred": pred, "cost": cost, "sigma": 1.0 + rng.random(gt.shape)}


def test_cost_distribution_plot(tmp_path: Path, scene: dict[str, np.ndarray]) -> None:
    path = plot_cost_distributions(
        torch.from_numpy(scene["cost"])[None], scene["gt"], tmp_path / "fig1.png", sigma=scene["sigma"]
    )
    _assert_png(path, 1200, 320)  # three panels of 4 × 3.2 in at 100 dpi
    path = plot_cost_distributions(scene["cost"], scene["gt"], tmp_path / "one.png", pixels=[(2, 5)], sigma=1.2)
    _assert_png(path, 400, 320)
    with pytest.raises(ValueError, match="differ in H, W"):
        plot_cost_distributions(scene["cost"][:, :4], scene["gt"], tmp_path / "bad.png")


def test_choose_pixels_picks_worst_and_best(scene: dict[str, np.ndarray]) -> None:
    pixels = choose_pixels(scene["pred"], scene["gt"], count=3)
    errors = np.abs(scene["pred"] - scene["gt"])
    assert errors[pixels[0]] == np.nanmax(errors) and errors[pixels[-1]] == np.nanmin(errors)


def test_sigma_histogram_and_sparsification_plots(tmp_path: Path, scene: dict[str, np.ndarray]) -> None:
    _assert_png(plot_sigma_histogram(torch.from_numpy(scene["sigma"]), tmp_path / "fig7.png"), 500, 350)
    errors = np.abs(scene["pred"] - scene["gt"])
    result = sparsification(errors, errors + 0.3 * scene["sigma"])
    assert np.isfinite(result.fraction_to_halve_epe)
    _assert_png(plot_sparsification(result, tmp_path / "fig8.png"), 750, 400)  # the legend beside the axes
    with pytest.raises(ValueError, match="no finite"):
        plot_sigma_histogram(np.array([np.nan]), tmp_path / "empty.png")


def test_sample_plot_with_normalised_image(tmp_path: Path, scene: dict[str, np.ndarray]) -> None:
    left = torch.randn(3, 8, 16)  # ImageNet-normalised, as the loaders give it
    path = plot_sample(left, scene["gt"], scene["pred"], tmp_path / "sub" / "fig9.png", sigma=scene["sigma"])
    _assert_png(path, 1500, 250)  # 5 panels × 3 in; height max(1, 3·8/16) + 1 in (colour bars)
    path = plot_sample(image_to_uint8(left), scene["gt"], scene["pred"], tmp_path / "no_sigma.png")
    _assert_png(path, 1200, 250)  # 4 panels without σ
    with pytest.raises(ValueError, match="crop the padding"):
        plot_sample(left, scene["gt"], scene["pred"][:, :10], tmp_path / "bad.png")


def test_image_to_uint8_inverts_imagenet_normalisation() -> None:
    rgb = np.random.default_rng(1).integers(0, 256, size=(4, 5, 3)).astype(np.uint8)
    mean, std = np.array([0.485, 0.456, 0.406]), np.array([0.229, 0.224, 0.225])
    normalised = torch.from_numpy(((rgb / 255.0 - mean) / std).transpose(2, 0, 1)).float()
    assert np.abs(image_to_uint8(normalised).astype(int) - rgb).max() <= 1
    assert image_to_uint8(rgb) is rgb


def test_importing_evaluation_does_not_import_matplotlib() -> None:
    modules = ["acfnet.evaluation.plots", "acfnet.evaluation.run", "acfnet.evaluation.benchmarks"]
    assert heavy_modules_loaded_by(modules, heavy=["matplotlib"]) == []
