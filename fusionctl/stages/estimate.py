"""The estimate stage (the ``fusionctl run`` command, the campaign's ``estimate`` node):
aligned/ -> estimator plugin -> estimates/<label>.parquet.

``run_estimator`` runs one estimator on one ingested run; ``run_batch`` runs several
estimators on several runs, containing failures so that the others still complete.
Config values are merged defaults < config file < ``--set`` (``merge_values``).
"""

from __future__ import annotations

import json
import os
import re
import sys
import time
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from fusionctl.config import config_hash, key_line
from fusionctl.errors import ConfigError, DataError, EstimatorError, FusionError, nearest
from fusionctl.estimators import (
    AlignedRun, Estimate, Registry, RobotContext, RunContext, call_estimator, config_to_dict, registry as _registry,
)
from fusionctl.io.digest import file_sha256
from fusionctl.io.outputs import check_output
from fusionctl.io.parquet import read_metadata, read_table, write_table
from fusionctl.rundir import RunDir, RunInfo, read_run_toml
from fusionctl.stages.ingest import robot_sample, tool_warnings
from fusionctl.stages.views import cached_view, view_rate_of
from fusionctl.runinputs import resolve_robot

# Per estimator run: generous (the filterpy reference EKF takes ~18 min for one hour at 500 Hz,
# docs/ekf.md); a plugin that hangs fails after it instead of blocking a campaign forever.
DEFAULT_TIMEOUT_S = 3600.0
HARD_LIMIT_GRACE_S = 30.0     # then the process is ended: a plugin stuck in native code holding the GIL
_LABEL = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


# --- inputs --------------------------------------------------------------------------------

class AlignedStreams(Mapping):
    """aligned/<name>.parquet tables, read on first access; remembers which this view read.

    A view ``resampled_<rate>hz`` of any rate a run can make (``stages.views.view_rate_of``)
    is in it whether or not its file exists: the first access makes it and caches it in
    aligned/ (``stages.views.cached_view``; stderr is told when the folder cannot be written).
    Iteration lists the files there. Views made with :meth:`view` share the cache (one read
    per run) but track their own reads.
    """

    def __init__(self, folder: Path, *, _shared: dict | None = None) -> None:
        self.folder = folder
        self._files = {p.stem: p for p in sorted(folder.glob("*.parquet")) if not p.name.startswith(".")}
        self._cache: dict[str, tuple[pl.DataFrame, dict[str, Any]]] = {} if _shared is None else _shared
        self._read: set[str] = set()

    def view(self) -> AlignedStreams:
        return AlignedStreams(self.folder, _shared=self._cache)

    def _view_rate(self, name: str) -> float | None:
        """The rate of ``name`` when it is a view this run can make (it has a robot table)."""
        return view_rate_of(name) if "robot" in self._files else None

    def __getitem__(self, name: str) -> pl.DataFrame:
        rate = self._view_rate(name)
        if name not in self._files and rate is None:
            raise KeyError(name)
        if name not in self._cache:
            if rate is not None:
                self._cache[name] = cached_view(self.folder, rate, warn=_warn_stderr)
                if self.path(name).is_file():
                    self._files[name] = self.path(name)
            else:
                self._cache[name] = read_table(self._files[name])
        self._read.add(name)
        return self._cache[name][0]

    def __iter__(self) -> Iterator[str]:
        return iter(self._files)

    def __len__(self) -> int:
        return len(self._files)

    def __contains__(self, name: object) -> bool:
        return name in self._files or (isinstance(name, str) and self._view_rate(name) is not None)

    def read(self) -> list[str]:
        """Names of the streams read through this view."""
        return sorted(self._read)

    def metadata(self, name: str) -> dict[str, Any]:
        self[name]
        return self._cache[name][1]

    def path(self, name: str) -> Path:
        return self._files[name] if name in self._files else self.folder / f"{name}.parquet"


def _warn_stderr(message: str) -> None:
    print(f"warning: {message}", file=sys.stderr, flush=True)


def load_aligned(run_dir: str | Path, info: RunInfo | None = None) -> AlignedRun:
    """The ingested run at ``run_dir`` (streams read lazily). DataError when not ingested."""
    rd = RunDir(run_dir)
    info = info or read_run_toml(rd.root)
    if not rd.aligned.is_dir() or not any(rd.aligned.glob("*.parquet")):
        raise DataError(f"run not ingested: run `fusionctl ingest {rd.root}` first", file=rd.aligned)
    timing: dict[str, Any] = {}
    if rd.timing.is_file():
        try:
            timing = json.loads(rd.timing.read_text())
        except json.JSONDecodeError as exc:
            raise DataError(f"invalid JSON: {exc.msg}", file=rd.timing, line=exc.lineno) from None
    return AlignedRun(name=info.name, root=rd.root, info=info, streams=AlignedStreams(rd.aligned),
                      timing=timing)


def robot_context(info: RunInfo, *, robot: str | Path | None = None,
                  calibration: str | Path | None = None) -> RobotContext:
    """The robot of a run (``stages.inputs.resolve_robot``): model from run.toml (or ``robot``),
    its tool, and calibration. ``calibration`` overrides run.toml's file; ``"none"`` forces the
    nominal model. ConfigError (exit 2) for any problem with them."""
    model = resolve_robot(info, robot=robot, calibration=calibration)
    return RobotContext.build(model.spec, model.tool, model.calibration, calibration_file=model.calibration_file)


def check_inputs(aligned: AlignedRun, name: str, requires: Sequence[str]) -> None:
    """The required streams exist and hold no NaN (DataError naming stream, column and time)."""
    missing = [s for s in requires if not aligned.has(s)]
    if missing:
        raise EstimatorError(f"needs aligned stream(s) {', '.join(missing)}, which run "
                             f"'{aligned.name}' does not have", plugin=name,
                             file=Path(aligned.root) / "aligned")
    for s in requires:
        df = aligned.stream(s)
        floats = [c for c, dt in df.schema.items() if dt in (pl.Float32, pl.Float64)]
        if not floats:
            continue
        nan = df.select(pl.any_horizontal(pl.col(c).is_nan() for c in floats).fill_null(False)).to_series()
        if nan.any():
            row = int(nan.arg_max())
            col = next(c for c in floats if df[c][row] is not None and np.isnan(df[c][row]))
            t = df["t_ns"][row] if "t_ns" in df.columns else None
            raise DataError(f"NaN in input stream '{s}' (row {row}; t = seconds since the run's start); "
                            f"estimator '{name}' cannot use it",
                            file=Path(aligned.root) / "aligned" / f"{s}.parquet", column=col,
                            time_s=aligned.seconds_since_start(t, s))


# --- one estimator on one run ----------------------------------------------------------------

def run_estimator(run_dir: str | Path, name: str, values: Mapping[str, Any] | None = None, *,
                  label: str | None = None, calibration: str | Path | None = None,
                  robot: str | Path | None = None, registry: Registry | None = None,
                  timeout_s: float | None = DEFAULT_TIMEOUT_S) -> Path:
    """Run estimator ``name`` on the ingested run ``run_dir``; returns estimates/<label>.parquet.

    ``values`` are config values over the estimator's defaults; ``calibration`` and ``robot``
    override run.toml (``calibration="none"``: nominal model). Raises ConfigError for a bad
    config, DataError for bad inputs, EstimatorError naming the plugin when it is broken,
    raises, returns a malformed estimate or runs longer than ``timeout_s`` seconds
    (EstimatorTimeout; None: no limit); nothing is written then.
    """
    reg = registry if registry is not None else _registry()
    label = check_label(label or name)
    timeout_s = check_timeout(timeout_s)
    reg.config(name, values)  # a broken plugin or a bad key fails before any file is read
    info = read_run_toml(run_dir)
    ctx = robot_context(info, robot=robot, calibration=calibration)
    aligned = load_aligned(run_dir, info)
    return _run_loaded(aligned, ctx, name, label, values, reg, timeout_s)


def check_timeout(timeout_s: float | None, *, key: str = "timeout") -> float | None:
    """A timeout in seconds: a positive finite number, or None for none."""
    if timeout_s is None:
        return None
    if isinstance(timeout_s, bool) or not isinstance(timeout_s, (int, float)) or not 0 < timeout_s < float("inf"):
        raise ConfigError(f"a timeout is a positive number of seconds, got {timeout_s!r}", key=key)
    return float(timeout_s)


def _run_loaded(aligned: AlignedRun, ctx: RobotContext, name: str, label: str,
                values: Mapping[str, Any] | None, reg: Registry,
                timeout_s: float | None = DEFAULT_TIMEOUT_S) -> Path:
    cls = reg.load(name)
    cfg = reg.config(name, values)
    streams = aligned.streams
    if isinstance(streams, AlignedStreams):   # a fresh view: this job's own source list
        aligned = replace(aligned, streams=streams.view())
    check_inputs(aligned, name, cls.requires)
    check_output(RunDir(aligned.root).estimate(label), aligned.root, what="estimate")
    estimate = _call(cls, name, aligned, ctx, cfg, timeout_s)
    return _write(aligned, reg, name, label, cls, cfg, ctx, estimate)


def check_label(label: str) -> str:
    if not _LABEL.match(label):
        raise ConfigError(f"label '{label}' must be a file name: letters, digits, '.', '_' or '-'",
                          key="label")
    return label


class EstimatorTimeout(EstimatorError):
    """A plugin's run() did not return within its timeout (it may still be running in its thread)."""


class _Abandoned(BaseException):
    """Raised inside a timed-out plugin's thread, to stop it when it next runs Python code."""


def _run_with_timeout(func, timeout_s: float | None, name: str, run: str):
    """``func()`` in a daemon thread, waited for at most ``timeout_s`` seconds.

    The plugin runs in the same process (same numba cache, same BLAS threads: the results are
    those of a direct call). On timeout the thread is abandoned (an exception is raised in it,
    which stops a plugin busy in Python code; one asleep or in native code keeps its thread
    until the process ends) and EstimatorTimeout is raised. If the waiting thread itself cannot
    run for ``HARD_LIMIT_GRACE_S`` past the timeout (a plugin in native code that never
    releases the GIL), faulthandler ends the process (exit 1, the threads' tracebacks on stderr);
    only when called from the main thread.
    """
    import faulthandler
    import threading

    if timeout_s is None:
        return func()
    box: dict[str, Any] = {}

    def target() -> None:
        try:
            box["value"] = func()
        except BaseException as exc:  # noqa: BLE001 - handed to the waiting thread
            box["error"] = exc

    thread = threading.Thread(target=target, name=f"estimator-{name}", daemon=True)
    # faulthandler's timer is one per process: armed only by the main thread (not in the
    # threads of a Dask worker, which run several stages at once)
    hard = (threading.current_thread() is threading.main_thread() and sys.__stderr__ is not None
            and _has_fileno(sys.__stderr__))
    if hard:
        faulthandler.dump_traceback_later(timeout_s + max(HARD_LIMIT_GRACE_S, 0.1 * timeout_s), exit=True,
                                          file=sys.__stderr__)
    try:
        thread.start()
        thread.join(timeout_s)
    finally:
        if hard:
            faulthandler.cancel_dump_traceback_later()
    if thread.is_alive():
        _raise_in(thread, _Abandoned)
        raise EstimatorTimeout(f"did not finish on run '{run}' within its timeout of {timeout_s:g} s; it was "
                               "abandoned (raise the limit with --timeout, or timeout_s in the pipeline's "
                               "[[estimators]] table)", plugin=name)
    if "error" in box:
        raise box["error"]
    return box["value"]


def _has_fileno(stream) -> bool:
    try:
        stream.fileno()
    except (OSError, ValueError, AttributeError):
        return False
    return True


def _raise_in(thread, exc_type: type) -> None:
    import ctypes

    ctypes.pythonapi.PyThreadState_SetAsyncExc(ctypes.c_ulong(thread.ident), ctypes.py_object(exc_type))


def _call(cls: type, name: str, aligned: AlignedRun, ctx: RobotContext, cfg: Any,
          timeout_s: float | None = DEFAULT_TIMEOUT_S) -> Estimate:
    start_ns = _start_ns(aligned)
    run_ctx = RunContext(aligned=aligned, robot=ctx, config=cfg, plugin=name, start_ns=start_ns)
    try:
        estimate = _run_with_timeout(lambda: call_estimator(cls, run_ctx), timeout_s, name, aligned.name)
    except EstimatorTimeout:
        raise
    except FusionError as exc:
        if not exc.message.startswith(f"estimator '{name}'"):
            exc.message = f"estimator '{name}': {exc.message}"
            exc.args = (str(exc),)
        raise
    except (Exception, SystemExit) as exc:  # a plugin bug (or sys.exit) must not take the other runs down
        raise EstimatorError(f"failed on run '{aligned.name}': {type(exc).__name__}: {exc}",
                             plugin=name) from exc
    if not isinstance(estimate, Estimate):
        raise EstimatorError(f"run() returned {type(estimate).__name__}, expected an Estimate", plugin=name)
    estimate.validate(name, workspace_m=ctx.workspace_m, start_ns=start_ns)
    return estimate


def _start_ns(aligned: AlignedRun) -> int | None:
    """The first time of the run's robot (reference) stream, read without counting it as an
    input of the estimate; None when there is none."""
    streams = aligned.streams
    if not isinstance(streams, AlignedStreams) or "robot" not in streams:
        return None
    first = pl.scan_parquet(streams.path("robot")).select(pl.col("t_ns").first()).collect()
    return None if first.is_empty() or first.item() is None else int(first.item())


def relative_to_run(path: str | Path, run_root: str | Path) -> str:
    """``path`` relative to the run folder (POSIX, e.g. ``../calibration.toml`` for a campaign's
    fitted file): an output's bytes must not depend on where the root lies."""
    return Path(os.path.relpath(Path(path).resolve(), Path(run_root).resolve())).as_posix()


def _write(aligned: AlignedRun, reg: Registry, name: str, label: str, cls: type, cfg: Any,
           ctx: RobotContext, estimate: Estimate) -> Path:
    rd = RunDir(aligned.root)
    sources: dict[str, str] = {}
    streams = aligned.streams
    if isinstance(streams, AlignedStreams):
        for s in streams.read():
            if view_rate_of(s) is None:
                sources[f"aligned/{s}.parquet"] = file_sha256(streams.path(s))
                continue
            # a view: the aligned tables it was made from, and its file when that is the one read
            made_from = streams.metadata(s)["aligned_sha256"]
            sources.update({f"aligned/{n}": sha for n, sha in made_from.items()})
            if streams.path(s).is_file() and read_metadata(streams.path(s)).get("aligned_sha256") == made_from:
                sources[f"aligned/{s}.parquet"] = file_sha256(streams.path(s))
    cal_sha = cal_ref = None
    if ctx.calibration_file is not None:
        cal_sha = file_sha256(ctx.calibration_file)
        cal_ref = relative_to_run(ctx.calibration_file, rd.root)
        sources[cal_ref] = cal_sha
    plugin = reg.info(name)
    cfg_dict = config_to_dict(cfg)
    robot_meta = {"model": ctx.spec.name, "tool": ctx.tool.name, "calibration": cal_ref,
                  "calibration_sha256": cal_sha}
    chash = config_hash({"estimator": name, "version": cls.version, "config": cfg_dict, "robot": robot_meta})
    meta = {
        "estimator": {"name": name, "label": label, "version": cls.version, "package": plugin.package,
                      "package_version": plugin.package_version, "config": cfg_dict,
                      "config_hash": chash, "robot": robot_meta, "info": estimate.info},
        "source_sha256": sources,
        "config_hash": chash,
    }
    path = rd.estimate(label)
    write_table(estimate.to_frame(), path, schema="estimate", metadata=meta)
    return path


# --- several estimators on several runs --------------------------------------------------------

@dataclass(frozen=True)
class Job:
    """One estimator to run: its name, output label and config values."""

    name: str
    label: str
    values: Mapping[str, Any] = field(default_factory=dict)


@dataclass
class Outcome:
    run: Path
    job: Job
    path: Path | None = None
    error: FusionError | None = None
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return self.error is None


FILE_SOURCE = "config file"     # how merge_values names a value of the --config file


def merge_values(jobs: Sequence[tuple[str, str]], file_doc: Mapping[str, Any] | None,
                 set_values: Mapping[str, Any] | None, reg: Registry, *,
                 file: str | Path | None = None) -> list[Job]:
    """Config values per (name, label): defaults < file < --set.

    A top-level key (file or ``--set key=v``) applies to every selected estimator whose
    config has it; ``[label]`` / ``[name]`` tables and ``label.key=v`` apply to one. A key
    no selected estimator knows is a ConfigError naming the nearest valid key. ``file`` is
    the config file ``file_doc`` was read from: its errors name it, the key as written
    there (``fk.rate_lowpass_hz`` for a key of table ``[fk]``) and the line.
    """
    labels = [label for _, label in jobs]
    names = [name for name, _ in jobs]
    fields: dict[str, set[str] | None] = {}
    for name in set(names):
        try:
            cls = reg.load(name)
            fields[name] = {f for f in cls.Config.__dataclass_fields__}
        except EstimatorError:
            fields[name] = None      # broken: its job fails later, with the import error
    per_job: list[dict[str, Any]] = [{} for _ in jobs]
    # where each job's value came from: key -> (source, the table or --set prefix it was given in)
    origin: list[dict[str, tuple[str, str]]] = [{} for _ in jobs]
    file_text: list[str] = []

    def located(message: str, source: str, table: str, key: str) -> ConfigError:
        """The error naming the key as the user wrote it, and for the config file the file and line."""
        full = f"{table}.{key}" if table else key
        if source != FILE_SOURCE or file is None:
            return ConfigError(message, key=full)
        if not file_text:
            try:
                file_text.append(Path(file).read_text(encoding="utf-8"))
            except (OSError, UnicodeDecodeError):
                file_text.append("")
        return ConfigError(message, file=file, key=full, line=key_line(file_text[0], table, key))

    def apply(key: str, value: Any, source: str) -> None:
        if isinstance(value, dict):
            targets = [i for i, (n, lab) in enumerate(jobs) if key in (lab, n)]
            if not targets:
                hint = nearest(key, labels + names)
                tip = f" Did you mean '{hint}'?" if hint else ""
                raise located(f"table for estimator '{key}' in {source}, which is not selected "
                              f"(selected: {', '.join(labels)}).{tip}", source, "", key)
            for i in targets:
                per_job[i].update(value)
                origin[i].update({k: (source, key) for k in value})
            return
        if "." in key:
            head, sub = key.split(".", 1)
            if head in labels or head in names:
                apply(head, {sub: value}, source)
                return
        targets = [i for i, (n, _) in enumerate(jobs) if fields[n] is None or key in fields[n]]
        known = [i for i in targets if fields[jobs[i][0]] is not None]
        if not known and all(fields[n] is not None for n in names):
            valid = sorted(set().union(*(fields[n] for n in names)))
            hint = nearest(key, valid)
            tip = f" Did you mean '{hint}'?" if hint else ""
            raise located(f"unknown key in {source}; no selected estimator has it "
                          f"(valid keys: {', '.join(valid) or 'none'}).{tip}", source, "", key)
        for i in known:
            per_job[i][key] = value
            origin[i][key] = (source, "")

    for key, value in (file_doc or {}).items():
        apply(key, value, FILE_SOURCE)
    for key, value in (set_values or {}).items():
        apply(key, value, "--set")
    out = [Job(name=n, label=lab, values=v) for (n, lab), v in zip(jobs, per_job)]
    for i, job in enumerate(out):   # type and name checks now, before any run starts
        if fields[job.name] is not None:
            try:
                reg.config(job.name, job.values)
            except ConfigError as exc:
                if exc.key is None or exc.key not in origin[i]:
                    raise
                raise located(exc.message, *origin[i][exc.key], exc.key) from None
    return out


def run_batch(run_dirs: Iterable[str | Path], jobs: Sequence[Job], *,
              calibration: str | Path | None = None, robot: str | Path | None = None,
              registry: Registry | None = None, progress=None, warn=None,
              timeout_s: float | None = DEFAULT_TIMEOUT_S) -> list[Outcome]:
    """Every job on every run; a failure (a timeout of ``timeout_s`` s per job included) is
    recorded in its Outcome and the rest go on. ``warn(run, message)`` receives each run's
    warnings about its tool (``tool_warnings``)."""
    reg = registry if registry is not None else _registry()
    timeout_s = check_timeout(timeout_s)
    outcomes = []
    for run in run_dirs:
        start = time.perf_counter()
        try:   # what every job of this run shares; a failure here fails them all
            info = read_run_toml(run)
            ctx = robot_context(info, robot=robot, calibration=calibration)
            aligned = load_aligned(run, info)
            robot_file = RunDir(run).aligned_stream("robot")
            if warn is not None and robot_file.is_file():
                for message in tool_warnings(info, ctx.kinematics, robot_sample(robot_file)):
                    warn(Path(run), message)
        except FusionError as exc:
            for job in jobs:
                outcomes.append(Outcome(run=Path(run), job=job, error=exc,
                                        seconds=time.perf_counter() - start))
                if progress is not None:
                    progress(outcomes[-1])
            continue
        for job in jobs:
            start = time.perf_counter()
            out = Outcome(run=Path(run), job=job)
            try:
                out.path = _run_loaded(aligned, ctx, job.name, check_label(job.label), job.values, reg, timeout_s)
            except EstimatorTimeout as exc:
                out.error = exc
                # the abandoned plugin may still use the robot model (Pinocchio data are not
                # thread-safe): the next jobs get their own
                ctx = robot_context(info, robot=robot, calibration=calibration)
            except FusionError as exc:
                out.error = exc
            out.seconds = time.perf_counter() - start
            outcomes.append(out)
            if progress is not None:
                progress(out)
    return outcomes
