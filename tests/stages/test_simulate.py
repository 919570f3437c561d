"""`fusionctl simulate`: formats, truth, plausibility against the paper, determinism, bad input.

Raw files are parsed independently here (plain Python / polars), not with fusionctl's readers,
and every physical check derives the expected value from truth.parquet by its own route.
"""

import filecmp
import json
import math
import shutil
import tomllib
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow.parquet as pq
import pytest
from tests.support.slow import slow_setup
from click.testing import CliRunner

from fusionctl.cli import cli
from fusionctl.core.kinematics import GRAVITY, dh_forward
from fusionctl.core.robot import Calibration
from fusionctl.rundir import RunDir, read_run_toml
from fusionctl.robots import load_robot, load_tool
from fusionctl.sim import load_simulate_spec, parse_simulate, simulate_campaign
from fusionctl.sim.spec import TABLE2_ENCODER_RAD, TABLE2_IMU_M_S2

ROOT = Path(__file__).resolve().parents[2]
PIPELINE = """\
name = "small"
robot = "ur5e"
tool = "sensing-unit"

[simulate]
seed = 7

[[simulate.runs]]
path = "triangle"
feed_mm_s = 150.0
repetitions = 2
"""
# A run that exercises the corners of the model: dwell at waypoints (to see overshoot settle),
# an IMU tick counter that wraps, extreme clock offsets and drifts, an ideal optical sensor.
SPECIAL = PIPELINE.replace("repetitions = 2", "repetitions = 1") + """
[simulate.path]
dwell_s = 0.3
[simulate.clocks]
controller_start_s = 429498.0
imu_offset_s = 5.0
imu_drift_ppm = 100.0
optical_offset_s = 5.0
optical_drift_ppm = -100.0
tracker_offset_s = 4.5
tracker_drift_ppm = 80.0
[simulate.optical]
scale_error = 0.0
low_speed_bias = 0.0
decorrelation_speed_m_s = 1e9
noise_m_s = 0.0
"""


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
@slow_setup
def campaign(tmp_path_factory):
    root = tmp_path_factory.mktemp("sim")
    pipe = _write(root / "small.toml", PIPELINE)
    runs = simulate_campaign(pipe, root / "out")
    return root, pipe, runs


@pytest.fixture(scope="module")
@slow_setup
def special(tmp_path_factory):
    root = tmp_path_factory.mktemp("special")
    (run,) = simulate_campaign(_write(root / "special.toml", SPECIAL), root / "out")
    return run


# --- independent readers -----------------------------------------------------------------------

def read_rtde(run: Path) -> tuple[list[str], np.ndarray, list[list[str]]]:
    text = (run / "raw" / "rtde.csv").read_bytes().decode("ascii")
    lines = text.split("\r\r\n")
    assert lines[-1] == ""                      # every line, the last too, ends in \r\r\n
    header = lines[0].split(" ")
    tokens = [ln.split(" ") for ln in lines[1:-1]]
    return header, np.array([[float(x) for x in row] for row in tokens]), tokens


def col(header, data, name, n=None):
    if n is None:
        return data[:, header.index(name)]
    return np.column_stack([data[:, header.index(f"{name}_{i}")] for i in range(n)])


def read_xsens(run: Path) -> tuple[list[str], pl.DataFrame]:
    (path,) = (run / "raw").glob("MT_*-000.txt")
    lines = path.read_text().splitlines()
    head = [ln for ln in lines if ln.startswith("// ")]
    df = pl.read_csv(path, separator="\t", comment_prefix="//", schema_overrides={"PacketCounter": pl.String})
    return head, df


def read_optical(run: Path) -> pl.DataFrame:
    return pl.read_csv(run / "raw" / "optical.csv", comment_prefix="#")


def read_tracker(run: Path) -> pl.DataFrame:
    return pl.read_csv(run / "raw" / "tracker.csv", separator=";", comment_prefix="#")


def truth_of(run: Path) -> tuple[pl.DataFrame, dict]:
    meta = json.loads(pq.read_schema(RunDir(run).truth).metadata[b"fusionctl.truth"])
    return pl.read_parquet(RunDir(run).truth), meta


def to_ref(clock: dict, t_dev: np.ndarray) -> np.ndarray:
    return t_dev + clock["offset_s"] + clock["drift_ppm"] * 1e-6 * (t_dev - clock["epoch_device_s"])


def true_dh(meta):
    robot = load_robot("ur5e")
    cal = meta["true_calibration"]
    return robot.calibrated(Calibration(robot="ur5e", delta_theta=tuple(cal["delta_theta"]),
                                        delta_a=tuple(cal["delta_a"]), delta_d=tuple(cal["delta_d"]),
                                        delta_alpha=tuple(cal["delta_alpha"]))).dh


def true_frames(truth, meta, T_tool_child):
    """Poses (N, 4, 4) of a frame fixed in the tool, by the plain DH product of the true robot."""
    dh = true_dh(meta)
    T_ft = np.array(meta["tool"]["T_flange_tool"])
    q = truth.select([f"q_{i}" for i in range(6)]).to_numpy()
    return np.array([dh_forward(dh, qk) @ T_ft @ T_tool_child for qk in q])


# --- layout and formats -------------------------------------------------------------------------

def test_campaign_layout_run_toml_and_campaign_json(campaign):
    root, pipe, runs = campaign
    out = root / "out"
    assert [r.name for r in runs] == ["triangle_f150_r01", "triangle_f150_r02"]
    assert sorted(p.name for p in out.iterdir()) == ["campaign.json", "pipeline.toml", *[r.name for r in runs]]
    assert (out / "pipeline.toml").read_text() == pipe.read_text()
    doc = json.loads((out / "campaign.json").read_text())
    assert [(e["name"], e["path"], e["feed_mm_s"], e["repetition"], e["seed"]) for e in doc["runs"]] == [
        ("triangle_f150_r01", "triangle", 150.0, 1, 7), ("triangle_f150_r02", "triangle", 150.0, 2, 7)]
    info = read_run_toml(runs[1])
    assert (info.path, info.feed_mm_s, info.repetition, info.robot, info.tool, info.seed, info.simulated) == (
        "triangle", 150.0, 2, "ur5e", "sensing-unit", 7, True)
    assert {k: d.format for k, d in info.devices.items()} == {
        "robot": "rtde", "imu": "xsens", "optical": "optical-daq", "tracker": "tracker-csv"}
    for dev in info.devices.values():
        assert dev.file.is_file() and dev.file.parent == runs[1] / "raw"
    # run.toml carries no physics: the simulation's parameters live in truth/, for scoring only
    assert "simulation" not in info.raw and "simulation" not in tomllib.loads((runs[1] / "run.toml").read_text())
    sim = tomllib.loads(RunDir(runs[1]).simulation_toml.read_text())["simulation"]
    assert sim["joints"]["damping_ratio"] == 0.07 and sim["realism"] == "matched" and "held_out" not in sim
    assert RunDir(runs[1]).truth == runs[1] / "truth" / "truth.parquet" and RunDir(runs[1]).truth.is_file()
    assert not (runs[1] / "truth.parquet").exists()
    assert not list(root.glob("**/.tmp-*"))


def test_rtde_file_is_what_the_official_client_writes(campaign):
    run = campaign[2][0]
    header, data, tokens = read_rtde(run)
    real = (ROOT / "tests/fixtures/real/rtde/ur10_ursim_125hz_official_client.csv").read_bytes()
    real_header = real.split(b"\r\r\n")[0].decode().split(" ")
    assert header[0] == "timestamp" and set(header) <= set(real_header)   # a subset of UR's own field names
    for name in ("actual_q", "actual_qd", "actual_current", "actual_TCP_pose", "target_q", "target_moment"):
        assert [f"{name}_{i}" for i in range(6)] == header[header.index(f"{name}_0"):header.index(f"{name}_0") + 6]
    for row in tokens[::97]:                                  # Python repr of every float
        assert all(repr(float(x)) == x for x in row)
    t = col(header, data, "timestamp")
    assert t[0] > 60.0                                         # controller uptime, not zero
    np.testing.assert_allclose(np.diff(t), 0.002, atol=1e-9)   # 500 Hz
    truth, _ = truth_of(run)
    np.testing.assert_array_equal(np.round(t * 1e9).astype(np.int64), truth["t_ns"].to_numpy())


def test_xsens_file_is_an_mt_manager_export(campaign):
    head, df = read_xsens(campaign[2][0])
    assert head[:4] == ["// Start Time: Unknown", "// Update Rate: 100.0Hz", "// Filter Profile: general (39.1)",
                        "// Firmware Version: 1.8.2"]
    assert df.columns == ["PacketCounter", "SampleTimeFine", "Acc_X", "Acc_Y", "Acc_Z", "Gyr_X", "Gyr_Y", "Gyr_Z"]
    pc = df["PacketCounter"].to_list()
    assert all(len(p) == 5 for p in pc)                        # zero-padded
    assert np.all(np.diff(np.array(pc, dtype=np.int64)) % 65536 == 1)
    assert np.all(np.diff(df["SampleTimeFine"].to_numpy()) % 2**32 == 100)   # 10 kHz ticks at 100 Hz


def test_optical_and_tracker_csv_formats(campaign):
    run = campaign[2][0]
    text = (run / "raw" / "optical.csv").read_text().splitlines()
    assert text[0].startswith("# ") and "time_s,distance1_um,distance2_um" in text
    opt = read_optical(run)
    assert opt.schema["distance1_um"] == pl.Int64 and opt["distance1_um"][0] == 0
    assert 480 < 1 / np.median(np.diff(opt["time_s"].to_numpy())) < 500
    lines = (run / "raw" / "tracker.csv").read_text().splitlines()
    assert "Time [s];X [mm];Y [mm];Z [mm]" in lines
    trk = read_tracker(run)
    xyz = trk.select(["X [mm]", "Y [mm]", "Z [mm]"]).to_numpy()
    dist = np.linalg.norm(xyz[~np.isnan(xyz[:, 0])], axis=1)
    assert np.all((dist > 2900) & (dist < 6600))              # millimetres, metres away


def test_truth_table_matches_the_schema_and_the_contract(campaign):
    from fusionctl.io import schemas

    truth, meta = truth_of(campaign[2][0])
    schemas.validate(truth, "truth", where="truth.parquet")
    assert set(meta["clocks"]) == {"robot", "imu", "optical", "tracker"}
    for c in meta["clocks"].values():
        assert set(c) == {"offset_s", "drift_ppm", "epoch_device_s"}
    T = np.array(meta["T_tracker_base"])
    smr = truth.select(["smr_x", "smr_y", "smr_z"]).to_numpy()
    np.testing.assert_allclose(smr @ T[:3, :3].T + T[:3, 3],
                               truth.select(["smr_tracker_x", "smr_tracker_y", "smr_tracker_z"]).to_numpy(), atol=1e-12)
    assert 3.0 <= np.hypot(*np.linalg.inv(T)[:2, 3]) <= 6.0
    # true TCP and SMR by the plain DH product of the true robot and the true tool
    dh = true_dh(meta)
    T_ft = np.array(meta["tool"]["T_flange_tool"])
    q = truth.select([f"q_{i}" for i in range(6)]).to_numpy()
    for k in range(0, len(q), 211):
        T_tool = dh_forward(dh, q[k]) @ T_ft
        np.testing.assert_allclose(T_tool[:3, 3], truth.select(["tcp_x", "tcp_y", "tcp_z"]).row(k), atol=1e-12)
        np.testing.assert_allclose((T_tool @ np.r_[meta["smr_tool_m"], 1.0])[:3],
                                   truth.select(["smr_x", "smr_y", "smr_z"]).row(k), atol=1e-12)
    assert sorted(set(truth["segment"].to_list())) == [-1, 0, 1, 2, 3]
    # the optical sensors stay at their 50 mm working distance from the sheet
    T_os = np.eye(4)
    T_os[:3, 3] = meta["tool"]["optical"][0]["xyz_m"]
    z_os = true_frames(truth[::100], meta, T_os)[:, 2, 3]
    assert np.abs(z_os - meta["sheet"]["z_m"] - 0.05).max() < 1e-3
    assert {"W1", "W2", "W3", "P0"} <= set(meta["waypoints_m"])


# --- plausibility against the paper's orders of magnitude --------------------------------------

def test_rpd_error_std_is_tens_of_micrometres(campaign):
    for run in campaign[2]:
        header, data, _ = read_rtde(run)
        truth, _ = truth_of(run)
        err = col(header, data, "actual_TCP_pose", 3) - truth.select(["tcp_x", "tcp_y", "tcp_z"]).to_numpy()
        std = err[:, :2].std(axis=0, ddof=1)
        assert np.all((std > 10e-6) & (std < 100e-6)), std   # the paper: 53-66 um vs the tracker


def test_nominal_fk_of_the_true_joint_angles_is_off_by_about_a_millimetre(campaign):
    truth, meta = truth_of(campaign[2][0])
    robot, tool = load_robot("ur5e"), load_tool()
    q = truth.select([f"q_{i}" for i in range(6)]).to_numpy()[::50]
    fk = np.array([(dh_forward(robot.dh, qk) @ tool.T_flange_tool)[:3, 3] for qk in q])
    err = np.linalg.norm(fk - truth.select(["tcp_x", "tcp_y", "tcp_z"]).to_numpy()[::50], axis=1)
    assert 0.3e-3 < err.mean() < 5e-3


def test_encoders_see_the_motor_side_with_table2_noise(campaign):
    header, data, _ = read_rtde(campaign[2][0])
    truth, _ = truth_of(campaign[2][0])
    noise = col(header, data, "actual_q", 6) - truth.select([f"q_motor_{i}" for i in range(6)]).to_numpy()
    np.testing.assert_allclose(noise.std(axis=0, ddof=1), TABLE2_ENCODER_RAD, rtol=0.15)
    # the links deflect (gravity and dynamics) and the encoders do not see it
    defl = truth.select([f"q_motor_{i}" for i in range(6)]).to_numpy() - truth.select(
        [f"q_{i}" for i in range(6)]).to_numpy()
    assert np.abs(defl[:, 1:3]).mean() > 1e-4


def test_corners_show_overshoot_in_the_true_path_and_none_in_the_command(special):
    truth, meta = truth_of(special)
    seg = truth["segment"].to_numpy()
    tcp = truth.select(["tcp_x", "tcp_y"]).to_numpy()
    cmd = truth.select(["cmd_x", "cmd_y"]).to_numpy()
    w = meta["waypoints_m"]
    direction = np.subtract(w["W2"][:2], w["W1"][:2])
    direction /= np.linalg.norm(direction)
    arrive = np.flatnonzero(seg == 1)
    leave = np.flatnonzero(seg == 2)[0]                        # after the 0.3 s dwell at W2
    window = np.arange(arrive[-1] - 100, leave)
    along_true = tcp[window] @ direction
    along_cmd = cmd[window] @ direction
    settled = along_true[-20:].mean()
    overshoot = along_true.max() - settled
    assert 5e-6 < overshoot < 300e-6                           # tens of micrometres past the corner
    assert along_cmd.max() - along_cmd[-1] < 1e-9              # the command does not overshoot


def test_imu_standstill_noise_is_near_table2(campaign):
    _, df = read_xsens(campaign[2][0])
    acc = df.select(["Acc_X", "Acc_Y", "Acc_Z"]).to_numpy()[:60]    # < 1 s, all at rest
    np.testing.assert_allclose(acc.std(axis=0, ddof=1), TABLE2_IMU_M_S2, rtol=0.3)
    assert abs(np.linalg.norm(acc.mean(axis=0)) - 9.80665) < 0.1   # gravity included


def _imu_device_time(df):
    stf = df["SampleTimeFine"].to_numpy().astype(np.int64)
    steps = np.diff(stf) % 2**32                                   # unwrap the uint32 counter
    return (stf[0] + np.r_[0, np.cumsum(steps)]) / 1e4


def _imu_check(run):
    """IMU file vs the specific force and rate derived from truth by finite differences."""
    truth, meta = truth_of(run)
    _, df = read_xsens(run)
    T_ti = np.array(meta["tool"]["T_tool_imu"])
    poses = true_frames(truth, meta, T_ti)
    t = truth["t_ns"].to_numpy() / 1e9
    t = t - t[0]
    h = 0.002
    p = poses[:, :3, 3]
    a = np.zeros_like(p)
    a[1:-1] = (p[2:] - 2 * p[1:-1] + p[:-2]) / h**2
    R = poses[:, :3, :3]
    f = np.einsum("nji,nj->ni", R, a - GRAVITY)
    dR = np.zeros_like(R)
    dR[1:-1] = (R[2:] - R[:-2]) / (2 * h)
    W = np.einsum("nji,njk->nik", R, dR)
    w = np.column_stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]])
    t_ref = to_ref(meta["clocks"]["imu"], _imu_device_time(df)) - truth["t_ns"][0] / 1e9
    inside = (t_ref > 0.05) & (t_ref < t[-1] - 0.05)

    def window_mean(x):
        c = np.vstack([np.zeros(3), np.cumsum(0.5 * (x[1:] + x[:-1]) * h, axis=0)])
        lo = np.column_stack([np.interp(t_ref[inside] - 0.005, t, c[:, i]) for i in range(3)])
        hi = np.column_stack([np.interp(t_ref[inside] + 0.005, t, c[:, i]) for i in range(3)])
        return (hi - lo) / 0.01

    acc = df.select(["Acc_X", "Acc_Y", "Acc_Z"]).to_numpy()[inside] - meta["imu"]["acc_bias_mean_m_s2"]
    gyr = df.select(["Gyr_X", "Gyr_Y", "Gyr_Z"]).to_numpy()[inside] - meta["imu"]["gyr_bias_mean_rad_s"]
    return acc - window_mean(f), gyr - window_mean(w)


@pytest.mark.parametrize("which", ["campaign", "special"])
def test_imu_measures_specific_force_and_rate_in_its_rotating_frame(which, campaign, special):
    run = campaign[2][0] if which == "campaign" else special
    e_acc, e_gyr = _imu_check(run)
    # what is left is the white noise (Table 2), the slow in-run bias and finite-difference error
    assert np.all(e_acc.std(axis=0, ddof=1) < 1.4 * np.array(TABLE2_IMU_M_S2))
    assert np.all(np.abs(e_acc.mean(axis=0)) < 3e-3)
    assert np.all(e_gyr.std(axis=0, ddof=1) < 2e-3) and np.all(np.abs(e_gyr.mean(axis=0)) < 5e-4)


def test_tracker_noise_and_dropouts(campaign):
    stds = []
    for run in campaign[2]:
        truth, meta = truth_of(run)
        trk = read_tracker(run)
        t_ref = to_ref(meta["clocks"]["tracker"], trk["Time [s]"].to_numpy())
        tt = truth["t_ns"].to_numpy() / 1e9
        xyz = trk.select(["X [mm]", "Y [mm]", "Z [mm]"]).to_numpy() * 1e-3
        ok = ~np.isnan(xyz[:, 0]) & (t_ref > tt[0]) & (t_ref < tt[-1])
        true = np.column_stack([np.interp(t_ref[ok], tt, truth[f"smr_tracker_{a}"].to_numpy()) for a in "xyz"])
        stds.append((xyz[ok] - true).std(axis=0, ddof=1))
        lost = np.isnan(xyz[:, 0])
        assert lost.sum() == meta["tracker"]["n_dropout_samples"]
        assert np.isnan(xyz[lost]).all()                       # a dropout empties X, Y and Z together
    np.testing.assert_allclose(np.array(stds), 9.3e-6, rtol=0.2)   # +/-28 um max error ~ 3 sigma


def test_devices_have_their_own_clocks_and_cover_the_motion(campaign, special):
    for run in (*campaign[2], special):
        truth, meta = truth_of(run)
        t0, t1 = truth["t_ns"][0] / 1e9, truth["t_ns"][-1] / 1e9
        m0, m1 = (x / 1e9 for x in meta["motion_ns"])
        _, imu = read_xsens(run)
        firsts = {"imu": _imu_device_time(imu), "optical": read_optical(run)["time_s"].to_numpy(),
                  "tracker": read_tracker(run)["Time [s]"].to_numpy()}
        for dev, t_dev in firsts.items():
            clock = meta["clocks"][dev]
            assert clock["epoch_device_s"] == pytest.approx(t_dev[0], abs=1e-5)
            t_ref = to_ref(clock, t_dev)
            assert abs(t_ref[0] - t0) <= 0.31 and abs(t_ref[-1] - t1) <= 0.31   # start/stop skew
            assert t_ref[0] < m0 - 0.5 and t_ref[-1] > m1 + 0.5                 # standstill on both sides
            assert abs(clock["offset_s"]) <= 5.0 and abs(clock["drift_ppm"]) <= 100.0
    _, meta = truth_of(special)
    assert meta["clocks"]["imu"]["offset_s"] == 5.0 and meta["clocks"]["optical"]["drift_ppm"] == -100.0


def test_imu_sample_time_fine_wraps_when_the_clock_crosses_2_pow_32_ticks(special):
    _, df = read_xsens(special)
    stf = df["SampleTimeFine"].to_numpy()
    assert np.sum(np.diff(stf) < 0) == 1 and stf.max() < 2**32


def _segment_span(truth, k, clock):
    """Device-clock times at which segment k starts and ends (inverting the clock map)."""
    idx = np.flatnonzero(truth["segment"].to_numpy() == k)
    t = truth["t_ns"].to_numpy()[[idx[0], idx[-1]]] / 1e9
    return (t - clock["offset_s"] + clock["drift_ppm"] * 1e-6 * clock["epoch_device_s"]) / (1 + clock["drift_ppm"] * 1e-6)


def test_optical_hypotenuse_is_off_by_millimetres_at_150_mm_s(campaign):
    errors = []
    for run in campaign[2]:
        truth, meta = truth_of(run)
        opt = read_optical(run)
        a, b = _segment_span(truth, 2, meta["clocks"]["optical"])      # segment 2 = hypotenuse W2-W3
        t = opt["time_s"].to_numpy()
        d = opt.select(["distance1_um", "distance2_um"]).to_numpy() * 1e-6
        delta = np.array([np.interp(b, t, d[:, i]) - np.interp(a, t, d[:, i]) for i in range(2)])
        errors.append(0.05 * math.sqrt(2) - float(np.hypot(*delta)))
    assert all(1e-3 < e < 25e-3 for e in errors), errors   # the paper: up to 20 mm at 150 mm/s


def test_ideal_optical_sensor_measures_the_distance_along_its_axis(special):
    truth, meta = truth_of(special)
    opt = read_optical(special)
    t = truth["t_ns"].to_numpy() / 1e9
    t_ref = to_ref(meta["clocks"]["optical"], opt["time_s"].to_numpy())
    for k, os_ in enumerate(meta["tool"]["optical"]):
        T = np.eye(4)
        T[:3, 3] = os_["xyz_m"]
        poses = true_frames(truth, meta, T)
        v = np.gradient(poses[:, :3, 3], t, axis=0)
        axis = np.einsum("nij,j->ni", poses[:, :3, :3], os_["axis_tool"])
        v_a = np.einsum("ni,ni->n", v[:, :2], axis[:, :2])
        dist = np.r_[0.0, np.cumsum(0.5 * (v_a[1:] + v_a[:-1]) * np.diff(t))]
        ideal = np.interp(t_ref, t, dist)
        ideal -= ideal[0]
        measured = opt[f"distance{k + 1}_um"].to_numpy() * 1e-6
        # 1 um output steps plus this test's own 500 Hz differencing during the corners
        assert np.abs(measured - ideal).max() < 50e-6 and abs(measured[-1] - ideal[-1]) < 10e-6
        assert np.ptp(ideal) > 0.04                            # it did move tens of mm along the axis


# --- determinism -----------------------------------------------------------------------------

def _same_tree(a: Path, b: Path) -> None:
    files_a = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    files_b = sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    assert files_a == files_b
    match, mismatch, errors = filecmp.cmpfiles(a, b, [str(f) for f in files_a], shallow=False)
    assert not mismatch and not errors


def test_same_seed_gives_byte_identical_files_and_only_reproduces_a_run(campaign, tmp_path):
    root, pipe, runs = campaign
    simulate_campaign(pipe, tmp_path / "again", jobs=2)
    _same_tree(root / "out", tmp_path / "again")
    (only,) = simulate_campaign(pipe, tmp_path / "only", only="*_r02")
    _same_tree(runs[1], only)
    assert json.loads((tmp_path / "only" / "campaign.json").read_text())["runs"][0]["name"] == "triangle_f150_r02"
    other = simulate_campaign(pipe, tmp_path / "seed8", seed=8, only="*_r01")[0]
    assert (other / "raw" / "rtde.csv").read_bytes() != (runs[0] / "raw" / "rtde.csv").read_bytes()


def test_calibration_run_rests_at_varied_static_poses(tmp_path):
    text = PIPELINE.replace('path = "triangle"', 'path = "calibration"').replace("150.0", "100.0").replace(
        "repetitions = 2", "repetitions = 1") + "\n[simulate.path]\ncalibration_poses = 5\n"
    (run,) = simulate_campaign(_write(tmp_path / "cal.toml", text), tmp_path / "out")
    assert run.name == "calibration_f100_r01"
    truth, meta = truth_of(run)
    assert [d["pose"] for d in meta["dwells"]] == [1, 2, 3, 4, 5] and len(meta["calibration_poses"]) == 5
    header, data, _ = read_rtde(run)
    pose = col(header, data, "actual_TCP_pose", 6)
    t_ns = truth["t_ns"].to_numpy()
    tcp = truth.select(["tcp_x", "tcp_y", "tcp_z"]).to_numpy()
    centres = []
    for d in meta["dwells"]:
        rest = (t_ns >= d["t_start_ns"] + 200_000_000) & (t_ns <= d["t_end_ns"])   # settled part
        assert np.ptp(tcp[rest], axis=0).max() < 20e-6
        centres.append(tcp[rest].mean(axis=0))
        np.testing.assert_allclose(truth.select(["cmd_x", "cmd_y", "cmd_z"]).to_numpy()[rest].mean(axis=0),
                                   np.array(meta["calibration_poses"][d["pose"] - 1])[:3, 3], atol=1e-9)
    assert np.linalg.norm(np.diff(centres, axis=0), axis=1).min() > 0.02
    from scipy.spatial.transform import Rotation
    R = Rotation.from_rotvec(pose[:, 3:])
    tilt = np.degrees(np.arccos(np.clip(-R.as_matrix()[:, 2, 2], -1, 1)))
    assert tilt.max() - tilt.min() > 5.0                       # orientations vary


# --- parsing and bad input ----------------------------------------------------------------------

def test_the_paper_pipeline_has_25_runs():
    spec = load_simulate_spec(ROOT / "pipelines" / "walderich2024.toml")
    names = [r.name for r in spec.run_specs()]
    assert len(names) == 25 and names[0] == "calibration_f100_r01"
    assert sum(n.startswith("triangle_f50_") for n in names) == 6
    assert {n.rsplit("_", 1)[0] for n in names} == {"calibration_f100", "triangle_f50", "triangle_f150",
                                                    "circle_f150", "iso_f150"}


def _cli(*args):
    return CliRunner().invoke(cli, list(args))


@pytest.mark.parametrize("args,fragments", [
    (["--path", "square", "--feed", "150"], ["unknown path 'square'", "calibration, circle, iso, triangle"]),
    (["--path", "triangel", "--feed", "150"], ["Did you mean 'triangle'?"]),
    (["--path", "triangle", "--feed", "0"], ["feed must be positive", "0"]),
    (["--path", "triangle", "--feed", "-5"], ["feed must be positive", "-5"]),
    (["--path", "triangle", "--feed", "150", "--robot", "ur6"], ["unknown robot 'ur6'", "ur5e"]),
    (["--path", "triangle"], ["--feed"]),
    (["--path", "triangle", "--feed", "150", "--set", "optcal.noise_m_s=0.1"], ["Did you mean 'optical.noise_m_s'?"]),
    (["--path", "triangle", "--feed", "150", "--set", "optical.nosie_m_s=0.1"], ["Did you mean 'noise_m_s'?"]),
    (["--path", "triangle", "--feed", "150", "--set", "clocks.offset_max_s=9"], ["at most 5 s"]),
    (["--path", "iso", "--feed", "0.01"], ["iso_f0.01_r01 would last", "raise the feed"]),
    (["--path", "circle", "--feed", "5000", "--set", "path.acceleration_m_s2=50", "--set", "path.jerk_m_s3=5000"],
     ["circle_f5000_r01 needs", "rad/s on joint", "lower the feed"]),
    (["--path", "triangle", "--feed", "150", "--set", 'imu.device_id="../x"'], ["8 hexadecimal digits"]),
    (["--path", "triangle", "--feed", "150", "--jobs", "0"], ["'--jobs' / '-j': 0 is not in the range x>=1"]),
])
def test_bad_command_lines_exit_2_and_write_nothing(tmp_path, args, fragments):
    out = tmp_path / "out"
    res = _cli("simulate", *args, "--out", str(out))
    assert res.exit_code == 2, res.output
    msg = res.output.strip().splitlines()[-1]
    for frag in fragments:
        assert frag in msg
    assert not out.exists() and list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("text,fragments", [
    ("[simulate\nseed = 1\n", ["invalid TOML", "line 1"]),
    (PIPELINE.replace('path = "triangle"', 'path = "hexagon"'), ["simulate.runs[0].path", "unknown path 'hexagon'",
                                                                 "triangle"]),
    (PIPELINE.replace("feed_mm_s = 150.0", "feed_mm_s = -1.0"), ["simulate.runs[0].feed_mm_s", "positive"]),
    (PIPELINE.replace("feed_mm_s = 150.0", 'feed_mm_s = "fast"'), ["feed must be a number", "'fast'"]),
    (PIPELINE.replace('robot = "ur5e"', 'robot = "ur5x"'), ["key 'robot'", "unknown robot 'ur5x'", "ur5e"]),
    (PIPELINE.replace("seed = 7", "sed = 7"), ["simulate.sed", "Did you mean 'seed'?"]),
    (PIPELINE + "[simulate.imu]\nacc_noise = [0.1, 0.1, 0.1]\n", ["simulate.imu.acc_noise",
                                                                  "Did you mean 'acc_noise_m_s2'?"]),
    (PIPELINE + "[simulate.joints]\nstiffness_nm_rad = [1.0, 2.0]\n", ["simulate.joints.stiffness_nm_rad",
                                                                       "expected 6 numbers"]),
    (PIPELINE.replace("repetitions = 2", "repetitons = 2"), ["simulate.runs[0].repetitons",
                                                             "Did you mean 'repetitions'?"]),
    ('name = "x"\n', ["no [simulate] table"]),
])
def test_bad_pipelines_exit_2_naming_file_and_key(tmp_path, text, fragments):
    pipe = _write(tmp_path / "bad.toml", text)
    out = tmp_path / "out"
    res = _cli("simulate", str(pipe), "--out", str(out))
    assert res.exit_code == 2, res.output
    msg = res.output.strip().splitlines()[-1]
    assert str(pipe) in msg
    for frag in fragments:
        assert frag in msg, msg
    assert not out.exists()


def test_existing_output_is_refused_without_overwrite(campaign, tmp_path):
    root, pipe, _ = campaign
    out = tmp_path / "out"
    shutil.copytree(root / "out", out)
    before = (out / "triangle_f150_r01" / "raw" / "rtde.csv").read_bytes()
    res = _cli("simulate", str(pipe), "--out", str(out), "--seed", "3", "--only", "*_r01")
    assert res.exit_code == 2 and "--overwrite" in res.output
    assert (out / "triangle_f150_r01" / "raw" / "rtde.csv").read_bytes() == before
    res = _cli("simulate", str(pipe), "--out", str(out), "--seed", "3", "--only", "*_r01", "--overwrite")
    assert res.exit_code == 0, res.output
    assert res.stdout.strip() == str(out / "triangle_f150_r01")
    assert (out / "triangle_f150_r01" / "raw" / "rtde.csv").read_bytes() != before
    assert json.loads((out / "campaign.json").read_text())["seed"] == 3
    # a folder that is not a simulate output is never replaced
    other = tmp_path / "mine"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    res = _cli("simulate", "--path", "triangle", "--feed", "50", "--out", str(other), "--overwrite")
    assert res.exit_code == 2 and "not a fusionctl simulate output" in res.output
    assert (other / "notes.txt").read_text() == "keep me"


def test_pipeline_and_single_path_options_do_not_mix(campaign, tmp_path):
    res = _cli("simulate", str(campaign[1]), "--out", str(tmp_path / "x"), "--reps", "3")
    assert res.exit_code == 2 and "--reps cannot be combined with a pipeline file" in res.output
    res = _cli("simulate", "--path", "circle", "--feed", "150", "--reps", "0", "--out", str(tmp_path / "x"))
    assert res.exit_code == 2 and "repetitions must be a positive integer, got 0" in res.output
    assert not (tmp_path / "x").exists()


def test_gauss_markov_bias_has_its_std_and_correlation_time():
    from fusionctl.sim.sensors import _gauss_markov

    x = _gauss_markov(np.random.default_rng(3), 400_000, 0.01, 2.0, 1.0, dim=1)[:, 0]
    assert x.std() == pytest.approx(2.0, rel=0.05)
    assert np.corrcoef(x[:-100], x[100:])[0, 1] == pytest.approx(np.exp(-1.0), abs=0.05)   # lag = tau


def test_only_matching_nothing_names_the_runs(campaign, tmp_path):
    res = _cli("simulate", str(campaign[1]), "--out", str(tmp_path / "x"), "--only", "circle*")
    assert res.exit_code == 2 and "triangle_f150_r01, triangle_f150_r02" in res.output


def test_parse_simulate_defaults_and_overrides():
    spec = parse_simulate({"simulate": {"runs": [{"path": "iso", "feed_mm_s": 150}],
                                        "servo": {"bandwidth_hz": 25.0}}})
    assert spec.servo.bandwidth_hz == 25.0 and spec.servo.damping_ratio == 0.6 and spec.seed == 0
    assert [r.name for r in spec.run_specs()] == ["iso_f150_r01"]
