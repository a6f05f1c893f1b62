"""The torch side of Sparse4D-edge: the Sparse4Dv3 model, checkpoint loading and ONNX export.

The names below are imported on first use, so `import export.config` or `import export.cache`
does not load torch (a runtime-only install can read configs and find cached models).
"""

from __future__ import annotations

import importlib

_HOMES = {
    "CheckpointError": "checkpoint",
    "LoadReport": "checkpoint",
    "load_checkpoint": "checkpoint",
    "CLASS_NAMES": "config",
    "Sparse4DConfig": "config",
    "TorchEngine": "engine",
    "Sparse4D": "model",
    "build_model": "model",
}
__all__ = sorted(_HOMES)


def __getattr__(name: str):
    if name in _HOMES:
        value = getattr(importlib.import_module(f".{_HOMES[name]}", __name__), name)
        globals()[name] = value
        return value
    try:  # a submodule used as an attribute (export.head, export.ops, ...)
        return importlib.import_module(f".{name}", __name__)
    except ModuleNotFoundError as exc:
        if exc.name != f"{__name__}.{name}":
            raise
    raise AttributeError(f"module 'export' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_HOMES))
