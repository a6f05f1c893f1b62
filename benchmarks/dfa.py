"""DeformableAggregation micro-benchmark (docs/model.md#deformable-aggregation) at the real Sparse4Dv3 shapes.

    python -m benchmarks.dfa [--threads N] [--iters N] [--warmup N] [--anchors N]
                             [--image-size HxW] [--contenders ...] [--ort-spinning] [--json OUT]
    sparse4d-fps --dfa [--dfa-iters N] [--dfa-anchors N] ...   (after the FPS benchmark)

Shapes (defaults): 900 anchors x 13 key points x 6 cameras x 4 levels x 256 channels x 8
groups on the FPN maps of a 256x704 input (64x176, 32x88, 16x44, 8x22).

Sampling locations are realistic: the key points of the model's first deformable layer
(deterministic untrained weights, anchors spread like nuScenes; `kps_generator` then
`project`) through the nuScenes-like default rig, so the share of samples inside the
image, which decides how much feature memory is read, is that of a real frame. The
weights are that layer's softmax. The features are random normal (values do not change
the work done).

Contenders, interleaved (each iteration runs every contender once, in a rotating order),
all on the same thread count. The onnxruntime sessions run with spinning off
(session.intra_op.allow_spinning=0; --ort-spinning keeps it): a spinning pool stays busy
for some 30-40 ms after its run, and in an interleaved loop that CPU is taken from the
next contender, which made the 5 ms kernel measure 50% slower next to the GridSample graph.

* ort-kernel:     the C++ kernel (custom_ops/), a one-node ONNX graph
                  sparse4d::DeformableAggregation v1 in onnxruntime, the library registered,
                  with the best instruction-set variant of the CPU (AVX-512F on this one);
* ort-kernel-avx2, ort-kernel-baseline: the same kernel forced to its AVX2 or baseline
                  x86-64 variant (SPARSE4D_KERNEL_ISA); outputs must be bitwise equal;
* torch-official: the official pure-torch path as the ONNX ports write it: one
                  F.grid_sample per camera and level (24 calls, bilinear, zeros padding,
                  align_corners=False) into a [bs, A, K, L, P, C] tensor, then the weighted
                  sum over cameras, levels and points of `multi_view_level_fusion`;
* torch-op:       our registered torch op `export.ops.deformable_aggregation`;
* ort-gridsample: the pure-ONNX fallback, `export.ops.grid_sample_aggregation`
                  (strict border) exported with torch.onnx.export(dynamo=True), in onnxruntime.

Reported: median and p90 ms, the kernel's speedup over each (paired per iteration), max
|output - kernel| (sanity; torch-official uses the official non-strict border, so it differs
at the image edges: its difference with strict-border weights is reported too), and the
kernel's memory traffic: bytes of feature rows it touches (valid samples x levels x 4
corners x C x 4 B) plus the weights and locations it reads and the output it writes, the
implied GB/s, and the same machine's memcpy bandwidth (numpy copy of 256 MiB, best of 5);
also the distinct feature rows among those corners, the least that must come from memory.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

if __package__ in (None, ""):  # `python benchmarks/dfa.py` from a checkout: use the checkout
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np

from benchmarks import (
    CpuMeter,
    Target,
    contender_list,
    contention_note,
    environment,
    ms,
    speedup,
    summarize,
    table,
    times,
)
from runtime.apps import UsageError, parse_size
from runtime.apps.cli import run_cli

CONTENDERS = ("ort-kernel", "ort-kernel-avx2", "ort-kernel-baseline", "torch-official", "torch-op", "ort-gridsample")
# The kernel forced to one of its instruction-set variants (SPARSE4D_KERNEL_ISA while the
# session is created); plain "ort-kernel" runs the best one the CPU supports.
KERNEL_ISA = {"ort-kernel-avx2": "avx2", "ort-kernel-baseline": "baseline"}
BASELINE = "ort-kernel"
INPUT_NAMES = ("mc_ms_feat", "spatial_shape", "scale_start_index", "sampling_location", "weights")
TARGETS = {"torch-official": 20.0, "ort-gridsample": 30.0}  # kernel speedup wanted over each
MEMCPY_BYTES = 256 << 20


def parse_contenders(text: str) -> tuple[str, ...]:
    return contender_list(text, CONTENDERS, BASELINE)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.dfa",
        description="DeformableAggregation micro-benchmark: the C++ kernel in onnxruntime against the official "
        "pure-torch path, our torch op and the pure-ONNX GridSample graph, interleaved.",
    )
    add_arguments(p)
    return p


def add_arguments(p: argparse.ArgumentParser, prefix: str = "") -> None:
    """The options (with `prefix`, e.g. "dfa-", when they join another tool's parser)."""
    p.add_argument(f"--{prefix}iters", type=int, default=20, metavar="N", help="timed iterations (default 20)")
    p.add_argument(f"--{prefix}warmup", type=int, default=3, metavar="N", help="untimed iterations first (default 3)")
    p.add_argument(
        f"--{prefix}anchors",
        type=int,
        default=900,
        metavar="N",
        help="anchors, the first N of the model's 900 (default 900)",
    )
    if not prefix:
        p.add_argument(
            "--threads",
            type=int,
            default=None,
            metavar="N",
            help="torch and onnxruntime intra-op threads (default: all logical CPUs)",
        )
        p.add_argument(
            "--image-size",
            type=parse_size,
            default=(256, 704),
            metavar="HxW",
            help="network input size; the maps are its strides 4, 8, 16, 32 (default 256x704)",
        )
        p.add_argument("--seed", type=int, default=0, help="weights and feature seed (default 0)")
        p.add_argument("--json", metavar="OUT", help="write the results as JSON")
    p.add_argument(
        f"--{prefix}ort-spinning",
        action="store_true",
        help="keep onnxruntime's spinning intra-op pools (runtime.Engine spins during a run and stops after it). Default off: an "
        "idle pool spins for tens of ms after its run and takes a CPU from the contender that runs "
        "next, which slows a short kernel far more than a long graph",
    )
    p.add_argument(
        f"--{prefix}contenders",
        type=parse_contenders,
        default=CONTENDERS,
        metavar="LIST",
        help=f"comma list from {','.join(CONTENDERS)} (default all; {BASELINE} is required)",
    )


# ------------------------------------------------------------------------------- inputs


def realistic_inputs(image_size=(256, 704), num_anchors: int = 900, seed: int = 0) -> dict:
    """The first deformable layer's sampling locations and weights, and random features.

    Returns numpy arrays (the op's layouts, docs/model.md#the-op-and-its-layouts): mc_ms_feat [1, F, C],
    spatial_shape [K, L, 2] int32, scale_start_index [K, L] int32, sampling_location
    [1, A, P, K, 2], weights [1, A, P, K, L, G]; and feature_shapes, the L (h, w).
    """
    import torch

    import export
    from export.weights import deterministic_state_dict
    from runtime.rig import nuscenes_default_rig

    cfg = export.Sparse4DConfig(image_size=tuple(image_size))
    if not 1 <= num_anchors <= cfg.num_anchor:
        raise UsageError(f"--anchors: expected 1..{cfg.num_anchor}, got {num_anchors}")
    model = export.build_model(cfg)
    export.load_checkpoint(model, deterministic_state_dict(model, seed))
    head = model.head
    layer = head.layers[head.order.index("deformable")]
    rig = nuscenes_default_rig(input_size=cfg.image_size)
    h, w = cfg.image_size
    proj = torch.from_numpy(rig.lidar2img().astype(np.float32)[None])
    image_wh = torch.tensor([[[w, h]] * cfg.num_cams], dtype=torch.float32)
    with torch.inference_mode():
        anchor = head.instance_bank.anchor[None, :num_anchors]
        # zeros at the first frame (docs/model.md#zero-initial-features)
        f = head.instance_bank.instance_feature[None, :num_anchors]
        e = head.anchor_encoder(anchor)
        loc = layer.project(layer.kps_generator(anchor, f), proj, image_wh).contiguous().numpy()
        weights = layer.weights(f, e, proj).contiguous().numpy()
    rng = np.random.default_rng(seed)
    feat = rng.standard_normal((1, cfg.num_feature_rows, cfg.embed_dims), dtype=np.float32)
    shape, start = export.ops.feature_layout(cfg.num_cams, cfg.feature_shapes)
    return {
        "mc_ms_feat": feat,
        "spatial_shape": shape.numpy(),
        "scale_start_index": start.numpy(),
        "sampling_location": loc,
        "weights": weights,
        "feature_shapes": cfg.feature_shapes,
    }


def inside_mask(loc: np.ndarray) -> np.ndarray:
    """[bs, A, P, K] bool: the kernel's validity test 0 < u < 1 and 0 < v < 1 (docs/model.md#the-sampling-rule)."""
    u, v = loc[..., 0], loc[..., 1]
    return (u > 0) & (u < 1) & (v > 0) & (v < 1)


def kernel_traffic(x: dict) -> dict:
    """Bytes the kernel touches: per valid (anchor, point, camera) sample and level, 4 corner
    rows of C float32 and G weights; every location; the output once."""
    loc, w, feat = x["sampling_location"], x["weights"], x["mc_ms_feat"]
    bs, A, P, K, L, G = w.shape
    C = feat.shape[2]
    inside = inside_mask(loc)
    valid = int(inside.sum())
    out = {
        "valid_samples": valid,
        "feature_bytes": valid * L * 4 * C * 4,
        "weight_bytes": valid * L * G * 4,
        "location_bytes": int(loc.size) * 4,
        "output_bytes": bs * A * C * 4,
    }
    out["total_bytes"] = sum(v for k, v in out.items() if k.endswith("_bytes"))
    # Distinct feature rows among those corners (inside their map): what must come from memory at least once.
    b, _, _, cam = np.nonzero(inside)
    uv = loc[inside]  # [valid, 2]
    rows = []
    for lvl in range(L):
        h, w = x["spatial_shape"][cam, lvl, 0], x["spatial_shape"][cam, lvl, 1]
        x0 = np.floor(uv[:, 0] * w - 0.5).astype(np.int64)
        y0 = np.floor(uv[:, 1] * h - 0.5).astype(np.int64)
        for dy in (0, 1):
            for dx in (0, 1):
                xi, yi = x0 + dx, y0 + dy
                ok = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
                base = b * feat.shape[1] + x["scale_start_index"][cam, lvl]
                rows.append((base + yi * w + xi)[ok])
    out["unique_feature_rows"] = int(np.unique(np.concatenate(rows)).size)
    out["unique_feature_bytes"] = out["unique_feature_rows"] * C * 4
    return out


def memcpy_bandwidth(nbytes: int = MEMCPY_BYTES, repeats: int = 5) -> dict:
    """numpy copy of an nbytes array, best of `repeats`: GB/s copied and GB/s moved (read + write)."""
    src = np.ones(nbytes // 4, dtype=np.float32)
    dst = np.empty_like(src)
    np.copyto(dst, src)  # fault the pages in first
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        np.copyto(dst, src)
        best = min(best, time.perf_counter() - t0)
    return {"bytes": nbytes, "best_s": best, "copy_gbps": nbytes / best / 1e9, "traffic_gbps": 2 * nbytes / best / 1e9}


# --------------------------------------------------------------------------- contenders


def official_torch_aggregation(feature_maps, sampling_location, weights):
    """The official pure-torch deformable aggregation, one grid_sample per camera and level.

    feature_maps: K lists of L tensors [bs, C, h, w]; sampling_location [bs, A, P, K, 2];
    weights [bs, A, K, L, P, G] (the official layout) -> [bs, A, C].
    """
    import torch
    import torch.nn.functional as F

    bs, A, P, K, _ = sampling_location.shape
    L, G = weights.shape[3], weights.shape[5]
    C = feature_maps[0][0].shape[1]
    grid = sampling_location * 2 - 1
    per_cam = []
    for cam in range(K):
        g = grid[:, :, :, cam]  # [bs, A, P, 2]
        per_level = [
            F.grid_sample(feature_maps[cam][lvl], g, mode="bilinear", padding_mode="zeros", align_corners=False)
            for lvl in range(L)
        ]  # L x [bs, C, A, P]
        per_cam.append(torch.stack(per_level, dim=1))  # [bs, L, C, A, P]
    features = torch.stack(per_cam, dim=1).permute(0, 4, 1, 2, 5, 3)  # [bs, A, K, L, P, C]
    # multi_view_level_fusion: weight each group's channels, sum cameras and levels, then points.
    fused = (weights[..., None] * features.reshape(bs, A, K, L, P, G, C // G)).sum(dim=(2, 3))
    return fused.reshape(bs, A, P, C).sum(dim=2)


def kernel_session(threads: int, spinning: bool = False, isa: str | None = None):
    """An onnxruntime session of the one-node sparse4d::DeformableAggregation graph.

    isa: None (the kernel picks the best variant) or a SPARSE4D_KERNEL_ISA value
    ("avx512", "avx2", "baseline"), set while the session creates its kernel.
    """
    import onnxruntime as ort
    from onnx import TensorProto, helper

    from runtime._custom_ops import custom_op_library

    types = (TensorProto.FLOAT, TensorProto.INT32, TensorProto.INT32, TensorProto.FLOAT, TensorProto.FLOAT)
    inputs = [helper.make_tensor_value_info(n, t, None) for n, t in zip(INPUT_NAMES, types)]
    output = helper.make_tensor_value_info("output", TensorProto.FLOAT, None)
    node = helper.make_node("DeformableAggregation", list(INPUT_NAMES), ["output"], domain="sparse4d")
    graph = helper.make_graph([node], "deformable_aggregation", inputs, [output])
    model = helper.make_model(
        graph, ir_version=8, opset_imports=[helper.make_opsetid("", 17), helper.make_opsetid("sparse4d", 1)]
    )
    so = _session_options(threads, spinning)
    so.register_custom_ops_library(custom_op_library())
    saved = os.environ.get("SPARSE4D_KERNEL_ISA")
    if isa is not None:
        os.environ["SPARSE4D_KERNEL_ISA"] = isa
    try:
        return ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])
    finally:
        if saved is None:
            os.environ.pop("SPARSE4D_KERNEL_ISA", None)
        else:
            os.environ["SPARSE4D_KERNEL_ISA"] = saved


def gridsample_session(x: dict, threads: int, workdir, spinning: bool = False):
    """grid_sample_aggregation(strict_border=True) exported with the dynamo exporter, in onnxruntime."""
    import onnxruntime as ort
    import torch

    from export.cache import quiet_exporter
    from export.ops import grid_sample_aggregation

    shapes = tuple(tuple(s) for s in x["feature_shapes"])

    class GridSampleAggregation(torch.nn.Module):
        def forward(self, mc_ms_feat, sampling_location, weights):
            return grid_sample_aggregation(mc_ms_feat, shapes, sampling_location, weights, strict_border=True)

    path = Path(workdir) / "grid_sample_aggregation.onnx"
    args = tuple(torch.from_numpy(x[k]) for k in ("mc_ms_feat", "sampling_location", "weights"))
    with quiet_exporter(), torch.no_grad():
        torch.onnx.export(
            GridSampleAggregation(),
            args,
            str(path),
            dynamo=True,
            opset_version=18,
            input_names=["mc_ms_feat", "sampling_location", "weights"],
            output_names=["output"],
            verbose=False,
        )
    return ort.InferenceSession(str(path), _session_options(threads, spinning), providers=["CPUExecutionProvider"])


def _session_options(threads: int, spinning: bool = False):
    import onnxruntime as ort

    so = ort.SessionOptions()
    if not spinning:
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    return so


def make_contenders(
    x: dict, names, threads: int, workdir, spinning: bool = False, progress=print, skipped: dict | None = None
) -> dict:
    """name -> a no-argument callable returning the [bs, A, C] numpy output.

    A kernel variant that this CPU or build lacks is left out, its reason put in `skipped`.
    """
    import torch

    from export.ops import deformable_aggregation

    feeds = {k: x[k] for k in INPUT_NAMES}
    fns: dict[str, Callable[[], np.ndarray]] = {}
    for name in names:
        t0 = time.perf_counter()
        if name == "ort-kernel" or name in KERNEL_ISA:
            try:
                sess = kernel_session(threads, spinning, KERNEL_ISA.get(name))
            except Exception as e:  # a variant this CPU or build lacks: the others still run
                if name not in KERNEL_ISA:
                    raise
                reason = str(e).splitlines()[-1]
                progress(f"[dfa] {name} skipped: {reason}")
                if skipped is not None:
                    skipped[name] = reason
                continue

            def kernel(s=sess) -> np.ndarray:
                return s.run(None, feeds)[0]

            fns[name] = kernel
        elif name == "torch-official":
            maps = camera_maps(x)
            loc = torch.from_numpy(x["sampling_location"])
            w_official = torch.from_numpy(np.ascontiguousarray(x["weights"].transpose(0, 1, 3, 4, 2, 5)))

            def official(maps=maps, loc=loc, w=w_official):
                with torch.inference_mode():
                    return official_torch_aggregation(maps, loc, w).numpy()

            fns[name] = official
        elif name == "torch-op":
            args = tuple(torch.from_numpy(x[k]) for k in INPUT_NAMES)

            def op(args=args):
                with torch.inference_mode():
                    return deformable_aggregation(*args).numpy()

            fns[name] = op
        elif name == "ort-gridsample":
            progress("[dfa] exporting the GridSample graph (torch.onnx.export, dynamo) ...")
            sess = gridsample_session(x, threads, workdir, spinning)
            gs_feeds = {k: x[k] for k in ("mc_ms_feat", "sampling_location", "weights")}

            def gridsample(s=sess, feeds=gs_feeds) -> np.ndarray:
                return s.run(None, feeds)[0]

            fns[name] = gridsample
        progress(f"[dfa] {name} ready in {time.perf_counter() - t0:.1f} s")
    return fns


def camera_maps(x: dict) -> list:
    """mc_ms_feat [bs, F, C] -> per camera, per level, contiguous NCHW maps [bs, C, h, w], as the FPN hands them over."""
    import torch

    feat = torch.from_numpy(x["mc_ms_feat"])
    bs, _, C = feat.shape
    K = x["spatial_shape"].shape[0]
    per_cam = feat.reshape(bs, K, sum(h * w for h, w in x["feature_shapes"]), C)
    maps: list[list] = [[] for _ in range(K)]
    offset = 0
    for h, w in x["feature_shapes"]:
        for cam in range(K):
            maps[cam].append(
                per_cam[:, cam, offset : offset + h * w].reshape(bs, h, w, C).permute(0, 3, 1, 2).contiguous()
            )
        offset += h * w
    return maps


def strict_official_difference(x: dict, kernel_out: np.ndarray) -> float:
    """max |official path - kernel| with the weights of outside samples zeroed (the kernel's border)."""
    import torch

    w = x["weights"] * inside_mask(x["sampling_location"])[..., None, None]
    maps = camera_maps(x)
    with torch.inference_mode():
        out = official_torch_aggregation(
            maps,
            torch.from_numpy(x["sampling_location"]),
            torch.from_numpy(np.ascontiguousarray(w.transpose(0, 1, 3, 4, 2, 5))),
        )
    return float(np.abs(out.numpy() - kernel_out).max())


# --------------------------------------------------------------------------------- run


def run(
    iters: int = 20,
    warmup: int = 3,
    anchors: int = 900,
    contenders=CONTENDERS,
    threads: int | None = None,
    image_size=(256, 704),
    seed: int = 0,
    spinning: bool = False,
    progress=print,
) -> dict:
    """The whole benchmark; returns the JSON-ready results."""
    import torch

    if iters < 1:
        raise UsageError(f"--iters: expected >= 1, got {iters}")
    if warmup < 0:
        raise UsageError(f"--warmup: expected >= 0, got {warmup}")
    threads = threads or os.cpu_count() or 1
    torch.set_num_threads(threads)
    t_start = time.perf_counter()
    x = realistic_inputs(image_size, anchors, seed)
    bs, A, P, K, L, G = x["weights"].shape
    C = x["mc_ms_feat"].shape[2]
    inside = inside_mask(x["sampling_location"])
    progress(
        f"[dfa] {A} anchors x {P} points x {K} cams x {L} levels x {C} channels x {G} groups, "
        f"maps {' '.join(f'{h}x{w}' for h, w in x['feature_shapes'])}; "
        f"{100 * inside.mean():.1f}% of (anchor, point, camera) samples inside (0,1)^2"
    )
    names = [n for n in CONTENDERS if n in contenders]
    with tempfile.TemporaryDirectory(prefix="sparse4d-dfa-") as workdir:
        skipped: dict[str, str] = {}
        fns = make_contenders(x, names, threads, workdir, spinning, progress, skipped)
        names = [n for n in names if n in fns]
        outputs = {}
        progress(f"[dfa] warm-up: {warmup} iteration(s) of each")
        for _ in range(warmup):
            for name in names:
                outputs[name] = fns[name]()
        samples: dict[str, list[float]] = {n: [] for n in names}
        progress(f"[dfa] timing {iters} interleaved iterations ...")
        meter = CpuMeter()
        for i in range(iters):
            order = names[i % len(names) :] + names[: i % len(names)]  # rotate who goes first
            for name in order:
                t0 = time.perf_counter()
                out = fns[name]()
                samples[name].append(time.perf_counter() - t0)
                outputs[name] = out
        contention = meter.stop()
    kernel_out = outputs[BASELINE]
    results = {}
    for name in names:
        results[name] = summarize(samples[name])
        results[name]["max_abs_diff_vs_kernel"] = float(np.abs(outputs[name] - kernel_out).max())
    if "torch-official" in results:
        results["torch-official"]["max_abs_diff_vs_kernel_strict_border"] = strict_official_difference(x, kernel_out)
    ratios = {n: speedup(samples[n], samples[BASELINE]) for n in names if n != BASELINE}
    targets = [
        Target(f"kernel speedup over {n} (paired median)", ratios[n]["paired_median"], t, ">=")
        for n, t in TARGETS.items()
        if n in ratios
    ]
    traffic = kernel_traffic(x)
    memcpy = memcpy_bandwidth()
    kernel_s = results[BASELINE]["median_ms"] / 1e3
    implied = traffic["total_bytes"] / kernel_s / 1e9
    implied_unique = traffic["unique_feature_bytes"] / kernel_s / 1e9
    return {
        "benchmark": "dfa",
        "environment": environment(threads),
        "config": {
            "anchors": A,
            "points": P,
            "cams": K,
            "levels": L,
            "channels": C,
            "groups": G,
            "image_size": list(image_size),
            "feature_shapes": [list(s) for s in x["feature_shapes"]],
            "iters": iters,
            "warmup": warmup,
            "seed": seed,
            "contenders": names,
            "ort_spinning": spinning,
        },
        "inside_share": float(inside.mean()),
        "cameras_per_point": float(inside.sum(axis=-1).mean()),
        "contenders": results,
        "skipped": skipped,
        "speedup_of_kernel": ratios,
        "targets": [t.to_dict() for t in targets],
        "contention": contention,
        "bandwidth": {
            **traffic,
            "kernel_median_s": kernel_s,
            "implied_gbps": implied,
            "implied_unique_gbps": implied_unique,
            "memcpy": memcpy,
            "fraction_of_memcpy_traffic": implied / memcpy["traffic_gbps"],
        },
        "wall_s": time.perf_counter() - t_start,
    }


def report(res: dict) -> str:
    """The human-readable summary of `run`'s results."""
    c = res["config"]
    lines = [
        f"DeformableAggregation, {c['anchors']} anchors x {c['points']} pts x {c['cams']} cams x "
        f"{c['levels']} levels x {c['channels']} ch x {c['groups']} groups, maps "
        + " ".join(f"{h}x{w}" for h, w in c["feature_shapes"]),
        f"{res['environment']['cpu_model']} (ISA class {res['environment'].get('isa_class', '?')}), "
        f"{res['environment']['threads']} thread(s)"
        f", onnxruntime spinning {'on' if c['ort_spinning'] else 'off'}; "
        f"{100 * res['inside_share']:.1f}% of samples inside (0,1)^2, "
        f"{res['cameras_per_point']:.2f} cameras per key point",
        "",
    ]
    rows = []
    for name, r in res["contenders"].items():
        sp = res["speedup_of_kernel"].get(name)
        rows.append(
            [
                name,
                ms(r["median_ms"]),
                ms(r["p90_ms"]),
                r["n"],
                "1.00x" if name == BASELINE else times(sp["paired_median"]),
                f"{r['max_abs_diff_vs_kernel']:.2e}",
            ]
        )
    lines.append(table(["contender", "median ms", "p90 ms", "n", "kernel speedup", "max|diff| vs kernel"], rows))
    for name, reason in res.get("skipped", {}).items():
        lines.append(f"{name}: skipped ({reason})")
    if "torch-official" in res["contenders"]:
        lines.append(
            f"(torch-official uses the official non-strict border; with the kernel's strict border its "
            f"max|diff| is {res['contenders']['torch-official']['max_abs_diff_vs_kernel_strict_border']:.2e})"
        )
    b = res["bandwidth"]
    lines += [
        "",
        f"kernel memory traffic: {b['valid_samples']} valid samples x {c['levels']} levels; "
        f"features {b['feature_bytes'] / 1e6:.1f} MB + weights {b['weight_bytes'] / 1e6:.2f} MB + "
        f"locations {b['location_bytes'] / 1e6:.2f} MB + output {b['output_bytes'] / 1e6:.2f} MB "
        f"= {b['total_bytes'] / 1e6:.1f} MB per call",
        f"implied {b['implied_gbps']:.1f} GB/s vs memcpy {b['memcpy']['traffic_gbps']:.1f} GB/s "
        f"(read + write of a 256 MiB numpy copy, 1 thread; {b['memcpy']['copy_gbps']:.1f} GB/s copied) "
        f"= {100 * b['fraction_of_memcpy_traffic']:.0f}%",
        "(bytes touched, not unique bytes: rows shared by nearby samples come from cache; the "
        f"{b['unique_feature_rows']} distinct feature rows are {b['unique_feature_bytes'] / 1e6:.1f} MB, "
        f"{b['implied_unique_gbps']:.1f} GB/s)",
        "",
        contention_note(res["contention"], "the timed iterations"),
        "",
        "targets:",
    ]
    lines += [Target(t["name"], t["value"], t["threshold"], t["op"], t["unit"]).line() for t in res["targets"]]
    if not res["targets"]:
        lines.append("  (none: the targets compare the kernel with torch-official and ort-gridsample)")
    return "\n".join(lines)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return run_cli("dfa", lambda: _main(args))


def _main(args) -> int:
    res = run(
        iters=args.iters,
        warmup=args.warmup,
        anchors=args.anchors,
        contenders=args.contenders,
        threads=args.threads,
        image_size=args.image_size,
        seed=args.seed,
        spinning=args.ort_spinning,
        progress=lambda m: print(m, flush=True),
    )
    print()
    print(report(res), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1) + "\n")
        print(f"\n[dfa] wrote {args.json}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
