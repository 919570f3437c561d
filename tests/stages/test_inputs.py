"""The one run context (runinputs.py): every stage resolves the robot the same way, with
one error policy (a robot, tool or calibration problem is a ConfigError: exit 2), and the
seams around it (column names from schemas/, the file digest, score_run)."""

from __future__ import annotations

import hashlib
import json
import shutil
import tomllib
from dataclasses import replace
from pathlib import Path

import pytest
import tomli_w
from click.testing import CliRunner

from fusionctl.cli import cli
from fusionctl.core.robot import Calibration
from fusionctl.errors import ConfigError
from fusionctl.io.digest import file_sha256, sha256_of
from fusionctl.io.schemas import column_family
from fusionctl.robots import calibration_to_toml
from fusionctl.rundir import RunDir, read_run_toml
from fusionctl.sim.truth import true_robot
from fusionctl.stages.evaluate import score_run, tracker_reference
from fusionctl.runinputs import load_inputs, resolve_robot, run_inputs
from fusionctl.stages.registration import read_registration, source_poses
from tests.support import REAL
from tests.support.evaluation_synth import make_run
from tests.support.poses import pose_run

RTDE = REAL / "rtde" / "ur10_ursim_125hz_official_client.csv"
FOREIGN = "calibration is for robot 'ur10', not 'ur5e'"


@pytest.fixture(scope="module")
def synth(tmp_path_factory) -> Path:
    """An ingested synthetic run of a ur5e, with estimates and a truth."""
    root = tmp_path_factory.mktemp("ctx") / "tri"
    make_run(root)
    return root


def edited(src: Path, dst: Path, **values) -> Path:
    """A copy of the run ``src`` at ``dst`` with run.toml's ``values`` replaced."""
    shutil.copytree(src, dst)
    doc = tomllib.loads((dst / "run.toml").read_text())
    doc.update(values)
    (dst / "run.toml").write_text(tomli_w.dumps(doc))
    return dst


def ur10_calibration(folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    cal = folder / "ur10-cal.toml"
    cal.write_text(calibration_to_toml(Calibration(robot="ur10")))
    return cal


def invoke(*args) -> tuple[int, str]:
    res = CliRunner().invoke(cli, [str(a) for a in args])
    return res.exit_code, res.output


# --- resolve_robot ----------------------------------------------------------------------------------

def test_a_calibration_for_another_robot_is_a_config_error_naming_the_file(synth, tmp_path):
    cal = ur10_calibration(tmp_path)
    info = read_run_toml(synth)
    with pytest.raises(ConfigError, match=FOREIGN) as exc:
        resolve_robot(info, calibration=cal)
    assert exc.value.exit_code == 2 and exc.value.file == str(cal) and exc.value.key == "robot"
    run = edited(synth, tmp_path / "r", calibration=str(cal))
    with pytest.raises(ConfigError, match=FOREIGN):
        resolve_robot(read_run_toml(run))
    # the override wins over run.toml's file, "none" is the nominal model
    assert resolve_robot(read_run_toml(run), calibration="none").calibration is None


def test_a_calibrated_model_accepts_its_robots_calibration(synth, tmp_path):
    """A calibration for 'ur5e' fits the model 'ur5e' and its calibrated 'ur5e+cal'."""
    cal = tmp_path / "ur5e-cal.toml"
    cal.write_text(calibration_to_toml(Calibration(robot="ur5e", delta_theta=(1e-3, 0, 0, 0, 0, 0))))
    model = resolve_robot(read_run_toml(synth), calibration=cal)
    assert model.calibration.delta_theta[0] == 1e-3 and model.calibration_file == cal
    assert model.spec.name == "ur5e"


def test_run_inputs_lists_the_streams_and_resolves_the_robot_only_when_asked(synth, tmp_path):
    run = edited(synth, tmp_path / "r", robot="no-such-robot")
    inputs = run_inputs(run)                     # no robot needed: no error
    assert inputs.streams == ("robot", "tracker") and inputs.has_stream("tracker")
    with pytest.raises(ConfigError, match="unknown robot 'no-such-robot'") as exc:
        inputs.model
    assert exc.value.file == str(run / "run.toml") and exc.value.key == "robot" and exc.value.line is not None


# --- one error policy, every stage ------------------------------------------------------------------

def test_a_foreign_calibration_in_run_toml_exits_2_in_every_stage(synth, tmp_path):
    cal = ur10_calibration(tmp_path / "cal")
    run = edited(synth, tmp_path / "r", calibration=str(cal))
    for args in (["run", run, "-e", "fk", "--label", "fk2"],
                 ["evaluate", run, "--mode", "self"],
                 ["evaluate", run, "--mode", "self", "--source", "fk"]):
        code, out = invoke(*args)
        assert code == 2 and FOREIGN in out, (args, out)
    assert not (run / "evaluation").exists() and not (run / "estimates" / "fk2.parquet").exists()
    # the same file given on the command line
    for args in (["run", synth, "-e", "fk", "--label", "fk2", "--calibration", cal],
                 ["evaluate", synth, "--mode", "self", "--calibration", cal],
                 ["evaluate", synth, "--mode", "self", "--registration-from", cal]):
        code, out = invoke(*args)
        assert code == 2 and FOREIGN in out, (args, out)


def test_ingest_refuses_a_foreign_calibration_with_exit_2(tmp_path):
    cal = tmp_path / "ur5e-cal.toml"
    cal.write_text(calibration_to_toml(Calibration(robot="ur5e")))
    run = tmp_path / "r"
    (run / "raw").mkdir(parents=True)
    shutil.copy(RTDE, run / "raw" / RTDE.name)
    (run / "run.toml").write_text(f'path = "standstill"\nrobot = "ur10"\ncalibration = "{cal}"\n'
                                  f'[devices.robot]\nfile = "raw/{RTDE.name}"\n')
    code, out = invoke("ingest", run)
    assert code == 2 and "calibration is for robot 'ur5e', not 'ur10'" in out
    assert not (run / "streams").exists()
    # a pose-table run: the same check, the same exit
    poses = pose_run(tmp_path, "B")
    (poses / "run.toml").write_text(f'calibration = "{cal}"\n' + (poses / "run.toml").read_text())
    code, out = invoke("ingest", poses)
    assert code == 2 and "calibration is for robot 'ur5e', not 'ur10'" in out


@pytest.mark.parametrize("stage", ["run", "evaluate", "calibrate"])
def test_an_unknown_robot_in_run_toml_exits_2_naming_run_toml(synth, tmp_path, stage):
    run = edited(synth, tmp_path / "r", robot="ur5x")
    args = {"run": ["run", run, "-e", "fk"], "evaluate": ["evaluate", run, "--mode", "self"],
            "calibrate": ["calibrate", run, "--out", tmp_path / "c.toml"]}[stage]
    code, out = invoke(*args)
    assert code == 2 and "unknown robot 'ur5x'" in out and "run.toml" in out and "key 'robot'" in out, out


# --- scoring: the truth without the simulator, score_run ----------------------------------------------

def test_the_truth_source_uses_the_simulators_true_calibration(synth):
    inputs = load_inputs(synth, truth=True)
    kin = source_poses(inputs, "truth").kin
    expected = replace(true_robot(inputs.truth_meta, inputs.tool, compliance=False)[0], robot=inputs.spec.name)
    assert expected.delta_theta != (0.0,) * 6 and kin.robot == inputs.spec.calibrated(expected)


def test_score_run_is_what_evaluate_writes(synth, tmp_path):
    run = tmp_path / "r"
    shutil.copytree(synth, run)
    code, out = invoke("evaluate", run, "--mode", "self")
    assert code == 0, out
    written = (run / "evaluation" / "metrics.json").read_text()
    inputs = load_inputs(run, truth=True)
    fit = read_registration(run / "evaluation" / "registration.json")
    files = {p.stem: p for p in sorted(RunDir(run).estimates.glob("*.parquet"))}
    before = {p: p.stat().st_mtime_ns for p in run.rglob("*") if p.is_file()}
    metrics = score_run(inputs, replace(fit, provenance={"kind": "self", "path": "."}), files)
    assert {p: p.stat().st_mtime_ns for p in run.rglob("*") if p.is_file()} == before     # writes nothing
    assert json.dumps(metrics.to_dict(), indent=2) + "\n" == written
    assert set(metrics.estimators) == set(files) and metrics.estimators["rpd"].label == "rpd"
    assert metrics.reference_xyz.shape == (len(tracker_reference(inputs, fit).t_ns), 3)


# --- column names and digests ---------------------------------------------------------------------------

def test_column_families_come_from_the_schemas():
    assert column_family("robot", "actual_q_{i}") == tuple(f"actual_q_{i}" for i in range(6))
    assert column_family("truth", "tcp_{i}") == ("tcp_x", "tcp_y", "tcp_z")
    assert column_family("poses", "q_{i}") == tuple(f"q_{i}" for i in range(6))
    with pytest.raises(ConfigError, match="actual_q_"):
        column_family("robot", "actual_qq_{i}")


def test_one_file_digest(tmp_path):
    f = tmp_path / "a.bin"
    f.write_bytes(b"x" * (3 << 20) + b"tail")
    assert file_sha256(f) == sha256_of(f) == hashlib.sha256(f.read_bytes()).hexdigest()
    folder = tmp_path / "bag"
    (folder / "sub").mkdir(parents=True)
    (folder / "sub" / "m.db3").write_bytes(b"db")
    h = hashlib.sha256(b"sub/m.db3\0" + hashlib.sha256(b"db").digest())
    assert sha256_of(folder) == h.hexdigest()
