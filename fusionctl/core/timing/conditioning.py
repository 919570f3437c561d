"""Signal conditioning on sampled data: zero-phase low-pass per gap-free segment, gridding.

Times in seconds; a gap is a spacing above ``GAP_FACTOR`` x the median period
(fusionctl.core.resample). Arrays only.
"""

from __future__ import annotations

import numpy as np
from scipy import signal

from fusionctl.core.resample import GAP_FACTOR, coverage, median_period, segment_bounds


def segments(t: np.ndarray, valid: np.ndarray, max_gap: float | None = None):
    """(indices of the valid samples, their times, median period, gap-free [start, stop) runs)."""
    idx = np.flatnonzero(valid)
    tv = t[idx]
    period = median_period(tv)
    gap = max_gap if max_gap is not None else GAP_FACTOR * period
    return idx, tv, period, segment_bounds(tv, gap)


def lowpass(t: np.ndarray, y: np.ndarray, valid: np.ndarray, cutoff_hz: float, *,
            derivative: int = 0, trim: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Zero-phase 4th-order Butterworth low-pass (optionally of the 1st/2nd time derivative).

    Applied per gap-free segment of the valid samples of ``y`` (N or N x C) at times ``t``
    (s); segments too short to filter are dropped and, with ``trim``, 1/cutoff at each
    segment edge is marked invalid (filter transients). Returns (filtered, valid).
    """
    y2 = np.asarray(y, dtype=float).reshape(len(t), -1)
    out = np.full(y2.shape, np.nan)
    ok = np.zeros(len(t), dtype=bool)
    idx, tv, period, segs = segments(t, valid)
    if period <= 0:
        return out.reshape(np.shape(y)), ok
    fs = 1.0 / period
    sos = signal.butter(4, min(cutoff_hz, 0.45 * fs), fs=fs, output="sos")
    edge = 1.0 / cutoff_hz if trim else 0.0
    min_len = max(40, int(3 * edge * fs))
    for a, b in segs:
        if b - a < min_len:
            continue
        sel = idx[a:b]
        for c in range(y2.shape[1]):  # one column at a time: the same numbers, a third of the temporaries
            seg = y2[sel, c]
            for _ in range(derivative):
                seg = np.gradient(seg, tv[a:b])
            out[sel, c] = signal.sosfiltfilt(sos, seg)
        keep = (tv[a:b] >= tv[a] + edge) & (tv[a:b] <= tv[b - 1] - edge)
        ok[sel[keep]] = True
    return out.reshape(np.shape(y)), ok


def to_grid(t: np.ndarray, y: np.ndarray, valid: np.ndarray, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation of the valid samples onto ``grid`` with the gap mask."""
    y2 = np.asarray(y, dtype=float).reshape(len(t), -1)
    idx = np.flatnonzero(valid)
    tv = t[idx]
    cov, _ = coverage(tv, grid, GAP_FACTOR * median_period(tv))
    out = np.zeros((grid.size, y2.shape[1]))
    if idx.size >= 2:
        for c in range(y2.shape[1]):
            out[cov, c] = np.interp(grid[cov], tv, y2[idx, c])
    return out, cov

