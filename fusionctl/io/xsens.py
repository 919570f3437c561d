"""Xsens MT Manager text exports -> the ``imu`` stream.

Handles the MT Manager 4.x header (``// Start Time``, ``// Update Rate: 100.0Hz``, ...) and
the 2022 one (``// General information:`` ... with no rate line); tab, comma, semicolon
(with decimal comma) or space delimiters; ``NaN`` or empty fields; a column exported but
left empty is treated as not exported.

Time (IMU clock): ``SampleTimeFine`` (10 kHz ticks, uint32) when exported, unwrapped, as
t = ticks x 100 us; otherwise ``PacketCounter`` (uint16), unwrapped, as t = counter / rate.
The rate comes from the ``rate_hz`` option, else the header, else SampleTimeFine, else the
MTi-30 default of 100 Hz (reported as assumed). Counter wraps, missing packets and
duplicated packets (dropped) are counted in the report, never hidden.
"""

from __future__ import annotations

import re
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import polars as pl

from fusionctl.config import build_config, setting
from fusionctl.errors import DataError
from fusionctl.io import text
from fusionctl.io.formats import Format
from fusionctl.io.stream import Stream

NAME = "xsens"
TICK_NS = 100_000               # SampleTimeFine counts 10 kHz ticks
PC_MOD = 1 << 16                # PacketCounter is uint16
STF_MOD = 1 << 32               # SampleTimeFine is uint32
ASSUMED_RATE_HZ = 100.0         # MTi-30 output rate of Walderich et al. 2024
MAX_RATE_HZ = 10_000.0          # SampleTimeFine's tick rate: no Xsens output is faster
RESET_LOW = 256                 # PacketCounter restarting lands below this ...
RESET_FAR = 4096                # ... from further than this below the wrap at 65536
_G = 9.80665
_ACC_UNITS = {"m/s^2": 1.0, "g": _G, "mg": _G * 1e-3}     # factor to m/s^2

# |value| in SI units beyond any Xsens sensor's range (MTi: 16-20 g, 35 rad/s; unit quaternion
# and rotation matrix entries; Euler angles in rad; the magnetometer in arbitrary units ~1)
BOUNDS = {"acc": 2000.0, "free_acc": 2000.0, "gyr": 200.0, "mag": 1000.0, "quat": 1.5, "mat": 1.5,
          "euler": 4 * np.pi}
_VECTORS = {"Acc": "acc", "Gyr": "gyr", "Mag": "mag", "FreeAcc": "free_acc"}
_QUAT = {"Quat_q0": "quat_w", "Quat_q1": "quat_x", "Quat_q2": "quat_y", "Quat_q3": "quat_z"}
_EULER = {"Roll": "euler_roll", "Pitch": "euler_pitch", "Yaw": "euler_yaw"}
_ORDER = ("packet_counter", "sample_time_fine", "acc", "gyr", "free_acc", "mag", "quat", "mat", "euler")
_RATE = re.compile(r"(?:Update|Output|Sample)\s*Rate\s*:\s*(\S*?)\s*Hz", re.I)
_DEVICE = re.compile(r"DeviceId\s*:\s*([0-9A-Fa-f]{8})")


@dataclass(frozen=True)
class XsensOptions:
    """Reader options of ``[devices.imu.options]`` for format ``xsens``."""

    rate_hz: float | None = setting(None, gt=0.0, le=MAX_RATE_HZ, unit="Hz",
                                    doc="output rate; overrides the header (needed when neither the header "
                                        "nor SampleTimeFine gives it)")
    acc_unit: Literal["m/s^2", "g", "mg"] = setting("m/s^2", doc="unit of Acc_* and FreeAcc_* as exported")
    gyr_unit: Literal["rad/s", "deg/s"] = setting("rad/s", doc="unit of Gyr_* as exported")


def column_name(xsens: str) -> str | None:
    """Our column for an Xsens export column, or None when fusionctl does not keep it."""
    if xsens == "PacketCounter":
        return "packet_counter"
    if xsens == "SampleTimeFine":
        return "sample_time_fine"
    m = re.fullmatch(r"(Acc|Gyr|Mag|FreeAcc)_([XYZ])", xsens)
    if m:
        return f"{_VECTORS[m.group(1)]}_{m.group(2).lower()}"
    m = re.fullmatch(r"Mat\[([123])\]\[([123])\]", xsens)
    if m:
        return f"mat_{m.group(1)}{m.group(2)}"
    return _QUAT.get(xsens) or _EULER.get(xsens)


def looks_like(head: str) -> bool:
    """Whether the text ``head`` of a file is an Xsens export."""
    for line in head.splitlines():
        if line.startswith("//") or not line.strip():
            continue
        return "PacketCounter" in line or "SampleTimeFine" in line or bool(re.search(r"\bAcc_X\b", line))
    return False


@dataclass(frozen=True)
class Header:
    header_line: int            # 1-based line of the column names
    names: tuple[str, ...]
    delimiter: str
    decimal_comma: bool
    rate_hz: float | None
    device_id: str | None
    style: str                  # "mt4" | "mt2022"
    rate_error: DataError | None = None    # an update-rate line that is not a rate (unless rate_hz is set)


def read_header(path: Path) -> Header:
    head = text.read_head(path)
    lines = text.head_lines(text.decode_text(path, head), complete=len(head) < text.HEAD_BYTES)
    comments = []
    for i, line in enumerate(lines):
        if line.startswith("//") or not line.strip():
            comments.append(line)
            continue
        header_line = i + 1
        break
    else:
        raise DataError("no column header after the '//' lines: not an Xsens export, or header only",
                        file=path, line=len(lines) + 1)
    header = lines[header_line - 1]
    delimiter = text.sniff_delimiter(header)
    names = tuple(n.strip() for n in header.split(delimiter))
    if "PacketCounter" not in names and "SampleTimeFine" not in names:
        raise DataError("neither PacketCounter nor SampleTimeFine in the column header: not an Xsens "
                        "export, or exported without a time base", file=path, line=header_line)
    sample = "\n".join(lines[header_line:header_line + 20])
    decimal_comma = delimiter == ";" and bool(re.search(r"\d,\d", sample))
    joined = "\n".join(comments)
    rate_hz, rate_error = None, None
    for i, line in enumerate(comments):
        rate = _RATE.search(line)
        if rate:
            try:
                rate_hz = float(rate.group(1))
            except ValueError:
                rate_hz = None
            if rate_hz is None or not 0 < rate_hz <= MAX_RATE_HZ:
                rate_hz = None
                rate_error = DataError(f"the header's update rate {rate.group(1)!r} Hz is not a rate; fix the line "
                                       "or set [devices.imu.options] rate_hz", file=path, line=i + 1)
            break
    dev = _DEVICE.search(joined) or re.search(r"_([0-9A-F]{8})\.txt$", path.name) \
        or re.search(r"MT_([0-9A-F]{8})-\d{3}", path.name)
    return Header(header_line=header_line, names=names, delimiter=delimiter, decimal_comma=decimal_comma,
                  rate_hz=rate_hz, rate_error=rate_error,
                  device_id=dev.group(1).upper() if dev else None,
                  style="mt2022" if "General information" in joined else "mt4")


def unwrap(x: np.ndarray, modulus: int) -> tuple[np.ndarray, np.ndarray]:
    """Unwrapped counter values and the steps between them (both int64). A step is the
    difference modulo ``modulus``: a wrap from 65535 to 0 is a step of 1."""
    x = x.astype(np.int64)
    steps = np.mod(np.diff(x), modulus)
    return np.concatenate([[x[0]], x[0] + np.cumsum(steps)]), steps


def read(path: str | Path, options: dict[str, Any] | None = None) -> Stream:
    """Parse and check an Xsens export; the ``imu`` stream in SI units on the IMU clock."""
    path = Path(path)
    opts = build_config(XsensOptions, options, source=f"[devices.imu.options] of {path.name}")
    h = read_header(path)
    if h.rate_error is not None and opts.rate_hz is None:
        raise h.rate_error
    d = text.read_delimited(path, comment="//", delimiter=h.delimiter, header=True, collapse_spaces=False)
    raw, first_line = d.raw, d.first_line

    mapping = {n: column_name(n) for n in h.names}
    kept = {n: c for n, c in mapping.items() if c is not None}
    values = text.cast_columns(raw, list(kept), file=path, first_line=first_line,
                               decimal_comma=h.decimal_comma)
    # a column exported but never filled (empty or NaN throughout) is as good as not exported
    not_exported = [n for n in kept if values[n].fill_nan(None).null_count() == values.height]
    for n in not_exported:
        kept.pop(n)
    report: dict[str, Any] = {"format": NAME, "style": h.style, "device_id": h.device_id,
                              "rows_read": raw.height, "delimiter": h.delimiter,
                              "columns_dropped": sorted(n for n, c in mapping.items() if c is None),
                              "columns_not_exported": not_exported}
    measured = [n for n, c in kept.items() if c not in ("packet_counter", "sample_time_fine")]
    text.check_finite(values, list(kept), file=path, first_line=first_line)
    if not measured:
        raise DataError("no measurement columns (Acc, Gyr, Mag, Quat, Mat, Euler) exported", file=path,
                        line=h.header_line)

    pc_name = "PacketCounter" if "PacketCounter" in kept else None
    stf_name = "SampleTimeFine" if "SampleTimeFine" in kept else None
    if pc_name is None and stf_name is None:
        raise DataError("PacketCounter and SampleTimeFine are both empty: no time base", file=path,
                        line=first_line)
    keep = np.ones(values.height, dtype=bool)
    pc = stf = None
    if pc_name:
        resets = _packet_counter_resets(values, pc_name, stf_name, path, first_line)
        pc, keep, pc_report = _counter(values, raw, pc_name, PC_MOD, path, first_line, keep, resets)
        if resets:
            report.update(packet_counter_resets=len(resets),
                          packet_counter_reset_lines=[first_line + i for i in sorted(resets)][:20])
        report.update(packet_counter_wraps=pc_report["wraps"], packets_missing=pc_report["missing"],
                      gaps=pc_report["gaps"], missing_packets=pc_report["missing_first"],
                      duplicates_dropped=pc_report["duplicates"])
    if stf_name:
        stf, keep, stf_report = _counter(values, raw, stf_name, STF_MOD, path, first_line, keep)
        report["sample_time_fine_wraps"] = stf_report["wraps"]
        if pc_name is None:
            report["duplicates_dropped"] = stf_report["duplicates"]
    rows = np.flatnonzero(keep)

    inferred = None
    if stf is not None and stf.size > 1:
        inferred = round(1e9 / (float(np.median(np.diff(stf[rows]))) * TICK_NS), 6)
    if opts.rate_hz is not None:
        rate, source = float(opts.rate_hz), "option"
    elif h.rate_hz is not None:
        rate, source = h.rate_hz, "header"
    elif inferred is not None:
        rate, source = inferred, "SampleTimeFine"
    else:
        rate, source = ASSUMED_RATE_HZ, "assumed"
        report["warning"] = (f"no update rate in the header and no SampleTimeFine: assumed {ASSUMED_RATE_HZ:g} Hz; "
                             "set [devices.imu.options] rate_hz if the export was at another rate")
    if rate <= 0:
        raise DataError(f"update rate must be positive, got {rate}", file=path)
    report.update(rate_hz=rate, rate_source=source, inferred_rate_hz=inferred)
    if inferred is not None and abs(inferred - rate) > 0.02 * rate:
        report["warning"] = f"SampleTimeFine gives {inferred:g} Hz, but the {source} says {rate:g} Hz"

    if stf is not None:
        t_ns = stf[rows] * TICK_NS
        report["time_base"] = "SampleTimeFine"
    else:
        t_ns = np.round(pc[rows] * (1e9 / rate)).astype(np.int64)
        report["time_base"] = "PacketCounter / rate"
    cols: dict[str, Any] = {"t_ns": pl.Series("t_ns", t_ns, dtype=pl.Int64)}
    cols["packet_counter"] = pl.Series(pc[rows] if pc is not None else np.arange(rows.size), dtype=pl.Int64)
    if pc is None:
        report["packet_counter"] = "not exported: row index"
    if stf is not None:
        cols["sample_time_fine"] = pl.Series(stf[rows], dtype=pl.Int64)
    acc_scale = _ACC_UNITS[opts.acc_unit]
    scale = {"acc": acc_scale, "free_acc": acc_scale,
             "gyr": np.pi / 180 if opts.gyr_unit == "deg/s" else 1.0, "euler": np.pi / 180}
    for n in measured:
        c = kept[n]
        group = c.rsplit("_", 1)[0] if not c.startswith("mat_") else "mat"
        cols[c] = values[n].to_numpy()[rows] * scale.get(group, 1.0)
    table = pl.DataFrame(cols).select(sorted(cols, key=_rank))    # stable: file order within a group
    report["rows"] = table.height
    _check_acc_unit(table, opts, path, first_line, rows)
    _check_ranges(table, {c: n for n, c in kept.items()}, path, first_line, rows)
    return Stream(kind="imu", source=path, format=NAME, options=asdict(opts), report=report, table=table)


def _rank(c: str) -> int:
    """Column groups in a fixed order (t_ns, counters, acc, gyr, ...)."""
    if c == "t_ns":
        return -1
    return next((i for i, g in enumerate(_ORDER) if c == g or c.startswith(g + "_")), len(_ORDER))


def _packet_counter_resets(values: pl.DataFrame, pc_name: str, stf_name: str | None, path: Path,
                           first_line: int) -> dict[int, int]:
    """Rows where PacketCounter restarts from about 0 (the device or the recording restarted)
    rather than wrapping at 65536, and the true step there (in packets), from SampleTimeFine:
    ``{row: step}``. A drop to below RESET_LOW from below 65536 - RESET_FAR reads as a wrap
    after tens of thousands of lost packets; SampleTimeFine tells which it is. Without it the
    time across the drop is unknown: DataError naming the line."""
    x = values[pc_name].to_numpy()
    if x.size < 2 or not np.all(np.isfinite(x)):
        return {}
    cand = np.flatnonzero((x[1:] < x[:-1]) & (x[1:] < RESET_LOW) & (x[:-1] < PC_MOD - RESET_FAR)) + 1
    if cand.size == 0:
        return {}
    if stf_name is None:
        i = int(cand[0])
        raise DataError(f"PacketCounter drops from {int(x[i - 1])} to {int(x[i])}: either the counter restarted "
                        f"(the device was reset) or it wrapped after {int((x[i] - x[i - 1]) % PC_MOD) - 1} lost "
                        "packets, and without SampleTimeFine the time across it is unknown; export "
                        "SampleTimeFine, or split the file at this line", file=path, line=first_line + i,
                        column=pc_name)
    stf = values[stf_name].to_numpy()
    stf_steps = np.mod(np.diff(stf), STF_MOD)
    positive = stf_steps[stf_steps > 0]
    tick = float(np.median(positive)) if positive.size else 0.0
    resets = {}
    for i in map(int, cand):
        pc_step = int((x[i] - x[i - 1]) % PC_MOD)
        n = round(stf_steps[i - 1] / tick) if tick > 0 else 0
        if n == pc_step:
            continue             # SampleTimeFine shows the same gap: a real wrap after lost packets
        if n < 1:
            raise DataError(f"PacketCounter drops from {int(x[i - 1])} to {int(x[i])} while SampleTimeFine does not "
                            "advance: neither a wrap nor a restart", file=path, line=first_line + i, column=pc_name)
        resets[i] = n
    return resets


def _counter(values: pl.DataFrame, raw: pl.DataFrame, name: str, modulus: int, path: Path,
             first_line: int, keep: np.ndarray, resets: dict[int, int] | None = None):
    """Unwrap a counter column; drop exact duplicate rows (step 0), refuse steps backwards.
    ``resets`` (row: step) are restarts of the counter: the step there is the one given."""
    x = values[name].to_numpy()
    if (x < 0).any() or (x >= modulus).any() or (x != np.round(x)).any():
        i = int(np.argmax((x < 0) | (x >= modulus) | (x != np.round(x))))
        raise DataError(f"{name} value {x[i]!r} is not a {modulus.bit_length() - 1}-bit counter",
                        file=path, line=first_line + i, column=name)
    un, steps = unwrap(x, modulus)
    if resets:
        for i, step in resets.items():
            steps[i - 1] = step
        un = np.concatenate([[un[0]], un[0] + np.cumsum(steps)])
    back = np.flatnonzero(steps > modulus // 2)
    if back.size:
        i = int(back[0]) + 1
        raise DataError(f"{name} goes backwards from {int(x[i - 1])} to {int(x[i])}", file=path,
                        line=first_line + i, column=name)
    dup = np.flatnonzero(steps == 0) + 1
    keep = keep.copy()
    for i in dup:
        if raw.row(int(i)) != raw.row(int(i) - 1):
            raise DataError(f"{name} {int(x[i])} repeats with different values (line {first_line + i - 1})",
                            file=path, line=first_line + int(i), column=name)
        keep[i] = False
    gaps = np.flatnonzero(steps > 1)
    missing_first = []
    for g in gaps:
        # at most 20 a gap: one damaged SampleTimeFine can leave a gap of 10^9 ticks
        missing_first.extend(int(v) % modulus for v in range(int(un[g]) + 1, min(int(un[g + 1]), int(un[g]) + 21)))
        if len(missing_first) >= 20:
            break
    report = {"wraps": int(np.sum(np.diff(x) < 0)) - len(resets or ()), "missing": int(np.sum(steps[gaps] - 1)),
              "gaps": int(gaps.size), "missing_first": missing_first[:20], "duplicates": int(dup.size)}
    return un, keep, report


def _check_ranges(table: pl.DataFrame, xsens_names: dict[str, str], path: Path, first_line: int,
                  rows: np.ndarray) -> None:
    """DataError at the first value (in SI units) beyond what an Xsens sensor measures
    (``BOUNDS``), naming the export's line and column: one glitch such as 1e308 overflows
    every fit downstream."""
    for c in table.columns:
        group = "mat" if c.startswith("mat_") else c.rsplit("_", 1)[0]
        bound = BOUNDS.get(group)
        if bound is None:
            continue
        x = table[c].to_numpy()
        beyond = np.flatnonzero(~(np.abs(x) <= bound))
        if beyond.size:
            i = int(beyond[0])
            raise DataError(f"value {x[i]:.6g} (in SI units) is beyond +/-{bound:g}, more than an Xsens sensor "
                            "measures", file=path, line=first_line + int(rows[i]), column=xsens_names.get(c, c))


def _check_acc_unit(table: pl.DataFrame, opts: XsensOptions, path: Path, first_line: int,
                    rows: np.ndarray) -> None:
    """An IMU on a robot always feels gravity: the median magnitude of the specific force is
    about 1 g (0.5-2 g). Anything else means Acc_* is not in the declared ``acc_unit``; the
    message names the unit that would give 1 g, if one does."""
    if not all(c in table.columns for c in ("acc_x", "acc_y", "acc_z")):
        return
    acc = table.select("acc_x", "acc_y", "acc_z").to_numpy()
    with np.errstate(over="ignore"):          # a glitch of 1e308 is named by _check_ranges
        norm = np.linalg.norm(acc, axis=1)
    mag = float(np.median(norm))
    if 0.5 * _G <= mag <= 2.0 * _G:
        return
    exported = mag / _ACC_UNITS[opts.acc_unit]
    fits = [u for u, f in _ACC_UNITS.items() if 0.5 * _G <= exported * f <= 2.0 * _G]
    hint = f': set [devices.imu.options] acc_unit = "{fits[0]}"' if fits else ""
    i = int(np.argmin(np.abs(norm - mag)))
    raise DataError(f"median specific force is {mag:.3g} m/s^2 with acc_unit = \"{opts.acc_unit}\", but an IMU "
                    f"feels about 1 g (9.81 m/s^2){hint}", file=path, line=first_line + int(rows[i]), column="Acc_X")


FORMAT = Format(NAME, ("imu",), "Xsens MT Manager text export", XsensOptions,
                read=lambda path, kind, options: read(path, options), looks_like=looks_like, priority=20)
