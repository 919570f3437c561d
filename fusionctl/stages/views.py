"""The uniform-grid views of aligned streams (``aligned/resampled_<rate>hz.parquet``).

``resample_views(aligned, rate_hz)`` turns the aligned tables into arrays, resamples every
column with the method fit for what it holds (fusionctl.core.resample documents the methods
and the gap rule) and builds the view table; ``resample_methods`` lists the methods. No
file I/O (fusionctl.stages.ingest writes the views).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import polars as pl

from fusionctl.core.resample import (
    GAP_FACTOR, METHODS, ROTVEC_COLUMN, antialias_taps, column_method, coverage, interp_antialias, interp_cubic,
    median_period, rotvec_slerp, segment_bounds, uniform_grid_ns,
)

TIME_COLUMNS = ("t_ns", "t_device_ns")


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
