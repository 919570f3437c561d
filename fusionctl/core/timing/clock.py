"""The clock model and the parameters of its estimation (seconds, ppm).

Clock model (docs/timing.md), seconds::

    t_ref = t_dev + offset_s + drift_ppm * 1e-6 * (t_dev - epoch_device_s)

``ClockEstimate`` is one device's fitted clock; ``map_times_ns`` applies it to int64
nanoseconds exactly. ``TimingConfig`` holds every parameter run.toml [timing] may set
(the stage parses it: fusionctl.stages.align.parse_manual). Arrays only.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from fusionctl.errors import AlignmentError

REFERENCE = "robot"
UNCERTAINTY_TARGET_S = 5e-4  # the accuracy target
DEVICE_STREAMS = ("imu", "optical", "tracker")
# Below these an estimate is refused (docs/timing.md, "Confidence"). The match of every
# simulated alignment is above 0.98, its confidence above 0.39 (the calibration runs' dwells
# make the offset uncertain, 1-1.2 ms, not wrong); an IMU fitted with the wrong mounting
# matched 0.009 with an offset 1.7 s wrong. A confidence of 0.1 is an uncertainty of 5 ms.
MIN_MATCH = 0.5
MIN_CONFIDENCE = 0.1


@dataclass(frozen=True)
class TimingConfig:
    """Parameters of the clock estimation (run.toml [timing] may set any of them)."""

    max_offset_s: float = field(default=5.0, metadata={
        "unit": "s", "doc": "offsets searched: -max..+max (the whole overlap if the clocks are further apart)"})
    max_drift_ppm: float = field(default=1000.0, metadata={"unit": "ppm", "doc": "bound on the fitted drift"})
    drift_prior_ppm: float = field(default=100.0, metadata={
        "unit": "ppm", "doc": "1-sigma of the zero-mean prior on the drift (quartz clocks: tens of ppm); it "
        "only matters when a short recording hardly constrains the drift"})
    optical_gain_model: Literal["constant", "motion"] = field(default="motion", metadata={
        "doc": "constant: one gain per sensor; motion: the gain also varies linearly with the speed across "
        "the sensor's axis and below the rated speed (speckle sensors under-read motion that is not along "
        "their axis, the paper section 4, and motion slower than rated)"})
    optical_crosstalk: bool = field(default=True, metadata={
        "doc": "fit a term for motion across each optical axis (a mounting misalignment of a few mrad); "
        "without it a misalignment biases the offset by misalignment / angular rate on circular paths"})
    optical_rated_speed_m_s: float = field(default=0.2, metadata={
        "unit": "m/s", "doc": "lower end of the optical sensors' rated speed range (SICK Speetec 1D: 0.2-10 m/s); "
        "the motion gain model lets the gain change linearly below it"})
    imu_turn_rad: float = field(default=0.05, metadata={
        "unit": "rad", "doc": "when the IMU turns by more than this, its axes are fitted as a full linear map "
        "of the predicted specific force (mounting misalignment), else one gain per axis"})
    imu_interval: Literal["centred", "ending", "none"] = field(default="centred", metadata={
        "doc": "each IMU sample is the mean specific force over one sample interval (Xsens strapdown "
        "integration: velocity increment / interval), centred on its time stamp or ending at it; none: "
        "an instantaneous sample"})
    estimate_drift: bool = field(default=True, metadata={"doc": "fit a drift (else drift 0)"})
    min_speed_m_s: float = field(default=0.005, metadata={
        "unit": "m/s", "doc": "below this RPD speed the robot counts as standing still"})
    min_acc_m_s2: float = field(default=0.05, metadata={
        "unit": "m/s^2", "doc": "below this specific-force variation the IMU counts as seeing no motion"})
    min_rate_rad_s: float = field(default=0.02, metadata={
        "unit": "rad/s", "doc": "an IMU stream without acceleration is aligned from its rotation: below this "
        "angular rate the robot counts as not turning it, and the IMU as seeing no rotation"})
    min_overlap_s: float = field(default=2.0, metadata={"unit": "s", "doc": "shortest overlap accepted"})
    coarse_rate_hz: float = field(default=200.0, metadata={"unit": "Hz", "doc": "grid of the coarse search"})
    speed_lowpass_hz: float = field(default=20.0, metadata={"unit": "Hz", "doc": "tracker/RPD velocity low-pass"})
    optical_lowpass_hz: float = field(default=20.0, metadata={"unit": "Hz", "doc": "optical/RPD velocity low-pass"})
    imu_lowpass_hz: float = field(default=10.0, metadata={"unit": "Hz", "doc": "IMU/RPD specific-force low-pass"})
    min_correlation: float = field(default=0.3, metadata={
        "doc": "below this correlation of fit and signal the offset is not reported"})
    min_match: float = field(default=MIN_MATCH, metadata={
        "unit": "1", "doc": "an estimate whose match (correlation x peak margin: how sure the right offset "
        "was found) is lower is not applied (the stream is left out of aligned/) unless its stream is in "
        "accept_low_confidence; 0: no such check"})
    min_confidence: float = field(default=MIN_CONFIDENCE, metadata={
        "unit": "1", "doc": "likewise for the confidence (the match x 0.5 ms / uncertainty when the "
        "uncertainty exceeds 0.5 ms); 0: no such check"})
    accept_low_confidence: tuple[str, ...] = field(default=(), metadata={
        "doc": "streams whose estimate is applied even below min_match or min_confidence (also: ingest "
        "--accept-low-confidence STREAM)"})
    tracker_model: Literal["auto", "clock", "latency"] = field(default="auto", metadata={
        "doc": "clock: the tracker has its own clock (offset + drift); latency: its stamps are on the robot's "
        "clock (ROS host time) but late and batched (core/latency.py); auto: latency for a tracker read "
        "from a ROS bag, else clock"})
    tracker_rate_hz: float | None = field(default=None, metadata={
        "unit": "Hz", "doc": "latency model: the tracker's point rate (default: from the batch stamps)"})
    tracker_batch_gap_s: float | None = field(default=None, metadata={
        "unit": "s", "doc": "latency model: points closer than this are one batch (default: from the stamps)"})
    max_latency_s: float = field(default=1.0, metadata={
        "unit": "s", "doc": "latency model: latencies searched, -max..+max"})
    min_latency_confidence: float = field(default=0.5, metadata={
        "doc": "latency model: a latency of lower confidence is not applied unless "
        "apply_low_confidence_latency is set"})
    apply_low_confidence_latency: bool = field(default=False, metadata={
        "doc": "latency model: apply a latency below min_latency_confidence (with a warning)"})

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name in ("min_match", "min_confidence"):
                if not 0.0 <= v <= 1.0:
                    raise ValueError(f"{f.name} must lie in [0, 1], got {v}")
            elif isinstance(v, float) and not (math.isfinite(v) and v > 0):
                raise ValueError(f"{f.name} must be a positive number, got {v}")
        unknown = [s for s in self.accept_low_confidence if s not in DEVICE_STREAMS]
        if unknown:
            raise ValueError(f"accept_low_confidence: no stream '{unknown[0]}' (streams: {', '.join(DEVICE_STREAMS)})")


@dataclass
class ClockEstimate:
    """One device clock against the reference; ``offset_s`` None (with a ``reason``) when not estimable."""

    offset_s: float | None
    drift_ppm: float | None
    epoch_device_s: float
    method: str
    confidence: float
    residual_s: float | None
    n_samples: int
    reason: str | None = None
    manual: bool = False
    details: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.offset_s is not None

    def to_ref(self, t_dev_s: np.ndarray | float) -> np.ndarray:
        """Device times (s) on the reference clock (s)."""
        if self.offset_s is None:
            raise AlignmentError(f"no clock estimate: {self.reason}")
        t = np.asarray(t_dev_s, dtype=float)
        return t + self.offset_s + (self.drift_ppm or 0.0) * 1e-6 * (t - self.epoch_device_s)


def mapping_error_s(offset_s: float, drift_ppm: float, epoch_s: float,
                    true_offset_s: float, true_drift_ppm: float, true_epoch_s: float,
                    t_dev_s: np.ndarray) -> float:
    """Largest difference (s) between two clock mappings over the device times ``t_dev_s``."""
    t = np.asarray(t_dev_s, dtype=float)
    a = offset_s + drift_ppm * 1e-6 * (t - epoch_s)
    b = true_offset_s + true_drift_ppm * 1e-6 * (t - true_epoch_s)
    return float(np.max(np.abs(a - b)))


def map_times_ns(t_dev_ns: np.ndarray, offset_s: float, drift_ppm: float, epoch_device_s: float) -> np.ndarray:
    """int64 device nanoseconds on the reference clock, exact to a nanosecond for any clock base."""
    t = np.asarray(t_dev_ns, dtype=np.int64)
    if t.size:
        ends = np.array([t.min(), t.max()], dtype=np.float64) * 1e-9
        mapped = ends + offset_s + drift_ppm * 1e-6 * (ends - epoch_device_s)
        if not np.all(np.abs(mapped) < 9.2e9):
            raise AlignmentError(f"offset {offset_s!r} s puts the device times at {mapped.max():.4g} s on the "
                                 "reference clock, beyond int64 nanoseconds (+/-292 years)")
    dt = (t - _seconds_to_ns(epoch_device_s)).astype(np.float64)
    return t + np.int64(_seconds_to_ns(offset_s)) + np.round(drift_ppm * 1e-6 * dt).astype(np.int64)


def _seconds_to_ns(x: float) -> int:
    """Exact nanoseconds of a float number of seconds (x * 1e9 in floats loses ~100 ns near 1e9 s)."""
    whole = math.floor(x)
    return int(whole) * 1_000_000_000 + int(round((x - whole) * 1e9))


def match_confidence(correlation: float, peak: float, second: float) -> float:
    """How sure the fit is of having found the right offset (0..1): the correlation of fit and
    signal times the margin of the coarse peak over the best one outside its main lobe,
    ``1 - (1 - peak²)/(1 - second²)`` (the part of ``confidence`` before the uncertainty)."""
    margin = float(np.clip(1.0 - (1.0 - peak ** 2) / (1.0 - second ** 2), 0.0, 1.0)) if second < 1 else 0.0
    return float(np.clip(correlation, 0.0, 1.0) * margin)

