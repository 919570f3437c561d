"""`fusionctl view RUN_DIR [--web]`: open the run's recording.rrd in the rerun viewer, or serve its web viewer."""

from __future__ import annotations

import json
import time
from pathlib import Path

import click

from fusionctl.cli._common import json_option


@click.command("view")
@click.argument("target", type=click.Path(exists=True, path_type=Path))
@click.option("--print-command", is_flag=True,
              help="Print the viewer command instead of running it (for scripts, or to run it elsewhere).")
@click.option("--web", is_flag=True,
              help="Serve rerun's web viewer with the recording on this machine (no display needed) and "
                   "print its URL; runs until interrupted (Ctrl-C).")
@click.option("--port", type=click.IntRange(1, 65535), default=None, metavar="PORT",
              help="With --web: the web viewer's HTTP port (default: a free one).")
@click.option("--open-browser", is_flag=True, help="With --web: also open the URL in the default browser.")
@json_option('{"recording": .rrd path, "command": [viewer command] or null, "url": web viewer URL or null, '
             '"grpc": gRPC URI or null} (printed before the viewer starts).')
def command(target: Path, print_command: bool, web: bool, port: int | None, open_browser: bool,
            as_json: bool) -> None:
    """Open TARGET's report/recording.rrd (a run folder, or an .rrd file) in the rerun viewer.

    For a run folder, the recording is made from the run's data first when it is missing or
    older than the run's inputs (the run must be evaluated). The desktop viewer needs a
    display; without one, --web serves rerun's web viewer locally (open the printed URL in
    a browser).

    \b
    Example:
      fusionctl view runs/triangle_f150_r01
      fusionctl view runs/triangle_f150_r01 --web --port 9090
    """
    import shlex

    from fusionctl.report.viewer import find_recording, open_viewer, serve_web, viewer_command

    if (target / "run.toml").is_file():
        from fusionctl.stages.report import run_recording_file

        rrd, made = run_recording_file(target)
        if made:
            click.echo(f"made {rrd}", err=True)
    if web:
        url, uri = serve_web(target, port=port, open_browser=open_browser)
        if as_json:
            click.echo(json.dumps({"recording": str(find_recording(target)), "command": None, "url": url,
                                   "grpc": uri}))
        else:
            click.echo(url)
        click.echo("serving rerun's web viewer; Ctrl-C stops it", err=True)
        try:
            while True:
                time.sleep(3600)
        except KeyboardInterrupt:
            return
    cmd = viewer_command(target)
    if print_command or as_json:
        click.echo(json.dumps({"recording": cmd[-1], "command": cmd, "url": None, "grpc": None})
                   if as_json else shlex.join(cmd))
        if print_command:
            return
    open_viewer(target)
