"""Seeded mutation fuzzing of every public file reader in ``acfnet.data``.

Seeds are valid files made by our own writers (``write_pfm``, ``write_kitti_disparity``, ``write_image``;
JPEG and WebP through ``cv2.imencode``, as we have no writer for them; ``calib.txt`` and split lists as text).
Each input is one seed with 1–3 mutations: bit flips, byte overwrites, truncation, insertion, deletion,
duplication, splicing with another seed, and format-aware edits (PNG IHDR fields with the CRC fixed, APNG
chunks, chunk lengths, JPEG frame-header fields, WebP size fields, PFM header tokens, ``calib.txt`` values
and keys). Input ``i`` of a run with seed ``s`` depends only on ``(s, i)``, so every failure is reproducible.

The only outcomes allowed: the reader returns a result of its documented shape and dtype, or raises
:class:`acfnet.errors.DataError` whose message names the file. Anything else is a failure.

Run it at scale (see docs/testing.md, "Fuzzing")::

    PYTHONPATH=$PWD python -m tests.data.fuzz_readers --examples 100000 --seed 1 --keep-failures /tmp/fuzz
"""

from __future__ import annotations

import argparse
import collections
import json
import resource
import struct
import sys
import tempfile
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from acfnet.data.image_headers import PNG_SIGNATURE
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
from acfnet.errors import DataError

Mutation = Callable[[np.random.Generator, bytes, list[bytes]], tuple[bytes, str]]

# Sizes a corrupt header likes to claim: zero, one, the edges of 16/31/32-bit fields, the pixel limit's edge.
INTERESTING_SIZES = (0, 1, 2, 3, 255, 256, 5792, 5793, 16383, 16384, 32768, 65535, 65536, 100000, 2**24, 2**31 - 1)
INTERESTING_TOKENS = (
    b"0", b"-1", b"1", b"-0", b"+5", b"5_0", b"0x10", b"1e400", b"-1e400", b"1e-400", b"nan", b"inf", b"-inf",
    b"99999999999", b"999999999999999999999999", b"65536", b"5792", b"3.5", b"\xff\xfe", b"\x00", b"PF", b"Pf",
)  # fmt: skip
INTERESTING_CALIB_VALUES = (
    "inf", "-inf", "nan", "1e400", "-5", "0", "1", "-0", "0.5", "290.0", "1e20", "[1]", "[]", "[1 2; 3 4]",
    "[1 2 3; 4 5 6]", "[1 2 3; 4 5 6; 7 8 9]", "[1 2 3; 4 5 6; 7 8 nan]", "[1 2 3; 4 5 6; 7 8 9; 1 2 3]",
    "1 2 3", "", "  ", "=", "0x10", "1_0", "[inf 0 0; 0 1 0; 0 0 1]", "\u00e9", "[[1 2 3; 4 5 6; 7 8 9]]",
)  # fmt: skip
CALIB_TEXT = (
    "cam0=[1758.23 0 953.34; 0 1758.23 552.29; 0 0 1]\ncam1=[1758.23 0 953.34; 0 1758.23 552.29; 0 0 1]\n"
    "doffs=0\nbaseline=97.99\nwidth=1920\nheight=1080\nndisp=290\nisint=0\nvmin=75\nvmax=262\ndyavg=0\ndymax=0\n"
)
SPLIT_TEXT = "# a split list\n000000_10\n000001_10  # comment\n\nTEST/A/0000/0006\n"


# ------------------------------------------------------------------------------------------------ PNG helpers
def png_chunk(kind: bytes, payload: bytes) -> bytes:
    """One PNG chunk: length, type, payload, CRC-32 of type + payload."""
    return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", zlib.crc32(kind + payload))


def png_chunks(data: bytes) -> list[tuple[int, bytes, int]]:
    """``(offset, type, length)`` of each whole chunk after the signature (stops at the first broken one)."""
    chunks, position = [], len(PNG_SIGNATURE)
    while position + 12 <= len(data):
        length, kind = struct.unpack_from(">I4s", data, position)
        if position + 12 + length > len(data):
            break
        chunks.append((position, kind, length))
        position += 12 + length
    return chunks


def png_fix_crcs(data: bytes) -> bytes:
    """Recompute every chunk CRC, so that libpng reads on past a corrupted payload."""
    out = bytearray(data)
    for position, _, length in png_chunks(data):
        body = bytes(out[position + 4 : position + 8 + length])
        struct.pack_into(">I", out, position + 8 + length, zlib.crc32(body))
    return bytes(out)


def png_with_ihdr(data: bytes, **fields: int) -> bytes:
    """``data`` with IHDR fields (width, height, depth, colour, interlace) replaced and the CRC fixed."""
    width, height, depth, colour, compression, filtering, interlace = struct.unpack_from(">IIBBBBB", data, 16)
    values = {"width": width, "height": height, "depth": depth, "colour": colour, "interlace": interlace} | fields
    ihdr = struct.pack(
        ">IIBBBBB", values["width"] % 2**32, values["height"] % 2**32, values["depth"] % 256,
        values["colour"] % 256, compression, filtering, values["interlace"] % 256,
    )  # fmt: skip
    return data[:8] + png_chunk(b"IHDR", ihdr) + data[33:]


def png_tiny(width: int, height: int, *, colour: int = 2, depth: int = 8, pixel_bytes: int = 100) -> bytes:
    """A small PNG whose header claims ``width x height`` but whose IDAT holds ``pixel_bytes`` zero bytes."""
    ihdr = struct.pack(">IIBBBBB", width, height, depth, colour, 0, 0, 0)
    idat = zlib.compress(b"\x00" * pixel_bytes, 9)
    return PNG_SIGNATURE + png_chunk(b"IHDR", ihdr) + png_chunk(b"IDAT", idat) + png_chunk(b"IEND", b"")


def apng(data: bytes, frames: int = 2) -> bytes:
    """``data`` (a PNG) turned into an animated PNG: acTL + fcTL (full-size frame 0) before its IDAT."""
    width, height = struct.unpack_from(">II", data, 16)
    actl = png_chunk(b"acTL", struct.pack(">II", frames, 0))
    fctl = png_chunk(b"fcTL", struct.pack(">IIIIIHHBB", 0, width, height, 0, 0, 1, 1, 0, 0))
    return data[:33] + actl + fctl + data[33:]


# ---------------------------------------------------------------------------------------------- mutations
def _position(rng: np.random.Generator, data: bytes) -> int:
    # Half of the edits land in the first 64 bytes, where the headers are.
    limit = len(data) if rng.random() < 0.5 else min(len(data), 64)
    return int(rng.integers(0, max(limit, 1)))


def flip_bits(rng: np.random.Generator, data: bytes, _: list[bytes]) -> tuple[bytes, str]:
    if not data:
        return data, "flip (empty)"
    out = bytearray(data)
    count = int(rng.integers(1, 9))
    for _ in range(count):
        out[_position(rng, data)] ^= 1 << int(rng.integers(0, 8))
    return bytes(out), f"flip {count} bits"


def overwrite_bytes(rng: np.random.Generator, data: bytes, _: list[bytes]) -> tuple[bytes, str]:
    if not data:
        return data, "overwrite (empty)"
    out = bytearray(data)
    start = _position(rng, data)
    count = int(rng.integers(1, 9))
    value = int(rng.choice([0x00, 0xFF, 0x7F, 0x80, int(rng.integers(0, 256))]))
    for k in range(start, min(start + count, len(out))):
        out[k] = value
    return bytes(out), f"overwrite {count} bytes at {start} with {value:#04x}"


def truncate(rng: np.random.Generator, data: bytes, _: list[bytes]) -> tuple[bytes, str]:
    cut = int(rng.integers(0, max(len(data), 1)))
    return data[:cut], f"truncate to {cut}"


def insert_bytes(rng: np.random.Generator, data: bytes, _: list[bytes]) -> tuple[bytes, str]:
    at = _position(rng, data)
    blob = rng.integers(0, 256, int(rng.integers(1, 33)), dtype=np.uint8).tobytes()
    return data[:at] + blob + data[at:], f"insert {len(blob)} bytes at {at}"


def delete_range(rng: np.random.Generator, data: bytes, _: list[bytes]) -> tuple[bytes, str]:
    at = _position(rng, data)
    count = int(rng.integers(1, 65))
    return data[:at] + data[at + count :], f"delete {count} bytes at {at}"


def duplicate_range(rng: np.random.Generator, data: bytes, _: list[bytes]) -> tuple[bytes, str]:
    at = _position(rng, data)
    count = int(rng.integers(1, 257))
    return data[: at + count] + data[at : at + count] + data[at + count :], f"duplicate {count} bytes at {at}"


def splice(rng: np.random.Generator, data: bytes, seeds: list[bytes]) -> tuple[bytes, str]:
    other = seeds[int(rng.integers(0, len(seeds)))]
    at, at_other = _position(rng, data), int(rng.integers(0, max(len(other), 1)))
    return data[:at] + other[at_other:], f"splice at {at} with another seed from {at_other}"


def png_edit_header(rng: np.random.Generator, data: bytes, _: list[bytes]) -> tuple[bytes, str]:
    if len(data) < 33 or not data.startswith(PNG_SIGNATURE):
        return data, "png header (not a png)"
    name = str(rng.choice(["width", "height", "both", "depth", "colour", "interlace"]))
    if name in ("width", "height", "both"):
        width, height = (int(rng.choice(INTERESTING_SIZES)) for _ in range(2))
        fields = {"width": width, "height": height} if name == "both" else {name: width}
    elif name == "depth":
        fields = {"depth": int(rng.choice([0, 1, 2, 4, 8, 16, 32, 255]))}
    elif name == "colour":
        fields = {"colour": int(rng.choice([0, 1, 2, 3, 4, 5, 6, 7, 255]))}
    else:
        fields = {"interlace": int(rng.choice([0, 1, 2]))}
    out = png_with_ihdr(data, **fields)
    if rng.random() < 0.1:  # sometimes leave the old CRC in place
        out = out[:29] + data[29:33] + out[33:]
    return out, f"png IHDR {fields}"


def png_edit_chunks(rng: np.random.Generator, data: bytes, _: list[bytes]) -> tuple[bytes, str]:
    if not data.startswith(PNG_SIGNATURE) or len(data) < 33:
        return data, "png chunks (not a png)"
    choice = int(rng.integers(0, 4))
    if choice == 0:
        return apng(data, int(rng.choice([1, 2, 3, 1000]))), "png made animated (acTL + fcTL)"
    chunks = png_chunks(data)
    if not chunks:
        return data, "png chunks (none)"
    position, kind, _length = chunks[int(rng.integers(0, len(chunks)))]
    if choice == 1:
        new = int(rng.choice([0, 1, 13, 2**31 - 1, 2**31, 2**32 - 1, int(rng.integers(0, 4096))]))
        return data[:position] + struct.pack(">I", new) + data[position + 4 :], f"png {kind!r} length -> {new}"
    if choice == 2:
        return data[:position] + data[position + 12 + _length :], f"png {kind!r} chunk removed"
    return data[:position] + png_chunk(b"IDAT", b"") + data[position:], f"png empty IDAT before {kind!r}"


def png_fix_crc_after(mutation: Mutation) -> Mutation:
    def mutate(rng: np.random.Generator, data: bytes, seeds: list[bytes]) -> tuple[bytes, str]:
        out, description = mutation(rng, data, seeds)
        return (png_fix_crcs(out) if out.startswith(PNG_SIGNATURE) else out), description + " (CRCs fixed)"

    return mutate


def _jpeg_frame_offset(data: bytes) -> int | None:
    for marker in (b"\xff\xc0", b"\xff\xc1", b"\xff\xc2"):
        at = data.find(marker, 2)
        if at >= 0:
            return at
    return None


def jpeg_edit_frame(rng: np.random.Generator, data: bytes, _: list[bytes]) -> tuple[bytes, str]:
    at = _jpeg_frame_offset(data)
    if at is None or at + 19 > len(data):
        return data, "jpeg frame (none)"
    out = bytearray(data)
    name = str(rng.choice(["height", "width", "marker", "components", "sampling", "precision"]))
    if name in ("height", "width"):
        value = int(rng.choice([v for v in INTERESTING_SIZES if v < 65536]))
        struct.pack_into(">H", out, at + 5 + (0 if name == "height" else 2), value)
    elif name == "marker":
        value = int(rng.choice([0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC9, 0xCA, 0xCF]))
        out[at + 1] = value
    elif name == "components":
        value = int(rng.choice([0, 1, 2, 3, 4, 255]))
        out[at + 9] = value
    elif name == "sampling":
        value = int(rng.choice([0x00, 0x11, 0x22, 0x44, 0x55, 0xFF]))
        out[at + 11] = value
    else:
        value = int(rng.choice([0, 8, 12, 16]))
        out[at + 4] = value
    return bytes(out), f"jpeg SOF {name} -> {value}"


def webp_edit_header(rng: np.random.Generator, data: bytes, _: list[bytes]) -> tuple[bytes, str]:
    if data[:4] != b"RIFF" or len(data) < 30:
        return data, "webp header (not a webp)"
    out = bytearray(data)
    name = str(rng.choice(["riff_size", "dims", "kind"]))
    if name == "riff_size":
        value = int(rng.choice([0, 4, len(data) - 8, len(data), 2**31, 2**32 - 1]))
        struct.pack_into("<I", out, 4, value % 2**32)
    elif name == "kind":
        value = int(rng.integers(0, 3))
        out[12:16] = (b"VP8 ", b"VP8L", b"VP8X")[value]
    else:
        value = int(rng.integers(0, 2**32))
        if out[12:16] == b"VP8L":
            struct.pack_into("<I", out, 21, value)
        elif out[12:16] == b"VP8 ":
            struct.pack_into("<I", out, 26, value)
        else:
            out[24:30] = value.to_bytes(4, "little") + b"\xff\x00"
    return bytes(out), f"webp {name} -> {value}"


def pfm_edit_token(rng: np.random.Generator, data: bytes, _: list[bytes]) -> tuple[bytes, str]:
    header_end = data.find(b"\n", data.find(b"\n", data.find(b"\n") + 1) + 1)
    if header_end < 0:
        return data, "pfm token (no header)"
    tokens = data[:header_end].split()
    if not tokens:
        return data, "pfm token (empty header)"
    index = int(rng.integers(0, len(tokens)))
    token = bytes(rng.choice(INTERESTING_TOKENS))
    tokens[index] = token
    separator = bytes(rng.choice([b"\n", b" ", b"\r\n", b"\t"]))
    return separator.join(tokens) + data[header_end:], f"pfm header token {index} -> {token!r}"


def pfm_edit_size(rng: np.random.Generator, data: bytes, _: list[bytes]) -> tuple[bytes, str]:
    """Change width/height and resize the body to match, so that the header checks pass and the data reader runs."""
    tokens = data.split(maxsplit=4)
    if len(tokens) < 5 or tokens[0] not in (b"PF", b"Pf"):
        return data, "pfm size (not a pfm)"
    width, height = int(rng.integers(1, 40)), int(rng.integers(1, 40))
    channels = 3 if tokens[0] == b"PF" else 1
    body = rng.normal(0, 100, width * height * channels).astype("<f4")
    body[rng.random(body.size) < 0.1] = np.float32(rng.choice([np.nan, np.inf, -np.inf]))
    header = tokens[0] + b"\n%d %d\n-1\n" % (width, height)
    return header + body.tobytes(), f"pfm resized to {width}x{height} with non-finite values"


def text_edit_value(rng: np.random.Generator, data: bytes, _: list[bytes]) -> tuple[bytes, str]:
    lines = data.decode("utf-8", errors="replace").splitlines()
    if not lines:
        return data, "text value (empty)"
    index = int(rng.integers(0, len(lines)))
    key = lines[index].split("=", 1)[0]
    value = str(rng.choice(INTERESTING_CALIB_VALUES))
    lines[index] = f"{key}={value}"
    return ("\n".join(lines) + "\n").encode(), f"line {index + 1} -> {lines[index]!r}"


def text_edit_line(rng: np.random.Generator, data: bytes, _: list[bytes]) -> tuple[bytes, str]:
    lines = data.split(b"\n")
    index = int(rng.integers(0, max(len(lines), 1)))
    choice = int(rng.integers(0, 5))
    if choice == 0 and lines:
        del lines[index % len(lines)]
        what = "deleted"
    elif choice == 1 and lines:
        lines.insert(index, lines[index % len(lines)])
        what = "duplicated"
    elif choice == 2 and lines:
        key_value = lines[index % len(lines)].split(b"=", 1)
        new_key = bytes(rng.choice([b"camera", b"cam2", b"ndisps", b"", b"nd isp", b"NDISP"]))
        lines[index % len(lines)] = new_key + (b"=" + key_value[1] if len(key_value) > 1 else b"")
        what = f"key renamed {new_key!r}"
    elif choice == 3:
        lines.insert(index, bytes(rng.choice([b"\xff\xfe\x00", b"\xef\xbb\xbfndisp=5", b"\x00\x00", b"#", b"a=b=c"])))
        what = "odd bytes inserted"
    else:
        lines = [line.replace(b"=", b" ") for line in lines]
        what = "'=' removed"
    return b"\n".join(lines), f"line {index + 1} {what}"


GENERIC: tuple[Mutation, ...] = (
    flip_bits, overwrite_bytes, truncate, insert_bytes, delete_range, duplicate_range, splice,
)  # fmt: skip
PNG_MUTATIONS = (
    *GENERIC, png_edit_header, png_edit_header, png_edit_chunks,
    png_fix_crc_after(flip_bits), png_fix_crc_after(overwrite_bytes), png_fix_crc_after(png_edit_chunks),
)  # fmt: skip
JPEG_MUTATIONS = (*GENERIC, jpeg_edit_frame, jpeg_edit_frame)
WEBP_MUTATIONS = (*GENERIC, webp_edit_header, webp_edit_header)
PFM_MUTATIONS = (*GENERIC, pfm_edit_token, pfm_edit_token, pfm_edit_size)
TEXT_MUTATIONS = (flip_bits, truncate, insert_bytes, delete_range, text_edit_value, text_edit_value, text_edit_line)


# ------------------------------------------------------------------------------------------- result checks
def check_float_map(result: Any, *, channels_ok: bool = False, finite_or_nan: bool = True) -> str:
    """Empty string when ``result`` is a float32 ``[H, W]`` (or ``[H, W, 3]``) map, else what is wrong."""
    if not isinstance(result, np.ndarray) or result.dtype != np.float32:
        return f"expected a float32 array, got {type(result).__name__} {getattr(result, 'dtype', '')}"
    if not (result.ndim == 2 or (channels_ok and result.ndim == 3 and result.shape[2] == 3)):
        return f"bad shape {result.shape}"
    if min(result.shape[:2]) < 1:
        return f"empty shape {result.shape}"
    if finite_or_nan and np.isinf(result).any():
        return "a disparity reader returned inf (it must become NaN)"
    return ""


def check_kitti(result: Any) -> str:
    problem = check_float_map(result)
    if problem:
        return problem
    known = result[np.isfinite(result)]
    if known.size and (known.min() < 1 / 256 or known.max() > 65535 / 256):
        return f"KITTI disparity outside [1/256, 65535/256]: {known.min()}..{known.max()}"
    return ""


def check_image(result: Any) -> str:
    if not isinstance(result, np.ndarray) or result.dtype != np.uint8 or result.ndim != 3 or result.shape[2] != 3:
        return f"expected uint8 [H, W, 3], got {getattr(result, 'dtype', type(result).__name__)} {np.shape(result)}"
    if not result.flags.c_contiguous or min(result.shape[:2]) < 1:
        return "image is empty or not C-contiguous"
    return ""


def check_mask(result: Any) -> str:
    if not isinstance(result, np.ndarray) or result.dtype != np.bool_ or result.ndim != 2 or min(result.shape) < 1:
        return f"expected bool [H, W], got {getattr(result, 'dtype', type(result).__name__)} {np.shape(result)}"
    return ""


def check_calib(result: Any) -> str:
    if not isinstance(result, dict) or not isinstance(result.get("ndisp"), int) or result["ndisp"] < 1:
        return f"expected a dict with an int ndisp >= 1, got {result!r:.200}"
    for key, value in result.items():
        if key.startswith("cam"):
            if not (isinstance(value, np.ndarray) and value.shape == (3, 3) and np.isfinite(value).all()):
                return f"{key} is not a finite 3x3 matrix: {value!r:.100}"
        elif not (isinstance(value, int | float) and np.isfinite(value)):
            return f"{key}={value!r} is not a finite number"
    if result.get("vmin", 0) > result.get("vmax", float("inf")):
        return "vmin > vmax"
    return ""


def check_split(result: Any) -> str:
    if not (isinstance(result, list) and result and all(isinstance(n, str) and n.strip() == n and n for n in result)):
        return f"expected a non-empty list of names, got {result!r:.200}"
    if len(set(result)) != len(result):
        return "duplicate names"
    return ""


# ------------------------------------------------------------------------------------------------- targets
@dataclass(frozen=True)
class Target:
    """A reader under test: the function, the file name it reads, its seeds, mutations and result check."""

    name: str
    reader: Callable[[Path], Any]
    file_name: str
    seeds: tuple[bytes, ...]
    mutations: tuple[Mutation, ...]
    check: Callable[[Any], str]


def _written(folder: Path, name: str, write: Callable[[Path], None]) -> bytes:
    path = folder / name
    write(path)
    return path.read_bytes()


def _encoded(extension: str, image: np.ndarray, params: list[int]) -> bytes:
    ok, encoded = cv2.imencode(extension, image, params)
    assert ok, extension
    return encoded.tobytes()


def make_targets(folder: Path) -> list[Target]:
    """Every public reader of ``acfnet.data`` with seeds written (by our writers) into ``folder``."""
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (7, 9, 3), dtype=np.uint8)
    smooth = np.repeat(np.linspace(0, 255, 24, dtype=np.uint8)[None, :, None], 16, axis=0).repeat(3, axis=2)
    disp = rng.uniform(0, 100, (6, 8)).astype(np.float32)
    disp[0, :3] = (np.inf, np.nan, 0.0)
    sparse = disp.copy()
    sparse[rng.random(sparse.shape) < 0.4] = np.nan
    mask = rng.choice(np.array([0, 128, 255], np.uint8), (5, 6))
    pfm_seeds = (
        _written(folder, "a.pfm", lambda p: write_pfm(p, disp)),
        _written(folder, "b.pfm", lambda p: write_pfm(p, rng.normal(size=(4, 3, 3)), little_endian=False)),
        _written(folder, "c.pfm", lambda p: write_pfm(p, disp[:3, :5], size_on_two_lines=True)),
    )
    disparity_pfm_seeds = (pfm_seeds[0], pfm_seeds[2])
    png_seeds = (
        _written(folder, "rgb.png", lambda p: write_image(p, rgb)),
        _written(folder, "grey.png", lambda p: write_image(p, rgb[..., 0])),
        _written(folder, "smooth.png", lambda p: write_image(p, smooth)),
    )
    png_seeds = (*png_seeds, apng(png_seeds[0]))
    kitti_seeds = (
        _written(folder, "k1.png", lambda p: write_kitti_disparity(p, sparse)),
        _written(folder, "k2.png", lambda p: write_kitti_disparity(p, np.full((3, 40), 7.25))),
    )
    jpeg_seeds = (
        _encoded(".jpg", rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90]),
        _encoded(".jpg", smooth, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1]),
        _encoded(".jpg", rgb[..., 0], [cv2.IMWRITE_JPEG_QUALITY, 50]),
    )
    webp_seeds = (
        _encoded(".webp", rgb[..., ::-1], [cv2.IMWRITE_WEBP_QUALITY, 80]),
        _encoded(".webp", smooth, [cv2.IMWRITE_WEBP_QUALITY, 101]),  # lossless
    )
    mask_seeds = (_written(folder, "m.png", lambda p: write_image(p, mask)),)
    return [
        Target("read_pfm", read_pfm, "x.pfm", pfm_seeds, PFM_MUTATIONS,
               lambda r: check_float_map(r, channels_ok=True, finite_or_nan=False)),
        Target("read_disparity[pfm]", read_disparity, "x.pfm", disparity_pfm_seeds, PFM_MUTATIONS, check_float_map),
        Target("read_middlebury_disparity", read_middlebury_disparity, "disp0GT.pfm", disparity_pfm_seeds,
               PFM_MUTATIONS, check_float_map),
        Target("read_kitti_disparity", read_kitti_disparity, "000000_10.png", kitti_seeds, PNG_MUTATIONS, check_kitti),
        Target("read_disparity[png]", read_disparity, "x.png", kitti_seeds, PNG_MUTATIONS, check_kitti),
        Target("read_image[png]", read_image, "im0.png", png_seeds, PNG_MUTATIONS, check_image),
        Target("read_image[jpeg]", read_image, "im0.jpg", jpeg_seeds, JPEG_MUTATIONS, check_image),
        Target("read_image[webp]", read_image, "im0.webp", webp_seeds, WEBP_MUTATIONS, check_image),
        Target("read_middlebury_nocc_mask", read_middlebury_nocc_mask, "mask0nocc.png", mask_seeds, PNG_MUTATIONS,
               check_mask),
        Target("read_middlebury_calib", read_middlebury_calib, "calib.txt", (CALIB_TEXT.encode(),), TEXT_MUTATIONS,
               check_calib),
        Target("read_split_file", read_split_file, "split.txt", (SPLIT_TEXT.encode(),), TEXT_MUTATIONS, check_split),
    ]  # fmt: skip


def mutate(target: Target, seed: int, index: int) -> tuple[bytes, str]:
    """Input ``index`` of run ``seed`` for ``target``: one of its seeds with 1–3 of its mutations."""
    rng = np.random.default_rng([seed, index])
    seed_index = int(rng.integers(0, len(target.seeds)))
    data = target.seeds[seed_index]
    steps = [f"seed {seed_index}"]
    for _ in range(int(rng.choice([1, 1, 2, 3]))):
        mutation = target.mutations[int(rng.integers(0, len(target.mutations)))]
        data, description = mutation(rng, data, list(target.seeds))
        steps.append(description)
    return data, "; ".join(steps)


# ------------------------------------------------------------------------------------------------- running
@dataclass
class FuzzReport:
    """Counts per ``(target, outcome)``, failures, and the slowest input."""

    examples: int = 0
    seed: int = 0
    outcomes: collections.Counter[tuple[str, str]] = field(default_factory=collections.Counter)
    failures: list[dict[str, Any]] = field(default_factory=list)
    slowest: tuple[float, str, str] = (0.0, "", "")
    seconds: float = 0.0

    def summary(self) -> dict[str, Any]:
        per_target: dict[str, dict[str, int]] = collections.defaultdict(dict)
        for (target, outcome), count in sorted(self.outcomes.items()):
            per_target[target][outcome] = count
        return {
            "examples": self.examples,
            "seed": self.seed,
            "seconds": round(self.seconds, 1),
            "failures": len(self.failures),
            "slowest_input_s": round(self.slowest[0], 3),
            "slowest_input": f"{self.slowest[1]}: {self.slowest[2]}",
            "outcomes": dict(per_target),
        }


def run_one(target: Target, data: bytes, folder: Path) -> tuple[str, str]:
    """Read ``data`` with the target's reader: ``(outcome, problem)``; ``problem`` is empty unless it failed."""
    path = folder / target.file_name
    path.write_bytes(data)
    try:
        result = target.reader(path)
    except DataError as exc:
        if str(path) not in str(exc):
            return "DataError", f"DataError without the file name: {exc}"
        return "DataError", ""
    except Exception as exc:  # every other exception is a failure: recorded, not raised
        return type(exc).__name__, f"{type(exc).__name__}: {exc}"
    return "ok", target.check(result)


def run_fuzz(
    examples: int,
    *,
    seed: int = 0,
    folder: Path | None = None,
    keep_failures: Path | None = None,
    only: str | None = None,
    start: int = 0,
    trace: Path | None = None,
) -> FuzzReport:
    """Run inputs ``start … start + examples − 1``, round-robin over the targets (``only``: names containing it).

    ``trace``: a file that holds the index of the input being read (``os.write`` before each read), so that an
    input that crashes the interpreter (a segfault in a decoder) can be found and replayed with ``start``.
    """
    with tempfile.TemporaryDirectory(prefix="acfnet-fuzz-") as scratch:
        work = Path(folder or scratch)
        (work / "seeds").mkdir(parents=True, exist_ok=True)
        targets = [t for t in make_targets(work / "seeds") if only is None or only in t.name]
        report = FuzzReport(examples=examples, seed=seed)
        clock = time.perf_counter()
        for index in range(start, start + examples):
            target = targets[index % len(targets)]
            data, description = mutate(target, seed, index)
            if trace is not None:
                trace.write_text(f"{index} {target.name} {description}\n")
            began = time.perf_counter()
            outcome, problem = run_one(target, data, work)
            took = time.perf_counter() - began
            if took > report.slowest[0]:
                report.slowest = (took, target.name, description)
            report.outcomes[(target.name, outcome)] += 1
            if problem:
                failure = {"index": index, "target": target.name, "mutation": description, "problem": problem[:500]}
                report.failures.append(failure)
                if keep_failures is not None:
                    keep_failures.mkdir(parents=True, exist_ok=True)
                    (keep_failures / f"{index:07d}-{target.file_name}").write_bytes(data)
        report.seconds = time.perf_counter() - clock
    return report


def peak_rss_mb() -> float:
    """This process's peak resident memory (``ru_maxrss``, KiB on Linux) in MiB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


# ------------------------------------------------------------------------------------------- memory bombs
def _jpeg_with_size(data: bytes, width: int, height: int) -> bytes:
    at = _jpeg_frame_offset(data)
    assert at is not None
    out = bytearray(data)
    struct.pack_into(">HH", out, at + 5, height, width)
    return bytes(out)


def _webp_with_size(data: bytes, width: int, height: int) -> bytes:
    out = bytearray(data)
    if out[12:16] == b"VP8L":
        bits = struct.unpack_from("<I", out, 21)[0] & ~((1 << 28) - 1)
        struct.pack_into("<I", out, 21, bits | (width - 1) | ((height - 1) << 14))
    else:
        struct.pack_into("<HH", out, 26, width, height)
    return bytes(out)


def _pfm_with_size(data: bytes, width: int, height: int) -> bytes:
    magic, _, _, scale, body = data.split(maxsplit=4)
    return magic + b"\n%d %d\n" % (width, height) + scale + b"\n" + body


def bomb_cases(targets: list[Target]) -> list[tuple[str, str, bytes]]:
    """Small (< 1 MB) malformed files whose headers claim large images: ``(target, label, bytes)``.

    ``LIMIT`` = 5792x5792 is just under the default pixel limit (2**25), so the pixel limit alone does not
    refuse it; "apng" cases are animated PNGs (OpenCV 5 zero-fills whole frames for them).
    """
    by_name = {t.name: t for t in targets}
    cases: list[tuple[str, str, bytes]] = []
    for name in ("read_image[png]", "read_kitti_disparity", "read_middlebury_nocc_mask"):
        seed = by_name[name].seeds[0]
        kind = {"depth": 16, "colour": 0} if name == "read_kitti_disparity" else {"colour": 6}
        cases += [
            (name, "huge header 100000x100000", png_with_ihdr(seed, width=100_000, height=100_000)),
            (name, "32768x32768, tiny IDAT", png_with_ihdr(seed, width=32768, height=32768, **kind)),
            (name, "LIMIT, tiny IDAT", png_with_ihdr(seed, width=5792, height=5792, **kind)),
            (name, "apng 32768x32768, tiny IDAT", apng(png_with_ihdr(seed, width=32768, height=32768, **kind))),
            (name, "apng 8192x8192, tiny IDAT", apng(png_with_ihdr(seed, width=8192, height=8192, **kind))),
            (name, "apng 5000x5000, tiny IDAT", apng(png_with_ihdr(seed, width=5000, height=5000, **kind))),
            (name, "1x2**24, tiny IDAT", png_with_ihdr(seed, width=1, height=2**24, **kind)),
        ]
    for index, seed in enumerate(by_name["read_image[jpeg]"].seeds):
        cases += [
            ("read_image[jpeg]", f"seed {index} 65535x65535", _jpeg_with_size(seed, 65535, 65535)),
            ("read_image[jpeg]", f"seed {index} LIMIT", _jpeg_with_size(seed, 5792, 5792)),
        ]
    for index, seed in enumerate(by_name["read_image[webp]"].seeds):
        cases += [
            ("read_image[webp]", f"seed {index} 16383x16383", _webp_with_size(seed, 16383, 16383)),
            ("read_image[webp]", f"seed {index} LIMIT", _webp_with_size(seed, 5792, 5792)),
        ]
    for name in ("read_pfm", "read_disparity[pfm]", "read_middlebury_disparity"):
        seed = by_name[name].seeds[0]
        cases += [
            (name, "header 100000x100000", _pfm_with_size(seed, 100_000, 100_000)),
            (name, "header LIMIT", _pfm_with_size(seed, 5792, 5792)),
        ]
    cases += [
        ("read_middlebury_calib", "900 kB line", b"ndisp=" + b"9" * 900_000 + b"\n"),
        ("read_middlebury_calib", "90000 matrix rows", b"cam0=[" + b"1 2 3;" * 90_000 + b"]\nndisp=5\n"),
        ("read_split_file", "900 kB of names", b"\n".join(b"n%d" % i for i in range(100_000))),
    ]
    assert all(len(data) < 1_000_000 for _, _, data in cases)
    return cases


def _status_mib(field_name: str) -> float:
    """A ``/proc/self/status`` field (``VmHWM``, ``VmRSS``, ``VmSize``) in MiB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field_name + ":"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no {field_name} in /proc/self/status")


def _reset_peak() -> None:
    """Reset this process's resident-memory high-water mark (``VmHWM``); Linux >= 4.0."""
    Path("/proc/self/clear_refs").write_text("5")


def memory_run(inputs_per_target: int, *, seed: int = 0, address_space_mb: int = 2048) -> dict[str, Any]:
    """Peak resident memory, beyond what was resident before, of each read of the bombs and of fuzz inputs.

    The high-water mark is reset before every read (``/proc/self/clear_refs``), so each number is that one
    read's peak, native (OpenCV) allocations included. The address space is capped at its current size plus
    ``address_space_mb`` as a safety net: a reader that tries to allocate gigabytes fails there (and counts as
    a failure) instead of exhausting the machine.
    """
    size_now = int(_status_mib("VmSize") * 2**20)
    resource.setrlimit(resource.RLIMIT_AS, (size_now + address_space_mb * 2**20, resource.RLIM_INFINITY))
    with tempfile.TemporaryDirectory(prefix="acfnet-memory-") as scratch:
        work = Path(scratch)
        (work / "seeds").mkdir()
        targets = make_targets(work / "seeds")
        by_name = {t.name: t for t in targets}
        inputs = [(name, label, data) for name, label, data in bomb_cases(targets)]
        for number, target in enumerate(targets):
            for index in range(inputs_per_target):
                data, description = mutate(target, seed, number * inputs_per_target + index)
                if len(data) < 1_000_000:
                    inputs.append((target.name, f"fuzz {description}", data))
        cases, worst = [], {}
        for name, label, data in inputs:
            before = _status_mib("VmRSS")
            _reset_peak()
            began = time.perf_counter()
            outcome, problem = run_one(by_name[name], data, work)
            took = time.perf_counter() - began
            peak = _status_mib("VmHWM") - before
            row = {"target": name, "label": label, "bytes": len(data), "outcome": outcome, "problem": problem[:300],
                   "peak_mb": round(peak, 1), "seconds": round(took, 3)}  # fmt: skip
            if not label.startswith("fuzz"):
                cases.append(row)
            if name not in worst or peak > worst[name]["peak_mb"]:
                worst[name] = row
    per_target = collections.Counter(name for name, _, _ in inputs)
    return {
        "inputs": len(inputs),
        "inputs_per_target": dict(per_target),
        "worst_per_target": worst,
        "bombs": cases,
        "failures": [row for row in cases if row["problem"]],
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--examples", type=int, default=10_000, help="number of mutated inputs (default 10000)")
    parser.add_argument("--seed", type=int, default=0, help="run seed; input i depends only on (seed, i)")
    parser.add_argument("--only", default=None, help="fuzz only the readers whose name contains this")
    parser.add_argument("--keep-failures", type=Path, default=None, help="folder to save failing inputs in")
    parser.add_argument("--json", type=Path, default=None, help="also write the summary as JSON here")
    parser.add_argument("--start", type=int, default=0, help="index of the first input (to replay one)")
    parser.add_argument("--trace", type=Path, default=None, help="file holding the index of the input being read")
    parser.add_argument(
        "--memory", type=int, default=None, metavar="N",
        help="instead: measure each read's peak memory over the bombs and N fuzz inputs per reader",
    )  # fmt: skip
    args = parser.parse_args(argv)
    if args.memory is not None:
        result = memory_run(args.memory, seed=args.seed)
        text = json.dumps(result, indent=2)
        print(text)
        if args.json is not None:
            args.json.write_text(text + "\n")
        return 0
    import_rss = peak_rss_mb()
    report = run_fuzz(
        args.examples, seed=args.seed, keep_failures=args.keep_failures, only=args.only, start=args.start,
        trace=args.trace,
    )  # fmt: skip
    summary = report.summary() | {
        "peak_rss_mb_after_import": round(import_rss, 1),
        "peak_rss_mb": round(peak_rss_mb(), 1),
        "first_failures": report.failures[:20],
    }
    text = json.dumps(summary, indent=2)
    print(text)
    if args.json is not None:
        args.json.write_text(text + "\n")
    return 1 if report.failures else 0


if __name__ == "__main__":
    sys.exit(main())
