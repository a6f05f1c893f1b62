"""A spinning lidar for the synthetic world: ray casting against the ground and upright boxes.

The sensor is LIDAR_TOP of nuScenes in spirit (a 32-beam Velodyne HDL-32E): BEAMS beams
from ELEVATION_DEG[0] to ELEVATION_DEG[1], AZIMUTH_STEPS rays per turn, returns up to
MAX_RANGE metres. The whole turn is taken at one instant (no motion during the sweep), with
no range noise and no dropouts. A ray returns at the nearest of:
- the ground plane z = 0 (global frame);
- an upright box (the GT objects and the buildings): the slab test on its three axes.

A return on a box is placed INSIDE_M inside the surface it hits (along the ray), so that a
points-in-box test counts it in that box and in no other: `num_lidar_pts` of an annotation
is then simply the number of returns whose ray hit its box.

The point layout is nuScenes' `.pcd.bin`: float32 x 5 per point (x, y, z, intensity, ring),
in the lidar frame, ring 0 the lowest beam.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from runtime.boxes import Boxes3D

BEAMS = 32
ELEVATION_DEG = (-30.67, 10.67)  # lowest and highest beam, degrees above the lidar's horizontal
AZIMUTH_STEPS = 1080  # rays per turn (1/3 degree)
MAX_RANGE = 70.0  # m
INSIDE_M = 0.01  # m a box return is moved inside the surface it hit
# Intensity (0..255, as nuScenes stores it) of a return on each kind of surface.
INTENSITY_GROUND, INTENSITY_BUILDING, INTENSITY_OBJECT = 12.0, 40.0, 90.0


def beam_directions() -> tuple[np.ndarray, np.ndarray]:
    """(unit directions [R, 3] in the lidar frame, ring [R] int) of one turn, R = BEAMS x AZIMUTH_STEPS."""
    elevation = np.radians(np.linspace(ELEVATION_DEG[0], ELEVATION_DEG[1], BEAMS))
    azimuth = np.arange(AZIMUTH_STEPS) * (2.0 * np.pi / AZIMUTH_STEPS)
    el, az = np.meshgrid(elevation, azimuth, indexing="ij")  # [BEAMS, AZIMUTH_STEPS]
    dirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)
    ring = np.broadcast_to(np.arange(BEAMS)[:, None], el.shape)
    return dirs.reshape(-1, 3), ring.reshape(-1).copy()


def ray_box_entry(
    origins: np.ndarray,
    dirs: np.ndarray,
    centres: np.ndarray,
    sizes: np.ndarray,
    yaws: np.ndarray,
    max_t: float | np.ndarray = np.inf,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest box each ray enters: (t_enter [R], t_exit [R], box index [R], -1 for none).

    origins [R, 3] or [3], dirs [R, 3] (need not be unit: t is in units of |dir|); boxes:
    centres [B, 3], sizes [B, 3] (extent along the heading, across it, height), yaws [B]
    (rotation about z). Only entries with 0 < t_enter < max_t count; a ray that starts
    inside a box does not hit it.
    """
    dirs = np.asarray(dirs, dtype=np.float64)
    origins = np.broadcast_to(np.asarray(origins, dtype=np.float64), dirs.shape)
    r = len(dirs)
    best = np.broadcast_to(np.asarray(max_t, dtype=np.float64), (r,)).copy()
    exit_t = np.full(r, np.inf)
    index = np.full(r, -1, dtype=np.int64)
    with np.errstate(divide="ignore", invalid="ignore"):
        for b in range(len(centres)):
            c, s = np.cos(yaws[b]), np.sin(yaws[b])
            o = origins - centres[b]
            # Into the box frame: x along the heading, y across it, z up.
            ox, oy = c * o[:, 0] + s * o[:, 1], -s * o[:, 0] + c * o[:, 1]
            dx, dy = c * dirs[:, 0] + s * dirs[:, 1], -s * dirs[:, 0] + c * dirs[:, 1]
            t0 = np.full(r, -np.inf)
            t1 = np.full(r, np.inf)
            for oa, da, half in (
                (ox, dx, sizes[b, 0] / 2),
                (oy, dy, sizes[b, 1] / 2),
                (o[:, 2], dirs[:, 2], sizes[b, 2] / 2),
            ):
                lo, hi = (-half - oa) / da, (half - oa) / da
                t0 = np.fmax(t0, np.fmin(lo, hi))
                t1 = np.fmin(t1, np.fmax(lo, hi))
            hit = (t0 <= t1) & (t0 > 0) & (t0 < best)
            best[hit], exit_t[hit], index[hit] = t0[hit], t1[hit], b
    return np.where(index >= 0, best, np.inf), exit_t, index


@dataclass
class Sweep:
    """One lidar turn.

    points: [P, 5] float32 (x, y, z, intensity, ring) in the lidar frame;
    box_index: [P] int64 index of the object box each return lies in, -1 for ground and buildings.
    """

    points: np.ndarray
    box_index: np.ndarray

    def counts(self, num_boxes: int) -> np.ndarray:
        """[num_boxes] int64: the returns inside each object box (num_lidar_pts)."""
        hit = self.box_index[self.box_index >= 0]
        return np.bincount(hit, minlength=num_boxes).astype(np.int64)


def sweep(
    lidar2global: np.ndarray,
    objects: tuple[np.ndarray, np.ndarray, np.ndarray],
    buildings: tuple[np.ndarray, np.ndarray, np.ndarray],
) -> Sweep:
    """Cast one turn from the lidar at lidar2global [4, 4] (float64) into the world.

    objects, buildings: (centres [B, 3], sizes [B, 3], yaws [B]) global boxes, as
    runtime.sim.world.object_boxes / building_boxes give them.
    """
    lidar2global = np.asarray(lidar2global, dtype=np.float64)
    dirs_l, ring = beam_directions()
    dirs = dirs_l @ lidar2global[:3, :3].T
    origin = lidar2global[:3, 3]
    # Ground: origin_z + t d_z = 0.
    with np.errstate(divide="ignore"):
        t_ground = np.where(dirs[:, 2] < 0, -origin[2] / dirs[:, 2], np.inf)
    t = np.minimum(t_ground, MAX_RANGE)
    kind = np.where(t_ground <= MAX_RANGE, 0, -1)  # 0 ground, 1 building, 2 object, -1 none
    box_index = np.full(len(dirs), -1, dtype=np.int64)
    # Each box is tested only against the rays in its azimuth sector (rays sorted by azimuth).
    azimuth = np.arctan2(dirs[:, 1], dirs[:, 0])
    order = np.argsort(azimuth, kind="stable")
    sorted_az = azimuth[order]
    for k, (centres, sizes, yaws) in ((1, buildings), (2, objects)):
        for b in np.flatnonzero(_near(origin, centres, sizes)):
            rays = _sector(order, sorted_az, origin, centres[b], sizes[b], yaws[b])
            if len(rays) == 0:
                continue
            t_in, t_out, idx = ray_box_entry(
                origin, dirs[rays], centres[b : b + 1], sizes[b : b + 1], yaws[b : b + 1], max_t=t[rays]
            )
            hit = idx >= 0
            rays, t_in, t_out = rays[hit], t_in[hit], t_out[hit]
            t[rays] = t_in + np.minimum(INSIDE_M, 0.5 * (t_out - t_in))
            kind[rays] = k
            box_index[rays] = b if k == 2 else -1
    keep = kind >= 0
    intensity = np.array([INTENSITY_GROUND, INTENSITY_BUILDING, INTENSITY_OBJECT])[kind[keep]]
    pts = np.concatenate([dirs_l[keep] * t[keep, None], intensity[:, None], ring[keep, None]], axis=1)
    return Sweep(points=pts.astype(np.float32), box_index=box_index[keep])


def _sector(
    order: np.ndarray, sorted_az: np.ndarray, origin: np.ndarray, centre: np.ndarray, size: np.ndarray, yaw: float
) -> np.ndarray:
    """Indices of the rays whose azimuth lies within the azimuth range of a box's corners (seen from origin)."""
    xy = Boxes3D.from_parts(centre, size, yaw).corners()[0, :4, :2] - origin[:2]  # the footprint (bottom face)
    rel = centre[:2] - origin[:2]
    if np.linalg.norm(rel) <= 0.5 * np.linalg.norm(size[:2]) + 1e-6:  # origin over the footprint: all rays
        return order
    mid = np.arctan2(rel[1], rel[0])
    delta = np.remainder(np.arctan2(xy[:, 1], xy[:, 0]) - mid + np.pi, 2 * np.pi) - np.pi
    margin = 1e-3
    lo, hi = mid + delta.min() - margin, mid + delta.max() + margin
    pieces = []
    for a, b in ((lo, hi), (lo - 2 * np.pi, hi - 2 * np.pi), (lo + 2 * np.pi, hi + 2 * np.pi)):
        i, j = np.searchsorted(sorted_az, [a, b])
        if j > i:
            pieces.append(order[i:j])
    return np.concatenate(pieces) if pieces else order[:0]


def _near(origin: np.ndarray, centres: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """[B] bool: boxes a return within MAX_RANGE of origin can reach."""
    if len(centres) == 0:
        return np.zeros(0, bool)
    reach = MAX_RANGE + 0.5 * np.linalg.norm(sizes, axis=1)
    return np.linalg.norm(centres - origin, axis=1) < reach
