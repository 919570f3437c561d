"""Resampling of aligned streams onto a uniform grid of the reference clock, gaps kept.

``resample_views(aligned, rate_hz)`` is the ``aligned/resampled_<rate>hz.parquet`` table of
docs/architecture.md. Every column gets a method fit for what it holds:

    interp     positions and angles (joint angles, TCP position, distances, tracker x/y/z,
               quaternions, rotation-matrix entries): cubic spline through the samples
    rotvec     UR rotation vectors (``*_TCP_pose_3..5``): spherical interpolation
    antialias  everything else that is a float signal (velocities, accelerations, currents,
               rates): when the grid is coarser than the stream, a zero-phase Kaiser FIR
               low-pass with its cutoff at 0.8x the grid's Nyquist frequency, then the cubic
               spline; when the grid is at least as fine, the cubic spline only (``interp``)
    previous   integers, booleans and strings (counters, modes, point ids): the last sample
               at or before the grid point

A gap is a spacing between valid samples above 1.5x the stream's median period. Nothing is
interpolated or filtered across a gap: grid points inside a gap, or outside the stream's
span, are null and ``<stream>.gap`` is true there. Pure numpy/scipy/polars, no file I/O.
"""

from __future__ import annotations

import re
from collections.abc import Mapping

import numpy as np
import polars as pl
from scipy import signal
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation, Slerp

GAP_FACTOR = 1.5          # a spacing above GAP_FACTOR x median period is a gap
ANTIALIAS_FRACTION = 0.8  # low-pass cutoff as a fraction of the new Nyquist frequency
FIR_ATTENUATION_DB = 60.0
FIR_MAX_TAPS = 2001

METHODS = ("interp", "rotvec", "antialias", "previous")
TIME_COLUMNS = ("t_ns", "t_device_ns")

_POSITION_PATTERNS = [re.compile(p) for p in (
    r"^(actual|target)_q_\d+$", r"^(actual|target)_TCP_pose_[0-2]$", r"^distance_\d+$",
    r"^[xyz]$", r"^quat_[wxyz]$", r"^mat_\d\d$", r"^q(_motor)?_\d+$",
    r"^(tcp|smr|cmd|smr_tracker)_[xyz]$", r"^timestamp$",
)]
_ROTVEC = re.compile(r"^(actual|target)_TCP_pose_([3-5])$")


# --- primitives shared with fusionctl.core.timing ----------------------------------------
def median_period(t: np.ndarray) -> float:
    """Median spacing of sorted sample times (same unit as ``t``); 0 for fewer than 2 samples."""
    if t.size < 2:
        return 0.0
    return float(np.median(np.diff(t)))


def segment_bounds(t: np.ndarray, max_gap: float) -> list[tuple[int, int]]:
    """Index ranges [start, stop) of the runs of sorted times ``t`` with no spacing above ``max_gap``."""
    if t.size == 0:
        return []
    breaks = np.flatnonzero(np.diff(t) > max_gap) + 1
    starts = np.concatenate([[0], breaks])
    stops = np.concatenate([breaks, [t.size]])
    return list(zip(starts.tolist(), stops.tolist()))


def coverage(t: np.ndarray, grid: np.ndarray, max_gap: float) -> tuple[np.ndarray, np.ndarray]:
    """Which grid points lie between two samples of ``t`` no further apart than ``max_gap``.

    Returns (covered bool array, index of the last sample at or before each grid point).
    A grid point that coincides with a sample is covered even at the edge of a gap.
    """
    idx = np.searchsorted(t, grid, side="right") - 1
    n = t.size
    covered = np.zeros(grid.shape, dtype=bool)
    if n == 0:
        return covered, idx
    inside = idx >= 0
    on_sample = inside & (t[np.clip(idx, 0, n - 1)] == grid)
    has_next = inside & (idx + 1 < n)
    nxt = np.clip(idx + 1, 0, n - 1)
    cur = np.clip(idx, 0, n - 1)
    bridged = has_next & ((t[nxt] - t[cur]) <= max_gap)
    covered = on_sample | bridged
    return covered, idx


def antialias_taps(fs_hz: float, rate_hz: float) -> np.ndarray | None:
    """Kaiser FIR low-pass taps for going from ``fs_hz`` down to ``rate_hz``; None when not downsampling."""
    if rate_hz >= fs_hz:
        return None
    new_nyq = rate_hz / 2.0
    cutoff = ANTIALIAS_FRACTION * new_nyq
    width = (new_nyq - cutoff) / (fs_hz / 2.0)
    numtaps, beta = signal.kaiserord(FIR_ATTENUATION_DB, width)
    numtaps = min(numtaps | 1, FIR_MAX_TAPS)  # odd: symmetric, zero phase when centred
    return signal.firwin(numtaps, cutoff, window=("kaiser", beta), fs=fs_hz)


def zero_phase_fir(x: np.ndarray, taps: np.ndarray) -> np.ndarray:
    """Apply a symmetric odd-length FIR centred (no delay), padding by odd reflection."""
    half = (taps.size - 1) // 2
    if x.size < 2:
        return x.astype(float, copy=True)
    padded = np.pad(x, half, mode="reflect", reflect_type="odd")
    return signal.oaconvolve(padded, taps, mode="valid")


def uniform_grid_ns(t0_ns: int, t1_ns: int, rate_hz: float) -> np.ndarray:
    """int64 grid t0 + round(k * 1e9 / rate) for every k that stays within [t0, t1]."""
    if not rate_hz > 0:
        raise ValueError(f"rate must be positive, got {rate_hz}")
    n = int(np.floor((t1_ns - t0_ns) * rate_hz / 1e9 + 1e-9)) + 1
    k = np.arange(max(n, 0), dtype=np.float64)
    return t0_ns + np.round(k * (1e9 / rate_hz)).astype(np.int64)


# --- per-column resampling ----------------------------------------------------------------
def column_method(name: str, dtype: pl.DataType) -> str:
    """The default resampling method of a column (see the module docstring)."""
    if not dtype.is_float():
        return "previous"
    if _ROTVEC.match(name):
        return "rotvec"
    if any(p.match(name) for p in _POSITION_PATTERNS):
        return "interp"
    return "antialias"


def _interp_cubic(ts: np.ndarray, ys: np.ndarray, tg: np.ndarray, covered: np.ndarray,
                  segs: list[tuple[int, int]], out: np.ndarray) -> None:
    for a, b in segs:
        lo, hi = ts[a], ts[b - 1]
        sel = covered & (tg >= lo) & (tg <= hi)
        if not sel.any():
            continue
        if b - a >= 4:
            out[sel] = CubicSpline(ts[a:b], ys[a:b], bc_type="not-a-knot")(tg[sel])
        elif b - a >= 2:
            out[sel] = np.interp(tg[sel], ts[a:b], ys[a:b])
        else:
            out[sel] = ys[a]


def _interp_antialias(ts: np.ndarray, ys: np.ndarray, tg: np.ndarray, covered: np.ndarray,
                      segs: list[tuple[int, int]], taps: np.ndarray | None, out: np.ndarray) -> None:
    if taps is not None:
        ys = ys.copy()
        for a, b in segs:
            ys[a:b] = zero_phase_fir(ys[a:b], taps)
    _interp_cubic(ts, ys, tg, covered, segs, out)


def _rotvec_slerp(ts: np.ndarray, rv: np.ndarray, tg: np.ndarray, covered: np.ndarray,
                  segs: list[tuple[int, int]]) -> np.ndarray:
    out = np.full((tg.size, 3), np.nan)
    for a, b in segs:
        sel = covered & (tg >= ts[a]) & (tg <= ts[b - 1])
        if not sel.any():
            continue
        if b - a == 1:
            out[sel] = rv[a]
            continue
        res = Slerp(ts[a:b], Rotation.from_rotvec(rv[a:b]))(tg[sel]).as_rotvec()
        # keep UR's representation: of v and v - 2 pi v/|v| (same rotation) take the one
        # nearer the previous input sample, so the columns do not jump at angle pi
        prev = rv[a:b][np.clip(np.searchsorted(ts[a:b], tg[sel], side="right") - 1, 0, b - a - 1)]
        ang = np.linalg.norm(res, axis=1, keepdims=True)
        alt = res - 2 * np.pi * res / np.where(ang > 0, ang, 1.0)
        use_alt = (np.linalg.norm(alt - prev, axis=1) < np.linalg.norm(res - prev, axis=1)) & (ang[:, 0] > 0)
        res[use_alt] = alt[use_alt]
        out[sel] = res
    return out


def _valid_mask(series: pl.Series) -> np.ndarray:
    valid = series.is_not_null().to_numpy()
    if series.dtype.is_float():
        valid &= np.isfinite(series.fill_null(0.0).to_numpy())
    return valid


def _signal_columns(df: pl.DataFrame) -> list[str]:
    return [c for c in df.columns if c not in TIME_COLUMNS]


def resample_methods(aligned: Mapping[str, pl.DataFrame], rate_hz: float,
                     methods: Mapping[str, str] | None = None) -> dict[str, str]:
    """The method used for every output column ``<stream>.<col>`` at ``rate_hz`` (for metadata).

    ``antialias`` columns of a stream sampled no faster than ``rate_hz`` are reported as
    ``interp`` (no filter is needed when the grid is at least as fine as the stream).
    """
    out: dict[str, str] = {}
    for stream, df in aligned.items():
        t = np.sort(df["t_ns"].to_numpy())
        period = median_period(t)
        fs = 1e9 / period if period > 0 else 0.0
        for col in _signal_columns(df):
            key = f"{stream}.{col}"
            m = (methods or {}).get(key) or column_method(col, df.schema[col])
            if m == "antialias" and (fs <= 0 or rate_hz >= fs):
                m = "interp"
            out[key] = m
    return out


def _check_methods(methods: Mapping[str, str] | None) -> None:
    for key, m in (methods or {}).items():
        if m not in METHODS:
            raise ValueError(f"unknown resampling method '{m}' for '{key}'; valid: {', '.join(METHODS)}")


def _resample_stream(stream: str, df: pl.DataFrame, grid: np.ndarray, rate_hz: float,
                     methods: Mapping[str, str]) -> dict[str, pl.Series]:
    t_ns = df["t_ns"].to_numpy().astype(np.int64)
    if not bool(np.all(t_ns[1:] > t_ns[:-1])):   # sorting copies every column: only when needed
        df = df.sort("t_ns").unique(subset="t_ns", keep="first", maintain_order=True)
        t_ns = df["t_ns"].to_numpy().astype(np.int64)
    t0 = int(grid[0]) if grid.size else 0
    ts = (t_ns - t0) * 1e-9
    tg = (grid - t0) * 1e-9
    cols = _signal_columns(df)
    valid = {c: _valid_mask(df[c]) for c in cols}
    # the stream is present where every column that has any data has data
    informative = [c for c in cols if valid[c].any()]
    row_ok = np.ones(t_ns.size, dtype=bool)
    for c in informative:
        row_ok &= valid[c]
    t_ok = ts[row_ok]
    period = median_period(t_ok)
    max_gap = GAP_FACTOR * period if period > 0 else 0.0
    stream_cov, _ = coverage(t_ok, tg, max_gap)
    fs = 1.0 / period if period > 0 else 0.0
    taps = antialias_taps(fs, rate_hz) if fs > 0 else None

    out: dict[str, pl.Series] = {}
    done_rotvec: set[str] = set()
    last_v, cached = None, None
    for c in cols:
        key = f"{stream}.{c}"
        dtype = df.schema[c]
        method = methods.get(key) or column_method(c, dtype)
        v = valid[c]
        if last_v is None or not np.array_equal(v, last_v):   # columns valid in the same rows share these
            tc = ts[v]
            cached = (tc, *coverage(tc, tg, max_gap), segment_bounds(tc, max_gap))
            last_v = v
        tc, cov, idx, segs = cached
        cov = cov.copy()
        if c in informative:
            cov &= stream_cov
        if method == "previous":
            vals = df[c].filter(pl.Series(v))
            take = np.where(cov, np.clip(idx, 0, max(tc.size - 1, 0)), 0)
            series = vals.gather(take) if tc.size else pl.Series(c, [None] * tg.size, dtype=dtype)
            out[key] = series.alias(key).scatter(np.flatnonzero(~cov), None) if (~cov).any() else series.alias(key)
            continue
        if not dtype.is_float():
            raise ValueError(f"method '{method}' needs a float column, '{key}' is {dtype}")
        y = df[c].fill_null(np.nan).to_numpy().astype(float)[v]
        res = np.full(tg.size, np.nan)
        if method == "rotvec":
            m = _ROTVEC.match(c)
            if m is not None and c not in done_rotvec:
                names = [f"{m.group(1)}_TCP_pose_{k}" for k in (3, 4, 5)]
                if all(n in df.columns for n in names):
                    ok = valid[names[0]] & valid[names[1]] & valid[names[2]]
                    trv = ts[ok]
                    cov3, _ = coverage(trv, tg, max_gap)
                    cov3 &= stream_cov
                    rv = df.select(names).to_numpy().astype(float)[ok]
                    res3 = _rotvec_slerp(trv, rv, tg, cov3, segment_bounds(trv, max_gap))
                    for k, n in enumerate(names):
                        out[f"{stream}.{n}"] = pl.Series(f"{stream}.{n}", res3[:, k]).fill_nan(None)
                        done_rotvec.add(n)
                    continue
            if c in done_rotvec:
                continue
            method = "interp"  # a lone rotation-vector component: treat as an angle
        if method == "interp":
            _interp_cubic(tc, y, tg, cov, segs, res)
        elif method == "antialias":
            _interp_antialias(tc, y, tg, cov, segs, taps, res)
        else:
            raise ValueError(f"unknown resampling method '{method}' for '{key}'")
        out[key] = pl.Series(key, res).fill_nan(None)
    out[f"{stream}.gap"] = pl.Series(f"{stream}.gap", ~stream_cov)
    # keep the input's column order (rotvec triples may have been filled out of order)
    order = [f"{stream}.{c}" for c in cols] + [f"{stream}.gap"]
    return {k: out[k] for k in order}


def resample_views(aligned: dict[str, pl.DataFrame], rate_hz: float, *,
                   methods: Mapping[str, str] | None = None) -> pl.DataFrame:
    """Uniform grid on the reference clock over the robot stream's span; columns '<stream>.<col>' for the signal
    columns of each stream, null inside gaps, '<stream>.gap' bool; positions/angles interpolated, signals anti-alias
    filtered before downsampling, nothing interpolated across gaps (a gap = spacing > 1.5x the stream's median period).

    ``aligned`` maps stream names to tables with ``t_ns`` on the reference clock (``t_device_ns``
    is dropped); ``robot`` is required. ``methods`` overrides the method of a '<stream>.<col>'.
    """
    if "robot" not in aligned:
        raise ValueError("resample_views needs the 'robot' stream: its span defines the grid")
    if not rate_hz > 0 or not np.isfinite(rate_hz):
        raise ValueError(f"rate must be a positive number of Hz, got {rate_hz}")
    _check_methods(methods)
    robot_t = aligned["robot"]["t_ns"]
    if robot_t.len() == 0:
        raise ValueError("the robot stream is empty")
    grid = uniform_grid_ns(int(robot_t.min()), int(robot_t.max()), rate_hz)
    columns: dict[str, pl.Series] = {"t_ns": pl.Series("t_ns", grid, dtype=pl.Int64)}
    for stream in sorted(aligned, key=lambda s: (s != "robot", s)):
        df = aligned[stream]
        if df.height == 0:
            columns[f"{stream}.gap"] = pl.Series(f"{stream}.gap", np.ones(grid.size, dtype=bool))
            continue
        columns.update(_resample_stream(stream, df, grid, float(rate_hz), dict(methods or {})))
    return pl.DataFrame(columns)
