"""``run_campaign``: plan a pipeline's stage graph over its runs and run it incrementally.

The steps (each in a module of its own): find the runs (``discover``), check and lock the
root (``root``), plan the graph (``plan``), run it on an executor (``graph``,
``executors``), write the summary (``summary``). Nothing is written outside the root: a
``[runs]`` folder outside it is copied in (its inputs) and processed there (``copyin``).
A pipeline with a ``[sweep]`` runs one campaign per point (``run_sweep``).
"""

from __future__ import annotations

import contextlib
import json
import time
from pathlib import Path

import fusionctl.campaign.cache as cache
import fusionctl.campaign.copyin as copyin
import fusionctl.campaign.stages as stage_functions
from fusionctl import __version__
from fusionctl.campaign.discover import RunPlan, discover_runs, simulated_runs
from fusionctl.campaign.executors import make_executor
from fusionctl.campaign.graph import NodeState, run_graph
from fusionctl.campaign.pipeline import (Pipeline, check_calibrate_options, check_estimators, check_simulate,
                                         load_pipeline, point_pipeline, sweep_points, validation_key)
from fusionctl.campaign.plan import CAMPAIGN, plan_graph
from fusionctl.campaign.root import (MARKER, SWEEP, check_outputs, check_root, clean_state_temporaries, lock_root,
                                     prune_estimates, read_marker, write_campaign_json)
from fusionctl.campaign.summary import Summary, build_summary, summary_evidence, write_summary
from fusionctl.campaign.tasks import StageFunctions, default_stages
from fusionctl.config import config_hash
from fusionctl.errors import FusionError
from fusionctl.io.atomic import RUN_LOCK, clean_temporaries, dir_lock, write_text
from fusionctl.progress import Progress, emit
from fusionctl.rundir import read_run_toml


class _RunBusy(Exception):
    """A run's ingest lock is held (by an ingest outside this campaign)."""


def run_campaign(pipeline: str | Path | Pipeline, root: str | Path, *, jobs: int | None = None,
                 executor: str = "local", scheduler: str | None = None, force: bool = False,
                 progress: Progress | None = None, stages: StageFunctions | None = None) -> Summary:
    """Run every stage of ``pipeline`` over its runs under ``root``; stages already up to date are skipped.

    ``jobs`` local worker processes (default: the machine's cores), or ``executor="dask"``
    with ``scheduler`` an address of a running Dask scheduler. ``force`` recomputes every
    stage but the simulation (remade only when its spec changes). ``progress`` gets the
    campaign's events (``fusionctl.progress``: a "pending" state per planned stage, "start",
    a "state" at every change of a stage's state, "tick" while waiting) and the copy-in notes.
    Raises ConfigError for a bad pipeline/root/options; stage failures are in the Summary.
    """
    t0 = time.perf_counter()
    given = isinstance(pipeline, Pipeline)
    pipe = pipeline if given else load_pipeline(pipeline, check_estimators=False, check_simulate=False)
    stages = stages or default_stages()
    root = Path(root).resolve()
    marker = read_marker(root)
    checked = validation_key(pipe)
    cached = marker.get("validated") == checked and marker.get("pipeline") == pipe.name
    if not given and not cached:
        # Importing the simulator and every plugin costs seconds: done once per change of the
        # pipeline file, the installed plugins or fusionctl; the result is kept in the marker.
        check_simulate(pipe)
        check_estimators(pipe)
        check_calibrate_options(pipe)
    if pipe.sweep is not None:
        return run_sweep(pipe, root, jobs=jobs, executor=executor, scheduler=scheduler, force=force,
                         progress=progress, stages=stages, t0=t0)
    if pipe.simulate is None:
        runs = discover_runs(pipe, root)
    else:
        runs = simulated_runs(pipe, root, marker.get("simulated_runs") if cached else None)
    check_root(pipe, root, runs)
    check_outputs(root, runs)
    plan = plan_graph(pipe, root, runs, stages)       # config errors before anything is touched
    exe = make_executor(executor, jobs=jobs, scheduler=scheduler)
    try:
        with lock_root(root):
            # A Pipeline object handed in was validated (or not) by the caller: not recorded as checked.
            new_marker = {"pipeline": pipe.name, "file": str(pipe.file),
                          "validated": checked if (cached or not given) else None}
            if pipe.simulate is not None:
                new_marker["simulated_runs"] = [[r.name, r.path, r.feed_mm_s, r.repetition] for r in runs]
            if marker != new_marker:
                write_text(cache.state_dir(root) / MARKER, json.dumps(new_marker, indent=1) + "\n")
            clean_state_temporaries(root)
            copy_in(runs, progress)
            for run in runs:
                if run.dir.is_dir():
                    # not under an ingest of the run that runs outside the campaign: its files
                    with contextlib.suppress(_RunBusy), dir_lock(run.dir, RUN_LOCK, busy=_RunBusy):
                        clean_temporaries(run.dir)
            write_campaign_json(pipe, root, runs)
            prune_estimates(pipe, runs)
            live: dict[str, NodeState] = {}

            def summary_now() -> Summary:
                return build_summary(pipe, root, plan, live, runs, t0, exe.name, exe.capacity)

            before_report: dict = {}

            def write_summary_before_report(ok_deps):
                # The campaign report reads campaign-summary.json: write it when every run is done.
                # Every other stage has finished (all are upstream of the report): the final
                # summary keeps this evidence rather than computing it again.
                summary = summary_now()
                before_report["evidence"] = summary_evidence(root, summary)
                write_summary(root, summary, before_report["evidence"])
                return {}

            def summary_inputs():
                s = summary_now()
                # What the report shows of the statuses (not timings, not skipped-vs-computed).
                return {"statuses": config_hash({
                    "runs": {k: [v["status"], v["errors"]] for k, v in s.runs.items()},
                    "campaign": {k: v.get("error") for k, v in s.campaign.items()
                                 if v["status"] in ("failed", "blocked")}})}

            for n in plan:
                if n.stage == "campaign-report":
                    n.prepare = write_summary_before_report
                    n.extra_inputs = summary_inputs

            def on_change(node, st):
                live[node.id] = st
                emit(progress, node.stage, "state", item=node.run or "", status=st.status, seconds=st.elapsed_s)

            for n in plan:
                emit(progress, n.stage, "state", item=n.run or "", status="pending")
            emit(progress, CAMPAIGN, "start", total=len(plan), message=pipe.name)
            on_idle = (lambda: emit(progress, CAMPAIGN, "tick")) if progress is not None else None
            states = run_graph(plan, exe, version=cache.code_version(), force=force, on_change=on_change,
                               on_idle=on_idle)
            summary = build_summary(pipe, root, plan, states, runs, t0, exe.name, exe.capacity)
            write_summary(root, summary, before_report.get("evidence"))
            return summary
    finally:
        exe.close()


def copy_in(runs: list[RunPlan], progress: Progress | None = None) -> None:
    """Make or update the copies of the runs that lie outside the root (``RunPlan.source``);
    ``progress`` gets a "copy-in" note per run whose files were copied."""
    for r in runs:
        if r.source is None:
            continue
        info = None
        with contextlib.suppress(FusionError):   # an unreadable run.toml is copied as it is: ingest reports it
            info = read_run_toml(r.source.dir)
        r.copied = copyin.sync_copy(r.source.dir, r.dir, info)
        if r.copied:
            emit(progress, "copy-in", "note", item=r.name,
                 message=copyin.copy_message(r.name, r.source.dir, r.dir, len(r.copied)))


def run_sweep(pipe: Pipeline, root: Path, *, t0: float, **kw) -> Summary:
    """Every point of ``pipe``'s [sweep] as a campaign of its own under ``<root>/points/<point>``
    (cached per point like any campaign), then ``<root>/sweep.json`` and the sweep report."""
    root.mkdir(parents=True, exist_ok=True)
    points = []
    merged = Summary(pipeline=pipe.name, root=root, runs={}, campaign={}, failed=[], elapsed_s=0.0,
                     computed_stages=0, skipped_stages=0, blocked_stages=0, executor=kw.get("executor", "local"))
    for point in sweep_points(pipe.sweep):
        folder = root / "points" / stage_functions.file_slug(point.name)
        s = run_campaign(point_pipeline(pipe, point), folder, **kw)
        points.append({"name": point.name, "values": [[k, v] for k, v in point.values],
                       "root": folder.relative_to(root).as_posix(), "ok": s.ok})
        merged.runs.update({f"{folder.name}/{k}": v for k, v in s.runs.items()})
        merged.campaign.update({f"{folder.name}/{k}": v for k, v in s.campaign.items()})
        merged.failed += [dict(f, run=f"{folder.name}/{f['run']}" if f.get("run") else None, point=point.name)
                          for f in s.failed]
        merged.tracebacks.update(s.tracebacks)
        for attr in ("computed_stages", "skipped_stages", "blocked_stages"):
            setattr(merged, attr, getattr(merged, attr) + getattr(s, attr))
    doc = {"name": pipe.name, "pipeline": str(pipe.file), "fusionctl_version": __version__,
           "matrix": pipe.sweep.matrix, "parameters": [p.key for p in pipe.sweep.parameters], "points": points}
    from fusionctl.jsonsafe import json_safe    # numpy: not on the way of a campaign without a sweep

    write_text(root / SWEEP, json.dumps(json_safe(doc), indent=1, sort_keys=True) + "\n")
    if pipe.report.campaign:
        try:
            merged.report = str(stage_functions.report_sweep(root=root))
        except FusionError as exc:
            merged.failed.append({"run": None, "stage": "sweep-report", "error": str(exc)})
    merged.elapsed_s = time.perf_counter() - t0
    write_summary(root, merged)
    return merged


__all__ = ["Summary", "copy_in", "run_campaign", "run_sweep"]
