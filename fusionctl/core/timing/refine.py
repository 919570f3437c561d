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

    def __call__(self, xe: np.ndarray) -> np.ndarray:
        """(len(xe), Q) values; beyond the knots the end polynomials extend (as CubicSpline)."""
        x, y, s = self.x, self.y, self.s
        m = x.size
        out = np.empty((len(xe), y.shape[1]))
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
            s0 *= z
            r += s0
            c1 *= z2
            r += c1
            c0 *= z3
            r += c0
        return out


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
        self._memo: list[tuple] = []     # (key, mask, fixed, residual) of the last residuals, newest first

    def predict(self, offset_s: float, drift_ppm: float, t_dev: np.ndarray | None = None) -> np.ndarray:
        """(N, C, K) regressors at the mapped device times; [:, :, 0] is the prediction."""
        t = self.t_dev if t_dev is None else t_dev
        values = self.spline(t + offset_s + drift_ppm * 1e-6 * (t - self.epoch))
        if self.distinct:
            return values.reshape(len(t), self.channels, self.k)
        # np.take keeps C order (v[:, cols] would not, and the fit's sums then round differently)
        return np.take(values, self.cols, axis=1)

    def fit_nuisance(self, pred: np.ndarray, y: np.ndarray):
        if self.nuisance == "rigid":
            T = rigid_fit(pred[:, :, 0], y)
            return T[:3, :3], T[:3, 3]
        # per channel: y = sum_k coef_k * regressor_k + bias, by least squares
        coefs = np.zeros((self.channels, self.k + 1))
        n = len(y)
        X = np.empty((n, self.k + 1))    # one design matrix for every channel (lstsq copies it)
        for c in range(self.channels):
            X[:, :-1] = pred[:, c, :]
            X[:, -1] = 1.0
            scale = np.sqrt(np.add.reduce(X * X, axis=0) / n)   # what .mean(axis=0) computes
            scale[scale == 0] = 1.0
            X /= scale
            sol, *_ = np.linalg.lstsq(X, y[:, c], rcond=None)
            coefs[c] = sol / scale
        return coefs

    def apply(self, pred: np.ndarray, params) -> np.ndarray:
        if self.nuisance == "rigid":
            R, t = params
            return pred[:, :, 0] @ R.T + t
        return np.einsum("nck,ck->nc", pred, params[:, :-1]) + params[:, -1]

    def residual(self, offset_s: float, drift_ppm: float, mask: np.ndarray | None = None,
                 fixed=None) -> np.ndarray:
        """(N, C) device samples minus the model at (offset_s, drift_ppm), read-only. The last
        ``MEMO`` results of at most ``MEMO_BYTES`` are kept: the fit asks again for about 6 % of
        them (a refinement starts where the last stopped, the covariance at the solution)."""
        key = (float(offset_s).hex(), float(drift_ppm).hex())
        for k, m, f, r in self._memo:
            if k == key and m is mask and f is fixed:
                return r
        if mask is None:
            pred, y = self.predict(offset_s, drift_ppm), self.y
        else:  # the spline only where it is needed (the window checks use a fraction of the samples)
            pred, y = self.predict(offset_s, drift_ppm, self.t_dev[mask]), self.y[mask]
        params = fixed if fixed is not None else self.fit_nuisance(pred, y)
        r = y - self.apply(pred, params)
        r.flags.writeable = False
        if r.nbytes <= self.MEMO_BYTES:
            self._memo = [(key, mask, fixed, r), *self._memo[:self.MEMO - 1]]
        return r


# Central-difference steps of the fit's Jacobian: 1 us in the offset, 0.01 ppm in the drift.
# The residuals are a cubic spline of time with the nuisance refitted at every evaluation,
# smooth at this scale; scipy's default relative steps (~1e-8 of x) would see the refit's noise.
JACOBIAN_STEPS = (1e-3, 0.01)        # x units: ms, ppm
TOLERANCE = 1e-8                      # least_squares' xtol, ftol and gtol: far below the fit's sigma (1e-12: 1.3x the CPU, mapping errors vs the true clocks within 0.5 us; docs/timing.md)


def _least_squares(fun, x0: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """argmin |fun(x)|^2 within [lo, hi] (scipy's trust-region reflective method), with the
    Jacobian by central differences of ``JACOBIAN_STEPS``."""
    steps = np.asarray(JACOBIAN_STEPS[:x0.size])

    def jac(x: np.ndarray) -> np.ndarray:
        cols = []
        for j in range(x.size):
            e = np.zeros(x.size)
            e[j] = steps[j]
            cols.append((fun(x + e) - fun(x - e)) / (2.0 * steps[j]))
        return np.column_stack(cols)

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
            r = problem.residual(offset0 + x[0] * 1e-3, x[1], mask, fixed).ravel()
            return np.append(r, prior_weight * x[1]) if prior_weight > 0 else r
        x = _least_squares(fun, np.array([0.0, drift0]), np.array([-span_ms, -max_drift_ppm]),
                           np.array([span_ms, max_drift_ppm]))
        return np.array([offset0 + x[0] * 1e-3, x[1]])

    def fun1(x):
        return problem.residual(offset0 + x[0] * 1e-3, drift0, mask, fixed).ravel()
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
    def fun(o, d):
        return prob.residual(o, d, inl)
    r0 = fun(x[0], x[1])
    steps = [(1e-6, 0.0), (0.0, 0.1)] if fit_drift else [(1e-6, 0.0)]
    J = np.empty((*r0.shape, len(steps)))  # (N, C, P), central differences filled in place
    for p, (do, dd) in enumerate(steps):
        J[..., p] = fun(x[0] + do, x[1] + dd)
        J[..., p] -= fun(x[0] - do, x[1] - dd)
        J[..., p] /= 2.0 * (do + dd)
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
        step = 1e-5
        r0 = prob.residual(xw[0], x[1], m, params)
        r1 = prob.residual(xw[0] + step, x[1], m, params)
        J = (r1 - r0).ravel() / step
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
