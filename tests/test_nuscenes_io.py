"""nuScenes submission writers.

The devkit tests load the written files with nuscenes-devkit's own loaders. The devkit
pins numpy < 2, so it lives in its own venv (runtime.apps.devkit), made once and cached under
$SPARSE4D_CACHE_DIR (default ~/.cache/sparse4d-edge); the tests skip when it cannot
be installed (no package index).
"""

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from runtime.decode import Detections
from runtime.geometry import rz
from runtime.nuscenes_io import (
    CLASS_NAMES,
    CLASS_RANGE,
    Sample,
    attribute_name,
    detection_entries,
    evaluated_gt_mask,
    in_class_range,
    to_nuscenes_box,
    tracking_entries,
    write_detection_json,
    write_tracking_json,
)

SHARED = Path(__file__).resolve().parents[2] / "shared"
FRAME = SHARED / "data" / "nuscenes_demo" / "frame.json"


def pose(yaw_deg, t):
    m = np.eye(4)
    m[:3, :3] = rz(yaw_deg)
    m[:3, 3] = t
    return m


def results(boxes, labels, scores=None, cls_scores=None, track_ids=None):
    boxes = np.asarray(boxes, dtype=np.float32)
    boxes = boxes.reshape(0, 10) if boxes.size == 0 else boxes
    n = len(boxes)
    return Detections(
        boxes=boxes,
        scores=np.full(n, 0.5, np.float32) if scores is None else np.asarray(scores, np.float32),
        cls_scores=np.full(n, 0.5, np.float32) if cls_scores is None else np.asarray(cls_scores, np.float32),
        labels=np.asarray(labels, np.int64 if np.asarray(labels).dtype.kind in "iu" or len(labels) == 0 else None),
        track_ids=np.arange(n, dtype=np.int64) if track_ids is None else np.asarray(track_ids, np.int64),
    )


def car(x, y, yaw=0.0, vx=0.0, vy=0.0, length=4.0, width=2.0, height=1.5):
    return [x, y, 0.5, length, width, height, yaw, vx, vy, 0.0]


LABEL = {name: i for i, name in enumerate(CLASS_NAMES)}


# --- conversion ---


def test_size_is_wlh_with_box_index_3_as_length():
    entry = to_nuscenes_box(car(5, 0, length=4.0, width=2.0, height=1.5), LABEL["car"], 0.9, np.eye(4), np.eye(4))
    assert entry["size"] == [2.0, 4.0, 1.5]


def test_identity_poses_keep_centre_yaw_and_velocity():
    yaw = 0.7
    entry = to_nuscenes_box(car(5, -3, yaw=yaw, vx=1.0, vy=2.0), LABEL["car"], 0.9, np.eye(4), np.eye(4))
    np.testing.assert_allclose(entry["translation"], [5, -3, 0.5])
    np.testing.assert_allclose(entry["rotation"], [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)], atol=1e-12)
    np.testing.assert_allclose(entry["velocity"], [1.0, 2.0], atol=1e-12)
    assert entry["detection_name"] == "car" and entry["detection_score"] == 0.9


def test_poses_rotate_and_translate_box_yaw_and_velocity():
    lidar2ego, ego2global = pose(-90.0, (1.0, 0.0, 2.0)), pose(30.0, (100.0, 200.0, 0.0))
    yaw = 0.25
    entry = to_nuscenes_box(car(5, -3, yaw=yaw, vx=1.0, vy=0.0), LABEL["car"], 0.9, lidar2ego, ego2global)
    # lidar (5, -3, 0.5) -> ego (1 - 3, -5, 2.5) = (-2, -5, 2.5) -> global: rotate by 30° and shift.
    ego = np.array([-2.0, -5.0, 2.5])
    np.testing.assert_allclose(entry["translation"], rz(30.0) @ ego + [100, 200, 0], atol=1e-12)
    total = yaw + np.radians(-90.0 + 30.0)
    q = np.array(entry["rotation"])
    q = q if q[0] >= 0 else -q
    np.testing.assert_allclose(q, [np.cos(total / 2), 0, 0, np.sin(total / 2)], atol=1e-12)
    np.testing.assert_allclose(entry["velocity"], (rz(-60.0) @ [1.0, 0, 0])[:2], atol=1e-12)


@pytest.mark.parametrize(
    "name, speed, expected",
    [
        ("car", 0.3, "vehicle.moving"),
        ("car", 0.2, "vehicle.parked"),
        ("truck", 0.0, "vehicle.parked"),
        ("trailer", 5.0, "vehicle.moving"),
        ("construction_vehicle", 0.0, "vehicle.parked"),
        ("bus", 0.1, "vehicle.stopped"),
        ("bus", 1.0, "vehicle.moving"),
        ("bicycle", 1.0, "cycle.with_rider"),
        ("motorcycle", 0.0, "cycle.without_rider"),
        ("pedestrian", 1.0, "pedestrian.moving"),
        ("pedestrian", 0.0, "pedestrian.standing"),
        ("barrier", 3.0, ""),
        ("traffic_cone", 0.0, ""),
    ],
)
def test_attribute_follows_the_official_class_and_speed_rules(name, speed, expected):
    assert attribute_name(name, speed) == expected


def test_attribute_uses_the_global_speed():
    # 0.25 m/s along lidar x: moving whatever the poses.
    entry = to_nuscenes_box(car(5, 0, vx=0.25), LABEL["bus"], 0.9, pose(-90, (1, 0, 2)), pose(123, (1, 2, 3)))
    assert entry["attribute_name"] == "vehicle.moving"


def test_class_range_is_measured_in_the_ego_frame():
    lidar2ego = pose(0.0, (10.0, 0.0, 0.0))  # ego = lidar + 10 m in x
    boxes = [car(39.9, 0), car(40.1, 0), car(19.9, 0), car(20.1, 0)]
    labels = [LABEL["car"], LABEL["car"], LABEL["barrier"], LABEL["traffic_cone"]]
    kept = detection_entries("tok", Sample(results(boxes, labels), lidar2ego, np.eye(4)))
    assert [(e["detection_name"], round(e["translation"][0], 1)) for e in kept] == [("car", 49.9), ("barrier", 29.9)]


def test_the_evaluation_range_is_strict_where_the_formatter_keeps_the_range_itself():
    lidar2ego = pose(90.0, (0.0, -5.0, 0.0))  # a box at lidar (x, 0) is at ego (0, x - 5)
    boxes = np.array([car(54.9, 0.0), car(55.0, 0.0), car(34.99, 0.0), car(35.0, 0.0)])
    labels = np.array([LABEL["car"], LABEL["car"], LABEL["barrier"], LABEL["barrier"]])
    assert list(in_class_range(boxes, labels, lidar2ego)) == [True, False, True, False]
    on_the_line = np.array([car(50.0, 0.0)]), np.array([LABEL["car"]])
    assert not in_class_range(*on_the_line, np.eye(4))[0]
    assert len(detection_entries("tok", Sample(results(*on_the_line), np.eye(4), np.eye(4)))) == 1
    assert list(in_class_range(np.array([car(1.0, 0.0)]), np.array([-1]), np.eye(4))) == [False]
    assert in_class_range(np.zeros((0, 10)), np.zeros(0, np.int64), np.eye(4)).shape == (0,)


def test_the_evaluated_ground_truth_needs_a_class_a_point_and_the_range():
    class GT:  # the fields of a runtime.dataset.GroundTruth that the mask reads
        boxes = np.array([car(10.0, 0.0), car(10.0, 0.0), car(10.0, 0.0), car(10.0, 0.0), car(60.0, 0.0)])
        labels = np.array([LABEL["car"], -1, LABEL["car"], LABEL["car"], LABEL["car"]])
        num_lidar_pts = np.array([3, 3, 0, 0, 3])
        num_radar_pts = np.array([0, 0, 0, 1, 0])

    assert list(evaluated_gt_mask(GT, np.eye(4))) == [True, False, False, True, False]


def test_tracking_keeps_cls_scores_above_threshold_and_drops_static_classes():
    boxes = [car(i, 0) for i in range(6)]
    labels = [LABEL[n] for n in ("car", "pedestrian", "barrier", "traffic_cone", "construction_vehicle", "bus")]
    cls_scores = [0.2, 0.19, 0.9, 0.9, 0.9, 0.5]
    scores = [0.11, 0.12, 0.13, 0.14, 0.15, 0.16]
    sample = Sample(results(boxes, labels, scores, cls_scores, track_ids=[7, 8, 9, 10, 11, 12]), np.eye(4), np.eye(4))
    kept = tracking_entries("tok", sample)
    assert [(e["tracking_name"], e["tracking_id"]) for e in kept] == [("car", "7"), ("bus", "12")]
    np.testing.assert_allclose([e["tracking_score"] for e in kept], [0.11, 0.16], rtol=1e-6)
    assert set(kept[0]) == {
        "sample_token",
        "translation",
        "size",
        "rotation",
        "velocity",
        "tracking_name",
        "tracking_score",
        "tracking_id",
    }


def test_tracking_leaves_out_slots_without_a_track():
    sample = Sample(results([car(1, 0), car(2, 0)], [0, 0], track_ids=[-1, 4]), np.eye(4), np.eye(4))
    assert [e["tracking_id"] for e in tracking_entries("tok", sample)] == ["4"]
    assert len(detection_entries("tok", sample)) == 2


def test_written_json_is_a_submission_with_camera_meta(tmp_path):
    samples = {
        "a": Sample(results([car(1, 2)], [0]), np.eye(4), np.eye(4)),
        "b": Sample(results([], []), np.eye(4), np.eye(4)),
    }
    path = tmp_path / "det.json"
    written = write_detection_json(path, samples)
    on_disk = json.loads(path.read_text())
    assert on_disk == written
    assert on_disk["meta"] == {
        "use_camera": True,
        "use_lidar": False,
        "use_radar": False,
        "use_map": False,
        "use_external": False,
    }
    assert list(on_disk["results"]) == ["a", "b"] and on_disk["results"]["b"] == []
    assert on_disk["results"]["a"][0]["attribute_name"] == "vehicle.parked"


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda: results([[0.0] * 9], [0]), "results_by_token['t'].boxes: expected shape ['N', 10], got [1, 9]"),
        (lambda: results([car(1, 1)], [10]), "results_by_token['t'].labels: expected values in [0, 10), got 10..10"),
        (lambda: results([car(1, 1)], [0.0]), "results_by_token['t'].labels: expected an integer array, got float64"),
        (lambda: results([car(np.nan, 1)], [0]), "results_by_token['t'].boxes: expected finite values"),
        (
            lambda: results([car(1, 1)], [0], scores=[0.1, 0.2]),
            "results_by_token['t'].scores: expected shape [1], got [2]",
        ),
        (lambda: object(), "results_by_token['t'].boxes: missing"),
    ],
)
def test_bad_results_raise_naming_the_field(tmp_path, make, message):
    with pytest.raises(ValueError) as err:
        write_detection_json(tmp_path / "x.json", {"t": Sample(make(), np.eye(4), np.eye(4))})
    assert str(err.value).startswith(message), str(err.value)


def test_bad_pose_raises_naming_the_field(tmp_path):
    with pytest.raises(ValueError, match=r"results_by_token\['t'\].ego2global: rotation is not orthonormal"):
        write_detection_json(
            tmp_path / "x.json", {"t": Sample(results([car(1, 1)], [0]), np.eye(4), np.diag([2.0, 1, 1, 1]))}
        )


# --- the real keyframe through nuscenes-devkit's loaders ---


@pytest.fixture(scope="module")
def devkit_python():
    """Python of the cached nuscenes-devkit venv (runtime.apps.devkit); skip if it cannot be made."""
    from runtime.apps.devkit import DevkitUnavailable
    from runtime.apps.devkit import devkit_python as cached_devkit_python

    try:
        return cached_devkit_python()
    except DevkitUnavailable as exc:
        pytest.skip(str(exc))


# Runs inside the devkit venv: loads both files with the devkit's loaders, and converts the
# same input boxes the way the official formatter does, with the devkit's Box and pyquaternion.
DEVKIT_CHECK = r"""
import json, sys
import numpy as np
from pyquaternion import Quaternion
from nuscenes.eval.common.config import config_factory
from nuscenes.eval.common.data_classes import EvalBoxes
from nuscenes.eval.common.loaders import load_prediction
from nuscenes.eval.common.utils import quaternion_yaw
from nuscenes.eval.detection.data_classes import DetectionBox
from nuscenes.eval.tracking.data_classes import TrackingBox
from nuscenes.utils.data_classes import Box

det_path, track_path, inputs_path = sys.argv[1:4]
inp = json.load(open(inputs_path))
out = {}
config_factory("tracking_nips_2019")  # as TrackingEval does: this fills TrackingBox's class list
det_boxes, det_meta = load_prediction(det_path, 500, DetectionBox)
track_boxes, _ = load_prediction(track_path, 500, TrackingBox)
det_json, track_json = json.load(open(det_path)), json.load(open(track_path))
det2 = EvalBoxes.deserialize(det_json["results"], DetectionBox)
track2 = EvalBoxes.deserialize(track_json["results"], TrackingBox)
token = inp["token"]
out["det_count"] = [len(det_boxes[token]), len(det2[token])]
out["track_count"] = [len(track_boxes[token]), len(track2[token])]
out["det_meta"] = det_meta
out["det_loaded"] = [b.serialize() for b in det_boxes[token]]
out["track_loaded"] = [b.serialize() for b in track_boxes[token]]
out["det_yaw"] = [quaternion_yaw(Quaternion(b.rotation)) for b in det_boxes[token]]
out["class_range"] = config_factory("detection_cvpr_2019").class_range

l2e, e2g = np.array(inp["lidar2ego"]), np.array(inp["ego2global"])
q_l2e, q_e2g = Quaternion(matrix=l2e[:3, :3], atol=1e-6), Quaternion(matrix=e2g[:3, :3], atol=1e-6)
official = []
for b, name in zip(inp["boxes"], inp["names"]):
    box = Box(b[:3], [b[4], b[3], b[5]], Quaternion(axis=[0, 0, 1], radians=b[6]), velocity=(b[7], b[8], 0.0))
    box.rotate(q_l2e)
    box.translate(l2e[:3, 3])
    if np.linalg.norm(box.center[:2]) > out["class_range"][name]:
        continue
    box.rotate(q_e2g)
    box.translate(e2g[:3, 3])
    official.append(dict(translation=box.center.tolist(), size=box.wlh.tolist(), yaw=quaternion_yaw(box.orientation),
                         rotation=box.orientation.elements.tolist(), velocity=box.velocity[:2].tolist(), name=name))
out["official"] = official
print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def keyframe_samples():
    if not FRAME.is_file():
        pytest.skip(f"shared demo keyframe absent: {FRAME}")
    frame = json.loads(FRAME.read_text())
    mmdet_names = {v: k for k, v in frame["categories"].items()}
    insts = [i for i in frame["instances"] if i["bbox_label_3d"] >= 0]  # -1: a class outside the ten
    boxes = np.array([i["bbox_3d"][:7] + i["velocity"] + [0.0] for i in insts])
    boxes[np.isnan(boxes)] = 0.0  # GT velocity is NaN where it is unknown
    labels = np.array([CLASS_NAMES.index(mmdet_names[i["bbox_label_3d"]]) for i in insts])
    rng = np.random.default_rng(0)
    res = Detections(
        boxes,
        rng.uniform(0.05, 1, len(insts)),
        rng.uniform(0.05, 1, len(insts)),
        labels,
        np.arange(100, 100 + len(insts)),
    )
    return frame, Sample(res, np.array(frame["lidar2ego"]), np.array(frame["ego2global"]))


def test_keyframe_submission_loads_with_nuscenes_devkit(tmp_path, devkit_python, keyframe_samples):
    frame, sample = keyframe_samples
    token = frame["sample_token"]
    det_path, track_path, inputs_path = tmp_path / "det.json", tmp_path / "track.json", tmp_path / "inputs.json"
    det = write_detection_json(det_path, {token: sample})["results"][token]
    track = write_tracking_json(track_path, {token: sample})["results"][token]
    names = [CLASS_NAMES[k] for k in sample.results.labels]
    inputs_path.write_text(
        json.dumps(
            dict(
                token=token,
                boxes=sample.results.boxes.tolist(),
                names=names,
                lidar2ego=frame["lidar2ego"],
                ego2global=frame["ego2global"],
            )
        )
    )
    run = subprocess.run(
        [str(devkit_python), "-c", DEVKIT_CHECK, str(det_path), str(track_path), str(inputs_path)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    got = json.loads(run.stdout)

    # The devkit reads every entry we wrote; some GT lies beyond the class range.
    assert got["det_count"] == [len(det)] * 2 and 0 < len(det) < len(names)
    assert got["track_count"] == [len(track)] * 2 and 0 < len(track) < len(det)
    assert got["det_meta"]["use_camera"] is True
    assert got["class_range"] == CLASS_RANGE

    # Our entries equal the official conversion done with the devkit's Box.
    official = got["official"]
    assert len(official) == len(det)
    for ours, loaded, ref, yaw in zip(det, got["det_loaded"], official, got["det_yaw"]):
        assert ours["detection_name"] == ref["name"] == loaded["detection_name"]
        np.testing.assert_allclose(ours["translation"], ref["translation"], atol=1e-6)
        np.testing.assert_allclose(ours["size"], ref["size"], atol=1e-12)
        np.testing.assert_allclose(ours["velocity"], ref["velocity"], atol=1e-6)
        q, q_ref = np.array(ours["rotation"]), np.array(ref["rotation"])
        assert min(np.abs(q - q_ref).max(), np.abs(q + q_ref).max()) < 1e-6
        assert abs(np.angle(np.exp(1j * (yaw - ref["yaw"])))) < 1e-6
        assert loaded["attribute_name"] == ours["attribute_name"]
    # Tracking entries are the detection entries that pass the tracking filters, with their ids.
    by_translation = {tuple(np.round(e["translation"], 6)): e for e in det}
    for t, loaded in zip(track, got["track_loaded"]):
        assert t["tracking_name"] not in ("barrier", "traffic_cone", "construction_vehicle")
        assert loaded["tracking_id"] == t["tracking_id"] and loaded["tracking_name"] == t["tracking_name"]
        assert by_translation[tuple(np.round(t["translation"], 6))]["detection_score"] == t["tracking_score"]
