"""Registration of the laser tracker to the robot base, and its cache.

The registration (``T_tracker_base`` and the SMR offset, ``fusionctl.core.registration``)
is fitted on tracker points paired with the TCP pose of a reference source (``rpd``: the
controller's TCP, ``fk``: FK of the encoder angles with the run's model and calibration,
``truth``: simulated runs, for scoring only). Modes: ``calibration-run`` (fitted on the
campaign's calibration run, or on the run/file given), ``leave-one-out`` (fitted on the
other repetitions of the same path and feed), ``self`` (fitted on the scored run: allowed,
flagged optimistic). A registration whose ``fitted_on`` contains the scored run is always
flagged optimistic. A calibration run's fit is cached in its
``evaluation/registration-fit-<source>.json``, keyed by the SHA-256 of its inputs.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
from scipy.spatial.transform import Rotation

from fusionctl import __version__
from fusionctl.core import elastic, metrics
from fusionctl.core.kinematics import RobotKinematics
from fusionctl.core.noise import Segment, pooled_sigma, standstill_segments
from fusionctl.core.registration import Registration, fit_registration
from fusionctl.core.robot import Calibration, RobotSpec
from fusionctl.errors import ConfigError, EvaluationError, FusionError, unknown_choice
from fusionctl.io.atomic import write_text
from fusionctl.io.digest import update_with_file
from fusionctl.io.schemas import column_family
from fusionctl.robots import load_calibration
from fusionctl.rundir import RunDir, RunInfo, read_run_toml
from fusionctl.runinputs import (
    NO_CALIBRATION, QD, TARGET_QD, TCP_POSE, Q, TrackedRun, calibration_file, column_array, has_columns,
    load_calibration_for, load_inputs,
)

MODES = ("calibration-run", "leave-one-out", "self")
SOURCES = ("rpd", "fk", "truth")
MIN_STATIC_POINTS = 6
FIT_CACHE = "registration-fit-{source}.json"
FIT_VERSION = 2   # bump when the fit changes: cached calibration-run fits are then refitted
# Truth table columns (schemas/truth.toml), read for source 'truth' only.
TRUE_Q = column_family("truth", "q_{i}")
TRUE_TCP = column_family("truth", "tcp_{i}")
_DELTAS = ("delta_theta", "delta_a", "delta_d", "delta_alpha")


# --- the registration result ------------------------------------------------------------

@dataclass(frozen=True)
class RegistrationFit:
    """A registration together with where it comes from (registration.json)."""

    registration: Registration
    mode: str
    fitted_on: tuple[str, ...]
    source: str
    optimistic: bool = False
    static_points: bool = False
    notes: tuple[str, ...] = ()
    noise_rms_m: float | None = None     # the residual RMS the tracker's own noise explains
    # where the registration comes from: {"kind": "file" | "run" | "given" | "campaign-calibration-run"
    # | "campaign-repetitions" | "siblings" | "self", "path": file or run folder, "campaign_root": ...}
    provenance: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        doc = self.registration.to_dict()
        doc.update({"mode": self.mode, "fitted_on": list(self.fitted_on), "source": self.source,
                    "optimistic": bool(self.optimistic), "static_points": bool(self.static_points),
                    "noise_rms_m": self.noise_rms_m, "provenance": dict(self.provenance)})
        doc["notes"] = list(self.registration.notes) + list(self.notes)
        return doc

    @classmethod
    def from_dict(cls, doc: dict[str, Any], *, file: Path | None = None) -> RegistrationFit:
        try:
            reg = Registration.from_dict(doc)
        except (KeyError, TypeError, ValueError) as exc:
            raise EvaluationError(f"not a registration file ({exc})", file=file) from None
        mode = doc.get("mode", "calibration-run")
        if mode not in MODES:
            raise unknown_choice("registration mode", str(mode), MODES, error=EvaluationError, file=file, key="mode")
        return cls(registration=replace(reg, notes=()), mode=mode, fitted_on=tuple(doc.get("fitted_on", ())),
                   source=str(doc.get("source", "rpd")), optimistic=bool(doc.get("optimistic", False)),
                   static_points=bool(doc.get("static_points", False)), notes=tuple(doc.get("notes", ())),
                   noise_rms_m=doc.get("noise_rms_m"))

    def summary(self) -> dict[str, Any]:
        """The registration part of metrics.json."""
        r = self.registration
        return {"mode": self.mode, "fitted_on": list(self.fitted_on), "source": self.source,
                "rms_m": r.rms_m, "max_m": r.max_m, "n_points": r.n_points, "fixed": list(r.fixed),
                "optimistic": bool(self.optimistic), "static_points": self.static_points,
                "noise_rms_m": self.noise_rms_m, "provenance": dict(self.provenance),
                "notes": list(self.registration.notes) + list(self.notes)}


# --- reference source: TCP pose in base at any time ---------------------------------------------

@dataclass
class SourcePoses:
    """The TCP pose of a reference source, interpolated on demand (reference clock)."""

    name: str
    t_ns: np.ndarray
    p: np.ndarray | None          # (N, 3) when positions are interpolated directly (rpd)
    R: np.ndarray | None          # (N, 3, 3)
    q: np.ndarray | None          # (N, 6) when poses come from FK of interpolated angles
    kin: RobotKinematics | None = None
    truth_p: np.ndarray | None = None

    def at(self, t_query_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(p (M, 3), R (M, 3, 3), valid (M,)) at the query times; NaN where invalid."""
        tq = np.asarray(t_query_ns, dtype=np.int64)
        if self.q is not None:
            qi, valid = metrics.interpolate(self.t_ns, self.q, tq)
            p = np.full((len(tq), 3), np.nan)
            R = np.full((len(tq), 3, 3), np.nan)
            if valid.any():
                T = self.kin.poses(qi[valid], "tool")
                p[valid], R[valid] = T[:, :3, 3], T[:, :3, :3]
            if self.truth_p is not None:  # truth: positions as recorded, orientation by FK
                p, v2 = metrics.interpolate(self.t_ns, self.truth_p, tq)
                valid &= v2
            return p, R, valid
        p, valid = metrics.interpolate(self.t_ns, self.p, tq)
        R, v2 = metrics.interpolate_rotations(self.t_ns, self.R, tq)
        return p, R, valid & v2


def source_poses(inputs: TrackedRun, source: str) -> SourcePoses:
    """The reference source ``rpd`` (controller TCP), ``fk`` (FK of actual_q with the run's
    model and calibration, deflection-corrected when the calibration has a compliance) or
    ``truth`` (simulated runs: true TCP, orientation from FK of the true link angles)."""
    robot_file = inputs.rd.aligned_stream("robot")
    t = inputs.robot_t
    if source == "rpd":
        if not has_columns(inputs.robot, TCP_POSE):
            raise EvaluationError("has no actual_TCP_pose columns for source 'rpd'; use --source fk",
                                  file=robot_file)
        pose = column_array(inputs.robot, TCP_POSE, robot_file)
        ok = np.all(np.isfinite(pose), axis=1)
        R = np.full((len(pose), 3, 3), np.nan)
        R[ok] = Rotation.from_rotvec(pose[ok, 3:]).as_matrix()
        return SourcePoses("rpd", t, pose[:, :3], R, None)
    if source == "fk":
        q = column_array(inputs.robot, Q, robot_file)
        comp = inputs.calibration.joint_compliance if inputs.calibration is not None else None
        if comp is not None:   # the link angles of the fk estimator's default (dynamic) model
            qd = column_array(inputs.robot, QD, robot_file) if has_columns(inputs.robot, QD) else None
            q = elastic.link_angles(inputs.kinematics, (t - t[0]) * 1e-9, q, np.asarray(comp), qd=qd)
        return SourcePoses("fk", t, None, None, q, kin=inputs.kinematics)
    if source == "truth":
        if inputs.truth is None:
            raise EvaluationError("source 'truth' needs truth.parquet (simulated runs only)", file=inputs.rd.truth)
        tt = inputs.truth["t_ns"].cast(pl.Int64).to_numpy()
        q = column_array(inputs.truth, TRUE_Q, inputs.rd.truth)
        tcp = column_array(inputs.truth, TRUE_TCP, inputs.rd.truth)
        true_cal = _true_calibration(inputs)
        tool = inputs.tool
        T_ft = (inputs.truth_meta.get("tool") or {}).get("T_flange_tool")
        if T_ft is not None:   # the true sensing unit's TCP mounting, not its description
            tool = replace(tool, T_flange_tool=np.asarray(T_ft, float))
        kin = RobotKinematics(inputs.spec, true_cal, tool)
        return SourcePoses("truth", tt, None, None, q, kin=kin, truth_p=tcp)
    raise unknown_choice("registration source", source, SOURCES)


def _true_calibration(inputs: TrackedRun) -> Calibration | None:
    """The simulated robot's true DH deltas (link angles are the truth's, so no compliance)."""
    # Read from the truth table's metadata (what the simulator wrote beside truth.parquet's
    # columns), not through fusionctl.sim: scoring depends on the truth file, not the simulator.
    true = inputs.truth_meta.get("true_calibration")
    if not isinstance(true, dict):
        return None
    return Calibration(robot=inputs.spec.name, source="simulator truth",
                       **{k: tuple(float(v) for v in true[k]) for k in _DELTAS})


# --- registration data and fits --------------------------------------------------------------

def robot_standstills(inputs: TrackedRun, *, settle_s: float = 0.15, min_dwell_s: float = 0.3) -> list[Segment]:
    """Dwells of the robot (reference clock, s): commanded at rest (target_qd = 0 when
    recorded, else measured speed ~ 0) for ``min_dwell_s``, the first ``settle_s`` cut."""
    file = inputs.rd.aligned_stream("robot")
    t = inputs.robot_t * 1e-9
    q = column_array(inputs.robot, Q, file)
    tqd = column_array(inputs.robot, TARGET_QD, file) if has_columns(inputs.robot, TARGET_QD) else None
    segs = standstill_segments(t, q, target_qd=tqd, min_duration_s=min_dwell_s, margin_s=0.0)
    return [Segment(s.t_start_s + settle_s, s.t_end_s) for s in segs if s.t_end_s - s.t_start_s > settle_s + 0.05]


@dataclass
class RegistrationData:
    """Registration pairs of one run; ``noise_rms_m`` is the 3-D residual RMS that the
    tracker's noise alone gives for them (from its scatter at standstill), or None."""

    p: np.ndarray
    R: np.ndarray
    y: np.ndarray
    static: bool
    n_segments: int = 0
    noise_rms_m: float | None = None


def tracker_noise(inputs: TrackedRun, segments: Sequence[Segment]) -> tuple[float | None, float]:
    """(per-axis standard deviation of the tracker at standstill (m), mean samples per standstill)."""
    if not segments:
        return None, 0.0
    est = pooled_sigma(inputs.tracker_t * 1e-9, inputs.tracker_xyz, segments)
    if not np.all(np.isfinite(est.sigma)) or est.n_segments == 0:
        return None, 0.0
    return float(np.sqrt(np.mean(est.sigma**2))), est.n_samples / max(est.n_segments, 1)


def registration_data(inputs: TrackedRun, source: str, *, static: bool | None = None) -> RegistrationData:
    """Pairs (source TCP pose, tracker point) of one run.

    ``static``: True averages the tracker and the source over each standstill (repeated
    measurements of one pose; robust to residual clock offsets and servo lag), False
    uses every tracker sample, None chooses static when the run has enough standstills.
    Point exports (a ``point_id`` column) are averaged per point.
    """
    src = source_poses(inputs, source)
    t, y = inputs.tracker_t, inputs.tracker_xyz
    if inputs.tracker_id is not None:
        ids = inputs.tracker_id
        finite = np.all(np.isfinite(y), axis=1) & np.array([v is not None for v in ids])
        keys = np.asarray([str(v) for v in ids[finite]])
        uniq, first = np.unique(keys, return_index=True)
        order = uniq[np.argsort(first)]
        pts, times = [], []
        for k in order:
            sel = keys == k
            pts.append(y[finite][sel].mean(axis=0))
            times.append(int(np.median(t[finite][sel])))
        y_avg, t_avg = np.array(pts), np.array(times, dtype=np.int64)
        p, R, valid = src.at(t_avg)
        return RegistrationData(p[valid], R[valid], y_avg[valid], static=True, n_segments=int(valid.sum()))
    segs = robot_standstills(inputs) if static in (None, True) else []
    if static is True or (static is None and len(segs) >= MIN_STATIC_POINTS):
        ps, Rs, ys = [], [], []
        for seg in segs:
            sel = (t * 1e-9 >= seg.t_start_s) & (t * 1e-9 <= seg.t_end_s) & np.all(np.isfinite(y), axis=1)
            if sel.sum() < 3:
                continue
            p, R, valid = src.at(t[sel])
            if valid.sum() < 3:
                continue
            ps.append(p[valid].mean(axis=0))
            Rs.append(Rotation.from_matrix(R[valid]).mean().as_matrix())
            ys.append(y[sel][valid].mean(axis=0))
        sigma, m = tracker_noise(inputs, segs)
        if len(ps) >= MIN_STATIC_POINTS or static is True:
            if not ps:
                return RegistrationData(np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros((0, 3)), True, 0)
            return RegistrationData(np.array(ps), np.array(Rs), np.array(ys), static=True, n_segments=len(ps),
                                    noise_rms_m=None if sigma is None else sigma * np.sqrt(3.0 / max(m, 1.0)))
    else:
        sigma, _ = tracker_noise(inputs, robot_standstills(inputs))
    p, R, valid = src.at(t)
    ok = valid & np.all(np.isfinite(y), axis=1)
    return RegistrationData(p[ok], R[ok], y[ok], static=False,
                            noise_rms_m=None if sigma is None else sigma * np.sqrt(3.0))


def _inputs_digest(inputs: TrackedRun, source: str, static: bool | None) -> str:
    h = hashlib.sha256()
    files = [inputs.rd.aligned_stream("robot"), inputs.rd.aligned_stream("tracker")]
    if source == "fk" and inputs.calibration_file is not None:
        files.append(inputs.calibration_file)
    if source == "truth":
        files.append(inputs.rd.truth)
    for f in files:
        update_with_file(h, f)
    h.update(f"{source}|{static}|{__version__}|{FIT_VERSION}|{inputs.info.tool}|{inputs.info.robot}".encode())
    return h.hexdigest()


def fit_registration_runs(run_dirs: Sequence[str | Path], *, source: str = "rpd", static: bool | None = None,
                          mode: str = "calibration-run", calibration: str | Path | None = None,
                          loaded: dict[Path, TrackedRun] | None = None,
                          robust: tuple[str, float] | None = None) -> RegistrationFit:
    """Fit ``T_tracker_base`` and the SMR offset on one or more runs (their data pooled).
    ``robust`` = (loss, scale m) of ``scipy.optimize.least_squares`` (None: the default
    soft-L1 at 0.1 mm, ``fit_registration``'s).

    Raises EvaluationError for too few tracker points or degenerate data.
    """
    if source not in SOURCES:
        raise unknown_choice("registration source", source, SOURCES)
    if not run_dirs:
        raise ConfigError("no run to fit the registration on")
    parts, names, statics = [], [], []
    tool = None
    for d in run_dirs:
        d = Path(d)
        inputs = (loaded or {}).get(d.resolve()) or load_inputs(d, calibration=calibration,
                                                                truth=source == "truth")
        tool = tool or inputs.tool
        data = registration_data(inputs, source, static=static)
        parts.append(data)
        names.append(inputs.name)
        statics.append(data.static)
    p = np.concatenate([x.p for x in parts])
    R = np.concatenate([x.R for x in parts])
    y = np.concatenate([x.y for x in parts])
    where = ", ".join(names)
    try:
        reg = fit_registration(p, R, y, smr_prior=np.asarray(tool.smr_tool),
                               **({"loss": robust[0], "f_scale_m": robust[1]} if robust else {}))
    except EvaluationError as exc:
        raise EvaluationError(f"{exc.message} (fitting on {where})") from None
    notes = []
    if robust:
        notes.append(f"Robust loss {robust[0]} with scale {robust[1] * 1e3:g} mm: {reg.n_outliers} of "
                     f"{reg.n_points} points are outliers (residual above median + 5 MAD).")
    noise = [x.noise_rms_m for x in parts if x.noise_rms_m is not None]
    noise_rms = float(np.sqrt(np.mean(np.square(noise)))) if noise else None
    if noise_rms is not None and reg.rms_m > 3 * noise_rms:
        notes.append(f"The residual RMS ({reg.rms_m * 1e6:.1f} um) is {reg.rms_m / noise_rms:.0f} times what the "
                     f"tracker's noise explains ({noise_rms * 1e6:.1f} um): the errors of the reference source "
                     f"'{source}' itself (its kinematic model, elastic deflection) are partly absorbed into the "
                     "registration, and scores against the tracker inherit them. A calibrated model "
                     "(--registration-from CALIBRATION.toml) fits the tracker to its noise.")
    return RegistrationFit(registration=reg, mode=mode, fitted_on=tuple(names), source=source,
                           optimistic=(mode == "self"), static_points=all(statics), notes=tuple(notes),
                           noise_rms_m=noise_rms)


def fit_registration_file(run_dirs: Sequence[str | Path], out: str | Path, *, source: str = "rpd",
                          static: bool | None = None) -> RegistrationFit:
    """Fit on ``run_dirs`` (a campaign's calibration runs) and write registration.json to ``out``."""
    fit = fit_registration_runs(run_dirs, source=source, static=static, mode="calibration-run")
    write_text(Path(out), json.dumps(fit.to_dict(), indent=2) + "\n")
    return fit


def read_registration(path: str | Path, spec: RobotSpec | None = None) -> RegistrationFit:
    """A registration.json, or a calibration TOML with a [registration] table."""
    path = Path(path)
    if path.suffix == ".toml":
        cal = load_calibration_for(path, spec) if spec is not None else load_calibration(path)
        if cal.T_tracker_base is None:
            raise EvaluationError("calibration file has no [registration] table", file=path, key="registration")
        reg = Registration(T_tracker_base=np.asarray(cal.T_tracker_base, float),
                           smr_tool=np.asarray(cal.smr_tool, float), rms_m=float("nan"), max_m=float("nan"),
                           n_points=0)
        # `fusionctl calibrate` records the runs it fitted on in the file's source line.
        m = re.search(r"calibrate on (.+)$", cal.source or "")
        fitted_on = tuple(n.strip() for n in m.group(1).split(",")) if m else (path.name,)
        return RegistrationFit(registration=reg, mode="calibration-run", fitted_on=fitted_on, source="fk",
                               notes=(f"Registration taken from the calibration file {path.name} "
                                      "(fitted together with the kinematic calibration).",))
    if not path.is_file():
        raise EvaluationError("registration file not found", file=path)
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise EvaluationError(f"invalid JSON: {exc.msg}", file=path, line=exc.lineno) from None
    if not isinstance(doc, dict):
        raise EvaluationError("expected a JSON object", file=path)
    return RegistrationFit.from_dict(doc, file=path)


def campaign_runs(run_dir: Path) -> list[Path]:
    """Run directories beside ``run_dir`` (its parent's children, and one level below)."""
    return runs_under(run_dir.resolve().parent)


def runs_under(root: Path) -> list[Path]:
    """Run directories (with run.toml) among ``root``'s children, and one level below."""
    out = []
    for p in sorted(root.iterdir()):
        if p.is_dir() and (p / "run.toml").is_file():
            out.append(p)
        elif p.is_dir():
            out += [c for c in sorted(p.iterdir()) if c.is_dir() and (c / "run.toml").is_file()]
    return out


CAMPAIGN_MARKER = "campaign.json"


def campaign_root(run_dir: Path) -> Path | None:
    """The campaign root ``run_dir`` belongs to: its parent (or grandparent) holding a
    campaign.json (written by ``fusionctl simulate`` and ``fusionctl campaign``); None outside one."""
    here = Path(run_dir).resolve()
    for p in (here.parent, here.parent.parent):
        if (p / CAMPAIGN_MARKER).is_file():
            return p
    return None


def _rel(path: str | Path, run_dir: Path) -> str:
    """``path`` relative to ``run_dir`` (POSIX): provenance that does not depend on where the root is."""
    return Path(os.path.relpath(Path(path).resolve(), Path(run_dir).resolve())).as_posix()


def _same_calibration(a: Path | None, b: Path | None) -> bool:
    return (a is None and b is None) or (a is not None and b is not None and a.resolve() == b.resolve())


def comparable_runs(run_dir: Path, info: RunInfo) -> tuple[list[tuple[Path, RunInfo]], list[str]]:
    """The other runs of ``run_dir``'s campaign root that may lend it a registration: same
    robot, tool and calibration, and ingested; with a note for each run left out and why.
    Outside a campaign root: none."""
    root = campaign_root(run_dir)
    if root is None:
        return [], []
    out, skipped = [], []
    for p in runs_under(root):
        if p.resolve() == Path(run_dir).resolve():
            continue
        try:
            o = _run_info(p)
        except FusionError as exc:
            skipped.append(f"{p.name}: unreadable run.toml ({exc})")
            continue
        differs = [k for k, same in (("robot", o.robot == info.robot), ("tool", o.tool == info.tool),
                                     ("calibration", _same_calibration(o.calibration, info.calibration)))
                   if not same]
        if differs:
            skipped.append(f"{p.name}: another {' and '.join(differs)}")
            continue
        rd = RunDir(p)
        if not (rd.aligned_stream("robot").is_file() and rd.aligned_stream("tracker").is_file()):
            skipped.append(f"{p.name}: not ingested")
            continue
        out.append((p, o))
    return out, skipped


# Every scored run of a campaign asks a worker for the same calibration-run fit and run.toml
# files: kept in the process while the files they come from keep their (size, mtime, inode).
_RUN_INFOS: dict[Path, tuple[tuple, RunInfo]] = {}
_FITS: dict[tuple, RegistrationFit] = {}


def _file_state(path: Path) -> tuple | None:
    try:
        st = path.stat()
    except OSError:
        return None
    return str(path.resolve()), st.st_size, st.st_mtime_ns, st.st_ino


def _run_info(run_dir: Path) -> RunInfo:
    """``read_run_toml(run_dir)``, remembered while run.toml is unchanged (errors are not)."""
    state = _file_state(run_dir / "run.toml")
    hit = _RUN_INFOS.get(run_dir)
    if state is not None and hit is not None and hit[0] == state:
        return hit[1]
    info = read_run_toml(run_dir)
    if state is not None:
        _RUN_INFOS[run_dir] = (state, info)
    return info


def _calibration_run_fit(cal_run: Path, source: str, calibration: str | Path | None,
                         robust: tuple[str, float] | None = None, cache_tag: str = "") -> RegistrationFit:
    """The calibration run's fit, reused from <cal_run>/evaluation/ when its inputs are unchanged
    (and in this process, without reading them again, while none of their files changed)."""
    rd = RunDir(cal_run)
    cache = rd.evaluation / FIT_CACHE.format(source=source + cache_tag)
    cal_file = calibration_file(_run_info(cal_run), calibration)
    files = [rd.root / "run.toml", rd.aligned_stream("robot"), rd.aligned_stream("tracker"), cache,
             *([cal_file] if cal_file is not None else []), *([rd.truth] if source == "truth" else [])]
    states = tuple(_file_state(f) for f in files)
    memo = (str(rd.root.resolve()), source, str(calibration), robust, cache_tag, states)
    if None not in states and memo in _FITS:
        return _FITS[memo]
    inputs = load_inputs(cal_run, calibration=calibration, truth=source == "truth")
    digest = _inputs_digest(inputs, source if robust is None else f"{source}|{robust[0]}|{robust[1]!r}", None)
    if cache.is_file():
        try:
            doc = json.loads(cache.read_text())
            if doc.get("inputs_sha256") == digest:
                fit = RegistrationFit.from_dict(doc, file=cache)
                if len(_FITS) >= 16:           # fits of files since changed
                    _FITS.clear()
                _FITS[memo] = fit
                return fit
        except (json.JSONDecodeError, EvaluationError):
            pass
    fit = fit_registration_runs([cal_run], source=source, mode="calibration-run", calibration=calibration,
                                loaded={cal_run.resolve(): inputs}, robust=robust)
    doc = fit.to_dict()
    doc["inputs_sha256"] = digest
    write_text(cache, json.dumps(doc, indent=2) + "\n")
    return fit


def resolve_registration(run_dir: Path, inputs: TrackedRun, *, mode: str | None, registration: Any,
                         source: str, siblings: Sequence[Path] | None,
                         calibration: str | Path | None, robust: tuple[str, float] | None = None) -> RegistrationFit:
    """The registration to score ``run_dir`` with, following ``mode`` (None: the default);
    ``robust`` as ``fit_registration_runs``'s, for the fits made here."""
    if mode is not None and mode not in MODES:
        raise unknown_choice("registration mode", mode, MODES)
    if registration is not None and mode in ("self", "leave-one-out"):
        raise ConfigError(f"a registration was given, which contradicts mode '{mode}'", key="mode")
    if isinstance(registration, RegistrationFit):
        fit = registration
        if not fit.provenance:
            fit = replace(fit, provenance={"kind": "given"})
    elif isinstance(registration, Registration):
        fit = RegistrationFit(registration=registration, mode=mode or "calibration-run", fitted_on=(), source=source,
                              provenance={"kind": "given"})
    elif registration is not None:
        path = Path(registration)
        if path.is_dir():
            fit = fit_registration_runs([path], source=source, mode="calibration-run", calibration=calibration,
                                        robust=robust)
            fit = replace(fit, provenance={"kind": "run", "path": _rel(path, run_dir)})
        else:
            fit = replace(read_registration(path, inputs.spec), provenance={"kind": "file", "path": _rel(path, run_dir)})
    else:
        self_note = ""
        # Only runs of the same campaign root with the same robot, tool and calibration lend
        # their data; anything else is the run itself (flagged optimistic) or what the user names.
        comparable, skipped = comparable_runs(run_dir, inputs.info) if siblings is None else ([], [])
        root = campaign_root(run_dir)
        cal_runs = [p for p, o in comparable if o.path == "calibration"]
        reps = [p for p, o in comparable if o.path == inputs.info.path and o.feed_mm_s == inputs.info.feed_mm_s
                and o.path != "calibration"]
        left_out = ("; left out: " + "; ".join(skipped)) if skipped else ""
        if mode is None:
            if cal_runs and inputs.info.path != "calibration":
                mode = "calibration-run"
            elif siblings or reps:
                mode = "leave-one-out"
            else:
                mode = "self"
                why = ("this run is not inside a campaign root (a folder with campaign.json)" if root is None else
                       "its campaign root has no calibration run or repetition with the same robot, tool and "
                       "calibration" + left_out)
                self_note = (f"Registration fitted on the run itself (scores optimistic): {why}. Name one with "
                             "--registration-from RUN|FILE.")
        if mode == "calibration-run":
            if not cal_runs:
                raise EvaluationError("mode 'calibration-run' needs a calibration run in this run's campaign root "
                                      "(a folder with campaign.json) with the same robot, tool and calibration"
                                      + left_out + "; or name one with --registration-from RUN", file=run_dir)
            fit = _calibration_run_fit(cal_runs[0], source, calibration, robust)
            fit = replace(fit, provenance={"kind": "campaign-calibration-run", "path": _rel(cal_runs[0], run_dir),
                                           "campaign_root": _rel(root, run_dir)})
        elif mode == "leave-one-out":
            others = list(siblings) if siblings is not None else reps
            others = [Path(o) for o in others if Path(o).resolve() != run_dir.resolve()]
            if not others:
                raise EvaluationError("mode 'leave-one-out' needs other repetitions of the same path and feed in "
                                      "this run's campaign root, with the same robot, tool and calibration"
                                      + left_out, file=run_dir)
            fit = fit_registration_runs(others, source=source, mode="leave-one-out", calibration=calibration,
                                        robust=robust)
            fit = replace(fit, provenance={"kind": "siblings" if siblings is not None else "campaign-repetitions",
                                           "path": sorted(_rel(o, run_dir) for o in others),
                                           "campaign_root": None if root is None else _rel(root, run_dir)})
        else:
            fit = fit_registration_runs([run_dir], source=source, mode="self", calibration=calibration,
                                        loaded={run_dir.resolve(): inputs}, robust=robust)
            fit = replace(fit, provenance={"kind": "self", "path": "."},
                          notes=fit.notes + ((self_note,) if self_note else ()))
        if skipped and fit.mode != "self":
            fit = replace(fit, notes=fit.notes + ("Runs of the campaign root not used for the registration: "
                                                  + "; ".join(skipped) + ".",))
    if mode is not None and fit.mode != mode:
        fit = replace(fit, mode=mode)
    if inputs.name in fit.fitted_on and not fit.optimistic:
        fit = replace(fit, optimistic=True, notes=fit.notes + (
            "The registration was fitted on data that includes this run: its scores are optimistic.",))
    if fit.mode == "self" and not fit.optimistic:
        fit = replace(fit, optimistic=True)
    return fit


def nominal_inputs(inputs: TrackedRun) -> TrackedRun:
    """``inputs`` with the nominal model (calibration "none"), its tables shared, not read again;
    no truth (the nominal registration never uses it). ConfigError when that model cannot be
    resolved (as ``load_inputs`` raises)."""
    context = replace(inputs.run, calibration=NO_CALIBRATION)
    _ = context.model
    return TrackedRun(run=context, robot=inputs.robot, tracker_t=inputs.tracker_t, tracker_xyz=inputs.tracker_xyz,
                      tracker_id=inputs.tracker_id)


def nominal_registration(run_dir: Path, inputs: TrackedRun,
                         fit: RegistrationFit) -> tuple[RegistrationFit | None, np.ndarray | None]:
    """A second registration independent of any calibration: fitted with FK of the nominal
    model at the calibration run's dwells, and the tracker's TCP in base through it (NaN where
    unusable). (None, None) when there is no calibration run, when the scored run is the
    calibration run, or when that fit fails (a warning on stderr says why)."""
    if inputs.info.path == "calibration":
        return None, None
    comparable, _ = comparable_runs(run_dir, inputs.info)   # the default registration's policy
    cal_run = next((p for p, o in comparable if o.path == "calibration"), None)
    if cal_run is None:
        return None, None
    try:
        alt = _calibration_run_fit(cal_run, "fk", "none", cache_tag="-nominal")
        _, R, valid = source_poses(nominal_inputs(inputs), "fk").at(inputs.tracker_t)
    except FusionError as exc:
        print(f"warning: {inputs.name}: no nominal-model registration ({exc})", file=sys.stderr)
        return None, None
    ok = np.all(np.isfinite(inputs.tracker_xyz), axis=1) & valid
    ref = np.full((len(inputs.tracker_t), 3), np.nan)
    ref[ok] = alt.registration.tracker_to_tcp(inputs.tracker_xyz[ok], R[ok])
    return alt, ref
