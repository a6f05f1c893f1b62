"""rerun output: a .rrd recording through rerun-sdk (imported here, inside the functions: the viz extra).

Entities (F, V, M: ChannelNames' fixed, vehicle and model frame ids; CAM: each camera's frame id):

    F                        ViewCoordinates RIGHT_HAND_Z_UP (static); the class AnnotationContext is at /
    F/V                      Transform3D ego2global (the ego pose)
    F/V/M                    Transform3D lidar2ego
    F/V/M/boxes              Boxes3D: centres, half sizes, yaw, colour by track id, labels "car 12 0.83",
                             class_ids (the model's classes), and AnyValues track_id and score per box
    F/V/M/CAM                Transform3D cam2lidar
    F/V/M/CAM/image          Pinhole (intrinsics, source size, OpenCV RDF axes) + EncodedImage (JPEG; cleared
                             for a missing camera). The rig's transforms and Pinholes are logged when they change
    bev/boxes, bev/ego       a 2D bird's-eye view: box footprints (x, -y: lidar forward up) and the ego (static)
    metrics/fps              frames per second between successive frames (wall time, from the 2nd frame)
    metrics/latency_ms       Session.step (ms); metrics/stage_ms: one series per Result.timings stage (ms)
    metrics/detections       boxes shown in the frame
    scene                    a TextLog naming the scene where one starts

Timelines: `frame` (a sequence over the whole recording) and `stamp` (the frame's header stamp, ns).
"""

from __future__ import annotations

import time

import numpy as np

from runtime.boxes import BOX_CENTER, BOX_DIM, BOX_SIZE, BOX_YAW
from runtime.geometry import rotation_to_quaternion, wxyz_to_xyzw, yaw_quaternion
from runtime.protocols import StrPath
from runtime.viz.frame import (
    ChannelNames,
    FileRecorder,
    ViewFrame,
    box_label,
    footprints,
    rgb_colors,
)

APPLICATION_ID = "sparse4d-edge"


def _part(name: str) -> str:
    import rerun as rr

    return rr.escape_entity_path_part(name)


class RerunRecorder(FileRecorder):
    """The frames as a rerun .rrd file (see the module docstring), written whole or not at all
    (runtime.viz.frame.FileRecorder)."""

    def __init__(self, path: StrPath, names: ChannelNames | None = None, application_id: str = APPLICATION_ID) -> None:
        import rerun as rr

        self.frames = 0
        self._names = names or ChannelNames()
        tmp = self._temporary(path)
        try:
            self.rec = rr.RecordingStream(application_id)
            self.rec.save(tmp)
            ego = np.array([[0.0, 2.0], [-0.9, -1.5], [0.9, -1.5], [0.0, 2.0]]) * np.array([1.0, -1.0])
            self.rec.log("bev/ego", rr.LineStrips2D([ego], colors=[[200, 200, 200]]), static=True)
        except BaseException:
            self._discard()
            raise
        self._classes: tuple[str, ...] | None = None
        self._stages: tuple[str, ...] | None = None
        self._rig: tuple | None = None  # what _log_rig logged last
        self._scene: str | None = None
        self._last: float | None = None

    def add(self, frame: ViewFrame) -> None:
        import rerun as rr

        if not self._open:
            raise ValueError(f"{self.path}: the rerun recorder is closed")
        rec, r = self.rec, frame.result
        now = time.perf_counter()
        if not self.frames:  # the entity paths come from the names, fixed from the first frame on
            self.root = _part(self.names.fixed_frame)
            self.vehicle = f"{self.root}/{_part(self.names.vehicle_frame)}"
            self.model = f"{self.vehicle}/{_part(self.names.model_frame)}"
            rec.log(self.root, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.set_time("frame", sequence=self.frames)
        rec.set_time("stamp", timestamp=np.datetime64(frame.stamp_ns, "ns"))
        if self._classes != tuple(r.class_names):
            self._classes = tuple(r.class_names)
            rec.log("/", rr.AnnotationContext(list(enumerate(self._classes))), static=True)
        if self._scene != frame.scene:
            self._scene = frame.scene
            rec.log("scene", rr.TextLog(f"scene {frame.scene}" if frame.scene else "scene start"))

        rec.log(self.vehicle, _transform(rr, frame.ego2global))
        self._log_rig(frame)
        index = frame.shown
        boxes = np.asarray(r.boxes, dtype=np.float64)[index].reshape(-1, BOX_DIM)
        track_ids = np.asarray(r.track_ids, dtype=np.int64)[index]
        labels_i = np.asarray(r.labels, dtype=np.int64)[index]
        scores = np.asarray(r.scores, dtype=np.float64)[index]
        colors = np.round(rgb_colors(frame, index) * 255).astype(np.uint8).reshape(-1, 3)
        labels = [box_label(r.class_names[c], t, s) for c, t, s in zip(labels_i, track_ids, scores)]
        rec.log(
            f"{self.model}/boxes",
            rr.Boxes3D(
                centers=boxes[:, BOX_CENTER],
                half_sizes=boxes[:, BOX_SIZE] / 2,
                quaternions=wxyz_to_xyzw(yaw_quaternion(boxes[:, BOX_YAW])),
                colors=colors,
                labels=labels,
                class_ids=labels_i,
            ),
            rr.AnyValues(track_id=track_ids, score=scores),
        )
        for k, cam in enumerate(frame.rig.cameras):
            data = frame.jpeg_of(k)
            image = (
                rr.EncodedImage.cleared() if data is None else rr.EncodedImage(contents=data, media_type="image/jpeg")
            )
            rec.log(f"{self._camera_path(cam.name)}/image", image)  # a missing camera clears the last image
        flip = np.array([1.0, -1.0])
        rec.log(
            "bev/boxes",
            rr.LineStrips2D(footprints(boxes) * flip, colors=colors, labels=labels, class_ids=labels_i),
        )
        if self._last is not None and now > self._last:
            rec.log("metrics/fps", rr.Scalars(1.0 / (now - self._last)))
        self._last = now
        if "step" in r.timings:
            rec.log("metrics/latency_ms", rr.Scalars(1000.0 * r.timings["step"]))
        stages = tuple(r.timings)
        if stages:
            if stages != self._stages:
                self._stages = stages
                rec.log("metrics/stage_ms", rr.SeriesLines(names=list(stages)), static=True)
            rec.log("metrics/stage_ms", rr.Scalars([1000.0 * r.timings[k] for k in stages]))
        rec.log("metrics/detections", rr.Scalars(float(len(index))))
        self.frames += 1

    @property
    def names(self) -> ChannelNames:
        """The frame ids the entity paths are named after; may be replaced until the first frame."""
        return self._names

    @names.setter
    def names(self, value: ChannelNames) -> None:
        if self.frames:
            raise ValueError("names: the entity paths are fixed once a frame is recorded")
        self._names = value

    def _camera_path(self, camera: str) -> str:
        return f"{self.model}/{_part(self.names.camera_frame(camera))}"

    def _log_rig(self, frame: ViewFrame) -> None:
        """lidar2ego, each camera's cam2lidar and Pinhole: logged again only when they change (latest-at
        keeps them for the frames after)."""
        import rerun as rr

        key = (
            frame.lidar2ego.tobytes(),
            tuple(
                (c.name, c.cam2lidar.tobytes(), c.intrinsics.tobytes(), tuple(c.image_size)) for c in frame.rig.cameras
            ),
        )
        if key == self._rig:
            return
        self._rig = key
        self.rec.log(self.model, _transform(rr, frame.lidar2ego))
        for cam in frame.rig.cameras:
            path = self._camera_path(cam.name)
            self.rec.log(path, _transform(rr, cam.cam2lidar))
            h, w = cam.image_size
            self.rec.log(
                f"{path}/image",
                rr.Pinhole(image_from_camera=cam.intrinsics, resolution=[w, h], camera_xyz=rr.ViewCoordinates.RDF),
            )

    def _finish(self) -> None:
        self.rec.flush()
        self.rec.disconnect()

    def _stop(self) -> None:
        self.rec.disconnect()


def _transform(rr, m: np.ndarray):
    """rr.Transform3D of a rigid [4, 4] (child -> parent)."""
    return rr.Transform3D(
        translation=m[:3, 3], quaternion=rr.Quaternion(xyzw=wxyz_to_xyzw(rotation_to_quaternion(m[:3, :3])))
    )
