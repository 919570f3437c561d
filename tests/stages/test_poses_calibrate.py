"""calibrate / --validate / evaluate / report / noise on pose-table runs (the real IPA UR10 tables).

The nominal figures are checked against the independent numpy fit of test_io_poses
(plain DH product + Kabsch + probe offset), not against fusionctl's own registration.
"""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest
from tests.support.poses import SERIES, pose_run
from click.testing import CliRunner
from scipy.spatial.transform import Rotation
from tests.io.test_io_poses import flange_poses, nominal_rms_mm, plain_parse

from fusionctl.cli import cli
from fusionctl.core import pose_calibration as pc


def _ok(res):
    assert res.exit_code == 0, res.output + (res.stderr if res.stderr_bytes else "")
    return res


def _check_nominal(stats, series, expected_mm):
    """fusionctl's nominal RMS equals the independent numpy fit's, and the issue's figure."""
    q, y, _ = plain_parse(SERIES[series])
    independent, _ = nominal_rms_mm(q, y)
    assert stats["3d"]["rmse_m"] * 1e3 == pytest.approx(independent, abs=0.01)
    assert stats["3d"]["rmse_m"] * 1e3 == pytest.approx(expected_mm, abs=0.01)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("pose-runs")
    out = {s: pose_run(root, s) for s in "AB"}
    _ok(CliRunner().invoke(cli, ["ingest", str(out["A"]), str(out["B"]), "--jobs", "1"]))   # in-process: no worker start-up
    return out


@pytest.fixture(scope="module")
def fitted_b(runs, tmp_path_factory):
    cal = tmp_path_factory.mktemp("cal") / "b.toml"
    res = _ok(CliRunner().invoke(cli, ["calibrate", str(runs["B"]), "--out", str(cal), "--json"]))
    return cal, json.loads(res.stdout), res


@pytest.mark.slow
def test_calibrate_series_b(fitted_b):
    cal, doc, res = fitted_b
    assert doc["n_poses"] == 1495
    _check_nominal(doc["nominal"], "B", 1.08)
    rms = doc["calibrated"]["3d"]["rmse_m"] * 1e3
    assert 0.39 < rms < 0.43                          # real: 0.411 mm (robust soft-L1 fit)
    for axis in ("x", "y", "z", "3d"):
        assert set(doc["calibrated"][axis]) >= {"rmse_m", "mean_m", "std_m", "p95_m", "max_m"}
    kept = doc["kept"]
    assert kept[:9] == ["t_x", "t_y", "t_z", "omega_x", "omega_y", "omega_z", "probe_x", "probe_y", "probe_z"]
    assert all(doc["std"][k] > 0 for k in kept)
    # one reflector-like point per pose: joint 1 theta/d and joint 6 are not identifiable
    for name in ("delta_theta[1]", "delta_d[1]", "delta_theta[6]", "delta_d[6]"):
        assert name in doc["dropped"] and name not in kept
    # the parallel joints 2-4: only the sum of their d is seen, one of them carries it
    assert sum(f"delta_d[{j}]" in kept for j in (2, 3, 4)) == 1
    assert "compliance[2]" in kept and 5e-6 < doc["values"]["compliance[2]"] < 2e-5
    assert "compliance[5]" in doc["undetermined"]     # the wrist: unstable, held at zero and said so
    assert "undetermined" in res.stderr and "compliance[5]" in res.stderr
    assert doc["values"]["probe_z"] == pytest.approx(0.0931, abs=0.001)
    assert {o["line"] for o in doc["outliers"]} >= {857, 534}
    # the probe's rotation in the flange, independently: mean of (R_tracker_base R_base_flange)^T Q
    q, y, euler = plain_parse(SERIES["B"])
    _, _, R = nominal_rms_mm(q, y, with_rotation=True)
    Rf = flange_poses(q)[:, :3, :3]
    mean = (Rotation.from_matrix(np.einsum("ij,njk->nik", R, Rf)).inv()
            * Rotation.from_euler("XYZ", euler, degrees=True)).mean()
    got = Rotation.from_matrix(np.asarray(doc["T_flange_probe"])[:3, :3])
    assert (got.inv() * mean).magnitude() < np.radians(0.1)
    assert got.as_euler("XYZ", degrees=True)[2] == pytest.approx(-90.0, abs=0.1)   # T-Mac turned -90 deg about z
    assert 0.3e-3 < doc["orientation_residual_rad"]["rms"] < 2e-3              # real: 0.89 mrad
    text = cal.read_text()
    assert "+-" in text and "[poses]" in text and "T_flange_probe" in text


@pytest.mark.slow
def test_validate_b_on_a_both_registrations(runs, tmp_path):
    res = _ok(CliRunner().invoke(cli, ["calibrate", str(runs["B"]), "--out", str(tmp_path / "b.toml"),
                                       "--validate", str(runs["A"]), "--json"]))
    v = json.loads(res.stdout)["validation"][0]
    assert v["n_poses"] == 11911
    _check_nominal(v["nominal_refitted"], "A", 0.84)
    refit = v["refitted_registration"]["3d"]["rmse_m"] * 1e3
    assert refit < 0.55                                  # goal of issue 13 (independent fit: 0.59 mm)
    assert v["fitted_registration"]["3d"]["rmse_m"] > 1.0   # the tracker was set up anew between the series


@pytest.mark.slow
def test_evaluate_and_report_pose_run(runs, fitted_b):
    cal, _, _ = fitted_b
    res = _ok(CliRunner().invoke(cli, ["evaluate", str(runs["B"]), "--calibration", str(cal), "--json"]))
    doc = json.loads(res.stdout)[0]
    assert doc["nominal"]["3d"]["rmse_m"] * 1e3 == pytest.approx(1.08, abs=0.01)
    assert doc["calibrated"]["3d"]["rmse_m"] < 0.45e-3
    # the calibration's own registration is B's: on B it scores as well as refitted
    assert doc["calibrated_fitted_registration"]["3d"]["rmse_m"] == pytest.approx(
        doc["calibrated"]["3d"]["rmse_m"], abs=2e-5)
    assert (runs["B"] / "evaluation" / "pose_residuals.parquet").is_file()
    res = _ok(CliRunner().invoke(cli, ["report", str(runs["B"])]))
    html = (runs["B"] / "report" / "index.html").read_text()
    assert html.count("<img") == 3 and "Residual over the workspace" in html and "p95 mm" in html


def test_report_before_evaluate_says_what_to_do(tmp_path):
    run = pose_run(tmp_path, "B")
    _ok(CliRunner().invoke(cli, ["ingest", str(run)]))
    res = CliRunner().invoke(cli, ["report", str(run)])
    assert res.exit_code == 1 and "fusionctl evaluate" in res.stderr


def test_noise_repeatability_series_b(runs):
    res = _ok(CliRunner().invoke(cli, ["noise", str(runs["B"]), "--json"]))
    d = json.loads(res.stdout)[0]
    q, y, _ = plain_parse(SERIES["B"])
    # independent: rows with identical joint angles as written (the file rounds them to 1e-4 rad)
    keys = {}
    for k, row in enumerate(np.round(q / 1e-4).astype(np.int64)):
        keys.setdefault(tuple(row), []).append(k)
    pairs = [v for v in keys.values() if len(v) > 1]
    spans = [np.linalg.norm(y[v[0]] - y[v[1]]) for v in pairs if len(v) == 2]
    assert d["groups"] >= len(pairs) - 5 and d["groups"] > 200
    assert d["median_pair_distance_m"] == pytest.approx(np.median(spans), rel=0.05)
    assert d["median_pair_distance_m"] < 0.05e-3        # ~22 um: the UR10's repeatability under the tracker


def test_noise_without_repeats_fails_naming_file(runs):
    res = CliRunner().invoke(cli, ["noise", str(runs["A"])])
    assert res.exit_code == 1 and "no repeated poses" in res.stderr and "poses.parquet" in res.stderr


def test_pose_options_refused_on_recorded_runs_and_mixing(runs, tmp_path):
    other = tmp_path / "rec"
    other.mkdir()
    (other / "run.toml").write_text('path = "triangle"\nrobot = "ur5e"\n')
    res = CliRunner().invoke(cli, ["calibrate", str(other), "--out", str(tmp_path / "c.toml"), "--payload-kg", "2"])
    assert res.exit_code == 2 and "--payload-kg applies to pose tables only" in res.stderr
    res = CliRunner().invoke(cli, ["calibrate", str(runs["B"]), "--out", str(tmp_path / "c.toml"),
                                   "--validate", str(other)])
    assert res.exit_code == 2 and "together" in res.stderr
    assert not (tmp_path / "c.toml").exists()


def test_orientation_and_temperature_need_their_columns(tmp_path):
    from tests.io.test_io_poses import GENERIC, _generic_csv

    run = tmp_path / "g"
    (run / "raw").mkdir(parents=True)
    _generic_csv(run / "raw" / "g.csv", n=60)
    opts = {k: v for k, v in GENERIC.items() if k not in ("rotation_columns", "temperature_column")}
    body = "".join(f"{k} = {json.dumps(v)}\n" for k, v in opts.items())
    (run / "run.toml").write_text('path = "static"\nrobot = "ur10"\ntool = "tmac"\n\n[devices.poses]\n'
                                  f'file = "raw/g.csv"\nformat = "pose-csv"\n\n[devices.poses.options]\n{body}')
    _ok(CliRunner().invoke(cli, ["ingest", str(run)]))
    for flag, what in (("--orientation", "no probe orientations"), ("--temperature", "no temperature column")):
        res = CliRunner().invoke(cli, ["calibrate", str(run), "--out", str(tmp_path / "c.toml"), flag])
        assert res.exit_code == 1 and what in res.stderr and "poses.parquet" in res.stderr
        assert not (tmp_path / "c.toml").exists()


def test_qr_selection_drops_a_redundant_column():
    rng = np.random.default_rng(1)
    J = rng.normal(size=(200, 5))
    J = np.c_[J, 2.0 * J[:, 3] - J[:, 4]]                  # column 5 is a combination of 3 and 4
    sel = pc.select_by_qr(J, ["r0", "r1", "p0", "p1", "p2", "p3"], ["r0", "r1"], tolerance=1e-6)
    assert len(sel.kept) == 5 and sel.kept[:2] == ("r0", "r1") and len(sel.dropped) == 1
    assert np.isfinite(sel.condition)


def test_fit_recovers_known_deltas_on_a_simulated_table():
    """A table generated by the model itself with known deltas and 20 um noise: the fit finds them."""
    from fusionctl.robots import load_robot

    spec = load_robot("ur10")
    rng = np.random.default_rng(3)
    q = rng.uniform(-2.5, 2.5, size=(400, 6))
    opts = pc.PoseFitOptions(compliance=(2, 3), payload_kg=1.5, loss="linear")
    truth = pc.PoseModel(spec, pc.PoseData(q=q, y=np.zeros((400, 3))), opts)
    x = np.zeros(len(truth.names))
    x[0:3] = [1.0, -2.0, 0.3]
    x[6:9] = [0.0, 0.0, 0.09]
    set_ = {"delta_a[2]": 4e-4, "delta_alpha[3]": -1e-3, "delta_theta[4]": 8e-4, "compliance[2]": 1e-5}
    for k, v in set_.items():
        x[truth.index[k]] = v
    y = truth.predict(x)[0] + rng.normal(scale=20e-6, size=(400, 3))
    fit = pc.fit_pose_table(spec, pc.PoseData(q=q, y=y), opts, probe_prior=(0, 0, 0.1))
    for k, v in set_.items():
        assert fit.values[k] == pytest.approx(v, abs=4 * fit.std[k] + 1e-9)
    assert np.sqrt(np.mean(np.sum(fit.residual_m ** 2, 1))) < 40e-6


def test_bench_is_listed_by_its_cli_name():
    from fusionctl.bench import available

    benches = available()
    assert "calibration-real" in benches and "calibration_real" not in benches
    assert "report" in benches                       # the others keep their module names


@pytest.mark.slow
def test_bench_calibration_real_quick():
    from fusionctl.bench import available

    fig = available()["calibration-real"].run(quick=True)
    assert fig["fitted_poses_A"] == 2978 and fig["fitted_poses_B"] == 1495
    assert fig["B->A goal met"] is True
    assert fig["B->A held-out RMS, registration refitted (mm)"] < fig["B->A held-out nominal FK RMS, own registration (mm)"]
    assert 0.40 < fig["A->B held-out RMS, registration refitted (mm)"] < 0.46
    # the floor (the same model fitted on B itself) lies below what A's fit reaches on B
    assert fig["A->B floor: same model fitted on B itself (mm)"] < fig["A->B held-out RMS, registration refitted (mm)"]
    assert 0.40 < fig["A->B [--tilt-joints 1] held-out RMS, registration refitted (mm)"] < 0.47


@pytest.mark.slow
def test_pose_fit_agrees_with_identify_on_series_b():
    """core.identification.identify takes the table's arrays directly (no fake time series) and
    reproduces the issue's 0.410 mm fitted on B; the pose-table fit agrees with it."""
    from fusionctl.core.identification import identify
    from fusionctl.io import poses
    from fusionctl.robots import load_robot, load_tool

    spec, tool = load_robot("ur10"), load_tool("tmac")
    df = poses.read(SERIES["B"], format="ipa-poses").table
    q, y = df.select([f"q_{i}" for i in range(6)]).to_numpy(), df.select("x", "y", "z").to_numpy()
    ident = identify(spec, tool, q, y)
    assert ident.rms_m * 1e3 == pytest.approx(0.410, abs=0.003)
    fit = pc.fit_pose_table(spec, pc.PoseData(q=q, y=y), pc.PoseFitOptions(payload_kg=tool.mass, loss="linear"),
                            probe_prior=tool.smr_tool)
    rms = np.sqrt(np.mean(np.sum(fit.residual_m ** 2, 1)))
    assert rms == pytest.approx(ident.rms_m, abs=5e-6)


@pytest.mark.slow
def test_fit_payload_is_reported_undetermined_on_series_b(runs, tmp_path):
    res = _ok(CliRunner().invoke(cli, ["calibrate", str(runs["B"]), "--out", str(tmp_path / "p.toml"),
                                       "--fit-payload", "--json"]))
    doc = json.loads(res.stdout)
    assert "payload_kg" in doc["undetermined"] and "payload_kg" not in doc["kept"]
    assert "held at the nominal 1.5 kg" in doc["undetermined"]["payload_kg"]
    assert "compliance[2]" in doc["kept"] and "compliance[3]" in doc["kept"]   # judged again once it is held
    assert "payload_kg undetermined" in res.stderr


@pytest.mark.parametrize("loss", ["soft_l1", "huber"])
def test_robust_loss_lists_injected_outliers(loss):
    """Three poses moved by 3 mm in a simulated table: listed by line, the fit barely moved."""
    from fusionctl.robots import load_robot

    spec = load_robot("ur10")
    rng = np.random.default_rng(5)
    q = rng.uniform(-2.5, 2.5, size=(300, 6))
    opts = pc.PoseFitOptions(compliance=(), loss=loss)
    model = pc.PoseModel(spec, pc.PoseData(q=q, y=np.zeros((300, 3))), opts)
    x = np.zeros(len(model.names))
    x[0:3], x[6:9] = [1.0, -2.0, 0.3], [0.0, 0.0, 0.09]
    x[model.index["delta_a[2]"]] = 5e-4
    y = model.predict(x)[0] + rng.normal(scale=20e-6, size=(300, 3))
    bad = [10, 150, 222]
    y[bad] += [3e-3, 0.0, 0.0]
    lines = np.arange(2, 302)
    fit = pc.fit_pose_table(spec, pc.PoseData(q=q, y=y, lines=lines), opts, probe_prior=(0, 0, 0.1))
    assert sorted(ln for ln, _ in fit.outliers) == [int(lines[k]) for k in bad]
    assert fit.values["delta_a[2]"] == pytest.approx(5e-4, abs=2e-5)


def test_off_axis_moment_of_the_base_bearing_by_hand():
    """Joint 1's bearing carries the whole arm: its moment is sum m_i p_i x (0, 0, g) with
    p_i the link centres of mass (plain DH product) — the part across the vertical axis."""
    from fusionctl.core.kinematics import dh_link_transform
    from fusionctl.robots import load_robot

    spec = load_robot("ur10")
    a, d, alpha, theta0 = spec.dh.as_arrays()
    q = np.array([[0.3, -1.2, 1.4, -0.7, 1.1, 0.2], [-2.0, -0.4, -1.9, 2.2, -0.5, 1.0]])
    com_flange, payload = np.array([0.0, 0.0, 0.05]), 1.2
    got = pc.off_axis_moments(spec, q, payload, com_flange)
    for k, qk in enumerate(q):
        T, moment = np.eye(4), np.zeros(3)
        for i in range(6):
            T = T @ dh_link_transform(a[i], d[i], alpha[i], qk[i] + theta0[i])
            p = T[:3, :3] @ np.asarray(spec.links[i].com) + T[:3, 3]
            moment += spec.links[i].mass * np.cross(p, [0.0, 0.0, 9.80665])
        moment += payload * np.cross(T[:3, :3] @ com_flange + T[:3, 3], [0.0, 0.0, 9.80665])
        assert got[k, 0] == pytest.approx([moment[0], moment[1], 0.0], abs=1e-6 * np.abs(moment).max())
    assert np.all(got[:, :, 2] == 0.0)


def test_fit_recovers_a_base_tilt_on_a_simulated_table():
    """A table generated with the base bearing tilting 8 urad/N m (20 um noise): the fit finds
    the tilt, and without it the residual is larger."""
    from fusionctl.robots import load_robot

    spec = load_robot("ur10")
    rng = np.random.default_rng(5)
    q = rng.uniform(-2.5, 2.5, size=(400, 6))
    opts = pc.PoseFitOptions(compliance=(), payload_kg=1.5, loss="linear", tilt=(1,))
    truth = pc.PoseModel(spec, pc.PoseData(q=q, y=np.zeros((400, 3))), opts)
    x = np.zeros(len(truth.names))
    x[0:3] = [1.0, -2.0, 0.3]
    x[6:9] = [0.0, 0.0, 0.09]
    x[truth.index["tilt[1]"]] = 8e-6
    x[truth.index["delta_a[2]"]] = 4e-4
    y = truth.predict(x)[0] + rng.normal(scale=20e-6, size=(400, 3))
    fit = pc.fit_pose_table(spec, pc.PoseData(q=q, y=y), opts, probe_prior=(0, 0, 0.1))
    assert fit.values["tilt[1]"] == pytest.approx(8e-6, abs=4 * fit.std["tilt[1]"])
    assert fit.extras()["tilt_joints"] == [1] and fit.extras()["tilt_rad_per_nm"][0] == fit.values["tilt[1]"]
    rigid = pc.fit_pose_table(spec, pc.PoseData(q=q, y=y), replace_opts(opts, tilt=()), probe_prior=(0, 0, 0.1))
    rms = lambda f: np.sqrt(np.mean(np.sum(f.residual_m ** 2, 1)))
    assert rms(fit) < 40e-6 < rms(rigid)


def replace_opts(opts, **kw):
    from dataclasses import replace

    return replace(opts, **kw)


def test_block_folds_are_disjoint_contiguous_blocks_of_one_joint():
    q = np.random.default_rng(2).uniform(-3, 3, size=(103, 6))
    blocks = pc.block_folds(q, 5, joint=1)
    assert sorted(np.concatenate(blocks).tolist()) == list(range(103))
    for lo, hi in itertools.pairwise(blocks):
        assert q[lo, 0].max() <= q[hi, 0].min()
    random = pc.block_folds(q, 5, joint=None)
    assert sorted(np.concatenate(random).tolist()) == list(range(103))
    assert any(q[lo, 0].max() > q[hi, 0].min() for lo, hi in itertools.pairwise(random))
    with pytest.raises(ValueError):
        pc.block_folds(q, 1)


@pytest.mark.slow
def test_cross_validation_prefers_the_true_model_on_a_simulated_table():
    """Generated with a base tilt: block CV (never seeing another table) scores the model with
    the tilt near the noise, the rigid one worse."""
    from fusionctl.robots import load_robot

    spec = load_robot("ur10")
    rng = np.random.default_rng(7)
    q = rng.uniform(-2.5, 2.5, size=(300, 6))
    opts = pc.PoseFitOptions(compliance=(), loss="linear", tilt=(1,))
    truth = pc.PoseModel(spec, pc.PoseData(q=q, y=np.zeros((300, 3))), opts)
    x = np.zeros(len(truth.names))
    x[0:3] = [1.0, -2.0, 0.3]
    x[6:9] = [0.0, 0.0, 0.09]
    x[truth.index["tilt[1]"]] = 1e-5
    data = pc.PoseData(q=q, y=truth.predict(x)[0] + rng.normal(scale=20e-6, size=(300, 3)))
    with_tilt = pc.cross_validate(spec, data, opts, folds=4, probe_prior=(0, 0, 0.1))
    rigid = pc.cross_validate(spec, data, replace_opts(opts, tilt=()), folds=4, probe_prior=(0, 0, 0.1))
    assert len(with_tilt["fold_rmse_m"]) == 4
    assert with_tilt["rmse_m"] < 2.0 * 20e-6 * np.sqrt(3) < rigid["rmse_m"]


def test_tilt_joints_checked_and_pose_tables_only(runs, tmp_path):
    res = CliRunner().invoke(cli, ["calibrate", str(runs["B"]), "--out", str(tmp_path / "c.toml"),
                                   "--tilt-joints", "7"])
    assert res.exit_code == 2 and "--tilt-joints" in res.stderr and "1..6" in res.stderr
    res = CliRunner().invoke(cli, ["calibrate", str(runs["B"]), "--out", str(tmp_path / "c.toml"),
                                   "--tilt-joints", "x"])
    assert res.exit_code == 2 and "--tilt-joints" in res.stderr
    other = tmp_path / "rec"
    other.mkdir()
    (other / "run.toml").write_text('path = "triangle"\nrobot = "ur5e"\n')
    res = CliRunner().invoke(cli, ["calibrate", str(other), "--out", str(tmp_path / "c.toml"), "--tilt-joints", "1"])
    assert res.exit_code == 2 and "--tilt-joints applies to pose tables only" in res.stderr
    assert not (tmp_path / "c.toml").exists()


@pytest.mark.slow
def test_tilt_written_and_read_back_by_evaluate(runs, tmp_path):
    """calibrate --tilt-joints 1 on Series B writes the tilt; evaluate applies it (removing it
    from the file makes the same calibration score worse on the same table)."""
    cal = tmp_path / "tilt.toml"
    doc = json.loads(_ok(CliRunner().invoke(cli, ["calibrate", str(runs["B"]), "--out", str(cal),
                                                  "--tilt-joints", "1", "--json"])).stdout)
    assert "tilt[1]" in doc["kept"] and doc["std"]["tilt[1]"] > 0
    import tomllib

    text = cal.read_text()
    written = tomllib.loads(text)["poses"]
    assert written["tilt_joints"] == [1] and written["tilt_rad_per_nm"][0] == pytest.approx(doc["values"]["tilt[1]"])
    ev = lambda c: json.loads(_ok(CliRunner().invoke(cli, ["evaluate", str(runs["B"]), "--calibration", str(c),
                                                           "--json"])).stdout)[0]
    with_tilt = ev(cal)["calibrated_fitted_registration"]["3d"]["rmse_m"]
    assert with_tilt == pytest.approx(doc["calibrated"]["3d"]["rmse_m"], abs=2e-5)
    bare = tmp_path / "bare.toml"
    import tomli_w

    for key in ("tilt_joints", "tilt_rad_per_nm"):
        del written[key]
    bare.write_text(tomli_w.dumps({**tomllib.loads(text), "poses": written}))
    assert ev(bare)["calibrated_fitted_registration"]["3d"]["rmse_m"] > with_tilt + 0.05e-3
