"""The command line as a whole: docs/cli.md is current, every page has an example, one --jobs, --json."""

from __future__ import annotations

from pathlib import Path

import click
from click.testing import CliRunner

from fusionctl.cli import cli
from fusionctl.cli._common import jobs_option

DOCS = Path(__file__).parents[2] / "docs" / "cli.md"
PIPELINE_ORDER = ["demo", "simulate", "ingest", "align", "views", "run", "evaluate", "report", "view", "export", "compare",
                  "campaign", "calibrate", "noise", "plugins", "plugin", "schema", "bench"]
TAKE_SEVERAL_RUNS = ("ingest", "align", "views", "run", "evaluate", "report", "simulate", "campaign", "demo")
COMPUTE = ("demo", "simulate", "ingest", "align", "views", "run", "evaluate", "report", "view", "export", "compare",
           "campaign", "calibrate", "noise", "plugins", "schema", "bench")


def _commands():
    ctx = click.Context(cli, info_name="fusionctl")
    out = {}
    for name in cli.list_commands(ctx):
        cmd = cli.get_command(ctx, name)
        out[name] = cmd
        if isinstance(cmd, click.Group):
            sub_ctx = click.Context(cmd, info_name=name, parent=ctx)
            for sub in cmd.list_commands(sub_ctx):
                out[f"{name} {sub}"] = cmd.get_command(sub_ctx, sub)
    return ctx, out


def test_docs_cli_md_is_generated_from_the_click_tree_and_current():
    from fusionctl.cli.cli_docs import render_markdown

    assert DOCS.read_text(encoding="utf-8") == render_markdown(), \
        "docs/cli.md is out of date: run `fusionctl cli-docs --out docs/cli.md`"
    res = CliRunner().invoke(cli, ["cli-docs", "--check", "--out", str(DOCS)])
    assert res.exit_code == 0, res.output


def test_cli_docs_check_fails_on_a_stale_file(tmp_path):
    stale = tmp_path / "cli.md"
    stale.write_text("# old\n")
    res = CliRunner().invoke(cli, ["cli-docs", "--check", "--out", str(stale)])
    assert res.exit_code == 1 and "out of date" in res.stderr


def test_group_help_lists_commands_in_pipeline_order_whole_with_exit_codes():
    res = CliRunner().invoke(cli, ["--help"], terminal_width=100)
    assert res.exit_code == 0
    listed = [ln.split()[0] for ln in res.output.split("Commands:")[1].splitlines()
              if ln.startswith("  ") and not ln.startswith("    ")]
    assert listed == PIPELINE_ORDER
    assert "..." not in res.output.split("Commands:")[1]
    for code, meaning in (("0", "done"), ("1", "the data or a stage failed"), ("2", "the command line")):
        assert any(ln.split()[:1] == [code] and meaning in ln for ln in res.output.splitlines())


def test_every_command_has_an_example():
    ctx, commands = _commands()
    for name, cmd in commands.items():
        text = cmd.help or ""
        assert "Example:" in text and f"fusionctl {name}" in text.split("Example:")[1], name


def test_one_jobs_option_with_one_default_everywhere():
    _, commands = _commands()
    reference = jobs_option(lambda: None).__click_params__[0]
    for name, cmd in commands.items():
        jobs = [p for p in cmd.params if p.name == "jobs"]
        if name in TAKE_SEVERAL_RUNS:
            assert jobs, f"{name} has no --jobs"
        for p in jobs:
            assert set(p.opts) == {"--jobs", "-j"}, name
            assert p.default is None and p.help == reference.help, name


def test_json_on_every_command_that_computes_with_a_documented_shape():
    _, commands = _commands()
    for name in COMPUTE + ("plugin new",):
        opts = [p for p in commands[name].params if "--json" in p.opts]
        assert opts, f"{name} has no --json"
        help_text = opts[0].help or ""
        assert len(help_text) > 25, f"{name}: --json help does not say what is printed: {help_text!r}"


def test_python_dash_m_fusionctl_is_the_same_command_line(tmp_path):
    # the console script may be missing (a venv without its bin/ on PATH): `python -m fusionctl`
    # runs the same group, with the same exit codes for bad usage
    import subprocess
    import sys

    from tests.support.processes import child_env

    ok = subprocess.run([sys.executable, "-m", "fusionctl", "--help"], capture_output=True, text=True,
                        env=child_env(), cwd=tmp_path)
    assert ok.returncode == 0
    assert "Usage: python -m fusionctl" in ok.stdout
    assert all(name in ok.stdout for name in ("ingest", "run", "evaluate", "report", "campaign"))
    bad = subprocess.run([sys.executable, "-m", "fusionctl", "no-such-command"], capture_output=True,
                         text=True, env=child_env(), cwd=tmp_path)
    assert bad.returncode == 2
    assert "No such command 'no-such-command'" in bad.stderr
