"""sparse4d-export: checkpoint -> encoder.onnx, head_first.onnx, head_temporal.onnx, manifest.json."""

from __future__ import annotations

import argparse
import os
import sys
import time

from runtime.apps import UsageError, add_version_argument, parse_size
from runtime.apps.cli import error_exit, run_cli
from runtime.errors import MissingFile

from .config import ATTENTION_IMPLS, DEFORMABLE_IMPLS
from .precision import CALIBRATION_FRAMES

PROG = "sparse4d-export"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG,
        description="Export a Sparse4Dv3 checkpoint to ONNX graphs for runtime.Engine, then verify "
        "each graph against torch eager.",
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", metavar="PATH", help="official .pth (mmcv format), bare state dict or .npz")
    src.add_argument("--random-init", action="store_true", help="deterministic untrained weights (testing, benchmarks)")
    p.add_argument("--seed", type=int, default=0, help="seed of --random-init (default 0)")
    p.add_argument(
        "--config",
        default=None,
        metavar="NAME",
        help="model preset: r50-256x704 (official), tiny, micro (default: the config recorded in "
        "--checkpoint, else r50-256x704)",
    )
    p.add_argument(
        "--image-size",
        type=parse_size,
        default=None,
        metavar="HxW",
        help="network input size (default: the config's, 256x704 for r50-256x704)",
    )
    p.add_argument("--num-cams", type=int, default=None, help="number of cameras (default: the config's, 6)")
    p.add_argument("--out", default="sparse4d_onnx", metavar="DIR", help="output directory (default ./sparse4d_onnx)")
    p.add_argument(
        "--deformable",
        choices=DEFORMABLE_IMPLS,
        default="custom",
        help="custom: the sparse4d::DeformableAggregation op (needs runtime.custom_op_library); "
        "gridsample: standard ONNX ops only (default custom)",
    )
    p.add_argument(
        "--attention",
        choices=ATTENTION_IMPLS,
        default="plain",
        help="the heads' attention core: plain MatMul/Softmax (the exact path), or fused: onnxruntime's "
        "com.microsoft.MultiHeadAttention, 1.04-1.13x faster heads at R50, within 2e-4 of plain (default plain)",
    )
    p.add_argument(
        "--encoder-cameras",
        type=int,
        default=None,
        metavar="N",
        help="cameras per encoder run, a divisor of the camera count (default: all at once). With 1 the "
        "Engine runs the encoder once per camera: the same features bit for bit, fewer activations alive "
        "at a time, so a lower peak memory",
    )
    p.add_argument("--opset", type=int, default=18, help="ONNX opset (default 18)")
    p.add_argument("--no-verify", action="store_true", help="skip the onnxruntime-vs-torch check")
    p.add_argument(
        "--tolerance",
        type=float,
        default=None,
        metavar="T",
        help="largest |onnxruntime - torch| allowed per graph output in the check (default 1e-2); "
        "it is recorded in manifest.json, and a larger difference exits 1",
    )
    p.add_argument(
        "--precision",
        choices=("fp32", "bf16", "int8"),
        default="fp32",
        help="fp32 (exact); bf16: the encoder runs bf16 on the OpenVINO backend (AMX / AVX-512 BF16 CPUs); "
        "int8: the encoder statically quantized (QDQ, calibrated; onnxruntime and OpenVINO). "
        "The heads stay fp32. Default fp32",
    )
    p.add_argument(
        "--calibration",
        default=None,
        metavar="DATA_DIR",
        help="nuScenes-layout dataset whose keyframes calibrate --precision int8 (default: a small "
        "synthetic one drawn by runtime.sim)",
    )
    p.add_argument(
        "--calibration-frames",
        type=int,
        default=CALIBRATION_FRAMES,
        metavar="N",
        help=f"keyframes the int8 calibration runs on; one more is read and held out to measure the accuracy "
        f"(default {CALIBRATION_FRAMES}; fewer when --calibration has fewer keyframes, and the log says so)",
    )
    p.add_argument(
        "--calibration-split",
        default=None,
        metavar="SPLIT",
        help="calibrate on this split of --calibration's splits.json, e.g. train (default: every scene)",
    )
    p.add_argument(
        "--non-strict", action="store_true", help="load a checkpoint with missing/unexpected keys (reported)"
    )
    add_version_argument(p)
    return p


def select_config(args, recorded: dict | None):
    """--config / --image-size / --num-cams and the checkpoint's recorded config -> the model config."""
    from .config import resolve_config

    return resolve_config(args.config, recorded, args.image_size, args.num_cams)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return run_cli(PROG, lambda: _main(args), extra=("export", "exporting"), interrupted="interrupted")


def _main(args) -> int:
    import torch

    from .checkpoint import load_checkpoint, read_checkpoint_config, read_state_dict
    from .model import build_model
    from .onnx_export import VERIFY_TOLERANCE, export_model, record_verification, sha256_of, verify_export
    from .weights import deterministic_state_dict

    if args.opset < 18:
        raise UsageError(f"--opset: expected >= 18 (GridSample and the exporter need it), got {args.opset}")
    tolerance = VERIFY_TOLERANCE if args.tolerance is None else args.tolerance
    if not tolerance > 0:
        raise UsageError(f"--tolerance: expected > 0, got {args.tolerance}")
    if args.calibration_frames < 1:
        raise UsageError(f"--calibration-frames: expected >= 1, got {args.calibration_frames}")
    if args.calibration is not None and not os.path.isdir(args.calibration):
        raise MissingFile(f"--calibration: no such dataset folder {args.calibration!r}")
    cfg = select_config(args, read_checkpoint_config(args.checkpoint) if args.checkpoint else None)
    print(
        f"[config] {cfg.name} {cfg.image_size[0]}x{cfg.image_size[1]}, {cfg.num_cams} cameras, "
        f"{cfg.num_anchor} anchors",
        flush=True,
    )
    model = build_model(cfg)
    t0 = time.perf_counter()
    if args.checkpoint:
        print(f"[load] {args.checkpoint}", flush=True)
        if not os.path.isfile(args.checkpoint):
            raise MissingFile(f"--checkpoint: no such file {args.checkpoint!r}")
        report = load_checkpoint(model, read_state_dict(args.checkpoint), strict=not args.non_strict)
        for problem in report.problems():
            print(f"[load] warning: {problem}", flush=True)
        origin = {
            "path": os.path.abspath(args.checkpoint),
            "sha256": sha256_of(args.checkpoint),
            "ignored_keys": report.ignored,
        }
    else:
        load_checkpoint(model, deterministic_state_dict(model, args.seed))
        origin = {"random_init": True, "seed": args.seed}
        print(f"[load] deterministic untrained weights, seed {args.seed}", flush=True)
    torch.set_num_threads(max(1, os.cpu_count() or 1))
    export_model(
        model,
        args.out,
        deformable=args.deformable,
        opset=args.opset,
        checkpoint=origin,
        attention=args.attention,
        encoder_cameras=args.encoder_cameras,
        progress=lambda m: print(m, flush=True),
    )
    if not args.no_verify:
        diffs = verify_export(model, args.out, progress=lambda m: print(m, flush=True))
        verification = record_verification(args.out, diffs, tolerance)
        failures = verification.failures
        if failures:
            return error_exit(
                PROG,
                f"verify failed (onnxruntime vs torch eager): {failures[0]}"
                f"{f' (and {len(failures) - 1} more output(s))' if len(failures) > 1 else ''}. The export in "
                f"{args.out} is kept for inspection; its manifest records verify.passed = false",
                1,
            )
        print(verification.verdict(), flush=True)
    if args.precision != "fp32":
        from .precision import apply_precision

        apply_precision(
            args.out,
            args.precision,
            args.calibration,
            args.calibration_frames,
            progress=lambda m: print(m, flush=True),
            calibration_split=args.calibration_split,
        )
    print(f"[done] {args.out} in {time.perf_counter() - t0:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
