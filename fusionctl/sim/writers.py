"""Raw files in the formats real tools write, and the simulator's truth table.

``raw/rtde.csv`` — as Universal Robots' official RTDE client (``examples/record.py``,
csv_writer) writes it: one space-delimited header row of the recipe's fields with vectors
expanded to ``name_0..name_5``, then one row per 500 Hz sample, every value as Python
``str()`` (the ``repr`` of a float), lines ending ``\\r\\r\\n`` (the client writes ``\\r\\n``
through a text-mode file on Windows). ``timestamp`` is the controller clock in seconds
(the reference clock). Recipe written here: timestamp, target_q, target_qd, target_qdd,
target_current, target_moment, actual_q, actual_qd, actual_current, actual_TCP_pose,
actual_TCP_speed, target_TCP_pose.

``raw/MT_<id>-000.txt`` — an Xsens MT Manager 4.x text export: four ``// `` header lines
(Start Time, Update Rate, Filter Profile, Firmware Version), a tab-delimited column row,
then ``PacketCounter`` (5-digit zero-padded, uint16, wraps at 65536), ``SampleTimeFine``
(IMU clock in 10 kHz ticks, uint32), ``Acc_X Acc_Y Acc_Z`` (specific force in the IMU frame,
m/s^2, gravity included) and ``Gyr_X Gyr_Y Gyr_Z`` (rad/s), values ``%.6f``.

``raw/optical.csv`` — the DAQ export of the two SICK Speetec 1D sensors. Comment lines start
with ``# `` (device, rate, units, column meaning, sign); then the comma-separated header
``time_s,distance1_um,distance2_um`` and one row per sample:

    time_s        DAQ clock, seconds, ``%.6f`` (the DAQ's own clock; jittered stamps)
    distance1_um  relative distance of sensor 1 (frame os1) since the first sample, integer um;
                  grows when the sensor moves along +x of os1 over the sheet
    distance2_um  the same for sensor 2 (frame os2)

``raw/tracker.csv`` — the laser tracker's timed export. Comment lines start with ``# ``
(device, rate, frame, units); then the semicolon-separated header
``Time [s];X [mm];Y [mm];Z [mm]`` and one row per measurement:

    Time [s]      tracker clock, seconds, ``%.6f``
    X/Y/Z [mm]    SMR centre in the tracker's own frame, millimetres, ``%.4f``;
                  all three empty when the beam was lost (dropout)

``truth.parquet`` — docs/architecture.md "truth.parquet": 500 Hz on the reference clock.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl

from fusionctl import __version__
from fusionctl.io.atomic import write_bytes

RTDE_VECTOR_FIELDS = ("target_q", "target_qd", "target_qdd", "target_current", "target_moment", "actual_q",
                      "actual_qd", "actual_current", "actual_TCP_pose", "actual_TCP_speed", "target_TCP_pose")


def rtde_header() -> list[str]:
    cols = ["timestamp"]
    for name in RTDE_VECTOR_FIELDS:
        cols += [f"{name}_{i}" for i in range(6)]
    return cols


def _rows(columns: list[list[str]], sep: str, end: str) -> bytes:
    return "".join(sep.join(row) + end for row in zip(*columns)).encode("ascii")


def _format_rows(fmt: str, columns: list[list]) -> str:
    """Every row of ``columns`` (Python ints/floats) through the %-format ``fmt`` in one call.

    ``"%.6f" % x`` and ``"%05d" % i`` are the same strings as ``f"{x:.6f}"`` and ``f"{i:05d}"``
    (both are CPython's float/int formatting); one ``(fmt * n) % values`` replaces n separate
    formatting calls and joins."""
    n = len(columns[0]) if columns else 0
    if n == 0:
        return ""
    flat = [None] * (n * len(columns))
    for i, col in enumerate(columns):
        flat[i::len(columns)] = col
    return (fmt * n) % tuple(flat)


def repr_rows(matrix: np.ndarray, sep: str, end: str) -> str:
    """Rows of float ``matrix`` as ``sep.join(repr(x) ...) + end``, formatted in bulk.

    ``repr`` of a float is the shortest decimal string that reads back as the same float (the
    closest such string); polars' float-to-string cast produces the same shortest digits and,
    for 1e-4 <= |x| < 1e16 and zeros, the same positional layout as ``repr`` (``123.0``,
    ``-0.0``, ``0.000123``). Outside that range (where ``repr`` switches to ``1e-05`` style)
    and for nan/inf the value is formatted by ``repr`` itself. About ten times faster than
    ``repr`` per value; tests/stages/test_heldout_fast_paths.py compares the bytes with the
    value-by-value writer on awkward values, and ``fusionctl bench simulate`` on every run."""
    n, m = matrix.shape
    if n == 0:
        return ""
    cols = []
    for j in range(m):
        x = np.ascontiguousarray(matrix[:, j], dtype=float)
        ax = np.abs(x)
        with np.errstate(invalid="ignore"):
            own = np.flatnonzero(~(((ax >= 1e-4) & (ax < 1e16)) | (x == 0.0)))
        col = pl.Series(f"c{j}", x).cast(pl.String)
        if len(own):
            col = col.scatter(own, [repr(v) for v in x[own].tolist()])
        cols.append(col)
    return pl.DataFrame(cols).write_csv(include_header=False, separator=sep, line_terminator=end,
                                        quote_style="never")


def write_rtde(path: Path, timestamps: list[float], fields: dict[str, np.ndarray]) -> None:
    """The official client's CSV: ``fields[name]`` is (N, 6) for every RTDE_VECTOR_FIELDS name."""
    matrix = np.empty((len(timestamps), 1 + 6 * len(RTDE_VECTOR_FIELDS)))
    matrix[:, 0] = timestamps            # Python floats: stored and given back exactly
    for j, name in enumerate(RTDE_VECTOR_FIELDS):
        matrix[:, 1 + 6 * j:7 + 6 * j] = fields[name]
    head = " ".join(rtde_header()) + "\r\r\n"
    write_bytes(path, (head + repr_rows(matrix, " ", "\r\r\n")).encode("ascii"))


def write_xsens(path: Path, packet_counter: np.ndarray, sample_time_fine: np.ndarray, acc: np.ndarray,
                gyr: np.ndarray, *, rate_hz: float) -> None:
    """An MT Manager 4.x export (old header with the update rate)."""
    head = ("// Start Time: Unknown\n"
            f"// Update Rate: {rate_hz:.1f}Hz\n"
            "// Filter Profile: general (39.1)\n"
            "// Firmware Version: 1.8.2\n"
            "PacketCounter\tSampleTimeFine\tAcc_X\tAcc_Y\tAcc_Z\tGyr_X\tGyr_Y\tGyr_Z\n")
    cols = [[int(p) for p in np.asarray(packet_counter).tolist()],
            [int(x) for x in np.asarray(sample_time_fine).tolist()]]
    for arr in (acc, gyr):
        for i in range(3):
            cols.append(arr[:, i].astype(float).tolist())
    write_bytes(path, (head + _format_rows("%05d\t%d" + "\t%.6f" * 6 + "\n", cols)).encode("ascii"))


def write_optical(path: Path, t_stamp: np.ndarray, distance_um: np.ndarray, *, rate_hz: float,
                  names: tuple[str, ...]) -> None:
    """The DAQ export of the optical sensors (format in the module docstring)."""
    head = (f"# device: {len(names)} x SICK Speetec 1D on a DAQ (simulated by fusionctl {__version__})\n"
            f"# rate_hz: {rate_hz:g}\n"
            "# time_s: DAQ clock [s]\n"
            + "".join(f"# distance{k + 1}_um: relative distance of sensor {k + 1} (frame {n}) since the first "
                      f"sample [um], positive along +x of {n}\n" for k, n in enumerate(names))
            + "time_s," + ",".join(f"distance{k + 1}_um" for k in range(len(names))) + "\n")
    cols = [np.asarray(t_stamp, dtype=float).tolist()]
    for k in range(distance_um.shape[1]):
        cols.append([int(v) for v in distance_um[:, k].tolist()])
    fmt = "%.6f" + ",%d" * distance_um.shape[1] + "\n"
    write_bytes(path, (head + _format_rows(fmt, cols)).encode("ascii"))


def write_tracker(path: Path, t_dev: np.ndarray, xyz_m: np.ndarray, *, rate_hz: float) -> None:
    """The tracker's timed export (format in the module docstring); NaN rows become empty fields."""
    head = (f"# device: Hexagon AT930 laser tracker (simulated by fusionctl {__version__})\n"
            f"# rate_hz: {rate_hz:g}\n"
            "# frame: tracker; point: SMR centre; units: s, mm; empty X/Y/Z = beam lost\n"
            "Time [s];X [mm];Y [mm];Z [mm]\n")
    mm = xyz_m * 1e3
    t = np.asarray(t_dev, dtype=float).tolist()
    lines = _format_rows("%.6f;%.4f;%.4f;%.4f\n", [t, *(mm[:, i].tolist() for i in range(3))]).split("\n")
    for k in np.flatnonzero(np.isnan(mm[:, 0])).tolist():   # NaN x: dropout, all fields empty
        lines[k] = "%.6f;;;" % t[k]
    write_bytes(path, (head + "\n".join(lines)).encode("ascii"))
