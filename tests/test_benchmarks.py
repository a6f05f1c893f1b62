"""The benchmarks (benchmarks/fps.py, benchmarks/dfa.py) run in-process at a tiny config.

What is pinned: every field of the JSON is there with a sane value (positive latencies,
finite ratios, versions), the timing proxies do not change what a Session computes, the
export cache is reused, and bad options fail before any work. Nothing here asserts a
timing: the machines are shared and noisy.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

pytest.importorskip("torch", reason="the benchmarks need the export extra (torch)")
from runtime import _custom_ops  # noqa: E402

try:
    _custom_ops.custom_op_library()
except FileNotFoundError as exc:  # a source checkout without `pip install .`
    pytest.skip(f"custom-op library not built: {exc}", allow_module_level=True)

from benchmarks import dfa, fps  # noqa: E402

SIZE = "64x192"
FRAMES, WARMUP, RESET_EVERY = 3, 1, 2  # timed frames 0 and 2 are first frames, 1 is temporal
TIMED_STAGES = (
    "preprocess",
    "encoder",
    "head_first",
    "head_temporal",
    "host",
    "glue",
    "frame",
    "frame_first",
    "frame_temporal",
)
STAT_KEYS = ("median_ms", "p90_ms", "mean_ms", "min_ms", "max_ms", "n", "samples_ms")


def positive(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


@pytest.fixture(scope="module")
def bench_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("bench")


@pytest.fixture(scope="module")
def fps_cache(model_cache, small_model_dir):
    """sparse4d-fps's --cache-dir: the session's export cache, which already holds the custom-op
    model (small_model_dir), so the benchmark exports only the GridSample one (so: slow)."""
    return model_cache


@pytest.fixture(scope="module")
def fps_run(bench_dir, fps_cache):
    """One sparse4d-fps run of all three contenders (plus a small --dfa), its JSON and plot."""
    out, png = bench_dir / "fps.json", bench_dir / "fps.png"
    rc = fps.main(
        [
            "--image-size",
            SIZE,
            "--frames",
            str(FRAMES),
            "--warmup",
            str(WARMUP),
            "--reset-every",
            str(RESET_EVERY),
            "--threads",
            "2",
            "--cache-dir",
            str(fps_cache),
            "--json",
            str(out),
            "--plot",
            str(png),
            "--dfa",
            "--dfa-anchors",
            "40",
            "--dfa-iters",
            "2",
            "--dfa-warmup",
            "1",
            "--dfa-contenders",
            "ort-kernel,torch-op",
        ]
    )
    assert rc == 0
    return json.loads(out.read_text()), png


@pytest.fixture(scope="module")
def dfa_run(bench_dir):
    out = bench_dir / "dfa.json"
    assert dfa.main(["--anchors", "50", "--iters", "3", "--warmup", "1", "--threads", "2", "--json", str(out)]) == 0
    return json.loads(out.read_text())


# ------------------------------------------------------------------------------- fps


def test_fps_json_has_every_stage_of_every_contender_with_positive_latencies(fps_run):
    res, _ = fps_run
    assert res["config"]["contenders"] == list(fps.CONTENDERS)
    for name in fps.CONTENDERS:
        stages = res["contenders"][name]["stages"]
        assert set(TIMED_STAGES) <= set(stages)
        for stage in TIMED_STAGES:
            assert set(STAT_KEYS) <= set(stages[stage]), (name, stage)
            assert positive(stages[stage]["median_ms"]) and positive(stages[stage]["p90_ms"]), (name, stage)
            assert stages[stage]["p90_ms"] >= stages[stage]["median_ms"] - 1e-9
        assert stages["frame"]["n"] == FRAMES
        assert stages["head_first"]["n"] == 2 and stages["head_temporal"]["n"] == 1
        assert positive(res["contenders"][name]["fps"]) and positive(res["contenders"][name]["fps_all_frames"])
        assert 0 < res["contenders"][name]["host_share"] < 1


def test_fps_stage_times_never_exceed_the_frame_they_belong_to(fps_run):
    res, _ = fps_run
    for name in fps.CONTENDERS:
        records = res["contenders"][name]["per_frame"]
        assert len(records) == FRAMES
        for i, r in enumerate(records):
            assert ("head_first" in r) == (i % RESET_EVERY == 0)
            parts = sum(r[k] for k in ("preprocess", "encoder", "head_first", "head_temporal", "host") if k in r)
            assert parts <= r["frame"] + 1e-6
            assert r["glue"] == pytest.approx(r["frame"] - parts, abs=1e-3)
            assert r["detections"] >= 0


def test_fps_json_has_finite_speedups_of_ort_custom_over_both_others(fps_run):
    res, _ = fps_run
    assert set(res["speedups"]) == {"ort-custom_vs_torch", "ort-custom_vs_ort-gridsample"}
    for pair in res["speedups"].values():
        for stage in TIMED_STAGES:
            assert positive(pair[stage]["paired_median"]) and positive(pair[stage]["ratio_of_medians"]), stage


def test_fps_json_has_memory_readings_per_contender_and_the_peak(fps_run):
    res, _ = fps_run
    for name in fps.CONTENDERS:
        mem = res["contenders"][name]["memory"]
        for key in ("rss_before_mb", "rss_after_load_mb", "rss_after_warmup_mb", "maxrss_after_warmup_mb"):
            assert positive(mem[key]), key
        for key in ("load_delta_mb", "warmup_delta_mb", "rss_delta_mb", "maxrss_delta_mb"):
            assert math.isfinite(mem[key]), key
        assert mem["maxrss_delta_mb"] >= 0
    assert res["peak_rss_mb"] >= max(res["contenders"][n]["memory"]["rss_after_warmup_mb"] for n in fps.CONTENDERS)


def test_fps_json_records_cpu_threads_versions_and_config(fps_run):
    res, _ = fps_run
    env = res["environment"]
    assert env["cpu_model"] and env["threads"] == 2 and env["python"]
    for lib in ("torch", "onnxruntime", "numpy", "opencv"):
        assert env["versions"][lib], lib
    cfg = res["config"]
    assert cfg["image_size"] == [64, 192] and cfg["num_cams"] == 6 and cfg["source_image_size"] == [900, 1600]
    assert cfg["frames"] == FRAMES and cfg["warmup"] == WARMUP and cfg["threads"] == 2
    assert cfg["model"]["deformable_impl"] == "custom" and cfg["model"]["strict_border"] is True
    assert cfg["frames_source"] in ("runtime.sim.world", "random-noise")
    assert res["contention"]["wall_s"] > 0 and res["contention"]["self_cpus"] > 0


def test_fps_prints_each_target_with_a_verdict(fps_run, capsys):
    res, _ = fps_run
    assert [t["threshold"] for t in res["targets"]] == [3.0, 1.5, 5.0]
    for t in res["targets"]:
        assert t["verdict"] in ("PASS", "MISS") and math.isfinite(t["value"])
    text = fps.report(res)
    assert text.count("[PASS]") + text.count("[MISS]") == 3
    assert "ort-custom speedup vs torch" in text and "ort-custom speedup vs ort-gridsample" in text


def test_fps_plot_is_a_png_of_the_breakdown(fps_run):
    import cv2

    _, png = fps_run
    img = cv2.imread(str(png))
    assert img is not None and img.shape[2] == 3 and img.shape[1] == 1400
    assert (img < 250).any()  # something was drawn on the white canvas


def test_fps_with_dfa_embeds_the_micro_benchmark(fps_run):
    res, _ = fps_run
    assert set(res["dfa"]["contenders"]) == {"ort-kernel", "torch-op"}
    assert res["dfa"]["config"]["anchors"] == 40 and res["dfa"]["environment"]["threads"] == 2


def test_fps_second_run_reuses_the_cached_exports(fps_run, bench_dir, fps_cache):
    out = bench_dir / "fps_again.json"
    rc = fps.main(
        [
            "--image-size",
            SIZE,
            "--frames",
            "1",
            "--warmup",
            "0",
            "--threads",
            "2",
            "--contenders",
            "ort-custom,ort-gridsample",
            "--cache-dir",
            str(fps_cache),
            "--json",
            str(out),
        ]
    )
    assert rc == 0
    res = json.loads(out.read_text())
    assert res["exports"]["custom"]["cached"] is True and res["exports"]["gridsample"]["cached"] is True
    assert res["targets"][0]["verdict"] == "n/a"  # no torch contender: no ratio against it


def test_fps_reused_the_custom_export_and_made_the_gridsample_one(fps_run, small_model_dir):
    res, _ = fps_run
    assert res["exports"]["custom"] == {"dir": str(small_model_dir), "cached": True, "key": small_model_dir.name}
    assert res["exports"]["gridsample"]["cached"] is False and res["exports"]["gridsample"]["export_process_s"] > 0


def test_frame_stages_are_the_session_timings_plus_glue(small_model_dir):
    from runtime import Session
    from runtime.engine import Engine
    from runtime.rig import nuscenes_default_rig

    rig = nuscenes_default_rig(input_size=(64, 192))
    frames, _ = fps.make_frames(rig, 2, seed=1, progress=lambda m: None)
    session = Session(Engine(small_model_dir, threads=1), rig=rig)
    for k, frame in enumerate(frames):
        result = session.step(frame)
        head = "head_first" if k == 0 else "head_temporal"
        assert set(result.timings) == {"preprocess", "encoder", head, "host", "step"}
        stages = fps.frame_stages(result)
        assert stages["frame"] == result.timings["step"]
        assert all(stages[s] == result.timings[s] for s in ("preprocess", "encoder", head, "host"))
        assert stages["glue"] == pytest.approx(
            stages["frame"] - sum(result.timings[s] for s in ("preprocess", "encoder", head, "host"))
        )
        assert all(v > 0 for v in stages.values())


def test_frames_fall_back_to_noise_at_the_source_size_without_the_synthetic_module(monkeypatch):
    import sys

    from runtime.rig import nuscenes_default_rig

    monkeypatch.setitem(sys.modules, "runtime.sim.world", None)  # the import now fails
    frames, source = fps.make_frames(nuscenes_default_rig(input_size=(64, 192)), 2, seed=0, progress=lambda m: None)
    assert source == "random-noise" and len(frames) == 2
    assert all(im.shape == (900, 1600, 3) and im.dtype == np.uint8 for im in frames[0].images)
    assert frames[1].timestamp - frames[0].timestamp == pytest.approx(0.5)


def test_fps_rejects_bad_options_before_any_work(tmp_path, capsys):
    assert fps.main(["--frames", "0", "--cache-dir", str(tmp_path / "c")]) == 2
    assert "--frames: expected >= 1, got 0" in capsys.readouterr().err
    assert not (tmp_path / "c").exists()
    with pytest.raises(SystemExit):
        fps.main(["--contenders", "torch,tensorrt"])


# ------------------------------------------------------------------------------- dfa


def test_dfa_json_has_every_contender_with_positive_latencies_and_small_differences(dfa_run):
    res = dfa_run
    assert sorted([*res["contenders"], *res["skipped"]]) == sorted(dfa.CONTENDERS)
    assert set(res["skipped"]) <= set(dfa.KERNEL_ISA)  # only a variant this CPU lacks may be missing
    for name, r in res["contenders"].items():
        assert set(STAT_KEYS) <= set(r)
        assert positive(r["median_ms"]) and positive(r["p90_ms"]) and r["n"] == 3, name
        assert math.isfinite(r["max_abs_diff_vs_kernel"]), name
    assert res["contenders"]["ort-kernel"]["max_abs_diff_vs_kernel"] == 0.0
    for name in set(dfa.KERNEL_ISA) & set(res["contenders"]):  # every instruction set: bitwise the same
        assert res["contenders"][name]["max_abs_diff_vs_kernel"] == 0.0, name
    # Same semantics as the kernel: agreement to float rounding.
    assert res["contenders"]["torch-op"]["max_abs_diff_vs_kernel"] < 1e-4
    assert res["contenders"]["ort-gridsample"]["max_abs_diff_vs_kernel"] < 1e-4
    assert res["contenders"]["torch-official"]["max_abs_diff_vs_kernel_strict_border"] < 1e-4


def test_dfa_json_has_finite_speedups_and_two_targets(dfa_run):
    res = dfa_run
    assert set(res["speedup_of_kernel"]) == {"torch-official", "torch-op", "ort-gridsample"} | (
        set(dfa.KERNEL_ISA) & set(res["contenders"])
    )
    for r in res["speedup_of_kernel"].values():
        assert positive(r["paired_median"]) and positive(r["ratio_of_medians"]) and r["n"] == 3
    assert [t["threshold"] for t in res["targets"]] == [20.0, 30.0]
    assert all(t["verdict"] in ("PASS", "MISS") for t in res["targets"])


def test_dfa_json_has_realistic_locations_and_the_kernel_traffic(dfa_run):
    res = dfa_run
    c = res["config"]
    assert (c["anchors"], c["points"], c["cams"], c["levels"], c["channels"], c["groups"]) == (50, 13, 6, 4, 256, 8)
    assert c["feature_shapes"] == [[64, 176], [32, 88], [16, 44], [8, 22]]
    assert c["ort_spinning"] is False and res["contention"]["wall_s"] > 0
    assert 0.02 < res["inside_share"] < 0.9  # the rig sees some, never all, key points
    b = res["bandwidth"]
    valid = round(res["inside_share"] * 50 * 13 * 6)
    assert b["valid_samples"] == valid
    assert b["feature_bytes"] == valid * 4 * 4 * 256 * 4
    assert b["total_bytes"] == b["feature_bytes"] + b["weight_bytes"] + b["location_bytes"] + b["output_bytes"]
    assert (
        0 < b["unique_feature_rows"] <= valid * 4 * 4 and b["unique_feature_bytes"] == b["unique_feature_rows"] * 1024
    )
    assert positive(b["implied_gbps"]) and positive(b["memcpy"]["traffic_gbps"]) and positive(b["memcpy"]["copy_gbps"])
    env = res["environment"]
    assert env["cpu_model"] and env["threads"] == 2
    assert all(env["versions"][k] for k in ("torch", "onnxruntime", "numpy", "opencv"))


def test_dfa_official_loop_matches_the_torch_op_inside_the_image():
    import torch

    from export.ops import deformable_aggregation, feature_layout

    rng = np.random.default_rng(3)
    shapes = ((8, 12), (4, 6))
    K, A, P, G, C = 2, 5, 3, 2, 8
    feat = rng.standard_normal((1, K * sum(h * w for h, w in shapes), C), dtype=np.float32)
    loc = rng.uniform(0.05, 0.95, (1, A, P, K, 2)).astype(np.float32)  # inside: no border difference
    w = rng.uniform(0, 1, (1, A, P, K, len(shapes), G)).astype(np.float32)
    spatial, start = feature_layout(K, shapes)
    want = deformable_aggregation(torch.from_numpy(feat), spatial, start, torch.from_numpy(loc), torch.from_numpy(w))
    per_cam = torch.from_numpy(feat).reshape(1, K, -1, C)
    maps, offset = [[] for _ in range(K)], 0
    for h, wd in shapes:
        for cam in range(K):
            maps[cam].append(per_cam[:, cam, offset : offset + h * wd].reshape(1, h, wd, C).permute(0, 3, 1, 2))
        offset += h * wd
    got = dfa.official_torch_aggregation(
        maps, torch.from_numpy(loc), torch.from_numpy(np.ascontiguousarray(w.transpose(0, 1, 3, 4, 2, 5)))
    )
    np.testing.assert_allclose(got.numpy(), want.numpy(), rtol=1e-5, atol=1e-5)


def test_dfa_requires_the_kernel_among_the_contenders():
    with pytest.raises(SystemExit):
        dfa.main(["--contenders", "torch-op,ort-gridsample"])


# ------------------------------------------------------------------------- --model


def test_fps_times_a_model_folder_with_its_own_config_and_the_fps_target(small_model_dir, tmp_path):
    """--model DIR: the folder's config (not --image-size's default) and files are what runs, and
    the >= 5 FPS target of a shipped model is reported."""
    out = tmp_path / "fps_model.json"
    args = ["--model", str(small_model_dir), "--contenders", "ort-custom", "--frames", "2", "--warmup", "1"]
    assert fps.main([*args, "--reset-every", "2", "--threads", "1", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["config"]["model_dir"] == str(small_model_dir)
    assert res["config"]["image_size"] == [64, 192]
    assert res["config"]["contenders"] == ["ort-custom"]
    assert res["exports"]["custom"]["dir"] == str(small_model_dir)
    fps_target = [t for t in res["targets"] if t["name"].startswith("frames per second")]
    assert len(fps_target) == 1 and fps_target[0]["threshold"] == fps.MODEL_FPS_TARGET
    assert fps_target[0]["value"] == pytest.approx(res["contenders"]["ort-custom"]["fps"])


def test_fps_model_rejects_a_folder_without_manifest_a_wrong_size_and_gridsample(small_model_dir, tmp_path, capsys):
    assert fps.main(["--model", str(tmp_path)]) == 2
    assert "--model" in capsys.readouterr().err
    assert fps.main(["--model", str(small_model_dir), "--image-size", "128x352"]) == 2
    assert "the model takes 64x192" in capsys.readouterr().err
    assert fps.main(["--model", str(small_model_dir), "--contenders", "ort-gridsample"]) == 2
    assert "ort-gridsample needs its own export" in capsys.readouterr().err
    assert fps.main(["--model", str(small_model_dir), "--contenders", "ort-custom,ort-fused"]) == 2
    assert "ort-fused needs its own export" in capsys.readouterr().err


def test_fps_ort_fused_contender_exports_the_fused_attention_variant():
    """ort-fused is offered, off the default list, and maps to the custom-op export with fused attention."""
    assert "ort-fused" in fps.ALL_CONTENDERS and "ort-fused" not in fps.CONTENDERS
    assert fps.VARIANTS[fps.EXPORT_OF["ort-fused"]] == ("custom", "fused")
    assert fps.VARIANTS[fps.EXPORT_OF["ort-custom"]] == ("custom", "plain")
    assert fps.parse_contenders("ort-custom,ort-fused") == ("ort-custom", "ort-fused")


def test_fps_model_int8_contender_needs_an_int8_folder_and_writes_nothing_beside_it(small_model_dir, capsys):
    """An int8 contender on an fp32 --model folder is refused, and no twin is written next to the
    user's folder (for `--model default`, that would be inside the installed package)."""
    before = sorted(p.name for p in small_model_dir.parent.iterdir())
    argv = ["--model", str(small_model_dir), "--contenders", "ort-custom,ort-int8", "--frames", "1", "--warmup", "0"]
    assert fps.main(argv) == 2
    assert "ort-int8 needs an int8 export" in capsys.readouterr().err
    assert sorted(p.name for p in small_model_dir.parent.iterdir()) == before


# ---------------------------------------------------------------------------- memory


def test_memory_benchmark_reports_peak_rss_per_model_and_arena(small_model_dir, tmp_path):
    from benchmarks import memory

    out = tmp_path / "memory.json"
    assert memory.main(["--model", str(small_model_dir), "--threads", "1", "--frames", "2", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert [r["memory_arena"] for r in res["results"]] == [True, False]
    for r in res["results"]:
        assert 0 < r["peak_rss_before_mib"] <= r["peak_rss_loaded_mib"] <= r["peak_rss_mib"]
        assert len(r["frame_s"]) == 2 and all(t > 0 for t in r["frame_s"])
        assert "encoder fp32 (onnxruntime)" in r["describe"]


def test_memory_benchmark_bad_input_exits_2_with_one_line(tmp_path, capsys):
    from benchmarks import memory

    assert memory.main([]) == 2
    assert memory.main(["--model", str(tmp_path)]) == 2
    assert memory.main(["--model", str(tmp_path), "--modes", "ort-fp16"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[:2] == [
        "benchmarks.memory: error: --model: give at least one exported model folder",
        f"benchmarks.memory: error: --model: no manifest.json in {tmp_path} (run sparse4d-export first)",
    ]
    assert err[2].startswith("benchmarks.memory: error: --modes: expected names from ['ort-fp32', ") and len(err) == 3


def test_fps_targets_of_the_backend_precision_contenders():
    """Each backend/precision contender is held to the issue's 3x over ort-custom's temporal frame, and
    the ones with bf16 heads to 3x over torch's temporal head."""
    from benchmarks import fps

    modes = {
        "ov-bf16": {"frame_temporal_vs_ort": {"paired_median": 2.0}, "head_temporal_vs_torch": {"paired_median": 2.2}},
        "ov-int8+bf16heads": {
            "frame_temporal_vs_ort": {"paired_median": 3.8},
            "head_temporal_vs_torch": {"paired_median": 2.9},
        },
    }
    names = ["torch", "ort-custom", *modes]
    targets = fps.make_targets(names, {}, {}, modes=modes)[3:]
    assert [(t.name, t.value, t.threshold, t.line().split()[0]) for t in targets] == [
        ("full frame (temporal), ov-bf16 vs ort-custom", 2.0, 3.0, "[MISS]"),
        ("full frame (temporal), ov-int8+bf16heads vs ort-custom", 3.8, 3.0, "[PASS]"),
        ("temporal head, ov-int8+bf16heads vs torch", 2.9, 3.0, "[MISS]"),
    ]
    # --model (not the official R50 config): the frame target is not held, the head one is
    targets = fps.make_targets(names, {}, {}, model_fps=True, modes=modes)[4:]
    assert [t.name for t in targets] == ["temporal head, ov-int8+bf16heads vs torch"]


def test_roofline_counts_conv_and_matmul_flops_of_a_graph(tmp_path):
    """encoder_gflop: 2 x multiply-adds of every Conv and MatMul, from the shapes onnx infers."""
    onnx = pytest.importorskip("onnx", reason="the roofline counts an ONNX graph (onnx: the test extra)")
    from onnx import TensorProto, helper, numpy_helper

    from benchmarks.roofline import encoder_gflop

    w = numpy_helper.from_array(np.zeros((16, 3, 3, 3), np.float32), "w")  # Cout 16, Cin 3, 3x3
    m = numpy_helper.from_array(np.zeros((20, 7), np.float32), "m")
    nodes = [
        helper.make_node("Conv", ["x", "w"], ["c"], pads=[1, 1, 1, 1], strides=[2, 2]),  # [2, 16, 8, 10]
        helper.make_node("Flatten", ["c"], ["f"], axis=2),  # [32, 80]
        helper.make_node("Slice", ["f", "s", "e", "a"], ["g"]),  # [32, 20]
        helper.make_node("MatMul", ["g", "m"], ["y"]),  # [32, 7]
    ]
    consts = [numpy_helper.from_array(np.array(v, np.int64), n) for n, v in (("s", [0]), ("e", [20]), ("a", [1]))]
    graph = helper.make_graph(
        nodes,
        "g",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [2, 3, 16, 20])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)],
        initializer=[w, m, *consts],
    )
    path = tmp_path / "g.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)]), str(path))
    conv = 2 * (2 * 16 * 8 * 10) * (3 * 3 * 3)
    matmul = 2 * (32 * 7) * 20
    assert encoder_gflop(path) * 1e9 == pytest.approx(conv + matmul)


@pytest.mark.slow
def test_train_speed_runs_the_precision_options_side_by_side(tmp_path, capsys):
    pytest.importorskip("torch", reason="training needs the export extra (torch)")
    pytest.importorskip("scipy", reason="training needs the train extra (scipy)")
    from benchmarks import train_speed
    from runtime.sim.dataset import write_dataset

    data = tmp_path / "syn"
    write_dataset(data, scenes=3, frames_per_scene=3, seed=1, val_scenes=1, image_size=(90, 160), progress=False)
    out = tmp_path / "speed.json"
    argv = ["--data", str(data), "--config", "micro", "--iters", "2", "--warmup", "0", "--json", str(out)]
    assert train_speed.main([*argv, "--contenders", "fp32,bf16-encoder,prefetch"]) == 0
    got = json.loads(out.read_text())
    assert set(got["contenders"]) == {"fp32", "bf16-encoder", "prefetch"} and got["environment"]["isa_class"]
    fp32, bf16 = got["contenders"]["fp32"], got["contenders"]["bf16-encoder"]
    assert fp32["vs_fp32"] == 1.0 and fp32["iteration_1_total_rel_diff"] == 0.0
    assert len(bf16["step"]["samples_ms"]) == 2 and 0 < bf16["iteration_1_total_rel_diff"] < 0.02
    assert got["contenders"]["prefetch"]["losses"] == fp32["losses"]  # the same samples, loaded ahead
    assert "ISA class" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        train_speed.main([*argv, "--contenders", "bf16-all"])  # fp32 is the reference: required


def test_models_ab_times_two_folders_interleaved_and_compares_their_outputs(exported_model, tmp_path, capsys):
    from benchmarks import models_ab

    args = ("--config", "micro", "--random-init", "--seed", "0")
    whole, per_camera = exported_model(*args), exported_model(*args, "--encoder-cameras", "1")
    other = exported_model("--config", "micro", "--random-init", "--seed", "1")
    out = tmp_path / "ab.json"
    argv = ["--threads", "1", "--frames", "3", "--warmup", "1", "--json", str(out)]
    assert models_ab.main([str(whole), str(per_camera), *argv]) == 0
    got = json.loads(out.read_text())
    assert got["outputs_bitwise_equal"] is True and got["a_over_b"]["n"] == 3
    assert [s["n"] for s in got["frame"]] == [3, 3] and "ISA class" in capsys.readouterr().out
    assert models_ab.main([str(whole), str(other), *argv]) == 0  # other weights: the outputs differ
    assert json.loads(out.read_text())["outputs_bitwise_equal"] is False
    assert models_ab.main([str(whole), str(tmp_path), *argv]) == 2
    assert "models: no manifest.json in" in capsys.readouterr().err


def test_fps_auto_contender_runs_backend_auto_on_a_model_and_is_held_to_its_target(tmp_path):
    """--contenders ort-custom,auto with --model default: the auto contender is runtime.Engine(mode=AUTO)
    (tuned on first use, where this machine has a bf16 or int8 candidate), reported beside fp32, and held
    to 1.3x fp32's temporal frame."""
    from benchmarks import fps
    from runtime.default_model import default_model_dir

    if default_model_dir() is None:
        pytest.skip("this install ships no default model")
    out = tmp_path / "fps_auto.json"
    args = ["--model", "default", "--contenders", "ort-custom,auto", "--frames", "3", "--warmup", "1"]
    assert fps.main([*args, "--reset-every", "3", "--threads", "1", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["config"]["contenders"] == ["ort-custom", "auto"]
    assert res["contenders"]["auto"]["stages"]["frame_temporal"]["n"] == 2
    target = [t for t in res["targets"] if t["name"].startswith("full frame (temporal), auto vs")]
    assert len(target) == 1 and target[0]["threshold"] == fps.AUTO_VS_FP32_TARGET and target[0]["value"] > 0
