"""The viewer flags of the command-line tools: --mcap OUT.mcap, --rerun OUT.rrd and --foxglove [HOST:PORT].

    add_viewer_arguments(parser)            # in build_parser(); live=False leaves --foxglove out
    with open_viewers(args) as viewers:     # before any output is written: a missing extra is one line, exit 2
        ...
        viewers.add(ViewFrame.from_result(result, rig, images, ...))

open_viewers returns runtime.viz.Recorders (a list of the recorders asked for; empty when none): leaving the
`with` normally finishes the files (each renamed onto its path), by an exception (Ctrl-C included) removes
them, so nothing half-written is ever at an output path. Without the viz extra each flag is refused with
``--mcap: needs the viz extra (foxglove-sdk is not installed): pip install 'sparse4d-edge[viz]'``
(a UsageError: the tools print it as one line and exit 2).

For sparse4d-run (a dataset run) `keyframe_view` makes the ViewFrame of one keyframe; one MCAP / .rrd holds
every scene run by the command, one after the other on their own stamps (see docs/viewers.md).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from runtime.apps import UsageError

DEFAULT_FOXGLOVE = "127.0.0.1:8765"
FLAGS = {"mcap": "--mcap", "rerun": "--rerun", "foxglove": "--foxglove"}


def host_port(text: str) -> tuple[str, int]:
    """argparse type of --foxglove: HOST:PORT (HOST may be empty for 127.0.0.1; PORT 0..65535, 0: any free)."""
    host, sep, port = text.rpartition(":")
    if not sep:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT such as {DEFAULT_FOXGLOVE}, got {text!r}")
    try:
        number = int(port)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT with an integer port, got {text!r}") from None
    if not 0 <= number <= 65535:
        raise argparse.ArgumentTypeError(f"expected a port in 0..65535, got {number}")
    return host.strip("[]") or "127.0.0.1", number


def add_viewer_arguments(parser: argparse.ArgumentParser, live: bool = True) -> None:
    """Add --mcap and --rerun (and, when live, --foxglove [HOST:PORT]) to a tool's parser."""
    group = parser.add_argument_group("viewers (pip install 'sparse4d-edge[viz]')")
    group.add_argument(
        "--mcap",
        metavar="OUT.mcap",
        help="also write the frames as an MCAP file for Foxglove: boxes (SceneUpdate), tf, camera images, "
        "calibrations and box wireframes on the images (written whole at the end, nothing on error)",
    )
    group.add_argument(
        "--rerun",
        metavar="OUT.rrd",
        help="also write a rerun recording: cameras (Pinhole + image), Boxes3D with class and track ids, ego "
        "poses, a bird's-eye view and FPS / latency / detection timelines (written whole at the end)",
    )
    if live:
        group.add_argument(
            "--foxglove",
            nargs="?",
            const=DEFAULT_FOXGLOVE,
            type=host_port,
            metavar="HOST:PORT",
            help=f"serve the same channels live on a Foxglove WebSocket (default {DEFAULT_FOXGLOVE}; "
            "in Foxglove: Open connection -> Foxglove WebSocket -> ws://HOST:PORT)",
        )


def _output_path(flag: str, value, suffix: str) -> Path:
    path = Path(value)
    if path.suffix.lower() != suffix:
        raise UsageError(f"{flag}: expected a file name ending in {suffix}, got {str(value)!r}")
    if path.is_dir():
        raise UsageError(f"{flag}: {str(value)!r} is a folder, expected a {suffix} file name")
    return path


def open_viewers(args: argparse.Namespace, names=None):
    """The recorders the flags ask for (runtime.viz.Recorders, empty when none), opened now: every extra is
    checked first (UsageError naming the flag and `pip install 'sparse4d-edge[viz]'`, nothing opened);
    names: a runtime.viz.ChannelNames (the topics and frame ids; default its own)."""
    wanted = {k: getattr(args, k, None) for k in FLAGS}
    if not any(v is not None for v in wanted.values()):
        from runtime.viz import Recorders

        return Recorders()
    from runtime.viz import MissingExtra, open_recorders, require

    for output, value in wanted.items():
        if value is not None:
            try:
                require(output)
            except MissingExtra as exc:
                raise UsageError(f"{FLAGS[output]}: {exc}") from None
    mcap = None if wanted["mcap"] is None else _output_path("--mcap", wanted["mcap"], ".mcap")
    rerun = None if wanted["rerun"] is None else _output_path("--rerun", wanted["rerun"], ".rrd")
    try:
        viewers = open_recorders(mcap=mcap, rerun=rerun, foxglove=wanted["foxglove"], names=names)
    except OSError as exc:
        raise UsageError(f"viewers: cannot open an output ({exc.strerror or exc})") from None
    except RuntimeError as exc:  # foxglove-sdk: the server cannot listen there
        host, port = wanted["foxglove"] or ("", 0)
        raise UsageError(f"--foxglove: cannot serve on {host}:{port} ({exc})") from None
    for v in viewers:
        if hasattr(v, "url"):
            print(f"[viewers] Foxglove WebSocket on {v.url} (Open connection -> Foxglove WebSocket)", flush=True)
    return viewers


def keyframe_view(dataset, kf, frame, result, rig):
    """The runtime.viz.ViewFrame of one keyframe of a dataset run (runtime.apps.scenes.run_scene's on_result):
    the sample's own integer stamp (nuScenes: microseconds), the keyframe's per-camera lidar2img and poses,
    and the bytes of its JPEG files (no re-encoding)."""
    from runtime.viz import ViewFrame

    jpeg: list[bytes | None] = []
    for path in kf.image_paths:
        if Path(path).suffix.lower() in (".jpg", ".jpeg"):
            jpeg.append(Path(path).read_bytes())
        else:
            jpeg.append(None)  # encoded from the decoded image
    return ViewFrame(
        stamp_ns=int(dataset.sample[kf.token]["timestamp"]) * 1000,
        result=result,
        rig=rig,
        lidar2img=kf.lidar2img,
        ego2global=kf.ego2global,
        lidar2ego=kf.lidar2ego,
        images=frame.images,
        jpeg=jpeg,
        scene=kf.scene_name,
    )


def dataset_hook(viewers, dataset):
    """run_scene's on_result callback feeding `viewers` (None when there are none)."""
    if not viewers:
        return None
    return lambda kf, frame, result, rig: viewers.add(keyframe_view(dataset, kf, frame, result, rig))
