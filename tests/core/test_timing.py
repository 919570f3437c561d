"""Clock offset/drift estimation against synthetic runs with known clocks.

The synthetic runs are built here from first principles, independent of the estimator:
a jerk-limited Cartesian path (or a joint-space motion through Pinocchio), devices
sampled on their own clocks t_dev with t_ref = t_dev + offset + drift (t_dev - epoch),
Table 2 noise, tracker dropouts, an IMU bias. Scored as the largest mapping error over
the device's samples, as the issue asks.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import polars as pl
import pytest
from scipy.spatial.transform import Rotation

from fusionctl.core.kinematics import GRAVITY, RobotKinematics
import fusionctl.core.timing.reference as timing_reference
from fusionctl.core.timing.clock import ClockEstimate, TimingConfig, map_times_ns, mapping_error_s
from fusionctl.core.timing.estimate import estimate_clock
from fusionctl.core.timing.refine import ClockProblem, KnotSpline, regressor_basis
from fusionctl.core.timing.xcorr import masked_xcorr
from fusionctl.errors import AlignmentError, ConfigError
from fusionctl.robots import load_robot, load_tool
from fusionctl.stages.align import align_streams, reference_motion

R_DOWN = Rotation.from_rotvec([np.pi, 0.0, 0.0]).as_matrix()  # tool z pointing at the sheet
FINE_DT = 1e-4


# --- synthetic motion ---------------------------------------------------------------------
def _speed_profile(L: float, v: float, A: float, J: float) -> np.ndarray:
    """Speed samples (step FINE_DT) covering distance L: trapezoid (accel A, cruise v) smoothed to jerk J."""
    v = min(v, math.sqrt(L * A))
    t_acc = v / A
    t_cruise = max(L / v - t_acc, 0.0)
    t = np.arange(0.0, 2 * t_acc + t_cruise, FINE_DT)
    sp = np.minimum.reduce([A * t, np.full(t.size, v), A * (2 * t_acc + t_cruise - t)])
    box = np.ones(max(1, int(round(A / J / FINE_DT))))
    sp = np.convolve(sp, box / box.size)
    return np.clip(sp, 0.0, None) * (L / (sp.sum() * FINE_DT))


class Motion:
    """A piecewise-linear path through ``points`` (any dimension), jerk-limited, with pauses."""

    def __init__(self, points, *, v, A, J, pause=0.3, start=1.0, end=1.0):
        pts = np.asarray(points, float)
        speeds = [np.zeros(int(start / FINE_DT))]
        dirs = [np.zeros((speeds[0].size, pts.shape[1]))]
        for a, b in zip(pts[:-1], pts[1:]):
            L = float(np.linalg.norm(b - a))
            if L == 0.0:  # standing still at a waypoint
                continue
            sp = _speed_profile(L, v, A, J)
            speeds.append(sp)
            dirs.append(np.tile((b - a) / L, (sp.size, 1)))
            n_p = int(pause / FINE_DT)
            speeds.append(np.zeros(n_p))
            dirs.append(np.zeros((n_p, pts.shape[1])))
        speeds.append(np.zeros(int(end / FINE_DT)))
        dirs.append(np.zeros((speeds[-1].size, pts.shape[1])))
        vel = np.concatenate(speeds)[:, None] * np.concatenate(dirs)
        self.t = np.arange(vel.shape[0]) * FINE_DT
        self.v = vel
        self.p = pts[0] + np.concatenate([np.zeros((1, pts.shape[1])),
                                          np.cumsum(0.5 * (vel[1:] + vel[:-1]) * FINE_DT, axis=0)])
        self.a = np.gradient(vel, FINE_DT, axis=0)
        self.T = float(self.t[-1])

    def __call__(self, t):
        t = np.asarray(t, float)
        ev = lambda y: np.column_stack([np.interp(t, self.t, y[:, i]) for i in range(y.shape[1])])  # noqa: E731
        return ev(self.p), ev(self.v), ev(self.a)


def triangle(loops=1, feed=0.15, A=1.2, J=40.0, **kw) -> Motion:
    P1 = np.array([0.40, 0.05, 0.30])
    P0 = P1 + np.array([-0.06, -0.04, 0.0])
    pts = [P0, P1]
    for _ in range(loops):
        pts += [P1 + [0.05, 0, 0], P1 + [0, 0.05, 0], P1]
    return Motion(pts, v=feed, A=A, J=J, **kw)


@pytest.fixture(scope="module")
def kin() -> RobotKinematics:
    return RobotKinematics(load_robot("ur5e"), tool=load_tool("sensing-unit"))


def _tool_frame(kin, name):
    q0 = np.zeros(6)
    return np.linalg.inv(kin.pose(q0, "tool")) @ kin.pose(q0, name)


def _xsens_interval_mean(motion, t_ref: np.ndarray, signal) -> np.ndarray:
    """(N, 3) mean of ``signal(q, qd, qdd)`` over the 10 ms interval centred on each stamp
    (trapezoid rule on 11 points), as an Xsens sample at 100 Hz integrates its sensors."""
    sub = np.linspace(-0.005, 0.005, 11)
    w = np.full(sub.size, 1.0)
    w[[0, -1]] = 0.5
    out = np.zeros((t_ref.size, 3))
    for dt_k, w_k in zip(sub, w / w.sum()):
        q, qd, qdd = motion(t_ref + dt_k)
        out += w_k * np.array([signal(a, b, c) for a, b, c in zip(q, qd, qdd)])
    return out


def _dev_times(clock, fs):
    off, drift, t0, dur = clock
    td = t0 + np.arange(0.0, dur, 1.0 / fs)
    epoch = t0 + 0.5 * dur
    return td, td + off + drift * 1e-6 * (td - epoch), (off, drift, epoch, td)


def _ns(t):
    return np.round(np.asarray(t) * 1e9).astype(np.int64)


T_TRACKER_BASE = (Rotation.from_euler("zyx", [2.0, 0.02, -0.01]).as_matrix(), np.array([2.5, -1.0, 0.3]))


def cartesian_run(kin, motion, clocks, seed=0, *, optical_sign=(1, 1), dropouts=True, robot_rate=500.0,
                  imu_noise=0.0116, optical_noise_um=2.0, tracker_noise=1e-5, rpd_noise=5e-6):
    """Streams (device clocks) for a TCP moving along ``motion`` with the tool pointing down.

    ``clocks`` maps a device to (offset_s, drift_ppm, first device time s, duration s).
    Returns (streams, truth) with truth[device] = (offset, drift, epoch, device times).
    """
    rng = np.random.default_rng(seed)
    out, truth = {}, {}
    tr = np.arange(0.0, motion.T, 1.0 / robot_rate)
    p, _, _ = motion(tr)
    rv = Rotation.from_matrix(R_DOWN).as_rotvec()
    rob = {"t_ns": _ns(tr)}
    pn = p + rng.normal(0.0, rpd_noise, p.shape)
    for i in range(3):
        rob[f"actual_TCP_pose_{i}"] = pn[:, i]
        rob[f"actual_TCP_pose_{3 + i}"] = np.full(tr.size, rv[i])
    out["robot"] = pl.DataFrame(rob)
    if "imu" in clocks:
        td, tref, truth["imu"] = _dev_times(clocks["imu"], 100.0)
        R = R_DOWN @ _tool_frame(kin, "imu")[:3, :3]
        _, _, a = motion(tref)
        f = (a - GRAVITY) @ R + np.array([0.02, -0.01, 0.03]) + rng.normal(0.0, imu_noise, (td.size, 3))
        out["imu"] = pl.DataFrame({"t_ns": _ns(td), "packet_counter": np.arange(td.size),
                                   "acc_x": f[:, 0], "acc_y": f[:, 1], "acc_z": f[:, 2]})
    if "optical" in clocks:
        td, tref, truth["optical"] = _dev_times(clocks["optical"], 490.0)
        pp, _, _ = motion(tref)
        cols = {"t_ns": _ns(td)}
        for k, name in enumerate(kin.optical_names):
            axis = R_DOWN @ _tool_frame(kin, name)[:3, 0]
            d = optical_sign[k] * ((pp - pp[0]) @ axis)
            d = np.round(d * 1e6 + rng.normal(0.0, optical_noise_um, td.size)) * 1e-6  # integer micrometres
            cols[f"distance_{k + 1}"] = d
            cols[f"velocity_{k + 1}"] = np.gradient(d, td)
        out["optical"] = pl.DataFrame(cols)
    if "tracker" in clocks:
        td, tref, truth["tracker"] = _dev_times(clocks["tracker"], 490.0)
        pp, _, _ = motion(tref)
        smr = pp + R_DOWN @ _tool_frame(kin, "smr")[:3, 3]
        Rt, tt = T_TRACKER_BASE
        y = smr @ Rt.T + tt + rng.normal(0.0, tracker_noise, smr.shape)
        df = pl.DataFrame({"t_ns": _ns(td), "x": y[:, 0], "y": y[:, 1], "z": y[:, 2]})
        if dropouts:
            lost = np.zeros(td.size, bool)
            for s in rng.integers(0, td.size - 100, 3):
                lost[s:s + int(rng.integers(20, 80))] = True
            df = df.with_columns([pl.when(pl.Series(lost)).then(None).otherwise(pl.col(c)).alias(c) for c in "xyz"])
        out["tracker"] = df
    return out, truth


def _errors(timing, truth):
    errs = {}
    for name, (off, drift, epoch, td) in truth.items():
        e = timing["streams"][name]
        assert e["offset_s"] is not None, (name, e.get("reason"))
        errs[name] = mapping_error_s(e["offset_s"], e["drift_ppm"], e["epoch_device_s"], off, drift, epoch, td)
    return errs


def _clocks(motion, spec, lead=0.3, trail=0.5):
    """Device clocks whose recordings start ``lead`` s after and stop ``trail`` s before the robot's."""
    return {n: (o, d, lead - o, motion.T - lead - trail) for n, (o, d) in spec.items()}


# --- the maths on arrays -------------------------------------------------------------------
def test_masked_xcorr_equals_direct_pearson():
    rng = np.random.default_rng(3)
    f, g = rng.normal(size=(60, 2)), rng.normal(size=(25, 2))
    mf, mg = rng.random(60) > 0.2, rng.random(25) > 0.3
    lags, r, n = masked_xcorr(f, mf, g, mg)
    for k in (-10, -3, 0, 7, 20, 40):
        i = np.arange(25)
        j = i + k
        ok = (j >= 0) & (j < 60)
        i, j = i[ok], j[ok]
        both = mf[j] & mg[i]
        row = int(np.flatnonzero(lags == k)[0])
        assert n[row] == both.sum()
        for c in range(2):
            expect = np.corrcoef(f[j[both], c], g[i[both], c])[0, 1]
            assert r[row, c] == pytest.approx(expect, abs=1e-9)


def test_estimate_clock_on_arrays_recovers_offset_and_drift():
    # band-limited random signal; the device clock runs 80 ppm fast and 2.345678 s behind
    rng = np.random.default_rng(5)
    t_ref = np.arange(0.0, 40.0, 0.002)
    knots = np.arange(0.0, 40.0, 0.1)
    s_ref = np.interp(t_ref, knots, rng.normal(size=knots.size))
    off, drift = 2.345678, 80.0
    t_dev = np.arange(-1.8, 36.0, 1 / 490)
    epoch = float(0.5 * (t_dev[0] + t_dev[-1]))
    mapped = t_dev + off + drift * 1e-6 * (t_dev - epoch)
    keep = (mapped > 0.5) & (mapped < 39.5)
    s_dev = -3.0 * np.interp(mapped, t_ref, s_ref) + 0.7 + rng.normal(0, 0.01, t_dev.size)
    est = estimate_clock(t_ref, s_ref, t_dev[keep], s_dev[keep], epoch_device_s=epoch, label="test")
    assert est.ok
    assert est.offset_s == pytest.approx(off, abs=1e-5)
    assert est.drift_ppm == pytest.approx(drift, abs=0.5)
    assert est.details["gain"][0] == pytest.approx(-3.0, rel=1e-3)  # the sign is found, not assumed
    assert mapping_error_s(est.offset_s, est.drift_ppm, est.epoch_device_s, off, drift, epoch, t_dev) < 1e-5
    assert est.confidence > 0.9
    # the coarse stage alone is already within a coarse-grid step
    assert abs(est.details["coarse_offset_s"] - off) < 5e-3


def test_estimate_clock_outside_search_range_is_not_found():
    rng = np.random.default_rng(6)
    t = np.arange(0.0, 30.0, 0.005)
    s = np.interp(t, np.arange(0, 30, 0.2), rng.normal(size=150))
    est = estimate_clock(t, s, t[:2000] - 7.0, s[:2000], max_offset_s=5.0, label="test")
    # true offset +7 s is outside +/-5 s: whatever is found there must not be it
    assert not est.ok or abs(est.offset_s - 7.0) > 0.1
    wide = estimate_clock(t, s, t[:2000] - 7.0, s[:2000], max_offset_s=None, label="test")
    assert wide.offset_s == pytest.approx(7.0, abs=1e-6)


def test_map_times_ns_is_exact_for_unix_epoch_clocks():
    t_dev = np.array([1_700_000_000_000_000_000, 1_700_000_010_000_000_000], dtype=np.int64)
    out = map_times_ns(t_dev, -1_699_999_000.25, 100.0, 1_700_000_005.0)
    # offset -1699999000.25 s; drift 100 ppm over -5/+5 s around the epoch = -/+ 0.5 ms
    assert out.tolist() == [999_750_000_000 - 500_000, 1_009_750_000_000 + 500_000]


# --- whole runs -------------------------------------------------------------------------------
def test_all_devices_recovered_within_a_tenth_of_a_millisecond(kin):
    # 33 s of triangles at 150 mm/s: long enough for the IMU (Table 2 noise) to reach 0.1 ms
    motion = triangle(loops=12)
    clocks = _clocks(motion, {"imu": (-4.9, 100.0), "optical": (3.3, -100.0), "tracker": (0.7, 50.0)})
    streams, truth = cartesian_run(kin, motion, clocks, seed=1)
    aligned, timing = align_streams(streams, kin)
    errs = _errors(timing, truth)
    assert max(errs.values()) < 1e-4, errs
    json.dumps(timing, allow_nan=False)  # timing.json is plain JSON
    for name in truth:
        e = timing["streams"][name]
        assert set(e) >= {"offset_s", "drift_ppm", "epoch_device_s", "method", "confidence", "residual_s",
                          "manual", "n_samples"}
        assert 0.5 < e["confidence"] <= 1.0 and e["manual"] is False
        # every sample kept, original time kept, the new one is the mapped clock to the nanosecond
        a = aligned[name]
        assert a.height == streams[name].height and a.columns[:2] == ["t_ns", "t_device_ns"]
        np.testing.assert_array_equal(a["t_device_ns"].to_numpy(), streams[name]["t_ns"].to_numpy())
        expect = map_times_ns(a["t_device_ns"].to_numpy(), e["offset_s"], e["drift_ppm"], e["epoch_device_s"])
        np.testing.assert_array_equal(a["t_ns"].to_numpy(), expect)
        # the epoch is the device recording's middle
        td = streams[name]["t_ns"].to_numpy() * 1e-9
        assert e["epoch_device_s"] == pytest.approx(0.5 * (td[0] + td[-1]), abs=1e-9)
    assert timing["reference"] == "robot" and timing["streams"]["robot"]["offset_s"] == 0.0


def test_slow_feed_and_partial_overlap(kin):
    # triangle at 50 mm/s; the tracker starts 2.5 s late and stops 3 s early; the optical
    # DAQ started before the robot's recorder (its first 0.8 s have no reference) and its
    # clock is 5 s ahead
    motion = triangle(loops=2, feed=0.05)
    T = motion.T
    clocks = {"tracker": (-1.5, -80.0, 2.5 + 1.5, T - 5.5),
              "optical": (-5.0, 100.0, 5.0 - 0.8, T + 0.5)}
    streams, truth = cartesian_run(kin, motion, clocks, seed=2)
    _, timing = align_streams(streams, kin)
    errs = _errors(timing, truth)
    assert max(errs.values()) < 1e-4, errs
    assert timing["streams"]["tracker"]["overlap_s"] < T - 5.0


def test_reported_uncertainty_covers_the_error(kin):
    # the IMU at 50 mm/s is noise-limited (about 0.2 ms on 13 s): the estimate must say so
    motion = triangle(loops=2, feed=0.05)
    clocks = _clocks(motion, {"imu": (2.0, 30.0)}, lead=2.5)
    for seed in range(4):
        streams, truth = cartesian_run(kin, motion, clocks, seed=20 + seed)
        _, timing = align_streams(streams, kin)
        e = timing["streams"]["imu"]
        err = _errors(timing, truth)["imu"]
        assert err < 5e-4 and err < 3.0 * e["mapping_sigma_s"], (seed, err, e["mapping_sigma_s"])
        assert e["offset_sigma_s"] < e["mapping_sigma_s"] < 5e-4


def test_sign_flipped_optical_axis_is_found_and_reported(kin):
    motion = triangle(loops=2)
    clocks = _clocks(motion, {"optical": (1.234567, 40.0)})
    streams, truth = cartesian_run(kin, motion, clocks, seed=3, optical_sign=(-1, 1))
    _, timing = align_streams(streams, kin)
    e = timing["streams"]["optical"]
    assert _errors(timing, truth)["optical"] < 1e-4
    assert e["sign"] == {"velocity_1": -1, "velocity_2": 1}
    assert e["gain"][0] == pytest.approx(-1.0, abs=0.01) and e["gain"][1] == pytest.approx(1.0, abs=0.01)


def test_no_motion_says_why_instead_of_a_number(kin):
    still = Motion([[0.4, 0.05, 0.3], [0.4, 0.05, 0.3]], v=0.1, A=1.0, J=10.0, start=5.0, end=5.0)
    clocks = _clocks(still, {"imu": (0.5, 0.0), "optical": (0.2, 0.0), "tracker": (-0.3, 0.0)})
    streams, _ = cartesian_run(kin, still, clocks, seed=4)
    aligned, timing = align_streams(streams, kin)
    for name in ("imu", "optical", "tracker"):
        e = timing["streams"][name]
        assert e["offset_s"] is None and e["drift_ppm"] is None and e["confidence"] == 0.0
        assert e["reason"].startswith("no motion: RPD speed never exceeds 5 mm/s"), e["reason"]
        assert name not in aligned  # its samples cannot be put on the reference clock
    assert set(aligned) == {"robot"}
    json.dumps(timing, allow_nan=False)


def test_device_that_sees_no_motion_says_so(kin):
    motion = triangle(loops=1)
    clocks = _clocks(motion, {"tracker": (0.4, 0.0)})
    streams, _ = cartesian_run(kin, motion, clocks, seed=5)
    frozen = streams["tracker"].with_columns(pl.lit(1.0).alias("x"), pl.lit(2.0).alias("y"), pl.lit(0.5).alias("z"))
    _, timing = align_streams({"robot": streams["robot"], "tracker": frozen}, kin)
    e = timing["streams"]["tracker"]
    assert e["offset_s"] is None and e["reason"].startswith("no motion seen by the tracker"), e["reason"]


def test_manual_offset_overrides_and_the_estimate_is_kept_beside_it(kin):
    motion = triangle(loops=1)
    clocks = _clocks(motion, {"imu": (1.5, 0.0), "tracker": (-0.25, 20.0)})
    streams, truth = cartesian_run(kin, motion, clocks, seed=6)
    aligned, timing = align_streams(streams, kin, manual={"imu_offset_s": 1.234, "imu_drift_ppm": 10.0})
    e = timing["streams"]["imu"]
    assert e["offset_s"] == 1.234 and e["drift_ppm"] == 10.0 and e["manual"] is True and e["method"] == "manual"
    assert e["automatic"]["offset_s"] == pytest.approx(1.5, abs=5e-4)
    t_dev = streams["imu"]["t_ns"].to_numpy()
    mid = 0.5 * (t_dev[0] + t_dev[-1]) * 1e-9
    expect = t_dev + np.round(1.234e9 + 10e-6 * (t_dev - mid * 1e9)).astype(np.int64)
    assert np.abs(aligned["imu"]["t_ns"].to_numpy() - expect).max() <= 1
    assert timing["streams"]["tracker"]["manual"] is False  # the others are still estimated
    assert _errors(timing, {"tracker": truth["tracker"]})["tracker"] < 1e-4


def test_a_low_confidence_offset_is_refused_unless_accepted(kin):
    """Issue 14: the IMU mounted with its axes along the TCP's, the tool file saying it is turned
    90 deg (the default sensing-unit): the fit matched the wrong axes, and its offset, 1.7 s
    off the truth at confidence 0.002, was applied without a word."""
    true_kin = RobotKinematics(load_robot("ur5e"), tool=dataclasses.replace(load_tool("sensing-unit"),
                                                                              T_tool_imu=np.eye(4)))
    motion = triangle(loops=4)
    streams, truth = cartesian_run(true_kin, motion, _clocks(motion, {"imu": (1.5, 0.0)}), seed=6)
    aligned, timing = align_streams(streams, kin)
    e = timing["streams"]["imu"]
    assert e["offset_s"] is None and "imu" not in aligned and e["reason"].startswith("low confidence")
    refused = e["refused"]
    assert refused["match"] < 0.05 and abs(refused["offset_s"] - 1.5) > 0.1      # it was wrong
    assert "is below min_match 0.5" in e["reason"]
    aligned, timing = align_streams(streams, kin, accept=("imu",))        # asked for explicitly
    e = timing["streams"]["imu"]
    assert "imu" in aligned and e["offset_s"] == refused["offset_s"] and e["low_confidence_accepted"] is True
    aligned, timing = align_streams(streams, kin, manual={"accept_low_confidence": ["imu"]})   # or in [timing]
    assert "imu" in aligned and timing["streams"]["imu"]["low_confidence_accepted"] is True
    # the right tool: confident, and applied
    aligned, timing = align_streams(streams, true_kin)
    assert "imu" in aligned and timing["streams"]["imu"]["confidence"] > 0.9
    assert _errors(timing, truth)["imu"] < 1e-4


def test_manual_drift_only_fixes_the_drift_and_estimates_the_offset(kin):
    motion = triangle(loops=1)
    clocks = _clocks(motion, {"tracker": (2.75, 60.0)})
    streams, truth = cartesian_run(kin, motion, clocks, seed=7)
    _, timing = align_streams(streams, kin, manual={"tracker_drift_ppm": 60.0})
    e = timing["streams"]["tracker"]
    assert e["drift_ppm"] == 60.0 and e["manual"] is True and "manual drift" in e["method"]
    assert _errors(timing, truth)["tracker"] < 5e-5


def test_bad_timing_keys_are_config_errors_naming_the_key(kin):
    motion = triangle(loops=1)
    streams, _ = cartesian_run(kin, motion, _clocks(motion, {"imu": (0.1, 0.0)}), seed=8)
    with pytest.raises(ConfigError) as exc:
        align_streams(streams, kin, manual={"imu_ofset_s": 1.0})
    assert exc.value.exit_code == 2 and exc.value.key == "timing.imu_ofset_s" and "imu_offset_s" in str(exc.value)
    with pytest.raises(ConfigError) as exc:
        align_streams(streams, kin, manual={"imu_offset_s": "1.0"})
    assert "expected a number" in str(exc.value)
    with pytest.raises(ConfigError):
        align_streams(streams, kin, manual={"gps_offset_s": 1.0})
    with pytest.raises(ConfigError):
        align_streams(streams, kin, manual={"max_offset_s": -1.0})
    # a device the lab's template names but this run lacks is noted, not an error
    _, timing = align_streams(streams, kin, manual={"tracker_offset_s": 1.0, "max_offset_s": 2.0})
    assert timing["unused_manual"] == ["tracker"] and timing["streams"]["imu"]["search_range_s"] == 2.0


def test_robot_stream_is_required(kin):
    with pytest.raises(AlignmentError, match="robot"):
        align_streams({"imu": pl.DataFrame({"t_ns": [1, 2]})}, kin)


def test_clocks_far_apart_are_searched_over_the_whole_overlap(kin):
    # the tracker clock counts from 1e6 s: no offset within +/-5 s can overlap the robot's
    motion = triangle(loops=1)
    clocks = _clocks(motion, {"tracker": (-1e6 + 0.123, 10.0)})
    streams, truth = cartesian_run(kin, motion, clocks, seed=9)
    _, timing = align_streams(streams, kin)
    e = timing["streams"]["tracker"]
    assert e["search_range_s"] is None and "more than 5 s" in e["note"]
    assert _errors(timing, truth)["tracker"] < 1e-4


def joint_space_run(kin):
    """Streams and truth for a joint-space motion that turns the tool (see the test below)."""
    home = np.array([0.0, -1.7, 1.9, -1.77, -1.57, 0.0])
    moves = np.random.default_rng(11).uniform(-0.15, 0.15, (8, 6))
    pts = [home, *(home + m for m in moves), home]
    motion = Motion(pts, v=0.5, A=3.0, J=60.0, pause=0.4, start=1.0, end=1.0)
    off = {"imu": (0.8, 70.0), "optical": (-2.2, -90.0), "tracker": (4.4, 100.0)}
    clocks = _clocks(motion, off)
    rng = np.random.default_rng(10)
    tr = np.arange(0.0, motion.T, 0.002)
    q, _, _ = motion(tr)
    streams = {"robot": pl.DataFrame({"t_ns": _ns(tr), **{f"actual_q_{i}": q[:, i] + rng.normal(0, 5e-6, tr.size)
                                                           for i in range(6)}})}
    truth = {}
    td, tref, truth["imu"] = _dev_times(clocks["imu"], 100.0)
    # an Xsens sample is the mean specific force over the 10 ms interval centred on its stamp
    f = _xsens_interval_mean(motion, tref, lambda a, b, c: kin.specific_force(a, b, c, "imu"))
    f += rng.normal(0, 0.003, f.shape)
    streams["imu"] = pl.DataFrame({"t_ns": _ns(td), "acc_x": f[:, 0], "acc_y": f[:, 1], "acc_z": f[:, 2]})
    td, tref, truth["optical"] = _dev_times(clocks["optical"], 490.0)
    qo, vo, _ = motion(tref)
    vel = np.zeros((td.size, 2))
    for k, name in enumerate(kin.optical_names):
        for i, (a, b) in enumerate(zip(qo, vo)):
            v = kin.velocity(a, b, name)[:3]          # base axes
            v[2] = 0.0                                # the sheet (base xy-plane) only moves in-plane
            vel[i, k] = v @ kin.pose(a, name)[:3, 0]  # along the sensor's measuring axis
    # the sensors see the sheet move past them: the opposite sign of their own velocity
    streams["optical"] = pl.DataFrame({"t_ns": _ns(td), "velocity_1": -vel[:, 0] + rng.normal(0, 5e-4, td.size),
                                       "velocity_2": -vel[:, 1] + rng.normal(0, 5e-4, td.size)})
    td, tref, truth["tracker"] = _dev_times(clocks["tracker"], 490.0)
    qt, _, _ = motion(tref)
    Rt, tt = T_TRACKER_BASE
    smr = kin.positions(qt, "smr") @ Rt.T + tt + rng.normal(0, 1e-5, (td.size, 3))
    streams["tracker"] = pl.DataFrame({"t_ns": _ns(td), "x": smr[:, 0], "y": smr[:, 1], "z": smr[:, 2]})
    return streams, truth


def test_fk_fallback_and_rotating_tool_with_pinocchio_signals(kin):
    """A joint-space motion that turns the tool; devices from Pinocchio's own frame kinematics.

    The robot table carries only actual_q, so the reference comes from FK; the device
    signals come from kin.velocity / kin.specific_force with the analytic joint rates, an
    independent path from the estimator's numeric differentiation of poses. Device noise is
    a quarter of Table 2's so that this checks the geometry (a bias would show), not the
    noise (test_reported_uncertainty_covers_the_error does that).
    """
    streams, truth = joint_space_run(kin)
    _, timing = align_streams(streams, kin)
    assert timing["streams"]["robot"]["source"] == "fk"
    errs = _errors(timing, truth)
    assert max(errs.values()) < 1e-4, errs
    assert timing["streams"]["optical"]["sign"] == {"velocity_1": -1, "velocity_2": -1}



def test_rpd_at_the_flange_is_detected_and_corrected(kin):
    # the controller reports the flange (TCP not configured): the estimator notices via FK
    home = np.array([0.0, -1.7, 1.9, -1.77, -1.57, 0.0])
    pts = [home, home + [0.15, 0.05, -0.05, 0.1, 0.0, 0.2], home]
    motion = Motion(pts, v=0.4, A=3.0, J=60.0)
    clocks = _clocks(motion, {"tracker": (0.321, 0.0)})
    tr = np.arange(0.0, motion.T, 0.002)
    q, _, _ = motion(tr)
    T = kin.poses(q, "flange")
    rv = Rotation.from_matrix(T[:, :3, :3]).as_rotvec()
    cols = {"t_ns": _ns(tr), **{f"actual_q_{i}": q[:, i] for i in range(6)},
            **{f"actual_TCP_pose_{i}": T[:, i, 3] for i in range(3)},
            **{f"actual_TCP_pose_{3 + i}": rv[:, i] for i in range(3)}}
    td, tref, tr_truth = _dev_times(clocks["tracker"], 490.0)
    qt, _, _ = motion(tref)
    smr = kin.positions(qt, "smr")
    streams = {"robot": pl.DataFrame(cols),
               "tracker": pl.DataFrame({"t_ns": _ns(td), "x": smr[:, 0], "y": smr[:, 1], "z": smr[:, 2]})}
    _, timing = align_streams(streams, kin)
    assert "not the tool's TCP" in timing["streams"]["robot"]["note"]
    assert _errors(timing, {"tracker": tr_truth})["tracker"] < 1e-4
    assert timing["streams"]["tracker"]["rms_m"] < 1e-6


def test_clock_estimate_refuses_mapping_without_offset():
    est = ClockEstimate(None, None, 0.0, "x", 0.0, None, 0, reason="no motion: test")
    with pytest.raises(AlignmentError, match="no motion"):
        est.to_ref(1.0)
    assert TimingConfig().max_offset_s == 5.0


# --- memory-lean internals: the same numbers as the straightforward computation --------------
@pytest.mark.parametrize("coefficient_bytes", [KnotSpline.COEFFICIENT_BYTES, 0])
def test_knot_spline_equals_scipy_cubic_spline_to_the_bit(coefficient_bytes, monkeypatch):
    """KnotSpline keeps only the knot slopes and evaluates in blocks; it must give exactly
    CubicSpline's numbers (multi-column, uneven knots, beyond the ends, on the knots), with its
    interval coefficients computed once (small splines) or at each evaluation (large ones)."""
    from scipy.interpolate import CubicSpline

    monkeypatch.setattr(KnotSpline, "COEFFICIENT_BYTES", coefficient_bytes)
    rng = np.random.default_rng(12)
    # (with exactly 3 knots scipy solves a dense system whose last bits depend on the column count)
    for x in (0.3 + 0.002 * np.arange(5000), np.sort(rng.uniform(0.0, 10.0, 777)),
              np.array([0.0, 0.5, 1.5, 1.6]), np.array([1.0, 2.0])):
        y = rng.normal(size=(x.size, 4)).cumsum(axis=0)
        at = np.concatenate([rng.uniform(x[0] - 0.05, x[-1] + 0.05, 3000), x, x[::-1]])
        mine = KnotSpline(x, y[:, :3])        # a view whose rows are not contiguous, as the fit's basis
        assert (mine.coefficients is None) == (coefficient_bytes == 0)
        mine.BLOCK = 333                      # several blocks, one ending mid-way
        ref = CubicSpline(x, y[:, :3], axis=0)
        np.testing.assert_array_equal(mine(at), ref(at))
        values, slopes = mine(at, slopes=True)   # the derivative beside the same values
        np.testing.assert_array_equal(values, ref(at))
        np.testing.assert_allclose(slopes, ref(at, 1), rtol=1e-9, atol=1e-9 * np.abs(ref(at, 1)).max())


def test_problem_shares_spline_columns_and_predicts_as_the_stacked_spline():
    """The IMU's extra regressors are its other axes: one spline column per distinct series,
    and the prediction equals CubicSpline of the stacked (M, C, K) array bit for bit."""
    from scipy.interpolate import CubicSpline

    rng = np.random.default_rng(13)
    t_ref = 0.002 * np.arange(4000)
    s_ref = rng.normal(size=(t_ref.size, 3)).cumsum(axis=0)
    extra = np.stack([s_ref[:, [1, 2]], s_ref[:, [0, 2]], s_ref[:, [0, 1]]], axis=1)
    extra[:5] = np.nan                        # NaN regressors count as 0
    t_dev = np.sort(rng.uniform(0.5, 7.5, 700))
    valid = np.ones(t_ref.size, bool)
    valid[-3:] = False                        # the prediction is filled linearly there
    basis, cols = regressor_basis(t_ref, s_ref, valid, extra)
    assert basis.shape[1] == 6               # 3 predictions + 3 regressors (they differ in the NaN rows)
    assert cols.tolist() == [[0, 1, 2], [3, 4, 2], [5, 4, 1]]
    prob = ClockProblem(t_ref, basis, cols, t_dev, rng.normal(size=(700, 3)), np.ones(700, bool), 4.0, "gain")
    filled = s_ref.copy()
    filled[-3:] = s_ref[-4]                   # np.interp holds the last valid value beyond it
    stacked = np.concatenate([filled[:, :, None], np.nan_to_num(extra)], axis=2)
    expect = CubicSpline(t_ref, stacked.reshape(t_ref.size, -1), axis=0)(
        t_dev + 0.01 + 30e-6 * (t_dev - 4.0)).reshape(700, 3, 3)
    got = prob.predict(0.01, 30.0)
    np.testing.assert_array_equal(got, expect)
    assert got.flags["C_CONTIGUOUS"]


@pytest.mark.parametrize("nuisance", ["gain", "rigid"])
def test_residual_jacobian_is_the_derivative_of_the_refitted_residual(nuisance):
    """The fit's analytic Jacobian by (offset s, drift ppm) equals central differences of the
    residuals with the nuisance refitted at each point (gain: exactly, up to the differences'
    own error; rigid: its first-order part, off by the residual's size), the gradient J^T r
    in both, and with the nuisance held the plain derivative."""
    rng = np.random.default_rng(31)
    t_ref = np.arange(0.0, 20.0, 0.002)
    s_ref = np.column_stack([np.interp(t_ref, np.arange(0.0, 20.5, 0.25), rng.normal(size=82)) for _ in range(3)])
    t_dev = np.arange(0.5, 19.5, 0.01)
    truth = np.column_stack([np.interp(t_dev + 0.012 + 40e-6 * (t_dev - 10.0), t_ref, s_ref[:, c]) for c in range(3)])
    if nuisance == "gain":
        extra = np.stack([s_ref[:, [1, 2, 0]] ** 2, s_ref[:, [2, 0, 1]]], axis=2)
        y = 2.0 * truth + 0.3
    else:
        extra = None
        R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
        y = truth @ R.T + np.array([1.0, -2.0, 0.5])
    y = y + rng.normal(0.0, 0.01, y.shape)
    basis, cols = regressor_basis(t_ref, s_ref, np.ones(t_ref.size, bool), extra)
    prob = ClockProblem(t_ref, basis, cols, t_dev, y, np.ones(t_dev.size, bool), 10.0, nuisance)
    o, d = 0.0105, 20.0
    r, J = prob.residual_jacobian(o, d)
    np.testing.assert_array_equal(r, prob.residual(o, d))
    rtol = 1e-5 if nuisance == "gain" else 2e-2
    for p, (ho, hd) in enumerate([(1e-6, 0.0), (0.0, 0.1)]):
        fd = (prob.residual(o + ho, d + hd) - prob.residual(o - ho, d - hd)) / (2.0 * (ho + hd))
        assert np.abs(J[..., p] - fd).max() <= rtol * np.abs(fd).max()
        assert float((J[..., p] * r).sum()) == pytest.approx(float((fd * r).sum()), rel=1e-4, abs=1e-9)
    held = prob.fit(o, d)[0]
    _, Jh = prob.residual_jacobian(o, d, fixed=held)
    fd = (prob.residual(o + 1e-6, d, None, held) - prob.residual(o - 1e-6, d, None, held)) / 2e-6
    assert np.abs(Jh[..., 0] - fd).max() <= 1e-5 * np.abs(fd).max()


def test_reference_motion_in_blocks_equals_one_block(kin, monkeypatch):
    """Poses are computed and interpolated block by block; any block size gives the same grid."""
    motion = triangle(loops=1)
    streams, _ = cartesian_run(kin, motion, {}, seed=14)
    rpd = streams["robot"]
    rpd = pl.concat([rpd.slice(0, 900), rpd.slice(960, rpd.height)])        # a 0.12 s gap
    rpd = rpd.with_columns(pl.when(pl.int_range(pl.len()) % 101 == 7).then(None)
                           .otherwise(pl.col("actual_TCP_pose_4")).alias("actual_TCP_pose_4"))
    fk, _ = joint_space_run(kin)
    for robot in (rpd, fk["robot"]):
        base = int(robot["t_ns"].min())
        whole = reference_motion(robot, kin, base)
        monkeypatch.setattr(timing_reference, "POSE_BLOCK", 37)
        pieces = reference_motion(robot.sample(fraction=1.0, shuffle=True, seed=1), kin, base)
        monkeypatch.undo()
        for a, b in ((whole.t, pieces.t), (whole.p_tool, pieces.p_tool), (whole.R_tool, pieces.R_tool),
                     (whole.valid, pieces.valid)):
            np.testing.assert_array_equal(a, b)
        assert not whole.valid.all() if robot is rpd else whole.source == "fk"


# --- an IMU without acceleration ---------------------------------------------------------------
def _turning_imu_run(kin, seed=15):
    """A joint-space motion that turns the tool (up to 0.6 rad/s); what an IMU clocked 0.8 s
    behind and 70 ppm fast outputs besides acceleration: rate of turn in its own frame (mean
    over the 10 ms sample, Pinocchio's frame velocity) and its orientation in a navigation
    frame that is not the robot's (turned 40 deg about z), with 0.1 mrad of noise."""
    from fusionctl.core.kinematics import FRAMES_LOCAL

    home = np.array([0.0, -1.7, 1.9, -1.77, -1.57, 0.0])
    moves = np.random.default_rng(11).uniform(-0.15, 0.15, (8, 6))
    motion = Motion([home, *(home + m for m in moves), home], v=0.5, A=3.0, J=60.0, pause=0.4)
    rng = np.random.default_rng(seed)
    tr = np.arange(0.0, motion.T, 0.002)
    q, _, _ = motion(tr)
    robot = pl.DataFrame({"t_ns": _ns(tr), **{f"actual_q_{i}": q[:, i] + rng.normal(0, 5e-6, tr.size)
                                              for i in range(6)}})
    td, tref, truth = _dev_times(_clocks(motion, {"imu": (0.8, 70.0)})["imu"], 100.0)
    gyr = _xsens_interval_mean(motion, tref, lambda a, b, c: kin.velocity(a, b, "imu", FRAMES_LOCAL)[3:])
    qo, _, _ = motion(tref)
    R_nav_imu = (Rotation.from_euler("z", 40, degrees=True) * Rotation.from_matrix(kin.poses(qo, "imu")[:, :3, :3])
                 * Rotation.from_rotvec(rng.normal(0.0, 1e-4, (td.size, 3))))
    gyr += np.array([0.003, 0.0, -0.002]) + rng.normal(0.0, 2e-3, gyr.shape)     # bias and noise
    return robot, td, truth, gyr, R_nav_imu


@pytest.mark.parametrize("signal", ["gyr", "gyr_empty_acc", "quat", "mat", "mat_transposed", "euler"])
def test_imu_without_acceleration_is_aligned_from_its_rotation(kin, signal):
    robot, td, truth, gyr, R = _turning_imu_run(kin)
    quat, M, eul = R.as_quat(), R.as_matrix(), R.as_euler("ZYX")   # scipy: scalar last; yaw, pitch, roll
    nan = np.full(td.size, np.nan)
    cols = {"gyr": {"gyr_x": gyr[:, 0], "gyr_y": gyr[:, 1], "gyr_z": gyr[:, 2]},
            # exported but empty acceleration columns (NaN, as MT Manager 2022 writes them) do not count
            "gyr_empty_acc": {"acc_x": nan, "acc_y": nan, "acc_z": nan,
                              "gyr_x": gyr[:, 0], "gyr_y": gyr[:, 1], "gyr_z": gyr[:, 2]},
            "quat": {"quat_w": quat[:, 3], "quat_x": quat[:, 0], "quat_y": quat[:, 1], "quat_z": quat[:, 2]},
            "mat": {f"mat_{i + 1}{j + 1}": M[:, i, j] for i in range(3) for j in range(3)},
            # the other convention (world to sensor): the angular speed is the same
            "mat_transposed": {f"mat_{i + 1}{j + 1}": M[:, j, i] for i in range(3) for j in range(3)},
            "euler": {"euler_roll": eul[:, 2], "euler_pitch": eul[:, 1], "euler_yaw": eul[:, 0]}}[signal]
    imu = pl.DataFrame({"t_ns": _ns(td), "packet_counter": np.arange(td.size), **cols})
    aligned, timing = align_streams({"robot": robot, "imu": imu}, kin)
    e = timing["streams"]["imu"]
    err = _errors(timing, {"imu": truth})["imu"]
    assert err < 2.5e-4 and err < 3.0 * e["mapping_sigma_s"], (err, e["mapping_sigma_s"])
    assert e["confidence"] > 0.9 and e["correlation"] > 0.99
    if signal.startswith("gyr"):
        assert e["method"].startswith("xcorr imu angular rate (gyr_x..z) + least-squares offset+drift")
        assert e["rms_rad_s"] < 3e-3 and "rms_m" not in e       # the gyro noise (2 mrad/s) plus the lag model
    else:
        kind = signal.split("_")[0]
        assert e["method"].startswith(f"xcorr imu angular speed from orientation ({kind}_*)")
        assert e["gain"][0] == pytest.approx(1.0, abs=0.03)
    np.testing.assert_array_equal(aligned["imu"]["t_device_ns"].to_numpy(), imu["t_ns"].to_numpy())


def test_orientation_only_imu_needs_the_robot_to_turn_it(kin):
    # triangles with the tool pointing down: the TCP moves, the orientation never changes
    motion = triangle(loops=2)
    streams, truth = cartesian_run(kin, motion, _clocks(motion, {"imu": (0.5, 0.0)}), seed=16)
    q = Rotation.from_matrix(R_DOWN @ _tool_frame(kin, "imu")[:3, :3]).as_quat()
    imu = streams["imu"].select("t_ns", "packet_counter").with_columns(
        **{f"quat_{a}": pl.lit(float(q[i])) for a, i in (("w", 3), ("x", 0), ("y", 1), ("z", 2))})
    aligned, timing = align_streams({"robot": streams["robot"], "imu": imu}, kin)
    e = timing["streams"]["imu"]
    assert e["offset_s"] is None and e["confidence"] == 0.0 and "imu" not in aligned
    assert e["reason"].startswith("no rotation: the robot never turns the imu faster than 0.02 rad/s during "
                                  "the robot recording (max "), e["reason"]
    assert e["reason"].endswith("rad/s); without acceleration the imu is aligned from its rotation")
    assert e["method"] == "xcorr imu angular speed from orientation (quat_*)"


def test_imu_with_nothing_to_compare_says_why(kin):
    motion = triangle(loops=1)
    streams, _ = cartesian_run(kin, motion, _clocks(motion, {"imu": (0.5, 0.0)}), seed=17)
    mag_only = streams["imu"].select("t_ns", "packet_counter", mag_x=pl.lit(0.3), mag_y=pl.lit(0.0),
                                     mag_z=pl.lit(-0.5))
    aligned, timing = align_streams({"robot": streams["robot"], "imu": mag_only}, kin)
    e = timing["streams"]["imu"]
    assert e["offset_s"] is None and e["method"] == "none" and "imu" not in aligned
    assert e["reason"] == ("the imu stream has no acceleration (acc_x..z), angular rate (gyr_x..z) or "
                           "orientation (quat_*, mat_*, euler_*) to compare with the robot's motion")
    # with a manual offset it is still aligned, by that offset
    aligned, timing = align_streams({"robot": streams["robot"], "imu": mag_only}, kin,
                                    manual={"imu_offset_s": 0.5})
    assert timing["streams"]["imu"]["manual"] is True and timing["streams"]["imu"]["automatic"]["offset_s"] is None
    assert (aligned["imu"]["t_ns"] - aligned["imu"]["t_device_ns"]).to_list() == [500_000_000] * mag_only.height


_HEAP_TRIM_CHILD = """
import json, os
import numpy as np
from fusionctl.core.memory import release_free_memory

def rss_mb():
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20

if not os.path.exists("/proc/self/statm") or not release_free_memory():
    print(json.dumps(None))
else:
    big = np.ones(20_000_000 // 8)
    del big                                   # raises glibc's mmap threshold to 20 MB
    kept, freed = [], []
    for k in range(24):                       # every fourth block stays: the heap cannot shrink from its top
        (kept if k % 4 == 0 else freed).append(np.ones(14_000_000 // 8))
    freed.clear()                             # 18 x 14 MB = 240 MB freed
    before = rss_mb()
    trimmed = release_free_memory()
    print(json.dumps([before, rss_mb(), trimmed]))
"""


def test_release_free_memory_returns_freed_heap_to_the_os():
    """glibc serves 14 MB arrays (a one-hour log's columns) from its heap once its mmap
    threshold has risen, and keeps them resident after they are freed; the trim returns them.
    In a fresh process: the threshold's history is the process's own (a test process's earlier
    allocations, or a library's mallopt, can fix it where the arrays would be mmapped)."""
    import subprocess
    import sys

    from tests.support.processes import child_env

    env = child_env()
    env.pop("MALLOC_MMAP_THRESHOLD_", None)
    env.pop("MALLOC_TRIM_THRESHOLD_", None)
    out = subprocess.run([sys.executable, "-c", _HEAP_TRIM_CHILD], capture_output=True, text=True,
                         env=env, check=True).stdout
    result = json.loads(out.strip().splitlines()[-1])
    if result is None:
        pytest.skip("needs Linux with glibc")
    before, after, trimmed = result
    assert trimmed is True
    assert before - after > 180.0


# --- the array-only core and the stage around it -------------------------------------------------
def test_timing_core_imports_neither_polars_nor_config_io_or_jsonsafe():
    """core/timing and core/resample work on arrays: importing them loads no table or config code."""
    import subprocess
    import sys

    code = ("import sys, fusionctl.core.timing, fusionctl.core.resample, fusionctl.core.latency; "
            "bad = [m for m in sys.modules if m == 'polars' or m.startswith(('polars.', 'fusionctl.io')) "
            "or m in ('fusionctl.config', 'fusionctl.jsonsafe', 'fusionctl.rundir')]; print(bad)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout


def test_core_estimate_device_on_arrays_equals_the_stage_on_tables(kin):
    """estimate_device (arrays + DeviceSignals) gives the stage's estimate_stream result bit for
    bit; the signals hand their big arrays over (take_arrays) so that the fit can free them."""
    from fusionctl.core.timing.estimate import estimate_device
    from fusionctl.core.timing.signals import tracker_signals
    from fusionctl.stages.align import clock_json, estimate_stream

    motion = triangle(loops=2)
    streams, truth = cartesian_run(kin, motion, _clocks(motion, {"tracker": (0.7, 50.0)}), seed=21)
    robot, tracker = streams["robot"], streams["tracker"]
    base = int(robot["t_ns"].min())
    ref = reference_motion(robot, kin, base)
    cfg = TimingConfig()
    t_dev = (tracker["t_ns"].to_numpy() - base) * 1e-9
    xyz = tracker.select("x", "y", "z").fill_null(np.nan).to_numpy()
    sig = tracker_signals(ref, xyz, cfg, t_dev)
    assert sig.nuisance == "rigid" and sig.s_dev.shape == (t_dev.size, 3)
    est = estimate_device("tracker", t_dev, sig, ref, cfg)
    assert sig.s_ref is None and sig.s_dev is None and sig.coarse_ref is None   # handed over
    staged = estimate_stream("tracker", tracker, ref, kin, cfg)
    assert json.dumps(clock_json(est), sort_keys=True) == json.dumps(clock_json(staged), sort_keys=True)
    off, drift, epoch, td = truth["tracker"]
    assert mapping_error_s(est.offset_s, est.drift_ppm, est.epoch_device_s, off, drift, epoch, td) < 2e-4


def test_refine_converges_to_the_least_squares_minimum():
    """The offset/drift fit (scipy least_squares) ends where the cost is smallest: moving the
    solution by a hundredth of its own sigma, in offset or drift, only raises the cost."""
    from fusionctl.core.timing.refine import ClockProblem, refine, regressor_basis

    rng = np.random.default_rng(22)
    t_ref = np.arange(0.0, 20.0, 0.002)
    s_ref = np.interp(t_ref, np.arange(0.0, 20.5, 0.25), rng.normal(size=82))[:, None]
    t_dev = np.arange(0.5, 19.5, 0.01)
    truth_off, truth_drift, epoch = 0.0123, 40.0, 10.0
    y = 2.0 * np.interp(t_dev + truth_off + truth_drift * 1e-6 * (t_dev - epoch), t_ref, s_ref[:, 0]) + 0.3
    y = (y + rng.normal(0.0, 0.01, t_dev.size))[:, None]
    basis, cols = regressor_basis(t_ref, s_ref, np.ones(t_ref.size, bool), None)
    prob = ClockProblem(t_ref, basis, cols, t_dev, y, np.ones(t_dev.size, bool), epoch, "gain")
    x = refine(prob, 0.010, 0.0, fit_drift=True, max_drift_ppm=1000.0)
    assert x[0] == pytest.approx(truth_off, abs=2e-4) and x[1] == pytest.approx(truth_drift, abs=30.0)

    def cost(o, d):
        r = prob.residual(o, d)
        return float((r * r).sum())

    best = cost(*x)
    for do, dd in ((1e-7, 0.0), (-1e-7, 0.0), (0.0, 0.05), (0.0, -0.05)):
        assert cost(x[0] + do, x[1] + dd) > best


@pytest.mark.parametrize("nuisance", ["gain", "rigid"])
def test_fit_sums_in_blocks_equal_the_sums_of_the_whole_jacobian(nuisance, monkeypatch):
    """The fit takes J^T J, J^T r, |r|^2 and the time blocks' scores summed over blocks of
    samples (the Jacobian's projection known only at the end): they equal those of the whole
    residual and Jacobian (themselves checked against finite differences above), with the
    nuisance refitted or held, on all samples or a mask."""
    import fusionctl.core.timing.refine as refine_mod

    monkeypatch.setattr(refine_mod, "SUM_BLOCK", 317)        # several blocks, one ending mid-way
    rng = np.random.default_rng(32)
    t_ref = np.arange(0.0, 20.0, 0.002)
    s_ref = np.column_stack([np.interp(t_ref, np.arange(0.0, 20.5, 0.25), rng.normal(size=82)) for _ in range(3)])
    t_dev = np.arange(0.5, 19.5, 0.01)
    truth = np.column_stack([np.interp(t_dev + 0.012, t_ref, s_ref[:, c]) for c in range(3)])
    extra = np.stack([s_ref[:, [1, 2, 0]] ** 2], axis=2) if nuisance == "gain" else None
    y = (2.0 * truth + 0.3 if nuisance == "gain" else truth[:, [1, 0, 2]] * [1.0, -1.0, 1.0] + 0.5)
    y = y + rng.normal(0.0, 0.01, y.shape)
    basis, cols = regressor_basis(t_ref, s_ref, np.ones(t_ref.size, bool), extra)
    prob = ClockProblem(t_ref, basis, cols, t_dev, y, np.ones(t_dev.size, bool), 10.0, nuisance)
    mask = rng.uniform(size=t_dev.size) > 0.1
    held = prob.fit(0.0105, 20.0)[0]
    for m, fixed in ((None, None), (mask, None), (mask, held)):
        r, J = prob.residual_jacobian(0.0105, 20.0, m, fixed)
        s = prob.sums(0.0105, 20.0, m, fixed, block_s=0.5)
        t = t_dev if m is None else t_dev[m]
        block = np.floor((t - t[0]) / 0.5).astype(int)
        scores = np.zeros((block.max() + 1, 2))
        np.add.at(scores, block, np.einsum("ncp,nc->np", J, r))
        assert s.n == r.size and s.cost == pytest.approx(float((r * r).sum()), rel=1e-12)
        scale = np.sqrt(np.diag(s.A))
        np.testing.assert_allclose(s.A, np.einsum("ncp,ncq->pq", J, J), rtol=1e-9)
        np.testing.assert_allclose(s.g / scale, np.einsum("ncp,nc->p", J, r) / scale, rtol=1e-7,
                                   atol=1e-9 * np.sqrt(s.cost))
        np.testing.assert_allclose(s.scores / scale, scores / scale, rtol=1e-7, atol=1e-9 * np.sqrt(s.cost))


def test_gauss_newton_ends_where_scipy_least_squares_ends():
    """The fit's minimiser on J^T J and J^T r alone stops where scipy's trust-region method
    on the whole residual vector does (the same tolerances), inside and against a bound."""
    from scipy.optimize import least_squares

    from fusionctl.core.timing.gauss_newton import minimise

    t = np.linspace(0.0, 4.0, 400)
    y = 1.5 * np.exp(-0.7 * t) + 0.01 * np.random.default_rng(33).normal(size=t.size)

    def fun(x):
        return y - x[0] * np.exp(-x[1] * t)

    def jac(x):
        e = np.exp(-x[1] * t)
        return np.column_stack([-e, x[0] * t * e])

    def normal(x):
        r, J = fun(x), jac(x)
        return float(r @ r), J.T @ J, J.T @ r

    for lo, hi in ((np.array([-10.0, -10.0]), np.array([10.0, 10.0])), (np.array([0.0, 0.0]), np.array([1.2, 5.0]))):
        ref = least_squares(fun, [1.0, 0.1], jac=jac, bounds=(lo, hi), method="trf", x_scale="jac",
                            xtol=1e-10, ftol=1e-10, gtol=1e-10).x
        mine = minimise(normal, np.array([1.0, 0.1]), lo, hi, 1e-10)
        np.testing.assert_allclose(mine, ref, rtol=1e-6, atol=1e-8)


def test_autocorrelation_time_from_the_first_lags_equals_the_full_autocorrelation(monkeypatch):
    """noise_scale takes the autocorrelation over blocks and only up to its first lag at or
    below 0 (doubling the lags while it stays positive): the same tau as the whole
    autocorrelation's, on short and long-correlated residuals."""
    from scipy import signal

    import fusionctl.core.timing.refine as refine_mod

    monkeypatch.setattr(refine_mod, "ACF_BLOCK", 1000)      # several blocks
    monkeypatch.setattr(refine_mod, "ACF_LAGS", 16)         # and a few doublings
    rng = np.random.default_rng(34)
    e = rng.normal(size=4321)
    direct = signal.correlate(e, e, mode="full", method="direct")[e.size - 1:]
    np.testing.assert_allclose(refine_mod.autocorrelation(e, 300), direct[:300], atol=1e-9 * direct[0])
    for width in (1, 9, 400):
        r = np.column_stack([np.convolve(rng.normal(size=6000), np.ones(width) / width, "same"), rng.normal(size=6000)])
        taus = []
        for c in range(2):
            x = r[:, c] - r[:, c].mean()
            ac = signal.correlate(x, x, mode="full", method="direct")[x.size - 1:] / float(x @ x)
            stop = int(np.flatnonzero(ac[1:] <= 0)[0]) + 1
            taus.append(1.0 + 2.0 * ac[1:stop].sum())
        s2, tau = refine_mod.noise_scale(r)
        assert s2 == pytest.approx(float((r * r).mean()), rel=1e-12)
        assert tau == pytest.approx(max(1.0, *taus), rel=1e-9)
