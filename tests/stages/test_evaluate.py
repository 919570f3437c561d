"""The evaluate stage and command on hand-made ingested runs (tests/support/evaluation_synth.py)."""

import json
import shutil

import numpy as np
import polars as pl
import pytest
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from fusionctl.cli import cli
from fusionctl.core import metrics
from fusionctl.core.robot import Calibration
from fusionctl.errors import EvaluationError
from fusionctl.io.parquet import read_table, write_table
from fusionctl.robots import calibration_to_toml
from fusionctl.rundir import RunDir
from fusionctl.stages.evaluate import campaign_summary, evaluate_run
from fusionctl.stages.registration import fit_registration_runs
from tests.support.evaluation_synth import CENTRE, make_run
from tests.support.slow import slow_setup


@pytest.fixture(scope="module")
@slow_setup
def campaign(tmp_path_factory):
    root = tmp_path_factory.mktemp("campaign")
    made = {"cal": make_run(root / "cal", path="calibration", seed=1)}
    for r in (1, 2, 3):
        made[f"tri{r}"] = make_run(root / f"tri{r}", repetition=r, seed=10 + r, dropout_fraction=0.05)
    return root, made


def fresh(campaign, tmp_path, names=("cal", "tri1", "tri2", "tri3"), *, campaign_root=True):
    """Copies of the runs in ``tmp_path``: a campaign root (campaign.json) unless ``campaign_root=False``."""
    root, made = campaign
    for n in names:
        shutil.copytree(root / n, tmp_path / n)
    if campaign_root:
        (tmp_path / "campaign.json").write_text("{}\n")
    return tmp_path, made


def test_default_mode_uses_the_calibration_run_and_writes_the_contract(campaign, tmp_path):
    root, made = fresh(campaign, tmp_path)
    doc = evaluate_run(root / "tri1")
    ev = root / "tri1" / "evaluation"
    reg = json.loads((ev / "registration.json").read_text())
    assert reg["maps"] == "T_tracker_base" and reg["mode"] == "calibration-run"
    assert reg["fitted_on"] == ["cal"] and reg["optimistic"] is False and reg["source"] == "rpd"
    assert np.asarray(reg["T_tracker_base"]).shape == (4, 4) and len(reg["smr_tool_m"]) == 3
    assert np.asarray(reg["covariance"]).shape == (9, 9)
    assert json.loads((ev / "metrics.json").read_text()) == doc
    assert doc["reference"] == "tracker" and doc["registration"]["mode"] == "calibration-run"
    # association: every dropout counted, every other tracker row used
    tracker, _ = read_table(root / "tri1" / "aligned" / "tracker.parquet")
    assert doc["association"]["n_tracker"] == tracker.height
    assert doc["association"]["n_dropouts"] == tracker["x"].null_count() > 0
    assert doc["association"]["n_used"] == tracker.height - tracker["x"].null_count()
    for name in ("rpd", "near"):
        e = doc["estimators"][name]
        assert set(e["axes"]) == {"x", "y", "z", "3d"} and set(e["truth"]) == {"x", "y", "z", "3d"}
        assert set(e["axes"]["x"]) >= {"rmse_m", "maxae_m", "std_m", "mean_m"}
        assert e["iso9283"]["AT_m"] is not None and len(e["iso9283"]["corners"]) == 3
    # the calibration run's fit is stored there for the other runs to reuse
    assert (root / "cal" / "evaluation" / "registration-fit-rpd.json").is_file()
    evaluate_run(root / "tri2")
    assert json.loads((root / "tri2" / "evaluation" / "registration.json").read_text())["T_tracker_base"] == \
        reg["T_tracker_base"]


def test_scores_against_truth_and_tracker_match_hand_computation(campaign, tmp_path):
    root, made = fresh(campaign, tmp_path, ("cal", "tri1"))
    # registration against the truth: the tracker reference is then the true TCP (+ noise)
    doc = evaluate_run(root / "tri1", source="truth")
    near = doc["estimators"]["near"]
    # near = truth + 5 um noise per axis; tracker noise 9.3 um per axis
    assert near["truth"]["3d"]["rmse_m"] == pytest.approx(5e-6 * np.sqrt(3), rel=0.1)
    assert near["axes"]["3d"]["rmse_m"] == pytest.approx(np.sqrt(3 * (5e-6**2 + (28e-6 / 3) ** 2)), rel=0.15)
    # by hand: the rpd estimate against the truth at the truth's own times (same grid: no interpolation)
    truth, _ = read_table(RunDir(root / "tri1").truth)
    rpd, _ = read_table(root / "tri1" / "estimates" / "rpd.parquet")
    e = rpd.select("x", "y", "z").to_numpy() - truth.select("tcp_x", "tcp_y", "tcp_z").to_numpy()
    got = doc["estimators"]["rpd"]["truth"]
    assert got["x"]["rmse_m"] == pytest.approx(np.sqrt(np.mean(e[:, 0] ** 2)), rel=1e-9)
    assert got["y"]["std_m"] == pytest.approx(np.std(e[:, 1], ddof=1), rel=1e-9)
    assert got["3d"]["maxae_m"] == pytest.approx(np.linalg.norm(e, axis=1).max(), rel=1e-9)
    assert doc["registration"]["rms_m"] < 3e-6          # averaged standstills: noise / sqrt(n)
    assert doc["registration"]["notes"] == []


def test_metrics_equal_evo_ape_on_the_stage_outputs(campaign, tmp_path):
    from evo.core import metrics as evo_metrics
    from evo.core.trajectory import PoseTrajectory3D

    root, _ = fresh(campaign, tmp_path, ("cal", "tri1"))
    doc = evaluate_run(root / "tri1")
    ref, _ = read_table(root / "tri1" / "evaluation" / "reference.parquet")
    ref = ref.drop_nulls()
    est, _ = read_table(root / "tri1" / "estimates" / "rpd.parquet")
    t = ref["t_ns"].to_numpy()
    e_xyz, valid = metrics.interpolate(est["t_ns"].to_numpy(), est.select("x", "y", "z").to_numpy(), t)
    r_xyz = ref.select("x", "y", "z").to_numpy()[valid]
    quat = np.tile([1.0, 0, 0, 0], (int(valid.sum()), 1))
    a = PoseTrajectory3D(positions_xyz=r_xyz, orientations_quat_wxyz=quat, timestamps=t[valid] * 1e-9)
    b = PoseTrajectory3D(positions_xyz=e_xyz[valid], orientations_quat_wxyz=quat, timestamps=t[valid] * 1e-9)
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((a, b))
    stats = ape.get_all_statistics()
    got = doc["estimators"]["rpd"]["axes"]["3d"]
    assert got["rmse_m"] == pytest.approx(stats["rmse"], rel=1e-6)
    assert got["maxae_m"] == pytest.approx(stats["max"], rel=1e-6)
    assert got["n"] == int(valid.sum())


def test_self_and_leave_one_out_modes_say_what_was_fitted(campaign, tmp_path):
    root, _ = fresh(campaign, tmp_path, ("tri1", "tri2", "tri3"))
    doc = evaluate_run(root / "tri1")                       # no calibration run: the other repetitions
    assert doc["registration"]["mode"] == "leave-one-out"
    assert sorted(doc["registration"]["fitted_on"]) == ["tri2", "tri3"]
    assert doc["optimistic"] is False
    # translation-only paths: the lever arm cannot be fitted and is said to be held
    assert doc["registration"]["fixed"] == ["smr_tool_m"]
    with pytest.raises(EvaluationError, match="evaluated with another registration.*--force"):
        evaluate_run(root / "tri1", mode="self")              # not silently replaced
    own = evaluate_run(root / "tri1", mode="self", force=True)
    assert own["registration"]["fitted_on"] == ["tri1"] and own["optimistic"] is True
    assert json.loads((root / "tri1" / "evaluation" / "registration.json").read_text())["optimistic"] is True
    # a registration fitted on data including the scored run is flagged too
    fit = fit_registration_runs([root / "tri1", root / "tri2"], mode="calibration-run")
    assert evaluate_run(root / "tri1", registration=fit, force=True)["optimistic"] is True


def test_campaign_summary_averages_repetitions(campaign, tmp_path):
    root, _ = fresh(campaign, tmp_path)
    docs = [evaluate_run(root / f"tri{r}") for r in (1, 2, 3)]
    s = campaign_summary([root / f"tri{r}" for r in (1, 2, 3)])
    g = s["groups"][0]
    assert (g["path"], g["feed_mm_s"], g["n_repetitions"]) == ("triangle", 50.0, 3)
    rmse = [d["estimators"]["near"]["axes"]["x"]["rmse_m"] for d in docs]
    assert g["tracker"]["near"]["axes"]["x"]["rmse_m"]["mean"] == pytest.approx(np.mean(rmse))
    assert g["tracker"]["near"]["axes"]["x"]["rmse_m"]["std"] == pytest.approx(np.std(rmse, ddof=1))
    rpd = np.mean([d["estimators"]["rpd"]["axes"]["3d"]["rmse_m"] for d in docs])
    assert g["tracker"]["near"]["improvement_over_rpd_percent"]["3d"]["rmse_m"] == \
        pytest.approx(100 * (rpd - np.mean([d["estimators"]["near"]["axes"]["3d"]["rmse_m"] for d in docs])) / rpd)
    iso = g["iso9283"]["near"]
    assert iso["n_repetitions"] == 3 and iso["RT_m"] is not None and iso["RV_percent"] is not None


def test_cli_evaluate_and_its_errors(campaign, tmp_path):
    root, _ = fresh(campaign, tmp_path, ("cal", "tri1", "tri2"))
    runner = CliRunner()
    res = runner.invoke(cli, ["evaluate", str(root / "tri1"), "--summary", str(tmp_path / "s.json")])
    assert res.exit_code == 0, res.output
    assert "registration calibration-run on cal" in res.output and "rpd" in res.output
    assert json.loads((tmp_path / "s.json").read_text())["groups"][0]["n_repetitions"] == 1
    # a bad option value is a command-line error
    assert runner.invoke(cli, ["evaluate", str(root / "tri1"), "--mode", "sometimes"]).exit_code == 2

    # no overlap between the tracker and an estimate: exit 1, nothing written
    est = root / "tri2" / "estimates" / "late.parquet"
    df, _ = read_table(root / "tri2" / "estimates" / "rpd.parquet")
    write_table(df.with_columns(pl.col("t_ns") + 3_600_000_000_000), est)
    res = runner.invoke(cli, ["evaluate", str(root / "tri2")])
    assert res.exit_code == 1 and "no overlap between the tracker" in res.output and "late" in res.output
    assert not (root / "tri2" / "evaluation" / "metrics.json").exists()
    est.unlink()

    # a tracker with too few points
    trk = root / "tri2" / "aligned" / "tracker.parquet"
    df, _ = read_table(trk)
    write_table(df.with_columns(pl.when(pl.int_range(pl.len()) < 5).then(pl.col(c)).otherwise(None).alias(c)
                                for c in ("x", "y", "z")), trk)
    res = runner.invoke(cli, ["evaluate", str(root / "tri2")])
    assert res.exit_code == 1 and "too few points" in res.output
    assert not (root / "tri2" / "evaluation").exists()


def test_degenerate_fit_and_foreign_calibration_fail_cleanly(campaign, tmp_path):
    root, _ = fresh(campaign, tmp_path, ("tri1", "tri2"))
    runner = CliRunner()
    # a calibration for another robot
    cal = tmp_path / "ur10.toml"
    cal.write_text(calibration_to_toml(Calibration(robot="ur10")))
    res = runner.invoke(cli, ["evaluate", str(root / "tri1"), "--source", "fk", "--calibration", str(cal)])
    # a config problem (stages.inputs.resolve_robot's policy): exit 2, as in `fusionctl run`
    assert res.exit_code == 2 and "calibration is for robot 'ur10'" in res.output and "ur10.toml" in res.output
    assert not (root / "tri1" / "evaluation").exists()
    # a run that moves along one line only: the rotation about it is unobservable
    line = make_run(tmp_path / "line", seed=5, waypoints=CENTRE + np.array([[0, 0, 0], [0.08, 0, 0], [0, 0, 0]]))
    res = runner.invoke(cli, ["evaluate", str(line.root), "--mode", "self"])
    assert res.exit_code == 1 and "degenerate registration" in res.output and "lie on a line" in res.output
    assert not (line.root / "evaluation").exists()


def test_registration_from_a_calibration_file_uses_its_model(campaign, tmp_path):
    root, made = fresh(campaign, tmp_path, ("tri1",))
    from tests.support.evaluation_synth import TRUE_CAL

    m = made["tri1"]
    cal = Calibration(robot="ur5e", delta_theta=TRUE_CAL.delta_theta, delta_a=TRUE_CAL.delta_a,
                      delta_d=TRUE_CAL.delta_d, delta_alpha=TRUE_CAL.delta_alpha,
                      T_tracker_base=tuple(map(tuple, m.T_tracker_base)), smr_tool=tuple(m.smr_tool))
    f = tmp_path / "true.toml"
    f.write_text(calibration_to_toml(cal))
    doc = evaluate_run(root / "tri1", registration=f)
    assert doc["registration"]["source"] == "fk" and doc["registration"]["fitted_on"] == ["true.toml"]
    # with the true model and registration, the tracker reference is the true TCP: near scores at noise
    assert doc["estimators"]["near"]["axes"]["3d"]["rmse_m"] < 25e-6
    reg = json.loads((root / "tri1" / "evaluation" / "registration.json").read_text())
    R = np.asarray(reg["T_tracker_base"])[:3, :3]
    assert np.linalg.norm(Rotation.from_matrix(R.T @ m.T_tracker_base[:3, :3]).as_rotvec()) < 1e-12


def test_a_tracker_point_export_is_averaged_per_point(campaign, tmp_path):
    """Real practice: the tracker exports named points (several shots per pose), not a stream."""
    root, made = fresh(campaign, tmp_path, ("cal",))
    trk = root / "cal" / "aligned" / "tracker.parquet"
    df, _ = read_table(trk)
    from fusionctl.runinputs import load_inputs
    from fusionctl.stages.registration import robot_standstills

    segs = robot_standstills(load_inputs(root / "cal"))
    t = df["t_ns"].to_numpy() * 1e-9
    rows, ids = [], []
    for k, s in enumerate(segs):
        inside = np.flatnonzero((t >= s.t_start_s) & (t <= s.t_end_s))
        take = inside[:: max(1, len(inside) // 4)][:4]          # four shots per point
        rows += list(take)
        ids += [f"P{k + 1:02d}"] * len(take)
    export = df[rows].with_columns(pl.Series("point_id", ids))
    write_table(export, trk)
    fit = fit_registration_runs([root / "cal"], source="truth")
    assert fit.static_points and fit.registration.n_points == len(segs)
    m = made["cal"]
    assert np.abs(fit.registration.T_tracker_base[:3, 3] - m.T_tracker_base[:3, 3]).max() < 2e-5
    assert np.abs(fit.registration.smr_tool - m.smr_tool).max() < 2e-5


def _set_run_toml(run, **changes):
    import tomllib

    import tomli_w

    doc = tomllib.loads((run / "run.toml").read_text())
    doc.update(changes)
    (run / "run.toml").write_text(tomli_w.dumps(doc))


def test_default_registration_outside_a_campaign_root_is_the_run_itself(campaign, tmp_path):
    """Folders that merely sit side by side lend no registration: without campaign.json the
    default is the run itself, flagged optimistic and said so."""
    root, _ = fresh(campaign, tmp_path, ("cal", "tri1", "tri2"), campaign_root=False)
    doc = evaluate_run(root / "tri1")
    reg = doc["registration"]
    assert reg["mode"] == "self" and reg["fitted_on"] == ["tri1"] and doc["optimistic"] is True
    assert reg["provenance"] == {"kind": "self", "path": "."}
    assert any("not inside a campaign root" in n for n in reg["notes"])


def test_siblings_lend_a_registration_only_with_the_same_robot_tool_and_calibration(campaign, tmp_path):
    """A calibration run with another tool is not used, a sibling that is not ingested does not
    fail the run, and the registration says what it was fitted on and what was left out."""
    root, _ = fresh(campaign, tmp_path, ("cal", "tri1", "tri2"))
    _set_run_toml(root / "cal", tool="another-tool")
    (root / "tri9").mkdir()
    shutil.copy(root / "tri2" / "run.toml", root / "tri9" / "run.toml")      # never ingested
    doc = evaluate_run(root / "tri1")
    reg = doc["registration"]
    assert reg["mode"] == "leave-one-out" and reg["fitted_on"] == ["tri2"]
    assert reg["provenance"]["kind"] == "campaign-repetitions"
    assert reg["provenance"]["path"] == ["../tri2"] and reg["provenance"]["campaign_root"] == ".."
    left_out = " ".join(reg["notes"])
    assert "cal: another tool" in left_out and "tri9: not ingested" in left_out
    written = json.loads((root / "tri1" / "evaluation" / "registration.json").read_text())
    assert written["provenance"] == reg["provenance"]
    # the same robot and tool but another calibration: not a sibling either
    _set_run_toml(root / "cal", tool="sensing-unit")
    cal_file = tmp_path / "cal.toml"
    cal_file.write_text(calibration_to_toml(Calibration(robot="ur5e")))
    _set_run_toml(root / "tri2", calibration=str(cal_file))
    doc = evaluate_run(root / "tri2", force=True)
    assert doc["registration"]["mode"] == "self"
    assert "cal: another calibration" in " ".join(doc["registration"]["notes"])


def test_a_campaign_evaluation_is_not_replaced_by_a_differently_registered_one(campaign, tmp_path):
    root, made = fresh(campaign, tmp_path, ("cal", "tri1"))
    fit = fit_registration_runs([root / "cal"], source="truth")
    reg_file = root / "registration.json"
    reg_file.write_text(json.dumps(fit.to_dict()))
    first = evaluate_run(root / "tri1", registration=reg_file)      # as the campaign does
    assert first["registration"]["provenance"] == {"kind": "file", "path": "../registration.json"}
    metrics_file = root / "tri1" / "evaluation" / "metrics.json"
    before = metrics_file.read_bytes()
    res = CliRunner().invoke(cli, ["evaluate", str(root / "tri1")])            # default: the calibration run
    assert res.exit_code == 1
    assert "evaluated with another registration" in res.output and "--force" in res.output
    assert metrics_file.read_bytes() == before
    # the same registration again (a new estimator, say) is fine; --force replaces
    assert evaluate_run(root / "tri1", registration=reg_file)["registration"] == first["registration"]
    res = CliRunner().invoke(cli, ["evaluate", str(root / "tri1"), "--force"])
    assert res.exit_code == 0, res.output
    assert json.loads(metrics_file.read_text())["registration"]["provenance"]["kind"] == "campaign-calibration-run"


def test_the_error_is_estimate_minus_reference(campaign, tmp_path):
    """A known offset of an estimate from the truth comes out with its sign in mean_m, against the
    truth and against the tracker (registered on the truth: the tracker is then the true TCP + noise)."""
    root, _ = fresh(campaign, tmp_path, ("cal", "tri1"))
    truth, _ = read_table(RunDir(root / "tri1").truth)
    offset = np.array([50e-6, -30e-6, 20e-6])
    xyz = truth.select("tcp_x", "tcp_y", "tcp_z").to_numpy() + offset
    write_table(pl.DataFrame({"t_ns": truth["t_ns"], "x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2]}),
                root / "tri1" / "estimates" / "shifted.parquet")
    doc = evaluate_run(root / "tri1", source="truth", estimators=["shifted"])
    e = doc["estimators"]["shifted"]
    for k, axis in enumerate("xyz"):
        assert e["truth"][axis]["mean_m"] == pytest.approx(offset[k], abs=1e-9)
        assert e["axes"][axis]["mean_m"] == pytest.approx(offset[k], abs=3e-6)    # tracker noise / sqrt(n)


def test_a_changed_calibration_run_is_fitted_again_in_the_same_process(campaign, tmp_path):
    # A worker keeps the calibration run's fit between the runs it scores, only while the
    # calibration run's files are unchanged: a re-ingested tracker stream is fitted anew.
    root, _ = fresh(campaign, tmp_path)

    def registered(run):
        evaluate_run(root / run)
        return np.asarray(json.loads((root / run / "evaluation" / "registration.json").read_text())["T_tracker_base"])

    first = registered("tri1")
    assert np.array_equal(registered("tri2"), first)
    f = root / "cal" / "aligned" / "tracker.parquet"
    tracker, meta = read_table(f)
    write_table(tracker.with_columns(pl.col("x") + 1e-3), f, metadata=meta)
    moved = registered("tri3")
    assert not np.allclose(moved, first, atol=1e-4)
    refit = fit_registration_runs([root / "cal"], source="rpd", mode="calibration-run")
    np.testing.assert_allclose(moved, refit.registration.T_tracker_base, atol=1e-9)
