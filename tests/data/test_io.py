"""File formats: PFM, KITTI PNG, Middlebury, images — round trips, agreement with OpenCV, clear errors."""

from __future__ import annotations

import struct
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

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
from acfnet.errors import DataError

SETTINGS = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def _random_map(rng: np.random.Generator, height: int, width: int, channels: int) -> np.ndarray:
    shape = (height, width) if channels == 1 else (height, width, 3)
    array = rng.normal(0, 50, shape).astype(np.float32)
    array.flat[rng.random(array.size) < 0.2] = np.nan
    array.flat[0] = np.inf
    return array


# ---------------------------------------------------------------------------------------------------- PFM
@SETTINGS
@given(
    height=st.integers(1, 9),
    width=st.integers(1, 9),
    channels=st.sampled_from([1, 3]),
    little_endian=st.booleans(),
    two_lines=st.booleans(),
    seed=st.integers(0, 2**16),
)
def test_pfm_round_trip_is_exact(tmp_path, height, width, channels, little_endian, two_lines, seed):
    array = _random_map(np.random.default_rng(seed), height, width, channels)
    path = tmp_path / "x.pfm"
    write_pfm(path, array, little_endian=little_endian, size_on_two_lines=two_lines)
    back = read_pfm(path)
    assert back.dtype == np.float32 and back.shape == array.shape
    np.testing.assert_array_equal(back, array)  # NaN positions and inf survive; equal_nan is the default here
    header = path.read_bytes()[:3]
    assert header == (b"PF\n" if channels == 3 else b"Pf\n")


def test_pfm_byte_order_follows_the_scale_sign(tmp_path):
    array = np.array([[1.5, -2.0]], dtype=np.float32)
    write_pfm(tmp_path / "le.pfm", array, little_endian=True)
    write_pfm(tmp_path / "be.pfm", array, little_endian=False)
    le, be = (tmp_path / "le.pfm").read_bytes(), (tmp_path / "be.pfm").read_bytes()
    assert le.startswith(b"Pf\n2 1\n-1\n") and be.startswith(b"Pf\n2 1\n1\n")
    assert struct.unpack("<2f", le[-8:]) == (1.5, -2.0)
    assert struct.unpack(">2f", be[-8:]) == (1.5, -2.0)


def test_pfm_rows_are_stored_bottom_up(tmp_path):
    array = np.array([[1, 2], [3, 4]], dtype=np.float32)  # top row [1, 2]
    write_pfm(tmp_path / "a.pfm", array)
    data = (tmp_path / "a.pfm").read_bytes()
    assert struct.unpack("<4f", data[-16:]) == (3.0, 4.0, 1.0, 2.0)  # file starts with the bottom row
    np.testing.assert_array_equal(read_pfm(tmp_path / "a.pfm"), array)


def test_pfm_reads_hand_written_header_variants(tmp_path):
    values = np.arange(6, dtype=np.float32).reshape(2, 3)
    body = values[::-1].astype(">f4").tobytes()
    for header in (b"Pf\n3\n2\n1.0\n", b"Pf 3 2 1\n", b"Pf\n3 2\n1.0\r\n"):
        path = tmp_path / "h.pfm"
        path.write_bytes(header + body)
        np.testing.assert_array_equal(read_pfm(path), values)


@pytest.mark.parametrize("channels", [1, 3])
def test_pfm_agrees_with_opencv_reader(tmp_path, channels):
    rng = np.random.default_rng(channels)
    array = rng.normal(0, 10, (5, 7) if channels == 1 else (5, 7, 3)).astype(np.float32)
    ours = tmp_path / "ours.pfm"
    write_pfm(ours, array)
    theirs = cv2.imread(str(ours), cv2.IMREAD_UNCHANGED)
    # OpenCV returns the top row first as well; for 3 channels it returns BGR (the file holds RGB).
    expected = array if channels == 1 else array[..., ::-1]
    np.testing.assert_array_equal(theirs, expected)
    # And the other way round: a PFM written by OpenCV (from a BGR array) reads back as RGB here.
    written = tmp_path / "cv.pfm"
    assert cv2.imwrite(str(written), expected)
    np.testing.assert_array_equal(read_pfm(written), array)


def test_read_disparity_turns_inf_into_nan(tmp_path):
    write_pfm(tmp_path / "d.pfm", np.array([[np.inf, 2.0, 0.0]], dtype=np.float32))
    disp = read_disparity(tmp_path / "d.pfm")
    assert np.isnan(disp[0, 0]) and disp[0, 1] == 2.0 and disp[0, 2] == 0.0  # 0 stays a valid value


# -------------------------------------------------------------------------------------------- KITTI PNG
@SETTINGS
@given(height=st.integers(1, 12), width=st.integers(1, 12), seed=st.integers(0, 2**16))
def test_kitti_round_trip_quantisation_and_unknown(tmp_path, height, width, seed):
    rng = np.random.default_rng(seed)
    disp = rng.uniform(0, 255.99, (height, width)).astype(np.float32)
    disp[rng.random((height, width)) < 0.3] = np.nan
    path = tmp_path / "d.png"
    write_kitti_disparity(path, disp)
    back = read_kitti_disparity(path)
    assert back.dtype == np.float32 and back.shape == disp.shape
    np.testing.assert_array_equal(np.isnan(back), np.isnan(disp))
    known = np.isfinite(disp)
    # A valid d below 1/512 px is stored as 1/256 (so that it stays known): the nearest storable value.
    assert np.all(np.abs(back[known] - np.maximum(disp[known], 1 / 256)) <= 1 / 512 + 1e-6)
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and np.all(raw[known] >= 1) and np.all(raw[~known] == 0)


def test_kitti_tiny_valid_disparity_stays_known(tmp_path):
    disp = np.array([[0.0, 1e-4, 1.0]], dtype=np.float32)
    write_kitti_disparity(tmp_path / "d.png", disp)
    back = read_kitti_disparity(tmp_path / "d.png")
    assert np.isfinite(back).all()  # 0 would mean unknown: stored as 1/256 instead
    assert back[0, 0] == pytest.approx(1 / 256) and back[0, 2] == 1.0


def test_kitti_writer_rejects_unrepresentable_values(tmp_path):
    with pytest.raises(DataError, match="outside"):
        write_kitti_disparity(tmp_path / "d.png", np.array([[-1.0, 3.0]]))
    with pytest.raises(DataError, match="outside"):
        write_kitti_disparity(tmp_path / "d.png", np.array([[300.0]]))
    assert not (tmp_path / "d.png").exists()


def test_kitti_reader_rejects_8bit_image(tmp_path):
    write_image(tmp_path / "img.png", np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(DataError, match=r"img\.png.*16-bit"):
        read_kitti_disparity(tmp_path / "img.png")


# ----------------------------------------------------------------------------------------------- images
def test_image_round_trip_keeps_rgb_order(tmp_path):
    rgb = np.zeros((3, 4, 3), np.uint8)
    rgb[..., 0] = 200  # red
    write_image(tmp_path / "r.png", rgb)
    assert cv2.imread(str(tmp_path / "r.png"))[0, 0].tolist() == [0, 0, 200]  # OpenCV sees BGR
    np.testing.assert_array_equal(read_image(tmp_path / "r.png"), rgb)


# ------------------------------------------------------------------------------------------- Middlebury
def test_middlebury_readers(tmp_path):
    disp = np.array([[np.inf, 10.5], [3.0, np.inf]], dtype=np.float32)
    write_pfm(tmp_path / "disp0GT.pfm", disp)
    back = read_middlebury_disparity(tmp_path / "disp0GT.pfm")
    assert np.isnan(back[0, 0]) and np.isnan(back[1, 1]) and back[0, 1] == 10.5
    mask = np.array([[255, 128], [0, 255]], np.uint8)
    cv2.imwrite(str(tmp_path / "mask0nocc.png"), mask)
    np.testing.assert_array_equal(read_middlebury_nocc_mask(tmp_path / "mask0nocc.png"), mask == 255)
    (tmp_path / "calib.txt").write_text(
        "cam0=[1758.23 0 953.34; 0 1758.23 552.29; 0 0 1]\ncam1=[1758.23 0 953.34; 0 1758.23 552.29; 0 0 1]\n"
        "doffs=0\nbaseline=97.99\nwidth=1920\nheight=1080\nndisp=290\nisint=0\nvmin=75\nvmax=262\n"
    )
    calib = read_middlebury_calib(tmp_path / "calib.txt")
    assert calib["ndisp"] == 290 and isinstance(calib["ndisp"], int)
    assert calib["baseline"] == pytest.approx(97.99)
    assert calib["cam0"].shape == (3, 3) and calib["cam0"][0, 2] == pytest.approx(953.34)


def test_middlebury_calib_without_ndisp(tmp_path):
    (tmp_path / "calib.txt").write_text("doffs=0\nbaseline=1\n")
    with pytest.raises(DataError, match=r"calib\.txt.*ndisp"):
        read_middlebury_calib(tmp_path / "calib.txt")
    (tmp_path / "calib.txt").write_text("ndisp 290\n")
    with pytest.raises(DataError, match="line 1"):
        read_middlebury_calib(tmp_path / "calib.txt")


# ------------------------------------------------------------------------------------------ bad files
def _good_pfm(tmp_path: Path) -> bytes:
    write_pfm(tmp_path / "good.pfm", np.ones((4, 5), np.float32))
    return (tmp_path / "good.pfm").read_bytes()


def _good_png(tmp_path: Path) -> bytes:
    write_image(tmp_path / "good.png", (np.arange(48 * 3) % 256).astype(np.uint8).reshape(4, 12, 3))
    return (tmp_path / "good.png").read_bytes()


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda b: b[:-7], "truncated"),
        (lambda b: b + b"\x00\x00\x00\x00", "wrong size"),
        (lambda b: b[:5], "truncated"),
        (lambda b: b"", "empty"),
        (lambda b: b"P6\n4 5\n255\n" + b[12:], "does not start with 'PF' or 'Pf'"),
        (lambda b: b.replace(b"5 4", b"x 4", 1), "corrupt header"),
        (lambda b: b.replace(b"-1\n", b"0\n", 1), "scale"),
        (lambda b: b.replace(b"5 4", b"5 9", 1), "truncated"),
    ],
    ids=["truncated", "trailing", "header-cut", "empty", "not-pfm", "bad-width", "zero-scale", "wrong-height"],
)
def test_pfm_bad_files_name_the_file(tmp_path, mutate, message):
    path = tmp_path / "bad.pfm"
    path.write_bytes(mutate(_good_pfm(tmp_path)))
    with pytest.raises(DataError, match=message) as info:
        read_pfm(path)
    assert str(path) in str(info.value)


@pytest.mark.parametrize(
    "reader", [read_image, read_kitti_disparity, read_middlebury_nocc_mask], ids=["image", "kitti", "mask"]
)
@pytest.mark.parametrize(
    "mutate",
    [lambda b: b[: len(b) // 2], lambda b: b[:-12], lambda b: b"", lambda b: b"not a png at all"],
    ids=["half", "no-iend", "empty", "garbage"],
)
def test_png_bad_files_name_the_file(tmp_path, reader, mutate):
    path = tmp_path / "bad.png"
    path.write_bytes(mutate(_good_png(tmp_path)))
    with pytest.raises(DataError) as info:
        reader(path)
    assert str(path) in str(info.value)
    assert any(word in str(info.value) for word in ("truncated", "corrupt", "empty"))


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(DataError, match="does not exist"):
        read_pfm(tmp_path / "nope.pfm")
    with pytest.raises(DataError, match="is a directory"):
        read_image(tmp_path)
    with pytest.raises(DataError, match="unknown format"):
        read_disparity(tmp_path / "d.exr")


def test_writes_are_atomic_and_leave_no_temporary_files(tmp_path):
    write_pfm(tmp_path / "sub" / "a.pfm", np.zeros((2, 2), np.float32))
    write_kitti_disparity(tmp_path / "sub" / "b.png", np.zeros((2, 2)))
    write_image(tmp_path / "sub" / "c.png", np.zeros((2, 2, 3), np.uint8))
    assert sorted(p.name for p in (tmp_path / "sub").iterdir()) == ["a.pfm", "b.png", "c.png"]
