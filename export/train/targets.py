"""Target assignment for the learnable queries (docs/model.md#matching): the box target code and the
per-layer Hungarian matching with the official cost terms.

Box code, 10 values, the first 10 anchor slots (docs/model.md#the-anchor-layout)::

    [x, y, z, ln(extent along the heading), ln(extent across), ln(h), sin(yaw), cos(yaw), vx, vy]

vz (anchor slot 10) is never supervised and never in a cost.

Per sample, the cost between the N predictions of one layer and all Ng GT is::

    cls_cost[i, j] = 2 * (a (1 - p)^g (-ln(p + 1e-12)) - (1 - a) p^g (-ln(1 - p + 1e-12))),  p = sigmoid(cls[i, label_j])
    box_cost[i, j] = 0.25 * sum_d u_jd w_d |pred_id - code_jd|,  w = (2, 2, 2, 0.5, 0.5, 0.5, 0, 0, 0, 0)

with a = 0.25, g = 2, and the instance weights u_j = 1 (finite target entries), replaced as a
whole by (2, 2, 2, 1, 1, 1, 0, 0, 1, 1) for traffic cones. Non-finite costs become 1e8; scipy's
``linear_sum_assignment`` gives min(N, Ng) pairs. All costs are computed without gradient.

Track assignment (not in the official recipe; ``TrainConfig.track_assignment``): pairs fixed
before the Hungarian step, as the tracklet-aware label assignment of query-based trackers
(MOTR). A propagated instance that was matched to GT instance k at the previous frame (with a
confidence >= ``TrainConfig.track_threshold`` there) stays matched to k while k is in the frame;
the Hungarian step then matches the remaining queries to the remaining GT.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from torch import Tensor

from runtime.boxes import BOX_CENTER, BOX_SIZE, BOX_VX, BOX_VY, BOX_YAW
from runtime.decode import ANCHOR_VZ

from ..config import CLASS_NAMES

# The box code is the first CODE_DIM anchor slots (runtime.decode's ANCHOR_X .. ANCHOR_VY; vz left out).
CODE_DIM = ANCHOR_VZ

# Matching cost of the official SparseBox3DTarget (docs/model.md#matching; the denoising config:
# docs/model.md#denoising).
CLS_COST_WEIGHT = 2.0
FOCAL_ALPHA = 0.25
FOCAL_GAMMA = 2.0
COST_EPS = 1e-12
REG_COST_WEIGHTS = (2.0, 2.0, 2.0, 0.5, 0.5, 0.5, 0.0, 0.0, 0.0, 0.0)
BOX_COST_WEIGHT = 0.25
INFEASIBLE_COST = 1e8
# cls_wise_reg_weights: the traffic cone has no heading, so neither yaw term counts.
TRAFFIC_CONE_REG_WEIGHTS = (2.0, 2.0, 2.0, 1.0, 1.0, 1.0, 0.0, 0.0, 1.0, 1.0)


@dataclass(frozen=True)
class ClassRules:
    """The per-class rules of the official target and loss.

    num_classes: C; background is label C.
    cls_wise_reg_weights: (class, 10 weights) pairs; the weights replace the instance weight
        vector u_j of that class in the matching cost and in the box loss (docs/model.md#losses).
    allow_reverse: classes whose heading is symmetric (barrier): the target heading is
        flipped by pi where it opposes the prediction.
    """

    num_classes: int = len(CLASS_NAMES)
    cls_wise_reg_weights: tuple[tuple[int, tuple[float, ...]], ...] = ((9, TRAFFIC_CONE_REG_WEIGHTS),)
    allow_reverse: tuple[int, ...] = (5,)

    def __post_init__(self):
        if self.num_classes < 1:
            raise ValueError(f"num_classes: expected >= 1, got {self.num_classes}")
        for c, w in self.cls_wise_reg_weights:
            if not 0 <= c < self.num_classes or len(w) != CODE_DIM:
                raise ValueError(
                    f"cls_wise_reg_weights: expected (class in [0, {self.num_classes}), "
                    f"{CODE_DIM} weights), got ({c}, {len(w)} weights)"
                )
        for c in self.allow_reverse:
            if not 0 <= c < self.num_classes:
                raise ValueError(f"allow_reverse: expected classes in [0, {self.num_classes}), got {c}")

    @classmethod
    def from_class_names(cls, class_names: Sequence[str]) -> ClassRules:
        """The official rules for a class list: cone weights on "traffic_cone", reversal on
        "barrier", each only if the list has it."""
        names = list(class_names)
        cone = ((names.index("traffic_cone"), TRAFFIC_CONE_REG_WEIGHTS),) if "traffic_cone" in names else ()
        barrier = (names.index("barrier"),) if "barrier" in names else ()
        return cls(num_classes=len(names), cls_wise_reg_weights=cone, allow_reverse=barrier)


DEFAULT_RULES = ClassRules()


def encode_box_target(gt_boxes: Tensor) -> Tensor:
    """GT boxes -> the 10-dim box code.

    gt_boxes: [Ng, 9] (x, y, z, l, w, h, yaw, vx, vy), or [Ng, 10] with a trailing vz that is
        dropped; column 3 is the extent ALONG the heading (nuScenes length), column 4 the extent
        across it (nuScenes width); sizes > 0; centre = gravity centre; lidar frame.
    returns: [Ng, 10] (x, y, z, ln l, ln w, ln h, sin yaw, cos yaw, vx, vy), same dtype.

    NaN velocities become 0, so those boxes are supervised to stand still at full weight, as in
    the official data pipeline (docs/model.md#data-and-augmentation).
    """
    if not isinstance(gt_boxes, Tensor) or gt_boxes.ndim != 2 or gt_boxes.shape[1] not in (9, 10):
        got = tuple(gt_boxes.shape) if isinstance(gt_boxes, Tensor) else type(gt_boxes).__name__
        raise ValueError(f"gt_boxes: expected a tensor [Ng, 9] (x, y, z, l, w, h, yaw, vx, vy) or [Ng, 10], got {got}")
    if not gt_boxes.is_floating_point():
        raise ValueError(f"gt_boxes: expected a floating-point tensor, got {gt_boxes.dtype}")
    size = gt_boxes[:, BOX_SIZE]
    if not bool(torch.isfinite(gt_boxes[:, :BOX_VX]).all()) or bool((size <= 0).any()):
        raise ValueError("gt_boxes: expected finite x, y, z, yaw and sizes > 0 in columns 0..6")
    yaw = gt_boxes[:, BOX_YAW : BOX_YAW + 1]
    vel = torch.nan_to_num(gt_boxes[:, BOX_VX : BOX_VY + 1], nan=0.0)
    return torch.cat([gt_boxes[:, BOX_CENTER], size.log(), yaw.sin(), yaw.cos(), vel], dim=1)


def instance_weights(gt_labels: Tensor, gt_code: Tensor, rules: ClassRules = DEFAULT_RULES) -> Tensor:
    """u_j [Ng, 10]: 1 where the target is finite, the class's whole vector where
    ``rules.cls_wise_reg_weights`` has one (traffic cone)."""
    u = torch.isfinite(gt_code).to(gt_code.dtype)
    for c, w in rules.cls_wise_reg_weights:
        u = torch.where((gt_labels == c)[:, None], gt_code.new_tensor(w).expand_as(u), u)
    return u


def _check_gt(name: str, gt_labels: Tensor, gt_code: Tensor, num_classes: int) -> None:
    if gt_labels.ndim != 1 or gt_code.ndim != 2 or gt_code.shape != (gt_labels.shape[0], CODE_DIM):
        raise ValueError(
            f"{name}: expected gt_labels [Ng] and gt_code [Ng, {CODE_DIM}], "
            f"got {tuple(gt_labels.shape)} and {tuple(gt_code.shape)}"
        )
    if gt_labels.dtype not in (torch.int64, torch.int32):
        raise ValueError(f"{name}: expected integer gt_labels, got {gt_labels.dtype}")
    if gt_labels.numel() and (int(gt_labels.min()) < 0 or int(gt_labels.max()) >= num_classes):
        raise ValueError(
            f"{name}: expected gt_labels in [0, {num_classes}), got "
            f"[{int(gt_labels.min())}, {int(gt_labels.max())}] (filter unmapped classes first)"
        )


@torch.no_grad()
def box_cost(box_pred: Tensor, gt_code: Tensor, weight: Tensor) -> Tensor:
    """0.25 * sum_d weight_jd |pred_id - code_jd| (the matching cost and the denoising pre-matching):
    box_pred [N, >= 10], gt_code [Ng, 10], weight [Ng, 10] or [10] -> [N, Ng]. NaN codes count as 0."""
    diff = (box_pred[:, None, :CODE_DIM] - torch.nan_to_num(gt_code)[None]).abs()  # [N, Ng, 10]
    return BOX_COST_WEIGHT * (diff * weight).sum(-1)


@torch.no_grad()
def match_cost(
    cls_logits: Tensor, box_pred: Tensor, gt_labels: Tensor, gt_code: Tensor, rules: ClassRules = DEFAULT_RULES
) -> Tensor:
    """The matching cost C = cls_cost + box_cost of one sample, detached.

    cls_logits [N, C]; box_pred [N, >= 10] (anchor layout, only the first 10 slots are read);
    gt_labels [Ng] in [0, C); gt_code [Ng, 10] -> [N, Ng] float32, non-finite entries = 1e8.
    """
    _check_gt("match_cost", gt_labels, gt_code, cls_logits.shape[-1])
    p = cls_logits.float().sigmoid()[:, gt_labels]  # [N, Ng]
    pos = FOCAL_ALPHA * (1 - p).pow(FOCAL_GAMMA) * -(p + COST_EPS).log()
    neg = (1 - FOCAL_ALPHA) * p.pow(FOCAL_GAMMA) * -(1 - p + COST_EPS).log()
    cls_cost = CLS_COST_WEIGHT * (pos - neg)
    code = gt_code.float()
    u = instance_weights(gt_labels, code, rules) * code.new_tensor(REG_COST_WEIGHTS)  # [Ng, 10]
    cost = cls_cost + box_cost(box_pred.float(), code, u)
    return torch.where(torch.isfinite(cost), cost, torch.full_like(cost, INFEASIBLE_COST))


def match(
    cls_logits: Tensor,
    box_pred: Tensor,
    gt_labels: Tensor,
    gt_code: Tensor,
    rules: ClassRules = DEFAULT_RULES,
    fixed: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Hungarian matching of one sample -> (pred_idx, gt_idx), int64 [min(N, Ng)] each,
    sorted by pred_idx.

    fixed: (pred_idx, gt_idx) pairs decided beforehand (track assignment), each index at most
    once; the Hungarian step matches the other predictions to the other GT.
    """
    N, Ng = cls_logits.shape[0], gt_labels.numel()
    fr, fc = (np.zeros(0, np.int64), np.zeros(0, np.int64)) if fixed is None else fixed
    fr, fc = np.asarray(fr, np.int64), np.asarray(fc, np.int64)
    if (
        fr.shape != fc.shape
        or fr.ndim != 1
        or np.unique(fr).size != fr.size
        or np.unique(fc).size != fc.size
        or (fr.size and (fr.min() < 0 or fr.max() >= N or fc.min() < 0 or fc.max() >= Ng))
    ):
        raise ValueError(
            f"match: fixed pairs must be distinct predictions in [0, {N}) and distinct GT in [0, {Ng}), "
            f"got {fr.tolist()} and {fc.tolist()}"
        )
    if Ng == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    free_r = np.setdiff1d(np.arange(N), fr)
    free_c = np.setdiff1d(np.arange(Ng), fc)
    rows, cols = fr, fc
    if free_r.size and free_c.size:
        cost = match_cost(cls_logits, box_pred, gt_labels, gt_code, rules).cpu().double().numpy()
        r, c = linear_sum_assignment(cost[np.ix_(free_r, free_c)])
        rows, cols = np.concatenate([fr, free_r[r]]), np.concatenate([fc, free_c[c]])
    order = np.argsort(rows, kind="stable")
    return rows[order].astype(np.int64), cols[order].astype(np.int64)


@dataclass
class Targets:
    """Targets of the N learnable queries of one layer.

    cls_target [B, N] int64 (C = background, else the matched GT label);
    box_target [B, N, 10] (0 where unmatched); inst_weight [B, N, 10] (u_j, 0 where unmatched);
    pos [B, N] bool (matched); gt_index [B, N] int64 (the matched GT's index in the sample's
    GT, -1 where unmatched). All without gradient.
    """

    cls_target: Tensor
    box_target: Tensor
    inst_weight: Tensor
    pos: Tensor = field(repr=False)
    gt_index: Tensor | None = field(default=None, repr=False)

    @property
    def num_pos(self) -> int:
        return int(self.pos.sum())


def assign(
    cls_logits: Tensor,
    box_pred: Tensor,
    gt_labels: Sequence[Tensor],
    gt_code: Sequence[Tensor],
    rules: ClassRules = DEFAULT_RULES,
    fixed: Sequence[tuple[np.ndarray, np.ndarray] | None] | None = None,
) -> Targets:
    """Per-sample Hungarian assignment of one layer (the official ``SparseBox3DTarget.sample``).

    cls_logits [B, N, C]; box_pred [B, N, >= 10] (this layer's refined anchors);
    gt_labels: B tensors [Ng_b] int64 in [0, C); gt_code: B tensors [Ng_b, 10]
    (``encode_box_target``). A sample without GT is all background.
    fixed: per sample, pairs decided before the Hungarian step (see ``match``), or None.
    """
    if (
        cls_logits.ndim != 3
        or box_pred.ndim != 3
        or box_pred.shape[:2] != cls_logits.shape[:2]
        or box_pred.shape[2] < CODE_DIM
    ):
        raise ValueError(
            f"assign: expected cls_logits [B, N, C] and box_pred [B, N, >= {CODE_DIM}], "
            f"got {tuple(cls_logits.shape)} and {tuple(box_pred.shape)}"
        )
    B, N, C = cls_logits.shape
    if C != rules.num_classes:
        raise ValueError(f"cls_logits: expected {rules.num_classes} classes (rules.num_classes), got {C}")
    if len(gt_labels) != B or len(gt_code) != B:
        raise ValueError(
            f"assign: expected {B} per-sample gt_labels and gt_code, got {len(gt_labels)} and {len(gt_code)}"
        )
    dev, dt = box_pred.device, box_pred.dtype
    cls_target = torch.full((B, N), C, dtype=torch.int64, device=dev)
    box_target = torch.zeros((B, N, CODE_DIM), dtype=dt, device=dev)
    inst_weight = torch.zeros((B, N, CODE_DIM), dtype=dt, device=dev)
    gt_index = torch.full((B, N), -1, dtype=torch.int64, device=dev)
    if fixed is not None and len(fixed) != B:
        raise ValueError(f"assign: expected {B} per-sample fixed pairs (or None), got {len(fixed)}")
    for b in range(B):
        labels, code = gt_labels[b].to(dev), gt_code[b].to(device=dev, dtype=dt)
        pairs = None if fixed is None else fixed[b]
        rows, cols = match(cls_logits[b].detach(), box_pred[b].detach(), labels, code, rules, pairs)
        if rows.size == 0:
            continue
        r, c = torch.from_numpy(rows).to(dev), torch.from_numpy(cols).to(dev)
        cls_target[b, r] = labels[c]
        box_target[b, r] = torch.nan_to_num(code[c])
        inst_weight[b, r] = instance_weights(labels, code, rules)[c]
        gt_index[b, r] = c
    return Targets(cls_target, box_target, inst_weight, pos=cls_target < C, gt_index=gt_index)
