"""What every report figure shares: the Figure record, matplotlib's Agg canvas with fixed
margins and the report's rcParams, the indexed-colour PNG, line decimation helpers and
grouped metric bars. No pyplot state. Sizes in inches at ``DPI``; bar values in µm.
Colours come from ``fusionctl.report.model.colour`` so a source looks the same everywhere.
"""

from __future__ import annotations

import base64
import contextlib
import functools
import gc
import io
import threading
from dataclasses import dataclass

import matplotlib
import numpy as np
from matplotlib.artist import Artist
from matplotlib.colors import to_rgba_array
from matplotlib.figure import Figure as MplFigure
from matplotlib.patches import Patch
from PIL import Image

from fusionctl.report import analysis, figure_pool
from fusionctl.report.canvas import ReportCanvas
from fusionctl.report.model import colour

DPI = 110
PNG_COLOURS = 64          # palette of the PNGs (see encode_png)
RC = {
    "font.size": 8.5, "axes.titlesize": 9.5, "axes.labelsize": 8.5, "legend.fontsize": 8,
    "xtick.labelsize": 8, "ytick.labelsize": 8, "axes.grid": True, "grid.alpha": 0.3,
    "grid.linewidth": 0.6, "axes.spines.top": False, "axes.spines.right": False,
    "legend.frameon": False, "lines.solid_capstyle": "round", "axes.formatter.useoffset": False,
    "figure.facecolor": "white", "savefig.facecolor": "white", "path.simplify": True,
    "path.simplify_threshold": 0.5,   # px: invisible, and a fifth less drawing time
    "axes.titley": 1.0,   # titles at the top edge: no tight-bbox pass per axes to place them
}


@dataclass
class Figure:
    """A figure of the report: ``png`` is None when it could not be drawn (see ``reason``)."""

    id: str
    title: str
    caption: str = ""
    png: bytes | None = None
    reason: str = ""
    sources: tuple[str, ...] = ()     # the traces drawn (tracker, estimate names), where it matters

    @property
    def data_uri(self) -> str:
        return "data:image/png;base64," + base64.b64encode(self.png or b"").decode("ascii")


def safe_label(text: str, max_len: int = 28) -> str:
    """A user string made safe for matplotlib: no mathtext, not hidden as a '_' legend entry,
    at most ``max_len`` characters (legends sit in fixed margins)."""
    text = str(text)
    if len(text) > max_len:
        text = text[: max_len - 1] + "…"
    text = text.replace("$", r"\$")
    return " " + text if text.startswith("_") else text


def new_figure(w: float, h: float, nrows: int = 1, ncols: int = 1, *,
         margins: tuple[float, float, float, float] = (0.8, 0.25, 0.35, 0.55),
         wspace: float = 0.25, hspace: float = 0.3, reuse: bool = False, **kw):
    """A figure of w x h inches with fixed margins (left, right, top, bottom in inches).

    Fixed margins instead of matplotlib's constrained layout: the layout pass costs about
    a third of the drawing time, and the report draws ten figures per run.
    ``reuse``: take an idle figure of the same layout from this process's pool, reset
    (``fusionctl.report.figure_pool``; ``encode_png`` hands it back), else build one.
    """
    key = None
    if reuse and figure_pool.enabled():
        key = (w, h, nrows, ncols, tuple(margins), wspace, hspace,
               tuple(sorted((k, tuple(v) if isinstance(v, list) else v) for k, v in kw.items())))
        got = figure_pool.acquire(key)
        if got is not None:
            return got
    fig = MplFigure(figsize=(w, h), dpi=DPI)
    ReportCanvas(fig)
    left, right, top, bottom = margins
    fig.subplots_adjust(left=left / w, right=1 - right / w, top=1 - top / h, bottom=bottom / h,
                        wspace=wspace, hspace=hspace)
    axes = fig.subplots(nrows, ncols, squeeze=False, **kw)
    if key is not None:
        figure_pool.register(fig, axes, key)
    return fig, axes


def pooled_figure(w: float, h: float, nrows: int = 1, ncols: int = 1, **kw):
    """``new_figure(..., reuse=True)``: the run report's figures (see figure_pool's rules)."""
    return new_figure(w, h, nrows, ncols, reuse=True, **kw)


def encode_png(fig: MplFigure) -> bytes:
    """The figure drawn once on its Agg canvas, as an indexed-colour PNG.

    The canvas is encoded directly (``savefig`` would draw the figure again) and reduced to
    at most ``PNG_COLOURS`` colours: line art on white loses nothing visible (every source's
    colour stays in the palette), and the PNG is a third of the size of the RGBA one (the
    page embeds every figure) and faster to compress; 64 rather than 256 colours merge the
    anti-aliasing shades and make the PNG another 11-13 % smaller.
    """
    canvas = fig.canvas
    canvas.draw()
    rgb = Image.frombuffer("RGBA", canvas.get_width_height(), canvas.buffer_rgba(), "raw", "RGBA", 0, 1)
    rgb = rgb.convert("RGB")
    indexed = rgb.quantize(PNG_COLOURS, method=Image.Quantize.FASTOCTREE)
    # The octree averages each bucket, so the background would come out light grey: give the
    # background's entry the exact face colour back (the corner pixel is always background).
    palette = indexed.getpalette()
    k = indexed.getpixel((0, 0))
    palette[3 * k: 3 * k + 3] = rgb.getpixel((0, 0))
    indexed.putpalette(palette)
    buf = io.BytesIO()
    indexed.save(buf, format="png", compress_level=6)
    figure_pool.release(fig)
    return buf.getvalue()


def report_style(fn):
    """Run a drawing function under the report's rcParams."""
    @functools.wraps(fn)
    def wrapper(*a, **kw):
        with matplotlib.rc_context(RC):
            return fn(*a, **kw)
    return wrapper


GC_GEN0_THRESHOLD = 50_000     # while drawing (Python's default: 700)
_gc_lock = threading.Lock()
_gc_depth = 0
_gc_saved: tuple[int, ...] = ()


@contextlib.contextmanager
def fewer_collections():
    """Python's cyclic garbage collector runs less often inside (a gen-0 threshold of
    ``GC_GEN0_THRESHOLD`` allocations); the old thresholds come back when the outermost
    of nested or concurrent uses ends.

    Why: matplotlib allocates tens of thousands of short-lived objects per figure and
    keeps the pooled figures' hundreds of thousands alive, so the default threshold
    triggers collections that traverse them again and again: 5-10 % of a run report's
    drawing time (``fusionctl bench report``). Garbage is still collected.
    """
    global _gc_depth, _gc_saved
    with _gc_lock:
        if _gc_depth == 0:
            _gc_saved = gc.get_threshold()
            gc.set_threshold(max(GC_GEN0_THRESHOLD, _gc_saved[0]), *_gc_saved[1:])
        _gc_depth += 1
    try:
        yield
    finally:
        with _gc_lock:
            _gc_depth -= 1
            if _gc_depth == 0:
                gc.set_threshold(*_gc_saved)


def column_points(fig: MplFigure, ax) -> int:
    """Points a time-series line needs on ``ax``: a minimum and a maximum per pixel column
    (``analysis.minmax_indices``), so decimating to it changes nothing visible."""
    return max(2, 2 * round(ax.get_position().width * fig.get_figwidth() * DPI))


DENSE_LINE_ZORDER = 1.99   # above the bands and spans (zorder 1), below lines added after the series (2)


def draw_dense_lines(series: dict) -> None:
    """Draw time series as one image per axes of the axes' own pixels: per pixel column, each
    series covers the rows its polyline passes through there, one pixel wide, in the series'
    colour (a later series over an earlier one); ``series`` maps an axes to its
    [(t, y, colour)]. Call it after every other artist of those axes is added: the series
    count in the axes' limits like lines, the limits are then fixed and the image made for them.

    Why not lines: a series decimated to a minimum and a maximum per pixel column is vertical
    strokes a pixel apart, and Agg stroking 42 of them cost a third of an error figure's CPU;
    the image covers the same places, a pixel wide (the strokes, without anti-aliasing, were
    one to two pixels wide).
    """
    for ax, lines in series.items():
        for t, y, _ in lines:
            ok = np.isfinite(t) & np.isfinite(y)
            if ok.any():
                ax.update_datalim([(t[ok].min(), y[ok].min()), (t[ok].max(), y[ok].max())])
    for ax in series:
        ax.autoscale_view()
    for ax in series:
        ax.set_xlim(ax.get_xlim())
        ax.set_ylim(ax.get_ylim())
    for ax, lines in series.items():
        box = ax.get_window_extent()
        x0, y0 = int(np.floor(box.x0)), int(np.floor(box.y0))
        width, height = int(np.ceil(box.x1)) - x0, int(np.ceil(box.y1)) - y0
        top = np.zeros((height, width), dtype=np.uint8)      # 1 + the series on top; 0: none
        rows = np.arange(height, dtype=np.int64)[:, None]
        for k, (t, y, _) in enumerate(lines):
            px = ax.transData.transform(np.column_stack([t, y]))
            lo, hi = analysis.polyline_column_spans(px[:, 0] - x0, px[:, 1] - y0, width)
            top[(rows >= lo) & (rows <= hi)] = k + 1
        palette = np.zeros((len(lines) + 1, 4), dtype=np.uint8)
        palette[1:] = np.round(to_rgba_array([c for _, _, c in lines]) * 255)
        ax.add_artist(PixelImage(palette[top], x0, y0, zorder=DENSE_LINE_ZORDER))


class PixelImage(Artist):
    """An RGBA image (uint8, its first row the bottom one) drawn as it is with its bottom left
    corner at whole pixel (``x0``, ``y0``) from the canvas's bottom left: no resampling,
    clipped like the axes' other artists."""

    def __init__(self, rgba: np.ndarray, x0: int, y0: int, **kw):
        super().__init__()
        self._rgba, self._x0, self._y0 = rgba, x0, y0
        self.set(**kw)

    def draw(self, renderer):
        if not self.get_visible():
            return
        gc = renderer.new_gc()
        self._set_gc_clip(gc)
        renderer.draw_image(gc, self._x0, self._y0, self._rgba)
        gc.restore()
        self.stale = False


def break_at_gaps(t: np.ndarray, *ys: np.ndarray):
    """Insert NaN where samples are missing (gap > 3 median steps) so lines do not bridge gaps."""
    t = np.asarray(t, dtype=float)
    if len(t) < 3:
        return (t, *ys)
    dt = np.diff(t)
    gap = np.flatnonzero(dt > 3 * np.median(dt))
    if len(gap) == 0:
        return (t, *ys)
    t2 = np.insert(t, gap + 1, np.nan)
    return (t2, *(np.insert(np.asarray(y, dtype=float), gap + 1, np.nan, axis=0) for y in ys))


METRIC_TITLE = {"rmse_m": "RMSE", "maxae_m": "maxAE", "std_m": "Std", "mean_m": "mean"}


def outlier_cap(per_bar_max: list[float]) -> float | None:
    """A y-limit that keeps small bars readable when some estimators dwarf the rest (FK's
    millimetre kinematic error beside micrometre fusion errors): 2.2 x the tallest of the
    rest, when the next taller is more than 6 x that; None when nothing stands out.
    ``per_bar_max`` is the tallest bar of each estimator."""
    vals = sorted(v for v in per_bar_max if np.isfinite(v) and v > 0)
    if len(vals) < 2 or vals[-1] <= 6 * vals[-2]:
        return None
    i = len(vals) - 1
    while i > 0 and vals[i] > 6 * vals[i - 1]:
        i -= 1
    return 2.2 * vals[i] if i < len(vals) - 1 else None


def bar_panel(ax, names, labels, axes_names, values, spread=None, points=None) -> list:
    """Grouped bars: one group per axis, one bar per estimator; values in µm. Bars beyond the
    outlier cap are cut at the cap, hatched, and labelled with their value. Returns legend
    handles (plain colour patches, whatever the hatching)."""
    n = len(names)
    width = 0.8 / max(n, 1)
    tops = []  # the tallest bar of each estimator
    for k in range(n):
        t = [values[k][a] + ((spread[k].get(a) or 0.0) if spread is not None else 0.0)
             for a in axes_names if values[k].get(a) is not None]
        tops.append(max(t) if t else np.nan)
    cap = outlier_cap(tops)
    top = 0.0
    for k, name in enumerate(names):
        xs = np.arange(len(axes_names)) + (k - (n - 1) / 2) * width
        v = np.array([values[k][a] if values[k].get(a) is not None else np.nan for a in axes_names])
        err = None
        if spread is not None and any(spread[k].get(a) is not None for a in axes_names):
            err = np.array([spread[k].get(a) if spread[k].get(a) is not None else 0.0 for a in axes_names])
        shown = np.minimum(v, cap) if cap is not None else v
        cut = (v > cap) if cap is not None else np.zeros(len(v), dtype=bool)
        bars = ax.bar(xs, shown, width * 0.92, color=colour(name),
                      yerr=np.where(cut, 0.0, err) if err is not None else None,
                      capsize=2.5 if err is not None else 0, error_kw={"lw": 0.8, "ecolor": "#333"})
        for b, c in zip(bars, cut):
            if c:
                b.set_hatch("///")
                b.set_edgecolor("white")
        if points is not None:
            for x, a, c in zip(xs, axes_names, cut):
                pts = [p for p in (points[k].get(a) or []) if not c]
                ax.plot(np.full(len(pts), x), pts, ls="none", marker="o", ms=2.6, mfc="white",
                        mec="#222222", mew=0.6, zorder=5)
                top = max([top] + list(pts))
        for i, (b, val) in enumerate(zip(bars, v)):
            if np.isfinite(val):
                hi = shown[i] + (err[i] if err is not None and not cut[i] else 0.0)
                text = f"{val:.0f}" if val >= 10 else f"{val:.1f}"
                ax.annotate(text + (" ↑" if cut[i] else ""), (b.get_x() + b.get_width() / 2, hi),
                            textcoords="offset points", xytext=(0, 2), ha="center", fontsize=6.5,
                            fontweight="bold" if cut[i] else "normal", annotation_clip=False)
                top = max(top, hi)
    ax.set_xticks(np.arange(len(axes_names)), [a if a != "3d" else "3-D" for a in axes_names])
    ax.set_ylim(0, top * 1.15 if top > 0 else 1)
    ax.grid(axis="x", visible=False)
    if cap is not None:
        ax.text(0.99, 0.99, "hatched bars are cut; their value is printed", transform=ax.transAxes,
                ha="right", va="top", fontsize=6.5, color="#555555")
    return [Patch(facecolor=colour(nm), label=safe_label(lb)) for nm, lb in zip(names, labels)]
