"""The plugin API: Estimate validation, AlignedRun helpers, the lazy registry."""

from __future__ import annotations

import ast
import sys
import textwrap
from dataclasses import dataclass
from importlib.metadata import EntryPoint
from pathlib import Path

import numpy as np
import polars as pl
import pytest

import fusionctl
import fusionctl.estimators as est
import fusionctl.plugin as plugin
import fusionctl.registry as entry_point_registry
from fusionctl.campaign import plugins as campaign_plugins
from fusionctl.core import elastic
from fusionctl.core.filters import ekf
from fusionctl.errors import ConfigError, EstimatorError
from fusionctl.estimators import (
    AlignedRun, Estimate, Estimator, call_estimator, check_estimator_class, param, registry,
)
from fusionctl.plugin import API_VERSION, RunContext
from fusionctl.plugin import Estimator as PluginEstimator
from fusionctl.testing import check_estimator, load_registered, make_aligned_run, synthetic_run
from fusionctl_estimators.fk import FKEstimator


def _estimate(n=5, **kw):
    base = dict(t_ns=np.arange(n, dtype=np.int64) * 2_000_000 + 10**9,
                xyz=np.tile([0.4, 0.1, 0.3], (n, 1)))
    base.update(kw)
    return Estimate(**base)


# --- Estimate.validate ----------------------------------------------------------------------

def test_valid_estimate_round_trips_to_frame_with_cov_q_and_diagnostics():
    n = 4
    cov = np.array([[[4e-8, 1e-9, 0], [1e-9, 9e-8, 0], [0, 0, 1e-7]]] * n)
    diag = np.array([0.5, np.nan, 1.5, np.nan])
    e = _estimate(n, cov=cov, q=np.zeros((n, 6)), diagnostics={"nis_optical": diag},
                  info={"gated": np.int64(3), "backend": "numpy"})
    e.validate("demo")
    df = e.to_frame()
    assert df.columns[:4] == ["t_ns", "x", "y", "z"]
    assert df["t_ns"].dtype == pl.Int64
    assert df["cov_xy"].to_list() == [1e-9] * n
    assert df["cov_zz"].to_list() == [1e-7] * n
    assert df["q_5"].to_list() == [0.0] * n
    # NaN (absent) diagnostics are stored as null, values kept
    assert df["nis_optical"].to_list() == [0.5, None, 1.5, None]
    assert e.info == {"gated": 3, "backend": "numpy"}      # numpy scalar made JSON-ready


@pytest.mark.parametrize("change, message", [
    (dict(t_ns=np.array([0, 2, 2, 3, 4], dtype=np.int64)), "not strictly increasing at row 2"),
    (dict(t_ns=np.arange(5, dtype=float)), "integer nanoseconds"),
    (dict(xyz=np.zeros((5, 2))), "xyz must have shape (5, 3)"),
    (dict(q=np.zeros((5, 7))), "q must have shape (5, 6)"),
    (dict(cov=np.zeros((5, 3))), "cov must have shape (5, 3, 3)"),
    (dict(diagnostics={"nis": np.zeros(4)}), "diagnostic 'nis' must have shape (5,)"),
    (dict(diagnostics={"x": np.zeros(5)}), "must be lower_snake_case and not one of"),
    (dict(diagnostics={"nis": np.array([0, 1, np.inf, 0, 0])}), "diagnostic 'nis' is infinite at row 2"),
    (dict(info={"obj": object()}), "info is not JSON-serialisable"),
    (dict(info={"v": float("nan")}), "info is not JSON-serialisable"),
])
def test_malformed_estimates_are_refused_naming_the_plugin(change, message):
    with pytest.raises(EstimatorError) as exc:
        _estimate(**change).validate("myplug")
    assert "estimator 'myplug': returned a malformed estimate" in str(exc.value)
    assert message in str(exc.value)
    assert exc.value.exit_code == 1


def test_nan_position_is_refused_with_row_and_time():
    xyz = np.tile([0.4, 0.1, 0.3], (5, 1))
    xyz[3, 1] = np.nan
    with pytest.raises(EstimatorError) as exc:
        _estimate(xyz=xyz).validate("p")
    # row 3 is 3 * 2 ms after the first sample (at 1 s on the controller clock): seconds since the start
    assert "xyz is not finite (NaN or inf) at row 3" in str(exc.value)
    assert exc.value.time_s == pytest.approx(0.006)


def test_a_position_outside_the_workspace_is_refused_with_the_time_since_the_start():
    """1e200 m is finite, so the finiteness check passes it; scoring it overflowed (issue 14)."""
    xyz = np.tile([0.4, 0.1, 0.3], (5, 1))
    xyz[3] = [1e200, 0.0, 0.0]
    with pytest.raises(EstimatorError) as exc:
        _estimate(xyz=xyz).validate("p")
    msg = str(exc.value)
    # row 3 is 3 * 2 ms after the estimate's first sample (the start when none is given)
    assert msg.startswith("estimator 'p': returned a position 1e+200 m from the robot's base at 0.006 s "
                          "after the run's start (row 3), outside the plausible workspace of 10.00 m")
    with pytest.raises(EstimatorError, match=r"at 1\.006 s after the run's start \(row 3\)"):
        _estimate(xyz=xyz).validate("p", start_ns=0)
    xyz[3] = [0.0, 2.9, 0.0]
    _estimate(xyz=xyz).validate("p", workspace_m=3.0)           # inside: accepted
    with pytest.raises(EstimatorError, match="workspace of 2.50 m"):
        _estimate(xyz=xyz).validate("p", workspace_m=2.5)


def test_the_workspace_of_the_ur5e_is_three_reaches():
    from fusionctl.estimators import workspace_radius_m
    from fusionctl.robots import load_robot

    # UR5e DH (Universal Robots' published table): a = 0.425 + 0.3922 m, d = 0.1625 + 0.1333
    # + 0.0997 + 0.0996 m; no tool: 3 x 1.3123 m
    assert workspace_radius_m(load_robot("ur5e")) == pytest.approx(3 * 1.3123, abs=1e-9)


def test_covariance_must_be_symmetric_with_nonnegative_variances():
    cov = np.zeros((5, 3, 3))
    cov[:, 0, 1] = 1e-8
    with pytest.raises(EstimatorError, match="cov is not symmetric at row 0"):
        _estimate(cov=cov).validate("p")
    cov = np.zeros((5, 3, 3))
    cov[2, 1, 1] = -1e-9
    with pytest.raises(EstimatorError, match="negative variance at row 2"):
        _estimate(cov=cov).validate("p")


def test_empty_estimate_is_refused():
    with pytest.raises(EstimatorError, match="non-empty 1-D"):
        Estimate(t_ns=np.array([], dtype=np.int64), xyz=np.zeros((0, 3))).validate("p")


# --- AlignedRun -------------------------------------------------------------------------------

def _aligned(**streams):
    return AlignedRun(name="r1", root=Path("/runs/r1"), info=None, streams=streams)


def test_missing_stream_is_named_with_the_nearest():
    a = _aligned(robot=pl.DataFrame({"t_ns": [1, 2]}), optical=pl.DataFrame({"t_ns": [1]}))
    with pytest.raises(EstimatorError) as exc:
        a.stream("opticl")
    msg = str(exc.value)
    assert "run 'r1' has no aligned stream 'opticl' (has: optical, robot)" in msg
    assert "Did you mean 'optical'?" in msg
    assert msg.startswith("/runs/r1/aligned/opticl.parquet")


def test_columns_name_missing_column_and_nan_with_time():
    df = pl.DataFrame({"t_ns": [1_000_000_000, 1_002_000_000, 1_004_000_000],
                       "acc_x": [0.1, float("nan"), 0.3], "acc_y": [1.0, 2.0, None]})
    a = _aligned(imu=df)
    with pytest.raises(EstimatorError, match="no column 'acc_z'. Did you mean 'acc_y'"):
        a.columns("imu", ["acc_z"])
    with pytest.raises(EstimatorError) as exc:
        a.columns("imu", ["acc_x"])
    assert exc.value.column == "acc_x" and exc.value.time_s == pytest.approx(0.002)   # since the start (1 s)
    assert "NaN value in input stream 'imu' (row 1; t = seconds since the run's start)" in str(exc.value)
    with pytest.raises(EstimatorError) as exc:
        a.columns("imu", ["acc_y"])
    assert "null value" in str(exc.value) and exc.value.time_s == pytest.approx(0.004)
    with_robot = _aligned(imu=df, robot=pl.DataFrame({"t_ns": [500_000_000, 2_000_000_000]}))
    with pytest.raises(EstimatorError) as exc:
        with_robot.columns("imu", ["acc_x"])
    assert exc.value.time_s == pytest.approx(0.502)                 # the run starts with the robot stream
    np.testing.assert_array_equal(a.columns("imu", ["t_ns"])[:, 0], [1e9, 1.002e9, 1.004e9])


# --- class checks ------------------------------------------------------------------------------

class Good(Estimator):
    name = "good"
    version = "2.1"
    requires = ("robot",)

    @dataclass(frozen=True)
    class Config:
        gain: float = param(0.5, unit="1/s", doc="a gain")

    def run(self, aligned, robot, config):
        return _estimate()


def test_check_estimator_class_accepts_good_and_names_each_defect():
    check_estimator_class(Good, "good")
    with pytest.raises(EstimatorError, match="has name 'good', expected the entry-point name 'other'"):
        check_estimator_class(Good, "other")

    class NoRun(Good):
        run = Estimator.run
    with pytest.raises(EstimatorError, match="does not implement run"):
        check_estimator_class(NoRun, "good")

    class NoDefault(Good):
        @dataclass(frozen=True)
        class Config:
            gain: float
    with pytest.raises(EstimatorError, match="config field 'gain' has no default"):
        check_estimator_class(NoDefault, "good")

    class BadRequires(Good):
        requires = ["robot"]
    with pytest.raises(EstimatorError, match="'requires' must be a tuple"):
        check_estimator_class(BadRequires, "good")
    with pytest.raises(EstimatorError, match="must load a class"):
        check_estimator_class(lambda: None, "good")


def test_param_refuses_mutable_defaults():
    with pytest.raises(TypeError, match="immutable"):
        param([1, 2])


# --- registry ------------------------------------------------------------------------------------

@pytest.fixture
def plugin_dir(tmp_path, monkeypatch):
    """A folder on sys.path with plugin modules: one good, one that imports a missing package."""
    (tmp_path / "lazy_plugin_ok.py").write_text(textwrap.dedent('''
        from dataclasses import dataclass
        import numpy as np
        from fusionctl.estimators import Estimate, Estimator, param
        IMPORTED = True
        class Fixed(Estimator):
            """A fixed point.

            More text."""
            name = "fixed"
            version = "0.3"
            requires = ("robot",)
            @dataclass(frozen=True)
            class Config:
                x_m: float = param(0.5, unit="m", doc="x of the point")
            def run(self, aligned, robot, config):
                t = aligned.t_ns("robot")
                return Estimate(t_ns=t, xyz=np.tile([config.x_m, 0.0, 0.0], (t.shape[0], 1)))
    '''))
    (tmp_path / "lazy_plugin_broken.py").write_text("import numpy_does_not_exist_xyz\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    yield tmp_path
    for mod in ("lazy_plugin_ok", "lazy_plugin_broken"):
        sys.modules.pop(mod, None)


def _ep(name, value):
    return EntryPoint(name=name, value=value, group="fusionctl.estimators")


def test_registry_is_lazy_and_lists_broken_plugins_with_their_error(plugin_dir):
    reg = registry(entry_points=[_ep("fixed", "lazy_plugin_ok:Fixed"),
                                 _ep("needsdep", "lazy_plugin_broken:X"),
                                 _ep("typo", "lazy_plugin_ok:Fixd")])
    assert reg.names() == ["fixed", "needsdep", "typo"]
    assert "lazy_plugin_ok" not in sys.modules            # nothing imported yet
    cls = reg.load("fixed")
    assert sys.modules["lazy_plugin_ok"].IMPORTED and cls.name == "fixed"
    with pytest.raises(EstimatorError) as exc:
        reg.load("needsdep")
    assert str(exc.value) == ("estimator 'needsdep': cannot be imported from lazy_plugin_broken:X: "
                              "ModuleNotFoundError: No module named 'numpy_does_not_exist_xyz'")
    desc = {d["name"]: d for d in reg.describe()}
    assert desc["fixed"]["status"] == "ok"
    assert desc["fixed"]["summary"] == "A fixed point."
    assert desc["fixed"]["config"] == [{"name": "x_m", "type": "float", "default": 0.5,
                                        "unit": "m", "doc": "x of the point"}]
    assert desc["needsdep"]["status"] == "broken"
    assert "AttributeError" in desc["typo"]["error"] and "Fixd" in desc["typo"]["error"]


def test_unknown_estimator_is_a_config_error_with_suggestion(plugin_dir):
    reg = registry(entry_points=[_ep("fixed", "lazy_plugin_ok:Fixed")])
    with pytest.raises(ConfigError) as exc:
        reg.load("fixd")
    assert exc.value.exit_code == 2
    assert str(exc.value) == "unknown estimator 'fixd'; valid choices: fixed. Did you mean 'fixed'?"


def test_same_name_from_two_packages_is_broken_not_silently_shadowed(plugin_dir):
    class Dist:
        def __init__(self, name):
            self.metadata = {"Name": name}
            self.version = "1.0"

    class EP:
        def __init__(self, value, dist):
            self.name, self.value, self.dist = "fixed", value, Dist(dist)

        def load(self):
            raise AssertionError("a conflicting name must not be imported")

    reg = registry(entry_points=[EP("lazy_plugin_ok:Fixed", "pkg-a"), EP("other:Fixed", "pkg-b")])
    info = reg.info("fixed")
    assert not info.ok
    assert info.error == "registered twice: by 'pkg-a' and 'pkg-b'; uninstall one of them"


def test_config_merges_values_and_names_bad_keys(plugin_dir):
    reg = registry(entry_points=[_ep("fixed", "lazy_plugin_ok:Fixed")])
    assert reg.config("fixed").x_m == 0.5
    assert reg.config("fixed", {"x_m": 2}).x_m == 2.0            # int accepted as float
    with pytest.raises(ConfigError) as exc:
        reg.config("fixed", {"xm": 1.0})
    assert exc.value.key == "xm" and "Did you mean 'x_m'?" in str(exc.value)
    with pytest.raises(ConfigError, match="expected a number, got 'a'"):
        reg.config("fixed", {"x_m": "a"})


def test_registry_add_registers_a_class_in_process():
    reg = registry(entry_points=[])
    reg.add(Good, package="tests")
    assert reg.load("good") is Good
    assert reg.describe()[0]["package"] == "tests"


def test_installed_registry_has_the_builtins():
    reg = registry()
    assert {"rpd", "fk", "complementary", "ekf"} <= set(reg.names())
    for name in ("rpd", "fk", "complementary"):
        info = reg.info(name)
        assert info.ok, info.error
        assert info.package == "fusionctl"


# --- plugin API 2: fusionctl.plugin, RunContext, the API-1 compatibility path ----------------------

def _context(config, *, plugin="good2", sink=None, start_ns=10**9):
    robot_df = pl.DataFrame({"t_ns": np.arange(5, dtype=np.int64) * 2_000_000 + 10**9})
    extra = {} if sink is None else {"warning_sink": sink}
    return RunContext(aligned=_aligned(robot=robot_df), robot=None, config=config, plugin=plugin,
                      start_ns=start_ns, **extra)


def test_an_api_2_plugin_gets_one_run_context_and_can_warn():
    @dataclass(frozen=True)
    class GainConfig:
        gain: float = param(0.5, unit="1/s", doc="a gain")

    class Good2(PluginEstimator[GainConfig]):
        name = "good2"
        version = "1"
        requires = ("robot",)
        Config = GainConfig

        def run(self, ctx: RunContext[GainConfig]) -> Estimate:
            ctx.warn(f"gain {ctx.config.gain} on {ctx.run_name}, {ctx.seconds(ctx.start_ns + 2 * 10**9)} s")
            return _estimate()

    assert API_VERSION == 2 and Good2.api_version == 2
    check_estimator_class(Good2, "good2")
    said = []
    est = call_estimator(Good2, _context(GainConfig(gain=2.0), sink=said.append))
    assert isinstance(est, Estimate)
    assert said == ["warning: r1: estimator 'good2': gain 2.0 on r1, 2.0 s"]


def test_warn_reaches_stderr_by_default(capsys):
    _context(None).warn("the optical stream is short")
    assert capsys.readouterr().err == "warning: r1: estimator 'good2': the optical stream is short\n"


def test_an_api_1_plugin_still_runs_with_one_deprecation_warning_naming_it(capsys):

    class Old(Good):        # run(self, aligned, robot, config), no api_version
        pass

    seen = []

    def run(self, aligned, robot, config):
        seen.append((aligned.name, robot, config.gain))
        return _estimate()

    Old.run = run
    for _ in range(2):
        assert isinstance(call_estimator(Old, _context(Old.Config(gain=0.25), plugin="good")), Estimate)
    assert seen == [("r1", None, 0.25)] * 2
    err = capsys.readouterr().err
    assert err.count("deprecated plugin API 1") == 1, err         # once per class and process
    assert "estimator 'good'" in err and f"{Old.__module__}.{Old.__qualname__}" in err
    assert "subclass fusionctl.plugin.Estimator and implement run(self, ctx)" in err


def test_the_api_version_and_run_signature_are_checked():
    class Future(Good):
        api_version = 3
    with pytest.raises(EstimatorError, match="written for plugin API 3; this fusionctl provides API 2"):
        check_estimator_class(Future, "good")

    class OldSignature(PluginEstimator):
        name = "good"
        version = "1"

        def run(self, aligned, robot, config):
            return _estimate()
    with pytest.raises(EstimatorError, match=r"run must take one argument besides self: run\(self, ctx"):
        check_estimator_class(OldSignature, "good")

    class NoRun2(PluginEstimator):
        name = "good"
        version = "1"
    with pytest.raises(EstimatorError, match=r"does not implement run\(ctx\)"):
        check_estimator_class(NoRun2, "good")


def test_the_plugin_surface_re_exports_the_maths_lazily():
    assert plugin.run_ekf is ekf.run_ekf and plugin.elastic is elastic
    for name in plugin.__all__:
        assert getattr(plugin, name) is not None, name
    assert set(plugin.__all__) <= set(dir(plugin))
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        plugin.nope


# --- fusionctl.testing: the plugin authors' hand-made run and check --------------------------------

def test_make_aligned_run_has_the_three_streams_at_their_rates_and_exact_signals():
    run = synthetic_run(duration_s=1.0)
    aligned = run.aligned
    assert sorted(aligned.streams) == ["imu", "optical", "robot"]
    for stream, hz in (("robot", 500), ("optical", 490), ("imu", 100)):
        dt = np.diff(aligned.t_ns(stream)) * 1e-9
        np.testing.assert_allclose(dt, 1 / hz, atol=2e-9)
    tcp = aligned.columns("robot", ("actual_TCP_pose_0", "actual_TCP_pose_1", "actual_TCP_pose_2"))
    np.testing.assert_allclose(tcp, run.truth.tcp, atol=0)
    q = aligned.columns("robot", [f"actual_q_{i}" for i in range(6)])
    np.testing.assert_allclose(run.robot.kinematics.positions(q, "tool"), run.truth.tcp, atol=1e-12)


def test_make_aligned_run_takes_a_subset_of_streams_and_refuses_unknown_ones():
    assert sorted(make_aligned_run(duration_s=0.2, streams=("robot",)).streams) == ["robot"]
    with pytest.raises(ValueError, match="unknown stream"):
        make_aligned_run(streams=("robot", "tracker"))


def test_check_estimator_passes_the_builtin_fk_within_a_nanometre():
    est = check_estimator(FKEstimator, max_error_m=1e-9)
    assert isinstance(est, Estimate) and est.quat is not None


def test_check_estimator_says_what_is_wrong():

    @dataclass(frozen=True)
    class Cfg:
        gain: float = param(0.5, unit="1/s", doc="a gain")

    class Fine(PluginEstimator[Cfg]):
        """Returns the controller's TCP plus an offset of ``gain`` mm on x."""

        name = "fine"
        version = "1"
        requires = ("robot",)
        Config = Cfg

        def run(self, ctx):
            xyz = ctx.aligned.columns("robot", ("actual_TCP_pose_0", "actual_TCP_pose_1", "actual_TCP_pose_2"))
            return Estimate(t_ns=ctx.aligned.t_ns("robot"), xyz=xyz + [ctx.config.gain * 1e-3, 0, 0])

    check_estimator(Fine, {"gain": 0.0}, max_error_m=1e-12)
    with pytest.raises(AssertionError, match=r"0.0005 m from the truth, more than max_error_m = 0.0001"):
        check_estimator(Fine, max_error_m=1e-4)
    with pytest.raises(AssertionError, match="cannot be built.*unknown key"):
        check_estimator(Fine, {"gian": 1.0})

    class NeedsTracker(Fine):
        """Needs the tracker."""
        name = "needs-tracker"
        requires = ("robot", "tracker")
    with pytest.raises(AssertionError, match="requires stream.s. tracker, which the synthetic run does not have"):
        check_estimator(NeedsTracker)

    class Nan(Fine):
        """Returns NaN."""
        name = "nan"

        def run(self, ctx):
            est = super().run(ctx)
            est.xyz[3, 1] = np.nan
            return est
    with pytest.raises(AssertionError, match=r"check_estimator\(.*Nan'\): .*not finite .* at row 3"):
        check_estimator(Nan)

    @dataclass(frozen=True)
    class Undocumented:
        gain: float = 0.5

    class NoDoc(Fine):
        """No doc on its option."""
        name = "no-doc"
        Config = Undocumented
    with pytest.raises(AssertionError, match="config field 'gain' has no doc"):
        check_estimator(NoDoc)
    with pytest.raises(AssertionError, match="name 'Bad Name' must be lower-case letters and digits"):
        check_estimator(type("Renamed", (Fine,), {"name": "Bad Name"}))
    with pytest.raises(AssertionError, match="'version' must be a non-empty string"):
        check_estimator(type("NoVersion", (Fine,), {"version": ""}))


def test_load_registered_returns_the_class_or_says_why_not(plugin_dir, monkeypatch):
    monkeypatch.setattr(est, "_installed_entry_points",
                        lambda: [_ep("fixed", "lazy_plugin_ok:Fixed"), _ep("needsdep", "lazy_plugin_broken:X")])
    assert load_registered("fixed").name == "fixed"
    with pytest.raises(AssertionError, match="'needsdep' is registered but broken: cannot be imported"):
        load_registered("needsdep")
    with pytest.raises(AssertionError, match=r"no estimator 'nope' is registered \(installed: fixed, needsdep\)"):
        load_registered("nope")


# --- the entry-point group is read through fusionctl.registry only ---------------------------------

def test_the_registry_and_the_campaign_read_the_group_through_fusionctl_registry(plugin_dir, monkeypatch):
    seen = []

    def fake(group):
        seen.append(group)
        return (_ep("fixed", "lazy_plugin_ok:Fixed"), _ep("twice", "lazy_plugin_ok:Fixed"),
                _ep("twice", "lazy_plugin_broken:X"))

    monkeypatch.setattr(entry_point_registry, "entry_points", fake)
    reg = registry()
    assert reg.names() == ["fixed", "twice"] and "lazy_plugin_ok" not in sys.modules   # still lazy
    assert "registered twice" in reg.info("twice").error
    assert campaign_plugins.plugin_names() == ["fixed", "twice"]
    assert seen == ["fusionctl.estimators", "fusionctl.estimators"]


def reads_entry_points(source: str) -> bool:
    """Does ``source`` call importlib.metadata's entry_points (under any import form)?"""
    tree = ast.parse(source)
    functions, modules = set(), set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module == "importlib.metadata":
            functions |= {a.asname or a.name for a in node.names if a.name == "entry_points"}
        elif isinstance(node, ast.ImportFrom) and node.module == "importlib":
            modules |= {a.asname or a.name for a in node.names if a.name == "metadata"}
        elif isinstance(node, ast.Import):
            modules |= {a.asname or a.name for a in node.names if a.name == "importlib.metadata"}
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            f = node.func
            if isinstance(f, ast.Name) and f.id in functions:
                return True
            if isinstance(f, ast.Attribute) and f.attr == "entry_points" and ast.unparse(f.value) in modules:
                return True
    return False


def test_the_entry_point_check_sees_every_import_form():
    assert reads_entry_points("from importlib.metadata import entry_points as e\ne(group='x')")
    assert reads_entry_points("import importlib.metadata\nimportlib.metadata.entry_points()")
    assert reads_entry_points("from importlib import metadata as md\nmd.entry_points()")
    assert not reads_entry_points("from fusionctl import registry\nregistry.entry_points('x')")


def test_no_module_but_fusionctl_registry_reads_entry_points():
    root = Path(fusionctl.__file__).parent
    readers = [p.relative_to(root).as_posix() for p in sorted(root.rglob("*.py"))
               if reads_entry_points(p.read_text(encoding="utf-8"))]
    assert readers == ["registry.py"], readers
