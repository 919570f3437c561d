"""Compiled (numba) integration of the flexible joints: the whole loop in one call, ABA included.

The link dynamics are integrated by symplectic Euler around ABA (``fusionctl.sim.dynamics``).
Per step: the spring-damper torque, the Dahl hysteresis state, ABA, storing the states and
the Euler update. Done with numpy on 6-vectors around ``pinocchio.aba``, that was about
fifteen small-array operations (10-25 us) and a Python call of ABA (about 3 us) per step;
``linear_loop`` and ``gear_loop`` run all steps in compiled code.

Every function computes exactly the expression the numpy code computed, element by element in
the same order (IEEE double, no fastmath, so no reassociation and no fused multiply-add): the
states are bit-identical to the numpy loop's, which tests/stages/test_heldout_fast_paths.py
checks against the reference loops (``fusionctl.sim.reference``). The states travel packed
(``state``: q, v, ... as rows of one array; the drive as one array).

**ABA** (``aba_into``): ``pinocchio.aba(model, data, q, v, tau)`` (LOCAL convention,
Pinocchio 4, no external forces) with the same floating-point operations in the same order:

- pass 1 (base to tip): ``liMi``, ``v_i`` as in ``fusionctl.sim.chain``; the bias
  acceleration ``a_gf_i = v_i x (0, w_i e_z)``; ``Yaba_i`` = the body's 6x6 spatial inertia
  (Pinocchio's ``Inertia.matrix()``, taken once per model: constant in the body frame);
  ``h_i = I_i v_i``, ``f_i = v_i x* h_i``;
- pass 2 (tip to base): ``u_i -= f_i[5]``; ``U = Yaba_i[:, 5]``, ``Dinv = 1 / (U[5] +
  armature)``, ``UDinv = U Dinv``; unless on the base: ``Yaba_i -= UDinv U^T``, ``f_i +=
  Yaba_i a_gf_i`` then ``f_i += UDinv u_i``, ``Yaba_parent += liMi . Yaba_i`` (Pinocchio's
  ``internal::SE3actOn``: 3x3 block products, then the lever's cross products),
  ``f_parent += liMi f_i``;
- pass 3 (base to tip): ``a_gf_i += liMi^-1 a_gf_parent`` (base: -gravity), ``ddq_i = Dinv
  u_i - UDinv . a_gf_i``, ``a_gf_i[5] += ddq_i``.

Eigen's summation orders (SSE2, 2-wide packets, no FMA), checked bit for bit against
Pinocchio by tests/stages/test_sim_stepping.py: a 6x6 matrix times a 6-vector sums each row
left to right; a 3x3 block product as in ``fusionctl.sim.chain`` (rows 0 and 1 of the
destination block left to right, row 2 as ``a0 + (a1 + a2)``); the 6-term inner product
``UDinv . a_gf`` in two packet lanes, ``(p0 + (p2 + p4)) + (p1 + (p3 + p5))``.

The ABA's helpers index the chain's arrays explicitly instead of taking array views (as
``fusionctl.sim.chain``'s helpers do): each view costs numba a reference count, and ABA took
3.1 us per call with views, 1.5 without (a microbenchmark). They also stay in this file on
purpose: numba's cache checks only the file of the function it compiled, so a compiled loop
inlining helpers from another module would keep running their old version after an edit there.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from fusionctl.core.filters.ekf_compiled import compiled as _compiled

# Python only: the kernels below call nothing of chain.py (see the module docstring)
from fusionctl.sim.chain import chain_arrays


@_compiled(inline=True)
def _sum3(a0: float, a1: float, a2: float, r: int) -> float:
    """a0 + a1 + a2 in Eigen's order for row r of a 3-row product (see the module docstring)."""
    if r < 2:
        return (a0 + a1) + a2
    return a0 + (a1 + a2)


@_compiled(inline=True)
def _add_act_inv(X: np.ndarray, x: int, src: np.ndarray, s: int, dst: np.ndarray, d: int) -> None:
    """dst[d] += X[x]^-1 src[s] (motions as rows (linear, angular)): (R^T (v - t x w), R^T w)."""
    w0, w1, w2 = src[s, 3], src[s, 4], src[s, 5]
    p0 = src[s, 0] - (X[x, 1, 3] * w2 - X[x, 2, 3] * w1)
    p1 = src[s, 1] - (X[x, 2, 3] * w0 - X[x, 0, 3] * w2)
    p2 = src[s, 2] - (X[x, 0, 3] * w1 - X[x, 1, 3] * w0)
    for r in range(3):
        dst[d, r] = dst[d, r] + ((X[x, 0, r] * p0 + X[x, 1, r] * p1) + X[x, 2, r] * p2)
        dst[d, 3 + r] = dst[d, 3 + r] + ((X[x, 0, r] * w0 + X[x, 1, r] * w1) + X[x, 2, r] * w2)


@_compiled(inline=True)
def _add_act_force(X: np.ndarray, x: int, src: np.ndarray, s: int, dst: np.ndarray, d: int) -> None:
    """dst[d] += X[x] src[s] (forces as rows (linear, angular)): (R f, R n + t x (R f))."""
    f0 = _sum3(X[x, 0, 0] * src[s, 0], X[x, 0, 1] * src[s, 1], X[x, 0, 2] * src[s, 2], 0)
    f1 = _sum3(X[x, 1, 0] * src[s, 0], X[x, 1, 1] * src[s, 1], X[x, 1, 2] * src[s, 2], 1)
    f2 = _sum3(X[x, 2, 0] * src[s, 0], X[x, 2, 1] * src[s, 1], X[x, 2, 2] * src[s, 2], 2)
    n0 = _sum3(X[x, 0, 0] * src[s, 3], X[x, 0, 1] * src[s, 4], X[x, 0, 2] * src[s, 5], 0)
    n1 = _sum3(X[x, 1, 0] * src[s, 3], X[x, 1, 1] * src[s, 4], X[x, 1, 2] * src[s, 5], 1)
    n2 = _sum3(X[x, 2, 0] * src[s, 3], X[x, 2, 1] * src[s, 4], X[x, 2, 2] * src[s, 5], 2)
    t0, t1, t2 = X[x, 0, 3], X[x, 1, 3], X[x, 2, 3]
    dst[d, 0] = dst[d, 0] + f0
    dst[d, 1] = dst[d, 1] + f1
    dst[d, 2] = dst[d, 2] + f2
    dst[d, 3] = dst[d, 3] + (n0 + (t1 * f2 - t2 * f1))
    dst[d, 4] = dst[d, 4] + (n1 + (t2 * f0 - t0 * f2))
    dst[d, 5] = dst[d, 5] + (n2 + (t0 * f1 - t1 * f0))


@_compiled(inline=True)
def _bias_force(I: np.ndarray, i: int, vel: np.ndarray, h: np.ndarray, f: np.ndarray) -> None:
    """h[i] = I_i v_i, f[i] = v_i x* h_i (the operations of ``fusionctl.sim.chain``'s
    ``_inertia_times`` and ``_motion_cross_force``)."""
    mass, c0, c1, c2 = I[i, 0], I[i, 1], I[i, 2], I[i, 3]
    v0, v1, v2, w0, w1, w2 = vel[i, 0], vel[i, 1], vel[i, 2], vel[i, 3], vel[i, 4], vel[i, 5]
    l0 = mass * (v0 - (c1 * w2 - c2 * w1))
    l1 = mass * (v1 - (c2 * w0 - c0 * w2))
    l2 = mass * (v2 - (c0 * w1 - c1 * w0))
    a0 = I[i, 4] * w0 + I[i, 5] * w1 + I[i, 7] * w2 + (c1 * l2 - c2 * l1)
    a1 = I[i, 5] * w0 + I[i, 6] * w1 + I[i, 8] * w2 + (c2 * l0 - c0 * l2)
    a2 = I[i, 7] * w0 + I[i, 8] * w1 + I[i, 9] * w2 + (c0 * l1 - c1 * l0)
    h[i, 0], h[i, 1], h[i, 2], h[i, 3], h[i, 4], h[i, 5] = l0, l1, l2, a0, a1, a2
    f[i, 0] = w1 * l2 - w2 * l1
    f[i, 1] = w2 * l0 - w0 * l2
    f[i, 2] = w0 * l1 - w1 * l0
    f[i, 3] = (w1 * a2 - w2 * a1) + (v1 * l2 - v2 * l1)
    f[i, 4] = (w2 * a0 - w0 * a2) + (v2 * l0 - v0 * l2)
    f[i, 5] = (w0 * a1 - w1 * a0) + (v0 * l1 - v1 * l0)


@_compiled(inline=True)
def _rotate_block(L: np.ndarray, x: int, src: np.ndarray, s: int, r0: int, c0: int, res: np.ndarray,
                  t0: int, u0: int, o0: int, p0: int) -> None:
    """res block (o0, p0) = (R X) R^T, X the 3x3 block (r0, c0) of src[s], R = L[x]'s
    rotation, R X written to res block (t0, u0) first (Pinocchio's temporary; Eigen's order per row)."""
    for r in range(3):
        for c in range(3):
            res[t0 + r, u0 + c] = _sum3(L[x, r, 0] * src[s, r0, c0 + c], L[x, r, 1] * src[s, r0 + 1, c0 + c],
                                        L[x, r, 2] * src[s, r0 + 2, c0 + c], r)
    for r in range(3):
        for c in range(3):
            res[o0 + r, p0 + c] = _sum3(res[t0 + r, u0] * L[x, c, 0], res[t0 + r, u0 + 1] * L[x, c, 1],
                                        res[t0 + r, u0 + 2] * L[x, c, 2], r)


@_compiled(inline=True)
def _se3_act_on(L: np.ndarray, x: int, Ia: np.ndarray, s: int, res: np.ndarray) -> None:
    """res = the 6x6 inertia Ia[s] (body frame of joint x) expressed in its parent's frame through
    L[x], Pinocchio's ``internal::SE3actOn`` step by step (blocks A, B, D of Ia[s] read; in res
    A at (0, 0), B (0, 3), C (3, 0), D (3, 3))."""
    t0, t1, t2 = L[x, 0, 3], L[x, 1, 3], L[x, 2, 3]
    _rotate_block(L, x, Ia, s, 0, 0, res, 3, 3, 0, 0)     # Do = R Ai, Ao = Do R^T
    _rotate_block(L, x, Ia, s, 0, 3, res, 3, 3, 0, 3)     # Do = R Bi, Bo = Do R^T
    _rotate_block(L, x, Ia, s, 3, 3, res, 3, 0, 3, 3)     # Co = R Di, Do = Co R^T
    for j in range(3):                                     # Do.row(j) += t x Bo.col(j)
        b0, b1, b2 = res[0, 3 + j], res[1, 3 + j], res[2, 3 + j]
        res[3 + j, 3] = res[3 + j, 3] + (t1 * b2 - t2 * b1)
        res[3 + j, 4] = res[3 + j, 4] + (t2 * b0 - t0 * b2)
        res[3 + j, 5] = res[3 + j, 5] + (t0 * b1 - t1 * b0)
    for j in range(3):                                     # Co.col(j) = t x Ao.col(j)
        a0, a1, a2 = res[0, j], res[1, j], res[2, j]
        res[3, j] = t1 * a2 - t2 * a1
        res[4, j] = t2 * a0 - t0 * a2
        res[5, j] = t0 * a1 - t1 * a0
    for r in range(3):                                     # Co += Bo^T
        for c in range(3):
            res[3 + r, c] = res[3 + r, c] + res[c, 3 + r]
    for r in range(3):                                     # Bo = Co^T
        for c in range(3):
            res[r, 3 + c] = res[3 + c, r]
    for j in range(3):                                     # Do.col(j) += t x Bo.col(j)
        b0, b1, b2 = res[0, 3 + j], res[1, 3 + j], res[2, 3 + j]
        res[3, 3 + j] = res[3, 3 + j] + (t1 * b2 - t2 * b1)
        res[4, 3 + j] = res[4, 3 + j] + (t2 * b0 - t0 * b2)
        res[5, 3 + j] = res[5, 3 + j] + (t0 * b1 - t1 * b0)


class AbaWork(NamedTuple):
    """Scratch arrays of ``aba_into`` for a chain of nj joints (``aba_work``); rows nj of ``vel``
    and ``acc`` are the base's (zero velocity, -gravity)."""

    local: np.ndarray      # (nj, 4, 4) liMi
    vel: np.ndarray        # (nj + 1, 6) v_i
    acc: np.ndarray        # (nj + 1, 6) a_gf_i
    force: np.ndarray      # (nj, 6) f_i
    momentum: np.ndarray   # (nj, 6) h_i
    inertia: np.ndarray    # (nj, 6, 6) Yaba_i
    udinv: np.ndarray      # (nj, 6) UDinv_i
    scalars: np.ndarray    # (3, nj): u_i, Dinv_i, ddq_i
    res: np.ndarray        # (6, 6)
    small: np.ndarray      # (2, 6): temporaries


def aba_work(nj: int) -> AbaWork:
    """Scratch arrays for ``aba_into`` on a chain of ``nj`` joints."""
    return AbaWork(np.zeros((nj, 4, 4)), np.zeros((nj + 1, 6)), np.zeros((nj + 1, 6)), np.zeros((nj, 6)),
                   np.zeros((nj, 6)), np.zeros((nj, 6, 6)), np.zeros((nj, 6)), np.zeros((3, nj)),
                   np.zeros((6, 6)), np.zeros((2, 6)))


@_compiled(inline=True)
def aba_into(state: np.ndarray, qi: int, vi: int, ti: int, joint_placements: np.ndarray, parents: np.ndarray,
             inertias: np.ndarray, inertia_matrices: np.ndarray, armature: np.ndarray, minus_gravity: np.ndarray,
             local: np.ndarray, vel: np.ndarray, acc: np.ndarray, force: np.ndarray, momentum: np.ndarray,
             inertia: np.ndarray, udinv: np.ndarray, scalars: np.ndarray, res: np.ndarray, small: np.ndarray) -> None:
    """``scalars[2]`` = ddq = ``pinocchio.aba(model, data, q, v, tau)`` (rad/s^2), q, v, tau the
    rows qi, vi, ti of ``state``, for the chain described by ``joint_placements`` (nj, 4, 4),
    ``parents`` (nj: index of the parent joint, -1 for the base), ``inertias`` (nj, 10:
    ``fusionctl.sim.chain``'s layout), ``inertia_matrices`` (nj, 6, 6: ``Inertia.matrix()``),
    ``armature`` (nj), ``minus_gravity`` (6: -model.gravity); the scratch arrays are ``AbaWork``'s."""
    nj = joint_placements.shape[0]
    J = joint_placements
    L = local
    for r in range(6):
        vel[nj, r] = 0.0
        acc[nj, r] = minus_gravity[r]
    for i in range(nj):                      # pass 1
        s = math.sin(state[qi, i])
        c = math.cos(state[qi, i])
        for r in range(3):
            L[i, r, 0] = c * J[i, r, 0] + s * J[i, r, 1]
            L[i, r, 2] = J[i, r, 2]
            L[i, r, 3] = J[i, r, 3]
        L[i, 0, 1] = L[i, 1, 2] * L[i, 2, 0] - L[i, 2, 2] * L[i, 1, 0]
        L[i, 1, 1] = L[i, 2, 2] * L[i, 0, 0] - L[i, 0, 2] * L[i, 2, 0]
        L[i, 2, 1] = L[i, 0, 2] * L[i, 1, 0] - L[i, 1, 2] * L[i, 0, 0]
        L[i, 3, 3] = 1.0
        p = parents[i]
        w = state[vi, i]
        for r in range(5):
            vel[i, r] = 0.0
        vel[i, 5] = w
        if p >= 0:
            _add_act_inv(L, i, vel, p, vel, i)
        acc[i, 0] = w * vel[i, 1]          # v_i x (0, w e_z), Pinocchio's alphaCross(-w, .)
        acc[i, 1] = -w * vel[i, 0]
        acc[i, 2] = 0.0
        acc[i, 3] = w * vel[i, 4]
        acc[i, 4] = -w * vel[i, 3]
        acc[i, 5] = 0.0
        for r in range(6):
            for c in range(6):
                inertia[i, r, c] = inertia_matrices[i, r, c]
        _bias_force(inertias, i, vel, momentum, force)
        scalars[0, i] = state[ti, i]
    for i in range(nj - 1, -1, -1):          # pass 2
        scalars[0, i] = scalars[0, i] - force[i, 5]
        ui = scalars[0, i]
        dinv = 1.0 / (inertia[i, 5, 5] + armature[i])
        scalars[1, i] = dinv
        for r in range(6):
            small[0, r] = inertia[i, r, 5]         # U
            udinv[i, r] = small[0, r] * dinv
        p = parents[i]
        if p < 0:
            continue
        for c in range(6):
            for r in range(6):
                inertia[i, r, c] = inertia[i, r, c] - udinv[i, r] * small[0, c]
        for r in range(6):
            x = inertia[i, r, 0] * acc[i, 0]
            for c in range(1, 6):
                x = x + inertia[i, r, c] * acc[i, c]
            force[i, r] = force[i, r] + x
        for r in range(6):
            force[i, r] = force[i, r] + udinv[i, r] * ui
        _se3_act_on(L, i, inertia, i, res)
        for r in range(6):
            for c in range(6):
                inertia[p, r, c] = inertia[p, r, c] + res[r, c]
        _add_act_force(L, i, force, i, force, p)
    for i in range(nj):                      # pass 3
        p = parents[i]
        _add_act_inv(L, i, acc, p if p >= 0 else nj, acc, i)
        dot = (udinv[i, 0] * acc[i, 0] + (udinv[i, 2] * acc[i, 2] + udinv[i, 4] * acc[i, 4])) \
            + (udinv[i, 1] * acc[i, 1] + (udinv[i, 3] * acc[i, 3] + udinv[i, 5] * acc[i, 5]))
        ddq = scalars[1, i] * scalars[0, i] - dot
        scalars[2, i] = ddq
        acc[i, 5] = acc[i, 5] + ddq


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
    that ``aba_into`` reads (``fusionctl.sim.chain.chain_arrays`` and the rest)."""
    joint_placements, parents, inertias = chain_arrays(model, "compiled ABA")
    nj = len(parents)
    return ChainDynamics(joint_placements, parents, inertias,
                         np.array([I.matrix() for I in list(model.inertias)[1:nj + 1]], dtype=float).reshape(nj, 6, 6),
                         np.array(model.armature, dtype=float), -np.array(model.gravity.vector, dtype=float))


@_compiled
def aba_batch(qvt: np.ndarray, joint_placements: np.ndarray, parents: np.ndarray, inertias: np.ndarray,
              inertia_matrices: np.ndarray, armature: np.ndarray, minus_gravity: np.ndarray, local: np.ndarray,
              vel: np.ndarray, acc: np.ndarray, force: np.ndarray, momentum: np.ndarray, inertia: np.ndarray,
              udinv: np.ndarray, scalars: np.ndarray, res: np.ndarray, small: np.ndarray, ddq: np.ndarray) -> None:
    """``aba_into`` for every k of ``qvt`` (n, 3, nj: q, v, tau), into ddq (n, nj)."""
    for k in range(qvt.shape[0]):
        aba_into(qvt[k], 0, 1, 2, joint_placements, parents, inertias, inertia_matrices, armature, minus_gravity,
                 local, vel, acc, force, momentum, inertia, udinv, scalars, res, small)
        for i in range(ddq.shape[1]):
            ddq[k, i] = scalars[2, i]


def forward_dynamics(model, q: np.ndarray, v: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """``pinocchio.aba(model, data, q[k], v[k], tau[k])`` for every row k (n, nj: rad, rad/s,
    N m), bit for bit, as (n, nj) rad/s^2. ``model``: revolute-z joints only (else ValueError)."""
    consts = chain_dynamics(model)
    nj = len(consts.parents)
    qvt = np.ascontiguousarray(np.stack([np.asarray(x, dtype=float).reshape(-1, nj) for x in (q, v, tau)], axis=1))
    ddq = np.empty((len(qvt), nj))
    aba_batch(qvt, *consts, *aba_work(nj), ddq)
    return ddq


@_compiled
def _sign(x: float) -> float:
    """np.sign of a float (+0.0 for either zero)."""
    if x > 0.0:
        return 1.0
    if x < 0.0:
        return -1.0
    return 0.0

@_compiled
def linear_torque(k: int, drive: np.ndarray, KD: np.ndarray, state: np.ndarray) -> None:
    """tau = drive[k] - K q - D v (the linear spring-damper); ``KD`` rows K, D; ``state`` rows
    q, v, tau (tau written)."""
    for i in range(6):
        state[2, i] = drive[k, i] - KD[0, i] * state[0, i] - KD[1, i] * state[1, i]

@_compiled
def linear_step(k: int, a: np.ndarray, h: float, drive: np.ndarray, KD: np.ndarray, state: np.ndarray,
                out: np.ndarray) -> None:
    """Store step k (``out[0..2, k]`` = q, v, a), advance v += h a, q += h v, and the torque of
    step k + 1 (``state`` rows q, v, tau, updated in place)."""
    for i in range(6):
        out[0, k, i] = state[0, i]
        out[1, k, i] = state[1, i]
        out[2, k, i] = a[i]
        state[1, i] = state[1, i] + h * a[i]
        state[0, i] = state[0, i] + h * state[1, i]
    if k + 1 < drive.shape[0]:
        linear_torque(k + 1, drive, KD, state)

@_compiled
def gear_torque(k: int, drive: np.ndarray, state: np.ndarray, P: np.ndarray, sigma: float) -> None:
    """The harmonic drive's torque at step k (``GearModel``): three-slope spring of the deflection
    d = q_o - q_l, Dahl hysteresis T_h z (z advanced by the deflection increment), damping.
    ``drive`` (2, n, 6): q_o, v_o; ``state`` rows q, v, z, d_prev, tau (z, d_prev, tau written);
    ``P`` rows: K1, K2, K3, T1, T2, d1, d2, T_h, D."""
    for i in range(6):
        d = drive[0, k, i] - state[0, i]
        dd = d - state[3, i]
        z = state[2, i]
        zi = z + dd / sigma * (1.0 - z * _sign(dd))
        if zi < -1.0:
            zi = -1.0
        if zi > 1.0:
            zi = 1.0
        state[2, i] = zi
        state[3, i] = d
        x = abs(d)
        if x <= P[5, i]:
            t = P[0, i] * x
        elif x <= P[6, i]:
            t = P[3, i] + P[1, i] * (x - P[5, i])
        else:
            t = P[4, i] + P[2, i] * (x - P[6, i])
        state[4, i] = _sign(d) * t + P[7, i] * zi + P[8, i] * (drive[1, k, i] - state[1, i])

@_compiled
def gear_step(k: int, a: np.ndarray, h: float, drive: np.ndarray, state: np.ndarray, P: np.ndarray, sigma: float,
              out: np.ndarray) -> None:
    """Store step k (``out[0..3, k]`` = q, v, a, tau), advance v and q, and the torque of step k + 1."""
    for i in range(6):
        out[0, k, i] = state[0, i]
        out[1, k, i] = state[1, i]
        out[2, k, i] = a[i]
        out[3, k, i] = state[4, i]
        state[1, i] = state[1, i] + h * a[i]
        state[0, i] = state[0, i] + h * state[1, i]
    if k + 1 < drive.shape[1]:
        gear_torque(k + 1, drive, state, P, sigma)


@_compiled
def linear_loop(h: float, drive: np.ndarray, KD: np.ndarray, state: np.ndarray, out: np.ndarray,
                joint_placements: np.ndarray, parents: np.ndarray, inertias: np.ndarray, inertia_matrices: np.ndarray,
                armature: np.ndarray, minus_gravity: np.ndarray, local: np.ndarray, vel: np.ndarray, acc: np.ndarray,
                force: np.ndarray, momentum: np.ndarray, inertia: np.ndarray, udinv: np.ndarray, scalars: np.ndarray,
                res: np.ndarray, small: np.ndarray) -> None:
    """All steps of the linear spring-damper joints: ``linear_torque(0)``, then per step k ABA
    (``aba_into``, the chain's constants and scratch arrays after ``out``) and ``linear_step``."""
    a = scalars[2]                           # ABA's result
    linear_torque(0, drive, KD, state)
    for k in range(drive.shape[0]):
        aba_into(state, 0, 1, 2, joint_placements, parents, inertias, inertia_matrices, armature, minus_gravity,
                 local, vel, acc, force, momentum, inertia, udinv, scalars, res, small)
        linear_step(k, a, h, drive, KD, state, out)


@_compiled
def gear_loop(h: float, drive: np.ndarray, state: np.ndarray, P: np.ndarray, sigma: float, out: np.ndarray,
              joint_placements: np.ndarray, parents: np.ndarray, inertias: np.ndarray, inertia_matrices: np.ndarray,
              armature: np.ndarray, minus_gravity: np.ndarray, local: np.ndarray, vel: np.ndarray, acc: np.ndarray,
              force: np.ndarray, momentum: np.ndarray, inertia: np.ndarray, udinv: np.ndarray, scalars: np.ndarray,
              res: np.ndarray, small: np.ndarray) -> None:
    """All steps through the harmonic drive: ``gear_torque(0)``, then per step k ABA and
    ``gear_step`` (arguments as ``linear_loop``'s)."""
    a = scalars[2]                           # ABA's result
    gear_torque(0, drive, state, P, sigma)
    for k in range(drive.shape[1]):
        aba_into(state, 0, 1, 4, joint_placements, parents, inertias, inertia_matrices, armature, minus_gravity,
                 local, vel, acc, force, momentum, inertia, udinv, scalars, res, small)
        gear_step(k, a, h, drive, state, P, sigma, out)
