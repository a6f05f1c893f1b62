"""runtime.viz and the viewer flags: --mcap (Foxglove MCAP), --foxglove (live WebSocket) and --rerun (.rrd).

Everything written is read back with the readers of the formats themselves: the `mcap` reader with
protobuf decoding the messages by the schemas stored in the file, a loopback WebSocket client written
here (RFC 6455 on a plain socket) speaking Foxglove's protocol, and rerun's own RrdReader. The expected
values come from the run's own outputs (OUT/scenes/<scene>.json and the nuScenes JSON), the dataset's
tables read here as JSON, and the demo's saved frames; never from runtime.viz.

The model is the shipped default (runtime.default_model_dir()); the dataset is drawn by runtime.sim
(2 scenes x 3 keyframes at 225x400); the demo runs 2 frames of its validation scene.
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import socket
import struct
import subprocess
import sys
import time
from decimal import Decimal
from pathlib import Path

import cv2
import numpy as np
import pytest

import runtime
from runtime.nuscenes_io import CLASS_NAMES, CLASS_RANGE, TRACKING_DROPPED

pytest.importorskip("foxglove", reason="the viewer tests need the viz extra (foxglove-sdk)")
pytest.importorskip("rerun", reason="the viewer tests need the viz extra (rerun-sdk)")
pytest.importorskip("mcap", reason="reading the MCAP back needs the viz extra (mcap)")
pytest.importorskip("google.protobuf", reason="decoding Foxglove's protobuf messages needs the viz extra (protobuf)")

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory  # noqa: E402
from mcap.decoder import DecoderFactory  # noqa: E402
from mcap.reader import make_reader  # noqa: E402

from runtime.apps import demo, run  # noqa: E402
from runtime.viz import ChannelNames, FoxgloveServer, McapRecorder, ViewFrame, open_recorders  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
EXTRA_LINE = "pip install 'sparse4d-edge[viz]'"


@pytest.fixture(scope="module")
def model_dir() -> Path:
    d = runtime.default_model_dir()
    if d is None:
        pytest.skip("this install ships no default model (runtime.default_model_dir() is None)")
    return d


# --- reading back ------------------------------------------------------------------------------


def message_class(schema_name: str, file_descriptor_set: bytes):
    """The protobuf class of `schema_name` from a serialized FileDescriptorSet (as MCAP and Foxglove's
    WebSocket carry it)."""
    pool = descriptor_pool.DescriptorPool()
    for fd in descriptor_pb2.FileDescriptorSet.FromString(file_descriptor_set).file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


class Protobuf(DecoderFactory):
    def decoder_for(self, message_encoding, schema):
        if message_encoding != "protobuf" or schema is None or schema.encoding != "protobuf":
            return None
        cls = message_class(schema.name, schema.data)
        return cls.FromString


def read_mcap(path) -> tuple[dict[str, list], dict[str, str], list]:
    """({topic: [(log_time, decoded message)] in log-time order}, {topic: schema name}, metadata records)."""
    by_topic: dict[str, list] = {}
    schemas: dict[str, str] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[Protobuf()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
            by_topic.setdefault(channel.topic, []).append((message.log_time, decoded))
            schemas[channel.topic] = schema.name
        f.seek(0)
        metadata = list(make_reader(f).iter_metadata())
    return by_topic, schemas, metadata


def quat_matrix(q) -> np.ndarray:
    """[3, 3] rotation of a unit quaternion with fields x, y, z, w (or a [w, x, y, z] list)."""
    if isinstance(q, (list, tuple, np.ndarray)):
        w, x, y, z = q
    else:
        x, y, z, w = q.x, q.y, q.z, q.w
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def tf_matrix(t) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = quat_matrix(t.rotation)
    m[:3, 3] = [t.translation.x, t.translation.y, t.translation.z]
    return m


def stamp_of(msg) -> int:
    return msg.timestamp.seconds * 1_000_000_000 + msg.timestamp.nanos


def wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def entity_boxes(update) -> dict:
    """{entity id: (position [3], size [3], yaw, metadata dict, text)} of a decoded SceneUpdate."""
    out = {}
    for e in update.entities:
        cube = e.cubes[0]
        q = cube.pose.orientation
        yaw = np.arctan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z))
        p, s = cube.pose.position, cube.size
        meta = {kv.key: kv.value for kv in e.metadata}
        out[e.id] = (np.array([p.x, p.y, p.z]), np.array([s.x, s.y, s.z]), yaw, meta, e.texts[0].text, e.frame_id)
    return out


# --- the dataset run (sparse4d-run --mcap --rerun) ---------------------------------------------


@pytest.fixture(scope="module")
def syn(tmp_path_factory) -> Path:
    from runtime.sim.dataset import write_dataset

    root = tmp_path_factory.mktemp("syn")
    write_dataset(root, scenes=2, frames_per_scene=3, seed=2, val_scenes=1, image_size=(225, 400), progress=False)
    return root


def tables(root: Path) -> dict:
    folder = next(p for p in root.iterdir() if p.name.startswith("v1.0"))
    return {
        n: {r["token"]: r for r in json.loads((folder / f"{n}.json").read_text())}
        for n in ("sample", "sample_data", "calibrated_sensor", "sensor")
    }


@pytest.fixture(scope="module")
def dataset_run(syn, model_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    mcap, rrd = out / "viz" / "run.mcap", out / "viz" / "run.rrd"
    rc = run.main(["--data", str(syn), "--model", str(model_dir), "--out", str(out / "out"), "--no-bar",
                   "--mcap", str(mcap), "--rerun", str(rrd)])  # fmt: skip
    assert rc == 0
    scenes = [json.loads(p.read_text()) for p in sorted((out / "out" / "scenes").glob("*.json"))]
    samples = [s for scene in sorted(scenes, key=lambda d: d["samples"][0]["timestamp"]) for s in scene["samples"]]
    scene_of = {s["token"]: scene["scene"] for scene in scenes for s in scene["samples"]}
    return dict(out=out / "out", mcap=mcap, rrd=rrd, samples=samples, scene_of=scene_of, tables=tables(syn), root=syn)


def test_dataset_mcap_boxes_ids_and_stamps_equal_the_scene_files(dataset_run):
    samples, t = dataset_run["samples"], dataset_run["tables"]
    by_topic, schemas, _ = read_mcap(dataset_run["mcap"])
    assert schemas["/sparse4d/detections"] == "foxglove.SceneUpdate"
    updates = by_topic["/sparse4d/detections"]
    assert len(updates) == len(samples) == 6
    assert sum(len(s["boxes"]) for s in samples) > 20, "the trained model should find boxes in its own world"
    for (log_time, update), s in zip(updates, samples):
        want_ns = t["sample"][s["token"]]["timestamp"] * 1000  # the table's integer microseconds
        assert log_time == want_ns and abs(s["timestamp"] * 1e9 - want_ns) < 1e3
        assert [d.type for d in update.deletions] == [1] and stamp_of(update.deletions[0]) == want_ns  # ALL
        got = entity_boxes(update)
        assert len(got) == len(s["boxes"])
        for box, tid, label, score in zip(s["boxes"], s["track_ids"], s["labels"], s["scores"]):
            pos, size, yaw, meta, text, frame_id = got[f"track-{tid}"]
            assert frame_id == "lidar"
            np.testing.assert_allclose(pos, box[:3], atol=1e-9)
            np.testing.assert_allclose(size, box[3:6], atol=1e-9)
            assert abs(wrap(yaw - box[6])) < 1e-9
            assert meta["track_id"] == str(tid) and meta["class"] == CLASS_NAMES[label]
            assert text == f"{CLASS_NAMES[label]} {tid} {score:.2f}"
        for e in update.entities:
            assert stamp_of(e) == want_ns


def test_dataset_mcap_tf_images_and_calibration_come_from_the_tables(dataset_run):
    samples, t = dataset_run["samples"], dataset_run["tables"]
    by_topic, schemas, metadata = read_mcap(dataset_run["mcap"])
    assert schemas["/tf"] == "foxglove.FrameTransforms"
    channel_of_calib = {tok: t["sensor"][c["sensor_token"]]["channel"] for tok, c in t["calibrated_sensor"].items()}
    sd_by = {
        (sd["sample_token"], channel_of_calib[sd["calibrated_sensor_token"]]): sd for sd in t["sample_data"].values()
    }
    assert len(by_topic["/tf"]) == len(samples)
    for (log_time, msg), s in zip(by_topic["/tf"], samples):
        links = {(x.parent_frame_id, x.child_frame_id): x for x in msg.transforms}
        assert set(links) == {("map", "base_link"), ("base_link", "lidar"), *(("base_link", c) for c in CAMERAS)}
        np.testing.assert_allclose(tf_matrix(links["map", "base_link"]), s["ego2global"], atol=1e-9)
        np.testing.assert_allclose(tf_matrix(links["base_link", "lidar"]), s["lidar2ego"], atol=1e-9)
        for cam in CAMERAS:
            calib = t["calibrated_sensor"][sd_by[s["token"], cam]["calibrated_sensor_token"]]
            link = links["base_link", cam]
            translation = [link.translation.x, link.translation.y, link.translation.z]
            np.testing.assert_allclose(translation, calib["translation"], atol=1e-9)
            np.testing.assert_allclose(quat_matrix(link.rotation), quat_matrix(calib["rotation"]), atol=1e-9)
            assert stamp_of(link) == log_time
    for cam in CAMERAS:
        images = by_topic[f"/{cam}/image_rect_compressed"]
        infos = by_topic[f"/{cam}/camera_info"]
        assert schemas[f"/{cam}/image_rect_compressed"] == "foxglove.CompressedImage"
        assert schemas[f"/{cam}/camera_info"] == "foxglove.CameraCalibration"
        assert len(images) == len(infos) == len(samples)
        for (log_time, img), (_, info), s in zip(images, infos, samples):
            sd = sd_by[s["token"], cam]
            calib = t["calibrated_sensor"][sd["calibrated_sensor_token"]]
            assert log_time == t["sample"][s["token"]]["timestamp"] * 1000 == stamp_of(img)
            assert img.format == "jpeg" and img.frame_id == cam
            assert img.data == (dataset_run["root"] / sd["filename"]).read_bytes()  # the original file, not re-encoded
            assert (info.width, info.height) == (sd["width"], sd["height"]) and info.frame_id == cam
            np.testing.assert_allclose(np.reshape(info.K, (3, 3)), calib["camera_intrinsic"], atol=1e-9)
            np.testing.assert_allclose(np.reshape(info.P, (3, 4))[:, :3], calib["camera_intrinsic"], atol=1e-9)
    scenes = [m for m in metadata if m.name == "scene"]
    assert [m.metadata["name"] for m in scenes] == ["synth-0000", "synth-0001"]
    assert [int(m.metadata["frames"]) for m in scenes] == [3, 3]
    assert int(scenes[1].metadata["first_stamp_ns"]) == t["sample"][samples[3]["token"]]["timestamp"] * 1000


def test_dataset_mcap_annotations_outline_boxes_where_they_project(dataset_run):
    from runtime.dataset import NuScenesDataset

    by_topic, schemas, _ = read_mcap(dataset_run["mcap"])
    ds = NuScenesDataset(dataset_run["root"])
    checked = 0
    for cam_index, cam in enumerate(CAMERAS):
        notes = by_topic[f"/{cam}/annotations"]
        assert schemas[f"/{cam}/annotations"] == "foxglove.ImageAnnotations"
        assert len(notes) == len(dataset_run["samples"])
        for (log_time, note), s in zip(notes, dataset_run["samples"]):
            kf = ds.keyframe(s["token"])
            h, w = cv2.imread(kf.image_paths[cam_index]).shape[:2]
            hulls = []
            for ann in note.points:
                assert ann.type == 4  # LINE_LIST
                pts = np.array([[p.x, p.y] for p in ann.points])
                assert len(pts) % 2 == 0 and len(pts)
                assert (pts >= 0).all() and (pts[:, 0] <= w - 1).all() and (pts[:, 1] <= h - 1).all()
                hulls.append((pts.min(axis=0), pts.max(axis=0)))
            assert len(note.texts) == len(note.points) and stamp_of(note) == log_time
            # A box whose centre projects well inside the image (every corner in front) is outlined there.
            for box in s["boxes"]:
                c = kf.lidar2img[cam_index] @ np.array([*box[:3], 1.0])
                if c[2] < 2.0:
                    continue
                u, v = c[:2] / c[2]
                if 10 < u < w - 10 and 10 < v < h - 10:
                    assert any((lo <= (u, v)).all() and ((u, v) <= hi).all() for lo, hi in hulls), (cam, s["token"])
                    checked += 1
    assert checked >= 5


def rrd_rows(path) -> dict[str, list[dict]]:
    """{entity path: rows (dicts of column -> value) over all chunks, sorted by the frame timeline}."""
    from rerun.chunk import RrdReader

    rows: dict[str, list[dict]] = {}
    for chunk in RrdReader(path).stream():
        batch = chunk.to_record_batch()
        names = batch.schema.names
        for i in range(batch.num_rows):
            row = {}
            for name in names:
                col = batch.column(name)
                if name == "stamp":
                    row[name] = col.cast("int64")[i].as_py()
                elif not name.startswith("rerun.") and name != "log_time":
                    row[name] = col[i].as_py()
            rows.setdefault(chunk.entity_path, []).append(row)
    for v in rows.values():
        v.sort(key=lambda r: r.get("frame", -1))
    return rows


def test_dataset_rrd_box_counts_ids_and_stamps_per_frame_equal_the_run(dataset_run):
    samples, t = dataset_run["samples"], dataset_run["tables"]
    rows = rrd_rows(dataset_run["rrd"])
    boxes = rows["/map/base_link/lidar/boxes"]
    assert [r["frame"] for r in boxes] == list(range(len(samples)))
    assert [len(r["Boxes3D:centers"]) for r in boxes] == [len(s["boxes"]) for s in samples]
    for r, s in zip(boxes, samples):
        assert r["stamp"] == t["sample"][s["token"]]["timestamp"] * 1000
        np.testing.assert_allclose(
            np.array(r["Boxes3D:centers"]).reshape(-1, 3), np.array(s["boxes"])[:, :3], atol=1e-5
        )
        assert r["Boxes3D:class_ids"] == s["labels"]
        assert r["track_id"] == s["track_ids"]
    counts = [r["Scalars:scalars"] for r in rows["/metrics/detections"]]
    assert counts == [[float(len(s["boxes"]))] for s in samples]
    for cam in CAMERAS:
        images = [r for r in rows[f"/map/base_link/lidar/{cam}/image"] if r.get("EncodedImage:blob") is not None]
        assert len(images) == len(samples)
        decoded = cv2.imdecode(np.array(images[0]["EncodedImage:blob"][0], np.uint8), cv2.IMREAD_COLOR)
        assert decoded.shape == (225, 400, 3)
    poses = rows["/map/base_link"]
    assert len(poses) == len(samples)
    np.testing.assert_allclose(
        [p["Transform3D:translation"][0] for p in poses], [np.array(s["ego2global"])[:3, 3] for s in samples], atol=1e-3
    )


def test_an_interrupted_run_leaves_no_mcap_and_no_rrd(syn, model_dir, tmp_path, capsys):
    broken = tmp_path / "broken"
    shutil.copytree(syn, broken)
    t = tables(broken)
    last = max(t["sample"].values(), key=lambda s: s["timestamp"])  # a keyframe of the second scene
    victim = next(
        sd
        for sd in t["sample_data"].values()
        if sd["sample_token"] == last["token"] and sd["filename"].endswith(".jpg")
    )
    (broken / victim["filename"]).unlink()
    mcap, rrd = tmp_path / "v" / "run.mcap", tmp_path / "v" / "run.rrd"
    rc = run.main(["--data", str(broken), "--model", str(model_dir), "--out", str(tmp_path / "out"), "--no-bar",
                   "--mcap", str(mcap), "--rerun", str(rrd)])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 2 and "missing image" in err
    assert (tmp_path / "out" / "scenes" / "synth-0000.json").is_file()  # the finished scene is kept ...
    assert not mcap.exists() and not rrd.exists()  # ... but no viewer file of a part of the run
    assert sorted(p.name for p in mcap.parent.iterdir()) == []  # and no temporary either


# --- the demo (sparse4d-demo --mcap --rerun) ---------------------------------------------------


@pytest.fixture(scope="module")
def demo_run(model_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    rc = demo.main(["--frames", "2", "--out", str(out / "out"), "--save-inputs",
                    "--mcap", str(out / "demo.mcap"), "--rerun", str(out / "demo.rrd")])  # fmt: skip
    assert rc == 0
    return out


def test_demo_mcap_boxes_in_the_global_frame_equal_the_tracking_json(demo_run):
    out = demo_run / "out"
    frames = json.loads((out / "inputs" / "frames.json").read_text(), parse_float=Decimal)["frames"]
    tracking = json.loads((out / "tracking_nusc.json").read_text())["results"]
    by_topic, _, _ = read_mcap(demo_run / "demo.mcap")
    updates, tfs = by_topic["/sparse4d/detections"], by_topic["/tf"]
    assert len(updates) == len(tfs) == len(frames) == 2
    matched = 0
    for (log_time, update), (tf_time, tf), fr in zip(updates, tfs, frames):
        token = fr.get("sample_token")
        assert log_time == tf_time == int(fr["timestamp"] * 1_000_000_000)  # the decimal written, to the ns
        links = {(x.parent_frame_id, x.child_frame_id): tf_matrix(x) for x in tf.transforms}
        lidar2ego, ego2global = links["base_link", "lidar"], links["map", "base_link"]
        entries = {e["tracking_id"]: e for e in tracking[token]}
        cubes = entity_boxes(update)
        assert {f"track-{k}" for k in entries} <= set(cubes)
        for name, (pos, size, _yaw, meta, _text, _frame) in cubes.items():
            ego = lidar2ego @ [*pos, 1.0]
            cls = meta["class"]
            kept = cls not in TRACKING_DROPPED and np.hypot(ego[0], ego[1]) <= CLASS_RANGE[cls]
            assert (meta["track_id"] in entries) == kept, (name, cls)
            if kept:
                e = entries[meta["track_id"]]
                np.testing.assert_allclose((ego2global @ ego)[:3], e["translation"], atol=1e-6)
                np.testing.assert_allclose([size[1], size[0], size[2]], e["size"], atol=1e-6)  # nuScenes wlh
                matched += 1
    assert matched >= 5
    for cam in CAMERAS:
        images = by_topic[f"/{cam}/image_rect_compressed"]
        assert len(images) == 2
        assert cv2.imdecode(np.frombuffer(images[0][1].data, np.uint8), cv2.IMREAD_COLOR).shape == (900, 1600, 3)


def test_demo_rrd_has_a_box_row_per_frame(demo_run):
    frames = json.loads((demo_run / "out" / "inputs" / "frames.json").read_text(), parse_float=Decimal)["frames"]
    by_topic, _, _ = read_mcap(demo_run / "demo.mcap")
    rows = rrd_rows(demo_run / "demo.rrd")
    boxes = rows["/map/base_link/lidar/boxes"]
    assert [r["stamp"] for r in boxes] == [int(f["timestamp"] * 1_000_000_000) for f in frames]
    assert [len(r["Boxes3D:centers"]) for r in boxes] == [len(u.entities) for _, u in by_topic["/sparse4d/detections"]]
    assert len(rows["/bev/boxes"]) == 2 and len(rows["/metrics/latency_ms"]) == 2


# --- one set of topic names: docs/viewers.md's table against what each path writes ---------------


def documented_topics() -> dict[str, dict]:
    """{topic: {"schema", "demo and dataset run", "bag run"}} of the topic table in docs/viewers.md,
    <CAM> expanded to the six cameras."""
    page = (REPO / "docs" / "viewers.md").read_text()
    head = "| topic | schema | demo and dataset run | bag run | content |"
    assert head in page, "docs/viewers.md has no topic table with a column per path"
    rows = page.split(head, 1)[1].split("\n\n", 1)[0].strip().splitlines()[1:]
    columns = [c.strip() for c in head.strip("|").split("|")]
    out = {}
    for row in rows:
        cells = dict(zip(columns, (c.strip() for c in row.strip().strip("|").split(" | "))))
        topic, schema = cells["topic"].strip("`"), cells["schema"].strip("`")
        for cam in CAMERAS if "<CAM>" in topic else [None]:
            out[topic.replace("<CAM>", cam) if cam else topic] = {**cells, "schema": schema}
    assert len(out) > 5
    return out


def expected_topics(column: str, lidar2ego_given: bool = False) -> dict[str, str]:
    """{topic: schema} that the page says the path of `column` writes."""
    out = {}
    for topic, cells in documented_topics().items():
        said = cells[column]
        assert said in ("yes", "no", "when the bag rig gives `lidar2ego`"), f"docs/viewers.md: {topic}: {said!r}"
        if said == "yes" or (said != "no" and lidar2ego_given):
            out[topic] = cells["schema"]
    return out


def assert_no_empty_transforms(by_topic: dict, schemas: dict) -> None:
    for topic, schema in schemas.items():
        if schema == "foxglove.FrameTransforms":
            assert by_topic[topic] and all(len(m.transforms) > 0 for _, m in by_topic[topic]), topic


def test_each_path_writes_the_topics_docs_viewers_md_lists(dataset_run, demo_run, syn, tmp_path):
    pytest.importorskip("rosbags", reason="the bag run needs the bags extra (pip install 'sparse4d-edge[bags]')")
    from runtime.apps import bag as bag_app

    for path in (dataset_run["mcap"], demo_run / "demo.mcap"):
        by_topic, schemas, _ = read_mcap(path)
        assert schemas == expected_topics("demo and dataset run"), path
        assert_no_empty_transforms(by_topic, schemas)
    bag, rig_path = bag_app.from_nuscenes(syn, "synth-0000", tmp_path / "scene.mcap")
    doc = json.loads(rig_path.read_text())
    given = {**doc, "model_frame": "lidar_given", "lidar2ego": dataset_run["samples"][0]["lidar2ego"]}
    (tmp_path / "given.json").write_text(json.dumps(given))
    for rig, lidar2ego_given in ((rig_path, False), (tmp_path / "given.json", True)):
        mcap = tmp_path / f"bag_{lidar2ego_given}.mcap"
        argv = ["--bag", bag, "--bag-rig", rig, "--model", "default", "--out", tmp_path / f"out_{lidar2ego_given}"]
        assert run.main([str(a) for a in argv] + ["--no-bar", "--mcap", str(mcap)]) == 0
        by_topic, schemas, _ = read_mcap(mcap)
        assert schemas == expected_topics("bag run", lidar2ego_given), rig
        assert_no_empty_transforms(by_topic, schemas)
        if lidar2ego_given:
            (tf,) = {(t.parent_frame_id, t.child_frame_id) for _, m in by_topic["/sparse4d/tf"] for t in m.transforms}
            assert tf == ("base_link", "lidar_given")


# --- the live server ---------------------------------------------------------------------------


class WebSocket:
    """A minimal RFC 6455 client on a plain socket (text and binary frames, masked sends, pongs)."""

    def __init__(self, port: int, protocol: str = "foxglove.sdk.v1", timeout: float = 5.0):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=timeout)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall(
            (
                f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: {protocol}\r\n\r\n"
            ).encode()
        )
        self.buf = b""
        while b"\r\n\r\n" not in self.buf:
            self.buf += self._recv()
        head, self.buf = self.buf.split(b"\r\n\r\n", 1)
        assert head.startswith(b"HTTP/1.1 101"), head

    def _recv(self) -> bytes:
        chunk = self.sock.recv(1 << 16)
        if not chunk:
            raise ConnectionError("the server closed the connection")
        return chunk

    def _read(self, n: int) -> bytes:
        while len(self.buf) < n:
            self.buf += self._recv()
        out, self.buf = self.buf[:n], self.buf[n:]
        return out

    def recv(self) -> tuple[int, bytes]:
        """(opcode 1 text / 2 binary, payload) of the next message."""
        data, opcode = b"", 0
        while True:
            b0, b1 = self._read(2)
            n = b1 & 0x7F
            if n == 126:
                n = struct.unpack(">H", self._read(2))[0]
            elif n == 127:
                n = struct.unpack(">Q", self._read(8))[0]
            payload = self._read(n)
            op = b0 & 0x0F
            if op == 9:  # ping
                self.send(0xA, payload)
                continue
            if op in (1, 2):
                opcode = op
            data += payload
            if b0 & 0x80:
                return opcode, data

    def send(self, opcode: int, payload: bytes) -> None:
        mask = os.urandom(4)
        n = len(payload)
        size = bytes([0x80 | n]) if n < 126 else bytes([0x80 | 126]) + struct.pack(">H", n)
        masked = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
        self.sock.sendall(bytes([0x80 | opcode]) + size + mask + masked)

    def close(self) -> None:
        self.sock.close()


def test_a_loopback_client_receives_the_boxes_of_the_frame_just_run(syn, model_dir):
    from runtime.dataset import NuScenesDataset

    ds = NuScenesDataset(syn)
    engine = runtime.Engine(model_dir)
    scene = ds.scenes[0].name
    rig = ds.rig(scene, input_size=tuple(engine.image_size))
    session = runtime.Session(engine, rig=rig)
    kf = next(ds.keyframes(scene))
    frame = kf.frame()
    result = session.step(frame)
    assert len(result) > 0
    view = ViewFrame.from_result(result, rig, frame.images, lidar2img=kf.lidar2img)
    server = FoxgloveServer("127.0.0.1", 0)
    try:
        server.add(view)  # makes the channels, which the server then advertises
        ws = WebSocket(server.port)
        channel, deadline = None, time.monotonic() + 10
        while channel is None and time.monotonic() < deadline:
            opcode, data = ws.recv()
            msg = json.loads(data) if opcode == 1 else {}
            if msg.get("op") == "advertise":
                channel = next((c for c in msg["channels"] if c["topic"] == "/sparse4d/detections"), None)
        assert channel is not None and channel["schemaName"] == "foxglove.SceneUpdate"
        cls = message_class(channel["schemaName"], base64.b64decode(channel["schema"]))
        ws.send(1, json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": channel["id"]}]}).encode())
        ws.sock.settimeout(0.2)
        update = None
        for _ in range(50):  # the subscription reaches the server asynchronously: send until one arrives
            server.add(view)
            try:
                opcode, data = ws.recv()
            except TimeoutError:
                continue
            if opcode == 2 and data[0] == 1:  # messageData: op, subscription id u32, log time u64, payload
                sub, log_time = struct.unpack("<IQ", data[1:13])
                assert sub == 7 and abs(log_time - kf.timestamp * 1e9) < 1e3
                update = cls.FromString(data[13:])
                break
        ws.close()
    finally:
        server.close()
    assert update is not None, "no SceneUpdate within 50 frames"
    got = entity_boxes(update)
    assert len(got) == len(result)
    for box, tid in zip(result.boxes, result.track_ids):
        np.testing.assert_allclose(got[f"track-{tid}"][0], box[:3], atol=1e-6)


# --- names, atomicity, the extra -----------------------------------------------------------------


def fake_frame(boxes, track_ids=None, stamp_ns=1_500_000_000_123_456_789) -> ViewFrame:
    """A ViewFrame of hand-made boxes on the nuScenes-like default rig (a few grey images)."""
    from runtime.decode import Detections
    from runtime.rig import nuscenes_default_rig
    from runtime.session import Result

    rig = nuscenes_default_rig()
    boxes = np.asarray(boxes, np.float32).reshape(-1, 10)
    n = len(boxes)
    result = Result(
        detections=Detections(
            boxes=boxes,
            scores=np.full(n, 0.5, np.float32),
            cls_scores=np.full(n, 0.5, np.float32),
            labels=np.zeros(n, np.int64),
            track_ids=np.arange(n, dtype=np.int64) if track_ids is None else np.asarray(track_ids, np.int64),
        ),
        timestamp=stamp_ns * 1e-9,
        class_names=CLASS_NAMES,
        lidar2global=rig.lidar2ego.copy(),
        lidar2ego=rig.lidar2ego,
        boxes_ego=None,
        boxes_global=boxes.astype(np.float64),
        first_frame=True,
    )
    images = [np.full((900, 1600, 3), 80, np.uint8) for _ in rig.cameras]
    images[3] = None  # CAM_BACK is missing
    return ViewFrame.from_result(result, rig, images, stamp_ns=stamp_ns)


AHEAD = [0.0, 15.0, 0.0, 4.0, 2.0, 1.6, 1.57, 0.0, 0.0, 0.0]  # lidar y is forward: in front of CAM_FRONT


def test_channel_names_are_overridable_and_a_none_topic_is_not_written(tmp_path):
    names = ChannelNames(
        fixed_frame="odom",
        vehicle_frame="ego",
        model_frame="lidar_top",
        camera_frames={"CAM_FRONT": "cam_front_optical"},
        image_topics={"CAM_FRONT": "/front/compressed", "CAM_BACK_LEFT": None},
        scene_topic="/perception/boxes",
        tf_topic="/tf_viz",
        tf_parts=("model", "cameras"),
    )
    with McapRecorder(tmp_path / "n.mcap", names) as rec:
        rec.add(fake_frame([AHEAD]))
    by_topic, _, _ = read_mcap(tmp_path / "n.mcap")
    assert "/CAM_BACK_LEFT/image_rect_compressed" not in by_topic and "/CAM_BACK/image_rect_compressed" not in by_topic
    assert by_topic["/front/compressed"][0][1].frame_id == "cam_front_optical"
    assert by_topic["/CAM_FRONT/camera_info"][0][1].frame_id == "cam_front_optical"
    assert "/CAM_BACK/annotations" not in by_topic  # the missing camera has no picture to annotate
    assert by_topic["/CAM_BACK/camera_info"][0][0] == 1_500_000_000_123_456_789
    links = {(x.parent_frame_id, x.child_frame_id) for x in by_topic["/tf_viz"][0][1].transforms}
    assert ("odom", "ego") not in links and ("ego", "lidar_top") in links and ("ego", "cam_front_optical") in links
    ((_, update),) = by_topic["/perception/boxes"]
    assert update.entities[0].frame_id == "lidar_top"
    front = by_topic["/CAM_FRONT/annotations"][0][1]
    assert len(front.points) == 1 and front.texts[0].text == "car 0 0.50"
    assert not by_topic["/CAM_BACK_RIGHT/annotations"][0][1].points  # the box is not in that camera
    with pytest.raises(ValueError, match="image_topics: 'CAM_X' is not a camera"):
        with McapRecorder(tmp_path / "bad.mcap", ChannelNames(image_topics={"CAM_X": "/x"})) as rec:
            rec.add(fake_frame([AHEAD]))
    assert not (tmp_path / "bad.mcap").exists()


def test_view_frame_refuses_a_projection_of_the_wrong_shape():
    good = fake_frame([AHEAD])
    with pytest.raises(ValueError, match=r"lidar2img: expected \[6, 4, 4\]"):
        ViewFrame(
            good.stamp_ns, good.result, good.rig, good.lidar2img[:5], good.ego2global, good.lidar2ego, good.images
        )
    with pytest.raises(ValueError, match="stamp_ns: expected an int"):
        ViewFrame(1.5, good.result, good.rig, good.lidar2img, good.ego2global, good.lidar2ego, good.images)


def test_an_exception_inside_the_with_leaves_nothing_at_the_paths(tmp_path):
    with pytest.raises(KeyboardInterrupt):
        with open_recorders(mcap=tmp_path / "a.mcap", rerun=tmp_path / "a.rrd") as viewers:
            viewers.add(fake_frame([AHEAD]))
            raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []
    with open_recorders(mcap=tmp_path / "a.mcap", rerun=tmp_path / "a.rrd") as viewers:
        viewers.add(fake_frame([AHEAD]))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.mcap", "a.rrd"]


@pytest.mark.parametrize(
    "tool, flag, value, module",
    [
        ("run", "--mcap", "o.mcap", "foxglove"),
        ("run", "--rerun", "o.rrd", "rerun"),
        ("demo", "--mcap", "o.mcap", "foxglove"),
        ("demo", "--rerun", "o.rrd", "rerun"),
        ("demo", "--foxglove", None, "foxglove"),
    ],
)
def test_without_the_extra_each_flag_exits_2_naming_it(tool, flag, value, module, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, module, None)  # `import foxglove` / `import rerun` now fails
    out = tmp_path / "out"
    args = [flag] + ([str(tmp_path / value)] if value else [])
    if tool == "run":
        rc = run.main(["--data", str(tmp_path), "--model", str(tmp_path), "--out", str(out), *args])
    else:
        rc = demo.main(["--out", str(out), "--frames", "1", *args])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert len(err.splitlines()) == 1 and err.startswith(f"sparse4d-{tool}: error: {flag}: needs the viz extra")
    assert err.endswith(EXTRA_LINE)
    assert list(tmp_path.iterdir()) == []  # nothing written: no output folder, no file


def test_bad_viewer_paths_exit_2_with_one_line(tmp_path, capsys):
    rc = demo.main(["--out", str(tmp_path / "out"), "--mcap", str(tmp_path / "x.txt")])
    err = capsys.readouterr().err.strip()
    assert (
        rc == 2
        and err == f"sparse4d-demo: error: --mcap: expected a file name ending in .mcap, got '{tmp_path / 'x.txt'}'"
    )
    rc = demo.main(["--out", str(tmp_path / "out"), "--foxglove", "localhost:99999"])
    assert rc == 2 and "--foxglove" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_import_runtime_imports_no_viewer_package():
    code = (
        "import sys, runtime, runtime.apps.run, runtime.apps.demo\n"
        "bad = [m for m in ('foxglove', 'rerun', 'mcap', 'google.protobuf') if m in sys.modules]\n"
        "assert not bad, bad\n"
        "import runtime.viz\n"
        "assert 'foxglove' not in sys.modules and 'rerun' not in sys.modules\n"
    )
    code_core = "import sys, runtime\nassert 'runtime.viz' not in sys.modules\n"
    for c in (code, code_core):
        subprocess.run([sys.executable, "-c", c], cwd=REPO, check=True, timeout=120)


def test_the_overhead_benchmark_reports_a_paired_ratio_per_contender(model_dir, tmp_path, capsys):
    from benchmarks import viewers

    out = tmp_path / "viewers.json"
    argv = ["--frames", "2", "--repeats", "1", "--image-size", "225x400", "--contenders", "none,mcap,rerun", "--json"]
    assert viewers.main([*argv, str(out)]) == 0
    report = json.loads(out.read_text())
    assert set(report["contenders"]) == {"none", "mcap", "rerun"}
    for name in ("mcap", "rerun"):
        c = report["contenders"][name]
        assert c["frame"]["n"] == 2 and c["ratio"]["n"] == 2 and c["ratio"]["paired_median"] > 0
        assert c["bytes_per_frame"] > 6 * 1000  # six camera images a frame at least
    assert [t["name"].split()[0] for t in report["targets"]] == ["mcap", "rerun"]
    printed = capsys.readouterr().out
    assert printed.count("overhead (t_") == 2  # each target's line, whatever its verdict (timings are not asserted)


def test_names_can_be_given_after_opening_until_the_first_frame(tmp_path):
    with open_recorders(mcap=tmp_path / "late.mcap", rerun=tmp_path / "late.rrd") as viewers:
        viewers.use_names(ChannelNames(fixed_frame="world", scene_topic="/late/boxes"))
        viewers.add(fake_frame([AHEAD]))
        with pytest.raises(ValueError, match="names: the"):
            viewers.use_names(ChannelNames())
    by_topic, _, _ = read_mcap(tmp_path / "late.mcap")
    assert "/late/boxes" in by_topic and "/sparse4d/detections" not in by_topic
    assert ("world", "base_link") in {(x.parent_frame_id, x.child_frame_id) for x in by_topic["/tf"][0][1].transforms}
    assert "/world/base_link/lidar/boxes" in rrd_rows(tmp_path / "late.rrd")


def test_images_without_their_jpeg_are_encoded_once_and_originals_pass_through():
    frame = fake_frame([AHEAD])
    frame.jpeg = [b"\xff\xd8original"] + [None] * 5
    assert frame.jpeg_of(0) == b"\xff\xd8original"  # given bytes are never re-encoded
    assert frame.jpeg_of(3) is None  # CAM_BACK has no image
    data = frame.jpeg_of(1)
    assert frame.jpeg_of(1) is data  # encoded once, shared by every viewer
    decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert decoded.shape == (900, 1600, 3) and abs(float(decoded.mean()) - 80) < 2
