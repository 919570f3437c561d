"""`fusionctl demo`: the embedded campaign end to end with the real stages, then a no-change rerun."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from click.testing import CliRunner

from fusionctl.cli import cli
from fusionctl.campaign.pipeline import load_pipeline
from fusionctl.rundir import RunDir

pytestmark = pytest.mark.slow          # the real stages end to end


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> tuple[Path, object]:
    out = tmp_path_factory.mktemp("demo") / "fusionctl-demo"
    res = CliRunner().invoke(cli, ["demo", "--out", str(out), "--jobs", "2"])
    return out, res


def test_demo_runs_every_builtin_estimator_and_prints_the_report(demo):
    out, res = demo
    assert res.exit_code == 0, res.output
    last = res.stdout.strip().splitlines()[-1]
    assert last.startswith("report: ")
    report = Path(last.removeprefix("report: "))
    assert report == out.resolve() / "report" / "index.html" and report.is_file()
    summary = json.loads((out / "campaign-summary.json").read_text())
    # piped: one progress line per finished stage (status, stage, run, seconds), no redrawn bar
    stage_lines = [ln for ln in res.stderr.splitlines() if ln.endswith(" s") and ln.split()[0] == "computed"]
    assert "\r" not in res.stderr and len(stage_lines) == summary["computed_stages"]
    assert summary["ok"] and summary["failed"] == []
    labels = [e.label for e in load_pipeline("demo").estimators]
    scored = [name for name, r in summary["runs"].items() if not r["reference"]]
    assert sorted(scored) == ["iso_f150_r01", "triangle_f150_r01"]
    assert summary["runs"]["calibration_f100_r01"]["reference"]
    for name in scored:
        run = out / name
        assert (run / "report" / "index.html").is_file()
        metrics = json.loads((run / "evaluation" / "metrics.json").read_text())
        assert sorted(metrics["estimators"]) == sorted(labels)
        assert metrics["truth_realism"] == "held-out"
        assert metrics["registration"]["mode"] == "calibration-run"
        assert "calibration_f100_r01" in metrics["registration"]["fitted_on"]
        for label in labels:
            assert (run / "estimates" / f"{label}.parquet").is_file()


def test_demo_prints_the_headline_table_of_metrics_json(demo):
    out, res = demo
    rows = {}
    group = None
    for line in res.stdout.splitlines()[1:-1]:
        parts = line.split()
        if "mm/s" in parts:                     # "triangle 150 mm/s rpd 829.73 52.10"
            group = " ".join(parts[:3])
            parts = parts[3:]
        rows[(group, parts[0])] = (float(parts[1]), float(parts[2]))
    for run, group in (("triangle_f150_r01", "triangle 150 mm/s"), ("iso_f150_r01", "iso 150 mm/s")):
        metrics = json.loads((out / run / "evaluation" / "metrics.json").read_text())
        for name, e in metrics["estimators"].items():
            tracker, truth = rows[(group, name)]
            assert tracker == pytest.approx(e["axes"]["3d"]["rmse_m"] * 1e6, abs=0.006)
            assert truth == pytest.approx(e["truth"]["3d"]["rmse_m"] * 1e6, abs=0.006)


def test_rpd_error_matches_an_independent_computation_against_truth(demo):
    out, res = demo
    run = out / "triangle_f150_r01"
    est = pl.read_parquet(run / "estimates" / "rpd.parquet")
    truth = pl.read_parquet(RunDir(run).truth)
    t = truth["t_ns"].to_numpy().astype(float)
    te = est["t_ns"].to_numpy().astype(float)
    inside = (te >= t[0]) & (te <= t[-1])
    err = {a: est[a].to_numpy()[inside] - np.interp(te[inside], t, truth[f"tcp_{a}"].to_numpy()) for a in "xyz"}
    metrics = json.loads((run / "evaluation" / "metrics.json").read_text())
    reported = metrics["estimators"]["rpd"]["truth"]
    for a in "xy":
        rmse, std = float(np.sqrt(np.mean(err[a] ** 2))), float(np.std(err[a], ddof=1))
        assert reported[a]["rmse_m"] == pytest.approx(rmse, rel=0.05)
        assert reported[a]["std_m"] == pytest.approx(std, rel=0.25)
        # The controller's TCP scatters by tens of micrometres about the truth (the paper: 53-66 um).
        assert 2e-6 < std < 2e-4


def test_second_demo_with_nothing_changed_recomputes_nothing(demo):
    out, first = demo
    res = CliRunner().invoke(cli, ["demo", "--out", str(out), "--json"])
    doc = json.loads(res.stdout)
    assert doc["skipped_stages"] > 10 and doc["failed"] == []
    assert doc["computed_stages"] == 0 and res.exit_code == 0


def test_demo_refuses_a_folder_that_is_not_a_demo(tmp_path):
    folder = tmp_path / "data"
    folder.mkdir()
    (folder / "notes.txt").write_text("mine")
    res = CliRunner().invoke(cli, ["demo", "--out", str(folder)])
    assert res.exit_code == 2
    assert "is not a fusionctl demo folder" in res.stderr
    assert sorted(p.name for p in folder.iterdir()) == ["notes.txt"]
