"""Frame times of two exported model folders side by side: interleaved in one process, on the same frames.

    python -m benchmarks.models_ab A_DIR B_DIR [--threads 2] [--frames 10] [--warmup 2] [--json OUT]

For two exports of the same weights that should differ only in speed or memory (for example
`sparse4d-export --encoder-cameras 1` against the whole-rig encoder). Each frame of the synthetic
street (the nuScenes-like default rig at the models' input size) goes through both Sessions, A
first on even frames and B first on odd ones, so that a change in the machine's load falls on
both alike. The ratio is the median of the per-frame ratios A / B (benchmarks.speedup: above 1,
B is faster). Each frame's boxes and scores are compared, and the run says whether they were
bitwise equal on every frame.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # `python benchmarks/models_ab.py` from a checkout: use the checkout
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks import cpu_line, environment, speedup, summarize
from runtime.apps import UsageError, positive_int
from runtime.apps.cli import run_cli
from runtime.manifest import manifest_path

PROG = "benchmarks.models_ab"


def measure(dirs: tuple[str, str], threads: int, frames: int, warmup: int) -> dict:
    import numpy as np

    import runtime
    from runtime.rig import nuscenes_default_rig
    from runtime.sim.world import synthetic_sequence

    engines = [runtime.Engine(d, threads=threads) for d in dirs]
    if engines[0].image_size != engines[1].image_size or engines[0].num_cams != engines[1].num_cams:
        raise UsageError(
            f"models: expected the same input size and cameras, got {engines[0].image_size} x {engines[0].num_cams} "
            f"and {engines[1].image_size} x {engines[1].num_cams}"
        )
    rig = nuscenes_default_rig(input_size=engines[0].image_size)
    sessions = [runtime.Session(e, rig=rig) for e in engines]
    seconds: list[list[float]] = [[], []]
    equal = True
    for k, f in enumerate(synthetic_sequence(rig, num_frames=warmup + frames, seed=0)):
        frame = runtime.Frame(f.images, timestamp=f.timestamp, lidar2global=f.lidar2global)
        results = {}
        for i in (0, 1) if k % 2 == 0 else (1, 0):
            t0 = time.perf_counter()
            results[i] = sessions[i].step(frame)
            if k >= warmup:
                seconds[i].append(time.perf_counter() - t0)
        a, b = results[0], results[1]
        equal = equal and np.array_equal(a.boxes, b.boxes) and np.array_equal(a.scores, b.scores)
    return {
        "models": list(dirs),
        "describe": [e.describe() for e in engines],
        "frame": [summarize(s) for s in seconds],
        "a_over_b": speedup(seconds[0], seconds[1]),
        "outputs_bitwise_equal": bool(equal),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    p.add_argument("models", nargs=2, metavar="DIR", help="two sparse4d-export model folders (A, then B)")
    p.add_argument("--threads", type=positive_int, default=2, help="onnxruntime intra-op threads (default 2)")
    p.add_argument("--frames", type=int, default=10, help="timed frames (default 10)")
    p.add_argument("--warmup", type=int, default=2, help="untimed frames first (default 2)")
    p.add_argument("--json", help="also write the figures here")
    args = p.parse_args(argv)

    def body() -> int:
        for d in args.models:
            manifest_path(d, "models")
        for name in ("threads", "frames"):
            if getattr(args, name) < 1:
                raise UsageError(f"--{name}: expected >= 1, got {getattr(args, name)}")
        res = {
            "environment": environment(args.threads),
            **measure(tuple(args.models), args.threads, args.frames, args.warmup),
        }
        print(cpu_line(res["environment"]))
        for tag, d, s in zip("AB", args.models, res["frame"]):
            print(f"{tag}: {d}: median frame {s['median_ms']:.0f} ms ({s['n']} frames)")
        r = res["a_over_b"]
        print(
            f"A / B, paired median {r['paired_median']:.3f} (ratio of medians {r['ratio_of_medians']:.3f}); outputs "
            + ("bitwise equal on every frame" if res["outputs_bitwise_equal"] else "DIFFER")
        )
        if args.json:
            Path(args.json).write_text(json.dumps(res, indent=1))
        return 0

    return run_cli(PROG, body)


if __name__ == "__main__":
    sys.exit(main())
