"""File formats of the stereo datasets: PFM, KITTI disparity PNG, Middlebury 2014 files, 8-bit images.

Conventions (SPEC "Data"):

* Disparity maps are returned as ``float32 [H, W]`` with the **top row first** and ``NaN`` for unknown
  ground truth (KITTI's 0 and Middlebury's ``inf`` become NaN here, at load time).
* Images are returned as ``uint8 [H, W, 3]`` in **RGB** order (OpenCV decodes BGR; we convert).
* Every reader raises :class:`acfnet.errors.DataError` naming the file when it is missing, empty, truncated,
  corrupt or of the wrong kind; every writer writes atomically (a temporary file in the same folder, then
  ``os.replace``), so a crash never leaves a half-written file behind.

Formats:

* **PFM** (Portable Float Map): header ``PF`` (3 channels) or ``Pf`` (1 channel), then width and height
  (on one line or on two), then a scale whose sign gives the byte order (negative = little-endian), each
  token followed by whitespace; then ``W·H·C`` 32-bit floats, rows stored **bottom to top**.
* **KITTI disparity PNG**: single-channel uint16, ``d = v / 256``, ``v = 0`` means unknown. The writer stores
  ``max(round(d·256), 1)`` for valid pixels (the devkit truncates; rounding halves the quantisation error to
  ≤ 1/512 px, except that valid disparities below 1/512 px are stored as 1/256 so they stay "known").
* **Middlebury 2014** (MiddEval3): ``disp0GT.pfm`` (``inf`` = unknown), ``mask0nocc.png`` (255 = not
  occluded, 128 = occluded, 0 = no ground truth) and ``calib.txt`` (``key=value`` lines, ``ndisp`` among them).
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import cv2
import numpy as np

from acfnet.atomic import atomic_write_bytes as _atomic_write_bytes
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

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_WHITESPACE = b" \t\r\n"
_MAX_HEADER_TOKEN = 64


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


def _decode_png_or_image(data: bytes, path: Path, flags: int, what: str) -> np.ndarray:
    """Decode with OpenCV; a None result (corrupt / truncated / not an image) becomes a DataError."""
    if path.suffix.lower() == ".png" and not data.startswith(_PNG_SIGNATURE):
        raise DataError(f"{what} {path} is not a PNG file (bad signature {data[:8]!r}); the file is corrupt")
    decoded = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags)
    if decoded is None:
        raise DataError(
            f"{what} {path} could not be decoded ({len(data)} bytes): the file is truncated or corrupt; "
            "re-download or regenerate it"
        )
    return decoded


# ------------------------------------------------------------------------------------------------------- PFM
def _pfm_tokens(data: bytes, path: Path) -> tuple[list[bytes], int]:
    """Split the four PFM header tokens off ``data``; return them and the offset of the first data byte."""
    tokens: list[bytes] = []
    pos = 0
    size = len(data)
    while len(tokens) < 4:
        while pos < size and data[pos] in _WHITESPACE:
            pos += 1
        start = pos
        while pos < size and data[pos] not in _WHITESPACE and pos - start <= _MAX_HEADER_TOKEN:
            pos += 1
        token = data[start:pos]
        if not token or pos >= size:
            raise DataError(f"PFM file {path} is truncated inside its header (after {len(tokens)} fields)")
        if pos - start > _MAX_HEADER_TOKEN:
            raise DataError(f"PFM file {path} has a corrupt header (field {len(tokens) + 1} is not a number)")
        tokens.append(token)
        if len(tokens) == 1 and token not in (b"PF", b"Pf"):
            raise DataError(f"PFM file {path} does not start with 'PF' or 'Pf' (found {token[:8]!r}); not a PFM file")
    # Exactly one whitespace byte ends the header ("\r\n" from Windows writers counts as one).
    if data[pos : pos + 2] == b"\r\n":
        return tokens, pos + 2
    return tokens, pos + 1


def read_pfm(path: str | os.PathLike[str]) -> np.ndarray:
    """Read a PFM file.

    Returns ``float32 [H, W]`` (``Pf``) or ``float32 [H, W, 3]`` (``PF``, channels in file order, i.e. RGB),
    top row first, native byte order. Values are returned as stored (``inf`` / ``NaN`` untouched).

    Raises:
        DataError: missing, empty, truncated or corrupt file, or a data size that does not match the header.
    """
    path = Path(path)
    data = _read_bytes(path, "PFM file")
    tokens, offset = _pfm_tokens(data, path)
    channels = 3 if tokens[0] == b"PF" else 1
    try:
        width, height = int(tokens[1]), int(tokens[2])
        scale = float(tokens[3])
    except ValueError:
        raise DataError(
            f"PFM file {path} has a corrupt header: width/height/scale {[t[:16] for t in tokens[1:]]!r}"
        ) from None
    if width <= 0 or height <= 0:
        raise DataError(f"PFM file {path} declares an invalid size {width}x{height}")
    if scale == 0.0 or not np.isfinite(scale):
        raise DataError(f"PFM file {path} has scale {scale}; it must be a non-zero number (sign = byte order)")
    expected = width * height * channels * 4
    available = len(data) - offset
    if available != expected:
        problem = "is truncated" if available < expected else "has trailing bytes / the wrong size"
        raise DataError(
            f"PFM file {path} {problem}: {available} data bytes, header says {width}x{height}x{channels} "
            f"float32 = {expected} bytes"
        )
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
    if array.ndim == 2:
        magic = b"Pf"
    elif array.ndim == 3 and array.shape[2] == 3:
        magic = b"PF"
    elif array.ndim == 3 and array.shape[2] == 1:
        magic, array = b"Pf", array[..., 0]
    else:
        raise DataError(f"cannot write {path}: PFM holds [H, W] or [H, W, 3] arrays, got shape {array.shape}")
    if not np.issubdtype(array.dtype, np.floating) and not np.issubdtype(array.dtype, np.integer):
        raise DataError(f"cannot write {path}: PFM holds numbers, got dtype {array.dtype}")
    height, width = array.shape[:2]
    separator = b"\n" if size_on_two_lines else b" "
    header = magic + b"\n" + str(width).encode() + separator + str(height).encode() + b"\n"
    header += b"-1\n" if little_endian else b"1\n"
    body = np.ascontiguousarray(array[::-1], dtype="<f4" if little_endian else ">f4").tobytes()
    _atomic_write_bytes(path, header + body)


# ------------------------------------------------------------------------------------------------ KITTI PNG
def read_kitti_disparity(path: str | os.PathLike[str]) -> np.ndarray:
    """Read a KITTI disparity PNG (uint16, ``d = v/256``) as ``float32 [H, W]`` with NaN where ``v == 0``."""
    path = Path(path)
    data = _read_bytes(path, "KITTI disparity PNG")
    raw = _decode_png_or_image(data, path, cv2.IMREAD_UNCHANGED, "KITTI disparity PNG")
    if raw.ndim != 2 or raw.dtype != np.uint16:
        channels = 1 if raw.ndim == 2 else raw.shape[2]
        raise DataError(
            f"KITTI disparity PNG {path} must be single-channel 16-bit; found {raw.dtype} with {channels} "
            "channel(s) (is this an image instead of a disparity map?)"
        )
    disp = raw.astype(np.float32) / np.float32(KITTI_DISPARITY_SCALE)
    disp[raw == 0] = np.nan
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
    """Read an 8-bit image (PNG, JPEG, WebP, …) as ``uint8 [H, W, 3]`` RGB (grey is replicated, alpha dropped)."""
    path = Path(path)
    data = _read_bytes(path, "image")
    bgr = _decode_png_or_image(data, path, cv2.IMREAD_COLOR, "image")
    return np.ascontiguousarray(bgr[..., ::-1])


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
def read_middlebury_disparity(path: str | os.PathLike[str]) -> np.ndarray:
    """Read a Middlebury 2014 ``disp0GT.pfm`` as ``float32 [H, W]``; ``inf`` (unknown) becomes NaN."""
    disp = read_pfm(path)
    if disp.ndim != 2:
        raise DataError(f"Middlebury disparity {path} must be a 1-channel PFM ('Pf'), found 3 channels")
    disp[~np.isfinite(disp)] = np.nan
    return disp


def read_middlebury_nocc_mask(path: str | os.PathLike[str]) -> np.ndarray:
    """Read ``mask0nocc.png`` as ``bool [H, W]``: True where the pixel is not occluded (value 255).

    128 marks occluded pixels and 0 pixels without ground truth; both are False.
    """
    path = Path(path)
    data = _read_bytes(path, "Middlebury mask")
    mask = _decode_png_or_image(data, path, cv2.IMREAD_UNCHANGED, "Middlebury mask")
    if mask.ndim == 3:
        if not (mask[..., :3] == mask[..., :1]).all():
            raise DataError(f"Middlebury mask {path} must be grey (0/128/255), found a colour image")
        mask = mask[..., 0]
    if mask.dtype != np.uint8:
        raise DataError(f"Middlebury mask {path} must be 8-bit, found {mask.dtype}")
    return mask == 255


_CALIB_LINE = re.compile(r"^\s*([A-Za-z0-9_]+)\s*=\s*(.*?)\s*$")
_CALIB_INTS = {"width", "height", "ndisp", "isint", "vmin", "vmax"}


def _parse_matrix(text: str) -> np.ndarray:
    rows = [row.split() for row in text.strip().strip("[]").split(";")]
    return np.array([[float(v) for v in row] for row in rows], dtype=np.float64)


def read_middlebury_calib(path: str | os.PathLike[str]) -> dict[str, float | int | np.ndarray]:
    """Parse a Middlebury 2014 ``calib.txt``.

    Returns a dict with ``cam0``/``cam1`` as ``float64 [3, 3]`` matrices, ``ndisp``, ``width``, ``height``,
    ``isint``, ``vmin``, ``vmax`` as ints (where present) and every other key (``doffs``, ``baseline``,
    ``dyavg``, ``dymax``, …) as a float. ``ndisp`` is required.
    """
    path = Path(path)
    text = _read_bytes(path, "Middlebury calib.txt").decode("utf-8", errors="replace")
    calib: dict[str, float | int | np.ndarray] = {}
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        match = _CALIB_LINE.match(line)
        if match is None:
            raise DataError(f"Middlebury calib {path}, line {number}: expected 'key=value', found {line!r}")
        key, value = match.group(1), match.group(2)
        try:
            if key.startswith("cam"):
                calib[key] = _parse_matrix(value)
            elif key in _CALIB_INTS:
                calib[key] = round(float(value))
            else:
                calib[key] = float(value)
        except ValueError:
            raise DataError(f"Middlebury calib {path}, line {number}: cannot parse {key}={value!r}") from None
    if "ndisp" not in calib:
        raise DataError(f"Middlebury calib {path} has no 'ndisp=' line (the disparity search range)")
    return calib


# ---------------------------------------------------------------------------------------------- dispatching
def read_disparity(path: str | os.PathLike[str]) -> np.ndarray:
    """Read a disparity map by extension: ``.pfm`` (Scene Flow / Middlebury, inf → NaN) or ``.png`` (KITTI)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".pfm":
        disp = read_pfm(path)
        if disp.ndim == 3:
            raise DataError(f"disparity {path} must be a 1-channel PFM ('Pf'), found 3 channels ('PF')")
        disp[np.isinf(disp)] = np.nan
        return disp
    if suffix == ".png":
        return read_kitti_disparity(path)
    raise DataError(f"disparity {path}: unknown format '{suffix}', expected .pfm or .png (KITTI uint16)")
