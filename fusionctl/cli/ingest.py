"""`fusionctl ingest RUN_DIR...`: raw vendor files -> streams/, aligned/, timing.json."""

from __future__ import annotations

import functools
import json
import sys
import time
from pathlib import Path

import click

from fusionctl.cli._common import jobs_option, map_runs, resolve_jobs, run_dirs_argument, runs_failed
from fusionctl.cli._progress import run_notes, stage_line
from fusionctl.errors import ConfigError, FusionError
from fusionctl.stages.ingest import IngestResult, ingest_run
from fusionctl.stages.views import check_rates

# counts a reader reports that mean it changed or could not use something (never hidden)
ODDITIES = {
    "duplicates_dropped": "duplicate rows dropped", "packets_missing": "packets missing",
    "packet_counter_wraps": "PacketCounter wraps", "sample_time_fine_wraps": "SampleTimeFine wraps",
    "gaps": "gaps", "samples_missing": "samples missing", "dropouts": "beam dropouts",
    "velocity_null": "velocities null (no neighbour)",
}


def parse_formats(pairs: tuple[str, ...]) -> dict[str, str]:
    """``DEVICE=FORMAT`` pairs of ``--format``."""
    out = {}
    for pair in pairs:
        device, sep, fmt = pair.partition("=")
        if not sep or not device.strip() or not fmt.strip():
            raise ConfigError(f"--format expects DEVICE=FORMAT (e.g. imu=xsens), got '{pair}'")
        out[device.strip()] = fmt.strip()
    return out


def summary(result: IngestResult) -> list[str]:
    """Lines describing what one run's ingest found and wrote."""
    lines = [str(result.run_dir)]
    for name, rep in result.reports.items():
        rate = rep.get("rate_hz")
        fmt = rep.get("format", "?") + (f" ({rep['dialect']})" if rep.get("dialect") else "")
        if rep.get("rate_source"):
            fmt += ", rate assumed" if rep["rate_source"] == "assumed" else f", rate from {rep['rate_source']}"
        odd = [f"{rep[k]} {label}" for k, label in ODDITIES.items() if rep.get(k)]
        lines.append(f"  {name:<8} {rep.get('rows', '?'):>8} rows  {f'{rate:.6g}' if rate else '?':>8} Hz  {fmt}"
                     + (f"; {', '.join(odd)}" if odd else ""))
    for name, entry in result.timing.get("streams", {}).items():
        if name == result.timing.get("reference"):
            continue
        if entry.get("refused"):
            lines.append(f"  timing   {name}: NOT APPLIED ({entry.get('reason', '')})")
        elif entry.get("offset_s") is None:
            lines.append(f"  timing   {name}: not estimated ({entry.get('reason', '')})")
        else:
            how = "manual" if entry.get("manual") else f"confidence {entry.get('confidence', 0):.2f}"
            drift = entry.get("drift_ppm") or 0.0
            if entry.get("latency_s") is not None:   # a ROS tracker: stamps on the robot's clock, late
                sigma = entry.get("latency_sigma_s")
                pm = f" +/- {1e6 * sigma:.0f} us" if sigma is not None else ""
                stale = f", {entry['stale_points']} stale points" if "stale_points" in entry else ""
                lines.append(f"  timing   {name}: latency {1e3 * entry['latency_s']:.3f} ms{pm}{stale} ({how})")
                continue
            lines.append(f"  timing   {name}: offset {entry['offset_s']:+.6f} s, drift {drift:+.2f} ppm ({how})")
    if result.aligned:
        views = f"views at {', '.join(f'{r:g}' for r in result.views)} Hz" if result.views else "no views written"
        lines.append(f"  aligned  {', '.join(result.aligned)}; {views}")
    elif "poses" not in result.streams:    # a pose table has nothing to align; otherwise --check
        lines.append("  checked: nothing written")
    return lines


def as_json(result: IngestResult) -> dict:
    return {"run": str(result.run_dir), "streams": {k: str(v) for k, v in result.streams.items()},
            "reports": result.reports, "aligned": {k: str(v) for k, v in result.aligned.items()},
            "views": {f"{k:g}": str(v) for k, v in result.views.items()}, "timing": result.timing,
            "warnings": result.warnings}


def _without_progress(fn, run):
    t0 = time.perf_counter()
    result = fn(run, None)
    return result, time.perf_counter() - t0


def _outcomes(run_dirs, fn, jobs: int | None):
    """(run, ok, result or error) per run: in this process with progress lines on a terminal,
    or in ``jobs`` worker processes (``fn`` must then be picklable)."""
    if resolve_jobs(jobs) <= 1 or len(run_dirs) <= 1:
        tty = sys.stderr.isatty()
        for run in run_dirs:
            progress = run_notes(run) if tty else None
            t0 = time.perf_counter()
            try:
                result = fn(run, progress)
                yield run, True, (result, time.perf_counter() - t0)
            except FusionError as exc:
                yield run, False, exc
        return
    yield from map_runs(functools.partial(_without_progress, fn), run_dirs, jobs)


def run_many(run_dirs, fn, as_json_out: bool, jobs: int | None = 1, stage: str = "ingest") -> None:
    """Call ``fn(run_dir, progress)`` on each run (``jobs`` in parallel); report each failure and go
    on; raise at the end. Progress lines go to stderr when it is a terminal (one job)."""
    failures: list[tuple[str, FusionError]] = []
    results = []
    tty = sys.stderr.isatty()
    for run, ok, result in _outcomes(list(run_dirs), fn, jobs):
        if not ok:
            exc = result
            if len(run_dirs) > 1:       # a single run's error is printed once, by the CLI
                click.secho(f"failed: {run}: {exc}", fg="red", err=True)
            failures.append((run, exc))
            continue
        result, seconds = result
        if not tty and not as_json_out:     # piped: one log line per finished stage
            click.echo(stage_line("computed", stage, Path(run).name, seconds), err=True)
        for w in result.warnings:
            click.secho(f"warning: {result.run_dir.resolve().name}: {w}", fg="yellow", err=True)
        if as_json_out:
            results.append(as_json(result))
        else:
            click.echo("\n".join(summary(result)))
    if as_json_out:
        click.echo(json.dumps(results, indent=2, sort_keys=True))
    if not failures:
        return
    if len(run_dirs) == 1:
        raise failures[0][1]
    raise runs_failed(len(failures), len(run_dirs), "runs", [r for r, _ in failures], "the others were ingested.",
                      [e.exit_code for _, e in failures])


def checked_rates(ctx: click.Context, param: click.Parameter, rates: tuple[float, ...]) -> tuple[float, ...]:
    """A click callback: ``rates`` as ``check_rates`` accepts them; ConfigError (exit 2) naming the option."""
    return check_rates(rates, key=param.opts[0])


view_option = click.option("--view", "--rate", "view", multiple=True, type=float, metavar="HZ",
                           help="Also write the view aligned/resampled_<HZ>hz.parquet (repeatable). By default no "
                                "view is written: readers make one on request (AlignedRun.view, `fusionctl views`).")
json_option = click.option("--json", "as_json_out", is_flag=True,
                           help="Print a JSON list, one object per run: {run, streams, reports, aligned, views, "
                                "timing, warnings}.")

accept_option = click.option("--accept-low-confidence", "accept", multiple=True, metavar="STREAM",
                             help="Apply STREAM's estimated clock offset even when it is below [timing] "
                                  "min_match or min_confidence (repeatable; default: refused, the stream left out).")


def _ingest(run, progress, *, formats, rates, check_only, accept):
    return ingest_run(run, formats=formats, rates=rates, progress=progress, check_only=check_only,
                      accept_low_confidence=accept)


@click.command("ingest")
@run_dirs_argument
@click.option("--format", "format_pairs", multiple=True, metavar="DEVICE=FORMAT",
              help="Read DEVICE's file as FORMAT instead of run.toml's or the detected one (repeatable).")
@view_option
@accept_option
@click.option("--check", "check_only", is_flag=True,
              help="Only read and check every raw file (no robot log needed) and print what was found; "
                   "write nothing.")
@jobs_option
@json_option
def command(run_dirs, format_pairs, view, accept, check_only, jobs, as_json_out) -> None:
    """Read raw vendor logs into schema-checked Parquet (streams/) and map them onto the robot
    clock (aligned/, timing.json); with --view, also resample them (aligned/resampled_<HZ>hz.parquet).

    Several runs: a failing run is reported and the others still complete (exit 1 if any failed).

    \b
    Example:
      fusionctl ingest runs/triangle_f150_r01
      fusionctl ingest runs/* -j 2 --format imu=xsens
      fusionctl ingest runs/triangle_f150_r01 --view 100 --view 500
    """
    formats = parse_formats(format_pairs)
    run_many(run_dirs, functools.partial(_ingest, formats=formats, rates=view, check_only=check_only,
                                         accept=tuple(accept)), as_json_out, jobs)
