"""The Sparse4Dv3 detector: `img_backbone` (ResNet), `img_neck` (FPN) and `head`."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from runtime.engine import HEAD_OUTPUTS  # noqa: F401 - the head graphs' output names (export.engine uses them too)

from .backbone import FPN, ResNet, flatten_feature_maps
from .config import Sparse4DConfig
from .head import Sparse4DHead, TemporalInputs


class Sparse4D(nn.Module):
    def __init__(self, cfg: Sparse4DConfig):
        super().__init__()
        self.cfg = cfg
        self.img_backbone = ResNet(
            cfg.backbone_block, cfg.backbone_layers, cfg.backbone_widths, cfg.backbone_out_stages
        )
        self.img_neck = FPN(cfg.backbone_channels, cfg.embed_dims)
        self.head = Sparse4DHead(cfg)

    def feature_maps(self, img: Tensor) -> list[Tensor]:
        """img [bs, K, 3, H, W] (normalised) -> L maps [bs, K, C, h, w]."""
        bs, K = img.shape[:2]
        maps = self.img_neck(self.img_backbone(img.flatten(0, 1)))
        return [m.reshape(bs, K, *m.shape[1:]) for m in maps]

    def encode(self, img: Tensor) -> Tensor:
        """img [bs, K, 3, H, W] -> mc_ms_feat [bs, F, 256] (docs/model.md#the-feature-layout)."""
        return flatten_feature_maps(self.feature_maps(img))


class Encoder(nn.Module):
    """The `encoder.onnx` graph: img [1, K, 3, H, W] -> feature [1, F, 256]."""

    def __init__(self, model: Sparse4D):
        super().__init__()
        self.model = model

    def forward(self, img: Tensor) -> Tensor:
        return self.model.encode(img)


class HeadFirst(nn.Module):
    """The `head_first.onnx` graph: no temporal inputs, Δt = default_time_interval.

    camera_mask [1, K] float32: 1 for a camera with an image, 0 for a missing one.
    """

    def __init__(self, model: Sparse4D):
        super().__init__()
        self.head = model.head

    def forward(self, feature: Tensor, projection_mat: Tensor, image_wh: Tensor, camera_mask: Tensor):
        dt = torch.full((feature.shape[0],), self.head.cfg.default_time_interval, dtype=feature.dtype)
        out = self.head(feature, projection_mat, image_wh, dt, camera_mask=camera_mask)
        return tuple(out[k] for k in HEAD_OUTPUTS)


class HeadTemporal(nn.Module):
    """The `head_temporal.onnx` graph: 600 cached instances, projected anchors, mask, Δt."""

    def __init__(self, model: Sparse4D):
        super().__init__()
        self.head = model.head

    def forward(
        self,
        feature: Tensor,
        projection_mat: Tensor,
        image_wh: Tensor,
        cached_feature: Tensor,
        cached_anchor: Tensor,
        mask: Tensor,
        time_interval: Tensor,
        camera_mask: Tensor,
    ):
        out = self.head(
            feature,
            projection_mat,
            image_wh,
            time_interval,
            TemporalInputs(cached_feature, cached_anchor, mask),
            camera_mask=camera_mask,
        )
        return tuple(out[k] for k in HEAD_OUTPUTS)


def build_model(config: Sparse4DConfig | None = None) -> Sparse4D:
    """The model in eval mode, with zero parameters until `load_checkpoint`."""
    model = Sparse4D(config or Sparse4DConfig())
    return model.eval()
