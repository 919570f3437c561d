"""Compiled (numba) arithmetic of one integration step of the flexible joints.

The link dynamics are integrated by symplectic Euler around Pinocchio's ABA, one call per step
(``fusionctl.sim.dynamics``). ABA itself cannot run inside numba, but everything around it
can: the spring-damper torque, the Dahl hysteresis state, storing the states and the Euler
update. Done with numpy on 6-vectors, that was about fifteen small-array operations per step
(10-25 us), several times the ABA call (about 3 us); here it is one compiled call.

Every function computes exactly the expression the numpy code computed, element by element in
the same order (IEEE double, no fastmath, so no reassociation and no fused multiply-add): the
states are bit-identical to the numpy loop's, which tests/stages/test_simulate.py checks
against the reference loop kept there.

The states travel packed (``state``: q, v, ... as rows of one array; the drive as one array):
numba unboxes every array argument on each call, about 0.1 us each, so seven arguments per
step instead of twelve to fourteen.
"""

from __future__ import annotations

import numpy as np

from fusionctl.core.filters.ekf_compiled import compiled as _compiled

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
