"""sparse4d-bag: ROS recordings from nuScenes-layout datasets, for trying the bag path.

    sparse4d-bag from-nuscenes --data DIR --scene NAME --out scene.mcap [--storage mcap|sqlite3] [--ros1]

writes one scene as a bag, with no ROS install (the `bags` extra: rosbags):
- ``/<CAMERA>/image_rect_compressed``: sensor_msgs/CompressedImage, the original JPEG bytes, at each
  image's own stamp (``--raw``: sensor_msgs/Image bgr8 on ``/<CAMERA>/image_raw`` instead);
- ``/<CAMERA>/camera_info``: sensor_msgs/CameraInfo with each image (plumb_bob, zero distortion,
  unless ``--distort`` applies a radial distortion to the views and records it);
- ``/tf_static``: base_link -> each camera and -> LIDAR_TOP (calibrated_sensor);
- ``/tf``: map -> base_link, the ego pose at every camera stamp and the lidar stamp;
and the matching bag rig JSON beside it (``--bag-rig``, default OUT with .bag_rig.json), ready for
``sparse4d-run --bag OUT --bag-rig ... --model default``. The bag rig records the scene's sample
tokens at the anchor camera's stamps (its ``nuscenes`` part), so that run also writes the nuScenes
submissions, which ``sparse4d-eval --data DIR`` scores as a dataset run's.

OUT names the format: ``x.mcap`` a single MCAP file and ``x.db3`` a single sqlite3 file (rosbag2
storage files, which ros2 bag and rosbags open as they are), ``x.bag`` (or ``--ros1``) a ROS 1 bag,
any other name a rosbag2 folder (metadata.yaml) in ``--storage``. Both files are written whole or
not at all. Exit code 2 with one line for bad arguments.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from contextlib import closing
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from runtime.apps import UsageError, add_version_argument
from runtime.apps.cli import HelpFormatter, run_cli
from runtime.apps.resume import RECORD_KEY, Untrusted, differences, file_identity, input_identity, sha256_json
from runtime.apps.ros2 import add_bus_commands, bus_command
from runtime.geometry import wxyz_to_xyzw
from runtime.jsonio import read_json, write_json
from runtime.progress import progress_bar

PROG = "sparse4d-bag"
FIXED_FRAME = "map"
VEHICLE_FRAME = "base_link"
MODEL_FRAME = "LIDAR_TOP"
DEFAULT_MAX_STAMP_DIFF = 0.1  # s: nuScenes cameras fire within 0.05 s of the lidar; keyframes are 0.5 s apart


def image_topic(camera: str, raw: bool) -> str:
    return f"/{camera}/image_raw" if raw else f"/{camera}/image_rect_compressed"


def info_topic(camera: str) -> str:
    return f"/{camera}/camera_info"


def distortion_maps(k: np.ndarray, d: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """remap() maps that turn a pinhole image (K) into the image a plumb_bob camera (K, D) takes:
    each distorted pixel samples the pinhole pixel its ray hits."""
    import cv2

    h, w = size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pts = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    ideal = cv2.undistortPoints(pts, k, d, P=k).reshape(h, w, 2).astype(np.float32)
    return ideal[..., 0].copy(), ideal[..., 1].copy()


class _Messages:
    """Builds the messages of one typestore (ROS 1 or ROS 2 field names)."""

    def __init__(self, typestore, ros1: bool):
        self.ts, self.ros1 = typestore, ros1
        t = typestore.types
        self.Time, self.Header = t["builtin_interfaces/msg/Time"], t["std_msgs/msg/Header"]
        self.types = t

    def time(self, ns: int):
        return self.Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)

    def header(self, ns: int, frame_id: str):
        if self.ros1:
            return self.Header(seq=0, stamp=self.time(ns), frame_id=frame_id)
        return self.Header(stamp=self.time(ns), frame_id=frame_id)

    def compressed(self, ns, frame_id, data: bytes):
        return self.types["sensor_msgs/msg/CompressedImage"](
            header=self.header(ns, frame_id), format="jpeg", data=np.frombuffer(data, np.uint8)
        )

    def image(self, ns, frame_id, bgr: np.ndarray):
        h, w = bgr.shape[:2]
        return self.types["sensor_msgs/msg/Image"](
            header=self.header(ns, frame_id),
            height=h,
            width=w,
            encoding="bgr8",
            is_bigendian=0,
            step=3 * w,
            data=np.ascontiguousarray(bgr).reshape(-1),
        )

    def camera_info(self, ns, frame_id, size, k: np.ndarray, d: np.ndarray):
        p = np.zeros((3, 4))
        p[:, :3] = k
        roi = self.types["sensor_msgs/msg/RegionOfInterest"](
            x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
        )
        fields = {"D": d, "K": k.ravel(), "R": np.eye(3).ravel(), "P": p.ravel()}
        if not self.ros1:
            fields = {key.lower(): v for key, v in fields.items()}
        return self.types["sensor_msgs/msg/CameraInfo"](
            header=self.header(ns, frame_id),
            height=int(size[0]),
            width=int(size[1]),
            distortion_model="plumb_bob",
            binning_x=0,
            binning_y=0,
            roi=roi,
            **{key: np.asarray(v, dtype=np.float64) for key, v in fields.items()},
        )

    def tf(self, items):
        """TFMessage of (stamp_ns, parent, child, rotation (w, x, y, z), translation) items."""
        t = self.types
        out = []
        for ns, parent, child, q, tr in items:
            x, y, z, w = (float(v) for v in wxyz_to_xyzw(q))
            out.append(
                t["geometry_msgs/msg/TransformStamped"](
                    header=self.header(ns, parent),
                    child_frame_id=child,
                    transform=t["geometry_msgs/msg/Transform"](
                        translation=t["geometry_msgs/msg/Vector3"](x=float(tr[0]), y=float(tr[1]), z=float(tr[2])),
                        rotation=t["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w),
                    ),
                )
            )
        return t["tf2_msgs/msg/TFMessage"](transforms=out)

    def serialize(self, msg, msgtype: str) -> bytes:
        data = self.ts.serialize_ros1(msg, msgtype) if self.ros1 else self.ts.serialize_cdr(msg, msgtype)
        return bytes(data)


def from_nuscenes(
    data,
    scene: str,
    out,
    *,
    storage: str = "mcap",
    ros1: bool = False,
    raw: bool = False,
    distort: tuple[float, ...] | None = None,
    bag_rig_path=None,
    max_stamp_diff: float = DEFAULT_MAX_STAMP_DIFF,
    version: str | None = None,
    progress: bool = False,
) -> tuple[Path, Path]:
    """Write scene `scene` of the nuScenes-layout dataset at `data` as a bag at `out` and its bag rig
    JSON (module docstring); returns (bag path, bag rig path). Both appear only when complete."""
    import cv2

    try:
        from rosbags.rosbag1 import Writer as Writer1
        from rosbags.rosbag2 import StoragePlugin
        from rosbags.rosbag2 import Writer as Writer2
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise UsageError("writing bags needs the bags extra: pip install 'sparse4d-edge[bags]'") from None
    from runtime.bag_rig import BagCamera, BagRig, SceneSamples
    from runtime.dataset import LIDAR_CHANNEL, NuScenesDataset

    out = Path(out)
    ros1 = ros1 or out.suffix == ".bag"
    if ros1 and out.suffix != ".bag":
        raise UsageError(f"--out: a ROS 1 bag is one .bag file, got {out}")
    if out.suffix == ".db3":
        storage = "sqlite3"
    if out.suffix == ".mcap" and storage != "mcap":
        raise UsageError(f"--out: {out} names an MCAP file, but --storage is {storage}")
    if out.exists():
        raise UsageError(f"--out: {out} exists already (a bag is never overwritten)")
    bag_rig_path = Path(bag_rig_path) if bag_rig_path is not None else out.with_name(out.stem + ".bag_rig.json")
    if distort is not None and len(distort) != 5:
        raise UsageError(f"--distort: expected 5 plumb_bob coefficients k1,k2,p1,p2,k3, got {len(distort)}")
    dataset = NuScenesDataset(data, version=version)
    rec = dataset.scene_named(scene)
    cams = list(dataset.camera_channels)
    typestore = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if "tf2_msgs/msg/TFMessage" not in typestore.types:  # ROS 1's base store lacks geometry2's message
        from rosbags.typesys import get_types_from_msg

        typestore.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    m = _Messages(typestore, ros1)
    d = np.zeros(5) if distort is None else np.asarray(distort, dtype=np.float64)

    out.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        writer: Writer1 | Writer2
        if ros1:
            bag_path = work / "bag.bag"
            writer = Writer1(bag_path)
        else:
            bag_path = work / "bag"
            plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
            writer = Writer2(bag_path, version=9, storage_plugin=plugin)
        image_type = "sensor_msgs/msg/Image" if raw else "sensor_msgs/msg/CompressedImage"
        with writer:
            conn = {}

            def add(topic, msgtype):
                conn[topic] = writer.add_connection(topic, msgtype, typestore=typestore)

            add("/tf_static", "tf2_msgs/msg/TFMessage")
            add("/tf", "tf2_msgs/msg/TFMessage")
            for ch in cams:
                add(image_topic(ch, raw), image_type)
                add(info_topic(ch), "sensor_msgs/msg/CameraInfo")
            maps: dict[str, tuple[np.ndarray, np.ndarray]] = {}
            bar = progress_bar(len(rec.sample_tokens), f"{PROG} {rec.name}", wanted=bool(progress))
            anchor_stamps: list[tuple[str, int]] = []  # (sample token, anchor image stamp ns): the bag rig's nuscenes
            for f, token in enumerate(rec.sample_tokens):
                lidar_sd, lidar_cal, lidar_pose = dataset.sensor_records(token, LIDAR_CHANNEL)
                lidar_ns = int(lidar_sd["timestamp"]) * 1000
                batch = []  # (log time ns, topic, message, type)
                if f == 0:
                    static = [(lidar_ns, VEHICLE_FRAME, LIDAR_CHANNEL, lidar_cal["rotation"], lidar_cal["translation"])]
                    for ch in cams:
                        _, cal, _ = dataset.sensor_records(token, ch)
                        static.append((lidar_ns, VEHICLE_FRAME, ch, cal["rotation"], cal["translation"]))
                    batch.append((lidar_ns, "/tf_static", m.tf(static), "tf2_msgs/msg/TFMessage"))
                poses = {lidar_ns: lidar_pose}
                for ch in cams:
                    sd, cal, pose = dataset.sensor_records(token, ch)
                    ns = int(sd["timestamp"]) * 1000
                    poses[ns] = pose
                    if ch == cams[0]:
                        anchor_stamps.append((token, ns))
                    k = np.asarray(cal["camera_intrinsic"], dtype=np.float64)
                    size = (int(sd["height"]), int(sd["width"]))
                    path = dataset.dataroot / sd["filename"]
                    if raw or distort is not None:
                        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
                        if image is None:
                            raise UsageError(f"{path}: cannot read the image of sample_data {sd['token']!r}")
                        if distort is not None:
                            if ch not in maps:
                                maps[ch] = distortion_maps(k, d, size)
                            image = cv2.remap(image, maps[ch][0], maps[ch][1], cv2.INTER_LINEAR)
                        if raw:
                            msg = m.image(ns, ch, image)
                        else:
                            ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 95])
                            msg = m.compressed(ns, ch, buf.tobytes())
                    else:
                        msg = m.compressed(ns, ch, path.read_bytes())
                    batch.append((ns, image_topic(ch, raw), msg, image_type))
                    batch.append((ns, info_topic(ch), m.camera_info(ns, ch, size, k, d), "sensor_msgs/msg/CameraInfo"))
                for ns, pose in sorted(poses.items()):
                    tf = m.tf([(ns, FIXED_FRAME, VEHICLE_FRAME, pose["rotation"], pose["translation"])])
                    batch.append((ns, "/tf", tf, "tf2_msgs/msg/TFMessage"))
                # log time order; at one stamp the pose and the CameraInfo come before the image
                order = {"/tf_static": 0, "/tf": 1}
                batch.sort(key=lambda b: (b[0], order.get(b[1], 3 if "image" in b[1] else 2)))
                for ns, topic, msg, msgtype in batch:
                    writer.write(conn[topic], ns, m.serialize(msg, msgtype))
                if bar is not None:
                    bar.update(1)
            if bar is not None:
                bar.close()
        if not ros1 and out.suffix in (".mcap", ".db3"):
            files = [p for p in bag_path.iterdir() if p.suffix == out.suffix]
            if len(files) != 1:
                raise RuntimeError(f"expected one storage file in {bag_path}, got {[p.name for p in files]}")
            bag_path = files[0]
        bag_rig = BagRig(
            cameras=[BagCamera(ch, image_topic(ch, raw), "bgr8" if raw else "jpeg", info_topic(ch)) for ch in cams],
            anchor_camera=cams[0],
            max_stamp_diff_s=max_stamp_diff,
            fixed_frame=FIXED_FRAME,
            vehicle_frame=VEHICLE_FRAME,
            model_frame=MODEL_FRAME,
            nuscenes=SceneSamples(rec.name, anchor_stamps),
        )
        bag_rig.to_json(bag_rig_path)
        bag_path.rename(out)
    except BaseException:
        if bag_rig_path.exists() and not out.exists():
            bag_rig_path.unlink()
        raise
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return out, bag_rig_path


# -- sparse4d-run --bag: a recording through runtime.Session -------------------------------------

TRACKS_FILE = "tracks.jsonl"
BAG_SUMMARY_FILE = "summary.json"
TRACK_FORMAT = "sparse4d-edge/track-frame"


def _rows(a) -> list:
    return np.asarray(a, dtype=np.float64).tolist()


def track_line(bf, result, camera_names: list[str], counts: dict) -> dict:
    """One line of tracks.jsonl: the frame's stamp, its boxes in the model, ego and global frames
    ([N, 10] x, y, z, w, l, h, yaw, vx, vy, vz), labels, scores and track ids, which cameras were
    present (their image stamps in ns, null when missing) and the running counts of what was dropped."""
    return {
        "format": TRACK_FORMAT,
        "frame": bf.index,
        "stamp_ns": bf.stamp_ns,
        "stamp": result.timestamp,
        "cameras": dict(zip(camera_names, bf.camera_stamps_ns)),
        "first_frame": bool(result.first_frame),
        "boxes": _rows(result.boxes),
        "boxes_ego": None if result.boxes_ego is None else _rows(result.boxes_ego),
        "boxes_global": _rows(result.boxes_global),
        "labels": result.names,
        "label_ids": np.asarray(result.labels, np.int64).tolist(),
        "scores": _rows(result.scores),
        "cls_scores": _rows(result.cls_scores),
        "track_ids": np.asarray(result.track_ids, np.int64).tolist(),
        "lidar2ego": None if result.lidar2ego is None else _rows(result.lidar2ego),
        "ego2global": _rows(bf.frame.ego2global),
        "drops": dict(counts),
    }


@dataclass
class BagRun:
    """What run_bag did: frames run, the reader's counts (BagStats.to_json), the seconds opening the
    bag (pass 1: CameraInfo, tf, the first image of each camera), per-frame seconds (read: reading,
    decoding, synchronisation, undistortion and poses; step: Session.step), the bank resets from
    stamps that went backwards, and the boxes written."""

    bag: str
    open_s: float = 0.0
    frames: int = 0
    stats: dict = field(default_factory=dict)
    read_s: list[float] = field(default_factory=list)
    step_s: list[float] = field(default_factory=list)
    resets: int = 0
    boxes: int = 0
    submissions: dict | None = None  # write_submissions' counts (None: the bag rig records no sample tokens)

    def to_json(self) -> dict:
        n = self.frames
        read, step = sum(self.read_s), sum(self.step_s)
        return {
            "bag": self.bag,
            "frames": n,
            "boxes": self.boxes,
            "resets": self.resets,
            "submissions": self.submissions,
            "open_s": self.open_s,
            **self.stats,
            "fps_end_to_end": n / (read + step) if n and read + step > 0 else None,
            "fps_session_step": n / step if n and step > 0 else None,
            "read_ms_mean": 1000 * read / n if n else None,
            "step_ms_mean": 1000 * step / n if n else None,
        }


def bag_samples(tracks_path, scene) -> tuple[dict, int]:
    """The nuScenes samples of a tracks.jsonl: each line whose stamp_ns is a keyframe's anchor stamp in
    `scene` (runtime.bag.SceneSamples, the bag rig's nuscenes part), under its sample token, in frame
    order -> ({token: runtime.nuscenes_io.Sample}, the number of lines that are no keyframe)."""
    import json

    from runtime.nuscenes_io import FrameDetections, Sample

    token_at = scene.token_at()
    samples, other = {}, 0
    with open(tracks_path) as f:
        for line in f:
            t = json.loads(line)
            token = token_at.get(t["stamp_ns"])
            if token is None:
                other += 1
                continue
            res = FrameDetections(
                boxes=np.asarray(t["boxes"], np.float64).reshape(-1, 10),
                scores=np.asarray(t["scores"], np.float64),
                cls_scores=np.asarray(t["cls_scores"], np.float64),
                labels=np.asarray(t["label_ids"], np.int64),
                track_ids=np.asarray(t["track_ids"], np.int64),
            )
            samples[token] = Sample(res, np.asarray(t["lidar2ego"]), np.asarray(t["ego2global"]))
    return samples, other


def write_submissions(out_dir, tracks_path, bag_rig) -> dict | None:
    """OUT/results_nusc.json and OUT/tracking_nusc.json (the names and writers of a dataset run,
    atomic) of the keyframes among the frames of tracks_path (bag_samples) -> {"scene", "samples"
    (written), "keyframes" (of the scene), "other_frames", "boxes"}. None, and nothing written, when
    the bag rig records no sample tokens (no nuscenes part); nothing written when no frame is a keyframe."""
    from runtime.apps.scenes import DETECTION_FILE, TRACKING_FILE
    from runtime.nuscenes_io import write_detection_json, write_tracking_json

    scene = bag_rig.nuscenes
    if scene is None:
        return None
    samples, other = bag_samples(tracks_path, scene)
    counts = {
        "scene": scene.scene,
        "samples": len(samples),
        "keyframes": len(scene.samples),
        "other_frames": other,
        "boxes": sum(len(s.results.scores) for s in samples.values()),
    }
    if samples:
        write_detection_json(Path(out_dir) / DETECTION_FILE, samples)
        write_tracking_json(Path(out_dir) / TRACKING_FILE, samples)
    return counts


BAG_TF_TOPIC = "/sparse4d/tf"  # the model frame's transform beside the bag's own /tf (docs/viewers.md)


def viewer_names(reader):
    """runtime.viz.ChannelNames that line up with the recording: its tf frame ids, the default
    detection and annotation topics (/<CAM>/annotations, as docs/viewers.md lists them). The images,
    their calibrations and the transforms the bag already has are not written again (open the bag and
    the MCAP together in Foxglove); only the model frame's transform is, on BAG_TF_TOPIC, when the bag
    rig gives lidar2ego instead of a tf frame (else that topic is not written at all)."""
    from runtime.viz import ChannelNames

    rig = reader.bag_rig
    return ChannelNames(
        fixed_frame=rig.fixed_frame,
        vehicle_frame=rig.vehicle_frame,
        model_frame=rig.model_frame,
        camera_frames={c.name: m.frame_id for c, m in zip(rig.cameras, reader.cameras)},
        image_topics=dict.fromkeys(rig.names),
        calibration_topics=dict.fromkeys(rig.names),
        tf_topic=None if rig.lidar2ego is None else BAG_TF_TOPIC,
        tf_parts=() if rig.lidar2ego is None else ("model",),
    )


def bag_view(bf, result, reader):
    """The runtime.viz.ViewFrame of one frame of a recording: the anchor's stamp, each camera's own
    stamp and projection, the original compressed bytes."""
    from runtime.viz import ViewFrame

    return ViewFrame(
        stamp_ns=bf.stamp_ns,
        result=result,
        rig=reader.rig,
        lidar2img=bf.frame.lidar2img,
        ego2global=bf.frame.ego2global,
        lidar2ego=reader.lidar2ego,
        images=bf.frame.images,
        # the original bytes where they are the image the network saw (not reduced, not undistorted)
        jpeg=[
            b if cam.encoding == "jpeg" and reader.reduce == 1 and model.maps is None else None
            for b, cam, model in zip(bf.compressed, reader.bag_rig.cameras, reader.cameras)
        ],
        camera_stamps_ns=bf.camera_stamps_ns,
        scene=reader.path.name,
    )


class BagSet:
    """The recordings of one `sparse4d-run --bag` as units of work of runtime.apps.resume: their names
    (file or folder name without the suffix, unique), paths, the bag rig, and where each one's output goes
    (OUT itself for a single bag, OUT/<name>/ for several). A bag's completion record is the
    `completion` key of its summary.json, written after its tracks.jsonl (write_summary)."""

    noun = "bag"

    def __init__(self, bag_rig_path, paths, single: bool, decode_reduce: int = 1):
        from runtime.bag import bag_paths
        from runtime.bag_rig import BagRig

        self.decode_reduce = decode_reduce
        self.bag_rig_path = Path(bag_rig_path).resolve()
        self.bag_rig = BagRig.from_json(bag_rig_path)
        self.single = single
        self.paths: dict[str, str] = {}
        for p in paths:
            path = bag_paths(p)[0].resolve()
            name = path.name.removesuffix(path.suffix) if path.suffix else path.name
            if name in self.paths:
                raise UsageError(
                    f"--bag: {self.paths[name]} and {path} share the name {name!r}; each writes OUT/{name}/"
                )
            self.paths[name] = str(path)
        self.names = list(self.paths)
        # what shapes every bag's output besides the run's settings
        self.settings = {"decode_reduce": decode_reduce, "bag_rig_sha256": sha256_json(self.bag_rig.to_dict())}

    def out_of(self, out_dir, name: str) -> Path:
        return Path(out_dir) if self.single else Path(out_dir) / name

    def label(self, name: str) -> str:
        return self.paths[name]

    def identity(self, name: str) -> dict:
        """The bag as its completion record names it (runtime.apps.resume.input_identity)."""
        return input_identity(self.paths[name])

    def stored(self, out_dir: Path, name: str) -> dict | None:
        """The completion record of the bag's result in OUT; None when there is none; Untrusted when it
        is not whole (no summary.json, no record, tracks.jsonl missing or not the file it names)."""
        out = self.out_of(out_dir, name)
        tracks, summary_path = out / TRACKS_FILE, out / BAG_SUMMARY_FILE
        if not tracks.exists() and not summary_path.exists():
            return None
        try:
            summary = read_json(summary_path, strict=False)
        except (OSError, ValueError) as e:
            raise Untrusted(f"its result is incomplete ({summary_path} is not readable: {e})") from None
        record = summary.get(RECORD_KEY) if isinstance(summary, dict) else None
        if not isinstance(record, dict):
            raise Untrusted(f"its result {summary_path} has no completion record (written by an older version)")
        if not tracks.is_file():
            raise Untrusted(f"its result is incomplete ({tracks} is missing)")
        changes = differences(record.get("tracks"), file_identity(tracks, mtime=False))
        if changes:
            raise Untrusted(f"its result is damaged ({tracks} is not the file its run wrote: {', '.join(changes)})")
        return record

    def write_summary(self, out_dir, name: str, summary: dict, record: dict) -> None:
        """Write the bag's summary.json with its completion record (`record`, plus the identity of its
        tracks.jsonl, which must be in place): the last file of a bag's result."""
        out = self.out_of(out_dir, name)
        record = {**record, "tracks": file_identity(out / TRACKS_FILE, mtime=False)}
        write_json(out / BAG_SUMMARY_FILE, {**summary, RECORD_KEY: record})

    def results(self, out_dir: Path, names: list[str]) -> list[Path]:
        """What to delete to start the bags `names` over: OUT/tracks.jsonl and OUT/summary.json of a single
        bag, the OUT/<name> folders of several."""
        if self.single:
            return [p for p in (Path(out_dir) / TRACKS_FILE, Path(out_dir) / BAG_SUMMARY_FILE) if p.exists()]
        return [self.out_of(out_dir, n) for n in names]

    def temporaries(self, out_dir: Path) -> list[Path]:
        """The temporary files a killed run left in the bags' folders."""
        folders = {self.out_of(out_dir, n) for n in self.names}
        return [p for f in folders if f.is_dir() for p in f.glob(".*.tmp*")]

    def run_record(self, plan) -> dict:
        """What OUT/run.json says of the input: the bags of the run (name and identity) and the bag rig."""
        return {"bags": [{"name": n, **plan.inputs[n]} for n in plan.names], "bag_rig": str(self.bag_rig_path)}

    def anchors(self, name: str) -> int:
        """Anchor-camera messages in the bag, from its metadata (the frames to expect)."""
        from runtime.bag import anchor_count

        return anchor_count(self.paths[name], self.bag_rig)


def run_bag(
    engine,
    bag_path,
    bag_rig,
    out_dir,
    tracking: str = "paper",
    on_frame=None,
    progress=False,
    viewers=(),
    on_open=None,
    decode_reduce: int = 1,
    prefetch: int = 0,
    environment: dict | None = None,
):
    """Run one recording through a fresh runtime.Session and write OUT/tracks.jsonl (one line per
    frame, see track_line) and OUT/summary.json, and, when the bag rig records the scene's sample
    tokens, the nuScenes submissions (write_submissions, before tracks.jsonl); returns the BagRun.

    bag_rig: a runtime.bag.BagRig; prefetch: frames read and decoded ahead on a thread (0: none);
    environment: runtime.environment.run_environment's record, kept in the summary (sparse4d-report);
    on_frame(i, seconds) after each frame; on_open(reader) once the bag
    opened and passed its checks, before anything is written (sparse4d-run writes OUT/run.json there);
    viewers: runtime.viz.Recorders (or empty), given the bag's own topics and frame ids (viewer_names) and
    each frame (bag_view). The tracks file
    appears whole: it is written beside OUT and renamed at the end, also when the bag ends in
    damage (the frames read before it are kept; the summary names the file). A configuration error
    (a missing topic, a broken tf chain, ...) raises runtime.bag.BagError before anything is written.
    """
    import time
    import warnings

    import runtime
    from runtime.bag import BagReader

    out_dir = Path(out_dir)
    run = BagRun(bag=str(bag_path))
    t_open = time.perf_counter()
    with BagReader(bag_path, bag_rig, input_size=engine.image_size, decode_reduce=decode_reduce) as reader:
        run.open_s = time.perf_counter() - t_open
        session = runtime.Session(engine, rig=reader.rig, bank=runtime.InstanceBankConfig(tracking=tracking))
        if on_open is not None:
            on_open(reader)
        if viewers:
            viewers.use_names(viewer_names(reader))
        out_dir.mkdir(parents=True, exist_ok=True)
        tmp = out_dir / f".{TRACKS_FILE}.tmp"
        last_stamp = None
        frames = reader.frames(progress=progress, prefetch=prefetch)
        with closing(frames), open(tmp, "w") as f:
            try:
                while True:
                    t0 = time.perf_counter()
                    bf = next(frames, None)
                    t1 = time.perf_counter()
                    if bf is None:
                        break
                    if last_stamp is not None and bf.stamp_ns <= last_stamp:
                        run.resets += 1  # the Session resets its bank (and would warn)
                    last_stamp = bf.stamp_ns
                    with warnings.catch_warnings():
                        warnings.filterwarnings("ignore", "timestamp .* is not after", RuntimeWarning)
                        result = session.step(bf.frame)
                    t2 = time.perf_counter()
                    sync = reader.stats.sync
                    counts = {
                        "skipped_no_pose": len(reader.stats.skipped_no_pose),
                        "dropped": sync.dropped,
                        "missing_cameras": sum(sync.missing.values()),
                        "resets": run.resets,
                    }
                    f.write(json.dumps(track_line(bf, result, reader.bag_rig.names, counts)) + "\n")
                    if viewers:
                        viewers.add(bag_view(bf, result, reader))
                    run.frames += 1
                    run.boxes += len(result)
                    run.read_s.append(t1 - t0)
                    run.step_s.append(t2 - t1)
                    if on_frame is not None:
                        on_frame(run.frames - 1, t2 - t0)
            except BaseException:
                f.close()
                tmp.unlink(missing_ok=True)
                raise
        run.submissions = write_submissions(out_dir, tmp, reader.bag_rig)  # before tracks.jsonl marks it done
        tmp.replace(out_dir / TRACKS_FILE)
        run.stats = reader.stats.to_json()
    summary = run.to_json() if environment is None else {**run.to_json(), "environment": environment}
    write_json(out_dir / BAG_SUMMARY_FILE, summary)
    return run


def _floats(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description="ROS recordings for the bag path (sparse4d-run --bag).")
    add_version_argument(p)
    sub = p.add_subparsers(dest="command", required=True)
    f = sub.add_parser(
        "from-nuscenes",
        help="write one scene of a nuScenes-layout dataset as a bag, and its bag rig JSON",
        description=__doc__.split("\n\n")[1] if __doc__ else None,
        formatter_class=HelpFormatter,
    )
    f.add_argument("--data", required=True, help="dataset root (DIR/<version>/*.json, DIR/samples/...)")
    f.add_argument("--table-version", default=None, help="table folder (default: the single v1.0-*)")
    f.add_argument("--scene", required=True, help="scene name (e.g. synth-0006 or scene-0103)")
    f.add_argument("--out", required=True, help="x.mcap, x.db3, x.bag, or a rosbag2 folder name")
    f.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap", help="rosbag2 storage of a folder")
    f.add_argument("--ros1", action="store_true", help="a ROS 1 bag (OUT must end in .bag)")
    f.add_argument("--raw", action="store_true", help="sensor_msgs/Image bgr8 instead of the JPEG bytes")
    f.add_argument(
        "--distort",
        type=_floats,
        default=None,
        metavar="K1,K2,P1,P2,K3",
        help="apply this plumb_bob distortion to the views and record it in CameraInfo",
    )
    f.add_argument("--bag-rig", default=None, help="where the bag rig JSON goes (default: beside OUT)")
    f.add_argument(
        "--max-stamp-diff", type=float, default=DEFAULT_MAX_STAMP_DIFF, help="the bag rig's max_stamp_diff_s"
    )
    f.add_argument("--no-bar", action="store_true", help="no progress bar")
    add_bus_commands(sub)
    return p


def _main(args) -> int:
    if args.command in ("play", "record"):
        return bus_command(args)
    bag, rig = from_nuscenes(
        args.data,
        args.scene,
        args.out,
        storage=args.storage,
        ros1=args.ros1,
        raw=args.raw,
        distort=args.distort,
        bag_rig_path=args.bag_rig,
        max_stamp_diff=args.max_stamp_diff,
        version=args.table_version,
        progress=not args.no_bar,
    )
    print(f"[{PROG}] wrote {bag} and {rig}")
    return 0


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return run_cli(PROG, lambda: _main(args), extra=("ros2", PROG))


if __name__ == "__main__":
    sys.exit(main())
