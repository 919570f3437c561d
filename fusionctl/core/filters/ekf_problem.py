"""The EKF's inputs, settings and prepared problem, shared by both back-ends (no loop here).

``prepare(meas, kin, settings) -> Problem`` merges the sensors' events by time and builds
the initial state, noise and process matrices; ``fusionctl.core.filters.ekf`` (the
filterpy reference and ``run_ekf``) and ``fusionctl.core.filters.ekf_fast`` (the compiled
loop) both run a ``Problem`` and return a ``Trace``. Units: SI, t_ns int64 ns.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import numpy as np
import pinocchio as pin
from scipy.stats import chi2

from fusionctl.core.filters.ekf_compiled import (
    PROCESS_DYNAMICS,
    PROCESS_JERK,
    SENSOR_ENCODER,
    SENSOR_IMU,
    SENSOR_OPTICAL,
    build_process,
    link_map,
    merge_streams,
)
from fusionctl.core.filters.ekf_models import (
    SENSOR_NAMES,
    TABLE2_SIGMA_ENCODER_RAD,
    TABLE2_SIGMA_IMU_M_S2,
    TABLE2_SIGMA_OPTICAL_M_S,
    StateLayout,
)
from fusionctl.core.kinematics import RobotKinematics
from fusionctl.core.robot import N_JOINTS
from fusionctl.errors import DataError, FusionError

class FilterDivergence(FusionError):
    """The filter diverged (non-finite state, covariance not positive definite, lost track)."""


@dataclass(frozen=True)
class EKFSettings:
    """Numbers of the filter (SI). Defaults: the paper's model with Table 2 noise."""

    sigma_encoder: tuple[float, ...] = TABLE2_SIGMA_ENCODER_RAD          # rad
    sigma_optical: float = TABLE2_SIGMA_OPTICAL_M_S                     # m/s, along the axis
    sigma_optical_z: float = TABLE2_SIGMA_OPTICAL_M_S                   # m/s, z pseudo-measurement
    sigma_imu: tuple[float, float, float] = TABLE2_SIGMA_IMU_M_S2       # m/s^2
    jerk_psd: tuple[float, ...] = (100.0,) * N_JOINTS                   # rad^2/s^5 (w3)
    optical_sign: float = 1.0                 # +1: the stream's velocity_k is +v of os_k along its axis
    use_encoder: bool = True
    use_optical: bool = True
    use_imu: bool = True
    gate_probability: float = 0.9999          # chi-square gate; 1.0 disables gating
    max_inconsistent_updates: int = 50        # leaky count of encoder NIS beyond the gate -> diverged
    process: str = "jerk"                     # "jerk" | "dynamics" (eq. 7, needs torques)
    dynamics_torque_sigma: tuple[float, ...] = (1.0,) * N_JOINTS  # N m, torque error of eq. 7 per event
    elastic: bool = False                     # link-side deflection states (delta, delta_d)
    compliance: tuple[float, ...] = (0.0,) * N_JOINTS   # rad/(N m), elastic model
    elastic_zeta: float = 0.1                 # damping ratio of the joint springs
    elastic_psd: tuple[float, ...] = (1e-6,) * N_JOINTS  # rad^2/s^3 on delta_d
    imu_bias: bool = False                    # accelerometer bias states
    bias_sigma0: float = 0.05                 # m/s^2, initial bias uncertainty
    bias_psd: float = 1e-6                    # (m/s^2)^2/s, bias random walk
    sigma0_q: float = 1e-3                    # rad, initial uncertainty
    sigma0_qd: float = 1e-2                   # rad/s
    sigma0_qdd: float = 1e-1                  # rad/s^2
    sigma0_delta: float = 1e-4                # rad, about the static deflection
    smoother: str = "none"                    # "none" | "rts"
    optical_frames: tuple[str, ...] = ("os1", "os2")
    imu_frame: str = "imu"

    @property
    def layout(self) -> StateLayout:
        return StateLayout(elastic=self.elastic, imu_bias=self.imu_bias)


@dataclass(frozen=True)
class Measurements:
    """Sensor samples on the reference clock (t_ns int64, increasing per sensor).

    q_encoder (N, 6) rad; qd_encoder (N, 6) rad/s or None (initial rate, linearisation
    points); tau (N, 6) N m joint torques or None (process "dynamics");
    v_optical (No, k) m/s along each optical sensor's axis; f_imu (Ni, 3) m/s^2.
    """

    t_robot_ns: np.ndarray
    q_encoder: np.ndarray
    t_optical_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    v_optical: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    t_imu_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    f_imu: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    qd_encoder: np.ndarray | None = None
    qdd_encoder: np.ndarray | None = None
    tau: np.ndarray | None = None


@dataclass
class EKFResult:
    """Filter output at the robot timestamps.

    x (N, n) state after the encoder update (smoothed with RTS); q_link (N, 6) link-side
    angles; P_link (N, 6, 6) their covariance; nis[sensor] (N,) NaN where that sensor had
    no update in the interval ending at the row; gated[sensor] counts; info summary.
    """

    t_ns: np.ndarray
    x: np.ndarray
    q_link: np.ndarray
    P_link: np.ndarray
    nis: dict[str, np.ndarray]
    gated: dict[str, int]
    updates: dict[str, int]
    info: dict[str, Any]


# --- preparation shared by both back-ends ----------------------------------------------------

@dataclass
class Problem:
    """Everything a back-end needs, as arrays (built by :func:`prepare`)."""

    n: int
    layout: StateLayout
    t_robot: np.ndarray       # (N,) int64 the robot rows' times (the output's)
    ev_t: np.ndarray          # (E,) int64
    ev_kind: np.ndarray       # (E,) int64 sensor id
    ev_idx: np.ndarray        # (E,) index into that sensor's samples
    ev_robot: np.ndarray      # (E,) index of the latest robot sample at or before the event
    z_enc: np.ndarray
    z_opt: np.ndarray         # (No, 2k): (s v_k, 0) pairs as measured
    z_imu: np.ndarray
    R_enc: np.ndarray
    R_opt: np.ndarray
    R_imu: np.ndarray
    gate: np.ndarray          # (3,) chi2 thresholds per sensor (inf: no gating)
    x0: np.ndarray
    P0: np.ndarray
    process: int
    jerk_psd: np.ndarray
    # the dyn_* arrays have N rows with process "dynamics", else one (unused); el_* N rows
    # when elastic, else one; index them with robot_rows()
    dyn_a0: np.ndarray        # (N, 6)   affine offset of the linearised D
    dyn_aq: np.ndarray        # (N, 6, 6)
    dyn_av: np.ndarray        # (N, 6, 6)
    dyn_Q: np.ndarray         # (N, 6, 6) noise of D's qdd: M^-1 diag(sigma_tau^2) M^-T
    el_n0: np.ndarray         # (N, 6) C qd + G at the encoder sample (N m)
    el_m0: np.ndarray         # (N, 6, 6) mass matrix
    el_w2: np.ndarray         # (N, 6) squared joint-spring frequencies
    el_zeta: float
    el_c: np.ndarray          # (6,) compliance rad/(N m)
    el_psd: np.ndarray
    bias_psd: float
    max_rejections: int
    dropped: int              # samples outside the robot stream's span


@lru_cache(maxsize=64)
def _gate(p: float, m: int) -> float:
    """The chi-square gate: the p quantile with m degrees of freedom (inf: no gating)."""
    return np.inf if p >= 1.0 else float(chi2.ppf(p, m))


@lru_cache(maxsize=32)
def _settings_arrays(s: EKFSettings) -> tuple[np.ndarray, ...]:
    """(R_enc, R_opt, R_imu, gate, P0, jerk_psd, el_psd) of the settings, checked once per
    settings (``prepare`` hands out copies). FilterDivergence when a variance is not positive
    and finite in double precision. The elastic model's compliance is checked by ``prepare``.
    """
    layout = s.layout
    k_os = len(s.optical_frames)
    R_opt = np.diag(np.tile([s.sigma_optical**2, s.sigma_optical_z**2], k_os))
    gate = np.array([_gate(s.gate_probability, N_JOINTS), _gate(s.gate_probability, 2 * k_os),
                     _gate(s.gate_probability, 3)])
    if not s.use_encoder:
        gate[SENSOR_ENCODER] = -1.0          # marks "no encoder updates"
    with np.errstate(over="ignore", under="ignore"):
        p0 = np.square(np.concatenate([np.full(6, s.sigma0_q), np.full(6, s.sigma0_qd), np.full(6, s.sigma0_qdd)]))
        if layout.elastic:
            elastic_joint = np.asarray(s.compliance, float) > 0
            sd = np.where(elastic_joint, s.sigma0_delta, 1e-12)
            p0 = np.concatenate([p0, np.square(sd), np.square(np.where(elastic_joint, 10 * sd, 1e-12))])
        if layout.imu_bias:
            p0 = np.concatenate([p0, np.square(np.full(3, s.bias_sigma0))])
        noise = [np.square(np.asarray(v, float)) for v in (s.sigma_encoder, s.sigma_optical, s.sigma_optical_z,
                                                          s.sigma_imu)]
    jerk_psd = np.asarray(s.jerk_psd, float)
    for name, v in (("initial covariance", p0), ("measurement noise", np.concatenate([np.ravel(a) for a in noise])),
                    ("jerk_psd", jerk_psd)):
        if not (np.all(np.isfinite(v)) and np.all(v > 0)):
            raise FilterDivergence(f"the {name} is not positive and finite in double precision")
    return (np.diag(np.asarray(s.sigma_encoder, float) ** 2), R_opt, np.diag(np.asarray(s.sigma_imu, float) ** 2),
            gate, np.diag(p0), jerk_psd, np.asarray(s.elastic_psd, float))


def merge_events(meas: Measurements, settings: EKFSettings) -> tuple[np.ndarray, ...]:
    """Merged (t, kind, idx, robot index) of the samples the filter uses, and how many were dropped.

    Ordered by time, then IMU, optical, encoder at equal times, then sample index; optical and
    IMU samples outside the robot stream's span are dropped (``ekf_compiled.merge_streams``).
    DataError naming the sensor when its timestamps decrease.
    """
    none = np.zeros(0, np.int64)
    # the robot rows define the output even without encoder updates
    streams = [np.asarray(meas.t_robot_ns, np.int64),
               np.asarray(meas.t_optical_ns, np.int64) if settings.use_optical else none,
               np.asarray(meas.t_imu_ns, np.int64) if settings.use_imu else none]
    for kind, t in enumerate(streams):
        if t.ndim != 1:
            raise ValueError(f"{SENSOR_NAMES[kind]} timestamps must be 1-D")
    if streams[SENSOR_ENCODER].size == 0:
        raise FilterDivergence("the robot stream needs at least two samples")
    t, kind, idx, robot, dropped, bad = merge_streams(*streams)
    for k in (SENSOR_ENCODER, SENSOR_OPTICAL, SENSOR_IMU):
        if bad[k] >= 0:
            raise DataError(f"{SENSOR_NAMES[k]} timestamps decrease at sample {bad[k]}",
                            time_s=float(streams[k][bad[k]]) * 1e-9)
    return t, kind, idx, robot, int(dropped)


def prepare(meas: Measurements, kin: RobotKinematics, s: EKFSettings) -> Problem:
    """Check the inputs and build the arrays of the filter problem."""
    layout = s.layout
    n = layout.n
    tr = np.asarray(meas.t_robot_ns, np.int64)
    if tr.size < 2:
        raise FilterDivergence("the robot stream needs at least two samples")
    q = np.asarray(meas.q_encoder, float)
    if q.shape != (tr.size, N_JOINTS):
        raise ValueError(f"q_encoder must have shape ({tr.size}, 6), got {q.shape}")
    qd = np.zeros_like(q) if meas.qd_encoder is None else np.asarray(meas.qd_encoder, float)
    qdd0 = np.zeros(N_JOINTS) if meas.qdd_encoder is None else np.asarray(meas.qdd_encoder, float)[0]
    ev_t, ev_kind, ev_idx, ev_robot, dropped = merge_events(meas, s)

    k_os = len(s.optical_frames)
    v = np.asarray(meas.v_optical, float).reshape(-1, k_os) if len(meas.t_optical_ns) else np.zeros((0, k_os))
    z_opt = np.zeros((v.shape[0], 2 * k_os))
    z_opt[:, 0::2] = v                      # z components stay 0: planar motion pseudo-measurement

    N = tr.size
    process = {"jerk": PROCESS_JERK, "dynamics": PROCESS_DYNAMICS}[s.process]
    # the per-row arrays of a model not in use have one row (never read; see process_matrices)
    Nd = N if process == PROCESS_DYNAMICS else 1
    dyn_a0 = np.zeros((Nd, N_JOINTS))
    dyn_aq = np.zeros((Nd, N_JOINTS, N_JOINTS))
    dyn_av = np.zeros((Nd, N_JOINTS, N_JOINTS))
    dyn_Q = np.zeros((Nd, N_JOINTS, N_JOINTS))
    model = kin.model
    # Pinocchio's workspace only for the models that evaluate the dynamics per row (~20 us)
    data = model.createData() if process == PROCESS_DYNAMICS or layout.elastic else None
    if process == PROCESS_DYNAMICS:
        if meas.tau is None:
            raise ValueError("process 'dynamics' needs joint torques")
        tau = np.asarray(meas.tau, float)
        sig_tau2 = np.square(np.asarray(s.dynamics_torque_sigma, float))
        for k in range(N):
            pin.computeABADerivatives(model, data, q[k], qd[k], tau[k])
            D0 = data.ddq.copy()
            Dq, Dv = data.ddq_dq.copy(), data.ddq_dv.copy()
            # D(q, v) ~= D0 + Dq (q - q0) + Dv (v - v0) = a0 + Dq q + Dv v
            dyn_a0[k] = D0 - Dq @ q[k] - Dv @ qd[k]
            dyn_aq[k], dyn_av[k] = Dq, Dv
            Minv = np.triu(data.Minv) + np.triu(data.Minv, 1).T
            dyn_Q[k] = (Minv * sig_tau2) @ Minv.T
    Ne = N if layout.elastic else 1
    el_n0 = np.zeros((Ne, N_JOINTS))
    el_m0 = np.zeros((Ne, N_JOINTS, N_JOINTS))
    el_w2 = np.ones((Ne, N_JOINTS))
    el_c = np.asarray(s.compliance, float)
    if layout.elastic:
        if el_c.shape != (N_JOINTS,) or (el_c < 0).any() or not (el_c > 0).any():
            raise ValueError("the elastic model needs a non-negative compliance per joint, one positive")
        elastic_joint = el_c > 0
        zero = np.zeros(N_JOINTS)
        for k in range(N):
            el_n0[k] = pin.rnea(model, data, q[k], qd[k], zero)
            el_m0[k] = pin.crba(model, data, q[k])
        # crba fills the upper triangle; then all rows at once (no Python per row)
        el_m0 = np.triu(el_m0) + np.swapaxes(np.triu(el_m0, 1), 1, 2)
        # driving-point frequency of joint j: (M^-1)_jj / c_j (rigid joints: unused)
        el_w2[:, elastic_joint] = (np.diagonal(np.linalg.inv(el_m0), axis1=1, axis2=2)[:, elastic_joint]
                                   / el_c[elastic_joint])

    try:
        cached = _settings_arrays(s)
    except TypeError:   # settings holding a list (unhashable): not cached
        cached = _settings_arrays.__wrapped__(s)
    R_enc, R_opt, R_imu, gate, P0, jerk_psd, el_psd = (a.copy() for a in cached)
    x0 = np.zeros(n)
    x0[0:6] = q[0]
    x0[6:12] = qd[0]
    x0[12:18] = qdd0
    if layout.elastic:
        # start at the quasi-static deflection delta* = -c (n0 + M0 qdd0), at rest
        x0[18:24] = -el_c * (el_n0[0] + el_m0[0] @ qdd0)
    return Problem(
        n=n, layout=layout, t_robot=tr, ev_t=ev_t, ev_kind=ev_kind, ev_idx=ev_idx, ev_robot=ev_robot,
        z_enc=np.ascontiguousarray(q), z_opt=z_opt, z_imu=np.asarray(meas.f_imu, float).reshape(-1, 3),
        R_enc=R_enc, R_opt=R_opt, R_imu=R_imu, gate=gate, x0=x0, P0=P0,
        process=process, jerk_psd=jerk_psd, dyn_a0=dyn_a0, dyn_aq=dyn_aq,
        dyn_av=dyn_av, dyn_Q=dyn_Q, el_n0=el_n0, el_m0=el_m0,
        el_w2=el_w2, el_zeta=float(s.elastic_zeta), el_c=el_c, el_psd=el_psd,
        bias_psd=float(s.bias_psd), max_rejections=int(s.max_inconsistent_updates), dropped=dropped)


def robot_rows(pb: Problem, k_robot: int) -> tuple[int, int]:
    """Rows of the dyn_* and the el_* arrays for robot sample k_robot (0 for a model not in use)."""
    return (k_robot if pb.process == PROCESS_DYNAMICS else 0, k_robot if pb.layout.elastic else 0)


def process_matrices(pb: Problem, dt: float, k_robot: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(Phi, b, Q) of one prediction step of length dt (s) at robot sample k_robot."""
    n = pb.n
    Phi, b, Q = np.empty((n, n)), np.empty(n), np.empty((n, n))
    kd, k = robot_rows(pb, k_robot)
    build_process(dt, n, pb.process, pb.jerk_psd, pb.dyn_a0[kd], pb.dyn_aq[kd], pb.dyn_av[kd],
                  pb.dyn_Q[kd], pb.layout.i_delta, pb.el_n0[k], pb.el_m0[k], pb.el_w2[k],
                  pb.el_zeta, pb.el_c, pb.el_psd, pb.layout.i_bias, pb.bias_psd, Phi, b, Q)
    return Phi, b, Q


def link_matrices(pb: Problem, k_robot: int) -> tuple[np.ndarray, np.ndarray]:
    """(A, a): link-side kinematic state (q, qd, qdd) = A x + a at robot sample k_robot."""
    A, a = np.empty((18, pb.n)), np.empty(18)
    k = robot_rows(pb, k_robot)[1]
    link_map(pb.n, pb.layout.i_delta, pb.el_n0[k], pb.el_m0[k], pb.el_w2[k], pb.el_zeta, pb.el_c, A, a)
    return A, a



@dataclass
class Trace:
    """Per-event record a back-end returns (RTS needs priors and posteriors)."""

    x_post: np.ndarray | None  # (E, n); None from the fast back-end without smoothing
    P_post: np.ndarray | None  # (E, n, n) when smoothing, else None
    x_prior: np.ndarray | None
    P_prior: np.ndarray | None
    P_robot: np.ndarray | None  # (N, n, n) posterior covariance at each robot row (fast: when smoothing)
    x_robot: np.ndarray       # (N, n)
    nis: np.ndarray           # (E,) NaN where no update was attempted
    accepted: np.ndarray      # (E,) bool
    P_link: np.ndarray | None = None   # (N, 6, 6) link-side angle covariance at the robot rows (fast)


def divergence_at(pb: Problem, e: int, what: str) -> FilterDivergence:
    """The FilterDivergence of event ``e``: its sensor, what went wrong, its time and what to check."""
    t = float(pb.ev_t[e]) * 1e-9
    hint = ("the torque model of process 'dynamics' (torque source, friction, torque constants, "
            "dynamics_torque_sigma_nm)" if pb.process == PROCESS_DYNAMICS else
            "the noise settings (sigma_*, jerk_psd)")
    return FilterDivergence(f"the filter diverged at a {SENSOR_NAMES[pb.ev_kind[e]]} event: {what}; "
                            f"check {hint} and the input streams", time_s=t)
