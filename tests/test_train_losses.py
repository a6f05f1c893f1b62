"""Training losses (docs/model.md#losses) against hand-worked small cases."""

import math

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("scipy")

from export.train import losses
from export.train.losses import (
    centerness_loss,
    dense_depth_loss,
    detection_losses,
    dn_losses,
    duplicate_negative_loss,
    focal_loss,
    near_gt_negatives,
    sparse4d_losses,
    yawness_loss,
)
from export.train.targets import ClassRules, Targets

EPS32 = 1.1920929e-07
LN2 = math.log(2.0)
CONE = (2.0, 2.0, 2.0, 1.0, 1.0, 1.0, 0.0, 0.0, 1.0, 1.0)
# 3 classes: class 1 is reversible (barrier), class 2 is the cone.
RULES3 = ClassRules(num_classes=3, cls_wise_reg_weights=((2, CONE),), allow_reverse=(1,))


def test_focal_loss_labels_background_and_dn_negatives_equal_all_negative():
    logits = torch.zeros(3, 10)  # p = 0.5 everywhere
    # all-negative element: (1 - 0.25) * 0.5^2 * ln 2; 30 elements; weight 2; avg_factor 1
    hand = 2.0 * 30 * 0.75 * 0.25 * LN2 / (1.0 + EPS32)
    got = focal_loss(logits, torch.tensor([10, -1, -3]), avg_factor=1.0)
    assert got.item() == pytest.approx(hand, rel=1e-6)
    assert hand == pytest.approx(7.79790, abs=1e-4)  # 11.25 ln 2


def test_focal_loss_positive_element_and_avg_factor():
    logits = torch.zeros(1, 10)
    # label 3: element 3 is positive 0.25 * 0.5^2 * ln 2, the other 9 negative 0.75 * 0.25 * ln 2
    hand = 2.0 * (0.25 * 0.25 * LN2 + 9 * 0.75 * 0.25 * LN2) / (4.0 + EPS32)
    assert focal_loss(logits, torch.tensor([3]), avg_factor=4.0).item() == pytest.approx(hand, rel=1e-6)
    # a confident correct logit costs little: p = 0.75 -> 0.25 * 0.0625 * -ln 0.75 per positive
    one = torch.full((1, 1), math.log(3.0))
    assert focal_loss(one, torch.tensor([0]), 1.0).item() == pytest.approx(
        2.0 * 0.25 * 0.0625 * -math.log(0.75) / (1 + EPS32), rel=1e-5
    )


def test_centerness_target_is_exp_minus_distance_and_keeps_gradient():
    pred = torch.zeros(1, 3, requires_grad=True)
    target = torch.tensor([[3.0, 4.0, 0.0]])  # distance 5 -> C = e^-5
    logit = torch.ones(1, requires_grad=True)
    loss = centerness_loss(logit, pred, target, avg_factor=2.0)
    c = math.exp(-5.0)
    # BCE with logits at x = 1: max(x, 0) - x C + ln(1 + e^-1)
    hand = (1.0 - c + math.log(1 + math.exp(-1.0))) / (2.0 + EPS32)
    assert loss.item() == pytest.approx(hand, rel=1e-6)
    loss.backward()
    # dL/dC = -x = -1; dC/dpred = C (target - pred)/|target - pred| -> dL/dpred = -C (0.6, 0.8, 0) / 2
    torch.testing.assert_close(pred.grad, torch.tensor([[-0.6 * c, -0.8 * c, 0.0]]) / 2, rtol=1e-5, atol=1e-9)
    assert logit.grad.item() == pytest.approx((1 / (1 + math.exp(-1)) - c) / 2, rel=1e-5)


@pytest.mark.parametrize("pred_heading, y", [((0.0, 1.0), 1.0), ((0.0, -1.0), 0.0), ((1.0, 0.1), 1.0)])
def test_yawness_target_is_binary_cos_sim_sign(pred_heading, y):
    box_pred = torch.zeros(1, 10)
    box_pred[0, 6:8] = torch.tensor(pred_heading)
    box_target = torch.zeros(1, 10)
    box_target[0, 7] = 1.0  # yaw 0: (sin, cos) = (0, 1)
    logit = torch.full((1,), math.log(3.0))  # y_hat = 0.75
    hand = -math.log(0.75) * 0.25**2 if y else -math.log(0.25) * 0.75**2
    assert yawness_loss(logit, box_pred, box_target, 1.0).item() == pytest.approx(hand / (1 + EPS32), rel=1e-5)


def one_query_case(label, pred_row, target_row, cls_logit=2.0, quality=(0.0, 0.0), inst_weight=None, num_pos=1):
    """B = 1, N = 2 queries; query 0 matched to (label, target_row), query 1 background."""
    B, N, C = 1, 2, 3
    cls = torch.full((B, N, C), -10.0)
    cls[0, 0, label] = cls_logit
    pred = torch.zeros(B, N, 11)
    pred[0, 0, :10] = torch.tensor(pred_row)
    quality_t = torch.zeros(B, N, 2)
    quality_t[0, 0] = torch.tensor(quality)
    box_t = torch.zeros(B, N, 10)
    box_t[0, 0] = torch.tensor(target_row)
    w = torch.zeros(B, N, 10)
    w[0, 0] = torch.tensor(inst_weight) if inst_weight is not None else 1.0
    cls_t = torch.tensor([[label, C]])
    return cls, pred, quality_t, Targets(cls_t, box_t, w, cls_t < C)


def test_box_loss_weights_ordinary_class():
    # |diff| = 1 in x, 0.5 in log l, 2 in cos (heading opposite), 1 in vx:
    # 0.25 * (2 * 1 + 1 * 0.5 + 1 * 2 + 1 * 1) = 1.375
    cls, pred, q, t = one_query_case(0, [1, 0, 0, 0.5, 0, 0, 0, -1, 1, 0], [0, 0, 0, 0, 0, 0, 0, 1, 0, 0])
    out = detection_losses(cls, pred, q, t, RULES3)
    assert out["box"].item() == pytest.approx(1.375 / (1 + EPS32), rel=1e-6)


def test_box_loss_cone_weights_ignore_heading_and_double_xyz():
    # cone: u = (2, 2, 2, 1, 1, 1, 0, 0, 1, 1) x (2, 2, 2, 1, ...) on |diff| = 2 in x, 0.5 in
    # log l, 2 in cos, 1 in vx: 0.25 * (4 * 2 + 1 * 0.5 + 0 * 2 + 1 * 1) = 2.375
    # (without the cone rule it would be 0.25 * (2 * 2 + 0.5 + 2 + 1) = 1.875)
    cls, pred, q, t = one_query_case(
        2, [2, 0, 0, 0.5, 0, 0, 0, -1, 1, 0], [0, 0, 0, 0, 0, 0, 0, 1, 0, 0], inst_weight=CONE
    )
    assert detection_losses(cls, pred, q, t, RULES3)["box"].item() == pytest.approx(2.375 / (1 + EPS32), rel=1e-6)
    # heading alone: the cone pays nothing
    cls, pred, q, t = one_query_case(
        2, [0, 0, 0, 0, 0, 0, 0, -1, 0, 0], [0, 0, 0, 0, 0, 0, 0, 1, 0, 0], inst_weight=CONE
    )
    assert detection_losses(cls, pred, q, t, RULES3)["box"].item() == 0.0


def test_barrier_heading_flip_removes_yaw_loss_and_sets_yawness_one():
    # pred heading (0, -1) opposes target (0, 1): the barrier target flips to (0, -1).
    row_p, row_t = [0, 0, 0, 0, 0, 0, 0, -1, 0, 0], [0, 0, 0, 0, 0, 0, 0, 1, 0, 0]
    ql = math.log(3.0)  # yawness y_hat = 0.75
    cls, pred, q, t = one_query_case(1, row_p, row_t, quality=(0.0, ql))
    out = detection_losses(cls, pred, q, t, RULES3)
    assert out["box"].item() == 0.0
    assert out["yns"].item() == pytest.approx(-math.log(0.75) * 0.0625 / (1 + EPS32), rel=1e-5)
    # the same rows for an ordinary class: |(-1) - 1| = 2 in cos, yawness target 0
    cls, pred, q, t = one_query_case(0, row_p, row_t, quality=(0.0, ql))
    out = detection_losses(cls, pred, q, t, RULES3)
    assert out["box"].item() == pytest.approx(0.25 * 2.0 / (1 + EPS32), rel=1e-6)
    assert out["yns"].item() == pytest.approx(-math.log(0.25) * 0.5625 / (1 + EPS32), rel=1e-5)


def test_reg_gate_drops_low_score_positives_but_keeps_them_in_num_pos():
    # Two matched queries with the same box error 0.25 * 2 * 1 = 0.5 each; query 1 has max
    # score sigmoid(-4) = 0.018 <= 0.05 -> no box/quality loss, but num_pos = 2.
    B, N, C = 1, 3, 3
    cls = torch.full((B, N, C), -10.0)
    cls[0, 0, 0] = 1.0
    cls[0, 1, 0] = -4.0
    pred = torch.zeros(B, N, 11)
    pred[0, :2, 0] = 1.0
    box_t = torch.zeros(B, N, 10)
    cls_t = torch.tensor([[0, 0, C]])
    w = torch.zeros(B, N, 10)
    w[0, :2] = 1.0
    t = Targets(cls_t, box_t, w, cls_t < C)
    quality = torch.zeros(B, N, 2)
    out = detection_losses(cls, pred, quality, t, RULES3)
    assert out["box"].item() == pytest.approx(0.5 / (2 + EPS32), rel=1e-6)
    # centerness: one row, logit 0 -> BCE = ln 2 whatever the target
    assert out["cns"].item() == pytest.approx(LN2 / (2 + EPS32), rel=1e-6)
    # cls: over all 3 queries, divided by num_pos = 2 (just above the gate, 0.05 = sigmoid(-2.944))
    cls2 = cls.clone()
    cls2[0, 1, 0] = -2.9
    out2 = detection_losses(cls2, pred, quality, t, RULES3)
    assert out2["box"].item() == pytest.approx(1.0 / (2 + EPS32), rel=1e-6)


def test_no_positive_gives_zero_regression_and_num_pos_one():
    B, N, C = 1, 2, 3
    cls = torch.zeros(B, N, C)
    cls_t = torch.full((B, N), C)
    t = Targets(cls_t, torch.zeros(B, N, 10), torch.zeros(B, N, 10), cls_t < C)
    out = detection_losses(cls, torch.zeros(B, N, 11), torch.zeros(B, N, 2), t, RULES3)
    assert out["box"].item() == 0.0 and out["cns"].item() == 0.0 and out["yns"].item() == 0.0
    assert out["cls"].item() == pytest.approx(2.0 * 6 * 0.75 * 0.25 * LN2 / (1 + EPS32), rel=1e-6)


def test_dn_losses_count_negatives_in_normaliser_and_skip_invalid_rows():
    # rows: 0 label 2 (cone class; dn has no cone weights, heading counts), 1 label -3 (valid
    # negative), 2 label -1 (invalid pad), 3 label 0 but invalid.
    B, D, C = 1, 4, 3
    logits = torch.zeros(B, D, C)
    pred = torch.zeros(B, D, 11)
    pred[0, :, 7] = -1.0  # heading (0, -1)
    pred[0, :, 0] = 1.0
    box_t = torch.zeros(B, D, 10)
    box_t[0, :, 7] = 1.0
    cls_t = torch.tensor([[2, -3, -1, 0]])
    valid = torch.tensor([[True, True, False, False]])
    out = dn_losses(logits, pred, cls_t, box_t, valid)
    num_dn = 2.0
    # focal: row 0: 1 positive + 2 negatives; row 1: 3 negatives
    hand_cls = 2.0 * (0.25 * 0.25 * LN2 + 5 * 0.75 * 0.25 * LN2) / (num_dn + EPS32)
    assert out["cls_dn"].item() == pytest.approx(hand_cls, rel=1e-6)
    # box: row 0 only: 0.25 * (2 * |1 - 0| + 1 * |-1 - 1|) = 1.0
    assert out["box_dn"].item() == pytest.approx(1.0 / (num_dn + EPS32), rel=1e-6)


def test_sparse4d_losses_names_every_layer_and_uses_temporal_dn_after_layer_0():
    from types import SimpleNamespace

    B, N, D, C, L = 1, 3, 2, 3, 3
    pred = [torch.zeros(B, N + D, 11) for _ in range(L)]
    cls = [torch.zeros(B, N + D, C) for _ in range(L)]
    qual = [torch.zeros(B, N + D, 2) for _ in range(L)]
    gt_l = [torch.tensor([0])]
    gt_c = [torch.zeros(1, 10)]
    fresh = SimpleNamespace(
        cls_target=torch.tensor([[0, -3]]), box_target=torch.zeros(B, D, 10), valid=torch.tensor([[True, True]])
    )
    temporal = SimpleNamespace(
        cls_target=torch.tensor([[-1, -3]]), box_target=torch.zeros(B, D, 10), valid=torch.tensor([[True, False]])
    )
    out = sparse4d_losses(pred, cls, qual, gt_l, gt_c, N, dn=fresh, dn_temporal=temporal, rules=RULES3)
    names = {f"loss_{k}_{i}" for i in range(L) for k in ("cls", "box", "cns", "yns", "cls_dn", "box_dn")}
    assert set(out) == names
    # layer 0 on fresh: 2 valid rows, 1 positive element -> (pos + 5 neg) / 2;
    # later layers on temporal: 1 valid all-negative row -> 3 neg / 1
    assert out["loss_cls_dn_0"].item() == pytest.approx(2 * (0.25 + 5 * 0.75) * 0.25 * LN2 / (2 + EPS32), rel=1e-6)
    assert out["loss_cls_dn_2"].item() == pytest.approx(2 * 3 * 0.75 * 0.25 * LN2 / (1 + EPS32), rel=1e-6)
    with pytest.raises(ValueError, match="every layer"):
        sparse4d_losses(pred, [None] * L, qual, gt_l, gt_c, N, rules=RULES3)


def test_near_gt_negatives_marks_unmatched_queries_within_their_class_distance_of_a_gt():
    # GT: class 0 at the origin (distance 2 m), class 2 at (10, 0) (distance 4 m)
    gt_l = torch.tensor([0, 2])
    gt_c = torch.zeros(2, 10)
    gt_c[1, 0] = 10.0
    distance = torch.tensor([2.0, 2.0, 4.0])
    box = torch.zeros(5, 11)
    box[:, :2] = torch.tensor([[0.0, 0.0], [1.9, 0.0], [0.0, 2.1], [7.0, 0.0], [10.0, 1.0]])
    pos = torch.tensor([True, False, False, False, False])
    near = near_gt_negatives(box, pos, gt_l, gt_c, distance)
    expected = torch.zeros(5, 3, dtype=torch.bool)
    expected[1, 0] = True  # 1.9 m from the class-0 GT
    expected[3, 2] = expected[4, 2] = True  # 3 m and 1 m from the class-2 GT (4 m)
    # query 0 is the matched one; query 2 is 2.1 m away (beyond 2 m); nothing in class 1 (no GT)
    assert torch.equal(near, expected)
    assert not near_gt_negatives(box, pos, torch.zeros(0, dtype=torch.int64), torch.zeros(0, 10), distance).any()


def test_duplicate_negative_loss_is_the_focal_negative_term_without_damping():
    logits = torch.tensor([[0.0, math.log(3.0)], [5.0, 5.0]])  # p = 0.5, 0.75 in row 0
    near = torch.tensor([[True, True], [False, False]])
    # weight 1.5 * 2.0 * 0.75 * (-ln 0.5 - ln 0.25) / 2
    hand = 1.5 * 2.0 * 0.75 * (LN2 + math.log(4.0)) / (2.0 + EPS32)
    assert duplicate_negative_loss(logits, near, 2.0, 1.5).item() == pytest.approx(hand, rel=1e-6)
    # stronger than the focal loss's negative term on a confident duplicate: no p^gamma factor
    one = torch.tensor([[0.0]])
    focal_neg = focal_loss(one, torch.tensor([1]), 1.0)
    assert duplicate_negative_loss(one, torch.tensor([[True]]), 1.0, 1.0).item() == pytest.approx(
        focal_neg.item() / 0.25, rel=1e-6
    )


def test_sparse4d_losses_adds_loss_dup_per_layer_only_when_asked():
    B, N, C, L = 1, 2, 3, 2
    pred = [torch.zeros(B, N, 11) for _ in range(L)]
    for p in pred:
        p[0, 1, 0] = 1.0  # query 1 sits 1 m from the GT; query 0 on it
    cls = [torch.zeros(B, N, C) for _ in range(L)]
    qual = [torch.zeros(B, N, 2) for _ in range(L)]
    gt_l, gt_c = [torch.tensor([1])], [torch.zeros(1, 10)]
    official = sparse4d_losses(pred, cls, qual, gt_l, gt_c, N, rules=RULES3)
    assert not any(k.startswith("loss_dup") for k in official)
    out = sparse4d_losses(
        pred, cls, qual, gt_l, gt_c, N, rules=RULES3, duplicate_negatives=(1.0, torch.full((C,), 2.0))
    )
    assert {k for k in out if k.startswith("loss_dup")} == {"loss_dup_0", "loss_dup_1"}
    for k in official:
        assert torch.equal(out[k], official[k])  # the official terms are unchanged
    # one matched query, so one unmatched query near the class-1 GT: 2 * 0.75 * ln 2 / 1
    assert out["loss_dup_1"].item() == pytest.approx(2.0 * 0.75 * LN2 / (1 + EPS32), rel=1e-6)


def test_dense_depth_loss_masks_empty_cells_and_clamps_far_predictions():
    # level 0: B = 1, K = 1, 1 x 2 cells: gt (10, -1), pred (12, 5) -> |12 - 10| = 2, 1 valid
    # level 1: 1 x 2 cells: gt (50, 55), pred (70 -> clamp 60, nan) -> |60 - 50| = 10, 1 valid
    p0 = torch.tensor([12.0, 5.0]).reshape(1, 1, 1, 2)
    g0 = torch.tensor([10.0, -1.0]).reshape(1, 1, 1, 2)
    p1 = torch.tensor([70.0, float("nan")]).reshape(1, 1, 1, 2)
    g1 = torch.tensor([50.0, 55.0]).reshape(1, 1, 1, 2)
    # per level: sum / (n_valid * L) * 0.2 with L = 2: 0.2 * (2 / 2 + 10 / 2) = 1.2
    assert dense_depth_loss([p0, p1], [g0, g1]).item() == pytest.approx(1.2, rel=1e-6)
    p1.requires_grad_(True)
    dense_depth_loss([p0, p1], [g0, g1]).backward()
    assert p1.grad.abs().sum().item() == 0.0  # clamped above 60: no gradient


def test_official_weights():
    assert losses.REG_WEIGHTS == (2.0, 2.0, 2.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    assert (losses.CLS_LOSS_WEIGHT, losses.BOX_LOSS_WEIGHT, losses.CLS_THRESHOLD_TO_REG) == (2.0, 0.25, 0.05)
