"""sparse4d-report: a real run of the shipped default model on a small synthetic dataset, its report
opened in headless Chromium (every page loads with no console error, every image and link resolves),
the metrics shown equal metrics.json, the environment record of sparse4d-run, the per-scene score on
hand-made frames, and bad input (one line, exit 2, nothing half-written).

Screenshots of the index and of a scene page are kept in the test's tmp dir, and copied into
$SPARSE4D_TEST_ARTIFACTS when it is set.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import unquote, urlparse

import cv2
import numpy as np
import onnxruntime
import pytest

import cdp
from runtime import default_model_dir
from runtime.apps import report
from runtime.apps.report import main as report_main
from runtime.apps.run import main as run_main
from runtime.cpuinfo import ISA_CLASSES
from runtime.dataset import GroundTruth
from runtime.nuscenes_io import CLASS_NAMES

ARTIFACTS_ENV = "SPARSE4D_TEST_ARTIFACTS"
BODY_BACKGROUND = "rgb(246, 247, 249)"  # style.css's --bg: the style sheet was applied
needs_chromium = pytest.mark.skipif(
    not cdp.available(), reason=f"Debian's chromium is not installed at {cdp.CHROMIUM} (apt-get install -y chromium)"
)


# -- a real run --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """sparse4d-run with the shipped default model over the 2 val scenes (4 frames each) of a synthetic dataset."""
    model = default_model_dir()
    if model is None:
        pytest.skip("this install ships no default model (runtime.default_model_dir() is None)")
    from runtime.sim.dataset import write_dataset

    root = tmp_path_factory.mktemp("report")
    write_dataset(
        root / "syn", scenes=3, frames_per_scene=4, seed=11, val_scenes=2, image_size=(450, 800), progress=False
    )
    argv = ["--data", root / "syn", "--split", "val", "--model", model, "--out", root / "run", "--threads", "1"]
    assert run_main([str(a) for a in argv] + ["--no-bar"]) == 0
    return root / "run"


def build(run_dir, out, *extra) -> int:
    return report_main([str(run_dir), "--out", str(out), "--quiet", *map(str, extra)])


def keep_artifact(path: Path) -> None:
    target = os.environ.get(ARTIFACTS_ENV)
    if target:
        Path(target).mkdir(parents=True, exist_ok=True)
        shutil.copyfile(path, Path(target) / path.name)


def local_path(url: str) -> Path:
    parsed = urlparse(url)
    assert parsed.scheme == "file", f"{url}: a report must not reach outside file://"
    return Path(unquote(parsed.path))


def crawl(browser, report_dir: Path) -> dict[Path, cdp.PageLoad]:
    """Every HTML page reachable from index.html, each opened in the browser and checked."""
    report_dir = report_dir.resolve()
    todo, seen = [report_dir / "index.html"], {}
    while todo:
        page = todo.pop()
        if page in seen:
            continue
        load = browser.open(page.as_uri())
        seen[page] = load
        assert load.errors == [], f"{page}: {load.errors}"
        info = load.info
        assert info["scripts"] == 0, f"{page}: the report has no script"
        assert info["sheets"] and all(s["loaded"] for s in info["sheets"]), f"{page}: {info['sheets']}"
        assert info["body_background"] == BODY_BACKGROUND, f"{page}: style.css not applied"
        for img in info["images"]:
            assert img["ok"] and img["width"] > 0, f"{page}: image {img['src']} did not load"
            assert local_path(img["src"]).is_relative_to(report_dir), f"{page}: {img['src']} is outside the report"
        for href in info["links"]:
            target = local_path(href)
            assert target.is_relative_to(report_dir), f"{page}: link {href} leads outside the report"
            assert target.is_file(), f"{page}: link {href} does not resolve"
            fragment = urlparse(href).fragment
            if fragment:
                assert f'id="{fragment}"' in target.read_text(), f"{page}: link {href}: no element #{fragment}"
            if target.suffix == ".html":
                todo.append(target)
    return seen


# -- sparse4d-run's environment record ---------------------------------------------------------


def test_run_summary_records_cpu_versions_threads_and_model(run_dir):
    env = json.loads((run_dir / "run_summary.json").read_text())["environment"]
    manifest = json.loads((default_model_dir() / "manifest.json").read_text())
    assert env["threads"] == 1
    assert env["model"]["preset"] == manifest["config"]["name"] == "tiny"
    assert env["model"]["input_size"] == manifest["image_size"] == [128, 352]
    assert env["model"]["num_cams"] == 6
    assert env["versions"]["onnxruntime"] == onnxruntime.__version__
    assert env["versions"]["numpy"] == np.__version__
    assert env["versions"]["opencv"] == cv2.__version__
    assert "sparse4d-edge" in env["versions"] and "openvino" not in env["versions"]  # openvino did not run
    assert env["engine"]["backends"] == {g: "onnxruntime" for g in ("encoder", "head_first", "head_temporal")}
    assert env["cpu"]["cores"] >= 1
    if Path("/proc/cpuinfo").is_file():
        names = [
            ln.split(":", 1)[1].strip()
            for ln in Path("/proc/cpuinfo").read_text().splitlines()
            if ln.startswith("model name")
        ]
        if names:
            assert env["cpu"]["model"] == names[0]
            assert env["cpu"]["isa_class"] in ISA_CLASSES


# -- the report in a browser -------------------------------------------------------------------


@needs_chromium
def test_settings_say_the_shipped_default_knows_only_the_synthetic_street(run_dir, tmp_path):
    model = json.loads((run_dir / "run_summary.json").read_text())["environment"]["model"]
    assert model["trained"].startswith("shipped default: trained on the synthetic street only (tiny, ")
    assert model["warning"].startswith("the shipped default model is trained on the synthetic street only: it will not")
    assert build(run_dir, tmp_path / "report") == 0
    page = (tmp_path / "report" / "index.html").read_text()
    settings = page[page.index('<section id="settings">') :]
    settings = settings[: settings.index("</section>")]
    assert "<th>what it detects</th>" in settings and "will not detect real objects" in settings
    assert "sparse4d-export --checkpoint sparse4dv3_r50.pth --out sparse4d_onnx" in settings
    assert model["trained"] in settings


def test_every_page_loads_in_chromium_with_its_images_and_links(run_dir, tmp_path):
    out = tmp_path / "report"
    assert build(run_dir, out) == 0
    scenes = sorted(p.stem for p in (run_dir / "scenes").glob("*.json"))
    assert len(scenes) == 2
    with cdp.Chromium(tmp_path / "profile") as browser:
        pages = crawl(browser, out)
        expected = {(out / "index.html").resolve()} | {(out / "scenes" / f"{s}.html").resolve() for s in scenes}
        assert set(pages) == expected  # every scene has a page, linked from the index
        for s in scenes:
            info = pages[(out / "scenes" / f"{s}.html").resolve()].info
            frames = len(json.loads((run_dir / "scenes" / f"{s}.json").read_text())["samples"])
            assert len(info["images"]) == 2 * min(3, frames)  # predictions and ground truth of 3 frames
            timeline = [v for v in info["svgs"] if v["label"] == "track timeline"]
            assert len(timeline) == 1 and timeline[0]["rects"] > 0
        index = pages[(out / "index.html").resolve()].info
        assert "No metrics: pass --metrics METRICS_DIR" in index["text"]
        assert index["keys"] == []  # nothing claims to come from a metrics.json
        browser.open((out / "scenes" / f"{scenes[0]}.html").resolve().as_uri())
        shot = browser.screenshot(tmp_path / "report_scene_page.png")
    img = cv2.imread(str(shot))
    assert img is not None and img.shape[1] == 1280 and img.shape[0] > 900
    keep_artifact(shot)


@pytest.fixture(scope="module")
def devkit_python():
    """The nuscenes-devkit venv (conftest marks a test that uses this fixture `network`)."""
    from runtime.apps.devkit import DevkitUnavailable
    from runtime.apps.devkit import devkit_python as cached

    try:
        return cached()
    except DevkitUnavailable as exc:
        pytest.skip(f"nuscenes-devkit venv unavailable: {exc}")


def metric_at(metrics: dict, key: str):
    value = metrics
    for part in key.split("/"):
        value = value[part]
    return value


@needs_chromium
def test_metrics_shown_equal_metrics_json_and_the_pr_curves_are_the_devkits(run_dir, tmp_path, devkit_python):
    from runtime.apps.eval import main as eval_main

    data, metrics_dir = run_dir.parent / "syn", tmp_path / "metrics"
    argv = ["--data", data, "--split", "val", "--results", run_dir / "results_nusc.json"]
    argv += ["--tracking", run_dir / "tracking_nusc.json", "--out", metrics_dir, "--quiet", "--no-plots"]
    assert eval_main([str(a) for a in argv]) == 0
    metrics = json.loads((metrics_dir / "metrics.json").read_text())
    details = json.loads((metrics_dir / "detection" / "metrics_details.json").read_text())
    curves = json.loads((metrics_dir / "pr_curves.json").read_text())
    assert curves["dist_ths"] == [0.5, 1.0, 2.0, 4.0]
    assert set(curves["classes"]) == set(CLASS_NAMES)
    for key, d in details.items():
        name, th = key.split(":")
        c = curves["classes"][name][str(float(th))]
        assert np.allclose(c["recall"], d["recall"], atol=1e-6) and np.allclose(
            c["precision"], d["precision"], atol=1e-6
        )

    out = tmp_path / "report"
    assert build(run_dir, out, "--metrics", metrics_dir) == 0
    with cdp.Chromium(tmp_path / "profile") as browser:
        pages = crawl(browser, out)
        index = pages[(out / "index.html").resolve()].info
        browser.open((out / "index.html").resolve().as_uri())
        shot = browser.screenshot(tmp_path / "report_index.png")
    shown = {}
    for key, text in index["keys"]:
        value = metric_at(metrics, key)
        if value is None:
            assert text == "n/a", key
        elif isinstance(value, float) and math.isnan(value):
            assert text == "nan", key
        else:
            assert abs(float(text) - value) <= 5.1e-5, f"{key}: shown {text}, metrics.json has {value}"
        shown[key] = text
    required = ["detection/mAP", "detection/NDS", "detection/mATE", "detection/mASE", "detection/mAOE"]
    required += ["detection/mAVE", "detection/mAAE", "tracking/AMOTA", "tracking/AMOTP", "tracking/IDS"]
    required += [f"detection/per_class_AP/{c}" for c in CLASS_NAMES]
    required += ["duplicate_rate/rate"] + [f"duplicate_rate/per_class/{c}/rate" for c in CLASS_NAMES]
    assert not [k for k in required if k not in shown], "metrics missing from the index"
    assert shown["tracking/IDS"] == str(int(metrics["tracking"]["IDS"]))
    pr = [v for v in index["svgs"] if v["label"].startswith("PR curves of ")]
    assert sorted(v["label"][len("PR curves of ") :] for v in pr) == sorted(CLASS_NAMES)
    assert all(v["polylines"] <= 4 for v in pr) and sum(v["polylines"] for v in pr) > 0
    assert (out / "data" / "metrics.json").is_file()
    img = cv2.imread(str(shot))
    assert img is not None and img.shape[1] == 1280
    keep_artifact(shot)


# -- the fleet summary -------------------------------------------------------------------------


class _Tables(HTMLParser):
    """The text of every table cell, per table, per row."""

    def __init__(self):
        super().__init__()
        self.tables, self.cell = [], None

    def handle_starttag(self, tag, attrs):
        if tag == "table":
            self.tables.append([])
        elif tag == "tr":
            self.tables[-1].append([])
        elif tag in ("td", "th"):
            self.cell = ""

    def handle_endtag(self, tag):
        if tag in ("td", "th") and self.cell is not None:
            self.tables[-1][-1].append(self.cell.strip())
            self.cell = None

    def handle_data(self, data):
        if self.cell is not None:
            self.cell += data


def test_fleet_run_shows_one_row_per_worker(run_dir, tmp_path):
    from runtime.apps.fleet import SUMMARY_FILE, FleetSummary, WorkerStats

    fleet_run = tmp_path / "run"
    shutil.copytree(run_dir, fleet_run)
    workers = [
        WorkerStats(
            slot=0,
            host="node-a",
            units=1,
            frames=4,
            busy_s=2.0,
            restarts=0,
            peak_rss_mb=512.0,
            cpu="CPU A (AMX, 2 cores)",
        ),
        WorkerStats(slot=1, host="node-b", units=1, frames=4, busy_s=4.0, restarts=1, cpu="CPU B (AVX2, 8 cores)"),
    ]
    summary = FleetSummary(
        units_total=2,
        units_skipped=0,
        units_done=2,
        frames_done=8,
        wall_s=9.0,
        startup_s=3.0,
        pool_s=5.0,
        workers=workers,
    )
    (fleet_run / SUMMARY_FILE).write_text(json.dumps(summary.to_json()))
    out = tmp_path / "report"
    assert build(fleet_run, out) == 0
    text = (out / "index.html").read_text()
    section = text[text.index('<section id="fleet">') : text.index("</section>", text.index('<section id="fleet">'))]
    parser = _Tables()
    parser.feed(section)
    (rows,) = parser.tables
    assert rows[0][:4] == ["worker", "host", "CPU", "scenes"]
    assert rows[1][:8] == ["0", "node-a", "CPU A (AMX, 2 cores)", "1", "4", "2.0", "2.00", "0"]
    assert rows[2][:8] == ["1", "node-b", "CPU B (AVX2, 8 cores)", "1", "4", "4.0", "1.00", "1"]
    assert rows[1][8] == "512" and rows[2][8] == "n/a"
    assert "8 frames in 9.0 s" in section and "1.60 frames/s over 2 workers" in section


def _duplicates_section(run_dir, metrics: dict, out) -> tuple[str, list, dict]:
    """Build a report with this metrics.json -> (its Duplicates section, the table's rows, {card: (key, value)})."""
    metrics_dir = out.parent / f"{out.name}_metrics"
    metrics_dir.mkdir()
    (metrics_dir / "metrics.json").write_text(json.dumps(metrics))
    assert build(run_dir, out, "--metrics", metrics_dir) == 0
    text = (out / "index.html").read_text()
    section = text[text.index('<h3 id="duplicates">') :]
    section = section[: section.index("</table>") + len("</table>")]
    parser = _Tables()
    parser.feed(section)
    (rows,) = parser.tables
    card = r'class="label">([^<]+)</div><div class="value"><span data-key="([^"]+)">([^<]+)<'
    return section, rows, {label: (key, value) for label, key, value in re.findall(card, section)}


def test_the_duplicate_rate_of_metrics_json_is_shown_per_class(run_dir, tmp_path):
    distance = {c: 2.0 for c in CLASS_NAMES} | {"truck": 3.5, "construction_vehicle": 3.0, "bus": 4.0, "trailer": 4.0}
    per_class = {c: {"confident": 0, "duplicates": 0, "rate": None} for c in CLASS_NAMES}
    per_class["car"] = {"confident": 8, "duplicates": 2, "rate": 0.25}
    per_class["truck"] = {"confident": 4, "duplicates": 1, "rate": 0.25}
    dup = {"results": str(run_dir / "results_nusc.json"), "score": "detection_score", "threshold": 0.2}
    dup |= {"distance_m": distance, "confident": 12, "duplicates": 3, "rate": 0.25, "per_class": per_class}
    skipped = {"skipped": "not scored in this test", "results": str(run_dir / "results_nusc.json")}
    metrics = {"devkit": [], "split": "val", "scenes": [], "samples": 8, "detection": skipped, "duplicate_rate": dup}
    section, rows, cards = _duplicates_section(run_dir, metrics, tmp_path / "report")
    assert "detection_score &ge; 0.2" in section
    assert rows[0] == ["class", "distance m", "confident", "duplicates", "rate"]
    by_class = {r[0]: r[1:] for r in rows[1:]}
    assert list(by_class) == list(CLASS_NAMES)
    assert by_class["car"] == ["2.0", "8", "2", "0.2500"]
    assert by_class["truck"] == ["3.5", "4", "1", "0.2500"]
    assert by_class["bus"] == ["4.0", "0", "0", "n/a"]
    assert cards == {
        "duplicate rate": ("duplicate_rate/rate", "0.2500"),
        "duplicates": ("duplicate_rate/duplicates", "3"),
        "confident boxes": ("duplicate_rate/confident", "12"),
    }
    # With the ground truth's own rate (sparse4d-eval writes it): one more card and column.
    gt_part = {c: {"confident": 5, "duplicates": 0, "rate": 0.0} for c in CLASS_NAMES}
    gt_part["traffic_cone"] = {"confident": 10, "duplicates": 1, "rate": 0.1}
    ground_truth = {"confident": 55, "duplicates": 1, "rate": 1 / 55, "per_class": gt_part}
    metrics["duplicate_rate"] = dup | {"ground_truth": ground_truth}
    _, rows, cards = _duplicates_section(run_dir, metrics, tmp_path / "report2")
    assert rows[0][-1] == "ground truth rate"
    by_class = {r[0]: r[1:] for r in rows[1:]}
    assert by_class["traffic_cone"][-1] == "0.1000" and by_class["car"] == ["2.0", "8", "2", "0.2500", "0.0000"]
    assert cards["ground truth rate"] == ("duplicate_rate/ground_truth/rate", "0.0182")


# -- the per-scene score -----------------------------------------------------------------------


def gt_of(rows, labels, instances, lidar_pts=None) -> GroundTruth:
    n = len(rows)
    boxes = np.zeros((n, 10))
    boxes[:, :2] = np.asarray(rows, np.float64).reshape(n, 2)
    boxes[:, 3:6] = (4.0, 2.0, 1.5)
    return GroundTruth(
        boxes=boxes,
        labels=np.asarray(labels, np.int64),
        names=np.asarray([CLASS_NAMES[k] for k in labels], str),
        categories=np.asarray([""] * n, str),
        tokens=np.asarray([f"ann{i}" for i in range(n)], str),
        instance_tokens=np.asarray(instances, str),
        num_lidar_pts=np.asarray(lidar_pts if lidar_pts is not None else [5] * n, np.int64),
        num_radar_pts=np.zeros(n, np.int64),
        visibility=np.asarray(["4"] * n, str),
        attributes=np.asarray([""] * n, str),
    )


def sample_of(rows, labels, ids, cls_scores, scores=None) -> dict:
    n = len(rows)
    boxes = np.zeros((n, 10))
    boxes[:, :2] = np.asarray(rows, np.float64).reshape(n, 2)
    boxes[:, 3:6] = (4.0, 2.0, 1.5)
    return {
        "boxes": boxes.tolist(),
        "labels": list(labels),
        "track_ids": list(ids),
        "cls_scores": list(cls_scores),
        "scores": list(scores if scores is not None else cls_scores),
        "lidar2ego": np.eye(4).tolist(),
    }


def test_match_frame_takes_the_best_scored_first_within_2m_of_the_same_class():
    car, truck, ped = CLASS_NAMES.index("car"), CLASS_NAMES.index("truck"), CLASS_NAMES.index("pedestrian")
    gt_xy = np.array([[0.0, 0.0], [3.0, 0.0], [10.0, 0.0]])
    gt_labels = np.array([car, car, ped])
    pred_xy = np.array([[1.5, 0.0], [0.5, 0.0], [10.0, 2.5], [3.0, 0.0]])
    pred_labels = np.array([car, car, ped, truck])
    scores = np.array([0.5, 0.9, 0.8, 0.7])
    # pred 1 (0.9) takes GT 0; pred 0 then takes GT 1 at 1.5 m; the pedestrian is 2.5 m off; the truck is another class.
    assert report.match_frame(pred_xy, pred_labels, scores, gt_xy, gt_labels) == [(1, 0), (0, 1)]
    assert report.match_frame(pred_xy[:0], pred_labels[:0], scores[:0], gt_xy, gt_labels) == []


def test_score_scene_counts_tp_fp_fn_and_identity_switches():
    car = CLASS_NAMES.index("car")
    gts = [
        gt_of([[5, 0], [20, 0]], [car, car], ["X", "Y"], lidar_pts=[3, 0]),  # Y has no lidar point: not scored
        gt_of([[5, 0]], [car], ["X"]),
        gt_of([[5, 0]], [car], ["X"]),
    ]
    samples = [
        sample_of([[5.2, 0], [20, 0]], [car, car], [1, 7], [0.6, 0.6]),  # TP (id 1); the box on Y is a FP
        sample_of(
            [[5.1, 0], [30, 0], [5, 0.5]], [car, car, car], [2, 3, 4], [0.5, 0.5, 0.1]
        ),  # TP as id 2, FP; id 4 not drawn
        sample_of([[60, 0]], [car], [2], [0.9]),  # beyond the 50 m car range: not drawn; X is missed
    ]
    s = report.score_scene("scene", samples, gts)
    assert (s.tp, s.fp, s.fn) == (2, 2, 1)
    assert s.per_frame == [(1, 1, 0), (1, 1, 0), (0, 0, 1)]
    assert s.switches == [{"frame": 1, "instance": "X", "old": 1, "new": 2}]
    assert s.f1 == pytest.approx(4 / 7)
    assert s.ids_per_frame == [[1, 7], [2, 3], []]
    assert s.gt_boxes == 3 and s.drawn_boxes == 4
    # every frame has one error: the earliest is the worst, then the last, then the next worst
    assert report.choose_frames(s, 3) == [
        (0, "the worst frame (most FP + FN)"),
        (1, "a bad frame"),
        (2, "the last frame"),
    ]


def test_choose_frames_takes_the_worst_then_the_first_and_last():
    s = report.SceneScore(name="s", frames=5, per_frame=[(1, 0, 0), (0, 2, 1), (0, 5, 0), (1, 0, 1), (1, 0, 0)])
    assert report.choose_frames(s, 3) == [
        (0, "the first frame"),
        (2, "the worst frame (most FP + FN)"),
        (4, "the last frame"),
    ]
    assert report.choose_frames(s, 1) == [(2, "the worst frame (most FP + FN)")]
    assert [i for i, _ in report.choose_frames(s, 4)] == [0, 1, 2, 4]
    assert len(report.choose_frames(s, 9)) == 5


def test_timeline_rows_are_sorted_by_track_id_with_labels_of_at_least_12px():
    import re

    from runtime.apps import report_html

    # id 56 appears before 44 and 100 before 9: the rows still go 7, 9, 44, 56, 100
    svg, hidden = report_html.timeline_svg(3, [[56, 7], [44, 56], [100, 9]], [])
    assert hidden == 0
    texts = re.findall(r'<text x="[^"]+" y="([^"]+)" font-size="([^"]+)"([^>]*)>([^<]*)</text>', svg)
    rows = sorted((float(y), int(t)) for y, _, attrs, t in texts if 'text-anchor="end"' in attrs)  # the id labels
    frames = [int(t) for _, _, attrs, t in texts if 'text-anchor="middle"' in attrs]
    assert [t for _, t in rows] == [7, 9, 44, 56, 100] and frames == [0, 1, 2]
    assert len(texts) == 9 and min(float(size) for _, size, _, _ in texts) >= 12
    bars = re.findall(r'<rect x="[^"]+" y="([^"]+)"[^>]*><title>id (\d+):', svg)
    assert [int(t) for _, t in sorted((float(y), t) for y, t in bars)] == [7, 9, 44, 56, 100]  # one bar a row


def test_the_report_labels_its_own_id_changes_apart_from_the_devkits_ids(run_dir, tmp_path):
    import re

    trk = {"config": "tracking_nips_2019", "AMOTA": 0.4, "IDS": 4.0, "FP": 13.0, "per_class": {}}
    html = report.tracking_html(trk)
    card = r'class="label">([^<]+)</div><div class="value"><span data-key="[^"]+">([^<]+)<'
    cards = dict(re.findall(card, html))
    assert cards["IDS (devkit)"] == "4" and cards["FP"] == "13" and "IDS" not in cards
    out = tmp_path / "report"
    assert build(run_dir, out) == 0
    parser = _Tables()
    parser.feed((out / "index.html").read_text())
    scene_tables = [t for t in parser.tables if t and "F1 (score)" in t[0]]
    assert len(scene_tables) == 2
    for t in scene_tables:
        assert "ID changes (report's count)" in t[0] and "ID switches" not in t[0]


def test_pr_curves_of_the_devkits_metric_details():
    from runtime.apps.eval import pr_curves

    details = {
        "car:0.5": {
            "recall": [0.0, 0.5, 1.0],
            "precision": [1.0, 0.5, 0.0],
            "confidence": [0.9, 0.4, 0.0],
            "trans_err": [0, 0, 0],
        },
        "car:2.0": {
            "recall": [0.0, 0.5, 1.0],
            "precision": [1.0, 0.75, 0.25],
            "confidence": [0.9, 0.5, 0.1],
            "trans_err": [0, 0, 0],
        },
    }
    curves = pr_curves(details)
    assert curves["format"] == "sparse4d-edge/pr-curves" and curves["dist_ths"] == [0.5, 2.0]
    assert curves["classes"]["car"]["2.0"] == {
        "recall": [0.0, 0.5, 1.0],
        "precision": [1.0, 0.75, 0.25],
        "confidence": [0.9, 0.5, 0.1],
    }
    with pytest.raises(ValueError, match="class:threshold"):
        pr_curves({"car": {}})


# -- bad input ---------------------------------------------------------------------------------


def last_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def test_not_a_run_folder_is_one_line_and_exit_2(tmp_path, capsys):
    (tmp_path / "notarun").mkdir()
    assert build(tmp_path / "notarun", tmp_path / "out") == 2
    assert (
        last_line(capsys)
        == f"sparse4d-report: error: RUN_DIR: {tmp_path / 'notarun'} is not a sparse4d-run folder (no run.json)"
    )
    assert not (tmp_path / "out").exists()


def test_missing_dataset_is_one_line_and_exit_2_with_nothing_written(run_dir, tmp_path, capsys):
    moved = tmp_path / "run"
    shutil.copytree(run_dir, moved)
    record = json.loads((moved / "run.json").read_text())
    record["data"] = str(tmp_path / "gone")
    (moved / "run.json").write_text(json.dumps(record))
    assert build(moved, tmp_path / "out") == 2
    line = last_line(capsys)
    assert (
        line.startswith("sparse4d-report: error: the run's dataset")
        and str(tmp_path / "gone") in line
        and "--data" in line
    )
    assert not (tmp_path / "out").exists() and list(tmp_path.glob(".out*")) == []
    # --data points the report at the dataset where it now is
    assert build(moved, tmp_path / "out", "--data", run_dir.parent / "syn") == 0


def test_metrics_folder_without_metrics_json_is_refused(run_dir, tmp_path, capsys):
    (tmp_path / "m").mkdir()
    assert build(run_dir, tmp_path / "out", "--metrics", tmp_path / "m") == 2
    assert "--metrics: no metrics.json in" in last_line(capsys)
    assert not (tmp_path / "out").exists()


def test_out_that_is_not_a_report_is_left_alone(run_dir, tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    assert build(run_dir, out) == 2
    assert "is a non-empty folder that is not a report" in last_line(capsys)
    assert [p.name for p in out.iterdir()] == ["notes.txt"]


def test_an_interrupted_rebuild_keeps_the_old_report_and_leaves_no_temporary(run_dir, tmp_path, monkeypatch):
    out = tmp_path / "report"
    assert build(run_dir, out) == 0
    before = json.loads((out / "report.json").read_text())
    calls = []

    def failing_write(path, img):
        calls.append(path)
        if len(calls) == 3:
            raise KeyboardInterrupt
        cv2.imwrite(str(path), img)

    monkeypatch.setattr(report, "write_jpeg", failing_write)
    with pytest.raises(KeyboardInterrupt):
        build(run_dir, out, "--frames-per-scene", "1")
    assert json.loads((out / "report.json").read_text()) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report"]
    monkeypatch.undo()
    assert build(run_dir, out, "--frames-per-scene", "1") == 0
    after = json.loads((out / "report.json").read_text())
    assert after["images"] == 2 * after["scenes"] == 4 and before["images"] == 12
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report"]


def test_the_fleet_section_reads_a_summary_written_before_units_had_their_name():
    from runtime.apps.report import fleet_section

    old = {"scenes_total": 3, "scenes_skipped": 1, "scenes_done": 2, "frames_done": 8, "failures": [
        {"scene": "scene-c", "error": "a corrupt image", "attempts": 1}
    ], "workers": [{"slot": 0, "host": "a", "scenes": 2, "frames": 8, "busy_s": 2.0, "restarts": 0}]}  # fmt: skip
    new = {**old, "units_total": 3, "units_skipped": 1, "units_done": 2, "unit": "scene", "failures": [
        {"unit": "scene-c", "error": "a corrupt image", "attempts": 1}
    ], "workers": [{"slot": 0, "host": "a", "units": 2, "frames": 8, "busy_s": 2.0, "restarts": 0}]}  # fmt: skip
    for k in ("scenes_total", "scenes_skipped", "scenes_done"):
        del new[k]
    assert fleet_section(old) == fleet_section(new)
    assert "2 scenes (1 done before), 8 frames" in fleet_section(new) and "scene-c: a corrupt image" in fleet_section(
        new
    )
