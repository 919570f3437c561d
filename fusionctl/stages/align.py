"""The align stage's composition: the streams/ tables on the robot controller's clock.

``align_streams`` maps the device tables (imu, optical, tracker) onto the robot's clock and
returns timing.json's dict (docs/timing.md); ``parse_manual`` reads run.toml's [timing].
This module holds what the array-only core (fusionctl.core.timing) does not: polars
tables, RTDE column names, the [timing] parser, the confidence gate and the JSON-ready
entries. No file I/O (fusionctl.stages.ingest writes the files).
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Mapping
from typing import Any

import numpy as np
import polars as pl
from scipy.spatial.transform import Rotation
from threadpoolctl import threadpool_limits

from fusionctl.config import build_config
from fusionctl.core.kinematics import RobotKinematics
from fusionctl.core.memory import release_free_memory
from fusionctl.core.timing.clock import (
    DEVICE_STREAMS, REFERENCE, UNCERTAINTY_TARGET_S, ClockEstimate, TimingConfig, map_times_ns, match_confidence,
)
from fusionctl.core.timing.estimate import estimate_device
from fusionctl.core.timing.reference import (
    ReferenceMotion, fk_tcp_offset, poses_on_grid, rpd_poses, tcp_correction, tool_frames,
)
from fusionctl.core.timing.signals import (
    DeviceSignals, imu_acc_signals, imu_gyro_signals, imu_orientation_signals, optical_signals, tracker_signals,
)
from fusionctl.errors import AlignmentError, ConfigError, nearest
from fusionctl.io.schemas import column_family
from fusionctl.jsonsafe import json_safe

RPD_COLUMNS = column_family("robot", "actual_TCP_pose_{i}")   # UR RTDE: TCP position (m), rotation vector (rad)
Q_COLUMNS = column_family("robot", "actual_q_{i}")            # UR RTDE: joint angles (rad)
TRACKER_COLUMNS = column_family("tracker", "{i}")             # SMR position, tracker frame (m)
_OPTICAL_COLUMN = re.compile(r"^(velocity|distance)_(\d+)$")


def clock_json(est: ClockEstimate) -> dict[str, Any]:
    """The timing.json entry of one stream's clock (docs/timing.md), plus diagnostics."""
    out: dict[str, Any] = {
        "offset_s": est.offset_s, "drift_ppm": est.drift_ppm,
        "epoch_device_s": est.epoch_device_s, "method": est.method,
        "confidence": est.confidence, "residual_s": est.residual_s,
        "manual": est.manual, "n_samples": est.n_samples,
    }
    if est.reason is not None:
        out["reason"] = est.reason
    out.update(json_safe(est.details, digits=12))   # 12 digits: byte-stable across BLAS threads
    return out


def fk_tcp_mismatch(robot: pl.DataFrame, kin: RobotKinematics, n: int = 20) -> tuple[float, float] | None:
    """How far FK of ``actual_q`` (with ``kin``'s robot, calibration and tool) is from the
    controller's ``actual_TCP_pose``, over up to ``n`` samples spread over the table:
    (distance [m], angle [rad]), medians; None without both sets of columns or valid rows."""
    q_cols, rpd_cols = list(Q_COLUMNS), list(RPD_COLUMNS)
    if not all(c in robot.columns for c in (*q_cols, *rpd_cols)):
        return None
    # every k-th row first: an hour at 500 Hz is 1.8 M rows, of which ~10 n are plenty (memory)
    both = robot.select([*q_cols, *rpd_cols]).gather_every(max(1, robot.height // (10 * n))).to_numpy().astype(float)
    ok = np.flatnonzero(np.isfinite(both).all(axis=1))
    if ok.size == 0:
        return None
    at = ok[np.linspace(0, ok.size - 1, min(n, ok.size)).astype(int)]
    rows = both[at]
    d, ang, _ = fk_tcp_offset(kin, rows[:, :6], rows[:, 6:9], Rotation.from_rotvec(rows[:, 9:]).as_matrix())
    return float(np.linalg.norm(d)), ang


def reference_motion(robot: pl.DataFrame, kin: RobotKinematics, base_ns: int) -> ReferenceMotion:
    """The robot table's TCP motion (RPD, else FK of actual_q) on a uniform grid at its median rate.

    Poses are computed and interpolated block by block: the memory is that of the grid's
    positions and rotations (100 bytes a sample) whatever the recording's length.
    """
    if "t_ns" not in robot.columns or robot.height < 10:
        raise AlignmentError("the robot stream needs a t_ns column and at least 10 samples", column="t_ns")
    t_ns = robot["t_ns"].to_numpy()
    if not bool(np.all(np.diff(t_ns) > 0)):   # a copy only when it is needed
        robot = robot.sort("t_ns").unique(subset="t_ns", keep="first", maintain_order=True)
        t_ns = robot["t_ns"].to_numpy()
    t = (t_ns.astype(np.int64) - base_ns) * 1e-9
    del t_ns
    rpd_cols, q_cols = list(RPD_COLUMNS), list(Q_COLUMNS)
    note = ""
    frames = tool_frames(kin)
    has_q = all(c in robot.columns for c in q_cols)

    def finite_rows(cols: list[str]) -> np.ndarray:
        return robot.select(pl.all_horizontal([pl.col(c).cast(pl.Float64).is_finite().fill_null(False)
                                               for c in cols])).to_series().to_numpy()

    def rows(cols: list[str], index: np.ndarray | slice) -> np.ndarray:
        part = robot.slice(index.start, index.stop - index.start) if isinstance(index, slice) else robot[index]
        return part.select(cols).to_numpy().astype(float)

    correction = None
    if all(c in robot.columns for c in rpd_cols) and robot.select(
            pl.any_horizontal([pl.col(c).is_null() for c in rpd_cols]).sum()).item() < robot.height:
        ok = finite_rows(rpd_cols)
        source = "rpd"

        def poses(index):     # (p, R) of the valid rows ``index``
            return rpd_poses(rows(rpd_cols, index), correction)
    elif has_q:
        ok = finite_rows(q_cols)
        source = "fk"

        def poses(index):
            T = kin.poses(rows(q_cols, index), "tool")
            return T[:, :3, 3], T[:, :3, :3]
    else:
        raise AlignmentError("the robot stream has neither actual_TCP_pose_0..5 nor actual_q_0..5",
                             column="actual_q_0")
    valid_rows = None if ok.all() else np.flatnonzero(ok)
    t = t[ok]
    if t.size < 10:
        raise AlignmentError("the robot stream has fewer than 10 valid poses", column="actual_q_0")

    def valid_poses(a: int, b: int):   # the valid rows a..b-1 (indices among the valid ones)
        return poses(slice(a, b) if valid_rows is None else valid_rows[a:b])

    if source == "rpd" and has_q:
        pick = np.linspace(0, t.size - 1, min(20, t.size)).astype(int)
        at = pick if valid_rows is None else valid_rows[pick]
        p, R = poses(at)
        correction, note = tcp_correction(kin, rows(q_cols, at), p, R)
    grid, pg, Rg, cov = poses_on_grid(t, valid_poses)
    return ReferenceMotion(grid, pg, Rg, cov, base_ns, source, frames, note)


def _column(df: pl.DataFrame, name: str) -> np.ndarray:
    return df[name].fill_null(np.nan).to_numpy().astype(float)


def _columns(df: pl.DataFrame, names) -> np.ndarray:
    return df.select(list(names)).fill_null(np.nan).to_numpy().astype(float)


def _optical_sensors(df: pl.DataFrame) -> dict[int, tuple[str, np.ndarray]]:
    """Sensor k -> ("distance", m) when distance_k is there, else ("velocity", m/s)."""
    ks = sorted({int(m.group(2)) for c in df.columns if (m := _OPTICAL_COLUMN.match(c))})
    if not ks:
        raise AlignmentError("the optical stream has no velocity_k or distance_k columns")
    return {k: ("distance", _column(df, f"distance_{k}")) if f"distance_{k}" in df.columns
            else ("velocity", _column(df, f"velocity_{k}")) for k in ks}


def device_signals(stream: str, df: pl.DataFrame, ref: ReferenceMotion, kin: RobotKinematics,
                   cfg: TimingConfig, t_dev: np.ndarray) -> DeviceSignals | None:
    """The signals of one device table for the clock fit; None for an IMU with none of them."""
    if stream == "tracker":
        return tracker_signals(ref, _columns(df, TRACKER_COLUMNS), cfg, t_dev)
    if stream == "optical":
        return optical_signals(ref, _optical_sensors(df), cfg, t_dev, kin)
    if stream == "imu":
        return _imu_signals(ref, df, cfg, t_dev)
    raise AlignmentError(f"no method to align stream '{stream}'; streams that can be aligned: "
                         f"{', '.join(DEVICE_STREAMS)}")


IMU_ACC = ("acc_x", "acc_y", "acc_z")
IMU_GYR = ("gyr_x", "gyr_y", "gyr_z")
IMU_ORIENTATION = {"quat": ("quat_w", "quat_x", "quat_y", "quat_z"),
                   "mat": tuple(f"mat_{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3)),
                   "euler": ("euler_roll", "euler_pitch", "euler_yaw")}


def _usable(df: pl.DataFrame, cols: tuple[str, ...]) -> bool:
    """All of ``cols`` present, with a row where every one of them is finite (an exported but
    empty group does not count; too few samples are reported as such later)."""
    if not all(c in df.columns for c in cols):
        return False
    ok = pl.all_horizontal([pl.col(c).cast(pl.Float64).is_finite().fill_null(False) for c in cols])
    return bool(df.select(ok.any()).item())


def _imu_signals(ref: ReferenceMotion, df: pl.DataFrame, cfg: TimingConfig, t_dev: np.ndarray) -> DeviceSignals | None:
    """The IMU's signals, from what it has: specific force (acc_x..z); else angular rate
    (gyr_x..z); else the angular speed of its orientation (quat_*, mat_*, euler_*). None when
    it has none of these."""
    if _usable(df, IMU_ACC):
        return imu_acc_signals(ref, _columns(df, IMU_ACC), cfg, t_dev)
    if _usable(df, IMU_GYR):
        return imu_gyro_signals(ref, _columns(df, IMU_GYR), cfg, t_dev)
    for kind, cols in IMU_ORIENTATION.items():
        if _usable(df, cols):
            return imu_orientation_signals(ref, _columns(df, cols), kind, cfg, t_dev)
    return None


# |value| a manual [timing] key may take: device times plus an offset of 4e9 s (127 years, so
# a Unix-time device clock against a controller clock fits) stay inside int64 nanoseconds
MANUAL_BOUNDS = {"offset_s": 4e9, "drift_ppm": 1e5, "epoch_device_s": 4e9}
_MANUAL_KEY = re.compile(r"^([a-z][a-z0-9]*)_(offset_s|drift_ppm|epoch_device_s)$")


def parse_manual(manual: Mapping[str, Any] | None, streams: list[str], base: TimingConfig | None = None
                 ) -> tuple[TimingConfig, dict[str, dict]]:
    """Split run.toml's [timing] into a TimingConfig (merged over ``base``) and per-stream overrides.

    Per-stream keys are ``<stream>_offset_s``, ``<stream>_drift_ppm``, ``<stream>_epoch_device_s``
    (seconds, ppm, device seconds); any other key must be a TimingConfig field. A bad key or
    value raises ConfigError naming ``timing.<key>``.
    """
    cfg_values: dict[str, Any] = {}
    per: dict[str, dict] = {}
    cfg_names = [f.name for f in dataclasses.fields(TimingConfig)]
    for key, value in (manual or {}).items():
        m = _MANUAL_KEY.match(key)
        if m and m.group(1) != REFERENCE and key not in cfg_names:
            stream, what = m.groups()
            if stream not in (*DEVICE_STREAMS, *streams):
                hint = nearest(stream, [*DEVICE_STREAMS, *streams])
                tip = f" Did you mean '{hint}_{what}'?" if hint else ""
                raise ConfigError(f"no stream '{stream}' to override; streams: "
                                  f"{', '.join(s for s in streams if s != REFERENCE)}.{tip}", key=f"timing.{key}")
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ConfigError(f"expected a number, got {value!r}", key=f"timing.{key}")
            bound = MANUAL_BOUNDS[what]
            if not abs(value) <= bound:
                unit = "ppm" if what == "drift_ppm" else "s"
                raise ConfigError(f"{value!r} {unit} is beyond +/-{bound:g} {unit}, more than any clock "
                                  "can be off (is it in another unit?)", key=f"timing.{key}")
            per.setdefault(stream, {})[what] = float(value)
        elif key in cfg_names:
            cfg_values[key] = value
        else:
            valid = [*cfg_names, *(f"{s}_offset_s" for s in streams if s != REFERENCE),
                     *(f"{s}_drift_ppm" for s in streams if s != REFERENCE)]
            hint = nearest(key, valid)
            tip = f" Did you mean '{hint}'?" if hint else ""
            raise ConfigError(f"unknown key; valid keys are <stream>_offset_s, <stream>_drift_ppm, "
                              f"<stream>_epoch_device_s and {', '.join(cfg_names)}.{tip}", key=f"timing.{key}")
    merged = {**(dataclasses.asdict(base) if base is not None else {}), **cfg_values}
    return build_config(TimingConfig, merged, source="[timing]"), per


def _device_times(df: pl.DataFrame, base_ns: int, stream: str) -> np.ndarray:
    if "t_ns" not in df.columns:
        raise AlignmentError(f"the {stream} stream has no t_ns column", column="t_ns")
    t = df["t_ns"].to_numpy().astype(np.int64)
    if t.size and np.any(np.diff(t) < 0):
        raise AlignmentError(f"the {stream} stream's t_ns is not sorted", column="t_ns")
    return (t - base_ns) * 1e-9


def estimate_stream(stream: str, df: pl.DataFrame, ref: ReferenceMotion, kin: RobotKinematics,
                    cfg: TimingConfig, *, drift_ppm: float | None = None,
                    epoch_device_s: float | None = None) -> ClockEstimate:
    """The clock of one device table (imu, optical, tracker) against the reference motion
    (``fusionctl.core.timing.estimate.estimate_device``; ``epoch_device_s`` in absolute device s)."""
    t_dev = _device_times(df, ref.base_ns, stream)
    sig = device_signals(stream, df, ref, kin, cfg, t_dev)
    return estimate_device(stream, t_dev, sig, ref, cfg, drift_ppm=drift_ppm, epoch_device_s=epoch_device_s)


def align_streams(streams: dict[str, pl.DataFrame], kin: RobotKinematics, *, manual: dict | None = None,
                  config: TimingConfig | None = None, accept: tuple[str, ...] = ()
                  ) -> tuple[dict[str, pl.DataFrame], dict]:
    """As ``_align_streams``, with BLAS held to one thread: a multi-threaded BLAS sums the fit's
    normal equations in an order that depends on the thread count, and the same input must give
    the same bytes on every machine and under every ``--jobs``."""
    with threadpool_limits(limits=1, user_api="blas"):
        return _align_streams(streams, kin, manual=manual, config=config, accept=accept)


def _align_streams(streams: dict[str, pl.DataFrame], kin: RobotKinematics, *, manual: dict | None = None,
                   config: TimingConfig | None = None, accept: tuple[str, ...] = ()
                   ) -> tuple[dict[str, pl.DataFrame], dict]:
    """Streams on device clocks (the streams/ tables of docs/architecture.md: robot, imu, optical, tracker —
    any subset, robot required) -> the same tables with t_ns mapped to the robot (reference) clock and the
    original kept as t_device_ns, and the timing.json dict (shape in docs/architecture.md).
    `manual` is run.toml's [timing] table: e.g. {"imu_offset_s": 1.234, "imu_drift_ppm": 0.0} overrides the estimate for imu.

    [timing] may also set TimingConfig fields (e.g. ``max_offset_s``); ``config`` is the base
    they are merged over. A stream whose clock cannot be estimated has ``offset_s`` null and a
    ``reason`` in timing.json and is left out of the returned tables (its times are unknown);
    so is one whose estimate is below ``min_confidence``, unless the stream is in ``accept``
    (``ingest --accept-low-confidence``) or [timing] ``accept_low_confidence``.
    """
    if REFERENCE not in streams:
        raise AlignmentError(f"the '{REFERENCE}' stream is required: its clock is the reference")
    names = list(streams)
    cfg, per = parse_manual(manual, names, config)
    robot = streams[REFERENCE]
    if robot.height == 0:
        raise AlignmentError("the robot stream is empty", column="t_ns")
    base_ns = int(robot["t_ns"].min())
    ref = reference_motion(robot, kin, base_ns)
    t_robot = robot["t_ns"].to_numpy()
    timing: dict[str, Any] = {"reference": REFERENCE, "streams": {
        REFERENCE: {"offset_s": 0.0, "drift_ppm": 0.0,
                    "epoch_device_s": float(0.5 * (int(t_robot.min()) + int(t_robot.max())) * 1e-9),
                    "method": "reference", "confidence": 1.0, "residual_s": 0.0, "manual": False,
                    "n_samples": int(robot.height), "source": ref.source}}}
    if ref.note:
        timing["streams"][REFERENCE]["note"] = ref.note
    unused = sorted(s for s in per if s not in streams)
    if unused:
        timing["unused_manual"] = unused
    aligned: dict[str, pl.DataFrame] = {REFERENCE: _with_times(robot, robot["t_ns"].to_numpy())}
    for name in names:
        if name == REFERENCE:
            continue
        df = streams[name]
        over = per.get(name, {})
        if "offset_s" in over:
            t_dev = df["t_ns"].to_numpy().astype(np.int64) * 1e-9 if df.height else np.zeros(0)
            epoch = over.get("epoch_device_s", float(0.5 * (t_dev.min() + t_dev.max())) if t_dev.size else 0.0)
            est = ClockEstimate(over["offset_s"], over.get("drift_ppm", 0.0), epoch, "manual", 1.0, None,
                                int(df.height), manual=True)
            auto = estimate_stream(name, df, ref, kin, cfg) if name in DEVICE_STREAMS else None
            if auto is not None:
                est.details["automatic"] = ({"offset_s": auto.offset_s, "drift_ppm": auto.drift_ppm,
                                             "epoch_device_s": auto.epoch_device_s, "confidence": auto.confidence}
                                            if auto.ok else {"offset_s": None, "reason": auto.reason})
        else:
            est = estimate_stream(name, df, ref, kin, cfg, drift_ppm=over.get("drift_ppm"),
                                  epoch_device_s=over.get("epoch_device_s"))
            if "drift_ppm" in over:
                est.manual = True
                est.method += " (manual drift)"
            est = _gate_confidence(name, est, cfg, accept)
        timing["streams"][name] = clock_json(est)
        if est.ok:
            t_ref_ns = map_times_ns(df["t_ns"].to_numpy(), est.offset_s, est.drift_ppm or 0.0, est.epoch_device_s)
            aligned[name] = _with_times(df, t_ref_ns)
        del est
        release_free_memory()   # the fit's arrays, before the next stream's (docs/timing.md, "Memory")
    return aligned, timing


def _gate_confidence(name: str, est: ClockEstimate, cfg: TimingConfig, accept: tuple[str, ...]) -> ClockEstimate:
    """``est`` when its match reaches ``cfg.min_match`` and its confidence ``cfg.min_confidence``,
    or the user accepts it for ``name`` (``accept``, ``cfg.accept_low_confidence``: marked
    ``low_confidence_accepted``); else a refusal: offset null, a ``reason``, and the estimate
    kept under ``refused``."""
    if not est.ok:
        return est
    d = est.details
    match = match_confidence(d.get("correlation", 0.0), d.get("coarse_peak", 0.0), d.get("second_peak", 1.0))
    if match >= cfg.min_match and est.confidence >= cfg.min_confidence:
        return est
    if name in accept or name in cfg.accept_low_confidence:
        est.details["low_confidence_accepted"] = True
        return est
    refused = {"offset_s": est.offset_s, "drift_ppm": est.drift_ppm, "confidence": est.confidence, "match": match}
    why = (f"match {match:.3f} (correlation x peak margin: the offset may be the wrong one) is below min_match "
           f"{cfg.min_match:g}" if match < cfg.min_match else
           f"confidence {est.confidence:.3f} (an uncertainty of {1e3 * UNCERTAINTY_TARGET_S * match / max(est.confidence, 1e-12):.3g} "
           f"ms) is below min_confidence {cfg.min_confidence:g}")
    reason = f"low confidence: the best offset, {est.offset_s:+.6f} s, is not applied: its {why}"
    return ClockEstimate(None, None, est.epoch_device_s, est.method, est.confidence, est.residual_s, est.n_samples,
                         reason=reason, details={**est.details, "refused": refused})


def _with_times(df: pl.DataFrame, t_ref_ns: np.ndarray) -> pl.DataFrame:
    out = df.with_columns(pl.col("t_ns").alias("t_device_ns"),
                          pl.Series("t_ns", np.asarray(t_ref_ns, dtype=np.int64), dtype=pl.Int64))
    rest = [c for c in out.columns if c not in ("t_ns", "t_device_ns")]
    out = out.select(["t_ns", "t_device_ns", *rest])
    t = np.asarray(t_ref_ns)
    # sorting copies every column: only when needed (ties keep polars' order, as before)
    return out if bool(np.all(t[1:] > t[:-1])) else out.sort("t_ns")
