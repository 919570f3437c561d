"""Laser tracker exports -> the ``tracker`` stream (SMR centre in the tracker frame, m).

Columns, delimiter and unit are configurable (``[devices.tracker.options]``), with presets:

- ``timed`` (format ``tracker-csv``, what ``fusionctl simulate`` writes): ``# `` comment
  lines, then ``Time [s];X [mm];Y [mm];Z [mm]``; a beam dropout is a row with empty X/Y/Z;
- ``points`` (format ``tracker-points``): a plain ``id x y z`` point export (whitespace or
  comma separated, header optional, mm); it has no time column, so ``rate_hz`` (or a
  ``time_column``) must be given.

A unit in the header (``X [mm]``, ``X (mm)`` or a suffix: ``x_mm``, ``x_m``, ``x_um``; for the
time ``time_s``, ``_ms``, ``_us``, ``_ns``) is the declared unit unless ``unit`` is set.
Plausibility: a tracker stands metres from the reflector, so coordinates declared in m
must stay below 50 m; a file in mm declared as m fails here, naming line and column.
"""

from __future__ import annotations

import re
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import polars as pl

from fusionctl.config import build_config, setting
from fusionctl.errors import ConfigError, DataError
from fusionctl.io import text
from fusionctl.io.formats import Format
from fusionctl.io.stream import Stream

FORMATS = ("tracker-csv", "tracker-points")
MAX_RANGE_M = 50.0           # a tracker works within tens of metres; 50 "m" is a 50 mm file mislabelled
MAX_RATE_HZ = 1e5
_SCALE = {"mm": 1e-3, "m": 1.0, "um": 1e-6}
# a column name and its unit: "X [mm]", "X (mm)" or a suffix "x_mm", "time_s" (mm, m, um; s, ms, us, ns)
_NAME = re.compile(r"^\s*([A-Za-z_ ]+?)\s*(?:\[(\w+)\]|\((\w+)\)|_(mm|m|um|s|ms|us|ns))?\s*$")


@dataclass(frozen=True)
class TrackerOptions:
    """Reader options of ``[devices.tracker.options]``."""

    preset: Literal["", "timed", "points"] = setting("",
                                                     doc="'timed' (tracker-csv) or 'points' (tracker-points); "
                                                         "default from the format")
    delimiter: str = setting("", doc="field delimiter (default: sniffed)")
    time_column: str = setting("", doc="time column (default: 'Time ...' of the header)")
    time_unit: Literal["", "s", "ms", "us", "ns"] = setting("", doc="default: from the header, else s")
    x_column: str = setting("", doc="default: the header's X column")
    y_column: str = setting("", doc="default: the header's Y column")
    z_column: str = setting("", doc="default: the header's Z column")
    id_column: str = setting("", doc="point name/number column (points preset: the first)")
    unit: Literal["", "mm", "m", "um"] = setting("", doc="unit of x, y, z (default: from the header, else mm)")
    rate_hz: float | None = setting(None, ge=1e-3, le=MAX_RATE_HZ, unit="Hz",
                                    doc="sample rate, for exports without a time column (t = row / rate)")
    min_rate_hz: float = setting(1.0, gt=0.0, le=MAX_RATE_HZ, unit="Hz",
                                 doc="timed preset: a slower median rate means the time is not in its declared unit")
    min_distance_m: float = setting(0.1, ge=0.0, le=MAX_RANGE_M, unit="m",
                                    doc="the farthest point must be at least this far from the tracker (0: no check)")

    def __post_init__(self) -> None:
        # a check of the value alone, so that run.toml's key is named before any file is read
        if len(self.delimiter.encode()) > 1:
            raise ConfigError(f"a delimiter is one character, got {self.delimiter!r}", key="delimiter")


def looks_like(head: str) -> str | None:
    """'tracker-csv' or 'tracker-points' when the text ``head`` is such an export, else None."""
    for line in head.splitlines():
        if line.startswith("#") or not line.strip():
            continue
        delim = next((c for c in ";,\t" if c in line), None)
        fields = [f.strip() for f in line.split(delim)] if delim else line.split()
        base = [_base(f) for f in fields]
        if "x" in base and "y" in base and "z" in base:
            if any(b.startswith("time") or b == "t" for b in base):
                return "tracker-csv"
            return "tracker-points"
        if len(fields) == 4 and all(text.is_number(f) for f in fields[1:]):
            return "tracker-points"
        return None
    return None


def _base(name: str) -> str:
    m = _NAME.match(name)
    return (m.group(1) if m else name).strip().lower()


def _unit_of(name: str) -> str:
    m = _NAME.match(name)
    return ((m.group(2) or m.group(3) or m.group(4)) if m else "") or ""


def read(path: str | Path, options: dict[str, Any] | None = None, *, format: str = "tracker-csv") -> Stream:
    """Parse a tracker export; x, y, z in m (null during dropouts) on the tracker clock."""
    path = Path(path)
    try:
        opts = build_config(TrackerOptions, options, source=f"[devices.tracker.options] of {path.name}")
    except ConfigError as exc:
        key = "devices.tracker.options" + (f".{exc.key}" if exc.key else "")
        raise ConfigError(exc.message, file=path, key=key) from None
    preset = opts.preset or ("points" if format == "tracker-points" else "timed")
    d = text.read_delimited(path, comment="#", delimiter=opts.delimiter or None,
                            header=None if preset == "points" else True,
                            names=["id", "x", "y", "z"] if preset == "points" else None, numeric=True,
                            text_columns=[opts.id_column] if opts.id_column else (),
                            first_column_text=preset == "points" and not opts.id_column)
    where = dict(file=path, line=d.header_line)
    by_base = {_base(n): n for n in d.names}

    def pick(option: str, base: str, what: str) -> str:
        if option:
            if option not in d.names:
                raise DataError(f"{what} column named in the options is not in the header "
                                f"({', '.join(d.names)})", column=option, **where)
            return option
        if base not in by_base:
            raise DataError(f"no {what} column (header: {', '.join(d.names)}); name it in "
                            f"[devices.tracker.options] {what}_column", **where)
        return by_base[base]

    xyz = [pick(getattr(opts, f"{a}_column"), a, a) for a in "xyz"]
    tcol = opts.time_column or next((n for n in d.names if _base(n) in ("time", "t", "timestamp")), "")
    if tcol and tcol not in d.names:
        raise DataError("time column named in the options is not in the header", column=tcol, **where)
    idcol = opts.id_column or (d.names[0] if preset == "points" and d.names[0] not in xyz + [tcol] else "")
    if not tcol and opts.rate_hz is None:
        raise ConfigError("the export has no time column: set [devices.tracker.options] rate_hz "
                          "(or time_column)", file=path, key="devices.tracker.options.rate_hz")
    declared = {_unit_of(c) for c in xyz} - {""}
    if len(declared) > 1:
        raise DataError(f"x, y, z columns declare different units ({', '.join(sorted(declared))})", **where)
    header_unit = declared.pop() if declared else ""
    if header_unit and header_unit not in _SCALE:
        raise DataError(f"unknown unit '{header_unit}' in the header", column=xyz[0], **where)
    if opts.unit and header_unit and opts.unit != header_unit:
        raise ConfigError(f"the header declares {header_unit} but [devices.tracker.options] unit = "
                          f"'{opts.unit}'", file=path, key="devices.tracker.options.unit")
    unit = opts.unit or header_unit or "mm"

    values = text.cast_columns(d.raw, [c for c in [tcol, *xyz] if c], file=path, first_line=d.first_line)
    if tcol:
        text.check_finite(values, [tcol], file=path, first_line=d.first_line, what="time")
        tunit = opts.time_unit or (_unit_of(tcol) if _unit_of(tcol) in ("s", "ms", "us", "ns") else "") or "s"
        t_ns = text.time_to_ns(values[tcol], tunit, file=path, first_line=d.first_line)
        keep, dropped = text.ordered_rows(t_ns, d.raw, file=path, first_line=d.first_line, column=tcol)
        if preset == "timed":
            text.check_rate(t_ns[keep], min_hz=opts.min_rate_hz, max_hz=MAX_RATE_HZ, device="laser tracker",
                            file=path, column=tcol,
                            hint=f"is {tcol} in {tunit}? set [devices.tracker.options] time_unit")
    else:
        tunit = ""
        t_ns = np.round(np.arange(d.raw.height) * (1e9 / opts.rate_hz)).astype(np.int64)
        keep, dropped = np.ones(d.raw.height, dtype=bool), 0
    p = np.column_stack([values[c].fill_nan(None).to_numpy().astype(float) for c in xyz]) * _SCALE[unit]
    lost = ~np.isfinite(p).all(axis=1)
    _plausible(p, lost, unit, xyz, path, d.first_line, opts.min_distance_m)
    p[lost] = np.nan
    rows = np.flatnonzero(keep)
    cols: dict[str, Any] = {"t_ns": pl.Series("t_ns", t_ns[rows], dtype=pl.Int64)}
    for j, a in enumerate("xyz"):
        cols[a] = pl.Series(a, p[rows, j], dtype=pl.Float64, nan_to_null=True)
    if idcol:
        cols["point_id"] = d.raw[idcol].cast(pl.String).str.strip_chars().gather(rows)
    table = pl.DataFrame(cols)
    gaps, med = text.gap_mask(t_ns[rows], 1.5)
    runs = int(np.sum(np.diff(np.concatenate([[0], lost[rows].astype(np.int8)])) == 1))
    report = {"format": format, "preset": preset, "rows_read": d.raw.height, "rows": table.height,
              "duplicates_dropped": dropped, "unit": unit, "unit_source": "option" if opts.unit else
              ("header" if header_unit else "default"), "time_column": tcol or None, "time_unit": tunit or None,
              "dropouts": int(lost[rows].sum()), "dropout_runs": runs,
              "rate_hz": round(1e9 / med, 6) if med == med and med > 0 else opts.rate_hz}
    return Stream(kind="tracker", source=path, format=format, report=report, table=table,
                  options=asdict(opts))


def _plausible(p: np.ndarray, lost: np.ndarray, unit: str, xyz: list[str], path: Path, first_line: int,
               min_distance_m: float) -> None:
    """DataError when the coordinates are beyond any tracker's reach (a file in mm declared as
    m) or all within ``min_distance_m`` of it (a file in m declared as mm)."""
    big = (np.abs(np.nan_to_num(p)) > MAX_RANGE_M) & ~lost[:, None]
    if big.any():
        row = int(np.argmax(big.any(axis=1)))
        j = int(np.argmax(big[row]))
        hint = ('the file looks like mm: set [devices.tracker.options] unit = "mm"' if unit == "m"
                else "check the unit and the column mapping")
        raise DataError(f"coordinate {p[row, j]:.6g} m is farther than {MAX_RANGE_M:g} m from the tracker; {hint}",
                        file=path, line=first_line + row, column=xyz[j])
    dist = np.linalg.norm(p[~lost], axis=1)
    if min_distance_m > 0 and dist.size and float(dist.max()) < min_distance_m:
        hint = ('the file looks like m: set [devices.tracker.options] unit = "m"' if unit == "mm"
                else "check the unit, or set min_distance_m = 0 for a frame centred on the reflector")
        raise DataError(f"every point is within {1e3 * float(dist.max()):.3g} mm of the tracker, which measures "
                        f"from {min_distance_m:g} m on; {hint}", file=path, column=xyz[0])


CSV_FORMAT = Format("tracker-csv", ("tracker",), "laser tracker timed CSV (Time;X;Y;Z)", TrackerOptions,
                    read=lambda path, kind, options: read(path, options, format="tracker-csv"),
                    looks_like=lambda head: looks_like(head) == "tracker-csv", priority=40)
POINTS_FORMAT = Format("tracker-points", ("tracker",), "laser tracker point export (id x y z)", TrackerOptions,
                       read=lambda path, kind, options: read(path, options, format="tracker-points"),
                       looks_like=lambda head: looks_like(head) == "tracker-points", priority=41)
