"""runtime.boxes: the layout (x, y, z, w, l, h, yaw, vx, vy, vz), corners and frame transforms."""

import math

import numpy as np
import pytest

from runtime.boxes import UNIT_CORNERS, Boxes3D

CAR = [10.0, -2.0, 0.75, 4.0, 2.0, 1.5, 0.0, 3.0, 0.0, 0.0]  # 4 m along the heading, 2 m across


def rot_z(deg: float, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:3, 3] = t
    return m


def test_fields_follow_the_official_order_with_w_along_the_heading():
    b = Boxes3D([CAR])
    np.testing.assert_array_equal(b.center, [[10.0, -2.0, 0.75]])
    np.testing.assert_array_equal(b.size, [[4.0, 2.0, 1.5]])
    np.testing.assert_array_equal(b.nuscenes_wlh, [[2.0, 4.0, 1.5]])  # nuScenes: width across, length along
    np.testing.assert_array_equal(b.yaw, [0.0])
    np.testing.assert_array_equal(b.velocity, [[3.0, 0.0, 0.0]])


def test_corners_of_an_unrotated_box_are_the_centre_plus_half_sizes():
    c = Boxes3D([CAR]).corners()[0]
    np.testing.assert_allclose(c[0], [12.0, -1.0, 0.0])  # front, left, bottom
    np.testing.assert_allclose(c[2], [8.0, -3.0, 0.0])  # back, right, bottom
    np.testing.assert_allclose(c[4], [12.0, -1.0, 1.5])  # above corner 0
    np.testing.assert_allclose(c.mean(axis=0), [10.0, -2.0, 0.75])
    assert (c[[0, 1, 4, 5], 0] == 12.0).all()  # 0, 1, 4, 5 are the front face


def test_corners_turn_with_the_yaw():
    box = list(CAR)
    box[6] = math.pi / 2  # heading +y
    c = Boxes3D([box]).corners()[0]
    np.testing.assert_allclose(c[0], [9.0, 0.0, 0.0], atol=1e-12)  # 2 m ahead along +y, 1 m to the left (-x)
    np.testing.assert_allclose(np.ptp(c[:, 1]), 4.0)  # the 4 m extent now lies along y


def test_transform_moves_centres_rotates_velocities_and_offsets_yaw():
    t = rot_z(90.0, t=(100.0, 200.0, 1.0))
    out = Boxes3D([CAR]).transform(t)
    np.testing.assert_allclose(out.center, [[102.0, 210.0, 1.75]], atol=1e-12)
    np.testing.assert_allclose(out.yaw, [math.pi / 2])
    np.testing.assert_allclose(out.velocity, [[0.0, 3.0, 0.0]], atol=1e-12)
    np.testing.assert_array_equal(out.size, [[4.0, 2.0, 1.5]])
    assert out.array.dtype == np.float64


def test_transform_keeps_yaw_in_minus_pi_to_pi():
    box = list(CAR)
    box[6] = 3.0
    out = Boxes3D([box]).transform(rot_z(90.0))
    assert -math.pi < out.yaw[0] <= math.pi
    np.testing.assert_allclose(out.yaw, [3.0 + math.pi / 2 - 2 * math.pi])


def test_transform_and_its_inverse_give_the_boxes_back():
    rng = np.random.default_rng(0)
    boxes = np.c_[
        rng.normal(size=(5, 3)) * 20, rng.uniform(0.5, 5, (5, 3)), rng.uniform(-3, 3, 5), rng.normal(size=(5, 3))
    ]
    t = rot_z(37.0, t=(5.0, -7.0, 0.3))
    back = Boxes3D(boxes).transform(t).transform(np.linalg.inv(t))
    np.testing.assert_allclose(back.array, boxes, atol=1e-9)


def test_corners_are_frame_covariant():
    t = rot_z(-60.0, t=(1.0, 2.0, 3.0))
    b = Boxes3D([CAR])
    moved = np.c_[b.corners()[0], np.ones(8)] @ t.T
    np.testing.assert_allclose(b.transform(t).corners()[0], moved[:, :3], atol=1e-9)


def test_from_parts_builds_the_same_layout():
    b = Boxes3D.from_parts([[10.0, -2.0, 0.75]], [[4.0, 2.0, 1.5]], [0.0], [[3.0, 0.0, 0.0]])
    np.testing.assert_array_equal(b.array, [CAR])


def test_seven_columns_are_enough_for_corners_only_where_asked():
    seven = np.array([CAR[:7]])
    assert Boxes3D(seven, min_columns=7).corners().shape == (1, 8, 3)
    with pytest.raises(
        ValueError, match=r"boxes: expected \[N, 10\] \(x, y, z, w, l, h, yaw, vx, vy, vz\), got \[1, 7\]"
    ):
        Boxes3D(seven)


def test_unit_corners_bottom_then_top_face():
    assert (UNIT_CORNERS[:4, 2] == -1).all() and (UNIT_CORNERS[4:, 2] == 1).all()
    np.testing.assert_array_equal(UNIT_CORNERS[4:, :2], UNIT_CORNERS[:4, :2])


def test_local_points_follow_the_box_heading_and_centre():
    box = list(CAR)
    box[6] = math.pi / 2
    pts = Boxes3D([box]).local_to_frame([[[2.0, 0.0, 0.0], [0.0, 1.0, 0.75], [0.0, 0.0, 0.0]]])[0]
    np.testing.assert_allclose(pts, [[10.0, 0.0, 0.75], [9.0, -2.0, 1.5], [10.0, -2.0, 0.75]], atol=1e-12)
    with pytest.raises(ValueError, match=r"local: expected \[1, S, 3\] \(points per box\), got \[2, 3\]"):
        Boxes3D([box]).local_to_frame(np.zeros((2, 3)))
