"""sparse4d-soak: many frames of one runtime.Session, watching memory, NaN and track ids.

    python -m benchmarks.soak --model DIR [--frames 3000] [--threads N] [--snapshot-every 500]
                              [--drop-camera-every 97] [--tracking paper|official]
                              [--tracking-threshold T] [--seed 0] [--json OUT]

One Session runs over a long synthetic drive: the nuScenes-like default rig scaled down so
that its source images are about the size of the network input (the soak is about the
runtime, not the resize), random uint8 images (a small pool, cycled), a pose moving on a
circle (float64, 0.5 s per frame) and, every --drop-camera-every frames, one camera
missing. Every --snapshot-every frames the state is saved to an .npz and loaded back (the
loader's path through a real file, checked to give the same state).

Checked on every frame (a failure is counted and the first few are printed):
* nan:       boxes, scores, ego/global boxes all finite;
* ids:       every output id is >= 0, unique in the frame, and either carried by the bank
             from the previous frame or newly issued (>= the previous next_id): an id that
             has left the bank never comes back;
* snapshot:  save + load gives back the same state_dict, bit for bit.
RSS (VmRSS) is read every 50 frames; growth is reported from frame 100 (after warm-up) to
the end, with the peak. Exit status 1 when any check failed, 2 on bad input.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks import rss_mb
from runtime.apps import UsageError, positive_int
from runtime.apps.cli import run_cli
from runtime.instance_bank import TRACKING_POLICIES

RSS_EVERY = 50
WARMUP_FRAMES = 100


def small_rig(input_size: tuple[int, int]):
    """The default 6-camera rig with its 1600x900 cameras scaled to the input width."""
    from runtime.rig import Camera, Rig, nuscenes_default_rig

    base = nuscenes_default_rig(input_size=input_size)
    s = input_size[1] / 1600.0
    cams = []
    for c in base.cameras:
        k = c.intrinsics.copy()
        k[:2] *= s
        cams.append(Camera(c.name, k, c.cam2lidar, (round(900 * s), round(1600 * s))))
    return Rig(cams, input_size=input_size, lidar2ego=base.lidar2ego)


def pose_at(i: int) -> np.ndarray:
    """[4, 4] float64 lidar2global of frame i: 0.02 rad of yaw per frame on a 40 m circle, far from the origin."""
    yaw = 0.02 * i
    c, s = np.cos(yaw), np.sin(yaw)
    m = np.eye(4)
    m[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    m[:3, 3] = [1.2e4 + 40.0 * np.sin(yaw), 3.4e4 - 40.0 * np.cos(yaw), 12.0]
    return m


def soak(
    model_dir,
    frames: int = 3000,
    threads: int | None = None,
    snapshot_every: int = 500,
    drop_camera_every: int = 97,
    seed: int = 0,
    tracking: str = "paper",
    tracking_threshold: float = 0.25,
    progress=print,
) -> dict:
    import runtime

    engine = runtime.Engine(model_dir, threads=threads)
    rig = small_rig(engine.image_size)
    session = runtime.Session(
        engine, rig=rig, bank=runtime.InstanceBankConfig(tracking=tracking, tracking_threshold=tracking_threshold)
    )
    rng = np.random.default_rng(seed)
    pool = [[rng.integers(0, 256, (*c.image_size, 3), dtype=np.uint8) for c in rig.cameras] for _ in range(4)]
    failures = {"nan": 0, "ids": 0, "snapshot": 0}
    first_failures: list[str] = []
    rss = []  # (frame, MiB)
    detections = 0
    t0 = time.perf_counter()

    def fail(kind: str, message: str) -> None:
        failures[kind] += 1
        if len(first_failures) < 10:
            first_failures.append(message)
            progress(f"[soak] FAIL {message}")

    with tempfile.TemporaryDirectory(prefix="sparse4d-soak-") as tmp:
        snapshot = Path(tmp) / "state.npz"
        for i in range(frames):
            images: list[np.ndarray | None] = list(pool[i % len(pool)])
            if drop_camera_every and i % drop_camera_every == drop_camera_every - 1:
                images[i % len(images)] = None
            prev_ids = {int(v) for v in session.bank.state_dict()["instance_id"] if v >= 0}
            prev_next = session.bank.next_id
            r = session.step(runtime.Frame(images=images, timestamp=1.7e9 + 0.5 * i, lidar2global=pose_at(i)))
            detections += len(r)
            arrays = (r.boxes, r.scores, r.cls_scores, r.boxes_global, r.boxes_ego)
            if not all(np.isfinite(a).all() for a in arrays if a is not None):
                fail("nan", f"frame {i}: NaN/Inf in the result")
            ids = r.track_ids
            new_ids = ids[ids >= prev_next] if not r.first_frame else ids
            reused = sorted({int(v) for v in ids} - prev_ids - {int(v) for v in new_ids})
            if (ids < 0).any() or len(set(ids.tolist())) != len(ids) or reused or (ids >= session.bank.next_id).any():
                fail(
                    "ids",
                    f"frame {i}: ids {sorted(ids.tolist())[:8]}... not unique/carried/new "
                    f"(reused {reused[:5]}, next_id {prev_next} -> {session.bank.next_id})",
                )
            if snapshot_every and i % snapshot_every == snapshot_every - 1:
                before = session.state_dict()
                session.save(snapshot)
                session.load(snapshot)
                after = session.state_dict()
                if before.keys() != after.keys() or any(before[k].tobytes() != after[k].tobytes() for k in before):
                    fail("snapshot", f"frame {i}: save + load changed the state")
            if i % RSS_EVERY == 0 or i == frames - 1:
                rss.append((i, rss_mb()))
            if (i + 1) % 100 == 0 or i == frames - 1:
                el = time.perf_counter() - t0
                progress(
                    f"[soak] frame {i + 1}/{frames}  {el / (i + 1) * 1e3:.0f} ms/frame  RSS {rss[-1][1]:.1f} MiB  "
                    f"detections/frame {detections / (i + 1):.1f}  next_id {session.bank.next_id}"
                )
    base = [m for f, m in rss if f >= WARMUP_FRAMES] or [m for _, m in rss]
    return {
        "model_dir": str(model_dir),
        "frames": frames,
        "image_size": list(engine.image_size),
        "tracking": tracking,
        "tracking_threshold": tracking_threshold,
        "threads": threads,
        "seconds": time.perf_counter() - t0,
        "rss_mib": {
            "first": rss[0][1],
            "after_warmup": base[0],
            "end": rss[-1][1],
            "peak": max(m for _, m in rss),
            "growth_after_warmup": rss[-1][1] - base[0],
        },
        "rss_samples": rss,
        "detections_per_frame": detections / max(frames, 1),
        "next_id_at_end": session.bank.next_id,
        "failures": failures,
        "first_failures": first_failures,
    }


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m benchmarks.soak", description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--model", required=True, metavar="DIR", help="an export of sparse4d-export (e.g. --image-size 64x192)"
    )
    p.add_argument("--frames", type=int, default=3000, metavar="N", help="frames to run (default 3000)")
    p.add_argument("--threads", type=positive_int, default=None, metavar="N", help="onnxruntime intra-op threads")
    p.add_argument("--snapshot-every", type=int, default=500, metavar="N", help="save + load every N frames (0: never)")
    p.add_argument(
        "--drop-camera-every", type=int, default=97, metavar="N", help="one camera missing every N frames (0: never)"
    )
    p.add_argument("--tracking", choices=TRACKING_POLICIES, default="paper", help="Session tracking (default paper)")
    p.add_argument(
        "--tracking-threshold",
        type=float,
        default=0.25,
        metavar="T",
        help="T of Algorithm 1 (default 0.25; untrained weights may need less to issue ids)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the image pool (default 0)")
    p.add_argument("--json", metavar="OUT", help="write the summary as JSON")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return run_cli("soak", lambda: _main(args))


def _main(args) -> int:
    if args.frames < 1 or args.snapshot_every < 0 or args.drop_camera_every < 0:
        raise UsageError("--frames must be >= 1 and --snapshot-every/--drop-camera-every >= 0")
    res = soak(
        args.model,
        args.frames,
        args.threads,
        args.snapshot_every,
        args.drop_camera_every,
        args.seed,
        args.tracking,
        args.tracking_threshold,
        progress=lambda m: print(m, flush=True),
    )
    r = res["rss_mib"]
    print(
        f"[soak] {res['frames']} frames in {res['seconds']:.0f} s; RSS {r['first']:.1f} MiB at frame 0, "
        f"{r['after_warmup']:.1f} at frame {WARMUP_FRAMES}, {r['end']:.1f} at the end (growth after warm-up "
        f"{r['growth_after_warmup']:+.1f} MiB, peak {r['peak']:.1f}); failures {res['failures']}"
    )
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))
    return 1 if any(res["failures"].values()) else 0


if __name__ == "__main__":
    sys.exit(main())
