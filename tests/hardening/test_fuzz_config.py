"""Property-based fuzzing of every config parser: damaged or re-typed files give a valid
result or a FusionError (a ConfigError, exit 2) naming where, never another exception or a hang.

Parsers: fusionctl.config.load_toml / build_config / parse_set_pairs, fusionctl.rundir.read_run_toml,
fusionctl.robots.load_robot / load_tool / load_calibration, fusionctl.campaign.pipeline.load_pipeline,
fusionctl.sim.spec.parse_simulate / apply_overrides, and the estimator config merge of
`fusionctl run --config/--set` (fusionctl.stages.estimate.merge_values). Inputs are mutations
of the shipped files (tests/support/fuzz.py): text damage (cut, flipped bytes, lines dropped or
doubled) and documents with keys re-typed, removed or added.
"""

from __future__ import annotations

import atexit
import dataclasses
import shutil
import tempfile
import tomllib
import types
import typing
from pathlib import Path

import pytest
from tests.support.fuzz import damaged, edited_doc, fuzz_settings, only_fusion_errors, toml_text, toml_values
from hypothesis import example, given
from hypothesis import strategies as st

from fusionctl.config import build_config, load_toml, parse_set_pairs
from fusionctl.errors import ConfigError, FusionError
from fusionctl.estimators import registry
from fusionctl.robots import calibration_to_toml, load_calibration, load_robot, load_tool

pytestmark = pytest.mark.slow          # hypothesis fuzzing: the full suite's job

REPO = Path(__file__).resolve().parents[2]
PIPELINES = {p.name: p.read_bytes() for p in (REPO / "pipelines").glob("*.toml")}
PIPELINES["golden-campaign.toml"] = (REPO / "tests" / "golden" / "campaign.toml").read_bytes()
ROBOTS = {p.name: p.read_bytes() for p in (REPO / "fusionctl" / "robots").glob("*.toml")}
TOOLS = {p.name: p.read_bytes() for p in (REPO / "fusionctl" / "robots" / "tools").glob("*.toml")}
RUN_TOML = b"""\
fusionctl_version = "0.1.0"
description = "a lab run"
path = "triangle"
feed_mm_s = 150.0
repetition = 2
robot = "ur5e"
calibration = ""
tool = "sensing-unit"
seed = 1234
simulated = true

[devices.robot]
file = "raw/rtde.csv"
format = "rtde"

[devices.imu]
file = "raw/MT_03302D4D-000.txt"
format = "xsens"
[devices.imu.options]
rate_hz = 100.0

[devices.tracker]
file = "raw/tracker.csv"
format = "tracker-csv"
[devices.tracker.options]
unit = "mm"
delimiter = ";"

[timing]
imu_offset_s = 1.234
imu_drift_ppm = 0.0
"""


def _calibration_seed() -> bytes:
    from fusionctl.core.robot import Calibration

    cal = Calibration(robot="ur5e", source="fuzz seed", delta_theta=(1e-4, -2e-4, 0.0, 3e-4, 0.0, -1e-4),
                      delta_a=(0.0, 1e-4, -1e-4, 0.0, 0.0, 0.0), delta_d=(2e-4, 0.0, 0.0, 0.0, -2e-4, 0.0),
                      delta_alpha=(0.0,) * 6,
                      T_tracker_base=((1.0, 0.0, 0.0, 2.0), (0.0, 1.0, 0.0, -1.0), (0.0, 0.0, 1.0, 0.3),
                                      (0.0, 0.0, 0.0, 1.0)),
                      smr_tool=(0.01, 0.0, -0.07), joint_compliance=(1e-6,) * 6)
    return calibration_to_toml(cal).encode()


CALIBRATIONS = {"calibration.toml": _calibration_seed()}


SCRATCH = Path(tempfile.mkdtemp(prefix="fusionctl-fuzz-config-"))
atexit.register(shutil.rmtree, SCRATCH, ignore_errors=True)


def _write(data: bytes, name: str = "file.toml") -> Path:
    """``data`` as ``name`` in a fresh folder (a run.toml needs its own run directory)."""
    folder = Path(tempfile.mkdtemp(dir=SCRATCH))
    path = folder / name
    path.write_bytes(data)
    return path


def _docs(seeds: dict[str, bytes]) -> dict[str, dict]:
    return {k: tomllib.loads(v.decode()) for k, v in seeds.items()}


def test_the_seeds_are_valid():
    """Each seed parses cleanly, so that a failure below is the mutation's, not the seed's."""
    from fusionctl.campaign.pipeline import load_pipeline
    from fusionctl.rundir import read_run_toml

    for name, data in PIPELINES.items():
        if name != "golden-campaign.toml":      # a simulate-only file: no [[estimators]]
            assert load_pipeline(_write(data, name)).estimators
    assert read_run_toml(_write(RUN_TOML, "run.toml").parent).devices["imu"].options == {"rate_hz": 100.0}
    for name, data in ROBOTS.items():
        assert load_robot(_write(data, name)).dh.a
    assert load_tool(_write(TOOLS["sensing-unit.toml"])).optical
    assert load_calibration(_write(CALIBRATIONS["calibration.toml"]), robot="ur5e").joint_compliance


# --------------------------------------------------------------------------- TOML text and values

@fuzz_settings(150)
@given(st.binary(max_size=400) | damaged(PIPELINES).map(lambda x: x[1]))
def test_load_toml_never_crashes(data):
    path = _write(data)
    doc = only_fusion_errors(lambda: load_toml(path))
    assert doc is None or isinstance(doc, dict)


def test_load_toml_names_the_line_of_a_syntax_error():
    with pytest.raises(ConfigError) as exc:
        load_toml(_write(b'name = "x"\nrobot = ur5e\n'))
    assert exc.value.line == 2 and exc.value.file.endswith("file.toml")


@dataclasses.dataclass(frozen=True)
class _Every:
    """A config with every field type fusionctl's configs use."""

    f: float = 1.0
    i: int = 2
    b: bool = True
    s: str = "x"
    lit: "typing.Literal['a', 'b']" = "a"  # noqa: F821 - resolved by build_config's get_type_hints
    opt: float | None = None
    tup: tuple[float, ...] = (1.0, 2.0)
    lst: list[str] = dataclasses.field(default_factory=list)
    table: dict = dataclasses.field(default_factory=dict)


def _config_classes() -> list[type]:
    from fusionctl.campaign import pipeline
    from fusionctl.io import optical, rosbag, rtde, tracker, xsens
    from fusionctl.sim import spec

    _Every.__annotations__["lit"] = typing.Literal["a", "b"]
    classes = [_Every, rtde.RtdeOptions, xsens.XsensOptions, optical.OpticalOptions, tracker.TrackerOptions,
               rosbag.RosbagOptions, pipeline.RunsSpec, pipeline.IngestSpec, pipeline.CalibrateSpec,
               pipeline.RegistrationSpec, pipeline.ReportSpec, *spec.SECTIONS.values()]
    reg = registry()
    classes += [reg.load(n).Config for n in reg.names() if reg.info(n).error is None]
    return classes


CONFIG_CLASSES = _config_classes()
REGISTRY = registry()


@fuzz_settings(300)
@given(st.sampled_from(CONFIG_CLASSES), st.data())
def test_build_config_never_crashes(cls, data):
    _build_config_case(cls, data.draw(st.dictionaries(
        (st.sampled_from([f.name for f in dataclasses.fields(cls)]) if dataclasses.fields(cls) else st.nothing())
        | st.text(max_size=10), toml_values, max_size=4)))


def test_build_config_refuses_a_list_for_a_table():
    """Found by fuzzing: `[ingest] formats = []` passed and broke the pipeline loader later."""
    from fusionctl.campaign.pipeline import IngestSpec

    with pytest.raises(ConfigError, match="expected a table"):
        build_config(IngestSpec, {"formats": []})


def _build_config_case(cls, values):
    cfg = only_fusion_errors(lambda: build_config(cls, values))
    if cfg is not None:
        assert isinstance(cfg, cls)
        hints = typing.get_type_hints(cls)
        for key in values:   # an accepted value has the declared type: the stage can rely on it
            assert _conforms(getattr(cfg, key), hints[key]), (key, getattr(cfg, key), hints[key])


def _conforms(value, tp) -> bool:
    """Whether ``value`` is of the config field type ``tp`` (the types build_config supports)."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        return any(_conforms(value, a) for a in args)
    if origin is typing.Literal:
        return value in args
    if origin in (tuple, list):
        return isinstance(value, origin) and all(_conforms(v, args[0]) for v in value if args and args[0] is not ...)
    if tp is type(None):
        return value is None
    if tp is float:
        return isinstance(value, float)
    if tp in (int, bool, str, dict):
        return isinstance(value, tp) and (tp is not int or not isinstance(value, bool))
    if origin is dict:
        return isinstance(value, dict)
    return True


@fuzz_settings(150)
@given(st.lists(st.text(max_size=30), max_size=5))
def test_parse_set_pairs_never_crashes(pairs):
    out = only_fusion_errors(lambda: parse_set_pairs(pairs))
    assert out is None or isinstance(out, dict)


# --------------------------------------------------------------------------- files

def _run_dir(data: bytes) -> Path:
    path = _write(data, "run.toml")
    (path.parent / "raw").mkdir()
    return path.parent


@fuzz_settings(200)
@example(("run.toml", RUN_TOML.replace(b"[timing]", b"timing = 0\n[timing0]")))      # found by fuzzing
@example(("run.toml", RUN_TOML.replace(b"rate_hz = 100.0", b"").replace(b"[devices.imu.options]", b"options = 3")))
@given(damaged({"run.toml": RUN_TOML}) | edited_doc(tomllib.loads(RUN_TOML.decode())).map(
    lambda d: ("run.toml", (toml_text(d) or "").encode())))
def test_read_run_toml_never_crashes(case):
    from fusionctl.rundir import read_run_toml

    root = _run_dir(case[1])
    info = only_fusion_errors(lambda: read_run_toml(root))
    if info is not None:     # what it returns is what the stages rely on
        assert isinstance(info.path, str) and isinstance(info.robot, str)
        assert all(d.file.is_relative_to(root.resolve()) for d in info.devices.values())
        assert all(isinstance(d.options, dict) for d in info.devices.values())
        assert isinstance(info.timing, dict)


def _loader_case(seeds: dict[str, bytes]):
    docs = _docs(seeds)
    return damaged(seeds) | st.sampled_from(sorted(docs)).flatmap(
        lambda k: edited_doc(docs[k]).map(lambda d: (k, (toml_text(d) or "").encode())))


@fuzz_settings(150)
@given(_loader_case(ROBOTS))
def test_load_robot_never_crashes(case):
    path = _write(case[1], case[0])
    spec = only_fusion_errors(lambda: load_robot(path))
    assert spec is None or len(spec.dh.a) == 6


@fuzz_settings(150)
@example(("tool.toml", b'optical = 5\n' + TOOLS["sensing-unit.toml"].split(b"[[optical]]")[0].split(b"\n", 1)[1]
          + b"[smr]" + TOOLS["sensing-unit.toml"].split(b"[smr]")[1]))                          # found by fuzzing
@example(("tool.toml", TOOLS["sensing-unit.toml"].replace(b"mass_kg = 0.9", b"mass_kg = [0.9]")))
@given(_loader_case(TOOLS))
def test_load_tool_never_crashes(case):
    path = _write(case[1], case[0])
    only_fusion_errors(lambda: load_tool(path))


@fuzz_settings(150)
# found by fuzzing: a ragged T_tracker_base made numpy raise ValueError
@example(("calibration.toml", CALIBRATIONS["calibration.toml"].replace(b"0.3,\n", b"0.3,\n        5.0,\n", 1)))
@example(("calibration.toml", CALIBRATIONS["calibration.toml"].split(b"[registration]")[0]
          + b'registration = "x"\n'))                                                        # found by fuzzing
@given(_loader_case(CALIBRATIONS))
def test_load_calibration_never_crashes(case):
    path = _write(case[1], case[0])
    cal = only_fusion_errors(lambda: load_calibration(path, robot="ur5e"))
    assert cal is None or (cal.robot == "ur5e" and len(cal.delta_theta) == 6)


@fuzz_settings(120)
@given(_loader_case(PIPELINES))
def test_load_pipeline_never_crashes(case):
    from fusionctl.campaign.pipeline import load_pipeline

    path = _write(case[1], case[0])
    pipe = only_fusion_errors(lambda: load_pipeline(path))
    if pipe is not None:
        assert pipe.estimators and all(e.label for e in pipe.estimators)


@fuzz_settings(120)
@given(st.sampled_from(sorted(PIPELINES)).flatmap(lambda k: edited_doc(_docs(PIPELINES)[k])))
def test_parse_simulate_never_crashes(doc):
    from fusionctl.sim.spec import parse_simulate

    spec = only_fusion_errors(lambda: parse_simulate(doc, file="fuzz.toml"))
    if spec is not None:
        assert spec.run_specs() and all(r.feed_mm_s > 0 for r in spec.run_specs())


@fuzz_settings(120)
@given(st.dictionaries(st.text(max_size=25) | st.sampled_from(["seed", "imu.rate_hz", "clocks.offset_max_s",
                                                               "path.calibration_poses", "optical.x", "a.b.c"]),
                       toml_values, max_size=3))
def test_simulate_overrides_never_crash(pairs):
    from fusionctl.sim.spec import apply_overrides, parse_simulate

    doc = _docs(PIPELINES)["demo.toml"]

    def apply():
        return parse_simulate(apply_overrides(doc, pairs), file="demo.toml")

    only_fusion_errors(apply)


@fuzz_settings(150)
@given(st.dictionaries(st.sampled_from(["ekf", "fk", "rpd", "complementary", "jerk_psd", "smoother",
                                        "crossover_hz_imu", "x"]) | st.text(max_size=8), toml_values, max_size=4),
       st.dictionaries(st.sampled_from(["jerk_psd", "ekf.jerk_psd", "fk.x", "use_imu", "complementary.damping"]),
                       toml_values, max_size=2))
def test_estimator_config_merge_never_crashes(file_doc, set_values):
    """`fusionctl run -e ekf -e fk --config FILE --set ...`: what merge_values makes of any file."""
    from fusionctl.stages.estimate import merge_values

    jobs = only_fusion_errors(lambda: merge_values([("ekf", "ekf"), ("fk", "fk")], file_doc, set_values, REGISTRY))
    assert jobs is None or [j.label for j in jobs] == ["ekf", "fk"]


def test_a_fusion_error_is_what_the_cli_reports(tmp_path):
    """The property above is what the user sees: a ConfigError becomes exit 2 and one line."""
    from click.testing import CliRunner

    from fusionctl.cli import cli

    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\n[runs]\nfolders = 3\n[[estimators]]\nname = "rpd"\n')
    res = CliRunner().invoke(cli, ["campaign", str(bad), "--root", str(tmp_path / "root")])
    assert res.exit_code == 2 and res.stderr.count("error:") == 1 and "runs.folders" in res.stderr
    assert issubclass(ConfigError, FusionError) and not (tmp_path / "root").exists()
