"""The fit's interpolation of the reference: a not-a-knot cubic spline that keeps only its
knot slopes and evaluates in blocks (a one-hour robot log is 1.8 M knots). Arrays only."""

from __future__ import annotations

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.linalg import solve_banded


class KnotSpline:
    """Not-a-knot cubic spline through the columns of ``y`` (M knots x Q) at the knots ``x``.

    The same numbers as ``CubicSpline(x, y, axis=0)``, to the last bit (tests/core/test_timing.py;
    except with exactly 3 knots, where scipy's dense solve rounds by the column count), in less
    memory: it keeps the knot slopes beside ``y`` (8 bytes per knot and column instead
    of the 32 of the polynomial coefficients, built one column at a time) and evaluates in
    blocks of ``BLOCK`` points. A one-hour robot log is 1.8 M knots. When the two higher
    coefficients of every interval take at most ``COEFFICIENT_BYTES`` they are computed once
    (the fit evaluates the spline hundreds of times; a run of seconds: about 2x faster), else
    at each evaluation for the intervals it needs (the same operations: the same bits).
    """

    BLOCK = 16384
    COEFFICIENT_BYTES = 64 << 20

    def __init__(self, x: np.ndarray, y: np.ndarray):
        self.x = np.ascontiguousarray(x, dtype=float)
        # C-contiguous (a copy only of a column slice such as regressor_basis's): np.take of rows
        # of a strided view copies the whole array first (one-hour log: 30 ms a gather, not 0.1)
        self.y = np.ascontiguousarray(y, dtype=float)
        m, q = self.y.shape
        self.s = np.zeros((m, q))
        self.last = np.empty((2, q))   # the last interval's cubic and quadratic coefficients
        for j in range(q):
            if m >= 4:
                self.s[:, j], self.last[:, j] = _not_a_knot(self.x, self.y[:, j])
            else:                      # CubicSpline's special cases (2 knots: a line, 3: a parabola)
                spl = CubicSpline(self.x, self.y[:, j])
                self.s[:-1, j] = spl.c[2]
                self.last[:, j] = spl.c[:2, -1]
        self.coefficients = None       # (c0, c1) of every interval, when they fit COEFFICIENT_BYTES
        if 16 * (m - 1) * q <= self.COEFFICIENT_BYTES:
            self.coefficients = self._coefficients(np.arange(m - 1))

    def _coefficients(self, i: np.ndarray, gathered: list | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The cubic and quadratic coefficients (c0, c1) of the intervals ``i``, computed as
        CubicHermiteSpline does, in its order of operations (the last interval's: scipy's).
        ``gathered``: receives the rows y[i] and s[i] it gathered (the evaluation needs them)."""
        x, y, s = self.x, self.y, self.s
        h = (x[i + 1] - x[i])[:, None]
        s0 = np.take(s, i, axis=0)     # row gathers: np.take is 3x faster than s[i]
        y0 = np.take(y, i, axis=0)
        slope = np.take(y, i + 1, axis=0) - y0
        slope /= h
        c0 = s0 + np.take(s, i + 1, axis=0)
        c0 -= 2 * slope
        c0 /= h
        c1 = slope - s0
        c1 /= h
        c1 -= c0
        c0 /= h
        end = i == x.size - 2
        if end.any():
            c0[end] = self.last[0]
            c1[end] = self.last[1]
        if gathered is not None:
            gathered[:] = [y0, s0]
        return c0, c1

    def __call__(self, xe: np.ndarray, slopes: bool = False) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """(len(xe), Q) values; beyond the knots the end polynomials extend (as CubicSpline).
        ``slopes``: also the (len(xe), Q) first derivatives (per unit of x), from the same
        intervals' coefficients (the values are the same bits either way)."""
        x, y, s = self.x, self.y, self.s
        m = x.size
        out = np.empty((len(xe), y.shape[1]))
        dout = np.empty((len(xe), y.shape[1])) if slopes else None
        for a in range(0, len(xe), self.BLOCK):
            xb = xe[a:a + self.BLOCK]
            i = _interval_index(x, xb)
            np.clip(i, 0, m - 2, out=i)
            rows: list = []
            if self.coefficients is None:
                c0, c1 = self._coefficients(i, rows)
            else:
                c0, c1 = np.take(self.coefficients[0], i, axis=0), np.take(self.coefficients[1], i, axis=0)
            y0, s0 = rows or (np.take(y, i, axis=0), np.take(s, i, axis=0))
            # PPoly's evaluation: c3 + c2 z + c1 z^2 + c0 z^3, summed in this order
            z = (xb - x[i])[:, None]
            z2 = z * z
            z3 = z2 * z
            r = out[a:a + self.BLOCK]
            np.add(0.0, y0, out=r)
            if dout is not None:   # d/dz: c2 + 2 c1 z + 3 c0 z^2
                d = dout[a:a + self.BLOCK]
                np.multiply(c1, 2.0 * z, out=d)
                d += s0
                d += c0 * (3.0 * z2)
            s0 *= z
            r += s0
            c1 *= z2
            r += c1
            c0 *= z3
            r += c0
        return out if dout is None else (out, dout)


def _interval_index(x: np.ndarray, xb: np.ndarray) -> np.ndarray:
    """``np.searchsorted(x, xb, side="right") - 1`` for sorted knots ``x``, searched only among
    the knots between min(xb) and max(xb) (the same indices; a block of points spans a few
    thousand of a one-hour log's 1.8 M knots, which then stay in cache)."""
    lo_v, hi_v = xb.min(initial=np.inf), xb.max(initial=-np.inf)
    if not (lo_v <= hi_v):          # empty, or a NaN: the plain search
        return np.searchsorted(x, xb, side="right") - 1
    lo = int(np.searchsorted(x, lo_v, side="right"))
    hi = int(np.searchsorted(x, hi_v, side="right"))
    i = np.searchsorted(x[lo:hi], xb, side="right")
    i += lo - 1
    return i


def _not_a_knot(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The knot slopes of ``CubicSpline(x, y)`` (1-D ``y``, at least 4 knots, not-a-knot ends)
    and its last interval's cubic and quadratic coefficients: scipy's tridiagonal system and
    solver, in its order of operations (the same bits), without the polynomial coefficients
    of every interval that CubicSpline builds beside them (32 bytes a knot)."""
    dx = np.diff(x)
    slope = np.diff(y) / dx
    A = np.zeros((3, x.size))              # banded: upper, main and lower diagonals
    b = np.empty(x.size)
    A[1, 1:-1] = 2 * (dx[:-1] + dx[1:])
    A[0, 2:] = dx[:-1]
    A[-1, :-2] = dx[1:]
    b[1:-1] = 3 * (dx[1:] * slope[:-1] + dx[:-1] * slope[1:])
    A[1, 0] = dx[1]
    A[0, 1] = x[2] - x[0]
    d = x[2] - x[0]
    b[0] = ((dx[0] + 2 * d) * dx[1] * slope[0] + dx[0] ** 2 * slope[1]) / d
    A[1, -1] = dx[-2]
    A[-1, -2] = x[-1] - x[-3]
    d = x[-1] - x[-3]
    b[-1] = (dx[-1] ** 2 * slope[-2] + (2 * d + dx[-1]) * dx[-2] * slope[-1]) / d
    s = solve_banded((1, 1), A, b.reshape(x.size, -1), overwrite_ab=True, overwrite_b=True,
                     check_finite=False).reshape(x.size)
    t = (s[-2] + s[-1] - 2 * slope[-1]) / dx[-1]     # CubicHermiteSpline's last interval
    return s, np.array([t / dx[-1], (slope[-1] - s[-2]) / dx[-1] - t])
