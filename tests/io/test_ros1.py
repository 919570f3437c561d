"""ROS 1 bags (rosbags' rosbag1 Writer, tests/support/bags.py): reading, the tracker's latency, the
whole chain ingest -> run -> evaluate -> report, and their errors.

The scenario (tests/support/bags.py `Ros1Scenario`): /joint_states at 125 Hz with the joint names
shuffled, a full base-joint turn (peak ~1 rad/s, TCP ~0.85 m/s) with wrist 3 turning back,
and a 10 Hz tracker 150 ms late whose points go out in batches of 1-4 slots, every batch
stamped within +/-0.1 ms of its last slot's time + the latency; 10 % of the points and a
0.8 s burst at full speed are lost, 4 points are stale repeats, 3 are off by 8 mm.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from tests.support.bags import ROS1_T0_NS, Ros1Scenario, write_ros1_bag
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from fusionctl.cli import cli
from fusionctl.core import latency
from fusionctl.errors import DataError
from fusionctl.io import detect, rosbag
from fusionctl.io.parquet import read_table

# Tolerance of the latency: the batch stamps' jitter is uniform in +/-0.1 ms, so a stamp is
# never off by more than that; the fit over ~120 points must land inside that bound.
LATENCY_TOL_S = 1e-4


@pytest.fixture(scope="module")
def scenario():
    return Ros1Scenario()


@pytest.fixture(scope="module")
def bag(tmp_path_factory, scenario):
    return write_ros1_bag(tmp_path_factory.mktemp("ros1") / "session.bag", scenario)


def _run(tmp_path, scenario, timing="", tracker_options=""):
    run = tmp_path / "run"
    (run / "raw").mkdir(parents=True)
    write_ros1_bag(run / "raw" / "session.bag", scenario)
    (run / "run.toml").write_text(
        'path = "ros1"\nrobot = "ur5e"\n[devices.robot]\nfile = "raw/session.bag"\nformat = "rosbag"\n'
        f'[devices.tracker]\nfile = "raw/session.bag"\nformat = "rosbag"\n{tracker_options}'
        + (f"[timing]\n{timing}" if timing else ""))
    return run


def test_reader_maps_joints_by_name_and_reads_the_tracker(bag, scenario):
    assert rosbag.is_bag(bag) and detect.detect(bag) == "rosbag"
    assert rosbag.kinds_in(bag) == ["robot", "tracker"]
    robot = detect.read(bag, "robot", "rosbag")
    q = robot.table.select([f"actual_q_{i}" for i in range(6)]).to_numpy()
    assert robot.table.height == scenario.t_joint.size == 2000
    assert np.array_equal(q, scenario.q)                          # UR order from shuffled names
    assert robot.table["t_ns"][1] - robot.table["t_ns"][0] == 8_000_000 and robot.report["bag"] == "ros1"
    # the driver's extra topics, at the joint-state times
    assert robot.table["actual_TCP_force_2"].to_list() == [-9.0] * 2000
    assert robot.table["joint_temperatures_3"][0] == pytest.approx(33.0)
    assert robot.table["joint_temperatures_3"][125] == pytest.approx(33.1)   # 1 s later, 1 Hz topic
    assert set(robot.report["auxiliary"]) == {"/tool_velocity", "/wrench", "/joint_temperature"}
    tracker = detect.read(bag, "tracker", "rosbag")
    assert tracker.table.height == scenario.tracker_stamp.size
    assert tracker.report["frame_id"] == "tracker_frame"
    assert np.array_equal(tracker.table.select(["x", "y", "z"]).to_numpy(), scenario.tracker_points)


def test_log_time_instead_of_header(bag):
    st = detect.read(bag, "robot", "rosbag", {"time_source": "log"})
    assert st.table["t_ns"][0] == ROS1_T0_NS + 300_000               # received 0.3 ms after its stamp


def test_exact_batch_ties_are_kept_1_ns_apart(tmp_path):
    sc = Ros1Scenario(jitter_s=0.0)
    sc.tracker_stamp = np.round(sc.tracker_stamp, 3)              # every point of a batch: one stamp
    st = detect.read(write_ros1_bag(tmp_path / "b.bag", sc, extras=False), "tracker", "rosbag")
    t = st.table["t_ns"].to_numpy()
    assert st.report["stamp_ties"] > 0 and np.all(np.diff(t) > 0)
    # a stale repeat inside its batch now has the stamp and the point of the one before: a duplicate
    assert st.report["rows_read"] == sc.tracker_stamp.size
    assert st.table.height == sc.tracker_stamp.size - st.report["duplicates_dropped"]


@pytest.mark.parametrize("options, message", [
    ({"frame_id": "world"}, "not the frame_id 'world'"),
    ({"topic": "/laser"}, "no geometry_msgs/msg/PointStamped topic '/laser' (has: /tracker/point)"),
])
def test_bad_tracker_options_name_file_and_key(bag, options, message):
    with pytest.raises(DataError) as exc:
        detect.read(bag, "tracker", "rosbag", options)
    assert message in exc.value.message and exc.value.file == str(bag) and exc.value.key


def test_a_wrong_type_on_an_auxiliary_topic(tmp_path, scenario):
    bag = write_ros1_bag(tmp_path / "b.bag", scenario, tracker_topic="/wrench", extras=False)
    with pytest.raises(DataError) as exc:
        detect.read(bag, "robot", "rosbag")
    assert "topic /wrench is geometry_msgs/msg/PointStamped, not geometry_msgs/msg/WrenchStamped" in exc.value.message
    assert exc.value.key == "devices.robot.options.wrench_topic"


def test_a_ros1_bag_not_named_bag(tmp_path, bag):
    other = tmp_path / "session.dat"
    other.write_bytes(bag.read_bytes())
    with pytest.raises(DataError, match=r"must be named \*\.bag"):
        detect.read(other, "robot", "rosbag")


def test_a_truncated_ros1_bag(tmp_path, bag):
    cut = tmp_path / "cut.bag"
    cut.write_bytes(bag.read_bytes()[:5000])
    with pytest.raises(DataError, match="not a readable ROS 1 bag"):
        detect.read(cut, "robot", "rosbag")


# --- the latency, on arrays -------------------------------------------------------------------------
def test_debatch_and_stale_points():
    t = np.array([0.3, 0.3001, 0.3002, 0.5, 0.5001, 0.6])       # batches of 3, 2, 1 at 10 Hz
    starts = latency.batch_starts(t)
    assert starts.tolist() == [0, 3, 5]
    t_new, slot = latency.debatch(t, 10.0, starts)
    assert np.allclose(t_new, [0.1002, 0.2002, 0.3002, 0.4001, 0.5001, 0.6]) and slot.tolist() == [2, 1, 0, 1, 0, 0]
    y = np.array([[0, 0, 0], [1, 0, 0], [1, 0, 0], [np.nan] * 3, [1, 0, 0], [2, 0, 0]], float)
    assert latency.stale_points(y).tolist() == [False, False, True, False, True, False]


def _reference(sc):
    T = sc.kin.poses(sc.q, "tool")
    return sc.t_joint, T[:, :3, 3], T[:, :3, :3], np.ones(len(T), bool)


def test_latency_of_the_batched_tracker(scenario):
    est = latency.estimate_latency(*_reference(scenario), scenario.tracker_stamp, scenario.tracker_points,
                                   smr_prior=np.asarray(scenario.kin.tool.smr_tool))
    assert est.ok and abs(est.latency_s - scenario.latency_s) < LATENCY_TOL_S
    assert est.sigma_s < LATENCY_TOL_S and est.confidence > 0.5
    d = est.details
    assert d["stale_points"] == 4 and d["outliers"] == 3                # as the scenario made them
    assert d["rate_hz"] == pytest.approx(10.0, rel=1e-3)
    assert np.allclose(d["smr_tool_m"], scenario.smr_tool, atol=5e-5)


def test_no_motion_no_latency(scenario):
    t, p, R, ok = _reference(scenario)
    still = np.tile(scenario.tracker_points[:1], (scenario.tracker_points.shape[0], 1))
    still = still + np.random.default_rng(0).normal(0, 2e-5, still.shape)
    est = latency.estimate_latency(t, p, R, ok, scenario.tracker_stamp, still)
    assert not est.ok and est.confidence == 0.0


# --- the chain ---------------------------------------------------------------------------------------
@pytest.mark.slow
def test_ros1_bag_ingests_aligns_evaluates_and_reports(tmp_path, scenario):
    run = _run(tmp_path, scenario)
    r = CliRunner()
    res = r.invoke(cli, ["ingest", str(run)])
    assert res.exit_code == 0, res.output
    timing = json.loads((run / "timing.json").read_text())["streams"]["tracker"]
    assert abs(timing["latency_s"] - scenario.latency_s) < LATENCY_TOL_S
    assert timing["offset_s"] == pytest.approx(-timing["latency_s"], abs=1e-9) and timing["drift_ppm"] == 0.0
    assert timing["stale_points"] == 4 and timing["confidence"] > 0.5
    tracker, _ = read_table(run / "aligned" / "tracker.parquet", schema="tracker")
    assert tracker.height == scenario.tracker_stamp.size and tracker["x"].null_count() == 4   # stale nulled

    res = r.invoke(cli, ["run", str(run), "-e", "fk", "-e", "rpd"])
    assert res.exit_code == 1 and "no controller TCP" in res.output and "use the 'fk' estimator" in res.output
    res = r.invoke(cli, ["evaluate", str(run)])
    assert res.exit_code == 1 and "use --source fk" in res.output
    res = r.invoke(cli, ["evaluate", str(run), "--source", "fk", "-e", "fk"])
    assert res.exit_code == 0, res.output
    reg = json.loads((run / "evaluation" / "registration.json").read_text())
    assert reg["n_outliers"] == 3                                    # the 8 mm glitches, nothing else
    T = np.asarray(reg["T_tracker_base"])
    assert np.linalg.norm(T[:3, 3] - scenario.T_tracker_base[:3, 3]) < 2e-4
    assert Rotation.from_matrix(T[:3, :3] @ scenario.T_tracker_base[:3, :3].T).magnitude() < 1e-4
    assert np.allclose(reg["smr_tool_m"], scenario.smr_tool, atol=1e-4)
    assert not any(n.startswith("Robust loss") for n in reg["notes"])      # the default fit, as before
    res = r.invoke(cli, ["evaluate", str(run), "--source", "fk", "-e", "fk", "--loss", "huber",
                         "--loss-scale-mm", "0.2"])
    assert res.exit_code == 0, res.output
    huber = json.loads((run / "evaluation" / "registration.json").read_text())
    assert "Robust loss huber with scale 0.2 mm: 3 of" in " ".join(huber["notes"]) and huber["n_outliers"] == 3
    assert np.linalg.norm(np.asarray(huber["T_tracker_base"])[:3, 3] - scenario.T_tracker_base[:3, 3]) < 2e-4
    res = r.invoke(cli, ["report", str(run)])
    assert res.exit_code == 0, res.output
    html = (run / "report" / "index.html").read_text()
    assert "3 outliers" in html and "latency" in html


@pytest.mark.slow
def test_a_low_confidence_latency_is_refused_unless_asked(tmp_path):
    """A tracker with 5 mm noise: the latency's jackknife sigma is ~2.5 ms, its confidence ~0.4."""
    run = _run(tmp_path, Ros1Scenario(noise_m=5e-3))
    res = CliRunner().invoke(cli, ["ingest", str(run)])
    assert res.exit_code == 0, res.output
    assert "below [timing] min_latency_confidence 0.5: not applied" in res.output
    assert "apply_low_confidence_latency = true" in res.output
    assert not (run / "aligned" / "tracker.parquet").exists()
    (run / "run.toml").write_text((run / "run.toml").read_text() + "[timing]\napply_low_confidence_latency = true\n")
    res = CliRunner().invoke(cli, ["align", str(run)])
    assert res.exit_code == 0, res.output
    assert "applied because apply_low_confidence_latency is set" in res.output
    assert (run / "aligned" / "tracker.parquet").is_file()


@pytest.mark.slow
def test_a_manual_latency(tmp_path, scenario):
    run = _run(tmp_path, scenario, timing="tracker_offset_s = -0.2\n")
    res = CliRunner().invoke(cli, ["ingest", str(run)])
    assert res.exit_code == 0, res.output
    doc = json.loads((run / "timing.json").read_text())
    entry = doc["streams"]["tracker"]
    assert entry["manual"] and entry["offset_s"] == -0.2 and "unused_manual" not in doc
    assert abs(entry["automatic"]["latency_s"] - scenario.latency_s) < LATENCY_TOL_S
