"""``target``: the commanded TCP, FK of RTDE target_q, optionally delayed by the servo lag."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fusionctl.plugin import ConfigError, Estimate, Estimator, RunContext, param

__version__ = "0.1.0"

TARGET_Q = tuple(f"target_q_{i}" for i in range(6))


@dataclass(frozen=True)
class TargetConfig:
    lag_s: float = param(0.0, unit="s", doc="servo lag: the TCP at t follows the command of t - lag_s")


class TargetEstimator(Estimator[TargetConfig]):
    """The commanded TCP: FK (tool frame) of target_q at t − lag_s, at every robot sample.

    The sample times before the first command + lag_s hold the first commanded pose.
    """

    name = "target"
    version = __version__
    requires = ("robot",)
    Config = TargetConfig

    def run(self, ctx: RunContext[TargetConfig]) -> Estimate:
        lag_s = ctx.config.lag_s
        if lag_s < 0:
            raise ConfigError(f"must not be negative, got {lag_s}", key="lag_s")
        t_ns = ctx.aligned.t_ns("robot")
        q_cmd = ctx.aligned.columns("robot", TARGET_Q)
        t = (t_ns - t_ns[0]) * 1e-9
        q = np.column_stack([np.interp(t - lag_s, t, q_cmd[:, j]) for j in range(6)])
        xyz = ctx.robot.kinematics.positions(q, "tool")
        return Estimate(t_ns=t_ns, xyz=xyz, q=q, info={"samples": int(t.shape[0]), "lag_s": lag_s})
