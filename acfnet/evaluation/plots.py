"""The paper's figures as PNG files (matplotlib's Agg canvas, imported lazily; pyplot is never touched).

:func:`plot_cost_distributions` (Fig. 1), :func:`plot_sigma_histogram` (Fig. 7), :func:`plot_sparsification`
(Fig. 8), :func:`plot_sample` (Fig. 9) and :func:`plot_map` (one map, ``predict``'s previews); what each
shows: docs/evaluation.md, "Plots". Every function takes NumPy arrays or tensors (layouts in its docstring)
and an output path, writes the PNG atomically (temporary file in the same folder, then ``os.replace``) and
returns the path.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from acfnet.atomic import atomic_write_figure
from acfnet.data.transforms import IMAGENET_MEAN, IMAGENET_STD
from acfnet.evaluation.colormaps import (
    KITTI_ERROR_COLOR_TABLE,
    as_numpy,
    disp_error_image,
    disp_to_color,
    sigma_to_gray,
)
from acfnet.evaluation.sparsification import SparsificationResult
from acfnet.reference.disparity import soft_argmin, softmax
from acfnet.reference.labels import unimodal_labels

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.colors import Colormap, Normalize
    from matplotlib.figure import Figure


def _map2d(array: np.ndarray | torch.Tensor, name: str) -> np.ndarray:
    values = as_numpy(array).astype(np.float64)
    while values.ndim > 2 and values.shape[0] == 1:
        values = values[0]
    if values.ndim != 2:
        raise ValueError(f"{name}: expected a map [H, W] (or [1, H, W]), got shape {values.shape}")
    return values


def image_to_uint8(image: np.ndarray | torch.Tensor) -> np.ndarray:
    """An image for display as ``uint8 [H, W, 3]`` RGB.

    Accepts ``uint8 [H, W, 3]`` (returned as is), or float ``[3, H, W]`` / ``[1, 3, H, W]`` / ``[H, W, 3]``.
    Floats with a negative value are taken as ImageNet-normalised (the loaders' output), others as ``[0, 1]``
    (or ``[0, 255]`` if larger).
    """
    values = as_numpy(image)
    while values.ndim > 3 and values.shape[0] == 1:
        values = values[0]
    if values.ndim != 3:
        raise ValueError(f"image: expected [3, H, W] or [H, W, 3], got shape {values.shape}")
    if values.shape[0] == 3 and values.shape[-1] != 3:
        values = np.transpose(values, (1, 2, 0))
    if values.dtype == np.uint8:
        return values
    values = values.astype(np.float64)
    if np.nanmin(values) < 0:
        values = values * np.array(IMAGENET_STD) + np.array(IMAGENET_MEAN)
    elif np.nanmax(values) > 1.0:
        values = values / 255.0
    return (np.clip(np.nan_to_num(values), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def _new_figure(width: float, height: float) -> Figure:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(width, height), dpi=100)
    FigureCanvasAgg(figure)
    return figure


def _scale(kind: str, low: float = 0.0, high: float = 1.0) -> tuple[Colormap, Normalize, str]:
    """Colour map, normalisation and colour-bar label of a map ``kind``: ``disparity`` (KITTI colours on
    ``[low, high]`` px), ``error`` (the KITTI log-colour bins of the D1-normalised error), ``sigma`` (gray,
    bright = small σ, ``[low, high]`` px) or ``confidence`` (``[0, 1]``)."""
    from matplotlib import colormaps
    from matplotlib.colors import BoundaryNorm, ListedColormap, Normalize

    if kind == "error":
        table = KITTI_ERROR_COLOR_TABLE  # the last bin [16, ∞) is drawn as [16, 32)
        bounds = [*table[:, 0], 2.0 * table[-1, 0]]
        label = "error E = min(|e| / 3 px, |e| / d_gt / 5 %); E > 1 is a D1 outlier"
        return ListedColormap(table[:, 2:] / 255.0), BoundaryNorm(bounds, len(table)), label
    norm = Normalize(low, high if high > low else low + 1.0)
    if kind == "disparity":  # the KITTI colours of disp_to_color on [0, 1], 256 steps
        kitti = disp_to_color(np.linspace(0.0, 1.0, 256)[None, :], 1.0)[0] / 255.0
        return ListedColormap(kitti, name="kitti_disp"), norm, "disparity [px]"
    if kind == "sigma":
        return colormaps["gray_r"], norm, "σ [px] (bright = small)"
    return colormaps["viridis"], Normalize(0.0, 1.0), "confidence (sigmoid of the CENet logit)"


def _colorbar(figure: Figure, axes: Axes, kind: str, low: float = 0.0, high: float = 1.0, **kwargs: object) -> None:
    from matplotlib.cm import ScalarMappable

    cmap, norm, label = _scale(kind, low, high)
    bar = figure.colorbar(ScalarMappable(norm=norm, cmap=cmap), ax=axes, **kwargs)
    bar.set_label(label, fontsize=7)
    bar.ax.tick_params(labelsize=6)
    if kind == "error":
        bar.set_ticks(norm.boundaries[:-1], labels=["0", "1/16", "1/8", "1/4", "1/2", "1", "2", "4", "8", "16"])


def plot_map(
    values: np.ndarray | torch.Tensor, path: str | os.PathLike[str], kind: str, *, low: float = 0.0,
    high: float = 1.0, title: str | None = None,
) -> Path:
    """One map ``[H, W]`` coloured as :func:`_scale` says for ``kind`` (disparity, sigma, confidence), with a
    colour bar in its units; non-finite pixels are left blank."""
    picture = _map2d(values, kind)
    cmap, norm, _ = _scale(kind, low, high)
    height, width = picture.shape
    figure = _new_figure(6.0, max(1.5, 5.0 * height / max(width, 1)) + 0.9)
    axes = figure.add_subplot(1, 1, 1)
    axes.imshow(np.ma.masked_invalid(picture), cmap=cmap, norm=norm, interpolation="nearest")
    axes.axis("off")
    _colorbar(figure, axes, kind, low, high, orientation="horizontal", fraction=0.08, pad=0.04)
    if title:
        axes.set_title(title, fontsize=8)
    return atomic_write_figure(path, figure)


def choose_pixels(
    disp: np.ndarray | torch.Tensor, disp_gt: np.ndarray | torch.Tensor, count: int = 3
) -> list[tuple[int, int]]:
    """Pixels ``(y, x)`` worth looking at: the worst, a median and the best error among known gt."""
    pred = _map2d(disp, "disp")
    gt = _map2d(disp_gt, "disp_gt")
    known = np.flatnonzero(np.isfinite(gt).reshape(-1))
    if known.size == 0:
        return []
    errors = np.abs(pred.reshape(-1)[known] - gt.reshape(-1)[known])
    order = known[np.argsort(-errors, kind="stable")]
    picks = np.unique(np.linspace(0, order.size - 1, num=max(1, count)).round().astype(np.int64))
    width = gt.shape[1]
    return [(int(order[i] // width), int(order[i] % width)) for i in picks]


def plot_cost_distributions(
    cost: np.ndarray | torch.Tensor,
    disp_gt: np.ndarray | torch.Tensor,
    path: str | os.PathLike[str],
    *,
    pixels: Sequence[tuple[int, int]] | None = None,
    disp: np.ndarray | torch.Tensor | None = None,
    sigma: float | np.ndarray | torch.Tensor = 1.0,
    title: str | None = None,
) -> Path:
    """Fig. 1: ``P̂(d) = softmax(−cost)`` vs the unimodal label ``P(d)`` at the gt, one panel per pixel.

    ``cost``: ``[D, H, W]`` or ``[1, D, H, W]`` (low = good match; only the chosen pixels' columns are
    copied off the device). ``disp_gt``: ``[H, W]``. ``pixels``: ``(y, x)`` list; by default the worst /
    median / best error pixel (:func:`choose_pixels`) of ``disp`` (the prediction ``[H, W]``; computed from
    the whole cost by soft argmin when not given). ``sigma``: the label's σ, a scalar or a ``[H, W]`` map
    (AcfNet's own σ; default 1).
    """
    if cost.ndim == 4 and cost.shape[0] == 1:
        cost = cost[0]
    if cost.ndim != 3:
        raise ValueError(f"plot_cost_distributions: cost must be [D, H, W] or [1, D, H, W], got {tuple(cost.shape)}")
    gt = _map2d(disp_gt, "disp_gt")
    candidates = int(cost.shape[0])
    if gt.shape != tuple(cost.shape[1:]):
        raise ValueError(f"plot_cost_distributions: cost {tuple(cost.shape)} and disp_gt {gt.shape} differ in H, W")
    sigma_values = as_numpy(sigma).astype(np.float64)
    sigma_map = np.broadcast_to(sigma_values, gt.shape) if sigma_values.ndim == 0 else _map2d(sigma_values, "sigma")
    if sigma_map.shape != gt.shape:
        raise ValueError(f"plot_cost_distributions: sigma {sigma_map.shape} and disp_gt {gt.shape} differ")
    if pixels is None:
        disp = soft_argmin(as_numpy(cost)[None])[0] if disp is None else disp
        pixels = choose_pixels(disp, gt, count=3)
    pixels = [(int(y), int(x)) for y, x in pixels]
    if not pixels:
        raise ValueError("plot_cost_distributions: no pixel with known ground truth to show")
    ys, xs = map(list, zip(*pixels))
    columns = cost[:, ys, xs]  # [D, number of pixels], torch or NumPy alike
    probability = softmax(-as_numpy(columns).astype(np.float64), axis=0)  # [D, number of pixels]
    d = np.arange(candidates, dtype=np.float64)
    estimate = d @ probability  # soft argmin (Eq. 1) at each pixel

    figure = _new_figure(4.0 * len(pixels), 3.2)
    for index, (y, x) in enumerate(pixels):
        axes = figure.add_subplot(1, len(pixels), index + 1)
        axes.plot(d, probability[:, index], color="tab:blue", label=r"$\hat{P}(d)$ = softmax(−C)")
        truth = gt[y, x]
        if np.isfinite(truth):
            sig = float(sigma_map[y, x])
            label = unimodal_labels(np.array([[[truth]]]), sig, candidates)[0, :, 0, 0]
            axes.plot(d, label, color="tab:orange", linestyle="--", label=f"P(d), σ = {sig:.2f}")
            axes.axvline(truth, color="tab:green", linewidth=0.8, label=f"d_gt = {truth:.1f}")
        axes.axvline(
            estimate[index],
            color="tab:red",
            linewidth=0.8,
            linestyle=":",
            label=rf"$\hat{{d}}$ = {estimate[index]:.1f}",
        )
        axes.set_title(f"pixel (y={y}, x={x})", fontsize=9)
        axes.set(xlabel="disparity d [px]", ylabel="probability")
        axes.legend(fontsize=7)
    if title:
        figure.suptitle(title)
    figure.tight_layout()
    return atomic_write_figure(path, figure)


def plot_sigma_histogram(
    sigma: np.ndarray | torch.Tensor,
    path: str | os.PathLike[str],
) -> Path:
    """Fig. 7: histogram (share of pixels per bin) of σ values (any shape; non-finite dropped)."""
    values = as_numpy(sigma).astype(np.float64).reshape(-1)
    values = values[np.isfinite(values)]
    if values.size == 0:
        raise ValueError("plot_sigma_histogram: no finite σ value to plot")
    figure = _new_figure(5.0, 3.5)
    axes = figure.add_subplot(1, 1, 1)
    weights = np.full(values.shape, 100.0 / values.size)
    axes.hist(values, bins=50, weights=weights, color="tab:blue")
    axes.set(xlabel="σ [px]", ylabel="pixels [%]")
    axes.set_title(f"σ over the scored pixels (n = {values.size:,})", fontsize=9)
    figure.tight_layout()
    return atomic_write_figure(path, figure)


def plot_sparsification(result: SparsificationResult, path: str | os.PathLike[str]) -> Path:
    """Fig. 8: normalised EPE vs removed share for the σ, oracle and random curves; AUSE and the share
    removed (by σ) that halves the EPE are annotated."""
    figure = _new_figure(7.5, 4.0)
    axes = figure.add_subplot(1, 1, 1)
    fractions = 100.0 * result.sigma.fractions
    axes.plot(fractions, result.sigma.values, color="tab:blue", label="AcfNet")
    axes.plot(fractions, result.oracle.values, color="tab:green", linestyle="--", label="AcfNet Oracle")
    axes.plot(fractions, result.random.values, color="tab:gray", linestyle=":", label="AcfNet Random")
    axes.axhline(0.5, color="black", linewidth=0.5)
    half = result.fraction_to_halve_epe
    if np.isfinite(half):
        axes.axvline(100.0 * half, color="tab:red", linewidth=0.8, label=f"EPE halved at {100.0 * half:.1f} % removed")
    # Legend and numbers outside the axes, on the right: they never cover a curve.
    axes.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)
    axes.text(1.02, 0.0, f"AUSE = {result.ause:.4f}\nfull EPE = {result.full_epe:.3f} px\nn = {result.num_pixels:,}",
              transform=axes.transAxes, ha="left", va="bottom", fontsize=8)
    axes.set(xlabel="removed pixels [%]", ylabel="EPE / EPE of all pixels", xlim=(0.0, 100.0), ylim=(0.0, None))
    figure.tight_layout()
    return atomic_write_figure(path, figure)


def plot_sample(
    left: np.ndarray | torch.Tensor,
    disp_gt: np.ndarray | torch.Tensor,
    disp: np.ndarray | torch.Tensor,
    path: str | os.PathLike[str],
    *,
    sigma: np.ndarray | torch.Tensor | None = None,
    noc_mask: np.ndarray | torch.Tensor | None = None,
    dilate_radius: int = 0,
    title: str | None = None,
) -> Path:
    """Fig. 9: one row ``left | gt | prediction | error | σ`` (σ only when given).

    ``left``: the left image (``uint8 [H, W, 3]`` or ImageNet-normalised float ``[3, H, W]``); ``disp_gt``,
    ``disp``, ``sigma``: ``[H, W]``. Disparities use :func:`disp_to_color` with a common scale (the largest
    finite gt or prediction), σ its finite range; the error uses :func:`disp_error_image` (D1 log colours;
    ``dilate_radius=1`` helps with KITTI's sparse gt).
    """
    gt = _map2d(disp_gt, "disp_gt")
    pred = _map2d(disp, "disp")
    if pred.shape != gt.shape:
        raise ValueError(f"plot_sample: disp {pred.shape} and disp_gt {gt.shape} differ; crop the padding first")
    image = image_to_uint8(left)
    if image.shape[:2] != gt.shape:
        raise ValueError(f"plot_sample: left image {image.shape[:2]} and disp_gt {gt.shape} differ")
    finite = np.concatenate([gt[np.isfinite(gt)], pred[np.isfinite(pred)]])
    max_disp = float(finite.max()) if finite.size else 1.0
    error = disp_error_image(pred, gt, noc_mask=noc_mask, dilate_radius=dilate_radius)
    panels = [("left", image, None, 0.0, 1.0),
              ("ground truth", disp_to_color(gt, max_disp), "disparity", 0.0, max_disp),
              ("prediction", disp_to_color(pred, max_disp), "disparity", 0.0, max_disp),
              ("error (KITTI log colours)", error, "error", 0.0, 1.0)]
    if sigma is not None:
        sigma_map = _map2d(sigma, "sigma")
        finite = sigma_map[np.isfinite(sigma_map)]
        low, high = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
        panels.append(("σ", sigma_to_gray(sigma_map, low=low, high=high), "sigma", low, high))
    height, width = gt.shape
    panel_width = 3.0
    panel_height = max(1.0, panel_width * height / max(width, 1)) + 1.0
    figure = _new_figure(panel_width * len(panels), panel_height)
    for index, (name, picture, kind, low, high) in enumerate(panels):
        axes = figure.add_subplot(1, len(panels), index + 1)
        axes.imshow(picture, interpolation="nearest")
        axes.set_title(name, fontsize=8)
        axes.axis("off")
        if kind is not None:
            _colorbar(figure, axes, kind, low, high, orientation="horizontal", fraction=0.08, pad=0.04)
    if title:
        figure.suptitle(title, fontsize=9)
    figure.tight_layout()
    return atomic_write_figure(path, figure)
