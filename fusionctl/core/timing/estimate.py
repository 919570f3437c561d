"""A device's clock against the reference: coarse search, then the offset/drift fit.

``estimate_clock`` works on plain arrays in two steps: a coarse search over every offset
in +/-``max_offset_s`` by masked normalised cross-correlation on a uniform grid
(``coarse_rate_hz``; partial overlaps and gaps handled by the masks), then a continuous
least-squares refinement of offset *and* drift (with a weak prior on the drift) in which
the prediction is interpolated at the mapped device times and the device's own errors are
projected out (fusionctl.core.timing.refine). ``estimate_device`` adds the checks of one
device stream (motion, overlap) around it, given its ``DeviceSignals``. Times in s
relative to a shared base, offsets in s, drifts in ppm; docs/timing.md explains the choices.
"""

from __future__ import annotations

import math
from typing import Any, Literal

import numpy as np

from fusionctl.core.memory import release_free_memory
from fusionctl.core.timing.clock import (
    UNCERTAINTY_TARGET_S, ClockEstimate, TimingConfig, match_confidence,
)
from fusionctl.core.timing.conditioning import to_grid
from fusionctl.core.timing.reference import ReferenceMotion
from fusionctl.core.timing.refine import (
    ClockProblem, data_covariance, prior_weight, refine, regressor_basis, uncertainty, window_check,
)
from fusionctl.core.timing.signals import DeviceSignals
from fusionctl.core.timing.xcorr import masked_xcorr, parabolic_peak, peaks_score, second_peak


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
    f, mf = to_grid(t_ref, c_ref, cv_ref, gr)
    g, mg = to_grid(t_dev, c_dev, cv_dev, gd)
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
    score = peaks_score(r, weights, signed)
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
    basis, cols = regressor_basis(t_ref, s_ref, valid_ref, extra)
    # the basis holds what the refinement needs: free the rest first (one-hour log: ~100 MB an array)
    del extra, regressors_ref, s_ref, coarse_ref, c_ref, c_dev, f, g, mf, mg, lags, r, n
    del offsets, score, s_ok, mapped, near, bad_ref
    prob = ClockProblem(t_ref, basis, cols, t_dev, s_dev, sel, epoch_device_s, nuisance)
    del basis
    fit_drift = drift_ppm is None
    x = refine(prob, coarse, drift0, fit_drift=False, max_drift_ppm=max_drift_ppm)
    weight = 0.0
    if fit_drift:
        # the drift prior weighs as much against the residuals as the data's own uncertainty
        # of the drift says (from the free fit: an unfitted drift would inflate it)
        free = refine(prob, x[0], x[1], fit_drift=True, max_drift_ppm=max_drift_ppm)
        if drift_prior_ppm:
            try:
                weight = prior_weight(*data_covariance(prob, free, None, True), drift_prior_ppm)
            except np.linalg.LinAlgError:
                weight = 0.0
            x = refine(prob, x[0], x[1], fit_drift=True, max_drift_ppm=max_drift_ppm, prior_weight=weight)
        else:
            x = free
    # one pass of outlier rejection (glitches, samples the prediction cannot explain)
    res = prob.residual(x[0], x[1])
    rn = np.sqrt((res * res).sum(axis=1))
    mad = np.median(np.abs(rn - np.median(rn))) * 1.4826
    inl = rn <= np.median(rn) + 6.0 * max(mad, 1e-15)
    if np.count_nonzero(~inl) and np.count_nonzero(inl) > 10:
        x = refine(prob, x[0], x[1], fit_drift=fit_drift, max_drift_ppm=max_drift_ppm, mask=inl,
                    prior_weight=weight)
    params, res = prob.fit(x[0], x[1], inl)
    y = prob.y[inl]
    sst = float(((y - y.mean(axis=0)) ** 2).sum())
    corr = math.sqrt(max(0.0, 1.0 - float((res * res).sum()) / sst)) if sst > 0 else 0.0
    details.update({"correlation": corr, "n_outliers": int(np.count_nonzero(~inl))})
    if nuisance == "gain":
        details["gain"] = [float(v) for v in params[:, 0]]
    else:
        details["rms_m"] = float(np.sqrt((res * res).sum(axis=1).mean()))
    del y, res, rn
    release_free_memory()    # the outlier pass's residuals (docs/timing.md, "Memory")
    if corr < min_correlation:
        return fail(f"no consistent match: the best clock explains only {100 * corr ** 2:.0f} % of the "
                    f"{label}'s variance", **details)

    residual_s, windows = window_check(prob, x, params, inl)
    details["windows"] = windows
    sig = uncertainty(prob, x, inl, fit_drift, t_dev[valid_dev], drift_prior_ppm if fit_drift else None)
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


def _overlap_possible(ref: ReferenceMotion, t_dev: np.ndarray, max_offset: float, min_overlap: float) -> bool:
    # best overlap over offsets in [-max, max] is at the offset that centres the shorter span
    r0, r1, d0, d1 = ref.t[0], ref.t[-1], t_dev.min(), t_dev.max()
    best = -math.inf
    for o in (-max_offset, max_offset, float(np.clip(0.5 * (r0 + r1 - d0 - d1), -max_offset, max_offset)),
              float(np.clip(r0 - d0, -max_offset, max_offset)), float(np.clip(r1 - d1, -max_offset, max_offset))):
        best = max(best, min(r1, d1 + o) - max(r0, d0 + o))
    return best >= min_overlap


def estimate_device(stream: str, t_dev: np.ndarray, sig: DeviceSignals | None, ref: ReferenceMotion,
                    cfg: TimingConfig, *, drift_ppm: float | None = None,
                    epoch_device_s: float | None = None) -> ClockEstimate:
    """The clock of one device stream (imu, optical, tracker) against the reference motion.

    ``t_dev`` (s) are the device's times relative to ``ref.base_ns``, ``sig`` its signals
    (None: it has none to compare with the robot's motion). ``drift_ppm`` given: held;
    ``epoch_device_s`` (s, absolute) given: the clock's epoch, else the middle of ``t_dev``.
    The estimate's epoch is absolute device seconds.
    """
    base_s = ref.base_ns * 1e-9
    epoch_rel = None if epoch_device_s is None else epoch_device_s - base_s
    if epoch_rel is None:
        epoch_rel = float(0.5 * (t_dev.min() + t_dev.max())) if t_dev.size else 0.0
    abs_epoch = base_s + epoch_rel

    def fail(reason: str, method: str, **details) -> ClockEstimate:
        return ClockEstimate(None, None, abs_epoch, method, 0.0, None, 0, reason=reason, details=details)

    if sig is None:
        return fail(f"the {stream} stream has no acceleration (acc_x..z), angular rate (gyr_x..z) or "
                    "orientation (quat_*, mat_*, euler_*) to compare with the robot's motion", "none")
    label = sig.label
    if t_dev.size < 10:
        return fail(f"the {stream} stream has {t_dev.size} samples", f"xcorr {label}")
    rotation = sig.motion == "rotation"
    if rotation:   # an IMU without acceleration: the robot must turn it
        speed, ok_tool = sig.ref_rate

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
    threshold, scale, unit, what = sig.dev_threshold or (
        (cfg.min_acc_m_s2, 1.0, "m/s^2", "specific force varies by") if stream == "imu" else
        (cfg.min_speed_m_s, 1e3, "mm/s", "speed reaches"))
    if sig.dev_motion < threshold:
        return fail(f"no motion seen by the {stream}: its {what} at most {scale * sig.dev_motion:.3g} {unit} "
                    f"(threshold {scale * threshold:g} {unit})", f"xcorr {label}")
    max_off = cfg.max_offset_s
    details: dict[str, Any] = {"search_range_s": max_off}
    if not _overlap_possible(ref, t_dev, max_off, cfg.min_overlap_s):
        max_off = None
        details["search_range_s"] = None
        details["note"] = (f"the {stream} clock is more than {cfg.max_offset_s:g} s from the robot's: "
                           "searched every offset with enough overlap")
    arrays = sig.take_arrays()   # the fit empties the dict, so that it can free them (memory)
    est = _estimate_clock(ref.t, t_dev, arrays, max_offset_s=max_off,
                          valid_ref=sig.valid_ref, valid_dev=sig.valid_dev,
                          nuisance=sig.nuisance, signed=sig.signed,
                          drift_ppm=drift_ppm if drift_ppm is not None else (None if cfg.estimate_drift else 0.0),
                          max_drift_ppm=cfg.max_drift_ppm, drift_prior_ppm=cfg.drift_prior_ppm,
                          coarse_rate_hz=cfg.coarse_rate_hz,
                          min_overlap_s=cfg.min_overlap_s, min_correlation=cfg.min_correlation,
                          epoch_device_s=epoch_rel, label=label)
    est.details = {**details, **est.details, "reference_source": ref.source}
    if "rms_m" in est.details and sig.residual_unit:   # a rigid fit of something else than positions
        est.details[f"rms_{sig.residual_unit}"] = est.details.pop("rms_m")
    if ref.note:
        est.details["reference_note"] = ref.note
    if stream == "optical" and "gain" in est.details:
        est.details["sign"] = {f"velocity_{k}": (1 if g >= 0 else -1)
                               for k, g in zip(sig.sensors, est.details["gain"])}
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
