"""Held-out physics is reported, not hidden (issue 15, item 7): the same campaign simulated
with ``realism = "matched"`` and ``"held-out"``, calibrated by ``fusionctl calibrate`` on its
own calibration run (never the truth), estimated and evaluated. The held-out world is worse
for every calibrated estimator, against the truth and against the tracker alike, and the
evaluation says which world it scored."""

from __future__ import annotations

import json
import tomllib

import pytest
from tests.support.slow import slow_setup
from click.testing import CliRunner

from fusionctl.cli import cli
from fusionctl.io.parquet import read_metadata
from fusionctl.rundir import RunDir
from fusionctl.sim import simulate_campaign, single_path_spec

ESTIMATORS = ("fk", "complementary")


def _campaign(root, realism: str) -> dict:
    runs = {}
    for path, feed in (("calibration", 100.0), ("triangle", 150.0)):
        spec = single_path_spec(path, feed, seed=11, overrides={"realism": realism})
        runs[path] = simulate_campaign(spec, root / realism / path)[0]
    cli_ = CliRunner()
    for run in runs.values():
        assert cli_.invoke(cli, ["ingest", str(run)]).exit_code == 0
    cal = root / realism / "cal.toml"
    res = cli_.invoke(cli, ["calibrate", str(runs["calibration"]), "--motion", "--out", str(cal)])
    assert res.exit_code == 0, res.output
    args = ["run", str(runs["triangle"]), "--calibration", str(cal)]
    for e in ESTIMATORS:
        args += ["-e", e]
    res = cli_.invoke(cli, args)
    assert res.exit_code == 0, res.output
    elastic = cli_.invoke(cli, ["run", str(runs["triangle"]), "--calibration", str(cal), "-e", "ekf-elastic"])
    res = cli_.invoke(cli, ["evaluate", str(runs["triangle"]), "--registration-from", str(cal),
                            "--calibration", str(cal)])
    assert res.exit_code == 0, res.output
    return {"runs": runs, "metrics": json.loads((runs["triangle"] / "evaluation" / "metrics.json").read_text()),
            "compliance": tomllib.loads(cal.read_text())["compliance"]["rad_per_nm"], "elastic": elastic,
            "calibration_file": cal.read_text()}


@pytest.fixture(scope="module")
@slow_setup
def worlds(tmp_path_factory):
    root = tmp_path_factory.mktemp("worlds")
    return {r: _campaign(root, r) for r in ("matched", "held-out")}


@pytest.mark.slow
def test_held_out_physics_degrades_every_calibrated_estimator_and_the_evaluation_shows_it(worlds):
    m, h = worlds["matched"]["metrics"], worlds["held-out"]["metrics"]
    for e in ESTIMATORS:
        for part in ("truth", "axes"):          # against the truth and against the tracker
            matched = m["estimators"][e][part]["3d"]["rmse_m"]
            held = h["estimators"][e][part]["3d"]["rmse_m"]
            assert held > 1.5 * matched, (e, part, matched, held)
    # the scored world is recorded beside the truth, and the evaluation read it from there
    for realism, w in worlds.items():
        run = w["runs"]["triangle"]
        sim = tomllib.loads(RunDir(run).simulation_toml.read_text())["simulation"]
        assert sim["realism"] == realism
        meta = read_metadata(RunDir(run).truth)["truth"]
        assert ("held_out" in meta) == (realism == "held-out")
        assert w["metrics"]["truth_realism"] == realism


@pytest.mark.slow
def test_a_compliance_fitted_negative_is_held_at_zero_and_said_and_ekf_elastic_uses_the_file(worlds):
    """Held-out physics: the linear compliance the calibration would fit is negative on some
    joint (a secant of the real curve, plus what it absorbs of the unmodelled sources). That is
    no spring: calibrate holds it at zero (the joint rigid) and says so in the file, and
    ekf-elastic runs on what calibrate wrote (calibrate never writes a file run would reject)."""
    for realism, w in worlds.items():
        assert min(w["compliance"]) >= 0, realism
        assert w["elastic"].exit_code == 0, (realism, w["elastic"].output)
        assert (w["runs"]["triangle"] / "estimates" / "ekf-elastic.parquet").is_file()
    h = worlds["held-out"]
    assert "fitted negative" in h["calibration_file"]
