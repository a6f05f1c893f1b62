"""The ROS 2 node over DDS (runtime.ros2, sparse4d-node, sparse4d-bag play / record), on loopback.

Each test joins its own DDS domain, so tests (and CI runs beside them) never hear each other. The
wire format is checked by decoding what crossed the bus with rosbags as the type it claims to be; the
node's outputs are checked against `sparse4d-run --bag` on the same recording.
"""

from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from slow_engine import SlowEngine

pytest.importorskip("cyclonedds", reason="the ros2 extra is not installed (pip install '.[ros2]')")
pytest.importorskip("rosbags", reason="the ros2 extra is not installed (pip install '.[ros2]')")

import runtime  # noqa: E402
from runtime.apps import bag as bag_app  # noqa: E402
from runtime.apps import ros2 as ros2_app  # noqa: E402
from runtime.bag_rig import BagRig  # noqa: E402
from runtime.ros2 import outputs  # noqa: E402
from runtime.ros2.dds import LATCHED, RELIABLE, SENSOR, Bus, bus_config, dds_topic, resolve_domain_id  # noqa: E402
from runtime.ros2.messages import MessageTypes  # noqa: E402
from runtime.ros2.node import Node, NodeOptions  # noqa: E402
from runtime.ros2.play import play, topic_qos  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
FRAMES = 6
IMAGE_SIZE = (225, 400)
# ROS 2's own type hash of vision_msgs/msg/Detection3DArray (vision_msgs 4.x, as `ros2 topic info -v` shows it)
DETECTION3DARRAY_RIHS01 = "RIHS01_793f5eab9595ac1c0da07873cc859db42eae51f0ee76056db8562515d830e018"
_domains = itertools.count(120 + os.getpid() % 60)
# A queue that holds every frame of the scene: tests that count frames never see a drop, however loaded the
# machine (the drop policy has its own test, with a queue of 2).
QUEUE_ALL = 2 * FRAMES


@pytest.fixture
def domain():
    """A DDS domain id of this test alone."""
    return next(_domains)


@pytest.fixture(scope="module")
def types():
    return MessageTypes("humble")


@pytest.fixture(scope="module")
def syn(tmp_path_factory):
    from runtime.sim.dataset import write_dataset

    root = tmp_path_factory.mktemp("syn")
    write_dataset(root, scenes=1, frames_per_scene=FRAMES, seed=7, val_scenes=0, image_size=IMAGE_SIZE, progress=False)
    return root


@pytest.fixture(scope="module")
def scene_bag(syn, tmp_path_factory):
    """(bag, bag rig path) of the synthetic scene."""
    from runtime.dataset import NuScenesDataset

    name = NuScenesDataset(syn).scenes[0].name
    return bag_app.from_nuscenes(syn, name, tmp_path_factory.mktemp("bag") / "scene.mcap")


@pytest.fixture(scope="module")
def engine():
    return runtime.Engine(runtime.default_model_dir(), threads=1)


def bag_messages(bag) -> list[tuple[str, str, int, bytes]]:
    """(topic, type, log time ns, payload) of a recording, in log-time order."""
    from rosbags.highlevel import AnyReader

    with AnyReader([Path(bag)]) as reader:
        return [(c.topic, c.msgtype, t, bytes(raw)) for c, t, raw in reader.messages()]


def wait_until(predicate, timeout_s: float = 20.0) -> bool:
    """Poll until predicate() or the timeout (a bound on waiting, never an assertion on time)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


class Feeder:
    """Publishes a recording's messages onto a bus, each through edit(topic, type, payload) -> payload or None."""

    def __init__(self, bus: Bus, messages, reliable=True):
        self.bus, self.messages, self.pubs = bus, messages, {}
        for topic, typ, _, _ in messages:
            if topic not in self.pubs:
                self.pubs[topic] = bus.publisher(topic, typ, topic_qos(topic, typ, reliable))

    def send(self, frames=None, edit=None, period_s=0.05):
        """Publish the messages of log-time groups `frames` (indices of the anchor camera's images; None:
        all), pausing period_s between frames."""
        group = -1
        for topic, typ, _, payload in self.messages:
            if topic == "/CAM_FRONT/image_rect_compressed":
                group += 1
                time.sleep(period_s)
            if frames is not None and group not in frames and topic != "/tf_static":
                continue
            out = payload if edit is None else edit(topic, typ, payload)
            if out is not None:
                self.pubs[topic].publish_payload(out)

    def wait_matched(self, timeout_s=10.0):
        wait_until(lambda: all(p.matched() for p in self.pubs.values()), timeout_s)


def run_node(engine, scene_bag, domain, options: NodeOptions, feed, namespace=""):
    """An in-process node on `domain` fed by feed(Feeder, node) with the recording's messages; returns
    (node, its LiveRig) once it stopped."""
    bag, bag_rig_path = scene_bag
    types = MessageTypes("humble")
    node_bus, feed_bus = Bus(domain, types), Bus(domain, types)
    logs: list[str] = []
    node = Node(
        engine,
        [(namespace, Path(bag_rig_path).name, BagRig.from_json(bag_rig_path))],
        node_bus,
        options,
        log=logs.append,
    )
    node.logs = logs
    node.start()
    feeder = Feeder(feed_bus, bag_messages(bag), reliable=options.reliable)
    feeder.wait_matched()
    try:
        feed(feeder, node)
    finally:
        node.stop()
        feed_bus.close()
    return node, node.rigs[0]


# -- messages and the wire -------------------------------------------------------------------------


def test_the_registered_types_hash_as_ros2_computes_them(types):
    assert types.type_hash("vision_msgs/msg/Detection3DArray") == DETECTION3DARRAY_RIHS01
    assert MessageTypes("jazzy").type_hash("vision_msgs/msg/Detection3DArray") == DETECTION3DARRAY_RIHS01
    assert types.dds_name("sensor_msgs/msg/CompressedImage") == "sensor_msgs::msg::dds_::CompressedImage_"
    for t in ("autoware_perception_msgs/msg/TrackedObjects", "autoware_perception_msgs/msg/DetectedObjects"):
        assert types.type_hash(t).startswith("RIHS01_") and len(types.type_hash(t)) == 7 + 64


def test_make_fills_unset_fields_and_refuses_unknown_ones(types):
    m = types.make("vision_msgs/msg/Detection3D", id="4")
    assert m.id == "4" and m.results == [] and m.bbox.size.x == 0.0 and m.header.frame_id == ""
    with pytest.raises(runtime.InputError, match=r"vision_msgs/msg/Detection3D\.idd: expected one of its fields"):
        types.make("vision_msgs/msg/Detection3D", idd="4")
    with pytest.raises(runtime.InputError, match="expected a type of ROS 2 humble"):
        types.make("vision_msgs/msg/Nope")
    with pytest.raises(runtime.InputError, match=r"--ros-distro: expected one of \['humble', 'jazzy'\]"):
        MessageTypes("rolling")


def fake_result(n=3):
    rng = np.random.default_rng(0)
    boxes = np.zeros((n, 10), np.float32)
    boxes[:, :3] = rng.normal(0, 10, (n, 3))
    boxes[:, 3:6] = [4.5, 1.9, 1.6]  # along the heading, across, height
    boxes[:, 6] = [0.0, np.pi / 2, -2.0][:n]
    boxes[:, 7:9] = [[1.0, 0.0], [0.0, 2.0], [3.0, 4.0]][:n]

    class R:
        pass

    r = R()
    r.boxes, r.scores = boxes, np.array([0.9, 0.5, 0.3][:n], np.float32)
    r.names, r.track_ids = ["car", "pedestrian", "barrier"][:n], np.array([7, -1, 12][:n])
    return r


def test_outputs_follow_ros_conventions_and_the_dds_class_serialises_the_same_bytes(types):
    r = fake_result()
    det = outputs.detections(types, r, 1_500_000_000_123, "LIDAR_TOP")
    d0, d1 = det.detections[0], det.detections[1]
    assert det.header.stamp.sec == 1500 and det.header.stamp.nanosec == 123 and det.header.frame_id == "LIDAR_TOP"
    assert (d0.bbox.size.x, d0.bbox.size.y, d0.bbox.size.z) == (4.5, np.float32(1.9), np.float32(1.6))
    assert d0.id == "7" and d1.id == "" and d1.results[0].hypothesis.class_id == "pedestrian"
    q = d1.bbox.center.orientation
    assert np.isclose(2 * np.arctan2(q.z, q.w), np.pi / 2) and q.x == q.y == 0
    assert d0.results[0].hypothesis.score == np.float32(0.9)
    mk = outputs.markers(types, r, 0, "LIDAR_TOP")
    assert [m.type for m in mk.markers] == [0, 1, 9, 1, 9, 1, 9] and mk.markers[0].action == 3
    assert mk.markers[2].text == "car 7 0.90" and mk.markers[4].text == "pedestrian 0.50"
    objs = outputs.tracked_objects(types, r, 0, "LIDAR_TOP").objects
    assert len(objs) == 2  # the untracked detection is left out
    car, barrier = objs
    assert car.classification[0].label == 1 and barrier.classification[0].label == 0
    v = barrier.kinematics.twist_with_covariance.twist.linear  # (3, 4) m/s at yaw -2 rad, in the object's frame
    c, s = np.cos(-2.0), np.sin(-2.0)
    assert np.allclose([v.x, v.y], [c * 3 + s * 4, -s * 3 + c * 4])
    assert bytes(car.object_id.uuid[:8]) == (7).to_bytes(8, "little")
    for msg, t in (
        (det, "vision_msgs/msg/Detection3DArray"),
        (mk, "visualization_msgs/msg/MarkerArray"),
        (outputs.tracked_objects(types, r, 0, "x"), "autoware_perception_msgs/msg/TrackedObjects"),
        (outputs.diagnostics(types, 0, [("n", 1, "m", "h", {"a": 1})]), "diagnostic_msgs/msg/DiagnosticArray"),
    ):
        payload = types.serialize(msg, t)
        assert types.idl_class(t).deserialize(payload).serialize() == payload, t


def test_a_sample_crosses_the_bus_with_rt_topic_dds_type_name_and_type_hash(types, domain):
    from cyclonedds.builtin import BuiltinDataReader, BuiltinTopicDcpsPublication

    a, b = Bus(domain, types), Bus(domain, types)
    got = []
    b.subscribe("/cam/image", "sensor_msgs/msg/CompressedImage", SENSOR, got.append)
    pub = a.publisher("/cam/image", "sensor_msgs/msg/CompressedImage", SENSOR)
    assert wait_until(lambda: pub.matched() == 1)
    msg = types.make("sensor_msgs/msg/CompressedImage", format="jpeg", data=np.arange(1001, dtype=np.uint8))
    pub.publish(msg)
    assert wait_until(lambda: b.spin_once(0.05) > 0 or got)
    assert got[0].topic == "/cam/image" and got[0].msg.format == "jpeg"
    assert np.array_equal(got[0].msg.data, msg.data)
    from rosbags.typesys import Stores, get_typestore  # decoded by rosbags' own store, as the type it claims

    assert (
        get_typestore(Stores.ROS2_HUMBLE).deserialize_cdr(got[0].payload, "sensor_msgs/msg/CompressedImage").format
        == "jpeg"
    )
    seen = {}
    reader = BuiltinDataReader(b._dp, BuiltinTopicDcpsPublication)
    wait_until(lambda: seen.update({e.topic_name: e for e in reader.take(N=16)}) or "rt/cam/image" in seen, 5)
    ep = seen["rt/cam/image"]
    assert ep.type_name == "sensor_msgs::msg::dds_::CompressedImage_"
    from cyclonedds.qos import Policy

    assert ep.qos[Policy.Userdata].data == f"typehash={types.type_hash('sensor_msgs/msg/CompressedImage')};".encode()
    a.close()
    b.close()


def test_a_reliable_reader_does_not_match_a_best_effort_writer(types, domain):
    a, b = Bus(domain, types), Bus(domain, types)
    b.subscribe("/x", "std_msgs/msg/Header", RELIABLE, lambda r: None)
    best_effort = a.publisher("/x", "std_msgs/msg/Header", SENSOR)
    b.subscribe("/y", "std_msgs/msg/Header", SENSOR, lambda r: None)
    reliable = a.publisher("/y", "std_msgs/msg/Header", LATCHED)
    assert wait_until(lambda: reliable.matched() == 1, 5)  # a best-effort reader takes any writer
    assert best_effort.matched() == 0
    a.close()
    b.close()


def test_bad_domain_interface_and_topic_names_are_refused():
    with pytest.raises(runtime.InputError, match=r"--domain-id: expected a DDS domain id in 0\.\.232, got 400"):
        resolve_domain_id(400)
    os.environ["ROS_DOMAIN_ID"] = "x"
    try:
        with pytest.raises(runtime.InputError, match=r"ROS_DOMAIN_ID: expected a DDS domain id in 0\.\.232, got 'x'"):
            resolve_domain_id(None)
    finally:
        del os.environ["ROS_DOMAIN_ID"]
    with pytest.raises(runtime.InputError, match=r"--interface: expected one of this machine's network interfaces"):
        bus_config("nonexistent0")
    iface, xml = bus_config(None)
    assert f'NetworkInterface name="{iface}"' in xml and "127.0.0.1" in xml and "<AllowMulticast>false" in xml
    with pytest.raises(runtime.InputError, match="expected a ROS topic name"):
        dds_topic("/bad topic")
    assert dds_topic("/sparse4d/detections") == "rt/sparse4d/detections"


# -- the node: equivalence with the bag path ----------------------------------------------------------


def _run(*args, **kw):
    env = {**os.environ, "PYTHONUNBUFFERED": "1", **kw.pop("env", {})}
    return subprocess.Popen([sys.executable, "-m", *map(str, args)], cwd=REPO, env=env, **kw)


@pytest.mark.slow
def test_play_into_the_node_recorded_equals_sparse4d_run_bag_bit_for_bit(scene_bag, domain, tmp_path):
    """sparse4d-bag play --rate 0.25 into two sparse4d-node processes (paper and official tracking, each
    under its namespace), recorded by sparse4d-bag record: every Detection3DArray, decoded by rosbags,
    carries the boxes, scores, labels and track ids of sparse4d-run --bag on the same bag, bit for bit."""
    from rosbags.highlevel import AnyReader

    bag, rig = scene_bag
    env = {"ROS_DOMAIN_ID": str(domain)}
    ref = {}
    for mode in ("paper", "official"):
        out = tmp_path / f"run_{mode}"
        from runtime.apps import run as run_app

        assert (
            run_app.main(
                [
                    "--bag",
                    str(bag),
                    "--bag-rig",
                    str(rig),
                    "--model",
                    "default",
                    "--out",
                    str(out),
                    "--tracking",
                    mode,
                    "--no-bar",
                    "--threads",
                    "1",
                ]
            )
            == 0
        )
        ref[mode] = [json.loads(line) for line in (out / "tracks.jsonl").read_text().splitlines()]
    logs = {m: open(tmp_path / f"node_{m}.log", "w") for m in ("paper", "official")}
    nodes = {
        m: _run(
            "runtime.apps.ros2",
            "--bag-rig",
            rig,
            "--model",
            "default",
            "--tracking",
            m,
            "--namespace",
            f"/{m}",
            "--reliable",
            "--threads",
            "1",
            "--summary-json",
            tmp_path / f"{m}.json",
            env=env,
            stdout=logs[m],
            stderr=subprocess.STDOUT,
        )
        for m in ("paper", "official")
    }
    topics = [f"/{m}/sparse4d/detections" for m in ("paper", "official")] + ["/paper/sparse4d/markers", "/diagnostics"]
    rec_log = tmp_path / "record.log"
    recorder = _run(
        "runtime.apps.bag", "record", tmp_path / "rec.mcap", "--topics", *topics, env=env, stderr=open(rec_log, "w")
    )
    try:
        # the nodes are up once the recorder has found their outputs and made its readers; then play starts
        assert wait_until(
            lambda: rec_log.exists() and all(f"/{m}/sparse4d/detections (" in rec_log.read_text() for m in nodes), 120
        ), rec_log.read_text()
        player = subprocess.run(
            [
                sys.executable,
                "-m",
                "runtime.apps.bag",
                "play",
                str(bag),
                "--rate",
                "0.25",
                "--reliable",
                "--wait-for-readers",
                "20",
            ],
            cwd=REPO,
            env={**os.environ, **env},
            capture_output=True,
            text=True,
            timeout=180,
        )
        assert player.returncode == 0, player.stderr
        time.sleep(2.0)  # the last frame runs and its outputs reach the recorder
    finally:
        for p in (*nodes.values(), recorder):
            p.send_signal(signal.SIGINT)
        codes = {name: p.wait(timeout=60) for name, p in (*nodes.items(), ("record", recorder))}
    assert codes == {"paper": 0, "official": 0, "record": 0}, (codes, rec_log.read_text())
    for m in nodes:
        summary = json.loads((tmp_path / f"{m}.json").read_text())["scene.bag_rig.json"]
        assert summary["frames"] == FRAMES and summary["dropped"] == 0 and summary["missing_camera_frames"] == 0, (
            summary
        )
    types = MessageTypes("humble")
    got = {m: [] for m in nodes}
    with AnyReader([tmp_path / "rec.mcap"]) as reader:
        assert {c.topic: c.msgtype for c in reader.connections}[
            "/paper/sparse4d/detections"
        ] == "vision_msgs/msg/Detection3DArray"
        for c, _, raw in reader.messages():
            msg = types.deserialize(raw, c.msgtype)  # every payload decodes as the type it claims
            assert msg.__msgtype__ == c.msgtype
            if c.topic.endswith("/detections"):
                got[c.topic.split("/")[1]].append(msg)
    for m in nodes:
        assert len(got[m]) == FRAMES, m
        for line, det in zip(ref[m], got[m]):
            stamp = det.header.stamp.sec * 1_000_000_000 + det.header.stamp.nanosec
            assert stamp == line["stamp_ns"] and det.header.frame_id == "LIDAR_TOP"
            boxes = np.asarray(line["boxes"])
            centre = [
                [d.bbox.center.position.x, d.bbox.center.position.y, d.bbox.center.position.z] for d in det.detections
            ]
            size = [[d.bbox.size.x, d.bbox.size.y, d.bbox.size.z] for d in det.detections]
            assert np.array_equal(np.asarray(centre).reshape(-1, 3), boxes[:, :3])
            assert np.array_equal(np.asarray(size).reshape(-1, 3), boxes[:, 3:6])
            assert [d.results[0].hypothesis.score for d in det.detections] == line["scores"]
            assert [d.results[0].hypothesis.class_id for d in det.detections] == line["names"]
            assert [int(d.id) if d.id else -1 for d in det.detections] == line["track_ids"]


# -- the node: live behaviour --------------------------------------------------------------------------


def test_a_stream_faster_than_the_engine_is_dropped_and_counted_with_the_queue_bounded(engine, scene_bag, domain):
    options = NodeOptions(reliable=True, max_queue=2)

    def feed(feeder, node):
        feeder.send(period_s=0.02)  # 6 frames in 0.12 s; the engine takes over 0.3 s a frame
        wait_until(lambda: node.rigs[0].sync.open_sets == 0 and len(node.rigs[0].sync) == 0, 30)

    node, live = run_node(SlowEngine(engine, 0.3), scene_bag, domain, options, feed)
    s = live.summary()
    assert node.error is None
    assert s["queue_max"] <= 2 and s["dropped"] > 0
    assert s["frames"] + s["dropped"] == FRAMES, s  # every anchor ran or was counted as dropped
    # the latency bound in frames: a set taken has at most the queue and the one open set after it
    assert 1 <= s["max_frames_behind"] <= options.max_queue + 1, s


def test_a_camera_that_stops_is_masked_reported_missing_and_comes_back(engine, scene_bag, domain):
    """Frames 2-4 come without CAM_BACK: they run with it masked; once its last image is older than the
    camera timeout the diagnostics report it missing (WARN), and not once its images are back."""
    options = NodeOptions(reliable=True, camera_timeout_s=0.5, max_queue=QUEUE_ALL)
    seen = []

    def feed(feeder, node):
        rig = node.rigs[0]
        feeder.send(frames={0, 1})
        assert wait_until(lambda: rig.live.frames >= 1)
        feeder.send(frames={2, 3, 4}, edit=lambda t, typ, p: None if t == "/CAM_BACK/image_rect_compressed" else p)
        assert wait_until(lambda: rig.live.received["CAM_FRONT"] == 5)
        # a moment past the timeout after CAM_BACK's last image; every other camera was heard after it
        later = rig.live.last_seen["CAM_BACK"] + options.camera_timeout_s + 0.01
        assert min(rig.live.last_seen[n] for n in rig.bag_rig.names if n != "CAM_BACK") > rig.live.last_seen["CAM_BACK"]
        seen.append(node.statuses(later))
        feeder.send(frames={5})
        assert wait_until(lambda: rig.live.received["CAM_BACK"] == 3 and rig.live.frames >= FRAMES - 1)
        seen.append(node.statuses(max(rig.live.last_seen.values())))

    node, live = run_node(engine, scene_bag, domain, options, feed)
    assert node.error is None
    ((_, level, message, _, values),) = seen[0]
    assert (level, values["missing_cameras"]) == (1, "CAM_BACK") and message == "cameras missing: CAM_BACK"
    ((_, level, message, _, values),) = seen[1]
    assert (level, values["missing_cameras"], message) == (0, "", "running")
    assert live.stats.sync.missing["CAM_BACK"] >= 2 and live.stats.sync.missing["CAM_FRONT_LEFT"] == 0


def test_a_looped_recording_resets_the_bank_and_counts_the_resets(engine, scene_bag, domain):
    bag, rig = scene_bag
    types = MessageTypes("humble")
    node_bus, play_bus = Bus(domain, types), Bus(domain, types)
    node = Node(
        engine,
        [("", "rig", BagRig.from_json(rig))],
        node_bus,
        NodeOptions(reliable=True, max_queue=QUEUE_ALL),
        log=lambda line: None,
    )
    node.start()
    stop = threading.Event()
    player = threading.Thread(
        target=play,
        args=(bag, play_bus),
        kwargs={"rate": 4.0, "loop": True, "reliable": True, "stop": stop, "wait_for_readers_s": 10},
    )
    player.start()
    try:
        assert wait_until(lambda: node.rigs[0].live.frames >= 2 * FRAMES + 1, 60)
    finally:
        stop.set()
        player.join(timeout=30)
        node.stop()
        play_bus.close()
    assert node.rigs[0].live.resets >= 1 and node.rigs[0].sync.stats.anchor_resets >= 1
    assert node.error is None


def test_images_that_do_not_decode_are_counted_logged_once_per_topic_and_the_node_goes_on(
    engine, scene_bag, domain, types
):

    def damage(topic, typ, payload):
        if topic == "/CAM_BACK/image_rect_compressed":  # a truncated JPEG
            msg = types.deserialize(payload, typ)
            msg.data = msg.data[:64]
            return types.serialize(msg, typ)
        if topic == "/CAM_FRONT_LEFT/image_rect_compressed":  # another encoding than the bag rig says
            msg = types.deserialize(payload, typ)
            msg.format = "png"
            return types.serialize(msg, typ)
        return payload

    def feed(feeder, node):
        feeder.send(edit=damage)
        assert wait_until(lambda: node.rigs[0].live.frames >= FRAMES - 1)

    node, live = run_node(engine, scene_bag, domain, NodeOptions(reliable=True, max_queue=QUEUE_ALL), feed)
    assert node.error is None and live.live.frames >= FRAMES - 1
    assert live.live.refused["CAM_FRONT_LEFT"] == FRAMES and live.stats.undecodable["CAM_BACK"] >= FRAMES - 1
    assert sum("/CAM_FRONT_LEFT/image_rect_compressed" in line for line in node.logs) == 1


def test_a_camera_info_with_zero_focal_length_is_the_bag_paths_line(engine, scene_bag, domain, types):

    def zero_fx(topic, typ, payload):
        if topic == "/CAM_BACK/camera_info":
            msg = types.deserialize(payload, typ)
            msg.k = msg.k.copy()
            msg.k[0] = 0.0
            return types.serialize(msg, typ)
        return payload

    def feed(feeder, node):
        feeder.send(frames={0}, edit=zero_fx)
        wait_until(lambda: node.error is not None, 10)

    node, _ = run_node(engine, scene_bag, domain, NodeOptions(reliable=True, max_queue=QUEUE_ALL), feed)
    assert "/CAM_BACK/camera_info (CAM_BACK): expected positive focal lengths in K, got fx = 0" in str(node.error)


def test_an_image_that_disagrees_with_its_camera_info_stops_the_node_with_the_bag_paths_line(
    engine, scene_bag, domain, types
):
    def wider(topic, typ, payload):
        if topic == "/CAM_BACK/camera_info":
            msg = types.deserialize(payload, typ)
            msg.width += 16
            return types.serialize(msg, typ)
        return payload

    def feed(feeder, node):
        feeder.send(frames={0, 1}, edit=wider)
        wait_until(lambda: node.error is not None, 10)

    node, _ = run_node(engine, scene_bag, domain, NodeOptions(reliable=True, max_queue=QUEUE_ALL), feed)
    h, w = IMAGE_SIZE
    assert f"an image of {h}x{w} disagrees with its CameraInfo ({h}x{w + 16})" in str(node.error)


def test_several_rigs_run_in_one_node_each_under_its_namespace(engine, scene_bag, domain, tmp_path):
    """Two bag rigs of one process: one Engine, a Session and a thread each, outputs under /a and /b."""
    bag, rig = scene_bag
    paths = [tmp_path / "a.bag_rig.json", tmp_path / "b.bag_rig.json"]
    for p in paths:
        p.write_text(rig.read_text())
    types = MessageTypes("humble")
    node_bus, feed_bus = Bus(domain, types), Bus(domain, types)
    rigs = [(ros2_app.namespace_of(p), p.name, BagRig.from_json(p)) for p in paths]
    node = Node(engine, rigs, node_bus, NodeOptions(reliable=True, max_queue=QUEUE_ALL), log=lambda line: None)
    got: dict[str, list] = {"/a/sparse4d/detections": [], "/b/sparse4d/detections": []}
    for topic in got:
        feed_bus.subscribe(topic, "vision_msgs/msg/Detection3DArray", RELIABLE, lambda r: got[r.topic].append(r.msg))
    node.start()
    feeder = Feeder(feed_bus, bag_messages(bag))
    feeder.wait_matched()
    assert wait_until(lambda: all(r.pub_detections.matched() for r in node.rigs), 10)  # the outputs reach us
    feeder.send()
    try:
        done = wait_until(lambda: feed_bus.spin_once(0.05) >= 0 and all(len(v) == FRAMES for v in got.values()), 60)
        assert done, ({k: len(v) for k, v in got.items()}, [r.live.frames for r in node.rigs])
    finally:
        node.stop()
        feed_bus.close()
    assert [r.topics["detections"] for r in node.rigs] == list(got)
    for a, b in zip(*got.values()):  # the same input through two Sessions: the same detections
        assert [d.bbox.center.position.x for d in a.detections] == [d.bbox.center.position.x for d in b.detections]
        assert [d.id for d in a.detections] == [d.id for d in b.detections]


def test_a_tf_chain_that_does_not_connect_names_both_frames_after_the_wait(engine, scene_bag, domain, types):

    def remount(topic, typ, payload):
        if topic == "/tf_static":
            msg = types.deserialize(payload, typ)
            for ts in msg.transforms:
                if ts.child_frame_id == "CAM_BACK":
                    ts.header.frame_id = "rear_mount"
            return types.serialize(msg, typ)
        return payload

    def feed(feeder, node):
        feeder.send(frames={0, 1}, edit=remount)
        wait_until(lambda: node.error is not None, 10)

    node, _ = run_node(engine, scene_bag, domain, NodeOptions(reliable=True, wait_s=1.0, max_queue=QUEUE_ALL), feed)
    assert isinstance(node.error, runtime.InputError)
    assert "no complete rig within --wait 1 s" in str(node.error)
    assert "no tf chain connects 'base_link' and 'CAM_BACK'" in str(node.error)


# -- the node's command line ------------------------------------------------------------------------


def test_camera_info_that_never_comes_is_one_line_naming_the_topics_and_exit_2(scene_bag, domain):
    _, rig = scene_bag
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "runtime.apps.ros2",
            "--bag-rig",
            str(rig),
            "--model",
            "default",
            "--wait",
            "1",
            "--domain-id",
            str(domain),
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    errors = [line for line in p.stderr.splitlines() if "error" in line]
    assert p.returncode == 2 and len(errors) == 1, p.stderr
    assert "no complete rig within --wait 1 s: still waiting for CameraInfo on ['/CAM_FRONT/camera_info'" in errors[0]


def test_sigterm_ends_the_node_with_its_summary_and_exit_0(scene_bag, domain):
    _, rig = scene_bag
    p = _run(
        "runtime.apps.ros2",
        "--bag-rig",
        rig,
        "--model",
        "default",
        "--domain-id",
        domain,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        lines = []
        for line in p.stderr:  # wait until it is on the bus
            lines.append(line)
            if "publishing" in line:
                break
        p.send_signal(signal.SIGTERM)
        rest = p.communicate(timeout=60)[1]
    finally:
        p.kill()
    assert p.returncode == 0, "".join(lines) + rest
    assert "scene.bag_rig.json: 0 frames, 0 dropped" in rest


@pytest.mark.parametrize(
    "argv, line",
    [
        (["--ros-distro", "rolling"], "--ros-distro: expected one of ['humble', 'jazzy'], got 'rolling'"),
        (["--interface", "nonexistent0"], "--interface: expected one of this machine's network interfaces"),
        (["--domain-id", "999"], "--domain-id: expected a DDS domain id in 0..232, got 999"),
        (["--namespace", "/bad ns"], "expected a ROS topic name"),
    ],
)
def test_bad_node_arguments_are_one_line_and_exit_2(scene_bag, capsys, argv, line):
    _, rig = scene_bag
    assert ros2_app.node_main(["--bag-rig", str(rig), "--model", "default", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("sparse4d-node: error: ") and line in err[0], err


def test_without_the_ros2_extra_the_line_names_the_pip_command(scene_bag):
    _, rig = scene_bag
    code = (
        "import sys; sys.modules['cyclonedds'] = None\n"
        "from runtime.apps.ros2 import node_main\n"
        f"sys.exit(node_main(['--bag-rig', {str(rig)!r}, '--model', 'default']))"
    )
    p = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stderr
    assert (
        "sparse4d-node needs the ros2 extra (cyclonedds is not installed: pip install 'sparse4d-edge[ros2]')"
        in p.stderr
    )


def test_record_takes_up_a_topic_whose_writer_comes_later_and_writes_a_rosbag2_mcap(types, domain, tmp_path):
    from rosbags.highlevel import AnyReader

    from runtime.ros2.play import record

    rec_bus, pub_bus = Bus(domain, types), Bus(domain, types)
    stop, out = threading.Event(), tmp_path / "late.mcap"
    stats = {}
    t = threading.Thread(
        target=lambda: stats.update(s=record(out, rec_bus, ["/early", "/late"], stop=stop, discover_s=0.5))
    )
    early = pub_bus.publisher("/early", "std_msgs/msg/String", RELIABLE)
    t.start()
    time.sleep(1.0)  # past discover_s: the recorder runs with /early only
    late = pub_bus.publisher("/late", "std_msgs/msg/String", RELIABLE)
    assert wait_until(lambda: early.matched() and late.matched(), 10)
    for k in range(3):
        early.publish(types.make("std_msgs/msg/String", data=f"e{k}"))
        late.publish(types.make("std_msgs/msg/String", data=f"l{k}"))
    time.sleep(0.5)
    stop.set()
    t.join(timeout=30)
    assert stats["s"].written == {"/early": 3, "/late": 3} and stats["s"].unheard == []
    with AnyReader([out]) as reader:
        got = [(c.topic, reader.deserialize(raw, c.msgtype).data) for c, _, raw in reader.messages()]
    assert sorted(got) == sorted([("/early", f"e{k}") for k in range(3)] + [("/late", f"l{k}") for k in range(3)])
    rec_bus.close()
    pub_bus.close()


def test_play_refuses_a_ros1_bag_with_the_command_that_converts_it(tmp_path, domain, capsys):
    bag = tmp_path / "x.bag"
    bag.write_bytes(b"#ROSBAG V2.0\n")
    assert bag_app.main(["play", str(bag), "--domain-id", str(domain)]) == 2
    assert "is a ROS 1 bag; play sends ROS 2 messages: convert it first (rosbags-convert" in capsys.readouterr().err
