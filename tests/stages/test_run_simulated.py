"""End to end on one simulated run: simulate -> ingest -> run rpd, fk, complementary; scored
against the simulator's truth (truth.parquet tcp_x..z)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from click.testing import CliRunner

from fusionctl.cli import cli
from fusionctl.io.parquet import read_table
from fusionctl.robots import calibration_to_toml, load_tool
from fusionctl.sim.truth import true_robot
from fusionctl.rundir import RunDir

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "campaign"
    runner = CliRunner()
    res = runner.invoke(cli, ["simulate", "--path", "triangle", "--feed", "150", "--reps", "1", "--out", str(out)],
                        catch_exceptions=False)
    assert res.exit_code == 0, res.output
    run = next(p for p in out.iterdir() if p.is_dir() and (p / "run.toml").is_file())
    res = runner.invoke(cli, ["ingest", str(run)], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    truth, meta = read_table(RunDir(run).truth)
    # the simulator's robot: its DH deltas, and its joint stiffness as compliance
    true, _ = true_robot(meta["truth"], load_tool())
    (run / "true-rigid.toml").write_text(calibration_to_toml(replace(true, joint_compliance=None)))
    (run / "true.toml").write_text(calibration_to_toml(true))
    return run, truth


def _errors(run, label, truth) -> np.ndarray:
    df, _ = read_table(run / "estimates" / f"{label}.parquet", schema="estimate")
    t_true = truth["t_ns"].to_numpy()
    t = df["t_ns"].to_numpy()
    true = np.column_stack([np.interp(t, t_true, truth[c].to_numpy()) for c in ("tcp_x", "tcp_y", "tcp_z")])
    return df.select("x", "y", "z").to_numpy() - true


def _run(run, *args):
    res = CliRunner().invoke(cli, ["run", str(run), *map(str, args)], catch_exceptions=False)
    assert res.exit_code == 0, res.output


def test_rpd_fk_and_complementary_against_truth(sim_run):
    run, truth = sim_run
    _run(run, "-e", "rpd", "-e", "fk", "--label", "rpd", "--label", "fk-nominal")
    _run(run, "-e", "fk", "--label", "fk-true-rigid", "--calibration", run / "true-rigid.toml")
    _run(run, "-e", "fk", "-e", "fk", "-e", "complementary", "--label", "fk-true", "--label", "fk-true-dyn",
         "--label", "comp-true", "--set", "fk-true.deflection_model=static",
         "--set", "comp-true.deflection_model=dynamic", "--calibration", run / "true.toml")
    err = {lab: _errors(run, lab, truth) for lab in
           ("rpd", "fk-nominal", "fk-true-rigid", "fk-true", "fk-true-dyn", "comp-true")}
    rms3 = {k: float(np.sqrt((np.linalg.norm(e, axis=1) ** 2).mean())) for k, e in err.items()}
    std = {k: e.std(axis=0, ddof=1) for k, e in err.items()}

    # RPD: the controller's well-calibrated model. Its scatter about its mean error is tens
    # of µm per axis (the paper's 53-66 µm Std); the mean is the sag under gravity the
    # controller does not model, well below a millimetre in 3-D.
    assert (std["rpd"] < 100e-6).all() and (std["rpd"] > 5e-6).all()
    assert rms3["rpd"] < 1.5e-3
    # FK with the nominal DH table: about a millimetre off (DESIGN.md: 1-2 mm on real arms)
    assert 0.3e-3 < rms3["fk-nominal"] < 3e-3
    # the true DH deltas alone leave the gravity sag; with the true compliance FK is far better
    assert rms3["fk-true-rigid"] < rms3["fk-nominal"]
    assert rms3["fk-true"] < 0.3 * rms3["fk-nominal"]
    # what remains is the deflection under the corners' inertial load and encoder noise: tens of um
    assert rms3["fk-true"] < 60e-6
    assert rms3["fk-true-dyn"] < 0.8 * rms3["fk-true"]
    # the inertial load lowers the scatter; the filter then removes most encoder noise
    assert (std["fk-true-dyn"] < std["fk-true"]).all()
    assert (std["comp-true"] < 0.8 * std["fk-true-dyn"]).all()
    assert rms3["comp-true"] < 1.05 * rms3["fk-true-dyn"]
