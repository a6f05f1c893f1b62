"""Peak memory of the runtime: one fresh process per exported model, Engine + Session over the frames
of the synthetic street, with onnxruntime's CPU arena on and off.

    python -m benchmarks.memory --model DIR [--model DIR ...] [--modes LIST] [--threads N] [--frames N] [--json OUT]

Each (model, mode, arena) runs in its own child process, because a peak RSS (ru_maxrss) only
grows: the child loads `runtime.Engine(DIR, threads, memory_arena)` in that frame mode
(runtime.backends.MODES: backend, precision, head precision) and a `runtime.Session`
with the nuScenes-like default rig at the model's input size, steps through the frames and
reports its peak RSS before loading, after loading and at the end, and the time of each frame.
The children run one after the other, so the frame times are comparable only roughly; the
memory is the measurement.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # `python benchmarks/memory.py` from a checkout: use the checkout
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks import environment, max_rss_mb, table
from runtime.apps import UsageError, positive_int
from runtime.apps.cli import run_cli
from runtime.manifest import manifest_path


def measure(model_dir: str, arena: bool, threads: int, frames: int, mode: str = "ort-fp32") -> dict:
    """In this process: peak RSS (MiB) and frame times of Engine + Session on `frames` frames."""
    import numpy as np

    import runtime
    from runtime.backends import MODES
    from runtime.rig import nuscenes_default_rig
    from runtime.sim.world import synthetic_sequence

    before = max_rss_mb()
    engine = runtime.Engine(model_dir, threads=threads, memory_arena=arena, mode=MODES[mode])
    rig = nuscenes_default_rig(input_size=engine.image_size)
    if len(rig.cameras) != engine.num_cams:
        raise UsageError(f"--model: the benchmark's rig has {len(rig.cameras)} cameras, the model {engine.num_cams}")
    session = runtime.Session(engine, rig=rig)
    loaded = max_rss_mb()
    seconds = []
    for f in synthetic_sequence(rig, num_frames=frames, seed=0):
        t0 = time.perf_counter()
        session.step(runtime.Frame(f.images, timestamp=f.timestamp, lidar2global=f.lidar2global))
        seconds.append(time.perf_counter() - t0)
    return {
        "model": str(model_dir),
        "mode": mode,
        "describe": engine.describe(),
        "memory_arena": arena,
        "peak_rss_before_mib": before,
        "peak_rss_loaded_mib": loaded,
        "peak_rss_mib": max_rss_mb(),
        "frame_s": [round(s, 4) for s in seconds],
        "median_frame_s": float(np.median(seconds)),
    }


def run(models, threads: int = 2, frames: int = 4, arenas=(True, False), progress=print, modes=("ort-fp32",)) -> dict:
    results = []
    for model in models:
        for mode in modes:
            for arena in arenas:
                progress(f"[memory] {model}, {mode}, memory_arena={arena} ...")
                cmd = [sys.executable, "-m", "benchmarks.memory", "--child", str(model), str(int(arena))]
                cmd += ["--threads", str(threads), "--frames", str(frames), "--modes", mode]
                root = Path(__file__).resolve().parent.parent
                done = subprocess.run(cmd, capture_output=True, text=True, cwd=root)
                if done.returncode != 0:
                    last = (done.stderr.strip().splitlines() or ["no output"])[-1]
                    raise RuntimeError(f"the child for {model} ({mode}, memory_arena={arena}) failed: {last}")
                results.append(json.loads(done.stdout.strip().splitlines()[-1]))
    return {"benchmark": "memory", "environment": environment(threads), "frames": frames, "results": results}


def report(res: dict) -> str:
    rows = [
        [
            r["model"],
            r.get("mode", "ort-fp32"),
            "on" if r["memory_arena"] else "off",
            f"{r['peak_rss_loaded_mib']:.0f}",
            f"{r['peak_rss_mib']:.0f}",
            f"{1e3 * r['median_frame_s']:.0f}",
        ]
        for r in res["results"]
    ]
    head = ["model", "mode", "arena", "peak RSS after load (MiB)", "peak RSS (MiB)", "median frame ms"]
    return table(head, rows)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.memory",
        description="Peak RSS of Engine + Session per exported model, onnxruntime's arena on and off, "
        "each in a fresh process.",
    )
    p.add_argument("--model", action="append", default=[], metavar="DIR", help="an exported model (repeatable)")
    p.add_argument(
        "--modes",
        default="ort-fp32",
        metavar="LIST",
        help="comma list of frame modes (runtime.backends.MODES, e.g. ov-bf16+bf16heads; default ort-fp32)",
    )
    p.add_argument("--threads", type=positive_int, default=2, help="intra-op threads (default 2)")
    p.add_argument("--frames", type=int, default=4, help="frames per run (default 4)")
    p.add_argument("--json", metavar="OUT", help="write the results as JSON")
    p.add_argument("--child", nargs=2, metavar=("DIR", "ARENA"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    return run_cli("benchmarks.memory", lambda: _main(args))


def _main(args) -> int:
    if args.threads < 1 or args.frames < 1:
        raise UsageError(f"--threads and --frames: expected >= 1, got {args.threads} and {args.frames}")
    from runtime.backends import MODES

    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    bad = [m for m in modes if m not in MODES]
    if bad or not modes:
        raise UsageError(f"--modes: expected names from {list(MODES)}, got {args.modes!r}")
    if args.child:
        print(json.dumps(measure(args.child[0], args.child[1] == "1", args.threads, args.frames, modes[0])))
        return 0
    if not args.model:
        raise UsageError("--model: give at least one exported model folder")
    for m in args.model:
        manifest_path(m, "--model")
    res = run(args.model, args.threads, args.frames, progress=lambda m: print(m, flush=True), modes=modes)
    print(report(res))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
        print(f"[memory] wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
