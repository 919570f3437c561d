"""`fusionctl plugins [--formats] [--json]`: the registered estimator plugins and their config
fields, or the registered raw-format plugins."""

from __future__ import annotations

import json

import click

from fusionctl.estimators import registry
from fusionctl.io import formats


def _fmt_default(value) -> str:
    if value is None:
        return "unset"
    if isinstance(value, bool):
        return "true" if value else "false"
    return json.dumps(value) if isinstance(value, (str, list, tuple)) else repr(value)


@click.command("plugins")
@click.option("--formats", "list_formats", is_flag=True,
              help="List the raw-format plugins (entry-point group fusionctl.formats) instead: name, stream "
                   "kinds, detection priority, description; broken ones with the reason.")
@click.option("--json", "as_json", is_flag=True,
              help="Print a JSON list, one object per estimator: {name, status, package, package_version, "
                   "version, entry_point, requires, summary, config: [{name, type, default, unit, doc}], error}.")
def command(list_formats: bool, as_json: bool) -> None:
    """List the registered estimators (entry-point group fusionctl.estimators).

    Broken ones (import errors, API mismatches) are listed with the reason. `fusionctl plugin new`
    writes a new one. With --formats, the raw-file readers (entry-point group fusionctl.formats).

    \b
    Example:
      fusionctl plugins
      fusionctl plugins --json
      fusionctl plugins --formats
    """
    if list_formats:
        _formats(as_json)
        return
    entries = registry().describe()
    if as_json:
        click.echo(json.dumps(entries, indent=2, sort_keys=True))
        return
    if not entries:
        click.echo("no estimators registered (entry-point group fusionctl.estimators)")
        return
    for e in entries:
        where = e["package"] or e["entry_point"]
        if e["status"] != "ok":
            click.secho(f"{e['name']}  BROKEN  ({where})", fg="red")
            click.echo(f"    {e['error']}")
            continue
        click.echo(f"{e['name']} {e['version']}  ({where})  requires: {', '.join(e['requires']) or '-'}")
        if e["summary"]:
            click.echo(f"    {e['summary']}")
        for f in e["config"]:
            unit = f" [{f['unit']}]" if f["unit"] else ""
            click.echo(f"    {f['name']}: {f['type']} = {_fmt_default(f['default'])}{unit}  {f['doc']}".rstrip())


def _formats(as_json: bool) -> None:
    entries = formats.installed().describe()
    if as_json:
        click.echo(json.dumps(entries, indent=2, sort_keys=True))
        return
    if not entries:
        click.echo("no raw formats registered (entry-point group fusionctl.formats)")
    for e in entries:
        if e["status"] != "ok":
            click.secho(f"{e['name']}  BROKEN", fg="red")
            click.echo(f"    {e['error']}")
            continue
        click.echo(f"{e['name']}  kinds: {', '.join(e['kinds'])}  priority {e['priority']}")
        click.echo(f"    {e['description']}")
