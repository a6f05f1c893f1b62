"""runtime.duplicates: the duplicate rate of hand-made frames, counted by hand."""

from __future__ import annotations

import numpy as np
import pytest

from runtime.duplicates import DUPLICATE_DISTANCE_M, duplicate_mask, duplicate_rate
from runtime.nuscenes_io import CLASS_NAMES

L = {name: i for i, name in enumerate(CLASS_NAMES)}

# (name, class, x, y, score, confident, duplicate): the expected flags are written by hand
FRAME = [
    ("car A", "car", 0.0, 0.0, 0.9, True, False),
    ("car B, 0.5 m from A", "car", 0.5, 0.0, 0.6, True, True),
    ("car, 0.42 m from A, under the threshold", "car", 0.3, 0.3, 0.1, False, False),
    ("car C", "car", 10.0, 0.0, 0.8, True, False),
    ("car D, 2.5 m from C", "car", 12.5, 0.0, 0.7, True, False),
    ("pedestrian 0.2 m from car A", "pedestrian", 0.2, 0.0, 0.7, True, False),
    ("truck T1", "truck", 20.0, 0.0, 0.8, True, False),
    ("truck T2, 3 m from T1", "truck", 20.0, 3.0, 0.5, True, True),
    ("truck T3, 4 m from T4, less confident", "truck", 40.0, 0.0, 0.9, True, False),
    ("truck T4", "truck", 44.0, 0.0, 0.95, True, False),
    ("bus", "bus", -20.0, 0.0, 0.4, True, False),
    ("bus, 3.9 m from the other", "bus", -20.0, 3.9, 0.3, True, True),
    ("bicycle", "bicycle", 5.0, 5.0, 0.5, True, False),
    ("bicycle, same place, same score, listed second", "bicycle", 5.0, 5.0, 0.5, True, True),
    ("car F", "car", 60.0, 0.0, 0.9, True, False),
    ("car G, 0.5 m from F", "car", 60.5, 0.0, 0.8, True, True),
    ("car H, 0.5 m from G, 1 m from F", "car", 61.0, 0.0, 0.7, True, True),
    ("car at the threshold, 1 m from car A", "car", 0.0, 1.0, 0.2, True, True),
]


def arrays(rows):
    xy = np.array([(r[2], r[3]) for r in rows], np.float64)
    return xy, np.array([L[r[1]] for r in rows]), np.array([r[4] for r in rows])


def test_distances_cover_every_class_and_are_larger_for_the_long_ones():
    assert set(DUPLICATE_DISTANCE_M) == set(CLASS_NAMES)
    assert DUPLICATE_DISTANCE_M["car"] == DUPLICATE_DISTANCE_M["pedestrian"] == 2.0
    assert all(DUPLICATE_DISTANCE_M[c] > 2.0 for c in ("truck", "bus", "trailer", "construction_vehicle"))


def test_a_hand_made_frame_gives_the_hand_counted_duplicates():
    confident, duplicate = duplicate_mask(*arrays(FRAME))
    for r, c, d in zip(FRAME, confident, duplicate):
        assert (bool(c), bool(d)) == (r[5], r[6]), r[0]


def test_the_flags_follow_the_boxes_in_any_order():
    rng = np.random.default_rng(0)
    order = rng.permutation(len(FRAME))
    # ties go to the box listed first: keep the two bicycles in their order
    bikes = [i for i in range(len(order)) if FRAME[order[i]][1] == "bicycle"]
    order[bikes] = sorted(order[bikes])
    confident, duplicate = duplicate_mask(*arrays([FRAME[i] for i in order]))
    assert [bool(d) for d in duplicate] == [FRAME[i][6] for i in order]
    assert [bool(c) for c in confident] == [FRAME[i][5] for i in order]


def test_the_rate_per_class_and_overall_sums_frames_but_never_pairs_across_them():
    second = [("car", 0.1, 0.0, 0.95), ("truck", 100.0, 0.0, 0.3)]  # a car on frame 1's car A, a lone truck
    xy2 = np.array([(x, y) for _, x, y, _ in second])
    frame2 = (xy2, np.array([L[c] for c, *_ in second]), np.array([s for *_, s in second]))
    got = duplicate_rate([arrays(FRAME), frame2, (np.zeros((0, 2)), [], [])])
    assert got["threshold"] == 0.2 and got["distance_m"] == DUPLICATE_DISTANCE_M
    per = got["per_class"]
    assert list(per) == list(CLASS_NAMES)
    assert per["car"] == {"confident": 9, "duplicates": 4, "rate": 4 / 9}
    assert per["truck"] == {"confident": 5, "duplicates": 1, "rate": 1 / 5}
    assert per["bus"] == {"confident": 2, "duplicates": 1, "rate": 0.5}
    assert per["bicycle"] == {"confident": 2, "duplicates": 1, "rate": 0.5}
    assert per["pedestrian"] == {"confident": 1, "duplicates": 0, "rate": 0.0}
    assert per["trailer"] == {"confident": 0, "duplicates": 0, "rate": None}
    assert (got["confident"], got["duplicates"]) == (19, 7)
    assert got["rate"] == pytest.approx(7 / 19)


def test_bad_input_names_the_field():
    with pytest.raises(ValueError, match=r"^labels: expected shape \(2,\)"):
        duplicate_mask(np.zeros((2, 2)), [0], [0.5, 0.5])
    with pytest.raises(ValueError, match=r"^labels: expected values in \[0, 10\), got 0\.\.10"):
        duplicate_mask(np.zeros((2, 2)), [0, 10], [0.5, 0.5])
    with pytest.raises(ValueError, match=r"^xy: expected shape \(N, 2\)"):
        duplicate_mask(np.zeros((2, 3)), [0, 0], [0.5, 0.5])


# -- duplicate suppression in the decoder (InstanceBankConfig.duplicate_distance_m) -------------

from runtime.decode import ANCHOR_DIM, decode  # noqa: E402
from runtime.duplicates import class_distances  # noqa: E402
from runtime.instance_bank import InstanceBank, InstanceBankConfig  # noqa: E402

# (class, x, y, score, kept): kept written by hand for the class distances of DUPLICATE_DISTANCE_M
SUPPRESS = [
    ("car", 0.0, 0.0, 0.9, True),
    ("car", 1.5, 0.0, 0.6, False),  # 1.5 m from the better car
    ("car", 0.0, 1.9, 0.1, False),  # low scores are suppressed too: the decoder keeps no threshold of its own
    ("pedestrian", 0.5, 0.0, 0.8, True),  # another class
    ("car", 3.0, 0.0, 0.5, True),  # 3 m from the best car; 1.5 m from a dropped one, which suppresses nothing
    ("truck", 20.0, 0.0, 0.7, False),  # 3 m from a more confident truck (the truck distance is 3.5 m)
    ("truck", 23.0, 0.0, 0.8, True),
    ("bus", 40.0, 0.0, 0.4, True),
    ("bus", 44.5, 0.0, 0.3, True),  # 4.5 m: beyond the bus distance (4 m)
]


def _head_outputs(rows):
    n = len(rows)
    cls = np.full((n, len(CLASS_NAMES)), -30.0, np.float32)
    anchor = np.zeros((n, ANCHOR_DIM), np.float32)
    for i, (name, x, y, score, _) in enumerate(rows):
        cls[i, L[name]] = np.log(score / (1 - score))
        anchor[i, :2] = (x, y)
    anchor[:, 7] = 1.0  # cos yaw
    quality = np.full((n, 2), 30.0, np.float32)  # sigmoid(centerness) == 1: score = class score
    return cls, quality, anchor


def test_decoder_drops_boxes_near_a_more_confident_box_of_their_class():
    cls, quality, anchor = _head_outputs(SUPPRESS)
    ids = np.arange(len(SUPPRESS), dtype=np.int64)
    dist = np.array(class_distances(CLASS_NAMES))
    det = decode(cls, quality, anchor, ids, num_output=len(SUPPRESS), aligned_cls_scores=True, duplicate_distance=dist)
    assert sorted(det.track_ids.tolist()) == [i for i, r in enumerate(SUPPRESS) if r[4]]
    assert np.all(np.diff(det.scores) <= 0) and np.array_equal(det.cls_scores, det.scores)
    plain = decode(cls, quality, anchor, ids, num_output=len(SUPPRESS), aligned_cls_scores=True)
    assert len(plain) == len(SUPPRESS)
    with pytest.raises(ValueError, match="aligned_cls_scores"):
        decode(cls, quality, anchor, ids, num_output=len(SUPPRESS), duplicate_distance=dist)
    with pytest.raises(ValueError, match="duplicate_distance"):
        decode(
            cls, quality, anchor, ids, num_output=len(SUPPRESS), aligned_cls_scores=True, duplicate_distance=dist[:3]
        )


def test_class_distances_follow_the_names_and_default_to_2_m():
    assert class_distances(["bus", "forklift", "car"]) == (DUPLICATE_DISTANCE_M["bus"], 2.0, 2.0)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"duplicate_distance_m": ()}, "non-empty tuple"),
        ({"duplicate_distance_m": (2.0, float("nan"))}, "duplicate_distance_m"),
        ({"duplicate_distance_m": [2.0]}, "duplicate_distance_m"),
        ({"duplicate_distance_m": (2.0,), "tracking": "official"}, "misaligned"),
    ],
)
def test_bank_config_refuses_bad_duplicate_distances(kwargs, match):
    with pytest.raises(ValueError, match=match):
        InstanceBankConfig(**kwargs)


def test_bank_commit_suppresses_duplicates_and_keeps_the_ids_of_the_kept_boxes():
    cls, quality, anchor = _head_outputs(SUPPRESS)
    n = len(SUPPRESS)
    common = dict(num_anchor=n, num_temp_instances=4, embed_dims=8, num_output=n, tracking_threshold=0.05)
    out = {}
    for key, dist in (("plain", None), ("suppressed", class_distances(CLASS_NAMES))):
        bank = InstanceBank(InstanceBankConfig(**common, duplicate_distance_m=dist))
        commit = bank.commit(
            0.0, np.eye(4), None, instance_feature=np.zeros((n, 8), np.float32), anchor=anchor,
            classification=cls, quality=quality,
        )  # fmt: skip
        out[key] = commit.detections
    plain, sup = out["plain"], out["suppressed"]
    kept = {tuple(b[:2]) for i, b in enumerate(plain.boxes) if SUPPRESS[int(plain.slot_index[i])][4]}
    assert {tuple(b[:2]) for b in sup.boxes} == kept
    ids_plain = dict(zip(plain.slot_index.tolist(), plain.track_ids.tolist()))
    assert all(ids_plain[s] == i for s, i in zip(sup.slot_index.tolist(), sup.track_ids.tolist()))


# -- the command-line flag: --suppress-duplicates -------------------------------------------------


def _bank_args(*argv):
    import argparse

    from runtime.apps import add_bank_arguments

    p = argparse.ArgumentParser()
    add_bank_arguments(p)
    return p.parse_args(list(argv))


def test_the_bank_flags_give_the_bank_config_and_refuse_official_tracking():
    from runtime.apps import UsageError, bank_config

    names = ["car", "bus", "forklift"]
    assert bank_config(_bank_args(), names) == InstanceBankConfig()
    assert bank_config(_bank_args("--tracking", "official"), names) == InstanceBankConfig(tracking="official")
    on = bank_config(_bank_args("--suppress-duplicates"), names)
    assert on == InstanceBankConfig(duplicate_distance_m=(2.0, DUPLICATE_DISTANCE_M["bus"], 2.0))
    with pytest.raises(UsageError, match=r"^--suppress-duplicates: needs --tracking paper .* got --tracking official$"):
        bank_config(_bank_args("--suppress-duplicates", "--tracking", "official"), names)


@pytest.fixture(scope="module")
def default_runs(tmp_path_factory):
    """One synthetic scene through the shipped default with sparse4d-run, without and with
    --suppress-duplicates -> (out without, out with, the dataset)."""
    import runtime
    from runtime.apps.run import main
    from runtime.sim.dataset import write_dataset

    if runtime.default_model_dir() is None:
        pytest.skip("this install ships no default model (runtime/models/default)")
    root = tmp_path_factory.mktemp("dup_run")
    data = root / "syn"
    write_dataset(data, scenes=1, frames_per_scene=DUP_FRAMES, seed=DUP_SEED, val_scenes=0, progress=False)
    outs = []
    for flags in ((), ("--suppress-duplicates",)):
        out = root / ("with" if flags else "without")
        argv = ["--data", data, "--model", "default", "--out", out, "--threads", "1", "--no-bar", *flags]
        assert main([str(a) for a in argv]) == 0
        outs.append(out)
    return outs[0], outs[1], data


DUP_SEED, DUP_FRAMES = 3, 6  # a scene on which the default puts a second box on some objects


def _frames(out):
    from runtime.apps.scenes import read_scene_result

    (path,) = (out / "scenes").glob("*.json")
    return read_scene_result(path)["samples"]


def _rows(sample):
    return [
        (tuple(b), s, c, lab, t)
        for b, s, c, lab, t in zip(
            sample["boxes"], sample["scores"], sample["cls_scores"], sample["labels"], sample["track_ids"]
        )
    ]


@pytest.mark.slow
def test_sparse4d_run_suppress_duplicates_drops_the_duplicates_and_nothing_else(default_runs):
    without, with_, _ = default_runs
    duplicates_before = 0
    for plain, sup in zip(_frames(without), _frames(with_), strict=True):
        rows, kept = _rows(plain), _rows(sup)
        assert set(kept) <= set(rows)  # the same boxes, scores and ids: the bank caches every instance
        xy = np.array([r[0][:2] for r in rows]).reshape(-1, 2)
        labels = np.array([r[3] for r in rows], np.int64)
        _, dup = duplicate_mask(xy, labels, np.array([r[1] for r in rows]), threshold=0.0)
        duplicates_before += int(dup.sum())
        # every box near no more confident box of its class stays; what is left has no such pair at all
        assert {r for r, d in zip(rows, dup) if not d} <= set(kept)
        kxy = np.array([r[0][:2] for r in kept]).reshape(-1, 2)
        _, kdup = duplicate_mask(kxy, [r[3] for r in kept], [r[1] for r in kept], threshold=0.0)
        assert not kdup.any()
    assert duplicates_before > 0, "the scene has no duplicate to suppress: pick another DUP_SEED"


@pytest.mark.slow
def test_a_resumed_run_refuses_to_mix_results_with_and_without_suppression(default_runs, capsys):
    from runtime.apps.run import main

    _, with_, data = default_runs
    settings = __import__("json").loads((with_ / "run.json").read_text())
    assert settings["duplicate_distance_m"] == list(class_distances(CLASS_NAMES))
    capsys.readouterr()
    assert main([str(a) for a in ("--data", data, "--model", "default", "--out", with_, "--no-bar")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "made with duplicate_distance_m = [2.0, 3.5" in err[0] and "not None" in err[0]
    rc = main([str(a) for a in ("--data", data, "--model", "default", "--out", with_, "--no-bar",
                                "--suppress-duplicates", "--tracking", "official")])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err == [
        "sparse4d-run: error: --suppress-duplicates: needs --tracking paper (the official code's class scores "
        "are not aligned with its boxes), got --tracking official"
    ]
