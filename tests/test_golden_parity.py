"""Parity with the official implementation on the golden data (../shared/golden).

The Session (official tracking) runs on TorchEngine with the golden weights, free-running
across the frames of each set, and is compared with the CUDA-semantics golden outputs
(`frame_k_cudasem.npz`). A teacher-forced head test compares the official pure path
(grid_sample border) with `frame_k.npz` slot by slot (golden README §7.3).
"""

from __future__ import annotations

import numpy as np
import pytest

import export
import runtime
from golden import NUM_FRAMES, bank_state
from model_fixtures import exported_model_dir, golden_model, load_frame, torch


def golden_frame_input(f: dict) -> runtime.Frame:
    return runtime.Frame(
        images=list(f["img_uint8"]),
        lidar2img=f["projection_mat"][0].astype(np.float64),
        timestamp=float(f["timestamp"][0]),
        lidar2global=f["T_global"],
    )


def compare_by_instance_id(result: runtime.Result, ref: dict, atol_box: float, atol_score: float, min_common: int):
    ids, ref_ids = result.track_ids, ref["res_instance_ids"]
    common, ia, ib = np.intersect1d(ids, ref_ids, return_indices=True)
    assert len(common) >= min_common, f"only {len(common)} of {len(ref_ids)} instance ids in common"
    box, ref_box = result.boxes[ia], ref["res_boxes_3d"][ib]
    diff = np.abs(box - ref_box)
    dyaw = np.abs(box[:, 6] - ref_box[:, 6])
    diff[:, 6] = np.minimum(dyaw, 2 * np.pi - dyaw)
    assert diff.max() <= atol_box, (
        f"boxes differ by {diff.max():.3g} (dim {np.unravel_index(diff.argmax(), diff.shape)[1]})"
    )
    assert np.abs(result.scores[ia] - ref["res_scores_3d"][ib]).max() <= atol_score
    np.testing.assert_array_equal(result.labels[ia], ref["res_labels_3d"][ib])
    return len(common), float(diff.max())


# The onnx engines need an export (slow); torch eager runs the golden model directly.
ENGINES = [
    "torch",
    pytest.param("onnx-custom", marks=pytest.mark.slow),
    pytest.param("onnx-gridsample", marks=pytest.mark.slow),
    pytest.param("onnx-custom-fused", marks=pytest.mark.slow),  # com.microsoft.MultiHeadAttention heads
]


def make_engine(kind: str, set_name: str, request):
    """The engine of `kind` on the golden weights; the onnx kinds export through the session cache."""
    if kind == "torch":
        return export.TorchEngine(golden_model(set_name))
    from runtime.engine import Engine

    deformable = kind.split("-")[1]
    attention = "fused" if kind.endswith("-fused") else "plain"
    engine = Engine(
        exported_model_dir(request.getfixturevalue("exported_model"), set_name, deformable, attention), threads=1
    )
    assert engine.manifest.get("attention", "plain") == attention
    uses_op = [g["uses_custom_op"] for g in engine.manifest["graphs"].values()]
    assert any(uses_op) == (deformable == "custom")  # the fallback runs without the library
    return engine


@pytest.mark.parametrize("engine_kind", ENGINES)
@pytest.mark.parametrize("set_name", ["A", "B"])
def test_official_session_matches_cuda_semantics_golden_free_running(set_name, engine_kind, request):
    session = runtime.Session(
        make_engine(engine_kind, set_name, request), bank=runtime.InstanceBankConfig(tracking="official")
    )
    for k in range(NUM_FRAMES[set_name]):
        result = session.step(golden_frame_input(load_frame(set_name, k)))
        ref = load_frame(set_name, k, "_cudasem")
        assert len(result) == 300
        after_unmatched_gap = set_name == "B" and k == 2
        tol = 1e-2 if after_unmatched_gap else 1e-3
        compare_by_instance_id(
            result, ref, atol_box=tol, atol_score=tol if after_unmatched_gap else 1e-4, min_common=295
        )


@pytest.mark.parametrize("k", [0, 1, 2, 3])
def test_teacher_forced_head_matches_official_pure_path(k):
    """Set A, from the stored FPN maps and the stored bank state of frame k-1 (README §7.3)."""
    from export.backbone import flatten_feature_maps

    model = golden_model("A", deformable_impl="gridsample", strict_border=False)
    f = load_frame("A", k)
    bank = runtime.InstanceBank(runtime.InstanceBankConfig(tracking="official"))
    if k > 0:
        prev = load_frame("A", k - 1)
        bank.load_state_dict(bank_state(prev, prev["bank_cached_feature"][0]))
    temporal = bank.get(float(f["timestamp"][0]), f["T_global"])
    feat = flatten_feature_maps([torch.from_numpy(f[f"fpn_{l}"]) for l in range(4)])
    args = (feat, torch.from_numpy(f["projection_mat"]), torch.from_numpy(f["image_wh"]))
    with torch.inference_mode():
        if temporal is None:
            out = model.head(*args, torch.tensor([0.5]))
        else:
            np.testing.assert_allclose(temporal.cached_anchor, f["bank_get_temp_anchor"], atol=1e-4)
            out = model.head(
                *args,
                torch.from_numpy(temporal.time_interval.copy()),
                export.head.TemporalInputs(
                    torch.from_numpy(temporal.cached_feature.copy()),
                    torch.from_numpy(temporal.cached_anchor.copy()),
                    torch.from_numpy(temporal.mask.copy()),
                ),
            )
    out = {key: v.numpy() for key, v in out.items()}
    # Slots whose lineage differs (a swapped pick at the update's top-300 boundary) are excluded.
    keep = np.ones(900, dtype=bool)
    if k > 0:
        ours = torch.topk(torch.from_numpy(out["classification_L0"]).max(-1).values, 300).indices.numpy()[0]
        keep[600:] = ours == f["topk_update_index"][0]
        assert keep.sum() >= 895
    np.testing.assert_allclose(out["classification_L0"], f["classification_L0"], atol=1e-3)
    for layer in range(6):
        np.testing.assert_allclose(out["prediction"][layer][0][keep], f["prediction"][layer][0][keep], atol=1e-3)
    np.testing.assert_allclose(out["classification"][0][keep], f["classification_L5"][0][keep], atol=1e-3)
    np.testing.assert_allclose(out["quality"][0][keep], f["quality_L5"][0][keep], atol=1e-3)
    result = bank.commit(
        float(f["timestamp"][0]),
        f["T_global"],
        temporal,
        instance_feature=out["instance_feature"],
        anchor=out["anchor"],
        classification=out["classification"],
        quality=out["quality"],
    )
    assert bank.next_id == int(f["bank_prev_id"])
    common = np.intersect1d(result.detections.track_ids, f["res_instance_ids"])
    assert len(common) >= 299  # README §7.2: float32 noise may swap one near-tie at the top-300 boundary


def test_encoder_matches_golden_fpn_features():
    model = golden_model("A")
    f = load_frame("A", 0)
    pre = runtime.preprocess.Preprocessor(6, (64, 192))
    img = pre(list(f["img_uint8"]))
    with torch.inference_mode():
        maps = model.feature_maps(torch.from_numpy(img))
    for l in range(4):
        np.testing.assert_allclose(maps[l].numpy(), f[f"fpn_{l}"], atol=1e-4)


def test_paper_tracking_gives_the_official_track_partition_on_set_a(exported_model, request):
    """Algorithm 1 ("paper") and the released code ("official") split the detections with
    confidence >= T into the same tracks over golden set A; only the id numbers differ."""
    engine = make_engine("onnx-custom", "A", request)
    official = runtime.Session(engine, bank=runtime.InstanceBankConfig(tracking="official"))
    paper = runtime.Session(engine, bank=runtime.InstanceBankConfig(tracking="paper", tracking_threshold=0.25))
    pairs = set()
    for k in range(NUM_FRAMES["A"]):
        frame = golden_frame_input(load_frame("A", k))
        r_off, r_pap = official.step(frame), paper.step(frame)
        assert (r_pap.cls_scores >= 0.25).all() and (r_pap.track_ids >= 0).all()
        for box, pid in zip(r_pap.boxes, r_pap.track_ids):
            j = np.flatnonzero((r_off.boxes == box).all(axis=1))
            assert len(j) == 1, "the paper detection is not among the official outputs"
            pairs.add((int(pid), int(r_off.track_ids[j[0]])))
    paper_ids = [p for p, _ in pairs]
    official_ids = [o for _, o in pairs]
    assert len(pairs) >= 20
    assert len(set(paper_ids)) == len(pairs) and len(set(official_ids)) == len(pairs)  # a bijection
    assert sorted(set(paper_ids)) == list(range(len(pairs)))  # compact ids
