"""`fusionctl plugins` and a real third-party plugin: examples/fusionctl-example-estimator."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from importlib.metadata import EntryPoint
from pathlib import Path

import numpy as np
import pytest
from tests.support.slow import slow_setup
from tests.support.aligned_run import SERVO_LAG_S, make_run
from click.testing import CliRunner

import fusionctl.estimators as est
from fusionctl import registry as entry_point_registry
from fusionctl.cli import cli
from fusionctl.io.parquet import read_table
from fusionctl_estimators.complementary import ComplementaryEstimator
from fusionctl_estimators.fk import FKEstimator

EXAMPLE = Path(__file__).parents[2] / "examples" / "fusionctl-example-estimator"


def _invoke(*args):
    return CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False)


def test_plugins_lists_builtins_with_package_version_and_config():
    res = _invoke("plugins")
    assert res.exit_code == 0
    lines = res.stdout.splitlines()
    assert "rpd 1.0  (fusionctl)  requires: robot" in lines
    assert f"fk {FKEstimator.version}  (fusionctl)  requires: robot" in lines
    assert any(line.startswith(f"complementary {ComplementaryEstimator.version}  (fusionctl)") for line in lines)
    assert ("    crossover_hz_optical: float = 1.0 [Hz]  position crossover: FK below, integrated "
            "fused velocity above") in lines


def test_plugins_json_describes_every_field():
    res = _invoke("plugins", "--json")
    assert res.exit_code == 0
    entries = {e["name"]: e for e in json.loads(res.stdout)}
    comp = entries["complementary"]
    assert comp["status"] == "ok" and comp["package"] == "fusionctl" and comp["version"] == ComplementaryEstimator.version
    assert comp["entry_point"] == "fusionctl_estimators.complementary:ComplementaryEstimator"
    fields = {f["name"]: f for f in comp["config"]}
    assert fields["crossover_hz_imu"] == {"name": "crossover_hz_imu", "type": "float", "default": 10.0,
                                          "unit": "Hz", "doc": fields["crossover_hz_imu"]["doc"]}
    assert fields["use_imu"]["type"] == "bool" and fields["use_imu"]["default"] is True
    assert entries["fk"]["config"][0]["default"] is None
    # the EKF is another engineer's: whatever its state it is listed, ok or broken with a reason
    assert entries["ekf"]["status"] == "ok" or entries["ekf"]["error"]


def test_broken_plugins_are_listed_with_the_reason_not_fatal(monkeypatch, tmp_path):
    (tmp_path / "plugins_cli_broken.py").write_text("raise RuntimeError('licence server unreachable')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    real = list(est._installed_entry_points())
    monkeypatch.setattr(est, "_installed_entry_points", lambda: real + [
        EntryPoint("gone", "no_such_module_xyz:Est", est.GROUP),
        EntryPoint("crashy", "plugins_cli_broken:Est", est.GROUP)])
    res = _invoke("plugins")
    sys.modules.pop("plugins_cli_broken", None)
    assert res.exit_code == 0
    out = res.stdout
    assert "gone  BROKEN  (no_such_module_xyz:Est)" in out
    assert "cannot be imported from no_such_module_xyz:Est: ModuleNotFoundError: No module named 'no_such_module_xyz'" in out
    assert "RuntimeError: licence server unreachable" in out
    assert "rpd 1.0  (fusionctl)" in out                     # the others are unaffected


@pytest.fixture(scope="module")
@slow_setup
def installed_example(tmp_path_factory):
    """pip-install the example package (no deps, no build isolation) into a private target dir."""
    tmp = tmp_path_factory.mktemp("example")
    src = tmp / "src"
    shutil.copytree(EXAMPLE, src)                   # keep build/ and egg-info out of the repo
    target = tmp / "site"
    proc = subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps",
                           "--no-build-isolation", "--no-index", "--target", str(target), str(src)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert (target / "fusionctl_example_estimator").is_dir()
    return target


def test_example_package_registers_and_runs_end_to_end(installed_example, monkeypatch, tmp_path):
    monkeypatch.syspath_prepend(str(installed_example))
    entry_point_registry.refresh()       # the registry caches the look-up: installed mid-process
    try:
        res = _invoke("plugins", "--json")
        target = {e["name"]: e for e in json.loads(res.stdout)}["target"]
        assert target["status"] == "ok"
        assert target["package"] == "fusionctl-example-estimator" and target["package_version"] == "0.1.0"
        assert target["config"] == [{"name": "lag_s", "type": "float", "default": 0.0, "unit": "s",
                                     "doc": "servo lag: the TCP at t follows the command of t - lag_s"}]

        root = tmp_path / "run"
        truth = make_run(root, duration_s=1.0, streams=("robot",))
        res = _invoke("run", root, "-e", "target", "--set", f"lag_s={SERVO_LAG_S}")
        assert res.exit_code == 0, res.stderr
        assert "deprecated" not in res.stderr          # the example is written for plugin API 2
        df, meta = read_table(root / "estimates" / "target.parquet", schema="estimate")
        assert meta["estimator"]["package"] == "fusionctl-example-estimator"
        assert meta["estimator"]["config"] == {"lag_s": SERVO_LAG_S}
        # the command of t - lag is the motion at t: the delayed command reproduces the TCP
        # (after the first lag, and up to linear interpolation between 2 ms samples)
        xyz = df.select("x", "y", "z").to_numpy()
        assert np.abs(xyz[3:] - truth.tcp[3:]).max() < 1e-9
        # undelayed, it leads the motion by the lag: |error| = TCP speed x 4 ms (first order)
        _invoke("run", root, "-e", "target", "--label", "target-0")
        lead = read_table(root / "estimates" / "target-0.parquet")[0].select("x", "y", "z").to_numpy()
        speed = np.linalg.norm(np.gradient(truth.tcp, 0.002, axis=0), axis=1)
        inner = slice(50, -5)
        np.testing.assert_allclose(np.linalg.norm(lead - truth.tcp, axis=1)[inner],
                                   speed[inner] * SERVO_LAG_S, rtol=0.02, atol=1e-8)
        res = _invoke("run", root, "-e", "target", "--set", "lag_s=-1", "--label", "neg")
        assert res.exit_code == 2 and "key 'lag_s'" in res.stderr and "must not be negative" in res.stderr
    finally:
        sys.modules.pop("fusionctl_example_estimator", None)
        entry_point_registry.refresh()


LEGACY_PLUGIN = """
from dataclasses import dataclass
from fusionctl.estimators import Estimate, Estimator, param

class Legacy(Estimator):
    \"\"\"An API-1 plugin: run(self, aligned, robot, config), no api_version.\"\"\"
    name = "legacy"
    version = "1"
    requires = ("robot",)

    @dataclass(frozen=True)
    class Config:
        dz_m: float = param(0.001, unit="m", doc="offset along base z")

    def run(self, aligned, robot, config):
        xyz = aligned.columns("robot", ("actual_TCP_pose_0", "actual_TCP_pose_1", "actual_TCP_pose_2"))
        return Estimate(t_ns=aligned.t_ns("robot"), xyz=xyz + [0.0, 0.0, config.dz_m])
"""


def test_an_api_1_plugin_runs_with_one_deprecation_warning_naming_it(monkeypatch, tmp_path):
    (tmp_path / "plugins_cli_legacy.py").write_text(LEGACY_PLUGIN)
    monkeypatch.syspath_prepend(str(tmp_path))
    real = list(est._installed_entry_points())
    monkeypatch.setattr(est, "_installed_entry_points",
                        lambda: real + [EntryPoint("legacy", "plugins_cli_legacy:Legacy", est.GROUP)])
    root = tmp_path / "run"
    truth = make_run(root, duration_s=0.4, streams=("robot",))
    try:
        # twice in one process: one warning
        res = _invoke("run", root, "-e", "legacy", "-e", "legacy", "--label", "a", "--label", "b")
    finally:
        sys.modules.pop("plugins_cli_legacy", None)
    assert res.exit_code == 0, res.stderr
    assert res.stderr.count("deprecated plugin API 1") == 1, res.stderr
    assert "estimator 'legacy' (plugins_cli_legacy.Legacy)" in res.stderr
    assert "subclass fusionctl.plugin.Estimator and implement run(self, ctx)" in res.stderr
    for label in ("a", "b"):
        xyz = read_table(root / "estimates" / f"{label}.parquet")[0].select("x", "y", "z").to_numpy()
        np.testing.assert_allclose(xyz - truth.tcp, np.tile([0.0, 0.0, 0.001], (len(xyz), 1)), atol=1e-15)


# --- raw-format plugins (entry-point group fusionctl.formats) -----------------------------------

def _doc_format_example():
    """The raw-format plugin of docs/plugins.md, executed as written."""
    import re
    import types

    text = (Path(__file__).parents[2] / "docs" / "plugins.md").read_text()
    section = text[text.index("## A raw-format plugin"):]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    module = types.ModuleType("my_package_daq")
    sys.modules[module.__name__] = module          # dataclasses look their module up
    try:
        exec(compile(code, "docs/plugins.md", "exec"), module.__dict__)
    finally:
        del sys.modules[module.__name__]
    return module


class _EntryPoint:
    def __init__(self, name, obj):
        self.name, self.value, self.dist, self._obj = name, f"my_package.daq:{name}", None, obj

    def load(self):
        return self._obj


def test_plugins_formats_lists_the_built_in_readers():
    res = CliRunner().invoke(cli, ["plugins", "--formats", "--json"])
    assert res.exit_code == 0, res.output
    listed = {e["name"]: e for e in json.loads(res.output)}
    assert set(listed) == {"rtde", "xsens", "optical-daq", "tracker-csv", "tracker-points", "rosbag",
                           "ipa-poses", "pose-csv"}
    assert listed["rosbag"]["kinds"] == ["robot", "imu", "tracker"] and listed["rtde"]["priority"] == 10


def test_the_documented_format_plugin_registers_detects_and_reads(tmp_path, monkeypatch):
    from fusionctl import registry
    from fusionctl.errors import ConfigError
    from fusionctl.io import detect

    example = _doc_format_example()
    installed = registry.entry_points(registry.FORMATS)
    monkeypatch.setattr(registry, "entry_points", lambda group: (
        installed + (_EntryPoint("my-daq", example.FORMAT), _EntryPoint("half-done", None))
        if group == registry.FORMATS else ()))
    res = CliRunner().invoke(cli, ["plugins", "--formats"])
    assert res.exit_code == 0 and "my-daq  kinds: optical  priority 100" in res.output, res.output
    assert "half-done  BROKEN" in res.output

    log = tmp_path / "daq.csv"
    log.write_text("t_s,v\n0.0,1.5\n0.002,2.5\n")
    assert detect.detect(log) == "my-daq"
    stream = detect.read(log, "optical", "my-daq", {"scale": 2.0})
    assert stream.table["t_ns"].to_list() == [0, 2_000_000] and stream.table["velocity_0"].to_list() == [3.0, 5.0]
    with pytest.raises(ConfigError, match="must be positive"):
        detect.check_options("my-daq", "optical", {"scale": 0.0}, file="run.toml")
