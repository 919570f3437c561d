"""The fast EKF back-end: the whole event loop in one compiled (numba) function.

Same model and formulas as the filterpy reference in ``fusionctl.core.filters.ekf``
(predict ``x = Phi x + b``, ``P = Phi P Phi^T + Q``; Joseph-form update, symmetrised),
but with no Python per event: the sensor kinematics are ``ekf_compiled.frame_velocity`` and
``frame_force`` (geometric and analytic Jacobians of the same chain Pinocchio builds),
matrices are preallocated, products skip the transition's structural zeros, and positive
definiteness is checked with an in-place Cholesky. The compiled code is
``fusionctl.core.filters.ekf_compiled``; this module prepares its arguments, and the
benchmark's passes (``floor_pass``, ``kinematics_pass``).
"""

from __future__ import annotations

import weakref

import numpy as np

from fusionctl.core.filters.ekf_compiled import (
    BAD_P,
    BAD_S,
    LOST,
    NOT_FINITE,
    OK,
    _filter,
    _rts,
    arithmetic_floor,
    kinematics_floor,
)
from fusionctl.core.filters.ekf_models import Chain
from fusionctl.core.filters.ekf_problem import (
    EKFSettings,
    FilterDivergence,
    Problem,
    Trace,
    divergence_at,
)
from fusionctl.core.kinematics import RobotKinematics
from fusionctl.core.robot import N_JOINTS

_WHAT = {BAD_S: "innovation covariance not positive definite", NOT_FINITE: "state or covariance not finite",
         BAD_P: "covariance not positive definite"}


_CHAINS: "weakref.WeakKeyDictionary[RobotKinematics, tuple[object, Chain]]" = weakref.WeakKeyDictionary()


def chain_of(kin: RobotKinematics) -> Chain:
    """``Chain.from_kinematics(kin)``, kept while ``kin`` lives and holds the same model object
    (RobotKinematics builds its Pinocchio model once, in ``__init__``)."""
    hit = _CHAINS.get(kin)
    if hit is not None and hit[0] is kin.model:
        return hit[1]
    chain = Chain.from_kinematics(kin)
    _CHAINS[kin] = (kin.model, chain)
    return chain


def run_fast(pb: Problem, kin: RobotKinematics, s: EKFSettings, keep_all: bool) -> Trace:
    """Run the compiled filter on a prepared problem; FilterDivergence on failure."""
    chain = chain_of(kin)
    Rf_opt, pf_opt, Rf_imu, pf_imu = sensor_frames(kin, s)
    n, E, N = pb.n, pb.ev_t.size, pb.z_enc.shape[0]
    # without RTS only the robot rows' state and link-side covariance are kept: the (1, ...)
    # arrays are placeholders the compiled loop does not touch
    full = (E, N) if keep_all else (1, 1)
    trace = Trace(x_post=np.empty((full[0], n)), P_post=np.empty((full[0], n, n)),
                  x_prior=np.empty((full[0], n)), P_prior=np.empty((full[0], n, n)),
                  P_robot=np.empty((full[1], n, n)), x_robot=np.empty((N, n)),
                  nis=np.full(E, np.nan), accepted=np.zeros(E, np.bool_), P_link=np.empty((N, N_JOINTS, N_JOINTS)))
    status, e = _filter(
        pb.ev_t, pb.ev_kind, pb.ev_idx, pb.ev_robot, pb.z_enc, np.ascontiguousarray(pb.z_opt),
        np.ascontiguousarray(pb.z_imu), pb.R_enc, pb.R_opt, pb.R_imu, pb.gate, pb.x0, pb.P0,
        pb.process, pb.jerk_psd, pb.dyn_a0, pb.dyn_aq, pb.dyn_av, pb.dyn_Q, pb.layout.i_delta,
        pb.el_n0, pb.el_m0, pb.el_w2, pb.el_zeta, pb.el_c, pb.el_psd, pb.layout.i_bias, pb.bias_psd,
        pb.max_rejections, chain.Rj, chain.pj, Rf_opt, pf_opt, Rf_imu, pf_imu, chain.gravity,
        float(s.optical_sign), keep_all,
        trace.x_post, trace.P_post, trace.x_prior, trace.P_prior, trace.x_robot, trace.P_robot,
        trace.P_link, trace.nis, trace.accepted)
    if status == LOST:
        raise divergence_at(pb, e, f"the encoder innovations left the chi-square gate {pb.max_rejections} "
                               "times more often than not")
    if status != OK:
        raise divergence_at(pb, e, _WHAT[status])
    if not keep_all:
        trace.x_post = trace.P_post = trace.x_prior = trace.P_prior = trace.P_robot = None
    return trace


def rts_fast(pb: Problem, tr: Trace) -> tuple[np.ndarray, np.ndarray]:
    """Compiled RTS backward pass; smoothed (x, P) at the robot rows."""
    x_rob, P_rob = tr.x_robot.copy(), tr.P_robot.copy()
    _rts(pb.ev_t, pb.ev_kind, pb.ev_idx, pb.ev_robot, pb.process, pb.jerk_psd, pb.dyn_a0, pb.dyn_aq,
         pb.dyn_av, pb.dyn_Q, pb.layout.i_delta, pb.el_n0, pb.el_m0, pb.el_w2, pb.el_zeta,
         pb.el_c, pb.el_psd, pb.layout.i_bias, pb.bias_psd, tr.x_post, tr.P_post, tr.x_prior,
         tr.P_prior, x_rob, P_rob)
    return x_rob, P_rob


def floor_inputs(pb: Problem) -> tuple[np.ndarray, ...]:
    """The fixed (H_enc, H_opt, H_imu) of :func:`floor_pass` and its output array (E, n).

    H of each sensor has the nonzero columns of the real one: the encoders' unit rows; the
    optical rows on q, qd (and the deflections), the IMU rows on q, qd, qdd (deflections,
    bias); values of order 1 from a fixed seed. Built once, outside the timed floor.
    """
    n = pb.n
    rng = np.random.default_rng(0)
    H_enc = np.zeros((6, n))
    H_enc[:, :6] = np.eye(6)
    opt_cols = list(range(12))
    imu_cols = list(range(18))
    if pb.layout.i_delta >= 0:
        opt_cols += list(range(pb.layout.i_delta, pb.layout.i_delta + 12))
        imu_cols += list(range(pb.layout.i_delta, pb.layout.i_delta + 12))
    if pb.layout.i_bias >= 0:
        imu_cols += list(range(pb.layout.i_bias, pb.layout.i_bias + 3))
    H_opt = np.zeros((pb.R_opt.shape[0], n))
    H_opt[:, opt_cols] = rng.uniform(-1.0, 1.0, (H_opt.shape[0], len(opt_cols)))
    H_imu = np.zeros((3, n))
    H_imu[:, imu_cols] = rng.uniform(-1.0, 1.0, (3, len(imu_cols)))
    return H_enc, H_opt, H_imu, np.empty((pb.ev_t.size, n))


def floor_pass(pb: Problem, joseph: bool, inputs: tuple[np.ndarray, ...] | None = None) -> float:
    """One pass of ``ekf_compiled.arithmetic_floor`` over the problem's events (for the benchmark),
    with the H of :func:`floor_inputs` (``inputs``: built once by it, else here)."""
    H_enc, H_opt, H_imu, x_out = floor_inputs(pb) if inputs is None else inputs
    return arithmetic_floor(pb.ev_t, pb.ev_kind, H_enc, H_opt, H_imu, pb.R_enc, pb.R_opt, pb.R_imu, pb.P0,
                            pb.jerk_psd, joseph, x_out)


def sensor_frames(kin: RobotKinematics, s: EKFSettings) -> tuple[np.ndarray, ...]:
    """(Rf_opt (k, 3, 3), pf_opt (k, 3), Rf_imu, pf_imu) of the settings' frames on the last link."""
    chain = chain_of(kin)
    for f in (*s.optical_frames, s.imu_frame):
        if f not in chain.frames:
            raise ValueError(f"frame '{f}' is not on the last link of the robot model")
    Rf_opt = np.ascontiguousarray([chain.frames[f][0] for f in s.optical_frames]).reshape(-1, 3, 3)
    pf_opt = np.ascontiguousarray([chain.frames[f][1] for f in s.optical_frames]).reshape(-1, 3)
    Rf_imu, pf_imu = chain.frames[s.imu_frame]
    return Rf_opt, pf_opt, np.ascontiguousarray(Rf_imu), np.ascontiguousarray(pf_imu)


def kinematics_pass(pb: Problem, kin: RobotKinematics, s: EKFSettings, x_robot: np.ndarray) -> float:
    """One pass of ``ekf_compiled.kinematics_floor`` over the problem's events (for the benchmark):
    the optical and IMU measurement functions and Jacobians at the states x_robot (N, >= 18)."""
    chain = chain_of(kin)
    return kinematics_floor(pb.ev_kind, pb.ev_robot, np.ascontiguousarray(x_robot[:, :18]), chain.Rj, chain.pj,
                            *sensor_frames(kin, s), chain.gravity)


__all__ = ["FilterDivergence", "floor_inputs", "floor_pass", "kinematics_pass", "rts_fast", "run_fast",
           "sensor_frames"]
