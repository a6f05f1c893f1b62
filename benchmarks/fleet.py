"""Throughput of `sparse4d-run --ray` pools of different shapes, measured in one run.

    python -m benchmarks.fleet --model MODEL_DIR --data DATAROOT [--configs 1x2,2x1] [--rounds 2] [--json OUT]

One local Ray instance sized to the machine serves every pool; each config WORKERSxTHREADS runs
the same scenes into a fresh output folder (runtime.apps.fleet.run_on_ray), the configs
alternating round after round so that a change in the machine's load hits them alike. For each
pool it reports, from OUT/fleet_summary.json:

- pool frames/s: frames / the time from the first scene sent to the last result (startup excluded);
- startup: connecting, shipping the model and loading one Engine per worker;
- Ray overhead per scene: the driver's round trip of a scene minus the worker's busy time for it.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path


def parse_config(text: str) -> tuple[int, int]:
    """'2x1' -> (workers 2, threads per worker 1)."""
    try:
        w, t = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--configs: expected WORKERSxTHREADS like 2x1, got {text!r}") from None
    if w < 1 or t < 1:
        raise argparse.ArgumentTypeError(f"--configs: expected positive WORKERSxTHREADS, got {text!r}")
    return w, t


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.fleet", description=__doc__.split("\n\n")[0])
    p.add_argument("--model", required=True, help="model folder written by sparse4d-export")
    p.add_argument("--data", required=True, help="dataset root in the nuScenes layout")
    p.add_argument("--configs", default="1x2,2x1", help="pools to compare, WORKERSxTHREADS, comma separated")
    p.add_argument("--rounds", type=int, default=2, help="runs of each config, alternating (default 2)")
    p.add_argument("--cpus", type=int, default=None, help="CPUs of the local Ray instance (default: the machine's)")
    p.add_argument("--json", default=None, help="write the measurements here")
    args = p.parse_args(argv)
    try:
        configs = [parse_config(c) for c in args.configs.split(",")]
    except argparse.ArgumentTypeError as e:
        p.error(str(e))
    if args.rounds < 1:
        p.error(f"--rounds: expected a positive int, got {args.rounds}")
    import ray

    from runtime.apps import fleet
    from runtime.apps.cli import error_exit

    cpus = args.cpus or os.cpu_count()
    ray.init(num_cpus=cpus, include_dashboard=False, configure_logging=False)
    rows = []
    try:
        with tempfile.TemporaryDirectory(prefix="fleet-bench-") as tmp:
            for r in range(args.rounds):
                for workers, threads in configs:
                    out = Path(tmp) / f"r{r}-{workers}x{threads}"
                    rc = fleet.run_on_ray(
                        args.model,
                        args.data,
                        out,
                        workers=workers,
                        threads_per_worker=threads,
                        progress=False,
                        log=lambda _line: None,
                    )
                    if rc != 0:
                        return error_exit("benchmarks.fleet", f"the {workers}x{threads} run exited {rc}", rc)
                    s = json.loads((out / fleet.SUMMARY_FILE).read_text())
                    row = {
                        "round": r,
                        "workers": workers,
                        "threads": threads,
                        "frames": s["frames_done"],
                        "scenes": s["units_done"],
                        "pool_s": s["pool_s"],
                        "startup_s": s["startup_s"],
                        "pool_fps": s["frames_done"] / s["pool_s"],
                        "busy_s_per_frame": sum(w["busy_s"] for w in s["workers"]) / s["frames_done"],
                        "overhead_ms_per_scene": 1000 * s["overhead_s_per_unit"],
                    }
                    rows.append(row)
                    print(
                        f"round {r} {workers}x{threads}: {row['pool_fps']:.3f} frames/s over the pool "
                        f"({row['frames']} frames in {row['pool_s']:.1f} s), startup {row['startup_s']:.1f} s, "
                        f"busy {row['busy_s_per_frame']:.2f} s/frame/worker, "
                        f"Ray overhead {row['overhead_ms_per_scene']:.1f} ms/scene",
                        flush=True,
                    )
    finally:
        ray.shutdown()
    print(f"\n{'pool':>6} | {'frames/s (mean of rounds)':>26} | {'s/frame per worker':>18} | {'overhead ms/scene':>17}")
    for workers, threads in configs:
        mine = [row for row in rows if (row["workers"], row["threads"]) == (workers, threads)]
        n = len(mine)
        print(
            f"{workers}x{threads:<4} | {sum(x['pool_fps'] for x in mine) / n:26.3f} | "
            f"{sum(x['busy_s_per_frame'] for x in mine) / n:18.2f} | "
            f"{sum(x['overhead_ms_per_scene'] for x in mine) / n:17.1f}"
        )
    if args.json:
        Path(args.json).write_text(json.dumps({"cpus": cpus, "rows": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
