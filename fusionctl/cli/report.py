"""`fusionctl report RUN_DIR|CAMPAIGN_DIR...`: HTML reports, figures and rerun recordings."""

from __future__ import annotations

from pathlib import Path

import json

import click

from fusionctl.cli._common import jobs_option, json_option, resolve_jobs, runs_failed
from fusionctl.cli._progress import report_progress


@click.command("report")
@click.argument("paths", nargs=-1, required=True, type=click.Path(exists=True, path_type=Path))
@click.option("--runs", type=click.Choice(["stale", "all", "none"]), default="stale", show_default=True,
              help="For a campaign: render the run reports that are missing or older than their inputs "
                   "(stale), every run report (all), or only the campaign page (none).")
@click.option("--recording", is_flag=True,
              help="Also write each run report's rerun recording (report/recording.rrd); without it, "
                   "`fusionctl view RUN` makes the recording on first use.")
@click.option("--self-contained", is_flag=True,
              help="Embed the figures in index.html (one file to mail or move; a third larger) "
                   "instead of showing figures/*.png beside it.")
@jobs_option
@json_option('{"pages": [index.html written], "failed": [{"path", "error"}], "skipped": [plain files]}.')
def command(paths: tuple[Path, ...], runs: str, recording: bool, self_contained: bool, jobs: int | None,
            as_json: bool) -> None:
    """Render <run>/report/ (index.html and the figures/ it shows) for each run directory, or
    <campaign>/report/index.html for a campaign folder; prints each page written.

    Plain files among PATHS (e.g. a shell glob catching campaign.json) are skipped. For a
    campaign, --jobs run reports are rendered in parallel processes.

    \b
    Example:
      fusionctl report runs/triangle_f150_r01
      fusionctl report my-campaign --runs all -j 2
      fusionctl report runs/triangle_f150_r01 --recording --self-contained
    """
    from fusionctl.errors import ConfigError, FusionError
    from fusionctl.stages.report import report

    folders = [p for p in paths if p.is_dir()]
    for p in paths:
        if not p.is_dir():
            click.echo(f"note: skipped {p}: not a folder", err=True)
    if not folders:
        raise ConfigError("no run or campaign folder given")
    failures: list[tuple[Path, FusionError]] = []
    pages, failed = [], []
    for folder in folders:
        try:
            page = report(folder, runs=runs, jobs=resolve_jobs(jobs), progress=report_progress(),
                          recording=recording, self_contained=self_contained)
        except FusionError as exc:
            if len(folders) == 1:
                raise
            click.secho(f"failed: {folder}: {exc}", fg="red", err=True)
            failures.append((folder, exc))
            failed.append({"path": str(folder), "error": str(exc)})
            continue
        pages.append(str(page))
        if not as_json:
            click.echo(str(page))
    if as_json:
        click.echo(json.dumps({"pages": pages, "failed": failed,
                               "skipped": [str(p) for p in paths if not p.is_dir()]}, indent=2))
    if failures:
        raise runs_failed(len(failures), len(folders), "reports", [str(f) for f, _ in failures],
                          "the others were written.", [e.exit_code for _, e in failures])
