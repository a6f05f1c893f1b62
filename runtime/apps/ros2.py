"""The ROS 2 tools: `sparse4d-node`, and `sparse4d-bag play` / `sparse4d-bag record` (the `ros2` extra).

    sparse4d-node --bag-rig scene.bag_rig.json --model default            # live: topics in, detections out
    sparse4d-bag play scene.mcap [--rate R] [--loop]                      # a recording onto the bus
    sparse4d-bag record out.mcap --topics /sparse4d/detections ...         # the bus into an MCAP rosbag2

Every command joins DDS domain `--domain-id`, else ROS_DOMAIN_ID, else 0, as ROS 2 does; discovery and
data stay on the loopback interface unless `--interface` names another. `--ros-distro` picks the message
definitions (humble or jazzy). SIGINT or SIGTERM ends each one cleanly: the node finishes the frame in
flight, each prints its summary, and the exit code is 0. A configuration error is one line and exit 2.
"""

from __future__ import annotations

import argparse
import re
import signal
import sys
import threading
from pathlib import Path

from runtime.apps import (
    UsageError,
    add_backend_arguments,
    add_bank_arguments,
    add_version_argument,
    backend_mode,
    bank_config,
    model_folder,
    positive_int,
)
from runtime.apps.cli import HelpFormatter, run_cli

NODE_PROG = "sparse4d-node"
BAG_PROG = "sparse4d-bag"


def add_dds_arguments(p: argparse.ArgumentParser) -> None:
    """--domain-id, --interface and --ros-distro of every command on the bus."""
    g = p.add_argument_group("DDS")
    g.add_argument("--domain-id", type=int, default=None, help="DDS domain (default: ROS_DOMAIN_ID, else 0)")
    g.add_argument(
        "--interface", default=None, help="network interface for discovery and data (default: the loopback one)"
    )
    g.add_argument("--ros-distro", default="humble", help="message definitions: humble or jazzy")


def open_bus(args):
    """The runtime.ros2.dds.Bus of the parsed DDS arguments (InputError naming a bad one)."""
    from runtime.ros2.dds import Bus, resolve_domain_id
    from runtime.ros2.messages import MessageTypes

    types = MessageTypes(args.ros_distro)
    return Bus(resolve_domain_id(args.domain_id), types, interface=args.interface)


def stop_on_signals() -> threading.Event:
    """An Event set by SIGINT or SIGTERM (the second one ends the process at once)."""
    stop = threading.Event()

    def handler(signum, frame):
        if stop.is_set():
            raise KeyboardInterrupt
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return stop


def _write_summary(path: str | None, summary: dict) -> None:
    if path:
        from runtime.jsonio import write_json

        write_json(Path(path), summary)


# -- sparse4d-node -----------------------------------------------------------------------------------


def namespace_of(path: Path) -> str:
    """A rig's topic namespace when several run in one node: its bag rig file's name up to the first '.'."""
    name = re.sub(r"[^A-Za-z0-9_]", "_", path.name.split(".")[0]) or "rig"
    return "/" + ("r" + name if name[0].isdigit() else name)


def build_node_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=NODE_PROG,
        description="Sparse4Dv3 on live ROS 2 camera topics, over DDS with no ROS install.",
        epilog=__doc__.split("\n\n")[2] if __doc__ else None,
        formatter_class=HelpFormatter,
    )
    p.add_argument(
        "--bag-rig",
        action="append",
        required=True,
        metavar="JSON",
        help="a bag rig (the one sparse4d-run --bag takes); several: one Session each, outputs under "
        "/<file name>/sparse4d/...",
    )
    p.add_argument("--model", required=True, help="model folder written by sparse4d-export, or 'default'")
    add_bank_arguments(p)
    p.add_argument(
        "--threads", type=positive_int, default=None, help="onnxruntime intra-op threads (default: its choice)"
    )
    add_backend_arguments(p)
    add_dds_arguments(p)
    q = p.add_argument_group("input")
    q.add_argument(
        "--reliable", action="store_true", help="images and CameraInfo on reliable QoS (default: best effort)"
    )
    q.add_argument("--image-depth", type=int, default=5, help="keep-last depth of the image readers")
    q.add_argument("--max-queue", type=int, default=2, help="synchronised sets waiting for inference; older ones drop")
    q.add_argument("--wait", type=float, default=30.0, help="seconds to wait for CameraInfo and tf before giving up")
    q.add_argument(
        "--camera-timeout", type=float, default=2.0, help="seconds without images before a camera is reported missing"
    )
    o = p.add_argument_group("output")
    o.add_argument("--namespace", default="", help="prefix of the output topics, e.g. /front_rig (default: none)")
    o.add_argument(
        "--autoware", action="store_true", help="also autoware_perception_msgs/TrackedObjects on .../objects"
    )
    o.add_argument("--duration", type=float, default=None, help="stop after this many seconds (default: at SIGINT)")
    o.add_argument("--summary-json", default=None, metavar="PATH", help="write the final counts and latencies here")
    add_version_argument(p)
    return p


def _node(args) -> int:
    import runtime
    from runtime.bag_rig import BagRig
    from runtime.ros2.node import Node, NodeOptions

    for flag, value, low in (("--wait", args.wait, 0.0), ("--camera-timeout", args.camera_timeout, 0.0)):
        if not value > low:
            raise UsageError(f"{flag}: expected seconds > 0, got {value}")
    for flag, value in (("--image-depth", args.image_depth), ("--max-queue", args.max_queue)):
        if value < 1:
            raise UsageError(f"{flag}: expected a count >= 1, got {value}")
    paths = [Path(p) for p in args.bag_rig]
    base = "/" + args.namespace.strip("/") if args.namespace.strip("/") else ""
    if base:
        from runtime.ros2.dds import dds_topic

        dds_topic(base + "/sparse4d")  # InputError for a name ROS refuses
    rigs: list[tuple[str, str, BagRig]] = []
    for p in paths:
        ns = base + (namespace_of(p) if len(paths) > 1 else "")
        if ns and any(ns == r[0] for r in rigs):
            raise UsageError(f"--bag-rig: {p} and another bag rig share the namespace {ns}; rename one file")
        rigs.append((ns, p.name, BagRig.from_json(p)))
    stop = stop_on_signals()
    bus = open_bus(args)
    engine = runtime.Engine(model_folder(args.model), threads=args.threads, mode=backend_mode(args))
    options = NodeOptions(
        bank=bank_config(args, engine.class_names),
        reliable=args.reliable,
        image_depth=args.image_depth,
        max_queue=args.max_queue,
        wait_s=args.wait,
        camera_timeout_s=args.camera_timeout,
        autoware=args.autoware,
    )
    node = Node(engine, rigs, bus, options)
    node.log(f"engine: {engine.describe()}; DDS domain {bus.domain_id} on {bus.interface}, ROS 2 {args.ros_distro}")
    for rig in node.rigs:
        node.log(f"{rig.label}: publishing {', '.join(rig.topics.values())} (and /diagnostics)")
    if args.duration is not None:
        threading.Timer(args.duration, stop.set).start()
    node.start()
    node.wait(until=stop)
    node.stop()
    if node.error is not None:
        raise node.error
    summary = {rig.label: rig.summary() for rig in node.rigs}
    for label, s in summary.items():
        p50, p99 = s["latency_p50_ms"], s["latency_p99_ms"]
        lat = "" if p50 is None else f", latency p50 {p50:.0f} ms p99 {p99:.0f} ms"
        node.log(
            f"{label}: {s['frames']} frames, {s['dropped']} dropped, {s['missing_camera_frames']} missing camera "
            f"images, {s['resets']} resets, {s['undecodable'] + s['refused']} bad images{lat}"
        )
    _write_summary(args.summary_json, summary)
    return 0


def node_main(argv=None) -> int:
    args = build_node_parser().parse_args(argv)

    return run_cli(NODE_PROG, lambda: _node(args), extra=("ros2", "sparse4d-node"))


# -- sparse4d-bag play / record ----------------------------------------------------------------------


def add_bus_commands(sub) -> None:
    """The `play` and `record` subcommands of sparse4d-bag."""
    p = sub.add_parser(
        "play",
        help="publish a recording onto the DDS bus at its recorded pace",
        description="Publish a rosbag2 recording (MCAP or sqlite3) onto DDS as ROS 2 topics, at its recorded "
        "pace, with each topic's QoS (sensor QoS for images, transient local for /tf_static).",
        formatter_class=HelpFormatter,
    )
    p.add_argument("bag", help="a .mcap or .db3 file or a rosbag2 folder")
    p.add_argument("--rate", type=float, default=1.0, help="times the recorded pace")
    p.add_argument("--loop", action="store_true", help="start again at the end (stamps go back once a loop)")
    p.add_argument("--reliable", action="store_true", help="images and CameraInfo on reliable QoS")
    p.add_argument("--topics", nargs="+", default=None, help="only these topics (default: all)")
    p.add_argument(
        "--wait-for-readers", type=float, default=2.0, help="seconds to wait for the image topics' readers first"
    )
    p.add_argument("--summary-json", default=None, metavar="PATH", help="write the counts sent here")
    add_dds_arguments(p)
    r = sub.add_parser(
        "record",
        help="write what the DDS bus carries on some topics into an MCAP rosbag2 file",
        description="Record ROS 2 topics from DDS into a rosbag2 MCAP file (opens in Foxglove and ros2 bag).",
        formatter_class=HelpFormatter,
    )
    r.add_argument("out", help="the .mcap file to write (never overwritten)")
    r.add_argument("--topics", nargs="+", required=True, help="the topics to record")
    r.add_argument("--duration", type=float, default=None, help="stop after this many seconds (default: at SIGINT)")
    r.add_argument(
        "--discover", type=float, default=10.0, help="seconds to wait for the topics' writers to be discovered"
    )
    r.add_argument("--summary-json", default=None, metavar="PATH", help="write the counts written here")
    add_dds_arguments(r)


def bus_command(args) -> int:
    """Run `sparse4d-bag play` or `record` (args.command); the exit code."""
    stop = stop_on_signals()
    bus = open_bus(args)
    try:
        if args.command == "play":
            from runtime.ros2.play import play

            stats = play(
                args.bag,
                bus,
                rate=args.rate,
                loop=args.loop,
                reliable=args.reliable,
                wait_for_readers_s=args.wait_for_readers,
                stop=stop,
                topics=args.topics,
            )
            sent = sum(stats.sent.values())
            print(
                f"[{BAG_PROG}] played {sent} messages on {len(stats.sent)} topics, {stats.loops} loops, "
                f"at most {stats.max_lag_s * 1000:.0f} ms behind the recorded pace",
                file=sys.stderr,
            )
            _write_summary(args.summary_json, {"sent": stats.sent, "loops": stats.loops, "max_lag_s": stats.max_lag_s})
        else:
            from runtime.ros2.play import record

            def ready(found: dict[str, str]) -> None:
                listed = ", ".join(f"{t} ({typ})" for t, typ in found.items()) or "none of them yet"
                print(f"[{BAG_PROG}] recording {listed} into {args.out}", file=sys.stderr, flush=True)

            rec = record(
                args.out,
                bus,
                args.topics,
                duration_s=args.duration,
                stop=stop,
                discover_s=args.discover,
                on_ready=ready,
            )
            unheard = f"; never heard: {rec.unheard}" if rec.unheard else ""
            print(f"[{BAG_PROG}] wrote {sum(rec.written.values())} messages to {args.out}{unheard}", file=sys.stderr)
            _write_summary(args.summary_json, {"written": rec.written, "unheard": rec.unheard})
    finally:
        bus.close()
    return 0


if __name__ == "__main__":
    sys.exit(node_main())
