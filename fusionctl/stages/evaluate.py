"""The evaluate stage: register the tracker, score every estimate, write evaluation/.

    evaluation/registration.json   the registration used (docs/architecture.md)
    evaluation/metrics.json        Table 3 statistics per estimator and axis, against the
                                   tracker (and truth for simulated runs), ISO 9283
    evaluation/reference.parquet   the tracker's TCP in base at the tracker's times (what
                                   was scored against; null where it could not be mapped)

The comparison happens in the robot ``base`` frame (paper section 3.2): tracker point
``y`` (SMR, tracker frame) becomes the TCP ``p = T_base_tracker y - R_base_tool smr_tool``
with the tool orientation of the reference source at the tracker's time (see
``fusionctl.core.registration``). Estimates are interpolated to the tracker timestamps
(``fusionctl.core.metrics``).

The registration (modes, sources, cache) is ``fusionctl.stages.registration``; the scoring
is ``score_run`` (pure: reads the estimates and, for simulated runs, the truth through
``RunDir(run).truth``; writes nothing); the campaign summary over evaluated runs is
``fusionctl.report.aggregate.summarize_campaign``.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from fusionctl import __version__
from fusionctl.core import metrics
from fusionctl.errors import EvaluationError, FusionError, unknown_choice
from fusionctl.io.atomic import write_text
from fusionctl.io.outputs import check_output
from fusionctl.io.parquet import read_table, write_table
from fusionctl.io.schemas import column_family
from fusionctl.jsonsafe import json_safe
from fusionctl.report.aggregate import iso_characteristics, summarize_campaign
from fusionctl.rundir import RunDir
from fusionctl.runinputs import TARGET_Q, TARGET_TCP, XYZ, TrackedRun, column_array, has_columns, load_inputs
from fusionctl.stages.registration import (
    MODES, SOURCES, RegistrationFit, nominal_registration, resolve_registration, source_poses,
)

__all__ = ["MODES", "SOURCES", "EstimatorScore", "RunMetrics", "TrackerReference", "campaign_summary", "commanded_path", "evaluate_run",
           "score_run", "tracker_reference", "write_summary"]

MIN_TRACKER_POINTS = 10
TRUE_TCP = column_family("truth", "tcp_{i}")
TRUE_CMD = column_family("truth", "cmd_{i}")


# --- commanded path --------------------------------------------------------------------------

def commanded_path(inputs: TrackedRun) -> tuple[np.ndarray, np.ndarray, str] | None:
    """The commanded TCP path (t_ns, xyz in base, what it is): the controller's
    target_TCP_pose when recorded, else FK of target_q with the run's model, else the
    simulator's cmd_x..z; None when the run has none of them."""
    file = inputs.rd.aligned_stream("robot")
    t = inputs.robot_t
    if has_columns(inputs.robot, TARGET_TCP):
        return t, column_array(inputs.robot, TARGET_TCP, file), "target_TCP_pose"
    if has_columns(inputs.robot, TARGET_Q):
        q = column_array(inputs.robot, TARGET_Q, file)
        ok = np.all(np.isfinite(q), axis=1)
        return t[ok], inputs.kinematics.positions(q[ok], "tool"), "FK(target_q)"
    if inputs.truth is not None and all(c in inputs.truth.columns for c in TRUE_CMD):
        return (inputs.truth["t_ns"].cast(pl.Int64).to_numpy(),
                column_array(inputs.truth, TRUE_CMD, inputs.rd.truth), "truth cmd")
    return None


# --- scoring -----------------------------------------------------------------------------------

@dataclass(frozen=True)
class EstimatorScore:
    """One estimator's scores in metrics.json (errors in m, estimate - reference)."""

    label: str
    axes: dict[str, Any]                          # against the tracker
    association: dict[str, Any]
    iso9283: dict[str, Any] | None
    truth: dict[str, Any] | None = None           # simulated runs: against the truth
    truth_association: dict[str, Any] | None = None
    axes_nominal_registration: dict[str, Any] | None = None

    def to_dict(self) -> dict[str, Any]:
        doc: dict[str, Any] = {"label": self.label, "axes": self.axes, "association": self.association}
        if self.truth is not None:
            doc["truth"] = self.truth
            doc["truth_association"] = self.truth_association
        doc["iso9283"] = self.iso9283
        if self.axes_nominal_registration is not None:
            doc["axes_nominal_registration"] = self.axes_nominal_registration
        return doc


@dataclass(frozen=True)
class RunMetrics:
    """The scores of one run: ``to_dict()`` is metrics.json. ``tracker_t_ns`` and
    ``reference_xyz`` (the tracker's TCP in base, m; NaN where unmapped) are
    reference.parquet, not part of metrics.json."""

    run: str
    path: str
    feed_mm_s: float | None
    repetition: int
    simulated: bool
    truth_realism: str | None
    registration: dict[str, Any]
    nominal_registration: dict[str, Any] | None
    optimistic: bool
    association: dict[str, Any]
    commanded_path: str | None
    estimators: dict[str, EstimatorScore]
    reference_iso9283: dict[str, Any] | None
    truth_iso9283: dict[str, Any] | None = None
    has_truth: bool = False                       # truth_iso9283 is written (even when None)
    tracker_t_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64), repr=False)
    reference_xyz: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)), repr=False)

    def to_dict(self) -> dict[str, Any]:
        """metrics.json (JSON-safe: NaN and inf as null)."""
        out = {
            "fusionctl_version": __version__,
            "run": self.run, "path": self.path, "feed_mm_s": self.feed_mm_s, "repetition": self.repetition,
            "simulated": self.simulated,
            "truth_realism": self.truth_realism,
            "reference": "tracker",
            "frame": "base",
            "error": "estimate - reference",
            "registration": self.registration,
            "nominal_registration": self.nominal_registration,
            "optimistic": self.optimistic,
            "association": self.association,
            "commanded_path": self.commanded_path,
            "estimators": {name: e.to_dict() for name, e in self.estimators.items()},
            "reference_iso9283": self.reference_iso9283,
        }
        if self.has_truth:
            out["truth_iso9283"] = self.truth_iso9283
        return json_safe(out)


def _span(t_ns: np.ndarray) -> str:
    return f"{t_ns[0] * 1e-9:.3f}..{t_ns[-1] * 1e-9:.3f} s" if len(t_ns) else "empty"


def _score_estimate(name: str, f: Path, t_tr: np.ndarray, ok: np.ndarray, ref: np.ndarray,
                    truth: tuple[np.ndarray, np.ndarray] | None, nominal_ref: np.ndarray | None,
                    cmd_tx: tuple[np.ndarray, np.ndarray] | None, feed: float | None) -> EstimatorScore:
    df, meta = read_table(f)
    for c in ("t_ns", *XYZ):
        if c not in df.columns:
            raise EvaluationError(f"estimate has no column '{c}'", file=f, column=c)
    et = df["t_ns"].cast(pl.Int64).to_numpy()
    ex = column_array(df, XYZ, f)
    idx, e_at, assoc = metrics.associate(t_tr, ref, et, ex)
    if assoc.n_used < 2:
        raise EvaluationError(f"no overlap between the tracker ({_span(t_tr[ok])}) and estimate "
                              f"'{name}' ({_span(et)})", file=f)
    label = (meta.get("estimator") or {}).get("label", name) if isinstance(meta.get("estimator"), dict) else name
    truth_stats = truth_assoc = nominal = None
    if truth is not None:
        truth_t, truth_xyz = truth
        tidx, te, tassoc = metrics.associate(truth_t, truth_xyz, et, ex)
        if tassoc.n_used >= 2:
            truth_stats = metrics.stats_to_dict(metrics.error_statistics(te - truth_xyz[tidx]))
            truth_assoc = tassoc.to_dict()
    iso = iso_characteristics(cmd_tx, [(et, ex)], feed)
    if nominal_ref is not None:
        nidx, ne, nassoc = metrics.associate(t_tr, nominal_ref, et, ex)
        if nassoc.n_used >= 2:
            nominal = metrics.stats_to_dict(metrics.error_statistics(ne - nominal_ref[nidx]))
    return EstimatorScore(label=label, axes=metrics.stats_to_dict(metrics.error_statistics(e_at - ref[idx])),
                          association=assoc.to_dict(), iso9283=iso, truth=truth_stats,
                          truth_association=truth_assoc, axes_nominal_registration=nominal)


@dataclass(frozen=True)
class TrackerReference:
    """The tracker's TCP in base at the tracker's times (m; NaN where it could not be mapped)
    and how the tracker samples were associated (metrics.json's top-level ``association``)."""

    t_ns: np.ndarray
    xyz: np.ndarray
    used: np.ndarray               # (N,) bool: finite and inside the reference source's span
    association: dict[str, Any]


def tracker_reference(inputs: TrackedRun, fit: RegistrationFit) -> TrackerReference:
    """Map the tracker to base through ``fit`` with the tool orientation of its source.
    EvaluationError when too few tracker points overlap the robot stream."""
    src = source_poses(inputs, fit.source)
    t_tr = inputs.tracker_t
    _, R_src, valid_src = src.at(t_tr)
    finite = np.all(np.isfinite(inputs.tracker_xyz), axis=1)
    ok = finite & valid_src
    if ok.sum() < MIN_TRACKER_POINTS:
        raise EvaluationError(f"too few tracker points overlap the robot stream ({int(ok.sum())}; tracker "
                              f"{_span(t_tr)}, robot {_span(inputs.robot_t)})",
                              file=inputs.rd.aligned_stream("tracker"))
    ref = np.full((len(t_tr), 3), np.nan)
    ref[ok] = fit.registration.tracker_to_tcp(inputs.tracker_xyz[ok], R_src[ok])
    t_used = t_tr[ok] * 1e-9
    assoc = {"n_tracker": int(len(t_tr)), "n_dropouts": int((~finite).sum()), "n_used": int(ok.sum()),
             "n_outside": int((finite & ~valid_src).sum()), "overlap_s": float(t_used[-1] - t_used[0])}
    return TrackerReference(t_ns=t_tr, xyz=ref, used=ok, association=assoc)


def score_run(inputs: TrackedRun, fit: RegistrationFit, estimates: dict[str, Path], *,
              reference: TrackerReference | None = None,
              nominal: tuple[RegistrationFit | None, np.ndarray | None] = (None, None)) -> RunMetrics:
    """Score the estimate files ``estimates`` (name -> estimates/<name>.parquet) of a run
    against its tracker mapped to base through ``fit`` (``reference``: that mapping when
    already made, ``tracker_reference``), and for simulated runs against the truth ``inputs``
    read. ``nominal``: a second registration independent of any calibration and the
    tracker's TCP through it (``registration.nominal_registration``). Writes nothing;
    EvaluationError when the data cannot be scored."""
    reference = reference or tracker_reference(inputs, fit)
    t_tr, ref, ok, top_assoc = reference.t_ns, reference.xyz, reference.used, reference.association
    nominal_fit, nominal_ref = nominal

    cmd = commanded_path(inputs)
    cmd_tx = (cmd[0], cmd[1]) if cmd is not None else None
    feed = inputs.info.feed_mm_s
    truth = None
    if inputs.truth is not None:
        truth = (inputs.truth["t_ns"].cast(pl.Int64).to_numpy(), column_array(inputs.truth, TRUE_TCP, inputs.rd.truth))
    scores = {name: _score_estimate(name, f, t_tr, ok, ref, truth, nominal_ref, cmd_tx, feed)
              for name, f in estimates.items()}
    return RunMetrics(
        run=inputs.name, path=inputs.info.path, feed_mm_s=feed, repetition=inputs.info.repetition,
        simulated=inputs.info.simulated,
        truth_realism=inputs.rd.truth_realism() if inputs.truth is not None else None,
        registration=fit.summary(), nominal_registration=nominal_fit.summary() if nominal_fit is not None else None,
        optimistic=bool(fit.optimistic), association=top_assoc, commanded_path=cmd[2] if cmd is not None else None,
        estimators=scores, reference_iso9283=iso_characteristics(cmd_tx, [(t_tr, ref)], feed),
        truth_iso9283=iso_characteristics(cmd_tx, [truth], feed) if truth is not None else None,
        has_truth=truth is not None, tracker_t_ns=t_tr, reference_xyz=ref)


# --- the stage ---------------------------------------------------------------------------------

def _estimate_files(rd: RunDir, estimators: Sequence[str] | None) -> dict[str, Path]:
    files = {p.stem: p for p in sorted(rd.estimates.glob("*.parquet")) if not p.name.startswith(".")} \
        if rd.estimates.is_dir() else {}
    if estimators is not None:
        missing = [e for e in estimators if e not in files]
        if missing:
            raise EvaluationError(f"no estimate '{missing[0]}' (have: {', '.join(files) or 'none'}); "
                                  f"run `fusionctl run {rd.root} -e {missing[0]}`", file=rd.estimates)
        files = {e: files[e] for e in estimators}
    if not files:
        raise EvaluationError(f"no estimates to score: run `fusionctl run {rd.root} -e NAME` first",
                              file=rd.estimates)
    return files


def _registration_key(doc: dict[str, Any], with_provenance: bool) -> tuple:
    prov = doc.get("provenance") or {}
    path = prov.get("path")
    key = (doc.get("mode"), doc.get("source"), tuple(sorted(doc.get("fitted_on") or ())))
    return key + ((prov.get("kind"), tuple(path) if isinstance(path, list) else path) if with_provenance else ())


def check_replacement(rd: RunDir, fit: RegistrationFit) -> None:
    """Refuse (EvaluationError) to replace an evaluation registered differently: another mode,
    source, fitted runs or provenance (the file or runs it came from). Pass ``force`` to
    evaluate_run (``--force``) to replace it."""
    f = rd.evaluation / "registration.json"
    if not f.is_file():
        return
    try:
        old = json.loads(f.read_text())
    except (OSError, json.JSONDecodeError):
        return
    if not isinstance(old, dict):
        return
    new = json_safe(fit.to_dict())
    with_prov = bool(old.get("provenance"))
    if _registration_key(old, with_prov) == _registration_key(new, with_prov):
        return

    def describe(doc: dict[str, Any]) -> str:
        prov = doc.get("provenance") or {}
        where = prov.get("path")
        where = ", ".join(Path(w).name for w in where) if isinstance(where, list) else (where or "")
        return (f"mode {doc.get('mode')} on {', '.join(doc.get('fitted_on') or ()) or '?'} (source "
                f"{doc.get('source')}" + (f", {prov.get('kind')} {where}" if prov else "") + ")")

    raise EvaluationError(f"this run was evaluated with another registration: {describe(old)}; this one would be "
                          f"{describe(new)}. Its metrics are not replaced; evaluate with the same registration "
                          "(e.g. --registration-from the campaign's file), or pass --force to replace them",
                          file=f)


def evaluate_run(run_dir: str | Path, *, mode: str | None = None, registration: Any = None,
                 source: str = "rpd", estimators: Sequence[str] | None = None,
                 siblings: Sequence[str | Path] | None = None,
                 calibration: str | Path | None = None, force: bool = False,
                 robust: tuple[str, float] | None = None) -> dict[str, Any]:
    """Register and score every estimate of ``run_dir``; writes evaluation/ and returns metrics.json.

    ``mode`` is calibration-run | leave-one-out | self (None: calibration-run when the
    run's campaign root (a folder with campaign.json) has a calibration run with the same
    robot, tool and calibration, else leave-one-out on such repetitions, else self,
    flagged optimistic). An existing evaluation made with a differently sourced
    registration is not replaced unless ``force`` (EvaluationError). ``registration`` is a RegistrationFit, a run dir to fit on, a
    registration.json or a calibration TOML with [registration]. ``source`` is the
    reference TCP of the fit and of the tool orientation (rpd, fk, truth).
    ``calibration`` overrides run.toml's calibration for source fk and FK(target_q); a
    calibration file given as ``registration`` is also the calibration (source fk)
    unless one is given. ``robust`` = (loss, scale m) of the registration fit (None: soft-L1
    at 0.1 mm). Raises EvaluationError (nothing written) when the data cannot be scored.
    """
    run_dir = Path(run_dir)
    check_output(RunDir(run_dir).evaluation, run_dir, what="evaluation")   # no write through a link
    if source not in SOURCES:
        raise unknown_choice("registration source", source, SOURCES)
    if isinstance(registration, (str, Path)) and Path(registration).suffix == ".toml":
        # A calibration file's registration belongs to its calibrated FK: the tool orientation
        # that carries the SMR offset must come from that model too (the controller's is off
        # by up to a mrad of unmodelled deflection: ~0.1 mm at the SMR's lever arm).
        source = "fk"
        if calibration is None:
            calibration = Path(registration)
    inputs = load_inputs(run_dir, calibration=calibration, truth=True)
    files = _estimate_files(inputs.rd, estimators)
    n_valid = int(np.all(np.isfinite(inputs.tracker_xyz), axis=1).sum())
    if n_valid < MIN_TRACKER_POINTS:
        raise EvaluationError(f"the tracker has too few points to score ({n_valid} valid of "
                              f"{len(inputs.tracker_t)}; at least {MIN_TRACKER_POINTS} needed)",
                              file=inputs.rd.aligned_stream("tracker"))
    fit = resolve_registration(run_dir, inputs, mode=mode, registration=registration, source=source,
                               siblings=[Path(s) for s in siblings] if siblings is not None else None,
                               calibration=calibration, robust=robust)
    if not force:
        check_replacement(inputs.rd, fit)
    reference = tracker_reference(inputs, fit)     # fails before the nominal registration is fitted
    scored = score_run(inputs, fit, files, reference=reference, nominal=nominal_registration(run_dir, inputs, fit))
    rd = inputs.rd
    out = scored.to_dict()
    ref = scored.reference_xyz
    ref_df = pl.DataFrame({"t_ns": scored.tracker_t_ns, "x": ref[:, 0], "y": ref[:, 1], "z": ref[:, 2]}).with_columns(
        pl.col(c).fill_nan(None) for c in ("x", "y", "z"))
    write_table(ref_df, rd.evaluation / "reference.parquet",
                metadata={"evaluation": {"what": "tracker TCP in base", "registration_mode": fit.mode,
                                         "source": fit.source}})
    write_text(rd.evaluation / "registration.json", json.dumps(json_safe(fit.to_dict()), indent=2) + "\n")
    write_text(rd.evaluation / "metrics.json", json.dumps(out, indent=2) + "\n")
    return out


# --- campaign summary ----------------------------------------------------------------------------

def _commanded_xyz(run: Path) -> tuple[np.ndarray, np.ndarray] | None:
    """The commanded path (t_ns, xyz in base) of a run, None when it has none or cannot be read."""
    try:
        inputs = load_inputs(run, truth=True)    # scoring: ISO 9283 against the commanded path
    except FusionError:
        return None
    cmd = commanded_path(inputs)
    return None if cmd is None else (cmd[0], cmd[1])


def campaign_summary(run_dirs: Sequence[str | Path]) -> dict[str, Any]:
    """``report.aggregate.summarize_campaign`` of evaluated runs, with their commanded paths."""
    return summarize_campaign(run_dirs, _commanded_xyz)


def write_summary(run_dirs: Sequence[str | Path], out: str | Path) -> dict[str, Any]:
    """``campaign_summary`` written atomically to ``out`` (JSON)."""
    doc = campaign_summary(run_dirs)
    write_text(Path(out), json.dumps(doc, indent=2) + "\n")
    return doc
