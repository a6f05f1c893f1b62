"""Reduced-precision steps of sparse4d-export (--precision fp32|bf16|int8).

They run on an exported fp32 folder and never change its fp32 graphs:

* ``int8``: static post-training quantization of the encoder (onnxruntime.quantization, QDQ
  format, uint8 activations / int8 per-channel weights in 7 bits, MinMax calibration) on frames of a
  nuScenes-layout dataset passed through the Session's own preprocessing (the rig's
  Preprocessor). It writes ``encoder.int8.onnx``; both onnxruntime and OpenVINO run that file
  (OpenVINO turns its QDQ pairs into int8 kernels). The heads stay fp32: their dense layers lose
  too much (see the README's precision section). The weights use 7 bits (reduce_range, in
  [-64, 64]) so that the integer arithmetic is the same on every x86 class: AVX2 and AVX-512
  without VNNI multiply u8 x s8 with vpmaddubsw, whose pairwise int16 sums saturate for full
  8-bit weights (255 * 127 * 2 > 32767) but not for 7-bit ones, while VNNI, AMX and the
  SSE path sum in int32. tests/test_cpu_classes.py proves it under emulation (docs/precision.md).
* ``bf16``: no new file. The manifest marks the encoder as bf16, which the OpenVINO backend runs
  with its inference-precision hint set to bf16 (AMX / AVX-512 BF16 CPUs); onnxruntime, which
  has no bf16 CPU kernels, runs the same file in fp32.

The manifest gains a top-level ``"precision"`` entry (informational for the schema, read by
runtime.Engine): per graph ``{"mode": ..., "fp32": <the fp32 graph entry> (int8 only),
"accuracy": {...}}``, and the int8 file is added to ``"files"`` with its SHA-256.
"""

from __future__ import annotations

import contextlib
import tempfile
from pathlib import Path

import numpy as np

from runtime.backends import CANDIDATES, PRECISIONS
from runtime.errors import InputError, MissingFile
from runtime.manifest import GRAPHS, MANIFEST_NAME, read_manifest, sha256_of, update_manifest, write_manifest

CALIBRATION_FRAMES = 8  # default number of keyframes the int8 calibration runs on (one more is held out)
# The default calibration data: scenes of 4 keyframes, as many as the frames asked for need (at least 2).
SYNTH_CALIBRATION = {"scenes": 2, "frames_per_scene": 4, "seed": 11}
# How the int8 encoder is quantized (recorded in the manifest's precision entry): 7-bit weights
# (onnxruntime.quantization's reduce_range) keep u8 x s8 free of int16 saturation on AVX2.
INT8_SCHEME = {"activations": "uint8", "weights": "int8 per-channel", "weight_bits": 7, "calibration": "MinMax"}


def calibration_inputs(
    dataroot,
    image_size: tuple[int, int],
    num_cams: int,
    max_frames: int = CALIBRATION_FRAMES,
    progress=print,
    split: str | None = None,
) -> list[np.ndarray]:
    """Up to max_frames network inputs [1, K, 3, H, W] float32 from a nuScenes-layout dataset,
    each through the Session's preprocessing (the scene rig's Preprocessor); frames are taken
    evenly across the scenes (of `split`, a split of the dataset's splits.json, or all); fewer
    when the dataset has fewer keyframes. dataroot None: a small synthetic dataset (runtime.sim)
    with at least max_frames keyframes is drawn into a temporary folder first."""
    from runtime.dataset import NuScenesDataset

    if max_frames < 1:
        raise ValueError(f"max_frames: expected >= 1, got {max_frames}")
    if dataroot is None:
        from runtime.sim.dataset import write_dataset

        per_scene = SYNTH_CALIBRATION["frames_per_scene"]
        synth = {**SYNTH_CALIBRATION, "scenes": max(SYNTH_CALIBRATION["scenes"], -(-max_frames // per_scene))}
        with tempfile.TemporaryDirectory(prefix="sparse4d-calib-") as tmp:
            progress(f"[precision] no --calibration: drawing a synthetic dataset ({synth})")
            write_dataset(
                tmp,
                synth["scenes"],
                synth["frames_per_scene"],
                seed=SYNTH_CALIBRATION["seed"],
                val_scenes=0,
                progress=False,
            )
            return calibration_inputs(tmp, image_size, num_cams, max_frames, progress)
    if not Path(dataroot).is_dir():
        raise MissingFile(f"--calibration: no such dataset folder {str(dataroot)!r}")
    ds = NuScenesDataset(dataroot, split=split)
    if not ds.scenes:
        raise InputError("--calibration", f"the dataset {dataroot} has no scenes (split {split or 'all'})")
    per_scene = max(1, -(-max_frames // len(ds.scenes)))
    out: list[np.ndarray] = []
    for scene in ds.scenes:
        rig = ds.rig(scene.name, input_size=tuple(image_size))
        if len(rig.cameras) != num_cams:
            raise InputError("--calibration", f"the dataset has {len(rig.cameras)} cameras, the model {num_cams}")
        pre = rig.preprocessor()
        frames = list(ds.keyframes(scene.name))
        for kf in frames[:: max(1, len(frames) // per_scene)][:per_scene]:
            out.append(pre(kf.load_images()).copy())
            if len(out) == max_frames:
                break
        if len(out) == max_frames:
            break
    progress(f"[precision] {len(out)} calibration frames from {dataroot}")
    return out


def calibration_phrase(frames: int, asked: int, read: int, groups: int = 1) -> str:
    """How many frames the int8 calibration runs on, for the log: `frames` of the `asked`
    (--calibration-frames), from the `read` keyframes the dataset gave for asked + 1 (one held
    out for the accuracy check); `groups` encoder runs per frame (encoder_cameras)."""
    text = f"{frames} frame{'s' if frames != 1 else ''}"
    if groups > 1:
        text += f" ({frames * groups} encoder inputs: {groups} camera groups a frame)"
    if frames < asked:
        held = "also used for" if read == frames else "one of them held out for"
        text += f" ({asked} asked, but the dataset gave {read} keyframe{'s' if read != 1 else ''}, {held} the accuracy check)"
    return text


class _Reader:
    """onnxruntime.quantization.CalibrationDataReader over a list of network inputs."""

    def __init__(self, inputs: list[np.ndarray]):
        self._it = iter(inputs)

    def get_next(self):
        x = next(self._it, None)
        return None if x is None else {"img": x}


def quantize_int8(
    fp32_path: Path, int8_path: Path, inputs: list[np.ndarray], reduce_range: bool = True, low_memory: bool = True
) -> None:
    """Static QDQ int8 of one standard-op graph: uint8 activations, int8 per-channel weights
    (7-bit, in [-64, 64], unless reduce_range is False: the full 8 bits, which saturate on AVX2),
    MinMax calibration on `inputs` (the graph's single input "img").

    low_memory (default): the calibration frees each intermediate tensor once it is reduced to
    its min and max (_calibration_in_graph_order); False: onnxruntime's own calibration session,
    which holds every intermediate tensor of a frame at once (2.9 GB at R50, 6 x 256x704). Both
    write the same file bit for bit (tests/test_precision.py)."""
    import onnx
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    with tempfile.TemporaryDirectory(prefix="sparse4d-quant-") as tmp:
        whole, pre = Path(tmp) / "fp32.onnx", Path(tmp) / "pre.onnx"
        onnx.save(onnx.load(str(fp32_path)), str(whole))  # external .data inlined (the tools want one file)
        quant_pre_process(str(whole), str(pre), skip_symbolic_shape=True)
        with _calibration_in_graph_order() if low_memory else contextlib.nullcontext():
            quantize_static(
                str(pre),
                str(int8_path),
                _Reader(inputs),
                quant_format=QuantFormat.QDQ,
                activation_type=QuantType.QUInt8,
                weight_type=QuantType.QInt8,
                per_channel=True,
                reduce_range=reduce_range,
                calibrate_method=CalibrationMethod.MinMax,
                use_external_data_format=False,
            )


@contextlib.contextmanager
def _calibration_in_graph_order():
    """While active, onnxruntime.quantization's calibrators open their session with
    ExecutionOrder.PRIORITY_BASED. Their augmented model makes every calibrated tensor feed a
    ReduceMin and a ReduceMax whose outputs are graph outputs; onnxruntime's default order (a
    reverse depth-first walk from the graph outputs) then runs the whole network before the
    first reduction, so every intermediate tensor of a frame is alive at once. In the
    priority-based order (the graph's node order, which the calibrator writes with each
    reduction next to its tensor) a tensor is freed once reduced. No value changes: each node
    runs the same kernel on the same inputs."""
    import onnxruntime as ort
    from onnxruntime.quantization.calibrate import CalibraterBase

    def create_inference_session(self) -> None:  # CalibraterBase's, with the execution order set
        options = ort.SessionOptions()
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
        options.execution_order = ort.ExecutionOrder.PRIORITY_BASED
        self.infer_session = ort.InferenceSession(
            self.augmented_model_path, sess_options=options, providers=self.execution_providers
        )

    original = CalibraterBase.create_inference_session
    CalibraterBase.create_inference_session = create_inference_session
    try:
        yield
    finally:
        CalibraterBase.create_inference_session = original


def relative_error(got: np.ndarray, want: np.ndarray) -> float:
    """||got - want||_2 / ||want||_2 (float64)."""
    want64 = np.asarray(want, np.float64)
    return float(np.linalg.norm(np.asarray(got, np.float64) - want64) / max(np.linalg.norm(want64), 1e-30))


def apply_precision(
    out_dir,
    precision: str,
    calibration=None,
    max_frames: int = CALIBRATION_FRAMES,
    progress=print,
    calibration_split: str | None = None,
) -> dict:
    """Turn the fp32 export in out_dir into a `precision` one (see the module docstring);
    returns the manifest's "precision" entry. The encoder's accuracy against fp32 (relative L2
    error of the feature maps on one calibration frame left out of the calibration) is measured
    with the backend that runs the mode and recorded."""
    if precision not in PRECISIONS:
        raise InputError("--precision", f"expected one of {list(PRECISIONS)}, got {precision!r}")
    out = Path(out_dir)
    manifest = read_manifest(out)
    entry: dict[str, dict] = {g: {"mode": "fp32"} for g in GRAPHS}
    if precision != "fp32":
        if manifest["graphs"]["encoder"]["uses_custom_op"]:
            raise InputError("--precision", "the encoder graph uses the custom op; only standard-op graphs are reduced")
        K, (H, W) = manifest["num_cams"], manifest["image_size"]
        inputs = calibration_inputs(calibration, (H, W), K, max_frames + 1, progress, split=calibration_split)
        held_out, frames = inputs[-1], inputs[:-1] or inputs  # one frame dataset: it calibrates and is checked
        Ke = int(manifest.get("encoder_cameras", K))  # an encoder exported per camera group sees the groups
        calib = [x[:, k : k + Ke] for x in frames for k in range(0, K, Ke)]
        fp32 = manifest["graphs"]["encoder"]
        want = _encode(_run_onnxruntime, held_out, Ke, out / fp32["file"])
        enc: dict = {
            "mode": precision,
            "calibration": {
                "dataset": str(calibration) if calibration else "synthetic",
                "split": calibration_split,
                "frames": len(frames),
            },
        }
        if precision == "int8":
            phrase = calibration_phrase(len(frames), max_frames, len(inputs), K // Ke)
            progress(f"[precision] int8: calibrating the encoder on {phrase} ...")
            int8 = out / "encoder.int8.onnx"
            quantize_int8(out / fp32["file"], int8, calib)
            enc["fp32"] = dict(fp32)
            enc["quantization"] = dict(INT8_SCHEME)
            manifest["graphs"]["encoder"] = {
                **fp32,
                "file": int8.name,
                "external_data": None,
                "sha256": sha256_of(int8),
            }
            manifest["files"][int8.name] = manifest["graphs"]["encoder"]["sha256"]
            err: dict[str, float] = {"onnxruntime": relative_error(_encode(_run_onnxruntime, held_out, Ke, int8), want)}
            if _openvino_available():
                err["openvino"] = relative_error(_encode(_run_openvino, held_out, Ke, int8, "int8"), want)
        else:
            enc["calibration"] = None
            err = {}
            if _openvino_available():
                from runtime.backends.openvino import bf16_support

                ok, why = bf16_support()
                if ok:
                    err["openvino"] = relative_error(
                        _encode(_run_openvino, held_out, Ke, out / fp32["file"], "bf16"), want
                    )
                else:
                    progress(f"[precision] bf16 accuracy not measured: {why}")
            else:
                progress("[precision] bf16 accuracy not measured: openvino is not installed")
        enc["accuracy"] = {"feature_rel_l2": err, "frames": 1}
        for backend, e in err.items():
            progress(
                f"[precision] encoder {precision} on {backend}: relative L2 error of the feature maps {e:.3%} vs fp32"
            )
        entry["encoder"] = enc
    manifest["precision"] = entry
    write_manifest(out, manifest)
    return entry


def _encode(run, img: np.ndarray, Ke: int, path: Path, *args) -> np.ndarray:
    """run(path, img_group, *args) over the groups of Ke cameras of img [1, K, 3, H, W], the
    feature rows concatenated (camera-major, as runtime.Engine.encode)."""
    return np.concatenate(
        [run(path, np.ascontiguousarray(img[:, k : k + Ke]), *args) for k in range(0, img.shape[1], Ke)], axis=1
    )


def _run_onnxruntime(path: Path, img: np.ndarray) -> np.ndarray:
    import onnxruntime as ort

    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, {"img": img})[0]


def _openvino_available() -> bool:
    from runtime.backends import openvino_available

    return openvino_available()


def _run_openvino(path: Path, img: np.ndarray, precision: str) -> np.ndarray:
    from runtime.backends.openvino import OpenVINOGraph

    return OpenVINOGraph(path, precision).run(None, {"img": img})[0]


def record_metrics(
    model_dir,
    graph: str,
    map_loss: float,
    amota_loss: float,
    source: str = "",
    candidate: str | None = None,
    frame_speedup: float | None = None,
    isa_class: str | None = None,
) -> dict:
    """Record the measured metric loss of a graph's reduced mode against fp32 (mAP and AMOTA by
    sparse4d-eval on the same split: fp32 minus this mode) in manifest.json's "precision" entry;
    runtime.Engine(mode=AUTO) uses a mode only when both are within
    runtime.backends.ACCURACY_BOUNDS. Returns the graph's precision entry.

    candidate None: the folder's recorded reduced mode ("metrics"). candidate "ov-bf16",
    "ort-int8", "ov-int8", "ov-bf16+bf16heads" or "ov-int8+bf16heads" (runtime.backends.CANDIDATES, as
    benchmarks/precision.py names them): that measured frame mode, with its frame_speedup over fp32
    ("measured"; "auto" runs the fastest candidate within the bounds), under the key "<candidate>@<ISA class>"
    (isa_class: this machine's runtime.cpuinfo class by default): "auto" uses a candidate only on CPUs of
    the class it was measured on."""
    path = Path(model_dir) / MANIFEST_NAME

    def record_in(manifest: dict) -> dict:
        precision = manifest.setdefault("precision", {g: {"mode": "fp32"} for g in manifest["graphs"]})
        entry = precision.get(graph)
        for name, value in (("map_loss", map_loss), ("amota_loss", amota_loss)):
            if not isinstance(value, (int, float)) or not np.isfinite(value):
                raise ValueError(f"{name}: expected a finite number (fp32 metric minus this mode's), got {value!r}")
        record = {"map_loss": float(map_loss), "amota_loss": float(amota_loss), "source": source}
        if candidate is None:
            if entry is None or entry.get("mode", "fp32") == "fp32":
                raise ValueError(
                    f"{path}: precision.{graph}: expected a reduced mode (export with --precision), got "
                    f"{'none' if entry is None else entry.get('mode')!r}"
                )
            entry["metrics"] = record
        else:
            if candidate not in CANDIDATES:
                raise ValueError(f"candidate: expected one of {list(CANDIDATES)}, got {candidate!r}")
            backend, mode, heads = CANDIDATES[candidate]
            if entry is None:
                raise ValueError(f"{path}: precision.{graph}: not a graph of this model")
            if mode == "int8" and entry.get("mode") != "int8":
                raise ValueError(
                    f"{path}: precision.{graph}: {candidate} needs an int8 export, this one is {entry.get('mode')!r}"
                )
            if not isinstance(frame_speedup, (int, float)) or not np.isfinite(frame_speedup) or frame_speedup <= 0:
                raise ValueError(f"frame_speedup: expected a positive number (t_fp32 / t_mode), got {frame_speedup!r}")
            from runtime.backends import candidate_key
            from runtime.cpuinfo import cpu_info

            cpu = cpu_info()
            isa = isa_class or cpu["isa_class"]
            record.update(
                backend=backend, precision=mode, heads=heads, frame_speedup=float(frame_speedup), isa_class=isa
            )
            if isa_class is None:
                record["cpu_model"] = cpu["model"]
            # one record per mode and CPU class: measuring on another class adds to the others, never replaces them
            entry.setdefault("measured", {})[candidate_key(candidate, isa)] = record
        return entry

    # The record is no part of what read_manifest checks: the manifest's format only (strict JSON, no NaN).
    return update_manifest(model_dir, record_in, validate=False)
