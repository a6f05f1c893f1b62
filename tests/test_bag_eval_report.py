"""The README's bag commands end to end: a bag run is evaluated and reported as a dataset run is.

    sparse4d-synth --out syn --scenes 4 --frames-per-scene 4 --val-scenes 1
    sparse4d-bag from-nuscenes --data syn --scene synth-0003 --out scene.mcap
    sparse4d-run --bag scene.mcap --bag-rig scene.bag_rig.json --model default --out out
    sparse4d-eval --data syn --split val --results out/results_nusc.json --tracking out/tracking_nusc.json ...
    sparse4d-report out [--metrics METRICS] --out report

each through its module's main([...]). The expected values come from the dataset's own tables (read
here as JSON) and from `sparse4d-run --data` over the same scene; the eval part needs the
nuscenes-devkit venv (`network`), the report without metrics does not. Files of the wrong kind (the
track file as a submission, another tool's folder as a run) are one line naming what they are.
"""

from __future__ import annotations

import json
import re
from html.parser import HTMLParser
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("rosbags", reason="the bag path needs the bags extra (pip install 'sparse4d-edge[bags]')")

from runtime.apps import bag as bag_app  # noqa: E402
from runtime.apps import eval as eval_app  # noqa: E402
from runtime.apps import report as report_app  # noqa: E402
from runtime.apps import run as run_app  # noqa: E402
from runtime.apps import synth  # noqa: E402
from runtime.bag_rig import BagRig  # noqa: E402
from runtime.errors import InputError  # noqa: E402
from runtime.nuscenes_io import CLASS_NAMES, CLASS_RANGE  # noqa: E402

FRAMES = 4
SCENE = "synth-0003"


def call(main, capsys, *argv) -> tuple[int, str, str]:
    rc = main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


@pytest.fixture(scope="module")
def readme(tmp_path_factory):
    """The README's commands (fewer frames), plus the dataset run of the same scene for reference."""
    root = tmp_path_factory.mktemp("readme")
    syn, bag, rig, out, ref = root / "syn", root / "scene.mcap", root / "scene.bag_rig.json", root / "out", root / "ref"
    argv = ["--out", syn, "--scenes", "4", "--frames-per-scene", FRAMES, "--val-scenes", "1", "--quiet"]
    assert synth.main([str(a) for a in argv]) == 0
    assert bag_app.main(["from-nuscenes", "--data", str(syn), "--scene", SCENE, "--out", str(bag), "--no-bar"]) == 0
    assert rig.is_file()
    argv = ["--bag", bag, "--bag-rig", rig, "--model", "default", "--out", out, "--no-bar"]
    assert run_app.main([str(a) for a in argv]) == 0
    argv = ["--data", syn, "--split", "val", "--scenes", SCENE, "--model", "default", "--out", ref, "--no-bar"]
    assert run_app.main([str(a) for a in argv]) == 0
    return {"root": root, "syn": syn, "bag": bag, "rig": rig, "out": out, "ref": ref}


def table(root: Path, name: str) -> list[dict]:
    folder = next(p for p in root.iterdir() if p.name.startswith("v1.0"))
    return json.loads((folder / f"{name}.json").read_text())


def keyframes(root: Path, scene: str) -> list[tuple[str, int]]:
    """(sample token, CAM_FRONT image stamp ns) of the scene's keyframes in temporal order, from the tables."""
    (rec,) = [s for s in table(root, "scene") if s["name"] == scene]
    samples = {s["token"]: s for s in table(root, "sample")}
    sensors = {s["token"]: s["channel"] for s in table(root, "sensor")}
    channel = {c["token"]: sensors[c["sensor_token"]] for c in table(root, "calibrated_sensor")}
    front = {
        sd["sample_token"]: sd["timestamp"] * 1000
        for sd in table(root, "sample_data")
        if sd["is_key_frame"] and channel[sd["calibrated_sensor_token"]] == "CAM_FRONT"
    }
    out, token = [], rec["first_sample_token"]
    while token:
        out.append((token, front[token]))
        token = samples[token]["next"]
    return out


def assert_same_submission(got: dict, want: dict) -> None:
    """Equal entries: names, ids and attributes exactly, numbers to 1e-9 (the poses come from tf, not the tables)."""
    assert got["meta"] == want["meta"] and list(got["results"]) == list(want["results"])
    for token, entries in want["results"].items():
        assert len(got["results"][token]) == len(entries), token
        for a, b in zip(got["results"][token], entries):
            assert a.keys() == b.keys()
            for key, value in b.items():
                if isinstance(value, (list, float)):
                    np.testing.assert_allclose(a[key], value, rtol=0, atol=1e-9, err_msg=f"{token} {key}")
                else:
                    assert a[key] == value, (token, key)


# -- the run writes the submissions --------------------------------------------------------------


def test_from_nuscenes_records_the_scenes_sample_tokens_at_the_anchor_stamps(readme):
    doc = json.loads(readme["rig"].read_text())
    assert doc["nuscenes"]["scene"] == SCENE
    assert [(s["token"], s["stamp_ns"]) for s in doc["nuscenes"]["samples"]] == keyframes(readme["syn"], SCENE)
    assert len(doc["nuscenes"]["samples"]) == FRAMES
    assert BagRig.from_json(readme["rig"]).to_dict()["nuscenes"] == doc["nuscenes"]  # read back as written


def test_the_bag_run_writes_the_submissions_of_the_dataset_run_of_its_scene(readme):
    out, ref = readme["out"], readme["ref"]
    tokens = [t for t, _ in keyframes(readme["syn"], SCENE)]
    for name in ("results_nusc.json", "tracking_nusc.json"):
        got, want = json.loads((out / name).read_text()), json.loads((ref / name).read_text())
        assert list(got["results"]) == tokens
        assert_same_submission(got, want)
    assert sum(len(v) for v in json.loads((out / "results_nusc.json").read_text())["results"].values()) > 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["submissions"] == {
        "scene": SCENE,
        "samples": FRAMES,
        "keyframes": FRAMES,
        "other_frames": 0,
        "boxes": sum(len(json.loads(x)["scores"]) for x in (out / "tracks.jsonl").read_text().splitlines()),
    }
    assert summary["environment"]["model"]["preset"] == "tiny"  # what the report's settings show


def test_a_bag_rig_without_sample_tokens_writes_no_submission(readme, tmp_path, capsys):
    doc = json.loads(readme["rig"].read_text())
    del doc["nuscenes"]
    (tmp_path / "plain.json").write_text(json.dumps(doc))
    argv = ["--bag", readme["bag"], "--bag-rig", tmp_path / "plain.json", "--model", "default", "--out", tmp_path / "o"]
    rc, _, err = call(run_app.main, capsys, *argv, "--no-bar")
    assert rc == 0, err
    assert (tmp_path / "o" / "tracks.jsonl").is_file() and not (tmp_path / "o" / "results_nusc.json").exists()
    assert json.loads((tmp_path / "o" / "summary.json").read_text())["submissions"] is None
    # another scene's tokens: no frame is one of its keyframes, so nothing is written and the run says so
    doc["nuscenes"] = {"scene": "synth-0000", "samples": [{"token": t, "stamp_ns": s} for t, s in keyframes(readme["syn"], "synth-0000")]}  # fmt: skip
    (tmp_path / "other.json").write_text(json.dumps(doc))
    argv[3], argv[-1] = tmp_path / "other.json", tmp_path / "o2"
    rc, _, err = call(run_app.main, capsys, *argv, "--no-bar")
    assert rc == 0 and "no frame is a keyframe of scene 'synth-0000'" in err
    assert not (tmp_path / "o2" / "results_nusc.json").exists()


def test_the_bag_rigs_sample_tokens_are_checked(readme):
    doc = json.loads(readme["rig"].read_text())
    samples = doc["nuscenes"]["samples"]
    for edit, field in (
        (lambda s: s.__setitem__(1, {**s[1], "token": s[0]["token"]}), "nuscenes.samples[1].token"),
        (lambda s: s.__setitem__(2, {**s[2], "stamp_ns": s[0]["stamp_ns"]}), "nuscenes.samples[2].stamp_ns"),
        (lambda s: s.__setitem__(0, {**s[0], "stamp_ns": 1.5e18}), "nuscenes.samples[0].stamp_ns"),
        (lambda s: s.__setitem__(0, {**s[0], "frame": 0}), "nuscenes.samples[0]"),
    ):
        bad = json.loads(json.dumps(samples))
        edit(bad)
        with pytest.raises(InputError) as err:
            BagRig.from_dict({**doc, "nuscenes": {"scene": SCENE, "samples": bad}})
        assert field in str(err.value)


# -- the report, without metrics -------------------------------------------------------------------


class Page(HTMLParser):
    """Table cells per table, the timeline's text labels (y, font-size, text), headings and images."""

    def __init__(self):
        super().__init__()
        self.tables, self.cell, self.texts, self.text, self.h3, self.imgs, self.heading = (
            [],
            None,
            [],
            None,
            [],
            [],
            None,
        )

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "table":
            self.tables.append([])
        elif tag == "tr":
            self.tables[-1].append([])
        elif tag in ("td", "th"):
            self.cell = ""
        elif tag == "text":
            self.text = [float(a.get("y", 0)), float(a["font-size"]), ""]
        elif tag == "h3":
            self.heading = ""
        elif tag == "img":
            self.imgs.append(a["src"])

    def handle_endtag(self, tag):
        if tag in ("td", "th") and self.cell is not None:
            self.tables[-1][-1].append(self.cell.strip())
            self.cell = None
        elif tag == "text" and self.text is not None:
            self.texts.append(tuple(self.text))
            self.text = None
        elif tag == "h3" and self.heading is not None:
            self.h3.append(self.heading)
            self.heading = None

    def handle_data(self, data):
        for name in ("cell", "heading"):
            if getattr(self, name) is not None:
                setattr(self, name, getattr(self, name) + data)
        if self.text is not None:
            self.text[2] += data


def parse(path: Path) -> Page:
    page = Page()
    page.feed(path.read_text())
    return page


def drawn(line: dict) -> list[int]:
    """The indices of the boxes a report draws: a track id, cls_score >= 0.2, the ego distance within the class range."""
    m = np.asarray(line["lidar2ego"])
    out = []
    for i, (box, tid, cls, label) in enumerate(zip(line["boxes"], line["track_ids"], line["cls_scores"], line["labels"])):  # fmt: skip
        ego = m[:3, :3] @ np.asarray(box[:3]) + m[:3, 3]
        if tid >= 0 and cls >= 0.2 and np.hypot(ego[0], ego[1]) < CLASS_RANGE[CLASS_NAMES[label]]:
            out.append(i)
    return out


def test_the_report_of_a_bag_run_has_its_settings_timeline_and_drawn_frames(readme, tmp_path, capsys):
    out, report = readme["out"], tmp_path / "report"
    rc, stdout, err = call(report_app.main, capsys, out, "--out", report, "--quiet")
    assert rc == 0, err
    assert "1 bags" in stdout
    index = parse(report / "index.html")
    settings = dict(row for row in index.tables[0] if len(row) == 2)
    assert settings["bag rig"] == str(readme["rig"].resolve()) and settings["tracking"] == "paper"
    assert settings["bags"] == "1 finished" and "tiny, 128x352, 6 cameras" in settings["preset / input size"]
    lines = [json.loads(x) for x in (out / "tracks.jsonl").read_text().splitlines()]
    kept = [drawn(line) for line in lines]
    (bags,) = [t for t in index.tables if t[0][0] == "bag"]
    row = dict(zip(bags[0], bags[1]))
    assert row["bag"] == "scene" and row["frames"] == str(FRAMES)
    assert row["boxes"] == str(sum(len(x["track_ids"]) for x in lines)) and row["drawn"] == str(sum(map(len, kept)))
    assert row["nuScenes submission"] == f"{FRAMES} of {FRAMES} keyframes of {SCENE}"
    assert "No metrics" in (report / "index.html").read_text()

    page = parse(report / "bags" / "scene.html")
    ids = sorted({line["track_ids"][i] for line, k in zip(lines, kept) for i in k})
    labels = [(y, size, int(text)) for y, size, text in page.texts if text.strip().isdigit()]
    rows = sorted((y, t) for y, _, t in labels if y > min(y for y, _, _ in labels))  # below the frame numbers
    assert [t for _, t in rows] == ids and len(ids) > 3  # one row per drawn id, sorted numerically
    assert min(size for _, size, _ in page.texts) >= 12
    busiest = sorted(range(FRAMES), key=lambda i: (-len(kept[i]), i))  # the most boxes first, earliest on ties
    picks = list(dict.fromkeys([busiest[0], 0, FRAMES - 1, *busiest[1:]]))[:3]  # then the first, the last, the next
    headings = [h for h in page.h3 if h.startswith("Frame ")]
    assert [int(h.split()[1]) for h in headings] == sorted(picks)
    for h in headings:
        assert h.endswith(f": {len(kept[int(h.split()[1])])} boxes drawn")
    assert len(page.imgs) == len(headings)
    for src in page.imgs:
        img = cv2.imread(str(report / "bags" / src))
        assert img is not None and img.shape[1] > 900 and img.std() > 20, src


def test_files_of_the_wrong_kind_are_named_with_what_to_pass(readme, tmp_path, capsys):
    out, syn = readme["out"], readme["syn"]
    base = ["--data", syn, "--split", "val", "--out", tmp_path / "m", "--quiet"]
    rc, _, err = call(eval_app.main, capsys, *base, "--results", out / "tracks.jsonl")
    assert rc == 2 and "track file" in err and "pass results_nusc.json from the same folder" in err
    assert "Extra data" not in err and len(err.strip().splitlines()) == 1
    rc, _, err = call(eval_app.main, capsys, *base, "--results", out)
    assert rc == 2 and f"{out} is a folder" in err and f"pass {out / 'results_nusc.json'}" in err
    rc, _, err = call(eval_app.main, capsys, *base, "--results", out / "tracking_nusc.json")
    assert rc == 2 and "is a tracking submission" in err and "pass it as --tracking" in err
    rc, _, err = call(eval_app.main, capsys, *base, "--results", out / "results_nusc.json", "--tracking", out / "results_nusc.json")  # fmt: skip
    assert rc == 2 and "--tracking:" in err and "is a detection submission" in err
    rc, _, err = call(eval_app.main, capsys, *base, "--results", out / "run.json")
    assert rc == 2 and "'sparse4d-edge/run' file, not a nuScenes submission" in err
    assert not (tmp_path / "m").exists()

    (tmp_path / "metrics").mkdir()
    (tmp_path / "metrics" / "metrics.json").write_text("{}")
    for run_dir, extra, fragment in (
        (tmp_path / "metrics", [], "is a sparse4d-eval --out folder (metrics.json): pass it as --metrics"),
        (syn, [], "is a nuScenes-layout dataset: pass it as --data"),
        (out, ["--metrics", out], "is a sparse4d-run folder (run.json): pass it as RUN_DIR"),
        (out, ["--data", syn], "is a sparse4d-run --bag folder: its frames come from the bags"),
    ):
        rc, _, err = call(report_app.main, capsys, run_dir, "--out", tmp_path / "r", *extra)
        assert rc == 2 and fragment in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "r").exists()


# -- eval and the report with metrics (the devkit venv) ----------------------------------------------


@pytest.fixture(scope="module")
def devkit_python():
    """The nuscenes-devkit venv (conftest marks a test that uses this fixture `network`)."""
    from runtime.apps.devkit import DevkitUnavailable
    from runtime.apps.devkit import devkit_python as cached

    try:
        return cached()
    except DevkitUnavailable as exc:
        pytest.skip(f"nuscenes-devkit venv unavailable: {exc}")


def test_eval_scores_the_bag_run_as_the_dataset_run_and_the_report_shows_it(readme, tmp_path, capsys, devkit_python):
    metrics = {}
    for name in ("out", "ref"):
        folder = readme[name]
        argv = ["--data", readme["syn"], "--split", "val", "--results", folder / "results_nusc.json"]
        argv += ["--tracking", folder / "tracking_nusc.json", "--out", tmp_path / name, "--quiet", "--no-plots"]
        rc, stdout, err = call(eval_app.main, capsys, *argv)
        assert rc == 0, err
        metrics[name] = json.loads((tmp_path / name / "metrics.json").read_text())
        ids = metrics[name]["tracking"]["IDS"]
        assert re.search(rf"\bIDS {int(ids)}$", stdout, re.M), stdout  # a count, printed as one
        assert re.search(r"\bFP \d+\b", stdout) and not re.search(r"\b(IDS|FP|FN|TP|MT|ML|FRAG) \d+\.\d", stdout)
    got, want = metrics["out"], metrics["ref"]
    assert got["samples"] == FRAMES and got["scenes"] == [SCENE]
    for part, key in (("detection", "mAP"), ("detection", "NDS"), ("tracking", "AMOTA"), ("tracking", "IDS")):
        assert got[part][key] == pytest.approx(want[part][key], abs=1e-9), key
    assert got["detection"]["mAP"] > 0

    report = tmp_path / "report"
    rc, _, err = call(report_app.main, capsys, readme["out"], "--metrics", tmp_path / "out", "--out", report, "--quiet")
    assert rc == 0, err
    text = (report / "index.html").read_text()
    shown = dict(re.findall(r'data-key="([^"]+)">([^<]+)<', text))
    assert float(shown["detection/mAP"]) == pytest.approx(got["detection"]["mAP"], abs=5e-5)
    assert shown["tracking/IDS"] == str(int(got["tracking"]["IDS"]))
    # these are this run's metrics: the one warning is the settings' note that the default knows only the synthetic street
    warnings = re.findall(r'<p class="warn">([^<]*)</p>', text)
    assert "IDS (devkit)" in text and all("synthetic street only" in w for w in warnings), warnings
