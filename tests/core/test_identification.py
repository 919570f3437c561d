"""Kinematic calibration: recovering known DH deltas and compliance from synthetic poses and motion."""

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusionctl.core.elastic import deflected_angles
from fusionctl.core.calibration_parameters import parameter_names
from fusionctl.core.identification import CalibrationModel, chain_points, identify, select_parameters
from fusionctl.core.kinematics import RobotKinematics, dh_forward
from fusionctl.core.robot import Calibration
from fusionctl.errors import EvaluationError
from fusionctl.robots import calibration_to_toml, load_calibration, load_robot, load_tool

Q0 = np.array([0.0, -1.6, 1.6, -1.57, -1.57, 0.0])
COMPLIANCE = (0.0, 4e-5, 4e-5, 2e-4, 2e-4, 2e-4)     # rad/N m (2.5e4 and 5e3 N m/rad joints)


@pytest.fixture(scope="module")
def world():
    rng = np.random.default_rng(2024)
    robot, tool = load_robot("ur5e"), load_tool()
    true = Calibration(robot="ur5e", delta_theta=tuple(rng.normal(0, 4e-4, 6)),
                       delta_a=tuple(rng.normal(0, 4e-4, 6)), delta_d=tuple(rng.normal(0, 4e-4, 6)),
                       delta_alpha=tuple(rng.normal(0, 4e-4, 6)), joint_compliance=COMPLIANCE)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("zyx", [-2.2, 0.004, 0.002]).as_matrix()
    T[:3, 3] = [-2.8, 3.1, -0.6]
    kin = RobotKinematics(robot, true, tool)
    smr = np.asarray(tool.smr_tool) + [1e-4, -8e-5, 5e-5]      # the reflector is not quite where drawn

    def observe(Q, noise):
        ql = deflected_angles(kin, Q, np.asarray(COMPLIANCE), iterations=5)
        P = kin.poses(ql, "tool")
        s = P[:, :3, 3] + P[:, :3, :3] @ smr
        return s @ T[:3, :3].T + T[:3, 3] + rng.normal(0, noise, s.shape)

    return robot, tool, true, T, smr, observe, rng


def predicted_smr(robot, tool, cal, Q):
    kin = RobotKinematics(robot, cal, tool)
    ql = deflected_angles(kin, Q, np.asarray(cal.joint_compliance) if cal.joint_compliance else None)
    P = kin.poses(ql, "tool")
    s = P[:, :3, 3] + P[:, :3, :3] @ np.asarray(cal.smr_tool)
    T = np.asarray(cal.T_tracker_base)
    return s @ T[:3, :3].T + T[:3, 3]


def test_vectorised_chain_equals_the_dh_product():
    robot = load_robot("ur5e")
    rng = np.random.default_rng(1)
    Q = rng.uniform(-3, 3, (20, 6))
    a, d, alpha, th = robot.dh.as_arrays()
    p = chain_points(a, d, alpha, th, Q, np.array([0.01, -0.02, 0.1]))
    for k in range(len(Q)):
        ref = dh_forward(robot.dh, Q[k]) @ np.array([0.01, -0.02, 0.1, 1.0])
        np.testing.assert_allclose(p[k], ref[:3], atol=1e-13)


def test_redundant_parameters_are_dropped_and_explained(world):
    robot, tool, _, _, _, _, rng = world
    Q = Q0 + rng.uniform(-0.7, 0.7, (40, 6))
    model = CalibrationModel(robot, tool, Q)
    x = np.zeros(len(model.names))
    x[0:3] = [2.0, 1.0, 0.5]
    x[6:9] = tool.smr_tool
    sel = select_parameters(model.jacobian(x), model.names)
    dropped = set(sel.dropped)
    # base placement absorbs joint 1's theta and d; joints 2-4 share one d; joint 6 is the SMR offset
    assert {"delta_theta[1]", "delta_d[1]", "delta_d[3]", "delta_d[4]",
            "delta_theta[6]", "delta_a[6]", "delta_d[6]", "delta_alpha[6]", "compliance[1]"} <= dropped
    assert "delta_d[2]" in sel.dropped["delta_d[3]"]
    assert {"delta_theta[2]", "delta_a[2]", "delta_a[3]", "delta_alpha[5]", "compliance[2]",
            "compliance[3]", "compliance[4]"} <= set(sel.kept)
    assert len(sel.kept) + len(sel.dropped) == len(parameter_names())


def test_identification_recovers_the_robot_on_held_out_poses(world):
    robot, tool, true, T, smr, observe, rng = world
    Q = Q0 + rng.uniform(-0.7, 0.7, (60, 6))
    y = observe(Q, 28e-6 / np.sqrt(245))         # a dwell averages ~245 tracker samples
    res = identify(robot, tool, Q, y)
    assert res.nominal_rms_m > 3e-4              # nominal model, best registration: ~0.5 mm off
    assert res.rms_m < 5e-6
    # held out: FK of the identified model predicts the SMR where the tracker sees it
    Qh = Q0 + rng.uniform(-0.7, 0.7, (200, 6))
    err = predicted_smr(robot, tool, res.calibration, Qh) - observe(Qh, 0.0)
    assert np.sqrt(np.mean(np.sum(err**2, axis=1))) < 10e-6
    # the identifiable physical parameters themselves
    cal = res.calibration
    assert cal.joint_compliance[1] == pytest.approx(COMPLIANCE[1], rel=0.05)
    assert cal.joint_compliance[2] == pytest.approx(COMPLIANCE[2], rel=0.05)
    assert cal.delta_theta[1] == pytest.approx(true.delta_theta[1], abs=2e-5)
    assert cal.delta_a[2] == pytest.approx(true.delta_a[2], abs=2e-5)
    # joint 2's delta_d carries the sum over the parallel joints 2-4
    assert cal.delta_d[1] == pytest.approx(sum(true.delta_d[1:4]), abs=2e-5)
    assert cal.delta_d[2] == 0.0 and cal.delta_d[3] == 0.0
    np.testing.assert_allclose(np.asarray(cal.T_tracker_base)[:3, 3], T[:3, 3], atol=2e-3)


def test_the_calibration_file_round_trips_and_drives_fk(world, tmp_path):
    robot, tool, _, _, _, observe, rng = world
    Q = Q0 + rng.uniform(-0.7, 0.7, (40, 6))
    res = identify(robot, tool, Q, observe(Q, 2e-6))
    f = tmp_path / "cal.toml"
    f.write_text(calibration_to_toml(res.calibration))
    back = load_calibration(f, robot="ur5e")
    assert back.joint_compliance == pytest.approx(res.calibration.joint_compliance)
    np.testing.assert_allclose(predicted_smr(robot, tool, back, Q), predicted_smr(robot, tool, res.calibration, Q),
                               atol=1e-12)


def test_geometric_only_calibration_stalls_above_the_elastic_deflection(world):
    robot, tool, _, _, _, observe, rng = world
    Q = Q0 + rng.uniform(-0.7, 0.7, (60, 6))
    y = observe(Q, 2e-6)
    # rigid joints cannot explain the sag: the misfit leaves the wrist's deltas undetermined,
    # which is refused unless the bounds are widened to see how far it stalls
    with pytest.raises(EvaluationError, match="not determined"):
        identify(robot, tool, Q, y, fit_compliance=False)
    rigid = identify(robot, tool, Q, y, fit_compliance=False, bounds_scale=10.0)
    elastic = identify(robot, tool, Q, y)
    assert rigid.calibration.joint_compliance is None
    assert rigid.rms_m > 5 * elastic.rms_m


def test_too_few_poses_are_refused(world):
    robot, tool, _, _, _, observe, rng = world
    Q = Q0 + rng.uniform(-0.7, 0.7, (6, 6))
    with pytest.raises(EvaluationError, match="too few tracker points"):
        identify(robot, tool, Q, observe(Q, 1e-6))


# --- the stage and the command ------------------------------------------------------------------

@pytest.mark.slow        # two synthetic runs (24 poses), calibrate --validate, then fk on the file
def test_calibrate_command_writes_a_file_the_estimators_use(tmp_path):
    import sys
    from pathlib import Path

    from click.testing import CliRunner

    from tests.support.evaluation_synth import TRUE_CAL, make_run
    from fusionctl.cli import cli
    from fusionctl.stages.estimate import run_estimator

    cal_run = make_run(tmp_path / "cal", path="calibration", seed=5, dwell_poses=24, estimates=False).root
    held = make_run(tmp_path / "tri", seed=6, estimates=False).root
    out = tmp_path / "cal.toml"
    res = CliRunner().invoke(cli, ["calibrate", str(cal_run), "--out", str(out), "--validate", str(held),
                                   "--gauge", "none"])
    assert res.exit_code == 0, res.output
    assert "24 standstill points" in res.output and "tri" in res.output
    cal = load_calibration(out, robot="ur5e")
    assert cal.T_tracker_base is not None and cal.smr_tool is not None
    # the synthetic robot is rigid: what the deltas do at the flange matches the truth
    # (in the tracker frame, where the base gauge does not matter)
    spec, tool = load_robot("ur5e"), load_tool()
    Q = Q0 + np.random.default_rng(0).uniform(-0.4, 0.4, (50, 6))
    import tests.support.evaluation_synth as synth
    T_true = synth.tracker_pose()
    true_kin = RobotKinematics(spec, TRUE_CAL, tool)
    P = true_kin.poses(Q, "tool")
    truth = (P[:, :3, 3] + P[:, :3, :3] @ np.asarray(tool.smr_tool)) @ T_true[:3, :3].T + T_true[:3, 3]
    err = predicted_smr(spec, tool, cal, Q) - truth
    assert np.sqrt(np.mean(np.sum(err**2, 1))) < 20e-6
    # the fk estimator takes the file
    path = run_estimator(held, "fk", label="fk-cal", calibration=out)
    assert path.is_file()
    # too few standstills: exit 1 and no file
    few = make_run(tmp_path / "few", path="calibration", seed=7, dwell_poses=4, estimates=False).root
    res = CliRunner().invoke(cli, ["calibrate", str(few), "--out", str(tmp_path / "few.toml")])
    assert res.exit_code == 1 and "too few tracker points" in res.output
    assert not (tmp_path / "few.toml").exists()
    # fitting and holding out the same run is refused as a command-line error
    res = CliRunner().invoke(cli, ["calibrate", str(cal_run), "--out", str(tmp_path / "x.toml"),
                                   "--validate", str(cal_run)])
    assert res.exit_code == 2


def test_moving_samples_identify_joint_1_and_the_tracker_time_shift(world):
    """At standstill joint 1 carries no load; moving, it carries M q̈ + C q̇. Synthetic samples of a
    smooth joint motion, observed through the dynamic deflection (core/elastic) and with the
    tracker's clock 0.3 ms off, give back joint 1's compliance and that time shift."""
    robot, tool, true, T, smr, _, rng = world
    compliance = (4e-5,) + COMPLIANCE[1:]
    cal_true = replace(true, joint_compliance=compliance)
    kin = RobotKinematics(robot, cal_true, tool)
    t = np.arange(0.0, 8.0, 0.002)
    w = np.array([0.9, 0.7, 1.1, 1.3, 1.7, 2.3])            # rad/s, one sinusoid per joint
    amp = np.array([0.6, 0.3, 0.4, 0.5, 0.5, 0.6])
    Q = Q0 + amp * np.sin(w * t[:, None])
    QD = amp * w * np.cos(w * t[:, None])
    QDD = -amp * w**2 * np.sin(w * t[:, None])
    shift = 3e-4                                              # s: encoders seen at the tracker sample

    def observe(idx, noise):
        q = Q0 + amp * np.sin(w * (t[idx, None] + shift))
        qd = amp * w * np.cos(w * (t[idx, None] + shift))
        qdd = -amp * w**2 * np.sin(w * (t[idx, None] + shift))
        ql = deflected_angles(kin, q, np.asarray(compliance), qd, qdd, iterations=5)
        P = kin.poses(ql, "tool")
        s = P[:, :3, 3] + P[:, :3, :3] @ smr
        return s @ T[:3, :3].T + T[:3, 3] + rng.normal(0, noise, s.shape)

    moving = np.arange(0, len(t), 10)                         # 50 Hz of the 500 Hz record
    Qs = Q0 + rng.uniform(-0.7, 0.7, (30, 6))                # and 30 standstills
    kin_s = RobotKinematics(robot, cal_true, tool)
    ql_s = deflected_angles(kin_s, Qs, np.asarray(compliance), iterations=5)
    Ps = kin_s.poses(ql_s, "tool")
    ys = (Ps[:, :3, 3] + Ps[:, :3, :3] @ smr) @ T[:3, :3].T + T[:3, 3]
    q = np.vstack([Qs, Q[moving]])
    y = np.vstack([ys, observe(moving, 5e-6)])
    qd = np.vstack([np.zeros_like(Qs), QD[moving]])
    qdd = np.vstack([np.zeros_like(Qs), QDD[moving]])
    static = identify(robot, tool, Qs, ys)
    assert "compliance[1]" in static.selection.dropped          # gravity alone cannot show it
    res = identify(robot, tool, q, y, qd=qd, qdd=qdd)
    assert res.calibration.joint_compliance[0] == pytest.approx(4e-5, rel=0.05)
    assert res.values["time_shift"] == pytest.approx(shift, abs=2e-5)
    assert res.calibration.joint_compliance[5] == 0.0            # the wrist roll's load is too small to tell
    assert "compliance[6]" in res.selection.dropped
