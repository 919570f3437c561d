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
span, are null and ``<stream>.gap`` is true there. Arrays only (numpy/scipy), no file I/O:
the tables are resampled by fusionctl.stages.views, which calls these primitives.
"""

from __future__ import annotations

import re

import numpy as np
from scipy import signal
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation, Slerp

GAP_FACTOR = 1.5          # a spacing above GAP_FACTOR x median period is a gap
ANTIALIAS_FRACTION = 0.8  # low-pass cutoff as a fraction of the new Nyquist frequency
FIR_ATTENUATION_DB = 60.0
FIR_MAX_TAPS = 2001

METHODS = ("interp", "rotvec", "antialias", "previous")

_POSITION_PATTERNS = [re.compile(p) for p in (
    r"^(actual|target)_q_\d+$", r"^(actual|target)_TCP_pose_[0-2]$", r"^distance_\d+$",
    r"^[xyz]$", r"^quat_[wxyz]$", r"^mat_\d\d$", r"^q(_motor)?_\d+$",
    r"^(tcp|smr|cmd|smr_tracker)_[xyz]$", r"^timestamp$",
)]
ROTVEC_COLUMN = re.compile(r"^(actual|target)_TCP_pose_([3-5])$")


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
def column_method(name: str, is_float: bool) -> str:
    """The default resampling method of a column named ``name`` (see the module docstring);
    ``is_float``: it holds floats (else it is resampled as ``previous``)."""
    if not is_float:
        return "previous"
    if ROTVEC_COLUMN.match(name):
        return "rotvec"
    if any(p.match(name) for p in _POSITION_PATTERNS):
        return "interp"
    return "antialias"


def interp_cubic(ts: np.ndarray, ys: np.ndarray, tg: np.ndarray, covered: np.ndarray,
                 segs: list[tuple[int, int]], out: np.ndarray) -> None:
    """``out[covered]`` from samples ``ys`` at sorted times ``ts`` on grid times ``tg``: a
    not-a-knot cubic spline per gap-free segment ``segs`` (linear for 2-3 samples)."""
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


def interp_antialias(ts: np.ndarray, ys: np.ndarray, tg: np.ndarray, covered: np.ndarray,
                     segs: list[tuple[int, int]], taps: np.ndarray | None, out: np.ndarray) -> None:
    """As ``interp_cubic`` after the FIR ``taps`` (None: none) filtered each segment."""
    if taps is not None:
        ys = ys.copy()
        for a, b in segs:
            ys[a:b] = zero_phase_fir(ys[a:b], taps)
    interp_cubic(ts, ys, tg, covered, segs, out)


def rotvec_slerp(ts: np.ndarray, rv: np.ndarray, tg: np.ndarray, covered: np.ndarray,
                 segs: list[tuple[int, int]]) -> np.ndarray:
    """UR rotation vectors ``rv`` (N x 3, rad) at ``ts`` on ``tg``: spherical interpolation
    per segment, kept in UR's representation; NaN where not covered."""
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
