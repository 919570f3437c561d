"""The built-in rpd, fk and complementary estimators on a hand-made aligned run."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import polars as pl
import fusionctl_estimators
import pytest
from tests.support.aligned_run import Q0, make_run

from fusionctl.core.kinematics import dh_link_transform
from fusionctl.core.robot import Calibration
from fusionctl.errors import ConfigError, EstimatorError
from fusionctl.estimators import registry
from fusionctl.io.parquet import read_table, write_table
from fusionctl.robots import load_robot, load_tool
from fusionctl.stages.estimate import load_aligned, robot_context, run_estimator
from fusionctl.rundir import read_run_toml
from fusionctl.plugin import API_VERSION, Estimator
from fusionctl.testing import check_estimator, load_registered, synthetic_run

ALL_OPTICAL = {"optical_max_transverse_m_s": 10.0}   # the hand-made sensors have no transverse error
CAL = Calibration(robot="ur5e", delta_theta=(1e-3, -5e-4, 3e-4, 2e-4, 0.0, 0.0),
                  delta_a=(0.0, 1e-3, -5e-4, 0.0, 0.0, 0.0), delta_d=(2e-4, 0, 0, 0, 0, 0))


def _xyz(path: Path) -> np.ndarray:
    df, _ = read_table(path, schema="estimate")
    return df.select("x", "y", "z").to_numpy()


def _dh_tool(spec, tool, q: np.ndarray, cal: Calibration | None = None) -> np.ndarray:
    """TCP by the plain DH product (independent of Pinocchio), with UR-style deltas."""
    a, d, al, th = (np.asarray(v) for v in spec.dh.as_arrays())
    if cal is not None:
        a, d, al, th = a + cal.delta_a, d + cal.delta_d, al + cal.delta_alpha, th + cal.delta_theta
    out = np.empty((q.shape[0], 3))
    for n, qn in enumerate(q):
        T = np.eye(4)
        for i in range(6):
            T = T @ dh_link_transform(a[i], d[i], al[i], qn[i] + th[i])
        out[n] = (T @ tool.T_flange_tool)[:3, 3]
    return out


@pytest.fixture(scope="module")
def nominal_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("nominal") / "run"
    return root, make_run(root, duration_s=3.0)


@pytest.fixture(scope="module")
def calibrated_run(tmp_path_factory):
    """The true robot differs from the nominal model by CAL (run.toml names no calibration)."""
    root = tmp_path_factory.mktemp("cal") / "run"
    truth = make_run(root, duration_s=1.0, calibration=CAL)
    from fusionctl.robots import calibration_to_toml
    (root.parent / "true-cal.toml").write_text(calibration_to_toml(CAL))
    return root, truth


def test_rpd_is_the_controller_tcp(nominal_run):
    root, truth = nominal_run
    out = run_estimator(root, "rpd")
    assert out == root / "estimates" / "rpd.parquet"
    np.testing.assert_array_equal(_xyz(out), truth.tcp)
    df, _ = read_table(out)
    np.testing.assert_array_equal(df["t_ns"].to_numpy(), truth.t_ns)
    np.testing.assert_array_equal(df.select([f"q_{i}" for i in range(6)]).to_numpy(), truth.q)


def test_fk_matches_an_independent_dh_product(nominal_run):
    root, truth = nominal_run
    spec, tool = load_robot("ur5e"), load_tool("sensing-unit")
    xyz = _xyz(run_estimator(root, "fk"))
    np.testing.assert_allclose(xyz, _dh_tool(spec, tool, truth.q), atol=1e-12)
    np.testing.assert_allclose(xyz, truth.tcp, atol=1e-12)


def test_fk_nominal_is_mm_off_a_miscalibrated_robot_and_exact_with_its_calibration(calibrated_run):
    root, truth = calibrated_run
    nominal = _xyz(run_estimator(root, "fk", label="fk-nominal"))
    err = np.linalg.norm(nominal - truth.tcp, axis=1)
    # joint offsets of 0.2-1 mrad over ~0.5 m lever arms and 1 mm of link length: ~1 mm
    assert 0.3e-3 < err.mean() < 3e-3
    cal = _xyz(run_estimator(root, "fk", label="fk-cal", calibration=root.parent / "true-cal.toml"))
    np.testing.assert_allclose(cal, _dh_tool(load_robot("ur5e"), load_tool(), truth.q, CAL), atol=1e-12)
    assert np.abs(cal - truth.tcp).max() < 1e-12
    _, meta = read_table(root / "estimates" / "fk-cal.parquet")
    assert meta["estimator"]["robot"]["calibration"] == "../true-cal.toml"      # relative to the run
    assert meta["estimator"]["info"]["calibrated"] is True


def _gravity_by_energy(spec, tool, q: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """∂U/∂q by central differences of U = Σ m g z_com over the links and the tool (plain DH)."""
    a, d, al, th = spec.dh.as_arrays()
    g = 9.80665

    def energy(qv):
        T = np.eye(4)
        u = 0.0
        for i in range(6):
            T = T @ dh_link_transform(a[i], d[i], al[i], qv[i] + th[i])
            link = spec.links[i]
            u += link.mass * g * (T @ np.r_[link.com, 1.0])[2]
        return u + tool.mass * g * (T @ np.r_[tool.com_flange, 1.0])[2]

    return np.array([(energy(q + h * e) - energy(q - h * e)) / (2 * h) for e in np.eye(6)])


def test_fk_deflection_correction_solves_the_static_elastic_joint_equilibrium(tmp_path):
    root = tmp_path / "run"
    compliance = (2e-6, 4e-6, 3e-6, 8e-6, 8e-6, 8e-6)     # rad/(N m)
    cal = Calibration(robot="ur5e", joint_compliance=compliance)
    make_run(root, duration_s=0.2, calibration=cal, write_calibration=True)
    spec, tool = load_robot("ur5e"), load_tool()
    q_motor = load_aligned(root).columns("robot", [f"actual_q_{i}" for i in range(6)])
    df, meta = read_table(run_estimator(root, "fk", {"deflection_model": "static"}))   # on: the calibration
    assert meta["estimator"]["info"]["deflection_compensated"] is True                  # has compliance
    q_link = df.select([f"q_{i}" for i in range(6)]).to_numpy()
    for k in (0, 50, 99):
        # the spring carries the gravity load: (q_motor - q_link) / C = g(q_link)
        tau = _gravity_by_energy(spec, tool, q_link[k])
        np.testing.assert_allclose((q_motor[k] - q_link[k]) / np.asarray(compliance), tau, rtol=1e-5, atol=1e-3)
    # shoulder and elbow carry tens of N m here: the deflection is 1e-4 rad, the TCP sags
    assert np.abs(q_link - q_motor)[:, 1].min() > 5e-5
    rigid = _xyz(run_estimator(root, "fk", {"compensate_deflection": False}, label="rigid"))
    assert (df["z"].to_numpy() < rigid[:, 2] - 1e-5).all()


def test_fk_deflection_requested_without_compliance_is_a_config_error(nominal_run):
    root, _ = nominal_run
    with pytest.raises(ConfigError) as exc:
        run_estimator(root, "fk", {"compensate_deflection": True}, label="x")
    assert exc.value.key == "compensate_deflection"
    assert str(exc.value).startswith("key 'compensate_deflection': estimator 'fk': ") or \
        "estimator 'fk'" in str(exc.value)
    assert not (root / "estimates" / "x.parquet").exists()


def test_complementary_passes_consistent_sensors_unchanged(nominal_run):
    root, truth = nominal_run
    out = run_estimator(root, "complementary", ALL_OPTICAL)
    df, meta = read_table(out, schema="estimate")
    err = df.select("x", "y", "z").to_numpy() - truth.tcp
    # exact signals: what is left is interpolation of the 100 Hz IMU and 490 Hz optical onto 500 Hz
    assert np.abs(err).max() < 1e-6
    info = meta["estimator"]["info"]
    assert info["optical_used"]["os1"] > 0.99 * len(df) and info["imu_used"] > 0.99 * len(df)
    # the optical residual diagnostics are the sensor minus the encoder velocity along its axis:
    # here only the linear interpolation error h²/8·|v''| of 490 Hz onto 500 Hz (< 0.2 µm/s)
    assert np.nanmax(np.abs(df["optical_residual_1"].to_numpy())) < 2e-7


def test_complementary_removes_encoder_noise_that_fk_keeps(tmp_path):
    root = tmp_path / "run"
    truth = make_run(root, duration_s=6.0)
    robot = root / "aligned" / "robot.parquet"
    df, _ = read_table(robot)
    rng = np.random.default_rng(5)
    df = df.with_columns([(pl.col(f"actual_q_{i}") + rng.normal(0, 2.2e-5, df.height)).alias(f"actual_q_{i}")
                          for i in range(6)])    # Table 2 encoder noise
    write_table(df, robot)
    rms = {}
    for name in ("fk", "complementary"):
        err = _xyz(run_estimator(root, name)) - truth.tcp
        rms[name] = np.sqrt(np.mean(err[500:] ** 2, axis=0))
    assert (rms["fk"] > 5e-6).all()                        # ~10-20 µm of FK noise
    assert (rms["complementary"] < 0.3 * rms["fk"]).all()


def test_complementary_runs_without_optical_and_imu_and_bridges_gaps(tmp_path):
    root = tmp_path / "run"
    truth = make_run(root, duration_s=2.0, streams=("robot",))
    df, meta = read_table(run_estimator(root, "complementary"))
    assert meta["estimator"]["info"]["optical_used"] == {} and meta["estimator"]["info"]["imu_used"] == 0
    assert np.abs(df.select("x", "y", "z").to_numpy() - truth.tcp).max() < 1e-8

    root2 = tmp_path / "gappy"
    truth = make_run(root2, duration_s=2.0)
    opt, _ = read_table(root2 / "aligned" / "optical.parquet")
    t = (opt["t_ns"].to_numpy() - opt["t_ns"][0]) * 1e-9
    write_table(opt.filter(~pl.Series((t > 0.5) & (t < 0.8))), root2 / "aligned" / "optical.parquet")
    df, meta = read_table(run_estimator(root2, "complementary", ALL_OPTICAL))
    used = meta["estimator"]["info"]["optical_used"]["os1"]
    assert 0.8 * 1000 < used < 0.87 * 1000                 # 0.3 s of the 2 s bridged by encoders
    assert np.abs(df.select("x", "y", "z").to_numpy() - truth.tcp).max() < 1e-6
    assert df["optical_residual_1"].null_count() == 1000 - used


def test_complementary_reports_nan_in_an_optional_stream_with_time(tmp_path):
    root = tmp_path / "run"
    make_run(root, duration_s=0.5)
    opt, _ = read_table(root / "aligned" / "optical.parquet")
    vel = opt["velocity_2"].to_numpy().copy()
    vel[40] = np.nan
    write_table(opt.with_columns(pl.Series("velocity_2", vel)), root / "aligned" / "optical.parquet")
    with pytest.raises(EstimatorError) as exc:
        run_estimator(root, "complementary")
    assert exc.value.column == "velocity_2"
    robot, _ = read_table(root / "aligned" / "robot.parquet")      # seconds since the run's (robot's) start
    assert exc.value.time_s == pytest.approx((opt["t_ns"][40] - robot["t_ns"][0]) * 1e-9)
    assert 0.0 < exc.value.time_s < 0.5
    assert "estimator 'complementary'" in str(exc.value) and "stream 'optical'" in str(exc.value)
    # with the optical sensors switched off the same run is fine
    run_estimator(root, "complementary", {"use_optical": False})


def test_complementary_refuses_nonpositive_crossover(nominal_run):
    root, _ = nominal_run
    with pytest.raises(ConfigError) as exc:
        run_estimator(root, "complementary", {"crossover_hz_imu": 0.0}, label="bad")
    assert exc.value.key == "crossover_hz_imu"


def test_robot_context_from_run_toml_and_overrides(calibrated_run):
    root, _ = calibrated_run
    info = read_run_toml(root)
    ctx = robot_context(info)
    assert ctx.calibration is None and ctx.spec.name == "ur5e" and ctx.tool.name == "sensing-unit"
    ctx = robot_context(info, calibration=root.parent / "true-cal.toml")
    assert ctx.calibration.delta_theta == CAL.delta_theta
    assert ctx.kinematics.robot.name == "ur5e+cal"
    with pytest.raises(ConfigError, match="calibration is for robot 'ur5e', not 'ur10e'"):
        robot_context(info, robot="ur10e", calibration=root.parent / "true-cal.toml")
    ctx = robot_context(info, robot="ur10e")
    assert ctx.spec.name == "ur10e"
    np.testing.assert_allclose(ctx.kinematics.positions(Q0[None]), robot_context(info, robot="ur10e")
                               .new_kinematics().positions(Q0[None]))


def test_builtin_configs_are_documented():
    for d in registry().describe():
        if d["name"] in ("rpd", "fk", "complementary"):
            assert d["status"] == "ok"
            for f in d["config"]:
                assert f["doc"], (d["name"], f["name"])


def test_fk_dynamic_deflection_adds_the_inertial_load(tmp_path):
    from tests.support.aligned_run import joint_motion
    from fusionctl.core.elastic import smoothed_rates
    from fusionctl.core.kinematics import RobotKinematics

    root = tmp_path / "run"
    compliance = np.array([4e-5, 4e-5, 4e-5, 2e-4, 2e-4, 2e-4])     # 1/K of the simulator's joints
    cal = Calibration(robot="ur5e", joint_compliance=tuple(compliance))
    truth = make_run(root, duration_s=2.0, calibration=cal, write_calibration=True)
    t = (truth.t_ns - truth.t_ns[0]) * 1e-9
    # the smoothed encoder rates are the analytic ones away from the ends (the zero-phase
    # Butterworth passes 0.5 Hz with gain 1/(1 + (0.5/20)^4) = 1 - 4e-7)
    qd, qdd = smoothed_rates(t, truth.q, truth.qd, 20.0)
    _, qd_true, qdd_true = joint_motion(t)
    inner = slice(100, -100)
    np.testing.assert_allclose(qd[inner], qd_true[inner], rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(qdd[inner], qdd_true[inner], atol=2e-4)
    static = read_table(run_estimator(root, "fk", {"deflection_model": "static"}, label="static"))[0]
    dyn = read_table(run_estimator(root, "fk", label="dyn"))[0]      # the default
    qs = static.select([f"q_{i}" for i in range(6)]).to_numpy()
    qdyn = dyn.select([f"q_{i}" for i in range(6)]).to_numpy()
    kin = RobotKinematics(load_robot("ur5e"), cal, load_tool())
    for k in (200, 500, 800):
        inertial = kin.inverse_dynamics(qdyn[k], qd_true[k], qdd_true[k]) - kin.gravity_torque(qdyn[k])
        # (q_static - q_dynamic) / C = M q̈ + C q̇ (the gravity parts agree to C·∂g/∂q·Δq)
        np.testing.assert_allclose((qs[k] - qdyn[k]) / compliance, inertial, atol=2e-3 * np.abs(inertial).max() + 1e-3)
    assert np.abs(qs - qdyn)[inner].max() > 1e-6                     # the inertial part matters
    with pytest.raises(ConfigError, match="unknown deflection_model 'quasi'; valid choices: dynamic, static"):
        run_estimator(root, "fk", {"deflection_model": "quasi"}, label="bad")


def test_complementary_gates_optical_readings_during_transverse_motion(tmp_path):
    root = tmp_path / "run"
    truth = make_run(root, duration_s=4.0, streams=("robot", "optical"), optical_slip_s_per_m=1.7)
    rms, used = {}, {}
    for label, cross in (("gated", 0.01), ("ungated", 10.0)):
        df, meta = read_table(run_estimator(root, "complementary", {
            "optical_weight": 1.0, "optical_max_transverse_m_s": cross}, label=label))
        rms[label] = np.sqrt(np.mean((df.select("x", "y", "z").to_numpy() - truth.tcp) ** 2))
        used[label] = meta["estimator"]["info"]["optical_used"]["os1"]
    assert used["ungated"] > 1990 and used["gated"] < 0.8 * used["ungated"]
    # under-counting by up to 10 % of the speed moves the ungated estimate by tens of µm
    assert rms["ungated"] > 1e-5
    assert rms["gated"] < 0.5 * rms["ungated"]


def test_complementary_weighs_a_noisy_optical_sensor_by_its_variance(tmp_path):
    root = tmp_path / "run"
    truth = make_run(root, duration_s=3.0, streams=("robot", "optical"))
    rng = np.random.default_rng(2)
    for stream, cols, sigma in (("robot", [f"actual_qd_{i}" for i in range(6)], 5e-4),
                                ("optical", ["velocity_1", "velocity_2"], 7e-3)):
        df, _ = read_table(root / "aligned" / f"{stream}.parquet")
        df = df.with_columns([(pl.col(c) + rng.normal(0, sigma, df.height)).alias(c) for c in cols])
        write_table(df, root / "aligned" / f"{stream}.parquet")
    big = {"optical_max_transverse_m_s": 10.0}
    df, meta = read_table(run_estimator(root, "complementary", big, label="auto"))
    info = meta["estimator"]["info"]
    noise = info["velocity_noise_m_s"]
    # the optical white noise is found from the data (7 mm/s), the encoder one is far smaller
    np.testing.assert_allclose(noise["optical_m_s"], [7e-3, 7e-3], rtol=0.1)
    w = info["optical_weight"]["os1"]
    assert w == pytest.approx(noise["encoder_m_s"][0] ** 2 / (noise["encoder_m_s"][0] ** 2 + noise["optical_m_s"][0] ** 2))
    assert w < 0.05
    err_auto = np.sqrt(np.mean((df.select("x", "y", "z").to_numpy() - truth.tcp) ** 2))
    df1, _ = read_table(run_estimator(root, "complementary", {**big, "optical_weight": 1.0}, label="one"))
    err_one = np.sqrt(np.mean((df1.select("x", "y", "z").to_numpy() - truth.tcp) ** 2))
    assert err_auto < 0.5 * err_one


# --- the built-ins use the public plugin surface only ---------------------------------------------

def fusionctl_imports(path: Path) -> set[str]:
    """Every fusionctl module the source file ``path`` imports (at any depth of its code)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module] if node.module != "fusionctl" else [f"fusionctl.{a.name}" for a in node.names]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        else:
            continue
        found |= {n for n in names if n == "fusionctl" or n.startswith("fusionctl.")}
    return found


def test_the_builtin_estimators_import_only_fusionctl_plugin_from_fusionctl():
    files = sorted(Path(fusionctl_estimators.__file__).parent.glob("*.py"))
    assert len(files) >= 5
    for path in files:
        extra = fusionctl_imports(path) - {"fusionctl.plugin"}
        assert not extra, f"plugins/fusionctl_estimators/{path.name} imports {sorted(extra)}; use fusionctl.plugin"


def test_the_import_check_sees_every_form_of_import(tmp_path):
    src = tmp_path / "m.py"
    src.write_text("import fusionctl.core.robot\nfrom fusionctl import errors\n"
                   "def f():\n    from fusionctl.estimators import registry\nfrom fusionctl_estimators import fk\n")
    assert fusionctl_imports(src) == {"fusionctl.core.robot", "fusionctl.errors", "fusionctl.estimators"}


def test_the_builtin_estimators_are_written_for_plugin_api_2():
    reg = registry()
    for name in ("rpd", "fk", "complementary", "ekf", "ekf-elastic"):
        cls = reg.load(name)
        assert issubclass(cls, Estimator) and cls.api_version == API_VERSION, name


@pytest.mark.parametrize("name, max_error_m", [("rpd", 1e-12), ("fk", 1e-12), ("complementary", 1e-7),
                                               ("ekf", 5e-5)])
def test_every_builtin_passes_the_plugin_authors_check(name, max_error_m):
    check_estimator(load_registered(name), run=synthetic_run(duration_s=1.0), max_error_m=max_error_m)
