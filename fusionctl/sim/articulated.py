"""Compiled (numba) forward dynamics of a revolute-z chain: Pinocchio's ABA, with its bits.

``pinocchio.aba(model, data, q, v, tau)`` (LOCAL convention, Pinocchio 4, no external forces)
is sequential per integration step, so called from Python it costs a Python round trip per
step (about 3 us, most of the integration's time). ``aba_into`` performs the same
floating-point operations in the same order inside compiled code, so that the whole
integration loop can be compiled (``fusionctl.sim.stepping``):

- pass 1 (base to tip): ``liMi``, ``v_i`` as in ``fusionctl.sim.chain``; the bias
  acceleration ``a_gf_i = v_i x (0, w_i e_z)``; ``Yaba_i`` = the body's 6x6 spatial inertia
  (taken from Pinocchio's ``Inertia.matrix()`` once per model: constant in the body frame);
  ``h_i = I_i v_i``, ``f_i = v_i x* h_i``;
- pass 2 (tip to base): ``u_i -= f_i[5]``; ``U = Yaba_i[:, 5]``, ``Dinv = 1 / (U[5] +
  armature)``, ``UDinv = U Dinv``; unless on the base: ``Yaba_i -= UDinv U^T``, ``f_i +=
  Yaba_i a_gf_i`` then ``f_i += UDinv u_i``, ``Yaba_parent += liMi . Yaba_i`` (Pinocchio's
  ``SE3actOn``: 3x3 block products, then the lever's cross products), ``f_parent += liMi f_i``;
- pass 3 (base to tip): ``a_gf_i += liMi^-1 a_gf_parent`` (base: -gravity), ``ddq_i = Dinv
  u_i - UDinv . a_gf_i``, ``a_gf_i[5] += ddq_i``.

Eigen's summation orders (SSE2, 2-wide packets, no FMA), checked bit for bit against
Pinocchio by tests/stages/test_sim_articulated.py: a 6x6 matrix times a 6-vector sums each
row left to right; the 3x3 block products as in ``fusionctl.sim.chain`` (rows 0 and 1 of
the destination block left to right, row 2 as ``a0 + (a1 + a2)``); the 6-term inner product
``UDinv . a_gf`` two lanes of packets, ``(p0 + (p2 + p4)) + (p1 + (p3 + p5))``.
"""

from __future__ import annotations

from typing import NamedTuple

import math

import numpy as np

from fusionctl.core.filters.ekf_compiled import compiled as _compiled
from fusionctl.sim.chain import _act_force, _act_inv, _cross, _dot3, _inertia_times, _motion_cross_force


@_compiled(inline=True)
def _dot3_t(A: np.ndarray, r: int, B: np.ndarray, c: int) -> float:
    """Row r of A times column c of B^T (row c of B), in Eigen's order for that row."""
    if r < 2:
        return (A[r, 0] * B[c, 0] + A[r, 1] * B[c, 1]) + A[r, 2] * B[c, 2]
    return A[r, 0] * B[c, 0] + (A[r, 1] * B[c, 1] + A[r, 2] * B[c, 2])


@_compiled(inline=True)
def _rotate_block(R: np.ndarray, X: np.ndarray, tmp: np.ndarray, out: np.ndarray) -> None:
    """out = (R X) R^T for 3x3 blocks, ``tmp`` receiving R X (Eigen's order per row)."""
    for r in range(3):
        for c in range(3):
            tmp[r, c] = _dot3(R, r, X, c)
    for r in range(3):
        for c in range(3):
            out[r, c] = _dot3_t(tmp, r, R, c)


@_compiled(inline=True)
def _se3_act_on(L: np.ndarray, Ia: np.ndarray, res: np.ndarray, t3: np.ndarray) -> None:
    """res = the 6x6 inertia ``Ia`` (body frame of L's child) expressed in L's parent frame,
    Pinocchio's ``internal::SE3actOn`` step by step (blocks A, B, D of ``Ia`` read)."""
    R = L[:3, :3]
    t = L[:3, 3]
    Ao = res[:3, :3]
    Bo = res[:3, 3:]
    Co = res[3:, :3]
    Do = res[3:, 3:]
    _rotate_block(R, Ia[:3, :3], Do, Ao)
    _rotate_block(R, Ia[:3, 3:], Do, Bo)
    _rotate_block(R, Ia[3:, 3:], Co, Do)
    for j in range(3):
        _cross(t, Bo[:, j], t3)
        for c in range(3):
            Do[j, c] = Do[j, c] + t3[c]
    for j in range(3):
        _cross(t, Ao[:, j], t3)
        for r in range(3):
            Co[r, j] = t3[r]
    for r in range(3):
        for c in range(3):
            Co[r, c] = Co[r, c] + Bo[c, r]
    for r in range(3):
        for c in range(3):
            Bo[r, c] = Co[c, r]
    for j in range(3):
        _cross(t, Bo[:, j], t3)
        for r in range(3):
            Do[r, j] = Do[r, j] + t3[r]


class AbaWork(NamedTuple):
    """Scratch arrays of ``aba_into`` for a chain of nj joints (``aba_work``)."""

    local: np.ndarray      # (nj, 4, 4) liMi
    vel: np.ndarray        # (nj, 6) v_i
    acc: np.ndarray        # (nj, 6) a_gf_i
    force: np.ndarray      # (nj, 6) f_i
    momentum: np.ndarray   # (nj, 6) h_i
    inertia: np.ndarray    # (nj, 6, 6) Yaba_i
    udinv: np.ndarray      # (nj, 6) UDinv_i
    scalars: np.ndarray    # (2, nj): u_i, Dinv_i
    res: np.ndarray        # (6, 6)
    small: np.ndarray      # (4, 6): temporaries


def aba_work(nj: int) -> AbaWork:
    """Scratch arrays for ``aba_into`` on a chain of ``nj`` joints."""
    return AbaWork(np.zeros((nj, 4, 4)), np.zeros((nj, 6)), np.zeros((nj, 6)), np.zeros((nj, 6)),
                   np.zeros((nj, 6)), np.zeros((nj, 6, 6)), np.zeros((nj, 6)), np.zeros((2, nj)),
                   np.zeros((6, 6)), np.zeros((4, 6)))


@_compiled(inline=True)
def aba_into(q: np.ndarray, v: np.ndarray, tau: np.ndarray, joint_placements: np.ndarray, parents: np.ndarray,
             inertias: np.ndarray, inertia_matrices: np.ndarray, armature: np.ndarray, minus_gravity: np.ndarray,
             local: np.ndarray, vel: np.ndarray, acc: np.ndarray, force: np.ndarray, momentum: np.ndarray,
             inertia: np.ndarray, udinv: np.ndarray, scalars: np.ndarray, res: np.ndarray, small: np.ndarray,
             ddq: np.ndarray) -> None:
    """ddq = ``pinocchio.aba(model, data, q, v, tau)`` (rad/s^2) for the chain described by
    ``joint_placements`` (nj, 4, 4), ``parents`` (nj: index of the parent joint, -1 for the
    base), ``inertias`` (nj, 10: ``fusionctl.sim.chain``'s layout), ``inertia_matrices``
    (nj, 6, 6: ``Inertia.matrix()``), ``armature`` (nj), ``minus_gravity`` (6: -model.gravity);
    the scratch arrays are ``AbaWork``'s."""
    nj = joint_placements.shape[0]
    m = small[0]
    t3 = small[1, :3]
    u = scalars[0]
    dinv = scalars[1]
    for i in range(nj):                      # pass 1
        J = joint_placements[i]
        L = local[i]
        s = math.sin(q[i])
        c = math.cos(q[i])
        for r in range(3):
            L[r, 0] = c * J[r, 0] + s * J[r, 1]
            L[r, 2] = J[r, 2]
            L[r, 3] = J[r, 3]
        L[0, 1] = L[1, 2] * L[2, 0] - L[2, 2] * L[1, 0]
        L[1, 1] = L[2, 2] * L[0, 0] - L[0, 2] * L[2, 0]
        L[2, 1] = L[0, 2] * L[1, 0] - L[1, 2] * L[0, 0]
        L[3, 3] = 1.0
        p = parents[i]
        w = v[i]
        vi = vel[i]
        vi[:] = 0.0
        vi[5] = w
        if p >= 0:
            _act_inv(L, vel[p], m, t3)
            for r in range(6):
                vi[r] = vi[r] + m[r]
        ai = acc[i]
        ai[0] = w * vi[1]          # v_i x (0, w e_z), Pinocchio's alphaCross(-w, .)
        ai[1] = -w * vi[0]
        ai[2] = 0.0
        ai[3] = w * vi[4]
        ai[4] = -w * vi[3]
        ai[5] = 0.0
        inertia[i] = inertia_matrices[i]
        _inertia_times(inertias[i], vi, momentum[i], t3)
        _motion_cross_force(vi, momentum[i], force[i], t3)
        u[i] = tau[i]
    for i in range(nj - 1, -1, -1):          # pass 2
        fi = force[i]
        Ia = inertia[i]
        U = small[2]
        u[i] = u[i] - fi[5]
        for r in range(6):
            U[r] = Ia[r, 5]
        dinv[i] = 1.0 / (Ia[5, 5] + armature[i])
        D = udinv[i]
        for r in range(6):
            D[r] = U[r] * dinv[i]
        p = parents[i]
        if p < 0:
            continue
        for c in range(6):
            for r in range(6):
                Ia[r, c] = Ia[r, c] - D[r] * U[c]
        ai = acc[i]
        for r in range(6):
            x = Ia[r, 0] * ai[0]
            for c in range(1, 6):
                x = x + Ia[r, c] * ai[c]
            m[r] = x
        for r in range(6):
            fi[r] = fi[r] + m[r]
        for r in range(6):
            fi[r] = fi[r] + D[r] * u[i]
        _se3_act_on(local[i], Ia, res, t3)
        Ip = inertia[p]
        for r in range(6):
            for c in range(6):
                Ip[r, c] = Ip[r, c] + res[r, c]
        _act_force(local[i], fi, m, t3)
        fp = force[p]
        for r in range(6):
            fp[r] = fp[r] + m[r]
    for i in range(nj):                      # pass 3
        p = parents[i]
        ai = acc[i]
        _act_inv(local[i], acc[p] if p >= 0 else minus_gravity, m, t3)
        for r in range(6):
            ai[r] = ai[r] + m[r]
        D = udinv[i]
        dot = (D[0] * ai[0] + (D[2] * ai[2] + D[4] * ai[4])) + (D[1] * ai[1] + (D[3] * ai[3] + D[5] * ai[5]))
        ddq[i] = dinv[i] * u[i] - dot
        ai[5] = ai[5] + ddq[i]


class ChainDynamics(NamedTuple):
    """A revolute-z chain's constants for ``aba_into`` (``chain_dynamics``)."""

    joint_placements: np.ndarray
    parents: np.ndarray
    inertias: np.ndarray
    inertia_matrices: np.ndarray
    armature: np.ndarray
    minus_gravity: np.ndarray


def chain_dynamics(model) -> ChainDynamics:
    """The constants of ``model`` (a Pinocchio model: revolute-z joints only, else ValueError)
    that ``aba_into`` reads."""
    kinds = {j.shortname() for j in model.joints[1:]}
    if kinds != {"JointModelRZ"}:
        raise ValueError(f"compiled ABA handles revolute-z joints only, the model has {sorted(kinds)}")
    nj = model.njoints - 1
    inertia_list = list(model.inertias)[1:nj + 1]
    return ChainDynamics(
        np.array([model.jointPlacements[i].homogeneous for i in range(1, nj + 1)]),
        np.array([model.parents[i] - 1 for i in range(1, nj + 1)], dtype=np.int64),
        np.array([[I.mass, *I.lever, I.inertia[0, 0], I.inertia[0, 1], I.inertia[1, 1], I.inertia[0, 2],
                   I.inertia[1, 2], I.inertia[2, 2]] for I in inertia_list], dtype=float),
        np.array([I.matrix() for I in inertia_list], dtype=float),
        np.array(model.armature, dtype=float),
        -np.array(model.gravity.vector, dtype=float))


@_compiled
def aba_batch(q: np.ndarray, v: np.ndarray, tau: np.ndarray, joint_placements: np.ndarray, parents: np.ndarray,
              inertias: np.ndarray, inertia_matrices: np.ndarray, armature: np.ndarray, minus_gravity: np.ndarray,
              local: np.ndarray, vel: np.ndarray, acc: np.ndarray, force: np.ndarray, momentum: np.ndarray,
              inertia: np.ndarray, udinv: np.ndarray, scalars: np.ndarray, res: np.ndarray, small: np.ndarray,
              ddq: np.ndarray) -> None:
    """``aba_into`` for every row k of q, v, tau (n, nj), into ddq (n, nj)."""
    for k in range(q.shape[0]):
        aba_into(q[k], v[k], tau[k], joint_placements, parents, inertias, inertia_matrices, armature, minus_gravity,
                 local, vel, acc, force, momentum, inertia, udinv, scalars, res, small, ddq[k])


def forward_dynamics(model, q: np.ndarray, v: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """``pinocchio.aba(model, data, q[k], v[k], tau[k])`` for every row k (n, nj: rad, rad/s,
    N m), bit for bit, as (n, nj) rad/s^2. ``model``: revolute-z joints only (else ValueError)."""
    consts = chain_dynamics(model)
    nj = len(consts.parents)
    q, v, tau = (np.ascontiguousarray(x, dtype=float).reshape(-1, nj) for x in (q, v, tau))
    ddq = np.empty_like(q)
    aba_batch(q, v, tau, *consts, *aba_work(nj), ddq)
    return ddq
