"""The ``fusionctl`` command line: a thin layer over the library.

Each command lives in its own module and calls one typed library function. Errors
derived from ``FusionError`` become one or two plain sentences on stderr and the exit
status of the README (1 data/stage failure, 2 command line or config); ``--debug``
shows the traceback.
"""

from __future__ import annotations

import sys
import traceback

import click

from fusionctl import __version__
from fusionctl.errors import FusionError, storage_error

_COMMAND_MODULES = (   # pipeline order: `fusionctl --help` lists them so
    "demo", "simulate", "ingest", "align", "views", "run", "evaluate", "report", "view", "export", "compare",
    "campaign", "calibrate", "noise", "plugins", "plugin", "schema", "bench", "cli_docs",
)


class FullHelpGroup(click.Group):
    """A click group whose command list shows each command's whole first sentence (never cut with "...")."""

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        rows = []
        for name in self.list_commands(ctx):
            cmd = self.get_command(ctx, name)
            if cmd is None or cmd.hidden:
                continue
            rows.append((name, cmd.get_short_help_str(limit=1000)))
        if rows:
            with formatter.section("Commands"):
                formatter.write_dl(rows)


class FusionGroup(FullHelpGroup):
    """A click group that turns FusionError into a clean exit.

    Command modules are imported when their command is looked up (or listed), so
    ``fusionctl campaign`` does not pay for importing every other command's libraries.
    """

    def get_command(self, ctx: click.Context, name: str):
        cmd = super().get_command(ctx, name)
        if cmd is None:
            module = name.replace("-", "_")
            _register(module if module in _COMMAND_MODULES else None)
            cmd = super().get_command(ctx, name)
        return cmd

    def list_commands(self, ctx: click.Context):
        """The commands in pipeline order (the order of _COMMAND_MODULES), not alphabetically."""
        _register()
        order = {name: k for k, name in enumerate(_COMMAND_MODULES)}
        return sorted(super().list_commands(ctx), key=lambda n: (order.get(n, len(order)), n))

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except FusionError as exc:
            if ctx.obj and ctx.obj.get("debug"):
                traceback.print_exc()
            click.secho(f"error: {exc}", fg="red", err=True)
            ctx.exit(exc.exit_code)
        except OSError as exc:      # disk full, read-only, no permission: one line naming the path
            if exc.errno is None:
                raise
            if ctx.obj and ctx.obj.get("debug"):
                traceback.print_exc()
            err = storage_error(exc)
            click.secho(f"error: {err}", fg="red", err=True)
            ctx.exit(err.exit_code)


@click.group(cls=FusionGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="fusionctl")
@click.option("--debug", is_flag=True, help="Show tracebacks of errors.")
@click.pass_context
def cli(ctx: click.Context, debug: bool) -> None:
    """Sensor-fusion TCP position estimation: simulate, ingest, run, evaluate, report.

    The commands are listed in pipeline order: `demo` runs everything on a simulated
    campaign; a lab campaign goes ingest -> run -> evaluate -> report (or `campaign` for
    all of them), then view, export and compare the results.

    \b
    Exit status:
      0  done
      1  the data or a stage failed (the message names the file and line, time or key)
      2  the command line or a config file is wrong
      130 interrupted (Ctrl-C)
    Errors are one or two sentences on stderr; --debug adds the traceback.

    \b
    Example:
      fusionctl demo
      fusionctl ingest runs/* && fusionctl run runs/* -e rpd -e ekf && fusionctl evaluate runs/*
    """
    ctx.ensure_object(dict)
    ctx.obj["debug"] = debug


_loaded: set[str] = set()


def _register(only: str | None = None) -> None:
    """Import the command module ``only`` (a command's module is named like it), or all of them."""
    import importlib

    for name in (only,) if only is not None else _COMMAND_MODULES:
        if name not in _loaded:
            module = importlib.import_module(f"fusionctl.cli.{name}")
            cli.add_command(module.command)
            _loaded.add(name)


def main() -> None:  # console-script entry point
    try:
        cli(obj={})
    except KeyboardInterrupt:
        click.echo("interrupted", err=True)
        sys.exit(130)
