import dataclasses
import itertools
import math

import numpy as np
import pytest

from runtime.geometry import rigid_inverse
from runtime.nuscenes_io import CLASS_NAMES
from runtime.rig import Camera, Rig, nuscenes_default_rig
from runtime.session import Frame
from runtime.sim.world import (
    ASPHALT,
    CLASS_LWH,
    EGO_SPEED,
    EXPOSURE,
    MAX_RANGE,
    PALETTE,
    SUN_ELEVATION_DEG,
    Road,
    SyntheticFrame,
    SyntheticObject,
    SyntheticScene,
    iter_synthetic_sequence,
    make_scene,
    render_views,
    synthetic_sequence,
)
from runtime.validate import check_pose, check_timestamp

DT = 0.5


@pytest.fixture(scope="module")
def rig():
    return nuscenes_default_rig()


@pytest.fixture(scope="module")
def frames(rig):
    return synthetic_sequence(rig, num_frames=6, dt=DT, seed=0)


def _shade_of(pixel, color) -> float | None:
    """k if pixel is color scaled by k (within rounding and antialiasing), else None."""
    p, c = np.asarray(pixel, dtype=np.float64), np.asarray(color, dtype=np.float64)
    k = float(p @ c / (c @ c))
    return k if np.abs(p - k * c).max() <= 3.0 else None


def _centres_global(frame: SyntheticFrame) -> np.ndarray:
    b = frame.boxes_lidar
    return b[:, :3] @ frame.lidar2global[:3, :3].T + frame.lidar2global[:3, 3]


def test_same_seed_gives_bitwise_identical_frames(rig):
    a = synthetic_sequence(rig, num_frames=2, seed=3)
    b = list(iter_synthetic_sequence(rig, num_frames=2, seed=3))
    for fa, fb in zip(a, b):
        assert all(np.array_equal(x, y) for x, y in zip(fa.images, fb.images))
        assert fa.timestamp == fb.timestamp
        assert np.array_equal(fa.ego2global, fb.ego2global)
        assert np.array_equal(fa.boxes_lidar, fb.boxes_lidar)
        assert np.array_equal(fa.labels, fb.labels)


def test_different_seeds_give_different_scenes(rig):
    a = synthetic_sequence(rig, num_frames=1, seed=0)[0]
    b = synthetic_sequence(rig, num_frames=1, seed=1)[0]
    assert not np.array_equal(a.ego2global, b.ego2global)
    assert not np.array_equal(a.boxes_lidar, b.boxes_lidar)
    for ia, ib in zip(a.images, b.images):
        assert (ia != ib).any(axis=2).mean() > 0.05


def test_timestamps_are_float64_near_1_5e9_and_step_by_dt(rig):
    seq = synthetic_sequence(rig, num_frames=5, dt=0.25, seed=0)
    ts = np.array([f.timestamp for f in seq])
    for f in seq:
        assert isinstance(f.timestamp, float)
        assert check_timestamp(f.timestamp) == f.timestamp
    assert 1.4e9 < ts[0] < 1.7e9
    np.testing.assert_allclose(ts - ts[0], 0.25 * np.arange(5), rtol=0, atol=1e-6)
    assert (np.diff(ts) > 0).all()


def test_images_are_uint8_bgr_at_each_cameras_source_size():
    base = nuscenes_default_rig()
    small = base.cameras[0]
    intr = small.intrinsics.copy()
    intr[:2] *= 0.4
    cams = [
        Camera("BIG", base.cameras[0].intrinsics, small.cam2lidar, (900, 1600)),
        Camera("SMALL", intr, base.cameras[3].cam2lidar, (360, 640)),
    ]
    custom = Rig(cams, input_size=(256, 704), lidar2ego=base.lidar2ego)
    f = synthetic_sequence(custom, num_frames=1, num_objects=4)[0]
    assert [im.shape for im in f.images] == [(900, 1600, 3), (360, 640, 3)]
    assert all(im.dtype == np.uint8 and im.flags["C_CONTIGUOUS"] for im in f.images)
    assert f.boxes_lidar.shape == (4, 10) and f.boxes_lidar.dtype == np.float64
    assert f.labels.shape == (4,) and f.labels.dtype == np.int64


def test_default_rig_gives_six_1600x900_views(frames):
    for f in frames:
        assert len(f.images) == 6
        assert all(im.shape == (900, 1600, 3) and im.dtype == np.uint8 for im in f.images)


def test_lidar2global_is_ego2global_times_the_rigs_lidar2ego(rig, frames):
    for f in frames:
        assert f.ego2global.dtype == np.float64 and f.lidar2global.dtype == np.float64
        check_pose("ego2global", f.ego2global)
        np.testing.assert_array_equal(f.lidar2global, f.ego2global @ rig.lidar2ego)
        assert f.ego2global[2, 3] == 0.0  # the ego origin is on the ground


def test_ego_drives_forward_at_5_m_per_s_on_a_gentle_curve(frames):
    pos = np.array([f.ego2global[:2, 3] for f in frames])
    yaw = np.array([math.atan2(f.ego2global[1, 0], f.ego2global[0, 0]) for f in frames])
    step = np.diff(pos, axis=0)
    np.testing.assert_allclose(np.linalg.norm(step, axis=1) / DT, EGO_SPEED, rtol=0.01)
    forward = np.stack([np.cos(yaw[:-1]), np.sin(yaw[:-1])], axis=1)
    assert ((step * forward).sum(axis=1) > 0.99 * np.linalg.norm(step, axis=1)).all()
    turn = np.abs(np.diff(np.unwrap(yaw)))
    assert turn.max() > 1e-3 and turn.max() < 0.05
    assert np.abs(pos[0]).max() > 100.0  # nuScenes-like global coordinates, not the origin


def test_to_frame_carries_images_timestamp_and_lidar2global(frames):
    f = frames[1]
    fr = f.to_frame()
    assert isinstance(fr, Frame)
    assert fr.images is f.images
    assert fr.timestamp == f.timestamp and fr.lidar2img is None
    np.testing.assert_array_equal(fr.lidar2global, f.lidar2global)


def test_gt_box_centres_project_onto_their_objects_shaded_colour(rig, frames):
    l2i = rig.source_lidar2img()
    total_candidates = total_hits = 0
    for f in frames:
        hits = 0
        for box, obj in zip(f.boxes_lidar, f.objects):
            for k, img in enumerate(f.images):
                h = l2i[k] @ np.append(box[:3], 1.0)
                if h[2] < 1.0:
                    continue
                u, v = int(h[0] / h[2]), int(h[1] / h[2])
                if not (0 <= u < img.shape[1] and 0 <= v < img.shape[0]):
                    continue
                total_candidates += 1
                k_shade = _shade_of(img[v, u], obj.color_bgr)
                if k_shade is not None and 0.3 <= k_shade <= 1.02:
                    hits += 1
        assert hits >= 1
        total_hits += hits
    # Only occlusion by a nearer object may hide a centre.
    assert total_hits >= 0.7 * total_candidates


def test_objects_move_by_velocity_times_dt_in_global_coordinates(frames):
    objects = frames[0].objects
    velocity = np.array([o.velocity for o in objects])
    moving = np.linalg.norm(velocity, axis=1) > 0
    assert moving.any() and not moving.all()  # some move, some are static
    for a, b in itertools.pairwise(frames):
        np.testing.assert_allclose(_centres_global(b) - _centres_global(a), velocity * DT, atol=1e-9)
    np.testing.assert_allclose(_centres_global(frames[0])[:, :2], [o.start_xy for o in objects], atol=1e-9)


def test_box_velocity_and_yaw_are_the_objects_rotated_into_the_lidar_frame(frames):
    for f in frames:
        r = f.lidar2global[:3, :3]
        for box, obj in zip(f.boxes_lidar, f.objects):
            np.testing.assert_allclose(r @ box[7:10], obj.velocity, atol=1e-9)
            heading = r @ np.array([math.cos(box[6]), math.sin(box[6]), 0.0])
            np.testing.assert_allclose(heading[:2], [math.cos(obj.yaw), math.sin(obj.yaw)], atol=1e-9)
            assert -math.pi <= box[6] <= math.pi
    moving = [i for i, o in enumerate(frames[0].objects) if o.speed > 0]
    # The lidar frame is turned against the global one: the rotation is not a no-op.
    assert not np.allclose(frames[0].boxes_lidar[moving, 7:9], [frames[0].objects[i].velocity[:2] for i in moving])


def test_boxes_sit_on_the_ground_with_length_at_index_3(frames):
    f = frames[0]
    np.testing.assert_allclose(_centres_global(f)[:, 2], f.boxes_lidar[:, 5] / 2, atol=1e-9)
    np.testing.assert_allclose(f.boxes_lidar[:, 3:6], [o.size_lwh for o in f.objects])
    for box, label in zip(f.boxes_lidar, f.labels):
        nominal = CLASS_LWH[CLASS_NAMES[label]]
        np.testing.assert_allclose(box[3:6], nominal, rtol=0.1)
        if CLASS_NAMES[label] in ("car", "truck", "bus", "trailer", "bicycle", "motorcycle", "barrier"):
            assert box[3] > box[4]


def test_labels_are_class_indices_and_colours_come_from_a_shared_palette(frames):
    f = frames[0]
    assert ((f.labels >= 0) & (f.labels < len(CLASS_NAMES))).all()
    np.testing.assert_array_equal(f.labels, [o.label for o in f.objects])
    colors = [o.color_bgr for o in f.objects]
    assert set(colors) <= set(PALETTE)
    assert len(set(colors)) < len(colors)  # 12 objects, 10 colours: colour does not identify an object
    assert len(set(colors)) >= 3
    assert all(max(c) - min(c) > 120 for c in colors)  # saturated: never the grey of road or sky


def test_ten_or_more_objects_cover_all_ten_classes(frames):
    assert sorted(set(frames[0].labels.tolist())) == list(range(len(CLASS_NAMES)))


def test_seed_draws_the_sun_and_exposure_of_the_scene():
    times = np.arange(2) * DT
    looks = {(make_scene(seed, 3, times).light, make_scene(seed, 3, times).exposure) for seed in range(4)}
    assert len(looks) == 4
    for light, exposure in looks:
        assert abs(np.linalg.norm(light) - 1.0) < 1e-9
        assert (
            math.radians(SUN_ELEVATION_DEG[0]) - 1e-9
            <= math.asin(light[2])
            <= math.radians(SUN_ELEVATION_DEG[1]) + 1e-9
        )
        assert EXPOSURE[0] <= exposure <= EXPOSURE[1]


def test_exposure_scales_every_pixel(rig):
    times = np.arange(1) * DT
    scene = dataclasses.replace(make_scene(2, 4, times), exposure=1.0)
    pose = np.eye(4)
    pose[:3, 3] = [*scene.road.origin_xy, 1.84]
    bright = render_views(rig, scene, pose, 0.0)[0].astype(np.float64)
    dark = render_views(rig, dataclasses.replace(scene, exposure=0.5), pose, 0.0)[0].astype(np.float64)
    assert np.abs(dark - 0.5 * bright).max() <= 1.0


def test_objects_start_within_range_of_the_egos_path_and_clear_of_the_ego(frames):
    a, b = frames[0].ego2global[:2, 3], frames[-1].ego2global[:2, 3]
    p = _centres_global(frames[0])[:, :2]
    along = np.clip((p - a) @ (b - a) / ((b - a) @ (b - a)), 0.0, 1.0)
    d = np.linalg.norm(p - (a + along[:, None] * (b - a)), axis=1)  # distance to the path's segment
    assert d.max() <= MAX_RANGE + 1.0
    assert np.linalg.norm(p - a, axis=1).max() > MAX_RANGE * 0.8  # spread out, not all at the start
    for frame in frames:
        ego = rigid_inverse(frame.ego2global) @ np.vstack([_centres_global(frame).T, np.ones(len(frame.objects))])
        half = np.array([o.size_lwh[:2] for o in frame.objects]).max(axis=1) / 2
        # No object centre is inside the ego footprint grown by the object's half size.
        inside = (np.abs(ego[0] - 1.4) < 2.3 + half) & (np.abs(ego[1]) < 0.95 + half)
        assert not inside.any()


def test_first_object_is_a_car_ahead_in_the_ego_lane(frames):
    for f in frames:
        box = f.boxes_lidar[0]
        assert CLASS_NAMES[f.labels[0]] == "car"
        assert 10.0 < box[1] < 30.0 and abs(box[0]) < 1.5  # lidar y is forward, x to the right


def test_empty_street_has_no_boxes_but_is_still_drawn(rig):
    f = synthetic_sequence(rig, num_frames=1, num_objects=0)[0]
    assert f.boxes_lidar.shape == (0, 10) and f.labels.shape == (0,)
    assert f.images[0].std() > 10


def test_front_view_has_sky_above_and_asphalt_below_the_horizon(rig, frames):
    scene = make_scene(0, 12, np.arange(6) * DT)  # the scene of `frames`
    img = frames[0].images[0].astype(int)
    top = img[5, 800]
    assert top[0] > top[2] + 60  # blue sky (BGR)
    # The ego lane just ahead of the car: asphalt at the scene's exposure.
    assert np.abs(img[880, 800] - np.array(ASPHALT) * scene.exposure).max() <= 1.0
    assert scene.exposure < 0.99  # the check above is not the unscaled colour
    # The sky brightens towards the horizon.
    assert img[400, 800].sum() > img[5, 800].sum()


def _one_camera_rig():
    # A camera at the lidar origin looking along lidar +y (x right, z up), 640x480.
    cam2lidar = np.eye(4)
    cam2lidar[:3, :3] = [[1, 0, 0], [0, 0, 1], [0, -1, 0]]
    intr = [[400.0, 0, 320], [0, 400, 240], [0, 0, 1]]
    return Rig([Camera("C", intr, cam2lidar, (480, 640))], input_size=(480, 640))


def test_box_straddling_the_camera_is_clipped_at_the_near_plane_not_mirrored():
    rig = _one_camera_rig()
    lidar2global = np.eye(4)
    lidar2global[2, 3] = 1.5  # the camera looks along global +y from 1.5 m above the ground
    color = (0, 40, 230)
    # From 3 m behind the camera to 3 m ahead, 0.5 to 2.5 m to its right. Unclipped, its rear
    # corners would project to u = 320 - 400 x / 3 < 260, on the left.
    box = SyntheticObject(
        label=1, size_lwh=(6.0, 2.0, 2.0), color_bgr=color, start_xy=(1.5, 0.0), yaw=math.pi / 2, speed=0.0
    )
    road = Road(origin_xy=(0.0, -10.0), heading=math.pi / 2)
    img = render_views(rig, SyntheticScene(road, (box,)), lidar2global, 0.0)[0].astype(np.float64)
    c = np.array(color, dtype=np.float64)
    k = img @ c / (c @ c)
    ours = (np.abs(img - k[..., None] * c).max(axis=2) <= 3.0) & (k > 0.3)
    assert ours[:, 400:].mean() > 0.6  # the box fills most of the right side
    assert not ours[:, :310].any()  # nothing mirrored to the left


def test_bad_arguments_are_refused_with_the_field_name(rig):
    with pytest.raises(ValueError, match="num_frames"):
        synthetic_sequence(rig, num_frames=0)
    with pytest.raises(ValueError, match="dt"):
        synthetic_sequence(rig, dt=0.0)
    with pytest.raises(ValueError, match="num_objects"):
        synthetic_sequence(rig, num_objects=-1)
    with pytest.raises(TypeError, match="rig"):
        synthetic_sequence("rig.json")
    with pytest.raises(ValueError, match="dt"):
        iter_synthetic_sequence(rig, dt=float("nan"))  # at the call, not at the first frame
