"""The report's canvas draws each plain string from a per-process cache of its glyph images
(fusionctl.report.canvas): the pixels are matplotlib's own Agg rendering of the string at its
position rounded to whole pixels, whatever the cache held before."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg, RendererAgg
from matplotlib.figure import Figure

from fusionctl.report import canvas


class _Rounding(RendererAgg):
    """Matplotlib's renderer, every string at its position rounded to whole pixels."""

    def draw_text(self, gc, x, y, *args, **kwargs):
        return super().draw_text(gc, round(x), round(y), *args, **kwargs)


class MatplotlibAtWholePixels(FigureCanvasAgg):
    def get_renderer(self):
        w, h = self.get_width_height(physical=True)
        self.renderer = _Rounding(w, h, self.figure.dpi)
        return self.renderer


def _pixels(canvas_class, texts, dpi=100) -> np.ndarray:
    """A 3 x 1.5 in figure with ``texts`` [(x_px, y_px, string, kwargs)] in pixel coordinates."""
    fig = Figure(figsize=(3, 1.5), dpi=dpi)
    canvas_class(fig)
    for x, y, s, kw in texts:
        fig.text(x / fig.bbox.width, y / fig.bbox.height, s, **kw)
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba()).copy()


@pytest.fixture(autouse=True)
def empty_cache():
    canvas.clear()
    yield
    canvas.clear()


def test_strings_are_matplotlibs_own_rendering_at_whole_pixels_cold_and_warm():
    texts = [(20, 90, "RMSE (µm)", {}), (60, 40, "-120", {"rotation": 90, "color": "#d62728"}),
             (150, 20, "EKF-ELASTIC", {"fontsize": 7, "weight": "bold"})]
    expected = _pixels(MatplotlibAtWholePixels, texts)
    assert (expected[..., :3] < 255).any()        # something was drawn
    assert not np.array_equal(expected, _pixels(MatplotlibAtWholePixels, texts[:2]))
    cold = _pixels(canvas.ReportCanvas, texts)
    assert canvas.cached_strings() == 3
    warm = _pixels(canvas.ReportCanvas, texts)
    assert np.array_equal(cold, expected)
    assert np.array_equal(warm, expected)


def test_a_cached_string_takes_the_colour_and_position_of_each_draw():
    canvas.clear()
    _pixels(canvas.ReportCanvas, [(30, 30, "20", {"color": "black"})])
    moved = [(101, 67, "20", {"color": "#1f77b4"})]
    assert np.array_equal(_pixels(canvas.ReportCanvas, moved), _pixels(MatplotlibAtWholePixels, moved))
    assert canvas.cached_strings() == 1


def test_mathtext_is_cached_like_text_unless_it_draws_more_than_glyphs():
    powers = [(40, 50, r"$10^{-2}$", {})]
    assert np.array_equal(_pixels(canvas.ReportCanvas, powers), _pixels(MatplotlibAtWholePixels, powers))
    assert canvas.cached_strings() == 1
    assert np.array_equal(_pixels(canvas.ReportCanvas, powers), _pixels(MatplotlibAtWholePixels, powers))
    fraction = [(40, 50, r"$\frac{1}{2}$", {})]      # its rule is a filled box, not a glyph
    assert np.array_equal(_pixels(canvas.ReportCanvas, fraction), _pixels(MatplotlibAtWholePixels, fraction))
    assert canvas.cached_strings() == 1
