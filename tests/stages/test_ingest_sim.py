"""`fusionctl ingest` end to end on a run `fusionctl simulate` wrote, checked against its truth."""

from __future__ import annotations

import json

import numpy as np
import polars as pl
import pytest
from tests.support.slow import slow_setup
from click.testing import CliRunner

from fusionctl.cli import cli
from fusionctl.core.timing.clock import mapping_error_s
from fusionctl.io.parquet import read_metadata, read_table
from fusionctl.rundir import RunDir


@pytest.fixture(scope="module")
@slow_setup
def sim_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    res = CliRunner().invoke(cli, ["simulate", "--path", "triangle", "--feed", "150", "--reps", "1",
                                   "--out", str(out)])
    assert res.exit_code == 0, res.output
    run = next(p for p in out.iterdir() if (p / "run.toml").is_file())
    res = CliRunner().invoke(cli, ["ingest", str(run), "--view", "100", "--view", "490", "--view", "500"])
    assert res.exit_code == 0, res.output
    truth = pl.read_parquet(RunDir(run).truth)
    clocks = read_metadata(RunDir(run).truth)["truth"]["clocks"]
    return run, truth, clocks


def _on_reference(t_ns: np.ndarray, clock: dict) -> np.ndarray:
    t = t_ns * 1e-9
    return t + clock["offset_s"] + clock["drift_ppm"] * 1e-6 * (t - clock["epoch_device_s"])


def _data_lines(path, comment):
    return sum(1 for ln in path.read_text().splitlines() if ln and not ln.startswith(comment)) - 1


def test_every_sample_of_every_file(sim_run):
    run, _, _ = sim_run
    raw = run / "raw"
    for name, file, comment in (("robot", "rtde.csv", "#"), ("optical", "optical.csv", "#"),
                                ("tracker", "tracker.csv", "#"), ("imu", next(raw.glob("MT_*")).name, "//")):
        df, meta = read_table(run / "streams" / f"{name}.parquet", schema=name)
        assert df.height == _data_lines(raw / file, comment), name
        assert meta["ingest"]["duplicates_dropped"] == 0
        assert list(meta["source_sha256"]) == [f"raw/{file}"]


def test_robot_matches_the_true_encoders(sim_run):
    run, truth, _ = sim_run
    robot = pl.read_parquet(run / "streams" / "robot.parquet")
    j = robot.join(truth, on="t_ns")                         # the controller clock is the reference
    assert j.height == robot.height == truth.height
    err = max(float((j[f"actual_q_{i}"] - j[f"q_motor_{i}"]).abs().max()) for i in range(6))
    assert err < 2e-4                                        # encoder noise only (Table 2: ~2e-5 rad)


def test_tracker_in_metres_matches_the_true_smr(sim_run):
    run, truth, clocks = sim_run
    tr = pl.read_parquet(run / "streams" / "tracker.parquet")
    t_ref = _on_reference(tr["t_ns"].to_numpy(), clocks["tracker"])
    tt = truth["t_ns"].to_numpy() * 1e-9
    ok = tr["x"].is_not_null().to_numpy() & (t_ref > tt[0]) & (t_ref < tt[-1])
    for a in "xyz":
        e = tr[a].to_numpy()[ok] - np.interp(t_ref[ok], tt, truth[f"smr_tracker_{a}"].to_numpy())
        assert np.median(np.abs(e)) < 2e-5 and np.abs(e).max() < 1e-4, a      # AT930: +/- 28 um
    rep = read_metadata(run / "streams" / "tracker.parquet")["ingest"]
    assert rep["dropouts"] == tr["x"].null_count()


def test_optical_distance_follows_the_tcp(sim_run):
    """Sensor 1 looks along tool x (= base x), sensor 2 along tool y (= -base y, tool rotated
    pi about x); the optical sensors err off-axis, so the check is loose."""
    run, truth, clocks = sim_run
    op = pl.read_parquet(run / "streams" / "optical.parquet")
    t_ref = _on_reference(op["t_ns"].to_numpy(), clocks["optical"])
    tt = truth["t_ns"].to_numpy() * 1e-9
    ok = (t_ref > tt[0]) & (t_ref < tt[-1])
    for k, axis, sign in ((1, "x", 1.0), (2, "y", -1.0)):
        d = op[f"distance_{k}"].to_numpy()[ok]
        p = sign * np.interp(t_ref[ok], tt, truth[f"tcp_{axis}"].to_numpy())
        assert np.corrcoef(d, p)[0, 1] > 0.95
        assert abs(np.ptp(d) - np.ptp(p)) < 5e-3
        v = op[f"velocity_{k}"].to_numpy()[ok]
        assert np.corrcoef(v, np.gradient(p, t_ref[ok]))[0, 1] > 0.95


def test_imu_specific_force_is_gravity_sized(sim_run):
    run, _, _ = sim_run
    imu, meta = read_table(run / "streams" / "imu.parquet", schema="imu")
    f = np.linalg.norm(imu.select("acc_x", "acc_y", "acc_z").to_numpy(), axis=1)
    assert np.median(f) == pytest.approx(9.81, rel=0.01)
    assert meta["ingest"]["time_base"] == "SampleTimeFine" and meta["ingest"]["rate_hz"] == 100.0


def test_device_clocks_are_the_simulators(sim_run):
    """The streams' device times are the clocks the simulator modelled: the estimated mapping
    agrees with the true one to a millisecond (a wrong time base would be off by seconds)."""
    run, _, clocks = sim_run
    timing = json.loads((run / "timing.json").read_text())["streams"]
    for name in ("imu", "tracker"):
        est = timing[name]
        t = pl.read_parquet(run / "streams" / f"{name}.parquet")["t_ns"].to_numpy() * 1e-9
        c = clocks[name]
        err = mapping_error_s(est["offset_s"], est["drift_ppm"], est["epoch_device_s"],
                              c["offset_s"], c["drift_ppm"], c["epoch_device_s"], t)
        assert err < 1e-3, name
        aligned = pl.read_parquet(run / "aligned" / f"{name}.parquet")
        assert aligned.height == t.size


def test_views_cover_every_stream(sim_run):
    run, truth, _ = sim_run
    for rate in (100, 490, 500):
        view = pl.read_parquet(run / "aligned" / f"resampled_{rate}hz.parquet")
        for s in ("robot", "imu", "optical", "tracker"):
            if (run / "aligned" / f"{s}.parquet").is_file():
                assert f"{s}.gap" in view.columns
        span = (truth["t_ns"][-1] - truth["t_ns"][0]) * 1e-9
        assert view.height == int(np.floor(span * rate + 1e-9)) + 1


def test_views_equal_one_resampling_call(sim_run):
    """The views are written a few columns at a time; they equal resampling everything at once."""
    from fusionctl.stages.views import resample_views

    run, _, _ = sim_run
    aligned = {p.stem: pl.read_parquet(p) for p in (run / "aligned").glob("*.parquet")
               if not p.stem.startswith("resampled_")}
    assert set(aligned) == {"robot", "imu", "optical", "tracker"}
    for rate in (100.0, 490.0):
        mine = pl.read_parquet(run / "aligned" / f"resampled_{rate:g}hz.parquet")
        one = resample_views(aligned, rate)
        assert mine.columns == one.columns and mine.equals(one)
