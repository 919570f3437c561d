"""Static pose tables -> the ``poses`` stream (schemas/poses.toml).

A pose table holds, per pose, the joint angles and the tracker's averaged measurement of a
reflector or 6-DoF probe: a point, optionally its orientation, per-value std, temperature
and a time stamp. Two formats:

- ``ipa-poses``: the layout of the IPA robot-accuracy dataset (a UR10 under a Leica
  tracker with a T-Mac): ``;``-separated, decimal commas, one header line, the joints
  ``shoulder_pan_joint`` .. ``wrist_3_joint`` (rad), ``measurement_x/y/z`` (mm),
  ``measurement_rx/ry/rz`` (deg, intrinsic 'XYZ' Euler angles of the probe in the tracker
  frame), optional ``measurement_std_*``, ``measurement_temperature`` (degC) and
  ``Timestamp`` (yyyymmddHHMMSS);
- ``pose-csv``: any delimited table whose column mapping and units are given in run.toml
  ``[devices.poses.options]`` (``PoseOptions``; the position unit must be stated).

Every cell is checked: a field that is not a number fails naming the file, the 1-based
line (the header is line 1) and the column. Time stamps a spreadsheet rewrote in
scientific notation (``2,02011E+13``) carry no time any more: the times are left null and
the stream's report says so.
"""

from __future__ import annotations

import re
from dataclasses import asdict, dataclass, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

import numpy as np
import polars as pl
from scipy.spatial.transform import Rotation

from fusionctl.config import build_config, setting
from fusionctl.errors import ConfigError, DataError
from fusionctl.io import text
from fusionctl.io.formats import Format
from fusionctl.io.stream import Stream

FORMATS = ("ipa-poses", "pose-csv")
JOINTS = tuple(f"q_{i}" for i in range(6))
MAX_RANGE_M = 50.0              # a tracker works within tens of metres
MAX_JOINT_RAD = 4 * np.pi       # UR joints turn +-2 pi; more means the angles are in degrees
_SCALE = {"mm": 1e-3, "m": 1.0, "um": 1e-6}
_STAMP = re.compile(r"^\d{14}$")
IPA_JOINTS = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint",
              "wrist_3_joint")


@dataclass(frozen=True)
class PoseOptions:
    """Reader options of ``[devices.poses.options]`` (format ``pose-csv``; ``ipa-poses`` fills them)."""

    delimiter: str = setting("", doc="field delimiter (default: sniffed from the header)")
    decimal: Literal["", ".", ","] = setting("", doc="decimal mark (default '.')")
    joint_columns: list[str] = setting([], doc="the six joint angle columns, base first")
    joint_unit: Literal["rad", "deg"] = setting("rad", doc="unit of the joint angles")
    position_columns: list[str] = setting([], doc="x, y, z of the point in the tracker frame")
    position_unit: Literal["", "mm", "m", "um"] = setting("", doc="unit of position and its std (required)")
    rotation_columns: list[str] = setting([],
                                          doc="probe orientation: 3 Euler angles, 3 rotation-vector or 4 quaternion "
                                              "(w, x, y, z) columns")
    rotation: Literal["euler", "rotvec", "quat"] = setting("euler", doc="kind of rotation_columns")
    euler_sequence: str = setting("XYZ", doc="scipy axis sequence: upper case intrinsic, lower case extrinsic")
    rotation_unit: Literal["deg", "rad"] = setting("deg", doc="unit of Euler angles / rotation vector")
    position_std_columns: list[str] = setting([], doc="std of x, y, z (position unit)")
    rotation_std_columns: list[str] = setting([], doc="std of the 3 angles (rotation unit)")
    temperature_column: str = setting("", doc="temperature column (degC)")
    time_column: str = setting("", doc="time stamp column")
    time_format: Literal["yyyymmddHHMMSS", "s", "ms", "us", "ns"] = setting("yyyymmddHHMMSS",
                                                                            doc="time stamps as yyyymmddHHMMSS (UTC "
                                                                                "as written) or epoch "
                                                                                "seconds/ms/us/ns")


IPA = PoseOptions(delimiter=";", decimal=",", joint_columns=list(IPA_JOINTS), joint_unit="rad",
                  position_columns=["measurement_x", "measurement_y", "measurement_z"], position_unit="mm",
                  rotation_columns=["measurement_rx", "measurement_ry", "measurement_rz"], rotation="euler",
                  euler_sequence="XYZ", rotation_unit="deg",
                  position_std_columns=["measurement_std_x", "measurement_std_y", "measurement_std_z"],
                  rotation_std_columns=["measurement_std_rx", "measurement_std_ry", "measurement_std_rz"],
                  temperature_column="measurement_temperature", time_column="Timestamp")
_IPA_OPTIONAL = {"measurement_std_x", "measurement_std_y", "measurement_std_z", "measurement_std_rx",
                 "measurement_std_ry", "measurement_std_rz", "measurement_temperature", "Timestamp",
                 "measurement_rx", "measurement_ry", "measurement_rz"}


def looks_like(content: str) -> str | None:
    """``ipa-poses`` when the header line is the IPA layout's, else None."""
    first = next((ln for ln in content.splitlines() if ln.strip()), "")
    cols = {c.strip() for c in first.split(";")}
    return "ipa-poses" if {"shoulder_pan_joint", "wrist_3_joint", "measurement_x"} <= cols else None


def options_for(fmt: str, options: dict[str, Any] | None) -> PoseOptions:
    """The typed options: ``pose-csv`` from run.toml (ConfigError naming the key), ``ipa-poses``
    the IPA layout (run.toml may still override single keys)."""
    base = IPA if fmt == "ipa-poses" else PoseOptions()
    given = build_config(PoseOptions, options or {}, source=f"[devices.poses.options] of format '{fmt}'")
    changed = {k: v for k, v in asdict(given).items() if k in (options or {})}
    opts = replace(base, **changed)
    for key, n in (("joint_columns", (6,)), ("position_columns", (3,)), ("position_std_columns", (0, 3)),
                   ("rotation_std_columns", (0, 3))):
        if len(getattr(opts, key)) not in n:
            raise ConfigError(f"expected {' or '.join(map(str, n))} column names, got {getattr(opts, key)!r}",
                              key=key)
    want = {"euler": 3, "rotvec": 3, "quat": 4}[opts.rotation]
    if opts.rotation_columns and len(opts.rotation_columns) != want:
        raise ConfigError(f"rotation '{opts.rotation}' needs {want} columns, got {opts.rotation_columns!r}",
                          key="rotation_columns")
    if not opts.position_unit:
        raise ConfigError("the unit of the positions must be stated (mm, m or um)", key="position_unit")
    if opts.rotation == "euler":
        try:
            Rotation.from_euler(opts.euler_sequence, [0.0, 0.0, 0.0])
        except ValueError:
            raise ConfigError(f"not a scipy Euler sequence: {opts.euler_sequence!r} (e.g. 'XYZ', 'zyx')",
                              key="euler_sequence") from None
    return opts


def read(path: str | Path, options: dict[str, Any] | None = None, *, format: str = "pose-csv") -> Stream:
    """Read a pose table into the ``poses`` stream (SI units; see the module docstring)."""
    path = Path(path)
    opts = options_for(format, options)
    head = text.read_head(path)
    content = text.decode_text(path, head)
    if len(head) == text.HEAD_BYTES:
        content = text.decode_text(path, path.read_bytes())   # the whole table, checked as text
    lines = content.split("\n")
    header_at = next((i for i, ln in enumerate(lines) if ln.strip()), None)
    if header_at is None:
        raise DataError("file is empty", file=path)
    header_line = lines[header_at].rstrip("\r").lstrip("\ufeff")
    delim = opts.delimiter or text.sniff_delimiter(header_line)
    header = [h.strip() for h in header_line.split(delim)]
    col = {h: i for i, h in enumerate(header)}
    optional = _IPA_OPTIONAL if format == "ipa-poses" else set()

    def index(names: list[str], key: str, *, required: bool) -> list[int] | None:
        if not names:
            return None
        missing = [n for n in names if n not in col]
        if missing and (required or not set(missing) <= optional):
            raise DataError(f"the header has no column '{missing[0]}' (run.toml devices.poses.options.{key}); "
                            f"columns: {', '.join(header)}", file=path, line=header_at + 1, column=missing[0])
        return None if missing else [col[n] for n in names]

    i_q = index(opts.joint_columns, "joint_columns", required=True)
    i_p = index(opts.position_columns, "position_columns", required=True)
    i_r = index(opts.rotation_columns, "rotation_columns", required=False)
    i_sp = index(opts.position_std_columns, "position_std_columns", required=False)
    i_sr = index(opts.rotation_std_columns, "rotation_std_columns", required=False)
    i_temp = index([opts.temperature_column] if opts.temperature_column else [], "temperature_column",
                   required=False)
    i_t = index([opts.time_column] if opts.time_column else [], "time_column", required=False)
    numeric = [("joint", i_q), ("position", i_p), ("rotation", i_r), ("std", i_sp), ("std", i_sr),
               ("temperature", i_temp)]
    use = sorted({j for _, idx in numeric if idx for j in idx})
    values: list[list[float]] = []
    line_no: list[int] = []
    stamps: list[str] = []
    for k in range(header_at + 1, len(lines)):
        raw = lines[k].rstrip("\r")
        if not raw.strip():
            continue
        cells = raw.split(delim)
        if len(cells) != len(header):
            raise DataError(f"has {len(cells)} fields, the header has {len(header)}", file=path, line=k + 1)
        row = []
        for j in use:
            cell = cells[j].strip()
            if opts.decimal == ",":
                cell = cell.replace(",", ".")
            try:
                v = float(cell)
            except ValueError:
                raise DataError(f"not a number: {cells[j]!r}", file=path, line=k + 1, column=header[j]) from None
            if not np.isfinite(v):
                raise DataError(f"not a finite number: {cells[j]!r}", file=path, line=k + 1, column=header[j])
            row.append(v)
        values.append(row)
        line_no.append(k + 1)
        if i_t:
            stamps.append(cells[i_t[0]].strip())
    if not values:
        raise DataError("the table has a header but no poses", file=path, line=header_at + 1)
    arr = np.asarray(values, float)
    at = {j: m for m, j in enumerate(use)}
    lines_arr = np.asarray(line_no, np.int64)

    def block(idx: list[int] | None) -> np.ndarray | None:
        return None if idx is None else arr[:, [at[j] for j in idx]]

    def check(a: np.ndarray, idx: list[int], limit: float, what: str) -> None:
        bad = np.argwhere(np.abs(a) > limit)
        if len(bad):
            r, c = bad[0]
            raise DataError(what, file=path, line=int(lines_arr[r]), column=header[idx[c]])

    q = block(i_q)
    if opts.joint_unit == "deg":
        q = np.radians(q)
    check(q, i_q, MAX_JOINT_RAD, f"joint angle beyond +-{MAX_JOINT_RAD:.3g} rad: degrees declared as rad? "
                                 "(devices.poses.options.joint_unit)")
    scale = _SCALE[opts.position_unit]
    p = block(i_p) * scale
    check(p, i_p, MAX_RANGE_M, f"point beyond {MAX_RANGE_M:g} m of the tracker: is the position unit "
                               f"'{opts.position_unit}' right? (devices.poses.options.position_unit)")
    cols: dict[str, Any] = {"pose": np.arange(len(arr), dtype=np.int64), "line": lines_arr}
    report: dict[str, Any] = {"rows": len(arr)}
    t_ns, warning = _times(stamps, opts.time_format, path, lines_arr, opts.time_column) if i_t else (None, None)
    cols["t_ns"] = pl.Series("t_ns", t_ns, dtype=pl.Int64) if t_ns is not None else None
    for i, name in enumerate(JOINTS):
        cols[name] = q[:, i]
    for i, name in enumerate("xyz"):
        cols[name] = p[:, i]
    if i_r is not None:
        cols.update(_quaternions(block(i_r), opts, path, lines_arr, [header[j] for j in i_r]))
    if i_sp is not None:
        for i, name in enumerate(("std_x", "std_y", "std_z")):
            cols[name] = block(i_sp)[:, i] * scale
    if i_sr is not None:
        sr = block(i_sr)
        sr = np.radians(sr) if opts.rotation_unit == "deg" else sr
        for i, name in enumerate(("std_rx", "std_ry", "std_rz")):
            cols[name] = sr[:, i]
    if i_temp is not None:
        cols["temperature"] = block(i_temp)[:, 0]
    if warning:
        report["warning"] = warning
    report["orientation"] = i_r is not None
    report["temperature"] = i_temp is not None
    if i_t and t_ns is None:
        cols["t_ns"] = pl.Series("t_ns", [None] * len(arr), dtype=pl.Int64)
    df = pl.DataFrame({k: v for k, v in cols.items() if v is not None})
    return Stream(kind="poses", source=path, format=format, options=asdict(opts), report=report, table=df)


def _times(stamps: list[str], fmt: str, path: Path, lines: np.ndarray, column: str
           ) -> tuple[np.ndarray | None, str | None]:
    """Epoch ns per pose, or (None, warning) when a spreadsheet destroyed the stamps."""
    if fmt == "yyyymmddHHMMSS":
        if stamps and not _STAMP.match(stamps[0]) and re.search(r"[eE][+-]?\d+$", stamps[0]):
            return None, (f"column '{column}' holds time stamps in scientific notation ({stamps[0]!r}, a spreadsheet "
                          "export): the measurement times are lost and left empty")
        out = np.empty(len(stamps), np.int64)
        for k, s in enumerate(stamps):
            if not _STAMP.match(s):
                raise DataError(f"not a yyyymmddHHMMSS time stamp: {s!r}", file=path, line=int(lines[k]),
                                column=column)
            try:
                dt = datetime.strptime(s, "%Y%m%d%H%M%S").replace(tzinfo=UTC)
            except ValueError:
                raise DataError(f"not a valid date and time: {s!r}", file=path, line=int(lines[k]),
                                column=column) from None
            out[k] = int(dt.timestamp()) * 1_000_000_000
        return out, None
    factor = {"s": 1e9, "ms": 1e6, "us": 1e3, "ns": 1.0}[fmt]
    out = np.empty(len(stamps), np.int64)
    for k, s in enumerate(stamps):
        try:
            out[k] = int(round(float(s) * factor))
        except ValueError:
            raise DataError(f"not a number: {s!r}", file=path, line=int(lines[k]), column=column) from None
    return out, None


def _quaternions(r: np.ndarray, opts: PoseOptions, path: Path, lines: np.ndarray,
                 names: list[str]) -> dict[str, np.ndarray]:
    """Probe orientations as unit quaternions (w, x, y, z)."""
    if opts.rotation == "quat":
        norm = np.linalg.norm(r, axis=1)
        bad = np.flatnonzero(np.abs(norm - 1.0) > 1e-3)
        if len(bad):
            raise DataError(f"quaternion of norm {norm[bad[0]]:.6g}, expected 1 (w, x, y, z order?)", file=path,
                            line=int(lines[bad[0]]), column=names[0])
        xyzw = np.c_[r[:, 1:], r[:, :1]]
    else:
        rot = (Rotation.from_euler(opts.euler_sequence, r, degrees=opts.rotation_unit == "deg")
               if opts.rotation == "euler" else
               Rotation.from_rotvec(np.radians(r) if opts.rotation_unit == "deg" else r))
        xyzw = rot.as_quat()
    xyzw = xyzw / np.linalg.norm(xyzw, axis=1, keepdims=True)
    return {"quat_w": xyzw[:, 3], "quat_x": xyzw[:, 0], "quat_y": xyzw[:, 1], "quat_z": xyzw[:, 2]}


def rotations(df: pl.DataFrame) -> Rotation | None:
    """The probe orientations of a ``poses`` table (None without them)."""
    if "quat_w" not in df.columns:
        return None
    w, x, y, z = (df[c].to_numpy() for c in ("quat_w", "quat_x", "quat_y", "quat_z"))
    return Rotation.from_quat(np.c_[x, y, z, w])


IPA_FORMAT = Format("ipa-poses", ("poses",),
                    "static pose table, IPA layout (';', decimal commas, UR10 joints, T-Mac pose)", PoseOptions,
                    read=lambda path, kind, options: read(path, options, format="ipa-poses"),
                    looks_like=lambda head: looks_like(head) == "ipa-poses", priority=60)
# no content sniffing: any delimited table, named in run.toml
CSV_FORMAT = Format("pose-csv", ("poses",), "static pose table, columns mapped in run.toml", PoseOptions,
                    read=lambda path, kind, options: read(path, options, format="pose-csv"), priority=70)
