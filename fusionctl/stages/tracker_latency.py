"""The align step for a tracker stamped on the robot's clock but late (ROS bags): its latency.

``align_tracker`` maps the streams/ tracker table onto the robot clock with the latency of
``fusionctl.core.latency`` (batches re-timed, stale points nulled) and returns the
timing.json entry, shaped as every other stream's (``offset_s`` = -latency, drift 0), with
the latency's own figures. A latency below ``min_latency_confidence`` is not applied (the
tracker is left out of aligned/, as any stream whose clock is unknown) unless
``apply_low_confidence_latency`` is set; ``[timing] tracker_offset_s`` sets it by hand.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import polars as pl
from threadpoolctl import threadpool_limits

from fusionctl.core.latency import estimate_latency, stale_points
from fusionctl.core.timing.clock import ClockEstimate, TimingConfig
from fusionctl.io.rosbag import strictly_increasing
from fusionctl.io.schemas import column_family
from fusionctl.stages.align import clock_json, reference_motion

XYZ = column_family("tracker", "{i}")     # the SMR position columns (tracker frame, m)

METHOD = "latency: tracker/FK speed cross-correlation + soft-L1 rigid least-squares (batched stamps re-timed)"


def uses_latency(cfg: TimingConfig, tracker_report: dict[str, Any]) -> bool:
    """Whether the tracker is aligned by its latency: [timing] tracker_model, or auto for a ROS bag."""
    if cfg.tracker_model == "auto":
        return tracker_report.get("format") == "rosbag"
    return cfg.tracker_model == "latency"


def align_tracker(tracker: pl.DataFrame, robot: pl.DataFrame, kin, cfg: TimingConfig,
                  manual: dict[str, float]) -> tuple[pl.DataFrame | None, dict[str, Any], list[str]]:
    """(aligned tracker table or None, timing.json entry, warnings) for the latency model.
    ``manual`` holds [timing]'s tracker_* overrides (``offset_s``: -latency, s)."""
    base_ns = int(robot["t_ns"].min())
    ref = reference_motion(robot, kin, base_ns)
    t_stamp_ns = tracker["t_ns"].to_numpy().astype(np.int64)
    y = tracker.select(list(XYZ)).fill_null(np.nan).to_numpy().astype(float)
    t_stamp = (t_stamp_ns - base_ns) * 1e-9
    # one BLAS thread, as align_streams: the same bytes on every machine, and no oversubscription
    with threadpool_limits(limits=1, user_api="blas"):
        est = estimate_latency(ref.t, ref.p_tool, ref.R_tool, ref.valid, t_stamp, y,
                               smr_prior=np.asarray(kin.tool.smr_tool, float), rate_hz=cfg.tracker_rate_hz,
                               batch_gap_s=cfg.tracker_batch_gap_s, max_latency_s=cfg.max_latency_s,
                               min_speed_m_s=cfg.min_speed_m_s)
    epoch = float(0.5 * (int(t_stamp_ns.min()) + int(t_stamp_ns.max())) * 1e-9) if t_stamp_ns.size else 0.0
    details = {"latency_s": est.latency_s, "reference_source": ref.source, **est.details}
    if ref.note:
        details["reference_note"] = ref.note
    warnings: list[str] = []
    n = int(np.count_nonzero(est.used)) if est.used is not None else 0
    if "offset_s" in manual:
        clock = ClockEstimate(manual["offset_s"], 0.0, epoch, "manual (latency model)", 1.0, None,
                              int(tracker.height), manual=True,
                              details={"latency_s": -manual["offset_s"], "automatic": {
                                  "latency_s": est.latency_s, "confidence": est.confidence,
                                  **({"reason": est.reason} if est.reason else {})}})
    elif not est.ok:
        clock = ClockEstimate(None, None, epoch, METHOD, 0.0, None, 0, reason=est.reason, details=details)
    else:
        clock = ClockEstimate(round(-est.latency_s, 9), 0.0, epoch, METHOD, est.confidence, est.sigma_s, n,
                              details=details)
        if est.confidence < cfg.min_latency_confidence:
            what = (f"tracker latency {1e3 * est.latency_s:.1f} ms has confidence {est.confidence:.2f}, below "
                    f"[timing] min_latency_confidence {cfg.min_latency_confidence:g}")
            if cfg.apply_low_confidence_latency:
                warnings.append(f"{what}; applied because apply_low_confidence_latency is set: check the "
                                "evaluation's registration residuals")
                clock.details["low_confidence_applied"] = True
            else:
                clock.offset_s = clock.drift_ppm = None
                clock.reason = (f"{what}: not applied; set [timing] apply_low_confidence_latency = true to apply "
                                f"it, or tracker_offset_s = {-est.latency_s:.4f} to set it by hand")
    entry = clock_json(clock)
    if clock.offset_s is None:
        return None, entry, warnings
    t_dev = est.t_retimed if est.t_retimed is not None else t_stamp
    t_ref_ns = base_ns + np.rint((t_dev + clock.offset_s) * 1e9).astype(np.int64)
    if "offset_s" in manual and est.t_retimed is None:
        warnings.append("tracker: batches not re-timed (the automatic latency failed: "
                        f"{est.reason}); the manual latency is applied to the stamps as they are")
    stale = stale_points(y)
    out = pl.DataFrame({"t_ns": pl.Series("t_ns", t_ref_ns, dtype=pl.Int64),
                        "t_device_ns": pl.Series("t_device_ns", t_stamp_ns, dtype=pl.Int64),
                        **{c: np.where(stale, np.nan, y[:, i]) for i, c in enumerate("xyz")}})
    out = out.with_columns([pl.when(pl.col(c).is_nan()).then(None).otherwise(pl.col(c)).alias(c) for c in "xyz"])
    out = out.sort("t_ns", maintain_order=True)
    out = out.with_columns(pl.Series("t_ns", strictly_increasing(out["t_ns"].to_numpy()), dtype=pl.Int64))
    return out, entry, warnings
