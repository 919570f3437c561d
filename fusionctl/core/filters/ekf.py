"""The paper's joint-space EKF with asynchronous multi-rate updates, two back-ends, RTS.

``run_ekf(meas, kin, settings, backend="fast"|"reference") -> EKFResult``

- Events of all sensors (encoder 500 Hz, optical 490 Hz, IMU 100 Hz) are merged by time;
  the filter predicts to each event's own timestamp (exact discretisation for that dt)
  and updates with that sensor alone: no resampling. Ties are processed IMU, optical,
  encoder, so the row written at a robot timestamp has seen every sample up to it.
- Updates: Joseph form ``P = (I-KH) P (I-KH)^T + K R K^T``, then symmetrised.
  Chi-square gating of the optical and IMU innovations (NIS ``y^T S^-1 y`` against the
  ``gate_probability`` quantile of chi2 with the measurement's dimension); rejected updates
  are counted and every NIS is stored. The encoders anchor the state and are always
  applied (gating them lets a filter that lags at a corner lose track for good).
- Divergence: a non-finite state, a non-positive-definite covariance (Cholesky of P at
  encoder rows, of S at every update) or encoder innovations beyond the gate more than
  ``max_inconsistent_updates`` times (a leaky count: +1 beyond, -1 inside) stop the run
  with :class:`FilterDivergence` naming the time.
- ``smoother="rts"``: Rauch-Tung-Striebel backward pass over every event.

Back-ends: ``reference`` is ``filterpy.kalman.ExtendedKalmanFilter`` with Pinocchio's
analytic derivatives (readable, slow); ``fast`` is one compiled loop (numba,
``fusionctl.core.filters.ekf_fast``) with the same arithmetic. Both share the process
model (``ekf_models.build_process``) and agree to rounding.

Units: SI, t_ns int64 ns. No file I/O.
"""

from __future__ import annotations

import numpy as np

from fusionctl.core.filters import ekf_fast
from fusionctl.core.filters.ekf_compiled import (
    SENSOR_ENCODER,
    SENSOR_IMU,
    SENSOR_OPTICAL,
    nis_summary,
)
from fusionctl.core.filters.ekf_models import (
    SENSOR_NAMES,
    PinocchioSensors,
)
from fusionctl.core.filters.ekf_problem import (
    EKFResult,
    EKFSettings,
    FilterDivergence,
    Measurements,
    Problem,
    Trace,
    divergence_at,
    link_matrices,
    merge_events,
    prepare,
    process_matrices,
)
from fusionctl.core.kinematics import RobotKinematics
from fusionctl.core.robot import N_JOINTS
from fusionctl.errors import DataError

BACKENDS = ("fast", "reference")
RTS_MEMORY_LIMIT = 8 * 2**30   # bytes of stored priors and posteriors the RTS pass may use


# --- the filterpy reference --------------------------------------------------------------------

def run_reference(pb: Problem, kin: RobotKinematics, s: EKFSettings, keep_all: bool) -> Trace:
    """The readable back-end: filterpy's ExtendedKalmanFilter, Pinocchio's derivatives."""
    from filterpy.kalman import ExtendedKalmanFilter

    n, E, N = pb.n, pb.ev_t.size, pb.z_enc.shape[0]
    sensors = PinocchioSensors(kin, s.optical_frames, s.imu_frame, s.optical_sign)
    ekf = ExtendedKalmanFilter(dim_x=n, dim_z=N_JOINTS)
    ekf.x = pb.x0.copy()
    ekf.P = pb.P0.copy()
    ekf.B = np.eye(n)
    H_enc = np.zeros((N_JOINTS, n))
    H_enc[:, :N_JOINTS] = np.eye(N_JOINTS)
    i_bias = pb.layout.i_bias
    trace = Trace(x_post=np.empty((E, n)), P_post=np.empty((E, n, n)) if keep_all else None,
                  x_prior=np.empty((E, n)) if keep_all else None,
                  P_prior=np.empty((E, n, n)) if keep_all else None,
                  P_robot=np.empty((N, n, n)), x_robot=np.empty((N, n)),
                  nis=np.full(E, np.nan), accepted=np.zeros(E, bool))
    t_prev = pb.ev_t[0]
    inconsistent = 0   # leaky count: +1 per encoder NIS beyond the gate, -1 per one inside
    for e in range(E):
        kind, idx, kr = int(pb.ev_kind[e]), int(pb.ev_idx[e]), int(pb.ev_robot[e])
        dt = (int(pb.ev_t[e]) - int(t_prev)) * 1e-9
        t_prev = pb.ev_t[e]
        if dt > 0.0:
            ekf.F, b, ekf.Q = process_matrices(pb, dt, kr)
            ekf.predict(u=b)
        if keep_all:
            trace.x_prior[e] = ekf.x
            trace.P_prior[e] = ekf.P
        if kind == SENSOR_ENCODER:
            z, R, H, h = pb.z_enc[idx], pb.R_enc, H_enc, H_enc @ ekf.x
        else:
            A, a = link_matrices(pb, kr)
            xl = A @ ekf.x + a
            if kind == SENSOR_OPTICAL:
                hl, Hl = sensors.optical(xl)
                z, R = pb.z_opt[idx], pb.R_opt
            else:
                hl, Hl = sensors.imu(xl)
                z, R = pb.z_imu[idx], pb.R_imu
            H = Hl @ A
            h = hl
            if kind == SENSOR_IMU and i_bias >= 0:
                h = hl + ekf.x[i_bias:i_bias + 3]
                H = H.copy()
                H[:, i_bias:i_bias + 3] += np.eye(3)
        if not (kind == SENSOR_ENCODER and pb.gate[SENSOR_ENCODER] < 0):
            # gate on the innovation before filterpy applies it
            S = H @ (ekf.P @ H.T) + R
            try:
                np.linalg.cholesky(S)
            except np.linalg.LinAlgError:
                raise divergence_at(pb, e, "innovation covariance not positive definite") from None
            y = z - h
            nis = float(y @ np.linalg.solve(S, y))
            trace.nis[e] = nis
            # the encoders anchor the state and are always applied; their NIS watches for divergence
            if nis <= pb.gate[kind] or kind == SENSOR_ENCODER:
                ekf.update(z, HJacobian=lambda _x, H=H: H, Hx=lambda _x, h=h: h, R=R)
                ekf.P = 0.5 * (ekf.P + ekf.P.T)
                trace.accepted[e] = True
            if kind == SENSOR_ENCODER:
                inconsistent = inconsistent + 1 if nis > pb.gate[kind] else max(0, inconsistent - 1)
                if inconsistent > pb.max_rejections:
                    raise divergence_at(pb, e, f"the encoder innovations left the chi-square gate "
                                           f"{pb.max_rejections} times more often than not")
        x, P = ekf.x, ekf.P
        if not np.all(np.isfinite(x)) or not np.all(np.isfinite(P)):
            raise divergence_at(pb, e, "state or covariance not finite")
        trace.x_post[e] = x
        if keep_all:
            trace.P_post[e] = P
        if kind == SENSOR_ENCODER:
            try:
                np.linalg.cholesky(P)
            except np.linalg.LinAlgError:
                raise divergence_at(pb, e, "covariance not positive definite") from None
            trace.x_robot[idx] = x
            trace.P_robot[idx] = P
    return trace


def rts_reference(pb: Problem, tr: Trace) -> tuple[np.ndarray, np.ndarray]:
    """RTS backward pass over every event; smoothed (x, P) at the robot rows."""
    E = pb.ev_t.size
    xs = tr.x_post[E - 1].copy()
    Ps = tr.P_post[E - 1].copy()
    x_rob = tr.x_robot.copy()
    P_rob = tr.P_robot.copy()
    for e in range(E - 1, -1, -1):
        if pb.ev_kind[e] == SENSOR_ENCODER:
            x_rob[pb.ev_idx[e]] = xs
            P_rob[pb.ev_idx[e]] = Ps
        if e == 0:
            break
        dt = (int(pb.ev_t[e]) - int(pb.ev_t[e - 1])) * 1e-9
        if dt <= 0.0:            # no prediction between e-1 and e: prior(e) = posterior(e-1)
            continue
        Phi, _, _ = process_matrices(pb, dt, int(pb.ev_robot[e]))
        Pf = tr.P_post[e - 1]
        # C = Pf Phi^T P_prior^-1  (P_prior symmetric: C^T = P_prior^-1 Phi Pf)
        C = np.linalg.solve(tr.P_prior[e], Phi @ Pf).T
        xs = tr.x_post[e - 1] + C @ (xs - tr.x_prior[e])
        Ps = Pf + C @ (Ps - tr.P_prior[e]) @ C.T
        Ps = 0.5 * (Ps + Ps.T)
    return x_rob, P_rob


# --- the entry point ----------------------------------------------------------------------------

def run_ekf(meas: Measurements, kin: RobotKinematics, settings: EKFSettings | None = None,
            backend: str = "fast") -> EKFResult:
    """Run the EKF (and the RTS smoother when ``settings.smoother == "rts"``) on ``meas``."""
    s = settings or EKFSettings()
    if backend not in BACKENDS:
        raise ValueError(f"unknown back-end {backend!r}")
    pb = prepare(meas, kin, s)
    smooth = s.smoother == "rts"
    if smooth:
        need = 2 * pb.ev_t.size * pb.n * pb.n * 8
        if need > RTS_MEMORY_LIMIT:
            raise DataError(f"RTS smoothing of {pb.ev_t.size} events keeps {need / 2**30:.1f} GiB of "
                            f"covariances (limit {RTS_MEMORY_LIMIT / 2**30:.0f} GiB); split the run or "
                            "run without smoother")
    if backend == "reference":
        tr = run_reference(pb, kin, s, keep_all=smooth)
        x_rob, P_rob = rts_reference(pb, tr) if smooth else (tr.x_robot, tr.P_robot)
    else:
        tr = ekf_fast.run_fast(pb, kin, s, keep_all=smooth)
        # without RTS the compiled loop keeps the link-side covariance itself (no (N, n, n) copy)
        x_rob, P_rob = ekf_fast.rts_fast(pb, tr) if smooth else (tr.x_robot, None)
    return build_result(pb, s, tr, x_rob, P_rob, backend)


def build_result(pb: Problem, s: EKFSettings, tr: Trace, x_rob: np.ndarray, P_rob: np.ndarray | None,
                 backend: str) -> EKFResult:
    """The EKFResult of a back-end's trace and the robot rows' (x, P) (smoothed with RTS).

    ``P_rob`` None: the link-side covariance is the trace's ``P_link`` (the fast loop's). The
    per-sensor NIS columns, counts and means by the compiled ``ekf_compiled.nis_summary``.
    """
    t = pb.t_robot.copy()
    # link side q_l = q + delta and its covariance (the fast loop sums P_link in the same order)
    q_link = x_rob[:, 0:6].copy()
    if pb.layout.elastic:
        q_link += x_rob[:, 18:24]
    if P_rob is None:
        P_link = tr.P_link
    else:
        P_link = P_rob[:, 0:6, 0:6].copy()
        if pb.layout.elastic:
            P_link += P_rob[:, 18:24, 18:24] + P_rob[:, 0:6, 18:24] + P_rob[:, 18:24, 0:6]
    columns, by_sensor, counts = nis_summary(pb.ev_t, pb.ev_kind, t, tr.nis, tr.accepted,
                                             float(pb.gate[SENSOR_ENCODER]))
    nis, gated, updates, mean_nis = {}, {}, {}, {}
    for kind, name in enumerate(SENSOR_NAMES):
        events, not_nan, attempted, applied, _ = counts[kind].tolist()
        nis[name] = columns[kind]
        updates[name] = applied
        gated[name] = attempted - applied
        # np.nanmean's arithmetic: the sum of the NIS with NaN as 0, over the count of non-NaN
        mean_nis[name] = float(np.add.reduce(by_sensor[kind, :events]) / not_nan) if attempted else None
    beyond = int(counts[SENSOR_ENCODER, 4])
    info = {"backend": backend, "events": int(pb.ev_t.size), "state_dim": pb.n,
            "updates": updates, "gated": gated, "encoder_nis_beyond_gate": beyond,
            "dropped_outside_robot_span": pb.dropped, "mean_nis": mean_nis,
            "smoother": s.smoother}
    return EKFResult(t_ns=t, x=x_rob, q_link=q_link, P_link=P_link, nis=nis, gated=gated,
                     updates=updates, info=info)


def tcp_from_result(res: EKFResult, kin: RobotKinematics, frame: str = "tool") -> tuple[np.ndarray, np.ndarray]:
    """TCP position (N, 3) m = FK(q_link) and its covariance J P J^T (N, 3, 3) m^2."""
    N = res.q_link.shape[0]
    xyz = kin.positions(res.q_link, frame)
    cov = np.empty((N, 3, 3))
    for k in range(N):
        J = kin.jacobian(res.q_link[k], frame)[:3]
        cov[k] = J @ res.P_link[k] @ J.T
    cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
    return xyz, cov


# the inputs and the prepared problem live in ekf_problem (shared with the compiled back-end)
__all__ = ["BACKENDS", "RTS_MEMORY_LIMIT", "EKFResult", "EKFSettings", "FilterDivergence", "Measurements",
           "Problem", "Trace", "build_result", "link_matrices", "merge_events", "prepare", "process_matrices",
           "run_ekf", "run_reference", "rts_reference", "tcp_from_result"]
