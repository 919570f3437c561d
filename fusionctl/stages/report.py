"""The report stage: a run or campaign folder in, ``report/`` (index.html and the figures/
it shows; the run's recording.rrd when asked, or later on request) out, written whole and
atomically.

    report_run(run_dir) -> Path          # <run>/report/index.html
    run_recording_file(run_dir)          # <run>/report/recording.rrd, made when missing or stale
    report_campaign(root) -> Path        # <root>/report/index.html

A report renders with whatever the run holds (no truth for a real run, no EKF, no
tracker) and says what is missing; only a missing ``evaluation/metrics.json`` is an
error (the metrics table is the report's point), raised as ``ReportError`` (exit 1).
Reading a run or a campaign is ``fusionctl.report.run_loader`` and
``fusionctl.report.campaign_loader``; drawing and writing the page is ``fusionctl.report``'s.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path

from fusionctl.errors import ConfigError, FusionError, ReportError
from fusionctl.io.atomic import atomic_dir
from fusionctl.io.atomic import write_bytes as atomic_write_bytes
from fusionctl.io.outputs import check_output
from fusionctl.progress import Progress, emit
from fusionctl.report import aggregate
from fusionctl.report.campaign_loader import (
    campaign_evidence, campaign_roles, is_campaign, load_campaign, report_is_stale,
)
from fusionctl.report.inputs import read_json_object
from fusionctl.report.model import CampaignRun, palette_for
from fusionctl.report.run_loader import load_run
from fusionctl.rundir import RunDir
from fusionctl.stages.poses import is_pose_run, report_pose_run


# --------------------------------------------------------------------------- run report
RECORDING = "recording.rrd"


def report_run(run_dir: str | Path, *, recording: bool = False, self_contained: bool = False) -> Path:
    """Render ``<run>/report/``; returns its index.html.

    The page shows the figures from ``figures/<id>.png`` beside it, or, when
    ``self_contained``, embeds them (one file to mail; no figures/ then). ``recording``:
    also write ``recording.rrd`` (else ``fusionctl view`` makes it on first use:
    ``run_recording_file``).
    """
    # matplotlib, rerun and jinja2: loaded when a report is drawn, not when this module is imported
    from fusionctl.report import recording as rerun_recording
    from fusionctl.report import render, run_figures

    check_output(RunDir(run_dir).report, Path(run_dir), what="report")   # before any work
    data = load_run(run_dir)
    with palette_for(data.estimators):
        figs = run_figures.run_figures(data)
        rrd = rerun_recording.run_recording(data) if recording else b""
        html = render.render_run(data, figs, recording=RECORDING if rrd else None, embed=self_contained,
                                 recorded=recording)
    return _write_report_dir(RunDir(data.root).report, html, figs, embed=self_contained,
                             files={RECORDING: rrd} if rrd else {})


def recording_is_stale(run_dir: str | Path) -> bool:
    """True when ``<run>/report/recording.rrd`` is missing or older than any of the run's inputs."""
    return report_is_stale(Path(run_dir), RunDir(run_dir).report / RECORDING)


def run_recording_file(run_dir: str | Path) -> tuple[Path, bool]:
    """``<run>/report/recording.rrd`` for the viewer, made from the run's current data when it
    is missing or stale (older than an input), else kept; returns (the file, whether it was
    made). The page is not touched. Raises ReportError when the run has nothing to show in
    3-D or the report folder cannot be written."""
    from fusionctl.report import recording as rerun_recording

    run_dir = Path(run_dir)
    target = RunDir(run_dir).report / RECORDING
    if not recording_is_stale(run_dir):
        return target, False
    check_output(target.parent, run_dir, what="report")
    data = load_run(run_dir)
    with palette_for(data.estimators):
        rrd = rerun_recording.run_recording(data)
    if not rrd:
        raise ReportError("no recording: the run has nothing to show in 3-D", file=run_dir)
    try:
        target.parent.mkdir(exist_ok=True)
        atomic_write_bytes(target, rrd)
    except OSError as exc:
        raise ReportError(f"cannot write the recording ({exc.strerror or exc}); run `fusionctl report "
                          f"--recording` on a copy of the run you can write to", file=target) from None
    return target, True


# --------------------------------------------------------------------------- campaigns
def _report_one(run_dir: Path, recording: bool = False, self_contained: bool = False) -> tuple[Path | None, str]:
    """report_run for a worker process: (index.html, "") or (None, the error's message)."""
    try:
        return report_run(run_dir, recording=recording, self_contained=self_contained), ""
    except FusionError as exc:
        return None, str(exc)


def _render_runs(todo: list[CampaignRun], jobs: int, progress: Progress | None, **options: bool) -> None:
    if jobs <= 1 or len(todo) <= 1:
        results = []
        for k, run in enumerate(todo, 1):
            emit(progress, "report", done=k, total=len(todo), item=run.name)
            results.append(_report_one(run.dir, **options))
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        # spawn, not fork: rerun's SDK keeps threads that a forked child must not inherit
        ctx = mp.get_context("spawn")
        with ProcessPoolExecutor(max_workers=min(jobs, len(todo)), mp_context=ctx) as pool:
            results = []
            for k, res in enumerate(pool.map(functools.partial(_report_one, **options), [r.dir for r in todo]), 1):
                emit(progress, "report", done=k, total=len(todo), item=todo[k - 1].name)
                results.append(res)
    for run, (index, error) in zip(todo, results):
        if index is not None:
            run.report = index
        else:
            run.status, run.error = "failed", f"report: {error}"


def _write_report_dir(target: Path, html: str, figs: list, *, embed: bool,
                      files: dict[str, bytes] | None = None) -> Path:
    """``target``/index.html, figures/<id>.png unless the page ``embed``s them, and ``files``
    (name: bytes), replacing the folder whole; returns the page."""
    with atomic_dir(target) as tmp:
        if not embed:
            (tmp / "figures").mkdir()
            for fig in figs:
                if fig.png is not None:
                    (tmp / "figures" / f"{fig.id}.png").write_bytes(fig.png)
        for name, data in (files or {}).items():
            (tmp / name).write_bytes(data)
        (tmp / "index.html").write_text(html, encoding="utf-8")
    return target / "index.html"


def report_campaign(root: str | Path, *, runs: str = "stale", jobs: int = 1,
                    progress: Progress | None = None, recording: bool = False,
                    self_contained: bool = False) -> Path:
    """Render ``<root>/report/index.html`` for a campaign; returns it.

    ``runs``: "stale" renders the run reports that are missing or older than their inputs,
    "all" re-renders every run report, "none" only the campaign page; ``jobs`` run reports
    render in parallel processes. A run whose report fails is listed with its error; the
    campaign report itself still renders. ``progress`` gets a "report" step per run report.
    ``recording`` and ``self_contained`` as for ``report_run`` (the latter for every page).
    """
    from fusionctl.report import campaign_figures, render  # matplotlib, jinja2: see report_run

    if runs not in ("stale", "all", "none"):
        raise ValueError(f"runs must be stale, all or none, not {runs!r}")
    root = Path(root)
    camp = load_campaign(root)
    target = check_output(root / "report", root, inputs=[r.dir for r in camp.runs if r.dir is not None],
                          what="campaign report")      # before anything is written
    todo = [r for r in camp.scored if r.dir is not None and
            (runs == "all" or (runs == "stale" and report_is_stale(r.dir)))]
    _render_runs(todo, jobs, progress, recording=recording, self_contained=self_contained)
    agg = aggregate.aggregate([(r.path, r.feed_mm_s, r.repetition, r.name, r.metrics) for r in camp.scored])
    evidence = campaign_evidence(camp, agg)
    with palette_for(agg.estimators):
        figs = campaign_figures.campaign_figures(agg)
        html = render.render_campaign(camp, agg, figs, attribution=evidence["attribution"],
                                      comparison=evidence["paper"], embed=self_contained)
    return _write_report_dir(target, html, figs, embed=self_contained)


def report_sweep(root: str | Path, *, self_contained: bool = False) -> Path:
    """Render ``<root>/report/index.html`` of a sweep (``<root>/sweep.json``): each estimator's
    error and the fusion's marginal gain against each swept parameter, from the points' campaigns."""
    from fusionctl.report import campaign_figures, render  # matplotlib, jinja2: see report_run

    root = Path(root)
    doc = read_json_object(root / "sweep.json")
    if not isinstance(doc, dict) or not isinstance(doc.get("points"), list):
        raise ReportError("not a sweep (no readable sweep.json)", file=root / "sweep.json")
    points, listed = [], []
    for p in doc["points"]:
        folder = root / str(p.get("root", ""))
        values = {str(k): v for k, v in (p.get("values") or [])}
        try:
            camp = load_campaign(folder)
        except FusionError:
            camp = None
        agg = aggregate.aggregate([(r.path, r.feed_mm_s, r.repetition, r.name, r.metrics) for r in camp.scored]) \
            if camp is not None else aggregate.Aggregate([])
        points.append((values, agg))
        index = folder / "report" / "index.html"
        listed.append({"name": p.get("name"), "scored": bool(agg.groups),
                       "href": _href_rel(root / "report", index) if index.is_file() else None})
    labels = aggregate.estimator_order(e for _, a in points for e in a.estimators)
    first = next((root / str(p.get("root", "")) for p in doc["points"]), root)
    roles = campaign_roles(first, labels)
    has_truth = any(g.stats.get("truth") for _, a in points for g in a.groups)
    series = aggregate.sweep_series(points, roles, ref="truth" if has_truth else "tracker")
    with palette_for(labels):
        figs = [campaign_figures.sweep_figure(s, i) for i, s in enumerate(series, 1)]
        html = render.render_sweep(doc, series, figs, listed, root, embed=self_contained)
    return _write_report_dir(check_output(root / "report", root, inputs=[root / "points"], what="report"),
                             html, figs, embed=self_contained)


def _href_rel(from_dir: Path, target: Path) -> str:
    return Path(os.path.relpath(target, from_dir)).as_posix()


def report(path: str | Path, *, runs: str = "stale", jobs: int = 1,
           progress: Progress | None = None, recording: bool = False, self_contained: bool = False) -> Path:
    """Report a run directory or a campaign folder, whichever ``path`` is (``runs``, ``jobs``
    and ``progress`` apply to campaigns; ``recording`` to run reports, ``self_contained``
    to every page)."""
    p = Path(path)
    if (p / "run.toml").is_file():
        if is_pose_run(p):
            return report_pose_run(p)        # one page with its figures embedded, always
        return report_run(p, recording=recording, self_contained=self_contained)
    if (p / "sweep.json").is_file():
        return report_sweep(p, self_contained=self_contained)
    if is_campaign(p):
        return report_campaign(p, runs=runs, jobs=jobs, progress=progress, recording=recording,
                               self_contained=self_contained)
    raise ConfigError("neither a run directory (no run.toml) nor a campaign folder "
                      "(no campaign.json, no run folders)", file=p)


# load_run, load_campaign, is_campaign and campaign_evidence belong to the report model
# (fusionctl.report.run_loader, .campaign_loader); named here too for the stage's callers.
__all__ = ["report_run", "run_recording_file", "recording_is_stale", "report_campaign", "report_sweep", "report",
           "load_run", "load_campaign", "is_campaign", "campaign_evidence"]
