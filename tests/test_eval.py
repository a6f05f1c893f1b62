"""sparse4d-eval: submissions checked against the split here, metrics by nuscenes-devkit in its venv.

Sanity of the whole chain (reader -> nuscenes_io writers -> devkit): the ground truth written as a
submission scores mAP > 0.99 and a perfect AMOTA; with 1 m of noise on the centres it scores clearly less.
"""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from runtime.apps.eval import main
from runtime.dataset import NuScenesDataset
from runtime.decode import Detections
from runtime.nuscenes_io import (
    Sample,
    write_detection_json,
    write_tracking_json,
)
from test_dataset import write_tiny_dataset


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny")
    write_tiny_dataset(root)
    return root


def gt_submission(root, split: str, out_dir, noise_m: float = 0.0, seed: int = 0):
    """The split's GT (10 classes, boxes with lidar points) as detection and tracking submissions."""
    ds = NuScenesDataset(root, split=split)
    rng = np.random.default_rng(seed)
    samples, ids = {}, {}
    for scene in ds.scenes:
        for kf in ds.keyframes(scene):
            gt = kf.gt.subset((kf.gt.labels >= 0) & (kf.gt.num_lidar_pts > 0))
            boxes = gt.boxes.copy()
            boxes[np.isnan(boxes)] = 0.0
            if noise_m:
                angle = rng.uniform(0, 2 * np.pi, len(boxes))
                boxes[:, 0] += noise_m * np.cos(angle)
                boxes[:, 1] += noise_m * np.sin(angle)
            n = len(boxes)
            track = np.array([ids.setdefault(t, len(ids)) for t in gt.instance_tokens], dtype=np.int64)
            res = Detections(boxes, np.linspace(0.9, 0.5, n), np.full(n, 0.9), gt.labels, track)
            samples[kf.token] = Sample(res, kf.lidar2ego, kf.ego2global)
    det, trk = out_dir / "det.json", out_dir / "trk.json"
    write_detection_json(det, samples)
    write_tracking_json(trk, samples)
    return det, trk


def run_eval(capsys, *argv):
    rc = main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


# --- bad input, found before the devkit runs ---


def test_submission_for_a_sample_outside_the_split_is_named(tiny, tmp_path, capsys):
    det, _ = gt_submission(tiny, "train", tmp_path)  # scene-a's samples
    rc, _, err = run_eval(capsys, "--data", tiny, "--split", "val", "--results", det, "--out", tmp_path / "m")
    assert rc == 2
    assert (
        err.strip()
        .splitlines()[-1]
        .startswith(
            f"sparse4d-eval: error: {det}: sample 'scene-a-s0' is not in split 'val' (scene 'scene-a', not in split 'val')"
        )
    )
    assert not (tmp_path / "m").exists()


def test_submission_missing_split_samples_is_named(tiny, tmp_path, capsys):
    det, _ = gt_submission(tiny, "val", tmp_path)
    data = json.loads(det.read_text())
    del data["results"]["scene-b-s2"]
    det.write_text(json.dumps(data))
    rc, _, err = run_eval(capsys, "--data", tiny, "--split", "val", "--results", det, "--out", tmp_path / "m")
    assert rc == 2 and "no entry for sample 'scene-b-s2' of split 'val' (1 of 3 samples missing)" in err


def test_unknown_split_exits_2_listing_the_splits(tiny, tmp_path, capsys):
    det, _ = gt_submission(tiny, "val", tmp_path)
    rc, _, err = run_eval(capsys, "--data", tiny, "--split", "test", "--results", det, "--out", tmp_path / "m")
    assert rc == 2 and "available splits: ['train', 'val']" in err


# --- the duplicate rate, computed here (no devkit) ---


def box(name: str, x: float, y: float, score: float) -> dict:
    entry = {"translation": [x, y, 1.0], "size": [2.0, 4.6, 1.7], "rotation": [1.0, 0.0, 0.0, 0.0]}
    return entry | {"velocity": [0.0, 0.0], "detection_name": name, "detection_score": score, "attribute_name": ""}


def hand_made_submission(path, **extra_boxes):
    """The val split's 3 samples: two cars 0.5 m apart and two trucks 3 m apart in s0 (one duplicate
    each), a car on s0's first car in s1 (another frame: none) and one under the threshold."""
    results = {
        "scene-b-s0": [
            box("car", 100.0, 200.0, 0.9),
            box("car", 100.5, 200.0, 0.6),
            box("pedestrian", 100.2, 200.0, 0.7),
            box("truck", 120.0, 200.0, 0.8),
            box("truck", 120.0, 203.0, 0.5),
        ],
        "scene-b-s1": [box("car", 100.2, 200.0, 0.95), box("car", 100.0, 200.0, 0.1)],
        "scene-b-s2": [],
    }
    for token, boxes in extra_boxes.items():
        results[token.replace("_", "-")] += boxes
    path.write_text(json.dumps({"meta": {"use_camera": True}, "results": results}))
    return path


def test_the_duplicate_rate_is_in_the_metrics_json_and_the_summary(tiny, tmp_path, capsys, monkeypatch):
    import runtime.apps.devkit as devkit

    calls = []
    monkeypatch.setattr(devkit, "run_in_devkit", lambda script, inputs, **kw: calls.append(inputs) or {})
    det = hand_made_submission(tmp_path / "det.json")
    rc, out, err = run_eval(capsys, "--data", tiny, "--split", "val", "--results", det, "--out", tmp_path / "m")
    assert rc == 0, err
    assert len(calls) == 1 and calls[0]["results"] == str(det.resolve())
    dup = json.loads((tmp_path / "m" / "metrics.json").read_text())["duplicate_rate"]
    assert (dup["confident"], dup["duplicates"], dup["rate"]) == (6, 2, pytest.approx(1 / 3))
    assert dup["per_class"]["car"] == {"confident": 3, "duplicates": 1, "rate": pytest.approx(1 / 3)}
    assert dup["per_class"]["truck"] == {"confident": 2, "duplicates": 1, "rate": 0.5}
    assert dup["per_class"]["pedestrian"] == {"confident": 1, "duplicates": 0, "rate": 0.0}
    assert dup["per_class"]["bus"] == {"confident": 0, "duplicates": 0, "rate": None}
    assert dup["results"] == str(det.resolve()) and dup["score"] == "detection_score" and dup["threshold"] == 0.2
    assert dup["distance_m"]["car"] == 2.0 and dup["distance_m"]["truck"] == 3.5
    # The ground truth's own rate: the val split's boxes of the 10 classes, none near another of its class.
    from runtime.nuscenes_io import evaluated_gt_mask

    ds = NuScenesDataset(tiny, split="val")
    n_gt = sum(int(evaluated_gt_mask(kf.gt, kf.lidar2ego).sum()) for scene in ds.scenes for kf in ds.keyframes(scene))
    assert n_gt > 0 and (dup["ground_truth"]["confident"], dup["ground_truth"]["duplicates"]) == (n_gt, 0)
    lines = out.splitlines()
    assert (
        "duplicates (detection_score >= 0.2, within a class distance of a more confident box of the class): "
        f"0.3333 (2 of 6)   ground truth 0.0000 (0 of {n_gt})" in lines
    )
    assert re.search(r"^ +car +2 m +0\.3333 \(1 of 3\)   ground truth 0\.0000 \(0 of \d+\)$", out, re.M), out
    assert re.search(r"^ +truck +3\.5 m +0\.5000 \(1 of 2\)   ground truth", out, re.M), out
    assert re.search(r"^ +bus +4 m +n/a \(0 of 0\)   ground truth", out, re.M), out


def test_the_ground_truth_duplicate_rate_counts_real_objects_closer_than_their_class_distance():
    from types import SimpleNamespace

    from runtime.apps.eval import duplicate_lines, ground_truth_duplicates
    from runtime.nuscenes_io import CLASS_NAMES

    cone, car = CLASS_NAMES.index("traffic_cone"), CLASS_NAMES.index("car")

    def frame(xy, labels, points=None):
        boxes = np.zeros((len(xy), 10))
        boxes[:, :2] = xy
        pts = np.ones(len(xy), np.int64) if points is None else np.array(points)
        gt = SimpleNamespace(boxes=boxes, labels=np.array(labels), num_lidar_pts=pts, num_radar_pts=0 * pts)
        return SimpleNamespace(gt=gt, lidar2ego=np.eye(4))

    frames = {
        # a row of 2 cones 1 m apart; a box outside the 10 classes, a cone without points and one
        # beyond the cone range (30 m) beside them are not scored by the devkit, so not counted
        "a": [
            frame(
                [[5, 0], [6, 0], [15, 0], [5.5, 0.5], [6.5, 0.5], [40, 0], [40.5, 0]],
                [cone, cone, cone, -1, cone, cone, cone],
                [1, 1, 1, 1, 0, 1, 1],
            )
        ],
        "b": [frame([[5, 0], [8, 0]], [car, car]), frame([[5, 0], [6.5, 0]], [car, cone])],
    }
    dataset = SimpleNamespace(scenes=["a", "b"], keyframes=lambda scene: frames[scene])
    gt = ground_truth_duplicates(dataset)
    assert (gt["confident"], gt["duplicates"]) == (7, 1)
    assert gt["per_class"]["traffic_cone"] == {"confident": 4, "duplicates": 1, "rate": 0.25}
    assert gt["per_class"]["car"] == {"confident": 3, "duplicates": 0, "rate": 0.0}
    # a metrics.json written before the ground truth's rate was added still prints
    old = {k: v for k, v in gt.items()} | {"score": "detection_score", "threshold": 0.2}
    old["distance_m"] = dict.fromkeys(CLASS_NAMES, 2.0)
    assert duplicate_lines(old)[0].endswith("0.1429 (1 of 7)")
    assert duplicate_lines(old | {"ground_truth": gt})[0].endswith("0.1429 (1 of 7)   ground truth 0.1429 (1 of 7)")


def test_a_submission_box_of_an_unknown_class_is_named(tiny, tmp_path, capsys, monkeypatch):
    import runtime.apps.devkit as devkit

    monkeypatch.setattr(devkit, "run_in_devkit", lambda *a, **kw: pytest.fail("the devkit must not run"))
    det = hand_made_submission(tmp_path / "det.json", scene_b_s2=[box("van", 0.0, 0.0, 0.5)])
    rc, _, err = run_eval(capsys, "--data", tiny, "--split", "val", "--results", det, "--out", tmp_path / "m")
    assert rc == 2
    assert err.strip().splitlines()[-1] == (
        f"sparse4d-eval: error: {det}: sample 'scene-b-s2', box 0: detection_name: expected one of car, truck, "
        "construction_vehicle, bus, trailer, barrier, motorcycle, bicycle, pedestrian, traffic_cone, got 'van'"
    )
    assert not (tmp_path / "m").exists()


# --- the devkit's numbers ---


def test_max_recall_is_the_last_point_with_precision_weighted_by_gt():
    from runtime.apps.eval import max_recall

    grid = [i / 100 for i in range(101)]

    def curve(last):  # precision 1 up to recall `last`, 0 past it (the devkit's interpolation)
        return {"recall": grid, "precision": [1.0 if r <= last + 1e-9 else 0.0 for r in grid], "confidence": grid}

    curves = {
        "dist_ths": [0.5, 2.0],
        "classes": {
            "car": {"0.5": curve(0.3), "2.0": curve(0.9)},
            "bus": {"0.5": curve(0.0), "2.0": curve(0.6)},
            "barrier": {"0.5": curve(0.5), "2.0": curve(0.5)},  # no GT: left out
            "truck": {"0.5": {"recall": grid, "precision": [0.0] * 101, "confidence": grid}, "2.0": curve(-1)},
        },
    }
    got = max_recall(curves, {"car": 30, "bus": 10, "barrier": 0, "truck": 10})
    assert got["per_class"] == {
        "car": {"0.5": 0.3, "2.0": 0.9},
        "bus": {"0.5": 0.0, "2.0": 0.6},
        "truck": {"0.5": 0.0, "2.0": 0.0},
    }
    assert got["gt"] == {"car": 30, "bus": 10, "truck": 10}
    assert got["overall"] == {"0.5": pytest.approx(9 / 50), "2.0": pytest.approx((27 + 6) / 50)}


@pytest.mark.network
def test_ground_truth_as_submission_scores_full_marks_and_noise_scores_less(tiny, tmp_path, capsys):
    from runtime.apps.devkit import DevkitUnavailable, devkit_python

    try:
        devkit_python()
    except DevkitUnavailable as exc:
        pytest.skip(str(exc))
    det, trk = gt_submission(tiny, "val", tmp_path)
    rc, out, err = run_eval(
        capsys,
        "--data",
        tiny,
        "--split",
        "val",
        "--results",
        det,
        "--tracking",
        trk,
        "--out",
        tmp_path / "exact",
        "--quiet",
    )
    assert rc == 0, err[-3000:]
    exact = json.loads((tmp_path / "exact" / "metrics.json").read_text())
    assert exact["detection"]["mAP"] > 0.99
    assert set(exact["detection"]["per_class_AP"]) == {
        "car",
        "truck",
        "bus",
        "trailer",
        "construction_vehicle",
        "pedestrian",
        "motorcycle",
        "bicycle",
        "traffic_cone",
        "barrier",
    }
    assert exact["detection"]["mATE"] < 1e-6
    assert exact["tracking"]["AMOTA"] > 0.99 and exact["tracking"]["IDS"] == 0
    assert exact["detection"]["recall"]["overall"] == {"0.5": 1.0, "1.0": 1.0, "2.0": 1.0, "4.0": 1.0}
    assert sum(exact["detection"]["recall"]["gt"].values()) > 0
    log = (tmp_path / "exact" / "devkit.log").read_text()
    assert "Loading NuScenes tables" in log and "[devkit]" not in err  # the devkit's lines go to the log only
    assert "mAP" in out and "NDS" in out and "AMOTA" in out
    assert (tmp_path / "exact" / "detection" / "plots" / "car_pr.pdf").is_file()
    assert (tmp_path / "exact" / "detection" / "metrics_summary.json").is_file()

    det, trk = gt_submission(tiny, "val", tmp_path, noise_m=1.0)
    rc, _, err = run_eval(
        capsys, "--data", tiny, "--split", "val", "--results", det, "--out", tmp_path / "noisy", "--quiet", "--no-plots"
    )
    assert rc == 0, err[-3000:]
    noisy = json.loads((tmp_path / "noisy" / "metrics.json").read_text())
    # 1 m off: a miss at the 0.5 m threshold, a hit at 2 and 4 m; the 1 m threshold is a coin toss.
    assert 0.4 < noisy["detection"]["mAP"] < 0.8
    assert abs(noisy["detection"]["mATE"] - 1.0) < 1e-3  # noise in the (slightly tilted) lidar x-y plane
    recall = noisy["detection"]["recall"]["overall"]
    assert recall["0.5"] == 0.0 and recall["2.0"] == 1.0 and recall["4.0"] == 1.0
    assert "tracking" not in noisy


@pytest.mark.network
def test_a_submission_without_boxes_is_reported_not_scored(tiny, tmp_path, capsys):
    from runtime.apps.devkit import DevkitUnavailable, devkit_python

    try:
        devkit_python()
    except DevkitUnavailable as exc:
        pytest.skip(str(exc))
    det, trk = gt_submission(tiny, "val", tmp_path)
    data = json.loads(trk.read_text())
    data["results"] = {token: [] for token in data["results"]}  # an untrained model under paper tracking
    trk.write_text(json.dumps(data))
    rc, out, err = run_eval(
        capsys,
        "--data",
        tiny,
        "--split",
        "val",
        "--results",
        det,
        "--tracking",
        trk,
        "--out",
        tmp_path / "m",
        "--quiet",
        "--no-plots",
    )
    assert rc == 0, err[-3000:]
    metrics = json.loads((tmp_path / "m" / "metrics.json").read_text())
    assert metrics["detection"]["mAP"] > 0.99
    assert metrics["tracking"]["skipped"].startswith("the submission has no box at all")
    assert f"tracking: not scored: the submission has no box at all; nuscenes-devkit cannot evaluate it ({trk})" in out


def test_counts_are_printed_as_integers_and_rates_with_decimals():
    from runtime.apps.eval import summary_lines

    tracking = {"config": "tracking_nips_2019", "AMOTA": 0.4414, "AMOTP": 1.1271, "MOTA": 0.41, "MOTAR": 0.61}
    tracking |= {"MOTP": 0.93, "RECALL": 0.64, "FAF": 117.857, "IDS": 4.0, "FRAG": 2.0, "TP": 59.0, "FP": 13.0}
    tracking |= {"FN": 29.0, "MT": 14, "ML": 7.0}
    text = "\n".join(summary_lines({"tracking": tracking}))
    for key, value in (("IDS", 4), ("FRAG", 2), ("TP", 59), ("FP", 13), ("FN", 29), ("MT", 14), ("ML", 7)):
        assert re.search(rf"\b{key} {value}(\s|$)", text), (key, text)  # not 4.0000
    assert "AMOTA 0.4414" in text and "FAF 117.8570" in text and "MOTAR 0.6100" in text
