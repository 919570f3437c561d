"""The continuous offset/drift fit: residuals of device samples against the interpolated
reference, nuisance parameters projected out, and the fit's uncertainty.

Offsets in s, drifts in ppm, times in s relative to a shared base. Arrays only.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import signal
from scipy.interpolate import CubicSpline
from scipy.optimize import least_squares

from fusionctl.core.registration import rigid_fit

BLOCK_S = 0.5  # s: residuals are taken as independent between blocks this long (uncertainty)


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
        for a in range(0, len(xe), self.BLOCK):
            xb = xe[a:a + self.BLOCK]
            i = _interval_index(x, xb)
            np.clip(i, 0, m - 2, out=i)
            if self.coefficients is None:
                c0, c1 = self._coefficients(i)
            else:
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


def regressor_basis(t_ref: np.ndarray, s_ref: np.ndarray, valid_ref: np.ndarray,
                     extra: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """The distinct reference series the fit interpolates: (M, Q) columns and cols (C, K), the
    column of regressor k of channel c (k = 0: the prediction ``s_ref``, filled linearly where
    it is not valid; k >= 1: ``extra`` (M x C x K-1), NaN as 0). The IMU's extra regressors are
    its other axes, so they share columns."""
    m, channels = s_ref.shape
    k_all = 1 if extra is None else 1 + extra.shape[2]
    basis = np.empty((m, channels * k_all))
    cols = np.zeros((channels, k_all), dtype=np.intp)
    good = None if valid_ref.all() else np.flatnonzero(valid_ref)
    q = 0
    for c in range(channels):
        for k in range(k_all):
            out = basis[:, q]
            if k == 0:
                out[:] = s_ref[:, c] if good is None else np.interp(t_ref, t_ref[good], s_ref[good, c])
            else:
                out[:] = extra[:, c, k - 1]
                np.nan_to_num(out, copy=False)
            same = next((j for j in range(q) if np.array_equal(basis[:, j].view(np.int64), out.view(np.int64))),
                        None)
            cols[c, k] = q if same is None else same
            q += same is None
    return basis[:, :q], cols


class ClockProblem:
    """Residuals of device samples against the interpolated reference for a clock (offset, drift).

    ``basis`` and ``cols`` are ``regressor_basis``'s: the prediction of each channel and
    further regressors (e.g. speed-dependent gain terms) that enter the nuisance fit linearly
    beside it. The problem keeps ``basis`` (a copy only when it is a strided view).
    """

    MEMO = 8
    MEMO_BYTES = 8 << 20     # a one-hour log's residuals (28 MB) are not kept

    def __init__(self, t_ref, basis, cols, t_dev, s_dev, sel, epoch, nuisance):
        self.channels, self.k = cols.shape
        self.cols = cols
        self.spline = KnotSpline(t_ref, basis)
        self.distinct = bool(np.array_equal(cols.ravel(), np.arange(cols.size)))
        self.t_dev = t_dev[sel]
        self.y = s_dev[sel]
        self.epoch = epoch
        self.nuisance = nuisance
        self._memo: list[tuple] = []     # (key, mask, fixed, residual, Jacobian or None), newest first

    def predict(self, offset_s: float, drift_ppm: float, t_dev: np.ndarray | None = None, slopes: bool = False):
        """(N, C, K) regressors at the mapped device times; [:, :, 0] is the prediction.
        ``slopes``: also their time derivatives (N, C, K), per s of reference time."""
        t = self.t_dev if t_dev is None else t_dev
        mapped = t + offset_s + drift_ppm * 1e-6 * (t - self.epoch)
        if not slopes:
            return self._arrange(self.spline(mapped), len(t))
        values, d = self.spline(mapped, slopes=True)
        return self._arrange(values, len(t)), self._arrange(d, len(t))

    def _arrange(self, values: np.ndarray, n: int) -> np.ndarray:
        if self.distinct:
            return values.reshape(n, self.channels, self.k)
        # np.take keeps C order (v[:, cols] would not, and the fit's sums then round differently)
        return np.take(values, self.cols, axis=1)

    def fit_nuisance(self, pred: np.ndarray, y: np.ndarray):
        """The nuisance parameters that fit ``y`` best given the regressors ``pred``: (R, t) of
        ``rigid_fit``, or per channel the coefficients of its K regressors and its bias."""
        if self.nuisance == "rigid":
            T = rigid_fit(pred[:, :, 0], y)
            return T[:3, :3], T[:3, 3]
        return self._fit_gain(pred, y)[0]

    def _fit_gain(self, pred: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
        """The gain model's coefficients (C, K+1) and each channel's normal-matrix pseudo-inverse."""
        fits = [_gain_solve(pred[:, c, :], y[:, c]) for c in range(self.channels)]
        return np.array([f[0] for f in fits]), [f[1] for f in fits]

    def apply(self, pred: np.ndarray, params) -> np.ndarray:
        if self.nuisance == "rigid":
            R, t = params
            return _rows_times(pred[:, :, 0], R) + t
        return np.einsum("nck,ck->nc", pred, params[:, :-1]) + params[:, -1]

    def _lookup(self, key, mask, fixed, jacobian: bool):
        for k, m, f, r, J in self._memo:
            if k == key and m is mask and f is fixed and (J is not None or not jacobian):
                return r, J
        return None

    def residual(self, offset_s: float, drift_ppm: float, mask: np.ndarray | None = None,
                 fixed=None) -> np.ndarray:
        """(N, C) device samples minus the model at (offset_s, drift_ppm), read-only. The last
        ``MEMO`` results of at most ``MEMO_BYTES`` are kept: the fit asks again for some of
        them (a refinement starts where the last stopped, the covariance at the solution)."""
        key = (float(offset_s).hex(), float(drift_ppm).hex())
        hit = self._lookup(key, mask, fixed, False)
        if hit is not None:
            return hit[0]
        t, y = (self.t_dev, self.y) if mask is None else (self.t_dev[mask], self.y[mask])
        pred = self.predict(offset_s, drift_ppm, t)  # masked: the spline only where it is needed
        params = fixed if fixed is not None else self.fit_nuisance(pred, y)
        return self._keep(key, mask, fixed, y - self.apply(pred, params), None)[0]

    def residual_jacobian(self, offset_s: float, drift_ppm: float, mask: np.ndarray | None = None,
                          fixed=None) -> tuple[np.ndarray, np.ndarray]:
        """``residual`` and its exact Jacobian (N, C, 2) by (offset s, drift ppm), read-only.

        The regressors' time derivatives are the spline's own; the nuisance refitted at every
        (offset, drift) (``fixed`` None) enters by variable projection: for the linear gain
        model the full derivative of the projected residual (Golub-Pereyra), for the rigid one
        its first-order part (the residual's derivative projected off the rigid motions; the
        term dropped scales with the residual, and the gradient J^T r is exact either way).
        """
        key = (float(offset_s).hex(), float(drift_ppm).hex())
        hit = self._lookup(key, mask, fixed, True)
        if hit is not None:
            return hit
        t, y = (self.t_dev, self.y) if mask is None else (self.t_dev[mask], self.y[mask])
        pred, slope = self.predict(offset_s, drift_ppm, t, slopes=True)
        dt_ddrift = 1e-6 * (t - self.epoch)     # s of mapped time per ppm (per s of offset: 1)
        ginvs = None
        if fixed is not None:
            params = fixed
        elif self.nuisance == "rigid":
            params = self.fit_nuisance(pred, y)
        else:
            params, ginvs = self._fit_gain(pred, y)
        r = self.apply(pred, params)
        np.subtract(y, r, out=r)                 # y - model, in the model's array
        J = np.empty((*r.shape, 2))
        if self.nuisance == "rigid":
            R = params[0]
            v = _rows_times(slope[:, :, 0], R)       # d(model)/dt at fixed (R, t)
            rigid = None if fixed is not None else _RigidMotions(_rows_times(pred[:, :, 0], R))
            for p, w in enumerate((None, dt_ddrift)):
                Jp = -v if w is None else v * -w[:, None]
                if rigid is not None:
                    rigid.project_off(Jp)
                J[..., p] = Jp
            return self._keep(key, mask, fixed, r, J)
        # -d(model)/dt at fixed coefficients (negated coefficients: the same bits, negated)
        np.einsum("nck,ck->nc", slope, -params[:, :-1], out=J[..., 0])
        np.multiply(J[..., 0], dt_ddrift[:, None], out=J[..., 1])
        if ginvs is not None:
            g = np.empty((len(t), 2))             # d(model)/d(offset, drift), then r times dt/d(...)
            rw = np.empty((len(t), 2))
            for c in range(self.channels):
                np.negative(J[:, c, 0], out=g[:, 0])
                np.multiply(g[:, 0], dt_ddrift, out=g[:, 1])
                rw[:, 0] = r[:, c]
                np.multiply(r[:, c], dt_ddrift, out=rw[:, 1])
                # X^T g - dX^T r, with X = [regressors, 1] and dX = [slopes * dt/dtheta, 0]
                v = np.vstack([pred[:, c, :].T @ g - slope[:, c, :].T @ rw, g.sum(axis=0)])
                u = ginvs[c] @ v
                J[:, c, :] += _rows_times(pred[:, c, :], u[:-1].T) + u[-1]
        return self._keep(key, mask, fixed, r, J)

    def _keep(self, key, mask, fixed, r: np.ndarray, J: np.ndarray | None):
        """(r, J), read-only, remembered when small."""
        r.flags.writeable = False
        if J is not None:
            J.flags.writeable = False
        if r.nbytes + (0 if J is None else J.nbytes) <= self.MEMO_BYTES:
            self._memo = [(key, mask, fixed, r, J), *self._memo[:self.MEMO - 1]]
        return r, J


def _gain_solve(X: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least squares ``y ~ X b + bias`` by normal equations summed in blocks of
    ``GRAM_BLOCK`` rows (no copy of the design matrix): (b then bias, (K+1) and the
    pseudo-inverse of [X, 1]^T [X, 1]). Columns are scaled to unit RMS first and directions
    whose eigenvalue is below ``GRAM_RCOND`` of the largest dropped (as lstsq's rank cut)."""
    n, k = X.shape
    G = np.zeros((k + 1, k + 1))
    m = np.zeros(k + 1)
    for a in range(0, n, GRAM_BLOCK):
        Xb, yb = X[a:a + GRAM_BLOCK], y[a:a + GRAM_BLOCK]
        G[:k, :k] += Xb.T @ Xb
        colsum = Xb.sum(axis=0)
        G[:k, k] += colsum
        m[:k] += Xb.T @ yb
        m[k] += yb.sum()
    G[k, :k] = G[:k, k]
    G[k, k] = n
    scale = np.sqrt(np.diag(G) / n)
    scale[scale == 0] = 1.0
    Gs = G / np.outer(scale, scale)
    w, V = np.linalg.eigh(Gs)
    keep = w > GRAM_RCOND * w[-1]
    inv_s = (V[:, keep] / w[keep]) @ V[:, keep].T
    ginv = inv_s / np.outer(scale, scale)
    return ginv @ m, ginv


GRAM_BLOCK = 65536      # rows a block of the normal equations (a few MB of temporaries)
GRAM_RCOND = 1e-12      # eigenvalue cut of the scaled normal matrix (singular values below 1e-6)


def _rows_times(a: np.ndarray, m: np.ndarray) -> np.ndarray:
    """``a @ m.T`` for a tall (N, k) ``a`` and a small ``m``, as ``(m @ a.T).T``: BLAS takes
    20-30x longer for the first form with k of a few (1.8 M x 3 by 3 x 3: 0.6 s, not 0.02)."""
    return (m @ a.T).T


class _RigidMotions:
    """The rigid motions of the points ``q`` (N, 3): translations and rotations w x (q - mean q)."""

    def __init__(self, q: np.ndarray):
        self.qc = q - q.mean(axis=0)
        S = self.qc.T @ self.qc
        self.M = np.trace(S) * np.eye(3) - S     # <w_j x qc, w_k x qc>

    def project_off(self, v: np.ndarray) -> None:
        """Remove from the (N, 3) field ``v``, in place, its least-squares part along them."""
        C = self.qc.T @ v                         # sum of qc x v: the antisymmetric part of C
        b = np.array([C[1, 2] - C[2, 1], C[2, 0] - C[0, 2], C[0, 1] - C[1, 0]])
        a = np.linalg.lstsq(self.M, b, rcond=None)[0]
        cross = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])  # a x
        shift = _rows_times(self.qc, cross)
        shift += v.mean(axis=0)
        v -= shift


TOLERANCE = 1e-8                      # least_squares' xtol, ftol and gtol: far below the fit's sigma (1e-12: 1.3x the CPU, mapping errors vs the true clocks within 0.5 us; docs/timing.md)


def _least_squares(fun_jac, x0: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """argmin |r(x)|^2 within [lo, hi] (scipy's trust-region reflective method); ``fun_jac(x)``
    gives (r, dr/dx), both from one evaluation: scipy asks for the Jacobian where it last
    evaluated the residuals."""
    last: dict = {}

    def fun(x: np.ndarray) -> np.ndarray:
        r, J = fun_jac(x)
        last.update(x=x.copy(), J=J)
        return r

    def jac(x: np.ndarray, *_) -> np.ndarray:
        return last["J"] if np.array_equal(last.get("x"), x) else fun_jac(x)[1]

    x0 = np.clip(np.asarray(x0, float), lo, hi)
    return least_squares(fun, x0, jac=jac, bounds=(lo, hi), method="trf", x_scale="jac",
                         xtol=TOLERANCE, ftol=TOLERANCE, gtol=TOLERANCE).x


def refine(problem: ClockProblem, offset0: float, drift0: float, *, fit_drift: bool, max_drift_ppm: float,
            mask: np.ndarray | None = None, fixed=None, span_ms: float = 50.0,
            prior_weight: float = 0.0) -> np.ndarray:
    """Least-squares (offset, drift) around (offset0, drift0); x in (ms from offset0, ppm).

    ``prior_weight`` w adds the residual w * drift_ppm: a zero-mean Gaussian prior on the drift.
    """
    if fit_drift:
        def fun(x):
            r, J = problem.residual_jacobian(offset0 + x[0] * 1e-3, x[1], mask, fixed)
            J = J.reshape(-1, 2) * np.array([1e-3, 1.0])      # x[0] in ms
            if prior_weight > 0:
                return np.append(r.ravel(), prior_weight * x[1]), np.vstack([J, [0.0, prior_weight]])
            return r.ravel(), J
        x = _least_squares(fun, np.array([0.0, drift0]), np.array([-span_ms, -max_drift_ppm]),
                           np.array([span_ms, max_drift_ppm]))
        return np.array([offset0 + x[0] * 1e-3, x[1]])

    def fun1(x):
        r, J = problem.residual_jacobian(offset0 + x[0] * 1e-3, drift0, mask, fixed)
        return r.ravel(), J[..., :1].reshape(-1, 1) * 1e-3
    x = _least_squares(fun1, np.array([0.0]), np.array([-span_ms]), np.array([span_ms]))
    return np.array([offset0 + x[0] * 1e-3, drift0])


def noise_scale(r: np.ndarray) -> tuple[float, float]:
    """Residual variance per element and the integrated autocorrelation time (samples, >= 1)."""
    r = r.reshape(r.shape[0], -1)
    s2 = float((r * r).mean()) if r.size else 0.0
    tau = 1.0
    for c in range(r.shape[1]):
        e = r[:, c] - r[:, c].mean()
        if e.size < 8 or not np.any(e):
            continue
        ac = signal.correlate(e, e, mode="full", method="fft")[e.size - 1:]
        ac = ac / ac[0]
        neg = np.flatnonzero(ac[1:] <= 0)
        stop = int(neg[0]) + 1 if neg.size else ac.size
        tau = max(tau, 1.0 + 2.0 * float(ac[1:stop].sum()))
    return s2, tau


def data_covariance(prob: ClockProblem, x: np.ndarray, inl: np.ndarray | None, fit_drift: bool,
                     block_s: float = BLOCK_S) -> tuple[np.ndarray, np.ndarray]:
    """(A, C): A = J^T J of the residuals by (offset s, drift ppm) at x, and the data's covariance C.

    The residuals are low-passed signals plus model error, so they are not independent. Two
    estimates of C are made and the larger one kept per parameter: s2 tau A^-1 (residual
    variance s2 and integrated autocorrelation time tau; too large when slow model errors
    hardly touch the clock), and the block sandwich A^-1 B A^-1 with B the sum over time
    blocks of the squared scores J_b^T r_b (too small when the errors last longer than a
    block). Neither alone was right on the simulated campaign; the larger was.
    """
    r0, J = prob.residual_jacobian(x[0], x[1], inl)
    J = J if fit_drift else J[..., :1]     # (N, C, P) by (offset s, drift ppm)
    t = prob.t_dev if inl is None else prob.t_dev[inl]
    A = np.einsum("ncp,ncq->pq", J, J)
    Ai = np.linalg.inv(A)
    score = np.einsum("ncp,nc->np", J, r0)
    block = np.floor((t - t[0]) / block_s).astype(np.int64)
    sums = np.zeros((int(block.max()) + 1, J.shape[-1]))
    np.add.at(sums, block, score)
    sandwich = Ai @ (sums.T @ sums) @ Ai
    s2, tau = noise_scale(r0)
    white = s2 * tau * Ai
    scale = np.sqrt(np.maximum(np.diag(sandwich), np.diag(white)) / np.maximum(np.diag(white), 1e-300))
    return A, white * np.outer(scale, scale)


def prior_weight(A: np.ndarray, C: np.ndarray, prior_ppm: float) -> float:
    """Weight w of the residual w * drift_ppm that makes it a Gaussian prior of ``prior_ppm``.

    Near the minimum the cost sum r^2 changes by A_eff (d - d_hat)^2 in the drift, with
    A_eff = 1 / (A^-1)_dd, while the data's variance of the drift is C_dd; in cost units a
    prior of sigma_p is then w^2 = A_eff * C_dd / sigma_p^2.
    """
    Ai = np.linalg.inv(A)
    a_eff = 1.0 / float(Ai[1, 1]) if Ai[1, 1] > 0 else 0.0
    return math.sqrt(max(a_eff * float(C[1, 1]), 0.0)) / prior_ppm


def uncertainty(prob: ClockProblem, x: np.ndarray, inl: np.ndarray, fit_drift: bool,
                 t_all: np.ndarray, prior_ppm: float | None) -> dict[str, float | None]:
    """1-sigma of offset, drift and of the mapping (max over the device's samples).

    The data covariance of ``data_covariance`` combined with the drift prior.
    """
    try:
        _, C = data_covariance(prob, x, inl, fit_drift)
        info = np.linalg.inv(C)
        if fit_drift and prior_ppm:
            info[1, 1] += 1.0 / prior_ppm ** 2
        cov = np.linalg.inv(info)
    except np.linalg.LinAlgError:
        return {"offset_sigma_s": None, "drift_sigma_ppm": None, "mapping_sigma_s": None}
    dt = t_all - prob.epoch
    if fit_drift:
        var_t = cov[0, 0] + 2 * dt * cov[0, 1] * 1e-6 + dt * dt * cov[1, 1] * 1e-12
    else:
        var_t = np.full(dt.shape, cov[0, 0])
    return {"offset_sigma_s": float(math.sqrt(max(cov[0, 0], 0.0))),
            "drift_sigma_ppm": float(math.sqrt(max(cov[1, 1], 0.0))) if fit_drift else None,
            "mapping_sigma_s": float(math.sqrt(max(float(np.max(var_t, initial=0.0)), 0.0)))}


def window_check(prob: ClockProblem, x: np.ndarray, params, inl: np.ndarray) -> tuple[float | None, list]:
    """Offsets refitted in consecutive windows (clock line and nuisance held) vs the fitted line.

    Returns (RMS deviation in s over the windows that constrain the offset, window list).
    """
    t = prob.t_dev
    span = t[inl].max() - t[inl].min()
    k = int(np.clip(span // 5.0, 2, 8))
    edges = np.linspace(t[inl].min(), t[inl].max(), k + 1)
    windows = []
    devs = []
    for i in range(k):
        m = inl & (t >= edges[i]) & (t <= edges[i + 1])
        if np.count_nonzero(m) < 20:
            continue
        xw = refine(prob, x[0], x[1], fit_drift=False, max_drift_ppm=1.0, mask=m, fixed=params, span_ms=20.0)
        # 1-sigma of the window offset from the local curvature of the cost
        r0, J = prob.residual_jacobian(xw[0], x[1], m, params)
        J = J[..., 0].ravel()
        jj = float(J @ J)
        dof = max(r0.size - 1, 1)
        sigma = math.sqrt(float((r0 * r0).sum()) / dof / jj) if jj > 0 else math.inf
        dev = float(xw[0] - x[0])
        windows.append({"t_dev_s": float(0.5 * (edges[i] + edges[i + 1])), "offset_dev_s": dev,
                        "sigma_s": sigma if math.isfinite(sigma) else None})
        if math.isfinite(sigma) and sigma < 2e-3 and abs(dev) < 0.019:
            devs.append(dev)
    if not devs:
        return None, windows
    return float(math.sqrt(np.mean(np.square(devs)))), windows
