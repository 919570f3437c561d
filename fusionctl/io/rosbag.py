"""ROS 1 bags and ROS 2 bags (sqlite3 or MCAP storage) -> the ``robot``, ``imu`` and
``tracker`` streams, via rosbags (``rosbags.highlevel.AnyReader``: its ROS 1 reader for a
``.bag`` file, its ROS 2 reader otherwise).

``sensor_msgs/msg/JointState`` becomes the robot stream: ``position`` -> ``actual_q_0..5``,
``velocity`` -> ``actual_qd_0..5``, ``effort`` -> ``actual_current_0..5`` (ur_robot_driver
publishes the joint motor currents as effort), reordered from the message's ``name`` list to
UR joint order (shoulder_pan ... wrist_3; a name may carry a prefix such as ``ur5e_``).
``sensor_msgs/msg/Imu`` becomes the imu stream: ``linear_acceleration`` -> ``acc_*``,
``angular_velocity`` -> ``gyr_*``, ``orientation`` -> ``quat_*`` (unless its covariance
says "no orientation", -1), and the message index as ``packet_counter``.
``geometry_msgs/msg/PointStamped`` (a laser tracker bridged into ROS) becomes the tracker
stream: ``point`` -> ``x, y, z`` (m, ROS convention), one ``frame_id`` (e.g. tracker_frame).

The robot stream also takes, where the bag has them (ur_modern_driver publishes them beside
``/joint_states``), ``/tool_velocity`` (TwistStamped) -> ``actual_TCP_speed_0..5``,
``/wrench`` (WrenchStamped) -> ``actual_TCP_force_0..5`` and ``/joint_temperature``
(sensor_msgs/Temperature, one message per joint named by its frame_id) ->
``joint_temperatures_0..5``, each interpolated linearly at the joint-state times (held at
its first and last values outside its span). ``/tf`` is not read: the driver's TCP frame is the
flange's, not the tool's, and the evaluation uses FK of the joint angles instead.

Time is the message header stamp (the publishing driver's clock); a zero stamp, or
``time_source = "log"``, takes the bag's receive time instead. Tracker stamps that repeat
exactly (a batch of points stamped when it arrived) are made strictly increasing by 1 ns
steps and counted (``stamp_ties``); the alignment re-times batches (core/latency.py).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import polars as pl

from fusionctl.config import build_config, setting
from fusionctl.errors import DataError, FusionError
from fusionctl.io.formats import Format
from fusionctl.io.stream import Stream

NAME = "rosbag"
UR_JOINTS = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint",
             "wrist_1_joint", "wrist_2_joint", "wrist_3_joint")
MSGTYPES = {"robot": "sensor_msgs/msg/JointState", "imu": "sensor_msgs/msg/Imu",
            "tracker": "geometry_msgs/msg/PointStamped"}
MCAP_MAGIC = b"\x89MCAP"
SQLITE_MAGIC = b"SQLite format 3\x00"
ROS1_MAGIC = b"#ROSBAG V2.0\n"
# optional robot topics: option naming the topic, message type, robot column family
AUXILIARY = (("tool_velocity_topic", "geometry_msgs/msg/TwistStamped", "actual_TCP_speed"),
             ("wrench_topic", "geometry_msgs/msg/WrenchStamped", "actual_TCP_force"),
             ("temperature_topic", "sensor_msgs/msg/Temperature", "joint_temperatures"))
MAX_RANGE_M = 50.0     # as the tracker exports (io/tracker.py): metres, not millimetres


@dataclass(frozen=True)
class RosbagOptions:
    """Reader options of ``[devices.<robot|imu>.options]`` for format ``rosbag``."""

    topic: str = setting("", doc="topic to read (default: the only one of the message type)")
    time_source: Literal["header", "log"] = setting("header",
                                                    doc="'header': message header stamps; 'log': the bag's receive "
                                                        "times")
    tool_velocity_topic: str = setting("/tool_velocity",
                                       doc="robot: TwistStamped topic read as actual_TCP_speed_0..5 when the bag has "
                                           "it ('' : never)")
    wrench_topic: str = setting("/wrench",
                                doc="robot: WrenchStamped topic read as actual_TCP_force_0..5 when the bag has it "
                                    "('' : never)")
    temperature_topic: str = setting("/joint_temperature",
                                     doc="robot: sensor_msgs/Temperature topic (frame_id = joint name) read as "
                                         "joint_temperatures_0..5")
    frame_id: str = setting("", doc="tracker: the frame_id every point must carry (default: any, but one for all)")


def is_bag(path: str | Path) -> bool:
    """A ROS 2 bag folder (metadata.yaml), a bare .mcap / .db3 storage file or a ROS 1 bag."""
    path = Path(path)
    if path.is_dir():
        return (path / "metadata.yaml").is_file()
    if not path.is_file():
        return False
    with open(path, "rb") as fh:
        head = fh.read(16)
    return (head.startswith(MCAP_MAGIC) or head.startswith(ROS1_MAGIC)
            or (head == SQLITE_MAGIC and path.suffix == ".db3"))


def is_ros1(path: Path) -> bool:
    """A ROS 1 bag file (its '#ROSBAG V2.0' header)."""
    if not path.is_file():
        return False
    with open(path, "rb") as fh:
        return fh.read(len(ROS1_MAGIC)) == ROS1_MAGIC


def kinds_in(path: str | Path) -> list[str]:
    """The stream kinds (robot, imu, tracker) a bag holds topics for."""
    with _open(Path(path)) as reader:
        types = {c.msgtype for c in reader.connections}
    return [k for k, t in MSGTYPES.items() if t in types]


def _open(path: Path):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    ros1 = is_ros1(path)
    if ros1 and path.suffix != ".bag":   # rosbags tells ROS 1 from ROS 2 by the suffix
        raise DataError("a ROS 1 bag must be named *.bag (rosbags reads other names as ROS 2)", file=path)
    what = "ROS 1" if ros1 else "ROS 2"
    store = Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE
    try:
        reader = AnyReader([path], default_typestore=get_typestore(store))
        reader.open()
    except Exception as exc:  # noqa: BLE001 - a damaged bag makes rosbags raise anything (struct.error, MemoryError, ...)
        raise DataError(f"not a readable {what} bag ({_brief(exc)})", file=path) from None
    return _Closing(reader)


def _brief(exc: Exception) -> str:
    """One line of a third-party error (rosbags' parse errors span several lines)."""
    text = " ".join(str(exc).split())
    return (text[:160] + "...") if len(text) > 160 else text or type(exc).__name__


class _Closing:
    def __init__(self, reader) -> None:
        self.reader = reader

    def __enter__(self):
        return self.reader

    def __exit__(self, *exc) -> None:
        self.reader.close()


def _stamp(msg: Any, log_ns: int, source: str) -> int:
    if source == "header":
        st = msg.header.stamp
        ns = int(st.sec) * 1_000_000_000 + int(st.nanosec)
        if ns:
            return ns
    return int(log_ns)


def read(path: str | Path, kind: str, options: dict[str, Any] | None = None) -> Stream:
    """The ``kind`` ('robot', 'imu' or 'tracker') stream of a ROS 1 or ROS 2 bag."""
    path = Path(path)
    opts = build_config(RosbagOptions, options, source=f"[devices.{kind}.options] of {path.name}")
    msgtype = MSGTYPES[kind]
    with _open(path) as reader:
        conns = [c for c in reader.connections if c.msgtype == msgtype]
        topics = sorted({c.topic for c in conns})
        if opts.topic:
            if opts.topic not in topics:
                raise DataError(f"no {msgtype} topic '{opts.topic}' (has: {', '.join(topics) or 'none'})",
                                file=path, key=f"devices.{kind}.options.topic")
            conns = [c for c in conns if c.topic == opts.topic]
        elif len(topics) > 1:
            raise DataError(f"several {msgtype} topics ({', '.join(topics)}): name one in "
                            f"[devices.{kind}.options] topic", file=path)
        elif not topics:
            raise DataError(f"no {msgtype} messages in the bag", file=path)
        topic = conns[0].topic
        try:
            if kind == "robot":
                table, extra = _joint_states(reader, conns, path, opts.time_source)
            elif kind == "tracker":
                table, extra = _points(reader, conns, path, opts)
            else:
                table, extra = _imu(reader, conns, path, opts.time_source)
        except FusionError:
            raise
        except Exception as exc:  # noqa: BLE001 - AnyReaderError, or anything from damaged message data
            raise DataError(f"cannot decode a {msgtype} message on topic {conns[0].topic} ({_brief(exc)})",
                            file=path) from None
        table, dropped = _ordered(table, path, topic, break_ties=kind == "tracker")
        if kind == "robot":
            table, found = _auxiliary(reader, table, path, opts)
            if found:
                extra["auxiliary"] = found
    ties = extra.pop("stamp_ties", None)
    report = {"format": NAME, "topic": topic, "msgtype": msgtype, "time_source": opts.time_source,
              "rows_read": table.height + dropped, "rows": table.height, "duplicates_dropped": dropped, **extra}
    if is_ros1(path):
        report["bag"] = "ros1"
    if ties is not None:
        report["stamp_ties"] = ties
    if table.height > 1:
        t_ns = table["t_ns"].to_numpy()
        if kind == "tracker":   # batched stamps: the median step says nothing, the mean rate does
            report["rate_hz"] = round((t_ns.size - 1) * 1e9 / float(t_ns[-1] - t_ns[0]), 6)
        else:
            report["rate_hz"] = round(1e9 / float(np.median(np.diff(t_ns))), 6)
    return Stream(kind=kind, source=path, format=NAME, report=report, table=table,
                  options=asdict(opts))


def joint_order(names: list[str] | tuple[str, ...], path: Path) -> list[int]:
    """Index into ``names`` of each UR joint, matched by name suffix (prefixes are allowed)."""
    order = []
    for j in UR_JOINTS:
        hits = [i for i, n in enumerate(names) if n == j or n.endswith("_" + j) or n.endswith("/" + j)]
        if len(hits) != 1:
            raise DataError(f"JointState names {list(names)} do not contain '{j}' exactly once", file=path)
        order.append(hits[0])
    return order


def _joint_states(reader, conns, path: Path, source: str) -> tuple[pl.DataFrame, dict]:
    t, q, qd, eff = [], [], [], []
    has_v = has_e = True
    orders: dict[tuple[str, ...], list[int]] = {}
    for conn, log_ns, raw in reader.messages(connections=conns):
        msg = reader.deserialize(raw, conn.msgtype)
        names = tuple(msg.name)
        idx = orders.get(names)
        if idx is None:
            idx = orders[names] = joint_order(names, path)
        pos = np.asarray(msg.position, dtype=float)
        if pos.size != len(names):
            raise DataError(f"JointState has {len(names)} names but {pos.size} positions",
                            file=path, time_s=_stamp(msg, log_ns, source) * 1e-9)
        t.append(_stamp(msg, log_ns, source))
        q.append(pos[idx])
        vel = np.asarray(msg.velocity, dtype=float)
        has_v &= vel.size == len(names)
        qd.append(vel[idx] if vel.size == len(names) else np.full(6, np.nan))
        ef = np.asarray(msg.effort, dtype=float)
        has_e &= ef.size == len(names)
        eff.append(ef[idx] if ef.size == len(names) else np.full(6, np.nan))
    cols: dict[str, Any] = {"t_ns": pl.Series("t_ns", t, dtype=pl.Int64)}
    blocks = [("actual_q", q, True), ("actual_qd", qd, has_v), ("actual_current", eff, has_e)]
    for name, rows, present in blocks:
        if present and rows:
            arr = np.vstack(rows)
            for j in range(6):
                cols[f"{name}_{j}"] = arr[:, j]
    return pl.DataFrame(cols), {"joint_names": list(next(iter(orders))) if orders else [],
                                "velocity": bool(has_v and t), "effort": bool(has_e and t)}


def _imu(reader, conns, path: Path, source: str) -> tuple[pl.DataFrame, dict]:
    t, acc, gyr, quat = [], [], [], []
    has_q = True
    for conn, log_ns, raw in reader.messages(connections=conns):
        msg = reader.deserialize(raw, conn.msgtype)
        t.append(_stamp(msg, log_ns, source))
        a, w, o = msg.linear_acceleration, msg.angular_velocity, msg.orientation
        acc.append((a.x, a.y, a.z))
        gyr.append((w.x, w.y, w.z))
        quat.append((o.w, o.x, o.y, o.z))
        has_q &= float(msg.orientation_covariance[0]) != -1.0
    cols: dict[str, Any] = {"t_ns": pl.Series("t_ns", t, dtype=pl.Int64),
                            "packet_counter": pl.Series("packet_counter", np.arange(len(t)), dtype=pl.Int64)}
    for name, rows, labels, present in (("acc", acc, "xyz", True), ("gyr", gyr, "xyz", True),
                                        ("quat", quat, "wxyz", has_q)):
        if present and rows:
            arr = np.asarray(rows, dtype=float)
            for j, a in enumerate(labels):
                cols[f"{name}_{a}"] = arr[:, j]
    return pl.DataFrame(cols), {"orientation": bool(has_q and t), "packet_counter": "message index"}


def _ordered(table: pl.DataFrame, path: Path, topic: str, *, break_ties: bool = False
             ) -> tuple[pl.DataFrame, int]:
    """Drop exact duplicate messages; DataError when time goes backwards or repeats.
    ``break_ties``: different messages sharing a stamp (a batch stamped on arrival) are kept
    in bag order, 1 ns apart (the table's ``stamp_ties`` entry is not touched here)."""
    if table.height == 0:
        raise DataError(f"topic {topic} has no messages", file=path)
    t = table["t_ns"].to_numpy()
    dt = np.diff(t)
    if (dt < 0).any():
        i = int(np.argmax(dt < 0)) + 1
        raise DataError(f"topic {topic}: time goes backwards at message {i} "
                        f"({t[i - 1] * 1e-9:.9f} then {t[i] * 1e-9:.9f} s)", file=path, time_s=t[i] * 1e-9)
    keep = np.ones(t.size, dtype=bool)
    cmp = table.drop("packet_counter") if "packet_counter" in table.columns else table
    for i in np.flatnonzero(dt == 0) + 1:
        if cmp.row(int(i)) != cmp.row(int(i) - 1):
            if break_ties:
                continue
            raise DataError(f"topic {topic}: two different messages share the stamp {t[i] * 1e-9:.9f} s "
                            f"(message {i})", file=path, time_s=t[i] * 1e-9)
        keep[i] = False
    table = table.filter(pl.Series(keep))
    if break_ties:
        table = table.with_columns(pl.Series("t_ns", strictly_increasing(table["t_ns"].to_numpy()),
                                             dtype=pl.Int64))
    return table, int((~keep).sum())


def strictly_increasing(t_ns: np.ndarray) -> np.ndarray:
    """Non-decreasing int64 stamps made strictly increasing: each repeat 1 ns after the one before."""
    t = np.asarray(t_ns, dtype=np.int64).copy()
    for i in range(1, t.size):       # ties are short runs; a loop keeps later stamps exact
        if t[i] <= t[i - 1]:
            t[i] = t[i - 1] + 1
    return t


def _points(reader, conns, path: Path, opts: RosbagOptions) -> tuple[pl.DataFrame, dict]:
    """PointStamped -> t_ns, x, y, z (m); one frame_id (``opts.frame_id`` when given)."""
    t, xyz, frames = [], [], {}
    topic = conns[0].topic
    for conn, log_ns, raw in reader.messages(connections=conns):
        msg = reader.deserialize(raw, conn.msgtype)
        ns = _stamp(msg, log_ns, opts.time_source)
        frame = str(msg.header.frame_id)
        frames.setdefault(frame, len(t))
        if opts.frame_id and frame != opts.frame_id:
            raise DataError(f"topic {topic}: point {len(t)} is in frame '{frame}', not the frame_id "
                            f"'{opts.frame_id}' run.toml names", file=path, time_s=ns * 1e-9,
                            key="devices.tracker.options.frame_id")
        pt = msg.point
        p = (float(pt.x), float(pt.y), float(pt.z))
        if not all(np.isfinite(p)) or max(abs(v) for v in p) > MAX_RANGE_M:
            raise DataError(f"topic {topic}: point {len(t)} is {p}: not a tracker position in metres "
                            f"(finite, within {MAX_RANGE_M:g} m)", file=path, time_s=ns * 1e-9)
        t.append(ns)
        xyz.append(p)
    if len(frames) > 1:
        raise DataError(f"topic {topic}: points in several frames ({', '.join(sorted(frames))}); name the "
                        "tracker's in [devices.tracker.options] frame_id", file=path)
    arr = np.asarray(xyz, dtype=float).reshape(-1, 3)
    stamps = np.asarray(t, dtype=np.int64)
    table = pl.DataFrame({"t_ns": pl.Series("t_ns", stamps, dtype=pl.Int64),
                          "x": arr[:, 0], "y": arr[:, 1], "z": arr[:, 2]})
    ties = int(np.count_nonzero(np.diff(stamps) == 0)) if stamps.size else 0
    return table, {"frame_id": next(iter(frames), ""), "stamp_ties": ties}


def _auxiliary(reader, table: pl.DataFrame, path: Path, opts: RosbagOptions) -> tuple[pl.DataFrame, dict]:
    """The robot table with the optional topics' columns at its times; what was found, by topic."""
    t = table["t_ns"].to_numpy()
    found: dict[str, Any] = {}
    cols: dict[str, np.ndarray] = {}
    by_topic = {c.topic: c for c in reader.connections}
    for option, msgtype, family in AUXILIARY:
        topic = getattr(opts, option)
        if not topic or topic not in by_topic:
            continue
        conn = by_topic[topic]
        if conn.msgtype != msgtype:
            raise DataError(f"topic {topic} is {conn.msgtype}, not {msgtype} (set [devices.robot.options] "
                            f"{option} to another topic, or '' to skip it)", file=path,
                            key=f"devices.robot.options.{option}")
        try:
            series = _aux_series(reader, conn, family, opts.time_source)
        except Exception as exc:  # noqa: BLE001 - AnyReaderError, or anything from damaged message data
            raise DataError(f"cannot decode a {msgtype} message on topic {topic} ({_brief(exc)})",
                            file=path) from None
        n = 0
        for j, (ts, vs) in enumerate(series):
            cols[f"{family}_{j}"] = _interp_held(ts, vs, t)
            n = max(n, ts.size)
        found[topic] = {"columns": f"{family}_0..5", "messages": n}
    if cols:
        table = table.with_columns([pl.Series(k, v, dtype=pl.Float64) for k, v in cols.items()])
    return table, found


def _aux_series(reader, conn, family: str, source: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """Six (times ns, values) series of one auxiliary topic, in UR joint / twist order."""
    if family == "joint_temperatures":
        per: list[tuple[list[int], list[float]]] = [([], []) for _ in UR_JOINTS]
        for _, log_ns, raw in reader.messages(connections=[conn]):
            msg = reader.deserialize(raw, conn.msgtype)
            name = str(msg.header.frame_id)
            hits = [j for j, n in enumerate(UR_JOINTS) if name == n or name.endswith(("_" + n, "/" + n))]
            if len(hits) == 1:
                per[hits[0]][0].append(_stamp(msg, log_ns, source))
                per[hits[0]][1].append(float(msg.temperature))
        return [(np.asarray(a, np.int64), np.asarray(b, float)) for a, b in per]
    t, v = [], []
    for _, log_ns, raw in reader.messages(connections=[conn]):
        msg = reader.deserialize(raw, conn.msgtype)
        body = msg.twist if family == "actual_TCP_speed" else msg.wrench
        a, b = (body.linear, body.angular) if family == "actual_TCP_speed" else (body.force, body.torque)
        t.append(_stamp(msg, log_ns, source))
        v.append((a.x, a.y, a.z, b.x, b.y, b.z))
    ts = np.asarray(t, np.int64)
    arr = np.asarray(v, float).reshape(-1, 6)
    order = np.argsort(ts, kind="stable")
    return [(ts[order], arr[order, j]) for j in range(6)]


def _interp_held(ts: np.ndarray, vs: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``vs`` (at int64 ns ``ts``) linearly at ``t``, held at its first and last values
    (NaN everywhere without samples): the robot stream's columns must stay finite."""
    if ts.size == 0:
        return np.full(t.size, np.nan)
    order = np.argsort(ts, kind="stable")
    return np.interp((t - t[0]) * 1e-9, (ts[order] - t[0]) * 1e-9, vs[order])


# a file or folder check: tried before any text is decoded, whatever the priority (which orders listings)
FORMAT = Format(NAME, ("robot", "imu", "tracker"),
                "ROS 1 bag, ROS 2 bag or MCAP file (JointState, Imu, PointStamped)", RosbagOptions,
                read=read, looks_like_file=is_bag, kinds_in=kinds_in, priority=50)
