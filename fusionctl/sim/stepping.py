"""Compiled (numba) integration of the flexible joints: the whole loop in one call.

The link dynamics are integrated by symplectic Euler around ABA (``fusionctl.sim.dynamics``).
Per step: the spring-damper torque, the Dahl hysteresis state, ABA, storing the states and
the Euler update. Done with numpy on 6-vectors around ``pinocchio.aba``, that was about
fifteen small-array operations (10-25 us) and a Python call of ABA (about 3 us) per step;
``linear_loop`` and ``gear_loop`` run all steps in compiled code, ABA being
``fusionctl.sim.articulated.aba_into`` (Pinocchio's ABA, bit for bit).

Every function computes exactly the expression the numpy code computed, element by element in
the same order (IEEE double, no fastmath, so no reassociation and no fused multiply-add): the
states are bit-identical to the numpy loop's, which tests/stages/test_simulate.py checks
against the reference loop kept there.

The states travel packed (``state``: q, v, ... as rows of one array; the drive as one array),
as they did when each step was a call from Python (numba unboxes every array argument on
each call from Python, about 0.1 us each).
"""

from __future__ import annotations

import numpy as np

from fusionctl.core.filters.ekf_compiled import compiled as _compiled
from fusionctl.sim.articulated import aba_into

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
