"""Small synthetic run and campaign folders for the report's tests and benchmark.

These are *fixtures*, not the simulator (``fusionctl simulate`` is): every file follows
docs/architecture.md, but the estimates are the known truth plus stated error terms, so
a test knows exactly what the report must show. Nothing here is used by a user-facing
command.

Error terms (per estimator, in base, metres):
    rpd  truth - 0.6 * overshoot + white noise 20 µm + slow sine 30 µm
    fk   truth + constant (1.2 mm, -0.4 mm, 0.1 mm) + white noise 10 µm
    ekf  truth + white noise 15 µm (with covariance and NIS diagnostics)
The tracker sees the SMR (tool offset) in its own frame with 10 µm noise and one beam
dropout; clocks of imu/optical/tracker carry offsets and drift (timing.json says what
the "estimate" found, truth.parquet's metadata what was true).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pinocchio as pin
import polars as pl
import tomli_w

from fusionctl import __version__
from fusionctl.core.ik import solve_ik_path
from fusionctl.core.kinematics import RobotKinematics
from fusionctl.io.atomic import write_text
from fusionctl.io.parquet import write_table
from fusionctl.rundir import TRUTH_DIR, RunDir, write_run_toml
from fusionctl.robots import load_robot, load_tool

ROBOT_HZ = 500.0
TRACKER_HZ = 490.0
IMU_HZ = 100.0
OPTICAL_HZ = 490.0
T0_REF_S = 1234.5  # controller clock at the first robot sample
ACCEL = 3.0        # m/s^2, the commanded acceleration at every stop-at-corner
Q_HOME = np.array([0.0, -1.7, 1.9, -1.77, -np.pi / 2, 0.0])

CLOCKS = {  # device -> reference: t_ref = t_dev + offset + drift*1e-6*(t_dev - epoch)
    "imu": {"offset_s": 0.8125, "drift_ppm": 25.0, "epoch_device_s": 433.0},
    "optical": {"offset_s": -0.3021, "drift_ppm": -12.0, "epoch_device_s": 1536.8},
    "tracker": {"offset_s": 12.4873, "drift_ppm": 4.0, "epoch_device_s": 1222.0},
}

_T_TRACKER_BASE = np.array([
    [0.0, -1.0, 0.0, 1.25],
    [1.0, 0.0, 0.0, -0.80],
    [0.0, 0.0, 1.0, -0.35],
    [0.0, 0.0, 0.0, 1.0],
])


def _waypoints(path: str, start: np.ndarray) -> np.ndarray:
    """Closed polylines in base (m) starting and ending at ``start``."""
    if path == "triangle":  # right isosceles triangle, 50 mm orthogonal sides (paper §2.2)
        rel = [(0, 0), (0.05, 0), (0, 0.05), (0, 0)]
    elif path == "circle":  # 100 mm diameter, polygon of 72 points
        a = np.linspace(0, 2 * np.pi, 73)
        rel = [(0.05 * (1 - np.cos(x)), 0.05 * np.sin(x)) for x in a]
    elif path == "iso":  # a closed meander with 36 waypoints (exercises the Fig. 9 detail)
        rel = [(0.0, 0.0)]
        for k in range(8):
            x = 0.01 * k
            rel += [(x, 0.012), (x + 0.005, 0.012), (x + 0.005, 0.0), (x + 0.01, 0.0)]
        rel += [(0.08, -0.01), (0.0, -0.01), (0.0, 0.0)]
    else:
        raise ValueError(f"synthetic paths: triangle, circle, iso; not {path!r}")
    rel = np.asarray(rel, dtype=float)
    return start + np.column_stack([rel, np.zeros(len(rel))])


def _profile(waypoints: np.ndarray, feed: float, t: np.ndarray, t_start: float,
             accel: float = ACCEL) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Commanded position, stop-at-every-corner trapezoidal profile; also segment index and
    time since the last corner (s)."""
    pos = np.repeat(waypoints[:1], len(t), axis=0)
    seg = np.full(len(t), -1, dtype=np.int64)
    since = np.full(len(t), np.inf)
    tc = t_start
    for i in range(len(waypoints) - 1):
        a, b = waypoints[i], waypoints[i + 1]
        L = float(np.linalg.norm(b - a))
        if L == 0:
            continue
        ta = feed / accel
        if accel * ta * ta > L:  # triangular profile
            ta = np.sqrt(L / accel)
            vmax = accel * ta
            tf = 2 * ta
        else:
            vmax = feed
            tf = 2 * ta + (L - accel * ta * ta) / feed
        m = (t >= tc) & (t < tc + tf)
        s_t = t[m] - tc
        s = np.where(s_t < ta, 0.5 * accel * s_t ** 2,
                     np.where(s_t < tf - ta, 0.5 * accel * ta ** 2 + vmax * (s_t - ta),
                              L - 0.5 * accel * (tf - s_t) ** 2))
        pos[m] = a + np.outer(s / L, b - a)
        seg[m] = i
        after = t >= tc + tf
        pos[after] = b
        since[after] = t[after] - (tc + tf)
        tc += tf
    return pos, seg, since


def _to_device(t_ref_s: np.ndarray, clock: dict) -> np.ndarray:
    off, drift, epoch = clock["offset_s"], clock["drift_ppm"] * 1e-6, clock["epoch_device_s"]
    return (t_ref_s - off + drift * epoch) / (1.0 + drift)


def _ns(t_s: np.ndarray) -> np.ndarray:
    return np.round(np.asarray(t_s) * 1e9).astype(np.int64)


def _stats(e: np.ndarray) -> dict:
    return {"rmse_m": float(np.sqrt(np.mean(e ** 2))), "maxae_m": float(np.max(np.abs(e))),
            "std_m": float(np.std(e, ddof=1)), "mean_m": float(np.mean(e))}


def axis_metrics(err: np.ndarray) -> dict:
    """Per-axis statistics of an (N, 3) error array as metrics.json writes them; "3d" uses |e|."""
    out = {ax: _stats(err[:, i]) for i, ax in enumerate("xyz")}
    norm = np.linalg.norm(err, axis=1)
    out["3d"] = {"rmse_m": float(np.sqrt(np.mean(norm ** 2))), "maxae_m": float(norm.max()),
                 "std_m": float(np.std(norm, ddof=1)), "mean_m": float(norm.mean())}
    return out


def write_synthetic_run(root: str | Path, *, path: str = "triangle", feed_mm_s: float = 150.0,
                        repetition: int = 1, seed: int = 0, estimators=("rpd", "fk", "ekf"),
                        tracker: bool = True, truth: bool = True, laps: int = 1,
                        metrics: bool = True, description: str = "",
                        labels: dict[str, str] | None = None) -> Path:
    """Write one synthetic run directory under ``root`` and return it."""
    root = Path(root)
    rng = np.random.default_rng(seed)
    robot_spec, tool = load_robot("ur5e"), load_tool("sensing-unit")
    kin = RobotKinematics(robot_spec, None, tool)
    T_home = kin.pose(Q_HOME, "tool")
    start = T_home[:3, 3]
    # a lab's own path name (not a built-in figure) is drawn as a triangle
    wp = _waypoints(path if path in ("triangle", "circle", "iso") else "triangle", start)
    if laps > 1:
        wp = np.vstack([wp] + [wp[1:]] * (laps - 1))
    feed = feed_mm_s * 1e-3
    length = float(np.sum(np.linalg.norm(np.diff(wp, axis=0), axis=1)))
    duration = 1.0 + length / feed + (len(wp) - 1) * (feed / ACCEL) + 1.0
    t_rel = np.arange(0.0, duration, 1.0 / ROBOT_HZ)
    t_ref = T0_REF_S + t_rel
    cmd, seg, since = _profile(wp, feed, t_rel, 1.0)
    # servo overshoot after each corner: damped 12 Hz oscillation along the previous direction
    seg_dir = np.zeros_like(cmd)
    prev = np.maximum.accumulate(np.where(seg >= 0, seg, 0))
    d = np.diff(wp, axis=0)
    d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    seg_dir[:] = d[np.clip(prev, 0, len(d) - 1)]
    amp = 80e-6 * feed_mm_s / 150.0
    ts = np.where(np.isfinite(since), since, 0.0)
    ring = np.where(np.isfinite(since), amp * np.exp(-ts / 0.05) * np.sin(2 * np.pi * 12 * ts), 0.0)
    overshoot = seg_dir * ring[:, None]
    tcp = cmd + overshoot

    # joint angles at 100 Hz by IK, splined to 500 Hz
    sub = slice(None, None, 5)
    q_sub = solve_ik_path(kin, tcp[sub], T_home[:3, :3], Q_HOME)
    from scipy.interpolate import CubicSpline

    spline = CubicSpline(t_rel[sub], q_sub, axis=0)
    q = spline(t_rel)
    qd, qdd = spline(t_rel, 1), spline(t_rel, 2)
    poses = kin.poses(q, "tool")
    tcp = poses[:, :3, 3]
    smr = kin.positions(q, "smr")

    run = root
    (run / "streams").mkdir(parents=True, exist_ok=True)
    (run / "aligned").mkdir(exist_ok=True)
    (run / "estimates").mkdir(exist_ok=True)
    (run / "evaluation").mkdir(exist_ok=True)
    doc = {"fusionctl_version": __version__, "path": path, "feed_mm_s": float(feed_mm_s),
           "repetition": repetition, "robot": "ur5e", "calibration": "", "tool": "sensing-unit",
           "seed": seed, "simulated": truth}
    if description:
        doc["description"] = description
    write_run_toml(run, doc)
    sha = {f"raw/{n}": hashlib.sha256(f"{path}-{feed_mm_s}-{repetition}-{seed}-{n}".encode()).hexdigest()
           for n in ("rtde.csv", "MT_00B4F00D-000.txt", "optical.csv", "tracker.csv")}

    def stream(name: str, df: pl.DataFrame, clock: dict | None, src: str) -> None:
        meta = {"schema": name, "source_sha256": {src: sha[src]}, "config_hash": "synthetic"}
        t_ref_ns = df["t_ns"].to_numpy()
        if clock is None:
            dev = df
        else:
            dev = df.with_columns(pl.Series("t_ns", _ns(_to_device(t_ref_ns * 1e-9, clock))))
        write_table(dev, run / "streams" / f"{name}.parquet", metadata=meta)
        aligned = df.with_columns(pl.Series("t_device_ns", dev["t_ns"].to_numpy()))
        write_table(aligned, run / "aligned" / f"{name}.parquet", metadata=meta)

    q_meas = q + rng.normal(0, 2.2e-5, q.shape)
    rpd = tcp - 0.6 * overshoot + rng.normal(0, 20e-6, tcp.shape) + \
        30e-6 * np.sin(2 * np.pi * 0.3 * t_rel)[:, None] * np.array([1.0, -0.5, 0.2])
    rotvec = np.array([pin.log3(R) for R in poses[::50, :3, :3]])
    rotvec = np.repeat(rotvec, 50, axis=0)[: len(t_rel)]
    robot = {"t_ns": _ns(t_ref)}
    for i in range(6):
        robot[f"actual_q_{i}"] = q_meas[:, i]
    for i in range(6):
        robot[f"actual_qd_{i}"] = qd[:, i]
    for i in range(3):
        robot[f"actual_TCP_pose_{i}"] = rpd[:, i]
    for i in range(3):
        robot[f"actual_TCP_pose_{i + 3}"] = rotvec[:, i]
    stream("robot", pl.DataFrame(robot), None, "raw/rtde.csv")

    imu_t = np.arange(t_ref[0] + 0.003, t_ref[-1], 1.0 / IMU_HZ)
    k = np.clip(np.searchsorted(t_ref, imu_t), 0, len(t_ref) - 1)
    acc = np.array([kin.specific_force(q[j], qd[j], qdd[j], "imu") for j in k]) + \
        rng.normal(0, 0.0116, (len(k), 3))
    gyr = rng.normal(0, 0.002, (len(k), 3))
    stream("imu", pl.DataFrame({"t_ns": _ns(imu_t), "packet_counter": np.arange(len(k), dtype=np.int64),
                                "acc_x": acc[:, 0], "acc_y": acc[:, 1], "acc_z": acc[:, 2],
                                "gyr_x": gyr[:, 0], "gyr_y": gyr[:, 1], "gyr_z": gyr[:, 2]}),
           CLOCKS["imu"], "raw/MT_00B4F00D-000.txt")

    os_t = np.arange(t_ref[0] + 0.001, t_ref[-1], 1.0 / OPTICAL_HZ)
    k = np.clip(np.searchsorted(t_ref, os_t), 0, len(t_ref) - 1)
    vel = np.array([[kin.velocity(q[j], qd[j], f, pin.ReferenceFrame.LOCAL)[0] for f in ("os1", "os2")]
                    for j in k]) * (1 + rng.normal(0, 0.001, (len(k), 2))) + rng.normal(0, 7e-3, (len(k), 2))
    dist = np.cumsum(vel, axis=0) / OPTICAL_HZ
    stream("optical", pl.DataFrame({"t_ns": _ns(os_t), "distance_1": np.round(dist[:, 0] * 1e6) * 1e-6,
                                    "distance_2": np.round(dist[:, 1] * 1e6) * 1e-6,
                                    "velocity_1": vel[:, 0], "velocity_2": vel[:, 1]}),
           CLOCKS["optical"], "raw/optical.csv")

    tr_t = np.arange(t_ref[0] + 0.0007, t_ref[-1], 1.0 / TRACKER_HZ)
    smr_i = np.column_stack([np.interp(tr_t, t_ref, smr[:, i]) for i in range(3)])
    tcp_at_tr = np.column_stack([np.interp(tr_t, t_ref, tcp[:, i]) for i in range(3)])
    smr_tr = (smr_i @ _T_TRACKER_BASE[:3, :3].T + _T_TRACKER_BASE[:3, 3]) + rng.normal(0, 10e-6, smr_i.shape)
    drop = (tr_t > t_ref[0] + 0.45 * duration) & (tr_t < t_ref[0] + 0.45 * duration + 0.2)
    if tracker:
        cols = {"t_ns": _ns(tr_t)}
        for i, ax in enumerate("xyz"):
            cols[ax] = pl.Series(ax, np.where(drop, np.nan, smr_tr[:, i])).fill_nan(None)
        stream("tracker", pl.DataFrame(cols), CLOCKS["tracker"], "raw/tracker.csv")

    timing = {"reference": "robot", "streams": {}}
    for name, clk in CLOCKS.items():
        if name == "tracker" and not tracker:
            continue
        timing["streams"][name] = {
            "offset_s": clk["offset_s"] + float(rng.normal(0, 40e-6)),
            "drift_ppm": clk["drift_ppm"] + float(rng.normal(0, 0.5)),
            "epoch_device_s": clk["epoch_device_s"], "method": "cross-correlation",
            "confidence": 0.93, "residual_s": 6.1e-5, "manual": False, "n_samples": 1000}
    write_text(run / "timing.json", json.dumps(timing, indent=2))

    truth_meta = {"clocks": CLOCKS, "T_tracker_base": _T_TRACKER_BASE.tolist(),
                  "true_calibration": {"delta_theta": [0.0] * 6}, "smr_tool_m": list(tool.smr_tool),
                  "waypoints_m": wp.tolist()}
    if truth:
        tdf = {"t_ns": _ns(t_ref)}
        for i in range(6):
            tdf[f"q_{i}"] = q[:, i]
        for i, ax in enumerate("xyz"):
            tdf[f"tcp_{ax}"] = tcp[:, i]
        for i, ax in enumerate("xyz"):
            tdf[f"smr_{ax}"] = smr[:, i]
        for i, ax in enumerate("xyz"):
            tdf[f"cmd_{ax}"] = cmd[:, i]
        tdf["segment"] = seg
        (run / TRUTH_DIR).mkdir(exist_ok=True)
        write_table(pl.DataFrame(tdf), RunDir(run).truth, metadata={"truth": truth_meta})
        write_text(RunDir(run).simulation_toml, tomli_w.dumps(
            {"simulation": {"generator": "fusionctl.report.synthetic", "laps": laps}}))

    est_xyz = {
        "rpd": rpd,
        "fk": tcp + np.array([1.2e-3, -0.4e-3, 0.1e-3]) + rng.normal(0, 10e-6, tcp.shape),
        "ekf": tcp + rng.normal(0, 15e-6, tcp.shape),
        "complementary": tcp + rng.normal(0, 25e-6, tcp.shape) + np.array([0.2e-3, 0, 0]),
    }
    labels = labels or {}
    reg_err = 3e-6
    metrics_doc = {"reference": "tracker" if tracker else "truth",
                   "registration": {"mode": "leave-one-out", "fitted_on": [], "rms_m": 12.3e-6},
                   "estimators": {},
                   "association": {"n_tracker": int(len(tr_t)), "n_used": int((~drop).sum()),
                                   "n_dropouts": 1, "overlap_s": float(tr_t[-1] - tr_t[0])}}
    for name in estimators:
        # another estimator (a plugin, a relabelled built-in): the truth plus its own noise
        xyz = est_xyz[name] if name in est_xyz else tcp + rng.normal(0, 20e-6, tcp.shape)
        cols = {"t_ns": _ns(t_ref), "x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2]}
        if name == "ekf" or name.startswith("ekf-"):     # an EKF variant carries the EKF's columns
            var = (20e-6) ** 2
            for c in ("xx", "yy", "zz"):
                cols[f"cov_{c}"] = np.full(len(t_ref), var)
            for c in ("xy", "xz", "yz"):
                cols[f"cov_{c}"] = np.zeros(len(t_ref))
            for i in range(6):
                cols[f"q_{i}"] = q[:, i] + rng.normal(0, 1e-5, len(t_ref))
            n = len(t_ref)
            cols["nis_encoder"] = rng.chisquare(6, n)
            cols["nis_optical"] = rng.chisquare(2, n) * 1.3  # a slightly over-confident sensor
            imu_rows = np.arange(n) % 5 == 0
            cols["nis_imu"] = np.where(imu_rows, rng.chisquare(3, n), np.nan)
        df = pl.DataFrame(cols)
        if "nis_imu" in df.columns:
            df = df.with_columns(pl.col("nis_imu").fill_nan(None))
        meta = {"estimator": {"name": name, "label": labels.get(name, name.upper()), "version": "0.1.0",
                              "package": "fusionctl_estimators",
                              "config": {"rts": False, "sigma_jerk": 5.0} if name == "ekf" else {},
                              "config_hash": hashlib.sha256(name.encode()).hexdigest()}}
        write_table(df, run / "estimates" / f"{name}.parquet", metadata=meta)
        ok = ~drop
        e_tr = np.column_stack([np.interp(tr_t, t_ref, xyz[:, i]) for i in range(3)])[ok] - tcp_at_tr[ok]
        e_tr = e_tr + rng.normal(0, 10e-6, e_tr.shape)
        entry = {"label": labels.get(name, name.upper()),
                 "axes": axis_metrics(e_tr),
                 "iso9283": {"AT_m": float(np.max(np.linalg.norm(xyz - cmd, axis=1))) * 0.5,
                             "CO_m": float(np.max(np.abs(overshoot))) * (0.4 if name == "rpd" else 1.0),
                             "CR_m": 35e-6}}
        if truth:
            entry["truth"] = axis_metrics(xyz - tcp)
        metrics_doc["estimators"][name] = entry
    reg = {"maps": "T_tracker_base",
           "T_tracker_base": (_T_TRACKER_BASE + np.pad(np.full((3, 4), reg_err * 0.1), ((0, 1), (0, 0))))
           .tolist(),
           "smr_tool_m": [s + reg_err for s in tool.smr_tool], "mode": "leave-one-out",
           "fitted_on": [f"{path}-{feed_mm_s:g}-rep{r}" for r in range(1, 4) if r != repetition],
           "source": "rpd", "rms_m": 12.3e-6, "max_m": 41.0e-6, "n_points": 4000, "covariance": None,
           "fixed": [], "optimistic": False}
    write_text(run / "evaluation" / "registration.json", json.dumps(reg, indent=2))
    if metrics:
        write_text(run / "evaluation" / "metrics.json", json.dumps(metrics_doc, indent=2))
    return run


def write_synthetic_campaign(root: str | Path, *, groups=(("triangle", 50.0), ("triangle", 150.0),
                                                          ("circle", 150.0), ("iso", 150.0)),
                             reps: int = 2, failed: dict[str, str] | None = None, laps: int = 1,
                             seed: int = 0, estimators=("rpd", "fk", "ekf")) -> list[Path]:
    """A campaign folder: run dirs, campaign.json and (when ``failed``) campaign-summary.json."""
    root = Path(root)
    runs = []
    for gi, (path, feed) in enumerate(groups):
        for r in range(1, reps + 1):
            name = f"{path}-{feed:g}-rep{r}"
            runs.append(write_synthetic_run(root / name, path=path, feed_mm_s=feed, repetition=r,
                                            seed=seed + 100 * gi + r, laps=laps, estimators=estimators))
    failed = failed or {}
    for name in failed:
        (root / name).mkdir(parents=True, exist_ok=True)
        write_run_toml(root / name, {"path": "triangle", "feed_mm_s": 150.0, "repetition": 9,
                                     "robot": "ur5e", "simulated": True})
    names = [p.name for p in runs] + list(failed)
    write_text(root / "campaign.json", json.dumps({"runs": [{"name": n, "dir": n} for n in names]}, indent=2))
    if failed:
        summary = {"runs": {n: {"status": "ok"} for n in (p.name for p in runs)}}
        summary["runs"].update({n: {"status": "failed", "error": e} for n, e in failed.items()})
        write_text(root / "campaign-summary.json", json.dumps(summary, indent=2))
    return runs
