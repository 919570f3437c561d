"""Reading a run directory into the report's model (``RunData``): what the run holds,
what is missing (said plainly on the page) and what could not be read (a warning).

    load_run(run_dir) -> RunData

Only a missing or malformed ``evaluation/metrics.json`` is an error (``ReportError``).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
from scipy.spatial.transform import Rotation

from fusionctl.core import paths
from fusionctl.core.kinematics import RobotKinematics
from fusionctl.core.metrics import interpolate_rotations
from fusionctl.core.registration import tracker_to_tcp
from fusionctl.errors import FusionError
from fusionctl.io.parquet import read_metadata, read_table
from fusionctl.report import analysis
from fusionctl.report.inputs import check_metric_table, read_json_object
from fusionctl.report.model import (
    ErrorSeries,
    EstimatorInfo,
    RunData,
    StreamPanel,
    Trace,
    estimator_order,
)
from fusionctl.robots import load_calibration, load_robot, load_tool
from fusionctl.rundir import RunDir, read_run_toml

CHAIN_FRAMES = ("universe", "link1", "link2", "link3", "link4", "link5", "link6", "flange", "tool")
CHAIN_HZ = 25.0          # kinematic chain in the recording, frames per second
# Components per update when the estimator does not declare them (metadata nis_dof or
# info.nis_dof): six encoder angles, three IMU axes. The optical update's size depends on
# the estimator's model (per sensor: its axis, possibly a z pseudo-measurement), so it has
# no default and gets no consistency band unless declared.
NIS_DOF = {"encoder": 6, "imu": 3}


def _xyz(df, prefix: str = "") -> np.ndarray:
    cols = [f"{prefix}{a}" for a in "xyz"]
    return np.column_stack([df[c].cast(float).fill_null(np.nan).to_numpy() for c in cols])


def _kinematics(info, root: Path):
    """RobotKinematics of the run's robot model (+ calibration, tool); errors propagate."""
    robot = load_robot(info.model_ref(info.robot))
    cal = load_calibration(info.calibration, robot=robot.name) if info.calibration else None
    tool = load_tool(info.model_ref(info.tool))
    return RobotKinematics(robot, cal, tool)


def load_run(run_dir: str | Path) -> RunData:
    """Read what a run directory holds into ``RunData``; what is absent goes to ``missing``."""
    rd = RunDir(run_dir)
    root = rd.root
    info = read_run_toml(root)
    metrics_file = rd.evaluation / "metrics.json"
    metrics = read_json_object(metrics_file, required=True,
                         hint=f"run `fusionctl evaluate {root}` first")
    check_metric_table(metrics, metrics_file)
    data = RunData(root=root, name=info.name, run_toml=info.raw, metrics=metrics, t0_ns=0)
    data.registration = read_json_object(rd.evaluation / "registration.json")
    data.timing = read_json_object(rd.timing)
    if data.registration is None:
        data.missing.append("No evaluation/registration.json: the tracker cannot be drawn in the base frame.")
    if data.timing is None:
        data.missing.append("No timing.json: clock offsets unknown (run `fusionctl ingest`).")

    def optional(f: Path, reader=read_table):
        """An input the report can do without: unreadable means a warning, not a failure."""
        if not f.is_file():
            return None
        try:
            return reader(f)
        except FusionError as exc:
            data.warnings.append(f"Left out: {exc}")
            return None

    aligned = {}
    for name in ("robot", "imu", "optical", "tracker"):
        table = optional(rd.aligned_stream(name))
        if table is not None:
            aligned[name] = table
    for name in ("robot", "imu", "optical", "tracker"):
        meta = optional(rd.stream(name), read_metadata)
        if meta is not None:
            for src, sha in (meta.get("source_sha256") or {}).items():
                data.sources.append((name, src, sha))
            data.stage_versions[f"streams/{name}.parquet"] = str(meta.get("version", ""))

    est_tables = {}
    if rd.estimates.is_dir():
        for f in sorted(rd.estimates.glob("*.parquet")):
            table = optional(f)
            if table is None:
                continue
            lacking = [c for c in ("t_ns", "x", "y", "z") if c not in table[0].columns]
            if lacking:
                data.warnings.append(f"Left out {f}: no column {', '.join(lacking)}.")
                continue
            est_tables[f.stem] = (*table, f)
    for name in metrics["estimators"]:
        if name not in est_tables:
            data.warnings.append(f"metrics.json scores '{name}' but estimates/{name}.parquet is missing.")

    # time origin: the robot stream's first sample, else the earliest estimate
    if "robot" in aligned:
        data.t0_ns = int(aligned["robot"][0]["t_ns"].min())
    elif est_tables:
        data.t0_ns = int(min(df["t_ns"].min() for df, _, _ in est_tables.values()))

    def secs(t_ns) -> np.ndarray:
        return (np.asarray(t_ns, dtype=np.int64) - data.t0_ns) * 1e-9

    for name in estimator_order(est_tables):
        df, meta, f = est_tables[name]
        em = meta.get("estimator") if isinstance(meta.get("estimator"), dict) else {}
        label = str(em.get("label") or metrics["estimators"].get(name, {}).get("label") or name)
        t = secs(df["t_ns"].to_numpy())
        nis_cols = [c for c in df.columns if c.startswith("nis_")]
        has_cov = all(f"cov_{c}" in df.columns for c in ("xx", "yy", "zz"))
        span = float(t[-1] - t[0]) if len(t) > 1 else 0.0
        data.estimators[name] = EstimatorInfo(
            name=name, label=label, file=f, meta=em, n_rows=df.height, span_s=span,
            rate_hz=(df.height - 1) / span if span > 0 else None, has_cov=has_cov, nis_columns=nis_cols)
        data.traces[name] = Trace(name, label, "estimate", t, _xyz(df))
        data.stage_versions[f"estimates/{name}.parquet"] = str(meta.get("version", ""))
        if nis_cols:
            dof_meta = next((d for d in (em.get("nis_dof"), (em.get("info") or {}).get("nis_dof"))
                             if isinstance(d, dict)), {})
            series = {}
            for c in nis_cols:
                v = df[c].cast(float).fill_null(np.nan).to_numpy()
                ok = np.isfinite(v)
                if ok.any():
                    series[c.removeprefix("nis_")] = (t[ok], v[ok])
            data.nis[name] = series
            data.estimators[name].meta = {**em, "nis_dof_used": {
                s: int(dof_meta.get(s, NIS_DOF.get(s, 0))) for s in series}}
    if not est_tables:
        data.missing.append("No estimates/*.parquet: run `fusionctl run RUN -e rpd -e ekf` first.")
    elif "rpd" not in est_tables:
        data.missing.append("No RPD estimate: improvements over the controller cannot be computed.")
    if est_tables and not data.nis:
        data.missing.append("No estimator wrote NIS diagnostics (nis_* columns), so there is no filter "
                            "consistency figure.")

    # truth (simulated runs)
    truth_table = optional(rd.truth)
    if truth_table is not None:
        tdf, tmeta = truth_table
        data.truth_meta = tmeta.get("truth") if isinstance(tmeta.get("truth"), dict) else {}
        tt = secs(tdf["t_ns"].to_numpy())
        if all(f"tcp_{a}" in tdf.columns for a in "xyz"):
            data.traces["truth"] = Trace("truth", "truth", "truth", tt, _xyz(tdf, "tcp_"))
        if all(f"cmd_{a}" in tdf.columns for a in "xyz"):
            data.traces["command"] = Trace("command", "commanded", "command", tt, _xyz(tdf, "cmd_"))
        if "segment" in tdf.columns:
            still = tdf["segment"].to_numpy() < 0
            edges = np.flatnonzero(np.diff(np.concatenate([[0], still.astype(int), [0]])))
            data.standstill = [(float(tt[a]), float(tt[min(b, len(tt)) - 1])) for a, b in edges.reshape(-1, 2)]
        data.waypoints = waypoint_array(data.truth_meta.get("waypoints_m"))
    elif not rd.truth.is_file():
        data.missing.append("No truth.parquet (a real run): errors are against the tracker only.")

    # kinematics for the tracker's SMR->TCP map and the recording's chain
    kin = None
    try:
        kin = _kinematics(info, root)
    except FusionError as exc:
        data.warnings.append(f"Robot model not loaded ({exc}); the recording has no kinematic chain.")
    robot_df = aligned.get("robot", (None, None))[0]
    if robot_df is not None and kin is not None and all(f"actual_q_{i}" in robot_df.columns for i in range(6)):
        q = np.column_stack([robot_df[f"actual_q_{i}"].to_numpy() for i in range(6)])
        tq = secs(robot_df["t_ns"].to_numpy())
        sl = analysis.decimate(len(tq), max(2, int((tq[-1] - tq[0]) * CHAIN_HZ)) if len(tq) > 1 else 1)
        frames = np.stack([kin.positions(q[sl], f) for f in CHAIN_FRAMES], axis=1)
        data.chain = (tq[sl], frames)
        data.chain_frames = CHAIN_FRAMES

    _load_tracker(data, aligned, kin, secs)
    if not data.standstill:
        ref = data.traces.get("tracker") or data.traces.get("rpd")
        if ref is not None:
            data.standstill = analysis.standstill_intervals(ref.t, ref.xyz)
    if data.waypoints is not None:
        data.waypoints_source = "truth.parquet (the commanded waypoints)"
    else:
        data.waypoints = _placed_waypoints(data)
        if data.waypoints is not None:
            data.waypoints_source = (f"the built-in '{info.path}' figure, placed where the path "
                                     "comes to rest at its end (W1)")
    _compute_errors(data, est_tables)
    _load_streams(data, aligned, rd, secs)
    return data


def waypoint_array(wp: Any) -> np.ndarray | None:
    """The path's numbered waypoints W1..Wn in order as (n, 3) m, closed (W1 repeated at the
    end) when the path returns to its start; row k-1 is Wk. Accepts the simulator's
    {"P0": .., "W1": [x, y, z], ..} (P0, the run-in start, is left out) or a plain list."""
    if isinstance(wp, dict):
        numbered = []
        for key, v in wp.items():
            digits = "".join(ch for ch in str(key) if ch.isdigit())
            if str(key).upper().startswith("W") and digits:
                numbered.append((int(digits), v))
        rows = [v for _, v in sorted(numbered)]
    elif isinstance(wp, list):
        rows = wp
    else:
        return None
    try:
        arr = np.asarray(rows, dtype=float)
    except (TypeError, ValueError):
        return None
    if arr.ndim != 2 or arr.shape[1] not in (2, 3) or len(arr) < 2 or not np.all(np.isfinite(arr)):
        return None
    if arr.shape[1] == 2:
        arr = np.column_stack([arr, np.zeros(len(arr))])
    if isinstance(wp, dict) and len(arr) >= 3 and np.linalg.norm(arr[-1] - arr[0]) > 1e-9:
        arr = np.vstack([arr, arr[:1]])  # the simulator's planar paths are closed figures
    return arr


def _placed_waypoints(data: RunData) -> np.ndarray | None:
    """The built-in figure of the run's path (fusionctl.core.paths) placed in base for a run
    without truth: the figure is closed and ends at W1, so W1 is put where the reference
    (tracker, else RPD) rests after the motion. None for paths without a built-in figure."""
    try:
        geom = paths.path_geometry(str(data.run_toml.get("path", "")))
    except ValueError:  # calibration runs and the lab's own paths have no built-in figure
        return None
    ref = data.traces.get("tracker") or data.traces.get("rpd")
    if ref is None or not data.standstill:
        return None
    a, b = data.standstill[-1]
    m = (ref.t >= a) & (ref.t <= b) & np.all(np.isfinite(ref.xyz), axis=1)
    if not m.any():
        return None
    end = np.nanmean(ref.xyz[m], axis=0)
    local = np.array([geom.waypoints[k] for k in sorted(geom.waypoints)], dtype=float)
    xy = local - local[0] + end[:2]
    wp = np.column_stack([xy, np.full(len(xy), end[2])])
    return np.vstack([wp, wp[:1]])


def _load_tracker(data: RunData, aligned: dict, kin, secs: Callable) -> None:
    """The tracker's TCP in base: evaluation/reference.parquet, the exact reference the
    metrics were computed against (same registration, calibration and tool orientation).
    Only an evaluation without that file (older versions) is re-mapped here
    (core.registration.tracker_to_tcp with the tool orientation of registration.json's
    ``source`` and run.toml's model), with a warning that it may differ from metrics.json."""
    ref_file = RunDir(data.root).evaluation / "reference.parquet"
    if ref_file.is_file():
        try:
            rdf, _ = read_table(ref_file)
            t_ns = rdf["t_ns"].cast(pl.Int64).to_numpy()
            xyz = _xyz(rdf)
        except (FusionError, pl.exceptions.PolarsError) as exc:
            data.warnings.append(f"Left out: {ref_file}: {exc}")
        else:
            data.traces = {"tracker": Trace("tracker", "tracker", "tracker", secs(t_ns), xyz), **data.traces}
            return
    if "tracker" not in aligned:
        data.missing.append("No aligned tracker stream: figures show the estimates without a reference.")
        return
    reg = data.registration
    if not reg or "T_tracker_base" not in reg or "smr_tool_m" not in reg:
        return
    tdf = aligned["tracker"][0]
    t_ns = tdf["t_ns"].to_numpy().astype(np.int64)
    y = _xyz(tdf)
    T = np.asarray(reg["T_tracker_base"], dtype=float)
    smr = np.asarray(reg["smr_tool_m"], dtype=float)
    R = _tool_rotations(data, aligned, kin, str(reg.get("source") or "rpd"), t_ns)
    xyz = np.full_like(y, np.nan)
    if R is None:
        data.warnings.append("The tool orientation is unknown (no joint angles, no RPD pose): "
                             "the tracker path is the reflector's, not the TCP's.")
        ok = np.all(np.isfinite(y), axis=1)
        xyz[ok] = analysis.tracker_to_base(y[ok], T)
        label = "tracker (SMR)"
    else:
        ok = np.all(np.isfinite(y), axis=1) & np.all(np.isfinite(R.reshape(len(R), 9)), axis=1)
        xyz[ok] = tracker_to_tcp(T, smr, y[ok], R[ok])
        label = "tracker"
        data.warnings.append("No evaluation/reference.parquet: the tracker path was re-mapped with run.toml's "
                             "model and may differ from what metrics.json scored; run `fusionctl evaluate` again.")
    data.traces = {"tracker": Trace("tracker", label, "tracker", secs(t_ns), xyz), **data.traces}


def _tool_rotations(data: RunData, aligned: dict, kin, source: str, t_query_ns: np.ndarray) -> np.ndarray | None:
    """R_base_tool (M, 3, 3) at ``t_query_ns`` from the registration's source: the controller's
    TCP rotation vector (rpd) or FK of the encoder angles (fk, and truth where the true link
    angles are in truth.parquet); NaN outside the robot stream. None when unavailable."""
    robot = aligned.get("robot", (None, None))[0]
    if robot is None:
        return None
    t_ns = robot["t_ns"].to_numpy().astype(np.int64)
    has_rv = all(f"actual_TCP_pose_{i}" in robot.columns for i in (3, 4, 5))
    has_q = kin is not None and all(f"actual_q_{i}" in robot.columns for i in range(6))
    if source == "rpd" and has_rv or (not has_q and has_rv):
        rv = np.column_stack([robot[f"actual_TCP_pose_{i}"].cast(float).fill_null(np.nan).to_numpy()
                              for i in (3, 4, 5)])
        ok = np.all(np.isfinite(rv), axis=1)
        R = np.full((len(rv), 3, 3), np.nan)
        R[ok] = Rotation.from_rotvec(rv[ok]).as_matrix()
    elif has_q:
        # every 5th sample (100 Hz): the tool orientation changes slowly, slerp in between
        sl = slice(None, None, 5)
        q = np.column_stack([robot[f"actual_q_{i}"].to_numpy() for i in range(6)])[sl]
        t_ns = t_ns[sl]
        R = kin.poses(q, "tool")[:, :3, :3]
    else:
        return None
    out, _valid = interpolate_rotations(t_ns, R, np.asarray(t_query_ns, dtype=np.int64))
    return out


def _compute_errors(data: RunData, est_tables: dict) -> None:
    refs = [r for r in ("tracker", "truth") if r in data.traces]
    for ref in refs:
        rt = data.traces[ref]
        out = {}
        for name, trace in ((n, data.traces[n]) for n in estimator_order(data.estimators)):
            t, e = analysis.errors_against(rt.t, rt.xyz, trace.t, trace.xyz)
            if len(t) == 0:
                continue
            sigma = None
            df = est_tables[name][0]
            if data.estimators[name].has_cov:
                var = np.column_stack([df[f"cov_{c}"].cast(float).fill_null(np.nan).to_numpy()
                                       for c in ("xx", "yy", "zz")])
                sigma = np.sqrt(np.clip(analysis.interp_xyz(trace.t, var, t), 0, None))
            out[name] = ErrorSeries(t, e, sigma)
        data.errors[ref] = out


def _load_streams(data: RunData, aligned: dict, rd: RunDir, secs: Callable) -> None:
    tables = dict(aligned)
    clock = "reference"
    if not tables:
        for name in ("robot", "imu", "optical", "tracker"):
            if rd.stream(name).is_file():
                tables[name] = read_table(rd.stream(name))
        clock = "device"
        if tables:
            data.missing.append("No aligned/ streams: the sensor streams are shown on their own clocks.")
    for name, (df, _meta) in tables.items():
        if clock == "reference":
            t = secs(df["t_ns"].to_numpy())
        else:
            t = (df["t_ns"].to_numpy() - int(df["t_ns"].min())) * 1e-9
        if name == "robot":
            cols = {f"q{i + 1}": np.degrees(df[f"actual_q_{i}"].to_numpy() - df[f"actual_q_{i}"][0])
                    for i in range(6) if f"actual_q_{i}" in df.columns}
            panel = StreamPanel("robot", "Joint angles (encoders), change since the first sample", "deg",
                                t, cols, clock)
        elif name == "imu":
            ref = t <= t[0] + 0.5
            cols = {}
            for a in "xyz":
                c = f"acc_{a}"
                if c in df.columns:
                    v = df[c].cast(float).fill_null(np.nan).to_numpy()
                    cols[a] = v - np.nanmean(v[ref])
            panel = StreamPanel("imu", "IMU specific force minus its mean over the first 0.5 s "
                                "(gravity and bias)", "m/s²", t, cols, clock)
        elif name == "optical":
            cols = {f"sensor {k}": df[f"velocity_{k}"].cast(float).fill_null(np.nan).to_numpy() * 1e3
                    for k in (1, 2) if f"velocity_{k}" in df.columns}
            panel = StreamPanel("optical", "Optical speed sensors, velocity along each sensor's axis",
                                "mm/s", t, cols, clock)
        elif name == "tracker":
            xyz = _xyz(df)
            first = xyz[np.all(np.isfinite(xyz), axis=1)][:1]
            base = first[0] if len(first) else np.zeros(3)
            cols = {a: (xyz[:, i] - base[i]) * 1e3 for i, a in enumerate("xyz")}
            panel = StreamPanel("tracker", "Laser tracker, SMR in the tracker frame, change since the "
                                "first sample (gaps = beam dropouts)", "mm", t, cols, clock)
        else:
            continue
        if panel.columns:
            data.streams.append(panel)

