"""The compiled joint and frame placements (fusionctl.sim.placements) give Pinocchio's bits.

The expectation is Pinocchio itself: ``forwardKinematics`` then ``data.oMi`` and
``updateFramePlacement`` for the same joint angles, compared bit for bit (not to a tolerance),
on the true and the controller model of the paper pipeline and on angles over several turns.
"""

import numpy as np
import pinocchio as pin
import pytest

from fusionctl.sim import parse_simulate
from fusionctl.sim.campaign import campaign_world
from fusionctl.sim.placements import placements

PIPELINE = {"name": "placements", "robot": "ur5e", "tool": "sensing-unit",
            "simulate": {"seed": 3, "realism": "held-out", "runs": [{"path": "triangle", "feed_mm_s": 150.0}]}}


@pytest.fixture(scope="module")
def world():
    return campaign_world(parse_simulate(PIPELINE))


@pytest.mark.parametrize("which", ["true", "controller"])
def test_placements_are_pinocchios_bit_for_bit(world, which):
    kin = world.true_kinematics() if which == "true" else world.controller_kinematics()
    model, data = kin.model, kin.data
    names = ["flange", "tool", "imu", "smr", *kin.optical_names]
    fids = [kin.frame_id(f) for f in names]
    q = np.random.default_rng(7).uniform(-7.0, 7.0, (400, 6))
    q[0] = 0.0                                  # exact zeros and signed zeros in the products
    joints, frames = placements(model, q, fids)
    assert joints.shape == (400, 6, 4, 4) and frames.shape == (400, len(fids), 4, 4)
    for k in range(len(q)):
        pin.forwardKinematics(model, data, q[k])
        for i in range(6):
            assert joints[k, i].tobytes() == data.oMi[i + 1].homogeneous.tobytes(), (k, i)
        for j, fid in enumerate(fids):
            assert frames[k, j].tobytes() == pin.updateFramePlacement(model, data, fid).homogeneous.tobytes(), \
                (k, names[j])


def test_the_tool_is_where_the_dh_product_puts_it(world):
    """Independent of Pinocchio: the flange from the plain DH product (core.kinematics.dh_forward)."""
    from fusionctl.core.kinematics import dh_forward

    kin = world.true_kinematics()
    q = np.random.default_rng(8).uniform(-3.0, 3.0, (50, 6))
    _, frames = placements(kin.model, q, [kin.frame_id("flange")])
    for k in range(len(q)):
        np.testing.assert_allclose(frames[k, 0], dh_forward(kin.robot.dh, q[k]), atol=1e-12)


def test_other_joint_types_are_refused():
    model = pin.Model()
    model.addJoint(0, pin.JointModelPX(), pin.SE3.Identity(), "slider")
    with pytest.raises(ValueError, match="revolute-z"):
        placements(model, np.zeros((1, 1)), [])
