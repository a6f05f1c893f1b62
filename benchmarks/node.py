"""sparse4d-node under a recording played at its recorded pace (a benchmark, never a test).

    python -m benchmarks.node --model default --threads 2 --frames 20 [--rate 1] [--json OUT.json]

A synthetic scene (900x1600 JPEGs, as nuScenes' cameras) is written as an MCAP, played onto DDS on
loopback by `sparse4d-bag play` in its own process, and run by the node in this one, on a DDS domain of
its own. It reports, from the node's own counts:
- the end-to-end latency, p50 and p99: from the anchor image's write on the bus to the publication of
  the frame's detections (it includes the cameras' capture spread, the wait for the last camera of the
  set), and from the arrival of the set's last image;
- the stages of a frame: DDS transit of an image, rosbags' deserialisation and the frame assembler per
  image, decoding and poses, Session.step, serialising and publishing the outputs;
- the share that DDS adds to the frame: transit of the last image, deserialisation and sync of the
  frame's images, and the outputs' serialisation and publication, over the whole frame (target <= 5%);
- whether p99 latency after the last image stays within 2 frame times while the input rate is below the
  engine's (the frame time: the node's median decode + step + publish).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks import CpuMeter, contention_note, cpu_line, environment, table

REPO = Path(__file__).resolve().parents[1]


def _parser() -> argparse.ArgumentParser:
    from runtime.apps import positive_int

    p = argparse.ArgumentParser(prog="python -m benchmarks.node", description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default="default", help="model folder, or 'default' (the shipped model)")
    p.add_argument("--frames", type=int, default=20, help="keyframes of the synthetic scene (2 Hz)")
    p.add_argument("--image-size", default="900x1600", help="HxW of the synthetic scene's images")
    p.add_argument("--threads", type=positive_int, default=2, help="onnxruntime threads")
    p.add_argument("--rate", type=float, default=1.0, help="times the recorded pace")
    p.add_argument("--domain-id", type=int, default=None, help="DDS domain (default: one from this process id)")
    p.add_argument("--json", default=None, help="write the results here")
    return p


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    import runtime
    from runtime.apps.bag import from_nuscenes
    from runtime.bag_rig import BagRig
    from runtime.ros2.dds import Bus
    from runtime.ros2.messages import MessageTypes
    from runtime.ros2.node import Node, NodeOptions

    domain = args.domain_id if args.domain_id is not None else 100 + os.getpid() % 100
    from runtime.apps import model_folder

    model = model_folder(args.model)
    engine = runtime.Engine(model, threads=args.threads)
    work = Path(tempfile.mkdtemp(prefix="sparse4d-node-bench-"))
    try:
        from runtime.sim.dataset import write_dataset

        h, w = (int(v) for v in args.image_size.lower().split("x"))
        print(f"[node-bench] writing a synthetic scene: {args.frames} frames, {h}x{w}", file=sys.stderr)
        write_dataset(work / "syn", 1, args.frames, seed=7, val_scenes=0, image_size=(h, w), progress=False)
        from runtime.dataset import NuScenesDataset

        scene = NuScenesDataset(work / "syn").scenes[0].name
        bag, rig_path = from_nuscenes(work / "syn", scene, work / "scene.mcap")
        bag_rig = BagRig.from_json(rig_path)
        bus = Bus(domain, MessageTypes("humble"))
        node = Node(engine, [("", rig_path.name, bag_rig)], bus, NodeOptions(reliable=True), log=lambda line: None)
        node.start()
        meter = CpuMeter()
        player = subprocess.run(
            [sys.executable, "-m", "runtime.apps.bag", "play", str(bag), "--rate", str(args.rate), "--reliable"],
            cwd=REPO,
            env={**os.environ, "ROS_DOMAIN_ID": str(domain)},
            capture_output=True,
            text=True,
            check=False,
        )
        rig = node.rigs[0]
        deadline = time.monotonic() + 30
        while rig.live.frames + rig.sync.stats.dropped < args.frames and time.monotonic() < deadline:
            time.sleep(0.05)
        load = meter.stop()
        node.stop()
        if player.returncode != 0:
            print(player.stderr, file=sys.stderr)
            return 1
    finally:
        shutil.rmtree(work, ignore_errors=True)

    s = rig.summary()
    cams = len(bag_rig.cameras)
    frame_ms = s["frame_p50_ms"] + s["step_p50_ms"] + s["publish_p50_ms"]
    per_image = s["deserialize_ms_per_message"] + s["sync_ms_per_message"]
    dds_ms = s["dds_p50_ms"] + cams * per_image + s["publish_p50_ms"]
    share = dds_ms / (frame_ms + s["dds_p50_ms"] + cams * per_image)
    rows = [
        ["DDS transit of an image (write -> take)", f"{s['dds_p50_ms']:.2f}"],
        [f"deserialise + sync, {cams} images", f"{cams * per_image:.2f}"],
        ["decode and poses", f"{s['frame_p50_ms']:.2f}"],
        ["Session.step", f"{s['step_p50_ms']:.2f}"],
        ["serialise + publish the outputs", f"{s['publish_p50_ms']:.2f}"],
    ]
    env = environment(args.threads)
    report = {"environment": env, "load": load, "frames": s["frames"], "dropped": s["dropped"], "summary": s}
    report["dds_share_of_frame"] = share
    within = s["after_last_image_p99_ms"] <= 2 * frame_ms
    report["p99_after_last_image_within_2_frames"] = within
    print(cpu_line(env))
    print(contention_note(load, "the run"))
    print(f"{s['frames']} frames run, {s['dropped']} dropped, rate {args.rate}x of the recorded 2 Hz")
    print(table(["stage (median)", "ms"], rows))
    print(
        f"latency from the anchor's write: p50 {s['latency_p50_ms']:.1f} ms, p99 {s['latency_p99_ms']:.1f} ms; "
        f"from the set's last image: p50 {s['after_last_image_p50_ms']:.1f} ms, p99 {s['after_last_image_p99_ms']:.1f} ms"
    )
    print(
        f"  [{'PASS' if share <= 0.05 else 'MISS'}] DDS and serialisation: {100 * share:.2f}% of the frame (target <= 5%)"
    )
    print(
        f"  [{'PASS' if within else 'MISS'}] p99 after the last image {s['after_last_image_p99_ms']:.1f} ms "
        f"within 2 frame times ({2 * frame_ms:.1f} ms)"
    )
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
