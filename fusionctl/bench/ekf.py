"""EKF events per second: the fast (compiled) back-end, its arithmetic floor, the filterpy reference.

All run the paper's model (ekf defaults, encoders + optical + IMU) on the same simulated run
(triangle at 150 mm/s, simulated and ingested into a temporary folder; synthetic data when
the simulator is not available) in one process. The floor (``ekf_fast.floor_pass``) is the
filter's bare matrix algebra on the same events: the constant-jerk predict by per-joint 3x3
blocks and an update of each sensor's size with a fixed H, as the minimal ``P - U^T U`` and
with the Joseph form the back-end keeps; no Jacobians, gating, checks or stored trace; its H
and output array are built once (``ekf_fast.floor_inputs``), so the floor is the compiled
pass alone. The sensor kinematics the filter cannot skip (``ekf_fast.kinematics_pass``: each
optical and IMU event's measurement function and Jacobian) are timed alone too: the Joseph
floor plus them is what the loop can reach. The compiled code is warmed up first (numba
compiles or loads its cache); then rounds (3, quick 2), each timing the fast back-end
(``run_ekf``, and its compiled loop alone on the prepared problem), the floors (best of
``REPEATS`` each) and the reference once, alternating so that all see the same load of a
shared machine; the best of each counts, and the per-round ratios show the spread. The
elastic model (33 states) is timed the same way against its own floor. Figures: events/s,
the ratios loop/floor and fast/reference, the real-time factor for 500 Hz robot data (data
seconds per CPU second), the largest TCP difference between the back-ends, a profile
(microseconds per event of each sensor, loop and floors), the end to end's parts
(``prepare``, ``merge``, ``loop``, ``result`` each alone, and what their sum leaves), and
issue #17's goals (``goal_*``), each printed beside the same-run baseline it is judged
against. All times are CPU times of the process (see ``fusionctl.bench._measure.best_of``).
"""

from __future__ import annotations

import dataclasses
import tempfile
from pathlib import Path

import numpy as np

from fusionctl.bench._measure import best_of, verdict
from fusionctl.core.filters import ekf_fast
from fusionctl.core.filters.ekf import (
    EKFSettings,
    Measurements,
    build_result,
    merge_events,
    prepare,
    run_ekf,
    tcp_from_result,
)
from fusionctl.core.kinematics import RobotKinematics
from fusionctl.plugin import Q_COLUMNS, QD_COLUMNS
from fusionctl.robots import load_robot, load_tool


def _simulated(folder: Path) -> tuple[Measurements, RobotKinematics, str] | None:
    """Simulate + ingest one triangle run; None when the simulator or ingest is unavailable."""
    try:
        from fusionctl.sim import simulate_campaign
        from fusionctl.sim.spec import single_path_spec
        from fusionctl.stages.ingest import ingest_run
        from fusionctl.stages.estimate import load_aligned, robot_context
    except ImportError:
        return None
    run = simulate_campaign(single_path_spec("triangle", 150.0, 1, seed=0, robot="ur5e"), folder / "camp")[0]
    ingest_run(run)
    aligned = load_aligned(run)
    ctx = robot_context(aligned.info)
    k = len(ctx.tool.optical)
    meas = Measurements(
        t_robot_ns=aligned.t_ns("robot"),
        q_encoder=aligned.columns("robot", Q_COLUMNS),
        qd_encoder=aligned.columns("robot", QD_COLUMNS),
        t_optical_ns=aligned.t_ns("optical"),
        v_optical=aligned.columns("optical", [f"velocity_{i + 1}" for i in range(k)]),
        t_imu_ns=aligned.t_ns("imu"), f_imu=aligned.columns("imu", ["acc_x", "acc_y", "acc_z"]))
    return meas, ctx.kinematics, f"simulated {run.name}"


def _crop(meas: Measurements, seconds: float) -> Measurements:
    t0 = meas.t_robot_ns[0]
    end = t0 + int(seconds * 1e9)
    r = meas.t_robot_ns <= end
    o = meas.t_optical_ns <= end
    i = meas.t_imu_ns <= end
    cut = lambda a, m: None if a is None else a[m]
    return dataclasses.replace(meas, t_robot_ns=meas.t_robot_ns[r], q_encoder=meas.q_encoder[r],
                               qd_encoder=cut(meas.qd_encoder, r), qdd_encoder=cut(meas.qdd_encoder, r),
                               tau=cut(meas.tau, r), t_optical_ns=meas.t_optical_ns[o],
                               v_optical=meas.v_optical[o], t_imu_ns=meas.t_imu_ns[i], f_imu=meas.f_imu[i])


REPEATS = 7   # calls per timing and round (each 5-50 ms): the least of them is the least disturbed


def run(quick: bool = False) -> dict:
    """Time both back-ends on one run; returns the figures (also printed by ``fusionctl bench``)."""
    with tempfile.TemporaryDirectory(prefix="fusionctl-bench-ekf-") as tmp:
        sim = None
        try:
            sim = _simulated(Path(tmp))
        except Exception as exc:  # the benchmark still measures the filter on synthetic data
            source_note = f" (simulator failed: {type(exc).__name__})"
        else:
            source_note = ""
        if sim is None:
            from fusionctl.core.filters.ekf_synthetic import synthetic_run

            kin = RobotKinematics(load_robot("ur5e"), tool=load_tool())
            meas, _ = synthetic_run(kin, duration_s=4.0, seed=0)
            source = "synthetic planar loop" + source_note
        else:
            meas, kin, source = sim
    seconds = 1.5 if quick else 4.0
    meas = _crop(meas, seconds)
    settings = EKFSettings()
    duration = (meas.t_robot_ns[-1] - meas.t_robot_ns[0]) * 1e-9

    elastic = dataclasses.replace(settings, elastic=True, compliance=(4e-5,) * 3 + (2e-4,) * 3, imu_bias=True,
                                  jerk_psd=(10.0,) * 6)
    pb, pb_el = prepare(meas, kin, settings), prepare(meas, kin, elastic)
    # the floors' fixed H and output array, built once: the floor is the compiled pass alone
    fl, fl_el = ekf_fast.floor_inputs(pb), ekf_fast.floor_inputs(pb_el)
    trace = ekf_fast.run_fast(pb, kin, settings, keep_all=False)
    states = trace.x_robot   # where the kinematics floor evaluates the sensors
    timed = {
        "fast": lambda: run_ekf(meas, kin, settings, "fast"),
        "loop": lambda: ekf_fast.run_fast(pb, kin, settings, keep_all=False),
        "floor": lambda: ekf_fast.floor_pass(pb, joseph=False, inputs=fl),
        "floor_joseph": lambda: ekf_fast.floor_pass(pb, joseph=True, inputs=fl),
        "kinematics": lambda: ekf_fast.kinematics_pass(pb, kin, settings, states),
        # the end to end's parts outside the loop, each alone (see _parts)
        "prepare": lambda: prepare(meas, kin, settings),
        "merge": lambda: merge_events(meas, settings),
        "result": lambda: build_result(pb, settings, trace, trace.x_robot, None, "fast"),
        "elastic_fast": lambda: run_ekf(meas, kin, elastic, "fast"),
        "elastic_loop": lambda: ekf_fast.run_fast(pb_el, kin, elastic, keep_all=False),
        "elastic_floor": lambda: ekf_fast.floor_pass(pb_el, joseph=False, inputs=fl_el),
        "elastic_floor_joseph": lambda: ekf_fast.floor_pass(pb_el, joseph=True, inputs=fl_el),
    }
    for fn in timed.values():   # compile or load the numba cache
        fn()
    # rounds alternate the timings so that all see the same load of a shared machine; each
    # one's best round counts, and the per-round ratios show the spread
    best = dict.fromkeys([*timed, "reference"], np.inf)
    rounds = []
    for _ in range(2 if quick else 3):
        t = {name: best_of(fn, REPEATS)[1] for name, fn in timed.items()}
        _, t["reference"], res_ref = best_of(lambda: run_ekf(meas, kin, settings, "reference"), 1)
        best = {name: min(best[name], t[name]) for name in best}
        rounds.append(t)
    res_fast = timed["fast"]()
    events = res_fast.info["events"]
    diff = float(np.abs(tcp_from_result(res_fast, kin)[0] - tcp_from_result(res_ref, kin)[0]).max())

    def spread(num: str, den: str, digits: int = 2) -> list[float]:
        r = [t[num] / t[den] for t in rounds]
        return [round(min(r), digits), round(max(r), digits)]

    eps = {name: round(events / t) for name, t in best.items()}
    profile = _profile(meas, kin, settings)
    out = {"input": f"{source}, first {duration:.2f} s: {events} events "
                    f"({meas.t_robot_ns.size} encoder, {meas.t_optical_ns.size} optical, {meas.t_imu_ns.size} IMU)",
           "reference_events_per_s": eps["reference"],
           "reference_realtime_factor_500hz": round(duration / best["reference"], 2),
           "speedup_fast_over_reference": round(best["reference"] / best["fast"], 1),
           "speedup_per_round_min_max": spread("reference", "fast", 1)}
    for model in ("", "elastic_"):   # the paper's model, the elastic one
        loop, floor = f"{model}loop", f"{model}floor"
        out.update({
            f"{model}fast_events_per_s": eps[f"{model}fast"],
            f"{model}fast_loop_events_per_s": eps[loop],
            f"{model}floor_events_per_s": eps[floor],
            f"{model}floor_joseph_events_per_s": eps[f"{floor}_joseph"],
            f"{model}loop_time_over_floor": round(best[loop] / best[floor], 2),
            f"{model}loop_time_over_floor_per_round_min_max": spread(loop, floor),
            f"{model}loop_time_over_floor_joseph": round(best[loop] / best[f"{floor}_joseph"], 2),
            f"{model}fast_realtime_factor_500hz": round(duration / best[f"{model}fast"], 1)})
    # what the loop cannot skip: the Joseph update the floor has and the sensors' kinematics
    needed = best["floor_joseph"] + best["kinematics"]
    out.update({
        "kinematics_ms": round(best["kinematics"] * 1e3, 3),
        "floor_joseph_plus_kinematics_over_floor": round(needed / best["floor"], 2),
        "loop_time_over_floor_joseph_plus_kinematics": round(best["loop"] / needed, 2),
        "python_around_loop_ms": round((best["fast"] - best["loop"]) * 1e3, 3),
        "end_to_end_parts_ms": _parts(best)})
    out["max_tcp_difference_m"] = diff
    out["profile_us_per_event"] = profile
    out.update(_goals(best, eps, rounds))
    return out


def _parts(best: dict) -> dict:
    """Where the end to end's time goes (ms): its parts, each timed alone in the same rounds.

    ``prepare`` (of it ``merge``, the event merge), the compiled ``loop`` with its glue
    (``ekf_fast.run_fast``), ``result`` (``build_result``: NIS columns, counts, means);
    ``unaccounted`` is the end to end minus the three: what the parts cost more in sequence
    than alone (caches the loop evicts) and the timing noise.
    """
    parts = {name: best[name] * 1e3 for name in ("prepare", "merge", "loop", "result")}
    parts["unaccounted"] = best["fast"] * 1e3 - parts["prepare"] - parts["loop"] - parts["result"]
    parts["end_to_end"] = best["fast"] * 1e3
    parts["floor"] = best["floor"] * 1e3
    return {name: round(v, 3) for name, v in parts.items()}


GOAL_FAST_EVENTS_PER_S = 300_000     # issue #17: the fast back-end end to end
GOAL_TIME_OVER_FLOOR = 1.5           # ... within 1.5x of the arithmetic floor of the same run
GOAL_ELASTIC_EVENTS_PER_S = 80_000   # the elastic variant end to end


def _goals(best: dict, eps: dict, rounds: list[dict]) -> dict:
    """Issue #17's EKF goals, each beside the baseline of this run it is judged against.

    The floor is the bare algebra (``ekf_fast.floor_pass``) timed in the same rounds; the
    fast back-end keeps a Joseph update (exact for any gain: ``P - U^T U + E^T E``), whose
    floor (``floor_joseph``) is the bare algebra with that update (see docs/ekf.md); it must
    also evaluate the sensors (``kinematics``: ``ekf_fast.kinematics_pass``), so the floor
    the loop can reach is at least their sum.
    """
    e2e = best["fast"] / best["floor"]
    loop = best["loop"] / best["floor"]
    joseph = best["floor_joseph"] / best["floor"]
    needed = (best["floor_joseph"] + best["kinematics"]) / best["floor"]
    per_round = [t["fast"] / t["floor"] for t in rounds]
    return {
        "fast_time_over_floor": round(e2e, 2),
        "fast_time_over_floor_per_round_min_max": [round(min(per_round), 2), round(max(per_round), 2)],
        "goal_fast_events_per_s": (f"{eps['fast']} end to end (goal >= {GOAL_FAST_EVENTS_PER_S}): "
                                   f"{verdict(eps['fast'] >= GOAL_FAST_EVENTS_PER_S)}; same-run floor {eps['floor']}, "
                                   f"Joseph floor {eps['floor_joseph']}"),
        "goal_fast_within_floor": (f"end to end {e2e:.2f}x the floor of this run, the loop alone {loop:.2f}x "
                                   f"(goal <= {GOAL_TIME_OVER_FLOOR}): {verdict(e2e <= GOAL_TIME_OVER_FLOOR)}; "
                                   f"around the loop {(best['fast'] - best['loop']) * 1e3:.2f} ms "
                                   f"(end_to_end_parts_ms); "
                                   f"the Joseph update the back-end keeps is {joseph:.2f}x the floor by itself, "
                                   f"the loop {best['loop'] / best['floor_joseph']:.2f}x that; the Joseph floor plus "
                                   f"the sensor kinematics alone (no H assembly, gating, checks) {needed:.2f}x "
                                   f"the floor"),
        "goal_elastic_events_per_s": (f"{eps['elastic_fast']} end to end (goal >= {GOAL_ELASTIC_EVENTS_PER_S}): "
                                      f"{verdict(eps['elastic_fast'] >= GOAL_ELASTIC_EVENTS_PER_S)}; same-run floor "
                                      f"{eps['elastic_floor']}"),
    }


def _profile(meas: Measurements, kin: RobotKinematics, settings: EKFSettings) -> dict:
    """Where the loop's time goes: microseconds per event of each sensor, loop and floor.

    From the runs with the encoders alone and with one further sensor (the difference per
    added event); the gap to the floor per sensor is what that sensor's events add beyond
    the bare algebra (the Jacobian, the gating, the checks); ``kinematics`` is the sensor's
    measurement function and Jacobian alone (``ekf_fast.kinematics_pass``).
    """
    variants = {"encoder": dataclasses.replace(settings, use_optical=False, use_imu=False),
                "optical": dataclasses.replace(settings, use_imu=False),
                "imu": dataclasses.replace(settings, use_optical=False)}
    t, counts = {}, {}
    for name, s in variants.items():
        pb = prepare(meas, kin, s)
        ekf_fast.run_fast(pb, kin, s, keep_all=False)
        states = ekf_fast.run_fast(pb, kin, s, keep_all=False).x_robot
        fl = ekf_fast.floor_inputs(pb)
        t[name] = (best_of(lambda pb=pb, s=s: ekf_fast.run_fast(pb, kin, s, keep_all=False), 5)[1],
                   best_of(lambda pb=pb, fl=fl: ekf_fast.floor_pass(pb, joseph=False, inputs=fl), 5)[1],
                   best_of(lambda pb=pb, fl=fl: ekf_fast.floor_pass(pb, joseph=True, inputs=fl), 5)[1],
                   best_of(lambda pb=pb, s=s, x=states: ekf_fast.kinematics_pass(pb, kin, s, x), 5)[1])
        counts[name] = pb.ev_t.size
    out = {}
    for name in variants:
        if name == "encoder":
            per = [x / counts[name] for x in t[name]]
        else:
            added = max(counts[name] - counts["encoder"], 1)
            per = [(x - x0) / added for x, x0 in zip(t[name], t["encoder"], strict=True)]
        out[name] = {"loop": round(per[0] * 1e6, 2), "floor": round(per[1] * 1e6, 2),
                     "floor_joseph": round(per[2] * 1e6, 2), "kinematics": round(per[3] * 1e6, 2)}
    return out
