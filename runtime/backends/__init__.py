"""Which backend and precision runs each graph (optional extras imported lazily).

Backends: "onnxruntime" (always there), "openvino" (pip install "sparse4d-edge[openvino]";
runtime.backends.openvino), "auto". `backend` and `precision` choose how the encoder runs.
Precisions: "fp32" (the exact path), "bf16" (OpenVINO on AMX / AVX-512 BF16 CPUs; the fp32 file
with a bf16 inference hint), "int8" (the QDQ file that `sparse4d-export --precision int8` writes;
both backends run it).

`head_precision` chooses how the two heads run: "fp32" on onnxruntime (the exact path, the
default), or "bf16" on OpenVINO, whatever the encoder's backend: the dense layers (Linear,
attention, FFN) in bf16, the deformable aggregation in fp32 through the same C++ kernel
(runtime.backends.openvino wraps it as an OpenVINO custom op).

The rule of "auto": a reduced mode is chosen only when the manifest records its measured
metric loss within ACCURACY_BOUNDS (see export.precision.record_metrics):

1. manifest["precision"]["encoder"]["measured"] = {"ov-bf16@AMX": {"backend", "precision", "heads",
   "isa_class", "map_loss", "amota_loss", "frame_speedup"}, ...}: the frame modes measured on this
   model (benchmarks/precision.py --metrics-model --record), each on one CPU class
   (runtime.cpuinfo.isa_class: AVX2, AVX2+VNNI, AVX-512, AVX-512+BF16/VNNI, AMX). Only the
   candidates measured on this machine's class count: a speedup or an int8 error measured on an
   AMX Xeon says nothing of an AVX2 EPYC. Among those within the bounds that this machine can run
   (the backend installed, bf16 on a bf16 CPU, int8 where the folder has the int8 file), the one
   with the largest measured frame speedup runs. With candidates for other classes only, every
   graph runs fp32 and the plan's note (Engine.describe()) says so.
2. Else manifest["precision"][graph]["metrics"] = {"map_loss", "amota_loss"}: the folder's
   recorded mode, run by OpenVINO where it is installed (faster for bf16 and int8), else int8
   by onnxruntime and bf16 not at all.
3. Else every graph runs fp32 on onnxruntime (OpenVINO fp32 was measured slower than onnxruntime
   on the encoder: docs/performance.md#precision-modes).
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from typing import Any, NamedTuple

BACKENDS = ("onnxruntime", "openvino", "auto")
PRECISIONS = ("fp32", "bf16", "int8")
HEAD_PRECISIONS = ("fp32", "bf16")
HEAD_GRAPHS = ("head_first", "head_temporal")
ACCURACY_BOUNDS = {"map_loss": 0.01, "amota_loss": 0.01}  # largest metric loss vs fp32 that "auto" accepts


class Mode(NamedTuple):
    """A frame mode: the encoder's backend and precision, and the heads' precision (bf16 heads run
    on OpenVINO, fp32 heads on onnxruntime). The manifest's measured records call head_precision "heads".

    As asked of a runtime.Engine (Engine(model_dir, mode=...)), precision None is the model folder's
    recorded mode and head_precision None is fp32, or what backend "auto" picks (DEFAULT_MODE asks both)."""

    backend: str
    precision: str | None
    head_precision: str | None = "fp32"


# The named frame modes, as benchmarks/precision.py, sparse4d-fps and the manifest's measured
# candidates call them; CANDIDATES are the reduced ones "auto" may choose among.
MODES = {
    "ort-fp32": Mode("onnxruntime", "fp32"),
    "ov-fp32": Mode("openvino", "fp32"),
    "ov-bf16": Mode("openvino", "bf16"),
    "ort-int8": Mode("onnxruntime", "int8"),
    "ov-int8": Mode("openvino", "int8"),
    "ov-bf16+bf16heads": Mode("openvino", "bf16", "bf16"),
    "ov-int8+bf16heads": Mode("openvino", "int8", "bf16"),
}
CANDIDATES = {name: mode for name, mode in MODES.items() if mode != MODES["ort-fp32"] and mode != MODES["ov-fp32"]}
DEFAULT_MODE = Mode("onnxruntime", None, None)  # runtime.Engine's default: onnxruntime, the folder's precision
AUTO = Mode("auto", None, None)  # tuned on this machine (runtime.tune), or the manifest's records


def openvino_available() -> bool:
    """True when the `openvino` package can be imported."""
    return importlib.util.find_spec("openvino") is not None


@dataclass(frozen=True)
class GraphPlan:
    """How one graph runs: backend ("onnxruntime" | "openvino"), mode (fp32 | bf16 | int8),
    spec (the manifest graph entry of the file to open), note (why, when it differs from the ask)."""

    backend: str
    mode: str
    spec: dict[str, Any]
    note: str = ""


def within_bounds(entry: dict[str, Any]) -> bool:
    """True when a manifest precision entry records metric losses within ACCURACY_BOUNDS."""
    metrics = entry.get("metrics") or {}
    return all(isinstance(metrics.get(k), (int, float)) and metrics[k] <= bound for k, bound in ACCURACY_BOUNDS.items())


def recorded_mode(manifest: dict[str, Any], graph: str) -> str:
    """The precision a model folder records for one graph (manifest["precision"]; "fp32" where absent)."""
    return str(((manifest.get("precision") or {}).get(graph) or {}).get("mode", "fp32"))


def bf16_cpu() -> bool:
    """True where OpenVINO runs bf16 natively on this CPU (AMX or AVX-512 BF16; runtime.backends.openvino)."""
    from runtime.backends.openvino import bf16_support

    try:
        return bf16_support()[0]
    except Exception:  # noqa: BLE001 - no answer from OpenVINO: not a bf16 machine for "auto"
        return False


def candidate_key(mode: str, isa: str) -> str:
    """The key of a measured candidate in manifest["precision"][graph]["measured"]: "ov-bf16@AMX"."""
    return f"{mode}@{isa}"


def measured_classes(entry: dict[str, Any]) -> dict[str, list[str]]:
    """CPU class -> the candidate modes measured on it, of a graph's precision entry (a record without
    an isa_class, written before classes were recorded, is under "unrecorded")."""
    out: dict[str, list[str]] = {}
    for name, c in sorted((entry.get("measured") or {}).items()):
        if isinstance(c, dict):
            out.setdefault(str(c.get("isa_class", "unrecorded")), []).append(name.split("@", 1)[0])
    return out


def this_cpu_class() -> str:
    """runtime.cpuinfo.isa_class of this machine."""
    from runtime.cpuinfo import cpu_info

    return str(cpu_info()["isa_class"])


def auto_candidate(
    entry: dict[str, Any], rec_mode: str, standard: bool, have_ov: bool, cpu_class: str | None = None
) -> tuple[str, dict[str, Any]] | None:
    """(name, record) of the measured candidate mode "auto" runs (rule 1 of the module docstring;
    entry: the encoder's precision entry; cpu_class: this machine's ISA class by default), or None
    when no candidate measured on that class is within ACCURACY_BOUNDS and runnable here."""
    cpu_class = cpu_class or this_cpu_class()
    best = None
    for key, c in sorted((entry.get("measured") or {}).items()):
        if not isinstance(c, dict) or c.get("isa_class") != cpu_class:
            continue
        name = key.split("@", 1)[0]
        if CANDIDATES.get(name) != (c.get("backend"), c.get("precision"), c.get("heads", "fp32")):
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
        if "bf16" in (mode, c.get("heads", "fp32")) and not (have_ov and bf16_cpu()):  # bf16 is OpenVINO's
            continue
        if best is None or speedup > best[1]["frame_speedup"]:
            best = (name, c)
    return best


def _encoder_plan(
    graph: str,
    spec: dict[str, Any],
    entry: dict[str, Any],
    manifest: dict[str, Any],
    backend: str,
    precision: str | None,
    have_ov: bool,
    cpu_class: str | None,
) -> tuple[GraphPlan, dict[str, Any] | None]:
    """The plan of one graph that is not a head (the encoder), and the measured candidate "auto" picked for
    it (its record: the heads follow it), or None."""
    rec_mode = recorded_mode(manifest, graph)
    if rec_mode not in PRECISIONS:
        raise ValueError(f"manifest.json: precision.{graph}.mode: expected one of {list(PRECISIONS)}, got {rec_mode!r}")
    fp32_spec = entry.get("fp32") or spec if rec_mode == "int8" else spec
    standard = not spec["uses_custom_op"]
    if precision is None:
        want = rec_mode
        pick = auto_candidate(entry, rec_mode, standard, have_ov, cpu_class) if backend == "auto" else None
        if pick is not None:
            name, c = pick
            note = (
                f"auto: {name}, measured {c['frame_speedup']:.2f}x the fp32 frame, mAP loss "
                f"{c['map_loss']:.4f}, AMOTA loss {c['amota_loss']:.4f}"
            )
            plan = GraphPlan(c["backend"], c["precision"], spec if c["precision"] == "int8" else fp32_spec, note)
            return plan, {"name": name, **c}
        if backend == "auto" and want != "fp32" and not within_bounds(entry):
            note = f"auto: {want} has no measured metric loss within {ACCURACY_BOUNDS}"
            return GraphPlan("onnxruntime", "fp32", fp32_spec, note), None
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
        classes = measured_classes(entry) if backend == "auto" and precision is None else {}
        note = ""
        if classes and cpu_class not in classes:
            where = "; ".join(k + ": " + ", ".join(v) for k, v in classes.items())
            note = (
                f"auto: fp32, no candidate was measured on this CPU class ({cpu_class}); the folder's candidates "
                f"were measured on {where} (benchmarks/precision.py --metrics-model DIR --record adds this class)"
            )
        return GraphPlan(be, "fp32", fp32_spec, note), None
    if want == "int8":
        be = "openvino" if backend in ("openvino", "auto") and have_ov else "onnxruntime"
        return GraphPlan(be, "int8", spec), None
    # bf16: OpenVINO only
    if backend == "openvino" or (backend == "auto" and have_ov):
        return GraphPlan("openvino", "bf16", fp32_spec), None
    if precision == "bf16":
        raise ValueError(
            "precision: 'bf16' runs on backend 'openvino' (onnxruntime has no bf16 CPU "
            f"kernels), got backend {backend!r}" + ("" if have_ov else " and openvino is not installed")
        )
    note = "bf16 recorded, but onnxruntime has no bf16 CPU kernels: running fp32"
    return GraphPlan("onnxruntime", "fp32", fp32_spec, note), None


def _head_plan(spec: dict[str, Any], heads: str, note: str) -> GraphPlan:
    """The plan of one head: fp32 on onnxruntime, or bf16 on OpenVINO (with `note`: why, when auto chose it)."""
    if heads != "bf16":
        return GraphPlan("onnxruntime", "fp32", spec)
    if not spec["uses_custom_op"]:  # measured slower in OpenVINO bf16 (docs/performance.md#precision-modes)
        note = "; ".join(
            n for n in (note, "a gridsample export: OpenVINO runs its GridSample heads slower than onnxruntime") if n
        )
    return GraphPlan("openvino", "bf16", spec, note)


def plan_graphs(
    manifest: dict[str, Any],
    backend: str = "onnxruntime",
    precision: str | None = None,
    head_precision: str | None = None,
    cpu_class: str | None = None,
) -> dict[str, GraphPlan]:
    """graph name -> GraphPlan for a validated manifest.

    precision (the encoder) None: its recorded mode (manifest["precision"], fp32 where absent);
    "fp32": fp32 (the fp32 file of an int8 export); "int8": the int8 file of an int8 export; "bf16":
    bf16 on OpenVINO. head_precision None: fp32 on onnxruntime, or what "auto" picks; "fp32": fp32 on
    onnxruntime; "bf16": bf16 on OpenVINO. cpu_class: the ISA class "auto" picks candidates for
    (default: this machine's). ValueError naming the argument when the folder or the backend cannot
    give what is asked.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend: expected one of {list(BACKENDS)}, got {backend!r}")
    if precision is not None and precision not in PRECISIONS:
        raise ValueError(f"precision: expected one of {list(PRECISIONS)} or None, got {precision!r}")
    if head_precision is not None and head_precision not in HEAD_PRECISIONS:
        raise ValueError(f"head_precision: expected one of {list(HEAD_PRECISIONS)} or None, got {head_precision!r}")
    recorded = manifest.get("precision") or {}
    have_ov = openvino_available()
    if backend == "openvino" and not have_ov:
        raise ValueError("backend: 'openvino' needs the openvino package: pip install \"sparse4d-edge[openvino]\"")
    if backend == "auto":
        cpu_class = cpu_class or this_cpu_class()
    plans = {}
    heads, heads_note = head_precision or "fp32", ""
    for graph, spec in manifest["graphs"].items():
        if graph in HEAD_GRAPHS:
            continue  # below, once the encoder's plan (and what "auto" picked) is known
        entry = recorded.get(graph) or {"mode": "fp32"}
        plans[graph], picked = _encoder_plan(graph, spec, entry, manifest, backend, precision, have_ov, cpu_class)
        if picked is not None and head_precision is None and picked.get("heads", "fp32") == "bf16":
            heads, heads_note = "bf16", f"auto: {picked['name']}"
    if heads == "bf16" and not have_ov:
        raise ValueError(
            "head_precision: 'bf16' runs the heads on OpenVINO, which is not installed: "
            'pip install "sparse4d-edge[openvino]"'
        )
    for graph in HEAD_GRAPHS:
        plans[graph] = _head_plan(manifest["graphs"][graph], heads, heads_note)
    return plans
