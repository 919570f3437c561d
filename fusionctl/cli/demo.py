"""`fusionctl demo [--out DIR]`: simulate the embedded demo campaign, run it all, print the report path."""

from __future__ import annotations

import click

from fusionctl.cli._common import jobs_option
from fusionctl.cli._progress import campaign_progress
from fusionctl.cli.campaign import CampaignFailed, print_summary


@click.command("demo")
@click.option("--out", default="fusionctl-demo", show_default=True, type=click.Path(file_okay=False),
              metavar="DIR", help="Folder of the demo campaign (a folder of anything else is refused).")
@jobs_option
@click.option("--json", "as_json", is_flag=True,
              help="Print the campaign summary (campaign-summary.json, `fusionctl schema campaign-summary`).")
def command(out: str, jobs: int | None, as_json: bool) -> None:
    """Simulate a small campaign (pipelines/demo.toml, no input files needed), process it with
    every built-in estimator, evaluate and report; print per path each estimator's 3-D RMSE
    against the tracker and the truth, and the path of the campaign report.

    Running it again on the same folder only redoes what changed.

    \b
    Example:
      fusionctl demo
      fusionctl demo --out /tmp/demo -j 2 2> progress.log
    """
    from fusionctl.campaign.demo import run_demo
    from fusionctl.errors import FusionError
    from fusionctl.report.compare import headline_lines

    progress = campaign_progress()
    try:
        summary = run_demo(out, jobs=jobs, progress=progress)
    finally:
        progress.close()
    if as_json:
        print_summary(summary, as_json=True)
    else:
        for f in summary.failed:
            click.secho(f"failed: {f['run'] or 'campaign'}, {f['stage']}: {f['error']}", fg="red", err=True)
        try:
            click.echo("\n".join(headline_lines(summary.root)))
        except FusionError as exc:          # nothing evaluated: the failures above say why
            click.secho(f"no scores: {exc}", fg="yellow", err=True)
        if summary.report:
            click.echo(f"report: {summary.report}")
    if not summary.ok:
        raise CampaignFailed(f"{len(summary.failed)} stage(s) of the demo failed; see "
                             f"{summary.root / 'campaign-summary.json'}")
