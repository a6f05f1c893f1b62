"""The duplicate rate: confident predictions that lie near a more confident prediction of their class.

A model without NMS (Sparse4D has none) may put several boxes on one object. A prediction is
*confident* when its score is at least the tracking threshold (0.2,
runtime.nuscenes_io.TRACKING_THRESHOLD), and a confident prediction is a *duplicate* when its
centre lies, in the ground plane, closer than DUPLICATE_DISTANCE_M[its class] to the centre of a
more confident prediction of the same class (equal scores: the one listed first counts as the
more confident). Three boxes on one car are two duplicates. The rate is duplicates / confident
predictions, per class and over all classes. It needs no ground truth: two real objects of a class
are rarely this close, so a duplicate is, in all likelihood, a second box on one object.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from runtime.decode import more_confident_near
from runtime.nuscenes_io import CLASS_NAMES, TRACKING_THRESHOLD
from runtime.validate import check_array

# Centre distance (m, ground plane) under which a less confident box of the same class is a duplicate.
# The classes up to a car's length (4.6 m) take the devkit's 2 m centre-distance threshold (the one
# of its TP errors): a box that close to a better box on an object would match that object as well,
# so the devkit counts one of the two a false positive. Pedestrians closer than 2 m to each other
# (a couple walking side by side) are counted too, an accepted overcount. The long classes (6.5 to
# 12 m) take half their typical length (runtime.sim.world.CLASS_LWH, nuScenes-typical), since a
# second box on the same body can sit further along it, capped at 4 m (the devkit's largest AP
# threshold); two buses side by side in adjacent lanes (3.5 m apart) are then counted as well.
DUPLICATE_DISTANCE_M = {
    "car": 2.0,
    "truck": 3.5,  # 7.2 m long
    "construction_vehicle": 3.0,  # 6.5 m
    "bus": 4.0,  # 11 m, capped
    "trailer": 4.0,  # 12 m, capped
    "barrier": 2.0,
    "motorcycle": 2.0,
    "bicycle": 2.0,
    "pedestrian": 2.0,
    "traffic_cone": 2.0,
}


def class_distances(class_names: Iterable[str]) -> tuple[float, ...]:
    """A model's class names -> InstanceBankConfig.duplicate_distance_m: DUPLICATE_DISTANCE_M of
    each nuScenes class, 2 m (the devkit's centre-distance threshold) for any other name."""
    return tuple(float(DUPLICATE_DISTANCE_M.get(str(name), 2.0)) for name in class_names)


def duplicate_mask(
    xy: ArrayLike,
    labels: ArrayLike,
    scores: ArrayLike,
    threshold: float = TRACKING_THRESHOLD,
    distance_m: dict[str, float] = DUPLICATE_DISTANCE_M,
) -> tuple[np.ndarray, np.ndarray]:
    """One frame's predictions -> (confident [N] bool, duplicate [N] bool).

    xy [N, 2] centres in the ground plane (m, any one frame), labels [N] class indices into
    runtime.nuscenes_io.CLASS_NAMES, scores [N]. duplicate implies confident.
    """
    xy = np.asarray(xy, np.float64)
    xy = check_array("xy", xy.reshape(0, 2) if xy.size == 0 else xy, (None, 2), np.float64)
    n = len(xy)
    labels = check_array("labels", np.asarray(labels, np.int64), (n,), np.int64)
    scores = check_array("scores", np.asarray(scores, np.float64), (n,), np.float64)
    if n and (labels.min() < 0 or labels.max() >= len(CLASS_NAMES)):
        raise ValueError(f"labels: expected values in [0, {len(CLASS_NAMES)}), got {labels.min()}..{labels.max()}")
    confident = scores >= threshold
    limit = np.array([distance_m[name] for name in CLASS_NAMES], np.float64)[labels]
    order = np.argsort(-scores, kind="stable")  # equal scores: the one listed first is the more confident
    near = np.empty(n, bool)
    near[order] = more_confident_near(xy[order], labels[order], limit[order])
    return confident, confident & near


def duplicate_rate(
    frames: Iterable[tuple[ArrayLike, ArrayLike, ArrayLike]],
    threshold: float = TRACKING_THRESHOLD,
    distance_m: dict[str, float] = DUPLICATE_DISTANCE_M,
) -> dict[str, Any]:
    """The duplicate rate over frames of (xy, labels, scores) as duplicate_mask takes them.

    Returns {"threshold", "distance_m": {class: m}, "confident": n, "duplicates": k, "rate": k / n,
    "per_class": {class: {"confident", "duplicates", "rate"}}} with every class of CLASS_NAMES; a
    rate is None where there is no confident prediction.
    """
    confident = np.zeros(len(CLASS_NAMES), np.int64)
    duplicates = np.zeros(len(CLASS_NAMES), np.int64)
    for xy, labels, scores in frames:
        conf, dup = duplicate_mask(xy, labels, scores, threshold, distance_m)
        labels = np.asarray(labels, np.int64)
        confident += np.bincount(labels[conf], minlength=len(CLASS_NAMES))
        duplicates += np.bincount(labels[dup], minlength=len(CLASS_NAMES))

    def part(n: int, k: int) -> dict[str, Any]:
        return {"confident": int(n), "duplicates": int(k), "rate": k / n if n else None}

    return {
        "threshold": threshold,
        "distance_m": {name: distance_m[name] for name in CLASS_NAMES},
        **part(int(confident.sum()), int(duplicates.sum())),
        "per_class": {name: part(confident[c], duplicates[c]) for c, name in enumerate(CLASS_NAMES)},
    }
