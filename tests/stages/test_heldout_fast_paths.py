"""The simulator's fast paths give the bits of the loops they replaced (fusionctl.sim.reference),
in both realisms: the compiled flexible-joint stepping (linear spring and harmonic drive), the
dense kinematics (with the held-out structural model) and the bulk raw-file writers.

Byte-identical outputs for the same seed are a contract (docs/simulator.md "Determinism"); the
golden files check it on the matched campaign, these tests check each replaced loop on its own,
held-out physics included, with no timing asserted anywhere.
"""

import dataclasses
import math

import numpy as np
import pytest

from fusionctl.sim import controller, dynamics, heldout, parse_simulate, reference, writers
from fusionctl.sim.campaign import MARGIN_S, campaign_world, run_world

PIPELINE = {"name": "fast", "robot": "ur5e", "tool": "sensing-unit",
            "simulate": {"seed": 11, "runs": [{"path": "triangle", "feed_mm_s": 150.0}]}}
N_CTRL = 1100   # control samples: the standstill and the start of the motion (the first corner)


def _bits(x: np.ndarray) -> bytes:
    return np.ascontiguousarray(x).tobytes()


def _setup(realism: str):
    doc = {**PIPELINE, "simulate": {**PIPELINE["simulate"], "realism": realism}}
    spec = parse_simulate(doc)
    run = spec.run_specs()[0]
    world, _ = run_world(spec, campaign_world(spec), run)
    pre = spec.clocks.start_skew_max_s + MARGIN_S
    cmd = controller.plan_command(spec, run, world.controller_kinematics(), pre, pre)
    gear = None
    if world.held_out is not None:
        gear = heldout.gear_model(spec.held_out, spec.joints.stiffness_nm_rad, world.held_out)
    return spec, world, cmd, gear


@pytest.fixture(scope="module", params=["matched", "held-out"])
def states(request):
    spec, world, cmd, gear = _setup(request.param)
    kin = world.true_kinematics()
    args = (cmd.t[:N_CTRL], cmd.q[:N_CTRL], spec.servo, spec.joints, gear)
    fast = dynamics.simulate_joints(kin, *args)
    slow = dynamics.simulate_joints(world.true_kinematics(), *args, loops=reference)
    return spec, world, fast, slow


def test_compiled_stepping_gives_the_numpy_loops_bits(states):
    _, _, fast, slow = states
    assert fast.q_link.shape == (8 * (N_CTRL - 1) + 1, 6)
    for f in dataclasses.fields(fast):
        a, b = getattr(fast, f.name), getattr(slow, f.name)
        if isinstance(a, np.ndarray):
            assert _bits(a) == _bits(b), f.name
        else:
            assert a == b, f.name
    assert np.ptp(fast.q_link[:, 1]) > 1e-3   # the arm moved: the corner is inside the span


def test_dense_kinematics_gives_the_per_frame_loops_bits(states):
    spec, world, fast_states, _ = states
    held = spec.held_out if world.held_out is not None else None
    fast = dynamics.dense_kinematics(world.true_kinematics(), fast_states, held)
    slow = reference.dense_kinematics(world.true_kinematics(), fast_states, held)
    for f in dataclasses.fields(fast):
        a, b = getattr(fast, f.name), getattr(slow, f.name)
        assert (a is None) == (b is None), f.name
        if a is not None:
            assert _bits(a) == _bits(b), f.name
    if held is not None:
        assert fast.tool_rot is not None


def _awkward(rng, n, k):
    """Floats whose repr and %-formats take every branch: exponents, -0.0, nan, inf, integers."""
    x = rng.normal(0.0, 1.0, (n, k)) * 10.0 ** rng.integers(-9, 18, (n, k))
    flat = x.reshape(-1)
    flat[::7] = -0.0
    flat[3::11] = np.round(flat[3::11])
    flat[5::13] = 1e-05
    flat[6::17] = 1e16
    flat[8::19] = 123456789.0
    return x


def test_bulk_writers_give_the_value_by_value_bytes(tmp_path):
    rng = np.random.default_rng(3)
    n = 257
    ts = [round(int(k) * 0.002, 3) for k in range(30_000_000, 30_000_000 + n)]
    fields = {name: _awkward(rng, n, 6) for name in writers.RTDE_VECTOR_FIELDS}
    fields["actual_q"][4, 2] = math.nan
    fields["actual_qd"][5, 0] = math.inf
    fields["actual_qd"][6, 1] = -math.inf
    writers.write_rtde(tmp_path / "rtde.csv", ts, fields)
    assert (tmp_path / "rtde.csv").read_bytes() == reference.write_rtde(None, ts, fields)

    pc = (rng.integers(0, 2**16) + np.arange(n)) % 2**16
    stf = (2**32 - 500 + 100 * np.arange(n)) % 2**32
    acc, gyr = _awkward(rng, n, 3), _awkward(rng, n, 3)
    writers.write_xsens(tmp_path / "mt.txt", pc, stf, acc, gyr, rate_hz=100.0)
    assert (tmp_path / "mt.txt").read_bytes() == reference.write_xsens(None, pc, stf, acc, gyr, rate_hz=100.0)

    t = 1234.5 + np.arange(n) / 490.0 + rng.normal(0.0, 2e-6, n)
    d = np.round(rng.normal(0.0, 1e5, (n, 2))).astype(np.int64)
    writers.write_optical(tmp_path / "opt.csv", t, d, rate_hz=490.0, names=("os1", "os2"))
    assert (tmp_path / "opt.csv").read_bytes() == reference.write_optical(None, t, d, rate_hz=490.0,
                                                                           names=("os1", "os2"))

    xyz = rng.normal(0.0, 3.0, (n, 3))
    xyz[[0, 9, 10, 11, n - 1]] = np.nan
    xyz[20] = -0.0
    writers.write_tracker(tmp_path / "trk.csv", t, xyz, rate_hz=490.0)
    assert (tmp_path / "trk.csv").read_bytes() == reference.write_tracker(None, t, xyz, rate_hz=490.0)


def test_bulk_writers_on_empty_recordings(tmp_path):
    empty = np.empty((0, 6))
    writers.write_rtde(tmp_path / "r.csv", [], {name: empty for name in writers.RTDE_VECTOR_FIELDS})
    assert (tmp_path / "r.csv").read_bytes() == reference.write_rtde(
        None, [], {name: empty for name in writers.RTDE_VECTOR_FIELDS})
    writers.write_tracker(tmp_path / "t.csv", np.empty(0), np.empty((0, 3)), rate_hz=490.0)
    assert (tmp_path / "t.csv").read_bytes() == reference.write_tracker(None, np.empty(0), np.empty((0, 3)),
                                                                        rate_hz=490.0)


def test_the_structure_bends_about_each_samples_own_joints(states):
    """Bearing tilt and link bending at a sample are those of that sample's pose: recomputed
    here for single samples from a fresh forward-kinematics pass and RNEA (the placement of
    every joint, the moment it transmits), not from whatever pose the model data last held."""
    import pinocchio as pin

    spec, world, fast_states, _ = states
    if world.held_out is None:
        pytest.skip("matched physics has no structural model")
    kin = world.true_kinematics()
    dense = dynamics.dense_kinematics(kin, fast_states, spec.held_out)
    plain = dynamics.dense_kinematics(world.true_kinematics(), fast_states, None)
    step = int(fast_states.substeps // (dynamics.DENSE_RATE_HZ / dynamics.CONTROL_RATE_HZ))
    model, data = kin.model, kin.data
    for k in (10, len(dense.t) // 2, len(dense.t) - 1):
        q, v, a = (x[::step][k] for x in (fast_states.q_link, fast_states.qd_link, fast_states.qdd_link))
        pin.forwardKinematics(model, data, q)
        placements = [data.oMi[j + 1] for j in range(6)]
        flange = pin.updateFramePlacement(model, data, kin.frame_id("flange")).translation
        tcp = pin.updateFramePlacement(model, data, kin.frame_id("tool")).translation.copy()
        pin.rnea(model, data, q, v, a)
        origins = np.array([[M.translation for M in placements] + [flange]])
        axes = np.array([[M.rotation[:, 2] for M in placements]])
        moments = np.array([[M.rotation @ data.f[j + 1].angular for j, M in enumerate(placements)]])
        d = heldout.structural_displacement(origins, axes, moments, spec.held_out, tcp[None, None, :])
        np.testing.assert_allclose(dense.tcp[k] - plain.tcp[k], d[0, 0], rtol=1e-9, atol=1e-15)
    assert np.abs(dense.tcp - plain.tcp).max() > 1e-7     # the structure does bend the TCP
