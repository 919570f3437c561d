"""The calibrate stage: identify the robot's kinematics from laser-tracker data, write the file.

Data, as in real practice: the calibration run stops at many poses; each standstill
(robot commanded at rest, ``fusionctl.core.noise.standstill_segments``) is averaged —
the tracker points and the encoder angles — after ``settle_s`` for the arm to settle.
Point exports (a tracker ``point_id``) are averaged per point. Path runs can add their
standstills, and with ``motion=True`` also moving samples (encoder angles interpolated
to the tracker times, thinned to ``motion_rate_hz`` and weighted ``motion_weight``:
while moving, the servo lag and dynamic deflection are not in the static model).

The identification is ``fusionctl.core.identification.identify`` (DH deltas with
parameter selection, joint compliance, registration, SMR offset). The output is a
calibration file (``fusionctl.robots.calibration_to_toml``) with the registration,
which ``fusionctl run --calibration`` and ``fusionctl evaluate --registration-from``
read; its comments summarise the fit.

Validation on held-out runs compares the SMR predicted by the calibrated FK (encoder
angles, deflection, registration) with the tracker, and on simulated runs with the
true SMR in the tracker frame and the true TCP in base (docs/evaluation.md explains
why only the first two are free of unobservable parameters).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from fusionctl import __version__
from fusionctl.core import elastic, metrics
from fusionctl.core.identification import TIME_SHIFT, GaugeAlignment, IdentificationResult, align_gauge, identify
from fusionctl.core.kinematics import RobotKinematics
from fusionctl.core.robot import Calibration, RobotSpec, Tool
from fusionctl.errors import ConfigError, EvaluationError, unknown_choice
from fusionctl.io.atomic import write_text
from fusionctl.robots import calibration_to_toml, load_robot
from fusionctl.stages.evaluate import Q, QD, TARGET_QD, TCP_POSE, RunInputs, _has, _numpy, load_inputs

SMR_TRACKER = ("smr_tracker_x", "smr_tracker_y", "smr_tracker_z")
GAUGES = ("auto", "controller", "none")


@dataclass
class CalibrationData:
    """Encoder angles and tracker points to calibrate on, with weights and provenance."""

    q: np.ndarray
    y: np.ndarray
    weights: np.ndarray
    runs: list[str]
    qd: np.ndarray | None = None              # joint rates/accelerations (zero at standstills);
    qdd: np.ndarray | None = None             # None without moving samples
    n_static: int = 0
    n_motion: int = 0
    static_q: np.ndarray | None = None        # the standstill points alone, with the controller's
    rpd_p: np.ndarray | None = None           # TCP there (None when a run has no actual_TCP_pose)
    rpd_R: np.ndarray | None = None


def _static_points(inputs: RunInputs, settle_s: float, min_dwell_s: float
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Per standstill (or tracker point id): mean encoder angles, mean tracker point and,
    when the run has the controller's TCP, its mean position and rotation."""
    from scipy.spatial.transform import Rotation

    from fusionctl.core.noise import standstill_segments

    robot_file = inputs.rd.aligned_stream("robot")
    t_r = inputs.robot_t
    q = _numpy(inputs.robot, Q, robot_file)
    pose = _numpy(inputs.robot, TCP_POSE, robot_file) if _has(inputs.robot, TCP_POSE) else None
    t_y, y = inputs.tracker_t, inputs.tracker_xyz
    windows: list[tuple[np.ndarray, np.ndarray]] = []   # (robot rows, tracker rows) per point
    if inputs.tracker_id is not None:      # a point export: one point per id
        ids = np.asarray([str(v) if v is not None else "" for v in inputs.tracker_id])
        ok = np.all(np.isfinite(y), axis=1) & (ids != "")
        for k in dict.fromkeys(ids[ok]):
            sel_y = ok & (ids == k)
            t0, t1 = t_y[sel_y].min(), t_y[sel_y].max()
            sel_r = (t_r >= t0 - 20_000_000) & (t_r <= t1 + 20_000_000)
            windows.append((sel_r, sel_y))
    else:
        tqd = _numpy(inputs.robot, TARGET_QD, robot_file) if _has(inputs.robot, TARGET_QD) else None
        segs = standstill_segments(t_r * 1e-9, q, target_qd=tqd, min_duration_s=min_dwell_s, margin_s=0.0)
        for sg in segs:
            a, b = sg.t_start_s + settle_s, sg.t_end_s
            if b - a < 0.05:
                continue
            sel_r = (t_r * 1e-9 >= a) & (t_r * 1e-9 <= b)
            sel_y = (t_y * 1e-9 >= a) & (t_y * 1e-9 <= b) & np.all(np.isfinite(y), axis=1)
            windows.append((sel_r, sel_y))
    qs, ys, ps, Rs = [], [], [], []
    for sel_r, sel_y in windows:
        if sel_r.sum() < 3 or sel_y.sum() < 3:
            continue
        qs.append(q[sel_r].mean(axis=0))
        ys.append(y[sel_y].mean(axis=0))
        if pose is not None:
            ps.append(pose[sel_r, :3].mean(axis=0))
            Rs.append(Rotation.from_rotvec(pose[sel_r, 3:]).mean().as_matrix())
    rpd_ok = pose is not None and len(ps) == len(qs)
    return (np.array(qs).reshape(-1, 6), np.array(ys).reshape(-1, 3),
            np.array(ps).reshape(-1, 3) if rpd_ok else None, np.array(Rs).reshape(-1, 3, 3) if rpd_ok else None)


def _motion_points(inputs: RunInputs, rate_hz: float, lowpass_hz: float = 20.0
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Tracker samples thinned to ``rate_hz`` with the encoder angles, rates and accelerations
    (zero-phase filtered as the fk estimator's dynamic model) at their times."""
    robot_file = inputs.rd.aligned_stream("robot")
    q_all = _numpy(inputs.robot, Q, robot_file)
    qd_all = _numpy(inputs.robot, QD, robot_file) if _has(inputs.robot, QD) else None
    t_y, y = inputs.tracker_t, inputs.tracker_xyz
    keep = np.flatnonzero(np.all(np.isfinite(y), axis=1))
    if len(keep) == 0:
        return np.zeros((0, 6)), np.zeros((0, 3)), np.zeros((0, 6)), np.zeros((0, 6))
    span = (t_y[keep[-1]] - t_y[keep[0]]) * 1e-9
    step = max(1, int(len(keep) / max(span * rate_hz, 1)))
    keep = keep[::step]
    rate, acc = elastic.smoothed_rates((inputs.robot_t - inputs.robot_t[0]) * 1e-9, q_all, qd_all, lowpass_hz)
    qi, valid = metrics.interpolate(inputs.robot_t, np.hstack([q_all, rate, acc]), t_y[keep])
    qi = qi[valid]
    return qi[:, :6], y[keep][valid], qi[:, 6:12], qi[:, 12:]


def calibration_data(run_dirs: Sequence[str | Path], *, settle_s: float = 0.15, min_dwell_s: float = 0.3,
                     motion: bool = False, motion_rate_hz: float = 10.0, motion_weight: float = 0.1,
                     loaded: dict[Path, RunInputs] | None = None) -> CalibrationData:
    """The points of ``run_dirs`` to calibrate on (static averages, and moving samples if asked)."""
    qs, ys, ws, names, qds, qdds = [], [], [], [], [], []
    sq, sp, sR = [], [], []
    n_static = n_motion = 0
    for d in run_dirs:
        inputs = (loaded or {}).get(Path(d).resolve()) or load_inputs(d, calibration="none")
        q, y, p_rpd, R_rpd = _static_points(inputs, settle_s, min_dwell_s)
        qs.append(q)
        ys.append(y)
        ws.append(np.ones(len(q)))
        qds.append(np.zeros_like(q))
        qdds.append(np.zeros_like(q))
        n_static += len(q)
        sq.append(q)
        sp.append(p_rpd)
        sR.append(R_rpd)
        if motion:
            qm, ym, qdm, qddm = _motion_points(inputs, motion_rate_hz)
            qs.append(qm)
            ys.append(ym)
            qds.append(qdm)
            qdds.append(qddm)
            ws.append(np.full(len(qm), motion_weight))
            n_motion += len(qm)
        names.append(inputs.name)
    rpd = all(p is not None for p in sp)
    return CalibrationData(q=np.concatenate(qs), y=np.concatenate(ys), weights=np.concatenate(ws), runs=names,
                           qd=np.concatenate(qds) if motion else None, qdd=np.concatenate(qdds) if motion else None,
                           n_static=n_static, n_motion=n_motion, static_q=np.concatenate(sq),
                           rpd_p=np.concatenate(sp) if rpd else None, rpd_R=np.concatenate(sR) if rpd else None)


@dataclass
class CalibrateResult:
    """The calibration (identified, gauge-aligned), how it was found, its validation."""

    identification: IdentificationResult
    data: CalibrationData
    calibration: Calibration
    gauge: GaugeAlignment | None = None
    notes: list[str] = field(default_factory=list)
    file: Path | None = None
    validation: list[dict[str, Any]] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        return {"file": str(self.file) if self.file else None, "runs": self.data.runs,
                "n_static": self.data.n_static, "n_motion": self.data.n_motion,
                **self.identification.summary(),
                "gauge": None if self.gauge is None else {
                    "values": self.gauge.values, "rms_position_m": self.gauge.rms_position_m,
                    "rms_rotation_rad": self.gauge.rms_rotation_rad, "n_poses": self.gauge.n_poses},
                "notes": self.notes, "validation": self.validation}


def _robot_and_tool(run_dirs: Sequence[str | Path], robot: str | Path | None,
                    loaded: dict[Path, RunInputs]) -> tuple[RobotSpec, Tool]:
    robots = {i.info.robot for i in loaded.values()}
    tools = {i.info.tool for i in loaded.values()}
    if robot is None and len(robots) > 1:
        raise ConfigError(f"the runs name different robots ({', '.join(sorted(robots))}); choose one with --robot")
    if len(tools) > 1:
        raise ConfigError(f"the runs name different tools ({', '.join(sorted(tools))}); calibrate them separately")
    first = next(iter(loaded.values()))
    return (load_robot(robot) if robot is not None else first.spec), first.tool


def _stats(err: np.ndarray) -> dict[str, Any] | None:
    err = err[np.all(np.isfinite(err), axis=1)]
    return metrics.stats_to_dict(metrics.error_statistics(err)) if len(err) >= 2 else None


def validate_calibration(cal: Calibration, run_dirs: Sequence[str | Path], *, spec: RobotSpec, tool: Tool,
                         nominal: tuple[np.ndarray, np.ndarray] | None = None) -> list[dict[str, Any]]:
    """FK errors of ``cal`` on held-out runs (per run, Table 3 statistics in m).

    ``smr_vs_tracker``: predicted SMR (tracker frame) against the tracker; on simulated
    runs also ``smr_vs_truth`` (against the true SMR in the tracker frame, every robot
    sample) and ``tcp_vs_truth_base`` (FK TCP against the true TCP in base). ``nominal``
    (T_tracker_base, smr_tool of the nominal model's registration) adds the same for
    the nominal model.
    """
    if cal.T_tracker_base is None or cal.smr_tool is None:
        raise EvaluationError("the calibration has no registration; validation needs one")
    models = {"calibrated": (RobotKinematics(spec, cal, tool), cal.joint_compliance,
                             np.asarray(cal.T_tracker_base), np.asarray(cal.smr_tool))}
    if nominal is not None:
        models["nominal"] = (RobotKinematics(spec, None, tool), None, nominal[0], nominal[1])
    out = []
    for d in run_dirs:
        inputs = load_inputs(d, calibration="none")
        robot_file = inputs.rd.aligned_stream("robot")
        q_motor = _numpy(inputs.robot, Q, robot_file)
        qd = _numpy(inputs.robot, QD, robot_file) if _has(inputs.robot, QD) else None
        t_s = (inputs.robot_t - inputs.robot_t[0]) * 1e-9
        doc: dict[str, Any] = {"run": inputs.name, "path": inputs.info.path, "feed_mm_s": inputs.info.feed_mm_s}
        for label, (kin, comp, T, s) in models.items():
            # the link angles as the fk estimator computes them (dynamic load)
            q = elastic.link_angles(kin, t_s, q_motor, None if comp is None else np.asarray(comp), qd=qd)

            def smr_tracker(ql: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
                P = kin.poses(ql, "tool")
                smr = P[:, :3, 3] + P[:, :3, :3] @ s
                return smr @ T[:3, :3].T + T[:3, 3], P[:, :3, 3]

            entry: dict[str, Any] = {}
            qi, valid = metrics.interpolate(inputs.robot_t, q, inputs.tracker_t)
            ok = valid & np.all(np.isfinite(inputs.tracker_xyz), axis=1)
            if ok.sum() >= 2:
                pred, _ = smr_tracker(qi[ok])
                entry["smr_vs_tracker"] = _stats(pred - inputs.tracker_xyz[ok])
            if inputs.truth is not None and all(c in inputs.truth.columns for c in SMR_TRACKER):
                tt = inputs.truth["t_ns"].cast(pl.Int64).to_numpy()
                qt, vt = metrics.interpolate(inputs.robot_t, q, tt)
                pred, tcp = smr_tracker(qt[vt])
                entry["smr_vs_truth"] = _stats(pred - _numpy(inputs.truth, SMR_TRACKER, inputs.rd.truth)[vt])
                entry["tcp_vs_truth_base"] = _stats(tcp - _numpy(inputs.truth, ("tcp_x", "tcp_y", "tcp_z"),
                                                                 inputs.rd.truth)[vt])
            doc[label] = entry
        out.append(doc)
    return out


def calibrate_runs(run_dirs: Sequence[str | Path], out: str | Path | None, *, robot: str | Path | None = None,
                   fit_compliance: bool = True, motion: bool = False, tolerance: float = 1e-3,
                   settle_s: float = 0.15, min_dwell_s: float = 0.3, motion_rate_hz: float = 10.0,
                   motion_weight: float = 0.1, gauge: str = "auto",
                   validate: Sequence[str | Path] = ()) -> CalibrateResult:
    """Identify a calibration from ``run_dirs`` and write it to ``out`` (None: do not write).

    ``robot`` is the nominal model to calibrate (default: run.toml's). ``gauge``: what the
    tracker cannot see (base frame about and along joint 1, the transform after joint 6)
    is taken from the controller's TCP ("controller"; ``align_gauge``), left at the
    nominal ("none"), or "auto": from the controller when the runs record its TCP and
    it agrees with the model to 2 mm / 10 mrad. ``validate`` are held-out runs to score
    the result on (never used in the fit). Raises EvaluationError (nothing written) on
    too few points or degenerate data.
    """
    if gauge not in GAUGES:
        raise unknown_choice("gauge", gauge, GAUGES)
    if not run_dirs:
        raise ConfigError("no run to calibrate on")
    overlap = {Path(v).resolve() for v in validate} & {Path(d).resolve() for d in run_dirs}
    if overlap:
        raise ConfigError(f"run {sorted(overlap)[0].name} is both fitted on and held out for validation")
    loaded = {Path(d).resolve(): load_inputs(d, calibration="none") for d in run_dirs}
    spec, tool = _robot_and_tool(run_dirs, robot, loaded)
    data = calibration_data(run_dirs, settle_s=settle_s, min_dwell_s=min_dwell_s, motion=motion,
                            motion_rate_hz=motion_rate_hz, motion_weight=motion_weight, loaded=loaded)
    source = f"fusionctl {__version__} calibrate on {', '.join(data.runs)}"
    try:
        ident = identify(spec, tool, data.q, data.y, weights=data.weights, fit_compliance=fit_compliance,
                         tolerance=tolerance, qd=data.qd, qdd=data.qdd, source=source)
    except EvaluationError as exc:
        raise EvaluationError(f"{exc.message} (runs {', '.join(data.runs)}: {data.n_static} standstill points"
                              + (f", {data.n_motion} moving samples" if motion else "") + ")") from None
    result = CalibrateResult(identification=ident, data=data, calibration=ident.calibration)
    if gauge != "none":
        if data.rpd_p is None:
            if gauge == "controller":
                raise EvaluationError("gauge 'controller' needs the controller's TCP (actual_TCP_pose) in every "
                                      "calibration run", file=Path(run_dirs[0]))
            result.notes.append("The runs have no controller TCP: joint 1's theta/d and joint 6 stay nominal.")
        else:
            cal, info = align_gauge(spec, tool, ident.calibration, data.static_q, data.rpd_p, data.rpd_R)
            agrees = info.rms_position_m < 2e-3 and info.rms_rotation_rad < 1e-2
            if gauge == "controller" or agrees:
                result.calibration, result.gauge = cal, info
            else:
                result.notes.append(
                    f"The controller's TCP differs from the model by {info.rms_position_m * 1e3:.2f} mm / "
                    f"{info.rms_rotation_rad * 1e3:.2f} mrad RMS (another TCP setting?): the gauge stays nominal.")
    if validate:
        result.validation = validate_calibration(result.calibration, validate, spec=spec, tool=tool,
                                                 nominal=(ident.nominal_T_tracker_base, ident.nominal_smr_tool))
    if out is not None:
        out = Path(out)
        write_text(out, _header(result) + calibration_to_toml(result.calibration))
        result.file = out
    return result


def _header(result: CalibrateResult) -> str:
    ident = result.identification
    sel = ident.selection
    lines = [f"# {ident.calibration.source}",
             f"# points: {result.data.n_static} standstill averages"
             + (f" + {result.data.n_motion} moving samples" if result.data.n_motion else ""),
             f"# residual RMS {ident.rms_m * 1e6:.1f} um, max {ident.max_m * 1e6:.1f} um "
             f"(nominal model with its best registration: RMS {ident.nominal_rms_m * 1e6:.1f} um)",
             f"# identified ({len(sel.kept)}, condition {sel.condition:.3g}): {', '.join(sel.kept)}",
             "# held at zero (not identifiable from one reflector, see docs/evaluation.md):"]
    for name, why in sel.dropped.items():
        lines.append(f"#   {name}: {why}")
    if TIME_SHIFT in ident.values:
        lines.append(f"# tracker time shift against the encoders (what the clock alignment left): "
                     f"{ident.values[TIME_SHIFT] * 1e3:+.3f} ms +- {ident.std.get(TIME_SHIFT, float('nan')) * 1e3:.3f} ms")
    if result.gauge is not None:
        g = result.gauge
        lines.append(f"# gauge from the controller's TCP at {g.n_poses} poses (fit RMS {g.rms_position_m * 1e6:.1f} um, "
                     f"{g.rms_rotation_rad * 1e6:.1f} urad): "
                     + ", ".join(f"{k} {v:+.3g}" for k, v in g.values.items()))
    for note in result.notes:
        lines.append(f"# note: {note}")
    return "\n".join(lines) + "\n"
