"""Reading .npz archives that came from outside (saved Session state): every member checked
before its data is read, no pickles; runtime.InputError naming the file and the member."""

from __future__ import annotations

import zipfile
from typing import IO

import numpy as np

from .errors import InputError
from .protocols import StrPath


def read_npz(path: StrPath, limits: dict[str, int]) -> dict[str, np.ndarray]:
    """The arrays of the .npz archive `path`, whose members must be exactly the keys of `limits`
    (each at most limits[key] bytes uncompressed); runtime.InputError naming the file and the key
    for anything else: not a zip, a damaged member (CRC), an object array (no pickles), extra or
    missing members, a member larger than its limit (checked before it is read)."""
    try:
        with zipfile.ZipFile(path) as zf:
            infos = zf.infolist()
            members = {}
            for info in infos:
                key = info.filename.removesuffix(".npy")
                if key not in limits or key in members:
                    raise InputError(
                        key,
                        f"expected only the members {sorted(limits)} once each, got "
                        f"{sorted(i.filename for i in infos)[:12]}",
                    )
                if info.file_size > limits[key]:
                    raise InputError(key, f"expected at most {limits[key]} bytes, got {info.file_size}")
                members[key] = info
            missing = sorted(set(limits) - set(members))
            if missing:
                raise InputError(missing[0], f"expected this member, missing (members {sorted(members)})")
            out = {}
            for key, info in members.items():
                try:
                    with zf.open(info) as f:
                        out[key] = _read_npy(key, f, limits[key])
                except InputError:
                    raise
                except Exception as exc:  # noqa: BLE001 - whatever the bytes: CRC, header, pickle, EOF
                    raise InputError(key, f"unreadable array ({exc.__class__.__name__}: {str(exc)[:120]})") from None
            return out
    except InputError as exc:
        raise exc.within(file=path) from None
    except Exception as exc:  # noqa: BLE001 - BadZipFile, EOFError, OSError, zlib/struct errors of a damaged archive
        raise InputError(
            None,
            f"expected an .npz archive written by Session.save, got an unreadable file "
            f"({exc.__class__.__name__}: {str(exc)[:120]})",
            path,
        ) from None


def _read_npy(key: str, f: IO[bytes], limit: int) -> np.ndarray:
    """One .npy member: its header is checked (no object dtype, data size <= limit) before any data is read."""
    fmt = np.lib.format
    version = fmt.read_magic(f)
    readers = {(1, 0): fmt.read_array_header_1_0, (2, 0): fmt.read_array_header_2_0}
    if version not in readers:
        raise InputError(key, f"expected .npy format 1.0 or 2.0, got {version}")
    shape, fortran, dtype = readers[version](f)
    if dtype.hasobject:
        raise InputError(key, f"expected a plain array, got dtype {dtype} (object arrays are never loaded)")
    nbytes = int(np.prod(shape, dtype=object)) * dtype.itemsize
    if nbytes > limit:
        raise InputError(key, f"expected at most {limit} bytes of data, got a header for shape {shape} {dtype}")
    data = f.read(nbytes + 1)
    if len(data) != nbytes:
        raise InputError(key, f"expected {nbytes} bytes of data for shape {shape} {dtype}, got {len(data)}")
    out: np.ndarray = np.frombuffer(data, dtype=dtype).reshape(shape, order="F" if fortran else "C").copy()
    return out
