"""The runtime's input validators, in one place: what Session, InstanceBank, Rig and the file
readers accept as arrays, sizes, transforms and timestamps.

Each returns the validated value (converted where it says so) or raises ``runtime.InputError``
(a ValueError) naming the field and saying what was expected and what came, in one line
("<field>: expected ..., got ..."), whether the value was read from a file, is a field of one
(a rig, a saved state) or is an argument of a call.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import DTypeLike

from .errors import InputError

ORTHONORMAL_TOL = 1e-6  # |RᵀR − I| allowed in a rigid transform


# -- arrays ------------------------------------------------------------------------------------


def as_array(key: str, value: Any) -> np.ndarray:
    """np.asarray(value), refusing what numpy cannot make into a plain array."""
    try:
        a = np.asarray(value)
    except Exception as exc:  # noqa: BLE001 (ragged lists, objects whose __array__ raises)
        raise InputError(key, f"expected an array, got {type(value).__name__} ({exc.__class__.__name__})") from None
    return a


def _shape_str(shape: tuple[int | None, ...]) -> str:
    """(900, 2) or (N, 2) for a shape with None entries."""
    parts = ["N" if d is None else str(d) for d in shape]
    return "(" + ", ".join(parts) + ("," if len(parts) == 1 else "") + ")"


def check_array(name: str, array: Any, shape: tuple[int | None, ...], dtype: DTypeLike) -> np.ndarray:
    """Validate ``array`` against ``shape`` (None = any size) and ``dtype``.

    One leading batch axis of size 1 is accepted and dropped (the engine outputs are
    [1, N, ...]). Raises ``InputError`` naming the field, what was expected and what came, e.g.
    ``quality: expected shape (900, 2) or (1, 900, 2) float32, got (900, 3) float32``.
    """
    a = np.asarray(array)
    b = a[0] if a.ndim == len(shape) + 1 and a.shape[0] == 1 else a
    fits = b.ndim == len(shape) and all(d is None or d == n for d, n in zip(shape, b.shape))
    if not fits or b.dtype != np.dtype(dtype):
        raise InputError(
            name,
            f"expected shape {_shape_str(shape)} or {_shape_str((1, *shape))} {np.dtype(dtype).name}, got {a.shape} {a.dtype}",
        )
    return b


def check_finite(key: str, a: np.ndarray) -> None:
    """InputError naming the key and the first entry of `a` that is NaN or infinite."""
    bad = ~np.isfinite(a)
    if bad.any():
        where = [int(i) for i in np.argwhere(bad)[0]]
        raise InputError(
            key, f"expected finite values, got {a[tuple(where)]!r} at {where} ({int(bad.sum())} of {a.size} not finite)"
        )


# -- sizes -------------------------------------------------------------------------------------


def check_size(field: str, size: Any) -> tuple[int, int]:
    """(H, W) as two positive ints; InputError naming `field` otherwise."""
    try:
        h, w = size
    except (TypeError, ValueError):
        raise InputError(field, f"expected (H, W), got {size!r}") from None
    if not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v > 0 for v in (h, w)):
        raise InputError(field, f"expected two positive ints (H, W), got {size!r}")
    return int(h), int(w)


# -- transforms --------------------------------------------------------------------------------


def check_matrix(field_name: str, value: Any, shape: tuple[int, ...]) -> np.ndarray:
    """value as a float64 array of `shape`, finite; InputError naming the field otherwise."""
    try:
        m = np.array(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise InputError(
            field_name, f"expected a {'x'.join(map(str, shape))} array of numbers, got {value!r}"
        ) from None
    if m.shape != shape:
        raise InputError(field_name, f"expected shape {list(shape)}, got {list(m.shape)}")
    if not np.isfinite(m).all():
        raise InputError(field_name, f"expected finite values, got {m.tolist()}")
    return m


def check_rigid(field_name: str, value: Any) -> np.ndarray:
    """[4, 4] float64 rigid transform, validated: finite, R orthonormal, det R > 0, last row 0 0 0 1."""
    m = check_matrix(field_name, value, (4, 4))
    if not np.array_equal(m[3], [0.0, 0.0, 0.0, 1.0]):
        raise InputError(field_name, f"expected last row [0, 0, 0, 1], got {m[3].tolist()}")
    r = m[:3, :3]
    with np.errstate(all="ignore"):  # huge finite entries overflow RᵀR to inf: not orthonormal
        err = float(np.abs(r.T @ r - np.eye(3)).max())
    if not err <= ORTHONORMAL_TOL:
        raise InputError(
            field_name, f"rotation is not orthonormal (|RᵀR − I| = {err:.3g}, expected <= {ORTHONORMAL_TOL:g})"
        )
    det = float(np.linalg.det(r))
    if det < 0:
        raise InputError(field_name, f"rotation is a reflection (det R = {det:.6g}, expected +1)")
    return m


def check_intrinsics(field_name: str | None, value: Any, matrix: str | None = None) -> np.ndarray:
    """[3, 3] float64 pinhole matrix, validated: finite, fx > 0, fy > 0, last row 0 0 1, K[1, 0] = 0
    (the one intrinsics rule: rig JSON, nuScenes infos and calibration, a recording's CameraInfo).
    matrix: its name in the message ("K": "expected positive focal lengths in K, ...")."""
    k = check_matrix(field_name or "", value, (3, 3))  # "": no field in the message
    of = f" in {matrix}" if matrix else ""
    if k[0, 0] <= 0 or k[1, 1] <= 0:
        raise InputError(field_name, f"expected positive focal lengths{of}, got fx = {k[0, 0]:g}, fy = {k[1, 1]:g}")
    if not np.array_equal(k[2], [0.0, 0.0, 1.0]) or k[1, 0] != 0.0:
        raise InputError(field_name, f"expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]]{of}, got {k.tolist()}")
    return k


def check_pose(name: str, pose: Any) -> np.ndarray:
    """Validate a rigid [4, 4] float64 transform (finite, orthonormal R, det +1, last row 0 0 0 1);
    returns a float64 copy."""
    a = np.asarray(pose)
    if a.shape != (4, 4) or a.dtype != np.float64:
        raise InputError(name, f"expected shape (4, 4) float64, got {a.shape} {a.dtype}")
    return check_rigid(name, a)


def check_lidar2img(value: Any, num_cams: int) -> np.ndarray:
    """A frame's lidar2img [num_cams, 4, 4] (any float dtype, finite) -> float64; InputError otherwise."""
    a = np.asarray(value)
    if a.shape != (num_cams, 4, 4):
        raise InputError("lidar2img", f"expected shape ({num_cams}, 4, 4) float64, got {a.shape}")
    if a.dtype.kind != "f":
        raise InputError("lidar2img", f"expected float64 values, got dtype {a.dtype}")
    if not np.isfinite(a).all():
        bad = sorted({int(i) for i in np.argwhere(~np.isfinite(a))[:, 0]})
        raise InputError("lidar2img", f"expected finite values, got NaN/Inf for cameras {bad}")
    return a.astype(np.float64)


# -- time ------------------------------------------------------------------------------------


def check_timestamp(timestamp: Any) -> float:
    """Validate a timestamp in seconds: a Python number or a float64 array of shape () or (1,).

    float32 is refused: at 1.5e9 s it cannot resolve a 0.5 s step.
    """
    if isinstance(timestamp, (int, float)) and not isinstance(timestamp, bool):
        t = float(timestamp)
    else:
        a = np.asarray(timestamp)
        if a.dtype != np.float64 or a.size != 1 or a.ndim > 1:
            raise InputError(
                "timestamp",
                f"expected seconds as a float or a float64 array of shape () or (1,), got shape {a.shape} {a.dtype}",
            )
        t = float(a.reshape(()))
    if not np.isfinite(t):
        raise InputError("timestamp", f"expected a finite number of seconds, got {t}")
    return t
