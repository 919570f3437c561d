"""The campaign summary: what each stage of each run did, timings, disk use; ``campaign-summary.json``.

The campaign report reads ``<root>/campaign-summary.json``; its JSON shape is
``fusionctl schema campaign-summary``.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import fusionctl.campaign.stages as stage_functions
from fusionctl import __version__
from fusionctl.campaign.discover import RunPlan
from fusionctl.campaign.graph import OK, Node, NodeState
from fusionctl.campaign.pipeline import Pipeline
from fusionctl.campaign.plan import CAMPAIGN, node_id
from fusionctl.campaign.root import SUMMARY
from fusionctl.campaign.timeline import timeline
from fusionctl.io.atomic import write_text


@dataclass
class Summary:
    """What a campaign did: per run and campaign stage, computed / skipped / failed / blocked."""

    pipeline: str
    root: Path
    runs: dict[str, dict[str, Any]]
    campaign: dict[str, dict[str, Any]]
    failed: list[dict[str, Any]]
    elapsed_s: float
    computed_stages: int
    skipped_stages: int
    blocked_stages: int
    report: str | None = None
    executor: str = "local"
    tracebacks: dict[str, str] = field(default_factory=dict)   # node id -> traceback (not in the JSON)
    timeline: dict[str, Any] | None = None      # fusionctl.campaign.timeline.timeline of this invocation

    @property
    def ok(self) -> bool:
        return not self.failed

    def stage_seconds(self) -> dict[str, float]:
        """Seconds spent per kind of stage (an estimator by its label), summed over the runs and
        the campaign stages; a skipped stage counts 0."""
        out: dict[str, float] = {}
        for entries in [run["stages"] for run in self.runs.values()] + [self.campaign]:
            for stage, st in entries.items():
                out[stage] = out.get(stage, 0.0) + float(st.get("elapsed_s") or 0.0)
        return {k: round(v, 3) for k, v in sorted(out.items())}

    def to_json(self) -> dict[str, Any]:
        return {"pipeline": self.pipeline, "root": str(self.root), "ok": self.ok, "runs": self.runs,
                "campaign": self.campaign, "failed": self.failed, "elapsed_s": round(self.elapsed_s, 3),
                "stage_seconds": self.stage_seconds(), "disk": disk_usage(self.root, self.runs),
                "computed_stages": self.computed_stages, "skipped_stages": self.skipped_stages,
                "blocked_stages": self.blocked_stages, "report": self.report, "executor": self.executor,
                "timeline": self.timeline, "fusionctl_version": __version__}


# What a run folder holds before ingest: raw/, run.toml and, simulated, truth/ (older runs: truth.parquet).
RUN_INPUTS = ("raw", "run.toml", "truth", "truth.parquet")


def _bytes_under(path: Path) -> int:
    """Bytes of the files under ``path`` (a file: its size; missing: 0), links not followed."""
    if path.is_file():
        return path.stat().st_size
    total = 0
    for dirpath, _dirs, files in os.walk(path):
        for f in files:
            with contextlib.suppress(OSError):
                total += os.lstat(os.path.join(dirpath, f)).st_size
    return total


def disk_usage(root: Path, runs: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Bytes on disk: the whole campaign root, and over its run folders the raw files
    (``raw/``) and what the stages derived from them (all but raw/, run.toml and the
    simulator's truth); ``derived_over_raw`` is their ratio."""
    raw = derived = 0
    for run in runs.values():
        d = Path(run["dir"])
        if not d.is_dir():
            continue
        run_raw = _bytes_under(d / "raw")
        raw += run_raw
        derived += _bytes_under(d) - run_raw - sum(_bytes_under(d / n) for n in RUN_INPUTS[1:])
    return {"root_bytes": _bytes_under(Path(root)), "raw_bytes": raw, "derived_bytes": derived,
            "derived_over_raw": round(derived / raw, 3) if raw else None}


def build_summary(pipe: Pipeline, root: Path, nodes: list[Node], states: dict[str, NodeState],
                  runs: list[RunPlan], t0: float, executor: str, workers: int | None = None) -> Summary:
    """The Summary of ``nodes`` in ``states`` (a node without a state is left out); ``t0`` the
    campaign's start (``time.perf_counter``); ``workers``: the executor's capacity (for the timeline)."""
    elapsed = time.perf_counter() - t0
    started_at = time.time() - elapsed
    run_doc: dict[str, dict[str, Any]] = {}
    for r in runs:
        run_doc[r.name] = {"status": "ok", "dir": str(r.dir), "reference": r.reference, "error": None,
                           "errors": [], "stages": {},
                           # a run folder outside the root: processed as the copy in "dir"
                           "source": str(r.source.dir) if r.source is not None else None,
                           "copied_files": len(r.copied)}
    camp: dict[str, dict[str, Any]] = {}
    failed = []
    tbs: dict[str, str] = {}
    counts = {"computed": 0, "skipped": 0, "blocked": 0}
    for n in nodes:
        st = states.get(n.id)
        if st is None:
            continue
        status = st.status
        if status in counts:
            counts[status] += 1
        entry = {"status": status, "elapsed_s": round(st.elapsed_s, 3)}
        if st.started_at is not None and st.ended_at is not None:
            entry.update(start_s=round(st.started_at - started_at, 3), end_s=round(st.ended_at - started_at, 3),
                         cpu_s=round(st.cpu_s, 3), worker=st.worker)
        if st.error:
            entry["error"] = st.error
        if n.run is None:
            camp[n.stage] = entry
        else:
            doc = run_doc.setdefault(n.run, {"status": "ok", "dir": str(n.base), "reference": False,
                                             "error": None, "errors": [], "stages": {}})
            doc["stages"][n.stage] = entry
            if status in ("failed", "blocked"):
                doc["errors"].append(f"{n.stage}: {st.error}")
                if doc["error"] is None:
                    doc["error"] = f"{n.stage}: {st.error}"
        if status == "failed":
            failed.append({"run": n.run, "stage": n.stage, "error": st.error})
            if st.traceback:
                tbs[n.id] = st.traceback
    for doc in run_doc.values():
        if doc["errors"]:
            # "partial": scored (metrics.json holds the estimators that succeeded), yet
            # something of the run failed, e.g. one estimator or its report.
            key = doc["stages"].get("ingest" if doc["reference"] else "evaluate", {}).get("status")
            doc["status"] = "partial" if key in OK else "failed"
    report = None
    rep = states.get(node_id(CAMPAIGN, "campaign-report"))
    if rep is not None and rep.status in OK:
        report = str(root / "report" / "index.html")
    line = timeline([n for n in nodes if n.id in states], states, workers=workers or 1, started_at=started_at,
                    wall_s=elapsed)
    return Summary(pipeline=pipe.name, root=root, runs=run_doc, campaign=camp, failed=failed,
                   elapsed_s=elapsed, computed_stages=counts["computed"],
                   skipped_stages=counts["skipped"], blocked_stages=counts["blocked"], report=report,
                   executor=executor, tracebacks=tbs, timeline=line)


def write_summary(root: Path, summary: Summary, evidence: dict[str, Any] | None = None) -> Path:
    """``<root>/campaign-summary.json`` (read by the campaign report); ``evidence``: the
    campaign's evidence when the caller has it (else it is computed or kept, ``_evidence``)."""
    path = root / SUMMARY
    doc = summary.to_json()
    doc["evidence"] = evidence if evidence is not None else summary_evidence(root, summary)
    try:       # plain values but a fresh evidence's numpy numbers: json_safe (numpy) only then
        text = json.dumps(doc, indent=1, sort_keys=True, allow_nan=False)
    except (TypeError, ValueError):
        from fusionctl.jsonsafe import json_safe

        text = json.dumps(json_safe(doc), indent=1, sort_keys=True)
    write_text(path, text + "\n")
    return path


def summary_evidence(root: Path, summary: Summary) -> dict[str, Any] | None:
    """The campaign's evidence (``stages.evidence``) for ``summary``. When this invocation ran
    no stage, every output is the one the last summary's evidence was computed from: that is
    kept, as computing it imports the report stack (most of a no-change rerun's time through
    the CLI)."""
    if summary.computed_stages == 0 and not summary.failed:
        with contextlib.suppress(OSError, ValueError):
            old = json.loads((Path(root) / SUMMARY).read_text(encoding="utf-8"))
            if isinstance(old, dict) and "evidence" in old and old.get("fusionctl_version") == __version__:
                return old["evidence"]
    return stage_functions.evidence(root)


__all__ = ["RUN_INPUTS", "Summary", "build_summary", "disk_usage", "summary_evidence", "write_summary"]
