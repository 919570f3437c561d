"""Joint servo and elastic joints: from the controller's target_q to where the links really are.

Motor side (per joint, ServoConfig): a position loop with velocity feed-forward,

    q_m'' = w^2 (q_r - q_m) + 2 zeta w (q_r' - q_m'),   q_r(t) = target_q(t - delay),

so the tracking error e = q_r - q_m obeys e'' + 2 zeta w e' + w^2 e = q_r'': it lags while the
joint accelerates and overshoots when it stops (the corners). The motor is stiff under its
servo, so the load does not feed back onto q_m (a rigid-servo assumption, stated).

Link side (JointConfig), the two-mass flexible joint of Spong (1987):

    M(q_l) q_l'' + C(q_l, q_l') q_l' + G(q_l) = K (q_m - q_l) + D (q_m' - q_l'),

integrated with Pinocchio's ABA (compiled with its bits: ``fusionctl.sim.stepping``) on the
TRUE model (tool mass included) by symplectic Euler at >= 2 kHz, starting from static
equilibrium K (q_m - q_l) = G(q_l) (gravity deflection). The encoders measure q_m; q_m - q_l
is the deflection they do not see.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import linalg, signal
from scipy.interpolate import CubicSpline

from fusionctl.core.kinematics import GRAVITY, RobotKinematics
import fusionctl.sim.chain as chain
import fusionctl.sim.stepping as stepping
from fusionctl.sim.controller import CONTROL_RATE_HZ
from fusionctl.sim.heldout import GearModel, structural_displacement
from fusionctl.sim.spec import HeldOutConfig, JointConfig, ServoConfig

DENSE_RATE_HZ = 2000.0   # rate of the sensor-side kinematics (the MTi's internal sampling)


@dataclass(frozen=True)
class JointStates:
    """Motor and link states on the integration grid (world time ``t``, s)."""

    t: np.ndarray
    q_motor: np.ndarray
    qd_motor: np.ndarray
    q_link: np.ndarray
    qd_link: np.ndarray
    qdd_link: np.ndarray
    tau_joint: np.ndarray    # K (q_m - q_l) + D (q_m' - q_l'): the torque the gear transmits
    substeps: int            # integration steps per 500 Hz control period
    stiffness: np.ndarray
    damping: np.ndarray


def substeps_for(kin: RobotKinematics, q0: np.ndarray, cfg: JointConfig) -> int:
    """Integration steps per control period: a multiple of 4 (dense grid at 2 kHz) with
    omega_max * h <= 1 unless a rate is given. Symplectic Euler is stable for omega h < 2; at
    omega h = 1 the highest mode (the tool turning on wrist 3, about 400 Hz) runs 4.7 % fast,
    while the arm modes below 100 Hz that move the TCP are within 0.1 %."""
    if cfg.integration_rate_hz > 0:
        n = int(np.ceil(cfg.integration_rate_hz / CONTROL_RATE_HZ))
    else:
        M = kin.mass_matrix(q0)
        w_max = float(np.sqrt(np.max(np.real(linalg.eigvals(np.diag(cfg.stiffness_nm_rad), M)))))
        n = int(np.ceil(w_max / CONTROL_RATE_HZ))
    per_dense = int(DENSE_RATE_HZ / CONTROL_RATE_HZ)
    return max(per_dense, int(np.ceil(n / per_dense)) * per_dense)


def servo_response(t_ctrl: np.ndarray, q_cmd: np.ndarray, t_fine: np.ndarray, cfg: ServoConfig
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Motor angles and rates on ``t_fine`` tracking ``q_cmd`` (given on ``t_ctrl``)."""
    spline = CubicSpline(t_ctrl, q_cmd, axis=0, bc_type="clamped")
    tr = np.clip(t_fine - cfg.delay_s, t_ctrl[0], t_ctrl[-1])
    q_r = spline(tr) - q_cmd[0]
    qd_r = spline(tr, 1)
    w = 2 * np.pi * cfg.bandwidth_hz
    z = cfg.damping_ratio
    h = float(t_fine[1] - t_fine[0])
    # state x = (q_m, q_m'); input u = (q_r, q_r'); exact zero-order-hold discretisation
    A = np.array([[0.0, 1.0], [-w * w, -2 * z * w]])
    B = np.array([[0.0, 0.0], [w * w, 2 * z * w]])
    Ad, Bd, *_ = signal.cont2discrete((A, B, np.eye(2), np.zeros((2, 2))), h, method="zoh")
    # input held at the mid-step average: second-order accurate for the smooth reference
    u_q = np.vstack([0.5 * (q_r[1:] + q_r[:-1]), q_r[-1:]])
    u_v = np.vstack([0.5 * (qd_r[1:] + qd_r[:-1]), qd_r[-1:]])
    out = []
    for row in (0, 1):   # y_k = C x_k, x_(k+1) = Ad x_k + Bd u_k, from rest: two linear filters
        C = np.eye(2)[row:row + 1]
        y = np.zeros_like(u_q)
        for col, u in ((0, u_q), (1, u_v)):
            num, den = signal.ss2tf(Ad, Bd, C, np.zeros((1, 2)), input=col)
            y += signal.lfilter(num[0], den, u, axis=0)
        out.append(y)
    qm, vm = out
    return qm + q_cmd[0], vm


def static_equilibrium(kin: RobotKinematics, q_motor: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Link angles with K (q_m - q_l) = G(q_l) (fixed point; converges as G' << K)."""
    q = q_motor.copy()
    for _ in range(30):
        q_new = q_motor - kin.gravity_torque(q) / K
        if np.max(np.abs(q_new - q)) < 1e-15:
            break
        q = q_new
    return q


def joint_damping(kin: RobotKinematics, q0: np.ndarray, cfg: JointConfig) -> np.ndarray:
    """D_i = 2 zeta sqrt(K_i M_ii(q0)) (N m s/rad)."""
    M = kin.mass_matrix(q0)
    return 2 * cfg.damping_ratio * np.sqrt(np.asarray(cfg.stiffness_nm_rad) * np.diag(M))


def simulate_joints(true_kin: RobotKinematics, t_ctrl: np.ndarray, q_cmd: np.ndarray, servo: ServoConfig,
                    joints: JointConfig, gear: GearModel | None = None, *, loops: Any = None) -> JointStates:
    """Servo + flexible-joint dynamics over the command's span; ``gear`` (held-out physics)
    replaces the linear spring by the harmonic drive's (three-slope stiffness, hysteresis,
    transmission error). ``loops``: a namespace with ``link_loop_linear``/``link_loop_gear`` to step
    with instead of this module's (``fusionctl.sim.reference``: the numpy loops these replaced,
    the same bits, slower; for tests and the benchmark's same-run baseline)."""
    n_sub = substeps_for(true_kin, q_cmd[0], joints)
    h = 1.0 / (CONTROL_RATE_HZ * n_sub)
    n = (len(t_ctrl) - 1) * n_sub + 1
    t = t_ctrl[0] + np.arange(n) * h
    qm, vm = servo_response(t_ctrl, q_cmd, t, servo)
    K = np.asarray(joints.stiffness_nm_rad, dtype=float)
    D = joint_damping(true_kin, q_cmd[0], joints)
    if gear is not None:
        return _simulate_gear(true_kin, t, qm, vm, K, D, gear, n_sub, h, loops)
    q0 = static_equilibrium(true_kin, qm[0], K)
    drive = K * qm + D * vm          # the motor-side part of the spring-damper torque, vectorised
    loop = link_loop_linear if loops is None else loops.link_loop_linear
    ql, vl, al = loop(true_kin.model, true_kin.data, q0, drive, K, D, h)
    tau_joint = K * (qm - ql) + D * (vm - vl)
    # v_k of symplectic Euler belongs half a step before q_k; the central difference
    # (q_{k+1} - q_{k-1}) / 2h = v_k + h a_k / 2 is the velocity at q_k (the optical sensors
    # integrate it: without this they lagged the true motion by h/2 = 0.125 ms)
    return JointStates(t=t, q_motor=qm, qd_motor=vm, q_link=ql, qd_link=vl + 0.5 * h * al, qdd_link=al,
                       tau_joint=tau_joint,
                       substeps=n_sub, stiffness=K, damping=D)


def link_loop_linear(model, data, q0: np.ndarray, drive: np.ndarray, K: np.ndarray, D: np.ndarray,
                     h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Symplectic Euler of M(q) q'' + C q' + G = drive - K q - D q' from (q0, 0): v from
    a(q_k, v_k), then q from the new v. (q_l, v_l, a_l) on every step. All steps in one compiled
    call (``fusionctl.sim.stepping``: Pinocchio's ABA, bit for bit, and the arithmetic around
    it); ``data`` is not used (the interface of ``fusionctl.sim.reference``'s loop)."""
    n = len(drive)
    out = np.empty((3, n, 6))
    state = np.zeros((3, 6))                 # rows q, v, tau: updated in place by the compiled loop
    state[0] = q0
    drive = np.ascontiguousarray(drive, dtype=float)
    KD = np.ascontiguousarray(np.vstack([K, D]), dtype=float)
    stepping.linear_loop(h, drive, KD, state, out, *stepping.chain_dynamics(model), *stepping.aba_work(6))
    ql, vl, al = out
    return ql, vl, al


def link_loop_gear(model, data, q0: np.ndarray, qo: np.ndarray, vo: np.ndarray, gear: GearModel, D: np.ndarray,
                   h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The same through the harmonic drive: per step d = q_o - q_l, z = dahl_step(z, d - d_prev),
    torque = spring(d) + T_h z + D (v_o - v), a = ABA, then symplectic Euler; all steps in one
    compiled call. (q_l, v_l, a_l, torque) on every step."""
    n = len(qo)
    drive = np.ascontiguousarray(np.stack([qo, vo]), dtype=float)   # q_o, v_o
    state = np.zeros((5, 6))                 # rows q, v, z, d_prev, torque: updated in place
    state[0] = q0
    state[3] = drive[0, 0] - state[0]
    P = np.ascontiguousarray(np.vstack([gear.K1, gear.K2, gear.K3, gear.T1, gear.T2, gear.d1, gear.d2,
                                        gear.hysteresis_torque, D]), dtype=float)
    out = np.empty((4, n, 6))
    stepping.gear_loop(h, drive, state, P, float(gear.hysteresis_sigma), out, *stepping.chain_dynamics(model),
                       *stepping.aba_work(6))
    ql, vl, al, tau = out
    return ql, vl, al, tau


def _simulate_gear(true_kin: RobotKinematics, t: np.ndarray, qm: np.ndarray, vm: np.ndarray, K: np.ndarray,
                   D: np.ndarray, gear: GearModel, n_sub: int, h: float, loops: Any = None) -> JointStates:
    """The link dynamics through a harmonic drive: tau = spring(d) + T_h z + D d', with
    d = q_m + TE(q_m) - q_l (the gear's output angle minus the link's), z the Dahl state."""
    te, ted = gear.transmission_error(qm, vm)
    qo, vo = qm + te, vm + ted              # the gear's output side before the elasticity
    q = qo[0].copy()
    for _ in range(50):                     # static equilibrium: spring(q_o - q_l) = G(q_l), z = 0
        q_new = qo[0] - gear.deflection(true_kin.gravity_torque(q))
        if np.max(np.abs(q_new - q)) < 1e-15:
            break
        q = q_new
    loop = link_loop_gear if loops is None else loops.link_loop_gear
    ql, vl, al, tau = loop(true_kin.model, true_kin.data, q, qo, vo, gear, D, h)
    return JointStates(t=t, q_motor=qm, qd_motor=vm, q_link=ql, qd_link=vl + 0.5 * h * al, qdd_link=al,
                       tau_joint=tau, substeps=n_sub, stiffness=K, damping=D)


@dataclass(frozen=True)
class DenseKinematics:
    """What the sensing unit experiences, on the 2 kHz grid (world time ``t``), true model."""

    t: np.ndarray
    tcp: np.ndarray            # (N, 3) TCP position in base
    smr: np.ndarray            # (N, 3) SMR centre in base
    os_velocity: np.ndarray    # (k, N, 3) velocity of optical sensor k's origin in base
    os_axis: np.ndarray        # (k, N, 3) its measuring axis in base
    imu_force: np.ndarray      # (N, 3) specific force in the IMU frame (m/s^2)
    imu_rate: np.ndarray       # (N, 3) angular velocity of the IMU frame in the IMU frame (rad/s)
    tool_rot: np.ndarray | None = None   # (N, 3, 3) tool orientation in base (held-out: SMR centring)


def batched_matvec(R: np.ndarray, x: np.ndarray, *, fortran: bool) -> np.ndarray:
    """``R[k] @ x[k]`` for stacks of small matrices, each item laid out in memory as the per-sample
    product had it (``fortran``: column-major, as Pinocchio hands out rotations; else row-major,
    e.g. their transposes), so numpy takes the same BLAS kernel and the bits are the per-sample
    loop's."""
    if fortran:
        R = np.swapaxes(np.ascontiguousarray(np.swapaxes(R, -1, -2)), -1, -2)
    else:
        R = np.ascontiguousarray(R)
    if x.ndim == 1:
        return np.matmul(R, x)
    return np.matmul(R, x[..., None])[..., 0]


def dense_kinematics(true_kin: RobotKinematics, states: JointStates,
                     held_out: HeldOutConfig | None = None) -> DenseKinematics:
    """Frame positions, velocities and the IMU's specific force every 0.5 ms (Pinocchio, analytic).

    With ``held_out`` bearing tilt or link bending on, the TCP, SMR and optical sensors are
    displaced by the structure's small rotations under the moments the joints transmit
    (RNEA of the true model at each instant); the IMU's orientation change (1e-5 rad, a
    1e-4 m/s^2 change of its gravity projection, below its noise) is not applied.

    Cost: Pinocchio has no batch API for these, and reading its results back one value at a
    time cost about ten times its own computation: ``fusionctl.sim.chain`` computes the same
    placements, frame velocities and accelerations and RNEA's joint forces for all samples in
    one compiled call, bit for bit. The small products (R^T g, the joint moments R f) are
    batched numpy, item layouts kept (``batched_matvec``). The structural model takes each
    sample's joint placements and joint forces at that sample's own state."""
    step = int(states.substeps // (DENSE_RATE_HZ / CONTROL_RATE_HZ))
    q, v, a = states.q_link[::step], states.qd_link[::step], states.qdd_link[::step]
    model = true_kin.model
    f_tool, f_smr, f_imu = (true_kin.frame_id(f) for f in ("tool", "smr", "imu"))
    f_os = [true_kin.frame_id(name) for name in true_kin.optical_names]
    n_os = len(f_os)
    structural = held_out is not None and any(
        x > 0 for x in (*held_out.tilt_stiffness_nm_rad, *held_out.link_bending_ei_nm2))
    # one compiled pass for all samples: Pinocchio's forwardKinematics(q, v, a) and frame
    # getters, bit for bit (fusionctl.sim.chain), instead of reading each value back per sample
    fk = chain.chain_kinematics(model, q, v, a, [true_kin.frame_id("flange"), f_tool, f_smr, f_imu, *f_os],
                                forces=structural)
    H_tool = np.ascontiguousarray(fk.frames[:, 1])
    smr = np.ascontiguousarray(fk.frames[:, 2, :3, 3])
    R_imu = np.ascontiguousarray(fk.frames[:, 3, :3, :3])
    H_os = np.ascontiguousarray(np.swapaxes(fk.frames[:, 4:], 0, 1))
    osv = np.ascontiguousarray(np.swapaxes(fk.lwa_linear[:, 4:], 0, 1))
    acc = np.ascontiguousarray(fk.local_classical[:, 3])
    rate = np.ascontiguousarray(fk.local_velocity[:, 3, 3:])
    # R^T g per sample (R^T of a column-major R is row-major)
    force = acc - batched_matvec(np.swapaxes(R_imu, -1, -2), GRAVITY, fortran=False)
    tcp = H_tool[:, :3, 3].copy()
    osa = np.ascontiguousarray(H_os[:, :, :3, 0])
    if held_out is None:
        return DenseKinematics(t=states.t[::step], tcp=tcp, smr=smr, os_velocity=osv, os_axis=osa,
                               imu_force=force, imu_rate=rate)
    t = states.t[::step]
    if not structural:
        return DenseKinematics(t=t, tcp=tcp, smr=smr, os_velocity=osv, os_axis=osa, imu_force=force,
                               imu_rate=rate, tool_rot=np.ascontiguousarray(H_tool[:, :3, :3]))
    H_joint = np.concatenate([fk.joints, fk.frames[:, :1]], axis=1)   # joints 1-6 and the flange
    f_joint = np.ascontiguousarray(fk.joint_forces[:, :, 3:])   # RNEA's joint moments (local frames)
    rot = np.ascontiguousarray(H_tool[:, :3, :3])
    origins = np.ascontiguousarray(H_joint[:, :, :3, 3])
    axes = np.ascontiguousarray(H_joint[:, :6, :3, 2])
    moments = batched_matvec(H_joint[:, :6, :3, :3], f_joint, fortran=True)
    os_pos = np.ascontiguousarray(np.swapaxes(H_os[:, :, :3, 3], 0, 1))
    pts = np.concatenate([tcp[:, None], smr[:, None], os_pos], axis=1)
    d = structural_displacement(origins, axes, moments, held_out, pts)
    tcp = tcp + d[:, 0]
    smr = smr + d[:, 1]
    for i in range(n_os):
        osv[i] += np.gradient(d[:, 2 + i], t, axis=0)
    return DenseKinematics(t=t, tcp=tcp, smr=smr, os_velocity=osv, os_axis=osa,
                           imu_force=force, imu_rate=rate, tool_rot=rot)
