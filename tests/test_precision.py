"""Precision modes (fp32 / bf16 / int8) and backends (onnxruntime / openvino / auto).

Fast tests: the plan rules of runtime.backends on hand-made manifests. Slow tests: the
64x192 small model reduced by export.precision.apply_precision (int8 calibrated on a tiny
synthetic nuScenes-layout dataset), loaded by runtime.Engine and compared with fp32. The
bounds are the stated accuracy of each mode (README, "Precision"): relative L2 error of the
encoder's feature maps on a real (calibration-distribution) frame.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from runtime.backends import ACCURACY_BOUNDS, AUTO, Mode, candidate_key, openvino_available, plan_graphs, this_cpu_class

needs_openvino = pytest.mark.skipif(
    not openvino_available(), reason='openvino is not installed (pip install "sparse4d-edge[openvino]")'
)
BOUNDS = {"int8": 0.10, "bf16": 0.02, "openvino-fp32": 1e-5}  # relative L2 of the feature maps vs onnxruntime fp32
# bf16 heads on OpenVINO: relative L2 of the head outputs vs onnxruntime fp32, same fp32 inputs (README, "Precision")
HEAD_BOUNDS = {"anchor": 0.01, "classification": 0.05}


def _manifest(encoder_mode: str = "fp32", metrics: dict | None = None, custom_heads: bool = True) -> dict:
    graph = {
        "file": "x.onnx",
        "external_data": None,
        "sha256": "0" * 64,
        "inputs": {},
        "outputs": {},
        "uses_custom_op": False,
    }
    m = {
        "graphs": {
            "encoder": dict(graph, file="encoder.onnx"),
            "head_first": dict(graph, file="head_first.onnx", uses_custom_op=custom_heads),
            "head_temporal": dict(graph, file="head_temporal.onnx", uses_custom_op=custom_heads),
        }
    }
    if encoder_mode != "fp32":
        enc = {"mode": encoder_mode}
        if encoder_mode == "int8":
            m["graphs"]["encoder"]["file"] = "encoder.int8.onnx"
            enc["fp32"] = dict(graph, file="encoder.onnx")
        if metrics is not None:
            enc["metrics"] = metrics
        m["precision"] = {"encoder": enc}
    return m


def test_plan_defaults_to_the_exact_path():
    plan = plan_graphs(_manifest())
    assert {g: (p.backend, p.mode, p.spec["file"]) for g, p in plan.items()} == {
        "encoder": ("onnxruntime", "fp32", "encoder.onnx"),
        "head_first": ("onnxruntime", "fp32", "head_first.onnx"),
        "head_temporal": ("onnxruntime", "fp32", "head_temporal.onnx"),
    }


def test_auto_never_picks_a_mode_without_metrics_within_bounds():
    for metrics in (
        None,
        {"map_loss": 0.02, "amota_loss": 0.0},
        {"map_loss": 0.0, "amota_loss": 0.011},
        {"map_loss": 0.005},
    ):
        plan = plan_graphs(_manifest("int8", metrics), backend="auto")["encoder"]
        assert (plan.mode, plan.backend, plan.spec["file"]) == ("fp32", "onnxruntime", "encoder.onnx"), metrics
        assert "auto" in plan.note


def test_auto_picks_a_mode_measured_within_bounds():
    within = {k: v / 2 for k, v in ACCURACY_BOUNDS.items()}
    plan = plan_graphs(_manifest("int8", within), backend="auto")["encoder"]
    assert (plan.mode, plan.spec["file"]) == ("int8", "encoder.int8.onnx")
    assert plan.backend == ("openvino" if openvino_available() else "onnxruntime")


def test_int8_folder_runs_int8_and_fp32_on_request():
    m = _manifest("int8")
    assert plan_graphs(m)["encoder"].spec["file"] == "encoder.int8.onnx"
    assert plan_graphs(m, precision="fp32")["encoder"].spec["file"] == "encoder.onnx"
    assert plan_graphs(m, precision="int8")["head_first"].mode == "fp32"  # the heads have no int8 graph


def test_bad_requests_name_the_argument():
    with pytest.raises(ValueError, match=r"^precision: 'int8' needs an int8 export"):
        plan_graphs(_manifest(), precision="int8")
    with pytest.raises(ValueError, match=r"^precision: 'bf16' runs on backend 'openvino'"):
        plan_graphs(_manifest(), backend="onnxruntime", precision="bf16")
    with pytest.raises(ValueError, match=r"^backend: expected one of"):
        plan_graphs(_manifest(), backend="tensorrt")
    with pytest.raises(ValueError, match=r"^precision: expected one of"):
        plan_graphs(_manifest(), precision="fp16")
    # a bf16 folder on onnxruntime runs fp32 (no bf16 CPU kernels there) and says so
    plan = plan_graphs(_manifest("bf16"), backend="onnxruntime")["encoder"]
    assert plan.mode == "fp32" and "no bf16" in plan.note


@needs_openvino
def test_custom_op_graphs_stay_on_onnxruntime_under_openvino():
    plan = plan_graphs(_manifest(), backend="openvino", precision="bf16")
    assert (plan["encoder"].backend, plan["encoder"].mode) == ("openvino", "bf16")
    assert (plan["head_first"].backend, plan["head_first"].mode) == ("onnxruntime", "fp32")
    gs = plan_graphs(_manifest(custom_heads=False), backend="openvino", precision="bf16")
    assert (gs["head_first"].backend, gs["head_first"].mode) == ("onnxruntime", "fp32")  # heads: never OpenVINO


@needs_openvino
def test_bf16_heads_run_on_openvino_whatever_the_encoder_does():
    plan = plan_graphs(_manifest(), head_precision="bf16")
    assert (plan["encoder"].backend, plan["encoder"].mode) == ("onnxruntime", "fp32")
    for g in ("head_first", "head_temporal"):
        assert (plan[g].backend, plan[g].mode, plan[g].spec["file"]) == ("openvino", "bf16", f"{g}.onnx")
    plan = plan_graphs(_manifest("int8"), backend="openvino", head_precision="bf16")
    assert (plan["encoder"].backend, plan["encoder"].mode) == ("openvino", "int8")
    assert (plan["head_temporal"].backend, plan["head_temporal"].mode) == ("openvino", "bf16")
    plan = plan_graphs(_manifest(), backend="openvino", precision="bf16", head_precision="fp32")
    assert (plan["head_first"].backend, plan["head_first"].mode) == ("onnxruntime", "fp32")
    gs = plan_graphs(_manifest(custom_heads=False), head_precision="bf16")  # runs, and says it is the slow path
    assert gs["head_first"].mode == "bf16" and "gridsample export" in gs["head_first"].note
    assert plan_graphs(_manifest(), head_precision="bf16")["head_first"].note == ""


def test_bad_head_precision_requests_name_the_argument(monkeypatch):
    import runtime.backends as backends

    with pytest.raises(ValueError, match=r"^head_precision: expected one of \['fp32', 'bf16'\] or None, got 'int8'"):
        plan_graphs(_manifest(), head_precision="int8")
    monkeypatch.setattr(backends, "openvino_available", lambda: False)
    with pytest.raises(ValueError, match=r"^head_precision: 'bf16' runs the heads on OpenVINO, which is not installed"):
        plan_graphs(_manifest(), head_precision="bf16")
    assert plan_graphs(_manifest(), head_precision="fp32")["head_first"].backend == "onnxruntime"


@needs_openvino
def test_bf16_refused_with_a_clear_message_without_amx(monkeypatch):
    from runtime.backends import openvino as ovb

    monkeypatch.setattr(ovb, "cpu_flags", lambda: {"fpu", "avx2", "avx512f"})
    ok, why = ovb.bf16_support()
    assert not ok and "AMX" in why and "AVX-512 BF16" in why
    with pytest.raises(RuntimeError, match="precision bf16: bf16 needs a CPU with AMX"):
        ovb.OpenVINOGraph("unused.onnx", "bf16")


# ----------------------------------------------------------------------------- slow: real graphs


@pytest.fixture(scope="module")
def calib_dataset(tmp_path_factory):
    from runtime.sim.dataset import write_dataset

    root = tmp_path_factory.mktemp("calib")
    write_dataset(root, scenes=1, frames_per_scene=4, seed=3, val_scenes=0, image_size=(90, 160), progress=False)
    return root


@pytest.fixture(scope="module")
def real_frame(calib_dataset):
    """One network input [1, 6, 3, 64, 192] of the calibration distribution (a later scene seed)."""
    from export.precision import calibration_inputs
    from runtime.sim.dataset import write_dataset

    root = calib_dataset.parent / "held_out"
    write_dataset(root, scenes=1, frames_per_scene=1, seed=4, val_scenes=0, image_size=(90, 160), progress=False)
    return calibration_inputs(root, (64, 192), 6, 1, progress=lambda m: None)[0]


def _reduced(small_model_dir, tmp_path, mode, calib_dataset, log: list | None = None):
    from export.precision import apply_precision

    out = tmp_path / mode
    shutil.copytree(small_model_dir, out)
    entry = apply_precision(out, mode, calib_dataset, 3, progress=(log.append if log is not None else lambda m: None))
    return out, entry


def _rel(a, b):
    return float(np.linalg.norm(a.astype(np.float64) - b) / np.linalg.norm(b.astype(np.float64)))


def test_int8_export_loads_runs_and_stays_within_its_bound(small_model_dir, tmp_path, calib_dataset, real_frame):
    from runtime import Engine
    from runtime.manifest import sha256_of

    log: list[str] = []
    out, entry = _reduced(small_model_dir, tmp_path, "int8", calib_dataset, log)
    m = json.loads((out / "manifest.json").read_text())
    assert m["graphs"]["encoder"]["file"] == "encoder.int8.onnx"
    assert m["files"]["encoder.int8.onnx"] == sha256_of(out / "encoder.int8.onnx")
    assert entry["encoder"]["calibration"]["frames"] == 3
    # 3 asked of a 4-keyframe dataset: all 4 read, the last held out; the log says the number calibrated on
    assert "[precision] 4 calibration frames from" in log[0]
    assert "[precision] int8: calibrating the encoder on 3 frames ..." in log
    assert 0 < entry["encoder"]["accuracy"]["feature_rel_l2"]["onnxruntime"] < BOUNDS["int8"]
    assert entry["encoder"]["quantization"]["weight_bits"] == 7  # the same integers on every x86 class
    ref = Engine(small_model_dir, threads=1).encode(real_frame)
    engine = Engine(out, threads=1)  # verify=True: the new file's SHA-256 is checked
    assert engine.precisions == {"encoder": "int8", "head_first": "fp32", "head_temporal": "fp32"}
    got = engine.encode(real_frame)
    assert 0 < _rel(got, ref) < BOUNDS["int8"]
    # the quantized graph is smaller (int8 weights) and really holds QDQ nodes
    assert (out / "encoder.int8.onnx").stat().st_size < 0.5 * (small_model_dir / "encoder.onnx.data").stat().st_size
    assert np.array_equal(Engine(out, threads=1, mode=Mode("onnxruntime", "fp32")).encode(real_frame), ref)
    # with tuning off, "auto" follows the manifest: an int8 mode without a measured metric loss is not taken
    assert "encoder fp32 (onnxruntime)" in Engine(out, threads=1, mode=AUTO, tune=False).describe()
    # the fp32 heads run on the int8 features
    from export.config import Sparse4DConfig
    from export.onnx_export import example_inputs

    x = example_inputs(Sparse4DConfig(image_size=(64, 192)))
    heads = engine.head_first(got, x["projection_mat"], x["image_wh"])
    assert all(np.isfinite(v).all() for v in heads.values())
    if openvino_available():
        ov = Engine(out, threads=1, mode=Mode("openvino", None, None))
        assert ov.backends["encoder"] == "openvino"
        assert 0 < _rel(ov.encode(real_frame), ref) < BOUNDS["int8"]


@needs_openvino
def test_bf16_and_openvino_fp32_within_their_bounds(small_model_dir, tmp_path, calib_dataset, real_frame):
    from runtime import Engine
    from runtime.backends.openvino import bf16_support

    ref = Engine(small_model_dir, threads=1).encode(real_frame)
    assert (
        _rel(Engine(small_model_dir, threads=1, mode=Mode("openvino", None, None)).encode(real_frame), ref)
        < BOUNDS["openvino-fp32"]
    )
    if not bf16_support()[0]:
        pytest.skip(f"bf16: {bf16_support()[1]}")
    out, entry = _reduced(small_model_dir, tmp_path, "bf16", calib_dataset)
    assert entry["encoder"]["mode"] == "bf16"
    assert 0 < entry["encoder"]["accuracy"]["feature_rel_l2"]["openvino"] < BOUNDS["bf16"]
    engine = Engine(out, threads=1, mode=Mode("openvino", None, None))
    assert engine.precisions["encoder"] == "bf16" and engine.backends["head_first"] == "onnxruntime"
    assert 0 < _rel(engine.encode(real_frame), ref) < BOUNDS["bf16"]
    # the same folder on onnxruntime is the exact fp32 path
    assert np.array_equal(Engine(out, threads=1).encode(real_frame), ref)


@needs_openvino
def test_bf16_heads_within_their_bound_deterministic_and_torch_free_kernel(small_model_dir, real_frame):
    """Engine(mode=Mode("onnxruntime", None, "bf16")): both heads on OpenVINO in bf16, their deformable aggregation in
    fp32 through the library's kernel (an OpenVINO custom op); the same fp32 inputs give outputs within
    HEAD_BOUNDS of onnxruntime fp32, bitwise the same for 1 and 2 threads."""
    from runtime import Engine
    from runtime.backends.openvino import bf16_support

    if not bf16_support()[0]:
        pytest.skip(f"bf16: {bf16_support()[1]}")
    from export.config import Sparse4DConfig
    from export.onnx_export import example_inputs

    ref = Engine(small_model_dir, threads=1)
    one, two = (Engine(small_model_dir, threads=t, mode=Mode("onnxruntime", None, "bf16")) for t in (1, 2))
    assert one.backends == {"encoder": "onnxruntime", "head_first": "openvino", "head_temporal": "openvino"}
    assert "head_first bf16 (openvino)" in one.describe()
    x = example_inputs(Sparse4DConfig(image_size=(64, 192)))
    feat = ref.encode(real_frame)
    first = [e.head_first(feat, x["projection_mat"], x["image_wh"]) for e in (ref, one, two)]
    cached = (
        first[0]["instance_feature"][:, : ref.num_temp_instances],
        first[0]["anchor"][:, : ref.num_temp_instances],
    )
    args = (feat, x["projection_mat"], x["image_wh"], *cached, x["mask"], x["time_interval"])
    temporal = [e.head_temporal(*args) for e in (ref, one, two)]
    for want, got, got2 in (first, temporal):
        # The temporal head's first num_temp_instances rows are the cached instances, slot for slot; the
        # rest are the fresh anchors it selects by score, which an untrained model ranks in near-ties.
        rows = slice(None) if want is first[0] else slice(0, ref.num_temp_instances)
        for key, bound in HEAD_BOUNDS.items():
            err = _rel(got[key][:, rows], want[key][:, rows])
            assert 0 < err < bound, key
        assert all(np.array_equal(got[k], got2[k]) for k in got)


@needs_openvino
def test_custom_op_on_openvino_refuses_bad_inputs_with_the_kernel_message(tmp_path):
    """A one-node graph of sparse4d::DeformableAggregation on OpenVINO: the kernel's result for valid
    inputs, and the kernel's own refusal (a ValueError naming the input) for invalid ones."""
    onnx = pytest.importorskip("onnx", reason="the graph is built with onnx (the test extra)")
    from onnx import TensorProto, helper

    from runtime._custom_ops import deformable_aggregation
    from runtime.backends.openvino import OpenVINOGraph

    rng = np.random.default_rng(5)
    K, L, C, G, A, P = 2, 2, 16, 4, 3, 2
    shape = np.array([[[4, 5], [2, 3]]] * K, np.int32)
    start = np.array([[0, 20], [26, 46]], np.int32)
    x = [
        rng.standard_normal((1, 52, C), np.float32),
        shape,
        start,
        rng.uniform(0, 1, (1, A, P, K, 2)).astype(np.float32),
        rng.standard_normal((1, A, P, K, L, G)).astype(np.float32),
    ]
    names = ("mc_ms_feat", "spatial_shape", "scale_start_index", "sampling_location", "weights")
    types = (TensorProto.FLOAT, TensorProto.INT32, TensorProto.INT32, TensorProto.FLOAT, TensorProto.FLOAT)
    inputs = [helper.make_tensor_value_info(n, t, list(a.shape)) for n, t, a in zip(names, types, x)]
    node = helper.make_node("DeformableAggregation", list(names), ["output"], domain="sparse4d")
    out = helper.make_tensor_value_info("output", TensorProto.FLOAT, None)
    graph = helper.make_graph([node], "g", inputs, [out])
    opsets = [helper.make_opsetid("", 17), helper.make_opsetid("sparse4d", 1)]
    onnx.save(helper.make_model(graph, ir_version=8, opset_imports=opsets), tmp_path / "op.onnx")
    g = OpenVINOGraph(tmp_path / "op.onnx", "fp32", 2, custom_op=True)
    got = g.run(None, dict(zip(names, x)))[0]
    assert got.shape == (1, A, C) and np.abs(got).max() > 0
    assert got.tobytes() == deformable_aggregation(*x).tobytes()
    x[2] = start + np.array([[0, 0], [0, 1]], np.int32)  # the last map one row past the end
    with pytest.raises(ValueError, match=r"op.onnx: DeformableAggregation: input 'scale_start_index' \[1, 1\] must"):
        g.run(None, dict(zip(names, x)))


# ----------------------------------------------------------------------------- int8 calibration: frames and memory


def test_calibration_phrase_says_what_the_calibration_runs_on():
    from export.precision import calibration_phrase

    assert calibration_phrase(8, 8, 9) == "8 frames"
    assert calibration_phrase(8, 8, 9, groups=6) == "8 frames (48 encoder inputs: 6 camera groups a frame)"
    assert calibration_phrase(7, 8, 8) == (
        "7 frames (8 asked, but the dataset gave 8 keyframes, one of them held out for the accuracy check)"
    )
    assert calibration_phrase(1, 8, 1) == (
        "1 frame (8 asked, but the dataset gave 1 keyframe, also used for the accuracy check)"
    )


def test_default_calibration_data_holds_the_frames_asked_for_and_the_help_says_so():
    """The default (synthetic) data gives --calibration-frames N plus the held-out frame: it
    once held 8 keyframes, so the default 8 calibrated on 7 while the help said 8."""
    pytest.importorskip("cv2", reason="the synthetic dataset is drawn with OpenCV")
    from export.cli import build_parser
    from export.precision import CALIBRATION_FRAMES, calibration_inputs

    lines: list[str] = []
    frames = calibration_inputs(None, (32, 96), 6, CALIBRATION_FRAMES + 1, progress=lines.append)
    assert len(frames) == CALIBRATION_FRAMES + 1 == 9
    assert all(x.shape == (1, 6, 3, 32, 96) and x.dtype == np.float32 for x in frames)
    assert lines[-1].startswith("[precision] 9 calibration frames from ")
    parser = build_parser()
    assert parser.parse_args(["--random-init"]).calibration_frames == CALIBRATION_FRAMES
    action = next(a for a in parser._actions if a.dest == "calibration_frames")
    assert f"(default {CALIBRATION_FRAMES};" in action.help and "held out" in action.help


def _encoder_like_graph(path, cams: int = 2, h: int = 16, w: int = 32, c: int = 8) -> None:
    """A standard-op graph shaped like the encoder: img [1, cams, 3, h, w] -> feature
    [1, cams * h * w, c] through convolutions, a residual Add, a MaxPool and a Resize (a few
    dozen calibrated tensors)."""
    onnx = pytest.importorskip("onnx", reason="the graph is built with onnx (the test extra)")
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(5)

    def const(name, value):
        return numpy_helper.from_array(np.asarray(value), name)

    inits = [
        const("w1", rng.normal(0, 0.5, (c, 3, 3, 3)).astype(np.float32)),
        const("w2", rng.normal(0, 0.2, (c, c, 3, 3)).astype(np.float32)),
        const("w3", rng.normal(0, 0.3, (c, c, 1, 1)).astype(np.float32)),
        const("b1", rng.normal(0, 0.1, c).astype(np.float32)),
        const("to_images", np.array([cams, 3, h, w], np.int64)),
        const("to_rows", np.array([1, cams, c, h * w], np.int64)),
        const("to_feature", np.array([1, cams * h * w, c], np.int64)),
        const("scales", np.array([1, 1, 2, 2], np.float32)),
    ]
    N = helper.make_node
    nodes = [
        N("Reshape", ["img", "to_images"], ["x"]),
        N("Conv", ["x", "w1", "b1"], ["c1"], pads=[1, 1, 1, 1]),
        N("Relu", ["c1"], ["r1"]),
        N("Conv", ["r1", "w2"], ["c2"], pads=[1, 1, 1, 1]),
        N("Add", ["c2", "r1"], ["s2"]),
        N("Relu", ["s2"], ["r2"]),
        N("MaxPool", ["r2"], ["p"], kernel_shape=[2, 2], strides=[2, 2]),
        N("Conv", ["p", "w3"], ["c3"]),
        N("Relu", ["c3"], ["r3"]),
        N("Resize", ["r3", "", "scales"], ["u"], mode="nearest"),
        N("Add", ["u", "r2"], ["s3"]),
        N("Reshape", ["s3", "to_rows"], ["rows"]),
        N("Transpose", ["rows"], ["t"], perm=[0, 1, 3, 2]),
        N("Reshape", ["t", "to_feature"], ["feature"]),
    ]
    graph = helper.make_graph(
        nodes,
        "encoder_like",
        [helper.make_tensor_value_info("img", TensorProto.FLOAT, [1, cams, 3, h, w])],
        [helper.make_tensor_value_info("feature", TensorProto.FLOAT, [1, cams * h * w, c])],
        inits,
    )
    onnx.save(helper.make_model(graph, ir_version=8, opset_imports=[helper.make_opsetid("", 18)]), path)


def test_low_memory_int8_calibration_writes_the_same_file_bit_for_bit(tmp_path):
    """quantize_int8's default (the calibration session in graph order, each tensor freed once
    reduced) writes the very file of onnxruntime's own calibration, and that file depends on
    every frame (so a dropped or half-merged frame would show)."""
    from export.precision import quantize_int8

    fp32 = tmp_path / "encoder.onnx"
    _encoder_like_graph(fp32)
    rng = np.random.default_rng(0)
    # the last frame has the widest ranges: calibrating without it gives another file
    frames = [rng.normal(0, scale, (1, 2, 3, 16, 32)).astype(np.float32) for scale in (1.0, 0.5, 3.0)]
    quantize_int8(fp32, tmp_path / "lean.onnx", frames)
    quantize_int8(fp32, tmp_path / "onnxruntime.onnx", frames, low_memory=False)
    quantize_int8(fp32, tmp_path / "two_frames.onnx", frames[:2])
    lean = (tmp_path / "lean.onnx").read_bytes()
    assert lean == (tmp_path / "onnxruntime.onnx").read_bytes()
    assert lean != (tmp_path / "two_frames.onnx").read_bytes()
    import onnx

    ops = {n.op_type for n in onnx.load(tmp_path / "lean.onnx").graph.node}
    assert {"QuantizeLinear", "DequantizeLinear", "Conv"} <= ops


def test_int8_calibration_session_runs_in_graph_order_only_while_asked(tmp_path):
    """The low-memory path sets the calibration session's execution order (the default order
    keeps all of a frame's intermediate tensors alive) and restores onnxruntime's own after."""
    import onnxruntime as ort
    from onnxruntime.quantization import CalibrationMethod, create_calibrator

    from export.precision import _calibration_in_graph_order

    fp32 = tmp_path / "encoder.onnx"
    _encoder_like_graph(fp32)

    def order() -> ort.ExecutionOrder:
        calibrator = create_calibrator(
            fp32, augmented_model_path=str(tmp_path / "augmented.onnx"), calibrate_method=CalibrationMethod.MinMax
        )
        return calibrator.infer_session.get_session_options().execution_order

    with _calibration_in_graph_order():
        assert order() == ort.ExecutionOrder.PRIORITY_BASED
    assert order() == ort.ExecutionOrder.DEFAULT


def test_export_cli_refuses_bad_calibration_arguments(tmp_path, capsys):
    pytest.importorskip("torch", reason="the export CLI needs the export extra (torch)")
    from export.cli import main

    assert (
        main(
            [
                "--random-init",
                "--out",
                str(tmp_path / "m"),
                "--precision",
                "int8",
                "--calibration",
                str(tmp_path / "none"),
            ]
        )
        == 2
    )
    assert "--calibration: no such dataset folder" in capsys.readouterr().err
    assert (
        main(["--random-init", "--out", str(tmp_path / "m"), "--precision", "int8", "--calibration-frames", "0"]) == 2
    )
    assert "--calibration-frames: expected >= 1, got 0" in capsys.readouterr().err


def test_memory_arena_off_gives_the_same_outputs_bit_for_bit(small_model_dir, real_frame):
    from runtime import Engine

    on, off = Engine(small_model_dir, threads=1), Engine(small_model_dir, threads=1, memory_arena=False)
    a, b = on.encode(real_frame), off.encode(real_frame)
    assert np.array_equal(a, b)
    from export.config import Sparse4DConfig
    from export.onnx_export import example_inputs

    x = example_inputs(Sparse4DConfig(image_size=(64, 192)))
    ha, hb = (e.head_first(a, x["projection_mat"], x["image_wh"]) for e in (on, off))
    assert all(np.array_equal(ha[k], hb[k]) for k in ha)


def test_recorded_metrics_decide_what_auto_runs(tmp_path):
    from export.precision import record_metrics

    m = _manifest("int8")
    (tmp_path / "manifest.json").write_text(json.dumps(m))
    record_metrics(tmp_path, "encoder", 0.004, 0.02, source="sparse4d-eval val")  # AMOTA over the bound
    m = json.loads((tmp_path / "manifest.json").read_text())
    assert plan_graphs(m, backend="auto")["encoder"].mode == "fp32"
    record_metrics(tmp_path, "encoder", 0.004, 0.009)
    m = json.loads((tmp_path / "manifest.json").read_text())
    assert plan_graphs(m, backend="auto")["encoder"].mode == "int8"
    with pytest.raises(ValueError, match=r"precision.head_first: expected a reduced mode"):
        record_metrics(tmp_path, "head_first", 0.0, 0.0)
    with pytest.raises(ValueError, match=r"^map_loss: expected a finite number"):
        record_metrics(tmp_path, "encoder", float("nan"), 0.0)


def K(mode: str) -> str:
    """The manifest key of a candidate measured on this machine's CPU class."""
    return candidate_key(mode, this_cpu_class())


FAKE_FLAGS = {  # one /proc/cpuinfo flag set per ISA class (runtime.cpuinfo.isa_class)
    "AVX2": {"sse2", "fma", "avx2"},
    "AVX2+VNNI": {"sse2", "fma", "avx2", "avx_vnni"},
    "AVX-512": {"sse2", "avx2", "avx512f"},
    "AVX-512+BF16/VNNI": {"sse2", "avx2", "avx512f", "avx512_vnni", "avx512_bf16"},
    "AMX": {"sse2", "avx2", "avx512f", "avx512_bf16", "amx_tile", "amx_bf16", "amx_int8"},
}


@pytest.mark.parametrize("cls", list(FAKE_FLAGS))
def test_auto_uses_only_the_candidates_measured_on_this_cpu_class(tmp_path, cls):
    """An int8 folder with ort-int8 measured on AVX2 and ov-int8 on AMX, and a fp32 folder with ov-bf16
    measured on AMX: each fake CPU gets only its own class's candidate; a class with none runs fp32 and
    the plan's note says why."""
    from export.precision import record_metrics
    from runtime.cpuinfo import isa_class

    cpu = isa_class(FAKE_FLAGS[cls])
    assert cpu == cls
    (tmp_path / "manifest.json").write_text(json.dumps(_manifest("int8")))
    record_metrics(tmp_path, "encoder", 0.004, 0.0, candidate="ort-int8", frame_speedup=1.5, isa_class="AVX2")
    record_metrics(tmp_path, "encoder", 0.003, 0.0, candidate="ov-int8", frame_speedup=3.0, isa_class="AMX")
    m = json.loads((tmp_path / "manifest.json").read_text())
    assert set(m["precision"]["encoder"]["measured"]) == {"ort-int8@AVX2", "ov-int8@AMX"}  # both kept
    plan = plan_graphs(m, backend="auto", cpu_class=cpu)["encoder"]
    if cpu == "AVX2":
        assert (plan.backend, plan.mode) == ("onnxruntime", "int8") and "ort-int8" in plan.note
    elif cpu == "AMX" and openvino_available():
        assert (plan.backend, plan.mode) == ("openvino", "int8") and "ov-int8" in plan.note
    else:  # the recorded int8 has no metrics of its own: fp32
        assert plan.mode == "fp32"
    (tmp_path / "manifest.json").write_text(json.dumps(_manifest("fp32")))
    record_metrics(tmp_path, "encoder", 0.001, 0.0, candidate="ov-bf16", frame_speedup=2.0, isa_class="AMX")
    m = json.loads((tmp_path / "manifest.json").read_text())
    plan = plan_graphs(m, backend="auto", cpu_class=cpu)["encoder"]
    if cpu == "AMX":
        assert plan.mode == ("bf16" if _bf16_here() else "fp32")
    else:
        assert (plan.backend, plan.mode) == ("onnxruntime", "fp32")
        assert f"no candidate was measured on this CPU class ({cpu})" in plan.note and "AMX: ov-bf16" in plan.note
    # an explicit backend ignores the candidates and says nothing of them
    assert plan_graphs(m, backend="onnxruntime", cpu_class=cpu)["encoder"].note == ""


def _bf16_here() -> bool:
    if not openvino_available():
        return False
    from runtime.backends.openvino import bf16_support

    return bf16_support()[0]


def test_auto_runs_the_fastest_measured_candidate_within_bounds(tmp_path):
    """Candidates measured per backend: auto takes the largest frame speedup among those within the
    bounds and runnable here; one over the bounds is never taken, however fast."""
    from export.precision import record_metrics

    (tmp_path / "manifest.json").write_text(json.dumps(_manifest("int8")))
    record_metrics(tmp_path, "encoder", 0.02, 0.0, candidate="ov-int8", frame_speedup=9.0)  # mAP over the bound
    record_metrics(tmp_path, "encoder", 0.001, 0.005, candidate="ov-bf16", frame_speedup=2.2)
    record_metrics(tmp_path, "encoder", 0.004, 0.0, candidate="ort-int8", frame_speedup=1.9)
    m = json.loads((tmp_path / "manifest.json").read_text())
    assert set(m["precision"]["encoder"]["measured"]) == {K("ov-int8"), K("ov-bf16"), K("ort-int8")}
    plan = plan_graphs(m, backend="auto")["encoder"]
    if _bf16_here():
        assert (plan.backend, plan.mode, plan.spec["file"]) == ("openvino", "bf16", "encoder.onnx")
        assert "ov-bf16" in plan.note and "2.20x" in plan.note
    else:  # no OpenVINO or no bf16 CPU: the onnxruntime int8 candidate is the fastest runnable one
        assert (plan.backend, plan.mode, plan.spec["file"]) == ("onnxruntime", "int8", "encoder.int8.onnx")
    # The heads are never reduced, and an explicit backend ignores the candidates.
    assert plan_graphs(m, backend="auto")["head_temporal"].mode == "fp32"
    assert plan_graphs(m, backend="onnxruntime")["encoder"].mode == "int8"  # the folder's recorded mode
    # Only the over-bound candidate left: auto falls back to the recorded mode's rule (no metrics: fp32).
    for name in ("ov-bf16", "ort-int8"):
        del m["precision"]["encoder"]["measured"][K(name)]
    assert plan_graphs(m, backend="auto")["encoder"].mode == "fp32"


def test_auto_takes_bf16_heads_only_from_a_measured_frame_mode(tmp_path):
    """A "+bf16heads" candidate runs the heads in bf16 on OpenVINO when it is the fastest within the
    bounds; over the bounds it is never taken, and an explicit head_precision overrides it."""
    from export.precision import record_metrics

    (tmp_path / "manifest.json").write_text(json.dumps(_manifest("fp32")))
    record_metrics(tmp_path, "encoder", 0.001, 0.002, candidate="ov-bf16", frame_speedup=1.8)
    record_metrics(tmp_path, "encoder", 0.003, 0.004, candidate="ov-bf16+bf16heads", frame_speedup=2.6)
    m = json.loads((tmp_path / "manifest.json").read_text())
    assert m["precision"]["encoder"]["measured"][K("ov-bf16+bf16heads")]["heads"] == "bf16"
    assert m["precision"]["encoder"]["measured"][K("ov-bf16")]["heads"] == "fp32"
    plan = plan_graphs(m, backend="auto")
    if _bf16_here():
        assert {g: (p.backend, p.mode) for g, p in plan.items()} == {
            "encoder": ("openvino", "bf16"),
            "head_first": ("openvino", "bf16"),
            "head_temporal": ("openvino", "bf16"),
        }
        assert "ov-bf16+bf16heads" in plan["encoder"].note and "ov-bf16+bf16heads" in plan["head_first"].note
        forced = plan_graphs(m, backend="auto", head_precision="fp32")
        assert (forced["head_first"].backend, forced["head_first"].mode) == ("onnxruntime", "fp32")
    else:  # no bf16 here: neither candidate runs, and the heads stay fp32
        assert all((p.backend, p.mode) == ("onnxruntime", "fp32") for p in plan.values())
    m["precision"]["encoder"]["measured"][K("ov-bf16+bf16heads")]["map_loss"] = 0.011  # now over the bound
    plan = plan_graphs(m, backend="auto")
    assert (plan["head_first"].backend, plan["head_first"].mode) == ("onnxruntime", "fp32")
    assert plan["encoder"].mode == ("bf16" if _bf16_here() else "fp32")


def test_candidate_records_are_checked(tmp_path):
    from export.precision import record_metrics

    (tmp_path / "manifest.json").write_text(json.dumps(_manifest("fp32")))
    with pytest.raises(ValueError, match=r"ort-int8 needs an int8 export"):
        record_metrics(tmp_path, "encoder", 0.0, 0.0, candidate="ort-int8", frame_speedup=2.0)
    with pytest.raises(ValueError, match=r"^candidate: expected one of"):
        record_metrics(tmp_path, "encoder", 0.0, 0.0, candidate="tensorrt-fp8", frame_speedup=2.0)
    with pytest.raises(ValueError, match=r"^frame_speedup: expected a positive number"):
        record_metrics(tmp_path, "encoder", 0.0, 0.0, candidate="ov-bf16", frame_speedup=0.0)
    entry = record_metrics(tmp_path, "encoder", 0.0, 0.001, candidate="ov-bf16", frame_speedup=2.0)
    assert entry["mode"] == "fp32" and entry["measured"][K("ov-bf16")]["precision"] == "bf16"
    assert entry["measured"][K("ov-bf16")]["isa_class"] == this_cpu_class()


@needs_openvino
@pytest.mark.slow
@pytest.mark.parametrize("set_name", ["A", "B"])
def test_openvino_fp32_encoder_meets_the_golden_parity_criteria(set_name, exported_model):
    """The OpenVINO fp32 encoder (custom-op heads on onnxruntime) passes the same golden check as
    onnxruntime fp32 (tests/test_golden_parity.py: official tracking, CUDA-semantics outputs)."""
    pytest.importorskip("torch", reason="the golden export needs the export extra (torch)")
    import runtime
    from golden import NUM_FRAMES
    from model_fixtures import exported_model_dir, load_frame
    from test_golden_parity import compare_by_instance_id, golden_frame_input

    engine = runtime.Engine(
        exported_model_dir(exported_model, set_name, "custom"), threads=1, mode=Mode("openvino", "fp32")
    )
    assert engine.backends["encoder"] == "openvino" and engine.precisions["encoder"] == "fp32"
    session = runtime.Session(engine, bank=runtime.InstanceBankConfig(tracking="official"))
    for k in range(NUM_FRAMES[set_name]):
        result = session.step(golden_frame_input(load_frame(set_name, k)))
        gap = set_name == "B" and k == 2
        compare_by_instance_id(
            result,
            load_frame(set_name, k, "_cudasem"),
            atol_box=1e-2 if gap else 1e-3,
            atol_score=1e-2 if gap else 1e-4,
            min_common=295,
        )


@pytest.mark.slow
def test_metrics_per_mode_run_each_mode_and_record_the_candidates(exported_model, tmp_path, monkeypatch):
    """benchmarks/precision.py --metrics-model: sparse4d-run runs once per mode with that mode's
    backend and precision, the losses are fp32's metric minus the mode's, and --record writes
    the candidates that ran the model folder itself (the int8 one ran a twin: not recorded)."""
    pytest.importorskip("torch", reason="the int8 twin is made by export.precision (export extra)")
    from benchmarks import precision as bench
    from runtime.apps import eval as eval_app
    from runtime.sim.dataset import write_dataset

    model = tmp_path / "model"
    shutil.copytree(exported_model("--config", "micro", "--random-init"), model)
    data = tmp_path / "syn"
    write_dataset(data, scenes=2, frames_per_scene=2, seed=5, val_scenes=1, image_size=(90, 160), progress=False)
    fake = {"ort-fp32": (0.30, 0.20), "ort-int8": (0.295, 0.19), "ov-bf16": (0.299, 0.20)}

    def evaluate(dataset, results, tracking, out_dir, plots=True):  # the devkit is not what is tested here
        mode = out_dir.parent.name
        assert results.is_file() and tracking.is_file()
        return {"detection": {"mAP": fake[mode][0], "NDS": 0.4}, "tracking": {"AMOTA": fake[mode][1]}}

    monkeypatch.setattr(eval_app, "evaluate", evaluate)
    modes = "ort-fp32,ort-int8" + (",ov-bf16" if _bf16_here() else "")
    out = tmp_path / "res.json"
    argv = ["--work", str(tmp_path / "w"), "--threads", "1", "--modes", modes, "--no-accuracy", "--frames", "1"]
    argv += ["--metrics-model", str(model), "--data", str(data), "--split", "val", "--record", "--json", str(out)]
    assert bench.main(argv) == 0
    res = json.loads(out.read_text())
    for mode in modes.split(","):
        run_json = json.loads((tmp_path / "w" / "metrics" / mode / "run.json").read_text())
        assert (run_json["backend"], run_json["precision"]) == bench.MODES[mode][:2]
        assert run_json["head_precision"] == bench.MODES[mode].head_precision
        r = res["metrics"][mode]
        assert r["map_loss"] == pytest.approx(fake["ort-fp32"][0] - fake[mode][0])
        assert r["amota_loss"] == pytest.approx(fake["ort-fp32"][1] - fake[mode][1])
    assert res["metrics"]["ort-int8"]["model_dir"] != str(model.resolve())
    measured = (json.loads((model / "manifest.json").read_text()).get("precision") or {}).get("encoder", {})
    assert set(measured.get("measured", {})) == ({K("ov-bf16")} if _bf16_here() else set())
    assert res["recorded"] == sorted(k.split("@")[0] for k in measured.get("measured", {}))
