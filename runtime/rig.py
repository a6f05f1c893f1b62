"""Camera rig: intrinsics, extrinsics and the lidar -> network-input projection (docs/model.md#the-projection-matrix).

Frames
------
- *lidar*: the frame the boxes live in (nuScenes LIDAR_TOP: x right, y forward, z up).
- *camera*: OpenCV convention, x right, y down, z along the optical axis.
- *ego*: the vehicle body frame (nuScenes: x forward, y left, z up).
Lengths are metres, image coordinates pixels. Matrices are float64, row-major, and act
on column vectors: ``p_lidar = cam2lidar @ p_cam``.

Rig JSON schema, version 1
--------------------------
The schema is written once, in ``runtime/schemas/rig.schema.json``: ``Rig.from_json``
applies it (``runtime.schema``: types, ranges, required and unknown keys), then checks what
a schema cannot say (rigid transforms, the pinhole form, unique names). One JSON object::

    {
      "format": "sparse4d-edge/rig",      // fixed string
      "version": 1,                        // this schema
      "input_size": [256, 704],            // network input [H, W], pixels
      "crop_policy": {"bot_pct_lim": [0.0, 0.0]},
                                           // test-time crop: fractions of the resized
                                           // height cut from the bottom (official: 0, 0)
      "lidar2ego": [[...4...], x4],        // 4x4 rigid, lidar -> ego
      "cameras": [                         // network camera order; Sparse4Dv3 was trained on
        {                                  // CAM_FRONT, CAM_FRONT_RIGHT, CAM_FRONT_LEFT,
                                           // CAM_BACK, CAM_BACK_LEFT, CAM_BACK_RIGHT
          "name": "CAM_FRONT",             // unique, non-empty
          "image_size": [900, 1600],       // source image [H, W], pixels
          "intrinsics": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],
                                           // 3x3 pinhole, source-image pixels
          "cam2lidar": [[...4...], x4]     // 4x4 rigid, camera -> lidar
        }
      ]
    }

All keys are required and no other key is accepted (a misspelt key is an error, not
ignored). Numbers are written with Python's shortest round-trip repr, so
``Rig.from_json(p)`` after ``rig.to_json(p)`` gives back the same float64 values.
Validation: numbers are JSON numbers (never booleans or strings), finite, with matrix
entries within ±1e5 (transforms, metres) and ±1e6 (intrinsics, pixels); sizes are
integers in 1..16384; bot_pct_lim is two fractions in [0, 1); intrinsics have positive
focal lengths and last row (0, 0, 1); transforms are rigid (|RᵀR − I| ≤ 1e-6, det R > 0,
last row 0 0 0 1); names are unique, 1..128 characters. Every error is a
``runtime.InputError`` naming the file and the field, e.g.
``rig.json: cameras[2].cam2lidar: rotation is not orthonormal (|RᵀR − I| = 0.03)`` or
``rig.json: cameras[1].cam2lidar[1][0]: expected a number, got True``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from runtime.errors import InputError, describe
from runtime.geometry import pose_matrix, rigid_inverse, rz
from runtime.jsonio import read_json, write_json
from runtime.preprocess import CropPolicy, Preprocessor, augmentation_matrix, resize_crop_params
from runtime.protocols import StrPath
from runtime.schema import check, load_schema
from runtime.validate import check_intrinsics, check_matrix, check_rigid, check_size

RIG_FORMAT = "sparse4d-edge/rig"
RIG_VERSION = 1
MAX_RIG_BYTES = 4 << 20  # a 64-camera rig is ~60 KB
MAX_INFO_BYTES = 64 << 20  # one frame's nuScenes info (with its annotations) is ~100 KB
NUSCENES_IMAGE_SIZE = (900, 1600)  # (H, W) of every nuScenes camera
NUSCENES_CAMERA_KEYS = ("cameras", "images", "cams")  # an info's cameras: v1.1 (both spellings), older infos

NUSCENES_CAMERAS = (
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_FRONT_LEFT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_BACK_RIGHT",
)


def pinhole4(intrinsics: np.ndarray) -> np.ndarray:
    """[4, 4] float64 K4 of a [3, 3] pinhole matrix: (x, y, z, 1) in the camera -> (u·z, v·z, z, 1)."""
    k4 = np.eye(4)
    k4[:3, :3] = intrinsics
    return k4


def moving_lidar2img(
    intrinsics: np.ndarray, cam2ego: np.ndarray, image_ego2global: np.ndarray, lidar2global: np.ndarray
) -> np.ndarray:
    """[4, 4] float64 lidar -> source-image pixels of a camera whose image was taken at another ego pose
    than the lidar frame's (each nuScenes camera fires at its own time): K4 · cam2ego⁻¹ ·
    image_ego2global⁻¹ · lidar2global, all [4, 4] but intrinsics [3, 3] (runtime.dataset and runtime.bag)."""
    global2cam = rigid_inverse(cam2ego) @ rigid_inverse(image_ego2global)
    out: np.ndarray = pinhole4(intrinsics) @ global2cam @ lidar2global
    return out


@dataclass
class Camera:
    """One camera. intrinsics [3, 3], cam2lidar [4, 4] (float64), image_size (H, W) of its images.

    The fields are converted to float64 arrays and int tuples here; they are validated
    when the camera goes into a ``Rig``, so that errors can name ``cameras[i]``.
    """

    name: str
    intrinsics: np.ndarray
    cam2lidar: np.ndarray
    image_size: tuple[int, int]

    def __post_init__(self) -> None:
        self.intrinsics = np.asarray(self.intrinsics, dtype=np.float64)
        self.cam2lidar = np.asarray(self.cam2lidar, dtype=np.float64)
        if isinstance(self.image_size, list):
            self.image_size = tuple(self.image_size)

    @classmethod
    def from_ego(cls, name: str, intrinsics: Any, cam2ego: Any, lidar2ego: Any, image_size: tuple[int, int]) -> Camera:
        """Camera from ego-frame calibration: cam2lidar = inv(lidar2ego) · cam2ego, all [4, 4]."""
        cam2ego = check_rigid(f"{name}.cam2ego", cam2ego)
        lidar2ego = check_rigid(f"{name}.lidar2ego", lidar2ego)
        return cls(name, intrinsics, rigid_inverse(lidar2ego) @ cam2ego, image_size)

    def validate(self, field_name: str) -> None:
        """Raise InputError naming `field_name.<field>` if any field is invalid."""
        if not isinstance(self.name, str) or not self.name:
            raise InputError(f"{field_name}.name", f"expected a non-empty string, got {self.name!r}")
        self.intrinsics = check_intrinsics(f"{field_name}.intrinsics", self.intrinsics)
        self.cam2lidar = check_rigid(f"{field_name}.cam2lidar", self.cam2lidar)
        self.image_size = check_size(f"{field_name}.image_size", self.image_size)

    @property
    def lidar2cam(self) -> np.ndarray:
        """[4, 4] float64, the rigid inverse of cam2lidar."""
        return rigid_inverse(self.cam2lidar)


@dataclass
class Rig:
    """K cameras feeding one network input of size input_size (H, W).

    input_size None (the default): not fixed by the rig; `runtime.Session(engine, rig=rig)` takes the
    engine's (its manifest's image_size), and what needs a size before that (lidar2img, preprocessor,
    to_json) raises InputError naming input_size. lidar2ego [4, 4] float64 maps the box (lidar) frame
    into the ego frame; it is used when results are written in the nuScenes ego/global frames.
    policy: the test-time crop.
    """

    cameras: list[Camera]
    input_size: tuple[int, int] | None = None
    lidar2ego: np.ndarray = field(default_factory=lambda: np.eye(4))
    policy: CropPolicy = field(default_factory=CropPolicy)

    def __post_init__(self) -> None:
        if not isinstance(self.cameras, (list, tuple)) or not self.cameras:
            raise InputError("cameras", f"expected a non-empty list of Camera, got {self.cameras!r}")
        self.cameras = list(self.cameras)
        seen: dict[str, int] = {}
        for i, cam in enumerate(self.cameras):
            if not isinstance(cam, Camera):
                raise InputError(f"cameras[{i}]", f"expected a Camera, got {type(cam).__name__}")
            cam.validate(f"cameras[{i}]")
            if cam.name in seen:
                raise InputError(f"cameras[{i}].name", f"{cam.name!r} is already the name of cameras[{seen[cam.name]}]")
            seen[cam.name] = i
        if self.input_size is not None:
            self.input_size = check_size("input_size", self.input_size)
        self.lidar2ego = check_rigid("lidar2ego", self.lidar2ego)
        if not isinstance(self.policy, CropPolicy):
            raise InputError("policy", f"expected a CropPolicy, got {type(self.policy).__name__}")

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.cameras]

    def with_input_size(self, input_size: tuple[int, int]) -> Rig:
        """A copy of this rig feeding a network input of input_size (H, W); the cameras are shared."""
        return replace(self, input_size=input_size)

    def require_input_size(self) -> tuple[int, int]:
        """input_size (H, W); InputError naming input_size when the rig has none."""
        if self.input_size is None:
            raise InputError(
                "input_size",
                "expected (H, W) of the network input, got None: give Rig(input_size=...) or pair the rig "
                "with an engine (runtime.Session(engine, rig=rig) takes the engine's)",
            )
        return self.input_size

    def augmentation_matrices(self) -> np.ndarray:
        """[K, 4, 4] float64: each camera's resize/crop matrix A onto the network input."""
        size = self.require_input_size()
        mats = []
        for cam in self.cameras:
            scale, (crop_x, crop_y, _, _) = resize_crop_params(cam.image_size, size, self.policy)
            mats.append(augmentation_matrix(scale, crop_x, crop_y))
        return np.stack(mats)

    def source_lidar2img(self) -> np.ndarray:
        """[K, 4, 4] float64: K4 · lidar2cam, lidar points to source-image pixels (u·d, v·d, d, 1)."""
        return np.stack([pinhole4(cam.intrinsics) @ cam.lidar2cam for cam in self.cameras])

    def lidar2img(self) -> np.ndarray:
        """[K, 4, 4] float64: A · K4 · lidar2cam, lidar points to network-input pixels (u·d, v·d, d, 1)."""
        out: np.ndarray = self.augmentation_matrices() @ self.source_lidar2img()
        return out

    def preprocessor(self) -> Preprocessor:
        """A Preprocessor for this rig's cameras, sizes and crop policy."""
        return Preprocessor(
            len(self.cameras), self.require_input_size(), [c.image_size for c in self.cameras], self.policy
        )

    # --- JSON (schema in the module docstring) ---

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": RIG_FORMAT,
            "version": RIG_VERSION,
            "input_size": list(self.require_input_size()),
            "crop_policy": {"bot_pct_lim": list(self.policy.bot_pct_lim)},
            "lidar2ego": self.lidar2ego.tolist(),
            "cameras": [
                {
                    "name": c.name,
                    "image_size": list(c.image_size),
                    "intrinsics": c.intrinsics.tolist(),
                    "cam2lidar": c.cam2lidar.tolist(),
                }
                for c in self.cameras
            ],
        }

    def to_json(self, path: StrPath) -> None:
        """Write the rig JSON to `path` atomically (runtime.jsonio.write_json)."""
        write_json(path, self.to_dict())

    @classmethod
    def from_dict(cls, d: Any) -> Rig:
        """The rig of a parsed rig JSON document; InputError naming the field (see rig.schema.json)."""
        check(d, load_schema("rig"))
        cams = [Camera(c["name"], c["intrinsics"], c["cam2lidar"], c["image_size"]) for c in d["cameras"]]
        return cls(
            cams,
            input_size=d["input_size"],
            lidar2ego=d["lidar2ego"],
            policy=CropPolicy(bot_pct_lim=tuple(d["crop_policy"]["bot_pct_lim"])),
        )

    @classmethod
    def from_json(cls, path: StrPath) -> Rig:
        """Read a rig JSON file; runtime.InputError naming the file and the field for any bad content
        (FileNotFoundError when there is no file)."""
        rig: Rig = read_json(path, max_bytes=MAX_RIG_BYTES, check=cls.from_dict)
        return rig

    # --- nuScenes / mmdet3d calibration ---

    @classmethod
    def from_nuscenes(
        cls,
        info: dict[str, Any] | str | Path,
        input_size: tuple[int, int] | None = None,
        image_size: tuple[int, int] = NUSCENES_IMAGE_SIZE,
        cameras: tuple[str, ...] = NUSCENES_CAMERAS,
    ) -> Rig:
        """The rig of one nuScenes frame's mmdet3d/Sparse4D info: a dict, or the path of its JSON file.

        Two layouts (float64 throughout; the cameras come out in the order of `cameras`):
        - mmdet3d info v1.1: ``cameras`` (or ``images``) ``.{CAM}.cam2img`` [3, 3], ``.lidar2cam`` [4, 4]
          (else ``.cam2ego`` [4, 4] with the lidar2ego, the static calibration), and ``lidar2ego`` [4, 4]
          at the top or in ``lidar_points``;
        - the older mmdet3d / Sparse4D infos: ``cams.{CAM}.cam_intrinsic`` [3, 3],
          ``.sensor2lidar_rotation`` [3, 3], ``.sensor2lidar_translation`` [3] (p_lidar = R p_cam + t),
          and ``lidar2ego_rotation`` [4] (w, x, y, z), ``lidar2ego_translation`` [3].
        A per-frame lidar2cam / sensor2lidar (ego motion between the camera's and the lidar's stamps
        included) is what the official pipeline projects with, so it is preferred over cam2ego.
        image_size (H, W): of every camera, unless its entry has ``height`` and ``width`` (nuScenes: 900x1600).
        input_size: the network input (H, W); None takes the Engine's when a Session pairs them.
        Bad input: runtime.InputError naming the field (and the file), the expected shape and what came.
        """
        file = None
        doc: Any = info
        if isinstance(info, (str, Path)):
            file, doc = info, read_nuscenes_info(Path(info))
        try:
            return cls._from_nuscenes(doc, input_size, image_size, tuple(cameras))
        except InputError as exc:
            raise exc.within(file=file) from None

    @classmethod
    def _from_nuscenes(
        cls,
        info: dict[str, Any],
        input_size: tuple[int, int] | None,
        image_size: tuple[int, int],
        names: tuple[str, ...],
    ) -> Rig:
        if not isinstance(info, dict):
            raise InputError(None, f"expected a nuScenes info object, got {describe(info)}")
        if "data_list" in info or "infos" in info:
            key = "data_list" if "data_list" in info else "infos"
            raise InputError(key, f"expected one frame's info, got a whole infos file; pass info[{key!r}][i]")
        layouts = [k for k in NUSCENES_CAMERA_KEYS if isinstance(info.get(k), dict)]
        if not layouts:
            raise InputError(
                "cameras",
                "expected the cameras of an mmdet3d info (v1.1: 'cameras' or 'images'; older: 'cams'), "
                f"got keys {sorted(map(str, info))[:12]}",
            )
        key = layouts[0]
        lidar2ego = _info_lidar2ego(info)
        cams = []
        for name in names:
            entry = info[key].get(name)
            at = f"{key}.{name}"
            if not isinstance(entry, dict):
                raise InputError(
                    at, f"expected this camera's calibration, got {describe(entry)} (cameras {sorted(info[key])})"
                )
            size: Any = image_size
            if "height" in entry or "width" in entry:
                size = (entry.get("height"), entry.get("width"))
            size = check_size(f"{at}.height/width", size)
            k_key = "cam_intrinsic" if key == "cams" else "cam2img"
            intrinsics = check_intrinsics(f"{at}.{k_key}", _info_matrix(entry, at, k_key, (3, 3)))
            if key == "cams":
                cam2lidar = np.eye(4)
                cam2lidar[:3, :3] = _info_matrix(entry, at, "sensor2lidar_rotation", (3, 3))
                cam2lidar[:3, 3] = _info_matrix(entry, at, "sensor2lidar_translation", (3,))
                cam2lidar = check_rigid(f"{at}.sensor2lidar_rotation", cam2lidar)
            elif "lidar2cam" in entry:
                cam2lidar = rigid_inverse(check_rigid(f"{at}.lidar2cam", _info_matrix(entry, at, "lidar2cam", (4, 4))))
            elif "cam2ego" in entry:
                cam2ego = check_rigid(f"{at}.cam2ego", _info_matrix(entry, at, "cam2ego", (4, 4)))
                cam2lidar = rigid_inverse(lidar2ego) @ cam2ego  # the static calibration (Camera.from_ego)
            else:
                raise InputError(f"{at}.lidar2cam", "expected shape [4, 4] (or a cam2ego [4, 4]), missing")
            cams.append(Camera(name, intrinsics, cam2lidar, size))
        return cls(cams, input_size=input_size, lidar2ego=lidar2ego)


def read_nuscenes_info(path: Path) -> object:
    """The JSON document of an info file. mmdet3d writes NaN for unknown velocities, so this parse accepts
    it (the calibration's own values are checked finite); InputError naming the file for anything else."""
    return read_json(path, "a JSON info file", max_bytes=MAX_INFO_BYTES, strict=False)


def _info_matrix(entry: dict[str, Any], at: str | None, key: str, shape: tuple[int, ...]) -> np.ndarray:
    """entry[key] as a float64 array of `shape`; InputError naming `at.key` when missing or wrong."""
    name = f"{at}.{key}" if at else key
    if key not in entry:
        raise InputError(name, f"expected shape {list(shape)}, missing")
    return check_matrix(name, entry[key], shape)


def _info_lidar2ego(info: dict[str, Any]) -> np.ndarray:
    """[4, 4] lidar2ego of an info: v1.1 ``lidar2ego`` (top level or ``lidar_points``), or the older
    ``lidar2ego_rotation`` (w, x, y, z) and ``lidar2ego_translation``."""
    points = info.get("lidar_points")
    if "lidar2ego" in info:
        return check_rigid("lidar2ego", _info_matrix(info, None, "lidar2ego", (4, 4)))
    if isinstance(points, dict) and "lidar2ego" in points:
        return check_rigid("lidar_points.lidar2ego", _info_matrix(points, "lidar_points", "lidar2ego", (4, 4)))
    if "lidar2ego_rotation" in info or "lidar2ego_translation" in info:
        q = _info_matrix(info, None, "lidar2ego_rotation", (4,))
        if not np.linalg.norm(q) > 0:
            raise InputError("lidar2ego_rotation", f"expected a non-zero quaternion (w, x, y, z), got {q.tolist()}")
        return pose_matrix(q, _info_matrix(info, None, "lidar2ego_translation", (3,)))
    raise InputError(
        "lidar2ego",
        "expected shape [4, 4] (v1.1: at the top level or in lidar_points; older infos: lidar2ego_rotation "
        "and lidar2ego_translation), missing",
    )


def nuscenes_default_rig(input_size: tuple[int, int] = (256, 704)) -> Rig:
    """A nuScenes-like 6-camera rig, 1600x900 images, in the Sparse4Dv3 camera order.

    Round numbers of our own, not a calibration: cameras level, looking along ego yaw
    0, −55, +55, 180, +110, −110 degrees; focal 1266 px (CAM_BACK 809 px), principal
    point (816, 491); mounted about 1.5 m high; lidar2ego = Rz(−90°) at (0.985, 0, 1.84).
    """
    # Camera axes in a level camera looking along ego +x: x_cam = −y_ego, y_cam = −z_ego, z_cam = +x_ego.
    cam_forward = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    mounts = {  # name: (yaw deg, ego translation m, focal px)
        "CAM_FRONT": (0.0, (1.70, 0.00, 1.50), 1266.0),
        "CAM_FRONT_RIGHT": (-55.0, (1.55, -0.50, 1.50), 1266.0),
        "CAM_FRONT_LEFT": (55.0, (1.50, 0.50, 1.50), 1266.0),
        "CAM_BACK": (180.0, (0.00, 0.00, 1.55), 809.0),
        "CAM_BACK_LEFT": (110.0, (1.05, 0.50, 1.55), 1266.0),
        "CAM_BACK_RIGHT": (-110.0, (1.05, -0.50, 1.55), 1266.0),
    }
    lidar2ego = pose_matrix(rz(-90.0), (0.985, 0.0, 1.84))
    cams = []
    for name in NUSCENES_CAMERAS:
        yaw, t, f = mounts[name]
        intr = np.array([[f, 0.0, 816.0], [0.0, f, 491.0], [0.0, 0.0, 1.0]])
        cam2ego = pose_matrix(rz(yaw) @ cam_forward, t)
        cams.append(Camera.from_ego(name, intr, cam2ego, lidar2ego, (900, 1600)))
    return Rig(cams, input_size=input_size, lidar2ego=lidar2ego)
