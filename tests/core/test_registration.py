"""Registration of the tracker to the robot base against synthetic truth."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusionctl.core.kinematics import RobotKinematics
from fusionctl.core.registration import (PARAMETERS, Registration, average_repeated, fit_registration,
                                         rigid_fit, tracker_to_tcp)
from fusionctl.errors import EvaluationError
from fusionctl.robots import load_robot, load_tool

Q0 = np.array([0.0, -1.6, 1.6, -1.57, -1.57, 0.0])
SMR = np.array([-0.045, 0.0, -0.07])


def tracker_pose(seed=0) -> np.ndarray:
    """A tracker 3-4 m away with an arbitrary heading and a small tilt."""
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("zyx", [rng.uniform(-np.pi, np.pi), 0.02, -0.03]).as_matrix()
    T[:3, 3] = [3.2, -1.5, 0.4]
    return T


def rot_err(Ra, Rb) -> float:
    return float(np.linalg.norm(Rotation.from_matrix(Ra.T @ Rb).as_rotvec()))


def measure(p, R, T, smr, sigma, rng):
    smr_base = p + np.einsum("nij,j->ni", R, smr)
    return smr_base @ T[:3, :3].T + T[:3, 3] + rng.normal(0, sigma, p.shape)


@pytest.fixture(scope="module")
def poses():
    kin = RobotKinematics(load_robot("ur5e"), tool=load_tool())
    rng = np.random.default_rng(7)
    Q = Q0 + rng.uniform(-0.5, 0.5, (400, 6))
    T = kin.poses(Q, "tool")
    return T[:, :3, 3], T[:, :3, :3]


def test_recovers_transform_and_lever_arm_at_the_noise_level(poses):
    p, R = poses
    rng = np.random.default_rng(1)
    T = tracker_pose(1)
    sigma = 10e-6
    y = measure(p, R, T, SMR, sigma, rng)
    reg = fit_registration(p, R, y, smr_prior=SMR + [3e-3, -2e-3, 4e-3])   # a poor prior
    assert reg.fixed == ()
    assert np.abs(reg.T_tracker_base[:3, 3] - T[:3, 3]).max() < 1e-5
    assert rot_err(reg.T_tracker_base[:3, :3], T[:3, :3]) < 1e-5
    assert np.abs(reg.smr_tool - SMR).max() < 1e-5
    # 3-D residual RMS of isotropic noise: sigma sqrt(3) (less the 9 fitted dof)
    expected = sigma * np.sqrt(3 * (3 * len(p) - 9) / (3 * len(p)))
    assert reg.rms_m == pytest.approx(expected, rel=0.1)
    # the reported covariance matches the actual error (within 4 sigma per parameter)
    est = np.r_[reg.T_tracker_base[:3, 3], np.zeros(3), reg.smr_tool]
    true = np.r_[T[:3, 3], Rotation.from_matrix(reg.T_tracker_base[:3, :3].T @ T[:3, :3]).as_rotvec(), SMR]
    assert np.all(np.abs(est - true) < 4 * reg.std + 1e-9)


def test_28um_tracker_noise_gives_transform_within_0p1mm_0p1mrad(poses):
    p, R = poses
    rng = np.random.default_rng(2)
    T = tracker_pose(2)
    y = measure(p, R, T, SMR, 28e-6, rng)
    reg = fit_registration(p, R, y, smr_prior=SMR)
    assert np.abs(reg.T_tracker_base[:3, 3] - T[:3, 3]).max() < 1e-4
    assert rot_err(reg.T_tracker_base[:3, :3], T[:3, :3]) < 1e-4
    assert reg.rms_m == pytest.approx(28e-6 * np.sqrt(3), rel=0.1)


def test_planar_translation_only_motion_fixes_the_smr_offset_and_says_so():
    rng = np.random.default_rng(3)
    n = 500
    p = np.c_[rng.uniform(0.35, 0.45, n), rng.uniform(-0.05, 0.05, n), np.full(n, 0.3)]
    R = np.repeat(Rotation.from_euler("x", np.pi).as_matrix()[None], n, 0)
    T = tracker_pose(3)
    y = measure(p, R, T, SMR, 10e-6, rng)
    prior = SMR + [2e-3, 0.0, -1e-3]            # wrong by 2.2 mm: cannot be seen in this data
    reg = fit_registration(p, R, y, smr_prior=prior)
    assert reg.fixed == ("smr_tool_m",)
    assert any("cannot be told apart" in n for n in reg.notes)
    np.testing.assert_allclose(reg.smr_tool, prior)
    np.testing.assert_allclose(reg.covariance[6:, :], 0.0)
    # the translation absorbed the lever-arm error, so the TCP is still mapped exactly
    tcp = reg.tracker_to_tcp(y, R)
    assert np.sqrt(np.mean(np.sum((tcp - p) ** 2, 1))) < 3e-5
    # and the rotation is still the true one (planar points fix it)
    assert rot_err(reg.T_tracker_base[:3, :3], T[:3, :3]) < 1e-4


def test_rotation_about_one_axis_leaves_only_that_component_unobservable():
    rng = np.random.default_rng(4)
    n = 600
    p = np.c_[rng.uniform(0.35, 0.45, n), rng.uniform(-0.05, 0.05, n), rng.uniform(0.25, 0.35, n)]
    yaw = rng.uniform(-1.0, 1.0, n)
    R = Rotation.from_rotvec(np.c_[np.zeros(n), np.zeros(n), yaw]).as_matrix() @ \
        Rotation.from_euler("x", np.pi).as_matrix()
    T = tracker_pose(4)
    y = measure(p, R, T, SMR, 10e-6, rng)
    prior = SMR + [1e-3, 1e-3, 1e-3]
    reg = fit_registration(p, R, y, smr_prior=prior)
    # tool z is base -z at every pose: the SMR's z component in tool is unobservable
    assert reg.fixed == ("smr_tool_m[2]",)
    assert abs(reg.smr_tool[2] - prior[2]) < 1e-9
    assert np.abs(reg.smr_tool[:2] - SMR[:2]).max() < 2e-5


def test_collinear_points_are_refused():
    n = 50
    p = np.c_[np.linspace(0.3, 0.5, n), np.zeros(n), np.full(n, 0.3)]
    R = np.repeat(np.eye(3)[None], n, 0)
    y = p + [3.0, 1.0, 0.0]
    with pytest.raises(EvaluationError, match="lie on a line"):
        fit_registration(p, R, y)


def test_too_few_points_are_refused(poses):
    p, R = poses
    y = p.copy()
    y[3:] = np.nan               # only three tracker points survive the dropouts
    with pytest.raises(EvaluationError, match="too few tracker points"):
        fit_registration(p, R, y)


def test_gross_outliers_are_down_weighted_and_counted(poses):
    p, R = poses
    rng = np.random.default_rng(5)
    T = tracker_pose(5)
    y = measure(p, R, T, SMR, 10e-6, rng)
    bad = rng.choice(len(p), 8, replace=False)
    y[bad] += rng.normal(0, 5e-3, (8, 3))      # reflections, beam break-ups
    reg = fit_registration(p, R, y, smr_prior=SMR)
    assert reg.n_outliers == 8
    assert np.abs(reg.T_tracker_base[:3, 3] - T[:3, 3]).max() < 2e-5
    assert rot_err(reg.T_tracker_base[:3, :3], T[:3, :3]) < 2e-5


def test_point_export_in_mm_with_repeated_measurements():
    """A real tracker point export: ids, millimetres, several shots per pose, far away."""
    kin = RobotKinematics(load_robot("ur5e"), tool=load_tool())
    rng = np.random.default_rng(6)
    Q = Q0 + rng.uniform(-0.6, 0.6, (24, 6))
    Tt = kin.poses(Q, "tool")
    p, R = Tt[:, :3, 3], Tt[:, :3, :3]
    T = tracker_pose(6)
    T[:3, 3] = [5.5, 2.0, -0.8]                  # several metres away
    true_smr = np.array([-0.0452, 0.0011, -0.0695])
    ids, rows = [], []
    for k in range(len(p)):
        for _ in range(rng.integers(3, 7)):       # 3-6 shots per point
            ids.append(f"P{k + 1:03d}")
            rows.append(measure(p[k:k + 1], R[k:k + 1], T, true_smr, 20e-6, rng)[0] * 1e3)  # mm
    ids = np.array(ids)
    order = rng.permutation(len(ids))             # exports are not always in pose order
    keys, means_mm, counts, spread = average_repeated(ids[order], np.array(rows)[order])
    assert len(keys) == len(p) and counts.sum() == len(ids)
    k = int(np.flatnonzero(keys == "P005")[0])
    np.testing.assert_allclose(means_mm[k], np.array(rows)[ids == "P005"].mean(axis=0))
    assert np.all(spread[counts > 1] < 0.1)       # mm: shots of one pose agree
    pose_of = {f"P{k + 1:03d}": k for k in range(len(p))}
    idx = np.array([pose_of[key] for key in keys])
    reg = fit_registration(p[idx], R[idx], means_mm * 1e-3, smr_prior=np.asarray(load_tool().smr_tool))
    assert np.abs(reg.T_tracker_base[:3, 3] - T[:3, 3]).max() < 1e-4
    assert rot_err(reg.T_tracker_base[:3, :3], T[:3, :3]) < 1e-4
    assert np.abs(reg.smr_tool - true_smr).max() < 5e-5


def test_rigid_fit_equals_evo_umeyama():
    from evo.core.geometry import umeyama_alignment

    rng = np.random.default_rng(8)
    a = rng.normal(size=(100, 3))
    T = tracker_pose(8)
    b = a @ T[:3, :3].T + T[:3, 3] + rng.normal(0, 1e-3, a.shape)
    ours = rigid_fit(a, b)
    R, t, _ = umeyama_alignment(a.T, b.T, with_scale=False)
    np.testing.assert_allclose(ours[:3, :3], R, atol=1e-12)
    np.testing.assert_allclose(ours[:3, 3], t, atol=1e-12)


def test_mapping_inverts_the_model_and_round_trips(poses):
    p, R = poses
    T = tracker_pose(9)
    reg = Registration(T_tracker_base=T, smr_tool=SMR, rms_m=1e-5, max_m=2e-5, n_points=len(p),
                       covariance=np.eye(9) * 1e-12)
    y = reg.predict(p, R)
    np.testing.assert_allclose(tracker_to_tcp(T, SMR, y, R), p, atol=1e-12)
    back = Registration.from_dict(reg.to_dict())
    np.testing.assert_allclose(back.T_tracker_base, T)
    np.testing.assert_allclose(back.covariance, reg.covariance)
    assert reg.to_dict()["parameters"] == list(PARAMETERS)
    with pytest.raises(ValueError, match="rigid"):
        Registration.from_dict({**reg.to_dict(), "T_tracker_base": (2 * T).tolist()})
