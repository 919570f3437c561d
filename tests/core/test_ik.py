"""fusionctl.core.ik: the one inverse kinematics (simulator controller, synthetic-data makers)."""

from __future__ import annotations

import numpy as np
import pytest

from fusionctl.core.ik import IKFailure, solve_ik, solve_ik_path
from fusionctl.core.kinematics import RobotKinematics
from fusionctl.robots import load_robot, load_tool

Q_HOME = np.array([0.0, -1.75, 1.9, -1.72, -1.5708, 0.0])


@pytest.fixture(scope="module")
def kin() -> RobotKinematics:
    return RobotKinematics(load_robot("ur5e"), tool=load_tool("sensing-unit"))


def test_ik_returns_the_angles_of_a_reachable_pose(kin):
    q_true = Q_HOME + np.array([0.1, -0.05, 0.08, 0.02, -0.1, 0.3])
    T = kin.pose(q_true, "tool")
    q = solve_ik(kin, T, Q_HOME)
    np.testing.assert_allclose(kin.pose(q, "tool"), T, atol=1e-11)
    np.testing.assert_allclose(q, q_true, atol=1e-9)       # the branch of the start


def test_a_path_is_solved_warm_started_at_the_fixed_orientation(kin):
    T0 = kin.pose(Q_HOME, "tool")
    positions = T0[:3, 3] + np.linspace(0.0, 0.05, 20)[:, None] * np.array([1.0, -0.5, 0.2])
    q = solve_ik_path(kin, positions, T0[:3, :3], Q_HOME)
    poses = kin.poses(q, "tool")
    np.testing.assert_allclose(poses[:, :3, 3], positions, atol=1e-11)
    np.testing.assert_allclose(poses[:, :3, :3], np.broadcast_to(T0[:3, :3], (20, 3, 3)), atol=1e-11)


def test_an_unreachable_pose_raises_with_the_target(kin):
    T = kin.pose(Q_HOME, "tool")
    T[:3, 3] = [3.0, 0.0, 0.5]                               # beyond the UR5e's 0.85 m reach
    with pytest.raises(IKFailure, match="no convergence towards") as info:
        solve_ik(kin, T, Q_HOME, max_iter=30)
    assert not info.value.singular
    np.testing.assert_allclose(info.value.position, [3.0, 0.0, 0.5])
