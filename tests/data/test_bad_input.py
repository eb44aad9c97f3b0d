"""Malformed files: every reader refuses them with one DataError naming the file (issue #12, findings 7 and 8).

Headers are checked before OpenCV decodes anything (``acfnet/data/image_headers.py``); ``calib.txt`` values
are checked field by field. The bombs that need a separate process (memory, a crash inside OpenCV) are in
``test_fuzz_readers.py``.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from acfnet.data.image_headers import (
    DEFAULT_MAX_IMAGE_PIXELS,
    MAX_IMAGE_PIXELS_ENV,
    PNG_SIGNATURE,
    _png_raw_size,
    max_image_pixels,
)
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
from acfnet.data.split_files import read_split_file
from acfnet.errors import ConfigError, DataError
from tests.data.fuzz_readers import CALIB_TEXT, apng, png_chunk, png_with_ihdr

PNG_READERS = {
    "read_image": read_image,
    "read_kitti_disparity": read_kitti_disparity,
    "read_disparity": read_disparity,
    "read_middlebury_nocc_mask": read_middlebury_nocc_mask,
}
HYPOTHESIS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def _seed_png(folder: Path, reader_name: str) -> bytes:
    """A small valid file of the kind ``reader_name`` reads, written by our own writer."""
    path = folder / "seed.png"
    if reader_name in ("read_kitti_disparity", "read_disparity"):
        write_kitti_disparity(path, np.full((4, 12), 3.5))
    else:
        write_image(path, (np.arange(4 * 12 * 3) % 256).astype(np.uint8).reshape(4, 12, 3))
    return path.read_bytes()


# ------------------------------------------------------------------------------------------- finding 7: PNG
@pytest.mark.parametrize("reader_name", sorted(PNG_READERS))
def test_png_whose_header_claims_a_huge_size_is_a_data_error(tmp_path, reader_name):
    """A ~270-byte PNG claiming 100000x100000 pixels raised a raw cv2.error from every PNG reader."""
    data = png_with_ihdr(_seed_png(tmp_path, reader_name), width=100_000, height=100_000)
    assert len(data) < 300
    path = tmp_path / "huge.png"
    path.write_bytes(data)
    with pytest.raises(DataError, match="100000x100000 = 10,000,000,000 pixels, above the limit") as info:
        PNG_READERS[reader_name](path)
    assert str(path) in str(info.value) and MAX_IMAGE_PIXELS_ENV in str(info.value)


@pytest.mark.parametrize("reader_name", sorted(PNG_READERS))
@pytest.mark.parametrize("animated", [False, True], ids=["png", "apng"])
def test_tiny_png_claiming_gigabytes_is_refused_before_decoding(tmp_path, reader_name, animated):
    """A PNG of a few hundred bytes claiming 5000x5000 pixels (under the pixel limit) is refused from its header.

    OpenCV would allocate the full image first; for an animated PNG it zero-fills whole frames (450 MB and
    5 s for 8192x8192, see test_fuzz_readers). Its IDAT cannot hold 5000x5000 pixels: refused before decoding.
    """
    kind = {"depth": 16, "colour": 0} if reader_name in ("read_kitti_disparity", "read_disparity") else {"colour": 6}
    data = png_with_ihdr(_seed_png(tmp_path, reader_name), width=5000, height=5000, **kind)
    path = tmp_path / "bomb.png"
    path.write_bytes(apng(data) if animated else data)
    with pytest.raises(DataError, match="compressed pixel data") as info:
        PNG_READERS[reader_name](path)
    assert str(path) in str(info.value) and "5000x5000" in str(info.value)


def test_animated_png_reads_as_its_still_image(tmp_path):
    """APNG chunks are dropped before decoding: the still image (IDAT) is what a non-animated reader shows."""
    rgb = np.random.default_rng(1).integers(0, 256, (6, 10, 3), dtype=np.uint8)
    write_image(tmp_path / "still.png", rgb)
    (tmp_path / "anim.png").write_bytes(apng((tmp_path / "still.png").read_bytes(), frames=3))
    np.testing.assert_array_equal(read_image(tmp_path / "anim.png"), rgb)


@pytest.mark.parametrize(("width", "height"), [(1, 1), (3, 5), (9, 9), (17, 4), (2, 13)])
@pytest.mark.parametrize(("colour", "depth"), [(0, 1), (0, 8), (2, 8), (0, 16), (6, 16)])
@pytest.mark.parametrize("interlace", [0, 1], ids=["plain", "adam7"])
def test_png_decompressed_size_is_exact(width, height, colour, depth, interlace):
    """The size the IDAT check needs is exact: libpng decodes that many bytes and fails on one fewer."""
    samples = {0: 1, 2: 3, 6: 4}[colour]
    needed = _png_raw_size(width, height, samples * depth, interlace == 1)
    ihdr = struct.pack(">IIBBBBB", width, height, depth, colour, 0, 0, interlace)

    def decodes(size: int) -> bool:
        idat = png_chunk(b"IDAT", zlib.compress(b"\x00" * size))
        data = PNG_SIGNATURE + png_chunk(b"IHDR", ihdr) + idat + png_chunk(b"IEND", b"")
        return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) is not None

    assert decodes(needed) and not decodes(needed - 1)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        ({"width": 0}, "invalid size 0x4"),
        ({"depth": 3}, "bit depth 3 does not exist"),
        ({"colour": 5}, "colour type 5"),
        ({"interlace": 2}, "interlace"),
    ],
)
def test_png_header_fields_are_checked(tmp_path, edit, message):
    path = tmp_path / "bad.png"
    path.write_bytes(png_with_ihdr(_seed_png(tmp_path, "read_image"), **edit))
    with pytest.raises(DataError, match=message):
        read_image(path)


def test_png_header_checksum_and_chunk_lengths_are_checked(tmp_path):
    good = _seed_png(tmp_path, "read_image")
    path = tmp_path / "bad.png"
    path.write_bytes(good[:29] + b"\x00\x00\x00\x00" + good[33:])  # IHDR CRC zeroed
    with pytest.raises(DataError, match="checksum"):
        read_image(path)
    path.write_bytes(good[:33] + struct.pack(">I", 2**31 - 2) + good[37:])  # first chunk after IHDR too long
    with pytest.raises(DataError, match="claims 2147483646 bytes"):
        read_image(path)
    path.write_bytes(good[:33] + png_chunk(b"IEND", b""))  # no IDAT at all
    with pytest.raises(DataError, match=r"no pixel data \(IDAT"):
        read_image(path)


def test_opencv_errors_become_data_errors(tmp_path, monkeypatch):
    path = tmp_path / "ok.png"
    path.write_bytes(_seed_png(tmp_path, "read_image"))

    def failing_imdecode(*args, **kwargs):
        raise cv2.error("OpenCV(5.1.0) loadsave.cpp:80: error: (-215:Assertion failed) pixels <= limit")

    monkeypatch.setattr(cv2, "imdecode", failing_imdecode)
    with pytest.raises(DataError, match=r"could not be decoded .*OpenCV: .*Assertion failed") as info:
        read_image(path)
    assert str(path) in str(info.value)


# ----------------------------------------------------------------------------------------- JPEG and WebP
def _encode(extension: str, image: np.ndarray, params: list[int]) -> bytes:
    ok, data = cv2.imencode(extension, image, params)
    assert ok
    return data.tobytes()


@pytest.mark.parametrize(
    ("extension", "params"),
    [
        (".jpg", [cv2.IMWRITE_JPEG_QUALITY, 100]),
        (".jpg", [cv2.IMWRITE_JPEG_PROGRESSIVE, 1]),
        (".webp", [cv2.IMWRITE_WEBP_QUALITY, 101]),
        (".webp", [cv2.IMWRITE_WEBP_QUALITY, 90]),
    ],
    ids=["jpeg", "jpeg-progressive", "webp-lossless", "webp-lossy"],
)
def test_jpeg_and_webp_read_as_rgb(tmp_path, extension, params):
    bgr = np.zeros((16, 24, 3), np.uint8)
    bgr[..., 2] = 200  # red
    path = tmp_path / f"im{extension}"
    path.write_bytes(_encode(extension, bgr, params))
    rgb = read_image(path)
    assert rgb.shape == (16, 24, 3) and rgb.dtype == np.uint8
    assert abs(int(rgb[8, 12, 0]) - 200) <= 3 and rgb[8, 12, 2] <= 3


def _jpeg_frame(data: bytes) -> int:
    return min(at for at in (data.find(b"\xff\xc0"), data.find(b"\xff\xc2")) if at >= 0)


def test_jpeg_header_claiming_more_blocks_than_the_file_holds_is_refused(tmp_path):
    """A JPEG of under 1 kB claiming 5792x5792 (just under the pixel limit) made OpenCV return a 200 MB image."""
    data = bytearray(_encode(".jpg", np.zeros((8, 8, 3), np.uint8), [cv2.IMWRITE_JPEG_PROGRESSIVE, 1]))
    struct.pack_into(">HH", data, _jpeg_frame(data) + 5, 5792, 5792)
    path = tmp_path / "bomb.jpg"
    path.write_bytes(bytes(data))
    with pytest.raises(DataError, match="8x8 blocks") as info:
        read_image(path)
    assert str(path) in str(info.value)


def test_arithmetic_coded_jpeg_is_refused_with_a_fix(tmp_path):
    data = bytearray(_encode(".jpg", np.zeros((8, 8, 3), np.uint8), []))
    data[_jpeg_frame(data) + 1] = 0xC9  # SOF9: arithmetic coding
    path = tmp_path / "arith.jpg"
    path.write_bytes(bytes(data))
    with pytest.raises(DataError, match=r"unsupported JPEG coding.*re-save"):
        read_image(path)


def test_animated_webp_and_other_formats_are_refused(tmp_path):
    vp8x = b"VP8X" + struct.pack("<I", 10) + bytes([0x02, 0, 0, 0]) + (7).to_bytes(3, "little") * 2
    (tmp_path / "anim.webp").write_bytes(b"RIFF" + struct.pack("<I", 4 + len(vp8x)) + b"WEBP" + vp8x)
    with pytest.raises(DataError, match="animated WebP"):
        read_image(tmp_path / "anim.webp")
    (tmp_path / "im.bmp").write_bytes(_encode(".bmp", np.zeros((4, 4, 3), np.uint8), []))
    with pytest.raises(DataError, match=r"not a PNG, JPEG or WebP.*convert it to PNG"):
        read_image(tmp_path / "im.bmp")


# ---------------------------------------------------------------------------------------------- pixel limit
def test_pixel_limit_applies_to_images_and_pfm_and_is_configurable(tmp_path, monkeypatch):
    write_image(tmp_path / "a.png", np.zeros((4, 12, 3), np.uint8))
    write_pfm(tmp_path / "a.pfm", np.zeros((4, 12), np.float32))
    assert max_image_pixels() == DEFAULT_MAX_IMAGE_PIXELS == 2**25
    monkeypatch.setenv(MAX_IMAGE_PIXELS_ENV, "47")
    with pytest.raises(DataError, match="12x4 = 48 pixels, above the limit of 47"):
        read_image(tmp_path / "a.png")
    with pytest.raises(DataError, match="12x4 = 48 pixels"):
        read_pfm(tmp_path / "a.pfm")
    monkeypatch.setenv(MAX_IMAGE_PIXELS_ENV, "48")
    assert read_image(tmp_path / "a.png").shape == (4, 12, 3) and read_pfm(tmp_path / "a.pfm").shape == (4, 12)
    for bad in ("0", "-3", "many"):
        monkeypatch.setenv(MAX_IMAGE_PIXELS_ENV, bad)
        with pytest.raises(ConfigError, match=f"{MAX_IMAGE_PIXELS_ENV}.*positive integer"):
            read_image(tmp_path / "a.png")


# ---------------------------------------------------------------------------------------------------- KITTI
def test_kitti_reader_checks_the_png_kind_before_decoding(tmp_path):
    path = tmp_path / "rgb16.png"
    assert cv2.imwrite(str(path), np.zeros((4, 4, 3), np.uint16))
    with pytest.raises(DataError, match=r"rgb16\.png must be a single-channel 16-bit PNG; found a 16-bit PNG with 3"):
        read_kitti_disparity(path)
    path = tmp_path / "d.jpg"
    path.write_bytes(_encode(".jpg", np.zeros((4, 4), np.uint8), []))
    with pytest.raises(DataError, match="single-channel 16-bit PNG; found a 8-bit JPEG"):
        read_kitti_disparity(path)


def test_kitti_reader_keeps_exact_values(tmp_path):
    raw = np.array([[0, 1, 256, 65535]], np.uint16)
    assert cv2.imwrite(str(tmp_path / "d.png"), raw)
    disp = read_kitti_disparity(tmp_path / "d.png")
    assert disp.dtype == np.float32 and np.isnan(disp[0, 0])
    assert disp[0, 1:].tolist() == [1 / 256, 1.0, 65535 / 256]


# ------------------------------------------------------------------------------------------------------ PFM
@pytest.mark.parametrize(
    ("header", "message"),
    [
        (b"Pf\n4 5_0\n-1\n", "corrupt header"),
        (b"Pf\n+4 5\n-1\n", "corrupt header"),
        (b"Pf\n0x4 5\n-1\n", "corrupt header"),
        (b"Pf\n4 5\n-1_0\n", "corrupt header"),
        (b"Pf\n4 5\nnan\n", "corrupt header"),
        (b"Pf\n4 5\ninf\n", "corrupt header"),
        (b"Pf\n4 5\n1e400\n", "scale '1e400'; it must be a finite non-zero number"),
        (b"Pf\n4 5\n-0.0\n", "scale '-0.0'"),
        (b"Pf\n4 5\n1e-400\n", "scale '1e-400'"),
        (b"Pf\n0 5\n-1\n", "invalid size 0x5"),
        (b"Pf\n999999999999 999999999999\n-1\n", "truncated"),
    ],
)
def test_pfm_header_fields_are_checked(tmp_path, header, message):
    path = tmp_path / "bad.pfm"
    path.write_bytes(header + np.zeros(20, "<f4").tobytes())
    with pytest.raises(DataError, match=message) as info:
        read_pfm(path)
    assert str(path) in str(info.value)


def test_pfm_non_finite_policy(tmp_path):
    """read_pfm returns values as stored; the disparity readers turn ±inf into NaN and keep NaN."""
    values = np.array([[np.inf, -np.inf, np.nan, 2.5]], np.float32)
    write_pfm(tmp_path / "d.pfm", values)
    raw = read_pfm(tmp_path / "d.pfm")
    assert np.isposinf(raw[0, 0]) and np.isneginf(raw[0, 1]) and np.isnan(raw[0, 2]) and raw[0, 3] == 2.5
    for reader in (read_disparity, read_middlebury_disparity):
        disp = reader(tmp_path / "d.pfm")
        assert np.isnan(disp[0, :3]).all() and disp[0, 3] == 2.5


@HYPOTHESIS
@given(
    tokens=st.lists(
        st.one_of(st.binary(max_size=8), st.sampled_from([b"Pf", b"PF", b"1", b"-1", b"3", b"1e400", b"nan"])),
        min_size=4,
        max_size=4,
    ),
    body=st.binary(max_size=64),
)
def test_pfm_any_header_gives_a_map_or_a_data_error(tmp_path, tokens, body):
    path = tmp_path / "h.pfm"
    path.write_bytes(b"\n".join(tokens) + b"\n" + body)
    try:
        result = read_pfm(path)
    except DataError as exc:
        assert str(path) in str(exc)
        return
    assert result.dtype == np.float32 and result.ndim in (2, 3) and min(result.shape[:2]) >= 1
    assert result.size * 4 == len(body)


# ------------------------------------------------------------------------------------- finding 8: calib.txt
def _calib_with(line: str) -> str:
    """The valid test calib.txt with the line of ``line``'s key replaced by ``line`` (or ``line`` appended)."""
    key = line.split("=", 1)[0]
    lines = [entry for entry in CALIB_TEXT.splitlines() if entry.split("=", 1)[0] != key]
    return "\n".join([*lines, line]) + "\n"


@pytest.mark.parametrize(
    ("line", "field", "expected"),
    [
        ("ndisp=inf", "ndisp", "an integer ≥ 1, e.g. ndisp=290"),
        ("ndisp=0", "ndisp", "an integer ≥ 1"),
        ("ndisp=-5", "ndisp", "an integer ≥ 1"),
        ("ndisp=nan", "ndisp", "an integer ≥ 1"),
        ("ndisp=2.5", "ndisp", "an integer ≥ 1"),
        ("ndisp=1e400", "ndisp", "an integer ≥ 1"),
        ("vmax=1e400", "vmax", "an integer ≥ 0, e.g. vmax=262"),
        ("width=1e400", "width", "an integer ≥ 1"),
        ("isint=2", "isint", "0 or 1"),
        ("baseline=0", "baseline", "a positive number"),
        ("doffs=inf", "doffs", "a finite decimal number, e.g. doffs=0"),
        ("dyavg=0x10", "dyavg", "a finite decimal number"),
        ("cam0=[1]", "cam0", "a 3x3 matrix of finite numbers"),
        ("cam0=[]", "cam0", "a 3x3 matrix"),
        ("cam0=[1 2; 3 4]", "cam0", "a 3x3 matrix"),
        ("cam1=[1 2 3; 4 5 6]", "cam1", "a 3x3 matrix"),
        ("cam1=[1 2 3; 4 5 6; 7 8 9; 1 2 3]", "cam1", "a 3x3 matrix"),
        ("cam1=[1 2 3; 4 5 6; 7 8 nan]", "cam1", "a 3x3 matrix of finite numbers"),
        ("cam0=1 0 0; 0 1 0; 0 0 1", "cam0", "inside brackets"),
    ],
)
def test_calib_bad_values_name_file_field_and_fix(tmp_path, line, field, expected):
    path = tmp_path / "calib.txt"
    path.write_text(_calib_with(line))
    with pytest.raises(DataError, match=r"line \d+: " + field) as info:
        read_middlebury_calib(path)
    assert str(path) in str(info.value) and expected in str(info.value)


def test_calib_unknown_or_repeated_keys_are_refused(tmp_path):
    path = tmp_path / "calib.txt"
    path.write_text(CALIB_TEXT + "camera=1\n")
    with pytest.raises(DataError, match=r"unknown key 'camera'.*cam0, cam1.*fix or remove the line"):
        read_middlebury_calib(path)
    path.write_text(CALIB_TEXT + "ndisp=100\n")
    with pytest.raises(DataError, match="ndisp is given twice"):
        read_middlebury_calib(path)
    path.write_text(_calib_with("vmin=300"))
    with pytest.raises(DataError, match="vmin=300 exceeds vmax=262"):
        read_middlebury_calib(path)


def test_calib_valid_file_parses_to_typed_values(tmp_path):
    path = tmp_path / "calib.txt"
    path.write_text("\ufeff" + _calib_with("ndisp=290.0"))
    calib = read_middlebury_calib(path)
    assert calib["ndisp"] == 290 and isinstance(calib["ndisp"], int) and calib["isint"] == 0
    assert calib["cam1"].shape == (3, 3) and calib["cam1"][2].tolist() == [0.0, 0.0, 1.0]
    assert calib["baseline"] == pytest.approx(97.99) and isinstance(calib["doffs"], float)


@HYPOTHESIS
@given(
    key=st.sampled_from(["cam0", "ndisp", "vmin", "vmax", "baseline", "doffs", "isint", "width"]),
    value=st.text(max_size=30),
)
def test_calib_any_value_gives_valid_numbers_or_a_data_error(tmp_path, key, value):
    path = tmp_path / "calib.txt"
    path.write_text(_calib_with(f"{key}={value}".replace("\n", " ").replace("\r", " ")), encoding="utf-8")
    try:
        calib = read_middlebury_calib(path)
    except DataError as exc:
        assert str(path) in str(exc)
        return
    for name, parsed in calib.items():
        if name.startswith("cam"):
            assert parsed.shape == (3, 3) and np.isfinite(parsed).all()
        else:
            assert np.isfinite(parsed)
    assert calib["ndisp"] >= 1 and calib["vmin"] <= calib["vmax"]


# ------------------------------------------------------------------------------------------------- splits
def test_split_list_that_is_not_utf8_is_a_data_error(tmp_path):
    path = tmp_path / "split.txt"
    path.write_bytes(b"000000_10\n\xff\xfe\n")
    with pytest.raises(DataError, match="not UTF-8 text") as info:
        read_split_file(path)
    assert str(path) in str(info.value)


# ------------------------------------------------------------------------------------------------- predict
def test_predict_reports_a_corrupt_image_in_one_line(tmp_path, capsys):
    """``acfnet predict`` printed a cv2.error traceback for the huge-header PNG; now one line, exit code 2."""
    from acfnet.__main__ import main
    from tests.test_cli import _checkpoint, _pair

    _, _, checkpoint = _checkpoint(tmp_path)
    left, right = _pair(tmp_path)
    left.write_bytes(png_with_ihdr(left.read_bytes(), width=100_000, height=100_000))
    code = main(["predict", "--checkpoint", str(checkpoint), str(left), str(right), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith(f"error: image {left} declares 100000x100000") and err.count("\n") == 1
