"""`fusionctl cli-docs [--check]` (hidden): docs/cli.md, generated from the click command tree."""

from __future__ import annotations

from pathlib import Path

import click

WIDTH = 100
HEADER = """# Command-line reference

Generated from the click command tree by `fusionctl cli-docs --out docs/cli.md`; do not edit
by hand (`tests/cli/test_cli_docs.py` fails when this file is out of date). Commands in
pipeline order; every page ends with examples.
"""


def _pages(cmd: click.Command, ctx: click.Context, path: list[str]):
    yield " ".join(path), cmd.get_help(ctx)
    if isinstance(cmd, click.Group):
        for name in cmd.list_commands(ctx):
            sub = cmd.get_command(ctx, name)
            if sub is None or sub.hidden:
                continue
            sub_ctx = sub.make_context(name, [], parent=ctx, resilient_parsing=True, terminal_width=WIDTH,
                                       max_content_width=WIDTH)
            yield from _pages(sub, sub_ctx, path + [name])


def render_markdown() -> str:
    """The whole reference: every command's --help, in pipeline order."""
    from fusionctl.cli import cli

    # make_context applies the group's context_settings (-h/--help), as a real invocation does
    root = cli.make_context("fusionctl", [], resilient_parsing=True, terminal_width=WIDTH, max_content_width=WIDTH)
    parts = [HEADER]
    for title, text in _pages(cli, root, ["fusionctl"]):
        parts.append(f"## `{title}`\n\n```text\n{text.rstrip()}\n```\n")
    return "\n".join(parts)


@click.command("cli-docs", hidden=True)
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), default=Path("docs/cli.md"),
              show_default=True, help="The file to write (or, with --check, to compare).")
@click.option("--check", is_flag=True, help="Exit 1 when --out differs from the generated text.")
def command(out: Path, check: bool) -> None:
    """Write the command-line reference (docs/cli.md) from the click tree, or check it is current.

    \b
    Example:
      fusionctl cli-docs --out docs/cli.md
      fusionctl cli-docs --check
    """
    from fusionctl.errors import DataError
    from fusionctl.io.atomic import write_text

    text = render_markdown()
    if check:
        if not out.is_file() or out.read_text(encoding="utf-8") != text:
            raise DataError("out of date; regenerate it with `fusionctl cli-docs --out docs/cli.md`", file=out)
        click.echo(f"{out} is current")
        return
    write_text(out, text)
    click.echo(str(out))
