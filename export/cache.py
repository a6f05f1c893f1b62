"""The export cache: one exported model folder per model spec, reused while its manifest matches.

A `ModelSpec` is what an export must be: the model config, the weights (untrained with a
seed, or a checkpoint by its SHA-256), the deformable mode, the opset and a digest of the
export code and exporter versions. Its `key` names the folder:

    spec = ModelSpec.untrained(Sparse4DConfig(image_size=(64, 192)), seed=0)
    model_dir, exported = ensure_model(spec, cache_root() / spec.key)

`ensure_model` reuses a folder whose manifest matches the spec and whose files hash as the
manifest says (runtime.manifest's own checks), else exports into a sibling temp folder and
renames it into place (atomic: an interrupted export leaves nothing behind). The folder is
a plain `sparse4d-export` output, so `runtime.Engine(model_dir)` loads it.

Used by sparse4d-demo (runtime.apps.demo) and sparse4d-fps (benchmarks.fps); the default
root is ~/.cache/sparse4d-edge/models ($XDG_CACHE_HOME honoured).
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.metadata
import json
import logging
import os
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

from runtime.errors import InputError, Sparse4DError
from runtime.jsonio import atomic_dir
from runtime.manifest import MANIFEST_FORMAT, read_manifest, sha256_of, verify_files

OPSET = 18
# export/*.py files that do not shape an exported model (the command line, this cache); training is in export/train/.
NOT_IN_DIGEST = {"cache.py", "cli.py"}
# What a model folder written here may hold; a folder with anything else is not ours to replace.
MODEL_DIR_FILES = {
    "manifest.json",
    "encoder.onnx",
    "head_first.onnx",
    "head_temporal.onnx",
    "encoder.onnx.data",
    "head_first.onnx.data",
    "head_temporal.onnx.data",
}


class CacheError(Sparse4DError):
    """A cache folder that cannot be used or replaced (the message names it)."""


def cache_root() -> Path:
    """~/.cache/sparse4d-edge/models, or $XDG_CACHE_HOME/sparse4d-edge/models."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "sparse4d-edge" / "models"


def export_code_digest() -> str:
    """sha256 over the export package's model and export sources and the exporter versions:
    a change to any of them invalidates the cache. (NOT_IN_DIGEST and the training code are not part of it;
    the versions come from the installed metadata, so no torch is imported.)"""
    h = hashlib.sha256()
    here = Path(__file__).resolve().parent
    for path in sorted(here.glob("*.py")):
        if path.name not in NOT_IN_DIGEST:
            h.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    for dist in ("torch", "onnx", "onnxscript"):  # read from the installed metadata: torch is not imported
        h.update(f"{dist} {_version(dist)}\0".encode())
    return h.hexdigest()


def _version(dist: str) -> str:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return "absent"


@dataclass(frozen=True)
class ModelSpec:
    """What an exported model must be.

    config:     Sparse4DConfig.to_dict() (JSON-normalised)
    weights:    {"random_init": True, "seed": s} or {"sha256": hex, "path": p} (path is not part of the key)
    deformable: "custom" | "gridsample" (export.config.DEFORMABLE_IMPLS)
    opset:      ONNX opset
    code:       export_code_digest()
    attention:  "plain" | "fused" (export.config.ATTENTION_IMPLS)
    """

    config: dict
    weights: dict
    deformable: str = "custom"
    opset: int = OPSET
    code: str = ""
    attention: str = "plain"

    @classmethod
    def untrained(
        cls, cfg, seed: int = 0, deformable: str = "custom", opset: int = OPSET, attention: str = "plain"
    ) -> ModelSpec:
        """Deterministic untrained weights (export.weights.deterministic_state_dict with `seed`)."""
        return cls(
            _normalised(cfg.to_dict()),
            {"random_init": True, "seed": int(seed)},
            deformable,
            opset,
            export_code_digest(),
            attention,
        )

    @classmethod
    def from_checkpoint(cls, cfg, checkpoint, deformable: str = "custom", opset: int = OPSET) -> ModelSpec:
        """The weights of the checkpoint file (identified by its SHA-256)."""
        weights = {"sha256": sha256_of(checkpoint), "path": os.path.abspath(checkpoint)}
        return cls(_normalised(cfg.to_dict()), weights, deformable, opset, export_code_digest())

    @property
    def key(self) -> str:
        """16 hex digits naming the cache folder."""
        w = {k: v for k, v in self.weights.items() if k != "path"}
        blob = json.dumps(
            {
                "config": self.config,
                "weights": w,
                "deformable": self.deformable,
                "opset": self.opset,
                "code": self.code,
                **({"attention": self.attention} if self.attention != "plain" else {}),
            },
            sort_keys=True,
        )
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    @property
    def untrained_weights(self) -> bool:
        return bool(self.weights.get("random_init"))

    def origin(self, exported_by: str) -> dict:
        """The manifest's "checkpoint" entry for this spec."""
        return {**self.weights, "exported_by": exported_by, "export_code_sha256": self.code}


def _normalised(d: dict) -> dict:
    return json.loads(json.dumps(d))


def manifest_mismatch(model_dir, spec: ModelSpec) -> str | None:
    """None if model_dir holds the model of `spec` with intact files, else why not (one phrase)."""
    model_dir = Path(model_dir)
    if not (model_dir / "manifest.json").is_file():
        return "no manifest.json"
    try:
        m = read_manifest(model_dir)
    except InputError as exc:
        return f"manifest.json does not load ({exc.field or 'file'})"
    if m.get("format") != MANIFEST_FORMAT:
        return "manifest.json of another format"
    if m.get("config") != spec.config:
        return "another model configuration"
    if m.get("deformable") != spec.deformable or m.get("opset") != spec.opset:
        return "another deformable mode or opset"
    if m.get("attention", "plain") != spec.attention:
        return "another attention core"
    ck = m.get("checkpoint") or {}
    if ck.get("export_code_sha256") != spec.code:
        return "exported by other export code"
    if spec.untrained_weights:
        if not ck.get("random_init") or ck.get("seed") != spec.weights["seed"]:
            return "other weights"
    elif ck.get("sha256") != spec.weights["sha256"]:
        return "another checkpoint"
    try:
        verify_files(model_dir, m)
    except (InputError, OSError):
        return "a graph or weights file missing or changed"
    return None


@contextlib.contextmanager
def quiet_exporter():
    """Silence the exporter's chatter (torchvision-missing notices, deprecation warnings, dynamo logs)."""
    loggers = [logging.getLogger(n) for n in ("torch.onnx", "torch.export", "torch._dynamo", "onnxscript")]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        for lg, lv in zip(loggers, levels):
            lg.setLevel(lv)


def build_weights(spec: ModelSpec, checkpoint=None, progress=print):
    """The torch model of `spec` with its weights loaded (checkpoint: the file of a from_checkpoint spec)."""
    from .checkpoint import load_checkpoint
    from .config import Sparse4DConfig
    from .model import build_model
    from .weights import deterministic_state_dict

    model = build_model(Sparse4DConfig.from_dict(spec.config))
    if spec.untrained_weights:
        load_checkpoint(model, deterministic_state_dict(model, spec.weights["seed"]))
    else:
        path = checkpoint or spec.weights.get("path")
        progress(f"[export] loading checkpoint {path}")
        for problem in load_checkpoint(model, path).problems():
            progress(f"[export] warning: {problem}")
    return model


def export_into(
    model_dir, spec: ModelSpec, model=None, checkpoint=None, exported_by: str = "export.cache", progress=print
) -> Path:
    """Export the model of `spec` into model_dir, atomically (a sibling temp folder, then a rename).

    model: the torch model with its weights (built from the spec when None).
    """
    import torch

    from .onnx_export import export_model

    model_dir = Path(model_dir)
    if model is None:
        model = build_weights(spec, checkpoint, progress)
    torch.set_num_threads(max(1, os.cpu_count() or 1))
    with atomic_dir(model_dir) as tmp, quiet_exporter():
        export_model(
            model,
            tmp,
            deformable=spec.deformable,
            opset=spec.opset,
            attention=spec.attention,
            checkpoint=spec.origin(exported_by),
            progress=progress,
        )
    return model_dir


def replaceable(model_dir) -> None:
    """CacheError unless model_dir is absent or a folder holding only model files (safe to replace)."""
    model_dir = Path(model_dir)
    if not model_dir.exists():
        return
    extra = sorted(p.name for p in model_dir.iterdir()) if model_dir.is_dir() else [model_dir.name]
    extra = [name for name in extra if name not in MODEL_DIR_FILES] if model_dir.is_dir() else extra
    if extra:
        raise CacheError(
            f"{model_dir} is not a model folder the cache may replace (it holds "
            f"{', '.join(extra[:3])}); choose another --cache-dir"
        )


def ensure_model(
    spec: ModelSpec, model_dir, checkpoint=None, exported_by: str = "export.cache", progress=print
) -> tuple[Path, bool]:
    """(model_dir, exported): model_dir holds the model of `spec`, reused or exported now."""
    model_dir = Path(model_dir)
    why = manifest_mismatch(model_dir, spec)
    if why is None:
        progress(f"[cache] reusing the exported model in {model_dir}")
        return model_dir, False
    replaceable(model_dir)
    if model_dir.exists():
        progress(f"[cache] {model_dir} holds a different model ({why}): exporting again")
    h, w = spec.config["image_size"]
    progress(
        f"[export] exporting {'untrained weights' if spec.untrained_weights else 'the checkpoint'} at {h}x{w}, "
        f"{spec.config['num_cams']} cameras, {spec.deformable} into {model_dir} (once; about 1-3 min at 256x704 "
        "on 2 cores)"
    )
    t0 = time.perf_counter()
    export_into(model_dir, spec, checkpoint=checkpoint, exported_by=exported_by, progress=progress)
    progress(f"[export] model ready in {model_dir} ({time.perf_counter() - t0:.0f} s)")
    return model_dir, True


def _ensure_in_child(spec_fields: dict, model_dir: str, exported_by: str) -> None:
    ensure_model(ModelSpec(**spec_fields), model_dir, exported_by=exported_by, progress=lambda m: print(m, flush=True))


def ensure_model_in_subprocess(
    spec: ModelSpec, model_dir, exported_by: str = "export.cache", progress=print
) -> tuple[Path, bool]:
    """ensure_model, with any export in a spawned child process (so the exporter's memory
    stays out of this process: the benchmark reads its RSS)."""
    import multiprocessing
    from dataclasses import asdict

    model_dir = Path(model_dir)
    if manifest_mismatch(model_dir, spec) is None:
        progress(f"[cache] reusing the exported model in {model_dir}")
        return model_dir, False
    replaceable(model_dir)
    child = multiprocessing.get_context("spawn").Process(
        target=_ensure_in_child, args=(asdict(spec), str(model_dir), exported_by)
    )
    child.start()
    child.join()
    if child.exitcode != 0:
        raise RuntimeError(f"exporting into {model_dir} failed (exit code {child.exitcode})")
    why = manifest_mismatch(model_dir, spec)
    if why is not None:
        raise RuntimeError(f"the export left no finished model in {model_dir} ({why})")
    return model_dir, True
