"""sparse4d-demo: export, run and draw Sparse4Dv3 end to end, with no download.

With no arguments it runs the embedded default model (a trained `tiny`, see below) on a synthetic
validation scene of the 6-camera nuScenes-like rig; with --untrained it renders a 6-frame synthetic
street with `runtime.sim.world` and exports deterministic UNTRAINED weights into the export cache
(export.cache; once, later runs reuse it). Either way it runs `runtime.Session` over the frames and
writes, into --out (default ./sparse4d_demo_out):

    tracking_nusc.json            nuScenes tracking submission (sample tokens synthetic-000, ...)
    results_nusc.json             nuScenes detection submission (the names sparse4d-run writes)
    frame_000/<camera>.png ...    each camera's picture, predictions coloured by track id (beside the
                                  ground truth for a trained model), at most 1600 px wide
    frame_000/bev.png             the bird's-eye view, the same way
    frame_000.png ...             all of them in one mosaic (cameras + bird's-eye view), at most 2400 px
                                  wide: predictions above the ground truth where the frame has it
    frame_000_gt.png              frame 0 with the ground-truth boxes (synthetic runs, --nuscenes-frame)
    demo.mp4                      the mosaics as a video (with --video)
    rig.json                      the rig (runtime.rig schema, version 1)
    summary.json                  what ran, the model directory, the per-stage timings and the
                                  continuity of the drawn track ids

and prints the median time of each stage.

The model, in this order: --model-dir DIR; --checkpoint PATH (exported into the cache);
--untrained (deterministic random weights, exported into the cache: meaningless boxes); and with
none of them the embedded default (runtime.default_model_dir(), a `tiny` model trained on the synthetic
street only) when this
install ships one, else the untrained export. The default runs torch-free on the first
validation scene of its training data (the manifest's "training" record names the sparse4d-synth
seed and the val scenes; runtime.sim.dataset.scene_of draws that scene's world, never seen in
training, every camera at the keyframe time), and each picture shows the predictions beside the
ground truth. An explicit --seed draws the demo's own street instead (runtime.sim.world).

Your own recordings: --rig RIG.json --images DIR, with DIR/frames.json as described in
runtime.apps.frames. A real nuScenes frame: --nuscenes-frame INFO.json, one frame's mmdet3d info
(runtime.Rig.from_nuscenes reads its calibration; the JPEGs are found beside it or in --images DIR),
drawn beside its annotations. The shipped default is trained on the synthetic street only and will
not detect real objects: the demo says so before it runs (runtime.default_model.synthetic_warning)
and on every picture. `--save-inputs` writes the synthetic frames in that layout (OUT/inputs),
so `sparse4d-demo --rig OUT/rig.json --images OUT/inputs` replays a synthetic run.

--model-dir DIR (or --model DIR) runs an already exported model (sparse4d-export; `--model-dir default` is the
shipped one, on the demo's own street): nothing is exported and no torch is imported. Without it the model comes from the export cache (export.cache, shared with
sparse4d-fps); finding a cached model imports no torch either, exporting one does.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from runtime.apps import (
    UsageError,
    add_backend_arguments,
    add_bank_arguments,
    add_version_argument,
    backend_mode,
    bank_config,
    first_line,
    missing_extra,
    model_folder,
    parse_size,
    positive_int,
)
from runtime.apps.cli import run_cli
from runtime.apps.frames import (
    FramesError,
    InputFrame,
    is_nuscenes_info,
    load_rig,
    read_frames_dir,
    read_nuscenes_frame,
    save_frame_images,
    write_frames_json,
)
from runtime.apps.scenes import DETECTION_FILE, TRACKING_FILE
from runtime.apps.viewers import add_viewer_arguments, open_viewers
from runtime.default_model import default_model_dir, synthetic_warning, trained_caption, training_record
from runtime.draw import fit_width, mosaic, render_frame, render_views, with_caption_bar, write_video
from runtime.engine import Engine
from runtime.errors import Sparse4DError
from runtime.jsonio import write_json
from runtime.manifest import read_manifest
from runtime.nuscenes_io import Sample, write_detection_json, write_tracking_json
from runtime.rig import Rig, nuscenes_default_rig
from runtime.session import Session
from runtime.sim.dataset import validation_rig, validation_scene, validation_sequence
from runtime.viz import ViewFrame

PROG = "sparse4d-demo"
DEFAULT_OUT = "sparse4d_demo_out"
DEFAULT_FRAMES = 6
DT = 0.5  # s between synthetic frames
PICTURE_WIDTH = 1600  # the widest per-camera or BEV picture (pixels): a viewer shows its captions as written


class DemoError(Sparse4DError):
    """A failure the user can fix: printed as one line, exit code 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise DemoError(message)


def network_size(text: str) -> tuple[int, int]:
    """argparse type of --image-size: HxW, both positive multiples of 32."""
    h, w = parse_size(text)
    if h <= 0 or w <= 0 or h % 32 or w % 32:
        raise argparse.ArgumentTypeError(f"expected H and W positive multiples of 32, got {text!r}")
    return h, w


def track_continuity(drawn_ids: list[set[int]]) -> dict:
    """How stable the drawn track ids are: of the ids drawn in a frame, the share drawn again in the
    next one (mean over frame pairs), and the mean number of frames an id is drawn."""
    pairs = [len(a & b) / len(a) for a, b in zip(drawn_ids, drawn_ids[1:]) if a]
    frames_per_id: dict[int, int] = {}
    for ids in drawn_ids:
        for t in ids:
            frames_per_id[t] = frames_per_id.get(t, 0) + 1
    return {
        "carried_to_next_frame": float(np.mean(pairs)) if pairs else None,
        "frames_per_track": float(np.mean(list(frames_per_id.values()))) if frames_per_id else None,
        "tracks": len(frames_per_id),
    }


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog=PROG,
        description="Sparse4Dv3 end to end: export (cached), run the torch-free runtime over a synthetic "
        "6-camera sequence or your own frames, write nuScenes JSON, pictures and timings. "
        "Without a model argument it runs the shipped default (trained on the synthetic street only: it will "
        "not detect real objects) on a synthetic validation scene "
        "(or, in an install without one, UNTRAINED weights whose boxes are meaningless).",
        epilog='Frames directory for --images: DIR/frames.json = {"frames": [{"timestamp": s, '
        '"lidar2global" or "ego2global": 4x4, "images": {camera name: path relative to DIR or null}, '
        '"sample_token": optional}, ...]} (see the module docstring of runtime.apps.frames). '
        "For the full side-by-side speed benchmark run sparse4d-fps.",
    )
    model = p.add_mutually_exclusive_group()
    model.add_argument("--checkpoint", metavar="PATH", help="official Sparse4Dv3 .pth (or state dict / .npz) to export")
    model.add_argument(
        "--model-dir",
        "--model",
        dest="model_dir",
        metavar="DIR",
        help="an already exported model (sparse4d-export), or 'default' for the shipped one: nothing is "
        "exported, no torch is loaded",
    )
    model.add_argument(
        "--untrained",
        action="store_true",
        help="export and run deterministic UNTRAINED weights (--weights-seed) even when a trained default "
        "model is shipped (the behaviour when none is)",
    )
    p.add_argument(
        "--cache-dir",
        metavar="DIR",
        help="root of the export cache: the model is kept in DIR/<key> (a hash of config, weights, "
        "export code and exporter versions) and reused while its manifest matches "
        "(default ~/.cache/sparse4d-edge/models, shared with sparse4d-fps)",
    )
    p.add_argument("--out", default=DEFAULT_OUT, metavar="DIR", help=f"output directory (default ./{DEFAULT_OUT})")
    p.add_argument(
        "--rig",
        metavar="RIG.json",
        help="camera rig (runtime.rig schema), or a nuScenes/mmdet3d frame info (read as --nuscenes-frame); "
        "default: the nuScenes-like rig",
    )
    p.add_argument(
        "--images",
        metavar="DIR",
        help="your own frames: DIR/frames.json (needs --rig); with --nuscenes-frame, the folder of its JPEGs "
        "(default: the info's folder); default: synthetic",
    )
    p.add_argument(
        "--nuscenes-frame",
        metavar="INFO.json",
        help="one real nuScenes frame: its mmdet3d info (v1.1 'cameras'/'images', or the older 'cams'), which "
        "gives the rig (runtime.Rig.from_nuscenes), the images, the pose and the ground truth drawn beside "
        "the predictions",
    )
    p.add_argument(
        "--frames",
        type=positive_int,
        metavar="N",
        help=f"number of frames (synthetic default {DEFAULT_FRAMES}; with --images: the first N)",
    )
    p.add_argument(
        "--seed",
        type=int,
        default=None,
        metavar="N",
        help="seed of the demo's synthetic street (default 0; with the shipped default model and no --seed: "
        "the first validation scene of its training data)",
    )
    p.add_argument("--weights-seed", type=int, default=0, metavar="N", help="seed of the untrained weights (default 0)")
    p.add_argument(
        "--image-size",
        type=network_size,
        metavar="HxW",
        help="network input size of the default rig (default 256x704; a --rig or --model-dir sets its own)",
    )
    p.add_argument(
        "--threads", type=positive_int, metavar="N", help="onnxruntime intra-op threads (default: its choice)"
    )
    add_backend_arguments(p)
    add_bank_arguments(p)
    p.add_argument(
        "--draw-threshold",
        type=float,
        default=0.2,
        metavar="S",
        help="draw the detections with a track id and class score >= S (default 0.2, the tracking "
        "file's threshold; paper mode returns only those >= 0.25)",
    )
    p.add_argument("--video", action="store_true", help="also write OUT/demo.mp4")
    p.add_argument(
        "--save-inputs",
        action="store_true",
        help="also write the synthetic frames as OUT/inputs (the --images layout), to replay them",
    )
    add_version_argument(p)
    add_viewer_arguments(p)
    return p


def say(message: str) -> None:
    print(message, flush=True)


# --- the model: the export cache (export.cache), imported only when no --model-dir is given ---


def cached_model(args, num_cams: int, image_size: tuple[int, int]) -> Path:
    """The export cache's folder for (config, weights): reused if its manifest matches, else exported.

    Finding a cached model reads no torch; exporting one needs the export extra.
    """
    from export.cache import CacheError, ModelSpec, cache_root, ensure_model
    from export.config import Sparse4DConfig

    cfg = Sparse4DConfig(image_size=(int(image_size[0]), int(image_size[1])), num_cams=num_cams)
    if args.checkpoint:
        say(f"[model] hashing checkpoint {args.checkpoint} ...")
        spec = ModelSpec.from_checkpoint(cfg, args.checkpoint)
    else:
        spec = ModelSpec.untrained(cfg, seed=args.weights_seed)
    root = Path(args.cache_dir).expanduser() if args.cache_dir else cache_root()
    try:
        model_dir, _ = ensure_model(spec, root / spec.key, checkpoint=args.checkpoint, exported_by=PROG, progress=say)
    except CacheError as exc:
        raise DemoError(f"--cache-dir: {exc}") from None
    except ModuleNotFoundError as exc:
        line = missing_extra(exc, "export", "exporting the model")
        if line is None:
            raise
        raise DemoError(f"{line}, or pass --model-dir DIR of an exported model") from None
    return model_dir


# --- inputs ----------------------------------------------------------------------------------


def synthetic_frames(rig, num_frames: int, seed: int) -> list[InputFrame]:
    from runtime.sim.world import synthetic_sequence

    return _input_frames(synthetic_sequence(rig, num_frames, dt=DT, seed=seed), "synthetic")


def validation_frames(rig, num_frames: int, scene: tuple[int, int, str, int]) -> list[InputFrame]:
    """The first num_frames keyframes of a training record's val scene (runtime.sim.dataset.validation_sequence)."""
    return _input_frames(validation_sequence(rig, num_frames, scene), scene[2])


def _input_frames(seq, prefix: str) -> list[InputFrame]:
    return [
        InputFrame(
            f"{prefix}-{i:03d}",
            f.timestamp,
            f.lidar2global,
            f.ego2global,
            images=f.images,
            gt_boxes=f.boxes_lidar,
            gt_labels=f.labels,
        )
        for i, f in enumerate(seq)
    ]


# --- timing --------------------------------------------------------------------------------

STAGES = (
    ("preprocess", "preprocess (resize, crop, normalise)"),
    ("encoder", "encoder (backbone + FPN)"),
    ("head_first", "head, first frame"),
    ("head_temporal", "head, temporal"),
    ("host", "host work (bank, decode, checks)"),
    ("step", "Session.step total"),
)


def stage_times(timings: dict) -> dict:
    """A frame's {stage: seconds} for the table from runtime.Result.timings: "host" here is all of
    Session.step outside preprocessing and the graphs (the bank, decoding and the input checks)."""
    times = {k: timings[k] for k in ("step", "preprocess", "encoder", "head_first", "head_temporal") if k in timings}
    times["host"] = times["step"] - sum(v for k, v in times.items() if k != "step")
    return times


def timing_table(per_frame: list[dict]) -> tuple[str, dict]:
    """The printed table and {stage: {"median_ms", "n"}} from per-frame stage seconds."""
    stats: dict[str, dict] = {}
    for key, _ in STAGES:
        values = [f[key] for f in per_frame if key in f]
        if values:
            stats[key] = {"median_ms": 1000.0 * statistics.median(values), "n": len(values)}
    lines = [f"  {'stage':<38}{'median ms':>10}{'frames':>8}"]
    for key, label in STAGES:
        if key in stats:
            lines.append(f"  {label:<38}{stats[key]['median_ms']:>10.1f}{stats[key]['n']:>8}")
    step = stats["step"]["median_ms"]
    fps = 1000.0 / step if step > 0 else float("inf")
    lines.append(f"  {'FPS (1 / median step)':<38}{fps:>10.2f}")
    return "\n".join(lines), {**stats, "fps": fps}


# --- the run ---------------------------------------------------------------------------------


def write_png(path: Path, picture: np.ndarray, caption: str, warn: bool) -> Path:
    """picture with a caption bar below it (red when warn), written as PNG."""
    import cv2

    if not cv2.imwrite(str(path), with_caption_bar(picture, caption, warn)):
        raise DemoError(f"--out: could not write {path}")
    return path


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}" + ("" if n == 1 else "s")


def untrained_notice(
    untrained: bool, seed, checkpoint: str | None, trained: str | None = None, warning: str | None = None
) -> str:
    if trained is not None:
        note = f"NOTE: {trained}; weights from {checkpoint or 'a checkpoint'}."
        return note + (f"\nWARNING: {warning}" if warning else "")
    if untrained:
        return (
            f"NOTE: the weights are UNTRAINED (deterministic random init, seed {seed}): the boxes are "
            "meaningless. Pass --checkpoint PATH (an official Sparse4Dv3 .pth) for real detections."
        )
    return f"NOTE: trained weights from {checkpoint or 'a checkpoint'}."


def _check_args(args) -> None:
    """Cheap checks before anything slow runs."""
    if args.rig and not args.nuscenes_frame and is_nuscenes_info(args.rig):  # --rig given a frame's info
        print(f"NOTE: --rig {args.rig} is a nuScenes/mmdet3d frame info: read as --nuscenes-frame {args.rig}")
        args.nuscenes_frame, args.rig = args.rig, None
    if args.nuscenes_frame and args.rig:
        raise DemoError("--nuscenes-frame: not with --rig (the info holds the calibration)")
    if args.nuscenes_frame and not os.path.isfile(args.nuscenes_frame):
        raise DemoError(f"--nuscenes-frame: no such file {args.nuscenes_frame!r}")
    if args.images and not (args.rig or args.nuscenes_frame):
        raise DemoError("--images: needs --rig RIG.json (the calibration of those cameras) or --nuscenes-frame")
    if args.rig and not os.path.isfile(args.rig):
        raise DemoError(f"--rig: no such file {args.rig!r}")
    if args.images and not os.path.isdir(args.images):
        raise DemoError(f"--images: no such directory {args.images!r}")
    if args.model_dir:
        args.model_dir = str(model_folder(args.model_dir, "--model-dir"))  # `default`: the shipped model
    if args.checkpoint and not os.path.isfile(args.checkpoint):
        raise DemoError(f"--checkpoint: no such file {args.checkpoint!r}")
    if args.model_dir and not (Path(args.model_dir) / "manifest.json").is_file():
        raise DemoError(f"--model-dir: no manifest.json in {args.model_dir!r} (export one with sparse4d-export)")
    if args.model_dir and args.cache_dir:
        raise DemoError("--cache-dir: not used with --model-dir (nothing is exported)")
    if not 0.0 <= args.draw_threshold <= 1.0:
        raise DemoError(f"--draw-threshold: expected a score in [0, 1], got {args.draw_threshold}")


@dataclass
class ModelOrigin:
    """Where the demo's model comes from, and what the pictures and notices say of it.

    given_dir: a folder run as it is (--model-dir, or the shipped default), None: from the export cache;
    shipped: the embedded default's folder when it runs; manifest: given_dir's manifest.json;
    record: its training record; trained: its caption (runtime.default_model.trained_caption);
    val_scene: the training data's validation scene the frames come from (see validation_scene);
    warning: what a synthetic-only model cannot detect (runtime.default_model.synthetic_warning), or None;
    real_input: the frames are the user's (--images, --nuscenes-frame), not synthetic.
    """

    given_dir: str | None
    shipped: Path | None
    manifest: dict | None
    untrained: bool
    weights_seed: int | None
    checkpoint: str | None
    record: dict | None
    trained: str | None
    val_scene: tuple[int, int, str, int] | None
    warning: str | None = None
    real_input: bool = False

    @property
    def notice(self) -> str:
        return untrained_notice(self.untrained, self.weights_seed, self.checkpoint, self.trained, self.warning)

    @property
    def weights_caption(self) -> str:
        """The pictures' note on the weights."""
        if self.untrained:
            return "UNTRAINED WEIGHTS: boxes are meaningless"
        caption = self.trained or "TRAINED (checkpoint)"
        return caption + (": it will not detect real objects" if self.warn_pictures else "")

    @property
    def warn_pictures(self) -> bool:
        """The weights note is red: untrained weights, or a synthetic-only model on the user's frames."""
        return self.untrained or (self.warning is not None and self.real_input)


def model_origin(args) -> ModelOrigin:
    """Phase 1: which model runs (--model-dir, --checkpoint, --untrained, else the shipped default)."""
    manifest = None
    shipped = None if (args.model_dir or args.checkpoint or args.untrained) else default_model_dir()
    given_dir = args.model_dir or (str(shipped) if shipped else None)
    if given_dir:
        manifest = read_manifest(given_dir)  # validated as the Engine will read it
        origin = manifest.get("checkpoint") or {}
        untrained, weights_seed, checkpoint = bool(origin.get("random_init")), origin.get("seed"), origin.get("path")
    else:
        untrained, weights_seed, checkpoint = not args.checkpoint, args.weights_seed, args.checkpoint
    record = training_record(manifest) if manifest else None
    trained = trained_caption(manifest, given_dir) if record else None  # "shipped default: trained on ..."
    real_input = bool(args.rig or args.images or args.nuscenes_frame)
    val_scene = None
    if shipped and record and args.seed is None and not real_input:
        val_scene = validation_scene(record)
    if shipped:
        checkpoint = f"the embedded default model {shipped}" + (
            f" (run {record['run']}: {record['command']})" if record and "run" in record else ""
        )
    warning = synthetic_warning(manifest, given_dir)
    return ModelOrigin(
        given_dir,
        shipped,
        manifest,
        untrained,
        weights_seed,
        checkpoint,
        record,
        trained,
        val_scene,
        warning,
        real_input,
    )


def demo_rig(args, origin: ModelOrigin) -> Rig:
    """Phase 2: the rig (--rig, the training data's for its validation scene, else the nuScenes-like default),
    checked against the model; prints what runs on what."""
    manifest, val_scene = origin.manifest, origin.val_scene
    if args.rig:
        rig = load_rig(args.rig)
        if args.image_size and tuple(args.image_size) != tuple(rig.input_size):
            raise DemoError(
                f"--image-size: {args.image_size[0]}x{args.image_size[1]} differs from the rig's "
                f"input_size {rig.input_size[0]}x{rig.input_size[1]}; edit the rig or drop --image-size"
            )
        rig_what = f"{args.rig}"
    elif args.nuscenes_frame:
        size = args.image_size or (tuple(manifest["image_size"]) if manifest else (256, 704))
        try:
            rig = Rig.from_nuscenes(args.nuscenes_frame, input_size=tuple(size))
        except ValueError as exc:  # runtime.InputError names the file and the field
            raise DemoError(f"--nuscenes-frame: {first_line(exc)}") from None
        rig_what = f"the calibration of {args.nuscenes_frame}"
    elif val_scene is not None and origin.record is not None and manifest is not None:
        rig = validation_rig(origin.record, args.image_size or manifest["image_size"])
        rig_what = "the rig of its training data"
    else:
        size = args.image_size or (tuple(manifest["image_size"]) if manifest else (256, 704))
        rig = nuscenes_default_rig(input_size=tuple(size))
        rig_what = "the nuScenes-like default rig"
    if manifest and (
        tuple(manifest["image_size"]) != tuple(rig.input_size) or manifest["num_cams"] != len(rig.cameras)
    ):
        raise DemoError(
            f"{'--model-dir' if args.model_dir else 'the embedded default model'}: the model takes "
            f"{manifest['num_cams']} cameras at "
            f"{manifest['image_size'][0]}x{manifest['image_size'][1]}, the rig has {len(rig.cameras)} "
            f"cameras at {rig.input_size[0]}x{rig.input_size[1]}" + ("" if args.model_dir else " (or pass --untrained)")
        )
    if args.nuscenes_frame:
        source = f"the nuScenes frame {args.nuscenes_frame}"
    elif args.images:
        source = "your frames in " + args.images
    elif val_scene is not None:
        source = f"validation scene {val_scene[2]} of its training data (seed {val_scene[0]}, never trained on)"
    else:
        source = "a synthetic sequence"
    say(
        f"{PROG}: Sparse4Dv3 on {source}, {rig_what}: {len(rig.cameras)} cameras, "
        f"network input {rig.input_size[0]}x{rig.input_size[1]}, tracking {args.tracking}"
    )
    say(origin.notice)
    return rig


def demo_frames(args, rig: Rig, origin: ModelOrigin) -> list[InputFrame]:
    """Phase 3: the frames (--images, the validation scene, else the demo's synthetic street), validated
    before the slow export."""
    val_scene = origin.val_scene
    t0 = time.perf_counter()
    if args.nuscenes_frame:
        frames = [read_nuscenes_frame(args.nuscenes_frame, rig, args.images)]
        gt = frames[0].gt_boxes
        say(f"[data] nuScenes frame {frames[0].token}: {len(gt) if gt is not None else 0} ground-truth objects")
    elif args.images:
        frames = read_frames_dir(args.images, rig, args.frames)
        say(f"[data] {_count(len(frames), 'frame')} listed in {Path(args.images) / 'frames.json'}")
    elif val_scene is not None:
        frames = validation_frames(rig, args.frames or DEFAULT_FRAMES, val_scene)
        say(
            f"[data] validation scene {val_scene[2]} (data seed {val_scene[0]}): {_count(len(frames), 'frame')}, "
            f"{len(frames[0].gt_boxes if frames[0].gt_boxes is not None else [])} objects, rendered in "
            f"{time.perf_counter() - t0:.1f} s"
        )
    else:
        seed = 0 if args.seed is None else args.seed
        frames = synthetic_frames(rig, args.frames or DEFAULT_FRAMES, seed)
        say(
            f"[data] synthetic sequence: {_count(len(frames), 'frame')}, dt {DT} s, seed {seed}, "
            f"{len(frames[0].gt_boxes if frames[0].gt_boxes is not None else [])} objects, rendered in {time.perf_counter() - t0:.1f} s"
        )
    return frames


def demo_session(args, rig: Rig, origin: ModelOrigin) -> tuple[Engine, Session, Path]:
    """Phase 4: the model (its folder, else the export cache's) -> (its Engine, a Session on it, the model folder)."""
    model_dir = (
        Path(origin.given_dir) if origin.given_dir else cached_model(args, len(rig.cameras), rig.require_input_size())
    )
    try:
        engine = Engine(model_dir, threads=args.threads, mode=backend_mode(args))
    except (FileNotFoundError, ValueError) as exc:
        raise DemoError(f"model {model_dir}: {first_line(exc)}") from None
    session = Session(engine, rig=rig, bank=bank_config(args, engine.class_names))  # UsageError: one line
    say(f"[engine] {engine.describe()} on {model_dir} (threads: {args.threads or 'default'})")
    return engine, session, model_dir


@dataclass
class DemoRun:
    """What phase 5 gives the files: the nuScenes samples by token, the per-frame stage seconds, the
    frame mosaics, the saved inputs' frames.json entries and the track ids drawn in each frame."""

    samples: dict = field(default_factory=dict)
    per_frame: list[dict] = field(default_factory=list)
    pngs: list[Path] = field(default_factory=list)
    saved: list[dict] = field(default_factory=list)
    drawn_ids: list[set[int]] = field(default_factory=list)


def run_frames(
    args, session: Session, rig: Rig, frames: list[InputFrame], origin: ModelOrigin, out: Path, viewers
) -> DemoRun:
    """Phase 5: Session.step over the frames; each frame's pictures, viewer frame and saved inputs."""
    source_l2i = rig.source_lidar2img()
    run = DemoRun()
    save_inputs = args.save_inputs and not args.images
    for i, fr in enumerate(frames):
        images = fr.load_images(rig)
        result = session.step(fr.to_frame(rig, images))
        times = stage_times(result.timings)
        step = times["step"]
        run.per_frame.append(times)
        run.samples[fr.token] = Sample(results=result.detections, lidar2ego=rig.lidar2ego, ego2global=fr.ego2global)

        keep = (result.track_ids >= 0) & (result.cls_scores >= args.draw_threshold)
        if viewers:
            scene = origin.val_scene[2] if origin.val_scene is not None else (args.images or "synthetic")
            scene = args.nuscenes_frame or scene
            viewers.add(ViewFrame.from_result(result, rig, images, lidar2img=source_l2i, keep=keep, scene=scene))
        truth = "nuScenes annotations of the info" if args.nuscenes_frame else "the synthetic renderer"
        run.pngs.append(draw_frame(out, i, fr, images, result, keep, rig, origin, truth))
        tracks = len(set(result.track_ids[result.track_ids >= 0].tolist()))
        run.drawn_ids.append(set(result.track_ids[keep].tolist()))
        kept = f" ({len(run.drawn_ids[-1] & run.drawn_ids[-2])} of them drawn in the previous frame too)" if i else ""
        say(
            f"[run] frame {i + 1}/{len(frames)} {fr.token}: {_count(len(result), 'detection')}, {tracks} with a track id, "
            f"{int(keep.sum())} drawn{kept}, step {1000 * step:.0f} ms"
        )
        if save_inputs:
            run.saved.append(save_frame_images(out / "inputs", i, rig.names, images))
        fr.images = None  # the pictures are written; free the frame's images
    return run


def draw_frame(
    out: Path, i: int, fr: InputFrame, images, result, keep, rig: Rig, origin: ModelOrigin, truth: str
) -> Path:
    """Frame i's pictures: OUT/frame_<i>.png (the mosaic of every camera and the BEV, at most MOSAIC_MAX_WIDTH
    wide; a trained model's predictions above the ground truth where the frame has it), OUT/frame_<i>/<camera>.png
    and OUT/frame_<i>/bev.png (each view at most PICTURE_WIDTH wide, predictions beside the ground truth, so that
    its captions can be read), and for frame 0 with ground truth OUT/frame_000_gt.png (`truth` names where it comes
    from). Every picture carries the weights note (red for untrained weights, or for a synthetic-only model on the
    user's frames). Returns the mosaic's path."""
    source_l2i = rig.source_lidar2img()
    untrained, warn = origin.untrained, origin.warn_pictures
    cams, bev = render_views(images, source_l2i, result.boxes[keep], result.track_ids[keep], result.labels[keep])
    picture = mosaic(cams, bev, rig.names)
    legend = "predictions, colour = track id"
    views = [*cams, bev]
    if not untrained and fr.gt_boxes is not None:  # a trained model: predictions beside the ground truth
        truth_cams, truth_bev = render_views(images, source_l2i, fr.gt_boxes, labels=fr.gt_labels)
        picture = np.concatenate([picture, mosaic(truth_cams, truth_bev, rig.names)], axis=0)
        mosaic_legend = "top: predictions (colour = track id), bottom: ground truth (colour = class)"
        legend = "left: predictions (colour = track id), right: ground truth (colour = class)"
        half = PICTURE_WIDTH // 2
        views = [
            np.concatenate([fit_width(p, half), fit_width(t, half)], axis=1)
            for p, t in zip(views, [*truth_cams, truth_bev])
        ]
    else:
        mosaic_legend = legend
    path = write_png(
        out / f"frame_{i:03d}.png",
        with_caption_bar(picture, f"{fr.token}  {mosaic_legend}"),
        origin.weights_caption,
        warn,
    )
    folder = out / f"frame_{i:03d}"
    folder.mkdir(exist_ok=True)
    for name, file, view in zip([*rig.names, "BEV"], [*rig.names, "bev"], views):
        picture = with_caption_bar(fit_width(view, PICTURE_WIDTH), f"{fr.token}  {name}  {legend}")
        write_png(folder / f"{file}.png", picture, origin.weights_caption, warn=warn)
    if i == 0 and fr.gt_boxes is not None:
        truth_picture = render_frame(
            images, source_l2i, fr.gt_boxes, track_ids=np.arange(len(fr.gt_boxes)), names=rig.names
        )
        write_png(
            out / "frame_000_gt.png",
            truth_picture,
            f"{fr.token}  GROUND TRUTH of {truth}, colour = object index",
            warn=False,
        )
    return path


def write_files(
    args, out: Path, rig: Rig, frames: list[InputFrame], run: DemoRun, origin: ModelOrigin, model_dir: Path
) -> str:
    """Phase 6: the submissions, the rig, the video, the saved inputs' frames.json and summary.json;
    prints what was written -> the timing table."""
    write_tracking_json(out / TRACKING_FILE, run.samples)
    write_detection_json(out / DETECTION_FILE, run.samples)
    rig.to_json(out / "rig.json")
    last = len(frames) - 1
    written = [
        TRACKING_FILE,
        DETECTION_FILE,
        "rig.json",
        f"frame_000.png .. frame_{last:03d}.png",
        f"frame_000/ .. frame_{last:03d}/ (each camera and bev.png)",
    ]
    if frames[0].gt_boxes is not None:
        written.append("frame_000_gt.png (ground truth of frame 0)")
    if args.video:
        gaps = np.diff([fr.timestamp for fr in frames])
        fps = float(np.clip(1.0 / np.median(gaps), 0.5, 30.0)) if len(gaps) else 2.0
        write_video(run.pngs, out / "demo.mp4", fps=fps)
        written.append("demo.mp4")
    if run.saved:
        write_frames_json(out / "inputs", frames, run.saved)
        written.append("inputs/frames.json (+ JPEGs; replay with --rig OUT/rig.json --images OUT/inputs)")
    table, stats = timing_table(run.per_frame)
    summary = {
        "model_dir": str(model_dir),
        "untrained": origin.untrained,
        "trained": origin.trained,
        "default_model": origin.shipped is not None,
        "synthetic_only_warning": origin.warning,
        "scene": origin.val_scene[2] if origin.val_scene is not None else args.nuscenes_frame,
        "tracking": args.tracking,
        "suppress_duplicates": args.suppress_duplicates,
        "frames": [fr.token for fr in frames],
        "input_size": list(rig.require_input_size()),
        "threads": args.threads,
        "timing": stats,
        "track_continuity": track_continuity(run.drawn_ids),
        "per_frame_ms": [{k: 1000 * v for k, v in f.items()} for f in run.per_frame],
    }
    write_json(out / "summary.json", summary, allow_nan=True)
    written.append("summary.json")
    say(f"[write] {out}: " + ", ".join(written))
    return table


def _out_dir(args) -> Path:
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DemoError(f"--out: cannot create {args.out!r} ({exc.strerror or exc})") from None
    return out


def run(args: argparse.Namespace) -> int:
    """The demo of the parsed `args` -> the exit code; a runtime.Sparse4DError for what the user can fix."""
    _check_args(args)
    with open_viewers(args) as viewers:  # before any output: a missing viz extra writes nothing
        t_start = time.perf_counter()
        origin = model_origin(args)
        rig = demo_rig(args, origin)
        frames = demo_frames(args, rig, origin)
        out = _out_dir(args)
        engine, session, model_dir = demo_session(args, rig, origin)
        outcome = run_frames(args, session, rig, frames, origin, out, viewers)
        table = write_files(args, out, rig, frames, outcome, origin, model_dir)
        say(
            f"\ntiming over {_count(len(frames), 'frame')} ({'/'.join(sorted(set(engine.backends.values())))} CPU, "
            f"threads {args.threads or 'default'}, "
            f"{rig.require_input_size()[0]}x{rig.require_input_size()[1]}, {len(rig.cameras)} cameras):"
        )
        say(table)
        say("For the full side-by-side benchmark (backends, deformable modes, threads) run: sparse4d-fps")
        say(f"[done] in {time.perf_counter() - t_start:.1f} s")
        return 0


def _message(exc: BaseException) -> str:
    """The error line: a DemoError, FramesError or UsageError as it is, another runtime.Sparse4DError with its type."""
    if isinstance(exc, (DemoError, FramesError, UsageError)):
        return first_line(exc)
    return f"{exc.__class__.__name__}: {first_line(exc)}"


def main(argv: list[str] | None = None) -> int:
    """sparse4d-demo: parse `argv` (default: sys.argv[1:]) and run -> the exit code (argparse's for --help,
    --version and a usage error, which it returns rather than exits with). Parsing is inside run_cli: a flag's
    value check raises a DemoError."""

    def parse_and_run() -> int:
        try:
            args = build_parser().parse_args(argv)
        except SystemExit as exc:
            return exc.code if isinstance(exc.code, int) else 0
        return run(args)

    return run_cli(PROG, parse_and_run, interrupted="interrupted", message=_message)
