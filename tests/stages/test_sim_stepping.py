"""The compiled ABA of the integration (fusionctl.sim.stepping) gives Pinocchio's bits.

The expectation is Pinocchio itself: ``pinocchio.aba(model, data, q, v, tau)`` for the same
states, compared bit for bit (not to a tolerance), on the true and the controller model of the
paper pipeline, over several turns, at rest and at exact zeros (signed zeros). A second test
is independent of Pinocchio: M(q) ddq + nle(q, v) = tau, M and the bias torques from the
project's own RNEA-based inverse dynamics (core.kinematics).
"""

import numpy as np
import pinocchio as pin
import pytest

from fusionctl.sim import parse_simulate
from fusionctl.sim.campaign import campaign_world
from fusionctl.sim.stepping import forward_dynamics

PIPELINE = {"name": "aba", "robot": "ur5e", "tool": "sensing-unit",
            "simulate": {"seed": 3, "realism": "held-out", "runs": [{"path": "triangle", "feed_mm_s": 150.0}]}}


@pytest.fixture(scope="module")
def world():
    return campaign_world(parse_simulate(PIPELINE))


@pytest.mark.parametrize("which", ["true", "controller"])
def test_compiled_aba_is_pinocchios_bit_for_bit(world, which):
    kin = world.true_kinematics() if which == "true" else world.controller_kinematics()
    model, data = kin.model, kin.data
    rng = np.random.default_rng(11)
    n = 400
    q, v, tau = rng.uniform(-7.0, 7.0, (n, 6)), rng.normal(0.0, 1.0, (n, 6)), rng.normal(0.0, 30.0, (n, 6))
    q[0] = v[0] = tau[0] = 0.0                # exact zeros: signed zeros in the products
    v[1] = 0.0                                # at rest in a pose
    tau[2] = kin.gravity_torque(q[2])         # held against gravity, at rest: ddq about 0
    v[2] = 0.0
    ddq = forward_dynamics(model, q, v, tau)
    assert ddq.shape == (n, 6)
    for k in range(n):
        expected = pin.aba(model, data, q[k], v[k], tau[k])
        assert ddq[k].tobytes() == expected.tobytes(), (k, ddq[k] - expected)


def test_compiled_aba_solves_the_equations_of_motion(world):
    """Independent of Pinocchio's ABA: M(q) ddq + C(q, v) v + G(q) = tau, with the left side
    from the project's inverse dynamics (``RobotKinematics.inverse_dynamics``, RNEA) of the
    returned ddq: it gives back tau to rounding."""
    kin = world.true_kinematics()
    rng = np.random.default_rng(5)
    q, v, tau = rng.uniform(-3.0, 3.0, (50, 6)), rng.normal(0.0, 1.0, (50, 6)), rng.normal(0.0, 20.0, (50, 6))
    ddq = forward_dynamics(kin.model, q, v, tau)
    for k in range(len(q)):
        np.testing.assert_allclose(kin.inverse_dynamics(q[k], v[k], ddq[k]), tau[k], rtol=0, atol=1e-9)


def test_other_joint_types_are_refused():
    model = pin.Model()
    model.addJoint(0, pin.JointModelPX(), pin.SE3.Identity(), "slider")
    z = np.zeros((1, 1))
    with pytest.raises(ValueError, match="revolute-z"):
        forward_dynamics(model, z, z, z)
