"""The real Middlebury 2014 "Motorcycle" pair shipped inside scikit-image, as a one-sample evaluation set.

``skimage.data.stereo_motorcycle()`` (no download) returns ``left``, ``right`` ``uint8 (500, 741, 3)`` RGB and
the **left-view** ground truth ``disp`` ``float32 (500, 741)`` with ``inf`` where it is unknown. Its docstring
announces a 3-channel map with NaN and ``left[y, x + d] ↔ right[y, x]``; the data follow the usual
``left[y, x] ↔ right[y, x − d]`` (docs/datasets.md, "Motorcycle", has what was checked). Here ``inf`` becomes
NaN, ``noc_mask`` and ``disp_right`` are None, and the sample is named ``"Motorcycle"``.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any

import numpy as np

from acfnet.data.sample import StereoDataset, StereoSample
from acfnet.errors import DataError

__all__ = ["MOTORCYCLE_SHAPE", "MotorcycleDataset", "load_motorcycle"]

MOTORCYCLE_SHAPE = (500, 741)
"""``(H, W)`` of the scikit-image Motorcycle pair."""


def load_motorcycle() -> StereoSample:
    """The Motorcycle pair as a :class:`StereoSample` (``disp`` NaN where scikit-image has ``inf``).

    Raises:
        DataError: scikit-image is not installed (with the install command), or returned something else
            than the documented arrays.
    """
    try:
        from skimage import data as skimage_data
    except ImportError:
        raise DataError(
            "the Motorcycle sample needs scikit-image: pip install 'acfnet[data]' (or pip install 'scikit-image>=0.22')"
        ) from None
    try:
        left, right, disp = skimage_data.stereo_motorcycle()
    except Exception as exc:  # report any scikit-image failure with its cause
        raise DataError(f"skimage.data.stereo_motorcycle() failed: {type(exc).__name__}: {exc}") from exc
    for label, array, shape in (
        ("left", left, (*MOTORCYCLE_SHAPE, 3)),
        ("right", right, (*MOTORCYCLE_SHAPE, 3)),
        ("disp", disp, MOTORCYCLE_SHAPE),
    ):
        if np.shape(array) != shape:
            raise DataError(
                f"skimage.data.stereo_motorcycle() returned {label} of shape {np.shape(array)}, expected "
                f"{shape}; this scikit-image version ships a different sample"
            )
    disp = np.array(disp, dtype=np.float32)
    disp[~np.isfinite(disp)] = np.nan
    sample = StereoSample(
        left=np.ascontiguousarray(left, dtype=np.uint8),
        right=np.ascontiguousarray(right, dtype=np.uint8),
        disp=disp,
        name="Motorcycle",
    )
    return sample.validate(source="skimage.data.stereo_motorcycle()")


class MotorcycleDataset(StereoDataset):
    """A one-sample dataset holding :func:`load_motorcycle` (loaded once, then cached)."""

    dataset_name = "motorcycle"

    def __init__(self, transform: Callable[[StereoSample], Any] | None = None) -> None:
        super().__init__(transform)
        self._sample = load_motorcycle()  # fails at construction if scikit-image is missing
        self.names = [self._sample.name]

    def load(self, index: int) -> StereoSample:
        return copy.deepcopy(self._sample)  # a caller writing into the arrays leaves the cached sample intact
