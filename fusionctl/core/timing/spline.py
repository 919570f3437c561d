"""The fit's interpolation of the reference: a not-a-knot cubic spline that keeps only its
knot slopes and evaluates in blocks (a one-hour robot log is 1.8 M knots). Arrays only."""

from __future__ import annotations

import numpy as np
from scipy.interpolate import CubicSpline


class KnotSpline:
    """Not-a-knot cubic spline through the columns of ``y`` (M knots x Q) at the knots ``x``.

    The same numbers as ``CubicSpline(x, y, axis=0)``, to the last bit (tests/core/test_timing.py;
    except with exactly 3 knots, where scipy's dense solve rounds by the column count), in less
    memory: it keeps the knot slopes beside ``y`` (8 bytes per knot and column instead
    of the 32 of the polynomial coefficients, built one column at a time) and evaluates in
    blocks of ``BLOCK`` points. A one-hour robot log is 1.8 M knots. When the two higher
    coefficients of every interval take at most ``COEFFICIENT_BYTES`` they are computed once
    (the fit evaluates the spline hundreds of times; a run of seconds: about 2x faster), else
    (an hour-long log) at each point of each evaluation, in one compiled pass
    (``spline_compiled.evaluate``: the same operations, the same bits).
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
            spl = CubicSpline(self.x, self.y[:, j])
            self.s[:-1, j] = spl.c[2]  # CubicSpline keeps the slope at each interval's left knot...
            self.last[:, j] = spl.c[:2, -1]  # ...and not the one at the last knot: keep what needs it
        self.coefficients = None       # (c0, c1) of every interval, when they fit COEFFICIENT_BYTES
        if 16 * (m - 1) * q <= self.COEFFICIENT_BYTES:
            self.coefficients = self._coefficients(np.arange(m - 1))

    def _coefficients(self, i: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The cubic and quadratic coefficients (c0, c1) of the intervals ``i``, computed as
        CubicHermiteSpline does, in its order of operations (the last interval's: scipy's)."""
        x, y, s = self.x, self.y, self.s
        h = (x[i + 1] - x[i])[:, None]
        s0 = np.take(s, i, axis=0)     # row gathers: np.take is 3x faster than s[i]
        slope = np.take(y, i + 1, axis=0) - np.take(y, i, axis=0)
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
        return c0, c1

    def __call__(self, xe: np.ndarray, slopes: bool = False) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """(len(xe), Q) values; beyond the knots the end polynomials extend (as CubicSpline).
        ``slopes``: also the (len(xe), Q) first derivatives (per unit of x), from the same
        intervals' coefficients (the values are the same bits either way)."""
        x, y, s = self.x, self.y, self.s
        m = x.size
        out = np.empty((len(xe), y.shape[1]))
        dout = np.empty((len(xe), y.shape[1])) if slopes else None
        if self.coefficients is None:   # one compiled pass, coefficients per point (the same operations)
            from fusionctl.core.timing.spline_compiled import evaluate

            evaluate(x, y, s, self.last, np.ascontiguousarray(xe, dtype=float), out,
                     out if dout is None else dout, slopes)
            return out if dout is None else (out, dout)
        for a in range(0, len(xe), self.BLOCK):
            xb = xe[a:a + self.BLOCK]
            i = _interval_index(x, xb)
            np.clip(i, 0, m - 2, out=i)
            c0, c1 = np.take(self.coefficients[0], i, axis=0), np.take(self.coefficients[1], i, axis=0)
            # PPoly's evaluation: c3 + c2 z + c1 z^2 + c0 z^3, summed in this order
            z = (xb - x[i])[:, None]
            z2 = z * z
            z3 = z2 * z
            r = out[a:a + self.BLOCK]
            np.add(0.0, np.take(y, i, axis=0), out=r)
            s0 = np.take(s, i, axis=0)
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
