"""`fusionctl views RUN_DIR... --rate HZ`: write resampled views of ingested runs' aligned streams."""

from __future__ import annotations

import functools
import json
from pathlib import Path

import click

from fusionctl.cli._common import jobs_option, json_option, map_runs, run_dirs_argument, runs_failed, successes
from fusionctl.cli.ingest import checked_rates
from fusionctl.errors import FusionError, storage_error
from fusionctl.rundir import RunDir
from fusionctl.stages.views import cached_view, view_name


def write_views(run: str, *, rates: tuple[float, ...]) -> list[str]:
    """Make (or find up to date) the views of ``rates`` Hz in the run's aligned/; their paths.
    A folder that cannot be written is an error here (StorageError naming it)."""
    folder = RunDir(run).aligned
    try:
        for rate in rates:
            cached_view(folder, rate, warn=None)
    except OSError as exc:
        if exc.errno is None:
            raise
        raise storage_error(exc) from None
    return [str(folder / f"{view_name(r)}.parquet") for r in rates]


@click.command("views")
@run_dirs_argument
@click.option("--rate", "rate", multiple=True, type=float, metavar="HZ", required=True, callback=checked_rates,
              help="Write aligned/resampled_<HZ>hz.parquet (repeatable; any positive rate up to 10 kHz).")
@jobs_option
@json_option('{"<run>": ["<view path>", ...]} for the runs done.')
def command(run_dirs, rate, jobs, as_json) -> None:
    """Resample ingested runs' aligned streams on uniform grids (aligned/resampled_<HZ>hz.parquet).

    Estimators and scripts get views on request (AlignedRun.view, which caches them the same
    way); this command writes them ahead, e.g. for a reader outside fusionctl. A view already
    made from the aligned tables now in aligned/ is kept; a stale one (the run aligned again
    since) is made again.

    \b
    Example:
      fusionctl views runs/triangle_f150_r01 --rate 100 --rate 62.5
    """
    done: dict[str, list[str]] = {}
    failures: list[tuple[str, FusionError]] = []
    for run, value in successes(map_runs(functools.partial(write_views, rates=rate), run_dirs, jobs),
                                len(run_dirs), failures):
        done[str(run)] = value
        if not as_json:
            click.echo(f"{run}: " + ", ".join(Path(p).name for p in value))
    if as_json:
        click.echo(json.dumps(done, indent=2, sort_keys=True))
    if failures:
        raise runs_failed(len(failures), len(run_dirs), "runs", [r for r, _ in failures],
                          "the others' views were written.", [e.exit_code for _, e in failures])
