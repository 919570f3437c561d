"""Hand-made ingested runs for the evaluation tests (independent of simulate/ingest/run).

A "true" robot (the nominal UR5e plus DH deltas) follows a path; every file is written
from it exactly as docs/architecture.md describes the ingested run:

    run.toml, aligned/robot.parquet (actual_q + noise, actual_TCP_pose = FK of the
    nominal model, i.e. a controller whose kinematics differ from the truth, target_q,
    target_qd, target_TCP_pose), aligned/tracker.parquet (true SMR in the tracker frame +
    noise, null on dropouts, 490 Hz), truth.parquet (true q, TCP, commanded path),
    estimates/rpd.parquet and estimates/near.parquet (truth + small noise).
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
from fusionctl.robots import load_robot, load_tool
from fusionctl.rundir import RunDir, write_run_toml

Q_HOME = np.array([0.0, -1.75, 1.9, -1.72, -1.5708, 0.0])
TRUE_CAL = Calibration(robot="ur5e", delta_theta=(0.0, 4e-4, -3e-4, 2e-4, 3e-4, 0.0),
                       delta_a=(1e-4, 3e-4, -2e-4, 0.0, 0.0, 0.0),
                       delta_d=(0.0, 2e-4, 0.0, 0.0, -1e-4, 0.0),
                       delta_alpha=(2e-4, 0.0, 3e-4, -2e-4, 1e-4, 0.0))


CENTRE = np.array([-0.40, -0.12, 0.28])    # in front of the home pose, tool down


def tracker_pose() -> np.ndarray:
    """A tracker 3.5 m away, turned and slightly tilted: T_tracker_base."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("zyx", [2.4, 0.03, -0.02]).as_matrix()
    T[:3, 3] = [3.1, -1.8, -0.35]
    return T


def ik(kin: RobotKinematics, targets: np.ndarray, R_target: np.ndarray, q0: np.ndarray) -> np.ndarray:
    """Joint angles (N, 6) reaching TCP positions ``targets`` with orientation R_target (Newton)."""
    out = np.empty((len(targets), 6))
    q = q0.copy()
    for k, p in enumerate(targets):
        for _ in range(50):
            T = kin.pose(q, "tool")
            e = np.r_[p - T[:3, 3], Rotation.from_matrix(R_target @ T[:3, :3].T).as_rotvec()]
            if np.linalg.norm(e) < 1e-12:
                break
            J = kin.jacobian(q, "tool")
            step = J.T @ np.linalg.solve(J @ J.T + 1e-9 * np.eye(6), e)   # damped least squares
            q = q + step * min(1.0, 0.2 / max(np.abs(step).max(), 1e-300))
        else:
            raise RuntimeError(f"IK did not converge at target {k}: {p}")
        out[k] = q
    return out


def polyline_motion(waypoints: np.ndarray, feed_m_s: float, dt: float, dwell_s: float = 0.5,
                    accel_s: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Times (uniform, step dt) and positions of a stop-at-every-waypoint motion.

    Each leg runs at ``feed_m_s`` with cosine speed ramps of ``accel_s`` at both ends;
    the motion dwells ``dwell_s`` before the first and after the last waypoint.
    """
    knots_t, knots_s = [0.0, dwell_s], [0.0, 0.0]
    legs = np.linalg.norm(np.diff(waypoints, axis=0), axis=1)
    fine = []
    t0, s0 = dwell_s, 0.0
    for L in legs:
        T = L / feed_m_s + accel_s
        tt = np.linspace(0.0, T, 2001)
        ramp = np.minimum(np.clip(tt / accel_s, 0, 1), np.clip((T - tt) / accel_s, 0, 1))
        v = 0.5 - 0.5 * np.cos(np.pi * ramp)
        s = np.r_[0.0, np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(tt))]
        fine.append((t0 + tt, s0 + s * (L / s[-1])))
        t0, s0 = t0 + T, s0 + L
    t_k = np.concatenate([np.array(knots_t)] + [a for a, _ in fine] + [np.array([t0 + dwell_s])])
    s_k = np.concatenate([np.array(knots_s)] + [b for _, b in fine] + [np.array([s0])])
    keep = np.r_[True, np.diff(t_k) > 0]
    t = np.arange(0.0, t0 + dwell_s, dt)
    s = np.interp(t, t_k[keep], s_k[keep])
    cum = np.r_[0.0, np.cumsum(legs)]
    x = np.column_stack([np.interp(s, cum, waypoints[:, k]) for k in range(3)])
    return t, x


@dataclass
class Made:
    root: Path
    T_tracker_base: np.ndarray
    smr_tool: np.ndarray
    true_tcp: np.ndarray


def triangle_waypoints(centre: np.ndarray) -> np.ndarray:
    p1 = centre
    return np.array([centre + [-0.03, -0.03, 0], p1, p1 + [0.05, 0, 0], p1 + [0, 0.05, 0], p1])


def make_run(root: Path, *, path: str = "triangle", feed_mm_s: float = 50.0, repetition: int = 1,
             seed: int = 0, tracker_noise_m: float = 28e-6 / 3, encoder_noise_rad: float = 0.0,
             dropout_fraction: float = 0.0, smr_tool: np.ndarray | None = None,
             dwell_poses: int = 16, tracker_offset_s: float = 0.0,
             estimates: bool = True, truth: bool = True, waypoints: np.ndarray | None = None) -> Made:
    """Write one ingested run; ``path='calibration'`` visits ``dwell_poses`` joint poses and dwells.

    Other paths follow ``waypoints`` (default: the triangle with its run-in) with the tool down.
    """
    rng = np.random.default_rng(seed)
    spec, tool = load_robot("ur5e"), load_tool("sensing-unit")
    kin_true = RobotKinematics(spec, TRUE_CAL, tool)
    kin_nom = RobotKinematics(spec, None, tool)
    smr = np.asarray(tool.smr_tool if smr_tool is None else smr_tool, float)
    dt = 0.002
    if path == "calibration":
        poses = Q_HOME + rng.uniform(-0.5, 0.5, (dwell_poses, 6)) * np.array([1, 0.6, 0.6, 1, 1, 1.5])
        poses = np.vstack([Q_HOME, poses])
        segs_t, segs_q = [], []
        t0 = 0.0
        for a, b in zip(poses[:-1], poses[1:]):
            move = np.arange(0.0, 1.0, dt)
            w = 0.5 - 0.5 * np.cos(np.pi * move / 1.0)
            dwell = np.arange(0.0, 1.6, dt)
            segs_t += [t0 + move, t0 + 1.0 + dwell]
            segs_q += [a + np.outer(w, b - a), np.repeat(b[None], len(dwell), 0)]
            t0 += 2.6
        t = np.concatenate(segs_t)
        q_cmd = np.concatenate(segs_q)
        cmd = kin_nom.positions(q_cmd, "tool")
    else:
        R_down = kin_nom.pose(Q_HOME, "tool")[:3, :3]          # tool down, as at home
        centre = CENTRE
        wp = triangle_waypoints(centre) if waypoints is None else np.asarray(waypoints, float)
        t, cmd = polyline_motion(wp, feed_mm_s / 1000, dt)
        # the controller's commanded TCP; the joints follow it in the controller's model (nominal)
        q_cmd = ik(kin_nom, cmd, R_down, ik(kin_nom, cmd[:1], R_down, Q_HOME)[0])
    q_true = q_cmd  # an ideal servo: the true link angles are the commanded ones
    T_true = kin_true.poses(q_true, "tool")
    tcp = T_true[:, :3, 3]
    Ttb = tracker_pose()
    t_ns = 1_000_000_000 + np.round(t * 1e9).astype(np.int64)
    q_meas = q_true + rng.normal(0, encoder_noise_rad, q_true.shape) if encoder_noise_rad else q_true
    T_rpd = kin_nom.poses(q_meas, "tool")
    rv = Rotation.from_matrix(T_rpd[:, :3, :3]).as_rotvec()
    qd = np.gradient(q_cmd, t, axis=0)
    qd[np.abs(qd) < 1e-9] = 0.0
    cols = {"t_ns": t_ns}
    for i in range(6):
        cols[f"actual_q_{i}"] = q_meas[:, i]
    for i in range(6):
        cols[f"target_q_{i}"] = q_cmd[:, i]
    for i in range(6):
        cols[f"target_qd_{i}"] = qd[:, i]
    for i in range(3):
        cols[f"actual_TCP_pose_{i}"] = T_rpd[:, i, 3]
    for i in range(3):
        cols[f"actual_TCP_pose_{i + 3}"] = rv[:, i]
    for i in range(3):
        cols[f"target_TCP_pose_{i}"] = cmd[:, i]
    root.mkdir(parents=True, exist_ok=True)
    write_run_toml(root, {"path": path, "feed_mm_s": float(feed_mm_s), "repetition": repetition, "robot": "ur5e",
                          "tool": "sensing-unit", "simulated": True, "seed": seed, "calibration": ""})
    write_table(pl.DataFrame(cols), root / "aligned" / "robot.parquet")

    # tracker at 490 Hz on the same clock: true SMR, noise, dropouts
    t_tr = np.arange(t[0] + 0.0013, t[-1], 1 / 490)
    q_tr = np.column_stack([np.interp(t_tr - tracker_offset_s, t, q_true[:, i]) for i in range(6)])
    T_tr = kin_true.poses(q_tr, "tool")
    smr_base = T_tr[:, :3, 3] + T_tr[:, :3, :3] @ smr
    y = smr_base @ Ttb[:3, :3].T + Ttb[:3, 3] + rng.normal(0, tracker_noise_m, smr_base.shape)
    drop = rng.random(len(t_tr)) < dropout_fraction
    y[drop] = np.nan
    tdf = pl.DataFrame({"t_ns": 1_000_000_000 + np.round(t_tr * 1e9).astype(np.int64),
                        "x": y[:, 0], "y": y[:, 1], "z": y[:, 2]}).with_columns(
        pl.col(c).fill_nan(None) for c in ("x", "y", "z"))
    write_table(tdf, root / "aligned" / "tracker.parquet")

    if truth:
        tr = {"t_ns": t_ns}
        for i in range(6):
            tr[f"q_{i}"] = q_true[:, i]
        tr.update({"tcp_x": tcp[:, 0], "tcp_y": tcp[:, 1], "tcp_z": tcp[:, 2],
                   "cmd_x": cmd[:, 0], "cmd_y": cmd[:, 1], "cmd_z": cmd[:, 2]})
        meta = {"truth": {"T_tracker_base": Ttb.tolist(), "smr_tool_m": smr.tolist(),
                          "true_calibration": {k: list(getattr(TRUE_CAL, k)) for k in
                                               ("delta_theta", "delta_a", "delta_d", "delta_alpha")}}}
        (root / "truth").mkdir(exist_ok=True)
        write_table(pl.DataFrame(tr), RunDir(root).truth, metadata=meta)
    if estimates:
        est = root / "estimates"
        write_table(pl.DataFrame({"t_ns": t_ns, "x": T_rpd[:, 0, 3], "y": T_rpd[:, 1, 3], "z": T_rpd[:, 2, 3]}),
                    est / "rpd.parquet", metadata={"estimator": {"name": "rpd", "label": "rpd"}})
        near = tcp + rng.normal(0, 5e-6, tcp.shape)
        write_table(pl.DataFrame({"t_ns": t_ns, "x": near[:, 0], "y": near[:, 1], "z": near[:, 2]}),
                    est / "near.parquet", metadata={"estimator": {"name": "near", "label": "near"}})
    return Made(root=root, T_tracker_base=Ttb, smr_tool=smr, true_tcp=tcp)
