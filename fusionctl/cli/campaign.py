"""`fusionctl campaign PIPELINE --root DIR`: every stage of a campaign, incremental and parallel."""

from __future__ import annotations

import json

import click

from fusionctl.cli._common import jobs_option
from fusionctl.cli._progress import campaign_progress
from fusionctl.errors import FusionError


class CampaignFailed(FusionError):
    """Some stages of the campaign failed (each was listed above); exit status 1."""


def print_summary(summary, *, as_json: bool, copies_noted: bool = False) -> None:
    """The summary on stdout (text or JSON); each failure, and each run copied into the root
    (unless the progress display said so already), on stderr, one line each."""
    from fusionctl.campaign.copyin import copy_message

    for name, r in summary.runs.items():
        if not copies_noted and r.get("source") and r.get("copied_files"):
            click.echo(copy_message(name, r["source"], r["dir"], r["copied_files"]), err=True)
    for f in summary.failed:
        where = f["run"] or "campaign"
        click.secho(f"failed: {where}, {f['stage']}: {f['error']}", fg="red", err=True)
    if as_json:
        click.echo(json.dumps(summary.to_json(), indent=1, sort_keys=True))
        return
    n_runs = len(summary.runs)
    n_failed = sum(1 for r in summary.runs.values() if r["status"] != "ok")
    total = summary.computed_stages + summary.skipped_stages + summary.blocked_stages + len(summary.failed)
    click.echo(f"campaign {summary.pipeline}: {n_runs} runs ({n_failed} failed), {total} stages: "
               f"{summary.computed_stages} computed, {summary.skipped_stages} up to date, "
               f"{len(summary.failed)} failed, {summary.blocked_stages} not run; {summary.elapsed_s:.1f} s")
    if summary.report:
        click.echo(f"report: {summary.report}")


@click.command("campaign")
@click.argument("pipeline", metavar="PIPELINE.toml")
@click.option("--root", required=True, type=click.Path(file_okay=False), metavar="DIR",
              help="Campaign folder: simulated runs, the fitted calibration, summary and report.")
@jobs_option
@click.option("--executor", type=click.Choice(["local", "dask"]), default="local", show_default=True,
              help="Run stages in local processes or on a Dask distributed cluster.")
@click.option("--scheduler", metavar="ADDRESS", default=None,
              help="Address of the Dask scheduler (with --executor dask), e.g. tcp://10.0.0.5:8786.")
@click.option("--force", is_flag=True,
              help="Recompute every stage, even those up to date (simulated runs are remade only when "
                   "the [simulate] table changes).")
@click.option("--json", "as_json", is_flag=True,
              help="Print the campaign summary on stdout (campaign-summary.json, `fusionctl schema campaign-summary`).")
@click.pass_context
def command(ctx: click.Context, pipeline: str, root: str, jobs: int | None, executor: str,
            scheduler: str | None, force: bool, as_json: bool) -> None:
    """Run every stage of the campaign PIPELINE.toml (a file, or a shipped pipeline's name) under --root.

    A stage is skipped when its inputs, config and the fusionctl version match what
    produced its outputs; the campaign can be interrupted at any moment and resumed.
    One failing run or estimator never stops the others; exit status 1 if any failed.
    Progress: a bar naming the running stages on a terminal, one line per finished stage otherwise.

    \b
    Example:
      fusionctl campaign pipelines/demo.toml --root my-campaign
      fusionctl campaign lab.toml --root /data/c1 --executor dask --scheduler tcp://10.0.0.5:8786
    """
    from fusionctl.campaign.runner import run_campaign

    debug = bool(ctx.obj and ctx.obj.get("debug"))
    progress = campaign_progress()
    try:
        summary = run_campaign(pipeline, root, jobs=jobs, executor=executor, scheduler=scheduler,
                               force=force, progress=progress)
    finally:
        progress.close()
    if debug:
        for node_id, tb in summary.tracebacks.items():
            click.echo(f"--- {node_id}\n{tb}", err=True)
    print_summary(summary, as_json=as_json, copies_noted=True)
    if not summary.ok:
        raise CampaignFailed(f"{len(summary.failed)} stage(s) failed; see {summary.root / 'campaign-summary.json'}")

