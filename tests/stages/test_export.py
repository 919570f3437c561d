"""`fusionctl export`: TUM/KITTI/CSV/Parquet with orientation, and evo scoring it as metrics.json does."""

from __future__ import annotations

import json
import shlex
import shutil
import subprocess

import numpy as np
import pytest
from tests.support.processes import child_env
from tests.support.slow import slow_setup
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from tests.support.evaluation_synth import make_run
from fusionctl.cli import cli
from fusionctl.rundir import RunDir
from fusionctl.io.parquet import read_table
from fusionctl.stages.evaluate import evaluate_run
from fusionctl.stages.estimate import run_estimator


@pytest.fixture(scope="module")
@slow_setup
def scored(tmp_path_factory):
    """Run tri1 of a small hand-made campaign: rpd and fk run, evaluated against the calibration run."""
    root = tmp_path_factory.mktemp("export")
    make_run(root / "cal", path="calibration", seed=1)
    make_run(root / "tri1", repetition=1, seed=11, dropout_fraction=0.05)
    for name in ("rpd", "fk"):
        run_estimator(root / "tri1", name)
    doc = evaluate_run(root / "tri1")
    return root / "tri1", doc


def _export(run, tmp_path, *args):
    res = CliRunner().invoke(cli, ["export", str(run), "-o", str(tmp_path), "--json", *args])
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout)


def _evo_rmse(ref_file, est_file, t_max_diff=1e-6):
    from evo.core import metrics as evo_metrics
    from evo.core import sync
    from evo.tools import file_interface

    ref = file_interface.read_tum_trajectory_file(str(ref_file))
    est = file_interface.read_tum_trajectory_file(str(est_file))
    ref, est = sync.associate_trajectories(ref, est, max_diff=t_max_diff)
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    return ape.get_statistic(evo_metrics.StatisticsType.rmse), ref.num_poses


@pytest.mark.parametrize("name", ["rpd", "fk"])
def test_evo_scores_the_export_at_reference_times_as_metrics_json(scored, tmp_path, name):
    run, doc = scored
    out = _export(run, tmp_path, "-e", name, "--at-reference-times")
    rmse, n = _evo_rmse(out["reference"][0], out["estimate"][0])
    want = doc["estimators"][name]["axes"]["3d"]
    assert n == want["n"]
    assert abs(rmse - want["rmse_m"]) < 1e-6
    assert out["evo_command"].startswith("evo_ape tum ")


def test_the_printed_evo_command_reproduces_the_figure(scored, tmp_path):
    run, doc = scored
    out = _export(run, tmp_path, "-e", "rpd", "--at-reference-times")
    res = subprocess.run(shlex.split(out["evo_command"]), capture_output=True, text=True, env=child_env(),
                         cwd=tmp_path, timeout=120)
    assert res.returncode == 0, res.stderr
    rmse = next(float(line.split()[1]) for line in res.stdout.splitlines() if line.strip().startswith("rmse"))
    assert abs(rmse - doc["estimators"]["rpd"]["axes"]["3d"]["rmse_m"]) < 1e-6


def test_tum_export_has_orientation_and_seconds_on_the_reference_clock(scored, tmp_path):
    run, _ = scored
    out = _export(run, tmp_path, "-e", "rpd")
    rows = np.loadtxt(out["estimate"][0])
    est, _ = read_table(run / "estimates" / "rpd.parquet")
    robot, _ = read_table(run / "aligned" / "robot.parquet")
    np.testing.assert_allclose(rows[:, 0], est["t_ns"].to_numpy() / 1e9, rtol=0, atol=1e-9)
    np.testing.assert_allclose(rows[:, 1:4], robot.select(*(f"actual_TCP_pose_{i}" for i in range(3))).to_numpy(),
                               atol=1e-9)
    rotvec = robot.select(*(f"actual_TCP_pose_{i}" for i in range(3, 6))).to_numpy()
    got = Rotation.from_quat(rows[:, 4:8])                       # TUM: qx qy qz qw
    assert (got.inv() * Rotation.from_rotvec(rotvec)).magnitude().max() < 1e-9


def test_kitti_csv_and_parquet_carry_the_same_poses(scored, tmp_path):
    run, _ = scored
    tum = np.loadtxt(_export(run, tmp_path / "tum", "-e", "fk")["estimate"][0])
    kitti_files = _export(run, tmp_path / "kitti", "-e", "fk", "--format", "kitti")["estimate"]
    kitti = np.loadtxt(kitti_files[0]).reshape(-1, 3, 4)
    np.testing.assert_allclose(np.loadtxt(kitti_files[1]), tum[:, 0], atol=1e-9)
    np.testing.assert_allclose(kitti[:, :, 3], tum[:, 1:4], atol=1e-9)
    assert (Rotation.from_matrix(kitti[:, :, :3]).inv() * Rotation.from_quat(tum[:, 4:8])).magnitude().max() < 1e-9
    csv = np.loadtxt(_export(run, tmp_path / "csv", "-e", "fk", "--format", "csv")["estimate"][0],
                     delimiter=",", skiprows=1)
    np.testing.assert_allclose(csv[:, [0, 1, 2, 3, 5, 6, 7, 4]], tum, atol=1e-9)
    pq, _ = read_table(_export(run, tmp_path / "pq", "-e", "fk", "--format", "parquet")["estimate"][0])
    np.testing.assert_allclose(pq.select("t_s", "x", "y", "z", "qx", "qy", "qz", "qw").to_numpy(), tum, atol=1e-9)


def test_reference_exports_are_the_tracker_in_base_and_the_truth(scored, tmp_path):
    run, _ = scored
    out = _export(run, tmp_path, "--reference", "tracker", "-e", "rpd")
    ref, _ = read_table(run / "evaluation" / "reference.parquet")
    ref = ref.drop_nulls()
    rows = np.loadtxt(out["reference"][0])
    np.testing.assert_allclose(rows[:, 1:4], ref.select("x", "y", "z").to_numpy(), atol=1e-9)
    truth = _export(run, tmp_path, "--reference", "truth", "-e", "rpd")["reference"][0]
    assert truth.endswith("reference-truth.tum")
    t, _ = read_table(RunDir(run).truth)
    np.testing.assert_allclose(np.loadtxt(truth)[:, 1:4], t.select("tcp_x", "tcp_y", "tcp_z").to_numpy(), atol=1e-9)


def test_export_errors_name_what_is_missing(scored, tmp_path):
    run, _ = scored
    res = CliRunner().invoke(cli, ["export", str(run), "-e", "ekff", "-o", str(tmp_path)])
    assert res.exit_code == 2 and "unknown estimate 'ekff'" in res.output
    bare = tmp_path / "bare"
    shutil.copytree(run, bare, ignore=shutil.ignore_patterns("evaluation"))
    res = CliRunner().invoke(cli, ["export", str(bare), "-e", "rpd", "--at-reference-times", "-o", str(tmp_path)])
    assert res.exit_code == 1 and "fusionctl evaluate" in res.output
    assert not (tmp_path / "rpd.tum").exists()
