"""Temporal instance denoising (docs/model.md#denoising) against hand-worked small cases."""

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("scipy")

from export.train.denoising import (
    DN_NOISE_SCALE,
    DenoisingSampler,
    DnBatch,
    DnCache,
    DnTargets,
    attention_mask,
)


def code_at(x, y=0.0, log_size=0.5):
    """A 10-dim box code at (x, y, 0) with heading 0 (sin 0, cos 1)."""
    return [x, y, 0.0, log_size, log_size, log_size, 0.0, 1.0, 0.0, 0.0]


def gen(seed=0):
    return torch.Generator().manual_seed(seed)


# sample 0: 2 GT far apart; sample 1: 1 GT (padded to M = 2 with a zero code at the origin).
GT_LABELS = [torch.tensor([4, 7]), torch.tensor([2])]
GT_CODE = [torch.tensor([code_at(100.0), code_at(-100.0)]), torch.tensor([code_at(0.0, 100.0)])]
GT_IDS = [torch.tensor([11, 12]), torch.tensor([21])]


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_label_valid_table_two_gt_one_pad(seed):
    # With GT 100 m apart, a positive row (offset < 1 sigma per element) is always cheaper for its
    # own GT than the negative row (offset >= 1 sigma), so per group, hand-worked:
    #   sample 0 rows [pos0, pos1, neg0, neg1] -> labels [4, 7, -3, -3], all valid, ids [11, 12, -1, -1]
    #   sample 1 rows [pos0, pos_pad, neg0, neg_pad]: the pad column (code 0, near the origin) takes
    #   pos_pad -> labels [2, -1, -3, -3], valid [T, F, T, F] (neg_pad: unmatched, pad source),
    #   ids [21, -1, -1, -1].
    s = DenoisingSampler(num_groups=3, num_temp_groups=2, max_dn_gt=16)
    dn = s.get_dn_anchors(GT_LABELS, GT_CODE, GT_IDS, gen(seed))
    assert (dn.num_gt, dn.rows_per_group, dn.num_rows) == (2, 4, 12)
    assert dn.anchor.shape == (2, 12, 11)
    t = dn.targets
    assert t.cls_target.tolist() == [[4, 7, -3, -3] * 3, [2, -1, -3, -3] * 3]
    assert t.valid.tolist() == [[True] * 12, [True, False, True, False] * 3]
    assert t.ids.tolist() == [[11, 12, -1, -1] * 3, [21, -1, -1, -1] * 3]
    # box targets: the matched GT code, 0 for unmatched rows and for the pad column
    box = t.box_target.reshape(2, 3, 4, 10)
    torch.testing.assert_close(box[0, :, 0], GT_CODE[0][0].expand(3, 10))
    torch.testing.assert_close(box[1, :, 0], GT_CODE[1][0].expand(3, 10))
    assert box[:, :, 2:].abs().sum() == 0 and box[1, :, 1].abs().sum() == 0


def test_noise_bounds_positive_within_sigma_negative_between_one_and_two_sigma():
    s = DenoisingSampler(num_groups=5, num_temp_groups=3, max_dn_gt=32)
    dn = s.get_dn_anchors(GT_LABELS, GT_CODE, GT_IDS, gen(7))
    a = dn.anchor.reshape(2, 5, 4, 11)
    sigma = torch.tensor(DN_NOISE_SCALE)
    for b, codes in enumerate(GT_CODE):
        gt = torch.zeros(2, 10)
        gt[: len(codes)] = codes
        pos = (a[b, :, :2, :10] - gt) / sigma  # [G, M, 10]
        neg = (a[b, :, 2:, :10] - gt) / sigma
        assert pos.abs().max() <= 1.0
        assert neg.abs().min() >= 1.0 - 1e-5 and neg.abs().max() <= 2.0 + 1e-5
        assert (neg > 0).any() and (neg < 0).any()  # random signs
    assert a[..., 10].abs().sum() == 0  # vz never noised


def test_same_generator_state_gives_same_groups():
    s = DenoisingSampler(3, 2, 16)
    a = s.get_dn_anchors(GT_LABELS, GT_CODE, GT_IDS, gen(5)).anchor
    b = s.get_dn_anchors(GT_LABELS, GT_CODE, GT_IDS, gen(5)).anchor
    c = s.get_dn_anchors(GT_LABELS, GT_CODE, GT_IDS, gen(6)).anchor
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_truncates_to_first_max_dn_gt_in_annotation_order():
    s = DenoisingSampler(num_groups=2, num_temp_groups=1, max_dn_gt=2)
    labels = [torch.tensor([0, 1, 2])]
    codes = [torch.tensor([code_at(0.0), code_at(100.0), code_at(200.0)])]
    dn = s.get_dn_anchors(labels, codes, [torch.tensor([5, 6, 7])], gen())
    assert dn.num_gt == 2
    assert sorted(set(dn.targets.cls_target[0].tolist())) == [-3, 0, 1]
    assert 7 not in dn.targets.ids[0].tolist()


def test_no_gt_in_batch_gives_no_dn():
    s = DenoisingSampler(3, 2, 16)
    empty = [torch.zeros(0, dtype=torch.int64)] * 2
    assert s.get_dn_anchors(empty, [torch.zeros(0, 10)] * 2, empty, gen()) is None


def test_attention_mask_pattern():
    # N = 2 normal queries, G = 2 groups of R = 2 rows; 1 = may NOT attend
    expected = [
        [0, 0, 1, 1, 1, 1],
        [0, 0, 1, 1, 1, 1],
        [1, 1, 0, 0, 1, 1],
        [1, 1, 0, 0, 1, 1],
        [1, 1, 1, 1, 0, 0],
        [1, 1, 1, 1, 0, 0],
    ]
    assert attention_mask(2, 2, 2).int().tolist() == expected
    dn = DenoisingSampler(3, 2, 16).get_dn_anchors(GT_LABELS, GT_CODE, GT_IDS, gen())
    m = dn.attn_mask(5)
    assert m.shape == (17, 17) and m.dtype == torch.bool
    assert not m[:5, :5].any() and m[:5, 5:].all() and m[5:, :5].all()
    assert not m[5:9, 5:9].any() and m[5:9, 9:].all()


# --- temporal groups, on hand-built caches ----------------------------------------------------


def fresh_batch(B, G, R, ids, cls, valid, box):
    """A DnBatch with given targets (tensors [B, G*R, ...]) and anchors = 0."""
    t = DnTargets(torch.tensor(cls), torch.tensor(box, dtype=torch.float32), torch.tensor(valid), torch.tensor(ids))
    return DnBatch(torch.zeros(B, G * R, 11), t, num_groups=G, num_gt=R // 2, has_ids=True)


def test_update_dn_retargets_by_id_and_vanished_object_becomes_background():
    # B = 1, G = 3, Gt = 2, R = R' = 2, N = 1 normal query, feature width C = 1.
    # current frame GT: id 11 (code x = 5) and id 13 (code x = 9);
    # current rows per group: [id 11 matched, id -1 unmatched] in g0 and g1, [13, -1] in g2.
    cur_box = [[code_at(5.0), [0.0] * 10, code_at(5.0), [0.0] * 10, code_at(9.0), [0.0] * 10]]
    dn = fresh_batch(
        1, 3, 2, ids=[[11, -1, 11, -1, 13, -1]], cls=[[1, -3, 1, -3, 2, -3]], valid=[[True] * 6], box=cur_box
    )
    s = DenoisingSampler(num_groups=3, num_temp_groups=2, max_dn_gt=4)
    # cached g0: [id 11 (class 1), id 12 (class 4, vanished now)]; cached g1: [-1 (class -3), 11]
    s.cache = DnCache(
        feature=torch.tensor([[[[100.0], [101.0]], [[110.0], [111.0]]]]),
        anchor=torch.full((1, 2, 2, 11), 7.0),
        cls_target=torch.tensor([[[1, 4], [-3, 1]]]),
        valid=torch.tensor([[[True, True], [True, False]]]),
        ids=torch.tensor([[[11, 12], [-1, 11]]]),
    )
    f = torch.arange(7.0).reshape(1, 7, 1).requires_grad_(True)
    a = torch.zeros(1, 7, 11, requires_grad=True)
    f2, a2, t = s.update_dn(f, a, dn, mask=torch.tensor([True]))
    # group 0 <- cache g0: id 11 -> current box of id 11 (x = 5), class 1; id 12 vanished -> -1, box 0
    # group 1 <- cache g1: id -1 matches the current -1 row (box 0), keeps -3; id 11 -> x = 5
    # group 2: fresh
    assert t.cls_target.tolist() == [[1, -1, -3, 1, 2, -3]]
    assert t.valid.tolist() == [[True, True, True, False, True, True]]
    assert t.ids.tolist() == [[11, 12, -1, 11, 13, -1]]
    expected_box = torch.tensor([code_at(5.0), [0.0] * 10, [0.0] * 10, code_at(5.0), code_at(9.0), [0.0] * 10])
    torch.testing.assert_close(t.box_target[0], expected_box)
    assert f2[0, :, 0].tolist() == [0.0, 100.0, 101.0, 110.0, 111.0, 5.0, 6.0]
    assert (a2[0, 1:5] == 7.0).all() and (a2[0, 5:] == 0.0).all()
    # gradient reaches the normal row and the fresh group only
    f2.sum().backward()
    assert f.grad[0, :, 0].tolist() == [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0]


def test_update_dn_keeps_fresh_groups_where_mask_false_and_drops_cache_without_mask():
    dn = fresh_batch(
        2,
        2,
        2,
        ids=[[3, -1, 3, -1]] * 2,
        cls=[[0, -3, 0, -3]] * 2,
        valid=[[True] * 4] * 2,
        box=[[code_at(1.0), [0.0] * 10] * 2] * 2,
    )
    s = DenoisingSampler(num_groups=2, num_temp_groups=1, max_dn_gt=4)
    cache = DnCache(
        torch.full((2, 1, 2, 1), 9.0),
        torch.zeros(2, 1, 2, 11),
        torch.tensor([[[5, 5]]] * 2),
        torch.ones(2, 1, 2, dtype=torch.bool),
        torch.tensor([[[8, 8]]] * 2),
    )
    s.cache = cache
    f = torch.zeros(2, 4, 1)
    f2, _, t = s.update_dn(f, torch.zeros(2, 4, 11), dn, mask=torch.tensor([False, True]))
    assert f2[0].flatten().tolist() == [0.0] * 4  # sample 0: fresh
    assert f2[1].flatten().tolist() == [9.0, 9.0, 0.0, 0.0]  # sample 1: group 0 from the cache
    assert t.cls_target.tolist() == [[0, -3, 0, -3], [-1, -1, 0, -3]]  # id 8 is gone: background
    s.cache = cache
    f3, _, t3 = s.update_dn(f, torch.zeros(2, 4, 11), dn, mask=None)  # bank just reset
    assert s.cache is None and f3 is f and t3 is dn.targets


@pytest.mark.parametrize(
    "cached_rows, expected_ids, expected_valid, expected_cls",
    [
        # R' = 2 < R = 4: padded with feature 0, class 0, valid False, id 0
        (2, [30, -1, 0, 0], [True, True, False, False], [6, -3, 0, 0]),
        # R' = 6 > R = 4: the first 4 rows
        (6, [30, -1, 31, -1], [True, True, True, True], [6, -3, -1, -3]),
    ],
)
def test_update_dn_aligns_cached_rows_to_current_group_length(cached_rows, expected_ids, expected_valid, expected_cls):
    ids = [30, -1, 31, -1, -1, -1][:cached_rows]
    cls = [6, -3, 6, -3, -3, -3][:cached_rows]
    s = DenoisingSampler(num_groups=1, num_temp_groups=1, max_dn_gt=8)
    s.cache = DnCache(
        torch.ones(1, 1, cached_rows, 2),
        torch.ones(1, 1, cached_rows, 11),
        torch.tensor([[cls]]),
        torch.ones(1, 1, cached_rows, dtype=torch.bool),
        torch.tensor([[ids]]),
    )
    # current frame (M = 2, R = 4): ids 30 and 40 are present, 31 is not
    dn = fresh_batch(
        1,
        1,
        4,
        ids=[[30, 40, -1, -1]],
        cls=[[6, 6, -3, -3]],
        valid=[[True] * 4],
        box=[[code_at(1.0), code_at(2.0), [0.0] * 10, [0.0] * 10]],
    )
    f2, a2, t = s.update_dn(torch.zeros(1, 4, 2), torch.zeros(1, 4, 11), dn, mask=torch.tensor([True]))
    assert t.ids[0].tolist() == expected_ids
    assert t.valid[0].tolist() == expected_valid
    assert t.cls_target[0].tolist() == expected_cls
    n = min(cached_rows, 4)
    assert f2[0, :n].eq(1).all() and f2[0, n:].eq(0).all() and a2[0, n:].eq(0).all()


def test_cache_dn_keeps_temp_groups_in_ascending_order_detached():
    G, Gt, R, B = 5, 3, 2, 2
    s = DenoisingSampler(num_groups=G, num_temp_groups=Gt, max_dn_gt=1)
    group_of_row = torch.arange(G).repeat_interleave(R).float()
    feature = group_of_row.reshape(1, G * R, 1).expand(B, -1, 4).clone().requires_grad_(True)
    anchor = group_of_row.reshape(1, G * R, 1).expand(B, -1, 11).clone()
    t = DnTargets(
        torch.zeros(B, G * R, dtype=torch.int64),
        torch.zeros(B, G * R, 10),
        torch.ones(B, G * R, dtype=torch.bool),
        (10 * group_of_row).long().expand(B, -1).clone(),
    )
    dn = DnBatch(anchor, t, G, 1, True)
    seen = set()
    for seed in range(12):
        s.cache_dn(dn, t, feature * 1.0, anchor, gen(seed))
        c = s.cache
        assert c.feature.shape == (B, Gt, R, 4) and not c.feature.requires_grad
        groups = c.feature[0, :, 0, 0].long().tolist()
        assert len(set(groups)) == Gt and groups == sorted(groups)
        assert c.ids[0, :, 0].tolist() == [10 * g for g in groups]
        assert c.anchor[1, :, 1, 0].long().tolist() == groups
        seen.update(groups)
    assert seen == set(range(G))


def test_project_cache_is_the_runtime_projection_with_the_sin_cos_swap():
    s = DenoisingSampler(num_groups=1, num_temp_groups=1, max_dn_gt=1)
    anchor = torch.zeros(2, 1, 1, 11)
    # x = 1, sizes 0.1 0.2 0.3, heading yaw 0 (sin 0, cos 1), v = (1, 0, 0)
    anchor[:, 0, 0] = torch.tensor([1.0, 0.0, 0.0, 0.1, 0.2, 0.3, 0.0, 1.0, 1.0, 0.0, 0.0])
    s.cache = DnCache(
        torch.zeros(2, 1, 1, 4),
        anchor,
        torch.zeros(2, 1, 1, dtype=torch.int64),
        torch.ones(2, 1, 1, dtype=torch.bool),
        torch.zeros(2, 1, 1, dtype=torch.int64),
    )
    # previous -> current: +90 deg about z, then +10 m in x; dt = 0.5 s
    T = np.eye(4, dtype=np.float32)
    T[:2, :2] = [[0.0, -1.0], [1.0, 0.0]]
    T[0, 3] = 10.0
    s.project_cache([T, None], [np.float32(0.5), None])
    # hand: c + v dt = (1.5, 0, 0) -> rotated (0, 1.5, 0) -> + t = (10, 1.5, 0); heading now yaw 90 deg:
    # (cos', sin') = (0, 1) written into slots (6, 7) = (0, 1); v' = (0, 1, 0)
    expected = [10.0, 1.5, 0.0, 0.1, 0.2, 0.3, 0.0, 1.0, 0.0, 1.0, 0.0]
    np.testing.assert_allclose(s.cache.anchor[0, 0, 0].numpy(), expected, atol=1e-6)
    torch.testing.assert_close(s.cache.anchor[1], anchor[1])  # no previous frame: untouched
    # the swap: a heading of 30 deg under the identity lands as (cos, sin) in (sin, cos) slots
    s.cache.anchor = torch.zeros(2, 1, 1, 11)
    s.cache.anchor[:, 0, 0, 6:8] = torch.tensor([0.5, math.sqrt(3) / 2])
    s.project_cache([np.eye(4, dtype=np.float32)] * 2, [np.float32(0.0)] * 2)
    np.testing.assert_allclose(s.cache.anchor[0, 0, 0, 6:8].numpy(), [math.sqrt(3) / 2, 0.5], atol=1e-6)


def test_batch_size_change_drops_the_cache():
    s = DenoisingSampler(1, 1, 1)
    s.cache = DnCache(
        torch.zeros(2, 1, 2, 1),
        torch.zeros(2, 1, 2, 11),
        torch.zeros(2, 1, 2, dtype=torch.int64),
        torch.ones(2, 1, 2, dtype=torch.bool),
        torch.zeros(2, 1, 2, dtype=torch.int64),
    )
    s.project_cache([None] * 3, [None] * 3)
    assert s.cache is None


def test_state_dict_round_trip_and_temporal_off():
    s = DenoisingSampler(3, 2, 16)
    dn = s.get_dn_anchors(GT_LABELS, GT_CODE, GT_IDS, gen())
    f = torch.randn(2, dn.num_rows, 3)
    s.cache_dn(dn, dn.targets, f, dn.anchor, gen(1))
    state = s.state_dict()
    s2 = DenoisingSampler(3, 2, 16)
    s2.load_state_dict(state)
    for k, v in state.items():
        assert torch.equal(getattr(s2.cache, k), v)
    assert DenoisingSampler(3, 2, 16).state_dict() == {}
    off = DenoisingSampler(3, 0, 16)
    off.cache_dn(dn, dn.targets, f, dn.anchor, gen(1))
    assert off.cache is None
    no_ids = s.get_dn_anchors(GT_LABELS, GT_CODE, None, gen())
    assert not no_ids.has_ids and (no_ids.targets.ids == -1).all()


def test_constructor_rejects_bad_group_counts():
    with pytest.raises(ValueError, match="num_temp_groups"):
        DenoisingSampler(num_groups=2, num_temp_groups=3)
    with pytest.raises(ValueError, match="max_dn_gt"):
        DenoisingSampler(max_dn_gt=0)
    assert DenoisingSampler(5, -1, 32).num_temp_groups == 0  # the official "disabled" value


@pytest.mark.parametrize("groups, temp_groups, max_gt", [(3, 2, 16), (5, 3, 32)])
def test_three_frames_of_dn_with_changing_gt_count_train_end_to_end(groups, temp_groups, max_gt):
    # Random head outputs around the real glue: get -> update -> losses -> backward -> cache ->
    # project, over frames with 3, 1 and 40 GT (M changes, so R' != R), one sample without a
    # previous frame.
    from export.train.losses import sparse4d_losses
    from export.train.targets import encode_box_target

    B, N, C, L = 2, 6, 4, 3
    g = gen(3)
    s = DenoisingSampler(groups, temp_groups, max_gt)
    counts = [(3, 2), (1, 0), (40, 5)]
    for frame, (n0, n1) in enumerate(counts):
        labels, codes, ids = [], [], []
        for n in (n0, n1):
            boxes = torch.rand(n, 9, generator=g) * 10 + 0.5
            labels.append(torch.randint(0, 10, (n,), generator=g))
            codes.append(encode_box_target(boxes))
            ids.append(torch.arange(n) + (100 if frame == 2 else 0))  # frame 2: every object is new
        if frame:
            T = np.eye(4, dtype=np.float32)
            T[0, 3] = 1.0
            s.project_cache([T, None], [np.float32(0.5), None])
        dn = s.get_dn_anchors(labels, codes, ids, g)
        M = min(max(n0, n1), max_gt)
        assert dn.num_rows == groups * 2 * M
        D = dn.num_rows
        base_f = torch.randn(B, N + D, C, requires_grad=True)
        base_a = torch.cat([torch.randn(B, N, 11), dn.anchor], dim=1).requires_grad_(True)
        f, a, temporal = s.update_dn(base_f * 1.0, base_a * 1.0, dn, torch.tensor([True, frame != 1]))
        preds = [a + 0.1 * i for i in range(L)]
        cls = [f.sum(-1, keepdim=True).expand(-1, -1, 10) * 0.1 + i for i in range(L)]
        qual = [f[..., :2] for _ in range(L)]
        out = sparse4d_losses(preds, cls, qual, labels, codes, N, dn=dn.targets, dn_temporal=temporal)
        assert len(out) == 6 * L and all(torch.isfinite(v) for v in out.values())
        if frame == 2:
            # sample 0's temporal groups only hold vanished ids: no valid positive row is left
            rows = temp_groups * 2 * M
            assert not (temporal.valid & (temporal.cls_target >= 0))[0, :rows].any()
            assert (dn.targets.valid & (dn.targets.cls_target >= 0))[0, :rows].any()
        sum(out.values()).backward()
        assert torch.isfinite(base_f.grad).all() and base_a.grad[:, N:].abs().sum() > 0
        s.cache_dn(dn, temporal, f[:, N:], a[:, N:], g)
        assert s.cache.feature.shape == (B, temp_groups, 2 * M, C)
