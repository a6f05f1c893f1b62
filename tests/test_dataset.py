"""runtime.dataset: the torch-free nuScenes-layout reader.

The tests write a tiny dataset of their own (write_tiny_dataset: 2 scenes x 3 keyframes, six
90x160 cameras firing 8 ms apart on a turning, moving ego) whose expected values are computed
here with scipy's rotations, independently of the reader. The devkit test loads the same
dataset with nuscenes-devkit's NuScenes class in its venv and compares samples, GT, velocities
and the pixels of the projected box centres.
"""

from __future__ import annotations

import itertools
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from runtime.dataset import TABLES, DatasetError, NuScenesDataset, category_to_detection_name
from runtime.nuscenes_io import CLASS_NAMES
from runtime.rig import NUSCENES_CAMERAS, nuscenes_default_rig

VERSION = "v1.0-tiny"
IMAGE_HW = (90, 160)
SCALE = 0.1  # of the 1600x900 default rig
CAMERA_DELAY_US = 8000  # camera k fires k * 8 ms after the lidar
ORIGIN = np.array([100.0, 200.0])  # the ego starts here; objects are placed around it
# instance name: (category, per-sample (x, y) from ORIGIN or None (absent), num_lidar_pts); every
# one of the 10 classes (a GT-as-submission then scores mAP 1), one outside them.
INSTANCES = {
    "car": ("vehicle.car", [(12.0, 2.0), (14.0, 2.5), (16.0, 3.0)], 40),
    "ped": ("human.pedestrian.adult", [(8.0, -3.0), (8.5, -3.0), None], 5),
    "bus": ("vehicle.bus.rigid", [None, (25.0, -6.0), None], 12),  # one annotation: no velocity
    "dog": ("animal", [(6.0, 4.0), (6.0, 4.0), (6.0, 4.0)], 3),  # outside the 10 classes
    "cone": ("movable_object.trafficcone", [(-5.0, 1.0), (-5.0, 1.0), (-5.0, 1.0)], 9),
    "truck": ("vehicle.truck", [(20.0, 8.0)] * 3, 30),
    "digger": ("vehicle.construction", [(-12.0, -8.0)] * 3, 15),
    "trailer": ("vehicle.trailer", [(22.0, -12.0)] * 3, 20),
    "barrier": ("movable_object.barrier", [(5.0, -6.0)] * 3, 7),
    "moto": ("vehicle.motorcycle", [(10.0, 6.0), (11.0, 6.0), (12.0, 6.0)], 6),
    "bike": ("vehicle.bicycle", [(-8.0, 5.0), (-8.0, 5.5), (-8.0, 6.0)], 4),
    "ghost": ("vehicle.car", [(9.0, -9.0)] * 3, 0),  # no lidar points: the eval drops it
}


def quat(r: np.ndarray) -> list[float]:
    """[w, x, y, z] of a rotation matrix, by scipy."""
    x, y, z, w = Rotation.from_matrix(r).as_quat()
    return [float(w), float(x), float(y), float(z)]


def ego_pose(t_s: float) -> np.ndarray:
    """[4, 4] ego -> global at time t_s: driving a curve (yaw rate 0.3 rad/s, 8 m/s), slight pitch."""
    m = np.eye(4)
    m[:3, :3] = Rotation.from_euler("zyx", [0.3 * t_s + 0.2, 0.01, -0.005]).as_matrix()
    m[:3, 3] = [100.0 + 8.0 * np.cos(0.3 * t_s) * t_s, 200.0 + 8.0 * np.sin(0.3 * t_s) * t_s, 0.1]
    return m


def write_tiny_dataset(root: Path, version: str = VERSION) -> dict:
    """Write the tiny dataset under root; returns what the tests compare with."""
    rig = nuscenes_default_rig()
    tables: dict[str, list] = {t: [] for t in TABLES}  # the 13 tables of nuScenes v1.0
    tables["log"].append(dict(token="log0", logfile="tiny", vehicle="v", date_captured="2026-01-01", location="here"))
    tables["map"].append(dict(token="map0", log_tokens=["log0"], category="semantic_prior", filename=""))
    tables["visibility"].append(dict(token="4", level="v80-100", description="visible"))
    tables["attribute"].append(dict(token="attr_moving", name="vehicle.moving", description=""))
    channels = [*NUSCENES_CAMERAS, "LIDAR_TOP"]
    for ch in channels:
        tables["sensor"].append(
            dict(token=f"sensor_{ch}", channel=ch, modality="lidar" if ch == "LIDAR_TOP" else "camera")
        )
    tables["calibrated_sensor"].append(
        dict(
            token="cs_LIDAR_TOP",
            sensor_token="sensor_LIDAR_TOP",
            translation=rig.lidar2ego[:3, 3].tolist(),
            rotation=quat(rig.lidar2ego[:3, :3]),
            camera_intrinsic=[],
        )
    )
    intrinsics = {}
    for cam in rig.cameras:
        cam2ego = rig.lidar2ego @ cam.cam2lidar
        k = cam.intrinsics.copy()
        k[:2] *= SCALE
        intrinsics[cam.name] = k
        tables["calibrated_sensor"].append(
            dict(
                token=f"cs_{cam.name}",
                sensor_token=f"sensor_{cam.name}",
                translation=cam2ego[:3, 3].tolist(),
                rotation=quat(cam2ego[:3, :3]),
                camera_intrinsic=k.tolist(),
            )
        )
    cats = sorted({c for c, _, _ in INSTANCES.values()})
    for c in cats:
        tables["category"].append(dict(token=f"cat_{c}", name=c, description=""))

    expected = {"scenes": [], "samples": {}}
    # Scene table in reverse temporal order: the reader sorts by time.
    scene_defs = [("scene-b", 1_700_000_100_000_000), ("scene-a", 1_700_000_000_000_000)]
    ann_by_instance: dict[str, list[dict]] = {}
    for scene_name, t0 in scene_defs:
        tokens = [f"{scene_name}-s{i}" for i in range(3)]
        tables["scene"].append(
            dict(
                token=f"tok-{scene_name}",
                log_token="log0",
                nbr_samples=3,
                name=scene_name,
                description="tiny",
                first_sample_token=tokens[0],
                last_sample_token=tokens[-1],
            )
        )
        for i, tok in enumerate(tokens):
            ts = t0 + 500_000 * i
            tables["sample"].append(
                dict(
                    token=tok,
                    timestamp=ts,
                    scene_token=f"tok-{scene_name}",
                    prev=tokens[i - 1] if i else "",
                    next=tokens[i + 1] if i < 2 else "",
                )
            )
            poses = {}
            for k, ch in enumerate(channels):
                t_ch = ts + (0 if ch == "LIDAR_TOP" else CAMERA_DELAY_US * (k + 1))
                pose = ego_pose((t_ch - t0) * 1e-6)
                poses[ch] = pose
                ep = f"ep-{tok}-{ch}"
                tables["ego_pose"].append(
                    dict(token=ep, timestamp=t_ch, rotation=quat(pose[:3, :3]), translation=pose[:3, 3].tolist())
                )
                if ch == "LIDAR_TOP":
                    fname = f"samples/LIDAR_TOP/{tok}.pcd.bin"
                    (root / fname).parent.mkdir(parents=True, exist_ok=True)
                    np.zeros((4, 5), np.float32).tofile(root / fname)
                    h = w = 0
                else:
                    fname = f"samples/{ch}/{tok}.jpg"
                    (root / fname).parent.mkdir(parents=True, exist_ok=True)
                    img = np.full((*IMAGE_HW, 3), 40 * k, np.uint8)
                    cv2.imwrite(str(root / fname), img)
                    h, w = IMAGE_HW
                tables["sample_data"].append(
                    dict(
                        token=f"sd-{tok}-{ch}",
                        sample_token=tok,
                        ego_pose_token=ep,
                        calibrated_sensor_token=f"cs_{ch}",
                        timestamp=t_ch,
                        fileformat="pcd" if ch == "LIDAR_TOP" else "jpg",
                        is_key_frame=True,
                        height=h,
                        width=w,
                        filename=fname,
                        prev="",
                        next="",
                    )
                )
            # A non-keyframe sweep, which the reader ignores.
            tables["sample_data"].append(
                dict(
                    token=f"sweep-{tok}",
                    sample_token=tok,
                    ego_pose_token=f"ep-{tok}-LIDAR_TOP",
                    calibrated_sensor_token="cs_LIDAR_TOP",
                    timestamp=ts + 50_000,
                    fileformat="pcd",
                    is_key_frame=False,
                    height=0,
                    width=0,
                    filename="sweeps/none.pcd.bin",
                    prev="",
                    next="",
                )
            )
            boxes = {}
            for name, (_cat, track, pts) in INSTANCES.items():
                if track[i] is None:
                    continue
                x, y = ORIGIN + track[i]
                yaw = 0.4 + 0.1 * i
                ann = dict(
                    token=f"ann-{tok}-{name}",
                    sample_token=tok,
                    instance_token=f"inst-{scene_name}-{name}",
                    visibility_token="4",
                    attribute_tokens=["attr_moving"] if name == "car" else [],
                    translation=[x, y, 0.9],
                    size=[1.9, 4.5, 1.6],
                    rotation=quat(Rotation.from_euler("z", yaw).as_matrix()),
                    num_lidar_pts=pts,
                    num_radar_pts=0,
                    prev="",
                    next="",
                )
                ann_by_instance.setdefault(ann["instance_token"], []).append(ann)
                tables["sample_annotation"].append(ann)
                boxes[name] = dict(centre=np.array([x, y, 0.9]), yaw=yaw, token=ann["token"])
            expected["samples"][tok] = dict(poses=poses, boxes=boxes, timestamp=ts, scene=scene_name)
        expected["scenes"].append((scene_name, tokens))
    for inst_token, anns in ann_by_instance.items():
        for a, b in itertools.pairwise(anns):
            a["next"], b["prev"] = b["token"], a["token"]
        name = inst_token.rsplit("-", 1)[1]
        tables["instance"].append(
            dict(
                token=inst_token,
                category_token=f"cat_{INSTANCES[name][0]}",
                nbr_annotations=len(anns),
                first_annotation_token=anns[0]["token"],
                last_annotation_token=anns[-1]["token"],
            )
        )
    (root / version).mkdir(parents=True, exist_ok=True)
    for name, records in tables.items():
        (root / version / f"{name}.json").write_text(json.dumps(records, indent=1))
    (root / version / "splits.json").write_text(json.dumps({"train": ["scene-a"], "val": ["scene-b"]}))
    expected["scenes"].sort(key=lambda s: s[0])  # scene-a (earlier) first
    expected["intrinsics"] = intrinsics
    expected["rig"] = rig
    return expected


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny")
    return root, write_tiny_dataset(root)


def project(k: np.ndarray, cam2ego: np.ndarray, ego2global: np.ndarray, p_global: np.ndarray) -> np.ndarray:
    """Pixel (u, v) of a global point seen by a camera, written out step by step."""
    p_ego = ego2global[:3, :3].T @ (p_global - ego2global[:3, 3])
    p_cam = cam2ego[:3, :3].T @ (p_ego - cam2ego[:3, 3])
    uvw = k @ p_cam
    return uvw[:2] / uvw[2]


# --- reading ---


def test_scenes_are_in_temporal_order_with_samples_following_the_next_links(tiny):
    root, exp = tiny
    ds = NuScenesDataset(root)
    assert ds.version == VERSION
    assert [(s.name, s.sample_tokens) for s in ds.scenes] == exp["scenes"]


def test_split_from_splits_json_and_from_a_file(tiny, tmp_path):
    root, _ = tiny
    assert [s.name for s in NuScenesDataset(root, split="val").scenes] == ["scene-b"]
    assert [s.name for s in NuScenesDataset(root, split="train").scenes] == ["scene-a"]
    path = tmp_path / "mine.json"
    path.write_text(json.dumps(["scene-b", "scene-a"]))
    assert [s.name for s in NuScenesDataset(root, split=str(path)).scenes] == ["scene-a", "scene-b"]


def test_unknown_split_lists_the_available_ones(tiny):
    root, _ = tiny
    with pytest.raises(DatasetError, match=r"split 'mini_val'.*available splits: \['train', 'val'\]"):
        NuScenesDataset(root, split="mini_val")


def test_keyframe_timestamp_and_poses_are_float64_from_the_lidar_sample_data(tiny):
    root, exp = tiny
    ds = NuScenesDataset(root)
    kf = next(ds.keyframes("scene-b"))
    want = exp["samples"][kf.token]
    assert kf.index == 0 and kf.scene_name == "scene-b"
    assert kf.timestamp == want["timestamp"] * 1e-6 and isinstance(kf.timestamp, float)
    np.testing.assert_allclose(kf.ego2global, want["poses"]["LIDAR_TOP"], atol=1e-12)
    np.testing.assert_allclose(kf.lidar2global, want["poses"]["LIDAR_TOP"] @ exp["rig"].lidar2ego, atol=1e-12)
    assert kf.lidar2img.dtype == np.float64 and kf.lidar2img.shape == (6, 4, 4)
    assert kf.camera_names == list(NUSCENES_CAMERAS)
    assert [Path(p).parent.name for p in kf.image_paths] == list(NUSCENES_CAMERAS)


def test_per_frame_lidar2img_uses_each_cameras_own_ego_pose(tiny):
    root, exp = tiny
    ds = NuScenesDataset(root)
    for scene in ds.scenes:
        for kf in ds.keyframes(scene):
            want = exp["samples"][kf.token]
            for k, cam in enumerate(exp["rig"].cameras):
                cam2ego = exp["rig"].lidar2ego @ cam.cam2lidar
                for i, name in enumerate(kf.gt.tokens):
                    box = next(b for b in want["boxes"].values() if b["token"] == name)
                    uvw = kf.lidar2img[k] @ np.append(kf.gt.boxes[i, :3], 1.0)
                    if uvw[2] < 0.5:
                        continue
                    expected = project(exp["intrinsics"][cam.name], cam2ego, want["poses"][cam.name], box["centre"])
                    np.testing.assert_allclose(uvw[:2] / uvw[2], expected, atol=1e-6)
    # The cameras fire 8-48 ms after the lidar on a moving ego: the per-frame projection differs
    # from the rig's (one ego pose for all) by more than a pixel somewhere.
    kf = list(ds.keyframes("scene-a"))[2]
    rig_l2i = ds.rig("scene-a", input_size=(64, 192)).source_lidar2img()
    p = np.array([10.0, 30.0, 0.0, 1.0])
    a, b = kf.lidar2img @ p, rig_l2i @ p
    front = a[:, 2] > 1
    assert np.abs(a[front, :2] / a[front, 2:3] - b[front, :2] / b[front, 2:3]).max() > 1.0


def test_rig_comes_from_calibrated_sensor(tiny):
    root, exp = tiny
    rig = NuScenesDataset(root).rig("scene-a", input_size=(64, 192))
    assert rig.names == list(NUSCENES_CAMERAS) and rig.input_size == (64, 192)
    np.testing.assert_allclose(rig.lidar2ego, exp["rig"].lidar2ego, atol=1e-12)
    for cam, ref in zip(rig.cameras, exp["rig"].cameras):
        assert cam.image_size == IMAGE_HW
        np.testing.assert_allclose(cam.intrinsics, exp["intrinsics"][cam.name])
        np.testing.assert_allclose(cam.cam2lidar, ref.cam2lidar, atol=1e-12)


def test_ground_truth_in_the_lidar_frame_with_devkit_names_and_velocity(tiny):
    root, _ = tiny
    ds = NuScenesDataset(root)
    kfs = list(ds.keyframes("scene-b"))
    gt = kfs[1].gt
    by_inst = {t.rsplit("-", 1)[1]: i for i, t in enumerate(gt.instance_tokens)}
    assert sorted(by_inst) == sorted(INSTANCES)
    names = {k: gt.names[i] for k, i in by_inst.items()}
    assert names == {
        "car": "car",
        "ped": "pedestrian",
        "bus": "bus",
        "dog": "",
        "cone": "traffic_cone",
        "truck": "truck",
        "digger": "construction_vehicle",
        "trailer": "trailer",
        "barrier": "barrier",
        "moto": "motorcycle",
        "bike": "bicycle",
        "ghost": "car",
    }
    assert {k: int(gt.labels[i]) for k, i in by_inst.items()} == {
        k: -1 if v == "" else CLASS_NAMES.index(v) for k, v in names.items()
    }
    assert gt.num_lidar_pts[by_inst["car"]] == 40 and gt.attributes[by_inst["car"]] == "vehicle.moving"
    car = gt.boxes[by_inst["car"]]
    l2g = kfs[1].lidar2global
    np.testing.assert_allclose(l2g[:3, :3] @ car[:3] + l2g[:3, 3], [114.0, 202.5, 0.9], atol=1e-9)
    np.testing.assert_allclose(car[3:6], [4.5, 1.9, 1.6])  # [l, w, h]: index 3 along the heading
    heading = l2g[:3, :3] @ [np.cos(car[6]), np.sin(car[6]), 0.0]
    assert abs(np.arctan2(heading[1], heading[0]) - 0.5) < 0.02  # global yaw 0.5, lidar frame slightly tilted
    # Centred difference over 1 s: (16 - 12, 3 - 2) m; rotated into the lidar frame.
    np.testing.assert_allclose(l2g[:3, :3] @ car[7:10], [4.0, 1.0, 0.0], atol=1e-9)
    assert np.isnan(gt.boxes[by_inst["bus"], 7:]).all()
    # Last keyframe of the pedestrian is the middle one: one-sided difference over 0.5 s.
    ped = gt.boxes[by_inst["ped"]]
    np.testing.assert_allclose(l2g[:3, :3] @ ped[7:10], [1.0, 0.0, 0.0], atol=1e-9)
    assert len(gt.subset(gt.labels >= 0)) == len(INSTANCES) - 1


def test_category_mapping_follows_the_devkit_rules():
    assert category_to_detection_name("human.pedestrian.police_officer") == "pedestrian"
    assert category_to_detection_name("vehicle.bus.bendy") == "bus"
    assert category_to_detection_name("human.pedestrian.stroller") is None
    assert category_to_detection_name("vehicle.emergency.police") is None
    assert category_to_detection_name("static_object.bicycle_rack") is None


def test_frame_loads_the_images_only_when_asked(tiny):
    root, _ = tiny
    kf = next(NuScenesDataset(root).keyframes("scene-a"))
    frame = kf.frame()
    assert len(frame.images) == 6 and frame.images[3].shape == (*IMAGE_HW, 3) and frame.images[3].dtype == np.uint8
    assert abs(int(frame.images[3].mean()) - 120) <= 2  # camera 3 (CAM_BACK) is grey 3 * 40
    assert frame.lidar2img is kf.lidar2img and frame.timestamp == kf.timestamp


# --- bad input: one line naming the file and the record ---


@pytest.fixture
def tiny_copy(tiny, tmp_path):
    root, _ = tiny
    shutil.copytree(root, tmp_path / "d")
    return tmp_path / "d"


def _edit(root: Path, table: str, fn):
    path = root / VERSION / f"{table}.json"
    records = json.loads(path.read_text())
    fn(records)
    path.write_text(json.dumps(records))


def test_missing_table_is_named(tiny_copy):
    (tiny_copy / VERSION / "instance.json").unlink()
    with pytest.raises(DatasetError, match=r"instance\.json: missing table") as err:
        NuScenesDataset(tiny_copy)
    assert "\n" not in str(err.value)


def test_dangling_token_names_the_file_record_and_field(tiny_copy):
    def break_link(records):
        records[1]["next"] = "nope"

    _edit(tiny_copy, "sample", break_link)
    with pytest.raises(
        DatasetError, match=r"sample\.json: record 'scene-b-s1' field 'next' = 'nope' is not a token of sample\.json"
    ):
        NuScenesDataset(tiny_copy)


def test_dangling_ego_pose_names_the_sample_data_record(tiny_copy):
    def break_pose(records):
        records[0]["ego_pose_token"] = "gone"

    _edit(tiny_copy, "sample_data", break_pose)
    with pytest.raises(
        DatasetError, match=r"sample_data\.json: record 'sd-scene-b-s0-CAM_FRONT' field 'ego_pose_token'"
    ):
        NuScenesDataset(tiny_copy)


def test_missing_image_names_the_file_and_the_sample_data(tiny_copy):
    (tiny_copy / "samples" / "CAM_BACK" / "scene-a-s1.jpg").unlink()
    ds = NuScenesDataset(tiny_copy)
    with pytest.raises(
        DatasetError, match=r"CAM_BACK/scene-a-s1\.jpg: missing image of sample_data 'sd-scene-a-s1-CAM_BACK'"
    ):
        list(ds.keyframes("scene-a"))


def test_wrong_version_folder_lists_what_is_there(tiny_copy):
    with pytest.raises(DatasetError, match=r"v1\.0-trainval: no such version folder \(found \['v1\.0-tiny'\]\)"):
        NuScenesDataset(tiny_copy, version="v1.0-trainval")


def test_unknown_scene_in_split_is_named(tiny_copy):
    (tiny_copy / VERSION / "splits.json").write_text(json.dumps({"val": ["scene-b", "scene-z"]}))
    with pytest.raises(DatasetError, match=r"splits\.json: split 'val' names scene 'scene-z'"):
        NuScenesDataset(tiny_copy, split="val")


# --- against nuscenes-devkit itself ---

DEVKIT_READ = r"""
import numpy as np
from nuscenes import NuScenes
from nuscenes.eval.detection.utils import category_to_detection_name
from nuscenes.utils.geometry_utils import BoxVisibility, view_points

nusc = NuScenes(version=INPUT["version"], dataroot=INPUT["dataroot"], verbose=False)
cams = INPUT["cameras"]
OUTPUT = {"scenes": {}, "samples": {}}
for scene in nusc.scene:
    tokens, tok = [], scene["first_sample_token"]
    while tok:
        tokens.append(tok)
        tok = nusc.get("sample", tok)["next"]
    OUTPUT["scenes"][scene["name"]] = tokens
    for tok in tokens:
        sample = nusc.get("sample", tok)
        per = {"timestamp": sample["timestamp"], "anns": {}}
        for ann_tok in sample["anns"]:
            ann = nusc.get("sample_annotation", ann_tok)
            per["anns"][ann_tok] = {"name": category_to_detection_name(ann["category_name"]) or "",
                                    "velocity": [None if np.isnan(v) else v for v in nusc.box_velocity(ann_tok)],
                                    "pixels": {}}
        for k, cam in enumerate(cams):
            _, boxes, intrinsic = nusc.get_sample_data(sample["data"][cam], box_vis_level=BoxVisibility.NONE)
            for box in boxes:
                if box.center[2] <= 0.5:
                    continue
                uv = view_points(box.center.reshape(3, 1), np.array(intrinsic), normalize=True)[:2, 0]
                per["anns"][box.token]["pixels"][cam] = uv.tolist()
        OUTPUT["samples"][tok] = per
"""


def devkit_read(root: Path, version: str, cameras) -> dict:
    from runtime.apps.devkit import DevkitUnavailable, run_in_devkit

    try:
        return run_in_devkit(DEVKIT_READ, {"dataroot": str(root), "version": version, "cameras": list(cameras)})
    except DevkitUnavailable as exc:
        pytest.skip(str(exc))


def assert_reader_agrees_with_devkit(ds: NuScenesDataset, got: dict, min_pixels: int):
    assert {s.name: s.sample_tokens for s in ds.scenes} == got["scenes"]
    checked = 0
    for scene in ds.scenes:
        for kf in ds.keyframes(scene):
            ref = got["samples"][kf.token]
            assert kf.timestamp == ref["timestamp"] * 1e-6
            assert sorted(kf.gt.tokens) == sorted(ref["anns"])
            for i, tok in enumerate(kf.gt.tokens):
                ann = ref["anns"][tok]
                assert kf.gt.names[i] == ann["name"]
                vel = np.array([np.nan if v is None else v for v in ann["velocity"]])
                np.testing.assert_allclose(kf.lidar2global[:3, :3] @ kf.gt.boxes[i, 7:10], vel, atol=1e-6)
                for k, cam in enumerate(kf.camera_names):
                    uvw = kf.lidar2img[k] @ np.append(kf.gt.boxes[i, :3], 1.0)
                    if cam not in ann["pixels"]:
                        assert uvw[2] <= 0.5 + 1e-6
                        continue
                    np.testing.assert_allclose(uvw[:2] / uvw[2], ann["pixels"][cam], atol=0.01)
                    checked += 1
    assert checked >= min_pixels


@pytest.mark.network
def test_reader_matches_nuscenes_devkit_samples_gt_and_pixels(tiny):
    root, _ = tiny
    ds = NuScenesDataset(root)
    assert_reader_agrees_with_devkit(ds, devkit_read(root, VERSION, ds.camera_channels), min_pixels=20)


@pytest.mark.network
def test_reader_matches_nuscenes_devkit_on_a_sparse4d_synth_dataset(tmp_path):
    synth = pytest.importorskip("runtime.sim.dataset", reason="sparse4d-synth (runtime.sim.dataset) is not there")
    root = tmp_path / "syn"
    synth.write_dataset(root, scenes=2, frames_per_scene=3, seed=3, val_scenes=1, image_size=(90, 160), progress=False)
    ds = NuScenesDataset(root)
    assert_reader_agrees_with_devkit(ds, devkit_read(root, ds.version, ds.camera_channels), min_pixels=10)
