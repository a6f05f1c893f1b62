"""The frames folder format of sparse4d-demo --images: recorded captures of a rig, on disk.

A frames folder DIR (used with a rig JSON, runtime.rig) is laid out as

    DIR/frames.json
    DIR/<any relative paths named in frames.json>

    frames.json = {
      "frames": [                                   // in time order, one per synchronised capture
        {
          "timestamp": 1533151603.548,              // seconds (float64), strictly increasing
          "lidar2global": [[...4...], x4],          // 4x4 rigid, lidar (box frame) -> global;
                                                    // or "ego2global" instead (the rig's lidar2ego completes it)
          "images": {"CAM_FRONT": "000/CAM_FRONT.jpg", ...},
                                                    // one entry per rig camera: a path relative to DIR
                                                    // (read with cv2.imread, the camera's image_size) or
                                                    // null for a camera missing from this capture
          "sample_token": "scene-0001-000"          // optional; default frame-000, frame-001, ...
        }
      ]
    }

Optional top-level keys: "format": "sparse4d-edge/frames" and "version": 1. Any other key is
an error. `--save-inputs` writes the synthetic frames in this layout (OUT/inputs), so
`sparse4d-demo --rig OUT/rig.json --images OUT/inputs` replays a synthetic run.

`write_frames_json` and `save_frame_images` write this layout; `read_frames_dir` reads and
validates it against the rig (every error is a FramesError naming the file and the field).
`read_nuscenes_frame` reads one real nuScenes frame from its mmdet3d info instead (sparse4d-demo
--nuscenes-frame; the rig is `runtime.Rig.from_nuscenes` of the same info).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runtime.apps import first_line
from runtime.errors import InputError, MissingFile, Sparse4DError
from runtime.jsonio import read_json, write_json

FRAMES_FORMAT, FRAMES_VERSION = "sparse4d-edge/frames", 1


class FramesError(Sparse4DError, ValueError):
    """A frames folder, rig file or image that cannot be used (one line naming the file and field)."""


@dataclass
class InputFrame:
    """One capture: images are read lazily (user frames) or held (synthetic)."""

    token: str
    timestamp: float
    lidar2global: np.ndarray
    ego2global: np.ndarray
    image_paths: list[str | None] | None = None
    images: list | None = None
    gt_boxes: np.ndarray | None = None  # [M, 10] lidar frame (synthetic only)
    gt_labels: np.ndarray | None = None

    def load_images(self, rig) -> list:
        if self.images is not None:
            return self.images
        import cv2

        out: list[np.ndarray | None] = []
        for cam, path in zip(rig.cameras, self.image_paths or []):
            if path is None:
                out.append(None)
                continue
            img = cv2.imread(path, cv2.IMREAD_COLOR)
            if img is None:
                raise FramesError(f"{self.token}: cannot read image {path} of {cam.name}")
            if tuple(img.shape[:2]) != tuple(cam.image_size):
                raise FramesError(
                    f"{self.token}: {path} is {img.shape[0]}x{img.shape[1]} (HxW), expected "
                    f"{cam.image_size[0]}x{cam.image_size[1]} ({cam.name}.image_size in the rig)"
                )
            out.append(img)
        return out

    def to_frame(self, rig, images: list | None = None):
        """The runtime.Frame a Session steps on: `images` (default: load_images(rig)), timestamp, lidar2global."""
        from runtime.session import Frame

        images = self.load_images(rig) if images is None else images
        return Frame(images=images, timestamp=self.timestamp, lidar2global=self.lidar2global)


def load_rig(path: str):
    from runtime.rig import Rig

    if not os.path.isfile(path):
        raise FramesError(f"--rig: no such file {path!r}")
    try:
        return Rig.from_json(path)
    except ValueError as exc:  # json.JSONDecodeError is a ValueError
        raise FramesError(f"--rig {path}: {first_line(exc)}") from None


def read_frames_dir(directory: str, rig, limit: int | None) -> list[InputFrame]:
    """Validate DIR/frames.json against the rig (layout in the module docstring); images not read yet."""
    from runtime.geometry import rigid_inverse
    from runtime.validate import check_rigid

    root = Path(directory)
    if not root.is_dir():
        raise FramesError(f"--images: no such directory {directory!r}")
    index = root / "frames.json"
    if not index.is_file():
        raise FramesError(f"--images: {directory} has no frames.json (see sparse4d-demo --help for the layout)")
    try:
        doc = read_json(index, strict=False)
    except InputError as exc:
        raise FramesError(str(exc)) from None
    where = str(index)
    if not isinstance(doc, dict):
        raise FramesError(f'{where}: expected an object with key "frames", got {type(doc).__name__}')
    unknown = set(doc) - {"frames", "format", "version"}
    if unknown:
        raise FramesError(
            f"{where}: unknown key(s) {sorted(unknown)}, expected frames (and optionally format, version)"
        )
    if doc.get("format", FRAMES_FORMAT) != FRAMES_FORMAT or doc.get("version", FRAMES_VERSION) != FRAMES_VERSION:
        raise FramesError(
            f"{where}: expected format {FRAMES_FORMAT!r} version {FRAMES_VERSION}, "
            f"got {doc.get('format')!r} version {doc.get('version')!r}"
        )
    frames = doc.get("frames")
    if not isinstance(frames, list) or not frames:
        raise FramesError(f"{where}: frames: expected a non-empty list, got {frames!r:.60}")
    names = rig.names
    lidar2ego = rig.lidar2ego
    out: list[InputFrame] = []
    tokens: set[str] = set()
    for i, f in enumerate(frames[:limit] if limit else frames):
        at = f"{where}: frames[{i}]"
        if not isinstance(f, dict):
            raise FramesError(f"{at}: expected an object, got {type(f).__name__}")
        allowed = {"timestamp", "lidar2global", "ego2global", "images", "sample_token"}
        if set(f) - allowed:
            raise FramesError(f"{at}: unknown key(s) {sorted(set(f) - allowed)}, expected {sorted(allowed)}")
        t = f.get("timestamp")
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not np.isfinite(t):
            raise FramesError(f"{at}.timestamp: expected seconds (a finite number), got {t!r}")
        if out and not float(t) > out[-1].timestamp:
            raise FramesError(
                f"{at}.timestamp: expected > frames[{i - 1}].timestamp = {out[-1].timestamp!r}, got {t!r}"
            )
        if ("lidar2global" in f) == ("ego2global" in f):
            raise FramesError(f"{at}: expected exactly one of lidar2global, ego2global")
        try:
            if "lidar2global" in f:
                l2g = check_rigid(f"{at}.lidar2global", f["lidar2global"])
                e2g = l2g @ rigid_inverse(lidar2ego)
            else:
                e2g = check_rigid(f"{at}.ego2global", f["ego2global"])
                l2g = e2g @ lidar2ego
        except ValueError as exc:
            raise FramesError(first_line(exc)) from None
        images = f.get("images")
        if not isinstance(images, dict):
            raise FramesError(f"{at}.images: expected an object camera name -> path, got {images!r:.60}")
        missing, extra = [n for n in names if n not in images], sorted(set(images) - set(names))
        if missing or extra:
            raise FramesError(
                f"{at}.images: expected the rig's cameras {names}"
                + (f", missing {missing}" if missing else "")
                + (f", unknown {extra}" if extra else "")
            )
        paths: list[str | None] = []
        for name in names:
            rel = images[name]
            if rel is None:
                paths.append(None)
                continue
            if not isinstance(rel, str) or not rel:
                raise FramesError(f"{at}.images.{name}: expected a path relative to {directory} or null, got {rel!r}")
            p = root / rel
            if not p.is_file():
                raise FramesError(f"{at}.images.{name}: no such file {str(p)!r}")
            paths.append(str(p))
        if all(p is None for p in paths):
            raise FramesError(f"{at}.images: every camera is null")
        token = f.get("sample_token", f"frame-{i:03d}")
        if not isinstance(token, str) or not token or token in tokens:
            raise FramesError(f"{at}.sample_token: expected a unique non-empty string, got {token!r}")
        tokens.add(token)
        out.append(InputFrame(token, float(t), l2g, e2g, image_paths=paths))
    return out


def save_frame_images(directory, index: int, names, images) -> dict:
    """Write one capture as DIR/NNN/<camera>.jpg; returns its "images" entry of frames.json."""
    import cv2

    root = Path(directory)
    (root / f"{index:03d}").mkdir(parents=True, exist_ok=True)
    entry: dict[str, str | None] = {}
    for name, img in zip(names, images):
        rel = f"{index:03d}/{name}.jpg"
        if img is None:
            entry[name] = None
        elif cv2.imwrite(str(root / rel), img, [cv2.IMWRITE_JPEG_QUALITY, 95]):
            entry[name] = rel
        else:
            raise FramesError(f"could not write {root / rel}")
    return entry


def write_frames_json(directory, frames: list[InputFrame], images: list[dict]) -> Path:
    """DIR/frames.json (the --images layout) for frames and their "images" entries."""
    entries = [
        {"timestamp": fr.timestamp, "lidar2global": fr.lidar2global.tolist(), "images": im, "sample_token": fr.token}
        for fr, im in zip(frames, images)
    ]
    path = Path(directory) / "frames.json"
    write_json(path, {"format": FRAMES_FORMAT, "version": FRAMES_VERSION, "frames": entries})
    return path


# mmdet3d's nuScenes class order: the bbox_label_3d of an info without its own "categories".
MMDET3D_NUSCENES_CLASSES = (
    "car",
    "truck",
    "trailer",
    "bus",
    "construction_vehicle",
    "bicycle",
    "motorcycle",
    "pedestrian",
    "traffic_cone",
    "barrier",
)


def is_nuscenes_info(path: str) -> bool:
    """Whether the JSON file at `path` is a nuScenes/mmdet3d frame info (the layouts runtime.Rig.from_nuscenes
    reads: v1.1 ``cameras.*.cam2img`` or the older ``cams.*.cam_intrinsic``) rather than a rig JSON."""
    try:
        doc = read_json(path, strict=False)  # such infos may hold NaN (json's default accepts it)
    except (InputError, MissingFile):
        return False
    if not isinstance(doc, dict):
        return False
    cams = doc.get("cameras") if isinstance(doc.get("cameras"), dict) else doc.get("cams")
    return isinstance(cams, dict) and any(
        isinstance(c, dict) and ("cam2img" in c or "cam_intrinsic" in c) for c in cams.values()
    )


def read_nuscenes_frame(path: str, rig, images_dir: str | None = None) -> InputFrame:
    """One real nuScenes frame from its mmdet3d info (the layouts of runtime.Rig.from_nuscenes), for `rig`
    (the info's own, Rig.from_nuscenes). Images not read yet.

    images: each camera's ``img_path`` (v1.1) or ``data_path`` (older infos), found in images_dir (default:
    the info's folder) as written or by its file name; timestamp: ``timestamp`` in seconds (the older infos'
    microseconds are converted); pose: ``ego2global`` [4, 4] (or ``ego2global_rotation`` (w, x, y, z) and
    ``ego2global_translation``), completed by the rig's lidar2ego; token: ``sample_token`` or ``token``.
    Ground truth (v1.1 ``instances``, lidar frame): bbox_3d [x, y, z, l, w, h, yaw] (gravity centre) and
    velocity -> gt_boxes [M, 10] (an unknown velocity is 0), bbox_label_3d (through ``categories``, else
    MMDET3D_NUSCENES_CLASSES) -> gt_labels into runtime.nuscenes_io.CLASS_NAMES. FramesError naming the
    file and the field for anything else.
    """
    from runtime.nuscenes_io import CLASS_NAMES
    from runtime.rig import NUSCENES_CAMERA_KEYS, read_nuscenes_info
    from runtime.validate import check_matrix, check_rigid

    where = f"--nuscenes-frame {path}"
    try:
        info = read_nuscenes_info(Path(path))
        if not isinstance(info, dict):
            raise FramesError(f"{where}: expected an info object, got {type(info).__name__}")
        key = next(k for k in NUSCENES_CAMERA_KEYS if isinstance(info.get(k), dict))  # Rig.from_nuscenes read it
        folder = Path(images_dir) if images_dir else Path(path).parent
        paths: list[str | None] = []
        for name in rig.names:
            entry = info[key][name]
            rel = entry.get("img_path", entry.get("data_path"))
            if not isinstance(rel, str) or not rel:
                raise FramesError(f"{where}: {key}.{name}.img_path: expected the path of its image, got {rel!r}")
            found = [p for p in (folder / rel, folder / Path(rel).name) if p.is_file()]
            if not found:
                raise FramesError(f"{where}: {key}.{name}.img_path: no such file {rel!r} in {str(folder)!r}")
            paths.append(str(found[0]))
        t = info.get("timestamp")
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not np.isfinite(t):
            raise FramesError(f"{where}: timestamp: expected seconds (a finite number), got {t!r}")
        timestamp = float(t) / 1e6 if t > 1e11 else float(t)  # the older infos count microseconds
        if "ego2global" in info:
            ego2global = check_rigid("ego2global", info["ego2global"])
        else:
            from runtime.geometry import pose_matrix

            ego2global = pose_matrix(
                check_matrix("ego2global_rotation", info.get("ego2global_rotation"), (4,)),
                check_matrix("ego2global_translation", info.get("ego2global_translation"), (3,)),
            )
            ego2global = check_rigid("ego2global_rotation", ego2global)
        token = info.get("sample_token", info.get("token", "nuscenes-000"))
        gt_boxes, gt_labels = None, None
        if isinstance(info.get("instances"), list):
            names = info.get("categories") or {n: i for i, n in enumerate(MMDET3D_NUSCENES_CLASSES)}
            by_index = {int(i): str(n) for n, i in names.items()}
            boxes, labels = [], []
            for i, inst in enumerate(info["instances"]):
                name = by_index.get(int(inst.get("bbox_label_3d", -1)))
                if name not in CLASS_NAMES:
                    continue
                box = np.zeros(10)
                box[:7] = check_matrix(f"instances[{i}].bbox_3d", inst.get("bbox_3d"), (7,))
                velocity = np.asarray(inst.get("velocity", [0.0, 0.0]), dtype=np.float64).reshape(-1)[:2]
                box[7 : 7 + len(velocity)] = np.nan_to_num(velocity)
                boxes.append(box)
                labels.append(CLASS_NAMES.index(name))
            gt_boxes, gt_labels = np.array(boxes).reshape(-1, 10), np.array(labels, dtype=np.int64)
    except FramesError:
        raise
    except (ValueError, TypeError, AttributeError) as exc:  # runtime.InputError names the field
        raise FramesError(f"{where}: {first_line(exc)}") from None
    return InputFrame(
        str(token),
        timestamp,
        ego2global @ rig.lidar2ego,
        ego2global,
        image_paths=paths,
        gt_boxes=gt_boxes,
        gt_labels=gt_labels,
    )
