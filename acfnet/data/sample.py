"""The one sample type of every dataset, the base class of the datasets that produce it, and their helpers."""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from torch.utils.data import Dataset

from acfnet.errors import DataError

__all__ = ["StereoDataset", "StereoSample"]


@dataclass
class StereoSample:
    """One rectified stereo pair with its ground truth, as stored (no normalisation, no cropping).

    Attributes:
        left: ``uint8 [H, W, 3]`` RGB left image.
        right: ``uint8 [H, W, 3]`` RGB right image.
        disp: ``float32 [H, W]`` left-view disparity in pixels (``x_right = x_left − d``), NaN = unknown.
        disp_right: ``float32 [H, W]`` right-view disparity (``x_left = x_right + d``) or None.
        noc_mask: ``bool [H, W]`` (True = not occluded, left view) or None where the dataset has none.
        name: identifier, unique within its dataset (``"TEST/A/0000/0006"``, ``"000012_10"``).
    """

    left: np.ndarray
    right: np.ndarray
    disp: np.ndarray
    disp_right: np.ndarray | None = None
    noc_mask: np.ndarray | None = None
    name: str = ""

    @property
    def height(self) -> int:
        return int(self.left.shape[0])

    @property
    def width(self) -> int:
        return int(self.left.shape[1])

    def validate(self, source: str | None = None) -> StereoSample:
        """Check dtypes and that all arrays share one ``[H, W]``; return ``self``.

        ``source`` (e.g. the file names) is added to the error message.

        Raises:
            DataError: naming the sample, the offending array and its shape / dtype.
        """
        where = f"sample '{self.name}'" + (f" ({source})" if source else "")
        for label in ("left", "right"):
            image = getattr(self, label)
            if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim != 3 or (image.shape[2] != 3):
                found = f"{image.dtype} {image.shape}" if isinstance(image, np.ndarray) else type(image).__name__
                raise DataError(f"{where}: {label} image must be uint8 [H, W, 3] RGB, found {found}")
        size = self.left.shape[:2]
        if self.right.shape[:2] != size:
            raise DataError(
                f"{where}: left image is {size[0]}x{size[1]} but right image is "
                f"{self.right.shape[0]}x{self.right.shape[1]} (H x W); the pair must have one size"
            )
        if self.disp is None:
            raise DataError(f"{where}: disp is None; use an all-NaN map when there is no ground truth")
        for label, expected_dtype in (("disp", np.float32), ("disp_right", np.float32), ("noc_mask", np.bool_)):
            array = getattr(self, label)
            if array is None:
                continue
            if not isinstance(array, np.ndarray) or array.dtype != expected_dtype:
                found = array.dtype if isinstance(array, np.ndarray) else type(array).__name__
                raise DataError(f"{where}: {label} must be {np.dtype(expected_dtype)}, found {found}")
            if array.shape != size:
                raise DataError(
                    f"{where}: {label} is {'x'.join(map(str, array.shape))} but the images are "
                    f"{size[0]}x{size[1]}; ground truth and images must have the same size"
                )
        return self


class StereoDataset(Dataset):
    """Base class: a list of named samples, loaded on demand.

    Subclasses set ``self.names`` (unique, in order) and implement :meth:`load`. ``dataset[i]`` returns
    ``transform(load(i))`` — a :class:`StereoSample` when ``transform`` is None, otherwise whatever the
    transform returns (the batch dict of ``acfnet.data.transforms``).
    """

    #: Short identifier used in error messages (``"kitti2015"``).
    dataset_name: str = "stereo"

    def __init__(self, transform: Callable[[StereoSample], Any] | None = None) -> None:
        self.transform = transform
        self.names: list[str] = []

    def __len__(self) -> int:
        return len(self.names)

    def load(self, index: int) -> StereoSample:  # pragma: no cover - abstract
        raise NotImplementedError

    def __getitem__(self, index: int) -> Any:
        if not -len(self) <= index < len(self):
            raise IndexError(f"{self.dataset_name}: index {index} out of range for {len(self)} samples")
        sample = self.load(index % len(self))
        return sample if self.transform is None else self.transform(sample)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({len(self)} samples)"


def select_names(available: Sequence[str], wanted: Sequence[str], what: str) -> list[int]:
    """Indices of ``wanted`` names inside ``available``; a DataError lists the first missing ones."""
    position = {name: i for i, name in enumerate(available)}
    missing = [name for name in wanted if name not in position]
    if missing:
        shown = ", ".join(missing[:5]) + (" …" if len(missing) > 5 else "")
        raise DataError(f"{what}: {len(missing)} listed sample(s) not found on disk: {shown}")
    return [position[name] for name in wanted]


def folder_names(folder: Path, only: Literal["dirs", "files"] | None = None) -> list[str]:
    """The sorted names in ``folder`` (``only`` its sub-folders or files); none when it is missing or unreadable."""
    try:
        with os.scandir(folder) as scan:
            entries = sorted(scan, key=lambda entry: entry.name)
    except OSError:
        return []
    return [entry.name for entry in entries if only is None or (entry.is_dir() if only == "dirs" else entry.is_file())]


def describe_folder(folder: Path) -> str:
    """What ``folder`` holds, for error messages: no such folder, an empty folder, or its first 8 entries."""
    try:
        entries = sorted(os.listdir(folder))
    except (FileNotFoundError, NotADirectoryError):
        return "no such folder"
    except OSError:
        return "nothing (cannot list it)"
    if not entries:
        return "an empty folder"
    return f"{len(entries)} entries: " + ", ".join(entries[:8]) + (" …" if len(entries) > 8 else "")
