"""Every file of tests/bad_inputs/configs/ fails its command with exit 2, one error line naming
the file and the key (and the line where the parser knows it), and writes nothing.

The commands are the ones that read each kind of file: ``fusionctl campaign`` (pipelines),
``fusionctl ingest`` (run.toml), ``fusionctl run --robot / --calibration / --config``
(robot models, calibrations, estimator configs), run.toml ``tool =`` then ``fusionctl run``
(tool descriptions), ``fusionctl simulate`` (simulate specs). The runs are made from the
clean robot log of tests/bad_inputs/readers/.
"""

from __future__ import annotations

import shutil
import tomllib
from pathlib import Path

from tests.support import TESTS

import pytest
from click.testing import CliRunner

from fusionctl.cli import cli

HERE = TESTS
CORPUS = HERE / "bad_inputs" / "configs"
CASES = tomllib.loads((CORPUS / "cases.toml").read_text())["case"]
ROBOT_LOG = HERE / "bad_inputs" / "readers" / "rtde_ok.csv"
RUN_TOML = 'path = "triangle"\nfeed_mm_s = 150.0\nrobot = "ur5e"\n[devices.robot]\nfile = "raw/rtde.csv"\nformat = "rtde"\n'


def listing(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


def make_run(folder: Path, run_toml: str = RUN_TOML) -> Path:
    (folder / "raw").mkdir(parents=True)
    shutil.copy(ROBOT_LOG, folder / "raw" / "rtde.csv")
    (folder / "run.toml").write_text(run_toml)
    return folder


@pytest.fixture(scope="module")
def ingested(tmp_path_factory) -> Path:
    run = make_run(tmp_path_factory.mktemp("ingested") / "run")
    res = CliRunner().invoke(cli, ["ingest", str(run)])
    assert res.exit_code == 0, res.output
    return run


def command(case: dict, tmp_path: Path, ingested: Path) -> tuple[list[str], Path, Path]:
    """(CLI arguments, the file the error must name, the folder that must stay as it was)."""
    src = CORPUS / case["file"]
    kind = case["kind"]
    if kind == "pipeline":
        f = shutil.copy(src, tmp_path / src.name)
        return ["campaign", str(f), "--root", str(tmp_path / "root")], Path(f), tmp_path
    if kind == "simulate":
        f = shutil.copy(src, tmp_path / src.name)
        return ["simulate", str(f), "--out", str(tmp_path / "out")], Path(f), tmp_path
    if kind == "run":
        run = make_run(tmp_path / "run", src.read_text())
        return ["ingest", str(run)], run / "run.toml", tmp_path
    # the others run an estimator on a copy of an ingested run
    run = tmp_path / "run"
    shutil.copytree(ingested, run)
    f = Path(shutil.copy(src, tmp_path / src.name))
    if kind == "robot":
        return ["run", str(run), "-e", "fk", "--robot", str(f)], f, tmp_path
    if kind == "calibration":
        return ["run", str(run), "-e", "fk", "--calibration", str(f)], f, tmp_path
    if kind == "estimator":
        return ["run", str(run), "-e", "fk", "-e", "rpd", "--config", str(f)], f, tmp_path
    if kind == "tool":
        (run / "run.toml").write_text(RUN_TOML.replace('robot = "ur5e"', f'robot = "ur5e"\ntool = "{f}"'))
        return ["run", str(run), "-e", "fk"], f, tmp_path
    raise AssertionError(f"unknown kind {kind!r}")


@pytest.fixture(scope="module")
def outcomes(tmp_path_factory, ingested) -> dict[str, tuple[object, Path, list[str], list[str]]]:
    """Each case run once: (result, the file to name, listing before, listing after)."""
    out = {}
    for case in CASES:
        args, named, folder = command(case, tmp_path_factory.mktemp("case"), ingested)
        before = listing(folder)
        res = CliRunner().invoke(cli, args)
        out[case["file"]] = (res, named, before, listing(folder))
    return out


IDS = [c["file"] for c in CASES]


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_bad_config_exits_2_with_one_error_and_writes_nothing(case, outcomes):
    res, _, before, after = outcomes[case["file"]]
    assert res.exception is None or isinstance(res.exception, SystemExit), repr(res.exception)
    assert res.exit_code == 2, res.output
    err = res.stderr
    # `fusionctl run` also lists the failed job above the error: at most two lines
    assert err.count("error:") == 1 and "Traceback" not in err and len(err.strip().splitlines()) <= 2, err
    assert after == before            # no --root, no --out, no estimates/, no temporary files


@pytest.mark.parametrize("case", [pytest.param(c, marks=pytest.mark.xfail(reason=c["xfail"], strict=True))
                                  if "xfail" in c else c for c in CASES], ids=IDS)
def test_bad_config_error_names_file_key_and_line(case, outcomes):
    res, named, _, _ = outcomes[case["file"]]
    err = res.stderr.strip().splitlines()[-1]
    assert str(named) in err, err
    if "key" in case:
        assert f"key '{case['key']}'" in err, err
    if "line" in case:
        assert f"line {case['line']}," in err or f"line {case['line']}:" in err, err
    assert case["message"] in err, err


def test_every_corpus_file_has_a_case():
    files = {p.name for p in CORPUS.glob("*.toml") if p.name != "cases.toml"}
    assert files == {c["file"] for c in CASES}
