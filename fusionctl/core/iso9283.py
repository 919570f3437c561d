"""ISO 9283:1998 path characteristics of attained paths against the commanded path.

Inputs are time series on one clock, positions in ``base`` (m): the commanded path
``(t_c, c)`` and, per repetition j = 1..n, an attained path ``(t_j, x_j)``.

Path accuracy and repeatability (ISO 9283 §8.2) are evaluated in m normal planes of
the commanded path: station i is the commanded point ``c_i`` every ``station_spacing_m``
of arc length, with the plane through it normal to the commanded direction. The
attained point ``x_ij`` is where repetition j crosses that plane (linear interpolation
between samples; the crossing nearest in time to the commanded passage, within
``capture_m`` of ``c_i``).

    barycentre     xbar_i = (1/n) sum_j x_ij
    AT  = max_i |xbar_i - c_i|                 path accuracy: the barycentre line's
                                               largest distance from the command path
    l_ij = |x_ij - xbar_i|,  lbar_i = mean_j l_ij,  S_li = sqrt(sum_j (l_ij - lbar_i)^2 / (n-1))
    RT  = max_i (lbar_i + 3 S_li)              path repeatability (needs n >= 2)

Corner deviations (§8.5), at each corner ``P_e`` of the commanded path (a turn of more
than ``min_turn_deg`` within ``corner_window_m``), with incoming and outgoing
directions ``d_in``, ``d_out``:

    CR = min_k |x_k - P_e|                     cornering round-off error: how close the
                                               attained path comes to the corner point
    CO = max(0, max_k (x_k - c(x_k)) . n_o)    cornering overshoot: the largest deviation
                                               beyond the outgoing leg, on the outside
         n_o = unit(d_in - (d_in . d_out) d_out)

with c(x_k) the nearest point of the commanded outgoing leg (on a straight leg
``(x_k - P_e) . n_o``; a leg that is an arc, as the ISO contour's bays, is measured
from the arc, not from a chord, and its ``d_out`` is the tangent at the corner).

Adaptation (the standard's test path has no such rule): CR and CO use the attained
samples between the passages of the middles of the two adjacent legs; CO counts the
samples past the corner (``(x - P_e) . d_in >= 0``, or after the closest approach),
so that cutting the corner (inside, negative) is CR's business and not overshoot.
Per corner both are averaged over the repetitions; ``CR_m``/``CO_m`` are the worst
corner. Stations closer than ``corner_exclusion_m`` to a corner are left out of AT/RT.

Path velocity (§8.6), on the steady part of the path, where the commanded speed is
within ``steady_tolerance`` of the command ``v_c``; the attained speed ``v_ij`` is the
chord over ``velocity_window_s`` divided by its duration:

    vbar_j = mean_i v_ij,  vbar = mean_j vbar_j
    AV = 100 (vbar - v_c) / v_c                path velocity accuracy, %
    RV = 100 * 3 S_v / v_c, S_v = sqrt(sum_j (vbar_j - vbar)^2 / (n-1))   repeatability, %
    FV = max_j (max_i v_ij - min_i v_ij)       path velocity fluctuation, m/s
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Corner:
    """A corner of the commanded path: point (m), unit directions in/out, arc length (m)."""

    point: np.ndarray
    d_in: np.ndarray
    d_out: np.ndarray
    s_m: float
    turn_deg: float
    leg_in_m: float
    leg_out_m: float


@dataclass(frozen=True)
class PathCharacteristics:
    """ISO 9283 path characteristics (m, %, m/s); None where not defined (e.g. RT for n = 1)."""

    AT_m: float | None
    RT_m: float | None
    CR_m: float | None
    CO_m: float | None
    AV_percent: float | None
    RV_percent: float | None
    FV_m_s: float | None
    v_mean_m_s: float | None
    v_command_m_s: float | None
    n_repetitions: int
    n_stations: int
    corners: list[dict[str, Any]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def arc_length(xyz: np.ndarray) -> np.ndarray:
    """Cumulative arc length (m) of a polyline (N, 3)."""
    xyz = np.asarray(xyz, float)
    return np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(xyz, axis=0), axis=1))]


def _resample(xyz: np.ndarray, s: np.ndarray, s_new: np.ndarray) -> np.ndarray:
    keep = np.r_[True, np.diff(s) > 0]
    return np.column_stack([np.interp(s_new, s[keep], xyz[keep, k]) for k in range(3)])


def find_corners(cmd_xyz: np.ndarray, *, min_turn_deg: float = 20.0, corner_window_m: float = 2e-3,
                 step_m: float = 2.5e-4) -> list[Corner]:
    """Corners of a commanded path: turns of more than ``min_turn_deg`` within ``corner_window_m``.

    A corner's directions are the chords of the commanded path over the last and the
    next up to 5 mm (at most half a leg); its point is where those two lines meet (the
    vertex of a polyline, the virtual corner of a rounded command). Where that stretch
    of the command is not straight (a leg that is an arc), the direction is the arc's
    tangent at the corner instead (``_tangent_at_corner``).
    """
    cmd = np.asarray(cmd_xyz, float)
    s = arc_length(cmd)
    if s[-1] < 4 * corner_window_m:
        return []
    grid = np.arange(0.0, s[-1], step_m)
    P = _resample(cmd, s, grid)
    w = max(1, int(round(corner_window_m / 2 / step_m)))
    if len(P) < 2 * w + 2:
        return []
    before = P[w:-w] - P[:-2 * w]
    after = P[2 * w:] - P[w:-w]
    den = np.linalg.norm(before, axis=1) * np.linalg.norm(after, axis=1)
    cosang = np.einsum("ij,ij->i", before, after) / np.where(den > 0, den, 1.0)
    turn = np.where(den > 0, np.degrees(np.arccos(np.clip(cosang, -1, 1))), 0.0)
    mask = turn > min_turn_deg
    peaks: list[int] = []
    k = 0
    while k < len(mask):
        if mask[k]:
            j = k
            while j < len(mask) and mask[j]:
                j += 1
            peaks.append(k + int(np.argmax(turn[k:j])) + w)
            k = j
        else:
            k += 1
    corners = []
    s_peaks = [grid[i] for i in peaks]
    for n, i in enumerate(peaks):
        sp = grid[i]
        prev_s = s_peaks[n - 1] if n > 0 else 0.0
        next_s = s_peaks[n + 1] if n + 1 < len(peaks) else s[-1]
        leg_in, leg_out = sp - prev_s, next_s - sp
        look_in, look_out = min(5e-3, leg_in / 2), min(5e-3, leg_out / 2)
        a0, a1, b1, b0 = _resample(cmd, s, np.array([sp - look_in, sp - look_in / 3,
                                                      sp + look_out / 3, sp + look_out]))
        d_in, d_out = a1 - a0, b0 - b1
        # A leg that is an arc (the ISO contour's bays enter semicircles at 90 degrees): its
        # chord over millimetres is not the tangent at the corner. Take the tangent there.
        if not _straight(cmd, s, sp, -look_in, step_m):
            a1, d_in = _tangent_at_corner(cmd, s, sp, -min(look_in, corner_window_m), step_m)
        if not _straight(cmd, s, sp, look_out, step_m):
            b1, d_out = _tangent_at_corner(cmd, s, sp, min(look_out, corner_window_m), step_m)
        if np.linalg.norm(d_in) < 1e-9 or np.linalg.norm(d_out) < 1e-9:
            continue
        d_in, d_out = d_in / np.linalg.norm(d_in), d_out / np.linalg.norm(d_out)
        # The corner point is where the incoming and outgoing lines meet (closest points of
        # the two lines), exact for a polyline vertex whatever the resampling grid.
        A = np.column_stack([d_in, -d_out])
        u, v = np.linalg.lstsq(A, b1 - a1, rcond=None)[0]
        pe = 0.5 * ((a1 + u * d_in) + (b1 + v * d_out))
        if np.linalg.norm(pe - P[i]) > corner_window_m:  # nearly straight or odd geometry
            pe = P[i]
        corners.append(Corner(point=pe, d_in=d_in, d_out=d_out, s_m=float(sp),
                              turn_deg=float(np.degrees(np.arccos(np.clip(d_in @ d_out, -1, 1)))),
                              leg_in_m=float(leg_in), leg_out_m=float(leg_out)))
    return corners


def _straight(cmd: np.ndarray, s: np.ndarray, sp: float, look: float, step_m: float,
              tol_m: float = 5e-6) -> bool:
    """Whether the commanded path from ``sp + look/3`` to ``sp + look`` (arc length, m; ``look``
    negative: before ``sp``) is a straight line to ``tol_m``."""
    pts = _resample(cmd, s, sp + look * np.linspace(1 / 3, 1, 9))
    u = pts[-1] - pts[0]
    if np.linalg.norm(u) < 1e-12:
        return True
    u = u / np.linalg.norm(u)
    rel = pts - pts[0]
    return float(np.max(np.linalg.norm(rel - np.outer(rel @ u, u), axis=1))) <= tol_m


def _tangent_at_corner(cmd: np.ndarray, s: np.ndarray, sp: float, look: float, step_m: float
                       ) -> tuple[np.ndarray, np.ndarray]:
    """(a point next to the corner, the unit direction of motion there) on a curved leg:
    the chord direction over ``look`` and ``look/2`` extrapolated to zero length (exact to
    second order on an arc), anchored one grid step from the corner."""
    sign = 1.0 if look > 0 else -1.0

    def chord(h: float) -> np.ndarray:
        a, b = _resample(cmd, s, np.array([sp + h / 3, sp + h]))
        d = (b - a) * sign
        return d / max(np.linalg.norm(d), 1e-15)

    d = 2 * chord(look / 2) - chord(look)
    anchor = _resample(cmd, s, np.array([sp + sign * step_m]))[0]
    return anchor, d / max(np.linalg.norm(d), 1e-15)


_WINDOW_POINTS = 16     # points per block of _outward_deviation: consecutive samples, a few mm of path


def _outward_deviation(x: np.ndarray, path: np.ndarray, n_o: np.ndarray) -> np.ndarray:
    """Deviation (m) of points ``x`` (K, 3) from the polyline ``path`` (M, 3) along the unit
    vector ``n_o``: (x - foot) . n_o with the foot the nearest point of the path. On a
    straight outgoing leg from the corner P_e this is exactly ``(x - P_e) . n_o``; on a leg
    that is an arc it is measured from the arc, not from its chord."""
    seg = np.diff(path, axis=0)
    length2 = np.einsum("ij,ij->i", seg, seg)
    keep = length2 > 0
    a, seg, length2 = path[:-1][keep], seg[keep], length2[keep]
    foot_all = np.empty((len(x), 3))
    if len(a):
        lo, hi = _segment_windows(x, a, float(np.sqrt(length2.max())))
    for k0 in range(0, len(x), _WINDOW_POINTS):
        xb = x[k0:k0 + _WINDOW_POINTS]
        # Only the segments that can hold a nearest foot of these points (argmin: the first
        # nearest, as over the whole path, since every segment as near as that one is inside).
        j0, j1 = (int(lo[k0:k0 + len(xb)].min()), int(hi[k0:k0 + len(xb)].max())) if len(a) else (0, 0)
        aw, sw = a[j0:j1], seg[j0:j1]
        w = np.clip(np.einsum("kij,ij->ki", xb[:, None, :] - aw[None], sw) / length2[j0:j1], 0.0, 1.0)
        foot = aw[None] + w[..., None] * sw[None]
        j = np.argmin(np.linalg.norm(xb[:, None, :] - foot, axis=2), axis=1)
        foot_all[k0:k0 + len(xb)] = foot[np.arange(len(xb)), j]
    return (x - foot_all) @ n_o


def _segment_windows(x: np.ndarray, a: np.ndarray, longest: float) -> tuple[np.ndarray, np.ndarray]:
    """Per point of ``x`` the index range [lo, hi) of the segments (starts ``a``, none longer
    than ``longest``, m) that can hold its nearest foot: a segment's points lie within
    ``longest`` of its start, and the nearest start is itself a point of the path, so no
    segment whose start is farther than (nearest start + longest) is nearer (1e-9 m of slack
    for rounding)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(a)
    nearest, _ = tree.query(x)
    near = tree.query_ball_point(x, nearest + longest + 1e-9)
    lo = np.fromiter((min(js) for js in near), np.int64, len(x))
    hi = np.fromiter((max(js) + 1 for js in near), np.int64, len(x))
    return lo, hi


def _time_at_arc(t: np.ndarray, s: np.ndarray, s_query: np.ndarray) -> np.ndarray:
    """Time at which the commanded path first reaches arc length ``s_query``."""
    idx = np.searchsorted(s, s_query, side="left")
    idx = np.clip(idx, 1, len(s) - 1)
    s0, s1 = s[idx - 1], s[idx]
    w = np.where(s1 > s0, (s_query - s0) / np.where(s1 > s0, s1 - s0, 1), 1.0)
    return t[idx - 1] + np.clip(w, 0, 1) * (t[idx] - t[idx - 1])


def _last_time(t: np.ndarray, s: np.ndarray, s_query: np.ndarray) -> np.ndarray:
    """Last time at which the commanded path is still at arc length ``s_query`` (before moving on)."""
    idx = np.searchsorted(s, s_query, side="right")
    idx = np.clip(idx, 1, len(s) - 1)
    return t[idx - 1]


def _crossing(t: np.ndarray, x: np.ndarray, c: np.ndarray, nrm: np.ndarray, t_c: float,
              window_s: float, capture_m: float) -> np.ndarray | None:
    lo, hi = np.searchsorted(t, [t_c - window_s, t_c + window_s])
    lo, hi = max(lo - 1, 0), min(hi + 1, len(t))
    if hi - lo < 2:
        return None
    xs, ts = x[lo:hi], t[lo:hi]
    f = (xs - c) @ nrm
    sign_change = np.flatnonzero((f[:-1] <= 0) & (f[1:] > 0) | (f[:-1] >= 0) & (f[1:] < 0))
    if len(sign_change) == 0:
        return None
    best, best_dt = None, np.inf
    for k in sign_change:
        den = f[k] - f[k + 1]
        a = f[k] / den if den != 0 else 0.0
        p = xs[k] + a * (xs[k + 1] - xs[k])
        tc = ts[k] + a * (ts[k + 1] - ts[k])
        if np.linalg.norm(p - c) <= capture_m and abs(tc - t_c) < best_dt:
            best, best_dt = p, abs(tc - t_c)
    return best


def _speed(t: np.ndarray, x: np.ndarray, window_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Chord speed over ``window_s`` centred on each sample; (times, speeds)."""
    half = window_s / 2
    lo = np.searchsorted(t, t - half)
    hi = np.searchsorted(t, t + half, side="right") - 1
    ok = (t - half >= t[0]) & (t + half <= t[-1]) & (hi > lo)
    lo, hi = lo[ok], hi[ok]
    v = np.linalg.norm(x[hi] - x[lo], axis=1) / (t[hi] - t[lo])
    return t[ok], v


@dataclass(frozen=True)
class _CommandedGeometry:
    """What path_characteristics derives from the commanded path alone (m): its arc length,
    corners, AT/RT stations with their points and unit normals, and per corner the
    outgoing leg to its middle (a polyline from the corner point) and the outward unit n_o."""

    s: np.ndarray
    total: float
    corners: list[Corner]
    stations: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    legs: list[tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class _RepetitionTiming:
    """One repetition's commanded time series against the geometry (s): when it passes each
    station, and per corner the passages of the middles of the adjacent legs."""

    station_t: np.ndarray
    corner_windows: list[tuple[float, float]]


_MEMO: dict[tuple, Any] = {}
_MEMO_SIZE = 8          # a run's scoring asks for one commanded path over and over (every estimate)


def _memo(key: tuple, build):
    """``build()`` memoised on ``key`` (array contents by digest: same bytes, same result)."""
    if key in _MEMO:
        return _MEMO[key]
    value = build()
    if len(_MEMO) >= _MEMO_SIZE:
        _MEMO.pop(next(iter(_MEMO)))
    _MEMO[key] = value
    return value


def _digest(*arrays: np.ndarray) -> bytes:
    h = hashlib.blake2b(digest_size=16)
    for a in arrays:
        h.update(f"{a.shape}{a.dtype.str}".encode())
        h.update(np.ascontiguousarray(a).data)
    return h.digest()


def _commanded_geometry(cmd: np.ndarray, *, station_spacing_m: float, corner_exclusion_m: float,
                        min_turn_deg: float, corner_window_m: float) -> _CommandedGeometry:
    s_cmd = arc_length(cmd)
    total = s_cmd[-1]
    corners = find_corners(cmd, min_turn_deg=min_turn_deg, corner_window_m=corner_window_m)
    stations = np.arange(station_spacing_m / 2, total - station_spacing_m / 2, station_spacing_m)
    if corners:
        dist = np.min(np.abs(stations[:, None] - np.array([c.s_m for c in corners])[None, :]), axis=1)
        stations = stations[dist > corner_exclusion_m]
    points = _resample(cmd, s_cmd, stations)
    h = min(station_spacing_m / 2, 2.5e-4)
    normals = _resample(cmd, s_cmd, stations + h) - _resample(cmd, s_cmd, stations - h)
    nn = np.linalg.norm(normals, axis=1)
    good = nn > 1e-12
    legs = []
    for c in corners:
        # the commanded outgoing leg to its middle, from the corner point (an arc stays an arc)
        near = np.linspace(max(c.s_m - corner_window_m, 0.0), min(c.s_m + corner_window_m, total), 801)
        s_vertex = near[np.argmin(np.linalg.norm(_resample(cmd, s_cmd, near) - c.point, axis=1))]
        s_out = np.linspace(s_vertex, min(c.s_m + c.leg_out_m / 2, total),
                            max(3, int(np.ceil(c.leg_out_m / 2 / 1e-4)) + 1))
        out_leg = np.vstack([c.point, _resample(cmd, s_cmd, s_out[1:])])
        n_o = c.d_in - (c.d_in @ c.d_out) * c.d_out
        if np.linalg.norm(n_o) < 1e-9:  # a reversal: overshoot is along d_in
            n_o = c.d_in
        legs.append((out_leg, n_o / np.linalg.norm(n_o)))
    return _CommandedGeometry(s=s_cmd, total=total, corners=corners, stations=stations[good], points=points[good],
                              normals=normals[good] / nn[good, None], legs=legs)


def _repetition_timing(geo: _CommandedGeometry, ct: np.ndarray, cx: np.ndarray) -> _RepetitionTiming:
    s_j = arc_length(cx)
    scale = s_j[-1] / geo.total if geo.total > 0 else 1.0
    t_st = _time_at_arc(ct, s_j, geo.stations * scale)
    windows = [(_time_at_arc(ct, s_j, np.array([(c.s_m - c.leg_in_m / 2) * scale]))[0],
                _last_time(ct, s_j, np.array([(c.s_m + c.leg_out_m / 2) * scale]))[0]) for c in geo.corners]
    return _RepetitionTiming(station_t=t_st, corner_windows=windows)


def path_characteristics(cmd_t_s: np.ndarray, cmd_xyz: np.ndarray,
                         attained: Sequence[tuple[np.ndarray, np.ndarray]], *,
                         commands: Sequence[tuple[np.ndarray, np.ndarray]] | None = None,
                         v_command_m_s: float | None = None, station_spacing_m: float = 1e-3,
                         corner_exclusion_m: float = 5e-3, capture_m: float = 5e-3,
                         crossing_window_s: float = 0.25, min_turn_deg: float = 20.0,
                         corner_window_m: float = 2e-3, velocity_window_s: float = 0.02,
                         steady_tolerance: float = 0.02) -> PathCharacteristics:
    """ISO 9283 AT, RT, CR, CO, AV, RV, FV of ``attained`` paths against the commanded path.

    ``cmd_t_s``/``cmd_xyz`` (s, m) is the commanded path of the first repetition;
    ``commands`` optionally gives each repetition's own commanded time series (same
    geometry, its own clock), else all repetitions share the first. ``attained`` is a
    list of (t_s, xyz) per repetition, NaN rows allowed. ``v_command_m_s`` defaults
    to the median commanded speed while moving.
    """
    cmd_t = np.asarray(cmd_t_s, float)
    cmd = np.asarray(cmd_xyz, float)
    reps = []
    for t, x in attained:
        t, x = np.asarray(t, float), np.asarray(x, float)
        ok = np.all(np.isfinite(x), axis=1) & np.isfinite(t)
        reps.append((t[ok], x[ok]))
    n = len(reps)
    cmds = [(np.asarray(a, float), np.asarray(b, float)) for a, b in commands] if commands else [(cmd_t, cmd)] * n
    if len(cmds) != n:
        raise ValueError("commands must have one entry per attained repetition")
    shape = (station_spacing_m, corner_exclusion_m, min_turn_deg, corner_window_m)
    cmd_key = _digest(cmd)
    geo = _memo(("geometry", cmd_key, shape), lambda: _commanded_geometry(
        cmd, station_spacing_m=station_spacing_m, corner_exclusion_m=corner_exclusion_m,
        min_turn_deg=min_turn_deg, corner_window_m=corner_window_m))

    timings: dict[tuple[int, int], _RepetitionTiming] = {}

    def timing(ct: np.ndarray, cx: np.ndarray) -> _RepetitionTiming:
        if (id(ct), id(cx)) not in timings:       # the repetitions share one command unless given theirs
            timings[id(ct), id(cx)] = _memo(("timing", cmd_key, shape, _digest(ct, cx)),
                                            lambda: _repetition_timing(geo, ct, cx))
        return timings[id(ct), id(cx)]

    corners = geo.corners
    points, normals, stations = geo.points, geo.normals, geo.stations

    # --- AT / RT in normal planes ---------------------------------------------------
    attained_pts = np.full((len(stations), n, 3), np.nan)
    for j, ((t, x), (ct, cx)) in enumerate(zip(reps, cmds)):
        if len(t) < 2:
            continue
        t_st = timing(ct, cx).station_t
        for i in range(len(stations)):
            p = _crossing(t, x, points[i], normals[i], t_st[i], crossing_window_s, capture_m)
            if p is not None:
                attained_pts[i, j] = p
    complete = np.all(np.isfinite(attained_pts[:, :, 0]), axis=1)
    AT = RT = None
    if complete.any():
        X = attained_pts[complete]
        bary = X.mean(axis=1)
        AT = float(np.max(np.linalg.norm(bary - points[complete], axis=1)))
        if n >= 2:
            lij = np.linalg.norm(X - bary[:, None, :], axis=2)
            RT = float(np.max(lij.mean(axis=1) + 3 * lij.std(axis=1, ddof=1)))

    # --- corners: CR, CO -----------------------------------------------------------
    corner_docs = []
    for ci, (c, (out_leg, n_o)) in enumerate(zip(corners, geo.legs)):
        crs, cos = [], []
        for (t, x), (ct, cx) in zip(reps, cmds):
            if len(t) < 2:
                continue
            t0, t1 = timing(ct, cx).corner_windows[ci]
            sel = (t >= t0) & (t <= t1)
            if sel.sum() < 2:
                continue
            xs, ts = x[sel], t[sel]
            d = np.linalg.norm(xs - c.point, axis=1)
            k = int(np.argmin(d))
            crs.append(float(d[k]))
            past = ((xs - c.point) @ c.d_in >= 0) | (ts >= ts[k])
            cos.append(float(max(0.0, np.max(_outward_deviation(xs[past], out_leg, n_o))))
                       if past.any() else 0.0)
        if crs:
            corner_docs.append({"point_m": [float(v) for v in c.point], "turn_deg": c.turn_deg,
                                "CR_m": float(np.mean(crs)), "CO_m": float(np.mean(cos)),
                                "n_repetitions": len(crs)})
    CR = max((d["CR_m"] for d in corner_docs), default=None)
    CO = max((d["CO_m"] for d in corner_docs), default=None)

    # --- path velocity ---------------------------------------------------------------
    AV = RV = FV = v_mean = None
    v_c = v_command_m_s
    if len(cmd_t) > 2:
        ct_v, cv = _speed(cmd_t, cmd, velocity_window_s)
        if v_c is None:
            moving = cv > 1e-4
            v_c = float(np.median(cv[moving])) if moving.any() else None
    means, spreads = [], []
    if v_c:
        for (t, x), (ct, cx) in zip(reps, cmds):
            if len(t) < 3 or len(ct) < 3:
                continue
            ctv, cvv = _speed(ct, cx, velocity_window_s)
            steady_c = np.abs(cvv - v_c) <= steady_tolerance * v_c
            tv, v = _speed(t, x, velocity_window_s)
            # steady where the command is steady over the whole chord window
            lo = np.searchsorted(ctv, tv - velocity_window_s)
            hi = np.searchsorted(ctv, tv + velocity_window_s, side="right")
            csum = np.r_[0, np.cumsum(~steady_c)]
            ok = (hi > lo) & (csum[np.minimum(hi, len(steady_c))] - csum[lo] == 0)
            if ok.sum() < 2:
                continue
            means.append(float(v[ok].mean()))
            spreads.append(float(v[ok].max() - v[ok].min()))
        if means:
            v_mean = float(np.mean(means))
            AV = 100.0 * (v_mean - v_c) / v_c
            RV = 100.0 * 3 * float(np.std(means, ddof=1)) / v_c if len(means) >= 2 else None
            FV = float(max(spreads))
    return PathCharacteristics(AT_m=AT, RT_m=RT, CR_m=CR, CO_m=CO, AV_percent=AV, RV_percent=RV, FV_m_s=FV,
                               v_mean_m_s=v_mean, v_command_m_s=v_c, n_repetitions=n,
                               n_stations=int(complete.sum()), corners=corner_docs)
