"""UR RTDE CSV logs -> the ``robot`` stream.

Two writers are recognised from the header line:

- ``ur-client``: Universal Robots' official RTDE client (``examples/record.py``):
  space-delimited, Python ``repr`` floats, lines ending ``\\r\\r\\n``;
- ``ur_rtde``: the SDU ``ur_rtde`` library's ``startFileRecording``: comma-delimited,
  6 fixed decimals, ``\\n``. Its timer thread may write a sample twice (dropped, counted)
  or skip one (counted as a gap).

Both name vector fields ``<field>_0..5``. ``timestamp`` [s, controller clock] becomes
``t_ns``; every other column keeps its RTDE name, typed as schemas/robot.toml says (unknown
fields: float64). Files of any size are streamed in one pass: polars parses the CSV and
writes Parquet in constant memory while an observer keeps the timestamps and counts nulls
and NaN; only when something is wrong does a careful second pass (every cell as a string)
find the line and column to name.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pyarrow.parquet as pq

from fusionctl.config import build_config, setting
from fusionctl.errors import DataError
from fusionctl.io import schemas, text
from fusionctl.io.formats import Format
from fusionctl.io.stream import Stream

REQUIRED = ("timestamp",) + schemas.column_family("robot", "actual_q_{i}")
NAME = "rtde"
# RTDE records at 1 Hz (slowest in practice) to 500 Hz (e-Series); timestamps in ms turn
# 500 Hz into 0.5 Hz, so the floor sits between that and a jittery 1 Hz log
RATE_RANGE_HZ = (0.6, 1000.0)
MIN_ROWS = 10              # the reference clock's motion needs a few samples (timing.reference_motion)
MAX_TIME_S = 9.2e9         # a timestamp beyond this is beyond int64 nanoseconds
# |value| no UR controller reports, per field (rad, rad/s, m or rad, m/s); any other float
# field must stay below GENERIC_BOUND (a glitch like 1e308 overflows every fit downstream)
BOUNDS = {"actual_q": 4 * np.pi, "target_q": 4 * np.pi, "actual_qd": 100.0, "target_qd": 100.0,
          "actual_TCP_pose": 100.0, "target_TCP_pose": 100.0, "actual_TCP_speed": 100.0,
          "target_TCP_speed": 100.0}
GENERIC_BOUND = 1e12
# the streamed robot log's Parquet codec (polars' name, level): lz4 writes for about the CPU of no
# compression, zstd 3 costs 0.13-0.20 CPU-s more per 171 MB of CSV (docs/ingest.md "RTDE throughput")
STREAM_COMPRESSION: tuple[str, int | None] = ("lz4", None)


@dataclass(frozen=True)
class RtdeOptions:
    """Reader options of ``[devices.robot.options]`` for format ``rtde``."""

    gap_factor: float = setting(1.5, gt=1.0, unit="1",
                                doc="an interval longer than this many median intervals counts as a gap")


@dataclass(frozen=True)
class Header:
    names: tuple[str, ...]
    delimiter: str
    dialect: str           # "ur-client" | "ur_rtde"
    crcr: bool             # lines end in \r\r\n: polars leaves one \r in the last field
    has_data: bool         # anything after the header line


def looks_like(head: str) -> bool:
    """Whether the text ``head`` of a file is an RTDE CSV (for format detection)."""
    first = head.split("\n", 1)[0].strip()
    return first.startswith("timestamp") and "actual_q_0" in first


def read_header(path: Path) -> Header:
    head = text.read_head(path)
    first = text.decode_text(path, head).split("\n", 1)
    if len(first) == 1 and len(head) == text.HEAD_BYTES:
        raise DataError("the header line is longer than 64 KiB: not an RTDE CSV", file=path, line=1)
    line = first[0]
    crcr = line.endswith("\r\r")
    line = line.rstrip("\r")
    delimiter = "," if "," in line else ("\t" if "\t" in line else " ")
    names = tuple(n.strip() for n in line.split(delimiter))
    if names[0] != "timestamp":
        raise DataError(f"not an RTDE CSV: the header starts with {names[0][:40]!r}, expected 'timestamp'",
                        file=path, line=1, column=names[0][:40])
    for n in REQUIRED:
        if n not in names:
            raise DataError("missing required column (the recipe must include actual_q)",
                            file=path, line=1, column=n)
    seen: set[str] = set()
    for n in names:
        if n in seen or not n:
            raise DataError("duplicate or empty column name in the header", file=path, line=1, column=n)
        seen.add(n)
    return Header(names=names, delimiter=delimiter, crcr=crcr,
                  dialect="ur_rtde" if delimiter == "," else "ur-client",
                  has_data=len(first) == 2 and bool(first[1].strip()))


def _scan(path: Path, h: Header, *, strings: bool = False) -> pl.LazyFrame:
    """A lazy scan of the data rows; row i is line i + 2 of the file."""
    last = h.names[-1]
    schema = {n: (pl.String if strings or (h.crcr and n == last) else pl.Float64) for n in h.names}
    lf = pl.scan_csv(path, separator=h.delimiter, has_header=False, skip_lines=1, schema=schema,
                     quote_char=None, encoding="utf8-lossy" if strings else "utf8")
    if h.crcr and not strings:
        lf = lf.with_columns(pl.col(last).str.strip_chars_end("\r").cast(pl.Float64))
    return lf


def _dtype_of(spec: schemas.Schema, name: str) -> pl.DataType:
    col = spec.column(name)
    return col.dtype if col is not None else pl.Float64()


def read(path: str | Path, options: dict[str, Any] | None = None) -> Stream:
    """Check an RTDE CSV's header and return its ``robot`` stream; the rows are parsed,
    checked and written in one streaming pass by ``Stream.write``."""
    path = Path(path)
    opts = build_config(RtdeOptions, options, source=f"[devices.robot.options] of {path.name}")
    h = read_header(path)
    if not h.has_data:
        raise DataError("has a header but no data rows", file=path, line=2)
    text.check_complete(path)
    report: dict[str, Any] = {"format": NAME, "dialect": h.dialect, "columns_read": len(h.names)}

    def sink(dest: Path, metadata) -> None:
        _sink(path, h, opts, report, dest, metadata)

    return Stream(kind="robot", source=path, format=NAME, options=asdict(opts), report=report,
                  sink=sink, sink_columns=["t_ns", *h.names[1:]])


def _typed(path: Path, h: Header) -> pl.LazyFrame:
    """The scan with ``t_ns`` [ns] first and every column typed as schemas/robot.toml says."""
    spec = schemas.get("robot")
    exprs = [(pl.col("timestamp") * 1e9).round().cast(pl.Int64).alias("t_ns")]
    for n in h.names[1:]:
        if _dtype_of(spec, n) == pl.Int64:
            # a fractional value becomes NaN so that the strict cast fails and locate_error names it
            x = pl.col(n)
            exprs.append(pl.when(x == x.round()).then(x).otherwise(float("nan")).cast(pl.Int64).alias(n))
        else:
            exprs.append(pl.col(n))
    return _scan(path, h).select(exprs)


class _Observer:
    """Sees every batch on its way to Parquet and keeps its timestamps (for the report, which
    goes into the file's metadata before the file can be read back)."""

    def __init__(self) -> None:
        self.parts: list[tuple[int, np.ndarray]] = []

    def __call__(self, df: pl.DataFrame) -> pl.DataFrame:
        if df.height:
            self.parts.append((int(df["_row"][0]), df["t_ns"].to_numpy().copy()))
        return df

    def t_ns(self) -> np.ndarray:
        return np.concatenate([p for _, p in sorted(self.parts, key=lambda x: x[0])]) if self.parts \
            else np.empty(0, np.int64)


class _Duplicates(Exception):
    def __init__(self, rows: np.ndarray) -> None:
        self.rows = rows


def _sink(path: Path, h: Header, opts: RtdeOptions, report: dict[str, Any], dest: Path, metadata) -> None:
    from fusionctl.io.parquet import sink_table

    obs = _Observer()
    state: dict[str, Any] = {}

    def finish() -> None:
        """Runs when every row has been seen (polars calls the metadata function last)."""
        t_ns = obs.t_ns()
        state["t_ns"] = t_ns
        dt = np.diff(t_ns)
        report.update(rows_read=int(t_ns.size), rows=int(t_ns.size), duplicates_dropped=0)
        report.update(_rate_report(dt, opts.gap_factor))

    def meta() -> dict[str, Any]:
        finish()
        return dict(metadata())

    def check(written: Path) -> None:
        """The written file, row i = line i + 2 of the CSV: empty cells from its statistics,
        NaN/inf joint angles and the time order from its columns."""
        if state.get("t_ns") is None or state["t_ns"].size != sum(p.size for _, p in obs.parts):
            # the report in the file's metadata must describe every row
            raise RuntimeError("polars wrote the Parquet metadata before the last batch was seen")
        meta = pq.ParquetFile(written).metadata
        for rg in range(meta.num_row_groups):
            group = meta.row_group(rg)
            for j in range(group.num_columns):
                stats = group.column(j).statistics
                nulls = stats.null_count if stats is not None and stats.has_null_count else \
                    pl.read_parquet(written, columns=[group.column(j).path_in_schema]).null_count().item()
                if nulls:
                    raise locate_error(path, h, None)     # an empty cell or a short line: name it
        text.check_finite(pl.read_parquet(written, columns=list(REQUIRED[1:])), list(REQUIRED[1:]),
                          file=path, first_line=2)
        _check_values(written, path)
        t_ns = state["t_ns"]
        if t_ns.size == 0:
            raise DataError("has a header but no data rows", file=path, line=2)
        dt = np.diff(t_ns)
        back = np.flatnonzero(dt < 0)
        if back.size:
            i = int(back[0]) + 1
            raise DataError(f"timestamp goes backwards from {t_ns[i - 1] * 1e-9:.9g} to {t_ns[i] * 1e-9:.9g} s",
                            file=path, line=i + 2, column="timestamp", time_s=float(t_ns[i] * 1e-9))
        text.check_rate(t_ns, min_hz=RATE_RANGE_HZ[0], max_hz=RATE_RANGE_HZ[1], device="UR controller",
                        file=path, column="timestamp", hint="RTDE timestamps are seconds: are these ms?")
        if t_ns.size < MIN_ROWS:
            raise DataError(f"has {t_ns.size} data row{'s' if t_ns.size > 1 else ''}; the robot log is the "
                            f"reference clock and needs at least {MIN_ROWS}", file=path, line=t_ns.size + 1)
        repeats = np.flatnonzero(dt == 0) + 1
        if repeats.size:
            raise _Duplicates(_duplicates(path, h, repeats, t_ns * 1e-9))

    lf = _typed(path, h).with_row_index("_row").map_batches(obs, streamable=True).drop("_row")
    locate = lambda exc: locate_error(path, h, exc)  # noqa: E731
    try:
        sink_table(lf, dest, schema="robot", metadata=meta, on_error=locate, check=check, values_checked=True,
                   compression=STREAM_COMPRESSION)
    except _Duplicates as dup:
        # the ur_rtde timer thread wrote some samples twice: write again without them
        drop = dup.rows
        t_ns = np.delete(state["t_ns"], drop)
        lf = (_typed(path, h).with_row_index("_row")
              .filter(~pl.col("_row").is_in(drop.tolist())).drop("_row"))

        def meta2() -> dict[str, Any]:
            report.update(rows=int(t_ns.size), duplicates_dropped=int(drop.size),
                          duplicate_lines=[int(i) + 2 for i in drop[:20]])
            report.update(_rate_report(np.diff(t_ns), opts.gap_factor))
            return dict(metadata())

        sink_table(lf, dest, schema="robot", metadata=meta2, on_error=locate, compression=STREAM_COMPRESSION)


def bound_of(column: str) -> float:
    """The largest |value| a float column of the robot log may hold."""
    return BOUNDS.get(column.rsplit("_", 1)[0], GENERIC_BOUND)


def _check_values(written: Path, path: Path) -> None:
    """DataError at the first infinite or implausibly large value of any float column of the
    written stream (row i = line i + 2) but the registers, naming the line and column. NaN
    stays allowed in the optional columns (a field the controller did not fill); it is
    refused in actual_q."""
    lf = pl.scan_parquet(written)
    schema = lf.collect_schema()
    # the controller's general-purpose registers hold whatever a robot program put there
    cols = [c for c, t in schema.items() if t == pl.Float64 and "register" not in c]
    if not cols or _within_bounds_by_statistics(written, cols):
        return

    def bad(c: str) -> pl.Expr:
        x = pl.col(c)
        return x.is_infinite() | (x.is_not_nan() & (x.abs() > bound_of(c)))   # polars: NaN > any number

    flags = lf.select([bad(c).any().alias(c) for c in cols]).collect().row(0)
    hit = [c for c, f in zip(cols, flags) if f]
    if not hit:
        return
    rows = lf.with_row_index("_row").select(
        "_row", *hit).filter(pl.any_horizontal([bad(c) for c in hit])).head(1).collect()
    row = int(rows["_row"][0])
    col = next(c for c in hit if rows[c][0] is not None and not math.isnan(rows[c][0])
               and not abs(rows[c][0]) <= bound_of(c))
    value = rows[col][0]
    if math.isinf(value):
        raise DataError(f"infinite value ({value})", file=path, line=row + 2, column=col)
    raise DataError(f"value {value:.6g} is beyond +/-{bound_of(col):g}, more than a UR controller reports",
                    file=path, line=row + 2, column=col)


def _within_bounds_by_statistics(written: Path, cols: list[str]) -> bool:
    """Whether the min/max statistics of every row group show every value of ``cols`` within
    its bound (no infinity, nothing too large) without reading the columns. False when a
    statistic is missing or NaN, or one is out of bounds: then the columns must be scanned."""
    meta = pq.ParquetFile(written).metadata
    for rg in range(meta.num_row_groups):
        group = meta.row_group(rg)
        stats = {group.column(j).path_in_schema: group.column(j).statistics for j in range(group.num_columns)}
        for c in cols:
            st = stats.get(c)
            if st is None or not st.has_min_max:
                return False
            bound = bound_of(c)
            if not (-bound <= st.min and st.max <= bound):    # NaN compares False: scan
                return False
    return True


def _rate_report(dt_ns: np.ndarray, gap_factor: float) -> dict[str, Any]:
    """Nominal rate from the median interval, and the gaps longer than ``gap_factor`` of it."""
    if dt_ns.size == 0:
        return {"rate_hz": None, "gaps": 0, "samples_missing": 0}
    med = float(np.median(dt_ns))
    gaps = dt_ns > gap_factor * med
    missing = int(np.sum(np.round(dt_ns[gaps] / med) - 1)) if gaps.any() else 0
    return {"rate_hz": round(1e9 / med, 6) if med > 0 else None, "gaps": int(gaps.sum()),
            "samples_missing": missing}


def _duplicates(path: Path, h: Header, repeats: np.ndarray, t_s: np.ndarray) -> np.ndarray:
    """Rows (0-based) that repeat their predecessor exactly; DataError for a repeated timestamp
    whose values differ (two different samples cannot share a controller time)."""
    rows = np.unique(np.concatenate([repeats, repeats - 1]))
    sub = (_scan(path, h, strings=True).with_row_index("_row")
           .filter(pl.col("_row").is_in(rows.tolist())).collect())
    by_row = {int(r): i for i, r in enumerate(sub["_row"].to_list())}
    values = sub.drop("_row")
    for r in repeats:
        a, b = values.row(by_row[int(r) - 1]), values.row(by_row[int(r)])
        if tuple(x.rstrip("\r") if isinstance(x, str) else x for x in a) != \
                tuple(x.rstrip("\r") if isinstance(x, str) else x for x in b):
            diff = next(n for n, x, y in zip(h.names, a, b) if x != y)
            raise DataError(f"timestamp {t_s[r]:.9g} s repeats line {int(r) + 1} with different values "
                            f"(first in {diff})", file=path, line=int(r) + 2, column="timestamp",
                            time_s=float(t_s[r]))
    return repeats.astype(np.int64)


def locate_error(path: Path, h: Header, exc: Exception | None) -> DataError:
    """Find the first bad cell of the file (the careful second pass after a parse failure)."""
    spec = schemas.get("robot")
    lf = _scan(path, h, strings=True)
    bad = []
    for n in h.names:
        s = pl.col(n).str.strip_chars_end("\r").str.strip_chars()
        as_float = s.cast(pl.Float64, strict=False)
        expr = s.is_null() | (s == "") | as_float.is_null()
        if _dtype_of(spec, n) == pl.Int64:
            expr = expr | (as_float.is_finite() & (as_float != as_float.round()))
        if n == "timestamp":          # t_ns: a finite number of seconds within int64 nanoseconds
            expr = expr | ~(as_float.abs() < MAX_TIME_S).fill_null(False)
        bad.append(expr.alias(n))
    try:
        hit = (lf.with_row_index("_row").filter(pl.any_horizontal(bad))
               .select("_row", *bad).head(1).collect())
    except pl.exceptions.PolarsError:
        hit = None
    if hit is not None and hit.height:
        row = int(hit["_row"][0])
        col = next(n for n in h.names if hit[n][0])
        cells = dict(zip(h.names, lf.slice(row, 1).collect().row(0)))
        line = row + 2
        if all(v is None or not v.strip("\r ") for v in cells.values()):
            return DataError("empty line", file=path, line=line)
        raw = cells[col]
        if raw is None or not raw.strip("\r "):
            err = text.find_field_count_error(path, h.delimiter, len(h.names), 2)
            if err is not None and err.line == line:
                return err
            return DataError("empty cell", file=path, line=line, column=col)
        kind = "an integer" if _dtype_of(spec, col) == pl.Int64 else "a number"
        if col == "timestamp" and text.is_number(raw.strip()):
            return DataError(f"timestamp {raw.strip()!r} is not a time in seconds within +/-{MAX_TIME_S:g} s",
                             file=path, line=line, column=col)
        return DataError(f"not {kind}: {raw.strip()!r}", file=path, line=line, column=col)
    err = text.find_field_count_error(path, h.delimiter, len(h.names), 2)
    if err is not None:
        return err
    detail = str(exc).splitlines()[0] if exc is not None else "unknown reason"
    return DataError(f"cannot parse the file: {detail}", file=path)


FORMAT = Format(NAME, ("robot",), "UR RTDE CSV (official client or SDU ur_rtde)", RtdeOptions,
                read=lambda path, kind, options: read(path, options), looks_like=looks_like, priority=10)
