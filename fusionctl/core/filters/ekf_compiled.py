"""Every compiled (numba) function of the EKF in one module: process model, sensor kinematics
with forward-mode derivatives, and the fast back-end's event loop and RTS pass.

One module on purpose: numba's on-disk cache (``cache=True``) is invalidated by edits of
the file that holds a function, not of the files its callees live in, so compiled code
that calls each other must share a file. Compiled once, then loaded from the cache, which
lives in a per-user folder (``compiled_cache_dir``), never inside the installed package.
The process model is used by both back-ends; the sensor kinematics and the loop only by
the fast one (the filterpy reference uses Pinocchio).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import numpy as np
from numba import config as numba_config
from numba import njit

from fusionctl.core.robot import N_JOINTS

SENSOR_ENCODER, SENSOR_OPTICAL, SENSOR_IMU = 0, 1, 2
PROCESS_JERK, PROCESS_DYNAMICS = 0, 1
RIGID_VARIANCE = 1e-24   # rad^2 (1e-12 rad): variance of the unused deflection states of rigid joints
OK, BAD_S, NOT_FINITE, BAD_P, LOST = 0, 1, 2, 3, 4
PD_EVERY = 25   # full Cholesky of P every 25 encoder rows (50 ms at 500 Hz); variances at every row


def compiled_cache_dir() -> Path:
    """Where the compiled EKF is cached: ``NUMBA_CACHE_DIR`` if the user set it, else
    ``$XDG_CACHE_HOME/fusionctl/numba`` (``~/.cache/fusionctl/numba``).

    numba's default writes into ``__pycache__`` beside this file when that folder is
    writable, i.e. into site-packages: an uninstall then leaves those files behind, and the
    left-over ``fusionctl/`` folder shadows a later editable install as a namespace package.
    """
    if numba_config.CACHE_DIR:
        return Path(numba_config.CACHE_DIR)
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "fusionctl" / "numba"


def _compiled(fn: Callable | None = None, *, inline: bool = False) -> Callable:
    """``numba.njit(cache=True)`` with the cache in ``compiled_cache_dir()``.

    numba picks a function's cache folder when it is decorated, from its global
    ``config.CACHE_DIR``; that is set for this decoration only, so other numba users in the
    process keep their own choice. ``@_compiled(inline=True)``: inlined into its callers
    (helpers called per event: small ones, and the predict, update and sensor kinematics
    the loop calls, which inlined cost ~11 % less of the loop than as calls, same bits).
    """
    if fn is None:
        return lambda f: _compiled(f, inline=inline)
    chosen = numba_config.CACHE_DIR
    numba_config.CACHE_DIR = str(compiled_cache_dir())
    try:
        return njit(cache=True, error_model="numpy", inline="always" if inline else "never")(fn)
    finally:
        numba_config.CACHE_DIR = chosen


compiled = _compiled   # the one decorator of fusionctl's compiled code (sim/stepping.py uses it too)


# --- process ---------------------------------------------------------------------------------

@_compiled
def jerk_blocks_into(dt: float, T: np.ndarray, Qu: np.ndarray) -> None:
    """Fill the per-joint constant-jerk transition T (3x3) and unit-PSD process covariance Qu (3x3)."""
    T[:, :] = 0.0
    T[0, 0] = T[1, 1] = T[2, 2] = 1.0
    T[0, 1] = dt
    T[0, 2] = 0.5 * dt * dt
    T[1, 2] = dt
    d2 = dt * dt
    d3 = d2 * dt
    d4 = d3 * dt
    d5 = d4 * dt
    Qu[0, 0] = d5 / 20.0
    Qu[0, 1] = Qu[1, 0] = d4 / 8.0
    Qu[0, 2] = Qu[2, 0] = d3 / 6.0
    Qu[1, 1] = d3 / 3.0
    Qu[1, 2] = Qu[2, 1] = d2 / 2.0
    Qu[2, 2] = dt


@_compiled
def jerk_blocks(dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-joint constant-jerk transition T (3x3) and unit-PSD process covariance Qu (3x3)."""
    T = np.empty((3, 3))
    Qu = np.empty((3, 3))
    jerk_blocks_into(dt, T, Qu)
    return T, Qu


@_compiled
def oscillator_blocks_into(w2: float, zeta: float, dt: float, A: np.ndarray) -> None:
    """Fill A (2x2) with the exact transition of e'' = -w2 e - 2 zeta w e' over dt (0 <= zeta < 1)."""
    w = np.sqrt(w2)
    wd = w * np.sqrt(1.0 - zeta * zeta)
    s = zeta * w
    e = np.exp(-s * dt)
    c = np.cos(wd * dt)
    sn = np.sin(wd * dt)
    A[0, 0] = e * (c + s / wd * sn)
    A[0, 1] = e * sn / wd
    A[1, 0] = -e * w2 / wd * sn
    A[1, 1] = e * (c - s / wd * sn)


@_compiled
def oscillator_blocks(w2: float, zeta: float, dt: float) -> np.ndarray:
    """Exact 2x2 transition of e'' = -w2 e - 2 zeta w e' over dt (underdamped, 0 <= zeta < 1)."""
    A = np.empty((2, 2))
    oscillator_blocks_into(w2, zeta, dt, A)
    return A


@_compiled
def build_process(dt: float, n: int, process: int, jerk_psd: np.ndarray,
                  dyn_a0: np.ndarray, dyn_aq: np.ndarray, dyn_av: np.ndarray, dyn_Q: np.ndarray,
                  i_delta: int, el_n0: np.ndarray, el_m0: np.ndarray, el_w2: np.ndarray,
                  el_zeta: float, el_c: np.ndarray, el_psd: np.ndarray,
                  i_bias: int, bias_psd: float,
                  Phi: np.ndarray, b: np.ndarray, Q: np.ndarray) -> None:
    """Fill the affine transition x' = Phi x + b and its noise Q for one step of length dt.

    process PROCESS_JERK: constant jerk per joint (white jerk noise, PSD jerk_psd rad^2/s^5).
    process PROCESS_DYNAMICS (eq. 7): q and qd as above, then
        qdd' = D(q', qd', tau) ~= dyn_a0 + dyn_aq q' + dyn_av qd'
    (D linearised about the latest encoder sample: dyn_a0 is its affine offset), with
    white noise of covariance dyn_Q (6x6, (rad/s^2)^2) per step on qdd' (the torque
    uncertainty through M^-1).
    Elastic (i_delta >= 0): per joint e = delta - delta*, delta* = -c (n0 + M0 qdd), a damped
    spring (w2 rad^2/s^2, zeta) held at delta* over the step, white noise on delta_d with
    PSD el_psd (rad^2/s^3); a joint with compliance 0 is rigid (delta = 0). Bias (i_bias >= 0): random walk, PSD bias_psd (m/s^2)^2/s.
    """
    T, Qu = jerk_blocks(dt)
    Phi[:, :] = 0.0
    b[:] = 0.0
    Q[:, :] = 0.0
    for j in range(N_JOINTS):
        for r in range(3):
            for c in range(3):
                Phi[6 * r + j, 6 * c + j] = T[r, c]
                Q[6 * r + j, 6 * c + j] = jerk_psd[j] * Qu[r, c]
    if process == PROCESS_DYNAMICS:
        # rows of qdd': dyn_aq (q + dt qd + dt^2/2 qdd) + dyn_av (qd + dt qdd) + dyn_a0
        for i in range(N_JOINTS):
            b[12 + i] = dyn_a0[i]
            for j in range(N_JOINTS):
                aq = dyn_aq[i, j]
                av = dyn_av[i, j]
                Phi[12 + i, j] = aq
                Phi[12 + i, 6 + j] = aq * dt + av
                Phi[12 + i, 12 + j] = aq * 0.5 * dt * dt + av * dt
            # qdd' forgets qdd: its noise is the model's, not the jerk's
            for c in range(18):
                Q[12 + i, c] = 0.0
                Q[c, 12 + i] = 0.0
        for i in range(N_JOINTS):
            for j in range(N_JOINTS):
                Q[12 + i, 12 + j] = dyn_Q[i, j]
    if i_delta >= 0:
        for j in range(N_JOINTS):
            k0 = i_delta + j
            k1 = i_delta + 6 + j
            if not el_c[j] > 0.0:
                # a rigid joint (compliance 0): its deflection states stay at 0, decoupled,
                # with a token variance that keeps P positive definite
                Q[k0, k0] = RIGID_VARIANCE
                Q[k1, k1] = RIGID_VARIANCE
                continue
            A = oscillator_blocks(el_w2[j], el_zeta, dt)
            Phi[k0, k0] = A[0, 0]
            Phi[k0, k1] = A[0, 1]
            Phi[k1, k0] = A[1, 0]
            Phi[k1, k1] = A[1, 1]
            # delta' = A00 (delta - d*) + A01 delta_d + d*, d* = -c (n0 + M0 qdd)
            g0 = 1.0 - A[0, 0]
            g1 = -A[1, 0]
            b[k0] = -g0 * el_c[j] * el_n0[j]
            b[k1] = -g1 * el_c[j] * el_n0[j]
            for m in range(N_JOINTS):
                Phi[k0, 12 + m] = -g0 * el_c[j] * el_m0[j, m]
                Phi[k1, 12 + m] = -g1 * el_c[j] * el_m0[j, m]
            Q[k0, k0] = el_psd[j] * dt * dt * dt / 3.0
            Q[k0, k1] = Q[k1, k0] = el_psd[j] * dt * dt / 2.0
            Q[k1, k1] = el_psd[j] * dt
    if i_bias >= 0:
        for a in range(3):
            Phi[i_bias + a, i_bias + a] = 1.0
            Q[i_bias + a, i_bias + a] = bias_psd * dt


@_compiled
def link_map(n: int, i_delta: int, el_n0: np.ndarray, el_m0: np.ndarray, el_w2: np.ndarray,
             el_zeta: float, el_c: np.ndarray, A: np.ndarray, a: np.ndarray) -> None:
    """Fill the affine map from the state to the link side: (q_l, qd_l, qdd_l) = A x + a.

    Rigid: the identity on the first 18 states. Elastic: q_l = q + delta, qd_l = qd + delta_d,
    qdd_l = qdd + delta_dd with delta_dd = -w2 (delta - delta*) - 2 zeta w delta_d.
    """
    A[:, :] = 0.0
    a[:] = 0.0
    for k in range(18):
        A[k, k] = 1.0
    if i_delta >= 0:
        for j in range(N_JOINTS):
            if not el_c[j] > 0.0:      # rigid joint: link side = motor side
                continue
            w2 = el_w2[j]
            A[j, i_delta + j] = 1.0
            A[6 + j, i_delta + 6 + j] = 1.0
            A[12 + j, i_delta + j] = -w2
            A[12 + j, i_delta + 6 + j] = -2.0 * el_zeta * np.sqrt(w2)
            # -w2 * (-delta*) = -w2 c (n0 + M0 qdd)
            a[12 + j] = -w2 * el_c[j] * el_n0[j]
            for m in range(N_JOINTS):
                A[12 + j, 12 + m] += -w2 * el_c[j] * el_m0[j, m]


# --- sensor kinematics: compiled forward-mode derivatives ---------------------------------

@_compiled(inline=True)
def _cross(a, b, out):
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]


@_compiled(inline=True)
def _cross_jet(a, da, b, db, out, dout, nb, nc):
    """out = a x b and its derivative columns dout = da x b + a x db (arrays (3,), (3, 18)).

    Only the active columns are computed: the first nc of each of the first nb blocks of 6
    (q, qd, qdd); the caller knows the others are structurally zero and never reads them.
    """
    _cross(a, b, out)
    for blk in range(nb):
        for c in range(6 * blk, 6 * blk + nc):
            dout[0, c] = (da[1, c] * b[2] - da[2, c] * b[1]) + (a[1] * db[2, c] - a[2] * db[1, c])
            dout[1, c] = (da[2, c] * b[0] - da[0, c] * b[2]) + (a[2] * db[0, c] - a[0] * db[2, c])
            dout[2, c] = (da[0, c] * b[1] - da[1, c] * b[0]) + (a[0] * db[1, c] - a[1] * db[0, c])


@_compiled(inline=True)
def _add_jet(v, dv, t, dt, nb, nc):
    """v += t and dv += dt in place over the active columns (as :func:`_cross_jet`)."""
    for a in range(3):
        v[a] += t[a]
        for blk in range(nb):
            for c in range(6 * blk, 6 * blk + nc):
                dv[a, c] += dt[a, c]


@_compiled(inline=True)
def chain_frames(q, Rj, pj, Rw, pw, zw):
    """Rotation Rw (6,3,3), origin pw (6,3) and axis zw (6,3) in base of each joint frame.

    Joint i: origin p_{i-1} + R_{i-1} pj_i, rotation R_{i-1} Rj_i Rz(q_i) (R_{-1} = I, p_{-1} = 0).
    """
    for i in range(N_JOINTS):
        c_ = np.cos(q[i])   # once per joint: numba does not hoist them out of the loop over a
        s_ = np.sin(q[i])
        for a in range(3):
            if i == 0:
                pw[i, a] = pj[i, a]
                r0 = Rj[i, a, 0]
                r1 = Rj[i, a, 1]
                r2 = Rj[i, a, 2]
            else:
                R = Rw[i - 1]
                t = pw[i - 1, a]
                for c in range(3):
                    t += R[a, c] * pj[i, c]
                pw[i, a] = t
                r0 = R[a, 0] * Rj[i, 0, 0] + R[a, 1] * Rj[i, 1, 0] + R[a, 2] * Rj[i, 2, 0]
                r1 = R[a, 0] * Rj[i, 0, 1] + R[a, 1] * Rj[i, 1, 1] + R[a, 2] * Rj[i, 2, 1]
                r2 = R[a, 0] * Rj[i, 0, 2] + R[a, 1] * Rj[i, 1, 2] + R[a, 2] * Rj[i, 2, 2]
            zw[i, a] = r2
            Rw[i, a, 0] = r0 * c_ + r1 * s_
            Rw[i, a, 1] = -r0 * s_ + r1 * c_
            Rw[i, a, 2] = r2


@_compiled(inline=True)
def frame_velocity(qd, Rw, pw, zw, Rf, pf, v_loc, dv_loc, J, Vs, g):
    """Velocity (m/s) of a frame on the last link in that frame, v_loc = R_f^T v, and its
    derivatives dv_loc (3, 18) w.r.t. (q, qd, qdd), from the joint frames of :func:`chain_frames`.

    Geometric, O(joints): v = sum_k qd_k J_k with J_k = z_k x (p_f - p_k), so dv/dqd_k = J_k;
    dv/dq_j = z_j x V_j + W_j x J_j with V_j = sum_{k>j} qd_k J_k (the chain beyond joint j
    turns about z_j) and W_j = sum_{k<=j} qd_k z_k (p_f turns about z_j, the axes up to j
    stay); the frame turns with every joint: d(R_f^T v)/dq_j = R_f^T (dv/dq_j + v x z_j).
    Nothing depends on qdd. J, Vs (6, 3), g (3, 3): scratch.
    """
    R5 = Rw[N_JOINTS - 1]
    pfw, v, W = g[0], g[1], g[2]
    for a in range(3):
        pfw[a] = pw[N_JOINTS - 1, a] + (R5[a, 0] * pf[0] + R5[a, 1] * pf[1] + R5[a, 2] * pf[2])
        v[a] = 0.0
        W[a] = 0.0
    for k in range(N_JOINTS):
        d0 = pfw[0] - pw[k, 0]
        d1 = pfw[1] - pw[k, 1]
        d2 = pfw[2] - pw[k, 2]
        J[k, 0] = zw[k, 1] * d2 - zw[k, 2] * d1
        J[k, 1] = zw[k, 2] * d0 - zw[k, 0] * d2
        J[k, 2] = zw[k, 0] * d1 - zw[k, 1] * d0
    for a in range(3):
        acc = 0.0
        for k in range(N_JOINTS - 1, -1, -1):   # Vs[k] = sum over the joints beyond k
            Vs[k, a] = acc
            acc += qd[k] * J[k, a]
        v[a] = acc
    for j in range(N_JOINTS):    # Vs[j] <- dv/dq_j (Vs[j] is not read again)
        z0, z1, z2 = zw[j, 0], zw[j, 1], zw[j, 2]
        W[0] += qd[j] * z0
        W[1] += qd[j] * z1
        W[2] += qd[j] * z2
        V0, V1, V2 = Vs[j, 0], Vs[j, 1], Vs[j, 2]
        J0, J1, J2 = J[j, 0], J[j, 1], J[j, 2]
        Vs[j, 0] = (z1 * V2 - z2 * V1) + (W[1] * J2 - W[2] * J1) + (v[1] * z2 - v[2] * z1)
        Vs[j, 1] = (z2 * V0 - z0 * V2) + (W[2] * J0 - W[0] * J2) + (v[2] * z0 - v[0] * z2)
        Vs[j, 2] = (z0 * V1 - z1 * V0) + (W[0] * J1 - W[1] * J0) + (v[0] * z1 - v[1] * z0)
    for b in range(3):           # row b of R_f^T: column b of R_f = R5 Rf, in base
        f0 = R5[0, 0] * Rf[0, b] + R5[0, 1] * Rf[1, b] + R5[0, 2] * Rf[2, b]
        f1 = R5[1, 0] * Rf[0, b] + R5[1, 1] * Rf[1, b] + R5[1, 2] * Rf[2, b]
        f2 = R5[2, 0] * Rf[0, b] + R5[2, 1] * Rf[1, b] + R5[2, 2] * Rf[2, b]
        v_loc[b] = f0 * v[0] + f1 * v[1] + f2 * v[2]
        for j in range(N_JOINTS):
            dv_loc[b, j] = f0 * Vs[j, 0] + f1 * Vs[j, 1] + f2 * Vs[j, 2]
            dv_loc[b, 6 + j] = f0 * J[j, 0] + f1 * J[j, 1] + f2 * J[j, 2]
        for c in range(12, 18):
            dv_loc[b, c] = 0.0


@_compiled(inline=True)
def _cross_into(a, b, out, k):
    """out[k] = a x b (out (.., 3))."""
    out[k, 0] = a[1] * b[2] - a[2] * b[1]
    out[k, 1] = a[2] * b[0] - a[0] * b[2]
    out[k, 2] = a[0] * b[1] - a[1] * b[0]


@_compiled(inline=True)
def frame_force(qd, qdd, Rw, pw, zw, Rf, pf, gravity, f_loc, df_loc, ch, g):
    """Specific force f_loc = R_f^T (a_f - g) (m/s^2) of a frame on the last link and its
    derivatives df_loc (3, 18) w.r.t. (q, qd, qdd), analytic, O(joints), from the joint
    frames of :func:`chain_frames` (the forward-mode jets of :func:`chain_jets` and
    :func:`frame_outputs` give the same to rounding; tests/core/test_ekf_structure.py).

    Per joint k (axis z_k through p_k; omega_k, alpha_k of the link after it; v_k, a_k of
    p_k; r_k = p_f - p_k; J_k = z_k x r_k): a_f = a_k + alpha_k x r_k + omega_k x (omega_k x
    r_k) + 2 omega_k x v_rel + a_rel, where only r_k, v_rel, a_rel (the motion relative to link k)
    turn with q_k, so
    da/dq_k = alpha_k x J_k + omega_k x (omega_k x J_k) + 2 omega_k x (z_k x v_rel) + z_k x a_rel;
    a_f = J qdd + Jdot qd gives da/dqdd_k = J_k and da/dqd_k = dJ_k/dt + dv_f/dq_k with
    dJ_k/dt = (omega_k x z_k) x r_k + z_k x (v_f - v_k), dv_f/dq_k = omega_k x J_k + z_k x v_rel;
    the frame turns with every joint: d(R_f^T u)/dq_k = R_f^T (du/dq_k + u x z_k).
    ch (6, 4, 3), g (16, 3): scratch.
    """
    R5 = Rw[N_JOINTS - 1]
    for a in range(3):
        for b in range(4):
            g[b, a] = 0.0
    w, al, v, ac = g[0], g[1], g[2], g[3]
    t = g[4]
    for i in range(N_JOINTS):    # forward: the origin of joint i moves with the link before it
        if i > 0:
            for a in range(3):
                t[a] = pw[i, a] - pw[i - 1, a]
            _cross_into(w, t, g, 5)
            _cross_into(al, t, g, 6)
            _cross_into(w, g[5], g, 7)
            for a in range(3):
                v[a] += g[5, a]
                ac[a] += g[6, a] + g[7, a]
        _cross_into(w, zw[i], g, 5)
        for a in range(3):
            ch[i, 2, a] = v[a]
            ch[i, 3, a] = ac[a]
            al[a] += zw[i, a] * qdd[i] + g[5, a] * qd[i]
            w[a] += zw[i, a] * qd[i]
            ch[i, 0, a] = w[a]
            ch[i, 1, a] = al[a]
    pfw, vf, af = g[8], g[9], g[10]
    for a in range(3):
        t[a] = R5[a, 0] * pf[0] + R5[a, 1] * pf[1] + R5[a, 2] * pf[2]
        pfw[a] = pw[N_JOINTS - 1, a] + t[a]
    _cross_into(w, t, g, 5)      # omega x r
    _cross_into(w, g[5], g, 6)
    _cross_into(al, t, g, 7)
    for a in range(3):
        vf[a] = v[a] + g[5, a]
        af[a] = (ac[a] + g[7, a]) + g[6, a]
    u = g[11]
    for a in range(3):
        u[a] = af[a] - gravity[a]
    Rfw = g[12:15]
    for a in range(3):
        for b in range(3):
            Rfw[a, b] = R5[a, 0] * Rf[0, b] + R5[a, 1] * Rf[1, b] + R5[a, 2] * Rf[2, b]
    for b in range(3):
        f_loc[b] = Rfw[0, b] * u[0] + Rfw[1, b] * u[1] + Rfw[2, b] * u[2]
    cq, cqd, cqdd = g[4], g[5], g[6]      # g[4..7] reused as the columns (t no longer needed)
    for k in range(N_JOINTS):
        wk, alk, vk, ak = ch[k, 0], ch[k, 1], ch[k, 2], ch[k, 3]
        z0, z1, z2 = zw[k, 0], zw[k, 1], zw[k, 2]
        r0, r1, r2 = pfw[0] - pw[k, 0], pfw[1] - pw[k, 1], pfw[2] - pw[k, 2]
        J0, J1, J2 = z1 * r2 - z2 * r1, z2 * r0 - z0 * r2, z0 * r1 - z1 * r0
        wr0 = wk[1] * r2 - wk[2] * r1        # omega x r
        wr1 = wk[2] * r0 - wk[0] * r2
        wr2 = wk[0] * r1 - wk[1] * r0
        vr0 = vf[0] - vk[0] - wr0            # v_rel
        vr1 = vf[1] - vk[1] - wr1
        vr2 = vf[2] - vk[2] - wr2
        ww0 = wk[1] * wr2 - wk[2] * wr1      # omega x (omega x r)
        ww1 = wk[2] * wr0 - wk[0] * wr2
        ww2 = wk[0] * wr1 - wk[1] * wr0
        ar0 = alk[1] * r2 - alk[2] * r1      # alpha x r
        ar1 = alk[2] * r0 - alk[0] * r2
        ar2 = alk[0] * r1 - alk[1] * r0
        wv0 = wk[1] * vr2 - wk[2] * vr1      # omega x v_rel
        wv1 = wk[2] * vr0 - wk[0] * vr2
        wv2 = wk[0] * vr1 - wk[1] * vr0
        a0 = af[0] - ak[0] - ar0 - ww0 - 2.0 * wv0   # a_rel
        a1 = af[1] - ak[1] - ar1 - ww1 - 2.0 * wv1
        a2 = af[2] - ak[2] - ar2 - ww2 - 2.0 * wv2
        zv0 = z1 * vr2 - z2 * vr1            # z x v_rel
        zv1 = z2 * vr0 - z0 * vr2
        zv2 = z0 * vr1 - z1 * vr0
        wJ0 = wk[1] * J2 - wk[2] * J1        # omega x J
        wJ1 = wk[2] * J0 - wk[0] * J2
        wJ2 = wk[0] * J1 - wk[1] * J0
        # dq: alpha x J + omega x (omega x J) + 2 omega x (z x v_rel) + z x a_rel + u x z
        cq[0] = ((alk[1] * J2 - alk[2] * J1) + (wk[1] * wJ2 - wk[2] * wJ1)
                 + 2.0 * (wk[1] * zv2 - wk[2] * zv1) + (z1 * a2 - z2 * a1) + (u[1] * z2 - u[2] * z1))
        cq[1] = ((alk[2] * J0 - alk[0] * J2) + (wk[2] * wJ0 - wk[0] * wJ2)
                 + 2.0 * (wk[2] * zv0 - wk[0] * zv2) + (z2 * a0 - z0 * a2) + (u[2] * z0 - u[0] * z2))
        cq[2] = ((alk[0] * J1 - alk[1] * J0) + (wk[0] * wJ1 - wk[1] * wJ0)
                 + 2.0 * (wk[0] * zv1 - wk[1] * zv0) + (z0 * a1 - z1 * a0) + (u[0] * z1 - u[1] * z0))
        # dqd: (omega x z) x r + z x (v_f - v_k) + omega x J + z x v_rel
        wz0 = wk[1] * z2 - wk[2] * z1
        wz1 = wk[2] * z0 - wk[0] * z2
        wz2 = wk[0] * z1 - wk[1] * z0
        d0, d1, d2 = vf[0] - vk[0], vf[1] - vk[1], vf[2] - vk[2]
        cqd[0] = (wz1 * r2 - wz2 * r1) + (z1 * d2 - z2 * d1) + wJ0 + zv0
        cqd[1] = (wz2 * r0 - wz0 * r2) + (z2 * d0 - z0 * d2) + wJ1 + zv1
        cqd[2] = (wz0 * r1 - wz1 * r0) + (z0 * d1 - z1 * d0) + wJ2 + zv2
        cqdd[0], cqdd[1], cqdd[2] = J0, J1, J2
        for b in range(3):
            f0, f1, f2 = Rfw[0, b], Rfw[1, b], Rfw[2, b]
            df_loc[b, k] = f0 * cq[0] + f1 * cq[1] + f2 * cq[2]
            df_loc[b, 6 + k] = f0 * cqd[0] + f1 * cqd[1] + f2 * cqd[2]
            df_loc[b, 12 + k] = f0 * cqdd[0] + f1 * cqdd[1] + f2 * cqdd[2]


@_compiled
def chain_jets(q, qd, qdd, Rj, pj, Rw, pw, zw, dz, dp, mot, dmot, tmp3, tmpj):
    """Joint frames and the motion of the last link, with derivatives w.r.t. (q, qd, qdd).

    Fills Rw (6,3,3), pw (6,3), zw (6,3) (rotation, origin and axis of each joint in base),
    dz/dp (6,3,18) and mot (4,3) = (omega, alpha, v, a) of the last link at the origin of
    joint 6, dmot (4,3,18) their derivatives. Forward mode in base coordinates:
    d p/dq_k = z_k x (p - p_k) for points beyond joint k, d z_j/dq_k = z_k x z_j (k < j),
    omega_i = omega_{i-1} + z_i qd_i, alpha_i = alpha_{i-1} + z_i qdd_i + omega_{i-1} x z_i qd_i,
    a_{o,i+1} = a_{o,i} + alpha_i x r + omega_i x (omega_i x r). tmp3 (>=4,3), tmpj (>=4,3,18): scratch.

    Structure: before joint i is added, every quantity depends on joints 0..i-1 only and
    omega, v not on qdd, so only those columns are computed (the others stay exactly 0).
    """
    chain_frames(q, Rj, pj, Rw, pw, zw)
    dz[:, :, :] = 0.0
    dp[:, :, :] = 0.0
    t0, d0 = tmp3[0], tmp3[1]
    for i in range(N_JOINTS):
        for k in range(i):
            _cross(zw[k], zw[i], t0)
            for a in range(3):
                dz[i, a, k] = t0[a]
                d0[a] = pw[i, a] - pw[k, a]
            _cross(zw[k], d0, t0)
            for a in range(3):
                dp[i, a, k] = t0[a]
    mot[:, :] = 0.0
    dmot[:, :, :] = 0.0
    w, al, vo, ao = mot[0], mot[1], mot[2], mot[3]
    dw, dal, dvo, dao = dmot[0], dmot[1], dmot[2], dmot[3]
    t1, t2, r = tmp3[0], tmp3[1], tmp3[2]
    dt1, dt2, dr = tmpj[0], tmpj[1], tmpj[2]
    for i in range(N_JOINTS):
        if i > 0:  # carry the origin of joint i-1 to joint i along the link i-1
            for a in range(3):
                r[a] = pw[i, a] - pw[i - 1, a]
                for blk in range(3):
                    for c in range(6 * blk, 6 * blk + i):
                        dr[a, c] = dp[i, a, c] - dp[i - 1, a, c]
            _cross_jet(w, dw, r, dr, t1, dt1, 2, i)
            _add_jet(vo, dvo, t1, dt1, 2, i)
            _cross_jet(al, dal, r, dr, t2, dt2, 3, i)
            _add_jet(ao, dao, t2, dt2, 3, i)
            _cross_jet(w, dw, t1, dt1, t2, dt2, 2, i)
            _add_jet(ao, dao, t2, dt2, 2, i)
        zi = zw[i]
        dzi = dz[i]
        _cross_jet(w, dw, zi, dzi, t1, dt1, 2, i)   # omega_{i-1} x z_i
        for a in range(3):
            for c in range(i):       # z_i depends on q_0..q_{i-1} only
                dw[a, c] += dzi[a, c] * qd[i]
            dw[a, 6 + i] += zi[a]
            w[a] += zi[a] * qd[i]
            for c in range(i):
                dal[a, c] += dt1[a, c] * qd[i] + dzi[a, c] * qdd[i]
            for c in range(6, 6 + i):
                dal[a, c] += dt1[a, c] * qd[i]
            dal[a, 6 + i] += t1[a]
            dal[a, 12 + i] += zi[a]
            al[a] += zi[a] * qdd[i] + t1[a] * qd[i]


@_compiled(inline=True)
def _into_frame(u, du, zw, Rfw, nc, out, dout):
    """out = R_f^T u and dout = R_f^T (du + u x z_k in column k of q) over the first nc columns.

    Rfw is R_f in base; the frame turns with every joint: d(R_f^T u)/dq_k = R_f^T (du/dq_k + u x z_k).
    du is changed in place.
    """
    for k in range(N_JOINTS):
        du[0, k] += u[1] * zw[k, 2] - u[2] * zw[k, 1]
        du[1, k] += u[2] * zw[k, 0] - u[0] * zw[k, 2]
        du[2, k] += u[0] * zw[k, 1] - u[1] * zw[k, 0]
    for b in range(3):
        out[b] = Rfw[0, b] * u[0] + Rfw[1, b] * u[1] + Rfw[2, b] * u[2]
        for c in range(nc):
            dout[b, c] = Rfw[0, b] * du[0, c] + Rfw[1, b] * du[1, c] + Rfw[2, b] * du[2, c]


@_compiled
def frame_outputs(Rw, pw, zw, dp, mot, dmot, Rf, pf, gravity, v_loc, dv_loc, f_loc, df_loc,
                  tmp3, tmpj, want_v=True, want_f=True):
    """Velocity (m/s) and specific force (m/s^2) of a frame on the last link, in that frame.

    tmp3 (6, 3) and tmpj (6, 3, 18) are scratch space.

    v_loc = R_f^T v_f, f_loc = R_f^T (a_f - g) and their derivatives (3, 18) from the
    output of :func:`chain_jets`; d(R_f^T u)/dq_k = R_f^T (u x z_k). Only what is wanted is
    computed (want_v: v_loc, dv_loc; want_f: f_loc, df_loc).
    """
    w, al, vo, ao = mot[0], mot[1], mot[2], mot[3]
    dw, dal, dvo, dao = dmot[0], dmot[1], dmot[2], dmot[3]
    R5 = Rw[N_JOINTS - 1]
    r, t1, t2, vf = tmp3[0], tmp3[1], tmp3[2], tmp3[3]
    dr, dt1, dt2, dvf = tmpj[0], tmpj[1], tmpj[2], tmpj[3]
    for a in range(3):
        r[a] = R5[a, 0] * pf[0] + R5[a, 1] * pf[1] + R5[a, 2] * pf[2]
    # p_f - p_5 is rigidly attached to the last link: d/dq_k = z_k x r for every k
    dr[:, :] = 0.0
    for k in range(N_JOINTS):
        _cross(zw[k], r, t1)
        for a in range(3):
            dr[a, k] = t1[a]
    _cross_jet(w, dw, r, dr, t1, dt1, 2, N_JOINTS)   # omega x r: no qdd part
    # R_f = R_5 Rf; rotate into the frame
    Rfw = tmpj[5, :, 0:3]
    for a in range(3):
        for b in range(3):
            Rfw[a, b] = R5[a, 0] * Rf[0, b] + R5[a, 1] * Rf[1, b] + R5[a, 2] * Rf[2, b]
    if want_v:
        for a in range(3):
            vf[a] = vo[a] + t1[a]
            for c in range(12):
                dvf[a, c] = dvo[a, c] + dt1[a, c]
        _into_frame(vf, dvf, zw, Rfw, 12, v_loc, dv_loc)
        for b in range(3):
            for c in range(12, 18):
                dv_loc[b, c] = 0.0
    if want_f:
        for c in range(12, 18):       # omega x r has no qdd part
            dt1[0, c] = dt1[1, c] = dt1[2, c] = 0.0
        # a_f = a_o + alpha x r + omega x (omega x r); t1 holds omega x r
        _cross_jet(w, dw, t1, dt1, t2, dt2, 2, N_JOINTS)
        af, daf = tmp3[4], tmpj[4]
        for a in range(3):
            af[a] = ao[a] + t2[a]
            for c in range(12):
                daf[a, c] = dao[a, c] + dt2[a, c]
            for c in range(12, 18):
                daf[a, c] = dao[a, c]
        _cross_jet(al, dal, r, dr, t2, dt2, 3, N_JOINTS)
        for a in range(3):
            af[a] += t2[a] - gravity[a]
            for c in range(18):
                daf[a, c] += dt2[a, c]
        _into_frame(af, daf, zw, Rfw, 18, f_loc, df_loc)


@_compiled
def frame_kinematics(q, qd, qdd, Rj, pj, Rf, pf, gravity, v_loc, dv_loc, f_loc, df_loc):
    """Velocity and specific force of one frame on the last link, with derivatives (3, 18).

    v_loc = R_f^T v_f (frame origin velocity in the frame, m/s), f_loc = R_f^T (a_f - g)
    (m/s^2); see :func:`chain_jets` and :func:`frame_outputs` (which the fast filter calls).
    """
    Rw = np.empty((N_JOINTS, 3, 3))
    pw = np.empty((N_JOINTS, 3))
    zw = np.empty((N_JOINTS, 3))
    dz = np.empty((N_JOINTS, 3, 18))
    dp = np.empty((N_JOINTS, 3, 18))
    mot = np.empty((4, 3))
    dmot = np.empty((4, 3, 18))
    tmp3 = np.empty((6, 3))
    tmpj = np.empty((6, 3, 18))
    chain_jets(q, qd, qdd, Rj, pj, Rw, pw, zw, dz, dp, mot, dmot, tmp3, tmpj)
    frame_outputs(Rw, pw, zw, dp, mot, dmot, Rf, pf, gravity, v_loc, dv_loc, f_loc, df_loc, tmp3, tmpj)


@_compiled
def frame_position(q, Rj, pj, Rf, pf):
    """Origin of a frame on the last link in base (m)."""
    R = np.eye(3)
    p = np.zeros(3)
    for i in range(N_JOINTS):
        p = p + R @ pj[i]
        c = np.cos(q[i])
        s = np.sin(q[i])
        R = R @ Rj[i] @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return p + R @ pf



# --- the fast back-end ------------------------------------------------------------------------

@_compiled(inline=True)
def _cholesky(A, m, L):
    """The Cholesky factor of A[:m, :m] (symmetric) into L's lower triangle: A = L L^T.
    Returns False when A[:m, :m] is not positive definite."""
    for j in range(m):
        acc = A[j, j]
        for k in range(j):
            acc -= L[j, k] * L[j, k]
        if not (acc > 0.0):
            return False
        d = np.sqrt(acc)
        L[j, j] = d
        for i in range(j + 1, m):
            t = A[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / d
    return True


@_compiled
def _is_pd(A: np.ndarray, work: np.ndarray) -> bool:
    """True when the symmetric matrix A has a Cholesky factor (work: n x n scratch)."""
    return _cholesky(A, A.shape[0], work)


@_compiled(inline=True)
def _nonzero_columns(H, m, hc):
    """Indices of the columns of H[:m] with a nonzero into hc; returns how many."""
    nh = 0
    for c in range(H.shape[1]):
        for r in range(m):
            if H[r, c] != 0.0:
                hc[nh] = c
                nh += 1
                break
    return nh


@_compiled(inline=True)
def _innovation(P, H, R, m, hc, nh, HP, S, L):
    """HP = H P, S = HP H^T + R (over H's nonzero columns hc[:nh]) and its Cholesky factor L.

    Returns False when S is not positive definite.
    """
    n = P.shape[0]
    for r in range(m):
        for j in range(n):
            HP[r, j] = 0.0
        for k in range(nh):
            c = hc[k]
            hv = H[r, c]
            if hv != 0.0:
                for j in range(n):
                    HP[r, j] += hv * P[c, j]
    for r in range(m):
        for r2 in range(r + 1):
            acc = R[r, r2]
            for k in range(nh):
                c = hc[k]
                acc += HP[r, c] * H[r2, c]
            S[r, r2] = acc
            S[r2, r] = acc
    return _cholesky(S, m, L)


@_compiled(inline=True)
def _innovation_unit(P, R, m, HP, S, L):
    """:func:`_innovation` for H = [I 0] (the encoders: unit rows on the first m states).

    The general code's sums over H's nonzero columns add exact zeros (products with H's 0
    entries) besides one product with a 1, so HP = 0 + P[:m] and S = R + P[:m, :m] give the
    same bits; a non-finite entry of P[:m, :m] (which turns the general S into NaN through
    0 * inf) returns False, as the general code does.
    """
    n = P.shape[0]
    for r in range(m):
        for c in range(m):
            if not np.isfinite(P[r, c]):
                return False
        for j in range(n):
            HP[r, j] = 0.0 + P[r, j]
    for r in range(m):
        for r2 in range(r + 1):
            acc = R[r, r2] + HP[r, r2]
            S[r, r2] = acc
            S[r2, r] = acc
    return _cholesky(S, m, L)


@_compiled(inline=True)
def _solve_lower(L, m, B, n):
    """B[:m, :n] <- L^-1 B by rows (forward substitution)."""
    for r in range(m):
        d = 1.0 / L[r, r]
        for k in range(r):
            lv = L[r, k]
            for j in range(n):
                B[r, j] -= lv * B[k, j]
        for j in range(n):
            B[r, j] *= d


@_compiled(inline=True)
def _solve_upper(L, m, B, n):
    """B[:m, :n] <- L^-T B by rows (back substitution)."""
    for r in range(m - 1, -1, -1):
        d = 1.0 / L[r, r]
        for k in range(r + 1, m):
            lv = L[k, r]
            for j in range(n):
                B[r, j] -= lv * B[k, j]
        for j in range(n):
            B[r, j] *= d


@_compiled(inline=True)
def _add_gram_row(P, i, m, A, sign):
    """P[i, j] += sign A[r, i] A[r, j] for r < m and j <= i (row i's lower triangle; sign +-1).

    Two rows of A per pass over the row of P, each entry's products added in the order of
    r: the same bits as one row per pass (negation is exact), with half the loads and stores
    of P (in the loop ~5 % less time than one row per pass).
    """
    r = 0
    while r + 1 < m:
        ai = sign * A[r, i]
        bi = sign * A[r + 1, i]
        for j in range(i + 1):
            P[i, j] = (P[i, j] + ai * A[r, j]) + bi * A[r + 1, j]
        r += 2
    if r < m:
        ai = sign * A[r, i]
        for j in range(i + 1):
            P[i, j] += ai * A[r, j]


@_compiled(inline=True)
def _gram_update(P, m, U, E, with_e):
    """P <- P - U^T U (U[:m]), + E^T E (E[:m]) when ``with_e``, symmetric by construction:
    the lower triangle computed row by row (U's products, then E's, per entry) and mirrored."""
    n = P.shape[0]
    for i in range(n):
        _add_gram_row(P, i, m, U, -1.0)
        if with_e:
            _add_gram_row(P, i, m, E, 1.0)
        for j in range(i):
            P[j, i] = P[i, j]


#: E = L^T K^T - U is left out of the Joseph update when |E[:, i]|^2 <= this x P[i, i] for
#: every i: its term E^T E is then below 1e-20 sqrt(P_ii P_jj) in each entry (Cauchy-Schwarz),
#: ~1e-4 of the rounding of P itself, for any gain; a suboptimal gain (E not ~0) applies it.
JOSEPH_E_NEGLIGIBLE = 1e-20
UNIT_ROUNDOFF = 2.0 ** -53


@_compiled(inline=True)
def _solve_residual_negligible(P, m, L, KT, k2):
    """True when E = L^T K^T - U is proven negligible (``JOSEPH_E_NEGLIGIBLE``) for K^T =
    :func:`_solve_upper` of U, without forming E: O(n m) instead of E's O(n m^2).

    Back substitution is backward stable (Higham, Accuracy and Stability, thm 8.5; the
    reciprocal's rounding adds one to the count): each column k_i of the computed K^T solves
    (L + dL_i)^T k_i = u_i with |dL_i| <= gamma_{m+1} |L| entrywise, gamma_k = k u / (1 - k u).
    So E[:, i] = -dL_i^T k_i and |E[:, i]|^2 <= gamma_{m+1}^2 |L|_F^2 |k_i|^2 (no underflow
    assumed; a factor 2 covers the rounding of this bound itself). False (E must be formed) when the bound does not
    prove it for every i, or for a non-finite entry. k2 (n,): scratch.
    """
    n = P.shape[0]
    lf2 = 0.0
    for r in range(m):
        for k in range(r + 1):
            lf2 += L[r, k] * L[r, k]
    gamma = (m + 1) * UNIT_ROUNDOFF / (1.0 - (m + 1) * UNIT_ROUNDOFF)
    c = 2.0 * gamma * gamma * lf2 / JOSEPH_E_NEGLIGIBLE
    for i in range(n):
        k2[i] = KT[0, i] * KT[0, i]
    for r in range(1, m):
        for i in range(n):
            k2[i] += KT[r, i] * KT[r, i]
    proven = True
    for i in range(n):
        proven &= c * k2[i] <= P[i, i]
    return proven


@_compiled(inline=True)
def _joseph(P, m, L, U, KT, E, always, solved=False):
    """P <- (I - K H) P (I - K H)^T + K R K^T for any gain K (K^T in KT), in O(n^2 m).

    With S = H P H^T + R = L L^T, U = L^-1 H P (U[:m], given) and W = L^T K^T, Joseph's form
    P - K HP - (K HP)^T + K S K^T is P - W^T U - U^T W + W^T W = P - U^T U + E^T E with
    E = W - U (an identity: K HP = W^T U, K S K^T = W^T W). For the optimal gain E is the
    rounding in K^T = L^-T U, so E^T E is ~eps^2 of P; it is added whenever it can reach
    1e-20 of the scale of P (``JOSEPH_E_NEGLIGIBLE``) or ``always``. ``solved``: K^T is
    :func:`_solve_upper` of this U and L, so that a rounding bound can prove E negligible
    without forming it (:func:`_solve_residual_negligible`); otherwise E is formed and
    measured. The lower triangle is computed and mirrored (symmetric by construction,
    :func:`_gram_update`). E (m, n): scratch, overwritten.
    """
    n = P.shape[0]
    apply_e = always
    if always or not (solved and _solve_residual_negligible(P, m, L, KT, E[0])):
        for r in range(m):           # E = L^T K^T - U
            for j in range(n):
                E[r, j] = -U[r, j]
            for k in range(r, m):
                lv = L[k, r]
                for j in range(n):
                    E[r, j] += lv * KT[k, j]
        if not apply_e:
            for i in range(n):
                e2 = 0.0
                for r in range(m):
                    e2 += E[r, i] * E[r, i]
                if not (e2 <= JOSEPH_E_NEGLIGIBLE * P[i, i]):
                    apply_e = True
                    break
    _gram_update(P, m, U, E, apply_e)
    return apply_e


@_compiled(inline=True)
def _update(x, P, H, h, z, R, gate, nis_out, hc, HP, S, L, KT, DT, y, u, force, unit, n_fixed=0):
    """Gate and (when accepted, or ``force``) apply one update with H of m rows (m <= 6).

    ``unit``: H is [I 0] (the encoders), the innovation by :func:`_innovation_unit`.
    ``n_fixed`` > 0: the products run over the columns hc[:n_fixed] given (H's structural
    nonzeros, a superset of its nonzero columns) instead of those found in H; the same bits,
    as :func:`_innovation` skips H's zeros in HP and a column of zeros adds only exact
    zero products to S (tested).

    HP = H P, S = HP H^T + R = L L^T over H's nonzero columns, NIS = |L^-1 y|^2, K^T =
    L^-T L^-1 HP, x += K y, and the Joseph form of :func:`_joseph` (from U = L^-1 HP, solved in
    place in HP, and K; E^T E's negligibility proven by a rounding bound where it can be).
    Returns 1 applied, 0 rejected, -1 when S is not positive definite. Workspaces: hc (n,)
    int, HP, KT, DT (6, n), S, L (6, 6), y, u (6,).
    """
    n = x.shape[0]
    m = h.shape[0]
    if unit:
        if not _innovation_unit(P, R, m, HP, S, L):
            return -1
    else:
        nh = n_fixed if n_fixed > 0 else _nonzero_columns(H, m, hc)
        if not _innovation(P, H, R, m, hc, nh, HP, S, L):
            return -1
    nis = 0.0
    for r in range(m):           # u = L^-1 y, NIS = |u|^2
        y[r] = z[r] - h[r]
        t = y[r]
        for k in range(r):
            t -= L[r, k] * u[k]
        u[r] = t / L[r, r]
        nis += u[r] * u[r]
    nis_out[0] = nis
    if not (nis <= gate) and not force:
        return 0
    _solve_lower(L, m, HP, n)    # U = L^-1 HP in place, then K^T = L^-T U
    for r in range(m):
        for j in range(n):
            KT[r, j] = HP[r, j]
    _solve_upper(L, m, KT, n)
    for r in range(m):
        yr = y[r]
        for j in range(n):
            x[j] += KT[r, j] * yr
    _joseph(P, m, L, HP, KT, DT, False, True)   # DT: E's scratch
    return 1


@_compiled(inline=True)
def _predict_rigid_blocks(P, t01, t02, t12, jerk_psd, Qu):
    """P <- Phi P Phi^T + Q of the rigid constant-jerk model (Phi: T per joint, the identity on
    further states), by 3x3 blocks of the joints (j, k), k <= j, in place.

    The same floating-point operations, in the same order, as the rows-then-columns passes
    of :func:`predict_jerk` (tested bit for bit): an entry (a, b) of the lower triangle is
    row operations first, then columns, on the old P; in a block j > k the entries r < c lie
    in the upper triangle, mirrored from the lower entry (b, a), i.e. columns first then
    rows on this block. Rows >= 18 only get the column operations.
    """
    n = P.shape[0]
    for j in range(N_JOINTS):
        for k in range(j + 1):
            b00 = P[j, k]
            b01 = P[j, 6 + k]
            b02 = P[j, 12 + k]
            b10 = P[6 + j, k]
            b11 = P[6 + j, 6 + k]
            b12 = P[6 + j, 12 + k]
            b20 = P[12 + j, k]
            b21 = P[12 + j, 6 + k]
            b22 = P[12 + j, 12 + k]
            # rows first: R = T B
            r00 = b00 + (t01 * b10 + t02 * b20)
            r01 = b01 + (t01 * b11 + t02 * b21)
            r02 = b02 + (t01 * b12 + t02 * b22)
            r10 = b10 + t12 * b20
            r11 = b11 + t12 * b21
            r12 = b12 + t12 * b22
            # then columns: R T^T, the entries r >= c
            f00 = r00 + (t01 * r01 + t02 * r02)
            f10 = r10 + (t01 * r11 + t02 * r12)
            f20 = b20 + (t01 * b21 + t02 * b22)
            f11 = r11 + t12 * r12
            f21 = b21 + t12 * b22
            if j == k:
                psd = jerk_psd[j]
                f00 += psd * Qu[0, 0]
                f10 += psd * Qu[1, 0]
                f20 += psd * Qu[2, 0]
                f11 += psd * Qu[1, 1]
                f21 += psd * Qu[2, 1]
                f22 = b22 + psd * Qu[2, 2]
                P[j, j] = f00
                P[6 + j, j] = P[j, 6 + j] = f10
                P[12 + j, j] = P[j, 12 + j] = f20
                P[6 + j, 6 + j] = f11
                P[12 + j, 6 + j] = P[6 + j, 12 + j] = f21
                P[12 + j, 12 + j] = f22
                continue
            # the entries r < c: columns first (C = B T^T), then rows
            c01 = b01 + t12 * b02
            c11 = b11 + t12 * b12
            c21 = b21 + t12 * b22
            f01 = c01 + (t01 * c11 + t02 * c21)
            f02 = b02 + (t01 * b12 + t02 * b22)
            f12 = b12 + t12 * b22
            P[j, k] = P[k, j] = f00
            P[j, 6 + k] = P[6 + k, j] = f01
            P[j, 12 + k] = P[12 + k, j] = f02
            P[6 + j, k] = P[k, 6 + j] = f10
            P[6 + j, 6 + k] = P[6 + k, 6 + j] = f11
            P[6 + j, 12 + k] = P[12 + k, 6 + j] = f12
            P[12 + j, k] = P[k, 12 + j] = f20
            P[12 + j, 6 + k] = P[6 + k, 12 + j] = f21
            P[12 + j, 12 + k] = P[12 + k, 12 + j] = b22
    for i in range(18, n):           # further states: the column operations of their rows
        for k in range(N_JOINTS):
            p0 = P[i, k] + (t01 * P[i, 6 + k] + t02 * P[i, 12 + k])
            p1 = P[i, 6 + k] + t12 * P[i, 12 + k]
            P[i, k] = P[k, i] = p0
            P[i, 6 + k] = P[6 + k, i] = p1


@_compiled(inline=True)
def predict_jerk(x, P, dt, jerk_psd, i_delta, el_n0, el_m0, el_w2, el_zeta, el_c, el_psd,
                 i_bias, bias_psd, T, Qu, A2, coef):
    """The predict of process PROCESS_JERK in place, by structure (as ``build_process``).

    Phi is T (3x3) per joint on (q_j, qd_j, qdd_j), per elastic joint a 2x2 oscillator on
    (delta_j, delta_d_j) plus a row of qdd terms, 0 for a rigid joint's deflection, the
    identity on the bias. P <- Phi P by row operations, then P <- P Phi^T by the same
    operations on columns for the lower triangle, mirrored (Phi P Phi^T, no dense n x n
    product), plus Q
    (per joint 3x3 and 2x2 blocks). T, Qu (3,3), A2 (2,2), coef (6, 2, 4): scratch.
    Rigid (i_delta < 0): the same operations per 3x3 block pair by :func:`_predict_rigid_blocks`.
    """
    n = x.shape[0]
    jerk_blocks_into(dt, T, Qu)
    t01 = T[0, 1]
    t02 = T[0, 2]
    t12 = T[1, 2]
    if i_delta < 0:
        for j in range(N_JOINTS):
            x[j] = x[j] + t01 * x[6 + j] + t02 * x[12 + j]
            x[6 + j] = x[6 + j] + t12 * x[12 + j]
        _predict_rigid_blocks(P, t01, t02, t12, jerk_psd, Qu)
        if i_bias >= 0:
            for a in range(3):
                P[i_bias + a, i_bias + a] += bias_psd * dt
        return
    if i_delta >= 0:
        # per elastic joint, rows (delta_j, delta_d_j) of Phi: the 2x2 oscillator, the qdd
        # terms g_r (M0[j] . qdd) and the offset b: coef[j, r] = (A_r0, A_r1, g_r, b_r)
        for j in range(N_JOINTS):
            if not el_c[j] > 0.0:
                continue
            oscillator_blocks_into(el_w2[j], el_zeta, dt, A2)
            g0 = -(1.0 - A2[0, 0]) * el_c[j]
            g1 = A2[1, 0] * el_c[j]
            coef[j, 0, 0] = A2[0, 0]
            coef[j, 0, 1] = A2[0, 1]
            coef[j, 1, 0] = A2[1, 0]
            coef[j, 1, 1] = A2[1, 1]
            coef[j, 0, 2] = g0
            coef[j, 1, 2] = g1
            coef[j, 0, 3] = g0 * el_n0[j]
            coef[j, 1, 3] = g1 * el_n0[j]
        # --- state: deflections first (they read qdd, which the jerk model keeps) ---
        for j in range(N_JOINTS):
            k0 = i_delta + j
            k1 = i_delta + 6 + j
            if not el_c[j] > 0.0:
                x[k0] = 0.0
                x[k1] = 0.0
                continue
            sq = 0.0
            for m in range(N_JOINTS):
                sq += el_m0[j, m] * x[12 + m]
            acc0 = coef[j, 0, 3] + coef[j, 0, 2] * sq
            acc1 = coef[j, 1, 3] + coef[j, 1, 2] * sq
            e0 = x[k0]
            e1 = x[k1]
            x[k0] = acc0 + coef[j, 0, 0] * e0 + coef[j, 0, 1] * e1
            x[k1] = acc1 + coef[j, 1, 0] * e0 + coef[j, 1, 1] * e1
    for j in range(N_JOINTS):
        x[j] = x[j] + t01 * x[6 + j] + t02 * x[12 + j]
        x[6 + j] = x[6 + j] + t12 * x[12 + j]
    # --- P <- Phi P (rows), then the same on columns for the lower triangle, mirrored ---
    # a deflection row: A_r0 delta + A_r1 delta_d + g_r (M0[j] . qdd), the qdd part shared
    if i_delta >= 0:
        for j in range(N_JOINTS):
            k0 = i_delta + j
            k1 = i_delta + 6 + j
            if not el_c[j] > 0.0:
                for c in range(n):
                    P[k0, c] = 0.0
                    P[k1, c] = 0.0
                continue
            for c in range(n):
                sq = 0.0
                for m in range(N_JOINTS):
                    sq += el_m0[j, m] * P[12 + m, c]
                p0 = coef[j, 0, 0] * P[k0, c] + coef[j, 0, 1] * P[k1, c] + coef[j, 0, 2] * sq
                p1 = coef[j, 1, 0] * P[k0, c] + coef[j, 1, 1] * P[k1, c] + coef[j, 1, 2] * sq
                P[k0, c] = p0
                P[k1, c] = p1
    for j in range(N_JOINTS):
        for c in range(n):
            P[j, c] += t01 * P[6 + j, c] + t02 * P[12 + j, c]
        for c in range(n):
            P[6 + j, c] += t12 * P[12 + j, c]
    for c in range(n):              # row c of (Phi P) Phi^T, columns <= c
        if i_delta >= 0 and c >= i_delta:
            for j in range(N_JOINTS):
                k0 = i_delta + j
                k1 = i_delta + 6 + j
                if k0 > c:
                    break
                if not el_c[j] > 0.0:
                    P[c, k0] = 0.0
                    if k1 <= c:
                        P[c, k1] = 0.0
                    continue
                sq = 0.0
                for m in range(N_JOINTS):
                    sq += el_m0[j, m] * P[c, 12 + m]
                p0 = coef[j, 0, 0] * P[c, k0] + coef[j, 0, 1] * P[c, k1] + coef[j, 0, 2] * sq
                p1 = coef[j, 1, 0] * P[c, k0] + coef[j, 1, 1] * P[c, k1] + coef[j, 1, 2] * sq
                P[c, k0] = p0
                if k1 <= c:
                    P[c, k1] = p1
        for j in range(min(N_JOINTS, c + 1)):
            P[c, j] += t01 * P[c, 6 + j] + t02 * P[c, 12 + j]
            if 6 + j <= c:
                P[c, 6 + j] += t12 * P[c, 12 + j]
    for i in range(n):
        for j in range(i):
            P[j, i] = P[i, j]
    for j in range(N_JOINTS):
        for r in range(3):
            for c in range(3):
                P[6 * r + j, 6 * c + j] += jerk_psd[j] * Qu[r, c]
    if i_delta >= 0:
        for j in range(N_JOINTS):
            k0 = i_delta + j
            k1 = i_delta + 6 + j
            if not el_c[j] > 0.0:
                P[k0, k0] += RIGID_VARIANCE
                P[k1, k1] += RIGID_VARIANCE
                continue
            q = el_psd[j]
            P[k0, k0] += q * dt * dt * dt / 3.0
            P[k0, k1] += q * dt * dt / 2.0
            P[k1, k0] += q * dt * dt / 2.0
            P[k1, k1] += q * dt
    if i_bias >= 0:
        for a in range(3):
            P[i_bias + a, i_bias + a] += bias_psd * dt


@_compiled(inline=True)
def link_state(x, i_delta, el_n0, el_m0, el_w2, el_zeta, el_c, xl):
    """xl = A x + a of :func:`link_map` (link-side q, qd, qdd), without forming A."""
    for k in range(18):
        xl[k] = x[k]
    if i_delta < 0:
        return
    for j in range(N_JOINTS):
        if not el_c[j] > 0.0:
            continue
        w2 = el_w2[j]
        wc = -w2 * el_c[j]
        acc = wc * el_n0[j] - w2 * x[i_delta + j] - 2.0 * el_zeta * np.sqrt(w2) * x[i_delta + 6 + j]
        for m in range(N_JOINTS):
            acc += wc * el_m0[j, m] * x[12 + m]
        xl[j] += x[i_delta + j]
        xl[6 + j] += x[i_delta + 6 + j]
        xl[12 + j] += acc


@_compiled(inline=True)
def link_jacobian(Hl, m, i_delta, el_m0, el_w2, el_zeta, el_c, H):
    """H[:m] = Hl[:m] A with A of :func:`link_map` (every column of H written), without forming A."""
    n = H.shape[1]
    for r in range(m):
        for c in range(18):
            H[r, c] = Hl[r, c]
        for c in range(18, n):
            H[r, c] = 0.0
    if i_delta < 0:
        return
    for j in range(N_JOINTS):
        if not el_c[j] > 0.0:
            continue
        w2 = el_w2[j]
        wc = -w2 * el_c[j]
        dd = -2.0 * el_zeta * np.sqrt(w2)
        for r in range(m):
            hq = Hl[r, 12 + j]
            H[r, i_delta + j] = Hl[r, j] + hq * -w2
            H[r, i_delta + 6 + j] = Hl[r, 6 + j] + hq * dd
            for k in range(N_JOINTS):
                H[r, 12 + k] += hq * (wc * el_m0[j, k])


@_compiled
def _pattern(n, process, i_delta, i_bias, cols, nnz):
    """Row-wise structural nonzeros of the transition built by ``build_process``."""
    for i in range(n):
        nnz[i] = 0
    for j in range(6):
        for r in range(3):
            for c in range(r, 3):
                i = 6 * r + j
                if process == PROCESS_DYNAMICS and r == 2:
                    continue
                cols[i, nnz[i]] = 6 * c + j
                nnz[i] += 1
    if process == PROCESS_DYNAMICS:
        for i in range(12, 18):
            for c in range(18):
                cols[i, nnz[i]] = c
                nnz[i] += 1
    if i_delta >= 0:
        for j in range(6):
            for i in (i_delta + j, i_delta + 6 + j):
                for c in range(12, 18):
                    cols[i, nnz[i]] = c
                    nnz[i] += 1
                cols[i, nnz[i]] = i_delta + j
                nnz[i] += 1
                cols[i, nnz[i]] = i_delta + 6 + j
                nnz[i] += 1
    if i_bias >= 0:
        for a in range(3):
            cols[i_bias + a, nnz[i_bias + a]] = i_bias + a
            nnz[i_bias + a] += 1


@_compiled
def _predict(x, P, Phi, b, Q, cols, vals, nnz, xt, M):
    """x = Phi x + b; P = Phi P Phi^T + Q over the structural nonzeros (cols, nnz) of Phi.

    P symmetric: Phi P Phi^T = Phi (Phi P)^T, so both products run along contiguous rows.
    The result is symmetrised (the two triangles differ by rounding only).
    """
    n = x.shape[0]
    for i in range(n):
        for k in range(nnz[i]):
            vals[i, k] = Phi[i, cols[i, k]]
    for i in range(n):
        acc = b[i]
        for k in range(nnz[i]):
            acc += vals[i, k] * x[cols[i, k]]
        xt[i] = acc
    for i in range(n):
        x[i] = xt[i]
    for i in range(n):           # M = Phi P, row by row
        for j in range(n):
            M[i, j] = 0.0
        for k in range(nnz[i]):
            c = cols[i, k]
            v = vals[i, k]
            for j in range(n):
                M[i, j] += v * P[c, j]
    for i in range(n):           # P = M^T transposed into P, then Phi M^T into the rows of Q's copy
        for j in range(n):
            P[i, j] = M[j, i]
    for i in range(n):           # M = Phi P  (= Phi (Phi P_old)^T)
        for j in range(n):
            M[i, j] = Q[i, j]
        for k in range(nnz[i]):
            c = cols[i, k]
            v = vals[i, k]
            for j in range(n):
                M[i, j] += v * P[c, j]
    for i in range(n):
        for j in range(i + 1):
            v = 0.5 * (M[i, j] + M[j, i])
            P[i, j] = v
            P[j, i] = v


@_compiled
def _filter(ev_t, ev_kind, ev_idx, ev_robot, z_enc, z_opt, z_imu, R_enc, R_opt, R_imu, gate, x0, P0,
            process, jerk_psd, dyn_a0, dyn_aq, dyn_av, dyn_Q, i_delta, el_n0, el_m0, el_w2,
            el_zeta, el_c, el_psd, i_bias, bias_psd, max_rej,
            Rj, pj, Rf_opt, pf_opt, Rf_imu, pf_imu, gravity, sign,
            keep_all, x_post, P_post, x_prior, P_prior, x_robot, P_robot, P_link, nis, accepted):
    """The fast back-end's event loop (``ekf_fast.run_fast`` prepares its arguments).

    Writes x_robot (N, n) and P_link (N, 6, 6), the covariance of the link-side angles
    q + delta (of q when rigid, i_delta < 0), at every robot row; with ``keep_all`` (the RTS
    pass) also every event's prior and posterior and the full P_robot (N, n, n); otherwise
    x_post, P_post, x_prior, P_prior and P_robot are not touched (pass (1, ...) arrays).
    """
    n = x0.shape[0]
    E = ev_t.shape[0]
    k_os = Rf_opt.shape[0]
    x = x0.copy()
    P = P0.copy()
    Phi = np.empty((n, n))
    b = np.empty(n)
    Q = np.empty((n, n))
    cols = np.empty((n, n), np.int64)
    vals = np.empty((n, n))
    nnz = np.empty(n, np.int64)
    _pattern(n, process, i_delta, i_bias, cols, nnz)
    xt = np.empty(n)
    T3 = np.empty((3, 3))
    Qu3 = np.empty((3, 3))
    A2 = np.empty((2, 2))
    coef = np.empty((N_JOINTS, 2, 4))
    hc = np.empty(n, np.int64)
    H_opt = np.zeros((2 * k_os, n))
    h_opt = np.empty(2 * k_os)
    H_imu = np.zeros((3, n))
    h_imu = np.empty(3)
    Hl = np.empty((6, 18))
    vl = np.empty(3)
    dvl = np.empty((3, 18))
    fl = np.empty(3)
    dfl = np.empty((3, 18))
    work = np.empty((n, n))
    nis1 = np.empty(1)
    xl = np.empty(18)
    ws_HP = np.empty((6, n))
    ws_S = np.empty((6, 6))
    ws_L = np.empty((6, 6))
    ws_KT = np.empty((6, n))
    ws_M = np.empty((n, n))
    ws_DT = np.empty((6, n))
    ws_y = np.empty(6)
    ws_u = np.empty(6)
    H_enc = np.zeros((6, n))
    for j in range(6):
        H_enc[j, j] = 1.0
    h_enc = np.empty(6)
    Rw = np.empty((6, 3, 3))
    pw = np.empty((6, 3))
    zw = np.empty((6, 3))
    ch_imu = np.empty((N_JOINTS, 4, 3))
    g_imu = np.empty((16, 3))
    J6 = np.empty((6, 3))
    V6 = np.empty((6, 3))
    g3 = np.empty((3, 3))
    rejected = 0
    t_prev = ev_t[0]
    for e in range(E):
        kind = ev_kind[e]
        idx = ev_idx[e]
        kr = ev_robot[e]
        kd = kr if process == PROCESS_DYNAMICS else 0   # rows of models not in use: one (unused)
        kr = kr if i_delta >= 0 else 0
        dt = (ev_t[e] - t_prev) * 1e-9
        t_prev = ev_t[e]
        if dt > 0.0:
            if process == PROCESS_JERK:
                predict_jerk(x, P, dt, jerk_psd, i_delta, el_n0[kr], el_m0[kr], el_w2[kr], el_zeta,
                             el_c, el_psd, i_bias, bias_psd, T3, Qu3, A2, coef)
            else:
                build_process(dt, n, process, jerk_psd, dyn_a0[kd], dyn_aq[kd], dyn_av[kd], dyn_Q[kd],
                              i_delta, el_n0[kr], el_m0[kr], el_w2[kr], el_zeta, el_c, el_psd,
                              i_bias, bias_psd, Phi, b, Q)
                _predict(x, P, Phi, b, Q, cols, vals, nnz, xt, ws_M)
        if keep_all:
            x_prior[e] = x
            P_prior[e] = P
        status = 2  # no update attempted
        if kind == SENSOR_ENCODER:
            if gate[SENSOR_ENCODER] >= 0.0:
                for j in range(6):
                    h_enc[j] = x[j]
                # the encoders are always applied (force): they anchor the state
                status = _update(x, P, H_enc, h_enc, z_enc[idx], R_enc, gate[kind], nis1, hc,
                                 ws_HP, ws_S, ws_L, ws_KT, ws_DT, ws_y, ws_u, True, True)
        else:
            link_state(x, i_delta, el_n0[kr], el_m0[kr], el_w2[kr], el_zeta, el_c, xl)
            if kind == SENSOR_OPTICAL:   # velocities: the geometric Jacobian, no jets
                chain_frames(xl[0:6], Rj, pj, Rw, pw, zw)
                m = 2 * k_os
                # rigid: H is Hl, written in place (no link map), its structural nonzeros q, qd
                Ht = Hl if i_delta >= 0 else H_opt
                for k in range(k_os):
                    frame_velocity(xl[6:12], Rw, pw, zw, Rf_opt[k], pf_opt[k], vl, dvl, J6, V6, g3)
                    h_opt[2 * k] = sign * vl[0]
                    h_opt[2 * k + 1] = vl[2]
                    for c in range(18):
                        Ht[2 * k, c] = sign * dvl[0, c]
                        Ht[2 * k + 1, c] = dvl[2, c]
                Hm = H_opt
                hm = h_opt
                zm = z_opt[idx]
                Rm = R_opt
            else:
                m = 3
                chain_frames(xl[0:6], Rj, pj, Rw, pw, zw)   # analytic specific-force Jacobian
                frame_force(xl[6:12], xl[12:18], Rw, pw, zw, Rf_imu, pf_imu, gravity, fl, dfl, ch_imu, g_imu)
                for r in range(3):
                    h_imu[r] = fl[r]
                    for c in range(18):
                        Hl[r, c] = dfl[r, c]
                Hm = H_imu
                hm = h_imu
                zm = z_imu[idx]
                Rm = R_imu
            rigid_optical = kind == SENSOR_OPTICAL and i_delta < 0
            if not rigid_optical:
                link_jacobian(Hl, m, i_delta, el_m0[kr], el_w2[kr], el_zeta, el_c, Hm)   # H = Hl A
            if kind == SENSOR_IMU and i_bias >= 0:
                for r in range(3):
                    hm[r] += x[i_bias + r]
                    Hm[r, i_bias + r] += 1.0
            n_fixed = 0
            if rigid_optical:
                n_fixed = 12
                for c in range(12):
                    hc[c] = c
            status = _update(x, P, Hm, hm, zm, Rm, gate[kind], nis1, hc,
                             ws_HP, ws_S, ws_L, ws_KT, ws_DT, ws_y, ws_u, False, False, n_fixed)
        if status == -1:
            return BAD_S, e
        if status != 2:
            nis[e] = nis1[0]
            accepted[e] = status == 1
            if kind == SENSOR_ENCODER:   # leaky count of NIS beyond the gate, as the reference
                if nis1[0] > gate[kind]:
                    rejected += 1
                    if rejected > max_rej:
                        return LOST, e
                else:
                    rejected = max(0, rejected - 1)
        # the checks as and-reductions without early exits (they vectorise); v - v == 0
        # exactly when v is finite
        finite = True
        for i in range(n):
            finite &= x[i] - x[i] == 0.0
        if not finite:
            return NOT_FINITE, e
        if kind == SENSOR_ENCODER:
            # variances every time, the full Cholesky every PD_EVERY encoder rows (and the last)
            positive = True
            for i in range(n):
                positive &= (P[i, i] > 0.0) & (P[i, i] - P[i, i] == 0.0)
            if not positive:
                return BAD_P, e
            if idx % PD_EVERY == 0 or idx == x_robot.shape[0] - 1:
                for i in range(n):
                    for j in range(n):
                        finite &= P[i, j] - P[i, j] == 0.0
                if not finite:
                    return NOT_FINITE, e
                if not _is_pd(P, work):
                    return BAD_P, e
            for i in range(n):
                x_robot[idx, i] = x[i]
            if i_delta < 0:
                for a in range(6):
                    for c in range(6):
                        P_link[idx, a, c] = P[a, c]
            else:   # P_qq + ((P_dd + P_qd) + P_dq), the order of numpy's sum in ekf._result
                for a in range(6):
                    for c in range(6):
                        P_link[idx, a, c] = P[a, c] + ((P[i_delta + a, i_delta + c] + P[a, i_delta + c])
                                                       + P[i_delta + a, c])
            if keep_all:
                P_robot[idx] = P
        if keep_all:
            x_post[e] = x
            P_post[e] = P
    return OK, -1


@_compiled
def _rts(ev_t, ev_kind, ev_idx, ev_robot, process, jerk_psd, dyn_a0, dyn_aq, dyn_av, dyn_Q,
         i_delta, el_n0, el_m0, el_w2, el_zeta, el_c, el_psd, i_bias, bias_psd,
         x_post, P_post, x_prior, P_prior, x_rob, P_rob):
    E = ev_t.shape[0]
    n = x_post.shape[1]
    xs = x_post[E - 1].copy()
    Ps = P_post[E - 1].copy()
    Phi = np.empty((n, n))
    b = np.empty(n)
    Q = np.empty((n, n))
    for e in range(E - 1, -1, -1):
        if ev_kind[e] == SENSOR_ENCODER:
            x_rob[ev_idx[e]] = xs
            P_rob[ev_idx[e]] = Ps
        if e == 0:
            break
        dt = (ev_t[e] - ev_t[e - 1]) * 1e-9
        if dt <= 0.0:
            continue
        kr = ev_robot[e]
        kd = kr if process == PROCESS_DYNAMICS else 0   # as in _filter
        kr = kr if i_delta >= 0 else 0
        build_process(dt, n, process, jerk_psd, dyn_a0[kd], dyn_aq[kd], dyn_av[kd], dyn_Q[kd],
                      i_delta, el_n0[kr], el_m0[kr], el_w2[kr], el_zeta, el_c, el_psd,
                      i_bias, bias_psd, Phi, b, Q)
        Pf = P_post[e - 1]
        C = np.linalg.solve(P_prior[e], Phi @ Pf).T
        xs = x_post[e - 1] + C @ (xs - x_prior[e])
        Pn = Pf + (C @ (Ps - P_prior[e])) @ C.T
        for i in range(n):
            for j in range(n):
                Ps[i, j] = 0.5 * (Pn[i, j] + Pn[j, i])




# --- the event merge and the per-sensor NIS summary (both back-ends) --------------------------

@_compiled(inline=True)
def _first_decrease(t):
    """Index of the first sample earlier than its predecessor, -1 when t is non-decreasing."""
    for k in range(1, t.shape[0]):
        if t[k] < t[k - 1]:
            return k
    return -1


@_compiled
def merge_streams(t_robot, t_optical, t_imu):
    """Merge the sensors' sample times (int64 ns, each non-decreasing) into one event stream.

    Returns (ev_t, ev_kind, ev_idx, ev_robot, dropped, bad): the events ordered by time, then
    IMU, optical, encoder at equal times (so the robot row has seen every sample up to it),
    then sample index (the order of ``np.lexsort((idx, tie, t))``); ev_idx the index into that
    sensor's samples, ev_robot the last robot sample at or before the event
    (``searchsorted(t_robot, t, "right") - 1``); optical and IMU samples outside
    [t_robot[0], t_robot[-1]] are left out and counted in ``dropped``. ``bad`` (3,): per sensor
    (encoder, optical, IMU) the first sample whose time decreases, -1 if none; when any is
    set, nothing is merged (empty arrays). t_robot must not be empty. One linear pass.
    """
    bad = np.full(3, -1, np.int64)
    bad[SENSOR_ENCODER] = _first_decrease(t_robot)
    bad[SENSOR_OPTICAL] = _first_decrease(t_optical)
    bad[SENSOR_IMU] = _first_decrease(t_imu)
    N = t_robot.shape[0]
    if bad[0] >= 0 or bad[1] >= 0 or bad[2] >= 0:
        N = 0
    o0, o1, i0, i1 = 0, 0, 0, 0
    if N > 0:
        lo, hi = t_robot[0], t_robot[N - 1]
        o0 = np.searchsorted(t_optical, lo, side="left")
        o1 = max(o0, np.searchsorted(t_optical, hi, side="right"))
        i0 = np.searchsorted(t_imu, lo, side="left")
        i1 = max(i0, np.searchsorted(t_imu, hi, side="right"))
    dropped = (t_optical.shape[0] - (o1 - o0) + t_imu.shape[0] - (i1 - i0)) if N > 0 else 0
    E = N + (o1 - o0) + (i1 - i0)
    ev_t = np.empty(E, np.int64)
    ev_kind = np.empty(E, np.int64)
    ev_idx = np.empty(E, np.int64)
    ev_robot = np.empty(E, np.int64)
    r, o, i, last = 0, o0, i0, 0
    for e in range(E):
        # the earliest next sample; at equal times IMU, then optical, then encoder
        kind = -1
        t = np.int64(0)
        if i < i1:
            kind = SENSOR_IMU
            t = t_imu[i]
        if o < o1 and (kind < 0 or t_optical[o] < t):
            kind = SENSOR_OPTICAL
            t = t_optical[o]
        if r < N and (kind < 0 or t_robot[r] < t):
            kind = SENSOR_ENCODER
            t = t_robot[r]
        if kind == SENSOR_IMU:
            ev_idx[e] = i
            i += 1
        elif kind == SENSOR_OPTICAL:
            ev_idx[e] = o
            o += 1
        else:
            ev_idx[e] = r
            r += 1
        ev_t[e] = t
        ev_kind[e] = kind
        while last + 1 < N and t_robot[last + 1] <= t:
            last += 1
        ev_robot[e] = last
    return ev_t, ev_kind, ev_idx, ev_robot, dropped, bad


@_compiled
def nis_summary(ev_t, ev_kind, t_robot, nis, accepted, gate_encoder):
    """The per-sensor NIS columns and counts of a run, from each event's NIS (NaN: no update tried).

    Returns (columns, by_sensor, counts). columns (3, N): per sensor the NIS at the robot row
    closing each event's interval (the first robot row at or after it, the last row at most;
    a later event of the same row overwrites), NaN where that sensor had none. by_sensor
    (3, E): each sensor's NIS in event order, NaN as 0 (numpy's nanmean sums that array;
    counts[k, 0] of row k are used). counts (3, 5) int64 per sensor: events, NIS not NaN,
    NIS finite (updates tried), tried and accepted, encoder NIS beyond the gate (row 0, when
    gate_encoder >= 0).
    """
    N = t_robot.shape[0]
    E = ev_t.shape[0]
    columns = np.full((3, N), np.nan)
    by_sensor = np.zeros((3, E))
    counts = np.zeros((3, 5), np.int64)
    row = 0
    for e in range(E):
        while row < N and t_robot[row] < ev_t[e]:
            row += 1
        kind = ev_kind[e]
        v = nis[e]
        k = counts[kind, 0]
        counts[kind, 0] = k + 1
        if np.isnan(v):
            continue
        by_sensor[kind, k] = v
        counts[kind, 1] += 1
        if not np.isfinite(v):
            continue
        columns[kind, min(row, N - 1)] = v
        counts[kind, 2] += 1
        if accepted[e]:
            counts[kind, 3] += 1
        if kind == SENSOR_ENCODER and gate_encoder >= 0.0 and v > gate_encoder:
            counts[kind, 4] += 1
    return columns, by_sensor, counts


# --- the arithmetic floor (benchmark) ---------------------------------------------------------

@_compiled
def arithmetic_floor(ev_t, ev_kind, H_enc, H_opt, H_imu, R_enc, R_opt, R_imu, P0, jerk_psd,
                     joseph, x_out):
    """The filter's bare matrix algebra on the event stream of a run, for ``fusionctl bench ekf``.

    Per event: the constant-jerk predict by per-joint 3x3 blocks (the lower triangle; the
    identity on further states, which only carry their correlations), then the update of
    that sensor's size with the fixed H given (its nonzero columns only): the minimal
    P - U^T U with U = L^-1 H P (``joseph`` False) or the expanded Joseph form of
    :func:`_update` (True). No Jacobians, gating, checks or trace. Fills x_out (E, n); returns
    the trace of the last P (so that nothing is optimised away).
    """
    n = P0.shape[0]
    x = np.zeros(n)
    P = P0.copy()
    T = np.empty((3, 3))
    Qu = np.empty((3, 3))
    B = np.empty((3, 3))
    TB = np.empty((3, 3))
    HP = np.empty((6, n))
    U = np.empty((6, n))
    DT = np.empty((6, n))
    S = np.empty((6, 6))
    L = np.empty((6, 6))
    v = np.empty(6)
    cols = np.empty((3, n), np.int64)
    ncol = np.zeros(3, np.int64)
    for kind in range(3):
        H = H_enc if kind == SENSOR_ENCODER else (H_opt if kind == SENSOR_OPTICAL else H_imu)
        ncol[kind] = _nonzero_columns(H, H.shape[0], cols[kind])
    t_prev = ev_t[0]
    for e in range(ev_t.shape[0]):
        dt = (ev_t[e] - t_prev) * 1e-9
        t_prev = ev_t[e]
        if dt > 0.0:
            jerk_blocks_into(dt, T, Qu)
            for j in range(N_JOINTS):
                x[j] += dt * x[6 + j] + T[0, 2] * x[12 + j]
                x[6 + j] += dt * x[12 + j]
                for k in range(j + 1):       # block (j, k) -> T B T^T (+ Q on the diagonal)
                    for r in range(3):
                        for c in range(3):
                            B[r, c] = P[6 * r + j, 6 * c + k]
                    for c in range(3):
                        TB[0, c] = B[0, c] + dt * B[1, c] + T[0, 2] * B[2, c]
                        TB[1, c] = B[1, c] + dt * B[2, c]
                        TB[2, c] = B[2, c]
                    for r in range(3):
                        b0 = TB[r, 0] + dt * TB[r, 1] + T[0, 2] * TB[r, 2]
                        b1 = TB[r, 1] + dt * TB[r, 2]
                        b2 = TB[r, 2]
                        if j == k:
                            b0 += jerk_psd[j] * Qu[r, 0]
                            b1 += jerk_psd[j] * Qu[r, 1]
                            b2 += jerk_psd[j] * Qu[r, 2]
                        P[6 * r + j, k] = P[k, 6 * r + j] = b0
                        P[6 * r + j, 6 + k] = P[6 + k, 6 * r + j] = b1
                        P[6 * r + j, 12 + k] = P[12 + k, 6 * r + j] = b2
            for i in range(18, n):           # correlations of further states with the joints
                for j in range(N_JOINTS):
                    p0 = P[i, j] + dt * P[i, 6 + j] + T[0, 2] * P[i, 12 + j]
                    p1 = P[i, 6 + j] + dt * P[i, 12 + j]
                    P[i, j] = P[j, i] = p0
                    P[i, 6 + j] = P[6 + j, i] = p1
                P[i, i] += 1e-12 * dt
        kind = ev_kind[e]
        H = H_enc if kind == SENSOR_ENCODER else (H_opt if kind == SENSOR_OPTICAL else H_imu)
        R = R_enc if kind == SENSOR_ENCODER else (R_opt if kind == SENSOR_OPTICAL else R_imu)
        m = H.shape[0]
        _innovation(P, H, R, m, cols[kind], ncol[kind], HP, S, L)
        for r in range(m):                   # v = L^-1 y (z = 0)
            t = 0.0
            for k in range(ncol[kind]):
                t -= H[r, cols[kind, k]] * x[cols[kind, k]]
            for k in range(r):
                t -= L[r, k] * v[k]
            v[r] = t / L[r, r]
        for r in range(m):                   # U = L^-1 HP; x += U^T v
            for j in range(n):
                U[r, j] = HP[r, j]
        _solve_lower(L, m, U, n)
        for r in range(m):
            for j in range(n):
                x[j] += U[r, j] * v[r]
        if not joseph:                       # P - U^T U, lower triangle, mirrored
            _gram_update(P, m, U, U, False)
        else:
            for r in range(m):               # K^T = L^-T U
                for j in range(n):
                    DT[r, j] = U[r, j]
            _solve_upper(L, m, DT, n)
            _joseph(P, m, L, U, DT, HP, False, True)
        for j in range(n):
            x_out[e, j] = x[j]
    tr = 0.0
    for i in range(n):
        tr += P[i, i]
    return tr


@_compiled
def kinematics_floor(ev_kind, ev_robot, X, Rj, pj, Rf_opt, pf_opt, Rf_imu, pf_imu, gravity):
    """The sensor kinematics the filter cannot skip, on the event stream of a run (benchmark).

    Per optical event the joint frames and each optical frame's velocity with its Jacobian,
    per IMU event the joint frames and the specific force with its Jacobian (the loop's own
    :func:`chain_frames`, :func:`frame_velocity`, :func:`frame_force`), at the states X (N, 18)
    of the event's robot row; encoder events need none. No H assembly, update or checks.
    Returns a sum of the outputs (so that nothing is optimised away).
    """
    k_os = Rf_opt.shape[0]
    Rw = np.empty((N_JOINTS, 3, 3))
    pw = np.empty((N_JOINTS, 3))
    zw = np.empty((N_JOINTS, 3))
    vl = np.empty(3)
    dvl = np.empty((3, 18))
    fl = np.empty(3)
    dfl = np.empty((3, 18))
    J6 = np.empty((N_JOINTS, 3))
    V6 = np.empty((N_JOINTS, 3))
    g3 = np.empty((3, 3))
    ch = np.empty((N_JOINTS, 4, 3))
    g16 = np.empty((16, 3))
    acc = 0.0
    for e in range(ev_kind.shape[0]):
        kind = ev_kind[e]
        if kind == SENSOR_ENCODER:
            continue
        xs = X[ev_robot[e]]
        chain_frames(xs[0:6], Rj, pj, Rw, pw, zw)
        if kind == SENSOR_OPTICAL:
            for k in range(k_os):
                frame_velocity(xs[6:12], Rw, pw, zw, Rf_opt[k], pf_opt[k], vl, dvl, J6, V6, g3)
                acc += vl[0] + dvl[2, 0]
        else:
            frame_force(xs[6:12], xs[12:18], Rw, pw, zw, Rf_imu, pf_imu, gravity, fl, dfl, ch, g16)
            acc += fl[0] + dfl[2, 0]
    return acc
