"""Anchor initialisation by k-means over the training GT (docs/model.md#initialisation-and-schedule,
the official `get_kmeans_anchor`).

anchors: [N, 11] (x, y, z, log w, log l, log h, sin, cos, vx, vy, vz): the k-means centres of
the GT box centres within `max_range` (3-D norm), one common log mean size (slot 3 = the extent
along the heading, nuScenes length; slot 4 = width; the layout of runtime.dataset GT boxes),
yaw 0 (sin 0, cos 1), velocity 0.
The official code uses sklearn KMeans without a seed; here a seeded k-means++ / Lloyd in numpy.
"""

from __future__ import annotations

import numpy as np

from runtime.boxes import BOX_CENTER, BOX_SIZE
from runtime.decode import ANCHOR_CENTER, ANCHOR_COS_YAW, ANCHOR_DIM, ANCHOR_SIZE


def kmeans(points: np.ndarray, k: int, seed: int = 0, iters: int = 100) -> np.ndarray:
    """Lloyd's k-means with k-means++ seeding: points [M, D] float64 -> centres [k, D].

    Deterministic for a seed. With fewer distinct points than k, the extra centres are
    duplicates of drawn points (never NaN).
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or len(pts) == 0:
        raise ValueError(f"points: expected a non-empty [M, D] array, got shape {pts.shape}")
    rng = np.random.default_rng(seed)
    centres = np.empty((k, pts.shape[1]))
    centres[0] = pts[rng.integers(len(pts))]
    d2 = ((pts - centres[0]) ** 2).sum(1)
    for i in range(1, k):
        total = d2.sum()
        j = rng.integers(len(pts)) if total <= 0 else rng.choice(len(pts), p=d2 / total)
        centres[i] = pts[j]
        d2 = np.minimum(d2, ((pts - centres[i]) ** 2).sum(1))
    for _ in range(iters):
        dist = ((pts[:, None, :] - centres[None]) ** 2).sum(-1) if len(pts) * k < 2e7 else _chunked_dist(pts, centres)
        assign = dist.argmin(1)
        new = centres.copy()
        for c in range(k):
            members = pts[assign == c]
            if len(members):
                new[c] = members.mean(0)
        if np.allclose(new, centres):
            break
        centres = new
    return centres


def _chunked_dist(pts: np.ndarray, centres: np.ndarray, chunk: int = 100000) -> np.ndarray:
    return np.concatenate(
        [((pts[i : i + chunk, None, :] - centres[None]) ** 2).sum(-1) for i in range(0, len(pts), chunk)]
    )


def kmeans_anchors(boxes: np.ndarray, num_anchor: int, seed: int = 0, max_range: float = 55.0) -> np.ndarray:
    """boxes [M, 10] (x, y, z, l, w, h, yaw, vx, vy, vz) lidar frame (runtime.dataset layout) -> anchors [N, 11] float32."""
    b = np.asarray(boxes, dtype=np.float64)
    if b.ndim != 2 or b.shape[1] < 6:
        raise ValueError(f"boxes: expected [M, >=6] (x, y, z, l, w, h, ...), got shape {b.shape}")
    b = b[np.linalg.norm(b[:, BOX_CENTER], axis=1) <= max_range]
    if len(b) == 0:
        raise ValueError(f"boxes: no GT box within {max_range} m to initialise the anchors from")
    centres = kmeans(b[:, BOX_CENTER], num_anchor, seed=seed)
    anchors = np.zeros((num_anchor, ANCHOR_DIM), dtype=np.float64)
    anchors[:, ANCHOR_CENTER] = centres
    anchors[:, ANCHOR_SIZE] = np.log(b[:, BOX_SIZE].mean(0))  # log of the mean (l, w, h)
    anchors[:, ANCHOR_COS_YAW] = 1.0  # yaw 0
    return anchors.astype(np.float32)
