"""``DataConfig``: which dataset, where, which splits, and how samples are cropped / padded.

Plain dataclasses with type hints and defaults: the schema layer (:mod:`acfnet.schema`, pydantic) converts YAML
data into them from those hints. ``validate(prefix)`` raises full dotted keys (``data.crop``) and checks values only —
it never touches the file system (configs are validated on machines that may not hold the data);
:func:`acfnet.data.build_dataset` checks paths when it builds a dataset.
"""

import math
from dataclasses import dataclass, field
from typing import Any

from acfnet.errors import ConfigError

__all__ = ["DATASETS", "DataConfig", "SyntheticConfig"]

#: Accepted values of ``data.dataset``.
DATASETS = ("synthetic", "sceneflow", "kitti2015", "kitti2012", "middlebury", "motorcycle")
_ROOTED = ("sceneflow", "kitti2015", "kitti2012", "middlebury")
_ROOT_HINTS = {
    "sceneflow": "the Scene Flow folder holding frames_cleanpass/ and disparity/ (or FlyingThings3D/, Monkaa/, "
    "Driving/)",
    "kitti2015": "the KITTI 2015 folder holding training/image_2 (data_scene_flow/)",
    "kitti2012": "the KITTI 2012 folder holding training/colored_0 (data_stereo_flow/)",
    "middlebury": "MiddEval3/ (holding trainingF|H|Q/) or a folder of scene folders",
}


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _check_int(key: str, value: Any, minimum: int) -> None:
    if not _is_int(value) or value < minimum:
        raise ConfigError(key, f"must be an integer ≥ {minimum}, got {value!r}")


def _check_choice(key: str, value: Any, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ConfigError(key, f"must be one of {', '.join(repr(c) for c in choices)}; got {value!r}")


@dataclass
class SyntheticConfig:
    """The generated dataset (``data.dataset: synthetic``); see :mod:`acfnet.data.synthetic`.

    Splits use independent random streams (train 0, val 1, test 2), so val / test never repeat training
    scenes and do not change when ``num_train`` changes.
    """

    height: int = 256
    width: int = 512
    num_train: int = 200
    num_val: int = 20
    num_test: int = 20
    seed: int = 0
    #: All generated gt lies in ``[0, max_disp − 1]``; None → ``data.max_disp`` → the model's ``max_disp``.
    max_disp: int | None = None
    min_shapes: int = 4
    max_shapes: int = 10

    def validate(self, prefix: str = "data.synthetic") -> None:
        """Raise :class:`ConfigError` (``prefix.key``) for the first invalid value."""
        _check_int(f"{prefix}.height", self.height, 8)
        _check_int(f"{prefix}.width", self.width, 8)
        _check_int(f"{prefix}.num_train", self.num_train, 1)
        _check_int(f"{prefix}.num_val", self.num_val, 0)
        _check_int(f"{prefix}.num_test", self.num_test, 0)
        _check_int(f"{prefix}.seed", self.seed, 0)
        if self.max_disp is not None:
            _check_int(f"{prefix}.max_disp", self.max_disp, 2)
        _check_int(f"{prefix}.min_shapes", self.min_shapes, 0)
        _check_int(f"{prefix}.max_shapes", self.max_shapes, 0)
        if self.max_shapes < self.min_shapes:
            raise ConfigError(
                f"{prefix}.max_shapes", f"must be ≥ min_shapes ({self.min_shapes}), got {self.max_shapes}"
            )


@dataclass
class DataConfig:
    """Dataset selection, splits and transforms.

    ``train_split`` / ``val_split`` / ``test_split`` name the split used for each role of
    ``build_dataset(cfg, "train" | "val" | "test")``: a split name of the dataset (synthetic: the random
    stream; Scene Flow, KITTI: the official / PSMNet-style subsets; Middlebury, Motorcycle: every scene with gt)
    or a ``.txt`` list of sample names; each dataset's splits: docs/datasets.md, "Datasets and their layouts".
    """

    dataset: str = "synthetic"
    root: str | None = None
    sceneflow_pass: str = "cleanpass"
    kitti_gt: str = "occ"
    middlebury_resolution: str = "H"
    train_split: str = "train"
    val_split: str = "val"
    test_split: str = "test"
    #: Training crop ``(height, width)``; both must be multiples of ``pad_multiple``.
    crop: tuple[int, int] = (256, 512)
    #: Test-time padding (top and right) to a multiple of this.
    pad_multiple: int = 16
    num_workers: int = 2
    load_right_disparity: bool = True
    #: Disparity range ``D`` of the data; None → taken from the model.
    max_disp: int | None = None
    synthetic: SyntheticConfig = field(default_factory=SyntheticConfig)

    def validate(self, prefix: str = "data") -> None:
        """Raise :class:`ConfigError` with the dotted key (``data.crop``) for the first invalid value."""
        _check_choice(f"{prefix}.dataset", self.dataset, DATASETS)
        if self.dataset in _ROOTED and not self.root:
            raise ConfigError(
                f"{prefix}.root",
                f"is required for dataset {self.dataset!r}: point it at {_ROOT_HINTS[self.dataset]}",
            )
        if self.root is not None and not isinstance(self.root, str):
            raise ConfigError(f"{prefix}.root", f"must be a path string or null, got {self.root!r}")
        _check_choice(f"{prefix}.sceneflow_pass", self.sceneflow_pass, ("cleanpass", "finalpass"))
        _check_choice(f"{prefix}.kitti_gt", self.kitti_gt, ("occ", "noc"))
        _check_choice(f"{prefix}.middlebury_resolution", self.middlebury_resolution, ("F", "H", "Q"))
        for key in ("train_split", "val_split", "test_split"):
            value = getattr(self, key)
            if not isinstance(value, str) or not value.strip():
                raise ConfigError(f"{prefix}.{key}", f"must be a non-empty split name or .txt path, got {value!r}")
        if self.dataset == "synthetic":
            for key in ("train_split", "val_split", "test_split"):
                _check_choice(f"{prefix}.{key}", getattr(self, key), ("train", "val", "test"))
        _check_int(f"{prefix}.pad_multiple", self.pad_multiple, 1)
        crop = self.crop
        if not isinstance(crop, (tuple, list)) or len(crop) != 2 or not all(_is_int(v) and v > 0 for v in crop):
            raise ConfigError(f"{prefix}.crop", f"must be two positive integers [height, width], got {crop!r}")
        if any(v % self.pad_multiple for v in crop):
            up = tuple(int(math.ceil(v / self.pad_multiple) * self.pad_multiple) for v in crop)
            raise ConfigError(
                f"{prefix}.crop",
                f"{list(crop)} must be multiples of {self.pad_multiple} (the network downsamples by 16); "
                f"try {list(up)}",
            )
        _check_int(f"{prefix}.num_workers", self.num_workers, 0)
        if not isinstance(self.load_right_disparity, bool):
            raise ConfigError(
                f"{prefix}.load_right_disparity", f"must be true or false, got {self.load_right_disparity!r}"
            )
        if self.max_disp is not None:
            _check_int(f"{prefix}.max_disp", self.max_disp, 2)
        if not isinstance(self.synthetic, SyntheticConfig):
            raise ConfigError(f"{prefix}.synthetic", f"must be a mapping of synthetic options, got {self.synthetic!r}")
        self.synthetic.validate(f"{prefix}.synthetic")
        if self.dataset == "synthetic":
            height, width = self.synthetic.height, self.synthetic.width
            if crop[0] > height or crop[1] > width:
                raise ConfigError(
                    f"{prefix}.crop",
                    f"{list(crop)} is larger than the synthetic images ({height}x{width}); lower data.crop or "
                    "raise data.synthetic.height / width",
                )
