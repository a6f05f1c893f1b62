"""sparse4d-eval: the nuScenes detection and tracking metrics of a submission, by nuscenes-devkit itself.

    sparse4d-eval --data DIR --split val --results OUT/results_nusc.json [--tracking OUT/tracking_nusc.json] --out METRICS

The numbers are computed by nuscenes-devkit 1.2.0's own evaluation classes, run in the cached
venv of runtime.apps.devkit (the devkit pins numpy < 2): ``DetectionEval`` with the
``detection_cvpr_2019`` config (its loaders, add_center_dist, filter_eval_boxes, accumulate,
calc_ap, calc_tp, DetectionMetrics, NDS and the PR/TP plots) and ``TrackingEval`` with
``tracking_nips_2019`` (create_tracks, TrackingEvaluation on motmetrics: AMOTA, AMOTP, MOTA,
IDS...). Nothing of the metrics is written here.

The devkit maps the names train/val/mini_val... to the official nuScenes scenes. For any other
dataset it reads custom splits from DIR/<version>/splits.json (``get_scenes_of_custom_split``).
So that every split goes the same way, the job runs the devkit under a split name of its own
(EVAL_SPLIT) and points the devkit's custom-split lookup (``nuscenes.utils.splits.
_get_custom_splits_file_path``, the hook its unit tests mock) at a file listing the scenes of the
requested split, as runtime.dataset resolves it. The devkit then loads the GT of exactly those
samples (``load_gt_of_sample_tokens``) and creates the tracks of exactly those scenes.

Before the devkit runs, the submission is checked here against the split: an entry for a
sample outside the split, or a split sample without an entry, is one line naming the sample
(exit 2). A submission without a single box (an untrained model under paper tracking may keep
none) is reported as not scored: the devkit raises on it (filter_eval_boxes: "Invalid box type").
A file of another kind is one line saying what it is and what to pass: a folder, sparse4d-run
--bag's tracks.jsonl, run.json, or the tracking submission given as --results (and the detection one
as --tracking). A bag run's OUT/results_nusc.json (written when its bag rig records the sample
tokens) is scored as a dataset run's.

Besides the devkit's own files, METRICS/pr_curves.json holds the detection precision/recall curves
(per class and distance threshold, from the devkit's detection/metrics_details.json) that
sparse4d-report plots, and metrics.json's detection "recall" the highest recall per class and
distance threshold. Everything the devkit prints goes to METRICS/devkit.log; --verbose echoes it.

metrics.json's "duplicate_rate" is not the devkit's: it is computed here, in numpy, from the
detection submission alone (runtime.duplicates: the share of the boxes with detection_score >= 0.2
that lie within a class distance of a more confident box of their class), per class and overall.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from runtime.apps import UsageError, add_version_argument, plural
from runtime.apps.cli import error_exit, run_cli
from runtime.duplicates import duplicate_rate
from runtime.jsonio import read_json, write_json
from runtime.nuscenes_io import CLASS_NAMES, evaluated_gt_mask

PROG = "sparse4d-eval"
EVAL_SPLIT = "sparse4d_eval"
DETECTION_CONFIG = "detection_cvpr_2019"
TRACKING_CONFIG = "tracking_nips_2019"
TP_NAMES = {"trans_err": "mATE", "scale_err": "mASE", "orient_err": "mAOE", "vel_err": "mAVE", "attr_err": "mAAE"}
TRACKING_KEYS = (
    "amota", "amotp", "recall", "motar", "mota", "motp", "mt", "ml", "ids", "frag", "tp", "fp", "fn", "faf"
)  # fmt: skip
COUNT_METRICS = ("MT", "ML", "IDS", "FRAG", "TP", "FP", "FN")  # counts: printed as integers
PR_CURVES_FILE = "pr_curves.json"
PR_CURVES_FORMAT = "sparse4d-edge/pr-curves"
DEVKIT_LOG = "devkit.log"

# Runs inside the devkit venv (INPUT in, OUTPUT out: runtime.apps.devkit.run_in_devkit).
DEVKIT_EVAL = r"""
import json, os
import nuscenes.utils.splits as devkit_splits

split_file = os.path.join(INPUT["out"], "devkit_split.json")
with open(split_file, "w") as f:
    json.dump({INPUT["eval_set"]: INPUT["scenes"]}, f)
assert not devkit_splits.is_predefined_split(INPUT["eval_set"])
devkit_splits._get_custom_splits_file_path = lambda nusc: split_file

from nuscenes import NuScenes
from nuscenes.eval.common.config import config_factory
from nuscenes.eval.detection.evaluate import DetectionEval

OUTPUT = {}
if INPUT["results"]:
    nusc = NuScenes(version=INPUT["version"], dataroot=INPUT["dataroot"], verbose=True)
    det = DetectionEval(nusc, config_factory(INPUT["detection_config"]), INPUT["results"], INPUT["eval_set"],
                        output_dir=os.path.join(INPUT["out"], "detection"), verbose=True)
    OUTPUT["detection"] = det.main(plot_examples=0, render_curves=INPUT["plots"])
    # GT boxes per class after the devkit's own filters (class range, boxes without points)
    OUTPUT["detection_gt"] = {c: sum(1 for b in det.gt_boxes.all if b.detection_name == c) for c in det.cfg.class_names}
if INPUT["tracking"]:
    from nuscenes.eval.tracking.evaluate import TrackingEval
    trk = TrackingEval(config_factory(INPUT["tracking_config"]), INPUT["tracking"], INPUT["eval_set"],
                       os.path.join(INPUT["out"], "tracking"), INPUT["version"], INPUT["dataroot"], verbose=True)
    OUTPUT["tracking"] = trk.main(render_curves=INPUT["plots"])
"""


SUBMISSION_FILES = {"results": "results_nusc.json", "tracking": "tracking_nusc.json"}  # sparse4d-run's names
ENTRY_NAME = {"results": "detection_name", "tracking": "tracking_name"}  # the class key of each kind's entries


def _wrong_kind(path: Path, kind: str, data) -> str | None:
    """What the file is when it is not a submission of `kind` ("results" or "tracking"), and what to pass."""
    other = "tracking" if kind == "results" else "results"
    if isinstance(data, dict) and isinstance(data.get("format"), str):
        return (
            f"--{kind}: {path} is a {data['format']!r} file, not a nuScenes submission; pass sparse4d-run's "
            f"OUT/{SUBMISSION_FILES[kind]}"
        )
    if isinstance(data, dict) and isinstance(data.get("results"), dict):
        first = next((e for v in data["results"].values() if isinstance(v, list) for e in v), None)
        if isinstance(first, dict) and ENTRY_NAME[other] in first and ENTRY_NAME[kind] not in first:
            what = "tracking" if other == "tracking" else "detection"
            return (
                f"--{kind}: {path} is a {what} submission (its entries have {ENTRY_NAME[other]}); pass it as "
                f"--{other}, and the {'detection' if kind == 'results' else 'tracking'} submission "
                f"(OUT/{SUBMISSION_FILES[kind]}) as --{kind}"
            )
    return None


def check_submission(path, dataset, kind: str = "results") -> dict:
    """Load a submission JSON and check its samples against the dataset split (UsageError naming the sample).

    A file of another kind (a folder, sparse4d-run --bag's tracks.jsonl, run.json, the other submission)
    is one line saying what it is and what to pass instead."""
    path = Path(path)
    want = f"OUT/{SUBMISSION_FILES[kind]}"
    if path.is_dir():
        inside = path / SUBMISSION_FILES[kind]
        hint = f"pass {inside}" if inside.is_file() else f"pass a submission file such as sparse4d-run's {want}"
        raise UsageError(f"--{kind}: {path} is a folder, not a submission file; {hint}")
    try:
        text = path.read_text()
    except OSError as exc:
        raise UsageError(f"--{kind}: cannot read {path} ({exc.strerror})") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        if _is_tracks_file(text):
            raise UsageError(
                f"--{kind}: {path} is sparse4d-run --bag's track file (one JSON line per frame), not a nuScenes "
                f"submission; pass {SUBMISSION_FILES[kind]} from the same folder (sparse4d-run --bag writes it when "
                "the bag rig records the sample tokens, as sparse4d-bag from-nuscenes does)"
            ) from None
        raise UsageError(f"{path}: not valid JSON ({exc})") from None
    wrong = _wrong_kind(path, kind, data)
    if wrong is not None:
        raise UsageError(wrong)
    if (
        not isinstance(data, dict)
        or not isinstance(data.get("results"), dict)
        or not isinstance(data.get("meta"), dict)
    ):
        raise UsageError(
            f"{path}: expected a nuScenes submission {{'meta': {{...}}, 'results': {{sample_token: [...]}}}}"
        )
    split_tokens = dataset.sample_tokens
    wanted = set(split_tokens)
    split_name = dataset.split or "all"
    for token in data["results"]:
        if token not in wanted:
            scene = _scene_of(dataset, token)
            where = f"scene {scene!r}, not in split {split_name!r}" if scene else "not a sample of the dataset"
            raise UsageError(f"{path}: sample {token!r} is not in split {split_name!r} ({where})")
    missing = [t for t in split_tokens if t not in data["results"]]
    if missing:
        raise UsageError(
            f"{path}: no entry for sample {missing[0]!r} of split {split_name!r} "
            f"({len(missing)} of {plural(len(split_tokens), 'sample')} missing)"
        )
    return data


def _is_tracks_file(text: str) -> bool:
    """Whether the text is a tracks.jsonl of sparse4d-run --bag (its first line a track-frame object)."""
    from runtime.apps.bag_runner import TRACK_FORMAT

    try:
        first = json.loads(text.split("\n", 1)[0])
    except json.JSONDecodeError:
        return False
    return isinstance(first, dict) and first.get("format") == TRACK_FORMAT


def _scene_of(dataset, token: str) -> str | None:
    sample = dataset.sample.get(token)
    if sample is None:
        return None
    scene = dataset.scene.get(sample.get("scene_token"))
    return None if scene is None else scene.get("name")


def evaluate(
    dataset, results_path, tracking_path=None, out_dir="metrics", plots: bool = True, echo=None, progress=None
) -> dict:
    """Run the devkit's detection (and tracking) evaluation on the dataset's split -> metrics dict.

    Writes the devkit's metrics_summary.json, metrics_details.json and plots/ under
    out_dir/detection and out_dir/tracking, out_dir/pr_curves.json (`pr_curves`, the detection
    precision/recall arrays per class), out_dir/devkit.log (everything the devkit printed) and
    out_dir/metrics.json (returned), whose "duplicate_rate" (`submission_duplicates`) is computed
    here from the detection submission. echo gets each devkit line, progress the venv install's.
    """
    from runtime.apps.devkit import DEVKIT_EXTRAS, DEVKIT_REQUIREMENT, run_in_devkit

    out_dir = Path(out_dir).resolve()
    duplicates = submission_duplicates(results_path)  # before the devkit: a bad entry fails at once
    duplicates["ground_truth"] = ground_truth_duplicates(dataset)
    out_dir.mkdir(parents=True, exist_ok=True)
    inputs = {
        "dataroot": str(dataset.dataroot.resolve()),
        "version": dataset.version,
        "scenes": [s.name for s in dataset.scenes],
        "eval_set": EVAL_SPLIT,
        "results": str(Path(results_path).resolve()),
        "tracking": str(Path(tracking_path).resolve()) if tracking_path else None,
        "out": str(out_dir),
        "plots": bool(plots),
        "detection_config": DETECTION_CONFIG,
        "tracking_config": TRACKING_CONFIG,
    }
    # The devkit cannot score a submission without a single box (filter_eval_boxes raises
    # "Invalid box type: None"), so such a part is skipped and says why.
    skipped = {}
    for part, key in (("detection", "results"), ("tracking", "tracking")):
        if inputs[key] and count_boxes(inputs[key]) == 0:
            skipped[part] = {
                "skipped": "the submission has no box at all; nuscenes-devkit cannot evaluate it",
                "results": inputs[key],
            }
            inputs[key] = None
    raw = (
        run_in_devkit(DEVKIT_EVAL, inputs, echo=echo, log=out_dir / DEVKIT_LOG, progress=progress)
        if inputs["results"] or inputs["tracking"]
        else {}
    )
    metrics = {
        "devkit": [DEVKIT_REQUIREMENT, *DEVKIT_EXTRAS],
        "dataset": str(dataset.dataroot),
        "version": dataset.version,
        "split": dataset.split,
        "scenes": inputs["scenes"],
        "samples": len(dataset.sample_tokens),
        **skipped,
    }
    if "detection" in raw:
        d = raw["detection"]
        metrics["detection"] = {
            "config": DETECTION_CONFIG,
            "results": inputs["results"],
            "mAP": d["mean_ap"],
            "NDS": d["nd_score"],
            **{TP_NAMES[k]: v for k, v in d["tp_errors"].items()},
            "per_class_AP": d["mean_dist_aps"],
            "per_class_tp_errors": d["label_tp_errors"],
            "AP_by_distance": d["label_aps"],
        }
    if "tracking" in raw:
        t = raw["tracking"]
        metrics["tracking"] = {
            "config": TRACKING_CONFIG,
            "results": inputs["tracking"],
            **{k.upper(): t.get(k) for k in TRACKING_KEYS},
            "per_class": t.get("label_metrics", {}),
        }
    if "detection" in raw:
        details = out_dir / "detection" / "metrics_details.json"
        curves = pr_curves(read_json(details, strict=False))
        write_json(out_dir / PR_CURVES_FILE, curves)
        metrics["detection"]["pr_curves"] = PR_CURVES_FILE
        metrics["detection"]["recall"] = max_recall(curves, raw["detection_gt"])
    metrics["duplicate_rate"] = duplicates
    write_json(out_dir / "metrics.json", metrics, allow_nan=True)
    return metrics


def pr_curves(metrics_details: dict) -> dict:
    """The precision/recall curves of the devkit's detection/metrics_details.json, per class and distance threshold.

    metrics_details: {"car:0.5": DetectionMetricData.serialize(), ...} as nuscenes-devkit writes it
    (101 recall points, linspace(0, 1); precision interpolated onto them, 0 past the last recall
    reached; confidence the score threshold at each point). Returns {"format", "version", "config",
    "dist_ths": [m, ...], "classes": {name: {"0.5": {"recall": [101], "precision": [101],
    "confidence": [101]}, ...}}}, the values rounded to 1e-6.
    """
    classes: dict[str, dict] = {}
    dist_ths: set[float] = set()
    for key, data in metrics_details.items():
        name, sep, th = key.rpartition(":")
        if not sep:
            raise ValueError(f"metrics_details: expected keys 'class:threshold', got {key!r}")
        dist_ths.add(float(th))
        classes.setdefault(name, {})[str(float(th))] = {
            part: [round(float(v), 6) for v in data[part]] for part in ("recall", "precision", "confidence")
        }
    return {
        "format": PR_CURVES_FORMAT,
        "version": 1,
        "config": DETECTION_CONFIG,
        "source": "detection/metrics_details.json (nuscenes-devkit DetectionMetricData)",
        "dist_ths": sorted(dist_ths),
        "classes": classes,
    }


def max_recall(curves: dict, gt_counts: dict[str, int]) -> dict:
    """The highest recall each class reaches at each distance threshold (the last point of its
    curve with a precision > 0, so on the devkit's 0.01 grid, rounded down), and over all classes
    weighted by their GT boxes (those the devkit kept): {"gt": {class: n}, "overall": {"2.0": r},
    "per_class": {class: {"2.0": r}}}; a class without GT has no entry in per_class.
    """
    per_class: dict[str, dict[str, float]] = {}
    for name, by_th in curves["classes"].items():
        if gt_counts.get(name, 0) == 0:
            continue
        per_class[name] = {}
        for th, c in by_th.items():
            reached = [r for r, p in zip(c["recall"], c["precision"]) if p > 0]
            per_class[name][th] = round(max(reached), 6) if reached else 0.0
    total = sum(gt_counts.get(name, 0) for name in per_class)
    overall = (
        {
            str(float(th)): round(sum(per_class[n][str(float(th))] * gt_counts[n] for n in per_class) / total, 6)
            for th in curves["dist_ths"]
        }
        if total
        else {}
    )
    return {"gt": {n: int(gt_counts[n]) for n in per_class}, "overall": overall, "per_class": per_class}


def submission_duplicates(path) -> dict:
    """The duplicate rate (runtime.duplicates.duplicate_rate) of a detection submission file.

    Per sample, the boxes' ground-plane centres (translation x, y, global frame), detection_name and
    detection_score. Returns duplicate_rate's dict with "results" (the file) and "score"
    ("detection_score") added. UsageError naming the sample and box whose entry lacks these or
    names a class outside the 10 of detection_cvpr_2019.
    """
    index = {name: i for i, name in enumerate(CLASS_NAMES)}
    frames = []
    for token, entries in read_json(path, strict=False)["results"].items():
        xy, labels, scores = [], [], []
        for i, e in enumerate(entries):
            where = f"{path}: sample {token!r}, box {i}"
            try:
                x, y = float(e["translation"][0]), float(e["translation"][1])
                score = float(e["detection_score"])
                name = e["detection_name"]
            except (KeyError, IndexError, TypeError, ValueError):
                raise UsageError(
                    f"{where}: expected translation [x, y, z], detection_name and detection_score, got {e!r:.200}"
                ) from None
            if name not in index:
                raise UsageError(f"{where}: detection_name: expected one of {', '.join(CLASS_NAMES)}, got {name!r}")
            xy.append((x, y))
            labels.append(index[name])
            scores.append(score)
        frames.append((np.array(xy, np.float64).reshape(-1, 2), labels, scores))
    return {"results": str(Path(path).resolve()), "score": "detection_score", **duplicate_rate(frames)}


def ground_truth_duplicates(dataset) -> dict:
    """The duplicate rate of the split's own ground truth, the floor of a perfect detector's: real
    objects of a class closer than its duplicate distance (cones in a row, people side by side).

    The GT boxes the nuScenes evaluation scores (runtime.nuscenes_io.evaluated_gt_mask: the 10
    classes, a lidar or radar point, within the class range) of every keyframe, all with the
    same score, so that of two boxes closer than their class's distance one counts as a
    duplicate. Returns {"confident", "duplicates", "rate", "per_class"} as `duplicate_rate` does.
    """
    frames = []
    for scene in dataset.scenes:
        for kf in dataset.keyframes(scene):
            keep = evaluated_gt_mask(kf.gt, kf.lidar2ego)
            frames.append((kf.gt.boxes[keep, :2], kf.gt.labels[keep], np.ones(int(keep.sum()))))
    rate = duplicate_rate(frames, threshold=0.0)
    return {k: rate[k] for k in ("confident", "duplicates", "rate", "per_class")}


def count_boxes(path) -> int:
    """Number of boxes in a submission file."""
    return sum(len(v) for v in read_json(path, strict=False)["results"].values())


def _f(value, digits=4, count: bool = False) -> str:
    """A metric as printed: a count (count=True, e.g. IDS 4.0) as an integer, other numbers with `digits` decimals."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "nan"
    if count and isinstance(value, (int, float)) and float(value).is_integer():
        return str(int(value))
    return f"{value:.{digits}f}" if isinstance(value, float) else str(value)


def summary_lines(metrics: dict) -> list[str]:
    out = []
    d = metrics.get("detection")
    if d is not None and "skipped" in d:
        out.append(f"detection: not scored: {d['skipped']} ({d['results']})")
    elif d is not None:
        out += [
            f"detection ({d['config']}, {plural(metrics['samples'], 'sample')}, split {metrics['split']}):",
            f"  mAP  {_f(d['mAP'])}    NDS  {_f(d['NDS'])}",
            "  " + "   ".join(f"{n} {_f(d[n])}" for n in TP_NAMES.values()),
            "  per-class AP:",
        ]
        for name, ap in d["per_class_AP"].items():
            out.append(f"    {name:<22} {_f(ap)}")
        overall = d.get("recall", {}).get("overall", {})
        if overall:
            out.append(
                "  recall (all classes): " + "   ".join(f"{float(th):g} m {_f(r, 3)}" for th, r in overall.items())
            )
    out += duplicate_lines(metrics.get("duplicate_rate"))
    t = metrics.get("tracking")
    if t is not None and "skipped" in t:
        out.append(f"tracking: not scored: {t['skipped']} ({t['results']})")
    elif t is not None:
        out += [
            f"tracking ({t['config']}):",
            f"  AMOTA {_f(t['AMOTA'])}   AMOTP {_f(t['AMOTP'])}   MOTA {_f(t['MOTA'])}   IDS {_f(t['IDS'], count=True)}",
            "  " + "   ".join(f"{k} {_f(t.get(k))}" for k in ("MOTAR", "MOTP", "RECALL", "FAF")),
            "  " + "   ".join(f"{k} {_f(t.get(k), count=True)}" for k in COUNT_METRICS if k != "IDS"),
        ]
    return out


def duplicate_lines(dup: dict | None) -> list[str]:
    """The summary of metrics.json's duplicate_rate: overall, then one line per class."""
    if dup is None:
        return []

    def rate(part: dict) -> str:
        value = "n/a" if part["rate"] is None else _f(part["rate"])
        return f"{value} ({part['duplicates']} of {part['confident']})"

    gt = dup.get("ground_truth")  # absent in a metrics.json written before it was added

    def floor(part: dict | None) -> str:
        return "" if part is None else f"   ground truth {rate(part)}"

    out = [
        f"duplicates ({dup['score']} >= {dup['threshold']:g}, within a class distance of a more confident box of "
        f"the class): {rate(dup)}{floor(gt)}",
    ]
    for name, part in dup["per_class"].items():
        out.append(
            f"    {name:<22} {dup['distance_m'][name]:>3g} m   {rate(part)}{floor(gt and gt['per_class'][name])}"
        )
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG,
        description="nuScenes detection (mAP, NDS, TP errors) and tracking (AMOTA, AMOTP, MOTA, IDS) metrics of a "
        "submission on a dataset split, computed by nuscenes-devkit 1.2.0 in its own cached venv.",
    )
    p.add_argument("--data", required=True, help="dataset root in the nuScenes layout")
    p.add_argument("--table-version", default=None, help="table folder (default: the single v1.0-* in DIR)")
    p.add_argument("--split", required=True, help="a split of DIR/<version>/splits.json, or a JSON file of scene names")
    p.add_argument(
        "--results", required=True, help="detection submission (sparse4d-run's OUT/results_nusc.json, --data or --bag)"
    )
    p.add_argument("--tracking", default=None, help="tracking submission (OUT/tracking_nusc.json); optional")
    p.add_argument("--out", required=True, help="folder for metrics.json, the devkit's summaries and the plots")
    p.add_argument("--no-plots", action="store_true", help="skip the PR/TP curve plots")
    p.add_argument(
        "--verbose", action="store_true", help=f"echo the devkit's own output (it always goes to OUT/{DEVKIT_LOG})"
    )
    p.add_argument("--quiet", action="store_true", help="no progress lines (only the metrics and errors)")
    add_version_argument(p)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)

    return run_cli(PROG, lambda: _main(args))


def _main(args) -> int:
    from runtime.apps.devkit import DevkitError
    from runtime.dataset import NuScenesDataset

    dataset = NuScenesDataset(args.data, version=args.table_version, split=args.split)
    check_submission(args.results, dataset, "results")
    if args.tracking:
        check_submission(args.tracking, dataset, "tracking")
    print(
        f"[{PROG}] {plural(len(dataset.scenes), 'scene')}, {plural(len(dataset.sample_tokens), 'sample')} of split "
        f"{args.split!r}; "
        f"running nuscenes-devkit",
        file=sys.stderr,
        flush=True,
    )

    def say(line: str) -> None:
        print(f"  [devkit] {line}", file=sys.stderr, flush=True)

    echo = say if args.verbose else None
    # a cold venv install takes about a minute: say so even under --quiet, and show its steps unless quiet
    progress = (lambda line: None if line.startswith("  ") else say(line)) if args.quiet else say
    try:
        metrics = evaluate(
            dataset, args.results, args.tracking, args.out, plots=not args.no_plots, echo=echo, progress=progress
        )
    except DevkitError as exc:  # the devkit's own failure: its message ends with the tail of its stderr
        return error_exit(PROG, str(exc), 1)
    for line in summary_lines(metrics):
        print(line)
    scored = [part for part in ("detection", "tracking") if part in metrics and "skipped" not in metrics[part]]
    plots = (
        "" if args.no_plots or not scored else ", plots under " + " and ".join(f"{args.out}/{p}/plots" for p in scored)
    )
    print(
        f"[{PROG}] wrote {Path(args.out) / 'metrics.json'}{plots}; the devkit's output is in {Path(args.out) / DEVKIT_LOG}",
        file=sys.stderr,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
