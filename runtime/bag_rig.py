"""The bag rig: how a recording feeds the network (``runtime/schemas/bag_rig.schema.json``).

Per network camera its image topic and encoding (sensor_msgs/CompressedImage jpeg/png, sensor_msgs/Image
bgr8/rgb8/mono8) and its CameraInfo topic; the tf frames (fixed, vehicle, model, or a given lidar2ego); the anchor
camera and the largest stamp difference between cameras; optionally a nav_msgs/Odometry topic in place of /tf, and
the nuScenes scene a bag holds. runtime.bag reads a recording as a bag rig says; this module needs no bag extra.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from runtime.protocols import StrPath

from .errors import InputError
from .jsonio import read_json, write_json
from .preprocess import CropPolicy
from .schema import check, load_schema
from .validate import check_rigid

BAG_RIG_FORMAT = "sparse4d-edge/bag-rig"
BAG_RIG_VERSION = 1
MAX_BAG_RIG_BYTES = 4 << 20


@dataclass
class BagCamera:
    """One network camera of a recording: its topics and image encoding."""

    name: str
    image_topic: str
    encoding: str
    camera_info_topic: str
    frame_id: str | None = None  # its optical tf frame; None: CameraInfo's header.frame_id


@dataclass
class SceneSamples:
    """The bag rig's optional `nuscenes` part: the nuScenes scene a bag holds and its keyframes, each
    by sample token and the anchor camera's image stamp (integer ns, a frame's BagFrame.stamp_ns).
    sparse4d-bag from-nuscenes writes it; with it sparse4d-run --bag writes the nuScenes submissions."""

    scene: str
    samples: list[tuple[str, int]]  # (sample token, anchor stamp ns), temporal order

    def __post_init__(self) -> None:
        tokens: dict[str, int] = {}
        stamps: dict[int, int] = {}
        for i, (token, stamp) in enumerate(self.samples):
            if token in tokens:
                raise InputError(f"nuscenes.samples[{i}].token", f"{token!r} is already samples[{tokens[token]}]")
            if stamp in stamps:
                raise InputError(f"nuscenes.samples[{i}].stamp_ns", f"{stamp} is already samples[{stamps[stamp]}]")
            tokens[token], stamps[stamp] = i, i

    def token_at(self) -> dict[int, str]:
        """{anchor stamp ns: sample token}."""
        return {stamp: token for token, stamp in self.samples}

    def to_dict(self) -> dict[str, Any]:
        return {"scene": self.scene, "samples": [{"token": t, "stamp_ns": int(s)} for t, s in self.samples]}


@dataclass
class BagRig:
    """How a recording feeds the network (fields as in bag_rig.schema.json)."""

    cameras: list[BagCamera]
    anchor_camera: str
    max_stamp_diff_s: float
    fixed_frame: str
    vehicle_frame: str
    model_frame: str
    lidar2ego: np.ndarray | None = None
    tf_topic: str = "/tf"
    tf_static_topic: str = "/tf_static"
    odometry_topic: str | None = None
    policy: CropPolicy = field(default_factory=CropPolicy)
    nuscenes: SceneSamples | None = None

    def __post_init__(self) -> None:
        names = [c.name for c in self.cameras]
        for i, name in enumerate(names):
            if name in names[:i]:
                raise InputError(f"cameras[{i}].name", f"{name!r} is already the name of cameras[{names.index(name)}]")
        topics = [c.image_topic for c in self.cameras]
        for i, topic in enumerate(topics):
            if topic in topics[:i]:
                raise InputError(f"cameras[{i}].image_topic", f"{topic!r} is already the topic of another camera")
        if self.anchor_camera not in names:
            raise InputError("anchor_camera", f"expected one of the cameras {names}, got {self.anchor_camera!r}")
        if self.lidar2ego is not None:
            self.lidar2ego = check_rigid("lidar2ego", self.lidar2ego)

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.cameras]

    @property
    def anchor_topic(self) -> str:
        """The anchor camera's image topic: one frame per message on it."""
        return self.cameras[self.names.index(self.anchor_camera)].image_topic

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "format": BAG_RIG_FORMAT,
            "version": BAG_RIG_VERSION,
            "cameras": [
                {
                    "name": c.name,
                    "image_topic": c.image_topic,
                    "encoding": c.encoding,
                    "camera_info_topic": c.camera_info_topic,
                    **({"frame_id": c.frame_id} if c.frame_id else {}),
                }
                for c in self.cameras
            ],
            "anchor_camera": self.anchor_camera,
            "max_stamp_diff_s": self.max_stamp_diff_s,
            "fixed_frame": self.fixed_frame,
            "vehicle_frame": self.vehicle_frame,
            "model_frame": self.model_frame,
            "tf_topic": self.tf_topic,
            "tf_static_topic": self.tf_static_topic,
            "crop_policy": {"bot_pct_lim": list(self.policy.bot_pct_lim)},
        }
        if self.lidar2ego is not None:
            d["lidar2ego"] = self.lidar2ego.tolist()
        if self.odometry_topic:
            d["odometry_topic"] = self.odometry_topic
        if self.nuscenes is not None:
            d["nuscenes"] = self.nuscenes.to_dict()
        return d

    def to_json(self, path: StrPath) -> None:
        """Write the bag rig JSON to `path` atomically (runtime.jsonio.write_json)."""
        write_json(path, self.to_dict())

    @classmethod
    def from_dict(cls, d: Any) -> BagRig:
        """The bag rig of a parsed JSON document; InputError naming the field."""
        check(d, load_schema("bag_rig"))
        return cls(
            cameras=[
                BagCamera(c["name"], c["image_topic"], c["encoding"], c["camera_info_topic"], c.get("frame_id"))
                for c in d["cameras"]
            ],
            anchor_camera=d["anchor_camera"],
            max_stamp_diff_s=float(d["max_stamp_diff_s"]),
            fixed_frame=d["fixed_frame"],
            vehicle_frame=d["vehicle_frame"],
            model_frame=d["model_frame"],
            lidar2ego=None if "lidar2ego" not in d else np.asarray(d["lidar2ego"], dtype=np.float64),
            tf_topic=d.get("tf_topic", "/tf"),
            tf_static_topic=d.get("tf_static_topic", "/tf_static"),
            odometry_topic=d.get("odometry_topic"),
            policy=CropPolicy(tuple(d.get("crop_policy", {}).get("bot_pct_lim", (0.0, 0.0)))),
            nuscenes=None
            if "nuscenes" not in d
            else SceneSamples(d["nuscenes"]["scene"], [(s["token"], s["stamp_ns"]) for s in d["nuscenes"]["samples"]]),
        )

    @classmethod
    def from_json(cls, path: StrPath) -> BagRig:
        """Read and validate a bag rig JSON file; InputError naming the file and the field."""
        bag_rig: BagRig = read_json(path, max_bytes=MAX_BAG_RIG_BYTES, check=cls.from_dict)
        return bag_rig
