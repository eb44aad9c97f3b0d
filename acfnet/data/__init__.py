"""acfnet.data — stereo datasets, file formats, the synthetic generator, transforms and loaders.

A dataset item before transforms is a :class:`StereoSample` (``left``/``right`` uint8 ``[H, W, 3]`` RGB,
``disp`` float32 ``[H, W]`` with NaN = unknown, optional ``disp_right`` and ``noc_mask``, ``name``).
:func:`build_dataset` applies the split's transform, giving dicts that :func:`collate` stacks into
``left``/``right`` ``[B, 3, H, W]``, ``disp`` ``[B, H, W]``, ``pad`` ``[B, 2]``, ``name``. Importing this package
imports torch, numpy and OpenCV only (never Ray, MLflow or matplotlib; scikit-image only for Motorcycle).
"""

import importlib
from typing import Any

from acfnet.data.build import build_dataset
from acfnet.data.config import DATASETS, DataConfig, SyntheticConfig
from acfnet.data.io import (
    read_disparity,
    read_image,
    read_kitti_disparity,
    read_middlebury_calib,
    read_middlebury_disparity,
    read_middlebury_nocc_mask,
    read_pfm,
    write_image,
    write_kitti_disparity,
    write_pfm,
)
from acfnet.data.kitti import Kitti2012Dataset, Kitti2015Dataset, KittiDataset
from acfnet.data.loader import NamedErrorDataset, make_loader
from acfnet.data.middlebury import MiddleburyDataset
from acfnet.data.motorcycle import MotorcycleDataset, load_motorcycle
from acfnet.data.sample import StereoDataset, StereoSample
from acfnet.data.sceneflow import SceneFlowDataset
from acfnet.data.transforms import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    EvalTransform,
    RandomCrop,
    TrainTransform,
    collate,
    unpad,
    unpad_each,
)

# The generator is imported on first use, so that ``python -m acfnet.data.synthetic`` runs cleanly.
_LAZY = {"SyntheticStereoDataset": "acfnet.data.synthetic", "generate_stereo_sample": "acfnet.data.synthetic"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'acfnet.data' has no attribute {name!r}")


__all__ = [
    "DATASETS",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "DataConfig",
    "EvalTransform",
    "Kitti2012Dataset",
    "Kitti2015Dataset",
    "KittiDataset",
    "MiddleburyDataset",
    "MotorcycleDataset",
    "NamedErrorDataset",
    "RandomCrop",
    "SceneFlowDataset",
    "StereoDataset",
    "StereoSample",
    "SyntheticConfig",
    "SyntheticStereoDataset",
    "TrainTransform",
    "build_dataset",
    "collate",
    "generate_stereo_sample",
    "load_motorcycle",
    "make_loader",
    "read_disparity",
    "read_image",
    "read_kitti_disparity",
    "read_middlebury_calib",
    "read_middlebury_disparity",
    "read_middlebury_nocc_mask",
    "read_pfm",
    "unpad",
    "unpad_each",
    "write_image",
    "write_kitti_disparity",
    "write_pfm",
]
