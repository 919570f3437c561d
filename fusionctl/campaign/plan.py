"""Planning: a pipeline's runs turned into the campaign's stage graph (``Node`` list, priority order).

Campaign graph (docs/campaign.md):

    simulate(run) ─▶ ingest(run) ─▶ estimate(run, label) ─▶ evaluate(run) ─▶ report(run) ─▶ campaign report
                                          ▲                     ▲  ▲
    ingest(calibration run) ─▶ calibrate ("fit") ──────────────┘  │
                           └─▶ registration (mode calibration-run)

Runs whose run.toml path is ``calibration`` (or that ``[calibrate] runs`` names) are
reference runs: ingested and used for the calibration and registration fits, never scored.
"""

from __future__ import annotations

import fnmatch
from collections.abc import Callable
from graphlib import TopologicalSorter
from pathlib import Path
from typing import Any

import fusionctl.campaign.cache as cache
from fusionctl.campaign.discover import RunPlan
from fusionctl.campaign.graph import Node
from fusionctl.campaign.pipeline import FIT, NONE, Pipeline
from fusionctl.campaign.plugins import plugin_identity
from fusionctl.campaign.root import CALIBRATION_FILE, REGISTRATION_FILE
from fusionctl.campaign.tasks import StageFunctions
from fusionctl.campaign.timeline import dependants
from fusionctl.errors import ConfigError, FusionError
from fusionctl.io.digest import file_sha256

CAMPAIGN = "campaign"             # the "run" name of campaign-level stages in ids


def node_id(run: str, stage: str) -> str:
    """The id of stage ``stage`` of run ``run`` (``CAMPAIGN`` for campaign-level stages)."""
    return f"{run}/{stage}"


def simulate_node(pipe: Pipeline, root: Path, run: RunPlan, stages: StageFunctions) -> Node:
    """One simulated run: depends on the [simulate] physics and this run's path/feed/repetition only."""
    table = {k: v for k, v in (pipe.simulate or {}).items() if k != "runs"}
    doc = {"name": pipe.name, "simulate": pipe.simulate}
    for key in ("robot", "tool"):
        if pipe.raw.get(key) is not None:
            doc[key] = pipe.raw[key]
    return Node(id=node_id(run.name, "simulate"), stage="simulate", manifest=f"simulate-{run.name}", base=root,
                run=run.name, func=stages.simulate,
                config={"simulate": table, "robot": doc.get("robot"), "tool": doc.get("tool"),
                        "campaign": pipe.name, "run": [run.path, run.feed_mm_s, run.repetition]},
                kwargs={"doc": doc, "pipeline_file": str(pipe.file), "root": str(root), "run": run.name},
                outputs=(f"{run.name}/run.toml", f"{run.name}/raw", f"{run.name}/truth"),
                forceable=False)


def _reference_runs(pipe: Pipeline, runs: list[RunPlan]) -> list[RunPlan]:
    if pipe.calibrate.runs:
        pats = pipe.calibrate.runs
        chosen = [r for r in runs if any(fnmatch.fnmatchcase(r.name, p) for p in pats)]
        if not chosen:
            raise ConfigError(f"[calibrate] runs {pats} match none of the campaign's runs "
                              f"({', '.join(r.name for r in runs[:5])}{', ...' if len(runs) > 5 else ''})",
                              file=pipe.file, key="calibrate.runs")
        return chosen
    return [r for r in runs if r.path == "calibration"]


def plan_graph(pipe: Pipeline, root: Path, runs: list[RunPlan], stages: StageFunctions, *,
               prioritise: bool = True) -> list[Node]:
    """The nodes of the campaign in priority order (``critical_path_first``); ``prioritise``
    False: in the order they are built (the reference runs' chain, then run by run, depth
    first: the order before critical-path-first, the benchmark's baseline)."""
    refs = _reference_runs(pipe, runs)
    for r in refs:
        r.reference = True
    scored = [r for r in runs if not r.reference]
    if not scored:
        raise ConfigError("the campaign has no run to score (every run is a calibration run)", file=pipe.file,
                          key="runs")
    need_fit = pipe.uses_fit() or pipe.calibration == FIT
    page = {"self_contained": pipe.report.self_contained}           # the report options, as stage kwargs
    run_page = page | {"recording": pipe.report.recordings}
    mode = pipe.registration.mode
    if (need_fit or mode == "calibration-run") and not refs:
        what = 'calibration = "fit"' if need_fit else 'registration mode "calibration-run"'
        raise ConfigError(f"{what} needs a calibration run (a run whose run.toml path is 'calibration'), and "
                          "the campaign has none; name one in [calibrate] runs"
                          + ("" if need_fit else ' or set [registration] mode = "leave-one-out"'),
                          file=pipe.file, key="calibration" if need_fit else "registration.mode")
    digests: dict[Path, cache.DigestCache] = {}
    nodes: list[Node] = []

    def ingest_node(r: RunPlan) -> Node:
        def raw_inputs() -> dict[str, str]:
            info = r.load()
            dc = digests.setdefault(r.dir, cache.DigestCache(r.dir))
            devices = sorted(dev.file for dev in info.devices.values())
            missing = [f for f in devices if not f.is_file()]
            if missing:
                raise FusionError("raw file named in run.toml not found", file=missing[0])
            h = dc.files_digest([r.dir / "run.toml", *devices])
            dc.save()
            return {"raw": h}

        return Node(id=node_id(r.name, "ingest"), stage="ingest", base=r.dir, run=r.name, func=stages.ingest,
                    config={"formats": pipe.ingest.formats, "rates": pipe.ingest.rates},
                    deps=(node_id(r.name, "simulate"),) if r.simulated else (),
                    kwargs={"run_dir": str(r.dir), "formats": pipe.ingest.formats or None,
                            "rates": list(pipe.ingest.rates)},
                    extra_inputs=raw_inputs, outputs=("streams", "aligned", "timing.json"))

    # Built run by run; critical_path_first below turns this into the priority order (and
    # keeps it as the tie-break).
    for r in refs:
        if r.simulated:
            nodes.append(simulate_node(pipe, root, r, stages))
        nodes.append(ingest_node(r))
    ref_ingests = tuple(node_id(r.name, "ingest") for r in refs)
    cal_id = node_id(CAMPAIGN, "calibrate")
    if need_fit:
        nodes.append(Node(id=cal_id, stage="calibrate", base=root, func=stages.calibrate,
                          config={"robot": pipe.robot, "options": pipe.calibrate.options},
                          deps=ref_ingests,
                          kwargs={"run_dirs": [str(r.dir) for r in refs], "out": str(root / CALIBRATION_FILE),
                                  "robot": pipe.robot, "options": pipe.calibrate.options},
                          outputs=(CALIBRATION_FILE,), remove_on_failure=(CALIBRATION_FILE,)))
    # The evaluation sees the robot through the pipeline's calibration (source "fk", the
    # commanded path from FK of target_q); "fit" makes it wait for the calibration stage.
    eval_cal, eval_deps, eval_inputs = pipe.calibration, (), None
    if eval_cal == FIT:
        eval_cal, eval_deps = str(root / CALIBRATION_FILE), (cal_id,)
    elif eval_cal not in (None, NONE):
        eval_inputs = _file_input(Path(eval_cal))
    reg_id = node_id(CAMPAIGN, "registration")
    # With a fitted calibration, its own registration (fitted with it on the calibration run,
    # through the calibrated and deflection-corrected FK) maps the tracker: a registration
    # fitted through RPD would absorb the deflection RPD misses and flatter RPD.
    registration_from_calibration = mode == "calibration-run" and need_fit
    if mode == "calibration-run" and not registration_from_calibration:
        # Only an FK-sourced registration sees the robot model; an RPD one need not wait.
        fk = pipe.registration.source == "fk"
        nodes.append(Node(id=reg_id, stage="registration", base=root, func=stages.registration,
                          config={"source": pipe.registration.source,
                                  "calibration": pipe.calibration if fk else None},
                          deps=ref_ingests + (eval_deps if fk else ()), extra_inputs=eval_inputs if fk else None,
                          kwargs={"run_dirs": [str(r.dir) for r in refs], "out": str(root / REGISTRATION_FILE),
                                  "source": pipe.registration.source, "calibration": eval_cal if fk else None},
                          outputs=(REGISTRATION_FILE,), remove_on_failure=(REGISTRATION_FILE,)))

    groups: dict[tuple, list[RunPlan]] = {}
    for r in scored:
        groups.setdefault((r.path, r.feed_mm_s), []).append(r)
    for r in scored:
        if r.simulated:
            nodes.append(simulate_node(pipe, root, r, stages))
        nodes.append(ingest_node(r))
        est_ids = []
        for e in pipe.estimators:
            cal = pipe.estimator_calibration(e)
            deps = [node_id(r.name, "ingest")]
            cal_arg = cal           # None: run.toml's; "none": the nominal model; or a file
            if cal == FIT:
                deps.append(cal_id)
                cal_arg = str(root / CALIBRATION_FILE)
            robot = e.robot or pipe.robot
            node = Node(id=node_id(r.name, f"estimate-{e.label}"), stage=f"estimate-{e.label}", base=r.dir,
                        run=r.name, func=stages.estimate,
                        config={"name": e.name, "label": e.label, "config": e.config, "robot": robot,
                                "calibration": cal_arg if cal != FIT else FIT,
                                "plugin": plugin_identity(e.name)},
                        deps=tuple(deps),
                        kwargs={"run_dir": str(r.dir), "name": e.name, "label": e.label, "values": e.config,
                                "calibration": cal_arg, "robot": robot},
                        outputs=(f"estimates/{e.label}.parquet",),
                        remove_on_failure=(f"estimates/{e.label}.parquet",))
            if e.timeout_s is not None:       # not in the config: a limit does not change the output
                node.kwargs["timeout_s"] = e.timeout_s
            if cal not in (None, NONE, FIT):  # a calibration file: its content is an input
                node.extra_inputs = _file_input(Path(cal))
            elif cal is None:                 # run.toml's calibration file, if it names one
                node.extra_inputs = _run_calibration_input(r)
            nodes.append(node)
            est_ids.append(node.id)
        deps = [node_id(r.name, "ingest"), *est_ids, *eval_deps]
        soft = set(est_ids)
        kw: dict[str, Any] = {"run_dir": str(r.dir), "mode": mode, "source": pipe.registration.source,
                              "registration": None, "calibration": eval_cal}
        if registration_from_calibration:
            deps.append(cal_id)
            kw["registration"] = str(root / CALIBRATION_FILE)
        elif mode == "calibration-run":
            deps.append(reg_id)
            kw["registration"] = str(root / REGISTRATION_FILE)
        elif mode == "leave-one-out":
            siblings = [node_id(o.name, "ingest") for o in groups[(r.path, r.feed_mm_s)] if o is not r]
            deps.extend(siblings)
            soft.update(siblings)
            kw["siblings"] = [str(o.dir) for o in groups[(r.path, r.feed_mm_s)] if o is not r]

        def prepare(ok, _est=tuple(est_ids)):
            return {"estimators": sorted(i.split("/estimate-", 1)[1] for i in _est if i in ok)}

        nodes.append(Node(id=node_id(r.name, "evaluate"), stage="evaluate", base=r.dir, run=r.name,
                          func=stages.evaluate, config={"mode": mode, "source": pipe.registration.source,
                                                        "calibration": pipe.calibration},
                          deps=tuple(deps), soft=frozenset(soft), min_soft_ok=1, kwargs=kw, prepare=prepare,
                          extra_inputs=eval_inputs,
                          outputs=("evaluation/metrics.json", "evaluation/registration.json"),
                          remove_on_failure=("evaluation/metrics.json",)))
        if pipe.report.runs:
            nodes.append(Node(id=node_id(r.name, "report"), stage="report", base=r.dir, run=r.name,
                              func=stages.report_run, config=run_page, deps=(node_id(r.name, "evaluate"),),
                              kwargs={"run_dir": str(r.dir), **run_page}, outputs=("report",)))
    if pipe.report.campaign:
        last = [n.id for n in nodes if n.stage in ("evaluate", "report")]
        nodes.append(Node(id=node_id(CAMPAIGN, "campaign-report"), stage="campaign-report", base=root,
                          func=stages.report_campaign, config=page, deps=tuple(last), soft=frozenset(last),
                          kwargs={"root": str(root), **page}, outputs=("report",)))
    return critical_path_first(nodes) if prioritise else nodes


# Rough seconds of one stage of each kind on one core (the paper campaign, docs/campaign.md
# "Schedule"). They only order the stages that are ready at the same time; no output depends on them.
STAGE_COST_S = {"simulate": 3.0, "ingest": 2.5, "calibrate": 4.0, "registration": 1.0, "estimate": 0.5,
                "evaluate": 0.8, "report": 3.6, "campaign-report": 5.0}
GATES = ("calibrate", "registration")    # campaign fits that gate stages of every scored run


def stage_cost(node: Node) -> float:
    """``STAGE_COST_S`` of ``node``'s kind (every ``estimate-<label>`` as "estimate"; unknown: 1 s)."""
    kind = "estimate" if node.stage.startswith("estimate-") else node.stage
    return STAGE_COST_S.get(kind, 1.0)


def critical_path_first(nodes: list[Node]) -> list[Node]:
    """``nodes`` in list-scheduling priority order (a topological order).

    First the chain to the campaign's fits (calibrate, registration) and the fits themselves:
    they gate the calibrated estimators and the scoring of every run, so they run while the
    other worker simulates and processes what needs no fit. Then the rest by longest
    remaining path: a stage's cost plus the costliest chain of stages that wait for it
    (``stage_cost``), so work that unlocks more work goes first (every simulation before the
    ingests, the ingests before the estimators, ...). Ties keep the order of ``nodes``.
    """
    by_id = {n.id: n for n in nodes}
    children = dependants(nodes)
    remaining: dict[str, float] = {}
    for nid in reversed(list(TopologicalSorter({n.id: n.deps for n in nodes}).static_order())):
        remaining[nid] = stage_cost(by_id[nid]) + max((remaining[c] for c in children[nid]), default=0.0)
    gating: set[str] = set()
    todo = [n.id for n in nodes if n.stage in GATES and n.run is None]
    while todo:
        nid = todo.pop()
        if nid not in gating:
            gating.add(nid)
            todo.extend(by_id[nid].deps)
    index = {n.id: i for i, n in enumerate(nodes)}
    return sorted(nodes, key=lambda n: (n.id not in gating, -remaining[n.id], index[n.id]))


def _file_input(path: Path) -> Callable[[], dict[str, str]]:
    def inputs() -> dict[str, str]:
        if not path.is_file():
            raise ConfigError("calibration file not found", file=path)
        return {f"file:{path}": file_sha256(path)}
    return inputs


def _run_calibration_input(r: RunPlan) -> Callable[[], dict[str, str]]:
    def inputs() -> dict[str, str]:
        cal = r.load().calibration
        return _file_input(cal)() if cal is not None else {}
    return inputs


__all__ = ["CAMPAIGN", "GATES", "STAGE_COST_S", "critical_path_first", "node_id", "plan_graph", "simulate_node",
           "stage_cost"]
