"""The scene files of a run over a dataset, shared by sparse4d-run (runtime.apps.run) and its Ray path
(runtime.apps.fleet): one fresh Session per scene, each scene written as it ends, merged at the end.

    run_scene(engine, dataset, name) -> SceneResult    # one scene, keyframes in temporal order
    prepare_out(OUT, ...)                               # OUT/run.json; the scenes finished before
    write_scene_result(OUT, name, result)               # OUT/scenes/<scene>.json, atomically
    finished_scenes(OUT), read_scene_result(path)
    merge_results(OUT, dataset)                         # OUT/results_nusc.json, OUT/tracking_nusc.json

A scene file is written atomically (temporary file + os.replace) as soon as its scene ends, so an
interrupted run leaves only complete scene files, which a rerun with the same settings
(OUT/run.json) skips.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from runtime.apps import UsageError
from runtime.backends import DEFAULT_MODE, Mode
from runtime.manifest import manifest_path
from runtime.nuscenes_io import (
    FrameDetections,
    Sample,
    write_detection_json,
    write_json_atomic,
    write_tracking_json,
)

SCENE_FORMAT = "sparse4d-edge/scene-result"
SCENE_VERSION = 1
RUN_FILE = "run.json"
DETECTION_FILE = "results_nusc.json"
TRACKING_FILE = "tracking_nusc.json"
TRACKING_MODES = ("paper", "official")


@dataclass
class SceneResult:
    """The Session's output over one scene, JSON-able.

    samples: one dict per keyframe in temporal order: token, timestamp, lidar2ego and ego2global
    ([4, 4] lists), boxes [N, 10], scores [N], cls_scores [N], labels [N], track_ids [N] (lists;
    the Result fields, lidar frame). step_s: seconds in Session.step per frame; load_s: image reading.
    """

    scene: str
    tracking: str
    samples: list[dict]
    step_s: list[float] = field(default_factory=list)
    load_s: list[float] = field(default_factory=list)

    @property
    def frames(self) -> int:
        return len(self.samples)


def run_scene(engine, dataset, scene_name: str, tracking: str = "paper", on_frame=None, on_result=None) -> SceneResult:
    """Run one scene with a fresh runtime.Session, keyframes in temporal order.

    engine: runtime.Engine; dataset: runtime.dataset.NuScenesDataset; on_frame: optional
    callable(frame_index, seconds) after each frame (progress); on_result: optional
    callable(keyframe, frame, result, rig) after each step, outside the timings (the viewers).
    """
    import runtime

    if tracking not in TRACKING_MODES:
        raise ValueError(f"tracking: expected one of {list(TRACKING_MODES)}, got {tracking!r}")
    rig = dataset.rig(scene_name, input_size=tuple(engine.image_size))
    session = runtime.Session(engine, rig=rig, tracking=tracking)
    result = SceneResult(scene=dataset.scene_named(scene_name).name, tracking=tracking, samples=[])
    for kf in dataset.keyframes(scene_name):
        t0 = time.perf_counter()
        frame = kf.frame()
        t1 = time.perf_counter()
        r = session.step(frame)
        t2 = time.perf_counter()
        result.samples.append(
            {
                "token": kf.token,
                "timestamp": kf.timestamp,
                "lidar2ego": kf.lidar2ego.tolist(),
                "ego2global": kf.ego2global.tolist(),
                "boxes": np.asarray(r.boxes, np.float64).tolist(),
                "scores": np.asarray(r.scores, np.float64).tolist(),
                "cls_scores": np.asarray(r.cls_scores, np.float64).tolist(),
                "labels": np.asarray(r.labels, np.int64).tolist(),
                "track_ids": np.asarray(r.track_ids, np.int64).tolist(),
            }
        )
        result.load_s.append(t1 - t0)
        result.step_s.append(t2 - t1)
        if on_result is not None:
            on_result(kf, frame, r, rig)
        if on_frame is not None:
            on_frame(len(result.samples) - 1, t2 - t0)
    return result


def _scene_path(out_dir, scene_name: str) -> Path:
    if not scene_name or "/" in scene_name or "\\" in scene_name or scene_name.startswith("."):
        raise ValueError(f"scene_name: expected a plain file name, got {scene_name!r}")
    return Path(out_dir) / "scenes" / f"{scene_name}.json"


def write_scene_result(out_dir, scene_name: str, result: SceneResult) -> Path:
    """Write OUT/scenes/<scene>.json atomically; returns the path. Timings are not written."""
    path = _scene_path(out_dir, scene_name)
    write_json_atomic(
        path,
        {
            "format": SCENE_FORMAT,
            "version": SCENE_VERSION,
            "scene": scene_name,
            "tracking": result.tracking,
            "samples": result.samples,
        },
    )
    return path


def read_scene_result(path) -> dict:
    """The JSON of a scene file; ValueError naming the file if it is not one."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not a readable scene result ({exc})") from None
    if not isinstance(data, dict) or data.get("format") != SCENE_FORMAT or data.get("version") != SCENE_VERSION:
        raise ValueError(f"{path}: expected format {SCENE_FORMAT!r} version {SCENE_VERSION}")
    return data


def finished_scenes(out_dir) -> set[str]:
    """Names of the scenes with a complete OUT/scenes/<scene>.json (temporary files are ignored)."""
    folder = Path(out_dir) / "scenes"
    if not folder.is_dir():
        return set()
    return {p.stem for p in folder.glob("*.json") if not p.name.startswith(".")}


def merge_results(out_dir, dataset) -> dict:
    """Merge the finished scenes of `dataset` (in its order) into OUT/results_nusc.json and
    OUT/tracking_nusc.json with the runtime.nuscenes_io writers (atomic).

    Returns {"scenes": merged names, "missing": names without a scene file, "samples": count,
    "boxes": the detections in all merged samples}.
    ValueError naming the file when a scene file does not hold that scene's keyframes.
    """
    out_dir = Path(out_dir)
    done = finished_scenes(out_dir)
    samples: dict[str, Sample] = {}
    merged, missing, boxes = [], [], 0
    for scene in dataset.scenes:
        if scene.name not in done:
            missing.append(scene.name)
            continue
        path = _scene_path(out_dir, scene.name)
        data = read_scene_result(path)
        tokens = [s["token"] for s in data["samples"]]
        if tokens != scene.sample_tokens:
            raise ValueError(
                f"{path}: holds keyframes {tokens[:2]}... but scene {scene.name!r} of the dataset has "
                f"{scene.sample_tokens[:2]}... ({len(tokens)} vs {len(scene.sample_tokens)}): "
                "another dataset's run in the same --out?"
            )
        for s in data["samples"]:
            res = FrameDetections(
                boxes=np.asarray(s["boxes"], np.float64).reshape(-1, 10),
                scores=np.asarray(s["scores"], np.float64),
                cls_scores=np.asarray(s["cls_scores"], np.float64),
                labels=np.asarray(s["labels"], np.int64),
                track_ids=np.asarray(s["track_ids"], np.int64),
            )
            samples[s["token"]] = Sample(res, np.asarray(s["lidar2ego"]), np.asarray(s["ego2global"]))
            boxes += len(res.scores)
        merged.append(scene.name)
    write_detection_json(out_dir / DETECTION_FILE, samples)
    write_tracking_json(out_dir / TRACKING_FILE, samples)
    return {"scenes": merged, "missing": missing, "samples": len(samples), "boxes": boxes}


def model_key(model_dir: Path) -> str:
    path = manifest_path(model_dir, "--model", UsageError)
    return hashlib.sha256(path.read_bytes()).hexdigest()


def prepare_out(
    out_dir,
    model_dir,
    dataset,
    tracking: str,
    names,
    mode: Mode = DEFAULT_MODE,
    finished=finished_scenes,
) -> set[str]:
    """Make OUT ready for a run of scenes `names` and return the scenes already finished there.

    dataset: the NuScenesDataset, or any source with `dataroot` and `version` (runtime.apps.bag.BagSet);
    mode: the runtime.backends.Mode asked of the Engine; finished(out_dir) -> the names already done
    (default: finished_scenes).

    Removes the temporary files a killed run left (never trusted), and records what makes the
    scene files in OUT/run.json (model manifest sha256, tracking mode, backend, precision and head
    precision, dataset, version). A rerun with other settings over finished scenes raises UsageError
    instead of mixing them.
    """
    out_dir = Path(out_dir)
    config = {
        "format": "sparse4d-edge/run",
        "model_manifest_sha256": model_key(Path(model_dir)),
        "tracking": tracking,
        "backend": mode.backend,
        "precision": mode.precision or "the model's",
        "head_precision": mode.heads or "default",
        "data": str(Path(dataset.dataroot).resolve()),
        "version": dataset.version,
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    scenes_dir = out_dir / "scenes"
    if scenes_dir.is_dir():
        for stale in scenes_dir.glob(".*.tmp*"):
            stale.unlink()
    done = finished(out_dir)
    ours = done & set(names)
    path = out_dir / RUN_FILE
    if path.is_file() and ours:
        try:
            old = json.loads(path.read_text())
        except json.JSONDecodeError:
            old = {}
        old.setdefault("head_precision", "default")  # run.json files written before the setting existed
        diff = [k for k in config if old.get(k) != config[k]]
        if diff:
            k = diff[0]
            raise UsageError(
                f"--out: {out_dir} holds {len(ours)} scenes made with {k} = {old.get(k)!r}, not "
                f"{config[k]!r}; use another --out (or delete {scenes_dir})"
            )
    write_json_atomic(path, config)
    return done
