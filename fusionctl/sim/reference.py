"""The simulator's loops as they were written before they were made fast (kept verbatim).

The flexible-joint stepping with numpy on 6-vectors around Pinocchio's ABA, the dense
kinematics with every frame read separately, the controller's RTDE fields (TCP pose and speed,
target moment) by Pinocchio calls per sample, and the raw-file writers formatting value by
value. They produce the same bits and bytes as ``fusionctl.sim.dynamics``,
``fusionctl.sim.campaign`` and ``fusionctl.sim.writers``: tests/stages/test_heldout_fast_paths.py
and tests/stages/test_sim_chain.py check that, and ``fusionctl bench simulate`` times both in the
same run (the speed-up is a same-run ratio). Nothing in the simulator calls this module.
The writers return the bytes instead of writing a file when ``path`` is None.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin
from scipy.spatial.transform import Rotation

from fusionctl import __version__
from fusionctl.core.kinematics import GRAVITY, RobotKinematics
from fusionctl.io.atomic import write_bytes
from fusionctl.sim.controller import CONTROL_RATE_HZ
from fusionctl.sim.dynamics import DENSE_RATE_HZ, DenseKinematics, JointStates
from fusionctl.sim.heldout import GearModel, dahl_step, structural_displacement
from fusionctl.sim.spec import HeldOutConfig
from fusionctl.sim.writers import RTDE_VECTOR_FIELDS, rtde_header


def _out(path: Path | None, data: bytes) -> bytes:
    if path is not None:
        write_bytes(path, data)
    return data


def link_loop_linear(model, data, q0: np.ndarray, drive: np.ndarray, K: np.ndarray, D: np.ndarray,
                     h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ql = np.empty_like(drive)
    vl = np.empty_like(drive)
    al = np.empty_like(drive)
    q = q0
    v = np.zeros(6)
    aba = pin.aba
    for k in range(len(drive)):      # symplectic Euler: v from a(q_k, v_k), then q from the new v
        a = aba(model, data, q, v, drive[k] - K * q - D * v)
        ql[k] = q
        vl[k] = v
        al[k] = a
        v = v + h * a
        q = q + h * v
    return ql, vl, al


def link_loop_gear(model, data, q0: np.ndarray, qo: np.ndarray, vo: np.ndarray, gear: GearModel, D: np.ndarray,
                   h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    n = len(qo)
    ql, vl, al, tau = (np.empty_like(qo) for _ in range(4))
    q = q0
    v = np.zeros(6)
    z = np.zeros(6)
    d_prev = qo[0] - q
    aba = pin.aba
    for k in range(n):
        d = qo[k] - q
        z = dahl_step(z, d - d_prev, gear.hysteresis_sigma)
        d_prev = d
        torque = gear.spring_torque(d) + gear.hysteresis_torque * z + D * (vo[k] - v)
        a = aba(model, data, q, v, torque)
        ql[k], vl[k], al[k], tau[k] = q, v, a, torque
        v = v + h * a
        q = q + h * v
    return ql, vl, al, tau


def dense_kinematics(true_kin: RobotKinematics, states: JointStates,
                     held_out: HeldOutConfig | None = None) -> DenseKinematics:
    """Frame positions, velocities and the IMU's specific force every 0.5 ms (Pinocchio, analytic).

    With ``held_out`` bearing tilt or link bending on, the TCP, SMR and optical sensors are
    displaced by the structure's small rotations under the moments the joints transmit
    (RNEA of the true model at each instant); the IMU's orientation change (1e-5 rad, a
    1e-4 m/s^2 change of its gravity projection, below its noise) is not applied."""
    step = int(states.substeps // (DENSE_RATE_HZ / CONTROL_RATE_HZ))
    q, v, a = states.q_link[::step], states.qd_link[::step], states.qdd_link[::step]
    model, data = true_kin.model, true_kin.data
    f_tool, f_smr, f_imu = (true_kin.frame_id(f) for f in ("tool", "smr", "imu"))
    f_os = [true_kin.frame_id(name) for name in true_kin.optical_names]
    n = len(q)
    tcp = np.empty((n, 3))
    smr = np.empty((n, 3))
    osv = np.empty((len(f_os), n, 3))
    osa = np.empty((len(f_os), n, 3))
    force = np.empty((n, 3))
    rate = np.empty((n, 3))
    LOCAL, LWA = pin.ReferenceFrame.LOCAL, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
    fk, upd, vel, cacc = pin.forwardKinematics, pin.updateFramePlacement, pin.getFrameVelocity, \
        pin.getFrameClassicalAcceleration
    for k in range(n):
        fk(model, data, q[k], v[k], a[k])
        tcp[k] = upd(model, data, f_tool).translation
        smr[k] = upd(model, data, f_smr).translation
        for i, fid in enumerate(f_os):
            osa[i, k] = upd(model, data, fid).rotation[:, 0]
            osv[i, k] = vel(model, data, fid, LWA).linear
        R = upd(model, data, f_imu).rotation
        force[k] = cacc(model, data, f_imu, LOCAL).linear - R.T @ GRAVITY
        rate[k] = vel(model, data, f_imu, LOCAL).angular
    if held_out is None:
        return DenseKinematics(t=states.t[::step], tcp=tcp, smr=smr, os_velocity=osv, os_axis=osa,
                               imu_force=force, imu_rate=rate)
    t = states.t[::step]
    rot = np.empty((n, 3, 3))
    structural = any(x > 0 for x in (*held_out.tilt_stiffness_nm_rad, *held_out.link_bending_ei_nm2))
    n_os = len(f_os)
    origins = np.empty((n, 7, 3))
    axes = np.empty((n, 6, 3))
    moments = np.empty((n, 6, 3))
    os_pos = np.empty((n, n_os, 3))
    flange = true_kin.frame_id("flange")
    rnea = pin.rnea
    for k in range(n):
        if not structural:
            fk(model, data, q[k])
            rot[k] = upd(model, data, f_tool).rotation
            continue
        fk(model, data, q[k])                 # the placements: rnea leaves data.oMi as it was
        rnea(model, data, q[k], v[k], a[k])   # data.f: the joint forces (local frames)
        rot[k] = upd(model, data, f_tool).rotation
        for j in range(6):
            M = data.oMi[j + 1]
            R = M.rotation
            origins[k, j] = M.translation
            axes[k, j] = R[:, 2]
            moments[k, j] = R @ data.f[j + 1].angular
        origins[k, 6] = upd(model, data, flange).translation
        for i, fid in enumerate(f_os):
            os_pos[k, i] = upd(model, data, fid).translation
    if structural:
        pts = np.concatenate([tcp[:, None], smr[:, None], os_pos], axis=1)
        d = structural_displacement(origins, axes, moments, held_out, pts)
        tcp = tcp + d[:, 0]
        smr = smr + d[:, 1]
        for i in range(n_os):
            osv[i] += np.gradient(d[:, 2 + i], t, axis=0)
    return DenseKinematics(t=t, tcp=tcp, smr=smr, os_velocity=osv, os_axis=osa,
                           imu_force=force, imu_rate=rate, tool_rot=rot)


def _rtde_controller_fields(ctrl_kin, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(pose x y z rx ry rz, speed vx vy vz wx wy wz) of the TCP as the controller reports them."""
    model, data = ctrl_kin.model, ctrl_kin.data
    fid = ctrl_kin.frame_id("tool")
    n = len(q)
    pos = np.empty((n, 3))
    rot = np.empty((n, 3, 3))
    speed = np.empty((n, 6))
    lwa = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
    for k in range(n):
        J = pin.computeFrameJacobian(model, data, q[k], fid, lwa)   # also updates the placements
        M = pin.updateFramePlacement(model, data, fid)
        pos[k] = M.translation
        rot[k] = M.rotation
        speed[k] = J @ qd[k]
    rotvec = Rotation.from_matrix(rot).as_rotvec()   # UR convention: axis * angle, angle in [0, pi]
    return np.hstack([pos, rotvec]), speed


def _target_moment(ctrl_kin, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
    model, data = ctrl_kin.model, ctrl_kin.data
    return np.array([pin.rnea(model, data, q[k], qd[k], qdd[k]) for k in range(len(q))])


def controller_fields(ctrl_kin, tq: np.ndarray, tqd: np.ndarray, tqdd: np.ndarray, actual_q: np.ndarray,
                      actual_qd: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``fusionctl.sim.campaign._controller_fields`` as per-sample Pinocchio calls."""
    moment = _target_moment(ctrl_kin, tq, tqd, tqdd)
    actual_pose, actual_speed = _rtde_controller_fields(ctrl_kin, actual_q, actual_qd)
    target_pose, _ = _rtde_controller_fields(ctrl_kin, tq, tqd)
    return moment, actual_pose, actual_speed, target_pose


def _rows(columns: list[list[str]], sep: str, end: str) -> bytes:
    return "".join(sep.join(row) + end for row in zip(*columns)).encode("ascii")


def write_rtde(path: Path, timestamps: list[float], fields: dict[str, np.ndarray]) -> None:
    """The official client's CSV: ``fields[name]`` is (N, 6) for every RTDE_VECTOR_FIELDS name."""
    cols: list[list[str]] = [[repr(t) for t in timestamps]]
    for name in RTDE_VECTOR_FIELDS:
        arr = fields[name]
        for i in range(6):
            cols.append([repr(x) for x in arr[:, i].tolist()])
    head = " ".join(rtde_header()) + "\r\r\n"
    return _out(path, head.encode("ascii") + _rows(cols, " ", "\r\r\n"))


def write_xsens(path: Path, packet_counter: np.ndarray, sample_time_fine: np.ndarray, acc: np.ndarray,
                gyr: np.ndarray, *, rate_hz: float) -> None:
    """An MT Manager 4.x export (old header with the update rate)."""
    head = ("// Start Time: Unknown\n"
            f"// Update Rate: {rate_hz:.1f}Hz\n"
            "// Filter Profile: general (39.1)\n"
            "// Firmware Version: 1.8.2\n"
            "PacketCounter\tSampleTimeFine\tAcc_X\tAcc_Y\tAcc_Z\tGyr_X\tGyr_Y\tGyr_Z\n")
    cols = [[f"{int(p):05d}" for p in packet_counter], [str(int(s)) for s in sample_time_fine]]
    for arr in (acc, gyr):
        for i in range(3):
            cols.append([f"{x:.6f}" for x in arr[:, i].tolist()])
    return _out(path, head.encode("ascii") + _rows(cols, "\t", "\n"))


def write_optical(path: Path, t_stamp: np.ndarray, distance_um: np.ndarray, *, rate_hz: float,
                  names: tuple[str, ...]) -> None:
    """The DAQ export of the optical sensors (format in the module docstring)."""
    head = (f"# device: {len(names)} x SICK Speetec 1D on a DAQ (simulated by fusionctl {__version__})\n"
            f"# rate_hz: {rate_hz:g}\n"
            "# time_s: DAQ clock [s]\n"
            + "".join(f"# distance{k + 1}_um: relative distance of sensor {k + 1} (frame {n}) since the first "
                      f"sample [um], positive along +x of {n}\n" for k, n in enumerate(names))
            + "time_s," + ",".join(f"distance{k + 1}_um" for k in range(len(names))) + "\n")
    cols = [[f"{t:.6f}" for t in t_stamp.tolist()]]
    for k in range(distance_um.shape[1]):
        cols.append([str(int(v)) for v in distance_um[:, k].tolist()])
    return _out(path, head.encode("ascii") + _rows(cols, ",", "\n"))


def write_tracker(path: Path, t_dev: np.ndarray, xyz_m: np.ndarray, *, rate_hz: float) -> None:
    """The tracker's timed export (format in the module docstring); NaN rows become empty fields."""
    head = (f"# device: Hexagon AT930 laser tracker (simulated by fusionctl {__version__})\n"
            f"# rate_hz: {rate_hz:g}\n"
            "# frame: tracker; point: SMR centre; units: s, mm; empty X/Y/Z = beam lost\n"
            "Time [s];X [mm];Y [mm];Z [mm]\n")
    mm = xyz_m * 1e3
    lines = []
    for t, (x, y, z) in zip(t_dev.tolist(), mm.tolist()):
        if x != x:   # NaN: dropout
            lines.append(f"{t:.6f};;;\n")
        else:
            lines.append(f"{t:.6f};{x:.4f};{y:.4f};{z:.4f}\n")
    return _out(path, head.encode("ascii") + "".join(lines).encode("ascii"))
