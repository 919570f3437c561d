"""``fk``: forward kinematics of the encoder angles, with an optional elastic-joint deflection correction."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from fusionctl.plugin import (
    AlignedRun, ConfigError, Estimate, Estimator, RobotContext, RunContext, elastic, param, quaternions_from_matrices,
    Q_COLUMNS, QD_COLUMNS,
)



def link_angles(aligned: AlignedRun, robot: RobotContext, compensate: bool | None,
                model: str, lowpass_hz: float) -> tuple[np.ndarray, np.ndarray, bool]:
    """(t_ns, q, compensated): the encoder angles, deflection-corrected when asked or implied."""
    t_ns = aligned.t_ns("robot")
    q = aligned.columns("robot", Q_COLUMNS)
    compliance = robot.calibration.joint_compliance if robot.calibration is not None else None
    if compensate is None:
        compensate = compliance is not None
    if not compensate:
        return t_ns, q, False
    if compliance is None:
        raise ConfigError("compensate_deflection = true needs a calibration with a [compliance] "
                          "table (rad_per_nm); pass one with --calibration", key="compensate_deflection")
    df = aligned.stream("robot")
    qd = aligned.columns("robot", QD_COLUMNS) if all(c in df.columns for c in QD_COLUMNS) else None
    q_link = elastic.link_angles(robot.kinematics, (t_ns - t_ns[0]) * 1e-9, q, np.asarray(compliance), qd=qd,
                                 model=model, lowpass_hz=lowpass_hz)
    return t_ns, q_link, True


@dataclass(frozen=True)
class FKConfig:
    compensate_deflection: bool | None = param(
        None, doc="subtract the joint deflection C tau before FK; unset = on when the calibration "
                  "carries joint_compliance")
    deflection_model: Literal["static", "dynamic"] = param(
        "dynamic", doc="tau = M(q) qdd + C(q, qd) qd + g(q) of the moving arm (dynamic) or the gravity "
                       "torque g(q) alone (static; equal at rest)")
    rate_lowpass_hz: float = param(
        25.0, unit="Hz", doc="zero-phase low-pass of the encoder rates used by the dynamic model (a tenth "
                             "of the 500 Hz robot stream's Nyquist frequency)")


class FKEstimator(Estimator[FKConfig]):
    """TCP = FK(actual_q) with the robot model (and calibration) of the run.

    With ``compensate_deflection`` the encoder angles are first corrected for the elastic
    deflection of the joints (calibration ``[compliance]``): under gravity alone
    (``deflection_model = "static"``) or under the full rigid-body load ("dynamic").
    """

    name = "fk"
    version = "1.2"
    requires = ("robot",)
    Config = FKConfig

    def run(self, ctx: RunContext[FKConfig]) -> Estimate:
        aligned, robot, config = ctx.aligned, ctx.robot, ctx.config
        if config.rate_lowpass_hz <= 0:
            raise ConfigError(f"must be positive, got {config.rate_lowpass_hz}", key="rate_lowpass_hz")
        q_enc = aligned.columns("robot", Q_COLUMNS)
        t_ns, q, compensated = link_angles(aligned, robot, config.compensate_deflection,
                                           config.deflection_model, config.rate_lowpass_hz)
        kin = robot.kinematics
        T = kin.poses(q, "tool")
        xyz = T[:, :3, 3].copy()
        return Estimate(t_ns=t_ns, xyz=xyz, q=q, quat=quaternions_from_matrices(T[:, :3, :3]), info={
            "samples": int(t_ns.shape[0]), "model": kin.robot.name,
            "calibrated": robot.calibration is not None and not robot.calibration.is_zero(),
            "deflection_compensated": compensated,
            "deflection_model": config.deflection_model if compensated else None,
            "max_deflection_rad": float(np.abs(q - q_enc).max())})
