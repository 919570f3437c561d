"""The robot controller: plans the commanded path in its own (calibrated) model.

Planar paths: the TCP path of ``fusionctl.core.paths`` at 500 Hz, fixed orientation, turned
into joint targets by damped-least-squares IK on the controller model (warm-started along
the path). Calibration path: static poses solved by IK and joined by joint-space moves
(moveJ: straight lines in joint space with a jerk-limited S-curve whose limits keep the TCP
below the feed and the joints below their moveJ limits), with a dwell at each pose.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fusionctl.core import ik
from fusionctl.core import paths as P
from fusionctl.core.kinematics import RobotKinematics
from fusionctl.core.robot import rpy_matrix
from fusionctl.errors import ConfigError, SimulationError
from fusionctl.sim.spec import RunSpec, SimulateSpec

CONTROL_RATE_HZ = 500.0   # UR e-Series control and RTDE rate


@dataclass(frozen=True)
class Command:
    """The controller's targets on its 500 Hz grid (world time ``t`` from 0, s)."""

    t: np.ndarray
    q: np.ndarray            # target_q (N, 6)
    qd: np.ndarray
    qdd: np.ndarray
    tcp: np.ndarray          # commanded TCP position in base (N, 3), = FK_controller(target_q)
    segment: np.ndarray      # -1 at rest, 0 run-in, k figure segment k (calibration: move k)
    pose_id: np.ndarray      # calibration: number k of the pose Ck the robot rests at, else -1
    waypoints_m: dict[str, list[float]]
    segment_labels: tuple[str, ...]
    motion_start_s: float
    motion_end_s: float
    poses: list[list[list[float]]] = field(default_factory=list)   # calibration poses (4x4, base)


class IKError(SimulationError):
    """The controller model cannot reach a commanded pose."""


def solve_ik(kin: RobotKinematics, T_target: np.ndarray, q0: np.ndarray, *, frame: str = "tool") -> np.ndarray:
    """Joint angles putting ``frame`` at ``T_target`` (4x4) in the controller model
    (``fusionctl.core.ik.solve_ik``); IKError telling the user what to change when it fails."""
    try:
        return ik.solve_ik(kin, T_target, q0, frame=frame)
    except ik.IKFailure as exc:
        if exc.singular:
            raise IKError(f"the controller model is singular at q = {np.round(exc.q, 4).tolist()} rad; "
                          "move [simulate.path] centre_m away from the workspace boundary.") from None
        raise IKError(f"the controller model cannot reach the pose at {np.round(exc.position, 4).tolist()} m "
                      "(inverse kinematics did not converge); move [simulate.path] centre_m inside the "
                      "workspace.") from None


def _derivatives(q: np.ndarray, rate: float) -> tuple[np.ndarray, np.ndarray]:
    qd = np.gradient(q, 1.0 / rate, axis=0)
    qdd = np.gradient(qd, 1.0 / rate, axis=0)
    qd[0] = qd[-1] = 0.0
    qdd[0] = qdd[-1] = 0.0
    return qd, qdd


def command_planar(spec: SimulateSpec, run: RunSpec, ctrl: RobotKinematics, pre_s: float, post_s: float) -> Command:
    """Targets of a planar path (triangle, circle, iso) with ``pre_s``/``post_s`` extra rest."""
    pc = spec.path
    geom = P.path_geometry(run.path)
    plan = P.plan_planar(geom, feed_m_s=run.feed_mm_s * 1e-3, a_max=pc.acceleration_m_s2, j_max=pc.jerk_m_s3,
                         centre_m=pc.centre_m, run_in_m=np.asarray(pc.run_in_mm) * 1e-3,
                         standstill_start_s=pre_s + pc.standstill_start_s,
                         standstill_end_s=post_s + pc.standstill_end_s, dwell_s=pc.dwell_s,
                         rate_hz=CONTROL_RATE_HZ)
    R = rpy_matrix(pc.tool_rpy_rad)
    n = len(plan.t)
    q = np.empty((n, 6))
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = plan.position[0]
    q_prev = solve_ik(ctrl, T, np.asarray(pc.home_q_rad))
    q_prev2 = q_prev
    for k in range(n):
        T[:3, 3] = plan.position[k]
        guess = 2 * q_prev - q_prev2   # linear extrapolation: 1-2 Newton steps per sample
        qk = solve_ik(ctrl, T, guess)
        q[k] = qk
        q_prev2, q_prev = q_prev, qk
    qd, qdd = _derivatives(q, CONTROL_RATE_HZ)
    wps = {("P0" if k == 0 else f"W{k}"): [float(x) for x in v] for k, v in sorted(plan.waypoints_base.items())}
    return Command(t=plan.t, q=q, qd=qd, qdd=qdd, tcp=plan.position, segment=plan.segment,
                   pose_id=np.full(n, -1, dtype=np.int64), waypoints_m=wps, segment_labels=plan.segment_labels,
                   motion_start_s=plan.motion_start_s, motion_end_s=plan.motion_end_s)


def _homotopy_ik(ctrl: RobotKinematics, T_from: np.ndarray, T_to: np.ndarray, q_from: np.ndarray,
                 steps: int = 20) -> np.ndarray:
    """IK of ``T_to`` reached by small steps from a solved ``T_from`` (stays on one branch)."""
    from scipy.spatial.transform import Rotation, Slerp

    slerp = Slerp([0.0, 1.0], Rotation.from_matrix([T_from[:3, :3], T_to[:3, :3]]))
    q = q_from
    T = np.eye(4)
    for u in np.linspace(0.0, 1.0, steps + 1)[1:]:
        T[:3, :3] = slerp([u]).as_matrix()[0]
        T[:3, 3] = (1 - u) * T_from[:3, 3] + u * T_to[:3, 3]
        q = solve_ik(ctrl, T, q)
    return q


def command_calibration(spec: SimulateSpec, run: RunSpec, ctrl: RobotKinematics, pre_s: float,
                        post_s: float) -> Command:
    """Targets of the calibration path: static poses, moveJ between them, dwell at each."""
    pc = spec.path
    R0 = rpy_matrix(pc.tool_rpy_rad)
    poses = P.calibration_poses(pc.calibration_poses, centre_m=pc.calibration_centre_m,
                                half_extent_m=pc.calibration_half_extent_m, tilt_max_rad=pc.calibration_tilt_max_rad,
                                yaw_max_rad=pc.calibration_yaw_max_rad, base_rotation=R0)
    T_home = np.eye(4)
    T_home[:3, :3] = R0
    T_home[:3, 3] = pc.calibration_centre_m
    q_home = solve_ik(ctrl, T_home, np.asarray(pc.home_q_rad))
    qs = [_homotopy_ik(ctrl, T_home, poses[0], q_home)]
    for a, b in zip(poses[:-1], poses[1:]):
        qs.append(_homotopy_ik(ctrl, a, b, qs[-1]))
    feed = run.feed_mm_s * 1e-3
    dt = 1.0 / CONTROL_RATE_HZ
    pieces_q, pieces_seg, pieces_pose = [], [], []

    def rest(q: np.ndarray, seconds: float, pose: int) -> None:
        m = max(int(round(seconds * CONTROL_RATE_HZ)), 1)
        pieces_q.append(np.repeat(q[None], m, axis=0))
        pieces_seg.append(np.full(m, -1))
        pieces_pose.append(np.full(m, pose))

    rest(qs[0], pre_s + pc.standstill_start_s, 1)
    motion_start = sum(len(p) for p in pieces_q) * dt
    for k in range(1, len(qs)):
        dq = qs[k] - qs[k - 1]
        span = float(np.max(np.abs(dq)))
        u = np.linspace(0.0, 1.0, 41)
        pts = ctrl.positions(qs[k - 1] + np.outer(u, dq), "tool")
        dpdu = float(np.max(np.linalg.norm(np.diff(pts, axis=0), axis=1)) * (len(u) - 1))
        dpdu = max(dpdu, 1e-9)
        prof = P.scurve(1.0, min(pc.joint_speed_rad_s / span, feed / dpdu),
                        min(pc.joint_acceleration_rad_s2 / span, pc.acceleration_m_s2 / dpdu),
                        min(pc.joint_jerk_rad_s3 / span, pc.jerk_m_s3 / dpdu))
        m = int(np.ceil(prof.duration * CONTROL_RATE_HZ))
        s, _, _, _ = prof.evaluate(np.arange(1, m + 1) * dt)
        pieces_q.append(qs[k - 1] + np.outer(s, dq))
        pieces_seg.append(np.full(m, k))
        pieces_pose.append(np.full(m, -1))
        rest(qs[k], pc.calibration_dwell_s, k + 1)
    motion_end = sum(len(p) for p in pieces_q) * dt - pc.calibration_dwell_s
    rest(qs[-1], post_s + pc.standstill_end_s, len(qs))
    q = np.vstack(pieces_q)
    t = np.arange(len(q)) * dt
    qd, qdd = _derivatives(q, CONTROL_RATE_HZ)
    tcp = ctrl.positions(q, "tool")
    wps = {f"C{k + 1}": [float(x) for x in T[:3, 3]] for k, T in enumerate(poses)}
    labels = tuple(f"C{k}-C{k + 1}" for k in range(1, len(qs)))
    return Command(t=t, q=q, qd=qd, qdd=qdd, tcp=tcp, segment=np.concatenate(pieces_seg).astype(np.int64),
                   pose_id=np.concatenate(pieces_pose).astype(np.int64), waypoints_m=wps, segment_labels=labels,
                   motion_start_s=motion_start, motion_end_s=motion_end,
                   poses=[T.tolist() for T in poses])


def plan_command(spec: SimulateSpec, run: RunSpec, ctrl: RobotKinematics, pre_s: float, post_s: float) -> Command:
    """The controller's targets for ``run``; refuses paths beyond the robot's joint speed limits."""
    if run.path == "calibration":
        cmd = command_calibration(spec, run, ctrl, pre_s, post_s)
    else:
        cmd = command_planar(spec, run, ctrl, pre_s, post_s)
    limit = np.asarray(ctrl.robot.limits.qd_max)
    peak = np.max(np.abs(cmd.qd), axis=0)
    if np.any(peak > limit):
        j = int(np.argmax(peak / limit))
        raise ConfigError(f"run {run.name} needs {peak[j]:.2f} rad/s on joint {j + 1}, above its limit of "
                          f"{limit[j]:.2f} rad/s; lower the feed.", key="feed_mm_s")
    return cmd
