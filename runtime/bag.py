"""ROS recordings in: rosbag2 (MCAP or sqlite3) and ROS 1 bags as runtime.Frames, with no ROS install.

    bag_rig = BagRig.from_json("bag_rig.json")
    with BagReader("drive.mcap", bag_rig, input_size=engine.image_size) as reader:
        session = runtime.Session(engine, rig=reader.rig)
        for bf in reader.frames():                         # one BagFrame per anchor-camera message
            result = session.step(bf.frame)
    print(reader.stats)                                     # skipped frames, missing cameras, damage

It needs the `bags` extra (rosbags, pure Python), imported when a reader opens. The *bag rig*
JSON (runtime.bag_rig, ``runtime/schemas/bag_rig.schema.json``) names, per network camera, its image topic and
encoding (sensor_msgs/CompressedImage jpeg/png, sensor_msgs/Image bgr8/rgb8/mono8) and its
CameraInfo topic; the tf frames (fixed, vehicle, model, or a given lidar2ego); the anchor camera
and the largest stamp difference between cameras; optionally a nav_msgs/Odometry topic in place
of /tf.

Reading is two passes over the bag. The first reads only the small topics (CameraInfo, /tf_static,
/tf or odometry) and builds the `Rig` (intrinsics and image size from CameraInfo, extrinsics from
/tf_static) and the pose history (runtime.tf). The second streams the image topics through the
frame assembler (runtime.sync, the same one a live source uses) and decodes only the images of
the frames it hands out, so memory stays bounded on bags larger than RAM. Each camera's ego pose
is taken at its own image's header stamp, so its lidar2img uses its own pose, as the nuScenes
reader does; the frame's pose and stamp are the anchor image's. Distorted cameras (plumb_bob,
equidistant) are undistorted with OpenCV to the pinhole matrix K; the maps are made once per camera.

Errors are one line naming the file, the topic or the frame: a topic the bag lacks (the line lists
the bag's image topics), an unsupported encoding, a CameraInfo with a zero focal length or an
image size that disagrees with it, a tf chain that does not connect (both frames named). A frame
whose pose lies outside the recorded tf range is skipped and counted (``stats.skipped_no_pose``).
A damaged bag ends the stream early: the frames read so far are kept and ``stats.damaged`` names
the file.
"""

from __future__ import annotations

import os
from collections.abc import Generator, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from time import perf_counter
from typing import Any, TypeVar

import numpy as np

from runtime.protocols import StrPath

from .bag_rig import BagRig
from .errors import InputError, MissingExtra, Sparse4DError
from .progress import progress_bar
from .rig import Camera, Rig, moving_lidar2img
from .session import Frame
from .sync import FrameAssembler, SyncedSet
from .tf import PoseOutOfRange, TfError, TransformBuffer
from .validate import check_intrinsics

COMPRESSED = ("jpeg", "png")
REDUCED = {1: "IMREAD_COLOR", 2: "IMREAD_REDUCED_COLOR_2", 4: "IMREAD_REDUCED_COLOR_4", 8: "IMREAD_REDUCED_COLOR_8"}
RAW = ("bgr8", "rgb8", "mono8")
IMAGE_TYPES = ("sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/Image")
CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"
TF_TYPE = "tf2_msgs/msg/TFMessage"
ODOMETRY_TYPE = "nav_msgs/msg/Odometry"
EXTRA_HINT = "pip install 'sparse4d-edge[bags]'"
T = TypeVar("T")


class BagError(Sparse4DError, ValueError):
    """A recording that cannot be read as the bag rig says; the message is one line naming the
    file, the topic or the frame."""


def stamp_seconds(stamp_ns: int) -> float:
    """float64 seconds of an integer-nanosecond stamp, formed as the nuScenes readers form theirs
    (microseconds x 1e-6) plus the sub-microsecond rest, so a bag written from a nuScenes-layout
    dataset gives that reader's timestamps bit for bit."""
    return (stamp_ns // 1000) * 1e-6 + (stamp_ns % 1000) * 1e-9


def _ns(stamp: Any) -> int:
    """Integer nanoseconds of a builtin_interfaces/Time (ROS 1 and 2 alike in rosbags)."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


# -- the reader ----------------------------------------------------------------------------------


@dataclass
class CameraModel:
    """What CameraInfo says of one camera: K [3, 3], image size (H, W), its tf frame and the
    undistortion maps (None for a pinhole camera)."""

    intrinsics: np.ndarray
    image_size: tuple[int, int]
    frame_id: str
    distortion_model: str
    maps: tuple[np.ndarray, np.ndarray] | None = None


@dataclass
class BagFrame:
    """One frame of a recording.

    index: the anchor message's position (0, 1, ...; skipped frames keep their index);
    stamp_ns: the anchor image's header stamp; frame: the runtime.Frame (images decoded, undistorted,
    per-camera lidar2img, poses); camera_stamps_ns: each camera's image stamp (None: missing);
    compressed: each camera's original bytes when its topic is a CompressedImage and the caller asked to keep
    them (BagReader.frames keep_compressed), else None.
    """

    index: int
    stamp_ns: int
    frame: Frame
    camera_stamps_ns: list[int | None]
    compressed: list[bytes | None]


@dataclass
class BagStats:
    """What a read met. frames: handed out; skipped_no_pose: stamps (ns) of anchors whose pose lay
    outside the recorded tf range; undecodable: per camera, images that failed to decode; sync: the
    assembler's counts (missing cameras, late messages); damaged: 'FILE: reason' when the bag ended
    in damage; anchors: anchor messages in the bag (its metadata)."""

    anchors: int = 0
    frames: int = 0
    skipped_no_pose: list[int] = field(default_factory=list)
    undecodable: dict[str, int] = field(default_factory=dict)
    damaged: str | None = None
    sync: Any = None
    seconds: dict[str, float] = field(
        default_factory=lambda: dict.fromkeys(("read", "decode", "undistort", "pose"), 0.0)
    )

    def to_json(self) -> dict[str, Any]:
        s = self.sync
        n = max(self.frames, 1)
        return {
            "stage_ms_per_frame": {k: 1000 * v / n for k, v in self.seconds.items()},
            "anchors": self.anchors,
            "frames": self.frames,
            "skipped_no_pose": len(self.skipped_no_pose),
            "skipped_no_pose_stamps_ns": self.skipped_no_pose[:100],
            "undecodable": self.undecodable,
            "missing_cameras": {} if s is None else dict(s.missing),
            "late_messages": 0 if s is None else s.late,
            "dropped": 0 if s is None else s.dropped,
            "stamp_resets": 0 if s is None else s.stamp_resets,
            "damaged": self.damaged,
        }


def _import_rosbags() -> tuple[Any, Any, Any]:
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise MissingExtra(f"reading ROS bags needs the bags extra: {EXTRA_HINT}") from None
    return AnyReader, Stores, get_typestore


def bag_paths(path: StrPath) -> list[Path]:
    """The paths rosbags opens for `path`: a rosbag2 folder (metadata.yaml), a single .mcap or .db3
    file, or a ROS 1 .bag; BagError naming the path for anything else."""
    p = Path(path)
    if not p.exists():
        raise BagError(f"{p}: no such bag")
    if p.is_dir():
        if not (p / "metadata.yaml").is_file():
            raise BagError(f"{p}: a folder without metadata.yaml is not a rosbag2 bag")
    elif p.suffix not in (".mcap", ".db3", ".bag"):
        raise BagError(f"{p}: expected a rosbag2 folder, a .mcap or .db3 file, or a ROS 1 .bag, got {p.suffix!r}")
    return [p]


def anchor_count(path: StrPath, bag_rig: BagRig) -> int:
    """Messages on the bag rig's anchor topic, from the bag's metadata (the frames to expect); 0 when
    the bag does not open (its run reports why). BagError for a path that is no bag."""
    AnyReader, _, _ = _import_rosbags()
    paths = bag_paths(path)
    try:
        with AnyReader(paths) as reader:
            return sum(c.msgcount for c in reader.connections if c.topic == bag_rig.anchor_topic)
    except Exception:  # noqa: BLE001 - a damaged bag: its run reports it
        return 0


def _field(msg: Any, *names: str) -> Any:
    """The first of the fields `names` the message has (ROS 2 'k' vs ROS 1 'K')."""
    for n in names:
        if hasattr(msg, n):
            return getattr(msg, n)
    raise AttributeError(names[0])


class CameraFrames:
    """Frames from camera messages, whatever carries them: a recording (BagReader) or the live DDS bus
    (runtime.ros2.node). It holds what the bag rig and CameraInfo say of each camera, the tf tree, the
    rig built from them, and turns a synchronised set of image messages into a BagFrame (decoded,
    undistorted, each camera projected with its own pose). `source` names the input in error lines."""

    def __init__(
        self,
        source: str,
        bag_rig: BagRig,
        input_size: tuple[int, int] = (256, 704),
        undistort_interpolation: int | None = None,
        decode_reduce: int = 1,
        decode_threads: int | None = None,
    ) -> None:
        """decode_threads: the cameras of a frame are decoded (and undistorted) on this many threads
        (default: the CPUs, at most one per camera). decode_reduce: decode compressed images at 1/1, 1/2,
        1/4 or 1/8 of their size (OpenCV's IMREAD_REDUCED_*, JPEG's DCT scaling): the rig's intrinsics and
        image sizes are scaled to match, as the network input's resize is. Worth it when the network
        input is much smaller than the camera images (the accuracy cost is measured by benchmarks/bag.py)."""
        if decode_reduce not in REDUCED:
            raise ValueError(f"decode_reduce: expected one of {sorted(REDUCED)}, got {decode_reduce!r}")
        self.source = source
        self.reduce = decode_reduce
        self.bag_rig = bag_rig
        self.input_size = (int(input_size[0]), int(input_size[1]))
        self.stats = BagStats(undecodable=dict.fromkeys(bag_rig.names, 0))
        self._keep_compressed = False  # set by frames()
        self.tf = TransformBuffer()
        self.cameras: list[CameraModel] = []
        self.rig: Rig
        self.lidar2ego: np.ndarray
        self._interp = undistort_interpolation
        self._cam2ego: list[np.ndarray] = []
        self._decoder: Any = None
        self.decode_threads = max(1, min(len(bag_rig.cameras), decode_threads or os.cpu_count() or 1))

    def close(self) -> None:
        if getattr(self, "_decoder", None) is not None:
            self._decoder.shutdown()
            self._decoder = None

    def add_tf(self, msg: Any, static: bool) -> None:
        """Add a tf2_msgs/TFMessage's transforms to the tf tree (static: from /tf_static). TfError."""
        for ts in msg.transforms:
            r, t = ts.transform.rotation, ts.transform.translation
            self.tf.add(
                ts.header.frame_id.lstrip("/"),
                ts.child_frame_id.lstrip("/"),
                (r.w, r.x, r.y, r.z),
                (t.x, t.y, t.z),
                None if static else _ns(ts.header.stamp),
            )

    def add_odometry(self, msg: Any) -> None:
        """Add a nav_msgs/Odometry: the vehicle frame's pose in the fixed frame at its stamp. TfError."""
        p = msg.pose.pose
        self.tf.add(
            self.bag_rig.fixed_frame,
            self.bag_rig.vehicle_frame,
            (p.orientation.w, p.orientation.x, p.orientation.y, p.orientation.z),
            (p.position.x, p.position.y, p.position.z),
            _ns(msg.header.stamp),
        )

    def _camera_model(self, i: int, info: Any) -> CameraModel:
        cam = self.bag_rig.cameras[i]
        where = f"{self.source}: {cam.camera_info_topic} ({cam.name})"
        try:
            k = check_intrinsics(None, np.asarray(_field(info, "k", "K"), dtype=np.float64).reshape(3, 3), "K")
        except InputError as exc:
            raise BagError(f"{where}: {exc}") from None
        h, w = int(info.height), int(info.width)
        if not (0 < h <= 16384 and 0 < w <= 16384):
            raise BagError(f"{where}: expected an image size in 1..16384, got {h}x{w}")
        if not (0 <= k[0, 2] <= w and 0 <= k[1, 2] <= h):
            raise BagError(
                f"{where}: the principal point ({k[0, 2]:g}, {k[1, 2]:g}) lies outside its {w}x{h} image size"
            )
        model = str(info.distortion_model or "")
        d = np.asarray(_field(info, "d", "D"), dtype=np.float64).ravel()
        if self.reduce != 1 and cam.encoding in COMPRESSED:  # images come decoded at 1/reduce of the size
            k = np.diag([1.0 / self.reduce, 1.0 / self.reduce, 1.0]) @ k
            h, w = -(-h // self.reduce), -(-w // self.reduce)
        frame_id = cam.frame_id or info.header.frame_id.lstrip("/")
        if not frame_id:
            raise BagError(f"{where}: CameraInfo has no header.frame_id; give cameras[{i}].frame_id in the bag rig")
        maps = None
        if d.size and np.any(d != 0):
            import cv2

            if model in ("plumb_bob", "rational_polynomial"):
                maps = cv2.initUndistortRectifyMap(k, d, None, k, (w, h), cv2.CV_16SC2)
            elif model == "equidistant":
                if d.size != 4:
                    raise BagError(f"{where}: equidistant distortion needs 4 coefficients, got {d.size}")
                maps = cv2.fisheye.initUndistortRectifyMap(k, d, np.eye(3), k, (w, h), cv2.CV_16SC2)
            else:
                raise BagError(
                    f"{where}: unsupported distortion_model {model!r} with non-zero coefficients "
                    "(expected plumb_bob, rational_polynomial or equidistant)"
                )
        return CameraModel(k, (h, w), frame_id, model, maps)

    def _build_rig(self) -> None:
        rig = self.bag_rig
        tf = self.tf
        try:
            if rig.lidar2ego is not None:
                lidar2ego = rig.lidar2ego
            else:
                if rig.model_frame not in tf.frames:
                    raise TfError(
                        f"model_frame {rig.model_frame!r} is not a tf frame of {self.source} (frames: {tf.frames[:12]}); "
                        "give lidar2ego in the bag rig instead"
                    )
                lidar2ego = tf.lookup(rig.vehicle_frame, rig.model_frame)
            cams = []
            for cam, model in zip(rig.cameras, self.cameras):
                if model.frame_id not in tf.frames:
                    raise TfError(
                        f"camera frame {model.frame_id!r} ({cam.name}) is not in /tf_static (frames: {tf.frames[:12]})"
                    )
                cam2ego = tf.lookup(rig.vehicle_frame, model.frame_id)
                cams.append(Camera.from_ego(cam.name, model.intrinsics, cam2ego, lidar2ego, model.image_size))
            if rig.fixed_frame not in tf.frames or rig.vehicle_frame not in tf.frames:
                missing = rig.fixed_frame if rig.fixed_frame not in tf.frames else rig.vehicle_frame
                source = rig.odometry_topic or rig.tf_topic
                raise TfError(f"frame {missing!r} has no pose on {source!r} (frames: {tf.frames[:12]})")
            span = tf.moving_range(rig.fixed_frame, rig.vehicle_frame)
            tf.lookup(rig.fixed_frame, rig.vehicle_frame, None if span is None else span[0])  # the chain connects
        except TfError as exc:
            raise BagError(f"{self.source}: {exc}") from None
        self._cam2ego = [tf.lookup(rig.vehicle_frame, m.frame_id) for m in self.cameras]
        self.lidar2ego = lidar2ego
        self.rig = Rig(cams, input_size=self.input_size, lidar2ego=lidar2ego, policy=rig.policy)

    def _decode(self, i: int, msg: Any, topic: str) -> tuple[np.ndarray | None, float]:
        """(BGR image [H, W, 3] or None when the bytes do not decode, seconds spent undistorting).
        Thread-safe: it changes nothing of the reader."""
        import cv2

        cam, model = self.bag_rig.cameras[i], self.cameras[i]
        where = f"{self.source}: {topic} ({cam.name})"
        if cam.encoding in COMPRESSED:
            fmt = str(msg.format).lower()
            if cam.encoding not in fmt and not (cam.encoding == "jpeg" and "jpg" in fmt):
                raise BagError(
                    f"{where}: unsupported encoding: CompressedImage format {msg.format!r}, the bag rig says {cam.encoding!r}"
                )
            image = cv2.imdecode(np.frombuffer(msg.data, np.uint8), getattr(cv2, REDUCED[self.reduce]))
            if image is None:
                return None, 0.0
        else:
            enc = str(msg.encoding)
            if enc != cam.encoding:
                raise BagError(
                    f"{where}: unsupported encoding {enc!r} (the bag rig says {cam.encoding!r}; supported: {list(RAW)})"
                )
            channels = 1 if enc == "mono8" else 3
            h, w, step = int(msg.height), int(msg.width), int(msg.step)
            data = np.frombuffer(msg.data, np.uint8)
            if step < w * channels or data.size < step * h:
                raise BagError(
                    f"{where}: Image data of {data.size} bytes does not hold {h}x{w} {enc} rows of step {step}"
                )
            image = data[: step * h].reshape(h, step)[:, : w * channels].reshape(h, w, channels)
            if enc == "rgb8":
                image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
            elif enc == "mono8":
                image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
            else:
                image = np.ascontiguousarray(image)
        if tuple(image.shape[:2]) != model.image_size:
            raise BagError(
                f"{where}: an image of {image.shape[0]}x{image.shape[1]} disagrees with its CameraInfo "
                f"({model.image_size[0]}x{model.image_size[1]})"
            )
        if model.maps is None:
            return image, 0.0
        clock = perf_counter()
        image = cv2.remap(image, model.maps[0], model.maps[1], self._interp or cv2.INTER_LINEAR)
        return image, perf_counter() - clock

    def _pool(self) -> Any:
        """The threads that decode a frame's cameras in parallel (cv2 releases the GIL)."""
        if self._decoder is None:
            from concurrent.futures import ThreadPoolExecutor

            self._decoder = ThreadPoolExecutor(self.decode_threads, thread_name_prefix="sparse4d-decode")
        return self._decoder

    def _frame(self, index: int, synced: SyncedSet, topics: list[str]) -> BagFrame | None:
        """The BagFrame of a synchronised set, or None when a pose lies outside the tf range."""
        rig, tf = self.bag_rig, self.tf
        ta = synced.stamp_ns
        clock = perf_counter()
        try:
            ego2global = tf.lookup(rig.fixed_frame, rig.vehicle_frame, ta)
            lidar2global = ego2global @ self.lidar2ego
            poses = [
                None if m is None else tf.lookup(rig.fixed_frame, rig.vehicle_frame, m.stamp_ns)
                for m in synced.messages
            ]
        except PoseOutOfRange:
            self.stats.skipped_no_pose.append(ta)
            return None
        # a missing camera's projection is never used (its samples are masked): the anchor's pose
        l2i = [
            moving_lidar2img(cam.intrinsics, cam2ego, ego2global if pose is None else pose, lidar2global)
            for cam, cam2ego, pose in zip(self.rig.cameras, self._cam2ego, poses)
        ]
        pose_s = perf_counter() - clock
        clock = perf_counter()
        todo = [i for i, (m, pose) in enumerate(zip(synced.messages, poses)) if m is not None and pose is not None]
        decoded = list(self._pool().map(lambda i: self._decode(i, synced.messages[i].payload, topics[i]), todo))  # type: ignore[union-attr]
        images: list[np.ndarray | None] = [None] * len(poses)
        compressed: list[bytes | None] = [None] * len(poses)
        undistort_s = 0.0
        for i, (image, seconds) in zip(todo, decoded):
            images[i], undistort_s = image, undistort_s + seconds
            if image is None:
                self.stats.undecodable[rig.cameras[i].name] += 1
            elif self._keep_compressed and rig.cameras[i].encoding in COMPRESSED:
                compressed[i] = bytes(synced.messages[i].payload.data)  # type: ignore[union-attr]
        self.stats.seconds["pose"] += pose_s
        self.stats.seconds["decode"] += perf_counter() - clock  # wall time, cameras in parallel, undistortion included
        self.stats.seconds["undistort"] += undistort_s  # of which remap, summed over the cameras (thread time)
        if all(im is None for im in images):
            return None
        frame = Frame(
            images=images,
            lidar2img=np.stack(l2i),
            timestamp=stamp_seconds(ta),
            lidar2global=lidar2global,
            ego2global=ego2global,
        )
        stamps = [None if m is None else m.stamp_ns for m in synced.messages]
        return BagFrame(index, ta, frame, stamps, compressed)


class BagReader(CameraFrames):
    """A recording read as runtime.Frames (see the module docstring). Use as a context manager."""

    def __init__(
        self,
        path: StrPath,
        bag_rig: BagRig,
        input_size: tuple[int, int] = (256, 704),
        undistort_interpolation: int | None = None,
        decode_reduce: int = 1,
        decode_threads: int | None = None,
    ) -> None:
        """The arguments after bag_rig are CameraFrames'."""
        self.path = Path(path)
        super().__init__(str(self.path), bag_rig, input_size, undistort_interpolation, decode_reduce, decode_threads)
        AnyReader, Stores, get_typestore = _import_rosbags()
        paths = bag_paths(self.path)
        is_ros1 = paths[0].suffix == ".bag"
        typestore = get_typestore(Stores.ROS1_NOETIC if is_ros1 else Stores.ROS2_HUMBLE)
        try:
            self._reader = AnyReader(paths, default_typestore=typestore)
            self._reader.open()
        except Exception as exc:  # noqa: BLE001 - rosbags raises many kinds for a bad file
            why = f"{exc.__class__.__name__}: {str(exc)[:160]}"
            if self.path.suffix != ".mcap":
                raise BagError(f"{self.path}: not a readable bag ({why})") from None
            # An MCAP cut short (a recorder that died) has no summary: read its records in file order.
            self._reader = McapSalvage(self.path, typestore)
            if not self._reader.connections:
                raise BagError(f"{self.path}: not a readable bag ({why}; no channel before the damage)") from None
            self.stats.damaged = f"{self.path}: {why} (read in file order up to the damage)"
        try:
            self._connections()
            self._first_pass()
            self._build_rig()
            self._check_images()
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        super().close()
        reader = getattr(self, "_reader", None)
        if reader is not None:
            try:
                reader.close()
            except Exception:  # noqa: BLE001 - closing a damaged bag
                pass
            self._reader = None

    def __enter__(self) -> BagReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- pass 1: topics, CameraInfo, tf --------------------------------------------------------

    def _connections(self) -> None:
        by_topic: dict[str, list[Any]] = {}
        for c in self._reader.connections:
            by_topic.setdefault(c.topic, []).append(c)
        self._by_topic = by_topic
        image_topics = sorted(t for t, cs in by_topic.items() if cs[0].msgtype in IMAGE_TYPES)
        rig = self.bag_rig
        for i, cam in enumerate(rig.cameras):
            for key, topic, types in (
                ("image_topic", cam.image_topic, IMAGE_TYPES),
                ("camera_info_topic", cam.camera_info_topic, (CAMERA_INFO_TYPE,)),
            ):
                if topic not in by_topic:
                    listed = (
                        image_topics
                        if key == "image_topic"
                        else sorted(t for t, cs in by_topic.items() if cs[0].msgtype == CAMERA_INFO_TYPE)
                    )
                    raise BagError(
                        f"{self.path}: cameras[{i}].{key} {topic!r} ({cam.name}) is not in the bag; its "
                        f"{'image' if key == 'image_topic' else 'CameraInfo'} topics are {listed}"
                    )
                msgtype = by_topic[topic][0].msgtype
                if msgtype not in types:
                    raise BagError(
                        f"{self.path}: topic {topic!r} ({cam.name}) is a {msgtype}, expected {' or '.join(types)}"
                    )
            want = "sensor_msgs/msg/CompressedImage" if cam.encoding in COMPRESSED else "sensor_msgs/msg/Image"
            got = by_topic[cam.image_topic][0].msgtype
            if got != want:
                raise BagError(
                    f"{self.path}: topic {cam.image_topic!r} ({cam.name}) is a {got}, but the bag rig's encoding "
                    f"{cam.encoding!r} needs a {want}"
                )
        if rig.odometry_topic is not None:
            if rig.odometry_topic not in by_topic:
                raise BagError(f"{self.path}: odometry_topic {rig.odometry_topic!r} is not in the bag")
            if by_topic[rig.odometry_topic][0].msgtype != ODOMETRY_TYPE:
                raise BagError(f"{self.path}: topic {rig.odometry_topic!r} is not a {ODOMETRY_TYPE}")
        self.stats.anchors = sum(c.msgcount for c in by_topic[rig.anchor_topic])

    def _first_pass(self) -> None:
        rig = self.bag_rig
        info_topics = {c.camera_info_topic: i for i, c in enumerate(rig.cameras)}
        tf_topics = {rig.tf_static_topic: True}
        if rig.odometry_topic is None:
            tf_topics[rig.tf_topic] = False
        wanted = [
            c for t in (*info_topics, *tf_topics, rig.odometry_topic) if t in self._by_topic for c in self._by_topic[t]
        ]
        infos: dict[int, Any] = {}
        try:
            for conn, _t, raw in self._reader.messages(connections=wanted):
                if conn.topic in info_topics:  # the first CameraInfo of each camera
                    if info_topics[conn.topic] not in infos:
                        infos[info_topics[conn.topic]] = self._reader.deserialize(raw, conn.msgtype)
                    continue
                msg = self._reader.deserialize(raw, conn.msgtype)
                if conn.topic in tf_topics:
                    self.add_tf(msg, static=tf_topics[conn.topic])
                else:
                    self.add_odometry(msg)
        except TfError as exc:
            raise BagError(f"{self.path}: {exc}") from None
        except Exception as exc:  # noqa: BLE001 - a damaged bag: keep what was read
            self.stats.damaged = self.stats.damaged or f"{self.path}: {exc.__class__.__name__}: {str(exc)[:160]}"
        for i, cam in enumerate(rig.cameras):
            if i not in infos:
                raise BagError(f"{self.path}: no CameraInfo message on {cam.camera_info_topic!r} ({cam.name})")
            self.cameras.append(self._camera_model(i, infos[i]))

    def _check_images(self) -> None:
        """Decode the first image of each camera, so that an unsupported encoding or an image size
        that disagrees with CameraInfo is refused before any frame runs."""
        for i, cam in enumerate(self.bag_rig.cameras):
            try:
                first = next(iter(self._reader.messages(connections=self._by_topic[cam.image_topic])), None)
            except Exception:  # noqa: BLE001 - damage: pass 2 meets it and keeps what came before
                continue
            if first is not None:
                conn, _t, raw = first
                self._decode(i, self._reader.deserialize(raw, conn.msgtype), cam.image_topic)
        self.stats.undecodable = dict.fromkeys(self.bag_rig.names, 0)  # pass 2 counts them

    # -- pass 2: the images ----------------------------------------------------------------------

    def frames(
        self, max_frames: int | None = None, progress: bool = False, prefetch: int = 0, keep_compressed: bool = False
    ) -> Generator[BagFrame, None, None]:
        """The frames of the bag in anchor order (pass 2). Stops early, keeping what was read, at damage.

        prefetch: read and decode up to this many frames ahead on a background thread, while the
        caller runs the previous one (the same frames, in the same order; an error is raised here).
        keep_compressed: keep each frame's original compressed bytes (BagFrame.compressed; for a
        viewer), else those are None."""
        self._keep_compressed = keep_compressed
        frames = self._frames(max_frames, progress)
        return frames if prefetch <= 0 else _ahead(frames, prefetch)

    def _frames(self, max_frames: int | None, progress: bool) -> Generator[BagFrame, None, None]:
        rig = self.bag_rig
        topics = [c.image_topic for c in rig.cameras]
        topic_camera = {c.image_topic: c.name for c in rig.cameras}
        sync = FrameAssembler(rig.names, rig.anchor_camera, rig.max_stamp_diff_s, max_queue=1 << 30)
        self.stats.sync = sync.stats
        conns = [c for t in topics for c in self._by_topic[t]]
        bar = _bar(self.stats.anchors, progress)
        index = 0

        def drain() -> Iterator[BagFrame]:
            nonlocal index
            while len(sync):
                synced = sync.pop(timeout=0)
                if synced is None:
                    break
                bf = self._frame(index, synced, topics)
                index += 1
                if bar is not None:
                    bar.update(1)
                if bf is not None:
                    self.stats.frames += 1
                    yield bf

        try:
            try:
                clock = perf_counter()
                for conn, _t, raw in self._reader.messages(connections=conns):
                    msg = self._reader.deserialize(raw, conn.msgtype)
                    sync.push(topic_camera[conn.topic], _ns(msg.header.stamp), msg)
                    self.stats.seconds["read"] += perf_counter() - clock
                    yield from drain()
                    clock = perf_counter()
                    if max_frames is not None and self.stats.frames >= max_frames:
                        return
            except BagError:
                raise
            except Exception as exc:  # noqa: BLE001 - a damaged bag: keep what was read
                self.stats.damaged = self.stats.damaged or f"{self.path}: {exc.__class__.__name__}: {str(exc)[:160]}"
            sync.close()
            yield from drain()
        finally:
            if bar is not None:
                bar.close()


@dataclass
class _Channel:
    """The part of a rosbags Connection the reader uses."""

    id: int
    topic: str
    msgtype: str
    msgcount: int


class McapSalvage:
    """A damaged MCAP file (no summary, cut short, a bad chunk CRC) read record by record in file
    order with the `mcap` package, up to the damage; the few AnyReader members BagReader uses.
    Messages are CDR (rosbag2), deserialised with the ROS 2 typestore."""

    def __init__(self, path: Path, typestore: Any) -> None:
        self.path, self.typestore = path, typestore
        counts: dict[int, int] = {}
        channels: dict[int, tuple[str, str]] = {}
        try:
            for schema, channel, _message in self._iter():
                channels.setdefault(channel.id, (channel.topic, schema.name if schema is not None else ""))
                counts[channel.id] = counts.get(channel.id, 0) + 1
        except Exception:  # noqa: BLE001 - the damage: what came before it is what there is
            pass
        self.connections = [_Channel(i, t, m, counts.get(i, 0)) for i, (t, m) in channels.items()]

    def _iter(self) -> Iterator[Any]:
        try:
            from mcap.reader import NonSeekingReader
        except ImportError:
            raise MissingExtra(f"reading a damaged MCAP needs the mcap package: {EXTRA_HINT}") from None
        with open(self.path, "rb") as f:
            yield from NonSeekingReader(f, validate_crcs=True).iter_messages(log_time_order=False)

    def messages(self, connections: Iterable[Any] = ()) -> Iterator[tuple[Any, int, bytes]]:
        by_id = {c.id: c for c in connections}
        for _schema, channel, message in self._iter():
            if channel.id in by_id:
                yield by_id[channel.id], message.log_time, message.data

    def deserialize(self, raw: bytes, msgtype: str) -> Any:
        return self.typestore.deserialize_cdr(raw, msgtype)

    def close(self) -> None:
        pass


def _ahead(items: Iterator[T], depth: int) -> Generator[T, None, None]:
    """`items`, produced up to `depth` ahead on a daemon thread; its exception is raised in the consumer."""
    import queue
    import threading

    q: queue.Queue[tuple[str, Any]] = queue.Queue(maxsize=depth)
    done, stop = object(), threading.Event()

    def produce() -> None:
        try:
            for item in items:
                while not stop.is_set():
                    try:
                        q.put(("item", item), timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
            q.put(("end", done))
        except BaseException as exc:  # noqa: BLE001 - handed to the consumer
            q.put(("error", exc))

    worker = threading.Thread(target=produce, name="sparse4d-bag-prefetch", daemon=True)
    worker.start()
    try:
        while True:
            kind, value = q.get()
            if kind == "item":
                yield value
            elif kind == "error":
                raise value
            else:
                return
    finally:
        stop.set()
        worker.join(timeout=5)


def _bar(total: int, wanted: bool) -> Any:
    return progress_bar(total, "bag", wanted=wanted)
