"""The torch-free applications on top of the runtime: one module per command-line tool.

The small argument helpers every tool shares live here (one HxW parser, one positive-int
parser, one way to shorten an exception to the line a user sees, one error type for bad input,
`--version`, the `default` model folder, the line that names a missing extra, the backend and
precision flags and the runtime.backends.Mode they ask for, the instance bank's flags and the
runtime.InstanceBankConfig they ask for, and `plural` for every printed count).
"""

from __future__ import annotations

import argparse
from collections.abc import Iterable
from pathlib import Path

from runtime.backends import BACKENDS, DEFAULT_MODE, HEAD_PRECISIONS, PRECISIONS, Mode
from runtime.errors import Sparse4DError
from runtime.instance_bank import TRACKING_POLICIES, InstanceBankConfig

# Extras of pyproject.toml a tool names when one is missing: the pip command that brings each (for the torch
# side a CPU torch first: an unpinned one is a multi-GB CUDA build) and the top-level modules it brings.
EXTRAS = {
    "export": ("pip install torch==2.13.0 '.[export]'", ("torch", "onnx", "onnxscript")),
    "train": ("pip install torch==2.13.0 '.[train]'", ("torch", "onnx", "onnxscript", "scipy", "tqdm")),
    "ros2": ("pip install 'sparse4d-edge[ros2]'", ("cyclonedds", "rosbags")),
}
DEFAULT_MODEL = "default"  # the model-folder argument that means runtime.default_model_dir()


class UsageError(Sparse4DError, ValueError):
    """Bad command-line input, or a file a tool refuses before any work: the tool prints it as one
    line and exits with code 2 (sparse4d-run, its Ray path, sparse4d-eval)."""


def parse_size(text: str) -> tuple[int, int]:
    """argparse type of an "HxW" size such as 256x704 -> (256, 704)."""
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HxW such as 256x704, got {text!r}") from None
    return h, w


def positive_int(text: str) -> int:
    """argparse type of an int >= 1."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive int, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive int, got {text!r}")
    return v


def plural(n: int, word: str, words: str | None = None) -> str:
    """A count with its noun: plural(1, "scene") -> "1 scene", plural(2, "box", "boxes") -> "2 boxes"
    (words: the plural where it is not word + "s")."""
    return f"{n} {word if n == 1 else words or word + 's'}"


def first_line(exc: BaseException) -> str:
    """The first line of an exception's message (its class name when empty)."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else exc.__class__.__name__


def add_version_argument(parser: argparse.ArgumentParser) -> None:
    """`--version`: prints "PROG VERSION" (runtime.__version__, the sparse4d-edge distribution) and exits 0."""
    from runtime import __version__

    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")


def model_folder(text: str, flag: str = "--model") -> Path:
    """A model-folder argument: `default` is the shipped model (runtime.default_model_dir()), anything
    else a path. UsageError naming the flag when `default` is asked of an install that ships none."""
    if text != DEFAULT_MODEL:
        return Path(text)
    from runtime.default_model import default_model_dir

    folder = default_model_dir()
    if folder is None:
        raise UsageError(f"{flag} default: this install ships no default model (runtime/models/default)")
    return folder


def missing_extra(exc: ModuleNotFoundError, extra: str, what: str) -> str | None:
    """The one line for a module of `extra` that is not installed: what needs it, which module, and the
    pip command of the extra, e.g. "exporting needs the export extra (torch is not installed: pip install
    torch==2.13.0 '.[export]')". None when the missing module is not one the extra brings (a bug, not a
    missing install: the caller re-raises)."""
    command, modules = EXTRAS[extra]
    module = (exc.name or "").split(".")[0]
    if module not in modules:
        return None
    return f"{what} needs the {extra} extra ({module} is not installed: {command})"


def add_backend_arguments(parser: argparse.ArgumentParser) -> None:
    """--backend, --precision and --head-precision of the CLIs that run a model (sparse4d-run, sparse4d-demo);
    `backend_mode(args)` is the runtime.backends.Mode they ask for."""
    parser.add_argument(
        "--backend",
        choices=BACKENDS,
        default=DEFAULT_MODE.backend,
        help="onnxruntime (default), openvino (the encoder; pip install "
        '"sparse4d-edge[openvino]"), auto (a reduced mode only where its measured metric '
        "loss is within 0.01 mAP/AMOTA, else fp32)",
    )
    parser.add_argument(
        "--precision",
        choices=PRECISIONS,
        default=DEFAULT_MODE.precision,
        help="the encoder's precision: fp32 | bf16 (openvino, AMX / AVX-512 BF16 CPUs) | int8 (a "
        "--precision int8 export); default: what the model folder records",
    )
    parser.add_argument(
        "--head-precision",
        choices=HEAD_PRECISIONS,
        default=DEFAULT_MODE.head_precision,
        help="the heads' precision: fp32 (onnxruntime, exact) | bf16 (openvino, AMX / AVX-512 BF16 CPUs; "
        "the deformable aggregation stays fp32); default fp32, or what --backend auto picks",
    )


def backend_mode(args: argparse.Namespace) -> Mode:
    """The runtime.backends.Mode of the parsed --backend, --precision and --head-precision."""
    return Mode(args.backend, args.precision, args.head_precision)


def add_bank_arguments(parser: argparse.ArgumentParser) -> None:
    """--tracking and --suppress-duplicates of the CLIs that run a Session (sparse4d-run, sparse4d-demo,
    sparse4d-ros2); `bank_config(args, class_names)` is the runtime.InstanceBankConfig they ask for."""
    parser.add_argument(
        "--tracking",
        choices=TRACKING_POLICIES,
        default="paper",
        help="paper: Algorithm 1 as printed (default); official: the released code's ids",
    )
    parser.add_argument(
        "--suppress-duplicates",
        action="store_true",
        help="not in the paper nor the official code: drop every box within its class's duplicate distance "
        "(2 m; truck 3.5, construction vehicle 3, bus and trailer 4) of a more confident box of its class "
        "(docs/model.md#duplicate-suppression). Needs --tracking paper",
    )


def bank_config(args: argparse.Namespace, class_names: Iterable[str]) -> InstanceBankConfig:
    """The runtime.InstanceBankConfig of the parsed --tracking and --suppress-duplicates, for a model
    of these classes (the distances are per class); UsageError for a pair the bank refuses."""
    from runtime.duplicates import class_distances

    if args.suppress_duplicates and args.tracking != "paper":
        raise UsageError(
            f"--suppress-duplicates: needs --tracking paper (the official code's class scores are not aligned "
            f"with its boxes), got --tracking {args.tracking}"
        )
    distances = class_distances(class_names) if args.suppress_duplicates else None
    return InstanceBankConfig(tracking=args.tracking, duplicate_distance_m=distances)


def backend_argv(mode: Mode) -> list[str]:
    """The flags of add_backend_arguments that ask for `mode` (a flag whose value is None is left out)."""
    argv = ["--backend", mode.backend]
    if mode.precision is not None:
        argv += ["--precision", mode.precision]
    if mode.head_precision is not None:
        argv += ["--head-precision", mode.head_precision]
    return argv
