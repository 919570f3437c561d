"""The report's Agg canvas: matplotlib's, with every string rasterised once per process.

Why: a run report draws about 500 strings (tick labels, titles, legends, annotations), most
of them the same from one run to the next ("0", "20", a legend's labels), and matplotlib
lays out and rasterises each glyph of each again at every draw: a fifth of a warm run
report's CPU (``fusionctl bench report``). Here a string is drawn at its position rounded
to whole pixels (as matplotlib itself did up to 3.9), so its glyph images depend only on
the string, the font and the angle: the first draw records the images matplotlib's renderer
blends and their offsets, every later draw blends the same images again. What the colour,
alpha and clipping do is the graphics context's, applied at each draw as before.

The recording goes through the renderer's one public blending call (``draw_text_image``),
so it does not depend on how a matplotlib version lays glyphs out; a string whose drawing
calls anything else (a mathtext fraction's rule) or needs TeX is drawn by matplotlib every
time.
"""

from __future__ import annotations

import numpy as np
from matplotlib import rcParams
from matplotlib.backends.backend_agg import FigureCanvasAgg, RendererAgg

MAX_STRINGS = 8192   # cached strings per process (a campaign's reports need a few thousand)
_strings: dict = {}


def cached_strings() -> int:
    """Strings in this process's cache."""
    return len(_strings)


def clear() -> None:
    """Forget every rasterised string (the next draws rasterise again)."""
    _strings.clear()


class _Recorder:
    """Stands in for the C renderer while matplotlib draws one string: blends as the real
    one does and keeps a copy of each image with its offset from the string's origin."""

    def __init__(self, renderer, x0: int, y0: int):
        self._renderer, self._x0, self._y0 = renderer, x0, y0
        self.images: list | None = []

    def draw_text_image(self, image, x, y, angle, gc):
        self._renderer.draw_text_image(image, x, y, angle, gc)
        if self.images is not None:
            pixels = np.array(image.get_image() if hasattr(image, "get_image") else image, dtype=np.uint8)
            self.images.append((pixels, x - self._x0, y - self._y0, angle))

    def __getattr__(self, name):
        self.images = None         # something other than glyph images: not cacheable
        return getattr(self._renderer, name)


class ReportRenderer(RendererAgg):
    """``RendererAgg`` drawing strings from the process's cache (module docstring)."""

    def draw_text(self, gc, x, y, s, prop, angle, ismath=False, mtext=None):
        if ismath == "TeX":
            return super().draw_text(gc, x, y, s, prop, angle, ismath, mtext)
        x0, y0 = round(x), round(y)
        key = (s, bool(ismath), _font_key(prop), angle, self.dpi, bool(gc.get_antialiased()),
               rcParams["text.hinting"], rcParams["text.hinting_factor"],
               _hashable(mtext, "get_fontfeatures"), _hashable(mtext, "get_language"))
        images = _strings.get(key)
        if images is not None:
            for pixels, dx, dy, image_angle in images:
                self._renderer.draw_text_image(pixels, x0 + dx, y0 + dy, image_angle, gc)
            return
        real, recorder = self._renderer, _Recorder(self._renderer, x0, y0)
        self._renderer = recorder
        try:
            super().draw_text(gc, x0, y0, s, prop, angle, ismath, mtext)
        finally:
            self._renderer = real
        if recorder.images is not None:
            if len(_strings) >= MAX_STRINGS:
                _strings.clear()
            _strings[key] = recorder.images


def _font_key(prop) -> tuple:
    return (tuple(prop.get_family()), prop.get_slant(), prop.get_variant(), prop.get_weight(),
            prop.get_stretch(), prop.get_size_in_points(), prop.get_file(), prop.get_math_fontfamily())


def _hashable(mtext, getter: str):
    value = getattr(mtext, getter, lambda: None)()
    return tuple(value) if isinstance(value, list) else value


class ReportCanvas(FigureCanvasAgg):
    """``FigureCanvasAgg`` whose renderer is a ``ReportRenderer``."""

    def get_renderer(self):
        w, h = self.get_width_height(physical=True)
        key = w, h, self.figure.dpi
        if self._lastKey != key:
            self.renderer = ReportRenderer(w, h, self.figure.dpi)
            self._lastKey = key
        return self.renderer
