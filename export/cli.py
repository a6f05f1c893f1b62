"""sparse4d-export: checkpoint -> encoder.onnx, head_first.onnx, head_temporal.onnx, manifest.json."""
from __future__ import annotations

import argparse
import os
import sys
import time


def parse_size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HxW such as 256x704, got {text!r}") from None
    return h, w


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sparse4d-export",
        description="Export a Sparse4Dv3 checkpoint to ONNX graphs for runtime.Engine, then verify "
                    "each graph against torch eager.")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", metavar="PATH", help="official .pth (mmcv format), bare state dict or .npz")
    src.add_argument("--random-init", action="store_true", help="deterministic untrained weights (testing, benchmarks)")
    p.add_argument("--seed", type=int, default=0, help="seed of --random-init (default 0)")
    p.add_argument("--image-size", type=parse_size, default=(256, 704), metavar="HxW",
                   help="network input size (default 256x704)")
    p.add_argument("--num-cams", type=int, default=6, help="number of cameras (default 6)")
    p.add_argument("--out", default="sparse4d_onnx", metavar="DIR", help="output directory (default ./sparse4d_onnx)")
    p.add_argument("--deformable", choices=("custom", "gridsample"), default="custom",
                   help="custom: the sparse4d::DeformableAggregation op (needs runtime.custom_op_library); "
                        "gridsample: standard ONNX ops only (default custom)")
    p.add_argument("--opset", type=int, default=18, help="ONNX opset (default 18)")
    p.add_argument("--no-verify", action="store_true", help="skip the onnxruntime-vs-torch check")
    p.add_argument("--non-strict", action="store_true", help="load a checkpoint with missing/unexpected keys (reported)")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        import torch

        from .checkpoint import load_checkpoint, read_state_dict
        from .config import Sparse4DConfig
        from .model import build_model
        from .onnx_export import export_model, sha256_of, verify_export
        from .weights import deterministic_state_dict

        if args.opset < 18:
            raise ValueError(f"--opset: expected >= 18 (GridSample and the exporter need it), got {args.opset}")
        cfg = Sparse4DConfig(image_size=args.image_size, num_cams=args.num_cams)
        model = build_model(cfg)
        t0 = time.perf_counter()
        if args.checkpoint:
            print(f"[load] {args.checkpoint}", flush=True)
            if not os.path.isfile(args.checkpoint):
                raise FileNotFoundError(f"--checkpoint: no such file {args.checkpoint!r}")
            report = load_checkpoint(model, read_state_dict(args.checkpoint), strict=not args.non_strict)
            for problem in report.problems():
                print(f"[load] warning: {problem}", flush=True)
            origin = {"path": os.path.abspath(args.checkpoint), "sha256": sha256_of(args.checkpoint),
                      "ignored_keys": report.ignored}
        else:
            load_checkpoint(model, deterministic_state_dict(model, args.seed))
            origin = {"random_init": True, "seed": args.seed}
            print(f"[load] deterministic untrained weights, seed {args.seed}", flush=True)
        torch.set_num_threads(max(1, os.cpu_count() or 1))
        export_model(model, args.out, deformable=args.deformable, opset=args.opset, checkpoint=origin,
                     progress=lambda m: print(m, flush=True))
        if not args.no_verify:
            verify_export(model, args.out, progress=lambda m: print(m, flush=True))
        print(f"[done] {args.out} in {time.perf_counter() - t0:.0f} s", flush=True)
        return 0
    except KeyboardInterrupt:
        print("sparse4d-export: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - one line for the user, non-zero exit
        message = str(exc).splitlines()[0] if str(exc) else exc.__class__.__name__
        print(f"sparse4d-export: error: {message}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
