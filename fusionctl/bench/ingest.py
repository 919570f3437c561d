"""Ingest: a simulated run's CPU per 6 s, RTDE CSV throughput against a bare polars.read_csv, and a one-hour run.

Figures (measured in this run, on files generated in a temporary folder):
  sim_*                           ``ingest_run`` of the simulated 150 mm/s triangle (triangle_f150_r01
                                  of pipelines/walderich2024.toml, simulated by a child process), CPU
                                  seconds (process_time, polars' threads included) per 6 s of recording,
                                  medians, with the views (100/490/500 Hz) and without (``rates=()``),
                                  interleaved with the same-run baseline: polars.read_csv of the same raw
                                  files (goal 0.5 s per 6 s run, issue #17); a fresh process's import
                                  and first ingest (from a child); and the CPU split of an ingest of each
                                  kind by PROFILE_POINTS (parse, checks, clock fit, Parquet writes, views;
                                  medians of three)
  rtde_file_mb, rtde_rows         the official-client CSV (118-column recipe, 500 Hz, 200 s: 171 MB,
                                  --quick too) read
  bare_polars_mb_s                polars.read_csv of that file (best of 3), the baseline
  ingest_rtde_mb_s                fusionctl's RTDE ingest of it: parse, validate, convert, hash,
                                  write Parquet (best of 3); ratio = ingest / bare (goal >= 0.8,
                                  issue #17); rtde_stream_codec and rtde_stream_mb: the stream
  rtde_wall_s, rtde_cpu_s         where that ingest's time goes (walls best of 3, CPU process_time
                                  medians of 3): the bare read; the ingest's parse and typing
                                  streamed with nothing written (parse_streamed), and to
                                  Parquet unchecked, uncompressed, with the stream's
                                  codec and with zstd 3 (sizes: rtde_parse_sink_mb); the SHA-256
                                  (a thread beside the parse); the whole ingest
  ratio_cpu, ratio_cpu_floor_...  the bare read's CPU over the ingest's, over the floor (the parse
                                  streamed with the stream's codec plus the SHA-256) and over the
                                  parse and the SHA-256 alone (ratio_cpu_bound_parse_sha256: a free
                                  write); the bare read keeps both cores busy, so the wall ratio
                                  follows the CPU ratio and cannot beat these
  one_hour_*                      (not with --quick) a one-hour recording: 500 Hz RTDE with the
                                  full recipe, 100 Hz IMU, 490 Hz optical and tracker; `ingest_run`
                                  in a child process: wall and CPU time and peak RSS (goal < 1500
                                  MB), beside a child that only polars.read_csv's the RTDE file (the
                                  baseline, best of 2; its peak RSS is what loading it whole
                                  costs); the ratio ingest / bare read of wall times (goal <= 10,
                                  issue #17) and of CPU times. With
                                  FUSIONCTL_BENCH_ONE_HOUR_DIR set, the recording is generated in
                                  that folder once and reused by later runs (reported as reused;
                                  the same seed, so the same bytes), else in the temporary folder;
                                  one_hour_steps_wall_cpu_s: wall and CPU s of each step that
                                  ingest_run announces (where the time goes);
                                  one_hour_profile_cpu_s: its CPU s by ONE_HOUR_PROFILE_POINTS
                                  (PROFILE_POINTS and the fit's spline, nuisance fits, the sums
                                  of residuals and Jacobian over blocks, autocorrelation; each
                                  exclusive)
"""

from __future__ import annotations

import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import polars as pl

from fusionctl.bench._measure import best_of, child_usage, verdict
from fusionctl.io import rtde

RTDE_RATE_HZ, IMU_RATE_HZ, DAQ_RATE_HZ, TRACKER_RATE_HZ = 500.0, 100.0, 490.0, 490.0
CLOCK_OFFSETS_S = {"imu": 1.234, "optical": -0.456, "tracker": 0.789}   # t_ref = t_dev + offset
T0_S = 1000.0
GOAL_THROUGHPUT_RATIO = 0.8      # issue #17: RTDE ingest at least 0.8x a bare polars.read_csv
GOAL_ONE_HOUR_RATIO = 10.0       # issue #17: the one-hour ingest within 10x the bare read of its RTDE file
GOAL_ONE_HOUR_RSS_MB = 1500      # issue #17: and under 1.5 GB peak RSS
_INT_FIELDS = ("robot_mode", "safety_mode", "runtime_state", "actual_digital_input_bits",
               "actual_digital_output_bits") + tuple(f"joint_mode_{i}" for i in range(6))
# the 118-column recipe of UR's record_configuration.xml, as in tests/fixtures/real/rtde
RECIPE = ["timestamp"] + [f"{f}_{i}" for f in (
    "target_q", "target_qd", "target_qdd", "target_current", "target_moment", "actual_q", "actual_qd",
    "actual_current", "joint_control_output", "actual_TCP_pose", "actual_TCP_speed", "actual_TCP_force",
    "target_TCP_pose", "target_TCP_speed") for i in range(6)] + ["actual_digital_input_bits"] + [
    f"joint_temperatures_{i}" for i in range(6)] + ["actual_execution_time", "robot_mode"] + [
    f"joint_mode_{i}" for i in range(6)] + ["safety_mode"] + [
    f"actual_tool_accelerometer_{i}" for i in range(3)] + [
    "speed_scaling", "target_speed_fraction", "actual_momentum", "actual_main_voltage",
    "actual_robot_voltage", "actual_robot_current"] + [f"actual_joint_voltage_{i}" for i in range(6)] + [
    "actual_digital_output_bits", "runtime_state"]
Q_HOME = np.array([0.0, -1.9, 1.9, -1.5707963, -1.5707963, 0.0])


def theta(t: np.ndarray, d: int = 0) -> np.ndarray:
    """Base joint motion (rad) and its ``d``-th time derivative: three incommensurate sines
    (the fastest, 2 Hz, gives the IMU accelerations above the alignment's high-pass)."""
    out = np.zeros_like(t)
    for a, period in ((0.3, 6.0), (0.1, 2.3), (0.01, 0.5)):
        w = 2 * np.pi / period
        out += a * w ** d * np.sin(w * t + d * np.pi / 2)
    return out


def _rz(th: np.ndarray) -> np.ndarray:
    c, s = np.cos(th), np.sin(th)
    R = np.zeros((th.size, 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
    return R


def write_recording(root: Path, duration_s: float, *, chunk_rows: int = 100_000, seed: int = 0) -> Path:
    """A run directory with raw files of ``duration_s``: the UR5e turns its base joint (so every
    frame of the sensing unit moves on a circle, computed in closed form) while the IMU, DAQ
    and tracker record on clocks offset by CLOCK_OFFSETS_S."""
    from scipy.spatial.transform import Rotation

    from fusionctl.core.kinematics import GRAVITY, RobotKinematics
    from fusionctl.robots import load_robot, load_tool

    kin = RobotKinematics(load_robot("ur5e"), None, load_tool("sensing-unit"))
    T = {f: kin.pose(Q_HOME, f) for f in ("tool", "imu", "os1", "os2", "smr")}
    rng = np.random.default_rng(seed)
    raw = root / "raw"
    raw.mkdir(parents=True, exist_ok=True)

    # robot, 500 Hz, in chunks (the full recipe at one hour is 1.8 M rows, about 2.4 GB)
    n = int(duration_s * RTDE_RATE_HZ)
    with open(raw / "rtde.csv", "wb") as fh:
        for a in range(0, n, chunk_rows):
            k = np.arange(a, min(n, a + chunk_rows))
            t = T0_S + k / RTDE_RATE_HZ
            tr = t - T0_S
            th, thd, thdd = theta(tr), theta(tr, 1), theta(tr, 2)
            cols: dict[str, np.ndarray] = {"timestamp": t}
            R = _rz(th)
            p_tcp = np.einsum("nij,j->ni", R, T["tool"][:3, 3])
            rv = Rotation.from_matrix(R @ T["tool"][:3, :3]).as_rotvec()
            v_tcp = thd[:, None] * np.einsum("nij,j->ni", R, np.cross([0.0, 0.0, 1.0], T["tool"][:3, 3]))
            for name in RECIPE[1:]:
                base, _, idx = name.rpartition("_")
                i = int(idx) if idx.isdigit() else 0
                if name in _INT_FIELDS:
                    cols[name] = np.full(k.size, {"robot_mode": 7, "safety_mode": 1, "runtime_state": 2}.get(
                        name, 253 if name.startswith("joint_mode") else 0), dtype=np.int64)
                elif base in ("actual_q", "target_q"):
                    cols[name] = Q_HOME[i] + (th if i == 0 else 0.0) + (
                        rng.normal(0, 2e-5, k.size) if base == "actual_q" else 0.0)
                elif base in ("actual_qd", "target_qd"):
                    cols[name] = thd if i == 0 else np.zeros(k.size)
                elif base == "target_qdd":
                    cols[name] = thdd if i == 0 else np.zeros(k.size)
                elif base in ("actual_TCP_pose", "target_TCP_pose"):
                    cols[name] = p_tcp[:, i] if i < 3 else rv[:, i - 3]
                elif base in ("actual_TCP_speed", "target_TCP_speed"):
                    cols[name] = v_tcp[:, i] if i < 3 else (thd if i == 5 else np.zeros(k.size))
                else:
                    cols[name] = rng.normal(1.0, 0.1, k.size)
            pl.DataFrame(cols).write_csv(fh, separator=" ", line_terminator="\r\r\n", include_header=a == 0)

    def device_times(rate: float, offset: float) -> tuple[np.ndarray, np.ndarray]:
        t_dev = np.arange(int(duration_s * rate)) / rate + T0_S - offset + 0.3   # starts 0.3 s late
        return t_dev, t_dev + offset - T0_S                                      # and on the reference

    # IMU: specific force R_imu^T (a - g) and rate for a rotation about base z, in closed form
    t_dev, tr = device_times(IMU_RATE_HZ, CLOCK_OFFSETS_S["imu"])
    p0, R0 = T["imu"][:3, 3], T["imu"][:3, :3]
    J, P = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 0]]), np.diag([1.0, 1.0, 0.0])
    a_rot = np.outer(theta(tr, 2), J @ p0) - np.outer(theta(tr, 1) ** 2, P @ p0)   # in Rz(theta)^T frame
    f = (a_rot - GRAVITY) @ R0 + rng.normal(0, 0.01, (tr.size, 3))
    w = np.outer(theta(tr, 1), R0.T @ np.array([0.0, 0.0, 1.0])) + rng.normal(0, 1e-3, (tr.size, 3))
    stf = np.round(t_dev * 1e4).astype(np.int64) % (1 << 32)
    imu = pl.DataFrame({"PacketCounter": [f"{c:05d}" for c in (np.arange(tr.size) + 60000) % 65536],
                        "SampleTimeFine": stf, **{f"Acc_{a}": f[:, j] for j, a in enumerate("XYZ")},
                        **{f"Gyr_{a}": w[:, j] for j, a in enumerate("XYZ")}})
    with open(raw / "MT_00B4F00D-000.txt", "wb") as fh:
        fh.write(b"// Start Time: Unknown\n// Update Rate: 100.0Hz\n// Filter Profile: general (39.1)\n"
                 b"// Firmware Version: 1.8.2\n")
        imu.write_csv(fh, separator="\t", float_precision=6)

    # optical: distance along each sensor axis = (z x p_os0) . axis_os0 * (theta - theta_0)
    t_dev, tr = device_times(DAQ_RATE_HZ, CLOCK_OFFSETS_S["optical"])
    th = theta(tr)
    cols = {"time_s": t_dev}
    for k, name in enumerate(("os1", "os2"), start=1):
        gain = float(np.cross([0.0, 0.0, 1.0], T[name][:3, 3]) @ T[name][:3, 0])
        cols[f"distance{k}_um"] = np.round(gain * (th - th[0]) * 1e6).astype(np.int64)
    with open(raw / "optical.csv", "wb") as fh:
        fh.write(b"# device: 2 x SICK Speetec 1D on a DAQ (fusionctl bench)\n# rate_hz: 490\n")
        pl.DataFrame(cols).write_csv(fh, separator=",", float_precision=6)

    # tracker: SMR in a tracker frame 3 m away, mm, with a few beam dropouts
    t_dev, tr = device_times(TRACKER_RATE_HZ, CLOCK_OFFSETS_S["tracker"])
    p = np.einsum("nij,j->ni", _rz(theta(tr)), T["smr"][:3, 3])
    Rt = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    p_tr = (p @ Rt.T + np.array([2.0, 2.5, 0.5])) * 1e3 + rng.normal(0, 0.01, p.shape)
    lost = np.zeros(tr.size, bool)
    for s in rng.integers(0, tr.size - 500, max(1, int(duration_s // 60))):
        lost[s:s + 200] = True
    xyz = {a: pl.Series(np.where(lost, np.nan, p_tr[:, j])).fill_nan(None) for j, a in enumerate("XYZ")}
    trk = pl.DataFrame({"Time [s]": t_dev, **{f"{a} [mm]": xyz[a] for a in "XYZ"}})
    with open(raw / "tracker.csv", "wb") as fh:
        fh.write(b"# device: laser tracker (fusionctl bench)\n# units: s, mm\n")
        trk.write_csv(fh, separator=";", float_precision=6, null_value="")

    (root / "run.toml").write_text(
        'path = "bench"\nrobot = "ur5e"\ntool = "sensing-unit"\n'
        '[devices.robot]\nfile = "raw/rtde.csv"\nformat = "rtde"\n'
        '[devices.imu]\nfile = "raw/MT_00B4F00D-000.txt"\nformat = "xsens"\n'
        '[devices.optical]\nfile = "raw/optical.csv"\nformat = "optical-daq"\n'
        '[devices.tracker]\nfile = "raw/tracker.csv"\nformat = "tracker-csv"\n')
    return root


def throughput(path: Path, out: Path, repeat: int = 3) -> dict:
    """Bare polars.read_csv vs fusionctl's RTDE ingest of the same file, interleaved (each call
    timed in wall and CPU seconds at once; walls: best of ``repeat``, CPU: medians). The ingest
    hashes the file beside the parsing, as ``ingest_run`` does. Beside them, what sets the
    floor: the ingest's parse and typing streamed with nothing written, and to Parquet unchecked,
    uncompressed, with the stream's codec (rtde.STREAM_COMPRESSION) and with zstd 3 (the codec
    before), and the SHA-256."""
    from concurrent.futures import ThreadPoolExecutor

    from fusionctl.io.digest import sha256_of
    from fusionctl.io.parquet import ROW_GROUP_ROWS

    part = out.with_suffix(".part.parquet")
    codec = rtde.STREAM_COMPRESSION
    stream_step = f"parse_sink_{codec[0]}" + (f"_{codec[1]}" if codec[1] is not None else "")
    sizes: dict[str, float] = {}

    def bare() -> None:
        pl.read_csv(path, separator=" ")

    def ours() -> None:
        with ThreadPoolExecutor(max_workers=1) as pool:
            sha = pool.submit(sha256_of, path)
            st = rtde.read(path)
            st.write(out, lambda: {"ingest": st.report, "source_sha256": {path.name: sha.result()}})

    def sink(name: str, compression: str, level: int | None = None) -> None:
        rtde._typed(path, rtde.read_header(path)).sink_parquet(part, statistics=True, compression=compression,
                                                              compression_level=level,
                                                              row_group_size=ROW_GROUP_ROWS)
        sizes[name] = round(part.stat().st_size / 1e6, 1)

    def parse() -> None:        # the ingest's parse and typing, nothing written (a max per column)
        rtde._typed(path, rtde.read_header(path)).select(pl.all().max()).collect(engine="streaming")

    steps = {"bare_read": bare, "parse_streamed": parse,
             "parse_sink_uncompressed": lambda: sink("parse_sink_uncompressed", "uncompressed"),
             stream_step: lambda: sink(stream_step, *codec),
             "parse_sink_zstd_3": lambda: sink("parse_sink_zstd_3", "zstd", 3),
             "sha256": lambda: sha256_of(path), "ingest": ours}
    cpu: dict[str, list[float]] = {k: [] for k in steps}
    wall = dict.fromkeys(steps, float("inf"))
    for _ in range(repeat):
        for k, fn in steps.items():
            w, c, _ = best_of(fn, 1)
            wall[k] = min(wall[k], w)
            cpu[k].append(c)
    part.unlink(missing_ok=True)
    med = {k: statistics.median(v) for k, v in cpu.items()}
    bare_s, ours_s = wall["bare_read"], wall["ingest"]
    mb = path.stat().st_size / 1e6
    return {"rtde_file_mb": round(mb, 1), "rtde_rows": pl.scan_parquet(out).select(pl.len()).collect().item(),
            "bare_polars_mb_s": round(mb / bare_s, 1), "ingest_rtde_mb_s": round(mb / ours_s, 1),
            "ratio": round(bare_s / ours_s, 3), "target_ratio": GOAL_THROUGHPUT_RATIO,
            "ratio_goal": verdict(bare_s / ours_s >= GOAL_THROUGHPUT_RATIO),
            "rtde_stream_codec": "/".join(str(x) for x in codec if x is not None),
            "rtde_stream_mb": round(out.stat().st_size / 1e6, 1),
            "rtde_parse_sink_mb": sizes,
            "rtde_wall_s": {k: round(v, 3) for k, v in wall.items()},
            "rtde_cpu_s": {k: round(v, 3) for k, v in med.items()},
            # the bare read keeps both cores busy, so the wall ratio follows the CPU ratio; the
            # floor: the parse streamed with the stream's codec plus the hash, nothing else
            "ratio_cpu": round(med["bare_read"] / med["ingest"], 3),
            "ratio_cpu_floor_parse_codec_sha256": round(med["bare_read"] / (med[stream_step] + med["sha256"]), 3),
            # and with a free write: the parse and the hash alone
            "ratio_cpu_bound_parse_sha256": round(med["bare_read"] / (med["parse_streamed"] + med["sha256"]), 3)}


REUSE_ENV = "FUSIONCTL_BENCH_ONE_HOUR_DIR"


def one_hour(tmp: Path) -> dict:
    """``ingest_run`` of a one-hour recording in a child process against a bare polars.read_csv
    of its RTDE file in another (the one-hour figures of the module docstring)."""
    reuse = os.environ.get(REUSE_ENV)
    run = Path(reuse) if reuse else tmp / "one_hour"
    reused = (run / "run.toml").is_file()
    t0 = time.perf_counter()
    if not reused:
        write_recording(run, 3600.0)
    gen_s = None if reused else round(time.perf_counter() - t0, 1)
    rtde_file = run / "raw" / "rtde.csv"
    wall, rss, cpu, out = child_usage(
        "import json, time; from fusionctl.stages.ingest import ingest_run\n"
        "from fusionctl.bench.ingest import ONE_HOUR_PROFILE_POINTS, _CpuProfile\n"
        "prof = _CpuProfile()\n"
        "steps, last = [], [None, time.perf_counter(), time.process_time()]\n"
        "def note(ev):\n"
        "    if ev.kind == 'note':\n"
        "        if last[0] is not None:\n"
        "            steps.append([last[0], time.perf_counter() - last[1], time.process_time() - last[2]])\n"
        "        last[:] = [ev.message, time.perf_counter(), time.process_time()]\n"
        "c0 = time.process_time()\n"
        "with prof.patched(ONE_HOUR_PROFILE_POINTS):\n"
        f"    r = ingest_run({str(run)!r}, progress=note)\n"
        "steps.append([last[0], time.perf_counter() - last[1], time.process_time() - last[2]])\n"
        "prof.cpu['other (plan, hashing, locks, metadata)'] = time.process_time() - c0 - sum(prof.cpu.values())\n"
        "print(json.dumps({'steps': steps, 'profile': prof.cpu, 'offsets': {k: {'offset_s': v.get('offset_s')} "
        "for k, v in r.timing['streams'].items()}}))")
    # the baseline, best of two (one read of 3 GB on a shared machine can take twice its time)
    bare = [child_usage(f"import polars as pl; pl.read_csv({str(rtde_file)!r}, separator=' ')") for _ in range(2)]
    base_wall, base_rss, base_cpu = min(b[0] for b in bare), max(b[1] for b in bare), min(b[2] for b in bare)
    child = json.loads(out.strip().splitlines()[-1])
    offsets = child["offsets"]
    return {"one_hour_rtde_gb": round(rtde_file.stat().st_size / 1e9, 2), "one_hour_generate_s": gen_s,
            "one_hour_recording_reused": reused,
            "one_hour_ingest_s": round(wall, 1), "one_hour_ingest_cpu_s": round(cpu, 1),
            "one_hour_peak_rss_mb": round(rss),
            "one_hour_bare_read_s": round(base_wall, 1), "one_hour_bare_read_cpu_s": round(base_cpu, 1),
            "one_hour_bare_read_peak_rss_mb": round(base_rss),
            "one_hour_ingest_vs_bare_read": round(wall / base_wall, 1),
            "one_hour_ingest_vs_bare_read_cpu": round(cpu / base_cpu, 1),
            "one_hour_goal_vs_bare_read": GOAL_ONE_HOUR_RATIO, "one_hour_target_rss_mb": GOAL_ONE_HOUR_RSS_MB,
            # wall and CPU s of each step ingest_run announces (the last one: the clock fit and aligned/)
            "one_hour_steps_wall_cpu_s": {m: [round(w, 1), round(c, 1)] for m, w, c in child["steps"]},
            # CPU s by ONE_HOUR_PROFILE_POINTS category (exclusive): where the floor is
            "one_hour_profile_cpu_s": {k: round(v, 1) for k, v in sorted(child["profile"].items(),
                                                                        key=lambda kv: -kv[1])},
            "one_hour_offset_error_ms": {k: (None if offsets[k]["offset_s"] is None else
                                             round(1e3 * (offsets[k]["offset_s"] - CLOCK_OFFSETS_S[k]), 3))
                                         for k in CLOCK_OFFSETS_S if k in offsets}}


# --- a simulated run: per-6-s ingest CPU and where it goes --------------------------------------

SIM_PIPELINE = Path(__file__).resolve().parents[2] / "pipelines" / "walderich2024.toml"
SIM_RUN = "triangle_f150_r01"
GOAL_CPU_S_PER_6S = 0.5
VIEW_RATES_HZ = (100.0, 490.0, 500.0)       # fusionctl.stages.ingest.DEFAULT_RATES
# bare polars.read_csv arguments of each raw format of a simulated run (separator, comment prefix)
BARE_READ = {"rtde": (" ", None), "xsens": ("\t", "//"), "optical-daq": (",", "#"), "tracker-csv": (";", "#")}
# (category, module, attribute): the functions ``ingest_run`` spends its time in; a category's CPU
# is the time inside its functions minus that inside the other listed functions they call
PROFILE_POINTS = (
    ("read: parse and check in memory (imu, optical, tracker; the robot log's header)", "fusionctl.io.detect", "read"),
    ("streams/: robot CSV -> Parquet streamed, other tables written", "fusionctl.io.stream", "Stream.write"),
    ("checks: schema of written files", "fusionctl.io.parquet", "_validate_as"),
    ("checks: robot values (bounds, finite)", "fusionctl.io.rtde", "_check_values"),
    ("checks: robot values (bounds, finite)", "fusionctl.io.text", "check_finite"),
    ("checks: FK vs actual_TCP_pose (tool warnings)", "fusionctl.stages.ingest", "tool_warnings"),
    ("clock fit: reference motion (FK of the robot log)", "fusionctl.stages.align", "reference_motion"),
    ("clock fit: device signals", "fusionctl.stages.align", "device_signals"),
    ("clock fit: coarse search, outliers, rest", "fusionctl.stages.align", "estimate_device"),
    ("clock fit: least-squares refinement", "fusionctl.core.timing.estimate", "refine"),
    ("clock fit: covariances, uncertainty, window checks", "fusionctl.core.timing.estimate", "data_covariance"),
    ("clock fit: covariances, uncertainty, window checks", "fusionctl.core.timing.estimate", "uncertainty"),
    ("clock fit: covariances, uncertainty, window checks", "fusionctl.core.timing.estimate", "window_check"),
    ("clock fit: mapping the times, timing.json", "fusionctl.stages.ingest", "align_streams"),
    ("aligned/: Parquet writes", "fusionctl.stages.ingest", "write_table"),
    ("aligned/: Parquet writes", "fusionctl.stages.ingest", "_write_aligned_robot"),
    ("views: resampled views", "fusionctl.stages.ingest", "write_aligned_view"),
)

# the one-hour profile: PROFILE_POINTS and, inside the clock fit, what one residual evaluation costs
ONE_HOUR_PROFILE_POINTS = PROFILE_POINTS + (
    ("clock fit: spline values and slopes at the mapped times", "fusionctl.core.timing.refine", "KnotSpline.__call__"),
    ("clock fit: nuisance fits (normal equations, block moments)", "fusionctl.core.timing.refine",
     "ClockProblem._nuisance"),
    ("clock fit: residuals and Jacobian sums over blocks", "fusionctl.core.timing.refine", "ClockProblem._accumulate"),
    ("clock fit: residuals and Jacobian sums over blocks", "fusionctl.core.timing.refine", "ClockProblem.fit"),
    ("clock fit: residuals and Jacobian sums over blocks", "fusionctl.core.timing.refine", "ClockProblem.residual"),
    ("clock fit: residuals' autocorrelation (FFT)", "fusionctl.core.timing.refine", "noise_scale"),
)


def simulate_bench_run(dest: Path) -> Path:
    """``SIM_RUN`` of ``SIM_PIPELINE`` simulated into ``dest`` by a child process (the simulator's
    numba start-up stays out of the process that measures the ingest)."""
    child_usage("from pathlib import Path\n"
                "from fusionctl.sim import load_simulate_spec, select_runs, simulate_run\n"
                "from fusionctl.sim.campaign import campaign_world\n"
                f"spec = load_simulate_spec({str(SIM_PIPELINE)!r})\n"
                f"simulate_run(spec, campaign_world(spec), select_runs(spec, {SIM_RUN!r})[0], Path({str(dest)!r}))")
    return dest


def _fresh_copy(run: Path, dest: Path) -> Path:
    """A not yet ingested copy of ``run`` (raw/ and run.toml) at ``dest``."""
    import shutil

    shutil.rmtree(dest, ignore_errors=True)
    dest.mkdir(parents=True)
    shutil.copytree(run / "raw", dest / "raw")
    shutil.copy2(run / "run.toml", dest / "run.toml")
    return dest


def bare_reads(run: Path) -> None:
    """polars.read_csv of every raw file of ``run`` (the baseline: reading the bytes, nothing more)."""
    from fusionctl.rundir import read_run_toml

    for dev in read_run_toml(run).devices.values():
        sep, comment = BARE_READ[dev.format]
        pl.read_csv(dev.file, separator=sep, comment_prefix=comment, infer_schema_length=10_000)


class _CpuProfile:
    """CPU seconds (process_time: polars' and the hashing thread's included) by category of
    PROFILE_POINTS, each exclusive of the listed functions it calls; installed by ``patched``."""

    def __init__(self) -> None:
        self.cpu: dict[str, float] = {}
        self.stack: list[list[float]] = []      # per open call: [start, CPU of listed callees]

    def wrap(self, category: str, fn):
        import functools
        import threading

        @functools.wraps(fn)
        def timed(*args, **kwargs):
            if threading.current_thread() is not threading.main_thread():
                return fn(*args, **kwargs)
            self.stack.append([time.process_time(), 0.0])
            try:
                return fn(*args, **kwargs)
            finally:
                start, inner = self.stack.pop()
                spent = time.process_time() - start
                self.cpu[category] = self.cpu.get(category, 0.0) + spent - inner
                if self.stack:
                    self.stack[-1][1] += spent
        return timed

    def patched(self, points: tuple[tuple[str, str, str], ...] | None = None):
        import contextlib
        import importlib

        @contextlib.contextmanager
        def ctx():
            undo = []
            try:
                for category, module, attr in PROFILE_POINTS if points is None else points:
                    owner = importlib.import_module(module)
                    *path, name = attr.split(".")
                    for part in path:
                        owner = getattr(owner, part)
                    original = owner.__dict__[name]
                    setattr(owner, name, self.wrap(category, original))
                    undo.append((owner, name, original))
                yield self
            finally:
                for owner, name, original in reversed(undo):
                    setattr(owner, name, original)
        return ctx()


def _recording_s(run: Path) -> float:
    t = pl.read_parquet(run / "streams" / "robot.parquet", columns=["t_ns"])["t_ns"]
    return float(t.max() - t.min()) * 1e-9


def simulated_ingest(tmp: Path, repeat: int) -> dict:
    """``ingest_run`` of a simulated 150 mm/s triangle, CPU seconds normalised to a 6 s
    recording (the robot log's span), with and without the resampled views (``rates=()``),
    beside the bare reads of the same raw files, interleaved (medians of ``repeat``); the
    first ingest of a fresh process (imports included) from a child; and the CPU split of
    an ingest of each kind (``_CpuProfile``, medians of three)."""
    from fusionctl.stages.ingest import ingest_run

    run = simulate_bench_run(tmp / "sim")
    raw_mb = sum(p.stat().st_size for p in (run / "raw").iterdir()) / 1e6
    work = tmp / "sim-ingest"
    ingest_run(_fresh_copy(run, work), rates=VIEW_RATES_HZ)       # imports and caches of this process
    per6 = 6.0 / _recording_s(work)

    def cpu(fn) -> float:
        t0 = time.process_time()
        fn()
        return time.process_time() - t0

    bare, views, no_views = [], [], []
    for _ in range(repeat):
        bare.append(cpu(lambda: bare_reads(run)))
        _fresh_copy(run, work)
        views.append(cpu(lambda: ingest_run(work, rates=VIEW_RATES_HZ)))
        _fresh_copy(run, work)
        no_views.append(cpu(lambda: ingest_run(work, rates=())))
    med = {k: statistics.median(v) * per6 for k, v in (("bare", bare), ("views", views), ("no_views", no_views))}
    _, _, _, out = child_usage(
        "import time, json\nc0 = time.process_time()\nfrom fusionctl.stages.ingest import ingest_run\n"
        f"c1 = time.process_time()\ningest_run({str(_fresh_copy(run, work))!r}, rates={VIEW_RATES_HZ!r})\n"
        "print(json.dumps([c1 - c0, time.process_time() - c1]))")
    import_s, first_s = json.loads(out.strip().splitlines()[-1])
    figures = {
        "sim_run": SIM_RUN, "sim_recording_s": round(6.0 / per6, 3), "sim_raw_mb": round(raw_mb, 2),
        "sim_goal_cpu_s_per_6s_run": GOAL_CPU_S_PER_6S,
        "sim_ingest_cpu_s_per_6s_run": round(med["views"], 3),
        "sim_ingest_no_views_cpu_s_per_6s_run": round(med["no_views"], 3),
        "sim_baseline_bare_read_cpu_s_per_6s_run": round(med["bare"], 4),
        "sim_ingest_vs_bare_read": round(med["views"] / med["bare"], 1),
        "sim_ingest_no_views_vs_bare_read": round(med["no_views"] / med["bare"], 1),
        "sim_fresh_process_import_cpu_s": round(import_s, 3),
        "sim_fresh_process_first_ingest_cpu_s_per_6s_run": round(first_s * per6, 3),
    }
    for label, rates in (("views", VIEW_RATES_HZ), ("no_views", ())):
        splits: dict[str, list[float]] = {}
        for _ in range(3):        # the median of three profiled ingests, per category
            prof = _CpuProfile()
            _fresh_copy(run, work)
            with prof.patched():
                total = cpu(lambda rates=rates: ingest_run(work, rates=rates))
            prof.cpu["other (plan, hashing, locks, metadata)"] = total - sum(prof.cpu.values())
            for k, v in prof.cpu.items():
                splits.setdefault(k, []).append(v)
        med_split = {k: statistics.median(v) * per6 for k, v in splits.items()}
        figures[f"sim_profile_{label}_cpu_s_per_6s_run"] = {
            k: round(v, 4) for k, v in sorted(med_split.items(), key=lambda kv: -kv[1])}
    return figures


def run(quick: bool = False) -> dict:
    with tempfile.TemporaryDirectory(prefix="fusionctl-bench-ingest-") as tmp:
        tmp = Path(tmp)
        figures = simulated_ingest(tmp, repeat=3 if quick else 7)
        # 171 MB, the reference file, quick too: on a 17 MB file the fixed costs of an
        # ingest (checks, flush, threads: ~0.03 s) hide the throughput
        rec = write_recording(tmp / "throughput", 200.0)
        figures.update(throughput(rec / "raw" / "rtde.csv", tmp / "robot.parquet", repeat=3))
        if not quick:
            figures.update(one_hour(tmp))
        return figures
