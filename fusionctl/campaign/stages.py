"""The real stages as the campaign calls them: keyword arguments in, a small JSON-able dict out.

This module is the campaign layer's one door to ``fusionctl.stages``: the graph's stage
adapters, and the few stage look-ups planning and the summary need (``calibrate_option_names``,
``evidence``, ``report_sweep``).

Each adapter imports its stage module inside the call (workers import only what they
run) and returns ``{"outputs": [...]}`` when the stage writes files the graph could not
name in advance. Errors are the stages' own FusionErrors.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from fusionctl.errors import FusionError


def simulate(*, doc: dict[str, Any], pipeline_file: str, root: str, run: str) -> dict[str, Any]:
    """Simulate run ``run`` of the pipeline document ``doc`` into ``<root>/<run>`` (replacing it whole).

    The simulator builds the run in a staging folder under ``<root>/.fusionctl``; the
    finished run then replaces ``<root>/<run>`` by a rename, so a killed simulation leaves
    either the previous run folder or the new one, never half of one.
    """
    import os
    import shutil
    import tempfile

    from fusionctl.sim.campaign import simulate_campaign
    from fusionctl.sim.spec import parse_simulate

    spec = parse_simulate(doc, file=pipeline_file)
    root_p = Path(root)
    state = root_p / ".fusionctl"
    state.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".tmp-sim-{run}.", dir=state))
    try:
        simulate_campaign(spec, staging / "out", only=run)
        target = root_p / run
        if target.exists():
            old = state / f".tmp-old-{run}.{os.getpid()}"
            os.replace(target, old)
            try:
                os.replace(staging / "out" / run, target)
            except OSError:
                os.replace(old, target)        # the previous run back: the next start would delete `old`
                raise
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(staging / "out" / run, target)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return {}


def ingest(*, run_dir: str, formats: dict | None = None, rates: list[float] | None = None) -> dict[str, Any]:
    from fusionctl.stages.ingest import ingest_run

    kw: dict[str, Any] = {"formats": formats or None}
    if rates:
        kw["rates"] = tuple(rates)
    result = ingest_run(run_dir, **kw)
    for w in result.warnings:        # on stderr as they happen (a low-confidence offset refused, the tool)
        print(f"warning: {Path(run_dir).name}: {w}", file=sys.stderr, flush=True)
    return {}


def calibrate(*, run_dirs: list[str], out: str, robot: str | None = None,
              options: dict | None = None) -> dict[str, Any]:
    """Fit a calibration file on the campaign's calibration run(s)."""
    from fusionctl.stages.calibrate import calibrate_runs

    kw: dict[str, Any] = dict(options or {})
    if robot is not None:
        kw["robot"] = robot
    calibrate_runs([Path(d) for d in run_dirs], Path(out), **kw)
    return {"file": out}


def estimate(*, run_dir: str, name: str, label: str, values: dict | None = None,
             calibration: str | None = None, robot: str | None = None,
             timeout_s: float | None = None) -> dict[str, Any]:
    """One estimator on one run; ``timeout_s`` None: the run stage's default timeout."""
    from fusionctl.stages.estimate import DEFAULT_TIMEOUT_S, run_estimator

    path = run_estimator(run_dir, name, values or None, label=label, calibration=calibration, robot=robot,
                         timeout_s=DEFAULT_TIMEOUT_S if timeout_s is None else timeout_s)
    return {"file": str(path)}


def registration(*, run_dirs: list[str], out: str, source: str = "rpd",
                 calibration: str | None = None) -> dict[str, Any]:
    """Fit ``T_tracker_base`` (and the SMR offset) on the calibration run(s); write it as JSON."""
    import json

    from fusionctl.io.atomic import write_text
    from fusionctl.stages.registration import fit_registration_runs

    fit = fit_registration_runs([Path(d) for d in run_dirs], source=source, mode="calibration-run",
                                calibration=calibration)
    write_text(Path(out), json.dumps(fit.to_dict(), indent=2) + "\n")
    return {"file": out}


def evaluate(*, run_dir: str, mode: str, source: str = "rpd", registration: str | None = None,
             estimators: list[str] | None = None, siblings: list[str] | None = None,
             calibration: str | None = None) -> dict[str, Any]:
    from fusionctl.stages.evaluate import evaluate_run

    # The campaign owns its runs' evaluation: it may replace one registered otherwise (by hand).
    kw: dict[str, Any] = {"mode": mode, "source": source, "calibration": calibration, "force": True}
    if registration is not None:
        kw["registration"] = Path(registration)
    if estimators is not None:
        kw["estimators"] = list(estimators)
    if siblings is not None:
        kw["siblings"] = [Path(s) for s in siblings]
    evaluate_run(run_dir, **kw)
    return {}


def report_run(*, run_dir: str, recording: bool = False, self_contained: bool = False) -> dict[str, Any]:
    from fusionctl.stages.report import report_run as _report_run

    return {"file": str(_report_run(run_dir, recording=recording, self_contained=self_contained))}


def report_campaign(*, root: str, self_contained: bool = False) -> dict[str, Any]:
    from fusionctl.stages.report import report_campaign as _report_campaign

    # Run reports are stages of their own in the campaign graph.
    return {"file": str(_report_campaign(root, runs="none", self_contained=self_contained))}


def file_slug(name: str) -> str:
    """The report's file-safe name for ``name`` (a sweep point's folder is named so)."""
    from fusionctl.report.aggregate import file_slug as _file_slug   # scipy, through core.metrics

    return _file_slug(name)


def report_sweep(*, root: str | Path) -> Path:
    """Render the sweep report of the sweep folder ``root``; returns its index.html."""
    from fusionctl.stages.report import report_sweep as _report_sweep

    return _report_sweep(Path(root))


def evidence(root: str | Path) -> dict[str, Any] | None:
    """The fusion's marginal gain, the calibration's gain and the paper's metrics of the runs
    scored so far under the campaign ``root`` (None before any run is scored)."""
    from fusionctl.stages.report import campaign_evidence, load_campaign

    try:
        camp = load_campaign(Path(root))
    except FusionError:
        return None
    return campaign_evidence(camp) if camp.scored else None


def calibrate_option_names() -> list[str]:
    """The keyword options ``[calibrate] options`` may set (those of the calibrate stage, but the robot)."""
    import inspect

    from fusionctl.stages.calibrate import calibrate_runs

    params = inspect.signature(calibrate_runs).parameters
    return [n for n, p in params.items() if p.kind is p.KEYWORD_ONLY and n not in ("robot",)]
