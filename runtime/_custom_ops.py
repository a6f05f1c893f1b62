"""Locate the compiled sparse4d custom-op library for onnxruntime.

`pip install .` builds `custom_ops/` (CMake, via scikit-build-core) and installs the
library as `runtime/lib/libsparse4d_ops.so` inside the installed package. Register it
with onnxruntime like this:

    so = onnxruntime.SessionOptions()
    so.register_custom_ops_library(custom_op_library())

It provides the domain "sparse4d", op "DeformableAggregation" (since_version 1).
"""

from __future__ import annotations

import os
import sys
from importlib import metadata
from pathlib import Path

# Set to the path of a library built by hand (cmake -S custom_ops -B build/dev ...) to
# use it instead of the installed one.
ENV_OVERRIDE = "SPARSE4D_CUSTOM_OP_LIBRARY"
DISTRIBUTION = "sparse4d-edge"

if sys.platform == "win32":
    LIBRARY_NAME = "sparse4d_ops.dll"
elif sys.platform == "darwin":
    LIBRARY_NAME = "libsparse4d_ops.so"  # a CMake MODULE library keeps .so on macOS
else:
    LIBRARY_NAME = "libsparse4d_ops.so"


def _candidates() -> list[Path]:
    """Places the library may be, best first."""
    paths = [Path(__file__).resolve().parent / "lib" / LIBRARY_NAME]
    # When `runtime` is imported from a source checkout (e.g. `python -m pytest` in the
    # repository root), the library still lives in the installed distribution.
    try:
        installed = Path(str(metadata.distribution(DISTRIBUTION).locate_file(f"runtime/lib/{LIBRARY_NAME}")))
    except metadata.PackageNotFoundError:
        installed = None
    if installed is not None and installed.resolve() != paths[0]:
        paths.append(installed.resolve())
    return paths


def custom_op_library() -> str:
    """Absolute path of the sparse4d custom-op shared library.

    Raises FileNotFoundError, naming every path looked at, when it is not there.
    """
    override = os.environ.get(ENV_OVERRIDE)
    if override:
        path = Path(override).expanduser().resolve()
        if not path.is_file():
            raise FileNotFoundError(f"{ENV_OVERRIDE}={override!r}: no sparse4d custom-op library at {path}")
        return str(path)
    paths = _candidates()
    for path in paths:
        if path.is_file():
            return str(path)
    looked = ", ".join(str(p) for p in paths)
    raise FileNotFoundError(
        f"sparse4d custom-op library {LIBRARY_NAME} not found (looked for {looked}); "
        f"build and install it with `pip install .` from the repository root, "
        f"or point {ENV_OVERRIDE} at a library built with CMake from custom_ops/"
    )
