"""Kinematics and dynamics on Pinocchio against independent derivations."""

import numpy as np
import polars as pl
import pinocchio as pin
import pytest

from fusionctl.core.kinematics import FRAMES_LOCAL, RobotKinematics, dh_forward
from fusionctl.core.robot import Calibration
from fusionctl.errors import ConfigError, KinematicsError
from fusionctl.robots import load_calibration, load_robot, load_tool, robot_names, calibration_to_toml

from tests.support import REAL

RNG = np.random.default_rng(20240212)


@pytest.mark.parametrize("name", robot_names())
def test_fk_equals_plain_dh_product(name):
    robot = load_robot(name)
    kin = RobotKinematics(robot)
    for q in RNG.uniform(-np.pi, np.pi, size=(200, 6)):
        np.testing.assert_allclose(kin.pose(q, "flange"), dh_forward(robot.dh, q), atol=1e-12)


def test_calibrated_fk_equals_plain_dh_product_with_deltas():
    robot = load_robot("ur5e")
    cal = Calibration(robot="ur5e", delta_theta=tuple(RNG.normal(0, 1e-3, 6)),
                      delta_a=tuple(RNG.normal(0, 1e-3, 6)), delta_d=tuple(RNG.normal(0, 1e-3, 6)),
                      delta_alpha=tuple(RNG.normal(0, 1e-3, 6)))
    kin = RobotKinematics(robot, cal)
    dh = robot.calibrated(cal).dh
    for q in RNG.uniform(-np.pi, np.pi, size=(50, 6)):
        np.testing.assert_allclose(kin.pose(q, "flange"), dh_forward(dh, q), atol=1e-12)
    # the deltas move the flange by about a millimetre, as real UR calibrations do
    q = np.array([0.3, -1.2, 1.4, -1.7, -1.57, 0.2])
    moved = np.linalg.norm(kin.pose(q, "flange")[:3, 3] - RobotKinematics(robot).pose(q, "flange")[:3, 3])
    assert 1e-4 < moved < 1e-2


def test_tool_frames_follow_the_tool_description():
    robot, tool = load_robot("ur5e"), load_tool("sensing-unit")
    kin = RobotKinematics(robot, tool=tool)
    q = RNG.uniform(-np.pi, np.pi, 6)
    T_flange = dh_forward(robot.dh, q)
    T_tool = T_flange @ tool.T_flange_tool
    np.testing.assert_allclose(kin.pose(q, "tool"), T_tool, atol=1e-12)
    np.testing.assert_allclose(kin.pose(q, "imu"), T_tool @ tool.T_tool_imu, atol=1e-12)
    smr = T_tool @ np.r_[tool.smr_tool, 1.0]
    np.testing.assert_allclose(kin.pose(q, "smr")[:3, 3], smr[:3], atol=1e-12)
    for os_ in tool.optical:  # the sensor frame's x axis is its measuring axis
        np.testing.assert_allclose(kin.pose(q, os_.name)[:3, 0], T_tool[:3, :3] @ np.asarray(os_.axis), atol=1e-12)


def test_jacobian_matches_finite_differences():
    kin = RobotKinematics(load_robot("ur5e"), tool=load_tool())
    q = RNG.uniform(-np.pi, np.pi, 6)
    J = kin.jacobian(q, "tool")
    h = 1e-7
    for j in range(6):
        dq = np.zeros(6)
        dq[j] = h
        dp = (kin.pose(q + dq, "tool")[:3, 3] - kin.pose(q - dq, "tool")[:3, 3]) / (2 * h)
        np.testing.assert_allclose(J[:3, j], dp, atol=1e-7)


def test_frame_acceleration_matches_second_difference():
    kin = RobotKinematics(load_robot("ur5e"), tool=load_tool())
    q0, v0, a0 = RNG.uniform(-2, 2, 6), RNG.uniform(-0.5, 0.5, 6), RNG.uniform(-1, 1, 6)
    h = 1e-4

    def p(t):
        return kin.pose(q0 + v0 * t + 0.5 * a0 * t**2, "imu")[:3, 3]

    acc_fd = (p(h) - 2 * p(0) + p(-h)) / h**2
    acc = kin.acceleration(q0, v0, a0, "imu")[:3]
    np.testing.assert_allclose(acc, acc_fd, atol=1e-5)
    vel_fd = (p(h) - p(-h)) / (2 * h)
    np.testing.assert_allclose(kin.velocity(q0, v0, "imu")[:3], vel_fd, atol=1e-6)


def test_accelerometer_at_rest_measures_minus_gravity_in_its_frame():
    kin = RobotKinematics(load_robot("ur5e"), tool=load_tool())
    q = RNG.uniform(-np.pi, np.pi, 6)
    f = kin.specific_force(q, np.zeros(6), np.zeros(6), "imu")
    R = kin.pose(q, "imu")[:3, :3]
    np.testing.assert_allclose(R @ f, [0, 0, 9.80665], atol=1e-12)


def test_rnea_inverts_aba():
    kin = RobotKinematics(load_robot("ur5e"), tool=load_tool())
    for _ in range(20):
        q, v, tau = RNG.uniform(-np.pi, np.pi, 6), RNG.uniform(-1, 1, 6), RNG.uniform(-20, 20, 6)
        a = kin.forward_dynamics(q, v, tau)
        np.testing.assert_allclose(kin.inverse_dynamics(q, v, a), tau, atol=1e-9)
        M = kin.mass_matrix(q)
        np.testing.assert_allclose(M, M.T)
        assert np.all(np.linalg.eigvalsh(M) > 0)
        # eq. 7: qdd = M^-1 (tau - C qd - G), with C qd + G = RNEA(q, v, 0)
        nle = kin.inverse_dynamics(q, v, np.zeros(6))
        np.testing.assert_allclose(a, np.linalg.solve(M, tau - nle), atol=1e-9)


def test_gravity_torque_of_stretched_arm_matches_hand_calculation():
    """Shoulder torque of the horizontally stretched UR5e: sum of m_i g x_i."""
    robot = load_robot("ur5e")
    kin = RobotKinematics(robot)
    q = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # upper arm and forearm along -x of base
    com_world = []
    T = np.eye(4)
    from fusionctl.core.kinematics import dh_link_transform
    for i in range(6):
        T = T @ dh_link_transform(robot.dh.a[i], robot.dh.d[i], robot.dh.alpha[i], 0.0)
        com_world.append((T @ np.r_[robot.links[i].com, 1.0])[:3])
    masses = np.array([link.mass for link in robot.links])
    shoulder = np.array([0.0, 0.0, robot.dh.d[0]])
    # torque about the shoulder axis (base -y after alpha1 = pi/2 ... use the joint axis)
    axis = kin.pose(q, "link1")[:3, 2]
    lever = np.array(com_world[1:]) - shoulder
    torque = sum(np.dot(axis, np.cross(r, m * np.array([0, 0, -9.80665]))) for r, m in zip(lever, masses[1:]))
    assert kin.gravity_torque(q)[1] == pytest.approx(-torque, rel=1e-9)


def test_ur10_fixture_fk_reproduces_actual_tcp_pose():
    """URSim UR10 at standstill: FK of actual_q equals actual_TCP_pose (no TCP offset)."""
    df = pl.read_csv(REAL / "rtde" / "ur10_ursim_125hz_official_client.csv", separator=" ")
    q = df.select([f"actual_q_{i}" for i in range(6)]).to_numpy()
    p = df.select([f"actual_TCP_pose_{i}" for i in range(3)]).to_numpy()
    kin = RobotKinematics(load_robot("ur10"))
    np.testing.assert_allclose(kin.positions(q, "flange"), p, atol=1e-8)


def test_table1_model_uses_negative_a2_and_differs_from_nominal_by_millimetres():
    nominal, paper = load_robot("ur5e"), load_robot("ur5e-walderich2024")
    assert paper.dh.a[1] == pytest.approx(-0.42517)
    q = np.array([0.2, -1.3, 1.5, -1.8, -1.57, 0.0])
    diff = np.linalg.norm(dh_forward(paper.dh, q)[:3, 3] - dh_forward(nominal.dh, q)[:3, 3])
    assert 1e-4 < diff < 5e-3


def test_unknown_robot_names_the_valid_choices():
    with pytest.raises(ConfigError, match="unknown robot 'ur5x'.*ur5e.*Did you mean"):
        load_robot("ur5x")


def test_calibration_file_round_trip_and_robot_check(tmp_path):
    cal = Calibration(robot="ur5e", delta_theta=(1e-4, -2e-4, 3e-4, 0, 0, 0), delta_a=(0, 1e-3, -1e-3, 0, 0, 0))
    path = tmp_path / "cal.toml"
    path.write_text(calibration_to_toml(cal))
    back = load_calibration(path, robot="ur5e")
    assert back.delta_theta == cal.delta_theta and back.delta_a == cal.delta_a
    with pytest.raises(ConfigError, match="calibration is for robot 'ur5e', not 'ur10'"):
        load_calibration(path, robot="ur10")
    with pytest.raises(KinematicsError):
        RobotKinematics(load_robot("ur10"), back)


def test_calibration_file_with_bad_vector_names_key(tmp_path):
    path = tmp_path / "cal.toml"
    path.write_text('robot = "ur5e"\n[delta]\ntheta = [1, 2, 3]\n')
    with pytest.raises(ConfigError, match=r"key 'delta.theta'"):
        load_calibration(path)
