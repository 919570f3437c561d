"""Campaign tables from per-run metrics.json documents, grouped by path and feed.

``summarize_campaign`` reads the runs' evaluation/ (campaign-summary.json of ``fusionctl
evaluate --summary``); everything else here is pure, no I/O.

The statistics over repetitions (mean, sample std N-1, improvement over RPD of the
means) come from ``fusionctl.core.metrics.aggregate_repetitions``, as the paper averages
over repetitions (section 3.2). This module groups the runs, keeps each repetition's
value for the figures' dots, and averages the ISO 9283 characteristics, which
core.metrics does not aggregate (mean and sample std over repetitions likewise).
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from fusionctl import __version__
from fusionctl.core import iso9283
from fusionctl.core import metrics as core_metrics
from fusionctl.errors import EvaluationError
from fusionctl.io.parquet import read_table
from fusionctl.io.schemas import column_family
from fusionctl.jsonsafe import json_safe
from fusionctl.report.model import estimator_order
from fusionctl.rundir import RunDir

# metrics.json's ISO 9283 of the measured paths (rows beside the estimators).
ISO_MEASURED = (("tracker", "reference_iso9283"), ("truth", "truth_iso9283"))
_PATH_ORDER = ("calibration", "run-in", "triangle", "circle", "iso")
# reference -> the metrics.json block: the tracker in the campaign's registration, the tracker in
# a registration fitted with the nominal model (independent of any calibration), the truth
_PARTS = {"tracker": "axes", "tracker-nominal-registration": "axes_nominal_registration", "truth": "truth"}


@dataclass
class Stat:
    """A statistic over repetitions: mean, sample std (None for one repetition), the values."""

    mean: float
    std: float | None
    values: list[float]
    runs: list[str]

    @property
    def n(self) -> int:
        return len(self.values)


@dataclass
class Group:
    """The repetitions of one path at one feed."""

    path: str
    feed_mm_s: float | None
    runs: list[str] = field(default_factory=list)
    docs: list[dict[str, Any]] = field(default_factory=list)
    estimators: list[str] = field(default_factory=list)
    # ref ("tracker" | "truth") -> estimator -> axis -> metric -> Stat
    stats: dict[str, dict[str, dict[str, dict[str, Stat]]]] = field(default_factory=dict)
    # ref -> estimator -> axis -> metric -> % (core.metrics' improvement over RPD)
    improvements: dict[str, dict[str, dict[str, dict[str, float | None]]]] = field(default_factory=dict)
    iso: dict[str, dict[str, Stat]] = field(default_factory=dict)    # estimator -> key -> Stat
    registration_modes: list[str] = field(default_factory=list)
    optimistic: bool = False

    @property
    def key(self) -> str:
        return f"{self.path}@{self.feed_mm_s:g}" if self.feed_mm_s is not None else self.path

    @property
    def file_key(self) -> str:
        """``key`` made safe for a file name, URL and HTML id: a slug of it plus a short hash of
        the real key, so two keys never share a file ('lab/triangle@150' -> 'lab-triangle@150-1a2b3c4d')."""
        return file_slug(self.key)

    @property
    def title(self) -> str:
        return f"{self.path} at {self.feed_mm_s:g} mm/s" if self.feed_mm_s is not None else self.path

    def stat(self, ref: str, est: str, axis: str, metric: str) -> Stat | None:
        return self.stats.get(ref, {}).get(est, {}).get(axis, {}).get(metric)

    def improvement(self, ref: str, est: str, axis: str, metric: str) -> float | None:
        """% by which ``est``'s repetition mean is below RPD's (positive = better than RPD)."""
        return self.improvements.get(ref, {}).get(est, {}).get(axis, {}).get(metric)


@dataclass
class Aggregate:
    groups: list[Group]

    @property
    def estimators(self) -> list[str]:
        return estimator_order(e for g in self.groups for e in g.estimators)

    @property
    def paths(self) -> list[str]:
        return list(dict.fromkeys(g.path for g in self.groups))

    def groups_of(self, path: str) -> list[Group]:
        return [g for g in self.groups if g.path == path]


def file_slug(name: str, max_len: int = 40) -> str:
    """A file-name-safe form of any user string: its letters, digits and ``._@-`` (other runs of
    characters as one '-', at most ``max_len`` of them, no leading '.' or '-') and 8 hex digits
    of its SHA-256, which tell apart names whose slugs agree."""
    slug = re.sub(r"[^A-Za-z0-9._@-]+", "-", name)[:max_len].strip(".-")
    digest = hashlib.sha256(name.encode("utf-8", "surrogatepass")).hexdigest()[:8]
    return f"{slug}-{digest}" if slug else digest


def _num(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None
    v = float(v)
    return v if np.isfinite(v) else None


def _value(doc: dict, part: str, est: str, axis: str, metric: str) -> float | None:
    block = ((doc.get("estimators") or {}).get(est) or {}).get(part)
    if not isinstance(block, dict) or not isinstance(block.get(axis), dict):
        return None
    return _num(block[axis].get(metric))


def _values(docs: list[dict], runs: list[str], part: str, est: str, axis: str, metric: str):
    pairs = [(v, n) for v, n in ((_value(d, part, est, axis, metric), n) for d, n in zip(docs, runs))
             if v is not None]
    return [v for v, _ in pairs], [n for _, n in pairs]


def _fill(g: Group) -> None:
    for ref, part in _PARTS.items():
        agg = core_metrics.aggregate_repetitions(g.docs, baseline="rpd", part=part)
        for est, entry in agg.items():
            for axis, per in entry.get("axes", {}).items():
                for metric, spread in per.items():
                    vals, names = _values(g.docs, g.runs, part, est, axis, metric)
                    std = spread.get("std") if spread.get("n", 0) > 1 else None
                    g.stats.setdefault(ref, {}).setdefault(est, {}).setdefault(axis, {})[metric] = Stat(
                        mean=float(spread["mean"]), std=std, values=vals, runs=names)
            imp = entry.get("improvement_over_rpd_percent")
            if imp is not None and est != "rpd":
                g.improvements.setdefault(ref, {})[est] = imp
    for doc, name in zip(g.docs, g.runs):
        measured = {src: {"iso9283": doc.get(key)} for src, key in ISO_MEASURED if isinstance(doc.get(key), dict)}
        for est, entry in list((doc.get("estimators") or {}).items()) + list(measured.items()):
            for k, v in ((entry or {}).get("iso9283") or {}).items():
                v = _num(v)
                if v is not None:
                    s = g.iso.setdefault(est, {}).setdefault(k, Stat(0.0, None, [], []))
                    s.values.append(v)
                    s.runs.append(name)
    for per in g.iso.values():
        for s in per.values():
            s.mean = float(np.mean(s.values))
            s.std = float(np.std(s.values, ddof=1)) if len(s.values) > 1 else None


def aggregate(entries) -> Aggregate:
    """``entries``: (path, feed_mm_s, repetition, run name, metrics dict) per evaluated run."""
    groups: dict[tuple[str, float | None], Group] = {}
    for path, feed, _rep, name, doc in entries:
        g = groups.setdefault((path, feed), Group(path=path, feed_mm_s=feed))
        g.runs.append(name)
        g.docs.append(doc)
        reg = doc.get("registration") or {}
        mode = reg.get("mode")
        if mode and str(mode) not in g.registration_modes:
            g.registration_modes.append(str(mode))
        g.optimistic = g.optimistic or bool(reg.get("optimistic")) or mode == "self"
        for est in (doc.get("estimators") or {}):
            if est not in g.estimators:
                g.estimators.append(est)
    for g in groups.values():
        g.estimators = estimator_order(g.estimators)
        _fill(g)

    def order(g: Group):
        p = _PATH_ORDER.index(g.path) if g.path in _PATH_ORDER else len(_PATH_ORDER)
        return (p, g.path, g.feed_mm_s if g.feed_mm_s is not None else -1.0)

    return Aggregate(sorted(groups.values(), key=order))


# ---------------------------------------------------------------- attribution of the gains

FUSED_PLUGINS = ("complementary", "ekf", "ekf-elastic")
PLAIN_PLUGINS = ("rpd", "fk")
GAIN_METRICS = ("std_m", "rmse_m", "maxae_m")
GAIN_AXES = ("x", "y", "z", "3d")


@dataclass(frozen=True)
class Role:
    """What an estimator label is: its plugin, fused or not, and the model it runs on
    ("nominal" for calibration "none", else the calibration's value, e.g. "fit")."""

    label: str
    plugin: str
    fused: bool
    model: str


def estimator_roles(entries) -> dict[str, Role]:
    """Roles of ``entries`` = (label, plugin name, calibration or None) of a pipeline's
    estimators. The controller's RPD is on the nominal model whatever it says: no model of
    ours is involved. Plugins neither fused nor plain (third-party) get no role."""
    roles = {}
    for label, plugin, cal in entries:
        if plugin not in FUSED_PLUGINS + PLAIN_PLUGINS:
            continue
        model = "nominal" if plugin == "rpd" or cal in (None, "none") else str(cal)
        roles[label] = Role(label, plugin, plugin in FUSED_PLUGINS, model)
    return roles


def default_roles(labels) -> dict[str, Role]:
    """Roles guessed from the labels alone (no pipeline at hand): rpd, fk-nominal and
    ekf-paper run on the nominal model, every other fk*/complementary*/ekf* label on the fit."""
    out = []
    for label in labels:
        plugin = next((p for p in sorted(FUSED_PLUGINS + PLAIN_PLUGINS, key=len, reverse=True)
                       if label == p or label.startswith(p + "-")), None)
        if plugin is None:
            continue
        nominal = plugin == "rpd" or label.endswith(("-nominal", "-paper"))
        out.append((label, plugin, "none" if nominal else "fit"))
    return estimator_roles(out)


def _paired_gain(g: Group, ref: str, base: str, est: str, axis: str, metric: str) -> dict[str, Any] | None:
    """Gain of ``est`` over ``base`` paired by repetition: base - est (m) and 100 (base - est) / base
    (%), mean and sample std over the repetitions both were scored in."""
    sb, se = g.stat(ref, base, axis, metric), g.stat(ref, est, axis, metric)
    if sb is None or se is None:
        return None
    b = dict(zip(sb.runs, sb.values))
    pairs = [(b[r], v) for r, v in zip(se.runs, se.values) if r in b]
    if not pairs:
        return None
    d = np.array([bv - ev for bv, ev in pairs])
    pct = np.array([100.0 * (bv - ev) / bv for bv, ev in pairs if bv > 0])

    def spread(a):
        if not len(a):
            return None, None
        return float(a.mean()), (float(a.std(ddof=1)) if len(a) > 1 else None)

    dm, ds = spread(d)
    pm, ps = spread(pct)
    return {"baseline": base, "estimator": est, "n": len(pairs), "delta_m": dm, "delta_std_m": ds,
            "percent": pm, "percent_std": ps}


def _best(g: Group, ref: str, labels: list[str], axis: str, metric: str) -> str | None:
    scored = [(g.stat(ref, n, axis, metric).mean, n) for n in labels if g.stat(ref, n, axis, metric)]
    return min(scored)[1] if scored else None


def attribution(agg: Aggregate, roles: dict[str, Role]) -> list[dict[str, Any]]:
    """Per group, reference, axis and metric: the calibration's gain (calibrated non-fused FK
    against the best non-fused estimator on the nominal model) and each fused estimator's
    marginal gain (against the best non-fused estimator on the same model), paired by
    repetition. Positive = the estimator's error is lower."""
    out = []
    for g in agg.groups:
        for ref in g.stats:
            present = [n for n in g.estimators if n in roles and g.stats[ref].get(n)]
            plain = {}
            for n in present:
                if not roles[n].fused:
                    plain.setdefault(roles[n].model, []).append(n)
            rows = []
            for axis in GAIN_AXES:
                for metric in GAIN_METRICS:
                    nominal = _best(g, ref, plain.get("nominal", []), axis, metric)
                    for model, labels in plain.items():
                        if model == "nominal" or nominal is None:
                            continue
                        for n in labels:
                            gain = _paired_gain(g, ref, nominal, n, axis, metric)
                            if gain:
                                rows.append({"kind": "calibration", "axis": axis, "metric": metric, **gain})
                    for n in present:
                        if not roles[n].fused:
                            continue
                        base = _best(g, ref, plain.get(roles[n].model, []), axis, metric)
                        gain = _paired_gain(g, ref, base, n, axis, metric) if base else None
                        if gain:
                            rows.append({"kind": "fusion", "axis": axis, "metric": metric,
                                         "model": roles[n].model, **gain})
            if rows:
                out.append({"group": g.key, "path": g.path, "feed_mm_s": g.feed_mm_s, "reference": ref,
                            "rows": rows})
    return out


# ---------------------------------------------------------------- the paper's own numbers

# Walderich et al. 2024, Tables 4-6: Std of the error (um) in x and y, averaged over six
# repetitions, of their EKF and of the controller's RPD.
PAPER_STD_UM = {
    ("triangle", 50.0): {"table": "Table 4", "ekf": (65.74, 66.17), "rpd": (65.51, 65.51)},
    ("triangle", 150.0): {"table": "Table 4", "ekf": (53.05, 53.33), "rpd": (52.82, 52.82)},
    ("circle", 150.0): {"table": "Table 5", "ekf": (794.56, 794.67), "rpd": (794.37, 794.37)},
    ("iso", 150.0): {"table": "Table 6", "ekf": (54.17, 53.94), "rpd": (54.89, 54.89)},
}
PAPER_METRICS = ("std_m", "rmse_m", "maxae_m")


def paper_comparison(agg: Aggregate, ekf_label: str = "ekf-paper", ref: str = "tracker") -> list[dict[str, Any]]:
    """The paper's metrics (Table 3: Std, RMSE, maxAE in x and y, averaged over repetitions)
    of RPD and of ``ekf_label`` for each group the paper reports, beside the paper's Std."""
    out = []
    for g in agg.groups:
        paper = PAPER_STD_UM.get((g.path, g.feed_mm_s))
        if paper is None or not g.stats.get(ref):
            continue
        rows = []
        for est, ours in (("rpd", "rpd"), ("ekf", ekf_label)):
            if not g.stats[ref].get(ours):
                continue
            for k, axis in enumerate(("x", "y")):
                cells = {}
                for metric in PAPER_METRICS:
                    s = g.stat(ref, ours, axis, metric)
                    cells[metric] = None if s is None else {"mean_m": s.mean, "std_m": s.std, "n": s.n}
                rows.append({"paper_estimator": est.upper(), "estimator": ours, "axis": axis,
                             "paper_std_m": paper[est][k] * 1e-6, **cells})
        if rows:
            out.append({"group": g.key, "path": g.path, "feed_mm_s": g.feed_mm_s, "table": paper["table"],
                        "reference": ref, "rows": rows})
    return out


# ---------------------------------------------------------------- sweeps

@dataclass
class SweepSeries:
    """One swept parameter: its values and, per estimator, each point's per-run errors, and per
    fused estimator each point's per-run marginal gain (baseline - estimator, m)."""

    key: str
    reference: str
    metric: str
    x: list[Any] = field(default_factory=list)
    errors: dict[str, list[list[float]]] = field(default_factory=dict)
    gains: dict[str, list[list[float]]] = field(default_factory=dict)
    baselines: dict[str, list[str | None]] = field(default_factory=dict)


def _point_errors(agg: Aggregate, ref: str, est: str, axis: str, metric: str) -> dict[str, float]:
    out = {}
    for g in agg.groups:
        if g.path == "calibration":
            continue
        s = g.stat(ref, est, axis, metric)
        if s is not None:
            out.update(zip(s.runs, s.values))
    return out


def sweep_series(points, roles: dict[str, Role], *, ref: str = "truth", axis: str = "3d",
                 metric: str = "rmse_m") -> list[SweepSeries]:
    """``points``: (values as {key: value}, Aggregate of that point's campaign) per sweep point.
    One series per swept key, over the points that set it (one-at-a-time: the points of that
    key; grid: every point, x = its value of the key). The marginal gain of a fused estimator is
    paired by run against the best (lowest mean) non-fused estimator on the same model."""
    keys = list(dict.fromkeys(k for values, _ in points for k in values))
    labels = estimator_order(e for _, a in points for e in a.estimators)
    out = []
    for key in keys:
        ser = SweepSeries(key=key, reference=ref, metric=metric)
        for values, agg in sorted(((v, a) for v, a in points if key in v), key=lambda p: p[0][key]):
            ser.x.append(values[key])
            per = {n: _point_errors(agg, ref, n, axis, metric) for n in labels}
            for n in labels:
                ser.errors.setdefault(n, []).append(list(per[n].values()))
            for n in labels:
                role = roles.get(n)
                if role is None or not role.fused:
                    continue
                plain = [m for m in labels if m in roles and not roles[m].fused and roles[m].model == role.model
                         and per[m]]
                base = min(plain, key=lambda m: float(np.mean(list(per[m].values()))), default=None)
                ser.baselines.setdefault(n, []).append(base)
                ser.gains.setdefault(n, []).append(
                    [per[base][r] - v for r, v in per[n].items() if base and r in per[base]])
        out.append(ser)
    return out


# --- ISO 9283 over paths -----------------------------------------------------------------------

def _moving_part(cmd_t: np.ndarray, cmd: np.ndarray) -> slice:
    """From the first to the last commanded motion (standstills at both ends removed)."""
    step = np.linalg.norm(np.diff(cmd, axis=0), axis=1)
    moving = np.flatnonzero(step > 1e-9)
    if len(moving) == 0:
        return slice(0, 0)
    return slice(int(moving[0]), int(moving[-1]) + 2)


def iso_characteristics(cmd: tuple[np.ndarray, np.ndarray] | None, attained: list[tuple[np.ndarray, np.ndarray]],
                        feed_mm_s: float | None, commands: list[tuple[np.ndarray, np.ndarray]] | None = None
                        ) -> dict[str, Any] | None:
    """ISO 9283 characteristics (a dict for metrics.json), None without a commanded path."""
    if cmd is None:
        return None
    t, x = cmd
    sl = _moving_part(t, x)
    if sl.stop - sl.start < 3:
        return None
    cmds = None
    if commands is not None:
        cmds = []
        for ct, cx in commands:
            s2 = _moving_part(ct, cx)
            cmds.append((ct[s2] * 1e-9, cx[s2]))
    res = iso9283.path_characteristics(t[sl] * 1e-9, x[sl], [(a * 1e-9, b) for a, b in attained],
                                       commands=cmds, v_command_m_s=feed_mm_s / 1000 if feed_mm_s else None)
    return res.to_dict()


# --- the campaign summary --------------------------------------------------------------------------

XYZ = column_family("estimate", "{i}")
Commanded = Callable[[Path], "tuple[np.ndarray, np.ndarray] | None"]   # run -> (t_ns, xyz in base) or None


def _load_path(run: Path, name: str) -> tuple[np.ndarray, np.ndarray] | None:
    """(t_ns, xyz) of an estimate of ``run``, or of its tracker reference (``__reference__``)."""
    rd = RunDir(run)
    f = rd.evaluation / "reference.parquet" if name == "__reference__" else rd.estimate(name)
    if not f.is_file():
        return None
    df, _ = read_table(f)
    missing = [c for c in XYZ if c not in df.columns]
    if missing:
        raise EvaluationError(f"has no column '{missing[0]}'", file=f, column=missing[0])
    xyz = np.column_stack([df[c].cast(pl.Float64).fill_null(float("nan")).to_numpy() for c in XYZ])
    return df["t_ns"].cast(pl.Int64).to_numpy(), xyz


def summarize_campaign(run_dirs: Sequence[str | Path], commanded: Commanded) -> dict[str, Any]:
    """Average the evaluated runs' metrics over repetitions of each path and feed, with spread,
    improvement over ``rpd`` (%), and ISO 9283 over the repetitions (AT of the barycentre
    path, RT, AV, RV; only when ``commanded`` gives every run's commanded path). Runs without
    evaluation/metrics.json are listed as skipped."""
    groups: dict[tuple[str, float | None], list[tuple[Path, dict]]] = {}
    skipped = []
    for d in run_dirs:
        d = Path(d)
        f = RunDir(d).evaluation / "metrics.json"
        if not f.is_file():
            skipped.append(str(d))
            continue
        try:
            doc = json.loads(f.read_text())
        except json.JSONDecodeError as exc:
            raise EvaluationError(f"invalid JSON: {exc.msg}", file=f, line=exc.lineno) from None
        groups.setdefault((doc.get("path"), doc.get("feed_mm_s")), []).append((d, doc))
    out_groups = []
    for (path, feed), runs in sorted(groups.items(), key=lambda kv: (str(kv[0][0]), kv[0][1] or 0)):
        docs = [doc for _, doc in runs]
        entry: dict[str, Any] = {
            "path": path, "feed_mm_s": feed, "runs": [doc.get("run") for doc in docs], "n_repetitions": len(docs),
            "registration_modes": sorted({doc.get("registration", {}).get("mode") for doc in docs} - {None}),
            "optimistic": any(doc.get("optimistic") for doc in docs),
            "tracker": core_metrics.aggregate_repetitions(docs, part="axes"),
        }
        if any("truth" in e for doc in docs for e in doc.get("estimators", {}).values()):
            entry["truth"] = core_metrics.aggregate_repetitions(docs, part="truth")
        iso: dict[str, Any] = {}
        commands = [commanded(d) for d, _ in runs]
        if commands and all(c is not None for c in commands):
            names = sorted(set.intersection(*(set(doc.get("estimators", {})) for doc in docs))) + ["__reference__"]
            for name in names:
                paths = [_load_path(d, name) for d, _ in runs]
                if any(p is None for p in paths):
                    continue
                iso["tracker" if name == "__reference__" else name] = iso_characteristics(
                    commands[0], paths, feed, commands=commands)
        entry["iso9283"] = iso
        out_groups.append(entry)
    return json_safe({"fusionctl_version": __version__, "groups": out_groups, "skipped": skipped})
