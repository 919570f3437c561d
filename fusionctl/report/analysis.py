"""The report's own arithmetic (pure numpy, no I/O): frame maps, interpolation, corners.

Positions are (N, 3) arrays in metres, times are float seconds on the run's reference
clock relative to the report's time origin, unless stated otherwise.
"""

from __future__ import annotations

import numpy as np


def tracker_to_base(p_tracker: np.ndarray, T_tracker_base: np.ndarray) -> np.ndarray:
    """Points measured in the tracker frame, expressed in base: p_base = R^T (p - t)."""
    T = np.asarray(T_tracker_base, dtype=float)
    return (np.asarray(p_tracker, dtype=float) - T[:3, 3]) @ T[:3, :3]


def interp_xyz(t_src: np.ndarray, xyz: np.ndarray, t_query: np.ndarray) -> np.ndarray:
    """Linear interpolation of each column at ``t_query``; NaN outside [t_src[0], t_src[-1]]."""
    t_src = np.asarray(t_src, dtype=float)
    xyz = np.asarray(xyz, dtype=float)
    t_query = np.asarray(t_query, dtype=float)
    out = np.column_stack([np.interp(t_query, t_src, xyz[:, i]) for i in range(xyz.shape[1])])
    outside = (t_query < t_src[0]) | (t_query > t_src[-1])
    out[outside] = np.nan
    return out


def errors_against(ref_t: np.ndarray, ref_xyz: np.ndarray, est_t: np.ndarray,
                   est_xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Estimate minus reference at the reference's (finite) samples inside the estimate's span."""
    ok = np.all(np.isfinite(ref_xyz), axis=1)
    t = np.asarray(ref_t, dtype=float)[ok]
    e = interp_xyz(est_t, est_xyz, t) - np.asarray(ref_xyz, dtype=float)[ok]
    inside = np.all(np.isfinite(e), axis=1)
    return t[inside], e[inside]


def decimate(n: int, max_points: int) -> slice:
    """A slice keeping at most about ``max_points`` of ``n`` evenly spaced samples."""
    step = max(1, int(np.ceil(n / max(max_points, 1))))
    return slice(None, None, step)


def minmax_indices(y: np.ndarray, max_points: int) -> np.ndarray:
    """Indices of at most about ``max_points`` samples of ``y`` that keep every bin's minimum
    and maximum (so a plot still shows the extremes, e.g. where maxAE occurs), in order."""
    y = np.asarray(y, dtype=float)
    n = len(y)
    if n <= max_points:
        return np.arange(n)
    k = int(np.ceil(n / max(max_points // 2, 1)))
    m = n // k * k
    bins = np.where(np.isfinite(y[:m]), y[:m], np.nanmedian(y)).reshape(-1, k)
    base = np.arange(0, m, k)
    idx = np.concatenate([base + bins.argmin(axis=1), base + bins.argmax(axis=1), np.arange(m, n)])
    return np.unique(idx)


def polyline_column_spans(x: np.ndarray, y: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    """The rows each pixel column covers when the polyline through (``x``, ``y``) is drawn one
    pixel wide: (lo, hi) per column of a raster ``width`` columns wide, as ints (lo > hi where
    nothing is drawn). ``x`` and ``y`` are in pixels (column 0 and row 0 at the raster's
    left and bottom edges; a pixel k spans [k, k + 1)); NaN breaks the line; rows may lie
    outside the raster (the caller clips)."""
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    ok = np.isfinite(x) & np.isfinite(y)
    seg = ok[:-1] & ok[1:]
    x0, x1, y0, y1 = x[:-1][seg], x[1:][seg], y[:-1][seg], y[1:][seg]
    # segments longer than a column are cut into pieces of at most one column; a piece that
    # crosses a column edge is split there, so each column gets the rows of its own part
    steps = np.maximum(1, np.ceil(np.abs(x1 - x0))).astype(np.int64)
    owner = np.repeat(np.arange(len(steps)), steps)
    f = (np.arange(len(owner)) - np.repeat(np.cumsum(steps) - steps, steps)) / steps[owner]
    dx, dy = (x1 - x0)[owner], (y1 - y0)[owner]
    xa, ya = x0[owner] + dx * f, y0[owner] + dy * f
    xb, yb = xa + dx / steps[owner], ya + dy / steps[owner]
    ca, cb = np.floor(xa), np.floor(xb)
    cross = ca != cb
    edge = np.maximum(ca, cb)
    y_edge = np.where(cross, ya + (yb - ya) * np.divide(edge - xa, xb - xa, out=np.zeros_like(xa), where=cross), yb)
    cols = np.concatenate([ca, cb[cross], np.floor(x[ok])]).astype(np.int64)
    ends = (np.concatenate([ya, y_edge[cross], y[ok]]), np.concatenate([y_edge, yb[cross], y[ok]]))
    row_lo = np.floor(np.minimum(*ends)).astype(np.int64)
    row_hi = np.floor(np.maximum(*ends)).astype(np.int64)
    inside = (cols >= 0) & (cols < width)
    lo = np.full(width, np.iinfo(np.int64).max, dtype=np.int64)
    hi = np.full(width, np.iinfo(np.int64).min, dtype=np.int64)
    np.minimum.at(lo, cols[inside], row_lo[inside])
    np.maximum.at(hi, cols[inside], row_hi[inside])
    return lo, hi


def turn_angles(waypoints: np.ndarray, closed: bool | None = None) -> np.ndarray:
    """Heading change (deg, 0 = straight on) at each waypoint of a polyline in xy.

    Repeated waypoints are merged first; the ends get NaN unless the polyline is closed
    (first and last waypoint equal, or ``closed`` true), where the start vertex is a corner too.
    """
    w = np.asarray(waypoints, dtype=float)[:, :2]
    keep = np.ones(len(w), dtype=bool)
    keep[1:] = np.linalg.norm(np.diff(w, axis=0), axis=1) > 1e-9
    idx = np.flatnonzero(keep)
    w = w[idx]
    ang = np.full(len(np.asarray(waypoints)), np.nan)
    if len(w) < 3:
        return ang
    if closed is None:
        closed = bool(np.linalg.norm(w[0] - w[-1]) < 1e-9)
    d = np.diff(w, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    turn = np.degrees(np.abs(np.angle(np.exp(1j * (h[1:] - h[:-1])))))
    ang[idx[1:-1]] = turn
    if closed:
        ang[idx[0]] = np.degrees(abs(np.angle(np.exp(1j * (h[0] - h[-1])))))
    return ang


def pick_corner(waypoints: np.ndarray, target_deg: float = 90.0) -> int | None:
    """Index of the waypoint whose heading change is closest to ``target_deg`` (the paper's
    Fig. 5 zooms at the triangle's 90° corner); None when no vertex turns by 20° or more."""
    ang = turn_angles(waypoints)
    cand = np.flatnonzero(np.isfinite(ang) & (ang >= 20.0))
    if len(cand) == 0:
        return None
    return int(cand[np.argmin(np.abs(ang[cand] - target_deg))])


def corners_from_path(xy: np.ndarray, spacing: float = 0.5e-3, window: float = 3e-3) -> np.ndarray:
    """Corner candidates of a measured xy path (no waypoints known): the path is resampled
    every ``spacing`` m of arc length and a vertex is kept where the heading turns by 20° or
    more within ``window`` m on either side (one vertex per turn). Returns (K, 3): x, y and
    the turn (deg)."""
    xy = np.asarray(xy, dtype=float)[:, :2]
    xy = xy[np.all(np.isfinite(xy), axis=1)]
    if len(xy) < 3:
        return np.empty((0, 3))
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    if s[-1] < 4 * window:
        return np.empty((0, 3))
    keep = np.concatenate([[True], np.diff(s) > 0])
    s, xy = s[keep], xy[keep]
    grid = np.arange(0.0, s[-1], spacing)
    p = np.column_stack([np.interp(grid, s, xy[:, 0]), np.interp(grid, s, xy[:, 1])])
    k = max(1, int(round(window / spacing)))
    if len(p) <= 2 * k:
        return np.empty((0, 3))
    a = p[k:-k] - p[:-2 * k]
    b = p[2 * k:] - p[k:-k]
    turn = np.degrees(np.abs(np.arctan2(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0], np.sum(a * b, axis=1))))
    out = []
    i = 0
    while i < len(turn):
        if turn[i] >= 20.0:
            j = i
            while j < len(turn) and turn[j] >= 20.0:
                j += 1
            m = i + int(np.argmax(turn[i:j]))
            out.append((p[m + k], turn[m]))
            i = j
        else:
            i += 1
    if not out:
        return np.empty((0, 3))
    return np.array([[q[0], q[1], t] for q, t in out])


def cross_track(xy: np.ndarray, polyline: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Along-path distance (m, from the polyline's start), signed cross-track deviation
    (m, positive to the left of the direction of motion) and the index of the nearest
    segment (segment k runs from waypoint k to k+1) of each point of ``xy``."""
    xy = np.asarray(xy, dtype=float)[:, :2]
    w = np.asarray(polyline, dtype=float)[:, :2]
    a, b = w[:-1], w[1:]
    d = b - a
    L = np.linalg.norm(d, axis=1)
    ok = L > 1e-12
    seg_index = np.flatnonzero(ok)
    a, d, L = a[ok], d[ok], L[ok]
    s0 = np.concatenate([[0.0], np.cumsum(L)[:-1]])
    u = d / L[:, None]
    rel = xy[:, None, :] - a[None, :, :]                      # (N, S, 2)
    along = np.clip(np.einsum("nsk,sk->ns", rel, u), 0.0, L[None, :])
    foot = a[None] + along[..., None] * u[None]
    dist = np.linalg.norm(xy[:, None, :] - foot, axis=2)
    j = np.argmin(dist, axis=1)
    n = np.arange(len(xy))
    cross = u[j, 0] * rel[n, j, 1] - u[j, 1] * rel[n, j, 0]
    return s0[j] + along[n, j], cross, seg_index[j]


def standstill_intervals(t: np.ndarray, xyz: np.ndarray, speed: float = 2e-3, window: float = 0.05,
                         min_duration: float = 0.2) -> list[tuple[float, float]]:
    """Intervals (s) where a path moves slower than ``speed`` (m/s, over ``window`` s) for at
    least ``min_duration`` s: the standstills of a run whose truth is unknown."""
    ok = np.all(np.isfinite(xyz), axis=1)
    t, xyz = np.asarray(t, dtype=float)[ok], np.asarray(xyz, dtype=float)[ok]
    if len(t) < 3:
        return []
    lo = np.searchsorted(t, t - window / 2)
    hi = np.clip(np.searchsorted(t, t + window / 2, side="right") - 1, 0, len(t) - 1)
    dt = t[hi] - t[lo]
    v = np.linalg.norm(xyz[hi] - xyz[lo], axis=1) / np.where(dt > 0, dt, np.inf)
    still = (v < speed).astype(int)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], still, [0]]))).reshape(-1, 2)
    return [(float(t[a]), float(t[b - 1])) for a, b in edges if t[b - 1] - t[a] >= min_duration]


def cross_track_on(xy: np.ndarray, polyline: np.ndarray, seg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Along-path distance and signed cross-track deviation of each point against a given
    segment ``seg[i]`` of ``polyline`` (not the nearest one), as ``cross_track`` defines them."""
    xy = np.asarray(xy, dtype=float)[:, :2]
    w = np.asarray(polyline, dtype=float)[:, :2]
    seg = np.asarray(seg, dtype=int)
    L = np.linalg.norm(np.diff(w, axis=0), axis=1)
    s0 = np.concatenate([[0.0], np.cumsum(L)[:-1]])
    a = w[seg]
    u = (w[seg + 1] - a) / np.maximum(L[seg], 1e-12)[:, None]
    rel = xy - a
    along = np.sum(rel * u, axis=1)
    cross = u[:, 0] * rel[:, 1] - u[:, 1] * rel[:, 0]
    return s0[seg] + along, cross


def moving_mean(x: np.ndarray, n: int) -> np.ndarray:
    """Centred moving mean over ``n`` samples (shorter at the ends), NaN-free input."""
    x = np.asarray(x, dtype=float)
    if len(x) == 0 or n <= 1:
        return x.copy()
    c = np.concatenate([[0.0], np.cumsum(x)])
    half = n // 2
    lo = np.clip(np.arange(len(x)) - half, 0, len(x))
    hi = np.clip(np.arange(len(x)) + n - half, 0, len(x))
    return (c[hi] - c[lo]) / (hi - lo)


def nis_band(dof: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Two-sided ``level`` bounds of the mean of ``n`` NIS values of a consistent filter:
    chi2(n*dof) quantiles divided by n (Bar-Shalom, Li, Kirubarajan, 2001, §5.4)."""
    from scipy.special import gammaincinv  # chi2.ppf(p, k) = 2 gammaincinv(k/2, p); lighter than scipy.stats

    a = (1.0 - level) / 2.0
    k = n * dof
    return float(2.0 * gammaincinv(k / 2.0, a) / n), float(2.0 * gammaincinv(k / 2.0, 1.0 - a) / n)


def improvement_pct(baseline: float | None, value: float | None) -> float | None:
    """How much lower ``value`` is than ``baseline``, in % of the baseline (positive = better)."""
    if baseline is None or value is None or not np.isfinite(baseline) or not np.isfinite(value) or baseline == 0:
        return None
    return 100.0 * (baseline - value) / baseline


def nis_summary(values: np.ndarray, dof: int, window: int, level: float = 0.95) -> dict:
    """Mean NIS, its expected value (dof) and the share of ``window``-sample moving means
    inside the ``level`` band of a consistent filter."""
    values = np.asarray(values, dtype=float)
    values = values[np.isfinite(values)]
    out = {"n": int(len(values)), "mean": float(values.mean()) if len(values) else None, "dof": dof,
           "window": int(window), "band": None, "inside": None}
    if dof > 0 and len(values) >= window > 0:
        lo, hi = nis_band(dof, window, level)
        mm = moving_mean(values, window)[window // 2: len(values) - (window - window // 2) + 1]
        out["band"] = (lo, hi)
        out["inside"] = float(np.mean((mm >= lo) & (mm <= hi))) if len(mm) else None
    return out


def rotation_angle(R: np.ndarray) -> float:
    """Angle (rad) of a rotation matrix."""
    c = (np.trace(np.asarray(R, dtype=float)[:3, :3]) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))
