"""The bag path: sparse4d-bag from-nuscenes, runtime.bag.BagReader and sparse4d-run --bag.

A synthetic scene (6 keyframes) is written as a bag in each format (MCAP file, sqlite3 rosbag2
folder, ROS 1 .bag); run through the bag path with the shipped default model it gives the dataset
path's boxes and track ids bit for bit. Then: a radially distorted raw-Image bag, every bad input
line of the issue (each a one-line error, exit 2, nothing under OUT), a damaged bag (the frames
before the damage are kept), stamps going backwards, Sessions on threads sharing one Engine, and a
12 Hz live stream into a deliberately slow engine.
"""

from __future__ import annotations

import json
import os
import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from slow_engine import SlowEngine

pytest.importorskip("rosbags", reason="the bag path needs the bags extra (pip install 'sparse4d-edge[bags]')")

import runtime  # noqa: E402
from resume_data import BAG_FRAMES, cut_mid_line, drop_record, resume_bags  # noqa: E402
from runtime.apps import bag as bag_app  # noqa: E402
from runtime.apps import run as run_app  # noqa: E402
from runtime.apps import scenes  # noqa: E402
from runtime.bag import BagError, BagReader  # noqa: E402
from runtime.bag_rig import BagRig  # noqa: E402
from runtime.dataset import NuScenesDataset  # noqa: E402
from runtime.nuscenes_io import CLASS_NAMES  # noqa: E402
from runtime.sync import FrameAssembler  # noqa: E402

FRAMES = 6
IMAGE_SIZE = (450, 800)  # big enough that the MCAP holds several 1 MB chunks (the damage test)


@pytest.fixture(scope="module")
def syn(tmp_path_factory):
    from runtime.sim.dataset import write_dataset

    root = tmp_path_factory.mktemp("syn")
    write_dataset(root, scenes=1, frames_per_scene=FRAMES, seed=5, val_scenes=0, image_size=IMAGE_SIZE, progress=False)
    return root


@pytest.fixture(scope="module")
def dataset(syn):
    return NuScenesDataset(syn)


@pytest.fixture(scope="module")
def scene(dataset):
    return dataset.scenes[0].name


@pytest.fixture(scope="module")
def engine():
    return runtime.Engine(runtime.default_model_dir(), threads=1)


@pytest.fixture(scope="module")
def reference(engine, dataset, scene):
    """The dataset path's results, both tracking modes."""
    return {
        t: scenes.run_scene(engine, dataset, scene, bank=runtime.InstanceBankConfig(tracking=t))
        for t in ("paper", "official")
    }


@pytest.fixture(scope="module")
def bags(syn, scene, tmp_path_factory):
    """{format: (bag path, bag rig path)} for the three formats."""
    out = tmp_path_factory.mktemp("bags")
    return {
        "mcap": bag_app.from_nuscenes(syn, scene, out / "scene.mcap"),
        "sqlite3": bag_app.from_nuscenes(syn, scene, out / "scene_db", storage="sqlite3"),
        "ros1": bag_app.from_nuscenes(syn, scene, out / "scene.bag"),
    }


def run_bag_frames(engine, bag, bag_rig, tracking="official"):
    with BagReader(bag, bag_rig, input_size=engine.image_size) as reader:
        session = runtime.Session(engine, rig=reader.rig, bank=runtime.InstanceBankConfig(tracking=tracking))
        results = [session.step(bf.frame) for bf in reader.frames()]
    return results, reader


def rewrite(src: Path, dst: Path, edit):
    """Copy the rosbag2 bag `src` into the rosbag2 folder `dst` (MCAP), message by message through
    edit(topic, msg, log_time) -> [(msg, log_time), ...] (an empty list drops it)."""
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    with (
        AnyReader([src], default_typestore=ts) as reader,
        Writer(dst, version=9, storage_plugin=StoragePlugin.MCAP) as w,
    ):
        conns = {c.topic: w.add_connection(c.topic, c.msgtype, typestore=ts) for c in reader.connections}
        for c, t, raw in reader.messages():
            for msg, t2 in edit(c.topic, reader.deserialize(raw, c.msgtype), t):
                w.write(conns[c.topic], t2, ts.serialize_cdr(msg, c.msgtype))
    return dst


def cli(capsys, *argv):
    rc = run_app.main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


# -- equivalence -----------------------------------------------------------------------------------


@pytest.mark.parametrize("fmt", ["mcap", "sqlite3", "ros1"])
def test_bag_gives_the_dataset_paths_detections_and_ids_bit_for_bit(engine, reference, bags, fmt):
    bag, rig_path = bags[fmt]
    bag_rig = BagRig.from_json(rig_path)
    for tracking in ("official", "paper"):
        results, reader = run_bag_frames(engine, bag, bag_rig, tracking)
        ref = reference[tracking].samples
        assert len(results) == len(ref) == FRAMES
        for r, s in zip(results, ref):
            assert np.array_equal(np.asarray(r.boxes, np.float64), np.asarray(s["boxes"]).reshape(-1, 10))
            assert np.array_equal(np.asarray(r.scores, np.float64), np.asarray(s["scores"]))
            assert r.track_ids.tolist() == s["track_ids"] and r.labels.tolist() == s["labels"]
            assert np.array_equal(r.lidar2global, np.asarray(s["ego2global"]) @ np.asarray(s["lidar2ego"]))
        assert reader.stats.frames == FRAMES and reader.stats.anchors == FRAMES
    assert sum(len(r) for r in results) > 0  # paper tracking kept some boxes: the comparison is not empty


def test_sparse4d_run_bag_writes_tracks_jsonl_and_a_summary(engine, reference, bags, tmp_path, capsys):
    bag, rig_path = bags["mcap"]
    out = tmp_path / "out"
    rc, _, err = cli(
        capsys, "--bag", bag, "--bag-rig", rig_path, "--model", runtime.default_model_dir(), "--out", out, "--no-bar"
    )
    assert rc == 0, err
    lines = [json.loads(x) for x in (out / "tracks.jsonl").read_text().splitlines()]
    ref = reference["paper"].samples
    assert [x["frame"] for x in lines] == list(range(FRAMES))
    for line, s in zip(lines, ref):
        assert line["stamp"] == s["timestamp"] and line["track_ids"] == s["track_ids"]
        assert np.array_equal(np.asarray(line["boxes"]).reshape(-1, 10), np.asarray(s["boxes"]).reshape(-1, 10))
        assert set(line["cameras"]) == set(BagRig.from_json(rig_path).names) and None not in line["cameras"].values()
        assert len(line["boxes_global"]) == len(line["boxes_ego"]) == len(line["labels"]) == len(line["scores"])
        # labels are the class ids, as in a scene file; names are the class names
        assert line["labels"] == s["labels"] and line["names"] == [CLASS_NAMES[i] for i in s["labels"]]
        assert line["drops"] == {"skipped_no_pose": 0, "dropped": 0, "missing_cameras": 0, "resets": 0}
    summary = json.loads((out / "summary.json").read_text())
    assert (
        summary["frames"] == FRAMES
        and summary["damaged"] is None
        and summary["boxes"] == sum(len(s["scores"]) for s in ref)
    )
    assert summary["read_ms_mean"] > 0 and summary["step_ms_mean"] > 0
    assert f"{FRAMES} frames" in err


# -- distortion -------------------------------------------------------------------------------------

DISTORTION = (-0.12, 0.03, 0.0, 0.0, 0.0)  # plumb_bob k1, k2, p1, p2, k3: barrel, up to ~10 px at the corners


def test_a_distorted_raw_image_bag_is_undistorted_close_to_the_pinhole_views(engine, syn, scene, reference, tmp_path):
    """The writer distorts the pinhole views with D and records D; the reader undistorts them back.
    Bounds (measured with a margin): the undistorted images' mean absolute difference to the pinhole
    images inside the central 80% is < 1 grey level (measured 0.50; still distorted, 2.1), and each confident
    pinhole detection (score >= 0.3) has a detection of the same class within 0.5 m."""
    bag, rig_path = bag_app.from_nuscenes(syn, scene, tmp_path / "raw.mcap", raw=True, distort=DISTORTION)
    bag_rig = BagRig.from_json(rig_path)
    assert {c.encoding for c in bag_rig.cameras} == {"bgr8"}
    ds = NuScenesDataset(syn)
    with BagReader(bag, bag_rig, input_size=engine.image_size) as reader:
        assert all(m.distortion_model == "plumb_bob" and m.maps is not None for m in reader.cameras)
        frames = list(reader.frames())
    kf = next(iter(ds.keyframes(scene)))
    h, w = IMAGE_SIZE
    crop = (slice(h // 10, h - h // 10), slice(w // 10, w - w // 10))
    for und, ref in zip(frames[0].frame.images, kf.load_images()):
        diff = np.abs(und[crop].astype(np.float64) - ref[crop].astype(np.float64)).mean()
        assert diff < 1.0, diff
    # without undistortion the same images are far off: the check can fail
    with BagReader(bag, bag_rig, input_size=engine.image_size) as reader:
        for m in reader.cameras:
            m.maps = None
        raw0 = next(reader.frames()).frame.images[0]
    raw_diff = np.abs(raw0[crop].astype(np.float64) - kf.load_images()[0][crop].astype(np.float64)).mean()
    assert raw_diff > 2 * diff
    session = runtime.Session(engine, rig=reader.rig, bank=runtime.InstanceBankConfig(tracking="official"))
    results = [session.step(bf.frame) for bf in frames]
    worst = []
    for r, s in zip(results, reference["official"].samples):
        ref_boxes, ref_labels = np.asarray(s["boxes"]).reshape(-1, 10), np.asarray(s["labels"])
        # 0.3: a detection near 0.15 may take a near-tied class (once a construction vehicle at 0.156
        # came back as a truck at 0.161, 0.08 m away)
        confident = np.asarray(s["scores"]) >= 0.3
        for box, label in zip(ref_boxes[confident], ref_labels[confident]):
            same = r.labels == label
            d = np.linalg.norm(r.boxes[same, :3] - box[:3], axis=1)
            assert same.any() and d.min() < 0.5, (label, d.min() if same.any() else None)
            worst.append(d.min())
    assert len(worst) >= 10, len(worst)  # enough confident detections that the check means something
    print(f"distortion: {len(worst)} confident detections, worst centre distance {max(worst):.3f} m")


# -- bad input ---------------------------------------------------------------------------------------


def bad_run(capsys, bag, bag_rig_doc, tmp_path):
    rig_path = tmp_path / "rig.json"
    rig_path.write_text(json.dumps(bag_rig_doc))
    out = tmp_path / "out"
    rc, _, err = cli(
        capsys, "--bag", bag, "--bag-rig", rig_path, "--model", runtime.default_model_dir(), "--out", out, "--no-bar"
    )
    return rc, err.strip().splitlines(), out


def rig_doc(bags):
    return json.loads(Path(bags["mcap"][1]).read_text())


def assert_refused(rc, lines, out, *fragments):
    assert rc == 2, lines
    errors = [x for x in lines if x.startswith("sparse4d-run: error:")]
    assert len(errors) == 1, lines
    for fragment in fragments:
        assert fragment in errors[0], errors[0]
    assert not out.exists() or not any(out.iterdir()), sorted(out.iterdir())


def test_a_topic_the_bag_lacks_is_named_with_the_bags_image_topics(bags, tmp_path, capsys):
    doc = rig_doc(bags)
    doc["cameras"][2]["image_topic"] = "/CAM_FRONT_LEFT/image_color"
    rc, lines, out = bad_run(capsys, bags["mcap"][0], doc, tmp_path)
    assert_refused(
        rc,
        lines,
        out,
        "'/CAM_FRONT_LEFT/image_color' (CAM_FRONT_LEFT) is not in the bag",
        "/CAM_BACK/image_rect_compressed",
    )


def test_an_unsupported_encoding_is_refused(bags, tmp_path, capsys):
    def bayer(topic, msg, t):
        if topic.endswith("image_rect_compressed"):
            import cv2
            from rosbags.typesys import Stores, get_typestore

            Image = get_typestore(Stores.ROS2_HUMBLE).types["sensor_msgs/msg/Image"]
            im = cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_GRAYSCALE)
            msg = Image(
                header=msg.header,
                height=im.shape[0],
                width=im.shape[1],
                encoding="bayer_rggb8",
                is_bigendian=0,
                step=im.shape[1],
                data=im.ravel(),
            )
        return [(msg, t)]

    src = bags["mcap"][0]
    bag = tmp_path / "bayer"
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    with (
        AnyReader([src], default_typestore=ts) as reader,
        Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w,
    ):
        conns = {}
        for c in reader.connections:
            msgtype = "sensor_msgs/msg/Image" if c.topic.endswith("image_rect_compressed") else c.msgtype
            conns[c.topic] = (w.add_connection(c.topic, msgtype, typestore=ts), msgtype)
        for c, t, raw in reader.messages():
            for msg, t2 in bayer(c.topic, reader.deserialize(raw, c.msgtype), t):
                conn, msgtype = conns[c.topic]
                w.write(conn, t2, ts.serialize_cdr(msg, msgtype))
    doc = rig_doc(bags)
    for cam in doc["cameras"]:
        cam["encoding"] = "bgr8"
    rc, lines, out = bad_run(capsys, bag, doc, tmp_path)
    assert_refused(rc, lines, out, "unsupported encoding 'bayer_rggb8'", "/CAM_FRONT/image_rect_compressed")
    doc["cameras"][0]["encoding"] = "jpeg"  # the rig says CompressedImage, the topic is an Image
    rc, lines, out = bad_run(capsys, bag, doc, tmp_path)
    assert_refused(
        rc,
        lines,
        out,
        "is a sensor_msgs/msg/Image, but the bag rig's encoding 'jpeg' needs a sensor_msgs/msg/CompressedImage",
    )


def test_a_camera_info_with_zero_focal_length_or_another_image_size_is_refused(bags, tmp_path, capsys):
    def zero_fx(topic, msg, t):
        if topic == "/CAM_BACK/camera_info":
            msg.k = msg.k.copy()
            msg.k[0] = 0.0
        return [(msg, t)]

    def wider(topic, msg, t):
        if topic == "/CAM_BACK/camera_info":
            msg.width += 16
        return [(msg, t)]

    bag = rewrite(bags["mcap"][0], tmp_path / "zero_fx", zero_fx)
    rc, lines, out = bad_run(capsys, bag, rig_doc(bags), tmp_path)
    assert_refused(rc, lines, out, "/CAM_BACK/camera_info (CAM_BACK): expected positive focal lengths in K, got fx = 0")
    bag = rewrite(bags["mcap"][0], tmp_path / "wider", wider)
    rc, lines, out = bad_run(capsys, bag, rig_doc(bags), tmp_path)
    assert_refused(
        rc,
        lines,
        out,
        f"an image of {IMAGE_SIZE[0]}x{IMAGE_SIZE[1]} disagrees with its CameraInfo ({IMAGE_SIZE[0]}x{IMAGE_SIZE[1] + 16})",
    )


def test_a_tf_chain_that_does_not_connect_names_both_frames(bags, tmp_path, capsys):
    def remount(topic, msg, t):
        if topic == "/tf_static":
            for ts in msg.transforms:
                if ts.child_frame_id == "CAM_BACK":
                    ts.header.frame_id = "rear_mount"  # rear_mount is in no chain to base_link
        return [(msg, t)]

    bag = rewrite(bags["mcap"][0], tmp_path / "remount", remount)
    rc, lines, out = bad_run(capsys, bag, rig_doc(bags), tmp_path)
    assert_refused(rc, lines, out, "no tf chain connects 'base_link' and 'CAM_BACK'")
    doc = rig_doc(bags)
    doc["fixed_frame"] = "odom"
    rc, lines, out = bad_run(capsys, bags["mcap"][0], doc, tmp_path)
    assert_refused(rc, lines, out, "frame 'odom' has no pose on '/tf'")


def test_a_bag_rig_with_an_unknown_key_or_a_foreign_anchor_is_refused(bags, tmp_path, capsys):
    doc = rig_doc(bags)
    doc["anchor"] = "CAM_FRONT"
    rc, lines, out = bad_run(capsys, bags["mcap"][0], doc, tmp_path)
    assert_refused(rc, lines, out, "rig.json", "anchor")
    doc = rig_doc(bags)
    doc["anchor_camera"] = "CAM_LEFT"
    rc, lines, out = bad_run(capsys, bags["mcap"][0], doc, tmp_path)
    assert_refused(rc, lines, out, "rig.json: anchor_camera: expected one of the cameras")


def test_frames_outside_the_tf_range_are_skipped_counted_and_reported(engine, bags, reference, tmp_path, capsys):
    first_stamp = reference["paper"].samples[1]["timestamp"]

    def late_tf(topic, msg, t):
        if (
            topic == "/tf"
            and msg.transforms[0].header.stamp.sec + msg.transforms[0].header.stamp.nanosec * 1e-9 < first_stamp - 1e-3
        ):
            return []
        return [(msg, t)]

    bag = rewrite(bags["mcap"][0], tmp_path / "late_tf", late_tf)
    rig_path = bags["mcap"][1]
    out = tmp_path / "out"
    rc, _, err = cli(
        capsys, "--bag", bag, "--bag-rig", rig_path, "--model", runtime.default_model_dir(), "--out", out, "--no-bar"
    )
    assert rc == 0, err
    lines = (out / "tracks.jsonl").read_text().splitlines()
    summary = json.loads((out / "summary.json").read_text())
    assert len(lines) == FRAMES - 1 and json.loads(lines[0])["frame"] == 1
    assert summary["skipped_no_pose"] == 1 and summary["anchors"] == FRAMES
    assert "1 frame skipped (pose outside the recorded tf range)" in err


def test_a_truncated_mcap_keeps_the_frames_before_the_damage_and_names_the_file(syn, scene, bags, tmp_path, capsys):
    """A recorder that died: the MCAP has no summary and ends inside a chunk. Raw images (1 MB each)
    make each chunk hold one image, so the chunks before the cut hold most frames."""
    full, rig_path = bag_app.from_nuscenes(syn, scene, tmp_path / "full.mcap", raw=True)
    bag = tmp_path / "cut.mcap"
    data = full.read_bytes()
    bag.write_bytes(data[: int(len(data) * 0.8)])
    out = tmp_path / "out"
    rc, _, err = cli(
        capsys, "--bag", bag, "--bag-rig", rig_path, "--model", runtime.default_model_dir(), "--out", out, "--no-bar"
    )
    assert rc == 1
    lines = (out / "tracks.jsonl").read_text().splitlines()
    summary = json.loads((out / "summary.json").read_text())
    assert 1 <= len(lines) < FRAMES, len(lines)
    assert summary["damaged"].startswith(str(bag)) and f"damaged bag {bag}" in err
    assert f"the {len(lines)} frames before it are kept" in err
    # a file that is no bag at all is refused as one
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file" * 100)
    (tmp_path / "j").mkdir()
    rc, lines2, out2 = bad_run(capsys, junk, rig_doc(bags), tmp_path / "j")
    assert_refused(rc, lines2, out2, f"{junk}: not a readable bag")


def test_stamps_going_backwards_reset_the_bank_and_are_counted(bags, reference, tmp_path, capsys):
    """The last keyframe's messages (images, CameraInfo, /tf) are stamped 100 s earlier: the Session
    restarts its tracks there, and the reset is counted."""
    last = reference["paper"].samples[-1]["timestamp"]
    shift = 100 * 1_000_000_000

    def back(topic, msg, t):
        stamped = msg.transforms[0].header if topic.startswith("/tf") else msg.header
        if topic != "/tf_static" and stamped.stamp.sec + stamped.stamp.nanosec * 1e-9 >= last - 1e-3:
            ns = stamped.stamp.sec * 1_000_000_000 + stamped.stamp.nanosec - shift
            stamped.stamp.sec, stamped.stamp.nanosec = ns // 1_000_000_000, ns % 1_000_000_000
        return [(msg, t)]

    bag = rewrite(bags["mcap"][0], tmp_path / "back", back)
    out = tmp_path / "out"
    rc, _, err = cli(
        capsys,
        "--bag",
        bag,
        "--bag-rig",
        bags["mcap"][1],
        "--model",
        runtime.default_model_dir(),
        "--out",
        out,
        "--no-bar",
    )
    assert rc == 0, err
    lines = [json.loads(x) for x in (out / "tracks.jsonl").read_text().splitlines()]
    assert len(lines) == FRAMES and lines[-1]["first_frame"] and not lines[-2]["first_frame"]
    assert lines[-1]["drops"]["resets"] == 1 and json.loads((out / "summary.json").read_text())["resets"] == 1


def test_without_the_bags_extra_the_line_names_it(bags, tmp_path, capsys, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_rosbags(name, *args, **kwargs):
        if name.startswith("rosbags"):
            raise ImportError(f"No module named {name!r}")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_rosbags)
    rc, lines, out = bad_run(capsys, bags["mcap"][0], rig_doc(bags), tmp_path)
    assert_refused(rc, lines, out, "pip install 'sparse4d-edge[bags]'")
    assert (
        bag_app.main(["from-nuscenes", "--data", str(tmp_path), "--scene", "x", "--out", str(tmp_path / "x.mcap")]) == 2
    )
    assert "pip install 'sparse4d-edge[bags]'" in capsys.readouterr().err


# -- threads and live streams -------------------------------------------------------------------------


def test_sessions_on_threads_sharing_one_engine_equal_serial_runs(engine, bags):
    """Two rigs (the MCAP and the ROS 1 bag of the scene) stepped at once on two threads with one Engine."""
    frames = {}
    for fmt in ("mcap", "ros1"):
        with BagReader(bags[fmt][0], BagRig.from_json(bags[fmt][1]), input_size=engine.image_size) as reader:
            frames[fmt] = (reader.rig, [bf.frame for bf in reader.frames()])

    def run(fmt, out):
        rig, fs = frames[fmt]
        session = runtime.Session(engine, rig=rig, bank=runtime.InstanceBankConfig(tracking="official"))
        out.extend(session.step(f) for f in fs)

    serial = {fmt: [] for fmt in frames}
    for fmt in frames:
        run(fmt, serial[fmt])
    threaded = {fmt: [] for fmt in frames}
    threads = [threading.Thread(target=run, args=(fmt, threaded[fmt])) for fmt in frames]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for fmt in frames:
        assert len(threaded[fmt]) == FRAMES
        for a, b in zip(threaded[fmt], serial[fmt]):
            assert np.array_equal(a.boxes, b.boxes) and np.array_equal(a.track_ids, b.track_ids)


def test_a_12hz_live_stream_into_a_slow_engine_keeps_the_queue_bounded_and_counts_drops(engine, bags):
    """A producer replays the bag's images at 12 Hz in real time into the assembler (as a ROS 2
    callback would); the consumer decodes and steps a Session on an engine slowed to ~0.25 s a frame.
    The queue never exceeds max_queue, and every anchor is either run or counted as dropped. (Bounds
    on work only; the age of a set in frames is pinned down without threads in tests/test_sync.py.)"""
    bag, rig_path = bags["mcap"]
    bag_rig = BagRig.from_json(rig_path)
    with BagReader(bag, bag_rig, input_size=engine.image_size) as reader:
        rig = reader.rig
        frames = [bf.frame for bf in reader.frames()]
    slow = SlowEngine(engine, delay=0.2)
    session = runtime.Session(slow, rig=rig, bank=runtime.InstanceBankConfig(tracking="official"))
    max_queue, period, repeats = 2, 1 / 12, 4
    sync = FrameAssembler(bag_rig.names, bag_rig.anchor_camera, bag_rig.max_stamp_diff_s, max_queue=max_queue)
    n = len(frames) * repeats

    def produce():
        t0 = time.monotonic()
        for k in range(n):
            for i, name in enumerate(bag_rig.names):
                sync.push(name, k * round(period * 1e9) + i * 1000, (k, i))
            time.sleep(max(0.0, t0 + (k + 1) * period - time.monotonic()))
        sync.close()

    producer = threading.Thread(target=produce)
    producer.start()
    ran = 0
    while (synced := sync.pop(timeout=10.0)) is not None:
        k = synced.messages[0].payload[0]
        f = frames[k % len(frames)]
        session.step(runtime.Frame(f.images, f.lidar2img, timestamp=k * period, lidar2global=f.lidar2global))
        ran += 1
    producer.join(timeout=30)
    assert not producer.is_alive()
    st = sync.stats
    assert st.max_queue_seen <= max_queue and st.dropped > 0
    assert ran + st.dropped == n


def test_bag_tools_help_and_writer_refusals(syn, scene, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        bag_app.main(["--help"])
    assert e.value.code == 0 and "from-nuscenes" in capsys.readouterr().out
    target = tmp_path / "x.mcap"
    target.write_text("")
    assert bag_app.main(["from-nuscenes", "--data", str(syn), "--scene", scene, "--out", str(target)]) == 2
    assert "exists already" in capsys.readouterr().err
    assert (
        bag_app.main(["from-nuscenes", "--data", str(syn), "--scene", "nope", "--out", str(tmp_path / "y.mcap")]) == 2
    )
    err = capsys.readouterr().err
    assert err.startswith("sparse4d-bag: error:") and "no scene named 'nope'" in err
    assert not (tmp_path / "y.mcap").exists() and not (tmp_path / "y.bag_rig.json").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
    shutil.rmtree(tmp_path)


# -- several bags: here and on Ray -------------------------------------------------------------------


def read_tracks(path):
    return [json.loads(x) for x in Path(path).read_text().splitlines()]


def test_several_bags_write_one_folder_each_and_a_rerun_skips_them(bags, reference, tmp_path, capsys):
    other = shutil.copy(bags["ros1"][0], tmp_path / "other.bag")
    out = tmp_path / "out"
    model = runtime.default_model_dir()
    argv = ["--bag", bags["mcap"][0], other, "--bag-rig", bags["mcap"][1], "--model", model, "--out", out, "--no-bar"]
    rc, _, err = cli(capsys, *argv)
    assert rc == 0, err
    assert sorted(p.name for p in out.iterdir()) == ["other", "run.json", "scene", "summary.json"]
    ref = reference["paper"].samples
    for name in ("scene", "other"):
        got = read_tracks(out / name / "tracks.jsonl")
        assert [x["track_ids"] for x in got] == [s["track_ids"] for s in ref]
    assert [b["frames"] for b in json.loads((out / "summary.json").read_text())["bags"]] == [FRAMES, FRAMES]
    before = (out / "scene" / "tracks.jsonl").stat().st_mtime_ns
    rc, _, err = cli(capsys, *argv)
    assert rc == 0 and err.count("done before") == 2
    assert (out / "scene" / "tracks.jsonl").stat().st_mtime_ns == before
    # run.json records the bags and the bag rig (not the rig as the run's data)
    run = json.loads((out / "run.json").read_text())
    assert [(b["name"], b["path"]) for b in run["bags"]] == [("scene", str(bags["mcap"][0])), ("other", str(other))]
    assert run["bags"][1]["size"] == Path(other).stat().st_size and run["bag_rig"] == str(bags["mcap"][1])
    assert "data" not in run and "version" not in run
    # other settings over them are refused, naming the folders to delete (a bag run has no OUT/scenes)
    rc, _, err = cli(capsys, *argv, "--tracking", "official")
    assert rc == 2 and err.strip() == (
        f"sparse4d-run: error: --out: {out} holds 2 bags made with tracking = 'paper', not 'official'; "
        f"use another --out (or delete {out / 'scene'} and {out / 'other'})"
    )
    # two recordings with one name would write one folder: refused before anything runs
    rc, _, err = cli(
        capsys,
        "--bag",
        bags["mcap"][0],
        bags["ros1"][0],
        "--bag-rig",
        bags["mcap"][1],
        "--model",
        model,
        "--out",
        tmp_path / "o3",
    )
    assert rc == 2 and "share the name 'scene'" in err and not (tmp_path / "o3").exists()


def test_resume_reruns_a_bag_that_changed_or_whose_result_is_damaged_and_skips_an_unchanged_one(tmp_path, capsys):
    """Issue 29: a truncated bag is run (exit 1, its first frames kept); the full bag copied back is run
    again, not skipped; so is another bag under the same name (same size and modification time too), a
    tracks.jsonl cut mid-line and a summary without its completion record. Only an unchanged bag whose
    run ended cleanly is skipped."""
    made = resume_bags(tmp_path / "made")
    drive, out = tmp_path / "drive.mcap", tmp_path / "out_drive"
    drive.write_bytes(made["cut"])
    argv = ["--bag", drive, "--bag-rig", made["rig"], "--model", runtime.default_model_dir(), "--out", out, "--no-bar"]
    rc, _, err = cli(capsys, *argv)
    assert rc == 1 and f"damaged bag {drive}" in err
    assert len(read_tracks(out / "tracks.jsonl")) == BAG_FRAMES - 1
    rc, _, err = cli(capsys, *argv)  # the same damaged bag: its run did not end cleanly, so it runs again
    assert rc == 1 and f"{drive}: its last run did not finish cleanly ({drive}: " in err and "done before" not in err

    shutil.copy(made["full"], drive)  # the full bag copied back
    rc, _, err = cli(capsys, *argv)
    assert rc == 0, err
    assert f"{drive}: changed since its result (size {len(made['cut'])} -> {drive.stat().st_size}, modified " in err
    assert "done before" not in err
    first = read_tracks(out / "tracks.jsonl")
    assert len(first) == BAG_FRAMES
    run = json.loads((out / "run.json").read_text())
    st = drive.stat()
    assert run["bags"] == [
        {
            "name": "drive",
            "path": str(drive),
            "size": st.st_size,
            "mtime_ns": st.st_mtime_ns,
            "ends_sha256": run["bags"][0]["ends_sha256"],
        }
    ]
    assert run["bag_rig"] == str(made["rig"]) and "data" not in run

    before = (out / "tracks.jsonl").stat().st_mtime_ns
    rc, _, err = cli(capsys, *argv)  # unchanged: skipped, nothing rewritten
    assert rc == 0 and f"{drive}: done before ({out / 'tracks.jsonl'}), skipped" in err and ", rerun" not in err
    assert (out / "tracks.jsonl").stat().st_mtime_ns == before

    # another recording written under the same name, with the same size and modification time
    assert made["other"].stat().st_size == st.st_size
    shutil.copy(made["other"], drive)
    os.utime(drive, ns=(st.st_atime_ns, st.st_mtime_ns))
    rc, _, err = cli(capsys, *argv)
    assert rc == 0 and f"{drive}: changed since its result (first and last MiB differ), rerun" in err
    second = read_tracks(out / "tracks.jsonl")
    assert len(second) == BAG_FRAMES and [x["boxes"] for x in second] != [x["boxes"] for x in first]
    whole = (out / "tracks.jsonl").read_bytes()

    cut_mid_line(out / "tracks.jsonl")  # a result cut short: rerun, and whole again
    rc, _, err = cli(capsys, *argv)
    size = len(whole) // 2
    assert (
        rc == 0
        and f"{drive}: its result is damaged ({out / 'tracks.jsonl'} is not the file its run wrote: size {len(whole)} -> {size}"
        in err
    )
    assert (out / "tracks.jsonl").read_bytes() == whole
    drop_record(out / "summary.json")  # the summary an older version wrote: rerun
    rc, _, err = cli(capsys, *argv)
    assert rc == 0 and f"{drive}: its result {out / 'summary.json'} has no completion record" in err
    assert (out / "tracks.jsonl").read_bytes() == whole

    # other settings are refused, naming what a bag run has (no OUT/scenes)
    rc, _, err = cli(capsys, *argv, "--decode-reduce", "2")
    assert rc == 2 and err.strip() == (
        f"sparse4d-run: error: --out: {out} holds 1 bag made with decode_reduce = 1, not 2; use another --out "
        f"(or delete {out / 'tracks.jsonl'} and {out / 'summary.json'})"
    )


def test_the_ray_path_runs_each_bag_as_one_unit_and_matches_the_single_process_run(syn, scene, bags, tmp_path, capsys):
    pytest.importorskip("ray", reason="--ray needs the fleet extra (pip install 'sparse4d-edge[fleet]')")
    second = shutil.copy(bags["ros1"][0], tmp_path / "second.bag")
    model = runtime.default_model_dir()
    single = tmp_path / "single"
    rc, _, err = cli(
        capsys, "--bag", bags["mcap"][0], "--bag-rig", bags["mcap"][1], "--model", model, "--out", single, "--no-bar"
    )
    assert rc == 0, err
    fleet = tmp_path / "fleet"
    argv = [
        "--bag",
        bags["mcap"][0],
        second,
        "--bag-rig",
        bags["mcap"][1],
        "--model",
        model,
        "--out",
        fleet,
        "--no-bar",
    ]
    rc, _, err = cli(capsys, *argv, "--ray", "--workers", "2")
    assert rc == 0, err
    ref = read_tracks(single / "tracks.jsonl")
    for name in ("scene", "second"):
        got = read_tracks(fleet / name / "tracks.jsonl")
        assert [x["track_ids"] for x in got] == [x["track_ids"] for x in ref]
        assert [x["boxes"] for x in got] == [x["boxes"] for x in ref]
        assert json.loads((fleet / name / "summary.json").read_text())["frames"] == FRAMES
    assert json.loads((fleet / "failures.json").read_text()) == []
    # a rerun finds both finished and runs nothing
    rc, out, err = cli(capsys, *argv, "--ray", "--workers", "2")
    assert rc == 0 and json.loads((fleet / "fleet_summary.json").read_text())["units_skipped"] == 2


# -- viewers on the bag path ---------------------------------------------------------------------------


def test_the_bag_path_writes_an_mcap_and_rrd_that_equal_its_tracks(bags, tmp_path, capsys):
    pytest.importorskip("foxglove", reason="--mcap needs the viz extra (pip install 'sparse4d-edge[viz]')")
    pytest.importorskip("rerun", reason="--rerun needs the viz extra (pip install 'sparse4d-edge[viz]')")
    from test_viz import entity_boxes, read_mcap, rrd_rows, stamp_of

    bag, rig_path = bags["mcap"]
    out = tmp_path / "out"
    argv = ["--bag", bag, "--bag-rig", rig_path, "--model", runtime.default_model_dir(), "--out", out, "--no-bar"]
    rc, _, err = cli(capsys, *argv, "--mcap", tmp_path / "v.mcap", "--rerun", tmp_path / "v.rrd")
    assert rc == 0, err
    lines = read_tracks(out / "tracks.jsonl")
    by_topic, schemas, _ = read_mcap(tmp_path / "v.mcap")
    updates = by_topic["/sparse4d/detections"]
    assert len(updates) == len(lines) == FRAMES
    for (log_time, update), line in zip(updates, lines):
        assert log_time == line["stamp_ns"]
        got = entity_boxes(update)
        assert len(got) == len(line["boxes"])
        for box, tid in zip(line["boxes"], line["track_ids"]):
            pos, _size, _yaw, meta, _text, frame_id = got[f"track-{tid}"]
            assert frame_id == "LIDAR_TOP" and meta["track_id"] == str(tid)
            np.testing.assert_allclose(pos, box[:3], atol=1e-9)
        assert all(stamp_of(e) == line["stamp_ns"] for e in update.entities)
    # the bag's own images, calibrations and tf are not written again; the annotations are the documented topics
    assert "/CAM_FRONT/image_rect_compressed" not in by_topic and "/tf" not in by_topic
    assert schemas["/CAM_FRONT/annotations"] == "foxglove.ImageAnnotations" and "/sparse4d/tf" not in by_topic
    boxes = rrd_rows(tmp_path / "v.rrd")["/map/base_link/LIDAR_TOP/boxes"]
    assert [len(r["Boxes3D:centers"]) for r in boxes] == [len(x["boxes"]) for x in lines]
    assert [r["track_id"] for r in boxes] == [x["track_ids"] for x in lines]


def test_prefetched_frames_are_the_same_frames_and_errors_reach_the_caller(engine, bags):
    bag, rig_path = bags["mcap"]
    bag_rig = BagRig.from_json(rig_path)
    with BagReader(bag, bag_rig, input_size=engine.image_size) as reader:
        plain = list(reader.frames())
    with BagReader(bag, bag_rig, input_size=engine.image_size) as reader:
        ahead = list(reader.frames(prefetch=2))
    assert [f.stamp_ns for f in ahead] == [f.stamp_ns for f in plain]
    for a, b in zip(ahead, plain):
        assert all(np.array_equal(x, y) for x, y in zip(a.frame.images, b.frame.images))
        assert np.array_equal(a.frame.lidar2img, b.frame.lidar2img)
    from runtime.bag import _ahead

    def broken():
        yield 1
        raise BagError("x.mcap: boom")

    got = []
    with pytest.raises(BagError, match="boom"):
        for v in _ahead(broken(), 1):
            got.append(v)
    assert got == [1]


def test_odometry_in_place_of_tf_gives_the_same_frames(engine, reference, bags, tmp_path):
    """The vehicle poses as nav_msgs/Odometry on /odom (no /tf): the bag rig's odometry_topic gives the
    same results as the /tf bag, bit for bit."""
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    src, dst = bags["mcap"][0], tmp_path / "odom"
    with (
        AnyReader([src], default_typestore=ts) as reader,
        Writer(dst, version=9, storage_plugin=StoragePlugin.MCAP) as w,
    ):
        conns = {
            c.topic: w.add_connection(c.topic, c.msgtype, typestore=ts) for c in reader.connections if c.topic != "/tf"
        }
        odom = w.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=ts)
        for c, t, raw in reader.messages():
            msg = reader.deserialize(raw, c.msgtype)
            if c.topic != "/tf":
                w.write(conns[c.topic], t, ts.serialize_cdr(msg, c.msgtype))
                continue
            for tr in msg.transforms:
                p, q = tr.transform.translation, tr.transform.rotation
                pose = T["geometry_msgs/msg/PoseWithCovariance"](
                    pose=T["geometry_msgs/msg/Pose"](
                        position=T["geometry_msgs/msg/Point"](x=p.x, y=p.y, z=p.z), orientation=q
                    ),
                    covariance=np.zeros(36),
                )
                twist = T["geometry_msgs/msg/TwistWithCovariance"](
                    twist=T["geometry_msgs/msg/Twist"](
                        linear=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                        angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                    ),
                    covariance=np.zeros(36),
                )
                o = T["nav_msgs/msg/Odometry"](
                    header=tr.header, child_frame_id=tr.child_frame_id, pose=pose, twist=twist
                )
                w.write(odom, t, ts.serialize_cdr(o, "nav_msgs/msg/Odometry"))
    doc = rig_doc(bags)
    doc["odometry_topic"] = "/odom"
    (tmp_path / "rig.json").write_text(json.dumps(doc))
    results, _ = run_bag_frames(engine, dst, BagRig.from_json(tmp_path / "rig.json"))
    ref = reference["official"].samples
    assert len(results) == len(ref) == FRAMES
    for r, s in zip(results, ref):
        assert np.array_equal(np.asarray(r.boxes, np.float64), np.asarray(s["boxes"]).reshape(-1, 10))
        assert r.track_ids.tolist() == s["track_ids"]
    doc["odometry_topic"] = "/gps_odom"
    (tmp_path / "rig.json").write_text(json.dumps(doc))
    with pytest.raises(BagError, match="odometry_topic '/gps_odom' is not in the bag"):
        BagReader(dst, BagRig.from_json(tmp_path / "rig.json"))


def test_equidistant_cameras_get_fisheye_maps_and_a_bad_model_is_named(engine, bags, tmp_path):
    def fisheye(n):
        def edit(topic, msg, t):
            if topic.endswith("camera_info"):
                msg.distortion_model = "equidistant" if n else "kannala"
                msg.d = np.array([0.02, 0.001, 0.0, 0.0, 0.0][: n or 4])
            return [(msg, t)]

        return edit

    rig = BagRig.from_json(bags["mcap"][1])
    bag = rewrite(bags["mcap"][0], tmp_path / "fisheye", fisheye(4))
    with BagReader(bag, rig, input_size=engine.image_size) as reader:
        assert all(m.distortion_model == "equidistant" and m.maps is not None for m in reader.cameras)
        first = next(reader.frames())
    assert all(im is not None and im.shape == (*IMAGE_SIZE, 3) for im in first.frame.images)
    bag5 = rewrite(bags["mcap"][0], tmp_path / "fisheye5", fisheye(5))
    with pytest.raises(BagError, match="equidistant distortion needs 4 coefficients, got 5"):
        BagReader(bag5, rig)
    other = rewrite(bags["mcap"][0], tmp_path / "kannala", fisheye(0))
    with pytest.raises(BagError, match="unsupported distortion_model 'kannala'"):
        BagReader(other, rig)


def test_a_tracks_line_of_the_first_layout_still_reads_its_class_ids():
    from runtime.apps.bag_runner import line_labels

    assert line_labels({"labels": [3, 0], "names": ["bus", "car"]}) == [3, 0]
    assert line_labels({"labels": ["bus", "car"], "label_ids": [3, 0]}) == [3, 0]  # before 2026-12-25
