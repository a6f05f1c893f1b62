"""sparse4d-train: sampler, anchors, schedule, augmentation geometry, and a smoke training of the
micro preset on a tiny synthetic dataset (losses fall, --resume is bit for bit, bad input exits 2,
the checkpoint exports and runs in runtime.Engine)."""

from __future__ import annotations

import csv
import json
import math
import shutil

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="training needs the train extra (torch)")
pytest.importorskip("scipy", reason="training needs the train extra (scipy)")

from export.train import cli as train_cli  # noqa: E402
from export.train.anchors import kmeans, kmeans_anchors  # noqa: E402
from export.train.data import NO_AUG, TrainDataset, image_aug_matrix  # noqa: E402
from export.train.sampler import SequentialSlotSampler, split_groups  # noqa: E402
from export.train.trainer import TrainConfig, grid_mask, lr_at  # noqa: E402

ITERS = 8


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    from runtime.sim.dataset import write_dataset

    root = tmp_path_factory.mktemp("syn")
    write_dataset(root, scenes=3, frames_per_scene=4, seed=1, val_scenes=1, image_size=(90, 160), progress=False)
    return root


def _train(*args) -> int:
    return train_cli.main([*map(str, args), "--quiet"])


def _reference_args(data, out) -> tuple:
    """The run of `run_dir`; the resume test repeats it exactly."""
    return ("--data", data, "--config", "micro", "--out", out, "--iters", ITERS, "--seed", 3, "--checkpoint-every", 4)


@pytest.fixture(scope="module")
def run_dir(tiny_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "full"
    assert _train(*_reference_args(tiny_dataset, out)) == 0
    return out


def _log(run) -> list[dict]:
    with open(run / "log.csv") as f:
        return list(csv.DictReader(f))


# -- pieces ------------------------------------------------------------------------------------


def test_groups_split_each_scene_in_two_contiguous_halves():
    assert split_groups([5, 2, 1]) == [[0, 1, 2], [3, 4], [5], [6], [7]]


def test_slot_g_takes_every_s_th_group_of_the_stream_and_frames_run_in_order():
    groups = split_groups([10] * 4)  # 8 groups of 5
    s = SequentialSlotSampler(groups, num_slots=3, seed=0, skip_prob=0.5, reverse_prob=0.5)
    last = [None] * 3
    taken = [[] for _ in range(3)]
    for _ in range(60):
        picks = s.step()
        for g, p in enumerate(picks):
            assert p.index in groups[p.group]
            if p.new_group:
                taken[g].append(p.group)
            else:  # one or two frames on (a skip), either direction
                assert abs(p.index - last[g]) in (1, 2)
            last[g] = p.index
    assert len({t[0] for t in taken}) == 3  # the first groups differ
    for g in range(3):
        assert taken[g] == [s.stream[g + 3 * k] for k in range(len(taken[g]))]
    assert sorted(s.stream[:8]) == list(range(8))  # a permutation of all groups


def test_sampler_state_round_trip_continues_the_same_sequence():
    groups = split_groups([7] * 4)
    a = SequentialSlotSampler(groups, 2, seed=5, augment=lambda rng: {"r": float(rng.random())})
    for _ in range(5):
        a.step()
    b = SequentialSlotSampler(groups, 2, seed=99, augment=lambda rng: {"r": float(rng.random())})
    b.load_state_dict(a.state_dict())
    assert [a.step() for _ in range(10)] == [b.step() for _ in range(10)]


def test_sampler_refuses_fewer_groups_than_slots():
    with pytest.raises(ValueError, match="at least num_slots=4"):
        SequentialSlotSampler([[0], [1]], 4)


def test_kmeans_finds_two_separated_clusters():
    pts = np.array([[0, 0, 0], [0, 1, 0], [10, 0, 0], [10, 1, 0]], float)
    c = kmeans(pts, 2, seed=0)
    assert sorted(map(tuple, np.round(c, 6))) == [(0.0, 0.5, 0.0), (10.0, 0.5, 0.0)]


def test_kmeans_anchors_use_the_log_mean_size_and_zero_yaw():
    boxes = np.zeros((4, 10))
    boxes[:, 0] = [1, 2, 3, 100]  # the last is out of range
    boxes[:, 3:6] = [[4, 2, 1], [2, 2, 1], [3, 2, 3], [50, 50, 50]]
    a = kmeans_anchors(boxes, 3, seed=0, max_range=55)
    assert a.shape == (3, 11) and a.dtype == np.float32
    np.testing.assert_allclose(a[:, 3:6], np.log([[3, 2, 5 / 3]] * 3), rtol=1e-6)
    assert (a[:, 6] == 0).all() and (a[:, 7] == 1).all() and (a[:, 8:] == 0).all()
    assert sorted(a[:, 0].tolist()) == [1, 2, 3]


def test_lr_warms_up_linearly_from_a_third_then_follows_the_cosine():
    tc = TrainConfig(iters=1000, warmup_iters=100, lr=6e-4, min_lr_ratio=1e-3)
    cos = lambda k: 6e-7 + 0.5 * (6e-4 - 6e-7) * (1 + math.cos(math.pi * k / 1000))  # noqa: E731
    assert lr_at(0, 6e-4, tc) == pytest.approx(6e-4 / 3)
    assert lr_at(50, 6e-4, tc) == pytest.approx(cos(50) * (1 - 0.5 * 2 / 3))
    assert lr_at(100, 6e-4, tc) == pytest.approx(cos(100))
    assert lr_at(1000, 6e-4, tc) == pytest.approx(6e-7)


def test_gridmask_zeroes_squares_and_keeps_stripes():
    img = torch.ones(1, 2, 3, 64, 192)
    out = grid_mask(img, np.random.default_rng(0), prob=1.0)
    kept = float(out.mean())
    assert 0.4 < kept < 0.99
    assert torch.equal(out[0, 0], out[0, 1])  # one mask for the batch and channels
    assert torch.equal(grid_mask(img, np.random.default_rng(0), prob=0.0), img)


def test_sparse_sampling_equals_the_strict_grid_sample_path_with_gradients():
    from export.ops import grid_sample_aggregation, sparse_grid_sample_aggregation

    g = torch.Generator().manual_seed(0)
    shapes = [(4, 6), (2, 3)]
    bs, A, P, K, L, G, C = 2, 5, 3, 3, 2, 2, 8
    feat = torch.randn(bs, K * sum(h * w for h, w in shapes), C, generator=g)
    loc = torch.rand(bs, A, P, K, 2, generator=g) * 1.6 - 0.3  # about half the samples outside
    w = torch.rand(bs, A, P, K, L, G, generator=g)
    outs = []
    for fn in (lambda *a: grid_sample_aggregation(*a, strict_border=True), sparse_grid_sample_aggregation):
        x = [t.clone().requires_grad_(True) for t in (feat, loc, w)]
        out = fn(x[0], shapes, x[1], x[2])
        (out * torch.arange(C)).sum().backward()
        outs.append([out.detach()] + [t.grad for t in x])
    for a, b in zip(*outs):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    assert outs[0][2].abs().sum() > 0  # locations do get a gradient


def test_flip_matrix_mirrors_the_column():
    a = image_aug_matrix(0.5, 10, 20, flip=True, rot_deg=0.0, size=(64, 192))
    u, v, _, _ = a @ np.array([100.0, 200.0, 1.0, 1.0])
    assert (u, v) == (192 - (0.5 * 100 - 10), 0.5 * 200 - 20)


def test_unaugmented_sample_is_what_the_session_feeds(tiny_dataset):
    data = TrainDataset(tiny_dataset, "train", (64, 192), depth_strides=(8, 16))
    scene, _ = data.frames[0]
    rig = data.ds.rig(scene, input_size=(64, 192))
    kf = next(data.ds.keyframes(scene))
    s = data.load(0, NO_AUG)
    want_img = rig.preprocessor()(kf.load_images())[0]
    np.testing.assert_array_equal(s.img, want_img)
    np.testing.assert_allclose(s.projection_mat, (rig.augmentation_matrices() @ kf.lidar2img).astype(np.float32))
    assert (s.gt_ids >= 0).all() and len(s.gt_boxes) == len(s.gt_labels) > 0
    assert [d.shape for d in s.depth] == [(6, 8, 24), (6, 4, 12)] and (s.depth[0] > 0).any()


def test_bev_rotation_moves_boxes_and_projection_together(tiny_dataset):
    data = TrainDataset(tiny_dataset, "train", (64, 192), depth_strides=())
    plain = data.load(1, NO_AUG)
    rot = data.load(1, {**NO_AUG, "bev": 0.3})
    assert len(plain.gt_boxes) == len(rot.gt_boxes)
    c, s = math.cos(0.3), math.sin(0.3)
    np.testing.assert_allclose(rot.gt_boxes[:, 0], c * plain.gt_boxes[:, 0] - s * plain.gt_boxes[:, 1], atol=1e-4)
    # a rotated box centre projects to the same pixel as the original one
    p = np.append(plain.gt_boxes[0, :3], 1.0)
    q = np.append(rot.gt_boxes[0, :3], 1.0)
    np.testing.assert_allclose(rot.projection_mat @ q, plain.projection_mat @ p, rtol=1e-4, atol=1e-2)
    # the pose follows: the same global point
    np.testing.assert_allclose(rot.lidar2global @ q, plain.lidar2global @ p, atol=1e-4)


# -- the smoke training ------------------------------------------------------------------------


def test_smoke_training_losses_fall(run_dir):
    rows = _log(run_dir)
    assert [int(r["iteration"]) for r in rows] == list(range(1, ITERS + 1))
    cls = [float(r["cls"]) for r in rows]
    cls_dn = [float(r["cls_dn"]) for r in rows]
    assert np.mean(cls[-3:]) < np.mean(cls[:3])
    assert np.mean(cls_dn[-3:]) < np.mean(cls_dn[:3])
    assert all(math.isfinite(float(r["total"])) for r in rows)
    assert (run_dir / "losses.png").stat().st_size > 0
    info = json.loads((run_dir / "run.json").read_text())
    assert info["config"]["name"] == "micro" and info["sessions"][-1]["end_iteration"] == ITERS


def test_resume_continues_bit_for_bit(run_dir, tiny_dataset, tmp_path):
    out = tmp_path / "resumed"
    assert _train(*_reference_args(tiny_dataset, out), "--stop-after", 3) == 0  # interrupted between checkpoints
    assert _train("--data", tiny_dataset, "--config", "micro", "--out", out, "--resume") == 0
    a = torch.load(run_dir / "latest.pth", weights_only=True)
    b = torch.load(out / "latest.pth", weights_only=True)
    assert a["iteration"] == b["iteration"] == ITERS
    for k in a["state_dict"]:
        assert torch.equal(a["state_dict"][k], b["state_dict"][k]), k
    drop = ("data_s", "step_s")
    assert [{k: v for k, v in r.items() if k not in drop} for r in _log(run_dir)] == [
        {k: v for k, v in r.items() if k not in drop} for r in _log(out)
    ]


def test_track_pairs_pair_each_cached_instance_with_the_gt_of_its_previous_match():
    from types import SimpleNamespace

    from export.train.trainer import Trainer

    # Slot 0: cached instances 0 and 2 tracked GT instances 7 and 9; 9 left the frame, 7 is now GT 1.
    # Slot 1: no temporal input (a new group), so no pairs.
    fake = SimpleNamespace(track_ids=[np.array([7, -1, 9, -1]), np.array([5, 5, -1, -1])])
    samples = [SimpleNamespace(gt_ids=np.array([4, 7, 8])), SimpleNamespace(gt_ids=np.array([5]))]
    pairs = Trainer.track_pairs(fake, samples, torch.tensor([True, False]))
    assert pairs[1] is None
    assert pairs[0][0].tolist() == [0] and pairs[0][1].tolist() == [1]


def test_track_assignment_run_tracks_instances_and_resumes_bit_for_bit(tiny_dataset, tmp_path):
    args = ("--data", tiny_dataset, "--config", "micro", "--out", tmp_path / "full", "--iters", 6, "--seed", 3)
    # Threshold 0: every match carries (a 6-iteration micro model is never confident).
    assert _train(*args, "--checkpoint-every", 3, "--track-assignment", "--track-threshold", 0) == 0
    full = torch.load(tmp_path / "full" / "latest.pth", weights_only=True)
    assert full["train_config"]["track_assignment"] is True
    # The last layer matched some GT, and the cached instances remember which.
    assert any((t >= 0).any() for t in full["track_ids"])
    resumed = tmp_path / "resumed"
    args_r = (*args[:5], resumed, *args[6:])
    assert (
        _train(*args_r, "--checkpoint-every", 3, "--track-assignment", "--track-threshold", 0, "--stop-after", 4) == 0
    )
    assert _train("--data", tiny_dataset, "--config", "micro", "--out", resumed, "--resume") == 0
    again = torch.load(resumed / "latest.pth", weights_only=True)
    for k in full["state_dict"]:
        assert torch.equal(full["state_dict"][k], again["state_dict"][k]), k
    assert all(torch.equal(a, b) for a, b in zip(full["track_ids"], again["track_ids"]))
    # Track assignment changes the training: the same run without it ends elsewhere.
    assert _train(*(*args[:5], tmp_path / "plain", *args[6:]), "--checkpoint-every", 3) == 0
    plain = torch.load(tmp_path / "plain" / "latest.pth", weights_only=True)
    assert plain["train_config"]["track_assignment"] is False
    assert any(not torch.equal(full["state_dict"][k], plain["state_dict"][k]) for k in full["state_dict"])


def test_duplicate_negatives_adds_its_loss_and_changes_the_training(run_dir, tiny_dataset, tmp_path, capsys):
    out = tmp_path / "dup"
    assert _train(*_reference_args(tiny_dataset, out), "--duplicate-negatives", 2) == 0
    ckpt = torch.load(out / "latest.pth", weights_only=True)
    assert ckpt["train_config"]["duplicate_negatives"] == 2.0
    rows = list(csv.DictReader(open(out / "log.csv")))
    dup = [float(r["dup"]) for r in rows]
    assert all(math.isfinite(v) and v >= 0 for v in dup) and max(dup) > 0
    plain = list(csv.DictReader(open(run_dir / "log.csv")))
    assert all(r["dup"] == "" for r in plain)  # the official recipe has no such term
    ref = torch.load(run_dir / "latest.pth", weights_only=True)
    assert ref["train_config"]["duplicate_negatives"] == 0.0
    assert any(not torch.equal(ckpt["state_dict"][k], ref["state_dict"][k]) for k in ref["state_dict"])
    assert _train(*_reference_args(tiny_dataset, tmp_path / "bad"), "--duplicate-negatives", -1) == 2
    assert "--duplicate-negatives: expected a weight in [0, 100], got -1.0" in capsys.readouterr().err


def test_dataset_without_annotations_exits_2(tiny_dataset, tmp_path, capsys):
    bare = tmp_path / "bare"
    shutil.copytree(tiny_dataset, bare)
    (bare / "v1.0-synth" / "sample_annotation.json").write_text("[]")
    assert _train("--data", bare, "--config", "micro", "--out", tmp_path / "r") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "annotations" in err[0]


def test_resume_with_another_config_exits_2(run_dir, tiny_dataset, tmp_path, capsys):
    out = tmp_path / "other"
    out.mkdir()
    shutil.copy(run_dir / "latest.pth", out / "latest.pth")
    assert _train("--data", tiny_dataset, "--config", "tiny", "--out", out, "--resume") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "'micro' does not match 'tiny'" in err[0]


def test_unwritable_run_dir_exits_2(tiny_dataset, tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    assert _train("--data", tiny_dataset, "--config", "micro", "--out", blocker / "run") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--out" in err[0]


def test_existing_run_without_resume_exits_2(run_dir, tiny_dataset, capsys):
    assert _train("--data", tiny_dataset, "--config", "micro", "--out", run_dir) == 2
    assert "--resume" in capsys.readouterr().err


@pytest.mark.slow
def test_checkpoint_exports_and_runs_in_the_engine(run_dir, tiny_dataset, exported_model):
    from runtime.dataset import NuScenesDataset
    from runtime.engine import Engine
    from runtime.session import Session

    model_dir = exported_model("--checkpoint", run_dir / "latest.pth")  # no --config: the checkpoint's
    manifest = json.loads((model_dir / "manifest.json").read_text())
    assert manifest["config"]["name"] == "micro" and manifest["num_anchor"] == 48
    engine = Engine(model_dir)
    ds = NuScenesDataset(tiny_dataset, split="val")
    scene = ds.scenes[0]
    session = Session(engine, ds.rig(scene, input_size=engine.image_size))
    firsts = [session.step(kf.frame()).first_frame for kf in ds.keyframes(scene)]
    assert firsts == [True] + [False] * (len(firsts) - 1)


def test_overfit_verdict_judges_each_term_against_its_own_peak():
    # box rises first (the 0.05 score gate), peaks in window 2, then falls; cls falls from the start
    rows = [{"iteration": k + 1, "cls": [4.0, 2.0, 0.8][k // 40], "box": [5.0, 10.0, 2.4][k // 40]} for k in range(120)]
    v = train_cli.overfit_verdict(rows, window=40)
    assert v["box"]["peak"] == 10.0 and v["box"]["peak_iterations"] == [41, 80] and v["box"]["last"] == 2.4
    assert v["cls"]["peak_iterations"] == [1, 40]
    assert v["cls"]["fraction_of_peak"] == pytest.approx(0.2) and v["box"]["fraction_of_peak"] == pytest.approx(0.24)
    assert v["over_fitted"] is True
    rows[-1]["box"] = 2.4 + 40 * 0.02  # the last window's mean becomes 2.42: 24.2%, still over-fitted
    assert train_cli.overfit_verdict(rows, window=40)["over_fitted"] is True
    rows[-1]["box"] = 2.4 + 40 * 0.2  # 2.6: 26% of the peak
    v = train_cli.overfit_verdict(rows, window=40)
    assert v["box"]["fraction_of_peak"] == pytest.approx(0.26) and v["over_fitted"] is False
    assert any("not over-fitted yet" in line for line in train_cli.overfit_lines(v))


@pytest.mark.slow
def test_overfit_run_learns_one_scene_by_heart(tiny_dataset, tmp_path, capsys):
    """The sanity check of a training recipe (over-fit one scene, docs/training-overfit.md), as `sparse4d-train --overfit` runs it on micro:
    one scene, constant LR, no augmentation; cls and box each end at most 25% of their peak."""
    run = tmp_path / "of"
    rc = _train(
        "--data",
        tiny_dataset,
        "--config",
        "micro",
        "--out",
        run,
        "--overfit",
        "--iters",
        500,
        "--checkpoint-every",
        500,
    )
    out = capsys.readouterr().out
    assert rc == 0
    assert json.loads((run / "overfit_split.json").read_text()) == ["synth-0000"]
    v = json.loads((run / "run.json").read_text())["overfit"]
    assert v["cls"]["fraction_of_peak"] <= 0.25 and v["box"]["fraction_of_peak"] <= 0.25, v
    assert v["over_fitted"] is True and "[overfit] over-fitted" in out
    tc = json.loads((run / "run.json").read_text())["train_config"]
    assert tc["min_lr_ratio"] == 1.0 and tc["gridmask_prob"] == 0.0 and tc["augment"]["flip"] is False


def test_bf16_is_refused_on_a_cpu_without_bf16_hardware(tiny_dataset, tmp_path, capsys, monkeypatch):
    import runtime.cpuinfo

    monkeypatch.setattr(runtime.cpuinfo, "cpu_flags", lambda *a: {"avx2", "fma"})
    rc = _train("--data", tiny_dataset, "--config", "micro", "--out", tmp_path / "r", "--iters", 1, "--bf16", "encoder")
    err = capsys.readouterr().err
    assert rc == 2 and "--bf16 encoder: this CPU has neither AVX-512 BF16 nor AMX" in err
    assert not (tmp_path / "r" / "latest.pth").exists()


@pytest.mark.parametrize("scope", ["encoder", "all"])
def test_bf16_autocast_keeps_the_first_losses_near_fp32(tiny_dataset, scope):
    """Same weights, batch and dn draws: iteration 1's losses differ only by the bf16 rounding."""
    from dataclasses import replace

    from export.config import preset
    from export.train.trainer import TRAIN_PRESETS, Trainer

    cfg = preset("micro")
    tc = TRAIN_PRESETS["micro"]
    data = TrainDataset(tiny_dataset, "train", cfg.image_size, depth_strides=(8, 16))
    ref = Trainer(cfg, tc, data, seed=0).step()
    got = Trainer(cfg, replace(tc, bf16=scope), data, seed=0).step()
    assert got["total"] != ref["total"]  # bf16 did run
    for term in ("total", "cls", "box", "depth"):
        assert got[term] == pytest.approx(ref[term], rel=2e-2), term
    with pytest.raises(ValueError, match="bf16: expected one of"):
        replace(tc, bf16="fp16")


def test_no_augment_draws_exactly_the_test_time_preprocessing():
    from export.train.data import NO_AUGMENT

    rng = np.random.default_rng(0)
    assert all(NO_AUGMENT.draw(rng) == NO_AUG for _ in range(20))


def _micro_trainer(data_root, prefetch):
    from export.config import preset
    from export.train.trainer import TRAIN_PRESETS, Trainer

    cfg = preset("micro")
    data = TrainDataset(data_root, "train", cfg.image_size, depth_strides=(8, 16))
    return Trainer(cfg, TRAIN_PRESETS["micro"], data, seed=0, prefetch=prefetch)


def test_prefetch_trains_bit_for_bit_as_loading_in_the_step(tiny_dataset):
    """Frames loaded ahead in the thread give the same losses, weights and sampler state."""
    ahead, inline = _micro_trainer(tiny_dataset, True), _micro_trainer(tiny_dataset, False)
    try:
        for _ in range(4):
            a, b = ahead.step(), inline.step()
            assert {k: v for k, v in a.items() if k not in ("data_s", "step_s")} == {
                k: v for k, v in b.items() if k not in ("data_s", "step_s")
            }
        assert ahead.loader.pending is not None and inline.loader.pending is None
        for k, v in ahead.model.state_dict().items():
            assert torch.equal(v, inline.model.state_dict()[k]), k
        assert ahead.sampler.state_dict() == inline.sampler.state_dict()  # the peek left no trace
    finally:
        ahead.close()


def test_prefetch_loads_in_the_step_when_the_sampler_moved(tiny_dataset):
    """A sampler moved between steps (as by --resume's load): the frames peeked are not used."""
    trainer = _micro_trainer(tiny_dataset, True)
    try:
        picks = trainer.sampler.step()
        trainer.loader.load(picks)
        peeked = trainer.loader.pending[0]
        trainer.sampler.step()  # skip the peeked iteration
        picks = trainer.sampler.step()
        keys = [(p.index, p.aug) for p in picks]
        assert keys != peeked
        got = trainer.loader.load(picks)
        trainer.loader.wait()  # TrainDataset is not thread-safe: never two loads at once
        for s, (index, aug) in zip(got, keys):
            ref = trainer.data.load(index, aug)
            assert np.array_equal(s.img, ref.img) and np.array_equal(s.gt_boxes, ref.gt_boxes)
    finally:
        trainer.close()


def test_prefetch_raises_a_loading_error_in_the_step(tiny_dataset):
    trainer = _micro_trainer(tiny_dataset, True)
    try:
        trainer.step()  # the next iteration's frames are now loading in the thread

        def broken(index, aug=None):
            raise OSError(f"frame {index}: cannot read image")

        trainer.loader.wait()
        trainer.loader.pending = (trainer.loader.pending[0], trainer.loader.pool.submit(broken, 0))
        trainer.loader.wait()  # the error waits for the step
        with pytest.raises(OSError, match="cannot read image"):
            trainer.step()
    finally:
        trainer.close()


def test_prefetch_auto_is_on_only_where_a_core_is_spare(monkeypatch):
    import os

    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1})
    assert train_cli.use_prefetch("auto", 1) and not train_cli.use_prefetch("auto", 2)
    assert train_cli.use_prefetch("on", 2) and not train_cli.use_prefetch("off", 1)
