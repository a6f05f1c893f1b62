"""TorchEngine: the torch backend with the same interface as `runtime.Engine`.

Inputs and outputs are numpy arrays, so `runtime.Session` runs unchanged on either.
"""

from __future__ import annotations

import numpy as np
import torch

from .model import HEAD_OUTPUTS, HeadFirst, HeadTemporal, Sparse4D


def _tensor(x) -> torch.Tensor:
    """numpy -> tensor without a copy, unless the array is read-only."""
    x = np.asarray(x)
    return torch.from_numpy(x if x.flags.writeable else x.copy())


class TorchEngine:
    """Runs the encoder and the two head variants (first frame, temporal) eagerly."""

    def __init__(self, model: Sparse4D, threads: int | None = None):
        self.model = model.eval()
        self.config = model.cfg
        if threads is not None:
            torch.set_num_threads(threads)
        self._head_first = HeadFirst(model)
        self._head_temporal = HeadTemporal(model)

    @property
    def num_cams(self) -> int:
        return self.config.num_cams

    @property
    def image_size(self) -> tuple[int, int]:
        return self.config.image_size

    @property
    def class_names(self) -> tuple[str, ...]:
        return self.config.class_names

    @property
    def num_anchor(self) -> int:
        return self.config.num_anchor

    @property
    def num_temp_instances(self) -> int:
        return self.config.num_temp_instances

    @property
    def embed_dims(self) -> int:
        return self.config.embed_dims

    @torch.inference_mode()
    def encode(self, img: np.ndarray) -> np.ndarray:
        """img [1, K, 3, H, W] float32 -> feature [1, F, 256] float32."""
        return self.model.encode(_tensor(img)).numpy()

    def _camera_mask(self, camera_mask) -> np.ndarray:
        return np.ones((1, self.num_cams), np.float32) if camera_mask is None else camera_mask

    @torch.inference_mode()
    def head_first(self, feature, projection_mat, image_wh, camera_mask=None) -> dict[str, np.ndarray]:
        """-> instance_feature [1, 900, 256], anchor [1, 900, 11], classification [1, 900, 10], quality [1, 900, 2].

        camera_mask [1, K] float32 (None: every camera present).
        """
        args = (feature, projection_mat, image_wh, self._camera_mask(camera_mask))
        out = self._head_first(*(_tensor(x) for x in args))
        return {k: v.numpy() for k, v in zip(HEAD_OUTPUTS, out)}

    @torch.inference_mode()
    def head_temporal(
        self, feature, projection_mat, image_wh, cached_feature, cached_anchor, mask, time_interval, camera_mask=None
    ) -> dict[str, np.ndarray]:
        """As head_first, plus cached_feature [1, 600, 256], cached_anchor [1, 600, 11], mask [1] bool, time_interval [1]."""
        args = (
            feature,
            projection_mat,
            image_wh,
            cached_feature,
            cached_anchor,
            mask,
            time_interval,
            self._camera_mask(camera_mask),
        )
        out = self._head_temporal(*(_tensor(x) for x in args))
        return {k: v.numpy() for k, v in zip(HEAD_OUTPUTS, out)}
