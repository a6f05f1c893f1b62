"""Atomic file output: write beside the target, then rename over it.

    with atomic_path(out / "results.json") as tmp:
        tmp.write_text(text)            # any writer: np.savez, torch.save, cv2.imwrite, csv ...

A reader never sees a half-written file, whatever kills the writer: the temporary file (a
hidden name beside the target, unique per process) replaces the target with os.replace only
when the block succeeds, and is removed when it fails.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from .protocols import StrPath


@contextmanager
def atomic_path(path: StrPath, fsync: bool = False, keep_suffix: bool = False) -> Iterator[Path]:
    """A temporary path beside `path`, os.replace'd onto `path` when the block ends without an
    exception. fsync: flush the file to disk before the rename (for files that must survive a
    power cut). The temporary name is `.<name>.tmp<pid>`, which no `*.json`-style listing takes
    for a finished file; keep_suffix=True ends it with the target's suffix instead, for writers
    that choose the format by the extension (cv2.imwrite)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if keep_suffix:
        tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")
    else:
        tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        yield tmp
        if fsync:
            with open(tmp, "rb") as f:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_text_atomic(path: StrPath, text: str, fsync: bool = False) -> None:
    """Write `text` to `path` atomically."""
    with atomic_path(path, fsync) as tmp:
        tmp.write_text(text)
