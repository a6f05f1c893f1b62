"""The C++ onnxruntime op sparse4d::DeformableAggregation (custom_ops/, docs/model.md#deformable-aggregation).

Each test builds a one-node ONNX model, runs it with onnxruntime and the library from
`runtime._custom_ops.custom_op_library()`, and checks it against a float64 numpy loop
written here from docs/model.md#the-sampling-rule (and, where it exists, the torch op in export/ops.py).
"""

from __future__ import annotations

import functools
import math
import os
import zlib

import numpy as np
import onnxruntime as ort
import pytest

pytest.importorskip("onnx", reason="the op tests build their graphs with onnx (the test extra)")
from onnx import TensorProto, helper  # noqa: E402
from onnxruntime.capi.onnxruntime_pybind11_state import InvalidArgument, InvalidGraph

from runtime import _custom_ops

try:
    LIBRARY = _custom_ops.custom_op_library()
except FileNotFoundError as exc:  # a source checkout without `pip install .`
    pytest.skip(f"custom-op library not built: {exc}", allow_module_level=True)

INPUT_NAMES = ("mc_ms_feat", "spatial_shape", "scale_start_index", "sampling_location", "weights")
ONNX_TYPES = {
    np.float32: TensorProto.FLOAT,
    np.float64: TensorProto.DOUBLE,
    np.int32: TensorProto.INT32,
    np.int64: TensorProto.INT64,
}


# ---------------------------------------------------------------------------- helpers


def make_model(types, symbolic=False):
    """One DeformableAggregation node; `types` are the numpy dtypes of the five inputs."""
    shapes = [["bs", "F", "C"], None, None, ["bs", "A", "P", "K", 2], None] if symbolic else [None] * 5
    inputs = [helper.make_tensor_value_info(n, ONNX_TYPES[t], s) for n, t, s in zip(INPUT_NAMES, types, shapes)]
    output = helper.make_tensor_value_info("output", TensorProto.FLOAT, None)
    node = helper.make_node("DeformableAggregation", list(INPUT_NAMES), ["output"], domain="sparse4d")
    graph = helper.make_graph([node], "deformable_aggregation", inputs, [output])
    return helper.make_model(
        graph, ir_version=8, opset_imports=[helper.make_opsetid("", 17), helper.make_opsetid("sparse4d", 1)]
    )


@functools.cache
def session(types=(np.float32, np.int32, np.int32, np.float32, np.float32), threads=1, symbolic=False):
    options = ort.SessionOptions()
    options.register_custom_ops_library(LIBRARY)
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    model = make_model(types, symbolic).SerializeToString()
    return ort.InferenceSession(model, options, providers=["CPUExecutionProvider"])


def run_op(inputs, threads=1):
    types = tuple(x.dtype.type for x in inputs)
    sess = session(types, threads)
    return sess.run(None, dict(zip(INPUT_NAMES, inputs)))[0]


def reference(feat, spatial_shape, start, loc, weights):
    """docs/model.md#the-sampling-rule, one (b, a, p, cam, l) sample at a time, in float64."""
    feat = feat.astype(np.float64)
    bs, _, C = feat.shape
    _, A, P, K, _ = loc.shape
    L, G = weights.shape[4], weights.shape[5]
    out = np.zeros((bs, A, C))
    for b in range(bs):
        for a in range(A):
            for p in range(P):
                for cam in range(K):
                    u, v = float(loc[b, a, p, cam, 0]), float(loc[b, a, p, cam, 1])
                    if not (0.0 < u < 1.0 and 0.0 < v < 1.0):  # NaN fails too
                        continue
                    for lvl in range(L):
                        H, W = int(spatial_shape[cam, lvl, 0]), int(spatial_shape[cam, lvl, 1])
                        x, y = u * W - 0.5, v * H - 0.5
                        x0, y0 = math.floor(x), math.floor(y)
                        lx, ly = x - x0, y - y0
                        val = np.zeros(C)
                        for yi, xi, cw in (
                            (y0, x0, (1 - ly) * (1 - lx)),
                            (y0, x0 + 1, (1 - ly) * lx),
                            (y0 + 1, x0, ly * (1 - lx)),
                            (y0 + 1, x0 + 1, ly * lx),
                        ):
                            if 0 <= xi < W and 0 <= yi < H:
                                val += cw * feat[b, int(start[cam, lvl]) + yi * W + xi]
                        out[b, a] += np.repeat(weights[b, a, p, cam, lvl].astype(np.float64), C // G) * val
    return out


def torch_reference(inputs):
    """export.ops.deformable_aggregation on the same inputs, or a skip if it is not there."""
    ops = pytest.importorskip("export.ops")
    fn = getattr(ops, "deformable_aggregation", None)
    if fn is None:
        pytest.skip("export.ops has no deformable_aggregation yet")
    torch = pytest.importorskip("torch")
    return fn(*(torch.from_numpy(np.ascontiguousarray(x)) for x in inputs)).numpy()


def make_inputs(
    rng,
    bs=1,
    K=2,
    L=2,
    C=64,
    G=8,
    A=6,
    P=4,
    level_shapes=None,
    index_dtype=np.int32,
    lo=-0.25,
    hi=1.25,
    shuffled_layout=False,
):
    """Random op inputs. level_shapes: [K][L] (H, W); default random per camera and level.

    With shuffled_layout the (camera, level) blocks of mc_ms_feat are stored in a random
    order with unused rows between them, so only scale_start_index says where each is.
    """
    if level_shapes is None:
        level_shapes = [[(int(rng.integers(1, 9)), int(rng.integers(1, 13))) for _ in range(L)] for _ in range(K)]
    spatial_shape = np.array(level_shapes, dtype=np.int64).reshape(K, L, 2)
    sizes = spatial_shape[..., 0] * spatial_shape[..., 1]
    order = rng.permutation(K * L) if shuffled_layout else np.arange(K * L)
    start = np.zeros(K * L, dtype=np.int64)
    row = 0
    for i in order:
        row += int(rng.integers(0, 5)) if shuffled_layout else 0
        start[i] = row
        row += sizes.reshape(-1)[i]
    F = row + (3 if shuffled_layout else 0)
    feat = rng.standard_normal((bs, F, C)).astype(np.float32)
    loc = rng.uniform(lo, hi, (bs, A, P, K, 2)).astype(np.float32)
    logits = rng.standard_normal((bs, A, P, K, L, G))
    # softmax over cameras, levels and points (docs/model.md#deformable-aggregation)
    weights = np.exp(logits) / np.exp(logits).sum(axis=(2, 3, 4), keepdims=True)
    return [
        feat,
        spatial_shape.astype(index_dtype),
        start.reshape(K, L).astype(index_dtype),
        loc,
        weights.astype(np.float32),
    ]


# ------------------------------------------------------------------------ correctness

CASES = {
    "target_layout_small_maps": dict(
        bs=1, K=6, L=4, C=256, G=8, A=5, P=13, level_shapes=[[(8, 22), (4, 11), (2, 6), (1, 3)]] * 6
    ),
    "C64_K3_bs2_per_camera_levels": dict(bs=2, K=3, L=2, C=64, G=4, A=7, P=3),
    "C96_K1_G3": dict(bs=1, K=1, L=3, C=96, G=3, A=9, P=5),
    "C96_G12_bs2_K1_L1": dict(bs=2, K=1, L=1, C=96, G=12, A=4, P=2),
    "one_pixel_maps": dict(bs=1, K=2, L=2, C=16, G=2, A=6, P=3, level_shapes=[[(1, 1), (1, 2)], [(2, 1), (1, 1)]]),
    "shuffled_layout_with_gaps": dict(bs=2, K=3, L=3, C=32, G=4, A=5, P=3, shuffled_layout=True),
}


@pytest.mark.parametrize("index_dtype", [np.int32, np.int64])
@pytest.mark.parametrize("case", sorted(CASES))
def test_matches_float64_reference(case, index_dtype):
    rng = np.random.default_rng(zlib.crc32(case.encode()))
    inputs = make_inputs(rng, index_dtype=index_dtype, **CASES[case])
    out = run_op(inputs)
    assert out.shape == (inputs[0].shape[0], inputs[3].shape[1], inputs[0].shape[2])
    assert out.dtype == np.float32
    expected = reference(*inputs)
    assert np.abs(expected).max() > 0.1  # the case exercises real samples
    np.testing.assert_allclose(out, expected, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("case", sorted(CASES))
def test_matches_torch_op(case):
    rng = np.random.default_rng(zlib.crc32(case.encode()) + 1)
    inputs = make_inputs(rng, **CASES[case])
    expected = torch_reference(inputs)
    np.testing.assert_allclose(run_op(inputs), expected, rtol=1e-5, atol=1e-5)


def test_mixed_int32_shape_and_int64_start_index():
    rng = np.random.default_rng(3)
    inputs = make_inputs(rng, K=2, L=3, C=32, G=4)
    inputs[2] = inputs[2].astype(np.int64)
    np.testing.assert_allclose(run_op(inputs), reference(*inputs), rtol=1e-5, atol=1e-5)


BORDER = np.array(
    [
        0.0,
        -0.0,
        1.0,  # on the border: dropped
        np.nextafter(np.float32(0), np.float32(-1)),  # just outside
        np.nextafter(np.float32(1), np.float32(2)),
        np.nextafter(np.float32(0), np.float32(1)),  # just inside: kept
        np.nextafter(np.float32(1), np.float32(0)),
        0.5,
        1e-3,
        1 - 1e-3,
    ],
    dtype=np.float32,
)


def test_border_locations_follow_the_strict_open_interval():
    rng = np.random.default_rng(5)
    K, L = 2, 2
    inputs = make_inputs(rng, K=K, L=L, C=32, G=4, A=len(BORDER), P=len(BORDER))
    loc = np.empty_like(inputs[3])
    loc[..., 0] = BORDER[None, :, None, None]  # u varies over anchors
    loc[..., 1] = BORDER[None, None, :, None]  # v varies over points
    inputs[3] = loc
    out = run_op(inputs)
    np.testing.assert_allclose(out, reference(*inputs), rtol=1e-5, atol=1e-5)
    # anchors 0..4 have u on or outside the border: nothing counts
    assert np.all(out[0, :5] == 0.0)
    # anchors 5, 6 (u just inside 0 / 1) keep the points whose v is inside
    assert np.all(np.abs(out[0, 5:7]) > 0)


def test_only_border_or_outside_samples_give_exact_zeros():
    rng = np.random.default_rng(6)
    inputs = make_inputs(rng, K=3, L=2, C=16, G=2, A=4, P=5)
    outside = BORDER[:5]
    inputs[3] = rng.choice(outside, size=inputs[3].shape).astype(np.float32)
    out = run_op(inputs)
    assert np.array_equal(out, np.zeros_like(out))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nan_and_inf_locations_contribute_nothing(bad):
    rng = np.random.default_rng(7)
    inputs = make_inputs(rng, bs=2, K=3, L=2, C=32, G=4, A=10, P=6, lo=0.05, hi=0.95)
    loc = inputs[3].copy()
    hit = rng.random(loc.shape[:-1]) < 0.3
    which = rng.integers(0, 2, size=hit.shape)  # poison u or v
    loc[..., 0][hit & (which == 0)] = bad
    loc[..., 1][hit & (which == 1)] = bad
    dropped = loc.copy()
    dropped[hit] = -1.0  # the same samples, plainly outside
    out = run_op([inputs[0], inputs[1], inputs[2], loc, inputs[4]])
    assert np.all(np.isfinite(out))
    assert np.array_equal(out, run_op([inputs[0], inputs[1], inputs[2], dropped, inputs[4]]))
    np.testing.assert_allclose(out, reference(inputs[0], inputs[1], inputs[2], loc, inputs[4]), rtol=1e-5, atol=1e-5)


def test_huge_finite_locations_are_outside_and_read_nothing():
    rng = np.random.default_rng(8)
    inputs = make_inputs(rng, K=2, L=2, C=16, G=2, A=3, P=4)
    inputs[3][...] = np.float32(3e38)
    inputs[3][0, 0, 0, 0] = (np.float32(1e-30), np.float32(-3e38))
    assert np.array_equal(run_op(inputs), np.zeros((1, 3, 16), np.float32))


def test_mostly_outside_samples_match_reference():
    rng = np.random.default_rng(9)
    inputs = make_inputs(
        rng,
        bs=1,
        K=6,
        L=4,
        C=64,
        G=8,
        A=40,
        P=13,
        level_shapes=[[(8, 22), (4, 11), (2, 6), (1, 3)]] * 6,
        lo=1.0,
        hi=40.0,
    )
    loc = inputs[3]
    inside = rng.random(loc.shape[:-1]) < 0.005
    loc[inside] = rng.uniform(0.01, 0.99, (int(inside.sum()), 2)).astype(np.float32)
    assert 0 < inside.mean() <= 0.01
    out = run_op(inputs)
    np.testing.assert_allclose(out, reference(*inputs), rtol=1e-5, atol=1e-5)
    assert np.count_nonzero(np.abs(out).sum(axis=-1)) == np.count_nonzero(inside.any(axis=(2, 3))[0])


def test_empty_anchor_and_camera_axes():
    rng = np.random.default_rng(10)
    feat, shape, start, loc, weights = make_inputs(rng, bs=2, K=2, L=2, C=16, G=4, A=3, P=2)
    out = run_op([feat, shape, start, loc[:, :0], weights[:, :0]])
    assert out.shape == (2, 0, 16)
    out = run_op([feat, shape[:0], start[:0], loc[:, :, :, :0], weights[:, :, :, :0]])
    assert out.shape == (2, 3, 16) and np.array_equal(out, np.zeros_like(out))


def test_output_row_is_zeroed_by_the_kernel_between_runs():
    rng = np.random.default_rng(11)
    inputs = make_inputs(rng, K=2, L=2, C=16, G=2, A=5, P=3)
    first = run_op(inputs)
    inputs_outside = list(inputs)
    inputs_outside[3] = np.full_like(inputs[3], 2.0)
    assert np.array_equal(run_op(inputs_outside), np.zeros_like(first))
    assert np.array_equal(run_op(inputs), first)


def test_bitwise_identical_for_1_and_2_threads_at_target_sizes():
    rng = np.random.default_rng(12)
    # A=900, P=13, K=6, L=4, C=256, G=8 with maps a quarter of the 256x704 input's.
    inputs = make_inputs(
        rng,
        bs=1,
        K=6,
        L=4,
        C=256,
        G=8,
        A=900,
        P=13,
        level_shapes=[[(16, 44), (8, 22), (4, 11), (2, 6)]] * 6,
        lo=-0.5,
        hi=1.5,
    )
    one = run_op(inputs, threads=1)
    two = run_op(inputs, threads=2)
    assert np.abs(one).max() > 0
    assert one.tobytes() == two.tobytes()
    assert run_op(inputs, threads=2).tobytes() == two.tobytes()


def test_rows_do_not_depend_on_the_order_the_kernel_takes_them_in():
    """The kernel computes the rows in a locality order of its own (RowOrder): permuting the anchors
    permutes the output rows, bit for bit, in both batches, through onnxruntime and the C entry."""
    rng = np.random.default_rng(15)
    inputs = make_inputs(rng, bs=2, K=3, L=2, C=32, G=4, A=57, P=5, lo=-0.3, hi=1.3)
    perm = rng.permutation(57)
    permuted = list(inputs)
    permuted[3], permuted[4] = inputs[3][:, perm], inputs[4][:, perm]
    out = run_op(inputs, threads=2)
    assert np.abs(out).max() > 0
    assert run_op(permuted, threads=2).tobytes() == np.ascontiguousarray(out[:, perm]).tobytes()
    assert _custom_ops.deformable_aggregation(*permuted, threads=3).tobytes() == out[:, perm].tobytes()


# ------------------------------------------------------------ instruction-set variants

ISA_ENV = "SPARSE4D_KERNEL_ISA"


def _cpu_flags() -> set[str]:
    """The CPU's flags as the kernel's ISA choice sees them: CPUID (runtime.cpuinfo), not /proc/cpuinfo,
    which under qemu-user and in some VMs is the host's."""
    from runtime.cpuinfo import cpu_flags

    return cpu_flags()


def _isa_session(monkeypatch, isa):
    """A fresh session (not the cached ones) whose kernel was created under SPARSE4D_KERNEL_ISA=isa."""
    monkeypatch.setenv(ISA_ENV, isa)
    options = ort.SessionOptions()
    options.register_custom_ops_library(LIBRARY)
    options.intra_op_num_threads = 2
    model = make_model((np.float32, np.int32, np.int32, np.float32, np.float32)).SerializeToString()
    return ort.InferenceSession(model, options, providers=["CPUExecutionProvider"])


@pytest.mark.parametrize("isa", ["avx512", "avx2", "neon"])
def test_instruction_set_variants_are_bitwise_identical_to_baseline(isa, monkeypatch):
    import platform

    from runtime.cpuinfo import hwcap_features, read_hwcaps

    arch = "aarch64" if isa == "neon" else "x86-64"
    if platform.machine().lower() not in ({"aarch64", "arm64"} if isa == "neon" else {"x86_64", "amd64"}):
        pytest.skip(f"the {isa} variant is built on {arch} only, this is {platform.machine()}")
    flag = {"avx512": "avx512f", "avx2": "avx2", "neon": "asimd"}[isa]
    flags = hwcap_features(*read_hwcaps()) if isa == "neon" else _cpu_flags()
    if flag not in flags:
        pytest.skip(f"this CPU lacks {flag}, so the {isa} variant cannot run here")
    rng = np.random.default_rng(21)
    cases = [
        # the target layout, and group widths that leave vector tails (D = 12, 3, 40)
        make_inputs(rng, K=6, L=4, C=256, G=8, A=40, P=13, level_shapes=[[(16, 44), (8, 22), (4, 11), (2, 6)]] * 6),
        make_inputs(rng, bs=2, K=3, L=2, C=24, G=2, A=9, P=5),
        make_inputs(rng, K=2, L=3, C=12, G=4, A=7, P=3),
        make_inputs(rng, K=1, L=2, C=120, G=3, A=5, P=4, lo=-0.5, hi=1.5),
    ]
    baseline = _isa_session(monkeypatch, "baseline")
    variant = _isa_session(monkeypatch, isa)
    for inputs in cases:
        feeds = dict(zip(INPUT_NAMES, inputs))
        ref = baseline.run(None, feeds)[0]
        out = variant.run(None, feeds)[0]
        assert np.abs(ref).max() > 0
        assert out.tobytes() == ref.tobytes()
        np.testing.assert_allclose(out, reference(*inputs), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("isa", ["avx512", "avx2"])
def test_the_kernel_offers_a_variant_exactly_where_cpuid_reports_it(isa, monkeypatch):
    """The kernel's ISA choice and runtime.cpuinfo read the same CPUID bits: a variant runs where the
    flag is reported and is refused with a clear error where it is not (under emulation: AVX2 runs,
    AVX-512 is refused; on the baseline class both are)."""
    import platform

    if platform.machine() not in ("x86_64", "AMD64"):
        pytest.skip(f"the {isa} variant is built on x86-64 only, this is {platform.machine()}")
    flag = {"avx512": "avx512f", "avx2": "avx2"}[isa]
    if flag in _cpu_flags():
        inputs = make_inputs(np.random.default_rng(22), K=2, L=2, C=16, G=4, A=5, P=3)
        out = _isa_session(monkeypatch, isa).run(None, dict(zip(INPUT_NAMES, inputs)))[0]
        np.testing.assert_allclose(out, reference(*inputs), rtol=1e-5, atol=1e-5)
    else:
        with pytest.raises(Exception, match=rf"SPARSE4D_KERNEL_ISA={isa}, but this CPU does not support"):
            _isa_session(monkeypatch, isa)


def test_unknown_instruction_set_is_a_clear_error(monkeypatch):
    with pytest.raises(Exception, match=r"SPARSE4D_KERNEL_ISA must be one of .*baseline.* got 'sse9'"):
        _isa_session(monkeypatch, "sse9")


def test_output_shape_is_inferred_from_symbolic_inputs():
    sess = session(symbolic=True)
    assert sess.get_outputs()[0].shape == ["bs", "A", "C"]


# ---------------------------------------------------------------- malformed inputs


def _valid(index_dtype=np.int32):
    return make_inputs(
        np.random.default_rng(13),
        bs=1,
        K=2,
        L=2,
        C=16,
        G=4,
        A=3,
        P=2,
        level_shapes=[[(4, 5), (2, 3)], [(4, 5), (2, 3)]],
        index_dtype=index_dtype,
    )


def _with(i, value, index_dtype=np.int32):
    inputs = _valid(index_dtype)
    inputs[i] = value(inputs[i]) if callable(value) else value
    return inputs


BIG = np.iinfo(np.int64).max // 2
MALFORMED = {
    "feat_rank_2": (lambda: _with(0, lambda x: x[0]), r"'mc_ms_feat' must have shape \[bs, F, C\].*got \[52, 16\]"),
    "spatial_shape_rank_2": (lambda: _with(1, lambda x: x[:, :, 0]), r"'spatial_shape' must have shape \[K, L, 2\]"),
    "spatial_shape_last_dim_3": (
        lambda: _with(1, lambda x: np.concatenate([x, x[..., :1]], -1)),
        r"'spatial_shape' must have shape \[K, L, 2\] = \[K, L, 2\], got \[2, 2, 3\]",
    ),
    "start_index_wrong_L": (
        lambda: _with(2, lambda x: x[:, :1]),
        r"'scale_start_index' must have shape \[K, L\] = \[2, 2\], got \[2, 1\]",
    ),
    "location_rank_4": (lambda: _with(3, lambda x: x[0]), r"'sampling_location' must have shape \[bs, A, P, K, 2\]"),
    "location_wrong_K": (
        lambda: _with(3, lambda x: x[:, :, :, :1]),
        r"'sampling_location' must have shape .* = \[1, A, P, 2, 2\], got \[1, 3, 2, 1, 2\]",
    ),
    "location_bs_mismatch": (
        lambda: _with(3, lambda x: np.concatenate([x, x])),
        r"'sampling_location' .* = \[1, A, P, 2, 2\], got \[2, 3, 2, 2, 2\]",
    ),
    "weights_bs_mismatch": (
        lambda: _with(4, lambda x: np.concatenate([x, x])),
        r"'weights' must have shape \[bs, A, P, K, L, G\] = \[1, 3, 2, 2, 2, G\], got \[2, ",
    ),
    "weights_wrong_A": (lambda: _with(4, lambda x: x[:, :2]), r"'weights' .* got \[1, 2, 2, 2, 2, 4\]"),
    "weights_wrong_P": (lambda: _with(4, lambda x: x[:, :, :1]), r"'weights' .* got \[1, 3, 1, 2, 2, 4\]"),
    "weights_wrong_L": (lambda: _with(4, lambda x: x[:, :, :, :, :1]), r"'weights' .* got \[1, 3, 2, 2, 1, 4\]"),
    "weights_rank_5": (lambda: _with(4, lambda x: x[..., 0]), r"'weights' must have shape"),
    "C_not_divisible_by_G": (
        lambda: _with(4, lambda x: np.concatenate([x, x[..., :1]], -1)),
        r"C must be divisible by the group count G .* got C=16 and G=5",
    ),
    "G_zero": (lambda: _with(4, lambda x: x[..., :0]), r"group count G \(last dim\) > 0"),
    "start_index_one_row_past_end": (
        lambda: _with(2, lambda x: x + np.array([[0, 0], [0, 1]], x.dtype)),
        r"'scale_start_index' \[1, 1\] must satisfy 0 <= start and start \+ H\*W <= F = 52 "
        r"\(rows of 'mc_ms_feat'\), got start = 47 with \(H, W\) = \(2, 3\)",
    ),
    "start_index_negative": (lambda: _with(2, lambda x: x - 1), r"'scale_start_index' \[0, 0\] .* got start = -1"),
    "start_index_huge_int64": (lambda: _with(2, lambda x: x + BIG, np.int64), r"'scale_start_index' \[0, 0\]"),
    "shape_zero": (
        lambda: _with(1, lambda x: x * np.array([1, 0], x.dtype)),
        r"'spatial_shape' \[0, 0\] must hold \(H, W\) with 1 <= H, W <= 2147483647, got \(4, 0\)",
    ),
    "shape_negative": (
        lambda: _with(1, lambda x: np.where(np.arange(4).reshape(2, 2, 1) == 3, -x, x)),
        r"'spatial_shape' \[1, 1\] must hold \(H, W\) .* got \(-2, -3\)",
    ),
    "shape_overflowing_int64": (
        lambda: _with(1, lambda x: np.full_like(x, 2**33), np.int64),
        r"'spatial_shape' \[0, 0\] must hold \(H, W\)",
    ),
    "shape_product_past_end": (
        lambda: _with(1, lambda x: np.full_like(x, 2**31 - 1), np.int64),
        r"'scale_start_index' \[0, 0\] must satisfy",
    ),
    "index_as_float": (
        lambda: _with(2, lambda x: x.astype(np.float32)),
        r"'scale_start_index' must be int32 or int64, got ONNX element type 1",
    ),
}


@pytest.mark.parametrize("name", sorted(MALFORMED))
def test_malformed_inputs_raise_invalid_argument(name):
    make, message = MALFORMED[name]
    with pytest.raises(InvalidArgument, match=message):
        run_op(make())


def test_float64_features_are_rejected_by_the_type_constraint():
    with pytest.raises(InvalidGraph, match=r"tensor\(double\).*mc_ms_feat.*DeformableAggregation"):
        session((np.float64, np.int32, np.int32, np.float32, np.float32))


# ---------------------------------------------- the C entry point (no onnxruntime)


def test_direct_entry_matches_the_onnxruntime_op_bitwise_for_any_thread_count():
    """sparse4d_deformable_aggregation (what OpenVINO's custom op calls) runs the same rows as the
    onnxruntime kernel, split over its own threads: the same bits for every thread count."""
    rng = np.random.default_rng(14)
    inputs = make_inputs(
        rng, K=6, L=4, C=256, G=8, A=301, P=13, level_shapes=[[(16, 44), (8, 22), (4, 11), (2, 6)]] * 6, lo=-0.5, hi=1.5
    )
    ref = run_op(inputs, threads=2)
    assert np.abs(ref).max() > 0
    for threads in (1, 2, 3, 7):
        assert _custom_ops.deformable_aggregation(*inputs, threads=threads).tobytes() == ref.tobytes(), threads
    out = np.full(ref.shape, np.nan, np.float32)  # written in place, every element
    assert _custom_ops.deformable_aggregation(*inputs, threads=2, out=out) is out
    assert out.tobytes() == ref.tobytes()


@pytest.mark.parametrize("name", sorted(MALFORMED))
def test_direct_entry_refuses_malformed_inputs_with_the_same_message(name):
    make, message = MALFORMED[name]
    with pytest.raises(ValueError, match="DeformableAggregation: .*" + message):
        _custom_ops.deformable_aggregation(*make())


def test_direct_entry_checks_its_own_arguments():
    inputs = _valid()
    with pytest.raises(ValueError, match=r"'mc_ms_feat' must be float32, got ONNX element type 11"):
        _custom_ops.deformable_aggregation(inputs[0].astype(np.float64), *inputs[1:])
    with pytest.raises(ValueError, match=r"num_threads must be in \[1, 1024\], got 0"):
        _custom_ops.deformable_aggregation(*inputs, threads=0)
    with pytest.raises(ValueError, match=r"output must hold bs\*A\*C = 48 floats for \[1, 3, 16\], got 47"):
        _custom_ops.deformable_aggregation(*inputs, out=np.zeros(47, np.float32))
    with pytest.raises(ValueError, match=r"out: expected a C-contiguous float32 array"):
        _custom_ops.deformable_aggregation(*inputs, out=np.zeros(48, np.float64))
    with pytest.raises(ValueError, match=r"'weights' must have a rank in \[0, 8\] and its dims, got rank 9"):
        _custom_ops.deformable_aggregation(*inputs[:4], inputs[4].reshape(inputs[4].shape + (1, 1, 1)))
    # Null pointers and bad ranks straight through ctypes: refused, never dereferenced.
    import ctypes

    fn = _custom_ops._direct_function()
    error = ctypes.create_string_buffer(256)
    assert fn(None, None, None, None, None, 0, 1, error, len(error)) == 1
    assert b"null pointer" in error.value
    types = (ctypes.c_int32 * 5)(1, 6, 6, 1, 1)
    ranks = (ctypes.c_int64 * 5)(3, 3, 2, 5, 9)
    dims = (ctypes.POINTER(ctypes.c_int64) * 5)()
    data = (ctypes.c_void_p * 5)()
    assert fn(types, dims, ranks, data, None, 0, 1, error, len(error)) == 1
    assert b"'mc_ms_feat' must have a rank in [0, 8] and its dims" in error.value  # rank 3, dims null
    assert fn(types, dims, ranks, data, None, 0, 1, None, 0) == 1  # no error buffer: still refused


# ---------------------------------------------------------------------- the locator


def test_custom_op_library_is_an_absolute_existing_path():
    path = _custom_ops.custom_op_library()
    assert path == LIBRARY
    assert os.path.isabs(path) and os.path.isfile(path)
    assert os.path.basename(path) == _custom_ops.LIBRARY_NAME


def test_missing_library_error_names_the_paths_looked_for(monkeypatch, tmp_path):
    missing = tmp_path / "lib" / _custom_ops.LIBRARY_NAME
    monkeypatch.delenv(_custom_ops.ENV_OVERRIDE, raising=False)
    monkeypatch.setattr(_custom_ops, "_candidates", lambda: [missing])
    with pytest.raises(FileNotFoundError, match=str(missing)):
        _custom_ops.custom_op_library()


def test_env_override_pointing_nowhere_raises(monkeypatch, tmp_path):
    monkeypatch.setenv(_custom_ops.ENV_OVERRIDE, str(tmp_path / "nope.so"))
    with pytest.raises(FileNotFoundError, match="nope.so"):
        _custom_ops.custom_op_library()


def _elf_header(e_machine: int) -> bytes:
    """The first 20 bytes of a 64-bit little-endian ELF shared object for e_machine."""
    return b"\x7fELF" + bytes([2, 1, 1, 0]) + bytes(8) + (3).to_bytes(2, "little") + e_machine.to_bytes(2, "little")


@pytest.mark.parametrize("machine, e_machine, name", [("x86_64", 183, "aarch64"), ("aarch64", 62, "x86_64")])
def test_library_for_another_architecture_is_named_in_one_line(machine, e_machine, name, monkeypatch, tmp_path):
    """An aarch64 library on x86-64 (or the reverse): both architectures in one line, not a loader error."""
    import platform

    lib = tmp_path / _custom_ops.LIBRARY_NAME
    lib.write_bytes(_elf_header(e_machine) + bytes(64))
    monkeypatch.setenv(_custom_ops.ENV_OVERRIDE, str(lib))
    monkeypatch.setattr(platform, "machine", lambda: machine)
    with pytest.raises(OSError) as info:
        _custom_ops.custom_op_library()
    message = str(info.value)
    assert "\n" not in message
    assert f"is built for {name}, this machine is {machine}" in message and str(lib) in message
    assert _custom_ops.library_machine(lib) == name
    # The same machine's library is taken.
    lib.write_bytes(_elf_header({"x86_64": 62, "aarch64": 183}[machine]) + bytes(64))
    assert _custom_ops.custom_op_library() == str(lib)


def test_the_installed_library_is_for_this_machine():
    import platform

    machine = {"amd64": "x86_64", "arm64": "aarch64"}.get(platform.machine().lower(), platform.machine().lower())
    assert _custom_ops.library_machine(LIBRARY) in (machine, None)
