"""Box decoding of the Sparse4Dv3 head outputs (docs/model.md#decoding, the official ``SparseBox3DDecoder``).

This module is the one home of the anchor layout (docs/model.md#the-anchor-layout) and of box decoding.

Anchor layout, 11 values per instance, in the current frame's lidar coordinates::

    anchor: [N, 11] (x, y, z, log w, log l, log h, sin, cos, vx, vy, vz)

Box layout of the decoded output, 10 values per detection (owned by ``runtime.boxes``)::

    boxes: [M, 10] (x, y, z, w, l, h, yaw, vx, vy, vz)   w, l, h = exp(log size), yaw = atan2(sin, cos)

Top-k tie rule (used here and in ``runtime.instance_bank``): every selection sorts with
``np.argsort(-score, kind="stable")``, i.e. by descending score, and among equal scores the
lower slot index comes first. ``torch.topk`` leaves the order of ties unspecified, so on exact
ties the official code may pick differently; the golden data have no tie at any boundary.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .validate import check_array

# Anchor index constants (docs/model.md#the-anchor-layout). Index 3 is the extent along the heading (nuScenes
# length) although the official code calls it W; the names follow the official code. The box
# layout [N, 10] has names of its own (runtime.boxes.BOX_*).
(
    ANCHOR_X,
    ANCHOR_Y,
    ANCHOR_Z,
    ANCHOR_W,
    ANCHOR_L,
    ANCHOR_H,
    ANCHOR_SIN_YAW,
    ANCHOR_COS_YAW,
    ANCHOR_VX,
    ANCHOR_VY,
    ANCHOR_VZ,
) = range(11)
ANCHOR_DIM = 11
ANCHOR_CENTER = slice(ANCHOR_X, ANCHOR_Z + 1)
ANCHOR_SIZE = slice(ANCHOR_W, ANCHOR_H + 1)  # log sizes
ANCHOR_YAW = slice(ANCHOR_SIN_YAW, ANCHOR_COS_YAW + 1)  # (sin, cos)
ANCHOR_VELOCITY = slice(ANCHOR_VX, ANCHOR_VZ + 1)
# The two quality channels of the head's `quality` output [N, 2] (docs/model.md#refinement-and-quality): centerness
# (how close the box centre is to its object's, used in the score at inference) and yawness (whether the heading
# points the right way, a training target only). The official code calls them CNS and YNS.
QUALITY_CENTERNESS, QUALITY_YAWNESS = 0, 1


def sigmoid(x: np.ndarray) -> np.ndarray:
    """Logistic function of a float32 array, evaluated in float64 and rounded once to float32.

    The result is within 1 ulp of torch's float32 ``sigmoid`` (which rounds its ``exp``), so
    scores can differ from the official ones by about 3e-8. Never overflows.
    """
    x64 = np.asarray(x, dtype=np.float64)
    e = np.exp(-np.abs(x64))  # in (0, 1]
    out = np.where(x64 >= 0, 1.0 / (1.0 + e), e / (1.0 + e))
    return out.astype(np.float32)


def descending_order(score: np.ndarray) -> np.ndarray:
    """Indices that sort ``score`` [N] by descending value; ties keep the lower index first."""
    return np.argsort(-score, kind="stable")


def topk_indices(score: np.ndarray, k: int) -> np.ndarray:
    """Indices of the ``k`` largest entries of ``score`` [N], sorted descending (stable ties)."""
    return descending_order(score)[:k]


def decode_boxes(anchor: np.ndarray) -> np.ndarray:
    """Decode anchors into boxes (the official ``decode_box``, docs/model.md#decoding).

    anchor: [M, 11] (x, y, z, log w, log l, log h, sin, cos, vx, vy, vz) float32
    returns: [M, 10] (x, y, z, w, l, h, yaw, vx, vy, vz) float32, yaw = atan2(sin, cos) of the
    raw (unnormalised) values, in (-pi, pi].
    """
    a = check_array("anchor", anchor, (None, ANCHOR_DIM), np.float32)
    yaw = np.arctan2(a[:, ANCHOR_SIN_YAW], a[:, ANCHOR_COS_YAW])
    boxes = [a[:, ANCHOR_CENTER], np.exp(a[:, ANCHOR_SIZE]), yaw[:, None], a[:, ANCHOR_VELOCITY]]
    return np.concatenate(boxes, axis=1).astype(np.float32, copy=False)


@dataclass(frozen=True)
class Detections:
    """The detections of one frame in the lidar frame, sorted by ``scores`` descending: what the
    decoder gives, what `runtime.Result` holds (``Result.detections``) and what the submission
    writers (runtime.nuscenes_io) take.

    - boxes:      [M, 10] float32 (x, y, z, w, l, h, yaw, vx, vy, vz), the runtime.boxes layout
    - scores:     [M] float32, sigmoid(max_c cls) * sigmoid(centerness)
    - cls_scores: [M] float32, sigmoid(max_c cls); in official order (``aligned=False``) the i-th
                  value belongs to the i-th best instance by class score, not to box i (the official
                  misalignment, docs/model.md#the-misaligned-class-scores)
    - labels:     [M] int64, argmax class: an index into the model's class names
    - track_ids:  [M] int64, track id per detection (-1 = none)
    - slot_index: [M] int64, which of the N head slots each detection came from (None for
                  detections read back from a result file)
    """

    boxes: np.ndarray
    scores: np.ndarray
    cls_scores: np.ndarray
    labels: np.ndarray
    track_ids: np.ndarray
    slot_index: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.scores.shape[0])


def more_confident_near(xy: np.ndarray, labels: np.ndarray, limit: np.ndarray) -> np.ndarray:
    """Boxes listed in descending confidence -> [N] bool: box i lies within limit[i] (ground plane,
    the units of xy) of an earlier box j < i of the same label.

    xy [N, 2] float64 centres, labels [N] int, limit [N] float64 (each box's own distance).
    """
    d = np.linalg.norm(xy[:, None, :] - xy[None, :, :], axis=2)
    earlier = np.tri(len(xy), k=-1, dtype=bool)  # earlier[i, j]: j < i
    near: np.ndarray = ((labels[:, None] == labels[None, :]) & earlier & (d < limit[:, None])).any(axis=1)
    return near


def suppress_near(xy: np.ndarray, labels: np.ndarray, limit: np.ndarray) -> np.ndarray:
    """Greedy suppression of boxes listed in descending confidence -> [N] bool, True = kept.

    Box i is dropped when it lies within limit[i] (ground plane) of a more confident *kept* box
    of its label, so a dropped box suppresses nothing. xy [N, 2], labels [N], limit [N].
    """
    kept = np.zeros(len(xy), bool)
    for i in range(len(xy)):
        others = kept & (labels == labels[i])
        kept[i] = not bool((np.linalg.norm(xy[others] - xy[i], axis=1) < limit[i]).any())
    return kept


def decode(
    classification: np.ndarray,
    quality: np.ndarray,
    anchor: np.ndarray,
    instance_id: np.ndarray,
    *,
    num_output: int = 300,
    cls_threshold: float | None = None,
    aligned_cls_scores: bool = False,
    duplicate_distance: np.ndarray | None = None,
) -> Detections:
    """Official squeeze-mode decoding (docs/model.md#decoding), with two opt-in changes.

    Steps: s, label = max / argmax of sigmoid(cls); keep the top ``num_output`` by s (sorted,
    stable ties); score = s * sigmoid(centerness); sort by score descending (stable); gather
    boxes, labels and ids in that order.

    Args:
        classification: [N, num_classes] float32 logits of the final layer ([1, N, ...] accepted).
        quality: [N, 2] float32 logits (centerness, yawness) of the final layer.
        anchor: [N, 11] float32 final anchors (x, y, z, log w, log l, log h, sin, cos, vx, vy, vz).
        instance_id: [N] int64 id per slot (-1 = none).
        num_output: how many instances to keep by class score (official 300).
        cls_threshold: if set, drop the kept instances whose sigmoid(max_c cls) < threshold (official: None).
        aligned_cls_scores: reorder ``cls_scores`` together with the boxes (official: False).
        duplicate_distance: [num_classes] float metres; if set (with aligned_cls_scores only), drop
            every kept box whose centre lies, in the ground plane, within its class's distance of a
            more confident kept box of its class (``suppress_near``; not in the paper or the
            official code, docs/model.md#duplicate-suppression).

    Returns:
        The kept detections, sorted by score descending.

    Raises:
        runtime.InputError: an array of another shape or dtype, naming it.
        ValueError: num_output outside 1..N, or duplicate_distance without aligned_cls_scores.
    """
    cls = check_array("classification", classification, (None, None), np.float32)
    n = cls.shape[0]
    qual = check_array("quality", quality, (n, 2), np.float32)
    anc = check_array("anchor", anchor, (n, ANCHOR_DIM), np.float32)
    ids = check_array("instance_id", instance_id, (n,), np.int64)
    if not 0 < num_output <= n:
        raise ValueError(f"num_output: expected 1..{n}, got {num_output}")

    prob = sigmoid(cls)
    s = prob.max(axis=1)
    label = prob.argmax(axis=1).astype(np.int64)
    keep = topk_indices(s, num_output)
    if cls_threshold is not None:
        keep = keep[s[keep] >= np.float32(cls_threshold)]
    s_keep = s[keep]
    score = s_keep * sigmoid(qual[keep, QUALITY_CENTERNESS])
    order = descending_order(score)
    slots = keep[order]
    if duplicate_distance is not None:
        if not aligned_cls_scores:
            raise ValueError("duplicate_distance: needs aligned_cls_scores=True (official order is not per box)")
        dist = check_array("duplicate_distance", duplicate_distance, (cls.shape[1],), np.float64)
        boxes_xy = anc[slots, ANCHOR_CENTER][:, :2].astype(np.float64)
        single = suppress_near(boxes_xy, label[slots], dist[label[slots]])
        order, slots = order[single], slots[single]
    return Detections(
        boxes=decode_boxes(anc[slots]),
        scores=score[order],
        cls_scores=s_keep[order] if aligned_cls_scores else s_keep,
        labels=label[slots],
        track_ids=ids[slots],
        slot_index=slots.astype(np.int64),
    )
