"""runtime.Session on a rig: validation, faults, snapshot/restore, several Sessions per Engine.

Runs on a 64x192 model with deterministic untrained weights, exported by the CLI; the
nuScenes keyframe test runs the 256x704 TorchEngine on the real images.
"""

from __future__ import annotations

import subprocess
import sys
import threading
import warnings

import numpy as np
import pytest

import runtime
from runtime.engine import Engine
from runtime.rig import nuscenes_default_rig
from runtime.sim.world import synthetic_sequence

SIZE = (64, 192)


@pytest.fixture(scope="module")
def engine(small_model_dir):
    return Engine(small_model_dir, threads=1)


@pytest.fixture(scope="module")
def rig():
    return nuscenes_default_rig(input_size=SIZE)


@pytest.fixture(scope="module")
def frames(rig):
    return synthetic_sequence(rig, num_frames=4, dt=0.5, seed=3)


@pytest.fixture(scope="module")
def stepped(engine, rig, frames):
    """A Session that has run one frame (so its bank holds a cache)."""
    session = runtime.Session(engine, rig=rig, bank=runtime.InstanceBankConfig(tracking="official"))
    session.step(frames[0].to_frame())
    return session


def assert_same_state(a: dict, b: dict):
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def assert_same_result(r1: runtime.Result, r2: runtime.Result):
    for f in ("boxes", "scores", "cls_scores", "labels", "track_ids"):
        np.testing.assert_array_equal(getattr(r1, f), getattr(r2, f), err_msg=f)


def _replace(frame: runtime.Frame, **kw) -> runtime.Frame:
    d = dict(
        images=frame.images,
        lidar2img=frame.lidar2img,
        timestamp=frame.timestamp,
        lidar2global=frame.lidar2global,
        ego2global=frame.ego2global,
    )
    d.update(kw)
    return runtime.Frame(**d)


def _image(i, value):
    def edit(f):
        images = list(f.images)
        images[i] = value
        return _replace(f, images=images)

    return edit


def _pose(value):
    return lambda f: _replace(f, lidar2global=value)


SCALED = np.diag([1.1, 1.0, 1.0, 1.0])
REFLECTED = np.diag([1.0, 1.0, -1.0, 1.0])
NAN_POSE = np.eye(4)
NAN_POSE[0, 3] = np.nan
BAD_ROW = np.eye(4)
BAD_ROW[3, 0] = 0.5
NAN_L2I = np.tile(np.eye(4), (6, 1, 1))
NAN_L2I[2, 0, 0] = np.inf

BAD_INPUTS = [
    ("not a frame", lambda f: {"images": f.images}, TypeError, r"frame: expected runtime.Frame"),
    (
        "images not a list",
        lambda f: _replace(f, images=np.zeros((6, 900, 1600, 3), np.uint8)),
        ValueError,
        r"images: expected a list of 6",
    ),
    (
        "five images",
        lambda f: _replace(f, images=list(f.images)[:5]),
        ValueError,
        r"images: expected 6 images .* got 5",
    ),
    (
        "seven images",
        lambda f: _replace(f, images=list(f.images) + [f.images[0]]),
        ValueError,
        r"images: expected 6 images .* got 7",
    ),
    (
        "every camera missing",
        lambda f: _replace(f, images=[None] * 6),
        ValueError,
        r"images: every one of the 6 cameras is missing",
    ),
    (
        "float32 image",
        _image(2, np.zeros((900, 1600, 3), np.float32)),
        ValueError,
        r"images\[2\]: expected dtype uint8, got float32",
    ),
    (
        "grayscale image",
        _image(1, np.zeros((900, 1600), np.uint8)),
        ValueError,
        r"images\[1\]: expected shape \[H, W, 3\]",
    ),
    (
        "four channels",
        _image(4, np.zeros((900, 1600, 4), np.uint8)),
        ValueError,
        r"images\[4\]: expected shape \[H, W, 3\] \(BGR\), got \[900, 1600, 4\]",
    ),
    (
        "wrong image size",
        _image(0, np.zeros((720, 1280, 3), np.uint8)),
        ValueError,
        r"images\[0\]: expected size \(H, W\) = \(900, 1600\), got \(720, 1280\)",
    ),
    (
        "image is a list",
        _image(3, [[0, 0, 0]]),
        ValueError,
        r"images\[3\]: expected a numpy uint8 array or None, got list",
    ),
    ("timestamp missing", lambda f: _replace(f, timestamp=None), ValueError, r"timestamp: expected seconds"),
    ("timestamp string", lambda f: _replace(f, timestamp="1533151603.5"), ValueError, r"timestamp: expected seconds"),
    (
        "timestamp float32",
        lambda f: _replace(f, timestamp=np.float32(f.timestamp)),
        ValueError,
        r"timestamp: .* got shape \(\) float32",
    ),
    (
        "timestamp NaN",
        lambda f: _replace(f, timestamp=float("nan")),
        ValueError,
        r"timestamp: expected a finite number",
    ),
    ("no pose", _pose(None), ValueError, r"lidar2global: expected \[4, 4\] float64"),
    (
        "pose 3x4",
        lambda f: _replace(f, lidar2global=f.lidar2global[:3]),
        ValueError,
        r"lidar2global: expected shape \(4, 4\) float64, got \(3, 4\)",
    ),
    (
        "pose float32",
        lambda f: _replace(f, lidar2global=f.lidar2global.astype(np.float32)),
        ValueError,
        r"lidar2global: expected shape \(4, 4\) float64, got \(4, 4\) float32",
    ),
    ("pose NaN", _pose(NAN_POSE), ValueError, r"lidar2global: expected finite values"),
    ("pose scaled", _pose(SCALED), ValueError, r"lidar2global: rotation is not orthonormal"),
    ("pose reflection", _pose(REFLECTED), ValueError, r"lidar2global: rotation is a reflection"),
    ("pose last row", _pose(BAD_ROW), ValueError, r"lidar2global: expected last row \[0, 0, 0, 1\]"),
    (
        "ego2global scaled",
        lambda f: _replace(f, lidar2global=None, ego2global=SCALED),
        ValueError,
        r"ego2global: rotation is not orthonormal",
    ),
    (
        "lidar2img shape",
        lambda f: _replace(f, lidar2img=np.zeros((6, 3, 4))),
        ValueError,
        r"lidar2img: expected shape \(6, 4, 4\) float64, got \(6, 3, 4\)",
    ),
    (
        "lidar2img Inf",
        lambda f: _replace(f, lidar2img=NAN_L2I),
        ValueError,
        r"lidar2img: expected finite values, got NaN/Inf for cameras \[2\]",
    ),
    (
        "lidar2img integer",
        lambda f: _replace(f, lidar2img=np.zeros((6, 4, 4), np.int64)),
        ValueError,
        r"lidar2img: expected float64 values, got dtype int64",
    ),
]


@pytest.mark.parametrize("name, make, error, pattern", BAD_INPUTS, ids=[b[0] for b in BAD_INPUTS])
def test_bad_input_is_rejected_with_a_clear_message_and_state_unchanged(stepped, frames, name, make, error, pattern):
    before = stepped.state_dict()
    good = frames[1].to_frame()
    with pytest.raises(error, match=pattern):
        stepped.step(make(good))
    assert_same_state(before, stepped.state_dict())


def test_bad_input_table_has_at_least_20_cases():
    assert len(BAD_INPUTS) >= 20


class RecordingEngine:
    """Delegates to an engine and records the camera_mask each head call received."""

    def __init__(self, engine):
        self.engine, self.masks = engine, []
        for k in ("num_cams", "image_size", "class_names", "num_anchor", "num_temp_instances", "encode"):
            setattr(self, k, getattr(engine, k))

    def head_first(self, *args):
        self.masks.append(args[-1].copy())
        return self.engine.head_first(*args)

    def head_temporal(self, *args):
        self.masks.append(args[-1].copy())
        return self.engine.head_temporal(*args)


def test_missing_camera_is_masked_out_and_the_frame_still_runs(engine, rig, frames):
    rec = RecordingEngine(engine)
    session = runtime.Session(rec, rig=rig, bank=runtime.InstanceBankConfig(tracking="official"))
    full = session.step(frames[0].to_frame())
    session.reset()
    images = list(frames[0].images)
    images[3] = None
    missing = session.step(_replace(frames[0].to_frame(), images=images))
    np.testing.assert_array_equal(rec.masks[0], np.ones((1, 6), np.float32))
    np.testing.assert_array_equal(rec.masks[1], np.array([[1, 1, 1, 0, 1, 1]], np.float32))
    assert len(missing) == 300 and np.isfinite(missing.boxes).all()
    assert not np.array_equal(full.scores, missing.scores)


def test_missing_camera_zeroes_its_deformable_weights():
    """With the mask, camera k contributes exactly what it would if all its samples were outside."""
    torch = pytest.importorskip("torch")
    from export.ops import deformable_aggregation, feature_layout

    g = torch.Generator().manual_seed(0)
    ss, st = feature_layout(3, [(4, 6), (2, 3)])
    feat = torch.randn(1, int(st[-1, -1]) + 6, 32, generator=g)
    loc = torch.rand(1, 5, 2, 3, 2, generator=g)
    w = torch.rand(1, 5, 2, 3, 2, 4, generator=g)
    mask = torch.tensor([[1.0, 0.0, 1.0]])
    masked = deformable_aggregation(feat, ss, st, loc, w * mask[:, None, None, :, None, None])
    outside = loc.clone()
    outside[:, :, :, 1] = 1.5
    torch.testing.assert_close(masked, deformable_aggregation(feat, ss, st, outside, w), rtol=0, atol=0)


def _shifted(frame: runtime.Frame, dt: float) -> runtime.Frame:
    return _replace(frame, timestamp=frame.timestamp + dt)


def test_gap_over_max_time_interval_resets_tracks_in_paper_mode(engine, rig, frames):
    session = runtime.Session(
        engine, rig=rig, bank=runtime.InstanceBankConfig(tracking="paper", tracking_threshold=0.0)
    )
    first = session.step(frames[0].to_frame())
    second = session.step(frames[1].to_frame())
    assert first.first_frame and not second.first_frame
    late = session.step(_shifted(frames[2].to_frame(), 3.0))  # 3.5 s after frame 1
    assert late.first_frame
    assert session.bank.next_id == 900  # ids restarted from 0 (T = 0: every slot)
    assert late.track_ids.min() == 0


def test_gap_over_max_time_interval_keeps_official_behaviour(engine, rig, frames):
    session = runtime.Session(engine, rig=rig, bank=runtime.InstanceBankConfig(tracking="official"))
    session.step(frames[0].to_frame())
    session.step(frames[1].to_frame())
    before_ids = session.bank.next_id
    late = session.step(_shifted(frames[2].to_frame(), 3.0))
    assert not late.first_frame  # the temporal graph ran, mask False
    assert late.track_ids.min() >= before_ids  # every id is new (docs/model.md#gaps-and-resets)
    assert session.bank.next_id == before_ids + 900


@pytest.mark.parametrize("dt", [-0.5, 0.0])
def test_timestamp_backwards_or_repeated_resets_and_says_so(engine, rig, frames, dt):
    session = runtime.Session(engine, rig=rig, bank=runtime.InstanceBankConfig(tracking="official"))
    first = session.step(frames[1].to_frame())
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the reset is reported by the Result, not by a warning
        again = session.step(_shifted(frames[1].to_frame(), dt))
    assert first.reset is None
    assert again.first_frame and again.reset == runtime.RESET_BACKWARDS and session.bank.next_id == 900


def test_a_gap_resets_paper_tracking_and_says_so(engine, rig, frames):
    session = runtime.Session(engine, rig=rig)
    session.step(frames[0].to_frame())
    on = session.step(frames[1].to_frame())
    late = session.step(_shifted(frames[2].to_frame(), 3.0))
    assert on.reset is None and not on.first_frame
    assert late.reset == runtime.RESET_GAP and late.first_frame


def test_the_rigs_lidar2ego_is_taken_when_a_frame_carries_ego2global(engine, rig, frames):
    import dataclasses

    l2e = np.eye(4)
    l2e[:3, 3] = (0.9, 0.0, 1.8)
    other = np.eye(4)
    other[:3, 3] = (0.5, 0.1, 1.6)  # what dividing ego2global out of lidar2global would give
    e2g = np.eye(4)
    e2g[:3, 3] = (300.0, 900.0, 0.0)
    session = runtime.Session(engine, rig=dataclasses.replace(rig, lidar2ego=l2e))
    result = session.step(_replace(frames[0].to_frame(), ego2global=e2g, lidar2global=e2g @ other))
    assert np.array_equal(result.lidar2ego, l2e)
    assert np.array_equal(result.lidar2global, e2g @ other)


def test_ego_and_global_boxes_follow_the_poses(engine, rig, frames):
    session = runtime.Session(engine, rig=rig)
    f = frames[0]
    result = session.step(runtime.Frame(images=f.images, timestamp=f.timestamp, ego2global=f.ego2global))
    np.testing.assert_allclose(result.lidar2global, f.lidar2global, atol=1e-9)
    centre_h = np.c_[result.boxes[:, :3].astype(np.float64), np.ones(len(result))]
    np.testing.assert_allclose(result.boxes_ego[:, :3], (centre_h @ rig.lidar2ego.T)[:, :3], atol=1e-9)
    np.testing.assert_allclose(result.boxes_global[:, :3], (centre_h @ f.lidar2global.T)[:, :3], atol=1e-6)
    assert result.names == [engine.class_names[i] for i in result.labels]


def test_two_threads_on_one_engine_match_serial_runs(engine, rig):
    seqs = [synthetic_sequence(rig, num_frames=3, seed=s) for s in (10, 11)]

    def run(seq, out):
        session = runtime.Session(engine, rig=rig, bank=runtime.InstanceBankConfig(tracking="official"))
        out.extend(session.step(f.to_frame()) for f in seq)

    serial = [[], []]
    for seq, out in zip(seqs, serial):
        run(seq, out)
    threaded = [[], []]
    workers = [threading.Thread(target=run, args=(seq, out)) for seq, out in zip(seqs, threaded)]
    for w in workers:
        w.start()
    for w in workers:
        w.join()
    for a, b in zip(serial, threaded):
        assert len(a) == len(b) == 3
        for r1, r2 in zip(a, b):
            assert_same_result(r1, r2)


RESTORE_SCRIPT = r"""
import sys, numpy as np, runtime
from runtime.engine import Engine
sys.path.insert(0, sys.argv[4])
from test_golden_parity import golden_frame_input
from model_fixtures import load_frame
session = runtime.Session(Engine(sys.argv[1], threads=1), bank=runtime.InstanceBankConfig(tracking="official"))
session.load(sys.argv[2])
out = {}
for k in (2, 3):
    r = session.step(golden_frame_input(load_frame("A", k)))
    for f in ("boxes", "scores", "cls_scores", "labels", "track_ids"):
        out[f"{k}_{f}"] = getattr(r, f)
np.savez(sys.argv[3], **out)
"""


def test_snapshot_restore_in_a_new_process_continues_bit_identically(exported_model, tmp_path):
    from model_fixtures import exported_model_dir, load_frame
    from test_golden_parity import golden_frame_input

    model_dir = exported_model_dir(exported_model, "A", "custom")
    session = runtime.Session(Engine(model_dir, threads=1), bank=runtime.InstanceBankConfig(tracking="official"))
    for k in (0, 1):
        session.step(golden_frame_input(load_frame("A", k)))
    session.save(tmp_path / "state.npz")
    expected = {k: session.step(golden_frame_input(load_frame("A", k))) for k in (2, 3)}
    tests_dir = str(__import__("pathlib").Path(__file__).parent)
    subprocess.run(
        [
            sys.executable,
            "-c",
            RESTORE_SCRIPT,
            str(model_dir),
            str(tmp_path / "state.npz"),
            str(tmp_path / "restored.npz"),
            tests_dir,
        ],
        check=True,
        cwd=tests_dir + "/..",
    )
    got = np.load(tmp_path / "restored.npz")
    for k, r in expected.items():
        for f in ("boxes", "scores", "cls_scores", "labels", "track_ids"):
            np.testing.assert_array_equal(got[f"{k}_{f}"], getattr(r, f), err_msg=f"frame {k} {f}")


def test_state_dict_of_another_tracking_mode_is_refused(stepped, engine, rig):
    other = runtime.Session(engine, rig=rig, bank=runtime.InstanceBankConfig(tracking="paper"))
    with pytest.raises(ValueError, match=r"^tracking: expected 'paper', got 'official'"):
        other.load_state_dict(stepped.state_dict())


def test_a_rig_without_input_size_takes_the_engines_and_its_first_step_runs():
    """Rig(cameras) with the shipped 128x352 model: the Session takes the manifest's input size."""
    model = runtime.default_model_dir()
    if model is None:
        pytest.skip("this install ships no default model (runtime/models/default)")
    engine = Engine(model, threads=1)
    from runtime.manifest import read_manifest

    manifest_size = tuple(read_manifest(model)["image_size"])
    base = nuscenes_default_rig()  # 256x704, the official size
    rig = runtime.Rig(base.cameras, lidar2ego=base.lidar2ego)
    assert rig.input_size is None
    session = runtime.Session(engine, rig=rig)
    assert session.rig.input_size == manifest_size == (128, 352) and rig.input_size is None
    np.testing.assert_array_equal(session.lidar2img, nuscenes_default_rig(manifest_size).lidar2img())
    frame = synthetic_sequence(base, num_frames=1, seed=3)[0]
    result = session.step(frame.to_frame())
    assert result.first_frame and np.isfinite(result.boxes).all()
    with pytest.raises(ValueError, match=r"^rig.input_size: expected \(128, 352\) \(the engine's\), got \(256, 704\)"):
        runtime.Session(engine, rig=base)  # a size the rig states is still checked
