"""What the robot's record predicts each device measures, beside what it measured.

One function per kind of device signal builds a ``DeviceSignals`` from the reference
motion and the device's samples (plain arrays, NaN where missing, at device times ``t_dev``
in s relative to the reference's base):

    tracker  SMR position in the tracker frame  <->  SMR position from RPD (unknown rigid map)
    optical  velocity along each sensor axis    <->  RPD velocity of the os_k frame on its x axis
    imu      specific force in the imu frame    <->  R_imu^T (d^2/dt^2 p_imu - g) from RPD
             without acc_*: rate of turn (gyr_*) <-> R_imu^T w from RPD, or the angular speed of
             its orientation (quat_*, mat_*, euler_*) <-> the tool's angular speed
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.spatial.transform import Rotation

from fusionctl.core.clock_bounds import optical_regressors
from fusionctl.core.kinematics import GRAVITY, RobotKinematics
from fusionctl.core.resample import median_period
from fusionctl.core.timing.clock import TimingConfig
from fusionctl.errors import AlignmentError
from fusionctl.core.timing.conditioning import lowpass, segments
from fusionctl.core.timing.reference import POSE_BLOCK, ReferenceMotion, speed

SHEET_NORMAL = np.array([0.0, 0.0, 1.0])  # the sheet under the optical sensors: the base xy-plane (the paper)
ARRAYS = ("s_ref", "s_dev", "coarse_ref", "coarse_dev", "regressors_ref")


@dataclass
class DeviceSignals:
    """One device's signals for the clock fit (``estimate.estimate_clock`` documents the arrays).

    ``s_ref`` (M x C) is what the reference predicts on its grid, ``s_dev`` (N x C) what the
    device measured; ``coarse_*`` optionally replace them in the coarse search;
    ``regressors_ref`` (M x C x K) are extra gain terms. ``dev_motion`` is how much the device
    saw move (unit of ``dev_threshold``, default m/s or m/s^2); ``motion`` "rotation" marks a
    device aligned from its rotation, with ``ref_rate`` the robot's angular speed (rad/s) and
    where it is valid. ``sensors`` are the optical sensor numbers, ``residual_unit`` the unit
    suffix of a rigid fit's RMS when it is not metres.
    """

    label: str
    s_ref: np.ndarray | None
    valid_ref: np.ndarray
    s_dev: np.ndarray | None
    valid_dev: np.ndarray
    nuisance: Literal["gain", "rigid"]
    signed: bool
    dev_motion: float
    coarse_ref: np.ndarray | None = None
    coarse_dev: np.ndarray | None = None
    regressors_ref: np.ndarray | None = None
    motion: Literal["translation", "rotation"] = "translation"
    ref_rate: tuple[np.ndarray, np.ndarray] | None = None
    dev_threshold: tuple[float, float, str, str] | None = None
    residual_unit: str | None = None
    sensors: tuple[int, ...] = ()

    def take_arrays(self) -> dict[str, np.ndarray | None]:
        """The big arrays (``ARRAYS``), handed over in a dict and dropped from here: the fit
        empties the dict, so that it can free them (memory)."""
        out = {k: getattr(self, k) for k in ARRAYS}
        for k in ARRAYS:
            setattr(self, k, None)
        return out


def tracker_signals(ref: ReferenceMotion, y: np.ndarray, cfg: TimingConfig, t_dev: np.ndarray) -> DeviceSignals:
    """Tracker SMR positions ``y`` (N x 3, m, tracker frame) vs the SMR from RPD: speed for the
    coarse search, positions under an unknown rigid map for the fit."""
    p_smr = ref.origin("smr")
    v_ref, ok_ref = ref.lowpassed(p_smr, cfg.speed_lowpass_hz, derivative=1)
    valid = np.all(np.isfinite(y), axis=1)
    v_dev, ok_dev = lowpass(t_dev, y, valid, cfg.speed_lowpass_hz, derivative=1)
    sp_dev = speed(np.nan_to_num(v_dev))
    return DeviceSignals(s_ref=p_smr, valid_ref=ok_ref, s_dev=y, valid_dev=valid,
                         coarse_ref=speed(v_ref), coarse_dev=np.where(ok_dev, sp_dev, np.nan),
                         nuisance="rigid", signed=True, label="tracker SMR speed/position",
                         dev_motion=float(np.max(sp_dev[ok_dev], initial=0.0)))


def optical_signals(ref: ReferenceMotion, sensors: dict[int, tuple[str, np.ndarray]], cfg: TimingConfig,
                    t_dev: np.ndarray, kin: RobotKinematics) -> DeviceSignals:
    """Optical velocity along each sensor's axis vs the RPD velocity of os_k, with the gain model.

    ``sensors`` maps sensor k (1-based, os_k of the tool) to ("distance", m) or ("velocity",
    m/s) samples at ``t_dev``; a distance is differentiated here (central, no half-sample shift).

    On the paper's runs the estimate is efficient: its spread is within ~15 % of the
    Cramér-Rao bound of this model (docs/timing.md, tests/core/test_timing_optical_bound.py).
    """
    ks = sorted(sensors)
    names = kin.optical_names
    cols_ref, cols_dev, oks = [], [], []
    extra = None      # (M, sensors, terms), filled sensor by sensor (a one-hour log: 43 MB a sensor)
    for i, k in enumerate(ks):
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
        # optical_regressors works row by row: in blocks of rows (its temporaries: 5 arrays of (M, 3))
        v_a = np.empty(v.shape[0])
        for a in range(0, v.shape[0], POSE_BLOCK):
            rows = slice(a, a + POSE_BLOCK)
            v_a[rows], terms = optical_regressors(v[rows], R[rows, :, 0], rated_speed_m_s=cfg.optical_rated_speed_m_s,
                                                  crosstalk=cfg.optical_crosstalk, normal=SHEET_NORMAL)
            if cfg.optical_gain_model == "motion":
                if extra is None:
                    extra = np.empty((v.shape[0], len(ks), terms.shape[1]))
                extra[rows, i, :] = terms
        cols_ref.append(v_a)
        oks.append(ok_r)
        del p, R, v     # before the next sensor's frame (a one-hour log: 216 MB)
        kind, d = sensors[k]
        vd, okd = lowpass(t_dev, d, np.isfinite(d), cfg.optical_lowpass_hz, derivative=int(kind == "distance"))
        cols_dev.append(np.where(okd, vd, np.nan))
    s_dev = np.column_stack(cols_dev)
    valid = np.all(np.isfinite(s_dev), axis=1)
    return DeviceSignals(s_ref=np.column_stack(cols_ref), valid_ref=np.logical_and.reduce(oks), s_dev=s_dev,
                         regressors_ref=extra,
                         valid_dev=valid, nuisance="gain", signed=False,
                         label="optical velocity along " + ", ".join(names[k - 1] for k in ks),
                         dev_motion=float(np.max(np.abs(s_dev[valid]), initial=0.0)), sensors=tuple(ks))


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


def imu_acc_signals(ref: ReferenceMotion, y: np.ndarray, cfg: TimingConfig, t_dev: np.ndarray) -> DeviceSignals:
    """Specific force ``y`` (N x 3, m/s^2, imu frame) vs R_imu^T (a_imu - g) from RPD, each
    sample the mean over its interval; a full 3x3 map when the IMU turns, else a gain per axis."""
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
    fd, okd = lowpass(t_dev, y, np.all(np.isfinite(y), axis=1), cfg.imu_lowpass_hz)
    s_dev = np.where(okd[:, None], fd, np.nan)
    valid = okd.copy()
    var = float(np.max(np.abs(s_dev[valid] - np.median(s_dev[valid], axis=0)), initial=0.0)) if valid.any() else 0.0
    return DeviceSignals(s_ref=f_ref, valid_ref=ok_r, s_dev=s_dev, valid_dev=valid, nuisance="gain", signed=False,
                         regressors_ref=extra, label="imu specific force", dev_motion=var)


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


def _rate_threshold(cfg: TimingConfig, what: str) -> tuple[float, float, str, str]:
    return (cfg.min_rate_rad_s, 1.0, "rad/s", what)


def imu_gyro_signals(ref: ReferenceMotion, y: np.ndarray, cfg: TimingConfig, t_dev: np.ndarray) -> DeviceSignals:
    """Angular rate ``y`` (N x 3, rad/s, imu frame: gyr_x..z) vs the robot's: R_imu^T w. Fitted
    with a rotation and an offset (a mounting misalignment and the gyro bias), like the tracker."""
    R_m = ref.frames["imu"][:3, :3]
    w_ref = _tool_body_rate(ref, cfg.imu_lowpass_hz) @ R_m      # R_m^T w_tool, row by row
    ok_r = ref.filtered_valid(cfg.imu_lowpass_hz)
    w_ref, ok_r = _interval_mean(ref, w_ref, ok_r, median_period(t_dev), cfg.imu_interval)
    rate_ref, ok_rate = _tool_rate_magnitude(ref, cfg)
    fd, okd = lowpass(t_dev, y, np.all(np.isfinite(y), axis=1), cfg.imu_lowpass_hz)
    s_dev = np.where(okd[:, None], fd, np.nan)
    dev = s_dev[okd]
    var = float(np.max(speed(dev - np.median(dev, axis=0)), initial=0.0)) if okd.any() else 0.0
    return DeviceSignals(s_ref=w_ref, valid_ref=ok_r, s_dev=s_dev, valid_dev=okd,
                         coarse_ref=speed(w_ref), coarse_dev=np.where(okd, speed(np.nan_to_num(s_dev)), np.nan),
                         nuisance="rigid", signed=True, label="imu angular rate (gyr_x..z)", dev_motion=var,
                         motion="rotation", ref_rate=(rate_ref, ok_rate), residual_unit="rad_s",
                         dev_threshold=_rate_threshold(cfg, "angular rate varies by"))


def _tool_rate_magnitude(ref: ReferenceMotion, cfg: TimingConfig) -> tuple[np.ndarray, np.ndarray]:
    """Angular speed (rad/s) of the tool (of every frame on it), low-passed, and where valid."""
    return ref.lowpassed(speed(_tool_body_rate(ref, None)), cfg.imu_lowpass_hz)


def _orientations(x: np.ndarray, kind: str) -> tuple[Rotation, np.ndarray]:
    """The IMU's orientations (a Rotation per valid row of ``x``) and which rows are valid;
    ``x`` holds quat_w,x,y,z, or mat_11..33 by rows, or euler roll, pitch, yaw (rad)."""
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
    idx, tv, _, segs = segments(t, ok)
    pos = np.cumsum(ok) - 1                         # row -> index in ``rot``
    for a, b in segs:
        if b - a < 3:
            continue
        r = rot[pos[idx[a:b]]]
        rate[idx[a + 1:b - 1]] = (r[:-2].inv() * r[2:]).magnitude() / (tv[a + 2:b] - tv[a:b - 2])
    return rate


def imu_orientation_signals(ref: ReferenceMotion, x: np.ndarray, kind: Literal["quat", "mat", "euler"],
                            cfg: TimingConfig, t_dev: np.ndarray) -> DeviceSignals:
    """Angular speed from the IMU's orientations ``x`` (``_orientations``) vs the robot tool's
    angular speed (rad/s; a norm, so independent of how the IMU is mounted and of its world
    frame), gain and bias."""
    rate_ref, ok_r = _tool_rate_magnitude(ref, cfg)
    rot, ok = _orientations(x, kind)
    rate = _orientation_rate(t_dev, rot, ok)
    fd, okd = lowpass(t_dev, rate, np.isfinite(rate), cfg.imu_lowpass_hz)
    s_dev = np.where(okd, fd, np.nan)
    var = float(np.max(s_dev[okd]) - np.median(s_dev[okd])) if okd.any() else 0.0
    return DeviceSignals(s_ref=rate_ref, valid_ref=ok_r, s_dev=s_dev, valid_dev=okd, nuisance="gain", signed=True,
                         label=f"imu angular speed from orientation ({kind}_*)", dev_motion=var,
                         motion="rotation", ref_rate=(rate_ref, ok_r),
                         dev_threshold=_rate_threshold(cfg, "angular speed varies by"))
