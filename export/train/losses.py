"""Training losses of Sparse4Dv3 (docs/model.md#losses).

Per decoder layer, on the N learnable queries:

- ``loss_cls``: sigmoid focal loss (alpha 0.25, gamma 2, weight 2.0) over all B x N queries;
  labels outside [0, C) (background C, and the dn labels -1 and -3) are all-negative rows;
- ``loss_box``: 0.25 * sum u ⊙ (2, 2, 2, 1, 1, 1, 1, 1, 1, 1) ⊙ |pred[:10] - target|, with the
  barrier heading flip, on the regression rows;
- ``loss_cns``: BCE-with-logits of the centerness logit against exp(-||Δxyz||), the target
  built from the prediction WITHOUT detaching it (so it also moves pred xyz);
- ``loss_yns``: Gaussian focal loss (alpha 2, gamma 4) of sigmoid(yawness logit) against the
  binary 1[cos_sim(target heading, pred heading) > 0];

all divided by num_pos = max(#matched, 1).

Not in the official recipe (``TrainConfig.duplicate_negatives``, off by default): ``loss_dup``, on the
unmatched queries whose centre lies, in the ground plane, within the duplicate distance of
``runtime.duplicates`` of a GT box of class c (a second box on an object that another query
is matched to): weight * 2.0 * (1 - alpha) * -ln(1 - p_c), the negative term of the focal loss
without its (p_c)^gamma damping, divided by num_pos. The regression rows are the matched queries whose
max class score exceeds 0.05 (``cls_threshold_to_reg``); matched rows below it still count in
num_pos. On the dn queries: focal loss on the valid rows and box L1 on the rows with a
label >= 0, both divided by num_dn = max(#valid, 1), without quality losses, cone weights,
barrier flip or score gate. Dense depth: 0.2 x the mean over levels of the per-level
mean absolute error.

Every loss divides by ``avg_factor + FLT_EPSILON``, as mmdet's ``weight_reduce_loss``. In data
parallel training every normaliser is its mean over the ranks (`distributed.mean_over_world`,
the official reduce_mean); a single process computes it over its own batch.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from runtime.decode import ANCHOR_CENTER, ANCHOR_COS_YAW, ANCHOR_SIN_YAW, QUALITY_CENTERNESS, QUALITY_YAWNESS

from .distributed import mean_over_world
from .targets import CODE_DIM, DEFAULT_RULES, ClassRules, Targets, assign

if TYPE_CHECKING:
    from .denoising import DnTargets

# Official loss weights (docs/model.md#losses).
CLS_LOSS_WEIGHT = 2.0
FOCAL_ALPHA = 0.25
FOCAL_GAMMA = 2.0
BOX_LOSS_WEIGHT = 0.25
REG_WEIGHTS = (2.0, 2.0, 2.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
CNS_LOSS_WEIGHT = 1.0
YNS_LOSS_WEIGHT = 1.0
YNS_ALPHA = 2.0  # GaussianFocalLoss alpha (power of the prediction)
YNS_EPS = 1e-12
CLS_THRESHOLD_TO_REG = 0.05
DEPTH_LOSS_WEIGHT = 0.2
MAX_DEPTH = 60.0
# mmdet's weight_reduce_loss adds float32 epsilon to every avg_factor.
AVG_EPS = float(torch.finfo(torch.float32).eps)
# The mmcv focal-loss kernel clamps inside its logs at FLT_MIN.
_LOG_FLT_MIN = math.log(float(torch.finfo(torch.float32).tiny))
# Heading reversal: heading + pi negates sin and cos.
_FLIP_SIGN = tuple(-1.0 if d in (ANCHOR_SIN_YAW, ANCHOR_COS_YAW) else 1.0 for d in range(CODE_DIM))


def focal_loss(
    logits: Tensor,
    labels: Tensor,
    avg_factor: float,
    weight: float = CLS_LOSS_WEIGHT,
    alpha: float = FOCAL_ALPHA,
    gamma: float = FOCAL_GAMMA,
) -> Tensor:
    """Sigmoid focal loss: weight * sum_ic l_ic / (avg_factor + eps).

    logits [n, C]; labels [n] int, where any value outside [0, C) (background C, dn -1, -3)
    makes the whole row a negative. l_ic = -alpha t (1-p)^g ln p - (1-alpha) (1-t) p^g ln(1-p).
    """
    if logits.ndim != 2 or labels.shape != logits.shape[:1]:
        raise ValueError(
            f"focal_loss: expected logits [n, C] and labels [n], got {tuple(logits.shape)} and {tuple(labels.shape)}"
        )
    C = logits.shape[1]
    t = (labels[:, None] == torch.arange(C, device=labels.device)[None]).to(logits.dtype)
    p = logits.sigmoid()
    log_p = F.logsigmoid(logits).clamp(min=_LOG_FLT_MIN)
    log_1mp = F.logsigmoid(-logits).clamp(min=_LOG_FLT_MIN)
    loss = -alpha * t * (1 - p).pow(gamma) * log_p - (1 - alpha) * (1 - t) * p.pow(gamma) * log_1mp
    return weight * loss.sum() / (avg_factor + AVG_EPS)


def near_gt_negatives(box_pred: Tensor, pos: Tensor, gt_labels: Tensor, gt_code: Tensor, distance: Tensor) -> Tensor:
    """One sample's unmatched queries near a GT box of a class -> [N, C] bool (no gradient).

    box_pred [N, >= 2] (centre first), pos [N] bool (matched), gt_labels [Ng], gt_code [Ng, 10],
    distance [C] metres: entry (q, c) is True where query q is unmatched and its centre lies
    within distance[c] (ground plane) of a GT box of class c.
    """
    with torch.no_grad():
        d = torch.cdist(box_pred[:, :2].double(), gt_code[:, :2].double())  # [N, Ng]
        close = d < distance.double()[gt_labels][None]
        of_class = F.one_hot(gt_labels, distance.shape[0]).bool()  # [Ng, C]
        return (close[:, :, None] & of_class[None]).any(dim=1) & ~pos[:, None]


def duplicate_negative_loss(logits: Tensor, near: Tensor, avg_factor: float, weight: float) -> Tensor:
    """weight * 2.0 * (1 - alpha) * sum over the True entries of near [n, C] of -ln(1 - p) (logits
    [n, C]) / (avg_factor + eps): the focal loss's negative term without its p^gamma damping."""
    log_1mp = F.logsigmoid(-logits).clamp(min=_LOG_FLT_MIN)
    loss = -(1 - FOCAL_ALPHA) * log_1mp * near.to(logits.dtype)
    return weight * CLS_LOSS_WEIGHT * loss.sum() / (avg_factor + AVG_EPS)


def box_l1_loss(
    pred: Tensor, target: Tensor, weight: Tensor, avg_factor: float, loss_weight: float = BOX_LOSS_WEIGHT
) -> Tensor:
    """loss_weight * sum weight ⊙ |pred - target| / (avg_factor + eps); pred, target, weight [n, 10].
    NaN targets count as 0."""
    diff = (pred - torch.nan_to_num(target)).abs()
    return loss_weight * (diff * weight).sum() / (avg_factor + AVG_EPS)


def heading_cos_sim(target: Tensor, pred: Tensor) -> Tensor:
    """torch cosine_similarity (eps 1e-8) of the (sin, cos) slots: [n, >= 8] x [n, >= 8] -> [n]."""
    return F.cosine_similarity(
        target[:, [ANCHOR_SIN_YAW, ANCHOR_COS_YAW]], pred[:, [ANCHOR_SIN_YAW, ANCHOR_COS_YAW]], dim=-1
    )


def flip_symmetric_heading(
    box_target: Tensor, box_pred: Tensor, labels: Tensor, allow_reverse: Sequence[int]
) -> Tensor:
    """Barrier rule: where the label is in ``allow_reverse`` and the target heading
    opposes the prediction (cos_sim < 0), negate the target's sin and cos. [n, 10] -> [n, 10]."""
    if not allow_reverse:
        return box_target
    with torch.no_grad():
        flip = torch.isin(labels, labels.new_tensor(list(allow_reverse))) & (heading_cos_sim(box_target, box_pred) < 0)
    return torch.where(flip[:, None], box_target * box_target.new_tensor(_FLIP_SIGN), box_target)


def centerness_loss(
    cns_logit: Tensor, pred_xyz: Tensor, target_xyz: Tensor, avg_factor: float, loss_weight: float = CNS_LOSS_WEIGHT
) -> Tensor:
    """Centerness: sum BCE-with-logits(cns_logit [n], exp(-||pred_xyz - target_xyz||)) /
    (avg_factor + eps). The soft target keeps its gradient (official behaviour)."""
    soft = torch.exp(-torch.linalg.vector_norm(target_xyz - pred_xyz, ord=2, dim=-1))
    loss = F.binary_cross_entropy_with_logits(cns_logit, soft, reduction="none")
    return loss_weight * loss.sum() / (avg_factor + AVG_EPS)


def yawness_loss(
    yns_logit: Tensor, box_pred: Tensor, box_target: Tensor, avg_factor: float, loss_weight: float = YNS_LOSS_WEIGHT
) -> Tensor:
    """Yawness: Gaussian focal loss (alpha 2, binary target) of sigmoid(yns_logit [n])
    against Y = 1[cos_sim(target heading, pred heading) > 0] (no gradient through Y)."""
    with torch.no_grad():
        y = (heading_cos_sim(box_target, box_pred) > 0).to(yns_logit.dtype)
    p = yns_logit.sigmoid()
    pos = -(p + YNS_EPS).log() * (1 - p).pow(YNS_ALPHA) * y
    neg = -(1 - p + YNS_EPS).log() * p.pow(YNS_ALPHA) * (1 - y)
    return loss_weight * (pos + neg).sum() / (avg_factor + AVG_EPS)


def detection_losses(
    cls_logits: Tensor,
    box_pred: Tensor,
    quality: Tensor,
    targets: Targets,
    rules: ClassRules = DEFAULT_RULES,
    duplicates: tuple[Tensor, float] | None = None,
) -> dict[str, Tensor]:
    """The four losses of one layer on the N learnable queries.

    cls_logits [B, N, C]; box_pred [B, N, 11] (refined anchors); quality [B, N, 2] logits
    (centerness, yawness); targets from ``targets.assign`` on the same layer; duplicates:
    (near [B, N, C] bool from ``near_gt_negatives``, weight) adds "dup" (``duplicate_negative_loss``).
    Returns {"cls", "box", "cns", "yns"} (and "dup") scalars.
    """
    B, N, C = cls_logits.shape
    if box_pred.shape[:2] != (B, N) or quality.shape != (B, N, 2) or targets.cls_target.shape != (B, N):
        raise ValueError(
            f"detection_losses: expected box_pred [{B}, {N}, 11], quality [{B}, {N}, 2] and targets "
            f"for [{B}, {N}], got {tuple(box_pred.shape)}, {tuple(quality.shape)}, "
            f"{tuple(targets.cls_target.shape)}"
        )
    num_pos = max(mean_over_world(float(targets.num_pos)), 1.0)
    loss_cls = focal_loss(cls_logits.reshape(B * N, C), targets.cls_target.reshape(-1), num_pos)
    with torch.no_grad():
        reg = targets.pos & (cls_logits.max(dim=-1).values.sigmoid() > CLS_THRESHOLD_TO_REG)
    pred = box_pred[reg][:, :CODE_DIM]
    labels = targets.cls_target[reg]
    target = flip_symmetric_heading(targets.box_target[reg], pred, labels, rules.allow_reverse)
    weight = targets.inst_weight[reg] * pred.new_tensor(REG_WEIGHTS)
    q = quality[reg]
    out = {
        "cls": loss_cls,
        "box": box_l1_loss(pred, target, weight, num_pos),
        "cns": centerness_loss(q[:, QUALITY_CENTERNESS], pred[:, ANCHOR_CENTER], target[:, ANCHOR_CENTER], num_pos),
        "yns": yawness_loss(q[:, QUALITY_YAWNESS], pred, target, num_pos),
    }
    if duplicates is not None:
        near, dup_weight = duplicates
        out["dup"] = duplicate_negative_loss(cls_logits.reshape(B * N, C), near.reshape(B * N, C), num_pos, dup_weight)
    return out


def dn_losses(
    cls_logits: Tensor, box_pred: Tensor, cls_target: Tensor, box_target: Tensor, valid: Tensor
) -> dict[str, Tensor]:
    """The two dn losses of one layer.

    cls_logits [B, D, C]; box_pred [B, D, 11]; cls_target [B, D] int64 (labels, -1, -3);
    box_target [B, D, 10]; valid [B, D] bool. Returns {"cls_dn", "box_dn"} scalars.
    """
    B, D = cls_logits.shape[:2]
    if (
        box_pred.shape[:2] != (B, D)
        or cls_target.shape != (B, D)
        or box_target.shape != (B, D, CODE_DIM)
        or valid.shape != (B, D)
    ):
        raise ValueError(
            f"dn_losses: expected box_pred [{B}, {D}, 11], cls_target and valid [{B}, {D}], "
            f"box_target [{B}, {D}, {CODE_DIM}], got {tuple(box_pred.shape)}, {tuple(cls_target.shape)}, "
            f"{tuple(valid.shape)}, {tuple(box_target.shape)}"
        )
    num_dn = max(mean_over_world(float(valid.sum())), 1.0)
    labels = cls_target[valid]
    loss_cls = focal_loss(cls_logits[valid], labels, num_dn)
    pos = valid & (cls_target >= 0)
    pred = box_pred[pos][:, :CODE_DIM]
    loss_box = box_l1_loss(pred, box_target[pos], pred.new_tensor(REG_WEIGHTS).expand_as(pred), num_dn)
    return {"cls_dn": loss_cls, "box_dn": loss_box}


def sparse4d_losses(
    predictions: Sequence[Tensor],
    classifications: Sequence[Tensor],
    qualities: Sequence[Tensor],
    gt_labels: Sequence[Tensor],
    gt_code: Sequence[Tensor],
    num_queries: int,
    dn: DnTargets | None = None,
    dn_temporal: DnTargets | None = None,
    rules: ClassRules = DEFAULT_RULES,
    track_pairs: Sequence[tuple[np.ndarray, np.ndarray] | None] | None = None,
    first_temporal_layer: int = 1,
    targets_out: list[Targets] | None = None,
    duplicate_negatives: tuple[float, Tensor] | None = None,
) -> dict[str, Tensor]:
    """All head losses of one frame (docs/model.md#losses), keyed as the official dictionary.

    predictions, classifications, qualities: one entry per decoder layer (all of them), each
    [B, N + D, 11], [B, N + D, C], [B, N + D, 2], the first ``num_queries`` = N rows the
    learnable queries and the last D the dn queries (D = 0 without dn);
    gt_labels, gt_code: B tensors [Ng_b], [Ng_b, 10] (all GT, not truncated);
    dn: the fresh dn targets (layer 0); dn_temporal: those after ``update_dn`` (layers 1..),
    the fresh ones when None.
    Returns loss_cls_i, loss_box_i, loss_cns_i, loss_yns_i and, with dn, loss_cls_dn_i,
    loss_box_dn_i for every layer i. Each layer is matched separately.
    track_pairs: per sample, (query, GT) pairs fixed before the Hungarian step of the layers
    from ``first_temporal_layer`` on (track assignment, ``targets.match``), or None;
    targets_out: if given, each layer's Targets is appended to it;
    duplicate_negatives: (weight, distance [C] metres) adds loss_dup_i (``duplicate_negative_loss``
    on ``near_gt_negatives``), or None (the official losses).
    """
    if not (len(predictions) == len(classifications) == len(qualities)) or not predictions:
        raise ValueError(
            f"sparse4d_losses: expected one prediction, classification and quality per layer, "
            f"got {len(predictions)}, {len(classifications)}, {len(qualities)}"
        )
    out: dict[str, Tensor] = {}
    N = num_queries
    for i, (a, c, q) in enumerate(zip(predictions, classifications, qualities)):
        if c is None or q is None:
            raise ValueError(f"classifications[{i}]/qualities[{i}]: training needs them at every layer (return_cls)")
        tgt = assign(c[:, :N], a[:, :N], gt_labels, gt_code, rules, track_pairs if i >= first_temporal_layer else None)
        if targets_out is not None:
            targets_out.append(tgt)
        duplicates = None
        if duplicate_negatives is not None:
            weight, distance = duplicate_negatives
            near = [near_gt_negatives(a[b, :N], tgt.pos[b], gt_labels[b], gt_code[b], distance) for b in range(len(a))]
            duplicates = (torch.stack(near), weight)
        for k, v in detection_losses(c[:, :N], a[:, :N], q[:, :N], tgt, rules, duplicates).items():
            out[f"loss_{k}_{i}"] = v
        if dn is not None:
            t = dn if i == 0 or dn_temporal is None else dn_temporal
            if a.shape[1] != N + t.cls_target.shape[1]:
                raise ValueError(f"predictions[{i}]: expected {N} + {t.cls_target.shape[1]} dn rows, got {a.shape[1]}")
            for k, v in dn_losses(c[:, N:], a[:, N:], t.cls_target, t.box_target, t.valid).items():
                out[f"loss_{k}_{i}"] = v
    return out


def dense_depth_loss(
    preds: Sequence[Tensor], gts: Sequence[Tensor], loss_weight: float = DEPTH_LOSS_WEIGHT, max_depth: float = MAX_DEPTH
) -> Tensor:
    """Auxiliary dense depth L1.

    preds: per level [B*K, 1, h, w] (or any shape with the same element order as the GT);
    gts: per level [B, K, h, w], -1 (any value <= 0) = no lidar.
    Per level: sum over valid cells (gt > 0, pred not NaN) of |clamp(pred, 0, max_depth) - gt|
    / max(1, n_valid * L); summed over the L levels and times ``loss_weight``.
    """
    if len(preds) != len(gts) or not preds:
        raise ValueError(f"dense_depth_loss: expected one GT map per predicted level, got {len(preds)} and {len(gts)}")
    total = preds[0].new_zeros(())
    for lvl, (p, g) in enumerate(zip(preds, gts)):
        if p.numel() != g.numel():
            raise ValueError(
                f"gt_depth[{lvl}]: expected {p.numel()} cells like the prediction {tuple(p.shape)}, "
                f"got {tuple(g.shape)}"
            )
        p, g = p.reshape(-1), g.reshape(-1).to(p.dtype)
        valid = (g > 0) & ~torch.isnan(p)
        err = (p[valid].clamp(0.0, max_depth) - g[valid]).abs().sum()
        total = total + loss_weight * err / max(1.0, mean_over_world(float(valid.sum())) * len(preds))
    return total
