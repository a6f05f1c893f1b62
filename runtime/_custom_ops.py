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
from typing import TYPE_CHECKING, Any

from runtime.protocols import StrPath

from .errors import MissingFile

if TYPE_CHECKING:
    import numpy as np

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


# ELF e_machine values (the System V ABI's registry) and the names platform.machine() gives them.
ELF_MACHINES = {3: "i386", 8: "mips", 20: "ppc", 21: "ppc64", 22: "s390x", 40: "arm", 62: "x86_64", 183: "aarch64",
                243: "riscv64", 258: "loongarch64"}  # fmt: skip
_MACHINE_ALIASES = {"amd64": "x86_64", "x64": "x86_64", "arm64": "aarch64", "i686": "i386", "i586": "i386"}


def library_machine(path: StrPath) -> str | None:
    """The architecture an ELF shared library is built for (ELF_MACHINES' name, or "e_machine N"),
    or None when the file is not ELF (a macOS or Windows library)."""
    with open(path, "rb") as f:
        head = f.read(20)
    if len(head) < 20 or head[:4] != b"\x7fELF":
        return None
    e_machine = int.from_bytes(head[18:20], "little" if head[5] == 1 else "big")
    return ELF_MACHINES.get(e_machine, f"e_machine {e_machine}")


def _check_machine(path: Path) -> str:
    """str(path), or OSError in one line when the library is for another architecture than this machine's."""
    import platform

    built = library_machine(path)
    here = platform.machine().lower()
    here = _MACHINE_ALIASES.get(here, here)
    if built is not None and here and built != here:
        raise OSError(
            f"sparse4d custom-op library {path} is built for {built}, this machine is {here}: "
            f"install the build for {here} (`pip install .` on this machine) or point {ENV_OVERRIDE} at one"
        )
    return str(path)


def custom_op_library() -> str:
    """Absolute path of the sparse4d custom-op shared library.

    Raises runtime.errors.MissingFile (a FileNotFoundError), naming every path looked at, when it is not there, and OSError,
    naming both architectures, when it is built for another one than this machine's (an
    aarch64 library on x86-64, or the reverse).
    """
    override = os.environ.get(ENV_OVERRIDE)
    if override:
        path = Path(override).expanduser().resolve()
        if not path.is_file():
            raise MissingFile(f"{ENV_OVERRIDE}={override!r}: no sparse4d custom-op library at {path}")
        return _check_machine(path)
    paths = _candidates()
    for path in paths:
        if path.is_file():
            return _check_machine(path)
    looked = ", ".join(str(p) for p in paths)
    raise MissingFile(
        f"sparse4d custom-op library {LIBRARY_NAME} not found (looked for {looked}); "
        f"build and install it with `pip install .` from the repository root, "
        f"or point {ENV_OVERRIDE} at a library built with CMake from custom_ops/"
    )


# ONNX element type codes, so that the kernel's type check names what it was given (it takes
# float32, int32 and int64; any dtype not listed is passed as "undefined", 0).
_ONNX_TYPES = {
    "float32": 1,
    "uint8": 2,
    "int8": 3,
    "uint16": 4,
    "int16": 5,
    "int32": 6,
    "int64": 7,
    "bool": 9,
    "float16": 10,
    "float64": 11,
    "uint32": 12,
    "uint64": 13,
}
_direct = None


def _direct_function() -> Any:
    """The library's C entry point sparse4d_deformable_aggregation (ctypes, loaded once)."""
    global _direct
    if _direct is None:
        import ctypes

        lib = ctypes.CDLL(custom_op_library())
        fn = lib.sparse4d_deformable_aggregation
        i64p = ctypes.POINTER(ctypes.c_int64)
        fn.argtypes = [
            ctypes.POINTER(ctypes.c_int32),
            ctypes.POINTER(i64p),
            i64p,
            ctypes.POINTER(ctypes.c_void_p),
            ctypes.c_void_p,
            ctypes.c_int64,
            ctypes.c_int32,
            ctypes.c_char_p,
            ctypes.c_size_t,
        ]
        fn.restype = ctypes.c_int
        _direct = fn
    return _direct


def output_shape(mc_ms_feat: np.ndarray, sampling_location: np.ndarray) -> tuple[int, ...] | None:
    """[bs, A, C] of the op's output from mc_ms_feat [bs, F, C] and sampling_location [bs, A, P, K, 2],
    or None when their ranks or batch sizes do not fit (the kernel then says what is wrong)."""
    feat, loc = mc_ms_feat.shape, sampling_location.shape
    if len(feat) == 3 and len(loc) == 5 and feat[0] == loc[0]:
        return (feat[0], loc[1], feat[2])
    return None


def deformable_aggregation(
    mc_ms_feat: np.ndarray,
    spatial_shape: np.ndarray,
    scale_start_index: np.ndarray,
    sampling_location: np.ndarray,
    weights: np.ndarray,
    threads: int = 1,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """The custom op's kernel called directly, without onnxruntime (OpenVINO's custom op uses it).

    mc_ms_feat [bs, F, C] float32, spatial_shape [K, L, 2] and scale_start_index [K, L] int32 or
    int64, sampling_location [bs, A, P, K, 2] and weights [bs, A, P, K, L, G] float32 ->
    [bs, A, C] float32, bitwise what the onnxruntime op gives, for any `threads` (1..1024).
    `out`: a C-contiguous float32 array of bs * A * C elements to write into (else a new one).
    ValueError with the kernel's message for invalid input; RuntimeError for a machine failure.
    """
    import ctypes

    import numpy as np

    arrays = [
        np.ascontiguousarray(a) for a in (mc_ms_feat, spatial_shape, scale_start_index, sampling_location, weights)
    ]
    if out is None:
        out = np.empty(output_shape(arrays[0], arrays[3]) or (0,), np.float32)
    elif out.dtype != np.float32 or not out.flags.c_contiguous:
        raise ValueError(
            f"out: expected a C-contiguous float32 array, got {out.dtype} (contiguous: {out.flags.c_contiguous})"
        )
    n = len(arrays)
    types = (ctypes.c_int32 * n)(*[_ONNX_TYPES.get(a.dtype.name, 0) for a in arrays])
    dims_arrays = [(ctypes.c_int64 * max(a.ndim, 1))(*a.shape) for a in arrays]
    dims = (ctypes.POINTER(ctypes.c_int64) * n)(*[ctypes.cast(d, ctypes.POINTER(ctypes.c_int64)) for d in dims_arrays])
    ranks = (ctypes.c_int64 * n)(*[a.ndim for a in arrays])
    data = (ctypes.c_void_p * n)(*[a.ctypes.data if a.size else None for a in arrays])
    error = ctypes.create_string_buffer(1024)
    code = _direct_function()(
        types, dims, ranks, data, out.ctypes.data if out.size else None, out.size, int(threads), error, len(error)
    )
    if code != 0:
        message = error.value.decode("utf-8", "replace")
        raise (ValueError if code == 1 else RuntimeError)(message)
    return out
