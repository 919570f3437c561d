"""`fusionctl run` and fusionctl.stages.estimate: outputs, metadata, config merging, failure containment."""

from __future__ import annotations

import hashlib
import re
import sys
import textwrap
from pathlib import Path
from importlib.metadata import EntryPoint

import numpy as np
import polars as pl
import pytest
from tests.support.aligned_run import make_run
from click.testing import CliRunner

import fusionctl.estimators as est
from fusionctl.cli import cli
from fusionctl.core.robot import Calibration
from fusionctl.errors import ConfigError, DataError, EstimatorError
from fusionctl.estimators import registry
from fusionctl.io.parquet import read_table, write_table
from fusionctl.robots import calibration_to_toml
from fusionctl.stages.estimate import Job, merge_values, run_batch, run_estimator
from fusionctl_estimators.fk import FKEstimator

BAD_PLUGINS = '''
from dataclasses import dataclass
import numpy as np
from fusionctl.estimators import Estimate, Estimator, param

class Raises(Estimator):
    name = "raises"
    version = "1"
    requires = ("robot",)
    def run(self, aligned, robot, config):
        return {}["no such key"]

class NaNs(Estimator):
    name = "nans"
    version = "1"
    requires = ("robot",)
    def run(self, aligned, robot, config):
        t = aligned.t_ns("robot")
        xyz = np.zeros((t.shape[0], 3))
        xyz[7] = np.nan
        return Estimate(t_ns=t, xyz=xyz)

class Wants(Estimator):
    name = "wants"
    version = "1"
    requires = ("robot", "tracker")
    def run(self, aligned, robot, config):
        raise AssertionError("must not be called without the tracker stream")

class Gain(Estimator):
    name = "gain"
    version = "1"
    requires = ("robot",)
    @dataclass(frozen=True)
    class Config:
        gain: float = param(1.0, doc="a gain")
        offset_m: float = param(0.0, unit="m", doc="an offset")
    def run(self, aligned, robot, config):
        t = aligned.t_ns("robot")
        return Estimate(t_ns=t, xyz=np.full((t.shape[0], 3), config.gain + config.offset_m))
'''


@pytest.fixture
def fake_plugins(tmp_path, monkeypatch):
    """The installed estimators plus test plugins: raising, NaN-returning, needing a missing
    stream, a configurable one, and one whose module imports a package that is not installed."""
    mod = tmp_path / "plugmods"
    mod.mkdir()
    (mod / "run_test_plugins.py").write_text(BAD_PLUGINS)
    (mod / "run_test_missing_dep.py").write_text("import not_installed_dependency_abc\n")
    monkeypatch.syspath_prepend(str(mod))
    real = list(est._installed_entry_points())

    def eps():
        extra = [EntryPoint(n, f"run_test_plugins:{c}", est.GROUP)
                 for n, c in (("raises", "Raises"), ("nans", "NaNs"), ("wants", "Wants"), ("gain", "Gain"))]
        extra.append(EntryPoint("needsdep", "run_test_missing_dep:Thing", est.GROUP))
        return real + extra

    monkeypatch.setattr(est, "_installed_entry_points", eps)
    yield
    for m in ("run_test_plugins", "run_test_missing_dep"):
        sys.modules.pop(m, None)


@pytest.fixture(scope="module")
def run_a(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs") / "a"
    make_run(root, duration_s=0.6)
    return root


def _invoke(*args):
    res = CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False)
    return res


def _sha(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_run_two_estimators_writes_both_with_metadata(run_a):
    res = _invoke("run", run_a, "-e", "rpd", "-e", "fk")
    assert res.exit_code == 0, res.output
    assert res.stdout.split() == [str(run_a / "estimates" / "rpd.parquet"), str(run_a / "estimates" / "fk.parquet")]
    df, meta = read_table(run_a / "estimates" / "fk.parquet", schema="estimate")
    assert meta["schema"] == "estimate"
    e = meta["estimator"]
    assert (e["name"], e["label"], e["version"], e["package"]) == ("fk", "fk", FKEstimator.version, "fusionctl")
    assert e["config"] == {"compensate_deflection": None, "deflection_model": "dynamic", "rate_lowpass_hz": 25.0}
    assert e["config_hash"] == meta["config_hash"] and len(e["config_hash"]) == 64
    assert meta["source_sha256"] == {"aligned/robot.parquet": _sha(run_a / "aligned" / "robot.parquet")}
    assert df.height == 300


def test_not_ingested_run_says_what_to_do(tmp_path):
    root = tmp_path / "raw-only"
    make_run(root, duration_s=0.1)
    import shutil
    shutil.rmtree(root / "aligned")
    res = _invoke("run", root, "-e", "rpd")
    assert res.exit_code == 1
    assert f"run not ingested: run `fusionctl ingest {root}` first" in res.stderr
    with pytest.raises(DataError, match="run not ingested"):
        run_estimator(root, "rpd")


def test_unknown_estimator_and_bad_config_exit_2_before_anything_runs(run_a, fake_plugins):
    res = _invoke("run", run_a, "-e", "rpd", "-e", "compl")
    assert res.exit_code == 2
    assert "unknown estimator 'compl'" in res.stderr and "Did you mean 'complementary'?" in res.stderr
    res = _invoke("run", run_a, "-e", "gain", "--label", "g-unknown", "--set", "offst_m=1")
    assert res.exit_code == 2
    assert "key 'offst_m'" in res.stderr and "Did you mean 'offset_m'?" in res.stderr
    res = _invoke("run", run_a, "-e", "gain", "--label", "g-type", "--set", "gain=fast")
    assert res.exit_code == 2 and "key 'gain'" in res.stderr and "expected a number, got 'fast'" in res.stderr
    assert not (run_a / "estimates" / "g-unknown.parquet").exists()
    assert not (run_a / "estimates" / "g-type.parquet").exists()


def test_config_precedence_defaults_file_set(run_a, fake_plugins, tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text(textwrap.dedent("""
        gain = 0.25              # every selected estimator that has `gain`
        [g2]
        offset_m = 0.125         # only the job labelled g2
    """))
    res = _invoke("run", run_a, "-e", "gain", "-e", "gain", "-e", "rpd", "--label", "g1", "--label", "g2",
                  "--label", "rpd", "--config", cfg, "--set", "g1.gain=0.5")
    assert res.exit_code == 0, res.output
    x = {lab: read_table(run_a / "estimates" / f"{lab}.parquet")[0]["x"][0] for lab in ("g1", "g2")}
    # (positions within the workspace bound of Estimate.validate: a few robot reaches)
    assert x == {"g1": 0.5, "g2": 0.375}        # g1: --set over file; g2: file gain + its table
    meta = read_table(run_a / "estimates" / "g2.parquet")[1]["estimator"]
    assert meta["config"] == {"gain": 0.25, "offset_m": 0.125} and meta["label"] == "g2"
    # a table for an estimator that is not selected, with a suggestion
    cfg.write_text("[gian]\ngain = 1.0\n")
    res = _invoke("run", run_a, "-e", "gain", "--config", cfg)
    assert res.exit_code == 2 and "table for estimator 'gian'" in res.stderr and "'gain'" in res.stderr
    cfg.write_text("gain = 1.0\nbad = = 2\n")
    res = _invoke("run", run_a, "-e", "gain", "--config", cfg)
    assert res.exit_code == 2 and f"{cfg}, line 2: invalid TOML" in res.stderr


def test_labels_must_pair_with_estimators(run_a):
    res = _invoke("run", run_a, "-e", "rpd", "-e", "fk", "--label", "one")
    assert res.exit_code == 2 and "one --label per -e" in res.stderr
    res = _invoke("run", run_a, "-e", "rpd", "-e", "rpd")
    assert res.exit_code == 2 and "output label 'rpd' given twice" in res.stderr
    res = _invoke("run", run_a, "-e", "rpd", "--label", "../evil")
    assert res.exit_code == 2 and "must be a file name" in res.stderr


@pytest.mark.parametrize("name, cls, message", [
    ("raises", EstimatorError, "estimator 'raises': failed on run 'a': KeyError: 'no such key'"),
    ("nans", EstimatorError, "estimator 'nans': returned a malformed estimate: xyz is not finite (NaN or inf) at row 7"),
    ("wants", EstimatorError, "estimator 'wants': needs aligned stream(s) tracker"),
    ("needsdep", EstimatorError, "estimator 'needsdep': cannot be imported from run_test_missing_dep:Thing: "
                                 "ModuleNotFoundError: No module named 'not_installed_dependency_abc'"),
])
def test_failing_plugins_are_named_and_write_nothing(run_a, fake_plugins, name, cls, message):
    with pytest.raises(cls) as exc:
        run_estimator(run_a, name)
    assert message in str(exc.value)
    assert not (run_a / "estimates" / f"{name}.parquet").exists()
    res = _invoke("run", run_a, "-e", name)
    assert res.exit_code == 1 and message in res.stderr


def test_an_absurd_finite_estimate_is_refused_before_it_is_scored(run_a, fake_plugins):
    """Gain's offset moves every position by 1e200 m: finite, so only the workspace bound stops it."""
    res = _invoke("run", run_a, "-e", "gain", "--label", "absurd", "--set", "offset_m=1e200")
    assert res.exit_code == 1, res.output
    assert ("estimator 'gain': returned a position 1.73e+200 m from the robot's base at 0.000 s after the "
            "run's start (row 0), outside the plausible workspace of") in res.stderr
    assert not (run_a / "estimates" / "absurd.parquet").exists()


@pytest.mark.slow        # spawns worker processes (each imports fusionctl)
def test_failures_are_contained_and_summarised(run_a, fake_plugins, tmp_path):
    missing = tmp_path / "b"
    make_run(missing, duration_s=0.1)
    import shutil
    shutil.rmtree(missing / "aligned")
    res = _invoke("run", run_a, missing, "-e", "raises", "-e", "rpd", "-e", "needsdep", "--label", "r-x",
                  "--label", "rpd-contained", "--label", "nd")
    assert res.exit_code == 1
    # the good estimator on the good run is written despite the two broken ones around it
    assert res.stdout.split() == [str(run_a / "estimates" / "rpd-contained.parquet")]
    assert (run_a / "estimates" / "rpd-contained.parquet").is_file()
    assert res.stderr.count("failed: ") == 5     # 2 on run a, 3 on the run that is not ingested
    assert "5 of 6 estimator runs failed (nd, r-x, rpd-contained); the others were written." in res.stderr
    # the runs go to worker processes (two runs, --jobs defaults to the cores): they see the same plugins
    assert "estimator 'raises': failed on run 'a': KeyError" in res.stderr
    assert res.stderr.count("estimator 'raises': estimator") == 0


def test_nan_in_a_required_input_names_stream_column_and_time(tmp_path):
    root = tmp_path / "nan"
    make_run(root, duration_s=0.2, streams=("robot",))
    df, _ = read_table(root / "aligned" / "robot.parquet")
    q = df["actual_q_3"].to_numpy().copy()
    q[25] = np.nan
    write_table(df.with_columns(pl.Series("actual_q_3", q)), root / "aligned" / "robot.parquet")
    res = _invoke("run", root, "-e", "fk")
    assert res.exit_code == 1
    t = (df["t_ns"][25] - df["t_ns"][0]) * 1e-9                   # 25 rows of 2 ms: 0.05 s since the start
    assert t == pytest.approx(0.05)
    assert (f"{root / 'aligned' / 'robot.parquet'}, t={t:.6f} s, column 'actual_q_3': "
            "NaN in input stream 'robot' (row 25; t = seconds since the run's start); estimator 'fk' cannot use it"
            ) in res.stderr
    assert res.stderr.count("NaN in input stream") == 1 and "failed:" not in res.stderr   # printed once
    assert not (root / "estimates").exists()


def test_a_failed_rerun_leaves_the_previous_estimate_untouched(run_a, fake_plugins):
    good = run_estimator(run_a, "gain", {"gain": 0.4}, label="keep")
    before = good.read_bytes()
    with pytest.raises(ConfigError):
        run_estimator(run_a, "gain", {"gian": 1.0}, label="keep")
    assert good.read_bytes() == before
    assert not [p for p in (run_a / "estimates").iterdir() if p.name.startswith(".tmp-")]


def test_calibration_override_and_none(tmp_path):
    cal = Calibration(robot="ur5e", delta_theta=(0.0, 1e-3, 0, 0, 0, 0))
    root = tmp_path / "run"
    truth = make_run(root, duration_s=0.2, calibration=cal, write_calibration=True)
    xyz = lambda lab: read_table(root / "estimates" / f"{lab}.parquet")[0].select("x", "y", "z").to_numpy()
    assert _invoke("run", root, "-e", "fk", "--label", "with-cal").exit_code == 0
    assert np.abs(xyz("with-cal") - truth.tcp).max() < 1e-12          # run.toml's calibration
    assert _invoke("run", root, "-e", "fk", "--label", "nominal", "--calibration", "none").exit_code == 0
    assert np.abs(xyz("nominal") - truth.tcp).max() > 1e-4              # 1 mrad shoulder: ~0.5 mm
    other = tmp_path / "other.toml"
    other.write_text(calibration_to_toml(Calibration(robot="ur10e")))
    res = _invoke("run", root, "-e", "fk", "--calibration", other)
    assert res.exit_code == 2 and "calibration is for robot 'ur10e', not 'ur5e'" in res.stderr


def test_config_hash_follows_the_config(run_a, fake_plugins):
    h = {}
    for lab, gain in (("h1", 1.0), ("h2", 1.0), ("h3", 2.0)):
        h[lab] = read_table(run_estimator(run_a, "gain", {"gain": gain}, label=lab))[1]["config_hash"]
    assert h["h1"] == h["h2"] != h["h3"]


def test_merge_values_library(fake_plugins):
    reg = registry()
    jobs = merge_values([("gain", "a"), ("fk", "fk")], {"gain": 2.0, "fk": {"compensate_deflection": False}},
                        {"a.offset_m": 0.1}, reg)
    assert jobs == [Job("gain", "a", {"gain": 2.0, "offset_m": 0.1}),
                    Job("fk", "fk", {"compensate_deflection": False})]
    with pytest.raises(ConfigError, match="no selected estimator has it"):
        merge_values([("rpd", "rpd")], None, {"gain": 1.0}, reg)


def test_run_batch_reports_every_outcome(run_a, fake_plugins):
    seen = []
    out = run_batch([run_a], [Job("rpd", "rpd-b"), Job("raises", "raises")], registry=registry(),
                    progress=seen.append)
    assert [o.ok for o in out] == [True, False] and seen == out
    assert out[0].path == run_a / "estimates" / "rpd-b.parquet" and out[0].seconds > 0
    assert isinstance(out[1].error, EstimatorError)


def test_robot_and_tool_files_in_run_toml_are_found_from_the_run_folder(tmp_path, monkeypatch):
    """run.toml's robot/tool may name files next to it; every stage resolves them there,
    whatever the working directory (a name that is no file stays a shipped model's name)."""
    import shutil
    from fusionctl.robots import load_robot

    root = tmp_path / "run"
    make_run(root, duration_s=0.4)
    robots = Path(load_robot.__code__.co_filename).parent
    shutil.copy2(robots / "ur10e.toml", root / "lab-arm.toml")
    doc = (root / "run.toml").read_text()
    (root / "run.toml").write_text(re.sub(r'(?m)^robot = ".*"$', 'robot = "lab-arm.toml"', doc))
    monkeypatch.chdir(tmp_path.parent)
    res = _invoke("run", root, "-e", "fk")
    assert res.exit_code == 0, res.output
    meta = read_table(root / "estimates" / "fk.parquet")[1]
    assert meta["estimator"]["info"]["model"].startswith("ur10e")


def test_calibrated_estimates_do_not_depend_on_where_the_root_lies(tmp_path):
    """The calibration was stored as an absolute path: the same run at two places gave two files."""
    import shutil

    cal = Calibration(robot="ur5e", delta_theta=(0.0, 1e-3, 0, 0, 0, 0))
    first = tmp_path / "here" / "run"
    make_run(first, duration_s=0.2, calibration=cal, write_calibration=True)
    (first.parent / "fitted.toml").write_text(calibration_to_toml(cal))     # a campaign's calibration.toml
    second = tmp_path / "elsewhere" / "deeper" / "run"
    shutil.copytree(first.parent, second.parent)
    outputs = []
    for run in (first, second):
        assert _invoke("run", run, "-e", "fk", "--label", "own").exit_code == 0
        assert _invoke("run", run, "-e", "fk", "--label", "root", "--calibration", run.parent / "fitted.toml"
                       ).exit_code == 0
        outputs.append([(run / "estimates" / f"{lab}.parquet").read_bytes() for lab in ("own", "root")])
    assert outputs[0] == outputs[1]
    robot = read_table(first / "estimates" / "root.parquet")[1]["estimator"]["robot"]
    assert robot["calibration"] == "../fitted.toml"
    assert read_table(first / "estimates" / "own.parquet")[1]["estimator"]["robot"]["calibration"] == "calibration.toml"
