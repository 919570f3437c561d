"""The latency of a tracker whose stamps share the robot's clock (ROS: host time), from positions.

A tracker bridged into ROS is stamped by the host when a batch of points arrives, so its
stamps are late by a latency ``L`` (s) and several points share almost one stamp. Model,
with ``t_k`` a point's re-timed stamp (s, robot clock), ``p(t)``, ``R_tool(t)`` the TCP
pose in base that the robot's record predicts (FK) and ``s`` the SMR offset in the tool::

    y_k = R (p(t_k - L) + R_tool(t_k - L) s) + t + noise                      (1)

Steps, all on plain arrays (no I/O):

1. ``batch_starts`` / ``tracker_rate`` / ``debatch``: points closer than ``batch_gap_s``
   form a batch; the rate is found from how many points each batch adds per time step
   (every step a whole number of periods); the last point of a batch keeps its stamp and
   the earlier ones are set back by one period each.
2. ``stale_points``: a point equal to the one before it (the tracker repeating its last
   value while the beam is lost) carries no new measurement and is left out.
3. Coarse, ``speed_xcorr``: the correlation of the tracker's speed between consecutive
   points with the reference's speed over the same intervals, at every lag in the search
   range (the speed needs no registration: it is the same in every frame); intervals the
   best lag cannot explain (glitches, points in the wrong slot) are dropped for a second pass.
4. Refinement: least squares of (1) in ``L``, ``R``, ``t``, ``s`` with a soft-L1 loss; a
   point of a batch that lost a later slot sits whole periods earlier than step 1 says,
   so each outlier is tried one to three slots earlier and kept there when that fits five
   times better; then (1) is refitted on the inliers (at most MAX_FIT_POINTS, spread out).
5. Uncertainty: a jackknife over contiguous blocks (a batch's points share their stamp's
   error, so the residuals are not independent); confidence = speed correlation x the
   margin of the rigid position fit over its second-best lag (outside the main lobe, on
   a 10 ms grid: how much more of the positions' variance that lag leaves unexplained)
   x min(1, ``target_s`` / uncertainty).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from fusionctl.core.registration import rigid_fit
from fusionctl.core.timing.xcorr import parabolic_peak, second_peak

STALE_TOLERANCE_M = 1e-7      # a repeat closer than this to the previous point is the same value
JACKKNIFE_BLOCKS = 10
POSITION_LAG_STEP_S = 0.01    # lags at which the position fit is scored for the confidence's margin
MAX_FIT_POINTS = 1000         # the least-squares fits use at most this many points, evenly spread
REFINE_BOUND_S = 0.1          # a refinement further than this from the coarse latency is not trusted
OUTLIER_MAD = 5.0             # residuals above median + this many MAD are outliers (as the registration)


@dataclass
class LatencyEstimate:
    """The latency (s; the tracker's stamps are this much late), or None with a ``reason``."""

    latency_s: float | None
    sigma_s: float | None
    confidence: float
    reason: str | None = None
    details: dict[str, Any] = field(default_factory=dict)
    t_retimed: np.ndarray | None = field(default=None, repr=False)   # (N,) s, stamps re-timed (step 1, 4)
    used: np.ndarray | None = field(default=None, repr=False)        # (N,) bool, points the fit kept

    @property
    def ok(self) -> bool:
        return self.latency_s is not None


def batch_starts(t: np.ndarray, gap_s: float | None = None) -> np.ndarray:
    """Index of the first point of every batch: a point starts one when it is more than
    ``gap_s`` after the one before (default: half the 5th percentile of the steps between
    batches, the steps above a tenth of the 90th percentile)."""
    t = np.asarray(t, float)
    if t.size < 2:
        return np.zeros(min(t.size, 1), dtype=np.int64)
    dt = np.diff(t)
    if gap_s is None:
        between = dt[dt > 0.1 * float(np.percentile(dt, 90))]
        gap_s = 0.5 * float(np.percentile(between, 5)) if between.size else np.inf
    return np.r_[0, np.flatnonzero(dt > gap_s) + 1].astype(np.int64)


def tracker_rate(t: np.ndarray, starts: np.ndarray) -> float | None:
    """The tracker's point rate (Hz) from its batch stamps. A batch of n points that lost no
    slot since the batch before ends n periods after it, a lost slot makes that longer: the
    90th percentile of n / step is the rate of the intact ones; then every step is taken as
    a whole number of periods and the period fitted to all of them (least squares)."""
    t = np.asarray(t, float)
    ends = np.r_[starts[1:], t.size] - 1
    if ends.size < 3:
        return None
    sizes = np.diff(np.r_[starts, t.size])[1:]
    steps = np.diff(t[ends])
    ok = steps > 0
    if not ok.any():
        return None
    steps = steps[ok]
    rate = float(np.percentile(sizes[ok] / steps, 90))
    for short in (4.0, 16.0, np.inf):   # long gaps last: a small rate error rounds them wrong
        periods = np.maximum(np.rint(steps * rate), 1.0)
        use = periods <= short
        rate = float(periods[use].sum() / steps[use].sum())
    return rate


def debatch(t: np.ndarray, rate_hz: float, starts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Re-timed stamps (s): in each batch the last point keeps its stamp and point j of a
    batch of n is set (n - 1 - j) / rate before it; and each point's slot n - 1 - j."""
    t = np.asarray(t, float)
    ends = np.r_[starts[1:], t.size] - 1
    batch = np.repeat(np.arange(starts.size), np.diff(np.r_[starts, t.size]))
    slot = ends[batch] - np.arange(t.size)
    return t[ends[batch]] - slot / rate_hz, slot


def stale_points(y: np.ndarray, tolerance_m: float = STALE_TOLERANCE_M) -> np.ndarray:
    """Points (N, 3) equal within ``tolerance_m`` to the previous finite point: True = stale."""
    y = np.asarray(y, float)
    stale = np.zeros(len(y), dtype=bool)
    last = None
    for i in range(len(y)):
        if not np.all(np.isfinite(y[i])):
            continue
        if last is not None and float(np.max(np.abs(y[i] - last))) <= tolerance_m:
            stale[i] = True
        last = y[i]
    return stale


def _interp(t_ref: np.ndarray, p_ref: np.ndarray, tq: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(tq, t_ref, p_ref[:, c]) for c in range(3)], axis=1)


def speed_xcorr(t_ref: np.ndarray, p_ref: np.ndarray, t_dev: np.ndarray, y: np.ndarray,
                lags: np.ndarray, max_step_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Pearson correlation, at each lag L, of the tracker's speed between consecutive points
    (at most ``max_step_s`` apart) with the reference's speed over the same intervals moved
    back by L; and the number of intervals used per lag. Two passes: intervals whose speed
    the best lag's linear fit misses by more than OUTLIER_MAD MAD (a glitch, a point
    re-timed to the wrong slot) are left out of the second."""
    dt = np.diff(t_dev)
    pair = (dt > 0) & (dt <= max_step_s)
    a, b = np.flatnonzero(pair), np.flatnonzero(pair) + 1
    dt = dt[pair]
    v_dev = np.linalg.norm(y[b] - y[a], axis=1) / dt

    def v_ref(L: float) -> tuple[np.ndarray, np.ndarray]:
        ta, tb = t_dev[a] - L, t_dev[b] - L
        inside = (ta >= t_ref[0]) & (tb <= t_ref[-1])
        v = np.full(a.size, np.nan)
        v[inside] = np.linalg.norm(_interp(t_ref, p_ref, tb[inside]) - _interp(t_ref, p_ref, ta[inside]),
                                   axis=1) / dt[inside]
        return v, inside

    keep = np.ones(a.size, dtype=bool)
    for _ in range(2):
        r = np.full(lags.size, np.nan)
        n = np.zeros(lags.size, dtype=np.int64)
        for i, L in enumerate(lags):
            v, inside = v_ref(float(L))
            m = inside & keep
            if np.count_nonzero(m) >= 5 and np.std(v_dev[m]) > 0 and np.std(v[m]) > 0:
                r[i] = float(np.corrcoef(v_dev[m], v[m])[0, 1])
                n[i] = int(np.count_nonzero(m))
        if not np.isfinite(r).any() or not keep.all():
            break
        v, inside = v_ref(float(lags[int(np.nanargmax(r))]))
        gain, offset = np.polyfit(v[inside], v_dev[inside], 1)
        res = np.abs(v_dev - (gain * v + offset))
        med = np.median(res[inside])
        mad = 1.4826 * np.median(np.abs(res[inside] - med))
        keep = inside & (res <= med + OUTLIER_MAD * max(mad, 1e-9))
        if keep.sum() == inside.sum():
            break
    return r, n


class _Fit:
    """Model (1) on the points ``sel``; a point's time is its batch's last stamp minus its
    slot times the tracker period: x = (L, period, rotation vector about R0, translation,
    SMR offset - prior)."""

    def __init__(self, t_ref, p_ref, R_ref, t_end, slot, y, s0):
        self.t_ref, self.t_end, self.slot, self.y, self.s0, self.R0 = t_ref, t_end, slot.astype(float), y, s0, np.eye(3)
        self.pose = np.concatenate([p_ref, R_ref.reshape(-1, 9)], axis=1)

    def times(self, x: np.ndarray) -> np.ndarray:
        """The points' re-timed stamps (s) for period x[1]."""
        return self.t_end - self.slot * x[1]

    def smr(self, tq: np.ndarray, s: np.ndarray) -> np.ndarray:
        """SMR positions in base (K, 3) at times tq for SMR offset s (tool frame)."""
        v = np.stack([np.interp(tq, self.t_ref, self.pose[:, c]) for c in range(12)], axis=1)
        return v[:, :3] + np.einsum("nij,j->ni", v[:, 3:].reshape(-1, 3, 3), s)

    def residuals(self, x: np.ndarray, sel: np.ndarray) -> np.ndarray:
        R = self.R0 @ Rotation.from_rotvec(x[2:5]).as_matrix()
        tq = self.times(x)[sel] - x[0]
        return self.smr(tq, self.s0 + x[8:11]) @ R.T + x[5:8] - self.y[sel]

    def solve(self, x0: np.ndarray, sel: np.ndarray, loss: str, f_scale: float) -> np.ndarray:
        """x minimising the loss from x0, the period held (unbounded: scipy's bounded trf
        takes a full SVD of the Jacobian at every step)."""
        x = x0.copy()
        free = np.arange(x.size) != 1

        def fun(xf: np.ndarray) -> np.ndarray:
            x[free] = xf
            return self.residuals(x, sel).ravel()

        sol = least_squares(fun, x0[free], loss=loss, f_scale=f_scale, x_scale=np.full(10, 1e-3),
                            diff_step=1e-6, xtol=1e-12, ftol=1e-12, max_nfev=200)
        x[free] = sol.x
        return x

    def position_scores(self, x: np.ndarray, sel: np.ndarray, lags: np.ndarray) -> np.ndarray:
        """R^2 of the points ``sel`` under the best rigid map (Kabsch, SMR offset of x) at
        each lag; NaN where a point would fall outside the reference."""
        y = self.y[sel]
        sst = float(((y - y.mean(axis=0)) ** 2).sum())
        t = self.times(x)[sel]
        out = np.full(lags.size, np.nan)
        for i, L in enumerate(lags):
            tq = t - L
            if tq.min() < self.t_ref[0] or tq.max() > self.t_ref[-1] or sst <= 0:
                continue
            p = self.smr(tq, self.s0 + x[8:11])
            T = rigid_fit(p, y)
            r = p @ T[:3, :3].T + T[:3, 3] - y
            out[i] = 1.0 - float((r * r).sum()) / sst
        return out

    def start(self, L: float, period: float, sel: np.ndarray) -> np.ndarray:
        """x at lag L with the prior SMR offset: the rigid map of the predicted onto the measured points."""
        x = np.r_[L, period, np.zeros(9)]
        T = rigid_fit(self.smr(self.times(x)[sel] - L, self.s0), self.y[sel])
        self.R0 = T[:3, :3]
        x[5:8] = T[:3, 3]
        return x


def _spread(mask: np.ndarray, most: int = MAX_FIT_POINTS) -> np.ndarray:
    """``mask`` thinned to at most ``most`` points evenly spread over it (the fit's cost)."""
    idx = np.flatnonzero(mask)
    if idx.size <= most:
        return mask
    out = np.zeros(mask.size, dtype=bool)
    out[idx[np.linspace(0, idx.size - 1, most).astype(np.int64)]] = True
    return out


def _outliers(norms: np.ndarray) -> np.ndarray:
    med = np.median(norms)
    mad = 1.4826 * np.median(np.abs(norms - med))
    return norms > med + OUTLIER_MAD * max(mad, 1e-9)


def estimate_latency(t_ref: np.ndarray, p_ref: np.ndarray, R_ref: np.ndarray, valid_ref: np.ndarray,
                     t_stamp: np.ndarray, y: np.ndarray, *, smr_prior: np.ndarray | None = None,
                     rate_hz: float | None = None, batch_gap_s: float | None = None, max_latency_s: float = 1.0, min_speed_m_s: float = 0.005, noise_m: float = 5e-4,
                     target_s: float = 1e-3, min_points: int = 20) -> LatencyEstimate:
    """The latency of tracker points ``y`` (N, 3, m, any frame) stamped ``t_stamp`` (N, s)
    against the TCP poses ``p_ref`` (M, 3, m), ``R_ref`` (M, 3, 3) the robot predicts in base
    on the uniform grid ``t_ref`` (M, s, same clock and base as the stamps; ``valid_ref``
    where it has data); ``smr_prior`` (m, tool frame) starts the SMR offset, fitted with the rest.

    Lags in ``[-max_latency_s, max_latency_s]`` are searched. ``rate_hz`` / ``batch_gap_s``
    override the tracker rate and the batch split found from the stamps; ``noise_m`` is
    the soft-L1 scale of the refinement (point noise plus the timing jitter's share);
    ``target_s`` the uncertainty at which the confidence starts to drop.
    """
    t_ref = np.asarray(t_ref, float)
    p_ref = np.asarray(p_ref, float)
    R_ref = np.asarray(R_ref, float).reshape(-1, 3, 3)
    s0 = np.zeros(3) if smr_prior is None else np.asarray(smr_prior, float)
    t_stamp = np.asarray(t_stamp, float)
    y = np.asarray(y, float).reshape(-1, 3)

    def fail(reason: str, **details) -> LatencyEstimate:
        return LatencyEstimate(None, None, 0.0, reason=reason, details=details)

    finite = np.all(np.isfinite(y), axis=1)
    starts = batch_starts(t_stamp, batch_gap_s)
    rate = rate_hz or tracker_rate(t_stamp, starts)
    details: dict[str, Any] = {"points": int(t_stamp.size), "batches": int(starts.size),
                               "largest_batch": int(np.diff(np.r_[starts, t_stamp.size]).max(initial=0))}
    if rate is None or not math.isfinite(rate) or rate <= 0:
        return fail("cannot tell the tracker's rate from its stamps (set [timing] tracker_rate_hz)", **details)
    details["rate_hz"] = rate
    details["rate_source"] = "given" if rate_hz else "stamps"
    t_dev, slot = debatch(t_stamp, rate, starts)
    stale = stale_points(y)
    details["stale_points"] = int(np.count_nonzero(stale))
    usable = finite & ~stale
    # the reference must have data around a point's time at every lag tried
    bad = ~np.asarray(valid_ref, bool)
    if bad.any():
        t_bad = t_ref[bad]

        def near_gap(tq: np.ndarray) -> np.ndarray:
            i = np.clip(np.searchsorted(t_bad, tq), 1, t_bad.size - 1) if t_bad.size > 1 else np.zeros(tq.size, int)
            return np.minimum(np.abs(t_bad[i] - tq), np.abs(t_bad[np.maximum(i - 1, 0)] - tq)) < 0.05
    else:
        def near_gap(tq: np.ndarray) -> np.ndarray:
            return np.zeros(tq.size, dtype=bool)
    if np.count_nonzero(usable) < min_points:
        return fail(f"too few usable tracker points ({np.count_nonzero(usable)}; at least {min_points})", **details)

    # 3. coarse: speed cross-correlation over the lags, on the reference's grid step
    h = float(t_ref[1] - t_ref[0])
    lags = h * np.arange(-int(max_latency_s / h), int(max_latency_s / h) + 1)
    idx = np.flatnonzero(usable)
    p_smr = p_ref + np.einsum("nij,j->ni", R_ref, s0)
    r, n = speed_xcorr(t_ref, p_smr, t_dev[idx], y[idx], lags, 1.5 / rate)
    need = max(10, int(0.5 * n.max(initial=0)))
    r = np.where(n >= need, r, np.nan)
    if not np.isfinite(r).any():
        return fail("no overlap of the tracker and the robot within the latencies searched "
                    f"(+/-{max_latency_s:g} s), or no motion", **details)
    k = int(np.nanargmax(r))
    peak = float(r[k])
    coarse = float(lags[k] + parabolic_peak(r, k) * h)
    second = second_peak(r, np.isfinite(r), k)     # the best lag outside the main lobe
    details.update({"coarse_latency_s": coarse, "speed_correlation": peak, "second_peak": second})
    speed_dev = np.linalg.norm(np.diff(y[idx], axis=0), axis=1) / np.maximum(np.diff(t_dev[idx]), 1e-9)
    if float(np.max(speed_dev, initial=0.0)) < min_speed_m_s:
        return fail("no motion seen by the tracker", **details)

    # 4. refinement: (1) with a soft-L1 loss, on points well inside the reference
    sel = usable & ~near_gap(t_dev - coarse) & (t_dev - coarse > t_ref[0] + 0.1) & (t_dev - coarse < t_ref[-1] - 0.1)
    if np.count_nonzero(sel) < min_points:
        return fail(f"too few tracker points inside the robot recording at latency {coarse:.3f} s", **details)
    t_end = t_dev + slot / rate
    fit = _Fit(t_ref, p_ref, R_ref, t_end, slot, y, s0)
    x = fit.solve(fit.start(coarse, 1.0 / rate, sel), _spread(sel), "soft_l1", noise_m)
    # points of a batch that lost a later slot: try one to three slots earlier
    reassigned = 0
    for _ in range(2):
        norms = np.linalg.norm(fit.residuals(x, sel), axis=1)
        out = np.zeros(t_dev.size, dtype=bool)
        out[np.flatnonzero(sel)] = _outliers(norms)
        moved = 0
        for i in np.flatnonzero(out):
            d0 = float(norms[np.searchsorted(np.flatnonzero(sel), i)])
            base = fit.slot[i]
            d = []
            for extra in range(1, 4):
                fit.slot[i] = base + extra
                d.append(float(np.linalg.norm(fit.residuals(x, np.array([i]))[0])))
            best = int(np.argmin(d))
            fit.slot[i] = base + 1 + best if d[best] < 0.2 * d0 else base
            moved += int(fit.slot[i] != base)
        if not moved:
            break
        reassigned += moved
        x = fit.solve(x, _spread(sel), "soft_l1", noise_m)
    t_fit = fit.times(x)
    sel &= np.r_[True, np.diff(t_fit) > 0] & np.r_[np.diff(t_fit) > 0, True]   # re-timed points keep their order
    details["reassigned_points"] = reassigned
    norms = np.linalg.norm(fit.residuals(x, sel), axis=1)
    inl = ~_outliers(norms)
    used = np.zeros(t_dev.size, dtype=bool)
    used[np.flatnonzero(sel)[inl]] = True
    details["outliers"] = int(np.count_nonzero(~inl))
    details["rms_m"] = float(np.sqrt(np.mean(norms[inl] ** 2)))
    fitted = _spread(used)
    x = fit.solve(x, fitted, "linear", noise_m)
    latency = float(x[0])
    if abs(latency - coarse) > REFINE_BOUND_S:
        return fail(f"the refined latency {latency:.3f} s is more than {REFINE_BOUND_S:g} s from the speed "
                    f"correlation's {coarse:.3f} s: the two disagree", **details)

    # 5. uncertainty: jackknife over contiguous blocks of the points used
    pts = np.flatnonzero(fitted)
    blocks = np.array_split(pts, min(JACKKNIFE_BLOCKS, max(2, pts.size // 10)))
    loo = []
    for b in blocks:
        keep = fitted.copy()
        keep[b] = False
        loo.append(float(fit.solve(x, keep, "linear", noise_m)[0]))
    g = len(loo)
    sigma = float(math.sqrt((g - 1) / g * np.sum((np.asarray(loo) - np.mean(loo)) ** 2)))
    # margin: how much more of the positions' variance the second-best lag leaves unexplained
    pos_lags = np.arange(-max_latency_s, max_latency_s + 0.5 * POSITION_LAG_STEP_S, POSITION_LAG_STEP_S)
    pos_lags = np.sort(np.r_[pos_lags, latency])
    score = fit.position_scores(x, fitted, pos_lags)
    k_best = int(np.flatnonzero(pos_lags == latency)[0])
    second_pos = second_peak(score, np.isfinite(score), k_best)
    best = float(score[k_best])
    margin = float(np.clip(1.0 - (1.0 - best) / (1.0 - second_pos), 0.0, 1.0)) if second_pos < 1 else 0.0
    details["position_r2"] = best
    details["second_position_r2"] = second_pos
    confidence = float(np.clip(peak, 0.0, 1.0) * margin * min(1.0, target_s / max(sigma, 1e-12)))
    details.update({"latency_sigma_s": sigma, "n_points_used": int(np.count_nonzero(used)),
                    "n_points_fitted": int(pts.size), "smr_tool_m": (s0 + x[8:11]).tolist(),
                    "margin": margin, "refined_minus_coarse_s": latency - coarse})
    return LatencyEstimate(latency, sigma, confidence, details=details, t_retimed=fit.times(x), used=used)
