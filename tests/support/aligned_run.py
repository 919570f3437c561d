"""A tiny hand-made ingested run on disk for the estimator tests (independent of simulate/ingest).

The streams are fusionctl.testing's (the plugin authors' hand-made run): the arm moves
smoothly near a tool-down pose; a "true" robot (the nominal model plus the given
calibration) produces every signal exactly. ``make_run`` writes them as an ingested run
folder (run.toml, aligned/*.parquet, optionally calibration.toml).
"""

from __future__ import annotations

from pathlib import Path

from fusionctl.core.robot import Calibration
from fusionctl.io.parquet import write_table
from fusionctl.robots import calibration_to_toml
from fusionctl.rundir import write_run_toml
from fusionctl.testing import AMP, FREQ, Q0, SERVO_LAG_S, Truth, joint_motion, synthetic_streams

def make_run(root: Path, *, duration_s: float = 2.0, calibration: Calibration | None = None,
             robot: str = "ur5e", streams=("robot", "optical", "imu"), t0_ns: int = 1_000_000_000,
             write_calibration: bool = False, optical_slip_s_per_m: float = 0.0) -> Truth:
    """Write run.toml and aligned/{robot,optical,imu}.parquet under ``root``; return the truth.

    ``optical_slip_s_per_m``: the optical sensors under-read by this times their transverse
    speed (the simulator's speckle decorrelation model, 1/0.75 m/s by default there).
    """
    root.mkdir(parents=True, exist_ok=True)
    doc = {"path": "synthetic", "robot": robot, "tool": "sensing-unit", "repetition": 1,
           "feed_mm_s": 50.0, "simulated": True, "calibration": ""}
    if write_calibration and calibration is not None:
        (root / "calibration.toml").write_text(calibration_to_toml(calibration))
        doc["calibration"] = "calibration.toml"
    write_run_toml(root, doc)

    tables, truth = synthetic_streams(duration_s=duration_s, calibration=calibration, robot=robot,
                                      streams=streams, t0_ns=t0_ns, optical_slip_s_per_m=optical_slip_s_per_m)
    for name, table in tables.items():
        write_table(table, root / "aligned" / f"{name}.parquet")
    return truth


__all__ = ["AMP", "FREQ", "Q0", "SERVO_LAG_S", "Truth", "joint_motion", "make_run"]
