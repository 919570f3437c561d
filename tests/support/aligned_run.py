"""A tiny hand-made ingested run for the estimator tests (independent of simulate/ingest).

The arm moves smoothly near a tool-down pose; a "true" robot (the nominal model plus
the given calibration) produces every signal exactly: encoder angles and rates, the
controller's TCP, optical velocities along the sensor axes, IMU specific force.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl
from scipy.spatial.transform import Rotation

from fusionctl.core.kinematics import RobotKinematics
from fusionctl.core.robot import Calibration
from fusionctl.io.parquet import write_table
from fusionctl.robots import calibration_to_toml, load_robot, load_tool
from fusionctl.rundir import write_run_toml

Q0 = np.array([0.0, -1.4, 1.6, -1.77, -1.5708, 0.0])
AMP = np.array([0.06, 0.04, -0.05, 0.01, 0.0, 0.02])   # rad
FREQ = np.array([0.25, 0.25, 0.25, 0.5, 0.25, 0.5])    # Hz
SERVO_LAG_S = 0.004                                    # target_q(t) = actual_q(t + lag)


@dataclass
class Truth:
    t_ns: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    tcp: np.ndarray


def joint_motion(t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ph = 2 * np.pi * FREQ * t[:, None]
    w = 2 * np.pi * FREQ
    # 1 - cos keeps the start at rest (zero velocity) so every filter starts consistent
    q = Q0 + AMP * (1 - np.cos(ph))
    qd = AMP * w * np.sin(ph)
    qdd = AMP * w * w * np.cos(ph)
    return q, qd, qdd


def make_run(root: Path, *, duration_s: float = 2.0, calibration: Calibration | None = None,
             robot: str = "ur5e", streams=("robot", "optical", "imu"), t0_ns: int = 1_000_000_000,
             write_calibration: bool = False, optical_slip_s_per_m: float = 0.0) -> Truth:
    """Write run.toml and aligned/{robot,optical,imu}.parquet under ``root``; return the truth.

    ``optical_slip_s_per_m``: the optical sensors under-read by this times their transverse
    speed (the simulator's speckle decorrelation model, 1/0.75 m/s by default there).
    """
    spec = load_robot(robot)
    tool = load_tool("sensing-unit")
    true_kin = RobotKinematics(spec, calibration, tool)
    root.mkdir(parents=True, exist_ok=True)
    doc = {"path": "synthetic", "robot": robot, "tool": "sensing-unit", "repetition": 1,
           "feed_mm_s": 50.0, "simulated": True, "calibration": ""}
    if write_calibration and calibration is not None:
        (root / "calibration.toml").write_text(calibration_to_toml(calibration))
        doc["calibration"] = "calibration.toml"
    write_run_toml(root, doc)

    t_r = np.arange(0.0, duration_s, 0.002)
    q, qd, qdd = joint_motion(t_r)
    tcp = true_kin.poses(q, "tool")
    t_ns = t0_ns + np.round(t_r * 1e9).astype(np.int64)
    cols = {"t_ns": t_ns, "t_device_ns": t_ns}
    for i in range(6):
        cols[f"actual_q_{i}"] = q[:, i]
    for i in range(6):
        cols[f"actual_qd_{i}"] = qd[:, i]
    q_cmd, _, _ = joint_motion(t_r + SERVO_LAG_S)      # the command leads the motion
    for i in range(6):
        cols[f"target_q_{i}"] = q_cmd[:, i]
    rotvec = Rotation.from_matrix(tcp[:, :3, :3]).as_rotvec()
    for i in range(3):
        cols[f"actual_TCP_pose_{i}"] = tcp[:, i, 3]
    for i in range(3):
        cols[f"actual_TCP_pose_{i + 3}"] = rotvec[:, i]
    aligned = root / "aligned"
    if "robot" in streams:
        write_table(pl.DataFrame(cols), aligned / "robot.parquet")

    if "optical" in streams:
        t_o = np.arange(0.0007, duration_s, 1 / 490)
        qo, qdo, _ = joint_motion(t_o)
        vel = np.empty((t_o.shape[0], 2))
        for k, name in enumerate(("os1", "os2")):
            T = true_kin.poses(qo, name)
            for n in range(t_o.shape[0]):
                v = true_kin.velocity(qo[n], qdo[n], name)[:3]
                along = T[n, :3, 0] @ v
                across = np.sqrt(max(v @ v - along**2, 0.0))
                vel[n, k] = along * (1.0 - optical_slip_s_per_m * across)
        dist = np.cumsum(vel, axis=0) / 490
        to_ns = t0_ns + np.round(t_o * 1e9).astype(np.int64)
        write_table(pl.DataFrame({"t_ns": to_ns, "t_device_ns": to_ns, "distance_1": dist[:, 0],
                                  "distance_2": dist[:, 1], "velocity_1": vel[:, 0],
                                  "velocity_2": vel[:, 1]}), aligned / "optical.parquet")
    if "imu" in streams:
        t_i = np.arange(0.003, duration_s, 0.01)
        qi, qdi, qddi = joint_motion(t_i)
        f = np.array([true_kin.specific_force(qi[n], qdi[n], qddi[n], "imu") for n in range(t_i.shape[0])])
        ti_ns = t0_ns + np.round(t_i * 1e9).astype(np.int64)
        write_table(pl.DataFrame({"t_ns": ti_ns, "t_device_ns": ti_ns,
                                  "packet_counter": np.arange(t_i.shape[0], dtype=np.int64),
                                  "acc_x": f[:, 0], "acc_y": f[:, 1], "acc_z": f[:, 2]}),
                    aligned / "imu.parquet")
    return Truth(t_ns=t_ns, q=q, qd=qd, qdd=qdd, tcp=tcp[:, :3, 3])
