"""Clock estimation on simulated runs of every path of the paper campaign, scored against truth.

Each run is simulated once per module (``fusionctl simulate`` through the CLI), read with
the vendor-format readers, aligned, and scored as the largest mapping error over each
device's samples against truth.parquet's ``fusionctl.truth`` ``clocks``. The 0.5 ms target
holds for the tracker and the IMU; the optical sensors (Table 2: 7 mm/s white noise at
490 Hz) are noise-limited on these 4-8 s runs (Cramér-Rao bound 0.3-0.7 ms, docs/timing.md),
so for them the test holds the estimate to its own stated uncertainty.
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from click.testing import CliRunner

from fusionctl.cli import cli
from fusionctl.core.kinematics import RobotKinematics
from fusionctl.core.timing.clock import mapping_error_s
from fusionctl.io import detect
from fusionctl.io.parquet import read_table
from fusionctl.robots import load_robot, load_tool
from fusionctl.rundir import RunDir
from fusionctl.stages.views import resample_views
from fusionctl.stages.align import align_streams

pytestmark = pytest.mark.slow

TARGET_S = 5e-4
STRESS = ["clocks.imu_offset_s=-5.0", "clocks.imu_drift_ppm=100.0",
          "clocks.optical_offset_s=5.0", "clocks.optical_drift_ppm=-100.0",
          "clocks.tracker_offset_s=4.5", "clocks.tracker_drift_ppm=100.0"]
RUNS = {  # label: (path, feed mm/s, seed, extra --set)
    "triangle_50": ("triangle", 50.0, 1, []),
    "triangle_150": ("triangle", 150.0, 2, []),
    "circle_150": ("circle", 150.0, 3, []),
    "iso_150": ("iso", 150.0, 4, []),
    "calibration": ("calibration", 100.0, 5, ["path.calibration_poses=16"]),
    "triangle_150_stress": ("triangle", 150.0, 6, STRESS),
}


def _read_streams(run: Path, scratch: Path) -> tuple[dict[str, pl.DataFrame], dict]:
    doc = tomllib.loads((run / "run.toml").read_text())
    out = {}
    for name, dev in doc["devices"].items():
        stream = detect.read(run / dev["file"], name, dev["format"], dev.get("options"))
        if stream.table is not None:
            out[name] = stream.table
        else:  # large inputs stream into Parquet
            dest = scratch / f"{run.name}-{name}.parquet"
            stream.write(dest, {})
            out[name] = read_table(dest)[0]
    return out, doc


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    root = tmp_path_factory.mktemp("timing-sim")
    kins: dict = {}
    out = {}
    for label, (path, feed, seed, sets) in RUNS.items():
        args = ["simulate", "--path", path, "--feed", str(feed), "--reps", "1", "--seed", str(seed),
                "--out", str(root / label)]
        for s in sets:
            args += ["--set", s]
        res = CliRunner().invoke(cli, args)
        assert res.exit_code == 0, res.output
        run = next((root / label).glob("*/run.toml")).parent
        streams, doc = _read_streams(run, root)
        key = (doc["robot"], doc["tool"])
        if key not in kins:
            kins[key] = RobotKinematics(load_robot(doc["robot"]), tool=load_tool(doc["tool"]))
        aligned, timing = align_streams(streams, kins[key], manual=doc.get("timing"))
        clocks = read_table(RunDir(run).truth, columns=["t_ns"])[1]["truth"]["clocks"]
        errors = {}
        for name in ("imu", "optical", "tracker"):
            e, c = timing["streams"][name], clocks[name]
            assert e["offset_s"] is not None, (label, name, e.get("reason"))
            t_dev = streams[name]["t_ns"].to_numpy() * 1e-9
            errors[name] = mapping_error_s(e["offset_s"], e["drift_ppm"], e["epoch_device_s"],
                                           c["offset_s"], c["drift_ppm"], c["epoch_device_s"], t_dev)
        out[label] = {"errors": errors, "timing": timing, "clocks": clocks, "aligned": aligned,
                      "streams": streams}
    return out


@pytest.mark.parametrize("label", list(RUNS))
def test_tracker_and_imu_within_half_a_millisecond(results, label):
    errs = results[label]["errors"]
    assert errs["tracker"] < TARGET_S, errs
    assert errs["imu"] < TARGET_S, errs


@pytest.mark.parametrize("label", list(RUNS))
def test_optical_within_its_stated_uncertainty(results, label):
    err = results[label]["errors"]["optical"]
    e = results[label]["timing"]["streams"]["optical"]
    assert err < max(TARGET_S, 3.0 * e["mapping_sigma_s"]), (err, e["mapping_sigma_s"])
    assert err < 2e-3
    # the confidence says when the estimate is less certain than the target
    if e["mapping_sigma_s"] > TARGET_S:
        assert e["confidence"] < 1.0


def test_offsets_of_five_seconds_and_100_ppm_are_found(results):
    r = results["triangle_150_stress"]
    for name in ("imu", "optical", "tracker"):
        assert abs(r["clocks"][name]["offset_s"]) >= 4.5 and abs(r["clocks"][name]["drift_ppm"]) == 100.0
        e = r["timing"]["streams"][name]
        assert e["search_range_s"] == 5.0 and e["confidence"] > 0.5


def test_timing_json_and_aligned_views(results):
    r = results["circle_150"]
    json.dumps(r["timing"], allow_nan=False)
    aligned = r["aligned"]
    assert set(aligned) == {"robot", "imu", "optical", "tracker"}
    for name, df in aligned.items():
        assert df.height == r["streams"][name].height and df["t_ns"].is_sorted()
    # the aligned IMU matches the truth clock to within the estimate's error
    c = r["clocks"]["imu"]
    t_dev = aligned["imu"]["t_device_ns"].to_numpy() * 1e-9
    true_ref = t_dev + c["offset_s"] + c["drift_ppm"] * 1e-6 * (t_dev - c["epoch_device_s"])
    assert np.abs(aligned["imu"]["t_ns"].to_numpy() * 1e-9 - true_ref).max() < TARGET_S
    view = resample_views(aligned, 100.0)
    assert {"imu.acc_x", "optical.distance_1", "tracker.x", "robot.actual_q_0", "tracker.gap"} <= set(view.columns)
    # tracker dropouts stay gaps; the tracker's span is covered otherwise
    assert view["tracker.gap"].sum() < view.height
