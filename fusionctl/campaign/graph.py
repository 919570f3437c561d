"""The stage graph and the loop that runs it incrementally on an executor.

A node is one stage of one run (or of the campaign); the order is the stdlib's
``graphlib.TopologicalSorter``, ties broken by the list order. When all its dependencies have
finished, the runner computes its key from the dependencies' keys, its config hash
and the fusionctl version; a node whose manifest holds that key (and whose outputs
are unchanged) is skipped without being submitted, anything else is submitted to the
executor. A failed dependency blocks its dependents, except "soft" dependencies
(e.g. one estimator of a run failing still lets the run be evaluated on the others).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from graphlib import CycleError, TopologicalSorter
from pathlib import Path
from typing import Any

import fusionctl.campaign.cache as cache
from fusionctl.campaign.executors import Executor
from fusionctl.campaign.tasks import Task, TaskResult
from fusionctl.config import config_hash as _config_hash

FINISHED = ("skipped", "computed", "failed", "blocked")
OK = ("skipped", "computed")


@dataclass
class Node:
    """One stage to run; ``prepare`` turns the finished dependencies into the stage's kwargs (called
    only when the stage is submitted, not for one that is up to date)."""

    id: str
    stage: str                                   # manifest name, e.g. "ingest", "estimate-ekf"
    base: Path                                   # run dir, or the campaign root
    func: Callable[..., Any]
    config: Any                                  # hashed into the key
    run: str | None = None
    deps: tuple[str, ...] = ()
    soft: frozenset[str] = frozenset()           # deps whose failure does not block this node
    min_soft_ok: int = 0                         # ...but at least this many of them must succeed
    kwargs: dict[str, Any] = field(default_factory=dict)
    prepare: Callable[[dict[str, NodeState]], dict[str, Any]] | None = None
    extra_inputs: Callable[[], dict[str, str]] | None = None   # computed in the parent (raw digests)
    outputs: tuple[str, ...] = ()
    remove_on_failure: tuple[str, ...] = ()
    manifest: str | None = None                  # manifest name when not ``stage`` (several per base)
    forceable: bool = True                       # False: --force does not recompute it (simulation)


@dataclass
class NodeState:
    status: str = "pending"       # pending | running | skipped | computed | failed | blocked
    key: str | None = None
    error: str | None = None
    traceback: str | None = None
    elapsed_s: float = 0.0
    result: Any = None
    started_at: float | None = None   # wall clock (time.time) in the worker, computed or failed stages
    ended_at: float | None = None
    cpu_s: float = 0.0
    worker: int | None = None          # the worker's process id
    bookkeeping_s: float = 0.0         # of elapsed_s, the task's own manifests and output checks


class GraphError(Exception):
    """The graph is malformed (a dependency that is no node, or a cycle): a bug, not user input."""


def run_graph(nodes: Iterable[Node], executor: Executor, *, version: str, force: bool = False,
              on_change: Callable[[Node, NodeState], None] | None = None,
              on_idle: Callable[[], None] | None = None, idle_s: float = 0.5) -> dict[str, NodeState]:
    """Run ``nodes`` (listed in a topological, priority order) and return every node's final state.

    ``on_change(node, state)`` is called on every state change; ``on_idle()`` every
    ``idle_s`` seconds while stages are running (e.g. to redraw a progress line).
    Raises GraphError for a duplicate id, a dependency on no node, or a dependency cycle.
    """
    nodes = list(nodes)
    by_id = {n.id: n for n in nodes}
    if len(by_id) != len(nodes):
        raise GraphError("duplicate node ids")
    for n in nodes:
        for d in n.deps:
            if d not in by_id:
                raise GraphError(f"node {n.id} depends on unknown node {d}")
    sorter = TopologicalSorter({n.id: n.deps for n in nodes})
    try:
        sorter.prepare()
    except CycleError as exc:
        raise GraphError(f"no node can run: a dependency cycle among {', '.join(exc.args[1])}") from None
    # The sorter says which nodes are ready; among them the list order is the priority, so
    # the order stages are submitted in (and any output that could depend on it) is fixed.
    priority = {n.id: i for i, n in enumerate(nodes)}
    state = {n.id: NodeState() for n in nodes}
    ready: list[str] = []
    running: dict[Any, Node] = {}
    tasks: dict[str, Task] = {}
    # One task in flight per worker: a stage that becomes ready is submitted in priority
    # order when a worker frees up, instead of queueing behind others in the pool.
    limit = max(1, executor.capacity)

    def finish(node: Node, **kw) -> None:
        st = state[node.id]
        for k, v in kw.items():
            setattr(st, k, v)
        if st.status in FINISHED:
            sorter.done(node.id)
        if on_change is not None:
            on_change(node, st)

    def collect_ready() -> None:
        ready.extend(sorter.get_ready())
        ready.sort(key=priority.__getitem__)

    while sorter.is_active():
        # Passes over the list in priority order: a node made ready by one scheduled in this
        # pass (skipped or blocked at once) is taken in this pass if it comes later in the
        # list, else in the next (a leave-one-out evaluation waits for a later run's ingest).
        progressed = True
        while progressed:
            progressed = False
            position = -1
            while len(running) < limit:
                collect_ready()
                later = [nid for nid in ready if priority[nid] > position]
                if not later:
                    break
                ready.remove(later[0])
                position = priority[later[0]]
                progressed = True
                _schedule(by_id[later[0]], state, executor, running, tasks, finish, version, force)
        if not running:
            continue
        done = executor.wait(running.keys(), timeout=idle_s if on_idle is not None else None)
        if not done and on_idle is not None:
            on_idle()
        for fut in done:
            node = running.pop(fut)
            res: TaskResult = executor.result(fut, tasks.pop(node.id))
            timing = {"elapsed_s": res.elapsed_s, "cpu_s": res.cpu_s, "worker": res.worker or None,
                      "bookkeeping_s": res.bookkeeping_s,
                      "started_at": res.started_at or None, "ended_at": res.ended_at or None}
            if res.status == "computed":
                finish(node, status="computed", result=res.result, **timing)
            else:
                finish(node, status="failed", key=None, error=res.error, traceback=res.traceback, **timing)
    return state


def _schedule(node: Node, state: dict[str, NodeState], executor: Executor, running: dict, tasks: dict,
              finish, version: str, force: bool) -> None:
    hard_failed = [d for d in node.deps if d not in node.soft and state[d].status not in OK]
    if hard_failed:
        d = hard_failed[0]
        dep = state[d]
        # Name the root cause once, however deep the chain of blocked stages.
        finish(node, status="blocked", error=dep.error if dep.status == "blocked" else f"not run: {d} failed")
        return
    soft_ok = [d for d in node.deps if d in node.soft and state[d].status in OK]
    if node.soft and len(soft_ok) < node.min_soft_ok:
        finish(node, status="blocked", error="not run: every input it needs failed")
        return
    ok = {d: state[d] for d in node.deps if state[d].status in OK}
    inputs = {d: st.key for d, st in ok.items()}
    try:
        if node.extra_inputs is not None:
            inputs.update(node.extra_inputs())
        chash = _config_hash(node.config)
        mname = node.manifest or node.stage
        key = cache.stage_key(mname, version, chash, inputs)
        if not (force and node.forceable):
            manifest = cache.read_manifest(cache.manifest_path(node.base, mname))
            if cache.is_up_to_date(manifest, key, node.base):
                finish(node, status="skipped", key=key, result=manifest.get("result"))
                return
        kwargs = dict(node.kwargs)
        if node.prepare is not None:        # only for a stage that runs (the campaign report's writes a file)
            kwargs.update(node.prepare(ok))
    except Exception as exc:  # noqa: BLE001 - e.g. a raw file vanished: this stage fails, others go on
        from fusionctl.errors import FusionError

        msg = str(exc) if isinstance(exc, FusionError) else f"{type(exc).__name__}: {exc}"
        finish(node, status="failed", error=msg)
        return
    task = Task(id=node.id, stage=mname, base=str(node.base), func=node.func, kwargs=kwargs, key=key,
                version=version, config_hash=chash, inputs=inputs, outputs=node.outputs,
                remove_on_failure=node.remove_on_failure)
    try:
        fut = executor.submit(task)
    except Exception as exc:  # noqa: BLE001 - e.g. a task that cannot be serialised for the cluster
        finish(node, status="failed", key=None, error=f"cannot submit the stage ({type(exc).__name__}: {exc})")
        return
    tasks[node.id] = task
    running[fut] = node
    finish(node, status="running", key=key)
