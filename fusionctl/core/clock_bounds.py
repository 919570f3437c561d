"""Cramér-Rao lower bounds on a device clock found by matching a signal (docs/timing.md).

Model of channel c (e.g. optical sensor c) at device sample i, with device time t_i and
reference time u_i = t_i + offset + drift * 1e-6 * (t_i - epoch) (docs/architecture.md)::

    y_ic = sum_k b_ck r_ck(u_i) + a_c + e_ic,        e_ic ~ N(0, sigma_c^2), white,

where the regressors r_ck are known functions of the motion and the coefficients b, a are
unknown (a sensor's gain, bias, motion-dependent gain terms). The noise-free signal is
s_c = sum_k b_ck r_ck. With b and a profiled out, the Fisher information of (offset s,
drift ppm) is

    I = sum_c D_c^T (1 - P_c) D_c / sigma_c^2,    D_c = [s_c'(u_i), s_c'(u_i) (t_i - epoch) 1e-6],

P_c the projector onto the span of channel c's regressors and a constant. Its inverse bounds
the covariance of every unbiased estimate. A Gaussian prior on the drift adds 1/sigma_p^2 to
the drift's information (a Bayesian bound; timing.py uses the same prior). No I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.special import erf, erfinv

SHEET_NORMAL = np.array([0.0, 0.0, 1.0])  # the sheet under the optical sensors: the base xy-plane


@dataclass(frozen=True)
class ClockBound:
    """1-sigma lower bounds (s, ppm) for a clock estimated from ``n_samples`` samples.

    ``offset_sigma_s``: the offset when the drift is known. ``offset_drift_sigma_s``,
    ``drift_sigma_ppm``: offset (at the epoch) and drift estimated together, with the drift
    prior if one was given. ``mapping_sigma_s``: the largest sigma of the mapped time over the
    samples (the quantity timing.json's ``mapping_sigma_s`` estimates). ``information``: the
    profiled 2x2 Fisher information of (offset s, drift ppm), without the prior.
    """

    offset_sigma_s: float
    offset_drift_sigma_s: float
    drift_sigma_ppm: float
    mapping_sigma_s: float
    n_samples: int
    information: tuple[tuple[float, float], tuple[float, float]]

    def as_dict(self) -> dict[str, object]:
        return {"offset_sigma_s": self.offset_sigma_s, "offset_drift_sigma_s": self.offset_drift_sigma_s,
                "drift_sigma_ppm": self.drift_sigma_ppm, "mapping_sigma_s": self.mapping_sigma_s,
                "n_samples": self.n_samples, "information": [list(r) for r in self.information]}


def clock_bound(t_dev_s: np.ndarray, slope: np.ndarray, regressors: np.ndarray | None = None, *,
                sigma: float | np.ndarray, epoch_device_s: float | None = None,
                drift_prior_ppm: float | None = None) -> ClockBound:
    """The Cramér-Rao bound of the module docstring.

    ``t_dev_s`` (N) device times of the samples (s); ``slope`` (N x C) the noise-free signal's
    time derivative s_c'(u_i) at each sample (signal units per second); ``regressors``
    (N x C x K) the nuisance regressors r_ck(u_i) (a constant per channel is always added);
    ``sigma`` the white noise std per sample, one value or one per channel; ``epoch_device_s``
    the drift's epoch (default: the middle of the samples); ``drift_prior_ppm`` the 1-sigma of
    a zero-mean Gaussian prior on the drift (None: no prior).
    """
    t = np.asarray(t_dev_s, dtype=float)
    g = np.asarray(slope, dtype=float).reshape(t.size, -1)
    channels = g.shape[1]
    R = None if regressors is None else np.asarray(regressors, dtype=float).reshape(t.size, channels, -1)
    sig = np.broadcast_to(np.asarray(sigma, dtype=float), (channels,))
    if np.any(~np.isfinite(sig)) or np.any(sig <= 0):
        raise ValueError(f"sigma must be positive, got {sigma!r}")
    epoch = float(0.5 * (t.min() + t.max())) if epoch_device_s is None else float(epoch_device_s)
    dt = t - epoch
    info = np.zeros((2, 2))
    for c in range(channels):
        D = np.column_stack([g[:, c], g[:, c] * dt * 1e-6])
        X = np.ones((t.size, 1)) if R is None else np.column_stack([R[:, c, :], np.ones(t.size)])
        scale = np.sqrt((X * X).mean(axis=0))
        scale[scale == 0] = 1.0
        coef, *_ = np.linalg.lstsq(X / scale, D, rcond=1e-10)
        Dp = D - (X / scale) @ coef
        info += Dp.T @ Dp / sig[c] ** 2
    inf = math.inf
    off = 1.0 / math.sqrt(info[0, 0]) if info[0, 0] > 0 else inf
    full = info.copy()
    if drift_prior_ppm:
        full[1, 1] += 1.0 / drift_prior_ppm ** 2
    det = full[0, 0] * full[1, 1] - full[0, 1] ** 2
    if info[0, 0] <= 0 or det <= 1e-12 * max(full[0, 0] * full[1, 1], 1e-300):
        return ClockBound(off, inf, inf, inf, int(t.size), _pair(info))
    cov = np.linalg.inv(full)
    var_t = cov[0, 0] + 2e-6 * dt * cov[0, 1] + 1e-12 * dt * dt * cov[1, 1]
    return ClockBound(off, math.sqrt(cov[0, 0]), math.sqrt(cov[1, 1]),
                      math.sqrt(max(float(var_t.max(initial=0.0)), 0.0)), int(t.size), _pair(info))


def _pair(a: np.ndarray) -> tuple[tuple[float, float], tuple[float, float]]:
    return ((float(a[0, 0]), float(a[0, 1])), (float(a[1, 0]), float(a[1, 1])))


def optical_regressors(v: np.ndarray, axis: np.ndarray, *, rated_speed_m_s: float = 0.2,
                       crosstalk: bool = True, normal: np.ndarray = SHEET_NORMAL
                       ) -> tuple[np.ndarray, np.ndarray]:
    """What a 1D speckle speed sensor over a plane sheet sees: (v_a (M,), terms (M x K)).

    ``v`` (M x 3) the sensor's velocity, ``axis`` (M x 3) its unit measuring axis, both in
    base (m/s). Motion along the sheet's ``normal`` does not move the speckle, so v is taken
    in the plane first; v_a is the in-plane velocity along the axis. ``terms`` are the gain
    model's further regressors (optical_gain_model "motion" of TimingConfig): v_a * v_t
    (the gain falls with the in-plane speed v_t across the axis: bursts lost, the paper
    section 4), v_a * max(0, 1 - |v_a| / rated speed) (under-reading below the rated speed,
    SICK Speetec 1D: 0.2-10 m/s) and, with ``crosstalk``, v_c, the in-plane velocity across
    the axis (a misaligned axis sees some of it).
    """
    v = v - np.outer(v @ normal, normal)
    v_a = (v * axis).sum(axis=1)
    across = np.cross(normal, axis)
    across /= np.maximum(np.linalg.norm(across, axis=1, keepdims=True), 1e-12)
    v_c = (v * across).sum(axis=1)
    slow = np.clip(1.0 - np.abs(v_a) / rated_speed_m_s, 0.0, None)
    speed = np.sqrt((v * v).sum(axis=1))
    v_t = np.sqrt(np.clip(speed ** 2 - v_a ** 2, 0.0, None))
    terms = [v_a * v_t, v_a * slow]
    if crosstalk:
        terms.append(v_c)
    return v_a, np.column_stack(terms)


def optical_clock_bound(t_ref_s: np.ndarray, velocity: np.ndarray, axis: np.ndarray,
                        t_sample_ref_s: np.ndarray, t_dev_s: np.ndarray, *, sigma_m_s: float,
                        coefficients: np.ndarray | None = None, rated_speed_m_s: float = 0.2,
                        crosstalk: bool = True, epoch_device_s: float | None = None,
                        drift_prior_ppm: float | None = None) -> ClockBound:
    """The bound for optical speed sensors from their motion (``clock_bound`` with the optical model).

    ``velocity``, ``axis`` (C x M x 3): each sensor's velocity and measuring axis in base on
    the uniform reference grid ``t_ref_s`` (M, s); ``t_sample_ref_s`` / ``t_dev_s`` (N): the
    samples' times on the reference and the device clock. ``coefficients`` (C x 4, or fewer
    columns, the rest 0): each sensor's noise-free signal as the combination of v_a, v_a v_t,
    v_a slow and v_c of ``optical_regressors`` (default: an ideal sensor, v_a alone).
    ``sigma_m_s``: the white velocity noise per sample (a distance sensor's: std of the
    increment / interval). The nuisance is the estimator's: per sensor a gain, a bias, the
    two motion terms and, with ``crosstalk``, the term across the axis.
    """
    velocity = np.asarray(velocity, dtype=float)
    axis = np.asarray(axis, dtype=float)
    u = np.asarray(t_sample_ref_s, dtype=float)
    coef = None if coefficients is None else np.atleast_2d(np.asarray(coefficients, dtype=float))
    if coef is not None and (coef.shape[0] != velocity.shape[0] or coef.shape[1] > 4):
        raise ValueError(f"coefficients must be {velocity.shape[0]} x (at most 4), got {coef.shape}")
    slopes, regs = [], []
    for c in range(velocity.shape[0]):
        v_a, terms = optical_regressors(velocity[c], axis[c], rated_speed_m_s=rated_speed_m_s, crosstalk=True)
        X = np.column_stack([v_a, terms])
        b = np.zeros(4)
        b[0] = 1.0
        if coef is not None:
            b[:coef.shape[1]] = coef[c]
        slopes.append(CubicSpline(t_ref_s, X @ b)(u, 1))
        keep = X if crosstalk else X[:, :3]
        regs.append(np.column_stack([np.interp(u, t_ref_s, keep[:, k]) for k in range(keep.shape[1])]))
    return clock_bound(t_dev_s, np.column_stack(slopes), np.stack(regs, axis=1), sigma=sigma_m_s,
                       epoch_device_s=epoch_device_s, drift_prior_ppm=drift_prior_ppm)


def probability_all_within(target_s: float, sigmas_s: np.ndarray | list[float]) -> float:
    """Probability that independent zero-mean Gaussian errors of these sigmas all stay within +/-target."""
    s = np.asarray(sigmas_s, dtype=float)
    return float(np.prod(erf(target_s / (math.sqrt(2.0) * s))))


def sigma_needed(target_s: float, n_runs: int, probability: float = 0.5) -> float:
    """The error sigma at which ``n_runs`` Gaussian errors all stay within +/-target with ``probability``."""
    return float(target_s / (math.sqrt(2.0) * erfinv(probability ** (1.0 / n_runs))))
