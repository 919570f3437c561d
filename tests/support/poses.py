"""Pose-table runs over the real IPA UR10 tables (tests/fixtures/real/ipa-ur10), for the tests."""

from __future__ import annotations

import shutil
from pathlib import Path

from tests.support import REAL

IPA = REAL / "ipa-ur10"
SERIES = {"A": IPA / "Series_A" / "measurements_grid.csv",
          "B": IPA / "Series_B" / "measurements_joint_configurations.csv"}


def pose_run(root: Path, series: str, *, name: str | None = None, options: str = "",
             fmt: str = "ipa-poses") -> Path:
    """A pose-table run folder ``root/<name>`` holding a copy of Series ``series``."""
    run = root / (name or f"series-{series.lower()}")
    (run / "raw").mkdir(parents=True)
    shutil.copy(SERIES[series], run / "raw" / "poses.csv")
    (run / "run.toml").write_text(
        f'path = "static-{series.lower()}"\nrobot = "ur10"\ntool = "tmac"\n\n'
        f'[devices.poses]\nfile = "raw/poses.csv"\nformat = "{fmt}"\n' + options)
    return run
