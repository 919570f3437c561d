"""Clock offset and drift of every device against the robot controller's clock (arrays only).

Clock model (docs/timing.md), seconds::

    t_ref = t_dev + offset_s + drift_ppm * 1e-6 * (t_dev - epoch_device_s)

Modules, lowest first (none imports this package itself, so re-exporting them here makes
no cycle):

    clock         the clock model: ClockEstimate, map_times_ns, TimingConfig
    conditioning  zero-phase low-pass and gridding of sampled signals
    xcorr         the coarse search: masked normalised cross-correlation, its peak
    refine        the offset/drift least-squares fit and its uncertainty
    reference     the robot's TCP motion on a uniform grid (ReferenceMotion)
    signals       per-device signals against that motion (DeviceSignals)
    estimate      estimate_clock (arrays) and estimate_device (one device stream)

Reading the streams/ tables, run.toml's [timing] and writing timing.json are the stage's:
fusionctl.stages.align. A one-hour recording is 1.8 M reference samples: the reference is
built in blocks and the fit's spline keeps 8 bytes a knot and column (docs/timing.md
"Memory"). No file I/O here.
"""

from fusionctl.core.timing.clock import (
    DEVICE_STREAMS, MIN_CONFIDENCE, MIN_MATCH, REFERENCE, UNCERTAINTY_TARGET_S, ClockEstimate, TimingConfig,
    map_times_ns, mapping_error_s, match_confidence,
)
from fusionctl.core.timing.conditioning import lowpass
from fusionctl.core.timing.estimate import estimate_clock, estimate_device
from fusionctl.core.timing.reference import ReferenceMotion, fk_tcp_offset, poses_on_grid, tool_frames
from fusionctl.core.timing.signals import DeviceSignals
from fusionctl.core.timing.xcorr import masked_xcorr, parabolic_peak, second_peak

__all__ = [
    "DEVICE_STREAMS", "MIN_CONFIDENCE", "MIN_MATCH", "REFERENCE", "UNCERTAINTY_TARGET_S", "ClockEstimate",
    "DeviceSignals", "ReferenceMotion", "TimingConfig", "estimate_clock", "estimate_device", "fk_tcp_offset",
    "lowpass", "map_times_ns", "mapping_error_s", "masked_xcorr", "match_confidence", "parabolic_peak",
    "poses_on_grid", "second_peak", "tool_frames",
]
