"""Recordings onto the bus and back: `sparse4d-bag play` and `sparse4d-bag record`.

    play("scene.mcap", bus, rate=0.25)                 # at a quarter of the recorded pace
    record("out.mcap", bus, ["/sparse4d/detections"], duration_s=30)

play publishes each message of a rosbag2 (MCAP, sqlite3) or ROS 1 bag at its recorded pace (its log time;
`rate` times faster), with the QoS each kind of topic has in ROS 2: sensor QoS for images and CameraInfo
(best effort, keep last 5; `reliable` for drivers that need it), reliable and transient local for
/tf_static, reliable for /tf and the rest. A rosbag2 payload is sent as it is stored (it is the XCDR1 the
bus carries). A ROS 1 bag is refused with the command that converts it. With `loop` it starts again at
the end, so the stamps go back in time once a loop.

record writes what it hears on the given topics as a rosbag2 MCAP file (whole or not at all): it learns
each topic's type from DDS discovery (the writers' type names; it waits up to `discover_s` for all of
them first, and takes up a topic whose writer comes later), reads with the QoS the writers offer, and
stores each payload with its arrival time. Foxglove and `ros2 bag` open the file.
"""

from __future__ import annotations

import shutil
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from runtime.bag import CAMERA_INFO_TYPE, IMAGE_TYPES, bag_paths
from runtime.errors import InputError
from runtime.protocols import StrPath

from . import missing_extra
from .dds import LATCHED, RELIABLE, SENSOR, TF, Bus, QosProfile, Received


def topic_qos(topic: str, msgtype: str, reliable: bool, tf_static_topic: str = "/tf_static") -> QosProfile:
    """The QoS ROS 2 publishers give a topic of this kind (module docstring)."""
    if topic == tf_static_topic:
        return LATCHED
    if msgtype in IMAGE_TYPES or msgtype == CAMERA_INFO_TYPE:
        return RELIABLE if reliable else SENSOR
    if msgtype == "tf2_msgs/msg/TFMessage":
        return TF
    return RELIABLE


@dataclass
class PlayStats:
    """What play sent: messages per topic, loops completed, and how far behind its schedule it fell (s)."""

    sent: dict[str, int] = field(default_factory=dict)
    loops: int = 0
    max_lag_s: float = 0.0


def play(
    bag: StrPath,
    bus: Bus,
    rate: float = 1.0,
    loop: bool = False,
    reliable: bool = False,
    wait_for_readers_s: float = 2.0,
    stop: threading.Event | None = None,
    topics: list[str] | None = None,
    on_message: Callable[[str, int], None] | None = None,
) -> PlayStats:
    """Publish a recording onto the bus (module docstring) until its end, or until `stop` is set.

    wait_for_readers_s: before the first message, wait up to this long until every image topic has a
    reader (discovery takes a moment; a best-effort reader that comes late misses what went before)."""
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore
    except ImportError as exc:
        raise missing_extra(exc, "playing a bag") from None
    if not 0 < rate <= 1000:
        raise InputError("--rate", f"expected a factor in (0, 1000] of the recorded pace, got {rate}")
    paths = bag_paths(bag)
    if paths[0].suffix == ".bag":
        raise InputError(
            "BAG",
            f"{paths[0]} is a ROS 1 bag; play sends ROS 2 messages: convert it first (rosbags-convert --src "
            f"{paths[0].name} --dst {paths[0].stem}), or write the scene with sparse4d-bag from-nuscenes",
        )
    stop = stop or threading.Event()
    stats = PlayStats()
    with AnyReader(paths, default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        conns = [c for c in reader.connections if topics is None or c.topic in topics]
        if topics is not None:
            unknown = sorted(set(topics) - {c.topic for c in reader.connections})
            if unknown:
                raise InputError(
                    "--topics",
                    f"{unknown} are not in {paths[0]} (its topics: {sorted({c.topic for c in reader.connections})})",
                )
        pubs = {}
        for c in conns:
            if c.topic not in pubs:
                pubs[c.topic] = bus.publisher(c.topic, c.msgtype, topic_qos(c.topic, c.msgtype, reliable))
                stats.sent[c.topic] = 0
        images = [p for t, p in pubs.items() if p.typename in IMAGE_TYPES]
        deadline = time.monotonic() + wait_for_readers_s
        while images and time.monotonic() < deadline and not stop.is_set() and not all(p.matched() for p in images):
            time.sleep(0.05)
        while not stop.is_set():
            start, first = time.monotonic(), None
            for conn, log_ns, raw in reader.messages(connections=conns):
                if stop.is_set():
                    break
                first = log_ns if first is None else first
                due = start + (log_ns - first) * 1e-9 / rate
                lag = time.monotonic() - due
                if lag < 0:
                    stop.wait(-lag)
                else:
                    stats.max_lag_s = max(stats.max_lag_s, lag)
                pubs[conn.topic].publish_payload(bytes(raw))
                stats.sent[conn.topic] += 1
                if on_message is not None:
                    on_message(conn.topic, log_ns)
            else:
                stats.loops += 1
                if loop:
                    continue
            break
    return stats


class _Discovery:
    """The writers DDS discovery announces for some ROS topics: {topic: (type, the reader QoS that takes what
    the writer offers)} of each wanted topic, as they appear."""

    def __init__(self, bus: Bus, wanted: list[str]):
        from cyclonedds.builtin import BuiltinDataReader, BuiltinTopicDcpsPublication

        self._reader = BuiltinDataReader(bus._dp, BuiltinTopicDcpsPublication)
        self._dds = {("rt/" + t.lstrip("/")): t for t in wanted}
        self.found: dict[str, tuple[str, QosProfile]] = {}

    def poll(self) -> dict[str, tuple[str, QosProfile]]:
        """The wanted topics found since the last poll."""
        from cyclonedds.qos import Policy

        new = {}
        for ep in self._reader.take(N=64):
            topic = self._dds.get(getattr(ep, "topic_name", None) or "")
            if topic is None or topic in self.found or topic in new:
                continue
            pkg, kind, _, name = ep.type_name.split("::")
            q = ep.qos
            reliable = isinstance(q[Policy.Reliability], Policy.Reliability.Reliable)
            latched = q[Policy.Durability] == Policy.Durability.TransientLocal
            new[topic] = (f"{pkg}/{kind}/{name.rstrip('_')}", QosProfile(reliable, 100, latched))
        self.found.update(new)
        return new


@dataclass
class RecordStats:
    """What record wrote: messages per topic, and the topics it never heard a writer of."""

    written: dict[str, int] = field(default_factory=dict)
    unheard: list[str] = field(default_factory=list)


def record(
    out: StrPath,
    bus: Bus,
    topics: list[str],
    duration_s: float | None = None,
    stop: threading.Event | None = None,
    discover_s: float = 10.0,
    on_ready: Callable[[dict[str, str]], None] | None = None,
) -> RecordStats:
    """Write what the bus carries on `topics` into the rosbag2 MCAP file `out` (module docstring) until
    `duration_s` has passed or `stop` is set. The file appears only when complete. on_ready({topic: type})
    once the readers of the topics found are made."""
    try:
        from rosbags.rosbag2 import StoragePlugin, Writer
    except ImportError as exc:
        raise missing_extra(exc, "recording") from None
    out = Path(out)
    if out.suffix != ".mcap":
        raise InputError("OUT", f"expected a .mcap file to write, got {out}")
    if out.exists():
        raise InputError("OUT", f"{out} exists already (a recording is never overwritten)")
    if not topics:
        raise InputError("--topics", "expected at least one topic to record")
    stop = stop or threading.Event()
    stats = RecordStats(written=dict.fromkeys(topics, 0))
    start = time.monotonic()
    discovery = _Discovery(bus, topics)
    deadline = start + discover_s
    while len(discovery.found) < len(topics) and time.monotonic() < deadline and not stop.is_set():
        discovery.poll()
        time.sleep(0.05)
    out.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    lock = threading.Lock()
    try:
        writer = Writer(work / "bag", version=9, storage_plugin=StoragePlugin.MCAP)
        with writer:
            conns: dict[str, Any] = {}

            def on_message(r: Received) -> None:
                with lock:
                    writer.write(conns[r.topic], time.time_ns(), r.payload)
                    stats.written[r.topic] += 1

            def add(found: dict[str, tuple[str, QosProfile]]) -> None:
                for t, (typ, qos) in found.items():
                    with lock:
                        conns[t] = writer.add_connection(t, typ, typestore=bus.types.store)
                    bus.subscribe(t, typ, qos, on_message)

            add(discovery.found)
            if on_ready is not None:
                on_ready({t: typ for t, (typ, _) in discovery.found.items()})
            while not stop.is_set() and (duration_s is None or time.monotonic() - start < duration_s):
                bus.spin_once(0.05)
                if len(discovery.found) < len(topics):
                    add(discovery.poll())  # a topic whose writer came later
            bus.spin_once(0.0)
        stats.unheard = [t for t in topics if t not in discovery.found]
        files = [p for p in (work / "bag").iterdir() if p.suffix == ".mcap"]
        if len(files) != 1:
            raise RuntimeError(f"expected one MCAP file in {work / 'bag'}, got {[p.name for p in files]}")
        files[0].rename(out)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return stats
