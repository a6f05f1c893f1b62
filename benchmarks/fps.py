"""sparse4d-fps: frames per second of the whole Sparse4Dv3 pipeline, stage by stage.

    sparse4d-fps [--threads N] [--frames N] [--warmup N] [--reset-every N] [--image-size HxW]
                 [--contenders torch,ort-custom,ort-gridsample] [--cache-dir DIR] [--model DIR|default]
                 [--json OUT] [--plot OUT.png] [--dfa [--dfa-iters N] [--dfa-anchors N] ...]
    python benchmarks/fps.py ...          (the same, from a checkout)

Defaults: the official R50 config at 6 x 256x704, deterministic untrained weights (seed
0), the nuScenes-like default rig with 1600x900 uint8 BGR source images. The images come
from `runtime.sim.world` (a rendered street) when it is there, else random noise. With
the anchors spread like nuScenes, the share of key points that land inside the images,
and so the deformable aggregation's work, is that of a real frame.

Contenders, all in this one process, same thread count (torch.set_num_threads and the
onnxruntime intra-op pool):

* torch:          `export.TorchEngine`, the reference pipeline in torch eager with the
                  registered torch op `sparse4d::deformable_aggregation`;
* ort-custom:     `runtime.Engine` on the export with the C++ custom op;
* ort-gridsample: `runtime.Engine` on the pure-ONNX export (GridSample), no library;
* ort-fused:      the custom-op export with onnxruntime's fused com.microsoft.MultiHeadAttention
                  in its heads (`sparse4d-export --attention fused`; not in the default list);
* auto:           `runtime.Engine(mode=AUTO)`, tuned on this machine (runtime.tune; not in the
                  default list). On the untrained R50 export its int8 twin is tuned on the benchmark's
                  frames and the fastest mix runs unjudged (untrained weights detect nothing to agree
                  on); with --model, the Engine tunes and judges as it does for a user. Targets: R50
                  15x torch on AVX-512 (BF16/VNNI), 20x on AMX, 8x on AVX2; --model, 1.3x ort-custom.

Each contender runs in a `runtime.Session`, and `Session.step` itself is what is timed:
the Session's engine, preprocessor and instance bank are wrapped in thin proxies that
clock each call and pass everything else through (runtime/ is not modified). Stages:

* preprocess:    resize, crop and normalise the 6 source images (the Session's Preprocessor);
* encoder:       ResNet-50 + FPN;
* head first:    the first-frame head (no temporal instances);
* head temporal: the temporal head (600 cached instances);
* host:          `InstanceBank.get` + `InstanceBank.commit` (projection of the cache,
                 Algorithm 1, top-k caching, decoding);
* glue:          the rest of `Session.step` (validation, poses, projection matrices, the
                 ego/global box transforms of the Result);
* frame:         `Session.step` end to end.

After a warm-up (each contender alone: load, then --warmup frames, with the memory read
around it), the timed frames are interleaved frame by frame, the order of the contenders
rotating from frame to frame. Every --reset-every frames all Sessions are reset, so
that frame runs the first-frame head: the same frames are first frames for everyone.
Frames per second are those of temporal frames (the steady state).

With --model DIR (a sparse4d-export folder; `default` is the shipped model,
runtime.default_model_dir()) the runtime contenders run that folder, trained weights
included, and the config and input size are its manifest's. The torch contender runs the
same config with deterministic weights (the folder holds no torch weights; speed does not
depend on the values). ort-gridsample and ort-fused need their own export and are not offered there. One
more target applies: >= 5 FPS end to end on the temporal frames (issue 9's for the default).
Only the torch contender and the exports import torch. On a runtime-only install (`pip install .`)
the defaults are the torch-free ones: with no --model and no --contenders, the shipped default
(`--model default`) with ort-custom alone, and with --model but no --contenders, ort-custom alone;
each skip is said in one line. Contenders named in --contenders that need torch end in one line
that names the export extra.

Speedups are the median over frames of the paired ratio t_other / t_ort-custom. Targets:
temporal head ort-custom vs torch >= 3x, whole frame ort-custom vs torch >= 1.5x, host
work <= 5% of the ort-custom frame.

Exports come from the export cache (export.cache) under --cache-dir (default
~/.cache/sparse4d-edge/models/<key>, shared with sparse4d-demo; the key hashes the config,
the seed, the deformable mode, the exporter versions and the export/ sources). The stage
times are the Session's own (runtime.Result.timings); nothing wraps the Session.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # `python benchmarks/fps.py` from a checkout: use the checkout
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np

from benchmarks import (
    CpuMeter,
    Target,
    contender_list,
    contention_note,
    environment,
    max_rss_mb,
    ms,
    rss_mb,
    speedup,
    summarize,
    table,
    times,
)
from runtime.apps import UsageError, add_version_argument, missing_extra, model_folder, parse_size
from runtime.apps.cli import run_cli
from runtime.backends import AUTO as AUTO_MODE
from runtime.backends import MODES, recorded_mode
from runtime.manifest import read_manifest

CONTENDERS = ("torch", "ort-custom", "ort-gridsample")
OURS = "ort-custom"
EXPORT_OF = {"ort-custom": "custom", "ort-gridsample": "gridsample", "ort-fused": "fused"}
# Export variant -> (deformable, attention) of its ModelSpec.
VARIANTS = {"custom": ("custom", "plain"), "gridsample": ("gridsample", "plain"), "fused": ("custom", "fused")}
# The custom-op export with onnxruntime's fused com.microsoft.MultiHeadAttention in its heads (not in the default list).
FUSED_CONTENDERS = ("ort-fused",)
# Backend/precision contenders (issue 11; not in the default list): the custom-op export with its encoder on
# another backend or precision, and its heads in bf16 on OpenVINO for the "+bf16heads" ones (runtime.backends);
# the int8 ones run the export's calibrated twin (export.precision).
PRECISION_CONTENDERS = {name: mode for name, mode in MODES.items() if name != "ort-fp32"}  # ort-fp32 is ort-custom
EXPORT_OF.update({n: "custom" for n in PRECISION_CONTENDERS})
# Contenders that need an export of their own (not the custom-op folder): not offered with --model.
OWN_EXPORT = tuple(n for n, variant in EXPORT_OF.items() if variant != "custom")
# "auto": runtime.Engine(mode=AUTO) as a user runs it (tuned on this machine, runtime.tune). On the untrained
# export (no --model) fp32 detects nothing to agree on, so the benchmark takes the fastest tuned mix of the int8 twin
# without judging it; with --model, the Engine tunes (or reads its cache) and judges as it does for a user.
AUTO = "auto"
EXPORT_OF[AUTO] = "custom"
ALL_CONTENDERS = CONTENDERS + FUSED_CONTENDERS + tuple(PRECISION_CONTENDERS) + (AUTO,)
# What the mode auto picks for R50 must reach against the official code (torch), per CPU class (issue 31).
AUTO_VS_TORCH_TARGET = {"AMX": 20.0, "AVX-512+BF16/VNNI": 15.0, "AVX-512": 15.0, "AVX2+VNNI": 8.0, "AVX2": 8.0}
AUTO_VS_FP32_TARGET = 1.3  # --model default: auto's temporal frame against its fp32 one
MODEL_CONTENDERS = ("torch", "ort-custom")  # the default list with --model
# The per-frame stages (seconds), in report order; "frame" is Session.step end to end.
STAGES = ("preprocess", "encoder", "head_first", "head_temporal", "host", "glue", "frame")
# The report's rows, in order: the stages with the frame split into first and temporal frames.
STAGE_LABELS = {
    "preprocess": "preprocess (1600x900 uint8 -> input)",
    "encoder": "encoder (backbone + FPN)",
    "head_first": "head, first frame",
    "head_temporal": "head, temporal",
    "host": "host (bank get + commit)",
    "glue": "Session glue",
    "frame_first": "frame, first (end to end)",
    "frame_temporal": "frame, temporal (end to end)",
}
TEMPORAL_HEAD_TARGET = 3.0
REDUCED_FRAME_TARGET = 3.0  # a backend/precision contender's temporal frame vs ort-custom (issue 11)
MODEL_FPS_TARGET = 5.0  # --model: frames per second of the ort-custom temporal frame
FRAME_TARGET = 1.5
HOST_SHARE_TARGET = 0.05
SOURCE_SIZE = (900, 1600)


def parse_contenders(text: str) -> tuple[str, ...]:
    return contender_list(text, ALL_CONTENDERS)


def build_parser() -> argparse.ArgumentParser:
    from benchmarks import dfa

    p = argparse.ArgumentParser(
        prog="sparse4d-fps",
        description="Frames per second of Sparse4Dv3, stage by stage: torch eager, onnxruntime with the C++ "
        "custom op and onnxruntime with the pure-ONNX GridSample fallback, interleaved in one process.",
    )
    p.add_argument(
        "--threads",
        type=int,
        default=None,
        metavar="N",
        help="intra-op threads of torch and onnxruntime, the same for every contender (default: all logical CPUs)",
    )
    p.add_argument("--frames", type=int, default=8, metavar="N", help="timed frames per contender (default 8)")
    p.add_argument(
        "--warmup",
        type=int,
        default=2,
        metavar="N",
        help="warm-up frames per contender, untimed (default 2: a first and a temporal frame)",
    )
    p.add_argument(
        "--reset-every",
        type=int,
        default=4,
        metavar="N",
        help="reset the Sessions every N timed frames; those frames run the first-frame head (default 4)",
    )
    p.add_argument(
        "--image-size",
        type=parse_size,
        default=None,
        metavar="HxW",
        help="network input size (default 256x704; with --model, the model's); sources stay 1600x900",
    )
    p.add_argument(
        "--contenders",
        type=parse_contenders,
        default=None,
        metavar="LIST",
        help=f"comma list from {','.join(ALL_CONTENDERS)} (default {','.join(CONTENDERS)}; "
        f"with --model, {','.join(MODEL_CONTENDERS)})",
    )
    p.add_argument(
        "--model",
        metavar="DIR|default",
        help="time this model folder (sparse4d-export's) instead of the official config with untrained weights; "
        "'default' is the shipped trained model",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the untrained weights and the scene (default 0)")
    p.add_argument(
        "--cache-dir",
        metavar="DIR",
        help="root of the export cache (export.cache): each export in DIR/<key>, made again when stale "
        "(default ~/.cache/sparse4d-edge/models, shared with sparse4d-demo)",
    )
    p.add_argument("--json", metavar="OUT", help="write the results as JSON")
    p.add_argument("--plot", metavar="OUT.png", help="draw the stage breakdown (OpenCV)")
    p.add_argument("--dfa", action="store_true", help="also run the DeformableAggregation micro-benchmark")
    p.add_argument(
        "--roofline",
        action="store_true",
        help="also measure this CPU's attainable GEMM rate per precision (benchmarks.roofline) and report each "
        "contender's encoder as a share of its precision's",
    )
    dfa.add_arguments(p, prefix="dfa-")
    add_version_argument(p)
    return p


# ------------------------------------------------------------------------------ stages


def frame_stages(result) -> dict[str, float]:
    """{stage: seconds} of one Session.step from its runtime.Result.timings: the Session's own
    stages, "glue" (the rest of step: input checks, poses, boxes in other frames) and "frame"
    (all of step)."""
    t = result.timings
    stages = {k: t[k] for k in ("preprocess", "encoder", "head_first", "head_temporal", "host") if k in t}
    stages["glue"] = max(0.0, t["step"] - sum(stages.values()))
    stages["frame"] = t["step"]
    return stages


# ---------------------------------------------------------------------------- exports


def ensure_exports(cfg, seed: int, variants, cache_root: Path, progress=print) -> dict:
    """{variant: {"dir", "cached", "key", ...}}: the export cache's model of (cfg, seed, variant)
    for each deformable variant, reused or exported now. Exports run in a child process, so that
    the exporter's memory stays out of this process's RSS readings."""
    from export.cache import ModelSpec, ensure_model_in_subprocess

    out = {}
    for variant in variants:
        deformable, attention = VARIANTS[variant]
        spec = ModelSpec.untrained(cfg, seed=seed, deformable=deformable, attention=attention)
        t0 = time.perf_counter()
        model_dir, exported = ensure_model_in_subprocess(
            spec, cache_root / spec.key, exported_by="sparse4d-fps", progress=progress
        )
        out[variant] = {"dir": str(model_dir), "cached": not exported, "key": spec.key}
        if exported:
            out[variant]["export_process_s"] = time.perf_counter() - t0
    return out


# ----------------------------------------------------------------------------- frames


def make_frames(rig, num_frames: int, seed: int, progress=print):
    """num_frames runtime.Frames 0.5 s apart: runtime.sim.world's street when the module is
    there, else random-noise images at the rig's source sizes on a straight drive."""
    from runtime import Frame

    t0 = time.perf_counter()
    try:
        from runtime.sim.world import synthetic_sequence

        have_world = True
    except ImportError:
        have_world = False
    if have_world:
        frames = [f.to_frame() for f in synthetic_sequence(rig, num_frames=num_frames, dt=0.5, seed=seed)]
        source = "runtime.sim.world"
    else:
        rng = np.random.default_rng(seed)
        frames = []
        for i in range(num_frames):
            pose = np.eye(4)
            pose[0, 3] = 2.5 * i
            images = [rng.integers(0, 256, (*cam.image_size, 3), dtype=np.uint8) for cam in rig.cameras]
            frames.append(Frame(images=images, timestamp=1.53e9 + 0.5 * i, lidar2global=pose))
        source = "random-noise"
    progress(f"[frames] {num_frames} frames from {source} in {time.perf_counter() - t0:.1f} s")
    return frames, source


# -------------------------------------------------------------------------------- run


def model_config(model: str):
    """(model folder, its manifest, its Sparse4DConfig) of --model DIR|default; UsageError when it is no
    model folder. Reads no torch."""
    from export.config import Sparse4DConfig
    from runtime.errors import InputError

    model_dir = model_folder(model)  # UsageError (a ValueError) for `default` in an install without one
    try:
        manifest = read_manifest(model_dir)
    except (InputError, OSError, ValueError) as exc:
        raise UsageError(f"--model: {exc}") from None
    if "config" not in manifest:
        raise UsageError(f"--model: {model_dir}/manifest.json records no model config")
    return model_dir, manifest, Sparse4DConfig.from_dict({**manifest["config"], "deformable_impl": "custom"})


def torch_free_defaults(model, contenders, progress=print):
    """(model, contenders) to run where torch is not installed and the defaults were asked for: the shipped
    default with ort-custom (no --model), ort-custom alone (--model); unchanged otherwise or with torch."""
    import importlib.util

    from runtime.default_model import default_model_dir

    if contenders is not None or importlib.util.find_spec("torch") is not None:
        return model, contenders
    skipped = "torch is not installed (pip install '.[export]')"
    if model is None:
        if default_model_dir() is None:
            return model, contenders  # nothing torch-free to time: import_torch says what is missing
        progress(
            f"[fps] {skipped}: timing the shipped default model (--model default) with {OURS} alone; the "
            f"{', '.join(n for n in CONTENDERS if n != OURS)} contenders and the untrained R50 exports need torch"
        )
        return "default", (OURS,)
    progress(f"[fps] {skipped}: the torch contender is skipped, {OURS} alone")
    return model, (OURS,)


def import_torch(what: str):
    """The torch module; without it, UsageError with the one line naming the export extra (exit 2)."""
    try:
        import torch
    except ModuleNotFoundError as exc:
        line = missing_extra(exc, "export", what)
        if line is None:
            raise
        raise UsageError(f"{line}; without torch, --model DIR|default --contenders ort-custom runs") from None
    return torch


def load_contender(name: str, cfg, seed: int, threads: int, exports: dict):
    """The engine of contender `name`."""
    if name == "torch":
        import export
        from export.weights import deterministic_state_dict

        model = export.build_model(cfg)
        export.load_checkpoint(model, deterministic_state_dict(model, seed))
        return export.TorchEngine(model, threads=threads)
    from runtime.engine import Engine

    if name in PRECISION_CONTENDERS:
        mode = PRECISION_CONTENDERS[name]
        model_dir = Path(exports["custom"]["dir"])
        if mode.precision == "int8" and recorded_mode(read_manifest(model_dir), "encoder") != "int8":
            from benchmarks.precision import int8_folder

            model_dir = int8_folder(model_dir, None, 8)  # the cache's fp32 export: its int8 twin next to it
        return Engine(model_dir, threads=threads, mode=mode)
    return Engine(exports[EXPORT_OF[name]]["dir"], threads=threads)


def auto_contender(exports: dict, threads: int, frames, rig, trained: bool, progress=print):
    """The engine of the auto contender (see AUTO): trained (--model) -> Engine(mode=AUTO); untrained ->
    the int8 twin of the export tuned here on the benchmark's frames, its fastest mix run unjudged."""
    from runtime.engine import Engine
    from runtime.tune import tune

    model_dir = Path(exports["custom"]["dir"])
    if trained:
        engine = Engine(model_dir, threads=threads, mode=AUTO_MODE)
        progress(f"[auto] {engine.describe()}")
        p = engine.plan
        exports[AUTO] = {"dir": str(model_dir), "mode": [p["encoder"].backend, p["encoder"].mode, p["head_first"].mode]}
        return engine
    if recorded_mode(read_manifest(model_dir), "encoder") != "int8":
        from benchmarks.precision import int8_folder

        model_dir = int8_folder(model_dir, None, 8)
    t = tune(model_dir, frames, rig, f"{len(frames)} benchmark frames", threads=threads, judge=False, progress=progress)
    progress(
        f"[auto] untrained weights, nothing to agree on: the fastest tuned mix, {t.choice} "
        f"({t.frame_ms['fp32'] / t.frame_ms['chosen']:.2f}x fp32's estimated frame), runs unjudged"
    )
    exports[AUTO] = {"dir": str(model_dir), "mode": list(t.mode), "tuning": t.to_dict()}
    return Engine(model_dir, threads=threads, mode=t.mode)


def _stage_samples(per_frame: list[dict]) -> dict[str, list[float]]:
    """The per-frame records -> samples of every reported stage, in frame order."""
    s: dict[str, list[float]] = {k: [] for k in (*STAGES, "frame_first", "frame_temporal", "host_share")}
    for r in per_frame:
        for k in ("preprocess", "encoder", "host", "glue", "frame"):
            s[k].append(r.get(k, 0.0))
        first = "head_first" in r
        s["head_first" if first else "head_temporal"].append(r["head_first" if first else "head_temporal"])
        s["frame_first" if first else "frame_temporal"].append(r["frame"])
        if not first:
            s["host_share"].append(r.get("host", 0.0) / r["frame"])
    return s


def _configure(model, contenders, image_size, seed: int, cache: Path, progress):
    """(model, contenders, cfg, exports) of the run: --model's folder and config, or the untrained
    official config and the exports it needs (UsageError for contenders the model cannot give)."""
    from export.config import Sparse4DConfig

    model, contenders = torch_free_defaults(model, contenders, progress)
    if model is not None:
        model_dir, manifest, cfg = model_config(model)
        if image_size is not None and tuple(image_size) != cfg.image_size:
            raise UsageError(
                f"--image-size: the model takes {cfg.image_size[0]}x{cfg.image_size[1]}, got "
                f"{image_size[0]}x{image_size[1]}"
            )
        contenders = MODEL_CONTENDERS if contenders is None else contenders
        own = [n for n in OWN_EXPORT if n in contenders]
        if own:
            raise UsageError(
                f"--contenders: {own[0]} needs its own export; with --model, choose from "
                + ",".join(n for n in ALL_CONTENDERS if n not in OWN_EXPORT)
            )
        int8 = [n for n in contenders if n in PRECISION_CONTENDERS and PRECISION_CONTENDERS[n][1] == "int8"]
        encoder_mode = recorded_mode(manifest, "encoder")
        if int8 and encoder_mode != "int8":
            raise UsageError(
                f"--contenders: {int8[0]} needs an int8 export (sparse4d-export --precision int8); the encoder "
                f"of --model {model_dir} is {encoder_mode}"
            )
        exports = {"custom": {"dir": str(model_dir), "cached": True, "key": "--model"}}
    else:
        cfg = Sparse4DConfig(
            image_size=tuple(image_size or (256, 704)), num_cams=6, deformable_impl="custom", strict_border=True
        )
        contenders = CONTENDERS if contenders is None else contenders
        import_torch("exporting the benchmark's untrained models")
        variants = list(dict.fromkeys(EXPORT_OF[n] for n in ALL_CONTENDERS if n in contenders and n in EXPORT_OF))
        exports = ensure_exports(cfg, seed, variants, cache, progress) if variants else {}
    return model, contenders, cfg, exports


def _load_and_warm_up(names, cfg, seed: int, threads: int, exports: dict, sequence, rig, warmup: int, frames: int,
                      trained: bool, progress):  # fmt: skip
    """name -> a warmed-up runtime.Session per contender, and name -> its memory readings."""
    from runtime import Session

    sessions, memory = {}, {}
    for name in names:
        before, peak_before = rss_mb(), max_rss_mb()
        t0 = time.perf_counter()
        if name == AUTO:
            engine = auto_contender(exports, threads, sequence[: warmup + frames], rig, trained, progress)
        else:
            engine = load_contender(name, cfg, seed, threads, exports)
        sessions[name] = Session(engine, rig=rig)
        loaded = rss_mb()
        progress(f"[warm-up] {name}: loaded in {time.perf_counter() - t0:.1f} s (+{loaded - before:.0f} MiB)")
        for i in range(warmup):
            t1 = time.perf_counter()
            st = frame_stages(sessions[name].step(sequence[i]))
            kind = "first-frame head" if "head_first" in st else "temporal head"
            progress(f"[warm-up] {name}: frame {i + 1}/{warmup} ({kind}) {time.perf_counter() - t1:.1f} s")
        sessions[name].reset()
        memory[name] = {
            "rss_before_mb": before,
            "rss_after_load_mb": loaded,
            "rss_after_warmup_mb": rss_mb(),
            "load_delta_mb": loaded - before,
            "warmup_delta_mb": rss_mb() - loaded,
            "rss_delta_mb": rss_mb() - before,
            "maxrss_before_mb": peak_before,
            "maxrss_after_warmup_mb": max_rss_mb(),
            "maxrss_delta_mb": max_rss_mb() - peak_before,
        }

    return sessions, memory


def _time_frames(names, sessions: dict, sequence, warmup: int, frames: int, reset_every: int, progress):
    """The timed frames, interleaved (the contenders' order rotating frame by frame) -> (name -> per-frame stage
    times, the CPU contention record)."""
    per_frame: dict[str, list[dict]] = {n: [] for n in names}
    progress(f"[timing] {frames} frames, contenders interleaved, reset every {reset_every}")
    meter = CpuMeter()
    for j in range(frames):
        frame = sequence[warmup + j]
        first = j % reset_every == 0
        order = names[j % len(names) :] + names[: j % len(names)]
        line = []
        for name in order:
            if first:
                sessions[name].reset()
            result = sessions[name].step(frame)
            st = frame_stages(result)
            if ("head_first" in st) != first:
                raise RuntimeError(
                    f"{name}: frame {j} ran the {'temporal' if first else 'first-frame'} head, "
                    f"expected the {'first-frame' if first else 'temporal'} one"
                )
            st["detections"] = len(result)
            per_frame[name].append(st)
            line.append(f"{name} {st['frame']:.2f} s")
        progress(f"[timing] frame {j + 1}/{frames} ({'first' if first else 'temporal'}): " + ", ".join(line))
    contention = meter.stop()

    return per_frame, contention


def _summaries(names, per_frame: dict, memory: dict) -> tuple[dict, dict, dict]:
    """(name -> stage summaries, FPS and memory; the speedups of ort-custom over each other contender; the
    backend/precision contenders' speedups)."""
    results = {}
    for name in names:
        s = _stage_samples(per_frame[name])
        frame_t = summarize(s["frame_temporal"])
        results[name] = {
            "stages": {k: summarize(v) for k, v in s.items() if k != "host_share"},
            "fps": 1e3 / frame_t["median_ms"] if frame_t["n"] else None,
            "fps_all_frames": len(s["frame"]) / sum(s["frame"]),
            "host_share": float(np.median(s["host_share"])) if s["host_share"] else None,
            "memory": memory[name],
            "per_frame": [
                {k: (round(v * 1e3, 4) if isinstance(v, float) else v) for k, v in r.items()} for r in per_frame[name]
            ],
        }
    speedups = {}
    modes = {}  # the backend/precision contenders against ort-custom (their frame) and torch (their temporal head)
    if OURS in names:
        samples = {n: _stage_samples(per_frame[n]) for n in names}
        ours = samples[OURS]
        for other in names:
            if other == OURS:
                continue
            theirs = samples[other]
            speedups[f"{OURS}_vs_{other}"] = {k: speedup(theirs[k], ours[k]) for k in ours if k != "host_share"}
            if other in PRECISION_CONTENDERS:
                modes[other] = {"frame_temporal_vs_ort": speedup(ours["frame_temporal"], theirs["frame_temporal"])}
                if "torch" in samples:
                    modes[other]["head_temporal_vs_torch"] = speedup(
                        samples["torch"]["head_temporal"], theirs["head_temporal"]
                    )
    return results, speedups, modes


def auto_targets(names, per_frame: dict, threads: int, trained: bool) -> list[Target]:
    """The auto contender's targets: against torch on the untrained R50 export, per CPU class
    (AUTO_VS_TORCH_TARGET), and against ort-custom with --model (AUTO_VS_FP32_TARGET)."""
    targets: list[Target] = []
    if AUTO in names and OURS in names:
        samples = {n: _stage_samples(per_frame[n]) for n in (AUTO, OURS, "torch") if n in names}
        cpu_class = environment(threads).get("isa_class") or ""
        if not trained and "torch" in samples and cpu_class in AUTO_VS_TORCH_TARGET:
            value = speedup(samples["torch"]["frame_temporal"], samples[AUTO]["frame_temporal"])["paired_median"]
            targets.append(Target(f"full frame (temporal), {AUTO} vs torch ({cpu_class})", value,
                                  AUTO_VS_TORCH_TARGET[cpu_class], ">="))  # fmt: skip
        if trained:
            value = speedup(samples[OURS]["frame_temporal"], samples[AUTO]["frame_temporal"])["paired_median"]
            targets.append(Target(f"full frame (temporal), {AUTO} vs {OURS} (fp32)", value, AUTO_VS_FP32_TARGET, ">="))
    return targets


def run(
    frames: int = 8,
    warmup: int = 2,
    reset_every: int = 4,
    image_size=None,
    contenders=None,
    threads: int | None = None,
    seed: int = 0,
    cache_dir=None,
    model=None,
    progress=print,
) -> dict:
    """The benchmark; returns the JSON-ready results. `model`: a model folder or "default" (see
    the module docstring); None times the official config with untrained weights. Torch is imported
    only for the torch contender and for exports (so `--model DIR --contenders ort-custom` needs none)."""
    from runtime.rig import nuscenes_default_rig

    for name, value, low in (("--frames", frames, 1), ("--warmup", warmup, 0), ("--reset-every", reset_every, 1)):
        if value < low:
            raise UsageError(f"{name}: expected >= {low}, got {value}")
    if threads is not None and threads < 1:
        raise UsageError(f"--threads: expected >= 1, got {threads}")
    threads = threads or os.cpu_count() or 1
    t_start = time.perf_counter()
    from export.cache import cache_root

    cache = Path(cache_dir).expanduser() if cache_dir else cache_root()
    model, contenders, cfg, exports = _configure(model, contenders, image_size, seed, cache, progress)
    names = [n for n in ALL_CONTENDERS if n in contenders]
    if "torch" in names:
        import_torch("the torch contender").set_num_threads(threads)

    rig = nuscenes_default_rig(input_size=cfg.image_size)
    sequence, source = make_frames(rig, warmup + frames, seed, progress)

    sessions, memory = _load_and_warm_up(
        names, cfg, seed, threads, exports, sequence, rig, warmup, frames, model is not None, progress
    )
    per_frame, contention = _time_frames(names, sessions, sequence, warmup, frames, reset_every, progress)
    results, speedups, modes = _summaries(names, per_frame, memory)
    targets = make_targets(names, speedups, results, model_fps=model is not None, modes=modes)
    targets += auto_targets(names, per_frame, threads, trained=model is not None)
    return {
        "benchmark": "fps",
        "environment": environment(threads),
        "config": {
            "model": cfg.to_dict(),
            "model_dir": exports["custom"]["dir"] if model is not None else None,
            "image_size": list(cfg.image_size),
            "num_cams": cfg.num_cams,
            "source_image_size": list(SOURCE_SIZE),
            "frames_source": source,
            "seed": seed,
            "frames": frames,
            "warmup": warmup,
            "reset_every": reset_every,
            "threads": threads,
            "contenders": names,
            "tracking": "paper",
            "cache_dir": str(cache),
        },
        "exports": exports,
        "contenders": results,
        "speedups": speedups,
        "mode_speedups": modes,
        "targets": [t.to_dict() for t in targets],
        "contention": contention,
        "peak_rss_mb": max_rss_mb(),
        "wall_s": time.perf_counter() - t_start,
    }


def make_targets(
    names, speedups: dict, results: dict, model_fps: bool = False, modes: dict | None = None
) -> list[Target]:
    vs_torch = speedups.get(f"{OURS}_vs_torch", {})
    share = results.get(OURS, {}).get("host_share")
    extra = (
        [
            Target(
                f"frames per second, {OURS}, temporal frames",
                results.get(OURS, {}).get("fps"),
                MODEL_FPS_TARGET,
                ">=",
                " FPS",
            )
        ]
        if model_fps
        else []
    )
    targets = extra + [
        Target(
            f"temporal head, {OURS} vs torch",
            vs_torch.get("head_temporal", {}).get("paired_median"),
            TEMPORAL_HEAD_TARGET,
            ">=",
        ),
        Target(
            f"full frame (temporal, end to end), {OURS} vs torch",
            vs_torch.get("frame_temporal", {}).get("paired_median"),
            FRAME_TARGET,
            ">=",
        ),
        Target(
            f"host work (bank get + commit) share of the {OURS} frame",
            None if share is None else 100 * share,
            100 * HOST_SHARE_TARGET,
            "<=",
            "%",
        ),
    ]
    for name, m in (modes or {}).items():  # the backend/precision contenders
        if not model_fps:  # the 3x frame target is the official R50 config's, not a --model folder's
            targets.append(
                Target(
                    f"full frame (temporal), {name} vs {OURS}",
                    m["frame_temporal_vs_ort"]["paired_median"],
                    REDUCED_FRAME_TARGET,
                    ">=",
                )
            )
        if "head_temporal_vs_torch" in m and PRECISION_CONTENDERS[name].head_precision != "fp32":
            targets.append(
                Target(
                    f"temporal head, {name} vs torch",
                    m["head_temporal_vs_torch"]["paired_median"],
                    TEMPORAL_HEAD_TARGET,
                    ">=",
                )
            )
    return targets


# ---------------------------------------------------------------------------- report


def roofline_shares(res: dict, progress=print) -> dict:
    """This CPU's GEMM roofline per precision (benchmarks.roofline.measure, after the contenders ran) and
    each contender's encoder rate (its graph's GFLOP / its median encoder time) as a share of it."""
    from benchmarks import roofline

    threads = res["config"]["threads"]
    progress(f"[roofline] GEMM 2048^3 per precision, {threads} thread(s)")
    roof = roofline.measure(threads)
    shares = {}
    for name, r in res["contenders"].items():
        export = res["exports"].get(EXPORT_OF.get(name, "custom")) or res["exports"].get("custom")
        median = r["stages"]["encoder"]["median_ms"]
        if not export or not median:
            continue
        if name == AUTO:
            precision = res["exports"].get(AUTO, {}).get("mode", [None, "fp32"])[1]
        else:
            precision = (PRECISION_CONTENDERS[name].precision if name in PRECISION_CONTENDERS else None) or "fp32"
        gflop = roofline.encoder_gflop(Path(export["dir"]) / "encoder.onnx")
        rate = gflop / (median / 1000)
        limit = roof.get(precision)
        shares[name] = {
            "precision": precision,
            "encoder_gflop": gflop,
            "gflops": rate,
            "share": rate / limit if limit else None,
        }
    return {"gflops": roof, "encoders": shares}


def report(res: dict) -> str:
    """The human-readable tables of `run`'s results."""
    env, cfg = res["environment"], res["config"]
    names = cfg["contenders"]
    h, w = cfg["image_size"]
    lines = [
        f"Sparse4Dv3 {cfg['model']['name']}, {cfg['num_cams']} x {h}x{w} from {SOURCE_SIZE[1]}x{SOURCE_SIZE[0]} "
        f"uint8 ({cfg['frames_source']}), "
        + (f"model {cfg['model_dir']}" if cfg.get("model_dir") else f"untrained weights seed {cfg['seed']}"),
        f"{env['cpu_model']} (ISA class {env.get('isa_class', '?')}), {env['logical_cpus']} logical CPUs, "
        f"{cfg['threads']} thread(s); "
        f"{cfg['frames']} timed frames (+{cfg['warmup']} warm-up), reset every {cfg['reset_every']}",
        "",
    ]
    pairs = [k for k in res["speedups"]]
    headers = ["stage, ms median / p90"] + names + [f"{OURS} speedup vs {k.split('_vs_')[1]}" for k in pairs]
    rows = []
    for stage in STAGE_LABELS:  # the report's rows, in order
        n = res["contenders"][names[0]]["stages"][stage]["n"]
        row = [f"{STAGE_LABELS[stage]} (n={n})"]
        for name in names:
            st = res["contenders"][name]["stages"][stage]
            row.append(f"{ms(st['median_ms'])} / {ms(st['p90_ms'])}")
        row += [times(res["speedups"][k][stage]["paired_median"]) for k in pairs]
        rows.append(row)
    row = ["FPS (temporal frames)"] + [
        f"{res['contenders'][n]['fps']:.3f}" if res["contenders"][n]["fps"] else "-" for n in names
    ]
    rows.append(row + [times(res["speedups"][k]["frame_temporal"]["paired_median"]) for k in pairs])
    rows.append(
        ["host share of the temporal frame"]
        + [
            f"{100 * res['contenders'][n]['host_share']:.2f}%"
            if res["contenders"][n]["host_share"] is not None
            else "-"
            for n in names
        ]
        + [""] * len(pairs)
    )
    lines.append(table(headers, rows))
    lines.append(f"(speedup = t_other / t_{OURS}, the median of per-frame paired ratios)")
    lines += [
        "",
        table(
            ["memory, MiB", "load +RSS", "warm-up +RSS", "ru_maxrss +", "RSS after warm-up"],
            [
                [
                    n,
                    f"{m['load_delta_mb']:.0f}",
                    f"{m['warmup_delta_mb']:.0f}",
                    f"{m['maxrss_delta_mb']:.0f}",
                    f"{m['rss_after_warmup_mb']:.0f}",
                ]
                for n, m in ((n, res["contenders"][n]["memory"]) for n in names)
            ],
        ),
        f"peak RSS of the process (ru_maxrss): {res['peak_rss_mb']:.0f} MiB",
        "",
        contention_note(res["contention"], "the timed frames"),
        "",
        "targets:",
    ]
    lines += [Target(t["name"], t["value"], t["threshold"], t["op"], t["unit"]).line() for t in res["targets"]]
    if "roofline" in res:
        roof = res["roofline"]
        lines += ["", "the encoder against this CPU's GEMM roofline (benchmarks.roofline):"]
        lines.append(
            table(
                ["contender", "precision", "encoder GFLOP", "achieved GFLOP/s", "roofline GFLOP/s", "share"],
                [
                    [
                        n,
                        e["precision"],
                        f"{e['encoder_gflop']:.2f}",
                        f"{e['gflops']:.0f}",
                        "-" if roof["gflops"].get(e["precision"]) is None else f"{roof['gflops'][e['precision']]:.0f}",
                        "-" if e["share"] is None else f"{100 * e['share']:.0f}%",
                    ]
                    for n, e in roof["encoders"].items()
                ],
            )
        )
    return "\n".join(lines)


# ------------------------------------------------------------------------------ plot

PLOT_STAGES = ("preprocess", "encoder", "head", "host", "glue")
PLOT_COLORS = {
    "preprocess": (80, 175, 76),
    "encoder": (201, 137, 33),
    "head": (54, 67, 244),
    "host": (7, 193, 255),
    "glue": (158, 158, 158),
}  # BGR


def draw_plot(res: dict, path) -> None:
    """Horizontal stacked bars of the median stage times, a temporal and a first frame per
    contender, with the frame total and FPS; written as PNG with OpenCV."""
    import cv2

    names = res["config"]["contenders"]
    bars = []
    for name in names:
        st = res["contenders"][name]["stages"]
        for kind, head in (("temporal", "head_temporal"), ("first", "head_first")):
            if st[head]["n"] == 0:
                continue
            parts = {
                "preprocess": st["preprocess"]["median_ms"],
                "encoder": st["encoder"]["median_ms"],
                "head": st[head]["median_ms"],
                "host": st["host"]["median_ms"],
                "glue": st["glue"]["median_ms"],
            }
            bars.append((f"{name}, {kind}", parts, st[f"frame_{kind}"]["median_ms"]))
    width, left, right, top, bar_h, gap = 1400, 250, 170, 90, 34, 16
    height = top + len(bars) * (bar_h + gap) + 110
    img = np.full((height, width, 3), 255, np.uint8)
    font = cv2.FONT_HERSHEY_SIMPLEX
    cfg = res["config"]
    title = (
        f"Sparse4Dv3 stage breakdown, median ms per frame ({cfg['num_cams']} x "
        f"{cfg['image_size'][0]}x{cfg['image_size'][1]}, {cfg['threads']} threads, {cfg['frames']} frames)"
    )
    cv2.putText(img, title, (20, 35), font, 0.7, (0, 0, 0), 2, cv2.LINE_AA)
    cv2.putText(
        img,
        f"{res['environment']['cpu_model'][:60]}; bars: stage medians, right: the frame median",
        (20, 62),
        font,
        0.5,
        (90, 90, 90),
        1,
        cv2.LINE_AA,
    )
    longest = max((max(sum(p.values()), total) for _, p, total in bars), default=1.0) or 1.0
    scale = (width - left - right) / longest
    axis_y = top + len(bars) * (bar_h + gap)
    step = _nice_step(longest / 6)
    t = 0.0
    while t <= longest * 1.0001:
        tick = int(left + t * scale)
        cv2.line(img, (tick, top - 8), (tick, axis_y), (225, 225, 225), 1)
        cv2.putText(img, f"{t:g}", (tick - 15, axis_y + 20), font, 0.45, (60, 60, 60), 1, cv2.LINE_AA)
        t += step
    cv2.putText(img, "ms", (width - right + 60, axis_y + 20), font, 0.45, (60, 60, 60), 1, cv2.LINE_AA)
    for i, (label, parts, total) in enumerate(bars):
        y = top + i * (bar_h + gap)
        cv2.putText(img, label, (20, y + bar_h // 2 + 6), font, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
        x = float(left)
        for stage in PLOT_STAGES:
            wpx = parts[stage] * scale
            x0, x1 = int(round(x)), int(round(x + wpx))
            if x1 > x0:
                cv2.rectangle(img, (x0, y), (x1, y + bar_h), PLOT_COLORS[stage], -1)
            text = ms(parts[stage])
            (tw, _), _ = cv2.getTextSize(text, font, 0.42, 1)
            if x1 - x0 > tw + 6:
                cv2.putText(
                    img,
                    text,
                    (x0 + (x1 - x0 - tw) // 2, y + bar_h // 2 + 5),
                    font,
                    0.42,
                    (255, 255, 255),
                    1,
                    cv2.LINE_AA,
                )
            x += wpx
        fps = 1e3 / total if total else 0.0
        cv2.putText(
            img,
            f"{ms(total)} ms = {fps:.2f} FPS",
            (int(x) + 8, y + bar_h // 2 + 6),
            font,
            0.5,
            (0, 0, 0),
            1,
            cv2.LINE_AA,
        )
    lx = left
    for stage in PLOT_STAGES:
        ly = axis_y + 50
        cv2.rectangle(img, (lx, ly), (lx + 18, ly + 18), PLOT_COLORS[stage], -1)
        name = {"host": "host (bank get + commit)", "glue": "Session glue"}.get(stage, stage)
        cv2.putText(img, name, (lx + 24, ly + 14), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        (tw, _), _ = cv2.getTextSize(name, font, 0.5, 1)
        lx += tw + 60
    if not cv2.imwrite(str(path), img):
        raise UsageError(f"--plot: OpenCV could not write {path!r} (expected a .png path in a writable folder)")


def _nice_step(raw: float) -> float:
    """1, 2 or 5 times a power of ten, at least raw."""
    if raw <= 0:
        return 1.0
    p = 10 ** np.floor(np.log10(raw))
    return float(next(m * p for m in (1, 2, 5, 10) if m * p >= raw))


# ------------------------------------------------------------------------------ main


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return run_cli(
        "sparse4d-fps",
        lambda: _main(args),
        extra=("export", "this benchmark"),  # --dfa's torch contenders
    )


def _main(args) -> int:
    progress = lambda m: print(m, flush=True)  # noqa: E731
    res = run(
        frames=args.frames,
        warmup=args.warmup,
        reset_every=args.reset_every,
        image_size=args.image_size,
        contenders=args.contenders,
        threads=args.threads,
        seed=args.seed,
        cache_dir=args.cache_dir,
        model=args.model,
        progress=progress,
    )
    if args.roofline:
        res["roofline"] = roofline_shares(res, progress)
    if args.dfa:
        from benchmarks import dfa

        progress("")
        res["dfa"] = dfa.run(
            iters=args.dfa_iters,
            warmup=args.dfa_warmup,
            anchors=args.dfa_anchors,
            contenders=args.dfa_contenders,
            threads=res["config"]["threads"],
            image_size=args.image_size or (256, 704),
            seed=args.seed,
            spinning=args.dfa_ort_spinning,
            progress=progress,
        )
    print()
    print(report(res), flush=True)
    if "dfa" in res:
        from benchmarks import dfa

        print()
        print(dfa.report(res["dfa"]), flush=True)
    if args.plot:
        draw_plot(res, args.plot)
        print(f"\n[fps] wrote {args.plot}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1) + "\n")
        print(f"[fps] wrote {args.json}", flush=True)
    return 0


if __name__ == "__main__":
    with contextlib.suppress(BrokenPipeError):
        sys.exit(main())
