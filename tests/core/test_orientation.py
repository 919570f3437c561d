"""The TCP orientation (qw, qx, qy, qz) of the built-in estimates against an independent DH product."""

from __future__ import annotations

import numpy as np
import pytest
from tests.support.aligned_run import make_run

from fusionctl.core.kinematics import dh_link_transform
from fusionctl.core.orientation import quaternions_from_rotvecs
from fusionctl.estimators import Estimate
from fusionctl.errors import EstimatorError
from fusionctl.io.parquet import read_table
from fusionctl.robots import load_robot, load_tool
from fusionctl.stages.estimate import run_estimator


def _matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices of scalar-first unit quaternions (the textbook formula, no scipy)."""
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], -2)


def _dh_rotations(q: np.ndarray) -> np.ndarray:
    spec, tool = load_robot("ur5e"), load_tool("sensing-unit")
    a, d, al, th = (np.asarray(v) for v in spec.dh.as_arrays())
    out = np.empty((len(q), 3, 3))
    for n, qn in enumerate(q):
        T = np.eye(4)
        for i in range(6):
            T = T @ dh_link_transform(a[i], d[i], al[i], qn[i] + th[i])
        out[n] = (T @ tool.T_flange_tool)[:3, :3]
    return out


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("orient") / "run"
    return root, make_run(root, duration_s=1.0)


@pytest.mark.parametrize("estimator", ["rpd", "fk", "complementary"])
def test_estimate_orientation_is_the_tool_rotation(run, estimator):
    root, truth = run
    df, _ = read_table(run_estimator(root, estimator), schema="estimate")
    quat = df.select("qw", "qx", "qy", "qz").to_numpy()
    np.testing.assert_allclose(np.linalg.norm(quat, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(_matrix(quat), _dh_rotations(truth.q), atol=1e-9)
    assert (np.einsum("ij,ij->i", quat[1:], quat[:-1]) > 0).all()     # sign-continuous
    assert quat[0, 0] >= 0


def test_quaternions_are_sign_continuous_through_a_half_turn():
    angle = np.linspace(0, 4 * np.pi, 200)                # twice round: scipy flips to w >= 0
    q = quaternions_from_rotvecs(np.c_[np.zeros_like(angle), np.zeros_like(angle), angle])
    np.testing.assert_allclose(q[:, 0], np.cos(angle / 2), atol=1e-12)
    np.testing.assert_allclose(q[:, 3], np.sin(angle / 2), atol=1e-12)


def test_a_non_unit_quaternion_is_refused_with_its_row():
    est = Estimate(t_ns=np.array([0, 1, 2]), xyz=np.zeros((3, 3)),
                   quat=np.array([[1.0, 0, 0, 0], [1.0, 0, 0, 0], [0.5, 0, 0, 0]]))
    with pytest.raises(EstimatorError, match="not a unit quaternion at row 2"):
        est.validate("x")
