"""simulate: one triangle run at 150 mm/s against the code it replaced, then the paper campaign.

Goal (issue #17): at most 0.5 s per 6 s simulated run. Part 1 (``run_*``) profiles
``triangle_f150_r01`` of pipelines/walderich2024.toml in this process, held-out physics (the
paper pipeline's default) and matched, and normalises to a 6 s recording (the robot log's
span). Same-run baselines, interleaved with the measured runs so both see the same load:
``before``: ``simulate_run(reference=True)``, the numpy loops and per-value writers this
change replaced (fusionctl.sim.reference), its bytes checked identical to the fast run's;
``floor``: what the run cannot avoid while its outputs stay byte-identical, timed bare: one
pass of the compiled ABA (``fusionctl.sim.stepping``: Pinocchio's ABA, bit for bit) over as
many states as the integration has steps, one pass of the compiled chain kinematics over the
2 kHz samples
(``fusionctl.sim.chain``: Pinocchio's placements, frame velocities and accelerations and, with
held-out structure, RNEA's joint forces, bit for bit) and the bulk formatting of as many RTDE
floats (``rtde_python_repr`` is ``repr`` of them, what the format is defined by). The bare
Pinocchio calls the dynamics and kinematics made before (ABA per integration step,
forwardKinematics and RNEA per sample, from Python) are timed too
(``dynamics_vs_pinocchio_aba_calls``, ``kinematics_vs_pinocchio_calls``: the stage, everything
around included, over them). ``*_vs_bare_*``: a stage over its floor. CPU seconds
(``process_time``), medians of repetitions; the machine is shared, so read the ratios.
The first run of a process also pays numba's import and start-up (compiled stepping, chain
kinematics and integration loop): reported apart, from a fresh process, once per worker.

Part 2 (``campaign_*``): ``simulate_campaign`` with two workers (quick: one run of each path),
per-run CPU seconds and the per-stage split; baseline in the same process: the bare cost of the
compiled ABA over as many states as the integration has steps (``dynamics_vs_bare_aba``).
Nothing is asserted.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pinocchio as pin

from fusionctl.sim import load_simulate_spec, parse_simulate, select_runs, simulate_campaign, simulate_run
from fusionctl.sim import chain, controller, dynamics, stepping, writers
from fusionctl.sim.campaign import MARGIN_S, campaign_world, run_world
from fusionctl.sim.controller import CONTROL_RATE_HZ
from fusionctl.sim.dynamics import substeps_for

PIPELINE = Path(__file__).resolve().parents[2] / "pipelines" / "walderich2024.toml"
RUN = "triangle_f150_r01"
GOAL_S_PER_6S = 0.5
STAGES = ("plan", "dynamics", "kinematics", "sensors", "writing")


def _compiled_aba_seconds(model, q: np.ndarray, v: np.ndarray, tau: np.ndarray, n_steps: int) -> float:
    """CPU seconds of the compiled ABA (``fusionctl.sim.stepping``) over ``n_steps`` copies of
    the state (q, v, tau), the inputs laid out beforehand."""
    qvt = np.ascontiguousarray(np.repeat(np.stack([q, v, tau])[None], n_steps, axis=0))
    consts, work, ddq = stepping.chain_dynamics(model), stepping.aba_work(len(q)), np.empty((n_steps, len(q)))
    t0 = time.process_time()
    stepping.aba_batch(qvt, *consts, *work, ddq)
    return time.process_time() - t0


def _bare_aba_seconds(spec, n_steps: int) -> float:
    """The compiled ABA's CPU seconds for ``n_steps`` steps, from a pass over 20 000 states."""
    kin = campaign_world(spec).true_kinematics()
    q = np.array(spec.path.home_q_rad)
    m = 20000
    return _compiled_aba_seconds(kin.model, q, np.zeros(6), kin.gravity_torque(q), m) / m * n_steps


def _digest(folder: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            h.update(p.relative_to(folder).as_posix().encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def _floors(spec, run) -> dict[str, float]:
    """CPU seconds of the bare calls ``run`` cannot avoid (see the module docstring)."""
    world, _ = run_world(spec, campaign_world(spec), run)
    pre = spec.clocks.start_skew_max_s + MARGIN_S
    cmd = controller.plan_command(spec, run, world.controller_kinematics(), pre, pre)
    kin = world.true_kinematics()
    model, data = kin.model, kin.data
    n_sub = substeps_for(kin, cmd.q[0], spec.joints)
    n_steps = (len(cmd.t) - 1) * n_sub + 1
    n_dense = (len(cmd.t) - 1) * int(dynamics.DENSE_RATE_HZ / CONTROL_RATE_HZ) + 1
    structural = world.held_out is not None and any(
        x > 0 for x in (*spec.held_out.tilt_stiffness_nm_rad, *spec.held_out.link_bending_ei_nm2))
    q, v, a = cmd.q[len(cmd.q) // 2].copy(), cmd.qd[len(cmd.q) // 2].copy(), cmd.qdd[len(cmd.q) // 2].copy()
    tau = kin.inverse_dynamics(q, v, a)
    aba, fk, rnea = pin.aba, pin.forwardKinematics, pin.rnea
    t0 = time.process_time()
    for _ in range(n_steps):
        aba(model, data, q, v, tau)
    t1 = time.process_time()
    for _ in range(n_dense):
        fk(model, data, q, v, a)
    if structural:
        for _ in range(n_dense):
            rnea(model, data, q, v, a)
    t2 = time.process_time()
    t_aba = _compiled_aba_seconds(model, q, v, tau, n_steps)
    frames = [kin.frame_id(f) for f in ("flange", "tool", "smr", "imu", *kin.optical_names)]
    qs, vs, as_ = (np.repeat(x[None], n_dense, axis=0) for x in (q, v, a))
    t_chain = time.process_time()
    chain.chain_kinematics(model, qs, vs, as_, frames, forces=structural)
    t_chain = time.process_time() - t_chain
    n_rows = len(cmd.t) - int(round(pre * CONTROL_RATE_HZ)) * 2
    floats = np.random.default_rng(0).normal(0.0, 1.0, (n_rows, 67))
    t3 = time.process_time()
    writers.repr_rows(floats, " ", "\r\r\n")
    t4 = time.process_time()
    repr(floats.tolist())
    t5 = time.process_time()
    return {"aba_s": t_aba, "pinocchio_aba_s": t1 - t0, "kinematics_s": t_chain, "pinocchio_fk_rnea_s": t2 - t1,
            "rtde_format_s": t4 - t3, "rtde_python_repr_s": t5 - t4,
            "steps": n_steps, "dense": n_dense, "structural": structural}


def _first_run_overhead_s() -> dict[str, float]:
    """CPU seconds of numba's import, its start-up with the first compiled call (the stepping, from
    numba's cache) and the chain kinematics' first call in a fresh process (once per worker);
    numpy, scipy, pinocchio, polars and pyarrow are imported before the clock starts."""
    code = ("import numpy as np, scipy.signal, scipy.interpolate, scipy.linalg, pinocchio, polars, pyarrow\n"
            "import time\n"
            "t0 = time.process_time()\n"
            "import numba\n"
            "t1 = time.process_time()\n"
            "from fusionctl.sim import chain, dynamics, stepping\n"
            "d = np.zeros((2, 6))\n"
            "stepping.linear_torque(0, d, d, np.zeros((3, 6)))\n"
            "t2 = time.process_time()\n"
            "from fusionctl.core.kinematics import RobotKinematics\n"
            "from fusionctl.robots import load_robot\n"
            "kin = RobotKinematics(load_robot('ur5e'))\n"
            "t3 = time.process_time()\n"
            "chain.chain_kinematics(kin.model, d, d, d, [kin.frame_id('tool')], forces=True)\n"
            "t4 = time.process_time()\n"
            "dynamics.link_loop_linear(kin.model, None, np.zeros(6), d, np.ones(6), np.ones(6), 1e-3)\n"
            "t5 = time.process_time()\n"
            "print(t1 - t0, t2 - t1, t4 - t3, t5 - t4)\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}
    try:
        res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
        imp, start, first_chain, first_loop = (float(x) for x in res.stdout.split()[-4:])
    except (subprocess.CalledProcessError, ValueError):
        return {"first_run_in_a_process_extra_cpu_s": float("nan")}
    return {"first_run_in_a_process_extra_cpu_s": round(imp + start + first_chain + first_loop, 3),
            "first_run_split_cpu_s": {"numba_import": round(imp, 3), "numba_start_and_stepping_cache": round(start, 3),
                                      "chain_kinematics_cache": round(first_chain, 3),
                                      "integration_loop_cache": round(first_loop, 3)}}


def _profile_run(realism: str, reps: int, tmp: Path) -> dict:
    doc = load_simulate_spec(PIPELINE)
    if realism != doc.realism:
        import tomllib

        raw = tomllib.loads(PIPELINE.read_text())
        raw["simulate"]["realism"] = realism
        spec = parse_simulate(raw)
    else:
        spec = doc
    run = select_runs(spec, RUN)[0]
    world = campaign_world(spec)
    simulate_run(spec, world, run, tmp / f"{realism}-warm")         # numba, imports, caches
    simulate_run(spec, world, run, tmp / f"{realism}-warm-ref", reference=True)
    fast, before, floors = [], [], []
    for i in range(reps):                                           # interleaved: the same load for both
        fast.append(simulate_run(spec, world, run, tmp / f"{realism}-fast-{i}"))
        before.append(simulate_run(spec, world, run, tmp / f"{realism}-ref-{i}", reference=True))
        floors.append(_floors(spec, run))
    identical = all(_digest(tmp / f"{realism}-fast-{i}") == _digest(tmp / f"{realism}-ref-{i}") for i in range(reps))
    med = lambda xs: statistics.median(xs)  # noqa: E731
    cpu = [sum(getattr(t, k) for k in STAGES) for t in fast]
    cpu_before = [sum(getattr(t, k) for k in STAGES) for t in before]
    floor = [f["aba_s"] + f["kinematics_s"] + f["rtde_format_s"] for f in floors]
    per6 = 6.0 / fast[0].recording_s
    p = f"run_{realism.replace('-', '_')}"
    return {
        f"{p}_recording_s": round(fast[0].recording_s, 3),
        f"{p}_cpu_s": round(med(cpu), 3),
        f"{p}_wall_s": round(med([t.wall for t in fast]), 3),
        f"{p}_cpu_s_per_6s_run": round(med(cpu) * per6, 3),
        f"{p}_within_goal_{GOAL_S_PER_6S}_s_per_6s": bool(med(cpu) * per6 <= GOAL_S_PER_6S),
        f"{p}_stage_cpu_s": {k: round(med([getattr(t, k) for t in fast]), 3) for k in STAGES},
        f"{p}_baseline_before_cpu_s": round(med(cpu_before), 3),
        f"{p}_baseline_before_wall_s": round(med([t.wall for t in before]), 3),
        f"{p}_baseline_before_cpu_s_per_6s_run": round(med(cpu_before) * per6, 3),
        f"{p}_baseline_before_stage_cpu_s": {k: round(med([getattr(t, k) for t in before]), 3) for k in STAGES},
        f"{p}_speedup_vs_before": round(med(cpu_before) / med(cpu), 2),
        f"{p}_bytes_identical_to_before": identical,
        f"{p}_floor_cpu_s": round(med(floor), 3),
        f"{p}_floor_cpu_s_per_6s_run": round(med(floor) * per6, 3),
        f"{p}_floor_split_cpu_s": {"compiled_aba": round(med([f["aba_s"] for f in floors]), 3),
                                   "compiled_chain_kinematics": round(med([f["kinematics_s"] for f in floors]), 3),
                                   "rtde_bulk_format": round(med([f["rtde_format_s"] for f in floors]), 3)},
        f"{p}_rtde_python_repr_cpu_s": round(med([f["rtde_python_repr_s"] for f in floors]), 3),
        f"{p}_dynamics_vs_bare_aba": round(med([t.dynamics for t in fast]) / med([f["aba_s"] for f in floors]), 2),
        f"{p}_pinocchio_aba_calls_cpu_s": round(med([f["pinocchio_aba_s"] for f in floors]), 3),
        f"{p}_dynamics_vs_pinocchio_aba_calls": round(med([t.dynamics for t in fast])
                                                      / med([f["pinocchio_aba_s"] for f in floors]), 2),
        f"{p}_kinematics_vs_bare_chain": round(med([t.kinematics for t in fast])
                                               / med([f["kinematics_s"] for f in floors]), 2),
        f"{p}_pinocchio_fk_rnea_calls_cpu_s": round(med([f["pinocchio_fk_rnea_s"] for f in floors]), 3),
        f"{p}_kinematics_vs_pinocchio_calls": round(med([t.kinematics for t in fast])
                                                    / med([f["pinocchio_fk_rnea_s"] for f in floors]), 2),
        f"{p}_integration_steps": floors[0]["steps"],
        f"{p}_dense_samples": floors[0]["dense"],
        f"{p}_vs_floor": round(med(cpu) / med(floor), 2),
    }


def _campaign(quick: bool, tmp: Path) -> dict:
    spec = load_simulate_spec(PIPELINE)
    only = "*_r01" if quick else None
    jobs = min(2, os.cpu_count() or 1)
    aba_step_before = _bare_aba_seconds(spec, 1)
    timings: dict[str, dict[str, float]] = {}
    t0 = time.perf_counter()
    runs = simulate_campaign(spec, tmp / "campaign", only=only, jobs=jobs, timings=timings)
    wall = time.perf_counter() - t0
    size = sum(p.stat().st_size for p in (tmp / "campaign").rglob("*") if p.is_file())
    split = {k: float(sum(t[k] for t in timings.values())) for k in STAGES}
    world = float(sum(t["world_s"] for t in timings.values()))
    kin = campaign_world(spec).true_kinematics()
    steps = int(world * CONTROL_RATE_HZ * substeps_for(kin, np.array(spec.path.home_q_rad), spec.joints))
    bare = 0.5 * (aba_step_before + _bare_aba_seconds(spec, 1)) * steps
    busy = sum(split.values())
    per_run = [sum(t[k] for k in STAGES) for t in timings.values()]
    per6 = [sum(t[k] for k in STAGES) * 6.0 / t["recording_s"] for t in timings.values()]
    return {
        "campaign_runs": len(runs),
        "campaign_jobs": jobs,
        "campaign_wall_s": round(wall, 2),
        "campaign_simulated_s_per_wall_s": round(world / wall, 2),
        "campaign_cpu_s_total": round(busy, 2),
        "campaign_cpu_s_per_run_median": round(statistics.median(per_run), 3),
        "campaign_cpu_s_per_6s_run_median": round(statistics.median(per6), 3),
        "campaign_wall_s_per_run_median": round(statistics.median(t["wall"] for t in timings.values()), 3),
        **{f"campaign_share_{k}": round(v / busy, 3) for k, v in split.items()},
        "campaign_integration_steps": steps,
        "campaign_baseline_bare_aba_s": round(bare, 2),
        "campaign_dynamics_vs_bare_aba": round(split["dynamics"] / bare, 2),
        "campaign_output_mb": round(size / 1e6, 1),
    }


def run(quick: bool = False) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="fusionctl-bench-simulate-"))
    reps = 3 if quick else 5
    try:
        out: dict = {"run": RUN, "goal_cpu_s_per_6s_run": GOAL_S_PER_6S,
                     "load_average_1min_start": round(os.getloadavg()[0], 2)}
        for realism in ("held-out", "matched"):
            out.update(_profile_run(realism, reps, tmp))
        out.update(_first_run_overhead_s())
        out.update(_campaign(quick, tmp))
        out["load_average_1min_end"] = round(os.getloadavg()[0], 2)
        return out
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
