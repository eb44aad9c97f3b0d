"""Sample → tensor transforms as in PSMNet (training: a random crop, then ImageNet normalisation; test:
normalisation, then zero padding on the top and right to a multiple of 16, which :func:`unpad` crops back;
docs/datasets.md, "Transforms (PSMNet's)"), and the batch ``collate``.

A transformed item is a dict (shapes of one item; :func:`collate` adds the batch dimension ``B``)::

    left, right: float32 [3, H, W] (ImageNet-normalised)   disp: float32 [H, W] (NaN = unknown, NaN in padding)
    disp_right:  float32 [H, W] (if the sample has one)    noc_mask: bool [H, W] (if any; False in padding)
    pad: int64 [2] (top, right)                             name: str
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import numpy as np
import torch

from acfnet.data.sample import StereoSample
from acfnet.errors import DataError

__all__ = [
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "EvalTransform",
    "RandomCrop",
    "TrainTransform",
    "collate",
    "crop_sample",
    "normalize_image",
    "pad_item",
    "sample_to_item",
    "unpad",
    "unpad_each",
]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
_MEAN = torch.tensor(IMAGENET_MEAN, dtype=torch.float32).view(3, 1, 1)
_STD = torch.tensor(IMAGENET_STD, dtype=torch.float32).view(3, 1, 1)

#: Fill values of the padded border per item key.
_PAD_VALUES: dict[str, float | bool] = {
    "left": 0.0,
    "right": 0.0,
    "disp": float("nan"),
    "disp_right": float("nan"),
    "noc_mask": False,
}


def normalize_image(rgb: np.ndarray) -> torch.Tensor:
    """``uint8 [H, W, 3]`` RGB → ``float32 [3, H, W]``, ``(x/255 − mean) / std`` with ImageNet statistics."""
    tensor = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).to(torch.float32).div_(255.0)
    return (tensor - _MEAN) / _STD


def crop_sample(sample: StereoSample, top: int, left: int, height: int, width: int) -> StereoSample:
    """The window ``[top : top+height, left : left+width]`` of every array of ``sample`` (views, not copies).

    Both views lose the same columns, so ``x_r = x_l − d`` still holds in the window."""
    rows, cols = slice(top, top + height), slice(left, left + width)
    arrays = {key: getattr(sample, key) for key in ("left", "right", "disp", "disp_right", "noc_mask")}
    return replace(sample, **{key: None if array is None else array[rows, cols] for key, array in arrays.items()})


class RandomCrop:
    """Crop ``(height, width)`` at a uniformly random position, the same window for every array.

    Offsets come from torch's default generator, which DataLoader workers seed from the loader's generator
    (:func:`acfnet.data.loader.make_loader`'s ``seed``); with ``num_workers=0`` seed it with ``torch.manual_seed``.
    """

    def __init__(self, height: int, width: int) -> None:
        if height <= 0 or width <= 0:
            raise DataError(f"crop size must be positive, got {height}x{width}")
        self.height, self.width = int(height), int(width)

    def __call__(self, sample: StereoSample) -> StereoSample:
        if sample.height < self.height or sample.width < self.width:
            raise DataError(
                f"sample '{sample.name}' is {sample.height}x{sample.width}, smaller than the training crop "
                f"{self.height}x{self.width}; lower data.crop"
            )
        top = int(torch.randint(0, sample.height - self.height + 1, (1,)))
        left = int(torch.randint(0, sample.width - self.width + 1, (1,)))
        return crop_sample(sample, top, left, self.height, self.width)


def sample_to_item(sample: StereoSample) -> dict[str, Any]:
    """A :class:`StereoSample` as the (unbatched) item dict, normalised, with ``pad = (0, 0)``."""
    item: dict[str, Any] = {
        "left": normalize_image(sample.left),
        "right": normalize_image(sample.right),
        "disp": torch.from_numpy(np.ascontiguousarray(sample.disp, dtype=np.float32)),
        "pad": torch.zeros(2, dtype=torch.int64),
        "name": sample.name,
    }
    for key, dtype in (("disp_right", np.float32), ("noc_mask", np.bool_)):
        if (array := getattr(sample, key)) is not None:
            item[key] = torch.from_numpy(np.ascontiguousarray(array, dtype=dtype))
    return item


def pad_item(item: dict[str, Any], top: int, right: int) -> dict[str, Any]:
    """Pad every map of ``item`` by ``top`` rows above and ``right`` columns on the right; add to ``pad``.

    Images get 0 (the mean colour after normalisation), disparities NaN (unknown), ``noc_mask`` False.
    """
    if top < 0 or right < 0:
        raise DataError(f"padding must be ≥ 0, got top={top}, right={right}")
    out = dict(item)
    if top or right:
        for key, value in _PAD_VALUES.items():
            if key in item:  # (left, right) of the last dimension, then (top, bottom) of the one before
                out[key] = torch.nn.functional.pad(item[key], (0, right, top, 0), value=value)
    out["pad"] = item["pad"] + torch.tensor([top, right], dtype=torch.int64)
    return out


class TrainTransform:
    """Training transform: :class:`RandomCrop` then normalisation (``pad = (0, 0)``)."""

    def __init__(self, crop: Sequence[int] = (256, 512)) -> None:
        self.crop = RandomCrop(int(crop[0]), int(crop[1]))

    def __call__(self, sample: StereoSample) -> dict[str, Any]:
        return sample_to_item(self.crop(sample))


class EvalTransform:
    """Test transform: normalisation, then top / right padding to a multiple of ``multiple`` (16)."""

    def __init__(self, multiple: int = 16) -> None:
        if multiple < 1:
            raise DataError(f"pad multiple must be ≥ 1, got {multiple}")
        self.multiple = int(multiple)

    def __call__(self, sample: StereoSample) -> dict[str, Any]:
        item = sample_to_item(sample)
        top = -sample.height % self.multiple
        right = -sample.width % self.multiple
        return pad_item(item, top, right)


def _as_pad(pad: Any) -> tuple[int, int]:
    tensor = torch.as_tensor(pad, dtype=torch.int64)
    if tensor.ndim == 2:
        if tensor.shape[0] == 0 or not bool((tensor == tensor[0]).all()):
            raise DataError(
                f"unpad: the batch has different paddings {tensor.tolist()}; crop each item with unpad_each"
            )
        tensor = tensor[0]
    if tensor.shape != (2,):
        raise DataError(f"unpad: pad must be (top, right) or [B, 2], got shape {tuple(tensor.shape)}")
    top, right = int(tensor[0]), int(tensor[1])
    if top < 0 or right < 0:
        raise DataError(f"unpad: padding must be ≥ 0, got {(top, right)}")
    return top, right


def unpad(tensor: torch.Tensor, pad: Any) -> torch.Tensor:
    """Crop the test-time padding off ``tensor [..., H, W]``: ``tensor[..., top:, :W − right]``.

    ``pad`` is ``(top, right)`` (ints, a tensor ``[2]``, or a batch's ``pad [B, 2]`` whose rows are equal).
    """
    top, right = _as_pad(pad)
    height, width = tensor.shape[-2:]
    if top > height or right > width:
        raise DataError(f"unpad: padding {(top, right)} larger than the {height}x{width} map")
    return tensor[..., top:, : width - right]


def unpad_each(tensor: torch.Tensor, pad: torch.Tensor) -> list[torch.Tensor]:
    """Per-item :func:`unpad` of ``tensor [B, ..., H, W]`` with ``pad [B, 2]`` (items may differ in size)."""
    pad = torch.as_tensor(pad, dtype=torch.int64)
    if pad.ndim != 2 or pad.shape[0] != tensor.shape[0]:
        raise DataError(f"unpad_each: pad must be [B, 2] with B = {tensor.shape[0]}, got {tuple(pad.shape)}")
    return [unpad(tensor[i], pad[i]) for i in range(tensor.shape[0])]


def collate(items: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Stack item dicts into a batch (``left [B, 3, H, W]``, ``disp [B, H, W]``, ``pad [B, 2]``, ``name``).

    Items of different sizes (e.g. KITTI test images) are padded on the top and right to the largest size in
    the batch, and ``pad`` records it, so :func:`unpad_each` recovers every item. ``disp_right`` /
    ``noc_mask`` are kept only when every item has them.
    """
    if not items:
        raise DataError("collate: empty batch")
    height = max(int(item["left"].shape[-2]) for item in items)
    width = max(int(item["left"].shape[-1]) for item in items)
    padded = [
        pad_item(item, height - int(item["left"].shape[-2]), width - int(item["left"].shape[-1])) for item in items
    ]
    shared = [key for key in ("disp_right", "noc_mask") if all(key in item for item in padded)]
    batch: dict[str, Any] = {
        key: torch.stack([item[key] for item in padded]) for key in ["left", "right", "disp", "pad", *shared]
    }
    batch["name"] = [str(item["name"]) for item in padded]
    return batch
