"""Optical speed sensor DAQ logs -> the ``optical`` stream.

The SICK Speetec 1D reports the distance travelled along its axis since it was
initialised; the DAQ logs it with its own clock. The file (as ``fusionctl simulate``
writes it, docs/architecture.md) is ``# `` comment lines, then a header such as
``time_s,distance1_um,distance2_um`` and one row per sample. Column names and units are
taken from the header (``time_s|time_ms|time_us|time_ns``, ``distance<k>_<um|mm|m>``) or
from the options.

Velocity along sensor k's axis is the time derivative of distance_k by central
differences on the DAQ clock (``numpy.gradient``: the second-order three-point formula,
exact for unequal spacing up to a parabola), one-sided at the ends of each run of samples.
Runs are split at gaps (an interval longer than ``gap_factor`` median intervals), so no
difference spans a gap; a sample alone between two gaps has a null velocity.
Noise: with distance quantised to q (1 um) and spacing dt, the central difference has
sigma_v = (q / sqrt(12)) / (sqrt(2) dt), 0.1 mm/s at 490 Hz, and attenuates a signal of
frequency f by sin(2 pi f dt) / (2 pi f dt) (0.9997 at 10 Hz).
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

NAME = "optical-daq"
MAX_RATE_HZ = 1e6
MAX_DISTANCE_M = 1e6         # 1000 km: a day at the sensor's top speed of 10 m/s is 864 km
_UNITS = {"um": 1e-6, "µm": 1e-6, "mm": 1e-3, "m": 1.0, "nm": 1e-9}
_TIME = re.compile(r"^(?:time|t)(?:_(s|ms|us|ns)|\s*\[(s|ms|us|ns)\])?$", re.I)
_DIST = re.compile(r"^(?:distance|dist|d)_?(\d+)(?:_(um|µm|mm|m|nm)|\s*\[(um|µm|mm|m|nm)\])?$", re.I)


@dataclass(frozen=True)
class OpticalOptions:
    """Reader options of ``[devices.optical.options]`` for format ``optical-daq``."""

    time_column: str = setting("", doc="time column (default: found from the header)")
    time_unit: Literal["", "s", "ms", "us", "ns"] = setting("",
                                                            doc="unit of the time column (default: from its name, "
                                                                "else s)")
    distance_columns: tuple[str, ...] = setting((),
                                                doc="distance columns of sensors 1, 2, ... (default: "
                                                    "distance<k>_<unit> from the header)")
    distance_unit: Literal["", "um", "mm", "m", "nm"] = setting("",
                                                                doc="unit of the distance columns (default: from "
                                                                    "their names)")
    gap_factor: float = setting(1.5, gt=1.0, unit="1",
                                doc="an interval longer than this many median intervals is a gap")
    min_rate_hz: float = setting(1.0, gt=0.0, le=MAX_RATE_HZ, unit="Hz",
                                 doc="a slower median rate means the time column is not in its declared unit")


def looks_like(head: str) -> bool:
    """Whether the text ``head`` is a DAQ log with a time and distance columns."""
    for line in head.splitlines():
        if line.startswith("#") or not line.strip():
            continue
        names = [n.strip() for n in re.split(r"[,;\t]", line)]
        return bool(names) and bool(_TIME.match(names[0])) and any(_DIST.match(n) for n in names[1:])
    return False


def read(path: str | Path, options: dict[str, Any] | None = None) -> Stream:
    """Parse a DAQ log; distances in m and velocities in m/s on the DAQ clock."""
    path = Path(path)
    opts = build_config(OpticalOptions, options, source=f"[devices.optical.options] of {path.name}")
    d = text.read_delimited(path, comment="#", header=True, numeric=True)
    where = dict(file=path, line=d.header_line)
    tcol = opts.time_column or next((n for n in d.names if _TIME.match(n)), None)
    if tcol is None or tcol not in d.names:
        raise DataError(f"no time column (looked for {opts.time_column or 'time_s'}; header has "
                        f"{', '.join(d.names)})", **where)
    m = _TIME.match(tcol)
    tunit = opts.time_unit or (m and (m.group(1) or m.group(2))) or "s"
    if opts.distance_columns:
        dcols = list(opts.distance_columns)
        for c in dcols:
            if c not in d.names:
                raise DataError("distance column named in the options is not in the header", column=c, **where)
    else:
        found = sorted(((int(mm.group(1)), n) for n in d.names if (mm := _DIST.match(n))))
        dcols = [n for _, n in found]
        if [k for k, _ in found] != list(range(1, len(found) + 1)):
            raise DataError(f"distance columns must be numbered 1..n, found {', '.join(dcols) or 'none'}", **where)
    if len(dcols) < 2:
        raise DataError(f"expected the distance columns of two sensors, found {len(dcols)}", **where)
    if len(dcols) > 2:
        raise ConfigError(f"{len(dcols)} distance columns, but schemas/optical.toml has two sensors; "
                          "name the two in [devices.optical.options] distance_columns", file=path)
    units = []
    for c in dcols:
        mm = _DIST.match(c)
        u = opts.distance_unit or (mm and (mm.group(2) or mm.group(3))) or ""
        if not u:
            raise DataError('no unit in the column name: set [devices.optical.options] distance_unit',
                            column=c, **where)
        units.append(u)

    values = text.cast_columns(d.raw, [tcol, *dcols], file=path, first_line=d.first_line)
    text.check_finite(values, [tcol, *dcols], file=path, first_line=d.first_line)
    if not opts.distance_unit:
        _whole_micrometres(values, [c for c, u in zip(dcols, units) if u in ("um", "µm")], path, d.first_line)
    t_ns = text.time_to_ns(values[tcol], tunit, file=path, first_line=d.first_line)
    keep, dropped = text.ordered_rows(t_ns, d.raw, file=path, first_line=d.first_line, column=tcol)
    t_ns = t_ns[keep]
    text.check_rate(t_ns, min_hz=opts.min_rate_hz, max_hz=MAX_RATE_HZ, device="speed sensor DAQ", file=path,
                    column=tcol, hint=f"is {tcol} in {tunit}? set [devices.optical.options] time_unit")
    gaps, med = text.gap_mask(t_ns, opts.gap_factor)
    cols: dict[str, Any] = {"t_ns": pl.Series("t_ns", t_ns, dtype=pl.Int64)}
    dist = [values[c].to_numpy()[keep] * _UNITS[u] for c, u in zip(dcols, units)]
    for c, x in zip(dcols, dist):
        beyond = np.flatnonzero(~(np.abs(x) <= MAX_DISTANCE_M))
        if beyond.size:
            i = int(np.flatnonzero(keep)[beyond[0]])
            raise DataError(f"distance {x[beyond[0]]:.6g} m is beyond +/-{MAX_DISTANCE_M:g} m, farther than a "
                            "speed sensor travels in a recording", file=path, line=d.first_line + i, column=c)
    for k, x in enumerate(dist, start=1):
        cols[f"distance_{k}"] = x
    for k, x in enumerate(dist, start=1):
        cols[f"velocity_{k}"] = pl.Series(f"velocity_{k}", central_velocity(t_ns, x, gaps),
                                          dtype=pl.Float64, nan_to_null=True)
    table = pl.DataFrame(cols)
    report = {"format": NAME, "rows_read": d.raw.height, "rows": table.height, "duplicates_dropped": dropped,
              "time_column": tcol, "time_unit": tunit, "distance_columns": dcols, "distance_units": units,
              "rate_hz": round(1e9 / med, 6) if med == med and med > 0 else None,
              "gaps": int(gaps.sum()), "velocity_method": "central differences (numpy.gradient), split at gaps",
              "velocity_null": int(table["velocity_1"].null_count())}
    return Stream(kind="optical", source=path, format=NAME, report=report, table=table, options=asdict(opts))


def _whole_micrometres(values: pl.DataFrame, columns: list[str], path: Path, first_line: int) -> None:
    """The DAQ counts whole micrometres: a fraction under a µm header means the column is in
    another unit (mm, say); an explicit ``distance_unit`` option skips this check."""
    for c in columns:
        x = values[c].to_numpy()
        frac = np.abs(x - np.round(x)) > 1e-9
        if frac.any():
            i = int(np.argmax(frac))
            raise DataError(f"fractional micrometres ({x[i]!r}) under a µm header: the DAQ counts whole µm, so "
                            "the column is in another unit; set [devices.optical.options] distance_unit",
                            file=path, line=first_line + i, column=c)


def central_velocity(t_ns: np.ndarray, x: np.ndarray, gaps: np.ndarray) -> np.ndarray:
    """d x / d t [m/s] per sample, by runs between gaps; NaN for a sample with no neighbour."""
    v = np.full(x.shape, np.nan)
    t = (t_ns - t_ns[0]) * 1e-9 if t_ns.size else t_ns.astype(float)
    bounds = np.concatenate([[0], np.flatnonzero(gaps) + 1, [x.size]])
    for a, b in zip(bounds[:-1], bounds[1:]):
        if b - a >= 2:
            v[a:b] = np.gradient(x[a:b], t[a:b])
    return v


FORMAT = Format(NAME, ("optical",), "optical speed sensor DAQ log (time, distance per sensor)", OpticalOptions,
                read=lambda path, kind, options: read(path, options), looks_like=looks_like, priority=30)
