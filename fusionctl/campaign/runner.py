"""``run_campaign``: plan a pipeline's stage graph over its runs and run it incrementally.

Campaign graph (docs/campaign.md):

    simulate(run) ─▶ ingest(run) ─▶ estimate(run, label) ─▶ evaluate(run) ─▶ report(run) ─▶ campaign report
                                          ▲                     ▲  ▲
    ingest(calibration run) ─▶ calibrate ("fit") ──────────────┘  │
                           └─▶ registration (mode calibration-run)

Runs whose run.toml path is ``calibration`` (or that ``[calibrate] runs`` names) are
reference runs: ingested and used for the calibration and registration fits, never
scored. A root belongs to one pipeline (``<root>/.fusionctl/campaign.json``); one
campaign at a time may work on it (a lock file). Nothing is written outside the root: a
``[runs]`` folder outside it is copied in (its inputs) and processed there (``copyin``).
"""

from __future__ import annotations

import contextlib
import fnmatch
import glob as _glob
import json
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fusionctl import __version__
from fusionctl.campaign import cache, copyin
from fusionctl.campaign.executors import make_executor
from fusionctl.campaign.graph import OK, Node, NodeState, run_graph
from fusionctl.campaign.plugins import plugin_identity
from fusionctl.campaign.tasks import StageFunctions, default_stages
from fusionctl.config import config_hash, key_line
from fusionctl.errors import ConfigError, FusionError, OutputExistsError, UnsafeOutputError
from fusionctl.io.atomic import RUN_LOCK, clean_temporaries, dir_lock, folder_lock, write_text
from fusionctl.io.digest import file_sha256
from fusionctl.jsonsafe import json_safe
from fusionctl.pipeline import (FIT, NONE, Pipeline, check_calibrate_options, check_estimators, check_simulate,
                                load_pipeline, validation_key)

SUMMARY = "campaign-summary.json"
MARKER = "campaign.json"
CALIBRATION_FILE = "calibration.toml"
REGISTRATION_FILE = "registration.json"
CAMPAIGN = "campaign"             # the "run" name of campaign-level stages in ids


class CampaignBusyError(FusionError):
    """Another campaign process holds the root's lock."""


class _RunBusy(Exception):
    """A run's ingest lock is held (by an ingest outside this campaign)."""


@dataclass
class RunPlan:
    """One run of the campaign as planned: its folder, path and feed, its role."""

    name: str
    dir: Path
    path: str | None = None       # run.toml `path` (None when run.toml cannot be read)
    feed_mm_s: float | None = None
    repetition: int | None = None
    reference: bool = False       # a calibration run: fitted on, not scored
    simulated: bool = False       # made by this campaign's [simulate] (run.toml exists only after)
    info: Any = None              # RunInfo once run.toml was read
    error: str | None = None      # run.toml unreadable
    source: Any = None            # copyin.Source: a run folder outside the root, processed as a copy in ``dir``
    copied: list[str] = field(default_factory=list)   # its input files copied by this invocation

    def load(self) -> Any:
        """run.toml's RunInfo (read once); raises the ConfigError when it cannot be read."""
        from fusionctl.rundir import read_run_toml

        if self.info is None and self.error is None:
            try:
                self.info = read_run_toml(self.dir)
            except FusionError as exc:
                self.error = str(exc)
        if self.error is not None:
            raise ConfigError(self.error)
        return self.info

    def load_quietly(self) -> None:
        with contextlib.suppress(FusionError):
            self.load()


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
                "fusionctl_version": __version__}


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


def run_campaign(pipeline: str | Path | Pipeline, root: str | Path, *, jobs: int | None = None,
                 executor: str = "local", scheduler: str | None = None, force: bool = False,
                 progress: Any = None, stages: StageFunctions | None = None) -> Summary:
    """Run every stage of ``pipeline`` over its runs under ``root``; stages already up to date are skipped.

    ``jobs`` local worker processes (default: the machine's cores), or ``executor="dask"``
    with ``scheduler`` an address of a running Dask scheduler. ``force`` recomputes every
    stage but the simulation (remade only when its spec changes). ``progress`` (e.g.
    ``fusionctl.campaign.progress.Progress``) gets ``start(phase, nodes)`` and
    ``update(phase, node, state)`` on every change of a stage's state.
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
            _clean_state_temporaries(root)
            copy_in(runs, progress)
            for run in runs:
                if run.dir.is_dir():
                    # not under an ingest of the run that runs outside the campaign: its files
                    with contextlib.suppress(_RunBusy), dir_lock(run.dir, RUN_LOCK, busy=_RunBusy):
                        clean_temporaries(run.dir)
            write_campaign_json(pipe, root, runs)
            _prune(pipe, runs)
            live: dict[str, NodeState] = {}

            def summary_now() -> Summary:
                return _summary(pipe, root, plan, live, runs, t0, exe.name)

            def write_summary_before_report(ok_deps):
                # The campaign report reads campaign-summary.json: write it when every run is done.
                write_summary(root, summary_now())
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
                if progress is not None:
                    progress.update(pipe.name, node, st)

            if progress is not None:
                progress.start(pipe.name, plan)
            states = run_graph(plan, exe, version=cache.code_version(), force=force, on_change=on_change,
                               on_idle=getattr(progress, "tick", None))
            summary = _summary(pipe, root, plan, states, runs, t0, exe.name)
            write_summary(root, summary)
            return summary
    finally:
        exe.close()


# ---------------------------------------------------------------- runs and root


def discover_runs(pipe: Pipeline, root: Path | None = None) -> list[RunPlan]:
    """The run directories a ``[runs]`` table names (folders, then glob matches), checked.

    With ``root``, a run folder outside it is planned as a copy ``<root>/<name>`` of it
    (``RunPlan.source``; ``copy_in`` makes the copy); else every run is processed in place.
    """
    base = pipe.file.parent
    found: list[tuple[Path, copyin.Source]] = []   # each folder, with how the pipeline named it
    assert pipe.runs is not None
    text = _pipeline_text(pipe)
    folders_line, glob_line = key_line(text, "runs", "folders"), key_line(text, "runs", "glob")
    for i, folder in enumerate(pipe.runs.folders):
        p = (base / folder).resolve()
        if not (p / "run.toml").is_file():
            raise ConfigError(f"'{folder}' is not a run directory (no run.toml in {p})", file=pipe.file,
                              key=f"runs.folders[{i}]", line=folders_line)
        found.append((p, copyin.Source(p, f"runs.folders[{i}]", folder, folders_line)))
    if pipe.runs.glob:
        pattern = pipe.runs.glob if os.path.isabs(pipe.runs.glob) else str(base / pipe.runs.glob)
        matches = [Path(m).resolve() for m in sorted(_glob.glob(pattern))]
        matches = [m for m in matches if (m / "run.toml").is_file()]
        if not matches:
            raise ConfigError(f"glob '{pipe.runs.glob}' matches no run directory (folders with a run.toml) "
                              f"under {base}", file=pipe.file, key="runs.glob", line=glob_line)
        known = {f for f, _ in found}
        found.extend((m, copyin.Source(m, "runs.glob", str(m), glob_line)) for m in matches if m not in known)
    plans = _run_plans(pipe, [f for f, _ in found])
    if root is None:
        return plans
    root = root.resolve()
    for plan, (folder, src) in zip(plans, found):
        if folder.is_relative_to(root):
            continue
        copy = root / folder.name
        copyin.check_copy(src, copy, plan.info, file=pipe.file)
        plan.source, plan.dir = src, copy
        plan.info = None               # read again from the copy once it is made
    return plans


def copy_in(runs: list[RunPlan], progress: Any = None) -> None:
    """Make or update the copies of the runs that lie outside the root (``RunPlan.source``)."""
    from fusionctl.rundir import read_run_toml

    note = getattr(progress, "note", None)
    for r in runs:
        if r.source is None:
            continue
        info = None
        with contextlib.suppress(FusionError):   # an unreadable run.toml is copied as it is: ingest reports it
            info = read_run_toml(r.source.dir)
        r.copied = copyin.sync_copy(r.source.dir, r.dir, info)
        if r.copied and note is not None:
            note(copy_message(r.name, r.source.dir, r.dir, len(r.copied)))


def copy_message(name: str, src: Path | str, copy: Path | str, n: int) -> str:
    """One line saying that (and where) input files of a run outside the root were copied in."""
    return (f"run '{name}' lies outside --root: {n} input file(s) copied from {src} to {copy}, "
            "where it is processed; the source folder is only read")


def _pipeline_text(pipe: Pipeline) -> str:
    try:
        return pipe.file.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError):
        return ""


def simulated_runs(pipe: Pipeline, root: Path, known: list | None = None) -> list[RunPlan]:
    """The runs the ``[simulate]`` table makes, as they will lie under ``root``.

    ``known`` is the list the root's marker kept from the last run of this same pipeline
    file ([name, path, feed, repetition] each), which spares importing the simulator.
    """
    if known is None:
        from fusionctl.sim.spec import parse_simulate

        spec = parse_simulate(pipe.raw, file=pipe.file)
        known = [[r.name, r.path, r.feed_mm_s, r.repetition] for r in spec.run_specs()]
    return [RunPlan(name=n, dir=root / n, path=p, feed_mm_s=f, repetition=k, simulated=True)
            for n, p, f, k in known]


def read_marker(root: Path) -> dict[str, Any]:
    """``<root>/.fusionctl/campaign.json`` ({} when absent or unreadable)."""
    try:
        doc = json.loads((cache.state_dir(root) / MARKER).read_text())
    except (OSError, ValueError):
        return {}
    return doc if isinstance(doc, dict) else {}


def _run_plans(pipe: Pipeline, dirs: list[Path]) -> list[RunPlan]:
    seen: dict[str, Path] = {}
    for d in dirs:
        if d.name in seen:
            raise ConfigError(f"two runs are named '{d.name}' ({seen[d.name]} and {d}); run names must be "
                              "unique in a campaign", file=pipe.file, key="runs")
        seen[d.name] = d
    return [_read_plan(d) for d in dirs]


def _read_plan(d: Path) -> RunPlan:
    plan = RunPlan(name=d.name, dir=d)
    plan.load_quietly()
    if plan.info is not None:
        plan.path, plan.feed_mm_s, plan.repetition = plan.info.path, plan.info.feed_mm_s, plan.info.repetition
    return plan


def check_root(pipe: Pipeline, root: Path, runs: list[RunPlan] | None) -> dict[str, Any]:
    """A root is new, empty, already this pipeline's, or holds only this campaign's runs (and its file).

    Returns the root's marker (``.fusionctl/campaign.json``), empty for a new root.
    """
    if root.exists() and not root.is_dir():
        raise ConfigError("--root is a file, expected a folder", file=root)
    marker = cache.state_dir(root) / MARKER
    if marker.is_file():
        try:
            doc = json.loads(marker.read_text())
            owner = doc.get("pipeline")
        except (OSError, ValueError, AttributeError):
            doc, owner = {}, None
        if owner is not None and owner != pipe.name:
            raise OutputExistsError(f"this root holds the campaign of pipeline '{owner}', not '{pipe.name}'; "
                                    "choose another --root", file=root)
        return doc if isinstance(doc, dict) else {}
    if not root.is_dir():
        return {}
    own = {r.dir for r in runs or []} | {pipe.file}
    foreign = [p for p in root.iterdir() if p.name != cache.STATE_DIR and p.resolve() not in own]
    if foreign:
        raise OutputExistsError(f"folder is not empty and not a fusionctl campaign root (e.g. '{foreign[0].name}'); "
                                "choose a new --root so nothing of yours is overwritten", file=root)
    return {}


# What the campaign writes at its root, and in every run folder: no run folder may be one of these.
CAMPAIGN_OUTPUTS = ("report", SUMMARY, "campaign.json", "pipeline.toml", CALIBRATION_FILE, REGISTRATION_FILE,
                    cache.STATE_DIR)
RUN_OUTPUTS = ("streams", "aligned", "timing.json", "estimates", "evaluation", "report", cache.STATE_DIR)


def check_outputs(root: Path, runs: list[RunPlan]) -> None:
    """No output of the campaign may coincide with (or hold) a run folder, nor leave its folder
    through a symbolic link; UnsafeOutputError (exit 2) naming the folder, before anything is written."""
    from fusionctl.io.outputs import check_output

    dirs = [r.dir for r in runs]
    for r in runs:
        if r.dir.resolve() == root.resolve():
            raise UnsafeOutputError(f"run '{r.name}' is the campaign root itself; the campaign writes its "
                                    "report and state there: put the run in a folder of its own", file=r.dir)
    for name in CAMPAIGN_OUTPUTS:
        check_output(root / name, root, inputs=dirs, what=f"campaign's {name}")
    for r in runs:
        others = [d for d in dirs if d != r.dir]
        for name in RUN_OUTPUTS:
            check_output(r.dir / name, r.dir, inputs=others, what=f"run's {name}")


@contextlib.contextmanager
def lock_root(root: Path) -> Iterator[None]:
    """Hold ``<root>/.fusionctl/lock``; the kernel releases it if the process is killed."""
    with folder_lock(root, "lock", busy=lambda: CampaignBusyError(
            "another fusionctl campaign is running on this root; wait for it to finish", file=root)):
        yield


# ---------------------------------------------------------------- the graph


def _id(run: str, stage: str) -> str:
    return f"{run}/{stage}"


def simulate_node(pipe: Pipeline, root: Path, run: RunPlan, stages: StageFunctions) -> Node:
    """One simulated run: depends on the [simulate] physics and this run's path/feed/repetition only."""
    table = {k: v for k, v in (pipe.simulate or {}).items() if k != "runs"}
    doc = {"name": pipe.name, "simulate": pipe.simulate}
    for key in ("robot", "tool"):
        if pipe.raw.get(key) is not None:
            doc[key] = pipe.raw[key]
    return Node(id=_id(run.name, "simulate"), stage="simulate", manifest=f"simulate-{run.name}", base=root,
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


def plan_graph(pipe: Pipeline, root: Path, runs: list[RunPlan], stages: StageFunctions) -> list[Node]:
    """The nodes of the campaign in priority order: simulations, reference runs, scored runs, report."""
    refs = _reference_runs(pipe, runs)
    for r in refs:
        r.reference = True
    scored = [r for r in runs if not r.reference]
    if not scored:
        raise ConfigError("the campaign has no run to score (every run is a calibration run)", file=pipe.file,
                          key="runs")
    need_fit = pipe.uses_fit() or pipe.calibration == FIT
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

        return Node(id=_id(r.name, "ingest"), stage="ingest", base=r.dir, run=r.name, func=stages.ingest,
                    config={"formats": pipe.ingest.formats, "rates": pipe.ingest.rates},
                    deps=(_id(r.name, "simulate"),) if r.simulated else (),
                    kwargs={"run_dir": str(r.dir), "formats": pipe.ingest.formats or None,
                            "rates": list(pipe.ingest.rates)},
                    extra_inputs=raw_inputs, outputs=("streams", "aligned", "timing.json"))

    # The list order is the priority among ready stages: the reference runs' chain first (it
    # gates every calibrated estimator and the registration), then run by run, depth first.
    for r in refs:
        if r.simulated:
            nodes.append(simulate_node(pipe, root, r, stages))
        nodes.append(ingest_node(r))
    ref_ingests = tuple(_id(r.name, "ingest") for r in refs)
    cal_id = _id(CAMPAIGN, "calibrate")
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
    reg_id = _id(CAMPAIGN, "registration")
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
            deps = [_id(r.name, "ingest")]
            cal_arg = cal           # None: run.toml's; "none": the nominal model; or a file
            if cal == FIT:
                deps.append(cal_id)
                cal_arg = str(root / CALIBRATION_FILE)
            robot = e.robot or pipe.robot
            node = Node(id=_id(r.name, f"estimate-{e.label}"), stage=f"estimate-{e.label}", base=r.dir,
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
        deps = [_id(r.name, "ingest"), *est_ids, *eval_deps]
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
            siblings = [_id(o.name, "ingest") for o in groups[(r.path, r.feed_mm_s)] if o is not r]
            deps.extend(siblings)
            soft.update(siblings)
            kw["siblings"] = [str(o.dir) for o in groups[(r.path, r.feed_mm_s)] if o is not r]

        def prepare(ok, _est=tuple(est_ids)):
            return {"estimators": sorted(i.split("/estimate-", 1)[1] for i in _est if i in ok)}

        nodes.append(Node(id=_id(r.name, "evaluate"), stage="evaluate", base=r.dir, run=r.name,
                          func=stages.evaluate, config={"mode": mode, "source": pipe.registration.source,
                                                        "calibration": pipe.calibration},
                          deps=tuple(deps), soft=frozenset(soft), min_soft_ok=1, kwargs=kw, prepare=prepare,
                          extra_inputs=eval_inputs,
                          outputs=("evaluation/metrics.json", "evaluation/registration.json"),
                          remove_on_failure=("evaluation/metrics.json",)))
        if pipe.report.runs:
            nodes.append(Node(id=_id(r.name, "report"), stage="report", base=r.dir, run=r.name,
                              func=stages.report_run, config={}, deps=(_id(r.name, "evaluate"),),
                              kwargs={"run_dir": str(r.dir)}, outputs=("report",)))
    if pipe.report.campaign:
        last = [n.id for n in nodes if n.stage in ("evaluate", "report")]
        nodes.append(Node(id=_id(CAMPAIGN, "campaign-report"), stage="campaign-report", base=root,
                          func=stages.report_campaign, config={}, deps=tuple(last), soft=frozenset(last),
                          kwargs={"root": str(root)}, outputs=("report",)))
    return nodes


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


def _clean_state_temporaries(root: Path) -> None:
    """Leftovers of interrupted simulations in ``<root>/.fusionctl``."""
    import shutil

    for p in cache.state_dir(root).glob(".tmp-*"):
        shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
    for p in root.glob(".tmp-*"):
        shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)


def write_campaign_json(pipe: Pipeline, root: Path, runs: list[RunPlan]) -> None:
    """``<root>/campaign.json`` (the scored runs, the campaign report's list, and the reference
    runs) and ``<root>/pipeline.toml`` (a copy of the pipeline file)."""
    def entry(r: RunPlan) -> dict[str, Any]:
        rel = r.dir.relative_to(root).as_posix() if r.dir.is_relative_to(root) else str(r.dir)
        doc = {"name": r.name, "dir": rel, "path": r.path, "feed_mm_s": r.feed_mm_s, "repetition": r.repetition}
        if r.source is not None:
            doc["source"] = str(r.source.dir)
        return doc

    doc = {"name": pipe.name, "description": pipe.description, "pipeline": str(pipe.file),
           "fusionctl_version": __version__,
           "runs": [entry(r) for r in runs if not r.reference],
           "reference_runs": [entry(r) for r in runs if r.reference]}
    _write_if_changed(root / "campaign.json", json.dumps(doc, indent=2, sort_keys=True) + "\n")
    with contextlib.suppress(OSError):   # the pipeline as run, for the record
        _write_if_changed(root / "pipeline.toml", pipe.file.read_text(encoding="utf-8"))


def _write_if_changed(path: Path, text: str) -> None:
    try:
        if path.read_text(encoding="utf-8") == text:
            return
    except OSError:
        pass
    write_text(path, text)


def _prune(pipe: Pipeline, runs: list[RunPlan]) -> None:
    """Remove estimates the campaign made for labels no longer in the pipeline (so nobody scores them)."""
    labels = {e.label for e in pipe.estimators}
    for r in runs:
        d = cache.state_dir(r.dir)
        if not d.is_dir():
            continue
        for m in d.glob("estimate-*.json"):
            label = m.stem[len("estimate-"):]
            if label not in labels or r.reference:
                (r.dir / "estimates" / f"{label}.parquet").unlink(missing_ok=True)
                m.unlink(missing_ok=True)


# ---------------------------------------------------------------- summary


def _summary(pipe: Pipeline, root: Path, nodes: list[Node], states: dict[str, NodeState],
             runs: list[RunPlan], t0: float, executor: str) -> Summary:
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
    rep = states.get(_id(CAMPAIGN, "campaign-report"))
    if rep is not None and rep.status in OK:
        report = str(root / "report" / "index.html")
    return Summary(pipeline=pipe.name, root=root, runs=run_doc, campaign=camp, failed=failed,
                   elapsed_s=time.perf_counter() - t0, computed_stages=counts["computed"],
                   skipped_stages=counts["skipped"], blocked_stages=counts["blocked"], report=report,
                   executor=executor, tracebacks=tbs)


SWEEP = "sweep.json"


def run_sweep(pipe: Pipeline, root: Path, *, t0: float, **kw) -> Summary:
    """Every point of ``pipe``'s [sweep] as a campaign of its own under ``<root>/points/<point>``
    (cached per point like any campaign), then ``<root>/sweep.json`` and the sweep report."""
    from fusionctl.pipeline import point_pipeline, sweep_points
    from fusionctl.report.aggregate import file_slug

    root.mkdir(parents=True, exist_ok=True)
    points = []
    merged = Summary(pipeline=pipe.name, root=root, runs={}, campaign={}, failed=[], elapsed_s=0.0,
                     computed_stages=0, skipped_stages=0, blocked_stages=0, executor=kw.get("executor", "local"))
    for point in sweep_points(pipe.sweep):
        folder = root / "points" / file_slug(point.name)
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
    write_text(root / SWEEP, json.dumps(json_safe(doc), indent=1, sort_keys=True) + "\n")
    if pipe.report.campaign:
        from fusionctl.errors import FusionError as _FE
        from fusionctl.stages.report import report_sweep

        try:
            merged.report = str(report_sweep(root))
        except _FE as exc:
            merged.failed.append({"run": None, "stage": "sweep-report", "error": str(exc)})
    merged.elapsed_s = time.perf_counter() - t0
    write_summary(root, merged)
    return merged


def _evidence(root: Path) -> dict[str, Any] | None:
    """The fusion's marginal gain, the calibration's gain and the paper's metrics of the runs
    scored so far (None before any run is scored)."""
    from fusionctl.stages.report import campaign_evidence, load_campaign

    try:
        camp = load_campaign(root)
    except FusionError:
        return None
    return campaign_evidence(camp) if camp.scored else None


def write_summary(root: Path, summary: Summary) -> Path:
    """``<root>/campaign-summary.json`` (read by the campaign report)."""
    path = root / SUMMARY
    doc = summary.to_json()
    doc["evidence"] = _evidence(root)
    write_text(path, json.dumps(json_safe(doc), indent=1, sort_keys=True) + "\n")
    return path


__all__ = ["Summary", "run_campaign", "discover_runs", "plan_graph", "check_root", "write_summary"]
