"""The live node: camera topics on the DDS bus through a runtime.Session, detections back on the bus.

    node = Node(engine, [("", BagRig.from_json("rig.json"))], bus, NodeOptions())
    node.start()            # subscribes; one inference thread per rig
    node.wait()             # until stop() (SIGINT / SIGTERM in sparse4d-node), or a rig's configuration error
    node.stop()

Per rig (a bag rig JSON: the same one `sparse4d-run --bag` takes):
- **in**: each camera's image topic and CameraInfo topic, /tf and /tf_static (or the odometry topic);
- **the rig** is built, as the bag path builds it (runtime.bag.CameraFrames), from the first CameraInfo of
  each camera and /tf_static, once the vehicle has a pose on /tf. Until then the node logs every few
  seconds which topics it still waits for; after `wait_s` it stops with that line (a configuration error);
- **sync**: runtime.sync.FrameAssembler with the bag rig's anchor camera and stamp difference, its queue
  bounded (`max_queue`: when inference is slower than the anchor rate, the oldest waiting set is dropped
  and counted). A camera that stops publishing is masked in the frames the others complete; after
  `camera_timeout_s` it is reported missing in the diagnostics, until its images come back. When every
  stream goes quiet for `idle_flush_s`, the open sets are completed, so the last frame of a stream runs;
- **poses**: each set waits (up to `tf_wait_s`) until /tf covers its image stamps, then the poses are
  interpolated as on the bag path; a set outside the tf range is skipped and counted;
- **out**, stamped with the anchor image's stamp, in the model frame: vision_msgs/Detection3DArray on
  `<ns>/sparse4d/detections`, visualization_msgs/MarkerArray on `<ns>/sparse4d/markers`,
  autoware_perception_msgs/TrackedObjects on `<ns>/sparse4d/objects` (with `autoware`), and one
  diagnostic_msgs/DiagnosticArray on /diagnostics every second for all rigs.

A payload that does not deserialise, an image of another encoding than the bag rig says, or one that does
not decode, is counted and logged once per topic, and its camera is masked. An image whose size disagrees
with its CameraInfo stops the node with the bag path's line (the rig is wrong). Time going backwards (a
replayed recording) resets the instance bank, and the resets are counted.
"""

from __future__ import annotations

import functools
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from runtime.bag import (
    CAMERA_INFO_TYPE,
    COMPRESSED,
    ODOMETRY_TYPE,
    TF_TYPE,
    BagError,
    CameraFrames,
    _ns,  # a builtin_interfaces/Time in integer ns: the bag path's one conversion
)
from runtime.bag_rig import BagRig
from runtime.errors import InputError
from runtime.instance_bank import InstanceBankConfig
from runtime.protocols import InferenceEngine
from runtime.session import RESET_BACKWARDS, Result
from runtime.sync import FrameAssembler
from runtime.tf import TfError

from . import outputs
from .dds import LATCHED, RELIABLE, SENSOR, TF, Bus, QosProfile, Received

PROG = "sparse4d-node"
DETECTIONS_TYPE = "vision_msgs/msg/Detection3DArray"
MARKERS_TYPE = "visualization_msgs/msg/MarkerArray"
OBJECTS_TYPE = "autoware_perception_msgs/msg/TrackedObjects"
DIAGNOSTICS_TYPE = "diagnostic_msgs/msg/DiagnosticArray"
TF_BACKWARDS_NS = 1_000_000_000  # a /tf sample this much older than the newest: the source restarted
TF_KEEP_NS = 30_000_000_000  # /tf samples kept behind the newest
LATENCY_WINDOW = 512  # frames the latency percentiles are taken over


@dataclass
class NodeOptions:
    """The node's settings (sparse4d-node's flags)."""

    bank: InstanceBankConfig = field(default_factory=InstanceBankConfig)  # each rig's Session (tracking, ...)
    reliable: bool = False  # images and CameraInfo on reliable QoS (default: best effort, keep last 5)
    image_depth: int = 5
    max_queue: int = 2
    wait_s: float = 30.0
    camera_timeout_s: float = 2.0
    idle_flush_s: float = 0.5
    tf_wait_s: float = 0.5
    autoware: bool = False
    diagnostics_period_s: float = 1.0
    log_period_s: float = 5.0


def percentile(values: Sequence[float], q: float) -> float | None:
    return float(np.percentile(np.asarray(values, dtype=np.float64), q)) if len(values) else None


@dataclass
class RigStats:
    """What one rig's node met: per camera, messages received, refused (undeserialisable, wrong encoding)
    and the last arrival (time.monotonic); frames run, resets;
    per frame, the seconds of each stage (deserialise, sync, decode and poses, step, publish), the
    latency from the anchor image's write on the bus to the detections' publication, and from the
    arrival of the set's last image (when the set was complete) to that publication."""

    received: dict[str, int]
    refused: dict[str, int]
    last_seen: dict[str, float | None]
    frames: int = 0
    resets: int = 0
    tf_resets: int = 0
    boxes: int = 0
    max_behind: int = 0  # the most anchor images that had come after a set when inference took it
    deserialize_s: float = 0.0
    messages: int = 0
    sync_s: float = 0.0
    stages: dict[str, deque] = field(
        default_factory=lambda: {
            k: deque(maxlen=LATENCY_WINDOW) for k in ("frame", "step", "publish", "latency", "dds", "after_last")
        }
    )


class LiveRig(CameraFrames):
    """One camera rig on the bus: its subscriptions, rig, assembler, Session and inference thread."""

    def __init__(self, node: Node, namespace: str, bag_rig: BagRig, label: str):
        super().__init__(f"{PROG} {label}", bag_rig, input_size=node.engine.image_size)
        self.node, self.namespace, self.label = node, namespace, label
        self.sync = FrameAssembler(
            bag_rig.names, bag_rig.anchor_camera, bag_rig.max_stamp_diff_s, max_queue=node.options.max_queue
        )
        self.stats.sync = self.sync.stats
        names = bag_rig.names
        self.live = RigStats(dict.fromkeys(names, 0), dict.fromkeys(names, 0), dict.fromkeys(names))
        self._infos: dict[int, Any] = {}
        self._lock = threading.Lock()  # the tf tree: added to on the bus thread, read on the inference thread
        self._tf_newest: int | None = None
        self._ready = False
        self._logged: set[str] = set()
        self._anchor_times: dict[int, tuple[int, int]] = {}  # anchor stamp -> (source ns, arrival ns)
        self._last_image = time.monotonic()
        self.thread: threading.Thread | None = None
        self.session: Any = None
        self.diag_counts: dict[str, int] | None = None  # received counts at the last diagnostics
        bus, o = node.bus, node.options
        image_qos = QosProfile(reliable=o.reliable, depth=o.image_depth)
        for i, cam in enumerate(bag_rig.cameras):
            bus.subscribe(cam.image_topic, self._image_type(i), image_qos, functools.partial(self._on_image, i))
            bus.subscribe(cam.camera_info_topic, CAMERA_INFO_TYPE, image_qos, functools.partial(self._on_info, i))
        if bag_rig.odometry_topic is None:
            bus.subscribe(bag_rig.tf_topic, TF_TYPE, TF, lambda r: self._on_tf(r, static=False))
        else:
            bus.subscribe(bag_rig.odometry_topic, ODOMETRY_TYPE, SENSOR, lambda r: self._on_tf(r, static=False))
        bus.subscribe(bag_rig.tf_static_topic, TF_TYPE, LATCHED, lambda r: self._on_tf(r, static=True))
        prefix = namespace.rstrip("/")
        self.topics = {
            "detections": f"{prefix}/sparse4d/detections",
            "markers": f"{prefix}/sparse4d/markers",
            **({"objects": f"{prefix}/sparse4d/objects"} if o.autoware else {}),
        }
        self.pub_detections = bus.publisher(self.topics["detections"], DETECTIONS_TYPE, RELIABLE)
        self.pub_markers = bus.publisher(self.topics["markers"], MARKERS_TYPE, RELIABLE)
        self.pub_objects = bus.publisher(self.topics["objects"], OBJECTS_TYPE, RELIABLE) if o.autoware else None

    def _image_type(self, i: int) -> str:
        enc = self.bag_rig.cameras[i].encoding
        return "sensor_msgs/msg/CompressedImage" if enc in COMPRESSED else "sensor_msgs/msg/Image"

    def log_once(self, key: str, line: str) -> None:
        if key not in self._logged:
            self._logged.add(key)
            self.node.log(line)

    # -- the bus thread ------------------------------------------------------------------------------

    def _on_info(self, i: int, r: Received) -> None:
        if r.msg is None:
            self.log_once(r.topic, f"{r.topic}: a CameraInfo that does not deserialise ({r.error}); skipped")
        elif i not in self._infos:
            self._infos[i] = r.msg

    def _on_tf(self, r: Received, static: bool) -> None:
        if r.msg is None:
            self.log_once(r.topic, f"{r.topic}: a message that does not deserialise ({r.error}); skipped")
            return
        is_tf = hasattr(r.msg, "transforms")  # else a nav_msgs/Odometry
        stamps = [_ns(ts.header.stamp) for ts in r.msg.transforms] if is_tf else [_ns(r.msg.header.stamp)]
        with self._lock:
            if not static and stamps:
                newest = max(stamps)
                if self._tf_newest is not None and newest < self._tf_newest - TF_BACKWARDS_NS:
                    self.tf.clear_moving()  # the source's time went back: its old samples describe another run
                    self.live.tf_resets += 1
                    self._tf_newest = None
                self._tf_newest = newest if self._tf_newest is None else max(self._tf_newest, newest)
                self.tf.forget_before(self._tf_newest - TF_KEEP_NS)
            try:
                if is_tf:
                    self.add_tf(r.msg, static)
                else:
                    self.add_odometry(r.msg)
            except TfError as exc:
                self.log_once(f"tf {exc}", f"{r.topic}: {exc}; skipped")

    def _on_image(self, i: int, r: Received) -> None:
        cam = self.bag_rig.cameras[i]
        live = self.live
        live.received[cam.name] += 1
        live.last_seen[cam.name] = self._last_image = time.monotonic()
        live.messages += 1
        live.deserialize_s += r.deserialize_s
        msg, why = r.msg, r.error
        if msg is not None:
            if cam.encoding in COMPRESSED:
                fmt = str(msg.format).lower()
                if cam.encoding not in fmt and not (cam.encoding == "jpeg" and "jpg" in fmt):
                    why = f"CompressedImage format {msg.format!r}, the bag rig says {cam.encoding!r}"
            elif str(msg.encoding) != cam.encoding:
                why = f"Image encoding {msg.encoding!r}, the bag rig says {cam.encoding!r}"
        if msg is None or why is not None:
            live.refused[cam.name] += 1
            self.log_once(r.topic, f"{r.topic} ({cam.name}): {why}; its images are counted and left out")
            return
        stamp_ns = _ns(msg.header.stamp)  # pushed before the rig is complete too: its first sets wait in the queue
        clock = time.perf_counter()
        if cam.name == self.bag_rig.anchor_camera:
            self._anchor_times[stamp_ns] = (r.source_stamp_ns, time.time_ns())
            if len(self._anchor_times) > 4 * LATENCY_WINDOW:
                self._anchor_times.pop(next(iter(self._anchor_times)))
        self.sync.push(cam.name, stamp_ns, msg)
        live.sync_s += time.perf_counter() - clock

    # -- the inference thread ------------------------------------------------------------------------

    def wait_ready(self) -> None:
        """Block until the rig is complete. InputError after wait_s, naming what is missing; BagError at
        once for a CameraInfo the bag path refuses too."""
        o = self.node.options
        start = last_log = time.monotonic()
        while not self.node.stopping.is_set():
            missing = [c.camera_info_topic for i, c in enumerate(self.bag_rig.cameras) if i not in self._infos]
            why = None
            if not missing:
                with self._lock:
                    self.cameras = [self._camera_model(i, self._infos[i]) for i in range(len(self.bag_rig.cameras))]
                    try:
                        self._build_rig()
                    except BagError as exc:
                        why = str(exc).split(": ", 1)[-1]
                if why is None:
                    self._ready = True
                    return
            now = time.monotonic()
            waiting = f"CameraInfo on {missing}" if missing else why
            if now - start >= o.wait_s:
                raise InputError(
                    f"--bag-rig {self.label}",
                    f"no complete rig within --wait {o.wait_s:g} s: still waiting for {waiting}",
                )
            if now - last_log >= o.log_period_s:
                self.node.log(f"{self.label}: waiting for {waiting}")
                last_log = now
            time.sleep(0.05)

    def _await_tf(self, stamps: list[int]) -> None:
        """Wait (up to tf_wait_s) until /tf has a sample at or after the newest image stamp of a set."""
        deadline = time.monotonic() + self.node.options.tf_wait_s
        newest = max(stamps)
        while time.monotonic() < deadline and not self.node.stopping.is_set():
            with self._lock:
                if self._tf_newest is not None and self._tf_newest >= newest:
                    return
            time.sleep(0.002)

    def run(self) -> None:
        """The inference thread: sets in, results out, until the node stops."""
        import runtime

        try:
            self.wait_ready()
        except BaseException as exc:  # noqa: BLE001 - handed to the node, which ends with its line
            self.node.fail(exc)
            return
        if self.node.stopping.is_set():
            return
        self.session = runtime.Session(self.node.engine, rig=self.rig, bank=self.node.options.bank)
        self.node.log(f"{self.label}: rig complete ({len(self.rig.cameras)} cameras); running")
        topics = [c.image_topic for c in self.bag_rig.cameras]
        index = 0
        o = self.node.options
        while not self.node.stopping.is_set():
            synced = self.sync.pop(timeout=0.05)
            if synced is None:
                if self.sync.open_sets and time.monotonic() - self._last_image > o.idle_flush_s:
                    self.sync.flush()
                continue
            self.live.max_behind = max(self.live.max_behind, synced.behind)
            t0 = time.perf_counter()
            self._await_tf([m.stamp_ns for m in synced.messages if m is not None])
            try:
                with self._lock:
                    bf = self._frame(index, synced, topics)
            except BagError as exc:  # an image that disagrees with its CameraInfo: the rig is wrong, as on the bag path
                self.node.fail(exc)
                return
            index += 1
            if bf is None:
                continue
            result = self.session.step(bf.frame)
            self.live.resets += result.reset == RESET_BACKWARDS  # a stamp that does not follow the last one
            t1 = time.perf_counter()
            self.publish(result, bf.stamp_ns)
            t2 = time.perf_counter()
            live = self.live
            live.stages["after_last"].append(
                time.monotonic() - max(m.arrived for m in synced.messages if m is not None)
            )
            live.frames += 1
            live.boxes += len(result)
            live.stages["frame"].append(t1 - t0 - result.timings.get("step", 0.0))
            live.stages["step"].append(result.timings.get("step", t1 - t0))
            live.stages["publish"].append(t2 - t1)
            times = self._anchor_times.pop(bf.stamp_ns, None)
            if times is not None:
                source_ns, arrival_ns = times
                live.stages["latency"].append((time.time_ns() - source_ns) * 1e-9)
                live.stages["dds"].append((arrival_ns - source_ns) * 1e-9)

    def publish(self, result: Result, stamp_ns: int) -> None:
        types, frame_id = self.node.bus.types, self.bag_rig.model_frame
        self.pub_detections.publish(outputs.detections(types, result, stamp_ns, frame_id))
        self.pub_markers.publish(outputs.markers(types, result, stamp_ns, frame_id))
        if self.pub_objects is not None:
            self.pub_objects.publish(outputs.tracked_objects(types, result, stamp_ns, frame_id))

    # -- reports -------------------------------------------------------------------------------------

    def missing_cameras(self, now: float) -> list[str]:
        t = self.node.options.camera_timeout_s
        return [n for n, seen in self.live.last_seen.items() if seen is None or now - seen > t]

    def summary(self) -> dict:
        """The rig's counts and latencies (the diagnostics' values and the node's last lines)."""
        live, sync = self.live, self.sync.stats
        ms = {k: (percentile(v, 50), percentile(v, 99)) for k, v in live.stages.items()}
        return {
            "frames": live.frames,
            "boxes": live.boxes,
            "dropped": sync.dropped,
            "missing_camera_frames": sum(sync.missing.values()),
            "resets": live.resets,
            "tf_resets": live.tf_resets,
            "skipped_no_pose": len(self.stats.skipped_no_pose),
            "undecodable": sum(self.stats.undecodable.values()),
            "refused": sum(live.refused.values()),
            "queue_max": sync.max_queue_seen,
            "max_frames_behind": live.max_behind,
            "latency_p50_ms": None if ms["latency"][0] is None else 1000 * ms["latency"][0],
            "latency_p99_ms": None if ms["latency"][1] is None else 1000 * ms["latency"][1],
            "after_last_image_p50_ms": None if ms["after_last"][0] is None else 1000 * ms["after_last"][0],
            "after_last_image_p99_ms": None if ms["after_last"][1] is None else 1000 * ms["after_last"][1],
            "step_p50_ms": None if ms["step"][0] is None else 1000 * ms["step"][0],
            "dds_p50_ms": None if ms["dds"][0] is None else 1000 * ms["dds"][0],
            "frame_p50_ms": None if ms["frame"][0] is None else 1000 * ms["frame"][0],
            "publish_p50_ms": None if ms["publish"][0] is None else 1000 * ms["publish"][0],
            "deserialize_ms_per_message": 1000 * live.deserialize_s / max(live.messages, 1),
            "sync_ms_per_message": 1000 * live.sync_s / max(live.messages, 1),
        }


class Node:
    """sparse4d-node's core: one Engine, one bus, one LiveRig (Session, thread) per bag rig."""

    def __init__(
        self,
        engine: InferenceEngine,
        rigs: list[tuple[str, str, BagRig]],
        bus: Bus,
        options: NodeOptions,
        log: Callable[[str], None] | None = None,
    ) -> None:
        """rigs: (namespace, label, bag rig) each; log(line) prints a progress line (default: stderr)."""
        if engine.num_cams is not None:
            for _, label, br in rigs:
                if int(engine.num_cams) != len(br.cameras):
                    raise InputError(
                        f"--bag-rig {label}",
                        f"the model takes {engine.num_cams} cameras, the bag rig names {len(br.cameras)} ({br.names})",
                    )
        self.engine, self.bus, self.options = engine, bus, options
        self._log = log or (lambda line: print(f"[{PROG}] {line}", file=sys.stderr, flush=True))
        self.stopping = threading.Event()
        self.error: BaseException | None = None
        self.rigs = [LiveRig(self, ns, br, label) for ns, label, br in rigs]
        self.pub_diagnostics = bus.publisher("/diagnostics", DIAGNOSTICS_TYPE, RELIABLE)
        self._cpu: str | None = None
        self._last_diag: float | None = None

    def log(self, line: str) -> None:
        self._log(line)

    def fail(self, exc: BaseException) -> None:
        self.error = exc
        self.stopping.set()

    def start(self) -> None:
        self.bus.spin_in_thread()
        for rig in self.rigs:
            rig.thread = threading.Thread(target=rig.run, name=f"sparse4d-infer-{rig.label}", daemon=True)
            rig.thread.start()

    def wait(self, until: threading.Event | None = None) -> None:
        """Publish the diagnostics every period until stop() or `until` is set (or a rig failed)."""
        next_t = time.monotonic()
        while not self.stopping.is_set() and not (until is not None and until.is_set()):
            if time.monotonic() >= next_t:
                self.publish_diagnostics()
                next_t += self.options.diagnostics_period_s
            time.sleep(0.05)

    def stop(self) -> None:
        """Let each rig finish the frame in flight, then leave the bus."""
        self.stopping.set()
        for rig in self.rigs:
            if rig.thread is not None:
                rig.thread.join(timeout=60)
        self.bus.close()

    def publish_diagnostics(self) -> None:
        """One diagnostic_msgs/DiagnosticArray on /diagnostics: a status per rig (statuses)."""
        self.pub_diagnostics.publish(
            outputs.diagnostics(self.bus.types, time.time_ns(), self.statuses(time.monotonic()))
        )

    def statuses(self, now: float) -> list[tuple[str, int, str, str, dict]]:
        """Each rig's (name, level 0 OK / 1 WARN, message, CPU class, values) at time.monotonic() `now`:
        the input rate per camera since the last call, the counts and latencies, the missing cameras."""
        from runtime.cpuinfo import cpu_info

        if self._cpu is None:
            self._cpu = cpu_info()["isa_class"]
        period = max(now - self._last_diag, 1e-3) if self._last_diag is not None else None
        self._last_diag = now
        statuses = []
        for rig in self.rigs:
            s = rig.summary()
            missing = rig.missing_cameras(now) if rig._ready else rig.bag_rig.names
            counts = dict(rig.live.received)
            before = rig.diag_counts or dict.fromkeys(counts, 0)
            rig.diag_counts = counts
            values = {
                **{
                    f"input_hz/{n}": "" if period is None else f"{(c - before[n]) / period:.2f}"
                    for n, c in counts.items()
                },
                **{k: ("" if v is None else f"{v:.3f}" if isinstance(v, float) else v) for k, v in s.items()},
                "missing_cameras": ",".join(missing),
                "backend": self.engine.describe() if hasattr(self.engine, "describe") else type(self.engine).__name__,
                "cpu_class": self._cpu,
            }
            level = 0 if rig._ready and not missing else 1
            msg = "running" if rig._ready else "waiting for the rig"
            if rig._ready and missing:
                msg = f"cameras missing: {', '.join(missing)}"
            statuses.append((f"{PROG}: {rig.label}", level, msg, self._cpu, values))
        return statuses
