"""`fusionctl plugin new NAME`: the scaffolded package installs, registers and passes its own test."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from tests.support.processes import child_env
from click.testing import CliRunner

from fusionctl.cli import cli


def _new(*args):
    return CliRunner().invoke(cli, ["plugin", "new", *map(str, args)])


@pytest.mark.slow
def test_scaffolded_plugin_installs_registers_and_passes_its_test(tmp_path):
    res = _new("smooth-fk", "--out", tmp_path, "--json")
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    pkg = tmp_path / "fusionctl-smooth-fk"
    assert doc["path"] == str(pkg)
    assert doc["files"] == ["README.md", "fusionctl_smooth_fk/__init__.py", "fusionctl_smooth_fk/estimator.py",
                            "pyproject.toml", "tests/test_estimator.py"]
    assert 'smooth-fk = "fusionctl_smooth_fk.estimator:SmoothFkEstimator"' in (pkg / "pyproject.toml").read_text()
    site = tmp_path / "site"
    proc = subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation",
                           "--no-index", "--target", str(site), str(pkg)], capture_output=True, text=True,
                          timeout=180)
    assert proc.returncode == 0, proc.stderr
    env = child_env()
    env["PYTHONPATH"] = os.pathsep.join([str(site), env["PYTHONPATH"]])
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(pkg / "tests")],
                          capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "3 passed" in proc.stdout
    proc = subprocess.run([sys.executable, "-c", "from fusionctl.cli import main; main()", "plugins", "--json"],
                          capture_output=True, text=True, env=env, timeout=120)
    entry = {e["name"]: e for e in json.loads(proc.stdout)}["smooth-fk"]
    assert entry["status"] == "ok" and entry["package"] == "fusionctl-smooth-fk"
    assert entry["config"][0]["name"] == "z_offset_m" and entry["config"][0]["unit"] == "m"


def test_plugin_new_refuses_bad_names_and_existing_folders(tmp_path):
    res = _new("Smooth_FK", "--out", tmp_path)
    assert res.exit_code == 2 and "lower-case" in res.stderr
    assert _new("ok", "--out", tmp_path).exit_code == 0
    res = _new("ok", "--out", tmp_path)
    assert res.exit_code == 2 and "exists" in res.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fusionctl-ok"]    # nothing half-written
