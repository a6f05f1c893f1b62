"""Foxglove output through foxglove-sdk's own schemas (protobuf): an MCAP file, or a live WebSocket server.

Channels (names from ChannelNames; every message on the frame's stamps, log time = header stamp):

    scene_topic        foxglove.SceneUpdate       one entity per box in the model frame: a CubePrimitive
                                                  coloured by track id, a TextPrimitive "car 12 0.83", a
                                                  heading line; metadata class / track_id / score. Each
                                                  update first deletes every earlier entity.
    tf_topic           foxglove.FrameTransforms   fixed -> vehicle (ego2global), vehicle -> model (lidar2ego),
                                                  vehicle -> each camera (lidar2ego @ cam2lidar)
    image topic        foxglove.CompressedImage   per camera, JPEG (the original bytes when the frame has them)
    calibration topic  foxglove.CameraCalibration per camera: K, P = [K | 0], no distortion, source size
    annotation topic   foxglove.ImageAnnotations  per camera: each box's projected wireframe (a LINE_LIST)
                                                  and its label

foxglove-sdk is imported here, inside the functions (the viz extra).
"""

from __future__ import annotations

from types import TracebackType
from typing import Any

import numpy as np

from runtime.boxes import BOX_CENTER, BOX_DIM, BOX_SIZE, BOX_W, BOX_X, BOX_Y, BOX_YAW
from runtime.geometry import rotation_to_quaternion, wxyz_to_xyzw, yaw_quaternion
from runtime.protocols import StrPath
from runtime.viz.frame import (
    ChannelNames,
    FileRecorder,
    ViewFrame,
    box_label,
    rgb_colors,
    wireframes,
)

BOX_ALPHA = 0.35  # cube fill opacity
LABEL_PX = 14.0  # label font size (pixels, scale invariant)
LINE_PX = 2.0  # wireframe thickness on the images (pixels)


class FoxgloveLog:
    """Builds a ViewFrame's Foxglove messages and logs them on the channels of one foxglove.Context.

    Channels are made on first use (the cameras come with the first frame); a channel that no sink
    listens to (a WebSocket server without a subscriber) costs nothing: its messages are not built.
    """

    def __init__(self, names: ChannelNames | None, context: Any) -> None:
        self.names = names or ChannelNames()
        self.context = context
        self._channels: dict[str, Any] = {}
        self._checked: tuple[str, ...] | None = None

    def _channel(self, topic: str | None, kind: str):
        """The channel of `topic` (a foxglove.channels.<kind>Channel), or None when the topic is off or no
        sink listens."""
        if topic is None:
            return None
        ch = self._channels.get(topic)
        if ch is None:
            import foxglove.channels as fc

            ch = getattr(fc, f"{kind}Channel")(topic, context=self.context)
            self._channels[topic] = ch
        return ch if ch.has_sinks() else None

    def log(self, frame: ViewFrame) -> None:
        import foxglove.messages as fm

        cameras = tuple(frame.rig.names)
        if self._checked != cameras:
            self.names.check(cameras)
            self._checked = cameras
        n = self.names
        t = frame.stamp_ns
        stamp = _timestamp(t)
        if (tf := self._channel(n.tf_topic, "FrameTransforms")) is not None:
            tf.log(fm.FrameTransforms(transforms=self._transforms(frame, stamp)), log_time=t)
        index = frame.shown
        labels = _labels(frame, index)
        colors = rgb_colors(frame, index)
        drawn: list | None = None  # the wireframes per camera, made when a camera's annotations are wanted
        if (scene := self._channel(n.scene_topic, "SceneUpdate")) is not None:
            scene.log(self._scene_update(frame, stamp, index, labels, colors), log_time=t)
        for k, cam in enumerate(frame.rig.cameras):
            tk = frame.camera_stamp_ns(k)
            stamp_k = _timestamp(tk)
            frame_id = n.camera_frame(cam.name)
            if (calib := self._channel(n.calibration_topic(cam.name), "CameraCalibration")) is not None:
                calib.log(_calibration(fm, cam, frame_id, stamp_k), log_time=tk)
            image = self._channel(n.image_topic(cam.name), "CompressedImage")
            data = frame.jpeg_of(k) if image is not None else None
            if image is not None and data is not None:
                image.log(
                    fm.CompressedImage(timestamp=stamp_k, frame_id=frame_id, data=data, format="jpeg"), log_time=tk
                )
            notes = self._channel(n.annotation_topic(cam.name), "ImageAnnotations")
            if notes is not None and frame.images[k] is not None:
                drawn = wireframes(frame, index) if drawn is None else drawn
                notes.log(_annotations(drawn[k], stamp_k, index, labels, colors), log_time=tk)

    def _transforms(self, frame: ViewFrame, stamp) -> list:
        import foxglove.messages as fm

        n = self.names
        links = []
        if "vehicle" in n.tf_parts:
            links.append((n.fixed_frame, n.vehicle_frame, frame.ego2global))
        if "model" in n.tf_parts:
            links.append((n.vehicle_frame, n.model_frame, frame.lidar2ego))
        if "cameras" in n.tf_parts:
            links += [
                (n.vehicle_frame, n.camera_frame(c.name), frame.cam2ego(k)) for k, c in enumerate(frame.rig.cameras)
            ]
        out = []
        for parent, child, m in links:
            x, y, z, w = wxyz_to_xyzw(rotation_to_quaternion(m[:3, :3]))
            out.append(
                fm.FrameTransform(
                    timestamp=stamp,
                    parent_frame_id=parent,
                    child_frame_id=child,
                    translation=fm.Vector3(x=float(m[0, 3]), y=float(m[1, 3]), z=float(m[2, 3])),
                    rotation=fm.Quaternion(x=float(x), y=float(y), z=float(z), w=float(w)),
                )
            )
        return out

    def _scene_update(self, frame: ViewFrame, stamp, index, labels, colors):
        import foxglove.messages as fm

        r = frame.result
        boxes = np.asarray(r.boxes, dtype=np.float64)[index].reshape(-1, BOX_DIM)
        yaw = boxes[:, BOX_YAW]
        quats = wxyz_to_xyzw(yaw_quaternion(yaw))[:, 2:].tolist()
        along = boxes[:, BOX_W : BOX_W + 1]  # the extent along the heading
        fronts = (boxes[:, BOX_X : BOX_Y + 1] + 0.5 * along * np.stack([np.cos(yaw), np.sin(yaw)], axis=1)).tolist()
        track_ids = np.asarray(r.track_ids)[index].tolist()
        classes = [r.class_names[c] for c in np.asarray(r.labels)[index].tolist()]
        scores = np.asarray(r.scores)[index].tolist()
        entities = []
        seen: set[str] = set()
        for j, (box, (qz, qw), front, tid, rgb) in enumerate(
            zip(boxes.tolist(), quats, fronts, track_ids, colors.tolist())
        ):
            entity_id = f"track-{tid}" if tid >= 0 else f"box-{int(index[j])}"
            if entity_id in seen:
                entity_id += f"-{int(index[j])}"
            seen.add(entity_id)
            (x, y, z), (length, width, height) = box[BOX_CENTER], box[BOX_SIZE]
            fill = fm.Color(r=rgb[0], g=rgb[1], b=rgb[2], a=BOX_ALPHA)
            solid = fm.Color(r=rgb[0], g=rgb[1], b=rgb[2], a=1.0)
            entities.append(
                fm.SceneEntity(
                    timestamp=stamp,
                    frame_id=self.names.model_frame,
                    id=entity_id,
                    metadata=[
                        fm.KeyValuePair(key="class", value=classes[j]),
                        fm.KeyValuePair(key="track_id", value=str(tid)),
                        fm.KeyValuePair(key="score", value=f"{scores[j]:.4f}"),
                    ],
                    cubes=[
                        fm.CubePrimitive(
                            pose=fm.Pose(
                                position=fm.Vector3(x=x, y=y, z=z), orientation=fm.Quaternion(x=0.0, y=0.0, z=qz, w=qw)
                            ),
                            size=fm.Vector3(x=length, y=width, z=height),
                            color=fill,
                        )
                    ],
                    lines=[
                        fm.LinePrimitive(
                            type=fm.LinePrimitiveLineType.LineStrip,
                            thickness=LINE_PX,
                            scale_invariant=True,
                            points=[fm.Point3(x=x, y=y, z=z), fm.Point3(x=front[0], y=front[1], z=z)],
                            color=solid,
                        )
                    ],
                    texts=[
                        fm.TextPrimitive(
                            pose=fm.Pose(position=fm.Vector3(x=x, y=y, z=z + 0.5 * height + 0.3)),
                            billboard=True,
                            font_size=LABEL_PX,
                            scale_invariant=True,
                            color=solid,
                            text=labels[j],
                        )
                    ],
                )
            )
        deletion = fm.SceneEntityDeletion(timestamp=stamp, type=fm.SceneEntityDeletionType.All)
        return fm.SceneUpdate(deletions=[deletion], entities=entities)


def _annotations(drawn, stamp, index, labels, colors):
    """foxglove.ImageAnnotations of one camera: per drawn box a LINE_LIST of its clipped edges and its label."""
    import foxglove.messages as fm

    position = {int(b): j for j, b in enumerate(index)}
    points, texts = [], []
    for wf in drawn:
        j = position[wf.box]
        r, g, b = colors[j].tolist()
        color = fm.Color(r=r, g=g, b=b, a=1.0)
        segs = wf.segments.reshape(-1, 2)
        points.append(
            fm.PointsAnnotation(
                timestamp=stamp,
                type=fm.PointsAnnotationType.LineList,
                points=[fm.Point2(x=u, y=v) for u, v in segs.tolist()],
                outline_color=color,
                thickness=LINE_PX,
            )
        )
        u, v = segs[np.argmin(segs[:, 1])].tolist()
        texts.append(
            fm.TextAnnotation(
                timestamp=stamp,
                position=fm.Point2(x=u, y=max(v - 4.0, 0.0)),
                text=labels[j],
                font_size=LABEL_PX,
                text_color=color,
                background_color=fm.Color(r=0.0, g=0.0, b=0.0, a=0.6),
            )
        )
    return fm.ImageAnnotations(timestamp=stamp, points=points, texts=texts)


def _timestamp(t_ns: int):
    from foxglove.messages import Timestamp

    return Timestamp(t_ns // 1_000_000_000, t_ns % 1_000_000_000)


def _labels(frame: ViewFrame, index: np.ndarray) -> list[str]:
    r = frame.result
    return [box_label(r.class_names[int(r.labels[i])], int(r.track_ids[i]), float(r.scores[i])) for i in index]


def _calibration(fm, cam, frame_id: str, stamp):
    k = cam.intrinsics
    p = np.concatenate([k, np.zeros((3, 1))], axis=1)
    h, w = cam.image_size
    return fm.CameraCalibration(
        timestamp=stamp,
        frame_id=frame_id,
        width=int(w),
        height=int(h),
        distortion_model="plumb_bob",
        D=[0.0] * 5,
        K=[float(v) for v in k.reshape(-1)],
        R=[float(v) for v in np.eye(3).reshape(-1)],
        P=[float(v) for v in p.reshape(-1)],
    )


class _LoggedChannels:
    """The names of a recorder that logs through a FoxgloveLog (McapRecorder, FoxgloveServer)."""

    _log: FoxgloveLog
    frames: int

    @property
    def names(self) -> ChannelNames:
        """The topics and frame ids; may be replaced until the first frame (e.g. once a recording is open)."""
        return self._log.names

    @names.setter
    def names(self, value: ChannelNames) -> None:
        if self.frames:
            raise ValueError("names: the channels are fixed once a frame is recorded")
        self._log.names = value


class McapRecorder(_LoggedChannels, FileRecorder):
    """The frames as an MCAP file of Foxglove channels (see the module docstring), written whole or not at all
    (runtime.viz.frame.FileRecorder).

    Each scene (ViewFrame.scene) gets a Metadata record "scene" (name, first_stamp_ns, last_stamp_ns,
    frames), written at close.
    """

    def __init__(self, path: StrPath, names: ChannelNames | None = None) -> None:
        import foxglove
        from foxglove.mcap import MCAPCompression, MCAPWriteOptions

        tmp = self._temporary(path)
        self.context = foxglove.Context()
        try:
            self._writer = foxglove.open_mcap(
                tmp,
                allow_overwrite=True,
                context=self.context,
                writer_options=MCAPWriteOptions(compression=MCAPCompression.Lz4),  # JPEG does not shrink
            )
        except BaseException:
            self._discard()
            raise
        self._log = FoxgloveLog(names, self.context)
        self._scenes: list[dict] = []
        self.frames = 0

    def add(self, frame: ViewFrame) -> None:
        if not self._open:
            raise ValueError(f"{self.path}: the MCAP recorder is closed")
        self._log.log(frame)
        self.frames += 1
        if not self._scenes or self._scenes[-1]["name"] != frame.scene:
            self._scenes.append({"name": frame.scene, "first_stamp_ns": frame.stamp_ns, "frames": 0})
        self._scenes[-1]["last_stamp_ns"] = frame.stamp_ns
        self._scenes[-1]["frames"] += 1

    def _finish(self) -> None:
        for scene in self._scenes:
            self._writer.write_metadata("scene", {k: str(v) for k, v in scene.items()})
        self._writer.close()

    def _stop(self) -> None:
        self._writer.close()


class FoxgloveServer(_LoggedChannels):
    """The same channels, live, through foxglove-sdk's WebSocket server on host:port (port 0: any free
    one; `port` says which). Open it in Foxglove with "Open connection" -> ws://host:port."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, names: ChannelNames | None = None) -> None:
        import foxglove

        self.context = foxglove.Context()
        self._server = foxglove.start_server(name="sparse4d-edge", host=host, port=port, context=self.context)
        self.host = host
        self._log = FoxgloveLog(names, self.context)
        self.frames = 0
        self._open = True

    @property
    def port(self) -> int:
        return int(self._server.port)

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def add(self, frame: ViewFrame) -> None:
        if not self._open:
            raise ValueError(f"{self.url}: the Foxglove server is stopped")
        self._log.log(frame)
        self.frames += 1

    def close(self) -> None:
        """Stop the server (the clients are disconnected)."""
        if self._open:
            self._open = False
            self._server.stop()

    abort = close

    def __enter__(self) -> FoxgloveServer:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
