"""ROS 2 bags (sqlite3 and MCAP) with JointState and Imu, written with rosbags' own writer."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from fusionctl.cli import cli
from fusionctl.errors import DataError
from fusionctl.io import detect, rosbag
from fusionctl.io.parquet import read_table

TS = get_typestore(Stores.ROS2_HUMBLE)
# a driver with a tf prefix that publishes the joints in alphabetical order
NAMES = ["ur5e_elbow_joint", "ur5e_shoulder_lift_joint", "ur5e_shoulder_pan_joint",
         "ur5e_wrist_1_joint", "ur5e_wrist_2_joint", "ur5e_wrist_3_joint"]
UR_ORDER = [2, 1, 0, 3, 4, 5]      # index in NAMES of shoulder_pan, shoulder_lift, elbow, wrist 1-3
T0 = 1_700_000_000_000_000_000     # header stamps: driver PC wall clock, ns


def q_true(k):
    """Joint angles (UR order) of message k."""
    return np.array([0.1 + 1e-3 * k, -1.5, 1.2 + 2e-3 * k, -0.3, 1.57, -0.01 * k])


def _header(ns):
    Time = TS.types["builtin_interfaces/msg/Time"]
    return TS.types["std_msgs/msg/Header"](stamp=Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000),
                                           frame_id="base")


def write_bag(path, storage, n_joint=50, n_imu=10, duplicate=None):
    JointState = TS.types["sensor_msgs/msg/JointState"]
    Imu = TS.types["sensor_msgs/msg/Imu"]
    V3 = TS.types["geometry_msgs/msg/Vector3"]
    Q4 = TS.types["geometry_msgs/msg/Quaternion"]
    with Writer(path, version=9, storage_plugin=storage) as w:
        cj = w.add_connection("/joint_states", JointState.__msgtype__, typestore=TS)
        ci = w.add_connection("/imu/data", Imu.__msgtype__, typestore=TS)
        msgs = []
        for k in range(n_joint):
            ns = T0 + k * 2_000_000
            q = q_true(k)
            pos = np.empty(6)
            pos[UR_ORDER] = q                         # reorder UR -> message order
            msg = JointState(header=_header(ns), name=NAMES, position=pos,
                             velocity=pos * 0.0 + 0.5, effort=pos * 0.0 + 1.25)
            msgs.append((ns + 300_000, cj, TS.serialize_cdr(msg, JointState.__msgtype__)))
            if duplicate == k:
                msgs.append((ns + 400_000, cj, TS.serialize_cdr(msg, JointState.__msgtype__)))
        for k in range(n_imu):
            ns = T0 + 5_000_000 + k * 10_000_000
            msg = Imu(header=_header(ns), orientation=Q4(x=0.0, y=0.0, z=0.0, w=1.0),
                      orientation_covariance=np.zeros(9), angular_velocity=V3(x=0.01 * k, y=0.0, z=-0.02),
                      angular_velocity_covariance=np.zeros(9),
                      linear_acceleration=V3(x=0.1, y=-0.2, z=9.81), linear_acceleration_covariance=np.zeros(9))
            msgs.append((ns + 100_000, ci, TS.serialize_cdr(msg, Imu.__msgtype__)))
        for log_ns, conn, raw in sorted(msgs, key=lambda m: m[0]):
            w.write(conn, log_ns, raw)
    return path


@pytest.mark.parametrize("storage", [StoragePlugin.SQLITE3, StoragePlugin.MCAP])
def test_joint_states_in_ur_order(tmp_path, storage):
    bag = write_bag(tmp_path / "bag", storage)
    assert rosbag.is_bag(bag) and detect.detect(bag) == "rosbag"
    assert rosbag.kinds_in(bag) == ["robot", "imu"]
    st = detect.read(bag, "robot", "rosbag")
    df = st.table
    assert df.height == 50 and df["t_ns"][0] == T0 and df["t_ns"][1] - df["t_ns"][0] == 2_000_000
    q = df.select([f"actual_q_{i}" for i in range(6)]).to_numpy()
    assert np.array_equal(q, np.vstack([q_true(k) for k in range(50)]))
    assert df["actual_qd_3"].to_list() == [0.5] * 50 and df["actual_current_0"][0] == 1.25
    assert st.report["topic"] == "/joint_states" and st.report["rate_hz"] == 500.0
    imu = detect.read(bag, "imu", "rosbag").table
    assert imu.columns == ["t_ns", "packet_counter", "acc_x", "acc_y", "acc_z", "gyr_x", "gyr_y", "gyr_z",
                           "quat_w", "quat_x", "quat_y", "quat_z"]
    assert imu["t_ns"][0] == T0 + 5_000_000 and imu["acc_z"][0] == 9.81 and imu["gyr_x"][3] == pytest.approx(0.03)
    assert imu["packet_counter"].to_list() == list(range(10))


def test_bare_mcap_file(tmp_path):
    bag = write_bag(tmp_path / "bag", StoragePlugin.MCAP)
    mcap = next(bag.glob("*.mcap"))
    assert rosbag.is_bag(mcap) and detect.detect(mcap) == "rosbag"
    assert detect.read(mcap, "robot", "rosbag").table.height == 50


def test_duplicate_message_dropped_and_counted(tmp_path):
    bag = write_bag(tmp_path / "bag", StoragePlugin.SQLITE3, duplicate=7)
    st = detect.read(bag, "robot", "rosbag")
    assert st.report["rows_read"] == 51 and st.report["duplicates_dropped"] == 1 and st.table.height == 50


def test_joint_names_must_be_ur_joints(tmp_path):
    with pytest.raises(DataError) as exc:
        rosbag.joint_order(["a", "b", "c", "d", "e", "f"], tmp_path)
    assert "shoulder_pan_joint" in exc.value.message


def test_ingest_a_bag_run(tmp_path):
    """A run whose robot and imu come from one bag (the robot's clock is the reference)."""
    run = tmp_path / "run"
    (run / "raw").mkdir(parents=True)
    write_bag(run / "raw" / "session", StoragePlugin.MCAP, n_joint=600, n_imu=120)
    (run / "run.toml").write_text('path = "bag"\nrobot = "ur5e"\n'
                                  '[devices.robot]\nfile = "raw/session"\nformat = "rosbag"\n'
                                  '[devices.imu]\nfile = "raw/session"\nformat = "rosbag"\n')
    res = CliRunner().invoke(cli, ["ingest", str(run)])
    assert res.exit_code == 0, res.output
    robot, meta = read_table(run / "streams" / "robot.parquet", schema="robot")
    assert robot.height == 600 and robot["actual_q_2"][10] == pytest.approx(q_true(10)[2])
    assert list(meta["source_sha256"]) == ["raw/session"]
    imu, meta = read_table(run / "streams" / "imu.parquet", schema="imu")
    assert imu.height == 120 and meta["ingest"]["format"] == "rosbag"
    assert (run / "aligned" / "robot.parquet").is_file() and (run / "timing.json").is_file()
