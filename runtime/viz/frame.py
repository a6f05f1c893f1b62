"""What a viewer needs of one frame (ViewFrame), the names it publishes under (ChannelNames), and the
geometry every viewer shares: box labels and colours and the projected wireframes (quaternions: runtime.geometry).

Frames (tf ids, all overridable in ChannelNames):

    fixed_frame "map"  --ego2global-->  vehicle_frame "base_link"  --lidar2ego-->  model_frame "lidar"
                                        vehicle_frame              --lidar2ego @ cam2lidar-->  each camera

Boxes are in the model (lidar) frame, [N, 10] (x, y, z, w, l, h, yaw, vx, vy, vz) as runtime.boxes
lays them out; camera frames follow OpenCV (x right, y down, z forward), as the rig does.
"""

from __future__ import annotations

from collections.abc import Sequence
from contextlib import ExitStack
from dataclasses import dataclass, field
from decimal import ROUND_HALF_EVEN, Decimal
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from runtime.atomic import atomic_path
from runtime.boxes import Boxes3D
from runtime.draw import NEAR, box_colors, box_corners, clip_segments, project_box_edges
from runtime.geometry import rigid_inverse
from runtime.rig import Rig
from runtime.session import Result
from runtime.validate import check_rigid

JPEG_QUALITY = 90  # of the images encoded here (frames that come without their original JPEG bytes)
TF_PARTS = ("vehicle", "model", "cameras")  # fixed -> vehicle, vehicle -> model, vehicle -> each camera


def stamp_ns_of(seconds: float) -> int:
    """Integer nanoseconds of a float64 time in seconds, through its shortest decimal form (repr): a stamp
    that came from integer microseconds or nanoseconds and fits the float's precision comes back exactly
    (1533151603.54759 -> 1533151603547590000, not the float's ...547590017)."""
    return int((Decimal(repr(float(seconds))) * 1_000_000_000).to_integral_value(ROUND_HALF_EVEN))


@dataclass
class ViewFrame:
    """One frame as the viewers show it.

    stamp_ns:         the frame's header stamp, integer nanoseconds
    result:           runtime.Result: boxes [N, 10] in the model (lidar) frame, labels, scores, track_ids,
                      class_names, timings
    rig:              runtime.Rig: camera names, intrinsics, cam2lidar, source image sizes
    lidar2img:        [K, 4, 4] float64, model frame -> source-image pixels (u·d, v·d, d, 1) of this frame
    ego2global:       [4, 4] float64, vehicle -> fixed frame
    lidar2ego:        [4, 4] float64, model -> vehicle frame
    images:           K BGR uint8 [H, W, 3] (None: a missing camera)
    jpeg:             optional K original compressed images (bytes, or None where absent: encoded here)
    camera_stamps_ns: optional K stamps (int, or None: the frame's stamp) of the camera images
    keep:             optional [N] bool, the boxes to show (None: all of the result's)
    scene:            the scene (or recording) the frame belongs to; a change starts a new scene
    """

    stamp_ns: int
    result: Result
    rig: Rig
    lidar2img: np.ndarray
    ego2global: np.ndarray
    lidar2ego: np.ndarray
    images: Sequence[np.ndarray | None]
    jpeg: list[bytes | None] | None = None
    camera_stamps_ns: Sequence[int | None] | None = None
    keep: np.ndarray | None = None
    scene: str = ""
    _encoded: dict[int, bytes] = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self):
        if isinstance(self.stamp_ns, bool) or not isinstance(self.stamp_ns, (int, np.integer)) or self.stamp_ns < 0:
            raise ValueError(f"stamp_ns: expected an int >= 0 (nanoseconds), got {self.stamp_ns!r}")
        self.stamp_ns = int(self.stamp_ns)
        k = len(self.rig.cameras)
        self.lidar2img = np.asarray(self.lidar2img, dtype=np.float64)
        if self.lidar2img.shape != (k, 4, 4):
            raise ValueError(f"lidar2img: expected [{k}, 4, 4] (one per rig camera), got {list(self.lidar2img.shape)}")
        self.ego2global = check_rigid("ego2global", self.ego2global)
        self.lidar2ego = check_rigid("lidar2ego", self.lidar2ego)
        for name, value in (("images", self.images), ("jpeg", self.jpeg), ("camera_stamps_ns", self.camera_stamps_ns)):
            if value is not None and len(value) != k:
                raise ValueError(f"{name}: expected {k} entries (one per rig camera), got {len(value)}")
        for i, (img, cam) in enumerate(zip(self.images, self.rig.cameras)):
            if img is not None and tuple(img.shape[:2]) != tuple(cam.image_size):
                raise ValueError(
                    f"images[{i}]: expected {cam.image_size[0]}x{cam.image_size[1]} ({cam.name}.image_size), "
                    f"got {img.shape[0]}x{img.shape[1]}"
                )
        n = len(self.result)
        if self.keep is not None:
            self.keep = np.asarray(self.keep, dtype=bool).reshape(-1)
            if self.keep.shape != (n,):
                raise ValueError(f"keep: expected [{n}] bool (one per box), got {list(self.keep.shape)}")

    @classmethod
    def from_result(
        cls,
        result: Result,
        rig: Rig,
        images: Sequence[np.ndarray | None],
        stamp_ns: int | None = None,
        lidar2img: np.ndarray | None = None,
        **fields: Any,
    ) -> ViewFrame:
        """The ViewFrame of a Session step: poses from the result (lidar2ego: the result's, else the
        rig's), lidar2img the rig's source projection unless given, stamp_ns the result's timestamp
        unless given; other fields (jpeg, camera_stamps_ns, keep, scene) as keywords."""
        lidar2ego = result.lidar2ego if result.lidar2ego is not None else rig.lidar2ego
        return cls(
            stamp_ns=stamp_ns_of(result.timestamp) if stamp_ns is None else stamp_ns,
            result=result,
            rig=rig,
            lidar2img=rig.source_lidar2img() if lidar2img is None else lidar2img,
            ego2global=result.lidar2global @ rigid_inverse(lidar2ego),
            lidar2ego=lidar2ego,
            images=images,
            **fields,
        )

    @property
    def shown(self) -> np.ndarray:
        """[M] int64 indices of the boxes to show."""
        n = len(self.result)
        return np.arange(n) if self.keep is None else np.flatnonzero(self.keep)

    def camera_stamp_ns(self, k: int) -> int:
        """The stamp of camera k's image (the frame's when none is given)."""
        if self.camera_stamps_ns is None or self.camera_stamps_ns[k] is None:
            return self.stamp_ns
        return int(self.camera_stamps_ns[k])  # type: ignore[arg-type]

    def jpeg_of(self, k: int) -> bytes | None:
        """Camera k's image as JPEG bytes: the original ones when given, else encoded here (JPEG_QUALITY; all
        the frame's missing ones at once, in parallel) and kept for the other viewers; None for a missing camera."""
        if self.jpeg is not None and self.jpeg[k] is not None:
            return self.jpeg[k]
        if self.images[k] is None:
            return None
        if k not in self._encoded:
            todo = [
                i
                for i, im in enumerate(self.images)
                if im is not None and i not in self._encoded and (self.jpeg is None or self.jpeg[i] is None)
            ]
            for i, data in zip(todo, _encoder().map(_encode_jpeg, [self.images[i] for i in todo])):
                if data is None:
                    raise ValueError(f"images[{i}]: OpenCV could not encode it as JPEG")
                self._encoded[i] = data
        return self._encoded[k]

    def cam2ego(self, k: int) -> np.ndarray:
        """[4, 4] float64, camera k -> vehicle frame."""
        return self.lidar2ego @ self.rig.cameras[k].cam2lidar


_POOL: list = []  # the thread pool of the JPEG encoder, made on first use


def _encoder():
    """A thread pool for cv2.imencode (which releases the GIL): one worker per CPU, at most 8."""
    if not _POOL:
        import os
        from concurrent.futures import ThreadPoolExecutor

        _POOL.append(ThreadPoolExecutor(max_workers=max(1, min(8, os.cpu_count() or 1)), thread_name_prefix="jpeg"))
    return _POOL[0]


def _encode_jpeg(image: np.ndarray) -> bytes | None:
    import cv2

    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    return buf.tobytes() if ok else None


@dataclass
class ChannelNames:
    """The frame ids and topics the viewers publish under; every name can be overridden (for a bag, its own
    topics and tf frame ids, so the two files line up).

    Per-camera names are keyed by the rig's camera name; a camera not listed gets the default below. A
    topic set to None is not published (e.g. the images, when the original bag already carries them);
    tf_parts says which transforms go on tf_topic (see TF_PARTS).
    """

    fixed_frame: str = "map"
    vehicle_frame: str = "base_link"
    model_frame: str = "lidar"
    camera_frames: dict[str, str] = field(default_factory=dict)  # default: the camera name
    image_topics: dict[str, str | None] = field(default_factory=dict)  # default: /<camera>/image_rect_compressed
    calibration_topics: dict[str, str | None] = field(default_factory=dict)  # default: /<camera>/camera_info
    annotation_topics: dict[str, str | None] = field(default_factory=dict)  # default: /<camera>/annotations
    scene_topic: str | None = "/sparse4d/detections"
    tf_topic: str | None = "/tf"
    tf_parts: tuple[str, ...] = TF_PARTS

    def camera_frame(self, camera: str) -> str:
        return self.camera_frames.get(camera, camera)

    def image_topic(self, camera: str) -> str | None:
        return self.image_topics.get(camera, f"/{camera}/image_rect_compressed")

    def calibration_topic(self, camera: str) -> str | None:
        return self.calibration_topics.get(camera, f"/{camera}/camera_info")

    def annotation_topic(self, camera: str) -> str | None:
        return self.annotation_topics.get(camera, f"/{camera}/annotations")

    def check(self, cameras: Sequence[str]) -> None:
        """ValueError naming the field for a camera key that is not a rig camera, an unknown tf part, an
        empty name, or one topic used for two channels."""
        for name in ("camera_frames", "image_topics", "calibration_topics", "annotation_topics"):
            unknown = sorted(set(getattr(self, name)) - set(cameras))
            if unknown:
                raise ValueError(f"{name}: {unknown[0]!r} is not a camera of the rig (cameras: {list(cameras)})")
        bad = sorted(set(self.tf_parts) - set(TF_PARTS))
        if bad:
            raise ValueError(f"tf_parts: expected some of {list(TF_PARTS)}, got {bad[0]!r}")
        frames = [self.fixed_frame, self.vehicle_frame, self.model_frame, *(self.camera_frame(c) for c in cameras)]
        if any(not f for f in frames):
            raise ValueError(f"frame ids: expected non-empty names, got {frames}")
        topics = [self.scene_topic, self.tf_topic]
        for c in cameras:
            topics += [self.image_topic(c), self.calibration_topic(c), self.annotation_topic(c)]
        used = [t for t in topics if t is not None]
        dup = sorted({t for t in used if used.count(t) > 1})
        if dup or "" in used:
            raise ValueError(f"topics: expected distinct non-empty topics, got {dup[0] if dup else ''!r} twice")


# --- what every viewer draws ---------------------------------------------------------------------


class FileRecorder:
    """What the file recorders (McapRecorder, RerunRecorder) share: the file is written to a temporary
    beside `path` (_temporary), close() finishes it (the subclass's _finish) and renames it onto `path`,
    abort() (or an exception inside a `with`) stops it (_stop) and removes it, so nothing half-written
    is ever at `path`."""

    path: Path
    _stack: ExitStack
    _open: bool = False

    def _temporary(self, path) -> Path:
        """Begin the file: the temporary path to write, renamed onto `path` by close()."""
        self.path = Path(path)
        self._stack = ExitStack()
        self._open = True
        return self._stack.enter_context(atomic_path(self.path, keep_suffix=True))

    def _discard(self) -> None:
        """Remove the temporary (atomic_path removes it when its block ends in an exception)."""
        self._open = False
        self._stack.__exit__(RuntimeError, RuntimeError("discarded"), None)

    def _finish(self) -> None:
        raise NotImplementedError

    def _stop(self) -> None:
        raise NotImplementedError

    def close(self) -> None:
        """Finish the file and rename it onto `path`."""
        if not self._open:
            return
        self._open = False
        try:
            self._finish()
        except BaseException:
            self._discard()
            raise
        self._stack.close()

    def abort(self) -> None:
        """Stop recording and remove the temporary: nothing is left at `path`."""
        if not self._open:
            return
        try:
            self._stop()
        finally:
            self._discard()

    def __enter__(self) -> FileRecorder:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.abort() if exc_type is not None else self.close()


def box_label(class_name: str, track_id: int, score: float) -> str:
    """The text beside a box, e.g. ``car 12 0.83`` (no id part without a track)."""
    return f"{class_name} {int(track_id)} {score:.2f}" if track_id >= 0 else f"{class_name} {score:.2f}"


def rgb_colors(frame: ViewFrame, index: np.ndarray) -> np.ndarray:
    """[M, 3] float64 RGB in [0, 1] of the shown boxes `index`: by track id (runtime.draw colours;
    by class for boxes without a track)."""
    r = frame.result
    ids = np.asarray(r.track_ids)[index]
    by_track = box_colors(len(index), track_ids=ids)
    by_class = box_colors(len(index), labels=np.asarray(r.labels)[index])
    bgr = np.array([t if i >= 0 else c for t, c, i in zip(by_track, by_class, ids)], dtype=np.float64).reshape(-1, 3)
    return bgr[:, ::-1] / 255.0


@dataclass
class Wireframe:
    """One box's projected edges on one camera: segments [S, 2, 2] float64 pixels (start, end), clipped to the image."""

    box: int  # index into the result's boxes
    segments: np.ndarray


def wireframes(frame: ViewFrame, index: np.ndarray, corners: np.ndarray | None = None) -> list[list[Wireframe]]:
    """Per camera, the projected wireframes (runtime.draw edges, clipped at its near plane and to the
    image) of the shown boxes `index`, through the frame's lidar2img; boxes with no edge in a camera's
    image are left out of its list. corners: [M, 8, 3] of those boxes when already computed (box_corners)."""
    k = len(frame.rig.cameras)
    out: list[list[Wireframe]] = [[] for _ in range(k)]
    if not len(index):
        return out
    if corners is None:
        corners = box_corners(Boxes3D(np.asarray(frame.result.boxes)[index]).array)
    # Only the (camera, box) pairs with a corner in front of the camera: each box is before one or two.
    depth = corners @ frame.lidar2img[:, 2, :3].T + frame.lidar2img[:, 2, 3]  # [M, 8, K]
    cams, boxes = np.nonzero((depth > NEAR).any(axis=1).T)
    sizes = np.array([c.image_size for c in frame.rig.cameras], dtype=np.float64)[cams]  # [P, 2] (H, W)
    start, end, visible = project_box_edges(corners[boxes], frame.lidar2img[cams])  # [P, E, ...]
    start, end, inside = clip_segments(start, end, sizes[:, 1:], sizes[:, :1])
    visible &= inside
    segments = np.stack([start, end], axis=2)  # [P, E, 2, 2]
    for c, j, vis, seg in zip(cams.tolist(), boxes.tolist(), visible, segments):
        if vis.any():
            out[c].append(Wireframe(int(index[j]), seg[vis]))
    return out


def footprints(boxes: np.ndarray) -> np.ndarray:
    """[N, 5, 2] closed bird's-eye footprints (x, y) of boxes [N, 10] (corners 0-3 and back to 0)."""
    corners = box_corners(boxes)[:, [0, 1, 2, 3, 0], :2]
    return corners.reshape(-1, 5, 2)
