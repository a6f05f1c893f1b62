"""nuScenes detection and tracking submission files (docs/model.md#the-submission-files).

The conversion follows the official result formatter of Sparse4Dv3:
- the box centre is the gravity centre; nuScenes ``size`` = wlh = ``Boxes3D.nuscenes_wlh``
  (box index 3 is the extent along the heading, nuScenes length, docs/model.md#the-anchor-layout; runtime.boxes);
- ``rotation`` is the quaternion [w, x, y, z] of lidar->ego->global composed with a
  rotation about z by yaw (q and -q are the same rotation; the sign may differ from the
  official file, the nuScenes evaluator reads only the yaw);
- ``velocity`` = (vx, vy, 0) rotated into the global frame, first two components;
- boxes whose ego-frame centre is farther (in x, y) than the class range of the nuScenes
  ``detection_cvpr_2019`` config are dropped, in detection and tracking alike;
- the attribute is a heuristic on the class and the global speed (> 0.2 m/s);
- tracking keeps the slots whose ``cls_scores`` >= 0.2 (docs/model.md#the-misaligned-class-scores: in effect the top-M
  by fused score), drops barrier, traffic_cone and construction_vehicle, and writes
  tracking_score = fused score and tracking_id = str(track id). Slots without a track
  (track id -1, which only the paper-mode tracker gives) are left out: one shared "-1"
  would read as a single track.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from runtime.boxes import BOX_DIM, Boxes3D
from runtime.decode import Detections
from runtime.geometry import compose_yaw, rotation_to_quaternion
from runtime.jsonio import write_json
from runtime.protocols import StrPath
from runtime.validate import check_rigid

if TYPE_CHECKING:
    from runtime.dataset import GroundTruth

# Sparse4Dv3 classifier order (docs/model.md#sizes-and-notation).
CLASS_NAMES = (
    "car",
    "truck",
    "construction_vehicle",
    "bus",
    "trailer",
    "barrier",
    "motorcycle",
    "bicycle",
    "pedestrian",
    "traffic_cone",
)
# nuScenes detection_cvpr_2019 class_range, metres from the ego origin in x, y.
CLASS_RANGE = {
    "car": 50.0,
    "truck": 50.0,
    "bus": 50.0,
    "trailer": 50.0,
    "construction_vehicle": 50.0,
    "pedestrian": 40.0,
    "motorcycle": 40.0,
    "bicycle": 40.0,
    "traffic_cone": 30.0,
    "barrier": 30.0,
}
TRACKING_THRESHOLD = 0.2
TRACKING_DROPPED = ("barrier", "traffic_cone", "construction_vehicle")
MOVING_SPEED = 0.2  # m/s
# Submission "meta" of a camera-only method.
CAMERA_META = {"use_camera": True, "use_lidar": False, "use_radar": False, "use_map": False, "use_external": False}

_VEHICLES = ("car", "construction_vehicle", "bus", "truck", "trailer")
_CYCLES = ("bicycle", "motorcycle")


def attribute_name(class_name: str, speed: float) -> str:
    """nuScenes attribute of a detection from its class and global speed (m/s), as the official formatter."""
    if class_name not in CLASS_RANGE:
        raise ValueError(f"class_name: expected one of {list(CLASS_NAMES)}, got {class_name!r}")
    if class_name in ("barrier", "traffic_cone"):
        return ""
    if speed > MOVING_SPEED:
        if class_name in _VEHICLES:
            return "vehicle.moving"
        return "cycle.with_rider" if class_name in _CYCLES else "pedestrian.moving"
    if class_name == "pedestrian":
        return "pedestrian.standing"
    if class_name == "bus":
        return "vehicle.stopped"
    return "cycle.without_rider" if class_name in _CYCLES else "vehicle.parked"


def ego_xy(boxes: np.ndarray, lidar2ego: np.ndarray) -> np.ndarray:
    """Box centres [N, 10] (lidar frame) -> [N, 2] x, y in the ego frame."""
    m = np.asarray(lidar2ego, np.float64)
    xy: np.ndarray = (boxes[:, :3] @ m[:3, :3].T + m[:3, 3])[:, :2]
    return xy


def in_class_range(boxes: np.ndarray, labels: np.ndarray, lidar2ego: np.ndarray) -> np.ndarray:
    """[N] bool: the ego-frame distance is below CLASS_RANGE of the label (labels >= 0), as the
    evaluation's filter (strictly below; the submission's formatter keeps up to the range itself)."""
    if len(boxes) == 0:
        return np.zeros(0, bool)
    dist = np.linalg.norm(ego_xy(boxes, lidar2ego), axis=1)
    limit = np.array([CLASS_RANGE[CLASS_NAMES[k]] if k >= 0 else -1.0 for k in labels], np.float64)
    inside: np.ndarray = dist < limit
    return inside


def evaluated_gt_mask(gt: GroundTruth, lidar2ego: np.ndarray) -> np.ndarray:
    """[N] bool of a runtime.dataset.GroundTruth: the boxes the nuScenes evaluation scores (a known
    class, at least one lidar or radar point, within the class range)."""
    has_points = (gt.num_lidar_pts + gt.num_radar_pts) > 0
    mask: np.ndarray = (gt.labels >= 0) & has_points & in_class_range(gt.boxes, gt.labels, lidar2ego)
    return mask


@dataclass
class Sample:
    """What a submission needs of one keyframe: the results and where the lidar was.

    results: a runtime.decode.Detections (a runtime.Result's `detections`; a Result itself reads the same)
    or any object with its fields. lidar2ego, ego2global: [4, 4] float64.
    """

    results: object
    lidar2ego: np.ndarray
    ego2global: np.ndarray


def _field(
    results: object, name: str, where: str, dtype_kind: str, n: int | None, width: int | None = None
) -> np.ndarray:
    try:
        value = np.asarray(getattr(results, name))
    except AttributeError:
        raise ValueError(
            f"{where}.{name}: missing (results need boxes, scores, cls_scores, labels, track_ids)"
        ) from None
    shape = [n if n is not None else "N"] + ([width] if width else [])
    if value.ndim != len(shape) or (width and value.shape[1] != width) or (n is not None and value.shape[0] != n):
        raise ValueError(f"{where}.{name}: expected shape {shape}, got {list(value.shape)}")
    if value.dtype.kind not in dtype_kind:
        raise ValueError(
            f"{where}.{name}: expected an {'integer' if dtype_kind == 'iu' else 'floating-point'} array, got {value.dtype}"
        )
    if dtype_kind == "f" and not np.isfinite(value).all():
        raise ValueError(f"{where}.{name}: expected finite values")
    return value


def _global_boxes(
    results: object, lidar2ego: np.ndarray, ego2global: np.ndarray, where: str
) -> tuple[list[str], np.ndarray, np.ndarray, dict[str, np.ndarray], np.ndarray]:
    """Per-box nuScenes fields of one frame, arrays of N; and the keep mask of the class range."""
    boxes = _field(results, "boxes", where, "f", None, BOX_DIM).astype(np.float64)
    n = len(boxes)
    scores = _field(results, "scores", where, "f", n).astype(np.float64)
    labels = _field(results, "labels", where, "iu", n).astype(np.int64)
    if n and (labels.min() < 0 or labels.max() >= len(CLASS_NAMES)):
        raise ValueError(
            f"{where}.labels: expected values in [0, {len(CLASS_NAMES)}), got {labels.min()}..{labels.max()}"
        )
    lidar2ego = check_rigid(f"{where}.lidar2ego", lidar2ego)
    ego2global = check_rigid(f"{where}.ego2global", ego2global)

    lidar_boxes = Boxes3D(boxes)
    ego_boxes = lidar_boxes.transform(lidar2ego)
    centre_ego = ego_boxes.center
    translation = ego_boxes.transform(ego2global).center
    size = lidar_boxes.nuscenes_wlh
    r_pose = ego2global[:3, :3] @ lidar2ego[:3, :3]
    vel3 = np.concatenate([lidar_boxes.velocity[:, :2], np.zeros((n, 1))], axis=1)  # vz is not written
    velocity = (vel3 @ r_pose.T)[:, :2]
    rotation = compose_yaw(rotation_to_quaternion(r_pose), lidar_boxes.yaw)  # the full rotation, not only its yaw

    names = [CLASS_NAMES[k] for k in labels]
    max_range = np.array([CLASS_RANGE[name] for name in names]).reshape(n)
    in_range = np.hypot(centre_ego[:, 0], centre_ego[:, 1]) <= max_range
    speed = np.hypot(velocity[:, 0], velocity[:, 1])
    fields = dict(translation=translation, size=size, rotation=rotation, velocity=velocity)
    return names, scores, speed, fields, in_range


def to_nuscenes_box(
    box10: np.ndarray, label: int, score: float, lidar2ego: np.ndarray, ego2global: np.ndarray
) -> dict[str, Any]:
    """One lidar-frame box [10] as a nuScenes detection dict (no sample_token, no range filter).

    Keys: translation [3] (global), size [3] wlh, rotation [4] (w, x, y, z), velocity [2]
    (global), detection_name, detection_score, attribute_name.
    """
    one = Detections(
        boxes=np.asarray(box10, dtype=np.float64).reshape(1, -1),
        scores=np.array([score], dtype=np.float64),
        cls_scores=np.array([score], dtype=np.float64),
        labels=np.array([label], dtype=np.int64),
        track_ids=np.zeros(1, dtype=np.int64),
    )
    names, scores, speed, fields, _ = _global_boxes(one, lidar2ego, ego2global, "box")
    return _entry(fields, 0, names[0], float(scores[0]), float(speed[0]))


def _entry(fields: dict[str, Any], i: int, name: str, score: float, speed: float) -> dict[str, Any]:
    out = {k: v[i].tolist() for k, v in fields.items()}
    out.update(detection_name=name, detection_score=score, attribute_name=attribute_name(name, speed))
    return out


def detection_entries(sample_token: str, sample: Sample) -> list[dict[str, Any]]:
    """nuScenes detection entries of one keyframe: every box inside its class range."""
    where = f"results_by_token[{sample_token!r}]"
    names, scores, speed, fields, in_range = _global_boxes(sample.results, sample.lidar2ego, sample.ego2global, where)
    return [
        {"sample_token": sample_token, **_entry(fields, int(i), names[i], float(scores[i]), float(speed[i]))}
        for i in np.flatnonzero(in_range)
    ]


def tracking_entries(sample_token: str, sample: Sample, threshold: float = TRACKING_THRESHOLD) -> list[dict[str, Any]]:
    """nuScenes tracking entries of one keyframe (see the module docstring for the filters)."""
    where = f"results_by_token[{sample_token!r}]"
    results = sample.results
    names, scores, speed, fields, in_range = _global_boxes(results, sample.lidar2ego, sample.ego2global, where)
    n = len(names)
    cls_scores = _field(results, "cls_scores", where, "f", n)
    track_ids = _field(results, "track_ids", where, "iu", n)
    out = []
    for i in np.flatnonzero(in_range & (cls_scores >= threshold) & (track_ids >= 0)):
        if names[i] in TRACKING_DROPPED:
            continue
        entry = {"sample_token": sample_token, **{k: v[i].tolist() for k, v in fields.items()}}
        entry.update(
            tracking_name=names[i],
            tracking_score=float(scores[i]),
            tracking_id=str(int(track_ids[i])),
        )
        out.append(entry)
    return out


def _write(
    path: StrPath,
    results_by_token: Mapping[str, Sample],
    meta: dict[str, Any] | None,
    to_entries: Callable[[str, Sample], list[dict[str, Any]]],
) -> dict[str, Any]:
    if not isinstance(results_by_token, Mapping):
        raise ValueError(
            f"results_by_token: expected a mapping sample_token -> Sample, got {type(results_by_token).__name__}"
        )
    submission = {
        "meta": dict(CAMERA_META if meta is None else meta),
        "results": {token: to_entries(token, sample) for token, sample in results_by_token.items()},
    }
    write_json(path, submission, indent=None)  # thousands of samples: too large to indent
    return submission


def write_detection_json(
    path: StrPath, results_by_token: Mapping[str, Sample], meta: dict[str, Any] | None = None
) -> dict[str, Any]:
    """Write a nuScenes detection submission; meta defaults to CAMERA_META. Returns what was written."""
    return _write(path, results_by_token, meta, detection_entries)


def write_tracking_json(
    path: StrPath,
    results_by_token: Mapping[str, Sample],
    meta: dict[str, Any] | None = None,
    threshold: float = TRACKING_THRESHOLD,
) -> dict[str, Any]:
    """Write a nuScenes tracking submission; meta defaults to CAMERA_META. Returns what was written."""
    return _write(path, results_by_token, meta, lambda token, sample: tracking_entries(token, sample, threshold))
