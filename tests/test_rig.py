import json
from pathlib import Path

import numpy as np
import pytest

from runtime.errors import InputError
from runtime.geometry import rigid_inverse, rz
from runtime.rig import NUSCENES_CAMERAS, Camera, Rig, nuscenes_default_rig

SHARED = Path(__file__).resolve().parents[2] / "shared"
FRAME = SHARED / "data" / "nuscenes_demo" / "frame.json"


@pytest.fixture(scope="module")
def frame():
    if not FRAME.is_file():
        pytest.skip(f"shared demo keyframe absent: {FRAME}")
    return json.loads(FRAME.read_text())


def demo_rig(frame) -> Rig:
    """The keyframe's rig as the official pipeline sees it: cam2lidar = inv(lidar2cam) of the info.

    The info's lidar2cam includes the ego motion between the camera and lidar timestamps,
    so it is not inv(lidar2ego) · cam2ego; see test_from_ego_is_the_static_calibration.
    """
    cams = [
        Camera(
            n, frame["cameras"][n]["cam2img"], rigid_inverse(np.array(frame["cameras"][n]["lidar2cam"])), (900, 1600)
        )
        for n in NUSCENES_CAMERAS
    ]
    return Rig(cams, input_size=(256, 704), lidar2ego=np.array(frame["lidar2ego"]))


def static_rig(frame) -> Rig:
    """The keyframe's rig from its ego-frame calibration (no ego-motion compensation)."""
    cams = [
        Camera.from_ego(
            n, frame["cameras"][n]["cam2img"], frame["cameras"][n]["cam2ego"], frame["lidar2ego"], (900, 1600)
        )
        for n in NUSCENES_CAMERAS
    ]
    return Rig(cams, input_size=(256, 704), lidar2ego=np.array(frame["lidar2ego"]))


def independent_lidar2img(frame, name):
    """K4 · lidar2cam from frame.json, then x0.44 on rows 0-1 and -140 on row 1 (as the official crop)."""
    cam = frame["cameras"][name]
    k4 = np.eye(4)
    k4[:3, :3] = cam["cam2img"]
    m = k4 @ np.array(cam["lidar2cam"])
    m[:2] *= 0.44
    m[1] -= 140.0 * m[2]
    return m


def max_relative_error(a, b):
    return float(np.abs(a - b).max() / np.abs(b).max())


def test_lidar2img_matches_the_keyframe_calibration(frame):
    l2i = demo_rig(frame).lidar2img()
    assert l2i.shape == (6, 4, 4) and l2i.dtype == np.float64
    errs = [max_relative_error(l2i[k], independent_lidar2img(frame, n)) for k, n in enumerate(NUSCENES_CAMERAS)]
    assert max(errs) < 1e-6, errs


def test_from_ego_is_the_static_calibration(frame):
    name = "CAM_FRONT_LEFT"
    cam2ego, lidar2ego = np.array(frame["cameras"][name]["cam2ego"]), np.array(frame["lidar2ego"])
    cam = Camera.from_ego(name, frame["cameras"][name]["cam2img"], cam2ego, lidar2ego, (900, 1600))
    np.testing.assert_allclose(cam.cam2lidar, np.linalg.inv(lidar2ego) @ cam2ego, atol=1e-6)
    # The info's lidar2cam differs from the static one by the ego motion between the
    # camera's and the lidar's timestamps (decimetres here): the official cam2lidar is per frame.
    static_l2c, info_l2c = static_rig(frame).cameras[2].lidar2cam, np.array(frame["cameras"][name]["lidar2cam"])
    assert 0.05 < np.abs(static_l2c[:3, 3] - info_l2c[:3, 3]).max() < 1.0


@pytest.mark.parametrize("image", ["network_input", "source"])
def test_gt_centres_project_onto_cam_instances_center_2d(frame, image):
    rig = demo_rig(frame)
    l2i = rig.lidar2img() if image == "network_input" else rig.source_lidar2img()
    scale, shift = (0.44, 140.0) if image == "network_input" else (1.0, 0.0)
    centres = np.array([inst["bbox_3d"][:3] for inst in frame["instances"]])
    labels = np.array([inst["bbox_label_3d"] for inst in frame["instances"]])
    hom = np.concatenate([centres, np.ones((len(centres), 1))], axis=1)
    worst, count = 0.0, 0
    for k, name in enumerate(NUSCENES_CAMERAS):
        p = hom @ l2i[k].T
        depth = p[:, 2]
        uv = p[:, :2] / depth[:, None]
        for ci in frame["cam_instances"][name]:
            expected = np.array(ci["center_2d"]) * scale - [0.0, shift]
            cand = (labels == ci["bbox_label_3d"]) & (np.abs(depth - ci["depth"]) < 1e-3)
            assert cand.any(), (name, ci)
            err = np.linalg.norm(uv[cand] - expected, axis=1).min()
            worst, count = max(worst, err), count + 1
    assert count == sum(len(v) for v in frame["cam_instances"].values()) == 84
    assert worst < 0.01, worst


def test_json_round_trip_is_exact(tmp_path):
    rig = nuscenes_default_rig()
    rig.cameras[1].intrinsics[0, 1] = 0.1234567890123  # a skew, to carry a non-round number
    path = tmp_path / "rig.json"
    rig.to_json(path)
    back = Rig.from_json(path)
    assert back.names == rig.names and back.input_size == rig.input_size and back.policy == rig.policy
    np.testing.assert_array_equal(back.lidar2ego, rig.lidar2ego)
    for a, b in zip(back.cameras, rig.cameras):
        assert a.image_size == b.image_size
        np.testing.assert_array_equal(a.intrinsics, b.intrinsics)
        np.testing.assert_array_equal(a.cam2lidar, b.cam2lidar)
    np.testing.assert_array_equal(back.lidar2img(), rig.lidar2img())
    assert json.loads(path.read_text())["version"] == 1


def test_default_rig_resembles_the_real_nuscenes_rig(frame):
    rig = nuscenes_default_rig()
    real = static_rig(frame)
    assert rig.names == list(NUSCENES_CAMERAS)
    np.testing.assert_allclose(rig.lidar2ego, real.lidar2ego, atol=0.05)
    for ours, theirs in zip(rig.cameras, real.cameras):
        axis_ours, axis_theirs = ours.cam2lidar[:3, 2], theirs.cam2lidar[:3, 2]
        angle = np.degrees(np.arccos(np.clip(axis_ours @ axis_theirs, -1, 1)))
        assert angle < 2.5, (ours.name, angle)
        assert np.linalg.norm(ours.cam2lidar[:3, 3] - theirs.cam2lidar[:3, 3]) < 0.1, ours.name
        np.testing.assert_allclose(np.diag(ours.intrinsics), np.diag(theirs.intrinsics), rtol=0.01)
        np.testing.assert_allclose(ours.intrinsics[:2, 2], theirs.intrinsics[:2, 2], atol=30)


def test_default_rig_cameras_look_along_their_yaws():
    rig = nuscenes_default_rig()
    ego_yaw = {
        "CAM_FRONT": 0,
        "CAM_FRONT_RIGHT": -55,
        "CAM_FRONT_LEFT": 55,
        "CAM_BACK": 180,
        "CAM_BACK_LEFT": 110,
        "CAM_BACK_RIGHT": -110,
    }
    for cam in rig.cameras:
        axis = (rig.lidar2ego @ cam.cam2lidar)[:3, 2]
        np.testing.assert_allclose(axis, rz(ego_yaw[cam.name]) @ [1, 0, 0], atol=1e-12)
    # A point 10 m ahead of the ego lands in CAM_FRONT's network input, near the centre column.
    p_lidar = rigid_inverse(rig.lidar2ego) @ [10.0, 0.0, 1.5, 1.0]
    u, v, d, _ = rig.lidar2img()[0] @ p_lidar
    assert d > 0 and abs(u / d - 816 * 0.44) < 1 and 0 <= v / d < 256


def test_preprocessor_of_the_rig_uses_its_sizes_and_policy():
    pre = nuscenes_default_rig().preprocessor()
    assert pre.buffer.shape == (1, 6, 3, 256, 704)
    np.testing.assert_array_equal(pre.augmentation_matrices(), nuscenes_default_rig().augmentation_matrices())


def _camera(**over):
    base = dict(
        name="CAM",
        intrinsics=np.array([[1000.0, 0, 800], [0, 1000, 450], [0, 0, 1]]),
        cam2lidar=np.eye(4),
        image_size=(900, 1600),
    )
    base.update(over)
    return Camera(**base)


def _tilted(deg_error):
    m = np.eye(4)
    m[0, 0] += deg_error
    return m


def _reflection():
    m = np.eye(4)
    m[2, 2] = -1.0
    return m


BAD_RIGS = [
    (lambda: Rig([]), "cameras: expected a non-empty list of Camera, got []"),
    (lambda: Rig([_camera(), "CAM"]), "cameras[1]: expected a Camera, got str"),
    (
        lambda: Rig([_camera(), _camera(name="B"), _camera(name="C", cam2lidar=_tilted(0.03))]),
        "cameras[2].cam2lidar: rotation is not orthonormal (|RᵀR − I| = 0.0609, expected <= 1e-06)",
    ),
    (
        lambda: Rig([_camera(cam2lidar=_reflection())]),
        "cameras[0].cam2lidar: rotation is a reflection (det R = -1, expected +1)",
    ),
    (lambda: Rig([_camera(cam2lidar=np.eye(3))]), "cameras[0].cam2lidar: expected shape [4, 4], got [3, 3]"),
    (
        lambda: Rig([_camera(cam2lidar=np.diag([1, 1, 1, 2.0]))]),
        "cameras[0].cam2lidar: expected last row [0, 0, 0, 1], got [0.0, 0.0, 0.0, 2.0]",
    ),
    (lambda: Rig([_camera(cam2lidar=np.full((4, 4), np.nan))]), "cameras[0].cam2lidar: expected finite values"),
    (
        lambda: Rig([_camera(intrinsics=np.diag([1000.0, -1000.0, 1.0]))]),
        "cameras[0].intrinsics: expected positive focal lengths, got fx = 1000, fy = -1000",
    ),
    (
        lambda: Rig([_camera(intrinsics=np.diag([1000.0, 1000.0, 2.0]))]),
        "cameras[0].intrinsics: expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]]",
    ),
    (lambda: Rig([_camera(intrinsics=[[1, 2], [3, 4]])]), "cameras[0].intrinsics: expected shape [3, 3], got [2, 2]"),
    (
        lambda: Rig([_camera(image_size=(900, 0))]),
        "cameras[0].image_size: expected two positive ints (H, W), got (900, 0)",
    ),
    (
        lambda: Rig([_camera(image_size=(900.0, 1600))]),
        "cameras[0].image_size: expected two positive ints (H, W), got (900.0, 1600)",
    ),
    (lambda: Rig([_camera(name="")]), "cameras[0].name: expected a non-empty string, got ''"),
    (
        lambda: Rig([_camera(name="A"), _camera(name="B"), _camera(name="A")]),
        "cameras[2].name: 'A' is already the name of cameras[0]",
    ),
    (
        lambda: Rig([_camera()], input_size=(256, -704)),
        "input_size: expected two positive ints (H, W), got (256, -704)",
    ),
    (lambda: Rig([_camera()], lidar2ego=_tilted(0.5)), "lidar2ego: rotation is not orthonormal"),
    (
        lambda: Camera.from_ego("CAM_X", np.eye(3), _reflection(), np.eye(4), (9, 16)),
        "CAM_X.cam2ego: rotation is a reflection",
    ),
]


@pytest.mark.parametrize("make, message", BAD_RIGS, ids=[m for _, m in BAD_RIGS])
def test_bad_rig_raises_naming_the_field(make, message):
    with pytest.raises(ValueError) as err:
        make()
    assert str(err.value).startswith(message), str(err.value)


BAD_JSON = [
    (lambda d: d.pop("lidar2ego"), "lidar2ego: expected this key, missing"),
    (lambda d: d.update(version=2), "version: expected 1, got 2"),
    (lambda d: d.update(format="other"), "format: expected \"sparse4d-edge/rig\", got 'other'"),
    (
        lambda d: d["cameras"][3].update(intrinsic=[]),
        "cameras[3].intrinsic: unknown key (expected only ['cam2lidar', 'image_size', 'intrinsics', 'name'])",
    ),
    (
        lambda d: d["cameras"][4].update(cam2lidar=[[1, 0], [0, 1]]),
        "cameras[4].cam2lidar: expected a list of 4 items (4x4 rigid transform, rows, metres), got 2 items",
    ),
    (lambda d: d["cameras"][5].update(intrinsics="K"), "cameras[5].intrinsics: expected a list, got 'K'"),
    (
        lambda d: d["crop_policy"].update(bot_pct_lim=[0.0, 2.0]),
        "crop_policy.bot_pct_lim[1]: expected a number < 1 (a fraction in [0, 1)), got 2.0",
    ),
]


@pytest.mark.parametrize("corrupt, message", BAD_JSON, ids=[m for _, m in BAD_JSON])
def test_bad_rig_json_raises_naming_the_field(tmp_path, corrupt, message):
    d = nuscenes_default_rig().to_dict()
    corrupt(d)
    path = tmp_path / "rig.json"
    path.write_text(json.dumps(d))
    with pytest.raises(InputError) as err:  # file and field named (runtime/schemas/rig.schema.json)
        Rig.from_json(path)
    assert str(err.value) == f"{path}: {message}" and err.value.file == str(path)


# -- Rig.from_nuscenes: the calibration of an mmdet3d / Sparse4D info ---------------------------------


def _worst_center_2d_error(frame, source_lidar2img) -> float:
    """The largest distance (source pixels) from a cam_instances center_2d to the nearest GT centre projected
    through source_lidar2img [6, 4, 4] (NUSCENES_CAMERAS order) among those in front of the camera."""
    centres = np.array([inst["bbox_3d"][:3] for inst in frame["instances"]])
    hom = np.concatenate([centres, np.ones((len(centres), 1))], axis=1)
    worst = 0.0
    for k, name in enumerate(NUSCENES_CAMERAS):
        p = hom @ source_lidar2img[k].T
        uv = p[:, :2] / p[:, 2:3]
        for ci in frame["cam_instances"][name]:
            err = np.linalg.norm(uv - np.array(ci["center_2d"]), axis=1)
            worst = max(worst, float(err[p[:, 2] > 0.1].min()))
    return worst


def _older_info(frame) -> dict:
    """The keyframe in the older mmdet3d / Sparse4D info layout (cams, sensor2lidar_*, lidar2ego quaternion)."""
    from runtime.geometry import rotation_to_quaternion

    lidar2ego = np.array(frame["lidar2ego"])
    cams = {}
    for name in NUSCENES_CAMERAS:
        cam2lidar = np.linalg.inv(np.array(frame["cameras"][name]["lidar2cam"]))
        cams[name] = {
            "data_path": frame["cameras"][name]["img_path"],
            "cam_intrinsic": frame["cameras"][name]["cam2img"],
            "sensor2lidar_rotation": cam2lidar[:3, :3].tolist(),
            "sensor2lidar_translation": cam2lidar[:3, 3].tolist(),
        }
    return {
        "cams": cams,
        "lidar2ego_rotation": rotation_to_quaternion(lidar2ego[:3, :3]).tolist(),
        "lidar2ego_translation": lidar2ego[:3, 3].tolist(),
    }


def test_from_nuscenes_v11_info_reproduces_center_2d_of_the_real_keyframe(frame):
    rig = Rig.from_nuscenes(FRAME, input_size=(256, 704))
    assert rig.names == list(NUSCENES_CAMERAS) and all(c.image_size == (900, 1600) for c in rig.cameras)
    assert rig.source_lidar2img().dtype == np.float64 and rig.lidar2ego.dtype == np.float64
    assert sum(len(v) for v in frame["cam_instances"].values()) == 84
    assert _worst_center_2d_error(frame, rig.source_lidar2img()) < 0.01
    errs = [max_relative_error(rig.lidar2img()[k], independent_lidar2img(frame, n)) for k, n in enumerate(rig.names)]
    assert max(errs) < 1e-6, errs
    np.testing.assert_array_equal(rig.lidar2ego, np.array(frame["lidar2ego"]))


def test_from_nuscenes_older_info_layout_gives_the_same_projection(frame):
    rig = Rig.from_nuscenes(_older_info(frame), input_size=(256, 704))
    assert _worst_center_2d_error(frame, rig.source_lidar2img()) < 0.01
    errs = [max_relative_error(rig.lidar2img()[k], independent_lidar2img(frame, n)) for k, n in enumerate(rig.names)]
    assert max(errs) < 1e-6, errs
    np.testing.assert_allclose(rig.lidar2ego, np.array(frame["lidar2ego"]), atol=1e-6)


def test_from_nuscenes_without_lidar2cam_uses_the_static_cam2ego_calibration(frame):
    info = json.loads(json.dumps(frame))
    for cam in info["cameras"].values():
        del cam["lidar2cam"]
    rig = Rig.from_nuscenes(info, input_size=(256, 704))
    np.testing.assert_allclose(rig.lidar2img(), static_rig(frame).lidar2img(), rtol=0, atol=1e-9)


def test_from_nuscenes_takes_camera_sizes_from_the_info_or_the_argument(frame):
    info = json.loads(json.dumps(frame))
    info["cameras"]["CAM_BACK"].update(height=450, width=800)
    rig = Rig.from_nuscenes(info, image_size=(1080, 1920))
    assert [c.image_size for c in rig.cameras] == [(1080, 1920)] * 3 + [(450, 800)] + [(1080, 1920)] * 2


def _v11_info() -> dict:
    """A hand-made v1.1 info: two cameras looking along lidar +y and +x."""
    k = [[1000.0, 0.0, 800.0], [0.0, 1000.0, 450.0], [0.0, 0.0, 1.0]]
    lidar2cam = [[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
    side = [[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
    return {
        "lidar_points": {"lidar2ego": np.eye(4).tolist()},
        "images": {"A": {"cam2img": k, "lidar2cam": lidar2cam}, "B": {"cam2img": k, "lidar2cam": side}},
    }


def test_from_nuscenes_accepts_images_and_lidar_points_of_mmdet3d_v11():
    rig = Rig.from_nuscenes(_v11_info(), cameras=("B", "A"))
    assert rig.names == ["B", "A"] and rig.input_size is None
    # A point 10 m along lidar +y is straight ahead of camera A: its principal point.
    u, v, d, _ = rig.source_lidar2img()[1] @ [0.0, 10.0, 0.0, 1.0]
    assert (u / d, v / d, d) == (800.0, 450.0, 10.0)


def _edit(path: list, value):
    def apply(info):
        node = info
        for key in path[:-1]:
            node = node[key]
        if value is KeyError:
            del node[path[-1]]
        else:
            node[path[-1]] = value
        return info

    return apply


BAD_INFOS = [
    (_edit(["images"], None), "cameras: expected the cameras of an mmdet3d info"),
    (_edit(["images", "A"], KeyError), "images.A: expected this camera's calibration, got None (cameras ['B'])"),
    (
        _edit(["images", "A", "cam2img"], [[1.0, 0.0], [0.0, 1.0]]),
        "images.A.cam2img: expected shape [3, 3], got [2, 2]",
    ),
    (_edit(["images", "A", "cam2img"], KeyError), "images.A.cam2img: expected shape [3, 3], missing"),
    (
        _edit(["images", "B", "lidar2cam"], np.diag([1.0, 1.0, -1.0, 1.0]).tolist()),
        "images.B.lidar2cam: rotation is a reflection",
    ),
    (_edit(["images", "B", "lidar2cam"], KeyError), "images.B.lidar2cam: expected shape [4, 4] (or a cam2ego"),
    (_edit(["images", "A", "height"], 0), "images.A.height/width: expected two positive ints (H, W), got (0, None)"),
    (_edit(["lidar_points"], KeyError), "lidar2ego: expected shape [4, 4] (v1.1: at the top level or in lidar_points"),
    (_edit(["lidar_points", "lidar2ego"], [[1.0]]), "lidar_points.lidar2ego: expected shape [4, 4], got [1, 1]"),
    (lambda info: {"data_list": [info]}, "data_list: expected one frame's info, got a whole infos file"),
]


@pytest.mark.parametrize("corrupt, message", BAD_INFOS, ids=[m for _, m in BAD_INFOS])
def test_bad_nuscenes_info_raises_naming_the_field(corrupt, message):
    with pytest.raises(InputError) as err:
        Rig.from_nuscenes(corrupt(_v11_info()), cameras=("A", "B"))
    assert str(err.value).startswith(message), str(err.value)


def test_bad_older_info_raises_naming_the_field(frame):
    info = _older_info(frame)
    info["cams"]["CAM_BACK"]["sensor2lidar_translation"] = [1.0, 2.0]
    with pytest.raises(
        InputError, match=r"^cams\.CAM_BACK\.sensor2lidar_translation: expected shape \[3\], got \[2\]$"
    ):
        Rig.from_nuscenes(info)
    info = _older_info(frame)
    info["lidar2ego_rotation"] = [0.0, 0.0, 0.0, 0.0]
    with pytest.raises(InputError, match=r"^lidar2ego_rotation: expected a non-zero quaternion"):
        Rig.from_nuscenes(info)


def test_bad_info_file_is_named_in_the_error(tmp_path):
    path = tmp_path / "info.json"
    path.write_text(json.dumps({"cams": {}, "lidar2ego": np.eye(4).tolist()}))
    with pytest.raises(InputError) as err:
        Rig.from_nuscenes(path)
    assert err.value.file == str(path) and str(err.value).startswith(f"{path}: cams.CAM_FRONT: expected this camera")
    path.write_text("{not json")
    with pytest.raises(InputError, match="expected a JSON info file"):
        Rig.from_nuscenes(path)
    with pytest.raises(FileNotFoundError):
        Rig.from_nuscenes(tmp_path / "absent.json")


# -- input_size left to the engine ----------------------------------------------------------------


def test_rig_without_input_size_refuses_what_needs_one_naming_the_field():
    rig = Rig([_camera()])
    assert rig.input_size is None
    for needs_size in (rig.lidar2img, rig.preprocessor, rig.to_dict):
        with pytest.raises(InputError, match=r"^input_size: expected \(H, W\) of the network input, got None"):
            needs_size()
    sized = rig.with_input_size((128, 352))
    assert sized.input_size == (128, 352) and rig.input_size is None
    assert sized.preprocessor().buffer.shape == (1, 1, 3, 128, 352)


def test_one_intrinsics_rule_for_rigs_and_recordings():
    """runtime.validate.check_intrinsics: the rule of the rig JSON is the one a bag's CameraInfo K meets too."""
    from runtime.validate import check_intrinsics

    good = [[1000.0, 0.0, 800.0], [0.0, 1000.0, 450.0], [0.0, 0.0, 1.0]]
    np.testing.assert_array_equal(check_intrinsics("K", good, "K"), good)
    with pytest.raises(InputError, match=r"^expected positive focal lengths in K, got fx = 0, fy = 1000$"):
        check_intrinsics(None, [[0.0, 0.0, 800.0], [0.0, 1000.0, 450.0], [0.0, 0.0, 1.0]], "K")
    with pytest.raises(InputError, match=r"^expected \[\[fx, s, cx\], \[0, fy, cy\], \[0, 0, 1\]\] in K, got"):
        check_intrinsics(None, [[1000.0, 0.0, 800.0], [0.0, 1000.0, 450.0], [0.0, 0.0, 2.0]], "K")
    with pytest.raises(InputError, match=r"^cameras\[0\]\.intrinsics: expected \[\[fx, s, cx\]"):
        check_intrinsics("cameras[0].intrinsics", [[1000.0, 0.0, 800.0], [5.0, 1000.0, 450.0], [0.0, 0.0, 1.0]])
