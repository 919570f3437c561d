"""Pipeline files: the shipped pipelines load, and every mistake is named with file, key and line."""

from __future__ import annotations

from pathlib import Path

import pytest
from click.testing import CliRunner

from fusionctl.cli import cli
from fusionctl.errors import ConfigError
from fusionctl.campaign.pipeline import (FIT, NONE, builtin_pipelines, load_pipeline, pipelines_dir,
                                resolve_pipeline)

BASE = """\
name = "lab"
robot = "ur5e"

[runs]
glob = "runs/*"

[[estimators]]
name = "rpd"
"""


def write(tmp_path: Path, text: str, *, runs: int = 1) -> Path:
    for i in range(runs):
        d = tmp_path / "runs" / f"r{i}"
        d.mkdir(parents=True, exist_ok=True)
        (d / "run.toml").write_text('path = "triangle"\nrobot = "ur5e"\n')
    p = tmp_path / "lab.toml"
    p.write_text(text)
    return p


def error_of(path: Path, **kw) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        load_pipeline(path, **kw)
    return info.value


def test_shipped_pipelines_load_with_their_matrix():
    assert {"demo", "walderich2024"} <= set(builtin_pipelines())
    paper = load_pipeline("walderich2024")
    labels = [e.label for e in paper.estimators]
    assert labels[:4] == ["rpd", "fk-nominal", "fk-calibrated", "complementary"]
    assert len(labels) == len(set(labels))
    assert paper.calibration == FIT and paper.registration.mode == "calibration-run"
    assert paper.estimator_calibration(paper.estimator("fk-nominal")) == NONE
    assert paper.estimator_calibration(paper.estimator("fk-calibrated")) == FIT
    # The paper's campaign: 1 calibration run + 4 path/feed groups x 6 repetitions = 25 runs.
    reps = [(r["path"], r["feed_mm_s"], r["repetitions"]) for r in paper.simulate["runs"]]
    assert sum(n for *_, n in reps) == 25
    assert ("triangle", 50.0, 6) in reps and ("iso", 150.0, 6) in reps


def test_demo_pipeline_covers_every_builtin_estimator():
    from importlib.metadata import entry_points

    builtin = {ep.name for ep in entry_points(group="fusionctl.estimators")
               if ep.dist is not None and ep.dist.name == "fusionctl"}
    demo = load_pipeline("demo")
    assert builtin and builtin <= {e.name for e in demo.estimators}
    assert demo.simulate is not None and len(demo.simulate["runs"]) == 3


def test_resolve_by_name_or_path(tmp_path):
    assert resolve_pipeline("demo") == pipelines_dir() / "demo.toml"
    p = write(tmp_path, BASE)
    assert resolve_pipeline(p) == p
    with pytest.raises(ConfigError, match="Did you mean the shipped pipeline 'walderich2024'"):
        resolve_pipeline("walderich2042")


def test_relative_runs_and_defaults(tmp_path):
    p = write(tmp_path, BASE)
    pipe = load_pipeline(p)
    assert pipe.runs.glob == "runs/*" and pipe.simulate is None
    e = pipe.estimators[0]
    assert (e.name, e.label, e.config, e.calibration) == ("rpd", "rpd", {}, None)
    assert pipe.ingest.rates == []      # no view written at ingest: made on request
    assert (pipe.registration.mode, pipe.registration.source) == ("calibration-run", "rpd")
    assert pipe.report.runs and pipe.report.campaign


def test_unknown_top_level_key_named_with_nearest_and_line(tmp_path):
    p = write(tmp_path, BASE.replace('robot = "ur5e"', 'robot = "ur5e"\nestimator = 1'))
    exc = error_of(p)
    assert exc.key == "estimator" and exc.line == 3 and exc.file == str(p.resolve())
    assert "Did you mean 'estimators'?" in str(exc)
    assert exc.exit_code == 2


def test_unknown_key_in_table_and_bad_choice(tmp_path):
    p = write(tmp_path, BASE + '\n[registration]\nmdoe = "self"\n')
    exc = error_of(p)
    assert exc.key == "registration.mdoe" and "Did you mean 'mode'?" in str(exc) and exc.line == 11
    p = write(tmp_path, BASE + '\n[registration]\nmode = "everything"\n')
    exc = error_of(p)
    assert exc.key == "registration.mode" and "valid choices: calibration-run, leave-one-out, self" in str(exc)


def test_estimator_entries_checked(tmp_path):
    p = write(tmp_path, BASE + '\n[[estimators]]\nname = "rpd"\n')
    exc = error_of(p)
    assert exc.key == "estimators[2].label" and "already used by [[estimators]] #1" in str(exc)
    assert exc.line == 10
    p = write(tmp_path, BASE + '\n[[estimators]]\nname = "fk"\nlable = "x"\n')
    exc = error_of(p)
    assert exc.key == "estimators[2].lable" and "Did you mean 'label'?" in str(exc) and exc.line == 12
    p = write(tmp_path, BASE + '\n[[estimators]]\nname = "fk"\nlabel = "a/b"\n')
    assert error_of(p).key == "estimators[2].label"


def test_estimator_name_and_config_against_the_plugins(tmp_path):
    p = write(tmp_path, BASE.replace('name = "rpd"', 'name = "rdp"'))
    exc = error_of(p)
    assert exc.key == "estimators[1].name" and "Did you mean 'rpd'?" in str(exc) and exc.line == 8
    assert load_pipeline(p, check_estimators=False).estimators[0].name == "rdp"
    from fusionctl.campaign.plugins import plugin_config_class

    cls = plugin_config_class("fk")
    assert cls is not None, "the fk plugin should be importable"
    field = next(iter(cls.__dataclass_fields__))
    p = write(tmp_path, BASE + f'\n[[estimators]]\nname = "fk"\nconfig = {{ {field}x = 1 }}\n')
    exc = error_of(p)
    assert exc.key == f"estimators[2].config.{field}x" and f"Did you mean '{field}'?" in str(exc)
    assert exc.line == 12


def test_where_the_runs_are(tmp_path):
    p = write(tmp_path, 'name = "lab"\n[[estimators]]\nname = "rpd"\n')
    assert error_of(p).key == "runs"
    p = write(tmp_path, BASE + "\n[simulate]\nseed = 1\n")
    assert "not both" in str(error_of(p))
    p = write(tmp_path, BASE.replace('glob = "runs/*"', "folders = []"))
    assert error_of(p).key == "runs"


def test_calibration_values(tmp_path):
    p = write(tmp_path, BASE.replace('robot = "ur5e"', 'robot = "ur5e"\ncalibration = "fitt"'))
    exc = error_of(p)
    assert exc.key == "calibration" and "Did you mean 'fit'?" in str(exc)
    (tmp_path / "cal.toml").write_text('robot = "ur5e"\n')
    p = write(tmp_path, BASE.replace('robot = "ur5e"', 'robot = "ur5e"\ncalibration = "cal.toml"'))
    assert load_pipeline(p).calibration == str((tmp_path / "cal.toml").resolve())


def test_unknown_robot(tmp_path):
    p = write(tmp_path, BASE.replace('robot = "ur5e"', 'robot = "ur5e_walderich2024"'))
    exc = error_of(p)
    assert exc.key == "robot" and "Did you mean 'ur5e-walderich2024'?" in str(exc) and exc.line == 2


def test_invalid_toml_names_the_line(tmp_path):
    p = write(tmp_path, BASE + "\n[report\n")
    exc = error_of(p)
    assert exc.line == 10 and "invalid TOML" in str(exc)


def test_cli_reports_pipeline_errors_with_exit_2(tmp_path):
    p = write(tmp_path, BASE.replace("[runs]", "[rnus]"))
    res = CliRunner().invoke(cli, ["campaign", str(p), "--root", str(tmp_path / "out")])
    assert res.exit_code == 2, res.output
    assert "key 'rnus'" in res.output and "Did you mean 'runs'?" in res.output
    assert not (tmp_path / "out").exists()


def test_calibrate_options_checked_against_the_stage(tmp_path):
    from fusionctl.campaign.pipeline import check_calibrate_options

    p = write(tmp_path, BASE + "\n[calibrate]\noptions = { fit_complience = false }\n")
    pipe = load_pipeline(p)
    with pytest.raises(ConfigError) as info:
        check_calibrate_options(pipe)
    assert info.value.key == "calibrate.options.fit_complience"
    assert "Did you mean 'fit_compliance'?" in str(info.value) and info.value.line == 11
    p = write(tmp_path, BASE + "\n[calibrate]\noptions = { fit_compliance = false }\n")
    check_calibrate_options(load_pipeline(p))


def test_robot_names_match_the_robot_loader():
    from fusionctl import robots
    from fusionctl.campaign.pipeline import robot_names

    assert robot_names() == robots.robot_names() and "ur5e" in robot_names()
