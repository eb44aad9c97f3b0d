"""Transforms: crops keep views and ground truth aligned, padding round-trips, normalisation, collate."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from acfnet.data.sample import StereoSample
from acfnet.data.synthetic import generate_stereo_sample
from acfnet.data.transforms import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    EvalTransform,
    RandomCrop,
    TrainTransform,
    collate,
    crop_sample,
    normalize_image,
    pad_item,
    sample_to_item,
    unpad,
    unpad_each,
)
from acfnet.errors import DataError


def _coded_sample(height: int, width: int, name: str = "s") -> StereoSample:
    """Every array encodes its pixel position, so any misalignment is visible."""
    rows, cols = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    code = (rows * 1000 + cols).astype(np.float32)
    image = np.stack([rows % 256, cols % 256, (rows + cols) % 256], axis=-1).astype(np.uint8)
    return StereoSample(
        left=image,
        right=image[..., ::-1].copy(),
        disp=code,
        disp_right=code + 0.5,
        noc_mask=(rows + cols) % 3 == 0,
        name=name,
    )


def test_normalisation_values():
    rgb = np.array([[[0, 128, 255]]], dtype=np.uint8)
    tensor = normalize_image(rgb)
    assert tensor.shape == (3, 1, 1) and tensor.dtype == torch.float32
    expected = [(v / 255 - m) / s for v, m, s in zip((0, 128, 255), IMAGENET_MEAN, IMAGENET_STD)]
    np.testing.assert_allclose(tensor.flatten().numpy(), expected, rtol=1e-6)
    mean, std = torch.tensor(IMAGENET_MEAN).view(3, 1, 1), torch.tensor(IMAGENET_STD).view(3, 1, 1)
    np.testing.assert_allclose((tensor * std + mean).flatten().numpy(), [0, 128 / 255, 1], atol=1e-6)  # invertible


@settings(max_examples=40, deadline=None)
@given(
    height=st.integers(1, 40),
    width=st.integers(1, 40),
    crop_h=st.integers(1, 40),
    crop_w=st.integers(1, 40),
    multiple=st.sampled_from([1, 4, 16]),
    seed=st.integers(0, 1000),
)
def test_crop_pad_unpad_round_trip(height, width, crop_h, crop_w, multiple, seed):
    crop_h, crop_w = min(crop_h, height), min(crop_w, width)
    sample = _coded_sample(height, width)
    torch.manual_seed(seed)
    cropped = RandomCrop(crop_h, crop_w)(sample)
    top, left = divmod(int(cropped.disp[0, 0]), 1000)
    # One window for every array: left, right, disp, disp_right and the mask.
    window = (slice(top, top + crop_h), slice(left, left + crop_w))
    for key in ("left", "right", "disp", "disp_right", "noc_mask"):
        np.testing.assert_array_equal(getattr(cropped, key), getattr(sample, key)[window])
    item = EvalTransform(multiple)(cropped)
    padded_h, padded_w = item["disp"].shape
    assert padded_h % multiple == 0 and padded_w % multiple == 0
    assert padded_h - crop_h < multiple and padded_w - crop_w < multiple
    pad = item["pad"]
    assert pad.tolist() == [padded_h - crop_h, padded_w - crop_w]
    # Padding sits on the top and the right; unpad gives back every map exactly.
    np.testing.assert_array_equal(unpad(item["disp"], pad).numpy(), cropped.disp)
    np.testing.assert_array_equal(unpad(item["disp_right"], pad).numpy(), cropped.disp_right)
    np.testing.assert_array_equal(unpad(item["noc_mask"], pad).numpy(), cropped.noc_mask)
    np.testing.assert_array_equal(unpad(item["left"], pad).numpy(), normalize_image(cropped.left).numpy())
    if pad[0] > 0:
        assert torch.isnan(item["disp"][: int(pad[0])]).all() and not item["noc_mask"][: int(pad[0])].any()
        assert (item["left"][:, : int(pad[0])] == 0).all()
    if pad[1] > 0:
        assert torch.isnan(item["disp"][:, padded_w - int(pad[1]) :]).all()


def test_random_crop_covers_positions_and_errors_on_small_images():
    sample = _coded_sample(8, 8)
    crop = RandomCrop(4, 4)
    torch.manual_seed(0)
    corners = {int(crop(sample).disp[0, 0]) for _ in range(200)}
    assert corners == {r * 1000 + c for r in range(5) for c in range(5)}  # every window is reachable
    with pytest.raises(DataError, match=r"sample 's' is 8x8, smaller than the training crop 9x4"):
        RandomCrop(9, 4)(sample)


def test_crop_keeps_disparity_meaning():
    sample = generate_stereo_sample(0, height=64, width=128, max_disp=24)
    cropped = crop_sample(sample, 8, 40, 32, 64)
    # x_r = x_l - d still holds inside the crop: warping the cropped right image matches the cropped left.
    rows = np.arange(32)[:, None]
    cols = np.arange(64)[None, :]
    target = np.rint(cols - cropped.disp).astype(int)
    inside = (target >= 0) & cropped.noc_mask
    matched = cropped.right[rows.repeat(64, 1)[inside], target[inside]].astype(float)
    assert np.abs(matched - cropped.left[inside]).mean() < 20  # nearest-pixel sampling of a textured scene
    shifted = cropped.right[rows.repeat(64, 1)[inside], np.clip(target[inside] + 7, 0, 63)].astype(float)
    assert np.abs(shifted - cropped.left[inside]).mean() > np.abs(matched - cropped.left[inside]).mean()


def test_train_transform_items():
    sample = _coded_sample(20, 30, name="a")
    torch.manual_seed(1)
    item = TrainTransform((16, 16))(sample)
    assert item["left"].shape == (3, 16, 16) and item["disp"].shape == (16, 16)
    assert item["pad"].tolist() == [0, 0] and item["pad"].dtype == torch.int64 and item["name"] == "a"
    assert item["noc_mask"].dtype == torch.bool and item["disp_right"].dtype == torch.float32


def test_collate_pads_to_the_largest_and_unpad_each_recovers():
    items = [EvalTransform(16)(_coded_sample(h, w, name=f"s{h}")) for h, w in ((20, 30), (33, 17), (16, 16))]
    batch = collate(items)
    assert batch["left"].shape == (3, 3, 48, 32) and batch["disp"].shape == (3, 48, 32)
    assert batch["pad"].shape == (3, 2) and batch["pad"].dtype == torch.int64
    assert batch["name"] == ["s20", "s33", "s16"]
    for restored, (h, w) in zip(unpad_each(batch["disp"], batch["pad"]), ((20, 30), (33, 17), (16, 16))):
        np.testing.assert_array_equal(restored.numpy(), _coded_sample(h, w).disp)
    with pytest.raises(DataError, match="different paddings"):
        unpad(batch["disp"], batch["pad"])


def test_collate_keeps_optional_keys_only_when_all_have_them():
    full = sample_to_item(_coded_sample(4, 4))
    bare = sample_to_item(
        StereoSample(
            left=np.zeros((4, 4, 3), np.uint8),
            right=np.zeros((4, 4, 3), np.uint8),
            disp=np.zeros((4, 4), np.float32),
            name="b",
        )
    )
    batch = collate([full, bare])
    assert "disp_right" not in batch and "noc_mask" not in batch
    assert "noc_mask" in collate([full, full])
    with pytest.raises(DataError, match="empty batch"):
        collate([])


def test_unpad_accepts_common_pad_forms():
    tensor = torch.arange(2 * 5 * 6).reshape(2, 5, 6)
    expected = tensor[..., 2:, :4]
    for pad in ((2, 2), torch.tensor([2, 2]), torch.tensor([[2, 2], [2, 2]]), [2, 2]):
        assert torch.equal(unpad(tensor, pad), expected)
    with pytest.raises(DataError, match="larger than"):
        unpad(tensor, (9, 0))
    with pytest.raises(DataError, match="≥ 0"):
        pad_item(sample_to_item(_coded_sample(2, 2)), -1, 0)
