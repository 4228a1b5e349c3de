"""Rotations and poses against an independent implementation (scipy)."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fame.geometry import axis_angle_matrix, pose7, quat_wxyz, rot_z, rotation_angle, rpy_matrix


@pytest.fixture(scope="module")
def rotations():
    r = Rotation.random(500, random_state=0)
    near_pi = Rotation.from_rotvec([[math.pi - 1e-9, 0, 0], [0, math.pi, 0], [0, 0, math.pi], [1e-12, 0, 0]])
    return list(r.as_matrix()) + list(near_pi.as_matrix())


def test_quaternions_match_scipy_with_w_non_negative(rotations):
    for r in rotations:
        q = quat_wxyz(r)
        x, y, z, w = Rotation.from_matrix(r).as_quat(canonical=True)
        np.testing.assert_allclose(q, [w, x, y, z], atol=1e-9)
        assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12


def test_pose7_stores_xyz_then_quaternion_xyzw(rotations):
    p = pose7(np.array([0.1, -0.2, 0.3]), rotations[0])
    np.testing.assert_allclose(p[:3], [0.1, -0.2, 0.3])
    np.testing.assert_allclose(Rotation.from_quat(p[3:]).as_matrix(), rotations[0], atol=1e-9)


def test_rpy_axis_angle_and_the_angle_between():
    rng = np.random.default_rng(1)
    for rpy in rng.uniform(-math.pi, math.pi, (50, 3)):
        np.testing.assert_allclose(rpy_matrix(*rpy), Rotation.from_euler("xyz", rpy).as_matrix(), atol=1e-12)
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        np.testing.assert_allclose(
            axis_angle_matrix(axis, rpy[0]), Rotation.from_rotvec(axis * rpy[0]).as_matrix(), atol=1e-12
        )
        assert rotation_angle(np.eye(3), axis_angle_matrix(axis, rpy[0])) == pytest.approx(abs(rpy[0]), abs=1e-7)
    np.testing.assert_allclose(rot_z(0.3), axis_angle_matrix(np.array([0, 0, 1.0]), 0.3), atol=1e-15)


def test_matrix_rpy_inverts_rpy_matrix_and_agrees_with_scipy():
    from scipy.spatial.transform import Rotation

    from fame.geometry import matrix_rpy, rpy_matrix

    rng = np.random.default_rng(0)
    for rpy in [*rng.uniform(-3, 3, (50, 3)) * [1, 0.5, 1], (np.pi, 0.0, 0.0), (0.3, np.pi / 2, 0.2)]:
        r = rpy_matrix(*rpy)
        back = matrix_rpy(r)
        assert np.allclose(rpy_matrix(*back), r, atol=1e-9)
        assert np.allclose(r, Rotation.from_euler("xyz", back).as_matrix(), atol=1e-9)  # extrinsic x, y, z
