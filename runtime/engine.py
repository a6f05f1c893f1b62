"""runtime.Engine: the exported graphs in onnxruntime, torch-free.

One Engine holds the three ONNX Runtime sessions (encoder, first-frame head, temporal head)
and serves any number of `runtime.Session`s. `InferenceSession.run` is thread-safe, so
Sessions on different threads may share one Engine.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnxruntime as ort

from ._custom_ops import custom_op_library

MANIFEST_FORMAT = "sparse4d-edge-model"
HEAD_OUTPUTS = ("instance_feature", "anchor", "classification", "quality")
GRAPHS = ("encoder", "head_first", "head_temporal")


class Engine:
    """The exported model in `model_dir` (written by `sparse4d-export`).

    providers: onnxruntime execution providers (default: CPU). threads: intra-op threads
    per session (default: onnxruntime's choice). Outputs are bitwise identical for any
    thread count on the CPU provider.
    """

    def __init__(self, model_dir, providers=None, threads: int | None = None):
        self.model_dir = Path(model_dir)
        path = self.model_dir / "manifest.json"
        if not path.is_file():
            raise FileNotFoundError(f"model_dir: no manifest.json in {self.model_dir} (run sparse4d-export first)")
        manifest = json.loads(path.read_text())
        if manifest.get("format") != MANIFEST_FORMAT:
            raise ValueError(f"{path}: expected format {MANIFEST_FORMAT!r}, got {manifest.get('format')!r}")
        self.manifest = manifest
        so = ort.SessionOptions()
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        if threads is not None:
            if not isinstance(threads, int) or threads < 1:
                raise ValueError(f"threads: expected a positive int, got {threads!r}")
            so.intra_op_num_threads = threads
            so.inter_op_num_threads = 1
        if any(g.get("uses_custom_op") for g in manifest["graphs"].values()):
            so.register_custom_ops_library(custom_op_library())
        providers = providers or ["CPUExecutionProvider"]
        self.sessions = {}
        for name in GRAPHS:
            file = self.model_dir / manifest["graphs"][name]["file"]
            if not file.is_file():
                raise FileNotFoundError(f"model_dir: {file.name} listed in manifest.json is missing from {self.model_dir}")
            self.sessions[name] = ort.InferenceSession(str(file), so, providers=providers)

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

    def _run(self, graph: str, feeds: dict) -> list[np.ndarray]:
        spec = self.manifest["graphs"][graph]["inputs"]
        for name, value in feeds.items():
            want = spec[name]
            if list(np.shape(value)) != want["shape"] or np.asarray(value).dtype.name != want["dtype"]:
                raise ValueError(f"{graph}.{name}: expected shape {tuple(want['shape'])} {want['dtype']}, "
                                 f"got {tuple(np.shape(value))} {np.asarray(value).dtype}")
        return self.sessions[graph].run(None, feeds)

    def encode(self, img: np.ndarray) -> np.ndarray:
        """img [1, K, 3, H, W] float32 -> feature [1, F, 256] float32."""
        return self._run("encoder", {"img": img})[0]

    def _camera_mask(self, camera_mask) -> np.ndarray:
        return np.ones((1, self.num_cams), np.float32) if camera_mask is None else camera_mask

    def head_first(self, feature, projection_mat, image_wh, camera_mask=None) -> dict[str, np.ndarray]:
        """-> instance_feature [1, 900, 256], anchor [1, 900, 11], classification [1, 900, 10], quality [1, 900, 2].

        camera_mask [1, K] float32 (None: every camera present).
        """
        out = self._run("head_first", {"feature": feature, "projection_mat": projection_mat, "image_wh": image_wh,
                                       "camera_mask": self._camera_mask(camera_mask)})
        return dict(zip(HEAD_OUTPUTS, out))

    def head_temporal(self, feature, projection_mat, image_wh, cached_feature, cached_anchor, mask,
                      time_interval, camera_mask=None) -> dict[str, np.ndarray]:
        """As head_first, plus cached_feature [1, 600, 256], cached_anchor [1, 600, 11], mask [1] bool, time_interval [1]."""
        out = self._run("head_temporal", {
            "feature": feature, "projection_mat": projection_mat, "image_wh": image_wh,
            "cached_feature": cached_feature, "cached_anchor": cached_anchor, "mask": mask,
            "time_interval": time_interval, "camera_mask": self._camera_mask(camera_mask),
        })
        return dict(zip(HEAD_OUTPUTS, out))
