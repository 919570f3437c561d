"""The truth apart (issue 15, item 3): a simulated run's run.toml carries no physics, its truth
and simulation config live in truth/, and nothing but scoring opens that folder.

Two checks: a static one (no module on an estimator, calibration, registration, ingest or
noise path names the truth) and a runtime one (ingest, every built-in estimator, calibrate
and the registration run with every opening of truth/ refused and its files replaced by
garbage, and give the same results as with the truth in place)."""

from __future__ import annotations

import ast
import builtins
import io
import json
import shutil
import tomllib
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from tests.support.slow import slow_setup
from click.testing import CliRunner

from fusionctl.cli import cli
from fusionctl.errors import FusionError
from fusionctl.rundir import RunDir, read_run_toml, write_run_toml
from fusionctl.sim import simulate_campaign, single_path_spec

ROOT = Path(__file__).resolve().parents[2]
PKG = ROOT / "fusionctl"
# every code path that is not scoring: it may not name the truth, the simulator or its parameters
NOT_SCORING = [*sorted((ROOT / "plugins" / "fusionctl_estimators").glob("*.py")),
               PKG / "estimators.py", PKG / "plugin.py", PKG / "stages" / "estimate.py", PKG / "stages" / "ingest.py",
               PKG / "stages" / "noise.py", PKG / "core" / "registration.py", PKG / "core" / "identification.py",
               PKG / "core" / "calibration_parameters.py",
               PKG / "core" / "elastic.py", PKG / "core" / "ik.py",
               # ekf_synthetic.py makes test data with its own truth: not a path estimators run on
               *sorted(p for p in (PKG / "core" / "filters").glob("*.py") if p.name != "ekf_synthetic.py"),
               *sorted((PKG / "io").glob("*.py"))]
FORBIDDEN_NAMES = {"truth", "truth_dir", "simulation_toml", "truth_meta", "true_robot", "TRUTH_DIR", "LEGACY_TRUTH"}
FORBIDDEN_TEXT = ("truth.parquet", "simulation.toml", "fusionctl.sim")


def _names(tree: ast.AST) -> set[str]:
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute):
            out.add(node.attr)
        elif isinstance(node, ast.Name):
            out.add(node.id)
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            out |= {a.name for a in node.names} | {getattr(node, "module", None) or ""}
    return out


def _code_strings(tree: ast.AST) -> list[str]:
    """String constants that are not docstrings."""
    docs = {id(n.body[0].value) for n in ast.walk(tree)
            if isinstance(n, (ast.Module, ast.FunctionDef, ast.ClassDef, ast.AsyncFunctionDef))
            and n.body and isinstance(n.body[0], ast.Expr) and isinstance(n.body[0].value, ast.Constant)}
    return [n.value for n in ast.walk(tree) if isinstance(n, ast.Constant) and isinstance(n.value, str)
            and id(n) not in docs]


@pytest.mark.parametrize("module", NOT_SCORING, ids=lambda p: str(p.relative_to(ROOT)))
def test_no_estimator_calibration_or_registration_module_names_the_truth(module):
    tree = ast.parse(module.read_text(encoding="utf-8"))
    names = _names(tree)
    assert not (names & FORBIDDEN_NAMES), sorted(names & FORBIDDEN_NAMES)
    assert not any(n.startswith("fusionctl.sim") for n in names)
    for text in _code_strings(tree):
        assert not any(f in text for f in FORBIDDEN_TEXT), text


def test_calibrate_fits_without_the_truth():
    """calibrate.py may score on held-out runs (validation), but its fit loads no truth."""
    src = (PKG / "stages" / "calibrate.py").read_text(encoding="utf-8")
    tree = ast.parse(src)
    calls = [n for n in ast.walk(tree) if isinstance(n, ast.Call) and getattr(n.func, "id", "") == "load_inputs"]
    fits = [c for c in calls if not any(isinstance(p, ast.FunctionDef) and p.name == "validate_calibration"
                                        and p.lineno <= c.lineno <= p.end_lineno for p in ast.walk(tree))]
    assert fits, "calibrate.py no longer calls load_inputs: update this test"
    for c in fits:
        kw = {k.arg: k.value for k in c.keywords}
        assert isinstance(kw.get("truth"), ast.Constant) and kw["truth"].value is False, ast.unparse(c)


# --- runtime ------------------------------------------------------------------------------------

class TruthGuard:
    """Refuses (and records) every opening of a path in a truth/ folder."""

    def __init__(self) -> None:
        self.hits: list[str] = []

    def check(self, path) -> None:
        try:
            p = Path(path).resolve()
        except TypeError:      # a file descriptor or a buffer
            return
        if "truth" in p.parts[:-1] or p.name in ("truth.parquet", "simulation.toml"):
            self.hits.append(str(p))
            raise PermissionError(f"the truth is off limits here: {p}")

    def install(self, mp: pytest.MonkeyPatch) -> None:
        def wrap(fn, pos=0):
            def guarded(*args, **kwargs):
                target = args[pos] if len(args) > pos else kwargs.get("source", kwargs.get("file"))
                if target is not None:
                    self.check(target)
                return fn(*args, **kwargs)
            return guarded

        mp.setattr(builtins, "open", wrap(builtins.open))
        mp.setattr(io, "open", wrap(io.open))
        for name in ("read_table", "read_metadata", "read_schema", "ParquetFile"):
            mp.setattr(pq, name, wrap(getattr(pq, name)))
        import polars as pl

        for name in ("read_parquet", "scan_parquet", "read_parquet_schema"):
            mp.setattr(pl, name, wrap(getattr(pl, name)))


@pytest.fixture(scope="module")
@slow_setup
def sim_runs(tmp_path_factory) -> dict[str, Path]:
    """A calibration run (12 poses: calibrate refuses fewer than 10) and a triangle, simulated
    and ingested, with matched physics."""
    root = tmp_path_factory.mktemp("iso")
    out = {}
    for path, feed in (("calibration", 100.0), ("triangle", 150.0)):
        spec = single_path_spec(path, feed, seed=5, overrides={"path": {"calibration_poses": 12}})
        out[path] = simulate_campaign(spec, root / path)[0]
    for run in out.values():
        assert CliRunner().invoke(cli, ["ingest", str(run)]).exit_code == 0
    return out


def _scramble_truth(run: Path) -> None:
    """Garbage in truth/: a reader that reaches it fails instead of reading the truth."""
    for f in (RunDir(run).truth, RunDir(run).simulation_toml):
        f.write_bytes(b"not for estimators\n")


@pytest.mark.slow
def test_run_calibrate_and_registration_never_open_the_truth(sim_runs, tmp_path, monkeypatch):
    runs = {}
    for name, run in sim_runs.items():
        runs[name] = tmp_path / name
        shutil.copytree(run, runs[name], ignore=shutil.ignore_patterns("estimates", "evaluation"))
    # the reference results, with the truth in place
    ref = tmp_path / "ref"
    for name, run in sim_runs.items():
        shutil.copytree(run, ref / name, ignore=shutil.ignore_patterns("estimates", "evaluation"))

    def pipeline(where: dict[str, Path], out: Path):
        res = CliRunner().invoke(cli, ["calibrate", str(where["calibration"]), "--out", str(out / "cal.toml"),
                                       "--motion"])
        assert res.exit_code == 0, res.output
        res = CliRunner().invoke(cli, ["run", str(where["triangle"]), "-e", "rpd", "-e", "fk", "-e", "complementary",
                                       "-e", "ekf", "-e", "ekf-elastic", "--calibration", str(out / "cal.toml")])
        assert res.exit_code == 0, res.output
        from fusionctl.stages.registration import fit_registration_runs

        fit = fit_registration_runs([where["calibration"]], source="rpd")
        return (out / "cal.toml").read_text(), {
            p.name: pq.read_table(p).to_pandas() for p in sorted((where["triangle"] / "estimates").glob("*.parquet"))
        }, fit

    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    cal_ref, est_ref, fit_ref = pipeline({k: ref / k for k in runs}, tmp_path / "a")
    for run in runs.values():
        _scramble_truth(run)
    guard = TruthGuard()
    guard.install(monkeypatch)
    cal, est, fit = pipeline(runs, tmp_path / "b")
    monkeypatch.undo()
    assert guard.hits == []
    # the same numbers: nothing the fit or the estimators computed came from the truth
    strip = lambda text: "\n".join(line for line in text.splitlines() if str(tmp_path) not in line)  # noqa: E731
    assert strip(cal) == strip(cal_ref)
    assert est.keys() == est_ref.keys() and len(est) == 5
    for k in est:
        assert est[k].equals(est_ref[k]), k
    assert json.dumps(fit.to_dict(), sort_keys=True, default=str) == json.dumps(fit_ref.to_dict(), sort_keys=True,
                                                                                  default=str)


@pytest.mark.slow
def test_the_guard_is_not_vacuous(sim_runs, tmp_path, monkeypatch):
    """Scoring does open the truth, and the guard sees it."""
    run = tmp_path / "t"
    shutil.copytree(sim_runs["triangle"], run)
    guard = TruthGuard()
    guard.install(monkeypatch)
    from fusionctl.runinputs import load_inputs

    with pytest.raises((PermissionError, FusionError), match="off limits"):
        load_inputs(run, truth=True)
    assert guard.hits and guard.hits[0].endswith("truth.parquet")
    guard.hits.clear()
    assert load_inputs(run).truth is None and guard.hits == []      # not scoring: the truth stays shut


SHORT_TRIANGLE = {"seed": 3, "overrides": {"path": {"standstill_end_s": 0.2}}}


def test_a_simulated_run_toml_has_no_physics_and_the_truth_lives_in_truth(simulated):
    run = simulated.original("triangle", 150.0, **SHORT_TRIANGLE)
    doc = tomllib.loads((run / "run.toml").read_text())
    assert "simulation" not in doc and doc["simulated"] is True
    assert sorted(p.name for p in (run / "truth").iterdir()) == ["simulation.toml", "truth.parquet"]
    sim = tomllib.loads(RunDir(run).simulation_toml.read_text())["simulation"]
    assert sim["joints"]["stiffness_nm_rad"] == [2.5e4] * 3 + [5e3] * 3 and sim["run_seed"] > 0
    assert not (run / "truth.parquet").exists()
    assert "simulation" not in read_run_toml(run).raw


def test_an_old_run_folder_is_read_with_a_deprecation_note(simulated, tmp_path, capsys):
    """Old layout: truth.parquet at the top, [simulation] in run.toml. Scoring finds the truth where
    it was; estimators no longer see the physics."""
    run = simulated.copy(tmp_path, "triangle", 150.0, **SHORT_TRIANGLE)
    shutil.move(RunDir(run).truth, run / "truth.parquet")
    sim = tomllib.loads(RunDir(run).simulation_toml.read_text())["simulation"]
    shutil.rmtree(run / "truth")
    doc = tomllib.loads((run / "run.toml").read_text())
    write_run_toml(run, {**doc, "simulation": sim})
    assert RunDir(run).truth == run / "truth.parquet"
    info = read_run_toml(run)
    assert "simulation" not in info.raw and info.simulated
    err = capsys.readouterr().err
    assert "truth.parquet at the top of the run folder" in err and "[simulation] table" in err
    assert str(run / "run.toml") in err


def test_the_sessions_simulated_runs_are_made_once_and_handed_out_as_copies(simulated, tmp_path):
    first = simulated.original("triangle", 150.0, **SHORT_TRIANGLE)
    assert simulated.original("triangle", 150.0, **SHORT_TRIANGLE) == first
    copy = simulated.copy(tmp_path, "triangle", 150.0, **SHORT_TRIANGLE)
    assert copy != first and (copy / "run.toml").read_bytes() == (first / "run.toml").read_bytes()
    (copy / "run.toml").write_text("changed")
    assert (first / "run.toml").read_text() != "changed"
