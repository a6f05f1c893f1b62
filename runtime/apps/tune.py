"""sparse4d-tune: tune backend "auto" for one model on this machine (runtime.tune), and cache the result.

    sparse4d-tune --model DIR|default [--threads N] [--num-frames N] [--repeats N] [--json OUT]
                  [--frames DIR --rig RIG.json | --dataset ROOT [--scene NAME] | --bag BAG --bag-rig RIG.json]

Each graph's candidates that this CPU runs (onnxruntime or OpenVINO, fp32, bf16 or int8) are timed on the
model's own shapes, and the fastest mix that agrees with fp32 (or whose labelled record is within the
bounds) becomes what `Engine(model, mode=AUTO)` and every tool's `--backend auto` run here, with the
same thread count. The frames: your own (a frames folder as sparse4d-demo --images reads it, a nuScenes-
layout dataset, or a recorded bag), or by default the synthetic world's. It always tunes anew and
replaces the cached result.

Exit codes: 0 tuned; 2 bad input, or nothing to tune on this machine (the cache is then untouched).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from runtime.apps import UsageError, add_version_argument, model_folder, plural, positive_int
from runtime.apps.cli import HelpFormatter, run_cli
from runtime.tune import DEFAULT_FRAMES, DEFAULT_REPEATS, Tuning, synthetic_frames, tune, write_cached

PROG = "sparse4d-tune"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG,
        description="Time each graph's backends and precisions on this machine and cache the fastest mode that "
        'agrees with fp32: what backend "auto" then runs for this model, CPU and thread count.',
        formatter_class=HelpFormatter,
    )
    p.add_argument("--model", default="default", help="a sparse4d-export folder, or `default` (the shipped model)")
    p.add_argument("--threads", type=positive_int, help="threads per graph, as the tools will run it (default: all)")
    p.add_argument("--num-frames", type=positive_int, default=DEFAULT_FRAMES, metavar="N", help="frames to tune on")
    p.add_argument("--repeats", type=positive_int, default=DEFAULT_REPEATS, metavar="N", help="timed runs per graph")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--frames", metavar="DIR", help="your frames: DIR/frames.json and its images (with --rig)")
    src.add_argument("--dataset", metavar="ROOT", help="a nuScenes-layout dataset: the frames of its first scene")
    src.add_argument("--bag", metavar="BAG", help="a recorded bag (ROS 1 .bag, ROS 2 folder or .mcap; with --bag-rig)")
    p.add_argument("--rig", metavar="RIG.json", help="the rig of --frames (sparse4d-demo --rig's file)")
    p.add_argument("--scene", metavar="NAME", help="with --dataset: this scene instead of the first")
    p.add_argument("--bag-rig", metavar="RIG.json", help="the bag rig of --bag (sparse4d-bag rig's file)")
    p.add_argument("--json", metavar="OUT", help="also write the result there")
    add_version_argument(p)
    return p


def _frames_dir(args, image_size):
    from runtime.apps.frames import load_rig, read_frames_dir

    if not args.rig:
        raise UsageError("--frames: give the frames' rig too (--rig RIG.json)")
    rig = load_rig(args.rig)
    if rig.input_size is None:
        rig = rig.with_input_size(image_size)
    inputs = read_frames_dir(args.frames, rig, args.num_frames)
    frames = [f.to_frame(rig) for f in inputs]
    return frames, rig, f"{plural(len(frames), 'frame')} of {args.frames}"


def _dataset(args, image_size):
    import itertools

    from runtime.dataset import NuScenesDataset

    data = NuScenesDataset(args.dataset)
    if not data.scenes:
        raise UsageError(f"--dataset: {args.dataset} holds no scene")
    scene = data.scene_named(args.scene) if args.scene else data.scenes[0]
    frames = [kf.frame() for kf in itertools.islice(data.keyframes(scene), args.num_frames)]
    return frames, None, f"{plural(len(frames), 'keyframe')} of scene {scene.name} of {args.dataset}"


def _bag(args, image_size):
    from runtime.bag import BagReader
    from runtime.bag_rig import BagRig

    if not args.bag_rig:
        raise UsageError("--bag: give the bag's rig too (--bag-rig RIG.json, written by sparse4d-bag rig)")
    with BagReader(args.bag, BagRig.from_json(args.bag_rig), input_size=image_size) as reader:
        frames = [bf.frame for bf in reader.frames(max_frames=args.num_frames)]
        return frames, reader.rig, f"{plural(len(frames), 'frame')} of {args.bag}"


def summary(t: Tuning) -> str:
    """The lines sparse4d-tune prints: each graph's timings, the judged mixes, the choice."""
    lines = [f"{PROG}: {t.key['cpu_model']} ({t.key['isa_class']}), {t.key['threads'] or 'default'} thread(s)"]
    lines.append("  encoder: " + ", ".join(f"{n} {ms:.1f} ms" for n, ms in t.encoder_ms.items()))
    for h, graphs in t.heads_ms.items():
        lines.append(f"  heads {h}: " + ", ".join(f"{g} {ms:.1f} ms" for g, ms in graphs.items()))
    for name, why in t.skipped.items():
        lines.append(f"  not timed: {name}: {why}")
    for c in t.checks:
        lines.append(f"  {c['mode']}: {c['frame_ms']:.1f} ms, {'accepted' if c['accepted'] else 'refused'}: {c['why']}")
    lines.append(
        f"  auto runs {t.choice}: temporal frame {t.frame_ms['chosen']:.1f} ms against fp32's {t.frame_ms['fp32']:.1f}"
        f" ms ({t.frame_ms['fp32'] / t.frame_ms['chosen']:.2f}x), tuned in {t.tune_s:.1f} s on {t.frames}"
    )
    return "\n".join(lines)


def _main(args) -> int:
    from runtime.manifest import read_manifest

    model_dir = model_folder(args.model)
    if not (Path(model_dir) / "manifest.json").is_file():
        raise UsageError(f"--model: {model_dir} has no manifest.json (expected a sparse4d-export folder)")
    if args.rig and not args.frames:
        raise UsageError("--rig: goes with --frames")
    if args.bag_rig and not args.bag:
        raise UsageError("--bag-rig: goes with --bag")
    if args.scene and not args.dataset:
        raise UsageError("--scene: goes with --dataset")
    manifest = read_manifest(model_dir)
    size = (int(manifest["image_size"][0]), int(manifest["image_size"][1]))
    if args.frames:
        frames, rig, what = _frames_dir(args, size)
    elif args.dataset:
        frames, rig, what = _dataset(args, size)
    elif args.bag:
        frames, rig, what = _bag(args, size)
    else:
        frames, rig, what = synthetic_frames(manifest, args.num_frames)
    if not frames:
        raise UsageError(f"the frames: {what} holds no frame")
    print(f"{PROG}: tuning {model_dir} on {what}", file=sys.stderr)
    result = tune(
        model_dir,
        frames,
        rig,
        what,
        threads=args.threads,
        repeats=args.repeats,
        progress=lambda m: print(m, file=sys.stderr),
    )
    path = write_cached(result)
    print(summary(result))
    print(f"  cached in {path}")
    if args.json:
        Path(args.json).write_text(json.dumps(result.to_dict(), indent=2) + "\n")
    return 0


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return run_cli(PROG, lambda: _main(args))


if __name__ == "__main__":
    sys.exit(main())
