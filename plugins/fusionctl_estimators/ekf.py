"""``ekf``: the paper's joint-space EKF; ``ekf-elastic``: the same filter with elastic joints.

``ekf`` (Walderich et al. 2024, eqs. 5-10): state (q, qd, qdd) in R^18, constant jerk with
white jerk noise (w3) or the direct dynamics of eq. 7 (``process = "dynamics"``, needs
torques), encoder / optical / IMU updates at each sensor's own timestamp, Table 2 noise,
Joseph form, chi-square gating, NIS per sensor, optional RTS smoothing.

``ekf-elastic`` (beyond the paper): adds the link-side deflection of every joint
(delta, delta_d; a spring-damper held at -compliance * joint torque) and the accelerometer
bias to the state. The encoders see the motor side q, the IMU and the optical sensors the
link side q + delta. Needs the joint compliance (rad/N m): from the calibration's
``[compliance]`` table or ``compliance_rad_per_nm``.

Both write the TCP (frame ``tool``) at the robot timestamps, its covariance J P J^T, the
link-side joint angles and ``nis_encoder`` / ``nis_optical`` / ``nis_imu``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from fusionctl.plugin import (
    N_JOINTS, AlignedRun, ConfigError, EKFSettings, Estimate, Estimator, EstimatorError, FilterDivergence,
    Measurements, RobotContext, RunContext, param, quaternions_from_matrices, run_ekf, tcp_from_result,
    Q_COLUMNS, QD_COLUMNS,
)

IMU_COLUMNS = ("acc_x", "acc_y", "acc_z")

# Defaults measured, not assumed (docs/ekf.md "Tuning"): `fusionctl noise` on the calibration
# run of the tuning campaign (seed 777, realism = "held-out", motor-side encoders; no shipped
# pipeline uses that seed), rounded to 3 digits. The paper's Table 2 is the simulator's noise,
# so it cannot be the filter's prior; a campaign should pass its own `fusionctl noise` values.
TUNED_SIGMA_ENCODER_RAD = (2.34e-5, 2.09e-5, 2.22e-5, 2.49e-5, 2.16e-5, 2.54e-5)
TUNED_SIGMA_OPTICAL_M_S = 4.96e-3
TUNED_SIGMA_IMU_M_S2 = (1.21e-2, 1.19e-2, 1.03e-2)
_SIGMA = "standstill noise std (`fusionctl noise` on the tuning campaign's calibration run; docs/ekf.md)"
_TUNED = "tuned on the tuning campaign (seed 777, held-out physics) for NIS consistency; docs/ekf.md"


@dataclass(frozen=True)
class EKFConfig:
    """Options of the ``ekf`` estimator (defaults: the paper's model)."""

    model: Literal["rigid", "elastic"] = param(
        "rigid", doc="rigid: the paper's state (q, qd, qdd); elastic: + joint deflection (delta, delta_d)")
    process: Literal["jerk", "dynamics"] = param(
        "jerk", doc="jerk: constant jerk + white jerk noise (w3); dynamics: qdd from the direct dynamics "
                    "of eq. 7 with the logged torques")
    smoother: Literal["none", "rts"] = param("none", doc="rts: Rauch-Tung-Striebel smoothing (offline)")
    backend: Literal["fast", "reference"] = param(
        "fast", doc="fast: compiled loop; reference: filterpy ExtendedKalmanFilter (same result, slower)")
    use_optical: bool = param(True, doc="update with the optical speed sensors")
    use_imu: bool = param(True, doc="update with the IMU's specific force")
    sigma_encoder_rad: tuple[float, ...] = param(TUNED_SIGMA_ENCODER_RAD, unit="rad", doc=f"encoder {_SIGMA}")
    sigma_optical_m_s: float = param(TUNED_SIGMA_OPTICAL_M_S, unit="m/s", doc=f"optical {_SIGMA}")
    sigma_optical_z_m_s: float = param(
        TUNED_SIGMA_OPTICAL_M_S, unit="m/s",
        doc="std of the zero z-velocity pseudo-measurement of each optical sensor (planar motion; the "
            "paper gives no value: the measured optical sigma)")
    sigma_imu_m_s2: tuple[float, ...] = param(TUNED_SIGMA_IMU_M_S2, unit="m/s^2", doc=f"IMU {_SIGMA}")
    jerk_psd: float = param(100.0, unit="rad^2/s^5",
                            doc="spectral density of the white joint jerk noise w3 (the paper gives none)")
    optical_sign: float = param(1.0, doc="+1: velocity_k is the velocity of sensor os_k along its own axis; "
                                         "-1: the sheet's velocity under the sensor")
    gate_probability: float = param(0.9999, doc="chi-square gate of the optical and IMU updates (1 disables "
                                                "gating); the encoders are always applied")
    max_inconsistent_updates: int = param(
        50, doc="encoder innovations beyond the gate, net of those inside, before the run stops as diverged")
    torque_source: Literal["target_moment", "actual_current"] = param(
        "target_moment", doc="process dynamics: joint torques from target_moment_* (N m) or "
                             "actual_current_* times torque_constant_nm_a")
    torque_constant_nm_a: tuple[float, ...] | None = param(
        None, unit="N m/A", doc="joint torque per motor current, for torque_source = actual_current")
    friction_viscous_nm_s: tuple[float, ...] = param((0.0,) * N_JOINTS, unit="N m s/rad",
                                                     doc="viscous friction F_r of eq. 7")
    friction_coulomb_nm: tuple[float, ...] = param((0.0,) * N_JOINTS, unit="N m",
                                                   doc="Coulomb friction F_r of eq. 7")
    dynamics_torque_sigma_nm: tuple[float, ...] = param(
        (1.0,) * N_JOINTS, unit="N m", doc="process dynamics: std of the torque error per step (current noise, "
                                           "unmodelled friction), mapped to qdd through M^-1")
    compliance_rad_per_nm: tuple[float, ...] | None = param(
        None, unit="rad/(N m)", doc="model elastic: joint compliance; unset = the calibration's [compliance]")
    joint_damping_ratio: float = param(0.08, doc=f"model elastic: damping ratio of the joint springs ({_TUNED}; "
                                                 "the NIS is nearly flat in it, 0.02-0.2)")
    deflection_psd: float = param(1e-6, unit="rad^2/s^3", doc="model elastic: white noise on delta_d")
    imu_bias: bool = param(False, doc="estimate a constant accelerometer bias (3 states)")
    imu_bias_sigma_m_s2: float = param(0.05, unit="m/s^2", doc="initial std of the accelerometer bias")
    imu_bias_psd: float = param(1e-8, unit="(m/s^2)^2/s", doc="random walk of the accelerometer bias")


@dataclass(frozen=True)
class EKFElasticConfig(EKFConfig):
    """``ekf-elastic``: the elastic model with IMU bias states."""

    model: Literal["rigid", "elastic"] = param(
        "elastic", doc="rigid: the paper's state (q, qd, qdd); elastic: + joint deflection (delta, delta_d)")
    imu_bias: bool = param(True, doc="estimate a constant accelerometer bias (3 states)")
    jerk_psd: float = param(20.0, unit="rad^2/s^5",
                            doc=f"spectral density of the white joint jerk noise w3 ({_TUNED})")


# Upper bounds far above any real value: a number beyond them is almost surely in another
# unit (mm/s for m/s, degrees for rad, mg for m/s^2).
_PLAUSIBLE = {"sigma_encoder_rad": (0.01, "rad"), "sigma_optical_m_s": (1.0, "m/s"),
              "sigma_optical_z_m_s": (1.0, "m/s"), "sigma_imu_m_s2": (5.0, "m/s^2"),
              "compliance_rad_per_nm": (1e-2, "rad/(N m)"), "imu_bias_sigma_m_s2": (5.0, "m/s^2")}


def _positive(cfg: EKFConfig, key: str, n: int | None = None) -> np.ndarray:
    value = getattr(cfg, key)
    arr = np.atleast_1d(np.asarray(value, dtype=float))
    if n is not None and arr.shape != (n,):
        raise ConfigError(f"expected {n} numbers, got {value!r}", key=key)
    if not (np.all(np.isfinite(arr)) and np.all(arr > 0)):
        raise ConfigError(f"must be positive and finite, got {value!r}", key=key)
    if key in _PLAUSIBLE and np.any(arr > _PLAUSIBLE[key][0]):
        top, unit = _PLAUSIBLE[key]
        raise ConfigError(f"{value!r} is not a plausible value in {unit} (at most {top:g}); "
                          "is it in another unit?", key=key)
    return arr


def _compliance(value, key: str, file=None) -> np.ndarray:
    """Joint compliance: 6 non-negative numbers (0 = a rigid joint, e.g. one a calibration
    could not identify), at least one positive, none implausibly large."""
    arr = np.asarray(value, dtype=float)
    if arr.shape != (N_JOINTS,) or not np.all(np.isfinite(arr)) or np.any(arr < 0) or not np.any(arr > 0):
        raise ConfigError(f"expected 6 non-negative compliances (rad/(N m)), one positive at least, got "
                          f"{tuple(value)!r}", key=key, file=file)
    if np.any(arr > _PLAUSIBLE["compliance_rad_per_nm"][0]):
        raise ConfigError(f"{tuple(value)!r} is not a plausible compliance in rad/(N m) (at most 1e-2); "
                          "is it in another unit?", key=key, file=file)
    return arr


def settings_from_config(cfg: EKFConfig, robot: RobotContext) -> EKFSettings:
    """Check the config (ConfigError naming the key) and turn it into filter settings."""
    sig_enc = _positive(cfg, "sigma_encoder_rad", N_JOINTS)
    sig_imu = _positive(cfg, "sigma_imu_m_s2", 3)
    for key in ("sigma_optical_m_s", "sigma_optical_z_m_s", "jerk_psd", "deflection_psd",
                "imu_bias_sigma_m_s2", "imu_bias_psd"):
        _positive(cfg, key)
    sig_tau = _positive(cfg, "dynamics_torque_sigma_nm", N_JOINTS)
    if cfg.optical_sign not in (1.0, -1.0):
        raise ConfigError(f"must be 1 or -1, got {cfg.optical_sign!r}", key="optical_sign")
    if not 0.0 < cfg.gate_probability <= 1.0:
        raise ConfigError(f"must lie in (0, 1], got {cfg.gate_probability!r}", key="gate_probability")
    if cfg.max_inconsistent_updates < 1:
        raise ConfigError("must be at least 1", key="max_inconsistent_updates")
    if not 0.0 <= cfg.joint_damping_ratio < 1.0:
        raise ConfigError(f"must lie in [0, 1), got {cfg.joint_damping_ratio!r}", key="joint_damping_ratio")
    for key in ("friction_viscous_nm_s", "friction_coulomb_nm"):
        arr = np.asarray(getattr(cfg, key), dtype=float)
        if arr.shape != (N_JOINTS,) or not np.all(np.isfinite(arr)) or np.any(arr < 0):
            raise ConfigError(f"expected 6 non-negative numbers, got {getattr(cfg, key)!r}", key=key)
    compliance = (0.0,) * N_JOINTS
    if cfg.model == "elastic":
        if cfg.compliance_rad_per_nm is not None:
            compliance = tuple(_compliance(cfg.compliance_rad_per_nm, "compliance_rad_per_nm"))
        elif robot.calibration is not None and robot.calibration.joint_compliance is not None:
            compliance = tuple(_compliance(robot.calibration.joint_compliance, "compliance.rad_per_nm",
                                           file=robot.calibration_file))
        else:
            raise ConfigError("model 'elastic' needs the joint compliance: pass a calibration with a "
                              "[compliance] table (--calibration) or set compliance_rad_per_nm",
                              key="compliance_rad_per_nm")
    if cfg.process == "dynamics" and cfg.torque_source == "actual_current":
        if cfg.torque_constant_nm_a is None:
            raise ConfigError("torque_source 'actual_current' needs torque_constant_nm_a (6 numbers, N m/A)",
                              key="torque_constant_nm_a")
        _positive(cfg, "torque_constant_nm_a", N_JOINTS)
    return EKFSettings(
        sigma_encoder=tuple(sig_enc), sigma_optical=cfg.sigma_optical_m_s,
        sigma_optical_z=cfg.sigma_optical_z_m_s, sigma_imu=tuple(sig_imu),
        jerk_psd=(cfg.jerk_psd,) * N_JOINTS, optical_sign=cfg.optical_sign,
        use_optical=cfg.use_optical, use_imu=cfg.use_imu, gate_probability=cfg.gate_probability,
        max_inconsistent_updates=cfg.max_inconsistent_updates, process=cfg.process,
        dynamics_torque_sigma=tuple(sig_tau), elastic=cfg.model == "elastic",
        compliance=compliance, elastic_zeta=cfg.joint_damping_ratio,
        elastic_psd=(cfg.deflection_psd,) * N_JOINTS, imu_bias=cfg.imu_bias,
        bias_sigma0=cfg.imu_bias_sigma_m_s2, bias_psd=cfg.imu_bias_psd, smoother=cfg.smoother,
        optical_frames=tuple(o.name for o in robot.tool.optical))


def measurements_from_run(aligned: AlignedRun, robot: RobotContext, cfg: EKFConfig, plugin: str) -> Measurements:
    """The filter's inputs from the aligned streams (EstimatorError naming a missing stream/column)."""
    df = aligned.stream("robot")
    t_r = aligned.t_ns("robot")
    q = aligned.columns("robot", Q_COLUMNS)
    qd = aligned.columns("robot", QD_COLUMNS) if all(c in df.columns for c in QD_COLUMNS) else None
    tau = None
    if cfg.process == "dynamics":
        if cfg.torque_source == "target_moment":
            tau = aligned.columns("robot", [f"target_moment_{i}" for i in range(N_JOINTS)])
        else:
            cur = aligned.columns("robot", [f"actual_current_{i}" for i in range(N_JOINTS)])
            tau = cur * np.asarray(cfg.torque_constant_nm_a)
        vel = qd if qd is not None else np.zeros_like(q)
        tau = tau - np.asarray(cfg.friction_viscous_nm_s) * vel - np.asarray(cfg.friction_coulomb_nm) * np.sign(vel)
    kw: dict = {}
    for needed, stream, hint in ((cfg.use_optical, "optical", "use_optical"), (cfg.use_imu, "imu", "use_imu")):
        if needed and not aligned.has(stream):
            raise EstimatorError(f"needs the aligned stream '{stream}', which run '{aligned.name}' lacks; "
                                 f"ingest it or run with --set {hint}=false", plugin=plugin)
    if cfg.use_optical:
        k = len(robot.tool.optical)
        if k == 0:
            raise EstimatorError(f"tool '{robot.tool.name}' has no optical sensors; run with "
                                 "--set use_optical=false", plugin=plugin)
        kw["t_optical_ns"] = aligned.t_ns("optical")
        kw["v_optical"] = aligned.columns("optical", [f"velocity_{i + 1}" for i in range(k)])
    if cfg.use_imu:
        kw["t_imu_ns"] = aligned.t_ns("imu")
        kw["f_imu"] = aligned.columns("imu", IMU_COLUMNS)
    return Measurements(t_robot_ns=t_r, q_encoder=q, qd_encoder=qd, tau=tau, **kw)


class EKFEstimator(Estimator[EKFConfig]):
    """The paper's joint-space EKF (Walderich et al. 2024, eqs. 5-10): encoders, optical velocity and IMU specific force fused at each sensor's own timestamp."""

    name = "ekf"
    version = "1.0"
    requires = ("robot",)
    Config = EKFConfig

    def run(self, ctx: RunContext[EKFConfig]) -> Estimate:
        aligned, robot, config = ctx.aligned, ctx.robot, ctx.config
        settings = settings_from_config(config, robot)
        meas = measurements_from_run(aligned, robot, config, self.name)
        kin = robot.kinematics
        try:
            res = run_ekf(meas, kin, settings, backend=config.backend)
        except FilterDivergence as exc:
            raise EstimatorError(f"run '{aligned.name}': {exc.message}", plugin=self.name,
                                 time_s=exc.time_s) from None
        xyz, cov = tcp_from_result(res, kin, "tool")
        if not (np.all(np.isfinite(xyz)) and np.all(np.isfinite(cov))):
            raise EstimatorError(f"run '{aligned.name}': the estimate is not finite", plugin=self.name)
        info = dict(res.info)
        info.update(model=config.model, process=config.process, robot_model=kin.robot.name,
                    calibrated=robot.calibration is not None and not robot.calibration.is_zero(),
                    compliance_rad_per_nm=list(settings.compliance) if settings.elastic else None)
        quat = quaternions_from_matrices(kin.poses(res.q_link, "tool")[:, :3, :3])
        return Estimate(t_ns=res.t_ns, xyz=xyz, cov=cov, q=res.q_link, quat=quat,
                        diagnostics={f"nis_{k}": v for k, v in res.nis.items()}, info=info)


class EKFElasticEstimator(EKFEstimator):
    """The EKF with elastic joints and IMU bias: link-side joint deflection driven by the joint torque through the calibrated compliance.

    Needs the compliance from the calibration's [compliance] table or compliance_rad_per_nm.
    """

    name = "ekf-elastic"
    version = "1.0"
    Config = EKFElasticConfig


__all__ = ["EKFEstimator", "EKFElasticEstimator", "EKFConfig", "EKFElasticConfig",
           "settings_from_config", "measurements_from_run"]
