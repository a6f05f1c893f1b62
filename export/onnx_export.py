"""ONNX export: encoder.onnx, head_first.onnx, head_temporal.onnx and manifest.json.

Exporter: the torch.export-based `torch.onnx.export(dynamo=True)`, with a translation table
that maps `sparse4d::deformable_aggregation` to the custom node `sparse4d::DeformableAggregation`
(or, with deformable="gridsample", the head is traced through `grid_sample_aggregation` with
the strict border mask, which needs no custom op). The custom op's schema is registered with
`onnx.defs` so that onnx.checker and shape inference type its output.
"""

from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import torch
from onnx import TensorProto, TypeProto
from onnx.defs import OpSchema

from runtime.errors import InputError
from runtime.manifest import MANIFEST_FORMAT, MANIFEST_VERSIONS, sha256_of, update_manifest, write_manifest

from .config import ATTENTION_IMPLS, DEFORMABLE_IMPLS, Sparse4DConfig
from .head import DeformableFeatureAggregation, MultiheadAttention
from .model import HEAD_OUTPUTS, Encoder, HeadFirst, HeadTemporal, Sparse4D

OP_DOMAIN, OP_TYPE, OP_VERSION = "sparse4d", "DeformableAggregation", 1
# Version 2: "files" holds the SHA-256 of every file written (the .onnx and .data files);
# runtime.Engine checks them at load and refuses version 1 (its .data files had no hash).
MANIFEST_VERSION = MANIFEST_VERSIONS[-1]  # the format and versions live with their reader, runtime.manifest

GRAPH_INPUTS = {
    "encoder": ("img",),
    "head_first": ("feature", "projection_mat", "image_wh", "camera_mask"),
    "head_temporal": (
        "feature",
        "projection_mat",
        "image_wh",
        "cached_feature",
        "cached_anchor",
        "mask",
        "time_interval",
        "camera_mask",
    ),
}
GRAPH_OUTPUTS = {"encoder": ("feature",), "head_first": HEAD_OUTPUTS, "head_temporal": HEAD_OUTPUTS}


def _infer_deformable_aggregation(ctx) -> None:
    """Output [bs, A, C] float32 from mc_ms_feat [bs, F, C] and sampling_location [bs, A, P, K, 2]."""
    feat, loc = ctx.get_input_type(0), ctx.get_input_type(3)
    out = TypeProto()
    out.tensor_type.elem_type = TensorProto.FLOAT
    fd, ld = feat.tensor_type.shape.dim, loc.tensor_type.shape.dim
    if len(fd) == 3 and len(ld) == 5:
        for d in (fd[0], ld[1], fd[2]):
            out.tensor_type.shape.dim.add().CopyFrom(d)
    ctx.set_output_type(0, out)


def register_onnx_schema() -> None:
    """Make `sparse4d::DeformableAggregation` known to onnx (checker, shape inference, onnxscript)."""
    try:
        onnx.defs.get_schema(OP_TYPE, OP_VERSION, OP_DOMAIN)
        return
    except onnx.defs.SchemaError:
        pass
    P = OpSchema.FormalParameter
    schema = OpSchema(
        OP_TYPE,
        OP_DOMAIN,
        OP_VERSION,
        doc="Sparse4D deformable aggregation with the official CUDA kernel's semantics "
        "(docs/model.md#the-sampling-rule).",
        inputs=[
            P("mc_ms_feat", "T"),
            P("spatial_shape", "I"),
            P("scale_start_index", "J"),
            P("sampling_location", "T"),
            P("weights", "T"),
        ],
        outputs=[P("output", "T")],
        type_constraints=[
            ("T", ["tensor(float)"], "features and weights"),
            ("I", ["tensor(int32)", "tensor(int64)"], "spatial shapes"),
            ("J", ["tensor(int32)", "tensor(int64)"], "start indices"),
        ],
    )
    schema.set_type_and_shape_inference_function(_infer_deformable_aggregation)
    onnx.defs.register_schema(schema)


def _infer_multi_head_attention(ctx) -> None:
    """Output: the query's type and shape [bs, Nq, D]."""
    ctx.set_output_type(0, ctx.get_input_type(0))


def register_attention_schema() -> None:
    """The part of onnxruntime's com.microsoft.MultiHeadAttention (v1) the fused export uses
    (query, key, value; num_heads), so that onnx.checker and shape inference accept it."""
    try:
        onnx.defs.get_schema("MultiHeadAttention", 1, "com.microsoft")
        return
    except onnx.defs.SchemaError:
        pass
    P = OpSchema.FormalParameter
    schema = OpSchema(
        "MultiHeadAttention",
        "com.microsoft",
        1,
        doc="onnxruntime's fused multi-head attention (contrib op); only query, key and value are used here.",
        inputs=[P("query", "T"), P("key", "T"), P("value", "T")],
        outputs=[P("output", "T")],
        type_constraints=[("T", ["tensor(float)"], "projected query, key and value")],
        attributes=[OpSchema.Attribute("num_heads", OpSchema.AttrType.INT, "number of heads")],
    )
    schema.set_type_and_shape_inference_function(_infer_multi_head_attention)
    onnx.defs.register_schema(schema)


def _translation_table() -> dict:
    import onnxscript

    register_onnx_schema()
    register_attention_schema()
    sparse4d = onnxscript.values.Opset(OP_DOMAIN, OP_VERSION)

    def deformable_aggregation(mc_ms_feat, spatial_shape, scale_start_index, sampling_location, weights):
        return sparse4d.DeformableAggregation(mc_ms_feat, spatial_shape, scale_start_index, sampling_location, weights)

    msft = onnxscript.values.Opset("com.microsoft", 1)

    def multi_head_attention(q, k, v, num_heads: int):
        return msft.MultiHeadAttention(q, k, v, num_heads=num_heads)

    return {
        torch.ops.sparse4d.deformable_aggregation.default: deformable_aggregation,
        torch.ops.sparse4d.multi_head_attention.default: multi_head_attention,
    }


@contextlib.contextmanager
def _layers_set(model: Sparse4D, kind: type, **values):
    """Temporarily set attributes `values` on every `kind` layer of the model."""
    layers = [m for m in model.modules() if isinstance(m, kind)]
    saved = [{k: getattr(m, k) for k in values} for m in layers]
    for m in layers:
        for k, v in values.items():
            setattr(m, k, v)
    try:
        yield
    finally:
        for m, old in zip(layers, saved):
            for k, v in old.items():
                setattr(m, k, v)


def deformable_mode(model: Sparse4D, deformable: str):
    """Temporarily switch every DFA layer to `deformable` ("custom": the op, "gridsample": strict grid_sample)."""
    return _layers_set(model, DeformableFeatureAggregation, impl=deformable, strict_border=True)


def attention_mode(model: Sparse4D, attention: str):
    """Temporarily set every attention layer's core to `attention` ("plain": MatMul/Softmax,
    "fused": onnxruntime's com.microsoft.MultiHeadAttention)."""
    return _layers_set(model, MultiheadAttention, fused=attention == "fused")


def example_inputs(cfg: Sparse4DConfig, seed: int = 0) -> dict[str, np.ndarray]:
    """Plausible inputs for every graph input name: a nuScenes-like rig, anchors in view."""
    from runtime.rig import nuscenes_default_rig

    rng = np.random.default_rng(seed)
    h, w = cfg.image_size
    K = cfg.num_cams
    rig = nuscenes_default_rig(input_size=(h, w))
    l2i = rig.lidar2img()
    proj = np.stack([l2i[i % len(l2i)] for i in range(K)]).astype(np.float32)[None]
    anchor = np.concatenate(
        [
            rng.uniform(-40, 40, (cfg.num_temp_instances, 2)),
            rng.uniform(-2, 1, (cfg.num_temp_instances, 1)),
            np.log([1.9, 4.5, 1.7]) + rng.normal(0, 0.2, (cfg.num_temp_instances, 3)),
            np.sin(t := rng.uniform(-np.pi, np.pi, (cfg.num_temp_instances, 1))),
            np.cos(t),
            rng.normal(0, 1, (cfg.num_temp_instances, 3)),
        ],
        1,
    ).astype(np.float32)[None]
    return {
        "img": rng.normal(0, 1, (1, K, 3, h, w)).astype(np.float32),
        "feature": rng.normal(0, 1, (1, cfg.num_feature_rows, cfg.embed_dims)).astype(np.float32),
        "projection_mat": proj,
        "image_wh": np.tile(np.array([[[w, h]]], np.float32), (1, K, 1)),
        "cached_feature": rng.normal(0, 1, (1, cfg.num_temp_instances, cfg.embed_dims)).astype(np.float32),
        "cached_anchor": anchor,
        "mask": np.array([True]),
        "time_interval": np.array([0.5], np.float32),
        "camera_mask": np.ones((1, K), np.float32),
    }


def _value_info(vi) -> dict:
    t = vi.type.tensor_type
    shape = [d.dim_value if d.HasField("dim_value") else d.dim_param for d in t.shape.dim]
    return {"shape": shape, "dtype": onnx.helper.tensor_dtype_to_np_dtype(t.elem_type).name}


def check_graph(path: Path) -> onnx.ModelProto:
    """onnx.checker, then strict shape inference with the custom op typed."""
    register_onnx_schema()
    register_attention_schema()
    onnx.checker.check_model(str(path))
    model = onnx.load(str(path))
    return onnx.shape_inference.infer_shapes(model, strict_mode=True)


def export_model(
    model: Sparse4D,
    out_dir,
    deformable: str = "custom",
    opset: int = 18,
    checkpoint: dict | None = None,
    progress=print,
    attention: str = "plain",
    encoder_cameras: int | None = None,
) -> dict:
    """Write the three graphs and manifest.json into out_dir; returns the manifest.

    attention: "plain" (MatMul/Softmax, the exact path) or "fused" (onnxruntime's
    com.microsoft.MultiHeadAttention in both heads).
    encoder_cameras: cameras per encoder run (a divisor of num_cams; None: all of them). The
    Engine runs a smaller encoder once per group of cameras: the same features, bit for bit,
    with the activations of fewer images alive at a time.
    """
    if deformable not in DEFORMABLE_IMPLS:
        raise InputError("deformable", f"expected one of {DEFORMABLE_IMPLS}, got {deformable!r}")
    if attention not in ATTENTION_IMPLS:
        raise InputError("attention", f"expected one of {ATTENTION_IMPLS}, got {attention!r}")
    cfg = model.cfg
    Ke = cfg.num_cams if encoder_cameras is None else encoder_cameras
    if not isinstance(Ke, int) or Ke < 1 or cfg.num_cams % Ke != 0:
        raise InputError("encoder_cameras", f"expected a divisor of num_cams = {cfg.num_cams}, got {encoder_cameras!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    x = {k: torch.from_numpy(v) for k, v in example_inputs(cfg).items()}
    x["img"] = x["img"][:, :Ke].contiguous()
    modules = {
        "encoder": Encoder(model).eval(),
        "head_first": HeadFirst(model).eval(),
        "head_temporal": HeadTemporal(model).eval(),
    }
    table = _translation_table()
    graphs: dict[str, dict[str, Any]] = {}
    model.eval()
    with deformable_mode(model, deformable), attention_mode(model, attention), torch.no_grad():
        for name, module in modules.items():
            t0 = time.perf_counter()
            progress(f"[export] {name}.onnx ...")
            path = out / f"{name}.onnx"
            torch.onnx.export(
                module,
                tuple(x[k] for k in GRAPH_INPUTS[name]),
                str(path),
                dynamo=True,
                input_names=list(GRAPH_INPUTS[name]),
                output_names=list(GRAPH_OUTPUTS[name]),
                custom_translation_table=table,
                opset_version=opset,
                verbose=False,
            )
            inferred = check_graph(path)
            uses_op = any(n.domain == OP_DOMAIN for n in inferred.graph.node)
            data = path.with_name(path.name + ".data")
            graphs[name] = {
                "file": path.name,
                "external_data": data.name if data.exists() else None,
                "sha256": sha256_of(path),
                "inputs": {vi.name: _value_info(vi) for vi in inferred.graph.input},
                "outputs": {vi.name: _value_info(vi) for vi in inferred.graph.output},
                "uses_custom_op": uses_op,
            }
            progress(
                f"[export] {name}.onnx written and checked in {time.perf_counter() - t0:.1f} s"
                f" ({len(inferred.graph.node)} nodes{', custom op' if uses_op else ''})"
            )
    import onnxruntime

    manifest = {
        "format": MANIFEST_FORMAT,
        "version": MANIFEST_VERSION,
        "config": cfg.to_dict(),
        "image_size": list(cfg.image_size),
        "num_cams": cfg.num_cams,
        "strides": list(cfg.strides),
        "feature_shapes": [list(s) for s in cfg.feature_shapes],
        "num_feature_rows": cfg.num_feature_rows,
        "class_names": list(cfg.class_names),
        "num_anchor": cfg.num_anchor,
        "num_temp_instances": cfg.num_temp_instances,
        "deformable": deformable,
        "attention": attention,
        **({"encoder_cameras": Ke} if Ke != cfg.num_cams else {}),
        "custom_op": {"domain": OP_DOMAIN, "op_type": OP_TYPE, "version": OP_VERSION}
        if deformable == "custom"
        else None,
        "opset": opset,
        "graphs": graphs,
        "versions": {"torch": torch.__version__, "onnx": onnx.__version__, "onnxruntime": onnxruntime.__version__},
        "checkpoint": checkpoint or {},
        "files": {
            f: sha256_of(out / f) for g in graphs.values() for f in (g["file"], g["external_data"]) if f is not None
        },
    }
    write_manifest(out, manifest)
    return manifest


def verify_export(model: Sparse4D, out_dir, threads: int | None = None, progress=print) -> dict[str, np.ndarray]:
    """Run each graph in onnxruntime (runtime.Engine) and torch eager on example inputs.

    Returns, per "graph.output", the max |onnxruntime - torch| of each row along axis 1 (the
    instance slots of the heads [N], the feature rows of the encoder [F]), float64."""
    from runtime.engine import Engine

    from .engine import TorchEngine

    engine = Engine(out_dir, threads=threads)
    ref = TorchEngine(model)
    manifest = engine.manifest
    x = example_inputs(model.cfg, seed=1)
    diffs: dict[str, np.ndarray] = {}
    with deformable_mode(model, manifest["deformable"]):
        pairs = {
            "encoder": ({"feature": engine.encode(x["img"])}, {"feature": ref.encode(x["img"])}),
            "head_first": tuple(e.head_first(*(x[k] for k in GRAPH_INPUTS["head_first"])) for e in (engine, ref)),
            "head_temporal": tuple(
                e.head_temporal(*(x[k] for k in GRAPH_INPUTS["head_temporal"])) for e in (engine, ref)
            ),
        }
    for name, (got, want) in pairs.items():
        for key in want:
            d = np.abs(np.asarray(got[key], np.float64) - np.asarray(want[key], np.float64))
            diffs[f"{name}.{key}"] = d.reshape(d.shape[0] * d.shape[1], -1).max(axis=1)
        worst = max((k for k in diffs if k.startswith(name + ".")), key=lambda k: float(diffs[k].max()))
        progress(f"[verify] {name}: max |onnxruntime - torch| = {diffs[worst].max():.3g} ({worst.split('.', 1)[1]})")
    return diffs


VERIFY_TOLERANCE = 1e-2  # default max |onnxruntime - torch| per output on the example inputs
# The temporal graph picks the top (N - N_t) fresh instances by layer-1 confidence (InstanceBank.update,
# docs/model.md#the-update-after-the-first-layer): where two confidences are closer than float
# rounding the two engines may pick different instances, and those few slots then differ entirely.
# Up to this share of its slots may be over the tolerance (a swap at the top-k boundary); every
# other slot and every other graph must be within it.
TOPK_SWAP_SHARE = 0.01


@dataclass
class Verification:
    """The verify step's outcome against one tolerance.

    worst, over, slots: per "graph.output", the largest difference, the rows over the tolerance and the
    rows in all; allowed: how many head_temporal slots may be over it (top-k swaps); failures: one
    phrase per failing output, worst first (empty when the export passed).
    """

    tolerance: float
    worst: dict[str, float]
    over: dict[str, int]
    slots: dict[str, int]
    allowed: int
    failures: list[str]

    @property
    def passed(self) -> bool:
        return not self.failures

    @classmethod
    def of(cls, diffs: dict[str, np.ndarray], tolerance: float = VERIFY_TOLERANCE) -> Verification:
        """diffs: verify_export's per-row differences."""
        if not tolerance > 0:
            raise ValueError(f"tolerance: expected > 0, got {tolerance}")
        rows = {k: np.asarray(v, np.float64).reshape(-1) for k, v in diffs.items()}
        worst = {k: float(v.max()) if v.size else 0.0 for k, v in rows.items()}
        over = {k: int((~(v <= tolerance)).sum()) for k, v in rows.items()}
        temporal = [k for k in rows if k.startswith("head_temporal.")]
        allowed = int(TOPK_SWAP_SHARE * max((len(rows[k]) for k in temporal), default=0))
        failures = []
        for k in sorted(rows, key=lambda k: -worst[k]):
            if k in temporal and over[k] <= allowed:
                continue
            if over[k]:
                what = (
                    f"{over[k]} of {len(rows[k])} slots over the tolerance, at most {allowed} may be"
                    if k in temporal
                    else "over the tolerance"
                )
                failures.append(f"{k} differs by {worst[k]:.3g} > {tolerance:g} ({what})")
        return cls(tolerance, worst, over, {k: len(v) for k, v in rows.items()}, allowed, failures)

    def verdict(self) -> str:
        """The console line of a passed verify: within the tolerance, and why any output over it still passes."""
        swapped = {k: n for k, n in self.over.items() if n}
        within = [k for k in self.worst if k not in swapped]
        largest = max(within, key=lambda k: self.worst[k], default=None)
        line = f"[verify] passed: onnxruntime matches torch eager within {self.tolerance:g}"
        if not swapped:
            return line + (f" (largest difference {self.worst[largest]:.3g}, {largest})" if largest else "")
        parts = [
            f"{k} differs by {self.worst[k]:.3g} in {n} of {self.slots[k]} slots" for k, n in sorted(swapped.items())
        ]
        return (
            f"{line} in every other slot and output"
            + (f" (largest {self.worst[largest]:.3g}, {largest})" if largest else "")
            + f"; {', '.join(parts)}: instances swapped at the top-k boundary (near-tied confidences pick "
            f"different instances), within the allowance of {self.allowed} slots"
        )


def record_verification(out_dir, diffs: dict[str, np.ndarray], tolerance: float = VERIFY_TOLERANCE) -> Verification:
    """Write the verify result into out_dir/manifest.json and return it (Verification.failures is empty
    when the export passed).

    diffs: verify_export's per-row differences. "verify" in the manifest: tolerance, max_abs_diff and
    rows_over_tolerance per output, max_swapped_slots (head_temporal), passed. A difference that is
    not finite (NaN or Inf out of a graph) is recorded as null: the manifest is strict JSON.
    """
    result = Verification.of(diffs, tolerance)
    record = {
        "tolerance": tolerance,
        "max_abs_diff": {k: _finite_or_none(v) for k, v in sorted(result.worst.items())},
        "rows_over_tolerance": dict(sorted(result.over.items())),
        "max_swapped_slots": result.allowed,
        "passed": result.passed,
        "inputs": "example_inputs(seed=1)",
    }
    # The record is no part of what read_manifest checks (the Engine of verify_export just loaded the folder).
    update_manifest(out_dir, lambda manifest: manifest.update(verify=record), validate=False)
    return result


def _finite_or_none(value: float) -> float | None:
    return value if math.isfinite(value) else None
