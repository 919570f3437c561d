"""The unit of work an executor runs: one stage of one run (or of the campaign).

``execute(task)`` is a top-level function so that both a local process pool and a
Dask worker can run it: it calls the stage function, writes the stage manifest after
the outputs are in place, and returns a ``TaskResult`` instead of raising, so that one
failing stage never stops the others. ``StageFunctions`` is the task registry: the
real stages by default, fakes in the tests (each a picklable top-level function).
"""

from __future__ import annotations

import os
import shutil
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import fusionctl.campaign.cache as cache
import fusionctl.campaign.stages as stage_functions
from fusionctl.errors import FusionError, storage_error


@dataclass(frozen=True)
class StageFunctions:
    """The stage implementations a campaign calls (keyword arguments as in fusionctl/campaign/stages.py)."""

    simulate: Callable[..., Any]
    ingest: Callable[..., Any]
    calibrate: Callable[..., Any]
    estimate: Callable[..., Any]
    registration: Callable[..., Any]
    evaluate: Callable[..., Any]
    report_run: Callable[..., Any]
    report_campaign: Callable[..., Any]


def default_stages() -> StageFunctions:
    """The real stages (fusionctl.stages.*, each imported inside its call: fusionctl.campaign.stages)."""
    s = stage_functions
    return StageFunctions(simulate=s.simulate, ingest=s.ingest, calibrate=s.calibrate, estimate=s.estimate,
                          registration=s.registration, evaluate=s.evaluate, report_run=s.report_run,
                          report_campaign=s.report_campaign)


@dataclass(frozen=True)
class Task:
    """A stage ready to run: its function, keyword arguments, manifest and declared outputs."""

    id: str                      # e.g. "triangle_f150_r01/estimate-ekf" or "campaign/calibrate"
    stage: str                   # file-safe stage id, the manifest's name
    base: str                    # folder the manifest and relative outputs belong to
    func: Callable[..., Any]
    kwargs: dict[str, Any]
    key: str
    version: str
    config_hash: str
    inputs: dict[str, str]
    outputs: tuple[str, ...]     # relative to base (files or folders)
    remove_on_failure: tuple[str, ...] = ()   # stale outputs nobody may read after a failure


@dataclass
class TaskResult:
    id: str
    status: str                  # "computed" | "failed"
    elapsed_s: float
    result: Any = None
    error: str | None = None
    error_type: str | None = None
    traceback: str | None = None
    outputs: dict[str, list[int]] = field(default_factory=dict)
    started_at: float = 0.0      # wall clock (time.time, s since the epoch) in the worker
    ended_at: float = 0.0
    cpu_s: float = 0.0           # CPU seconds of the worker process (time.process_time) in the stage
    bookkeeping_s: float = 0.0   # of elapsed_s, what is not the stage function (manifests, output checks)
    worker: int = 0              # the worker's process id (its host's, on Dask)


def execute(task: Task) -> TaskResult:
    """Run one stage and record it; never raises for a failure of the stage itself."""
    res = _execute(task)
    res.ended_at = time.time()
    res.started_at = res.ended_at - res.elapsed_s
    res.worker = os.getpid()
    return res


def _execute(task: Task) -> TaskResult:
    t0, cpu0 = time.perf_counter(), time.process_time()
    base = Path(task.base)
    mpath = cache.manifest_path(base, task.stage)
    # An older manifest must not outlive outputs this run is about to replace.
    cache.remove_manifest(mpath)
    try:
        t_func = time.perf_counter()
        result = task.func(**task.kwargs)
        func_s = time.perf_counter() - t_func
        extra = ()
        if isinstance(result, dict) and isinstance(result.get("outputs"), list):
            extra = tuple(result["outputs"])
        outputs = task.outputs + tuple(str(x) for x in extra)
        missing = [o for o in task.outputs if not (base / o).exists()]
        if missing:
            raise FusionError(f"stage '{task.stage}' finished but did not write {', '.join(missing)}",
                              file=base)
        doc = cache.write_manifest(mpath, stage=task.stage, key=task.key, version=task.version,
                                   config_hash=task.config_hash, inputs=task.inputs, base=base,
                                   outputs=outputs, result=_jsonable(result))
        elapsed = time.perf_counter() - t0
        return TaskResult(task.id, "computed", elapsed, result=doc["result"], outputs=doc["outputs"],
                          cpu_s=time.process_time() - cpu0, bookkeeping_s=elapsed - func_s)
    except Exception as exc:  # noqa: BLE001 - contained: reported in the summary, others go on
        for rel in task.remove_on_failure:
            p = base / rel
            if p.is_dir():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
        if isinstance(exc, OSError) and exc.errno is not None:
            message = str(storage_error(exc))      # disk full, read-only: the path, in one line
        elif isinstance(exc, FusionError):
            message = str(exc)
        else:  # a bug or an unexpected library error: say what it was
            message = f"{type(exc).__name__}: {exc}"
        return TaskResult(task.id, "failed", time.perf_counter() - t0, error=message,
                          error_type=type(exc).__name__, traceback=traceback.format_exc(),
                          cpu_s=time.process_time() - cpu0)


def _jsonable(obj: Any) -> Any:
    """A JSON-able rendering of a stage's return value (paths as strings, objects by repr)."""
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    return repr(obj)
