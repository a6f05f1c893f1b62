"""The one home of the 3D box layout: field order, corners and frame transforms.

A box is 10 numbers, in the order of the official decoder (``SparseBox3DDecoder``)::

    boxes: [N, 10] (x, y, z, w, l, h, yaw, vx, vy, vz)

- (x, y, z): the gravity centre (the middle of the box, not its bottom);
- w, l, h: the sizes. Naming quirk kept from the official code (docs/model.md#the-anchor-layout): index 3, which it
  calls ``w``, is the extent ALONG the heading (what nuScenes calls length) and index 4 (``l``)
  is the extent across it. nuScenes ``wlh`` is therefore ``(box[4], box[3], box[5])``;
- yaw: the heading, radians about +z from +x towards +y;
- (vx, vy, vz): the velocity in m/s, in the same frame as the centre.

Everything that reads or writes boxes (the decoder, the Session's ego/global boxes, the
nuScenes writer, the pictures, the synthetic world) asks `Boxes3D` rather than indexing
columns or rebuilding corners itself.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike

# Column indices of the box layout (the official decoder's names; W is along the heading, see above).
# The anchor layout [N, 11] has names of its own (runtime.decode.ANCHOR_*).
BOX_X, BOX_Y, BOX_Z, BOX_W, BOX_L, BOX_H, BOX_YAW, BOX_VX, BOX_VY, BOX_VZ = range(10)
BOX_DIM = 10
BOX_CENTER, BOX_SIZE, BOX_VELOCITY = slice(BOX_X, BOX_Z + 1), slice(BOX_W, BOX_H + 1), slice(BOX_VX, BOX_VZ + 1)

# Corners in units of the half sizes, in the box frame (x along the heading, z up):
# 0-3 the bottom face, 4-7 the top face (corner i + 4 above corner i); 0, 1, 4, 5 are the front.
UNIT_CORNERS = np.array(
    [[1, 1, -1], [1, -1, -1], [-1, -1, -1], [-1, 1, -1], [1, 1, 1], [1, -1, 1], [-1, -1, 1], [-1, 1, 1]],
    dtype=np.float64,
)


class Boxes3D:
    """N boxes of one frame, in the layout above.

    array: [N, 10] floating point (any float dtype; kept as given, transforms return float64).
    A [N, 7] array (no velocity) is accepted where only the geometry is needed (corners).
    """

    __slots__ = ("array",)

    def __init__(self, array: ArrayLike, name: str = "boxes", min_columns: int = BOX_DIM) -> None:
        a = np.asarray(array)
        if a.ndim == 1 and a.size == 0:
            a = a.reshape(0, BOX_DIM)
        if a.ndim != 2 or not min_columns <= a.shape[1] <= BOX_DIM:
            want = f"[N, {BOX_DIM}]" if min_columns == BOX_DIM else f"[N, {min_columns}..{BOX_DIM}]"
            raise ValueError(f"{name}: expected {want} (x, y, z, w, l, h, yaw, vx, vy, vz), got {list(a.shape)}")
        if a.dtype.kind != "f":
            a = a.astype(np.float64)
        self.array = a

    @classmethod
    def from_parts(
        cls, center: ArrayLike, size: ArrayLike, yaw: ArrayLike, velocity: ArrayLike | None = None
    ) -> Boxes3D:
        """Boxes from center [N, 3], size [N, 3] (along the heading, across, height), yaw [N] and
        velocity [N, 3] (zeros when None). float64."""
        center = np.asarray(center, dtype=np.float64).reshape(-1, 3)
        n = len(center)
        size = np.asarray(size, dtype=np.float64).reshape(n, 3)
        yaw = np.asarray(yaw, dtype=np.float64).reshape(n, 1)
        velocity = np.zeros((n, 3)) if velocity is None else np.asarray(velocity, dtype=np.float64).reshape(n, 3)
        return cls(np.concatenate([center, size, yaw, velocity], axis=1))

    def __len__(self) -> int:
        return int(self.array.shape[0])

    def __getitem__(self, index: Any) -> Boxes3D:
        return Boxes3D(self.array[index].reshape(-1, self.array.shape[1]), min_columns=self.array.shape[1])

    def __repr__(self) -> str:
        return f"Boxes3D({len(self)} boxes, {self.array.dtype})"

    @property
    def center(self) -> np.ndarray:
        """[N, 3] gravity centres."""
        return self.array[:, BOX_CENTER]

    @property
    def size(self) -> np.ndarray:
        """[N, 3] (along the heading, across, height): the official (w, l, h)."""
        return self.array[:, BOX_SIZE]

    @property
    def nuscenes_wlh(self) -> np.ndarray:
        """[N, 3] nuScenes ``size`` (width across, length along the heading, height)."""
        return self.array[:, [BOX_L, BOX_W, BOX_H]]

    @property
    def yaw(self) -> np.ndarray:
        """[N] heading in radians."""
        return self.array[:, BOX_YAW]

    @property
    def velocity(self) -> np.ndarray:
        """[N, 3] (vx, vy, vz); zeros for a 7-column array."""
        if self.array.shape[1] < BOX_DIM:
            return np.zeros((len(self), 3), dtype=self.array.dtype)
        return self.array[:, BOX_VELOCITY]

    def corners(self) -> np.ndarray:
        """[N, 8, 3] float64 corners in the boxes' frame, in the UNIT_CORNERS order."""
        b = self.array.astype(np.float64, copy=False)
        return self.local_to_frame(b[:, None, BOX_SIZE] / 2 * UNIT_CORNERS[None])

    def local_to_frame(self, local: ArrayLike) -> np.ndarray:
        """Points given in each box's own frame (origin at its centre, x along the heading, y across,
        z up) -> the boxes' frame. local: [N, S, 3] (S points per box) -> [N, S, 3] float64."""
        b = self.array.astype(np.float64, copy=False)
        local = np.asarray(local, dtype=np.float64)
        if local.ndim != 3 or local.shape[0] != len(b) or local.shape[2] != 3:
            raise ValueError(f"local: expected [{len(b)}, S, 3] (points per box), got {list(local.shape)}")
        c, s = np.cos(b[:, BOX_YAW])[:, None], np.sin(b[:, BOX_YAW])[:, None]
        x = c * local[..., 0] - s * local[..., 1]
        y = s * local[..., 0] + c * local[..., 1]
        return np.stack([x, y, local[..., 2]], axis=-1) + b[:, None, BOX_CENTER]

    def transform(self, matrix: ArrayLike) -> Boxes3D:
        """The same boxes in another frame: `matrix` [4, 4] rigid maps this frame to the new one.

        Centres are transformed, velocities rotated; the yaw becomes the heading of the rotated
        heading vector (exact for rotations about z, the projection onto the ground otherwise).
        float64 out.
        """
        t = np.asarray(matrix, dtype=np.float64)
        if t.shape != (4, 4):
            raise ValueError(f"matrix: expected [4, 4] rigid, got {list(t.shape)}")
        b = self.array.astype(np.float64)
        r = t[:3, :3]
        out = b.copy()
        out[:, BOX_CENTER] = b[:, BOX_CENTER] @ r.T + t[:3, 3]
        heading = np.stack([np.cos(b[:, BOX_YAW]), np.sin(b[:, BOX_YAW]), np.zeros(len(b))], axis=1) @ r.T
        out[:, BOX_YAW] = np.arctan2(heading[:, 1], heading[:, 0])
        if b.shape[1] == BOX_DIM:
            out[:, BOX_VELOCITY] = b[:, BOX_VELOCITY] @ r.T
        return Boxes3D(out, min_columns=b.shape[1])
