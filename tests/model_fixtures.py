"""Golden weights and models for the model-level tests (read from ../shared in place)."""

from __future__ import annotations

import functools
import importlib.util
import json

import numpy as np
import pytest

from golden import GOLDEN, require_golden

torch = pytest.importorskip("torch", reason="the model tests need the export extra (torch)")


@functools.lru_cache(maxsize=1)
def golden_state_dict() -> dict:
    """The 819 official keys under the golden weight rule (golden README §3), sha256-verified."""
    require_golden()
    spec = importlib.util.spec_from_file_location("golden_weights", GOLDEN / "golden_weights.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.golden_state_dict()


def image_size(set_name: str) -> tuple[int, int]:
    meta = json.loads((GOLDEN / "A" / "meta.json").read_text())
    return tuple(meta["sets"][set_name]["final_dim"])


@functools.cache
def golden_model(set_name: str, deformable_impl: str = "custom", strict_border: bool = True):
    import export

    torch.set_num_threads(1)
    cfg = export.Sparse4DConfig(
        image_size=image_size(set_name), deformable_impl=deformable_impl, strict_border=strict_border
    )
    model = export.build_model(cfg)
    export.load_checkpoint(model, golden_state_dict())
    return model


def load_frame(set_name: str, k: int, variant: str = "") -> dict:
    require_golden()
    with np.load(GOLDEN / set_name / f"frame_{k}{variant}.npz") as z:
        return {key: z[key] for key in z.files}


def exported_model_dir(exported_model, set_name: str, deformable: str, attention: str = "plain"):
    """The golden weights (saved once as an mmcv-style .pth) exported by the sparse4d-export CLI.

    exported_model: the conftest fixture (one export per argument list per test session).
    """
    ckpt = exported_model.root / "golden_checkpoint.pth"
    if not ckpt.exists():
        torch.save({"meta": {}, "state_dict": {k: torch.from_numpy(v) for k, v in golden_state_dict().items()}}, ckpt)
    h, w = image_size(set_name)
    extra = ("--attention", attention) if attention != "plain" else ()
    return exported_model("--checkpoint", ckpt, "--image-size", f"{h}x{w}", "--deformable", deformable, *extra)
