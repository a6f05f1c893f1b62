"""What the node publishes for one frame, as rosbags messages of ROS 2 types.

Boxes come in the runtime.boxes layout ([N, 10] x, y, z, w, l, h, yaw, vx, vy, vz: the gravity centre,
index 3 the extent along the heading), in the model frame, and go out in ROS's conventions: a box's pose is
its centre with the heading as a rotation about +z, its size (x along the heading, y across, z up).

- `detections`: vision_msgs/Detection3DArray: per box the class name and score, the track id in `id`;
- `markers`: visualization_msgs/MarkerArray for RViz: a DELETEALL, then per box a CUBE coloured by
  track id and a text "class id score" above it;
- `tracked_objects`: autoware_perception_msgs/TrackedObjects, the Autoware classes, a UUID per track id,
  the velocity in the object's own frame (Autoware's convention);
- `diagnostics`: diagnostic_msgs/DiagnosticArray of a node's counts.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from runtime.boxes import BOX_H, BOX_L, BOX_VX, BOX_VY, BOX_VZ, BOX_W, BOX_YAW
from runtime.draw import track_color
from runtime.geometry import yaw_quaternion
from runtime.session import Result

from .messages import MessageTypes

# Sparse4Dv3's nuScenes classes -> autoware_perception_msgs/ObjectClassification labels
AUTOWARE_LABELS = {
    "car": 1,
    "truck": 2,
    "construction_vehicle": 2,
    "bus": 3,
    "trailer": 4,
    "motorcycle": 5,
    "bicycle": 6,
    "pedestrian": 7,
}
AUTOWARE_UNKNOWN = 0
ORIENTATION_AVAILABLE = 2  # autoware_perception_msgs/TrackedObjectKinematics.AVAILABLE
SHAPE_BOUNDING_BOX = 0
MARKER_CUBE, MARKER_TEXT, MARKER_DELETEALL = 1, 9, 3


def stamp(types: MessageTypes, stamp_ns: int) -> Any:
    return types.make(
        "builtin_interfaces/msg/Time", sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000)
    )


def header(types: MessageTypes, stamp_ns: int, frame_id: str) -> Any:
    return types.make("std_msgs/msg/Header", stamp=stamp(types, stamp_ns), frame_id=frame_id)


def _pose(types: MessageTypes, box: np.ndarray) -> Any:
    w, _, _, z = (float(v) for v in yaw_quaternion(float(box[BOX_YAW])))
    return types.make(
        "geometry_msgs/msg/Pose",
        position=types.make("geometry_msgs/msg/Point", x=float(box[0]), y=float(box[1]), z=float(box[2])),
        orientation=types.make("geometry_msgs/msg/Quaternion", x=0.0, y=0.0, z=z, w=w),
    )


def _size(types: MessageTypes, box: np.ndarray) -> Any:
    return types.make("geometry_msgs/msg/Vector3", x=float(box[BOX_W]), y=float(box[BOX_L]), z=float(box[BOX_H]))


def detections(types: MessageTypes, result: Result, stamp_ns: int, frame_id: str) -> Any:
    """vision_msgs/Detection3DArray of a runtime Result (boxes in its lidar/model frame)."""
    h = header(types, stamp_ns, frame_id)
    out = []
    for box, name, score, tid in zip(np.asarray(result.boxes), result.names, result.scores, result.track_ids):
        pose = _pose(types, box)
        hypothesis = types.make("vision_msgs/msg/ObjectHypothesis", class_id=str(name), score=float(score))
        out.append(
            types.make(
                "vision_msgs/msg/Detection3D",
                header=h,
                results=[
                    types.make(
                        "vision_msgs/msg/ObjectHypothesisWithPose",
                        hypothesis=hypothesis,
                        pose=types.make("geometry_msgs/msg/PoseWithCovariance", pose=pose),
                    )
                ],
                bbox=types.make("vision_msgs/msg/BoundingBox3D", center=pose, size=_size(types, box)),
                id="" if int(tid) < 0 else str(int(tid)),
            )
        )
    return types.make("vision_msgs/msg/Detection3DArray", header=h, detections=out)


def markers(types: MessageTypes, result: Result, stamp_ns: int, frame_id: str, lifetime_s: float = 0.5) -> Any:
    """visualization_msgs/MarkerArray: DELETEALL, then a CUBE and a TEXT_VIEW_FACING per box."""
    h = header(types, stamp_ns, frame_id)
    life = types.make("builtin_interfaces/msg/Duration", sec=int(lifetime_s), nanosec=int(lifetime_s % 1 * 1e9))
    out = [types.make("visualization_msgs/msg/Marker", header=h, ns="sparse4d", action=MARKER_DELETEALL)]
    for i, (box, name, score, tid) in enumerate(
        zip(np.asarray(result.boxes), result.names, result.scores, result.track_ids)
    ):
        b, g, r = track_color(int(tid)) if int(tid) >= 0 else (200, 200, 200)
        color = types.make("std_msgs/msg/ColorRGBA", r=r / 255, g=g / 255, b=b / 255, a=0.5)
        pose = _pose(types, box)
        out.append(
            types.make(
                "visualization_msgs/msg/Marker",
                header=h,
                ns="sparse4d/boxes",
                id=i,
                type=MARKER_CUBE,
                pose=pose,
                scale=_size(types, box),
                color=color,
                lifetime=life,
            )
        )
        above = types.make(
            "geometry_msgs/msg/Point",
            x=pose.position.x,
            y=pose.position.y,
            z=pose.position.z + float(box[BOX_H]) / 2 + 0.5,
        )
        label = f"{name} {int(tid)} {float(score):.2f}" if int(tid) >= 0 else f"{name} {float(score):.2f}"
        out.append(
            types.make(
                "visualization_msgs/msg/Marker",
                header=h,
                ns="sparse4d/labels",
                id=i,
                type=MARKER_TEXT,
                pose=types.make(
                    "geometry_msgs/msg/Pose",
                    position=above,
                    orientation=types.make("geometry_msgs/msg/Quaternion", w=1.0),
                ),
                scale=types.make("geometry_msgs/msg/Vector3", z=0.8),
                color=types.make("std_msgs/msg/ColorRGBA", r=1.0, g=1.0, b=1.0, a=1.0),
                lifetime=life,
                text=label,
            )
        )
    return types.make("visualization_msgs/msg/MarkerArray", markers=out)


def track_uuid(track_id: int) -> np.ndarray:
    """[16] uint8: a track id as a unique_identifier_msgs/UUID (its little-endian bytes, zero padded)."""
    return np.frombuffer(int(track_id).to_bytes(8, "little", signed=True) + bytes(8), np.uint8).copy()


def tracked_objects(types: MessageTypes, result: Result, stamp_ns: int, frame_id: str) -> Any:
    """autoware_perception_msgs/TrackedObjects of a Result (detections without a track id are left out)."""
    objects = []
    for box, name, score, tid in zip(np.asarray(result.boxes), result.names, result.scores, result.track_ids):
        if int(tid) < 0:
            continue
        yaw = float(box[BOX_YAW])
        c, s = np.cos(yaw), np.sin(yaw)
        vx, vy = float(box[BOX_VX]), float(box[BOX_VY])
        twist = types.make(
            "geometry_msgs/msg/Twist",
            linear=types.make(
                "geometry_msgs/msg/Vector3", x=float(c * vx + s * vy), y=float(-s * vx + c * vy), z=float(box[BOX_VZ])
            ),
        )
        objects.append(
            types.make(
                "autoware_perception_msgs/msg/TrackedObject",
                object_id=types.make("unique_identifier_msgs/msg/UUID", uuid=track_uuid(int(tid))),
                existence_probability=float(score),
                classification=[
                    types.make(
                        "autoware_perception_msgs/msg/ObjectClassification",
                        label=AUTOWARE_LABELS.get(str(name), AUTOWARE_UNKNOWN),
                        probability=float(score),
                    )
                ],
                kinematics=types.make(
                    "autoware_perception_msgs/msg/TrackedObjectKinematics",
                    pose_with_covariance=types.make("geometry_msgs/msg/PoseWithCovariance", pose=_pose(types, box)),
                    orientation_availability=ORIENTATION_AVAILABLE,
                    twist_with_covariance=types.make("geometry_msgs/msg/TwistWithCovariance", twist=twist),
                ),
                shape=types.make(
                    "autoware_perception_msgs/msg/Shape", type=SHAPE_BOUNDING_BOX, dimensions=_size(types, box)
                ),
            )
        )
    return types.make(
        "autoware_perception_msgs/msg/TrackedObjects", header=header(types, stamp_ns, frame_id), objects=objects
    )


def diagnostics(types: MessageTypes, stamp_ns: int, statuses: list[tuple[str, int, str, str, dict]]) -> Any:
    """diagnostic_msgs/DiagnosticArray of (name, level 0 OK / 1 WARN / 2 ERROR, message, hardware_id,
    {key: value}) statuses."""
    out = [
        types.make(
            "diagnostic_msgs/msg/DiagnosticStatus",
            level=int(level),
            name=name,
            message=message,
            hardware_id=hardware_id,
            values=[types.make("diagnostic_msgs/msg/KeyValue", key=str(k), value=str(v)) for k, v in values.items()],
        )
        for name, level, message, hardware_id, values in statuses
    ]
    return types.make("diagnostic_msgs/msg/DiagnosticArray", header=header(types, stamp_ns, ""), status=out)
