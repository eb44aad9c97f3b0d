"""acfnet.atomic.atomic_write_figure: the one writer of PNG figures (evaluation plots, sweep report plots)."""

from __future__ import annotations

from pathlib import Path

import pytest

from acfnet.atomic import atomic_write_figure

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _figure():
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(1, 1), dpi=20)
    FigureCanvasAgg(figure)
    figure.add_subplot().plot([0, 1], [1, 0])
    return figure


def test_writes_a_png_under_the_final_name_and_nothing_else(tmp_path: Path) -> None:
    target = tmp_path / "plots" / "curve.png"
    assert atomic_write_figure(target, _figure()) == target
    assert target.read_bytes().startswith(PNG_SIGNATURE)
    assert [p.name for p in target.parent.iterdir()] == ["curve.png"]


def test_a_failing_render_leaves_the_old_file_and_no_temporary(tmp_path: Path) -> None:
    target = tmp_path / "curve.png"
    target.write_bytes(b"old")

    class Broken:
        def savefig(self, *args, **kwargs):
            raise RuntimeError("render failed")

    with pytest.raises(RuntimeError, match="render failed"):
        atomic_write_figure(target, Broken())
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["curve.png"]
