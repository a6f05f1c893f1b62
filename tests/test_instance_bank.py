"""InstanceBank against the official golden frames (teacher-forced with the stored head outputs)
and on small synthetic cases. Needs no model."""

import numpy as np
import pytest

import golden
from runtime.decode import ANCHOR_COS_YAW, ANCHOR_SIN_YAW
from runtime.instance_bank import (
    InstanceBank,
    InstanceBankConfig,
    project_anchors,
    relative_pose,
    time_delta,
)

OFFICIAL = InstanceBankConfig(tracking="official")
TEMPORAL_FRAMES = [("A", 1), ("A", 2), ("A", 3), ("B", 1), ("B", 2)]
ALL_FRAMES = [("A", 0)] + TEMPORAL_FRAMES[:3] + [("B", 0)] + TEMPORAL_FRAMES[3:]


def random_features(seed, n=900, c=256):
    return np.random.default_rng(seed).standard_normal((1, n, c)).astype(np.float32)


def bank_after(set_name, k, config=OFFICIAL, cached_feature=None):
    """A bank holding the official state after golden frame k."""
    bank = InstanceBank(config)
    if cached_feature is None:
        cached_feature = np.zeros((600, 256), np.float32)
    bank.load_state_dict(golden.bank_state(golden.frame(set_name, k), cached_feature))
    return bank


def step(bank, f, features):
    temporal = bank.get(f["timestamp"], f["T_global"])
    result = bank.commit(f["timestamp"], f["T_global"], temporal, **golden.head_outputs(f, features))
    return temporal, result


def assert_states_equal(a, b):
    assert a.keys() == b.keys()
    for key in a:
        assert a[key].dtype == b[key].dtype, key
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


# -- get: projection, mask, time interval ------------------------------------------------------


def test_first_frame_get_returns_none_so_head_first_runs():
    f = golden.frame("A", 0)
    bank = InstanceBank(OFFICIAL)
    assert not bank.has_cache
    assert bank.get(f["timestamp"], f["T_global"]) is None


@pytest.mark.parametrize("set_name,k", TEMPORAL_FRAMES)
def test_projected_anchors_reproduce_official_bank_get_temp_anchor(set_name, k):
    f = golden.frame(set_name, k)
    temporal = bank_after(set_name, k - 1).get(f["timestamp"], f["T_global"])
    assert temporal.cached_anchor.shape == (1, 600, 11) and temporal.cached_anchor.dtype == np.float32
    # float32 rounding on values up to 70 m (measured max 7.7e-6; 3.1e-5 for B2's 3.2 s, 280 m jump)
    np.testing.assert_allclose(temporal.cached_anchor, f["bank_get_temp_anchor"], rtol=0, atol=1e-4)


@pytest.mark.parametrize("set_name,k", TEMPORAL_FRAMES)
def test_projected_anchors_swap_sin_cos_like_official(set_name, k):
    f = golden.frame(set_name, k)
    temporal = bank_after(set_name, k - 1).get(f["timestamp"], f["T_global"])
    unswapped = temporal.cached_anchor.copy()
    unswapped[..., [ANCHOR_SIN_YAW, ANCHOR_COS_YAW]] = unswapped[..., [ANCHOR_COS_YAW, ANCHOR_SIN_YAW]]
    gold = f["bank_get_temp_anchor"][..., [ANCHOR_SIN_YAW, ANCHOR_COS_YAW]]
    assert np.abs(temporal.cached_anchor[..., [ANCHOR_SIN_YAW, ANCHOR_COS_YAW]] - gold).max() < 1e-4
    assert np.abs(unswapped[..., [ANCHOR_SIN_YAW, ANCHOR_COS_YAW]] - gold).max() > 0.5  # a correct rotation fails


def test_project_anchors_moves_by_velocity_then_rotates_and_writes_cos_into_sin_slot():
    # previous frame: heading 30 deg, moving at (1, 2, 0.5) m/s; current frame: rotated +90 deg
    # about z and shifted by (10, 0, 1) m relative to the previous one.
    theta = np.deg2rad(30.0)
    a = np.array([[1, 2, 3, 0.1, 0.2, 0.3, np.sin(theta), np.cos(theta), 1, 2, 0.5]], np.float32)
    T = np.eye(4, dtype=np.float32)
    T[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    T[:3, 3] = [10, 0, 1]
    out = project_anchors(a, T, np.float32(0.5))
    np.testing.assert_allclose(out[0, :3], [10 - (2 + 1.0), 1 + 0.5, 3 + 0.25 + 1], atol=1e-6)
    np.testing.assert_allclose(out[0, 3:6], [0.1, 0.2, 0.3], atol=0)
    np.testing.assert_allclose(out[0, 8:], [-2, 1, 0.5], atol=1e-6)
    rotated = theta + np.pi / 2  # heading in the current frame
    np.testing.assert_allclose(out[0, ANCHOR_SIN_YAW], np.cos(rotated), atol=1e-6)
    np.testing.assert_allclose(out[0, ANCHOR_COS_YAW], np.sin(rotated), atol=1e-6)


@pytest.mark.parametrize("set_name,k", TEMPORAL_FRAMES)
def test_mask_and_time_interval_match_official_exactly(set_name, k):
    f = golden.frame(set_name, k)
    temporal = bank_after(set_name, k - 1).get(f["timestamp"], f["T_global"])
    assert temporal.mask.dtype == bool and temporal.mask.shape == (1,)
    assert temporal.time_interval.dtype == np.float32 and temporal.time_interval.shape == (1,)
    np.testing.assert_array_equal(temporal.mask, f["bank_get_mask"])
    np.testing.assert_array_equal(temporal.time_interval, f["bank_get_time_interval"])


def test_time_interval_of_a_045s_step_is_045000005_in_float32():
    f = golden.frame("B", 1)
    temporal = bank_after("B", 0).get(f["timestamp"], f["T_global"])
    assert temporal.time_interval[0] == np.float32(0.45000005)
    assert bool(temporal.mask[0])


def test_gap_of_32s_sets_mask_false_and_interval_to_default():
    f = golden.frame("B", 2)
    temporal = bank_after("B", 1).get(f["timestamp"], f["T_global"])
    assert not bool(temporal.mask[0])
    assert temporal.time_interval[0] == np.float32(0.5)


def test_time_delta_subtracts_in_float64_before_casting():
    t0 = 1533151603.54759
    assert time_delta(t0 + 0.45, t0) == np.float32(0.45000005)
    assert np.float32(t0 + 0.45) - np.float32(t0) != np.float32(0.45000005)  # float32 loses it


def test_zero_time_step_keeps_mask_and_uses_default_interval():
    f = golden.frame("A", 0)
    temporal = bank_after("A", 0).get(f["timestamp"], f["T_global"])
    assert bool(temporal.mask[0]) and temporal.time_interval[0] == np.float32(0.5)


def test_relative_pose_is_inverse_current_times_previous_in_float64():
    f0, f1 = golden.frame("A", 0), golden.frame("A", 1)
    T = relative_pose(f1["T_global"], f0["T_global"])
    assert T.dtype == np.float32
    np.testing.assert_array_equal(T, (np.linalg.inv(f1["T_global"]) @ f0["T_global"]).astype(np.float32))
    # a float32 pose product at ~1600 m would be off by far more than float32 rounding of T
    naive = np.linalg.inv(f1["T_global"].astype(np.float32)) @ f0["T_global"].astype(np.float32)
    assert np.abs(naive - T).max() > np.abs(T).max() * 1e-7


def test_get_does_not_change_the_bank():
    bank = bank_after("A", 0, cached_feature=random_features(0, 600)[0])
    before = bank.state_dict()
    for k in (1, 2):  # also a later frame than the next one
        f = golden.frame("A", k)
        bank.get(f["timestamp"], f["T_global"])
    assert_states_equal(before, bank.state_dict())


def test_writing_into_temporal_inputs_cannot_change_the_bank():
    f = golden.frame("A", 1)
    bank = bank_after("A", 0, cached_feature=random_features(5, 600)[0])
    before = bank.state_dict()
    temporal = bank.get(f["timestamp"], f["T_global"])
    for a in (temporal.cached_feature, temporal.cached_anchor, temporal.time_interval):
        a[...] = 7.0
    assert_states_equal(before, bank.state_dict())
    again = bank.get(f["timestamp"], f["T_global"])
    np.testing.assert_array_equal(again.cached_feature[0], before["cached_feature"])


# -- commit: cache and ids ---------------------------------------------------------------------


@pytest.mark.parametrize("set_name,k", ALL_FRAMES)
def test_teacher_forced_cache_and_ids_match_official(set_name, k):
    f = golden.frame(set_name, k)
    bank = bank_after(set_name, k - 1) if k > 0 else InstanceBank(OFFICIAL)
    features = random_features(k)
    _, result = step(bank, f, features)
    state = bank.state_dict()
    np.testing.assert_array_equal(result.cache_index, f["topk_cache_index"][0])
    np.testing.assert_array_equal(state["cached_anchor"], f["bank_cached_anchor"][0])
    np.testing.assert_array_equal(state["cached_feature"], features[0, f["topk_cache_index"][0]])
    # sigmoid is rounded once from float64, torch's is within 1 ulp of it (3e-8 near 0.3)
    np.testing.assert_allclose(state["confidence"], f["bank_confidence"][0], rtol=0, atol=6e-8)
    np.testing.assert_allclose(state["temp_confidence"], f["bank_temp_confidence"][0], rtol=0, atol=6e-8)
    np.testing.assert_array_equal(result.instance_id, f["instance_id"][0])
    np.testing.assert_array_equal(state["instance_id"], f["bank_instance_id"][0])
    assert state["next_id"] == f["bank_prev_id"]
    assert state["timestamp"] == f["timestamp"][0]


@pytest.mark.parametrize("set_name", ["A", "B"])
def test_free_running_official_bank_reproduces_the_golden_sequence(set_name):
    bank = InstanceBank(OFFICIAL)
    prev_features = prev = None
    for k in range(golden.NUM_FRAMES[set_name]):
        f = golden.frame(set_name, k)
        features = random_features(100 + k)
        temporal, result = step(bank, f, features)
        if k == 0:
            assert temporal is None
        else:
            cached = prev_features[0, prev["topk_cache_index"][0]]
            np.testing.assert_array_equal(temporal.cached_feature[0], cached)
            np.testing.assert_allclose(temporal.cached_anchor, f["bank_get_temp_anchor"], rtol=0, atol=1e-4)
            np.testing.assert_array_equal(temporal.mask, f["bank_get_mask"])
            np.testing.assert_array_equal(temporal.time_interval, f["bank_get_time_interval"])
        np.testing.assert_array_equal(result.cache_index, f["topk_cache_index"][0])
        np.testing.assert_array_equal(result.instance_id, f["instance_id"][0])
        np.testing.assert_array_equal(result.detections.track_ids, f["res_instance_ids"])
        assert bank.next_id == f["bank_prev_id"]
        prev_features, prev = features, f


def test_gap_over_2s_gives_every_slot_a_new_official_id():
    f = golden.frame("B", 2)
    bank = bank_after("B", 1)
    _, result = step(bank, f, random_features(0))
    np.testing.assert_array_equal(result.instance_id, np.arange(1200, 2100))


def test_confidence_decay_is_applied_by_slot_position_even_when_mask_false():
    cfg = InstanceBankConfig(num_anchor=6, num_temp_instances=4, embed_dims=3, num_output=3, tracking="official")
    bank = InstanceBank(cfg)
    pose = np.eye(4)
    zeros = dict(
        instance_feature=np.zeros((1, 6, 3), np.float32),
        anchor=np.zeros((1, 6, 11), np.float32),
        quality=np.zeros((1, 6, 2), np.float32),
    )
    logits0 = np.array([4.0, 3.0, 2.0, 1.0, 0.0, -1.0], np.float32)[None, :, None]
    bank.commit(0.0, pose, None, classification=logits0, **zeros)
    prev_conf = bank.state_dict()["confidence"]  # sigmoid(4, 3, 2, 1)
    temporal = bank.get(10.0, pose)  # 10 s gap: mask False
    assert not bool(temporal.mask[0])
    logits1 = np.full((1, 6, 1), -5.0, np.float32)
    result = bank.commit(10.0, pose, temporal, classification=logits1, **zeros)
    temp_conf = bank.state_dict()["temp_confidence"]
    np.testing.assert_allclose(temp_conf[:4], prev_conf * np.float32(0.6), rtol=1e-7)
    assert np.all(temp_conf[4:] < 0.01)
    np.testing.assert_array_equal(result.cache_index, [0, 1, 2, 3])
    np.testing.assert_array_equal(result.instance_id, np.arange(6, 12))  # carried ids dropped


def test_top_k_ties_keep_the_lower_slot_first():
    cfg = InstanceBankConfig(num_anchor=6, num_temp_instances=3, embed_dims=2, num_output=2, tracking="official")
    bank = InstanceBank(cfg)
    cls = np.array([0.0, 1.0, 0.0, 1.0, 0.0, 1.0], np.float32)[None, :, None]
    result = bank.commit(
        0.0,
        np.eye(4),
        None,
        instance_feature=np.zeros((1, 6, 2), np.float32),
        anchor=np.zeros((1, 6, 11), np.float32),
        classification=cls,
        quality=np.zeros((1, 6, 2), np.float32),
    )
    np.testing.assert_array_equal(result.cache_index, [1, 3, 5])
    np.testing.assert_array_equal(result.detections.slot_index, [1, 3])


def test_sizes_come_from_the_config():
    cfg = InstanceBankConfig(num_anchor=10, num_temp_instances=4, embed_dims=8, num_output=5, tracking="official")
    bank = InstanceBank(cfg)
    rng = np.random.default_rng(1)
    for k in range(3):
        t = 100.0 + 0.5 * k
        temporal = bank.get(t, np.eye(4))
        if k:
            assert temporal.cached_feature.shape == (1, 4, 8) and temporal.cached_anchor.shape == (1, 4, 11)
        result = bank.commit(
            t,
            np.eye(4),
            temporal,
            instance_feature=rng.standard_normal((1, 10, 8)).astype(np.float32),
            anchor=rng.standard_normal((1, 10, 11)).astype(np.float32),
            classification=rng.standard_normal((1, 10, 3)).astype(np.float32),
            quality=rng.standard_normal((1, 10, 2)).astype(np.float32),
        )
        assert len(result.detections) == 5 and result.cache_index.shape == (4,)
    assert bank.next_id == 10 + 6 + 6


def test_reset_forgets_the_cache_and_the_id_counter():
    bank = bank_after("A", 2)
    assert bank.has_cache and bank.next_id == 1500
    bank.reset()
    f = golden.frame("A", 3)
    assert not bank.has_cache and bank.next_id == 0
    assert bank.get(f["timestamp"], f["T_global"]) is None
    _, result = step(bank, f, random_features(0))
    np.testing.assert_array_equal(result.instance_id, np.arange(900))


# -- commit atomicity and validation -----------------------------------------------------------


def test_failed_commit_leaves_the_bank_unchanged():
    f = golden.frame("A", 1)
    bank = bank_after("A", 0, cached_feature=random_features(3, 600)[0])
    before = bank.state_dict()
    temporal = bank.get(f["timestamp"], f["T_global"])
    outs = golden.head_outputs(f, random_features(4))
    bad = dict(outs, quality=outs["quality"][..., :1])
    with pytest.raises(ValueError, match=r"quality: expected shape \(900, 2\)"):
        bank.commit(f["timestamp"], f["T_global"], temporal, **bad)
    with pytest.raises(ValueError, match="temporal: expected the TemporalInputs"):
        bank.commit(f["timestamp"], f["T_global"], None, **outs)
    with pytest.raises(ValueError, match="classification"):
        bank.commit(
            f["timestamp"],
            f["T_global"],
            temporal,
            **dict(outs, classification=outs["classification"].astype(np.float64)),
        )
    assert_states_equal(before, bank.state_dict())


def test_commit_refuses_temporal_inputs_of_another_timestamp():
    f1, f2 = golden.frame("A", 1), golden.frame("B", 2)
    bank = bank_after("A", 0)
    temporal = bank.get(f1["timestamp"], f1["T_global"])
    with pytest.raises(ValueError, match="was get\\(\\) called with another timestamp"):
        bank.commit(f1["timestamp"][0] + 5.0, f1["T_global"], temporal, **golden.head_outputs(f2, random_features(0)))


def test_commit_refuses_temporal_inputs_without_a_cache():
    f = golden.frame("A", 1)
    temporal = bank_after("A", 0).get(f["timestamp"], f["T_global"])
    with pytest.raises(ValueError, match="temporal: expected None"):
        InstanceBank(OFFICIAL).commit(
            f["timestamp"], f["T_global"], temporal, **golden.head_outputs(f, random_features(0))
        )


def test_pose_of_the_wrong_shape_is_refused_naming_the_field():
    with pytest.raises(ValueError, match=r"lidar2global: expected shape \(4, 4\) float64, got \(3, 4\)"):
        InstanceBank().get(0.0, np.eye(4)[:3])


def test_float32_pose_and_timestamp_are_refused():
    with pytest.raises(ValueError, match="lidar2global: .*float64, got \\(4, 4\\) float32"):
        InstanceBank().get(0.0, np.eye(4, dtype=np.float32))
    with pytest.raises(ValueError, match="timestamp: .*float64.*got shape \\(1,\\) float32"):
        InstanceBank().get(np.array([1.5e9], np.float32), np.eye(4))


def test_non_rigid_pose_is_refused():
    pose = np.eye(4)
    pose[3, 0] = 1.0
    with pytest.raises(ValueError, match="lidar2global: expected last row"):
        InstanceBank().get(0.0, pose)


@pytest.mark.parametrize(
    "field,value",
    [
        ("num_temp_instances", 901),
        ("num_output", 0),
        ("tracking", "sort"),
        ("confidence_decay", 1.5),
        ("default_time_interval", 0.0),
    ],
)
def test_config_rejects_bad_values_naming_the_field(field, value):
    with pytest.raises(ValueError, match=f"InstanceBankConfig.{field}"):
        InstanceBankConfig(**{field: value})


# -- state_dict --------------------------------------------------------------------------------


def test_state_dict_round_trips_through_npz_exactly(tmp_path):
    bank = InstanceBank(OFFICIAL)
    for k in range(2):
        step(bank, golden.frame("A", k), random_features(k))
    np.savez(tmp_path / "bank.npz", **bank.state_dict())
    restored = InstanceBank(OFFICIAL)
    with np.load(tmp_path / "bank.npz") as z:
        restored.load_state_dict(z)
    assert_states_equal(bank.state_dict(), restored.state_dict())
    f = golden.frame("A", 2)
    a, b = bank.get(f["timestamp"], f["T_global"]), restored.get(f["timestamp"], f["T_global"])
    np.testing.assert_array_equal(a.cached_anchor, b.cached_anchor)
    np.testing.assert_array_equal(a.cached_feature, b.cached_feature)
    ra = bank.commit(f["timestamp"], f["T_global"], a, **golden.head_outputs(f, random_features(2)))
    rb = restored.commit(f["timestamp"], f["T_global"], b, **golden.head_outputs(f, random_features(2)))
    np.testing.assert_array_equal(ra.instance_id, rb.instance_id)


def test_empty_state_round_trips_as_no_cache(tmp_path):
    bank = bank_after("A", 0)
    bank.reset()
    np.savez(tmp_path / "empty.npz", **bank.state_dict())
    restored = bank_after("A", 1)
    with np.load(tmp_path / "empty.npz") as z:
        restored.load_state_dict(z)
    assert not restored.has_cache and restored.next_id == 0
    assert_states_equal(bank.state_dict(), restored.state_dict())


def test_load_state_dict_names_missing_keys_and_wrong_shapes():
    state = bank_after("A", 0).state_dict()
    bank = InstanceBank(OFFICIAL)
    with pytest.raises(ValueError, match=r"missing \['next_id'\]"):
        bank.load_state_dict({k: v for k, v in state.items() if k != "next_id"})
    with pytest.raises(ValueError, match=r"^cached_anchor: expected shape \(600, 11\) float32, got \(600, 10\)"):
        bank.load_state_dict(dict(state, cached_anchor=state["cached_anchor"][:, :10]))
    with pytest.raises(ValueError, match=r"^timestamp: expected shape \(\) float64"):
        bank.load_state_dict(dict(state, timestamp=state["timestamp"].astype(np.float32)))
    with pytest.raises(ValueError, match=r"^instance_id: expected ids in -1\.\.next_id-1=4"):
        bank.load_state_dict(dict(state, next_id=np.array(5, np.int64)))
    assert not bank.has_cache  # nothing was half-loaded


def test_restart_commit_acts_as_reset_plus_first_frame():
    f = golden.frame("A", 3)
    bank = bank_after("A", 2)
    result = bank.commit(
        f["timestamp"], f["T_global"], None, restart=True, **golden.head_outputs(f, random_features(0))
    )
    np.testing.assert_array_equal(result.instance_id, np.arange(900))
    assert bank.next_id == 900
    conf = 1 / (1 + np.exp(-f["classification_L5"][0].max(-1).astype(np.float64)))
    np.testing.assert_allclose(bank.state_dict()["temp_confidence"], conf, rtol=0, atol=3e-8)  # no decay


def test_restart_with_temporal_inputs_is_refused_and_changes_nothing():
    f = golden.frame("A", 1)
    bank = bank_after("A", 0)
    before = bank.state_dict()
    temporal = bank.get(f["timestamp"], f["T_global"])
    with pytest.raises(ValueError, match="restart=True"):
        bank.commit(f["timestamp"], f["T_global"], temporal, restart=True, **golden.head_outputs(f, random_features(0)))
    assert_states_equal(before, bank.state_dict())
    assert bank.timestamp == golden.frame("A", 0)["timestamp"][0]
