"""sparse4d-run: runtime.Session over the scenes of a nuScenes-layout dataset -> nuScenes submissions.

    sparse4d-run --data DIR --split val --model MODEL_DIR --out OUT [--tracking paper|official] [--threads T]

One fresh Session per scene (rig from calibrated_sensor, per-keyframe lidar2img with each
camera's own ego pose, as nuScenes needs), scenes and keyframes in temporal order. Each scene is
written atomically (temporary file + os.replace) to OUT/scenes/<scene>.json as soon as it ends,
with its completion record; a rerun skips a scene (or a bag, with --bag) only when its record
names the same input and settings now (runtime.apps.resume), so an interrupt (Ctrl-C, kill -9)
loses at most the scene in progress, and a changed, replaced or damaged input or result is run
again. At the end the scenes are merged, in dataset order, into OUT/results_nusc.json (detection)
and OUT/tracking_nusc.json (tracking) by the runtime.nuscenes_io writers.

The scene files are runtime.apps.scenes (run_scene -> SceneResult, DatasetScenes,
write_scene_result, finished_scenes, merge_results), shared with the Ray path (runtime.apps.fleet,
`--ray [ADDRESS]`, imported only then).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from runtime.apps import (
    UsageError,
    add_backend_arguments,
    add_version_argument,
    backend_mode,
    model_folder,
    plural,
    positive_int,
)
from runtime.apps.cli import run_cli
from runtime.apps.resume import model_key, plan_out, prepare_out, rerun_lines, write_run_file
from runtime.apps.scenes import (
    DETECTION_FILE,
    TRACKING_FILE,
    DatasetScenes,
    SceneResult,
    finished_scenes,
    merge_results,
    run_scene,
    write_scene_result,
)
from runtime.apps.viewers import add_viewer_arguments, dataset_hook, open_viewers
from runtime.environment import run_environment
from runtime.instance_bank import TRACKING_POLICIES
from runtime.jsonio import write_json
from runtime.progress import progress_bar

PROG = "sparse4d-run"


# -- the CLI -----------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG,
        description="Run runtime.Session over the scenes of a nuScenes-layout dataset (one fresh Session per "
        "scene, temporal order) and write the nuScenes detection and tracking submissions.",
    )
    p.add_argument("--data", default=None, help="dataset root (DIR/<version>/*.json, DIR/samples/...)")
    bags = p.add_argument_group("ROS recordings (pip install 'sparse4d-edge[bags]'), in place of --data")
    bags.add_argument(
        "--bag",
        nargs="+",
        default=None,
        metavar="PATH",
        help="rosbag2 folders, .mcap or .db3 files, or ROS 1 .bag files: one bag writes OUT/tracks.jsonl and "
        "OUT/summary.json, several write OUT/<bag name>/...",
    )
    bags.add_argument("--bag-rig", default=None, metavar="JSON", help="the bag rig (topics, tf frames, anchor camera)")
    bags.add_argument(
        "--decode-reduce",
        type=int,
        choices=(1, 2, 4, 8),
        default=1,
        help="decode JPEG/PNG images at 1/N of their size (OpenCV IMREAD_REDUCED_*); the rig is scaled to match",
    )
    p.add_argument(
        "--table-version", default=None, help="table folder, e.g. v1.0-mini (default: the single v1.0-* in DIR)"
    )
    p.add_argument(
        "--split",
        default=None,
        help="a split of DIR/<version>/splits.json (e.g. val) or a JSON file of scene names (default: every scene)",
    )
    p.add_argument(
        "--model", required=True, help="model folder written by sparse4d-export, or 'default' for the shipped one"
    )
    p.add_argument(
        "--out", required=True, help="output folder: scenes/<scene>.json, results_nusc.json, tracking_nusc.json"
    )
    p.add_argument(
        "--tracking",
        choices=TRACKING_POLICIES,
        default="paper",
        help="paper: Algorithm 1 as printed (default); official: the released code's ids",
    )
    p.add_argument(
        "--threads", type=positive_int, default=None, help="onnxruntime intra-op threads (default: its choice)"
    )
    add_backend_arguments(p)
    p.add_argument("--scenes", nargs="+", default=None, metavar="NAME", help="only these scenes of the split")
    p.add_argument("--no-bar", action="store_true", help="plain progress lines even when tqdm is installed")
    ray = p.add_argument_group("Ray (pip install 'sparse4d-edge[fleet]')")
    ray.add_argument(
        "--ray",
        nargs="?",
        const="local",
        default=None,
        metavar="ADDRESS",
        help="run the scenes on a Ray pool: no ADDRESS = a local instance, 'auto' = this node's "
        "cluster, or ray://HEAD:10001",
    )
    ray.add_argument(
        "--workers", type=positive_int, default=None, help="Ray actors (default: CPUs // --threads-per-worker)"
    )
    ray.add_argument("--threads-per-worker", type=positive_int, default=1, help="onnxruntime threads per Ray actor")
    ray.add_argument("--max-retries", type=int, default=2, help="reruns of a scene whose Ray worker died")
    add_version_argument(p)
    add_viewer_arguments(p)
    return p


class _Progress:
    """tqdm over the frames when tqdm is installed (and wanted), else one line per scene."""

    def __init__(self, total_frames: int, total_scenes: int, bar: bool):
        self.total_scenes = total_scenes
        self.frames, self.seconds = 0, 0.0
        self.bar = progress_bar(total_frames, f"scene 0/{total_scenes}", wanted=bar)

    def scene_started(self, index: int, name: str, frames: int) -> None:
        if self.bar is not None:
            self.bar.set_description(f"scene {index}/{self.total_scenes} {name}")
        else:
            print(
                f"[{PROG}] scene {index}/{self.total_scenes} {name}: {plural(frames, 'frame')}",
                file=sys.stderr,
                flush=True,
            )

    def frame_done(self, seconds: float) -> None:
        self.frames += 1
        self.seconds += seconds
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix(fps=f"{self.fps:.2f}")

    def scene_done(self, name: str, result: SceneResult) -> None:
        wall = sum(result.step_s) + sum(result.load_s)
        line = (
            f"[{PROG}] {name}: {plural(result.frames, 'frame')} in {wall:.1f} s "
            f"({result.frames / wall if wall else 0:.2f} FPS; running {self.fps:.2f} FPS)"
        )
        if self.bar is not None:
            self.bar.write(line, file=sys.stderr)
        else:
            print(line, file=sys.stderr, flush=True)

    @property
    def fps(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else 0.0

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _run_ray(args, bags=None) -> int:
    try:
        from runtime.apps import fleet
    except ImportError as exc:
        raise UsageError(f"--ray: the Ray path (runtime.apps.fleet) is not available: {exc}") from None
    return fleet.run_on_ray(
        args.model,
        args.data,
        args.out,
        bags=bags,
        version=args.table_version,
        split=args.split,
        tracking=args.tracking,
        mode=backend_mode(args),
        address=None if args.ray == "local" else args.ray,
        workers=args.workers,
        threads_per_worker=args.threads_per_worker,
        max_retries=args.max_retries,
        scenes=args.scenes,
        progress=not args.no_bar,
    )


def _run_bags(args, viewers=()) -> int:
    """sparse4d-run --bag: each recording through a fresh Session (runtime.apps.bag.run_bag), here or
    on a Ray pool (one bag a unit of work). A bag whose result in OUT names it as it is now, made with
    these settings and ended cleanly, is skipped (runtime.apps.resume); any other is run again."""
    from runtime.apps.bag import BAG_SUMMARY_FILE, TRACKS_FILE, BagSet, run_bag

    if args.bag_rig is None:
        raise UsageError("--bag-rig: required with --bag (the bag rig JSON: topics, tf frames, anchor camera)")
    if args.data is not None:
        raise UsageError("--data: give either --data (a dataset) or --bag (recordings), not both")
    model_dir, out_dir = Path(args.model), Path(args.out)
    model_key(model_dir)
    bags = BagSet(
        args.bag_rig, args.bag, single=len(args.bag) == 1 and args.ray is None, decode_reduce=args.decode_reduce
    )
    if args.ray is not None:
        return _run_ray(args, bags=bags)  # the fleet driver plans OUT itself
    # read only: refuses other settings over the bags' results; OUT/run.json once a bag has passed its checks
    plan = plan_out(out_dir, model_dir, bags, args.tracking, bags.names, mode=backend_mode(args))

    engine = _engine(args, model_dir)
    if engine.num_cams != len(bags.bag_rig.cameras):
        raise UsageError(
            f"--bag-rig: the model takes {plural(engine.num_cams, 'camera')}, the bag rig names {len(bags.bag_rig.cameras)} "
            f"({bags.bag_rig.names})"
        )
    runs, damaged = [], []
    environment = run_environment(model_dir, args.threads, engine=engine)  # CPU, versions, model (the report)
    for name in bags.names:
        path, out = bags.paths[name], bags.out_of(out_dir, name)
        if name in plan.done:
            print(f"[{PROG}] {path}: done before ({out / TRACKS_FILE}), skipped", file=sys.stderr)
            continue
        if name in plan.rerun:
            print(f"[{PROG}] {path}: {plan.rerun[name]}, rerun", file=sys.stderr)
        run = run_bag(
            engine,
            path,
            bags.bag_rig,
            out,
            tracking=args.tracking,
            progress=not args.no_bar,
            on_open=lambda _reader: write_run_file(out_dir, plan, bags),  # once the bag passed its checks
            decode_reduce=bags.decode_reduce,
            viewers=viewers,
            environment=environment,
        )
        info = run.to_json()
        summary = {**info, "environment": environment}  # what the report's settings show
        bags.write_summary(out_dir, name, summary, plan.record(name, damage=info["damaged"]))
        runs.append(info)
        for line in bag_lines(info, out):
            print(f"[{PROG}] {line}", file=sys.stderr)
        if info["damaged"]:
            damaged.append(info["damaged"])
    if not bags.single:
        write_json(out_dir / BAG_SUMMARY_FILE, {"bags": runs, "threads": args.threads, "environment": environment})
    return 1 if damaged else 0


def _engine(args, model_dir: Path):
    """The runtime.Engine of the run's settings (--threads, --backend, --precision, --head-precision), described."""
    import runtime

    engine = runtime.Engine(model_dir, threads=args.threads, mode=backend_mode(args))
    print(f"[{PROG}] engine: {engine.describe()}", flush=True)
    return engine


def bag_lines(info: dict, out: Path) -> list[str]:
    """The console lines of one bag's run (its summary.json)."""
    lines = [
        f"{info['bag']}: {plural(info['frames'], 'frame')} ({info['fps_end_to_end'] or 0:.2f} FPS end to end; "
        f"reading + decoding {info['read_ms_mean'] or 0:.1f} ms, Session.step {info['step_ms_mean'] or 0:.1f} ms "
        f"a frame), {plural(info['boxes'], 'box', 'boxes')} -> {out / 'tracks.jsonl'}"
    ]
    missing = {k: v for k, v in info["missing_cameras"].items() if v}
    if info["skipped_no_pose"] or info["resets"] or missing:
        lines.append(
            f"{info['bag']}: {plural(info['skipped_no_pose'], 'frame')} skipped (pose outside the recorded tf "
            f"range), {plural(info['resets'], 'bank reset')} (stamps going backwards), frames missing a camera "
            f"{missing}"
        )
    sub = info.get("submissions")
    if sub and sub["samples"]:
        lines.append(
            f"{info['bag']}: {sub['samples']} of the {sub['keyframes']} keyframes of scene {sub['scene']!r} -> "
            f"{out / DETECTION_FILE} and {out / TRACKING_FILE} (score them with sparse4d-eval --data DATASET)"
        )
    elif sub:
        lines.append(
            f"{info['bag']}: no frame is a keyframe of scene {sub['scene']!r} of the bag rig (no anchor stamp "
            "matches its sample stamps), so no nuScenes submission is written"
        )
    if info["damaged"]:
        kept = "frame before it is" if info["frames"] == 1 else "frames before it are"
        lines.append(f"error: damaged bag {info['damaged']}; the {info['frames']} {kept} kept")
    return lines


def _say_what_the_model_is(model_dir: Path) -> None:
    """The run's first line, for a model trained on the synthetic street only (runtime.default_model)."""
    from runtime.default_model import synthetic_warning
    from runtime.manifest import read_manifest

    try:
        manifest = read_manifest(model_dir)
    except (OSError, ValueError):
        return  # not a model folder: model_key / the Engine say so in their own words
    warning = synthetic_warning(manifest, model_dir)
    if warning:
        print(f"[{PROG}] WARNING: {warning}", flush=True)


def _run(args, viewers=()) -> int:
    from runtime.dataset import NuScenesDataset

    args.model = str(model_folder(args.model))  # `default`: the shipped model
    _say_what_the_model_is(Path(args.model))
    if viewers and args.ray is not None:
        raise UsageError("--mcap/--rerun/--foxglove: not with --ray (the viewers record the frames of this process)")
    if args.bag is not None:
        return _run_bags(args, viewers)
    if args.data is None:
        raise UsageError("--data: required (a nuScenes-layout dataset), or --bag with --bag-rig for recordings")
    model_dir, out_dir = Path(args.model), Path(args.out)
    model_key(model_dir)  # a model folder, before the dataset is read
    dataset = NuScenesDataset(args.data, version=args.table_version, split=args.split)
    names = [s.name for s in dataset.scenes]
    if args.scenes is not None:
        unknown = [n for n in args.scenes if n not in names]
        if unknown:
            raise UsageError(f"--scenes: {unknown[0]!r} is not a scene of the split (scenes: {names})")
        names = [n for n in names if n in set(args.scenes)]
    if not names:
        raise UsageError(f"--split: no scenes in split {args.split!r} of {args.data}")
    units = DatasetScenes(dataset)
    plan = prepare_out(out_dir, model_dir, units, args.tracking, names, mode=backend_mode(args))
    if args.ray is not None:
        return _run_ray(args)

    engine = _engine(args, model_dir)
    if engine.num_cams != len(dataset.camera_channels):
        raise UsageError(
            f"--model: the model takes {plural(engine.num_cams, 'camera')}, the dataset has "
            f"{len(dataset.camera_channels)} ({dataset.camera_channels})"
        )
    todo = plan.todo
    frames_of = {s.name: len(s.sample_tokens) for s in dataset.scenes}
    print(
        f"[{PROG}] {dataset.dataroot} {dataset.version} split {args.split or 'all'}: {plural(len(names), 'scene')}, "
        f"{plural(sum(frames_of[n] for n in names), 'frame')}; {len(plan.done)} done before; model {model_dir} "
        f"({engine.image_size[0]}x{engine.image_size[1]}, {args.tracking} tracking)",
        file=sys.stderr,
        flush=True,
    )
    for line in rerun_lines(plan, units):
        print(f"[{PROG}] {line}", file=sys.stderr, flush=True)
    progress = _Progress(sum(frames_of[n] for n in todo), len(todo), bar=not args.no_bar)
    step_s, load_s = [], []
    try:
        for i, name in enumerate(todo, 1):
            progress.scene_started(i, name, frames_of[name])
            result = run_scene(
                engine,
                dataset,
                name,
                tracking=args.tracking,
                on_frame=lambda _i, s: progress.frame_done(s),
                on_result=dataset_hook(viewers, dataset),
            )
            write_scene_result(out_dir, name, result, plan.record(name))
            step_s += result.step_s
            load_s += result.load_s
            progress.scene_done(name, result)
    except KeyboardInterrupt:
        progress.close()
        print(
            f"[{PROG}] interrupted: {len(finished_scenes(out_dir) & set(names))} of {plural(len(names), 'scene')} "
            f"finished in {out_dir / 'scenes'}; rerun the same command to continue",
            file=sys.stderr,
        )
        return 130
    progress.close()
    merged = merge_results(out_dir, dataset, plan.settings)
    for name, why in merged["stale"].items():
        print(f"[{PROG}] {name}: not merged: {why} (run it again with --scenes {name})", file=sys.stderr)
    frames = len(step_s)
    summary = {
        "scenes_run": len(todo),
        "frames_run": frames,
        "scenes_merged": len(merged["scenes"]),
        "missing_scenes": merged["missing"],
        "fps_end_to_end": frames / (sum(step_s) + sum(load_s)) if frames else None,
        "fps_session_step": frames / sum(step_s) if frames else None,
        "step_ms_median": 1000 * float(np.median(step_s)) if frames else None,
        "threads": args.threads,
        "environment": run_environment(model_dir, args.threads, engine=engine),  # CPU, versions, model (the report)
    }
    write_json(out_dir / "run_summary.json", summary)
    if frames:
        print(
            f"[{PROG}] {plural(frames, 'frame')}: {summary['fps_end_to_end']:.2f} FPS end to end (image reading + "
            f"Session.step), {summary['fps_session_step']:.2f} FPS in Session.step "
            f"(median {summary['step_ms_median']:.0f} ms)",
            file=sys.stderr,
        )
    print(
        f"[{PROG}] wrote {out_dir / DETECTION_FILE} and {out_dir / TRACKING_FILE} "
        f"({plural(merged['samples'], 'sample')}, {plural(len(merged['scenes']), 'scene')}, "
        f"{plural(merged['boxes'], 'box', 'boxes')})"
    )
    if merged["samples"] and not merged["boxes"] and args.tracking == "paper":
        print(
            f"[{PROG}] note: no box in any sample. With --tracking paper (Algorithm 1) a frame's result holds "
            "only the instances whose confidence reaches T = 0.25; a weakly trained model may have none "
            "(sparse4d-eval then scores nothing). --tracking official writes every decoded instance.",
            file=sys.stderr,
        )
    return 0


def _main(args) -> int:
    with open_viewers(args) as viewers:
        rc = _run(args, viewers)
        if rc == 130:
            viewers.abort()  # interrupted: no MCAP / .rrd of a part of the run
        return rc


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return run_cli(PROG, lambda: _main(args))


if __name__ == "__main__":
    sys.exit(main())
