"""fusionctl calibrate refuses what the data do not support (issue 14, section 1), on hand-made
ingested runs (tests/support/evaluation_synth.py) and synthetic poses: never an implausible file, never
one that `fusionctl run` would reject."""

import json
import shutil

import numpy as np
import polars as pl
import pytest
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

import tests.support.evaluation_synth as synth
from tests.support.evaluation_synth import make_run
from fusionctl.cli import cli
from fusionctl.core.elastic import deflected_angles
from fusionctl.core.identification import identify
from fusionctl.core.kinematics import RobotKinematics
from fusionctl.core.registration import fit_registration
from fusionctl.core.robot import Calibration
from fusionctl.errors import ConfigError, EvaluationError
from fusionctl.io.parquet import read_table, write_table
from fusionctl.robots import calibration_to_toml, load_calibration, load_robot, load_tool
from fusionctl.stages import calibrate as calibrate_stage
from fusionctl.stages.calibrate import calibrate_runs
from fusionctl.runinputs import load_inputs
from fusionctl.stages.registration import robot_standstills

Q0 = np.array([0.0, -1.6, 1.6, -1.57, -1.57, 0.0])


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("calibrate")
    return {"cal": make_run(root / "cal", path="calibration", seed=21, dwell_poses=16, estimates=False),
            "tri": make_run(root / "tri", seed=22, estimates=False)}


def copy(made, tmp_path, name):
    shutil.copytree(made.root, tmp_path / name)
    return tmp_path / name


def observe(cal, tool, T, Q, smr, compliance=None, noise=0.0, rng=None):
    """SMR points in the tracker frame of the robot ``cal`` (with ``compliance``) at encoder angles Q."""
    kin = RobotKinematics(load_robot("ur5e"), cal, tool)
    ql = Q if compliance is None else deflected_angles(kin, Q, np.asarray(compliance), iterations=5)
    P = kin.poses(ql, "tool")
    s = P[:, :3, 3] + P[:, :3, :3] @ smr
    y = s @ T[:3, :3].T + T[:3, 3]
    return y if not noise else y + rng.normal(0, noise, y.shape)


# --- the motion run with one standstill (the case) ----------------------------------------

def test_a_path_run_with_motion_is_refused_not_written(runs, tmp_path):
    """A triangle has a standstill at each end (one pose twice): moving samples used to bypass
    the "10 poses" refusal and gave an impossible file with exit 0."""
    out = tmp_path / "tri.toml"
    res = CliRunner().invoke(cli, ["calibrate", str(runs["tri"].root), "--motion", "--out", str(out)])
    assert res.exit_code == 1, res.output
    assert "distinct standstill poses" in res.output and "moving samples cannot replace them" in res.output
    assert not out.exists()


# --- physical bounds, compliance >= 0, conditioning ---------------------------------------------------

def test_a_value_beyond_the_physical_bounds_is_refused_unless_widened():
    rng = np.random.default_rng(3)
    robot, tool = load_robot("ur5e"), load_tool()
    far = Calibration(robot="ur5e", delta_a=(0.0, 0.025, 0.0, 0.0, 0.0, 0.0))    # a 25 mm longer upper arm
    Q = Q0 + rng.uniform(-0.7, 0.7, (40, 6))
    y = observe(far, tool, synth.tracker_pose(), Q, np.asarray(tool.smr_tool), noise=2e-6, rng=rng)
    with pytest.raises(EvaluationError, match=r"implausible calibration: delta_a\[2\] = 2.5e\+04 um outside"):
        identify(robot, tool, Q, y, fit_compliance=False)
    res = identify(robot, tool, Q, y, fit_compliance=False, bounds_scale=3.0)
    assert res.calibration.delta_a[1] == pytest.approx(0.025, abs=1e-5)
    with pytest.raises(ConfigError, match="bounds scale"):
        identify(robot, tool, Q, y, bounds_scale=50.0)


def test_a_compliance_fitted_negative_is_held_at_zero():
    """Data whose joint 3 behaves like a negative spring (an unmodelled effect): the fit holds its
    compliance at 0 and says so; it used to write the negative value."""
    rng = np.random.default_rng(4)
    robot, tool = load_robot("ur5e"), load_tool()
    compliance = (0.0, 4e-5, -3e-5, 2e-4, 2e-4, 0.0)
    Q = Q0 + rng.uniform(-0.7, 0.7, (40, 6))
    y = observe(None, tool, synth.tracker_pose(), Q, np.asarray(tool.smr_tool), compliance, 2e-6, rng)
    res = identify(robot, tool, Q, y)
    assert res.calibration.joint_compliance[2] == 0.0
    assert "fitted negative" in res.selection.dropped["compliance[3]"]
    assert all(c >= 0 for c in res.calibration.joint_compliance)


def test_an_ill_conditioned_fit_is_refused_with_the_fitted_set():
    """Twelve poses within 4 degrees of each other: condition 5.7e3 (the issue's unflagged 7e3
    is worse), refused with the fitted values and their std; accepted only if asked."""
    rng = np.random.default_rng(5)
    robot, tool = load_robot("ur5e"), load_tool()
    Q = Q0 + rng.uniform(-0.07, 0.07, (12, 6))
    y = observe(synth.TRUE_CAL, tool, synth.tracker_pose(), Q, np.asarray(tool.smr_tool), noise=2e-6, rng=rng)
    with pytest.raises(EvaluationError, match=r"not determined by these data: condition 5.7\d+e\+03") as exc:
        identify(robot, tool, Q, y)
    assert "Fitted: smr_x" in exc.value.message and " +- " in exc.value.message
    assert identify(robot, tool, Q, y, max_condition=1e4).selection.condition > 5e3


# --- the gauge -----------------------------------------------------------------------------------------

def test_the_gauge_needs_enough_distinct_poses(runs, tmp_path, monkeypatch):
    monkeypatch.setattr(calibrate_stage, "MIN_GAUGE_POSES", 40)       # more than the run's 16
    with pytest.raises(EvaluationError, match="the gauge .* needs the controller's TCP at 40 distinct"):
        calibrate_runs([runs["cal"].root], tmp_path / "c.toml", gauge="controller")
    assert not (tmp_path / "c.toml").exists()
    res = calibrate_runs([runs["cal"].root], tmp_path / "a.toml", gauge="auto")
    assert res.gauge is None and any("stay nominal" in n for n in res.notes)
    assert res.calibration.delta_d[0] == 0.0 and res.calibration.delta_theta[5] == 0.0


# --- validation ------------------------------------------------------------------------------------------

def test_a_calibration_worse_than_nominal_on_a_held_out_run_is_refused(runs, tmp_path, monkeypatch):
    """The held-out run's robot is the nominal one (repaired, say): the calibration predicts it
    worse than the nominal model, and is not written."""
    monkeypatch.setattr(synth, "TRUE_CAL", Calibration(robot="ur5e"))
    held = make_run(tmp_path / "nominal-robot", path="calibration", seed=23, dwell_poses=12, estimates=False).root
    monkeypatch.undo()
    out = tmp_path / "cal.toml"
    with pytest.raises(EvaluationError, match="worse than the nominal model on held-out data"):
        calibrate_runs([runs["cal"].root], out, validate=[held])
    assert not out.exists()


def test_validation_warns_when_the_tracker_moved_and_refits_on_request(runs, tmp_path, monkeypatch):
    moved = synth.tracker_pose()
    moved[:3, 3] += [0.8, -1.2, 0.05]
    moved[:3, :3] = Rotation.from_euler("z", 0.3).as_matrix() @ moved[:3, :3]
    monkeypatch.setattr(synth, "tracker_pose", lambda: moved.copy())
    held = make_run(tmp_path / "moved", seed=24, estimates=False).root
    monkeypatch.undo()
    res = CliRunner().invoke(cli, ["calibrate", str(runs["cal"].root), "--out", str(tmp_path / "a.toml"),
                                   "--validate", str(held), "--gauge", "none"])
    assert res.exit_code == 0, res.output
    assert "WARNING: held-out run moved: the tracker seems to have moved" in res.output
    assert "--validate-registration refit" in res.output and "TRACKER MOVED?" in res.output
    res = CliRunner().invoke(cli, ["calibrate", str(runs["cal"].root), "--out", str(tmp_path / "b.toml"),
                                   "--validate", str(held), "--gauge", "none", "--validate-registration", "refit",
                                   "--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    v = doc["validation"][0]
    assert v["tracker_moved"] is True
    reused = v["calibrated"]["smr_vs_tracker"]["3d"]["rmse_m"]
    refit = v["calibrated"]["smr_vs_tracker_refit"]["3d"]["rmse_m"]
    assert reused > 0.1 and refit < 50e-6          # metres off with the old registration; noise level refitted


# --- point exports ------------------------------------------------------------------------------------------

def test_a_point_export_with_one_averaged_row_per_point_calibrates(runs, tmp_path):
    """The usual tracker export: one averaged row per named point. It used to give "0 points"."""
    run = copy(runs["cal"], tmp_path, "points")
    trk = run / "aligned" / "tracker.parquet"
    df, _ = read_table(trk)
    segs = robot_standstills(load_inputs(run))
    t = df["t_ns"].to_numpy() * 1e-9
    xyz = df.select("x", "y", "z").to_numpy()
    rows = []
    for k, s in enumerate(segs):
        inside = (t >= s.t_start_s) & (t <= s.t_end_s) & np.all(np.isfinite(xyz), axis=1)
        mid = int(np.median(np.flatnonzero(inside)))
        rows.append({"t_ns": int(df["t_ns"][mid]), "x": float(xyz[inside, 0].mean()),
                     "y": float(xyz[inside, 1].mean()), "z": float(xyz[inside, 2].mean()), "point_id": f"P{k + 1}"})
    rows.append({"t_ns": int(df["t_ns"][-1]) + 10_000_000_000, "x": 1.0, "y": 2.0, "z": 3.0, "point_id": "LATE"})
    write_table(pl.DataFrame(rows), trk)
    out = tmp_path / "points.toml"
    res = CliRunner().invoke(cli, ["calibrate", str(run), "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert f"{len(segs)} standstill points" in res.output
    assert "1 points skipped: points: 1 points with fewer than 3 robot samples within +-20 ms" in res.output
    assert load_calibration(out, robot="ur5e").T_tracker_base is not None


# --- the nominal baseline -------------------------------------------------------------------------------------

def test_the_nominal_baseline_fits_the_reflector_offset_and_says_so():
    """The tool file's SMR is 20 mm off: the robust registration holds the offset at the prior
    when the model error swamps it, and the baseline looked 2x worse than the nominal model is."""
    rng = np.random.default_rng(6)
    robot, tool = load_robot("ur5e"), load_tool()
    Q = Q0 + rng.uniform(-0.7, 0.7, (40, 6))
    smr = np.asarray(tool.smr_tool) + [0.0, 0.0, 0.02]
    big = Calibration(robot="ur5e", delta_theta=(0.0, 9e-3, -6e-3, 3e-3, 0.0, 0.0),
                      delta_a=(0.0, 6e-3, -3e-3, 0.0, 0.0, 0.0))
    y = observe(big, tool, synth.tracker_pose(), Q, smr, noise=2e-6, rng=rng)
    res = identify(robot, tool, Q, y, fit_compliance=False)
    kin = RobotKinematics(robot, None, tool)
    T = kin.poses(Q, "tool")
    held = fit_registration(T[:, :3, 3], T[:, :3, :3], y, smr_prior=np.asarray(tool.smr_tool))
    assert held.fixed == ("smr_tool_m",)              # the registration alone holds it at the prior ...
    assert res.nominal_rms_m < held.rms_m / 3          # ... and the baseline was inflated (13 mm vs 2.7 mm)
    # the baseline's offset: fitted, not the tool file's prior
    assert abs(res.nominal_smr_tool[2] - tool.smr_tool[2]) > 5e-3
    assert res.nominal_smr_held == ()


# --- the round trip: calibrate never writes what run rejects ----------------------------------------------------

def test_calibrate_output_is_accepted_by_run_and_impossible_files_are_refused(runs, tmp_path):
    from fusionctl.stages.estimate import run_estimator

    out = tmp_path / "cal.toml"
    res = CliRunner().invoke(cli, ["calibrate", str(runs["cal"].root), "--out", str(out), "--bounds-scale", "10"])
    assert res.exit_code == 0, res.output
    cal = load_calibration(out, robot="ur5e")
    assert all(c >= 0 for c in cal.joint_compliance)
    tri = copy(runs["tri"], tmp_path, "tri")
    assert run_estimator(tri, "fk", label="fk-cal", calibration=out).is_file()
    # a file calibrate could not have written: a negative compliance, an impossible delta
    bad = tmp_path / "bad.toml"
    bad.write_text(calibration_to_toml(Calibration(robot="ur5e", joint_compliance=(0, 4e-5, -4e-5, 0, 0, 0))))
    res = CliRunner().invoke(cli, ["run", str(tri), "-e", "fk", "--calibration", str(bad)])
    assert res.exit_code == 2 and "compliance.rad_per_nm" in res.output and "negative" in res.output
    bad.write_text(calibration_to_toml(Calibration(robot="ur5e", delta_d=(19.5, 0, 0, 0, 0, 0))))
    res = CliRunner().invoke(cli, ["run", str(tri), "-e", "fk", "--calibration", str(bad)])
    assert res.exit_code == 2 and "delta.d" in res.output and "outside the bound" in res.output
    # and --bounds-scale is limited to what a file may hold
    res = CliRunner().invoke(cli, ["calibrate", str(runs["cal"].root), "--out", str(out), "--bounds-scale", "20"])
    assert res.exit_code == 2
