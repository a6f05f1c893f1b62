"""What --mcap and --rerun cost a run of the shipped default model, side by side in one process.

    python -m benchmarks.viewers [--frames 6] [--repeats 3] [--threads 2] [--image-size 900x1600]
                                 [--contenders none,mcap,rerun,mcap+encode,rerun+encode] [--json OUT]

A synthetic scene (runtime.sim, --frames keyframes of 6 cameras at --image-size; the default was trained
at 900x1600) is read into memory once. Every contender has its own runtime.Session on one shared Engine
(runtime.default_model_dir()) and runs the same keyframes; per keyframe the contenders take turns, in a
rotating order, so a pair of timings comes from the same moment of the machine. A contender's time per
frame is Session.step plus what it adds:

    none           Session.step alone (sparse4d-run without a flag)
    mcap, rerun    + the ViewFrame of sparse4d-run (runtime.apps.viewers.keyframe_view: the JPEG files' own
                   bytes) and McapRecorder.add / RerunRecorder.add; the recorder's close() is spread over
                   the frames of its repeat
    mcap+encode,   the same, but the images are JPEG-encoded here, as sparse4d-demo does for its rendered
    rerun+encode   images

The overhead of a contender is the median over frames of the paired ratio t_contender / t_none, minus 1;
the target is <= 10% for mcap and rerun (issue 21). Absolute milliseconds are printed as context.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from benchmarks import CpuMeter, Target, contender_list, contention_note, environment, speedup, summarize, table

CONTENDERS = ("none", "mcap", "rerun", "mcap+encode", "rerun+encode")
TARGET = 1.10


def build_parser() -> argparse.ArgumentParser:
    from runtime.apps import parse_size, positive_int

    p = argparse.ArgumentParser(prog="python -m benchmarks.viewers", description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=positive_int, default=6, help="keyframes of the synthetic scene (default 6)")
    p.add_argument("--repeats", type=positive_int, default=3, help="passes over the scene (default 3)")
    p.add_argument("--threads", type=positive_int, default=2, help="onnxruntime intra-op threads (default 2)")
    p.add_argument("--image-size", type=parse_size, default=(900, 1600), metavar="HxW", help="camera images")
    p.add_argument(
        "--contenders",
        type=lambda t: contender_list(t, CONTENDERS, required="none"),
        default=CONTENDERS,
        help=f"comma list of {', '.join(CONTENDERS)} (default all; none is required)",
    )
    p.add_argument("--json", metavar="OUT", help="also write the results as JSON")
    return p


def run(args) -> dict:
    import runtime
    from runtime.apps.viewers import keyframe_view
    from runtime.dataset import NuScenesDataset
    from runtime.sim.dataset import write_dataset
    from runtime.viz import McapRecorder, RerunRecorder

    model_dir = runtime.default_model_dir()
    if model_dir is None:
        raise SystemExit("python -m benchmarks.viewers: error: this install ships no default model")
    with tempfile.TemporaryDirectory(prefix="sparse4d-viewers-") as tmp:
        root = Path(tmp)
        write_dataset(root / "data", 1, args.frames, seed=2, val_scenes=0, image_size=args.image_size, progress=False)
        ds = NuScenesDataset(root / "data")
        scene = ds.scenes[0].name
        engine = runtime.Engine(model_dir, threads=args.threads)
        rig = ds.rig(scene, input_size=tuple(engine.image_size))
        keyframes = list(ds.keyframes(scene))
        frames = [kf.frame() for kf in keyframes]
        recorders = {"mcap": McapRecorder, "rerun": RerunRecorder}
        step_s: dict[str, list[float]] = {c: [] for c in args.contenders}
        close_s: dict[str, list[float]] = {c: [] for c in args.contenders}
        meter = CpuMeter()
        for rep in range(args.repeats):
            sessions = {c: runtime.Session(engine, rig=rig) for c in args.contenders}
            outs = {
                c: recorders[c.split("+")[0]](root / f"{c.replace('+', '_')}_{rep}.{'mcap' if 'mcap' in c else 'rrd'}")
                for c in args.contenders
                if c != "none"
            }
            for i, (kf, frame) in enumerate(zip(keyframes, frames)):
                order = args.contenders[i % len(args.contenders) :] + args.contenders[: i % len(args.contenders)]
                for c in order:
                    t0 = time.perf_counter()
                    result = sessions[c].step(frame)
                    if c != "none":
                        view = keyframe_view(ds, kf, frame, result, rig)
                        if c.endswith("+encode"):
                            view.jpeg = None  # encode the decoded images, as for rendered ones
                        outs[c].add(view)
                    step_s[c].append(time.perf_counter() - t0)
            for c, rec in outs.items():
                t0 = time.perf_counter()
                rec.close()
                close_s[c].append(time.perf_counter() - t0)
        load = meter.stop()
        sizes = {c: sum(p.stat().st_size for p in root.glob(f"{c.replace('+', '_')}_*")) for c in outs}
    n = args.frames
    report: dict = {"environment": environment(args.threads), "frames": n, "repeats": args.repeats, "load": load}
    per: dict = {}
    base = step_s["none"]
    for c in args.contenders:
        # close() spread over its repeat's frames, added to each frame of that repeat
        spread = [close_s[c][k // n] / n for k in range(len(step_s[c]))] if close_s[c] else [0.0] * len(step_s[c])
        total = [s + extra for s, extra in zip(step_s[c], spread)]
        per[c] = {
            "frame": summarize(total),
            "close_ms_per_frame": 1e3 * sum(close_s[c]) / max(1, len(step_s[c])),
            "ratio": speedup(total, base) if c != "none" else None,
            "bytes_per_frame": sizes.get(c, 0) / max(1, len(step_s[c])),
        }
    report["contenders"] = per
    report["targets"] = [
        Target(
            f"{c} overhead (t_{c} / t_none, paired median)", per[c]["ratio"]["paired_median"], TARGET, "<="
        ).to_dict()
        for c in args.contenders
        if c in ("mcap", "rerun")
    ]
    report["note"] = contention_note(load, "the benchmark")
    return report


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    report = run(args)
    rows = []
    for c, r in report["contenders"].items():
        ratio = r["ratio"]["paired_median"] if r["ratio"] else None
        rows.append(
            [
                c,
                f"{r['frame']['median_ms']:.1f}",
                f"{r['frame']['mean_ms']:.1f}",
                "-" if ratio is None else f"{ratio:.3f}",
                "-" if ratio is None else f"{100 * (ratio - 1):+.1f}%",
                f"{r['close_ms_per_frame']:.2f}",
                f"{r['bytes_per_frame'] / 1e6:.2f}",
            ]
        )
    env = report["environment"]
    print(
        f"viewers on the shipped default: {report['frames']} keyframes x {report['repeats']} repeats, "
        f"{env['threads']} threads, {env['cpu_model']}"
    )
    print(table(["contender", "median ms", "mean ms", "paired ratio", "overhead", "close ms/frame", "MB/frame"], rows))
    for t in report["targets"]:
        print(Target(t["name"], t["value"], t["threshold"], t["op"]).line())
    print(report["note"])
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
