"""The real nuScenes keyframe (../shared/data/nuscenes_demo) through rig JSON, Session and a picture."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="the 256x704 TorchEngine needs the export extra (torch)")

import export
import runtime
from export.weights import deterministic_state_dict
from runtime.draw import render_frame
from runtime.rig import NUSCENES_CAMERAS
from test_rig import FRAME, demo_rig, independent_lidar2img


@pytest.fixture(scope="module")
def keyframe():
    if not FRAME.is_file():
        pytest.skip(f"shared demo keyframe absent: {FRAME}")
    return json.loads(FRAME.read_text())


@pytest.fixture(scope="module")
def session_and_rig(keyframe, tmp_path_factory):
    path = tmp_path_factory.mktemp("rig") / "rig.json"
    demo_rig(keyframe).to_json(path)
    rig = runtime.Rig.from_json(path)
    model = export.build_model(export.Sparse4DConfig())
    export.load_checkpoint(model, deterministic_state_dict(model, seed=0))
    return runtime.Session(export.TorchEngine(model), rig=rig), rig


def test_session_lidar2img_equals_an_independent_computation(keyframe, session_and_rig):
    session, _ = session_and_rig
    assert session.lidar2img.shape == (6, 4, 4) and session.lidar2img.dtype == np.float64
    for k, name in enumerate(NUSCENES_CAMERAS):
        ref = independent_lidar2img(keyframe, name)
        assert np.abs(session.lidar2img[k] - ref).max() / np.abs(ref).max() <= 1e-6


def test_gt_centres_through_the_session_matrices_land_on_center_2d(keyframe, session_and_rig):
    session, _ = session_and_rig
    centres = {i: np.array(inst["bbox_3d"][:3]) for i, inst in enumerate(keyframe["instances"])}
    worst, n = 0.0, 0
    for k, name in enumerate(NUSCENES_CAMERAS):
        for ci in keyframe["cam_instances"][name]:
            # cam_instances and instances share no index; match each 2D entry to the 3D centre that projects there.
            want = np.array(ci["center_2d"]) * 0.44 - [0.0, 140.0]
            proj = [session.lidar2img[k] @ np.r_[c, 1.0] for c in centres.values()]
            px = np.array([p[:2] / p[2] for p in proj if p[2] > 0.1])
            worst = max(worst, float(np.linalg.norm(px - want, axis=1).min()))
            n += 1
    assert n > 50 and worst <= 0.01


@pytest.mark.slow  # the network at full size (256x704, 6 cameras) on torch eager
def test_keyframe_runs_through_the_session_and_renders(keyframe, session_and_rig, tmp_path):
    session, rig = session_and_rig
    root = FRAME.parent
    images = [cv2.imread(str(root / keyframe["cameras"][n]["img_path"].split("/")[-1])) for n in NUSCENES_CAMERAS]
    lidar2global = np.array(keyframe["ego2global"]) @ np.array(keyframe["lidar2ego"])
    result = session.step(
        runtime.Frame(images=images, timestamp=float(keyframe["timestamp"]), lidar2global=lidar2global)
    )
    assert np.isfinite(result.boxes).all() and result.boxes_ego is not None
    gt = np.array([inst["bbox_3d"] for inst in keyframe["instances"]])
    boxes = np.zeros((len(gt), 10))
    boxes[:, :7] = gt[:, [0, 1, 2, 3, 4, 5, 6]]  # (x, y, z, l, w, h, yaw): index 3 is the length
    out = tmp_path / "keyframe_gt.png"  # see it: pytest --basetemp=/tmp/kf
    render_frame(
        [cv2.resize(im, (704, 396))[140:] for im in images],
        session.lidar2img,
        boxes,
        track_ids=np.arange(len(gt)),
        out_png=str(out),
    )
    png = cv2.imread(str(out))
    assert png is not None and png.std() > 10
