import json
from pathlib import Path

import numpy as np
import pytest

from runtime.errors import InputError
from runtime.rig import NUSCENES_CAMERAS, Camera, Rig, nuscenes_default_rig, rigid_inverse, rz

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
