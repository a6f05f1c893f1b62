"""runtime.manifest: the one home of a model folder's manifest.json. It reads, validates,
verifies and writes it, in one format.

    m = read_manifest(model_dir)                   # validated (steps 1 and 2 below); InputError naming the field
    verify_files(model_dir, m)                     # step 3
    update_manifest(model_dir, lambda m: m.update(training=record))  # read, change, validate, write atomically

Steps 1 to 3 of what is checked when a model folder loads are this module's; runtime.engine's
module docstring gives the whole sequence and its step 4. Each failure is a runtime.InputError
naming the file and the field (a missing manifest.json is FileNotFoundError):
1. manifest.json as a whole, before any graph is opened: strict JSON, format, a known
   version (2; version 1 folders, whose .data files had no hash, are refused with a request
   to re-export), runtime/schemas/manifest.schema.json, and the graph inputs/outputs against
   num_cams, image_size, num_anchor, num_temp_instances and class_names;
2. every file it names is a plain name inside the folder (no absolute path, no "..", no
   symlink that leads out) and a regular file, listed in "files";
3. the SHA-256 of every file in "files" (.onnx and .data) - on by default; Engine(verify=False)
   or SPARSE4D_VERIFY_MODEL=0 skips it (it reads every weight file once; its cost:
   docs/reliability.md#what-the-runtime-checks-when-it-loads-a-file).

The one format it writes (`manifest_text`): JSON with an indent of 2, no NaN or Infinity (a
manifest with one is refused before anything is written), a trailing newline. The reader takes
any strict JSON, so folders written before (no trailing newline, indent 1) load unchanged.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

from runtime.protocols import StrPath

from .atomic import write_text_atomic
from .decode import ANCHOR_DIM
from .errors import InputError, MissingFile
from .jsonio import json_text, read_json
from .schema import check, load_schema

MANIFEST_NAME = "manifest.json"  # its name in a model folder
MANIFEST_FORMAT = "sparse4d-edge-model"
MANIFEST_VERSIONS = (2,)  # the manifest versions this runtime reads
MAX_MANIFEST_BYTES = 16 << 20
VERIFY_ENV = "SPARSE4D_VERIFY_MODEL"  # "0": skip the SHA-256 check (Engine(verify=None) reads it)
GRAPHS = ("encoder", "head_first", "head_temporal")  # the graphs of a model folder, in the order they run
T = TypeVar("T")


def sha256_of(path: StrPath) -> str:
    """Hex SHA-256 of a file, read in 1 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def encoder_cameras(m: dict[str, Any]) -> int:
    """Cameras per encoder run: the manifest's "encoder_cameras" (absent: all num_cams at once)."""
    return int(m.get("encoder_cameras", m["num_cams"]))


def expected_io(m: dict[str, Any]) -> dict[str, dict[str, dict[str, tuple[list[Any], str]]]]:
    """graph -> "inputs"/"outputs" -> name -> (shape, dtype) that the runtime feeds and reads,
    from the manifest's sizes (C, the feature width, from the encoder's output)."""
    K, (H, W), rows = m["num_cams"], m["image_size"], m["num_feature_rows"]
    Ke = encoder_cameras(m)
    N, Nt, classes = m["num_anchor"], m["num_temp_instances"], len(m["class_names"])
    feature = m["graphs"]["encoder"]["outputs"].get("feature", {}).get("shape", [None] * 3)
    C = feature[2] if len(feature) == 3 and isinstance(feature[2], int) and feature[2] > 0 else "C >= 1"
    f32 = "float32"
    head_in = {
        "feature": ([1, rows, C], f32),
        "projection_mat": ([1, K, 4, 4], f32),
        "image_wh": ([1, K, 2], f32),
        "camera_mask": ([1, K], f32),
    }
    head_out = {
        "instance_feature": ([1, N, C], f32),
        "anchor": ([1, N, ANCHOR_DIM], f32),
        "classification": ([1, N, classes], f32),
        "quality": ([1, N, 2], f32),
    }
    temporal_in = dict(list(head_in.items())[:3])
    temporal_in.update(
        {
            "cached_feature": ([1, Nt, C], f32),
            "cached_anchor": ([1, Nt, ANCHOR_DIM], f32),
            "mask": ([1], "bool"),
            "time_interval": ([1], f32),
            "camera_mask": ([1, K], f32),
        }
    )
    return {
        "encoder": {"inputs": {"img": ([1, Ke, 3, H, W], f32)}, "outputs": {"feature": ([1, rows // K * Ke, C], f32)}},
        "head_first": {"inputs": head_in, "outputs": head_out},
        "head_temporal": {"inputs": temporal_in, "outputs": head_out},
    }


def _safe_file(model_dir: Path, field: str, name: str) -> Path:
    """model_dir / name, refused unless it is a regular file inside model_dir (no symlink out)."""
    p = Path(name)
    if p.is_absolute() or p.name != name or name in (".", "..") or "\\" in name or "\0" in name:
        raise InputError(field, f"expected a file name inside the model folder, got {name!r}")
    root = model_dir.resolve()
    path = model_dir / name
    try:
        real = path.resolve(strict=True)
    except (OSError, RuntimeError):
        raise InputError(field, f"expected the file {name!r} in the model folder, missing") from None
    if real.parent != root and root not in real.parents:
        raise InputError(field, f"expected a file inside the model folder, got {name!r} leading to {real}")
    if not real.is_file():
        raise InputError(field, f"expected {name!r} to be a regular file")
    return path


def manifest_path(
    model_dir: StrPath, field: str = "model_dir", error: Callable[[str], Exception] = MissingFile
) -> Path:
    """model_dir/manifest.json; `error` ("FIELD: no manifest.json in DIR (run sparse4d-export first)")
    when it is not a file, naming the argument that gave the folder."""
    path = Path(model_dir) / "manifest.json"
    if not path.is_file():
        raise error(f"{field}: no manifest.json in {model_dir} (run sparse4d-export first)")
    return path


def read_manifest(model_dir: StrPath) -> dict[str, Any]:
    """model_dir/manifest.json, validated as a whole (see the module docstring, steps 1 and 2);
    FileNotFoundError when there is none."""
    path = Path(model_dir) / MANIFEST_NAME
    manifest: dict[str, Any] = read_json(
        path, max_bytes=MAX_MANIFEST_BYTES, check=lambda m: check_manifest(m, model_dir)
    )
    return manifest


def check_manifest(m: Any, model_dir: StrPath) -> dict[str, Any]:
    """m, a parsed manifest of the folder model_dir, validated (steps 1 and 2 of the module docstring,
    after the strict JSON); InputError naming the field (not the file: read_manifest adds it)."""
    model_dir = Path(model_dir)
    if not isinstance(m, dict):
        raise InputError(None, f"expected a JSON object, got {type(m).__name__}")
    if m.get("format") != MANIFEST_FORMAT:
        raise InputError("format", f"expected {MANIFEST_FORMAT!r}, got {m.get('format')!r}")
    version = m.get("version")
    if type(version) is int and version == 1:
        raise InputError(
            "version",
            "expected 2, got 1: this folder was written by an older sparse4d-export "
            "whose manifest has no SHA-256 of the .data files; re-export it "
            "(sparse4d-export ... --out DIR)",
        )
    if type(version) is not int or version not in MANIFEST_VERSIONS:
        raise InputError(
            "version",
            f"expected one of {list(MANIFEST_VERSIONS)} (the versions this runtime reads), got {version!r}",
        )
    check(m, load_schema("manifest"))
    Ke = encoder_cameras(m)
    if m["num_cams"] % Ke != 0 or m["num_feature_rows"] % m["num_cams"] != 0:
        raise InputError(
            "encoder_cameras",
            f"expected a divisor of num_cams = {m['num_cams']} (and num_feature_rows = {m['num_feature_rows']} "
            f"divisible by num_cams), got {Ke}",
        )
    if m["num_temp_instances"] > m["num_anchor"]:
        raise InputError(
            "num_temp_instances", f"expected <= num_anchor = {m['num_anchor']}, got {m['num_temp_instances']}"
        )
    for graph, io in expected_io(m).items():
        for kind, want in io.items():
            got = m["graphs"][graph][kind]
            if list(got) != list(want):
                raise InputError(f"graphs.{graph}.{kind}", f"expected {list(want)}, got {list(got)}")
            for name, (shape, dtype) in want.items():
                field = f"graphs.{graph}.{kind}.{name}"
                if got[name]["shape"] != shape or got[name]["dtype"] != dtype:
                    raise InputError(
                        field, f"expected shape {shape} {dtype}, got {got[name]['shape']} {got[name]['dtype']}"
                    )
        g = m["graphs"][graph]
        if g["uses_custom_op"] and m["deformable"] != "custom":
            raise InputError(
                f"graphs.{graph}.uses_custom_op", f"expected false with deformable = {m['deformable']!r}, got true"
            )
        for key in ("file", "external_data"):
            if g[key] is not None:
                _safe_file(model_dir, f"graphs.{graph}.{key}", g[key])
            if g[key] is not None and g[key] not in m["files"]:
                raise InputError(f"graphs.{graph}.{key}", f'expected a file listed in "files", got {g[key]!r}')
        if m["files"][g["file"]] != g["sha256"]:
            raise InputError(f"graphs.{graph}.sha256", f"expected the SHA-256 of files[{g['file']!r}], got another")
    for name in m["files"]:
        _safe_file(model_dir, f"files[{name!r}]", name)
    return m


def verify_files(model_dir: StrPath, manifest: dict[str, Any]) -> None:
    """SHA-256 of every file in manifest["files"]; InputError naming the first that differs."""
    model_dir = Path(model_dir)
    for name, want in manifest["files"].items():
        got = sha256_of(model_dir / name)
        if got != want:
            raise InputError(
                f"files[{name!r}]",
                f"SHA-256 {got[:16]}... differs from manifest.json's {want[:16]}... "
                f"(the file changed after export: copy it again or re-export; "
                f"Engine(verify=False) or {VERIFY_ENV}=0 skips this check)",
                model_dir / name,
            )


def manifest_text(manifest: dict[str, Any]) -> str:
    """The one written form of a manifest: runtime.jsonio.json_text (JSON, indent 2, a trailing newline);
    InputError naming the field of a NaN or Infinity (strict JSON has neither)."""
    return json_text(manifest)


def write_manifest(model_dir: StrPath, manifest: dict[str, Any], validate: bool = True) -> None:
    """Write model_dir/manifest.json atomically (a reader sees the old file or the new one, whole).

    validate: check it first as read_manifest does (the files it names must be in the folder
    already); InputError naming the file and the field, and nothing is written. False: only the
    format (strict JSON: no NaN or Infinity).
    """
    path = Path(model_dir) / MANIFEST_NAME
    try:
        text = manifest_text(manifest)
        if validate:
            check_manifest(json.loads(text), model_dir)  # what the reader will see (lists, not tuples)
    except InputError as exc:
        raise exc.within(file=path) from None
    write_text_atomic(path, text, fsync=True)  # the text checked above, as jsonio.write_json writes it


def update_manifest(model_dir: StrPath, change: Callable[[dict[str, Any]], T], validate: bool = True) -> T:
    """Read model_dir/manifest.json, apply change(manifest) (it edits the dict in place), validate
    and write it back atomically; returns what `change` returns. An exception in `change` leaves
    the file as it was. validate: read it with read_manifest's checks and write it with
    write_manifest's (False: strict JSON only, for a record outside what read_manifest checks)."""
    path = Path(model_dir) / MANIFEST_NAME
    manifest = read_manifest(model_dir) if validate else read_json(path, max_bytes=MAX_MANIFEST_BYTES)
    if not isinstance(manifest, dict):
        raise InputError(None, f"expected a JSON object, got {type(manifest).__name__}", path)
    out = change(manifest)
    write_manifest(model_dir, manifest, validate)
    return out
