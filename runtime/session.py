"""runtime.Session: one per camera rig. Preprocessing, the instance bank, the head graphs,
Algorithm 1 and decoding, frame after frame.

    session = Session(engine, rig=rig)                 # or Session(engine) with per-frame lidar2img
    result = session.step(Frame(images, timestamp=t, lidar2global=pose))

`engine` is a `runtime.Engine` (ONNX Runtime) or an `export.TorchEngine`; both offer
`encode`, `head_first` and `head_temporal` on numpy arrays.

Faults, and what the Session does:
- a missing camera (its image is None): the camera's samples are masked out of the
  deformable aggregation (its weights are zeroed), the frame still runs;
- a gap beyond max_time_interval: "official" keeps the official behaviour (the cache is
  not inserted, ids restart, temp_gnn still attends to the stale cache, spec §9.3);
  "paper" resets the bank, so tracks restart cleanly from a first frame;
- a timestamp that goes backwards or repeats: the bank is reset, with a RuntimeWarning;
- NaN/Inf, wrong shapes or dtypes, a non-rigid pose: ValueError naming the field.
A rejected frame leaves the Session's state (`state_dict()`) exactly as it was.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .decode import transform_boxes
from .instance_bank import InstanceBank, InstanceBankConfig, check_pose, check_timestamp
from .preprocess import Preprocessor
from .rig import Rig, rigid_inverse

STATE_FORMAT = "sparse4d-edge-session"
STATE_VERSION = 1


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
    """Detections of one frame, sorted by score (descending).

    boxes:        [N, 10] float32 (x, y, z, w, l, h, yaw, vx, vy, vz), lidar frame, box centre
    scores:       [N] float32, sigmoid(max_c cls) * sigmoid(centerness)
    cls_scores:   [N] float32, sigmoid(max_c cls) (official mode: the official misaligned order)
    labels:       [N] int64, index into class_names
    track_ids:    [N] int64 (-1: no track)
    boxes_ego:    [N, 10] float64 in the ego frame (None when lidar2ego is unknown)
    boxes_global: [N, 10] float64 in the global frame
    lidar2global, lidar2ego: [4, 4] float64 poses of this frame (lidar2ego may be None)
    """

    boxes: np.ndarray
    scores: np.ndarray
    cls_scores: np.ndarray
    labels: np.ndarray
    track_ids: np.ndarray
    timestamp: float
    class_names: tuple[str, ...]
    lidar2global: np.ndarray
    lidar2ego: np.ndarray | None
    boxes_ego: np.ndarray | None
    boxes_global: np.ndarray
    first_frame: bool

    def __len__(self) -> int:
        return int(self.scores.shape[0])

    @property
    def names(self) -> list[str]:
        return [self.class_names[i] for i in self.labels]


def _check_lidar2img(value, num_cams: int) -> np.ndarray:
    a = np.asarray(value)
    if a.shape != (num_cams, 4, 4):
        raise ValueError(f"lidar2img: expected shape ({num_cams}, 4, 4) float64, got {a.shape}")
    if a.dtype.kind != "f":
        raise ValueError(f"lidar2img: expected float64 values, got dtype {a.dtype}")
    if not np.isfinite(a).all():
        bad = sorted({int(i) for i in np.argwhere(~np.isfinite(a))[:, 0]})
        raise ValueError(f"lidar2img: expected finite values, got NaN/Inf for cameras {bad}")
    return a.astype(np.float64)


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
            if not isinstance(rig, Rig):
                raise TypeError(f"rig: expected a runtime.Rig, got {type(rig).__name__}")
            if len(rig.cameras) != self.num_cams:
                raise ValueError(f"rig.cameras: expected {self.num_cams} cameras (the engine's), got {len(rig.cameras)}")
            if tuple(rig.input_size) != self.input_size:
                raise ValueError(f"rig.input_size: expected {self.input_size} (the engine's), got {tuple(rig.input_size)}")
            self.preprocess = rig.preprocessor()
            self.lidar2img = rig.lidar2img()          # [K, 4, 4] float64 for the network input
        else:
            self.preprocess = Preprocessor(self.num_cams, self.input_size)
            self.lidar2img = None

    @property
    def tracking(self) -> str:
        return self.bank.config.tracking

    def reset(self) -> None:
        """Forget the temporal state: the next frame runs the first-frame head, ids restart at 0."""
        self.bank.reset()

    # -- snapshot and restore --------------------------------------------------------------

    def state_dict(self) -> dict[str, np.ndarray]:
        """The Session's temporal state as numpy arrays (the instance bank's, prefixed "bank.")."""
        state = {f"bank.{k}": v for k, v in self.bank.state_dict().items()}
        state["format"] = np.array(STATE_FORMAT)
        state["version"] = np.array(STATE_VERSION)
        state["tracking"] = np.array(self.tracking)
        return state

    def load_state_dict(self, state) -> None:
        """Restore `state_dict()` (or np.load of `save()`); ValueError naming the key on mismatch."""
        for key, want in (("format", STATE_FORMAT), ("version", STATE_VERSION), ("tracking", self.tracking)):
            if key not in state:
                raise ValueError(f"state_dict: missing key {key!r}")
            got = np.asarray(state[key]).item()
            if got != want:
                raise ValueError(f"state_dict[{key!r}]: expected {want!r}, got {got!r}")
        self.bank.load_state_dict({k[5:]: v for k, v in state.items() if k.startswith("bank.")})

    def save(self, path) -> None:
        """Write `state_dict()` to an .npz file."""
        np.savez(path, **self.state_dict())

    def load(self, path) -> None:
        """Restore the state written by `save(path)`."""
        with np.load(path, allow_pickle=False) as z:
            self.load_state_dict({k: z[k] for k in z.files})

    # -- one frame ---------------------------------------------------------------------------

    def _pose(self, frame: Frame) -> tuple[np.ndarray, np.ndarray | None]:
        """lidar2global [4, 4] and lidar2ego [4, 4] (or None) of the frame, validated."""
        rig_l2e = self.rig.lidar2ego if self.rig is not None else None
        ego2global = None if frame.ego2global is None else check_pose("ego2global", frame.ego2global)
        if frame.lidar2global is not None:
            lidar2global = check_pose("lidar2global", frame.lidar2global)
            if ego2global is not None:
                return lidar2global, rigid_inverse(ego2global) @ lidar2global
            return lidar2global, rig_l2e
        if ego2global is not None:
            if rig_l2e is None:
                raise ValueError("ego2global: needs a rig (for lidar2ego); give lidar2global instead")
            return ego2global @ rig_l2e, rig_l2e
        raise ValueError("lidar2global: expected [4, 4] float64 (or ego2global with a rig), got None")

    def _projection(self, frame: Frame, images: list) -> tuple[np.ndarray, Preprocessor]:
        """projection_mat [1, K, 4, 4] float32 for the network input (spec §3.2), and the
        preprocessor for these images (a new one when images of a rig-less Session change size)."""
        pre = self.preprocess
        if frame.lidar2img is None:
            if self.lidar2img is None:
                raise ValueError(f"lidar2img: expected [{self.num_cams}, 4, 4] float64 (the Session has no rig), got None")
            return self.lidar2img.astype(np.float32)[None], pre
        l2i = _check_lidar2img(frame.lidar2img, self.num_cams)
        if self.rig is None:
            sizes = [tuple(im.shape[:2]) if isinstance(im, np.ndarray) and im.ndim == 3 else pre.source_sizes[i]
                     for i, im in enumerate(images)]
            if sizes != pre.source_sizes:
                pre = Preprocessor(self.num_cams, self.input_size, sizes)
        return (pre.augmentation_matrices() @ l2i).astype(np.float32)[None], pre

    def step(self, frame: Frame) -> Result:
        """Run one frame. Nothing in the Session changes unless the frame succeeds."""
        if not isinstance(frame, Frame):
            raise TypeError(f"frame: expected runtime.Frame, got {type(frame).__name__}")
        if not isinstance(frame.images, (list, tuple)):
            raise ValueError(f"images: expected a list of {self.num_cams} uint8 BGR arrays, got {type(frame.images).__name__}")
        images = list(frame.images)
        if len(images) != self.num_cams:
            raise ValueError(f"images: expected {self.num_cams} images (one per camera), got {len(images)}")
        if all(im is None for im in images):
            raise ValueError(f"images: every one of the {self.num_cams} cameras is missing (None)")
        timestamp = check_timestamp(frame.timestamp)
        lidar2global, lidar2ego = self._pose(frame)
        projection_mat, pre = self._projection(frame, images)
        img = pre(images)                                        # validates every image first
        camera_mask = pre.camera_valid.astype(np.float32)[None]  # [1, K]

        bank = self.bank
        temporal = bank.get(timestamp, lidar2global)
        if temporal is not None:
            if timestamp <= bank.timestamp:
                warnings.warn(f"timestamp {timestamp!r} is not after the previous frame's {bank.timestamp!r}: "
                              "the instance bank is reset", RuntimeWarning, stacklevel=2)
                temporal = None
            elif self.tracking == "paper" and not bool(temporal.mask[0]):
                temporal = None                                  # gap > max_time_interval: restart tracks
        feature = self.engine.encode(img)
        if temporal is None:
            out = self.engine.head_first(feature, projection_mat, self.image_wh, camera_mask)
        else:
            out = self.engine.head_temporal(feature, projection_mat, self.image_wh, temporal.cached_feature,
                                            temporal.cached_anchor, temporal.mask, temporal.time_interval,
                                            camera_mask)
        committed = bank.commit(timestamp, lidar2global, temporal, restart=temporal is None, **out)
        self.preprocess = pre
        det = committed.detections
        return Result(
            boxes=det.boxes_3d, scores=det.scores_3d, cls_scores=det.cls_scores, labels=det.labels_3d,
            track_ids=det.instance_ids, timestamp=timestamp, class_names=self.class_names,
            lidar2global=lidar2global, lidar2ego=lidar2ego,
            boxes_ego=None if lidar2ego is None else transform_boxes(det.boxes_3d, lidar2ego),
            boxes_global=transform_boxes(det.boxes_3d, lidar2global), first_frame=temporal is None,
        )
