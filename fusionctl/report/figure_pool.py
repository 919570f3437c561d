"""Matplotlib figures built once per process and reused: the axes grid, its ticks and the
Agg renderer survive from one drawing to the next; only the data artists are replaced.

Why: most of a run figure's CPU time is not its data but matplotlib's furniture. A fresh
figure creates its Axes (about 5 ms each), then every draw creates the Tick objects it
needs (each two lines, a grid line and two texts; about 1 ms each, 600 per run report)
and measures every label's text again on a new renderer. A reused figure keeps its Tick
objects, its renderer and the renderer's text-metrics cache. The run report draws the
same nine layouts for every run of a campaign (and two of them twice per run), so from
the second figure of a layout on it pays for the data only.

``acquire`` returns a figure in the state a fresh ``drawing.new_figure`` would give it,
as far as the report's drawing functions can tell: no artists, no legends, titles and
axis labels empty, linear scales with the default locators and formatters, limits (0, 1)
autoscaled, aspect auto, grid as the rcParams say, property cycles restarted.
``release`` (called by ``drawing.encode_png`` once the PNG is made) hands it back.
The PNGs are byte-identical to those of fresh figures (checked by
tests/stages/test_report_reuse.py and docs/report.md's measurements).

Rules for a pooled figure: draw only through Axes methods that add artists, set titles,
labels, limits, ticks (``set_xticks``), aspect, y-scale, grid, and figure legends; no
colorbars, no new axes, no ``tick_params``, no ``subplots_adjust`` (those change what the
reset does not restore). ``pose_figures`` and ``campaign_figures`` use fresh figures.

One pool per thread; at most ``MAX_FIGURES`` idle figures are kept (the least recently
used is dropped). ``FUSIONCTL_REPORT_REUSE=0`` turns reuse off (every figure fresh).
"""

from __future__ import annotations

import os
import threading
from collections import OrderedDict

import matplotlib as mpl
from matplotlib.axes._base import _process_plot_var_args
from matplotlib.transforms import Bbox

MAX_FIGURES = 16
_local = threading.local()


def enabled() -> bool:
    return os.environ.get("FUSIONCTL_REPORT_REUSE", "1") not in ("0", "false", "no", "")


def _pool() -> OrderedDict:
    pool = getattr(_local, "pool", None)
    if pool is None:
        pool = _local.pool = OrderedDict()
    return pool


def clear() -> None:
    """Drop every idle figure of this thread's pool (the next figures are built fresh)."""
    _pool().clear()


def idle() -> int:
    """Idle figures in this thread's pool."""
    return sum(len(v) for v in _pool().values())


def acquire(key):
    """An idle figure of layout ``key``, reset, as (fig, axes); None when there is none."""
    pool = _pool()
    free = pool.get(key)
    if not free:
        return None
    fig, axes = free.pop()
    if not free:
        del pool[key]
    _reset(fig)
    return fig, axes


def register(fig, axes, key) -> None:
    """Mark a fresh figure as reusable under ``key`` (``release`` then pools it)."""
    fig._fusionctl_pool = (key, axes)


def release(fig) -> None:
    """Hand a drawn figure back to the pool (figures not made by ``acquire``/``register``: no-op)."""
    entry = getattr(fig, "_fusionctl_pool", None)
    if entry is None or not enabled():
        return
    key, axes = entry
    pool = _pool()
    pool.setdefault(key, []).append((fig, axes))
    pool.move_to_end(key)
    while idle() > MAX_FIGURES:
        oldest = next(iter(pool))
        pool[oldest].pop(0)
        if not pool[oldest]:
            del pool[oldest]


def _reset(fig) -> None:
    """Put a drawn figure back into the state of a fresh one (see the module's docstring).
    Must run under the rcParams the figure was made with (the formatters read them)."""
    rc = mpl.rcParams
    for name in ("legends", "texts", "artists", "lines", "patches", "images"):
        getattr(fig, name).clear()
    for ax in fig.axes:
        old, ax._children = ax._children, []
        for child in old:
            child._remove_method = None
            child.axes = None
        old.clear()
        ax._mouseover_set = type(ax._mouseover_set)()
        ax.containers = []
        ax.legend_ = None
        ax.child_axes = []
        ax._get_lines = _process_plot_var_args()
        ax._get_patches_for_fill = _process_plot_var_args("Polygon")
        for title in (ax.title, ax._left_title, ax._right_title):
            title.set_text("")
        ax.xaxis.label.set_text("")
        ax.yaxis.label.set_text("")
        ax._xmargin, ax._ymargin = rc["axes.xmargin"], rc["axes.ymargin"]
        ax._tight = None
        ax._use_sticky_edges = True
        # scales: back to linear with fresh default locators and formatters (set_xticks'
        # FixedLocator and FixedFormatter, the log scale's, go)
        # (skipped where nothing changed them: new locators cost a fifth of the reset)
        rescaled = False
        for axis in (ax.xaxis, ax.yaxis):
            if axis.get_scale() != "linear":
                axis._set_axes_scale("linear")
                rescaled = True
            if rescaled or not (axis.isDefault_majloc and axis.isDefault_majfmt
                                and axis.isDefault_minloc and axis.isDefault_minfmt):
                axis._set_scale("linear")
                rescaled = True
        if rescaled:
            ax._update_transScale()
        # the grid as a fresh Axes sets it (grid(False), then the rcParams'); only where a
        # drawing changed it (metric bars turn the x grid off), as it touches every tick
        grid_on = rc["axes.grid"] and rc["axes.grid.which"] in ("both", "major")
        if any(axis._major_tick_kw.get("gridOn") != grid_on or axis._minor_tick_kw.get("gridOn", False)
               for axis in (ax.xaxis, ax.yaxis)):
            ax.grid(False)
            ax.grid(rc["axes.grid"], which=rc["axes.grid.which"], axis=rc["axes.grid.axis"])
        ax.set_aspect("auto", adjustable="box")
        ax._set_position(ax.get_position(original=True), which="active")
    for ax in fig.axes:     # limits last: shared axes pass theirs on to each other
        ax.dataLim = Bbox.null()
        ax.ignore_existing_data_limits = True
        ax.xaxis._set_lim(0, 1, auto=True)
        ax.yaxis._set_lim(0, 1, auto=True)
        ax.stale = True
    fig.stale = True
