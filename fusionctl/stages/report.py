"""The report stage: a run or campaign folder in, ``report/`` (index.html, figures/,
recording.rrd) out, written whole and atomically.

    report_run(run_dir) -> Path          # <run>/report/index.html
    report_campaign(root) -> Path        # <root>/report/index.html

A report renders with whatever the run holds (no truth for a real run, no EKF, no
tracker) and says what is missing; only a missing ``evaluation/metrics.json`` is an
error (the metrics table is the report's point), raised as ``ReportError`` (exit 1).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from fusionctl.errors import FusionError, ReportError
from fusionctl.io.atomic import atomic_dir
from fusionctl.io.outputs import check_output
from fusionctl.io.parquet import read_metadata, read_table
from fusionctl.progress import Progress, emit
from fusionctl.report import analysis
from fusionctl.report.model import (
    ErrorSeries, EstimatorInfo, RunData, StreamPanel, Trace, estimator_order, palette_for,
)
from fusionctl.rundir import RunDir, read_run_toml

SCORED = ("ok", "partial")   # campaign run statuses whose metrics are in the campaign's tables
CHAIN_FRAMES = ("universe", "link1", "link2", "link3", "link4", "link5", "link6", "flange", "tool")
CHAIN_HZ = 25.0          # kinematic chain in the recording, frames per second
# Components per update when the estimator does not declare them (metadata nis_dof or
# info.nis_dof): six encoder angles, three IMU axes. The optical update's size depends on
# the estimator's model (per sensor: its axis, possibly a z pseudo-measurement), so it has
# no default and gets no consistency band unless declared.
NIS_DOF = {"encoder": 6, "imu": 3}


# --------------------------------------------------------------------------- helpers
def _read_json(path: Path, *, required: bool = False, hint: str = "") -> dict | None:
    if not path.is_file():
        if required:
            raise ReportError(f"missing; {hint}" if hint else "missing", file=path)
        return None
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ReportError(f"not valid JSON: {exc.msg}", file=path, line=exc.lineno) from None
    except UnicodeDecodeError:
        raise ReportError("not UTF-8 text", file=path) from None
    if not isinstance(doc, dict):
        raise ReportError("expected a JSON object", file=path)
    return doc


def _xyz(df, prefix: str = "") -> np.ndarray:
    cols = [f"{prefix}{a}" for a in "xyz"]
    return np.column_stack([df[c].cast(float).fill_null(np.nan).to_numpy() for c in cols])


def _kinematics(info, root: Path):
    """RobotKinematics of the run's robot model (+ calibration, tool); errors propagate."""
    from fusionctl.core.kinematics import RobotKinematics
    from fusionctl.robots import load_calibration, load_robot, load_tool

    robot = load_robot(info.model_ref(info.robot))
    cal = load_calibration(info.calibration, robot=robot.name) if info.calibration else None
    tool = load_tool(info.model_ref(info.tool))
    return RobotKinematics(robot, cal, tool)


def _metric_table_check(metrics: dict, file: Path) -> None:
    est = metrics.get("estimators")
    if not isinstance(est, dict):
        raise ReportError("no 'estimators' object; rerun `fusionctl evaluate`", file=file, key="estimators")
    for name, entry in est.items():
        if not isinstance(entry, dict) or not isinstance(entry.get("axes", {}), dict):
            raise ReportError("expected an object with 'axes'", file=file, key=f"estimators.{name}")


# --------------------------------------------------------------------------- loading
def load_run(run_dir: str | Path) -> RunData:
    """Read what a run directory holds into ``RunData``; what is absent goes to ``missing``."""
    rd = RunDir(run_dir)
    root = rd.root
    info = read_run_toml(root)
    metrics_file = rd.evaluation / "metrics.json"
    metrics = _read_json(metrics_file, required=True,
                         hint=f"run `fusionctl evaluate {root}` first")
    _metric_table_check(metrics, metrics_file)
    data = RunData(root=root, name=info.name, run_toml=info.raw, metrics=metrics, t0_ns=0)
    data.registration = _read_json(rd.evaluation / "registration.json")
    data.timing = _read_json(rd.timing)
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
    from fusionctl.core import paths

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
    from fusionctl.core.registration import tracker_to_tcp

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
    from scipy.spatial.transform import Rotation

    from fusionctl.core.metrics import interpolate_rotations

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


# --------------------------------------------------------------------------- run report
def report_run(run_dir: str | Path) -> Path:
    """Render ``<run>/report/`` (index.html, figures/*.png, recording.rrd); returns index.html."""
    from fusionctl.report import figures, recording, render

    check_output(RunDir(run_dir).report, Path(run_dir), what="report")   # before any work
    data = load_run(run_dir)
    with palette_for(data.estimators):
        figs = figures.run_figures(data)
        rrd = recording.run_recording(data)
        html = render.render_run(data, figs, recording_name="recording.rrd" if rrd else None)
    target = RunDir(data.root).report
    with atomic_dir(target) as tmp:
        (tmp / "figures").mkdir()
        for fig in figs:
            if fig.png is not None:
                (tmp / "figures" / f"{fig.id}.png").write_bytes(fig.png)
        if rrd:
            (tmp / "recording.rrd").write_bytes(rrd)
        (tmp / "index.html").write_text(html, encoding="utf-8")
    return target / "index.html"


# --------------------------------------------------------------------------- campaigns
@dataclass
class CampaignRun:
    """One run of a campaign as the campaign report lists it."""

    name: str
    dir: Path | None
    path: str = ""
    feed_mm_s: float | None = None
    repetition: int | None = None
    status: str = "ok"          # ok | partial (scored, a stage failed) | failed | not evaluated | reference
    error: str = ""
    metrics: dict[str, Any] | None = None
    report: Path | None = None  # the run's index.html when it exists


@dataclass
class CampaignData:
    root: Path
    name: str
    runs: list[CampaignRun] = field(default_factory=list)
    spec: dict[str, Any] = field(default_factory=dict)
    # campaign-summary.json "failed": {"stage", "run" (None: a campaign stage), "error"} each
    failed_stages: list[dict[str, Any]] = field(default_factory=list)

    @property
    def scored(self) -> list[CampaignRun]:
        """The runs in the campaign's tables: evaluated, whether or not some stage of theirs failed."""
        return [r for r in self.runs if r.status in SCORED and r.metrics is not None]


def is_campaign(path: str | Path) -> bool:
    """A campaign folder: campaign.json, or run folders (with run.toml) directly under it."""
    p = Path(path)
    if (p / "run.toml").is_file():
        return False
    return (p / "campaign.json").is_file() or any((c / "run.toml").is_file() for c in _children(p))


def _children(p: Path) -> list[Path]:
    try:
        return sorted(c for c in p.iterdir() if c.is_dir() and not c.name.startswith("."))
    except OSError:
        return []


def _campaign_entries(root: Path) -> tuple[list[tuple[str, Path | None]], dict]:
    """(name, dir) of every run listed in campaign.json or found under ``root``."""
    spec = _read_json(root / "campaign.json") or {}
    entries: dict[str, Path | None] = {}
    listed = spec.get("runs", []) if isinstance(spec, dict) else []
    for item in listed if isinstance(listed, list) else []:
        if isinstance(item, str):
            name, rel = Path(item).name, item
        elif isinstance(item, dict):
            rel = item.get("dir") or item.get("run_dir") or item.get("name")
            name = str(item.get("name") or (Path(rel).name if rel else ""))
        else:
            continue
        if not name:
            continue
        d = (root / rel) if rel else None
        entries[name] = d if d is not None and d.is_dir() else None
    for c in _children(root):
        if (c / "run.toml").is_file():
            entries.setdefault(c.name, c)
            if entries[c.name] is None:
                entries[c.name] = c
    return list(entries.items()), spec


def load_campaign(root: str | Path) -> CampaignData:
    """Every run of a campaign with its metrics, status and error (campaign-summary.json)."""
    root = Path(root)
    if not root.is_dir():
        raise ReportError("not a folder", file=root)
    entries, spec = _campaign_entries(root)
    if not entries:
        raise ReportError("no runs: neither campaign.json nor run folders with a run.toml", file=root)
    summary_doc = _read_json(root / "campaign-summary.json") or {}
    summary = summary_doc.get("runs", {})
    if isinstance(summary, dict):  # the campaign runner names each run's folder ("dir")
        for name, s in summary.items():
            if isinstance(s, dict) and s.get("dir") and name not in dict(entries):
                d = Path(s["dir"]) if Path(s["dir"]).is_absolute() else root / s["dir"]
                entries.append((name, d if d.is_dir() else None))
    camp = CampaignData(root=root, name=str(spec.get("name") or root.resolve().name), spec=spec,
                        failed_stages=_failed_stages(summary_doc.get("failed")))
    for name, d in entries:
        run = CampaignRun(name=name, dir=d)
        s = summary.get(name) if isinstance(summary, dict) else None
        reference = isinstance(s, dict) and bool(s.get("reference"))
        if isinstance(s, dict) and s.get("status") == "failed":
            errors = [str(e) for e in (s.get("errors") or []) if e]
            run.status, run.error = "failed", str(s.get("error") or "; ".join(errors) or "failed (no message)")
        elif isinstance(s, dict) and s.get("status") == "partial":
            errors = [str(e) for e in (s.get("errors") or []) if e]
            run.status, run.error = "partial", "; ".join(errors) or str(s.get("error") or "")
        if d is None:
            run.status = "failed"
            run.error = run.error or "run folder not found"
        else:
            try:
                info = read_run_toml(d)
                run.path, run.feed_mm_s, run.repetition = info.path, info.feed_mm_s, info.repetition
            except FusionError as exc:
                run.status, run.error = "failed", run.error or str(exc)
            mfile = d / "evaluation" / "metrics.json"
            if mfile.is_file():
                try:
                    run.metrics = _read_json(mfile)
                    _metric_table_check(run.metrics, mfile)
                except ReportError as exc:
                    run.metrics = None
                    run.status, run.error = "failed", run.error or str(exc)
            elif run.status in SCORED and (reference or run.path == "calibration"):
                run.status = "reference"   # fitted on (calibration, registration), not scored
            elif run.status in SCORED:
                run.status = "not evaluated"
                run.error = f"no evaluation/metrics.json (run `fusionctl evaluate {d}`)"
            if (d / "report" / "index.html").is_file():
                run.report = d / "report" / "index.html"
        camp.runs.append(run)
    return camp


def _failed_stages(doc: Any) -> list[dict[str, Any]]:
    """campaign-summary.json's "failed" list, kept to well-formed entries (strings, run None for the campaign)."""
    out = []
    for f in doc if isinstance(doc, list) else []:
        if isinstance(f, dict) and f.get("stage"):
            run = f.get("run")
            out.append({"stage": str(f["stage"]), "run": None if run is None else str(run),
                        "error": str(f.get("error") or "failed (no message)")})
    return out


def _report_stale(d: Path) -> bool:
    index = d / "report" / "index.html"
    if not index.is_file():
        return True
    built = index.stat().st_mtime
    inputs = [d / "run.toml", d / "timing.json", RunDir(d).truth, d / "evaluation" / "metrics.json",
              d / "evaluation" / "registration.json"]
    inputs += list((d / "estimates").glob("*.parquet")) + list((d / "aligned").glob("*.parquet"))
    return any(p.is_file() and p.stat().st_mtime > built for p in inputs)


def _report_one(run_dir: Path) -> tuple[Path | None, str]:
    """report_run for a worker process: (index.html, "") or (None, the error's message)."""
    try:
        return report_run(run_dir), ""
    except FusionError as exc:
        return None, str(exc)


def _render_runs(todo: list[CampaignRun], jobs: int, progress: Progress | None) -> None:
    if jobs <= 1 or len(todo) <= 1:
        results = []
        for k, run in enumerate(todo, 1):
            emit(progress, "report", done=k, total=len(todo), item=run.name)
            results.append(_report_one(run.dir))
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        # spawn, not fork: rerun's SDK keeps threads that a forked child must not inherit
        ctx = mp.get_context("spawn")
        with ProcessPoolExecutor(max_workers=min(jobs, len(todo)), mp_context=ctx) as pool:
            results = []
            for k, res in enumerate(pool.map(_report_one, [r.dir for r in todo]), 1):
                emit(progress, "report", done=k, total=len(todo), item=todo[k - 1].name)
                results.append(res)
    for run, (index, error) in zip(todo, results):
        if index is not None:
            run.report = index
        else:
            run.status, run.error = "failed", f"report: {error}"


def _write_report_dir(target: Path, html: str, figs: list) -> Path:
    """``target``/index.html and figures/<id>.png, replacing the folder whole; returns the page."""
    with atomic_dir(target) as tmp:
        (tmp / "figures").mkdir()
        for fig in figs:
            if fig.png is not None:
                (tmp / "figures" / f"{fig.id}.png").write_bytes(fig.png)
        (tmp / "index.html").write_text(html, encoding="utf-8")
    return target / "index.html"


def report_campaign(root: str | Path, *, runs: str = "stale", jobs: int = 1,
                    progress: Progress | None = None) -> Path:
    """Render ``<root>/report/index.html`` for a campaign; returns it.

    ``runs``: "stale" renders the run reports that are missing or older than their inputs,
    "all" re-renders every run report, "none" only the campaign page; ``jobs`` run reports
    render in parallel processes. A run whose report fails is listed with its error; the
    campaign report itself still renders. ``progress`` gets a "report" step per run report.
    """
    from fusionctl.report import aggregate, figures, render

    if runs not in ("stale", "all", "none"):
        raise ValueError(f"runs must be stale, all or none, not {runs!r}")
    root = Path(root)
    camp = load_campaign(root)
    target = check_output(root / "report", root, inputs=[r.dir for r in camp.runs if r.dir is not None],
                          what="campaign report")      # before anything is written
    todo = [r for r in camp.scored if r.dir is not None and
            (runs == "all" or (runs == "stale" and _report_stale(r.dir)))]
    _render_runs(todo, jobs, progress)
    agg = aggregate.aggregate([(r.path, r.feed_mm_s, r.repetition, r.name, r.metrics) for r in camp.scored])
    evidence = campaign_evidence(camp, agg)
    with palette_for(agg.estimators):
        figs = figures.campaign_figures(agg)
        html = render.render_campaign(camp, agg, figs, attribution=evidence["attribution"],
                                      comparison=evidence["paper"])
    return _write_report_dir(target, html, figs)


def campaign_roles(root: Path, labels) -> dict:
    """What each estimator label of a campaign is (plugin, model), from the pipeline.toml the
    campaign keeps beside its runs; guessed from the labels when that file is missing or unreadable."""
    import tomllib

    from fusionctl.report.aggregate import default_roles, estimator_roles

    try:
        doc = tomllib.loads((Path(root) / "pipeline.toml").read_text(encoding="utf-8"))
        top = doc.get("calibration")
        entries = [(e.get("label", e["name"]), e["name"], e.get("calibration", top))
                   for e in doc.get("estimators", []) if isinstance(e, dict) and isinstance(e.get("name"), str)]
    except (OSError, ValueError, tomllib.TOMLDecodeError):
        entries = []
    return estimator_roles(entries) if entries else default_roles(labels)


def campaign_evidence(camp: CampaignData, agg=None) -> dict[str, Any]:
    """The gain attribution and the paper comparison of a campaign (JSON-able; the campaign
    report and campaign-summary.json show them)."""
    from fusionctl.report import aggregate

    if agg is None:
        agg = aggregate.aggregate([(r.path, r.feed_mm_s, r.repetition, r.name, r.metrics) for r in camp.scored])
    roles = campaign_roles(camp.root, agg.estimators)
    ekf = next((n for n in ("ekf-paper", "ekf") if n in agg.estimators), "ekf-paper")
    return {"attribution": aggregate.attribution(agg, roles), "paper": aggregate.paper_comparison(agg, ekf),
            "roles": {k: {"plugin": v.plugin, "fused": v.fused, "model": v.model} for k, v in roles.items()}}


def report_sweep(root: str | Path) -> Path:
    """Render ``<root>/report/index.html`` of a sweep (``<root>/sweep.json``): each estimator's
    error and the fusion's marginal gain against each swept parameter, from the points' campaigns."""
    from fusionctl.report import aggregate, figures, render

    root = Path(root)
    doc = _read_json(root / "sweep.json")
    if not isinstance(doc, dict) or not isinstance(doc.get("points"), list):
        raise ReportError("not a sweep (no readable sweep.json)", file=root / "sweep.json")
    points, listed = [], []
    for p in doc["points"]:
        folder = root / str(p.get("root", ""))
        values = {str(k): v for k, v in (p.get("values") or [])}
        try:
            camp = load_campaign(folder)
        except FusionError:
            camp = None
        agg = aggregate.aggregate([(r.path, r.feed_mm_s, r.repetition, r.name, r.metrics) for r in camp.scored]) \
            if camp is not None else aggregate.Aggregate([])
        points.append((values, agg))
        index = folder / "report" / "index.html"
        listed.append({"name": p.get("name"), "scored": bool(agg.groups),
                       "href": _href_rel(root / "report", index) if index.is_file() else None})
    labels = aggregate.estimator_order(e for _, a in points for e in a.estimators)
    first = next((root / str(p.get("root", "")) for p in doc["points"]), root)
    roles = campaign_roles(first, labels)
    has_truth = any(g.stats.get("truth") for _, a in points for g in a.groups)
    series = aggregate.sweep_series(points, roles, ref="truth" if has_truth else "tracker")
    with palette_for(labels):
        figs = [figures.sweep_figure(s, i) for i, s in enumerate(series, 1)]
        html = render.render_sweep(doc, series, figs, listed, root)
    return _write_report_dir(check_output(root / "report", root, inputs=[root / "points"], what="report"),
                             html, figs)


def _href_rel(from_dir: Path, target: Path) -> str:
    import os

    return Path(os.path.relpath(target, from_dir)).as_posix()


def report(path: str | Path, *, runs: str = "stale", jobs: int = 1,
           progress: Progress | None = None) -> Path:
    """Report a run directory or a campaign folder, whichever ``path`` is (``runs``, ``jobs``
    and ``progress`` apply to campaigns)."""
    p = Path(path)
    if (p / "run.toml").is_file():
        from fusionctl.stages.poses import is_pose_run, report_pose_run

        return report_pose_run(p) if is_pose_run(p) else report_run(p)
    if (p / "sweep.json").is_file():
        return report_sweep(p)
    if is_campaign(p):
        return report_campaign(p, runs=runs, jobs=jobs, progress=progress)
    from fusionctl.errors import ConfigError

    raise ConfigError("neither a run directory (no run.toml) nor a campaign folder "
                      "(no campaign.json, no run folders)", file=p)


__all__ = ["report_run", "report_campaign", "report", "load_run", "load_campaign", "is_campaign"]
