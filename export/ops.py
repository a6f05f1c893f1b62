"""Deformable aggregation (docs/model.md#deformable-aggregation) and the attention core in torch.

Two implementations with one signature family:

* `deformable_aggregation`: the registered op `sparse4d::deformable_aggregation`, with the
  official CUDA kernel's semantics (docs/model.md#the-sampling-rule) written in vectorised torch. This is what the
  ONNX export maps to the custom node `sparse4d::DeformableAggregation`.
* `grid_sample_aggregation`: `F.grid_sample` per level with the cameras batched, like the
  official pure-torch path (`feature_sampling` + `multi_view_level_fusion`). With
  `strict_border=True` a sample outside the open interval (0, 1) is dropped, which gives the
  kernel's semantics with standard ONNX ops only; with False it is the official pure path.

Layouts (docs/model.md#the-op-and-its-layouts):
  mc_ms_feat:        [bs, F, C]  camera-major, then level, then row-major (h, w)
  spatial_shape:     [K, L, 2]   (H, W) per camera and level, integer
  scale_start_index: [K, L]      row offset of (camera, level) inside F
  sampling_location: [bs, A, P, K, 2]  (u, v) = (x / W_img, y / H_img)
  weights:           [bs, A, P, K, L, G]
  output:            [bs, A, C]

The head's attention core is here too: `scaled_dot_product_attention` (plain MatMul/Softmax)
and the op `sparse4d::multi_head_attention` that exports to onnxruntime's fused
`com.microsoft.MultiHeadAttention`.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor


def feature_layout(num_cams: int, feature_shapes) -> tuple[Tensor, Tensor]:
    """spatial_shape [K, L, 2] int32 and scale_start_index [K, L] int32 for uniform cameras."""
    shapes = torch.tensor([list(s) for s in feature_shapes] * num_cams, dtype=torch.int32)
    sizes = shapes[:, 0] * shapes[:, 1]
    start = torch.cumsum(sizes, 0) - sizes
    L = len(feature_shapes)
    return shapes.reshape(num_cams, L, 2), start.reshape(num_cams, L).to(torch.int32)


@torch.library.custom_op("sparse4d::deformable_aggregation", mutates_args=())
def deformable_aggregation(
    mc_ms_feat: Tensor,
    spatial_shape: Tensor,
    scale_start_index: Tensor,
    sampling_location: Tensor,
    weights: Tensor,
) -> Tensor:
    """Official-kernel deformable aggregation: [bs, F, C] features -> [bs, A, C]."""
    bs, n_rows, C = mc_ms_feat.shape
    _, A, P, K, _ = sampling_location.shape
    L, G = weights.shape[4], weights.shape[5]
    D = C // G
    feat = mc_ms_feat.reshape(bs * n_rows, C).float()
    loc = sampling_location.float()
    w = weights.float()
    out = mc_ms_feat.new_zeros(bs * A, C, dtype=torch.float32)
    shapes = spatial_shape.tolist()
    starts = scale_start_index.tolist()
    # Row offset of each batch element, and the output row of every (b, a, p) sample.
    batch_row = (torch.arange(bs) * n_rows).view(bs, 1, 1).expand(bs, A, P).reshape(-1)
    out_row = torch.arange(bs * A).view(bs, A, 1).expand(bs, A, P).reshape(-1)
    for cam in range(K):
        u = loc[:, :, :, cam, 0].reshape(-1)
        v = loc[:, :, :, cam, 1].reshape(-1)
        # Strict open interval; NaN fails every comparison and so is dropped too.
        valid = torch.nonzero((u > 0) & (u < 1) & (v > 0) & (v < 1)).squeeze(1)
        if valid.numel() == 0:
            continue
        uv, vv = u[valid], v[valid]
        for lvl in range(L):
            H, W = shapes[cam][lvl]
            x = uv * W - 0.5
            y = vv * H - 0.5
            x0 = torch.floor(x)
            y0 = torch.floor(y)
            lx, ly = x - x0, y - y0
            x0, y0 = x0.long(), y0.long()
            sampled = torch.zeros(valid.numel(), G, D)
            for dy, dx, cw in (
                (0, 0, (1 - ly) * (1 - lx)),
                (0, 1, (1 - ly) * lx),
                (1, 0, ly * (1 - lx)),
                (1, 1, ly * lx),
            ):
                xi, yi = x0 + dx, y0 + dy
                inside = (xi >= 0) & (xi < W) & (yi >= 0) & (yi < H)
                rows = batch_row[valid] + starts[cam][lvl] + (yi.clamp(0, H - 1) * W + xi.clamp(0, W - 1))
                corner = feat[rows] * (cw * inside).unsqueeze(1)
                sampled += corner.view(-1, G, D)
            wl = w[:, :, :, cam, lvl, :].reshape(-1, G)[valid]
            out.index_add_(0, out_row[valid], (sampled * wl.unsqueeze(2)).view(-1, C))
    return out.view(bs, A, C)


@deformable_aggregation.register_fake
def _(mc_ms_feat, spatial_shape, scale_start_index, sampling_location, weights):
    bs, _, C = mc_ms_feat.shape
    return mc_ms_feat.new_empty(bs, sampling_location.shape[1], C)


def scaled_dot_product_attention(
    q: Tensor, k: Tensor, v: Tensor, num_heads: int, attn_mask: Tensor | None = None
) -> Tensor:
    """Attention of projected q [bs, Nq, D], k and v [bs, Nk, D] over `num_heads` heads ->
    [bs, Nq, D] (before the output projection), written out so it exports to MatMul/Softmax.

    attn_mask [Nq, Nk] bool or None: True = the query may NOT attend to that key (training, dn groups).
    """
    bs, nq, d = q.shape
    nk = k.shape[1]
    hd = d // num_heads
    qh = q.reshape(bs, nq, num_heads, hd).transpose(1, 2)
    kh = k.reshape(bs, nk, num_heads, hd).transpose(1, 2)
    vh = v.reshape(bs, nk, num_heads, hd).transpose(1, 2)
    scores = torch.matmul(qh * (1.0 / math.sqrt(hd)), kh.transpose(-1, -2))
    if attn_mask is not None:
        scores = scores.masked_fill(attn_mask, float("-inf"))
    attn = torch.softmax(scores, dim=-1)
    return torch.matmul(attn, vh).transpose(1, 2).reshape(bs, nq, d)


@torch.library.custom_op("sparse4d::multi_head_attention", mutates_args=())
def multi_head_attention(q: Tensor, k: Tensor, v: Tensor, num_heads: int) -> Tensor:
    """`scaled_dot_product_attention` without a mask, as one op: the ONNX export maps it to
    onnxruntime's fused `com.microsoft.MultiHeadAttention` (`sparse4d-export --attention fused`).
    Inference only (no autograd)."""
    return scaled_dot_product_attention(q, k, v, num_heads)


@multi_head_attention.register_fake
def _(q, k, v, num_heads):
    return q.new_empty(q.shape)


def grid_sample_aggregation(
    mc_ms_feat: Tensor,
    feature_shapes,
    sampling_location: Tensor,
    weights: Tensor,
    strict_border: bool = True,
) -> Tensor:
    """Deformable aggregation with F.grid_sample, all cameras sharing `feature_shapes`.

    mc_ms_feat [bs, F, C]; feature_shapes: L python (h, w) pairs;
    sampling_location [bs, A, P, K, 2]; weights [bs, A, P, K, L, G] -> [bs, A, C].
    """
    bs, _, C = mc_ms_feat.shape
    _, A, P, K, _ = sampling_location.shape
    G = weights.shape[-1]
    grid = (sampling_location * 2 - 1).permute(0, 3, 1, 2, 4).reshape(bs * K, A, P, 2)
    if strict_border:
        u, v = sampling_location[..., 0], sampling_location[..., 1]
        valid = ((u > 0) & (u < 1) & (v > 0) & (v < 1)).to(weights.dtype)  # [bs, A, P, K]
        weights = weights * valid[..., None, None]
    sizes = [h * w for h, w in feature_shapes]
    per_cam = mc_ms_feat.reshape(bs, K, sum(sizes), C)
    out: Tensor | None = None
    offset = 0
    for lvl, (h, w) in enumerate(feature_shapes):
        fmap = per_cam[:, :, offset : offset + h * w].reshape(bs * K, h, w, C).permute(0, 3, 1, 2)
        offset += h * w
        s = F.grid_sample(fmap, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        s = s.reshape(bs, K, G, C // G, A, P)  # [bs, K, G, D, A, P]
        wl = weights[:, :, :, :, lvl, :].permute(0, 3, 4, 1, 2)  # [bs, K, G, A, P]
        term = (s * wl.unsqueeze(3)).sum(dim=(1, 5))  # [bs, G, D, A]
        out = term if out is None else out + term
    assert out is not None, "feature_shapes: expected at least one level"
    return out.reshape(bs, C, A).transpose(1, 2)


def sparse_grid_sample_aggregation(
    mc_ms_feat: Tensor,
    feature_shapes,
    sampling_location: Tensor,
    weights: Tensor,
) -> Tensor:
    """`grid_sample_aggregation(strict_border=True)` that samples only the valid (camera, point)
    pairs: a key point usually falls inside one or two of the K images, so this does about K
    times less sampling and weighting. Same values up to summation order, and the same
    gradients; for training (dynamic shapes, not exportable).

    mc_ms_feat [bs, F, C]; sampling_location [bs, A, P, K, 2]; weights [bs, A, P, K, L, G] -> [bs, A, C].
    """
    bs, _, C = mc_ms_feat.shape
    _, A, P, K, _ = sampling_location.shape
    G = weights.shape[-1]
    u, v = sampling_location[..., 0], sampling_location[..., 1]
    valid = (u > 0) & (u < 1) & (v > 0) & (v < 1)  # [bs, A, P, K]
    sizes = [h * w for h, w in feature_shapes]
    L = len(sizes)
    # One unbind/split per tensor instead of an index per (sample, camera, level): the backward
    # of each index would allocate and add a zero tensor the size of the whole input.
    cam_maps = mc_ms_feat.reshape(bs * K, sum(sizes), C).unbind(0)  # bs*K x [F, C]
    cam_locs = sampling_location.permute(0, 3, 1, 2, 4).reshape(bs * K, A * P, 2).unbind(0)
    cam_weights = weights.permute(0, 3, 4, 1, 2, 5).reshape(bs * K, L, A * P, G).unbind(0)
    cam_valid = valid.permute(0, 3, 1, 2).reshape(bs * K, A * P)
    out = mc_ms_feat.new_zeros(bs * A, C)
    for b in range(bs):
        for k in range(K):
            i = b * K + k
            idx = torch.nonzero(cam_valid[i]).squeeze(1)  # flat (a, p) indices
            if idx.numel() == 0:
                continue
            grid = (cam_locs[i][idx] * 2 - 1).reshape(1, -1, 1, 2)
            wl_all = cam_weights[i][:, idx]  # [L, n, G]
            acc: Tensor | None = None
            for lvl, (fmap, (h, w)) in enumerate(zip(torch.split(cam_maps[i], sizes), feature_shapes)):
                fmap = fmap.reshape(h, w, C).permute(2, 0, 1)[None]
                s = F.grid_sample(fmap, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
                s = s[0, :, :, 0].t().reshape(-1, G, C // G)  # [n, G, D]
                term = s * wl_all[lvl][..., None]
                acc = term if acc is None else acc + term
            assert acc is not None, "feature_shapes: expected at least one level"
            out = out.index_add(0, b * A + torch.div(idx, P, rounding_mode="floor"), acc.reshape(-1, C))
    return out.reshape(bs, A, C)
