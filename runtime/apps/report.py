"""sparse4d-report: a static HTML report of a sparse4d-run folder (and its sparse4d-eval metrics).

    sparse4d-report RUN_DIR [--metrics METRICS_DIR] [--data DIR] --out REPORT_DIR

REPORT_DIR/index.html opens from file:// in any browser: no server, no script, no external
resource; the style sheet and the pictures lie beside it. It holds:

- the run's settings: model (preset, input size), tracking, backend and precision per graph,
  threads, package versions and CPU (OUT/run.json and the environment record of
  OUT/run_summary.json, or OUT/fleet_summary.json for a `--ray` run);
- the metrics of METRICS_DIR/metrics.json: mAP, NDS, the TP errors, per-class AP as bars, the
  per-class precision/recall curves (METRICS_DIR/pr_curves.json), the duplicate rate per class
  (sparse4d-eval's, runtime.duplicates), AMOTA, AMOTP, IDS and the rest;
- for a fleet run, the per-worker summary;
- the worst scenes by the per-scene score below, linked to their pages, and every scene;
- one page per scene (scenes/<scene>.html): its counts, a track timeline (ids by frames, sorted by
  id, ID changes marked) and, for the chosen frames (the first, the worst, the last), the six cameras
  and a bird's-eye view with the predictions, beside the same with the ground truth.

A `sparse4d-run --bag` folder (OUT/tracks.jsonl, or OUT/<bag>/tracks.jsonl for several bags) gets the
same settings and metrics, a row per bag and one page per bag (bags/<bag>.html): its counts, the
track timeline of the drawn boxes and the chosen frames (the first, the one with the most boxes, the
last) drawn on the bag's own images, which are read again from the bag (the `bags` extra). A
recording has no ground truth here, so there is no per-bag score: the metrics are sparse4d-eval's on
the run's results_nusc.json.

The per-scene score is F1 = 2 TP / (2 TP + FP + FN) of the drawn predictions against the ground
truth. Drawn predictions are those with a track id and cls_score >= 0.2 (the boxes of the tracking
submission, runtime.nuscenes_io.TRACKING_THRESHOLD). The ground truth is what the nuScenes evaluation
keeps: the 10 classes, at least one lidar or radar point, within the class range. A prediction matches
the nearest unmatched ground-truth box of its class whose centre lies within 2 m in the ground plane,
taking the predictions by score, highest first (the devkit's matching, at its 2 m threshold). An
ID change (the report's count) is a ground-truth object matched to another track id than at its
previous match; the devkit's IDS counts otherwise and is shown apart, labelled as the devkit's.
The score is a ranking aid, not a nuScenes metric: the metrics section has those.

Bad input (not a run folder, no metrics.json, a dataset that is not there, an --out that is
not a report) is one line and exit code 2; another tool's folder (sparse4d-eval's, a dataset, the
demo's) is named as what it is, with what to pass instead. The report is built in a temporary folder beside
REPORT_DIR and renamed into place at the end, so REPORT_DIR never holds a half-built report.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import quote

import cv2
import numpy as np

from runtime.apps import UsageError, add_version_argument, first_line, positive_int
from runtime.apps import report_html as H
from runtime.apps.bag_runner import BAG_SUMMARY_FILE, TRACKS_FILE
from runtime.apps.cli import run_cli
from runtime.apps.scenes import DETECTION_FILE, RUN_FILE, read_scene_result
from runtime.boxes import BOX_DIM
from runtime.dataset import DatasetError
from runtime.draw import box_colors, draw_bev, draw_cameras, mosaic
from runtime.errors import InputError, MissingFile
from runtime.jsonio import atomic_dir, read_json, write_json
from runtime.nuscenes_io import TRACKING_THRESHOLD, ego_xy, evaluated_gt_mask, in_class_range

PROG = "sparse4d-report"
REPORT_FORMAT = "sparse4d-edge/report"
REPORT_FILE = "report.json"  # marks a folder as a report (a rebuild may replace it)
MATCH_DISTANCE_M = 2.0
DRAW_THRESHOLD = TRACKING_THRESHOLD
TILE_WIDTH = 320  # pixels of one camera tile in the pictures
GT_GREY = (120, 120, 120)  # ground-truth footprints under the predictions' bird's-eye view
JPEG_QUALITY = 82
BEV_RANGE_M = 50.0  # the bird's-eye views reach the largest class range of the evaluation
FLEET_FILE = "fleet_summary.json"
SUMMARY_FILE = "run_summary.json"


# -- reading the inputs --------------------------------------------------------------------------


@dataclass
class RunFolder:
    """What sparse4d-run left in OUT: run.json, the scene files (a dataset run) or the bag folders
    (a --bag run: OUT itself for one bag, OUT/<name>/ for several, each with tracks.jsonl), the summaries."""

    path: Path
    run: dict
    scene_files: dict[str, Path]  # scene name -> OUT/scenes/<scene>.json
    summary: dict | None = None  # run_summary.json
    fleet: dict | None = None  # fleet_summary.json (a --ray run)
    bags: dict[str, Path] = field(default_factory=dict)  # bag name -> its folder (tracks.jsonl, summary.json)
    bag_summary: dict | None = None  # OUT/summary.json of a --bag run

    @property
    def environment(self) -> dict | None:
        for src in (self.summary, self.fleet, self.bag_summary):
            if src and isinstance(src.get("environment"), dict):
                return src["environment"]
        return None

    @property
    def is_bag_run(self) -> bool:
        return "bag_rig" in self.run  # a --bag run's run.json names its bag rig (and its bags)


def _read_json(path: Path, what: str):
    """The JSON of a run folder's file (json's own parse: metrics hold NaN); UsageError naming `what` and the file."""
    try:
        return read_json(path, strict=False)
    except (InputError, MissingFile) as exc:
        raise UsageError(f"{what}: {exc}") from None


def _folder_kind(path: Path) -> str | None:
    """What another tool's folder is, for the line that refuses it (None: not recognised)."""
    if (path / "metrics.json").is_file():
        return "a sparse4d-eval --out folder (metrics.json): pass it as --metrics, and the --out of sparse4d-run as RUN_DIR"
    if (path / REPORT_FILE).is_file():
        return "a sparse4d-report folder: pass the --out of sparse4d-run"
    if any(p.is_dir() and (p / "sample.json").is_file() for p in path.glob("v1.0-*")):
        return "a nuScenes-layout dataset: pass it as --data, and the --out of sparse4d-run on it as RUN_DIR"
    if (path / "rig.json").is_file() and (path / "summary.json").is_file():
        return "a sparse4d-demo output folder: sparse4d-report takes the --out of sparse4d-run (--data or --bag)"
    if (path / TRACKS_FILE).is_file():
        return "a bag run's folder without its run.json: pass the --out of sparse4d-run --bag itself"
    return None


def _bag_folders(run_dir: Path, summary: dict | None) -> dict[str, Path]:
    """The finished bags of a --bag run: OUT itself for one bag (named as sparse4d-run names it, from
    its summary's bag path), else each OUT/<name>/ holding a tracks.jsonl."""
    if (run_dir / TRACKS_FILE).is_file():
        bag = Path(str((summary or {}).get("bag") or run_dir.name))
        return {bag.name.removesuffix(bag.suffix) if bag.suffix else bag.name: run_dir}
    return {p.name: p for p in sorted(run_dir.iterdir()) if p.is_dir() and (p / TRACKS_FILE).is_file()}


def read_run(run_dir) -> RunFolder:
    """The run folder (a dataset run or a --bag run); UsageError naming what is missing when RUN_DIR
    is not one, and what the folder is when it is another tool's."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        what = "a file" if run_dir.is_file() else "not there"
        raise UsageError(f"RUN_DIR: {run_dir} is {what}; expected the --out folder of sparse4d-run")
    run_file = run_dir / RUN_FILE
    if not run_file.is_file():
        kind = _folder_kind(run_dir)
        if kind is not None:
            raise UsageError(f"RUN_DIR: {run_dir} is {kind}")
        raise UsageError(f"RUN_DIR: {run_dir} is not a sparse4d-run folder (no {RUN_FILE})")
    run = _read_json(run_file, "RUN_DIR")
    if not isinstance(run, dict) or run.get("format") != "sparse4d-edge/run":
        got = run.get("format") if isinstance(run, dict) else type(run).__name__
        raise UsageError(f"RUN_DIR: {run_file}: expected format 'sparse4d-edge/run', got {got!r}")
    if "bag_rig" in run:
        summary = _read_json(run_dir / BAG_SUMMARY_FILE, "RUN_DIR") if (run_dir / BAG_SUMMARY_FILE).is_file() else None
        bags = _bag_folders(run_dir, summary)
        if not bags:
            raise UsageError(
                f"RUN_DIR: {run_dir} is a sparse4d-run --bag folder with no finished bag (no {TRACKS_FILE}); "
                "rerun the same sparse4d-run --bag command"
            )
        folder = RunFolder(run_dir, run, {}, bags=bags, bag_summary=summary)
        if (run_dir / FLEET_FILE).is_file():
            folder.fleet = _read_json(run_dir / FLEET_FILE, "RUN_DIR")
        return folder
    scenes = {p.stem: p for p in sorted((run_dir / "scenes").glob("*.json")) if not p.name.startswith(".")}
    if not scenes:
        raise UsageError(f"RUN_DIR: {run_dir / 'scenes'} holds no finished scene (run sparse4d-run first)")
    folder = RunFolder(run_dir, run, scenes)
    for name, attr in ((SUMMARY_FILE, "summary"), (FLEET_FILE, "fleet")):
        if (run_dir / name).is_file():
            setattr(folder, attr, _read_json(run_dir / name, "RUN_DIR"))
    return folder


def read_metrics(metrics_dir) -> tuple[dict, dict | None]:
    """(metrics.json, the PR curves or None) of a sparse4d-eval --out folder.

    The curves are METRICS_DIR/pr_curves.json, or (a folder written before it existed) made from
    the devkit's detection/metrics_details.json by the same function, runtime.apps.eval.pr_curves.
    """
    from runtime.apps.eval import PR_CURVES_FILE, PR_CURVES_FORMAT, pr_curves

    metrics_dir = Path(metrics_dir)
    path = metrics_dir / "metrics.json"
    if metrics_dir.is_file() and metrics_dir.name == "metrics.json":
        raise UsageError(f"--metrics: {metrics_dir} is the file; pass its folder {metrics_dir.parent}")
    if (metrics_dir / RUN_FILE).is_file():
        raise UsageError(
            f"--metrics: {metrics_dir} is a sparse4d-run folder ({RUN_FILE}): pass it as RUN_DIR, and the --out of "
            "sparse4d-eval on its results_nusc.json as --metrics"
        )
    if not path.is_file():
        raise UsageError(f"--metrics: no metrics.json in {metrics_dir} (expected the --out of sparse4d-eval)")
    metrics = _read_json(path, "--metrics")
    if not isinstance(metrics, dict) or not ({"detection", "tracking"} & set(metrics)):
        raise UsageError(f"--metrics: {path}: expected sparse4d-eval's metrics (a 'detection' or 'tracking' part)")
    curves = None
    if (metrics_dir / PR_CURVES_FILE).is_file():
        curves = _read_json(metrics_dir / PR_CURVES_FILE, "--metrics")
        if not isinstance(curves, dict) or curves.get("format") != PR_CURVES_FORMAT:
            raise UsageError(f"--metrics: {metrics_dir / PR_CURVES_FILE}: expected format {PR_CURVES_FORMAT!r}")
    elif (metrics_dir / "detection" / "metrics_details.json").is_file():
        curves = pr_curves(_read_json(metrics_dir / "detection" / "metrics_details.json", "--metrics"))
    return metrics, curves


def open_dataset(run: RunFolder, data: str | None):
    """The run's dataset (run.json's data, or --data); UsageError when it is not there."""
    from runtime.dataset import NuScenesDataset

    root = data or run.run.get("data")
    if not root:
        raise UsageError(f"--data: {run.path / RUN_FILE} names no dataset; pass --data DIR")
    where = "--data" if data else f"the run's dataset ({run.path / RUN_FILE})"
    if not Path(root).is_dir():
        raise UsageError(f"{where}: {root} is not a folder (the dataset the run read; pass --data DIR)")
    try:
        dataset = NuScenesDataset(root, version=run.run.get("version"))
    except DatasetError as exc:
        raise UsageError(f"{where}: {first_line(exc)}") from None
    return dataset


# -- the per-scene score ---------------------------------------------------------------------------


def match_frame(
    pred_xy: np.ndarray,
    pred_labels: np.ndarray,
    pred_scores: np.ndarray,
    gt_xy: np.ndarray,
    gt_labels: np.ndarray,
    max_dist: float = MATCH_DISTANCE_M,
) -> list[tuple[int, int]]:
    """Greedy matching of one frame -> [(prediction index, ground-truth index)].

    pred_xy [P, 2], gt_xy [G, 2] in one frame; predictions in order of score (highest first),
    each to the nearest unmatched ground truth of its class closer than max_dist.
    """
    if len(pred_xy) == 0 or len(gt_xy) == 0:
        return []
    dist = np.linalg.norm(pred_xy[:, None, :] - gt_xy[None, :, :], axis=2)
    dist[pred_labels[:, None] != gt_labels[None, :]] = np.inf
    taken = np.zeros(len(gt_xy), bool)
    pairs = []
    for i in np.argsort(-pred_scores, kind="stable"):
        row = np.where(taken, np.inf, dist[i])
        j = int(np.argmin(row))
        if row[j] < max_dist:
            taken[j] = True
            pairs.append((int(i), j))
    return pairs


@dataclass
class SceneScore:
    """The per-scene counts behind the score; per_frame: [(tp, fp, fn)] in frame order."""

    name: str
    frames: int
    tp: int = 0
    fp: int = 0
    fn: int = 0
    gt_boxes: int = 0
    drawn_boxes: int = 0
    per_frame: list = field(default_factory=list)
    ids_per_frame: list = field(default_factory=list)  # the track ids drawn in each frame
    switches: list = field(default_factory=list)  # [{"frame", "instance", "old", "new"}]

    @property
    def f1(self) -> float:
        """2 TP / (2 TP + FP + FN); 1.0 for a scene with nothing to find and nothing drawn."""
        denom = 2 * self.tp + self.fp + self.fn
        return 2 * self.tp / denom if denom else 1.0

    @property
    def precision(self) -> float | None:
        return self.tp / (self.tp + self.fp) if self.tp + self.fp else None

    @property
    def recall(self) -> float | None:
        return self.tp / (self.tp + self.fn) if self.tp + self.fn else None

    @property
    def tracks(self) -> int:
        return len({t for ids in self.ids_per_frame for t in ids})


def drawn_mask(sample: dict) -> np.ndarray:
    """[N] bool of a scene file's sample: a track id and cls_score >= DRAW_THRESHOLD, within the class range."""
    boxes = np.asarray(sample["boxes"], np.float64).reshape(-1, BOX_DIM)
    labels = np.asarray(sample["labels"], np.int64)
    keep = (np.asarray(sample["track_ids"], np.int64) >= 0) & (np.asarray(sample["cls_scores"]) >= DRAW_THRESHOLD)
    return keep & in_class_range(boxes, labels, sample["lidar2ego"])


def score_scene(name: str, samples: list[dict], gts: list) -> SceneScore:
    """The per-scene score of a scene file's samples against the ground truth of its keyframes."""
    score = SceneScore(name=name, frames=len(samples))
    last_id: dict[str, int] = {}
    for f, (s, gt) in enumerate(zip(samples, gts)):
        keep = drawn_mask(s)
        boxes = np.asarray(s["boxes"], np.float64).reshape(-1, BOX_DIM)[keep]
        labels = np.asarray(s["labels"], np.int64)[keep]
        ids = np.asarray(s["track_ids"], np.int64)[keep]
        scores = np.asarray(s["scores"], np.float64)[keep]
        g = gt.subset(evaluated_gt_mask(gt, s["lidar2ego"]))
        pairs = match_frame(ego_xy(boxes, s["lidar2ego"]), labels, scores, ego_xy(g.boxes, s["lidar2ego"]), g.labels)
        tp = len(pairs)
        fp, fn = len(boxes) - tp, len(g) - tp
        for i, j in pairs:
            inst, tid = str(g.instance_tokens[j]), int(ids[i])
            if inst in last_id and last_id[inst] != tid:
                score.switches.append({"frame": f, "instance": inst, "old": last_id[inst], "new": tid})
            last_id[inst] = tid
        score.tp, score.fp, score.fn = score.tp + tp, score.fp + fp, score.fn + fn
        score.gt_boxes += len(g)
        score.drawn_boxes += len(boxes)
        score.per_frame.append((tp, fp, fn))
        score.ids_per_frame.append(sorted(int(t) for t in ids))
    return score


def choose_frames(score: SceneScore, n: int) -> list[tuple[int, str]]:
    """Up to n frames to draw, [(index, why)] in frame order: the worst (most FP + FN, earliest
    on ties), then the first and the last, then the next worst."""
    return pick_frames([fp + fn for _tp, fp, fn in score.per_frame], n)


def pick_frames(
    counts: list[int], n: int, most: str = "the worst frame (most FP + FN)", more: str = "a bad frame"
) -> list[tuple[int, str]]:
    """Up to n frame indices, [(index, why)] in frame order: the one of the highest count (earliest on
    ties, `most`), then the first and the last, then the next highest (`more`)."""
    worst = sorted(range(len(counts)), key=lambda i: (-counts[i], i))
    picks: dict[int, str] = {}
    order = [(worst[0], most)] if worst else []
    order += [(0, "the first frame"), (len(counts) - 1, "the last frame")] if counts else []
    order += [(i, more) for i in worst[1:]]
    for i, why in order:
        if len(picks) >= n:
            break
        picks.setdefault(i, why)
    return sorted(picks.items())


# -- pictures --------------------------------------------------------------------------------------


def read_small(path: str, size_hw: tuple[int, int], width: int) -> np.ndarray:
    """A JPEG decoded at 1/8, 1/4 or 1/2 of its size (the largest step that keeps `width` pixels), BGR."""
    flag = cv2.IMREAD_COLOR
    for factor, reduced in (
        (8, cv2.IMREAD_REDUCED_COLOR_8),
        (4, cv2.IMREAD_REDUCED_COLOR_4),
        (2, cv2.IMREAD_REDUCED_COLOR_2),
    ):
        if size_hw[1] / factor >= width:
            flag = reduced
            break
    img = cv2.imread(path, flag)
    if img is None:
        raise UsageError(f"dataset: cannot read the image {path}")
    return img


def frame_pictures(kf, sample: dict, rig, gt_mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(predictions, ground truth) pictures of one keyframe: camera tiles and a bird's-eye view each.

    Predictions are coloured by track id, the ground truth by class; the predictions' BEV shows
    the ground-truth footprints in grey beneath them.
    """
    images = [read_small(p, cam.image_size, TILE_WIDTH) for p, cam in zip(kf.image_paths, rig.cameras)]
    l2i = _scaled(images, rig) @ kf.lidar2img
    keep = drawn_mask(sample)
    boxes = np.asarray(sample["boxes"], np.float64).reshape(-1, BOX_DIM)[keep]
    ids = np.asarray(sample["track_ids"], np.int64)[keep]
    gt = kf.gt.subset(gt_mask)
    pred_colors = box_colors(len(boxes), track_ids=ids)
    gt_colors = box_colors(len(gt), labels=gt.labels)
    tile_h = max(int(round(im.shape[0] * TILE_WIDTH / im.shape[1])) for im in images)
    rows = 2 if len(images) > 3 else 1
    side = tile_h * rows
    pred_bev = np.maximum(
        draw_bev(boxes, pred_colors, size_px=side, range_m=BEV_RANGE_M, track_ids=ids),
        draw_bev(gt.boxes, [GT_GREY] * len(gt), size_px=side, range_m=BEV_RANGE_M),
    )
    pred = mosaic(draw_cameras(images, l2i, boxes, pred_colors, 1), pred_bev, rig.names, TILE_WIDTH)
    truth = mosaic(
        draw_cameras(images, l2i, gt.boxes, gt_colors, 1),
        draw_bev(gt.boxes, gt_colors, size_px=side, range_m=BEV_RANGE_M),
        rig.names,
        TILE_WIDTH,
    )
    return pred, truth


def _scaled(images: list[np.ndarray], rig) -> np.ndarray:
    """[K, 4, 4] that map the pixels of the rig cameras' source images onto those of `images` (smaller copies)."""
    scale = np.tile(np.eye(4), (len(images), 1, 1))
    for k, (img, cam) in enumerate(zip(images, rig.cameras)):
        scale[k, 0, 0] = img.shape[1] / cam.image_size[1]
        scale[k, 1, 1] = img.shape[0] / cam.image_size[0]
    return scale


def bag_picture(images, rig, lidar2img: np.ndarray, sample: dict) -> np.ndarray:
    """The picture of one frame of a recording: camera tiles and a bird's-eye view with the drawn
    predictions (drawn_mask), coloured by track id. images: K BGR at the rig's source sizes (None: missing);
    lidar2img: [K, 4, 4] onto those images."""
    small = []
    for img, cam in zip(images, rig.cameras):
        if img is None:
            img = np.full((*cam.image_size, 3), 96, np.uint8)
        f = TILE_WIDTH / img.shape[1]
        small.append(cv2.resize(img, (TILE_WIDTH, max(1, round(img.shape[0] * f))), interpolation=cv2.INTER_AREA))
    l2i = _scaled(small, rig) @ lidar2img
    keep = drawn_mask(sample)
    boxes = np.asarray(sample["boxes"], np.float64).reshape(-1, BOX_DIM)[keep]
    ids = np.asarray(sample["track_ids"], np.int64)[keep]
    colors = box_colors(len(boxes), track_ids=ids)
    tile_h = max(im.shape[0] for im in small)
    side = tile_h * (2 if len(small) > 3 else 1)
    bev = draw_bev(boxes, colors, size_px=side, range_m=BEV_RANGE_M, track_ids=ids)
    return mosaic(draw_cameras(small, l2i, boxes, colors, 1), bev, rig.names, TILE_WIDTH)


def write_jpeg(path: Path, img: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), img, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]):
        raise OSError(f"cannot write {path}")


# -- pages -----------------------------------------------------------------------------------------


def _href(*parts: str) -> str:
    return "/".join(quote(p) for p in parts)


def _scene_link(name: str, prefix: str = "scenes/") -> str:
    return f'<a href="{prefix}{_href(name)}.html">{H.esc(name)}</a>'


def _pct(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.3f}"


def scene_row(s: SceneScore, prefix: str = "scenes/") -> list[str]:
    return [
        _scene_link(s.name, prefix),
        str(s.frames),
        str(s.gt_boxes),
        str(s.drawn_boxes),
        str(s.tp),
        str(s.fp),
        str(s.fn),
        _pct(s.precision),
        _pct(s.recall),
        f"<b>{s.f1:.3f}</b>",
        str(len(s.switches)),
        str(s.tracks),
    ]


ID_CHANGES = "ID changes (report's count)"  # beside the devkit's IDS, which counts otherwise (docs/report.md)
DEVKIT_IDS = "IDS (devkit)"
SCENE_HEADERS = [
    "scene",
    "frames",
    "GT",
    "drawn",
    "TP",
    "FP",
    "FN",
    "precision",
    "recall",
    "F1 (score)",
    ID_CHANGES,
    "tracks",
]
SCORE_RULE = (
    "Per-scene score: F1 = 2 TP / (2 TP + FP + FN) of the drawn predictions (a track id and cls_score &ge; "
    f"{DRAW_THRESHOLD}) against the ground truth the nuScenes evaluation keeps (10 classes, &ge; 1 lidar or radar "
    "point, within the class range); a prediction matches the nearest unmatched ground-truth box of its class "
    f"within {MATCH_DISTANCE_M:g} m (centre distance in the ground plane), highest score first. An ID change (the "
    "report's count) is a ground-truth object matched to another track id than at its previous match; the devkit's IDS "
    "(metrics) counts identity switches its own way, over all thresholds and with its own matching, so the two differ. "
    "A ranking aid, not a nuScenes metric."
)


def settings_section(run: RunFolder, dataset_root: str, scene_count: int) -> str:
    """The run's settings; for a --bag run dataset_root is the bag rig and scene_count the bags."""
    env = run.environment
    r = run.run
    source = (
        [("bag rig", H.esc(dataset_root)), ("bags", f"{scene_count} finished")]
        if run.is_bag_run
        else [("dataset", f"{H.esc(dataset_root)} ({H.esc(r.get('version'))})"), ("scenes", f"{scene_count} finished")]
    )
    pairs = [
        ("run folder", H.esc(run.path.resolve())),
        *source,
        ("tracking", H.esc(r.get("tracking"))),
        ("backend", H.esc(r.get("backend"))),
        ("precision", f"encoder: {H.esc(r.get('precision'))}, heads: {H.esc(r.get('head_precision'))}"),
        ("model manifest sha256", f"<code>{H.esc(str(r.get('model_manifest_sha256', ''))[:16])}</code>&hellip;"),
    ]
    if env is None:
        pairs.append(
            (
                "environment",
                "not recorded (this run's summary predates the environment record, or the run has not ended)",
            )
        )
    else:
        model, cpu, versions = env.get("model", {}), env.get("cpu", {}), env.get("versions", {})
        eng = env.get("engine", {})
        size = model.get("input_size") or ["?", "?"]
        pairs += [
            ("model", f"{H.esc(model.get('dir'))}"),
            (
                "preset / input size",
                f"{H.esc(model.get('preset'))}, {H.esc(size[0])}x{H.esc(size[1])}, {H.esc(model.get('num_cams'))} cameras, "
                f"{H.esc(model.get('deformable'))} deformable aggregation",
            ),
            ("weights", H.esc(model.get("trained"))),
            *([("what it detects", f'<p class="warn">{H.esc(model["warning"])}</p>')] if model.get("warning") else []),
            (
                ("graphs", H.esc(eng["describe"]))
                if eng.get("describe")
                else ("engine (as asked)", H.esc(", ".join(f"{k} {v}" for k, v in eng.items())))
            ),
            ("threads", H.esc(env.get("threads") if env.get("threads") is not None else "onnxruntime's choice")),
            (
                "CPU",
                f"{H.esc(cpu.get('model'))} &mdash; {H.esc(cpu.get('isa_class'))}, {H.esc(cpu.get('cores'))} cores",
            ),
            ("versions", ", ".join(f"{H.esc(k)} {H.esc(v)}" for k, v in versions.items())),
        ]
    s = run.summary
    if s and s.get("frames_run"):
        pairs.append(
            (
                "speed",
                f"{s['fps_end_to_end']:.2f} FPS end to end (image reading + Session.step), "
                f"{s['fps_session_step']:.2f} FPS in Session.step, median step {s['step_ms_median']:.0f} ms "
                f"({s['frames_run']} frames)",
            )
        )
    links = " &middot; ".join(f'<a href="data/{n}">{n}</a>' for n in _data_files(run))
    return (
        f'<section id="settings"><h2>Run settings</h2>{H.kv_table(pairs)}<p class="note">Files: {links}</p></section>'
    )


def detection_html(det: dict, curves: dict | None) -> str:
    if "skipped" in det:
        return f'<h3>Detection</h3><p class="warn">not scored: {H.esc(det["skipped"])}</p>'
    cards = [
        H.card(k, H.num(det.get(k), f"detection/{k}")) for k in ("mAP", "NDS", "mATE", "mASE", "mAOE", "mAVE", "mAAE")
    ]
    classes = list(det.get("per_class_AP", {}))
    bars = H.bars_svg(
        [(c, det["per_class_AP"][c], f"detection/per_class_AP/{c}") for c in classes],
        "AP per class (mean over 0.5, 1, 2, 4 m)",
    )
    ths = sorted({th for c in classes for th in det.get("AP_by_distance", {}).get(c, {})}, key=float)
    tp_names = ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")
    rows = []
    for c in classes:
        by = det.get("AP_by_distance", {}).get(c, {})
        tp = det.get("per_class_tp_errors", {}).get(c, {})
        rows.append(
            [H.esc(c), H.num(det["per_class_AP"][c], f"detection/per_class_AP/{c}")]
            + [H.num(by.get(th), f"detection/AP_by_distance/{c}/{th}") for th in ths]
            + [H.num(tp.get(k), f"detection/per_class_tp_errors/{c}/{k}") for k in tp_names]
        )
    headers = ["class", "AP"] + [f"AP {float(t):g} m" for t in ths] + ["ATE m", "ASE", "AOE rad", "AVE m/s", "AAE"]
    out = [
        f"<h3>Detection ({H.esc(det.get('config'))})</h3>",
        f'<div class="cards">{"".join(cards)}</div>',
        f'<div class="charts">{bars}</div>',
        H.table(headers, rows, numeric=range(1, len(headers))),
    ]
    if curves and curves.get("classes"):
        plots = [
            H.pr_svg(c, curves["classes"][c], det.get("AP_by_distance", {}).get(c, {}), f"detection/AP_by_distance/{c}")
            for c in classes
            if c in curves["classes"]
        ]
        out.append(
            '<h3 id="pr">Precision / recall</h3><p class="note">The devkit\'s curves (metrics_details.json): precision at '
            "101 recall points, one curve per centre-distance threshold; AP is the area above precision 0.1 past "
            "recall 0.1, normalised.</p>"
            f'<div class="charts">{"".join(plots)}</div>'
        )
    else:
        out.append('<p class="note">No precision/recall curves in the metrics folder.</p>')
    return "".join(out)


def tracking_html(trk: dict) -> str:
    if "skipped" in trk:
        return f'<h3>Tracking</h3><p class="warn">not scored: {H.esc(trk["skipped"])}</p>'
    keys = ("AMOTA", "AMOTP", "RECALL", "MOTA", "MOTP", "IDS", "FRAG", "TP", "FP", "FN")
    cards = [H.card(DEVKIT_IDS if k == "IDS" else k, H.num(trk.get(k), f"tracking/{k}")) for k in keys]
    per = trk.get("per_class", {})
    classes = sorted(per.get("amota", {}))
    cols = [k for k in ("amota", "amotp", "recall", "mota", "ids", "frag", "gt") if k in per]
    rows = [[H.esc(c)] + [H.num(per[k].get(c), f"tracking/per_class/{k}/{c}") for k in cols] for c in classes]
    return f'<h3>Tracking ({H.esc(trk.get("config"))})</h3><div class="cards">{"".join(cards)}</div>' + (
        H.table(
            ["class"] + [DEVKIT_IDS if k == "ids" else k.upper() for k in cols], rows, numeric=range(1, len(cols) + 1)
        )
        if rows
        else ""
    )


def duplicates_html(dup: dict) -> str:
    """metrics.json's duplicate_rate (sparse4d-eval, runtime.duplicates): overall as a card, then per class,
    with the ground truth's own rate where metrics.json has it (``ground_truth``; older files lack it)."""
    gt = dup.get("ground_truth")
    rows = [
        [
            H.esc(c),
            H.num(dup["distance_m"][c], f"duplicate_rate/distance_m/{c}", 1),
            H.num(part["confident"], f"duplicate_rate/per_class/{c}/confident"),
            H.num(part["duplicates"], f"duplicate_rate/per_class/{c}/duplicates"),
            H.num(part["rate"], f"duplicate_rate/per_class/{c}/rate"),
        ]
        + ([H.num(gt["per_class"][c]["rate"], f"duplicate_rate/ground_truth/per_class/{c}/rate")] if gt else [])
        for c, part in dup["per_class"].items()
    ]
    cards = [
        H.card("duplicate rate", H.num(dup["rate"], "duplicate_rate/rate")),
        H.card("duplicates", H.num(dup["duplicates"], "duplicate_rate/duplicates")),
        H.card("confident boxes", H.num(dup["confident"], "duplicate_rate/confident")),
    ]
    if gt:
        cards.append(H.card("ground truth rate", H.num(gt["rate"], "duplicate_rate/ground_truth/rate")))
    headers = ["class", "distance m", "confident", "duplicates", "rate"] + (["ground truth rate"] if gt else [])
    return (
        '<h3 id="duplicates">Duplicates</h3><p class="note">Not a devkit metric: the share of the confident boxes '
        f"({H.esc(dup.get('score'))} &ge; {H.esc(dup.get('threshold'))}) of the detection submission whose centre "
        "lies closer than the class distance to a more confident box of the same class, in the ground plane "
        "(several boxes on one object); computed by sparse4d-eval. The ground truth's own rate counts the real "
        "objects that close to another of their class (cones in a row): a perfect detector's rate.</p>"
        f'<div class="cards">{"".join(cards)}</div>' + H.table(headers, rows, numeric=range(1, len(headers)))
    )


def _data_files(run: RunFolder) -> list[str]:
    """The run's JSON files the report copies into data/ (and links)."""
    names = (RUN_FILE, BAG_SUMMARY_FILE, FLEET_FILE) if run.is_bag_run else (RUN_FILE, SUMMARY_FILE, FLEET_FILE)
    return [n for n in names if (run.path / n).is_file()]


def metrics_section(metrics: dict | None, curves: dict | None, run: RunFolder, scene_names: list[str]) -> str:
    if metrics is None:
        return (
            '<section id="metrics"><h2>Metrics</h2><p class="note">No metrics: pass --metrics METRICS_DIR '
            "(the --out of sparse4d-eval on this run's results_nusc.json and tracking_nusc.json).</p></section>"
        )
    notes = []
    if sorted(metrics.get("scenes", [])) != sorted(scene_names):
        notes.append(
            f"The metrics are of {len(metrics.get('scenes', []))} scenes (split {H.esc(metrics.get('split'))}), "
            f"the run has {len(scene_names)}."
        )
    det_file = (metrics.get("detection") or {}).get("results")
    folders = list(run.bags.values()) if run.is_bag_run else [run.path]
    ours = [str((f / DETECTION_FILE).resolve()) for f in folders]
    if det_file and str(Path(det_file).resolve()) not in ours:
        notes.append(f"The metrics score {H.esc(det_file)}, not this run's {H.esc(' or '.join(ours))}.")
    head = (
        f'<p class="note">nuScenes metrics by {H.esc(", ".join(metrics.get("devkit", [])))} on '
        f"{H.esc(metrics.get('samples'))} samples of split {H.esc(metrics.get('split'))} "
        f'(<a href="data/metrics.json">metrics.json</a>).</p>'
    )
    body = [head] + [f'<p class="warn">{n}</p>' for n in notes]
    if "detection" in metrics:
        body.append(detection_html(metrics["detection"], curves))
    if "duplicate_rate" in metrics:
        body.append(duplicates_html(metrics["duplicate_rate"]))
    if "tracking" in metrics:
        body.append(tracking_html(metrics["tracking"]))
    return f'<section id="metrics"><h2>Metrics</h2>{"".join(body)}</section>'


def _units_layout(fleet: dict) -> dict:
    """A fleet_summary.json in the layout that counts units: one written before 2026-12-25 says scenes_*
    for the counts, `scenes` for a worker's and `scene` for a failure's unit."""
    fleet = {f"units{k[6:]}" if k.startswith("scenes_") else k: v for k, v in fleet.items()}
    fleet["workers"] = [{"units": w.get("scenes"), **w} for w in fleet.get("workers", [])]
    fleet["failures"] = [{"unit": f.get("scene"), **f} for f in fleet.get("failures", [])]
    return fleet


def fleet_section(fleet: dict | None) -> str:
    if not fleet:
        return ""
    fleet = _units_layout(fleet)
    rows = []
    for w in fleet.get("workers", []):
        busy = w.get("busy_s") or 0.0
        rss = w.get("peak_rss_mb")
        rows.append(
            [
                str(w.get("slot")),
                H.esc(w.get("host") or "?"),
                H.esc(w.get("cpu") or "not recorded"),
                str(w.get("units")),
                str(w.get("frames")),
                f"{busy:.1f}",
                f"{(w.get('frames') or 0) / busy:.2f}" if busy > 0 else "n/a",
                str(w.get("restarts")),
                f"{rss:.0f}" if rss else "n/a",
            ]
        )
    head = (
        f"{fleet.get('units_done')} {fleet.get('unit', 'scene')}s ({fleet.get('units_skipped')} done before), "
        f"{fleet.get('frames_done')} "
        f"frames in {fleet.get('wall_s', 0):.1f} s: {fleet.get('startup_s', 0):.1f} s starting Ray and the workers, then "
        f"{fleet.get('fps', 0):.2f} frames/s over {len(fleet.get('workers', []))} workers x "
        f"{fleet.get('threads_per_worker')} threads; {fleet.get('retries')} retries, "
        f"{len(fleet.get('failures', []))} failed."
    )
    fails = "".join(
        f'<li class="bad">{H.esc(f.get("unit"))}: {H.esc(f.get("error"))} ({H.esc(f.get("attempts"))} attempts)</li>'
        for f in fleet.get("failures", [])
    )
    table = H.table(
        [
            "worker",
            "host",
            "CPU",
            f"{fleet.get('unit', 'scene')}s",
            "frames",
            "busy s",
            "frames/s busy",
            "restarts",
            "peak RSS MiB",
        ],
        rows,
        numeric=(0, 3, 4, 5, 6, 7, 8),
    )
    return (
        f'<section id="fleet"><h2>Fleet (sparse4d-run --ray)</h2><p>{H.esc(head)}</p>{table}'
        + (f"<ul>{fails}</ul>" if fails else "")
        + "</section>"
    )


def scenes_sections(scores: list[SceneScore], worst: int) -> str:
    ranked = sorted(scores, key=lambda s: (s.f1, -len(s.switches), s.name))[:worst]
    worst_rows = [[str(i + 1), *scene_row(s)] for i, s in enumerate(ranked)]
    return (
        f'<section id="worst"><h2>The {len(ranked)} worst scenes</h2><p class="note">{SCORE_RULE}</p>'
        + H.table(["rank", *SCENE_HEADERS], worst_rows, numeric=range(2, 13))
        + '</section><section id="scenes"><h2>All scenes</h2>'
        + H.table(SCENE_HEADERS, [scene_row(s) for s in scores], numeric=range(1, 12))
        + "</section>"
    )


def scene_page(score: SceneScore, pictures: list[dict], timestamps: list[float]) -> str:
    timeline, hidden = H.timeline_svg(score.frames, score.ids_per_frame, score.switches)
    stats = H.table(SCENE_HEADERS, [scene_row(score, prefix="")], numeric=range(1, 12))
    switches = "".join(
        f"<li>frame {s['frame']}: object <code>{H.esc(s['instance'][:8])}</code> from id {s['old']} to id {s['new']}</li>"
        for s in score.switches
    )
    figs = []
    for p in pictures:
        tp, fp, fn = score.per_frame[p["index"]]
        t = timestamps[p["index"]] - timestamps[0]
        figs.append(
            f'<h3 id="frame-{p["index"]}">Frame {p["index"]} (t = +{t:.1f} s), {H.esc(p["why"])}: '
            f"{tp} TP, {fp} FP, {fn} FN</h3>"
            f'<figure><img src="{p["pred"]}" alt="frame {p["index"]} predictions" loading="eager">'
            "<figcaption>Predictions, colour = track id (drawn: a track id and cls_score &ge; "
            f"{DRAW_THRESHOLD}); in the bird's-eye view the ground truth is grey beneath them.</figcaption></figure>"
            f'<figure><img src="{p["gt"]}" alt="frame {p["index"]} ground truth" loading="eager">'
            "<figcaption>Ground truth the evaluation keeps, colour = class.</figcaption></figure>"
        )
    body = (
        '<nav class="crumbs"><a href="../index.html">&larr; report</a> &middot; <a href="../index.html#worst">worst '
        "scenes</a></nav>"
        f'<section><h2>Counts</h2>{stats}<p class="note">{SCORE_RULE}</p></section>'
        '<section><h2>Track timeline</h2><p class="note">One row per track id drawn (sorted by id), one column per '
        "frame; a red dot is an ID change (the report's count: a ground-truth object taken over by this id from "
        "another).</p>"
        f'<div class="timeline">{timeline}</div>'
        + (f'<p class="note">{hidden} more tracks not shown.</p>' if hidden else "")
        + (f"<ul>{switches}</ul>" if switches else '<p class="note">No ID change.</p>')
        + "</section>"
        + f"<section><h2>Frames</h2>{''.join(figs)}</section>"
    )
    return H.page(f"Scene {score.name}", f"{score.frames} frames &middot; F1 {score.f1:.3f}", body, "../style.css")


# -- building ----------------------------------------------------------------------------------------


def _check_out(out: Path) -> None:
    """UsageError unless --out is absent, empty, or a report this tool wrote (which a rebuild replaces)."""
    if not out.exists():
        return
    if not out.is_dir():
        raise UsageError(f"--out: {out} exists and is not a folder")
    if any(out.iterdir()) and not (out / REPORT_FILE).is_file():
        raise UsageError(
            f"--out: {out} is a non-empty folder that is not a report ({REPORT_FILE} missing); use another"
        )


def build_report(
    run: RunFolder, dataset, metrics, curves, out_dir: Path, frames_per_scene: int = 3, worst: int = 10, log=print
) -> dict:
    """Write the whole report into out_dir (an empty folder) -> {"scenes", "images", "seconds"}."""
    t0 = time.perf_counter()
    names = [s.name for s in dataset.scenes if s.name in run.scene_files]
    unknown = sorted(set(run.scene_files) - set(names))
    if unknown:
        raise UsageError(
            f"dataset: {dataset.dataroot} has no scene {unknown[0]!r} of {run.path / 'scenes'} (another dataset? pass --data)"
        )
    (out_dir / "scenes").mkdir(parents=True)
    (out_dir / "data").mkdir()
    scores, images = [], 0
    for k, name in enumerate(names, 1):
        ts = time.perf_counter()
        path = run.scene_files[name]
        try:
            data = read_scene_result(path)
        except ValueError as exc:
            raise UsageError(f"RUN_DIR: {first_line(exc)}") from None
        samples = data["samples"]
        rec = dataset.scene_named(name)
        if [s["token"] for s in samples] != rec.sample_tokens:
            raise UsageError(f"RUN_DIR: {path} does not hold the keyframes of scene {name!r} of {dataset.dataroot}")
        kfs = list(dataset.keyframes(name))
        score = score_scene(name, samples, [kf.gt for kf in kfs])
        rig = dataset.rig(name)
        pictures = []
        for index, why in choose_frames(score, frames_per_scene):
            kf = kfs[index]
            pred, truth = frame_pictures(kf, samples[index], rig, evaluated_gt_mask(kf.gt, samples[index]["lidar2ego"]))
            base = f"frame_{index:03d}"
            write_jpeg(out_dir / "scenes" / name / f"{base}_pred.jpg", pred)
            write_jpeg(out_dir / "scenes" / name / f"{base}_gt.jpg", truth)
            images += 2
            pictures.append(
                {
                    "index": index,
                    "why": why,
                    "pred": _href(name, f"{base}_pred.jpg"),
                    "gt": _href(name, f"{base}_gt.jpg"),
                }
            )
        (out_dir / "scenes" / f"{name}.html").write_text(scene_page(score, pictures, [kf.timestamp for kf in kfs]))
        scores.append(score)
        log(
            f"[{PROG}] scene {k}/{len(names)} {name}: {score.frames} frames, F1 {score.f1:.3f}, "
            f"{len(score.switches)} ID changes (report's count), {len(pictures)} frames drawn ({time.perf_counter() - ts:.2f} s)"
        )
    body = (
        settings_section(run, str(dataset.dataroot), len(names))
        + metrics_section(metrics, curves, run, names)
        + fleet_section(run.fleet)
        + scenes_sections(scores, worst)
    )
    toc = [("worst", "worst scenes"), ("scenes", "all scenes")]
    extra = {
        "scenes": len(names),
        "worst": [s.name for s in sorted(scores, key=lambda s: (s.f1, -len(s.switches), s.name))[:worst]],
    }
    return _finish(run, metrics, out_dir, f"{len(names)} scenes", body, toc, images, t0, extra)


def _finish(run: RunFolder, metrics, out_dir: Path, what: str, body: str, toc, images: int, t0: float, extra) -> dict:
    """Write the index (settings first, then `body`'s sections; toc: [(section id, label)] after metrics),
    the style sheet, data/ and report.json -> the record."""
    for n in _data_files(run):
        shutil.copyfile(run.path / n, out_dir / "data" / n)
    if metrics is not None:
        write_json(out_dir / "data" / "metrics.json", metrics, allow_nan=True)
    subtitle = (
        f"{H.esc(run.path.resolve())} &middot; {H.esc(what)} &middot; built "
        f"{H.esc(time.strftime('%Y-%m-%d %H:%M:%S'))} by {PROG}"
    )
    parts = [("settings", "settings"), ("metrics", "metrics")] + ([("fleet", "fleet")] if run.fleet else []) + toc
    nav = '<nav class="crumbs">' + " &middot; ".join(f'<a href="#{i}">{label}</a>' for i, label in parts) + "</nav>"
    (out_dir / "style.css").write_text(H.CSS.lstrip())
    (out_dir / "index.html").write_text(H.page("Sparse4D-edge run report", subtitle, nav + body, "style.css"))
    record = {
        "format": REPORT_FORMAT,
        "version": 1,
        "run": str(run.path.resolve()),
        "images": images,
        "seconds": round(time.perf_counter() - t0, 2),
        **extra,
    }
    write_json(out_dir / REPORT_FILE, record)
    return record


# -- a --bag run ---------------------------------------------------------------------------------------


def line_sample(line: dict) -> dict:
    """A tracks.jsonl line as the sample dict drawn_mask and bag_picture read (labels: the class indices)."""
    from runtime.apps.bag_runner import line_labels

    return {
        "boxes": line["boxes"],
        "labels": line_labels(line),
        "track_ids": line["track_ids"],
        "cls_scores": line["cls_scores"],
        "scores": line["scores"],
        "lidar2ego": line["lidar2ego"],
    }


def read_tracks(path: Path) -> list[dict]:
    """The lines of a bag's tracks.jsonl; UsageError naming the file and the line when one is not a track frame."""
    from runtime.apps.bag_runner import TRACK_FORMAT

    lines = []
    with open(path) as f:
        for k, text in enumerate(f, 1):
            try:
                line = json.loads(text)
            except json.JSONDecodeError as exc:
                raise UsageError(f"RUN_DIR: {path} line {k}: not valid JSON ({first_line(exc)})") from None
            if not isinstance(line, dict) or line.get("format") != TRACK_FORMAT:
                raise UsageError(f"RUN_DIR: {path} line {k}: expected format {TRACK_FORMAT!r}")
            lines.append(line)
    return lines


@dataclass
class BagTracks:
    """One bag of a --bag run: its frames' drawn track ids and box counts (drawn_mask), its summary."""

    name: str
    lines: list[dict]
    summary: dict
    drawn: list[int] = field(default_factory=list)  # boxes drawn per frame
    ids_per_frame: list[list[int]] = field(default_factory=list)

    @classmethod
    def of(cls, name: str, lines: list[dict], summary: dict) -> BagTracks:
        out = cls(name, lines, summary)
        for line in lines:
            sample = line_sample(line)
            keep = drawn_mask(sample)
            out.drawn.append(int(keep.sum()))
            out.ids_per_frame.append(sorted(int(t) for t in np.asarray(sample["track_ids"], np.int64)[keep]))
        return out

    @property
    def tracks(self) -> int:
        return len({t for ids in self.ids_per_frame for t in ids})


def draw_bag_frames(bag, bag_rig_path, tracks: BagTracks, picks, folder: Path) -> tuple[list[dict], str | None]:
    """Read the bag again and write the pictures of the frames `picks` ([(line index, why)]) into
    folder -> ([{"index", "why", "file", "boxes"}], None), or ([], why none) when the bag, its rig or
    the bags extra is not there. UsageError when the bag's frames are not those of tracks.jsonl."""
    from contextlib import closing

    from runtime.errors import InputError

    wanted = {tracks.lines[i]["frame"]: (i, why) for i, why in picks}
    try:
        from runtime.bag import BagError, BagReader
        from runtime.bag_rig import BagRig
    except ImportError:
        return [], "reading the bag needs the bags extra: pip install 'sparse4d-edge[bags]'"
    if bag is None or not Path(bag).exists():
        return [], f"the bag {bag} is not there any more"
    try:
        reader = BagReader(bag, BagRig.from_json(bag_rig_path))
    except ImportError as exc:
        return [], f"reading the bag needs the bags extra ({first_line(exc)})"
    except (BagError, InputError, OSError) as exc:
        return [], f"the bag cannot be read again: {first_line(exc)}"
    pictures = []
    with reader, closing(reader.frames()) as frames:
        for bf in frames:
            if bf.index not in wanted:
                continue
            i, why = wanted.pop(bf.index)
            line = tracks.lines[i]
            if bf.stamp_ns != line["stamp_ns"]:
                raise UsageError(
                    f"RUN_DIR: frame {bf.index} of {bag} is at {bf.stamp_ns} ns, but tracks.jsonl has it at "
                    f"{line['stamp_ns']} ns (another bag at that path?)"
                )
            name = f"frame_{i:04d}.jpg"
            l2i = bf.frame.lidar2img if bf.frame.lidar2img is not None else reader.rig.source_lidar2img()
            write_jpeg(folder / name, bag_picture(bf.frame.images, reader.rig, l2i, line_sample(line)))
            pictures.append({"index": i, "why": why, "file": name, "boxes": tracks.drawn[i]})
            if not wanted:
                break
    return sorted(pictures, key=lambda p: p["index"]), None


BAG_HEADERS = [
    "bag",
    "frames",
    "boxes",
    "drawn",
    "tracks",
    "FPS end to end",
    "skipped (no pose)",
    "missing cameras",
    "bank resets",
    "nuScenes submission",
]


def bag_row(b: BagTracks, prefix: str = "bags/") -> list[str]:
    s = b.summary
    fps = s.get("fps_end_to_end")
    sub = s.get("submissions")
    submission = (
        "none (the bag rig records no sample tokens)"
        if not sub
        else f"{sub['samples']} of {sub['keyframes']} keyframes of {H.esc(sub['scene'])}"
    )
    return [
        f'<a href="{prefix}{_href(b.name)}.html">{H.esc(b.name)}</a>',
        str(len(b.lines)),
        str(sum(len(x["track_ids"]) for x in b.lines)),
        str(sum(b.drawn)),
        str(b.tracks),
        "n/a" if fps is None else f"{fps:.2f}",
        str(s.get("skipped_no_pose", "n/a")),
        str(sum((s.get("missing_cameras") or {}).values())),
        str(s.get("resets", "n/a")),
        submission,
    ]


DRAW_RULE = (
    f"Drawn: the boxes with a track id and cls_score &ge; {DRAW_THRESHOLD} within the class range of the nuScenes "
    "evaluation, as on a dataset run's pages. A recording has no ground truth here: the scores are in the metrics "
    "(sparse4d-eval on the run's results_nusc.json, when the bag rig records the sample tokens)."
)


def bag_page(b: BagTracks, pictures: list[dict], note: str | None) -> str:
    """The page of one bag: counts, the track timeline, the drawn frames."""
    timeline, hidden = H.timeline_svg(len(b.lines), b.ids_per_frame, [])
    stats = H.table(BAG_HEADERS, [bag_row(b, prefix="")], numeric=range(1, 9))
    t0 = b.lines[0]["stamp_ns"] if b.lines else 0
    figs = []
    for p in pictures:
        line = b.lines[p["index"]]
        figs.append(
            f'<h3 id="frame-{p["index"]}">Frame {p["index"]} (t = +{(line["stamp_ns"] - t0) / 1e9:.1f} s), '
            f"{H.esc(p['why'])}: {p['boxes']} boxes drawn</h3>"
            f'<figure><img src="{_href(b.name, p["file"])}" alt="frame {p["index"]} predictions" loading="eager">'
            "<figcaption>Predictions, colour = track id, on the bag's own images.</figcaption></figure>"
        )
    if note:
        figs.append(f'<p class="warn">No frame drawn: {H.esc(note)}.</p>')
    body = (
        '<nav class="crumbs"><a href="../index.html">&larr; report</a> &middot; <a href="../index.html#bags">bags</a></nav>'
        f'<section><h2>Counts</h2>{stats}<p class="note">{DRAW_RULE}</p></section>'
        '<section><h2>Track timeline</h2><p class="note">One row per track id drawn (sorted by id), one column per '
        "frame.</p>"
        f'<div class="timeline">{timeline}</div>'
        + (f'<p class="note">{hidden} more tracks not shown.</p>' if hidden else "")
        + "</section>"
        + f"<section><h2>Frames</h2>{''.join(figs)}</section>"
    )
    bag = b.summary.get("bag") or b.name
    return H.page(f"Bag {b.name}", f"{H.esc(bag)} &middot; {len(b.lines)} frames", body, "../style.css")


def build_bag_report(run: RunFolder, metrics, curves, out_dir: Path, frames_per_bag: int = 3, log=print) -> dict:
    """The report of a --bag run into out_dir (an empty folder): settings, metrics when given, one
    row and one page per bag (its timeline and frames drawn from the bag itself) -> the record."""
    t0 = time.perf_counter()
    (out_dir / "bags").mkdir(parents=True)
    (out_dir / "data").mkdir()
    bags, images = [], 0
    for k, (name, folder) in enumerate(run.bags.items(), 1):
        ts = time.perf_counter()
        summary_path = folder / BAG_SUMMARY_FILE
        summary = _read_json(summary_path, "RUN_DIR") if summary_path.is_file() else {}
        b = BagTracks.of(name, read_tracks(folder / TRACKS_FILE), summary)
        picks = pick_frames(b.drawn, frames_per_bag, "the frame with the most boxes", "a busy frame")
        pictures, note = draw_bag_frames(summary.get("bag"), run.run.get("bag_rig"), b, picks, out_dir / "bags" / name)
        images += len(pictures)
        (out_dir / "bags" / f"{name}.html").write_text(bag_page(b, pictures, note))
        bags.append(b)
        log(
            f"[{PROG}] bag {k}/{len(run.bags)} {name}: {len(b.lines)} frames, {b.tracks} tracks, "
            f"{len(pictures)} frames drawn ({time.perf_counter() - ts:.2f} s)" + (f"; {note}" if note else "")
        )
    scenes = [b.summary["submissions"]["scene"] for b in bags if b.summary.get("submissions")]
    table = H.table(BAG_HEADERS, [bag_row(b) for b in bags], numeric=range(1, 9))
    body = (
        settings_section(run, str(run.run.get("bag_rig")), len(bags))
        + metrics_section(metrics, curves, run, scenes)
        + fleet_section(run.fleet)
        + f'<section id="bags"><h2>Bags</h2><p class="note">{DRAW_RULE}</p>{table}</section>'
    )
    extra = {"bags": len(bags), "scenes": 0}
    return _finish(run, metrics, out_dir, f"{len(bags)} bags", body, [("bags", "bags")], images, t0, extra)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG,
        description="A static HTML report of a sparse4d-run folder: settings, metrics and PR curves, the fleet "
        "workers, the worst scenes, one page per scene. Opens from file://, no server.",
    )
    add_version_argument(p)
    p.add_argument("run_dir", metavar="RUN_DIR", help="the --out folder of sparse4d-run")
    p.add_argument("--metrics", default=None, metavar="METRICS_DIR", help="the --out folder of sparse4d-eval")
    p.add_argument("--data", default=None, help="the dataset (default: the one recorded in RUN_DIR/run.json)")
    p.add_argument("--out", required=True, metavar="REPORT_DIR", help="the report folder (index.html)")
    p.add_argument("--frames-per-scene", type=positive_int, default=3, help="frames drawn on each scene (or bag) page")
    p.add_argument("--worst", type=positive_int, default=10, help="how many worst scenes the index lists")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return run_cli(PROG, lambda: _main(args))


def _main(args) -> int:
    out = Path(args.out)
    log = (lambda _line: None) if args.quiet else (lambda line: print(line, file=sys.stderr, flush=True))
    _check_out(out)
    run = read_run(args.run_dir)
    metrics, curves = read_metrics(args.metrics) if args.metrics else (None, None)
    if run.is_bag_run:
        if args.data is not None:
            raise UsageError(
                f"--data: {run.path} is a sparse4d-run --bag folder: its frames come from the bags, not a dataset"
            )
        log(f"[{PROG}] {run.path}: {len(run.bags)} bags; bag rig {run.run.get('data')}")
    else:
        dataset = open_dataset(run, args.data)
        log(f"[{PROG}] {run.path}: {len(run.scene_files)} scenes; dataset {dataset.dataroot}")
    with atomic_dir(out) as tmp:
        if run.is_bag_run:
            record = build_bag_report(run, metrics, curves, tmp, args.frames_per_scene, log)
        else:
            record = build_report(run, dataset, metrics, curves, tmp, args.frames_per_scene, args.worst, log)
    what = f"{record['bags']} bags" if "bags" in record else f"{record['scenes']} scenes"
    print(
        f"[{PROG}] wrote {out / 'index.html'} ({what}, {record['images']} pictures, "
        f"{record['seconds']:.1f} s); open it in a browser (file://{(out / 'index.html').resolve()})"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
