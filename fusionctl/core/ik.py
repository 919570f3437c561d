"""Inverse kinematics: joint angles putting a frame of the arm at a pose (the one IK of fusionctl).

Damped least squares on the SE(3) log error in the frame's local coordinates, from a
starting guess (warm-start it along a path). Used by the simulator's controller
(``fusionctl.sim.controller``) and by the synthetic-data makers of the tests and
benchmarks. Angles in rad, positions in m.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
from scipy.linalg.lapack import dgesv

from fusionctl.core.kinematics import FRAMES_LOCAL, RobotKinematics

MAX_STEP_RAD = 0.2   # largest joint step per iteration: keeps Newton on the current branch for far targets
_EYE6 = np.eye(6)
_EYE6.setflags(write=False)


class IKFailure(ValueError):
    """IK did not reach the pose: a singular Jacobian on the way (``singular``) or no convergence.

    ``q`` is the last iterate (rad), ``position`` the target position (m, base)."""

    def __init__(self, message: str, *, q: np.ndarray, position: np.ndarray, singular: bool) -> None:
        super().__init__(message)
        self.q, self.position, self.singular = q, position, singular


def solve_ik(kin: RobotKinematics, T_target: np.ndarray, q0: np.ndarray, *, frame: str = "tool",
             tol: float = 1e-12, max_iter: int = 100, damping: float = 1e-10) -> np.ndarray:
    """Joint angles (6,) putting ``frame`` at ``T_target`` (4x4, base), by damped least squares from ``q0``.

    Converged when the SE(3) log error (rad and m, local frame) has a norm below ``tol``;
    raises IKFailure otherwise (pose out of reach, or a singularity on the way).
    """
    model, data = kin.model, kin.data
    fid = kin.frame_id(frame)
    target = pin.SE3(np.asarray(T_target[:3, :3], float), np.asarray(T_target[:3, 3], float))
    q = np.array(q0, dtype=float)
    damped = damping * _EYE6   # per call, not per iteration (the same array every step)
    for _ in range(max_iter):
        pin.forwardKinematics(model, data, q)
        err = pin.log6(pin.updateFramePlacement(model, data, fid).actInv(target)).vector
        if err @ err < tol * tol:
            return q
        J = pin.computeFrameJacobian(model, data, q, fid, FRAMES_LOCAL)
        _, _, dq, info = dgesv(J @ J.T + damped, err)   # LAPACK directly: the 6x6 solve is the hot path
        if info != 0:
            raise IKFailure(f"singular Jacobian at q = {np.round(q, 4).tolist()} rad", q=q,
                            position=target.translation.copy(), singular=True)
        dq = J.T @ dq
        step = np.abs(dq).max()   # the method: np.max's Python wrapper cost more than the reduction
        if step > MAX_STEP_RAD:
            dq *= MAX_STEP_RAD / step
        q = q + dq
    raise IKFailure(f"no convergence towards {np.round(T_target[:3, 3], 4).tolist()} m in {max_iter} steps",
                    q=q, position=target.translation.copy(), singular=False)


def solve_ik_path(kin: RobotKinematics, positions: np.ndarray, R_target: np.ndarray, q0: np.ndarray, *,
                  frame: str = "tool", tol: float = 1e-12) -> np.ndarray:
    """Joint angles (N, 6) putting ``frame`` at each of ``positions`` (N, 3; m, base) with the fixed
    orientation ``R_target`` (3x3), each solve warm-started at the previous one (the first at ``q0``)."""
    out = np.empty((len(positions), 6))
    q = np.asarray(q0, dtype=float)
    T = np.eye(4)
    T[:3, :3] = R_target
    for k, p in enumerate(positions):
        T[:3, 3] = p
        q = solve_ik(kin, T, q, frame=frame, tol=tol)
        out[k] = q
    return out
