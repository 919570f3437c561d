"""Campaign: the paper campaign end to end with --jobs 2, the speed-up over --jobs 1, the no-change rerun.

Figures (seconds, measured in this run, in a temporary folder):
  first_run_jobs2_s      simulate + every stage of every run with 2 workers (target 45 s)
  stage_seconds_first_jobs2  the first run's seconds per stage kind (the simulation included),
                         summed over runs, and their shares (the issue's table was of such a run)
  stage_seconds_jobs1    where the time goes: seconds per stage kind, summed over runs (also
                         in campaign-summary.json's "stage_seconds"); stage_share_percent_jobs1
                         the same as shares, the estimators together (report: target 20 %)
  disk, root_MB          the campaign root's bytes, raw and derived (campaign-summary.json's
                         "disk"); derived_over_raw is the per-run goal's ratio (target 1.5)
  processing_jobs1_s     every stage but the simulation again (--force), 1 worker
  processing_jobs2_s     the same with 2 workers; speedup_jobs2 = jobs1 / jobs2
  rerun_nothing_changed_s   a second invocation with nothing changed, in process (target 0.3 s)
  rerun_cli_s            the same through the `fusionctl` command (process start included);
                         *_cpu_s: the CPU seconds of each (stable under load, unlike wall);
                         process_start_s: baseline, a bare `python -c pass`
  machine_speedup_2proc  baseline: 2 processes over 1 on fixed CPU work, measured around the
                         jobs runs (what --jobs 2 can gain at all on this machine right now)
  campaign_overhead_first_jobs2   the campaign's own cost in the first run: the parent process's
                         CPU seconds (planning, stage keys and input hashes, manifests read,
                         summaries written, scheduling) and the tasks' bookkeeping seconds
                         around their stage functions, beside the stage seconds summed
  timeline_first_jobs2   the first run's timeline (campaign-summary.json "timeline"): critical
                         path (longest dependency chain of stage seconds) and its stages, work
                         (stage seconds summed), floor = max(critical path, work / 2),
                         utilisation = work / (2 x wall), seconds with 0/1/2 stages running,
                         the longest idle gaps of the workers
  schedule_what_if_s     the first run's stage seconds replayed on 2 workers by the graph
                         runner's rule (list scheduling) in the critical-path-first order and,
                         the baseline, in the plan order used before (depth first, run by run)
``quick`` uses the demo pipeline (3 runs) instead of the paper's 25.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from fusionctl.bench._measure import child_usage
from fusionctl.campaign.discover import discover_runs, simulated_runs
from fusionctl.campaign.pipeline import load_pipeline
from fusionctl.campaign.plan import CAMPAIGN, node_id, plan_graph
from fusionctl.campaign.runner import run_campaign
from fusionctl.campaign.tasks import default_stages
from fusionctl.campaign.timeline import critical_path, list_schedule


def _busy(n: int) -> int:
    """Fixed pure-Python CPU work (the machine's parallel capacity baseline)."""
    acc = 0
    for i in range(n):
        acc = (acc * 31 + i) % 1_000_003
    return acc


def machine_speedup(n: int = 6_000_000) -> float:
    """Throughput of 2 processes over 1 on the same fixed work, measured now (1.0-2.0 on 2 free cores)."""
    import concurrent.futures as cf
    import multiprocessing as mp

    with cf.ProcessPoolExecutor(2, mp_context=mp.get_context("spawn")) as ex:
        list(ex.map(_busy, [1000, 1000]))          # both workers started
        t0 = time.perf_counter()
        for _ in range(2):
            ex.submit(_busy, n).result()
        one = time.perf_counter() - t0
        t0 = time.perf_counter()
        list(ex.map(_busy, [n, n]))
        two = time.perf_counter() - t0
    return one / two


def _timed(pipe, root: Path, **kw) -> tuple[float, object]:
    t0 = time.perf_counter()
    summary = run_campaign(pipe, root, **kw)
    return time.perf_counter() - t0, summary


def _shares(stage_seconds: dict[str, float]) -> dict[str, float]:
    """Each stage kind's share of the summed stage time (%), the estimators (``estimate-<label>``)
    as one entry."""
    grouped: dict[str, float] = {}
    for stage, sec in stage_seconds.items():
        key = "estimators" if stage.startswith("estimate-") else stage
        grouped[key] = grouped.get(key, 0.0) + sec
    total = sum(grouped.values()) or 1.0
    return {k: round(100 * v / total, 1) for k, v in sorted(grouped.items(), key=lambda kv: -kv[1])}


def timeline_figures(timeline: dict | None) -> dict:
    """The headline of a summary's timeline: chain as "run/stage seconds", the 3 longest idle gaps."""
    if not timeline:
        return {}
    out = {k: timeline[k] for k in ("wall_s", "work_s", "cpu_s", "critical_path_s", "floor_s",
                                    "critical_path_cpu_s", "floor_cpu_s", "utilisation",
                                    "seconds_with_n_running", "idle_gap_s", "first_stage_start_s",
                                    "last_stage_end_s", "worker_processes", "bookkeeping_s")}
    out["critical_path"] = " -> ".join(f"{nid} {sec:g}" for nid, sec in timeline["critical_path"])
    out["longest_idle_gaps"] = [f"{g['seconds']:g} s from {g['from_s']:g} s before {g['before']}"
                                for g in timeline["idle_gaps"][:3]]
    return out


def schedule_what_if(pipe_file: Path, root: Path, summary, workers: int = 2) -> dict:
    """``summary``'s stage seconds (wall, and CPU: ``_cpu``) replayed on ``workers`` by list
    scheduling, in the critical-path-first order and in the plan order before it (the baseline)."""
    pipe = load_pipeline(pipe_file, check_estimators=False, check_simulate=False)
    runs = simulated_runs(pipe, root) if pipe.simulate is not None else discover_runs(pipe, root)
    ordered = plan_graph(pipe, root, runs, default_stages())
    before = plan_graph(pipe, root, runs, default_stages(), prioritise=False)
    out = {}
    for field, tag in (("elapsed_s", ""), ("cpu_s", "_cpu")):
        seconds = {node_id(run, stage): float(e.get(field) or 0.0)
                   for run, doc in summary.runs.items() for stage, e in doc["stages"].items()}
        seconds.update({node_id(CAMPAIGN, stage): float(e.get(field) or 0.0) for stage, e in summary.campaign.items()})
        work = sum(seconds.values())
        cp, _ = critical_path(ordered, seconds)
        out.update({f"critical_path_first{tag}_s": round(list_schedule(ordered, seconds, workers), 2),
                    f"plan_order_before{tag}_s (baseline)": round(list_schedule(before, seconds, workers), 2),
                    f"floor{tag}_s": round(max(cp, work / workers), 2)})
    return out


def run(quick: bool = False) -> dict:
    name = "demo" if quick else "walderich2024"
    pipe = load_pipeline(name).file     # by path, as the CLI does (validation cached in the root)
    with tempfile.TemporaryDirectory(prefix="fusionctl-bench-campaign-") as tmp:
        root = Path(tmp) / name
        cpu0 = time.process_time()
        first_s, first = _timed(pipe, root, jobs=2)
        first_parent_cpu_s = time.process_time() - cpu0
        what_if = schedule_what_if(pipe, root, first)
        cpu0 = time.process_time()
        rerun_s, rerun = _timed(pipe, root, jobs=2)
        rerun_cpu_s = time.process_time() - cpu0
        cli_s, _, cli_cpu_s, _ = child_usage("from fusionctl.cli import main; main()",
                                             ("campaign", str(pipe), "--root", str(root), "--json"))
        start_s, _, start_cpu_s, _ = child_usage("pass")
        capacity_before = machine_speedup()
        j1_s, j1 = _timed(pipe, root, jobs=1, force=True)
        j2_s, j2 = _timed(pipe, root, jobs=2, force=True)
        capacity = (capacity_before + machine_speedup()) / 2
        n_runs = len(first.runs)
        shares = _shares(j1.stage_seconds())
        disk = j2.to_json()["disk"]
        out = {
            "pipeline": name,
            "runs": n_runs,
            "stages": first.computed_stages + first.skipped_stages + first.blocked_stages + len(first.failed),
            "failed_stages": len(first.failed),
            "first_run_jobs2_s": round(first_s, 2),
            "timeline_first_jobs2": timeline_figures(first.timeline),
            "campaign_overhead_first_jobs2": {
                "parent_cpu_s": round(first_parent_cpu_s, 2),
                "task_bookkeeping_s": first.timeline["bookkeeping_s"] if first.timeline else None,
                "stage_seconds_sum (baseline)": round(sum(first.stage_seconds().values()), 1)},
            "schedule_what_if_s (first run's stage seconds, 2 workers)": what_if,
            "stage_seconds_first_jobs2": first.stage_seconds(),
            "stage_share_percent_first_jobs2": _shares(first.stage_seconds()),
            "stage_seconds_jobs1": j1.stage_seconds(),
            "stage_share_percent_jobs1": shares,
            "report_share_percent_jobs1": shares.get("report", 0.0),
            "target_report_share_percent": 20.0,
            "processing_jobs1_s": round(j1_s, 2),
            "processing_jobs2_s": round(j2_s, 2),
            "timeline_processing_jobs2": timeline_figures(j2.timeline),
            "speedup_jobs2": round(j1_s / j2_s, 2) if j2_s > 0 else None,
            "machine_speedup_2proc": round(capacity, 2),
            "stage_seconds_sum_jobs1": round(sum(j1.stage_seconds().values()), 1),
            "stage_seconds_sum_jobs2": round(sum(j2.stage_seconds().values()), 1),
            "disk": disk,
            "root_MB": round(disk["root_bytes"] / 1e6, 1),
            "derived_over_raw (target 1.5)": disk["derived_over_raw"],
            "rerun_nothing_changed_s": round(rerun_s, 3),
            "rerun_computed_stages": rerun.computed_stages,
            "rerun_nothing_changed_cpu_s": round(rerun_cpu_s, 3),
            "rerun_cli_s": round(cli_s, 3),
            "rerun_cli_cpu_s": round(cli_cpu_s, 3),
            "process_start_s (baseline)": round(start_s, 3),
            "process_start_cpu_s (baseline)": round(start_cpu_s, 3),
            "target_first_run_s": 45.0,
            "target_rerun_s": 0.3,
        }
        if first.failed:
            out["first_failure"] = f"{first.failed[0]['run']}/{first.failed[0]['stage']}: {first.failed[0]['error']}"
        for s in (j1, j2):
            if s.failed and "first_failure" not in out:
                out["first_failure"] = f"{s.failed[0]['run']}/{s.failed[0]['stage']}: {s.failed[0]['error']}"
        return out
