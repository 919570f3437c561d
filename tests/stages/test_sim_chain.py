"""The compiled chain kinematics (fusionctl.sim.chain) give Pinocchio's bits.

The expectation is Pinocchio itself: ``forwardKinematics(q, v, a)`` then ``data.oMi``,
``updateFramePlacement``, ``getFrameVelocity`` and ``getFrameClassicalAcceleration`` for the
same joint states (and ``rnea``'s joint forces, ``computeFrameJacobian``'s LOCAL_WORLD_ALIGNED
Jacobians), compared bit for bit (not to a tolerance), on the true and the controller model of
the paper pipeline, on angles over several turns and at rest (signed zeros); and the
controller's RTDE fields made from them against the per-sample Pinocchio calls they replaced.
"""

import numpy as np
import pinocchio as pin
import pytest

from fusionctl.sim import parse_simulate, reference
from fusionctl.sim.campaign import _controller_fields, campaign_world
from fusionctl.sim.chain import chain_kinematics

PIPELINE = {"name": "chain", "robot": "ur5e", "tool": "sensing-unit",
            "simulate": {"seed": 3, "realism": "held-out", "runs": [{"path": "triangle", "feed_mm_s": 150.0}]}}
LOCAL, LWA = pin.ReferenceFrame.LOCAL, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


@pytest.fixture(scope="module")
def world():
    return campaign_world(parse_simulate(PIPELINE))


def _bits(x) -> bytes:
    return np.ascontiguousarray(x).tobytes()


@pytest.mark.parametrize("which", ["true", "controller"])
def test_chain_kinematics_are_pinocchios_bit_for_bit(world, which):
    kin = world.true_kinematics() if which == "true" else world.controller_kinematics()
    model, data = kin.model, kin.data
    names = ["flange", "tool", "imu", "smr", *kin.optical_names]
    fids = [kin.frame_id(f) for f in names]
    rng = np.random.default_rng(7)
    q, v, a = rng.uniform(-7.0, 7.0, (400, 6)), rng.normal(0.0, 1.0, (400, 6)), rng.normal(0.0, 5.0, (400, 6))
    q[0] = v[0] = a[0] = 0.0                  # exact zeros: signed zeros in the products
    v[1] = a[1] = 0.0                         # at rest in a pose
    out = chain_kinematics(model, q, v, a, fids, forces=True, jacobians=True)
    plain = chain_kinematics(model, q[:2], v[:2], a[:2], fids)
    assert plain.joint_forces is None and plain.jacobians is None
    assert out.jacobians.shape == (400, len(fids), 6, 6)
    assert out.joints.shape == (400, 6, 4, 4) and out.frames.shape == (400, len(fids), 4, 4)
    for k in range(len(q)):
        pin.forwardKinematics(model, data, q[k], v[k], a[k])
        for i in range(6):
            assert _bits(out.joints[k, i]) == _bits(data.oMi[i + 1].homogeneous), (k, i)
        for j, fid in enumerate(fids):
            where = (k, names[j])
            assert _bits(out.frames[k, j]) == _bits(pin.updateFramePlacement(model, data, fid).homogeneous), where
            assert _bits(out.lwa_linear[k, j]) == _bits(pin.getFrameVelocity(model, data, fid, LWA).linear), where
            assert _bits(out.local_velocity[k, j]) == _bits(pin.getFrameVelocity(model, data, fid, LOCAL).vector), \
                where
            assert _bits(out.local_classical[k, j]) == \
                _bits(pin.getFrameClassicalAcceleration(model, data, fid, LOCAL).linear), where
        pin.rnea(model, data, q[k], v[k], a[k])
        for i in range(6):
            assert _bits(out.joint_forces[k, i]) == _bits(data.f[i + 1].vector), (k, i)
        for j, fid in enumerate(fids):
            assert _bits(out.jacobians[k, j]) == _bits(pin.computeFrameJacobian(model, data, q[k], fid, LWA)), \
                (k, names[j])


def test_controller_rtde_fields_are_the_per_sample_pinocchio_calls_bits(world):
    """The target moment, the actual TCP pose and speed and the target TCP pose from the
    compiled chain give the bytes of the per-sample Pinocchio loop (``fusionctl.sim.reference``)."""
    kin = world.controller_kinematics()
    rng = np.random.default_rng(3)
    n = 300
    tq, aq = rng.uniform(-3.0, 3.0, (2, n, 6))
    tqd, aqd, tqdd = rng.normal(0.0, 0.5, (3, n, 6))
    tqd[:5] = tqdd[:5] = aqd[:5] = 0.0           # at rest, as at the start of a run
    fast = _controller_fields(kin, tq, tqd, tqdd, aq, aqd)
    slow = reference.controller_fields(kin, tq, tqd, tqdd, aq, aqd)
    for got, expected in zip(fast, slow):
        assert got.shape == expected.shape and got.tobytes() == expected.tobytes()


def test_the_flange_is_where_the_dh_product_puts_it_and_moves_as_its_finite_difference(world):
    """Independent of Pinocchio: the flange from the plain DH product (core.kinematics.dh_forward),
    its velocity from a central difference of that product along a smooth joint motion."""
    from fusionctl.core.kinematics import dh_forward

    kin = world.true_kinematics()
    t = np.linspace(0.0, 1.0, 2001)
    q = np.stack([0.3 * np.sin(2.0 * t + i) + 0.2 * i for i in range(6)], axis=1)
    v = np.stack([0.6 * np.cos(2.0 * t + i) for i in range(6)], axis=1)
    out = chain_kinematics(kin.model, q, v, np.zeros_like(q), [kin.frame_id("flange")])
    flange = np.array([dh_forward(kin.robot.dh, qk) for qk in q])
    np.testing.assert_allclose(out.frames[:, 0], flange, atol=1e-12)
    dpdt = np.gradient(flange[:, :3, 3], t, axis=0)
    np.testing.assert_allclose(out.lwa_linear[1:-1, 0], dpdt[1:-1], atol=1e-6)


def test_other_joint_types_are_refused():
    model = pin.Model()
    model.addJoint(0, pin.JointModelPX(), pin.SE3.Identity(), "slider")
    z = np.zeros((1, 1))
    with pytest.raises(ValueError, match="revolute-z"):
        chain_kinematics(model, z, z, z, [])
