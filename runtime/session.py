"""runtime.Session: one per camera rig. Preprocessing, the instance bank, the head graphs,
Algorithm 1 and decoding, frame after frame.

    session = Session(engine, rig=rig)                 # or Session(engine) with per-frame lidar2img
    result = session.step(Frame(images, timestamp=t, lidar2global=pose))

`engine` is a `runtime.Engine` (ONNX Runtime) or an `export.TorchEngine`; both offer
`encode`, `head_first` and `head_temporal` on numpy arrays.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from .decode import check_array
from .instance_bank import InstanceBank, InstanceBankConfig, check_pose, check_timestamp
from .preprocess import Preprocessor
from .rig import Rig


@dataclass
class Frame:
    """One synchronised capture of the rig.

    images:       K uint8 BGR arrays [H, W, 3], one per camera (None for a missing camera)
    lidar2img:    [K, 4, 4] float64, lidar -> pixels of *these* images; optional with a rig
    timestamp:    float64 seconds
    lidar2global: [4, 4] float64 (or give ego2global and let the rig's lidar2ego complete it)
    ego2global:   [4, 4] float64, optional alternative to lidar2global
    """

    images: Sequence[np.ndarray | None]
    lidar2img: np.ndarray | None = None
    timestamp: float | None = None
    lidar2global: np.ndarray | None = None
    ego2global: np.ndarray | None = None


@dataclass
class Result:
    """Detections of one frame, sorted by score (descending), in the lidar frame.

    boxes:      [N, 10] float32 (x, y, z, w, l, h, yaw, vx, vy, vz); (x, y, z) is the box centre
    scores:     [N] float32, sigmoid(max_c cls) * sigmoid(centerness)
    cls_scores: [N] float32, sigmoid(max_c cls) (official mode: in the official misaligned order)
    labels:     [N] int64, index into class_names
    track_ids:  [N] int64 (-1: no track)
    """

    boxes: np.ndarray
    scores: np.ndarray
    cls_scores: np.ndarray
    labels: np.ndarray
    track_ids: np.ndarray
    timestamp: float = 0.0
    class_names: tuple[str, ...] = ()
    lidar2global: np.ndarray = field(default_factory=lambda: np.eye(4))

    def __len__(self) -> int:
        return int(self.scores.shape[0])

    @property
    def names(self) -> list[str]:
        return [self.class_names[i] for i in self.labels]


class Session:
    """Runs Sparse4Dv3 on one camera rig, keeping its temporal instance bank.

    tracking: "paper" (Algorithm 1, the default) or "official" (the released code's ids and
    its 300 outputs). A Session is not shared between threads; several Sessions may share
    one engine and be stepped from different threads.
    """

    def __init__(self, engine, rig: Rig | None = None, tracking: str = "paper",
                 tracking_threshold: float = 0.25, confidence_decay: float = 0.6,
                 max_time_interval: float = 2.0):
        self.engine = engine
        self.num_cams = int(engine.num_cams)
        self.input_size = tuple(engine.image_size)
        self.class_names = tuple(engine.class_names)
        self.rig = rig
        self.bank = InstanceBank(InstanceBankConfig(
            num_anchor=int(engine.num_anchor), num_temp_instances=int(engine.num_temp_instances),
            confidence_decay=confidence_decay, max_time_interval=max_time_interval,
            tracking=tracking, tracking_threshold=tracking_threshold,
        ))
        h, w = self.input_size
        self.image_wh = np.tile(np.array([[[w, h]]], dtype=np.float32), (1, self.num_cams, 1))
        if rig is not None:
            if len(rig.cameras) != self.num_cams:
                raise ValueError(f"rig.cameras: expected {self.num_cams} cameras (the engine's), got {len(rig.cameras)}")
            if tuple(rig.input_size) != self.input_size:
                raise ValueError(f"rig.input_size: expected {self.input_size} (the engine's), got {tuple(rig.input_size)}")
            self.preprocess = rig.preprocessor()
            self.lidar2img = rig.lidar2img()
        else:
            self.preprocess = Preprocessor(self.num_cams, self.input_size)
            self.lidar2img = None

    @property
    def tracking(self) -> str:
        return self.bank.config.tracking

    def reset(self) -> None:
        """Forget the temporal state: the next frame runs the first-frame head, ids restart at 0."""
        self.bank.reset()

    def _projection(self, frame: Frame, images: list) -> np.ndarray:
        """projection_mat [1, K, 4, 4] float32 for the network input (spec §3.2)."""
        if frame.lidar2img is None:
            if self.lidar2img is None:
                raise ValueError("lidar2img: expected [K, 4, 4] float64 (the Session has no rig), got None")
            return self.lidar2img.astype(np.float32)[None]
        l2i = np.asarray(frame.lidar2img)
        if l2i.shape != (self.num_cams, 4, 4):
            raise ValueError(f"lidar2img: expected shape ({self.num_cams}, 4, 4), got {tuple(l2i.shape)}")
        if not np.issubdtype(l2i.dtype, np.floating) or not np.isfinite(l2i).all():
            raise ValueError(f"lidar2img: expected finite float64 values, got dtype {l2i.dtype}"
                             + ("" if not np.issubdtype(l2i.dtype, np.floating) else " with NaN/Inf"))
        if self.rig is None:
            sizes = [tuple(im.shape[:2]) if im is not None else self.preprocess.source_sizes[i] for i, im in enumerate(images)]
            if sizes != self.preprocess.source_sizes:
                self.preprocess = Preprocessor(self.num_cams, self.input_size, sizes)
        return (self.preprocess.augmentation_matrices() @ l2i.astype(np.float64)).astype(np.float32)[None]

    def _pose(self, frame: Frame) -> np.ndarray:
        if frame.lidar2global is not None:
            return check_pose("lidar2global", frame.lidar2global)
        if frame.ego2global is not None:
            lidar2ego = self.rig.lidar2ego if self.rig is not None else None
            if lidar2ego is None:
                raise ValueError("ego2global: needs a rig with lidar2ego; give lidar2global instead")
            return check_pose("ego2global", frame.ego2global) @ lidar2ego
        raise ValueError("lidar2global: expected [4, 4] float64 (or ego2global with a rig), got None")

    def step(self, frame: Frame) -> Result:
        """Run one frame. Nothing in the Session changes unless the frame succeeds."""
        if not isinstance(frame, Frame):
            raise TypeError(f"frame: expected runtime.Frame, got {type(frame).__name__}")
        images = list(frame.images) if frame.images is not None else []
        if len(images) != self.num_cams:
            raise ValueError(f"images: expected {self.num_cams} images (one per camera), got {len(images)}")
        timestamp = check_timestamp(frame.timestamp)
        pose = self._pose(frame)
        projection_mat = self._projection(frame, images)
        img = self.preprocess(images)

        bank = self.bank
        temporal = bank.get(timestamp, pose)
        if temporal is not None:
            prev = bank.timestamp
            if timestamp <= prev:
                warnings.warn(f"timestamp {timestamp!r} is not after the previous frame's {prev!r}: "
                              "the instance bank is reset", RuntimeWarning, stacklevel=2)
                temporal = None
            elif self.tracking == "paper" and not bool(temporal.mask[0]):
                temporal = None        # a gap beyond max_time_interval: tracks restart cleanly
        feature = self.engine.encode(img)
        if temporal is None:
            out = self.engine.head_first(feature, projection_mat, self.image_wh)
        else:
            out = self.engine.head_temporal(feature, projection_mat, self.image_wh, temporal.cached_feature,
                                            temporal.cached_anchor, temporal.mask, temporal.time_interval)
        fr = bank.commit(timestamp, pose, temporal, restart=temporal is None, **out)
        det = fr.detections
        return Result(boxes=det.boxes_3d, scores=det.scores_3d, cls_scores=det.cls_scores, labels=det.labels_3d,
                      track_ids=det.instance_ids, timestamp=timestamp, class_names=self.class_names,
                      lidar2global=pose)
