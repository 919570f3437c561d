"""Held-out physics of the simulator (fusionctl/sim/heldout.py, [simulate.held_out]): the
preset, each source's model against an independent derivation, and its magnitude."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from click.testing import CliRunner

from fusionctl.cli import cli
from fusionctl.core.robot import Calibration
from fusionctl.errors import ConfigError
from fusionctl.robots import load_robot, load_tool
from fusionctl.sim import heldout
from fusionctl.sim.spec import MATCHED, HeldOutConfig, parse_simulate, single_path_spec

RUNS = [{"path": "triangle", "feed_mm_s": 150.0}]
UR5E, UNIT = load_robot("ur5e"), load_tool("sensing-unit")
ARCMIN = np.pi / (180 * 60)


def _spec(**sim):
    return parse_simulate({"simulate": {"runs": RUNS, **sim}})


# --- the preset -------------------------------------------------------------------------------

def test_matched_is_the_default_and_turns_every_source_off():
    spec = single_path_spec("triangle", 150.0)
    assert spec.realism == "matched" and spec.held_out == MATCHED and not spec.held_out.active()
    assert "held_out" not in spec.physics()          # so the truth's config hash did not move


def test_held_out_turns_every_source_on_and_keys_override_one_by_one():
    spec = _spec(realism="held-out")
    assert spec.held_out == HeldOutConfig() and spec.held_out.active()
    for f in dataclasses.fields(HeldOutConfig):
        if f.name not in ("encoder_side", "gear_ratio", "warmup_time_s", "run_interval_s", "expansion_per_k",
                          "torque_low_nm", "torque_high_nm"):
            assert getattr(spec.held_out, f.name) != getattr(MATCHED, f.name), f.name
    one = _spec(realism="held-out", held_out={"hysteresis_rad": 0.0, "encoder_side": "output"})
    assert one.held_out.hysteresis_rad == 0.0 and one.held_out.encoder_side == "output"
    assert one.held_out.mass_error == HeldOutConfig().mass_error
    only = _spec(held_out={"mass_error": 0.05})       # matched, with one source switched on
    assert only.held_out.mass_error == 0.05 and only.held_out.hysteresis_rad == 0.0 and only.held_out.active()
    assert "held_out" in only.physics()


@pytest.mark.parametrize("sim, key", [
    ({"realism": "heldout"}, "simulate.realism"),
    ({"realism": 3}, "simulate.realism"),
    ({"held_out": {"encoder_side": "link"}}, "simulate.held_out.encoder_side"),
    ({"held_out": {"stiffness_ratio_low": [1.5] * 6}}, "simulate.held_out.stiffness_ratio_low"),
    ({"held_out": {"torque_low_nm": [50.0] * 6}}, "simulate.held_out.torque_low_nm"),
    ({"held_out": {"mass_error": -0.1}}, "simulate.held_out.mass_error"),
    ({"held_out": {"hysteresis": 1e-4}}, "simulate.held_out.hysteresis"),
])
def test_bad_held_out_config_names_the_key(sim, key):
    with pytest.raises(ConfigError) as exc:
        _spec(**sim)
    assert exc.value.key == key


def test_cli_set_realism_reaches_the_spec(tmp_path):
    res = CliRunner().invoke(cli, ["simulate", "--path", "triangle", "--feed", "150", "--out", str(tmp_path / "o"),
                                   "--set", "realism=heldout"])
    assert res.exit_code == 2 and "realism" in res.output and "held-out" in res.output


# --- harmonic drive ---------------------------------------------------------------------------

def _gear(cfg: HeldOutConfig = HeldOutConfig()) -> heldout.GearModel:
    world = heldout.draw_held_out(cfg, np.random.default_rng(1), UR5E, UNIT)[2]
    return heldout.gear_model(cfg, np.array([2.5e4] * 3 + [5e3] * 3), world)


def test_three_slope_stiffness_follows_the_catalogue_curve():
    g = _gear()
    # the catalogue's curve for joint 2 (size 25): T1 = 14 N m at K1, T2 = 48 N m after K2, then K3
    K1, K2, K3 = 0.57 * 2.5e4, 0.77 * 2.5e4, 2.5e4
    d_T1, d_T2 = 14 / K1, 14 / K1 + 34 / K2
    Kw1, Kw2 = 0.62 * 5e3, 0.79 * 5e3            # a wrist (size 14): T1 = 2 N m, T2 = 6.9 N m
    torque = np.array([5.0, 30.0, -80.0, 1.0, 4.0, -1.0])
    expected = np.array([5 / K1, d_T1 + 16 / K2, -(d_T2 + 32 / K3), 1 / Kw1, 2 / Kw1 + 2 / Kw2, -1 / Kw1])
    np.testing.assert_allclose(g.deflection(torque), expected, rtol=1e-12)
    np.testing.assert_allclose(g.spring_torque(g.deflection(torque)), torque, rtol=1e-12)


def test_dahl_hysteresis_loop_is_the_catalogue_lost_motion_wide():
    """Cycle the torque slowly through +-T and read the two deflections at zero torque."""
    cfg = HeldOutConfig()
    g = _gear(cfg)
    j = 1
    deltas = np.concatenate([np.linspace(0, 4e-3, 800), np.linspace(4e-3, -4e-3, 1600),
                             np.linspace(-4e-3, 4e-3, 1600)])
    z = np.zeros(6)
    torque = []
    prev = np.zeros(6)
    for d in deltas:
        dv = np.zeros(6)
        dv[j] = d
        z = heldout.dahl_step(z, dv - prev, g.hysteresis_sigma)
        prev = dv
        torque.append((g.spring_torque(dv) + g.hysteresis_torque * z)[j])
    torque = np.asarray(torque)
    down = slice(800, 2400)
    up = slice(2400, None)
    at_zero = [np.interp(0.0, torque[s][::-1] if s is down else torque[s],
                         deltas[s][::-1] if s is down else deltas[s]) for s in (down, up)]
    assert at_zero[0] - at_zero[1] == pytest.approx(cfg.hysteresis_rad, rel=0.02)
    assert cfg.hysteresis_rad == pytest.approx(1.0 * ARCMIN)


def test_transmission_error_has_the_catalogue_amplitude_at_twice_the_wave_generator_angle():
    g = _gear()
    q = np.linspace(0, 2.0, 200001)[:, None] * np.ones(6)
    e, ed = g.transmission_error(q, np.ones_like(q))
    wg_period = np.pi / g.gear_ratio                   # two cycles per wave-generator turn
    spec = np.abs(np.fft.rfft(e[:, 2] - e[:, 2].mean()))
    freq = np.fft.rfftfreq(len(q), d=2.0 / 200000)
    assert freq[np.argmax(spec)] == pytest.approx(1 / wg_period, rel=0.05)
    assert np.ptp(e[:, 2]) <= 2 * (0.5 + 0.25) * ARCMIN + 1e-12
    np.testing.assert_allclose(ed[1:-1, 2], np.gradient(e[:, 2], q[:, 2])[1:-1], rtol=2e-3, atol=1e-6)


# --- thermal drift, inertial errors ------------------------------------------------------------------

def test_thermal_growth_of_the_links_is_aluminiums_expansion():
    cfg = HeldOutConfig()
    robot = UR5E
    cal = Calibration(robot="ur5e", source="t")
    hot = heldout.thermal_calibration(robot, cal, 5.0, cfg, np.full(6, 2e-6))
    a, d, _, _ = robot.dh.as_arrays()
    np.testing.assert_allclose(hot.delta_a, 23e-6 * 5.0 * a, rtol=1e-12)
    np.testing.assert_allclose(hot.delta_d, 23e-6 * 5.0 * d, rtol=1e-12)
    np.testing.assert_allclose(hot.delta_theta, 1e-5, rtol=1e-12)
    # a 0.425 m upper arm grows by 49 um over 5 K
    assert abs(hot.delta_a[1]) == pytest.approx(0.425 * 23e-6 * 5, rel=1e-3)


def test_the_calibration_run_is_the_coldest_and_the_campaign_warms_up():
    spec = parse_simulate({"simulate": {"realism": "held-out", "runs": [
        {"path": "calibration", "feed_mm_s": 100.0}, {"path": "triangle", "feed_mm_s": 150.0, "repetitions": 6}]}})
    temps = [heldout.run_temperature_k(spec, r) for r in spec.run_specs()]
    assert temps[0] == 0.0 and all(b > a for a, b in zip(temps, temps[1:]))
    assert temps[-1] == pytest.approx(6.0 * (1 - np.exp(-6 * 300 / 1800)))


def test_inertial_errors_have_the_configured_spread():
    cfg = HeldOutConfig()
    robot = UR5E
    ratios, shifts = [], []
    for seed in range(200):
        links = heldout.perturbed_links(robot.links, cfg, np.random.default_rng(seed))
        ratios += [b.mass / a.mass - 1 for a, b in zip(robot.links, links)]
        shifts += [np.subtract(b.com, a.com) for a, b in zip(robot.links, links)]
    assert np.std(ratios) == pytest.approx(0.10, rel=0.1)
    assert np.std(np.concatenate(shifts)) == pytest.approx(0.004, rel=0.1)


# --- structure, tracker, IMU --------------------------------------------------------------------

def _displacement(origins, axes, moments, cfg, point):
    return heldout.structural_displacement(origins[None], axes[None], moments[None], cfg,
                                           np.asarray(point, float)[None, None])[0, 0]


def test_bearing_tilt_of_a_cantilever_moves_its_tip_by_moment_over_stiffness_times_lever():
    """A horizontal arm of 0.5 m along x on a vertical joint 1 carrying a 100 N m moment about y."""
    cfg = dataclasses.replace(MATCHED, tilt_stiffness_nm_rad=(4e5, 0, 0, 0, 0, 0))
    origins = np.zeros((7, 3))
    origins[1:] = [0.5, 0, 0]
    axes = np.tile([0.0, 0.0, 1.0], (6, 1))
    moments = np.zeros((6, 3))
    moments[0] = [0.0, 100.0, 10.0]              # the axial 10 N m is the joint's own torque: no tilt
    tip = _displacement(origins, axes, moments, cfg, [0.5, 0.0, 0.0])
    np.testing.assert_allclose(tip, [0.0, 0.0, -0.5 * 100 / 4e5], atol=1e-15)


def test_link_bending_lumps_the_beam_rotation_at_midspan():
    cfg = dataclasses.replace(MATCHED, link_bending_ei_nm2=(0, 5.4e4, 0, 0, 0, 0))
    origins = np.zeros((7, 3))
    origins[2:] = [0.4, 0.0, 0.0]                 # link 2 from the origin to x = 0.4 m
    axes = np.tile([0.0, 1.0, 0.0], (6, 1))
    moments = np.zeros((6, 3))
    moments[1] = [0.0, 50.0, 0.0]
    tip = _displacement(origins, axes, moments, cfg, [0.4, 0.0, 0.0])
    # a uniform beam under an end moment M: tip deflection M L^2 / (2 EI)
    assert tip[2] == pytest.approx(-50 * 0.4**2 / (2 * 5.4e4), rel=1e-12)


def test_tracker_systematic_error_stays_within_the_mpe_and_grows_with_distance():
    cfg = HeldOutConfig()
    errs = {3.0: [], 6.0: []}
    for seed in range(300):
        world = heldout.draw_held_out(cfg, np.random.default_rng(seed), UR5E, UNIT)[2]
        for r in errs:
            az = np.random.default_rng(seed + 1000).uniform(-np.pi, np.pi)
            p = r * np.array([[np.cos(az), np.sin(az), 0.05]])
            errs[r].append(np.linalg.norm(heldout.tracker_systematic(p, np.eye(3)[None], world)))
    for r, e in errs.items():
        mpe = 15e-6 + 6e-6 * r
        assert np.quantile(e, 0.95) < 1.5 * mpe and np.quantile(e, 0.5) > 0.1 * mpe
    assert np.median(errs[6.0]) > np.median(errs[3.0])


def test_imu_scale_and_cross_axis_terms_have_the_datasheet_spread():
    cfg = HeldOutConfig()
    mats = [heldout.draw_held_out(cfg, np.random.default_rng(s), UR5E, UNIT)[2]
            .imu_acc_matrix for s in range(300)]
    E = np.array(mats) - np.eye(3)
    assert np.std(E[:, [0, 1, 2], [0, 1, 2]]) == pytest.approx(5e-4, rel=0.15)
    assert np.std(E[:, 0, 1]) == pytest.approx(np.radians(0.05), rel=0.15)
