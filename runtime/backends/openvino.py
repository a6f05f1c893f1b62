"""OpenVINO runner for the exported ONNX graphs (imports openvino lazily).

OpenVINOGraph(path, precision) reads the same .onnx file as onnxruntime and has the one method
runtime.Engine calls, run(None, feeds) -> list of outputs. A head graph's
sparse4d::DeformableAggregation nodes become an OpenVINO custom op (DeformableAggregation below)
whose evaluate() calls the same C++ kernel as onnxruntime's op, through the library's C entry
point, always in fp32: OpenVINO converts its inputs and output around it. precision:

* "fp32": inference precision hint f32. (OpenVINO's own default on AMX CPUs is bf16, so the
  hint is always set explicitly.)
* "bf16": hint bf16; refused with a clear message on a CPU without AMX or AVX-512 BF16.
* "int8": a QDQ graph (export.precision writes encoder.int8.onnx); OpenVINO runs its quantized
  convolutions in int8 and the rest in f32.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from runtime._custom_ops import deformable_aggregation, output_shape
from runtime.cpuinfo import BF16_FLAGS, cpu_flags  # the CPU's own answer (CPUID on x86), as every ISA choice reads it
from runtime.protocols import StrPath


def _core() -> tuple[Any, Any]:
    try:
        import openvino as ov
    except ImportError as exc:
        raise RuntimeError(
            f"backend='openvino' needs the openvino package: pip install \"sparse4d-edge[openvino]\" ({exc})"
        ) from None
    return ov, ov.Core()


def bf16_support() -> tuple[bool, str]:
    """(True, which ISA) where this CPU runs bf16 natively (AMX or AVX-512 BF16), else (False, why)."""
    flags = cpu_flags()
    have = [f for f in BF16_FLAGS if f in flags]
    if have:
        return True, "+".join(have)
    _, core = _core()
    caps = core.get_property("CPU", "OPTIMIZATION_CAPABILITIES")
    if not flags and "BF16" in caps:
        return True, "OpenVINO reports BF16"
    return False, (
        "bf16 needs a CPU with AMX (amx_bf16) or AVX-512 BF16 (avx512_bf16); this one has neither "
        "(it would emulate bf16, slower than fp32): use precision fp32 or int8"
    )


def _ov_dtype(t: Any) -> str:
    names: dict[str, str] = {
        "f32": "float32",
        "f16": "float16",
        "f64": "float64",
        "i32": "int32",
        "i64": "int64",
        "boolean": "bool",
        "u8": "uint8",
        "i8": "int8",
    }
    name = str(t.get_type_name())
    return names.get(name, name)


def _custom_op_extension(ov: Any, threads: int) -> Any:
    """The ONNX frontend extension that maps sparse4d::DeformableAggregation to the custom op."""
    from openvino.frontend.onnx import ConversionExtension

    class DeformableAggregation(ov.Op):  # type: ignore[misc]  # openvino ships no stubs: ov.Op is Any
        """OpenVINO's view of sparse4d::DeformableAggregation: the five inputs of the onnxruntime op,
        output [bs, A, C] float32; evaluate() runs the C++ kernel on `threads` threads."""

        def __init__(self, inputs: list[Any] | None = None) -> None:
            super().__init__(self)
            if inputs is not None:
                self.set_arguments(inputs)
                self.constructor_validate_and_infer_types()

        def validate_and_infer_types(self) -> None:
            feat, loc = self.get_input_partial_shape(0), self.get_input_partial_shape(3)
            if feat.rank.is_static and loc.rank.is_static and len(feat) == 3 and len(loc) == 5:
                shape = ov.PartialShape([feat[0], loc[1], feat[2]])
            else:  # the kernel reports the bad shape when it runs
                shape = ov.PartialShape.dynamic()
            self.set_output_type(0, ov.Type.f32, shape)

        def clone_with_new_inputs(self, new_inputs: list[Any]) -> DeformableAggregation:
            return DeformableAggregation(new_inputs)

        def visit_attributes(self, visitor: Any) -> bool:
            return True

        def has_evaluate(self) -> bool:
            return True

        def evaluate(self, outputs: list[Any], inputs: list[Any]) -> bool:
            feat, shape, start, loc, weights = (np.asarray(t.data) for t in inputs)
            out_shape = output_shape(feat, loc)
            if out_shape is not None:
                outputs[0].shape = list(out_shape)
                out = np.asarray(outputs[0].data)
            else:
                out = np.empty((0,), np.float32)  # the kernel refuses the shapes, naming them
            deformable_aggregation(feat, shape, start, loc, weights, threads=threads, out=out)
            return True

    def convert(node: Any) -> Any:
        return DeformableAggregation([node.get_input(i) for i in range(5)]).outputs()

    return ConversionExtension("DeformableAggregation", "sparse4d", convert)


class OpenVINOGraph:
    """One ONNX graph compiled by OpenVINO for the CPU.

    path: the .onnx file (external .data beside it). precision: "fp32" | "bf16" | "int8".
    threads: inference threads (None: OpenVINO's choice; the custom op then uses os.cpu_count()).
    custom_op: register the sparse4d::DeformableAggregation extension (the head graphs). spec: the
    manifest entry of the graph
    ({"inputs": {name: {"shape", "dtype"}}, "outputs": ...}); when given, the graph's inputs and
    outputs are checked against it (ValueError naming the file).
    """

    def __init__(
        self,
        path: StrPath,
        precision: str = "fp32",
        threads: int | None = None,
        spec: dict[str, Any] | None = None,
        custom_op: bool = False,
    ) -> None:
        if precision not in ("fp32", "bf16", "int8"):
            raise ValueError(f"precision: expected fp32, bf16 or int8, got {precision!r}")
        if precision == "bf16":
            ok, why = bf16_support()
            if not ok:
                raise RuntimeError(f"precision bf16: {why}")
        ov, core = _core()
        self.path, self.precision = Path(path), precision
        if custom_op:
            core.add_extension(_custom_op_extension(ov, threads or os.cpu_count() or 1))
        model = core.read_model(str(self.path))
        config: dict[str, str | int] = {
            "INFERENCE_PRECISION_HINT": "bf16" if precision == "bf16" else "f32",
            "PERFORMANCE_HINT": "LATENCY",
        }
        if threads is not None:
            config["INFERENCE_NUM_THREADS"] = int(threads)
        self.compiled = core.compile_model(model, "CPU", config)
        self.request = self.compiled.create_infer_request()
        self.input_names = [p.get_any_name() for p in self.compiled.inputs]
        self.output_names = [p.get_any_name() for p in self.compiled.outputs]
        if spec is not None:
            for kind, ports in (("inputs", self.compiled.inputs), ("outputs", self.compiled.outputs)):
                got = [
                    (p.get_any_name(), [int(d) for d in p.get_shape()], _ov_dtype(p.get_element_type())) for p in ports
                ]
                want = [(n, t["shape"], t["dtype"]) for n, t in spec[kind].items()]
                if got != want:
                    raise ValueError(f"{self.path}: expected the graph to have {kind} {want}, got {got}")

    def run(self, output_names: list[str] | None, feeds: dict[str, Any]) -> list[np.ndarray]:
        """As onnxruntime's InferenceSession.run: the outputs (all, in order) as new arrays."""
        try:
            # share_inputs / share_outputs: OpenVINO reads the arrays and hands its own buffers back without
            # copying (the head's 88 MiB feature input at R50); the outputs are copied once below.
            result = self.request.infer(
                {k: np.ascontiguousarray(v) for k, v in feeds.items()}, share_inputs=True, share_outputs=True
            )
        except RuntimeError as exc:  # the custom op's refusal comes back wrapped in OpenVINO's trace
            refused = [ln for ln in str(exc).splitlines() if ln.startswith("ValueError: DeformableAggregation:")]
            if refused:
                raise ValueError(f"{self.path.name}: {refused[0][len('ValueError: ') :]}") from None
            raise
        names = self.output_names if output_names is None else list(output_names)
        by_name = {p.get_any_name(): result[p] for p in self.compiled.outputs}
        return [np.array(by_name[n], copy=True) for n in names]
