"""Ingest's checks of run.toml, the command line and the readers' input (issue 14, section 2)
that the bad-input corpora do not cover: each was a silent wrong answer or a traceback."""

from __future__ import annotations

import shutil
from pathlib import Path

from tests.support import TESTS

import pytest
from click.testing import CliRunner

from fusionctl.cli import cli
from fusionctl.rundir import read_run_toml

HERE = TESTS
ROBOT_OK = HERE / "bad_inputs" / "readers" / "rtde_ok.csv"
RUN_TOML = 'path = "triangle"\nrobot = "ur5e"\ntool = "sensing-unit"\n[devices.robot]\nfile = "raw/rtde.csv"\n'


def make_run(root: Path, doc: str = RUN_TOML, files: dict[str, Path] | None = None) -> Path:
    (root / "raw").mkdir(parents=True)
    shutil.copy(ROBOT_OK, root / "raw" / "rtde.csv")
    for name, src in (files or {}).items():
        shutil.copy(src, root / "raw" / name)
    (root / "run.toml").write_text(doc)
    return root


def ingest(*args: str):
    return CliRunner().invoke(cli, ["ingest", *args])


def one_error(res, code: int) -> str:
    assert res.exception is None or isinstance(res.exception, SystemExit), repr(res.exception)
    assert res.exit_code == code, res.output
    assert res.stderr.count("error:") == 1 and "Traceback" not in res.stderr, res.stderr
    return res.stderr


def test_an_older_simulated_run_toml_with_a_simulation_table_is_read_and_the_table_kept_from_plugins(tmp_path):
    """Runs simulated before the truth moved to truth/ carry a [simulation] table: not an
    unknown key (the run reads), but the physics is dropped from what estimators see."""
    run = make_run(tmp_path / "r", 'simulated = true\n' + RUN_TOML + '[simulation]\ncampaign = "x"\nrun_seed = 3\n')
    info = read_run_toml(run)
    assert info.simulated is True and "simulation" not in info.raw


def test_a_huge_resampling_rate_is_refused_before_anything_is_read(tmp_path):
    """--rate 1e9 tried to allocate 30 GiB for the view."""
    run = make_run(tmp_path / "r")
    err = one_error(ingest(str(run), "--rate", "1e9"), 2)
    assert "key 'rate'" in err and "1e+09 Hz is above 10000 Hz" in err
    assert sorted(p.name for p in run.iterdir()) == ["raw", "run.toml"]


# --------------------------------------------------------------------------- partial [devices]

REAL = HERE / "fixtures" / "real"
RTDE_REAL = REAL / "rtde" / "ur10_ursim_125hz_official_client.csv"
MT46 = REAL / "xsens" / "MT46_01-000_00B42D4D.txt"
FLANGE_TOOL = '''name = "flange"
[tcp]
xyz_m = [0.0, 0.0, 0.0]
[imu]
xyz_m = [0.0, 0.0, 0.0]
[smr]
xyz_m = [0.0, 0.0, 0.0]
'''


def test_devices_not_named_are_detected_and_said(tmp_path):
    """[devices] naming only the IMU used to turn detection off: the robot log was never read."""
    run = tmp_path / "r"
    (run / "raw").mkdir(parents=True)
    shutil.copy(RTDE_REAL, run / "raw" / "rtde.csv")
    shutil.copy(MT46, run / "raw" / MT46.name)
    (run / "run.toml").write_text(f'path = "s"\nrobot = "ur10"\ntool = "flange.toml"\n'
                                  f'[devices.imu]\nfile = "raw/{MT46.name}"\nformat = "xsens"\n')
    (run / "flange.toml").write_text(FLANGE_TOOL)
    res = ingest(str(run))
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in (run / "streams").iterdir()) == ["imu.parquet", "robot.parquet"]
    assert "robot: raw/rtde.csv read as 'rtde' (detected from its content; run.toml [devices] does not " \
           "name a robot: add [devices.robot]" in res.stderr


def test_no_robot_log_says_to_add_devices_robot(tmp_path):
    run = make_run(tmp_path / "r", 'path = "s"\nrobot = "ur5e"\ntool = "sensing-unit"\n'
                                   f'[devices.imu]\nfile = "raw/{MT46.name}"\n', files={MT46.name: MT46})
    (run / "raw" / "rtde.csv").unlink()
    err = one_error(ingest(str(run)), 1)
    assert f"{run}/run.toml: no robot log" in err and "[devices.robot] file = \"raw/<log>\"" in err
    assert "fusionctl ingest --check" in err
    assert sorted(p.name for p in run.iterdir()) == ["raw", "run.toml"]


def test_check_reads_an_imu_file_without_a_robot_and_writes_nothing(tmp_path):
    run = make_run(tmp_path / "r", 'path = "s"\nrobot = "ur5e"\ntool = "sensing-unit"\n', files={MT46.name: MT46})
    (run / "raw" / "rtde.csv").unlink()
    res = ingest(str(run), "--check")
    assert res.exit_code == 0, res.output
    assert "imu" in res.stdout and "5 rows" in res.stdout and "checked: nothing written" in res.stdout
    assert sorted(p.name for p in run.iterdir()) == ["raw", "run.toml"]
    # a bad file is still an error in --check, naming it
    (run / "raw" / MT46.name).write_text(MT46.read_text().replace("Update Rate: 100.0Hz", "Update Rate: 1.2.3Hz"))
    err = one_error(ingest(str(run), "--check"), 1)
    assert f"raw/{MT46.name}, line" in err and "is not a rate" in err


def test_check_streams_the_robot_log_through_its_checks(tmp_path):
    run = make_run(tmp_path / "r")
    (run / "raw" / "rtde.csv").write_bytes((HERE / "bad_inputs" / "rtde_backwards.csv").read_bytes())
    err = one_error(ingest(str(run), "--check"), 1)
    assert "line 7" in err and "goes backwards" in err
    assert sorted(p.name for p in run.iterdir()) == ["raw", "run.toml"]


# --------------------------------------------------------------------------- the tool

def _real_robot_run(root: Path, tool: str | None) -> Path:
    (root / "raw").mkdir(parents=True)
    shutil.copy(RTDE_REAL, root / "raw" / "rtde.csv")
    (root / "flange.toml").write_text(FLANGE_TOOL)
    (root / "run.toml").write_text('path = "s"\nrobot = "ur10"\n' + (f'tool = "{tool}"\n' if tool else ""))
    return root


def test_default_tool_and_fk_far_from_actual_tcp_pose_warn_in_ingest_and_run(tmp_path):
    """The real UR10 log's actual_TCP_pose is the flange (FK reproduces it to 1e-10 m,
    tests/fixtures/real/README.md); the default tool puts the TCP 120 mm further."""
    run = _real_robot_run(tmp_path / "r", None)
    res = ingest(str(run))
    assert res.exit_code == 0, res.output
    assert "run.toml names no tool: the default 'sensing-unit'" in res.stderr
    assert "FK of actual_q (robot 'ur10', tool 'sensing-unit') is 120.0 mm and 0.0 deg from the controller's " \
           "actual_TCP_pose; the likely cause is the tool file" in res.stderr and "sensing-unit.toml" in res.stderr
    res = CliRunner().invoke(cli, ["run", str(run), "-e", "fk"])
    assert res.exit_code == 0, res.output
    assert "120.0 mm and 0.0 deg from the controller's actual_TCP_pose" in res.stderr
    assert "run.toml names no tool" in res.stderr


def test_the_tool_that_matches_the_controller_gives_no_warning(tmp_path):
    run = _real_robot_run(tmp_path / "r", "flange.toml")
    res = ingest(str(run))
    assert res.exit_code == 0, res.output
    assert "warning" not in res.stderr, res.stderr
    res = CliRunner().invoke(cli, ["run", str(run), "-e", "fk"])
    assert res.exit_code == 0 and "warning" not in res.stderr, res.stderr


# --------------------------------------------------------------------------- clock confidence

@pytest.mark.slow
def test_ingest_refuses_a_low_confidence_offset_loudly_and_applies_it_when_asked(tmp_path):
    """A simulated triangle; [timing] min_confidence above what its optical estimate reaches
    (0.992) stands in for a poor estimate (the unit test in test_timing.py makes a real one)."""
    res = CliRunner().invoke(cli, ["simulate", str(HERE / "golden" / "campaign.toml"), "--out", str(tmp_path / "c"),
                                   "--only", "triangle*"])
    assert res.exit_code == 0, res.output
    run = tmp_path / "c" / "triangle_f150_r01"
    doc = (run / "run.toml").read_text()
    (run / "run.toml").write_text(doc + "\n[timing]\nmin_confidence = 0.995\n")
    res = ingest(str(run))
    assert res.exit_code == 0, res.output
    import json
    entry = json.loads((run / "timing.json").read_text())["streams"]["optical"]
    assert entry["offset_s"] is None and 0.9 < entry["refused"]["confidence"] < 0.995
    assert not (run / "aligned" / "optical.parquet").exists() and (run / "aligned" / "imu.parquet").exists()
    assert "optical: clock offset" in res.stderr and "NOT APPLIED" in res.stderr
    assert "--accept-low-confidence optical" in res.stderr and "[timing] optical_offset_s" in res.stderr
    res = CliRunner().invoke(cli, ["align", str(run), "--accept-low-confidence", "optical"])
    assert res.exit_code == 0, res.output
    entry = json.loads((run / "timing.json").read_text())["streams"]["optical"]
    assert entry["low_confidence_accepted"] is True and (run / "aligned" / "optical.parquet").exists()
    assert "applied with low confidence" in res.stderr
    assert one_error(ingest(str(run), "--accept-low-confidence", "imus"), 2).count("Did you mean 'imu'?") == 1
