"""Shared pieces of the commands."""

from __future__ import annotations

import click

from fusionctl.errors import FusionError


class RunsFailed(FusionError):
    """Some items of a batch failed (each was reported as it failed)."""


def successes(outcomes, n_runs: int, failures: list):
    """The ``(run, result)`` of each successful outcome of :func:`map_runs`; a failure is raised
    when it is the only run, else printed on stderr and appended to ``failures`` as ``(run, error)``."""
    for run, ok, value in outcomes:
        if ok:
            yield run, value
        elif n_runs == 1:
            raise value
        else:
            click.secho(f"failed: {run}: {value}", fg="red", err=True)
            failures.append((run, value))


def runs_failed(failed: int, total: int, what: str, names: list[str], rest: str,
                exit_codes: list[int]) -> RunsFailed:
    """The error that ends a batch of ``total`` ``what`` of which ``failed`` failed (``names``
    listed, ``rest`` says what became of the others): exit 1 if any failure was exit 1, else 2
    (every failure a usage or config error)."""
    err = RunsFailed(f"{failed} of {total} {what} failed ({', '.join(names)}); {rest}")
    err.exit_code = 1 if 1 in exit_codes else 2
    return err


run_dirs_argument = click.argument("run_dirs", nargs=-1, required=True,
                                   type=click.Path(exists=True, file_okay=False))


# --- options every command shares ---------------------------------------------------------------

def default_jobs() -> int:
    """The one default of --jobs everywhere: the machine's cores (os.cpu_count)."""
    import os

    return os.cpu_count() or 1


jobs_option = click.option(
    "--jobs", "-j", type=click.IntRange(min=1), default=None, metavar="N",
    help="Worker processes (default: the machine's cores). Several runs are processed in parallel; "
         "the output is the same for any N.")


def resolve_jobs(jobs: int | None) -> int:
    return default_jobs() if jobs is None else jobs


def json_option(shape: str):
    """``--json`` with its documented shape (the help text names what is printed)."""
    return click.option("--json", "as_json", is_flag=True, help=f"Print the result as JSON on stdout: {shape}")


def _call(fn, item):
    try:
        return True, fn(item)
    except FusionError as exc:
        return False, exc


def map_runs(fn, items, jobs: int | None):
    """Yield ``(item, ok, result_or_FusionError)`` for ``fn(item)`` over ``items``, in order.

    With more than one job and item, ``fn`` (picklable: a module-level function or a
    functools.partial of one) runs in spawned worker processes (spawn, not fork: rerun's
    and numba's threads must not be inherited); a FusionError is returned, not raised,
    so one failing run never stops the others.
    """
    items = list(items)
    n = min(resolve_jobs(jobs), len(items))
    if n <= 1:
        for item in items:
            yield (item, *_call(fn, item))
        return
    import functools
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(max_workers=n, mp_context=mp.get_context("spawn")) as pool:
        for item, (ok, value) in zip(items, pool.map(functools.partial(_call, fn), items)):
            yield item, ok, value
