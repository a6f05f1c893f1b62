import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from runtime.draw import (
    EDGES,
    MOSAIC_MAX_WIDTH,
    NUSCENES_LAYOUT,
    bev_label_boxes,
    box_corners,
    draw_bev,
    draw_cameras,
    in_view,
    mosaic,
    project_edges,
    render_frame,
    track_color,
    write_video,
)
from runtime.geometry import rigid_inverse
from runtime.rig import NUSCENES_CAMERAS, Camera, Rig, nuscenes_default_rig

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(__file__).resolve().parents[2] / "shared"
DEMO = SHARED / "data" / "nuscenes_demo"


def test_corners_put_box_index_3_along_the_heading():
    box = np.array([[10.0, 5.0, 1.0, 4.0, 2.0, 1.5, 0.0, 0, 0, 0]])
    c = box_corners(box)[0]
    assert c.shape == (8, 3)
    np.testing.assert_allclose(sorted(set(c[:, 0].round(9))), [8.0, 12.0])
    np.testing.assert_allclose(sorted(set(c[:, 1].round(9))), [4.0, 6.0])
    np.testing.assert_allclose(sorted(set(c[:, 2].round(9))), [0.25, 1.75])  # gravity centre
    box[0, 6] = np.pi / 2
    c = box_corners(box)[0]
    np.testing.assert_allclose(sorted(set(c[:, 1].round(9))), [3.0, 7.0])
    np.testing.assert_allclose(c[[0, 1, 4, 5], 1], 7.0)  # the front face looks along +y


def test_track_colours_are_stable_and_neighbours_differ():
    assert track_color(7) == track_color(7) == track_color(np.int64(7))
    assert track_color(0) == (38, 38, 255)
    colors = [track_color(i) for i in range(20)]
    assert len(set(colors)) == 20
    assert min(np.abs(np.subtract(a, b)).sum() for a, b in zip(colors, colors[1:])) > 100


def _front_camera_rig():
    # A camera at the lidar origin looking along lidar +y (x right, z up).
    cam2lidar = np.eye(4)
    cam2lidar[:3, :3] = [[1, 0, 0], [0, 0, 1], [0, -1, 0]]
    intr = [[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]
    return Rig([Camera("C", intr, cam2lidar, (480, 640))], input_size=(480, 640))


def test_edges_behind_the_camera_are_clipped_or_skipped():
    l2i = _front_camera_rig().source_lidar2img()[0]
    behind = box_corners(np.array([[0, -10.0, 0, 4, 2, 1.5, 0, 0, 0, 0]]))[0]
    assert all(e is None for e in project_edges(behind, l2i))
    straddling = box_corners(np.array([[0, 0.5, 0, 1, 6, 1.5, 0, 0, 0, 0]]))[0]  # from y = -2.5 to 3.5
    edges = project_edges(straddling, l2i)
    behind_face = {(1, 2), (5, 6), (1, 5), (2, 6)}  # corners 1, 2, 5, 6 are at y = -2.5
    assert [e is None for e in edges] == [edge in behind_face for edge in EDGES]
    for edge, (a, b) in zip(edges, EDGES):
        if edge is not None:
            assert np.isfinite(edge).all()
            if (a in (1, 2, 5, 6)) != (b in (1, 2, 5, 6)):  # clipped at NEAR: far outside the image
                assert np.abs(np.concatenate(edge) - [320, 240, 320, 240]).max() > 1000
    img = np.zeros((480, 640, 3), np.uint8)
    drawn = draw_cameras([img], [l2i], np.array([[0, -10.0, 0, 4, 2, 1.5, 0, 0, 0, 0]]), [(255, 255, 255)])[0]
    assert not drawn.any() and not img.any()
    drawn = draw_cameras([img], [l2i], np.array([[0, 0.5, 0, 1, 6, 1.5, 0, 0, 0, 0]]), [(255, 255, 255)])[0]
    assert drawn.any()


def test_box_ahead_is_drawn_in_its_colour_where_it_projects():
    l2i = _front_camera_rig().source_lidar2img()[0]
    box = np.array([[0.0, 10.0, 0.0, 2.0, 2.0, 2.0, 0, 0, 0, 0]])
    drawn = draw_cameras([np.zeros((480, 640, 3), np.uint8)], [l2i], box, [(0, 0, 255)], thickness=3)[0]
    # Nearest face is 1 m x 2 m at 9 m: x in 320 +- 500 * 1 / 9, a vertical edge at x = 264.
    assert tuple(drawn[240, 264]) == (0, 0, 255)
    assert not drawn[:, :200].any()


def test_bev_draws_a_box_right_of_centre_for_positive_lidar_x():
    bev = draw_bev(np.array([[20.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0, 0, 0, 0]]), [(0, 0, 255)], size_px=600, range_m=60.0)
    red = (bev[..., 2] == 255) & (bev[..., 0] == 0) & (bev[..., 1] == 0)
    ys, xs = np.nonzero(red)
    assert len(xs) > 20
    assert 300 + 20 * 5 - 15 < xs.mean() < 300 + 20 * 5 + 15 and abs(ys.mean() - 300) < 10


def test_video_round_trip(tmp_path):
    frames = [np.full((64, 96, 3), v, np.uint8) for v in (0, 120, 240)]
    path = tmp_path / "out.mp4"
    assert write_video(frames, path, fps=5) == 3
    cap = cv2.VideoCapture(str(path))
    read = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        read.append(f)
    cap.release()
    assert len(read) == 3 and read[0].shape == (64, 96, 3)
    assert abs(float(read[2].mean()) - 240) < 10


def test_video_rejects_frames_of_another_size(tmp_path):
    with pytest.raises(
        ValueError, match=r"frames\[1\]: expected size \(W, H\) = \(96, 64\) as frames\[0\], got \(64, 64\)"
    ):
        write_video([np.zeros((64, 96, 3), np.uint8), np.zeros((64, 64, 3), np.uint8)], tmp_path / "x.mp4")


def test_cli_help_and_render_and_video(tmp_path):
    help_ = subprocess.run(
        [sys.executable, "-m", "runtime.apps.visualize", "--help"], cwd=REPO, capture_output=True, text=True
    )
    assert help_.returncode == 0 and "render" in help_.stdout and "video" in help_.stdout
    rig = nuscenes_default_rig()
    rig.to_json(tmp_path / "rig.json")
    images = []
    for i in range(6):
        p = tmp_path / f"cam{i}.png"
        cv2.imwrite(str(p), np.full((900, 1600, 3), 40 * i, np.uint8))
        images.append(str(p))
    np.savez(
        tmp_path / "boxes.npz",
        boxes=np.array([[0.0, 12.0, 0.0, 4.0, 2.0, 1.5, 1.57, 0, 0, 0]]),
        track_ids=np.array([3]),
    )
    out = tmp_path / "frame.png"
    cmd = [
        sys.executable,
        "-m",
        "runtime.apps.visualize",
        "render",
        "--rig",
        str(tmp_path / "rig.json"),
        "--images",
        *images,
        "--boxes",
        str(tmp_path / "boxes.npz"),
        "--out",
        str(out),
    ]
    run = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    # 582 px tiles, the widest whose mosaic fits 2400 px: 3 * 582 + 2 * 327 (the BEV as tall as two rows)
    assert cv2.imread(str(out)).shape == (2 * 327, 3 * 582 + 2 * 327, 3)
    run = subprocess.run(
        [sys.executable, "-m", "runtime.apps.visualize", "video", "--out", str(tmp_path / "v.mp4"), str(out), str(out)],
        cwd=REPO,
        capture_output=True,
        text=True,
    )
    assert run.returncode == 0 and "wrote 2 frames" in run.stdout, run.stderr


# --- the real keyframe ---


@pytest.fixture(scope="module")
def keyframe():
    if not DEMO.is_dir():
        pytest.skip(f"shared demo keyframe absent: {DEMO}")
    frame = json.loads((DEMO / "frame.json").read_text())
    rig = Rig(
        [
            Camera(
                n,
                frame["cameras"][n]["cam2img"],
                rigid_inverse(np.array(frame["cameras"][n]["lidar2cam"])),
                (900, 1600),
            )
            for n in NUSCENES_CAMERAS
        ],
        input_size=(256, 704),
    )
    images = [cv2.imread(str(DEMO / frame["cameras"][n]["img_path"]), cv2.IMREAD_COLOR) for n in NUSCENES_CAMERAS]
    boxes = np.array([i["bbox_3d"] + [0.0, 0.0, 0.0] for i in frame["instances"]])
    labels = np.array([i["bbox_label_3d"] for i in frame["instances"]])
    return frame, rig, images, boxes, labels


def _visible_cars(frame, rig, boxes, labels):
    """(camera index, box index) of GT cars wholly in front of and inside a camera image."""
    car = frame["categories"]["car"]
    l2i = rig.source_lidar2img()
    found = []
    for k in range(6):
        for j in np.flatnonzero(labels == car):
            corners = np.concatenate([box_corners(boxes[j : j + 1])[0], np.ones((8, 1))], axis=1) @ l2i[k].T
            if (corners[:, 2] > 1).all():
                uv = corners[:, :2] / corners[:, 2:3]
                if (uv > 5).all() and (uv[:, 0] < 1595).all() and (uv[:, 1] < 895).all():
                    found.append((k, j))
    return found


def test_keyframe_render_draws_gt_cars_in_their_colour(tmp_path, keyframe):
    frame, rig, images, boxes, labels = keyframe
    ids = np.arange(len(boxes))
    out_png = tmp_path / "frame.png"
    mosaic = render_frame(images, rig.source_lidar2img(), boxes, ids, labels, out_png, rig.names)
    assert out_png.stat().st_size > 200_000
    back = cv2.imread(str(out_png))
    np.testing.assert_array_equal(back, mosaic)
    bare = render_frame(images, rig.source_lidar2img(), boxes[:0], None, None, None, rig.names)
    assert (np.abs(mosaic.astype(int) - bare).sum(axis=2) > 60).mean() > 0.01

    cars = _visible_cars(frame, rig, boxes, labels)
    assert len(cars) >= 5, cars
    l2i = rig.source_lidar2img()
    # Alone, every edge of every visible car carries its track colour at its midpoint.
    for k, j in cars:
        color = track_color(j)
        alone = draw_cameras([images[k]], l2i[k : k + 1], boxes[j : j + 1], [color], thickness=3)[0]
        mids = [np.round((p + q) / 2).astype(int) for p, q in project_edges(box_corners(boxes[j : j + 1])[0], l2i[k])]
        assert all((alone[v - 1 : v + 2, u - 1 : u + 2] == color).all(axis=2).any() for u, v in mids), (rig.names[k], j)
    # In the PNG (nuScenes layout: two rows of three tiles of width w beside a square BEV as tall as
    # the rows, so w = (width - height) / 3), the nearest visible car's edges are coloured.
    assert back.shape[1] <= 2400
    w, tile_h = (back.shape[1] - back.shape[0]) / 3, back.shape[0] / 2
    k, j = min(cars, key=lambda kj: np.linalg.norm(boxes[kj[1], :2]))
    row, col = next((r, c) for r, cams in enumerate(NUSCENES_LAYOUT) for c, cam in enumerate(cams) if cam == k)
    color = np.array(track_color(j))
    hits = 0
    for p, q in project_edges(box_corners(boxes[j : j + 1])[0], l2i[k]):
        u, v = np.round((p + q) / 2 * w / 1600 + [col * w, row * tile_h]).astype(int)
        patch = back[v - 2 : v + 3, u - 2 : u + 3].astype(int)
        hits += bool((np.abs(patch - color).sum(axis=2) < 90).any())
    assert hits >= len(EDGES) - 2, (rig.names[k], j, hits)


def test_keyframe_render_as_the_network_sees_it(tmp_path, keyframe):
    frame, rig, images, boxes, labels = keyframe
    # The 704x256 uint8 images the network is fed (before normalisation) with Rig.lidar2img.
    fitted = [cv2.resize(im, (704, 396), interpolation=cv2.INTER_CUBIC)[140:] for im in images]
    mosaic = render_frame(fitted, rig.lidar2img(), boxes, np.arange(len(boxes)), None, tmp_path / "net.png", rig.names)
    assert mosaic.shape == (2 * round(256 * 640 / 704), 3 * 640 + 2 * round(256 * 640 / 704), 3)


def test_boxes_that_cannot_show_in_an_image_are_not_drawn_and_the_others_are():
    # The camera looks along lidar +y with a 640 x 480 image (fx 500): about +-33 degrees across.
    l2i = _front_camera_rig().source_lidar2img()[0]
    boxes = np.array(
        [
            [0, 10.0, 0, 4, 2, 1.5, 0, 0, 0, 0],  # in front, in the image
            [0, -10.0, 0, 4, 2, 1.5, 0, 0, 0, 0],  # behind the camera
            [30.0, 10.0, 0, 4, 2, 1.5, 0, 0, 0, 0],  # in front, far to the right: outside the image
            [0, 0.5, 0, 4, 2, 1.0, 0, 0, 0, 0],  # straddles the camera plane: its clipped edges show
        ]
    )
    np.testing.assert_array_equal(in_view(box_corners(boxes), l2i, (480, 640)), [True, False, False, True])
    blank = np.zeros((480, 640, 3), np.uint8)
    for i, drawn in enumerate([True, False, False, True]):
        (img,) = draw_cameras([blank], l2i[None], boxes[i : i + 1], [(255, 255, 255)])
        assert bool(img.any()) is drawn, f"box {i}"


def test_mosaic_of_six_nuscenes_cameras_is_at_most_2400_px_wide():
    cams = [np.full((900, 1600, 3), 40 * i, np.uint8) for i in range(6)]
    picture = mosaic(cams, np.zeros((800, 800, 3), np.uint8), list(NUSCENES_CAMERAS))
    assert MOSAIC_MAX_WIDTH == 2400 and 2300 < picture.shape[1] <= 2400
    w = (picture.shape[1] - picture.shape[0]) / 3  # three tiles beside a square BEV as tall as the two rows
    assert w == int(w) and abs(picture.shape[0] / 2 - w * 900 / 1600) <= 1
    assert picture[5, int(w) + 200, 0] == 0 and picture[50, int(w) + 200, 0] == 40 * 0  # CAM_FRONT (index 0) tile
    assert picture[picture.shape[0] - 5, int(2.5 * w), 0] == 40 * 4  # CAM_BACK_LEFT, bottom row, right column
    small = mosaic([np.zeros((256, 704, 3), np.uint8)] * 6, np.zeros((800, 800, 3), np.uint8), max_width=1000)
    assert small.shape[1] <= 1000


def _crowded_boxes(n: int = 60, seed: int = 0) -> np.ndarray:
    """n cars in a 16 m x 16 m patch ahead of the ego, as a parking lot or a queue at a junction."""
    rng = np.random.default_rng(seed)
    boxes = np.zeros((n, 10))
    boxes[:, 0] = rng.uniform(-8, 8, n)
    boxes[:, 1] = rng.uniform(5, 21, n)
    boxes[:, 3:6] = [4.5, 1.9, 1.6]
    boxes[:, 6] = rng.uniform(-np.pi, np.pi, n)
    return boxes


def test_bev_track_id_labels_never_overlap_on_a_crowded_street():
    size, range_m = 800, 60.0
    boxes = _crowded_boxes()
    ppm = size / (2 * range_m)
    centres = np.stack([size / 2 + boxes[:, 0] * ppm, size / 2 - boxes[:, 1] * ppm], axis=1)
    texts = [str(100 + i) for i in range(len(boxes))]
    rects = bev_label_boxes(centres, texts, size)
    placed = [r for r in rects if r is not None]
    assert len(rects) == len(boxes) and 20 <= len(placed) < len(boxes)  # crowded: some labels are left out
    for i, a in enumerate(placed):
        assert 0 <= a[0] < a[2] <= size and 0 <= a[1] < a[3] <= size
        for b in placed[i + 1 :]:
            assert a[2] <= b[0] or b[2] <= a[0] or a[3] <= b[1] or b[3] <= a[1], (a, b)
    for (cx, cy), r in zip(centres, rects):  # each label is next to its own box centre
        if r is not None:
            assert r[0] - 16 <= cx <= r[2] + 16 and r[1] - 16 <= cy <= r[3] + 16


def test_bev_writes_each_placed_label_inside_its_box_and_nowhere_else():
    boxes = _crowded_boxes(30, seed=1)
    colour = (255, 0, 255)  # magenta: the footprints are drawn in it too, so look at the labels' text rows only
    plain = draw_bev(boxes, [colour] * len(boxes))
    labelled = draw_bev(boxes, [colour] * len(boxes), track_ids=np.arange(100, 130))
    ppm = 800 / 120.0
    centres = np.stack([400 + boxes[:, 0] * ppm, 400 - boxes[:, 1] * ppm], axis=1)
    rects = [r for r in bev_label_boxes(centres, [str(t) for t in range(100, 130)], 800) if r is not None]
    changed = np.abs(labelled.astype(int) - plain).max(axis=2) > 0
    inside = np.zeros_like(changed)
    for x0, y0, x1, y1 in rects:
        inside[y0:y1, x0:x1] = True
        assert changed[y0:y1, x0:x1].sum() > 10  # the text is there
    assert changed.any() and not (changed & ~inside).any()
