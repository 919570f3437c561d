"""Every file of tests/bad_inputs/ fails with one clear message, exit 1, and no output left."""

from __future__ import annotations

import shutil
import tomllib
from pathlib import Path

from tests.support import TESTS

import pytest
from click.testing import CliRunner

from fusionctl.cli import cli

HERE = TESTS
BAD = HERE / "bad_inputs"
ROBOT_OK = HERE / "fixtures" / "real" / "rtde" / "ur10_ursim_125hz_official_client.csv"
CASES = tomllib.loads((BAD / "cases.toml").read_text())["case"]
DEFAULT_FORMAT = {"robot": "rtde", "imu": "xsens", "optical": "optical-daq", "tracker": "tracker-csv"}


def _run_dir(tmp_path: Path, case: dict) -> Path:
    run = tmp_path / "run"
    (run / "raw").mkdir(parents=True)
    doc = 'path = "bad-input"\nrobot = "ur10"\n'
    if "files" in case:                  # no [devices]: the stage must find the files itself
        for f in case["files"]:
            shutil.copy(BAD / f, run / "raw" / f)
    else:
        shutil.copy(BAD / case["file"], run / "raw" / case["file"])
        if case["device"] != "robot":
            shutil.copy(ROBOT_OK, run / "raw" / "rtde.csv")
            doc += '[devices.robot]\nfile = "raw/rtde.csv"\nformat = "rtde"\n'
        fmt = case.get("format", DEFAULT_FORMAT[case["device"]])
        doc += f'[devices.{case["device"]}]\nfile = "raw/{case["file"]}"\nformat = "{fmt}"\n'
    (run / "run.toml").write_text(doc)
    return run


def _listing(run: Path) -> list[str]:
    return sorted(str(p.relative_to(run)) for p in run.rglob("*"))


@pytest.mark.parametrize("case", CASES, ids=[c.get("file") or "+".join(c["files"]) for c in CASES])
def test_bad_input_fails_cleanly(tmp_path, case):
    run = _run_dir(tmp_path, case)
    before = _listing(run)
    res = CliRunner().invoke(cli, ["ingest", str(run)])
    assert res.exit_code == 1, res.output
    err = res.stderr
    assert err.count("error:") == 1 and len(err.strip().splitlines()) == 1, err
    bad_file = case.get("file") or case["files"][-1]
    assert f"raw/{bad_file}" in err
    if "line" in case:
        assert f"line {case['line']}," in err or f"line {case['line']}:" in err, err
    if "column" in case:
        assert f"column '{case['column']}'" in err, err
    assert case["message"] in err, err
    assert "Traceback" not in err
    assert _listing(run) == before          # nothing written, no temporaries left


def test_failure_keeps_previous_outputs(tmp_path):
    """A run that ingested once and then gets a broken raw file keeps its old outputs, byte for byte."""
    run = _run_dir(tmp_path, {"file": "rtde_a.csv", "device": "robot"})
    assert CliRunner().invoke(cli, ["ingest", str(run)]).exit_code == 0
    old = {p: p.read_bytes() for p in run.rglob("*") if p.is_file() and "raw" not in p.parts}
    assert (run / "streams" / "robot.parquet") in old and (run / "timing.json") in old
    shutil.copy(BAD / "rtde_non_numeric.csv", run / "raw" / "rtde_a.csv")
    res = CliRunner().invoke(cli, ["ingest", str(run)])
    assert res.exit_code == 1
    assert "line 5, column 'actual_q_2'" in res.stderr
    new = {p: p.read_bytes() for p in run.rglob("*") if p.is_file() and "raw" not in p.parts}
    assert new == old
