"""This CPU's attainable GEMM throughput per precision, through the runtimes the encoder runs on, and
how much of it the encoder reaches (a benchmark, never a test).

    python -m benchmarks.roofline --threads 2 [--size 2048] [--model DIR] [--json OUT.json]

- fp32: one MatMul [n, n] x [n, n] on onnxruntime (MLAS);
- int8: the better of one MatMulInteger (uint8 x int8 -> int32) and one QDQ 1x1 convolution (512 channels,
  64x64, 7-bit weights, which onnxruntime fuses into QLinearConv, the kernel of the encoder's convolutions)
  on onnxruntime (VNNI where the CPU has it, AMX on Sapphire Rapids);
- bf16: the fp32 MatMul on OpenVINO with a bf16 inference hint (AMX or AVX-512 BF16 CPUs only).
Each is the best of --repeats timed runs after a warm-up, in GFLOP/s (int8: GOP/s), with the given
threads. With --model, the encoder's arithmetic (encoder_gflop: every Conv, MatMul and Gemm of its
ONNX graph, from the inferred shapes) is printed, and sparse4d-fps --roofline divides each
contender's encoder time into it: the encoder's achieved rate as a share of its precision's roofline.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks import cpu_line, environment, table


def _matmul_model(n: int, integer: bool):
    import onnx
    from onnx import TensorProto, helper

    if integer:
        a = helper.make_tensor_value_info("a", TensorProto.UINT8, [n, n])
        b = helper.make_tensor_value_info("b", TensorProto.INT8, [n, n])
        y = helper.make_tensor_value_info("y", TensorProto.INT32, [n, n])
        node = helper.make_node("MatMulInteger", ["a", "b"], ["y"])
    else:
        a = helper.make_tensor_value_info("a", TensorProto.FLOAT, [n, n])
        b = helper.make_tensor_value_info("b", TensorProto.FLOAT, [n, n])
        y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [n, n])
        node = helper.make_node("MatMul", ["a", "b"], ["y"])
    graph = helper.make_graph([node], "gemm", [a, b], [y])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model


def _qdq_conv_model(c: int, hw: int):
    """A QDQ 1x1 convolution [1, c, hw, hw] -> [1, c, hw, hw], uint8 activations and per-channel int8 weights with
    7-bit range, as export.precision writes the encoder's convolutions: onnxruntime fuses it into QLinearConv."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(1)
    w = rng.integers(-63, 64, (c, c, 1, 1), dtype=np.int8)
    inits = [
        numpy_helper.from_array(np.array(0.05, np.float32), "s_x"),
        numpy_helper.from_array(np.array(128, np.uint8), "z_x"),
        numpy_helper.from_array(w, "w_q"),
        numpy_helper.from_array(np.full(c, 0.01, np.float32), "s_w"),
        numpy_helper.from_array(np.zeros(c, np.int8), "z_w"),
        numpy_helper.from_array(np.array(0.5, np.float32), "s_y"),
        numpy_helper.from_array(np.array(128, np.uint8), "z_y"),
    ]
    nodes = [
        helper.make_node("QuantizeLinear", ["x", "s_x", "z_x"], ["xq"]),
        helper.make_node("DequantizeLinear", ["xq", "s_x", "z_x"], ["xd"]),
        helper.make_node("DequantizeLinear", ["w_q", "s_w", "z_w"], ["wd"], axis=0),
        helper.make_node("Conv", ["xd", "wd"], ["yc"]),
        helper.make_node("QuantizeLinear", ["yc", "s_y", "z_y"], ["yq"]),
        helper.make_node("DequantizeLinear", ["yq", "s_y", "z_y"], ["y"]),
    ]
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, c, hw, hw])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, c, hw, hw])
    model = helper.make_model(
        helper.make_graph(nodes, "qdq_conv", [x], [y], inits), opset_imports=[helper.make_opsetid("", 13)]
    )
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model


def _best(fn, repeats: int) -> float:
    fn()  # warm-up: first-run allocations and packing
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def measure(threads: int, n: int = 2048, repeats: int = 5) -> dict[str, float | None]:
    """{"fp32", "int8", "bf16"} -> attainable GFLOP/s (GOP/s for int8) of an n x n x n GEMM; None where
    this machine cannot run that precision (bf16 without OpenVINO or without a bf16 CPU)."""
    import onnxruntime as ort

    rng = np.random.default_rng(0)
    flop = 2.0 * n**3
    so = ort.SessionOptions()
    so.intra_op_num_threads, so.inter_op_num_threads = threads, 1
    out: dict[str, float | None] = {}
    x = rng.standard_normal((n, n), dtype=np.float32)
    s = ort.InferenceSession(_matmul_model(n, False).SerializeToString(), so, providers=["CPUExecutionProvider"])
    out["fp32"] = flop / _best(lambda: s.run(None, {"a": x, "b": x}), repeats) / 1e9
    a8 = rng.integers(0, 256, (n, n), dtype=np.uint8)
    b8 = rng.integers(-128, 128, (n, n), dtype=np.int8)
    s8 = ort.InferenceSession(_matmul_model(n, True).SerializeToString(), so, providers=["CPUExecutionProvider"])
    out["int8"] = flop / _best(lambda: s8.run(None, {"a": a8, "b": b8}), repeats) / 1e9
    # The encoder's int8 convolutions run as QLinearConv, whose kernel outpaces MatMulInteger's: the better of the two.
    c, hw = 512, 64
    xc = rng.standard_normal((1, c, hw, hw), dtype=np.float32)
    sc = ort.InferenceSession(_qdq_conv_model(c, hw).SerializeToString(), so, providers=["CPUExecutionProvider"])
    conv = 2.0 * c * c * hw * hw / _best(lambda: sc.run(None, {"x": xc}), repeats) / 1e9
    out["int8_matmulinteger"], out["int8_qlinearconv"] = out["int8"], conv
    out["int8"] = max(float(out["int8"] or 0.0), conv)
    out["bf16"] = None
    try:
        import openvino as ov

        from runtime.backends.openvino import bf16_support

        if bf16_support()[0]:
            core = ov.Core()
            model = core.read_model(_matmul_model(n, False).SerializeToString(), b"")
            cfg = {"INFERENCE_PRECISION_HINT": "bf16", "INFERENCE_NUM_THREADS": threads}
            req = core.compile_model(model, "CPU", cfg).create_infer_request()
            out["bf16"] = flop / _best(lambda: req.infer({0: x, 1: x}), repeats) / 1e9
    except ImportError:
        pass
    return out


def encoder_gflop(onnx_path) -> float:
    """GFLOP of one run of an ONNX graph's Conv, MatMul and Gemm nodes (2 x multiply-adds), from the
    shapes onnx infers (the encoder's batch is the rig's cameras; benchmarks.opcount counts)."""
    from benchmarks.opcount import count_graph

    return count_graph(onnx_path).flops / 1e9


def main(argv=None) -> int:
    from runtime.apps import positive_int

    p = argparse.ArgumentParser(prog="python -m benchmarks.roofline", description=__doc__.split("\n\n")[0])
    p.add_argument("--threads", type=positive_int, default=2, help="threads of every runtime")
    p.add_argument("--size", type=int, default=2048, help="n of the n x n x n GEMM")
    p.add_argument("--repeats", type=int, default=5, help="timed runs (the best counts)")
    p.add_argument("--model", default=None, help="also print this model folder's encoder GFLOP")
    p.add_argument("--json", default=None, help="write the results here")
    args = p.parse_args(argv)
    env = environment(args.threads)
    roof = measure(args.threads, args.size, args.repeats)
    res = {"benchmark": "roofline", "environment": env, "size": args.size, "gflops": roof}
    rows = [[k, "-" if v is None else f"{v:.0f}"] for k, v in roof.items()]
    print(table(["GEMM precision", "attainable GFLOP/s (int8: GOP/s)"], rows))
    if args.model:
        from runtime.apps import model_folder

        res["encoder_gflop"] = encoder_gflop(Path(model_folder(args.model)) / "encoder.onnx")
        print(f"encoder of {args.model}: {res['encoder_gflop']:.2f} GFLOP a frame")
    print(cpu_line(env))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
