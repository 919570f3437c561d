"""Evaluation, registration and calibration on a simulated campaign (simulate -> ingest -> run).

One small campaign (calibration run with 16 poses, two triangles and an ISO contour at
150 mm/s) serves every test. To keep the file fast, the runs are ingested with their
robot and tracker files only (evaluation reads nothing else).
"""

import json
import tomllib
from pathlib import Path

import numpy as np
import pytest
import tomli_w
from scipy.spatial.transform import Rotation

from fusionctl.io.parquet import read_table
from fusionctl.rundir import RunDir
from fusionctl.sim import simulate_campaign
from fusionctl.stages.calibrate import calibrate_runs
from fusionctl.stages.evaluate import evaluate_run
from fusionctl.stages.ingest import ingest_run
from fusionctl.stages.registration import fit_registration_runs
from fusionctl.stages.estimate import run_estimator

pytestmark = pytest.mark.slow

PIPELINE = """
name = "evaluation-test"
robot = "ur5e"
tool = "sensing-unit"
[simulate]
seed = 11
[simulate.path]
calibration_poses = 16
[[simulate.runs]]
path = "calibration"
feed_mm_s = 100.0
repetitions = 1
[[simulate.runs]]
path = "triangle"
feed_mm_s = 150.0
repetitions = 2
[[simulate.runs]]
path = "iso"
feed_mm_s = 150.0
repetitions = 1
"""


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    root = tmp_path_factory.mktemp("sim")
    (root / "pipeline.toml").write_text(PIPELINE)
    runs = simulate_campaign(root / "pipeline.toml", root / "c")
    for run in runs:
        doc = tomllib.loads((run / "run.toml").read_text())
        for device in ("imu", "optical"):
            doc["devices"].pop(device)
        (run / "run.toml").write_text(tomli_w.dumps(doc))
        ingest_run(run, rates=())
        for name in ("rpd", "fk"):
            run_estimator(run, name)
    by = {Path(r).name: Path(r) for r in runs}
    return root / "c", by


@pytest.fixture(scope="module")
def cal_file(campaign, tmp_path_factory) -> Path:
    """``fusionctl calibrate``'s defaults on the campaign's calibration run, fitted once for
    every test that scores with it."""
    _, runs = campaign
    path = tmp_path_factory.mktemp("calibration") / "cal.toml"
    calibrate_runs([runs["calibration_f100_r01"]], path)
    return path


def truth_meta(run: Path) -> dict:
    return read_table(RunDir(run).truth)[1]["truth"]


def test_registration_on_the_calibration_run_is_at_the_noise_level(campaign):
    _, runs = campaign
    cal = runs["calibration_f100_r01"]
    truth = truth_meta(cal)
    T_true = np.asarray(truth["T_tracker_base"])
    sigma = truth["tracker"]["noise_m"] if isinstance(truth.get("tracker"), dict) and "noise_m" in truth["tracker"] \
        else 9.3e-6
    for static in (True, False):
        fit = fit_registration_runs([cal], source="truth", static=static)
        reg = fit.registration
        T = reg.T_tracker_base
        assert np.abs(T[:3, 3] - T_true[:3, 3]).max() < 1e-4                                  # 0.1 mm
        assert np.linalg.norm(Rotation.from_matrix(T[:3, :3].T @ T_true[:3, :3]).as_rotvec()) < 1e-4  # 0.1 mrad
        assert np.abs(reg.smr_tool - truth["smr_tool_m"]).max() < 2e-5
        assert reg.fixed == ()
        if static:   # averaged standstills: the noise of a mean
            assert reg.rms_m < 2 * fit.noise_rms_m
        else:        # every sample: 3-D noise sqrt(3) sigma, plus what clock alignment leaves
            assert np.sqrt(3) * sigma * 0.9 < reg.rms_m < np.sqrt(3) * sigma * 1.6
            assert fit.noise_rms_m == pytest.approx(np.sqrt(3) * sigma, rel=0.15)


def test_calibration_meets_its_held_out_target(campaign, tmp_path):
    _, runs = campaign
    held_out = [runs["triangle_f150_r01"], runs["iso_f150_r01"]]
    res = calibrate_runs([runs["calibration_f100_r01"]], tmp_path / "cal.toml", validate=held_out)
    assert res.identification.rms_m < 10e-6 < 100e-6 < res.identification.nominal_rms_m
    assert "delta_d[3]" in res.identification.selection.dropped      # the parallel joints 2-4
    for v in res.validation:
        cal, nom = v["calibrated"], v["nominal"]
        # the model's prediction of what the tracker sees, against the truth: below 50 um RMS
        assert cal["smr_vs_truth"]["3d"]["rmse_m"] < 50e-6, v["run"]
        assert nom["smr_vs_truth"]["3d"]["rmse_m"] > 2 * cal["smr_vs_truth"]["3d"]["rmse_m"]
        # the TCP in base: the nominal model is a millimetre off; calibrated, what varies along
        # the path (elastic dynamics, encoder noise) stays below 30 um per axis, and a constant is
        # left: the gauge the reflector cannot see, taken from the controller's model
        assert nom["tcp_vs_truth_base"]["3d"]["rmse_m"] > 5e-4
        assert cal["tcp_vs_truth_base"]["3d"]["rmse_m"] < nom["tcp_vs_truth_base"]["3d"]["rmse_m"] / 5
        assert max(cal["tcp_vs_truth_base"][a]["std_m"] for a in "xyz") < 30e-6, v["run"]
    text = (tmp_path / "cal.toml").read_text()
    assert "gauge from the controller's TCP" in text and "[compliance]" in text and "[registration]" in text


def test_evaluate_writes_every_run_of_the_campaign(campaign):
    root, runs = campaign
    for name, run in runs.items():
        doc = evaluate_run(run, force=True)
        assert (run / "evaluation" / "registration.json").is_file() and (run / "evaluation" / "metrics.json").is_file()
        if name.startswith("calibration"):
            # nothing else to fit on: scored on itself, and said to be optimistic
            assert doc["registration"]["mode"] == "self" and doc["optimistic"] is True
            continue
        assert doc["registration"]["mode"] == "calibration-run"
        assert doc["registration"]["fitted_on"] == ["calibration_f100_r01"] and doc["optimistic"] is False
        assert doc["association"]["n_used"] > 0.9 * doc["association"]["n_tracker"]
        rpd = doc["estimators"]["rpd"]
        assert set(rpd["truth"]) == {"x", "y", "z", "3d"}
        assert rpd["iso9283"]["AT_m"] is not None
        if name.startswith("triangle"):   # P0 -> W1 -> W2 -> W3 -> W1, the run-in in line with W1-W2
            wp = truth_meta(run)["waypoints_m"]
            np.testing.assert_allclose([c["point_m"] for c in rpd["iso9283"]["corners"]], [wp["W2"], wp["W3"]],
                                       atol=1e-9)
        # the controller's TCP misses the elastic deflection: a millimetre-level error
        # (against the truth); with its own registration, the tracker hides most of it
        assert rpd["truth"]["3d"]["rmse_m"] > 3e-4
        assert doc["registration"]["rms_m"] > 10 * doc["registration"]["noise_rms_m"]
        assert any("absorbed into the registration" in n for n in doc["registration"]["notes"])


def test_scores_with_the_calibrated_registration_agree_with_the_truth(campaign, cal_file):
    _, runs = campaign
    run = runs["triangle_f150_r01"]
    run_estimator(run, "fk", label="fk-cal", calibration=cal_file)
    doc = evaluate_run(run, registration=cal_file, force=True)
    assert doc["registration"]["source"] == "fk"
    e = doc["estimators"]
    # against the tracker, the calibrated FK is at the level of encoder noise and dynamics
    assert e["fk-cal"]["axes"]["3d"]["rmse_m"] < 60e-6
    # and the controller's own error now shows against the tracker as it does against the truth
    assert e["rpd"]["axes"]["3d"]["rmse_m"] == pytest.approx(e["rpd"]["truth"]["3d"]["rmse_m"], rel=0.35)
    assert e["fk"]["axes"]["3d"]["rmse_m"] == pytest.approx(e["fk"]["truth"]["3d"]["rmse_m"], rel=0.35)
    metrics_json = json.loads((run / "evaluation" / "metrics.json").read_text())
    assert metrics_json["registration"]["fitted_on"] == ["calibration_f100_r01"]   # the runs the calibration was fitted on
    # against the tracker the calibrated FK is unbiased: the tracker's TCP carries the SMR
    # offset with the calibrated model's orientation (the controller's misses ~1 mrad of deflection)
    assert max(abs(e["fk-cal"]["axes"][a]["mean_m"]) for a in "xyz") < 10e-6
    # what separates tracker and truth scores is a constant: the gauge the tracker cannot see
    # (joint 1's zero and height, the transform after joint 6), taken from the controller's
    # model, whose residual (2e-5 rad or m per DH parameter) is ~0.1 mm at the TCP
    for a in "xyz":
        assert abs(e["fk-cal"]["truth"][a]["std_m"] - e["fk-cal"]["axes"][a]["std_m"]) < 10e-6
    gauge = np.array([e["fk-cal"]["truth"][a]["mean_m"] - e["fk-cal"]["axes"][a]["mean_m"] for a in "xyz"])
    assert np.linalg.norm(gauge) < 200e-6


def test_a_calibration_registration_takes_the_orientation_from_its_model(campaign, cal_file):
    """The campaign passes the calibration file both as calibration and as registration; the
    scores must be those of the registration's own model, not of the controller's orientation."""
    _, runs = campaign
    run = runs["triangle_f150_r02"]
    run_estimator(run, "fk", label="fk-cal", calibration=cal_file)
    alone = evaluate_run(run, registration=cal_file, estimators=["fk-cal"], force=True)
    both = evaluate_run(run, registration=cal_file, calibration=cal_file, source="rpd", estimators=["fk-cal"],
                        force=True)
    assert both["registration"]["source"] == alone["registration"]["source"] == "fk"
    assert both["estimators"]["fk-cal"]["axes"] == alone["estimators"]["fk-cal"]["axes"]


def test_calibration_with_moving_samples_identifies_joint_1(campaign, tmp_path):
    """Moving, joint 1 carries the inertial load (at standstill nothing): its compliance comes
    out near the simulated 1/stiffness, with the tracker's leftover time shift beside it."""
    _, runs = campaign
    held_out = [runs["triangle_f150_r01"], runs["iso_f150_r01"]]
    res = calibrate_runs([runs["calibration_f100_r01"]], tmp_path / "cal.toml", motion=True, validate=held_out)
    true_compliance = 1.0 / np.asarray(truth_meta(runs["calibration_f100_r01"])["joints"]["stiffness_nm_rad"])
    assert "compliance[1]" in res.identification.selection.kept
    assert res.calibration.joint_compliance[0] == pytest.approx(true_compliance[0], rel=0.25)
    assert abs(res.identification.values["time_shift"]) < 1e-3          # s: the alignment's leftover
    assert res.data.n_motion > 100
    for v in res.validation:
        assert v["calibrated"]["smr_vs_truth"]["3d"]["rmse_m"] < 50e-6, v["run"]
    assert "tracker time shift against the encoders" in (tmp_path / "cal.toml").read_text()


def test_the_report_scores_against_evaluations_reference(campaign, cal_file):
    """Evaluated with the campaign calibration (compliance, calibrated FK orientation) while
    run.toml names none: the report's tracker errors are metrics.json's, to 1 um per axis
    (they were 0.23 mm apart when the report re-mapped the tracker with run.toml's model)."""
    from fusionctl.stages.report import load_run

    _, runs = campaign
    run = runs["iso_f150_r01"]
    run_estimator(run, "fk", label="fk-cal", calibration=cal_file)
    doc = evaluate_run(run, registration=cal_file, estimators=["rpd", "fk-cal"], force=True)
    data = load_run(run)
    for name in ("rpd", "fk-cal"):
        e = data.errors["tracker"][name].e
        for k, axis in enumerate("xyz"):
            assert np.mean(e[:, k]) == pytest.approx(doc["estimators"][name]["axes"][axis]["mean_m"], abs=1e-6)


def test_a_second_registration_fitted_with_the_nominal_model_does_not_depend_on_the_calibration(campaign, cal_file):
    """Issue 15 item 4: the tracker column gets a registration independent of the calibrated
    model (nominal FK at the calibration run's dwells), scored beside the campaign's own."""
    _, runs = campaign
    run = runs["triangle_f150_r01"]
    run_estimator(run, "fk", label="fk-cal", calibration=cal_file)
    # the module's runs are evaluated by several tests, each with its own registration: force
    by_cal = evaluate_run(run, registration=cal_file, estimators=["rpd", "fk-cal"], force=True)
    by_rpd = evaluate_run(run, estimators=["rpd", "fk-cal"], force=True)
    for doc in (by_cal, by_rpd):
        nom = doc["nominal_registration"]
        assert nom["source"] == "fk" and nom["mode"] == "calibration-run"
        assert nom["fitted_on"] == ["calibration_f100_r01"] and doc["optimistic"] is False
        for e in doc["estimators"].values():
            assert set(e["axes_nominal_registration"]) == {"x", "y", "z", "3d"}
    # the campaign's registration follows the calibration given; the nominal one does not
    assert by_cal["registration"]["rms_m"] != by_rpd["registration"]["rms_m"]
    assert by_cal["nominal_registration"] == by_rpd["nominal_registration"]
    assert by_cal["estimators"]["rpd"]["axes_nominal_registration"] == by_rpd["estimators"]["rpd"]["axes_nominal_registration"]
    # and its scores differ from the calibrated registration's (a frame of its own)
    assert (by_cal["estimators"]["fk-cal"]["axes_nominal_registration"]["3d"]["mean_m"]
            != by_cal["estimators"]["fk-cal"]["axes"]["3d"]["mean_m"])
    # the calibration run itself gets none (it is what the registration is fitted on)
    assert evaluate_run(runs["calibration_f100_r01"], estimators=["rpd"], force=True)["nominal_registration"] is None
