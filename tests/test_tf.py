"""runtime.tf: the tf tree over time (static and moving edges, interpolation, chains, errors)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from runtime.tf import PoseOutOfRange, TfError, TransformBuffer


def wxyz(rot: Rotation) -> np.ndarray:
    x, y, z, w = rot.as_quat()
    return np.array([w, x, y, z])


def matrix(rot: Rotation, t) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = rot.as_matrix()
    m[:3, 3] = t
    return m


def test_static_chain_composes_and_inverts():
    r1, r2 = Rotation.from_euler("xyz", [0.1, -0.2, 0.3]), Rotation.from_euler("xyz", [-0.5, 0.05, 1.2])
    tf = TransformBuffer()
    tf.add("base_link", "lidar", wxyz(r1), [1.0, 0.0, 1.8])
    tf.add("base_link", "cam", wxyz(r2), [1.5, 0.2, 1.5])
    cam2base, lidar2base = matrix(r2, [1.5, 0.2, 1.5]), matrix(r1, [1.0, 0.0, 1.8])
    np.testing.assert_allclose(tf.lookup("base_link", "cam"), cam2base, atol=1e-12)
    # lidar <- cam goes up to base_link and down again
    np.testing.assert_allclose(tf.lookup("lidar", "cam"), np.linalg.inv(lidar2base) @ cam2base, atol=1e-12)
    np.testing.assert_allclose(tf.lookup("cam", "base_link"), np.linalg.inv(cam2base), atol=1e-12)
    assert np.array_equal(tf.lookup("cam", "cam"), np.eye(4))


def test_moving_edge_is_exact_at_samples_and_slerps_between():
    r0, r1 = Rotation.from_euler("z", 0.2), Rotation.from_euler("zyx", [1.1, 0.1, -0.05])
    tf = TransformBuffer()
    t0, t1 = 1_000_000_000, 1_500_000_000
    tf.add("map", "base_link", wxyz(r1), [10.0, 4.0, 0.5], stamp_ns=t1)  # out of order on purpose
    tf.add("map", "base_link", wxyz(r0), [0.0, 0.0, 0.0], stamp_ns=t0)
    np.testing.assert_allclose(tf.lookup("map", "base_link", t0), matrix(r0, [0, 0, 0]), atol=1e-12)
    a = 0.3
    ref_rot = Slerp([0.0, 1.0], Rotation.concatenate([r0, r1]))([a])[0]
    got = tf.lookup("map", "base_link", t0 + round(a * (t1 - t0)))
    np.testing.assert_allclose(got, matrix(ref_rot, [3.0, 1.2, 0.15]), atol=1e-9)
    assert tf.moving_range("map", "base_link") == (t0, t1)
    assert tf.moving_range("base_link", "base_link") is None


def test_out_of_range_and_disconnected_frames_are_named():
    tf = TransformBuffer()
    tf.add("map", "base_link", [1, 0, 0, 0], [0, 0, 0], stamp_ns=100)
    tf.add("map", "base_link", [1, 0, 0, 0], [1, 0, 0], stamp_ns=200)
    tf.add("odom", "other", [1, 0, 0, 0], [0, 0, 0])
    with pytest.raises(PoseOutOfRange, match=r"map <- base_link: no pose at stamp 250 ns.*\[100, 200\]"):
        tf.lookup("map", "base_link", 250)
    with pytest.raises(TfError, match="no tf chain connects 'map' and 'other'"):
        tf.lookup("map", "other", 150)
    with pytest.raises(TfError, match="needs a stamp"):
        tf.lookup("map", "base_link")


def test_a_frame_with_two_parents_or_a_bad_quaternion_is_refused():
    tf = TransformBuffer()
    tf.add("base_link", "cam", [1, 0, 0, 0], [0, 0, 0])
    with pytest.raises(TfError, match="two parents"):
        tf.add("odom", "cam", [1, 0, 0, 0], [0, 0, 0])
    with pytest.raises(TfError, match="non-zero quaternion"):
        tf.add("base_link", "x", [0, 0, 0, 0], [0, 0, 0])
    with pytest.raises(TfError, match="that /tf_static fixed"):
        tf.add("base_link", "cam", [1, 0, 0, 0], [0, 0, 0], stamp_ns=5)
