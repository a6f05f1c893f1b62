"""Backend "auto", tuned on this machine: each graph's backend and precision timed here, on the model's own
shapes, and a reduced mode taken only where it agrees with fp32.

    from runtime.tune import tune, tuning_for
    t = tune(model_dir, frames, rig, "6 frames of DIR")   # -> Tuning: what was timed, checked and chosen
    Engine(model_dir, mode=AUTO)                      # tunes on first use (tuning_for), then the cache

How a model is tuned (`tune`):

1. The candidates this CPU runs: the encoder on onnxruntime fp32 or int8, or OpenVINO fp32, bf16 or int8;
   the heads fp32 on onnxruntime or bf16 on OpenVINO. int8 needs the folder's int8 encoder
   (sparse4d-export --precision int8), bf16 a CPU with AMX or AVX-512 BF16, OpenVINO its package. With
   no bf16 or int8 candidate there is nothing to tune (TuneError).
2. fp32 runs the frames in a runtime.Session, which records every graph's inputs and fp32's detections.
3. Each graph's candidates are timed on those inputs, interleaved round by round (the median of
   `repeats` runs, after one warm-up run), so a mix that no named mode offers is found: e.g. an int8
   encoder on onnxruntime with bf16 heads on OpenVINO.
4. The mixes, fastest first by their estimated temporal frame (the encoder's runs per frame plus the
   temporal head), are judged until one is accepted; fp32 is accepted as it is. A mix at most
   MIN_SPEEDUP faster than fp32 is not worth its error. The judge:
   - a labelled record of that mode, where the manifest has one (benchmarks/precision.py --record:
     sparse4d-eval's mAP and AMOTA losses against fp32 on a labelled split, within
     runtime.backends.ACCURACY_BOUNDS), decides;
   - else the mix runs the same frames, and its detections must agree with fp32's: `agreement`, the
     nuScenes detection mAP of its detections against fp32's own confident ones taken as ground
     truth, at least AGREEMENT_BOUND. Where fp32 detects nothing confidently on the frames, there is
     nothing to agree on, and the mix is refused.

The result (a Tuning) is cached as JSON per model (the SHA-256 of its manifest.json), CPU model, ISA
class, thread count and runtime versions, under $SPARSE4D_TUNE_CACHE (default
$SPARSE4D_CACHE_DIR/tuning, i.e. ~/.cache/sparse4d-edge/tuning). A file that cannot be read or is
another key's is ignored with one warning and rewritten. The manifest's own records are not changed.
"""

from __future__ import annotations

import json
import os
import re
import statistics
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from runtime.backends import (
    HEAD_GRAPHS,
    GraphPlan,
    Mode,
    bf16_cpu,
    openvino_available,
    plan_graphs,
    recorded_mode,
    within_bounds,
)
from runtime.cpuinfo import cpu_info
from runtime.environment import cache_dir, package_versions
from runtime.errors import Sparse4DError
from runtime.jsonio import write_json
from runtime.manifest import manifest_path, read_manifest, sha256_of
from runtime.protocols import StrPath
from runtime.rig import Rig
from runtime.session import Frame

TUNE_FORMAT = "sparse4d-edge/tuning"
TUNE_VERSION = 1
TUNE_ENV = "SPARSE4D_TUNE"  # "0": Engine(mode=AUTO) never tunes (the manifest's records alone decide)
TUNE_CACHE_ENV = "SPARSE4D_TUNE_CACHE"  # the folder of the cached results
# A reduced mode's detection mAP against fp32's confident detections (1.0: the same detections). On the
# shipped default's 12-frame val scene, the modes whose labelled losses are within ACCURACY_BOUNDS agree
# at 0.99 or more, and its bf16 heads, whose labelled AMOTA loss is outside them, at 0.87 to 0.88
# (docs/performance.md, "auto on your own export"); the bound sits between.
AGREEMENT_BOUND = 0.95
AGREEMENT_DISTANCES_M = (0.5, 1.0, 2.0, 4.0)  # the nuScenes detection metric's centre-distance thresholds
CONFIDENT_SCORE = 0.25  # fp32's detections at or above this score are the ground truth (Algorithm 1's T)
MIN_SPEEDUP = 1.03  # a mix must be estimated this much faster than fp32 to be judged at all
DEFAULT_FRAMES = 12  # temporal drift shows over a dozen frames (six hid the bf16 heads' loss above)
DEFAULT_REPEATS = 5

# The encoder's candidates: name -> (backend, precision). The heads' are "fp32" (onnxruntime) and "bf16" (OpenVINO).
ENCODERS = {
    "ort-fp32": ("onnxruntime", "fp32"),
    "ov-fp32": ("openvino", "fp32"),
    "ov-bf16": ("openvino", "bf16"),
    "ort-int8": ("onnxruntime", "int8"),
    "ov-int8": ("openvino", "int8"),
}
HEADS = ("fp32", "bf16")
FP32 = Mode("onnxruntime", "fp32", "fp32")


class TuneError(Sparse4DError, ValueError):
    """Nothing to tune, or frames to tune on that cannot be used (one line saying why)."""


def mode_name(mode: Mode) -> str:
    """ "ort-int8+bf16heads" for Mode("onnxruntime", "int8", "bf16"); the MODES names where they exist."""
    enc = next(n for n, bp in ENCODERS.items() if bp == (mode.backend, mode.precision))
    return enc if mode.head_precision == "fp32" else f"{enc}+{mode.head_precision}heads"


# -------------------------------------------------------------------------------------------- candidates


def candidates(manifest: dict, cpu_class: str) -> tuple[list[str], list[str], dict[str, str]]:
    """(encoder candidates, head precisions, skipped candidate -> why) that this machine runs."""
    have_ov = openvino_available()
    bf16 = have_ov and bf16_cpu()
    int8 = recorded_mode(manifest, "encoder") == "int8"
    standard = not manifest["graphs"]["encoder"]["uses_custom_op"]
    no_bf16 = f"this CPU ({cpu_class}) has no native bf16 (AMX or AVX-512 BF16)"
    no_ov = 'openvino is not installed (pip install "sparse4d-edge[openvino]")'
    encoders, skipped = [], {}
    for name, (backend, precision) in ENCODERS.items():
        if backend == "openvino" and not have_ov:
            skipped[name] = no_ov
        elif backend == "openvino" and not standard:
            skipped[name] = "this encoder uses the custom op, which OpenVINO runs only in the heads"
        elif precision == "int8" and not int8:
            skipped[name] = "the folder has no int8 encoder (sparse4d-export --precision int8)"
        elif precision == "bf16" and not bf16:
            skipped[name] = no_bf16
        else:
            encoders.append(name)
    heads = ["fp32"]
    if bf16:
        heads.append("bf16")
    else:
        skipped["bf16 heads"] = no_ov if not have_ov else no_bf16
    return encoders, heads, skipped


def has_reduced(encoders: list[str], heads: list[str]) -> bool:
    """True when candidates() left a bf16 or int8 candidate: something to tune."""
    return any(ENCODERS[e][1] != "fp32" for e in encoders) or heads != ["fp32"]


def labelled_record(manifest: dict, mode: Mode, cpu_class: str) -> dict | None:
    """The manifest's labelled accuracy record of `mode` ({"map_loss", "amota_loss", "source", ...}), or None.

    A measured candidate (precision.encoder.measured, runtime.backends) of the same backend, precision
    and heads, of this CPU class where there is one, else of another (a mode's arithmetic is the same on
    every class: int8 with 7-bit weights, bf16); or, for an int8 encoder with fp32 heads, the int8
    export's own recorded metrics (precision.encoder.metrics)."""
    entry = (manifest.get("precision") or {}).get("encoder") or {}
    same = [
        c
        for c in (entry.get("measured") or {}).values()
        if isinstance(c, dict) and (c.get("backend"), c.get("precision"), c.get("heads", "fp32")) == tuple(mode)
    ]
    same.sort(key=lambda c: c.get("isa_class") != cpu_class)
    if same:
        return same[0]
    metrics = entry.get("metrics")
    if (
        mode.precision == "int8"
        and mode.head_precision == "fp32"
        and entry.get("mode") == "int8"
        and isinstance(metrics, dict)
    ):
        return {**metrics, "source": metrics.get("source", "the int8 export's recorded metrics")}
    return None


# --------------------------------------------------------------------------------------------- agreement


def _average_precision(gt: list[np.ndarray], preds: list[tuple[float, int, np.ndarray]], threshold: float) -> float:
    """nuScenes' AP of one class at one distance: gt [frame] -> [G, 2] centres; preds (score, frame,
    centre [2]), matched highest score first to the nearest untaken ground truth of its frame."""
    npos = sum(len(g) for g in gt)
    taken = [np.zeros(len(g), bool) for g in gt]
    hits = np.zeros(len(preds))
    for i, (_, f, xy) in enumerate(sorted(preds, key=lambda p: -p[0])):
        if len(gt[f]) == 0:
            continue
        dist = np.where(taken[f], np.inf, np.linalg.norm(gt[f] - xy, axis=1))
        j = int(np.argmin(dist))
        if dist[j] < threshold:
            taken[f][j], hits[i] = True, 1.0
    if not len(preds):
        return 0.0
    tp = np.cumsum(hits)
    precision, recall = tp / np.arange(1, len(preds) + 1), tp / npos
    recall, first = np.unique(recall, return_index=True)  # precision at a recall: where it is first reached
    curve = np.interp(np.linspace(0, 1, 101), recall, precision[first], right=0)
    # the metric's rule: precision above 0.1 for recall above 0.1, rescaled to [0, 1]
    return float(np.mean(np.maximum(curve[11:] - 0.1, 0.0)) / 0.9)


def agreement(reference: Sequence, candidate: Sequence, confident: float = CONFIDENT_SCORE) -> float | None:
    """The detection mAP of `candidate`'s detections against `reference`'s confident ones as ground truth.

    reference, candidate: runtime.Results of the same frames (boxes [N, 10], scores [N], labels [N]).
    Per class that the reference detects with score >= confident, the nuScenes AP over the centre
    distances AGREEMENT_DISTANCES_M in the ground plane; their mean. 1.0 when the candidate finds every
    confident reference box, ranked above its other boxes; None when the reference has none."""
    if len(reference) != len(candidate):
        raise ValueError(f"candidate: expected {len(reference)} frames (the reference's), got {len(candidate)}")
    classes = sorted({int(k) for r in reference for k in np.asarray(r.labels)[np.asarray(r.scores) >= confident]})
    if not classes:
        return None
    aps = []
    for k in classes:
        gt = [
            np.asarray(r.boxes)[(np.asarray(r.labels) == k) & (np.asarray(r.scores) >= confident), :2]
            for r in reference
        ]
        preds = [
            (float(s), f, np.asarray(b[:2], np.float64))
            for f, c in enumerate(candidate)
            for b, s, lab in zip(np.asarray(c.boxes), np.asarray(c.scores), np.asarray(c.labels))
            if int(lab) == k
        ]
        aps += [_average_precision(gt, preds, d) for d in AGREEMENT_DISTANCES_M]
    return min(1.0, float(np.mean(aps)))  # 1.0, not 1.0000000000000004


# ------------------------------------------------------------------------------------------------ result


@dataclass
class Tuning:
    """One tuning result (the cache file's content).

    key: what it holds for (model_sha256, cpu_model, isa_class, threads, versions); measured_at: UTC
    ISO time; frames: what the frames were; encoder_ms: candidate -> median ms of one encoder run;
    encoder_runs: encoder runs per frame; heads_ms: "fp32" | "bf16" -> {graph: median ms};
    skipped: candidate -> why it was not timed; checks: the judged mixes, in order ({"mode",
    "frame_ms", "accepted", "by", ...}); choice: the chosen mode's name; frame_ms: {"fp32", "chosen"}
    estimated temporal frames (encoder and temporal head); tune_s: seconds the tuning took.
    """

    key: dict
    measured_at: str
    frames: str
    encoder_ms: dict[str, float]
    encoder_runs: float
    heads_ms: dict[str, dict[str, float]]
    skipped: dict[str, str]
    checks: list[dict]
    choice: str
    mode: Mode
    frame_ms: dict[str, float]
    tune_s: float = 0.0
    path: Path | None = field(default=None, compare=False)

    def note(self) -> str:
        """What was measured and when, for Engine.describe()."""
        k = self.key
        chosen = next((c for c in self.checks if c["mode"] == self.choice and c.get("accepted")), None)
        why = f"; {chosen['why']}" if chosen else ""
        return (
            f"auto: tuned {self.measured_at} on {k['cpu_model']} ({k['isa_class']}), "
            f"{k['threads'] or 'default'} thread(s), {self.frames}: {self.choice}, frame "
            f"{self.frame_ms['chosen']:.1f} ms against fp32's {self.frame_ms['fp32']:.1f} ms{why}"
        )

    def plan(self, manifest: dict) -> dict[str, GraphPlan]:
        """graph -> GraphPlan of the chosen mode, the encoder's note saying what was measured."""
        plans = plan_graphs(manifest, self.mode.backend, self.mode.precision, self.mode.head_precision)
        return {
            g: replace(p, note="; ".join(n for n in (self.note(), p.note) if n)) if g == "encoder" else p
            for g, p in plans.items()
        }

    def to_dict(self) -> dict:
        return {
            "format": TUNE_FORMAT,
            "version": TUNE_VERSION,
            "key": self.key,
            "measured_at": self.measured_at,
            "frames": self.frames,
            "encoder_ms": self.encoder_ms,
            "encoder_runs": self.encoder_runs,
            "heads_ms": self.heads_ms,
            "skipped": self.skipped,
            "checks": self.checks,
            "choice": self.choice,
            "mode": list(self.mode),
            "frame_ms": self.frame_ms,
            "tune_s": self.tune_s,
        }

    @classmethod
    def from_dict(cls, d: dict, path: Path | None = None) -> Tuning:
        """ValueError naming the first field that is missing or wrong."""
        if not isinstance(d, dict) or d.get("format") != TUNE_FORMAT or d.get("version") != TUNE_VERSION:
            raise ValueError(f"format: expected {TUNE_FORMAT!r} version {TUNE_VERSION}")
        kinds: dict[str, type | tuple[type, ...]] = {
            "key": dict, "measured_at": str, "frames": str, "encoder_ms": dict, "encoder_runs": (int, float),
            "heads_ms": dict, "skipped": dict, "checks": list, "choice": str, "mode": list, "frame_ms": dict,
        }  # fmt: skip
        for name, kind in kinds.items():
            if not isinstance(d.get(name), kind):
                raise ValueError(f"{name}: missing or not a {getattr(kind, '__name__', 'number')}")
        mode = d["mode"]
        if len(mode) != 3 or (mode[0], mode[1]) not in ENCODERS.values() or mode[2] not in HEADS:
            raise ValueError(f"mode: expected [backend, precision, heads] of a candidate, got {mode!r}")
        if mode_name(Mode(*mode)) != d["choice"]:
            raise ValueError(f"choice: {d['choice']!r} is not the mode {mode!r}")
        for name in ("fp32", "chosen"):
            if not isinstance(d["frame_ms"].get(name), (int, float)):
                raise ValueError(f"frame_ms.{name}: missing or not a number")
        return cls(
            key=d["key"],
            measured_at=d["measured_at"],
            frames=d["frames"],
            encoder_ms=d["encoder_ms"],
            encoder_runs=float(d["encoder_runs"]),
            heads_ms=d["heads_ms"],
            skipped=d["skipped"],
            checks=d["checks"],
            choice=d["choice"],
            mode=Mode(*mode),
            frame_ms=d["frame_ms"],
            tune_s=float(d.get("tune_s") or 0.0),
            path=path,
        )


# ------------------------------------------------------------------------------------------------- cache


def cache_root() -> Path:
    """$SPARSE4D_TUNE_CACHE, default <runtime.environment.cache_dir()>/tuning."""
    env = os.environ.get(TUNE_CACHE_ENV)
    return Path(env).expanduser() if env else cache_dir() / "tuning"


def tuning_key(model_dir: StrPath, threads: int | None, cpu: dict[str, Any] | None = None) -> dict[str, Any]:
    """What a tuning result holds for: this model, CPU, thread count and the runtimes' versions."""
    cpu = cpu or cpu_info()
    versions = package_versions(openvino=openvino_available())
    return {
        "model_sha256": sha256_of(manifest_path(Path(model_dir))),
        "cpu_model": str(cpu.get("model") or "unknown CPU"),
        "isa_class": str(cpu["isa_class"]),
        "threads": threads,
        "versions": {k: versions.get(k) for k in ("onnxruntime", "openvino")},
    }


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "-", text).strip("-")[:40] or "x"


def cache_file(key: dict) -> Path:
    """The cache file of a key: <cache_root>/<model sha256[:16]>-<cpu model>-<class>-t<threads>.json."""
    threads = key["threads"] or "default"
    name = f"{key['model_sha256'][:16]}-{_slug(key['cpu_model'])}-{_slug(key['isa_class'])}-t{threads}.json"
    return cache_root() / name


def read_cached(key: dict) -> Tuning | None:
    """The cached Tuning of `key`, or None: none there, or (with one warning) a file that cannot be read,
    is not a tuning result, or holds another key's (it is then rewritten by the next tuning)."""
    path = cache_file(key)
    if not path.is_file():
        return None
    try:
        tuning = Tuning.from_dict(json.loads(path.read_text()), path)
        if tuning.key != key:
            diff = sorted(k for k in set(key) | set(tuning.key) if key.get(k) != tuning.key.get(k))
            raise ValueError(f"it was tuned for another {', '.join(diff)}")
    except (OSError, UnicodeDecodeError, ValueError) as exc:  # json.JSONDecodeError is a ValueError
        warnings.warn(f"ignoring the tuning cache {path} ({exc}); tuning again", RuntimeWarning, stacklevel=3)
        return None
    return tuning


def write_cached(tuning: Tuning) -> Path:
    """Write a Tuning to its cache file (atomically) -> the path."""
    path = cache_file(tuning.key)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json(path, tuning.to_dict())
    tuning.path = path
    return path


# ------------------------------------------------------------------------------------------------ frames


def synthetic_frames(manifest: dict[str, Any], num_frames: int = DEFAULT_FRAMES) -> tuple[list[Frame], Rig, str]:
    """(runtime.Frames, rig, what) to tune a model on without the user's data: the val scene of its
    synthetic training data when its manifest records one, else runtime.sim's street on the
    nuScenes-like rig. TuneError when the street cannot serve the model (it has 6 cameras)."""
    from runtime.default_model import training_record
    from runtime.rig import nuscenes_default_rig
    from runtime.sim.dataset import validation_rig, validation_scene, validation_sequence
    from runtime.sim.world import synthetic_sequence

    size = (int(manifest["image_size"][0]), int(manifest["image_size"][1]))
    record = training_record(manifest)
    scene = validation_scene(record) if record else None
    if scene is not None and record is not None:
        rig = validation_rig(record, size)
        seq = validation_sequence(rig, num_frames, scene)
        what = f"{len(seq)} frames of its synthetic val scene {scene[2]}"
    else:
        rig = nuscenes_default_rig(input_size=size)
        if len(rig.cameras) != int(manifest["num_cams"]):
            raise TuneError(
                f"the synthetic street has {len(rig.cameras)} cameras, the model takes {manifest['num_cams']}: "
                "tune it on your own frames (sparse4d-tune --frames DIR, --dataset or --bag)"
            )
        seq = synthetic_sequence(rig, num_frames, dt=0.5, seed=0)
        what = f"{len(seq)} synthetic street frames"
    return [f.to_frame() for f in seq], rig, what


# ------------------------------------------------------------------------------------------------ tuning


class _Recording:
    """A graph session that keeps the inputs of its first run and counts its runs."""

    def __init__(self, session: Any) -> None:
        self.session, self.runs = session, 0
        self.feeds: dict[str, np.ndarray] | None = None

    def run(self, names: list[str] | None, feeds: dict[str, np.ndarray]) -> Any:
        if self.feeds is None:
            self.feeds = {k: np.array(v, copy=True) for k, v in feeds.items()}
        self.runs += 1
        return self.session.run(names, feeds)


def _run_frames(engine, rig, frames) -> list:
    from runtime.session import Session

    session = Session(engine, rig=rig)
    return [session.step(f) for f in frames]


def _median_ms(samples: list[float]) -> float:
    return round(1000.0 * statistics.median(samples), 3)


def tune(
    model_dir: StrPath,
    frames: Sequence[Frame],
    rig: Rig | None = None,
    what: str = "the given frames",
    threads: int | None = None,
    repeats: int = DEFAULT_REPEATS,
    progress: Callable[[str], None] | None = None,
    cpu: dict[str, Any] | None = None,
    judge: bool = True,
) -> Tuning:
    """Tune a model folder on `frames` (runtime.Frames; rig: their runtime.Rig, or None when each frame
    carries lidar2img) with `threads` -> the Tuning (not cached: write_cached does that).

    judge=False takes the fastest mix without judging its accuracy: for benchmarking exports with
    untrained weights, on which fp32 detects nothing to agree on (sparse4d-fps's auto contender);
    never for a model that is deployed.

    TuneError when no bf16 or int8 candidate runs here, or the frames give no temporal frame."""
    from runtime.engine import Engine, open_graph, session_options

    say = progress or (lambda _msg: None)
    t_start = time.perf_counter()
    model_dir = Path(model_dir)
    manifest = read_manifest(model_dir)
    cpu = cpu or cpu_info()
    cpu_class = str(cpu["isa_class"])
    encoders, heads, skipped = candidates(manifest, cpu_class)
    if not has_reduced(encoders, heads):
        why = "; ".join(f"{k}: {v}" for k, v in skipped.items())
        raise TuneError(f"no bf16 or int8 mode runs on this machine ({cpu_class}): {why}")
    if len(frames) < 2:
        raise TuneError(f"frames: expected at least 2 frames (a first and a temporal one), got {len(frames)}")
    if not isinstance(repeats, int) or repeats < 1:
        raise ValueError(f"repeats: expected a positive int, got {repeats!r}")

    say(f"[tune] fp32 on {what}: the reference detections and each graph's inputs")
    base = Engine(model_dir, threads=threads, mode=FP32)
    recording = {g: _Recording(s) for g, s in base.sessions.items()}
    reference = _run_frames(base.with_graphs(base.plan, recording), rig, frames)
    if recording["head_temporal"].feeds is None:
        raise TuneError(f"frames: {what} gave no temporal frame (frames closer in time, in order, are needed)")
    encoder_runs = recording["encoder"].runs / len(frames)

    # every candidate graph, opened once: (graph, name) -> (plan, session)
    so = session_options(manifest, threads)
    opened: dict[tuple[str, str], tuple[GraphPlan, Any]] = {}
    for name in encoders:
        backend, precision = ENCODERS[name]
        if name == "ort-fp32":
            opened["encoder", name] = (base.plan["encoder"], base.sessions["encoder"])
            continue
        plan = plan_graphs(manifest, backend, precision, "fp32")["encoder"]
        say(f"[tune] opening the encoder as {name}")
        opened["encoder", name] = (plan, open_graph(model_dir, "encoder", plan, so, None, threads))
    for h in heads:
        for graph in HEAD_GRAPHS:
            if h == "fp32":
                opened[graph, h] = (base.plan[graph], base.sessions[graph])
                continue
            plan = plan_graphs(manifest, "onnxruntime", "fp32", h)[graph]
            say(f"[tune] opening {graph} as {h} (openvino)")
            opened[graph, h] = (plan, open_graph(model_dir, graph, plan, so, None, threads))

    say(f"[tune] timing {len(opened)} graph candidates, {repeats} interleaved rounds")
    samples: dict[tuple[str, str], list[float]] = {k: [] for k in opened}
    for (graph, _), (_, session) in opened.items():
        session.run(None, recording[graph].feeds)  # warm-up: first-run allocations, OpenVINO's first inference
    for _ in range(repeats):
        for (graph, name), (_, session) in opened.items():
            t = time.perf_counter()
            session.run(None, recording[graph].feeds)
            samples[graph, name].append(time.perf_counter() - t)
    encoder_ms = {name: _median_ms(samples["encoder", name]) for name in encoders}
    heads_ms = {h: {g: _median_ms(samples[g, h]) for g in HEAD_GRAPHS} for h in heads}

    def frame_ms(enc: str, h: str) -> float:
        return round(encoder_ms[enc] * encoder_runs + heads_ms[h]["head_temporal"], 3)

    fp32_ms = frame_ms("ort-fp32", "fp32")
    mixes = sorted(
        ((frame_ms(e, h), Mode(*ENCODERS[e], h)) for e in encoders for h in heads), key=lambda m: (m[0], m[1] != FP32)
    )
    checks: list[dict] = []
    choice, chosen_ms = FP32, fp32_ms
    for est, mode in mixes:
        name = mode_name(mode)
        if mode == FP32:
            break
        check: dict = {"mode": name, "frame_ms": est, "speedup": round(fp32_ms / est, 3)}
        if est * MIN_SPEEDUP > fp32_ms:
            checks.append({**check, "accepted": False, "by": "speed", "why": f"within {MIN_SPEEDUP:g}x of fp32"})
            continue
        label = labelled_record(manifest, mode, cpu_class)
        if not judge:
            check.update(accepted=True, by="speed only", why="accuracy not judged (judge=False)")
        elif label is not None:
            ok = within_bounds({"metrics": label})
            losses = ", ".join(
                f"{what} loss {label[k]:.4f}" if isinstance(label.get(k), (int, float)) else f"no {what} loss"
                for k, what in (("map_loss", "mAP"), ("amota_loss", "AMOTA"))
            )
            check.update(accepted=ok, by="labelled", map_loss=label.get("map_loss"), amota_loss=label.get("amota_loss"))
            check["why"] = f"{'within' if ok else 'outside'} the bounds by its labelled record ({losses})"
        else:
            say(f"[tune] {name}: {len(frames)} frames against fp32's detections")
            enc = next(n for n, bp in ENCODERS.items() if bp == (mode.backend, mode.precision))
            graphs = {
                "encoder": opened["encoder", enc],
                **{g: opened[g, str(mode.head_precision)] for g in HEAD_GRAPHS},
            }
            engine = base.with_graphs({g: p for g, (p, _) in graphs.items()}, {g: s for g, (_, s) in graphs.items()})
            score = agreement(reference, _run_frames(engine, rig, frames))
            ok = score is not None and score >= AGREEMENT_BOUND
            check.update(accepted=ok, by="agreement", agreement=None if score is None else round(score, 4))
            check["why"] = (
                "fp32 has no confident detection on these frames to agree on"
                if score is None
                else f"agreement {score:.3f} with fp32's detections ({'>=' if ok else '<'} {AGREEMENT_BOUND})"
            )
        checks.append(check)
        say(f"[tune] {name}: {est:.1f} ms, {'accepted' if check['accepted'] else 'refused'}: {check['why']}")
        if check["accepted"]:
            choice, chosen_ms = mode, est
            break
    return Tuning(
        key=tuning_key(model_dir, threads, cpu),
        measured_at=datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        frames=what,
        encoder_ms=encoder_ms,
        encoder_runs=encoder_runs,
        heads_ms=heads_ms,
        skipped=skipped,
        checks=checks,
        choice=mode_name(choice),
        mode=choice,
        frame_ms={"fp32": fp32_ms, "chosen": chosen_ms},
        tune_s=round(time.perf_counter() - t_start, 2),
    )


def tuning_for(
    model_dir: StrPath, manifest: dict[str, Any], threads: int | None, enabled: bool | None = None
) -> Tuning | None:
    """The Tuning backend "auto" runs for this model, CPU and thread count: the cached one, or (first
    use) one tuned now on synthetic frames and cached, with one line on stderr. None where tuning is
    off (enabled=False, or None with SPARSE4D_TUNE=0), nothing can be tuned here, or the synthetic
    frames cannot serve the model: "auto" then follows the manifest's records (runtime.backends)."""
    if enabled is False or (enabled is None and os.environ.get(TUNE_ENV, "1").strip() == "0"):
        return None
    cpu = cpu_info()
    encoders, heads, _ = candidates(manifest, str(cpu["isa_class"]))
    if not has_reduced(encoders, heads):
        return None  # nothing to tune on this machine
    key = tuning_key(model_dir, threads, cpu)
    cached = read_cached(key)
    if cached is not None:
        return cached
    try:
        frames, rig, what = synthetic_frames(manifest)
    except TuneError:
        return None
    path = cache_file(key)
    print(
        f"runtime.Engine: backend auto: tuning {model_dir} for this CPU ({key['isa_class']}, "
        f"{threads or 'default'} threads) on {what}, once; the result goes to {path}",
        file=sys.stderr,
    )
    tuning = tune(model_dir, frames, rig, what, threads=threads, cpu=cpu)
    try:
        write_cached(tuning)
    except OSError as exc:  # a read-only home, a full disk: this Engine runs the result, the next one tunes again
        warnings.warn(f"could not write the tuning cache {path} ({exc}); not cached", RuntimeWarning, stacklevel=3)
    return tuning
