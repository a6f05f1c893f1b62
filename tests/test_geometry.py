"""runtime.geometry against scipy's rotations (an independent implementation)."""

from __future__ import annotations

import numpy as np
import pytest

from runtime.geometry import (
    compose_yaw,
    pose_matrix,
    quaternion_to_matrix,
    rigid_inverse,
    rotation_to_quaternion,
    rz,
    slerp,
    wxyz_to_xyzw,
    yaw_quaternion,
)

Rotation = pytest.importorskip("scipy.spatial.transform").Rotation
Slerp = pytest.importorskip("scipy.spatial.transform").Slerp

ROTATIONS = Rotation.random(16, random_state=3)


def wxyz(rot) -> np.ndarray:
    x, y, z, w = rot.as_quat()
    return np.array([w, x, y, z])


@pytest.mark.parametrize("k", range(len(ROTATIONS)))
def test_quaternion_matrix_round_trip(k):
    rot = ROTATIONS[k]
    np.testing.assert_allclose(quaternion_to_matrix(3.0 * wxyz(rot)), rot.as_matrix(), atol=1e-12)  # normalised first
    q = rotation_to_quaternion(rot.as_matrix())
    assert q[0] >= 0 and np.linalg.norm(q) == pytest.approx(1.0)
    np.testing.assert_allclose(q, wxyz(rot) * np.sign(wxyz(rot)[0]), atol=1e-12)


def test_pose_matrix_takes_a_quaternion_or_a_matrix():
    rot, t = ROTATIONS[0], [1.0, -2.0, 3.5]
    expected = np.eye(4)
    expected[:3, :3], expected[:3, 3] = rot.as_matrix(), t
    np.testing.assert_allclose(pose_matrix(wxyz(rot), t), expected, atol=1e-12)
    np.testing.assert_array_equal(pose_matrix(rot.as_matrix(), t), expected)
    assert pose_matrix(rot.as_matrix(), t).dtype == np.float64


def test_rigid_inverse_inverts():
    m = pose_matrix(ROTATIONS[1].as_matrix(), [10.0, 20.0, -5.0])
    np.testing.assert_allclose(rigid_inverse(m) @ m, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(rigid_inverse(m), np.linalg.inv(m), atol=1e-12)


@pytest.mark.parametrize("a", [0.0, 0.25, 0.5, 0.9, 1.0])
def test_slerp_matches_scipy(a):
    pair = Rotation.from_euler("zyx", [[10, 5, -3], [80, -20, 40]], degrees=True)
    expected = Slerp([0.0, 1.0], pair)([a])[0]
    got = slerp(wxyz(pair[0]), -wxyz(pair[1]), a)  # the shorter arc, whichever sign q1 has
    np.testing.assert_allclose(quaternion_to_matrix(got), expected.as_matrix(), atol=1e-12)


def test_slerp_of_nearly_equal_quaternions_is_finite():
    q0 = np.array([1.0, 0.0, 0.0, 0.0])
    q1 = wxyz(Rotation.from_euler("z", 1e-9))
    q = slerp(q0, q1, 0.5)
    assert np.isfinite(q).all() and np.linalg.norm(q) == pytest.approx(1.0)


def test_yaw_rotations():
    yaw = np.array([-2.5, 0.0, 0.3, 3.1])
    expected = Rotation.from_euler("z", yaw[:, None])
    np.testing.assert_allclose(yaw_quaternion(yaw), [wxyz(r) for r in expected], atol=1e-12)
    np.testing.assert_allclose(wxyz_to_xyzw(yaw_quaternion(yaw)), expected.as_quat(), atol=1e-12)
    assert yaw_quaternion(0.3).shape == (4,) and yaw_quaternion(np.zeros(0)).shape == (0, 4)
    np.testing.assert_allclose(rz(30.0), Rotation.from_euler("z", 30.0, degrees=True).as_matrix(), atol=1e-12)


def test_compose_yaw_is_the_quaternion_product():
    q, yaw = ROTATIONS[2], np.array([0.0, 1.0, -2.0])
    expected = [q * Rotation.from_euler("z", y) for y in yaw]
    got = compose_yaw(wxyz(q), yaw)
    for g, e in zip(got, expected):
        np.testing.assert_allclose(quaternion_to_matrix(g), e.as_matrix(), atol=1e-12)
