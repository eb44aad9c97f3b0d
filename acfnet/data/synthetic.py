"""Synthetic stereo scenes with exact ground truth — no download needed (docs/datasets.md, "The synthetic generator").

A scene is a stack of planar layers, back to front, each with a left-view disparity plane
``d_k(x, y) = a + b_x·x + b_y·y`` (pixel centres at integers) and a support and texture in left-view coordinates;
the right view at ``(x_r, y)`` shows the front-most layer whose support holds ``x_l = (x_r + a + b_y·y) / (1 − b_x)``
(the solution of ``x_r = x_l − d_k(x_l, y)``), so both views sample one texture at one surface point, the gt lies
in ``[0, max_disp − 1]`` and the occlusion mask is analytic. Sample ``i`` is deterministic in
``numpy.random.SeedSequence([seed, stream, i])`` (streams: train 0, val 1, test 2).

Command line: ``python -m acfnet.data.synthetic write --layout {sceneflow,kitti} --out DIR --num N`` and
``python -m acfnet.data.synthetic bench``.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from acfnet.atomic import atomic_write_json, atomic_write_text
from acfnet.data.io import write_image, write_kitti_disparity, write_pfm
from acfnet.data.sample import StereoDataset, StereoSample
from acfnet.errors import DataError

__all__ = [
    "SPLIT_STREAMS",
    "SyntheticStereoDataset",
    "generate_stereo_sample",
    "main",
    "write_kitti_layout",
    "write_sceneflow_layout",
]

#: Random stream of each split, so that val / test scenes never repeat training scenes.
SPLIT_STREAMS: dict[str, int] = {"train": 0, "val": 1, "test": 2}
_MIN_SIZE = 8
_Box = tuple[float, float, float, float]
"""An axis-aligned box ``(x0, x1, y0, y1)`` in left-view pixel coordinates."""


# ------------------------------------------------------------------------------------------------ geometry
@dataclass(frozen=True)
class _Plane:
    """Left-view disparity plane ``d(x, y) = a + bx·x + by·y``."""

    a: float
    bx: float
    by: float

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return self.a + self.bx * x + self.by * y

    def left_x(self, x_right: np.ndarray, y: np.ndarray) -> np.ndarray:
        """The left-view ``x_l`` that maps to ``x_right`` (solves ``x_r = x_l − d(x_l, y)``)."""
        return (x_right + self.a + self.by * y) / (1.0 - self.bx)

    def range_over(self, box: _Box) -> tuple[float, float]:
        x0, x1, y0, y1 = box
        values = [self.a + self.bx * x + self.by * y for x in (x0, x1) for y in (y0, y1)]
        return min(values), max(values)


def _fit_plane(rng: np.random.Generator, box: _Box, lo: float, hi: float, slanted: bool) -> _Plane:
    """A random plane whose values over ``box`` lie in ``[lo, hi]`` (fronto-parallel when not ``slanted``)."""
    x0, x1, y0, y1 = box
    width, height = max(x1 - x0, 1.0), max(y1 - y0, 1.0)
    room = max(hi - lo, 0.0)
    bx = by = 0.0
    if slanted and room > 0:
        span = room * rng.uniform(0.3, 1.0)
        angle = rng.uniform(0, 2 * math.pi)
        cx, cy = math.cos(angle), math.sin(angle)
        norm = abs(cx) + abs(cy)
        bx = float(np.clip(span * cx / norm / width, -0.25, 0.25))
        by = float(np.clip(span * cy / norm / height, -0.25, 0.25))
    base = _Plane(0.0, bx, by)
    cmin, cmax = base.range_over(box)
    span = cmax - cmin
    target_min = rng.uniform(lo, max(lo, hi - span))
    return _Plane(float(target_min - cmin), bx, by)


_Field = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""A function of left-view coordinates ``(x, y)``, evaluated on arrays."""


@dataclass(frozen=True)
class _Shape:
    """A region of the left-view plane: ``contains(x, y)`` (bool) and a box ``bbox`` that holds it."""

    bbox: _Box
    contains: _Field


def _everywhere(bbox: _Box) -> _Shape:
    return _Shape(bbox, lambda x, y: np.ones(np.broadcast_shapes(np.shape(x), np.shape(y)), dtype=bool))


def _ellipse(cx: float, cy: float, rx: float, ry: float, angle: float) -> _Shape:
    cos, sin = math.cos(angle), math.sin(angle)

    def contains(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        dx, dy = x - cx, y - cy
        u = (dx * cos + dy * sin) / rx
        v = (dy * cos - dx * sin) / ry
        return u * u + v * v <= 1.0

    r = max(rx, ry)
    return _Shape((cx - r, cx + r, cy - r, cy + r), contains)


def _rectangle(cx: float, cy: float, half_w: float, half_h: float, angle: float) -> _Shape:
    cos, sin = math.cos(angle), math.sin(angle)

    def contains(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        dx, dy = x - cx, y - cy
        return (np.abs(dx * cos + dy * sin) <= half_w) & (np.abs(dy * cos - dx * sin) <= half_h)

    ex = abs(half_w * cos) + abs(half_h * sin)
    ey = abs(half_w * sin) + abs(half_h * cos)
    return _Shape((cx - ex, cx + ex, cy - ey, cy + ey), contains)


def _polygon(xs: np.ndarray, ys: np.ndarray) -> _Shape:
    """A star-shaped polygon (vertices at sorted angles around a centre), tested by the crossing rule."""
    edges = [(x1, y1, x2, y2) for x1, y1, x2, y2 in zip(xs, ys, np.roll(xs, -1), np.roll(ys, -1)) if y1 != y2]

    def contains(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        inside = np.zeros(np.broadcast_shapes(np.shape(x), np.shape(y)), dtype=bool)
        for x1, y1, x2, y2 in edges:
            crosses = (y1 > y) != (y2 > y)
            inside ^= crosses & (x < x1 + (y - y1) * ((x2 - x1) / (y2 - y1)))
        return inside

    return _Shape((float(xs.min()), float(xs.max()), float(ys.min()), float(ys.max())), contains)


# ------------------------------------------------------------------------------------------------ textures
# A pattern is drawn from the scene's generator for the box a layer covers; it gives the blend weight of the
# layer's second colour at each point, in [0, 1].
def _smoothstep(t: np.ndarray) -> np.ndarray:
    return t * t * (3.0 - 2.0 * t)


def _constant(rng: np.random.Generator, box: _Box) -> _Field:
    """No texture: the first colour everywhere."""
    return lambda x, y: np.zeros(x.shape, dtype=np.float32)


def _value_noise(rng: np.random.Generator, box: _Box) -> _Field:
    """Multi-octave value noise on a lattice (cells ≥ 3 px) with smoothstep interpolation (C¹)."""
    x0, y0 = box[0] - 2.0, box[2] - 2.0
    width, height = box[1] - box[0] + 4.0, box[3] - box[2] + 4.0
    cell = rng.uniform(3.0, 10.0)
    octaves = int(rng.integers(1, 4))
    levels: list[tuple[float, float, np.ndarray]] = []
    for octave in range(octaves):
        scale = cell * 2.0**octave
        grid = rng.random((int(height / scale) + 3, int(width / scale) + 3)).astype(np.float32)
        levels.append((scale, 0.5**octave, grid))
    gain = float(rng.uniform(1.2, 2.0)) * (1.0 if octaves == 1 else 1.3)
    weight_sum = sum(weight for _, weight, _ in levels)

    def pattern(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        total = np.zeros(x.shape, dtype=np.float32)
        for scale, weight, grid in levels:
            fx = (x - x0) / scale
            fy = (y - y0) / scale
            ix = np.clip(np.floor(fx).astype(np.int64), 0, grid.shape[1] - 2)
            iy = np.clip(np.floor(fy).astype(np.int64), 0, grid.shape[0] - 2)
            tx = _smoothstep(np.clip(fx - ix, 0.0, 1.0)).astype(np.float32)
            ty = _smoothstep(np.clip(fy - iy, 0.0, 1.0)).astype(np.float32)
            top = grid[iy, ix] + tx * (grid[iy, ix + 1] - grid[iy, ix])
            bottom = grid[iy + 1, ix] + tx * (grid[iy + 1, ix + 1] - grid[iy + 1, ix])
            total += weight * (top + ty * (bottom - top))
        return np.clip((total / weight_sum - 0.5) * gain + 0.5, 0.0, 1.0)

    return pattern


def _stripes(rng: np.random.Generator, box: _Box) -> _Field:
    """Soft square-wave stripes: a repetitive (ambiguous) texture. Period 6–32 px, any direction."""
    angle = rng.uniform(0, math.pi)
    period = rng.uniform(6.0, 32.0)
    kx = 2 * math.pi * math.cos(angle) / period
    ky = 2 * math.pi * math.sin(angle) / period
    phase = rng.uniform(0, 2 * math.pi)
    sharpness = rng.uniform(0.5, 2.0)
    return lambda x, y: 0.5 + 0.5 * np.tanh(sharpness * np.sin(kx * x + ky * y + phase)) / math.tanh(sharpness)


def _checker(rng: np.random.Generator, box: _Box) -> _Field:
    """A soft checkerboard (squares of 6–24 px), rotated."""
    angle = rng.uniform(0, math.pi / 2)
    size = rng.uniform(6.0, 24.0)
    cos, sin = math.cos(angle), math.sin(angle)
    freq = math.pi / size
    offset = rng.uniform(0, 2 * size, 2)
    sharpness = rng.uniform(1.5, 3.0)

    def pattern(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        u = (x * cos + y * sin + offset[0]) * freq
        v = (y * cos - x * sin + offset[1]) * freq
        return 0.5 + 0.5 * np.tanh(sharpness * np.sin(u) * np.sin(v)) / math.tanh(sharpness)

    return pattern


def _gradient(rng: np.random.Generator, box: _Box) -> _Field:
    """A smooth linear ramp between two colours across the layer (weak texture)."""
    angle = rng.uniform(0, 2 * math.pi)
    cos, sin = math.cos(angle), math.sin(angle)
    cx, cy = (box[0] + box[1]) / 2, (box[2] + box[3]) / 2
    length = max(box[1] - box[0], box[3] - box[2], 1.0) * rng.uniform(0.5, 1.5)
    origin = cx * cos + cy * sin - length / 2
    return lambda x, y: np.clip((x * cos + y * sin - origin) / length, 0.0, 1.0)


_PATTERNS: dict[str, Callable[[np.random.Generator, _Box], _Field]] = {
    "noise": _value_noise,
    "stripes": _stripes,
    "checker": _checker,
    "gradient": _gradient,
    "constant": _constant,
}
_TEXTURE_PROBS = (0.45, 0.15, 0.12, 0.13, 0.15)
_BACKGROUND_TEXTURE_PROBS = (0.6, 0.12, 0.12, 0.1, 0.06)  # a textureless background is rare but exists


def _random_texture(rng: np.random.Generator, box: _Box, background: bool = False) -> _Field:
    """A random pattern blending two random colours: ``texture(x [N], y [N]) -> float32 [N, 3]`` in [0, 255]."""
    kind = str(rng.choice(tuple(_PATTERNS), p=_BACKGROUND_TEXTURE_PROBS if background else _TEXTURE_PROBS))
    first = rng.uniform(10, 245, 3)
    for _ in range(8):  # a second colour that differs from the first
        second = rng.uniform(0, 255, 3)
        if np.abs(second - first).mean() >= 50:
            break
    c0, c1 = first.astype(np.float32), second.astype(np.float32)
    pattern = _PATTERNS[kind](rng, box)
    return lambda x, y: c0 + pattern(x, y).astype(np.float32)[:, None] * (c1 - c0)


# ------------------------------------------------------------------------------------------------- scenes
@dataclass
class _Layer:
    plane: _Plane
    shape: _Shape
    texture: _Field  #: x [N], y [N] -> float32 [N, 3] RGB


def _random_shape(rng: np.random.Generator, height: int, width: int) -> _Shape:
    cx = rng.uniform(-0.1, 1.1) * width
    cy = rng.uniform(-0.1, 1.1) * height
    size = min(height, width) * math.exp(rng.uniform(math.log(0.07), math.log(0.45)))
    angle = rng.uniform(0, math.pi)
    kind = str(rng.choice(("rectangle", "bar", "ellipse", "polygon"), p=(0.3, 0.12, 0.3, 0.28)))
    if kind == "rectangle":
        return _rectangle(cx, cy, size * rng.uniform(0.4, 1.0), size * rng.uniform(0.4, 1.0), angle)
    if kind == "bar":  # thin structure, 3-8 px wide
        return _rectangle(cx, cy, size * rng.uniform(1.0, 2.5), rng.uniform(1.5, 4.0), angle)
    if kind == "ellipse":
        rx = size * rng.uniform(0.5, 1.0)
        ry = rx if rng.random() < 0.4 else size * rng.uniform(0.4, 1.0)  # discs and ellipses
        return _ellipse(cx, cy, rx, ry, angle)
    n = int(rng.integers(3, 9))
    angles = np.sort(rng.uniform(0, 2 * math.pi, n))
    radii = size * rng.uniform(0.45, 1.0, n)
    return _polygon(cx + radii * np.cos(angles), cy + radii * np.sin(angles))


def _build_scene(
    rng: np.random.Generator, height: int, width: int, max_disp: int, min_shapes: int, max_shapes: int
) -> list[_Layer]:
    """A background plane, then shapes in disjoint disparity bands in drawing order (the front one is nearest)."""
    d_top = float(max_disp - 1)
    # Background: fills the (extended) view; its right-view points have x_l up to W - 1 + d.
    bg_hi = d_top * rng.uniform(0.15, 0.5)
    bg_box = (0.0, width - 1.0 + d_top, 0.0, height - 1.0)
    bg_plane = _fit_plane(rng, bg_box, 0.0, bg_hi, slanted=rng.random() < 0.8)
    layers = [_Layer(bg_plane, _everywhere(bg_box), _random_texture(rng, bg_box, background=True))]

    wanted = int(rng.integers(min_shapes, max_shapes + 1)) if max_shapes > 0 else 0
    margin = min(2.0, max(1.25, d_top / 16.0))
    min_band = 0.5
    start = bg_plane.range_over(bg_box)[1] + margin
    total = d_top - start
    count = 0 if total < min_band else min(wanted, int((total + margin) // (min_band + margin)))
    if count == 0:
        return layers
    slack = total - count * min_band - (count - 1) * margin
    gaps = rng.dirichlet(np.ones(count + 1)) * slack * rng.uniform(0.3, 1.0)
    widths = rng.dirichlet(np.ones(count)) * (slack - gaps.sum())
    lo = start + gaps[0]
    for i in range(count):
        hi = lo + min_band + widths[i]
        shape = _random_shape(rng, height, width)
        plane = _fit_plane(rng, shape.bbox, lo, min(hi, d_top), slanted=rng.random() < 0.55)
        layers.append(_Layer(plane, shape, _random_texture(rng, shape.bbox)))
        lo = hi + margin + (gaps[i + 1] if i + 1 < count else 0.0)
    return layers


def _window(layer: _Layer, height: int, width: int, right: bool) -> tuple[int, int, int, int]:
    """Rows ``r0, r1`` and columns ``c0, c1`` (inclusive, clipped) of the view that layer's support can reach."""
    x0, x1, y0, y1 = layer.shape.bbox
    rows = max(math.floor(y0), 0), min(math.ceil(y1), height - 1)
    if not right:
        return *rows, max(math.floor(x0), 0), min(math.ceil(x1), width - 1)
    dmin, dmax = layer.plane.range_over(layer.shape.bbox)  # x_r = x_l − d, one column of slack each side
    return *rows, max(math.floor(x0 - dmax) - 1, 0), min(math.ceil(x1 - dmin) + 1, width - 1)


def _render(
    layers: Sequence[_Layer], height: int, width: int, right: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Composite one view: image uint8 [H, W, 3], disparity float64 [H, W], visible layer id int16 [H, W]."""
    ys = np.arange(height, dtype=np.float64)[:, None]
    xs = np.arange(width, dtype=np.float64)[None, :]
    x_left = np.broadcast_to(layers[0].plane.left_x(xs, ys) if right else xs, (height, width)).copy()
    layer_id = np.zeros((height, width), dtype=np.int16)
    for k, layer in enumerate(layers[1:], start=1):
        r0, r1, c0, c1 = _window(layer, height, width, right)
        if r0 > r1 or c0 > c1:
            continue
        sub_y = ys[r0 : r1 + 1]
        sub_x = xs[:, c0 : c1 + 1]
        sub_xl = layer.plane.left_x(sub_x, sub_y) if right else np.broadcast_to(sub_x, (r1 - r0 + 1, c1 - c0 + 1))
        inside = layer.shape.contains(sub_xl, sub_y)
        if not inside.any():
            continue
        layer_id[r0 : r1 + 1, c0 : c1 + 1][inside] = k
        x_left[r0 : r1 + 1, c0 : c1 + 1][inside] = np.broadcast_to(sub_xl, inside.shape)[inside]
    y_full = np.broadcast_to(ys, (height, width))
    disparity = np.empty((height, width), dtype=np.float64)
    image = np.empty((height, width, 3), dtype=np.float32)
    flat_id = layer_id.ravel()
    order = np.argsort(flat_id, kind="stable")  # pixels grouped by visible layer, one sort for all layers
    bounds = np.searchsorted(flat_id[order], np.arange(len(layers) + 1))
    flat_xl, flat_y = x_left.ravel(), y_full.ravel()
    flat_disp, flat_image = disparity.reshape(-1), image.reshape(-1, 3)
    for k, layer in enumerate(layers):
        idx = order[bounds[k] : bounds[k + 1]]
        if idx.size == 0:
            continue
        px, py = flat_xl[idx], flat_y[idx]
        if not right:
            flat_disp[idx] = layer.plane(px, py)
        flat_image[idx] = layer.texture(px, py)
    if right:  # x_l - x_r: the same number as d_k(x_l) for the visible layer k
        disparity = x_left - np.broadcast_to(xs, (height, width))
    rgb = np.clip(np.rint(image), 0, 255).astype(np.uint8)
    return rgb, disparity, layer_id


def _left_occlusion(layers: Sequence[_Layer], left_id: np.ndarray, left_disp: np.ndarray, width: int) -> np.ndarray:
    """bool [H, W]: left pixels whose surface point is outside the right view or hidden there by a front layer."""
    height = left_id.shape[0]
    xs = np.arange(width, dtype=np.float64)[None, :]
    x_right = xs - left_disp
    occluded = x_right < 0
    for j, layer in enumerate(layers[1:], start=1):
        r0, r1, c0, c1 = _window(layer, height, width, right=True)
        if r0 > r1:
            continue
        band_xr = x_right[r0 : r1 + 1]
        candidates = (left_id[r0 : r1 + 1] < j) & (band_xr >= c0 - 1) & (band_xr <= c1 + 1)
        if not candidates.any():
            continue
        rows, cols = np.nonzero(candidates)
        y = (rows + r0).astype(np.float64)
        x_left_j = layer.plane.left_x(band_xr[rows, cols], y)
        covered = layer.shape.contains(x_left_j, y)
        occluded[rows[covered] + r0, cols[covered]] = True
    return occluded


def _check_parameters(
    index: int, seed: int, height: int, width: int, max_disp: int, stream: int, min_shapes: int, max_shapes: int
) -> None:
    """Raise a DataError, naming the parameter and its bound, for settings no scene can be generated with."""
    if height < _MIN_SIZE or width < _MIN_SIZE:
        raise DataError(f"synthetic scenes need height and width ≥ {_MIN_SIZE}, got {height}x{width}")
    if max_disp < 2:
        raise DataError(f"synthetic max_disp must be ≥ 2 (disparities lie in [0, max_disp-1]), got {max_disp}")
    if min(index, seed, stream) < 0:
        raise DataError(f"synthetic index, seed and stream must be ≥ 0, got {index}, {seed}, {stream}")
    if not 0 <= min_shapes <= max_shapes:
        raise DataError(f"synthetic shapes: need 0 ≤ min_shapes ≤ max_shapes, got {min_shapes}, {max_shapes}")


def generate_stereo_sample(
    index: int,
    *,
    seed: int = 0,
    height: int = 256,
    width: int = 512,
    max_disp: int = 64,
    stream: int = 0,
    min_shapes: int = 4,
    max_shapes: int = 10,
    name: str | None = None,
) -> StereoSample:
    """Render one synthetic stereo pair with exact left / right disparity and the left occlusion mask.

    Returns a :class:`StereoSample`: ``left``/``right`` uint8 ``[H, W, 3]``, ``disp``/``disp_right`` float32
    ``[H, W]`` (dense, all in ``[0, max_disp − 1]``), ``noc_mask`` bool ``[H, W]`` (True = visible in the right
    view). Deterministic in ``(index, seed, stream)``.
    """
    _check_parameters(index, seed, height, width, max_disp, stream, min_shapes, max_shapes)
    rng = np.random.default_rng(np.random.SeedSequence([seed, stream, index]))
    layers = _build_scene(rng, height, width, max_disp, min_shapes, max_shapes)
    left, disp_left, left_id = _render(layers, height, width, right=False)
    right, disp_right, _ = _render(layers, height, width, right=True)
    occluded = _left_occlusion(layers, left_id, disp_left, width)
    top = np.float32(max_disp - 1)
    return StereoSample(
        left=left,
        right=right,
        disp=np.clip(disp_left.astype(np.float32), 0, top),
        disp_right=np.clip(disp_right.astype(np.float32), 0, top),
        noc_mask=~occluded,
        name=name if name is not None else f"{index:06d}",
    )


# ------------------------------------------------------------------------------------------------ dataset
class SyntheticStereoDataset(StereoDataset):
    """``num_samples`` generated scenes as a torch ``Dataset`` of :class:`StereoSample` (or transformed dicts).

    Sample ``i`` is ``generate_stereo_sample(i, seed=seed, stream=SPLIT_STREAMS[split], …)`` named
    ``"<split>/<i:06d>"``; nothing is cached, so workers generate in parallel.
    """

    dataset_name = "synthetic"

    def __init__(
        self,
        num_samples: int,
        *,
        height: int = 256,
        width: int = 512,
        max_disp: int = 64,
        seed: int = 0,
        split: str = "train",
        min_shapes: int = 4,
        max_shapes: int = 10,
        transform: Callable[[StereoSample], Any] | None = None,
    ) -> None:
        super().__init__(transform)
        if split not in SPLIT_STREAMS:
            raise DataError(f"synthetic split must be one of {', '.join(SPLIT_STREAMS)}, got {split!r}")
        if num_samples < 0:
            raise DataError(f"synthetic num_samples must be ≥ 0, got {num_samples}")
        #: Keyword arguments of generate_stereo_sample, checked once here instead of failing later in a worker.
        self.scene: dict[str, int] = {
            "seed": seed,
            "height": height,
            "width": width,
            "max_disp": max_disp,
            "stream": SPLIT_STREAMS[split],
            "min_shapes": min_shapes,
            "max_shapes": max_shapes,
        }
        _check_parameters(0, **self.scene)
        self.max_disp = max_disp  #: every ground-truth disparity lies in [0, max_disp − 1]
        self.names = [f"{split}/{i:06d}" for i in range(num_samples)]

    def load(self, index: int) -> StereoSample:
        return generate_stereo_sample(index, **self.scene, name=self.names[index])


# ------------------------------------------------------------------------------------------------- writers
def _sceneflow_location(split: str, i: int) -> tuple[str, str, str]:
    """(subset, sequence path relative to frames_<pass>/, frame stem) for generated pair ``i``."""
    period = 3 if split == "test" else 5  # test pairs go to FlyingThings3D TEST/A|B|C only
    slot, j = i % period, i // period
    if slot < 3:
        return "FlyingThings3D", f"{split.upper()}/{'ABC'[slot]}/{j // 10:04d}", f"{6 + j % 10:04d}"
    if slot == 3:
        return "Monkaa", f"synthetic_scene_{j // 10:02d}", f"{j % 10:04d}"
    return "Driving", "15mm_focallength/scene_forwards/fast", f"{j + 1:04d}"


def write_sceneflow_layout(
    out: str | Path,
    num_train: int,
    num_test: int,
    *,
    pass_name: str = "cleanpass",
    merged: bool = False,
    **generator: Any,
) -> dict[str, Any]:
    """Write generated pairs in the Scene Flow layout (PNG images, PFM left + right disparity).

    Training pair ``i`` goes round-robin to FlyingThings3D ``TRAIN/A``, ``TRAIN/B``, ``TRAIN/C``, Monkaa and
    Driving; test pairs to FlyingThings3D ``TEST/A|B|C``. ``merged`` writes every subset into one
    ``frames_<pass>/`` + ``disparity/`` tree instead of one folder per subset. ``generator`` holds keyword
    arguments of :func:`generate_stereo_sample` (``seed``, ``height``, ``width``, ``max_disp``, …).
    Returns the manifest (also written to ``out/synthetic_manifest.json``).
    """
    out = Path(out)
    names: dict[str, list[str]] = {"train": [], "test": []}
    for split, count in (("train", num_train), ("test", num_test)):
        for i in range(count):
            sample = generate_stereo_sample(i, stream=SPLIT_STREAMS[split], **generator)
            subset, sequence, stem = _sceneflow_location(split, i)
            base = out if merged else out / subset
            for view, image, disp in (("left", sample.left, sample.disp), ("right", sample.right, sample.disp_right)):
                write_image(base / f"frames_{pass_name}" / sequence / view / f"{stem}.png", image)
                write_pfm(base / "disparity" / sequence / view / f"{stem}.pfm", disp)
            prefix = "" if subset == "FlyingThings3D" else f"{subset.lower()}/"
            names[split].append(f"{prefix}{sequence}/{stem}")
    manifest = {"layout": "sceneflow", "pass": pass_name, "merged": merged, "generator": generator, "names": names}
    atomic_write_json(out / "synthetic_manifest.json", manifest, indent=1)
    return manifest


def write_kitti_layout(
    out: str | Path,
    num_train: int,
    num_test: int,
    *,
    density: float = 0.3,
    **generator: Any,
) -> dict[str, Any]:
    """Write generated pairs in the KITTI 2015 layout with sparse uint16 PNG ground truth.

    ``training/image_2``, ``image_3``, ``disp_occ_0`` (a random ``density`` share of the pixels, like LiDAR),
    ``disp_noc_0`` (the same pixels minus the occluded ones) and ``testing/image_2``, ``image_3`` (no gt).
    Also writes ``splits/train.txt`` and ``splits/val.txt`` (the last 20 % of the names), usable as
    ``data.train_split`` / ``data.val_split`` paths. Returns the manifest (``out/synthetic_manifest.json``).
    """
    if not 0.0 < density <= 1.0:
        raise DataError(f"KITTI density must be in (0, 1], got {density}")
    out = Path(out)
    seed = int(generator.get("seed", 0))
    written: dict[str, list[str]] = {"train": [], "test": []}
    for split, count, folder in (("train", num_train, out / "training"), ("test", num_test, out / "testing")):
        for i in range(count):
            sample = generate_stereo_sample(i, stream=SPLIT_STREAMS[split], **generator)
            name = f"{i:06d}_10"
            write_image(folder / "image_2" / f"{name}.png", sample.left)
            write_image(folder / "image_3" / f"{name}.png", sample.right)
            if split == "train":  # testing/ has no ground truth
                keep = np.random.default_rng(np.random.SeedSequence([seed, 99, i])).random(sample.disp.shape) < density
                write_kitti_disparity(folder / "disp_occ_0" / f"{name}.png", np.where(keep, sample.disp, np.nan))
                noc = np.where(keep & sample.noc_mask, sample.disp, np.nan)
                write_kitti_disparity(folder / "disp_noc_0" / f"{name}.png", noc)
            written[split].append(name)
    train_names = written["train"]
    num_val = round(len(train_names) * 0.2) if len(train_names) > 1 else 0
    splits = {"train": train_names[: len(train_names) - num_val], "val": train_names[len(train_names) - num_val :]}
    for split, names in splits.items():
        if names:
            header = f"# synthetic KITTI 2015 layout, split '{split}' (last 20% of the names = val)\n"
            atomic_write_text(out / "splits" / f"{split}.txt", header + "".join(f"{n}\n" for n in names))
    manifest = {
        "layout": "kitti2015",
        "density": density,
        "generator": generator,
        "names": {**written, **{f"split_{k}": v for k, v in splits.items()}},
    }
    atomic_write_json(out / "synthetic_manifest.json", manifest, indent=1)
    return manifest


# ---------------------------------------------------------------------------------------------------- CLI
def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m acfnet.data.synthetic", description=__doc__.split("\n\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)

    def scene_options(p: argparse.ArgumentParser) -> None:
        p.add_argument("--height", type=int, default=256, help="image height (default 256)")
        p.add_argument("--width", type=int, default=512, help="image width (default 512)")
        p.add_argument("--max-disp", type=int, default=64, help="all gt lies in [0, max_disp-1] (default 64)")
        p.add_argument("--seed", type=int, default=0, help="scene seed (default 0)")
        p.add_argument("--min-shapes", type=int, default=4)
        p.add_argument("--max-shapes", type=int, default=10)

    write = commands.add_parser("write", help="write a small dataset to disk in a real dataset's layout")
    write.add_argument("--layout", choices=("sceneflow", "kitti"), required=True)
    write.add_argument("--out", type=Path, required=True, help="output folder (becomes data.root)")
    write.add_argument("--num", type=int, required=True, help="number of training pairs")
    write.add_argument("--num-test", type=int, default=None, help="number of test pairs (default num//4, ≥ 1)")
    write.add_argument("--pass", dest="pass_name", choices=("cleanpass", "finalpass"), default="cleanpass")
    write.add_argument("--merged", action="store_true", help="sceneflow: one merged tree, not a folder per subset")
    write.add_argument("--density", type=float, default=0.3, help="kitti: share of pixels with gt (default 0.3)")
    scene_options(write)

    bench = commands.add_parser("bench", help="time the generator on this machine (one core)")
    bench.add_argument("--num", type=int, default=10)
    scene_options(bench)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    generator = {key: getattr(args, key) for key in ("seed", "height", "width", "max_disp", "min_shapes", "max_shapes")}
    try:
        if args.command == "bench":
            generate_stereo_sample(0, **generator)  # warm-up
            start = time.perf_counter()
            for i in range(args.num):
                generate_stereo_sample(i + 1, **generator)
            per_sample = (time.perf_counter() - start) / max(args.num, 1)
            print(f"{args.height}x{args.width}, max_disp {args.max_disp}: {per_sample * 1000:.1f} ms per sample")
            return 0
        num_test = args.num_test if args.num_test is not None else max(1, args.num // 4)
        if args.num < 0 or num_test < 0:
            raise DataError("--num and --num-test must be ≥ 0")
        if args.layout == "sceneflow":
            write_sceneflow_layout(
                args.out, args.num, num_test, pass_name=args.pass_name, merged=args.merged, **generator
            )
        else:
            write_kitti_layout(args.out, args.num, num_test, density=args.density, **generator)
    except DataError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.num} training and {num_test} test pairs ({args.layout} layout) to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
