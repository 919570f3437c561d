"""Synthetic multi-rate sensor data of a (possibly elastic) arm, for tests and benchmarks.

The motor side follows a smooth planar TCP loop in base xy (fixed tool orientation, by
IK), starting at rest. With ``compliance`` the link
side is a two-mass flexible joint, integrated by RK4 on Pinocchio's ABA (tool mass
included):

    M(q_l) q_l'' + C(q_l, q_l') q_l' + G(q_l) = K (q_m - q_l) + D (q_m' - q_l'),
    K = 1/compliance,  D_j = 2 zeta sqrt(K_j M_jj(q0)),

from static equilibrium. Joint torques: the inverse dynamics of the motion (rigid) or the
torque the joint spring transmits (elastic). Sensors (Table 2 noise by default): encoders = q_m at 500 Hz,
optical = velocity of os_k along its axis (LOCAL frame x) at 490 Hz, IMU = specific force
at 100 Hz (+ bias). Samples are exact model values plus white noise: the maths a filter
is checked against, not the simulator product (fusionctl.sim). No file I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from fusionctl.core.filters.ekf_problem import Measurements
from fusionctl.core.filters.ekf_models import (
    TABLE2_SIGMA_ENCODER_RAD, TABLE2_SIGMA_IMU_M_S2, TABLE2_SIGMA_OPTICAL_M_S,
)
from fusionctl.core.ik import solve_ik_path
from fusionctl.core.kinematics import FRAMES_LOCAL, RobotKinematics
from fusionctl.core.robot import N_JOINTS

Q0 = np.array([0.0, -1.9, 1.9, -1.57, -1.57, 0.0])  # tool pointing down, arm bent


@dataclass(frozen=True)
class SyntheticTruth:
    t_ns: np.ndarray       # robot timestamps
    q_link: np.ndarray     # (N, 6) true link-side angles
    q_motor: np.ndarray    # (N, 6)
    tcp: np.ndarray        # (N, 3) true TCP in base, m


def _tcp_path(t: np.ndarray, amp_m: float, w: float) -> np.ndarray:
    """Planar TCP offsets (N, 3) from the start, at rest at t = 0: a smooth loop in base xy."""
    x = amp_m * (1.0 - np.cos(w * t))
    y = 0.6 * amp_m * (1.0 - np.cos(2.0 * w * t)) - 0.4 * amp_m * (1.0 - np.cos(w * t))
    return np.column_stack([x, y, np.zeros_like(t)])


def _ik_path(kin: RobotKinematics, q0: np.ndarray, t: np.ndarray, amp_m: float, w: float) -> np.ndarray:
    """Joint angles that put the tool on the planar path with the start orientation."""
    T0 = kin.pose(q0, "tool")
    return solve_ik_path(kin, T0[:3, 3] + _tcp_path(t, amp_m, w), T0[:3, :3], q0)


def synthetic_run(kin: RobotKinematics, *, duration_s: float = 2.0, seed: int = 0,
                  amplitude_m: float = 0.03, compliance: np.ndarray | None = None,
                  zeta: float = 0.05, imu_bias: tuple[float, float, float] = (0.0, 0.0, 0.0),
                  optical_frames: tuple[str, ...] = ("os1", "os2"), noise_scale: float = 1.0,
                  t0_ns: int = 1_000_000_000) -> tuple[Measurements, SyntheticTruth]:
    """Noisy encoder/optical/IMU samples of one synthetic motion, and its truth at 500 Hz."""
    rng = np.random.default_rng(seed)
    w = 2 * np.pi / max(duration_s, 1e-3)
    q0 = Q0.copy()
    model, data = kin.model, kin.model.createData()

    # motor side on a fine grid by IK of the planar path; rates by central differences
    h = 2.5e-4
    t_grid = np.arange(-2 * h, duration_s + 0.02, h / 2)
    q_fine = _ik_path(kin, q0, np.maximum(t_grid, 0.0), amplitude_m, w)
    qd_fine = np.gradient(q_fine, h / 2, axis=0)
    qdd_fine = np.gradient(qd_fine, h / 2, axis=0)
    keep = slice(4, None)
    t_half, qmh, qdmh = t_grid[keep], q_fine[keep], qd_fine[keep]
    t_grid, qm, qdm, qddm = t_half[::2], qmh[::2], qdmh[::2], qdd_fine[keep][::2]
    if compliance is None:
        ql, qdl, qddl = qm, qdm, qddm
        tau_grid = np.array([pin.rnea(model, data, qm[i], qdm[i], qddm[i]) for i in range(t_grid.size)])
    else:
        c = np.asarray(compliance, float)
        K = 1.0 / c
        M0 = pin.crba(model, data, q0)
        D = 2 * zeta * np.sqrt(K * np.diag(M0))
        # static equilibrium: K (q_m - q_l) = G(q_l)
        y = q0.copy()
        for _ in range(5):
            y = q0 - c * pin.computeGeneralizedGravity(model, data, y)
        state = np.concatenate([y, np.zeros(N_JOINTS)])

        def f(s, qm_, qdm_):
            tau = K * (qm_ - s[:6]) + D * (qdm_ - s[6:])
            return np.concatenate([s[6:], pin.aba(model, data, s[:6], s[6:], tau)])

        ql = np.empty_like(qm)
        qdl = np.empty_like(qm)
        qddl = np.empty_like(qm)
        tau_grid = np.empty_like(qm)
        for i in range(t_grid.size):
            ql[i], qdl[i] = state[:6], state[6:]
            tau_grid[i] = K * (qm[i] - state[:6]) + D * (qdm[i] - state[6:])
            qddl[i] = f(state, qm[i], qdm[i])[6:]
            if i + 1 == t_grid.size:
                break
            j = 2 * i  # RK4 with the motor at t, t + h/2, t + h
            k1 = f(state, qmh[j], qdmh[j])
            k2 = f(state + 0.5 * h * k1, qmh[j + 1], qdmh[j + 1])
            k3 = f(state + 0.5 * h * k2, qmh[j + 1], qdmh[j + 1])
            k4 = f(state + h * k3, qmh[j + 2], qdmh[j + 2])
            state = state + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

    def at(t_s: np.ndarray):
        """Link state at arbitrary times: cubic Hermite on (q, qd), linear on qdd."""
        i = np.clip((t_s / h).astype(int), 0, t_grid.size - 2)
        u = ((t_s - t_grid[i]) / h)[:, None]
        h00, h10, h01, h11 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u, -2 * u**3 + 3 * u**2, u**3 - u**2
        q = h00 * ql[i] + h10 * h * qdl[i] + h01 * ql[i + 1] + h11 * h * qdl[i + 1]
        dh00, dh10, dh01, dh11 = (6 * u**2 - 6 * u) / h, 3 * u**2 - 4 * u + 1, (-6 * u**2 + 6 * u) / h, 3 * u**2 - 2 * u
        qd = dh00 * ql[i] + dh10 * qdl[i] + dh01 * ql[i + 1] + dh11 * qdl[i + 1]
        qdd = (1 - u) * qddl[i] + u * qddl[i + 1]
        return q, qd, qdd

    t_rob = np.arange(0.0, duration_s, 1 / 500.0)
    t_opt = np.arange(0.7e-3, duration_s, 1 / 490.0)
    t_imu = np.arange(1.3e-3, duration_s, 1 / 100.0)
    ql_r, _, _ = at(t_rob)
    ir = np.round(t_rob / h).astype(int)
    qm_r, qdm_r, qddm_r = qm[ir], qdm[ir], qddm[ir]
    enc = qm_r + noise_scale * rng.normal(0.0, TABLE2_SIGMA_ENCODER_RAD, qm_r.shape)

    qo, qdo, _ = at(t_opt)
    v = np.empty((t_opt.size, len(optical_frames)))
    for k, name in enumerate(optical_frames):
        for r in range(t_opt.size):
            v[r, k] = kin.velocity(qo[r], qdo[r], name, FRAMES_LOCAL)[0]
    v += noise_scale * rng.normal(0.0, TABLE2_SIGMA_OPTICAL_M_S, v.shape)

    qi, qdi, qddi = at(t_imu)
    f = np.array([kin.specific_force(qi[r], qdi[r], qddi[r], "imu") for r in range(t_imu.size)])
    f += np.asarray(imu_bias) + noise_scale * rng.normal(0.0, TABLE2_SIGMA_IMU_M_S2, f.shape)

    ns = lambda t: (t0_ns + np.round(t * 1e9)).astype(np.int64)  # noqa: E731
    meas = Measurements(t_robot_ns=ns(t_rob), q_encoder=enc, qd_encoder=qdm_r, qdd_encoder=qddm_r, tau=tau_grid[ir],
                        t_optical_ns=ns(t_opt), v_optical=v, t_imu_ns=ns(t_imu), f_imu=f)
    truth = SyntheticTruth(t_ns=ns(t_rob), q_link=ql_r, q_motor=qm_r, tcp=kin.positions(ql_r, "tool"))
    return meas, truth
