"""Compiled (numba) joint and frame placements of a chain of revolute-z joints, with Pinocchio's bits.

``pinocchio.forwardKinematics`` computes the placements in C++, but reading them back costs a
Python round trip per value (a 4x4 for each joint and frame of each sample: most of the dense
kinematics' time). This kernel computes them for all samples in one call, with exactly the
floating-point operations Pinocchio 4 (Eigen, no FMA) performs, in the same order:

- joint i relative to its parent: ``jointPlacement * TransformRevoluteZ(q_i)``, i.e. column 0
  ``cos q * R_j[:, 0] + sin q * R_j[:, 1]``, column 2 ``R_j[:, 2]``, column 1 = col 2 x col 0,
  translation that of the joint placement;
- ``oMi = oMi[parent] * liMi`` and ``oMf = oMi[joint] * frame.placement``: rotation ``R1 R2``,
  translation ``t1 + R1 t2``, each 3-term sum of rows 0 and 1 summed left to right,
  ``(a0 + a1) + a2``, and of row 2 as ``a0 + (a1 + a2)`` (Eigen's 2-wide vector packet for the
  first two rows, its scalar reduction for the third).

IEEE double, no fastmath (no reassociation, no fused multiply-add), sin and cos from the C
library as Pinocchio's: tests/stages/test_sim_placements.py checks the bits against Pinocchio.
"""

from __future__ import annotations

import math

import numpy as np

from fusionctl.core.filters.ekf_compiled import compiled as _compiled


@_compiled
def _dot3(A: np.ndarray, r: int, B: np.ndarray, c: int) -> float:
    """Row r of A times column c of B (3 terms) in Eigen's order for that row."""
    if r < 2:
        return (A[r, 0] * B[0, c] + A[r, 1] * B[1, c]) + A[r, 2] * B[2, c]
    return A[r, 0] * B[0, c] + (A[r, 1] * B[1, c] + A[r, 2] * B[2, c])


@_compiled
def _compose(P: np.ndarray, L: np.ndarray, out: np.ndarray) -> None:
    """out = P * L for 4x4 homogeneous placements (rotation R_P R_L, translation t_P + R_P t_L)."""
    for r in range(3):
        for c in range(3):
            out[r, c] = _dot3(P, r, L, c)
        out[r, 3] = P[r, 3] + _dot3(P, r, L, 3)
    out[3, 0] = 0.0
    out[3, 1] = 0.0
    out[3, 2] = 0.0
    out[3, 3] = 1.0


@_compiled
def chain_placements(q: np.ndarray, joint_placements: np.ndarray, parents: np.ndarray,
                     frame_placements: np.ndarray, frame_joints: np.ndarray, joints_out: np.ndarray,
                     frames_out: np.ndarray) -> None:
    """Placements in the base of every joint and frame for each sample of ``q`` (n, nj) rad.

    ``joint_placements`` (nj, 4, 4): joint i in its parent joint at q = 0 (revolute about its
    own z); ``parents`` (nj,): the parent of joint i as an index into the joints, -1 for the
    base (parents come before children). ``frame_placements`` (nf, 4, 4): frame k in joint
    ``frame_joints[k]``. Writes ``joints_out`` (n, nj, 4, 4) and ``frames_out`` (n, nf, 4, 4)."""
    nj = joint_placements.shape[0]
    local = np.zeros((4, 4))
    local[3, 3] = 1.0
    for k in range(q.shape[0]):
        for i in range(nj):
            J = joint_placements[i]
            s = math.sin(q[k, i])
            c = math.cos(q[k, i])
            for r in range(3):
                local[r, 0] = c * J[r, 0] + s * J[r, 1]
                local[r, 2] = J[r, 2]
                local[r, 3] = J[r, 3]
            local[0, 1] = local[1, 2] * local[2, 0] - local[2, 2] * local[1, 0]
            local[1, 1] = local[2, 2] * local[0, 0] - local[0, 2] * local[2, 0]
            local[2, 1] = local[0, 2] * local[1, 0] - local[1, 2] * local[0, 0]
            if parents[i] < 0:
                joints_out[k, i] = local
            else:
                _compose(joints_out[k, parents[i]], local, joints_out[k, i])
        for f in range(frame_placements.shape[0]):
            _compose(joints_out[k, frame_joints[f]], frame_placements[f], frames_out[k, f])


def placements(model, q: np.ndarray, frame_ids: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """(joints (n, nj, 4, 4), frames (n, len(frame_ids), 4, 4)): ``data.oMi[1:]`` and
    ``data.oMf[frame_ids]`` after ``pinocchio.forwardKinematics(model, data, q[k])``, for every
    row k of ``q`` (n, nj) rad, bit for bit. ``model``: revolute-z joints only (else ValueError)."""
    kinds = {j.shortname() for j in model.joints[1:]}
    if kinds != {"JointModelRZ"}:
        raise ValueError(f"compiled placements handle revolute-z joints only, the model has {sorted(kinds)}")
    nj = model.njoints - 1
    joint_placements = np.array([model.jointPlacements[i].homogeneous for i in range(1, nj + 1)])
    parents = np.array([model.parents[i] - 1 for i in range(1, nj + 1)], dtype=np.int64)
    frames = [model.frames[f] for f in frame_ids]
    if any(f.parentJoint < 1 for f in frames):
        raise ValueError("compiled placements: a frame on the base (joint 0) is not handled")
    frame_placements = np.array([f.placement.homogeneous for f in frames]).reshape(len(frames), 4, 4)
    frame_joints = np.array([f.parentJoint - 1 for f in frames], dtype=np.int64)
    q = np.ascontiguousarray(q, dtype=float)
    joints_out = np.empty((len(q), nj, 4, 4))
    frames_out = np.empty((len(q), len(frames), 4, 4))
    chain_placements(q, joint_placements, parents, frame_placements, frame_joints, joints_out, frames_out)
    return joints_out, frames_out
