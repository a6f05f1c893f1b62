"""The embedded default model: a trained `tiny` Sparse4Dv3 shipped inside the runtime package.

    from runtime import default_model_dir
    model_dir = default_model_dir()        # pathlib.Path, or None when this install ships none

The folder is runtime/models/default/ (manifest.json + the ONNX graphs, as sparse4d-export writes
them), installed with the package by `pip install .` and used in place by an editable install.
`python -m export.ship_default` writes it from a sparse4d-train checkpoint and adds the manifest's
"training" record (command, data seed and split, iterations, wall time, CPU, validation metrics).
"""

from __future__ import annotations

from pathlib import Path

DEFAULT_MODEL_DIR = Path(__file__).resolve().parent / "models" / "default"
MAX_SHIPPED_BYTES = 40 * 1000 * 1000  # all files of the shipped folder together


def default_model_dir() -> Path | None:
    """The shipped model folder, or None when this install has none (no manifest.json there).

    Only presence is checked here; runtime.Engine checks the manifest and the file hashes.
    """
    return DEFAULT_MODEL_DIR if (DEFAULT_MODEL_DIR / "manifest.json").is_file() else None


def training_record(manifest: dict) -> dict | None:
    """manifest["training"] (written by export.ship_default), or None for a model without one."""
    record = manifest.get("training")
    return record if isinstance(record, dict) else None


def trained_caption(manifest: dict | None) -> str:
    """'TRAINED (tiny, 2000 iterations)' for a model with a training record, else 'UNTRAINED' or
    'TRAINED (checkpoint)' from the manifest's checkpoint record."""
    if manifest is None:
        return "UNTRAINED"
    record = training_record(manifest)
    if record is not None:
        return f"TRAINED ({record['preset']}, {record['iterations']} iterations)"
    origin = manifest.get("checkpoint") or {}
    return "UNTRAINED" if origin.get("random_init") else "TRAINED (checkpoint)"
