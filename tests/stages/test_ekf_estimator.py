"""The ``ekf`` and ``ekf-elastic`` plugins through ``fusionctl run``: outputs, bad input, and an
end-to-end check on one simulated run against truth (when simulate/ingest are available)."""

import shutil
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from tests.support.slow import slow_setup
from click.testing import CliRunner

from fusionctl.cli import cli
from fusionctl.core.filters.ekf_synthetic import synthetic_run
from fusionctl.core.kinematics import RobotKinematics
from fusionctl.core.robot import Calibration
from fusionctl.io.parquet import read_table, write_table
from fusionctl.robots import calibration_to_toml, load_robot, load_tool
from fusionctl.rundir import RunDir, write_run_toml

COMPLIANCE = (4e-5, 4e-5, 4e-5, 2e-4, 2e-4, 2e-4)


def _write_run(root: Path, meas, cal: Calibration) -> None:
    """An ingested run (run.toml + aligned/) holding the synthetic samples."""
    root.mkdir(parents=True)
    (root / "calibration.toml").write_text(calibration_to_toml(cal))
    write_run_toml(root, {"path": "synthetic", "robot": "ur5e", "tool": "sensing-unit", "repetition": 1,
                          "feed_mm_s": 50.0, "simulated": True, "calibration": "calibration.toml"})
    al = root / "aligned"
    robot = {"t_ns": meas.t_robot_ns, "t_device_ns": meas.t_robot_ns}
    for i in range(6):
        robot[f"actual_q_{i}"] = meas.q_encoder[:, i]
    for i in range(6):
        robot[f"actual_qd_{i}"] = meas.qd_encoder[:, i]
    for i in range(6):
        robot[f"target_moment_{i}"] = meas.tau[:, i]
    write_table(pl.DataFrame(robot), al / "robot.parquet")
    write_table(pl.DataFrame({"t_ns": meas.t_optical_ns, "t_device_ns": meas.t_optical_ns,
                              "velocity_1": meas.v_optical[:, 0], "velocity_2": meas.v_optical[:, 1]}),
                al / "optical.parquet")
    write_table(pl.DataFrame({"t_ns": meas.t_imu_ns, "t_device_ns": meas.t_imu_ns,
                              "acc_x": meas.f_imu[:, 0], "acc_y": meas.f_imu[:, 1], "acc_z": meas.f_imu[:, 2]}),
                al / "imu.parquet")


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    cal = Calibration(robot="ur5e", delta_theta=(2e-4, -3e-4, 1e-4, 0.0, 2e-4, 0.0),
                      delta_a=(0.0, 4e-4, -3e-4, 0.0, 0.0, 0.0), joint_compliance=COMPLIANCE)
    kin = RobotKinematics(load_robot("ur5e"), cal, load_tool())
    meas, truth = synthetic_run(kin, duration_s=1.0, seed=11, compliance=np.array(COMPLIANCE), zeta=0.07,
                                imu_bias=(0.01, 0.02, -0.01))
    root = tmp_path_factory.mktemp("ekf") / "run"
    _write_run(root, meas, cal)
    return root, truth, kin, meas


@pytest.fixture
def run_copy(synthetic, tmp_path):
    root = tmp_path / "run"
    shutil.copytree(synthetic[0], root)
    shutil.rmtree(root / "estimates", ignore_errors=True)
    return root


def invoke(*args):
    return CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False)


def rmse(df, truth):
    xyz = df.select(["x", "y", "z"]).to_numpy()
    return np.sqrt(((xyz - truth.tcp) ** 2).mean(axis=0))


def test_ekf_writes_tcp_covariance_joints_and_nis(synthetic, run_copy):
    _, truth, kin, meas = synthetic
    res = invoke("run", run_copy, "-e", "ekf")
    assert res.exit_code == 0, res.output
    df, meta = read_table(run_copy / "estimates" / "ekf.parquet")
    assert df["t_ns"].to_list() == meas.t_robot_ns.tolist()
    for col in ("x", "y", "z", "cov_xx", "cov_yy", "cov_zz", "q_0", "nis_encoder", "nis_optical", "nis_imu"):
        assert col in df.columns
    # the encoder updates every row; IMU rows are 1 in 5 (100 Hz over 500 Hz)
    assert df["nis_encoder"].null_count() == 0
    assert abs(df["nis_imu"].drop_nulls().len() - meas.t_imu_ns.size) <= 1
    assert meta["estimator"]["name"] == "ekf" and meta["estimator"]["config"]["model"] == "rigid"
    # the rigid paper model cannot see the elastic sag: it stays as far off as FK of the encoders
    fk = np.sqrt(((kin.positions(meas.q_encoder, "tool") - truth.tcp) ** 2).mean(axis=0))
    np.testing.assert_allclose(rmse(df, truth), fk, rtol=0.1)


def test_ekf_elastic_with_the_generating_compliance_removes_the_sag_of_the_synthetic_arm(synthetic, run_copy):
    """A model-consistency check, not an accuracy claim: the synthetic arm's own compliance
    (the model that generated the data) is in run.toml's calibration. Accuracy with a fitted
    calibration: tests/stages/test_heldout_degradation.py."""
    _, truth, kin, meas = synthetic
    assert invoke("run", run_copy, "-e", "ekf-elastic", "--set", "smoother=\"rts\"").exit_code == 0
    assert invoke("run", run_copy, "-e", "ekf").exit_code == 0
    el, meta = read_table(run_copy / "estimates" / "ekf-elastic.parquet")
    rigid, _ = read_table(run_copy / "estimates" / "ekf.parquet")
    e_el, e_rigid = rmse(el, truth), rmse(rigid, truth)
    assert np.all(e_el < 1.5e-5), e_el
    assert e_el.max() < 0.1 * e_rigid.max()
    assert meta["estimator"]["config"]["smoother"] == "rts"


def test_reference_backend_gives_the_same_estimate(synthetic, run_copy):
    for backend in ("fast", "reference"):
        res = invoke("run", run_copy, "-e", "ekf", "--label", f"ekf-{backend}", "--set", f"backend=\"{backend}\"",
                     "--set", "process=\"dynamics\"")
        assert res.exit_code == 0, res.output
    fast, _ = read_table(run_copy / "estimates" / "ekf-fast.parquet")
    ref, _ = read_table(run_copy / "estimates" / "ekf-reference.parquet")
    d = np.abs(fast.select(["x", "y", "z"]).to_numpy() - ref.select(["x", "y", "z"]).to_numpy()).max()
    assert d < 1e-9


@pytest.mark.parametrize("pair, words, code", [
    ("jerk_pds=10", ["jerk_pds", "Did you mean 'jerk_psd'"], 2),
    ("jerk_psd=\"fast\"", ["jerk_psd", "expected a number"], 2),
    ("sigma_optical_m_s=-1", ["sigma_optical_m_s", "positive"], 2),
    ("sigma_optical_m_s=7", ["sigma_optical_m_s", "m/s", "another unit"], 2),
    ("sigma_encoder_rad=[1e-5, 2e-5]", ["sigma_encoder_rad", "expected 6 numbers"], 2),
    ("model=\"flexible\"", ["model", "unknown model 'flexible'; valid choices: elastic, rigid"], 2),
    ("optical_sign=2", ["optical_sign", "1 or -1"], 2),
    ("gate_probability=1.5", ["gate_probability"], 2),
])
def test_bad_config_is_named(run_copy, pair, words, code):
    res = invoke("run", run_copy, "-e", "ekf", "--set", pair)
    assert res.exit_code == code, res.output
    for w in words:
        assert w in res.output
    assert not (run_copy / "estimates" / "ekf.parquet").exists()


def test_elastic_without_compliance_is_a_config_error(run_copy):
    res = invoke("run", run_copy, "-e", "ekf-elastic", "--calibration", "none")
    assert res.exit_code == 2
    assert "compliance_rad_per_nm" in res.output and "--calibration" in res.output


def test_missing_stream_is_named_and_can_be_switched_off(run_copy):
    (run_copy / "aligned" / "imu.parquet").unlink()
    res = invoke("run", run_copy, "-e", "ekf")
    assert res.exit_code == 1
    assert "'imu'" in res.output and "use_imu=false" in res.output
    assert not (run_copy / "estimates" / "ekf.parquet").exists()
    assert invoke("run", run_copy, "-e", "ekf", "--set", "use_imu=false").exit_code == 0


def test_nan_in_an_input_names_stream_column_and_time(run_copy, synthetic):
    meas = synthetic[3]
    path = run_copy / "aligned" / "imu.parquet"
    df, _ = read_table(path)
    acc = df["acc_y"].to_numpy().copy()
    acc[7] = np.nan
    write_table(df.with_columns(pl.Series("acc_y", acc)), path)
    res = invoke("run", run_copy, "-e", "ekf")
    assert res.exit_code == 1
    assert "imu" in res.output and "acc_y" in res.output
    robot, _ = read_table(run_copy / "aligned" / "robot.parquet")   # times are seconds since the run's start
    assert f"t={(meas.t_imu_ns[7] - robot['t_ns'][0]) * 1e-9:.6f} s" in res.output
    assert not (run_copy / "estimates" / "ekf.parquet").exists()


def test_a_diverging_filter_stops_the_run_and_writes_nothing(run_copy):
    res = invoke("run", run_copy, "-e", "ekf", "--set", "sigma_encoder_rad=[1e-155, 1e-155, 1e-155, 1e-155, 1e-155, 1e-155]")
    assert res.exit_code == 1
    assert "diverged" in res.output and "t=" in res.output and "ekf" in res.output
    assert not (run_copy / "estimates" / "ekf.parquet").exists()


# --- end to end on one simulated run ---------------------------------------------------------------

@pytest.fixture(scope="module")
@slow_setup
def simulated(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "camp"
    res = invoke("simulate", "--path", "triangle", "--feed", "150", "--reps", "1", "--seed", "5", "--out", out)
    assert res.exit_code == 0, res.output
    run = next(p for p in out.iterdir() if p.is_dir())
    res = invoke("ingest", run)
    assert res.exit_code == 0, res.output
    return run


def true_robot(run):
    """The simulator's true robot: DH deltas, compliance 1/stiffness and the mounted tool."""
    from fusionctl.plugin import RobotContext
    from fusionctl.sim.truth import true_robot as from_truth

    cal, tool = from_truth(read_table(RunDir(run).truth)[1]["truth"], load_tool("sensing-unit"))
    return RobotContext.build(load_robot("ur5e"), tool, cal)


def test_on_a_simulated_run_fk_error_masks_the_nominal_ekf_and_the_elastic_ekf_beats_rpd(simulated):
    from fusionctl.config import build_config
    from fusionctl.estimators import RunContext, call_estimator, registry
    from fusionctl.stages.estimate import load_aligned

    run = simulated
    truth, _ = read_table(RunDir(run).truth)
    tt = truth["t_ns"].to_numpy()
    tcp = truth.select(["tcp_x", "tcp_y", "tcp_z"]).to_numpy()

    def err(t, xyz):
        ref = np.column_stack([np.interp(t, tt, tcp[:, j]) for j in range(3)])
        return np.sqrt(((xyz - ref) ** 2).mean(axis=0))

    for name in ("rpd", "fk", "ekf"):
        res = invoke("run", run, "-e", name)
        assert res.exit_code == 0, res.output
    e = {}
    for name in ("rpd", "fk", "ekf"):
        df, _ = read_table(run / "estimates" / f"{name}.parquet")
        e[name] = err(df["t_ns"].to_numpy(), df.select(["x", "y", "z"]).to_numpy())
    # nominal model: the paper's finding - the EKF follows FK, whose error hides the fusion
    np.testing.assert_allclose(e["ekf"], e["fk"], rtol=0.1, atol=5e-6)
    assert np.linalg.norm(e["fk"]) > 2e-4
    # the true robot model (DH, compliance, tool): the elastic EKF with RTS is at least twice
    # as accurate as RPD on every axis
    cls = registry().load("ekf-elastic")
    est = call_estimator(cls, RunContext(aligned=load_aligned(run), robot=true_robot(run), plugin="ekf-elastic",
                                         config=build_config(cls.Config, {"smoother": "rts"})))
    est.validate("ekf-elastic")
    e_el = err(est.t_ns, est.xyz)
    assert np.all(e_el < 0.5 * e["rpd"]), (e_el, e["rpd"])
