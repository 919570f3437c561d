"""The run report's figures: the path in the base plane, the paper's Figs. 4-9 (corner
zoom, FK/RPD/tracker, ISO detail, metric bars), errors over time, NIS and the sensor streams.

Each function returns a ``Figure`` (PNG bytes, caption) or one with ``png=None`` and the
``reason`` it could not be drawn, which the page shows instead. Positions are plotted in
mm in the robot base frame, errors in µm, times in s since the first robot sample.
"""

from __future__ import annotations

import matplotlib
import numpy as np
from matplotlib.figure import Figure as MplFigure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch
from matplotlib.ticker import NullLocator

from fusionctl.report import analysis
from fusionctl.report.drawing import (
    METRIC_TITLE, Figure, bar_panel, break_at_gaps, column_points, draw_dense_lines, encode_png,
    fewer_collections, pooled_figure, report_style, safe_label,
)
from fusionctl.report.model import RunData, Trace, colour, estimator_family, estimator_order

# Time series decimated to a minimum and a maximum per pixel column (errors over time, the
# streams) are drawn as pixel images without anti-aliasing (drawing.draw_dense_lines): they
# are vertical strokes a pixel apart, so smoothing their edges showed nothing, while its
# blended shades were most of a noisy series' PNG bytes (issue #17's 600 KB page). Paths in
# space keep it.
MAX_LINE_POINTS = 3000    # per line: ~3 per pixel of a 10 in figure (min/max kept where it matters)
VERTEX_GAP_M = 0.5e-3  # Fig. 9 detail: left out on either side of an interior waypoint
ARROW = "#e0201b"  # the paper marks the direction of motion with a red arrow
NIS_BAND = "#2ca02c"  # what a consistent filter's NIS mean stays in


def _style(tr: Trace) -> dict:
    if tr.kind == "tracker":
        return {"color": colour("tracker"), "lw": 1.5, "zorder": 3}
    if tr.kind == "truth":
        return {"color": colour("truth"), "lw": 1.1, "ls": (0, (4, 2)), "zorder": 2}
    if tr.kind == "command":
        return {"color": colour("command"), "lw": 0.9, "ls": (0, (1, 1.5)), "zorder": 1}
    return {"color": tr.colour, "lw": 1.0, "zorder": 4}


def _xy_mm(tr: Trace, mask: np.ndarray | None = None, max_points: int = MAX_LINE_POINTS):
    xyz = tr.xyz if mask is None else tr.xyz[mask]
    t = tr.t if mask is None else tr.t[mask]
    sl = analysis.decimate(len(t), max_points)
    t, xyz = break_at_gaps(t[sl], xyz[sl])
    return xyz[:, 0] * 1e3, xyz[:, 1] * 1e3


def _arrow(ax, p_from: np.ndarray, p_to: np.ndarray) -> None:
    """A red arrow (mm coordinates) marking the direction of motion, as in the paper."""
    ax.annotate("", xy=tuple(p_to), xytext=tuple(p_from), zorder=6,
                arrowprops={"arrowstyle": "-|>,head_width=0.35,head_length=0.7", "color": ARROW, "lw": 1.8})


def _path_traces(data: RunData, kinds=("command", "truth", "tracker", "estimate"),
                 names: set[str] | None = None) -> list[Trace]:
    out = []
    for kind in kinds:
        if kind == "estimate":
            out += [t for t in data.estimate_traces() if names is None or t.name in names]
        elif kind in data.traces and (names is None or kind in names):
            out.append(data.traces[kind])
    return out


def _reference(data: RunData) -> Trace | None:
    """The path corners and directions are taken from: tracker, else truth, else the first estimate."""
    for k in ("tracker", "truth"):
        if k in data.traces:
            return data.traces[k]
    est = data.estimate_traces()
    return est[0] if est else None


def _start_arrow(ax, data: RunData, extent_mm: float) -> None:
    if data.waypoints is not None and len(data.waypoints) >= 2:
        w = data.waypoints[:, :2] * 1e3
        k = next((i for i in range(1, len(w)) if np.linalg.norm(w[i] - w[0]) > 1e-6), None)
        if k is None:
            return
        d = (w[k] - w[0]) / np.linalg.norm(w[k] - w[0])
        mid = w[0] + 0.35 * (w[k] - w[0])
        n = np.array([-d[1], d[0]]) * 0.04 * extent_mm
        _arrow(ax, mid + n, mid + n + d * 0.12 * extent_mm)
        return
    ref = _reference(data)
    if ref is None:
        return
    xy = ref.xyz[np.all(np.isfinite(ref.xyz), axis=1), :2] * 1e3
    if len(xy) < 3:
        return
    moved = np.flatnonzero(np.linalg.norm(xy - xy[0], axis=1) > 0.1 * extent_mm)
    if len(moved) == 0:
        return
    j = moved[0]
    d = xy[j] - xy[0]
    d /= np.linalg.norm(d)
    n = np.array([-d[1], d[0]]) * 0.04 * extent_mm
    _arrow(ax, xy[j] + n - d * 0.06 * extent_mm, xy[j] + n + d * 0.06 * extent_mm)


def _extent_mm(traces: list[Trace]) -> float:
    pts = np.vstack([t.xyz[:, :2] for t in traces]) * 1e3
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if len(pts) == 0:
        return 1.0
    return float(max(np.ptp(pts[:, 0]), np.ptp(pts[:, 1]), 1e-3))


@report_style
def xy_overlay(data: RunData) -> Figure:
    """Every source's path in the base xy-plane."""
    meta = Figure("xy", "Path in the base xy-plane: tracker and every estimator")
    traces = _path_traces(data)
    if not traces:
        meta.reason = "No path to draw: the run has no estimates, no tracker and no truth."
        return meta
    fig, ax = _plan_view(data, traces)
    meta.png = _plan_view_png(fig, ax)
    meta.caption = ("Tool centre point in the robot base frame. The tracker measures the reflector "
                    "(SMR); it is mapped to the TCP with registration.json and the tool orientation. "
                    "The red arrow shows the direction of motion.")
    return meta


def _plan_view(data, traces):
    """A pooled figure with ``traces`` drawn in the base xy-plane (mm) and the start arrow."""
    fig, ax = pooled_figure(7.6, 5.6, margins=(0.8, 1.9, 0.2, 0.55))
    ax = ax[0, 0]
    for tr in traces:
        x, y = _xy_mm(tr)
        ax.plot(x, y, label=safe_label(tr.label), **_style(tr))
    _start_arrow(ax, data, _extent_mm(traces))
    return fig, ax


def _plan_view_png(fig: MplFigure, ax) -> bytes:
    """The PNG of a path drawn in the base xy-plane: equal scales, mm labels, legend outside."""
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x in base (mm)")
    ax.set_ylabel("y in base (mm)")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return encode_png(fig)


def _corner(data: RunData) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(corner xy, incoming direction, outgoing direction) in m, closest to a 90° turn."""
    if data.waypoints is not None and len(data.waypoints) >= 3:
        w = data.waypoints[:, :2]
        k = analysis.pick_corner(w)
        if k is not None:
            keep = np.concatenate([[True], np.linalg.norm(np.diff(w, axis=0), axis=1) > 1e-9])
            idx = np.flatnonzero(keep)
            pos = int(np.searchsorted(idx, k))
            prev = w[idx[pos - 1]] if pos > 0 else w[idx[-2]]
            nxt = w[idx[pos + 1]] if pos + 1 < len(idx) else w[idx[1]]
            return w[k], w[k] - prev, nxt - w[k]
    ref = _reference(data)
    if ref is None:
        return None
    cands = analysis.corners_from_path(ref.xyz)
    if len(cands) == 0:
        return None
    c = cands[np.argmin(np.abs(cands[:, 2] - 90.0))]
    xy = ref.xyz[:, :2]
    ok = np.all(np.isfinite(xy), axis=1)
    i = np.flatnonzero(ok)[np.argmin(np.linalg.norm(xy[ok] - c[:2], axis=1))]
    j0 = max(0, i - 1)
    while j0 > 0 and (not ok[j0] or np.linalg.norm(xy[j0] - c[:2]) < 3e-3):
        j0 -= 1
    j1 = min(len(xy) - 1, i + 1)
    while j1 < len(xy) - 1 and (not ok[j1] or np.linalg.norm(xy[j1] - c[:2]) < 3e-3):
        j1 += 1
    return c[:2], c[:2] - xy[j0], xy[j1] - c[:2]


@report_style
def corner_zoom(data: RunData) -> Figure:
    """The paper's Fig. 5: every source near the corner closest to 90°."""
    meta = Figure("corner", "Zoom at a corner (the paper's Fig. 5)")
    found = _corner(data)
    traces = _path_traces(data, kinds=("command", "truth", "tracker", "estimate"))
    if found is None or not traces:
        meta.reason = "No corner found: the path has no turn of 20° or more."
        return meta
    c, d_in, d_out = found
    # half-width of the view: every estimator's distance from the reference at the corner time
    ref = _reference(data)
    ok = np.all(np.isfinite(ref.xyz[:, :2]), axis=1)
    tc = ref.t[ok][np.argmin(np.linalg.norm(ref.xyz[ok, :2] - c, axis=1))]
    dists = []
    for tr in traces:
        if tr.kind != "estimate":
            continue
        p = analysis.interp_xyz(tr.t, tr.xyz, np.array([tc]))[0, :2]
        if np.all(np.isfinite(p)):
            dists.append(float(np.linalg.norm(p - c)))
    wide = float(np.clip(1.4 * max(dists + [0.0]), 0.3e-3, 6e-3))
    tight = float(np.clip(3.0 * sorted(dists)[len(dists) // 2] if dists else 0.2e-3, 0.12e-3, 1e-3))
    panels = [wide] if wide < 2.5 * tight else [wide, tight]
    fig, axes = pooled_figure(4.3 * len(panels) + 2.0, 4.6, 1, len(panels), margins=(0.8, 1.95, 0.35, 0.55),
                     wspace=0.35)
    handles: dict[str, object] = {}
    for ax, h in zip(axes[0], panels):
        box = 3 * h
        for tr in traces:
            finite = np.all(np.isfinite(tr.xyz[:, :2]), axis=1)
            # standstill samples are left out: their noise would hide the corner's shape
            m = (np.all(np.abs(tr.xyz[:, :2] - c) < box, axis=1) & _moving(data, tr.t)) | ~finite
            if not (m & finite).any():
                continue
            x, y = _xy_mm(tr, m, max_points=20000)
            (line,) = ax.plot(x, y, label=safe_label(tr.label), **{**_style(tr), "lw": _style(tr)["lw"] + 0.3})
            handles.setdefault(line.get_label(), line)
        cm = c * 1e3
        (mark,) = ax.plot([cm[0]], [cm[1]], marker="+", color="#444444", ms=9, mew=1.2, zorder=5, ls="none",
                          label="commanded corner" if data.waypoints is not None else "corner")
        handles.setdefault(mark.get_label(), mark)
        u = d_in / (np.linalg.norm(d_in) or 1.0)
        nrm = np.array([-u[1], u[0]])
        if np.dot(nrm, d_out) > 0:  # put the arrow on the side the path does not turn to
            nrm = -nrm
        hm = h * 1e3
        _arrow(ax, cm - u * 0.85 * hm + nrm * 0.3 * hm, cm - u * 0.4 * hm + nrm * 0.3 * hm)
        ax.set_xlim(cm[0] - hm, cm[0] + hm)
        ax.set_ylim(cm[1] - hm, cm[1] + hm)
        ax.set_aspect("equal", adjustable="box")
        ax.set_xlabel("x in base (mm)")
        ax.set_ylabel("y in base (mm)")
        ax.set_title(f"±{hm:.2f} mm around the corner")
    axes[0, -1].legend(list(handles.values()), list(handles), loc="upper left", bbox_to_anchor=(1.02, 1.0))
    meta.png = encode_png(fig)
    turn = np.degrees(np.arccos(np.clip(np.dot(d_in, d_out) / (np.linalg.norm(d_in) * np.linalg.norm(d_out)
                                                                 or 1.0), -1, 1)))
    meta.caption = (f"The corner at ({c[0] * 1e3:.1f}, {c[1] * 1e3:.1f}) mm where the path turns by "
                    f"{turn:.0f}°. The red arrow shows the direction of motion into the corner."
                    + (" The right panel zooms further to show the path shape." if len(panels) > 1 else ""))
    return meta


def _plugin_family(data: RunData, name: str) -> str:
    """The built-in estimator an estimate comes from: its plugin name in the metadata
    (``fk-nominal`` is the fk plugin), else the family of its label (``fk-cal`` -> fk)."""
    info = data.estimators.get(name)
    est = (info.meta.get("estimator") if info is not None and isinstance(info.meta, dict) else None) or {}
    plugin = est.get("name") if isinstance(est, dict) else None
    if isinstance(plugin, str) and plugin:
        return plugin
    return estimator_family(name) or name


@report_style
def fk_rpd_tracker(data: RunData) -> Figure:
    """The paper's Fig. 6: tracker, RPD and FK over the whole path."""
    meta = Figure("fk_rpd", "FK, RPD and tracker over the whole path (the paper's Fig. 6)")
    families = {n: _plugin_family(data, n) for n in data.estimators}
    names = {"tracker"} | {n for n, fam in families.items() if fam in ("rpd", "fk")}
    traces = _path_traces(data, kinds=("tracker", "estimate"), names=names)
    have = {t.name for t in traces}
    if not (have - {"tracker"}) or len(traces) < 2:
        meta.reason = ("Needs the tracker and at least one rpd or fk estimate (any label) "
                       f"(this run has: {', '.join(sorted(have | set(data.estimators))) or 'none of them'}).")
        return meta
    fig, ax = _plan_view(data, traces)
    lines = []
    for tr in traces:
        if tr.kind != "estimate":
            continue
        axes = data.metrics.get("estimators", {}).get(tr.name, {}).get("axes", {})
        if "x" in axes and "y" in axes and axes["x"].get("mean_m") is not None:
            lines.append(f"{tr.name} − tracker, mean: x {axes['x']['mean_m'] * 1e6:+.0f} µm, "
                         f"y {axes['y']['mean_m'] * 1e6:+.0f} µm")
    if lines:
        ax.text(0.01, 0.01, "\n".join(lines), transform=ax.transAxes, fontsize=8, va="bottom",
                bbox={"boxstyle": "round,pad=0.3", "fc": "white", "ec": "#cccccc"})
    meta.png = _plan_view_png(fig, ax)
    meta.sources = tuple(tr.name for tr in traces)
    meta.caption = ("Forward kinematics of the encoder angles with the run's robot model (FK), the "
                    "controller's own TCP (RPD) and the tracker. A constant displacement of FK is "
                    "a kinematic-model error (the paper's finding).")
    return meta


@report_style
def iso_detail(data: RunData, first: int = 28, last: int = 31) -> Figure:
    """The paper's Fig. 9: the ISO contour between waypoints 28 and 31."""
    meta = Figure("iso_detail", f"ISO contour between waypoints {first} and {last} (the paper's Fig. 9)")
    path = str(data.run_toml.get("path", ""))
    if path != "iso":
        meta.reason = f"Drawn for the ISO path only (this run's path is '{path}')."
        return meta
    w = data.waypoints
    if w is None or len(w) < last:
        meta.reason = (f"The ISO path's waypoints are not known (needs at least {last}; "
                       "truth.parquet metadata or fusionctl.core.paths provides them).")
        return meta
    segs = set(range(first - 1, last - 1))  # 1-based waypoint k is index k-1; segment k-1 -> k
    traces = _path_traces(data, kinds=("truth", "tracker", "estimate"))
    fig, axes = pooled_figure(10.5, 4.4, 1, 2, margins=(0.8, 1.6, 0.3, 0.55), wspace=0.3, width_ratios=[1, 1.6])
    axl, axr = axes[0]
    wl = w[first - 1:last, :2] * 1e3
    axl.plot(wl[:, 0], wl[:, 1], color=colour("command"), lw=0.9, ls=(0, (1, 1.5)), label="commanded")
    for k, p in zip(range(first, last + 1), wl):
        axl.annotate(str(k), p, textcoords="offset points", xytext=(4, 4), fontsize=7, color="#555555")
    s_edges = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(w[:, :2], axis=0), axis=1))])
    # the pass through the section: the longest stretch of time the reference spends on it
    # (other parts of the path, e.g. the run-in, can come as close to its waypoints)
    # The pass through the section: the longest stretch of time the reference (truth, else
    # tracker, else the first estimate) spends on it; other parts of the path (the run-in)
    # can come as close to its waypoints. Every source is then measured against the
    # segment the reference is on at the same time: a source with a constant offset would
    # otherwise flip to the neighbouring segment before the vertex.
    ref_t = ref_seg = None
    for tr in traces:
        ok = np.all(np.isfinite(tr.xyz[:, :2]), axis=1)
        if ok.sum() < 2:
            continue
        _, cross, seg = analysis.cross_track(tr.xyz[ok, :2], w[:, :2])
        on = (np.isin(seg, list(segs)) & (np.abs(cross) < 2e-3)).astype(int)
        edges = np.flatnonzero(np.diff(np.concatenate([[0], on, [0]]))).reshape(-1, 2)
        if len(edges):
            a, b = max(edges, key=lambda e: tr.t[ok][e[1] - 1] - tr.t[ok][e[0]])
            ref_t, ref_seg = tr.t[ok][a:b], seg[a:b]
            break
    drawn = False
    for tr in traces if ref_t is not None else []:
        ok = np.all(np.isfinite(tr.xyz[:, :2]), axis=1) & (tr.t >= ref_t[0]) & (tr.t <= ref_t[-1])
        if ok.sum() < 2:
            continue
        t = tr.t[ok]
        seg = ref_seg[np.clip(np.searchsorted(ref_t, t), 0, len(ref_t) - 1)]
        s, cross = analysis.cross_track_on(tr.xyz[ok, :2], w[:, :2], seg)
        drawn = True
        st = _style(tr)
        tt, xyz = break_at_gaps(t, tr.xyz[ok])
        axl.plot(xyz[:, 0] * 1e3, xyz[:, 1] * 1e3, label=safe_label(tr.label), **st)
        c = cross.copy()
        for k in np.unique(seg):   # per segment: a constant offset would show as steps
            c[seg == k] -= np.median(c[seg == k])
        for k in range(first + 1, last):   # "across the path" is undefined at a vertex
            c[np.abs(s - s_edges[k - 1]) < VERTEX_GAP_M] = np.nan
        tt, ss, cc = break_at_gaps(t, s, c)
        axr.plot(ss * 1e3, cc * 1e6, label=safe_label(tr.label), **{**st, "lw": st["lw"] * 0.9})
    if not drawn:
        meta.reason = f"No source passes between waypoints {first} and {last}."
        return meta
    for k in range(first, last + 1):
        axr.axvline(s_edges[k - 1] * 1e3, color="#999999", lw=0.7, ls=":")
        axr.annotate(str(k), (s_edges[k - 1] * 1e3, 1.0), xycoords=("data", "axes fraction"),
                     textcoords="offset points", xytext=(2, -10), fontsize=7, color="#555555")
    d = wl[1] - wl[0]
    if np.linalg.norm(d) > 0:
        u = d / np.linalg.norm(d)
        ext = max(np.ptp(wl[:, 0]), np.ptp(wl[:, 1]), 1.0)
        nrm = np.array([-u[1], u[0]]) * 0.06 * ext
        _arrow(axl, wl[0] + 0.25 * d + nrm, wl[0] + 0.25 * d + nrm + u * 0.15 * ext)
    axl.set_aspect("equal", adjustable="datalim")
    axl.set_xlabel("x in base (mm)")
    axl.set_ylabel("y in base (mm)")
    axr.set_xlabel("distance along the commanded path (mm)")
    axr.set_ylabel("deviation across the path, median removed (µm)")
    axr.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0))
    meta.png = encode_png(fig)
    meta.caption = ("Left: the section in the base plane with the waypoint numbers. Right: each "
                    "source's signed deviation across the commanded path (+ = left of the direction "
                    "of motion) minus its median on each segment, so that overshoot and the "
                    "oscillation after direction changes show; a constant offset (FK's kinematic "
                    "error) is visible in the left panel and in the metrics, not here. Within "
                    f"{VERTEX_GAP_M * 1e3:.1f} mm of waypoints {first + 1}–{last - 1}, where "
                    "'across the path' is undefined, nothing is drawn.")
    return meta


def _moving(data: RunData, t: np.ndarray) -> np.ndarray:
    """True at the times outside the run's standstill intervals."""
    m = np.ones(len(t), dtype=bool)
    for a, b in data.standstill:
        m &= ~((t >= a) & (t <= b))
    return m


def _shade_standstill(ax, data: RunData) -> None:
    for a, b in data.standstill:
        ax.axvspan(a, b, color="#000000", alpha=0.05, lw=0)


@report_style
def errors_over_time(data: RunData, ref: str) -> Figure:
    """Error per axis over time against ``ref`` ("tracker" or "truth"); raw and mean-removed."""
    title = f"Error over time per axis against the {ref}"
    meta = Figure(f"errors_{ref}", title)
    series = data.errors.get(ref, {})
    if not series:
        meta.reason = (f"No {ref} to compare with." if ref not in data.traces else
                       f"No estimate overlaps the {ref} in time.")
        return meta
    fig, axes = pooled_figure(10.5, 6.6, 3, 2, margins=(0.8, 0.2, 0.35, 0.9), wspace=0.22, hspace=0.15, sharex=True)
    columns = column_points(fig, axes[0, 0])
    lines = {ax: [] for ax in axes.flat}
    handles = []
    for name, es in series.items():
        mean = np.nanmean(es.e, axis=0)
        handles.append(Line2D([], [], color=colour(name), lw=0.7, label=safe_label(data.traces[name].label)))
        for i, ax_name in enumerate("xyz"):
            keep = analysis.minmax_indices(es.e[:, i], columns)   # the extremes stay visible
            t, e = break_at_gaps(es.t[keep], es.e[keep, i])
            for j, offset in enumerate((0.0, mean[i])):
                lines[axes[i, j]].append((t, (e - offset) * 1e6, colour(name)))
            if es.sigma is not None:
                sl = analysis.decimate(len(es.t), columns)
                ts, sig = break_at_gaps(es.t[sl], es.sigma[sl, i])
                axes[i, 1].fill_between(ts, -2 * sig * 1e6, 2 * sig * 1e6, color=colour(name), alpha=0.12, lw=0)
    for i, ax_name in enumerate("xyz"):
        for j in range(2):
            ax = axes[i, j]
            _shade_standstill(ax, data)
            ax.axhline(0, color="#555555", lw=0.6)
            ax.set_ylabel(f"{ax_name} error (µm)")
    draw_dense_lines(lines)
    axes[0, 0].set_title(f"estimate − {ref}")
    axes[0, 1].set_title("minus its mean (what Std measures); band: ±2σ of the estimate")
    axes[2, 0].set_xlabel("time since the first robot sample (s)")
    axes[2, 1].set_xlabel("time since the first robot sample (s)")
    fig.legend(handles=handles, loc="lower center", ncol=min(6, len(series)),
               bbox_to_anchor=(0.5, 0.0))
    meta.png = encode_png(fig)
    meta.caption = (f"Estimate minus {ref} at the {ref}'s samples (the estimate is interpolated "
                    "linearly in time), per axis of the base frame. Grey bands: standstill. "
                    + ("Gaps: tracker beam dropouts." if ref == "tracker" else ""))
    return meta


@report_style
def metric_bars(data: RunData, ref: str) -> Figure:
    """The paper's Figs. 4, 7, 8: RMSE and maxAE per axis and estimator."""
    key = "axes" if ref != "truth" else "truth"
    meta = Figure(f"bars_{ref}", f"RMSE and maxAE per axis and estimator against the {ref} "
                                 "(the paper's Figs. 4, 7, 8)")
    est = data.metrics.get("estimators", {})
    names = [n for n in estimator_order(est) if isinstance(est[n].get(key), dict)]
    if not names:
        meta.reason = f"metrics.json has no metrics against the {ref}."
        return meta
    labels = [data.traces[n].label if n in data.traces else str(est[n].get("label", n)) for n in names]
    axes_names = [a for a in ("x", "y", "z") if any(a in est[n][key] for n in names)]
    fig, axes = pooled_figure(10.5, 3.7, 1, 3, margins=(0.75, 0.2, 0.3, 0.8), wspace=0.32)
    for ax, metric in zip(axes[0], ("rmse_m", "maxae_m", "std_m")):
        vals = [{a: (est[n][key].get(a, {}).get(metric) * 1e6 if est[n][key].get(a, {}).get(metric)
                     is not None else None) for a in axes_names} for n in names]
        handles = bar_panel(ax, names, labels, axes_names, vals)
        ax.set_title(METRIC_TITLE[metric])
        ax.set_ylabel(f"{METRIC_TITLE[metric]} (µm)")
    fig.legend(handles=handles, loc="lower center", ncol=min(6, len(names)), bbox_to_anchor=(0.5, 0.0))
    meta.png = encode_png(fig)
    meta.caption = f"From metrics.json: per axis of the base frame, against the {ref}."
    return meta


@report_style
def nis_figure(data: RunData) -> Figure:
    """Normalised innovation squared per sensor update, with the band of a consistent filter."""
    meta = Figure("nis", "Filter consistency: NIS per sensor")
    rows = [(name, sensor, t, v) for name, per in data.nis.items() for sensor, (t, v) in per.items()]
    if not rows:
        meta.reason = "No estimator wrote NIS diagnostics (nis_* columns)."
        return meta
    # One legend for the figure (the panels differ only in colour and dof, which the titles
    # give), and no minor ticks on the log axes: nine legends and the minor ticks were half
    # of the figure's drawing time (issue #17).
    fig, axes = pooled_figure(10.5, 1.9 * len(rows) + 0.9, len(rows), 1, margins=(0.8, 0.2, 0.3, 0.8),
                              hspace=0.45, sharex=True)
    banded = False
    for ax, (name, sensor, t, v) in zip(axes[:, 0], rows):
        dof = data.estimators[name].meta.get("nis_dof_used", {}).get(sensor, 0)
        rate = (len(t) - 1) / (t[-1] - t[0]) if len(t) > 1 and t[-1] > t[0] else 1.0
        window = max(2, int(round(rate)))  # a one-second moving mean
        sl = analysis.decimate(len(t), 4000)
        ax.plot(t[sl], v[sl], ls="none", marker=".", ms=1.5, color=colour(name), alpha=0.35)
        ax.plot(t, analysis.moving_mean(v, window), color=colour(name), lw=1.1)
        if dof > 0:
            lo, hi = analysis.nis_band(dof, window)
            ax.axhspan(lo, hi, color=NIS_BAND, alpha=0.12, lw=0)
            ax.axhline(dof, color=NIS_BAND, lw=0.8, ls="--")
            banded = True
        ax.set_yscale("log")
        ax.yaxis.set_minor_locator(NullLocator())
        ax.set_ylabel("NIS")
        ax.set_title(f"{safe_label(data.traces[name].label)}, {safe_label(sensor)} updates"
                     + (f" ({dof} components: expected mean {dof})" if dof else " (dof unknown: no band)"),
                     loc="left")
        _shade_standstill(ax, data)
    axes[-1, 0].set_xlabel("time since the first robot sample (s)")
    handles = [Line2D([], [], ls="none", marker=".", ms=5, color="#555555", label="NIS of an update"),
               Line2D([], [], color="#555555", lw=1.1, label="1 s moving mean (the panel's estimator colour)")]
    if banded:
        handles += [Patch(color=NIS_BAND, alpha=0.12, lw=0, label="95 % band of the mean"),
                    Line2D([], [], color=NIS_BAND, lw=0.8, ls="--", label="expected mean = dof")]
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), bbox_to_anchor=(0.5, 0.0))
    meta.png = encode_png(fig)
    meta.caption = ("Normalised innovation squared of each update (dots) and its 1 s moving mean. A "
                    "consistent filter keeps the mean inside the green band around the number of "
                    "measured components (dof); above it the filter is over-confident.")
    return meta


@report_style
def streams_figure(data: RunData) -> Figure:
    """The sensor streams on the reference clock."""
    meta = Figure("streams", "Sensor streams")
    if not data.streams:
        meta.reason = "No streams/ or aligned/ tables in the run."
        return meta
    fig, axes = pooled_figure(10.5, 1.9 * len(data.streams) + 0.5, len(data.streams), 1,
                     margins=(0.8, 0.2, 0.3, 0.5), hspace=0.5,
                     sharex=all(p.clock == "reference" for p in data.streams))
    cmap = matplotlib.colormaps["tab10"]
    columns = column_points(fig, axes[0, 0])
    lines = {ax: [] for ax in axes[:, 0]}
    for ax, p in zip(axes[:, 0], data.streams):
        handles = []
        for k, (label, v) in enumerate(p.columns.items()):
            keep = analysis.minmax_indices(v, columns)     # spikes stay visible
            t, y = break_at_gaps(p.t[keep], np.asarray(v, dtype=float)[keep])
            lines[ax].append((t, y, cmap(k % 10)))
            handles.append(Line2D([], [], lw=0.8, color=cmap(k % 10), label=safe_label(label)))
        if p.key == "tracker":
            lost = ~np.all(np.isfinite(np.column_stack(list(p.columns.values()))), axis=1)
            if lost.any():
                edges = np.flatnonzero(np.diff(np.concatenate([[0], lost.astype(int), [0]]))).reshape(-1, 2)
                for a, b in edges:
                    ax.axvspan(p.t[a], p.t[min(b, len(p.t) - 1)], color=ARROW, alpha=0.15, lw=0)
        ax.set_title(safe_label(p.title, max_len=120), loc="left")
        ax.set_ylabel(p.unit)
        ax.legend(handles=handles, loc="upper right", ncol=len(p.columns))
    draw_dense_lines(lines)
    clock = ("time since the first robot sample (s), reference clock"
             if data.streams[0].clock == "reference" else "time since each stream's first sample (s), device clock")
    axes[-1, 0].set_xlabel(clock)
    meta.png = encode_png(fig)
    meta.caption = ("What each sensor recorded, on the reference clock after alignment (timing.json). "
                    "Red bands on the tracker: beam dropouts.")
    return meta


def run_figures(data: RunData) -> list[Figure]:
    """Every figure of a run report, in page order (undrawable ones carry their reason)."""
    with fewer_collections():
        out = [xy_overlay(data), corner_zoom(data), fk_rpd_tracker(data), iso_detail(data),
               errors_over_time(data, "tracker")]
        if "truth" in data.traces:
            out.append(errors_over_time(data, "truth"))
        out.append(metric_bars(data, str(data.metrics.get("reference", "tracker"))))
        if any(isinstance(e.get("truth"), dict) for e in data.metrics.get("estimators", {}).values()):
            out.append(metric_bars(data, "truth"))
        out += [nis_figure(data), streams_figure(data)]
    return out
