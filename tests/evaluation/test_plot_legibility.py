"""Issue #14 item 8: maps with colour bars in their units, the sparsification numbers off the curves, px on axes."""

from __future__ import annotations

import numpy as np
import pytest

from acfnet.atomic import atomic_write_figure
from acfnet.evaluation import plots
from acfnet.evaluation.sparsification import sparsification


@pytest.fixture
def figures(monkeypatch):
    """The matplotlib figures the plot functions save (they are still written)."""
    saved = []
    monkeypatch.setattr(plots, "atomic_write_figure", lambda path, figure: saved.append(figure) or atomic_write_figure(
        path, figure))
    return saved


def _labels(figure) -> list[str]:
    return [text for axes in figure.axes for text in (axes.get_xlabel(), axes.get_ylabel()) if text]


def test_sample_maps_have_colour_bars_with_units(tmp_path, figures):
    rng = np.random.default_rng(0)
    gt = rng.uniform(1, 30, (24, 40))
    pred = gt + rng.normal(0, 2, gt.shape)
    plots.plot_sample(rng.integers(0, 255, (24, 40, 3), dtype=np.uint8), gt, pred, tmp_path / "s.png",
                      sigma=rng.uniform(1, 2, gt.shape))
    labels = _labels(figures[0])
    assert labels.count("disparity [px]") == 2 and any(label.startswith("σ [px]") for label in labels)
    error_bar = next(a for a in figures[0].axes if a.get_xlabel().startswith("error E"))
    assert "3 px" in error_bar.get_xlabel() and "D1" in error_bar.get_xlabel()
    assert [t.get_text() for t in error_bar.get_xticklabels()][:2] == ["0", "1/16"]
    assert (tmp_path / "s.png").stat().st_size > 0


@pytest.mark.parametrize("kind", ["disparity", "sigma", "confidence"])
def test_plot_map_has_a_colour_bar(tmp_path, figures, kind):
    plots.plot_map(np.linspace(1, 2, 200).reshape(10, 20), tmp_path / f"{kind}.png", kind, low=1.0, high=2.0)
    assert len(figures[0].axes) == 2 and any(label.split()[0] in ("disparity", "σ", "confidence")
                                             for label in _labels(figures[0]))


def test_sparsification_annotation_covers_no_curve(tmp_path, figures):
    rng = np.random.default_rng(1)
    error = rng.gamma(1.0, 2.0, 4000)
    result = sparsification(error, error + rng.normal(0, 1, error.shape), seed=0)
    plots.plot_sparsification(result, tmp_path / "sp.png")
    figure = figures[0]
    renderer = figure.canvas.get_renderer()
    (axes,) = figure.axes
    curves = [line.get_window_extent(renderer) for line in axes.lines]
    notes = [axes.get_legend().get_window_extent(renderer), *(t.get_window_extent(renderer) for t in axes.texts)]
    assert notes and curves
    for note in notes:
        assert not any(note.overlaps(curve) for curve in curves), (note, curves)
        assert note.x1 <= figure.bbox.x1 + 1  # and it stays on the canvas
    legend = [t.get_text() for t in axes.get_legend().get_texts()]
    assert any(text.startswith("EPE halved at ") for text in legend) and "px" in axes.texts[0].get_text()


def test_epe_axes_say_px(tmp_path, figures):
    plots.plot_sigma_histogram(np.linspace(1, 2, 100), tmp_path / "h.png")
    assert _labels(figures[0])[0] == "σ [px]"
