"""``rpd``: the robot controller's own TCP position (robot position data, the paper's baseline)."""

from __future__ import annotations

from dataclasses import dataclass

from fusionctl.plugin import Estimate, Estimator, EstimatorError, Q_COLUMNS, quaternions_from_rotvecs, RunContext

TCP_COLUMNS = ("actual_TCP_pose_0", "actual_TCP_pose_1", "actual_TCP_pose_2")
ROTVEC_COLUMNS = ("actual_TCP_pose_3", "actual_TCP_pose_4", "actual_TCP_pose_5")


@dataclass(frozen=True)
class RPDConfig:
    """No options."""


class RPDEstimator(Estimator[RPDConfig]):
    """The controller's reported TCP (RTDE actual_TCP_pose x, y, z in base) at every robot sample.

    The orientation is actual_TCP_pose's rotation vector (rx, ry, rz) as a quaternion,
    when the robot stream has it.

    The controller computes it from its own (factory-calibrated) kinematics and the TCP
    offset configured on the pendant, so it is only comparable when that offset is the
    sensing unit's tool frame. ``q`` carries the encoder angles ``actual_q``.
    """

    name = "rpd"
    version = "1.0"
    requires = ("robot",)
    Config = RPDConfig

    def run(self, ctx: RunContext[RPDConfig]) -> Estimate:
        aligned = ctx.aligned
        df = aligned.stream("robot")
        if not any(c in df.columns for c in TCP_COLUMNS):
            raise EstimatorError("the robot stream has no controller TCP (actual_TCP_pose_0..2): a ROS bag's "
                                 "JointState carries none; use the 'fk' estimator (and evaluate --source fk)", plugin="rpd")
        t = aligned.t_ns("robot")
        xyz = aligned.columns("robot", TCP_COLUMNS)
        q = aligned.columns("robot", Q_COLUMNS) if all(c in df.columns for c in Q_COLUMNS) else None
        quat = (quaternions_from_rotvecs(aligned.columns("robot", ROTVEC_COLUMNS))
                if all(c in df.columns for c in ROTVEC_COLUMNS) else None)
        return Estimate(t_ns=t, xyz=xyz, q=q, quat=quat, info={"samples": int(t.shape[0]), "source": "actual_TCP_pose"})
