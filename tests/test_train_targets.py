"""Box target code and Hungarian assignment of the learnable queries (docs/model.md#matching),
against hand-worked small cases."""

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("scipy")

from export.train import targets
from export.train.targets import (
    ClassRules,
    assign,
    encode_box_target,
    match,
    match_cost,
)

CONE = (2.0, 2.0, 2.0, 1.0, 1.0, 1.0, 0.0, 0.0, 1.0, 1.0)
# 3 classes, class 2 behaves as the traffic cone.
RULES3 = ClassRules(num_classes=3, cls_wise_reg_weights=((2, CONE),), allow_reverse=())


def test_encode_box_target_logs_sizes_and_splits_yaw():
    box = torch.tensor([[1.0, 2.0, 0.5, 4.0, 2.0, 1.5, math.pi / 6, 1.0, -2.0]], dtype=torch.float64)
    code = encode_box_target(box)
    expected = [1.0, 2.0, 0.5, math.log(4.0), math.log(2.0), math.log(1.5), 0.5, math.sqrt(3) / 2, 1.0, -2.0]
    assert code.shape == (1, 10)
    np.testing.assert_allclose(code[0].numpy(), expected, atol=1e-12)


def test_encode_box_target_zeroes_nan_velocity_and_drops_vz():
    box = torch.tensor([[0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0, float("nan"), float("nan"), 7.0]])
    code = encode_box_target(box)
    assert code.shape == (1, 10)
    assert code[0, 8].item() == 0.0 and code[0, 9].item() == 0.0


@pytest.mark.parametrize(
    "bad, needle",
    [
        (torch.zeros(3, 7), "gt_boxes: expected a tensor [Ng, 9]"),
        (torch.tensor([[0.0, 0, 0, 0.0, 1, 1, 0, 0, 0]]), "sizes > 0"),
        (torch.zeros(2, 9, dtype=torch.int64), "floating-point"),
    ],
)
def test_encode_box_target_rejects_bad_boxes(bad, needle):
    with pytest.raises(ValueError) as e:
        encode_box_target(bad)
    assert needle in str(e.value)


def focal_cost(p, alpha=0.25, gamma=2.0, eps=1e-12):
    """Independent float64 re-statement of the matching's cls cost (docs/model.md#matching)."""
    return 2.0 * (alpha * (1 - p) ** gamma * -math.log(p + eps) - (1 - alpha) * p**gamma * -math.log(1 - p + eps))


def test_cls_cost_at_p_three_quarters_is_hand_value():
    # p = sigmoid(ln 3) = 0.75:
    #   pos = 0.25 * 0.0625 * -ln(0.75) = 0.0044950; neg = 0.75 * 0.5625 * -ln(0.25) = 0.5848427
    #   cost = 2 * (pos - neg) = -1.1606954
    logits = torch.full((1, 3), -20.0)
    logits[0, 1] = math.log(3.0)
    code = torch.zeros(1, 10)
    box = torch.zeros(1, 11)
    cost = match_cost(logits, box, torch.tensor([1]), code, RULES3)
    assert cost.shape == (1, 1)
    assert cost.item() == pytest.approx(-1.1606954, abs=1e-6)
    assert cost.item() == pytest.approx(focal_cost(0.75), abs=1e-6)


def test_box_cost_uses_xyz_and_log_size_only_and_cone_weights():
    # pred: origin, heading (0, 1), vz 5; GT code differs in x by 1, y by 2, log l by 0.5, and
    # in heading and velocity (which must not count).
    pred = torch.tensor([[0.0, 0, 0, 0, 0, 0, 0, 1, 0, 0, 5]])
    code = torch.tensor([[1.0, 2.0, 0.0, 0.5, 0.0, 0.0, 1.0, 0.0, 3.0, 3.0]] * 2)
    logits = torch.zeros(1, 3)  # p = 0.5 for every class
    labels = torch.tensor([0, 2])  # an ordinary class and the cone
    cost = match_cost(logits, pred, labels, code, RULES3)
    cls_half = focal_cost(0.5)  # = -0.25 ln 2
    # ordinary: 0.25 * (2 * (1 + 2 + 0) + 0.5 * 0.5) = 1.5625
    # cone:     0.25 * (4 * (1 + 2 + 0) + 0.5 * 0.5) = 3.0625 (xyz weight 2 x 2)
    assert cost[0, 0].item() == pytest.approx(cls_half + 1.5625, abs=1e-6)
    assert cost[0, 1].item() == pytest.approx(cls_half + 3.0625, abs=1e-6)
    assert cls_half == pytest.approx(-0.25 * math.log(2), abs=1e-9)


def test_non_finite_cost_becomes_1e8():
    pred = torch.zeros(2, 11)
    pred[1, 0] = float("nan")
    cost = match_cost(torch.zeros(2, 3), pred, torch.tensor([0]), torch.zeros(1, 10), RULES3)
    assert cost[1, 0].item() == 1e8
    assert cost[0, 0].item() < 1.0


def gt_1d(xs, label=0):
    code = torch.zeros(len(xs), 10)
    code[:, 0] = torch.tensor(xs)
    code[:, 7] = 1.0
    return torch.full((len(xs),), label, dtype=torch.int64), code


def test_hungarian_takes_global_optimum_not_greedy():
    # Box cost along x = 0.25 * 2 * |dx| = 0.5 |dx|; equal cls logits.
    # GT at x = 0 and x = 0.6; predictions at 0.2, -0.6, -2.
    # costs: p0 (0.1, 0.2), p1 (0.3, 0.6), p2 (1.0, 1.3).
    # Greedy (p0-g0, then p1-g1) = 0.7; optimum p0-g1 + p1-g0 = 0.5.
    labels, code = gt_1d([0.0, 0.6])
    pred = torch.zeros(3, 11)
    pred[:, 0] = torch.tensor([0.2, -0.6, -2.0])
    pred[:, 7] = 1.0
    rows, cols = match(torch.zeros(3, 3), pred, labels, code, RULES3)
    assert dict(zip(rows.tolist(), cols.tolist())) == {0: 1, 1: 0}


def test_cls_cost_decides_between_equidistant_queries():
    # Two queries at the GT position; query 1 is confident in the GT class (p = 0.75), query 0
    # in another class. The GT goes to query 1.
    labels, code = gt_1d([0.0], label=1)
    pred = torch.zeros(2, 11)
    pred[:, 7] = 1.0
    logits = torch.full((2, 3), -3.0)
    logits[0, 0] = 3.0
    logits[1, 1] = math.log(3.0)
    rows, cols = match(logits, pred, labels, code, RULES3)
    assert rows.tolist() == [1] and cols.tolist() == [0]


def test_assign_fills_background_labels_codes_and_instance_weights():
    B, N = 2, 4
    pred = torch.zeros(B, N, 11)
    pred[..., 7] = 1.0
    pred[0, :, 0] = torch.tensor([0.0, 5.0, 10.0, 15.0])
    code0 = torch.zeros(2, 10)
    code0[:, 0] = torch.tensor([10.2, 0.1])
    code0[:, 3:6] = 0.3
    code0[:, 7] = 1.0
    labels0 = torch.tensor([2, 0])  # cone at x = 10.2 -> query 2; class 0 at 0.1 -> query 0
    t = assign(
        torch.zeros(B, N, 3), pred, [labels0, torch.zeros(0, dtype=torch.int64)], [code0, torch.zeros(0, 10)], RULES3
    )
    assert t.cls_target.tolist() == [[0, 3, 2, 3], [3, 3, 3, 3]]
    assert t.pos.tolist() == [[True, False, True, False], [False] * 4]
    assert t.num_pos == 2
    torch.testing.assert_close(t.box_target[0, 2], code0[0])
    torch.testing.assert_close(t.box_target[0, 0], code0[1])
    assert t.box_target[0, 1].abs().sum() == 0 and t.box_target[1].abs().sum() == 0
    torch.testing.assert_close(t.inst_weight[0, 2], torch.tensor(CONE))
    torch.testing.assert_close(t.inst_weight[0, 0], torch.ones(10))
    assert t.inst_weight[0, 1].abs().sum() == 0


def test_assign_rejects_out_of_range_labels_and_class_count():
    pred = torch.zeros(1, 2, 11)
    with pytest.raises(ValueError, match=r"gt_labels in \[0, 3\)"):
        assign(torch.zeros(1, 2, 3), pred, [torch.tensor([-1])], [torch.zeros(1, 10)], RULES3)
    with pytest.raises(ValueError, match="expected 3 classes"):
        assign(torch.zeros(1, 2, 10), pred, [torch.tensor([0])], [torch.zeros(1, 10)], RULES3)


def test_rules_from_official_class_names():
    from export.config import CLASS_NAMES

    r = ClassRules.from_class_names(CLASS_NAMES)
    assert r == targets.DEFAULT_RULES
    assert r.cls_wise_reg_weights == ((9, CONE),) and r.allow_reverse == (5,)
    assert ClassRules.from_class_names(["car", "pedestrian"]) == ClassRules(2, (), ())


# -- track assignment: pairs fixed before the Hungarian step ------------------------------------


def test_fixed_pair_is_kept_and_the_rest_is_matched_optimally():
    # The costs of test_hungarian_takes_global_optimum_not_greedy: alone, p0-g1 + p1-g0.
    # Fixing p2-g0 (a propagated instance that tracked g0, although it is far) leaves g1,
    # whose cheapest query is p0 (0.2 against 0.6 for p1).
    labels, code = gt_1d([0.0, 0.6])
    pred = torch.zeros(3, 11)
    pred[:, 0] = torch.tensor([0.2, -0.6, -2.0])
    pred[:, 7] = 1.0
    fixed = (np.array([2]), np.array([0]))
    rows, cols = match(torch.zeros(3, 3), pred, labels, code, RULES3, fixed)
    assert rows.tolist() == [0, 2] and cols.tolist() == [1, 0]
    # Fixing every GT leaves nothing to the Hungarian step.
    rows, cols = match(torch.zeros(3, 3), pred, labels, code, RULES3, (np.array([2, 1]), np.array([1, 0])))
    assert rows.tolist() == [1, 2] and cols.tolist() == [0, 1]
    # No pairs: the plain Hungarian result.
    rows, cols = match(torch.zeros(3, 3), pred, labels, code, RULES3, (np.zeros(0, int), np.zeros(0, int)))
    assert dict(zip(rows.tolist(), cols.tolist())) == {0: 1, 1: 0}


@pytest.mark.parametrize(
    "fixed",
    [
        (np.array([0, 0]), np.array([0, 1])),  # one query twice
        (np.array([0, 1]), np.array([1, 1])),  # one GT twice
        (np.array([3]), np.array([0])),  # query out of range
        (np.array([0]), np.array([2])),  # GT out of range
        (np.array([0, 1]), np.array([0])),  # unequal lengths
    ],
)
def test_bad_fixed_pairs_are_rejected(fixed):
    labels, code = gt_1d([0.0, 0.6])
    with pytest.raises(ValueError, match="fixed pairs must be distinct predictions in"):
        match(torch.zeros(3, 3), torch.zeros(3, 11), labels, code, RULES3, fixed)


def test_assign_applies_fixed_pairs_per_sample_and_records_the_gt_index():
    labels, code = gt_1d([0.0, 0.6])
    pred = torch.zeros(2, 3, 11)
    pred[..., 0] = torch.tensor([0.2, -0.6, -2.0])
    pred[..., 7] = 1.0
    t = assign(
        torch.zeros(2, 3, 3), pred, [labels, labels], [code, code], RULES3, [(np.array([2]), np.array([0])), None]
    )
    assert t.gt_index.tolist() == [[1, -1, 0], [1, 0, -1]]
    assert t.pos.tolist() == [[True, False, True], [True, True, False]]
