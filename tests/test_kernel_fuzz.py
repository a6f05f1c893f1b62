"""Fuzz of the C++ op sparse4d::DeformableAggregation through onnxruntime: a few thousand seeded
calls with random shapes (empty axes included), index values, locations (NaN, Inf, borders)
and one kind of damage at a time. Every call must either give the float64 reference of
docs/model.md#the-sampling-rule (tests/test_custom_op.py), or be refused with INVALID_ARGUMENT when the damage makes the
inputs invalid; nothing else (no crash, no other error, no spin over an empty axis). Each call
also goes through the library's C entry point (runtime._custom_ops.deformable_aggregation, what
OpenVINO's custom op calls), which must give the same bits or refuse with the same message.

Under AddressSanitizer + UBSan (custom_ops/CMakeLists.txt, -DSPARSE4D_SANITIZE=ON) the same
test shows that no call reads or writes out of bounds or hits undefined behaviour:

    cmake -S custom_ops -B /tmp/s4d-asan -DSPARSE4D_SANITIZE=ON && cmake --build /tmp/s4d-asan
    SPARSE4D_CUSTOM_OP_LIBRARY=/tmp/s4d-asan/libsparse4d_ops.so ASAN_OPTIONS=detect_leaks=0 \\
      LD_PRELOAD="$(gcc -print-file-name=libasan.so) $(gcc -print-file-name=libubsan.so)" \\
      python -m pytest -q tests/test_kernel_fuzz.py
"""

from __future__ import annotations

import os

import numpy as np
import onnxruntime as ort
import pytest
from onnxruntime.capi.onnxruntime_pybind11_state import InvalidArgument

from runtime._custom_ops import deformable_aggregation
from test_custom_op import (  # skips the module when the library is not built
    make_inputs,
    reference,
    run_op,
)

ort.set_default_logger_severity(4)  # thousands of refused calls: onnxruntime would log each one
FAST_CASES = int(os.environ.get("SPARSE4D_KERNEL_FUZZ_CASES", "2000"))
MAX_POINTS, MAX_CAMERAS, MAX_LEVELS = 1024, 64, 16  # the kernel's limits (deformable_aggregation.cc)

# Damage that always makes the inputs invalid, and what the kernel's message names.
INVALID = {
    "shape_zero": "'spatial_shape'",
    "shape_negative": "'spatial_shape'",
    "shape_huge": "'spatial_shape'",
    "start_past_end": "'scale_start_index'",
    "start_negative": "'scale_start_index'",
    "feat_rank": "'mc_ms_feat' must have shape",
    "loc_wrong_K": "'sampling_location' must have shape",
    "weights_wrong_P": "'weights' must have shape",
    "G_not_dividing_C": "divisible",
    "P_past_limit_empty": "points per anchor",
    "K_past_limit_empty": "points per anchor",
}
# Damage that keeps the inputs valid: the result must still equal the reference.
VALID = (
    "none",
    "nan_locations",
    "inf_locations",
    "border_locations",
    "huge_locations",
    "nan_weights",
    "empty_A",
    "empty_bs",
    "empty_P",
    "empty_K",
    "empty_C",
)


def _case(rng: np.random.Generator):
    """(inputs, damage) for one call."""
    damage = str(rng.choice(list(INVALID) + list(VALID) * 2))
    G = int(rng.choice([1, 2, 4]))
    dims = {
        "bs": int(rng.integers(1, 3)),
        "K": int(rng.integers(1, 4)),
        "L": int(rng.integers(1, 4)),
        "C": G * int(rng.choice([1, 2, 4])),
        "G": G,
        "A": int(rng.integers(1, 5)),
        "P": int(rng.integers(1, 4)),
    }
    index_dtype = np.int32 if rng.random() < 0.5 else np.int64
    x = make_inputs(rng, index_dtype=index_dtype, **dims)
    feat, shape, start, loc, w = x
    if damage == "nan_locations":
        loc[rng.random(loc.shape) < 0.3] = np.nan
    elif damage == "inf_locations":
        loc[rng.random(loc.shape) < 0.3] = rng.choice([np.inf, -np.inf])
    elif damage == "border_locations":
        loc[rng.random(loc.shape) < 0.5] = rng.choice([0.0, 1.0, np.nextafter(np.float32(1), np.float32(0))])
    elif damage == "huge_locations":
        loc[rng.random(loc.shape) < 0.3] = rng.choice([3e38, -3e38, 1e10])
    elif damage == "nan_weights":
        w[rng.random(w.shape) < 0.2] = np.nan
    elif damage == "empty_A":
        loc, w = loc[:, :0], w[:, :0]
    elif damage == "empty_bs":
        feat, loc, w = feat[:0], loc[:0], w[:0]
    elif damage == "empty_P":
        loc, w = loc[:, :, :0], w[:, :, :0]
    elif damage == "empty_K":
        shape, start, loc, w = shape[:0], start[:0], loc[:, :, :, :0], w[:, :, :, :0]
    elif damage == "empty_C":
        feat = feat[:, :, :0]
    elif damage == "shape_zero":
        shape.reshape(-1)[rng.integers(shape.size)] = 0
    elif damage == "shape_negative":
        shape.reshape(-1)[rng.integers(shape.size)] = -int(rng.integers(1, 5))
    elif damage == "shape_huge":
        shape = shape.astype(np.int64)
        shape.reshape(-1)[rng.integers(shape.size)] = 2**31 + int(rng.integers(0, 2**20))
    elif damage == "start_past_end":
        i = rng.integers(start.size)
        start.reshape(-1)[i] = feat.shape[1] - int(np.prod(shape.reshape(-1, 2)[i])) + int(rng.integers(1, 4))
    elif damage == "start_negative":
        start.reshape(-1)[rng.integers(start.size)] = -int(rng.integers(1, 3))
    elif damage == "feat_rank":
        feat = feat[0]
    elif damage == "loc_wrong_K":
        loc = np.concatenate([loc, loc[:, :, :, :1]], axis=3)
    elif damage == "weights_wrong_P":
        w = np.concatenate([w, w[:, :, :1]], axis=2)
    elif damage == "G_not_dividing_C":
        w = np.repeat(w[..., :1], dims["C"] + 1, axis=-1)  # C % (C + 1) = C != 0
    elif damage == "P_past_limit_empty":  # a zero-size location tensor carrying P = 2^40
        P = 2**40
        loc, w = (
            np.zeros((dims["bs"], dims["A"], P, 0, 2), np.float32),
            np.zeros((dims["bs"], dims["A"], P, 0, 1, G), np.float32),
        )
        shape, start = shape[:0, :1], start[:0, :1]
    elif damage == "K_past_limit_empty":  # 2^35 cameras, no anchors and no levels
        K = 2**35
        shape, start = np.zeros((K, 0, 2), index_dtype), np.zeros((K, 0), index_dtype)
        loc, w = np.zeros((dims["bs"], 0, 1, K, 2), np.float32), np.zeros((dims["bs"], 0, 1, K, 0, G), np.float32)
    return [feat, shape, start, loc, w], damage


def _check_one(inputs, damage, compare: bool) -> str:
    try:
        direct = deformable_aggregation(*inputs, threads=2)
    except ValueError as exc:
        direct = exc
    try:
        out = run_op(inputs)
    except InvalidArgument as exc:
        assert damage in INVALID, f"valid inputs ({damage}) refused: {exc}"
        assert INVALID[damage] in str(exc), (damage, str(exc))
        assert isinstance(direct, ValueError) and str(direct) in str(exc), (damage, str(direct))
        outcome = "refused"
    else:
        assert isinstance(direct, np.ndarray), (damage, direct)
        assert direct.shape == out.shape and direct.tobytes() == out.tobytes(), damage
        assert damage not in INVALID, f"invalid inputs ({damage}) accepted"
        feat, _, _, loc, _ = inputs
        assert out.shape == (feat.shape[0], loc.shape[1], feat.shape[2]), (damage, out.shape)
        if compare and out.size:
            np.testing.assert_allclose(out, reference(*inputs), rtol=1e-4, atol=1e-4, equal_nan=True, err_msg=damage)
        if damage != "nan_weights":
            assert np.isfinite(out).all(), damage
        outcome = "ok"
    return outcome


def _fuzz(seed: int, cases: int) -> dict:
    rng = np.random.default_rng(seed)
    counts = {"ok": 0, "refused": 0}
    for case in range(cases):
        inputs, damage = _case(rng)
        counts[_check_one(inputs, damage, compare=case % 3 == 0)] += 1
    return counts


def test_fuzzed_calls_match_the_reference_or_are_refused():
    counts = _fuzz(seed=13, cases=FAST_CASES)
    assert counts["ok"] > FAST_CASES // 3 and counts["refused"] > FAST_CASES // 5, counts


@pytest.mark.parametrize("damage", ["P_past_limit_empty", "K_past_limit_empty"])
def test_huge_dims_on_empty_inputs_are_refused_at_once(damage):
    rng = np.random.default_rng(0)
    while True:
        inputs, got = _case(rng)
        if got == damage:
            break
    with pytest.raises(InvalidArgument, match=INVALID[damage]):
        run_op(inputs)


def test_limits_are_inclusive():
    rng = np.random.default_rng(1)
    x = make_inputs(rng, bs=1, K=1, L=1, C=4, G=1, A=1, P=MAX_POINTS, level_shapes=[[(2, 2)]])
    assert run_op(x).shape == (1, 1, 4)
    x = make_inputs(rng, bs=1, K=1, L=1, C=4, G=1, A=1, P=MAX_POINTS + 1, level_shapes=[[(2, 2)]])
    with pytest.raises(InvalidArgument, match="P <= 1024"):
        run_op(x)


def test_work_past_the_bound_is_refused_before_any_loop():
    # Each dim within its limit, 2^37 multiply-adds in all (A=2^11, P=2^6, C=2^20), ~6 MB of input.
    A, P, C = 2**11, 2**6, 2**20
    x = [
        np.zeros((1, 1, C), np.float32),
        np.ones((1, 1, 2), np.int32),
        np.zeros((1, 1), np.int32),
        np.full((1, A, P, 1, 2), 0.5, np.float32),
        np.zeros((1, A, P, 1, 1, 1), np.float32),
    ]
    with pytest.raises(InvalidArgument, match=r"the work bs\*A\*P\*K\*L\*C exceeds 68719476736"):
        run_op(x)


@pytest.mark.slow
def test_fuzzed_calls_many_seeds():
    for seed in range(5):
        _fuzz(seed=100 + seed, cases=4000)
