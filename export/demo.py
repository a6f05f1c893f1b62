"""sparse4d-demo: export, run and draw Sparse4Dv3 end to end, with no download.

With no arguments it builds the nuScenes-like 6-camera rig (1600x900 sources, 256x704 network
input), renders a 6-frame synthetic street with `runtime.sim.world`, exports the model with
deterministic UNTRAINED weights into a cache directory (once; later runs reuse it), runs
`runtime.Session` over the frames and writes, into --out (default ./sparse4d_demo_out):

    results_nusc_tracking.json    nuScenes tracking submission (sample tokens synthetic-000, ...)
    results_nusc_detection.json   nuScenes detection submission
    frame_000.png ...             camera mosaic + bird's-eye view, predictions coloured by track id
    frame_000_gt.png              frame 0 with the renderer's ground-truth boxes (synthetic runs)
    demo.mp4                      the frame PNGs as a video (with --video)
    rig.json                      the rig (runtime.rig schema, version 1)
    summary.json                  what ran, the model directory and the per-stage timings

and prints the median time of each stage. Untrained weights give meaningless boxes; pass
--checkpoint PATH (an official Sparse4Dv3 .pth) for real ones.

Your own recordings: --rig RIG.json --images DIR, with DIR laid out as

    DIR/frames.json
    DIR/<any relative paths named in frames.json>

    frames.json = {
      "frames": [                                   // in time order, one per synchronised capture
        {
          "timestamp": 1533151603.548,              // seconds (float64), strictly increasing
          "lidar2global": [[...4...], x4],          // 4x4 rigid, lidar (box frame) -> global;
                                                    // or "ego2global" instead (the rig's lidar2ego completes it)
          "images": {"CAM_FRONT": "000/CAM_FRONT.jpg", ...},
                                                    // one entry per rig camera: a path relative to DIR
                                                    // (read with cv2.imread, the camera's image_size) or
                                                    // null for a camera missing from this capture
          "sample_token": "scene-0001-000"          // optional; default frame-000, frame-001, ...
        }
      ]
    }

Optional top-level keys: "format": "sparse4d-edge/frames" and "version": 1. Any other key is
an error. `--save-inputs` writes the synthetic frames in this layout (OUT/inputs), so
`sparse4d-demo --rig OUT/rig.json --images OUT/inputs` replays a synthetic run.

--model-dir DIR runs an already exported model (sparse4d-export): nothing is exported and this
module loads no torch code on that path (but `import export` itself still imports torch).
"""
from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import logging
import os
import shutil
import statistics
import sys
import tempfile
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .onnx_export import sha256_of

PROG = "sparse4d-demo"
DEFAULT_OUT = "sparse4d_demo_out"
DEFAULT_FRAMES = 6
DT = 0.5                                   # s between synthetic frames
FRAMES_FORMAT, FRAMES_VERSION = "sparse4d-edge/frames", 1
DEFORMABLE = "custom"
OPSET = 18
# What a model directory written by this demo may hold; anything else makes it not ours to replace.
MODEL_DIR_FILES = {"manifest.json", "encoder.onnx", "head_first.onnx", "head_temporal.onnx",
                   "encoder.onnx.data", "head_first.onnx.data", "head_temporal.onnx.data"}


class DemoError(Exception):
    """A failure the user can fix: printed as one line, exit code 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise DemoError(message)


def parse_size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HxW such as 256x704, got {text!r}") from None
    if h <= 0 or w <= 0 or h % 32 or w % 32:
        raise argparse.ArgumentTypeError(f"expected H and W positive multiples of 32, got {text!r}")
    return h, w


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive int, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive int, got {text!r}")
    return v


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog=PROG,
        description="Sparse4Dv3 end to end: export (cached), run the torch-free runtime over a synthetic "
                    "6-camera sequence or your own frames, write nuScenes JSON, pictures and timings. "
                    "Without --checkpoint the weights are UNTRAINED and the boxes meaningless.",
        epilog="Frames directory for --images: DIR/frames.json = {\"frames\": [{\"timestamp\": s, "
               "\"lidar2global\" or \"ego2global\": 4x4, \"images\": {camera name: path relative to DIR or null}, "
               "\"sample_token\": optional}, ...]} (see the module docstring of export.demo). "
               "For the full side-by-side speed benchmark run sparse4d-fps.")
    model = p.add_mutually_exclusive_group()
    model.add_argument("--checkpoint", metavar="PATH", help="official Sparse4Dv3 .pth (or state dict / .npz) to export")
    model.add_argument("--model-dir", metavar="DIR", help="an already exported model (sparse4d-export); nothing is exported")
    p.add_argument("--cache-dir", metavar="DIR",
                   help="where the exported model is kept and reused when its manifest matches "
                        "(default ~/.cache/sparse4d-edge/models/<hash of config, weights and export code>)")
    p.add_argument("--out", default=DEFAULT_OUT, metavar="DIR", help=f"output directory (default ./{DEFAULT_OUT})")
    p.add_argument("--rig", metavar="RIG.json", help="camera rig (runtime.rig schema); default: the nuScenes-like rig")
    p.add_argument("--images", metavar="DIR", help="your own frames: DIR/frames.json (needs --rig); default: synthetic")
    p.add_argument("--frames", type=_positive_int, metavar="N",
                   help=f"number of frames (synthetic default {DEFAULT_FRAMES}; with --images: the first N)")
    p.add_argument("--seed", type=int, default=0, metavar="N", help="seed of the synthetic scene (default 0)")
    p.add_argument("--weights-seed", type=int, default=0, metavar="N", help="seed of the untrained weights (default 0)")
    p.add_argument("--image-size", type=parse_size, metavar="HxW",
                   help="network input size of the default rig (default 256x704; a --rig or --model-dir sets its own)")
    p.add_argument("--threads", type=_positive_int, metavar="N", help="onnxruntime intra-op threads (default: its choice)")
    p.add_argument("--tracking", choices=("paper", "official"), default="paper",
                   help="paper: Algorithm 1, compact ids (default); official: the released code's ids, 300 outputs")
    p.add_argument("--draw-threshold", type=float, default=0.2, metavar="S",
                   help="draw the detections with a track id and class score >= S (default 0.2, the tracking "
                        "file's threshold; paper mode returns only those >= 0.25)")
    p.add_argument("--video", action="store_true", help="also write OUT/demo.mp4")
    p.add_argument("--save-inputs", action="store_true",
                   help="also write the synthetic frames as OUT/inputs (the --images layout), to replay them")
    return p


def say(message: str) -> None:
    print(message, flush=True)


# --- the model: cache key, manifest match, export ------------------------------------------

def default_cache_root() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "sparse4d-edge" / "models"


def export_code_digest() -> str:
    """sha256 over the export package's sources (not this file): a code change invalidates the cache."""
    h = hashlib.sha256()
    here = Path(__file__).resolve().parent
    for path in sorted(here.glob("*.py")):
        if path.name != Path(__file__).name:
            h.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()


@dataclass
class ModelSpec:
    """What an exported model must be: config (Sparse4DConfig.to_dict()) and weights origin."""

    config: dict
    weights: dict          # {"random_init": True, "seed": s} or {"sha256": hex, "path": p}
    code: str

    @property
    def key(self) -> str:
        w = {k: v for k, v in self.weights.items() if k != "path"}
        blob = json.dumps({"config": self.config, "weights": w, "deformable": DEFORMABLE, "opset": OPSET,
                           "code": self.code}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    def origin(self) -> dict:
        """The manifest's "checkpoint" entry for this spec."""
        return {**self.weights, "exported_by": PROG, "export_code_sha256": self.code}


def manifest_mismatch(model_dir: Path, spec: ModelSpec) -> str | None:
    """None if model_dir holds the model of `spec`, else why not (one phrase)."""
    path = model_dir / "manifest.json"
    if not path.is_file():
        return "no manifest.json"
    try:
        m = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        return f"manifest.json unreadable ({exc.__class__.__name__})"
    if m.get("format") != "sparse4d-edge-model":
        return "manifest.json of another format"
    if m.get("config") != json.loads(json.dumps(spec.config)):
        return "another model configuration"
    if m.get("deformable") != DEFORMABLE or m.get("opset") != OPSET:
        return "another deformable mode or opset"
    ck = m.get("checkpoint") or {}
    if ck.get("export_code_sha256") != spec.code:
        return "exported by other export code"
    if spec.weights.get("random_init"):
        if not ck.get("random_init") or ck.get("seed") != spec.weights["seed"]:
            return "other weights"
    elif ck.get("sha256") != spec.weights["sha256"]:
        return "another checkpoint"
    for name, g in (m.get("graphs") or {}).items():
        f = model_dir / str(g.get("file"))
        if not f.is_file() or sha256_of(f) != g.get("sha256"):
            return f"{name} graph missing or changed"
        if g.get("external_data") and not (model_dir / g["external_data"]).is_file():
            return f"{name} weights file missing"
    if set(m.get("graphs") or {}) != {"encoder", "head_first", "head_temporal"}:
        return "graphs missing from manifest.json"
    return None


@contextlib.contextmanager
def _quiet_exporter():
    """Silence the exporter's own chatter (torchvision-missing notices, deprecation warnings)."""
    log = logging.getLogger("torch.onnx")
    level = log.level
    log.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            warnings.simplefilter("ignore", DeprecationWarning)
            yield
    finally:
        log.setLevel(level)


def export_into(model_dir: Path, spec: ModelSpec, checkpoint: str | None) -> None:
    """Export the model of `spec` into model_dir, atomically (a sibling temp dir, then a rename)."""
    import torch

    from . import load_checkpoint
    from .config import Sparse4DConfig
    from .model import build_model
    from .onnx_export import export_model
    from .weights import deterministic_state_dict

    t0 = time.perf_counter()
    model = build_model(Sparse4DConfig.from_dict(spec.config))
    if checkpoint:
        say(f"[export] loading checkpoint {checkpoint}")
        report = load_checkpoint(model, checkpoint)
        for problem in report.problems():
            say(f"[export] warning: {problem}")
    else:
        load_checkpoint(model, deterministic_state_dict(model, spec.weights["seed"]))
    torch.set_num_threads(max(1, os.cpu_count() or 1))
    model_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{model_dir.name}.tmp-", dir=model_dir.parent))
    os.chmod(tmp, 0o755)                      # mkdtemp's 0700 would follow the rename
    try:
        with _quiet_exporter():
            export_model(model, tmp, deformable=DEFORMABLE, opset=OPSET, checkpoint=spec.origin(), progress=say)
        if model_dir.exists():
            shutil.rmtree(model_dir)
        os.replace(tmp, model_dir)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    say(f"[export] model ready in {model_dir} ({time.perf_counter() - t0:.0f} s)")


def model_spec(num_cams: int, image_size: tuple[int, int], checkpoint: str | None = None,
               weights_seed: int = 0) -> ModelSpec:
    """The spec of the official R50 config at image_size with num_cams, from a checkpoint or untrained."""
    from .config import Sparse4DConfig

    cfg = Sparse4DConfig(image_size=tuple(image_size), num_cams=num_cams)
    if checkpoint:
        weights = {"sha256": sha256_of(checkpoint), "path": os.path.abspath(checkpoint)}
    else:
        weights = {"random_init": True, "seed": weights_seed}
    return ModelSpec(config=json.loads(json.dumps(cfg.to_dict())), weights=weights, code=export_code_digest())


def ensure_model(args, num_cams: int, image_size: tuple[int, int]) -> Path:
    """The cached model directory for (config, weights): reused if its manifest matches, else exported."""
    if args.checkpoint:
        say(f"[model] hashing checkpoint {args.checkpoint} ...")
    spec = model_spec(num_cams, image_size, args.checkpoint, args.weights_seed)
    cfg_size = spec.config["image_size"]
    model_dir = Path(args.cache_dir).expanduser() if args.cache_dir else default_cache_root() / spec.key
    why = manifest_mismatch(model_dir, spec)
    if why is None:
        say(f"[cache] reusing the exported model in {model_dir}")
        return model_dir
    if model_dir.exists():
        extra = sorted(p.name for p in model_dir.iterdir() if p.name not in MODEL_DIR_FILES)
        if not model_dir.is_dir() or extra:
            raise DemoError(f"--cache-dir: {model_dir} is not a model directory this demo may replace "
                            f"(it holds {', '.join(extra[:3]) or 'a file'}); choose another --cache-dir")
        say(f"[cache] {model_dir} holds a different model ({why}): exporting again")
    say(f"[export] exporting {'the checkpoint' if args.checkpoint else 'untrained weights'} at "
        f"{cfg_size[0]}x{cfg_size[1]}, {num_cams} cameras into {model_dir} "
        f"(once; about 1-3 min at 256x704 on 2 cores)")
    export_into(model_dir, spec, args.checkpoint)
    return model_dir


# --- inputs: the rig and the frames ----------------------------------------------------------

@dataclass
class InputFrame:
    """One capture: images are read lazily (user frames) or held (synthetic)."""

    token: str
    timestamp: float
    lidar2global: np.ndarray
    ego2global: np.ndarray
    image_paths: list[str | None] | None = None
    images: list | None = None
    gt_boxes: np.ndarray | None = None       # [M, 10] lidar frame (synthetic only)
    gt_labels: np.ndarray | None = None

    def load_images(self, rig) -> list:
        if self.images is not None:
            return self.images
        import cv2

        out = []
        for cam, path in zip(rig.cameras, self.image_paths):
            if path is None:
                out.append(None)
                continue
            img = cv2.imread(path, cv2.IMREAD_COLOR)
            if img is None:
                raise DemoError(f"{self.token}: cannot read image {path} of {cam.name}")
            if tuple(img.shape[:2]) != tuple(cam.image_size):
                raise DemoError(f"{self.token}: {path} is {img.shape[0]}x{img.shape[1]} (HxW), expected "
                                f"{cam.image_size[0]}x{cam.image_size[1]} ({cam.name}.image_size in the rig)")
            out.append(img)
        return out


def load_rig(path: str):
    from runtime.rig import Rig

    if not os.path.isfile(path):
        raise DemoError(f"--rig: no such file {path!r}")
    try:
        return Rig.from_json(path)
    except ValueError as exc:                 # json.JSONDecodeError is a ValueError
        raise DemoError(f"--rig {path}: {_first_line(exc)}") from None


def read_frames_dir(directory: str, rig, limit: int | None) -> list[InputFrame]:
    """Validate DIR/frames.json against the rig (layout in the module docstring); images not read yet."""
    from runtime.rig import check_rigid, rigid_inverse

    root = Path(directory)
    if not root.is_dir():
        raise DemoError(f"--images: no such directory {directory!r}")
    index = root / "frames.json"
    if not index.is_file():
        raise DemoError(f"--images: {directory} has no frames.json (see sparse4d-demo --help for the layout)")
    try:
        doc = json.loads(index.read_text())
    except ValueError as exc:
        raise DemoError(f"{index}: not valid JSON ({_first_line(exc)})") from None
    where = str(index)
    if not isinstance(doc, dict):
        raise DemoError(f"{where}: expected an object with key \"frames\", got {type(doc).__name__}")
    unknown = set(doc) - {"frames", "format", "version"}
    if unknown:
        raise DemoError(f"{where}: unknown key(s) {sorted(unknown)}, expected frames (and optionally format, version)")
    if doc.get("format", FRAMES_FORMAT) != FRAMES_FORMAT or doc.get("version", FRAMES_VERSION) != FRAMES_VERSION:
        raise DemoError(f"{where}: expected format {FRAMES_FORMAT!r} version {FRAMES_VERSION}, "
                        f"got {doc.get('format')!r} version {doc.get('version')!r}")
    frames = doc.get("frames")
    if not isinstance(frames, list) or not frames:
        raise DemoError(f"{where}: frames: expected a non-empty list, got {frames!r:.60}")
    names = rig.names
    lidar2ego = rig.lidar2ego
    out, tokens = [], set()
    for i, f in enumerate(frames[:limit] if limit else frames):
        at = f"{where}: frames[{i}]"
        if not isinstance(f, dict):
            raise DemoError(f"{at}: expected an object, got {type(f).__name__}")
        allowed = {"timestamp", "lidar2global", "ego2global", "images", "sample_token"}
        if set(f) - allowed:
            raise DemoError(f"{at}: unknown key(s) {sorted(set(f) - allowed)}, expected {sorted(allowed)}")
        t = f.get("timestamp")
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not np.isfinite(t):
            raise DemoError(f"{at}.timestamp: expected seconds (a finite number), got {t!r}")
        if out and not float(t) > out[-1].timestamp:
            raise DemoError(f"{at}.timestamp: expected > frames[{i - 1}].timestamp = {out[-1].timestamp!r}, got {t!r}")
        if ("lidar2global" in f) == ("ego2global" in f):
            raise DemoError(f"{at}: expected exactly one of lidar2global, ego2global")
        try:
            if "lidar2global" in f:
                l2g = check_rigid(f"{at}.lidar2global", f["lidar2global"])
                e2g = l2g @ rigid_inverse(lidar2ego)
            else:
                e2g = check_rigid(f"{at}.ego2global", f["ego2global"])
                l2g = e2g @ lidar2ego
        except ValueError as exc:
            raise DemoError(_first_line(exc)) from None
        images = f.get("images")
        if not isinstance(images, dict):
            raise DemoError(f"{at}.images: expected an object camera name -> path, got {images!r:.60}")
        missing, extra = [n for n in names if n not in images], sorted(set(images) - set(names))
        if missing or extra:
            raise DemoError(f"{at}.images: expected the rig's cameras {names}"
                            + (f", missing {missing}" if missing else "") + (f", unknown {extra}" if extra else ""))
        paths = []
        for name in names:
            rel = images[name]
            if rel is None:
                paths.append(None)
                continue
            if not isinstance(rel, str) or not rel:
                raise DemoError(f"{at}.images.{name}: expected a path relative to {directory} or null, got {rel!r}")
            p = root / rel
            if not p.is_file():
                raise DemoError(f"{at}.images.{name}: no such file {str(p)!r}")
            paths.append(str(p))
        if all(p is None for p in paths):
            raise DemoError(f"{at}.images: every camera is null")
        token = f.get("sample_token", f"frame-{i:03d}")
        if not isinstance(token, str) or not token or token in tokens:
            raise DemoError(f"{at}.sample_token: expected a unique non-empty string, got {token!r}")
        tokens.add(token)
        out.append(InputFrame(token, float(t), l2g, e2g, image_paths=paths))
    return out


def save_frame_images(directory, index: int, names, images) -> dict:
    """Write one capture as DIR/NNN/<camera>.jpg; returns its "images" entry of frames.json."""
    import cv2

    root = Path(directory)
    (root / f"{index:03d}").mkdir(parents=True, exist_ok=True)
    entry = {}
    for name, img in zip(names, images):
        rel = f"{index:03d}/{name}.jpg"
        if img is None:
            entry[name] = None
        elif cv2.imwrite(str(root / rel), img, [cv2.IMWRITE_JPEG_QUALITY, 95]):
            entry[name] = rel
        else:
            raise DemoError(f"could not write {root / rel}")
    return entry


def write_frames_json(directory, frames: list[InputFrame], images: list[dict]) -> Path:
    """DIR/frames.json (the --images layout) for frames and their "images" entries."""
    entries = [{"timestamp": fr.timestamp, "lidar2global": fr.lidar2global.tolist(), "images": im,
                "sample_token": fr.token} for fr, im in zip(frames, images)]
    path = Path(directory) / "frames.json"
    path.write_text(json.dumps({"format": FRAMES_FORMAT, "version": FRAMES_VERSION, "frames": entries}, indent=1) + "\n")
    return path


def synthetic_frames(rig, num_frames: int, seed: int) -> list[InputFrame]:
    from runtime.sim.world import synthetic_sequence

    seq = synthetic_sequence(rig, num_frames, dt=DT, seed=seed)
    return [InputFrame(f"synthetic-{i:03d}", f.timestamp, f.lidar2global, f.ego2global, images=f.images,
                       gt_boxes=f.boxes_lidar, gt_labels=f.labels) for i, f in enumerate(seq)]


# --- timing --------------------------------------------------------------------------------

class TimedEngine:
    """Delegates to an engine (runtime.Engine or export.TorchEngine) and records each call's seconds."""

    def __init__(self, engine):
        self._engine = engine
        self.calls: list[tuple[str, float]] = []

    def __getattr__(self, name):
        return getattr(self._engine, name)

    def _timed(self, name, *args):
        t0 = time.perf_counter()
        out = getattr(self._engine, name)(*args)
        self.calls.append((name, time.perf_counter() - t0))
        return out

    def encode(self, img):
        return self._timed("encode", img)

    def head_first(self, *args):
        return self._timed("head_first", *args)

    def head_temporal(self, *args):
        return self._timed("head_temporal", *args)


class TimedCall:
    """Wraps a callable (the Session's Preprocessor) and records each call's seconds."""

    def __init__(self, fn):
        self._fn = fn
        self.seconds: list[float] = []

    def __getattr__(self, name):
        return getattr(self._fn, name)

    def __call__(self, *args):
        t0 = time.perf_counter()
        out = self._fn(*args)
        self.seconds.append(time.perf_counter() - t0)
        return out


STAGES = (("preprocess", "preprocess (resize, crop, normalise)"), ("encoder", "encoder (ResNet-50 + FPN)"),
          ("head_first", "head, first frame"), ("head_temporal", "head, temporal"),
          ("host", "host work (bank, decode, checks)"), ("step", "Session.step total"))


def timing_table(per_frame: list[dict]) -> tuple[str, dict]:
    """The printed table and {stage: {"median_ms", "n"}} from per-frame stage seconds."""
    stats = {}
    for key, _ in STAGES:
        values = [f[key] for f in per_frame if key in f]
        if values:
            stats[key] = {"median_ms": 1000.0 * statistics.median(values), "n": len(values)}
    lines = [f"  {'stage':<38}{'median ms':>10}{'frames':>8}"]
    for key, label in STAGES:
        if key in stats:
            lines.append(f"  {label:<38}{stats[key]['median_ms']:>10.1f}{stats[key]['n']:>8}")
    step = stats["step"]["median_ms"]
    stats["fps"] = 1000.0 / step if step > 0 else float("inf")
    lines.append(f"  {'FPS (1 / median step)':<38}{stats['fps']:>10.2f}")
    return "\n".join(lines), stats


# --- the run ---------------------------------------------------------------------------------

def write_png(path: Path, picture: np.ndarray, caption: str, warn: bool) -> Path:
    """picture with a caption bar below it (red when warn), written as PNG."""
    import cv2

    bar = np.full((40, picture.shape[1], 3), (40, 40, 200) if warn else (40, 40, 40), np.uint8)
    cv2.putText(bar, caption, (10, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (255, 255, 255), 2, cv2.LINE_AA)
    if not cv2.imwrite(str(path), np.concatenate([picture, bar], axis=0)):
        raise DemoError(f"--out: could not write {path}")
    return path


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}" + ("" if n == 1 else "s")


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else exc.__class__.__name__


def untrained_notice(untrained: bool, seed, checkpoint: str | None) -> str:
    if untrained:
        return (f"NOTE: the weights are UNTRAINED (deterministic random init, seed {seed}): the boxes are "
                "meaningless. Pass --checkpoint PATH (an official Sparse4Dv3 .pth) for real detections.")
    return f"NOTE: trained weights from {checkpoint or 'a checkpoint'}."


def _check_args(args) -> None:
    """Cheap checks before anything slow runs."""
    if args.images and not args.rig:
        raise DemoError("--images: needs --rig RIG.json (the calibration of those cameras)")
    if args.rig and not os.path.isfile(args.rig):
        raise DemoError(f"--rig: no such file {args.rig!r}")
    if args.images and not os.path.isdir(args.images):
        raise DemoError(f"--images: no such directory {args.images!r}")
    if args.checkpoint and not os.path.isfile(args.checkpoint):
        raise DemoError(f"--checkpoint: no such file {args.checkpoint!r}")
    if args.model_dir and not (Path(args.model_dir) / "manifest.json").is_file():
        raise DemoError(f"--model-dir: no manifest.json in {args.model_dir!r} (export one with sparse4d-export)")
    if args.model_dir and args.cache_dir:
        raise DemoError("--cache-dir: not used with --model-dir (nothing is exported)")
    if not 0.0 <= args.draw_threshold <= 1.0:
        raise DemoError(f"--draw-threshold: expected a score in [0, 1], got {args.draw_threshold}")


def run(args) -> int:
    _check_args(args)
    from runtime.engine import Engine
    from runtime.nuscenes_io import Sample, write_detection_json, write_tracking_json
    from runtime.rig import nuscenes_default_rig
    from runtime.session import Frame, Session
    from runtime.visualize import render_frame, write_video

    t_start = time.perf_counter()
    manifest = None
    if args.model_dir:
        manifest = json.loads((Path(args.model_dir) / "manifest.json").read_text())
        origin = manifest.get("checkpoint") or {}
        untrained, weights_seed, checkpoint = bool(origin.get("random_init")), origin.get("seed"), origin.get("path")
    else:
        untrained, weights_seed, checkpoint = not args.checkpoint, args.weights_seed, args.checkpoint

    # 1. the rig
    if args.rig:
        rig = load_rig(args.rig)
        if args.image_size and tuple(args.image_size) != tuple(rig.input_size):
            raise DemoError(f"--image-size: {args.image_size[0]}x{args.image_size[1]} differs from the rig's "
                            f"input_size {rig.input_size[0]}x{rig.input_size[1]}; edit the rig or drop --image-size")
        rig_what = f"{args.rig}"
    else:
        size = args.image_size or (tuple(manifest["image_size"]) if manifest else (256, 704))
        rig = nuscenes_default_rig(input_size=tuple(size))
        rig_what = "the nuScenes-like default rig"
    if manifest and (tuple(manifest["image_size"]) != tuple(rig.input_size) or manifest["num_cams"] != len(rig.cameras)):
        raise DemoError(f"--model-dir: the model takes {manifest['num_cams']} cameras at "
                        f"{manifest['image_size'][0]}x{manifest['image_size'][1]}, the rig has {len(rig.cameras)} "
                        f"cameras at {rig.input_size[0]}x{rig.input_size[1]}")
    source = "your frames in " + args.images if args.images else "a synthetic sequence"
    say(f"{PROG}: Sparse4Dv3 on {source}, {rig_what}: {len(rig.cameras)} cameras, "
        f"network input {rig.input_size[0]}x{rig.input_size[1]}, tracking {args.tracking}")
    say(untrained_notice(untrained, weights_seed, checkpoint))

    # 2. the frames (validated before the slow export)
    t0 = time.perf_counter()
    if args.images:
        frames = read_frames_dir(args.images, rig, args.frames)
        say(f"[data] {_count(len(frames), 'frame')} listed in {Path(args.images) / 'frames.json'}")
    else:
        frames = synthetic_frames(rig, args.frames or DEFAULT_FRAMES, args.seed)
        say(f"[data] synthetic sequence: {_count(len(frames), 'frame')}, dt {DT} s, seed {args.seed}, "
            f"{len(frames[0].gt_boxes)} objects, rendered in {time.perf_counter() - t0:.1f} s")
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DemoError(f"--out: cannot create {args.out!r} ({exc.strerror or exc})") from None

    # 3. the model
    model_dir = Path(args.model_dir) if args.model_dir else ensure_model(args, len(rig.cameras), rig.input_size)
    try:
        engine = TimedEngine(Engine(model_dir, threads=args.threads))
    except (FileNotFoundError, ValueError) as exc:
        raise DemoError(f"model {model_dir}: {_first_line(exc)}") from None
    session = Session(engine, rig=rig, tracking=args.tracking)
    session.preprocess = TimedCall(session.preprocess)
    say(f"[engine] onnxruntime on {model_dir} (threads: {args.threads or 'default'})")

    # 4. the run
    source_l2i = rig.source_lidar2img()
    samples, per_frame, pngs, saved = {}, [], [], []
    save_inputs = args.save_inputs and not args.images
    for i, fr in enumerate(frames):
        images = fr.load_images(rig)
        n_calls = len(engine.calls)
        t0 = time.perf_counter()
        result = session.step(Frame(images=images, timestamp=fr.timestamp, lidar2global=fr.lidar2global))
        step = time.perf_counter() - t0
        times = {"step": step, "preprocess": session.preprocess.seconds[-1]}
        for name, sec in engine.calls[n_calls:]:
            times["encoder" if name == "encode" else name] = sec
        times["host"] = step - sum(v for k, v in times.items() if k != "step")
        per_frame.append(times)
        samples[fr.token] = Sample(results=result, lidar2ego=rig.lidar2ego, ego2global=fr.ego2global)

        keep = (result.track_ids >= 0) & (result.cls_scores >= args.draw_threshold)
        picture = render_frame(images, source_l2i, result.boxes[keep], track_ids=result.track_ids[keep],
                               labels=result.labels[keep], names=rig.names)
        caption = f"{fr.token}  predictions, colour = track id" + ("  |  UNTRAINED WEIGHTS: boxes are meaningless"
                                                                   if untrained else "")
        pngs.append(write_png(out / f"frame_{i:03d}.png", picture, caption, warn=untrained))
        if i == 0 and fr.gt_boxes is not None:
            picture = render_frame(images, source_l2i, fr.gt_boxes, track_ids=np.arange(len(fr.gt_boxes)),
                                   names=rig.names)
            write_png(out / "frame_000_gt.png", picture, f"{fr.token}  GROUND TRUTH of the synthetic renderer, "
                                                         "colour = object index", warn=False)
        tracks = len(set(result.track_ids[result.track_ids >= 0].tolist()))
        say(f"[run] frame {i + 1}/{len(frames)} {fr.token}: {_count(len(result), 'detection')}, {tracks} with a track id, "
            f"{int(keep.sum())} drawn, step {1000 * step:.0f} ms")
        if save_inputs:
            saved.append(save_frame_images(out / "inputs", i, rig.names, images))
        fr.images = None          # the pictures are written; free the frame's images

    # 5. the files
    write_tracking_json(out / "results_nusc_tracking.json", samples)
    write_detection_json(out / "results_nusc_detection.json", samples)
    rig.to_json(out / "rig.json")
    written = ["results_nusc_tracking.json", "results_nusc_detection.json", "rig.json",
               f"frame_000.png .. frame_{len(frames) - 1:03d}.png"]
    if frames[0].gt_boxes is not None:
        written.append("frame_000_gt.png (ground truth of frame 0)")
    if args.video:
        gaps = np.diff([fr.timestamp for fr in frames])
        write_video(pngs, out / "demo.mp4", fps=float(np.clip(1.0 / np.median(gaps), 0.5, 30.0)) if len(gaps) else 2.0)
        written.append("demo.mp4")
    if save_inputs:
        write_frames_json(out / "inputs", frames, saved)
        written.append("inputs/frames.json (+ JPEGs; replay with --rig OUT/rig.json --images OUT/inputs)")
    table, stats = timing_table(per_frame)
    summary = {"model_dir": str(model_dir), "untrained": untrained, "tracking": args.tracking,
               "frames": [fr.token for fr in frames], "input_size": list(rig.input_size),
               "threads": args.threads, "timing": stats,
               "per_frame_ms": [{k: 1000 * v for k, v in f.items()} for f in per_frame]}
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    written.append("summary.json")
    say(f"[write] {out}: " + ", ".join(written))

    say(f"\ntiming over {_count(len(frames), 'frame')} (onnxruntime CPU, threads {args.threads or 'default'}, "
        f"{rig.input_size[0]}x{rig.input_size[1]}, {len(rig.cameras)} cameras):")
    say(table)
    say("For the full side-by-side benchmark (backends, deformable modes, threads) run: sparse4d-fps")
    say(f"[done] in {time.perf_counter() - t_start:.1f} s")
    say(untrained_notice(untrained, weights_seed, checkpoint))
    return 0


def main(argv=None) -> int:
    try:
        args = build_parser().parse_args(argv)
        return run(args)
    except SystemExit as exc:                 # --help
        return exc.code if isinstance(exc.code, int) else 0
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    except DemoError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # noqa: BLE001 - one line for the user, non-zero exit
        print(f"{PROG}: error: {exc.__class__.__name__}: {_first_line(exc)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
