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
def linear_torque(k: int, drive: np.ndarray, K: np.ndarray, D: np.ndarray, q: np.ndarray, v: np.ndarray,
                  tau: np.ndarray) -> None:
    """tau = drive[k] - K q - D v (the linear spring-damper)."""
    for i in range(6):
        tau[i] = drive[k, i] - K[i] * q[i] - D[i] * v[i]

@_compiled
def linear_step(k: int, a: np.ndarray, h: float, drive: np.ndarray, K: np.ndarray, D: np.ndarray,
                q: np.ndarray, v: np.ndarray, tau: np.ndarray, ql: np.ndarray, vl: np.ndarray,
                al: np.ndarray) -> None:
    """Store step k (q, v, a), advance v += h a, q += h v, and the torque of step k + 1."""
    for i in range(6):
        ql[k, i] = q[i]
        vl[k, i] = v[i]
        al[k, i] = a[i]
        v[i] = v[i] + h * a[i]
        q[i] = q[i] + h * v[i]
    if k + 1 < drive.shape[0]:
        for i in range(6):
            tau[i] = drive[k + 1, i] - K[i] * q[i] - D[i] * v[i]

@_compiled
def gear_torque(k: int, qo: np.ndarray, vo: np.ndarray, q: np.ndarray, v: np.ndarray, z: np.ndarray,
                d_prev: np.ndarray, P: np.ndarray, sigma: float, tau: np.ndarray) -> None:
    """The harmonic drive's torque at step k (``GearModel``): three-slope spring of the deflection
    d = q_o - q_l, Dahl hysteresis T_h z (z advanced by the deflection increment), damping.
    ``P`` rows: K1, K2, K3, T1, T2, d1, d2, T_h, D."""
    for i in range(6):
        d = qo[k, i] - q[i]
        dd = d - d_prev[i]
        zi = z[i] + dd / sigma * (1.0 - z[i] * _sign(dd))
        if zi < -1.0:
            zi = -1.0
        if zi > 1.0:
            zi = 1.0
        z[i] = zi
        d_prev[i] = d
        x = abs(d)
        if x <= P[5, i]:
            t = P[0, i] * x
        elif x <= P[6, i]:
            t = P[3, i] + P[1, i] * (x - P[5, i])
        else:
            t = P[4, i] + P[2, i] * (x - P[6, i])
        tau[i] = _sign(d) * t + P[7, i] * zi + P[8, i] * (vo[k, i] - v[i])

@_compiled
def gear_step(k: int, a: np.ndarray, h: float, qo: np.ndarray, vo: np.ndarray, q: np.ndarray, v: np.ndarray,
              z: np.ndarray, d_prev: np.ndarray, P: np.ndarray, sigma: float, tau: np.ndarray,
              out: np.ndarray) -> None:
    """Store step k (``out[0..3, k]`` = q, v, a, tau), advance v and q, and the torque of step k + 1."""
    for i in range(6):
        out[0, k, i] = q[i]
        out[1, k, i] = v[i]
        out[2, k, i] = a[i]
        out[3, k, i] = tau[i]
        v[i] = v[i] + h * a[i]
        q[i] = q[i] + h * v[i]
    if k + 1 < qo.shape[0]:
        gear_torque(k + 1, qo, vo, q, v, z, d_prev, P, sigma, tau)
