"""Reading a campaign folder into the report's model (``CampaignData``): every run with
its status, error and metrics; which run reports are stale; what each estimator is
(``campaign_roles``) and the campaign's evidence (gain attribution, paper comparison).

    load_campaign(root) -> CampaignData
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from fusionctl.errors import FusionError, ReportError
from fusionctl.report import aggregate
from fusionctl.report.inputs import check_metric_table, read_json_object
from fusionctl.report.model import SCORED, CampaignData, CampaignRun
from fusionctl.rundir import RunDir, read_run_toml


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
    spec = read_json_object(root / "campaign.json") or {}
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
    summary_doc = read_json_object(root / "campaign-summary.json") or {}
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
                    run.metrics = read_json_object(mfile)
                    check_metric_table(run.metrics, mfile)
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


def report_is_stale(d: Path, product: Path | None = None) -> bool:
    """True when run folder ``d`` has no ``product`` (default: report/index.html) or one older
    than any of the run's inputs."""
    index = d / "report" / "index.html" if product is None else product
    if not index.is_file():
        return True
    built = index.stat().st_mtime
    inputs = [d / "run.toml", d / "timing.json", RunDir(d).truth, d / "evaluation" / "metrics.json",
              d / "evaluation" / "registration.json"]
    inputs += list((d / "estimates").glob("*.parquet")) + list((d / "aligned").glob("*.parquet"))
    return any(p.is_file() and p.stat().st_mtime > built for p in inputs)


def campaign_roles(root: Path, labels) -> dict:
    """What each estimator label of a campaign is (plugin, model), from the pipeline.toml the
    campaign keeps beside its runs; guessed from the labels when that file is missing or unreadable."""
    try:
        doc = tomllib.loads((Path(root) / "pipeline.toml").read_text(encoding="utf-8"))
        top = doc.get("calibration")
        entries = [(e.get("label", e["name"]), e["name"], e.get("calibration", top))
                   for e in doc.get("estimators", []) if isinstance(e, dict) and isinstance(e.get("name"), str)]
    except (OSError, ValueError, tomllib.TOMLDecodeError):
        entries = []
    return aggregate.estimator_roles(entries) if entries else aggregate.default_roles(labels)


def campaign_evidence(camp: CampaignData, agg=None) -> dict[str, Any]:
    """The gain attribution and the paper comparison of a campaign (JSON-able; the campaign
    report and campaign-summary.json show them)."""
    if agg is None:
        agg = aggregate.aggregate([(r.path, r.feed_mm_s, r.repetition, r.name, r.metrics) for r in camp.scored])
    roles = campaign_roles(camp.root, agg.estimators)
    ekf = next((n for n in ("ekf-paper", "ekf") if n in agg.estimators), "ekf-paper")
    return {"attribution": aggregate.attribution(agg, roles), "paper": aggregate.paper_comparison(agg, ekf),
            "roles": {k: {"plugin": v.plugin, "fused": v.fused, "model": v.model} for k, v in roles.items()}}

