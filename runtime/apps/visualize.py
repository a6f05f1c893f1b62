"""The command line of runtime.draw: boxes drawn on a rig's camera images and a bird's-eye view, PNG frames to a video.

    python -m runtime.apps.visualize render --rig RIG.json --images CAM0.jpg ... --boxes BOXES.npz --out FRAME.png
    python -m runtime.apps.visualize video --out OUT.mp4 [--fps 2] FRAME0.png FRAME1.png ...

BOXES.npz holds ``boxes`` [N, 10] and optionally ``track_ids`` [N] and ``labels`` [N].
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np

from runtime.apps import add_version_argument
from runtime.apps.cli import HelpFormatter, run_cli
from runtime.draw import render_frame, write_video
from runtime.rig import Rig

PROG = "python -m runtime.apps.visualize"


def build_parser() -> argparse.ArgumentParser:
    """The parser of the two subcommands, render and video."""
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0], formatter_class=HelpFormatter)
    add_version_argument(parser)
    sub = parser.add_subparsers(dest="command", required=True)
    r = sub.add_parser(
        "render", help="draw boxes on a rig's camera images and a BEV into one PNG", formatter_class=HelpFormatter
    )
    r.add_argument("--rig", required=True, help="rig JSON (runtime.rig schema)")
    r.add_argument("--images", nargs="+", required=True, help="one image per rig camera, in rig order")
    r.add_argument("--boxes", required=True, help="npz with boxes [N, 10], optional track_ids [N], labels [N]")
    r.add_argument("--out", required=True, help="output PNG")
    v = sub.add_parser("video", help="join PNG frames into an mp4 (mp4v)", formatter_class=HelpFormatter)
    v.add_argument("--out", required=True, help="output .mp4")
    v.add_argument("--fps", type=float, default=2.0, help="frames per second")
    v.add_argument("frames", nargs="+", help="frame images, in order")
    return parser


def _main(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    if args.command == "video":
        n = write_video(args.frames, args.out, args.fps)
        print(f"wrote {n} frames to {args.out}")
        return 0
    rig = Rig.from_json(args.rig)
    if len(args.images) != len(rig.cameras):
        parser.error(f"--images: expected {len(rig.cameras)} images (one per rig camera), got {len(args.images)}")
    images = [cv2.imread(p, cv2.IMREAD_COLOR) for p in args.images]
    for p, im in zip(args.images, images):
        if im is None:
            parser.error(f"--images: cannot read {p}")
    data = np.load(args.boxes)
    render_frame(
        images, rig.source_lidar2img(), data["boxes"], data.get("track_ids"), data.get("labels"), args.out, rig.names
    )
    print(f"wrote {args.out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Parse `argv` (default: sys.argv[1:]) and run the subcommand -> the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    return run_cli(PROG, lambda: _main(parser, args))


if __name__ == "__main__":
    raise SystemExit(main())
