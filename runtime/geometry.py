"""Rigid-body geometry, float64 throughout: quaternions, poses, their inverse, slerp.

Conventions (docs/model.md#the-projection-matrix, nuScenes, ROS): a quaternion is [w, x, y, z] unless a name says xyzw
(ROS messages, Foxglove, rerun); a pose is a [4, 4] matrix [[R, t], [0, 0, 0, 1]] mapping
child coordinates into the parent frame (p_parent = M @ p_child); yaw is a rotation about +z.
The one home of these helpers: the nuScenes reader and writer, the rig, the tf tree, the bag
writer, the synthetic dataset and the viewers all build their matrices and quaternions here, so
a pose read back from a recording, a dataset or a submission is the same bit for bit.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike


def quaternion_to_matrix(q: ArrayLike) -> np.ndarray:
    """[3, 3] float64 rotation of a quaternion [w, x, y, z] (normalised first)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(np.asarray(q, dtype=np.float64))
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotation_to_quaternion(r: np.ndarray) -> np.ndarray:
    """[4] unit quaternion (w, x, y, z), w >= 0, of a [3, 3] rotation."""
    m = np.asarray(r, dtype=np.float64)
    tr = np.trace(m)
    if tr > 0:
        s = 2.0 * np.sqrt(1.0 + tr)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] >= m[1, 1] and m[0, 0] >= m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] >= m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    quat = np.array(q, dtype=np.float64)
    quat /= np.linalg.norm(quat)
    return quat if quat[0] >= 0 else -quat


def wxyz_to_xyzw(q: ArrayLike) -> np.ndarray:
    """[..., 4] quaternions (w, x, y, z) reordered as (x, y, z, w), float64."""
    out: np.ndarray = np.asarray(q, dtype=np.float64)[..., [1, 2, 3, 0]]
    return out


def yaw_quaternion(yaw: ArrayLike) -> np.ndarray:
    """[..., 4] quaternions (w, x, y, z) of rotations by `yaw` (radians, scalar or [N]) about +z."""
    yaw = np.asarray(yaw, dtype=np.float64)
    zeros = np.zeros_like(yaw)
    return np.stack([np.cos(yaw / 2), zeros, zeros, np.sin(yaw / 2)], axis=-1)


def compose_yaw(q: ArrayLike, yaw: ArrayLike) -> np.ndarray:
    """[N, 4] quaternions (w, x, y, z) q ⊗ q_z(yaw): the rotation q [4] after a rotation by each
    yaw [N] about +z (a box's heading carried into another frame: its full rotation, not only its yaw)."""
    w0, x0, y0, z0 = np.asarray(q, dtype=np.float64)
    yaw = np.asarray(yaw, dtype=np.float64)
    c, s = np.cos(yaw / 2), np.sin(yaw / 2)
    return np.stack([w0 * c - z0 * s, x0 * c + y0 * s, y0 * c - x0 * s, z0 * c + w0 * s], axis=1)


def rz(yaw_deg: float) -> np.ndarray:
    """[3, 3] rotation about +z by yaw_deg degrees."""
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def pose_matrix(rotation: ArrayLike, translation: ArrayLike) -> np.ndarray:
    """[4, 4] float64 pose of a rotation (a [3, 3] matrix, or a quaternion [4] w, x, y, z) and a translation [3]."""
    r = np.asarray(rotation, dtype=np.float64)
    m = np.eye(4)
    m[:3, :3] = quaternion_to_matrix(r) if r.shape == (4,) else r
    m[:3, 3] = np.asarray(translation, dtype=np.float64)
    return m


def rigid_inverse(m: np.ndarray) -> np.ndarray:
    """[4, 4] inverse of a rigid transform: [[Rᵀ, −Rᵀ t], [0, 1]] (docs/model.md#the-projection-matrix)."""
    r, t = m[:3, :3], m[:3, 3]
    out = np.eye(4, dtype=np.float64)
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ t
    return out


def slerp(q0: np.ndarray, q1: np.ndarray, a: float) -> np.ndarray:
    """[4] unit quaternion (w, x, y, z) a of the way from q0 to q1 along the shorter arc."""
    q0 = q0 / np.linalg.norm(q0)
    q1 = q1 / np.linalg.norm(q1)
    dot = float(np.dot(q0, q1))
    if dot < 0.0:
        q1, dot = -q1, -dot
    if dot > 0.9995:  # nearly parallel: normalised lerp (slerp's sine ratio is 0/0 there)
        q: np.ndarray = q0 + a * (q1 - q0)
        q = q / np.linalg.norm(q)
        return q
    theta = np.arccos(dot)
    out: np.ndarray = (np.sin((1.0 - a) * theta) * q0 + np.sin(a * theta) * q1) / np.sin(theta)
    return out
