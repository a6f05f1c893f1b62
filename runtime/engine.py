"""runtime.Engine: the exported graphs in onnxruntime, torch-free.

One Engine holds the three ONNX Runtime sessions (encoder, first-frame head, temporal head)
and serves any number of `runtime.Session`s. `InferenceSession.run` is thread-safe, so
Sessions on different threads may share one Engine.

What is checked when a model folder loads (every failure is a runtime.InputError naming the
file and the field; a missing manifest.json is FileNotFoundError):
1. manifest.json as a whole, before any graph is opened: strict JSON, format, a known
   version (2; version 1 folders, whose .data files had no hash, are refused with a request
   to re-export), runtime/schemas/manifest.schema.json, and the graph inputs/outputs against
   num_cams, image_size, num_anchor, num_temp_instances and class_names;
2. every file it names is a plain name inside the folder (no absolute path, no "..", no
   symlink that leads out) and a regular file, listed in "files";
3. the SHA-256 of every file in "files" (.onnx and .data) - on by default; Engine(verify=False)
   or SPARSE4D_VERIFY_MODEL=0 skips it (about 2 s per GB: 0.6 s for 280 MB on a shared 2-core Xeon);
4. each graph loads in onnxruntime (its errors are wrapped, naming the file) and takes and
   gives exactly the inputs and outputs its manifest entry says, so a swapped graph fails here.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np
import onnxruntime as ort

from ._custom_ops import custom_op_library
from .backends import DEFAULT_MODE, Mode, plan_graphs
from .errors import InputError
from .schema import check, load_schema, read_json

MANIFEST_FORMAT = "sparse4d-edge-model"
MANIFEST_VERSIONS = (2,)  # the manifest versions this runtime reads
MAX_MANIFEST_BYTES = 16 << 20
VERIFY_ENV = "SPARSE4D_VERIFY_MODEL"  # "0": skip the SHA-256 check (Engine(verify=None) reads it)
HEAD_OUTPUTS = ("instance_feature", "anchor", "classification", "quality")
GRAPHS = ("encoder", "head_first", "head_temporal")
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


def sha256_of(path) -> str:
    """Hex SHA-256 of a file, read in 1 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def encoder_cameras(m: dict) -> int:
    """Cameras per encoder run: the manifest's "encoder_cameras" (absent: all num_cams at once)."""
    return int(m.get("encoder_cameras", m["num_cams"]))


def expected_io(m: dict) -> dict[str, dict[str, dict[str, tuple[list, str]]]]:
    """graph -> "inputs"/"outputs" -> name -> (shape, dtype) that the runtime feeds and reads,
    from the manifest's sizes (C, the feature width, from the encoder's output)."""
    K, (H, W), rows = m["num_cams"], m["image_size"], m["num_feature_rows"]
    Ke = encoder_cameras(m)
    N, Nt, classes = m["num_anchor"], m["num_temp_instances"], len(m["class_names"])
    feature = m["graphs"]["encoder"]["outputs"].get("feature", {}).get("shape", [None] * 3)
    C = feature[2] if len(feature) == 3 and isinstance(feature[2], int) and feature[2] > 0 else "C >= 1"
    f32 = "float32"
    head_in = {
        "feature": ([1, rows, C], f32),
        "projection_mat": ([1, K, 4, 4], f32),
        "image_wh": ([1, K, 2], f32),
        "camera_mask": ([1, K], f32),
    }
    head_out = {
        "instance_feature": ([1, N, C], f32),
        "anchor": ([1, N, 11], f32),
        "classification": ([1, N, classes], f32),
        "quality": ([1, N, 2], f32),
    }
    temporal_in = dict(list(head_in.items())[:3])
    temporal_in.update(
        {
            "cached_feature": ([1, Nt, C], f32),
            "cached_anchor": ([1, Nt, 11], f32),
            "mask": ([1], "bool"),
            "time_interval": ([1], f32),
            "camera_mask": ([1, K], f32),
        }
    )
    return {
        "encoder": {"inputs": {"img": ([1, Ke, 3, H, W], f32)}, "outputs": {"feature": ([1, rows // K * Ke, C], f32)}},
        "head_first": {"inputs": head_in, "outputs": head_out},
        "head_temporal": {"inputs": temporal_in, "outputs": head_out},
    }


def _safe_file(model_dir: Path, field: str, name: str) -> Path:
    """model_dir / name, refused unless it is a regular file inside model_dir (no symlink out)."""
    p = Path(name)
    if p.is_absolute() or p.name != name or name in (".", "..") or "\\" in name or "\0" in name:
        raise InputError(field, f"expected a file name inside the model folder, got {name!r}")
    root = model_dir.resolve()
    path = model_dir / name
    try:
        real = path.resolve(strict=True)
    except (OSError, RuntimeError):
        raise InputError(field, f"expected the file {name!r} in the model folder, missing") from None
    if real.parent != root and root not in real.parents:
        raise InputError(field, f"expected a file inside the model folder, got {name!r} leading to {real}")
    if not real.is_file():
        raise InputError(field, f"expected {name!r} to be a regular file")
    return path


def read_manifest(model_dir) -> dict:
    """model_dir/manifest.json, validated as a whole (see the module docstring, steps 1 and 2)."""
    model_dir = Path(model_dir)
    path = model_dir / "manifest.json"
    m = read_json(path, MAX_MANIFEST_BYTES)
    try:
        if not isinstance(m, dict):
            raise InputError(None, f"expected a JSON object, got {type(m).__name__}")
        if m.get("format") != MANIFEST_FORMAT:
            raise InputError("format", f"expected {MANIFEST_FORMAT!r}, got {m.get('format')!r}")
        version = m.get("version")
        if type(version) is int and version == 1:
            raise InputError(
                "version",
                "expected 2, got 1: this folder was written by an older sparse4d-export "
                "whose manifest has no SHA-256 of the .data files; re-export it "
                "(sparse4d-export ... --out DIR)",
            )
        if type(version) is not int or version not in MANIFEST_VERSIONS:
            raise InputError(
                "version",
                f"expected one of {list(MANIFEST_VERSIONS)} (the versions this runtime reads), got {version!r}",
            )
        check(m, load_schema("manifest"))
        Ke = encoder_cameras(m)
        if m["num_cams"] % Ke != 0 or m["num_feature_rows"] % m["num_cams"] != 0:
            raise InputError(
                "encoder_cameras",
                f"expected a divisor of num_cams = {m['num_cams']} (and num_feature_rows = {m['num_feature_rows']} "
                f"divisible by num_cams), got {Ke}",
            )
        if m["num_temp_instances"] > m["num_anchor"]:
            raise InputError(
                "num_temp_instances", f"expected <= num_anchor = {m['num_anchor']}, got {m['num_temp_instances']}"
            )
        for graph, io in expected_io(m).items():
            for kind, want in io.items():
                got = m["graphs"][graph][kind]
                if list(got) != list(want):
                    raise InputError(f"graphs.{graph}.{kind}", f"expected {list(want)}, got {list(got)}")
                for name, (shape, dtype) in want.items():
                    field = f"graphs.{graph}.{kind}.{name}"
                    if got[name]["shape"] != shape or got[name]["dtype"] != dtype:
                        raise InputError(
                            field, f"expected shape {shape} {dtype}, got {got[name]['shape']} {got[name]['dtype']}"
                        )
            g = m["graphs"][graph]
            if g["uses_custom_op"] and m["deformable"] != "custom":
                raise InputError(
                    f"graphs.{graph}.uses_custom_op", f"expected false with deformable = {m['deformable']!r}, got true"
                )
            for key in ("file", "external_data"):
                if g[key] is not None:
                    _safe_file(model_dir, f"graphs.{graph}.{key}", g[key])
                if g[key] is not None and g[key] not in m["files"]:
                    raise InputError(f"graphs.{graph}.{key}", f'expected a file listed in "files", got {g[key]!r}')
            if m["files"][g["file"]] != g["sha256"]:
                raise InputError(f"graphs.{graph}.sha256", f"expected the SHA-256 of files[{g['file']!r}], got another")
        for name in m["files"]:
            _safe_file(model_dir, f"files[{name!r}]", name)
    except InputError as exc:
        raise exc.within(file=path) from None
    return m


def verify_files(model_dir, manifest: dict) -> None:
    """SHA-256 of every file in manifest["files"]; InputError naming the first that differs."""
    model_dir = Path(model_dir)
    for name, want in manifest["files"].items():
        got = sha256_of(model_dir / name)
        if got != want:
            raise InputError(
                f"files[{name!r}]",
                f"SHA-256 {got[:16]}... differs from manifest.json's {want[:16]}... "
                f"(the file changed after export: copy it again or re-export; "
                f"Engine(verify=False) or {VERIFY_ENV}=0 skips this check)",
                model_dir / name,
            )


def _open_graph(model_dir: Path, graph: str, spec: dict, so, providers) -> ort.InferenceSession:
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


class Engine:
    """The exported model in `model_dir` (written by `sparse4d-export`).

    providers: onnxruntime execution providers (default: CPU). threads: intra-op threads
    per session (default: onnxruntime's choice). Outputs are bitwise identical for any
    thread count on the CPU provider. backend: "onnxruntime" | "openvino" | "auto";
    precision (the encoder): None (the manifest's mode) | "fp32" | "bf16" | "int8";
    head_precision (both heads): None (fp32, or what backend "auto" picks) | "fp32" (onnxruntime)
    | "bf16" (OpenVINO; the deformable aggregation stays fp32) - see runtime.backends; fp32 on
    onnxruntime is the exact path. mode: the three as one runtime.backends.Mode (backend, precision,
    heads), in place of those keywords. memory_arena=False: onnxruntime's
    CPU arena off - the same outputs bit for bit; measured at R50 6x256x704 (2 threads, one
    process, interleaved): peak RSS 1018 instead of 1296 MiB (int8 encoder: 700 instead of
    963 MiB) for frames about 4% slower.
    """

    def __init__(
        self,
        model_dir,
        providers=None,
        threads: int | None = None,
        verify: bool | None = None,
        backend: str = "onnxruntime",
        precision: str | None = None,
        memory_arena: bool = True,
        head_precision: str | None = None,
        mode: Mode | None = None,
    ):
        if mode is not None:
            if (backend, precision, head_precision) != tuple(DEFAULT_MODE):
                raise ValueError("mode: give either mode or backend / precision / head_precision, not both")
            backend, precision, head_precision = mode
        self.model_dir = Path(model_dir)
        path = self.model_dir / "manifest.json"
        if not path.exists():
            raise FileNotFoundError(f"model_dir: no manifest.json in {self.model_dir} (run sparse4d-export first)")
        manifest = read_manifest(self.model_dir)
        if verify is None:
            verify = os.environ.get(VERIFY_ENV, "1").strip() != "0"
        if verify:
            verify_files(self.model_dir, manifest)
        self.manifest = manifest
        so = ort.SessionOptions()
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.enable_cpu_mem_arena = bool(memory_arena)
        # A graph's pool spins through its Run, but stops when the Run ends: otherwise the encoder's
        # idle pool keeps spinning on a core while the head runs next. Measured in one process,
        # interleaved, 2 threads: the tiny default's temporal head 39 -> 22 ms and its frame
        # 87 -> 72 ms; R50 frames unchanged (1422 vs 1430 ms). Turning spinning off altogether made
        # R50 frames 1.26x slower. Outputs are the same bit for bit.
        so.add_session_config_entry("session.force_spinning_stop", "1")
        if threads is not None:
            if not isinstance(threads, int) or threads < 1:
                raise ValueError(f"threads: expected a positive int, got {threads!r}")
            so.intra_op_num_threads = threads
            so.inter_op_num_threads = 1
        if any(g.get("uses_custom_op") for g in manifest["graphs"].values()):
            so.register_custom_ops_library(custom_op_library())
        providers = providers or ["CPUExecutionProvider"]
        # backend / precision per graph (runtime.backends: "auto" picks a reduced mode only within the accuracy bounds)
        try:
            self.plan = plan_graphs(manifest, backend, precision, head_precision)
        except ValueError as exc:
            raise InputError(None, str(exc), path) from None
        self.sessions = {}
        for name in GRAPHS:
            plan = self.plan[name]
            if plan.backend == "openvino":
                from .backends.openvino import OpenVINOGraph

                self.sessions[name] = OpenVINOGraph(
                    self.model_dir / plan.spec["file"],
                    plan.mode,
                    threads,
                    plan.spec,
                    custom_op=plan.spec["uses_custom_op"],
                )
            else:
                self.sessions[name] = _open_graph(self.model_dir, name, plan.spec, so, providers)

    @property
    def precision(self) -> dict[str, str]:
        """graph -> the precision it runs in ("fp32" | "bf16" | "int8")."""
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

    def _run(self, graph: str, feeds: dict) -> list[np.ndarray]:
        spec = self.manifest["graphs"][graph]["inputs"]
        for name, value in feeds.items():
            want = spec[name]
            if list(np.shape(value)) != want["shape"] or np.asarray(value).dtype.name != want["dtype"]:
                raise ValueError(
                    f"{graph}.{name}: expected shape {tuple(want['shape'])} {want['dtype']}, "
                    f"got {tuple(np.shape(value))} {np.asarray(value).dtype}"
                )
        return self.sessions[graph].run(None, feeds)

    @property
    def encoder_cameras(self) -> int:
        """Cameras per encoder run (the manifest's "encoder_cameras"; num_cams unless exported per camera)."""
        return encoder_cameras(self.manifest)

    def encode(self, img: np.ndarray) -> np.ndarray:
        """img [1, K, 3, H, W] float32 -> feature [1, F, 256] float32.

        An encoder exported for fewer cameras (``sparse4d-export --encoder-cameras``) runs once per
        group of them; the feature rows are camera-major, so the groups' rows follow each other.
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

    def _camera_mask(self, camera_mask) -> np.ndarray:
        return np.ones((1, self.num_cams), np.float32) if camera_mask is None else camera_mask

    def head_first(self, feature, projection_mat, image_wh, camera_mask=None) -> dict[str, np.ndarray]:
        """-> instance_feature [1, 900, 256], anchor [1, 900, 11], classification [1, 900, 10], quality [1, 900, 2].

        camera_mask [1, K] float32 (None: every camera present).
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
        self, feature, projection_mat, image_wh, cached_feature, cached_anchor, mask, time_interval, camera_mask=None
    ) -> dict[str, np.ndarray]:
        """As head_first, plus cached_feature [1, 600, 256], cached_anchor [1, 600, 11], mask [1] bool, time_interval [1]."""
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
