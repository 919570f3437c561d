"""The uniform-grid views of aligned streams (``aligned/resampled_<rate>hz.parquet``).

``resample_views(aligned, rate_hz)`` turns the aligned tables into arrays, resamples every
column with the method fit for what it holds (fusionctl.core.resample documents the methods
and the gap rule) and builds the view table; ``resample_methods`` lists the methods.
``write_view`` writes one view file a few columns at a time (memory).

Views are made on request (docs/ingest.md "Resampled views"): ``write_aligned_view`` makes
one from a run's aligned/ folder (what ``ingest --view``, ``align --view`` and ``fusionctl
views`` call), ``cached_view`` returns one, made and cached on first use. A view records the
SHA-256 of the aligned tables it was made from (``aligned_sha256``); one whose record does
not match the tables now in aligned/ is stale and is made again, never served.
"""

from __future__ import annotations

import errno
import re
import shutil
import tempfile
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq

from fusionctl.core.resample import (
    GAP_FACTOR, METHODS, ROTVEC_COLUMN, antialias_taps, column_method, coverage, interp_antialias, interp_cubic,
    median_period, rotvec_slerp, segment_bounds, uniform_grid_ns,
)
from fusionctl.config import config_hash
from fusionctl.core.memory import release_free_memory
from fusionctl.errors import ConfigError, DataError
from fusionctl.io.digest import file_sha256
from fusionctl.io.parquet import read_metadata, read_table, write_batches
from fusionctl.plugin import view_name, view_rate
from fusionctl.rundir import DEVICE_NAMES

TIME_COLUMNS = ("t_ns", "t_device_ns")
VIEW_GROUP_COLUMNS = 6           # columns resampled per call: one vector field (memory ~ rows x this)
VIEW_ROW_GROUP = 1 << 16         # rows per row group when the resampled pieces are joined
MAX_VIEW_RATE_HZ = 10_000.0      # the fastest clock of any device (Xsens SampleTimeFine ticks)
# a cache that cannot be written (the run folder is read-only): the view is still returned
_CANNOT_CACHE = (errno.EACCES, errno.EPERM, errno.EROFS)


def table_column_method(name: str, dtype: pl.DataType) -> str:
    """The default resampling method of a table column (``core.resample.column_method``)."""
    return column_method(name, dtype.is_float())


def _valid_mask(series: pl.Series) -> np.ndarray:
    valid = series.is_not_null().to_numpy()
    if series.dtype.is_float():
        valid &= np.isfinite(series.fill_null(0.0).to_numpy())
    return valid


def _signal_columns(df: pl.DataFrame) -> list[str]:
    return [c for c in df.columns if c not in TIME_COLUMNS]


def resample_methods(aligned: Mapping[str, pl.DataFrame], rate_hz: float,
                     methods: Mapping[str, str] | None = None) -> dict[str, str]:
    """The method used for every output column ``<stream>.<col>`` at ``rate_hz`` (for metadata).

    ``antialias`` columns of a stream sampled no faster than ``rate_hz`` are reported as
    ``interp`` (no filter is needed when the grid is at least as fine as the stream).
    """
    out: dict[str, str] = {}
    for stream, df in aligned.items():
        t = np.sort(df["t_ns"].to_numpy())
        period = median_period(t)
        fs = 1e9 / period if period > 0 else 0.0
        for col in _signal_columns(df):
            key = f"{stream}.{col}"
            m = (methods or {}).get(key) or table_column_method(col, df.schema[col])
            if m == "antialias" and (fs <= 0 or rate_hz >= fs):
                m = "interp"
            out[key] = m
    return out


def _check_methods(methods: Mapping[str, str] | None) -> None:
    for key, m in (methods or {}).items():
        if m not in METHODS:
            raise ValueError(f"unknown resampling method '{m}' for '{key}'; valid: {', '.join(METHODS)}")


def _resample_stream(stream: str, df: pl.DataFrame, grid: np.ndarray, rate_hz: float,
                     methods: Mapping[str, str]) -> dict[str, pl.Series]:
    t_ns = df["t_ns"].to_numpy().astype(np.int64)
    if not bool(np.all(t_ns[1:] > t_ns[:-1])):   # sorting copies every column: only when needed
        df = df.sort("t_ns").unique(subset="t_ns", keep="first", maintain_order=True)
        t_ns = df["t_ns"].to_numpy().astype(np.int64)
    t0 = int(grid[0]) if grid.size else 0
    ts = (t_ns - t0) * 1e-9
    tg = (grid - t0) * 1e-9
    cols = _signal_columns(df)
    valid = {c: _valid_mask(df[c]) for c in cols}
    # the stream is present where every column that has any data has data
    informative = [c for c in cols if valid[c].any()]
    row_ok = np.ones(t_ns.size, dtype=bool)
    for c in informative:
        row_ok &= valid[c]
    t_ok = ts[row_ok]
    period = median_period(t_ok)
    max_gap = GAP_FACTOR * period if period > 0 else 0.0
    stream_cov, _ = coverage(t_ok, tg, max_gap)
    fs = 1.0 / period if period > 0 else 0.0
    taps = antialias_taps(fs, rate_hz) if fs > 0 else None

    out: dict[str, pl.Series] = {}
    done_rotvec: set[str] = set()
    last_v, cached = None, None
    for c in cols:
        key = f"{stream}.{c}"
        dtype = df.schema[c]
        method = methods.get(key) or table_column_method(c, dtype)
        v = valid[c]
        if last_v is None or not np.array_equal(v, last_v):   # columns valid in the same rows share these
            tc = ts[v]
            cached = (tc, *coverage(tc, tg, max_gap), segment_bounds(tc, max_gap))
            last_v = v
        tc, cov, idx, segs = cached
        cov = cov.copy()
        if c in informative:
            cov &= stream_cov
        if method == "previous":
            vals = df[c].filter(pl.Series(v))
            take = np.where(cov, np.clip(idx, 0, max(tc.size - 1, 0)), 0)
            series = vals.gather(take) if tc.size else pl.Series(c, [None] * tg.size, dtype=dtype)
            out[key] = series.alias(key).scatter(np.flatnonzero(~cov), None) if (~cov).any() else series.alias(key)
            continue
        if not dtype.is_float():
            raise ValueError(f"method '{method}' needs a float column, '{key}' is {dtype}")
        y = df[c].fill_null(np.nan).to_numpy().astype(float)[v]
        res = np.full(tg.size, np.nan)
        if method == "rotvec":
            m = ROTVEC_COLUMN.match(c)
            if m is not None and c not in done_rotvec:
                names = [f"{m.group(1)}_TCP_pose_{k}" for k in (3, 4, 5)]
                if all(n in df.columns for n in names):
                    ok = valid[names[0]] & valid[names[1]] & valid[names[2]]
                    trv = ts[ok]
                    cov3, _ = coverage(trv, tg, max_gap)
                    cov3 &= stream_cov
                    rv = df.select(names).to_numpy().astype(float)[ok]
                    res3 = rotvec_slerp(trv, rv, tg, cov3, segment_bounds(trv, max_gap))
                    for k, n in enumerate(names):
                        out[f"{stream}.{n}"] = pl.Series(f"{stream}.{n}", res3[:, k]).fill_nan(None)
                        done_rotvec.add(n)
                    continue
            if c in done_rotvec:
                continue
            method = "interp"  # a lone rotation-vector component: treat as an angle
        if method == "interp":
            interp_cubic(tc, y, tg, cov, segs, res)
        elif method == "antialias":
            interp_antialias(tc, y, tg, cov, segs, taps, res)
        else:
            raise ValueError(f"unknown resampling method '{method}' for '{key}'")
        out[key] = pl.Series(key, res).fill_nan(None)
    out[f"{stream}.gap"] = pl.Series(f"{stream}.gap", ~stream_cov)
    # keep the input's column order (rotvec triples may have been filled out of order)
    order = [f"{stream}.{c}" for c in cols] + [f"{stream}.gap"]
    return {k: out[k] for k in order}


def resample_views(aligned: dict[str, pl.DataFrame], rate_hz: float, *,
                   methods: Mapping[str, str] | None = None) -> pl.DataFrame:
    """Uniform grid on the reference clock over the robot stream's span; columns '<stream>.<col>' for the signal
    columns of each stream, null inside gaps, '<stream>.gap' bool; positions/angles interpolated, signals anti-alias
    filtered before downsampling, nothing interpolated across gaps (a gap = spacing > 1.5x the stream's median period).

    ``aligned`` maps stream names to tables with ``t_ns`` on the reference clock (``t_device_ns``
    is dropped); ``robot`` is required. ``methods`` overrides the method of a '<stream>.<col>'.
    """
    if "robot" not in aligned:
        raise ValueError("resample_views needs the 'robot' stream: its span defines the grid")
    if not rate_hz > 0 or not np.isfinite(rate_hz):
        raise ValueError(f"rate must be a positive number of Hz, got {rate_hz}")
    _check_methods(methods)
    robot_t = aligned["robot"]["t_ns"]
    if robot_t.len() == 0:
        raise ValueError("the robot stream is empty")
    grid = uniform_grid_ns(int(robot_t.min()), int(robot_t.max()), rate_hz)
    columns: dict[str, pl.Series] = {"t_ns": pl.Series("t_ns", grid, dtype=pl.Int64)}
    for stream in sorted(aligned, key=lambda s: (s != "robot", s)):
        df = aligned[stream]
        if df.height == 0:
            columns[f"{stream}.gap"] = pl.Series(f"{stream}.gap", np.ones(grid.size, dtype=bool))
            continue
        columns.update(_resample_stream(stream, df, grid, float(rate_hz), dict(methods or {})))
    return pl.DataFrame(columns)


def column_groups(columns: list[str], size: int) -> list[list[str]]:
    """Robot columns in groups of about ``size``, a vector field (name_0..5) never split."""
    groups: list[list[str]] = [[]]
    family = None
    for c in columns:
        fam = re.sub(r"_\d+$", "", c)
        if len(groups[-1]) >= size and fam != family:
            groups.append([])
        groups[-1].append(c)
        family = fam
    return [g for g in groups if g]


def _row_valid(lf: pl.LazyFrame, columns: list[str]) -> np.ndarray | None:
    """Rows where every column that has any data has data (what resample_views calls the
    stream being present), over all of a stream's columns; None when every row is."""
    schema = lf.collect_schema()

    def ok(c: str) -> pl.Expr:
        e = pl.col(c).is_not_null()
        return e & pl.col(c).is_finite().fill_null(False) if schema[c].is_float() else e

    if not columns:
        return None
    anyv = lf.select([ok(c).any().alias(c) for c in columns]).collect().row(0)
    informative = [c for c, a in zip(columns, anyv) if a]
    if not informative:
        return None
    valid = lf.select(pl.all_horizontal([ok(c) for c in informative])).collect().to_series().to_numpy()
    return None if valid.all() else valid


def write_view(robot_path: Path, others: dict[str, pl.DataFrame], rate: float, dest: Path,
                metadata: dict) -> None:
    """aligned/resampled_<rate>hz.parquet, resampled a few columns of one stream at a time
    (memory). Each call sees the robot's full time span (the grid) and, through a helper
    column, the stream's full row validity, so the pieces equal the one-call result; they are
    joined on disk. The metadata gets ``methods``: the resampling method of every column."""
    helper = "_row_valid"
    grid = pl.read_parquet(robot_path, columns=["t_ns"])
    sources = {"robot": pl.scan_parquet(robot_path), **{n: df.lazy() for n, df in others.items()}}
    order = sorted(sources, key=lambda s: (s != "robot", s))      # as resample_views orders them
    methods: dict[str, str] = {}
    parts: list[Path] = []
    columns: list[str] = ["t_ns"]
    tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{dest.stem}.parts.", dir=dest.parent))   # unique: views made at once
    try:
        for stream in order:
            lf = sources[stream]
            cols = [c for c in lf.collect_schema().names() if c not in TIME_COLUMNS]
            valid = _row_valid(lf, cols)
            for i, group in enumerate(column_groups(cols, VIEW_GROUP_COLUMNS) or [[]]):
                frame = lf.select("t_ns", *group).collect()
                if valid is not None:
                    frame = frame.with_columns(pl.Series(helper, np.where(valid, 1.0, np.nan)))
                streams = {"robot": frame} if stream == "robot" else {"robot": grid, stream: frame}
                view = resample_views(streams, rate)
                methods.update({k: m for k, m in resample_methods({stream: frame}, rate).items()
                                if k != f"{stream}.{helper}"})
                keep = [f"{stream}.{c}" for c in group] + ([f"{stream}.gap"] if i == 0 else [])
                if not parts:
                    keep = ["t_ns", *keep]
                parts.append(tmp / f"{len(parts)}.parquet")
                pq.write_table(view.select(keep).to_arrow(), parts[-1], row_group_size=VIEW_ROW_GROUP,
                               compression="none", write_statistics=False)
                columns += [c for c in keep if c != "t_ns"]
                del frame, view
                release_free_memory()
        ordered = ["t_ns"]
        for stream in order:        # each stream's columns in order, then its gap flag
            ordered += [c for c in columns if c.startswith(f"{stream}.") and c != f"{stream}.gap"]
            ordered.append(f"{stream}.gap")
        files = [pq.ParquetFile(p) for p in parts]

        def joined():     # row group by row group: the memory of one group of every part
            for i in range(files[0].num_row_groups):
                pieces = [f.read_row_group(i) for f in files]
                cols = {n: c for t in pieces for n, c in zip(t.column_names, t.columns)}
                yield pa.table({n: cols[n] for n in ordered})

        write_batches(joined(), dest, schema="resampled",
                      metadata={**metadata, "methods": dict(sorted(methods.items()))})
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


# --- views made on request ----------------------------------------------------------------------

def check_rates(rates: Iterable[Any], *, key: str = "rate") -> tuple[float, ...]:
    """Resampling rates in Hz, each a positive number up to MAX_VIEW_RATE_HZ: sorted, without
    repeats. ConfigError (exit 2) naming ``key`` otherwise."""
    out: list[float] = []
    for r in rates:
        if isinstance(r, bool) or not isinstance(r, (int, float)) or not np.isfinite(r) or r <= 0:
            raise ConfigError(f"a resampling rate must be a positive number of Hz, got {r!r}", key=key)
        if r > MAX_VIEW_RATE_HZ:
            raise ConfigError(f"a resampling rate of {r:g} Hz is above {MAX_VIEW_RATE_HZ:g} Hz, faster than any "
                              "device of a run records (a view is rows = duration x rate)", key=key)
        if float(r) not in out:
            out.append(float(r))
    return tuple(sorted(out))


def view_rate_of(name: str) -> float | None:
    """The rate of the view ``name`` (``resampled_<rate>hz``) when a run can make it (a rate
    ``check_rates`` accepts, spelled as ``view_name`` spells it); None otherwise."""
    rate = view_rate(name)
    return rate if rate is not None and 0 < rate <= MAX_VIEW_RATE_HZ else None


def aligned_files(folder: Path) -> dict[str, Path]:
    """The aligned stream tables of an aligned/ folder (device name -> file), views left out."""
    return {n: folder / f"{n}.parquet" for n in DEVICE_NAMES if (folder / f"{n}.parquet").is_file()}


def aligned_sha256(folder: Path) -> dict[str, str]:
    """SHA-256 of each aligned stream table of ``folder`` (``<name>.parquet`` -> hex): what a view
    made from them records, and what tells a stale view."""
    return {p.name: file_sha256(p) for p in aligned_files(folder).values()}


def write_aligned_view(folder: Path, rate: float, dest: Path | None = None, *,
                       digest: Mapping[str, str] | None = None) -> Path:
    """Resample the aligned streams of ``folder`` at ``rate`` Hz into ``dest`` (default
    ``folder/resampled_<rate>hz.parquet``), atomically. The metadata holds the rate, the raw
    files' SHA-256 (``source_sha256``, from the aligned tables) and ``aligned_sha256``
    (``digest``, computed when not given). DataError naming the file when there is no robot table."""
    rate = check_rates([rate])[0]
    files = aligned_files(folder)
    if "robot" not in files:
        raise DataError("no aligned robot table: run `fusionctl ingest` (or `fusionctl align`) first",
                        file=folder / "robot.parquet")
    digest = dict(digest) if digest is not None else aligned_sha256(folder)
    sources: dict[str, str] = {}
    for name in sorted(files):
        sources.update(read_metadata(files[name]).get("source_sha256") or {})
    others = {n: read_table(p)[0] for n, p in files.items() if n != "robot"}
    dest = dest if dest is not None else folder / f"{view_name(rate)}.parquet"
    write_view(files["robot"], others, rate, dest, metadata={
        "rate_hz": rate, "source_sha256": sources, "aligned_sha256": digest,
        "config_hash": config_hash({"rate_hz": rate, "aligned_sha256": digest})})
    return dest


def cached_view(folder: Path, rate: float, *,
                warn: Callable[[str], None] | None) -> tuple[pl.DataFrame, dict[str, Any]]:
    """The view of ``folder``'s aligned streams at ``rate`` Hz and its metadata: read from
    ``folder/resampled_<rate>hz.parquet`` when that was made from the tables now in ``folder``,
    else made and written there (``write_aligned_view``). A folder that cannot be written gets
    the view all the same, made in a temporary folder, and ``warn`` is told it was not cached
    (``warn=None``: the OSError is raised instead)."""
    rate = check_rates([rate])[0]
    dest = folder / f"{view_name(rate)}.parquet"
    digest = aligned_sha256(folder)
    if dest.is_file():
        try:
            meta = read_metadata(dest)
        except (OSError, ValueError):   # not a readable Parquet file (e.g. cut short): made again
            meta = {}
        if meta.get("aligned_sha256") == digest and meta.get("rate_hz") == rate:
            return read_table(dest)
    try:
        write_aligned_view(folder, rate, dest, digest=digest)
        view = read_table(dest)
    except OSError as exc:
        if warn is None or exc.errno not in _CANNOT_CACHE:
            raise
        warn(f"could not cache {dest} ({exc.strerror}); the view was made for this run only")
        with tempfile.TemporaryDirectory(prefix="fusionctl-view-") as tmp:
            view = read_table(write_aligned_view(folder, rate, Path(tmp) / dest.name, digest=digest))
    if aligned_sha256(folder) != digest:
        raise DataError("aligned/ was rewritten (ingest or align) while the view was made; run again", file=dest)
    return view
