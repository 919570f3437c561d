"""Elastic joints: the link angles the encoders do not see, from the motor angles and a compliance.

The joint spring of the two-mass model (Spong 1987; ``fusionctl/sim/dynamics.py``) carries the
load torque τ, so the link sits at q = q_motor − C τ(q) with C = 1/K (rad/N m) per joint.
τ is the gravity torque g(q) at rest ("static") or the rigid-body inverse dynamics
M(q) q̈ + C(q, q̇) q̇ + g(q) of the moving arm ("dynamic"), with the encoder rates standing in
for the link rates (their difference is second order in C).
"""

from __future__ import annotations

import numpy as np
from scipy import signal

from fusionctl.core.kinematics import RobotKinematics


def deflected_angles(kin: RobotKinematics, q_motor: np.ndarray, compliance: np.ndarray | None,
                     qd: np.ndarray | None = None, qdd: np.ndarray | None = None,
                     iterations: int = 3) -> np.ndarray:
    """Link-side angles q = q_motor − C τ(q) (rad), (N, 6), by fixed-point iteration.

    τ = g(q) when ``qd``/``qdd`` are None, else M(q) q̈ + C(q, q̇) q̇ + g(q). With C ∂τ/∂q
    about 1e-3 each iteration shrinks the error a thousandfold. ``compliance`` None: no
    deflection, q_motor is returned.
    """
    q_motor = np.atleast_2d(np.asarray(q_motor, dtype=float))
    if compliance is None:
        return q_motor
    c = np.asarray(compliance, dtype=float)
    q = q_motor.copy()
    for _ in range(iterations):
        if qd is None:
            tau = np.array([kin.gravity_torque(qk) for qk in q])
        else:
            tau = np.array([kin.inverse_dynamics(q[k], qd[k], qdd[k]) for k in range(q.shape[0])])
        q = q_motor - c * tau
    return q


def smoothed_rates(t_s: np.ndarray, q: np.ndarray, qd: np.ndarray | None,
                   lowpass_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Joint rates (rad/s) and accelerations (rad/s²) from encoder samples, zero-phase filtered.

    q̇ is ``qd`` when given (RTDE actual_qd) else dq/dt; q̈ = dq̇/dt. Both pass forwards and
    backwards through a 2nd-order Butterworth low-pass at ``lowpass_hz`` (on the mean sample
    rate), which removes the differentiated encoder noise without delaying corners.
    """
    rate = qd if qd is not None else np.gradient(q, t_s, axis=0)
    acc = np.gradient(rate, t_s, axis=0)
    fs = (t_s.shape[0] - 1) / (t_s[-1] - t_s[0])
    if lowpass_hz >= 0.5 * fs or t_s.shape[0] < 16:
        return rate, acc
    sos = signal.butter(2, lowpass_hz, fs=fs, output="sos")
    return signal.sosfiltfilt(sos, rate, axis=0), signal.sosfiltfilt(sos, acc, axis=0)


DEFLECTION_MODELS = ("static", "dynamic")


def link_angles(kin: RobotKinematics, t_s: np.ndarray, q_motor: np.ndarray, compliance: np.ndarray | None, *,
                qd: np.ndarray | None = None, model: str = "dynamic", lowpass_hz: float = 20.0) -> np.ndarray:
    """Link angles (N, 6) of an encoder record: ``q_motor`` (rad) at times ``t_s`` (s).

    ``model`` "dynamic" loads the joints with the rigid-body inverse dynamics of the rates
    from ``smoothed_rates`` (``qd``: the controller's actual_qd, if recorded); "static" with
    gravity alone. ``compliance`` None returns ``q_motor``.
    """
    if model not in DEFLECTION_MODELS:
        raise ValueError(f"deflection model must be one of {DEFLECTION_MODELS}, got {model!r}")
    if compliance is None:
        return np.atleast_2d(np.asarray(q_motor, dtype=float))
    if model == "static":
        return deflected_angles(kin, q_motor, compliance)
    rate, acc = smoothed_rates(t_s, q_motor, qd, lowpass_hz)
    return deflected_angles(kin, q_motor, compliance, rate, acc)
