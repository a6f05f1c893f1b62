"""The Sparse4Dv3 head (docs/model.md#the-decoder-loop): anchor encoder, decoupled attention, AsymmetricFFN,
deformable feature aggregation, refinement with quality estimation, and the 39-op loop.

Anchors are `[bs, N, 11] (x, y, z, log w, log l, log h, sin, cos, vx, vy, vz)` in the
current lidar frame. The instance bank is host state and lives in `runtime/`; the head only
receives what the bank hands it (cached features, projected anchors, mask, Δt) and does the
in-graph top-k `update` of docs/model.md#the-update-after-the-first-layer.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import cast

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from runtime.decode import (  # the anchor layout (docs/model.md#the-anchor-layout) lives with the decoder
    ANCHOR_CENTER,
    ANCHOR_COS_YAW,
    ANCHOR_SIN_YAW,
    ANCHOR_SIZE,
    ANCHOR_VELOCITY,
    ANCHOR_VX,
    ANCHOR_YAW,
)

from .config import Sparse4DConfig
from .ops import (
    deformable_aggregation,
    feature_layout,
    grid_sample_aggregation,
    multi_head_attention,
    scaled_dot_product_attention,
    sparse_grid_sample_aggregation,
)


def linear_relu_ln(dims: int, in_loops: int, out_loops: int, input_dims: int | None = None) -> list[nn.Module]:
    """out_loops x [in_loops x (Linear, ReLU), LayerNorm], the official MLP building block."""
    layers: list[nn.Module] = []
    in_dims = dims if input_dims is None else input_dims
    for _ in range(out_loops):
        for _ in range(in_loops):
            layers += [nn.Linear(in_dims, dims), nn.ReLU(inplace=False)]
            in_dims = dims
        layers.append(nn.LayerNorm(dims))
    return layers


class AnchorEncoder(nn.Module):
    """SparseBox3DEncoder (docs/model.md#the-anchor-encoder): anchor [bs, N, 11] -> embedding [bs, N, 256]."""

    def __init__(self, dims=(128, 32, 32, 64)):
        super().__init__()
        self.pos_fc = nn.Sequential(*linear_relu_ln(dims[0], 1, 4, 3))
        self.size_fc = nn.Sequential(*linear_relu_ln(dims[1], 1, 4, 3))
        self.yaw_fc = nn.Sequential(*linear_relu_ln(dims[2], 1, 4, 2))
        self.vel_fc = nn.Sequential(*linear_relu_ln(dims[3], 1, 4, 3))

    def forward(self, anchor: Tensor) -> Tensor:
        return torch.cat(
            [
                self.pos_fc(anchor[..., ANCHOR_CENTER]),
                self.size_fc(anchor[..., ANCHOR_SIZE]),
                self.yaw_fc(anchor[..., ANCHOR_YAW]),
                self.vel_fc(anchor[..., ANCHOR_VELOCITY]),
            ],
            dim=-1,
        )


class MultiheadAttention(nn.Module):
    """mmcv MultiheadAttention around nn.MultiheadAttention(512, 8): returns query + MHA(q, k, v).

    The math is written out (`scaled_dot_product_attention`), so it exports to plain ONNX
    MatMul/Softmax; with `fused` True (export only, no mask) the core is the op
    `sparse4d::multi_head_attention`, exported as onnxruntime's `com.microsoft.MultiHeadAttention`.
    """

    def __init__(self, embed_dims: int, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.fused = False
        self.attn = nn.MultiheadAttention(embed_dims, num_heads, batch_first=True)

    def forward(self, query: Tensor, key: Tensor, value: Tensor, attn_mask: Tensor | None = None) -> Tensor:
        """query [bs, Nq, D], key and value [bs, Nk, D] -> [bs, Nq, D].

        attn_mask [Nq, Nk] bool or None: True = the query may NOT attend to that key (training, dn groups).
        """
        d = query.shape[2]
        w, b = self.attn.in_proj_weight, self.attn.in_proj_bias
        q = F.linear(query, w[:d], b[:d])
        k = F.linear(key, w[d : 2 * d], b[d : 2 * d])
        v = F.linear(value, w[2 * d :], b[2 * d :])
        if self.fused:
            if attn_mask is not None:
                raise ValueError("attn_mask: the fused attention takes no mask (export only); got a mask")
            out = multi_head_attention(q, k, v, self.num_heads)
        else:
            out = scaled_dot_product_attention(q, k, v, self.num_heads, attn_mask)
        return query + self.attn.out_proj(out)


class AsymmetricFFN(nn.Module):
    """docs/model.md#the-feed-forward-block: x [bs, N, 512] -> identity_fc(LN(x)) + MLP(LN(x)) [bs, N, 256]."""

    def __init__(self, in_channels: int, embed_dims: int, ffn_dims: int):
        super().__init__()
        self.pre_norm = nn.LayerNorm(in_channels)
        self.layers = nn.Sequential(
            nn.Sequential(nn.Linear(in_channels, ffn_dims), nn.ReLU(inplace=False), nn.Dropout(0.0)),
            nn.Linear(ffn_dims, embed_dims),
            nn.Dropout(0.0),
        )
        self.identity_fc = nn.Linear(in_channels, embed_dims)

    def forward(self, x: Tensor) -> Tensor:
        x = self.pre_norm(x)
        return self.identity_fc(x) + self.layers(x)


class KeyPointsGenerator(nn.Module):
    """SparseBox3DKeyPointsGenerator (docs/model.md#key-points): 7 fixed + 6 learnable key points per anchor."""

    def __init__(self, embed_dims: int, fix_scale, num_learnable_pts: int):
        super().__init__()
        # An nn.Parameter as in v3: the checkpoint's values are used
        # (docs/model.md#key-point-scales-from-the-checkpoint).
        self.fix_scale = nn.Parameter(torch.tensor(fix_scale, dtype=torch.float32), requires_grad=False)
        self.num_learnable_pts = num_learnable_pts
        self.learnable_fc = nn.Linear(embed_dims, num_learnable_pts * 3)

    def forward(self, anchor: Tensor, instance_feature: Tensor) -> Tensor:
        """anchor [bs, N, 11], instance_feature [bs, N, 256] -> key points [bs, N, P, 3] (lidar)."""
        bs, n = anchor.shape[:2]
        size = anchor[..., None, ANCHOR_SIZE].exp()  # [bs, N, 1, 3]
        fixed = self.fix_scale * size
        learn = (self.learnable_fc(instance_feature).reshape(bs, n, self.num_learnable_pts, 3).sigmoid() - 0.5) * size
        kp = torch.cat([fixed, learn], dim=-2)  # [bs, N, P, 3]
        s, c = anchor[..., None, ANCHOR_SIN_YAW], anchor[..., None, ANCHOR_COS_YAW]  # raw, not normalised
        kx, ky, kz = kp[..., 0], kp[..., 1], kp[..., 2]
        rotated = torch.stack([c * kx - s * ky, s * kx + c * ky, kz], dim=-1)
        return rotated + anchor[..., None, ANCHOR_CENTER]


class DeformableFeatureAggregation(nn.Module):
    """docs/model.md#deformable-aggregation: f [bs, N, 256] -> concat(output_proj(DFA), f) [bs, N, 512]."""

    def __init__(self, cfg: Sparse4DConfig):
        super().__init__()
        C = cfg.embed_dims
        self.num_cams, self.num_levels, self.num_pts, self.num_groups = (
            cfg.num_cams,
            cfg.num_levels,
            cfg.num_pts,
            cfg.num_groups,
        )
        self.feature_shapes = cfg.feature_shapes
        self.impl, self.strict_border = cfg.deformable_impl, cfg.strict_border
        # Training only: sample just the valid (camera, point) pairs (same result, ~K x less work).
        self.sparse_sampling = False
        self.kps_generator = KeyPointsGenerator(C, cfg.fix_scale, cfg.num_learnable_pts)
        self.output_proj = nn.Linear(C, C)
        self.camera_encoder = nn.Sequential(*linear_relu_ln(C, 1, 2, 12))
        self.weights_fc = nn.Linear(C, self.num_groups * self.num_levels * self.num_pts)
        spatial_shape, start = feature_layout(cfg.num_cams, cfg.feature_shapes)
        self.register_buffer("spatial_shape", spatial_shape, persistent=False)
        self.register_buffer("scale_start_index", start, persistent=False)

    def weights(self, f: Tensor, e: Tensor, projection_mat: Tensor) -> Tensor:
        """Joint softmax over (cam, level, point) per group -> [bs, N, P, K, L, G]."""
        bs, n = f.shape[:2]
        K, Lv, P, G = self.num_cams, self.num_levels, self.num_pts, self.num_groups
        cam_embed = self.camera_encoder(projection_mat[:, :, :3].reshape(bs, K, 12))  # [bs, K, 256]
        # weights_fc((f + e) + cam_embed), split by linearity: one [N, 256] and one [K, 256]
        # product instead of an [N*K, 256] one.
        fc = self.weights_fc
        logits = F.linear(f + e, fc.weight, fc.bias)[:, :, None] + F.linear(cam_embed, fc.weight)[:, None]
        w = logits.reshape(bs, n, K * Lv * P, G).softmax(dim=-2)
        return w.reshape(bs, n, K, Lv, P, G).permute(0, 1, 4, 2, 3, 5)

    @staticmethod
    def project(key_points: Tensor, projection_mat: Tensor, image_wh: Tensor) -> Tensor:
        """key points [bs, N, P, 3] -> normalised (u, v) [bs, N, P, K, 2]."""
        bs, n, p = key_points.shape[:3]
        k = projection_mat.shape[1]
        pts = torch.cat([key_points, torch.ones_like(key_points[..., :1])], dim=-1).reshape(bs, n * p, 4)
        rows = projection_mat[:, :, :3].permute(0, 3, 1, 2).reshape(bs, 4, k * 3)  # (u·d, v·d, d) rows
        p2d = torch.matmul(pts, rows).reshape(bs, n, p, k, 3)  # one GEMM
        uv = p2d[..., :2] / torch.clamp(p2d[..., 2:3], min=1e-5)
        return uv / image_wh[:, None, None]

    def forward(
        self,
        f: Tensor,
        anchor: Tensor,
        e: Tensor,
        feat: Tensor,
        projection_mat: Tensor,
        image_wh: Tensor,
        camera_mask: Tensor | None = None,
    ) -> Tensor:
        """camera_mask [bs, K] (1 = camera present, 0 = missing: its samples contribute nothing,
        as if they fell outside its image, which is the same as zeroing its weights)."""
        key_points = self.kps_generator(anchor, f)
        weights = self.weights(f, e, projection_mat)
        loc = self.project(key_points, projection_mat, image_wh)
        if camera_mask is not None:
            loc = torch.where(camera_mask[:, None, None, :, None] > 0, loc, torch.full_like(loc, -1.0))
        if self.impl == "custom":
            sampled = deformable_aggregation(feat, self.spatial_shape, self.scale_start_index, loc, weights)
        elif self.sparse_sampling and self.strict_border:
            sampled = sparse_grid_sample_aggregation(feat, self.feature_shapes, loc, weights)
        else:
            sampled = grid_sample_aggregation(feat, self.feature_shapes, loc, weights, self.strict_border)
        return torch.cat([self.output_proj(sampled), f], dim=-1)


class Scale(nn.Module):
    """mmcv Scale: element-wise multiplier."""

    def __init__(self, n: int):
        super().__init__()
        self.scale = nn.Parameter(torch.ones(n))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.scale


class Refinement(nn.Module):
    """SparseBox3DRefinementModule with quality estimation (centerness, yawness)
    (docs/model.md#refinement-and-quality)."""

    def __init__(self, embed_dims: int, num_classes: int):
        super().__init__()
        self.layers = nn.Sequential(*linear_relu_ln(embed_dims, 2, 2), nn.Linear(embed_dims, 11), Scale(11))
        self.cls_layers = nn.Sequential(*linear_relu_ln(embed_dims, 1, 2), nn.Linear(embed_dims, num_classes))
        self.quality_layers = nn.Sequential(*linear_relu_ln(embed_dims, 1, 2), nn.Linear(embed_dims, 2))

    def forward(self, f: Tensor, anchor: Tensor, e: Tensor, time_interval: Tensor, return_cls: bool):
        """-> refined anchor [bs, N, 11], cls logits [bs, N, 10] | None, quality [bs, N, 2] | None."""
        h = f + e
        o = self.layers(h)
        box = o[..., :ANCHOR_VX] + anchor[..., :ANCHOR_VX]
        vel = o[..., ANCHOR_VX:] / time_interval[:, None, None] + anchor[..., ANCHOR_VX:]
        refined = torch.cat([box, vel], dim=-1)
        if not return_cls:
            return refined, None, None
        return refined, self.cls_layers(f), self.quality_layers(h)


def operation_order(cfg: Sparse4DConfig) -> list[str]:
    """The official 39-op order (docs/model.md#sizes-and-notation): one single-frame layer, then temporal layers."""
    single = ["gnn", "norm", "deformable", "ffn", "norm", "refine"] * cfg.num_single_frame_decoder
    temporal = ["temp_gnn", "gnn", "norm", "deformable", "ffn", "norm", "refine"] * (
        cfg.num_decoder - cfg.num_single_frame_decoder
    )
    return (single + temporal)[2:]


@dataclass
class TemporalInputs:
    """What the instance bank hands the head on a temporal frame (docs/model.md#temporal-propagation).

    cached_feature [bs, Nt, 256]; cached_anchor [bs, Nt, 11] already projected into the
    current frame; mask [bs] bool (|Δt| <= max_time_interval).
    """

    cached_feature: Tensor
    cached_anchor: Tensor
    mask: Tensor


class Sparse4DHead(nn.Module):
    """The decoder. Submodules at `layers.<i>` follow `operation_order`; keys are the checkpoint's."""

    def __init__(self, cfg: Sparse4DConfig):
        super().__init__()
        self.cfg = cfg
        C = cfg.embed_dims
        self.instance_bank = InstanceBankParams(cfg)
        self.anchor_encoder = AnchorEncoder(cfg.anchor_encoder_dims)
        self.fc_before = nn.Linear(C, 2 * C, bias=False)
        self.fc_after = nn.Linear(2 * C, C, bias=False)
        self.order = operation_order(cfg)
        build = {
            "temp_gnn": lambda: MultiheadAttention(2 * C, cfg.num_heads),
            "gnn": lambda: MultiheadAttention(2 * C, cfg.num_heads),
            "norm": lambda: nn.LayerNorm(C),
            "ffn": lambda: AsymmetricFFN(2 * C, C, cfg.ffn_dims),
            "deformable": lambda: DeformableFeatureAggregation(cfg),
            "refine": lambda: Refinement(C, cfg.num_classes),
        }
        self.layers = nn.ModuleList(build[op]() for op in self.order)

    def attention(
        self,
        i: int,
        f: Tensor,
        e: Tensor,
        f_k: Tensor | None = None,
        e_k: Tensor | None = None,
        value: Tensor | None = None,
        attn_mask: Tensor | None = None,
    ) -> Tensor:
        """Decoupled attention (docs/model.md#decoupled-attention): fc_after(q + MHA(q, k, v)) with q = cat(f, e)."""
        q = torch.cat([f, e], dim=-1)
        k = q if f_k is None else torch.cat([f_k, cast(Tensor, e_k)], dim=-1)  # e_k comes with f_k
        v = k if value is None else self.fc_before(value)
        return self.fc_after(self.layers[i](q, k, v, attn_mask))

    def forward(
        self,
        feat: Tensor,
        projection_mat: Tensor,
        image_wh: Tensor,
        time_interval: Tensor,
        temporal: TemporalInputs | None = None,
        camera_mask: Tensor | None = None,
        dn_anchor: Tensor | None = None,
        attn_mask: Tensor | None = None,
        after_first_refine=None,
        all_layers: bool = False,
    ) -> dict:
        """One frame of the decoder.

        feat [bs, F, 256] (mc_ms_feat); projection_mat [bs, K, 4, 4]; image_wh [bs, K, 2];
        time_interval [bs]; camera_mask [bs, K] or None (all present). Returns the final `instance_feature` [bs, 900, 256], `anchor`
        [bs, 900, 11], `classification` [bs, 900, 10] and `quality` [bs, 900, 2], plus every
        layer's `prediction` [6, bs, 900, 11] and `classification_L0` [bs, 900, 10].

        Training (docs/model.md#the-head-in-training; all None/False at inference, where the graphs are unchanged):
          dn_anchor [bs, D, 11]: denoising anchors appended after the N learnable ones (zero features);
          attn_mask [N+D, N+D] bool (True = may not attend): used by every `gnn`, and by `temp_gnn`
            when there is no temporal cache (then it is self-attention);
          after_first_refine(f, a) -> (f, a): called on all N+D rows right after the bank update of
            the first refine (temporal denoising plugs in there); the bank update sees the N rows only;
          all_layers: every layer returns cls and quality; the outputs then also hold per-layer
            lists `predictions`, `classifications`, `qualities` of [bs, N+D, .] and all N+D rows.
        """
        bs = feat.shape[0]
        cfg = self.cfg
        n = cfg.num_anchor
        f = self.instance_bank.instance_feature[None].expand(bs, -1, -1)
        a = self.instance_bank.anchor[None].expand(bs, -1, -1)
        if dn_anchor is not None:
            a = torch.cat([a, dn_anchor], dim=1)
            f = torch.cat([f, f.new_zeros(bs, dn_anchor.shape[1], f.shape[-1])], dim=1)
        e = self.anchor_encoder(a)
        f_tmp = e_tmp = None
        if temporal is not None:
            f_tmp = temporal.cached_feature
            e_tmp = self.anchor_encoder(temporal.cached_anchor)
        predictions: list[Tensor] = []
        classifications: list[Tensor] = []
        qualities: list[Tensor] = []
        last = len(self.order) - 1
        for i, op in enumerate(self.order):
            layer = self.layers[i]
            if op == "temp_gnn":
                f = self.attention(i, f, e, f_tmp, e_tmp, value=f_tmp, attn_mask=attn_mask if f_tmp is None else None)
            elif op == "gnn":
                f = self.attention(i, f, e, value=f, attn_mask=attn_mask)
            elif op in ("norm", "ffn"):
                f = layer(f)
            elif op == "deformable":
                f = layer(f, a, e, feat, projection_mat, image_wh, camera_mask)
            elif op == "refine":
                first = len(predictions) == cfg.num_single_frame_decoder - 1
                a, cls, qt = layer(f, a, e, time_interval, return_cls=first or i == last or all_layers)
                predictions.append(a)
                classifications.append(cls)
                qualities.append(qt)
                if len(predictions) == cfg.num_single_frame_decoder:
                    if temporal is not None:
                        if a.shape[1] == n:
                            f, a = self.update(f, a, cls, temporal)
                        else:  # dn rows pass through the bank update untouched
                            fn, an = self.update(f[:, :n], a[:, :n], cls[:, :n], temporal)
                            f, a = torch.cat([fn, f[:, n:]], dim=1), torch.cat([an, a[:, n:]], dim=1)
                    if after_first_refine is not None:
                        f, a = after_first_refine(f, a)
                if i != last:
                    e = self.anchor_encoder(a)
                if len(predictions) > cfg.num_single_frame_decoder and e_tmp is not None:
                    e_tmp = e[:, : cfg.num_temp_instances]
        out: dict[str, Tensor | list[Tensor]] = {
            "instance_feature": f,
            "anchor": a,
            "classification": classifications[-1],
            "quality": qualities[-1],
            "prediction": torch.stack(predictions),
            "classification_L0": classifications[0],
        }
        if all_layers:
            out.update(predictions=predictions, classifications=classifications, qualities=qualities)
        return out

    def update(self, f: Tensor, a: Tensor, cls: Tensor, temporal: TemporalInputs) -> tuple[Tensor, Tensor]:
        """InstanceBank.update (docs/model.md#the-update-after-the-first-layer): cached instances in
        slots 0..Nt-1, then the top (N - Nt) fresh ones by layer-1 max logit; fresh instances
        unchanged where mask is False."""
        n_new = self.cfg.num_anchor - self.cfg.num_temp_instances
        conf = cls.max(dim=-1).values
        idx = torch.topk(conf, n_new, dim=1).indices
        f_sel = torch.cat(
            [temporal.cached_feature, torch.gather(f, 1, idx[..., None].expand(-1, -1, f.shape[-1]))], dim=1
        )
        a_sel = torch.cat(
            [temporal.cached_anchor, torch.gather(a, 1, idx[..., None].expand(-1, -1, a.shape[-1]))], dim=1
        )
        m = temporal.mask[:, None, None]
        return torch.where(m, f_sel, f), torch.where(m, a_sel, a)


class InstanceBankParams(nn.Module):
    """The instance bank's learned parameters (`head.instance_bank.*`); its state is host-side.

    anchor [900, 11]; instance_feature [900, 256] (zeros in official checkpoints).
    """

    def __init__(self, cfg: Sparse4DConfig):
        super().__init__()
        self.anchor = nn.Parameter(torch.zeros(cfg.num_anchor, 11))
        self.instance_feature = nn.Parameter(torch.zeros(cfg.num_anchor, cfg.embed_dims), requires_grad=False)
        self.anchor_handler = nn.Module()
        self.anchor_handler.fix_scale = nn.Parameter(torch.zeros(1, 3), requires_grad=False)
