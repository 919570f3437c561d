"""The compiled EKF's numba cache lives in a per-user folder, never inside the package, and
child processes import the fusionctl under test whatever their sys.path holds."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from tests.support.processes import child_env

import fusionctl

PACKAGE = Path(fusionctl.__file__).resolve().parent
COMPILE = "from fusionctl.core.filters import ekf_compiled as c; c.jerk_blocks(0.002); print(c.compiled_cache_dir())"


def _numba_files(folder: Path) -> set[Path]:
    return {p for p in folder.rglob("*") if p.suffix in (".nbi", ".nbc")}


def _compile_in_child(**env: str) -> subprocess.CompletedProcess:
    base = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    return subprocess.run([sys.executable, "-c", COMPILE], env=child_env(base, **env),
                          capture_output=True, text=True, timeout=300)


@pytest.mark.slow
def test_the_compiled_cache_goes_to_the_user_cache_folder_not_the_package(tmp_path):
    before = _numba_files(PACKAGE)
    res = _compile_in_child(XDG_CACHE_HOME=str(tmp_path / "xdg"))
    assert res.returncode == 0, res.stderr
    assert Path(res.stdout.strip()) == tmp_path / "xdg" / "fusionctl" / "numba"
    cached = _numba_files(tmp_path / "xdg")
    assert any(p.name.startswith("ekf_compiled.jerk_blocks") and p.suffix == ".nbi" for p in cached)
    assert _numba_files(PACKAGE) == before, "numba wrote its cache inside the installed package"


@pytest.mark.slow
def test_an_explicit_numba_cache_dir_is_respected(tmp_path):
    res = _compile_in_child(XDG_CACHE_HOME=str(tmp_path / "xdg"), NUMBA_CACHE_DIR=str(tmp_path / "mine"))
    assert res.returncode == 0, res.stderr
    assert Path(res.stdout.strip()) == tmp_path / "mine"
    assert _numba_files(tmp_path / "mine") and not (tmp_path / "xdg").exists()


def test_a_stale_package_folder_on_the_path_does_not_shadow_the_code_under_test(tmp_path):
    """What an uninstall that left numba's files behind looked like: a package folder with
    no __init__.py, ahead of the editable install on sys.path."""
    stale = tmp_path / "site-packages"
    (stale / "fusionctl" / "core" / "filters" / "__pycache__").mkdir(parents=True)
    (stale / "fusionctl" / "core" / "filters" / "__pycache__" / "ekf_compiled.jerk_blocks-27.py311.nbi").write_bytes(b"")
    probe = [sys.executable, "-c", "from fusionctl import __version__; import fusionctl; print(fusionctl.__file__)"]
    shadowed = subprocess.run(probe, env=dict(os.environ, PYTHONPATH=str(stale)), capture_output=True, text=True,
                              cwd=tmp_path, timeout=60)
    assert shadowed.returncode != 0 and "__version__" in shadowed.stderr     # the failure child_env prevents
    fixed = subprocess.run(probe, env=child_env(PYTHONPATH=str(stale)), capture_output=True, text=True,
                           cwd=tmp_path, timeout=60)
    assert fixed.returncode == 0, fixed.stderr
    assert Path(fixed.stdout.strip()).resolve() == PACKAGE / "__init__.py"
