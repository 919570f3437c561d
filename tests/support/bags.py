"""ROS 2 bags for the tests: written with rosbags' own writer, small, valid unless a test breaks them."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def write_bag(path: Path, *, topics=("/joint_states",), imu=True, n=30) -> Path:
    """An MCAP bag folder at ``path``: ``n`` JointState messages on each of ``topics`` (UR joint
    names in UR order, every position 0.1 k rad at message k, 500 Hz header stamps) and, with
    ``imu``, as many Imu messages (at rest, 9.81 m/s^2 up)."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    JointState, Imu = ts.types["sensor_msgs/msg/JointState"], ts.types["sensor_msgs/msg/Imu"]
    Header, Time = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    V3, Q4 = ts.types["geometry_msgs/msg/Vector3"], ts.types["geometry_msgs/msg/Quaternion"]
    names = ["shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint",
             "wrist_3_joint"]
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = [w.add_connection(t, JointState.__msgtype__, typestore=ts) for t in topics]
        ci = w.add_connection("/imu", Imu.__msgtype__, typestore=ts) if imu else None
        for k in range(n):
            ns = 1_700_000_000_000_000_000 + 2_000_000 * k
            hdr = Header(stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id="base")
            for c in conns:
                msg = JointState(header=hdr, name=names, position=np.full(6, 0.1 * k), velocity=np.zeros(6),
                                 effort=np.zeros(6))
                w.write(c, ns, ts.serialize_cdr(msg, JointState.__msgtype__))
            if ci is not None:
                msg = Imu(header=hdr, orientation=Q4(x=0.0, y=0.0, z=0.0, w=1.0), orientation_covariance=np.zeros(9),
                          angular_velocity=V3(x=0.0, y=0.0, z=0.0), angular_velocity_covariance=np.zeros(9),
                          linear_acceleration=V3(x=0.0, y=0.0, z=9.81), linear_acceleration_covariance=np.zeros(9))
                w.write(ci, ns + 1000, ts.serialize_cdr(msg, Imu.__msgtype__))
    return path


# --- ROS 1: a UR with ur_modern_driver and a laser tracker bridged into ROS ----------------------
ROS1_T0_NS = 1_600_000_000_000_000_000      # host ROS time of the first joint state
ROS1_NAMES = ["wrist_3_joint", "elbow_joint", "shoulder_pan_joint", "wrist_1_joint", "shoulder_lift_joint",
              "wrist_2_joint"]                # the driver's order, not UR's
ROS1_Q0 = np.array([0.0, -0.9, 0.9, -1.57, -1.5708, 0.0])


class Ros1Scenario:
    """The ROS 1 bag's content and its truth (seconds from ROS1_T0_NS, the host clock).

    /joint_states at ``joint_rate_hz``: a full base-joint turn (minimum-jerk, peak ~1 rad/s,
    TCP ~0.8 m/s) with wrist 3 turning back as much, the other joints swinging a little (so
    that the tool's orientation varies and the SMR offset is observable). The tracker
    measures the SMR (the tool's offset + ``smr_delta_m``) every 1 / ``tracker_rate_hz`` s,
    maps it with ``T_tracker_base``, adds ``noise_m``; points are lost (``dropout`` of them at
    random, and all in ``burst_s``), ``n_stale`` repeat the point before, ``n_glitch`` are off by
    ``glitch_m``; points go out in batches of 1-4 measurement slots, every point of a batch
    stamped (2 us apart) at the last slot's time + ``latency_s`` + a jitter in +/-``jitter_s``.
    """

    def __init__(self, *, seed=7, duration_s=16.0, joint_rate_hz=125.0, tracker_rate_hz=10.0, latency_s=0.150,
                 jitter_s=1e-4, noise_m=2e-5, dropout=0.1, burst_s=(7.6, 8.4), n_stale=4, n_glitch=3,
                 glitch_m=0.008, smr_delta_m=(4e-4, -3e-4, 5e-4), max_batch=4):
        from fusionctl.core.kinematics import RobotKinematics
        from fusionctl.robots import load_robot, load_tool

        rng = np.random.default_rng(seed)
        self.kin = RobotKinematics(load_robot("ur5e"), None, load_tool("sensing-unit"))
        self.latency_s, self.tracker_rate_hz, self.jitter_s = latency_s, tracker_rate_hz, jitter_s
        self.t_joint = np.arange(0.0, duration_s, 1.0 / joint_rate_hz)
        self.q = self.motion(self.t_joint)
        R = np.array([[np.cos(0.7), -np.sin(0.7), 0.0], [np.sin(0.7), np.cos(0.7), 0.0], [0.0, 0.0, 1.0]])
        tilt = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(0.01), -np.sin(0.01)], [0.0, np.sin(0.01), np.cos(0.01)]])
        self.T_tracker_base = np.eye(4)
        self.T_tracker_base[:3, :3] = tilt @ R
        self.T_tracker_base[:3, 3] = [2.1, -0.4, 0.3]
        self.smr_tool = np.asarray(self.kin.tool.smr_tool) + np.asarray(smr_delta_m)
        # the tracker's measurement slots, and which of them reach the bag
        tau = np.arange(0.5, duration_s - 0.5 - latency_s, 1.0 / tracker_rate_hz)
        y = self.smr_in_tracker(tau) + rng.normal(0.0, noise_m, (tau.size, 3))
        lost = (rng.random(tau.size) < dropout) | ((tau >= burst_s[0]) & (tau <= burst_s[1]))
        moving = np.flatnonzero(~lost & (np.abs(self.base_rate(tau)) > 0.3))
        picks = rng.choice(moving[1:], n_stale + n_glitch, replace=False)
        self.stale_slots = np.sort(picks[:n_stale])
        self.glitch_slots = np.sort(picks[n_stale:])
        for k in self.stale_slots:                           # the last point published before it, again
            prev = np.flatnonzero(~lost[:k])[-1]
            y[k] = y[prev]
        y[self.glitch_slots] += glitch_m * np.array([0.6, 0.0, 0.8])
        stamps, points, slots = [], [], []
        k = 0
        while k < tau.size:
            n = int(rng.integers(1, max_batch + 1))
            members = [j for j in range(k, min(k + n, tau.size)) if not lost[j]]
            stamp = tau[min(k + n, tau.size) - 1] + latency_s + rng.uniform(-jitter_s, jitter_s)
            for i, j in enumerate(members):
                stamps.append(stamp + 2e-6 * i)
                points.append(y[j])
                slots.append(j)
            k += n
        self.tau, self.lost = tau, lost
        self.tracker_stamp = np.asarray(stamps)
        self.tracker_points = np.asarray(points)
        self.tracker_slot = np.asarray(slots)

    @staticmethod
    def base_angle(t):
        s = np.clip((np.asarray(t) - 2.0) / 12.0, 0.0, 1.0)
        return 2 * np.pi * (10 * s**3 - 15 * s**4 + 6 * s**5)

    def base_rate(self, t):
        s = np.clip((np.asarray(t) - 2.0) / 12.0, 0.0, 1.0)
        return 2 * np.pi * (30 * s**2 - 60 * s**3 + 30 * s**4) / 12.0

    def motion(self, t):
        """Joint angles (N, 6), UR order, at times t (s)."""
        t = np.asarray(t, float)
        q = np.tile(ROS1_Q0, (t.size, 1))
        turn = self.base_angle(t)
        q[:, 0] += turn
        q[:, 1] += 0.15 * np.sin(2 * np.pi * 0.23 * t)
        q[:, 2] += 0.20 * np.sin(2 * np.pi * 0.17 * t + 1.0)
        q[:, 3] += 0.30 * np.sin(2 * np.pi * 0.31 * t)
        q[:, 4] += 0.40 * np.sin(2 * np.pi * 0.13 * t)
        q[:, 5] += -turn + 0.2 * np.sin(2 * np.pi * 0.29 * t)
        return q

    def smr_in_tracker(self, t):
        T = self.kin.poses(self.motion(t), "tool")
        p = T[:, :3, 3] + T[:, :3, :3] @ self.smr_tool
        return p @ self.T_tracker_base[:3, :3].T + self.T_tracker_base[:3, 3]

    def tcp_speed_max(self):
        p = self.kin.poses(self.q, "tool")[:, :3, 3]
        return float(np.max(np.linalg.norm(np.diff(p, axis=0), axis=1) * (1.0 / np.diff(self.t_joint)[0])))


def write_ros1_bag(path: Path, sc: Ros1Scenario, *, tracker_topic="/tracker/point", extras=True) -> Path:
    """A ROS 1 bag (rosbags' rosbag1 Writer) of scenario ``sc``: /joint_states (names in
    ROS1_NAMES order, header = sample time, received 0.3 ms later), the tracker's PointStamped
    in tracker_frame (header = batch stamp) and, with ``extras``, /tool_velocity, /wrench and
    /joint_temperature at 125 Hz / 1 Hz (/joint_temperature: one message per joint)."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    T = ts.types
    Header, Time = T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"]
    V3 = T["geometry_msgs/msg/Vector3"]

    def header(t_s, frame, seq):
        ns = ROS1_T0_NS + int(round(t_s * 1e9))
        return Header(seq=seq, stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id=frame), ns

    order = [ROS1_NAMES.index(n) for n in UR_JOINT_NAMES]      # message index of each UR joint
    msgs = []
    with Writer(path) as w:
        cj = w.add_connection("/joint_states", "sensor_msgs/msg/JointState", typestore=ts)
        ct = w.add_connection(tracker_topic, "geometry_msgs/msg/PointStamped", typestore=ts)
        qd = np.gradient(sc.q, sc.t_joint, axis=0)
        for k, t in enumerate(sc.t_joint):
            hdr, ns = header(t, "", k)
            pos, vel = np.empty(6), np.empty(6)
            pos[order], vel[order] = sc.q[k], qd[k]
            msg = T["sensor_msgs/msg/JointState"](header=hdr, name=ROS1_NAMES, position=pos, velocity=vel,
                                                  effort=np.full(6, 0.5))
            msgs.append((ns + 300_000, cj, ts.serialize_ros1(msg, msg.__msgtype__)))
        for k, (t, p) in enumerate(zip(sc.tracker_stamp, sc.tracker_points)):
            hdr, ns = header(t, "tracker_frame", k)
            msg = T["geometry_msgs/msg/PointStamped"](header=hdr, point=T["geometry_msgs/msg/Point"](
                x=float(p[0]), y=float(p[1]), z=float(p[2])))
            msgs.append((ns + 200_000, ct, ts.serialize_ros1(msg, msg.__msgtype__)))
        if extras:
            cv = w.add_connection("/tool_velocity", "geometry_msgs/msg/TwistStamped", typestore=ts)
            cw = w.add_connection("/wrench", "geometry_msgs/msg/WrenchStamped", typestore=ts)
            cT = w.add_connection("/joint_temperature", "sensor_msgs/msg/Temperature", typestore=ts)
            for k, t in enumerate(sc.t_joint):
                hdr, ns = header(t, "base", k)
                tw = T["geometry_msgs/msg/Twist"](linear=V3(x=0.1 * t, y=0.0, z=0.0), angular=V3(x=0.0, y=0.0, z=1.0))
                msg = T["geometry_msgs/msg/TwistStamped"](header=hdr, twist=tw)
                msgs.append((ns + 400_000, cv, ts.serialize_ros1(msg, msg.__msgtype__)))
                wr = T["geometry_msgs/msg/Wrench"](force=V3(x=0.0, y=0.0, z=-9.0), torque=V3(x=0.0, y=0.0, z=0.0))
                msg = T["geometry_msgs/msg/WrenchStamped"](header=hdr, wrench=wr)
                msgs.append((ns + 500_000, cw, ts.serialize_ros1(msg, msg.__msgtype__)))
            for s in range(int(sc.t_joint[-1]) + 1):
                for j, name in enumerate(UR_JOINT_NAMES):
                    hdr, ns = header(float(s), name, s)
                    msg = T["sensor_msgs/msg/Temperature"](header=hdr, temperature=30.0 + j + 0.1 * s, variance=0.0)
                    msgs.append((ns + 600_000 + j, cT, ts.serialize_ros1(msg, msg.__msgtype__)))
        for log_ns, conn, raw in sorted(msgs, key=lambda m: m[0]):
            w.write(conn, log_ns, raw)
    return path


UR_JOINT_NAMES = ["shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint",
                  "wrist_3_joint"]
