"""Access to the official golden frames in ../shared/golden (read in place, never copied).

Tests call ``frame(set_name, k)``; it skips the test when ../shared is absent.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pytest

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
GOLDEN = SHARED / "golden"
NUM_FRAMES = {"A": 4, "B": 3}

# The keys the host-side tests need; the FPN maps and images are never decompressed.
_KEYS = (
    "timestamp",
    "T_global",
    "bank_get_temp_anchor",
    "bank_get_mask",
    "bank_get_time_interval",
    "prediction",
    "classification_L5",
    "quality_L5",
    "instance_id",
    "topk_cache_index",
    "bank_cached_anchor",
    "bank_confidence",
    "bank_temp_confidence",
    "bank_instance_id",
    "bank_prev_id",
    "res_boxes_3d",
    "res_scores_3d",
    "res_cls_scores",
    "res_labels_3d",
    "res_instance_ids",
)


def require_golden() -> Path:
    if not GOLDEN.is_dir():
        pytest.skip(f"golden data absent: {GOLDEN} (the tests read ../shared/golden in place)")
    return GOLDEN


@functools.cache
def _load(set_name: str, k: int) -> dict:
    with np.load(GOLDEN / set_name / f"frame_{k}.npz") as z:
        arrays = {key: z[key] for key in _KEYS if key in z.files}
    for a in arrays.values():
        a.flags.writeable = False  # shared between tests through the cache
    return arrays


def frame(set_name: str, k: int) -> dict:
    """The stored arrays of frame ``k`` of set ``set_name`` ("A" or "B"); skips if absent."""
    require_golden()
    return _load(set_name, k)


def head_outputs(f: dict, instance_feature: np.ndarray) -> dict:
    """The final-layer head outputs of a golden frame, as the engine returns them ([1, 900, ...]).

    The final features are not stored, so the caller provides ``instance_feature`` [1, 900, 256].
    """
    return {
        "instance_feature": instance_feature,
        "anchor": f["prediction"][-1],
        "classification": f["classification_L5"],
        "quality": f["quality_L5"],
    }


def bank_state(f: dict, cached_feature: np.ndarray) -> dict:
    """An ``InstanceBank.state_dict()`` equal to the official bank after frame ``f``.

    The cached features are not part of the check data, so the caller provides them [600, 256].
    """
    return {
        "has_cache": np.array(True),
        "timestamp": np.array(f["timestamp"][0], dtype=np.float64),
        "lidar2global": f["T_global"],
        "cached_feature": cached_feature,
        "cached_anchor": f["bank_cached_anchor"][0],
        "confidence": f["bank_confidence"][0],
        "temp_confidence": f["bank_temp_confidence"][0],
        "instance_id": f["bank_instance_id"][0],
        "next_id": np.array(f["bank_prev_id"], dtype=np.int64),
    }
