"""Deterministic untrained weights, for tests, the demo and the benchmark.

Speed does not depend on weight values, but the share of key points that land inside the
images does, so anchors are spread like nuScenes k-means anchors (x, y within ±50 m,
car-like sizes) and the refine scale is kept small so boxes stay near their anchors.
"""

from __future__ import annotations

import zlib

import numpy as np
import torch
from torch import nn

from .config import FIX_SCALE


def _value(key: str, shape: tuple, seed: int, num_classes: int) -> np.ndarray:
    rng = np.random.default_rng([seed, zlib.crc32(key.encode())])
    if key.endswith("num_batches_tracked"):
        return np.array(0, dtype=np.int64)
    if key.endswith("running_var"):
        v = rng.uniform(0.5, 1.5, shape)
    elif key.endswith("running_mean"):
        v = rng.normal(0.0, 0.1, shape)
    elif key.endswith(".scale"):
        v = 0.15 * (1.0 + rng.normal(0.0, 0.1, shape))
    elif key.endswith("bias"):
        v = rng.normal(0.0, 0.02, shape) + (-3.5 if ".cls_layers.6." in key else 0.0)
    elif len(shape) == 1 and key.endswith(".weight"):
        v = 1.0 + rng.normal(0.0, 0.1, shape)
    elif key.endswith("instance_feature"):
        v = np.zeros(shape)  # as in official checkpoints
    else:
        fan_in = int(np.prod(shape[1:])) if len(shape) > 1 else shape[-1]
        v = rng.normal(0.0, 1.0, shape) / np.sqrt(fan_in)
    return v.astype(np.float32)


def _anchors(n: int, seed: int) -> np.ndarray:
    """[n, 11] (x, y, z, log w, log l, log h, sin, cos, vx, vy, vz)."""
    rng = np.random.default_rng([seed, 900])
    xy = rng.uniform(-50, 50, (n, 2))
    z = rng.uniform(-2, 1, (n, 1))
    size = np.log([1.9, 4.5, 1.7]) + rng.normal(0, 0.2, (n, 3))
    yaw = rng.uniform(-np.pi, np.pi, (n, 1))
    return np.concatenate([xy, z, size, np.sin(yaw), np.cos(yaw), np.zeros((n, 3))], 1).astype(np.float32)


def deterministic_state_dict(model: nn.Module, seed: int = 0) -> dict[str, torch.Tensor]:
    """Every key of `model.state_dict()` from a fixed rule; the same seed gives the same bits."""
    out = {}
    for key, ref in model.state_dict().items():
        shape = tuple(ref.shape)
        if key == "head.instance_bank.anchor":
            v = _anchors(shape[0], seed)
        elif key.endswith("kps_generator.fix_scale"):
            v = np.asarray(FIX_SCALE, dtype=np.float32)
        elif key.endswith("anchor_handler.fix_scale"):
            v = np.zeros(shape, dtype=np.float32)
        else:
            v = _value(key, shape, seed, 10)
        out[key] = torch.from_numpy(v)
    return out
