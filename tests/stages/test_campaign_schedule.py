"""The campaign's schedule: critical-path-first priorities and the timeline figures.

Expectations are worked out by hand on small graphs (the critical path, the seconds with
0/1/2 stages running, the idle gaps), and on the fake campaign of tests/support/campaign.py
(which stages come first).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

import tests.support.campaign as h
from fusionctl.campaign import run_campaign
from fusionctl.campaign.discover import simulated_runs
from fusionctl.campaign.graph import NodeState
from fusionctl.campaign.pipeline import load_pipeline
from fusionctl.campaign.plan import critical_path_first, plan_graph
from fusionctl.campaign.timeline import critical_path, timeline


@dataclass
class N:
    id: str
    deps: tuple[str, ...] = ()


def test_critical_path_is_the_longest_weighted_chain():
    # a(1) -> b(5) -> d(1); a -> c(2) -> d; e(6) alone: a-b-d = 7 > e = 6 > a-c-d = 4
    nodes = [N("a"), N("b", ("a",)), N("c", ("a",)), N("d", ("b", "c")), N("e")]
    length, chain = critical_path(nodes, {"a": 1, "b": 5, "c": 2, "d": 1, "e": 6})
    assert length == 7 and chain == ["a", "b", "d"]
    length, chain = critical_path(nodes, {"a": 1, "b": 5, "c": 2, "d": 1, "e": 8})
    assert length == 8 and chain == ["e"]
    assert critical_path([], {}) == (0.0, [])


def _state(start, end, worker, cpu=0.0):
    return NodeState(status="computed", elapsed_s=end - start, started_at=100.0 + start, ended_at=100.0 + end,
                     worker=worker, cpu_s=cpu)


def test_timeline_work_utilisation_levels_and_gaps():
    # worker 1: a 0-4, c 6-9; worker 2: b 1-3; wall 10 s; c needs a and b; d skipped (no time)
    nodes = [N("a"), N("b"), N("c", ("a", "b")), N("d", ("c",))]
    states = {"a": _state(0, 4, 1, cpu=3.5), "b": _state(1, 3, 2, cpu=2.0), "c": _state(6, 9, 1, cpu=3.0),
              "d": NodeState(status="skipped")}
    t = timeline(nodes, states, workers=2, started_at=100.0, wall_s=10.0)
    assert t["work_s"] == 9.0 and t["cpu_s"] == 8.5
    assert t["critical_path_s"] == 7.0 and t["critical_path"] == [["a", 4.0], ["c", 3.0]]
    assert t["floor_s"] == 7.0                                  # max(7, 9 / 2)
    assert t["critical_path_cpu_s"] == 6.5 and t["floor_cpu_s"] == 6.5   # a-c: 3.5 + 3 > 8.5 / 2
    assert t["utilisation"] == pytest.approx(9 / 20, abs=1e-3)
    # 0 running: 4-6 and 9-10 (3 s); 1 running: 0-1, 3-4, 6-9 (5 s); 2 running: 1-3 (2 s)
    assert t["seconds_with_n_running"] == {"0": 3.0, "1": 5.0, "2": 2.0}
    assert t["first_stage_start_s"] == 0.0 and t["last_stage_end_s"] == 9.0
    # worker 1 waits 4-6 before c, worker 2 0-1 before b (its end after b is no gap: nothing follows)
    assert t["idle_gaps"] == [{"worker": 1, "from_s": 4.0, "seconds": 2.0, "after": "a", "before": "c"},
                              {"worker": 2, "from_s": 0.0, "seconds": 1.0, "after": None, "before": "b"}]
    assert t["idle_gap_s"] == 3.0


def _fake_plan(tmp_path: Path, reps: int = 3):
    pipe = load_pipeline(h.write_pipeline(tmp_path, reps=reps), check_estimators=False)
    root = tmp_path / "root"
    runs = simulated_runs(pipe, root, None)
    return plan_graph(pipe, root, runs, h.fake_stages())


def test_plan_puts_the_calibration_chain_first_then_longest_remaining_path(tmp_path):
    plan = _fake_plan(tmp_path)
    ids = [n.id for n in plan]
    assert ids[:3] == ["calibration_f100_r01/simulate", "calibration_f100_r01/ingest", "campaign/calibrate"]
    kinds = [n.stage for n in plan[3:]]
    # every scored run's simulation before any ingest, every ingest before any estimator, ...
    first = {k: kinds.index(k) for k in ("simulate", "ingest", "evaluate", "report", "campaign-report")}
    last = {k: len(kinds) - 1 - kinds[::-1].index(k) for k in first}
    assert last["simulate"] < first["ingest"] and last["ingest"] < min(
        i for i, k in enumerate(kinds) if k.startswith("estimate-"))
    assert last["evaluate"] < first["report"] and kinds[-1] == "campaign-report"
    # ties keep the plan's run order
    sims = [n.run for n in plan[3:] if n.stage == "simulate"]
    assert sims == ["triangle_f150_r01", "triangle_f150_r02", "triangle_f150_r03"]
    # a topological order: every dependency comes earlier
    pos = {nid: i for i, nid in enumerate(ids)}
    assert all(pos[d] < pos[n.id] for n in plan for d in n.deps)


def test_critical_path_first_keeps_ties_in_list_order():
    # two chains of equal cost and a shorter one: the longer first, the equal ones as listed
    @dataclass
    class S:
        id: str
        stage: str
        deps: tuple[str, ...] = ()
        run: str | None = "r"

    nodes = [S("b/ingest", "ingest"), S("a/ingest", "ingest"), S("a/report", "report", ("a/ingest",)),
             S("b/report", "report", ("b/ingest",)), S("c/ingest", "ingest"),
             S("c/evaluate", "evaluate", ("c/ingest",))]
    order = [n.id for n in critical_path_first(nodes)]
    # a/ingest = b/ingest: 2.5 + 3.6 = 6.1 (tie: as listed) > the reports 3.6 (tie) > c/ingest 2.5 + 0.8
    assert order == ["b/ingest", "a/ingest", "a/report", "b/report", "c/ingest", "c/evaluate"]


def test_campaign_summary_holds_the_timeline_of_the_stages_it_ran(tmp_path, monkeypatch):
    monkeypatch.setenv("FUSIONCTL_TEST_LOG", str(tmp_path / "calls.log"))
    pipe = load_pipeline(h.write_pipeline(tmp_path, reps=2), check_estimators=False)
    s = run_campaign(pipe, tmp_path / "root", stages=h.fake_stages(), jobs=2)
    t = s.to_json()["timeline"]
    entries = [st for run in s.runs.values() for st in run["stages"].values()] + list(s.campaign.values())
    assert t["workers"] == 2 and t["work_s"] == pytest.approx(sum(e["end_s"] - e["start_s"] for e in entries),
                                                              abs=0.05)
    assert all(0 <= e["start_s"] <= e["end_s"] <= s.elapsed_s + 0.01 for e in entries)
    assert len({e["worker"] for e in entries}) <= 2
    assert 0 < t["utilisation"] <= 1 and t["critical_path_s"] <= t["work_s"] + 1e-9
    first = min(entries, key=lambda e: e["start_s"])
    assert first is s.runs["calibration_f100_r01"]["stages"]["simulate"]
    chain = [nid for nid, _ in t["critical_path"]]
    assert chain[-1] == "campaign/campaign-report"
    # nothing changed: nothing ran, an empty timeline
    again = run_campaign(pipe, tmp_path / "root", stages=h.fake_stages(), jobs=2).to_json()["timeline"]
    assert again["work_s"] == 0 and again["critical_path"] == [] and again["idle_gaps"] == []


def test_a_rerun_that_runs_nothing_keeps_the_evidence_without_recomputing_it(tmp_path, monkeypatch):
    import fusionctl.campaign.summary as summary_module

    monkeypatch.setenv("FUSIONCTL_TEST_LOG", str(tmp_path / "calls.log"))
    calls = []

    def evidence(root):
        calls.append(root)
        return {"computed": len(calls)}

    monkeypatch.setattr(summary_module.stage_functions, "evidence", evidence)
    pipe = load_pipeline(h.write_pipeline(tmp_path, reps=2), check_estimators=False)
    root = tmp_path / "root"
    run_campaign(pipe, root, stages=h.fake_stages(), jobs=1)
    first = json.loads((root / "campaign-summary.json").read_text())["evidence"]
    n = len(calls)
    # once, for the summary the campaign report reads; the final summary keeps it (every stage
    # but the report had finished, and the report changes no run's metrics)
    assert n == 1 and first == {"computed": 1}
    again = run_campaign(pipe, root, stages=h.fake_stages(), jobs=1)
    assert again.computed_stages == 0 and len(calls) == n          # not recomputed
    assert json.loads((root / "campaign-summary.json").read_text())["evidence"] == first
    (root / "triangle_f150_r01" / "evaluation" / "metrics.json").unlink()   # an output lost: recomputed
    run_campaign(pipe, root, stages=h.fake_stages(), jobs=1)
    assert len(calls) > n


def test_the_campaign_command_imports_no_numpy_before_a_stage_runs():
    """What a no-change rerun through the CLI imports: the command, the runner and the
    summary writer are plain Python (numpy, polars, scipy, matplotlib come with the stages,
    the simulator's check of a changed pipeline, or a fresh evidence only)."""
    import subprocess
    import sys

    from tests.support.processes import child_env

    code = ("import sys; import fusionctl.cli, fusionctl.cli.campaign, fusionctl.campaign.runner; "
            "print(sorted(m for m in ('numpy', 'polars', 'scipy', 'matplotlib') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=child_env(), check=True)
    assert out.stdout.strip() == "[]"


def _sleep_and_write(*, out: str, seconds: float) -> dict:
    time.sleep(seconds)
    Path(out).write_text("done\n")
    return {}


def test_bookkeeping_is_the_task_time_outside_its_stage_function(tmp_path):
    from fusionctl.campaign.tasks import Task, execute

    task = Task(id="r/x", stage="x", base=str(tmp_path), func=_sleep_and_write,
                kwargs={"out": str(tmp_path / "x.txt"), "seconds": 0.05}, key="k", version="v", config_hash="c",
                inputs={}, outputs=("x.txt",))
    res = execute(task)
    assert res.status == "computed" and (tmp_path / ".fusionctl" / "x.json").is_file()
    # the function slept 50 ms of the elapsed seconds: the rest (manifest, output check) is bookkeeping
    assert 0.0 < res.bookkeeping_s <= res.elapsed_s - 0.05
    # the timeline sums it over the stages that ran (a skipped one has none)
    nodes = [N("a"), N("b"), N("c")]
    states = {"a": _state(0, 4, 1), "b": _state(1, 3, 2), "c": NodeState(status="skipped")}
    states["a"].bookkeeping_s, states["b"].bookkeeping_s = 0.25, 0.125
    assert timeline(nodes, states, workers=2, started_at=100.0, wall_s=5.0)["bookkeeping_s"] == 0.375
