"""InferenceEngine: what `runtime.Session` needs of an engine, as a typing.Protocol.

`runtime.Engine` (ONNX Runtime) and `export.TorchEngine` (torch eager) both satisfy it; so does
any other backend that offers these sizes and the three graphs on numpy arrays. Arrays are
float32 unless said otherwise; N = num_anchor, N_t = num_temp_instances, C = embed_dims,
F = the feature rows of all cameras and levels, K = num_cams.
"""

from __future__ import annotations

import os
from typing import Protocol, TypeAlias, runtime_checkable

import numpy as np

# A file or folder path as the runtime's functions take one: a str or a pathlib.Path (any os.PathLike).
StrPath: TypeAlias = "str | os.PathLike[str]"


@runtime_checkable
class InferenceEngine(Protocol):
    """The three graphs of Sparse4Dv3 and the sizes the Session sizes its buffers by."""

    @property
    def num_cams(self) -> int: ...

    @property
    def image_size(self) -> tuple[int, int]: ...  # network input (H, W)

    @property
    def class_names(self) -> tuple[str, ...]: ...

    @property
    def num_anchor(self) -> int: ...

    @property
    def num_temp_instances(self) -> int: ...

    @property
    def embed_dims(self) -> int: ...

    def encode(self, img: np.ndarray) -> np.ndarray:
        """img [1, K, 3, H, W] -> feature [1, F, C]."""
        ...

    def head_first(
        self,
        feature: np.ndarray,
        projection_mat: np.ndarray,
        image_wh: np.ndarray,
        camera_mask: np.ndarray | None = None,
    ) -> dict[str, np.ndarray]:
        """-> instance_feature [1, N, C], anchor [1, N, 11], classification [1, N, classes], quality [1, N, 2]."""
        ...

    def head_temporal(
        self,
        feature: np.ndarray,
        projection_mat: np.ndarray,
        image_wh: np.ndarray,
        cached_feature: np.ndarray,
        cached_anchor: np.ndarray,
        mask: np.ndarray,
        time_interval: np.ndarray,
        camera_mask: np.ndarray | None = None,
    ) -> dict[str, np.ndarray]:
        """As head_first, plus cached_feature [1, N_t, C], cached_anchor [1, N_t, 11], mask [1] bool, time_interval [1]."""
        ...
