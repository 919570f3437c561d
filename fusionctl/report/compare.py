"""Two results side by side (``fusionctl compare A B``), in the spirit of evo_res.

A and B are each a campaign root (every run below it with evaluation/metrics.json) or a
single run. Per path and feed, estimator, reference (tracker, and truth where both have
it), axis and statistic: A's value, B's value (averaged over the repetitions as the
campaign summary does, ``fusionctl.core.metrics.aggregate_repetitions``), B - A and
100 (B - A) / A. Lengths in metres.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from fusionctl import __version__
from fusionctl.core.metrics import aggregate_repetitions
from fusionctl.errors import DataError, EvaluationError
from fusionctl.rundir import RunDir

AXES = ("x", "y", "z", "3d")
STATS = ("rmse_m", "std_m", "maxae_m", "mean_m")


def _metrics_files(target: Path) -> list[Path]:
    own = RunDir(target).evaluation / "metrics.json"
    if own.is_file():
        return [own]
    found = sorted(target.glob("*/evaluation/metrics.json")) + sorted(target.glob("*/*/evaluation/metrics.json"))
    if not found:
        raise DataError(f"no evaluated run in {target} (no evaluation/metrics.json in it or below it); "
                        "run `fusionctl evaluate` or `fusionctl campaign` first", file=target)
    return found


def load_side(target: str | Path) -> dict[tuple[str, float | None], dict[str, Any]]:
    """{(path, feed): {"tracker": aggregate, "truth": aggregate or None, "runs": [names]}} of ``target``."""
    groups: dict[tuple[str, float | None], list[dict]] = {}
    for f in _metrics_files(Path(target)):
        try:
            doc = json.loads(f.read_text())
        except json.JSONDecodeError as exc:
            raise EvaluationError(f"invalid JSON: {exc.msg}", file=f, line=exc.lineno) from None
        groups.setdefault((str(doc.get("path")), doc.get("feed_mm_s")), []).append(doc)
    return {key: {"runs": [d.get("run") for d in docs],
                  "tracker": aggregate_repetitions(docs, part="axes"),
                  "truth": aggregate_repetitions(docs, part="truth")}
            for key, docs in groups.items()}


def _mean(agg: dict[str, Any], estimator: str, axis: str, stat: str) -> float | None:
    return agg.get(estimator, {}).get("axes", {}).get(axis, {}).get(stat, {}).get("mean")


def compare(a: str | Path, b: str | Path) -> dict[str, Any]:
    """The comparison document (``fusionctl compare --json``; docs/report.md gives its shape)."""
    side_a, side_b = load_side(a), load_side(b)
    rows = []
    keys = sorted(set(side_a) | set(side_b), key=lambda k: (k[0], k[1] or 0.0))
    for path, feed in keys:
        ga, gb = side_a.get((path, feed), {}), side_b.get((path, feed), {})
        for reference in ("tracker", "truth"):
            agg_a, agg_b = ga.get(reference) or {}, gb.get(reference) or {}
            names = sorted(set(agg_a) | set(agg_b), key=lambda n: (n != "rpd", n))
            for name in names:
                for axis in AXES:
                    row: dict[str, Any] = {"path": path, "feed_mm_s": feed, "estimator": name,
                                           "reference": reference, "axis": axis}
                    for stat in STATS:
                        va, vb = _mean(agg_a, name, axis, stat), _mean(agg_b, name, axis, stat)
                        diff = vb - va if va is not None and vb is not None else None
                        row[stat] = {"a": va, "b": vb, "diff": diff,
                                     "change_percent": 100.0 * diff / va if diff is not None and va else None}
                    rows.append(row)
    groups = [{"path": p, "feed_mm_s": f, "runs_a": side_a.get((p, f), {}).get("runs", []),
               "runs_b": side_b.get((p, f), {}).get("runs", [])} for p, f in keys]
    return {"fusionctl_version": __version__, "a": str(a), "b": str(b), "statistics": list(STATS),
            "groups": groups, "rows": rows}


def table_lines(doc: dict[str, Any], stat: str = "rmse_m", reference: str = "tracker") -> list[str]:
    """The terminal table of one statistic (micrometres): per path, estimator and axis, A, B, B-A, %."""
    def um(v):
        return "–" if v is None else f"{v * 1e6:.2f}"

    head = f"{'path and feed':<22} {'estimator':<16} {'axis':<4} {'A':>10} {'B':>10} {'B-A':>10} {'change':>8}"
    lines = [f"{stat.replace('_m', '').upper()} against the {reference} (um); A = {doc['a']}, B = {doc['b']}", head]
    for r in doc["rows"]:
        if r["reference"] != reference:
            continue
        c = r[stat]
        pct = "–" if c["change_percent"] is None else f"{c['change_percent']:+.1f} %"
        feed = f" {r['feed_mm_s']:g} mm/s" if r["feed_mm_s"] is not None else ""
        lines.append(f"{(r['path'] + feed):<22} {r['estimator']:<16} {r['axis']:<4} {um(c['a']):>10} "
                     f"{um(c['b']):>10} {um(c['diff']):>10} {pct:>8}")
    return lines


def render_html(doc: dict[str, Any]) -> str:
    """The comparison page (reports/compare.html.j2: autoescaped, the reports' stylesheet)."""
    from fusionctl.report.render import env  # jinja2: only the HTML page needs it

    names = {"rmse_m": "RMSE", "std_m": "Std", "maxae_m": "maxAE"}
    tables = []
    for reference in ("tracker", "truth"):
        for stat, label in names.items():
            rows = []
            for r in doc["rows"]:
                if r["reference"] != reference:
                    continue
                c = r[stat]
                if c["a"] is None and c["b"] is None:
                    continue
                feed = f" {r['feed_mm_s']:g} mm/s" if r["feed_mm_s"] is not None else ""
                rows.append({"group": r["path"] + feed, "estimator": r["estimator"], "axis": r["axis"],
                             "a": c["a"], "b": c["b"], "diff": c["diff"],
                             "pct": "–" if c["change_percent"] is None else f"{c['change_percent']:+.1f} %",
                             "cls": "" if not c["diff"] else ("better" if c["diff"] < 0 else "worse")})
            if rows:
                tables.append({"id": f"{stat}-{reference}", "title": f"{label} against the {reference}",
                               "rows": rows})
    return env().get_template("compare.html.j2").render(title="fusionctl comparison", doc=doc, tables=tables)


def headline_lines(target: str | Path) -> list[str]:
    """Per path and feed, each estimator's 3-D RMSE (um, mean over repetitions) against the tracker
    and the truth (simulated runs): what `fusionctl demo` prints."""
    side = load_side(target)
    lines = [f"{'path and feed':<22} {'estimator':<16} {'3-D RMSE vs tracker':>20} {'vs truth':>10}   (um)"]
    for (path, feed), g in sorted(side.items(), key=lambda kv: (kv[0][0], kv[0][1] or 0.0)):
        label = path + (f" {feed:g} mm/s" if feed is not None else "")
        names = sorted(set(g["tracker"]) | set(g["truth"]), key=lambda n: (n != "rpd", n))
        for name in names:
            tr, tt = _mean(g["tracker"], name, "3d", "rmse_m"), _mean(g["truth"], name, "3d", "rmse_m")
            lines.append(f"{label:<22} {name:<16} {'–' if tr is None else f'{tr * 1e6:.2f}':>20} "
                         f"{'–' if tt is None else f'{tt * 1e6:.2f}':>10}")
            label = ""
    return lines
