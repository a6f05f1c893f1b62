"""Box decoding (docs/model.md#decoding) against the official golden results, and its conventions."""

import warnings

import numpy as np
import pytest

import golden
from runtime.decode import ANCHOR_COS_YAW, ANCHOR_SIN_YAW, decode, decode_boxes, sigmoid

FRAMES = [("A", k) for k in range(4)] + [("B", k) for k in range(3)]
NOT_YAW = [0, 1, 2, 3, 4, 5, 7, 8, 9]


def decode_golden(f, **kwargs):
    return decode(f["classification_L5"], f["quality_L5"], f["prediction"][-1], f["instance_id"], **kwargs)


def wrapped(angle):
    return (angle + np.pi) % (2 * np.pi) - np.pi


@pytest.mark.parametrize("set_name,k", FRAMES)
def test_decode_reproduces_official_results(set_name, k):
    f = golden.frame(set_name, k)
    det = decode_golden(f)
    assert len(det) == 300
    # measured: boxes 1.9e-6, yaw 2.4e-7, scores and cls_scores 3e-8 (one float32 ulp of sigmoid)
    np.testing.assert_allclose(det.boxes[:, NOT_YAW], f["res_boxes_3d"][:, NOT_YAW], rtol=0, atol=1e-5)
    assert np.abs(wrapped(det.boxes[:, 6] - f["res_boxes_3d"][:, 6])).max() < 1e-5
    np.testing.assert_allclose(det.scores, f["res_scores_3d"], rtol=0, atol=1e-6)
    np.testing.assert_allclose(det.cls_scores, f["res_cls_scores"], rtol=0, atol=1e-6)
    np.testing.assert_array_equal(det.labels, f["res_labels_3d"])
    np.testing.assert_array_equal(det.track_ids, f["res_instance_ids"])
    assert det.boxes.dtype == np.float32 and det.labels.dtype == np.int64


def test_official_cls_scores_are_not_reordered_with_the_boxes():
    f = golden.frame("A", 1)
    det = decode_golden(f)
    own = sigmoid(f["classification_L5"][0]).max(-1)[det.slot_index]  # each box's class score
    # still in class-score order (docs/model.md#the-misaligned-class-scores)
    assert np.all(np.diff(det.cls_scores) <= 0)
    assert not np.allclose(det.cls_scores, own)
    aligned = decode_golden(f, aligned_cls_scores=True)
    np.testing.assert_array_equal(aligned.cls_scores, own)
    np.testing.assert_array_equal(aligned.slot_index, det.slot_index)
    np.testing.assert_array_equal(np.sort(aligned.cls_scores), np.sort(det.cls_scores))


def test_scores_are_class_score_times_centerness_sorted_descending():
    f = golden.frame("B", 1)
    det = decode_golden(f, aligned_cls_scores=True)
    cns = sigmoid(f["quality_L5"][0, :, 0])[det.slot_index]
    np.testing.assert_array_equal(det.scores, det.cls_scores * cns)
    assert np.all(np.diff(det.scores) <= 0)


def test_decode_boxes_exponentiates_sizes_and_takes_atan2_of_raw_sin_cos():
    a = np.array([[1, -2, 3, 0.0, np.log(2), np.log(4), 3.0, -3.0, 0.5, -0.5, 0.1]], np.float32)
    box = decode_boxes(a)
    np.testing.assert_allclose(box[0], [1, -2, 3, 1, 2, 4, 0.75 * np.pi, 0.5, -0.5, 0.1], rtol=1e-6)
    assert box.shape == (1, 10) and box.dtype == np.float32
    swapped = a.copy()
    swapped[:, [ANCHOR_SIN_YAW, ANCHOR_COS_YAW]] = a[:, [ANCHOR_COS_YAW, ANCHOR_SIN_YAW]]
    assert abs(decode_boxes(swapped)[0, 6] - box[0, 6]) > 1.0


def test_cls_threshold_keeps_only_instances_at_or_above_it():
    f = golden.frame("A", 1)
    s = sigmoid(f["classification_L5"][0]).max(-1)
    det = decode_golden(f, cls_threshold=0.25, aligned_cls_scores=True)
    assert len(det) == int((s >= np.float32(0.25)).sum()) == 32  # README §9: 32 of A1's 300
    assert np.all(det.cls_scores >= np.float32(0.25))
    assert np.all(np.diff(det.scores) <= 0)


def test_num_output_bounds_the_detections():
    f = golden.frame("A", 0)
    det = decode_golden(f, num_output=10)
    s = sigmoid(f["classification_L5"][0]).max(-1)
    np.testing.assert_array_equal(np.sort(det.slot_index), np.sort(np.argsort(-s, kind="stable")[:10]))


def test_batched_and_unbatched_inputs_decode_alike():
    f = golden.frame("A", 2)
    a = decode_golden(f)
    b = decode(f["classification_L5"][0], f["quality_L5"][0], f["prediction"][-1][0], f["instance_id"][0])
    np.testing.assert_array_equal(a.boxes, b.boxes)
    np.testing.assert_array_equal(a.track_ids, b.track_ids)


def test_equal_scores_keep_the_lower_slot_first():
    cls = np.zeros((5, 1), np.float32)
    det = decode(cls, np.zeros((5, 2), np.float32), np.zeros((5, 11), np.float32), np.arange(5) + 10, num_output=3)
    np.testing.assert_array_equal(det.slot_index, [0, 1, 2])
    np.testing.assert_array_equal(det.track_ids, [10, 11, 12])


def test_decode_errors_name_the_field_and_shapes():
    f = golden.frame("A", 0)
    with pytest.raises(
        ValueError, match=r"quality: expected shape \(900, 2\) or \(1, 900, 2\) float32, got \(1, 900, 3\)"
    ):
        decode(f["classification_L5"], np.zeros((1, 900, 3), np.float32), f["prediction"][-1], f["instance_id"])
    with pytest.raises(ValueError, match=r"instance_id: expected shape \(900,\) .*int64, got \(1, 900\) int32"):
        decode(f["classification_L5"], f["quality_L5"], f["prediction"][-1], f["instance_id"].astype(np.int32))
    with pytest.raises(ValueError, match="num_output: expected 1..900, got 901"):
        decode_golden(f, num_output=901)


def test_sigmoid_saturates_without_overflow_warnings():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = sigmoid(np.array([-1000.0, -20.0, 0.0, 20.0, 1000.0], np.float32))
    assert out.dtype == np.float32
    np.testing.assert_allclose(out, [0.0, 2.0611537e-09, 0.5, 1.0, 1.0], rtol=1e-6)


def test_a_threshold_nobody_reaches_gives_empty_arrays_of_the_right_shape():
    f = golden.frame("A", 0)
    det = decode_golden(f, cls_threshold=0.99)
    assert len(det) == 0
    assert det.boxes.shape == (0, 10) and det.track_ids.shape == (0,) and det.slot_index.dtype == np.int64
