"""Operation counts of a model folder's ONNX graphs, per graph and per frame (arithmetic, never a timing).

    python -m benchmarks.opcount MODEL_DIR [--json OUT.json]     (MODEL_DIR: a folder, or `default`)

Counted, from the shapes onnx infers (the exports' shapes are static):
- Conv (also ConvInteger, QLinearConv): output elements x (C_in / group) x kernel area multiply-adds;
- MatMul and Gemm (also MatMulInteger, QLinearMatMul): output elements x the inner dimension K;
- com.microsoft.MultiHeadAttention (fused exports): 2 x bs x N_q x N_kv x D (scores, then the weighted sum);
- sparse4d::DeformableAggregation: bs x A x P x K x L x C weighted sums of 4 bilinear taps, 4 multiply-adds
  each, counted for every sample (the kernel skips the samples outside an image, so this is an upper bound).
Everything else (element-wise ops, normalisations, softmax, pooling, resizing) is left out. A FLOP is 2 x a
multiply-add (int8 graphs: "ops"). A frame runs the encoder num_cams / encoder_cameras times and one head:
head_first on the first frame, head_temporal on every later one.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

from runtime.apps.cli import run_cli

GRAPHS = ("encoder", "head_first", "head_temporal")
DFA = ("sparse4d", "DeformableAggregation")
MHA = ("com.microsoft", "MultiHeadAttention")
DFA_TAPS = 4  # bilinear corners per sample and channel


@dataclass
class GraphCount:
    """Multiply-accumulates of one ONNX graph, by op type. `unknown`: nodes of a counted type whose
    shapes onnx could not infer (counted as 0, so the total is then a lower bound)."""

    name: str
    macs: dict[str, int] = field(default_factory=dict)
    nodes: dict[str, int] = field(default_factory=dict)
    unknown: list[str] = field(default_factory=list)

    @property
    def total_macs(self) -> int:
        return sum(self.macs.values())

    @property
    def flops(self) -> int:
        return 2 * self.total_macs

    def add(self, op: str, macs: int) -> None:
        self.macs[op] = self.macs.get(op, 0) + macs
        self.nodes[op] = self.nodes.get(op, 0) + 1


def _shape(vi) -> list[int] | None:
    """A value_info's dims, None unless every dim is a known positive integer."""
    if not vi.type.HasField("tensor_type") or not vi.type.tensor_type.HasField("shape"):
        return None
    dims = [d.dim_value if d.HasField("dim_value") else 0 for d in vi.type.tensor_type.shape.dim]
    return dims if all(d > 0 for d in dims) else None


def _shapes(model) -> dict[str, list[int]]:
    """Tensor name -> static shape, for the graph's inputs, outputs, inferred values and initializers."""
    g = model.graph
    out: dict[str, list[int]] = {}
    for vi in list(g.input) + list(g.value_info) + list(g.output):
        s = _shape(vi)
        if s is not None:
            out[vi.name] = s
    for init in g.initializer:
        out[init.name] = list(init.dims)
    return out


def _infer(model):
    """onnx shape inference, repeated while a DeformableAggregation or MultiHeadAttention output is typed
    here (onnx knows neither op unless the export registered its schema in this process)."""
    from onnx import TensorProto, helper, shape_inference

    for _ in range(len(model.graph.node) + 1):
        model = shape_inference.infer_shapes(model)
        shapes = _shapes(model)
        added = False
        for node in model.graph.node:
            if (node.domain, node.op_type) not in (DFA, MHA) or node.output[0] in shapes:
                continue
            if (node.domain, node.op_type) == DFA:
                feat, loc = shapes.get(node.input[0]), shapes.get(node.input[3])
                dims = [feat[0], loc[1], feat[2]] if feat and loc and len(feat) == 3 and len(loc) == 5 else None
            else:
                dims = shapes.get(node.input[0])  # the query's shape
            if dims:
                model.graph.value_info.append(helper.make_tensor_value_info(node.output[0], TensorProto.FLOAT, dims))
                added = True
        if not added:
            return model
    return model


def _node_macs(node, shapes: dict[str, list[int]]) -> int | None:
    """Multiply-adds of one counted node, None when a shape it needs is unknown."""
    op = node.op_type
    get = shapes.get
    if op in ("Conv", "ConvInteger", "QLinearConv"):
        w = get(node.input[3 if op == "QLinearConv" else 1])
        y = get(node.output[0])
        return math.prod(y) * math.prod(w[1:]) if w and y else None
    if op in ("MatMul", "MatMulInteger", "QLinearMatMul", "Gemm"):
        a, y = get(node.input[0]), get(node.output[0])
        if not a or not y:
            return None
        k = a[-1]
        if op == "Gemm" and any(at.name == "transA" and at.i for at in node.attribute):
            k = a[0]
        return math.prod(y) * k
    if (node.domain, op) == MHA:
        q, kv = get(node.input[0]), get(node.input[1])
        return 2 * q[0] * q[1] * kv[1] * q[2] if q and kv and len(q) == 3 and len(kv) == 3 else None
    if (node.domain, op) == DFA:
        feat, w = get(node.input[0]), get(node.input[4])  # [bs, F, C], [bs, A, P, K, L, G]
        if not feat or not w or len(w) != 6:
            return None
        return math.prod(w[:5]) * feat[2] * DFA_TAPS
    return None


COUNTED = {"Conv", "ConvInteger", "QLinearConv", "MatMul", "MatMulInteger", "QLinearMatMul", "Gemm"}


def count_graph(path) -> GraphCount:
    """The GraphCount of one .onnx file (its external weight data is not read)."""
    import onnx

    model = _infer(onnx.load(str(path), load_external_data=False))
    shapes = _shapes(model)
    count = GraphCount(Path(path).stem)
    for node in model.graph.node:
        if node.op_type not in COUNTED and (node.domain, node.op_type) not in (DFA, MHA):
            continue
        macs = _node_macs(node, shapes)
        if macs is None:
            count.unknown.append(node.name or node.op_type)
            macs = 0
        count.add(node.op_type, macs)
    return count


def count_model(model_dir) -> dict:
    """{"graphs": {graph: {"macs", "flops", "by_op", "nodes", "unknown"}}, "encoder_runs", "frame": {"first",
    "temporal"}: {"macs", "flops"}} of a model folder with its manifest (runtime.manifest)."""
    from runtime.manifest import encoder_cameras, read_manifest

    model_dir = Path(model_dir)
    manifest = read_manifest(model_dir)
    graphs = {g: count_graph(model_dir / f"{g}.onnx") for g in GRAPHS}
    runs = manifest["num_cams"] // encoder_cameras(manifest)
    frame = {
        key: graphs["encoder"].total_macs * runs + graphs[head].total_macs
        for key, head in (("first", "head_first"), ("temporal", "head_temporal"))
    }
    return {
        "model_dir": str(model_dir),
        "config": manifest.get("config", {}).get("name"),
        "graphs": {
            g: {"macs": c.total_macs, "flops": c.flops, "by_op": c.macs, "nodes": c.nodes, "unknown": c.unknown}
            for g, c in graphs.items()
        },
        "encoder_runs": runs,
        "frame": {k: {"macs": v, "flops": 2 * v} for k, v in frame.items()},
    }


def report(res: dict) -> str:
    """The plain-text table of count_model's result (G = 1e9)."""
    from benchmarks import table

    rows = []
    for g, c in res["graphs"].items():
        parts = ", ".join(f"{op} {m / 1e9:.3f}" for op, m in sorted(c["by_op"].items(), key=lambda kv: -kv[1]))
        rows.append([g, f"{c['macs'] / 1e9:.3f}", f"{c['flops'] / 1e9:.3f}", parts])
    runs = res["encoder_runs"]
    enc = "encoder" if runs == 1 else f"{runs} x encoder"
    for key, head in (("first", "head_first"), ("temporal", "head_temporal")):
        f = res["frame"][key]
        rows.append([f"frame, {key} ({enc} + {head})", f"{f['macs'] / 1e9:.3f}", f"{f['flops'] / 1e9:.3f}", ""])
    lines = [table(["graph", "GMAC", "GFLOP", "GMAC by op"], rows)]
    for g, c in res["graphs"].items():
        if c["unknown"]:
            lines.append(f"{g}: {len(c['unknown'])} counted node(s) without inferred shapes (lower bound)")
    return "\n".join(lines)


def _main(args) -> int:
    from runtime.apps import UsageError, model_folder

    try:
        import onnx  # noqa: F401
    except ModuleNotFoundError:
        raise UsageError(
            "counting needs onnx (not installed: pip install 'onnx>=1.16'; the test and export extras have it)"
        ) from None
    res = count_model(model_folder(args.model_dir, "MODEL_DIR"))
    print(f"{res['model_dir']} ({res['config']})")
    print(report(res))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1) + "\n")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.opcount", description=__doc__.split("\n\n")[0])
    p.add_argument(
        "model_dir", metavar="MODEL_DIR", help="model folder (encoder/head_first/head_temporal.onnx), or default"
    )
    p.add_argument("--json", default=None, help="also write the counts here")
    args = p.parse_args(argv)
    return run_cli("benchmarks.opcount", lambda: _main(args))


if __name__ == "__main__":
    sys.exit(main())
