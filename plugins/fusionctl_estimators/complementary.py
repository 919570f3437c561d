"""``complementary``: Cartesian complementary filter of FK position, optical velocity and IMU
acceleration (fusionctl.core.filters.complementary has the transfer functions)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from fusionctl.plugin import (
    GRAVITY, ConfigError, Estimate, Estimator, EstimatorError, RobotKinematics, RunContext,
    cartesian_complementary, param, quaternions_from_matrices, replace_measured_components, white_noise_std,
    Q_COLUMNS, QD_COLUMNS,
)
from fusionctl_estimators.fk import link_angles

ACC_COLUMNS = ("acc_x", "acc_y", "acc_z")


def _rates(t_s: np.ndarray, q: np.ndarray) -> np.ndarray:
    return np.gradient(q, t_s, axis=0)


def _interp_valid(t_s: np.ndarray, t_src: np.ndarray, values: np.ndarray,
                  max_gap_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation of ``values`` (M, k) at ``t_s``, and where it is valid: on a source
    sample, or between two at most ``max_gap_s`` apart (not outside the span or across a dropout)."""
    out = np.column_stack([np.interp(t_s, t_src, values[:, j]) for j in range(values.shape[1])])
    m = t_src.shape[0]
    idx = np.searchsorted(t_src, t_s, side="right")          # t_src[idx-1] <= t < t_src[idx]
    left = idx > 0
    on_sample = left & (t_src[np.maximum(idx - 1, 0)] == t_s)
    both = left & (idx < m)
    gap = np.full(t_s.shape, np.inf)
    gap[both] = t_src[idx[both]] - t_src[idx[both] - 1]
    return out, on_sample | (both & (gap <= max_gap_s))


@dataclass(frozen=True)
class ComplementaryConfig:
    crossover_hz_optical: float = param(
        1.0, unit="Hz", doc="position crossover: FK below, integrated fused velocity above")
    crossover_hz_imu: float = param(
        10.0, unit="Hz", doc="velocity crossover: optical/encoder velocity below, integrated IMU above")
    damping: float = param(1.0, doc="damping ratio of both second-order filter pairs")
    use_optical: bool = param(True, doc="use the optical velocity along the sensor axes")
    use_imu: bool = param(True, doc="use the IMU acceleration")
    optical_weight: float | None = param(
        None, doc="share of the optical reading in the velocity along its axis (1: replaces the "
                  "encoder velocity, 0: ignored); unset = σ_enc²/(σ_enc² + σ_opt²) with both white-noise "
                  "levels estimated from the run")
    optical_min_speed_m_s: float = param(
        0.0, unit="m/s", doc="ignore an optical reading while the encoder speed along its axis is below this")
    optical_max_transverse_m_s: float = param(
        0.02, unit="m/s", doc="ignore an optical reading while the encoder speed across its axis exceeds "
                              "this (transverse motion makes 1D speckle sensors under-count)")
    imu_delay_s: float = param(
        0.0, unit="s", doc="how much older than its aligned time stamp an IMU sample is (0: trust the "
                           "alignment, which fits the IMU's timing to the robot motion)")
    estimate_imu_bias: bool = param(
        True, doc="subtract the mean IMU-minus-encoder acceleration (accelerometer bias and gravity "
                  "leak of a misaligned IMU) before filtering")
    max_gap_s: float = param(
        0.025, unit="s", doc="an optical or IMU gap longer than this is bridged by the encoders (between "
                             "one and two missing samples of the 100 Hz IMU)")
    compensate_deflection: bool | None = param(
        None, doc="joint deflection correction of FK, as the fk estimator")
    deflection_model: Literal["static", "dynamic"] = param(
        "dynamic", doc="as the fk estimator: the full rigid-body load, or gravity only")
    rate_lowpass_hz: float = param(
        25.0, unit="Hz", doc="as the fk estimator: low-pass of the rates of the dynamic model")


class ComplementaryEstimator(Estimator[ComplementaryConfig]):
    """Complementary filter: FK at low frequency, optical velocity and IMU acceleration above.

    Per base axis: V̂ = L_v V + H_v A/s, P̂ = L_p P + H_p V̂/s with second-order low/high-pass
    pairs (L + H = 1). P is FK (tool frame) of actual_q, deflection-corrected as the fk
    estimator when asked; V is the encoder velocity J(q) q̇ (link rate) with its component
    along each optical sensor's axis (os frame x in base, from FK) blended towards that
    sensor's reading moved to the TCP (−ω × r): by the inverse-variance weight unless
    ``optical_weight`` is set, and only while the motion across the axis is small. A is the
    IMU specific force rotated to base with the FK orientation of the imu frame, plus g,
    moved to the TCP (ω̇ × r + ω × (ω × r)), less its mean bias. Output at the robot's
    timestamps; where a sensor is missing the encoders stand in.
    """

    name = "complementary"
    version = "1.1"
    requires = ("robot",)
    Config = ComplementaryConfig

    def run(self, ctx: RunContext[ComplementaryConfig]) -> Estimate:
        aligned, robot, config = ctx.aligned, ctx.robot, ctx.config
        for key in ("crossover_hz_optical", "crossover_hz_imu", "damping"):
            if getattr(config, key) <= 0:
                raise ConfigError(f"must be positive, got {getattr(config, key)}", key=key)
        if config.optical_weight is not None and not 0.0 <= config.optical_weight <= 1.0:
            raise ConfigError(f"must lie in [0, 1], got {config.optical_weight}", key="optical_weight")
        kin = robot.kinematics
        t_ns = aligned.t_ns("robot")
        if t_ns.shape[0] < 3:
            raise EstimatorError(f"needs at least 3 robot samples, run '{aligned.name}' has {t_ns.shape[0]}")
        t0 = t_ns[0]
        t = (t_ns - t0) * 1e-9
        q_enc = aligned.columns("robot", Q_COLUMNS)
        _, q, compensate = link_angles(aligned, robot, config.compensate_deflection,
                                       config.deflection_model, config.rate_lowpass_hz)
        robot_df = aligned.stream("robot")
        have_qd = all(c in robot_df.columns for c in QD_COLUMNS)
        qd = aligned.columns("robot", QD_COLUMNS) if have_qd else _rates(t, q_enc)
        if compensate:   # the link rate: encoder rate + rate of the (smooth) deflection
            qd = qd + _rates(t, q - q_enc)
        p_fk, v_fk, omega = _tool_motion(kin, q, qd)
        info: dict = {"samples": int(t.shape[0]), "qd_source": "actual_qd" if have_qd else "finite difference",
                      "deflection_compensated": bool(compensate)}
        diagnostics: dict[str, np.ndarray] = {}

        v_low = v_fk
        if config.use_optical and aligned.has("optical") and kin.optical_names:
            v_low, used, resid, weights, noise = self._optical(aligned, kin, q, t_ns, t, p_fk, v_fk, omega,
                                                                config)
            info["optical_used"] = {n: int(u) for n, u in zip(kin.optical_names, used)}
            info["optical_weight"] = {n: float(w) for n, w in zip(kin.optical_names, weights)}
            if noise is not None:
                info["velocity_noise_m_s"] = noise
            for k, r in enumerate(resid.T):
                diagnostics[f"optical_residual_{k + 1}"] = r
        else:
            info["optical_used"] = {}
        a_high = None
        if config.use_imu and aligned.has("imu"):
            a_high, n_imu, bias = self._imu(aligned, kin, q, qd, t_ns, t, p_fk, omega, v_low, config)
            info["imu_used"] = n_imu
            info["imu_bias_base_m_s2"] = [float(b) for b in bias]
        else:
            info["imu_used"] = 0
        p_hat, _ = cartesian_complementary(t, p_fk, v_low, a_high,
                                           crossover_hz_optical=config.crossover_hz_optical,
                                           crossover_hz_imu=config.crossover_hz_imu, damping=config.damping)
        quat = quaternions_from_matrices(kin.poses(q, "tool")[:, :3, :3])  # orientation of the FK it corrects
        return Estimate(t_ns=t_ns, xyz=p_hat, q=q, quat=quat, diagnostics=diagnostics, info=info)

    @staticmethod
    def _optical(aligned, kin: RobotKinematics, q, t_ns, t, p_fk, v_fk, omega, config):
        names = kin.optical_names
        cols = [f"velocity_{k + 1}" for k in range(len(names))]
        t_o = (aligned.t_ns("optical") - t_ns[0]) * 1e-9
        raw = aligned.columns("optical", cols)
        speeds, valid1 = _interp_valid(t, t_o, raw, config.max_gap_s)
        axes = np.empty((t.shape[0], len(names), 3))
        along = np.empty((t.shape[0], len(names)))
        across = np.empty((t.shape[0], len(names)))
        for k, name in enumerate(names):
            T = kin.poses(q, name)
            axes[:, k] = T[:, :3, 0]                      # os frame x = measuring axis, in base
            r = T[:, :3, 3] - p_fk                        # sensor relative to the TCP
            lever = np.cross(omega, r)
            speeds[:, k] -= np.einsum("nj,nj->n", axes[:, k], lever)    # sensor -> TCP velocity
            v_sensor = v_fk + lever                       # encoder prediction at the sensor
            along_s = np.einsum("nj,nj->n", axes[:, k], v_sensor)
            across[:, k] = np.linalg.norm(v_sensor - along_s[:, None] * axes[:, k], axis=1)
            along[:, k] = np.einsum("nj,nj->n", axes[:, k], v_fk)
        valid = (valid1[:, None] & (np.abs(along) >= config.optical_min_speed_m_s)
                 & (across <= config.optical_max_transverse_m_s))
        resid = np.where(valid, speeds - along, np.nan)
        if config.optical_weight is not None:
            weights = np.full(len(names), config.optical_weight)
            noise = None
        else:   # inverse-variance blend of the two velocity sources along each axis
            sigma_opt = white_noise_std(raw) if raw.shape[0] > 2 else np.full(len(names), np.inf)
            sigma_enc = white_noise_std(along) if along.shape[0] > 2 else np.zeros(len(names))
            weights = sigma_enc**2 / np.maximum(sigma_enc**2 + sigma_opt**2, 1e-30)
            noise = {"optical_m_s": sigma_opt.tolist(), "encoder_m_s": sigma_enc.tolist()}
        v = replace_measured_components(v_fk, axes, speeds, valid, weights)
        return v, valid.sum(axis=0), resid, weights, noise

    @staticmethod
    def _imu(aligned, kin: RobotKinematics, q, qd, t_ns, t, p_fk, omega, v_low, config):
        t_i = (aligned.t_ns("imu") - t_ns[0]) * 1e-9
        t_i = t_i - config.imu_delay_s
        f_imu, valid = _interp_valid(t, t_i, aligned.columns("imu", ACC_COLUMNS), config.max_gap_s)
        T = kin.poses(q, "imu")
        a_imu = np.einsum("nij,nj->ni", T[:, :3, :3], f_imu) + GRAVITY    # specific force -> base, + g
        r = p_fk - T[:, :3, 3]                                             # TCP relative to the IMU
        omega_dot = np.gradient(omega, t, axis=0)
        a_tcp = a_imu + np.cross(omega_dot, r) + np.cross(omega, np.cross(omega, r))
        a_ref = np.gradient(v_low, t, axis=0)
        bias = np.zeros(3)
        if config.estimate_imu_bias and valid.any():
            # constant accelerometer bias + gravity leak of the IMU misalignment, in base; the
            # filter rejects it in steady state, removing it avoids the transients at the IMU's
            # first sample and after gaps
            bias = (a_tcp[valid] - a_ref[valid]).mean(axis=0)
            a_tcp = a_tcp - bias
        # where the IMU has no sample the velocity stage must pass v_low: feed its derivative
        a_tcp[~valid] = a_ref[~valid]
        return a_tcp, int(valid.sum()), bias


def _tool_motion(kin: RobotKinematics, q: np.ndarray, qd: np.ndarray):
    """TCP position (N,3), linear velocity (N,3) and angular velocity (N,3) in base from q, q̇."""
    n = q.shape[0]
    p = kin.positions(q, "tool")
    v = np.empty((n, 3))
    w = np.empty((n, 3))
    for k in range(n):
        J = kin.jacobian(q[k], "tool")
        tw = J @ qd[k]
        v[k], w[k] = tw[:3], tw[3:]
    return p, v, w
