"""KITTI devkit colour maps: table nodes, luminance ordering, D1 bins, unknown pixels black."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from acfnet.evaluation.colormaps import (
    KITTI_DISP_COLOR_TABLE,
    KITTI_ERROR_COLOR_TABLE,
    d1_normalised_error,
    disp_error_image,
    disp_to_color,
    sigma_to_gray,
)

NODE_POSITIONS = [0, 114, 299, 413, 587, 701, 886, 1000]  # cumulative weights (they sum to 1000)
NODE_COLOURS = [
    (0, 0, 0),
    (0, 0, 255),
    (255, 0, 0),
    (255, 0, 255),
    (0, 255, 0),
    (0, 255, 255),
    (255, 255, 0),
    (255, 255, 255),
]


def test_disp_to_color_hits_the_table_nodes() -> None:
    assert KITTI_DISP_COLOR_TABLE[:-1, 3].sum() == 1000
    disp = np.array([NODE_POSITIONS], dtype=np.float64)
    rgb = disp_to_color(disp, max_disp=1000)
    assert rgb.shape == (1, 8, 3) and rgb.dtype == np.uint8
    assert [tuple(int(c) for c in px) for px in rgb[0]] == NODE_COLOURS
    # halfway between blue and red
    mid = disp_to_color(np.array([[(114 + 299) / 2]]), max_disp=1000)[0, 0]
    assert tuple(int(c) for c in mid) == (127, 0, 127)


def test_disp_to_color_luminance_increases_with_disparity() -> None:
    ramp = np.linspace(0, 192, 2000).reshape(40, 50)
    rgb = disp_to_color(torch.from_numpy(ramp).float(), max_disp=192).reshape(-1, 3).astype(np.float64)
    luminance = rgb @ np.array([0.2126, 0.7152, 0.0722])
    assert np.all(np.diff(luminance) >= -1.0)  # uint8 truncation may wobble by < 1 level
    assert luminance[-1] - luminance[0] > 250


def test_disp_to_color_unknown_and_clamping() -> None:
    disp = np.array([[np.nan, -5.0, 50.0, 500.0]])
    rgb = disp_to_color(disp, max_disp=100)
    assert (rgb[0, 0] == 0).all() and (rgb[0, 1] == 0).all()
    assert (rgb[0, 3] == 255).all()  # above max_disp → white
    assert disp_to_color(disp).shape == (1, 4, 3)  # default scale: the largest finite value
    with pytest.raises(ValueError, match=r"\[H, W\]"):
        disp_to_color(np.zeros((1, 2, 3)))


def test_error_image_bins_follow_the_d1_rule() -> None:
    gt = np.array([[100.0, 100.0, 10.0, 10.0, np.nan, 0.0]])
    pred = np.array([[104.0, 106.0, 13.0, 13.5, 5.0, 0.1]])
    normalised = d1_normalised_error(pred, gt)
    # 104 vs 100: |e| = 4 > 3 px but < 5 % → E = 0.8, not an outlier; 106: E = min(2, 1.2) = 1.2
    np.testing.assert_allclose(normalised[0, :4], [0.8, 1.2, 1.0, 3.5 / 3.0])
    assert np.isnan(normalised[0, 4])
    assert normalised[0, 5] == pytest.approx(0.1 / 3.0)  # d_gt = 0: the pixel term alone
    rgb = disp_error_image(pred, gt)
    table = KITTI_ERROR_COLOR_TABLE[:, 2:5].astype(np.uint8)
    np.testing.assert_array_equal(rgb[0, 0], table[4])  # [0.5, 1)
    np.testing.assert_array_equal(rgb[0, 1], table[5])  # [1, 2): first warm bin = D1 outlier
    np.testing.assert_array_equal(rgb[0, 2], table[5])  # E = 1 exactly falls in [1, 2) (devkit: lo ≤ E < hi)
    np.testing.assert_array_equal(rgb[0, 4], [0, 0, 0])  # unknown gt → black
    np.testing.assert_array_equal(rgb[0, 5], table[0])  # E = 0.033 ∈ [0, 0.0625)
    assert rgb.dtype == np.uint8 and rgb.shape == (1, 6, 3)


def test_error_table_is_cold_below_and_warm_above_the_outlier_threshold() -> None:
    lows = KITTI_ERROR_COLOR_TABLE[:, 0]
    assert np.all(np.diff(lows) > 0) and lows[5] == 1.0
    np.testing.assert_array_equal(KITTI_ERROR_COLOR_TABLE[:-1, 1], lows[1:])  # contiguous bins
    red, blue = KITTI_ERROR_COLOR_TABLE[:, 2], KITTI_ERROR_COLOR_TABLE[:, 4]
    assert np.all(blue[:5] > red[:5]) and np.all(red[5:] > blue[5:])


def test_error_image_occlusion_dimming_and_dilation() -> None:
    gt = np.full((5, 5), np.nan)
    gt[2, 2] = 50.0
    pred = np.full((5, 5), 50.0)
    plain = disp_error_image(pred, gt)
    assert plain[2, 2].any() and not plain[gt != gt].any()
    dimmed = disp_error_image(pred, gt, noc_mask=np.zeros((5, 5), bool))
    np.testing.assert_array_equal(dimmed[2, 2], (plain[2, 2].astype(float) * 0.5).astype(np.uint8))
    dilated = disp_error_image(pred, gt, dilate_radius=1)
    assert dilated[1:4, 1:4].reshape(-1, 3).tolist() == [plain[2, 2].tolist()] * 9
    assert not dilated[0].any() and not dilated[:, 4].any()


def test_dilation_radius_larger_than_the_image_fills_every_unknown_pixel() -> None:
    # A 1×2 map with radius 3 (a thumbnail, or a crop of sparse LiDAR gt): the neighbour shifts reach past both
    # borders; the one known pixel's colour must reach the unknown one and nothing else may change.
    gt = np.array([[np.nan, 10.0]])
    pred = np.array([[0.0, 30.0]])  # |e| = 20 px: a D1 outlier, one of the red bins
    plain = disp_error_image(pred, gt)
    assert not plain[0, 0].any()
    dilated = disp_error_image(pred, gt, dilate_radius=3)
    assert dilated[0, 0].tolist() == dilated[0, 1].tolist() == plain[0, 1].tolist()


def test_sigma_to_gray_is_bright_for_small_sigma() -> None:
    sigma = np.array([[1.0, 1.5, 2.0, np.nan]])
    gray = sigma_to_gray(sigma, low=1.0, high=2.0)
    assert gray.shape == (1, 4, 3) and gray.dtype == np.uint8
    assert gray[0, 0, 0] == 255 and gray[0, 2, 0] == 0 and 120 <= gray[0, 1, 0] <= 135 and gray[0, 3, 0] == 0
