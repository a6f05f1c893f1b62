"""Paper tracking (Algorithm 1, docs/model.md#track-ids-and-algorithm-1) against the official id assignment on the golden frames."""

import numpy as np
import pytest

import golden
from runtime.decode import sigmoid
from runtime.instance_bank import InstanceBank, InstanceBankConfig, assign_instance_ids

FEATURES = np.zeros((1, 900, 256), np.float32)  # the final features are not stored; they are only cached


def run(set_name, config, frames=None):
    """Feed the golden head outputs of a set through a bank; returns the Detections."""
    bank = InstanceBank(config)
    results = []
    for k in frames if frames is not None else range(golden.NUM_FRAMES[set_name]):
        f = golden.frame(set_name, k)
        temporal = bank.get(f["timestamp"], f["T_global"])
        results.append(bank.commit(f["timestamp"], f["T_global"], temporal, **golden.head_outputs(f, FEATURES)))
    return bank, results


def confidence(set_name, k):
    return sigmoid(golden.frame(set_name, k)["classification_L5"][0]).max(-1)


@pytest.mark.parametrize("threshold", [0.25, 0.2])
def test_paper_track_partition_equals_official_over_set_a(threshold):
    _, results = run("A", InstanceBankConfig(tracking_threshold=threshold))
    paper_to_official, official_to_paper = {}, {}
    multi_frame = 0
    for k, result in enumerate(results):
        det = result.detections
        official = golden.frame("A", k)["instance_id"][0][det.slot_index]  # official ids, same detections
        for p, o in zip(det.track_ids.tolist(), official.tolist()):
            multi_frame += p in paper_to_official
            assert paper_to_official.setdefault(p, o) == o, f"frame {k}: paper track {p} joins two official tracks"
            assert official_to_paper.setdefault(o, p) == p, f"frame {k}: official track {o} split in two"
    assert multi_frame >= 1  # at least one track is followed across frames (A1 -> A3 at T = 0.25)


def test_paper_and_official_propagate_the_same_instances():
    _, paper = run("A", InstanceBankConfig())
    _, official = run("A", InstanceBankConfig(tracking="official"))
    for p, o in zip(paper, official):
        np.testing.assert_array_equal(p.cache_index, o.cache_index)


def test_paper_results_are_the_detections_at_or_above_threshold():
    _, results = run("A", InstanceBankConfig())
    for k, result in enumerate(results):
        det, conf = result.detections, confidence("A", k)
        np.testing.assert_array_equal(np.sort(det.slot_index), np.flatnonzero(conf >= np.float32(0.25)))
        np.testing.assert_array_equal(det.cls_scores, conf[det.slot_index])  # aligned
        assert np.all(np.diff(det.scores) <= 0)
        assert np.all(det.track_ids >= 0)
    assert [len(r.detections) for r in results] == [8, 32, 7, 22]  # README §9 counts >= 0.25


def test_paper_ids_are_compact_from_zero():
    bank, results = run("A", InstanceBankConfig())
    issued = np.unique(np.concatenate([r.instance_id[r.instance_id >= 0] for r in results]))
    np.testing.assert_array_equal(issued, np.arange(bank.next_id))
    assert bank.next_id == 68  # 8 + 32 + 7 + 21 new tracks (one A1 track returns in A3)


def test_paper_first_frame_issues_ids_in_ascending_slot_order_above_threshold():
    _, (result,) = run("A", InstanceBankConfig(), frames=[0])
    above = np.flatnonzero(confidence("A", 0) >= np.float32(0.25))
    np.testing.assert_array_equal(result.instance_id[above], np.arange(len(above)))
    assert np.all(np.delete(result.instance_id, above) == -1)


def test_paper_ids_are_issued_only_to_confident_instances_and_kept_by_cached_ones():
    bank = InstanceBank(InstanceBankConfig())
    carried = np.full(900, -1, np.int64)
    for k in range(4):
        f = golden.frame("A", k)
        result = bank.commit(
            f["timestamp"], f["T_global"], bank.get(f["timestamp"], f["T_global"]), **golden.head_outputs(f, FEATURES)
        )
        conf, ids = confidence("A", k), result.instance_id
        kept = carried >= 0
        np.testing.assert_array_equal(ids[kept], carried[kept])
        new = ~kept & (ids >= 0)
        assert np.all(conf[new] >= np.float32(0.25))
        assert np.all(ids[~kept & (conf < np.float32(0.25))] == -1)
        carried = bank.state_dict()["instance_id"]
    assert np.count_nonzero(carried >= 0) > 0


def test_tracking_threshold_is_configurable():
    _, (low,) = run("A", InstanceBankConfig(tracking_threshold=0.2), frames=[0])
    _, (high,) = run("A", InstanceBankConfig(tracking_threshold=0.3), frames=[0])
    conf = confidence("A", 0)
    assert len(low.detections) == int((conf >= np.float32(0.2)).sum()) == 25
    assert len(high.detections) == int((conf >= np.float32(0.3)).sum()) < 8


def test_gap_over_2s_drops_carried_ids_in_paper_mode():
    bank, (_, b1) = run("B", InstanceBankConfig(), frames=[0, 1])
    carried_before = bank.state_dict()["instance_id"]
    assert np.count_nonzero(carried_before >= 0) > 0
    first_new = bank.next_id
    f = golden.frame("B", 2)
    temporal = bank.get(f["timestamp"], f["T_global"])
    assert not bool(temporal.mask[0])
    b2 = bank.commit(f["timestamp"], f["T_global"], temporal, **golden.head_outputs(f, FEATURES))
    assert np.all(b2.detections.track_ids >= first_new)  # no track continues over the gap
    assert set(b2.detections.track_ids.tolist()).isdisjoint(b1.detections.track_ids.tolist())


def test_gap_reset_restarts_paper_ids_from_zero():
    bank, _ = run("B", InstanceBankConfig(), frames=[0, 1])
    assert bank.next_id > 0
    f = golden.frame("B", 2)
    bank.reset()  # what the Session does on a gap in paper mode (or commit(..., restart=True))
    assert bank.get(f["timestamp"], f["T_global"]) is None
    result = bank.commit(f["timestamp"], f["T_global"], None, **golden.head_outputs(f, FEATURES))
    n = len(result.detections)
    assert n == int((confidence("B", 2) >= np.float32(0.25)).sum()) > 0
    np.testing.assert_array_equal(np.sort(result.detections.track_ids), np.arange(n))


def test_assign_instance_ids_without_threshold_numbers_every_empty_slot():
    carried = np.array([5, -1, 7, -1, -1], np.int64)
    conf = np.array([0.1, 0.3, 0.1, 0.1, 0.5], np.float32)
    ids, next_id = assign_instance_ids(carried, conf, 8, None)
    np.testing.assert_array_equal(ids, [5, 8, 7, 9, 10])
    assert next_id == 11
    ids, next_id = assign_instance_ids(carried, conf, 8, 0.25)
    np.testing.assert_array_equal(ids, [5, 8, 7, -1, 9])
    assert next_id == 10
