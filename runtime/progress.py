"""The one progress-bar fallback of the tools: a tqdm bar where tqdm is installed, else nothing.

bar = progress_bar(total, "scene 0/3")     # None: not wanted, or no tqdm: the caller prints lines
"""

from __future__ import annotations

import sys
from typing import Any


def progress_bar(total: int, desc: str, unit: str = "frame", wanted: bool = True, **options: Any) -> Any:
    """A tqdm bar on stderr of `total` units (options: more tqdm keywords, e.g. initial, dynamic_ncols),
    or None when not wanted or tqdm is not installed (tqdm is optional: the train extra brings it)."""
    if not wanted:
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=total, unit=unit, desc=desc, file=sys.stderr, **options)
