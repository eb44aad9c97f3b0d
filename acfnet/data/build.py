"""``build_dataset``: a :class:`DataConfig` and a role (train / val / test) → a Dataset of batch-item dicts."""

from __future__ import annotations

from typing import Any

from torch.utils.data import Dataset

from acfnet.data.config import DataConfig
from acfnet.data.transforms import EvalTransform, TrainTransform
from acfnet.errors import ConfigError, DataError

__all__ = ["DEFAULT_MAX_DISP", "ROLES", "build_dataset"]

ROLES = ("train", "val", "test")
DEFAULT_MAX_DISP = 192
"""The conventions' default ``D``, used for synthetic scenes when neither the config nor the caller gives one."""


def build_dataset(cfg: DataConfig, split: str, max_disp: int | None = None) -> Dataset:
    """The dataset of ``cfg`` for ``split`` (a role: ``train`` | ``val`` | ``test``) with its transform.

    The role picks the split name (``cfg.train_split`` / ``val_split`` / ``test_split``) and the transform:
    ``train`` → random crop ``cfg.crop`` + normalisation; ``val`` / ``test`` → normalisation + top/right
    padding to ``cfg.pad_multiple``. Items are the dicts of :mod:`acfnet.data.transforms`.

    ``max_disp`` (the model's ``D``) only matters for synthetic scenes: their gt is bounded by
    ``cfg.synthetic.max_disp``, else ``cfg.max_disp``, else ``max_disp``, else 192.

    Raises:
        ConfigError: an invalid config (``cfg.validate``) or an unknown role.
        DataError: the dataset root is missing or has the wrong layout (names the expected path).
    """
    if split not in ROLES:
        raise ConfigError("split", f"must be one of {', '.join(ROLES)}, got {split!r}")
    cfg.validate()
    split_name = {"train": cfg.train_split, "val": cfg.val_split, "test": cfg.test_split}[split]
    transform = TrainTransform(cfg.crop) if split == "train" else EvalTransform(cfg.pad_multiple)
    kind = cfg.dataset
    if kind == "synthetic":
        from acfnet.data.synthetic import SyntheticStereoDataset

        synthetic = cfg.synthetic
        count = {"train": synthetic.num_train, "val": synthetic.num_val, "test": synthetic.num_test}[split]
        bound = synthetic.max_disp or cfg.max_disp or max_disp or DEFAULT_MAX_DISP
        scene = {key: getattr(synthetic, key) for key in ("height", "width", "seed", "min_shapes", "max_shapes")}
        return SyntheticStereoDataset(count, **scene, max_disp=int(bound), split=split_name, transform=transform)
    if kind == "motorcycle":
        from acfnet.data.motorcycle import MotorcycleDataset

        return MotorcycleDataset(transform=transform)
    assert cfg.root is not None  # validate() requires it for the datasets below
    common: dict[str, Any] = {"split": split_name, "transform": transform}  # every dataset read from disk
    with_right = {**common, "load_right_disparity": cfg.load_right_disparity}  # the datasets with right disparity
    if kind == "sceneflow":
        from acfnet.data.sceneflow import SceneFlowDataset

        return SceneFlowDataset(cfg.root, pass_name=cfg.sceneflow_pass, **with_right)
    if kind in ("kitti2015", "kitti2012"):
        from acfnet.data.kitti import KittiDataset

        return KittiDataset(cfg.root, year=int(kind[-4:]), gt=cfg.kitti_gt, **common)
    if kind == "middlebury":
        from acfnet.data.middlebury import MiddleburyDataset

        return MiddleburyDataset(cfg.root, resolution=cfg.middlebury_resolution, **with_right)
    raise DataError(f"unknown dataset {kind!r}")  # pragma: no cover - validate() rejects it first
