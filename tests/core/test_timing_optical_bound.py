"""The optical DAQ's clock estimate is efficient, and the 0.5 ms target is below what the data give.

The Cramér-Rao bound (fusionctl.core.clock_bounds) is computed from the TRUE motion of a
simulated run: link-side joint angles of truth.parquet through the true robot and sensing unit,
each sensor's true gain and slip factor, the noise of run.toml's [simulation.optical]. The
estimator (fusionctl.core.timing, from RPD and the nominal tool only) is run on many noise
realisations of one motion: a noise-free simulation plus the simulator's noise model (white
velocity noise integrated into distance, micrometre steps), checked against the same seed's
noisy simulation. Its errors must match its stated 1-sigma (z-scores) and the bound (within
1.3x: efficient), so a regression of the estimator or of its uncertainty fails here.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from tests.support.slow import slow_setup
from scipy.interpolate import CubicSpline

from fusionctl.core.clock_bounds import (
    clock_bound, optical_clock_bound, optical_regressors, probability_all_within, sigma_needed,
)
from fusionctl.core.kinematics import RobotKinematics
from fusionctl.core.timing.clock import TimingConfig, mapping_error_s
from fusionctl.io import detect
from fusionctl.io.parquet import read_table
from fusionctl.robots import load_robot, load_tool
from fusionctl.sim import simulate_campaign
from fusionctl.sim.spec import single_path_spec
from fusionctl.sim.truth import true_robot
from fusionctl.rundir import RunDir
from fusionctl.stages.align import estimate_stream, reference_motion

TARGET_S = 5e-4
REALISATIONS = 40
PATHS = {"triangle_150": ("triangle", 150.0, 1), "circle_150": ("circle", 150.0, 1)}


# --- the bound itself, against independent derivations -------------------------------------------

def _sine_fisher(t, A, w, sigma, epoch, prior_ppm=None):
    """Full Fisher matrix of y = b sin(w u) + a, u = t + off + d 1e-6 (t - epoch), by finite differences."""
    def mean(theta):
        off, d, b, a = theta
        return b * np.sin(w * (t + off + d * 1e-6 * (t - epoch))) + a
    theta0 = np.array([0.0, 0.0, A, 0.0])
    steps = np.array([1e-7, 1e-2, 1e-6, 1e-6])
    J = np.column_stack([(mean(theta0 + e) - mean(theta0 - e)) / (2 * s)
                         for e, s in zip(np.diag(steps), steps)])
    F = J.T @ J / sigma ** 2
    if prior_ppm:
        F[1, 1] += 1.0 / prior_ppm ** 2
    return F


def test_bound_of_a_sine_matches_the_closed_form_and_the_full_fisher_matrix():
    fs, A, f, sigma = 490.0, 0.1, 0.5, 7e-3
    w = 2 * math.pi * f
    t = np.arange(int(8 / f * fs)) / fs          # 8 whole periods: sin, cos and 1 orthogonal
    epoch = 0.5 * (t[0] + t[-1])
    slope = A * w * np.cos(w * t)
    b = clock_bound(t, slope, np.sin(w * t)[:, None, None], sigma=sigma, epoch_device_s=epoch)
    # offset alone: the gain and bias do not correlate with the slope over whole periods
    assert b.offset_sigma_s == pytest.approx(sigma / (A * w * math.sqrt(t.size / 2)), rel=2e-3)
    C = np.linalg.inv(_sine_fisher(t, A, w, sigma, epoch))
    assert b.offset_drift_sigma_s == pytest.approx(math.sqrt(C[0, 0]), rel=1e-4)
    assert b.drift_sigma_ppm == pytest.approx(math.sqrt(C[1, 1]), rel=1e-4)
    dt = t - epoch
    var = C[0, 0] + 2e-6 * dt * C[0, 1] + 1e-12 * dt * dt * C[1, 1]
    assert b.mapping_sigma_s == pytest.approx(math.sqrt(var.max()), rel=1e-4)
    bp = clock_bound(t, slope, np.sin(w * t)[:, None, None], sigma=sigma, epoch_device_s=epoch, drift_prior_ppm=50.0)
    Cp = np.linalg.inv(_sine_fisher(t, A, w, sigma, epoch, prior_ppm=50.0))
    assert bp.drift_sigma_ppm == pytest.approx(math.sqrt(Cp[1, 1]), rel=1e-4) and bp.drift_sigma_ppm < 50.0
    # two channels of half the noise variance each hold twice the information
    two = clock_bound(t, np.column_stack([slope, slope]), None, sigma=[sigma, sigma], epoch_device_s=epoch)
    one = clock_bound(t, slope, None, sigma=sigma, epoch_device_s=epoch)
    assert two.offset_sigma_s == pytest.approx(one.offset_sigma_s / math.sqrt(2), rel=1e-9)


def test_a_circle_at_constant_speed_does_not_time_a_sensor_with_an_unknown_misalignment():
    # along a circle the velocity along the axis, delayed, is the velocity across it: with the
    # cross-talk term in the nuisance the offset is not identifiable (docs/timing.md)
    fs, r, speed = 490.0, 0.05, 0.15
    w = speed / r
    t = np.arange(int(3 * 2 * math.pi / w * fs)) / fs
    v = np.column_stack([-speed * np.sin(w * t), speed * np.cos(w * t), np.zeros(t.size)])
    axis = np.tile([1.0, 0.0, 0.0], (t.size, 1))
    v_a, terms = optical_regressors(v, axis)
    np.testing.assert_allclose(v_a, v[:, 0])
    np.testing.assert_allclose(terms[:, 2], v[:, 1], atol=1e-15)          # v_c: across the axis
    np.testing.assert_allclose(terms[:, 0], v[:, 0] * np.abs(v[:, 1]))   # v_a * v_t
    with_xt = optical_clock_bound(t, v[None], axis[None], t, t, sigma_m_s=7e-3)
    without = optical_clock_bound(t, v[None], axis[None], t, t, sigma_m_s=7e-3, crosstalk=False)
    closed = 7e-3 / (speed * w * math.sqrt(t.size / 2))   # an ideal sensor, gain and bias only
    assert closed <= without.offset_sigma_s < 1.5 * closed
    assert with_xt.offset_sigma_s > 1e3 * without.offset_sigma_s


def test_probability_of_all_runs_within_the_target():
    assert probability_all_within(1.0, [1.0]) == pytest.approx(0.682689, abs=1e-6)   # one sigma
    s = sigma_needed(TARGET_S, 25)
    assert probability_all_within(TARGET_S, [s] * 25) == pytest.approx(0.5, abs=1e-9)
    assert s == pytest.approx(TARGET_S / 2.2067, rel=1e-3)   # erf(z/sqrt2)^25 = 0.5 at z = 2.2067


# --- on simulated runs ---------------------------------------------------------------------------

def _streams(run: Path, scratch: Path) -> dict[str, pl.DataFrame]:
    doc = tomllib.loads((run / "run.toml").read_text())
    out = {}
    for name in ("robot", "optical"):
        dev = doc["devices"][name]
        stream = detect.read(run / dev["file"], name, dev["format"], dev.get("options"))
        if stream.table is not None:
            out[name] = stream.table
        else:
            dest = scratch / f"{run.parent.name}-{name}.parquet"
            stream.write(dest, {})
            out[name] = read_table(dest)[0]
    return out


def _true_bound(run: Path, t_dev: np.ndarray, epoch: float, prior_ppm: float):
    """The bound from the run's true motion, gains and noise (everything the estimator may not use)."""
    doc = tomllib.loads((run / "run.toml").read_text())
    opt_cfg = tomllib.loads(RunDir(run).simulation_toml.read_text())["simulation"]["optical"]
    df, meta = read_table(RunDir(run).truth)
    truth = meta["truth"]
    cal, tool = true_robot(truth, load_tool(doc["tool"]), compliance=False)
    kin = RobotKinematics(load_robot(doc["robot"]), cal, tool)
    q = df.select([f"q_{i}" for i in range(6)]).to_numpy()
    t_ns = df["t_ns"].to_numpy()
    t = (t_ns - t_ns[0]) * 1e-9
    vel, axes = [], []
    for name in kin.optical_names:
        T = kin.poses(q, name)
        vel.append(CubicSpline(t, T[:, :3, 3], axis=0)(t, 1))
        axes.append(T[:, :3, 0])
    # the simulator's sensor (OpticalConfig): v_a g (1 - c v_t / decorrelation speed - low-speed bias * slow)
    coef = [[g, -g * c / opt_cfg["decorrelation_speed_m_s"], -g * opt_cfg["low_speed_bias"], 0.0]
            for g, c in zip(truth["optical"]["scale"], truth["optical"]["decorrelation_factor"])]
    clock = truth["clocks"]["optical"]
    u = t_dev + clock["offset_s"] + clock["drift_ppm"] * 1e-6 * (t_dev - clock["epoch_device_s"]) - t_ns[0] * 1e-9
    inside = (u > t[0]) & (u < t[-1])
    return optical_clock_bound(t, np.array(vel), np.array(axes), u[inside], t_dev[inside],
                               sigma_m_s=opt_cfg["noise_m_s"], coefficients=coef,
                               rated_speed_m_s=opt_cfg["rated_speed_m_s"], epoch_device_s=epoch,
                               drift_prior_ppm=prior_ppm), opt_cfg, clock


def _errors(est, clock, t_dev):
    at_epoch = clock["offset_s"] + clock["drift_ppm"] * 1e-6 * (est.epoch_device_s - clock["epoch_device_s"])
    mapping = mapping_error_s(est.offset_s, est.drift_ppm, est.epoch_device_s, clock["offset_s"],
                              clock["drift_ppm"], clock["epoch_device_s"], t_dev)
    return est.offset_s - at_epoch, mapping


@pytest.fixture(scope="module", params=list(PATHS))
@slow_setup
def study(request, tmp_path_factory):
    path, feed, seed = PATHS[request.param]
    root = tmp_path_factory.mktemp(f"optical-{request.param}")
    runs = {}
    for label, noise in (("clean", {"optical": {"noise_m_s": 0.0}}), ("noisy", {})):
        simulate_campaign(single_path_spec(path, feed, 1, seed=seed, overrides=noise), root / label)
        runs[label] = next((root / label).glob("*/run.toml")).parent
    clean, noisy = _streams(runs["clean"], root), _streams(runs["noisy"], root)
    doc = tomllib.loads((runs["clean"] / "run.toml").read_text())
    kin = RobotKinematics(load_robot(doc["robot"]), tool=load_tool(doc["tool"]))
    robot = clean["robot"]
    ref = reference_motion(robot, kin, int(robot["t_ns"].min()))
    cfg = TimingConfig()
    opt = clean["optical"]
    t_dev = opt["t_ns"].to_numpy() * 1e-9
    est0 = estimate_stream("optical", opt, ref, kin, cfg)
    bound, opt_cfg, clock = _true_bound(runs["noisy"], t_dev, est0.epoch_device_s, cfg.drift_prior_ppm)
    rng = np.random.default_rng(20240)
    step = opt_cfg["noise_m_s"] / opt_cfg["rate_hz"]
    rows = []
    for i in range(REALISATIONS + 1):
        if i == 0:
            df = noisy["optical"]    # the simulator's own noise
        else:
            cols = []
            for k in (1, 2):
                w = rng.normal(0.0, step, opt.height)
                w[0] = 0.0
                d = opt[f"distance_{k}"].to_numpy() + np.cumsum(w)
                cols.append(pl.Series(f"distance_{k}", np.round(d * 1e6) * 1e-6))
            df = opt.with_columns(cols)
        est = estimate_stream("optical", df, ref, kin, cfg)
        assert est.ok, est.reason
        e_epoch, e_map = _errors(est, clock, t_dev)
        rows.append({"e_epoch": e_epoch, "e_map": e_map, "sigma": est.details["offset_sigma_s"],
                     "sigma_map": est.details["mapping_sigma_s"]})
    return {"label": request.param, "bound": bound, "clean_error": _errors(est0, clock, t_dev)[0],
            "results": pl.DataFrame(rows), "clean": opt, "noisy": noisy["optical"], "opt_cfg": opt_cfg}


@pytest.mark.slow
def test_simulated_noise_is_what_the_bound_assumes(study):
    # same seed, same motion and gains: the difference of the two recordings is the noise alone
    t = study["clean"]["t_ns"].to_numpy() * 1e-9
    for k in (1, 2):
        n = study["noisy"][f"distance_{k}"].to_numpy() - study["clean"][f"distance_{k}"].to_numpy()
        v = np.diff(n) / np.diff(t)
        assert np.std(v) == pytest.approx(study["opt_cfg"]["noise_m_s"], rel=0.05)
        assert abs(np.corrcoef(v[1:], v[:-1])[0, 1]) < 0.1     # white in velocity


@pytest.mark.slow
def test_the_half_millisecond_target_is_below_what_the_data_give(study):
    b = study["bound"]
    # no unbiased estimator has a spread below the bound; 25 runs within 0.5 ms need 0.23 ms
    assert b.offset_sigma_s > sigma_needed(TARGET_S, 25)
    assert b.mapping_sigma_s >= b.offset_drift_sigma_s >= 0.99 * b.offset_sigma_s
    # even six repetitions of this path alone stay within 0.5 ms less often than not
    assert probability_all_within(TARGET_S, [b.mapping_sigma_s] * 6) < 0.5


@pytest.mark.slow
def test_estimator_is_efficient(study):
    b, r = study["bound"], study["results"]
    spread = float(r["e_epoch"].std())
    stated = float(r["sigma"].median())
    # the stated 1-sigma is at the bound (not below it: that would be over-confident) and so is
    # the achieved spread (0.75x allows for the sampling error of 41 realisations)
    assert b.offset_drift_sigma_s * 0.95 < stated < 1.3 * b.offset_drift_sigma_s, (stated, b)
    assert 0.75 * b.offset_drift_sigma_s < spread < 1.3 * b.offset_drift_sigma_s, (spread, b)


@pytest.mark.slow
def test_errors_match_the_stated_uncertainty(study):
    r = study["results"]
    z = (r["e_epoch"] / r["sigma"]).to_numpy()
    z_map = (r["e_map"] / r["sigma_map"]).to_numpy()
    assert 0.6 < float(np.sqrt(np.mean(z * z))) < 1.3, z
    assert float(np.max(np.abs(z))) < 4.0 and float(np.max(z_map)) < 4.0
    # the noise-free run's error is the estimator's bias (RPD vs the true link-side motion):
    # well below its noise
    assert abs(study["clean_error"]) < 0.1e-3 < 0.75 * study["bound"].offset_drift_sigma_s
