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
from fusionctl.core.calibration_parameters import (MAX_BOUNDS_SCALE, REGISTRATION_NAMES, TIME_SHIFT, bound_violations,
                                                   calibration_values, format_parameter)
from fusionctl.core.identification import (MAX_CONDITION, GaugeAlignment, IdentificationResult, align_gauge,
                                           distinct_poses, identify)
from fusionctl.core.kinematics import RobotKinematics
from fusionctl.core.robot import Calibration, RobotSpec, Tool
from fusionctl.errors import ConfigError, EvaluationError, unknown_choice
from fusionctl.io.atomic import write_text
from fusionctl.io.schemas import column_family
from fusionctl.robots import calibration_to_toml, check_plausible
from fusionctl.runinputs import (NO_CALIBRATION, Q, QD, TARGET_QD, TCP_POSE, TrackedRun, column_array,
                                     has_columns, load_inputs, resolve_robot)

SMR_TRACKER = column_family("truth", "smr_tracker_{i}")
TRUE_TCP = column_family("truth", "tcp_{i}")
GAUGES = ("auto", "controller", "none")
MIN_GAUGE_POSES = 6      # distinct standstill poses the gauge (6 parameters from the controller's TCP) needs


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
    skipped: dict[str, int] = field(default_factory=dict)   # "run: reason" -> points left out

    def skipped_text(self) -> str:
        """"N points skipped: ..." (empty when none were)."""
        if not self.skipped:
            return ""
        parts = (key.split(": ", 1) for key in self.skipped)
        return (f"{sum(self.skipped.values())} points skipped: "
                + "; ".join(f"{run}: {self.skipped[f'{run}: {why}']} {why}" for run, why in parts))


POINT_WINDOW_NS = 20_000_000   # robot samples within +-20 ms of a tracker point's shots belong to it


def _static_points(inputs: TrackedRun, settle_s: float, min_dwell_s: float, skipped: dict[str, int] | None = None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Per standstill (or tracker point id): mean encoder angles, mean tracker point and,
    when the run has the controller's TCP, its mean position and rotation.

    A point export needs one tracker row per point (the usual export is one averaged row)
    and 3 robot samples within +-20 ms; a standstill 3 of each. What is left out is
    counted in ``skipped`` (reason -> number)."""
    from scipy.spatial.transform import Rotation

    from fusionctl.core.noise import standstill_segments

    robot_file = inputs.rd.aligned_stream("robot")
    t_r = inputs.robot_t
    q = column_array(inputs.robot, Q, robot_file)
    pose = column_array(inputs.robot, TCP_POSE, robot_file) if has_columns(inputs.robot, TCP_POSE) else None
    t_y, y = inputs.tracker_t, inputs.tracker_xyz
    windows: list[tuple[np.ndarray, np.ndarray]] = []   # (robot rows, tracker rows) per point
    skipped = {} if skipped is None else skipped
    min_tracker_rows = 3
    if inputs.tracker_id is not None:      # a point export: one point per id
        min_tracker_rows = 1
        ids = np.asarray([str(v) if v is not None else "" for v in inputs.tracker_id])
        ok = np.all(np.isfinite(y), axis=1) & (ids != "")
        if (~ok).any():
            skipped["tracker rows without a point id or a finite position"] = int((~ok).sum())
        for k in dict.fromkeys(ids[ok]):
            sel_y = ok & (ids == k)
            t0, t1 = t_y[sel_y].min(), t_y[sel_y].max()
            sel_r = (t_r >= t0 - POINT_WINDOW_NS) & (t_r <= t1 + POINT_WINDOW_NS)
            windows.append((sel_r, sel_y))
    else:
        tqd = column_array(inputs.robot, TARGET_QD, robot_file) if has_columns(inputs.robot, TARGET_QD) else None
        segs = standstill_segments(t_r * 1e-9, q, target_qd=tqd, min_duration_s=min_dwell_s, margin_s=0.0)
        for sg in segs:
            a, b = sg.t_start_s + settle_s, sg.t_end_s
            if b - a < 0.05:
                skipped[f"standstills shorter than {settle_s:g} s of settling + 0.05 s"] = \
                    skipped.get(f"standstills shorter than {settle_s:g} s of settling + 0.05 s", 0) + 1
                continue
            sel_r = (t_r * 1e-9 >= a) & (t_r * 1e-9 <= b)
            sel_y = (t_y * 1e-9 >= a) & (t_y * 1e-9 <= b) & np.all(np.isfinite(y), axis=1)
            windows.append((sel_r, sel_y))
    qs, ys, ps, Rs = [], [], [], []
    for sel_r, sel_y in windows:
        if sel_y.sum() < min_tracker_rows:
            why = f"points with fewer than {min_tracker_rows} valid tracker rows (beam dropouts?)"
            skipped[why] = skipped.get(why, 0) + 1
            continue
        if sel_r.sum() < 3:
            why = ("points with fewer than 3 robot samples within +-20 ms (outside the robot recording, or "
                   "clocks not aligned?)" if inputs.tracker_id is not None else "standstills with fewer than "
                   "3 robot samples")
            skipped[why] = skipped.get(why, 0) + 1
            continue
        qs.append(q[sel_r].mean(axis=0))
        ys.append(y[sel_y].mean(axis=0))
        if pose is not None:
            ps.append(pose[sel_r, :3].mean(axis=0))
            Rs.append(Rotation.from_rotvec(pose[sel_r, 3:]).mean().as_matrix())
    rpd_ok = pose is not None and len(ps) == len(qs)
    return (np.array(qs).reshape(-1, 6), np.array(ys).reshape(-1, 3),
            np.array(ps).reshape(-1, 3) if rpd_ok else None, np.array(Rs).reshape(-1, 3, 3) if rpd_ok else None)


def _motion_points(inputs: TrackedRun, rate_hz: float, lowpass_hz: float = 20.0
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Tracker samples thinned to ``rate_hz`` with the encoder angles, rates and accelerations
    (zero-phase filtered as the fk estimator's dynamic model) at their times."""
    robot_file = inputs.rd.aligned_stream("robot")
    q_all = column_array(inputs.robot, Q, robot_file)
    qd_all = column_array(inputs.robot, QD, robot_file) if has_columns(inputs.robot, QD) else None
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
                     loaded: dict[Path, TrackedRun] | None = None) -> CalibrationData:
    """The points of ``run_dirs`` to calibrate on (static averages, and moving samples if asked)."""
    qs, ys, ws, names, qds, qdds = [], [], [], [], [], []
    sq, sp, sR = [], [], []
    n_static = n_motion = 0
    skipped: dict[str, int] = {}
    for d in run_dirs:
        inputs = (loaded or {}).get(Path(d).resolve()) or load_inputs(d, calibration="none", truth=False)
        run_skipped: dict[str, int] = {}
        q, y, p_rpd, R_rpd = _static_points(inputs, settle_s, min_dwell_s, run_skipped)
        skipped.update({f"{inputs.name}: {why}": k for why, k in run_skipped.items()})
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
                           rpd_p=np.concatenate(sp) if rpd else None, rpd_R=np.concatenate(sR) if rpd else None,
                           skipped=skipped)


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
    holdout: dict[str, Any] | None = None      # the internal hold-out check (every 5th point)

    def summary(self) -> dict[str, Any]:
        return {"file": str(self.file) if self.file else None, "runs": self.data.runs,
                "n_static": self.data.n_static, "n_motion": self.data.n_motion,
                **self.identification.summary(),
                "gauge": None if self.gauge is None else {
                    "values": self.gauge.values, "rms_position_m": self.gauge.rms_position_m,
                    "rms_rotation_rad": self.gauge.rms_rotation_rad, "n_poses": self.gauge.n_poses},
                "skipped": dict(self.data.skipped), "holdout": self.holdout,
                "notes": self.notes, "validation": self.validation}


def _robot_and_tool(run_dirs: Sequence[str | Path], robot: str | Path | None,
                    loaded: dict[Path, TrackedRun]) -> tuple[RobotSpec, Tool]:
    robots = {i.info.robot for i in loaded.values()}
    tools = {i.info.tool for i in loaded.values()}
    if robot is None and len(robots) > 1:
        raise ConfigError(f"the runs name different robots ({', '.join(sorted(robots))}); choose one with --robot")
    if len(tools) > 1:
        raise ConfigError(f"the runs name different tools ({', '.join(sorted(tools))}); calibrate them separately")
    first = next(iter(loaded.values()))
    if robot is None:
        return first.spec, first.tool
    return resolve_robot(first.info, robot=robot, calibration=NO_CALIBRATION).spec, first.tool


def _stats(err: np.ndarray) -> dict[str, Any] | None:
    err = err[np.all(np.isfinite(err), axis=1)]
    return metrics.stats_to_dict(metrics.error_statistics(err)) if len(err) >= 2 else None


VALIDATE_REGISTRATION = ("reuse", "refit")
MOVED_FACTOR = 5.0        # reusing the registration this many times worse than refitting it: the tracker moved
MOVED_FLOOR_M = 50e-6


def validate_calibration(cal: Calibration, run_dirs: Sequence[str | Path], *, spec: RobotSpec, tool: Tool,
                         nominal: tuple[np.ndarray, np.ndarray] | None = None) -> list[dict[str, Any]]:
    """FK errors of ``cal`` on held-out runs (per run, Table 3 statistics in m).

    ``smr_vs_tracker``: predicted SMR (tracker frame, the calibration's registration)
    against the tracker; ``smr_vs_tracker_refit``: the same with the registration refitted
    on this run's tracker points (kinematics fixed: what the calibration predicts if the
    tracker was moved); ``tracker_moved`` when reusing the registration is more than
    ``MOVED_FACTOR`` times worse than refitting it. On simulated runs also ``smr_vs_truth``
    (against the true SMR in the tracker frame, every robot sample) and
    ``tcp_vs_truth_base`` (FK TCP against the true TCP in base). ``nominal``
    (T_tracker_base, smr_tool of the nominal model's baseline) adds the same for the
    nominal model.
    """
    from fusionctl.core.registration import rigid_fit

    if cal.T_tracker_base is None or cal.smr_tool is None:
        raise EvaluationError("the calibration has no registration; validation needs one")
    models = {"calibrated": (RobotKinematics(spec, cal, tool), cal.joint_compliance,
                             np.asarray(cal.T_tracker_base), np.asarray(cal.smr_tool))}
    if nominal is not None:
        models["nominal"] = (RobotKinematics(spec, None, tool), None, nominal[0], nominal[1])
    out = []
    for d in run_dirs:
        inputs = load_inputs(d, calibration="none", truth=True)   # validation is scoring
        robot_file = inputs.rd.aligned_stream("robot")
        q_motor = column_array(inputs.robot, Q, robot_file)
        qd = column_array(inputs.robot, QD, robot_file) if has_columns(inputs.robot, QD) else None
        t_s = (inputs.robot_t - inputs.robot_t[0]) * 1e-9
        doc: dict[str, Any] = {"run": inputs.name, "path": inputs.info.path, "feed_mm_s": inputs.info.feed_mm_s,
                               "tracker_moved": False}
        for label, (kin, comp, T, s) in models.items():
            # the link angles as the fk estimator computes them (dynamic load)
            q = elastic.link_angles(kin, t_s, q_motor, None if comp is None else np.asarray(comp), qd=qd)

            def smr_base(ql: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
                P = kin.poses(ql, "tool")
                return P[:, :3, 3] + P[:, :3, :3] @ s, P[:, :3, 3]

            def to_tracker(p: np.ndarray, T_tb: np.ndarray) -> np.ndarray:
                return p @ T_tb[:3, :3].T + T_tb[:3, 3]

            entry: dict[str, Any] = {}
            qi, valid = metrics.interpolate(inputs.robot_t, q, inputs.tracker_t)
            ok = valid & np.all(np.isfinite(inputs.tracker_xyz), axis=1)
            if ok.sum() >= 3:
                pb, _ = smr_base(qi[ok])
                entry["smr_vs_tracker"] = _stats(to_tracker(pb, T) - inputs.tracker_xyz[ok])
                T_refit = rigid_fit(pb, inputs.tracker_xyz[ok])
                entry["smr_vs_tracker_refit"] = _stats(to_tracker(pb, T_refit) - inputs.tracker_xyz[ok])
                if label == "calibrated":
                    reused = entry["smr_vs_tracker"]["3d"]["rmse_m"]
                    refit = entry["smr_vs_tracker_refit"]["3d"]["rmse_m"]
                    doc["tracker_moved"] = bool(reused > MOVED_FACTOR * max(refit, MOVED_FLOOR_M))
            if inputs.truth is not None and all(c in inputs.truth.columns for c in SMR_TRACKER):
                tt = inputs.truth["t_ns"].cast(pl.Int64).to_numpy()
                qt, vt = metrics.interpolate(inputs.robot_t, q, tt)
                pb, tcp = smr_base(qt[vt])
                entry["smr_vs_truth"] = _stats(to_tracker(pb, T) - column_array(inputs.truth, SMR_TRACKER,
                                                                          inputs.rd.truth)[vt])
                entry["tcp_vs_truth_base"] = _stats(tcp - column_array(inputs.truth, TRUE_TCP,
                                                                 inputs.rd.truth)[vt])
            doc[label] = entry
        out.append(doc)
    return out


def _rmse(entry: dict[str, Any], key: str) -> float | None:
    st = entry.get(key)
    return None if not st else st["3d"]["rmse_m"]


def _check_validation(validation: list[dict[str, Any]], mode: str, notes: list[str]) -> None:
    """Refuse (EvaluationError) a calibration worse than the nominal model on a held-out run,
    scored with the reused registration, or with the refitted one under ``mode`` "refit"
    and wherever the tracker moved (the reused registration then says nothing); loud notes."""
    worse = []
    for v in validation:
        key = "smr_vs_tracker_refit" if mode == "refit" or v["tracker_moved"] else "smr_vs_tracker"
        if v["tracker_moved"]:
            notes.append(
                f"WARNING: held-out run {v['run']}: the tracker seems to have moved since the calibration run "
                f"(SMR vs tracker {_rmse(v['calibrated'], 'smr_vs_tracker') * 1e3:.3f} mm with the calibration's "
                f"registration, {_rmse(v['calibrated'], 'smr_vs_tracker_refit') * 1e6:.1f} um with one refitted on "
                "this run); its scores with the reused registration are meaningless"
                + ("" if mode == "refit" else ": use --validate-registration refit") + ".")
        cal, nom = _rmse(v.get("calibrated", {}), key), _rmse(v.get("nominal", {}), key)
        if cal is not None and nom is not None and cal > nom:
            worse.append(f"{v['run']}: {cal * 1e6:.1f} um calibrated vs {nom * 1e6:.1f} um nominal ({key})")
    if worse:
        raise EvaluationError("the calibration is worse than the nominal model on held-out data, so it is not "
                              "written: " + "; ".join(worse) + ". Calibrate on more, and more varied, standstill "
                              "poses")


def _holdout_check(spec: RobotSpec, tool: Tool, data: CalibrationData, ident_kw: dict[str, Any],
                   every: int = 5) -> dict[str, Any] | None:
    """Refit without every ``every``-th point (standstills and moving samples alike) and compare
    the held-out points' 3-D RMS: calibrated model against the nominal baseline, both
    fitted on the rest. None when the rest is too small to fit."""
    n = len(data.q)
    held = np.zeros(n, bool)
    held[every // 2::every] = True
    train = ~held

    def part(a: np.ndarray | None, m: np.ndarray) -> np.ndarray | None:
        return None if a is None else a[m]

    try:
        ident = identify(spec, tool, data.q[train], data.y[train], weights=data.weights[train],
                         qd=part(data.qd, train), qdd=part(data.qdd, train), **ident_kw)
    except EvaluationError:
        return None
    cal = ident.calibration
    qh, yh = data.q[held], data.y[held]
    qd_h, qdd_h = part(data.qd, held), part(data.qdd, held)
    errs = {}
    for label, c, T, smr in (("calibrated", cal, np.asarray(cal.T_tracker_base), np.asarray(cal.smr_tool)),
                             ("nominal", None, ident.nominal_T_tracker_base, ident.nominal_smr_tool)):
        kin = RobotKinematics(spec, c, tool)
        comp = None if c is None or c.joint_compliance is None else np.asarray(c.joint_compliance)
        ql = qh if comp is None else elastic.deflected_angles(kin, qh, comp, qd_h, qdd_h, iterations=3)
        P = kin.poses(ql, "tool")
        pred = (P[:, :3, 3] + P[:, :3, :3] @ smr) @ T[:3, :3].T + T[:3, 3]
        errs[label] = float(np.sqrt(np.mean(np.sum((pred - yh) ** 2, axis=1))))
    return {"n_held_out": int(held.sum()), "calibrated_rms_m": errs["calibrated"], "nominal_rms_m": errs["nominal"]}


def calibrate_runs(run_dirs: Sequence[str | Path], out: str | Path | None, *, robot: str | Path | None = None,
                   fit_compliance: bool = True, motion: bool = False, tolerance: float = 1e-3,
                   settle_s: float = 0.15, min_dwell_s: float = 0.3, motion_rate_hz: float = 10.0,
                   motion_weight: float = 0.1, gauge: str = "auto",
                   validate: Sequence[str | Path] = (), validate_registration: str = "reuse",
                   bounds_scale: float = 1.0, max_condition: float = MAX_CONDITION) -> CalibrateResult:
    """Identify a calibration from ``run_dirs`` and write it to ``out`` (None: do not write).

    ``robot`` is the nominal model to calibrate (default: run.toml's). ``gauge``: what the
    tracker cannot see (base frame about and along joint 1, the transform after joint 6)
    is taken from the controller's TCP ("controller"; ``align_gauge``, at least
    ``MIN_GAUGE_POSES`` distinct standstill poses), left at the nominal ("none"), or "auto":
    from the controller when the runs record its TCP at enough poses and it agrees with the
    model to 2 mm / 10 mrad. ``validate`` are held-out runs to score the result on (never
    used in the fit), with the calibration's registration ("reuse") or one refitted on each
    (``validate_registration="refit"``, kinematics fixed; both scores are reported).
    ``bounds_scale`` widens the physical bounds (``calibration_parameters.BOUNDS``), ``max_condition``
    the conditioning accepted.

    Raises EvaluationError (nothing written) on too few poses, undetermined or implausible
    parameters, or a calibration worse than the nominal model on held-out points (every
    5th point of the data, refitted without them, and the ``validate`` runs).
    """
    if gauge not in GAUGES:
        raise unknown_choice("gauge", gauge, GAUGES)
    if validate_registration not in VALIDATE_REGISTRATION:
        raise unknown_choice("validate registration", validate_registration, VALIDATE_REGISTRATION)
    if not 1.0 <= bounds_scale <= MAX_BOUNDS_SCALE:
        raise ConfigError(f"--bounds-scale must be within 1..{MAX_BOUNDS_SCALE:g} (a calibration file holds no "
                          f"more), got {bounds_scale:g}")
    if not run_dirs:
        raise ConfigError("no run to calibrate on")
    overlap = {Path(v).resolve() for v in validate} & {Path(d).resolve() for d in run_dirs}
    if overlap:
        raise ConfigError(f"run {sorted(overlap)[0].name} is both fitted on and held out for validation")
    loaded = {Path(d).resolve(): load_inputs(d, calibration="none", truth=False) for d in run_dirs}
    spec, tool = _robot_and_tool(run_dirs, robot, loaded)
    data = calibration_data(run_dirs, settle_s=settle_s, min_dwell_s=min_dwell_s, motion=motion,
                            motion_rate_hz=motion_rate_hz, motion_weight=motion_weight, loaded=loaded)
    source = f"fusionctl {__version__} calibrate on {', '.join(data.runs)}"
    ident_kw = dict(fit_compliance=fit_compliance, tolerance=tolerance, bounds_scale=bounds_scale,
                    max_condition=max_condition)
    try:
        ident = identify(spec, tool, data.q, data.y, weights=data.weights, qd=data.qd, qdd=data.qdd,
                         source=source, **ident_kw)
    except EvaluationError as exc:
        skipped = data.skipped_text()
        raise EvaluationError(f"{exc.message} (runs {', '.join(data.runs)}: {data.n_static} standstill points"
                              + (f", {data.n_motion} moving samples" if motion else "")
                              + (f"; {skipped}" if skipped else "") + ")") from None
    result = CalibrateResult(identification=ident, data=data, calibration=ident.calibration)
    if data.skipped:
        result.notes.append(data.skipped_text() + ".")
    for name, why in ident.selection.dropped.items():
        if "fitted negative" in why:
            result.notes.append(f"{name} {why}.")
    if gauge != "none":
        n_gauge = distinct_poses(data.static_q) if data.static_q is not None else 0
        if data.rpd_p is None:
            if gauge == "controller":
                raise EvaluationError("gauge 'controller' needs the controller's TCP (actual_TCP_pose) in every "
                                      "calibration run", file=Path(run_dirs[0]))
            result.notes.append("The runs have no controller TCP: joint 1's theta/d and joint 6 stay nominal.")
        elif n_gauge < MIN_GAUGE_POSES:
            msg = (f"the gauge (joint 1's theta/d, joint 6) needs the controller's TCP at {MIN_GAUGE_POSES} distinct "
                   f"standstill poses; these runs have {n_gauge}")
            if gauge == "controller":
                raise EvaluationError(msg, file=Path(run_dirs[0]))
            result.notes.append(msg[0].upper() + msg[1:] + ": joint 1's theta/d and joint 6 stay nominal.")
        else:
            cal, info = align_gauge(spec, tool, ident.calibration, data.static_q, data.rpd_p, data.rpd_R)
            agrees = info.rms_position_m < 2e-3 and info.rms_rotation_rad < 1e-2
            if gauge == "controller" or agrees:
                result.calibration, result.gauge = cal, info
            else:
                result.notes.append(
                    f"The controller's TCP differs from the model by {info.rms_position_m * 1e3:.2f} mm / "
                    f"{info.rms_rotation_rad * 1e3:.2f} mrad RMS (another TCP setting?): the gauge stays nominal.")
    bad = bound_violations(calibration_values(result.calibration), smr_prior=np.asarray(tool.smr_tool),
                           scale=bounds_scale)
    if bad:
        raise EvaluationError("implausible calibration" + (" after the gauge alignment" if result.gauge else "")
                              + ": " + "; ".join(bad) + ". Nothing written; use --gauge none, record more "
                              f"varied poses, or widen the bounds with --bounds-scale (at most {MAX_BOUNDS_SCALE:g})")
    result.holdout = _holdout_check(spec, tool, data, ident_kw)
    if result.holdout is None:
        result.notes.append("No internal hold-out check (too few points to refit without every 5th); "
                            "validate on another run with --validate RUN.")
    elif result.holdout["calibrated_rms_m"] > result.holdout["nominal_rms_m"]:
        h = result.holdout
        raise EvaluationError(f"the calibration is worse than the nominal model on {h['n_held_out']} held-out "
                              f"points ({h['calibrated_rms_m'] * 1e6:.1f} um vs {h['nominal_rms_m'] * 1e6:.1f} um "
                              "RMS, refitted without them), so it is not written: record more, and more varied, "
                              "standstill poses")
    if validate:
        result.validation = validate_calibration(result.calibration, validate, spec=spec, tool=tool,
                                                 nominal=(ident.nominal_T_tracker_base, ident.nominal_smr_tool))
        _check_validation(result.validation, validate_registration, result.notes)
    try:   # never a file that `fusionctl run` would refuse
        check_plausible(result.calibration)
    except ConfigError as exc:
        raise EvaluationError(f"the calibration would be refused by `fusionctl run` ({exc.message}); nothing "
                              "written") from None
    if out is not None:
        out = Path(out)
        write_text(out, _header(result) + calibration_to_toml(result.calibration))
        result.file = out
    return result


def nominal_baseline_text(ident: IdentificationResult, tool: Tool | None = None) -> str:
    """What the nominal baseline is: its RMS with the registration and the SMR offset it fitted."""
    smr = "" if ident.nominal_smr_tool is None else (
        "SMR offset fitted for it: [" + ", ".join(f"{v * 1e3:.3f}" for v in ident.nominal_smr_tool) + "] mm"
        + (f", {', '.join(ident.nominal_smr_held)} held at the tool file's" if ident.nominal_smr_held else "")
        + (" (tool file: [" + ", ".join(f"{v * 1e3:.3f}" for v in tool.smr_tool) + "] mm)" if tool else ""))
    return (f"nominal model with its registration and SMR offset fitted: RMS {ident.nominal_rms_m * 1e6:.1f} um"
            + (f"; {smr}" if smr else ""))


def fitted_parameters(ident: IdentificationResult) -> list[str]:
    """The fitted set, one ``name value +- std unit`` each (the registration's six left out)."""
    return [format_parameter(nm, ident.values[nm], ident.std.get(nm)) for nm in ident.selection.kept
            if nm not in REGISTRATION_NAMES and nm in ident.values]


def _header(result: CalibrateResult) -> str:
    ident = result.identification
    sel = ident.selection
    lines = [f"# {ident.calibration.source}",
             f"# points: {result.data.n_static} standstill averages ({ident.n_poses} distinct poses)"
             + (f" + {result.data.n_motion} moving samples" if result.data.n_motion else ""),
             f"# residual RMS {ident.rms_m * 1e6:.1f} um, max {ident.max_m * 1e6:.1f} um "
             f"({nominal_baseline_text(ident)})",
             f"# identified ({len(sel.kept)}, condition {sel.condition:.3g}): {', '.join(sel.kept)}",
             *(f"#   {line}" for line in fitted_parameters(ident)),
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
    if result.holdout is not None:
        h = result.holdout
        lines.append(f"# hold-out check ({h['n_held_out']} points refitted without): RMS "
                     f"{h['calibrated_rms_m'] * 1e6:.1f} um calibrated, {h['nominal_rms_m'] * 1e6:.1f} um nominal")
    for note in result.notes:
        lines.append(f"# note: {note}")
    return "\n".join(lines) + "\n"
