"""The model a fleet run ships to its workers: the files of the model folder through Ray's object store,
written once per node under $SPARSE4D_FLEET_CACHE (default: <node temp dir>/sparse4d-fleet), keyed by
the manifest's sha256, each file checked against the manifest's sha256."""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

from runtime.errors import InputError
from runtime.jsonio import atomic_dir
from runtime.manifest import manifest_path, read_manifest, sha256_of, verify_files

from .. import UsageError

MODEL_CACHE_ENV = "SPARSE4D_FLEET_CACHE"  # where a node keeps shipped models: <root>/model-<sha256[:16]>
MODEL_CACHE = "sparse4d-fleet"  # the default root, under the node's temp dir


def model_files(model_dir, check: bool = True) -> tuple[dict[str, Path], str]:
    """The files of an exported model folder -> ({relative name: path}, key).

    The names are manifest.json and every file its "files" table lists; key is the sha256 of
    manifest.json (which records the sha256 of every other file), so equal keys mean equal models.
    The manifest is validated by the runtime's own `read_manifest` (names inside the folder, the
    files present); check: also verify each file against its sha256 (`verify_files`), so a damaged
    file is refused before Ray starts (InputError naming the file).
    """
    model_dir = Path(model_dir)
    manifest_file = manifest_path(model_dir, "model_dir", UsageError)
    try:
        manifest = read_manifest(model_dir)
        if check:
            verify_files(model_dir, manifest)
    except InputError as e:
        raise UsageError(f"model_dir: {e}") from None
    files = {"manifest.json": manifest_file, **{name: model_dir / name for name in manifest["files"]}}
    return files, sha256_of(manifest_file)


def _sha256_bytes(data) -> str:
    return hashlib.sha256(data).hexdigest()


def materialise_model(key: str, fetch: Callable[[str], bytes], names: list[str], root=None) -> Path:
    """Write the shipped model once per node: <root>/model-<key[:16]>/.

    root: default $SPARSE4D_FLEET_CACHE, else <the node's temp dir>/sparse4d-fleet.

    fetch(name) returns the bytes of one file. Every file but manifest.json is checked against
    the sha256 the manifest lists (ValueError naming the file on mismatch). The folder appears
    atomically (written beside it, then renamed), so concurrent actors on one node are safe.
    """
    root = Path(root or os.environ.get(MODEL_CACHE_ENV) or Path(tempfile.gettempdir()) / MODEL_CACHE)
    target = root / f"model-{key[:16]}"
    if (target / "manifest.json").is_file():
        return target
    with atomic_dir(target, replace=False) as tmp:  # another actor of this node may finish first: its folder is kept
        manifest_bytes = fetch("manifest.json")
        if _sha256_bytes(manifest_bytes) != key:
            raise ValueError(
                f"manifest.json: expected sha256 {key}, got {_sha256_bytes(manifest_bytes)} after transfer"
            )
        expected = json.loads(manifest_bytes)["files"]
        for name in names:
            if name == "manifest.json":
                continue
            data = fetch(name)
            got = _sha256_bytes(data)
            if got != expected[name]:
                raise ValueError(f"model_dir: {name}: expected sha256 {expected[name]} (manifest.json), got {got}")
            (tmp / name).parent.mkdir(parents=True, exist_ok=True)
            (tmp / name).write_bytes(data)
            del data
        (tmp / "manifest.json").write_bytes(manifest_bytes)  # last: its presence marks a complete folder
    return target
