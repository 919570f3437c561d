"""The campaign's timeline: when each stage ran on which worker, and what bounds the wall time.

From the start/end wall clock each worker records per stage (``tasks.TaskResult``):

- the **critical path**: the longest chain of dependent stages, summed stage seconds (no
  schedule on any number of workers finishes sooner);
- **work**: the stage seconds summed, and the **floor** ``max(critical path, work / workers)``;
  both also in CPU seconds (``*_cpu_s``), which stretch less than wall seconds when other
  processes share the cores;
- **utilisation**: work / (workers x wall), and the seconds during which 0, 1, 2, ... stages ran;
- **idle gaps**: per worker, the waits between its stages (and before its first), longest first;
- **bookkeeping**: of the work, the seconds the tasks spent around their stage functions
  (the manifest removed before and written after, the declared outputs checked).

Skipped stages take no time and are not on the timeline; failed ones count as they ran.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from graphlib import TopologicalSorter
from typing import Any, Protocol


class _Node(Protocol):
    id: str
    deps: tuple[str, ...]


def critical_path(nodes: Iterable[_Node], seconds: Mapping[str, float]) -> tuple[float, list[str]]:
    """The longest dependency chain of ``nodes`` weighted by ``seconds`` (node id -> s, missing 0):
    its length (s) and its node ids, first to last."""
    nodes = list(nodes)
    deps = {n.id: n.deps for n in nodes}
    finish: dict[str, float] = {}
    before: dict[str, str | None] = {}
    for nid in TopologicalSorter(deps).static_order():
        prev = max(deps.get(nid, ()), key=lambda d: finish[d], default=None)
        finish[nid] = (finish[prev] if prev is not None else 0.0) + float(seconds.get(nid, 0.0))
        before[nid] = prev
    if not finish:
        return 0.0, []
    last: str | None = max(finish, key=finish.__getitem__)
    length = finish[last]
    chain = []
    while last is not None:
        chain.append(last)
        last = before[last]
    return length, chain[::-1]


def timeline(nodes: Iterable[_Node], states: Mapping[str, Any], *, workers: int, started_at: float,
             wall_s: float, gaps: int = 5) -> dict[str, Any]:
    """The timeline figures of one campaign (JSON-able): ``states`` maps node ids to
    ``graph.NodeState``; ``started_at`` is the campaign's start (time.time), ``wall_s`` its
    duration; ``gaps`` how many of the longest idle gaps are listed. Seconds throughout."""
    nodes = list(nodes)
    spans = []                                   # (start, end, worker, node id), from the campaign start
    for n in nodes:
        st = states.get(n.id)
        if st is not None and st.started_at is not None and st.ended_at is not None:
            spans.append((st.started_at - started_at, st.ended_at - started_at, st.worker, n.id))
    spans.sort()
    seconds = {n.id: states[n.id].elapsed_s for n in nodes if n.id in states and states[n.id].started_at}
    cp_s, chain = critical_path(nodes, seconds)
    cpu_cp_s, _ = critical_path(nodes, {nid: states[nid].cpu_s for nid in seconds})
    work = sum(e - s for s, e, _, _ in spans)
    cpu = sum(states[nid].cpu_s for _, _, _, nid in spans)
    bookkeeping = sum(getattr(states[nid], "bookkeeping_s", 0.0) for _, _, _, nid in spans)
    events = sorted([(s, 1) for s, _, _, _ in spans] + [(e, -1) for _, e, _, _ in spans])
    running, at, levels = 0, 0.0, {}
    for t, step in events:
        t = min(max(t, 0.0), wall_s)
        levels[running] = levels.get(running, 0.0) + max(0.0, t - at)
        running, at = running + step, max(at, t)
    levels[0] = levels.get(0, 0.0) + max(0.0, wall_s - at)
    idle = []
    for w in sorted({wk for _, _, wk, _ in spans}, key=str):
        own = [(s, e, nid) for s, e, wk, nid in spans if wk == w]
        prev_end, prev_id = 0.0, None
        for s, e, nid in own:
            if s - prev_end > 0:
                idle.append({"worker": w, "from_s": round(prev_end, 2), "seconds": round(s - prev_end, 2),
                             "after": prev_id, "before": nid})
            prev_end, prev_id = max(prev_end, e), nid
    idle.sort(key=lambda g: -g["seconds"])
    return {
        "workers": workers,
        "worker_processes": len({wk for _, _, wk, _ in spans}),   # more than workers: a pool was replaced
        "wall_s": round(wall_s, 2),
        "work_s": round(work, 2),
        "cpu_s": round(cpu, 2),
        "critical_path_s": round(cp_s, 2),
        "critical_path": [[nid, round(seconds.get(nid, 0.0), 2)] for nid in chain if seconds.get(nid)],
        "floor_s": round(max(cp_s, work / max(workers, 1)), 2),
        # the same in CPU seconds: what free cores would take at best (wall seconds stretch under load)
        "critical_path_cpu_s": round(cpu_cp_s, 2),
        "floor_cpu_s": round(max(cpu_cp_s, cpu / max(workers, 1)), 2),
        "utilisation": round(work / (workers * wall_s), 3) if wall_s > 0 and workers else None,
        "seconds_with_n_running": {str(k): round(v, 2) for k, v in sorted(levels.items())},
        "first_stage_start_s": round(spans[0][0], 2) if spans else None,
        "last_stage_end_s": round(max(e for _, e, _, _ in spans), 2) if spans else None,
        "idle_gaps": idle[:gaps],
        "idle_gap_s": round(sum(g["seconds"] for g in idle), 2),
        "bookkeeping_s": round(bookkeeping, 3),
    }


def dependants(nodes: Iterable[_Node]) -> dict[str, list[str]]:
    """Node id -> the ids of the nodes that list it among their ``deps``, in list order."""
    nodes = list(nodes)
    children: dict[str, list[str]] = {n.id: [] for n in nodes}
    for n in nodes:
        for d in n.deps:
            children[d].append(n.id)
    return children


def list_schedule(nodes: Iterable[_Node], seconds: Mapping[str, float], workers: int) -> float:
    """The wall time (s) of running ``nodes`` on ``workers`` workers when every free worker takes
    the first ready node in the list order (the graph runner's rule) and node ``id`` takes
    ``seconds[id]`` (missing: 0). A what-if for comparing priority orders on measured stage times."""
    nodes = list(nodes)
    workers = max(1, workers)
    index = {n.id: i for i, n in enumerate(nodes)}
    waiting = {n.id: set(n.deps) for n in nodes}
    children = dependants(nodes)
    ready = sorted((nid for nid, deps in waiting.items() if not deps), key=index.__getitem__)
    running: list[tuple[float, int, str]] = []        # (end, position, id)
    now = 0.0
    while ready or running:
        while ready and len(running) < workers:
            nid = ready.pop(0)
            running.append((now + float(seconds.get(nid, 0.0)), index[nid], nid))
        running.sort()
        now, _, nid = running.pop(0)
        for c in children[nid]:
            waiting[c].discard(nid)
            if not waiting[c]:
                ready.append(c)
        ready.sort(key=index.__getitem__)
    return now


__all__ = ["critical_path", "dependants", "list_schedule", "timeline"]
