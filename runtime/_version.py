"""runtime.__version__: the installed distribution's version, else the checkout's pyproject.toml."""

from __future__ import annotations

import importlib.metadata
import re
from pathlib import Path

from .protocols import StrPath

DISTRIBUTION = "sparse4d-edge"
PYPROJECT = Path(__file__).resolve().parent.parent / "pyproject.toml"
UNKNOWN = "unknown"


def pyproject_version(path: StrPath | None = None) -> str:
    """The `version` of the [project] table of a pyproject.toml (default: the checkout's, PYPROJECT);
    "unknown" when the file or the key is missing."""
    try:
        text = Path(PYPROJECT if path is None else path).read_text(encoding="utf-8")
    except OSError:
        return UNKNOWN
    table = None
    for line in text.splitlines():
        header = re.match(r"\s*\[([^\]]+)\]\s*$", line)
        if header:
            table = header.group(1).strip()
            continue
        match = re.match(r'\s*version\s*=\s*["\']([^"\']+)["\']', line)
        if table == "project" and match:
            return match.group(1)
    return UNKNOWN


def package_version() -> str:
    """importlib.metadata's version of the sparse4d-edge distribution; pyproject_version() in a checkout
    that is not installed."""
    try:
        return importlib.metadata.version(DISTRIBUTION)
    except importlib.metadata.PackageNotFoundError:
        return pyproject_version()


__version__ = package_version()
