"""`fusionctl evaluate RUN_DIR...`: register the tracker and score every estimate."""

from __future__ import annotations

import functools
import json
import sys
import time
from pathlib import Path

import click

from fusionctl.cli._progress import stage_line
from fusionctl.cli._common import jobs_option, map_runs, run_dirs_argument, runs_failed, successes
from fusionctl.core.registration import LOSSES
from fusionctl.errors import FusionError
from fusionctl.stages.evaluate import MODES, SOURCES, evaluate_run, write_summary


def _um(v) -> str:
    return "-" if v is None else f"{v * 1e6:8.1f}"


def summary(doc: dict) -> list[str]:
    """Lines describing one run's evaluation."""
    reg = doc["registration"]
    a = doc["association"]
    flag = "  OPTIMISTIC (fitted on the scored data)" if doc.get("optimistic") else ""
    lines = [f"{doc['run']}: {doc['path']} {doc.get('feed_mm_s') or ''} mm/s, registration {reg['mode']} on "
             f"{', '.join(reg['fitted_on']) or '?'} ({reg['source']}, residual RMS {_um(reg['rms_m']).strip()} um"
             f"{', fixed: ' + ', '.join(reg['fixed']) if reg.get('fixed') else ''}){flag}",
             f"  tracker {a['n_used']} of {a['n_tracker']} points used ({a['n_dropouts']} dropouts) "
             f"over {a['overlap_s']:.2f} s",
             f"  {'estimator':<16} {'RMSE x':>8} {'RMSE y':>8} {'RMSE 3d':>8} {'maxAE 3d':>8} {'Std 3d':>8}"
             + (f" {'truth 3d':>8}" if doc.get("simulated") else "") + "   (um)"]
    for name, e in doc["estimators"].items():
        ax = e["axes"]
        truth = e.get("truth", {}).get("3d", {}).get("rmse_m") if doc.get("simulated") else None
        lines.append(f"  {name:<16} {_um(ax['x']['rmse_m'])} {_um(ax['y']['rmse_m'])} {_um(ax['3d']['rmse_m'])} "
                     f"{_um(ax['3d']['maxae_m'])} {_um(ax['3d']['std_m'])}"
                     + (f" {_um(truth)}" if doc.get("simulated") else ""))
    return lines


@click.command("evaluate")
@run_dirs_argument
@click.option("--mode", type=click.Choice(MODES), default=None,
              help="Data the registration is fitted on (default: the calibration run of the run's campaign "
                   "root (a folder with campaign.json) with the same robot, tool and calibration, else such "
                   "repetitions, else the run itself, flagged optimistic).")
@click.option("--source", type=click.Choice(SOURCES), default="rpd", show_default=True,
              help="Reference TCP of the registration fit and of the tool orientation: the controller's (rpd), "
                   "FK of the encoders (fk) or, for simulated runs, the truth.")
@click.option("--registration-from", "registration", type=click.Path(exists=True), metavar="RUN|FILE",
              help="Fit the registration on this run, or read it from a registration.json or a calibration "
                   "file with a [registration] table.")
@click.option("--calibration", metavar="FILE|none",
              help="Calibration for --source fk and FK(target_q) instead of run.toml's ('none': nominal).")
@click.option("-e", "--estimator", "estimators", multiple=True, metavar="NAME",
              help="Score only these estimates (repeatable; default: every estimates/*.parquet).")
@click.option("--summary", "summary_file", type=click.Path(dir_okay=False), metavar="FILE.json",
              help="Also write the campaign aggregation of the evaluated runs (averages over repetitions, "
                   "improvement over rpd, ISO 9283 over repetitions).")
@click.option("--force", is_flag=True,
              help="Replace an evaluation that was made with a differently sourced registration "
                   "(default: refuse, so a campaign's metrics are not silently overwritten).")
@click.option("--loss", type=click.Choice(LOSSES), default=None,
              help="Robust loss of the registration fit (default: soft_l1 at 0.1 mm, as before); the outliers "
                   "(residual above median + 5 MAD) are counted in registration.json and the report.")
@click.option("--loss-scale-mm", type=click.FloatRange(min=0.0, min_open=True), default=None, metavar="MM",
              help="Scale of --loss: residuals beyond it weigh less (default 0.1 mm).")
@jobs_option
@click.option("--json", "as_json", is_flag=True,
              help="Print a JSON list of every run's metrics.json (schemas/metrics.schema.json, "
                   "`fusionctl schema metrics`).")
def command(run_dirs, mode, source, registration, calibration, estimators, summary_file, force, loss,
            loss_scale_mm, jobs, as_json) -> None:
    """Register the laser tracker to the robot base and score every estimate against it:
    writes evaluation/registration.json, metrics.json and reference.parquet per run.

    Several runs: a failing run is reported and the others still complete (exit 1 if any failed).

    \b
    Example:
      fusionctl evaluate runs/triangle_f150_r01
      fusionctl evaluate runs/* -j 2 --summary summary.json
    """
    from fusionctl.stages.poses import is_pose_run

    if all(is_pose_run(r) for r in run_dirs):
        _pose_tables(run_dirs, calibration, as_json)
        return
    failures: list[tuple[str, FusionError]] = []
    docs = []
    robust = None
    if loss is not None or loss_scale_mm is not None:
        robust = (loss or "soft_l1", 1e-3 * (loss_scale_mm if loss_scale_mm is not None else 0.1))
    one = functools.partial(evaluate_run, mode=mode, registration=registration, source=source,
                            estimators=list(estimators) or None, calibration=calibration, force=force, robust=robust)
    t0 = time.perf_counter()
    tty = sys.stderr.isatty()
    for run, doc in successes(map_runs(one, run_dirs, jobs), len(run_dirs), failures):
        if not tty and not as_json:           # piped: one log line per finished stage (seconds since the command began)
            click.echo(stage_line("computed", "evaluate", Path(run).name, time.perf_counter() - t0), err=True)
        docs.append(doc)
        if not as_json:
            click.echo("\n".join(summary(doc)))
        for note in doc["registration"].get("notes", []):
            click.secho(f"  note: {note}" if not as_json else f"{doc['run']}: note: {note}", fg="yellow", err=True)
    if as_json:
        click.echo(json.dumps(docs, indent=2))
    if summary_file and docs:
        ok = [r for r in run_dirs if r not in {f for f, _ in failures}]
        write_summary([Path(r) for r in ok], summary_file)
        click.echo(f"campaign summary: {summary_file}", err=True)
    if failures:
        raise runs_failed(len(failures), len(run_dirs), "runs", [r for r, _ in failures], "the others were evaluated.",
                          [e.exit_code for _, e in failures])


def _pose_tables(run_dirs, calibration, as_json) -> None:
    """Pose-table runs: nominal and calibrated FK statistics per axis and 3-D."""
    from fusionctl.stages.poses import evaluate_pose_run

    docs = [evaluate_pose_run(run, calibration=calibration) for run in run_dirs]
    if as_json:
        click.echo(json.dumps(docs, indent=2))
        return
    for doc in docs:
        click.echo(f"{doc['run']}: {doc['n_poses']} poses (calibration: {doc['calibration'] or 'none'})")
        click.echo(f"  {'model':<34} {'axis':<4} {'RMSE':>7} {'mean':>7} {'Std':>7} {'p95':>7} {'max':>7}   (mm)")
        for key, label in (("nominal", "nominal FK, own registration"),
                           ("calibrated", "calibrated FK, registration refit"),
                           ("calibrated_fitted_registration", "calibrated FK, its registration")):
            if key not in doc:
                continue
            for axis in ("x", "y", "z", "3d"):
                s = doc[key][axis]
                click.echo(f"  {label:<34} {axis:<4} " + " ".join(
                    f"{s[k] * 1e3:7.3f}" for k in ("rmse_m", "mean_m", "std_m", "p95_m", "max_m")))
