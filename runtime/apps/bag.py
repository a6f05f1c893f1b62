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
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

from runtime.apps import UsageError, add_version_argument
from runtime.apps.cli import HelpFormatter, run_cli
from runtime.apps.ros2 import add_bus_commands, bus_command
from runtime.geometry import wxyz_to_xyzw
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
    from runtime.dataset import NuScenesDataset

    ros1 = ros1 or Path(out).suffix == ".bag"
    typestore = _typestore(ros1)  # first: without the bags extra, nothing else is checked
    out, ros1, storage = _check_out(Path(out), ros1, storage)
    bag_rig_path = Path(bag_rig_path) if bag_rig_path is not None else out.with_name(out.stem + ".bag_rig.json")
    if distort is not None and len(distort) != 5:
        raise UsageError(f"--distort: expected 5 plumb_bob coefficients k1,k2,p1,p2,k3, got {len(distort)}")
    dataset = NuScenesDataset(data, version=version)
    rec = dataset.scene_named(scene)
    cams = list(dataset.camera_channels)
    images = _ImageSource(raw, distort)
    out.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        bag_path, anchor_stamps = _write_messages(work, typestore, dataset, rec, cams, images, ros1, storage, progress)
        if not ros1 and out.suffix in (".mcap", ".db3"):
            files = [p for p in bag_path.iterdir() if p.suffix == out.suffix]
            if len(files) != 1:
                raise RuntimeError(f"expected one storage file in {bag_path}, got {[p.name for p in files]}")
            bag_path = files[0]
        _bag_rig(cams, raw, max_stamp_diff, rec.name, anchor_stamps).to_json(bag_rig_path)
        bag_path.rename(out)
    except BaseException:
        if bag_rig_path.exists() and not out.exists():
            bag_rig_path.unlink()
        raise
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return out, bag_rig_path


def _check_out(out: Path, ros1: bool, storage: str) -> tuple[Path, bool, str]:
    """--out's suffix decides the format: (out, ros1, storage); UsageError on a contradiction."""
    ros1 = ros1 or out.suffix == ".bag"
    if ros1 and out.suffix != ".bag":
        raise UsageError(f"--out: a ROS 1 bag is one .bag file, got {out}")
    if out.suffix == ".db3":
        storage = "sqlite3"
    if out.suffix == ".mcap" and storage != "mcap":
        raise UsageError(f"--out: {out} names an MCAP file, but --storage is {storage}")
    if out.exists():
        raise UsageError(f"--out: {out} exists already (a bag is never overwritten)")
    return out, ros1, storage


class _ImageSource:
    """The image message of one camera sample: the JPEG file as it is, or decoded, distorted
    (--distort) and re-encoded (JPEG quality 95) or sent raw (--raw)."""

    def __init__(self, raw: bool, distort: tuple[float, ...] | None):
        self.raw = raw
        self.distort = distort
        self.d = np.zeros(5) if distort is None else np.asarray(distort, dtype=np.float64)
        self.maps: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    def message(self, m: _Messages, ns: int, ch: str, path: Path, k: np.ndarray, size, token: str):
        import cv2

        if not (self.raw or self.distort is not None):
            return m.compressed(ns, ch, path.read_bytes())
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise UsageError(f"{path}: cannot read the image of sample_data {token!r}")
        if self.distort is not None:
            if ch not in self.maps:
                self.maps[ch] = distortion_maps(k, self.d, size)
            image = cv2.remap(image, self.maps[ch][0], self.maps[ch][1], cv2.INTER_LINEAR)
        if self.raw:
            return m.image(ns, ch, image)
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 95])
        return m.compressed(ns, ch, buf.tobytes())


def _typestore(ros1: bool):
    """rosbags' type store of ROS 1 Noetic or ROS 2 Humble, with tf2_msgs/TFMessage registered."""
    try:
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise UsageError("writing bags needs the bags extra: pip install 'sparse4d-edge[bags]'") from None
    typestore = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if "tf2_msgs/msg/TFMessage" not in typestore.types:  # ROS 1's base store lacks geometry2's message
        from rosbags.typesys import get_types_from_msg

        typestore.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    return typestore


def _open_writer(work: Path, ros1: bool, storage: str):
    """(writer, bag path) of a new bag in the scratch folder `work`."""
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Writer2

    if ros1:
        return Writer1(work / "bag.bag"), work / "bag.bag"
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    return Writer2(work / "bag", version=9, storage_plugin=plugin), work / "bag"


def _write_messages(work, typestore, dataset, rec, cams, images: _ImageSource, ros1, storage, progress):
    """Every keyframe of the scene as messages, in log-time order -> (bag path, anchor stamps:
    [(sample token, anchor image stamp ns)], the bag rig's nuScenes record)."""
    m = _Messages(typestore, ros1)
    writer, bag_path = _open_writer(work, ros1, storage)
    image_type = "sensor_msgs/msg/Image" if images.raw else "sensor_msgs/msg/CompressedImage"
    anchor_stamps: list[tuple[str, int]] = []
    with writer:
        conn = {"/tf_static": writer.add_connection("/tf_static", "tf2_msgs/msg/TFMessage", typestore=typestore)}
        conn["/tf"] = writer.add_connection("/tf", "tf2_msgs/msg/TFMessage", typestore=typestore)
        for ch in cams:
            conn[image_topic(ch, images.raw)] = writer.add_connection(
                image_topic(ch, images.raw), image_type, typestore=typestore
            )
            conn[info_topic(ch)] = writer.add_connection(
                info_topic(ch), "sensor_msgs/msg/CameraInfo", typestore=typestore
            )
        bar = progress_bar(len(rec.sample_tokens), f"{PROG} {rec.name}", wanted=bool(progress))
        for f, token in enumerate(rec.sample_tokens):
            batch, anchor_ns = _keyframe_messages(dataset, token, cams, m, images, image_type, first=f == 0)
            anchor_stamps.append((token, anchor_ns))
            for ns, topic, msg, msgtype in batch:
                writer.write(conn[topic], ns, m.serialize(msg, msgtype))
            if bar is not None:
                bar.update(1)
        if bar is not None:
            bar.close()
    return bag_path, anchor_stamps


def _keyframe_messages(dataset, token, cams, m: _Messages, images: _ImageSource, image_type, first: bool):
    """One keyframe's messages [(log time ns, topic, message, type)] in log-time order (at one
    stamp the pose and the CameraInfo come before the image), and its anchor camera's stamp (ns).
    The first keyframe also carries /tf_static (the lidar and the cameras on the vehicle)."""
    from runtime.dataset import LIDAR_CHANNEL

    lidar_sd, lidar_cal, lidar_pose = dataset.sensor_records(token, LIDAR_CHANNEL)
    lidar_ns = int(lidar_sd["timestamp"]) * 1000
    batch = []
    if first:
        static = [(lidar_ns, VEHICLE_FRAME, LIDAR_CHANNEL, lidar_cal["rotation"], lidar_cal["translation"])]
        for ch in cams:
            _, cal, _ = dataset.sensor_records(token, ch)
            static.append((lidar_ns, VEHICLE_FRAME, ch, cal["rotation"], cal["translation"]))
        batch.append((lidar_ns, "/tf_static", m.tf(static), "tf2_msgs/msg/TFMessage"))
    poses = {lidar_ns: lidar_pose}
    anchor_ns = -1
    for ch in cams:
        sd, cal, pose = dataset.sensor_records(token, ch)
        ns = int(sd["timestamp"]) * 1000
        poses[ns] = pose
        if ch == cams[0]:
            anchor_ns = ns
        k = np.asarray(cal["camera_intrinsic"], dtype=np.float64)
        size = (int(sd["height"]), int(sd["width"]))
        msg = images.message(m, ns, ch, dataset.dataroot / sd["filename"], k, size, sd["token"])
        batch.append((ns, image_topic(ch, images.raw), msg, image_type))
        batch.append((ns, info_topic(ch), m.camera_info(ns, ch, size, k, images.d), "sensor_msgs/msg/CameraInfo"))
    for ns, pose in sorted(poses.items()):
        tf = m.tf([(ns, FIXED_FRAME, VEHICLE_FRAME, pose["rotation"], pose["translation"])])
        batch.append((ns, "/tf", tf, "tf2_msgs/msg/TFMessage"))
    order = {"/tf_static": 0, "/tf": 1}
    batch.sort(key=lambda b: (b[0], order.get(b[1], 3 if "image" in b[1] else 2)))
    return batch, anchor_ns


def _bag_rig(cams, raw: bool, max_stamp_diff: float, scene: str, anchor_stamps):
    """The bag rig of a bag written by from_nuscenes."""
    from runtime.bag_rig import BagCamera, BagRig, SceneSamples

    return BagRig(
        cameras=[BagCamera(ch, image_topic(ch, raw), "bgr8" if raw else "jpeg", info_topic(ch)) for ch in cams],
        anchor_camera=cams[0],
        max_stamp_diff_s=max_stamp_diff,
        fixed_frame=FIXED_FRAME,
        vehicle_frame=VEHICLE_FRAME,
        model_frame=MODEL_FRAME,
        nuscenes=SceneSamples(scene, anchor_stamps),
    )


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
