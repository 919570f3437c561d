"""How the benchmarks measure: the best of repeated calls, a fresh interpreter's usage, and
how a goal's verdict is printed."""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time


def best_of(fn, repeats: int) -> tuple[float, float, object]:
    """Least wall-clock and least process CPU seconds of ``repeats`` calls of ``fn`` (each
    minimum taken on its own), and the last call's result.

    CPU time (the whole process's: BLAS and polars threads count) is what a busy shared
    machine inflates least: a run longer than the scheduler's slice is preempted, and its
    wall time grows with the load, the longer run the more.
    """
    wall = cpu = float("inf")
    out = None
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        cpu = min(cpu, time.process_time() - c0)
        wall = min(wall, time.perf_counter() - w0)
    return wall, cpu, out


def child_usage(code: str, args: tuple[str, ...] = ()) -> tuple[float, float, float, str]:
    """Run ``python -c code ARGS`` in a fresh interpreter: (wall s, its peak RSS MB, its CPU s
    (user + system), stdout). RuntimeError with the end of its stderr when it fails: a
    benchmark never prints the figures of a child that did not do its work."""
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        t0 = time.perf_counter()
        proc = subprocess.Popen([sys.executable, "-c", code, *args], stdout=out, stderr=err)
        _, status, usage = os.wait4(proc.pid, 0)      # this child's own usage, not all children's
        wall = time.perf_counter() - t0
        proc.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0)
        err.seek(0)
        stdout, stderr = out.read().decode(), err.read().decode()
    if proc.returncode:
        raise RuntimeError(f"benchmark child failed (exit {proc.returncode}): {stderr[-2000:]}")
    return wall, usage.ru_maxrss / 1024.0, usage.ru_utime + usage.ru_stime, stdout


def verdict(ok: bool) -> str:
    """How a benchmark prints whether a goal is met."""
    return "met" if ok else "NOT met"
