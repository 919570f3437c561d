"""ISO 9283 path characteristics on synthetic paths with known deviations."""

import numpy as np
import pytest

from fusionctl.core.iso9283 import find_corners, path_characteristics

DT = 1 / 490


def polyline(waypoints, v, dt=DT, ramp=0.04):
    """A stop-at-every-waypoint motion: times and positions, cosine speed ramps of ``ramp`` s."""
    wp = np.asarray(waypoints, float)
    ts, xs, t0 = [], [], 0.0
    for a, b in zip(wp[:-1], wp[1:]):
        L = np.linalg.norm(b - a)
        T = L / v + ramp
        tt = np.linspace(0, T, 4000)
        r = np.minimum(np.clip(tt / ramp, 0, 1), np.clip((T - tt) / ramp, 0, 1))
        sp = 0.5 - 0.5 * np.cos(np.pi * r)
        s = np.r_[0, np.cumsum(0.5 * (sp[1:] + sp[:-1]) * np.diff(tt))]
        ts.append(t0 + tt[:-1])
        xs.append(a + np.outer(s[:-1] / s[-1], b - a))
        t0 += T
    ts.append([t0])
    xs.append(wp[-1:])
    t_fine, x_fine = np.concatenate(ts), np.concatenate(xs)
    t = np.arange(0, t0, dt)
    return t, np.column_stack([np.interp(t, t_fine, x_fine[:, k]) for k in range(3)])


TRIANGLE = np.array([[-0.03, -0.03, 0], [0, 0, 0], [0.05, 0, 0], [0, 0.05, 0], [0, 0, 0]]) + [0.4, 0.1, 0.25]


def test_corners_of_the_paper_paths():
    t, x = polyline(TRIANGLE, 0.05)
    corners = find_corners(x)
    assert len(corners) == 3                            # run-in -> triangle, and two vertices
    np.testing.assert_allclose([c.point for c in corners], TRIANGLE[1:4], atol=1e-9)
    np.testing.assert_allclose([c.turn_deg for c in corners], [45.0, 135.0, 135.0], atol=1e-6)
    phi = np.linspace(0, 2 * np.pi, 3000)
    circle = np.c_[0.05 * np.cos(phi), 0.05 * np.sin(phi), np.zeros_like(phi)]
    assert find_corners(circle) == []


def test_constant_offset_gives_path_accuracy_and_corner_deviation_by_hand():
    t, x = polyline(TRIANGLE, 0.05)
    d = np.array([0.0, 0.0, 80e-6])                    # the attained path is 80 um too high
    res = path_characteristics(t, x, [(t, x + d)], v_command_m_s=0.05)
    assert res.AT_m == pytest.approx(80e-6, rel=1e-6)
    assert res.RT_m is None                            # one repetition
    assert res.CR_m == pytest.approx(80e-6, rel=1e-3)
    assert res.CO_m == pytest.approx(0.0, abs=1e-12)   # straight up is not beyond any outgoing leg
    assert res.AV_percent == pytest.approx(0.0, abs=1e-6)


def test_known_overshoot_after_a_corner():
    t, x = polyline(TRIANGLE, 0.05)
    corner = TRIANGLE[2]
    d_in = np.array([1.0, 0, 0])
    d_out = (TRIANGLE[3] - TRIANGLE[2]) / np.linalg.norm(TRIANGLE[3] - TRIANGLE[2])
    n_o = d_in - (d_in @ d_out) * d_out
    n_o /= np.linalg.norm(n_o)
    t_leave = t[np.argmin(np.linalg.norm(x - corner, axis=1))]   # the stop at the vertex
    tau = t - t_leave
    A = 120e-6
    bump = np.where((tau >= 0) & (tau <= 0.08), A * np.sin(np.pi * tau / 0.08), 0.0)
    res = path_characteristics(t, x, [(t, x + bump[:, None] * n_o)], v_command_m_s=0.05)
    c = res.corners[1]
    np.testing.assert_allclose(c["point_m"], corner, atol=1e-9)
    assert c["CO_m"] == pytest.approx(A, rel=5e-3)     # sampled sine peak
    assert c["CR_m"] < 1e-6                            # it did reach the corner (sampled)
    assert res.corners[0]["CO_m"] < 1e-12 and res.corners[2]["CO_m"] < 1e-12
    assert res.AT_m < 1e-9                             # the bump lies within the corner exclusion


def test_path_repeatability_over_repetitions_by_hand():
    t, x = polyline(TRIANGLE, 0.05)
    d = 30e-6
    up, down = np.array([0, 0, d]), np.array([0, 0, -d])
    res = path_characteristics(t, x, [(t, x + up), (t, x + down), (t, x)], v_command_m_s=0.05)
    # barycentre on the command: AT = 0; l = d, d, 0: lbar = 2d/3, S_l = d / sqrt(3)
    assert res.AT_m == pytest.approx(0.0, abs=1e-12)
    assert res.RT_m == pytest.approx(2 * d / 3 + 3 * d / np.sqrt(3), rel=1e-6)
    assert res.n_repetitions == 3


def test_dropouts_and_noise_keep_the_measurement_planes():
    t, x = polyline(TRIANGLE, 0.05)
    rng = np.random.default_rng(2)
    att = x + rng.normal(0, 5e-6, x.shape)
    att[rng.random(len(t)) < 0.1] = np.nan
    res = path_characteristics(t, x, [(t, att)], v_command_m_s=0.05)
    clean = path_characteristics(t, x, [(t, x)], v_command_m_s=0.05)
    assert res.n_stations == clean.n_stations
    assert 5e-6 < res.AT_m < 30e-6


def test_path_velocity_accuracy_repeatability_and_fluctuation():
    v = 0.15
    t = np.arange(0, 2.0, DT)
    line = np.c_[0.3 + v * t, np.zeros_like(t), np.full_like(t, 0.25)]
    eps = (0.01, 0.02, 0.03)                            # 1, 2, 3 % too fast
    reps = [(t, np.c_[0.3 + v * (1 + e) * t, np.zeros_like(t), np.full_like(t, 0.25)]) for e in eps]
    res = path_characteristics(t, line, reps, v_command_m_s=v)
    assert res.AV_percent == pytest.approx(2.0, rel=1e-6)
    # RV = 100 * 3 S_v / v_c with S_v the std of the repetition means (v * 1 %)
    assert res.RV_percent == pytest.approx(3.0, rel=1e-6)
    assert res.FV_m_s == pytest.approx(0.0, abs=1e-9)
    # a slow speed ripple of +/- 2 mm/s: FV = 4 mm/s
    ripple = 2e-3 / (2 * np.pi * 1.0) * (1 - np.cos(2 * np.pi * 1.0 * t))
    wobbly = np.c_[0.3 + v * t + ripple, np.zeros_like(t), np.full_like(t, 0.25)]
    res = path_characteristics(t, line, [(t, wobbly)], v_command_m_s=v)
    assert res.FV_m_s == pytest.approx(4e-3, rel=0.01)
    assert res.AV_percent == pytest.approx(0.0, abs=0.2)


def _bay(v=0.05, dt=DT):
    """A line along +x into a 90-degree corner that enters a semicircle (r = 10 mm, as the ISO
    contour's bays), whose end joins a straight leg tangentially: (t, commanded xyz, arc centre)."""
    r, centre = 0.01, np.array([0.04, 0.0, 0.25])
    L1, La, L2 = 0.03, np.pi * r, 0.03
    t = np.arange(0.0, (L1 + La + L2) / v, dt)
    s = v * t
    x = np.empty((len(t), 3))
    line = s <= L1
    arc = (s > L1) & (s <= L1 + La)
    x[line] = np.c_[s[line], np.zeros(line.sum()), np.full(line.sum(), 0.25)]
    phi = np.pi - (s[arc] - L1) / r
    x[arc] = centre + r * np.c_[np.cos(phi), np.sin(phi), np.zeros(arc.sum())]
    rest = ~(line | arc)
    x[rest] = np.c_[np.full(rest.sum(), 0.05), -(s[rest] - L1 - La), np.full(rest.sum(), 0.25)]
    return t, x, centre


def test_a_corner_into_an_arc_and_a_tangent_junction_give_no_false_overshoot():
    """The ISO contour's CO was 6.3 mm for every source, the truth included: CO was measured
    against the straight chord of an outgoing leg that is a semicircle. Against the commanded
    path itself, an exact path has CO 0 and a known overshoot is measured as it is."""
    t, x, centre = _bay()
    corners = find_corners(x)
    assert len(corners) == 1                                     # the tangent arc/line junction is none
    np.testing.assert_allclose(corners[0].point, [0.03, 0.0, 0.25], atol=5e-6)
    assert corners[0].turn_deg == pytest.approx(90.0, abs=0.5)
    exact = path_characteristics(t, x, [(t, x + [0.0, 0.0, 80e-6])], v_command_m_s=0.05)
    assert exact.CO_m == pytest.approx(0.0, abs=1e-6)                # was 6 mm on the ISO contour
    assert exact.CR_m == pytest.approx(80e-6, rel=0.05)
    # an overshoot of 120 um towards the arc's centre (the outside of the corner) after the corner
    A, T = 120e-6, 0.02
    tau = t - 0.03 / 0.05
    bump = np.where((tau >= 0) & (tau <= T), A * np.sin(np.pi * tau / T), 0.0)
    inward = centre - x
    inward /= np.linalg.norm(inward, axis=1, keepdims=True)
    res = path_characteristics(t, x, [(t, x + bump[:, None] * inward)], v_command_m_s=0.05)
    assert res.CO_m == pytest.approx(A, rel=0.01)


def test_path_accuracy_is_the_worst_station_not_the_mean():
    """A local 100 um bump on one leg: AT is the max over the stations (it equals the bump),
    the mean over stations would be a small fraction of it."""
    t, x = polyline(TRIANGLE, 0.05)
    leg = (x[:, 1] == 0.1) & (x[:, 0] > 0.41) & (x[:, 0] < 0.44)      # the leg W2 -> W3 along +x
    centre = 0.425                                                   # flat top over +-1.5 mm, 1 mm ramps
    bump = np.where(leg, 100e-6 * np.clip((2.5e-3 - np.abs(x[:, 0] - centre)) / 1e-3, 0, 1), 0.0)
    res = path_characteristics(t, x, [(t, x + bump[:, None] * [0.0, 0.0, 1.0])], v_command_m_s=0.05)
    assert res.AT_m == pytest.approx(100e-6, rel=0.02)
    assert res.n_stations > 50


def test_outward_deviation_is_the_nearest_foot_of_the_whole_polyline():
    # An arc sampled every 0.1 mm (as the outgoing legs are), with a repeated vertex, and points
    # scattered around it: each point's deviation from its nearest foot, found here by
    # projecting it on every segment in turn.
    from fusionctl.core.iso9283 import _outward_deviation

    rng = np.random.default_rng(7)
    phi = np.linspace(0.0, 0.6, 300)
    path = np.c_[0.05 * np.cos(phi), 0.05 * np.sin(phi), 1e-3 * phi]
    path = np.insert(path, 40, path[40], axis=0)            # a zero-length segment
    x = path[rng.integers(0, len(path), 700)] + rng.normal(0.0, 2e-4, (700, 3))
    n_o = np.array([0.6, 0.8, 0.0])
    expected = []
    for p in x:
        best, best_d = None, np.inf
        for a, b in zip(path[:-1], path[1:]):
            seg = b - a
            if seg @ seg == 0:
                continue
            foot = a + np.clip((p - a) @ seg / (seg @ seg), 0.0, 1.0) * seg
            if np.linalg.norm(p - foot) < best_d:
                best, best_d = foot, np.linalg.norm(p - foot)
        expected.append((p - best) @ n_o)
    np.testing.assert_allclose(_outward_deviation(x, path, n_o), expected, rtol=0, atol=1e-15)


def test_repeated_calls_with_one_command_score_like_fresh_ones():
    # The command's geometry is kept between calls (memoised on its contents): a second
    # command must not get the first one's, and a repeated one scores as when computed anew.
    import fusionctl.core.iso9283 as iso

    t, x = polyline(TRIANGLE, 0.05)
    bigger = TRIANGLE * 1.2
    t2, x2 = polyline(bigger, 0.05)
    d = np.array([0.0, 0.0, 80e-6])
    iso._MEMO.clear()
    fresh = path_characteristics(t2, x2, [(t2, x2 + d)], v_command_m_s=0.05)
    first = path_characteristics(t, x, [(t, x + d)], v_command_m_s=0.05)
    again = path_characteristics(t2, x2, [(t2, x2 + d)], v_command_m_s=0.05)
    assert again == fresh
    assert [c["point_m"] for c in first.corners] != [c["point_m"] for c in again.corners]
    np.testing.assert_allclose([c["point_m"] for c in again.corners], bigger[1:4], atol=1e-9)
