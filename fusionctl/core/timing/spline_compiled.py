"""KnotSpline's evaluation in one compiled pass (numba): the interval search, the interval's
coefficients and the values with their slopes, point by point, in KnotSpline's order of
operations (the same bits as its NumPy path: tests/core/test_timing.py). Used where the
NumPy path would compute the coefficients per evaluation (a one-hour log's spline); imported
only then (numba's start-up stays out of short runs). Arrays only.
"""

from __future__ import annotations

import numpy as np

from fusionctl.core.filters.ekf_compiled import compiled

WALK = 4     # knots a point's interval may lie beyond the previous point's before a bisection


@compiled
def _interval(x: np.ndarray, v: float, i: int) -> int:
    """``clip(searchsorted(x, v, "right") - 1, 0, len(x) - 2)``, searched from the interval
    ``i`` of the previous point (sorted points: a step or two), else by bisection."""
    m = x.size
    if v != v:                                # NaN sorts last
        return m - 2
    for _ in range(WALK):
        if i < m - 2 and x[i + 1] <= v:
            i += 1
        elif i > 0 and x[i] > v:
            i -= 1
        else:
            return i
    if (i == m - 2 or v < x[i + 1]) and (i == 0 or x[i] <= v):
        return i
    lo, hi = 0, m
    while lo < hi:
        mid = (lo + hi) // 2
        if x[mid] <= v:
            lo = mid + 1
        else:
            hi = mid
    return min(max(lo - 1, 0), m - 2)


@compiled
def evaluate(x: np.ndarray, y: np.ndarray, s: np.ndarray, last: np.ndarray, xe: np.ndarray,
             out: np.ndarray, dout: np.ndarray, slopes: bool) -> None:
    """Fill ``out`` (len(xe), Q) with the spline's values at ``xe`` and, ``slopes``, ``dout``
    with its first derivatives: knots ``x``, values ``y`` and slopes ``s`` (M, Q), ``last`` the
    last interval's cubic and quadratic coefficients (2, Q)."""
    m = x.size
    q = y.shape[1]
    i = 0
    for n in range(xe.size):
        v = xe[n]
        i = _interval(x, v, i)
        h = x[i + 1] - x[i]
        z = v - x[i]
        z2 = z * z
        z3 = z2 * z
        for j in range(q):
            s0 = s[i, j]
            if i == m - 2:
                c0 = last[0, j]
                c1 = last[1, j]
            else:       # CubicHermiteSpline's order of operations (KnotSpline._coefficients)
                slope = (y[i + 1, j] - y[i, j]) / h
                c0 = ((s0 + s[i + 1, j]) - 2.0 * slope) / h
                c1 = (slope - s0) / h - c0
                c0 = c0 / h
            if slopes:
                dout[n, j] = (c1 * (2.0 * z) + s0) + c0 * (3.0 * z2)
            out[n, j] = (((0.0 + y[i, j]) + s0 * z) + c1 * z2) + c0 * z3
