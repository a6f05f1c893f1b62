"""sparse4d-run --bag: recordings through runtime.Session, one bag a unit of work (runtime.apps.source).

    bags = BagSet(bag_rig_json, paths, single=True)         # the WorkSource of the recordings
    result = bags.run(engine, name, bank=InstanceBankConfig())  # read_bag: the lines of tracks.jsonl, the BagRun
    bags.write(OUT, name, result, plan)                     # tracks.jsonl, the submissions, summary.json

A bag's result is OUT/tracks.jsonl (one line per frame, track_line) and OUT/summary.json (the BagRun
and the completion record), in OUT itself for a single bag and OUT/<name>/ for several; when the bag
rig records the scene's sample tokens, also the nuScenes submissions (write_submissions). The same
result comes back from a Ray worker (runtime.apps.fleet), which the driver writes the same way.
"""

from __future__ import annotations

import copy
import json
from contextlib import closing
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from runtime.apps import UsageError, plural
from runtime.apps.resume import RECORD_KEY, Untrusted, differences, file_identity, input_identity, sha256_json
from runtime.apps.source import FrameClock, detections_of, floats, ints, rates
from runtime.atomic import write_text_atomic
from runtime.jsonio import read_json, write_json

TRACKS_FILE = "tracks.jsonl"
BAG_SUMMARY_FILE = "summary.json"
TRACK_FORMAT = "sparse4d-edge/track-frame"
BAG_TF_TOPIC = "/sparse4d/tf"  # the model frame's transform beside the bag's own /tf (docs/viewers.md)


def track_line(bf, result, camera_names: list[str], counts: dict) -> dict:
    """One line of tracks.jsonl: the frame's stamp, its boxes in the model, ego and global frames
    ([N, 10] x, y, z, w, l, h, yaw, vx, vy, vz), labels (class ids, as in a scene file) and names,
    scores and track ids, which cameras were present (their image stamps in ns, null when missing)
    and the running counts of what was dropped."""
    return {
        "format": TRACK_FORMAT,
        "frame": bf.index,
        "stamp_ns": bf.stamp_ns,
        "stamp": result.timestamp,
        "cameras": dict(zip(camera_names, bf.camera_stamps_ns)),
        "first_frame": bool(result.first_frame),
        "boxes": floats(result.boxes),
        "boxes_ego": None if result.boxes_ego is None else floats(result.boxes_ego),
        "boxes_global": floats(result.boxes_global),
        "labels": ints(result.labels),
        "names": result.names,
        "scores": floats(result.scores),
        "cls_scores": floats(result.cls_scores),
        "track_ids": ints(result.track_ids),
        "lidar2ego": None if result.lidar2ego is None else floats(result.lidar2ego),
        "ego2global": floats(bf.frame.ego2global),
        "drops": dict(counts),
    }


@dataclass
class BagRun:
    """What one bag's run did: frames run, the reader's counts (BagStats.to_json), the seconds opening the
    bag (pass 1: CameraInfo, tf, the first image of each camera), per-frame seconds (read: reading,
    decoding, synchronisation, undistortion and poses; step: Session.step), the bank resets from
    anchor stamps that went backwards (counted by the synchroniser, runtime.sync), and the boxes written."""

    bag: str
    open_s: float = 0.0
    frames: int = 0
    stats: dict = field(default_factory=dict)
    read_s: list[float] = field(default_factory=list)
    step_s: list[float] = field(default_factory=list)
    resets: int = 0
    boxes: int = 0
    submissions: dict | None = None  # write_submissions' counts (None: the bag rig records no sample tokens)

    def to_json(self) -> dict:
        n = self.frames
        read, step = sum(self.read_s), sum(self.step_s)
        return {
            "bag": self.bag,
            "frames": n,
            "boxes": self.boxes,
            "resets": self.resets,
            "submissions": self.submissions,
            "open_s": self.open_s,
            **self.stats,
            **rates(self.read_s, self.step_s),
            "read_ms_mean": 1000 * read / n if n else None,
            "step_ms_mean": 1000 * step / n if n else None,
        }


@dataclass
class BagResult:
    """One bag's result as read_bag returns it (and a Ray worker sends it): the BagRun and the lines of
    its tracks.jsonl (track_line dicts, in frame order). damaged: where a damaged bag ended (None: clean)."""

    run: BagRun
    lines: list[dict]

    @property
    def damaged(self) -> str | None:
        return self.run.stats.get("damaged")

    @property
    def read_s(self) -> list[float]:
        return self.run.read_s

    @property
    def step_s(self) -> list[float]:
        return self.run.step_s


def bag_samples(lines: list[dict], scene) -> tuple[dict, int]:
    """The nuScenes samples of the lines of a tracks.jsonl: each line whose stamp_ns is a keyframe's anchor
    stamp in `scene` (runtime.bag.SceneSamples, the bag rig's nuscenes part), under its sample token, in
    frame order -> ({token: runtime.nuscenes_io.Sample}, the number of lines that are no keyframe)."""
    from runtime.nuscenes_io import Sample

    token_at = scene.token_at()
    samples, other = {}, 0
    for t in lines:
        token = token_at.get(t["stamp_ns"])
        if token is None:
            other += 1
            continue
        det = detections_of({**t, "labels": line_labels(t)})
        samples[token] = Sample(det, np.asarray(t["lidar2ego"]), np.asarray(t["ego2global"]))
    return samples, other


def line_labels(line: dict) -> list[int]:
    """The class ids of a tracks.jsonl line: `labels`; a line of version 0.x, whose `labels` held the
    class names, has them under `label_ids`."""
    return line["label_ids"] if "label_ids" in line else line["labels"]


def write_submissions(out_dir, lines: list[dict], bag_rig) -> dict | None:
    """OUT/results_nusc.json and OUT/tracking_nusc.json (the names and writers of a dataset run,
    atomic) of the keyframes among the lines of a tracks.jsonl (bag_samples) -> {"scene", "samples"
    (written), "keyframes" (of the scene), "other_frames", "boxes"}. None, and nothing written, when
    the bag rig records no sample tokens (no nuscenes part); nothing written when no frame is a keyframe."""
    from runtime.apps.scenes import DETECTION_FILE, TRACKING_FILE
    from runtime.nuscenes_io import write_detection_json, write_tracking_json

    scene = bag_rig.nuscenes
    if scene is None:
        return None
    samples, other = bag_samples(lines, scene)
    counts = {
        "scene": scene.scene,
        "samples": len(samples),
        "keyframes": len(scene.samples),
        "other_frames": other,
        "boxes": sum(len(s.results.scores) for s in samples.values()),
    }
    if samples:
        write_detection_json(Path(out_dir) / DETECTION_FILE, samples)
        write_tracking_json(Path(out_dir) / TRACKING_FILE, samples)
    return counts


def viewer_names(reader):
    """runtime.viz.ChannelNames that line up with the recording: its tf frame ids, the default
    detection and annotation topics (/<CAM>/annotations, as docs/viewers.md lists them). The images,
    their calibrations and the transforms the bag already has are not written again (open the bag and
    the MCAP together in Foxglove); only the model frame's transform is, on BAG_TF_TOPIC, when the bag
    rig gives lidar2ego instead of a tf frame (else that topic is not written at all)."""
    from runtime.viz import ChannelNames

    rig = reader.bag_rig
    return ChannelNames(
        fixed_frame=rig.fixed_frame,
        vehicle_frame=rig.vehicle_frame,
        model_frame=rig.model_frame,
        camera_frames={c.name: m.frame_id for c, m in zip(rig.cameras, reader.cameras)},
        image_topics=dict.fromkeys(rig.names),
        calibration_topics=dict.fromkeys(rig.names),
        tf_topic=None if rig.lidar2ego is None else BAG_TF_TOPIC,
        tf_parts=() if rig.lidar2ego is None else ("model",),
    )


def bag_view(bf, result, reader):
    """The runtime.viz.ViewFrame of one frame of a recording: the anchor's stamp, each camera's own
    stamp and projection, the original compressed bytes (which the reader keeps only for the viewers)."""
    from runtime.viz import ViewFrame

    return ViewFrame(
        stamp_ns=bf.stamp_ns,
        result=result,
        rig=reader.rig,
        lidar2img=bf.frame.lidar2img,
        ego2global=bf.frame.ego2global,
        lidar2ego=reader.lidar2ego,
        images=bf.frame.images,
        # the original bytes where they are the image the network saw (not reduced, not undistorted)
        jpeg=[
            b if cam.encoding == "jpeg" and reader.reduce == 1 and model.maps is None else None
            for b, cam, model in zip(bf.compressed, reader.bag_rig.cameras, reader.cameras)
        ],
        camera_stamps_ns=bf.camera_stamps_ns,
        scene=reader.path.name,
    )


def read_bag(
    engine,
    bag_path,
    bag_rig,
    bank=None,
    on_frame=None,
    progress=False,
    viewers=(),
    on_open=None,
    decode_reduce: int = 1,
    prefetch: int = 0,
) -> BagResult:
    """Run one recording through a fresh runtime.Session -> its BagResult (nothing is written).

    bag_rig: a runtime.bag.BagRig; bank: the Session's runtime.InstanceBankConfig (None: the default,
    paper tracking); prefetch: frames read and decoded ahead on a thread (0: none);
    on_frame(i, seconds) after each frame; on_open() once the bag opened and passed its checks
    (sparse4d-run writes OUT/run.json there); progress: the reader's own bar over the anchors;
    viewers: runtime.viz.Recorders (or empty), given the bag's own topics and frame ids (viewer_names)
    and each frame (bag_view). A damaged bag ends early, keeping the frames before the damage (the
    run's stats name it). A configuration error (a missing topic, a broken tf chain, ...) raises
    runtime.bag.BagError before the first frame.
    """
    import time

    import runtime
    from runtime.bag import BagReader

    run = BagRun(bag=str(bag_path))
    lines: list[dict] = []
    t_open = time.perf_counter()
    with BagReader(bag_path, bag_rig, input_size=engine.image_size, decode_reduce=decode_reduce) as reader:
        run.open_s = time.perf_counter() - t_open
        session = runtime.Session(engine, rig=reader.rig, bank=bank)
        if on_open is not None:
            on_open()
        if viewers:
            viewers.use_names(viewer_names(reader))
        clock = FrameClock(run.read_s, run.step_s)
        frames = reader.frames(progress=progress, prefetch=prefetch, keep_compressed=bool(viewers))
        with closing(frames):
            for bf, result in clock.run(frames, lambda bf: session.step(bf.frame), on_frame):
                sync = reader.stats.sync
                run.resets += result.reset == runtime.RESET_BACKWARDS  # the Session says why it reset its bank
                counts = {
                    "skipped_no_pose": len(reader.stats.skipped_no_pose),
                    "dropped": sync.dropped,
                    "missing_cameras": sum(sync.missing.values()),
                    "resets": run.resets,
                }
                lines.append(track_line(bf, result, reader.bag_rig.names, counts))
                if viewers:
                    viewers.add(bag_view(bf, result, reader))
                run.frames += 1
                run.boxes += len(result)
        run.stats = reader.stats.to_json()
    return BagResult(run, lines)


def write_bag_result(out_dir, result: BagResult, bag_rig, extra: dict | None = None, record: dict | None = None):
    """Write a bag's result into out_dir: the nuScenes submissions (when the bag rig records the scene's
    sample tokens), then tracks.jsonl, then summary.json (the BagRun's JSON and `extra`; with `record`, the
    completion record, to which the identity of tracks.jsonl is added), each atomically: summary.json,
    the last, marks a whole result."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    result.run.submissions = write_submissions(out_dir, result.lines, bag_rig)
    write_text_atomic(out_dir / TRACKS_FILE, "".join(json.dumps(line) + "\n" for line in result.lines))
    summary = {**result.run.to_json(), **(extra or {})}
    if record is not None:
        summary[RECORD_KEY] = {**record, "tracks": file_identity(out_dir / TRACKS_FILE, mtime=False)}
    write_json(out_dir / BAG_SUMMARY_FILE, summary)


def run_bag(engine, bag_path, bag_rig, out_dir, environment: dict | None = None, **options) -> BagRun:
    """read_bag, then write_bag_result into out_dir (summary.json: the BagRun and `environment`,
    runtime.environment.run_environment's record) -> the BagRun. options: read_bag's."""
    result = read_bag(engine, bag_path, bag_rig, **options)
    write_bag_result(out_dir, result, bag_rig, extra=None if environment is None else {"environment": environment})
    return result.run


def bag_lines(info: dict, out: Path) -> list[str]:
    """The console lines of one bag's run (its summary.json)."""
    from runtime.apps.scenes import DETECTION_FILE, TRACKING_FILE

    lines = [
        f"{info['bag']}: {plural(info['frames'], 'frame')} ({info['fps_end_to_end'] or 0:.2f} FPS end to end; "
        f"reading + decoding {info['read_ms_mean'] or 0:.1f} ms, Session.step {info['step_ms_mean'] or 0:.1f} ms "
        f"a frame), {plural(info['boxes'], 'box', 'boxes')} -> {out / TRACKS_FILE}"
    ]
    missing = {k: v for k, v in info["missing_cameras"].items() if v}
    if info["skipped_no_pose"] or info["resets"] or missing:
        lines.append(
            f"{info['bag']}: {plural(info['skipped_no_pose'], 'frame')} skipped (pose outside the recorded tf "
            f"range), {plural(info['resets'], 'bank reset')} (stamps going backwards), frames missing a camera "
            f"{missing}"
        )
    sub = info.get("submissions")
    if sub and sub["samples"]:
        lines.append(
            f"{info['bag']}: {sub['samples']} of the {sub['keyframes']} keyframes of scene {sub['scene']!r} -> "
            f"{out / DETECTION_FILE} and {out / TRACKING_FILE} (score them with sparse4d-eval --data DATASET)"
        )
    elif sub:
        lines.append(
            f"{info['bag']}: no frame is a keyframe of scene {sub['scene']!r} of the bag rig (no anchor stamp "
            "matches its sample stamps), so no nuScenes submission is written"
        )
    if info["damaged"]:
        kept = "frame before it is" if info["frames"] == 1 else "frames before it are"
        lines.append(f"error: damaged bag {info['damaged']}; the {info['frames']} {kept} kept")
    return lines


class BagSet:
    """The recordings of one `sparse4d-run --bag` as the units of a run (runtime.apps.source.WorkSource):
    their names (file or folder name without the suffix, unique), paths, the bag rig, and where each
    one's output goes (OUT itself for a single bag, OUT/<name>/ for several). A bag's completion record
    is the `completion` key of its summary.json, written after its tracks.jsonl (write)."""

    noun = "bag"
    camera_flag = "--bag-rig"
    camera_owner = "the bag rig names"

    def __init__(self, bag_rig_path, paths, single: bool, decode_reduce: int = 1):
        from runtime.bag import bag_paths
        from runtime.bag_rig import BagRig

        self.decode_reduce = decode_reduce
        self.bag_rig_path = Path(bag_rig_path).resolve()
        self.bag_rig = BagRig.from_json(bag_rig_path)
        self.single = single
        self.paths: dict[str, str] = {}
        for p in paths:
            path = bag_paths(p)[0].resolve()
            name = path.name.removesuffix(path.suffix) if path.suffix else path.name
            if name in self.paths:
                raise UsageError(
                    f"--bag: {self.paths[name]} and {path} share the name {name!r}; each writes OUT/{name}/"
                )
            self.paths[name] = str(path)
        self.names = list(self.paths)
        self.cameras = list(self.bag_rig.names)
        # what shapes every bag's output besides the run's settings
        self.settings = {"decode_reduce": decode_reduce, "bag_rig_sha256": sha256_json(self.bag_rig.to_dict())}

    def only(self, names: list[str]) -> BagSet:
        """The same recordings, restricted to `names` (--scenes)."""
        kept = copy.copy(self)
        kept.names = list(names)
        return kept

    def out_of(self, out_dir, name: str) -> Path:
        return Path(out_dir) if self.single else Path(out_dir) / name

    def label(self, name: str) -> str:
        return self.paths[name]

    def frames(self, name: str) -> int:
        """Anchor-camera messages in the bag, from its metadata (the frames to expect)."""
        from runtime.bag import anchor_count

        return anchor_count(self.paths[name], self.bag_rig)

    def describe(self) -> None:
        return None  # each bag is named by its own lines (done before, rerun, its result)

    def run(self, engine, name: str, *, bank, on_frame=None, on_open=None, viewers=()) -> BagResult:
        return read_bag(
            engine,
            self.paths[name],
            self.bag_rig,
            bank=bank,
            on_frame=on_frame,
            on_open=on_open,
            viewers=viewers,
            decode_reduce=self.decode_reduce,
        )

    def write(self, out_dir, name: str, result: BagResult, plan, environment: dict | None = None) -> str | None:
        """Write the bag's result (write_bag_result) with its completion record (plan.record) in
        summary.json, the last file; returns where a damaged bag ended (None: clean)."""
        extra = None if environment is None else {"environment": environment}
        record = plan.record(name, damage=result.damaged)
        write_bag_result(self.out_of(out_dir, name), result, self.bag_rig, extra=extra, record=record)
        return result.damaged

    def result_path(self, out_dir, name: str) -> Path:
        return self.out_of(out_dir, name) / TRACKS_FILE

    def lines(self, out_dir, name: str, result: BagResult) -> list[str]:
        return bag_lines(result.run.to_json(), self.out_of(out_dir, name))

    def worker_source(self) -> BagSet:
        return self  # the paths are absolute, the bag rig travels with it

    what = "--bag"  # the setting an error in open() names

    def open(self) -> BagSet:
        return self

    def merge(self, out_dir, plan) -> list[str]:
        return []  # each bag's submissions are written with it

    def finish(self, out_dir, plan, results: dict, totals: dict) -> tuple[list[str], list[str], int]:
        """The end of a single-process run: OUT/summary.json of several bags ({bags, threads, environment})
        -> (no lines, no lines, exit code 1 when a bag was damaged, else 0)."""
        if not self.single:
            runs = [r.run.to_json() for r in results.values()]
            write_json(
                Path(out_dir) / BAG_SUMMARY_FILE,
                {"bags": runs, "threads": totals["threads"], "environment": totals["environment"]},
            )
        return [], [], 1 if any(r.damaged for r in results.values()) else 0

    def identity(self, name: str) -> dict:
        """The bag as its completion record names it (runtime.apps.resume.input_identity)."""
        return input_identity(self.paths[name])

    def stored(self, out_dir: Path, name: str) -> dict | None:
        """The completion record of the bag's result in OUT; None when there is none; Untrusted when it
        is not whole (no summary.json, no record, tracks.jsonl missing or not the file it names)."""
        out = self.out_of(out_dir, name)
        tracks, summary_path = out / TRACKS_FILE, out / BAG_SUMMARY_FILE
        if not tracks.exists() and not summary_path.exists():
            return None
        try:
            summary = read_json(summary_path, strict=False)
        except (OSError, ValueError) as e:
            raise Untrusted(f"its result is incomplete ({summary_path} is not readable: {e})") from None
        record = summary.get(RECORD_KEY) if isinstance(summary, dict) else None
        if not isinstance(record, dict):
            raise Untrusted(f"its result {summary_path} has no completion record (written by an older version)")
        if not tracks.is_file():
            raise Untrusted(f"its result is incomplete ({tracks} is missing)")
        changes = differences(record.get("tracks"), file_identity(tracks, mtime=False))
        if changes:
            raise Untrusted(f"its result is damaged ({tracks} is not the file its run wrote: {', '.join(changes)})")
        return record

    def results(self, out_dir: Path, names: list[str]) -> list[Path]:
        """What to delete to start the bags `names` over: OUT/tracks.jsonl and OUT/summary.json of a single
        bag, the OUT/<name> folders of several."""
        if self.single:
            return [p for p in (Path(out_dir) / TRACKS_FILE, Path(out_dir) / BAG_SUMMARY_FILE) if p.exists()]
        return [self.out_of(out_dir, n) for n in names]

    def temporaries(self, out_dir: Path) -> list[Path]:
        """The temporary files a killed run left in the bags' folders."""
        folders = {self.out_of(out_dir, n) for n in self.names}
        return [p for f in folders if f.is_dir() for p in f.glob(".*.tmp*")]

    def run_record(self, plan) -> dict:
        """What OUT/run.json says of the input: the bags of the run (name and identity) and the bag rig."""
        return {"bags": [{"name": n, **plan.inputs[n]} for n in plan.names], "bag_rig": str(self.bag_rig_path)}
