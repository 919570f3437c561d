"""The elastic joint's mode in ekf-elastic (issue 15, item 7): its squared frequency is the
driving-point value (M^-1)_jj / c_j, checked against the linearised two-mass model.

The reference: one elastic joint j (motor side held by the servo, spring K_j = 1/c_j), every
other joint free of torque. Linearised about rest, M(q) dq'' = -K_j e_j e_j^T dq, so the
system's only oscillating mode has omega^2 = the non-zero generalised eigenvalue of
(K_j e_j e_j^T, M). The test derives it with a generalised eigen-solver and, for one joint, by
integrating the linear ODE and counting zero crossings; neither uses the filter's formula.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import linalg

from fusionctl.core.filters.ekf import EKFSettings, Measurements, prepare
from fusionctl.core.kinematics import RobotKinematics
from fusionctl.robots import load_robot, load_tool

Q0 = np.array([-0.2, -1.8, 2.0, -1.8, -1.5708, 1.36])
K = np.array([2.0e4, 2.0e4, 1.5e4, 4.0e3, 4.0e3, 3.0e3])   # N m/rad: not the simulator's


@pytest.fixture(scope="module")
def kin() -> RobotKinematics:
    return RobotKinematics(load_robot("ur5e"), None, load_tool("sensing-unit"))


def _filter_w2(kin: RobotKinematics, compliance: np.ndarray) -> np.ndarray:
    meas = Measurements(t_robot_ns=np.array([0, 2_000_000], np.int64), q_encoder=np.vstack([Q0, Q0]))
    pb = prepare(meas, kin, EKFSettings(elastic=True, compliance=tuple(compliance)))
    return pb.el_w2[0]


def _two_mass_w2(M: np.ndarray, j: int, k: float) -> float:
    stiff = np.zeros((6, 6))
    stiff[j, j] = k
    lam = np.real(linalg.eigvals(stiff, M))
    lam = lam[np.abs(lam) > 1e-9 * k]
    assert lam.size == 1
    return float(lam[0])


@pytest.mark.parametrize("j", range(6))
def test_each_joints_mode_is_the_two_mass_models_eigenfrequency(kin, j):
    c = np.zeros(6)
    c[j] = 1.0 / K[j]
    w2 = _filter_w2(kin, c)[j]
    M = kin.mass_matrix(Q0)
    assert w2 == pytest.approx(_two_mass_w2(M, j, K[j]), rel=1e-9)


def test_the_check_separates_driving_point_from_diagonal_inertia(kin):
    """1/(M_jj c) would pass the test above only if M's coupling were negligible: it is not."""
    M = kin.mass_matrix(Q0)
    ratio = np.diag(M) * np.diag(np.linalg.inv(M))
    assert ratio.max() > 1.2   # (M^-1)_jj M_jj = 1 only for an uncoupled joint


def test_the_eigenfrequency_matches_a_time_simulation(kin):
    """Joint 3 (elbow): release a 1 mrad deflection and count the period of the free motion."""
    j = 2
    M = kin.mass_matrix(Q0)
    Minv = np.linalg.inv(M)
    h, n = 1e-5, 40000
    x = np.zeros(6)
    x[j] = 1e-3
    v = np.zeros(6)
    track = np.empty(n)
    for i in range(n):                       # symplectic Euler of M x'' = -K_j e_j e_j^T x
        tau = np.zeros(6)
        tau[j] = -K[j] * x[j]
        v = v + h * (Minv @ tau)
        x = x + h * v
        track[i] = x[j]
    crossings = np.flatnonzero(np.diff(np.sign(track)) != 0)
    period = 2 * np.mean(np.diff(crossings)) * h
    c = np.zeros(6)
    c[j] = 1.0 / K[j]
    w_filter = np.sqrt(_filter_w2(kin, c)[j])
    assert 2 * np.pi / period == pytest.approx(w_filter, rel=2e-3)
