"""Backend "auto" tuned on this machine (runtime.tune, sparse4d-tune): the agreement measure, the candidates
of each CPU class, the labelled records, and the cache (cold, warm, corrupt, foreign) behind Engine(mode=AUTO).

The tuning tests run onnxruntime's candidates only (OpenVINO is hidden from runtime.tune), so they pass on
any CPU; the CPU's model and class are faked per test, which gives each its own cold cache."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from runtime import tune as tune_mod
from runtime.backends import AUTO, Mode
from runtime.cpuinfo import ISA_CLASSES
from runtime.default_model import default_model_dir


def _result(xy, labels, scores):
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    boxes = np.zeros((len(xy), 10), np.float32)
    boxes[:, :2] = xy
    return SimpleNamespace(boxes=boxes, labels=np.asarray(labels, np.int64), scores=np.asarray(scores, np.float32))


# ------------------------------------------------------------------------------------------------ agreement


def test_agreement_is_one_for_the_same_detections_and_none_without_confident_ones():
    ref = [_result([[5, 0], [10, 2], [30, 1]], [0, 0, 8], [0.9, 0.6, 0.1])]
    assert tune_mod.agreement(ref, ref) == 1.0
    # the candidate's extra low-score boxes come after every confident match: still 1.0
    more = [_result([[5, 0], [10, 2], [30, 1], [40, 0]], [0, 0, 8, 0], [0.9, 0.6, 0.1, 0.05])]
    assert tune_mod.agreement(ref, more) == 1.0
    assert tune_mod.agreement([_result([[5, 0]], [0], [0.2])], [_result([[5, 0]], [0], [0.9])]) is None
    with pytest.raises(ValueError, match="expected 1 frames"):
        tune_mod.agreement(ref, ref + ref)


def test_agreement_counts_missed_displaced_and_relabelled_boxes():
    ref = [_result([[5, 0], [10, 2]], [0, 0], [0.9, 0.8]), _result([[7, 1], [20, 3]], [0, 0], [0.7, 0.6])]
    # half the confident boxes found, each exactly: precision 1 up to recall 0.5, then nothing. nuScenes' AP
    # keeps recall points 0.11..1.00 (90 of them), 40 of them at precision 1: (40 * 0.9 / 90) / 0.9 = 4/9
    half = [_result([[5, 0]], [0], [0.9]), _result([[7, 1]], [0], [0.7])]
    assert tune_mod.agreement(ref, half) == pytest.approx(4 / 9)
    # every box 1.5 m off: matched within 2 and 4 m, missed within 0.5 and 1 m -> (0 + 0 + 1 + 1) / 4
    moved = [_result(np.asarray(r.boxes[:, :2]) + [1.5, 0], r.labels, r.scores) for r in ref]
    assert tune_mod.agreement(ref, moved) == pytest.approx(0.5)
    # the right places under another class agree on nothing
    other = [_result(r.boxes[:, :2], np.ones_like(r.labels), r.scores) for r in ref]
    assert tune_mod.agreement(ref, other) == 0.0


# ------------------------------------------------------------------------------------------------ candidates

BF16_CLASSES = ("AMX", "AVX-512+BF16/VNNI")


def _manifest(int8: bool, measured: dict | None = None) -> dict:
    encoder: dict = {"mode": "int8" if int8 else "fp32"}
    if measured:
        encoder["measured"] = measured
    return {"graphs": {"encoder": {"uses_custom_op": False}}, "precision": {"encoder": encoder}}


@pytest.mark.parametrize("cpu_class", ISA_CLASSES)
@pytest.mark.parametrize("have_ov", [True, False])
def test_each_cpu_class_gets_the_candidates_it_runs(monkeypatch, cpu_class, have_ov):
    bf16 = cpu_class in BF16_CLASSES
    monkeypatch.setattr(tune_mod, "openvino_available", lambda: have_ov)
    monkeypatch.setattr(tune_mod, "bf16_cpu", lambda: bf16)
    encoders, heads, skipped = tune_mod.candidates(_manifest(int8=True), cpu_class)
    want = (
        ["ort-fp32", "ort-int8"]
        + (["ov-fp32", "ov-int8"] if have_ov else [])
        + (["ov-bf16"] if have_ov and bf16 else [])
    )
    assert sorted(encoders) == sorted(want)
    assert heads == (["fp32", "bf16"] if have_ov and bf16 else ["fp32"])
    if not have_ov:
        assert "openvino is not installed" in skipped["ov-fp32"]
    elif not bf16:
        assert cpu_class in skipped["ov-bf16"] and "bf16 heads" in skipped
    # an fp32-only folder: int8 is never a candidate, and without OpenVINO nothing reduced is left
    encoders, heads, skipped = tune_mod.candidates(_manifest(int8=False), cpu_class)
    assert "ort-int8" not in encoders and "sparse4d-export --precision int8" in skipped["ort-int8"]


def test_a_labelled_record_of_the_same_mode_decides_this_class_first():
    def rec(cls, loss, heads="fp32"):
        return {"backend": "openvino", "precision": "bf16", "heads": heads, "isa_class": cls, "map_loss": loss,
                "amota_loss": 0.0}  # fmt: skip

    m = _manifest(False, {"ov-bf16@AMX": rec("AMX", 0.5), "ov-bf16@AVX-512+BF16/VNNI": rec("AVX-512+BF16/VNNI", 0.001)})
    assert tune_mod.labelled_record(m, Mode("openvino", "bf16", "fp32"), "AVX-512+BF16/VNNI")["map_loss"] == 0.001
    assert tune_mod.labelled_record(m, Mode("openvino", "bf16", "fp32"), "AMX")["map_loss"] == 0.5
    assert tune_mod.labelled_record(m, Mode("openvino", "bf16", "fp32"), "AVX2")["map_loss"] in (0.5, 0.001)
    assert tune_mod.labelled_record(m, Mode("openvino", "bf16", "bf16"), "AMX") is None  # another mode
    int8 = {"graphs": {}, "precision": {"encoder": {"mode": "int8", "metrics": {"map_loss": 0.002, "amota_loss": 0.0}}}}
    assert tune_mod.labelled_record(int8, Mode("onnxruntime", "int8", "fp32"), "AVX2")["map_loss"] == 0.002
    assert tune_mod.labelled_record(int8, Mode("onnxruntime", "int8", "bf16"), "AVX2") is None


# --------------------------------------------------------------------------------------------- tuning, cache


@pytest.fixture(scope="module")
def int8_default(tmp_path_factory) -> Path:
    """The shipped default and its int8 twin (export.precision, calibrated on synthetic frames)."""
    pytest.importorskip("onnx", reason="the int8 twin is quantized by onnxruntime.quantization, which needs onnx")
    if default_model_dir() is None:
        pytest.skip("this install ships no default model")
    from benchmarks.precision import int8_folder

    root = tmp_path_factory.mktemp("tune_models")
    return int8_folder(root / "default", None, 4, progress=lambda _m: None, source=default_model_dir())


@pytest.fixture
def fake_cpu(monkeypatch, tmp_path):
    """A fake CPU of a given class (onnxruntime candidates only) with its own empty cache: set(cls)."""
    monkeypatch.setenv(tune_mod.TUNE_CACHE_ENV, str(tmp_path / "cache"))
    monkeypatch.setattr(tune_mod, "openvino_available", lambda: False)
    monkeypatch.delenv(tune_mod.TUNE_ENV, raising=False)

    def use(cpu_class: str) -> dict:
        cpu = {"model": f"Fake {cpu_class} CPU", "isa_class": cpu_class}
        monkeypatch.setattr(tune_mod, "cpu_info", lambda: cpu)
        return cpu

    return use


def _expected_choice(t) -> str:
    """What the rules give for a Tuning's own timings: ort-int8 where it is MIN_SPEEDUP faster (its agreement
    with fp32 on the default's val scene is 0.999), else fp32."""
    int8_ms = t.encoder_ms["ort-int8"] * t.encoder_runs + t.heads_ms["fp32"]["head_temporal"]
    return "ort-int8" if int8_ms * tune_mod.MIN_SPEEDUP <= t.frame_ms["fp32"] else "ort-fp32"


@pytest.mark.parametrize("cpu_class", ["AMX", "AVX-512+BF16/VNNI", "AVX2"])
def test_auto_tunes_on_first_use_then_reads_the_cache(int8_default, fake_cpu, monkeypatch, capsys, cpu_class):
    from runtime import Engine

    fake_cpu(cpu_class)
    engine = Engine(int8_default, threads=1, mode=AUTO)  # cold cache: tunes
    t = engine.tuning
    assert "backend auto: tuning" in capsys.readouterr().err
    assert t.key["isa_class"] == cpu_class and t.key["cpu_model"] == f"Fake {cpu_class} CPU" and t.key["threads"] == 1
    assert set(t.encoder_ms) == {"ort-fp32", "ort-int8"} and set(t.heads_ms) == {"fp32"}
    assert t.choice == _expected_choice(t)
    if t.choice == "ort-int8":
        assert t.checks[-1]["by"] == "agreement" and t.checks[-1]["agreement"] >= tune_mod.AGREEMENT_BOUND
    want = {"ort-int8": "int8", "ort-fp32": "fp32"}[t.choice]
    assert engine.precisions["encoder"] == want and engine.backends["encoder"] == "onnxruntime"
    assert "auto: tuned" in engine.describe() and cpu_class in engine.describe()
    path = tune_mod.cache_file(t.key)
    assert path.is_file() and json.loads(path.read_text())["choice"] == t.choice

    # warm: the cached result decides, nothing is timed
    def no_tuning(*a, **k):
        raise AssertionError("tuned again with a warm cache")

    monkeypatch.setattr(tune_mod, "tune", no_tuning)
    again = Engine(int8_default, threads=1, mode=AUTO)
    assert again.tuning == t and again.precisions == engine.precisions
    assert "tuning" not in capsys.readouterr().err


@pytest.mark.parametrize(
    "damage",
    ["{not json", "[]", '{"format": "sparse4d-edge/tuning", "version": 1}', "foreign-model", "foreign-mode"],
)
def test_a_corrupt_or_foreign_cache_is_ignored_with_one_warning_and_rewritten(int8_default, fake_cpu, damage):
    from runtime import Engine

    fake_cpu("AVX2")
    first = Engine(int8_default, threads=1, mode=AUTO).tuning
    path = tune_mod.cache_file(first.key)
    doc = json.loads(path.read_text())
    if damage == "foreign-model":
        doc["key"]["model_sha256"] = "0" * 64
        text = json.dumps(doc)
    elif damage == "foreign-mode":
        doc["mode"] = ["tensorrt", "fp8", "fp32"]
        text = json.dumps(doc)
    else:
        text = damage
    path.write_text(text)
    with pytest.warns(RuntimeWarning, match="ignoring the tuning cache") as caught:
        engine = Engine(int8_default, threads=1, mode=AUTO)
    assert len([w for w in caught if "tuning cache" in str(w.message)]) == 1
    assert engine.tuning is not None and engine.tuning.key == first.key
    assert tune_mod.Tuning.from_dict(json.loads(path.read_text())).key == first.key  # rewritten, valid
    if damage == "foreign-model":
        assert "another model_sha256" in str(caught[0].message)


def test_auto_without_tuning_follows_the_manifest(int8_default, fake_cpu, monkeypatch):
    from runtime import Engine

    fake_cpu("AVX2")
    engine = Engine(int8_default, threads=1, mode=AUTO, tune=False)
    assert engine.tuning is None and "tuned" not in engine.describe()
    monkeypatch.setenv(tune_mod.TUNE_ENV, "0")
    assert Engine(int8_default, threads=1, mode=AUTO).tuning is None
    assert not Path(tune_mod.cache_root()).exists()


def test_nothing_to_tune_leaves_auto_to_the_manifest_and_the_cache_untouched(fake_cpu):
    from runtime import Engine

    if default_model_dir() is None:
        pytest.skip("this install ships no default model")
    fake_cpu("AVX2")  # an fp32 folder, OpenVINO hidden: no bf16 or int8 candidate
    assert Engine(default_model_dir(), threads=1, mode=AUTO).tuning is None
    with pytest.raises(tune_mod.TuneError, match="no bf16 or int8 mode runs on this machine"):
        tune_mod.tune(default_model_dir(), [], None)
    assert not Path(tune_mod.cache_root()).exists()


# ------------------------------------------------------------------------------------------------ the CLI


def test_sparse4d_tune_tunes_and_caches(int8_default, fake_cpu, capsys):
    from runtime.apps import tune as cli

    fake_cpu("AVX2")
    assert cli.main(["--model", str(int8_default), "--threads", "1", "--num-frames", "3", "--repeats", "2"]) == 0
    out = capsys.readouterr().out
    assert "encoder: ort-fp32" in out and "auto runs ort-" in out and "cached in" in out
    files = list(Path(tune_mod.cache_root()).glob("*.json"))
    assert len(files) == 1 and json.loads(files[0].read_text())["frames"].startswith("3 frames")


def test_sparse4d_tune_refuses_bad_input_in_one_line_and_leaves_the_cache(int8_default, fake_cpu, tmp_path, capsys):
    from runtime.apps import tune as cli

    fake_cpu("AVX2")
    cases = []
    empty = tmp_path / "not_a_model"
    empty.mkdir()
    cases.append((["--model", str(empty)], "has no manifest.json"))
    frames = tmp_path / "frames"
    frames.mkdir()
    (frames / "frames.json").write_text(json.dumps({"frames": []}))
    rig = tmp_path / "rig.json"
    from runtime.sim.dataset import synth_rig

    synth_rig().with_input_size((128, 352)).to_json(rig)
    cases.append((["--model", str(int8_default), "--frames", str(frames), "--rig", str(rig)], "frames"))
    cases.append((["--model", str(int8_default), "--frames", str(frames)], "--rig"))
    if default_model_dir() is not None:  # fp32 only and OpenVINO hidden: nothing to tune
        cases.append((["--model", "default"], "no bf16 or int8 mode runs on this machine"))
    for argv, words in cases:
        assert cli.main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert err[-1].startswith("sparse4d-tune: error:") and words in err[-1], (argv, err)
        assert "Traceback" not in "\n".join(err)
    assert not Path(tune_mod.cache_root()).exists()


def test_a_copied_model_keeps_its_tuning_and_another_thread_count_tunes_anew(int8_default, fake_cpu, tmp_path):
    from runtime import Engine

    fake_cpu("AVX2")
    first = Engine(int8_default, threads=1, mode=AUTO).tuning
    copy = tmp_path / "copy"
    shutil.copytree(int8_default, copy)
    assert Engine(copy, threads=1, mode=AUTO).tuning.measured_at == first.measured_at  # same manifest hash
    other = Engine(copy, threads=2, mode=AUTO).tuning
    assert other.key["threads"] == 2 and tune_mod.cache_file(other.key) != tune_mod.cache_file(first.key)


def test_sparse4d_tune_on_a_dataset_scene_judges_on_its_frames(int8_default, fake_cpu, tmp_path, capsys):
    """--dataset: the keyframes of a nuScenes-layout scene (each carries its own lidar2img) are the frames."""
    from runtime.apps import tune as cli
    from runtime.sim.dataset import write_dataset

    fake_cpu("AVX2")
    data = tmp_path / "data"
    write_dataset(data, scenes=1, frames_per_scene=3, seed=5, val_scenes=0, image_size=(180, 320), progress=False)
    out = tmp_path / "tuning.json"
    argv = [
        "--model",
        str(int8_default),
        "--dataset",
        str(data),
        "--threads",
        "1",
        "--repeats",
        "1",
        "--json",
        str(out),
    ]
    assert cli.main(argv) == 0
    doc = json.loads(out.read_text())
    assert doc["frames"].startswith("3 keyframes of scene synth-0000")
    assert doc["choice"] in ("ort-fp32", "ort-int8") and set(doc["encoder_ms"]) == {"ort-fp32", "ort-int8"}
    assert cli.main(["--model", str(int8_default), "--scene", "synth-0000"]) == 2
    assert "--scene: goes with --dataset" in capsys.readouterr().err


def test_an_unwritable_cache_warns_and_the_engine_still_runs_its_tuning(int8_default, fake_cpu, monkeypatch, tmp_path):
    from runtime import Engine

    fake_cpu("AVX2")
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    monkeypatch.setenv(tune_mod.TUNE_CACHE_ENV, str(blocker / "tuning"))  # its parent is a file: cannot be made
    with pytest.warns(RuntimeWarning, match="could not write the tuning cache"):
        engine = Engine(int8_default, threads=1, mode=AUTO)
    assert engine.tuning is not None and engine.precisions["encoder"] in ("fp32", "int8")
