"""The shipped default's training weights: what `sparse4d-train --init default` starts from.

A weights-only checkpoint keeps what `--init` and `sparse4d-export` read from a sparse4d-train
checkpoint (`format`, `version`, `config`, `train_config`, `seed`, `iteration`, `state_dict` in
fp32) and drops the optimizer, the banks, the sampler and the generators, which only `--resume`
needs. `python -m export.ship_default` writes it beside the embedded default model.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from runtime.atomic import atomic_path

from .trainer import CHECKPOINT_FORMAT, TrainError

DEFAULT_WEIGHTS = Path(__file__).resolve().parents[1] / "models" / "default.pth"
MAX_WEIGHTS_BYTES = 25 * 1000 * 1000
WEIGHTS_KEYS = ("format", "version", "config", "train_config", "seed", "iteration")
INIT_DEFAULT = "default"


def weights_only(ckpt: dict) -> dict:
    """A sparse4d-train checkpoint -> the same weights without the training state (`weights_only`: True).

    Floating-point tensors are stored as contiguous fp32 copies; integer buffers keep their type.
    """
    if ckpt.get("format") != CHECKPOINT_FORMAT or not isinstance(ckpt.get("state_dict"), dict):
        raise TrainError(f"checkpoint: expected a {CHECKPOINT_FORMAT} checkpoint with a state_dict")
    sd = {
        k: (v.detach().float() if v.is_floating_point() else v.detach()).contiguous().clone()
        for k, v in ckpt["state_dict"].items()
    }
    return {**{k: ckpt[k] for k in WEIGHTS_KEYS if k in ckpt}, "state_dict": sd, "weights_only": True}


def write_weights(ckpt: dict, path: os.PathLike | str, max_bytes: int = MAX_WEIGHTS_BYTES) -> int:
    """Write weights_only(ckpt) to path atomically -> its size in bytes.

    Raises TrainError (and writes nothing) when the file would exceed max_bytes.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        torch.save(weights_only(ckpt), tmp)
        size = os.path.getsize(tmp)
        if size > max_bytes:
            raise TrainError(f"weights: {size / 1e6:.1f} MB, over the limit of {max_bytes / 1e6:g} MB")
    return size


def resolve_init(value: str) -> Path:
    """--init's value -> a checkpoint path: 'default' is the shipped default's weights (DEFAULT_WEIGHTS)."""
    if value != INIT_DEFAULT:
        return Path(value)
    if not DEFAULT_WEIGHTS.is_file():
        raise TrainError(f"--init default: this install ships no default weights ({DEFAULT_WEIGHTS} is missing)")
    return DEFAULT_WEIGHTS
