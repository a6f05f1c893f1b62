"""sparse4d-run: runtime.Session over the scenes of a nuScenes-layout dataset -> nuScenes submissions.

    sparse4d-run --data DIR --split val --model MODEL_DIR --out OUT [--tracking paper|official]
        [--suppress-duplicates] [--threads T]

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
    add_bank_arguments,
    add_version_argument,
    backend_mode,
    bank_config,
    model_folder,
    plural,
    positive_int,
)
from runtime.apps.cli import run_cli
from runtime.apps.resume import model_key, plan_out, write_run_file
from runtime.apps.scenes import open_scenes
from runtime.apps.source import check_cameras, plan_lines, rates, select
from runtime.apps.viewers import add_viewer_arguments, open_viewers
from runtime.environment import run_environment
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
    add_bank_arguments(p)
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
    """tqdm over the frames when tqdm is installed (and wanted), else one line per unit."""

    def __init__(self, total_frames: int, total_units: int, noun: str, bar: bool):
        self.total_units, self.noun = total_units, noun
        self.frames, self.seconds = 0, 0.0
        self.bar = progress_bar(total_frames, f"{noun} 0/{total_units}", wanted=bar)

    def unit_started(self, index: int, name: str, frames: int) -> None:
        if self.bar is not None:
            self.bar.set_description(f"{self.noun} {index}/{self.total_units} {name}")
        else:
            print(
                f"[{PROG}] {self.noun} {index}/{self.total_units} {name}: {plural(frames, 'frame')}",
                file=sys.stderr,
                flush=True,
            )

    def frame_done(self, seconds: float) -> None:
        self.frames += 1
        self.seconds += seconds
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix(fps=f"{self.fps:.2f}")

    def say(self, line: str) -> None:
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


def _run_ray(args, source) -> int:
    try:
        from runtime.apps import fleet
    except ImportError as exc:
        raise UsageError(f"--ray: the Ray path (runtime.apps.fleet) is not available: {exc}") from None
    record = fleet.JobRecord(
        model_dir=Path(args.model),
        out_dir=Path(args.out),
        bank=args.bank,
        mode=backend_mode(args),
        address=None if args.ray == "local" else args.ray,
        workers=args.workers,
        threads=args.threads_per_worker,
        max_retries=args.max_retries,
    )
    return fleet.run_job(source, record, progress=not args.no_bar)


def _source(args):
    """The units of the run (runtime.apps.source.WorkSource): the recordings of --bag (each through
    a fresh Session, runtime.apps.bag_runner) or the scenes of --data, kept to --scenes."""
    model_dir = Path(args.model)
    if args.bag is not None:
        from runtime.apps.bag_runner import BagSet

        if args.bag_rig is None:
            raise UsageError("--bag-rig: required with --bag (the bag rig JSON: topics, tf frames, anchor camera)")
        if args.data is not None:
            raise UsageError("--data: give either --data (a dataset) or --bag (recordings), not both")
        model_key(model_dir)
        single = len(args.bag) == 1 and args.ray is None
        bags = BagSet(args.bag_rig, args.bag, single=single, decode_reduce=args.decode_reduce)
        return bags if args.scenes is None else bags.only(select(bags.names, args.scenes, bags.noun))
    if args.data is None:
        raise UsageError("--data: required (a nuScenes-layout dataset), or --bag with --bag-rig for recordings")
    model_key(model_dir)  # a model folder, before the dataset is read
    return open_scenes(args.data, version=args.table_version, split=args.split, only=args.scenes)


def _engine(args, model_dir: Path):
    """The runtime.Engine of the run's settings (--threads, --backend, --precision, --head-precision), described."""
    import runtime

    engine = runtime.Engine(model_dir, threads=args.threads, mode=backend_mode(args))
    print(f"[{PROG}] engine: {engine.describe()}", flush=True)
    return engine


def _class_names(model_dir: Path) -> list[str]:
    """The model's class names, from its manifest (the duplicate distances are per class)."""
    from runtime.manifest import read_manifest

    return list(read_manifest(model_dir)["class_names"])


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
    args.model = str(model_folder(args.model))  # `default`: the shipped model
    _say_what_the_model_is(Path(args.model))
    if viewers and args.ray is not None:
        raise UsageError("--mcap/--rerun/--foxglove: not with --ray (the viewers record the frames of this process)")
    source = _source(args)
    # the class names (the manifest) only where the distances need them: --ray checks its address first
    args.bank = bank_config(args, _class_names(Path(args.model)) if args.suppress_duplicates else ())
    if args.ray is not None:
        return _run_ray(args, source)  # the fleet driver plans OUT itself
    model_dir, out_dir = Path(args.model), Path(args.out)
    # read only: refuses other settings over the units' results; OUT/run.json once a unit has passed its checks
    plan = plan_out(out_dir, model_dir, source, args.bank, source.names, mode=backend_mode(args))
    engine = _engine(args, model_dir)
    check_cameras(engine, source)
    environment = run_environment(model_dir, args.threads, engine=engine)  # CPU, versions, model (the report)
    frames_of = {n: source.frames(n) for n in source.names}
    todo = plan.todo
    what = source.describe()
    if what is not None:
        print(
            f"[{PROG}] {what}: {plural(len(source.names), source.noun)}, "
            f"{plural(sum(frames_of.values()), 'frame')}; {len(plan.done)} done before; model {model_dir} "
            f"({engine.image_size[0]}x{engine.image_size[1]}, {args.tracking} tracking"
            f"{', duplicates suppressed' if args.suppress_duplicates else ''})",
            file=sys.stderr,
            flush=True,
        )
    for line in plan_lines(source, out_dir, plan):
        print(f"[{PROG}] {line}", file=sys.stderr, flush=True)
    progress = _Progress(sum(frames_of[n] for n in todo), len(todo), source.noun, bar=not args.no_bar)
    read_s: list[float] = []
    step_s: list[float] = []
    results = {}
    try:
        for i, name in enumerate(todo, 1):
            progress.unit_started(i, name, frames_of[name])
            result = source.run(
                engine,
                name,
                bank=args.bank,
                on_frame=lambda _i, s: progress.frame_done(s),
                on_open=lambda: write_run_file(out_dir, plan, source),  # once the unit passed its checks
                viewers=viewers,
            )
            source.write(out_dir, name, result, plan, environment)
            results[name] = result
            read_s += result.read_s
            step_s += result.step_s
            for line in source.lines(out_dir, name, result):
                progress.say(f"[{PROG}] {line}")
    except KeyboardInterrupt:
        progress.close()
        print(
            f"[{PROG}] interrupted: {len(results)} of {plural(len(todo), source.noun)} to run finished in "
            f"{out_dir}; rerun the same command to continue",
            file=sys.stderr,
        )
        return 130
    progress.close()
    totals = {
        "frames_run": len(step_s),
        **rates(read_s, step_s),
        "step_ms_median": 1000 * float(np.median(step_s)) if step_s else None,
        "threads": args.threads,
        "environment": environment,
    }
    notes, written, rc = source.finish(out_dir, plan, results, totals)
    for line in notes:
        print(f"[{PROG}] {line}", file=sys.stderr)
    if step_s:
        print(
            f"[{PROG}] {plural(len(step_s), 'frame')}: {totals['fps_end_to_end']:.2f} FPS end to end (reading + "
            f"Session.step), {totals['fps_session_step']:.2f} FPS in Session.step "
            f"(median {totals['step_ms_median']:.0f} ms)",
            file=sys.stderr,
        )
    for line in written:
        print(f"[{PROG}] {line}")
    return rc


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
