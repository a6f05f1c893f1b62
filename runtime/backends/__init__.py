"""Which backend and precision runs each graph (optional extras imported lazily).

Backends: "onnxruntime" (always there), "openvino" (pip install "sparse4d-edge[openvino]";
runtime.backends.openvino runs the encoder; the heads stay on onnxruntime, see OPENVINO_GRAPHS),
"auto". Precisions: "fp32" (the exact path), "bf16"
(OpenVINO on AMX / AVX-512 BF16 CPUs; the fp32 file with a bf16 inference hint), "int8" (the
QDQ file that `sparse4d-export --precision int8` writes; both backends run it).

The rule of "auto": a reduced mode is chosen only when the manifest records its measured
metric loss within ACCURACY_BOUNDS (see export.precision.record_metrics):

1. manifest["precision"][graph]["measured"] = {"ov-bf16": {"backend", "precision", "map_loss",
   "amota_loss", "frame_speedup"}, ...}: the candidates measured per backend on this model
   (benchmarks/precision.py --metrics-model). Among those within the bounds that this machine
   can run (the backend installed, bf16 on a bf16 CPU, int8 where the folder has the int8
   file), the one with the largest measured frame speedup runs.
2. Else manifest["precision"][graph]["metrics"] = {"map_loss", "amota_loss"}: the folder's
   recorded mode, run by OpenVINO where it is installed (faster for bf16 and int8), else int8
   by onnxruntime and bf16 not at all.
3. Else every graph runs fp32 on onnxruntime (OpenVINO fp32 was measured 0.8x onnxruntime's
   speed on the encoder).
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass

BACKENDS = ("onnxruntime", "openvino", "auto")
PRECISIONS = ("fp32", "bf16", "int8")
ACCURACY_BOUNDS = {"map_loss": 0.01, "amota_loss": 0.01}  # largest metric loss vs fp32 that "auto" accepts
# The named (backend, precision) modes of the encoder, as benchmarks/precision.py, sparse4d-fps and the
# manifest's measured candidates call them; CANDIDATES are the reduced ones "auto" may choose among.
MODES = {
    "ort-fp32": ("onnxruntime", "fp32"),
    "ov-fp32": ("openvino", "fp32"),
    "ov-bf16": ("openvino", "bf16"),
    "ort-int8": ("onnxruntime", "int8"),
    "ov-int8": ("openvino", "int8"),
}
CANDIDATES = {name: mode for name, mode in MODES.items() if mode[1] != "fp32"}
# The graphs OpenVINO may run. Not the heads, even a gridsample export's: measured on the golden weights, its
# fp32 temporal head differs from onnxruntime's by 3.5% (anchor), and bf16 keeps 64% of fp32's top-100.
OPENVINO_GRAPHS = ("encoder",)


def openvino_available() -> bool:
    """True when the `openvino` package can be imported."""
    return importlib.util.find_spec("openvino") is not None


@dataclass(frozen=True)
class GraphPlan:
    """How one graph runs: backend ("onnxruntime" | "openvino"), mode (fp32 | bf16 | int8),
    spec (the manifest graph entry of the file to open), note (why, when it differs from the ask)."""

    backend: str
    mode: str
    spec: dict
    note: str = ""


def within_bounds(entry: dict) -> bool:
    """True when a manifest precision entry records metric losses within ACCURACY_BOUNDS."""
    metrics = entry.get("metrics") or {}
    return all(isinstance(metrics.get(k), (int, float)) and metrics[k] <= bound for k, bound in ACCURACY_BOUNDS.items())


def recorded_mode(manifest: dict, graph: str) -> str:
    """The precision a model folder records for one graph (manifest["precision"]; "fp32" where absent)."""
    return ((manifest.get("precision") or {}).get(graph) or {}).get("mode", "fp32")


def _bf16_cpu() -> bool:
    from runtime.backends.openvino import bf16_support

    try:
        return bf16_support()[0]
    except Exception:  # noqa: BLE001 - no answer from OpenVINO: not a bf16 machine for "auto"
        return False


def auto_candidate(entry: dict, rec_mode: str, standard: bool, have_ov: bool) -> tuple[str, dict] | None:
    """(name, record) of the measured candidate mode "auto" runs for one graph (rule 1 of the module
    docstring), or None when no candidate is within ACCURACY_BOUNDS and runnable here."""
    best = None
    for name, c in sorted((entry.get("measured") or {}).items()):
        if not isinstance(c, dict) or CANDIDATES.get(name) != (c.get("backend"), c.get("precision")):
            continue
        if not within_bounds({"metrics": c}):
            continue
        speedup = c.get("frame_speedup")
        if not isinstance(speedup, (int, float)) or not speedup > 0:
            continue
        be, mode = c.get("backend"), c.get("precision")
        if be == "openvino" and not (have_ov and standard):
            continue
        if mode == "int8" and rec_mode != "int8":
            continue
        if mode == "bf16" and not _bf16_cpu():  # bf16 candidates are OpenVINO's (CANDIDATES)
            continue
        if best is None or speedup > best[1]["frame_speedup"]:
            best = (name, c)
    return best


def plan_graphs(manifest: dict, backend: str = "onnxruntime", precision: str | None = None) -> dict[str, GraphPlan]:
    """graph name -> GraphPlan for a validated manifest.

    precision None: each graph's recorded mode (manifest["precision"], fp32 where absent);
    "fp32": every graph fp32 (the fp32 file of an int8 graph); "int8": the graphs the export
    quantized in int8, the others fp32; "bf16": the encoder in bf16, the heads fp32. ValueError naming
    the argument when the folder or the backend cannot give what is asked.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend: expected one of {list(BACKENDS)}, got {backend!r}")
    if precision is not None and precision not in PRECISIONS:
        raise ValueError(f"precision: expected one of {list(PRECISIONS)} or None, got {precision!r}")
    recorded = manifest.get("precision") or {}
    have_ov = openvino_available()
    if backend == "openvino" and not have_ov:
        raise ValueError("backend: 'openvino' needs the openvino package: pip install \"sparse4d-edge[openvino]\"")
    plans = {}
    for graph, spec in manifest["graphs"].items():
        entry = recorded.get(graph) or {"mode": "fp32"}
        rec_mode = recorded_mode(manifest, graph)
        if rec_mode not in PRECISIONS:
            raise ValueError(
                f"manifest.json: precision.{graph}.mode: expected one of {list(PRECISIONS)}, got {rec_mode!r}"
            )
        fp32_spec = entry.get("fp32") or spec if rec_mode == "int8" else spec
        standard = not spec["uses_custom_op"] and graph in OPENVINO_GRAPHS
        if precision is None:
            want = rec_mode
            pick = auto_candidate(entry, rec_mode, standard, have_ov) if backend == "auto" else None
            if pick is not None:
                name, c = pick
                plans[graph] = GraphPlan(
                    c["backend"],
                    c["precision"],
                    spec if c["precision"] == "int8" else fp32_spec,
                    f"auto: {name}, measured {c['frame_speedup']:.2f}x the fp32 frame, mAP loss "
                    f"{c['map_loss']:.4f}, AMOTA loss {c['amota_loss']:.4f}",
                )
                continue
            if backend == "auto" and want != "fp32" and not within_bounds(entry):
                plans[graph] = GraphPlan(
                    "onnxruntime",
                    "fp32",
                    fp32_spec,
                    f"auto: {want} has no measured metric loss within {ACCURACY_BOUNDS}",
                )
                continue
        elif precision == "fp32":
            want = "fp32"
        elif precision == "int8":
            want = "int8" if rec_mode == "int8" else "fp32"
            if graph == "encoder" and rec_mode != "int8":
                raise ValueError(
                    "precision: 'int8' needs an int8 export (sparse4d-export --precision int8), "
                    f"this folder's encoder is {rec_mode}"
                )
        else:  # bf16
            want = "bf16" if standard else "fp32"
        if want == "fp32":
            be = "openvino" if backend == "openvino" and standard else "onnxruntime"
            plans[graph] = GraphPlan(be, "fp32", fp32_spec)
        elif want == "int8":
            be = "openvino" if backend in ("openvino", "auto") and have_ov else "onnxruntime"
            plans[graph] = GraphPlan(be, "int8", spec)
        else:  # bf16: OpenVINO only
            if backend == "openvino" or (backend == "auto" and have_ov):
                plans[graph] = GraphPlan("openvino", "bf16", fp32_spec)
            elif precision == "bf16":
                raise ValueError(
                    "precision: 'bf16' runs on backend 'openvino' (onnxruntime has no bf16 CPU "
                    f"kernels), got backend {backend!r}" + ("" if have_ov else " and openvino is not installed")
                )
            else:
                plans[graph] = GraphPlan(
                    "onnxruntime",
                    "fp32",
                    fp32_spec,
                    "bf16 recorded, but onnxruntime has no bf16 CPU kernels: running fp32",
                )
    return plans


def add_backend_arguments(parser) -> None:
    """--backend and --precision of the CLIs that run a model (sparse4d-run, sparse4d-demo)."""
    parser.add_argument(
        "--backend",
        choices=BACKENDS,
        default="onnxruntime",
        help="onnxruntime (default), openvino (the encoder; pip install "
        '"sparse4d-edge[openvino]"), auto (a reduced mode only where its measured metric '
        "loss is within 0.01 mAP/AMOTA, else fp32)",
    )
    parser.add_argument(
        "--precision",
        choices=PRECISIONS,
        default=None,
        help="fp32 | bf16 (openvino, AMX / AVX-512 BF16 CPUs) | int8 (a --precision int8 export); "
        "default: what the model folder records",
    )
