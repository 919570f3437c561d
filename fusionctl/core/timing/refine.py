"""The continuous offset/drift fit: residuals of device samples against the interpolated
reference, nuisance parameters projected out, and the fit's uncertainty.

Offsets in s, drifts in ppm, times in s relative to a shared base. Arrays only.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from scipy import fft as sp_fft

from fusionctl.core.memory import release_free_memory
from fusionctl.core.registration import rigid_from_moments
from fusionctl.core.timing.gauss_newton import minimise
from fusionctl.core.timing.spline import KnotSpline

BLOCK_S = 0.5  # s: residuals are taken as independent between blocks this long (uncertainty)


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
    # contiguous (the spline would copy a column slice), the full-width array freed on return
    return (basis if q == basis.shape[1] else basis[:, :q].copy()), cols


class ClockProblem:
    """Residuals of device samples against the interpolated reference for a clock (offset, drift).

    ``basis`` and ``cols`` are ``regressor_basis``'s: the prediction of each channel and
    further regressors (e.g. speed-dependent gain terms) that enter the nuisance fit linearly
    beside it. The problem keeps ``basis`` (a copy only when it is a strided view).
    """

    MEMO = 8
    MEMO_BYTES = 8 << 20     # a one-hour log's residuals (28 MB) are not kept
    SUMS_MEMO = 64

    def __init__(self, t_ref, basis, cols, t_dev, s_dev, sel, epoch, nuisance):
        self.channels, self.k = cols.shape
        self.cols = cols
        self.spline = KnotSpline(t_ref, basis)
        self.distinct = bool(np.array_equal(cols.ravel(), np.arange(cols.size)))
        self.t_dev = t_dev[sel]
        self.y = s_dev[sel]
        self.epoch = epoch
        self.nuisance = nuisance
        self._residuals: list[tuple] = []   # (key, mask, fixed, residual), newest first
        self._sums: list[tuple] = []        # (key, mask, fixed, (block_s, FitSums)), newest first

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

    def apply(self, pred: np.ndarray, params) -> np.ndarray:
        if self.nuisance == "rigid":
            R, t = params
            return _rows_times(pred[:, :, 0], R) + t
        return np.einsum("nck,ck->nc", pred, params[:, :-1]) + params[:, -1]

    def _rows(self, mask: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        return (self.t_dev, self.y) if mask is None else (self.t_dev[mask], self.y[mask])

    def _blocks(self, offset_s: float, drift_ppm: float, t: np.ndarray, slopes: bool):
        """(rows, regressors, their slopes or None) for the rows of ``t``, ``SUM_BLOCK`` at a time:
        the fit never holds the spline's values at every sample."""
        for a in range(0, len(t), SUM_BLOCK):
            rows = slice(a, min(a + SUM_BLOCK, len(t)))
            out = self.predict(offset_s, drift_ppm, t[rows], slopes)
            yield (rows, *out) if slopes else (rows, out, None)

    def _nuisance(self, offset_s: float, drift_ppm: float, t: np.ndarray, y: np.ndarray):
        """The nuisance parameters that fit ``y`` best at (offset_s, drift_ppm), from the spline's
        values in blocks: (R, t) of the rigid model (``rigid_fit``'s, from block moments), or
        per channel the coefficients of its K regressors and its bias; and what the projection
        needs: per channel (pseudo-inverse, normal matrix) of the gain model, or the rigid
        model's centre (the prediction's mean, rotated)."""
        if self.nuisance == "rigid":    # Kabsch's moments about the first block's mean, then centred
            cb = y.mean(axis=0)
            a0, sa, sb, H = None, np.zeros(3), np.zeros(3), np.zeros((3, 3))
            for rows, pred, _ in self._blocks(offset_s, drift_ppm, t, False):
                a = pred[:, :, 0]
                a0 = a.mean(axis=0) if a0 is None else a0
                da, db = a - a0, y[rows] - cb
                sa += da.sum(axis=0)
                sb += db.sum(axis=0)
                H += da.T @ db
            ca = a0 + sa / len(t)
            T = rigid_from_moments(ca, cb, H - np.outer(sa / len(t), sb))
            return (T[:3, :3], T[:3, 3]), T[:3, :3] @ ca
        grams = [_GainGram(self.k) for _ in range(self.channels)]
        for rows, pred, _ in self._blocks(offset_s, drift_ppm, t, False):
            for c, gram in enumerate(grams):
                gram.add(pred[:, c, :], y[rows, c])
        fits = [gram.solve() for gram in grams]
        return np.array([f[0] for f in fits]), [f[1:] for f in fits]

    def fit(self, offset_s: float, drift_ppm: float, mask: np.ndarray | None = None):
        """(nuisance parameters, (N, C) residual) at (offset_s, drift_ppm), from blocks."""
        t, y = self._rows(mask)
        params = self._nuisance(offset_s, drift_ppm, t, y)[0]
        return params, self._residual_with(offset_s, drift_ppm, t, y, params)

    def _residual_with(self, offset_s: float, drift_ppm: float, t: np.ndarray, y: np.ndarray, params):
        """(N, C) ``y`` minus the model with the nuisance ``params``, from blocks."""
        r = np.empty(y.shape)
        for rows, pred, _ in self._blocks(offset_s, drift_ppm, t, False):
            r[rows] = y[rows] - self.apply(pred, params)
        return r

    def residual(self, offset_s: float, drift_ppm: float, mask: np.ndarray | None = None,
                 fixed=None) -> np.ndarray:
        """(N, C) device samples minus the model at (offset_s, drift_ppm), read-only; the
        nuisance refitted there (``fixed`` None) or held. The last ``MEMO`` results of at most
        ``MEMO_BYTES`` are kept (the fit asks again for some of them)."""
        key = (float(offset_s).hex(), float(drift_ppm).hex())
        hit = next((v for k, m, f, v in self._residuals if k == key and m is mask and f is fixed), None)
        if hit is not None:
            return hit
        if fixed is None:
            r = self.fit(offset_s, drift_ppm, mask)[1]
        else:
            r = self._residual_with(offset_s, drift_ppm, *self._rows(mask), fixed)
        r.flags.writeable = False
        if r.nbytes <= self.MEMO_BYTES:
            self._residuals = [(key, mask, fixed, r), *self._residuals[:self.MEMO - 1]]
        return r

    def sums(self, offset_s: float, drift_ppm: float, mask: np.ndarray | None = None, fixed=None,
             block_s: float | None = None, residual: bool = False):
        """``FitSums`` of the residuals and their exact Jacobian by (offset s, drift ppm), summed
        over blocks of samples (neither is ever held whole); ``block_s``: also the scores
        J_b^T r_b per time block of ``block_s`` s; ``residual``: (FitSums, the (N, C) residual
        that ``residual`` gives), from the same pass.

        The regressors' time derivatives are the spline's own; the nuisance refitted at every
        (offset, drift) (``fixed`` None) enters by variable projection: for the linear gain
        model the full derivative of the projected residual (Golub-Pereyra), for the rigid one
        its first-order part (the residual's derivative projected off the rigid motions; the
        term dropped scales with the residual, and the gradient J^T r is exact either way).
        The last ``SUMS_MEMO`` are kept (a few numbers each): the fit asks again for some of
        them (a refinement starts where the last stopped, the covariance at the solution).
        """
        key = (float(offset_s).hex(), float(drift_ppm).hex())
        for k, m, f, s in self._sums:
            if k == key and m is mask and f is fixed and (block_s is None or s[0] == block_s) and not residual:
                return s[1]
        r = np.empty(self._rows(mask)[1].shape) if residual else None
        acc, W = self._accumulate(offset_s, drift_ppm, mask, fixed, block_s, r)
        out = acc.total(W)
        self._sums = [(key, mask, fixed, (block_s, out)), *self._sums[:self.SUMS_MEMO - 1]]
        return (out, r) if residual else out

    def residual_jacobian(self, offset_s: float, drift_ppm: float, mask: np.ndarray | None = None,
                          fixed=None) -> tuple[np.ndarray, np.ndarray]:
        """``residual`` and the (N, C, 2) Jacobian whose sums ``sums`` gives, whole (for
        checks: the fit itself takes only the sums)."""
        acc, W = self._accumulate(offset_s, drift_ppm, mask, fixed, None)
        t, y = self._rows(mask)
        J = np.empty((*y.shape, 2))
        for rows, pred, slope in self._blocks(offset_s, drift_ppm, t, True):
            J[rows] = acc.jacobian(*acc.block(pred, slope, y[rows], t[rows])[1:], W)
        return self.residual(offset_s, drift_ppm, mask, fixed), J

    def _accumulate(self, offset_s, drift_ppm, mask, fixed, block_s, r_out=None):
        """The accumulated sums of every block and the projection's coefficients W; ``r_out``
        (N, C): receives the residuals."""
        t, y = self._rows(mask)
        if fixed is None:
            params, extra = self._nuisance(offset_s, drift_ppm, t, y)
        else:
            params, extra = fixed, None
        acc = (_RigidSums if self.nuisance == "rigid" else _GainSums)(self, params, extra)
        block = None if block_s is None else np.floor((t - t[0]) / block_s).astype(np.int64)
        acc.n_blocks = 0 if block is None else int(block.max()) + 1
        for rows, pred, slope in self._blocks(offset_s, drift_ppm, t, True):
            r, Jf, F = acc.block(pred, slope, y[rows], t[rows])
            acc.add(r, Jf, F, None if block is None else block[rows])
            if r_out is not None:
                r_out[rows] = r
        return acc, acc.projection()



class FitSums(NamedTuple):
    """What the 2-parameter fit needs of the residuals r and their Jacobian J by (offset s,
    drift ppm): ``cost`` sum r^2, ``A`` J^T J (2, 2), ``g`` J^T r (2,), ``n`` the residuals'
    element count, ``scores`` J_b^T r_b per time block (B, 2) when asked for, else None."""
    cost: float
    A: np.ndarray
    g: np.ndarray
    n: int
    scores: np.ndarray | None


class _Sums:
    """Sums over blocks of the residuals r, the Jacobian Jf at fixed nuisance and the fields F
    of the nuisance's projection: the full Jacobian is J = Jf + F W, W (L, 2) known only once
    every block is summed, so the sums are of Jf, F and r (J^T J = Jf^T Jf + Jf^T F W + ...).
    ``params``: the nuisance's; ``extra``: what ``ClockProblem._nuisance`` gives beside it for
    the projection, None when the nuisance is held (then J = Jf)."""

    def __init__(self, prob: ClockProblem, params, extra, fields: int):
        self.prob, self.params, self.extra = prob, params, extra
        self.cost, self.n = 0.0, 0
        self.JJ, self.Jr = np.zeros((2, 2)), np.zeros(2)
        self.FJ, self.Fr = np.zeros((fields, 2)), np.zeros(fields)
        self.n_blocks = 0                   # time blocks of the scores (0: none asked for)
        self.blocks_Jr = self.blocks_Fr = None

    def add(self, r: np.ndarray, Jf: np.ndarray, F, block: np.ndarray | None) -> None:
        """One block's sums; ``block``: each row's time block (for the scores)."""
        Jf2 = Jf.reshape(-1, 2)
        r1 = r.ravel()
        self.cost += float(r1 @ r1)
        self.n += r1.size
        self.JJ += Jf2.T @ Jf2
        row_Jr = np.einsum("ncp,nc->np", Jf, r)
        self.Jr += row_Jr.sum(axis=0)
        # the projection's fields only when the nuisance is refitted (``extra``: what it needs)
        row_Fr = None if self.extra is None else self.add_fields(r, Jf, F, rows=block is not None)
        if block is not None:
            if self.blocks_Jr is None:
                self.blocks_Jr = np.zeros((self.n_blocks, 2))
                self.blocks_Fr = np.zeros((self.n_blocks, self.FJ.shape[0]))
            for p in range(2):
                self.blocks_Jr[:, p] += np.bincount(block, row_Jr[:, p], self.n_blocks)
            for q in range(0 if row_Fr is None else row_Fr.shape[1]):
                self.blocks_Fr[:, q] += np.bincount(block, row_Fr[:, q], self.n_blocks)

    def total(self, W: np.ndarray | None) -> FitSums:
        if W is None:
            A, g = self.JJ.copy(), self.Jr.copy()
            scores = self.blocks_Jr
        else:
            A = self.JJ + self.FJ.T @ W + W.T @ self.FJ + W.T @ self.gram() @ W
            g = self.Jr + W.T @ self.Fr
            scores = None if self.blocks_Jr is None else self.blocks_Jr + self.blocks_Fr @ W
        return FitSums(self.cost, A, g, self.n, scores)


class _GainSums(_Sums):
    """The gain model's: per channel c, F = [its K regressors, 1] ((K+1) fields each)."""

    def __init__(self, prob, params, extra):
        super().__init__(prob, params, extra, prob.channels * (prob.k + 1))
        self.Sr = np.zeros((prob.channels, prob.k, 2))    # slopes^T [r, r dt/d(drift)]

    def block(self, pred, slope, y, t):
        """(r, Jf, fields) of one block."""
        r = self.prob.apply(pred, self.params)
        np.subtract(y, r, out=r)
        Jf = np.empty((*r.shape, 2))
        w = 1e-6 * (t - self.prob.epoch)     # s of mapped time per ppm (per s of offset: 1)
        # -d(model)/dt at fixed coefficients (negated coefficients: the same bits, negated)
        np.einsum("nck,ck->nc", slope, -self.params[:, :-1], out=Jf[..., 0])
        np.multiply(Jf[..., 0], w[:, None], out=Jf[..., 1])
        return r, Jf, (pred, slope, w)

    def add_fields(self, r, Jf, F, rows: bool):
        """Add F^T Jf, F^T r and slopes^T [r, r w]; ``rows``: return each row's F^T r too."""
        pred, slope, w = F
        k1 = self.prob.k + 1
        row_Fr = np.empty((len(r), self.FJ.shape[0])) if rows else None
        for c in range(self.prob.channels):
            at = slice(c * k1, c * k1 + self.prob.k)
            X = pred[:, c, :]
            self.FJ[at] += X.T @ Jf[:, c, :]
            self.FJ[at.stop] += Jf[:, c, :].sum(axis=0)
            self.Fr[at] += X.T @ r[:, c]
            self.Fr[at.stop] += r[:, c].sum()
            if rows:
                row_Fr[:, at] = X * r[:, c, None]
                row_Fr[:, at.stop] = r[:, c]
            rw = np.column_stack([r[:, c], r[:, c] * w])
            self.Sr[c] += slope[:, c, :].T @ rw
        return row_Fr

    def gram(self) -> np.ndarray:
        k1 = self.prob.k + 1
        G = np.zeros((self.FJ.shape[0],) * 2)
        for c, (_, Gc) in enumerate(self.extra):
            G[c * k1:(c + 1) * k1, c * k1:(c + 1) * k1] = Gc
        return G

    def projection(self) -> np.ndarray | None:
        """W: per channel u = G^+ (X^T g - dX^T r w), g = d(model)/d(offset, drift) = -Jf, X =
        [regressors, 1], dX = [slopes dt/d(...), 0]: the derivative of the refitted coefficients."""
        if self.extra is None:
            return None
        k1 = self.prob.k + 1
        W = np.empty_like(self.FJ)
        for c, (ginv, _) in enumerate(self.extra):
            v = -self.FJ[c * k1:(c + 1) * k1].copy()
            v[:-1] -= self.Sr[c]
            W[c * k1:(c + 1) * k1] = ginv @ v
        return W

    def jacobian(self, Jf, F, W):
        if W is None:
            return Jf
        pred = F[0]
        k1 = self.prob.k + 1
        for c in range(self.prob.channels):
            u = W[c * k1:(c + 1) * k1]
            Jf[:, c, :] += _rows_times(pred[:, c, :], u[:-1].T) + u[-1]
        return Jf


class _RigidSums(_Sums):
    """The rigid model's: the 6 rigid motions of the modelled points q, translations and
    rotations about a centre q0 (any centre spans the same motions; the points' mean keeps
    the sums well conditioned): F^T v = [sum v, sum (q - q0) x v]."""

    def __init__(self, prob, params, extra):
        super().__init__(prob, params, extra, 6)
        self.centre = extra if extra is not None else np.zeros(3)
        self.S, self.sd = np.zeros((3, 3)), np.zeros(3)   # sums of d d^T and of d = q - q0

    def block(self, pred, slope, y, t):
        R, shift = self.params
        q = _rows_times(pred[:, :, 0], R)
        r = y - (q + shift)
        v = _rows_times(slope[:, :, 0], R)     # d(model)/dt at fixed (R, t)
        w = 1e-6 * (t - self.prob.epoch)
        Jf = np.empty((*r.shape, 2))
        np.negative(v, out=Jf[..., 0])
        np.multiply(v, -w[:, None], out=Jf[..., 1])
        q -= self.centre
        return r, Jf, q

    def add_fields(self, r, Jf, d, rows: bool):
        """Add F^T Jf, F^T r and the moments of d; ``rows``: return each row's F^T r too."""
        for p in range(2):
            self.FJ[:3, p] += Jf[..., p].sum(axis=0)
            self.FJ[3:, p] += np.cross(d, Jf[..., p]).sum(axis=0)
        self.S += d.T @ d
        self.sd += d.sum(axis=0)
        row_Fr = np.concatenate([r, np.cross(d, r)], axis=1)
        self.Fr += row_Fr.sum(axis=0)
        return row_Fr if rows else None

    def gram(self) -> np.ndarray:
        """F^T F: translations N I, rotations tr(S) I - S, between them (e_j x sum d)_i."""
        G = np.zeros((6, 6))
        G[:3, :3] = (self.n // 3) * np.eye(3)
        G[3:, 3:] = np.trace(self.S) * np.eye(3) - self.S
        G[:3, 3:] = np.cross(np.eye(3), self.sd).T
        G[3:, :3] = G[:3, 3:].T
        return G

    def projection(self) -> np.ndarray | None:
        """W = -(F^T F)^+ F^T Jf: the least-squares part of Jf along the rigid motions, removed."""
        if self.extra is None:
            return None
        return -np.linalg.lstsq(self.gram(), self.FJ, rcond=None)[0]

    def jacobian(self, Jf, d, W):
        if W is None:
            return Jf
        for p in range(2):       # + t_p + a_p x d
            Jf[..., p] += W[:3, p] + np.cross(W[3:, p], d)
        return Jf


class _GainGram:
    """Least squares ``y ~ X b + bias`` by normal equations summed over blocks of rows (``add``;
    no copy of the design matrix), solved by ``solve``: (b then bias (K+1), the pseudo-inverse
    of [X, 1]^T [X, 1], that matrix). Columns are scaled to unit RMS first and directions
    whose eigenvalue is below ``GRAM_RCOND`` of the largest dropped (as lstsq's rank cut)."""

    def __init__(self, k: int):
        self.k, self.n = k, 0
        self.G = np.zeros((k + 1, k + 1))
        self.m = np.zeros(k + 1)

    def add(self, X: np.ndarray, y: np.ndarray) -> None:
        k = self.k
        for a in range(0, len(X), GRAM_BLOCK):
            Xb, yb = X[a:a + GRAM_BLOCK], y[a:a + GRAM_BLOCK]
            self.G[:k, :k] += Xb.T @ Xb
            self.G[:k, k] += Xb.sum(axis=0)
            self.m[:k] += Xb.T @ yb
            self.m[k] += yb.sum()
        self.n += len(X)

    def solve(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        k, G = self.k, self.G.copy()
        G[k, :k] = G[:k, k]
        G[k, k] = self.n
        scale = np.sqrt(np.diag(G) / max(self.n, 1))
        scale[scale == 0] = 1.0
        w, V = np.linalg.eigh(G / np.outer(scale, scale))
        keep = w > GRAM_RCOND * w[-1]
        ginv = ((V[:, keep] / w[keep]) @ V[:, keep].T) / np.outer(scale, scale)
        return ginv @ self.m, ginv, G


GRAM_BLOCK = 65536      # rows a block of the normal equations (a few MB of temporaries)
SUM_BLOCK = GRAM_BLOCK  # rows a block of the fit's sums (the same: the same Gram sums either way)
GRAM_RCOND = 1e-12      # eigenvalue cut of the scaled normal matrix (singular values below 1e-6)


def _rows_times(a: np.ndarray, m: np.ndarray) -> np.ndarray:
    """``a @ m.T`` for a tall (N, k) ``a`` and a small ``m``, as ``(m @ a.T).T``: BLAS takes
    20-30x longer for the first form with k of a few (1.8 M x 3 by 3 x 3: 0.6 s, not 0.02)."""
    return (m @ a.T).T


TOLERANCE = 1e-8   # the fit's xtol, ftol and gtol (least_squares' meaning): far below the fit's sigma (1e-12: 1.3x the CPU, mapping errors vs the true clocks within 0.5 us; docs/timing.md)


def refine(problem: ClockProblem, offset0: float, drift0: float, *, fit_drift: bool, max_drift_ppm: float,
            mask: np.ndarray | None = None, fixed=None, span_ms: float = 50.0,
            prior_weight: float = 0.0) -> np.ndarray:
    """Least-squares (offset, drift) around (offset0, drift0); x in (ms from offset0, ppm),
    by ``gauss_newton.minimise`` on the problem's sums (``ClockProblem.sums``).

    ``prior_weight`` w adds the residual w * drift_ppm: a zero-mean Gaussian prior on the drift.
    """
    units = np.array([1e-3, 1.0])          # x[0] in ms

    def normal(x: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        drift = x[1] if fit_drift else drift0
        s = problem.sums(offset0 + x[0] * 1e-3, drift, mask, fixed)
        A, g = s.A * np.outer(units, units), s.g * units
        if not fit_drift:
            return s.cost, A[:1, :1], g[:1]
        w2 = prior_weight * prior_weight
        return s.cost + w2 * x[1] * x[1], A + np.diag([0.0, w2]), g + np.array([0.0, w2 * x[1]])

    if fit_drift:
        x = minimise(normal, np.array([0.0, drift0]), np.array([-span_ms, -max_drift_ppm]),
                     np.array([span_ms, max_drift_ppm]), TOLERANCE)
        return np.array([offset0 + x[0] * 1e-3, x[1]])
    x = minimise(normal, np.array([0.0]), np.array([-span_ms]), np.array([span_ms]), TOLERANCE)
    return np.array([offset0 + x[0] * 1e-3, drift0])


def noise_scale(r: np.ndarray) -> tuple[float, float]:
    """Residual variance per element and the integrated autocorrelation time (samples, >= 1):
    1 + 2 x the sum of the normalised autocorrelation up to its first lag at or below 0, the
    largest over the channels (``autocorrelation``)."""
    r = r.reshape(r.shape[0], -1)
    s2 = float(np.einsum("nc,nc->", r, r)) / r.size if r.size else 0.0
    tau = 1.0
    for c in range(r.shape[1]):
        e = r[:, c] - r[:, c].mean()
        if e.size < 8 or not np.any(e):
            continue
        lags = min(ACF_LAGS, e.size)
        while True:       # lags doubled until the autocorrelation reaches 0 (or every lag)
            ac = autocorrelation(e, lags)
            below = ac[1:] <= 0.0
            if below.any() or lags == e.size:
                break
            lags = min(2 * lags, e.size)
        stop = int(np.argmax(below)) + 1 if below.any() else ac.size
        tau = max(tau, 1.0 + 2.0 * float(ac[1:stop].sum()) / float(ac[0]))
    return s2, tau


ACF_LAGS = 4096        # the autocorrelation's first lags computed (doubled while it stays positive)
ACF_BLOCK = 1 << 16    # samples a block of its transforms (memory: a few MB, not the series' 3x)


def autocorrelation(e: np.ndarray, lags: int) -> np.ndarray:
    """sum_n e[n] e[n + k] for k < ``lags`` (``lags`` <= len(e)), by FFT over blocks of
    ``ACF_BLOCK`` samples, each correlated with itself and the ``lags`` that follow it."""
    n = e.size
    size = sp_fft.next_fast_len(ACF_BLOCK + 2 * lags, real=True)
    out = np.zeros(lags)
    for a in range(0, n, ACF_BLOCK):
        x = e[a:a + ACF_BLOCK]
        y = e[a:a + ACF_BLOCK + lags]
        spec = sp_fft.rfft(y, size)
        spec *= np.conj(sp_fft.rfft(x, size))
        out += sp_fft.irfft(spec, size)[:lags]
    return out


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
    p = 2 if fit_drift else 1                # by (offset s, drift ppm)
    s, r = prob.sums(x[0], x[1], inl, block_s=block_s, residual=True)
    A = s.A[:p, :p]
    Ai = np.linalg.inv(A)
    sums = s.scores[:, :p]
    sandwich = Ai @ (sums.T @ sums) @ Ai
    s2, tau = noise_scale(r)
    del r
    release_free_memory()    # the transforms' arrays (28 MB at an hour) would stay in glibc's heap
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
        s = prob.sums(xw[0], x[1], m, params)
        jj = float(s.A[0, 0])
        dof = max(s.n - 1, 1)
        sigma = math.sqrt(s.cost / dof / jj) if jj > 0 else math.inf
        dev = float(xw[0] - x[0])
        windows.append({"t_dev_s": float(0.5 * (edges[i] + edges[i + 1])), "offset_dev_s": dev,
                        "sigma_s": sigma if math.isfinite(sigma) else None})
        if math.isfinite(sigma) and sigma < 2e-3 and abs(dev) < 0.019:
            devs.append(dev)
    if not devs:
        return None, windows
    return float(math.sqrt(np.mean(np.square(devs)))), windows
