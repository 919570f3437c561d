"""Compiled (numba) forward kinematics of a revolute-z chain, with Pinocchio's bits.

``pinocchio.forwardKinematics`` computes placements, velocities and accelerations in C++, but
reading them back costs a Python round trip per value (a 4x4 or a 3-vector for each joint and
frame of each sample: most of the dense kinematics' time). ``chain_kinematics`` computes them
for all samples in one call, with exactly the floating-point operations Pinocchio 4 (Eigen,
no FMA) performs, in the same order:

- joint i in its parent: ``jointPlacement * TransformRevoluteZ(q_i)``: column 0
  ``cos q R_j[:, 0] + sin q R_j[:, 1]``, column 2 ``R_j[:, 2]``, column 1 = col 2 x col 0;
- ``oMi = oMi[parent] * liMi`` and ``oMf = oMi[joint] * frame.placement``: rotation ``R1 R2``,
  translation ``t1 + R1 t2``; each 3-term sum of rows 0 and 1 is summed left to right,
  ``(a0 + a1) + a2``, that of row 2 as ``a0 + (a1 + a2)`` (Eigen's 2-wide packet for the first
  two rows, its scalar reduction for the third); ``R^T x`` left to right in every row;
- ``v_i = (0, w_i e_z) + liMi^-1 v_parent``, ``a_i = v_i x (0, w_i e_z) + qdd_i e_z +
  liMi^-1 a_parent`` (``forwardKinematics(q, v, a)``), ``X^-1 (v, w) = (R^T (v - t x w), R^T w)``;
- a frame's velocity in LOCAL_WORLD_ALIGNED ``R_i (v + w x t_f)``, in LOCAL ``X_f^-1 v_i``, its
  classical acceleration in LOCAL ``X_f^-1 a_i`` plus ``w x v`` of the LOCAL velocity;
- a frame's Jacobian in LOCAL_WORLD_ALIGNED (``computeFrameJacobian``): for each joint a
  supporting it ``((t_a - p_f) x z_a, z_a)`` (``z_a`` the joint's axis, column 2 of its rotation),
  zero columns for the others.

The small helpers are inlined into the kernel (``compiled(inline=True)``): as calls, each
passed its array views with reference counting, and the pass took 1.7x as long.

IEEE double, no fastmath (no reassociation, no fused multiply-add), sin and cos from the C
library as Pinocchio's: tests/stages/test_sim_chain.py checks every output's bits against
Pinocchio.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from fusionctl.core.filters.ekf_compiled import compiled as _compiled


@_compiled(inline=True)
def _dot3(A: np.ndarray, r: int, B: np.ndarray, c: int) -> float:
    """Row r of A times column c of B (3 terms) in Eigen's order for that row."""
    if r < 2:
        return (A[r, 0] * B[0, c] + A[r, 1] * B[1, c]) + A[r, 2] * B[2, c]
    return A[r, 0] * B[0, c] + (A[r, 1] * B[1, c] + A[r, 2] * B[2, c])


@_compiled(inline=True)
def _rot_vec(R: np.ndarray, x: np.ndarray, out: np.ndarray) -> None:
    """out = R[:3, :3] x (Eigen's order per row)."""
    out[0] = (R[0, 0] * x[0] + R[0, 1] * x[1]) + R[0, 2] * x[2]
    out[1] = (R[1, 0] * x[0] + R[1, 1] * x[1]) + R[1, 2] * x[2]
    out[2] = R[2, 0] * x[0] + (R[2, 1] * x[1] + R[2, 2] * x[2])


@_compiled(inline=True)
def _cross(a: np.ndarray, b: np.ndarray, out: np.ndarray) -> None:
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]


@_compiled(inline=True)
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


@_compiled(inline=True)
def _act_inv(X: np.ndarray, m: np.ndarray, out: np.ndarray, tmp: np.ndarray) -> None:
    """out = X^-1 m for the motion m = (linear, angular): (R^T (v - t x w), R^T w)."""
    _cross(X[:3, 3], m[3:], tmp)
    for r in range(3):
        tmp[r] = m[r] - tmp[r]
    for r in range(3):
        out[r] = (X[0, r] * tmp[0] + X[1, r] * tmp[1]) + X[2, r] * tmp[2]
        out[3 + r] = (X[0, r] * m[3] + X[1, r] * m[4]) + X[2, r] * m[5]


@_compiled(inline=True)
def _inertia_times(I: np.ndarray, m: np.ndarray, out: np.ndarray, tmp: np.ndarray) -> None:
    """out = I m (spatial inertia times motion): f = mass (v - c x w), n = I_c w + c x f."""
    _cross(I[1:4], m[3:], tmp)
    for r in range(3):
        out[r] = I[0] * (m[r] - tmp[r])
    out[3] = I[4] * m[3] + I[5] * m[4] + I[7] * m[5]
    out[4] = I[5] * m[3] + I[6] * m[4] + I[8] * m[5]
    out[5] = I[7] * m[3] + I[8] * m[4] + I[9] * m[5]
    _cross(I[1:4], out[:3], tmp)
    for r in range(3):
        out[3 + r] = out[3 + r] + tmp[r]


@_compiled(inline=True)
def _motion_cross_force(m: np.ndarray, f: np.ndarray, out: np.ndarray, tmp: np.ndarray) -> None:
    """out = m x* f: (w x f_lin, w x f_ang + v x f_lin)."""
    _cross(m[3:], f[:3], out[:3])
    _cross(m[3:], f[3:], out[3:])
    _cross(m[:3], f[:3], tmp)
    for r in range(3):
        out[3 + r] = out[3 + r] + tmp[r]


@_compiled(inline=True)
def _act_force(X: np.ndarray, f: np.ndarray, out: np.ndarray, tmp: np.ndarray) -> None:
    """out = X f for the force f = (linear, angular): (R f_lin, R f_ang + t x (R f_lin))."""
    _rot_vec(X, f[:3], out[:3])
    _rot_vec(X, f[3:], out[3:])
    _cross(X[:3, 3], out[:3], tmp)
    for r in range(3):
        out[3 + r] = out[3 + r] + tmp[r]


@_compiled
def chain_kernel(q: np.ndarray, v: np.ndarray, a: np.ndarray, joint_placements: np.ndarray, parents: np.ndarray,
                 inertias: np.ndarray, gravity: np.ndarray, frame_placements: np.ndarray, frame_joints: np.ndarray,
                 joints_out: np.ndarray, frames_out: np.ndarray, lwa_linear: np.ndarray,
                 local_velocity: np.ndarray, local_classical: np.ndarray, joint_forces: np.ndarray,
                 jacobians: np.ndarray) -> None:
    """The arrays of ``chain_kinematics`` (its docstring), written into the output arrays.
    ``inertias`` (nj, 10): mass, lever (3), rotational inertia about the lever (xx, xy, yy, xz,
    yz, zz); the joint forces and the frame Jacobians are computed when ``joint_forces`` and
    ``jacobians`` have n rows (else not)."""
    nj = joint_placements.shape[0]
    local = np.zeros((nj, 4, 4))
    vel = np.zeros((nj, 6))
    acc = np.zeros((nj, 6))
    acc_gf = np.zeros((nj, 6))
    force = np.zeros((nj, 6))
    h = np.empty(6)
    minus_g = -gravity
    forces = joint_forces.shape[0] == q.shape[0]
    jacobian = jacobians.shape[0] == q.shape[0]
    m = np.empty(6)
    t3 = np.empty(3)
    x3 = np.empty(3)
    zero = np.zeros(6)
    for k in range(q.shape[0]):
        for i in range(nj):
            J = joint_placements[i]
            L = local[i]
            s = math.sin(q[k, i])
            c = math.cos(q[k, i])
            for r in range(3):
                L[r, 0] = c * J[r, 0] + s * J[r, 1]
                L[r, 2] = J[r, 2]
                L[r, 3] = J[r, 3]
            L[0, 1] = L[1, 2] * L[2, 0] - L[2, 2] * L[1, 0]
            L[1, 1] = L[2, 2] * L[0, 0] - L[0, 2] * L[2, 0]
            L[2, 1] = L[0, 2] * L[1, 0] - L[1, 2] * L[0, 0]
            L[3, 3] = 1.0
            p = parents[i]
            w = v[k, i]
            vi = vel[i]
            vi[:] = 0.0
            vi[5] = w
            if p < 0:
                joints_out[k, i] = L
            else:
                _compose(joints_out[k, p], L, joints_out[k, i])
                _act_inv(L, vel[p], m, t3)
                for r in range(6):
                    vi[r] = vi[r] + m[r]
            ai = acc[i]
            ai[0] = w * vi[1]          # v_i x (0, w e_z), Pinocchio's alphaCross(-w, .)
            ai[1] = -w * vi[0]
            ai[2] = 0.0
            ai[3] = w * vi[4]
            ai[4] = -w * vi[3]
            ai[5] = 0.0 + a[k, i]
            if forces:   # RNEA's forward pass: the same, from the base's -gravity
                acc_gf[i] = ai
                _act_inv(L, acc_gf[p] if p >= 0 else minus_g, m, t3)
                for r in range(6):
                    acc_gf[i, r] = acc_gf[i, r] + m[r]
                _inertia_times(inertias[i], vi, h, t3)
                _inertia_times(inertias[i], acc_gf[i], force[i], t3)
                _motion_cross_force(vi, h, m, t3)
                for r in range(6):
                    force[i, r] = force[i, r] + m[r]
            _act_inv(L, acc[p] if p >= 0 else zero, m, t3)
            for r in range(6):
                ai[r] = ai[r] + m[r]
        if forces:       # RNEA's backward pass: f_parent += liMi f_i
            for i in range(nj - 1, -1, -1):
                joint_forces[k, i] = force[i]
                p = parents[i]
                if p >= 0:
                    _act_force(local[i], force[i], m, t3)
                    for r in range(6):
                        force[p, r] = force[p, r] + m[r]
        for f in range(frame_placements.shape[0]):
            F = frame_placements[f]
            j = frame_joints[f]
            _compose(joints_out[k, j], F, frames_out[k, f])
            vj = vel[j]
            _cross(vj[3:], F[:3, 3], t3)
            for r in range(3):
                x3[r] = vj[r] + t3[r]
            _rot_vec(joints_out[k, j], x3, lwa_linear[k, f])
            lv = local_velocity[k, f]
            _act_inv(F, vj, lv, t3)
            lc = local_classical[k, f]
            _act_inv(F, acc[j], m, t3)
            _cross(lv[3:], lv[:3], t3)
            for r in range(3):
                lc[r] = m[r] + t3[r]
            if jacobian:   # LOCAL_WORLD_ALIGNED: (t_a - p_f) x z_a, z_a for the joints a supporting f
                Jf = jacobians[k, f]
                Jf[:, :] = 0.0
                ja = j
                while ja >= 0:
                    Ha = joints_out[k, ja]
                    d0 = Ha[0, 3] - frames_out[k, f, 0, 3]
                    d1 = Ha[1, 3] - frames_out[k, f, 1, 3]
                    d2 = Ha[2, 3] - frames_out[k, f, 2, 3]
                    Jf[0, ja] = d1 * Ha[2, 2] - d2 * Ha[1, 2]
                    Jf[1, ja] = d2 * Ha[0, 2] - d0 * Ha[2, 2]
                    Jf[2, ja] = d0 * Ha[1, 2] - d1 * Ha[0, 2]
                    Jf[3, ja] = Ha[0, 2]
                    Jf[4, ja] = Ha[1, 2]
                    Jf[5, ja] = Ha[2, 2]
                    ja = parents[ja]


class ChainKinematics(NamedTuple):
    """Per sample k (base frame unless LOCAL): ``joints`` (n, nj, 4, 4) = ``data.oMi[1:]``;
    for frame j of the ``frame_ids`` asked for: ``frames`` (n, nf, 4, 4) = ``data.oMf``,
    ``lwa_linear`` (n, nf, 3) m/s = ``getFrameVelocity(.., LOCAL_WORLD_ALIGNED).linear``,
    ``local_velocity`` (n, nf, 6) (m/s, rad/s) = ``getFrameVelocity(.., LOCAL).vector``,
    ``local_classical`` (n, nf, 3) m/s^2 = ``getFrameClassicalAcceleration(.., LOCAL).linear``;
    ``joint_forces`` (n, nj, 6) and ``jacobians`` (n, nf, 6, nj) when asked for (else None)."""

    joints: np.ndarray
    frames: np.ndarray
    lwa_linear: np.ndarray
    local_velocity: np.ndarray
    local_classical: np.ndarray
    joint_forces: np.ndarray | None
    jacobians: np.ndarray | None


def chain_arrays(model, what: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(joint placements (nj, 4, 4), parent indices (nj; -1 for the base), inertias (nj, 10:
    mass, lever (3), rotational inertia about the lever: xx, xy, yy, xz, yz, zz)) of the
    Pinocchio ``model``, as the compiled kernels read them; ValueError naming ``what`` unless
    every joint is revolute-z."""
    kinds = {j.shortname() for j in model.joints[1:]}
    if kinds != {"JointModelRZ"}:
        raise ValueError(f"{what} handle revolute-z joints only, the model has {sorted(kinds)}")
    nj = model.njoints - 1
    joint_placements = np.array([model.jointPlacements[i].homogeneous for i in range(1, nj + 1)]).reshape(nj, 4, 4)
    parents = np.array([model.parents[i] - 1 for i in range(1, nj + 1)], dtype=np.int64)
    inertias = np.array([[I.mass, *I.lever, I.inertia[0, 0], I.inertia[0, 1], I.inertia[1, 1], I.inertia[0, 2],
                          I.inertia[1, 2], I.inertia[2, 2]] for I in list(model.inertias)[1:nj + 1]],
                        dtype=float).reshape(nj, 10)
    return joint_placements, parents, inertias


def chain_kinematics(model, q: np.ndarray, v: np.ndarray, a: np.ndarray, frame_ids: list[int], *,
                     forces: bool = False, jacobians: bool = False) -> ChainKinematics:
    """What ``pinocchio.forwardKinematics(model, data, q[k], v[k], a[k])`` and the frame getters
    give for every row k of ``q``, ``v``, ``a`` (n, nj: rad, rad/s, rad/s^2), bit for bit;
    ``forces``: also ``joint_forces`` (n, nj, 6) (N, N m) = ``data.f[1:]`` (local frames) after
    ``pinocchio.rnea(model, data, q[k], v[k], a[k])``, else None (the joint torques are
    ``joint_forces[..., 5]``, RNEA's ``S^T f``); ``jacobians``: also ``jacobians`` (n, nf, 6, nj) =
    ``computeFrameJacobian(model, data, q[k], frame, LOCAL_WORLD_ALIGNED)``, else None.
    ``model``: revolute-z joints only, frames on joints (else ValueError)."""
    joint_placements, parents, inertias = chain_arrays(model, "compiled chain kinematics")
    nj = len(parents)
    frames = [model.frames[f] for f in frame_ids]
    if any(f.parentJoint < 1 for f in frames):
        raise ValueError("compiled chain kinematics: a frame on the base (joint 0) is not handled")
    nf = len(frames)
    frame_placements = np.array([f.placement.homogeneous for f in frames]).reshape(nf, 4, 4)
    frame_joints = np.array([f.parentJoint - 1 for f in frames], dtype=np.int64)
    q, v, a = (np.ascontiguousarray(x, dtype=float).reshape(-1, nj) for x in (q, v, a))
    n = len(q)
    gravity = np.array(model.gravity.vector, dtype=float)
    out = ChainKinematics(np.empty((n, nj, 4, 4)), np.empty((n, nf, 4, 4)), np.empty((n, nf, 3)),
                          np.empty((n, nf, 6)), np.empty((n, nf, 3)), np.empty((n if forces else 0, nj, 6)),
                          np.empty((n if jacobians else 0, nf, 6, nj)))
    chain_kernel(q, v, a, joint_placements, parents, inertias, gravity, frame_placements, frame_joints, *out)
    return out._replace(joint_forces=out.joint_forces if forces else None,
                        jacobians=out.jacobians if jacobians else None)
