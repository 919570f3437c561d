"""Test helpers for estimator plugins: a hand-made aligned run and a one-call plugin check.

``make_aligned_run()`` builds, in memory, what the run stage hands a plugin: the aligned
``robot`` (500 Hz: actual_q, actual_qd, target_q, actual_TCP_pose), ``optical`` (490 Hz:
velocity_k / distance_k of the two speed sensors) and ``imu`` (100 Hz: acc_x..z, specific
force in the IMU frame) streams of an arm moving smoothly near a tool-down pose. Every
sample is exact (no noise) for the "true" robot: the nominal model plus ``calibration``.
``synthetic_run()`` gives the same with the true TCP and the matching RobotContext.

``check_estimator(cls)`` runs a plugin class on such a run through the same path as
``fusionctl run`` and checks its metadata, config and Estimate, raising AssertionError
that says what is wrong. Units: SI; t_ns int64 ns on the reference clock.
"""

from __future__ import annotations

import dataclasses
import json
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn

import numpy as np
import polars as pl
from scipy.spatial.transform import Rotation

from fusionctl.config import build_config, field_info
from fusionctl.core.kinematics import RobotKinematics
from fusionctl.core.robot import Calibration
from fusionctl.errors import FusionError
from fusionctl.estimators import call_estimator, check_estimator_class, config_to_dict, registry
from fusionctl.plugin import AlignedRun, Estimate, RobotContext, RunContext
from fusionctl.robots import load_robot, load_tool

Q0 = np.array([0.0, -1.4, 1.6, -1.77, -1.5708, 0.0])   # rad, tool down
AMP = np.array([0.06, 0.04, -0.05, 0.01, 0.0, 0.02])    # rad
FREQ = np.array([0.25, 0.25, 0.25, 0.5, 0.25, 0.5])     # Hz
SERVO_LAG_S = 0.004                                     # target_q(t) = actual_q(t + lag)
STREAMS = ("robot", "optical", "imu")
_PLUGIN_NAME = re.compile(r"^[a-z][a-z0-9]*(-[a-z0-9]+)*$")


def joint_motion(t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The joint angles, rates and accelerations (N, 6; rad, rad/s, rad/s^2) at times ``t`` (s)."""
    ph = 2 * np.pi * FREQ * t[:, None]
    w = 2 * np.pi * FREQ
    # 1 - cos keeps the start at rest (zero velocity) so every filter starts consistent
    q = Q0 + AMP * (1 - np.cos(ph))
    qd = AMP * w * np.sin(ph)
    qdd = AMP * w * w * np.cos(ph)
    return q, qd, qdd


@dataclass(frozen=True)
class Truth:
    """What the synthetic run's sensors measure, at the robot samples."""

    t_ns: np.ndarray   # (N,) int64 ns
    q: np.ndarray      # (N, 6) rad
    qd: np.ndarray     # (N, 6) rad/s
    qdd: np.ndarray    # (N, 6) rad/s^2
    tcp: np.ndarray    # (N, 3) m, base


@dataclass(frozen=True)
class SyntheticRun:
    """A hand-made run: the aligned streams, the truth and the (true) robot context."""

    aligned: AlignedRun
    truth: Truth
    robot: RobotContext


def synthetic_streams(*, duration_s: float = 2.0, calibration: Calibration | None = None,
                      robot: str = "ur5e", tool: str = "sensing-unit", streams: Sequence[str] = STREAMS,
                      t0_ns: int = 1_000_000_000,
                      optical_slip_s_per_m: float = 0.0) -> tuple[dict[str, pl.DataFrame], Truth]:
    """The aligned tables ``streams`` (of robot, optical, imu) and the truth, from robot model
    ``robot`` + ``calibration`` with tool ``tool``; the robot stream starts at ``t0_ns``.

    ``optical_slip_s_per_m``: the optical sensors under-read by this times their transverse
    speed (the simulator's speckle decorrelation model, 1/0.75 m/s by default there).
    """
    unknown = sorted(set(streams) - set(STREAMS))
    if unknown:
        raise ValueError(f"unknown stream(s) {', '.join(unknown)}; one of {', '.join(STREAMS)}")
    true_kin = RobotKinematics(load_robot(robot), calibration, load_tool(tool))
    t_r = np.arange(0.0, duration_s, 0.002)
    q, qd, qdd = joint_motion(t_r)
    tcp = true_kin.poses(q, "tool")
    t_ns = t0_ns + np.round(t_r * 1e9).astype(np.int64)
    out: dict[str, pl.DataFrame] = {}
    if "robot" in streams:
        cols: dict[str, Any] = {"t_ns": t_ns, "t_device_ns": t_ns}
        for i in range(6):
            cols[f"actual_q_{i}"] = q[:, i]
        for i in range(6):
            cols[f"actual_qd_{i}"] = qd[:, i]
        q_cmd, _, _ = joint_motion(t_r + SERVO_LAG_S)      # the command leads the motion
        for i in range(6):
            cols[f"target_q_{i}"] = q_cmd[:, i]
        rotvec = Rotation.from_matrix(tcp[:, :3, :3]).as_rotvec()
        for i in range(3):
            cols[f"actual_TCP_pose_{i}"] = tcp[:, i, 3]
        for i in range(3):
            cols[f"actual_TCP_pose_{i + 3}"] = rotvec[:, i]
        out["robot"] = pl.DataFrame(cols)
    if "optical" in streams:
        out["optical"] = _optical(true_kin, duration_s, t0_ns, optical_slip_s_per_m)
    if "imu" in streams:
        t_i = np.arange(0.003, duration_s, 0.01)
        qi, qdi, qddi = joint_motion(t_i)
        f = np.array([true_kin.specific_force(qi[n], qdi[n], qddi[n], "imu") for n in range(t_i.shape[0])])
        ti_ns = t0_ns + np.round(t_i * 1e9).astype(np.int64)
        out["imu"] = pl.DataFrame({"t_ns": ti_ns, "t_device_ns": ti_ns,
                                   "packet_counter": np.arange(t_i.shape[0], dtype=np.int64),
                                   "acc_x": f[:, 0], "acc_y": f[:, 1], "acc_z": f[:, 2]})
    return out, Truth(t_ns=t_ns, q=q, qd=qd, qdd=qdd, tcp=tcp[:, :3, 3])


def _optical(true_kin: RobotKinematics, duration_s: float, t0_ns: int, slip_s_per_m: float) -> pl.DataFrame:
    t_o = np.arange(0.0007, duration_s, 1 / 490)
    qo, qdo, _ = joint_motion(t_o)
    vel = np.empty((t_o.shape[0], 2))
    for k, name in enumerate(("os1", "os2")):
        T = true_kin.poses(qo, name)
        for n in range(t_o.shape[0]):
            v = true_kin.velocity(qo[n], qdo[n], name)[:3]
            along = T[n, :3, 0] @ v
            across = np.sqrt(max(v @ v - along**2, 0.0))
            vel[n, k] = along * (1.0 - slip_s_per_m * across)
    dist = np.cumsum(vel, axis=0) / 490
    to_ns = t0_ns + np.round(t_o * 1e9).astype(np.int64)
    return pl.DataFrame({"t_ns": to_ns, "t_device_ns": to_ns, "distance_1": dist[:, 0], "distance_2": dist[:, 1],
                         "velocity_1": vel[:, 0], "velocity_2": vel[:, 1]})


def synthetic_run(*, name: str = "hand-made", root: str | Path = ".", calibration: Calibration | None = None,
                  robot: str = "ur5e", tool: str = "sensing-unit", **kw: Any) -> SyntheticRun:
    """A hand-made run in memory (nothing written): its aligned streams, truth and robot context
    (the true model: ``robot`` + ``calibration``, tool ``tool``). ``kw``: as :func:`synthetic_streams`."""
    streams, truth = synthetic_streams(calibration=calibration, robot=robot, tool=tool, **kw)
    aligned = AlignedRun(name=name, root=Path(root), info=None, streams=streams)
    return SyntheticRun(aligned=aligned, truth=truth,
                        robot=RobotContext.build(load_robot(robot), load_tool(tool), calibration))


def make_aligned_run(**kw: Any) -> AlignedRun:
    """A hand-made :class:`AlignedRun` for a plugin's tests (see :func:`synthetic_run` for ``kw``)."""
    return synthetic_run(**kw).aligned


def check_estimator(cls: type, config: Mapping[str, Any] | None = None, *, run: SyntheticRun | None = None,
                    max_error_m: float | None = None) -> Estimate:
    """Run estimator class ``cls`` on a synthetic run (default :func:`synthetic_run`) and check it.

    Checks the metadata (name, version, requires, summary, a unit-or-doc for every config
    field), the config (defaults and ``config`` build, JSON-serialisable), that the run has
    every stream the plugin requires, and the Estimate (``Estimate.validate`` as the run
    stage does; with ``max_error_m``, the largest TCP position error against the truth, m).
    Returns the validated Estimate; raises AssertionError saying what is wrong.
    """
    label = f"check_estimator({getattr(cls, '__qualname__', cls)!r})"

    def fail(message: str) -> NoReturn:
        raise AssertionError(f"{label}: {message}")

    try:
        check_estimator_class(cls, getattr(cls, "name", ""))
    except FusionError as exc:
        fail(exc.message)
    name = cls.name
    if not _PLUGIN_NAME.match(name):
        fail(f"name {name!r} must be lower-case letters and digits, words joined by '-'")
    summary = (getattr(cls, "summary", "") or cls.__doc__ or "").strip()
    if not summary:
        fail("has no summary: give the class a docstring (its first paragraph is what `fusionctl plugins` shows)")
    for f in field_info(cls.Config):
        if not f["doc"]:
            fail(f"config field '{f['name']}' has no doc: declare it with param(default, unit=..., doc=...)")
    try:
        cfg = build_config(cls.Config, config, source=f"config of estimator '{name}'")
        json.dumps(config_to_dict(cfg))
    except (FusionError, TypeError, ValueError) as exc:
        fail(f"the config cannot be built or serialised: {exc}")
    if not dataclasses.is_dataclass(cfg) or not getattr(type(cfg), "__dataclass_params__").frozen:
        fail("Config must be a frozen dataclass (@dataclass(frozen=True))")
    run = run if run is not None else synthetic_run()
    missing = [s for s in cls.requires if not run.aligned.has(s)]
    if missing:
        fail(f"requires stream(s) {', '.join(missing)}, which the synthetic run does not have "
             f"(it has {', '.join(sorted(run.aligned.streams))}); pass run=")
    start_ns = int(run.truth.t_ns[0]) if run.truth.t_ns.size else None
    ctx = RunContext(aligned=run.aligned, robot=run.robot, config=cfg, plugin=name, start_ns=start_ns)
    try:
        estimate = call_estimator(cls, ctx)
    except FusionError as exc:
        fail(f"run failed on the synthetic run: {exc}")
    if not isinstance(estimate, Estimate):
        fail(f"run returned {type(estimate).__name__}, expected an Estimate")
    try:
        estimate.validate(name, workspace_m=run.robot.workspace_m, start_ns=start_ns)
    except FusionError as exc:
        fail(exc.message)
    if max_error_m is not None:
        t = (run.truth.t_ns - run.truth.t_ns[0]) * 1e-9
        te = (estimate.t_ns - run.truth.t_ns[0]) * 1e-9
        ref = np.column_stack([np.interp(te, t, run.truth.tcp[:, j]) for j in range(3)])
        error = float(np.linalg.norm(estimate.xyz - ref, axis=1).max())
        if not error <= max_error_m:
            fail(f"the TCP is up to {error:.3g} m from the truth, more than max_error_m = {max_error_m:g} m")
    return estimate


def load_registered(name: str) -> type:
    """The class installed under entry-point name ``name`` (group ``fusionctl.estimators``);
    AssertionError with the registry's reason when it is missing or broken."""
    reg = registry()
    if name not in reg:
        raise AssertionError(f"no estimator '{name}' is registered (installed: {', '.join(reg.names()) or 'none'}); "
                             "install the package (pip install -e .) and check its [project.entry-points] table")
    info = reg.info(name)
    if info.error is not None:
        raise AssertionError(f"estimator '{name}' is registered but broken: {info.error}")
    return info.cls


__all__ = ["AMP", "FREQ", "Q0", "SERVO_LAG_S", "STREAMS", "SyntheticRun", "Truth", "check_estimator", "joint_motion",
           "load_registered", "make_aligned_run", "synthetic_run", "synthetic_streams"]
