"""JSON files in and out, one way each, and folders written whole.

    doc = read_json(path)                          # strict: InputError naming the file on any bad byte
    doc = read_json(path, strict=False)            # json's own parse (NaN accepted): infos, metrics
    write_json(path, obj)                          # indent 2, a trailing newline, no NaN; atomic, fsync'ed
    with atomic_dir(out) as tmp:                   # a folder: readers see the old one or the new one, whole
        (tmp / "index.html").write_text(html)

The one written form (`json_text`): indent 2, keys in the order given (sort_keys=True where a
writer wants a canonical order), a trailing newline, no NaN or Infinity unless allow_nan (a
value with one is refused before anything is written, naming its field). indent=None is for
the files that are too large to indent (a nuScenes submission of thousands of samples).
Files are written atomically by default (runtime.atomic: a temporary beside the target, then
os.replace), and an atomic JSON file is flushed to disk before the rename.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, NoReturn

from .atomic import write_text_atomic
from .errors import InputError, MissingFile
from .protocols import StrPath
from .schema import join_field


def _reject_constant(name: str) -> NoReturn:
    raise InputError(None, f"expected finite numbers, got {name}")


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise InputError(None, f"expected finite numbers, got {text[:40]} (overflows a float64)")
    return value


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise InputError(None, f"expected unique keys, got {key[:60]!r} twice in one object")
        out[key] = value
    return out


def read_json(
    path: StrPath,
    what: str | None = None,
    *,
    max_bytes: int | None = None,
    strict: bool = True,
    check: Callable[[Any], Any] | None = None,
) -> Any:
    """The JSON document in `path`; runtime.errors.MissingFile (a FileNotFoundError) when there is
    no file, InputError "<path>: expected <what>, got ..." naming the file for anything else
    (what: the kind of file, default "JSON", e.g. "a JSON info file").

    strict: refuse NaN/Infinity, numbers that overflow a float and duplicate keys (the files the
    runtime validates: rigs, bag rigs, manifests). False: json's own parse (NaN accepted, the last
    of duplicate keys wins), for files written that way (mmdet3d infos, metrics) and large tables.
    max_bytes: refuse a larger file before reading it (None: no limit). check: a function of the
    document (a validator such as Rig.from_dict) whose result is returned, its InputError given the file.
    """
    path = Path(path)
    if not path.exists():
        raise MissingFile(f"{path}: no such file")
    try:
        if not path.is_file():
            raise InputError(None, "expected a regular file")
        size = path.stat().st_size
        if max_bytes is not None and size > max_bytes:
            raise InputError(None, f"expected at most {max_bytes} bytes, got {size}")
        data = path.read_bytes()
    except OSError as exc:
        raise InputError(None, f"unreadable ({exc.__class__.__name__}: {exc.strerror or exc})", path) from None
    except InputError as exc:
        raise exc.within(file=path) from None
    doc = _parse(data, path, what, strict)
    if check is None:
        return doc
    try:
        return check(doc)
    except InputError as exc:
        raise exc.within(file=path) from None


def _parse(data: bytes, path: Path, what: str | None, strict: bool) -> Any:
    try:
        text = data.decode("utf-8")
        if not strict:
            return json.loads(text)
        return json.loads(
            text, parse_constant=_reject_constant, parse_float=_finite_float, object_pairs_hook=_no_duplicates
        )
    except InputError as exc:
        raise exc.within(file=path) from None
    except json.JSONDecodeError as exc:
        raise InputError(
            None,
            f"expected {what or 'JSON'}, got invalid JSON ({exc.msg} at line {exc.lineno} column {exc.colno})",
            path,
        ) from None
    except (ValueError, RecursionError) as exc:  # invalid UTF-8, integers past Python's digit limit, deep nesting
        raise InputError(
            None, f"expected {what or 'UTF-8 JSON'}, got {exc.__class__.__name__}: {str(exc)[:100]}", path
        ) from None


def json_text(obj: Any, allow_nan: bool = False, indent: int | None = 2, sort_keys: bool = False) -> str:
    """The one written form of a JSON file (see the module doc); InputError naming the field of a NaN
    or Infinity when allow_nan is False (strict JSON has neither)."""
    try:
        return json.dumps(obj, indent=indent, allow_nan=allow_nan, sort_keys=sort_keys) + "\n"
    except ValueError:
        field = None if allow_nan else _non_finite(obj, "")
        if field is None:
            raise
        raise InputError(field or None, "expected a finite number, got NaN or Infinity") from None


def _non_finite(value: Any, path: str) -> str | None:
    """The field path of the first float in `value` that is NaN or infinite, else None."""
    if isinstance(value, float):
        return None if math.isfinite(value) else path
    items = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, (list, tuple)) else ()
    for key, item in items:
        found = _non_finite(item, join_field(path, key))
        if found is not None:
            return found
    return None


def write_json(
    path: StrPath,
    obj: Any,
    atomic: bool = True,
    allow_nan: bool = False,
    *,
    indent: int | None = 2,
    sort_keys: bool = False,
) -> None:
    """Write obj to `path` in the one form (json_text); atomic: whole or not at all, flushed to disk
    before the rename. A NaN or Infinity with allow_nan False is an InputError naming the file and
    the field, and nothing is written."""
    try:
        text = json_text(obj, allow_nan, indent, sort_keys)
    except InputError as exc:
        raise exc.within(file=path) from None
    if atomic:
        write_text_atomic(path, text, fsync=True)
    else:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(text)


@contextmanager
def atomic_dir(path: StrPath, replace: bool = True) -> Iterator[Path]:
    """A fresh temporary folder beside `path` (hidden, `.<name>.tmp...`), renamed onto `path` when the
    block ends without an exception, removed when it fails: a reader sees no folder, the old one or
    the new one, whole.

    replace: an existing `path` is moved aside, then removed once the new folder is in place.
    False: first writer wins: when `path` exists by then (another process finished first), it is
    kept and this block's folder is dropped (the caller uses `path` either way).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.tmp", dir=path.parent))
    os.chmod(tmp, 0o755)  # mkdtemp's 0700 would follow the rename
    aside = None
    try:
        yield tmp
        if replace and (path.exists() or path.is_symlink()):
            aside = Path(tempfile.mkdtemp(prefix=f".{path.name}.old", dir=path.parent))
            os.rename(path, aside / path.name)
            try:
                os.rename(tmp, path)
            except OSError:
                os.rename(aside / path.name, path)  # the old folder back, as it was
                raise
        else:
            try:
                os.rename(tmp, path)
            except OSError:
                if replace or not path.exists():
                    raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        if aside is not None:
            shutil.rmtree(aside, ignore_errors=True)
