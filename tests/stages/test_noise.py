"""Standstill detection and pooled noise estimates (Table 2) against known synthetic noise."""

import numpy as np
import pytest

from fusionctl.core.noise import Segment, chord_speed, pooled_sigma, standstill_segments
from fusionctl.rundir import RunDir

TABLE2_ENCODER = np.array([2.3678e-5, 2.1291e-5, 2.2662e-5, 2.5278e-5, 2.2238e-5, 2.5379e-5])


def motion_with_rests(rng, rate=500.0):
    """Joint angles: rest 3 s, move 2 s, rest 4 s, move 1 s, rest 2.5 s; Table 2 encoder noise."""
    t = np.arange(0.0, 12.5, 1 / rate)
    q = np.zeros((len(t), 6)) + np.array([0.0, -1.6, 1.6, -1.57, -1.57, 0.0])
    target_qd = np.zeros_like(q)
    for t0, T, amp in ((3.0, 2.0, 0.3), (9.0, 1.0, -0.2)):
        m = (t >= t0) & (t < t0 + T)
        u = (t[m] - t0) / T
        q[m] += amp * (0.5 - 0.5 * np.cos(np.pi * u))[:, None]
        q[t >= t0 + T] += amp
        target_qd[m] = amp * np.pi / (2 * T) * np.sin(np.pi * u)[:, None]
    return t, q + rng.normal(0, TABLE2_ENCODER, q.shape), target_qd


def test_standstills_are_found_with_settling_margins():
    rng = np.random.default_rng(1)
    t, q, target_qd = motion_with_rests(rng)
    for tqd in (target_qd, None):                       # with and without the controller's target
        segs = standstill_segments(t, q, target_qd=tqd, margin_s=0.3)
        assert len(segs) == 3
        starts = [s.t_start_s for s in segs]
        ends = [s.t_end_s for s in segs]
        assert starts[0] == pytest.approx(0.05 + 0.3, abs=0.06)   # chord window at the file start
        assert starts[1] == pytest.approx(5.0 + 0.3, abs=0.06)
        assert ends[1] == pytest.approx(9.0 - 0.3, abs=0.06)
        assert ends[2] == pytest.approx(12.5 - 0.05 - 0.3, abs=0.06)
    # a rest shorter than min_duration_s is no standstill
    assert len(standstill_segments(t, q, target_qd=target_qd, min_duration_s=2.7)) == 2


def test_pooled_sigma_recovers_table2_encoder_noise():
    rng = np.random.default_rng(2)
    t, q, target_qd = motion_with_rests(rng)
    segs = standstill_segments(t, q, target_qd=target_qd)
    est = pooled_sigma(t, q, segs)
    assert est.n_segments == 3
    n = sum(((t >= s.t_start_s) & (t <= s.t_end_s)).sum() for s in segs)
    assert est.n_samples == n
    # a std from n samples has relative spread 1/sqrt(2 n)
    np.testing.assert_allclose(est.sigma, TABLE2_ENCODER, rtol=4 / np.sqrt(2 * n))


def test_segment_means_and_drift_do_not_count_as_noise():
    rng = np.random.default_rng(3)
    t = np.arange(0.0, 10.0, 0.01)                     # 100 Hz, an accelerometer
    segs = [Segment(0.5, 4.0), Segment(6.0, 9.5)]
    acc = rng.normal(0, [0.0116, 0.0124, 0.0099], (len(t), 3))
    acc[:, 2] += 9.80665                                # gravity
    acc[t > 5.0] += [0.3, -0.2, 0.1]                    # another pose: another gravity split
    est = pooled_sigma(t, acc, segs)
    np.testing.assert_allclose(est.sigma, [0.0116, 0.0124, 0.0099], rtol=0.08)
    drifting = acc + 0.01 * t[:, None]                  # a slow thermal drift
    assert pooled_sigma(t, drifting, segs).sigma[0] > 0.0116 * 1.2
    np.testing.assert_allclose(pooled_sigma(t, drifting, segs, detrend="linear").sigma,
                               [0.0116, 0.0124, 0.0099], rtol=0.08)


def test_dropouts_are_skipped_and_empty_input_gives_nan():
    rng = np.random.default_rng(4)
    t = np.arange(0.0, 5.0, 1 / 490)
    x = rng.normal(0, 28e-6 / 3, (len(t), 3))
    x[rng.random(len(t)) < 0.2] = np.nan
    est = pooled_sigma(t, x, [Segment(0.0, 5.0)])
    np.testing.assert_allclose(est.sigma, 28e-6 / 3, rtol=0.06)
    assert np.isnan(pooled_sigma(t, x, [Segment(10.0, 11.0)]).sigma).all()
    with pytest.raises(ValueError):
        pooled_sigma(t, x, [Segment(0.0, 5.0)], detrend="cubic")


def test_chord_speed_of_a_ramp():
    t = np.arange(0.0, 1.0, 0.002)
    x = np.c_[0.5 * t, -2.0 * t]
    v = chord_speed(t, x, 0.1)
    assert np.isnan(v[0]) and np.isnan(v[-1])
    np.testing.assert_allclose(v[~np.isnan(v)], 2.0, rtol=1e-9)


# --- the stage and the command ------------------------------------------------------------------

def test_noise_command_on_a_synthetic_run(tmp_path):
    import sys
    import tomllib
    from pathlib import Path

    from click.testing import CliRunner

    from tests.support.evaluation_synth import make_run
    from fusionctl.cli import cli

    run = make_run(tmp_path / "cal", path="calibration", seed=3, encoder_noise_rad=2.3e-5,
                   tracker_noise_m=9.3e-6, estimates=False).root
    out = tmp_path / "noise.toml"
    res = CliRunner().invoke(cli, ["noise", str(run), "--out", str(out)])
    assert res.exit_code == 0, res.output
    doc = tomllib.loads(out.read_text())
    assert set(doc) == {"ekf"}                                # only what the EKF reads
    np.testing.assert_allclose(doc["ekf"]["sigma_encoder_rad"], 2.3e-5, rtol=0.05)
    assert "sigma_imu_m_s2" not in doc["ekf"]                 # this run has no IMU ...
    assert "no aligned imu stream" in out.read_text()         # ... and the file says so
    assert "tracker" in res.output and "encoder" in res.output
    # a run that never rests: a data error, exit 1, nothing written
    moving = tmp_path / "moving"
    make_run(moving, seed=4, estimates=False)
    res = CliRunner().invoke(cli, ["noise", str(moving), "--min-duration", "5", "--out", str(tmp_path / "n2.toml")])
    assert res.exit_code == 1 and "no standstill" in res.output
    assert not (tmp_path / "n2.toml").exists()


@pytest.mark.slow
def test_table2_noise_is_recovered_from_a_simulated_run(tmp_path):
    import tomllib

    from fusionctl.sim import simulate_campaign
    from fusionctl.stages.ingest import ingest_run
    from fusionctl.stages.noise import write_noise

    (tmp_path / "p.toml").write_text('name = "n"\nrobot = "ur5e"\ntool = "sensing-unit"\n[simulate]\nseed = 3\n'
                                     '[simulate.path]\nstandstill_start_s = 4.0\n'
                                     '[[simulate.runs]]\npath = "triangle"\nfeed_mm_s = 150.0\nrepetitions = 1\n')
    run = simulate_campaign(tmp_path / "p.toml", tmp_path / "c")[0]
    ingest_run(run, rates=())
    sim = tomllib.loads(RunDir(run).simulation_toml.read_text())["simulation"]
    report = write_noise([run], tmp_path / "noise.toml")
    ekf = tomllib.loads((tmp_path / "noise.toml").read_text())["ekf"]
    n_enc = report.sensors["encoder"].estimate.n_samples
    np.testing.assert_allclose(ekf["sigma_encoder_rad"], sim["encoder"]["noise_rad"], rtol=6 / np.sqrt(2 * n_enc))
    n_imu = report.sensors["imu"].estimate.n_samples
    np.testing.assert_allclose(ekf["sigma_imu_m_s2"], sim["imu"]["acc_noise_m_s2"], rtol=6 / np.sqrt(2 * n_imu))
    np.testing.assert_allclose(report.sensors["tracker"].estimate.sigma, sim["tracker"]["noise_m"], rtol=0.1)
    # the optical velocity the EKF reads is ingest's difference of the distance counts: its scatter
    # lies between the simulator's sample-rate velocity noise / sqrt(2) and that noise
    assert sim["optical"]["noise_m_s"] / np.sqrt(2) * 0.9 < ekf["sigma_optical_m_s"] < sim["optical"]["noise_m_s"] * 1.1


# --- slow sample rates (issue 14: a real 10 Hz recording with a 25 s standstill failed) -----------

def _ten_hz(rng, sigma=2.3e-5):
    """10 Hz joint angles: rest 25 s, then 5 s at 0.05 rad/s on every joint."""
    t = np.arange(0.0, 30.0, 0.1)
    q = np.zeros((len(t), 6)) + np.array([0.0, -1.6, 1.6, -1.57, -1.57, 0.0])
    q += 0.05 * np.clip(t - 25.0, 0.0, None)[:, None]
    return t, q + rng.normal(0, sigma, q.shape)


def test_a_10_hz_standstill_is_found():
    """The speed chord of 0.1 s held one sample at 10 Hz: nothing counted as still."""
    t, q = _ten_hz(np.random.default_rng(5))
    segs = standstill_segments(t, q, margin_s=0.2)
    assert len(segs) == 1
    # the chord (2.5 intervals, 0.25 s) starts 0.2 s into the file and ends 0.1 s into the motion
    assert segs[0].t_start_s == pytest.approx(0.2 + 0.2, abs=1e-9)
    assert segs[0].t_end_s == pytest.approx(25.0 - 0.2, abs=0.11)


def test_noise_command_on_a_10_hz_rtde_log(tmp_path):
    """End to end: an RTDE log written at 10 Hz (the real UR10 fixture's dialect) with 25 s at rest."""
    import tomllib

    from click.testing import CliRunner

    from fusionctl.cli import cli

    sigma = 2.3e-5
    t, q = _ten_hz(np.random.default_rng(6), sigma)
    run = tmp_path / "r"
    (run / "raw").mkdir(parents=True)
    names = ["timestamp"] + [f"actual_q_{i}" for i in range(6)]
    rows = [" ".join(repr(float(v)) for v in (100.0 + tk, *qk)) for tk, qk in zip(t, q)]
    (run / "raw" / "rtde.csv").write_text("\r\r\n".join([" ".join(names), *rows]) + "\r\r\n")
    (run / "run.toml").write_text('path = "rest"\nrobot = "ur5e"\ntool = "sensing-unit"\n'
                                  '[devices.robot]\nfile = "raw/rtde.csv"\n')
    res = CliRunner().invoke(cli, ["ingest", str(run)])
    assert res.exit_code == 0, res.output
    out = tmp_path / "noise.toml"
    res = CliRunner().invoke(cli, ["noise", str(run), "--out", str(out)])
    assert res.exit_code == 0, res.output
    got = tomllib.loads(out.read_text())["ekf"]["sigma_encoder_rad"]
    n = 244                                              # samples in the standstill (24.4 s at 10 Hz)
    np.testing.assert_allclose(got, sigma, rtol=4 / np.sqrt(2 * n))
