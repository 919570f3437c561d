"""HTML rendering of run and campaign reports with Jinja2 (templates in ``reports/``).

Autoescaping is on for every template: strings from run.toml, logs, configs and file
names render as text. Numbers are formatted once, here, the documented way
(docs/report.md):

    lengths   micrometres with two decimals: 0.00005282 m -> "52.82"
    change    signed percent with one decimal: "+10.0 %" (positive = lower than RPD)
    missing   an en dash "–"

Every metric cell also carries the metrics.json key path (``data-key``) and the exact
value in metres (``data-value``), so a reader or a test can trace a cell to its source.
"""

from __future__ import annotations

import importlib.metadata
import json
import math
import os
from importlib import resources
from pathlib import Path
from typing import Any
from urllib.parse import quote

import jinja2
import numpy as np

from fusionctl import __version__
from fusionctl.report import analysis
from fusionctl.report.aggregate import ISO_MEASURED
from fusionctl.report.model import RunData, colour, estimator_order

DASH = "–"
AXES = ("x", "y", "z", "3d")
METRICS = (("rmse_m", "RMSE"), ("maxae_m", "maxAE"), ("std_m", "Std"), ("mean_m", "mean"))
IMPROVED = (("rmse_m", "RMSE"), ("maxae_m", "maxAE"), ("std_m", "Std"))
_ISO_ORDER = ("AT_m", "RT_m", "CR_m", "CO_m", "AV_percent", "RV_percent", "FV_m_s")
_ISO_DOC = {
    "AT": "path accuracy", "RT": "path repeatability", "CO": "corner overshoot", "CR": "corner rounding",
    "AV": "path velocity accuracy", "RV": "path velocity repeatability", "FV": "path velocity fluctuation",
    "v_mean": "mean attained speed", "v_command": "commanded speed", "n_repetitions": "repetitions used",
    "n_stations": "stations along the path",
}
_MODE_DOC = {
    "calibration-run": "fitted on a separate calibration run, so the scored runs did not shape it",
    "leave-one-out": "fitted on the other repetitions of this path, never on the scored run",
    "self": "fitted on this run's own data: the metrics are optimistic",
}


def fmt_um(value_m: Any) -> str:
    """A length in metres as micrometres with two decimals; en dash when unknown."""
    v = _finite(value_m)
    return DASH if v is None else f"{v * 1e6:.2f}"


def fmt_pct(p: Any) -> str:
    v = _finite(p)
    return DASH if v is None else f"{v:+.1f} %"


def fmt_num(value: Any, digits: int = 3) -> str:
    v = _finite(value)
    return DASH if v is None else f"{v:.{digits}f}"


def fmt_value(value: Any) -> str:
    """Any config value as short text."""
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, (dict, list)):
        return json.dumps(value, sort_keys=True)
    return DASH if value is None else str(value)


def _finite(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)):
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def _environment() -> jinja2.Environment:
    folder = resources.files("fusionctl") / "templates"
    env = jinja2.Environment(loader=jinja2.FileSystemLoader(str(folder)), autoescape=True,
                             undefined=jinja2.StrictUndefined, trim_blocks=True, lstrip_blocks=True,
                             keep_trailing_newline=True)
    env.filters.update(um=fmt_um, pct=fmt_pct, num=fmt_num, value=fmt_value,
                       pct_class=lambda p: "" if _finite(p) is None else ("better" if p > 0 else "worse"))
    env.globals.update(version=__version__, colour=colour)
    return env


_ENV: jinja2.Environment | None = None


def env() -> jinja2.Environment:
    global _ENV
    if _ENV is None:
        _ENV = _environment()
    return _ENV


# --------------------------------------------------------------------------- run context
def _metrics_tables(data: RunData) -> list[dict]:
    est = data.metrics.get("estimators", {})
    names = estimator_order(est)
    tables = []
    primary = str(data.metrics.get("reference", "tracker"))
    for ref, key in ((primary, "axes"), ("truth", "truth")):
        rows = []
        for name in names:
            block = est[name].get(key)
            if not isinstance(block, dict):
                continue
            base = est.get("rpd", {}).get(key, {}) if name != "rpd" else None
            label = data.traces[name].label if name in data.traces else str(est[name].get("label", name))
            for axis in [a for a in AXES if a in block]:
                vals = block[axis] if isinstance(block[axis], dict) else {}
                cells = [{"metric": m, "key": f"estimators.{name}.{key}.{axis}.{m}",
                          "value": _finite(vals.get(m)), "text": fmt_um(vals.get(m))} for m, _ in METRICS]
                imp = []
                for m, _ in IMPROVED:
                    p = None
                    if base is not None and isinstance(base.get(axis), dict):
                        p = analysis.improvement_pct(_finite(base[axis].get(m)), _finite(vals.get(m)))
                    imp.append({"metric": m, "value": p, "text": fmt_pct(p) if base is not None else ""})
                rows.append({"name": name, "label": label, "axis": axis, "cells": cells, "imp": imp,
                             "first": axis == next(a for a in AXES if a in block)})
        if rows:
            nax = {}
            for r in rows:
                nax[r["name"]] = nax.get(r["name"], 0) + 1
            for r in rows:
                r["span"] = nax[r["name"]]
            tables.append({"ref": ref, "key": key, "rows": rows, "has_rpd": "rpd" in est and
                           isinstance(est["rpd"].get(key), dict)})
    return tables


_ISO_MEASURED_LABEL = {"tracker": "tracker (measured path)", "truth": "truth (simulated)"}


def _iso_table(metrics: dict) -> dict | None:
    """ISO 9283 scalars per estimator and of the tracker's and the truth's own paths, plus
    each corner's CR/CO when metrics.json lists corners; ``against`` names the commanded
    path the characteristics are deviations from."""
    est = metrics.get("estimators", {})
    sources = [(n, est[n].get("iso9283") or {}, str(est[n].get("label", n)), f"estimators.{n}.iso9283")
               for n in estimator_order(est)]
    sources += [(n, metrics.get(key) or {}, _ISO_MEASURED_LABEL[n], key) for n, key in ISO_MEASURED
                if isinstance(metrics.get(key), dict)]
    keys: list[str] = []
    for _, iso, _, _ in sources:
        for k, v in iso.items():
            if k not in keys and (v is None or isinstance(v, (int, float))) and not isinstance(v, bool):
                keys.append(k)
    if not keys:
        return None
    keys = [k for k in _ISO_ORDER if k in keys] + [k for k in keys if k not in _ISO_ORDER]
    rows, corners, summary = [], [], []
    for n, iso, label, prefix in sources:
        if not iso:
            continue
        rows.append({"name": n, "label": label,
                     "cells": [_iso_cell(k, iso.get(k), f"{prefix}.{k}") for k in keys]})
        for i, c in enumerate(iso.get("corners") or []):
            if not isinstance(c, dict):
                continue
            p = c.get("point_m")
            corners.append({"name": n, "label": label, "index": i + 1,
                            "point": ", ".join(f"{v * 1e3:.1f}" for v in p) if isinstance(p, list) else DASH,
                            "turn": fmt_num(c.get("turn_deg"), 0), "CR": fmt_um(c.get("CR_m")),
                            "CO": fmt_um(c.get("CO_m"))})
        summary += _corner_summary(n, label, [c for c in iso.get("corners") or [] if isinstance(c, dict)])
    against = metrics.get("commanded_path")
    return {"columns": [_iso_head(k) for k in keys], "rows": rows, "corners": corners, "corner_summary": summary,
            "against": str(against) if against else "the commanded path"}


def _corner_summary(name: str, label: str, corners: list[dict]) -> list[dict]:
    """One row per estimator: how many corners, and the mean and max of CR and CO over them."""
    if not corners:
        return []
    out = {"name": name, "label": label, "n": len(corners)}
    for key in ("CR", "CO"):
        values = [v for v in (_finite(c.get(f"{key}_m")) for c in corners) if v is not None]
        out[f"{key}_mean"] = fmt_um(sum(values) / len(values)) if values else DASH
        out[f"{key}_max"] = fmt_um(max(values)) if values else DASH
    return [out]


def _iso_unit(k: str) -> tuple[str, float | None]:
    """Display unit and scale of an ISO 9283 key by its suffix."""
    if k.endswith("_m_s"):
        return "mm/s", 1e3
    if k.endswith("_m"):
        return "µm", 1e6
    if k.endswith("_percent"):
        return "%", 1.0
    return "", None


def _iso_head(k: str) -> dict:
    unit, _ = _iso_unit(k)
    stem = k
    for suffix in ("_m_s", "_m", "_percent"):
        if k.endswith(suffix):
            stem = k[: -len(suffix)]
            break
    return {"key": k, "name": stem, "doc": _ISO_DOC.get(stem, ""), "unit": unit}


def _iso_cell(k: str, v: Any, key: str) -> dict:
    unit, scale = _iso_unit(k)
    f = _finite(v)
    if f is None:
        text = DASH
    elif scale is None:
        text = f"{f:g}"
    else:
        text = f"{f * scale:.2f}"
    return {"key": key, "value": f, "text": text}


def _timing_rows(data: RunData) -> list[dict]:
    if not data.timing:
        return []
    truth = (data.truth_meta or {}).get("clocks", {}) if data.truth_meta else {}
    rows = []
    for name, s in (data.timing.get("streams") or {}).items():
        if not isinstance(s, dict):
            continue
        off, drift = _finite(s.get("offset_s")), _finite(s.get("drift_ppm"))
        tt = truth.get(name) if isinstance(truth, dict) else None
        t_off = _finite(tt.get("offset_s")) if isinstance(tt, dict) else None
        t_drift = _finite(tt.get("drift_ppm")) if isinstance(tt, dict) else None
        rows.append({
            "stream": name,
            "offset": DASH if off is None else f"{off:.6f}",
            "drift": DASH if drift is None else f"{drift:.2f}",
            "epoch": fmt_num(s.get("epoch_device_s"), 3),
            "method": fmt_value(s.get("method")),
            "confidence": fmt_num(s.get("confidence"), 2),
            "low_confidence": (_finite(s.get("confidence")) or 0.0) < 0.5 and off is not None,
            "residual": DASH if _finite(s.get("residual_s")) is None else f"{s['residual_s'] * 1e6:.1f}",
            "manual": "yes" if s.get("manual") else "no",
            "n": fmt_value(s.get("n_samples")),
            "reason": str(s.get("reason", "")) if off is None else "",
            "true_offset": DASH if t_off is None else f"{t_off:.6f}",
            "offset_error": DASH if (t_off is None or off is None) else f"{(off - t_off) * 1e6:+.1f}",
            "drift_error": DASH if (t_drift is None or drift is None) else f"{drift - t_drift:+.2f}",
        })
    return rows


def _registration(data: RunData) -> dict | None:
    reg = data.registration
    summary = data.metrics.get("registration") or {}
    if not reg and not summary:
        return None
    reg = {**summary, **(reg or {})}
    mode = str(reg.get("mode", "")) or DASH
    out = {
        "mode": mode, "mode_doc": _MODE_DOC.get(mode, ""),
        "fitted_on": [str(x) for x in (reg.get("fitted_on") or [])],
        "source": fmt_value(reg.get("source")), "rms": fmt_um(reg.get("rms_m")), "max": fmt_um(reg.get("max_m")),
        "n_points": fmt_value(reg.get("n_points")), "n_outliers": int(reg.get("n_outliers") or 0),
        "fixed": [str(x) for x in (reg.get("fixed") or [])],
        "optimistic": bool(reg.get("optimistic")) or mode == "self",
        "maps": fmt_value(reg.get("maps", "T_tracker_base")),
        "matrix": None, "smr_mm": None, "sigma": None, "truth": None,
    }
    T = reg.get("T_tracker_base")
    if isinstance(T, list) and np.asarray(T).shape == (4, 4):
        T = np.asarray(T, dtype=float)
        out["matrix"] = [[f"{v:.6f}" for v in row] for row in T]
    smr = reg.get("smr_tool_m")
    if isinstance(smr, list) and len(smr) == 3:
        out["smr_mm"] = [f"{v * 1e3:.3f}" for v in smr]
    cov = reg.get("covariance")
    if isinstance(cov, list) and cov:
        d = np.sqrt(np.clip(np.diag(np.asarray(cov, dtype=float)), 0, None))
        out["sigma"] = [f"{v:.3g}" for v in d]
    tm = data.truth_meta or {}
    if out["matrix"] is not None and isinstance(tm.get("T_tracker_base"), list):
        Tt = np.asarray(tm["T_tracker_base"], dtype=float)
        Te = np.asarray(reg["T_tracker_base"], dtype=float)
        truth = {"translation_um": f"{np.linalg.norm(Te[:3, 3] - Tt[:3, 3]) * 1e6:.1f}",
                 "rotation_urad": f"{analysis.rotation_angle(Te[:3, :3] @ Tt[:3, :3].T) * 1e6:.1f}"}
        if out["smr_mm"] is not None and isinstance(tm.get("smr_tool_m"), list):
            truth["smr_um"] = f"{np.linalg.norm(np.subtract(smr, tm['smr_tool_m'])) * 1e6:.1f}"
        out["truth"] = truth
    return out


def _nis_rows(data: RunData) -> list[dict]:
    rows = []
    for name, per in data.nis.items():
        for sensor, (t, v) in per.items():
            dof = data.estimators[name].meta.get("nis_dof_used", {}).get(sensor, 0)
            rate = (len(t) - 1) / (t[-1] - t[0]) if len(t) > 1 and t[-1] > t[0] else 1.0
            s = analysis.nis_summary(v, dof, max(2, int(round(rate))))
            rows.append({"name": name, "label": data.traces[name].label, "sensor": sensor, "n": s["n"],
                         "mean": fmt_num(s["mean"], 2), "dof": dof or DASH,
                         "inside": DASH if s["inside"] is None else f"{100 * s['inside']:.0f} %",
                         "verdict": _nis_verdict(s)})
    return rows


def _nis_verdict(s: dict) -> str:
    if not s["band"] or s["mean"] is None:
        return "no band: the estimator does not declare this update's size (nis_dof)"
    lo, hi = s["band"]
    if s["mean"] > s["dof"] * 1.5:
        return "over-confident (innovations larger than the filter expects)"
    if s["mean"] < s["dof"] / 1.5:
        return "under-confident (measurement noise set too high)"
    return "consistent" if (s["inside"] or 0) >= 0.8 else "mostly consistent"


def _summary(data: RunData, tables: list[dict]) -> list[dict]:
    """One card per estimator: 3-D RMSE against each reference and its change over RPD."""
    cards: dict[str, dict] = {}
    for t in tables:
        for r in t["rows"]:
            if r["axis"] != "3d":
                continue
            card = cards.setdefault(r["name"], {"name": r["name"], "label": r["label"], "refs": []})
            card["refs"].append({"ref": t["ref"], "rmse": r["cells"][0]["text"], "key": r["cells"][0]["key"],
                                 "imp": r["imp"][0]["text"] if r["name"] != "rpd" else "",
                                 "imp_value": r["imp"][0]["value"] if r["name"] != "rpd" else None})
    return list(cards.values())


def _estimators(data: RunData) -> list[dict]:
    out = []
    for name in estimator_order(data.estimators):
        e = data.estimators[name]
        m = e.meta
        cfg = m.get("config")
        robot = m.get("robot") if isinstance(m.get("robot"), dict) else {}
        model = str(robot.get("model") or "")
        if robot.get("calibration"):
            sha = str(robot.get("calibration_sha256") or "")[:12]
            model += f" + {Path(str(robot['calibration'])).name}" + (f" ({sha})" if sha else "")
        elif model:
            model += " (nominal)"
        out.append({"name": name, "label": e.label, "plugin": fmt_value(m.get("name", name)),
                    "model": model or DASH, "version": fmt_value(m.get("version")),
                    "package": fmt_value(m.get("package")), "config_hash": str(m.get("config_hash", ""))[:16],
                    "config": json.dumps(cfg, indent=1, sort_keys=True) if cfg not in (None, {}) else "defaults",
                    "rows": e.n_rows, "span": f"{e.span_s:.2f}",
                    "rate": DASH if e.rate_hz is None else f"{e.rate_hz:.1f}",
                    "extras": ", ".join(x for x in (["covariance"] if e.has_cov else []) + e.nis_columns)})
    return out


def _run_fields(data: RunData) -> list[tuple[str, str]]:
    doc = data.run_toml
    rows = [("run folder", str(data.root.resolve())), ("path", fmt_value(doc.get("path"))),
            ("feed", f"{fmt_value(doc.get('feed_mm_s'))} mm/s" if doc.get("feed_mm_s") is not None else DASH),
            ("repetition", fmt_value(doc.get("repetition", 1))), ("robot model", fmt_value(doc.get("robot"))),
            ("calibration", fmt_value(doc.get("calibration")) if doc.get("calibration") else "none (nominal model)"),
            ("tool", fmt_value(doc.get("tool", "sensing-unit"))),
            ("simulated", "yes" if doc.get("simulated") else "no")]
    if doc.get("seed") is not None:
        rows.append(("seed", fmt_value(doc.get("seed"))))
    if doc.get("description"):
        rows.append(("description", fmt_value(doc.get("description"))))
    if data.waypoints_source:
        rows.append(("waypoints", data.waypoints_source))
    rows.append(("written by", f"fusionctl {fmt_value(doc.get('fusionctl_version', DASH))}"))
    return rows


def render_run(data: RunData, figures: list, *, recording: str | None, embed: bool = False,
               recorded: bool = True) -> str:
    """The run report's index.html: figures from figures/<id>.png, or ``embed``ded as data
    URIs; ``recording`` is the recording's file name beside the page (None: none written;
    ``recorded`` says whether one was asked for, else the page says how to make it)."""
    tables = _metrics_tables(data)
    assoc = data.metrics.get("association") if isinstance(data.metrics.get("association"), dict) else None
    ctx = {
        "title": f"{data.name}: fusionctl run report",
        "name": data.name, "run_fields": _run_fields(data), "summary": _summary(data, tables),
        "metrics_tables": tables, "iso": _iso_table(data.metrics), "timing": _timing_rows(data),
        "timing_reference": (data.timing or {}).get("reference", "robot"),
        "has_truth_clocks": bool((data.truth_meta or {}).get("clocks")),
        "registration": _registration(data), "association": assoc, "nis": _nis_rows(data),
        "figures": figures, "estimators": _estimators(data), "sources": data.sources,
        "stage_versions": sorted(data.stage_versions.items()),
        "missing": data.missing, "warnings": data.warnings, "recording": recording,
        "recorded": recorded, "embed": embed,
        "rerun_version": _rerun_version(), "run_dir": str(data.root.resolve()),
        "reference": str(data.metrics.get("reference", "tracker")),
    }
    return env().get_template("run.html.j2").render(**ctx)


def _rerun_version() -> str:
    """The installed rerun-sdk's version, from its package metadata: importing the SDK for
    it cost a report worker's first run report 0.4 CPU-s."""
    try:
        return importlib.metadata.version("rerun-sdk")
    except importlib.metadata.PackageNotFoundError:  # the page still renders without it
        return "unknown"


# --------------------------------------------------------------------------- campaign context
def fmt_stat_um(stat) -> str:
    """mean ± std over repetitions in µm ("52.82 ± 1.03"); only the mean for one repetition."""
    if stat is None:
        return DASH
    if stat.std is None:
        return fmt_um(stat.mean)
    return f"{fmt_um(stat.mean)} ± {fmt_um(stat.std)}"


def _href(from_dir: Path, target: Path | None) -> str | None:
    if target is None:
        return None
    rel = os.path.relpath(target, from_dir)
    return "/".join(quote(p) for p in Path(rel).parts)


_REF_TITLES = {"tracker": "the tracker (the campaign's registration)",
               "tracker-nominal-registration": "the tracker (registration fitted with the nominal model "
                                               "at the calibration dwells, independent of the calibration)",
               "truth": "the truth (simulation only)"}


def _pm_um(mean: Any, std: Any) -> str:
    return fmt_um(mean) if _finite(std) is None else f"{fmt_um(mean)} ± {fmt_um(std)}"


def attribution_tables(attribution: list[dict]) -> list[dict]:
    """The campaign page's gain tables: per group and reference, one row per (kind, estimator,
    metric) and one cell per axis, "Δ µm ± s (p %)" against the baseline named in the cell."""
    tables = []
    for block in attribution:
        rows: dict[tuple, dict] = {}
        for r in block["rows"]:
            key = (r["kind"], r["estimator"], r["metric"])
            row = rows.setdefault(key, {"kind": r["kind"], "estimator": r["estimator"], "metric": r["metric"],
                                        "cells": {}})
            pct = "" if r["percent"] is None else f" ({r['percent']:+.0f} %" + (
                "" if r["percent_std"] is None else f" ± {r['percent_std']:.0f}") + ")"
            row["cells"][r["axis"]] = {"text": _pm_um(r["delta_m"], r["delta_std_m"]) + pct,
                                       "baseline": r["baseline"], "value": r["delta_m"], "n": r["n"]}
        tables.append({"group": block["group"], "reference": block["reference"],
                       "ref_title": _REF_TITLES.get(block["reference"], block["reference"]),
                       "rows": sorted(rows.values(), key=lambda x: (x["kind"] != "calibration", x["estimator"],
                                                                    x["metric"]))})
    return tables


def paper_tables(comparison: list[dict]) -> list[dict]:
    """The paper-comparison tables: our Std, RMSE, maxAE (x, y) beside the paper's Std."""
    out = []
    for block in comparison:
        rows = []
        for r in block["rows"]:
            cells = [_pm_um(r[m]["mean_m"], r[m]["std_m"]) if r[m] else DASH for m in ("std_m", "rmse_m", "maxae_m")]
            ours = r["std_m"]["mean_m"] if r["std_m"] else None
            ratio = DASH if ours is None else f"{ours / r['paper_std_m']:.2f}"
            rows.append({"estimator": r["estimator"], "paper": r["paper_estimator"], "axis": r["axis"],
                         "paper_std": fmt_um(r["paper_std_m"]), "cells": cells, "ratio": ratio})
        out.append({**block, "rows": rows})
    return out


def render_campaign(camp, agg, figures: list, *, attribution: list | None = None,
                    comparison: list | None = None, embed: bool = False) -> str:
    """The campaign report's index.html."""
    report_dir = camp.root / "report"
    refs = ["tracker"] + (["truth"] if any(g.stats.get("truth") for g in agg.groups) else [])
    std_tables = []
    for ref in refs:
        for path in agg.paths:
            groups = [g for g in agg.groups_of(path) if g.stats.get(ref)]
            if not groups:
                continue
            names = estimator_order(e for g in groups for e in g.stats.get(ref, {}))
            rows = []
            for axis in ("x", "y", "z"):          # z is not in the paper's tables (labelled so)
                for n in names:
                    rows.append({"axis": axis, "name": n, "cells": [
                        {"text": fmt_stat_um(g.stat(ref, n, axis, "std_m")),
                         "value": g.stat(ref, n, axis, "std_m").mean if g.stat(ref, n, axis, "std_m") else None,
                         "n": g.stat(ref, n, axis, "std_m").n if g.stat(ref, n, axis, "std_m") else 0}
                        for g in groups]})
            std_tables.append({"ref": ref, "path": path, "feeds": [g.feed_mm_s for g in groups], "rows": rows})
    group_rows = []
    for g in agg.groups:
        est_rows = []
        for n in g.estimators:
            axes = [{"axis": a, "cells": [fmt_stat_um(g.stat("tracker", n, a, m)) for m, _ in METRICS]}
                    for a in AXES if g.stats.get("tracker", {}).get(n, {}).get(a)]
            imps = {m: g.improvement("tracker", n, "3d", m) if n != "rpd" else None
                    for m in ("rmse_m", "maxae_m", "std_m")}
            est_rows.append({"name": n, "axes": axes, "imp": imps})
        iso_keys = []
        iso_names = list(g.estimators) + [n for n, _ in ISO_MEASURED if n in g.iso]
        for n in iso_names:
            for k in g.iso.get(n, {}):
                if k not in iso_keys:
                    iso_keys.append(k)
        iso_keys = [k for k in _ISO_ORDER if k in iso_keys] + sorted(k for k in iso_keys if k not in _ISO_ORDER)
        iso_rows = [{"name": n, "cells": [_iso_stat(k, g.iso.get(n, {}).get(k)) for k in iso_keys]}
                    for n in iso_names if g.iso.get(n)]
        fig = next((f for f in figures if f.id == f"bars_{g.file_key}"), None)
        group_rows.append({"group": g, "rows": est_rows, "figure": fig,
                           "iso_heads": [_iso_head(k) for k in iso_keys], "iso_rows": iso_rows,
                           "anchor": "g-" + g.file_key})
    runs = []
    for r in camp.runs:
        rmse = {}
        if r.metrics:
            for n, e in (r.metrics.get("estimators") or {}).items():
                rmse[n] = fmt_um(((e.get("axes") or {}).get("3d") or {}).get("rmse_m"))
        runs.append({"run": r, "href": _href(report_dir, r.report), "rmse": rmse,
                     "mode": ((r.metrics or {}).get("registration") or {}).get("mode", DASH)})
    ctx = {
        "title": f"{camp.name}: fusionctl campaign report", "camp": camp, "agg": agg, "refs": refs,
        "std_tables": std_tables, "groups": group_rows, "runs": runs,
        "failed": [r for r in camp.runs if r.status not in ("ok", "partial", "reference")],
        "n_reference": sum(r.status == "reference" for r in camp.runs),
        "n_ok": sum(r.status in ("ok", "partial") for r in camp.runs),
        "n_partial": sum(r.status == "partial" for r in camp.runs),
        "failed_stages": sorted(camp.failed_stages,
                                key=lambda f: (f["run"] is None, f["run"] or "", f["stage"])),
        "estimators": agg.estimators,
        "overview": next((f for f in figures if f.id == "overview"), None),
        "root": str(camp.root.resolve()), "fmt_stat_um": fmt_stat_um,
        "gain_tables": attribution_tables(attribution or []), "paper_tables": paper_tables(comparison or []),
        "sweep_figures": [f for f in figures if f.id.startswith("sweep_")], "embed": embed,
    }
    return env().get_template("campaign.html.j2").render(**ctx)


def _iso_stat(k: str, st) -> str:
    if st is None:
        return DASH
    unit, scale = _iso_unit(k)
    scale = 1.0 if scale is None else scale
    text = f"{st.mean * scale:.2f}"
    return text + (f" ± {st.std * scale:.2f}" if st.std is not None else "")


def render_sweep(doc: dict, series: list, figures: list, points: list[dict], root: Path, *,
                 embed: bool = False) -> str:
    """The sweep report's index.html: the figures of ``series`` and a table per swept key."""
    tables = []
    for ser in series:
        names = [n for n, per in ser.errors.items() if any(per)]
        fused = [n for n, per in ser.gains.items() if any(per)]

        def cell(p):
            if not p:
                return DASH
            return _pm_um(float(np.mean(p)), float(np.std(p, ddof=1)) if len(p) > 1 else None)

        rows = []
        for i, x in enumerate(ser.x):
            rows.append({"x": x, "errors": [cell(ser.errors[n][i]) for n in names],
                         "gains": [{"text": cell(ser.gains[n][i]), "baseline": ser.baselines[n][i]} for n in fused]})
        tables.append({"key": ser.key, "names": names, "fused": fused, "rows": rows})
    ctx = {"title": f"{doc.get('name')}: fusionctl sensitivity study", "name": doc.get("name"),
           "root": str(root.resolve()), "matrix": doc.get("matrix"), "parameters": doc.get("parameters", []),
           "points": points, "figures": figures, "tables": tables,
           "metric": series[0].metric.removesuffix("_m").upper() + " (3-D)" if series else "RMSE (3-D)",
           "reference": series[0].reference if series else "truth", "realism": doc.get("realism") or "see the pipeline",
           "embed": embed}
    return env().get_template("sweep.html.j2").render(**ctx)
