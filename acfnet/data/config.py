"""``DataConfig``: which dataset, where, which splits, and how samples are cropped / padded.

Plain dataclasses whose type hints hold the bounds and choices (:mod:`acfnet.schema` converts YAML data by them).
``validate(prefix)`` checks values set in code and the rules between fields, raising dotted keys (``data.crop``);
it never touches the file system (a config may be validated where the data are not): ``build_dataset`` does.
"""

import math
from dataclasses import dataclass, field
from typing import Annotated, Literal, get_args

from annotated_types import Ge

from acfnet.errors import ConfigError
from acfnet.schema import NonNegativeInt, PositiveInt, check_fields, one_of

__all__ = ["DATASETS", "DataConfig", "SyntheticConfig"]

Dataset = Literal["synthetic", "sceneflow", "kitti2015", "kitti2012", "middlebury", "motorcycle"]
#: Accepted values of ``data.dataset``.
DATASETS = get_args(Dataset)
#: A disparity range ``D`` (candidates ``0 … D-1``).
MaxDisp = Annotated[int, Ge(2)]
#: The datasets that need ``data.root``, and where it points.
_ROOT_HINTS = {
    "sceneflow": "the Scene Flow folder holding frames_cleanpass/ and disparity/ (or FlyingThings3D/, Monkaa/, "
    "Driving/)",
    "kitti2015": "the KITTI 2015 folder holding training/image_2 (data_scene_flow/)",
    "kitti2012": "the KITTI 2012 folder holding training/colored_0 (data_stereo_flow/)",
    "middlebury": "MiddEval3/ (holding trainingF|H|Q/) or a folder of scene folders",
}


@dataclass
class SyntheticConfig:
    """The generated dataset (``data.dataset: synthetic``); see :mod:`acfnet.data.synthetic`.

    Splits use independent random streams (train 0, val 1, test 2), so val / test never repeat training
    scenes and do not change when ``num_train`` changes.
    """

    height: Annotated[int, Ge(8)] = 256
    width: Annotated[int, Ge(8)] = 512
    num_train: PositiveInt = 200
    num_val: NonNegativeInt = 20
    num_test: NonNegativeInt = 20
    seed: NonNegativeInt = 0
    #: All generated gt lies in ``[0, max_disp − 1]``; None → ``data.max_disp`` → the model's ``max_disp``.
    max_disp: MaxDisp | None = None
    min_shapes: NonNegativeInt = 4
    max_shapes: NonNegativeInt = 10

    def validate(self, prefix: str = "data.synthetic") -> None:
        """Raise :class:`ConfigError` (``prefix.key``) for the first invalid value."""
        check_fields(self, prefix)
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

    dataset: Dataset = "synthetic"
    root: str | None = None
    sceneflow_pass: Literal["cleanpass", "finalpass"] = "cleanpass"
    kitti_gt: Literal["occ", "noc"] = "occ"
    middlebury_resolution: Literal["F", "H", "Q"] = "H"
    train_split: str = "train"
    val_split: str = "val"
    test_split: str = "test"
    #: Training crop ``(height, width)``; both must be multiples of ``pad_multiple``.
    crop: tuple[PositiveInt, PositiveInt] = (256, 512)
    #: Test-time padding (top and right) to a multiple of this.
    pad_multiple: PositiveInt = 16
    num_workers: NonNegativeInt = 2
    load_right_disparity: bool = True
    #: Disparity range ``D`` of the data; None → taken from the model.
    max_disp: MaxDisp | None = None
    synthetic: SyntheticConfig = field(default_factory=SyntheticConfig)

    def validate(self, prefix: str = "data") -> None:
        """Raise :class:`ConfigError` with the dotted key (``data.crop``) for the first invalid value."""
        check_fields(self, prefix)
        if self.dataset in _ROOT_HINTS and not self.root:
            raise ConfigError(
                f"{prefix}.root",
                f"is required for dataset {self.dataset!r}: point it at {_ROOT_HINTS[self.dataset]}",
            )
        for key in ("train_split", "val_split", "test_split"):
            value = getattr(self, key)
            if not value.strip():
                raise ConfigError(f"{prefix}.{key}", f"must be a non-empty split name or .txt path, got {value!r}")
            if self.dataset == "synthetic" and value not in ("train", "val", "test"):
                raise ConfigError(f"{prefix}.{key}", f"{one_of(value, ('train', 'val', 'test'))} (synthetic data)")
        crop = self.crop
        if any(v % self.pad_multiple for v in crop):
            up = tuple(int(math.ceil(v / self.pad_multiple) * self.pad_multiple) for v in crop)
            raise ConfigError(
                f"{prefix}.crop",
                f"{list(crop)} must be multiples of {self.pad_multiple} (the network downsamples by 16); "
                f"try {list(up)}",
            )
        self.synthetic.validate(f"{prefix}.synthetic")
        if self.dataset == "synthetic":
            height, width = self.synthetic.height, self.synthetic.width
            if crop[0] > height or crop[1] > width:
                raise ConfigError(
                    f"{prefix}.crop",
                    f"{list(crop)} is larger than the synthetic images ({height}x{width}); lower data.crop or "
                    "raise data.synthetic.height / width",
                )
