"""Image encoder: mmdet ResNet (ResNet-50 Bottlenecks or ResNet-18-style BasicBlocks) and FPN
(docs/model.md#the-encoder-resnet-fpn).

Module attribute names are the checkpoint keys (`img_backbone.layer1.0.downsample.0`,
`img_neck.lateral_convs.0.conv`), so loading needs no renaming table.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class Bottleneck(nn.Module):
    """ResNet bottleneck, "pytorch" style: the stride sits in the 3x3 conv."""

    expansion = 4

    def __init__(self, in_ch: int, planes: int, stride: int):
        super().__init__()
        out_ch = planes * self.expansion
        self.conv1 = nn.Conv2d(in_ch, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride=stride, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, out_ch, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(out_ch)
        self.downsample = None
        if stride != 1 or in_ch != out_ch:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_ch, out_ch, 1, stride=stride, bias=False), nn.BatchNorm2d(out_ch)
            )

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = F.relu(self.bn1(self.conv1(x)))
        out = F.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return F.relu(out + identity)


class BasicBlock(nn.Module):
    """ResNet-18/34 basic block: two 3x3 convs, the stride in the first."""

    expansion = 1

    def __init__(self, in_ch: int, planes: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, planes, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = None
        if stride != 1 or in_ch != planes:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_ch, planes, 1, stride=stride, bias=False), nn.BatchNorm2d(planes)
            )

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = F.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return F.relu(out + identity)


BLOCKS: dict[str, type[Bottleneck] | type[BasicBlock]] = {"bottleneck": Bottleneck, "basic": BasicBlock}


class ResNet(nn.Module):
    """[N, 3, H, W] -> the outputs of the stages in `out_stages` (stage i at stride 4 * 2**i).

    block "bottleneck", layers (3, 4, 6, 3), widths (64, 128, 256, 512) is ResNet-50 (C2..C5 with
    256/512/1024/2048 channels); "basic" with (2, 2, 2, 2) is ResNet-18. The stem has widths[0]
    channels. Stages after the last one in `out_stages` are not built.
    """

    def __init__(
        self, block: str = "bottleneck", layers=(3, 4, 6, 3), widths=(64, 128, 256, 512), out_stages=(0, 1, 2, 3)
    ):
        super().__init__()
        cls = BLOCKS[block]
        self.out_stages = tuple(out_stages)
        self.conv1 = nn.Conv2d(3, widths[0], 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(widths[0])
        in_ch = widths[0]
        self.num_stages = max(self.out_stages) + 1
        for i in range(self.num_stages):
            stride = 1 if i == 0 else 2
            blocks = []
            for b in range(layers[i]):
                blocks.append(cls(in_ch, widths[i], stride if b == 0 else 1))
                in_ch = widths[i] * cls.expansion
            setattr(self, f"layer{i + 1}", nn.Sequential(*blocks))

    def forward(self, x: Tensor) -> list[Tensor]:
        x = F.relu(self.bn1(self.conv1(x)))
        x = F.max_pool2d(x, 3, stride=2, padding=1)
        outs = []
        for i in range(self.num_stages):
            x = getattr(self, f"layer{i + 1}")(x)
            if i in self.out_stages:
                outs.append(x)
        return outs


def ResNet50() -> ResNet:
    """mmdet ResNet-50 (style "pytorch"): C2..C5 with 256/512/1024/2048 channels at strides 4/8/16/32."""
    return ResNet("bottleneck", (3, 4, 6, 3), (64, 128, 256, 512), (0, 1, 2, 3))


class ConvModule(nn.Module):
    """mmcv ConvModule with bias and no norm or activation: the key is `<name>.conv`."""

    def __init__(self, in_ch: int, out_ch: int, kernel: int):
        super().__init__()
        self.conv = nn.Conv2d(in_ch, out_ch, kernel, padding=kernel // 2, bias=True)

    def forward(self, x: Tensor) -> Tensor:
        return self.conv(x)


class FPN(nn.Module):
    """mmdet FPN, num_outs == number of inputs, so no extra convs (docs/model.md#the-encoder-resnet-fpn)."""

    def __init__(self, in_channels=(256, 512, 1024, 2048), out_channels: int = 256):
        super().__init__()
        self.lateral_convs = nn.ModuleList(ConvModule(c, out_channels, 1) for c in in_channels)
        self.fpn_convs = nn.ModuleList(ConvModule(out_channels, out_channels, 3) for _ in in_channels)

    def forward(self, inputs: list[Tensor]) -> list[Tensor]:
        lat = [conv(x) for conv, x in zip(self.lateral_convs, inputs)]
        for i in range(len(lat) - 1, 0, -1):
            lat[i - 1] = lat[i - 1] + F.interpolate(lat[i], size=lat[i - 1].shape[2:], mode="nearest")
        return [conv(x) for conv, x in zip(self.fpn_convs, lat)]


def flatten_feature_maps(feature_maps: list[Tensor]) -> Tensor:
    """`feature_maps_format`: L maps [bs, K, C, h, w] -> mc_ms_feat [bs, K*sum(h*w), C]
    (docs/model.md#the-feature-layout)."""
    bs, K, C = feature_maps[0].shape[:3]
    flat = torch.cat([fm.reshape(bs, K, C, -1) for fm in feature_maps], dim=-1)  # [bs, K, C, sum hw]
    return flat.permute(0, 1, 3, 2).reshape(bs, -1, C)
