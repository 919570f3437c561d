"""Path geometry and jerk-limited time parametrisation (fusionctl.core.paths)."""

import numpy as np
import pytest

from fusionctl.core import paths as P
from fusionctl.core.robot import rpy_matrix

FEED, A_MAX, J_MAX = 0.15, 1.2, 20.0
CENTRE = (-0.40, -0.05, 0.25)


def _turn_deg(a, b, c):
    """Direction change of the polyline a -> b -> c at b (degrees, 0 = straight on)."""
    u, v = b - a, c - b
    cos = u @ v / np.linalg.norm(u) / np.linalg.norm(v)
    return float(np.degrees(np.arccos(np.clip(cos, -1, 1))))


def test_triangle_is_isosceles_right_with_50_mm_legs_along_x_and_y():
    g = P.triangle()
    w = g.waypoints
    np.testing.assert_allclose(w[2] - w[1], [0.05, 0.0], atol=1e-15)
    np.testing.assert_allclose(w[3] - w[1], [0.0, 0.05], atol=1e-15)
    lengths = [s.length for s in g.segments]
    np.testing.assert_allclose(lengths, [0.05, 0.05 * np.sqrt(2), 0.05], rtol=1e-12)
    assert _turn_deg(w[3], w[1], w[2]) == pytest.approx(90.0)     # right angle at W1
    assert _turn_deg(w[1], w[2], w[3]) == pytest.approx(135.0)    # 45-degree corners
    assert _turn_deg(w[2], w[3], w[1]) == pytest.approx(135.0)


def test_circle_has_radius_50_mm_and_runs_counter_clockwise_once():
    g = P.circle()
    (arc,) = g.segments
    assert arc.radius == pytest.approx(0.05, abs=1e-12)
    assert arc.length == pytest.approx(np.pi * 0.1, rel=1e-12)
    s = np.linspace(0, arc.length, 1001)
    pts = arc.point(s)
    np.testing.assert_allclose(np.linalg.norm(pts - arc.centre, axis=1), 0.05, atol=1e-12)
    np.testing.assert_allclose(pts[0], pts[-1], atol=1e-12)
    # counter-clockwise: the signed area (shoelace) is positive and equals pi r^2
    area = 0.5 * np.sum(pts[:-1, 0] * pts[1:, 1] - pts[1:, 0] * pts[:-1, 1])
    assert area == pytest.approx(np.pi * 0.05**2, rel=1e-5)


def test_iso_contour_waypoints_and_features_are_as_documented():
    g = P.iso()
    w = {k: v * 1e3 for k, v in g.waypoints.items()}   # mm
    assert sorted(w) == list(range(1, 32))               # W1..W31 (Fig. 9 shows W28-W31)
    # closed contour: the last segment returns to W1
    np.testing.assert_allclose(g.segments[-1].end * 1e3, w[1], atol=1e-12)
    for a, b in zip(g.segments[:-1], g.segments[1:]):
        np.testing.assert_allclose(a.end, b.start, atol=1e-15)
    # acute corners: 60 degrees at W3, 30 degrees at W16 (interior angle = 180 - turn)
    assert 180 - _turn_deg(w[2], w[3], w[4]) == pytest.approx(60.0, abs=1e-9)
    assert 180 - _turn_deg(w[15], w[16], w[17]) == pytest.approx(30.0, abs=1e-9)
    # 90-degree corners
    for a, b, c in ((8, 9, 10), (10, 11, 12), (24, 25, 26), (25, 26, 27), (30, 31, 1)):
        assert _turn_deg(w[a], w[b], w[c]) == pytest.approx(90.0, abs=1e-9)
    arcs = {lab: s for lab, s in zip(g.labels, g.segments) if isinstance(s, P.Arc)}
    radii = sorted(round(s.radius * 1e3, 9) for s in arcs.values())
    assert radii == [10.0, 10.0, 15.0, 20.0]
    sweeps = sorted(round(abs(np.degrees(s.sweep)), 6) for s in arcs.values())
    assert sweeps == [90.0, 90.0, 180.0, 180.0]
    # the tangent quarter arcs join their neighbours without a kink
    for k, seg in enumerate(g.segments):
        if isinstance(seg, P.Arc) and abs(seg.sweep) < 0.75 * np.pi:   # the quarter arcs
            prev, nxt = g.segments[k - 1], g.segments[k + 1]
            np.testing.assert_allclose(prev.tangent(np.array(prev.length)), seg.tangent(np.array(0.0)), atol=1e-12)
            np.testing.assert_allclose(seg.tangent(np.array(seg.length)), nxt.tangent(np.array(0.0)), atol=1e-12)
    # W28 -> W31 runs along -y with a 3 mm sideways deviation
    assert w[29][0] - w[28][0] == pytest.approx(3.0) and w[31][1] < w[30][1] < w[29][1] < w[28][1]


@pytest.mark.parametrize("dist,vmax", [(0.05, 0.15), (0.005, 0.15), (0.3, 0.05), (1.0, 0.5)])
def test_scurve_reaches_the_distance_within_limits(dist, vmax):
    prof = P.scurve(dist, vmax, A_MAX, J_MAX)
    t = np.linspace(0.0, prof.duration, 20001)
    s, v, a, j = prof.evaluate(t)
    assert s[0] == 0.0 and s[-1] == pytest.approx(dist, rel=1e-12)
    assert v[0] == 0.0 and v[-1] == 0.0
    assert np.all(np.diff(s) >= -1e-15)
    assert v.max() <= vmax * (1 + 1e-12) and np.abs(a).max() <= A_MAX * (1 + 1e-9)
    # the analytic derivatives agree with finite differences of s
    dt = t[1] - t[0]
    np.testing.assert_allclose(np.gradient(s, dt)[1:-1], v[1:-1], atol=vmax * 1e-3)
    np.testing.assert_allclose(np.gradient(v, dt)[2:-2], a[2:-2], atol=2 * J_MAX * dt)
    # jerk bounded: a is Lipschitz with constant J_MAX
    assert np.abs(np.diff(a)).max() / dt <= J_MAX * (1 + 1e-6)
    tj, ta = P._accel_phase(vmax, A_MAX, J_MAX)
    if vmax * (2 * tj + ta) <= dist:      # room to accelerate to vmax and back
        assert prof.v_peak == pytest.approx(vmax) and v.max() == pytest.approx(vmax)
    else:
        assert prof.v_peak < vmax and prof.t_cruise == 0.0


def test_scurve_rejects_non_positive_input():
    with pytest.raises(ValueError):
        P.scurve(0.0, 0.1, 1.0, 10.0)


@pytest.mark.parametrize("name", ["triangle", "circle", "iso"])
@pytest.mark.parametrize("feed", [0.05, 0.15])
def test_planned_path_feed_acceleration_and_jerk(name, feed):
    rate = 5000.0
    plan = P.plan_planar(P.path_geometry(name), feed_m_s=feed, a_max=A_MAX, j_max=J_MAX, centre_m=CENTRE,
                         rate_hz=rate)
    dt = 1.0 / rate
    p = plan.position
    assert np.all(p[:, 2] == CENTRE[2])                     # fixed height
    v = np.gradient(p, dt, axis=0)
    speed = np.linalg.norm(v, axis=1)
    assert speed.max() == pytest.approx(feed, rel=2e-3)      # the feed is reached ...
    assert speed.max() <= feed * (1 + 2e-3)                  # ... and never exceeded
    # tangential acceleration bounded by a_max; total by a_max plus the arcs' v^2/r
    a = np.gradient(v, dt, axis=0)
    a_t = np.einsum("ij,ij->i", a, v) / np.maximum(speed, 1e-9)
    assert np.abs(a_t[speed > 1e-3]).max() <= A_MAX * 1.01
    r_min = min((s.radius for s in P.path_geometry(name).segments if isinstance(s, P.Arc)), default=np.inf)
    assert np.linalg.norm(a, axis=1).max() <= np.hypot(A_MAX, feed**2 / r_min) * 1.01
    # jerk bounded (finite differences of the analytic acceleration): tangential jerk j_max plus
    # the growth of v^2/r while the speed changes on an arc, 2 v a / r
    jerk = np.linalg.norm(np.diff(plan.acceleration, axis=0), axis=1) / dt
    assert jerk.max() <= (J_MAX + 2 * feed * A_MAX / r_min + feed**3 / r_min**2) * 1.01
    # the figure's bounding box is centred where asked, with the run-in before W1
    fig = p[plan.segment >= 1]
    np.testing.assert_allclose(0.5 * (fig.min(0) + fig.max(0))[:2], CENTRE[:2], atol=1e-5)
    np.testing.assert_allclose(p[0, :2], plan.waypoints_base[0][:2], atol=1e-15)
    np.testing.assert_allclose(plan.waypoints_base[1][:2] - plan.waypoints_base[0][:2], [0.03, 0.0], atol=1e-12)


def test_planned_path_stops_at_every_waypoint_and_marks_segments():
    plan = P.plan_planar(P.triangle(), feed_m_s=FEED, a_max=A_MAX, j_max=J_MAX, centre_m=CENTRE, rate_hz=500.0)
    seg = plan.segment
    assert seg[0] == -1 and seg[-1] == -1
    assert list(dict.fromkeys(seg[seg >= 0].tolist())) == [0, 1, 2, 3]
    speed = np.linalg.norm(plan.velocity, axis=1)
    for k in range(1, 4):   # rest at the start of every figure segment (a UR moveL without blend)
        first = np.flatnonzero(seg == k)[0]
        assert speed[first] < 1e-3 * FEED
        np.testing.assert_allclose(plan.position[first, :2], plan.waypoints_base[k][:2], atol=1e-6)
    # standstill of 1 s before and after
    assert plan.motion_start_s == pytest.approx(1.0)
    assert plan.t[-1] - plan.motion_end_s == pytest.approx(1.0, abs=2e-3)


def test_calibration_poses_are_spread_deterministic_and_tilted():
    kw = dict(centre_m=(-0.4, -0.05, 0.3), half_extent_m=(0.14, 0.18, 0.1), tilt_max_rad=0.4,
              yaw_max_rad=0.6, base_rotation=rpy_matrix((np.pi, 0, 0)))
    poses = P.calibration_poses(30, **kw)
    again = P.calibration_poses(30, **kw)
    assert len(poses) == 30
    np.testing.assert_array_equal(np.array(poses), np.array(again))
    pos = np.array([T[:3, 3] for T in poses])
    assert np.all(np.abs(pos - kw["centre_m"]) <= np.array(kw["half_extent_m"]) + 1e-12)
    assert np.all(pos.max(0) - pos.min(0) > 1.5 * np.array(kw["half_extent_m"]))   # spread over the box
    tilts = np.degrees([np.arccos(-T[2, 2]) for T in poses])                     # tool z vs straight down
    assert tilts.max() <= np.degrees(0.4) + 1e-9 and tilts.max() > 15.0
    for T in poses:
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
