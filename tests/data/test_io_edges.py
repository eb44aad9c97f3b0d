"""Edges of the disparity I/O that mutation testing found untested: ``[H, W, 1]`` PFM writes and Middlebury
masks stored as 3-channel grey PNGs."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from acfnet.data.io import read_middlebury_nocc_mask, read_pfm, write_pfm
from acfnet.errors import DataError


def test_single_channel_hwc_pfm_is_written_as_greyscale(tmp_path) -> None:
    array = np.arange(12, dtype=np.float32).reshape(3, 4, 1)
    write_pfm(tmp_path / "x.pfm", array)
    assert (tmp_path / "x.pfm").read_bytes()[:3] == b"Pf\n"
    back = read_pfm(tmp_path / "x.pfm")
    assert back.shape == (3, 4)
    np.testing.assert_array_equal(back, array[..., 0])
    with pytest.raises(DataError, match=r"\[H, W\] or \[H, W, 3\]"):
        write_pfm(tmp_path / "y.pfm", np.zeros((3, 4, 2), np.float32))


def test_middlebury_mask_in_three_grey_channels(tmp_path) -> None:
    mask = np.array([[255, 128], [0, 255]], np.uint8)
    cv2.imwrite(str(tmp_path / "grey3.png"), np.repeat(mask[..., None], 3, axis=-1))
    back = read_middlebury_nocc_mask(tmp_path / "grey3.png")
    assert back.shape == (2, 2)
    np.testing.assert_array_equal(back, mask == 255)
    colour = np.zeros((2, 2, 3), np.uint8)
    colour[0, 0] = (255, 0, 0)
    cv2.imwrite(str(tmp_path / "colour.png"), colour)
    with pytest.raises(DataError, match="colour"):
        read_middlebury_nocc_mask(tmp_path / "colour.png")


def test_kitti_writer_accepts_its_largest_value(tmp_path) -> None:
    """65535 / 256 is representable (uint16 65535); anything above is refused."""
    from acfnet.data.io import KITTI_DISPARITY_SCALE, read_kitti_disparity, write_kitti_disparity

    limit = 65535.0 / KITTI_DISPARITY_SCALE
    write_kitti_disparity(tmp_path / "max.png", np.array([[limit, 1.0]]))
    np.testing.assert_array_equal(read_kitti_disparity(tmp_path / "max.png"), np.array([[limit, 1.0]], np.float32))
    with pytest.raises(DataError, match="outside"):
        write_kitti_disparity(tmp_path / "over.png", np.array([[limit + 1 / 256, 1.0]]))


def test_read_disparity_refuses_a_three_channel_pfm(tmp_path) -> None:
    from acfnet.data.io import read_disparity

    write_pfm(tmp_path / "rgb.pfm", np.zeros((2, 3, 3), np.float32))
    with pytest.raises(DataError, match="1-channel"):
        read_disparity(tmp_path / "rgb.pfm")


@pytest.mark.parametrize("scale", [0.5, 1.0, 3.0])
def test_a_positive_pfm_scale_means_big_endian_whatever_its_size(tmp_path, scale: float) -> None:
    """The sign of the scale alone picks the byte order: 0 < scale < 1 is big-endian too."""
    values = np.arange(6, dtype=np.float32).reshape(2, 3) + 0.25
    path = tmp_path / "big.pfm"
    rows_bottom_first = values[::-1].astype(">f4").tobytes()
    path.write_bytes(f"Pf\n3 2\n{scale}\n".encode() + rows_bottom_first)
    np.testing.assert_array_equal(read_pfm(path), values)
