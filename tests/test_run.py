"""sparse4d-run over the tiny nuScenes-layout dataset of test_dataset (2 scenes x 3 keyframes).

The model is the session's 64x192 untrained export (slow). The scene pieces it shares
with the Ray path (runtime.apps.scenes: run_scene, write_scene_result, finished_scenes,
merge_results) are tested here too.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from resume_data import cut_mid_line, drop_record, truncate_scene
from runtime.apps.resume import plan_out
from runtime.apps.run import main
from runtime.apps.scenes import (
    DatasetScenes,
    SceneResult,
    finished_scenes,
    merge_results,
    read_scene_result,
    run_scene,
    write_scene_result,
)
from runtime.dataset import NuScenesDataset
from runtime.instance_bank import InstanceBankConfig
from runtime.nuscenes_io import Sample, write_detection_json
from test_dataset import VERSION, write_tiny_dataset

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny")
    write_tiny_dataset(root)
    return root


def run_cli(capsys, *argv):
    rc = main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


# --- bad input: one line, exit 2, nothing trusted under OUT ---


def test_model_without_manifest_exits_2(tiny, tmp_path, capsys):
    rc, _, err = run_cli(capsys, "--data", tiny, "--model", tmp_path, "--out", tmp_path / "o")
    assert (
        rc == 2
        and err.strip() == f"sparse4d-run: error: --model: no manifest.json in {tmp_path} (run sparse4d-export first)"
    )


def test_first_line_says_the_shipped_default_knows_only_the_synthetic_street(tmp_path, capsys):
    import runtime
    from runtime.default_model import SYNTHETIC_ONLY

    if runtime.default_model_dir() is None:
        pytest.skip("this install ships no default model (runtime/models/default)")
    rc, out, err = run_cli(capsys, "--data", tmp_path / "absent", "--model", "default", "--out", tmp_path / "o")
    assert rc == 2 and err.startswith("sparse4d-run: error: ")  # no dataset there; the warning came first
    first = out.splitlines()[0]
    assert first.startswith(
        f"[sparse4d-run] WARNING: the shipped default model is {SYNTHETIC_ONLY}: it will not detect"
    )
    assert "sparse4d-export --checkpoint sparse4dv3_r50.pth --out sparse4d_onnx" in first


def test_unknown_split_exits_2_listing_the_splits(tiny, tmp_path, capsys):
    (tmp_path / "manifest.json").write_text("{}")
    rc, _, err = run_cli(capsys, "--data", tiny, "--split", "mini_val", "--model", tmp_path, "--out", tmp_path / "o")
    assert rc == 2 and "split 'mini_val'" in err and "available splits: ['train', 'val']" in err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_scene_files_are_atomic_and_temporaries_are_never_trusted(tmp_path):
    result = SceneResult(scene="scene-x", tracking="paper", samples=[{"token": "t"}])
    path = write_scene_result(tmp_path, "scene-x", result)
    assert path == tmp_path / "scenes" / "scene-x.json"
    assert json.loads(path.read_text())["samples"] == [{"token": "t"}]
    (tmp_path / "scenes" / ".scene-y.json.tmp123").write_text('{"format": "sparse4d-edge/scene-res')  # killed writer
    assert finished_scenes(tmp_path) == {"scene-x"}
    assert list((tmp_path / "scenes").glob(".*")) != []
    assert not [p for p in (tmp_path / "scenes").iterdir() if p.name.startswith(".scene-x")]


# --- running ---


def test_run_writes_scene_files_and_the_merged_submissions_in_order(tiny, small_model_dir, tmp_path, capsys):
    out = tmp_path / "out"
    rc, stdout, err = run_cli(
        capsys, "--data", tiny, "--model", small_model_dir, "--out", out, "--threads", "1", "--no-bar"
    )
    assert rc == 0, err
    assert finished_scenes(out) == {"scene-a", "scene-b"}
    det = json.loads((out / "results_nusc.json").read_text())
    trk = json.loads((out / "tracking_nusc.json").read_text())
    ds = NuScenesDataset(tiny)
    assert list(det["results"]) == ds.sample_tokens == list(trk["results"])
    assert det["meta"]["use_camera"] is True
    assert "scene 2/2 scene-b: 3 frames" in err and "FPS" in err
    summary = json.loads((out / "run_summary.json").read_text())
    assert summary["frames_run"] == 6 and summary["fps_end_to_end"] > 0
    boxes = sum(len(f["scores"]) for p in (out / "scenes").glob("*.json") for f in read_scene_result(p)["samples"])
    assert f"(6 samples, 2 scenes, {boxes} {'box' if boxes == 1 else 'boxes'})" in stdout
    assert ("note: no box in any sample" in err) == (boxes == 0)  # paper tracking: why a submission is empty

    # A rerun skips every finished scene and rewrites byte-identical submissions.
    before = {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in (out / "scenes").iterdir()}
    det_bytes = (out / "results_nusc.json").read_bytes()
    rc, _, err = run_cli(capsys, "--data", tiny, "--model", small_model_dir, "--out", out, "--no-bar")
    assert rc == 0 and "2 done before" in err
    assert {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in (out / "scenes").iterdir()} == before
    assert (out / "results_nusc.json").read_bytes() == det_bytes

    # Other settings into the same --out are refused rather than mixed.
    rc, _, err = run_cli(capsys, "--data", tiny, "--model", small_model_dir, "--out", out, "--tracking", "official")
    assert rc == 2 and "made with tracking = 'paper', not 'official'" in err
    rc, _, err = run_cli(capsys, "--data", tiny, "--model", small_model_dir, "--out", out, "--backend", "openvino")
    assert rc == 2 and "made with backend = 'onnxruntime', not 'openvino'" in err
    rc, _, err = run_cli(capsys, "--data", tiny, "--model", small_model_dir, "--out", out, "--precision", "int8")
    assert rc == 2 and "made with precision = \"the model's\", not 'int8'" in err


def test_resume_reruns_every_scene_whose_input_or_result_changed_and_skips_only_true_matches(
    tiny, small_model_dir, tmp_path, capsys
):
    """A scene is skipped only when its file's completion record names the same input: a scene that
    grew (its tables cut short, then whole again), another image under the same name, a scene file
    cut mid-line and one without a record (an older version's) are run again, each with its reason."""
    data = tmp_path / "data"
    shutil.copytree(tiny, data)  # copy2: the same files, sizes and modification times
    tables = data / VERSION
    truncate_scene(tables, "scene-a", keep=2)
    out = tmp_path / "out"
    argv = ["--data", data, "--model", small_model_dir, "--out", out, "--threads", "1", "--no-bar"]
    rc, _, err = run_cli(capsys, *argv)
    assert rc == 0, err
    assert len(read_scene_result(out / "scenes" / "scene-a.json")["samples"]) == 2

    # the whole scene is back: rerun (and only it), with the reason
    for name in ("scene.json", "sample.json"):
        shutil.copy2(tiny / VERSION / name, tables / name)
    rc, _, err = run_cli(capsys, *argv)
    assert rc == 0, err
    assert "2 scenes, 6 frames; 1 done before" in err
    assert "scene-a: changed since its result (frames 2 -> 3, keyframe tokens differ, table records differ" in err
    assert "scene-b" not in err
    assert len(read_scene_result(out / "scenes" / "scene-a.json")["samples"]) == 3
    assert len(json.loads((out / "results_nusc.json").read_text())["results"]) == 6

    # nothing changed: nothing runs, nothing is rewritten
    before = {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in (out / "scenes").iterdir()}
    rc, _, err = run_cli(capsys, *argv)
    assert rc == 0 and "2 done before" in err and ", rerun" not in err and "scene 1/" not in err
    assert {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in (out / "scenes").iterdir()} == before
    whole = (out / "results_nusc.json").read_bytes()

    # another image under the same file name: its scene is rerun
    image = data / "samples" / "CAM_FRONT" / "scene-b-s1.jpg"
    image.write_bytes((data / "samples" / "CAM_FRONT" / "scene-a-s1.jpg").read_bytes())
    rc, _, err = run_cli(capsys, *argv)
    assert rc == 0, err
    assert "1 done before" in err
    assert "scene-b: changed since its result (image files (sizes, modification times) differ), rerun" in err
    shutil.copy2(tiny / "samples" / "CAM_FRONT" / "scene-b-s1.jpg", image)
    rc, _, err = run_cli(capsys, *argv)
    assert rc == 0 and "scene-b: changed since its result" in err
    assert (out / "results_nusc.json").read_bytes() == whole

    # a scene file cut mid-line, one without its completion record: both rerun, the outputs whole again
    cut_mid_line(out / "scenes" / "scene-a.json")
    drop_record(out / "scenes" / "scene-b.json")
    rc, _, err = run_cli(capsys, *argv)
    assert rc == 0, err
    assert "0 done before" in err
    assert f"scene-a: its result is not readable ({out / 'scenes' / 'scene-a.json'}: not a readable scene" in err
    assert f"scene-b: its result {out / 'scenes' / 'scene-b.json'} has no completion record" in err
    assert (out / "results_nusc.json").read_bytes() == whole
    assert {p.name: p.read_bytes() for p in (out / "scenes").iterdir()} == {k: v[1] for k, v in before.items()}


def test_counts_are_pluralised_and_a_scene_outside_the_run_that_changed_is_not_merged(
    tiny, small_model_dir, tmp_path, capsys
):
    data = tmp_path / "data"
    shutil.copytree(tiny, data)
    out = tmp_path / "out"
    argv = ["--data", data, "--model", small_model_dir, "--out", out, "--threads", "1", "--no-bar"]
    rc, stdout, err = run_cli(capsys, *argv, "--scenes", "scene-a")
    assert rc == 0, err
    assert "split all: 1 scene, 3 frames; 0 done before" in err and "scene 1/1 scene-a: 3 frames" in err
    assert "(3 samples, 1 scene, " in stdout
    # scene-b is finished, then one of its images changes; a run of scene-a alone leaves it out of the merge
    rc, _, err = run_cli(capsys, *argv)
    assert rc == 0, err
    (data / "samples" / "CAM_BACK" / "scene-b-s0.jpg").write_bytes(b"another image")
    rc, stdout, err = run_cli(capsys, *argv, "--scenes", "scene-a")
    assert rc == 0, err
    assert "scene-b: not merged: changed since its result (image files" in err and "--scenes scene-b" in err
    assert "(3 samples, 1 scene, " in stdout
    assert json.loads((out / "run_summary.json").read_text())["missing_scenes"] == ["scene-b"]


def test_run_scene_feeds_the_session_the_per_frame_projection(tiny, small_model_dir, tmp_path):
    import runtime

    # Official tracking: the untrained model's 300 outputs every frame (paper mode keeps none of them).
    engine = runtime.Engine(small_model_dir, threads=1)
    ds = NuScenesDataset(tiny, split="val")
    result = run_scene(engine, ds, "scene-b", bank=runtime.InstanceBankConfig(tracking="official"))
    assert [s["token"] for s in result.samples] == ds.scenes[0].sample_tokens
    assert all(len(s["boxes"]) > 0 for s in result.samples)

    def fresh():
        return runtime.Session(
            engine,
            rig=ds.rig("scene-b", input_size=engine.image_size),
            bank=runtime.InstanceBankConfig(tracking="official"),
        )

    # The same Session driven by hand with the keyframes' own lidar2img gives the same boxes ...
    session = fresh()
    for s, kf in zip(result.samples, ds.keyframes("scene-b")):
        r = session.step(kf.frame())
        np.testing.assert_array_equal(np.asarray(s["boxes"], np.float32).reshape(-1, 10), r.boxes)
        np.testing.assert_array_equal(s["track_ids"], r.track_ids)
    # ... and the rig-only projection (one ego pose for all cameras) does not.
    frame = next(iter(ds.keyframes("scene-b"))).frame()
    frame.lidar2img = None
    r = fresh().step(frame)
    assert not np.array_equal(np.asarray(result.samples[0]["boxes"], np.float32).reshape(-1, 10), r.boxes)

    # merge_results gives what the writer gives from the Session's results directly.
    write_scene_result(tmp_path, "scene-b", result)  # no completion record: never merged
    plan = plan_out(tmp_path, small_model_dir, DatasetScenes(ds), InstanceBankConfig(tracking="official"), ["scene-b"])
    assert merge_results(tmp_path, ds, plan.settings)["scenes"] == []
    write_scene_result(tmp_path, "scene-b", result, plan.record("scene-b"))
    merged = merge_results(tmp_path, ds, plan.settings)
    boxes = sum(len(s["scores"]) for s in result.samples)
    assert merged == {"scenes": ["scene-b"], "missing": [], "stale": {}, "samples": 3, "boxes": boxes}
    session = fresh()
    direct = {kf.token: Sample(session.step(kf.frame()), kf.lidar2ego, kf.ego2global) for kf in ds.keyframes("scene-b")}
    written = write_detection_json(tmp_path / "direct.json", direct)
    assert sum(len(v) for v in written["results"].values()) > 0
    assert (tmp_path / "results_nusc.json").read_bytes() == (tmp_path / "direct.json").read_bytes()


def test_kill_9_loses_at_most_the_scene_in_progress(tiny, small_model_dir, tmp_path):
    out = tmp_path / "out"
    cmd = [
        sys.executable,
        "-m",
        "runtime.apps.run",
        "--data",
        str(tiny),
        "--model",
        str(small_model_dir),
        "--out",
        str(out),
        "--threads",
        "1",
        "--no-bar",
    ]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 240
    while not (out / "scenes" / "scene-a.json").exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.01)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done = finished_scenes(out)
    assert "scene-a" in done
    for name in done:  # whatever the moment of the kill, every trusted file is whole
        assert json.loads((out / "scenes" / f"{name}.json").read_text())["scene"] == name
    rc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=600, check=False)
    assert rc.returncode == 0, rc.stderr[-2000:]
    assert finished_scenes(out) == {"scene-a", "scene-b"}
    assert not list((out / "scenes").glob(".*"))
    clean = tmp_path / "clean"
    rc = subprocess.run(
        [*cmd[:-5], "--out", str(clean), "--threads", "1", "--no-bar"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert rc.returncode == 0, rc.stderr[-2000:]
    assert (out / "results_nusc.json").read_bytes() == (clean / "results_nusc.json").read_bytes()
    assert (out / "tracking_nusc.json").read_bytes() == (clean / "tracking_nusc.json").read_bytes()


def test_missing_image_exits_2_naming_it_and_keeps_finished_scenes(tiny, small_model_dir, tmp_path, capsys):
    import shutil

    data = tmp_path / "data"
    shutil.copytree(tiny, data)
    (data / "samples" / "CAM_FRONT" / "scene-b-s1.jpg").unlink()
    out = tmp_path / "out"
    rc, _, err = run_cli(capsys, "--data", data, "--model", small_model_dir, "--out", out, "--no-bar")
    assert rc == 2
    assert err.strip().splitlines()[-1] == (
        f"sparse4d-run: error: {data / 'samples/CAM_FRONT/scene-b-s1.jpg'}: missing image of sample_data "
        "'sd-scene-b-s1-CAM_FRONT' (CAM_FRONT, sample 'scene-b-s1')"
    )
    assert finished_scenes(out) == {"scene-a"}
    assert not (out / "results_nusc.json").exists()
