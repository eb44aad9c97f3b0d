"""File formats of the stereo datasets: PFM, KITTI disparity PNG, Middlebury 2014 files, 8-bit images.

Conventions (docs/conventions.md "Data"): disparity maps are ``float32 [H, W]``, **top row first**, ``NaN`` for
unknown ground truth (KITTI's 0 and every ``±inf`` become NaN at load time; :func:`read_pfm` alone returns the
floats as stored); images are ``uint8 [H, W, 3]`` in **RGB** order (OpenCV decodes BGR; we convert). Every
reader raises :class:`acfnet.errors.DataError` naming the file, and nothing else (no ``cv2.error``, ...), after
checking the header before anything is decoded or allocated (:mod:`acfnet.data.image_headers`); every writer
writes atomically. Each format's exact rules (PFM header and byte order, KITTI's ``d = v / 256``, Middlebury's
``calib.txt`` keys): docs/datasets.md, "File formats".
"""

from __future__ import annotations

import math
import os
import re
from pathlib import Path

import cv2
import numpy as np

from acfnet.atomic import atomic_write_bytes as _atomic_write_bytes
from acfnet.data.image_headers import ImageHeader, check_pixel_count, parse_image_header
from acfnet.errors import DataError

__all__ = [
    "KITTI_DISPARITY_SCALE",
    "read_disparity",
    "read_image",
    "read_kitti_disparity",
    "read_middlebury_calib",
    "read_middlebury_disparity",
    "read_middlebury_nocc_mask",
    "read_pfm",
    "write_image",
    "write_kitti_disparity",
    "write_pfm",
]

KITTI_DISPARITY_SCALE = 256.0
"""KITTI stores ``uint16(d · 256)``; 0 marks an unknown pixel."""

_MAX_HEADER_TOKEN = 64
#: A decimal number as PFM scales and calib.txt values are written (not ``inf``, ``nan``, ``0x10``, ``1_0``).
_DECIMAL = r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?"
#: Whitespace, then one header field (read one byte past the limit, to tell a too-long field).
_PFM_FIELD = re.compile(rb"[ \t\r\n]*([^ \t\r\n]{0,%d})" % (_MAX_HEADER_TOKEN + 1))


# --------------------------------------------------------------------------------------------------- helpers
def _read_bytes(path: str | os.PathLike[str], what: str) -> bytes:
    """Read a whole file, turning every OS failure into a DataError that names the file."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise DataError(f"{what} {path} does not exist") from None
    except IsADirectoryError:
        raise DataError(f"{what} {path} is a directory, expected a file") from None
    except OSError as exc:
        raise DataError(f"cannot read {what} {path}: {exc}") from exc
    if not data:
        raise DataError(f"{what} {path} is empty (0 bytes); re-download or regenerate it")
    return data


def _encode_png(array: np.ndarray, path: Path) -> bytes:
    ok, encoded = cv2.imencode(".png", array)
    if not ok:  # pragma: no cover - OpenCV only fails here on unsupported dtypes, which we exclude before
        raise DataError(f"OpenCV could not encode {path} as PNG (array {array.dtype} {array.shape})")
    return encoded.tobytes()


def _decode_image(header: ImageHeader, path: Path, flags: int, what: str) -> np.ndarray:
    """Decode a checked image with OpenCV; every failure (None, ``cv2.error``, wrong size) is a DataError."""
    reason = ""
    try:
        decoded = cv2.imdecode(np.frombuffer(header.data, dtype=np.uint8), flags)
    except cv2.error as exc:
        decoded, reason = None, ", OpenCV: " + " ".join(str(exc).split())[-200:]
    if decoded is None:
        raise DataError(
            f"{what} {path} could not be decoded ({len(header.data)} bytes{reason}): the file is truncated or "
            "corrupt; re-download or regenerate it"
        )
    if decoded.shape[:2] != (header.height, header.width):
        raise DataError(
            f"{what} {path} decoded to {decoded.shape[0]}x{decoded.shape[1]} but its header declares "
            f"{header.height}x{header.width} (H x W); the file is corrupt"
        )
    return decoded


# ------------------------------------------------------------------------------------------------------- PFM
def _pfm_tokens(data: bytes, path: Path) -> tuple[list[bytes], int]:
    """Split the four PFM header tokens off ``data``; return them and the offset of the first data byte."""
    tokens: list[bytes] = []
    pos = 0
    while len(tokens) < 4:
        field = _PFM_FIELD.match(data, pos)
        assert field is not None  # every part of the pattern may match nothing
        token, pos = field.group(1), field.end()
        if not token or pos >= len(data):
            raise DataError(f"PFM file {path} is truncated inside its header (after {len(tokens)} fields)")
        if len(token) > _MAX_HEADER_TOKEN:
            raise DataError(f"PFM file {path} has a corrupt header (field {len(tokens) + 1} is not a number)")
        tokens.append(token)
        if len(tokens) == 1 and token not in (b"PF", b"Pf"):
            raise DataError(f"PFM file {path} does not start with 'PF' or 'Pf' (found {token[:8]!r}); not a PFM file")
    # Exactly one whitespace byte ends the header ("\r\n" from Windows writers counts as one).
    return tokens, pos + (2 if data[pos : pos + 2] == b"\r\n" else 1)


_PFM_SIZE = re.compile(rb"[0-9]{1,12}")
_PFM_SCALE = re.compile(_DECIMAL.encode())


def read_pfm(path: str | os.PathLike[str]) -> np.ndarray:
    """Read a PFM file.

    Returns ``float32 [H, W]`` (``Pf``) or ``float32 [H, W, 3]`` (``PF``, channels in file order, i.e. RGB),
    top row first, native byte order. Values are returned as stored (``inf`` / ``NaN`` untouched).

    Raises:
        DataError: missing, empty, truncated or corrupt file, a width/height that is not a positive decimal
            integer, a scale that is not a finite non-zero decimal number, a data size that does not match the
            header, or more pixels than the limit (:func:`acfnet.data.image_headers.max_image_pixels`).
    """
    path = Path(path)
    data = _read_bytes(path, "PFM file")
    tokens, offset = _pfm_tokens(data, path)
    channels = 3 if tokens[0] == b"PF" else 1
    if not (_PFM_SIZE.fullmatch(tokens[1]) and _PFM_SIZE.fullmatch(tokens[2]) and _PFM_SCALE.fullmatch(tokens[3])):
        raise DataError(
            f"PFM file {path} has a corrupt header: width/height/scale {[t[:16] for t in tokens[1:]]!r} must be "
            "two positive integers and a non-zero decimal number"
        )
    width, height = int(tokens[1]), int(tokens[2])
    scale = float(tokens[3])
    if width <= 0 or height <= 0:
        raise DataError(f"PFM file {path} declares an invalid size {width}x{height}")
    if scale == 0.0 or not math.isfinite(scale):
        raise DataError(
            f"PFM file {path} has scale {tokens[3][:16].decode()!r}; it must be a finite non-zero number "
            "(its sign gives the byte order: -1 little-endian, 1 big-endian)"
        )
    expected = width * height * channels * 4
    available = len(data) - offset
    if available != expected:
        problem = "is truncated" if available < expected else "has trailing bytes / the wrong size"
        raise DataError(
            f"PFM file {path} {problem}: {available} data bytes, header says {width}x{height}x{channels} "
            f"float32 = {expected} bytes"
        )
    check_pixel_count(width, height, path, "PFM file")
    dtype = np.dtype("<f4") if scale < 0 else np.dtype(">f4")
    array = np.frombuffer(data, dtype=dtype, count=width * height * channels, offset=offset)
    shape = (height, width, channels) if channels == 3 else (height, width)
    # Rows are stored bottom to top.
    return np.array(array.reshape(shape)[::-1], dtype=np.float32, order="C")  # a writable, native copy


def write_pfm(
    path: str | os.PathLike[str],
    array: np.ndarray,
    *,
    little_endian: bool = True,
    size_on_two_lines: bool = False,
) -> None:
    """Write ``float [H, W]`` (``Pf``) or ``float [H, W, 3]`` (``PF``, RGB) as PFM, atomically.

    ``NaN`` and ``inf`` are stored as they are. ``little_endian`` selects the byte order (scale -1 / +1);
    ``size_on_two_lines`` writes width and height on separate lines (accepted by :func:`read_pfm`).
    """
    path = Path(path)
    array = np.asarray(array)
    if array.ndim == 3 and array.shape[2] == 1:
        array = array[..., 0]
    if not (array.ndim == 2 or (array.ndim == 3 and array.shape[2] == 3)):
        raise DataError(f"cannot write {path}: PFM holds [H, W] or [H, W, 3] arrays, got shape {array.shape}")
    if not np.issubdtype(array.dtype, np.floating) and not np.issubdtype(array.dtype, np.integer):
        raise DataError(f"cannot write {path}: PFM holds numbers, got dtype {array.dtype}")
    height, width = array.shape[:2]
    separator = "\n" if size_on_two_lines else " "
    header = f"{'Pf' if array.ndim == 2 else 'PF'}\n{width}{separator}{height}\n{-1 if little_endian else 1}\n"
    body = np.ascontiguousarray(array[::-1], dtype="<f4" if little_endian else ">f4").tobytes()
    _atomic_write_bytes(path, header.encode() + body)


# ------------------------------------------------------------------------------------------------ KITTI PNG
def read_kitti_disparity(path: str | os.PathLike[str]) -> np.ndarray:
    """Read a KITTI disparity PNG (uint16, ``d = v/256``) as ``float32 [H, W]`` with NaN where ``v == 0``."""
    path = Path(path)
    what = "KITTI disparity PNG"
    header = parse_image_header(_read_bytes(path, what), path, what)
    if header.format != "png" or header.png_colour_type != 0 or header.bit_depth != 16:
        raise DataError(
            f"{what} {path} must be a single-channel 16-bit PNG; found a {header.bit_depth}-bit "
            f"{header.format.upper()} with {header.channels} channel(s) (is this an image instead of a disparity map?)"
        )
    raw = _decode_image(header, path, cv2.IMREAD_UNCHANGED, what)  # 16-bit grey decodes to uint16 [H, W]
    # v / 256 is exact in float32; converting in place keeps the peak memory at 6 bytes per pixel.
    disp = raw.astype(np.float32)
    del raw
    disp[disp == 0] = np.nan
    disp *= np.float32(1.0 / KITTI_DISPARITY_SCALE)
    return disp


def write_kitti_disparity(path: str | os.PathLike[str], disp: np.ndarray) -> None:
    """Write ``float [H, W]`` disparity as a KITTI uint16 PNG, atomically.

    Non-finite pixels (NaN, inf) are unknown and stored as 0; valid pixels as ``max(round(d·256), 1)``.

    Raises:
        DataError: wrong shape, or a finite disparity outside ``[0, 65535/256]`` (not representable).
    """
    path = Path(path)
    disp = np.asarray(disp, dtype=np.float64)
    if disp.ndim != 2:
        raise DataError(f"cannot write {path}: a KITTI disparity map is [H, W], got shape {disp.shape}")
    known = np.isfinite(disp)
    limit = 65535.0 / KITTI_DISPARITY_SCALE
    bad = known & ((disp < 0) | (disp > limit))
    if bad.any():
        raise DataError(
            f"cannot write {path}: {int(bad.sum())} disparities lie outside [0, {limit:.3f}] "
            f"(range {disp[bad].min():.3f}..{disp[bad].max():.3f}); KITTI PNGs cannot store them"
        )
    raw = np.zeros(disp.shape, dtype=np.uint16)
    raw[known] = np.maximum(np.rint(disp[known] * KITTI_DISPARITY_SCALE), 1).astype(np.uint16)
    _atomic_write_bytes(path, _encode_png(raw, path))


# --------------------------------------------------------------------------------------------------- images
def read_image(path: str | os.PathLike[str]) -> np.ndarray:
    """Read an 8-bit image (PNG, JPEG, WebP, …) as ``uint8 [H, W, 3]`` RGB (grey is replicated, alpha dropped).

    The pixels are returned as stored: an EXIF orientation is ignored, since the disparity maps (PFM, KITTI PNG)
    that pair with the image are stored unturned; OpenCV would otherwise turn the image and swap W and H.
    """
    path = Path(path)
    header = parse_image_header(_read_bytes(path, "image"), path, "image")
    flags = cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION  # always uint8 [H, W, 3], as stored
    bgr = _decode_image(header, path, flags, "image")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB, dst=bgr)  # in place: no second copy of a large image


def write_image(path: str | os.PathLike[str], rgb: np.ndarray) -> None:
    """Write ``uint8 [H, W, 3]`` RGB (or ``[H, W]`` grey) as PNG, atomically (the name must end in .png)."""
    path = Path(path)
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or not (rgb.ndim == 2 or (rgb.ndim == 3 and rgb.shape[2] == 3)):
        raise DataError(f"cannot write {path}: expected uint8 [H, W, 3] RGB, got {rgb.dtype} {rgb.shape}")
    if path.suffix.lower() != ".png":
        raise DataError(f"cannot write {path}: write_image writes PNG files; use a .png name")
    array = rgb if rgb.ndim == 2 else np.ascontiguousarray(rgb[..., ::-1])
    _atomic_write_bytes(path, _encode_png(array, path))


# ------------------------------------------------------------------------------------------------ Middlebury
def _read_pfm_disparity(path: str | os.PathLike[str], what: str) -> np.ndarray:
    """A 1-channel PFM as ``float32 [H, W]`` with ``±inf`` (unknown) turned into NaN."""
    disp = read_pfm(path)
    if disp.ndim != 2:
        raise DataError(f"{what} {path} must be a 1-channel PFM ('Pf'), found 3 channels ('PF')")
    disp[np.isinf(disp)] = np.nan
    return disp


def read_middlebury_disparity(path: str | os.PathLike[str]) -> np.ndarray:
    """Read a Middlebury 2014 ``disp0GT.pfm`` as ``float32 [H, W]``; ``inf`` (unknown) becomes NaN."""
    return _read_pfm_disparity(path, "Middlebury disparity")


def read_middlebury_nocc_mask(path: str | os.PathLike[str]) -> np.ndarray:
    """Read ``mask0nocc.png`` as ``bool [H, W]``: True where the pixel is not occluded (value 255).

    128 marks occluded pixels and 0 pixels without ground truth; both are False.
    """
    path = Path(path)
    what = "Middlebury mask"
    header = parse_image_header(_read_bytes(path, what), path, what)
    if header.bit_depth > 8:
        raise DataError(f"{what} {path} must be 8-bit (0/128/255), found a {header.bit_depth}-bit {header.format}")
    mask = _decode_image(header, path, cv2.IMREAD_UNCHANGED, what)  # ≤ 8 bits decode to uint8
    if mask.ndim == 3:
        if not (mask[..., :3] == mask[..., :1]).all():
            raise DataError(f"Middlebury mask {path} must be grey (0/128/255), found a colour image")
        mask = mask[..., 0]
    return mask == 255


_CALIB_LINE = re.compile(r"^\s*([A-Za-z0-9_]+)\s*=\s*(.*?)\s*$")
_CALIB_NUMBER = re.compile(_DECIMAL)
_CALIB_MATRICES = ("cam0", "cam1")
#: Integer fields and their smallest valid value (``isint`` is 0 or 1).
_CALIB_INTS = {"width": 1, "height": 1, "ndisp": 1, "isint": 0, "vmin": 0, "vmax": 0}
_CALIB_INT_MAX = 2**31 - 1
_CALIB_EXAMPLE = {
    "cam0": "cam0=[1758.23 0 953.34; 0 1758.23 552.29; 0 0 1]",
    "cam1": "cam1=[1758.23 0 953.34; 0 1758.23 552.29; 0 0 1]",
    "doffs": "doffs=0",
    "baseline": "baseline=97.99",
    "width": "width=1920",
    "height": "height=1080",
    "ndisp": "ndisp=290",
    "isint": "isint=0",
    "vmin": "vmin=75",
    "vmax": "vmax=262",
    "dyavg": "dyavg=0",
    "dymax": "dymax=0",
}
#: Every key of a Middlebury 2014 / 2021 ``calib.txt``, in file order.
_CALIB_KEYS = tuple(_CALIB_EXAMPLE)


def _calib_number(text: str) -> float | None:
    """A finite decimal number, or None (``inf``, ``nan``, ``1e400``, ``0x10``, ``1_0`` are not)."""
    if not _CALIB_NUMBER.fullmatch(text):
        return None
    value = float(text)
    return value if math.isfinite(value) else None


def _parse_calib_value(key: str, text: str) -> tuple[float | int | np.ndarray | None, str]:
    """Parse one ``calib.txt`` value: ``(value, "")``, or ``(None, what it must be)``."""
    if key in _CALIB_MATRICES:
        rows = text[1:-1].split(";", 3) if text.startswith("[") and text.endswith("]") else []
        numbers = [[_calib_number(v) for v in row.split()] for row in rows] if len(rows) == 3 else []
        if len(numbers) != 3 or any(len(row) != 3 or None in row for row in numbers):
            return None, "a 3x3 matrix of finite numbers, rows separated by ';' inside brackets"
        return np.array(numbers, dtype=np.float64), ""
    value = _calib_number(text)
    if key in _CALIB_INTS:
        low, high = _CALIB_INTS[key], 1 if key == "isint" else _CALIB_INT_MAX
        if value is None or value != int(value) or not low <= value <= high:
            return None, "0 or 1" if key == "isint" else f"an integer ≥ {low}"
        return int(value), ""
    if value is None:
        return None, "a finite decimal number"
    if key == "baseline" and value <= 0:
        return None, "a positive number (the camera baseline in mm)"
    return value, ""


def read_middlebury_calib(path: str | os.PathLike[str]) -> dict[str, float | int | np.ndarray]:
    """Parse a Middlebury 2014 ``calib.txt``.

    Returns a dict with ``cam0``/``cam1`` as ``float64 [3, 3]`` matrices (``[f 0 cx; 0 f cy; 0 0 1]``),
    ``width``, ``height``, ``ndisp`` (≥ 1), ``isint`` (0 or 1), ``vmin``, ``vmax`` (≥ 0, ``vmin ≤ vmax``) as
    ints, and ``doffs``, ``baseline`` (> 0), ``dyavg``, ``dymax`` as finite floats — each where present;
    ``ndisp`` is required. Integer fields may be written ``290`` or ``290.0``.

    Raises:
        DataError: naming the file, the line and the field, with an example of a valid line, for a line that
            is not ``key=value``, an unknown or repeated key, a value that is not finite or out of range
            (``ndisp=inf``, ``ndisp=0``, ``vmax=1e400``), a camera matrix that is not 3x3, or no ``ndisp``.
    """
    path = Path(path)
    text = _read_bytes(path, "Middlebury calib.txt").decode("utf-8", errors="replace").removeprefix("\ufeff")
    calib: dict[str, float | int | np.ndarray] = {}
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        where = f"Middlebury calib {path}, line {number}"
        match = _CALIB_LINE.match(line)
        if match is None:
            raise DataError(f"{where}: expected 'key=value', found {line[:80]!r}")
        key, value_text = match.group(1), match.group(2)
        if key not in _CALIB_KEYS:
            raise DataError(
                f"{where}: unknown key {key!r}; a Middlebury calib.txt holds {', '.join(_CALIB_KEYS)} — fix or "
                "remove the line"
            )
        if key in calib:
            raise DataError(f"{where}: {key} is given twice; keep one line")
        value, expected = _parse_calib_value(key, value_text)
        if value is None:
            raise DataError(
                f"{where}: {key}={value_text[:80]!r} is invalid; {key} must be {expected}, e.g. {_CALIB_EXAMPLE[key]}"
            )
        calib[key] = value
    if "ndisp" not in calib:
        raise DataError(
            f"Middlebury calib {path} has no 'ndisp=' line (the disparity search range); add one, e.g. ndisp=290"
        )
    if "vmin" in calib and "vmax" in calib and calib["vmin"] > calib["vmax"]:  # type: ignore[operator]
        raise DataError(
            f"Middlebury calib {path}: vmin={calib['vmin']} exceeds vmax={calib['vmax']}; vmin and vmax bound the "
            "disparities from below and above"
        )
    return calib


# ---------------------------------------------------------------------------------------------- dispatching
def read_disparity(path: str | os.PathLike[str]) -> np.ndarray:
    """Read a disparity map by extension: ``.pfm`` (Scene Flow / Middlebury, inf → NaN) or ``.png`` (KITTI)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".pfm":
        return _read_pfm_disparity(path, "disparity")
    if suffix == ".png":
        return read_kitti_disparity(path)
    raise DataError(f"disparity {path}: unknown format '{suffix}', expected .pfm or .png (KITTI uint16)")
