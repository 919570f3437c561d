"""Pose-table runs: a run whose only device is ``[devices.poses]`` (a static pose table).

    run.toml   path = "grid", robot = "ur10", tool = "tmac"
               [devices.poses] file = "raw/measurements.csv", format = "ipa-poses" (or "pose-csv"
               with [devices.poses.options], fusionctl.io.poses.PoseOptions)

Ingest reads and checks the table and writes ``streams/poses.parquet`` (schema ``poses``);
there is no RTDE stream, no clock to align and no dwell detection: each row already is a
standstill average. Calibrate, evaluate, noise and report read that file
(``load_pose_table``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from html import escape
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import tomli_w

from fusionctl import __version__
from fusionctl.config import config_hash, load_toml
from fusionctl.core.kinematics import RobotKinematics
from fusionctl.core.pose_calibration import (LOSSES, PoseData, PoseFit, PoseFitOptions, Selection, fit_pose_table,
                                             nominal_score, parameter_names, repeat_groups, repeatability,
                                             residual_table, score)
from fusionctl.core.robot import RobotSpec, Tool
from fusionctl.errors import ConfigError, DataError, EvaluationError, ReportError, unknown_choice
from fusionctl.io import detect
from fusionctl.io.atomic import atomic_dir, atomic_path, write_text
from fusionctl.io.digest import sha256_of
from fusionctl.io.parquet import read_table, write_table
from fusionctl.io.poses import JOINTS, rotations
from fusionctl.robots import calibration_to_toml, load_calibration, load_robot
from fusionctl.progress import Progress, say_to
from fusionctl.rundir import RunDir, RunInfo, read_run_toml
from fusionctl.runinputs import resolve_robot, toml_text

DEVICE = "poses"


def is_pose_run(run_dir: str | Path) -> bool:
    """Whether ``run_dir``'s run.toml declares a pose table (``[devices.poses]``)."""
    try:
        return DEVICE in read_run_toml(run_dir).devices
    except ConfigError:
        return False


@dataclass
class PoseTableIngest:
    """What ``ingest_pose_table`` wrote: the stream, its reader's report, and warnings."""

    stream: Path
    report: dict[str, Any]
    warnings: list[str] = field(default_factory=list)


def ingest_pose_table(run_dir: str | Path, *, formats: dict[str, str] | None = None,
                      progress: Progress | None = None) -> PoseTableIngest:
    """Read the pose table of a pose-table run and write ``streams/poses.parquet`` atomically
    (no aligned streams, no timing: ``ingest_run`` reports it as its IngestResult);
    ``progress`` gets an "ingest" note per step."""
    say = say_to(progress, "ingest")
    rd = RunDir(run_dir)
    info = read_run_toml(rd.root)
    run_toml = rd.run_toml
    others = sorted(set(info.devices) - {DEVICE})
    if others:
        raise ConfigError(f"a pose-table run has only [devices.poses]; remove [devices.{others[0]}] or make it a "
                          "separate run", file=run_toml, key=f"devices.{others[0]}")
    for name in formats or {}:
        if name != DEVICE:
            raise ConfigError(f"a pose-table run has no device '{name}' (only 'poses')", key="--format")
    dev = info.devices[DEVICE]
    if not dev.file.exists():
        raise DataError("raw file of device 'poses' not found", file=dev.file)
    fmt = (formats or {}).get(DEVICE, dev.format)
    if fmt == "auto":
        fmt = detect.detect(dev.file)
    fdesc = detect.get(fmt, file=run_toml, key="devices.poses.format")
    if DEVICE not in fdesc.kinds:
        raise DataError(f"'{fmt}' ({fdesc.description}) holds {' or '.join(fdesc.kinds)} data, not a pose table",
                        file=dev.file)
    if dev.options:
        detect.check_options(fmt, DEVICE, dev.options, file=run_toml, text=toml_text(run_toml))
    resolve_robot(info)                    # robot, tool and calibration of run.toml load (named errors)
    say(f"reading poses ({rd.relative(dev.file)}, {fmt})")
    try:
        st = detect.read(dev.file, DEVICE, fmt, dev.options)
    except ConfigError as exc:              # an option the file contradicts: name run.toml's key
        raise ConfigError(exc.message, file=run_toml, key=f"devices.poses.options.{exc.key}" if exc.key else None
                          ) from None
    sha = sha256_of(dev.file)
    with atomic_dir(rd.streams) as sdir:
        say("writing streams/poses.parquet")
        st.write(sdir / "poses.parquet", {"source_sha256": {rd.relative(dev.file): sha},
                                          "config_hash": config_hash({"format": fmt, "options": st.options}),
                                          "reader": {"format": fmt, "options": st.options},
                                          "ingest": {**st.report, "format": fmt}})
    warning = st.report.get("warning")
    return PoseTableIngest(stream=rd.stream(DEVICE), report={**st.report, "format": fmt},
                           warnings=[f"poses: {warning}"] if warning else [])


@dataclass
class PoseTable:
    """A pose table read back from a run: arrays in SI units, with the run's robot and tool."""

    name: str
    path: Path                 # streams/poses.parquet
    info: RunInfo
    spec: RobotSpec
    tool: Tool
    frame: pl.DataFrame
    q: np.ndarray              # (N, 6) rad
    y: np.ndarray              # (N, 3) m, tracker frame
    lines: np.ndarray          # (N,) line of the raw file
    R: np.ndarray | None       # (N, 3, 3) probe orientation in the tracker frame, or None
    temperature: np.ndarray | None   # (N,) degC, or None
    std: np.ndarray | None     # (N, 3) m, or None

    def __len__(self) -> int:
        return len(self.q)


def load_pose_table(run_dir: str | Path) -> PoseTable:
    """The pose table of an ingested pose-table run; DataError saying to ingest when missing."""
    rd = RunDir(run_dir)
    info = read_run_toml(rd.root)
    if DEVICE not in info.devices:
        raise ConfigError("not a pose-table run (run.toml has no [devices.poses])", file=rd.run_toml, key="devices")
    path = rd.stream(DEVICE)
    if not path.is_file():
        raise DataError(f"pose table not ingested: run `fusionctl ingest {rd.root}` first", file=path)
    df, _ = read_table(path, schema=DEVICE)
    model = resolve_robot(info)
    rot = rotations(df)
    temp = df["temperature"].to_numpy() if "temperature" in df.columns and df["temperature"].null_count() == 0 \
        else None
    std = (df.select("std_x", "std_y", "std_z").to_numpy()
           if "std_x" in df.columns and df["std_x"].null_count() == 0 else None)
    return PoseTable(name=info.name, path=path, info=info, spec=model.spec, tool=model.tool, frame=df,
                     q=df.select(JOINTS).to_numpy(), y=df.select("x", "y", "z").to_numpy(),
                     lines=df["line"].to_numpy(), R=None if rot is None else rot.as_matrix(),
                     temperature=temp, std=std)


# --- calibrate ------------------------------------------------------------------------------------

def pose_data(table: PoseTable):
    """The arrays of a table as ``core.pose_calibration.PoseData``."""

    return PoseData(q=table.q, y=table.y, R=table.R, temperature=table.temperature, lines=table.lines)


def _stack(tables: list[PoseTable]):

    def cat(attr):
        parts = [getattr(t, attr) for t in tables]
        return None if any(p is None for p in parts) else np.concatenate(parts)

    return PoseData(q=cat("q"), y=cat("y"), R=cat("R"), temperature=cat("temperature"), lines=cat("lines"))


@dataclass
class PoseCalibration:
    """What ``calibrate_pose_runs`` found: the fit, the file, and the held-out scores."""

    fit: object                       # core.pose_calibration.PoseFit
    runs: list[str]
    n_poses: int
    nominal: dict                     # residual_table of the nominal model (own registration)
    calibrated: dict                  # residual_table of the fit
    file: Path | None = None
    validation: list[dict] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def summary(self) -> dict:
        f = self.fit
        return {"file": str(self.file) if self.file else None, "runs": self.runs, "n_poses": self.n_poses,
                "nominal": self.nominal, "calibrated": self.calibrated, "kept": list(f.selection.kept),
                "dropped": dict(f.selection.dropped), "condition": f.selection.condition,
                "values": f.values, "std": f.std, "undetermined": f.undetermined,
                "outliers": [{"line": ln, "residual_m": r} for ln, r in f.outliers],
                "T_tracker_base": f.T_tracker_base().tolist(), "T_flange_probe": f.T_flange_probe().tolist(),
                "orientation_residual_rad": None if f.rotation_residual_rad is None else {
                    "rms": float(np.sqrt(np.mean(f.rotation_residual_rad ** 2))),
                    "p95": float(np.percentile(f.rotation_residual_rad, 95)),
                    "max": float(f.rotation_residual_rad.max())},
                "validation": [{k: v for k, v in entry.items() if not k.startswith("_")} for entry in self.validation],
                "notes": self.notes}


def calibrate_pose_runs(run_dirs, out, *, robot=None, compliance=(2, 3, 4, 5), payload_kg: float | None = None,
                        fit_payload: bool = False, temperature: bool = False, orientation: bool = False,
                        loss: str = "soft_l1", validate=(), tilt=()) -> PoseCalibration:
    """Calibrate on the pose tables of ``run_dirs`` (stacked: one tracker setup) and write ``out``.

    ``compliance``: joints (1..6) whose compliance under gravity is fitted; ``payload_kg``
    (default: the tool's mass) enters the gravity torque, ``fit_payload`` fits it;
    ``temperature`` adds link growth and joint zero drift; ``orientation`` fits the full
    flange-to-probe transform from the probe orientations; ``tilt``: joints (1..6) whose
    bearing tilts under the gravity moment across its axis. ``validate``: held-out pose-table
    runs, scored with the fitted registration and with it refitted (kinematics fixed).
    Nothing is written when the fit fails.
    """

    if loss not in LOSSES:
        raise unknown_choice("loss", loss, LOSSES)
    bad = [j for j in compliance if j not in range(1, 7)]
    if bad:
        raise ConfigError(f"compliance joints are numbered 1..6, got {bad[0]}", key="--compliance-joints")
    bad = [j for j in tilt if j not in range(1, 7)]
    if bad:
        raise ConfigError(f"tilt joints are numbered 1..6, got {bad[0]}", key="--tilt-joints")
    overlap = {Path(v).resolve() for v in validate} & {Path(d).resolve() for d in run_dirs}
    if overlap:
        raise ConfigError(f"run {sorted(overlap)[0].name} is both fitted on and held out for validation")
    tables = [load_pose_table(d) for d in run_dirs]
    held = [load_pose_table(d) for d in validate]
    spec = load_robot(robot) if robot is not None else tables[0].spec
    names = {t.info.robot for t in tables + held}
    if robot is None and len(names) > 1:
        raise ConfigError(f"the runs name different robots ({', '.join(sorted(names))}); choose one with --robot")
    tool = tables[0].tool
    mass = tool.mass if payload_kg is None else float(payload_kg)
    if not (0.0 <= mass < 100.0):
        raise ConfigError(f"payload must be 0..100 kg, got {mass!r}", key="--payload-kg")
    opts = PoseFitOptions(compliance=tuple(sorted(set(compliance))), payload_kg=mass,
                          payload_com_m=tuple(tool.com_flange), fit_payload=fit_payload, temperature=temperature,
                          orientation=orientation, loss=loss, tilt=tuple(sorted(set(tilt))))
    data = _stack(tables)
    probe_prior = np.asarray(tool.T_flange_tool[:3, :3] @ np.asarray(tool.smr_tool) + tool.T_flange_tool[:3, 3])
    run_names = [t.name for t in tables]
    try:
        fit = fit_pose_table(spec, data, opts, probe_prior=probe_prior)
    except EvaluationError as exc:
        raise EvaluationError(f"{exc.message} (pose tables {', '.join(run_names)}: {len(data.q)} poses)",
                              file=tables[0].path) from None
    nominal = nominal_score(spec, data, probe_prior=probe_prior)["stats"]
    result = PoseCalibration(fit=fit, runs=run_names, n_poses=len(data.q), nominal=nominal,
                             calibrated=_table(fit.residual_m))
    for name, why in fit.undetermined.items():
        result.notes.append(f"{name} {why}")
    if fit.outliers:
        result.notes.append(f"{len(fit.outliers)} outlier poses (residual beyond median + 5 robust sigmas), "
                            f"lines {', '.join(str(ln) for ln, _ in fit.outliers[:10])}"
                            + (" ..." if len(fit.outliers) > 10 else ""))
    if result.calibrated["3d"]["rmse_m"] > result.nominal["3d"]["rmse_m"]:
        raise EvaluationError(f"the calibration fits worse than the nominal model ({result.calibrated['3d']['rmse_m'] * 1e3:.3f} "
                              f"mm against {result.nominal['3d']['rmse_m'] * 1e3:.3f} mm RMS): nothing written; check "
                              "the robot model and the table's units", file=tables[0].path)
    for t in held:
        entry = validate_table(spec, fit, t, probe_prior=probe_prior)
        result.validation.append(entry)
        if entry["refitted_registration"]["3d"]["rmse_m"] >= entry["nominal_refitted"]["3d"]["rmse_m"]:
            result.notes.append(f"held out {t.name}: the calibration does not beat the nominal model there "
                                f"({entry['refitted_registration']['3d']['rmse_m'] * 1e3:.3f} against "
                                f"{entry['nominal_refitted']['3d']['rmse_m'] * 1e3:.3f} mm RMS): do not apply it")
    if out is not None:
        cal = fit.calibration(spec.name, f"fusionctl {__version__} calibrate on pose tables {', '.join(run_names)}")
        extras = {"poses": {**fit.extras(), "loss": loss}}

        write_text(Path(out), _pose_header(result) + calibration_to_toml(cal) + "\n" + tomli_w.dumps(extras))
        result.file = Path(out)
    return result


def _table(residual_m: np.ndarray) -> dict:

    return residual_table(residual_m)


def validate_table(spec, fit, table: PoseTable, *, probe_prior) -> dict:
    """Scores of ``fit`` on a held-out table: nominal (own registration), calibrated with the
    fitted registration, calibrated with the registration refitted (kinematics fixed)."""

    data = pose_data(table)
    fixed = score(spec, fit, data, refit_registration=False)
    refit = score(spec, fit, data, refit_registration=True)
    nominal = nominal_score(spec, data, probe_prior=probe_prior)
    entry = {"run": table.name, "n_poses": len(table), "nominal_refitted": nominal["stats"],
             "fitted_registration": fixed["stats"], "refitted_registration": refit["stats"],
             "_residual_m": refit["residual_m"]}
    if "rotation_rad" in refit:
        r = refit["rotation_rad"]
        entry["refitted_rotation_rad"] = {"rms": float(np.sqrt(np.mean(r ** 2))), "max": float(r.max())}
    return entry


def _pose_header(result: PoseCalibration) -> str:
    f = result.fit
    sel = f.selection
    um = lambda v: f"{v * 1e6:.1f}"
    lines = [f"# pose-table calibration on {', '.join(result.runs)} ({result.n_poses} poses, loss {f.opts.loss})",
             f"# residual RMS {um(result.calibrated['3d']['rmse_m'])} um, p95 {um(result.calibrated['3d']['p95_m'])} um "
             f"(nominal model with its best registration: RMS {um(result.nominal['3d']['rmse_m'])} um)",
             f"# identified ({len(sel.kept)}, condition {sel.condition:.3g}) with std:"]
    for name in sel.kept:
        lines.append(f"#   {name} = {f.values[name]:+.6g} +- {f.std.get(name, float('nan')):.2g}")
    lines.append("# held at zero or nominal:")
    for name, why in sel.dropped.items():
        lines.append(f"#   {name}: {why}")
    for v in result.validation:
        lines.append(f"# held out {v['run']}: RMS {um(v['refitted_registration']['3d']['rmse_m'])} um with the "
                     f"registration refitted, {um(v['fitted_registration']['3d']['rmse_m'])} um with the fitted one")
    for note in result.notes:
        lines.append(f"# note: {note}")
    return "\n".join(lines) + "\n"


# --- evaluate and report ------------------------------------------------------------------------

def fit_from_file(path: str | Path, robot: str):
    """A ``PoseFit`` carrying the kinematics of a calibration file (deltas, compliance, and
    the ``[poses]`` extras a pose-table calibration writes), for scoring other tables."""

    cal = load_calibration(path, robot=robot)
    extras = load_toml(Path(path)).get("poses", {})
    comp = tuple(extras.get("compliance_joints", [j + 1 for j in range(6)] if cal.joint_compliance else []))
    T_fp = np.asarray(extras.get("T_flange_probe", np.eye(4)), float)
    temperature = "link_growth_per_k" in extras
    opts = PoseFitOptions(compliance=comp, payload_kg=float(extras.get("payload_kg", 0.0)),
                          payload_com_m=tuple(extras.get("payload_com_m", (0.0, 0.0, 0.0))),
                          temperature=temperature, orientation=bool(extras.get("orientation_fitted", False)),
                          tilt=tuple(extras.get("tilt_joints", ())))
    names = parameter_names(opts)
    x = np.zeros(len(names))
    idx = {n: i for i, n in enumerate(names)}
    for kind in ("theta", "a", "d", "alpha"):
        for j, v in enumerate(getattr(cal, f"delta_{kind}")):
            x[idx[f"delta_{kind}[{j + 1}]"]] = v
    for j in comp:
        x[idx[f"compliance[{j}]"]] = (cal.joint_compliance or (0.0,) * 6)[j - 1]
    for j, v in zip(opts.tilt, extras.get("tilt_rad_per_nm", ())):
        x[idx[f"tilt[{j}]"]] = v
    if temperature:
        x[idx["link_growth"]] = extras["link_growth_per_k"]
        for j, v in enumerate(extras["zero_drift_rad_per_k"]):
            x[idx[f"zero_drift[{j + 1}]"]] = v
    T = np.asarray(cal.T_tracker_base, float) if cal.T_tracker_base is not None else np.eye(4)
    x[0:3] = T[:3, 3]
    x[6:9] = T_fp[:3, 3] if "T_flange_probe" in extras else np.asarray(cal.smr_tool or (0.0, 0.0, 0.1))
    empty = np.zeros((0, 3))
    fit = PoseFit(opts=opts, names=names, x=x, R0=T[:3, :3], Rp0=T_fp[:3, :3], t_ref=float(
        extras.get("temperature_ref_degc", 0.0)), selection=Selection((), {}, 1.0), values={}, std={},
        undetermined={}, residual_m=empty, rotation_residual_rad=None, nominal_residual_m=empty)
    return fit, cal.T_tracker_base is not None


def evaluate_pose_run(run_dir: str | Path, *, calibration: str | Path | None = None) -> dict:
    """Score nominal and calibrated FK on a pose-table run; writes evaluation/poses.json and
    evaluation/pose_residuals.parquet. ``calibration``: a calibration file (default run.toml's;
    "none" or absent: nominal only). Per axis and 3-D: RMSE, mean, Std, p95, max (m)."""


    table = load_pose_table(run_dir)
    rd = RunDir(run_dir)
    cal_path = table.info.calibration if calibration is None else (None if str(calibration) == "none"
                                                                     else Path(calibration))
    probe = np.asarray(table.tool.T_flange_tool[:3, :3] @ np.asarray(table.tool.smr_tool) + table.tool.T_flange_tool[:3, 3])
    data = pose_data(table)
    nominal = nominal_score(table.spec, data, probe_prior=probe)
    doc: dict = {"run": table.name, "n_poses": len(table), "calibration": None if cal_path is None else str(cal_path),
                 "nominal": nominal["stats"]}
    cols = {"pose": table.frame["pose"], "line": table.frame["line"]}
    for k, a in enumerate("xyz"):
        cols[f"nominal_{a}"] = nominal["residual_m"][:, k]
    if cal_path is not None:
        if not Path(cal_path).is_file():
            raise ConfigError("calibration file not found", file=cal_path)
        fit, has_reg = fit_from_file(cal_path, table.info.robot)
        refit = score(table.spec, fit, data, refit_registration=True)
        doc["calibrated"] = refit["stats"]
        for k, a in enumerate("xyz"):
            cols[f"calibrated_{a}"] = refit["residual_m"][:, k]
        if has_reg:
            doc["calibrated_fitted_registration"] = score(table.spec, fit, data, refit_registration=False)["stats"]
    if table.temperature is not None:
        cols["temperature"] = table.temperature
    base = _base_positions(table)
    for k, a in enumerate("xyz"):
        cols[f"base_{a}"] = base[:, k]
    rd.evaluation.mkdir(parents=True, exist_ok=True)
    with atomic_path(rd.evaluation / "poses.json") as tmp:
        tmp.write_text(json.dumps(doc, indent=2, sort_keys=True) + "\n")
        write_table(pl.DataFrame(cols), rd.evaluation / "pose_residuals.parquet")
    return doc


def _base_positions(table: PoseTable) -> np.ndarray:
    """Nominal flange positions in base (N, 3; m): where in the workspace each pose is."""

    return RobotKinematics(table.spec, None, None).poses(table.q, "flange")[:, :3, 3]


def report_pose_run(run_dir: str | Path) -> Path:
    """report/index.html of an evaluated pose-table run: the statistics tables and figures of
    the residual over the workspace, against temperature, and as a histogram."""

    from fusionctl.report.pose_figures import pose_figures

    rd = RunDir(run_dir)
    metrics_file = rd.evaluation / "poses.json"
    if not metrics_file.is_file():
        raise ReportError(f"pose-table run not evaluated: run `fusionctl evaluate {rd.root}` first",
                          file=metrics_file)
    doc = json.loads(metrics_file.read_text())
    res = pl.read_parquet(rd.evaluation / "pose_residuals.parquet")
    figures = pose_figures(res)
    html = _pose_html(doc, figures)
    with atomic_dir(rd.report) as tmp:
        (tmp / "index.html").write_text(html, encoding="utf-8")
    return rd.report / "index.html"


def _stats_rows(label: str, stats: dict) -> str:
    cells = []
    for axis in ("x", "y", "z", "3d"):
        s = stats[axis]
        cells.append(f"<tr><td>{label}</td><td>{axis}</td>" + "".join(
            f"<td>{s[k] * 1e3:.3f}</td>" for k in ("rmse_m", "mean_m", "std_m", "p95_m", "max_m")) + "</tr>")
    return "\n".join(cells)


def _pose_html(doc: dict, figures) -> str:

    rows = [_stats_rows("nominal FK (own registration)", doc["nominal"])]
    if "calibrated" in doc:
        rows.append(_stats_rows("calibrated FK (registration refitted)", doc["calibrated"]))
    if "calibrated_fitted_registration" in doc:
        rows.append(_stats_rows("calibrated FK (calibration's registration)", doc["calibrated_fitted_registration"]))
    figs = "\n".join(f'<figure><img alt="{escape(f.title)}" src="{f.data_uri}"><figcaption>{escape(f.title)}: '
                     f"{escape(f.caption)}</figcaption></figure>" if f.png else
                     f"<p>{escape(f.title)}: not drawn ({escape(f.reason)})</p>" for f in figures)
    cal = escape(doc["calibration"]) if doc.get("calibration") else "none (nominal only)"
    return ("<!doctype html><html><head><meta charset='utf-8'><title>" + escape(doc["run"]) + " pose table</title>"
            "<style>body{font-family:sans-serif;max-width:1000px;margin:auto}td,th{padding:2px 8px;text-align:right}"
            "figure img{max-width:100%}</style></head><body>"
            f"<h1>{escape(doc['run'])}: static pose table</h1><p>{doc['n_poses']} poses; calibration: {cal}</p>"
            "<table><tr><th>model</th><th>axis</th><th>RMSE mm</th><th>mean mm</th><th>Std mm</th><th>p95 mm</th>"
            "<th>max mm</th></tr>" + "\n".join(rows) + "</table>" + figs + "</body></html>\n")


def pose_repeatability(run_dir: str | Path, *, tolerance_rad: float = 1e-4) -> dict:
    """Repeatability from the repeated poses of a pose-table run (``core.pose_calibration.repeatability``);
    ``lines`` lists the raw file's lines of each repeat group."""

    table = load_pose_table(run_dir)
    groups = repeat_groups(table.q, tolerance_rad=tolerance_rad)
    try:
        out = repeatability(table.y, groups)
    except EvaluationError as exc:
        raise EvaluationError(exc.message, file=table.path) from None
    return {"run": table.name, "n_poses": len(table), **out,
            "lines": [[int(table.lines[k]) for k in g] for g in groups]}
