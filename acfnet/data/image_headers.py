"""Cheap checks of an image file's header, run before OpenCV decodes it.

OpenCV sizes its output from the header alone: a tiny PNG that claims 32768x32768 pixels makes it allocate
gigabytes before it finds the pixel data missing, and a header above its own limit raises a raw ``cv2.error``.
So every image reader in :mod:`acfnet.data.io` first parses the header in Python, from the bytes already read,
and refuses an image of more than :func:`max_image_pixels` pixels or one whose file cannot hold the pixels it
declares (the bound per format: docs/datasets.md, "Bad files"). Animated PNG chunks are dropped before
decoding; animated WebP and any other format are refused.
"""

from __future__ import annotations

import os
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

from acfnet.errors import ConfigError, DataError

__all__ = [
    "DEFAULT_MAX_IMAGE_PIXELS",
    "MAX_IMAGE_PIXELS_ENV",
    "PNG_SIGNATURE",
    "ImageHeader",
    "check_pixel_count",
    "max_image_pixels",
    "parse_image_header",
]

DEFAULT_MAX_IMAGE_PIXELS = 1 << 25
"""Default upper bound on ``W · H`` of any image or PFM read (33,554,432 pixels)."""
MAX_IMAGE_PIXELS_ENV = "ACFNET_MAX_IMAGE_PIXELS"
"""Environment variable that overrides :data:`DEFAULT_MAX_IMAGE_PIXELS` (a positive integer)."""

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_JPEG_SOI = b"\xff\xd8\xff"
_DEFLATE_MAX_RATIO = 1032  # two bits (a 1-bit length code, a 1-bit distance code) per 258-byte match
_PNG_SAMPLES = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}  # colour type -> samples per pixel
_PNG_DEPTHS = {0: (1, 2, 4, 8, 16), 2: (8, 16), 3: (1, 2, 4, 8), 4: (8, 16), 6: (8, 16)}
_APNG_CHUNKS = (b"acTL", b"fcTL", b"fdAT")
_ADAM7 = ((0, 0, 8, 8), (4, 0, 8, 8), (0, 4, 4, 8), (2, 0, 4, 4), (0, 2, 2, 4), (1, 0, 2, 2), (0, 1, 1, 2))
_JPEG_HUFFMAN_SOF = {0xC0: "baseline", 0xC1: "extended sequential", 0xC2: "progressive"}
_JPEG_OTHER_SOF = {0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
_PNG_MAX_DIMENSION = 2**31 - 1


@dataclass(frozen=True)
class ImageHeader:
    """What a file's header declares.

    Attributes:
        format: ``"png"``, ``"jpeg"`` or ``"webp"``.
        width, height: the declared size in pixels.
        channels: samples per pixel stored in the file (PNG palette images count 3; JPEG: components).
        bit_depth: bits per sample (PNG 1…16, JPEG 8 or 12, WebP 8).
        png_colour_type: the PNG colour type (0 grey, 2 RGB, 3 palette, 4 grey+alpha, 6 RGBA); -1 otherwise.
        data: the bytes to hand to the decoder (a PNG without its animation chunks; else the file).
    """

    format: str
    width: int
    height: int
    channels: int
    bit_depth: int
    png_colour_type: int
    data: bytes


def max_image_pixels() -> int:
    """The pixel limit in force: ``$ACFNET_MAX_IMAGE_PIXELS`` if set, else :data:`DEFAULT_MAX_IMAGE_PIXELS`.

    Raises:
        ConfigError: the variable is set but is not a positive integer.
    """
    text = os.environ.get(MAX_IMAGE_PIXELS_ENV, "").strip()
    if not text:
        return DEFAULT_MAX_IMAGE_PIXELS
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value <= 0:
        raise ConfigError(
            MAX_IMAGE_PIXELS_ENV,
            f"must be a positive integer number of pixels, got {text!r}; unset it to use the default "
            f"{DEFAULT_MAX_IMAGE_PIXELS}",
            source="environment",
        )
    return value


def check_pixel_count(width: int, height: int, path: Path, what: str) -> None:
    """Refuse a declared ``width x height`` above :func:`max_image_pixels` (before anything is allocated)."""
    limit = max_image_pixels()
    pixels = width * height
    if pixels > limit:
        raise DataError(
            f"{what} {path} declares {width}x{height} = {pixels:,} pixels, above the limit of {limit:,}: the "
            f"header is corrupt, or the image is larger than acfnet reads by default (to read it, set "
            f"{MAX_IMAGE_PIXELS_ENV}={pixels}, at about 6 bytes of memory per pixel)"
        )


def parse_image_header(data: bytes, path: Path, what: str) -> ImageHeader:
    """Parse and check the header of a PNG, JPEG or WebP file held in ``data``.

    Raises:
        DataError: naming ``path``, when the format is not one of the three, the header is truncated or
            corrupt, the declared size is zero or above the pixel limit, or the data cannot hold the image.
    """
    if data.startswith(PNG_SIGNATURE):
        return _png_header(data, path, what)
    if path.suffix.lower() == ".png":
        raise DataError(f"{what} {path} is not a PNG file (bad signature {data[:8]!r}); the file is corrupt")
    if data.startswith(_JPEG_SOI):
        return _jpeg_header(data, path, what)
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return _webp_header(data, path, what)
    raise DataError(
        f"{what} {path} is not a PNG, JPEG or WebP file (it starts with {data[:8]!r}): it is corrupt or in "
        "another format; convert it to PNG"
    )


# ------------------------------------------------------------------------------------------------------- PNG
def _ceil_div(numerator: int, denominator: int) -> int:
    return -(-numerator // denominator)


def _png_raw_size(width: int, height: int, bits_per_pixel: int, interlaced: bool) -> int:
    """Bytes of the decompressed PNG stream: one filter byte plus the packed samples per row (per pass)."""
    total = 0
    for x0, y0, dx, dy in _ADAM7 if interlaced else ((0, 0, 1, 1),):
        pass_width, pass_height = _ceil_div(max(width - x0, 0), dx), _ceil_div(max(height - y0, 0), dy)
        if pass_width and pass_height:  # an empty pass has no rows, so no filter bytes
            total += pass_height * (1 + (pass_width * bits_per_pixel + 7) // 8)
    return total


def _png_header(data: bytes, path: Path, what: str) -> ImageHeader:
    size = len(data)
    if size < 8 + 25:
        raise DataError(f"{what} {path} is truncated inside its PNG header ({size} bytes)")
    length, kind = struct.unpack_from(">I4s", data, 8)
    if kind != b"IHDR" or length != 13:
        raise DataError(
            f"{what} {path} is corrupt: a PNG starts with a 13-byte IHDR chunk, found {kind!r} of {length} bytes"
        )
    (crc,) = struct.unpack_from(">I", data, 29)
    if zlib.crc32(data[12:29]) != crc:
        raise DataError(f"{what} {path} is corrupt: the checksum of its PNG header (IHDR) does not match")
    width, height, depth, colour, compression, filtering, interlace = struct.unpack_from(">IIBBBBB", data, 16)
    if not (0 < width <= _PNG_MAX_DIMENSION and 0 < height <= _PNG_MAX_DIMENSION):
        raise DataError(f"{what} {path} is corrupt: its PNG header declares an invalid size {width}x{height}")
    if colour not in _PNG_DEPTHS or depth not in _PNG_DEPTHS[colour]:
        raise DataError(f"{what} {path} is corrupt: PNG colour type {colour} with bit depth {depth} does not exist")
    if compression != 0 or filtering != 0 or interlace not in (0, 1):
        raise DataError(
            f"{what} {path} is corrupt: PNG compression/filter/interlace methods {compression}/{filtering}/"
            f"{interlace} (only 0/0/0 or 0/0/1 exist)"
        )
    check_pixel_count(width, height, path, what)

    position, compressed, animated = 33, 0, False
    kept: list[bytes] = [data[:33]]
    while True:
        if position + 12 > size:
            raise DataError(
                f"{what} {path} is truncated: it ends at byte {size} before its IEND chunk; re-download or "
                "regenerate it"
            )
        length, kind = struct.unpack_from(">I4s", data, position)
        end = position + 12 + length
        if length > _PNG_MAX_DIMENSION or end > size:
            raise DataError(
                f"{what} {path} is truncated or corrupt: its {kind!r} chunk at byte {position} claims {length} "
                f"bytes, but only {max(size - position - 12, 0)} follow; re-download or regenerate it"
            )
        if kind == b"IDAT":
            compressed += length
        if kind in _APNG_CHUNKS:
            animated = True
        else:
            kept.append(data[position:end])
        position = end
        if kind == b"IEND":
            break

    if compressed == 0:
        raise DataError(f"{what} {path} is truncated or corrupt: the PNG has no pixel data (IDAT chunk)")
    channels = _PNG_SAMPLES[colour]
    needed = _png_raw_size(width, height, channels * depth, interlace == 1)
    if needed > _DEFLATE_MAX_RATIO * (compressed + 1):
        raise DataError(
            f"{what} {path} is truncated or corrupt: its header declares {width}x{height} pixels "
            f"({needed:,} bytes decompressed), but it holds only {compressed:,} bytes of compressed pixel data "
            f"(IDAT), which can decompress to at most {_DEFLATE_MAX_RATIO * (compressed + 1):,} bytes; "
            "re-download or regenerate it"
        )
    return ImageHeader(
        format="png",
        width=width,
        height=height,
        channels=3 if colour == 3 else channels,
        bit_depth=depth,
        png_colour_type=colour,
        data=b"".join(kept) if animated else data,
    )


# ------------------------------------------------------------------------------------------------------ JPEG
def _jpeg_header(data: bytes, path: Path, what: str) -> ImageHeader:
    size = len(data)
    position = 2
    while True:
        if position < size and data[position] != 0xFF:
            raise DataError(f"{what} {path} is corrupt: expected a JPEG marker at byte {position}")
        while position < size and data[position] == 0xFF:  # the marker's 0xFF and any fill bytes
            position += 1
        if position >= size:
            raise DataError(f"{what} {path} is truncated: the JPEG ends before its frame header (SOF)")
        marker = data[position]
        position += 1
        if marker == 0x01 or 0xD0 <= marker <= 0xD8:  # stand-alone markers (TEM, RSTn, SOI)
            continue
        if marker in (0xD9, 0xDA):
            raise DataError(f"{what} {path} is corrupt: the JPEG has no frame header (SOF) before its image data")
        if position + 2 > size:
            raise DataError(f"{what} {path} is truncated inside a JPEG marker segment at byte {position}")
        (length,) = struct.unpack_from(">H", data, position)
        if length < 2 or position + length > size:
            raise DataError(
                f"{what} {path} is truncated or corrupt: a JPEG segment at byte {position} claims {length} bytes "
                f"but {size - position} remain"
            )
        if marker in _JPEG_OTHER_SOF:
            raise DataError(
                f"{what} {path} uses an unsupported JPEG coding (SOF{marker - 0xC0}: lossless, hierarchical or "
                "arithmetic-coded); re-save it as a baseline JPEG or as PNG"
            )
        if marker in _JPEG_HUFFMAN_SOF:
            return _jpeg_frame(data, position, length, path, what)
        position += length


def _jpeg_frame(data: bytes, position: int, length: int, path: Path, what: str) -> ImageHeader:
    if length < 8:
        raise DataError(f"{what} {path} is corrupt: its JPEG frame header is {length} bytes long")
    precision, height, width, components = struct.unpack_from(">BHHB", data, position + 2)
    if height == 0 or width == 0:
        raise DataError(f"{what} {path} is corrupt or unsupported: its JPEG frame header declares {width}x{height}")
    if precision not in (8, 12) or components not in (1, 3, 4) or length != 8 + 3 * components:
        raise DataError(
            f"{what} {path} is corrupt: JPEG frame header with precision {precision}, {components} components, "
            f"{length} bytes"
        )
    factors = [divmod(data[position + 9 + 3 * index], 16) for index in range(components)]  # a byte (h << 4) | v
    for index, (h, v) in enumerate(factors):
        if not (1 <= h <= 4 and 1 <= v <= 4):
            raise DataError(f"{what} {path} is corrupt: JPEG component {index} has sampling factors {16 * h + v:#04x}")
    check_pixel_count(width, height, path, what)
    h_max, v_max = map(max, zip(*factors))
    # Each component is ceil(W·h/h_max) x ceil(H·v/v_max) samples, coded in 8x8 blocks.
    blocks = sum(
        _ceil_div(_ceil_div(width * h, h_max), 8) * _ceil_div(_ceil_div(height * v, v_max), 8) for h, v in factors
    )
    if blocks > 8 * len(data):
        raise DataError(
            f"{what} {path} is truncated or corrupt: its JPEG header declares {width}x{height} pixels "
            f"({blocks:,} 8x8 blocks), but {len(data):,} bytes can code at most {8 * len(data):,} blocks; "
            "re-download or regenerate it"
        )
    return ImageHeader("jpeg", width, height, components, precision, -1, data)


# ------------------------------------------------------------------------------------------------------ WebP
def _webp_header(data: bytes, path: Path, what: str) -> ImageHeader:
    size = len(data)
    if size < 30:
        raise DataError(f"{what} {path} is truncated inside its WebP header ({size} bytes)")
    (riff_size,) = struct.unpack_from("<I", data, 4)
    if riff_size + 8 > size:
        raise DataError(
            f"{what} {path} is truncated: its RIFF header says {riff_size + 8} bytes, the file has {size}; "
            "re-download or regenerate it"
        )
    kind = data[12:16]
    if kind == b"VP8 ":
        if data[23:26] != b"\x9d\x01\x2a":
            raise DataError(f"{what} {path} is corrupt: its lossy WebP (VP8) frame has no start code")
        width, height = (value & 0x3FFF for value in struct.unpack_from("<HH", data, 26))  # 2 scale bits above
        channels = 3
    elif kind == b"VP8L":
        if data[20] != 0x2F:
            raise DataError(f"{what} {path} is corrupt: its lossless WebP (VP8L) stream has a bad signature")
        (bits,) = struct.unpack_from("<I", data, 21)
        width, height = (bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1
        channels = 4 if (bits >> 28) & 1 else 3
    elif kind == b"VP8X":
        flags = data[20]
        if flags & 0x02:
            raise DataError(f"{what} {path} is an animated WebP; stereo images must be still images (save one as PNG)")
        width = 1 + int.from_bytes(data[24:27], "little")
        height = 1 + int.from_bytes(data[27:30], "little")
        channels = 4 if flags & 0x10 else 3
    else:
        raise DataError(f"{what} {path} is corrupt: unknown WebP chunk {kind!r} (expected VP8, VP8L or VP8X)")
    if width == 0 or height == 0:
        raise DataError(f"{what} {path} is corrupt: its WebP header declares {width}x{height}")
    check_pixel_count(width, height, path, what)
    return ImageHeader("webp", width, height, channels, 8, -1, data)
