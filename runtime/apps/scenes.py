"""The scene files of a run over a dataset, shared by sparse4d-run (runtime.apps.run) and its Ray path
(runtime.apps.fleet): one fresh Session per scene, each scene written as it ends, merged at the end.

    run_scene(engine, dataset, name) -> SceneResult    # one scene, keyframes in temporal order
    DatasetScenes(dataset)                              # the scenes as units of runtime.apps.resume
    write_scene_result(OUT, name, result, record)       # OUT/scenes/<scene>.json, atomically
    finished_scenes(OUT), read_scene_result(path)
    merge_results(OUT, dataset, settings)               # OUT/results_nusc.json, OUT/tracking_nusc.json

A scene file is written atomically (temporary file + os.replace) as soon as its scene ends, with
its completion record (runtime.apps.resume): the scene's input (keyframe tokens, table records,
image files' sizes and modification times) and the settings. A rerun skips a scene only when its
file names the same input and settings now; an interrupted run leaves only complete scene files.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from runtime.apps import UsageError, plural
from runtime.apps.resume import RECORD_KEY, Untrusted, sha256_json, unit_state
from runtime.apps.resume import RUN_FILE as RUN_FILE  # re-exported (sparse4d-report reads it from here)
from runtime.apps.resume import model_key as model_key
from runtime.apps.source import FrameClock, detections_of, floats, ints, select
from runtime.errors import InputError, MissingFile
from runtime.jsonio import read_json, write_json
from runtime.nuscenes_io import (
    Sample,
    write_detection_json,
    write_tracking_json,
)

SCENE_FORMAT = "sparse4d-edge/scene-result"
SCENE_VERSION = 1
DETECTION_FILE = "results_nusc.json"
TRACKING_FILE = "tracking_nusc.json"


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

    @property
    def read_s(self) -> list[float]:
        return self.load_s


def run_scene(engine, dataset, scene_name: str, bank=None, on_frame=None, on_result=None, on_open=None) -> SceneResult:
    """Run one scene with a fresh runtime.Session, keyframes in temporal order.

    engine: runtime.Engine; dataset: runtime.dataset.NuScenesDataset; bank: the Session's
    runtime.InstanceBankConfig (None: the default, paper tracking); on_frame: optional
    callable(frame_index, seconds) after each frame (progress); on_result: optional
    callable(keyframe, frame, result, rig) after each step, outside the timings (the viewers);
    on_open: optional callable() once the scene's rig is built, before its first frame.
    """
    import runtime

    bank = runtime.InstanceBankConfig() if bank is None else bank
    rig = dataset.rig(scene_name, input_size=tuple(engine.image_size))
    session = runtime.Session(engine, rig=rig, bank=bank)
    if on_open is not None:
        on_open()
    clock = FrameClock()
    result = SceneResult(scene=dataset.scene_named(scene_name).name, tracking=bank.tracking, samples=[])
    result.load_s, result.step_s = clock.read_s, clock.step_s
    frames = ((kf, kf.frame()) for kf in dataset.keyframes(scene_name))
    for (kf, frame), r in clock.run(frames, lambda item: session.step(item[1]), on_frame):
        result.samples.append(
            {
                "token": kf.token,
                "timestamp": kf.timestamp,
                "lidar2ego": kf.lidar2ego.tolist(),
                "ego2global": kf.ego2global.tolist(),
                "boxes": floats(r.boxes),
                "scores": floats(r.scores),
                "cls_scores": floats(r.cls_scores),
                "labels": ints(r.labels),
                "track_ids": ints(r.track_ids),
            }
        )
        if on_result is not None:
            on_result(kf, frame, r, rig)
    return result


def _scene_path(out_dir, scene_name: str) -> Path:
    if not scene_name or "/" in scene_name or "\\" in scene_name or scene_name.startswith("."):
        raise ValueError(f"scene_name: expected a plain file name, got {scene_name!r}")
    return Path(out_dir) / "scenes" / f"{scene_name}.json"


def write_scene_result(out_dir, scene_name: str, result: SceneResult, record: dict | None = None) -> Path:
    """Write OUT/scenes/<scene>.json atomically; returns the path. Timings are not written.

    record: the scene's completion record (runtime.apps.resume.Plan.record); a file without one is
    never taken for a finished scene."""
    path = _scene_path(out_dir, scene_name)
    data = {
        "format": SCENE_FORMAT,
        "version": SCENE_VERSION,
        "scene": scene_name,
        "tracking": result.tracking,
        "samples": result.samples,
    }
    if record is not None:
        data[RECORD_KEY] = record
    write_json(path, data, indent=None)  # a scene's boxes: too many to indent
    return path


def read_scene_result(path) -> dict:
    """The JSON of a scene file; ValueError naming the file if it is not one."""
    try:
        data = read_json(path, strict=False)
    except (InputError, MissingFile) as exc:
        detail = exc.detail if isinstance(exc, InputError) else "no such file"
        raise InputError(None, f"not a readable scene result ({detail})", path) from None
    if not isinstance(data, dict) or data.get("format") != SCENE_FORMAT or data.get("version") != SCENE_VERSION:
        raise ValueError(f"{path}: expected format {SCENE_FORMAT!r} version {SCENE_VERSION}")
    return data


def finished_scenes(out_dir) -> set[str]:
    """Names of the scenes with a scene file in OUT/scenes (temporary files are ignored); whether each
    is still a finished scene of this run's input is DatasetScenes' question (runtime.apps.resume)."""
    folder = Path(out_dir) / "scenes"
    if not folder.is_dir():
        return set()
    return {p.stem for p in folder.glob("*.json") if not p.name.startswith(".")}


def scene_identity(dataset, scene_name: str) -> dict:
    """The input of one scene as its completion record names it: {frames, cameras, tokens_sha256,
    records_sha256 (the sample record and the sample_data, calibrated_sensor and ego_pose records of every
    channel of every keyframe, as stored), files_sha256 (each image's file name, size and modification
    time; None for a missing file, which the run reports)}. Paths are relative to the dataset root, so a
    copy of a dataset that keeps the modification times (cp -p, rsync -a) is the same input. A record
    the tables lack is named in its place (the scene's run reports it, as without resume)."""
    from runtime.dataset import LIDAR_CHANNEL, DatasetError

    tokens = dataset.scene_named(scene_name).sample_tokens
    records, files = [], []
    for tok in tokens:
        entry = [dataset.sample.get(tok)]
        for ch in (LIDAR_CHANNEL, *dataset.camera_channels):
            try:
                sd, calib, pose = dataset.sensor_records(tok, ch)
            except (DatasetError, KeyError) as e:
                entry.append([ch, f"missing: {e!r}"])
                continue
            entry.append([ch, sd, calib, pose])
            if ch != LIDAR_CHANNEL:
                name = sd.get("filename", "")
                try:
                    st = (Path(dataset.dataroot) / name).stat()
                    files.append([name, st.st_size, st.st_mtime_ns])
                except OSError:
                    files.append([name, None, None])
        records.append(entry)
    return {
        "frames": len(tokens),
        "cameras": list(dataset.camera_channels),
        "tokens_sha256": sha256_json(tokens),
        "records_sha256": sha256_json(records),
        "files_sha256": sha256_json(files),
    }


def open_scenes(data, version: str | None = None, split: str | None = None, only=None) -> DatasetScenes:
    """The scenes of the dataset at `data` (its table version, split) that `only` (--scenes) keeps, in
    dataset order; UsageError when none is left."""
    from runtime.dataset import NuScenesDataset

    dataset = NuScenesDataset(data, version=version, split=split)
    names = select([s.name for s in dataset.scenes], only, "scene")
    if not names:
        raise UsageError(f"--split: no scenes in split {split!r} of {data}")
    return DatasetScenes(dataset, names)


class DatasetScenes:
    """The scenes of a runtime.dataset.NuScenesDataset as the units of a run (runtime.apps.source.WorkSource):
    names (default: every scene of the dataset, in its order), each one's result OUT/scenes/<scene>.json
    with its completion record inside it, and the merged submissions at the end."""

    noun = "scene"
    settings: dict = {}
    camera_flag = "--model"
    camera_owner = "the dataset has"

    def __init__(self, dataset, names: list[str] | None = None):
        self.dataset = dataset
        self.names = [s.name for s in dataset.scenes] if names is None else list(names)
        self.cameras = list(dataset.camera_channels)

    def label(self, name: str) -> str:
        return name

    def frames(self, name: str) -> int:
        return len(self.dataset.scene_named(name).sample_tokens)

    def describe(self) -> str:
        return f"{self.dataset.dataroot} {self.dataset.version} split {self.dataset.split or 'all'}"

    def run(self, engine, name: str, *, bank, on_frame=None, on_open=None, viewers=()) -> SceneResult:
        """The scene through a fresh Session (run_scene); viewers: runtime.viz.Recorders (or empty)."""
        from runtime.apps.viewers import dataset_hook

        hook = dataset_hook(viewers, self.dataset)
        return run_scene(engine, self.dataset, name, bank=bank, on_frame=on_frame, on_result=hook, on_open=on_open)

    def write(self, out_dir: Path, name: str, result: SceneResult, plan, environment: dict | None = None) -> None:
        write_scene_result(out_dir, name, result, plan.record(name))

    def result_path(self, out_dir: Path, name: str) -> None:
        return None  # a scene done before is counted in the run's first line, not named

    def lines(self, out_dir: Path, name: str, result: SceneResult) -> list[str]:
        wall = sum(result.step_s) + sum(result.load_s)
        return [
            f"{name}: {plural(result.frames, 'frame')} in {wall:.1f} s ({result.frames / wall if wall else 0:.2f} FPS)"
        ]

    def worker_source(self) -> SceneSpec:
        """Absolute paths: the dataset root and a scene-list file, which the workers open too."""
        split = self.dataset.split
        if split is not None and split.endswith(".json") and Path(split).is_file():
            split = str(Path(split).resolve())
        return SceneSpec(str(Path(self.dataset.dataroot).resolve()), self.dataset.version, split)

    def merge(self, out_dir: Path, plan) -> list[str]:
        """Merge the finished scenes into the submissions (merge_results) -> a line per scene left out."""
        return _stale_lines(merge_results(out_dir, self.dataset, plan.settings))

    def finish(self, out_dir: Path, plan, results: dict, totals: dict) -> tuple[list[str], list[str], int]:
        """The end of a single-process run: the merged submissions and OUT/run_summary.json (`totals`:
        the run's frames, rates, threads and environment) -> (notes for stderr, what was written for
        stdout, exit code 0)."""
        merged = merge_results(out_dir, self.dataset, plan.settings)
        summary = {
            "scenes_run": len(results),
            "frames_run": totals["frames_run"],
            "scenes_merged": len(merged["scenes"]),
            "missing_scenes": merged["missing"],
            **{k: v for k, v in totals.items() if k != "frames_run"},
        }
        write_json(Path(out_dir) / "run_summary.json", summary)
        lines = _stale_lines(merged)
        wrote = (
            f"wrote {Path(out_dir) / DETECTION_FILE} and {Path(out_dir) / TRACKING_FILE} "
            f"({plural(merged['samples'], 'sample')}, {plural(len(merged['scenes']), 'scene')}, "
            f"{plural(merged['boxes'], 'box', 'boxes')})"
        )
        if merged["samples"] and not merged["boxes"] and plan.settings.get("tracking") == "paper":
            lines.append(
                "note: no box in any sample. With --tracking paper (Algorithm 1) a frame's result holds "
                "only the instances whose confidence reaches T = 0.25; a weakly trained model may have none "
                "(sparse4d-eval then scores nothing). --tracking official writes every decoded instance."
            )
        return lines, [wrote], 0

    def identity(self, name: str) -> dict:
        return scene_identity(self.dataset, name)

    def stored(self, out_dir: Path, name: str) -> dict | None:
        path = _scene_path(out_dir, name)
        if not path.exists():
            return None
        try:
            data = read_scene_result(path)
        except ValueError as e:
            raise Untrusted(f"its result is not readable ({e})") from None
        if data.get("scene") != name or not isinstance(data.get("samples"), list):
            raise Untrusted(f"its result {path} is not this scene's (scene {data.get('scene')!r})")
        if RECORD_KEY not in data:
            raise Untrusted(f"its result {path} has no completion record (written by an older version)")
        return data[RECORD_KEY]

    def results(self, out_dir: Path, names: list[str]) -> list[Path]:
        return [Path(out_dir) / "scenes"]

    def temporaries(self, out_dir: Path) -> list[Path]:
        folder = Path(out_dir) / "scenes"
        return list(folder.glob(".*.tmp*")) if folder.is_dir() else []

    def run_record(self, plan) -> dict:
        return {"data": str(Path(self.dataset.dataroot).resolve()), "version": self.dataset.version}


@dataclass(frozen=True)
class SceneSpec:
    """What a Ray worker opens to run the scenes of a dataset: DATAROOT (a path every node sees), the
    table version and the split (a name, or a scene-list file every node sees)."""

    dataroot: str
    version: str | None
    split: str | None

    what = "dataroot"  # the setting an error in open() names

    def open(self) -> DatasetScenes:
        """The DatasetScenes on this node (MissingFile when DATAROOT is not a folder here)."""
        from runtime.dataset import NuScenesDataset

        if not Path(self.dataroot).is_dir():
            raise MissingFile(f"no such directory {self.dataroot!r}")
        return DatasetScenes(NuScenesDataset(self.dataroot, version=self.version, split=self.split))

    def __str__(self) -> str:
        return self.dataroot


def _stale_lines(merged: dict) -> list[str]:
    return [f"{n}: not merged: {why} (run it again with --scenes {n})" for n, why in merged["stale"].items()]


def merge_results(out_dir, dataset, settings: dict) -> dict:
    """Merge the finished scenes of `dataset` (in its order) into OUT/results_nusc.json and
    OUT/tracking_nusc.json with the runtime.nuscenes_io writers (atomic). A scene counts as finished
    when its completion record matches its input now and `settings` (runtime.apps.resume.Plan.settings).

    Returns {"scenes": merged names, "missing": the others, "stale": {name: why its file was left out}
    (scene files that do not match), "samples": count, "boxes": the detections in all merged samples}.
    ValueError naming the file when a scene file does not hold that scene's keyframes.
    """
    out_dir = Path(out_dir)
    units = DatasetScenes(dataset)
    samples: dict[str, Sample] = {}
    merged, missing, stale, boxes = [], [], {}, 0
    for scene in dataset.scenes:
        state = unit_state(units, out_dir, scene.name, settings, units.identity(scene.name))
        if state.kind != "done":
            missing.append(scene.name)
            if state.kind != "new":
                stale[scene.name] = state.reason or "made with {} = {!r}, not {!r}".format(*state.conflict)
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
            res = detections_of(s)
            samples[s["token"]] = Sample(res, np.asarray(s["lidar2ego"]), np.asarray(s["ego2global"]))
            boxes += len(res.scores)
        merged.append(scene.name)
    write_detection_json(out_dir / DETECTION_FILE, samples)
    write_tracking_json(out_dir / TRACKING_FILE, samples)
    return {"scenes": merged, "missing": missing, "stale": stale, "samples": len(samples), "boxes": boxes}
