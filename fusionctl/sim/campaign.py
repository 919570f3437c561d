"""``simulate_campaign``: runs of a spec -> run folders with raw vendor files and truth.

Determinism: every random number comes from a numpy Generator seeded by (campaign seed,
purpose) for the world (true robot, sensing unit, tracker placement) and by (campaign seed,
run name, purpose) for a run, so ``--only`` reproduces a run of the full campaign byte for
byte, whatever ``jobs`` is. Nothing depends on the time of day.

Atomicity: the whole output folder is built beside its final name and renamed at the end
(``fusionctl.io.atomic.atomic_dir``); an interrupted simulate leaves no half-written run.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fnmatch
import hashlib
import json
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import tomli_w
from scipy.spatial.transform import Rotation
from threadpoolctl import threadpool_limits

import fusionctl.sim.chain as chain
import fusionctl.sim.controller as controller
import fusionctl.sim.dynamics as dynamics
import fusionctl.sim.heldout as heldout
import fusionctl.sim.sensors as sensors
import fusionctl.sim.writers as writers
from fusionctl import __version__
from fusionctl.errors import ConfigError, OutputExistsError
from fusionctl.io.atomic import atomic_dir, write_text
from fusionctl.io.parquet import write_table
from fusionctl.progress import Progress, emit
from fusionctl.rundir import TRUTH_DIR, write_run_toml
from fusionctl.sim.spec import RunSpec, SimulateSpec, load_simulate_spec, parse_simulate
from fusionctl.sim.truth import World, build_world

NS = 1_000_000_000
TICK_NS = 2_000_000          # one 500 Hz controller cycle
MARGIN_S = 0.05              # world time beyond the device skews (IMU windows need 10 ms before)
SHEET_STANDOFF_M = 0.05      # SICK Speetec 1D working distance 50 +/- 5 mm (the paper, section 2.1)


def _word(text: str) -> int:
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "little")


def world_rng(seed: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, _word("world")]))


def held_out_rng(seed: int) -> np.random.Generator:
    """The held-out sources' own stream: turning them on changes no other draw."""
    return np.random.default_rng(np.random.SeedSequence([seed, _word("held-out world")]))


def campaign_world(spec: SimulateSpec) -> World:
    return build_world(spec, world_rng(spec.seed), held_out_rng(spec.seed))


def run_world(spec: SimulateSpec, world: World, run: RunSpec) -> tuple[World, float]:
    """The world during ``run`` and its temperature rise (K): thermal drift moves the true robot."""
    if world.held_out is None:
        return world, 0.0
    dT = heldout.run_temperature_k(spec, run)
    cal = heldout.thermal_calibration(world.nominal, world.true_calibration, dT, spec.held_out,
                                      world.held_out.zero_drift_rad_per_k)
    return dataclasses.replace(world, true_calibration=cal), dT


def run_seed(seed: int, name: str) -> int:
    """The run's own seed (63 bit), derived from the campaign seed and the run name."""
    a, b = np.random.SeedSequence([seed, _word("run"), _word(name)]).generate_state(2, dtype=np.uint32)
    return int((int(a) << 31) ^ int(b))


def _rng(rseed: int, purpose: str) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([rseed, _word(purpose)]))


@dataclass
class RunTimings:
    """CPU seconds (``time.process_time``) per stage of one run, and the simulated span (s)."""

    plan: float = 0.0
    dynamics: float = 0.0
    kinematics: float = 0.0
    sensors: float = 0.0
    writing: float = 0.0
    world_s: float = 0.0
    wall: float = 0.0        # wall seconds of the whole run (perf_counter)
    recording_s: float = 0.0  # span of the robot log (s): the run's length as a recording

    def as_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)


def _tcp_pose_and_speed(fk: chain.ChainKinematics, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(pose x y z rx ry rz, speed vx vy vz wx wy wz) of the TCP as the controller reports them,
    from ``fk`` = ``chain.chain_kinematics`` of the controller model with the tool as its first
    frame and ``jacobians=True``: the speed is its LOCAL_WORLD_ALIGNED Jacobian times ``qd``, the
    product per sample as numpy makes it for Pinocchio's (C-ordered) Jacobian."""
    pos = np.ascontiguousarray(fk.frames[:, 0, :3, 3])
    rot = np.ascontiguousarray(fk.frames[:, 0, :3, :3])
    speed = dynamics.batched_matvec(fk.jacobians[:, 0], np.ascontiguousarray(qd, dtype=float), fortran=False)
    rotvec = Rotation.from_matrix(rot).as_rotvec()   # UR convention: axis * angle, angle in [0, pi]
    return np.hstack([pos, rotvec]), speed


def _controller_fields(ctrl_kin, tq: np.ndarray, tqd: np.ndarray, tqdd: np.ndarray, actual_q: np.ndarray,
                       actual_qd: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(target moment = RNEA of the controller model at the targets, actual TCP pose, actual
    TCP speed, target TCP pose), each as its per-sample Pinocchio call (``rnea``;
    ``computeFrameJacobian`` in LOCAL_WORLD_ALIGNED and ``updateFramePlacement`` of the tool)
    gives it, from two compiled chain passes (``fusionctl.sim.chain``, Pinocchio's bits)."""
    model, tool = ctrl_kin.model, [ctrl_kin.frame_id("tool")]
    target = chain.chain_kinematics(model, tq, tqd, tqdd, tool, forces=True, jacobians=True)
    actual = chain.chain_kinematics(model, actual_q, actual_qd, np.zeros_like(actual_qd), tool, jacobians=True)
    moment = np.ascontiguousarray(target.joint_forces[:, :, 5])   # RNEA's tau = S^T f (revolute z)
    actual_pose, actual_speed = _tcp_pose_and_speed(actual, actual_qd)
    target_pose, _ = _tcp_pose_and_speed(target, tqd)
    return moment, actual_pose, actual_speed, target_pose


def _matrix(T: np.ndarray) -> list[list[float]]:
    return [[float(x) for x in row] for row in np.asarray(T)]


def simulate_run(spec: SimulateSpec, world: World, run: RunSpec, run_dir: Path, *,
                 reference: bool = False) -> RunTimings:
    """Simulate ``run`` and write its run folder (raw/, run.toml, truth/truth.parquet,
    truth/simulation.toml) into ``run_dir``. ``reference``: with the loops the fast paths
    replaced (``fusionctl.sim.reference``; the same bytes, for the benchmark's baseline).

    One BLAS thread: the simulator's linear algebra is 3x3 to 6x6 (and a banded spline solve);
    OpenBLAS's extra threads did no useful work there but spun after each call, costing about
    0.05 CPU-s per run (and wall on a 2-core machine). The limiter's own cost is in ``plan``;
    ``reference`` runs without it (the code before, in full)."""
    cpu0, wall0 = time.process_time(), time.perf_counter()
    # the reference run is the code before this change in full: BLAS threads as they were
    with contextlib.nullcontext() if reference else threadpool_limits(limits=1, user_api="blas"):
        tm = _simulate_run(spec, world, run, run_dir, reference)
    tm.plan += (time.process_time() - cpu0) - (tm.plan + tm.dynamics + tm.kinematics + tm.sensors + tm.writing)
    tm.wall = time.perf_counter() - wall0
    return tm


def _simulate_run(spec: SimulateSpec, world: World, run: RunSpec, run_dir: Path, reference: bool) -> RunTimings:
    tm = RunTimings()
    dense_of, w, loops, fields_of = dynamics.dense_kinematics, writers, None, _controller_fields
    if reference:
        import fusionctl.sim.reference as ref

        dense_of, w, loops, fields_of = ref.dense_kinematics, ref, ref, ref.controller_fields
    rseed = run_seed(spec.seed, run.name)
    clocks = spec.clocks
    pre = post = clocks.start_skew_max_s + MARGIN_S
    t0 = time.process_time()
    world, temperature_k = run_world(spec, world, run)
    ho = world.held_out
    ctrl_kin = world.controller_kinematics()
    true_kin = world.true_kinematics()
    cmd = controller.plan_command(spec, run, ctrl_kin, pre, post)
    t1 = time.process_time()
    gear = heldout.gear_model(spec.held_out, spec.joints.stiffness_nm_rad, ho) if ho is not None else None
    states = dynamics.simulate_joints(true_kin, cmd.t, cmd.q, spec.servo, spec.joints, gear, loops=loops)
    t2 = time.process_time()
    dense = dense_of(true_kin, states, spec.held_out if ho is not None else None)
    t3 = time.process_time()
    tm.plan, tm.dynamics, tm.kinematics, tm.world_s = t1 - t0, t2 - t1, t3 - t2, float(cmd.t[-1])

    # --- robot controller log (reference clock) ---
    rate = controller.CONTROL_RATE_HZ
    i0, i1 = int(round(pre * rate)), len(cmd.t) - 1 - int(round(post * rate))
    rows = np.arange(i0, i1 + 1)
    if clocks.controller_start_s > 0:
        first_tick = int(round(clocks.controller_start_s * NS / TICK_NS))
    else:
        first_tick = int(_rng(rseed, "controller-clock").integers(60 * 500, 429_000 * 500))
    tick0 = first_tick - i0                       # controller tick at world time 0
    t_ref0 = tick0 * TICK_NS / NS
    t_ns = (tick0 + rows).astype(np.int64) * TICK_NS
    timestamps = [round(int(k) * 0.002, 3) for k in (tick0 + rows)]
    fine = rows * states.substeps
    enc = sensors.encoders(_rng(rseed, "encoders"), states, fine, spec.encoder, spec.joints,
                           side=spec.held_out.encoder_side)
    tq, tqd, tqdd = cmd.q[rows], cmd.qd[rows], cmd.qdd[rows]
    moment, actual_pose, actual_speed, target_pose = fields_of(ctrl_kin, tq, tqd, tqdd, enc.actual_q, enc.actual_qd)
    kt = np.asarray(spec.joints.torque_constant_nm_a)
    target_current = (moment + sensors.friction(tqd, spec.joints)) / kt

    # --- devices on their own clocks ---
    ref_start, ref_end = float(t_ns[0]) / NS, float(t_ns[-1]) / NS
    rec_imu = sensors.device_recording(_rng(rseed, "clock-imu"), clocks, "imu", spec.imu.rate_hz, ref_start,
                                       ref_end, tick_hz=sensors.STF_HZ)
    rec_opt = sensors.device_recording(_rng(rseed, "clock-optical"), clocks, "optical", spec.optical.rate_hz,
                                       ref_start, ref_end)
    rec_trk = sensors.device_recording(_rng(rseed, "clock-tracker"), clocks, "tracker", spec.tracker.rate_hz,
                                       ref_start, ref_end)
    imu = sensors.imu(_rng(rseed, "imu"), dense, rec_imu, spec.imu, t_ref0,
                      None if ho is None else (ho.imu_acc_matrix, ho.imu_gyr_matrix))
    opt = sensors.optical(_rng(rseed, "optical"), dense, rec_opt, spec.optical, clocks, t_ref0)
    trk = sensors.tracker(_rng(rseed, "tracker"), dense, rec_trk, spec.tracker, world.T_tracker_base, t_ref0, ho)
    t4 = time.process_time()
    tm.sensors = t4 - t3

    # --- files ---
    raw = run_dir / "raw"
    raw.mkdir(parents=True, exist_ok=True)
    imu_name = f"MT_{spec.imu.device_id}-000.txt"
    w.write_rtde(raw / "rtde.csv", timestamps, {
        "target_q": tq, "target_qd": tqd, "target_qdd": tqdd, "target_current": target_current,
        "target_moment": moment, "actual_q": enc.actual_q, "actual_qd": enc.actual_qd,
        "actual_current": enc.actual_current, "actual_TCP_pose": actual_pose, "actual_TCP_speed": actual_speed,
        "target_TCP_pose": target_pose})
    w.write_xsens(raw / imu_name, imu.packet_counter, imu.sample_time_fine, imu.acc, imu.gyr,
                        rate_hz=spec.imu.rate_hz)
    w.write_optical(raw / "optical.csv", opt.t_stamp, opt.distance_um, rate_hz=spec.optical.rate_hz,
                          names=true_kin.optical_names)
    w.write_tracker(raw / "tracker.csv", rec_trk.t_dev, trk.xyz_m, rate_hz=spec.tracker.rate_hz)
    truth_dir = run_dir / TRUTH_DIR
    truth_dir.mkdir(parents=True, exist_ok=True)
    _write_truth(truth_dir / "truth.parquet", spec, world, cmd, states, dense, rows, fine, t_ns, t_ref0,
                 {"imu": rec_imu.clock, "optical": rec_opt.clock, "tracker": rec_trk.clock}, imu, opt, trk, rseed,
                 temperature_k)
    write_run_toml(run_dir, _run_doc(spec, run, rseed, imu_name))
    write_text(truth_dir / "simulation.toml", _simulation_toml(spec, rseed))
    tm.writing = time.process_time() - t4
    tm.recording_s = float(t_ns[-1] - t_ns[0]) / NS
    return tm


def _write_truth(path: Path, spec: SimulateSpec, world: World, cmd: controller.Command,
                 states: dynamics.JointStates, dense: dynamics.DenseKinematics, rows: np.ndarray,
                 fine: np.ndarray, t_ns: np.ndarray, t_ref0: float, clocks: dict[str, sensors.Clock],
                 imu: sensors.ImuSamples, opt: sensors.OpticalSamples, trk: sensors.TrackerSamples,
                 rseed: int, temperature_k: float = 0.0) -> None:
    dense_rows = rows * int(dynamics.DENSE_RATE_HZ / controller.CONTROL_RATE_HZ)
    tcp, smr = dense.tcp[dense_rows], dense.smr[dense_rows]
    T = world.T_tracker_base
    smr_tr = smr @ T[:3, :3].T + T[:3, 3]
    cols: dict[str, Any] = {"t_ns": t_ns}
    for i in range(6):
        cols[f"q_{i}"] = states.q_link[fine, i]
    for i in range(6):
        cols[f"q_motor_{i}"] = states.q_motor[fine, i]
    for prefix, arr in (("tcp", tcp), ("smr", smr), ("smr_tracker", smr_tr), ("cmd", cmd.tcp[rows])):
        for i, axis in enumerate("xyz"):
            cols[f"{prefix}_{axis}"] = arr[:, i]
    cols["segment"] = cmd.segment[rows].astype(np.int64)
    df = pl.DataFrame(cols)
    robot_clock = sensors.Clock(0.0, 0.0, float(t_ns[0]) / NS)
    dwells = []
    if cmd.poses:   # calibration: when the robot rests at each pose
        pid = cmd.pose_id[rows]
        edges = np.flatnonzero(np.diff(np.r_[-2, pid, -2]) != 0)
        for a, b in zip(edges[:-1], edges[1:]):
            if pid[a] > 0:
                dwells.append({"pose": int(pid[a]), "t_start_ns": int(t_ns[a]), "t_end_ns": int(t_ns[b - 1])})
    tool = world.tool_true
    true_kin = world.true_kinematics()
    os_z = [true_kin.pose(states.q_link[0], name)[2, 3] for name in true_kin.optical_names]
    truth = {
        "clocks": {"robot": robot_clock.as_dict(), **{k: c.as_dict() for k, c in clocks.items()}},
        "T_tracker_base": _matrix(T),
        "true_calibration": _calibration_dict(world.true_calibration),
        "controller_calibration": _calibration_dict(world.controller_calibration),
        "smr_tool_m": [float(x) for x in tool.smr_tool],
        "tool": {"T_flange_tool": _matrix(tool.T_flange_tool), "T_tool_imu": _matrix(tool.T_tool_imu),
                 "optical": [{"name": o.name, "xyz_m": list(o.xyz), "axis_tool": list(o.axis)} for o in tool.optical],
                 "smr_tool_m": [float(x) for x in tool.smr_tool]},
        "waypoints_m": cmd.waypoints_m,
        "segment_labels": list(cmd.segment_labels),
        "calibration_poses": cmd.poses,
        "dwells": dwells,
        "motion_ns": [int(round((t_ref0 + cmd.motion_start_s) * NS)), int(round((t_ref0 + cmd.motion_end_s) * NS))],
        "joints": {"stiffness_nm_rad": states.stiffness.tolist(), "damping_nm_s_rad": states.damping.tolist(),
                   "integration_rate_hz": controller.CONTROL_RATE_HZ * states.substeps},
        "imu": {"acc_bias_mean_m_s2": imu.acc_bias.mean(axis=0).tolist(),
                "gyr_bias_mean_rad_s": imu.gyr_bias.mean(axis=0).tolist(),
                "packet_counter_start": int(imu.packet_counter[0]),
                "sample_time_fine_start": int(imu.sample_time_fine[0])},
        "optical": {"scale": opt.scale.tolist(), "decorrelation_factor": opt.slip_factor.tolist()},
        "tracker": {"n_dropout_samples": int(trk.dropout.sum()), "n_samples": int(len(trk.dropout))},
        # the sheet: the plane 50 mm (the Speetec working distance) below the optical sensors
        "sheet": {"z_m": float(np.mean(os_z)) - SHEET_STANDOFF_M if os_z else None,
                  "standoff_m": SHEET_STANDOFF_M},
        "run_seed": rseed,
    }
    if world.held_out is not None:
        truth["held_out"] = {"realism": spec.realism, "encoder_side": spec.held_out.encoder_side,
                             "temperature_rise_k": temperature_k, **world.held_out.as_dict()}
    write_table(df, path, metadata={"truth": truth, "config_hash": _spec_hash(spec)})


def _calibration_dict(cal) -> dict[str, Any]:
    return {"robot": cal.robot, "delta_theta": list(cal.delta_theta), "delta_a": list(cal.delta_a),
            "delta_d": list(cal.delta_d), "delta_alpha": list(cal.delta_alpha)}


def _spec_hash(spec: SimulateSpec) -> str:
    from fusionctl.config import config_hash

    return config_hash({"robot": spec.robot, "tool": spec.tool, "seed": spec.seed, **spec.physics()})


def _plain(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    return obj


def _run_doc(spec: SimulateSpec, run: RunSpec, rseed: int, imu_name: str) -> dict[str, Any]:
    return {
        "fusionctl_version": __version__,
        "description": f"simulated by fusionctl simulate: {run.path} at {run.feed_mm_s:g} mm/s, "
                       f"repetition {run.repetition} of campaign '{spec.name}'",
        "path": run.path, "feed_mm_s": float(run.feed_mm_s), "repetition": run.repetition,
        "robot": spec.robot, "tool": spec.tool, "seed": spec.seed, "simulated": True,
        "devices": {
            "robot": {"file": "raw/rtde.csv", "format": "rtde"},
            "imu": {"file": f"raw/{imu_name}", "format": "xsens"},
            "optical": {"file": "raw/optical.csv", "format": "optical-daq"},
            "tracker": {"file": "raw/tracker.csv", "format": "tracker-csv"},
        },
    }


def _simulation_toml(spec: SimulateSpec, rseed: int) -> str:
    """truth/simulation.toml: every physical parameter the run was simulated with (scoring only)."""
    doc = {"simulation": {"campaign": spec.name, "run_seed": rseed, "realism": spec.realism,
                          **_plain(spec.physics())}}
    return ("# The simulator's parameters of this run: for scoring, benchmarks and tests only.\n"
            "# No estimator, calibration or registration reads this folder (docs/simulator.md).\n"
            + tomli_w.dumps(doc))


# --- campaign ----------------------------------------------------------------------------------

def select_runs(spec: SimulateSpec, only: str | None) -> list[RunSpec]:
    """The runs whose names match the glob ``only`` (all when None)."""
    runs = spec.run_specs()
    if only is None:
        return runs
    chosen = [r for r in runs if fnmatch.fnmatchcase(r.name, only)]
    if not chosen:
        raise ConfigError(f"--only '{only}' matches no run; runs: {', '.join(r.name for r in runs)}.", key="--only")
    return chosen


def _pipeline_text(spec: SimulateSpec) -> str:
    if spec.source_text is not None:
        return spec.source_text
    sim: dict[str, Any] = {"seed": spec.seed,
                           "runs": [{"path": g.path, "feed_mm_s": g.feed_mm_s, "repetitions": g.repetitions}
                                    for g in spec.runs]}
    if spec.realism != "matched":
        sim["realism"] = spec.realism
    defaults = parse_simulate({"simulate": {"realism": spec.realism, "runs": [{"path": "triangle", "feed_mm_s": 1.0}]}})
    for name, table in spec.physics().items():
        changed = {k: v for k, v in table.items() if v != getattr(getattr(defaults, name), k)}
        if changed:
            sim[name] = _plain(changed)
    doc = {"name": spec.name, "robot": spec.robot, "tool": spec.tool, "simulate": sim}
    origin = f" (from {spec.source}, with changes)" if spec.source else ""
    return (f"# Written by `fusionctl simulate`: the campaign it simulated{origin}.\n"
            "# `fusionctl simulate pipeline.toml --out DIR` simulates it again, byte for byte.\n"
            + tomli_w.dumps(_plain(doc)))


MAX_RUN_S = 1800.0


def _check_duration(spec: SimulateSpec, run: RunSpec) -> None:
    """Refuse a run that would last longer than MAX_RUN_S (a typo in the feed, usually)."""
    if run.path == "calibration":
        return   # bounded by the pose count and the moveJ limits
    from fusionctl.core import paths as P

    pc = spec.path
    plan = P.plan_planar(P.path_geometry(run.path), feed_m_s=run.feed_mm_s * 1e-3, a_max=pc.acceleration_m_s2,
                         j_max=pc.jerk_m_s3, centre_m=pc.centre_m, run_in_m=np.asarray(pc.run_in_mm) * 1e-3,
                         standstill_start_s=pc.standstill_start_s, standstill_end_s=pc.standstill_end_s,
                         dwell_s=pc.dwell_s, rate_hz=1.0)
    if plan.motion_end_s > MAX_RUN_S:
        raise ConfigError(f"run {run.name} would last {plan.motion_end_s:.0f} s at {run.feed_mm_s:g} mm/s; "
                          f"the simulator takes runs up to {MAX_RUN_S:.0f} s, so raise the feed.",
                          key="feed_mm_s")


def _worker(args: tuple[SimulateSpec, RunSpec, str]) -> tuple[str, dict[str, float]]:
    spec, run, folder = args
    world = campaign_world(spec)
    tm = simulate_run(spec, world, run, Path(folder) / run.name)
    return run.name, tm.as_dict()


def simulate_campaign(spec: SimulateSpec | str | Path, out_dir: str | Path, *, seed: int | None = None,
                      only: str | None = None, overwrite: bool = False, jobs: int = 1,
                      timings: dict[str, dict[str, float]] | None = None,
                      progress: Progress | None = None) -> list[Path]:
    """Simulate the runs of ``spec`` (a SimulateSpec or a pipeline file) into ``out_dir``.

    ``seed`` overrides the spec's seed; ``only`` is a glob on run names; an existing
    ``out_dir`` is refused unless ``overwrite`` (and then only if it is a simulate output,
    i.e. holds campaign.json). ``jobs`` > 1 simulates runs in parallel processes (same bytes).
    Returns the run folders. ``timings`` (optional) receives seconds per stage per run;
    ``progress`` gets a "simulate" step (the run, done of total) as each run is finished.
    """
    if not isinstance(spec, SimulateSpec):
        spec = load_simulate_spec(spec)
    if seed is not None and seed != spec.seed:   # the file no longer says what was simulated
        spec = dataclasses.replace(spec, seed=seed, source_text=None)
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ConfigError(f"--jobs must be a positive integer, got {jobs!r}.", key="--jobs")
    runs = select_runs(spec, only)
    for r in runs:
        _check_duration(spec, r)
    out = Path(out_dir)
    if out.exists():
        if not out.is_dir():
            raise OutputExistsError("exists and is not a folder; choose another --out.", file=out)
        if any(out.iterdir()):
            if not overwrite:
                raise OutputExistsError("exists and is not empty; pass --overwrite to replace it, "
                                        "or choose another --out.", file=out)
            if not (out / "campaign.json").is_file():
                raise OutputExistsError("exists and is not a fusionctl simulate output (no campaign.json); "
                                        "refusing to replace it.", file=out)
    world = campaign_world(spec)   # fail early on an unreachable workspace etc.
    results: dict[str, dict[str, float]] = {}
    with atomic_dir(out) as tmp:
        if jobs == 1 or len(runs) == 1:
            for r in runs:
                results[r.name] = simulate_run(spec, world, r, tmp / r.name).as_dict()
                emit(progress, "simulate", done=len(results), total=len(runs), item=r.name)
        else:
            import multiprocessing as mp

            # spawn, not fork: the parent may hold polars/BLAS thread pools
            with ProcessPoolExecutor(max_workers=min(jobs, len(runs)), mp_context=mp.get_context("spawn")) as ex:
                futures = [ex.submit(_worker, (spec, r, str(tmp))) for r in runs]
                for fut in as_completed(futures):
                    name, tm = fut.result()
                    results[name] = tm
                    emit(progress, "simulate", done=len(results), total=len(runs), item=name)
        entries = [{"name": r.name, "path": r.path, "feed_mm_s": r.feed_mm_s, "repetition": r.repetition,
                    "seed": spec.seed, "run_seed": run_seed(spec.seed, r.name)} for r in runs]
        doc = {"fusionctl_version": __version__, "name": spec.name, "robot": spec.robot, "tool": spec.tool,
               "seed": spec.seed, "only": only, "runs": entries}
        write_text(tmp / "campaign.json", json.dumps(doc, indent=2, sort_keys=True) + "\n")
        write_text(tmp / "pipeline.toml", _pipeline_text(spec))
    if timings is not None:
        timings.update({r.name: results[r.name] for r in runs})
    return [out / r.name for r in runs]
