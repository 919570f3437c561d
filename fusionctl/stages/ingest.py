"""The ingest stage: raw/ -> streams/*.parquet -> aligned/ + timing.json (docs/architecture.md).

``ingest_run`` reads run.toml's ``[devices]`` (or, without it, finds the raw files and tells
their formats from their content), reads and checks every device, writes the streams, maps
them onto the robot controller's clock (``fusionctl.stages.align``) and writes the aligned
tables, and the uniform-grid views (``fusionctl.stages.views``) of the rates asked for (none by
default: readers make them on request, docs/ingest.md). Everything is written into
temporary folders that replace ``streams/``, ``aligned/`` and ``timing.json`` only when all
of it succeeded: a failure leaves the run directory as it was.

Memory stays bounded for long recordings: the robot log is streamed from CSV to Parquet, the
clock estimation sees only the robot columns it uses, the views are resampled a few robot
columns at a time, and freed heap memory is returned to the OS between these steps (one
hour at 500 Hz: 2.1-2.2 GB peak, docs/timing.md "Memory").
"""

from __future__ import annotations

import contextlib
import json
import re
import stat
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from fusionctl.config import config_hash, key_line
from fusionctl.core.kinematics import RobotKinematics
from fusionctl.core.memory import release_free_memory
from fusionctl.core.timing.clock import DEVICE_STREAMS
from fusionctl.errors import AlignmentError, ConfigError, DataError, unknown_choice
from fusionctl.io import detect, schemas
from fusionctl.io.atomic import RUN_LOCK, atomic_group, clean_temporaries, dir_lock
from fusionctl.io.digest import sha256_of
from fusionctl.io.outputs import check_output
from fusionctl.io.parquet import read_metadata, read_table, sink_table, write_table
from fusionctl.io.stream import Stream
from fusionctl.progress import Progress, say_to
from fusionctl.rundir import DEFAULT_TOOL, DEVICE_NAMES, RunDir, RunInfo, read_run_toml
from fusionctl.runinputs import resolve_robot, toml_text
from fusionctl.stages.align import align_streams, fk_tcp_mismatch, parse_manual
from fusionctl.stages.poses import DEVICE as POSE_DEVICE, ingest_pose_table
from fusionctl.stages.views import check_rates, view_name, write_aligned_view

TCP_WARN_M = 0.005               # FK vs actual_TCP_pose: real controllers agree with nominal FK to 1-2 mm
TCP_WARN_DEG = 2.0
_ALIGN_ROBOT = re.compile(r"^(t_ns|actual_q_\d|actual_TCP_pose_\d)$")   # what the clock estimation uses


@dataclass(frozen=True)
class DevicePlan:
    """One stream to read: from which file, in which format, with which reader options."""

    name: str
    file: Path
    format: str
    options: dict[str, Any]
    detected: bool


@dataclass
class IngestResult:
    """What ``ingest_run`` / ``align_run`` wrote and found."""

    run_dir: Path
    streams: dict[str, Path] = field(default_factory=dict)
    reports: dict[str, dict[str, Any]] = field(default_factory=dict)
    aligned: dict[str, Path] = field(default_factory=dict)
    views: dict[float, Path] = field(default_factory=dict)
    timing: dict[str, Any] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)


# --- which files, which formats ---------------------------------------------------------------

def plan_devices(info: RunInfo, formats: dict[str, str] | None = None, *, require_robot: bool = True,
                 notes: list[str] | None = None) -> list[DevicePlan]:
    """The streams of a run: the devices run.toml [devices] names (formats overridden by
    ``formats``, device -> format; 'auto' detected), and, for the devices it does not name,
    the files of raw/ it does not name, told by their content. ``notes`` receives a line for
    each device found that way when [devices] names others (the user should know), and for
    each raw file then left unread."""
    formats = dict(formats or {})
    run_toml = info.root / "run.toml"
    for fmt in formats.values():
        detect.get(fmt)
    for name in formats:
        if name not in DEVICE_NAMES:
            raise unknown_choice("device in --format", name, DEVICE_NAMES)
    plans = []
    used: dict[Path, str] = {}
    for name, dev in info.devices.items():
        if name not in DEVICE_NAMES:
            raise unknown_choice("device", name, DEVICE_NAMES, file=run_toml, key=f"devices.{name}",
                                 line=key_line(toml_text(run_toml), f"devices.{name}", None))
        if not dev.file.exists():
            raise DataError(f"raw file of device '{name}' not found", file=dev.file)
        check_raw_file(dev.file, info.root)
        fmt = formats.get(name, dev.format)
        detected = fmt == "auto"
        if detected:
            fmt = detect.detect(dev.file)
        fdesc = detect.get(fmt, file=run_toml, key=f"devices.{name}.format")
        if dev.options:   # before any file is read, naming run.toml rather than the raw file
            detect.check_options(fmt, name, dev.options, file=run_toml, text=toml_text(run_toml))
        if name not in fdesc.kinds:
            how = "looks like" if detected else "is declared as"
            raise DataError(f"{how} '{fmt}' ({fdesc.description}), which holds {' or '.join(fdesc.kinds)} "
                            f"data, but run.toml names it device '{name}'", file=dev.file)
        if dev.file in used and fmt != "rosbag":
            raise DataError(f"two devices claim the same file: '{used[dev.file]}' and '{name}'", file=dev.file)
        used[dev.file] = name
        plans.append(DevicePlan(name, dev.file, fmt, dict(dev.options), detected))
    if len(plans) < len(DEVICE_NAMES):
        found = _discover(info, formats, named=plans, notes=notes)
        plans = sorted([*plans, *found], key=lambda p: DEVICE_NAMES.index(p.name))
    if require_robot and not any(p.name == "robot" for p in plans):
        raw = RunDir(info.root).raw
        raise DataError("no robot log: the robot is the reference clock; add its file to run.toml as "
                        '[devices.robot] file = "raw/<log>" (format "rtde" or "rosbag"), or check the other '
                        "files alone with `fusionctl ingest --check`", file=run_toml if info.devices else raw)
    for name in formats:
        if not any(p.name == name for p in plans):
            raise unknown_choice("device in --format", name, [p.name for p in plans])
    return plans


_FILE_KINDS = ((stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISSOCK, "a socket"),
               (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"))


def check_raw_file(path: Path, root: Path) -> None:
    """A raw input is a regular file (or a bag's folder) that lies inside the run, links resolved:
    ConfigError (exit 2) for one that leads outside, DataError for a FIFO, socket or device."""
    real = path.resolve()
    if not real.is_relative_to(root.resolve()):
        raise ConfigError(f"leads outside the run directory (to {real}); raw files must lie inside the run "
                          "directory", file=path)
    mode = real.stat().st_mode
    if not (stat.S_ISREG(mode) or stat.S_ISDIR(mode)):
        kind = next((name for test, name in _FILE_KINDS if test(mode)), "not a regular file")
        raise DataError(f"is {kind}, not a regular file; raw files must be regular files (copy the "
                        "recording into raw/)", file=path)


def _discover(info: RunInfo, formats: dict[str, str], *, named: list[DevicePlan],
              notes: list[str] | None) -> list[DevicePlan]:
    """Plans for the devices ``named`` (run.toml [devices]) leaves out, from the other files of
    raw/. Without [devices] a file whose format is not recognised is an error; with it, a note."""
    raw = RunDir(info.root).raw
    if not raw.is_dir():
        if named:
            return []
        raise ConfigError("run.toml has no [devices] table and the run has no raw/ folder",
                          file=info.root / "run.toml", key="devices")
    taken = {p.name for p in named}
    named_files = {p.file.resolve() for p in named}
    claims: dict[str, list[tuple[Path, str]]] = {}
    for p in sorted(raw.iterdir()):
        if p.name.startswith(".") or p.resolve() in named_files:
            continue
        check_raw_file(p, info.root)       # before it is opened: a FIFO would block the read forever
        try:
            fmt = detect.detect(p)
        except DataError as exc:
            if not named:
                raise
            if notes is not None:
                notes.append(f"{_rel(RunDir(info.root), p)} not read: {exc.message}")
            continue
        kinds = [k for k in detect.kinds_of(p, fmt) if k not in taken]
        for kind in kinds:
            claims.setdefault(kind, []).append((p, fmt))
    plans = []
    for kind, files in sorted(claims.items(), key=lambda kv: DEVICE_NAMES.index(kv[0])):
        if len(files) > 1:
            names = " and ".join(str(f.relative_to(info.root)) for f, _ in files)
            raise DataError(f"two files claim the same device '{kind}': {names}; name the one to use in "
                            f"run.toml [devices.{kind}]", file=files[1][0])
        path, fmt = files[0]
        plans.append(DevicePlan(kind, path, formats.get(kind, fmt), {}, kind not in formats))
        if named and notes is not None:
            notes.append(f"{kind}: {_rel(RunDir(info.root), path)} read as '{fmt}' (detected from its content; "
                         f"run.toml [devices] does not name a {kind}: add [devices.{kind}] to fix the choice)")
    return plans


# --- the stage ----------------------------------------------------------------------------------

def ingest_run(run_dir: str | Path, *, formats: dict[str, str] | None = None,
               rates: tuple[float, ...] | list[float] = (),
               progress: Progress | None = None, check_only: bool = False,
               accept_low_confidence: tuple[str, ...] = ()) -> IngestResult:
    """Read every device of the run, write streams/, aligned/ and timing.json atomically, and
    the views aligned/resampled_<rate>hz.parquet of ``rates`` (Hz; none by default).
    ``progress`` gets an "ingest" note as each step starts. ``check_only``: read and check
    every file (a robot log is not needed) and write nothing; the result has the reports.
    ``accept_low_confidence``: streams whose clock offset is applied even below [timing]
    min_match or min_confidence (otherwise refused: left out of aligned/, with a warning)."""
    say = say_to(progress, "ingest")
    rd = RunDir(run_dir)
    info = read_run_toml(rd.root)
    check_outputs(rd, INGEST_OUTPUTS)
    if "poses" in info.devices:       # a static pose table: no clocks, no views
        done = ingest_pose_table(rd.root, formats=formats, progress=progress)
        return IngestResult(run_dir=rd.root, streams={POSE_DEVICE: done.stream}, reports={POSE_DEVICE: done.report},
                            warnings=done.warnings)
    rates = check_rates(rates)
    check_timing_table(info)
    accept = _check_accept(accept_low_confidence)
    notes: list[str] = []
    plans = plan_devices(info, formats, require_robot=not check_only, notes=notes)
    kin = _kinematics(info)
    if check_only:
        return _check_files(rd, plans, notes, say)
    with ThreadPoolExecutor(max_workers=1) as pool:
        # hashing runs beside the parsing; the stream metadata asks for it at the end
        shas = {p.file: pool.submit(sha256_of, p.file) for p in plans}
        read: dict[str, Stream] = {}
        for p in plans:           # every device is read (and, in memory, checked) before any write
            say(f"reading {p.name} ({_rel(rd, p.file)}, {p.format})")
            read[p.name] = detect.read(p.file, p.name, p.format, p.options)
            if p.detected:
                read[p.name].report["format_detected"] = True
        result = IngestResult(run_dir=rd.root)
        # the lock (and its file) only once every device was read and checked
        with run_lock(rd), atomic_group(rd.root, INGEST_OUTPUTS) as staging:
            sdir, adir, tfile = _staged(staging, INGEST_OUTPUTS)
            for p in sorted(plans, key=lambda p: read[p.name].table is None):   # streamed ones last
                st = read[p.name]
                say(f"writing streams/{p.name}.parquet")
                meta = _stream_metadata(rd, p, st, shas[p.file])
                st.write(sdir / f"{p.name}.parquet", meta)
            result.streams = {p.name: rd.stream(p.name) for p in plans}
            result.reports = {p.name: read[p.name].report for p in plans}
            sources = {p.name: {_rel(rd, p.file): shas[p.file].result()} for p in plans}
            tables = {p.name: read[p.name].frame(_align_columns(p.name, read[p.name].columns)) for p in plans}
            read.clear()          # memory: from here on only the tables the alignment needs
            result.warnings += notes + tool_warnings(info, kin, tables["robot"])
            _align_and_write(rd, info, kin, tables, sdir, adir, tfile, sources, rates, result, say, accept)
    _warn(result)
    return result


def _check_files(rd: RunDir, plans: list[DevicePlan], notes: list[str], say: Callable[[str], None]) -> IngestResult:
    """``ingest --check``: every device read and checked (a streamed robot log through a
    temporary file outside the run), nothing written to the run."""
    import tempfile

    result = IngestResult(run_dir=rd.root, warnings=list(notes))
    with tempfile.TemporaryDirectory(prefix="fusionctl-check-") as tmp:
        for p in plans:
            say(f"reading {p.name} ({_rel(rd, p.file)}, {p.format})")
            st = detect.read(p.file, p.name, p.format, p.options)
            if st.table is None:
                st.write(Path(tmp) / f"{p.name}.parquet", {})
            if p.detected:
                st.report["format_detected"] = True
            result.reports[p.name] = st.report
    _warn(result)
    return result


def align_run(run_dir: str | Path, *, rates: tuple[float, ...] | list[float] = (),
              progress: Progress | None = None,
              accept_low_confidence: tuple[str, ...] = ()) -> IngestResult:
    """Redo the clock alignment from an ingested run's streams/ (e.g. after a manual [timing]
    offset was added to run.toml); writes aligned/ (the views of ``rates`` only: every view
    made before is removed with the old aligned/) and timing.json."""
    rd = RunDir(run_dir)
    info = read_run_toml(rd.root)
    if "poses" in info.devices:
        raise ConfigError("a pose-table run has no clocks to align (each row is already a standstill average)",
                          file=rd.run_toml, key="devices.poses")
    check_outputs(rd, ALIGN_OUTPUTS)
    rates = check_rates(rates)
    check_timing_table(info)
    accept = _check_accept(accept_low_confidence)
    if not rd.streams.is_dir() or not rd.stream("robot").is_file():
        raise DataError(f"run not ingested: run `fusionctl ingest {rd.root}` first", file=rd.streams)
    kin = _kinematics(info)
    with run_lock(rd):
        return _align_locked(rd, info, kin, rates, progress, accept)


def _align_locked(rd: RunDir, info: RunInfo, kin, rates: tuple[float, ...],
                  progress: Progress | None, accept: tuple[str, ...]) -> IngestResult:
    result = IngestResult(run_dir=rd.root)
    tables, sources = {}, {}
    for path in sorted(rd.streams.glob("*.parquet")):
        name = path.stem
        if name not in DEVICE_NAMES:
            continue
        meta = read_metadata(path)
        if name == "robot":
            schemas.validate_parquet(path, "robot")
            cols = pl.read_parquet_schema(path)
            tables[name] = pl.read_parquet(path, columns=_align_columns(name, list(cols)))
        else:
            tables[name], _ = read_table(path, schema=name)
        sources[name] = meta.get("source_sha256", {})
        result.streams[name] = path
        result.reports[name] = meta.get("ingest", {})
    if "robot" in tables:
        result.warnings += tool_warnings(info, kin, tables["robot"])
    with atomic_group(rd.root, ALIGN_OUTPUTS) as staging:
        adir, tfile = _staged(staging, ALIGN_OUTPUTS)
        _align_and_write(rd, info, kin, tables, rd.streams, adir, tfile, sources, rates, result,
                         say_to(progress, "align"), accept)
    _warn(result)
    return result


def _check_accept(streams) -> tuple[str, ...]:
    for name in streams:
        if name not in DEVICE_STREAMS:
            raise unknown_choice("stream in --accept-low-confidence", name, DEVICE_STREAMS)
    return tuple(streams)


INGEST_OUTPUTS = ("streams", "aligned", "timing.json")
ALIGN_OUTPUTS = ("aligned", "timing.json")


class RunBusyError(DataError):
    """Another process is ingesting (or aligning) this run."""


@contextlib.contextmanager
def run_lock(rd: RunDir) -> Iterator[None]:
    """Hold the run's ingest lock (one ingest or align at a time per run: a lock on the run
    folder); then clean what an ingest or align killed before left behind (a staging folder of
    gigabytes for a long recording) and complete an interrupted commit."""
    busy = lambda: RunBusyError("another fusionctl process is ingesting or aligning this run; wait for "  # noqa: E731
                                "it to finish", file=rd.root)
    with dir_lock(rd.root, RUN_LOCK, busy=busy):
        clean_temporaries(rd.root, recursive=False)
        for name in ("streams", "aligned"):
            if (rd.root / name).is_dir() and not (rd.root / name).is_symlink():
                clean_temporaries(rd.root / name)
        yield


def _staged(staging: Path, names: tuple[str, ...]) -> tuple[Path, ...]:
    """The paths of ``names`` in an ``atomic_group`` staging folder, the folders made."""
    out = []
    for name in names:
        p = staging / name
        if not name.endswith(".json"):
            p.mkdir()
        out.append(p)
    return tuple(out)


def check_outputs(rd: RunDir, names: tuple[str, ...]) -> None:
    """The outputs ``names`` of the run are plain folders/files inside it (no symbolic link)."""
    for name in names:
        check_output(rd.root / name, rd.root, what=name)


def check_timing_table(info: RunInfo) -> None:
    """run.toml's [timing] keys and values, before any file is read: a ConfigError names
    run.toml, the line and the key ``timing.<key>``."""
    try:
        parse_manual(info.timing, list(DEVICE_NAMES))
    except ConfigError as exc:
        file = info.root / "run.toml"
        key = exc.key or "timing"
        sub = key.split(".", 1)[1] if "." in key else None
        raise ConfigError(exc.message, file=file, key=key, line=key_line(toml_text(file), "timing", sub)) from None


def tool_warnings(info: RunInfo, kin, robot: pl.DataFrame) -> list[str]:
    """Warnings about the tool the run's FK uses: run.toml names none (the default is used), or
    FK of actual_q is more than TCP_WARN_M / TCP_WARN_DEG from the controller's actual_TCP_pose
    (``robot`` needs both), which a wrong tool file explains most often."""
    from fusionctl.robots import tool_file

    out = []
    try:
        path = tool_file(info.model_ref(info.tool))
    except ConfigError:
        path = Path(info.tool)
    if "tool" not in info.raw:
        out.append(f"run.toml names no tool: the default '{DEFAULT_TOOL}' ({path}) is used for FK and the IMU, "
                   "optical and SMR poses; add tool = \"<name or file>\" to run.toml for the tool mounted")
    mismatch = fk_tcp_mismatch(robot, kin)
    if mismatch is not None and (mismatch[0] > TCP_WARN_M or np.rad2deg(mismatch[1]) > TCP_WARN_DEG):
        out.append(f"FK of actual_q (robot '{info.robot}', tool '{info.tool}') is {1e3 * mismatch[0]:.1f} mm and "
                   f"{np.rad2deg(mismatch[1]):.1f} deg from the controller's actual_TCP_pose; the likely cause is "
                   f"the tool file {path} (is it the tool mounted, and the TCP the controller was set to?)")
    return out


def robot_sample(path: Path, n: int = 200) -> pl.DataFrame:
    """About ``n`` rows, evenly spread, of a robot Parquet file's actual_q and actual_TCP_pose
    columns (those it has): enough for ``tool_warnings`` without reading an hour-long log."""
    lf = pl.scan_parquet(path)
    cols = [c for c in lf.collect_schema().names() if re.match(r"^actual_(q|TCP_pose)_\d$", c)]
    rows = lf.select(pl.len()).collect().item()
    return lf.select(cols).gather_every(max(1, rows // n)).collect()


def _kinematics(info: RunInfo) -> RobotKinematics:
    """The run's calibrated kinematics (stages.inputs.resolve_robot: its errors name run.toml)."""
    return resolve_robot(info).kinematics()


def _rel(rd: RunDir, path: Path) -> str:
    return rd.relative(path)


def _stream_metadata(rd: RunDir, plan: DevicePlan, st: Stream, sha: Future):
    def meta() -> dict[str, Any]:
        return {"source_sha256": {_rel(rd, plan.file): sha.result()},
                "config_hash": config_hash({"format": plan.format, "options": st.options}),
                "reader": {"format": plan.format, "options": st.options},
                "ingest": st.report}
    return meta


def _align_columns(name: str, columns: list[str]) -> list[str] | None:
    """The robot columns the clock estimation reads (others stay on disk); all for other streams."""
    return [c for c in columns if _ALIGN_ROBOT.match(c)] if name == "robot" else None


def _align_and_write(rd: RunDir, info: RunInfo, kin, tables: dict[str, pl.DataFrame], sdir: Path,
                     adir: Path, tfile: Path, sources: dict[str, dict], rates: tuple[float, ...],
                     result: IngestResult, say: Callable[[str], None], accept: tuple[str, ...] = ()) -> None:
    """Align ``tables`` (emptied on the way, to free memory), write aligned/, the views and
    timing.json into the temporary ``adir`` / ``tfile``."""
    say(f"aligning clocks ({', '.join(sorted(tables))})")
    latency = _tracker_by_latency(info, kin, tables, result)
    aligned, timing = align_streams(tables, kin, manual=info.timing, accept=accept)
    if latency is not None:
        aligned_tracker, timing["streams"]["tracker"], latency_warnings = latency
        result.warnings += latency_warnings
        unused = [s for s in timing.pop("unused_manual", []) if s != "tracker"]   # applied by the latency
        if unused:
            timing["unused_manual"] = unused
        if aligned_tracker is not None:
            aligned["tracker"] = aligned_tracker
    tables.clear()                # the device-clock copies are not needed any more (memory)
    release_free_memory()         # and what the clock fits freed (fusionctl.core.memory)
    result.timing = timing
    robot = aligned.pop("robot")  # the robot columns the alignment used; the rest stay on disk
    for name, df in aligned.items():
        write_table(df, adir / f"{name}.parquet", schema=name, metadata={
            "source_sha256": sources[name], "timing": timing["streams"].get(name, {}),
            "config_hash": config_hash({"timing": info.timing})})
        result.aligned[name] = rd.aligned_stream(name)
    _write_aligned_robot(sdir / "robot.parquet", robot, adir / "robot.parquet", metadata={
        "source_sha256": sources["robot"], "timing": timing["streams"]["robot"],
        "config_hash": config_hash({"timing": info.timing})})
    result.aligned["robot"] = rd.aligned_stream("robot")
    del robot
    aligned.clear()
    release_free_memory()
    for rate in rates:        # from the files just written, as a view made on request (views.cached_view)
        say(f"resampling at {rate:g} Hz")
        write_aligned_view(adir, rate)
        result.views[rate] = rd.aligned / f"{view_name(rate)}.parquet"
    tfile.write_text(json.dumps(timing, indent=2, sort_keys=True, allow_nan=False) + "\n")


def _tracker_by_latency(info: RunInfo, kin, tables: dict[str, pl.DataFrame], result: IngestResult):
    """When the tracker is aligned by its latency (stages/tracker_latency.py): take it out of
    ``tables`` and return what ``align_tracker`` returns for it; else None."""
    from fusionctl.stages.tracker_latency import align_tracker, uses_latency

    if "tracker" not in tables:
        return None
    cfg, per = parse_manual(info.timing, list(tables))
    if not uses_latency(cfg, result.reports.get("tracker", {})):
        return None
    return align_tracker(tables.pop("tracker"), tables["robot"], kin, cfg, dict(per.get("tracker", {})))


def _write_aligned_robot(stream: Path, aligned_subset: pl.DataFrame, dest: Path, metadata: dict) -> None:
    """aligned/robot.parquet streamed from streams/robot.parquet. The robot is the reference:
    its times map to themselves, which is checked against what the alignment returned."""
    t = pl.read_parquet(stream, columns=["t_ns"])["t_ns"]
    if not (aligned_subset["t_ns"].equals(t) and aligned_subset["t_device_ns"].equals(t)):
        raise AlignmentError("the robot (reference) stream's times were changed by the alignment", file=dest)
    lf = pl.scan_parquet(stream)
    cols = lf.collect_schema().names()
    lf = lf.select("t_ns", pl.col("t_ns").alias("t_device_ns"), *[c for c in cols if c != "t_ns"])
    sink_table(lf, dest, schema="robot", metadata=metadata)


def _warn(result: IngestResult) -> None:
    for name, entry in sorted(result.timing.get("streams", {}).items()):
        refused = entry.get("refused")
        if refused is not None:
            result.warnings.append(
                f"{name}: clock offset {refused['offset_s']:+.6f} s NOT APPLIED ({entry.get('reason', '')}); it may be "
                f"wrong (a wrong tool file, periodic motion) and {name} is left out of aligned/. Check it, then set "
                f"[timing] {name}_offset_s in run.toml, or accept the estimate with --accept-low-confidence {name} "
                f"(run.toml [timing] accept_low_confidence = [\"{name}\"])")
        elif entry.get("low_confidence_accepted"):
            result.warnings.append(f"{name}: clock offset {entry['offset_s']:+.6f} s applied with low confidence "
                                   f"{entry['confidence']:.2f}, as asked (accept_low_confidence)")
        elif entry.get("offset_s") is None:
            result.warnings.append(f"{name}: clock offset not estimated ({entry.get('reason', 'no reason given')}); "
                                   f"its samples are left out of aligned/ (set [timing] {name}_offset_s in run.toml)")
    for name, rep in sorted(result.reports.items()):
        if rep.get("warning"):
            result.warnings.append(f"{name}: {rep['warning']}")
