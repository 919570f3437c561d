"""`fusionctl align RUN_DIR...`: redo the clock alignment (and the views asked for) from an ingested run's streams/."""

from __future__ import annotations

import functools

import click

from fusionctl.cli._common import jobs_option, run_dirs_argument
from fusionctl.cli.ingest import accept_option, json_option, run_many, view_option
from fusionctl.stages.ingest import align_run


@click.command("align")
@run_dirs_argument
@view_option
@accept_option
@jobs_option
@json_option
def command(run_dirs, view, accept, jobs, as_json_out) -> None:
    """Map an ingested run's streams/ onto the robot clock again (aligned/, timing.json),
    e.g. after setting a manual offset in run.toml [timing]; raw/ is not read again. The
    views made before go with the old aligned/; --view writes new ones.

    \b
    Example:
      fusionctl align runs/triangle_f150_r01
    """
    run_many(run_dirs, functools.partial(_align, rates=view, accept=tuple(accept)), as_json_out, jobs,
             stage="align")


def _align(run, progress, *, rates, accept):
    return align_run(run, rates=rates, progress=progress, accept_low_confidence=accept)
