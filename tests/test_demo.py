"""sparse4d-demo (runtime.apps.demo) end to end, in process, at a tiny network size (64x192, 2 frames).

The model comes from the session's export cache (conftest `small_model_dir`, exported once per
test run into `model_cache`); the demo runs point --cache-dir at that root and reuse it.
"""

import contextlib
import io
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from runtime.apps.demo import STAGES, main
from runtime.default_model import SYNTHETIC_ONLY
from runtime.draw import track_color
from runtime.rig import NUSCENES_CAMERAS, Rig, nuscenes_default_rig
from runtime.sim.world import synthetic_sequence

SIZE = "64x192"
KEYFRAME = Path(__file__).resolve().parents[2] / "shared" / "data" / "nuscenes_demo" / "frame.json"
DETECTION_KEYS = {
    "sample_token",
    "translation",
    "size",
    "rotation",
    "velocity",
    "detection_name",
    "detection_score",
    "attribute_name",
}
TRACKING_KEYS = {
    "sample_token",
    "translation",
    "size",
    "rotation",
    "velocity",
    "tracking_name",
    "tracking_score",
    "tracking_id",
}


def run_demo(*argv):
    """(exit code, stdout, stderr) of main(argv)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main([str(a) for a in argv])
    return rc, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def cache(model_cache, small_model_dir):
    """The export cache root holding the 64x192 untrained model (so: slow)."""
    return model_cache


@pytest.fixture(scope="module")
def first(tmp_path_factory, cache):
    out = tmp_path_factory.mktemp("first")
    rc, stdout, stderr = run_demo(
        "--untrained", "--image-size", SIZE, "--frames", 2, "--cache-dir", cache, "--out", out, "--video"
    )
    assert rc == 0, stderr
    return out, stdout


@pytest.fixture(scope="module")
def second(tmp_path_factory, cache, first):
    out = tmp_path_factory.mktemp("second")
    rc, stdout, stderr = run_demo(
        "--untrained",
        "--image-size",
        SIZE,
        "--frames",
        2,
        "--cache-dir",
        cache,
        "--out",
        out,
        "--tracking",
        "official",
        "--save-inputs",
    )
    assert rc == 0, stderr
    return out, stdout


def load(path):
    return json.loads(Path(path).read_text())


def test_run_says_untrained_once_before_it_runs(first):
    _, stdout = first
    lines = stdout.strip().splitlines()
    assert "UNTRAINED" in lines[1] and "--checkpoint" in lines[1]
    assert [line for line in lines if line.startswith("NOTE:")] == [lines[1]]  # printed once
    assert not any("UNTRAINED" in line for line in lines[2:])


def test_runs_reuse_the_cached_export_of_the_same_spec(first, second, small_model_dir):
    for out, stdout in (first, second):
        assert "[export]" not in stdout
        assert f"[cache] reusing the exported model in {small_model_dir}" in stdout
        assert load(out / "summary.json")["model_dir"] == str(small_model_dir)


def test_model_dir_run_imports_no_torch(small_model_dir, tmp_path):
    code = (
        "import sys; sys.modules['torch'] = None\n"  # any torch import now fails
        "from runtime.apps.demo import main\n"
        f"sys.exit(main(['--model-dir', {str(small_model_dir)!r}, '--frames', '1', '--out', {str(tmp_path)!r}]))"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "results_nusc.json").is_file()


def test_json_files_have_every_synthetic_frame_token(first):
    out, _ = first
    for name in ("tracking_nusc.json", "results_nusc.json"):
        doc = load(out / name)
        assert set(doc["results"]) == {"synthetic-000", "synthetic-001"}
        assert doc["meta"]["use_camera"] is True and doc["meta"]["use_lidar"] is False


def test_official_mode_json_entries_carry_the_nuscenes_keys(second):
    out, _ = second
    det = load(out / "results_nusc.json")["results"]
    trk = load(out / "tracking_nusc.json")["results"]
    assert set(det) == set(trk) == {"synthetic-000", "synthetic-001"}
    for token, entries in det.items():
        assert entries, f"no detections for {token} (official mode keeps 300 before the range filter)"
        for e in entries:
            assert set(e) == DETECTION_KEYS and e["sample_token"] == token
            assert len(e["translation"]) == 3 and len(e["rotation"]) == 4 and len(e["velocity"]) == 2
    # Which untrained detections pass the tracking file's filters (class score >= 0.2, class range,
    # no barrier/cone/construction vehicle) depends on the rendered street; the keys are pinned on
    # hand-made results in test_nuscenes_io. Here: whatever is there is well-formed.
    entries = [e for v in trk.values() for e in v]
    for e in entries:
        assert set(e) == TRACKING_KEYS and isinstance(e["tracking_id"], str)


@pytest.mark.parametrize("name", ["frame_000.png", "frame_001.png", "frame_000_gt.png"])
def test_pictures_are_written_and_not_blank(first, name):
    img = cv2.imread(str(first[0] / name), cv2.IMREAD_COLOR)
    assert img is not None
    assert img.shape[0] > 300 and 2000 < img.shape[1] <= 2400 and img.shape[1] > img.shape[0]
    assert img.reshape(-1, 3).std(axis=0).min() > 10


def test_gt_overlay_draws_the_lead_car_in_the_front_camera_tile(first):
    # Object 0 is the lead car in the ego lane; the GT picture colours it track_color(0). Mosaic
    # row 0 is (FRONT_LEFT, FRONT, FRONT_RIGHT) in tiles of width w, 16:9, beside a BEV as tall as two
    # rows: 3 w + 2 (9 w / 16) is the mosaic's width, and CAM_FRONT is x in [w, 2 w).
    gt = cv2.imread(str(first[0] / "frame_000_gt.png")).astype(int)
    pred = cv2.imread(str(first[0] / "frame_000.png")).astype(int)
    colour = np.array(track_color(0))
    w = int(gt.shape[1] / (3 + 2 * 9 / 16))

    def hits(img):
        tile = img[: w * 9 // 16, w + 2 : 2 * w - 2]
        return int((np.abs(tile - colour).max(axis=-1) < 40).sum())

    assert hits(gt) > 100
    assert hits(gt) > 5 * hits(pred) + 10


def test_untrained_pictures_show_each_camera_alone_with_the_warning_in_red(first):
    out = first[0]
    for i in range(2):
        files = sorted(p.name for p in (out / f"frame_{i:03d}").iterdir())
        assert files == sorted([f"{name}.png" for name in NUSCENES_CAMERAS] + ["bev.png"])
    cam = cv2.imread(str(out / "frame_000" / "CAM_FRONT.png"))
    bev = cv2.imread(str(out / "frame_000" / "bev.png"))
    assert cam.shape == (900 + 2 * 40, 1600, 3)  # the 1600x900 camera and two 40-px caption bars, no ground truth
    assert bev.shape == (800 + 2 * 40, 800, 3)
    for picture in (cam, bev):
        assert tuple(picture[-20, 2]) == (40, 40, 200)  # the weights note: red for untrained weights
        assert tuple(picture[-60, 2]) == (40, 40, 40)


def test_each_camera_and_the_bev_get_a_picture_a_viewer_shows_whole(tmp_path):
    """The shipped default (torch-free, fast): per camera, its picture beside the ground truth, each at most
    1600 px wide; the boxes are drawn on the camera's own image (OUT/inputs, --save-inputs)."""
    import runtime

    if runtime.default_model_dir() is None:
        pytest.skip("this install ships no default model (runtime/models/default)")
    rc, stdout, stderr = run_demo("--frames", 1, "--save-inputs", "--threads", 2, "--out", tmp_path)
    assert rc == 0, stderr
    assert f"WARNING: the shipped default model is {SYNTHETIC_ONLY}: it will not detect real objects" in stdout
    rig = Rig.from_json(tmp_path / "rig.json")
    folder = tmp_path / "frame_000"
    assert sorted(p.name for p in folder.iterdir()) == sorted([f"{name}.png" for name in rig.names] + ["bev.png"])
    assert 1600 < cv2.imread(str(tmp_path / "frame_000.png")).shape[1] <= 2400  # the mosaic is still there
    for name in rig.names:
        picture = cv2.imread(str(folder / f"{name}.png"))
        assert 800 <= picture.shape[1] <= 1600, picture.shape
        camera = cv2.imread(str(tmp_path / "inputs" / "000" / f"{name}.jpg"))
        h, w = picture.shape[0] - 2 * 40, picture.shape[1] // 2  # predictions | ground truth, two caption bars
        assert abs(h - camera.shape[0] * w / camera.shape[1]) <= 1
        image = cv2.resize(camera, (w, h), interpolation=cv2.INTER_AREA).astype(int)
        for half in (picture[:h, :w], picture[:h, w:]):
            differs = np.abs(half.astype(int) - image).max(axis=-1)
            assert np.median(differs) < 8, name  # the camera's own image...
            if name == "CAM_FRONT":
                assert (differs > 60).sum() > 500, name  # ...with the boxes drawn on it
    bev = cv2.imread(str(folder / "bev.png")).astype(int)
    assert bev.shape == (800 + 2 * 40, 1600, 3)
    coloured = bev.max(axis=-1) - bev.min(axis=-1) > 80  # the background, rings and ego are grey
    assert coloured[:800, :800].sum() > 500 and coloured[:800, 800:].sum() > 500


def test_video_has_one_frame_per_png(first):
    cap = cv2.VideoCapture(str(first[0] / "demo.mp4"))
    n = 0
    while cap.read()[0]:
        n += 1
    cap.release()
    assert n == 2


def test_rig_json_is_the_default_rig_at_the_requested_size(first):
    rig = Rig.from_json(first[0] / "rig.json")
    assert rig.names == list(NUSCENES_CAMERAS)
    assert rig.input_size == (64, 192)
    assert all(c.image_size == (900, 1600) for c in rig.cameras)
    np.testing.assert_array_equal(rig.lidar2img(), nuscenes_default_rig((64, 192)).lidar2img())


def test_timing_table_lists_every_stage_and_fps(first):
    out, stdout = first
    for _, label in STAGES:
        assert any(line.strip().startswith(label) for line in stdout.splitlines()), label
    assert "FPS" in stdout and "sparse4d-fps" in stdout
    summary = load(out / "summary.json")
    for f in summary["per_frame_ms"]:
        parts = f["preprocess"] + f["encoder"] + f.get("head_first", 0) + f.get("head_temporal", 0)
        assert 0 < parts <= f["step"]
        assert f["host"] == pytest.approx(f["step"] - parts)
    assert summary["per_frame_ms"][0].keys() >= {"head_first"} and "head_temporal" in summary["per_frame_ms"][1]
    assert summary["timing"]["fps"] == pytest.approx(1000 / summary["timing"]["step"]["median_ms"])
    assert summary["untrained"] is True


def write_frames_dir(root: Path, rig: Rig) -> list:
    """Two synthetic captures as JPEGs plus frames.json: one pose as lidar2global, one as ego2global."""
    seq = synthetic_sequence(rig, 2, dt=0.5, seed=5)
    entries = []
    for i, f in enumerate(seq):
        images = {}
        for name, img in zip(rig.names, f.images):
            rel = f"cap{i}/{name.lower()}.jpg"
            (root / rel).parent.mkdir(parents=True, exist_ok=True)
            assert cv2.imwrite(str(root / rel), img)
            images[name] = rel
        pose = {"lidar2global": f.lidar2global.tolist()} if i == 0 else {"ego2global": f.ego2global.tolist()}
        entries.append({"timestamp": f.timestamp, **pose, "images": images, "sample_token": f"my-scene-{i}"})
    (root / "frames.json").write_text(json.dumps({"frames": entries}))
    return entries


def test_rig_and_images_run_on_a_recorded_frames_dir(tmp_path, small_model_dir):
    rig = nuscenes_default_rig((64, 192))
    rig.to_json(tmp_path / "rig.json")
    write_frames_dir(tmp_path / "rec", rig)
    out = tmp_path / "out"
    rc, stdout, stderr = run_demo(
        "--rig",
        tmp_path / "rig.json",
        "--images",
        tmp_path / "rec",
        "--model-dir",
        small_model_dir,
        "--out",
        out,
        "--threads",
        1,
    )
    assert rc == 0, stderr
    assert "[export]" not in stdout and sum("UNTRAINED" in line for line in stdout.splitlines()) == 1
    for name in ("tracking_nusc.json", "results_nusc.json"):
        assert set(load(out / name)["results"]) == {"my-scene-0", "my-scene-1"}
    for i in range(2):
        assert cv2.imread(str(out / f"frame_{i:03d}.png")) is not None
    assert not (out / "frame_000_gt.png").exists()  # no ground truth for recorded frames


def test_saved_inputs_replay_through_rig_and_images(second, small_model_dir, tmp_path):
    out, _ = second
    frames = load(out / "inputs" / "frames.json")["frames"]
    assert [f["sample_token"] for f in frames] == ["synthetic-000", "synthetic-001"]
    assert all(cv2.imread(str(out / "inputs" / rel)) is not None for rel in frames[0]["images"].values())
    rc, stdout, stderr = run_demo(
        "--rig",
        out / "rig.json",
        "--images",
        out / "inputs",
        "--model-dir",
        small_model_dir,
        "--out",
        tmp_path,
        "--frames",
        1,
    )
    assert rc == 0, stderr
    assert set(load(tmp_path / "results_nusc.json")["results"]) == {"synthetic-000"}


def _bad_rig(tmp_path):
    d = nuscenes_default_rig((64, 192)).to_dict()
    d["cameras"][2]["cam2lidar"][0][0] += 0.05
    (tmp_path / "bad_rig.json").write_text(json.dumps(d))
    return ["--rig", tmp_path / "bad_rig.json"]


def _frames_with(tmp_path, edit):
    rig = nuscenes_default_rig((64, 192))
    rig.to_json(tmp_path / "rig.json")
    entries = write_frames_dir(tmp_path / "rec", rig)
    edit(entries)
    (tmp_path / "rec" / "frames.json").write_text(json.dumps({"frames": entries}))
    return ["--rig", tmp_path / "rig.json", "--images", tmp_path / "rec"]


BAD = {
    "missing checkpoint": (lambda t: ["--checkpoint", t / "nope.pth"], "--checkpoint: no such file"),
    "missing images dir": (lambda t: ["--rig", t / "rig.json", "--images", t / "nope"], "--images: no such directory"),
    "images without rig": (lambda t: ["--images", t], "--images: needs --rig"),
    "missing model dir": (lambda t: ["--model-dir", t / "nope"], "--model-dir: no manifest.json"),
    "bad rig": (_bad_rig, "cameras[2].cam2lidar: rotation is not orthonormal"),
    "unknown camera": (
        lambda t: _frames_with(t, lambda e: e[1]["images"].update(CAM_ROOF="x.jpg")),
        "frames[1].images: expected the rig's cameras",
    ),
    "time goes back": (
        lambda t: _frames_with(t, lambda e: e[1].update(timestamp=e[0]["timestamp"] - 1)),
        "frames[1].timestamp: expected >",
    ),
    "missing image": (
        lambda t: _frames_with(t, lambda e: e[0]["images"].update(CAM_BACK="cap0/gone.jpg")),
        "frames[0].images.CAM_BACK: no such file",
    ),
    "bad size": (
        lambda t: ["--image-size", "100x200"],
        "argument --image-size: expected H and W positive multiples of 32",
    ),
    "bad tracking": (lambda t: ["--tracking", "sort"], "argument --tracking: invalid choice"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_arguments_exit_non_zero_with_one_line(tmp_path, case):
    make_args, expected = BAD[case]
    if case == "missing images dir":
        nuscenes_default_rig().to_json(tmp_path / "rig.json")
    args = make_args(tmp_path)
    if not {"--model-dir", "--checkpoint"} & set(map(str, args)):  # untrained, whether or not a default is shipped
        args = ["--untrained", *args]
    rc, _, stderr = run_demo(*args, "--out", tmp_path / "out", "--cache-dir", tmp_path / "cache")
    assert rc == 2
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("sparse4d-demo: error: "), stderr
    assert expected in lines[0]
    assert not (tmp_path / "cache").exists()  # nothing was exported


def test_model_dir_of_another_size_than_the_rig_is_refused(tmp_path, small_model_dir):
    rc, _, stderr = run_demo("--model-dir", small_model_dir, "--image-size", "128x384", "--out", tmp_path / "out")
    assert rc == 2 and "--model-dir: the model takes 6 cameras at 64x192" in stderr


def test_cache_dir_holding_other_files_is_not_replaced(tmp_path):
    from export.cache import ModelSpec
    from export.config import Sparse4DConfig

    folder = tmp_path / ModelSpec.untrained(Sparse4DConfig(image_size=(64, 192)), seed=0).key
    folder.mkdir()
    (folder / "notes.txt").write_text("mine")
    rc, _, stderr = run_demo(
        "--untrained", "--image-size", SIZE, "--frames", 1, "--cache-dir", tmp_path, "--out", tmp_path / "out"
    )
    assert rc == 2 and "is not a model folder the cache may replace" in stderr
    assert (folder / "notes.txt").read_text() == "mine"


def test_help_documents_the_frames_layout(capsys):
    assert main(["--help"]) == 0
    text = capsys.readouterr().out
    assert "frames.json" in text and "--checkpoint" in text and "UNTRAINED" in text


def test_track_continuity_hand_worked():
    from runtime.apps.demo import track_continuity

    # frame 0 draws {1, 2}; frame 1 draws {2, 3}: 1 of 2 carried; frame 2 draws {2, 3, 4}: 2 of 2 carried.
    c = track_continuity([{1, 2}, {2, 3}, {2, 3, 4}])
    assert c["carried_to_next_frame"] == pytest.approx((0.5 + 1.0) / 2)
    assert c["frames_per_track"] == pytest.approx((1 + 3 + 2 + 1) / 4)
    assert c["tracks"] == 4
    assert track_continuity([set(), {5}]) == {"carried_to_next_frame": None, "frames_per_track": 1.0, "tracks": 1}
    assert track_continuity([]) == {"carried_to_next_frame": None, "frames_per_track": None, "tracks": 0}


def test_summary_reports_track_continuity_and_the_frame_lines_count_carried_ids(first):
    out, stdout = first
    c = load(out / "summary.json")["track_continuity"]
    assert set(c) == {"carried_to_next_frame", "frames_per_track", "tracks"}
    assert "drawn in the previous frame too" in stdout


def test_rig_and_images_given_the_keyframes_info_run_it_as_a_nuscenes_frame(tmp_path):
    """`sparse4d-demo --rig frame.json --images DIR` with a nuScenes/mmdet3d info: read as --nuscenes-frame."""
    import runtime

    if not KEYFRAME.is_file():
        pytest.skip(f"the real keyframe is absent: {KEYFRAME} (the tests read ../shared in place)")
    if runtime.default_model_dir() is None:
        pytest.skip("this install ships no default model (runtime/models/default)")
    rc, stdout, stderr = run_demo("--rig", KEYFRAME, "--images", KEYFRAME.parent, "--threads", 1, "--out", tmp_path)
    assert rc == 0, stderr
    assert f"NOTE: --rig {KEYFRAME} is a nuScenes/mmdet3d frame info: read as --nuscenes-frame" in stdout
    token = json.loads(KEYFRAME.read_text())["sample_token"]
    assert set(load(tmp_path / "results_nusc.json")["results"]) == {token}


def test_nuscenes_frame_runs_the_real_keyframe_and_warns_first(tmp_path):
    """--nuscenes-frame on the real keyframe with the shipped default: the synthetic-only warning comes before
    the run, and the pictures (predictions above the 68 annotations of the 10 classes) and files are written."""
    import runtime

    if not KEYFRAME.is_file():
        pytest.skip(f"shared demo keyframe absent: {KEYFRAME}")
    if runtime.default_model_dir() is None:
        pytest.skip("this install ships no default model (runtime/models/default)")
    rc, stdout, stderr = run_demo("--nuscenes-frame", KEYFRAME, "--threads", 1, "--out", tmp_path)
    assert rc == 0, stderr
    lines = stdout.splitlines()
    warning = [i for i, line in enumerate(lines) if line.startswith("WARNING: ") and SYNTHETIC_ONLY in line]
    run = [i for i, line in enumerate(lines) if line.startswith("[run] ")]
    assert len(warning) == 1 and run and warning[0] < run[0]
    assert "will not detect real objects" in lines[warning[0]] and "sparse4d-export --checkpoint" in lines[warning[0]]
    assert "[data] nuScenes frame ca9a282c9e77460f8360f564131a8af5: 68 ground-truth objects" in stdout
    token = json.loads(KEYFRAME.read_text())["sample_token"]
    assert set(load(tmp_path / "results_nusc.json")["results"]) == {token}
    rig = Rig.from_json(tmp_path / "rig.json")
    assert rig.names == list(NUSCENES_CAMERAS) and rig.input_size == tuple(
        load(tmp_path / "summary.json")["input_size"]
    )
    picture, truth = cv2.imread(str(tmp_path / "frame_000.png")), cv2.imread(str(tmp_path / "frame_000_gt.png"))
    assert picture.shape[1] == truth.shape[1] <= 2400 and picture.shape[0] > 1.8 * truth.shape[0]  # two rows
    assert tuple(picture[-20, 2]) == (40, 40, 200)  # the weights note is red: a synthetic-only model on real input
    for name in [*NUSCENES_CAMERAS, "bev"]:
        assert cv2.imread(str(tmp_path / "frame_000" / f"{name}.png")) is not None


def test_nuscenes_frame_with_a_bad_calibration_is_one_line(tmp_path):
    import runtime

    if not KEYFRAME.is_file():
        pytest.skip(f"shared demo keyframe absent: {KEYFRAME}")
    if runtime.default_model_dir() is None:
        pytest.skip("this install ships no default model (runtime/models/default)")
    info = json.loads(KEYFRAME.read_text())
    info["cameras"]["CAM_BACK"]["cam2img"] = [[1.0, 0.0], [0.0, 1.0]]
    (tmp_path / "frame.json").write_text(json.dumps(info))
    rc, _, stderr = run_demo("--nuscenes-frame", tmp_path / "frame.json", "--model-dir", "default", "--out", tmp_path)
    assert rc == 2 and stderr.strip() == (
        f"sparse4d-demo: error: --nuscenes-frame: {tmp_path / 'frame.json'}: cameras.CAM_BACK.cam2img: "
        "expected shape [3, 3], got [2, 2]"
    )
