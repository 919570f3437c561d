"""Kinematic calibration from laser-tracker points: DH deltas, joint compliance, registration.

Model of observation k (encoder angles ``q_k``, SMR point ``y_k`` in the tracker frame):

    q_link = q_k - C g(q_k)                                  elastic joints at rest (as the
                                                             ``fk`` estimator applies them)
    y_k    = R T_base_flange(q_link; DH + delta) T_flange_tool [s; 1] + t

with UR-style deltas (delta_theta, delta_a, delta_d, delta_alpha per joint, added to the
nominal DH table), ``C`` the joint compliance (rad/N m), ``g`` the gravity torque of the
nominal model with the tool, ``(R, t) = T_tracker_base`` (rotation perturbed in base
axes, as in ``fusionctl.core.registration``) and ``s`` the SMR offset in ``tool``.

Identifiability. A tracker sees one point, so parameters that move every point the
same way as others are not identifiable, and a plain least-squares fit would wander
along them:
- joint 1's delta_theta and delta_d are a rotation about and a shift along base z:
  the tracker registration absorbs them;
- the parallel joints 2, 3 and 4: their delta_d all shift along the common axis
  direction, so only the sum is identifiable (kept as joint 2's delta_d);
- joint 6's four deltas act on the SMR point like a change of the SMR offset ``s``;
- the compliance of joint 1 (vertical axis: no gravity torque) and of joints whose
  gravity torque does not vary over the poses.
The columns of the Jacobian (each scaled to unit norm) are taken in a fixed priority
order — registration, SMR offset, delta_theta, delta_a, delta_alpha, delta_d,
compliance — and a column is kept only if its component orthogonal to the columns
already kept exceeds ``tolerance`` (the sine of its angle to their span). Dropped
parameters stay at zero (their effect lives in the kept combination, e.g. joint 2's
delta_d carries the sum of 2-4), and the report names, for each, the kept parameters
it is a combination of. This is parameter selection by priority, not regularisation:
the FK of the identified model is the same whatever member of a redundant set carries
the value. The kept set is solved by Levenberg-Marquardt (MINPACK) from the nominal.

The parameters' names, units and physical bounds are ``fusionctl.core.calibration_parameters``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from fusionctl.core.calibration_parameters import (
    BOUNDS, MAX_BOUNDS_SCALE, MAX_COMPLIANCE, REGISTRATION_NAMES, SMR_NAMES, TIME_SHIFT, bound_violations,
    format_parameter, parameter_kind, parameter_names,
)
from fusionctl.core.kinematics import RobotKinematics
from fusionctl.core.registration import fit_registration
from fusionctl.core.robot import N_JOINTS, Calibration, RobotSpec, Tool
from fusionctl.errors import ConfigError, EvaluationError


def _dh_link(a, d, alpha, theta):
    """Batched Rz(theta) Tz(d) Tx(a) Rx(alpha) for arrays theta (N,)."""
    n = theta.shape[0]
    ct, st = np.cos(theta), np.sin(theta)
    ca, sa = np.cos(alpha), np.sin(alpha)
    T = np.zeros((n, 4, 4))
    T[:, 0, 0], T[:, 0, 1], T[:, 0, 2], T[:, 0, 3] = ct, -st * ca, st * sa, a * ct
    T[:, 1, 0], T[:, 1, 1], T[:, 1, 2], T[:, 1, 3] = st, ct * ca, -ct * sa, a * st
    T[:, 2, 1], T[:, 2, 2], T[:, 2, 3] = sa, ca, d
    T[:, 3, 3] = 1.0
    return T


def chain_points(a, d, alpha, theta0, q: np.ndarray, p_flange: np.ndarray) -> np.ndarray:
    """Positions in base (N, 3) of the flange-frame point ``p_flange`` at joint angles q (N, 6)."""
    q = np.atleast_2d(q)
    T = _dh_link(a[0], d[0], alpha[0], q[:, 0] + theta0[0])
    for i in range(1, N_JOINTS):
        T = T @ _dh_link(a[i], d[i], alpha[i], q[:, i] + theta0[i])
    return np.einsum("nij,j->ni", T[:, :3, :3], p_flange) + T[:, :3, 3]


@dataclass(frozen=True)
class Selection:
    """Which parameters the data identify: kept names, and for each dropped one the reason."""

    kept: tuple[str, ...]
    dropped: dict[str, str]
    singular_values: tuple[float, ...]
    condition: float


@dataclass(frozen=True)
class IdentificationResult:
    """An identified calibration and how it was found.

    ``rms_m``/``max_m``: 3-D residuals of the fit; ``nominal_rms_m``: the same points with
    the nominal model and only the registration fitted (what calibration improves on);
    ``std``: standard deviations of the kept parameters (name -> value in its unit);
    ``nominal_*``: the registration and SMR offset fitted for the nominal model on the same
    points (the baseline; ``nominal_smr_held`` the SMR directions it could not fit).
    """

    calibration: Calibration
    selection: Selection
    rms_m: float
    max_m: float
    nominal_rms_m: float
    nominal_max_m: float
    n_points: int
    std: dict[str, float] = field(default_factory=dict)
    values: dict[str, float] = field(default_factory=dict)
    nominal_T_tracker_base: np.ndarray | None = None
    nominal_smr_tool: np.ndarray | None = None
    nominal_smr_held: tuple[str, ...] = ()    # SMR directions the baseline could not fit (held at the prior)
    n_poses: int = 0                          # distinct standstill poses

    def summary(self) -> dict[str, Any]:
        return {"rms_m": self.rms_m, "max_m": self.max_m, "nominal_rms_m": self.nominal_rms_m,
                "nominal_max_m": self.nominal_max_m,
                "nominal_smr_tool_m": None if self.nominal_smr_tool is None else
                [float(v) for v in self.nominal_smr_tool],
                "nominal_smr_held": list(self.nominal_smr_held), "n_poses": self.n_poses,
                "n_points": self.n_points,
                "kept": list(self.selection.kept), "dropped": dict(self.selection.dropped),
                "condition": self.selection.condition, "values": dict(self.values), "std": dict(self.std)}


class CalibrationModel:
    """The observation model above for fixed data, as a function of the full parameter vector.

    ``qd``/``qdd`` (N, 6; rad/s, rad/s²): joint rates of moving samples (zero at standstills).
    With them the joint load is the rigid-body inverse dynamics M q̈ + C q̇ + g instead of
    g alone, and ``with_time_shift`` adds ``time_shift`` (s): the encoder angles seen at
    the tracker sample are q + time_shift q̇ (what the clock alignment left between the two).
    """

    def __init__(self, robot: RobotSpec, tool: Tool, q: np.ndarray, *, with_compliance: bool = True,
                 gravity: np.ndarray | None = None, qd: np.ndarray | None = None, qdd: np.ndarray | None = None,
                 with_time_shift: bool = False) -> None:
        self.robot, self.tool = robot, tool
        self.q = np.atleast_2d(np.asarray(q, float))
        self.qd = np.zeros_like(self.q) if qd is None else np.asarray(qd, float)
        self.qdd = np.zeros_like(self.q) if qdd is None else np.asarray(qdd, float)
        self.moving = qd is not None
        self.names = parameter_names(with_compliance, with_time_shift)
        self.index = {n: i for i, n in enumerate(self.names)}
        self.with_compliance = with_compliance
        a, d, alpha, th = robot.dh.as_arrays()
        self.nominal = (a, d, alpha, th)
        if gravity is None and with_compliance:
            gravity = self.load_torque(RobotKinematics(robot, None, tool), self.q)
        self.g = gravity if gravity is not None else np.zeros_like(self.q)
        self.R0 = np.eye(3)

    def load_torque(self, kin: RobotKinematics, q_link: np.ndarray) -> np.ndarray:
        """The torque the joint springs carry at ``q_link`` (N, 6; N m)."""
        if not self.moving:
            return np.array([kin.gravity_torque(qk) for qk in q_link])
        return np.array([kin.inverse_dynamics(q_link[k], self.qd[k], self.qdd[k]) for k in range(len(q_link))])

    def unpack(self, x: np.ndarray):
        t = x[0:3]
        R = self.R0 @ Rotation.from_rotvec(x[3:6]).as_matrix()
        s = x[6:9]
        o = 9
        dtheta, da, dalpha, dd = (x[o + k * N_JOINTS: o + (k + 1) * N_JOINTS] for k in range(4))
        c = x[o + 4 * N_JOINTS: o + 5 * N_JOINTS] if self.with_compliance else np.zeros(N_JOINTS)
        return t, R, s, dtheta, da, dalpha, dd, c

    def time_shift(self, x: np.ndarray) -> float:
        return float(x[self.index[TIME_SHIFT]]) if TIME_SHIFT in self.index else 0.0

    def predict(self, x: np.ndarray) -> np.ndarray:
        """SMR points in the tracker frame (N, 3) for parameters x."""
        t, R, s, dtheta, da, dalpha, dd, c = self.unpack(x)
        a, d, alpha, th = self.nominal
        q_link = self.q + self.time_shift(x) * self.qd - c * self.g
        p_flange = self.tool.T_flange_tool[:3, :3] @ s + self.tool.T_flange_tool[:3, 3]
        p = chain_points(a + da, d + dd, alpha + dalpha, th + dtheta, q_link, p_flange)
        return p @ R.T + t

    def jacobian(self, x: np.ndarray, columns: Sequence[int] | None = None, h: float = 1e-7) -> np.ndarray:
        """Central-difference Jacobian of ``predict`` (3N x len(columns))."""
        cols = range(len(x)) if columns is None else columns
        J = np.empty((3 * len(self.q), len(cols)))
        for k, i in enumerate(cols):
            step = h * (1e-3 if self.names[i].startswith("compliance") else 1e-2 if self.names[i] == TIME_SHIFT
                        else 1.0)
            xp, xm = x.copy(), x.copy()
            xp[i] += step
            xm[i] -= step
            J[:, k] = (self.predict(xp) - self.predict(xm)).ravel() / (2 * step)
        return J

    def to_calibration(self, x: np.ndarray, *, source: str = "", fit_compliance: bool = True) -> Calibration:
        t, R, s, dtheta, da, dalpha, dd, c = self.unpack(x)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t
        comp = tuple(float(v) for v in c) if (self.with_compliance and fit_compliance) else None
        return Calibration(robot=self.robot.name, delta_theta=tuple(map(float, dtheta)),
                           delta_a=tuple(map(float, da)), delta_d=tuple(map(float, dd)),
                           delta_alpha=tuple(map(float, dalpha)), source=source,
                           T_tracker_base=tuple(tuple(float(v) for v in row) for row in T),
                           smr_tool=tuple(float(v) for v in s), joint_compliance=comp)


def select_parameters(J: np.ndarray, names: Sequence[str], *, tolerance: float = 1e-3) -> Selection:
    """Priority-ordered selection of identifiable columns of J (see the module docstring)."""
    norms = np.linalg.norm(J, axis=0)
    basis: list[np.ndarray] = []
    kept: list[int] = []
    dropped: dict[str, str] = {}
    for i, name in enumerate(names):
        if norms[i] < 1e-12:
            dropped[name] = "no effect on the measured points"
            continue
        col = J[:, i] / norms[i]
        r = col.copy()
        for b in basis:
            r -= (b @ r) * b
        sine = float(np.linalg.norm(r))
        if sine > tolerance:
            basis.append(r / sine)
            kept.append(i)
            continue
        # explain it: least squares of the column on the kept (normalised) columns
        K = J[:, kept] / norms[kept]
        coef = np.linalg.lstsq(K, col, rcond=None)[0]
        major = [names[kept[j]] for j in np.argsort(-np.abs(coef))[:3] if abs(coef[j]) > 0.05]
        dropped[name] = (f"not identifiable (angle to the kept parameters {np.degrees(np.arcsin(min(sine, 1))):.2g} deg); "
                         f"a combination of {', '.join(major)}") if major else "not identifiable"
    Jk = J[:, kept] / norms[kept]
    sv = np.linalg.svd(Jk, compute_uv=False)
    return Selection(kept=tuple(names[i] for i in kept), dropped=dropped,
                     singular_values=tuple(float(v) for v in sv), condition=float(sv[0] / sv[-1]))


MIN_POSES = 10          # distinct standstill poses a kinematic calibration needs
POSE_SEPARATION_RAD = 0.05   # two standstills closer than this in every joint are one pose
MAX_CONDITION = 5e3     # condition of the kept (unit-scaled) Jacobian; good calibration runs: ~450
MAX_STD_FRACTION = 0.1   # a kept parameter whose std exceeds this fraction of its bound is not determined


def distinct_poses(q: np.ndarray, separation_rad: float = POSE_SEPARATION_RAD) -> int:
    """How many of the joint configurations ``q`` (N, 6) differ from each other by more than
    ``separation_rad`` in some joint (greedy: each is compared with the poses kept so far)."""
    kept: list[np.ndarray] = []
    for qk in np.atleast_2d(np.asarray(q, float)):
        if all(np.max(np.abs(qk - p)) > separation_rad for p in kept):
            kept.append(qk)
    return len(kept)


def _solve(model: CalibrationModel, x0: np.ndarray, idx: list[int], y: np.ndarray, sw: np.ndarray,
           robot: RobotSpec, tool: Tool, fit_compliance: bool) -> tuple[np.ndarray, dict[str, float]]:
    """Levenberg-Marquardt on the kept parameters ``idx``: (values, standard deviation per name)."""
    w3 = np.repeat(sw.ravel(), 3)[:, None]

    def residuals(z):
        x = x0.copy()
        x[idx] = z
        return ((model.predict(x) - y) * sw).ravel()

    def jac(z):
        x = x0.copy()
        x[idx] = z
        return model.jacobian(x, idx) * w3

    z = x0[idx].copy()
    for _ in range(2):  # second pass: the load torque at the deflected angles, as the fk estimator uses
        sol = least_squares(residuals, z, jac=jac, method="lm", x_scale="jac", xtol=1e-14, ftol=1e-14,
                            gtol=1e-14, max_nfev=200 * (len(idx) + 1))
        z = sol.x
        if not fit_compliance:
            break
        x = x0.copy()
        x[idx] = z
        c = model.unpack(x)[7]
        cal_kin = RobotKinematics(robot, model.to_calibration(x, fit_compliance=False), tool)
        q_link = model.q + model.time_shift(x) * model.qd - c * model.g
        model.g = model.load_torque(cal_kin, q_link)
    Jk = jac(z)
    rw = residuals(z)
    sigma2 = float(rw @ rw / max(len(rw) - len(idx), 1))
    names = [model.names[i] for i in idx]
    try:
        cov = sigma2 * np.linalg.inv(Jk.T @ Jk)
        std = {nm: float(np.sqrt(max(cov[k, k], 0.0))) for k, nm in enumerate(names)}
    except np.linalg.LinAlgError:
        std = {}
    return z, std


def _nominal_baseline(robot: RobotSpec, tool: Tool, q: np.ndarray, y: np.ndarray, sw: np.ndarray,
                      reg, tolerance: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[str, ...]]:
    """The nominal model with its registration *and* SMR offset fitted (plain least squares over
    the identifiable of t, omega, s): (3-D residual norms, T_tracker_base, smr_tool, SMR
    directions held at the tool prior). The robust registration fit holds the SMR offset at
    the tool file's prior when model error swamps it, which inflates the baseline."""
    model = CalibrationModel(robot, tool, q, with_compliance=False)
    model.R0 = reg.T_tracker_base[:3, :3]
    x0 = np.zeros(len(model.names))
    x0[0:3] = reg.T_tracker_base[:3, 3]
    x0[6:9] = reg.smr_tool
    cols = list(range(9))
    J = model.jacobian(x0, cols) * np.repeat(sw.ravel(), 3)[:, None]
    sel = select_parameters(J, [model.names[i] for i in cols], tolerance=tolerance)
    idx = [model.index[nm] for nm in sel.kept]
    z, _ = _solve(model, x0, idx, y, sw, robot, tool, False)
    x = x0.copy()
    x[idx] = z
    norms = np.linalg.norm(model.predict(x) - y, axis=1)
    t, R, smr = model.unpack(x)[:3]
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return norms, T, smr, tuple(nm for nm in SMR_NAMES if nm not in sel.kept)


def identify(robot: RobotSpec, tool: Tool, q: np.ndarray, y_tracker: np.ndarray, *,
             weights: np.ndarray | None = None, fit_compliance: bool = True,
             tolerance: float = 1e-3, smr_prior: np.ndarray | None = None,
             qd: np.ndarray | None = None, qdd: np.ndarray | None = None,
             source: str = "fusionctl calibrate", bounds_scale: float = 1.0,
             max_condition: float = MAX_CONDITION, min_poses: int = MIN_POSES) -> IdentificationResult:
    """Identify DH deltas (+ compliance, registration, SMR offset) from encoder angles and SMR points.

    q (N, 6) encoder angles (rad), y_tracker (N, 3) SMR points in the tracker frame (m),
    ``weights`` (N,) relative weights (1 for an averaged static point). ``qd``/``qdd``
    (N, 6): joint rates and accelerations of moving samples (zero rows at standstills):
    the compliance then sees the inertial load too (joint 1 carries no gravity, only that),
    and a tracker time shift is fitted.

    Checks, each an EvaluationError saying what to do: at least ``min_poses`` distinct
    standstill poses (moving samples add to them, never replace them); the registration
    observable; the kept Jacobian's condition at most ``max_condition`` and every kept
    parameter's std at most ``MAX_STD_FRACTION`` of its bound (a compliance looser than
    ``MAX_COMPLIANCE`` is held at 0 instead); every value within the
    physical ``BOUNDS`` times ``bounds_scale`` (at most ``MAX_BOUNDS_SCALE``). A compliance
    fitted negative is held at 0 (rigid) and said so in ``selection.dropped``.
    """
    if not 1.0 <= bounds_scale <= MAX_BOUNDS_SCALE:
        raise ConfigError(f"bounds scale must be within 1..{MAX_BOUNDS_SCALE:g}, got {bounds_scale!r}")
    q = np.atleast_2d(np.asarray(q, float))
    y = np.asarray(y_tracker, float).reshape(-1, 3)
    ok = np.all(np.isfinite(q), 1) & np.all(np.isfinite(y), 1)
    if qd is not None:
        qd, qdd = np.asarray(qd, float), np.asarray(qdd, float)
        ok &= np.all(np.isfinite(qd), 1) & np.all(np.isfinite(qdd), 1)
        qd, qdd = qd[ok], qdd[ok]
    q, y = q[ok], y[ok]
    w = np.ones(len(q)) if weights is None else np.asarray(weights, float)[ok]
    n = len(q)
    static = np.ones(n, bool) if qd is None else ~np.any(qd != 0.0, axis=1)
    n_poses = distinct_poses(q[static])
    if n_poses < min_poses:
        raise EvaluationError(f"too few tracker points to calibrate ({n_poses} distinct standstill poses"
                              + (f" and {int((~static).sum())} moving samples" if (~static).any() else "")
                              + f"; at least {min_poses} poses needed, and moving samples cannot replace them): "
                              "record a calibration run (`fusionctl simulate --path calibration` shows one)")
    s0 = np.asarray(tool.smr_tool if smr_prior is None else smr_prior, float)

    # Registration with the nominal model: the starting point and the baseline.
    kin = RobotKinematics(robot, None, tool)
    T = kin.poses(q, "tool")
    reg = fit_registration(T[:, :3, 3], T[:, :3, :3], y, smr_prior=s0)
    moving = qd is not None and bool(np.any(qd != 0.0))
    model = CalibrationModel(robot, tool, q, with_compliance=fit_compliance, qd=qd if moving else None,
                             qdd=qdd if moving else None, with_time_shift=moving)
    model.R0 = reg.T_tracker_base[:3, :3]
    x0 = np.zeros(len(model.names))
    x0[0:3] = reg.T_tracker_base[:3, 3]
    x0[6:9] = reg.smr_tool
    sw = np.sqrt(w)[:, None]

    J = model.jacobian(x0) * np.repeat(sw.ravel(), 3)[:, None]
    selection = select_parameters(J, model.names, tolerance=tolerance)
    if any(nm not in selection.kept for nm in REGISTRATION_NAMES):
        raise EvaluationError("degenerate calibration data: the poses do not fix the tracker registration "
                              f"({', '.join(nm for nm in REGISTRATION_NAMES if nm not in selection.kept)} unobservable)")
    if len(selection.kept) > 3 * n:
        raise EvaluationError(f"too few tracker points to calibrate ({n} points for {len(selection.kept)} parameters)")
    g0 = model.g.copy()
    while True:
        idx = [model.index[nm] for nm in selection.kept]
        z, std = _solve(model, x0, idx, y, sw, robot, tool, fit_compliance)
        fitted = dict(zip(selection.kept, z))
        # A compliance the data leave looser than any joint's (the wrist roll's tiny inertial
        # load, a joint whose gravity torque hardly changes) is not identified; one fitted
        # negative is no spring: hold either at zero (rigid) and refit.
        loose = {nm: (f"not determined by these data (std {std.get(nm, np.inf):.2g} rad/N m, more "
                      f"than any joint's compliance, {MAX_COMPLIANCE:g})")
                 for nm in selection.kept if nm.startswith("compliance") and std.get(nm, np.inf) > MAX_COMPLIANCE}
        loose.update({nm: (f"fitted negative ({fitted[nm]:.3g} +- {std.get(nm, float('nan')):.2g} rad/N m): "
                           "held at 0, the joint taken as rigid")
                      for nm in selection.kept if nm.startswith("compliance") and fitted[nm] < 0 and nm not in loose})
        if not loose:
            break
        selection.dropped.update(loose)
        selection = replace(selection, kept=tuple(nm for nm in selection.kept if nm not in loose))
        model.g = g0.copy()
    idx = [model.index[nm] for nm in selection.kept]
    x = x0.copy()
    x[idx] = z
    kept_values = {nm: float(x[model.index[nm]]) for nm in selection.kept}

    # Identifiability and conditioning of what was kept, then the physical bounds.
    Jk = model.jacobian(x, idx) * np.repeat(sw.ravel(), 3)[:, None]
    Jn = Jk / np.linalg.norm(Jk, axis=0)
    sv = np.linalg.svd(Jn, compute_uv=False)
    condition = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")
    selection = replace(selection, singular_values=tuple(float(v) for v in sv), condition=condition)
    loose_std = {nm: std[nm] / (BOUNDS[parameter_kind(nm)] * bounds_scale) for nm in selection.kept
                 if parameter_kind(nm) not in ("t", "omega", "compliance") and nm in std
                 and std[nm] > MAX_STD_FRACTION * BOUNDS[parameter_kind(nm)] * bounds_scale}
    fitted_set = "; ".join(format_parameter(nm, kept_values[nm], std.get(nm)) for nm in selection.kept
                           if nm not in REGISTRATION_NAMES)
    if condition > max_condition or loose_std:
        worst = sorted(loose_std, key=lambda nm: -loose_std[nm])[:4]
        raise EvaluationError(
            f"the calibration is not determined by these data: condition {condition:.3g} (at most "
            f"{max_condition:g})" + (f"; not determined: {', '.join(worst)} (std above "
                                     f"{MAX_STD_FRACTION:g} of the bound)" if worst else "")
            + f". {n_poses} distinct standstill poses" + (" (plus moving samples)" if moving else "")
            + ": record more standstills at poses that differ in every joint, or fit fewer parameters "
            f"(--no-compliance). Fitted: {fitted_set}")
    out_of_bounds = bound_violations({nm: v for nm, v in kept_values.items() if nm not in REGISTRATION_NAMES[3:]},
                                     smr_prior=s0, scale=bounds_scale)
    if out_of_bounds:
        raise EvaluationError("implausible calibration: " + "; ".join(out_of_bounds)
                              + ". The data do not support it (too few or too similar poses, a moved tracker, "
                              "another tool?); if the robot really is that far from its model, widen the bounds "
                              f"with --bounds-scale (at most {MAX_BOUNDS_SCALE:g})")
    r = (model.predict(x) - y).reshape(n, 3)
    norms = np.linalg.norm(r, axis=1)
    nom_norms, nom_T, nom_smr, nom_held = _nominal_baseline(robot, tool, q, y, sw, reg, tolerance)
    values = {nm: float(x[model.index[nm]]) for nm in selection.kept if nm not in REGISTRATION_NAMES}
    # Report the registration in its absolute form (the rotation re-centred).
    cal = model.to_calibration(x, source=source, fit_compliance=fit_compliance)
    return IdentificationResult(calibration=cal, selection=selection, rms_m=float(np.sqrt(np.mean(norms**2))),
                                max_m=float(norms.max()), nominal_rms_m=float(np.sqrt(np.mean(nom_norms**2))),
                                nominal_max_m=float(np.max(nom_norms)), n_points=n, std=std, values=values,
                                nominal_T_tracker_base=nom_T, nominal_smr_tool=nom_smr,
                                nominal_smr_held=nom_held, n_poses=n_poses)


GAUGE_NAMES = ("delta_theta[1]", "delta_d[1]", "delta_theta[6]", "delta_d[6]", "delta_a[6]", "delta_alpha[6]")


@dataclass(frozen=True)
class GaugeAlignment:
    """What ``align_gauge`` changed: the six parameters (rad, m) and the fit to the controller."""

    values: dict[str, float]
    rms_position_m: float
    rms_rotation_rad: float
    n_poses: int


def align_gauge(robot: RobotSpec, tool: Tool, cal: Calibration, q: np.ndarray, p_controller: np.ndarray,
                R_controller: np.ndarray, *, lever_m: float = 0.1) -> tuple[Calibration, GaugeAlignment]:
    """Fix what one reflector cannot see from the controller's own TCP pose (RPD).

    The tracker fixes neither where the base frame is along and about joint 1 (joint 1's
    delta_d and delta_theta trade against T_tracker_base) nor the constant transform
    after joint 6 (its four deltas trade against the SMR offset). The controller's
    reported TCP pose (its factory calibration, without elastic deflection) does: these
    six parameters are fitted so that the rigid FK of ``cal`` matches it (position and
    ``lever_m`` times the rotation error), and T_tracker_base and the SMR offset are
    changed so that every predicted tracker point stays exactly the same. Valid when
    the controller's TCP setting is the tool file's TCP.
    """
    q = np.atleast_2d(np.asarray(q, float))
    a, d, alpha, th = robot.dh.as_arrays()
    base = [np.asarray(v, float) for v in (cal.delta_theta, cal.delta_a, cal.delta_d, cal.delta_alpha)]
    T_ft = tool.T_flange_tool
    R_c = np.asarray(R_controller, float)

    def deltas(z):
        dth, da, dd, dal = (v.copy() for v in base)
        dth[0] += z[0]
        dd[0] += z[1]
        dth[5] += z[2]
        dd[5] += z[3]
        da[5] += z[4]
        dal[5] += z[5]
        return dth, da, dd, dal

    def tcp_poses(z):
        dth, da, dd, dal = deltas(z)
        T = _dh_link(a[0] + da[0], d[0] + dd[0], alpha[0] + dal[0], q[:, 0] + th[0] + dth[0])
        for i in range(1, N_JOINTS):
            T = T @ _dh_link(a[i] + da[i], d[i] + dd[i], alpha[i] + dal[i], q[:, i] + th[i] + dth[i])
        return T @ T_ft

    def residuals(z):
        T = tcp_poses(z)
        dp = T[:, :3, 3] - p_controller
        dr = Rotation.from_matrix(np.einsum("nji,njk->nik", T[:, :3, :3], R_c)).as_rotvec() * lever_m
        return np.c_[dp, dr].ravel()

    sol = least_squares(residuals, np.zeros(6), method="lm", xtol=1e-14, ftol=1e-14)
    z = sol.x
    r = residuals(z).reshape(-1, 6)
    info = GaugeAlignment(values=dict(zip(GAUGE_NAMES, map(float, z))),
                          rms_position_m=float(np.sqrt(np.mean(np.sum(r[:, :3] ** 2, 1)))),
                          rms_rotation_rad=float(np.sqrt(np.mean(np.sum(r[:, 3:] ** 2, 1)))) / lever_m,
                          n_poses=len(q))
    # Keep every tracker prediction: base gauge G = Rz(dtheta1) Tz(dd1) multiplies FK on the left.
    G = np.eye(4)
    G[:3, :3] = Rotation.from_rotvec([0.0, 0.0, z[0]]).as_matrix()
    G[2, 3] = z[1]
    T_tb = np.asarray(cal.T_tracker_base, float) @ np.linalg.inv(G)
    # ... and the SMR point seen from frame 5 after joint 6's rotation: X6_old p_old = X6_new p_new.
    dth, da, dd, dal = deltas(z)
    X6 = lambda dth6, da6, dd6, dal6: _dh_link(a[5] + da6, d[5] + dd6, alpha[5] + dal6,  # noqa: E731
                                                np.array([th[5] + dth6]))[0]
    X_old = X6(base[0][5], base[1][5], base[2][5], base[3][5])
    X_new = X6(dth[5], da[5], dd[5], dal[5])
    p_old = T_ft @ np.r_[np.asarray(cal.smr_tool, float), 1.0]
    p_new = np.linalg.solve(X_new, X_old @ p_old)
    s_new = np.linalg.solve(T_ft, p_new)[:3]
    new = replace(cal, delta_theta=tuple(map(float, dth)), delta_a=tuple(map(float, da)),
                  delta_d=tuple(map(float, dd)), delta_alpha=tuple(map(float, dal)),
                  T_tracker_base=tuple(tuple(float(v) for v in row) for row in T_tb),
                  smr_tool=tuple(float(v) for v in s_new))
    return new, info


def with_registration(cal: Calibration, T_tracker_base: np.ndarray, smr_tool: np.ndarray) -> Calibration:
    """``cal`` carrying another registration."""
    return replace(cal, T_tracker_base=tuple(tuple(float(v) for v in row) for row in T_tracker_base),
                   smr_tool=tuple(float(v) for v in smr_tool))
