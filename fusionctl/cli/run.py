"""`fusionctl run RUN... -e NAME`: run estimator plugins on ingested runs."""

from __future__ import annotations

import functools
import json
import sys
from pathlib import Path

import click

from fusionctl.cli._common import jobs_option, json_option, map_runs, resolve_jobs, run_dirs_argument, runs_failed
from fusionctl.config import load_toml, parse_set_pairs
from fusionctl.errors import ConfigError
from fusionctl.estimators import registry
from fusionctl.stages.estimate import DEFAULT_TIMEOUT_S, Outcome, check_label, check_timeout, merge_values, run_batch


@click.command("run")
@run_dirs_argument
@click.option("-e", "--estimator", "names", multiple=True, required=True, metavar="NAME",
              help="Estimator to run (repeatable); `fusionctl plugins` lists them.")
@click.option("--set", "set_pairs", multiple=True, metavar="KEY=VALUE",
              help="Config value (repeatable); LABEL.KEY=VALUE for one estimator only.")
@click.option("--config", "config_file", type=click.Path(dir_okay=False), metavar="FILE.toml",
              help="Config file: top-level keys for every estimator that has them, [NAME] tables for one.")
@click.option("--label", "labels", multiple=True, metavar="LABEL",
              help="Output name estimates/LABEL.parquet, one per -e in order (default: the name).")
@click.option("--calibration", type=click.Path(dir_okay=False), metavar="FILE",
              help="Calibration file instead of run.toml's ('none': the nominal model).")
@click.option("--robot", metavar="MODEL", help="Robot model name or file instead of run.toml's.")
@click.option("--timeout", "timeout_s", type=float, default=DEFAULT_TIMEOUT_S, show_default=True, metavar="SECONDS",
              help="Per estimator and run: a plugin still running after this fails (and is abandoned).")
@jobs_option
@json_option('a list, one object per estimator run: {"run", "label", "estimator", "ok", "path" (null when '
             'failed), "seconds", "error" (null when ok)}.')
def command(run_dirs, names, set_pairs, config_file, labels, calibration, robot, timeout_s, jobs,
            as_json) -> None:
    """Run estimators on ingested runs: aligned/ -> estimates/LABEL.parquet.

    Every estimator runs on every run; a failure is reported and the others still
    complete (exit 1 if any failed).

    \b
    Example:
      fusionctl run runs/triangle_f150_r01 -e rpd -e ekf
      fusionctl run runs/* -e ekf --set process=constant-jerk --label ekf-cj -j 2
    """
    check_timeout(timeout_s)
    workers = jobs
    if labels and len(labels) != len(names):
        raise ConfigError(f"give one --label per -e ({len(names)}), or none; got {len(labels)}")
    labels = labels or names
    for label in labels:
        check_label(label)
    dup = sorted({lab for lab in labels if labels.count(lab) > 1})
    if dup:
        raise ConfigError(f"output label '{dup[0]}' given twice; use --label to tell the runs apart")
    reg = registry()
    for name in names:
        reg.info(name)   # unknown name -> exit 2 before anything runs
    file_doc = load_toml(config_file) if config_file else None
    jobs = merge_values(list(zip(names, labels)), file_doc, parse_set_pairs(set_pairs), reg,
                        file=config_file)
    tty = sys.stderr.isatty()

    def progress(out: Outcome) -> None:
        if out.ok:
            if not as_json:
                click.echo(str(out.path))
            if tty:
                click.echo(f"  {out.job.label}: {out.seconds:.2f} s", err=True)
            elif not as_json:                   # piped: one log line per finished stage
                from fusionctl.cli._progress import stage_line

                click.echo(stage_line("computed", f"estimate-{out.job.label}", out.run.name, out.seconds), err=True)
        elif len(run_dirs) * len(jobs) > 1:      # a single failure is printed once, by the CLI
            click.secho(f"failed: {out.run}, {out.job.label}: {out.error}", fg="red", err=True)

    if resolve_jobs(workers) <= 1 or len(run_dirs) <= 1:
        outcomes = run_batch(run_dirs, jobs, calibration=calibration, robot=robot, registry=reg,
                             progress=progress, warn=_warn, timeout_s=timeout_s)
    else:
        outcomes = []
        # the workers see the same plugins as this process (entry points pickle; spawn keeps sys.path)
        from fusionctl.estimators import _installed_entry_points

        one = functools.partial(_run_one, jobs=jobs, calibration=calibration, robot=robot, timeout_s=timeout_s,
                                entry_points=list(_installed_entry_points()))
        for _, _, batch in map_runs(one, run_dirs, workers):
            for out in batch:
                progress(out)
            outcomes += batch
    if as_json:
        click.echo(json.dumps([{"run": str(o.run), "label": o.job.label, "estimator": o.job.name, "ok": o.ok,
                                "path": str(o.path) if o.ok else None, "seconds": round(o.seconds, 3),
                                "error": None if o.ok else str(o.error)} for o in outcomes], indent=2))
    failed = [o for o in outcomes if not o.ok]
    if not failed:
        return
    if len(outcomes) == 1:
        raise failed[0].error
    raise runs_failed(len(failed), len(outcomes), "estimator runs", sorted({o.job.label for o in failed}),
                      "the others were written.", [o.error.exit_code for o in failed])


def _warn(run, message: str) -> None:
    """A run's warning about its tool (``run_batch``'s ``warn``), on stderr as it happens."""
    click.secho(f"warning: {Path(run).resolve().name}: {message}", fg="yellow", err=True)


def _run_one(run, *, jobs, calibration, robot, timeout_s, entry_points) -> list[Outcome]:
    """Every job on one run (a worker process's share of ``fusionctl run -j N``)."""
    return run_batch([run], jobs, calibration=calibration, robot=robot, registry=registry(entry_points=entry_points),
                     warn=_warn, timeout_s=timeout_s)
