"""A torch-free reader of datasets in the nuScenes v1.0 layout (numpy and JSON only, no devkit).

It reads the synthetic datasets of ``sparse4d-synth`` and the real v1.0-mini / v1.0-trainval::

    ds = NuScenesDataset("data/nuscenes", split="val")     # version: the single v1.0-* folder
    for scene in ds.scenes:                                  # scenes in temporal order
        rig = ds.rig(scene, input_size=(256, 704))           # runtime.Rig from calibrated_sensor
        for kf in ds.keyframes(scene):                       # keyframes in temporal order
            result = session.step(kf.frame())                # images loaded here
            kf.gt.boxes                                      # [N, 10] lidar frame

Layout: DIR/<version>/<table>.json for the 13 tables of the v1.0 schema, images and point
clouds at the ``filename`` of their sample_data, relative to DIR. Splits: DIR/<version>/splits.json
= {"train": [scene names], "val": [...], ...} when present; a split may also be the path of a
JSON file holding a list of scene names.

Frames and conventions (as the nuScenes devkit):
- quaternions are [w, x, y, z]; calibrated_sensor maps sensor -> ego, ego_pose ego -> global;
- per keyframe, lidar2img[k] = K4 · inv(cam2ego) · inv(ego2global at the camera's own timestamp)
  · ego2global at the lidar's timestamp · lidar2ego (the cameras fire up to ~40 ms apart);
- GT boxes are in the keyframe's lidar frame, in the runtime.boxes layout [N, 10]: centre = the
  annotation's translation (gravity centre), index 3 = nuScenes length (along the heading),
  index 4 = nuScenes width (docs/model.md#the-anchor-layout), yaw = the heading of the box's x axis; velocity = the
  devkit's ``box_velocity`` (centred difference of the previous and next annotation in global
  coordinates, NaN where it has none or the gap is too long), rotated into the lidar frame;
  the global -> lidar step is ``Boxes3D.transform``;
- labels follow ``nuscenes.eval.detection.utils.category_to_detection_name``, -1 for the rest.

Bad input (a missing table, a dangling token, a missing image, another version's folder, an
unknown split) raises DatasetError, a ValueError with one line naming the file and the record.
Lookups by token are dicts (O(1)); images are read only when asked for.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np

from runtime.boxes import BOX_DIM, Boxes3D
from runtime.errors import InputError, MissingFile, Sparse4DError
from runtime.geometry import pose_matrix, quaternion_to_matrix, rigid_inverse
from runtime.jsonio import read_json
from runtime.nuscenes_io import CLASS_NAMES
from runtime.protocols import StrPath
from runtime.rig import NUSCENES_CAMERAS, Camera, Rig, moving_lidar2img
from runtime.session import Frame

TABLES = (
    "attribute",
    "calibrated_sensor",
    "category",
    "ego_pose",
    "instance",
    "log",
    "map",
    "sample",
    "sample_annotation",
    "sample_data",
    "scene",
    "sensor",
    "visibility",
)
LIDAR_CHANNEL = "LIDAR_TOP"

# nuScenes general category -> detection class (the devkit's category_to_detection_name rules).
DETECTION_NAME = {
    "movable_object.barrier": "barrier",
    "vehicle.bicycle": "bicycle",
    "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus",
    "vehicle.car": "car",
    "vehicle.construction": "construction_vehicle",
    "vehicle.motorcycle": "motorcycle",
    "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.police_officer": "pedestrian",
    "movable_object.trafficcone": "traffic_cone",
    "vehicle.trailer": "trailer",
    "vehicle.truck": "truck",
}
# The devkit's box_velocity: largest time between two annotations used for a velocity (s);
# doubled for a centred difference.
VELOCITY_MAX_TIME_DIFF = 1.5


class DatasetError(Sparse4DError, ValueError):
    """Bad dataset on disk; the message is one line naming the file and the record."""


def category_to_detection_name(category_name: str) -> str | None:
    """Detection class of a nuScenes category (devkit rules), None when it has none."""
    return DETECTION_NAME.get(category_name)


def _read_json(path: Path) -> Any:
    """The JSON of a dataset file (json's own parse: the tables are large); DatasetError naming the file."""
    try:
        return read_json(path, strict=False)
    except (InputError, MissingFile) as exc:
        raise DatasetError(str(exc)) from None


def _record_pose(record: dict[str, Any]) -> np.ndarray:
    """[4, 4] float64 of a calibrated_sensor / ego_pose record (rotation [w, x, y, z], translation)."""
    return pose_matrix(record["rotation"], record["translation"])


@dataclass
class SceneRecord:
    """One scene: name, token and its keyframe (sample) tokens in temporal order."""

    name: str
    token: str
    sample_tokens: list[str]
    description: str = ""


@dataclass
class GroundTruth:
    """The annotations of one keyframe, in its lidar frame (N boxes).

    boxes:           [N, 10] float64, runtime.boxes layout (index 3 along the heading), lidar frame;
                     velocity NaN where the devkit has none
    labels:          [N] int64 index into runtime.nuscenes_io.CLASS_NAMES, -1 outside the 10 classes
    names:           [N] str detection names ("" where label is -1)
    categories:      [N] str nuScenes category names
    tokens:          [N] str sample_annotation tokens
    instance_tokens: [N] str
    num_lidar_pts:   [N] int64;  num_radar_pts: [N] int64
    visibility:      [N] str visibility tokens;  attributes: [N] str attribute names ("" if none)
    """

    boxes: np.ndarray
    labels: np.ndarray
    names: np.ndarray
    categories: np.ndarray
    tokens: np.ndarray
    instance_tokens: np.ndarray
    num_lidar_pts: np.ndarray
    num_radar_pts: np.ndarray
    visibility: np.ndarray
    attributes: np.ndarray

    def __len__(self) -> int:
        return int(self.labels.shape[0])

    def subset(self, mask: np.ndarray) -> GroundTruth:
        """The boxes where `mask` ([N] bool or an index array) selects."""
        return GroundTruth(**{k: getattr(self, k)[mask] for k in self.__dataclass_fields__})


@dataclass
class KeyFrame:
    """One keyframe (nuScenes sample) of a scene, with the poses and the projection it needs.

    timestamp: float64 seconds; lidar2ego, ego2global, lidar2global: [4, 4] float64 (ego pose at
    the lidar's timestamp); lidar2img: [K, 4, 4] float64, lidar -> source-image pixels
    (u·d, v·d, d, 1), ego pose at each camera's own timestamp; image_paths and camera_names in
    the rig's camera order.
    """

    token: str
    scene_name: str
    index: int
    timestamp: float
    lidar2ego: np.ndarray
    ego2global: np.ndarray
    lidar2global: np.ndarray
    lidar2img: np.ndarray
    camera_names: list[str]
    image_paths: list[str]
    lidar_path: str | None
    gt: GroundTruth
    image_tokens: list[str] = field(default_factory=list)

    def load_images(self) -> list[np.ndarray]:
        """K BGR uint8 images [H, W, 3], read now; DatasetError naming the file if one is unreadable."""
        import cv2

        out = []
        for path, tok in zip(self.image_paths, self.image_tokens or [""] * len(self.image_paths)):
            im = cv2.imread(path, cv2.IMREAD_COLOR)
            if im is None:
                raise DatasetError(f"{path}: cannot read the image of sample_data {tok!r} (sample {self.token!r})")
            out.append(im)
        return out

    def frame(self) -> Frame:
        """A runtime.Frame of this keyframe (images read now, per-frame lidar2img, both poses)."""
        return Frame(
            images=self.load_images(),
            lidar2img=self.lidar2img,
            timestamp=self.timestamp,
            lidar2global=self.lidar2global,
            ego2global=self.ego2global,
        )


class NuScenesDataset:
    """A nuScenes-layout dataset at `dataroot`.

    version: the folder of the tables (default: the single v1.0-* folder in dataroot).
    split: None (every scene), a name in `<version>/splits.json`, or the path of a JSON file
    holding a list of scene names. cameras: camera channels in network order (default: the
    Sparse4Dv3 order of the six nuScenes cameras when present, else every camera, sorted).
    """

    def __init__(
        self,
        dataroot: StrPath,
        version: str | None = None,
        split: str | None = None,
        cameras: Sequence[str] | None = None,
    ) -> None:
        self.dataroot = Path(dataroot)
        if not self.dataroot.is_dir():
            raise DatasetError(f"{self.dataroot}: not a folder (expected a dataset in the nuScenes layout)")
        self.version = self._find_version(version)
        self.table_dir = self.dataroot / self.version
        missing = [t for t in TABLES if not (self.table_dir / f"{t}.json").is_file()]
        if missing:
            raise DatasetError(
                f"{self.table_dir / (missing[0] + '.json')}: missing table "
                f"(the v1.0 schema has {len(TABLES)} tables; missing: {', '.join(missing)})"
            )
        load = self._load_table
        self.scene = load("scene")
        self.sample = load("sample")
        self.calibrated_sensor = load("calibrated_sensor")
        self.sensor = load("sensor")
        self.ego_pose = load("ego_pose")
        self.instance = load("instance")
        self.category = load("category")
        self.attribute = load("attribute")
        self.sample_annotation = load("sample_annotation")
        self._index_sample_data()
        self._anns_by_sample: dict[str, list[str]] = {}
        for tok, ann in self.sample_annotation.items():
            self._anns_by_sample.setdefault(self._field("sample_annotation", ann, "sample_token"), []).append(tok)
        for tok in self._anns_by_sample:
            self._get("sample", tok, "sample_annotation", self._anns_by_sample[tok][0], "sample_token")
        self.camera_channels = self._camera_order(cameras)
        all_scenes = [self._scene_record(tok, rec) for tok, rec in self.scene.items()]
        all_scenes.sort(key=lambda s: (self.sample[s.sample_tokens[0]]["timestamp"], s.name))
        self._scene_by_name = {s.name: s for s in all_scenes}
        self.split = split
        self.scenes = self._select_split(split, all_scenes)

    # -- loading -------------------------------------------------------------------------------

    def _find_version(self, version: str | None) -> str:
        found = sorted(p.name for p in self.dataroot.iterdir() if p.is_dir() and p.name.startswith("v1.0"))
        if version is None:
            if len(found) != 1:
                raise DatasetError(
                    f"{self.dataroot}: expected one v1.0-* table folder (or give the version), found {found or 'none'}"
                )
            return found[0]
        if not (self.dataroot / version).is_dir():
            raise DatasetError(f"{self.dataroot / version}: no such version folder (found {found or 'none'})")
        return version

    def _load_table(self, name: str) -> dict[str, dict[str, Any]]:
        path = self.table_dir / f"{name}.json"
        records = _read_json(path)
        if not isinstance(records, list):
            raise DatasetError(f"{path}: expected a JSON list of records, got {type(records).__name__}")
        out = {}
        for i, rec in enumerate(records):
            if not isinstance(rec, dict) or "token" not in rec:
                raise DatasetError(f"{path}: record {i} has no 'token'")
            out[rec["token"]] = rec
        return out

    def _field(self, table: str, rec: dict[str, Any], key: str) -> Any:
        if key not in rec:
            raise DatasetError(
                f"{self.table_dir / (table + '.json')}: record {rec.get('token')!r} has no field {key!r}"
            )
        return rec[key]

    def _get(self, table: str, token: str, from_table: str, from_token: str, key: str) -> dict[str, Any]:
        """The `table` record `token`, referenced by field `key` of `from_table` record `from_token`."""
        records = getattr(self, table) if table != "sample_data" else self._sample_data
        rec = records.get(token)
        if rec is None:
            raise DatasetError(
                f"{self.table_dir / (from_table + '.json')}: record {from_token!r} field {key!r} = "
                f"{token!r} is not a token of {table}.json"
            )
        return rec

    def _index_sample_data(self) -> None:
        """Keep the keyframe sample_data only, by sample token and channel."""
        path = self.table_dir / "sample_data.json"
        raw = self._load_table("sample_data")
        self._sample_data: dict[str, dict[str, Any]] = {}
        self._sd_by_sample: dict[str, dict[str, str]] = {}
        self._channel_modality: dict[str, str] = {}
        for tok, sd in raw.items():
            if not self._field("sample_data", sd, "is_key_frame"):
                continue
            calib = self._get(
                "calibrated_sensor",
                self._field("sample_data", sd, "calibrated_sensor_token"),
                "sample_data",
                tok,
                "calibrated_sensor_token",
            )
            sensor = self._get(
                "sensor",
                self._field("calibrated_sensor", calib, "sensor_token"),
                "calibrated_sensor",
                calib["token"],
                "sensor_token",
            )
            self._get(
                "ego_pose", self._field("sample_data", sd, "ego_pose_token"), "sample_data", tok, "ego_pose_token"
            )
            sample_token = self._field("sample_data", sd, "sample_token")
            self._get("sample", sample_token, "sample_data", tok, "sample_token")
            channel = sensor["channel"]
            self._channel_modality[channel] = sensor.get("modality", "")
            per = self._sd_by_sample.setdefault(sample_token, {})
            if channel in per:
                raise DatasetError(
                    f"{path}: record {tok!r} is a second keyframe of {channel} for sample "
                    f"{sample_token!r} (first: {per[channel]!r})"
                )
            per[channel] = tok
            self._sample_data[tok] = sd

    def _camera_order(self, cameras: Sequence[str] | None) -> list[str]:
        present = sorted(c for c, m in self._channel_modality.items() if m == "camera")
        if cameras is not None:
            unknown = [c for c in cameras if c not in present]
            if unknown:
                raise DatasetError(
                    f"{self.table_dir / 'sensor.json'}: no keyframe camera {unknown[0]!r} (cameras: {present})"
                )
            return list(cameras)
        if all(c in present for c in NUSCENES_CAMERAS):
            return list(NUSCENES_CAMERAS)
        if not present:
            raise DatasetError(f"{self.table_dir / 'sensor.json'}: no camera sensor with keyframe sample_data")
        return present

    def _scene_record(self, token: str, rec: dict[str, Any]) -> SceneRecord:
        name = self._field("scene", rec, "name")
        tok = self._field("scene", rec, "first_sample_token")
        last = self._field("scene", rec, "last_sample_token")
        ref_table, ref_token, ref_key = "scene", token, "first_sample_token"
        tokens: list[str] = []
        seen = set()
        while True:
            sample = self._get("sample", tok, ref_table, ref_token, ref_key)
            if sample.get("scene_token") != token:
                raise DatasetError(
                    f"{self.table_dir / 'sample.json'}: record {tok!r} is linked from scene {name!r} "
                    f"but has scene_token {sample.get('scene_token')!r}"
                )
            if tok in seen:
                raise DatasetError(
                    f"{self.table_dir / 'sample.json'}: record {tok!r} closes a loop in the next links "
                    f"of scene {name!r}"
                )
            seen.add(tok)
            tokens.append(tok)
            if tok == last or not sample.get("next"):
                break
            ref_table, ref_token, ref_key = "sample", tok, "next"
            tok = sample["next"]
        if tokens[-1] != last:
            raise DatasetError(
                f"{self.table_dir / 'scene.json'}: record {token!r} ({name}) last_sample_token {last!r} "
                f"is not reached from first_sample_token (ends at {tokens[-1]!r})"
            )
        return SceneRecord(name=name, token=token, sample_tokens=tokens, description=rec.get("description", ""))

    def splits(self) -> dict[str, list[str]]:
        """The splits of `<version>/splits.json` ({} when there is none)."""
        path = self.table_dir / "splits.json"
        if not path.is_file():
            return {}
        data = _read_json(path)
        if not isinstance(data, dict) or not all(isinstance(v, list) for v in data.values()):
            raise DatasetError(f"{path}: expected an object split name -> list of scene names")
        return data

    def _select_split(self, split: str | None, all_scenes: list[SceneRecord]) -> list[SceneRecord]:
        if split is None:
            return all_scenes
        available = self.splits()
        if split in available:
            names, where = available[split], self.table_dir / "splits.json"
        elif str(split).endswith(".json") and Path(split).is_file():
            where = Path(split)
            names = _read_json(where)
            if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
                raise DatasetError(f"{where}: expected a JSON list of scene names")
        else:
            known = sorted(available) if available else f"none: no {self.table_dir / 'splits.json'}"
            raise DatasetError(
                f"split {split!r}: not a split of {self.table_dir / 'splits.json'} nor a JSON file "
                f"of scene names (available splits: {known})"
            )
        unknown = [n for n in names if n not in self._scene_by_name]
        if unknown:
            raise DatasetError(
                f"{where}: split {split!r} names scene {unknown[0]!r}, which is not in {self.table_dir / 'scene.json'}"
            )
        wanted = set(names)
        return [s for s in all_scenes if s.name in wanted]

    # -- access --------------------------------------------------------------------------------

    def scene_named(self, scene: str | SceneRecord) -> SceneRecord:
        """The SceneRecord of a scene name (or the record itself)."""
        if isinstance(scene, SceneRecord):
            return scene
        rec = self._scene_by_name.get(scene)
        if rec is None:
            raise DatasetError(f"{self.table_dir / 'scene.json'}: no scene named {scene!r}")
        return rec

    @property
    def sample_tokens(self) -> list[str]:
        """Every keyframe token of the selected scenes, scene after scene, in temporal order."""
        return [t for s in self.scenes for t in s.sample_tokens]

    def _sample_data_of(self, sample_token: str, channel: str) -> dict[str, Any]:
        tok = self._sd_by_sample.get(sample_token, {}).get(channel)
        if tok is None:
            raise DatasetError(
                f"{self.table_dir / 'sample_data.json'}: no keyframe {channel} record for sample {sample_token!r}"
            )
        return self._sample_data[tok]

    def sensor_records(self, sample_token: str, channel: str) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
        """The (sample_data, calibrated_sensor, ego_pose) records of one channel of a keyframe, as stored
        (timestamps in microseconds, rotations as (w, x, y, z) quaternions); DatasetError if absent."""
        sd = self._sample_data_of(sample_token, channel)
        pose = self.ego_pose.get(sd["ego_pose_token"])
        if pose is None:
            raise DatasetError(f"{self.table_dir / 'ego_pose.json'}: no ego_pose {sd['ego_pose_token']!r} ({channel})")
        return sd, self._calib(sd), pose

    def _calib(self, sd: dict[str, Any]) -> dict[str, Any]:
        return self.calibrated_sensor[sd["calibrated_sensor_token"]]

    def _ego2global(self, sd: dict[str, Any]) -> np.ndarray:
        return _record_pose(self.ego_pose[sd["ego_pose_token"]])

    def rig(self, scene: str | SceneRecord, input_size: Sequence[int] = (256, 704)) -> Rig:
        """runtime.Rig of a scene from calibrated_sensor (of its first keyframe), cameras in network order."""
        first = self.scene_named(scene).sample_tokens[0]
        lidar2ego = _record_pose(self._calib(self._sample_data_of(first, LIDAR_CHANNEL)))
        cams = []
        for ch in self.camera_channels:
            sd = self._sample_data_of(first, ch)
            calib = self._calib(sd)
            intr = calib.get("camera_intrinsic")
            if not intr:
                raise DatasetError(
                    f"{self.table_dir / 'calibrated_sensor.json'}: record {calib['token']!r} ({ch}) "
                    f"has no camera_intrinsic"
                )
            size = (int(self._field("sample_data", sd, "height")), int(self._field("sample_data", sd, "width")))
            cams.append(Camera.from_ego(ch, np.asarray(intr, dtype=np.float64), _record_pose(calib), lidar2ego, size))
        return Rig(cams, input_size=cast(tuple[int, int], tuple(input_size)), lidar2ego=lidar2ego)

    def keyframes(self, scene: str | SceneRecord) -> Iterator[KeyFrame]:
        """The keyframes of a scene in temporal order (images not read; their files must exist)."""
        rec = self.scene_named(scene)
        for i, tok in enumerate(rec.sample_tokens):
            yield self.keyframe(tok, scene_name=rec.name, index=i)

    def keyframe(self, sample_token: str, scene_name: str = "", index: int = -1) -> KeyFrame:
        """The KeyFrame of one sample token."""
        sample = self.sample.get(sample_token)
        if sample is None:
            raise DatasetError(f"{self.table_dir / 'sample.json'}: no sample {sample_token!r}")
        lidar_sd = self._sample_data_of(sample_token, LIDAR_CHANNEL)
        lidar2ego = _record_pose(self._calib(lidar_sd))
        ego2global = self._ego2global(lidar_sd)
        lidar2global = ego2global @ lidar2ego
        l2i, paths, img_tokens = [], [], []
        for ch in self.camera_channels:
            sd = self._sample_data_of(sample_token, ch)
            calib = self._calib(sd)
            intrinsics = np.asarray(calib["camera_intrinsic"], dtype=np.float64)
            l2i.append(moving_lidar2img(intrinsics, _record_pose(calib), self._ego2global(sd), lidar2global))
            path = self.dataroot / self._field("sample_data", sd, "filename")
            if not path.is_file():
                raise DatasetError(
                    f"{path}: missing image of sample_data {sd['token']!r} ({ch}, sample {sample_token!r})"
                )
            paths.append(str(path))
            img_tokens.append(sd["token"])
        lidar_path = self.dataroot / lidar_sd.get("filename", "")
        return KeyFrame(
            token=sample_token,
            scene_name=scene_name,
            index=index,
            timestamp=float(np.float64(self._field("sample", sample, "timestamp")) * 1e-6),
            lidar2ego=lidar2ego,
            ego2global=ego2global,
            lidar2global=lidar2global,
            lidar2img=np.stack(l2i),
            camera_names=list(self.camera_channels),
            image_paths=paths,
            lidar_path=str(lidar_path) if lidar_path.is_file() else None,
            gt=self.ground_truth(sample_token, lidar2global),
            image_tokens=img_tokens,
        )

    # -- annotations ---------------------------------------------------------------------------

    def box_velocity(self, ann_token: str) -> np.ndarray:
        """[3] float64 global velocity of an annotation, the devkit's box_velocity rule (NaN if none)."""
        cur = self.sample_annotation[ann_token]
        has_prev, has_next = bool(cur.get("prev")), bool(cur.get("next"))
        if not has_prev and not has_next:
            return np.full(3, np.nan)
        first = self._get("sample_annotation", cur["prev"], "sample_annotation", ann_token, "prev") if has_prev else cur
        last = self._get("sample_annotation", cur["next"], "sample_annotation", ann_token, "next") if has_next else cur
        diff = np.asarray(last["translation"], np.float64) - np.asarray(first["translation"], np.float64)
        t_last = (
            1e-6
            * self._get("sample", last["sample_token"], "sample_annotation", last["token"], "sample_token")["timestamp"]
        )
        t_first = (
            1e-6
            * self._get("sample", first["sample_token"], "sample_annotation", first["token"], "sample_token")[
                "timestamp"
            ]
        )
        dt = t_last - t_first
        max_dt = VELOCITY_MAX_TIME_DIFF * (2 if has_prev and has_next else 1)
        if dt > max_dt:
            return np.full(3, np.nan)
        velocity: np.ndarray = diff / dt
        return velocity

    def ground_truth(self, sample_token: str, lidar2global: np.ndarray) -> GroundTruth:
        """The annotations of a sample in the lidar frame whose pose is lidar2global [4, 4]."""
        tokens = self._anns_by_sample.get(sample_token, [])
        global2lidar = rigid_inverse(lidar2global)
        class_index = {n: i for i, n in enumerate(CLASS_NAMES)}
        rows, labels, names, cats, insts, lidar_pts, radar_pts, vis, attrs = [], [], [], [], [], [], [], [], []
        for tok in tokens:
            ann = self.sample_annotation[tok]
            inst = self._get(
                "instance",
                self._field("sample_annotation", ann, "instance_token"),
                "sample_annotation",
                tok,
                "instance_token",
            )
            cat = self._get(
                "category", self._field("instance", inst, "category_token"), "instance", inst["token"], "category_token"
            )["name"]
            attr_tokens = ann.get("attribute_tokens", [])
            attr = ""
            if attr_tokens:
                attr = self._get("attribute", attr_tokens[0], "sample_annotation", tok, "attribute_tokens")["name"]
            rot = quaternion_to_matrix(self._field("sample_annotation", ann, "rotation"))
            w, l, h = (float(v) for v in self._field("sample_annotation", ann, "size"))
            rows.append(
                [
                    *self._field("sample_annotation", ann, "translation"),
                    l,
                    w,
                    h,
                    math.atan2(rot[1, 0], rot[0, 0]),
                    *self.box_velocity(tok),
                ]
            )
            name = category_to_detection_name(cat)
            labels.append(class_index[name] if name is not None else -1)
            names.append(name or "")
            cats.append(cat)
            insts.append(inst["token"])
            lidar_pts.append(int(ann.get("num_lidar_pts", 0)))
            radar_pts.append(int(ann.get("num_radar_pts", 0)))
            vis.append(str(ann.get("visibility_token", "")))
            attrs.append(attr)
        global_boxes = Boxes3D(np.asarray(rows, dtype=np.float64).reshape(-1, BOX_DIM))
        return GroundTruth(
            boxes=global_boxes.transform(global2lidar).array,
            labels=np.asarray(labels, dtype=np.int64),
            names=np.asarray(names, dtype=str),
            categories=np.asarray(cats, dtype=str),
            tokens=np.asarray(tokens, dtype=str),
            instance_tokens=np.asarray(insts, dtype=str),
            num_lidar_pts=np.asarray(lidar_pts, dtype=np.int64),
            num_radar_pts=np.asarray(radar_pts, dtype=np.int64),
            visibility=np.asarray(vis, dtype=str),
            attributes=np.asarray(attrs, dtype=str),
        )
