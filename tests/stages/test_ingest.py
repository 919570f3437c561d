"""The ingest stage and `fusionctl ingest` / `fusionctl align` on run directories."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

from tests.support import TESTS

import numpy as np
import polars as pl
import pytest
from click.testing import CliRunner

from fusionctl.cli import cli
from fusionctl.errors import ConfigError, DataError
from fusionctl.io.parquet import read_metadata, read_table
from fusionctl.stages import ingest as stage
from fusionctl.stages import views
from fusionctl.stages.views import resample_views

HERE = TESTS
REAL = HERE / "fixtures" / "real"
RTDE = REAL / "rtde" / "ur10_ursim_125hz_official_client.csv"
MT46 = REAL / "xsens" / "MT46_01-000_00B42D4D.txt"
MT2022 = REAL / "xsens" / "MT2022_ACC_GYRO_ROT_MAT_COMMA_00B42D4B.txt"
MT40 = REAL / "xsens" / "MT_012005D6-000_sit_to_stand-000_00B421ED.txt"
Q = [f"actual_q_{i}" for i in range(6)]


def make_run(root: Path, files: dict[str, Path], *, robot: str = "ur10", devices: bool = True,
             extra: str = "") -> Path:
    """A run directory with ``files`` (device -> raw file) copied into raw/."""
    (root / "raw").mkdir(parents=True)
    doc = f'path = "standstill"\nrobot = "{robot}"\n' + extra
    for device, src in files.items():
        shutil.copy(src, root / "raw" / src.name)
        if devices:
            doc += f'[devices.{device}]\nfile = "raw/{src.name}"\n'
    (root / "run.toml").write_text(doc)
    return root


def ingest(*args: str):
    return CliRunner().invoke(cli, ["ingest", *args])


def test_real_fixtures(tmp_path):
    run = make_run(tmp_path / "r", {"robot": RTDE, "imu": MT46})
    res = ingest(str(run), "--view", "100", "--view", "490", "--view", "500")
    assert res.exit_code == 0, res.output
    robot, meta = read_table(run / "streams" / "robot.parquet", schema="robot")
    assert robot.shape == (100, 118) and robot["t_ns"][0] == 71_832_000_000 and robot["t_ns"][-1] == 72_624_000_000
    assert meta["source_sha256"] == {"raw/" + RTDE.name: hashlib.sha256(RTDE.read_bytes()).hexdigest()}
    assert meta["ingest"]["format"] == "rtde" and meta["ingest"]["format_detected"] is True
    assert meta["reader"] == {"format": "rtde", "options": {"gap_factor": 1.5}}
    assert len(meta["config_hash"]) == 64 and meta["version"] and meta["schema_version"] == 1
    imu, meta = read_table(run / "streams" / "imu.parquet", schema="imu")
    assert imu["packet_counter"].to_list() == [4097, 4098, 4099, 4100, 4101]
    assert imu["acc_x"][0] == 9.645108 and meta["ingest"]["rate_source"] == "header"
    # the IMU recording has 5 samples from another session: its clock cannot be estimated
    timing = json.loads((run / "timing.json").read_text())
    assert timing["reference"] == "robot" and timing["streams"]["robot"]["offset_s"] == 0.0
    assert timing["streams"]["imu"]["offset_s"] is None and "5 samples" in timing["streams"]["imu"]["reason"]
    assert "imu: clock offset not estimated" in res.stderr
    assert sorted(p.name for p in (run / "aligned").iterdir()) == [
        "resampled_100hz.parquet", "resampled_490hz.parquet", "resampled_500hz.parquet", "robot.parquet"]
    aligned, _ = read_table(run / "aligned" / "robot.parquet", schema="robot")
    assert aligned.columns[:2] == ["t_ns", "t_device_ns"] and aligned["t_ns"].equals(aligned["t_device_ns"])
    assert aligned.drop("t_device_ns").equals(robot)
    view, vmeta = read_table(run / "aligned" / "resampled_100hz.parquet", schema="resampled")
    # 0.792 s span at 100 Hz: 80 grid points from the first robot sample
    assert view.height == 80 and view["t_ns"][1] - view["t_ns"][0] == 10_000_000
    assert view["t_ns"][0] == 71_832_000_000
    assert view["robot.actual_q_0"].to_numpy() == pytest.approx(robot["actual_q_0"][0])   # standing still
    assert vmeta["rate_hz"] == 100.0 and vmeta["methods"]["robot.actual_q_0"] == "interp"
    assert vmeta["units"]["robot.actual_q_0"] == "rad"
    assert list(vmeta["source_sha256"]) == [f"raw/{RTDE.name}"]    # the imu is not in the view
    v500 = pl.read_parquet(run / "aligned" / "resampled_500hz.parquet")
    assert v500.height == 397 and not v500["robot.gap"].any()
    assert f"{run}" in res.output and "robot" in res.output and "125 Hz" in res.output


@pytest.mark.parametrize("xsens_file, check", [
    (MT2022, lambda rep: rep["rate_source"] == "assumed" and rep["time_base"] == "PacketCounter / rate"),
    (MT40, lambda rep: rep["packets_missing"] == 68 and rep["missing_packets"][:2] == [35169, 35176]),
])
def test_every_xsens_fixture_ingests(tmp_path, xsens_file, check):
    run = make_run(tmp_path / "r", {"robot": RTDE, "imu": xsens_file})
    res = ingest(str(run))
    assert res.exit_code == 0, res.output
    rep = read_metadata(run / "streams" / "imu.parquet")["ingest"]
    assert check(rep)


def test_orientation_only_xsens_export_ingests_and_says_why_it_is_not_aligned(tmp_path):
    """The 40 Hz MT Manager export holds orientation matrices only, no acceleration. Such an IMU
    is aligned from its rotation; this robot log stands still, so timing.json says that, and
    the stream itself is read completely."""
    run = make_run(tmp_path / "r", {"robot": RTDE, "imu": MT40})
    res = ingest(str(run), "--view", "100")
    assert res.exit_code == 0, res.output
    imu, meta = read_table(run / "streams" / "imu.parquet", schema="imu")
    assert imu.height == 1459 and meta["ingest"]["rate_hz"] == 40.0
    assert imu.columns == ["t_ns", "packet_counter", "mat_11", "mat_21", "mat_31", "mat_12", "mat_22", "mat_32",
                           "mat_13", "mat_23", "mat_33"]
    # time base PacketCounter / 40 Hz; the first row of the file: 35166, Mat[1][1] -0.099890, Mat[2][1] -0.036878
    assert imu["t_ns"][0] == 35166 * 25_000_000 and imu["packet_counter"][0] == 35166
    assert imu["mat_11"][0] == -0.09989 and imu["mat_21"][0] == -0.036878 and imu["mat_33"][0] == -0.047036
    entry = json.loads((run / "timing.json").read_text())["streams"]["imu"]
    assert entry["offset_s"] is None and entry["confidence"] == 0.0 and entry["manual"] is False
    assert entry["method"] == "xcorr imu angular speed from orientation (mat_*)"
    assert entry["reason"] == ("no rotation: the robot never turns the imu faster than 0.02 rad/s during the robot "
                               "recording (max 0 rad/s); without acceleration the imu is aligned from its rotation")
    assert entry["epoch_device_s"] == pytest.approx(0.5 * (imu["t_ns"][0] + imu["t_ns"][-1]) * 1e-9, abs=1e-9)
    assert "imu: clock offset not estimated (no rotation" in res.stderr and "imu_offset_s" in res.stderr
    assert not (run / "aligned" / "imu.parquet").exists()
    assert not any(c.startswith("imu.") for c in pl.read_parquet_schema(run / "aligned" / "resampled_100hz.parquet"))


def _turning_run(root: Path, *, offset_s: float) -> Path:
    """20 s of a UR5e turning its base joint (RTDE actual_q at 500 Hz) and a 100 Hz Xsens export of
    orientation quaternions only (Quat_q0..q3, the sensing unit's imu frame in a navigation frame
    turned 25 deg from the base), on an IMU clock with t_ref = t_imu + offset_s."""
    from scipy.spatial.transform import Rotation

    from fusionctl.core.kinematics import RobotKinematics
    from fusionctl.robots import load_robot, load_tool

    kin = RobotKinematics(load_robot("ur5e"), tool=load_tool("sensing-unit"))
    home = np.array([0.0, -1.9, 1.9, -1.5707963, -1.5707963, 0.0])

    def q_at(t):      # base joint: two incommensurate sines, up to ~0.6 rad/s
        q = np.tile(home, (t.size, 1))
        q[:, 0] += 0.3 * np.sin(2 * np.pi * t / 6.0) + 0.1 * np.sin(2 * np.pi * t / 2.3)
        return q

    (root / "raw").mkdir(parents=True)
    t_r = np.arange(0.0, 20.0, 0.002)
    q = q_at(t_r)
    rows = [f"{float(100.0 + t)!r} " + " ".join(repr(float(v)) for v in qk) for t, qk in zip(t_r, q)]
    (root / "raw" / "rtde.csv").write_bytes(("timestamp " + " ".join(Q) + "\r\r\n" + "\r\r\n".join(rows)
                                             + "\r\r\n").encode())
    t_i = np.arange(0.5, 19.5, 0.01)                       # IMU sample times on the robot clock (s)
    R = Rotation.from_euler("z", 25, degrees=True) * Rotation.from_matrix(kin.poses(q_at(t_i), "imu")[:, :3, :3])
    quat = R.as_quat()                                     # x y z w
    stf = np.round((100.0 + t_i - offset_s) * 1e4).astype(np.int64)   # SampleTimeFine: 10 kHz ticks
    lines = [f"{k % 65536:05d}\t{s}\t{w:.6f}\t{x:.6f}\t{y:.6f}\t{z:.6f}\n"
             for k, (s, (x, y, z, w)) in enumerate(zip(stf, quat))]
    (root / "raw" / "MT_00B4F00D-000.txt").write_text(
        "// Start Time: Unknown\n// Update Rate: 100.0Hz\n// Filter Profile: general (39.1)\n"
        "// Firmware Version: 1.8.2\nPacketCounter\tSampleTimeFine\tQuat_q0\tQuat_q1\tQuat_q2\tQuat_q3\n"
        + "".join(lines))
    (root / "run.toml").write_text('path = "turning"\nrobot = "ur5e"\n[devices.robot]\nfile = "raw/rtde.csv"\n'
                                   '[devices.imu]\nfile = "raw/MT_00B4F00D-000.txt"\n')
    return root


def test_quaternion_only_imu_is_aligned_from_its_rotation(tmp_path):
    run = _turning_run(tmp_path / "turning", offset_s=-0.75)
    res = ingest(str(run), "--view", "100")
    assert res.exit_code == 0, res.output
    entry = json.loads((run / "timing.json").read_text())["streams"]["imu"]
    assert entry["method"].startswith("xcorr imu angular speed from orientation (quat_*) + least-squares")
    # noise-free but for the 6 decimals of the export: within 20 us (measured 0.2 us, 0.08 ppm)
    assert entry["offset_s"] == pytest.approx(-0.75, abs=2e-5) and abs(entry["drift_ppm"]) < 2.0
    assert entry["confidence"] > 0.9 and entry["reference_source"] == "fk"
    imu, meta = read_table(run / "aligned" / "imu.parquet", schema="imu")
    assert meta["timing"]["offset_s"] == entry["offset_s"]
    lag = (imu["t_ns"] - imu["t_device_ns"]).to_numpy()
    assert np.abs(lag + 750_000_000).max() < 50_000                   # ns: offset and drift over 19 s
    view = pl.read_parquet(run / "aligned" / "resampled_100hz.parquet")
    assert view["imu.quat_w"].drop_nulls().len() > 1800 and not view["imu.gap"][500:1500].any()


def test_ingest_twice_byte_identical(tmp_path):
    run = make_run(tmp_path / "r", {"robot": RTDE, "imu": MT46})
    assert ingest(str(run)).exit_code == 0
    first = {p.relative_to(run): p.read_bytes() for p in run.rglob("*") if p.is_file()}
    assert ingest(str(run)).exit_code == 0
    second = {p.relative_to(run): p.read_bytes() for p in run.rglob("*") if p.is_file()}
    assert first == second and Path("streams/robot.parquet") in first


def test_format_override_and_bad_format(tmp_path):
    run = make_run(tmp_path / "r", {"robot": RTDE})
    doc = (run / "run.toml").read_text() + 'format = "xsens"\n'
    (run / "run.toml").write_text(doc)
    res = ingest(str(run))
    assert res.exit_code == 1 and "holds imu data, but run.toml names it device 'robot'" in res.stderr
    assert ingest(str(run), "--format", "robot=rtde").exit_code == 0
    res = ingest(str(run), "--format", "robot=rtd")
    assert res.exit_code == 2 and "Did you mean 'rtde'" in res.stderr
    res = ingest(str(run), "--format", "arm=rtde")
    assert res.exit_code == 2 and "unknown device in --format 'arm'" in res.stderr
    res = ingest(str(run), "--format", "robot")
    assert res.exit_code == 2 and "DEVICE=FORMAT" in res.stderr


@pytest.mark.parametrize("jobs", [
    "1",
    pytest.param("2", marks=pytest.mark.slow),      # spawns worker processes (each imports fusionctl)
])
def test_several_runs_one_failing(tmp_path, jobs):
    good = make_run(tmp_path / "good", {"robot": RTDE})
    bad = make_run(tmp_path / "bad", {"robot": HERE / "bad_inputs" / "rtde_backwards.csv"})
    res = ingest(str(bad), str(good), "--jobs", jobs)
    assert res.exit_code == 1
    assert f"failed: {bad}" in res.stderr and "line 7" in res.stderr and "1 of 2 runs failed" in res.stderr
    assert (good / "timing.json").is_file() and not (bad / "streams").exists()
    out = json.loads(ingest(str(good), "--json").stdout)
    assert out[0]["reports"]["robot"]["rows"] == 100


def test_view_option(tmp_path):
    """No view by default; --view (or its old name --rate) writes exactly the rates asked for."""
    run = make_run(tmp_path / "r", {"robot": RTDE})
    res = ingest(str(run))
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in (run / "aligned").iterdir()) == ["robot.parquet"]
    assert "no views written" in res.output
    res = ingest(str(run), "--view", "250", "--rate", "62.5")
    assert res.exit_code == 0, res.output
    names = sorted(p.name for p in (run / "aligned").glob("resampled_*"))
    assert names == ["resampled_250hz.parquet", "resampled_62.5hz.parquet"]
    assert "views at 62.5, 250 Hz" in res.output
    v = pl.read_parquet(run / "aligned" / "resampled_62.5hz.parquet")
    assert v["t_ns"][1] - v["t_ns"][0] == 16_000_000
    res = ingest(str(run), "--view", "-5")
    assert res.exit_code == 2 and "key 'rate'" in res.stderr and "positive number of Hz" in res.stderr
    res = ingest(str(run), "--view", "20000")
    assert res.exit_code == 2 and "above 10000 Hz" in res.stderr
    assert names == sorted(p.name for p in (run / "aligned").glob("resampled_*"))    # nothing half-written


def test_raw_folder_without_devices_table(tmp_path):
    run = make_run(tmp_path / "r", {"robot": RTDE, "imu": MT46}, devices=False)
    res = ingest(str(run))
    assert res.exit_code == 0, res.output
    assert read_metadata(run / "streams" / "imu.parquet")["ingest"]["format"] == "xsens"
    shutil.copy(RTDE, run / "raw" / "second.csv")
    res = ingest(str(run))
    assert res.exit_code == 1 and "two files claim the same device 'robot'" in res.stderr


def test_same_file_for_two_devices(tmp_path):
    run = make_run(tmp_path / "r", {"robot": RTDE})
    (run / "run.toml").write_text((run / "run.toml").read_text()
                                  + f'[devices.tracker]\nfile = "raw/{RTDE.name}"\nformat = "tracker-csv"\n')
    with pytest.raises(DataError, match="two devices claim the same file"):
        stage.ingest_run(run)
    (run / "run.toml").write_text('path = "x"\nrobot = "ur10"\n[devices.arm]\nfile = "raw/x.csv"\n')
    with pytest.raises(ConfigError, match="unknown device 'arm'"):
        stage.ingest_run(run)


def _still_run(root: Path, with_imu: bool = True) -> Path:
    """A 20 s standstill: RTDE at 125 Hz and a 100 Hz Xsens file on overlapping clocks."""
    (root / "raw").mkdir(parents=True)
    rows = [f"{100 + 0.008 * k!r} " + " ".join(repr(v) for v in [0.1, -1.5, 1.2, -0.3, 1.57, 0.0])
            for k in range(2500)]
    (root / "raw" / "rtde.csv").write_bytes(("timestamp " + " ".join(Q) + "\r\r\n" + "\r\r\n".join(rows)
                                             + "\r\r\n").encode())
    doc = 'path = "still"\nrobot = "ur5e"\n[devices.robot]\nfile = "raw/rtde.csv"\n'
    if with_imu:
        rng = np.random.default_rng(0)
        head = ("// Start Time: Unknown\n// Update Rate: 100.0Hz\n// Filter Profile: general (39.1)\n"
                "// Firmware Version: 1.8.2\nPacketCounter\tSampleTimeFine\tAcc_X\tAcc_Y\tAcc_Z\n")
        lines = [f"{(65000 + k) % 65536:05d}\t{1_000_000 + 100 * k}\t{rng.normal(0, 0.01):.6f}\t"
                 f"{rng.normal(0, 0.01):.6f}\t{-9.81 + rng.normal(0, 0.01):.6f}\n" for k in range(2000)]
        (root / "raw" / "MT_00B4F00D-000.txt").write_text(head + "".join(lines))
        doc += '[devices.imu]\nfile = "raw/MT_00B4F00D-000.txt"\n'
    (root / "run.toml").write_text(doc)
    return root


def test_no_motion_still_ingests_and_says_why(tmp_path):
    run = _still_run(tmp_path / "still")
    result = stage.ingest_run(run)
    imu = result.timing["streams"]["imu"]
    assert imu["offset_s"] is None and "no motion" in imu["reason"]
    assert result.reports["imu"]["packet_counter_wraps"] == 1
    assert list(result.aligned) == ["robot"] and any("imu_offset_s" in w for w in result.warnings)
    robot_only = stage.ingest_run(_still_run(tmp_path / "alone", with_imu=False))
    assert list(robot_only.timing["streams"]) == ["robot"]
    # its run.toml names no tool: the only warning says the default is used
    assert [w.split(":")[0] for w in robot_only.warnings] == ["run.toml names no tool"]


def test_align_with_a_manual_offset(tmp_path):
    run = _still_run(tmp_path / "still")
    stage.ingest_run(run)
    streams_before = (run / "streams" / "imu.parquet").read_bytes()
    (run / "run.toml").write_text((run / "run.toml").read_text() + "[timing]\nimu_offset_s = 0.25\n")
    res = CliRunner().invoke(cli, ["align", str(run), "--view", "100"])
    assert res.exit_code == 0, res.output
    timing = json.loads((run / "timing.json").read_text())["streams"]["imu"]
    assert timing["offset_s"] == 0.25 and timing["manual"] is True
    imu, meta = read_table(run / "aligned" / "imu.parquet", schema="imu")
    assert (imu["t_ns"] - imu["t_device_ns"]).to_list() == [250_000_000] * imu.height
    assert imu["t_device_ns"][0] == 1_000_000 * 100_000        # SampleTimeFine ticks x 100 us
    assert meta["timing"]["offset_s"] == 0.25
    view = pl.read_parquet(run / "aligned" / "resampled_100hz.parquet")
    assert "imu.acc_z" in view.columns and view["imu.acc_z"].drop_nulls().mean() == pytest.approx(-9.81, abs=0.01)
    assert (run / "streams" / "imu.parquet").read_bytes() == streams_before     # raw not re-read
    (run / "run.toml").write_text((run / "run.toml").read_text() + "imu_ofset_s = 1.0\n")
    res = CliRunner().invoke(cli, ["align", str(run)])
    assert res.exit_code == 2 and "timing.imu_ofset_s" in res.stderr


def test_align_needs_an_ingested_run(tmp_path):
    run = make_run(tmp_path / "r", {"robot": RTDE})
    res = CliRunner().invoke(cli, ["align", str(run)])
    assert res.exit_code == 1 and "run not ingested" in res.stderr


def test_views_in_column_groups_equal_one_resampling_call(tmp_path, monkeypatch):
    """The views are resampled a few robot columns at a time (memory); with NaN in an optional
    robot column (which makes the robot absent there) the pieces still equal one call."""
    lines = RTDE.read_bytes().decode().split("\r\r\n")
    names = lines[0].split(" ")
    j = names.index("actual_current_3")
    rows = [ln.split(" ") for ln in lines[1:] if ln]
    for k in (30, 31, 32, 33, 34, 60):
        rows[k][j] = "nan"
    raw = tmp_path / "rtde.csv"
    raw.write_bytes(("\r\r\n".join([lines[0]] + [" ".join(r) for r in rows]) + "\r\r\n").encode())
    run = make_run(tmp_path / "r", {"robot": raw})
    monkeypatch.setattr(views, "VIEW_GROUP_COLUMNS", 7)
    stage.ingest_run(run, rates=(100.0, 500.0))
    robot = pl.read_parquet(run / "aligned" / "robot.parquet")
    for rate in (100, 500):
        mine = pl.read_parquet(run / "aligned" / f"resampled_{rate}hz.parquet")
        one = resample_views({"robot": robot}, float(rate))
        assert mine.columns == one.columns
        assert mine.equals(one)
        assert mine["robot.gap"].any() and mine["robot.actual_q_0"].null_count() > 0
    assert len(views.column_groups([c for c in robot.columns if c not in ("t_ns", "t_device_ns")], 7)) > 10


def test_column_groups_keep_vectors_together():
    cols = ["a_0", "a_1", "a_2", "b", "c_0", "c_1", "c_2", "c_3", "c_4", "c_5", "d"]
    groups = views.column_groups(cols, 4)
    assert groups == [["a_0", "a_1", "a_2", "b"], ["c_0", "c_1", "c_2", "c_3", "c_4", "c_5"], ["d"]]
    assert sum(groups, []) == cols


def test_ingest_reports_each_step_as_a_progress_note_and_prints_nothing(tmp_path, capsys):
    from fusionctl.progress import ProgressEvent

    events: list[ProgressEvent] = []
    stage.ingest_run(_still_run(tmp_path / "still"), progress=events.append)
    assert events and all(isinstance(e, ProgressEvent) and e.stage == "ingest" and e.kind == "note"
                          for e in events)
    assert events[0].message.startswith("reading ") and any(e.message.startswith("aligning clocks") for e in events)
    assert capsys.readouterr().out == ""
