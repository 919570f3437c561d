"""Clock offset and drift of every device against the robot controller's clock.

Clock model (docs/architecture.md), seconds::

    t_ref = t_dev + offset_s + drift_ppm * 1e-6 * (t_dev - epoch_device_s)

Each device is compared with what the robot's own record (RPD: ``actual_TCP_pose``, or FK
of ``actual_q`` when it is missing) predicts that device measures:

    tracker  SMR position in the tracker frame  <->  SMR position from RPD (unknown rigid map)
    optical  velocity along each sensor axis    <->  RPD velocity of the os_k frame on its x axis
    imu      specific force in the imu frame    <->  R_imu^T (d^2/dt^2 p_imu - g) from RPD
             without acc_*: rate of turn (gyr_*) <-> R_imu^T w from RPD, or the angular speed of
             its orientation (quat_*, mat_*, euler_*) <-> the tool's angular speed

``estimate_clock`` does the work on plain arrays in two steps: a coarse search over every
offset in +/-``max_offset_s`` by masked normalised cross-correlation on a uniform grid
(``coarse_rate_hz``; partial overlaps and gaps handled by the masks), then a continuous
least-squares refinement of offset *and* drift (with a weak prior on the drift) in which
the prediction is interpolated at the mapped device times and the device's own errors are
projected out: per-channel gain and bias plus motion-dependent gain terms (optical), a
3x3 map when the IMU turns, a rigid transform for the tracker. ``align_streams`` composes
these for the streams/ tables; docs/timing.md explains the choices. A one-hour recording is
1.8 M reference samples: the reference is built in blocks and the fit's spline keeps 8 bytes
a knot and column (docs/timing.md "Memory"). No file I/O here.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import polars as pl
from scipy import signal
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation

from fusionctl.config import build_config
from fusionctl.core.clock_bounds import optical_regressors
from fusionctl.core.kinematics import GRAVITY, RobotKinematics
from fusionctl.core.memory import release_free_memory
from fusionctl.core.resample import GAP_FACTOR, coverage, median_period, segment_bounds
from fusionctl.errors import AlignmentError, ConfigError, nearest
from fusionctl.jsonsafe import json_safe

REFERENCE = "robot"
UNCERTAINTY_TARGET_S = 5e-4  # the accuracy target
BLOCK_S = 0.5  # s: residuals are taken as independent between blocks this long (uncertainty)
SHEET_NORMAL = np.array([0.0, 0.0, 1.0])  # the sheet under the optical sensors: the base xy-plane (the paper)
DEVICE_STREAMS = ("imu", "optical", "tracker")
# Below these an estimate is refused (docs/timing.md, "Confidence"). The match of every
# simulated alignment is above 0.98, its confidence above 0.39 (the calibration runs' dwells
# make the offset uncertain, 1-1.2 ms, not wrong); an IMU fitted with the wrong mounting
# matched 0.009 with an offset 1.7 s wrong. A confidence of 0.1 is an uncertainty of 5 ms.
MIN_MATCH = 0.5
MIN_CONFIDENCE = 0.1


@dataclass(frozen=True)
class TimingConfig:
    """Parameters of the clock estimation (run.toml [timing] may set any of them)."""

    max_offset_s: float = field(default=5.0, metadata={
        "unit": "s", "doc": "offsets searched: -max..+max (the whole overlap if the clocks are further apart)"})
    max_drift_ppm: float = field(default=1000.0, metadata={"unit": "ppm", "doc": "bound on the fitted drift"})
    drift_prior_ppm: float = field(default=100.0, metadata={
        "unit": "ppm", "doc": "1-sigma of the zero-mean prior on the drift (quartz clocks: tens of ppm); it "
        "only matters when a short recording hardly constrains the drift"})
    optical_gain_model: Literal["constant", "motion"] = field(default="motion", metadata={
        "doc": "constant: one gain per sensor; motion: the gain also varies linearly with the speed across "
        "the sensor's axis and below the rated speed (speckle sensors under-read motion that is not along "
        "their axis, the paper section 4, and motion slower than rated)"})
    optical_crosstalk: bool = field(default=True, metadata={
        "doc": "fit a term for motion across each optical axis (a mounting misalignment of a few mrad); "
        "without it a misalignment biases the offset by misalignment / angular rate on circular paths"})
    optical_rated_speed_m_s: float = field(default=0.2, metadata={
        "unit": "m/s", "doc": "lower end of the optical sensors' rated speed range (SICK Speetec 1D: 0.2-10 m/s); "
        "the motion gain model lets the gain change linearly below it"})
    imu_turn_rad: float = field(default=0.05, metadata={
        "unit": "rad", "doc": "when the IMU turns by more than this, its axes are fitted as a full linear map "
        "of the predicted specific force (mounting misalignment), else one gain per axis"})
    imu_interval: Literal["centred", "ending", "none"] = field(default="centred", metadata={
        "doc": "each IMU sample is the mean specific force over one sample interval (Xsens strapdown "
        "integration: velocity increment / interval), centred on its time stamp or ending at it; none: "
        "an instantaneous sample"})
    estimate_drift: bool = field(default=True, metadata={"doc": "fit a drift (else drift 0)"})
    min_speed_m_s: float = field(default=0.005, metadata={
        "unit": "m/s", "doc": "below this RPD speed the robot counts as standing still"})
    min_acc_m_s2: float = field(default=0.05, metadata={
        "unit": "m/s^2", "doc": "below this specific-force variation the IMU counts as seeing no motion"})
    min_rate_rad_s: float = field(default=0.02, metadata={
        "unit": "rad/s", "doc": "an IMU stream without acceleration is aligned from its rotation: below this "
        "angular rate the robot counts as not turning it, and the IMU as seeing no rotation"})
    min_overlap_s: float = field(default=2.0, metadata={"unit": "s", "doc": "shortest overlap accepted"})
    coarse_rate_hz: float = field(default=200.0, metadata={"unit": "Hz", "doc": "grid of the coarse search"})
    speed_lowpass_hz: float = field(default=20.0, metadata={"unit": "Hz", "doc": "tracker/RPD velocity low-pass"})
    optical_lowpass_hz: float = field(default=20.0, metadata={"unit": "Hz", "doc": "optical/RPD velocity low-pass"})
    imu_lowpass_hz: float = field(default=10.0, metadata={"unit": "Hz", "doc": "IMU/RPD specific-force low-pass"})
    min_correlation: float = field(default=0.3, metadata={
        "doc": "below this correlation of fit and signal the offset is not reported"})
    min_match: float = field(default=MIN_MATCH, metadata={
        "unit": "1", "doc": "an estimate whose match (correlation x peak margin: how sure the right offset "
        "was found) is lower is not applied (the stream is left out of aligned/) unless its stream is in "
        "accept_low_confidence; 0: no such check"})
    min_confidence: float = field(default=MIN_CONFIDENCE, metadata={
        "unit": "1", "doc": "likewise for the confidence (the match x 0.5 ms / uncertainty when the "
        "uncertainty exceeds 0.5 ms); 0: no such check"})
    accept_low_confidence: tuple[str, ...] = field(default=(), metadata={
        "doc": "streams whose estimate is applied even below min_match or min_confidence (also: ingest "
        "--accept-low-confidence STREAM)"})
    tracker_model: Literal["auto", "clock", "latency"] = field(default="auto", metadata={
        "doc": "clock: the tracker has its own clock (offset + drift); latency: its stamps are on the robot's "
        "clock (ROS host time) but late and batched (core/latency.py); auto: latency for a tracker read "
        "from a ROS bag, else clock"})
    tracker_rate_hz: float | None = field(default=None, metadata={
        "unit": "Hz", "doc": "latency model: the tracker's point rate (default: from the batch stamps)"})
    tracker_batch_gap_s: float | None = field(default=None, metadata={
        "unit": "s", "doc": "latency model: points closer than this are one batch (default: from the stamps)"})
    max_latency_s: float = field(default=1.0, metadata={
        "unit": "s", "doc": "latency model: latencies searched, -max..+max"})
    min_latency_confidence: float = field(default=0.5, metadata={
        "doc": "latency model: a latency of lower confidence is not applied unless "
        "apply_low_confidence_latency is set"})
    apply_low_confidence_latency: bool = field(default=False, metadata={
        "doc": "latency model: apply a latency below min_latency_confidence (with a warning)"})

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name in ("min_match", "min_confidence"):
                if not 0.0 <= v <= 1.0:
                    raise ValueError(f"{f.name} must lie in [0, 1], got {v}")
            elif isinstance(v, float) and not (math.isfinite(v) and v > 0):
                raise ValueError(f"{f.name} must be a positive number, got {v}")
        unknown = [s for s in self.accept_low_confidence if s not in DEVICE_STREAMS]
        if unknown:
            raise ValueError(f"accept_low_confidence: no stream '{unknown[0]}' (streams: {', '.join(DEVICE_STREAMS)})")


@dataclass
class ClockEstimate:
    """One device clock against the reference; ``offset_s`` None (with a ``reason``) when not estimable."""

    offset_s: float | None
    drift_ppm: float | None
    epoch_device_s: float
    method: str
    confidence: float
    residual_s: float | None
    n_samples: int
    reason: str | None = None
    manual: bool = False
    details: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.offset_s is not None

    def to_ref(self, t_dev_s: np.ndarray | float) -> np.ndarray:
        """Device times (s) on the reference clock (s)."""
        if self.offset_s is None:
            raise AlignmentError(f"no clock estimate: {self.reason}")
        t = np.asarray(t_dev_s, dtype=float)
        return t + self.offset_s + (self.drift_ppm or 0.0) * 1e-6 * (t - self.epoch_device_s)

    def as_json(self) -> dict[str, Any]:
        """The timing.json entry of this stream (docs/architecture.md), plus diagnostics."""
        out: dict[str, Any] = {
            "offset_s": self.offset_s, "drift_ppm": self.drift_ppm,
            "epoch_device_s": self.epoch_device_s, "method": self.method,
            "confidence": self.confidence, "residual_s": self.residual_s,
            "manual": self.manual, "n_samples": self.n_samples,
        }
        if self.reason is not None:
            out["reason"] = self.reason
        out.update(json_safe(self.details, digits=12))   # 12 digits: byte-stable across BLAS threads
        return out


def mapping_error_s(offset_s: float, drift_ppm: float, epoch_s: float,
                    true_offset_s: float, true_drift_ppm: float, true_epoch_s: float,
                    t_dev_s: np.ndarray) -> float:
    """Largest difference (s) between two clock mappings over the device times ``t_dev_s``."""
    t = np.asarray(t_dev_s, dtype=float)
    a = offset_s + drift_ppm * 1e-6 * (t - epoch_s)
    b = true_offset_s + true_drift_ppm * 1e-6 * (t - true_epoch_s)
    return float(np.max(np.abs(a - b)))


def map_times_ns(t_dev_ns: np.ndarray, offset_s: float, drift_ppm: float, epoch_device_s: float) -> np.ndarray:
    """int64 device nanoseconds on the reference clock, exact to a nanosecond for any clock base."""
    t = np.asarray(t_dev_ns, dtype=np.int64)
    if t.size:
        ends = np.array([t.min(), t.max()], dtype=np.float64) * 1e-9
        mapped = ends + offset_s + drift_ppm * 1e-6 * (ends - epoch_device_s)
        if not np.all(np.abs(mapped) < 9.2e9):
            raise AlignmentError(f"offset {offset_s!r} s puts the device times at {mapped.max():.4g} s on the "
                                 "reference clock, beyond int64 nanoseconds (+/-292 years)")
    dt = (t - _seconds_to_ns(epoch_device_s)).astype(np.float64)
    return t + np.int64(_seconds_to_ns(offset_s)) + np.round(drift_ppm * 1e-6 * dt).astype(np.int64)


def _seconds_to_ns(x: float) -> int:
    """Exact nanoseconds of a float number of seconds (x * 1e9 in floats loses ~100 ns near 1e9 s)."""
    whole = math.floor(x)
    return int(whole) * 1_000_000_000 + int(round((x - whole) * 1e9))


# --- signal conditioning on sampled data -----------------------------------------------------
def _segments(t: np.ndarray, valid: np.ndarray, max_gap: float | None = None):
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
    idx, tv, period, segs = _segments(t, valid)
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


def _to_grid(t: np.ndarray, y: np.ndarray, valid: np.ndarray, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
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


# --- coarse search: masked normalised cross-correlation ------------------------------------
def masked_xcorr(f: np.ndarray, mf: np.ndarray, g: np.ndarray, mg: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pearson correlation of f[i + k] with g[i] over the samples both masks keep, for every lag k.

    f (Nf x C), g (Ng x C) on the same uniform step; returns (lags, r (K x C), n (K)) for
    k = -(Ng-1) .. Nf-1, where n is the number of overlapping valid samples.
    """
    f = np.asarray(f, float).reshape(len(mf), -1)
    g = np.asarray(g, float).reshape(len(mg), -1)
    mf_ = mf.astype(float)
    mg_ = mg.astype(float)

    def corr(a, b):
        return signal.correlate(a, b, mode="full", method="fft")

    n = np.rint(corr(mf_, mg_))
    lags = np.arange(-(len(mg) - 1), len(mf))
    r = np.zeros((lags.size, f.shape[1]))
    safe = np.maximum(n, 1.0)
    for c in range(f.shape[1]):
        fc = np.where(mf, f[:, c] - f[mf, c].mean(), 0.0) if mf.any() else np.zeros(len(mf))
        gc = np.where(mg, g[:, c] - g[mg, c].mean(), 0.0) if mg.any() else np.zeros(len(mg))
        sf, sg = corr(fc, mg_), corr(mf_, gc)
        sff, sgg = corr(fc * fc, mg_), corr(mf_, gc * gc)
        sfg = corr(fc, gc)
        num = sfg - sf * sg / safe
        vf = sff - sf * sf / safe
        vg = sgg - sg * sg / safe
        eps_f = 1e-12 * float(np.max(vf, initial=0.0))
        eps_g = 1e-12 * float(np.max(vg, initial=0.0))
        good = (n >= 3) & (vf > eps_f) & (vg > eps_g) & (vf > 0) & (vg > 0)
        r[good, c] = num[good] / np.sqrt(vf[good] * vg[good])
    return lags, np.clip(r, -1.0, 1.0), n


def _peaks_score(r: np.ndarray, weights: np.ndarray, signed: bool) -> np.ndarray:
    w = weights / weights.sum()
    if signed:
        return r @ w
    return np.sqrt(np.clip((r * r) @ w, 0.0, None))


def parabolic_peak(s: np.ndarray, k: int) -> float:
    """Where between samples (-0.5..0.5) the peak at index ``k`` of ``s`` is, by the parabola
    through k-1, k, k+1 (0 at an edge, next to a non-finite value, or without a maximum)."""
    if 0 < k < s.size - 1 and np.isfinite(s[k - 1]) and np.isfinite(s[k + 1]):
        den = s[k - 1] - 2 * s[k] + s[k + 1]
        if den < 0:
            return float(np.clip(0.5 * (s[k - 1] - s[k + 1]) / den, -0.5, 0.5))
    return 0.0


def second_peak(score: np.ndarray, ok: np.ndarray, k: int) -> float:
    """The best score outside the main lobe around index k (the lobe ends at the first minimum)."""
    s = np.where(ok, score, -np.inf)
    lo = k
    while lo > 0 and s[lo - 1] <= s[lo] and np.isfinite(s[lo - 1]):
        lo -= 1
    hi = k
    while hi < s.size - 1 and s[hi + 1] <= s[hi] and np.isfinite(s[hi + 1]):
        hi += 1
    outside = np.concatenate([s[:lo], s[hi + 1:]])
    outside = outside[np.isfinite(outside)]
    return float(max(outside.max(initial=0.0), 0.0))


# --- refinement -----------------------------------------------------------------------------
def _kabsch(P: np.ndarray, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation R and translation t minimising sum |Y - (R P + t)|^2."""
    pm, ym = P.mean(axis=0), Y.mean(axis=0)
    H = (P - pm).T @ (Y - ym)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, ym - R @ pm


class _KnotSpline:
    """Not-a-knot cubic spline through the columns of ``y`` (M knots x Q) at the knots ``x``.

    The same numbers as ``CubicSpline(x, y, axis=0)``, to the last bit (tests/core/test_timing.py;
    except with exactly 3 knots, where scipy's dense solve rounds by the column count), in less
    memory: it keeps the knot slopes beside ``y`` (8 bytes per knot and column instead
    of the 32 of the polynomial coefficients, built one column at a time) and evaluates in
    blocks of ``BLOCK`` points. A one-hour robot log is 1.8 M knots.
    """

    BLOCK = 16384

    def __init__(self, x: np.ndarray, y: np.ndarray):
        self.x = np.ascontiguousarray(x, dtype=float)
        self.y = np.asarray(y, dtype=float)   # a view is fine: rows are gathered
        m, q = self.y.shape
        self.s = np.zeros((m, q))
        self.last = np.empty((2, q))   # the last interval's cubic and quadratic coefficients
        for j in range(q):
            spl = CubicSpline(self.x, self.y[:, j])
            self.s[:-1, j] = spl.c[2]  # CubicSpline keeps the slope at each interval's left knot...
            self.last[:, j] = spl.c[:2, -1]  # ...and not the one at the last knot: keep what needs it

    def __call__(self, xe: np.ndarray) -> np.ndarray:
        """(len(xe), Q) values; beyond the knots the end polynomials extend (as CubicSpline)."""
        x, y, s = self.x, self.y, self.s
        m = x.size
        out = np.empty((len(xe), y.shape[1]))
        for a in range(0, len(xe), self.BLOCK):
            xb = xe[a:a + self.BLOCK]
            i = np.searchsorted(x, xb, side="right") - 1
            np.clip(i, 0, m - 2, out=i)
            x0 = x[i]
            h = (x[i + 1] - x0)[:, None]
            # the coefficients of CubicHermiteSpline, in its order of operations
            y0, s0 = y[i], s[i]
            slope = y[i + 1] - y0
            slope /= h
            c0 = s0 + s[i + 1]
            c0 -= 2 * slope
            c0 /= h
            c1 = slope - s0
            c1 /= h
            c1 -= c0
            c0 /= h
            end = i == m - 2
            if end.any():
                c0[end] = self.last[0]
                c1[end] = self.last[1]
            # and PPoly's evaluation: c3 + c2 z + c1 z^2 + c0 z^3, summed in this order
            z = (xb - x0)[:, None]
            z2 = z * z
            z3 = z2 * z
            r = out[a:a + self.BLOCK]
            np.add(0.0, y0, out=r)
            s0 *= z
            r += s0
            c1 *= z2
            r += c1
            c0 *= z3
            r += c0
        return out


def _regressor_basis(t_ref: np.ndarray, s_ref: np.ndarray, valid_ref: np.ndarray,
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


class _Problem:
    """Residuals of device samples against the interpolated reference for a clock (offset, drift).

    ``basis`` and ``cols`` are ``_regressor_basis``'s: the prediction of each channel and
    further regressors (e.g. speed-dependent gain terms) that enter the nuisance fit linearly
    beside it. The problem keeps ``basis`` (no copy).
    """

    def __init__(self, t_ref, basis, cols, t_dev, s_dev, sel, epoch, nuisance):
        self.channels, self.k = cols.shape
        self.cols = cols
        self.spline = _KnotSpline(t_ref, basis)
        self.distinct = bool(np.array_equal(cols.ravel(), np.arange(cols.size)))
        self.t_dev = t_dev[sel]
        self.y = s_dev[sel]
        self.epoch = epoch
        self.nuisance = nuisance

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
            return _kabsch(pred[:, :, 0], y)
        # per channel: y = sum_k coef_k * regressor_k + bias, by least squares
        coefs = np.zeros((self.channels, self.k + 1))
        for c in range(self.channels):
            X = np.column_stack([pred[:, c, :], np.ones(len(y))])
            scale = np.sqrt((X * X).mean(axis=0))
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
        if mask is None:
            pred, y = self.predict(offset_s, drift_ppm), self.y
        else:  # the spline only where it is needed (the window checks use a fraction of the samples)
            pred, y = self.predict(offset_s, drift_ppm, self.t_dev[mask]), self.y[mask]
        params = fixed if fixed is not None else self.fit_nuisance(pred, y)
        return y - self.apply(pred, params)


def _gauss_newton(fun, x0: np.ndarray, lo: np.ndarray, hi: np.ndarray, steps: np.ndarray,
                  tol: np.ndarray, max_iter: int = 40) -> np.ndarray:
    """Minimise |fun(x)|^2 for a few parameters: Levenberg-Marquardt with central differences.

    ``steps`` are the finite-difference steps and ``tol`` the step sizes at which to stop,
    per parameter; x stays within [lo, hi].
    """
    x = np.clip(np.asarray(x0, float), lo, hi)
    r = fun(x)
    cost = float(r @ r)
    lam = 1e-3
    for _ in range(max_iter):
        J = np.empty((r.size, x.size))
        for j in range(x.size):
            e = np.zeros(x.size)
            e[j] = steps[j]
            J[:, j] = (fun(x + e) - fun(x - e)) / (2.0 * steps[j])
        A = J.T @ J
        g = J.T @ r
        d = np.diag(A).copy()
        d[d <= 0] = 1.0
        while True:
            step = np.linalg.solve(A + lam * np.diag(d), -g)
            xn = np.clip(x + step, lo, hi)
            rn = fun(xn)
            cn = float(rn @ rn)
            if cn <= cost:
                break
            lam *= 4.0
            if lam > 1e10:
                return x
        moved = np.abs(xn - x)
        x, r, cost = xn, rn, cn
        lam = max(lam / 3.0, 1e-9)
        if np.all(moved <= tol):
            break
    return x


def _refine(problem: _Problem, offset0: float, drift0: float, *, fit_drift: bool, max_drift_ppm: float,
            mask: np.ndarray | None = None, fixed=None, span_ms: float = 50.0,
            prior_weight: float = 0.0) -> np.ndarray:
    """Least-squares (offset, drift) around (offset0, drift0); x in (ms from offset0, ppm).

    ``prior_weight`` w adds the residual w * drift_ppm: a zero-mean Gaussian prior on the drift.
    """
    if fit_drift:
        def fun(x):
            r = problem.residual(offset0 + x[0] * 1e-3, x[1], mask, fixed).ravel()
            return np.append(r, prior_weight * x[1]) if prior_weight > 0 else r
        x = _gauss_newton(fun, np.array([0.0, drift0]), np.array([-span_ms, -max_drift_ppm]),
                          np.array([span_ms, max_drift_ppm]), steps=np.array([1e-3, 0.01]),
                          tol=np.array([1e-5, 1e-3]))
        return np.array([offset0 + x[0] * 1e-3, x[1]])

    def fun1(x):
        return problem.residual(offset0 + x[0] * 1e-3, drift0, mask, fixed).ravel()
    x = _gauss_newton(fun1, np.array([0.0]), np.array([-span_ms]), np.array([span_ms]),
                      steps=np.array([1e-3]), tol=np.array([1e-5]))
    return np.array([offset0 + x[0] * 1e-3, drift0])


def estimate_clock(t_ref: np.ndarray, s_ref: np.ndarray, t_dev: np.ndarray, s_dev: np.ndarray, *,
                   max_offset_s: float | None = 5.0, valid_ref: np.ndarray | None = None,
                   valid_dev: np.ndarray | None = None, coarse_ref: np.ndarray | None = None,
                   coarse_dev: np.ndarray | None = None, nuisance: Literal["gain", "rigid"] = "gain",
                   signed: bool = False, drift_ppm: float | None = None, max_drift_ppm: float = 1000.0,
                   drift_prior_ppm: float | None = 100.0, regressors_ref: np.ndarray | None = None,
                   coarse_rate_hz: float = 200.0, min_overlap_s: float = 2.0,
                   min_correlation: float = 0.3, epoch_device_s: float | None = None,
                   label: str = "signal") -> ClockEstimate:
    """Offset and drift mapping device times ``t_dev`` onto reference times ``t_ref`` (both s).

    ``s_ref`` (M x C) is what the reference predicts the device measures, sampled at
    ``t_ref`` (uniform grid); ``s_dev`` (N x C) is what it measured. The device is modelled
    as ``s_dev = gain * s_ref(t_ref(t_dev)) + bias`` per channel (``nuisance="gain"``; the
    gain's sign is free, so a flipped axis is found) or ``R s_ref + t`` (``"rigid"``, for
    positions in an unknown frame); ``regressors_ref`` (M x C x K) adds K more terms per
    channel to the gain model (``s_dev = sum_k b_k r_k + gain * s_ref + bias``), for sensors
    whose gain depends on the motion. ``coarse_ref``/``coarse_dev`` optionally replace the
    signals in the coarse search (e.g. speeds for the rigid case); ``signed`` makes the
    coarse search prefer positive correlation. ``drift_ppm`` given: drift held fixed; else it
    is fitted with a zero-mean Gaussian prior of ``drift_prior_ppm`` (None: no prior), which
    only matters when the data hardly constrain it (short recordings).
    Offsets are searched in +/-``max_offset_s`` (None: every offset with enough overlap).
    Times should share a nearby base (subtract it first) to keep float precision.
    """
    signals = {"s_ref": s_ref, "s_dev": s_dev, "coarse_ref": coarse_ref, "coarse_dev": coarse_dev,
               "regressors_ref": regressors_ref}
    del s_ref, s_dev, coarse_ref, coarse_dev, regressors_ref
    return _estimate_clock(t_ref, t_dev, signals, max_offset_s=max_offset_s, valid_ref=valid_ref,
                           valid_dev=valid_dev, nuisance=nuisance, signed=signed, drift_ppm=drift_ppm,
                           max_drift_ppm=max_drift_ppm, drift_prior_ppm=drift_prior_ppm,
                           coarse_rate_hz=coarse_rate_hz, min_overlap_s=min_overlap_s,
                           min_correlation=min_correlation, epoch_device_s=epoch_device_s, label=label)


def _estimate_clock(t_ref: np.ndarray, t_dev: np.ndarray, signals: dict[str, np.ndarray | None], *,
                    max_offset_s: float | None, valid_ref: np.ndarray | None, valid_dev: np.ndarray | None,
                    nuisance: str, signed: bool, drift_ppm: float | None, max_drift_ppm: float,
                    drift_prior_ppm: float | None, coarse_rate_hz: float, min_overlap_s: float,
                    min_correlation: float, epoch_device_s: float | None, label: str) -> ClockEstimate:
    """``estimate_clock`` with its arrays in ``signals`` (keys s_ref, s_dev, coarse_ref,
    coarse_dev, regressors_ref), which it empties: then nothing but this function holds them,
    and it frees them once the fit's spline is built (a one-hour recording: ~100 MB each)."""
    t_ref = np.asarray(t_ref, float)
    t_dev = np.asarray(t_dev, float)
    s_ref = np.asarray(signals.pop("s_ref"), float).reshape(t_ref.size, -1)
    s_dev = np.asarray(signals.pop("s_dev"), float).reshape(t_dev.size, -1)
    coarse_ref, coarse_dev = signals.pop("coarse_ref"), signals.pop("coarse_dev")
    regressors_ref = signals.pop("regressors_ref")
    valid_ref = np.ones(t_ref.size, bool) if valid_ref is None else np.asarray(valid_ref, bool)
    valid_dev = np.ones(t_dev.size, bool) if valid_dev is None else np.asarray(valid_dev, bool)
    valid_ref = valid_ref & np.all(np.isfinite(s_ref), axis=1)
    valid_dev = valid_dev & np.all(np.isfinite(s_dev), axis=1)
    c_ref = s_ref if coarse_ref is None else np.asarray(coarse_ref, float).reshape(t_ref.size, -1)
    c_dev = s_dev if coarse_dev is None else np.asarray(coarse_dev, float).reshape(t_dev.size, -1)
    cv_ref = valid_ref & np.all(np.isfinite(c_ref), axis=1)
    cv_dev = valid_dev & np.all(np.isfinite(c_dev), axis=1)
    dev_valid_t = t_dev[valid_dev]
    if epoch_device_s is None:
        epoch_device_s = float(0.5 * (t_dev.min() + t_dev.max())) if t_dev.size else 0.0
    method = f"xcorr {label}"

    def fail(reason: str, **details) -> ClockEstimate:
        return ClockEstimate(None, None, float(epoch_device_s), method, 0.0, None, 0, reason=reason,
                             details=details)

    if dev_valid_t.size < 10 or np.count_nonzero(valid_ref) < 10:
        return fail(f"too few valid samples ({dev_valid_t.size} device, {np.count_nonzero(valid_ref)} reference)")

    # coarse: both on grids of step h starting at their first samples
    h = 1.0 / coarse_rate_hz
    Tr, Td = t_ref[0], t_dev[0]
    gr = Tr + h * np.arange(int((t_ref[-1] - Tr) / h) + 1)
    gd = Td + h * np.arange(int((t_dev[-1] - Td) / h) + 1)
    f, mf = _to_grid(t_ref, c_ref, cv_ref, gr)
    g, mg = _to_grid(t_dev, c_dev, cv_dev, gd)
    lags, r, n = masked_xcorr(f, mf, g, mg)
    offsets = Tr - Td + lags * h
    need = max(min_overlap_s * coarse_rate_hz, 0.5 * n.max())
    ok = n >= need
    if max_offset_s is not None:  # a little beyond the range, so that +/-max itself is interior
        ok &= np.abs(offsets) <= max_offset_s + 0.1
    if not ok.any():
        rng = f"within offsets of +/-{max_offset_s:g} s " if max_offset_s is not None else ""
        return fail(f"no overlap: {rng}the {label} recording overlaps the reference by less than "
                    f"{min_overlap_s:g} s")
    weights = np.array([np.var(f[mf, c]) if mf.any() else 0.0 for c in range(f.shape[1])])
    if not np.any(weights > 0):
        return fail(f"the reference {label} is constant")
    weights = np.where(weights > 0, weights, 0.0)
    score = _peaks_score(r, weights, signed)
    s_ok = np.where(ok, score, -np.inf)
    k = int(np.argmax(s_ok))
    coarse = float(offsets[k] + parabolic_peak(s_ok, k) * h)
    peak = float(score[k])
    second = second_peak(score, ok, k)
    details: dict[str, Any] = {"coarse_offset_s": coarse, "coarse_peak": peak, "second_peak": second}

    # refinement on the device samples that map well inside the reference at the coarse offset
    drift0 = 0.0 if drift_ppm is None else float(drift_ppm)
    margin = 0.25 + (max_drift_ppm if drift_ppm is None else abs(drift0)) * 1e-6 * (
        0.5 * (t_dev.max() - t_dev.min()))
    mapped = t_dev + coarse + drift0 * 1e-6 * (t_dev - epoch_device_s)
    near = np.clip(np.rint((mapped - t_ref[0]) / (t_ref[1] - t_ref[0])).astype(np.int64), 0, t_ref.size - 1)
    # reference validity must hold in a neighbourhood (the offset moves during refinement)
    pad = max(1, int(round(0.05 / (t_ref[1] - t_ref[0]))))
    bad_ref = ~valid_ref
    if bad_ref.any():
        bad_ref = np.convolve(bad_ref.astype(float), np.ones(2 * pad + 1), mode="same") > 0
    sel = valid_dev & (mapped > t_ref[0] + margin) & (mapped < t_ref[-1] - margin) & ~bad_ref[near]
    n_sel = int(np.count_nonzero(sel))
    overlap_s = float(t_dev[sel].max() - t_dev[sel].min()) if n_sel else 0.0
    details["overlap_s"] = overlap_s
    if overlap_s < min_overlap_s or n_sel < 10:
        return fail(f"no overlap: at the best offset the {label} recording overlaps the reference by "
                    f"{overlap_s:.2f} s, less than {min_overlap_s:g} s", **details)
    extra = None
    if regressors_ref is not None:
        extra = np.asarray(regressors_ref, float).reshape(t_ref.size, s_ref.shape[1], -1)
    basis, cols = _regressor_basis(t_ref, s_ref, valid_ref, extra)
    # the basis holds what the refinement needs: free the rest first (one-hour log: ~100 MB an array)
    del extra, regressors_ref, s_ref, coarse_ref, c_ref, c_dev, f, g, mf, mg, lags, r, n
    del offsets, score, s_ok, mapped, near, bad_ref
    prob = _Problem(t_ref, basis, cols, t_dev, s_dev, sel, epoch_device_s, nuisance)
    del basis
    fit_drift = drift_ppm is None
    x = _refine(prob, coarse, drift0, fit_drift=False, max_drift_ppm=max_drift_ppm)
    weight = 0.0
    if fit_drift:
        # the drift prior weighs as much against the residuals as the data's own uncertainty
        # of the drift says (from the free fit: an unfitted drift would inflate it)
        free = _refine(prob, x[0], x[1], fit_drift=True, max_drift_ppm=max_drift_ppm)
        if drift_prior_ppm:
            try:
                weight = _prior_weight(*_data_covariance(prob, free, None, True), drift_prior_ppm)
            except np.linalg.LinAlgError:
                weight = 0.0
            x = _refine(prob, x[0], x[1], fit_drift=True, max_drift_ppm=max_drift_ppm, prior_weight=weight)
        else:
            x = free
    # one pass of outlier rejection (glitches, samples the prediction cannot explain)
    res = prob.residual(x[0], x[1])
    rn = np.sqrt((res * res).sum(axis=1))
    mad = np.median(np.abs(rn - np.median(rn))) * 1.4826
    inl = rn <= np.median(rn) + 6.0 * max(mad, 1e-15)
    if np.count_nonzero(~inl) and np.count_nonzero(inl) > 10:
        x = _refine(prob, x[0], x[1], fit_drift=fit_drift, max_drift_ppm=max_drift_ppm, mask=inl,
                    prior_weight=weight)
    pred = prob.predict(x[0], x[1], prob.t_dev[inl])
    y = prob.y[inl]
    params = prob.fit_nuisance(pred, y)
    res = y - prob.apply(pred, params)
    sst = float(((y - y.mean(axis=0)) ** 2).sum())
    corr = math.sqrt(max(0.0, 1.0 - float((res * res).sum()) / sst)) if sst > 0 else 0.0
    details.update({"correlation": corr, "n_outliers": int(np.count_nonzero(~inl))})
    if nuisance == "gain":
        details["gain"] = [float(v) for v in params[:, 0]]
    else:
        details["rms_m"] = float(np.sqrt((res * res).sum(axis=1).mean()))
    del pred, y, res, rn
    if corr < min_correlation:
        return fail(f"no consistent match: the best clock explains only {100 * corr ** 2:.0f} % of the "
                    f"{label}'s variance", **details)

    residual_s, windows = _window_check(prob, x, params, inl)
    details["windows"] = windows
    sig = _uncertainty(prob, x, inl, fit_drift, t_dev[valid_dev], drift_prior_ppm if fit_drift else None)
    details.update(sig)
    # margin over the second-best offset: how much more variance it leaves unexplained
    confidence = match_confidence(corr, peak, second)
    # an estimate less certain than the 0.5 ms target (by the fit or by the windows) scores lower
    u = max(residual_s or 0.0, sig["mapping_sigma_s"] or 0.0)
    if u > UNCERTAINTY_TARGET_S:
        confidence *= UNCERTAINTY_TARGET_S / u
    method = f"xcorr {label} + least-squares {'offset+drift' if fit_drift else 'offset'}"
    # Rounded to 1 ns and 1e-6 ppm (far below the fit's uncertainty) so that the last bits of
    # a multi-threaded least-squares solve cannot change the mapped int64 time stamps.
    return ClockEstimate(round(float(x[0]), 9), round(float(x[1]), 6), float(epoch_device_s), method,
                         confidence, residual_s, int(np.count_nonzero(inl)), details=details)


def match_confidence(correlation: float, peak: float, second: float) -> float:
    """How sure the fit is of having found the right offset (0..1): the correlation of fit and
    signal times the margin of the coarse peak over the best one outside its main lobe,
    ``1 - (1 - peak²)/(1 - second²)`` (the part of ``confidence`` before the uncertainty)."""
    margin = float(np.clip(1.0 - (1.0 - peak ** 2) / (1.0 - second ** 2), 0.0, 1.0)) if second < 1 else 0.0
    return float(np.clip(correlation, 0.0, 1.0) * margin)


def _noise_scale(r: np.ndarray) -> tuple[float, float]:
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


def _data_covariance(prob: _Problem, x: np.ndarray, inl: np.ndarray | None, fit_drift: bool,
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
    s2, tau = _noise_scale(r0)
    white = s2 * tau * Ai
    scale = np.sqrt(np.maximum(np.diag(sandwich), np.diag(white)) / np.maximum(np.diag(white), 1e-300))
    return A, white * np.outer(scale, scale)


def _prior_weight(A: np.ndarray, C: np.ndarray, prior_ppm: float) -> float:
    """Weight w of the residual w * drift_ppm that makes it a Gaussian prior of ``prior_ppm``.

    Near the minimum the cost sum r^2 changes by A_eff (d - d_hat)^2 in the drift, with
    A_eff = 1 / (A^-1)_dd, while the data's variance of the drift is C_dd; in cost units a
    prior of sigma_p is then w^2 = A_eff * C_dd / sigma_p^2.
    """
    Ai = np.linalg.inv(A)
    a_eff = 1.0 / float(Ai[1, 1]) if Ai[1, 1] > 0 else 0.0
    return math.sqrt(max(a_eff * float(C[1, 1]), 0.0)) / prior_ppm


def _uncertainty(prob: _Problem, x: np.ndarray, inl: np.ndarray, fit_drift: bool,
                 t_all: np.ndarray, prior_ppm: float | None) -> dict[str, float | None]:
    """1-sigma of offset, drift and of the mapping (max over the device's samples).

    The data covariance of ``_data_covariance`` combined with the drift prior.
    """
    try:
        _, C = _data_covariance(prob, x, inl, fit_drift)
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


def _window_check(prob: _Problem, x: np.ndarray, params, inl: np.ndarray) -> tuple[float | None, list]:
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
        xw = _refine(prob, x[0], x[1], fit_drift=False, max_drift_ppm=1.0, mask=m, fixed=params, span_ms=20.0)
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


# --- what the robot's record predicts each device sees ----------------------------------------
@dataclass
class ReferenceMotion:
    """The robot's TCP on a uniform grid of the reference clock (s, relative to ``base_ns``)."""

    t: np.ndarray
    p_tool: np.ndarray      # (M, 3) m in base
    R_tool: np.ndarray      # (M, 3, 3)
    valid: np.ndarray       # grid points covered by robot samples
    base_ns: int
    source: str             # "rpd" or "fk"
    frames: dict[str, np.ndarray]  # T_tool_<frame> (4x4), constant
    note: str = ""
    _tool_speed: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False)

    @property
    def fs(self) -> float:
        return 1.0 / (self.t[1] - self.t[0])

    def origin(self, name: str) -> np.ndarray:
        """Origin (M, 3) of a tool frame in base."""
        return self.p_tool + self.R_tool @ self.frames[name][:3, 3]

    def frame(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """Origin (M, 3) and rotation (M, 3, 3) of a tool frame in base."""
        return self.origin(name), self.R_tool @ self.frames[name][:3, :3]

    def tool_speed(self) -> tuple[np.ndarray, np.ndarray]:
        """TCP speed (m/s, 5 Hz low-pass) on the grid and where it is valid; computed once."""
        if self._tool_speed is None:
            v, ok = self.lowpassed(self.p_tool, 5.0, derivative=1)
            self._tool_speed = (_speed(v), ok)
        return self._tool_speed

    def lowpassed(self, y: np.ndarray, cutoff_hz: float, derivative: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Zero-phase low-pass (of a derivative) on the grid; edges and robot gaps masked."""
        out, _ = lowpass(self.t, y, np.ones(self.t.size, bool), cutoff_hz, derivative=derivative, trim=False)
        return out, self.filtered_valid(cutoff_hz)

    def filtered_valid(self, cutoff_hz: float) -> np.ndarray:
        """Where a low-pass at ``cutoff_hz`` is valid: away from the edges and the robot's gaps."""
        edge = int(math.ceil(self.fs / cutoff_hz))
        ok = self.valid.copy()
        if (~ok).any():
            ok &= np.convolve((~self.valid).astype(float), np.ones(2 * edge + 1), mode="same") == 0
        ok[:edge] = False
        ok[-edge:] = False
        return ok


POSE_BLOCK = 1 << 16  # robot samples per block when the poses are put on the grid (memory)


def fk_tcp_offset(kin: RobotKinematics, q: np.ndarray, p: np.ndarray, R: np.ndarray
                  ) -> tuple[np.ndarray, float, np.ndarray]:
    """Where FK of joint angles ``q`` (n, 6) [rad] puts the tool frame, seen from the
    controller's TCP (positions ``p`` (n, 3) [m], rotations ``R`` (n, 3, 3)): the median
    translation (3,) [m] in the TCP frame, the median rotation angle [rad] and the mean rotation."""
    T_fk = kin.poses(q, "tool")
    T_rpd = np.zeros_like(T_fk)
    T_rpd[:, :3, :3], T_rpd[:, :3, 3], T_rpd[:, 3, 3] = R, p, 1.0
    rel = np.linalg.inv(T_rpd) @ T_fk
    rot = Rotation.from_matrix(rel[:, :3, :3])
    return np.median(rel[:, :3, 3], axis=0), float(np.median(rot.magnitude())), rot.mean().as_matrix()


def fk_tcp_mismatch(robot: pl.DataFrame, kin: RobotKinematics, n: int = 20) -> tuple[float, float] | None:
    """How far FK of ``actual_q`` (with ``kin``'s robot, calibration and tool) is from the
    controller's ``actual_TCP_pose``, over up to ``n`` samples spread over the table:
    (distance [m], angle [rad]), medians; None without both sets of columns or valid rows."""
    q_cols = [f"actual_q_{i}" for i in range(6)]
    rpd_cols = [f"actual_TCP_pose_{i}" for i in range(6)]
    if not all(c in robot.columns for c in (*q_cols, *rpd_cols)):
        return None
    # every k-th row first: an hour at 500 Hz is 1.8 M rows, of which ~10 n are plenty (memory)
    both = robot.select([*q_cols, *rpd_cols]).gather_every(max(1, robot.height // (10 * n))).to_numpy().astype(float)
    ok = np.flatnonzero(np.isfinite(both).all(axis=1))
    if ok.size == 0:
        return None
    at = ok[np.linspace(0, ok.size - 1, min(n, ok.size)).astype(int)]
    rows = both[at]
    d, ang, _ = fk_tcp_offset(kin, rows[:, :6], rows[:, 6:9], Rotation.from_rotvec(rows[:, 9:]).as_matrix())
    return float(np.linalg.norm(d)), ang


def reference_motion(robot: pl.DataFrame, kin: RobotKinematics, base_ns: int) -> ReferenceMotion:
    """The robot table's TCP motion (RPD, else FK of actual_q) on a uniform grid at its median rate.

    Poses are computed and interpolated block by block: the memory is that of the grid's
    positions and rotations (100 bytes a sample) whatever the recording's length.
    """
    if "t_ns" not in robot.columns or robot.height < 10:
        raise AlignmentError("the robot stream needs a t_ns column and at least 10 samples", column="t_ns")
    t_ns = robot["t_ns"].to_numpy()
    if not bool(np.all(np.diff(t_ns) > 0)):   # a copy only when it is needed
        robot = robot.sort("t_ns").unique(subset="t_ns", keep="first", maintain_order=True)
        t_ns = robot["t_ns"].to_numpy()
    t = (t_ns.astype(np.int64) - base_ns) * 1e-9
    del t_ns
    rpd_cols = [f"actual_TCP_pose_{i}" for i in range(6)]
    q_cols = [f"actual_q_{i}" for i in range(6)]
    note = ""
    frames = {}
    q0 = np.zeros(6)
    T_tool0 = kin.pose(q0, "tool")
    inv0 = np.linalg.inv(T_tool0)
    for name in ["imu", "smr", *kin.optical_names]:
        if kin.model.existFrame(name):
            frames[name] = inv0 @ kin.pose(q0, name)
    frames["tool"] = np.eye(4)
    has_q = all(c in robot.columns for c in q_cols)

    def finite_rows(cols: list[str]) -> np.ndarray:
        return robot.select(pl.all_horizontal([pl.col(c).cast(pl.Float64).is_finite().fill_null(False)
                                               for c in cols])).to_series().to_numpy()

    def rows(cols: list[str], index: np.ndarray | slice) -> np.ndarray:
        part = robot.slice(index.start, index.stop - index.start) if isinstance(index, slice) else robot[index]
        return part.select(cols).to_numpy().astype(float)

    correction = None
    if all(c in robot.columns for c in rpd_cols) and robot.select(
            pl.any_horizontal([pl.col(c).is_null() for c in rpd_cols]).sum()).item() < robot.height:
        ok = finite_rows(rpd_cols)
        source = "rpd"

        def poses(index):     # (p, R) of the valid rows ``index``
            pose = rows(rpd_cols, index)
            p, R = pose[:, :3], Rotation.from_rotvec(pose[:, 3:]).as_matrix()
            if correction is not None:
                d, Rm = correction
                p = p + R @ d
                R = R @ Rm
            return p, R
    elif has_q:
        ok = finite_rows(q_cols)
        source = "fk"

        def poses(index):
            T = kin.poses(rows(q_cols, index), "tool")
            return T[:, :3, 3], T[:, :3, :3]
    else:
        raise AlignmentError("the robot stream has neither actual_TCP_pose_0..5 nor actual_q_0..5",
                             column="actual_q_0")
    valid_rows = None if ok.all() else np.flatnonzero(ok)
    t = t[ok]
    if t.size < 10:
        raise AlignmentError("the robot stream has fewer than 10 valid poses", column="actual_q_0")

    def valid_poses(a: int, b: int):   # the valid rows a..b-1 (indices among the valid ones)
        return poses(slice(a, b) if valid_rows is None else valid_rows[a:b])

    if source == "rpd" and has_q:
        # Does the controller's TCP match the tool's? (labs often leave it at the flange.)
        pick = np.linspace(0, t.size - 1, min(20, t.size)).astype(int)
        at = pick if valid_rows is None else valid_rows[pick]
        p, R = poses(at)
        d, ang, R_mean = fk_tcp_offset(kin, rows(q_cols, at), p, R)
        if np.linalg.norm(d) > 0.01 or ang > np.deg2rad(3.0):
            correction = (d, R_mean)
            note = (f"actual_TCP_pose is not the tool's TCP (it is {1e3 * np.linalg.norm(d):.1f} mm, "
                    f"{np.rad2deg(ang):.1f} deg away); corrected with FK")
    period = median_period(t)
    grid = t[0] + period * np.arange(int(np.floor((t[-1] - t[0]) / period)) + 1)
    # small RTDE drop-outs (a few packets) are bridged for the prediction; long gaps are masked
    cov, _ = coverage(t, grid, max(GAP_FACTOR * period, 0.02))
    pg = np.empty((grid.size, 3))
    Rg = np.empty((grid.size, 3, 3))
    for g0 in range(0, grid.size, POSE_BLOCK):
        g = grid[g0:g0 + POSE_BLOCK]
        # the samples around this piece of the grid (np.interp picks the same pair of samples)
        a = max(int(np.searchsorted(t, g[0], side="right")) - 2, 0)
        b = min(int(np.searchsorted(t, g[-1], side="left")) + 2, t.size)
        p, R = valid_poses(a, b)
        for i in range(3):
            pg[g0:g0 + g.size, i] = np.interp(g, t[a:b], p[:, i])
            for j in range(3):
                Rg[g0:g0 + g.size, i, j] = np.interp(g, t[a:b], R[:, i, j])
    return ReferenceMotion(grid, pg, Rg, cov, base_ns, source, frames, note)


def _speed(v: np.ndarray) -> np.ndarray:
    return np.sqrt((v * v).sum(axis=1))


def _signals_tracker(ref: ReferenceMotion, df: pl.DataFrame, cfg: TimingConfig, t_dev: np.ndarray):
    p_smr = ref.origin("smr")
    v_ref, ok_ref = ref.lowpassed(p_smr, cfg.speed_lowpass_hz, derivative=1)
    y = df.select(["x", "y", "z"]).fill_null(np.nan).to_numpy().astype(float)
    valid = np.all(np.isfinite(y), axis=1)
    v_dev, ok_dev = lowpass(t_dev, y, valid, cfg.speed_lowpass_hz, derivative=1)
    sp_dev = _speed(np.nan_to_num(v_dev))
    return dict(s_ref=p_smr, valid_ref=ok_ref, s_dev=y, valid_dev=valid,
                coarse_ref=_speed(v_ref), coarse_dev=np.where(ok_dev, sp_dev, np.nan),
                nuisance="rigid", signed=True, label="tracker SMR speed/position",
                dev_motion=float(np.max(sp_dev[ok_dev], initial=0.0)))


def _signals_optical(ref: ReferenceMotion, df: pl.DataFrame, cfg: TimingConfig, t_dev: np.ndarray,
                     kin: RobotKinematics):
    """Optical velocity along each sensor's axis vs the RPD velocity of os_k, with the gain model.

    On the paper's runs the estimate is efficient: its spread is within ~15 % of the
    Cramér-Rao bound of this model (docs/timing.md, tests/core/test_timing_optical_bound.py).
    """
    ks = sorted(int(m.group(1)) for c in df.columns if (m := re.match(r"^(?:velocity|distance)_(\d+)$", c)))
    ks = sorted(set(ks))
    if not ks:
        raise AlignmentError("the optical stream has no velocity_k or distance_k columns")
    names = kin.optical_names
    cols_ref, cols_dev, oks, extra = [], [], [], []
    for k in ks:
        if k > len(names):
            raise AlignmentError(f"the optical stream has sensor {k} but tool '{kin.tool.name}' "
                                 f"describes {len(names)} optical sensors", column=f"velocity_{k}")
        p, R = ref.frame(names[k - 1])
        v, ok_r = ref.lowpassed(p, cfg.optical_lowpass_hz, derivative=1)
        # in-plane velocity along the sensor's x (measuring) axis and the gain model's terms,
        # shared with the Cramér-Rao bound (clock_bounds.optical_regressors documents them):
        # the gain falls with the speed across the axis and below the rated speed, and a
        # misaligned axis sees some of the motion across it (on a circle that term and a clock
        # offset look alike, so only the non-circular parts separate them)
        v_a, terms = optical_regressors(v, R[:, :, 0], rated_speed_m_s=cfg.optical_rated_speed_m_s,
                                        crosstalk=cfg.optical_crosstalk, normal=SHEET_NORMAL)
        cols_ref.append(v_a)
        oks.append(ok_r)
        if cfg.optical_gain_model == "motion":
            extra.append(terms)
        if f"distance_{k}" in df.columns:  # differentiate ourselves: central, no half-sample shift
            d = df[f"distance_{k}"].fill_null(np.nan).to_numpy().astype(float)
            vd, okd = lowpass(t_dev, d, np.isfinite(d), cfg.optical_lowpass_hz, derivative=1)
        else:
            d = df[f"velocity_{k}"].fill_null(np.nan).to_numpy().astype(float)
            vd, okd = lowpass(t_dev, d, np.isfinite(d), cfg.optical_lowpass_hz)
        cols_dev.append(np.where(okd, vd, np.nan))
    s_dev = np.column_stack(cols_dev)
    valid = np.all(np.isfinite(s_dev), axis=1)
    return dict(s_ref=np.column_stack(cols_ref), valid_ref=np.logical_and.reduce(oks), s_dev=s_dev,
                regressors_ref=np.stack(extra, axis=1) if extra else None,
                valid_dev=valid, nuisance="gain", signed=False,
                label="optical velocity along " + ", ".join(names[k - 1] for k in ks),
                dev_motion=float(np.max(np.abs(s_dev[valid]), initial=0.0)), sensors=ks)


IMU_ACC = ("acc_x", "acc_y", "acc_z")
IMU_GYR = ("gyr_x", "gyr_y", "gyr_z")
IMU_ORIENTATION = {"quat": ("quat_w", "quat_x", "quat_y", "quat_z"),
                   "mat": tuple(f"mat_{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3)),
                   "euler": ("euler_roll", "euler_pitch", "euler_yaw")}


def _usable(df: pl.DataFrame, cols: tuple[str, ...]) -> bool:
    """All of ``cols`` present, with a row where every one of them is finite (an exported but
    empty group does not count; too few samples are reported as such later)."""
    if not all(c in df.columns for c in cols):
        return False
    ok = pl.all_horizontal([pl.col(c).cast(pl.Float64).is_finite().fill_null(False) for c in cols])
    return bool(df.select(ok.any()).item())


def _signals_imu(ref: ReferenceMotion, df: pl.DataFrame, cfg: TimingConfig, t_dev: np.ndarray):
    """The IMU's signals, from what it has: specific force (acc_x..z); else angular rate
    (gyr_x..z); else the angular speed of its orientation (quat_*, mat_*, euler_*). None when
    it has none of these."""
    if _usable(df, IMU_ACC):
        return _signals_imu_acc(ref, df, cfg, t_dev)
    if _usable(df, IMU_GYR):
        return _signals_imu_gyro(ref, df, cfg, t_dev)
    for kind, cols in IMU_ORIENTATION.items():
        if _usable(df, cols):
            return _signals_imu_orientation(ref, df, cfg, t_dev, kind)
    return None


def _interval_mean(ref: ReferenceMotion, f: np.ndarray, ok: np.ndarray, period: float, mode: str
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Each IMU sample is the mean over one sample interval (strapdown integration): a boxcar
    of ``period`` s on the reference, centred on the stamp or ending at it."""
    if mode == "none" or period <= 0:
        return f, ok
    lo, hi = (-0.5 * period, 0.5 * period) if mode == "centred" else (-period, 0.0)
    t_hi, t_lo = ref.t + hi, ref.t + lo
    out = np.empty_like(f)
    F = np.zeros(f.shape[0])
    for c in range(f.shape[1]):   # the running integral, one axis at a time (memory)
        F[1:] = np.cumsum(0.5 * (f[1:, c] + f[:-1, c])) / ref.fs
        out[:, c] = (np.interp(t_hi, ref.t, F) - np.interp(t_lo, ref.t, F)) / period
    return out, ok & (t_lo >= ref.t[0]) & (t_hi <= ref.t[-1])


def _max_turn(R: np.ndarray, ok: np.ndarray) -> float | None:
    """Largest rotation (rad) of the valid R from the middle valid one; None if none is valid."""
    idx = np.flatnonzero(ok)
    if not idx.size:
        return None
    mid = Rotation.from_matrix(R[idx[idx.size // 2]])
    return max(float(np.max((Rotation.from_matrix(R[idx[a:a + POSE_BLOCK]]).inv() * mid).magnitude()))
               for a in range(0, idx.size, POSE_BLOCK))


def _signals_imu_acc(ref: ReferenceMotion, df: pl.DataFrame, cfg: TimingConfig, t_dev: np.ndarray):
    p, R = ref.frame("imu")
    a, ok_r = ref.lowpassed(p, cfg.imu_lowpass_hz, derivative=2)
    del p
    f_ref = np.einsum("nji,nj->ni", R, a - GRAVITY)  # R^T (a - g): specific force in the imu frame
    del a
    f_ref, ok_r = _interval_mean(ref, f_ref, ok_r, median_period(t_dev), cfg.imu_interval)
    extra = None
    turn = _max_turn(R, ok_r)   # None: no valid reference sample (a robot log shorter than the filter)
    del R
    if turn is not None and turn > cfg.imu_turn_rad:
        # the unit turns: a mounting misalignment mixes gravity between the axes, so every
        # axis is fitted as a linear combination of all three (a full 3x3 map plus bias)
        extra = np.stack([f_ref[:, [1, 2]], f_ref[:, [0, 2]], f_ref[:, [0, 1]]], axis=1)
    y = df.select(list(IMU_ACC)).fill_null(np.nan).to_numpy().astype(float)
    fd, okd = lowpass(t_dev, y, np.all(np.isfinite(y), axis=1), cfg.imu_lowpass_hz)
    s_dev = np.where(okd[:, None], fd, np.nan)
    valid = okd.copy()
    var = float(np.max(np.abs(s_dev[valid] - np.median(s_dev[valid], axis=0)), initial=0.0)) if valid.any() else 0.0
    return dict(s_ref=f_ref, valid_ref=ok_r, s_dev=s_dev, valid_dev=valid, nuisance="gain", signed=False,
                regressors_ref=extra,
                label="imu specific force", dev_motion=var)


def _tool_body_rate(ref: ReferenceMotion, cutoff_hz: float | None) -> np.ndarray:
    """Angular velocity (M, 3) rad/s of the tool in its own frame, vee(R^T dR/dt), with dR/dt
    by central differences (``cutoff_hz`` None) or low-passed as ``ReferenceMotion.lowpassed``."""
    R = ref.R_tool
    W = np.zeros((R.shape[0], 3))
    # vee of the skew part of R^T dR/dt: w_x = (W_zy - W_yz) / 2, w_y = (W_xz - W_zx) / 2, ...
    pairs = {0: (2, 1), 1: (0, 2), 2: (1, 0)}
    for i in range(3):
        for j in range(3):
            if cutoff_hz is None:
                dRij = np.gradient(R[:, i, j], ref.t)
            else:
                dRij, _ = ref.lowpassed(R[:, i, j], cutoff_hz, derivative=1)
            for c, (k, l) in pairs.items():   # (R^T dR)_kl = sum_i R_ik dR_il
                if j == l:
                    W[:, c] += 0.5 * R[:, i, k] * dRij
                elif j == k:
                    W[:, c] -= 0.5 * R[:, i, l] * dRij
    return W


def _rate_threshold(cfg: TimingConfig, what: str) -> dict[str, Any]:
    return dict(dev_threshold=(cfg.min_rate_rad_s, 1.0, "rad/s", what), motion="rotation")


def _signals_imu_gyro(ref: ReferenceMotion, df: pl.DataFrame, cfg: TimingConfig, t_dev: np.ndarray):
    """Angular rate in the imu frame (gyr_x..z) vs the robot's: R_imu^T w (rad/s). Fitted with a
    rotation and an offset (a mounting misalignment and the gyro bias), like the tracker."""
    R_m = ref.frames["imu"][:3, :3]
    w_ref = _tool_body_rate(ref, cfg.imu_lowpass_hz) @ R_m      # R_m^T w_tool, row by row
    ok_r = ref.filtered_valid(cfg.imu_lowpass_hz)
    w_ref, ok_r = _interval_mean(ref, w_ref, ok_r, median_period(t_dev), cfg.imu_interval)
    rate_ref, ok_rate = _tool_rate_magnitude(ref, cfg)
    y = df.select(list(IMU_GYR)).fill_null(np.nan).to_numpy().astype(float)
    fd, okd = lowpass(t_dev, y, np.all(np.isfinite(y), axis=1), cfg.imu_lowpass_hz)
    s_dev = np.where(okd[:, None], fd, np.nan)
    dev = s_dev[okd]
    var = float(np.max(_speed(dev - np.median(dev, axis=0)), initial=0.0)) if okd.any() else 0.0
    return dict(s_ref=w_ref, valid_ref=ok_r, s_dev=s_dev, valid_dev=okd,
                coarse_ref=_speed(w_ref), coarse_dev=np.where(okd, _speed(np.nan_to_num(s_dev)), np.nan),
                nuisance="rigid", signed=True, label="imu angular rate (gyr_x..z)", dev_motion=var,
                ref_rate=(rate_ref, ok_rate), residual_unit="rad_s",
                **_rate_threshold(cfg, "angular rate varies by"))


def _tool_rate_magnitude(ref: ReferenceMotion, cfg: TimingConfig) -> tuple[np.ndarray, np.ndarray]:
    """Angular speed (rad/s) of the tool (of every frame on it), low-passed, and where valid."""
    return ref.lowpassed(_speed(_tool_body_rate(ref, None)), cfg.imu_lowpass_hz)


def _orientations(df: pl.DataFrame, kind: str) -> tuple[Rotation, np.ndarray]:
    """The IMU's orientations (a Rotation per valid row) and which rows are valid."""
    x = df.select(list(IMU_ORIENTATION[kind])).fill_null(np.nan).to_numpy().astype(float)
    ok = np.all(np.isfinite(x), axis=1)
    if kind == "quat":
        x = x[:, [1, 2, 3, 0]]                     # scalar first (Xsens) -> scipy's scalar last
        ok &= np.linalg.norm(np.nan_to_num(x), axis=1) > 0.5
        return Rotation.from_quat(x[ok]), ok
    if kind == "mat":                              # mat_ij: row i, column j
        M = x.reshape(-1, 3, 3)
        ok &= np.abs(np.linalg.det(np.nan_to_num(M))) > 0.5
        return Rotation.from_matrix(M[ok]), ok
    # Xsens Euler angles: roll about x, pitch about y, yaw about z; R = Rz(yaw) Ry(pitch) Rx(roll)
    return Rotation.from_euler("ZYX", x[ok][:, ::-1]), ok


def _orientation_rate(t: np.ndarray, rot: Rotation, ok: np.ndarray) -> np.ndarray:
    """Angular speed (rad/s) at each valid sample from its two neighbours' orientations
    (central: no half-sample shift); NaN at the ends of gap-free runs and where invalid.
    The rotation between the neighbours has the same angle whether the orientations map the
    sensor to the world or the world to the sensor, so no convention has to be assumed."""
    rate = np.full(t.size, np.nan)
    idx, tv, _, segs = _segments(t, ok)
    pos = np.cumsum(ok) - 1                         # row -> index in ``rot``
    for a, b in segs:
        if b - a < 3:
            continue
        r = rot[pos[idx[a:b]]]
        rate[idx[a + 1:b - 1]] = (r[:-2].inv() * r[2:]).magnitude() / (tv[a + 2:b] - tv[a:b - 2])
    return rate


def _signals_imu_orientation(ref: ReferenceMotion, df: pl.DataFrame, cfg: TimingConfig, t_dev: np.ndarray,
                             kind: str):
    """Angular speed from the IMU's orientation vs the robot tool's angular speed (rad/s; a
    norm, so independent of how the IMU is mounted and of its world frame), gain and bias."""
    rate_ref, ok_r = _tool_rate_magnitude(ref, cfg)
    rot, ok = _orientations(df, kind)
    rate = _orientation_rate(t_dev, rot, ok)
    fd, okd = lowpass(t_dev, rate, np.isfinite(rate), cfg.imu_lowpass_hz)
    s_dev = np.where(okd, fd, np.nan)
    var = float(np.max(s_dev[okd]) - np.median(s_dev[okd])) if okd.any() else 0.0
    return dict(s_ref=rate_ref, valid_ref=ok_r, s_dev=s_dev, valid_dev=okd, nuisance="gain", signed=True,
                label=f"imu angular speed from orientation ({kind}_*)",
                dev_motion=var, ref_rate=(rate_ref, ok_r), **_rate_threshold(cfg, "angular speed varies by"))


# --- composition over the streams/ tables ------------------------------------------------------
# |value| a manual [timing] key may take: device times plus an offset of 4e9 s (127 years, so
# a Unix-time device clock against a controller clock fits) stay inside int64 nanoseconds
MANUAL_BOUNDS = {"offset_s": 4e9, "drift_ppm": 1e5, "epoch_device_s": 4e9}
_MANUAL_KEY = re.compile(r"^([a-z][a-z0-9]*)_(offset_s|drift_ppm|epoch_device_s)$")


def parse_manual(manual: Mapping[str, Any] | None, streams: list[str], base: TimingConfig | None = None
                 ) -> tuple[TimingConfig, dict[str, dict]]:
    """Split run.toml's [timing] into a TimingConfig (merged over ``base``) and per-stream overrides.

    Per-stream keys are ``<stream>_offset_s``, ``<stream>_drift_ppm``, ``<stream>_epoch_device_s``
    (seconds, ppm, device seconds); any other key must be a TimingConfig field. A bad key or
    value raises ConfigError naming ``timing.<key>``.
    """
    cfg_values: dict[str, Any] = {}
    per: dict[str, dict] = {}
    cfg_names = [f.name for f in dataclasses.fields(TimingConfig)]
    for key, value in (manual or {}).items():
        m = _MANUAL_KEY.match(key)
        if m and m.group(1) != REFERENCE and key not in cfg_names:
            stream, what = m.groups()
            if stream not in (*DEVICE_STREAMS, *streams):
                hint = nearest(stream, [*DEVICE_STREAMS, *streams])
                tip = f" Did you mean '{hint}_{what}'?" if hint else ""
                raise ConfigError(f"no stream '{stream}' to override; streams: "
                                  f"{', '.join(s for s in streams if s != REFERENCE)}.{tip}", key=f"timing.{key}")
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ConfigError(f"expected a number, got {value!r}", key=f"timing.{key}")
            bound = MANUAL_BOUNDS[what]
            if not abs(value) <= bound:
                unit = "ppm" if what == "drift_ppm" else "s"
                raise ConfigError(f"{value!r} {unit} is beyond +/-{bound:g} {unit}, more than any clock "
                                  "can be off (is it in another unit?)", key=f"timing.{key}")
            per.setdefault(stream, {})[what] = float(value)
        elif key in cfg_names:
            cfg_values[key] = value
        else:
            valid = [*cfg_names, *(f"{s}_offset_s" for s in streams if s != REFERENCE),
                     *(f"{s}_drift_ppm" for s in streams if s != REFERENCE)]
            hint = nearest(key, valid)
            tip = f" Did you mean '{hint}'?" if hint else ""
            raise ConfigError(f"unknown key; valid keys are <stream>_offset_s, <stream>_drift_ppm, "
                              f"<stream>_epoch_device_s and {', '.join(cfg_names)}.{tip}", key=f"timing.{key}")
    merged = {**(dataclasses.asdict(base) if base is not None else {}), **cfg_values}
    return build_config(TimingConfig, merged, source="[timing]"), per


def _device_times(df: pl.DataFrame, base_ns: int, stream: str) -> np.ndarray:
    if "t_ns" not in df.columns:
        raise AlignmentError(f"the {stream} stream has no t_ns column", column="t_ns")
    t = df["t_ns"].to_numpy().astype(np.int64)
    if t.size and np.any(np.diff(t) < 0):
        raise AlignmentError(f"the {stream} stream's t_ns is not sorted", column="t_ns")
    return (t - base_ns) * 1e-9


def _overlap_possible(ref: ReferenceMotion, t_dev: np.ndarray, max_offset: float, min_overlap: float) -> bool:
    # best overlap over offsets in [-max, max] is at the offset that centres the shorter span
    r0, r1, d0, d1 = ref.t[0], ref.t[-1], t_dev.min(), t_dev.max()
    best = -math.inf
    for o in (-max_offset, max_offset, float(np.clip(0.5 * (r0 + r1 - d0 - d1), -max_offset, max_offset)),
              float(np.clip(r0 - d0, -max_offset, max_offset)), float(np.clip(r1 - d1, -max_offset, max_offset))):
        best = max(best, min(r1, d1 + o) - max(r0, d0 + o))
    return best >= min_overlap


def estimate_stream(stream: str, df: pl.DataFrame, ref: ReferenceMotion, kin: RobotKinematics,
                    cfg: TimingConfig, *, drift_ppm: float | None = None,
                    epoch_device_s: float | None = None) -> ClockEstimate:
    """The clock of one device stream (imu, optical, tracker) against the reference motion."""
    t_dev = _device_times(df, ref.base_ns, stream)
    base_s = ref.base_ns * 1e-9
    epoch_rel = None if epoch_device_s is None else epoch_device_s - base_s
    if epoch_rel is None:
        epoch_rel = float(0.5 * (t_dev.min() + t_dev.max())) if t_dev.size else 0.0
    abs_epoch = base_s + epoch_rel

    def fail(reason: str, method: str, **details) -> ClockEstimate:
        return ClockEstimate(None, None, abs_epoch, method, 0.0, None, 0, reason=reason, details=details)

    if stream == "tracker":
        sig = _signals_tracker(ref, df, cfg, t_dev)
    elif stream == "optical":
        sig = _signals_optical(ref, df, cfg, t_dev, kin)
    elif stream == "imu":
        sig = _signals_imu(ref, df, cfg, t_dev)
    else:
        raise AlignmentError(f"no method to align stream '{stream}'; streams that can be aligned: "
                             f"{', '.join(DEVICE_STREAMS)}")
    if sig is None:
        return fail(f"the {stream} stream has no acceleration (acc_x..z), angular rate (gyr_x..z) or "
                    "orientation (quat_*, mat_*, euler_*) to compare with the robot's motion", "none")
    label = sig["label"]
    if t_dev.size < 10:
        return fail(f"the {stream} stream has {t_dev.size} samples", f"xcorr {label}")
    rotation = sig.get("motion") == "rotation"
    if rotation:   # an IMU without acceleration: the robot must turn it
        speed, ok_tool = sig["ref_rate"]

        def still(during: str, vmax: float) -> str:
            return (f"no rotation: the robot never turns the {stream} faster than {cfg.min_rate_rad_s:g} rad/s "
                    f"during {during} (max {vmax:.3g} rad/s); without acceleration the {stream} is aligned "
                    "from its rotation")
        min_motion = cfg.min_rate_rad_s
    else:
        speed, ok_tool = ref.tool_speed()

        def still(during: str, vmax: float) -> str:
            return (f"no motion: RPD speed never exceeds {1e3 * cfg.min_speed_m_s:g} mm/s during {during} "
                    f"(max {1e3 * vmax:.2f} mm/s)")
        min_motion = cfg.min_speed_m_s
    vmax = float(np.max(speed[ok_tool], initial=0.0))
    if vmax < min_motion:
        return fail(still("the robot recording", vmax), f"xcorr {label}")
    threshold, scale, unit, what = sig.get("dev_threshold") or (
        (cfg.min_acc_m_s2, 1.0, "m/s^2", "specific force varies by") if stream == "imu" else
        (cfg.min_speed_m_s, 1e3, "mm/s", "speed reaches"))
    if sig["dev_motion"] < threshold:
        return fail(f"no motion seen by the {stream}: its {what} at most {scale * sig['dev_motion']:.3g} {unit} "
                    f"(threshold {scale * threshold:g} {unit})", f"xcorr {label}")
    max_off = cfg.max_offset_s
    details: dict[str, Any] = {"search_range_s": max_off}
    if not _overlap_possible(ref, t_dev, max_off, cfg.min_overlap_s):
        max_off = None
        details["search_range_s"] = None
        details["note"] = (f"the {stream} clock is more than {cfg.max_offset_s:g} s from the robot's: "
                           "searched every offset with enough overlap")
    # the arrays are handed over in a dict the fit empties, so that it can free them (memory)
    arrays = {k: sig.pop(k, None) for k in ("s_ref", "s_dev", "coarse_ref", "coarse_dev", "regressors_ref")}
    est = _estimate_clock(ref.t, t_dev, arrays, max_offset_s=max_off,
                          valid_ref=sig["valid_ref"], valid_dev=sig["valid_dev"],
                          nuisance=sig["nuisance"], signed=sig["signed"],
                          drift_ppm=drift_ppm if drift_ppm is not None else (None if cfg.estimate_drift else 0.0),
                          max_drift_ppm=cfg.max_drift_ppm, drift_prior_ppm=cfg.drift_prior_ppm,
                          coarse_rate_hz=cfg.coarse_rate_hz,
                          min_overlap_s=cfg.min_overlap_s, min_correlation=cfg.min_correlation,
                          epoch_device_s=epoch_rel, label=label)
    est.details = {**details, **est.details, "reference_source": ref.source}
    if "rms_m" in est.details and sig.get("residual_unit"):   # a rigid fit of something else than positions
        est.details[f"rms_{sig['residual_unit']}"] = est.details.pop("rms_m")
    if ref.note:
        est.details["reference_note"] = ref.note
    if stream == "optical" and "gain" in est.details:
        est.details["sign"] = {f"velocity_{k}": (1 if g >= 0 else -1)
                               for k, g in zip(sig["sensors"], est.details["gain"])}
    est.epoch_device_s = abs_epoch
    if est.ok:
        # the robot must move while the device records, else the number is meaningless
        lo = t_dev.min() + est.offset_s
        hi = t_dev.max() + est.offset_s
        inside = ok_tool & (ref.t >= lo) & (ref.t <= hi)
        vin = float(np.max(speed[inside], initial=0.0))
        if vin < min_motion:
            return fail(still(f"the overlap with the {stream} recording", vin), est.method, **est.details)
    return est


def align_streams(streams: dict[str, pl.DataFrame], kin: RobotKinematics, *, manual: dict | None = None,
                  config: TimingConfig | None = None, accept: tuple[str, ...] = ()
                  ) -> tuple[dict[str, pl.DataFrame], dict]:
    """As ``_align_streams``, with BLAS held to one thread: a multi-threaded BLAS sums the fit's
    normal equations in an order that depends on the thread count, and the same input must give
    the same bytes on every machine and under every ``--jobs``."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        return _align_streams(streams, kin, manual=manual, config=config, accept=accept)


def _align_streams(streams: dict[str, pl.DataFrame], kin: RobotKinematics, *, manual: dict | None = None,
                   config: TimingConfig | None = None, accept: tuple[str, ...] = ()
                   ) -> tuple[dict[str, pl.DataFrame], dict]:
    """Streams on device clocks (the streams/ tables of docs/architecture.md: robot, imu, optical, tracker —
    any subset, robot required) -> the same tables with t_ns mapped to the robot (reference) clock and the
    original kept as t_device_ns, and the timing.json dict (shape in docs/architecture.md).
    `manual` is run.toml's [timing] table: e.g. {"imu_offset_s": 1.234, "imu_drift_ppm": 0.0} overrides the estimate for imu.

    [timing] may also set TimingConfig fields (e.g. ``max_offset_s``); ``config`` is the base
    they are merged over. A stream whose clock cannot be estimated has ``offset_s`` null and a
    ``reason`` in timing.json and is left out of the returned tables (its times are unknown);
    so is one whose estimate is below ``min_confidence``, unless the stream is in ``accept``
    (``ingest --accept-low-confidence``) or [timing] ``accept_low_confidence``.
    """
    if REFERENCE not in streams:
        raise AlignmentError(f"the '{REFERENCE}' stream is required: its clock is the reference")
    names = list(streams)
    cfg, per = parse_manual(manual, names, config)
    robot = streams[REFERENCE]
    if robot.height == 0:
        raise AlignmentError("the robot stream is empty", column="t_ns")
    base_ns = int(robot["t_ns"].min())
    ref = reference_motion(robot, kin, base_ns)
    t_robot = robot["t_ns"].to_numpy()
    timing: dict[str, Any] = {"reference": REFERENCE, "streams": {
        REFERENCE: {"offset_s": 0.0, "drift_ppm": 0.0,
                    "epoch_device_s": float(0.5 * (int(t_robot.min()) + int(t_robot.max())) * 1e-9),
                    "method": "reference", "confidence": 1.0, "residual_s": 0.0, "manual": False,
                    "n_samples": int(robot.height), "source": ref.source}}}
    if ref.note:
        timing["streams"][REFERENCE]["note"] = ref.note
    unused = sorted(s for s in per if s not in streams)
    if unused:
        timing["unused_manual"] = unused
    aligned: dict[str, pl.DataFrame] = {REFERENCE: _with_times(robot, robot["t_ns"].to_numpy())}
    for name in names:
        if name == REFERENCE:
            continue
        df = streams[name]
        over = per.get(name, {})
        if "offset_s" in over:
            t_dev = df["t_ns"].to_numpy().astype(np.int64) * 1e-9 if df.height else np.zeros(0)
            epoch = over.get("epoch_device_s", float(0.5 * (t_dev.min() + t_dev.max())) if t_dev.size else 0.0)
            est = ClockEstimate(over["offset_s"], over.get("drift_ppm", 0.0), epoch, "manual", 1.0, None,
                                int(df.height), manual=True)
            auto = estimate_stream(name, df, ref, kin, cfg) if name in DEVICE_STREAMS else None
            if auto is not None:
                est.details["automatic"] = ({"offset_s": auto.offset_s, "drift_ppm": auto.drift_ppm,
                                             "epoch_device_s": auto.epoch_device_s, "confidence": auto.confidence}
                                            if auto.ok else {"offset_s": None, "reason": auto.reason})
        else:
            est = estimate_stream(name, df, ref, kin, cfg, drift_ppm=over.get("drift_ppm"),
                                  epoch_device_s=over.get("epoch_device_s"))
            if "drift_ppm" in over:
                est.manual = True
                est.method += " (manual drift)"
            est = _gate_confidence(name, est, cfg, accept)
        timing["streams"][name] = est.as_json()
        if est.ok:
            t_ref_ns = map_times_ns(df["t_ns"].to_numpy(), est.offset_s, est.drift_ppm or 0.0, est.epoch_device_s)
            aligned[name] = _with_times(df, t_ref_ns)
        del est
        release_free_memory()   # the fit's arrays, before the next stream's (docs/timing.md, "Memory")
    return aligned, timing


def _gate_confidence(name: str, est: ClockEstimate, cfg: TimingConfig, accept: tuple[str, ...]) -> ClockEstimate:
    """``est`` when its match reaches ``cfg.min_match`` and its confidence ``cfg.min_confidence``,
    or the user accepts it for ``name`` (``accept``, ``cfg.accept_low_confidence``: marked
    ``low_confidence_accepted``); else a refusal: offset null, a ``reason``, and the estimate
    kept under ``refused``."""
    if not est.ok:
        return est
    d = est.details
    match = match_confidence(d.get("correlation", 0.0), d.get("coarse_peak", 0.0), d.get("second_peak", 1.0))
    if match >= cfg.min_match and est.confidence >= cfg.min_confidence:
        return est
    if name in accept or name in cfg.accept_low_confidence:
        est.details["low_confidence_accepted"] = True
        return est
    refused = {"offset_s": est.offset_s, "drift_ppm": est.drift_ppm, "confidence": est.confidence, "match": match}
    why = (f"match {match:.3f} (correlation x peak margin: the offset may be the wrong one) is below min_match "
           f"{cfg.min_match:g}" if match < cfg.min_match else
           f"confidence {est.confidence:.3f} (an uncertainty of {1e3 * UNCERTAINTY_TARGET_S * match / max(est.confidence, 1e-12):.3g} "
           f"ms) is below min_confidence {cfg.min_confidence:g}")
    reason = f"low confidence: the best offset, {est.offset_s:+.6f} s, is not applied: its {why}"
    return ClockEstimate(None, None, est.epoch_device_s, est.method, est.confidence, est.residual_s, est.n_samples,
                         reason=reason, details={**est.details, "refused": refused})


def _with_times(df: pl.DataFrame, t_ref_ns: np.ndarray) -> pl.DataFrame:
    out = df.with_columns(pl.col("t_ns").alias("t_device_ns"),
                          pl.Series("t_ns", np.asarray(t_ref_ns, dtype=np.int64), dtype=pl.Int64))
    rest = [c for c in out.columns if c not in ("t_ns", "t_device_ns")]
    out = out.select(["t_ns", "t_device_ns", *rest])
    t = np.asarray(t_ref_ns)
    # sorting copies every column: only when needed (ties keep polars' order, as before)
    return out if bool(np.all(t[1:] > t[:-1])) else out.sort("t_ns")
