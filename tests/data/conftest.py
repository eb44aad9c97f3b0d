"""Fixtures of the data tests: small generated datasets written to disk in the real layouts."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from acfnet.data.synthetic import write_kitti_layout, write_sceneflow_layout

#: Generator settings shared by the on-disk fixtures (tiny, fast).
GEN = {"seed": 7, "height": 48, "width": 96, "max_disp": 24}
SCENEFLOW_TRAIN, SCENEFLOW_TEST = 10, 4
KITTI_TRAIN, KITTI_TEST = 6, 2


@pytest.fixture(scope="session")
def sceneflow_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("sceneflow")
    write_sceneflow_layout(root, SCENEFLOW_TRAIN, SCENEFLOW_TEST, **GEN)
    return root


@pytest.fixture(scope="session")
def kitti_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("kitti")
    write_kitti_layout(root, KITTI_TRAIN, KITTI_TEST, density=0.3, **GEN)
    return root


def lr_consistency_occlusion(disp_left: np.ndarray, disp_right: np.ndarray) -> np.ndarray:
    """docs/conventions.md: a left pixel is occluded if ``x − d_L < 0`` or ``|d_L(x) − d_R(round(x − d_L(x)))| > 1``."""
    height, width = disp_left.shape
    xs = np.arange(width)[None, :]
    target = np.rint(xs - disp_left).astype(np.int64)
    outside = (xs - disp_left) < 0
    looked_up = disp_right[np.arange(height)[:, None], np.clip(target, 0, width - 1)]
    return outside | (np.abs(disp_left - looked_up) > 1)


def warp_right_to_left(right: np.ndarray, disp_left: np.ndarray) -> np.ndarray:
    """Sample the right image at ``x − d_L(x)`` (bilinear): float32 [H, W, 3] in the left view."""
    import cv2

    height, width = disp_left.shape
    map_x = (np.arange(width, dtype=np.float32)[None, :] - disp_left).astype(np.float32)
    map_y = np.repeat(np.arange(height, dtype=np.float32)[:, None], width, axis=1)
    return cv2.remap(right.astype(np.float32), map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
