"""runtime.Engine: the exported graphs in onnxruntime, torch-free.

One Engine holds the three ONNX Runtime sessions (encoder, first-frame head, temporal head)
and serves any number of `runtime.Session`s. `InferenceSession.run` is thread-safe, so
Sessions on different threads may share one Engine.

What is checked when a model folder loads (every failure is a runtime.InputError naming the
file and the field; a missing manifest.json is FileNotFoundError): steps 1 to 3 are
runtime.manifest's (the manifest as a whole, the files it names, their SHA-256; Engine(verify=False)
or SPARSE4D_VERIFY_MODEL=0 skips the hashes); then
4. each graph loads in onnxruntime (its errors are wrapped, naming the file) and takes and
   gives exactly the inputs and outputs its manifest entry says, so a swapped graph fails here.
"""

from __future__ import annotations

import copy
import os
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from ._custom_ops import custom_op_library
from .backends import DEFAULT_MODE, GraphPlan, Mode, plan_graphs
from .errors import InputError
from .manifest import GRAPHS, VERIFY_ENV, encoder_cameras, manifest_path, read_manifest, verify_files
from .protocols import StrPath

HEAD_OUTPUTS = ("instance_feature", "anchor", "classification", "quality")
ORT_TYPES = {
    "tensor(float)": "float32",
    "tensor(float16)": "float16",
    "tensor(double)": "float64",
    "tensor(int32)": "int32",
    "tensor(int64)": "int64",
    "tensor(bool)": "bool",
    "tensor(uint8)": "uint8",
    "tensor(int8)": "int8",
}


def _open_graph(
    model_dir: Path, graph: str, spec: dict[str, Any], so: ort.SessionOptions, providers: list[str] | None
) -> ort.InferenceSession:
    """The graph's onnxruntime session; InputError naming the file when it does not load or does not
    take and give what its manifest entry says."""
    file = model_dir / spec["file"]
    try:
        sess = ort.InferenceSession(str(file), so, providers=providers)
    except Exception as exc:  # noqa: BLE001 - onnxruntime's Fail/InvalidGraph/InvalidProtobuf/... and RuntimeError
        first = (str(exc).strip().splitlines() or [exc.__class__.__name__])[0][:300]
        raise InputError(
            f"graphs.{graph}.file", f"onnxruntime could not load it ({exc.__class__.__name__}: {first})", file
        ) from None
    for kind, args in (("inputs", sess.get_inputs()), ("outputs", sess.get_outputs())):
        got = [
            (a.name, [d if isinstance(d, int) else str(d) for d in a.shape], ORT_TYPES.get(a.type, a.type))
            for a in args
        ]
        want = [(n, t["shape"], t["dtype"]) for n, t in spec[kind].items()]
        if got != want:
            raise InputError(
                f"graphs.{graph}.{kind}",
                f"expected the graph to have {kind} {want}, got {got} "
                f"(is {spec['file']} another graph or another export?)",
                file,
            )
    return sess


def session_options(manifest: dict[str, Any], threads: int | None, memory_arena: bool = True) -> ort.SessionOptions:
    """The onnxruntime session options of every graph of a model (threads: intra-op threads, None:
    onnxruntime's choice; the custom-op library registered where a graph uses it)."""
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.enable_cpu_mem_arena = bool(memory_arena)
    # A graph's pool spins through its Run, but stops when the Run ends: otherwise the encoder's
    # idle pool keeps spinning on a core while the head runs next (docs/performance.md#thread-pool-spinning;
    # outputs are the same bit for bit).
    so.add_session_config_entry("session.force_spinning_stop", "1")
    if threads is not None:
        if not isinstance(threads, int) or threads < 1:
            raise ValueError(f"threads: expected a positive int, got {threads!r}")
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
    if any(g.get("uses_custom_op") for g in manifest["graphs"].values()):
        so.register_custom_ops_library(custom_op_library())
    return so


def open_graph(
    model_dir: Path,
    name: str,
    plan: GraphPlan,
    so: ort.SessionOptions,
    providers: list[str] | None,
    threads: int | None,
) -> Any:
    """The session of one graph as its runtime.backends.GraphPlan says: onnxruntime (checked against its
    manifest entry) or OpenVINO; both have run(None, feeds) -> outputs."""
    if plan.backend == "openvino":
        from .backends.openvino import OpenVINOGraph

        return OpenVINOGraph(
            model_dir / plan.spec["file"], plan.mode, threads, plan.spec, custom_op=plan.spec["uses_custom_op"]
        )
    return _open_graph(model_dir, name, plan.spec, so, providers)


class Engine:
    """The exported model in `model_dir` (written by `sparse4d-export`), its three graphs opened.

    Outputs are bitwise identical for any thread count on the CPU provider; fp32 on onnxruntime is the exact
    path. Backend "auto" with neither precision given (AUTO) is tuned on this machine (runtime.tune): the result
    cached for this model, CPU and thread count decides, and on first use, when there is none, the Engine tunes
    on synthetic frames before it opens its graphs (a one-line notice on stderr). `tuning` is the
    runtime.tune.Tuning that chose the plan (None when none did), `plan` each graph's runtime.backends.GraphPlan.

    Args:
        model_dir: the model folder (manifest.json and the ONNX graphs it lists).
        providers: onnxruntime execution providers (default: ["CPUExecutionProvider"]).
        threads: intra-op threads per graph (default: onnxruntime's choice).
        verify: check the files' SHA-256 against the manifest (default: on, unless SPARSE4D_VERIFY=0).
        mode: a runtime.backends.Mode (backend, precision, head_precision): backend "onnxruntime" | "openvino" |
            "auto"; precision (the encoder's) None (the manifest's mode) | "fp32" | "bf16" | "int8"; head_precision
            None (fp32, or what "auto" picks) | "fp32" (onnxruntime) | "bf16" (OpenVINO; the deformable
            aggregation stays fp32). The named ones are runtime.backends.MODES; the default, DEFAULT_MODE, is
            onnxruntime with the folder's precision.
        memory_arena: False turns onnxruntime's CPU arena off: the same outputs bit for bit, for less memory and
            slightly slower frames (docs/performance.md).
        tune: False (or SPARSE4D_TUNE=0) never tunes: "auto" then follows the manifest's records alone.

    Raises:
        TypeError: `mode` is not a runtime.backends.Mode.
        runtime.errors.MissingFile: there is no manifest.json.
        runtime.InputError: the manifest or a graph file is refused (named with the field), or no plan fits it.
    """

    def __init__(
        self,
        model_dir: StrPath,
        providers: list[str] | None = None,
        threads: int | None = None,
        verify: bool | None = None,
        mode: Mode = DEFAULT_MODE,
        memory_arena: bool = True,
        tune: bool | None = None,
    ) -> None:
        if not isinstance(mode, Mode):
            raise TypeError(
                f"mode: expected a runtime.backends.Mode (e.g. MODES['ort-int8'] or AUTO), got {type(mode).__name__}"
            )
        backend, precision, head_precision = mode
        self.model_dir = Path(model_dir)
        path = manifest_path(self.model_dir)
        manifest = read_manifest(self.model_dir)
        if verify is None:
            verify = os.environ.get(VERIFY_ENV, "1").strip() != "0"
        if verify:
            verify_files(self.model_dir, manifest)
        self.manifest = manifest
        so = session_options(manifest, threads, memory_arena)
        providers = providers or ["CPUExecutionProvider"]
        # backend / precision per graph (runtime.backends: "auto" picks a reduced mode only within the accuracy bounds)
        self.tuning = None
        if backend == "auto" and precision is None and head_precision is None:
            from .tune import tuning_for  # the one upward import of the core: "auto" tunes on first use

            self.tuning = tuning_for(self.model_dir, manifest, threads, enabled=tune)
        try:
            if self.tuning is not None:
                self.plan = self.tuning.plan(manifest)
            else:
                self.plan = plan_graphs(manifest, backend, precision, head_precision)
        except ValueError as exc:
            raise InputError(None, str(exc), path) from None
        self.sessions = {n: open_graph(self.model_dir, n, self.plan[n], so, providers, threads) for n in GRAPHS}

    def with_graphs(self, plan: dict[str, GraphPlan], sessions: dict[str, Any]) -> Engine:
        """A copy of this Engine that runs `sessions` (graph -> an open session, e.g. from open_graph)
        as `plan` (graph -> runtime.backends.GraphPlan) says; the sessions are shared, not copied."""
        other = copy.copy(self)
        other.plan, other.sessions = dict(plan), dict(sessions)
        return other

    @property
    def precisions(self) -> dict[str, str]:
        """graph -> the precision it runs in ("fp32" | "bf16" | "int8"); Mode.precision asks the encoder's only."""
        return {g: p.mode for g, p in self.plan.items()}

    @property
    def backends(self) -> dict[str, str]:
        """graph -> the backend that runs it ("onnxruntime" | "openvino")."""
        return {g: p.backend for g, p in self.plan.items()}

    def describe(self) -> str:
        """One line: each graph's precision and backend, e.g. "encoder int8 (openvino), head_first fp32 (onnxruntime), ...",
        the heads' attention core when it is the fused one, and the encoder's camera groups when it runs per group."""
        line = ", ".join(
            f"{g} {p.mode} ({p.backend})" + (f" [{p.note}]" if p.note else "") for g, p in self.plan.items()
        )
        if self.manifest.get("attention", "plain") == "fused":
            line += "; heads with fused attention (com.microsoft.MultiHeadAttention)"
        if self.encoder_cameras != self.num_cams:
            line += f"; encoder run per {self.encoder_cameras} camera(s)"
        return line

    @property
    def num_cams(self) -> int:
        return int(self.manifest["num_cams"])

    @property
    def image_size(self) -> tuple[int, int]:
        return tuple(self.manifest["image_size"])

    @property
    def class_names(self) -> tuple[str, ...]:
        return tuple(self.manifest["class_names"])

    @property
    def num_anchor(self) -> int:
        return int(self.manifest["num_anchor"])

    @property
    def num_temp_instances(self) -> int:
        return int(self.manifest["num_temp_instances"])

    @property
    def embed_dims(self) -> int:
        """C of the instance features (the encoder's feature width, checked at load; 256 for the official model)."""
        return int(self.manifest["graphs"]["encoder"]["outputs"]["feature"]["shape"][2])

    def _run(self, graph: str, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        spec = self.manifest["graphs"][graph]["inputs"]
        for name, value in feeds.items():
            want = spec[name]
            if list(np.shape(value)) != want["shape"] or np.asarray(value).dtype.name != want["dtype"]:
                raise ValueError(
                    f"{graph}.{name}: expected shape {tuple(want['shape'])} {want['dtype']}, "
                    f"got {tuple(np.shape(value))} {np.asarray(value).dtype}"
                )
        outputs: list[np.ndarray] = self.sessions[graph].run(None, feeds)
        return outputs

    @property
    def encoder_cameras(self) -> int:
        """Cameras per encoder run (the manifest's "encoder_cameras"; num_cams unless exported per camera)."""
        return encoder_cameras(self.manifest)

    def encode(self, img: np.ndarray) -> np.ndarray:
        """Run the image encoder.

        An encoder exported for fewer cameras (``sparse4d-export --encoder-cameras``) runs once per
        group of them; the feature rows are camera-major, so the groups' rows follow each other.

        Args:
            img: [1, K, 3, H, W] float32, the preprocessed images (runtime.preprocess).

        Returns:
            feature [1, F, C] float32, the feature rows of every camera and level.

        Raises:
            ValueError: `img` is not of the manifest's shape or not float32 (naming ``encoder.img``).
        """
        K, Ke = self.num_cams, self.encoder_cameras
        if Ke == K:
            return self._run("encoder", {"img": img})[0]
        want = [1, K, 3, *self.image_size]
        if list(np.shape(img)) != want or np.asarray(img).dtype != np.float32:
            raise ValueError(
                f"encoder.img: expected shape {tuple(want)} float32, got {tuple(np.shape(img))} {np.asarray(img).dtype}"
            )
        rows = int(self.manifest["num_feature_rows"]) // K * Ke  # feature rows of one group
        out = np.empty((1, int(self.manifest["num_feature_rows"]), self.embed_dims), np.float32)
        for k in range(0, K, Ke):
            group = self._run("encoder", {"img": np.ascontiguousarray(img[:, k : k + Ke])})[0]
            out[:, k // Ke * rows : (k // Ke + 1) * rows] = group
        return out

    def _camera_mask(self, camera_mask: np.ndarray | None) -> np.ndarray:
        return np.ones((1, self.num_cams), np.float32) if camera_mask is None else camera_mask

    def head_first(
        self,
        feature: np.ndarray,
        projection_mat: np.ndarray,
        image_wh: np.ndarray,
        camera_mask: np.ndarray | None = None,
    ) -> dict[str, np.ndarray]:
        """Run the first-frame head (no temporal cache).

        Args:
            feature: [1, F, C] float32, what `encode` returned.
            projection_mat: [1, K, 4, 4] float32, lidar -> network-input pixels per camera.
            image_wh: [1, K, 2] float32, the network input's (W, H) per camera.
            camera_mask: [1, K] float32, 0 for a missing camera (None: every camera present).

        Returns:
            instance_feature [1, N, C], anchor [1, N, 11], classification [1, N, num_classes] and quality [1, N, 2]
            (centerness, yawness) float32, N = num_anchor.

        Raises:
            ValueError: an input that is not of the manifest's shape and dtype (naming ``head_first.<input>``).
        """
        out = self._run(
            "head_first",
            {
                "feature": feature,
                "projection_mat": projection_mat,
                "image_wh": image_wh,
                "camera_mask": self._camera_mask(camera_mask),
            },
        )
        return dict(zip(HEAD_OUTPUTS, out))

    def head_temporal(
        self,
        feature: np.ndarray,
        projection_mat: np.ndarray,
        image_wh: np.ndarray,
        cached_feature: np.ndarray,
        cached_anchor: np.ndarray,
        mask: np.ndarray,
        time_interval: np.ndarray,
        camera_mask: np.ndarray | None = None,
    ) -> dict[str, np.ndarray]:
        """Run the temporal head on the instance bank's cache (runtime.InstanceBank.get).

        Args:
            feature: [1, F, C] float32, what `encode` returned.
            projection_mat: [1, K, 4, 4] float32, lidar -> network-input pixels per camera.
            image_wh: [1, K, 2] float32, the network input's (W, H) per camera.
            cached_feature: [1, N_t, C] float32, the cached instances' features.
            cached_anchor: [1, N_t, 11] float32, the cached anchors projected into this frame.
            mask: [1] bool, False when the cache is too old (its gap is past max_time_interval).
            time_interval: [1] float32 seconds since the cached frame.
            camera_mask: [1, K] float32, 0 for a missing camera (None: every camera present).

        Returns:
            The outputs of `head_first`: instance_feature, anchor, classification and quality.

        Raises:
            ValueError: an input that is not of the manifest's shape and dtype (naming ``head_temporal.<input>``).
        """
        out = self._run(
            "head_temporal",
            {
                "feature": feature,
                "projection_mat": projection_mat,
                "image_wh": image_wh,
                "cached_feature": cached_feature,
                "cached_anchor": cached_anchor,
                "mask": mask,
                "time_interval": time_interval,
                "camera_mask": self._camera_mask(camera_mask),
            },
        )
        return dict(zip(HEAD_OUTPUTS, out))
