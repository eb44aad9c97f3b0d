"""The scikit-image Motorcycle pair (Middlebury 2014, quarter resolution) as an evaluation sample."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from acfnet.data.motorcycle import MOTORCYCLE_SHAPE, MotorcycleDataset, load_motorcycle
from acfnet.data.transforms import EvalTransform
from acfnet.errors import DataError

from .conftest import warp_right_to_left

MOTORCYCLE_MAX_DISP = 60.0  # above its finite ground truth (59.91 px): any D ≥ 61 covers every pixel


@pytest.fixture(scope="module")
def motorcycle():
    pytest.importorskip("skimage", reason="scikit-image is not installed (pip install 'acfnet[data]')")
    return load_motorcycle()


def test_documented_size_and_mask(motorcycle):
    assert motorcycle.name == "Motorcycle"
    assert motorcycle.left.shape == (*MOTORCYCLE_SHAPE, 3) and motorcycle.left.dtype == np.uint8
    assert motorcycle.right.shape == (*MOTORCYCLE_SHAPE, 3)
    assert motorcycle.disp.shape == MOTORCYCLE_SHAPE and motorcycle.disp.dtype == np.float32
    known = np.isfinite(motorcycle.disp)
    assert int((~known).sum()) == 27_226  # scikit-image's inf pixels, now NaN
    assert not np.isinf(motorcycle.disp).any()
    assert 7.0 < np.nanmin(motorcycle.disp) and np.nanmax(motorcycle.disp) < MOTORCYCLE_MAX_DISP
    assert motorcycle.disp_right is None and motorcycle.noc_mask is None


def test_disparity_convention_is_x_minus_d(motorcycle):
    known = np.isfinite(motorcycle.disp)
    disp = np.where(known, motorcycle.disp, 0).astype(np.float32)
    left = motorcycle.left.astype(np.float32)
    minus = np.abs(warp_right_to_left(motorcycle.right, disp) - left).mean(axis=2)[known].mean()
    plus = np.abs(warp_right_to_left(motorcycle.right, -disp) - left).mean(axis=2)[known].mean()
    assert minus < 10 and plus > 3 * minus  # left[x] matches right[x - d], not right[x + d]


def test_dataset_and_padding(motorcycle):
    dataset = MotorcycleDataset(transform=EvalTransform(16))
    assert len(dataset) == 1
    item = dataset[0]
    assert item["left"].shape == (3, 512, 752) and item["pad"].tolist() == [12, 11]


def test_missing_scikit_image_is_explained(monkeypatch):
    monkeypatch.setitem(sys.modules, "skimage", None)  # import skimage now raises ImportError
    with pytest.raises(DataError, match=r"needs scikit-image: pip install 'acfnet\[data\]'"):
        load_motorcycle()
