"""runtime.Session: one per camera rig. Preprocessing, the instance bank, the head graphs,
Algorithm 1 and decoding, frame after frame.

    session = Session(engine, rig=rig)                 # or Session(engine) with per-frame lidar2img;
                                                       # a rig without input_size takes the engine's
    result = session.step(Frame(images, timestamp=t, lidar2global=pose))

`engine` is any `runtime.protocols.InferenceEngine`: a `runtime.Engine` (ONNX Runtime) or an
`export.TorchEngine`; both offer `encode`, `head_first` and `head_temporal` on numpy arrays.

Faults, and what the Session does:
- a missing camera (its image is None): the camera's samples are masked out of the
  deformable aggregation (its weights are zeroed), the frame still runs;
- a gap beyond max_time_interval: "official" keeps the official behaviour (the cache is
  not inserted, ids restart, temp_gnn still attends to the stale cache, docs/model.md#stale-attention-after-a-gap);
  "paper" resets the bank, so tracks restart cleanly from a first frame;
- a timestamp that goes backwards or repeats: the bank is reset;
  each reset is reported by the frame's Result.reset (RESET_BACKWARDS, RESET_GAP), not by a warning;
- NaN/Inf, wrong shapes or dtypes, a non-rigid pose: ValueError naming the field.
A rejected frame leaves the Session's state (`state_dict()`) exactly as it was.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from time import perf_counter
from typing import Any

import numpy as np

from .atomic import atomic_path
from .boxes import Boxes3D
from .decode import Detections
from .errors import InputError, MissingFile
from .geometry import rigid_inverse
from .instance_bank import BankFrame, InstanceBank, InstanceBankConfig
from .npzio import read_npz
from .preprocess import Preprocessor
from .protocols import InferenceEngine, StrPath
from .rig import Rig
from .validate import as_array, check_lidar2img, check_pose

STATE_FORMAT = "sparse4d-edge-session"
STATE_VERSION = 1


@dataclass
class Frame:
    """One synchronised capture of the rig.

    - images:       K uint8 BGR arrays [H, W, 3], one per camera (None for a missing camera)
    - lidar2img:    [K, 4, 4] float64, lidar -> pixels of *these* images; optional with a rig
    - timestamp:    float64 seconds
    - lidar2global: [4, 4] float64 (or give ego2global and let the rig's lidar2ego complete it)
    - ego2global:   [4, 4] float64, optional alternative to lidar2global
    """

    images: Sequence[np.ndarray | None]
    lidar2img: np.ndarray | None = None
    timestamp: float | None = None
    lidar2global: np.ndarray | None = None
    ego2global: np.ndarray | None = None


RESET_BACKWARDS = "backwards"  # Result.reset: the timestamp does not follow the previous frame's
RESET_GAP = "gap"  # Result.reset: "paper" tracking, |dt| > max_time_interval


@dataclass
class Result:
    """The Session's output for one frame: its detections, sorted by score (descending), and poses.

    - detections:   the frame's runtime.decode.Detections (lidar frame), what the submission writers
                    take; its boxes [N, 10], scores, cls_scores (official mode: the official
                    misaligned order), labels (indices into class_names) and track_ids (-1: no
                    track) are read through the Result too (``result.boxes``, ...)
    - timestamp:    float64 seconds; class_names: the model's classes; first_frame: ran the first-frame head
    - boxes_ego:    [N, 10] float64 in the ego frame (None when lidar2ego is unknown)
    - boxes_global: [N, 10] float64 in the global frame
    - lidar2global, lidar2ego: [4, 4] float64 poses of this frame (lidar2ego may be None)
    - timings:      seconds spent in each stage of this step: "preprocess", "encoder", "head_first" or
                    "head_temporal", "host" (instance bank and decoding) and "step" (all of Session.step)
    - reset:        why the bank was reset before this frame, although it held a cache: RESET_BACKWARDS
                    (the timestamp does not follow the previous frame's) or RESET_GAP ("paper" tracking,
                    |dt| > max_time_interval); None otherwise (the first frame of a Session is no reset)
    """

    detections: Detections
    timestamp: float
    class_names: tuple[str, ...]
    lidar2global: np.ndarray
    lidar2ego: np.ndarray | None
    boxes_ego: np.ndarray | None
    boxes_global: np.ndarray
    first_frame: bool
    timings: dict[str, float] = field(default_factory=dict)
    reset: str | None = None

    @property
    def boxes(self) -> np.ndarray:
        """[N, 10] float32, lidar frame (runtime.boxes layout)."""
        return self.detections.boxes

    @property
    def scores(self) -> np.ndarray:
        """[N] float32, sigmoid(max_c cls) * sigmoid(centerness)."""
        return self.detections.scores

    @property
    def cls_scores(self) -> np.ndarray:
        """[N] float32, sigmoid(max_c cls)."""
        return self.detections.cls_scores

    @property
    def labels(self) -> np.ndarray:
        """[N] int64, indices into class_names."""
        return self.detections.labels

    @property
    def track_ids(self) -> np.ndarray:
        """[N] int64 (-1: no track)."""
        return self.detections.track_ids

    def __len__(self) -> int:
        return len(self.detections)

    @property
    def names(self) -> list[str]:
        return [self.class_names[i] for i in self.labels]


def _bank_config(engine: InferenceEngine, bank: InstanceBankConfig) -> InstanceBankConfig:
    """`bank` with the engine's sizes; InputError naming ``bank.FIELD`` for a size set to another value."""
    if not isinstance(bank, InstanceBankConfig):
        raise TypeError(f"bank: expected a runtime.InstanceBankConfig, got {type(bank).__name__}")
    sizes = {
        "num_anchor": int(engine.num_anchor),
        "num_temp_instances": int(engine.num_temp_instances),
        "embed_dims": int(getattr(engine, "embed_dims", InstanceBankConfig.embed_dims)),
    }
    for name, value in sizes.items():
        given = getattr(bank, name)
        if given != value and given != getattr(InstanceBankConfig, name):
            raise InputError(f"bank.{name}", f"expected the engine's {value} (or the default), got {given}")
    return replace(
        bank,
        num_anchor=sizes["num_anchor"],
        num_temp_instances=sizes["num_temp_instances"],
        embed_dims=sizes["embed_dims"],
        num_output=min(bank.num_output, sizes["num_anchor"]),
    )


class Session:
    """Runs Sparse4Dv3 on one camera rig, keeping its temporal instance bank.

    The bank's tracking policy is ``bank.tracking``: "paper" (Algorithm 1, the default) or "official" (the
    released code's ids and its 300 outputs), e.g. ``Session(engine, rig, bank=InstanceBankConfig(tracking="official"))``.
    A Session is not shared between threads; several Sessions may share one engine and be stepped from different
    threads.

    Args:
        engine: the graphs (runtime.Engine, export.TorchEngine or any runtime.InferenceEngine).
        rig: the camera rig (a rig without input_size takes the engine's); None: every Frame carries its own
            lidar2img.
        bank: the instance bank's policy and constants (tracking, tracking_threshold, confidence_decay,
            max_time_interval, ...); None: InstanceBankConfig()'s. Its sizes are the engine's: num_anchor,
            num_temp_instances and embed_dims left at their defaults take the engine's, and num_output is capped
            at the engine's num_anchor.

    Raises:
        TypeError: `rig` is not a runtime.Rig or `bank` not a runtime.InstanceBankConfig.
        runtime.InputError: a size of `bank` set to another value than the engine's (``bank.num_anchor``, ...).
        ValueError: a rig whose camera count or input size is not the engine's.
    """

    def __init__(
        self,
        engine: InferenceEngine,
        rig: Rig | None = None,
        bank: InstanceBankConfig | None = None,
    ) -> None:
        self.engine = engine
        self.num_cams = int(engine.num_cams)
        self.input_size: tuple[int, int] = (int(engine.image_size[0]), int(engine.image_size[1]))
        self.class_names = tuple(engine.class_names)
        self.bank = InstanceBank(_bank_config(engine, InstanceBankConfig() if bank is None else bank))
        h, w = self.input_size
        self.image_wh = np.tile(np.array([[[w, h]]], dtype=np.float32), (1, self.num_cams, 1))
        if rig is not None:
            if not isinstance(rig, Rig):
                raise TypeError(f"rig: expected a runtime.Rig, got {type(rig).__name__}")
            if rig.input_size is None:  # the rig leaves the network input to the engine (its manifest's)
                rig = rig.with_input_size(self.input_size)
            if len(rig.cameras) != self.num_cams:
                raise ValueError(
                    f"rig.cameras: expected {self.num_cams} cameras (the engine's), got {len(rig.cameras)}"
                )
            if rig.require_input_size() != self.input_size:
                raise ValueError(
                    f"rig.input_size: expected {self.input_size} (the engine's), got {rig.require_input_size()}"
                )
            self.preprocess = rig.preprocessor()
            self.lidar2img: np.ndarray | None = rig.lidar2img()  # [K, 4, 4] float64 for the network input
        else:
            self.preprocess = Preprocessor(self.num_cams, self.input_size)
            self.lidar2img = None
        self.rig = rig  # with the engine's input size when the rig gave none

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

    def _state_keys(self) -> dict[str, tuple[tuple[int, ...], str]]:
        """Every key of state_dict() -> (shape, dtype kind); the bank's keys are checked by the bank."""
        keys: dict[str, tuple[tuple[int, ...], str]] = {
            "format": ((), "U"),
            "version": ((), "i"),
            "tracking": ((), "U"),
        }
        keys.update({f"bank.{k}": (shape, dtype.kind) for k, (shape, dtype) in self.bank._state_shapes().items()})
        return keys

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore `state_dict()`; runtime.InputError naming the key (e.g. ``bank.cached_feature``)
        for a missing or unknown key or any value that fails the checks (see InstanceBank.load_state_dict).
        A refused state leaves the Session as it was."""
        if not isinstance(state, Mapping):
            raise InputError(None, f"expected a mapping of arrays (Session.state_dict()), got {type(state).__name__}")
        expected = self._state_keys()
        unknown = sorted(str(k) for k in state if k not in expected)
        missing = sorted(k for k in expected if k not in state)
        if unknown or missing:
            raise InputError(
                (unknown or missing)[0],
                f"expected exactly the keys of Session.state_dict(), missing {missing}, unknown {unknown}",
            )
        for key, want in (("format", STATE_FORMAT), ("version", STATE_VERSION), ("tracking", self.tracking)):
            a = as_array(key, state[key])
            kind = "U" if isinstance(want, str) else "i"
            if a.shape != () or a.dtype.kind != kind or a.item() != want:
                got = repr(a.item()) if a.shape == () and a.dtype.kind in "UiufbS" else f"shape {a.shape} {a.dtype}"
                raise InputError(key, f"expected {want!r}, got {got}")
        try:
            self.bank.load_state_dict({k[5:]: v for k, v in state.items() if k.startswith("bank.")})
        except InputError as exc:
            raise exc.within("bank") from None

    def save(self, path: StrPath) -> None:
        """Write `state_dict()` to the .npz file `path` (exactly that name), atomically (tmp + rename)."""
        state: dict[str, Any] = self.state_dict()
        with atomic_path(path) as tmp, open(tmp, "wb") as f:
            np.savez(f, **state)

    def load(self, path: StrPath) -> None:
        """Restore the state written by `save(path)`.

        runtime.InputError naming the file and the key for any content that is not such a
        state (a damaged or foreign archive, an .npy, wrong arrays); FileNotFoundError when
        there is no file. A refused file leaves the Session as it was.
        """
        path = Path(path)
        if not path.exists():
            raise MissingFile(f"{path}: no such file")
        limits = {k: 4096 + int(np.prod(shape)) * 8 for k, (shape, _) in self._state_keys().items()}
        state = read_npz(path, limits)
        try:
            self.load_state_dict(state)
        except InputError as exc:
            raise exc.within(file=path) from None

    # -- one frame ---------------------------------------------------------------------------

    def _at_bank(self, frame: Frame) -> tuple[BankFrame, np.ndarray | None]:
        """The frame at the instance bank (InstanceBank.frame: the timestamp and lidar2global [4, 4]
        validated there, once) and its lidar2ego [4, 4] (or None); ego2global is validated here."""
        rig_l2e = self.rig.lidar2ego if self.rig is not None else None
        ego2global = None if frame.ego2global is None else check_pose("ego2global", frame.ego2global)
        if frame.lidar2global is not None:
            at = self.bank.frame(frame.timestamp, frame.lidar2global)
            if ego2global is not None and rig_l2e is None:
                return at, rigid_inverse(ego2global) @ at.lidar2global
            return at, rig_l2e
        if ego2global is not None:
            if rig_l2e is None:
                raise ValueError("ego2global: needs a rig (for lidar2ego); give lidar2global instead")
            return self.bank.frame(frame.timestamp, ego2global @ rig_l2e), rig_l2e
        raise ValueError("lidar2global: expected [4, 4] float64 (or ego2global with a rig), got None")

    def _projection(self, frame: Frame, images: list[np.ndarray | None]) -> tuple[np.ndarray, Preprocessor]:
        """projection_mat [1, K, 4, 4] float32 for the network input (docs/model.md#the-projection-matrix), and the
        preprocessor for these images (a new one when images of a rig-less Session change size)."""
        pre = self.preprocess
        if frame.lidar2img is None:
            if self.lidar2img is None:
                raise ValueError(
                    f"lidar2img: expected [{self.num_cams}, 4, 4] float64 (the Session has no rig), got None"
                )
            return self.lidar2img.astype(np.float32)[None], pre
        l2i = check_lidar2img(frame.lidar2img, self.num_cams)
        if self.rig is None:
            sizes = [
                tuple(im.shape[:2]) if isinstance(im, np.ndarray) and im.ndim == 3 else pre.source_sizes[i]
                for i, im in enumerate(images)
            ]
            if sizes != pre.source_sizes:
                pre = Preprocessor(self.num_cams, self.input_size, sizes)
        return (pre.augmentation_matrices() @ l2i).astype(np.float32)[None], pre

    def step(self, frame: Frame) -> Result:
        """Run one frame: preprocess, encode, the first-frame or temporal head, the bank's commit and decoding.

        Nothing in the Session changes unless the frame succeeds. A timestamp that does not follow the previous
        frame's resets the bank; in "paper" tracking so does a gap past max_time_interval (Result.reset says which).

        Args:
            frame: the rig's images, timestamp and pose (lidar2global, or ego2global with the rig's lidar2ego).

        Returns:
            The frame's detections sorted by score, their track ids and poses, and per-stage timings.

        Raises:
            TypeError: `frame` is not a runtime.Frame.
            ValueError: a field of the frame is refused (wrong count, shape or dtype, NaN/Inf, a non-rigid pose),
                naming the field.
        """
        started = perf_counter()
        if not isinstance(frame, Frame):
            raise TypeError(f"frame: expected runtime.Frame, got {type(frame).__name__}")
        if not isinstance(frame.images, (list, tuple)):
            raise ValueError(
                f"images: expected a list of {self.num_cams} uint8 BGR arrays, got {type(frame.images).__name__}"
            )
        images = list(frame.images)
        if len(images) != self.num_cams:
            raise ValueError(f"images: expected {self.num_cams} images (one per camera), got {len(images)}")
        if all(im is None for im in images):
            raise ValueError(f"images: every one of the {self.num_cams} cameras is missing (None)")
        bank = self.bank
        clock = perf_counter()
        at, lidar2ego = self._at_bank(frame)  # the timestamp and poses, validated once
        host = perf_counter() - clock
        timestamp, lidar2global, temporal = at.timestamp, at.lidar2global, at.temporal
        projection_mat, pre = self._projection(frame, images)
        clock = perf_counter()
        img = pre(images)  # validates every image first
        timings = {"preprocess": perf_counter() - clock}
        camera_mask = pre.camera_valid.astype(np.float32)[None]  # [1, K]

        reset = None
        if temporal is not None:
            if bank.timestamp is not None and timestamp <= bank.timestamp:
                reset, temporal = RESET_BACKWARDS, None
            elif self.tracking == "paper" and not bool(temporal.mask[0]):
                reset, temporal = RESET_GAP, None  # gap > max_time_interval: restart tracks
        clock = perf_counter()
        feature = self.engine.encode(img)
        timings["encoder"] = perf_counter() - clock
        clock = perf_counter()
        if temporal is None:
            out = self.engine.head_first(feature, projection_mat, self.image_wh, camera_mask)
        else:
            out = self.engine.head_temporal(
                feature,
                projection_mat,
                self.image_wh,
                temporal.cached_feature,
                temporal.cached_anchor,
                temporal.mask,
                temporal.time_interval,
                camera_mask,
            )
        timings["head_first" if temporal is None else "head_temporal"] = perf_counter() - clock
        clock = perf_counter()
        committed = bank.commit_frame(at, temporal, restart=temporal is None, **out)
        timings["host"] = host + perf_counter() - clock
        self.preprocess = pre
        det = committed.detections
        boxes = Boxes3D(det.boxes)
        return Result(
            detections=det,
            timestamp=timestamp,
            class_names=self.class_names,
            lidar2global=lidar2global,
            lidar2ego=lidar2ego,
            boxes_ego=None if lidar2ego is None else boxes.transform(lidar2ego).array,
            boxes_global=boxes.transform(lidar2global).array,
            first_frame=temporal is None,
            timings={**timings, "step": perf_counter() - started},
            reset=reset,
        )
