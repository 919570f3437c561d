"""Resampled views on request: `ingest --view`, the lazy cache of the stage's loader
(AlignedRun.view / AlignedRun.has), its invalidation, and `fusionctl views`."""

from __future__ import annotations

import errno
import json
import os
import shutil

import polars as pl
import pytest
from click.testing import CliRunner

from fusionctl.cli import cli
from fusionctl.errors import EstimatorError
from fusionctl.io.digest import file_sha256
from fusionctl.io.parquet import read_metadata
from fusionctl.stages import views
from fusionctl.stages.estimate import load_aligned
from fusionctl.stages.ingest import align_run, ingest_run


@pytest.fixture
def run(simulated, tmp_path):
    """A private copy of a simulated triangle run at 150 mm/s, ingested with the defaults."""
    return simulated.copy(tmp_path, "triangle", 150.0, seed=3, ingest=True)


@pytest.fixture
def made(monkeypatch):
    """The folders ``views.write_view`` wrote a view into, one entry per view made."""
    calls: list[str] = []
    real = views.write_view

    def counting(robot_path, others, rate, dest, metadata):
        calls.append(dest.name)
        return real(robot_path, others, rate, dest, metadata)

    monkeypatch.setattr(views, "write_view", counting)
    return calls


def _views(run):
    return sorted(p.name for p in (run / "aligned").glob("resampled_*"))


def test_default_ingest_writes_no_view_and_view_option_writes_those_asked(run):
    assert _views(run) == []
    res = CliRunner().invoke(cli, ["ingest", str(run), "--view", "100", "--view", "62.5", "--json"])
    assert res.exit_code == 0, res.output
    assert _views(run) == ["resampled_100hz.parquet", "resampled_62.5hz.parquet"]
    assert sorted(json.loads(res.stdout)[0]["views"]) == ["100", "62.5"]
    res = CliRunner().invoke(cli, ["align", str(run)])       # the old aligned/ goes, its views with it
    assert res.exit_code == 0, res.output
    assert _views(run) == [] and "no views written" in res.stdout


def test_lazy_view_equals_the_eager_one_byte_for_byte(run, made):
    aligned = load_aligned(run)
    assert aligned.has("resampled_100hz") and "resampled_100hz" not in list(aligned.streams)
    lazy = aligned.view(100)
    assert made == ["resampled_100hz.parquet"]
    lazy_bytes = (run / "aligned" / "resampled_100hz.parquet").read_bytes()
    ingest_run(run, rates=(100.0,))        # the aligned tables again (byte-identical), the view eagerly
    eager_path = run / "aligned" / "resampled_100hz.parquet"
    assert eager_path.read_bytes() == lazy_bytes
    assert pl.read_parquet(eager_path).equals(lazy)
    # the grid: 100 Hz over the robot's span, every stream in it
    robot = pl.read_parquet(run / "aligned" / "robot.parquet", columns=["t_ns"])["t_ns"]
    assert lazy["t_ns"][0] == robot[0] and (lazy["t_ns"].diff().drop_nulls() == 10_000_000).all()
    assert {c for c in lazy.columns if c.endswith(".gap")} == {"robot.gap", "imu.gap", "optical.gap", "tracker.gap"}


def test_cache_hit_reads_the_file_and_does_not_resample(run, made):
    first = load_aligned(run).view(62.5)
    again = load_aligned(run)                  # a new loader (another estimator, another process)
    assert again.view(62.5).equals(first) and again.streams.read() == ["resampled_62.5hz"]
    assert made == ["resampled_62.5hz.parquet"]
    meta = read_metadata(run / "aligned" / "resampled_62.5hz.parquet")
    want = {f"{n}.parquet": file_sha256(run / "aligned" / f"{n}.parquet") for n in ("imu", "optical", "robot", "tracker")}
    assert meta["aligned_sha256"] == want and meta["rate_hz"] == 62.5


def test_a_stale_view_is_never_served(run, made):
    old = load_aligned(run).view(100)
    stale = run.parent / "stale.parquet"
    shutil.copy(run / "aligned" / "resampled_100hz.parquet", stale)
    (run / "run.toml").write_text((run / "run.toml").read_text() + "\n[timing]\nimu_offset_s = 0.25\n")
    align_run(run)
    assert _views(run) == []                   # align removed it with the old aligned/
    shutil.copy(stale, run / "aligned" / "resampled_100hz.parquet")   # as a writer racing the align would
    new = load_aligned(run).view(100)
    assert made == ["resampled_100hz.parquet"] * 2
    assert not new.equals(old) and new.select("t_ns", "robot.actual_q_0").equals(old.select("t_ns", "robot.actual_q_0"))
    ingest_run(run, rates=(100.0,))            # what the tables now in aligned/ give eagerly
    assert pl.read_parquet(run / "aligned" / "resampled_100hz.parquet").equals(new)


def test_has_and_view_reject_what_a_run_cannot_make(run):
    aligned = load_aligned(run)
    assert aligned.has("resampled_0.5hz") and aligned.has("resampled_10000hz")
    for name in ("resampled_0hz", "resampled_-5hz", "resampled_20000hz", "resampled_100.0hz", "resampled_nanhz",
                 "resampled_hz", "resampled_100"):
        assert not aligned.has(name), name
    for bad in (0, -1.0, float("nan"), float("inf"), True, "100"):
        with pytest.raises(EstimatorError, match="positive number of Hz"):
            aligned.view(bad)
    with pytest.raises(EstimatorError, match="no aligned stream 'resampled_20000hz'"):
        aligned.view(20000)


def _refuse_aligned_writes(monkeypatch, run):
    """write_view fails with EACCES inside the run's aligned/, as in a folder without write permission."""
    real = views.write_view

    def refusing(robot_path, others, rate, dest, metadata):
        if dest.parent == run / "aligned":
            raise PermissionError(errno.EACCES, "Permission denied", str(dest.parent))
        return real(robot_path, others, rate, dest, metadata)

    monkeypatch.setattr(views, "write_view", refusing)


def test_a_folder_that_cannot_be_written_still_gets_the_view(run, monkeypatch, capsys):
    cached = load_aligned(run).view(100)
    (run / "aligned" / "resampled_100hz.parquet").unlink()
    _refuse_aligned_writes(monkeypatch, run)
    got = load_aligned(run).view(100)
    assert got.equals(cached) and _views(run) == []
    assert "could not cache" in capsys.readouterr().err
    # the command whose point is the file says it could not write it
    res = CliRunner().invoke(cli, ["views", str(run), "--rate", "100"])
    assert res.exit_code == 1 and "permission denied" in res.stderr and str(run / "aligned") in res.stderr


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into a folder without write permission")
def test_a_read_only_aligned_folder_gets_the_view_with_a_warning(run, capsys):
    (run / "aligned").chmod(0o555)
    try:
        view = load_aligned(run).view(100)
    finally:
        (run / "aligned").chmod(0o755)
    assert view.height > 0 and _views(run) == [] and "could not cache" in capsys.readouterr().err


def test_views_command(run, tmp_path, made):
    res = CliRunner().invoke(cli, ["views", str(run), "--rate", "100", "--rate", "62.5", "--json"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout) == {str(run): [str(run / "aligned" / "resampled_62.5hz.parquet"),
                                                 str(run / "aligned" / "resampled_100hz.parquet")]}
    assert _views(run) == ["resampled_100hz.parquet", "resampled_62.5hz.parquet"] and len(made) == 2
    assert CliRunner().invoke(cli, ["views", str(run), "--rate", "100"]).exit_code == 0
    assert len(made) == 2                      # up to date: kept
    for bad, why in (("-1", "positive number of Hz"), ("20000", "above 10000 Hz"), ("abc", "is not a valid float")):
        res = CliRunner().invoke(cli, ["views", str(run), "--rate", bad])
        assert res.exit_code == 2 and "'--rate'" in res.stderr and why in res.stderr, res.stderr
    res = CliRunner().invoke(cli, ["views", str(run)])
    assert res.exit_code == 2 and "--rate" in res.stderr
    bare = tmp_path / "not_ingested"
    bare.mkdir()
    res = CliRunner().invoke(cli, ["views", str(bare), "--rate", "100"])
    assert res.exit_code == 1 and str(bare / "aligned" / "robot.parquet") in res.stderr
    assert not (bare / "aligned").exists()     # nothing half-written
    res = CliRunner().invoke(cli, ["views", str(run), str(bare), "--rate", "250", "--jobs", "1"])
    assert res.exit_code == 1                  # the good run's view written, the failure named
    assert f"failed: {bare}: " in res.stderr
    assert f"1 of 2 runs failed ({bare}); the others' views were written." in res.stderr
    assert (run / "aligned" / "resampled_250hz.parquet").is_file()


def test_a_view_in_requires_is_made_by_the_input_check(run, made):
    from fusionctl.stages.estimate import check_inputs

    aligned = load_aligned(run)
    check_inputs(aligned, "needs-a-view", ("robot", "resampled_100hz"))
    assert made == ["resampled_100hz.parquet"] and _views(run) == ["resampled_100hz.parquet"]


def test_view_names_spell_the_rate_exactly():
    from fusionctl.plugin import view_name, view_rate

    assert [view_name(r) for r in (100, 62.5, 490.0, 0.1)] == [
        "resampled_100hz", "resampled_62.5hz", "resampled_490hz", "resampled_0.1hz"]
    for rate in (100.0, 62.5, 1 / 3, 1e-5, 10_000.0):
        assert view_rate(view_name(rate)) == rate
    for name in ("resampled_100.0hz", "resampled_1e2hz", "resampled_0100hz", "resampled_infhz", "robot"):
        assert view_rate(name) is None, name


def test_an_estimator_reading_a_view_records_what_it_was_made_from(run):
    """A plugin reads the controller's TCP from the 62.5 Hz view; its estimate's source_sha256
    names the view file and the aligned tables the view was made from."""
    from dataclasses import dataclass

    from fusionctl.estimators import Registry
    from fusionctl.plugin import Estimate, Estimator
    from fusionctl.stages.estimate import run_estimator

    @dataclass(frozen=True)
    class NoOptions:
        """No options."""

    class FromTheView(Estimator[NoOptions]):
        """The controller's TCP on a 62.5 Hz grid."""

        name = "from-the-view"
        version = "1.0"
        requires = ("robot",)
        Config = NoOptions

        def run(self, ctx):
            view = ctx.aligned.view(62.5).drop_nulls("robot.actual_TCP_pose_0")
            xyz = view.select(f"robot.actual_TCP_pose_{i}" for i in range(3)).to_numpy()
            return Estimate(t_ns=view["t_ns"].to_numpy(), xyz=xyz)

    reg = Registry()
    reg.add(FromTheView)
    out = run_estimator(run, "from-the-view", registry=reg)
    est = pl.read_parquet(out)
    assert est.height > 0 and (est["t_ns"].diff().drop_nulls() == 16_000_000).all()
    sources = read_metadata(out)["source_sha256"]
    folder = run / "aligned"
    assert sources == {f"aligned/{p.name}": file_sha256(p) for p in sorted(folder.glob("*.parquet"))}
    assert "aligned/resampled_62.5hz.parquet" in sources
