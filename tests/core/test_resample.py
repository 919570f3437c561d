"""Resampled views: the grid, a method fit for each column, gaps never bridged."""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from fusionctl.core.resample import antialias_taps, column_method, coverage, interp_cubic, segment_bounds, uniform_grid_ns
from fusionctl.stages.views import resample_methods, resample_views, table_column_method

ROBOT_HZ = 500.0


def robot_table(duration_s=4.0, rate=ROBOT_HZ, t0_ns=1_000_000_000, **cols):
    t = t0_ns + np.round(np.arange(0.0, duration_s, 1.0 / rate) * 1e9).astype(np.int64)
    s = (t - t0_ns) * 1e-9
    data = {"t_ns": t, "t_device_ns": t}
    for name, fn in cols.items():
        data[name] = fn(s)
    return pl.DataFrame(data), s


def test_grid_is_uniform_on_the_robot_span_at_any_rate():
    robot, _ = robot_table(actual_q_0=np.sin)
    for rate in (100.0, 490.0, 500.0, 123.4):
        out = resample_views({"robot": robot}, rate)
        t = out["t_ns"].to_numpy()
        assert t[0] == robot["t_ns"][0] and t[-1] <= robot["t_ns"][-1]
        assert robot["t_ns"][-1] - t[-1] < 1e9 / rate
        k = np.arange(t.size)
        np.testing.assert_array_equal(t, t[0] + np.round(k * 1e9 / rate).astype(np.int64))
        assert out["t_ns"].dtype == pl.Int64 and not out["robot.gap"].any()
    assert uniform_grid_ns(0, 10_000_000, 100.0).tolist() == [0, 10_000_000]


def test_positions_are_cubic_interpolated():
    w = 2 * np.pi * 1.3
    robot, _ = robot_table(actual_q_0=lambda s: 0.5 * np.sin(w * s), actual_TCP_pose_1=lambda s: 0.1 * np.cos(w * s))
    out = resample_views({"robot": robot}, 490.0)
    s = (out["t_ns"].to_numpy() - robot["t_ns"][0]) * 1e-9
    # cubic on 2 ms samples of a 1.3 Hz sine: error ~ A w^4 h^4 / 384, far below linear's A w^2 h^2 / 8
    np.testing.assert_allclose(out["robot.actual_q_0"].to_numpy(), 0.5 * np.sin(w * s), atol=1e-9)
    np.testing.assert_allclose(out["robot.actual_TCP_pose_1"].to_numpy(), 0.1 * np.cos(w * s), atol=1e-10)
    assert resample_methods({"robot": robot}, 490.0) == {"robot.actual_q_0": "interp",
                                                          "robot.actual_TCP_pose_1": "interp"}


def test_downsampling_filters_signals_and_keeps_the_passband():
    # a 200 Hz component would alias to 0 Hz at 100 Hz sampling (and 248 Hz to 242 Hz at 490 Hz)
    robot, _ = robot_table(
        duration_s=6.0,
        actual_qd_0=lambda s: np.sin(2 * np.pi * 5 * s) + 0.5 * np.cos(2 * np.pi * 200 * s),
        actual_current_0=lambda s: np.sin(2 * np.pi * 30 * s) + 0.5 * np.cos(2 * np.pi * 248 * s))
    out = resample_views({"robot": robot}, 100.0)
    s = (out["t_ns"].to_numpy() - robot["t_ns"][0]) * 1e-9
    mid = (s > 0.5) & (s < 5.5)  # away from the padded ends
    np.testing.assert_allclose(out["robot.actual_qd_0"].to_numpy()[mid], np.sin(2 * np.pi * 5 * s[mid]), atol=2e-3)
    # 30 Hz lies inside the passband (cutoff 0.8 x 50 Hz = 40 Hz)
    np.testing.assert_allclose(out["robot.actual_current_0"].to_numpy()[mid], np.sin(2 * np.pi * 30 * s[mid]),
                               atol=5e-3)
    # without the filter the samples would carry the 200 Hz term at full amplitude (0.5)
    out490 = resample_views({"robot": robot}, 490.0)
    s4 = (out490["t_ns"].to_numpy() - robot["t_ns"][0]) * 1e-9
    mid4 = (s4 > 0.5) & (s4 < 5.5)
    err = out490["robot.actual_current_0"].to_numpy()[mid4] - np.sin(2 * np.pi * 30 * s4[mid4])
    assert np.abs(err).max() < 2e-3  # the 248 Hz term, above 490 Hz's Nyquist, is gone
    assert resample_methods({"robot": robot}, 100.0)["robot.actual_qd_0"] == "antialias"
    assert resample_methods({"robot": robot}, 500.0)["robot.actual_qd_0"] == "interp"


def test_antialias_filter_response():
    from scipy.signal import freqz
    taps = antialias_taps(500.0, 100.0)
    assert taps.size % 2 == 1 and np.allclose(taps, taps[::-1])  # odd symmetric: zero phase
    f, h = freqz(taps, worN=[1.0, 30.0, 40.0, 50.0, 100.0, 200.0], fs=500.0)
    g = np.abs(h)
    assert abs(g[0] - 1) < 1e-3 and abs(g[1] - 1) < 2e-3  # passband
    assert g[3] < 2e-3 and g[4] < 2e-3 and g[5] < 2e-3   # from the new Nyquist on: >= 54 dB down
    assert antialias_taps(100.0, 490.0) is None


def test_gaps_stay_gaps_and_are_marked():
    robot, _ = robot_table(duration_s=4.0, actual_q_0=np.sin)
    t0 = robot["t_ns"][0]
    ti = t0 + 3_000_000 + np.arange(400) * 10_000_000          # IMU at 100 Hz, starts 3 ms late
    keep = np.ones(ti.size, bool)
    keep[150:170] = False                                       # 200 ms lost
    ti = ti[keep]
    acc = np.linspace(0.0, 1.0, ti.size)
    imu = pl.DataFrame({"t_ns": ti, "t_device_ns": ti, "acc_x": acc, "packet_counter": np.flatnonzero(keep)})
    out = resample_views({"robot": robot, "imu": imu}, 500.0)
    t = out["t_ns"].to_numpy()
    gap = out["imu.gap"].to_numpy()
    last_before, first_after = ti[149], ti[150]
    inside = (t > last_before) & (t < first_after)
    assert gap[inside].all() and out["imu.acc_x"].to_numpy()[inside].dtype == float
    assert out["imu.acc_x"].is_null().to_numpy()[inside].all()
    assert out["imu.packet_counter"].is_null().to_numpy()[inside].all()
    before_start = t < ti[0]
    after_end = t > ti[-1]
    assert gap[before_start].all() and gap[after_end].all()
    covered = ~(inside | before_start | after_end)
    assert not gap[covered].any()
    # upsampled IMU: the spline through a straight line is that line; counters are the last sample's
    vals = out["imu.acc_x"].to_numpy()
    np.testing.assert_allclose(vals[covered], np.interp(t[covered], ti, acc), atol=1e-12)
    idx = np.searchsorted(ti, t[covered], side="right") - 1
    np.testing.assert_array_equal(out["imu.packet_counter"].to_numpy()[covered], np.flatnonzero(keep)[idx])


def test_tracker_dropouts_are_gaps_and_cubic_never_crosses_them():
    robot, _ = robot_table(duration_s=3.0, actual_q_0=np.sin)
    t0 = robot["t_ns"][0]
    tt = t0 + np.round(np.arange(0.0, 3.0, 1 / 490) * 1e9).astype(np.int64)
    s = (tt - t0) * 1e-9
    x = np.where((s > 1.0) & (s < 1.2), np.nan, np.sin(3 * s))
    # a jump across the dropout: a spline through both sides would ring inside and near it
    x = np.where(s >= 1.2, x + 1.0, x)
    tr = pl.DataFrame({"t_ns": tt, "t_device_ns": tt, "x": x, "y": np.cos(s), "z": s,
                       "point_id": [f"P{i // 100}" for i in range(s.size)]}).with_columns(
        pl.col("x").fill_nan(None), pl.when(pl.col("x").is_null()).then(None).otherwise(pl.col("y")).alias("y"),
        pl.when(pl.col("x").is_null()).then(None).otherwise(pl.col("z")).alias("z"))
    out = resample_views({"robot": robot, "tracker": tr}, 100.0)
    g = (out["t_ns"].to_numpy() - t0) * 1e-9
    gap = out["tracker.gap"].to_numpy()
    assert gap[(g > 1.0 + 2e-3) & (g < 1.2 - 2e-3)].all()
    ok = ~gap
    expect = np.sin(3 * g) + (g >= 1.2)
    np.testing.assert_allclose(out["tracker.x"].to_numpy()[ok], expect[ok], atol=1e-8)
    ids = out["tracker.point_id"].to_list()
    assert ids[50] == "P2" and ids[0] == "P0" and out["tracker.point_id"].dtype == pl.String


def test_rotation_vectors_are_slerped_through_pi():
    # the TCP turns about a fixed axis through angle pi, where UR's rotation vector flips
    axis = np.array([1.0, 1.0, 0.0]) / np.sqrt(2)
    ang = lambda s: np.pi - 0.3 + 0.2 * s  # noqa: E731  rad, crosses pi at s = 1.5
    robot, s = robot_table(duration_s=3.0)
    rv = Rotation.from_rotvec(ang(s)[:, None] * axis).as_rotvec()  # scipy returns |rv| <= pi: it flips
    robot = robot.with_columns(*[pl.Series(f"actual_TCP_pose_{3 + i}", rv[:, i]) for i in range(3)])
    assert np.abs(np.diff(rv, axis=0)).max() > 1.0  # the input does flip
    out = resample_views({"robot": robot}, 490.0)
    g = (out["t_ns"].to_numpy() - robot["t_ns"][0]) * 1e-9
    got = out.select([f"robot.actual_TCP_pose_{i}" for i in (3, 4, 5)]).to_numpy()
    R_got = Rotation.from_rotvec(got).as_matrix()
    R_exp = Rotation.from_rotvec(ang(g)[:, None] * axis).as_matrix()
    assert np.abs(R_got - R_exp).max() < 1e-9
    assert table_column_method("actual_TCP_pose_4", pl.Float64) == "rotvec"
    assert column_method("actual_TCP_pose_4", True) == "rotvec" and column_method("actual_TCP_pose_4", False) == "previous"


def test_method_override_and_errors():
    robot, _ = robot_table(actual_q_0=np.sin, actual_qd_0=np.cos)
    out = resample_views({"robot": robot}, 100.0, methods={"robot.actual_q_0": "previous"})
    t = out["t_ns"].to_numpy()
    # every grid point of 100 Hz is a 500 Hz sample: previous == the sample itself
    np.testing.assert_allclose(out["robot.actual_q_0"].to_numpy(), np.sin((t - t[0]) * 1e-9), atol=1e-15)
    with pytest.raises(ValueError, match="unknown resampling method"):
        resample_views({"robot": robot}, 100.0, methods={"robot.actual_q_0": "spline"})
    with pytest.raises(ValueError, match="robot"):
        resample_views({"imu": robot}, 100.0)
    with pytest.raises(ValueError, match="positive"):
        resample_views({"robot": robot}, 0.0)


def test_a_stream_starting_late_is_null_before_it_starts():
    robot, _ = robot_table(duration_s=2.0, actual_q_0=np.sin)
    t0 = robot["t_ns"][0]
    to = t0 + 700_000_000 + np.round(np.arange(0.0, 2.0, 1 / 490) * 1e9).astype(np.int64)
    opt = pl.DataFrame({"t_ns": to, "t_device_ns": to - 5, "velocity_1": np.ones(to.size),
                        "distance_1": np.arange(to.size) * 1e-6})
    out = resample_views({"robot": robot, "optical": opt}, 490.0)
    g = out["t_ns"].to_numpy()
    assert out["optical.gap"].to_numpy()[g < to[0]].all() and not out["optical.gap"].to_numpy()[g >= to[0]].any()
    assert g[-1] <= robot["t_ns"][-1]  # the grid is the robot's span, not the optical's
    assert "optical.t_device_ns" not in out.columns


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.integers(5, 350), st.integers(2, 40)), max_size=4), st.sampled_from([100.0, 490.0]))
def test_no_value_inside_any_gap(cuts, rate):
    t = np.arange(400) * 2_000_000
    keep = np.ones(t.size, bool)
    for start, length in cuts:
        keep[start:start + length] = False
    t = t[keep]
    if t.size < 2:
        return
    df = pl.DataFrame({"t_ns": t, "actual_q_0": np.sin(t * 1e-9), "actual_qd_0": np.cos(t * 1e-9)})
    out = resample_views({"robot": df}, rate)
    g = out["t_ns"].to_numpy()
    spacing = np.diff(t)
    med = np.median(spacing)
    for a, b in zip(t[:-1][spacing > 1.5 * med], t[1:][spacing > 1.5 * med]):
        inside = (g > a) & (g < b)
        assert out["robot.gap"].to_numpy()[inside].all()
        assert out["robot.actual_q_0"].is_null().to_numpy()[inside].all()
        assert out["robot.actual_qd_0"].is_null().to_numpy()[inside].all()
    cov, _ = coverage(t, g, 1.5 * med)
    np.testing.assert_array_equal(~cov, out["robot.gap"].to_numpy())


def test_array_primitives_interpolate_within_segments_and_never_across_a_gap():
    """core.resample works on arrays alone: a cubic through each gap-free segment, and grid
    points inside a gap stay untouched (the stage turns them into nulls)."""
    ts = np.concatenate([np.arange(0.0, 1.0, 0.01), np.arange(1.5, 2.5, 0.01)])   # a 0.5 s gap
    ys = ts ** 3
    tg = np.arange(0.0, 2.49, 0.005)
    cov, _ = coverage(ts, tg, 0.015)
    out = np.full(tg.size, np.nan)
    interp_cubic(ts, ys, tg, cov, segment_bounds(ts, 0.015), out)
    gap = (tg > ts[99]) & (tg < ts[100])
    assert gap.any() and not cov[gap].any() and np.isnan(out[gap]).all()
    np.testing.assert_allclose(out[cov], tg[cov] ** 3, atol=1e-12)   # not-a-knot: exact for a cubic
