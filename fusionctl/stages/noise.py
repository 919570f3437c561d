"""The noise stage: sensor noise from standstill segments, written as the EKF's R values.

For every run, standstills are detected on the robot stream (``fusionctl.core.noise``);
the same time segments (all aligned streams share the reference clock) give the pooled
standard deviation of each sensor channel, pooled again over the runs:

    encoder  actual_q_0..5         rad      -> [ekf] sigma_encoder_rad (6)
    imu      acc_x, acc_y, acc_z   m/s^2    -> [ekf] sigma_imu_m_s2 (3)
             gyr_x..z              rad/s       (reported only)
    optical  velocity_1, _2        m/s      -> [ekf] sigma_optical_m_s (RMS of the two sensors:
                                               the EKF takes one value for both)
    tracker  x, y, z               m           (reported only; tracker frame)

The output file holds only the ``[ekf]`` table, so it can be passed to
``fusionctl run -e ekf --config NOISE.toml``; everything else is in its comments.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import tomli_w

from fusionctl import __version__
from fusionctl.core.noise import (
    NoiseEstimate,
    Segment,
    pool,
    pooled_sigma,
    standstill_segments,
)
from fusionctl.errors import ConfigError, DataError
from fusionctl.io.atomic import write_text
from fusionctl.io.parquet import read_table
from fusionctl.io.schemas import column_family
from fusionctl.runinputs import TARGET_QD, XYZ, Q, column_array, run_inputs

# sensor -> (aligned stream, its columns (schemas/<stream>.toml), unit)
CHANNELS: dict[str, tuple[str, tuple[str, ...], str]] = {
    "encoder": ("robot", Q, "rad"),
    "imu": ("imu", column_family("imu", "acc_{i}"), "m/s^2"),
    "gyroscope": ("imu", column_family("imu", "gyr_{i}"), "rad/s"),
    "optical": ("optical", column_family("optical", "velocity_{i}"), "m/s"),
    "tracker": ("tracker", XYZ, "m"),
}


@dataclass(frozen=True)
class SensorNoise:
    """The pooled noise of one sensor's channels."""

    sensor: str
    channels: tuple[str, ...]
    unit: str
    estimate: NoiseEstimate

    def to_dict(self) -> dict[str, Any]:
        return {"channels": list(self.channels), "unit": self.unit,
                "sigma": [None if not np.isfinite(s) else float(s) for s in self.estimate.sigma],
                "n_samples": self.estimate.n_samples, "n_segments": self.estimate.n_segments}


@dataclass
class NoiseReport:
    """Noise per sensor over the runs, and the standstills it rests on."""

    runs: list[str]
    sensors: dict[str, SensorNoise] = field(default_factory=dict)
    segments: dict[str, list[Segment]] = field(default_factory=dict)
    missing: list[str] = field(default_factory=list)

    def ekf_values(self) -> dict[str, Any]:
        """The [ekf] keys the EKF estimator reads (only those that were estimated)."""
        out: dict[str, Any] = {}
        enc = self.sensors.get("encoder")
        if enc is not None and np.all(np.isfinite(enc.estimate.sigma)):
            out["sigma_encoder_rad"] = [float(v) for v in enc.estimate.sigma]
        opt = self.sensors.get("optical")
        if opt is not None and np.all(np.isfinite(opt.estimate.sigma)):
            out["sigma_optical_m_s"] = float(np.sqrt(np.mean(opt.estimate.sigma**2)))
        imu = self.sensors.get("imu")
        if imu is not None and np.all(np.isfinite(imu.estimate.sigma)):
            out["sigma_imu_m_s2"] = [float(v) for v in imu.estimate.sigma]
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"runs": self.runs, "sensors": {k: v.to_dict() for k, v in self.sensors.items()},
                "segments": {r: [[s.t_start_s, s.t_end_s] for s in segs] for r, segs in self.segments.items()},
                "missing": self.missing, "ekf": self.ekf_values()}


def estimate_noise(run_dirs: Sequence[str | Path], *, min_duration_s: float = 0.5, margin_s: float = 0.2,
                   speed_tol_rad_s: float = 2e-3, detrend: str = "mean") -> NoiseReport:
    """Noise of every sensor from the standstills of ``run_dirs`` (ingested runs).

    Raises DataError naming the run when it is not ingested, and when no run has a
    standstill of at least ``min_duration_s``.
    """
    if detrend not in ("mean", "linear"):
        raise ConfigError(f"detrend must be 'mean' or 'linear', got '{detrend}'", key="detrend")
    per_sensor: dict[str, list[NoiseEstimate]] = {}
    report = NoiseReport(runs=[])
    for d in run_dirs:
        inputs = run_inputs(d)           # the robot model is not needed: it is not resolved
        rd, info = inputs.rd, inputs.info
        robot_file = rd.aligned_stream("robot")
        if not inputs.has_stream("robot"):
            raise DataError(f"run not ingested: run `fusionctl ingest {rd.root}` first", file=robot_file)
        robot, _ = read_table(robot_file)
        t = robot["t_ns"].cast(pl.Int64).to_numpy() * 1e-9
        q = column_array(robot, Q, robot_file)
        tqd = column_array(robot, TARGET_QD, robot_file) if all(c in robot.columns for c in TARGET_QD) else None
        segs = standstill_segments(t, q, target_qd=tqd, speed_tol_rad_s=speed_tol_rad_s,
                                   min_duration_s=min_duration_s, margin_s=margin_s)
        report.runs.append(info.name)
        report.segments[info.name] = segs
        if not segs:
            report.missing.append(f"{info.name}: no standstill of {min_duration_s:g} s or longer")
            continue
        tables = {"robot": robot}
        for sensor, (stream, cols, _unit) in CHANNELS.items():
            if stream not in tables:
                f = rd.aligned_stream(stream)
                if not inputs.has_stream(stream):
                    report.missing.append(f"{info.name}: no aligned {stream} stream")
                    tables[stream] = None
                    continue
                tables[stream] = read_table(f)[0]
            df = tables[stream]
            if df is None:
                continue
            if not all(c in df.columns for c in cols):
                if sensor != "gyroscope":
                    report.missing.append(f"{info.name}: {stream} has no {', '.join(cols)}")
                continue
            ts = df["t_ns"].cast(pl.Int64).to_numpy() * 1e-9
            per_sensor.setdefault(sensor, []).append(pooled_sigma(ts, column_array(df, cols, rd.aligned_stream(stream)), segs,
                                                                  detrend=detrend))
    if not any(report.segments.values()):
        raise DataError("no standstill found in any run (the robot never rests for "
                        f"{min_duration_s:g} s); noise cannot be estimated", file=Path(run_dirs[0]))
    for sensor, ests in per_sensor.items():
        _, cols, unit = CHANNELS[sensor]
        report.sensors[sensor] = SensorNoise(sensor, cols, unit, pool(ests))
    return report


def noise_to_toml(report: NoiseReport) -> str:
    """The TOML text: an [ekf] table, with the whole estimate in comments."""
    lines = [f"# fusionctl {__version__} noise: standard deviations from standstill segments (paper Table 2)",
             f"# runs: {', '.join(report.runs)}",
             "# use: fusionctl run RUN -e ekf --config THIS_FILE"]
    for sensor, sn in report.sensors.items():
        sig = ", ".join("nan" if not np.isfinite(s) else f"{s:.6g}" for s in sn.estimate.sigma)
        lines.append(f"# {sensor:9s} [{sig}] {sn.unit} ({', '.join(sn.channels)}; "
                     f"{sn.estimate.n_samples} samples in {sn.estimate.n_segments} standstills)")
    for m in report.missing:
        lines.append(f"# not estimated: {m}")
    body = tomli_w.dumps({"ekf": report.ekf_values()}) if report.ekf_values() else "[ekf]\n"
    return "\n".join(lines) + "\n\n" + body


def write_noise(run_dirs: Sequence[str | Path], out: str | Path, **kw: Any) -> NoiseReport:
    """``estimate_noise`` and write its TOML to ``out`` atomically."""
    report = estimate_noise(run_dirs, **kw)
    write_text(Path(out), noise_to_toml(report))
    return report
