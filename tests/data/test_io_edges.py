"""Edges of the disparity I/O that mutation testing found untested (``[H, W, 1]`` PFM writes, Middlebury masks
stored as 3-channel grey PNGs), the decoder outputs the KITTI and mask readers rely on after their header checks,
and images with an EXIF orientation (read as stored)."""

from __future__ import annotations

import zlib

import cv2
import numpy as np
import pytest

from acfnet.data.io import read_image, read_middlebury_nocc_mask, read_pfm, write_pfm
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


@pytest.mark.parametrize("chunk", [b"tRNS", b"sBIT", b"gAMA"])
def test_a_16_bit_grey_png_with_ancillary_chunks_reads_as_one_kitti_channel(tmp_path, chunk: bytes) -> None:
    """read_kitti_disparity trusts OpenCV to decode any header-accepted PNG (16-bit grey) to uint16 [H, W]."""
    from acfnet.data.image_headers import PNG_SIGNATURE
    from acfnet.data.io import read_kitti_disparity
    from tests.data.fuzz_readers import png_chunk

    values = np.array([[0, 256, 512], [768, 1024, 65535]], dtype=">u2")
    payloads = {b"tRNS": b"\x00\x00", b"sBIT": b"\x0c", b"gAMA": (45455).to_bytes(4, "big")}
    rows = b"".join(b"\x00" + row.tobytes() for row in values)
    ihdr = png_chunk(b"IHDR", (3).to_bytes(4, "big") + (2).to_bytes(4, "big") + bytes([16, 0, 0, 0, 0]))
    png = PNG_SIGNATURE + ihdr + png_chunk(chunk, payloads[chunk]) + png_chunk(b"IDAT", zlib.compress(rows))
    (tmp_path / "d.png").write_bytes(png + png_chunk(b"IEND", b""))
    disp = read_kitti_disparity(tmp_path / "d.png")
    assert disp.dtype == np.float32 and disp.shape == (2, 3)
    np.testing.assert_array_equal(disp, np.where(values == 0, np.nan, values / 256.0).astype(np.float32))


@pytest.mark.parametrize("mode", ["1", "L", "LA", "P", "RGB", "RGBA"])
def test_every_8_bit_png_kind_reads_as_a_bool_mask(tmp_path, mode: str) -> None:
    """read_middlebury_nocc_mask trusts OpenCV to decode any PNG of ≤ 8 bits to uint8 (grey, grey + alpha, palette)."""
    from PIL import Image

    grey = np.array([[255, 128, 0], [0, 255, 255]], np.uint8)
    Image.fromarray(grey).convert(mode, dither=Image.Dither.NONE).save(tmp_path / "mask.png")
    mask = read_middlebury_nocc_mask(tmp_path / "mask.png")
    expected = grey == 255 if mode != "1" else grey >= 128  # 1-bit: 128 becomes white
    assert mask.dtype == np.bool_ and mask.shape == (2, 3)
    np.testing.assert_array_equal(mask, expected)


@pytest.mark.parametrize("suffix", [".png", ".jpg"])
def test_an_image_with_an_exif_orientation_reads_as_stored(tmp_path, suffix: str) -> None:
    """OpenCV turns an image by its EXIF orientation in colour mode: a PNG was then refused as 'corrupt' (its size
    no longer matched the header) and a JPEG came back turned, W and H swapped against its disparity map."""
    from PIL import Image

    rgb = np.random.default_rng(0).integers(0, 256, (5, 7, 3), dtype=np.uint8)
    exif = Image.Exif()
    exif[0x0112] = 6  # "rotate 90° clockwise to display"
    plain, turned = tmp_path / f"plain{suffix}", tmp_path / f"turned{suffix}"
    Image.fromarray(rgb).save(plain, quality=100)
    Image.fromarray(rgb).save(turned, quality=100, exif=exif.tobytes())
    assert read_image(turned).shape == (5, 7, 3)
    np.testing.assert_array_equal(read_image(turned), read_image(plain))
