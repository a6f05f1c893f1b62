"""sparse4d-export and runtime.Engine: graphs, manifest, CLI errors, thread-count determinism."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="export tests need the export extra (torch)")

import export
from export.cli import main
from export.onnx_export import GRAPH_INPUTS, GRAPH_OUTPUTS, check_graph, example_inputs
from runtime.engine import Engine


def test_manifest_records_config_io_op_versions_and_checkpoint(small_model_dir):
    m = json.loads((small_model_dir / "manifest.json").read_text())
    assert m["image_size"] == [64, 192] and m["num_cams"] == 6 and m["strides"] == [4, 8, 16, 32]
    assert m["feature_shapes"] == [[16, 48], [8, 24], [4, 12], [2, 6]]
    assert m["num_feature_rows"] == 6 * (16 * 48 + 8 * 24 + 4 * 12 + 2 * 6)
    assert m["class_names"][0] == "car" and len(m["class_names"]) == 10
    assert m["custom_op"] == {"domain": "sparse4d", "op_type": "DeformableAggregation", "version": 1}
    assert set(m["versions"]) == {"torch", "onnx", "onnxruntime"}
    assert m["checkpoint"]["random_init"] is True and m["checkpoint"]["seed"] == 0
    assert m["checkpoint"]["exported_by"] == "tests" and len(m["checkpoint"]["export_code_sha256"]) == 64
    for name in ("encoder", "head_first", "head_temporal"):
        g = m["graphs"][name]
        assert list(g["inputs"]) == list(GRAPH_INPUTS[name]) and list(g["outputs"]) == list(GRAPH_OUTPUTS[name])
    assert m["graphs"]["head_temporal"]["inputs"]["cached_feature"]["shape"] == [1, 600, 256]
    assert m["graphs"]["head_first"]["outputs"]["anchor"]["shape"] == [1, 900, 11]
    assert m["graphs"]["head_first"]["uses_custom_op"] and not m["graphs"]["encoder"]["uses_custom_op"]


@pytest.mark.parametrize("name", ["encoder", "head_first", "head_temporal"])
def test_graphs_pass_the_checker_and_strict_shape_inference(small_model_dir, name):
    inferred = check_graph(small_model_dir / f"{name}.onnx")
    custom = [n for n in inferred.graph.node if n.domain == "sparse4d"]
    assert len(custom) == (0 if name == "encoder" else 6)
    typed = {vi.name: vi for vi in inferred.graph.value_info}
    for node in custom:  # the custom op's output is typed [1, 900, 256]
        dims = [d.dim_value for d in typed[node.output[0]].type.tensor_type.shape.dim]
        assert dims == [1, 900, 256]


def test_engine_outputs_are_bitwise_identical_for_1_and_2_threads(small_model_dir):
    x = example_inputs(export.Sparse4DConfig(image_size=(64, 192)))
    outs = []
    for threads in (1, 2):
        e = Engine(small_model_dir, threads=threads)
        feat = e.encode(x["img"])
        first = e.head_first(feat, x["projection_mat"], x["image_wh"])
        temporal = e.head_temporal(
            feat,
            x["projection_mat"],
            x["image_wh"],
            x["cached_feature"],
            x["cached_anchor"],
            x["mask"],
            x["time_interval"],
        )
        outs.append((feat, first, temporal))
    np.testing.assert_array_equal(outs[0][0], outs[1][0])
    for i in (1, 2):
        for k in outs[0][i]:
            np.testing.assert_array_equal(outs[0][i][k], outs[1][i][k], err_msg=k)


def test_engine_refuses_inputs_of_the_wrong_shape(small_model_dir):
    e = Engine(small_model_dir, threads=1)
    with pytest.raises(
        ValueError, match=r"encoder.img: expected shape \(1, 6, 3, 64, 192\) float32, got \(1, 6, 3, 64, 64\)"
    ):
        e.encode(np.zeros((1, 6, 3, 64, 64), np.float32))


def test_engine_without_manifest_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no manifest.json"):
        Engine(tmp_path)


def test_cli_help_exits_zero(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0 and "--deformable" in capsys.readouterr().out


@pytest.mark.parametrize(
    "args, message",
    [
        (["--checkpoint", "/nonexistent/ckpt.pth"], "--checkpoint: no such file '/nonexistent/ckpt.pth'"),
        (["--random-init", "--image-size", "65x192"], "image_size: H and W must be divisible by 32"),
        (["--random-init", "--num-cams", "0"], "num_cams: expected >= 1, got 0"),
        (["--random-init", "--opset", "11"], "--opset: expected >= 18"),
    ],
)
def test_cli_bad_input_exits_nonzero_with_one_line(tmp_path, capsys, args, message):
    assert main(args + ["--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err


def test_cli_checkpoint_with_a_wrong_key_names_it(tmp_path, capsys):
    model = export.build_model(export.Sparse4DConfig(image_size=(64, 192)))
    sd = dict(model.state_dict())
    del sd["head.fc_before.weight"]
    torch.save({"state_dict": sd}, tmp_path / "bad.pth")
    assert (
        main(["--checkpoint", str(tmp_path / "bad.pth"), "--image-size", "64x192", "--out", str(tmp_path / "o")]) == 2
    )
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "missing key 'head.fc_before.weight'" in err


def test_cli_bad_image_size_format_is_an_argparse_error(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--random-init", "--image-size", "256by704"])
    assert exc.value.code == 2 and "expected HxW" in capsys.readouterr().err


def _fake_export(model, out_dir, **kw):
    """Stands in for export_model in the CLI tests of the verify step: a manifest and nothing else."""
    from pathlib import Path

    Path(out_dir).mkdir(parents=True, exist_ok=True)
    (Path(out_dir) / "manifest.json").write_text(json.dumps({"format": "sparse4d-edge-model"}))
    return {}


def _diffs(head_first_bad: int = 0, temporal_bad: int = 0) -> dict:
    """verify_export-shaped per-row differences: 1e-5 everywhere, 0.5 / 5.99 in the given number of rows."""
    d = {
        "encoder.feature": np.full(4080, 2e-5),
        "head_first.anchor": np.full(900, 1e-5),
        "head_temporal.anchor": np.full(900, 1e-5),
    }
    d["head_first.anchor"][:head_first_bad] = 0.5
    d["head_temporal.anchor"][100 : 100 + temporal_bad] = 5.99
    return d


@pytest.mark.parametrize(
    "diffs, rc, message",
    [
        (
            _diffs(),
            0,
            "[verify] passed: onnxruntime matches torch eager within 0.001 (largest difference 2e-05, encoder.feature)",
        ),
        (  # instances swapped at the temporal graph's top-k boundary
            _diffs(temporal_bad=3),
            0,
            "[verify] passed: onnxruntime matches torch eager within 0.001 in every other slot and output (largest "
            "2e-05, encoder.feature); head_temporal.anchor differs by 5.99 in 3 of 900 slots: instances swapped at "
            "the top-k boundary (near-tied confidences pick different instances), within the allowance of 9 slots",
        ),
        (
            _diffs(head_first_bad=1),
            1,
            "verify failed (onnxruntime vs torch eager): head_first.anchor differs by 0.5 > 0.001 (over the tolerance)",
        ),
        (
            _diffs(temporal_bad=20),
            1,
            "head_temporal.anchor differs by 5.99 > 0.001 (20 of 900 slots over the tolerance, at most 9 may be)",
        ),
    ],
    ids=["within", "topk-swap", "first-head-over", "temporal-over"],
)
def test_cli_exits_1_naming_the_graph_when_verify_exceeds_the_tolerance(
    tmp_path, capsys, monkeypatch, diffs, rc, message
):
    import export.onnx_export as ox

    monkeypatch.setattr(ox, "export_model", _fake_export)
    monkeypatch.setattr(ox, "verify_export", lambda model, out, progress=print: diffs)
    out = tmp_path / "o"
    assert main(["--random-init", "--image-size", "64x192", "--out", str(out), "--tolerance", "1e-3"]) == rc
    captured = capsys.readouterr()
    err, stdout = captured.err.strip(), captured.out
    verify = json.loads((out / "manifest.json").read_text())["verify"]
    assert verify["tolerance"] == 1e-3 and verify["passed"] is (rc == 0) and verify["max_swapped_slots"] == 9
    assert verify["max_abs_diff"] == {k: float(v.max()) for k, v in diffs.items()}
    assert verify["rows_over_tolerance"]["head_temporal.anchor"] == int((diffs["head_temporal.anchor"] > 1e-3).sum())
    if rc:
        assert len(err.splitlines()) == 1 and message in err and str(out) in err
        assert "[verify] passed" not in stdout
    else:
        assert err == "" and message in stdout.splitlines()


def test_a_verify_difference_that_is_not_finite_is_recorded_as_null_and_fails(tmp_path):
    from export.onnx_export import record_verification

    _fake_export(None, tmp_path)
    diffs = _diffs()
    diffs["head_first.anchor"][7] = np.nan
    result = record_verification(tmp_path, diffs, 1e-3)
    assert not result.passed and result.failures[0].startswith("head_first.anchor differs by nan")
    verify = json.loads((tmp_path / "manifest.json").read_text())["verify"]  # strict JSON: no NaN in it
    assert verify["max_abs_diff"]["head_first.anchor"] is None and verify["passed"] is False
    assert verify["max_abs_diff"]["encoder.feature"] == 2e-5


def test_cli_refuses_a_non_positive_tolerance(tmp_path, capsys):
    assert main(["--random-init", "--image-size", "64x192", "--out", str(tmp_path / "o"), "--tolerance", "0"]) == 2
    assert "--tolerance: expected > 0, got 0.0" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_engine_pools_stop_spinning_after_each_run(small_model_dir):
    """Each onnxruntime session stops its pool's spinning when a Run ends (session.force_spinning_stop),
    so an idle encoder pool does not spin on a core while the head runs."""
    e = Engine(small_model_dir, threads=2)
    for name, s in e.sessions.items():
        assert s.get_session_options().get_session_config_entry("session.force_spinning_stop") == "1", name


def test_export_refuses_encoder_cameras_that_do_not_divide_the_cameras(tmp_path):
    from export.config import preset
    from export.model import Sparse4D
    from export.onnx_export import export_model

    for bad in (4, 0, 7):
        with pytest.raises(ValueError, match="encoder_cameras: expected a divisor of num_cams = 6"):
            export_model(Sparse4D(preset("micro")), tmp_path, encoder_cameras=bad)


@pytest.mark.slow
def test_per_camera_encoder_gives_the_same_features_bit_for_bit(exported_model):
    from export.config import preset

    args = ("--random-init", "--config", "micro", "--seed", "3")
    whole_dir = exported_model(*args)
    per_dir = exported_model(*args, "--encoder-cameras", "1")
    pair_dir = exported_model(*args, "--encoder-cameras", "2", "--precision", "int8")
    manifest = json.loads((per_dir / "manifest.json").read_text())
    assert manifest["encoder_cameras"] == 1 and "encoder_cameras" not in json.loads(
        (whole_dir / "manifest.json").read_text()
    )
    assert manifest["graphs"]["encoder"]["inputs"]["img"]["shape"] == [1, 1, 3, 64, 192]
    assert manifest["verify"]["passed"] is True
    img = example_inputs(preset("micro"), seed=5)["img"]
    whole = Engine(whole_dir, threads=1).encode(img)
    for threads in (1, 2):
        per = Engine(per_dir, threads=threads)
        assert per.encoder_cameras == 1 and "encoder run per 1 camera(s)" in per.describe()
        assert per.encode(img).tobytes() == whole.tobytes()
    with pytest.raises(ValueError, match=r"encoder.img: expected shape \(1, 6, 3, 64, 192\) float32"):
        Engine(per_dir).encode(img[:, :1])
    # int8 calibrates on camera pairs and records its accuracy against the fp32 pairs.
    pair = Engine(pair_dir, threads=1)
    assert pair.encoder_cameras == 2 and pair.precisions["encoder"] == "int8"
    enc = json.loads((pair_dir / "manifest.json").read_text())["precision"]["encoder"]
    err = enc["accuracy"]["feature_rel_l2"]
    assert 0 < err["onnxruntime"] < 0.2
    # the default 8 calibration frames (the synthetic data holds them and the held-out one), counted as frames,
    # not as the 24 camera pairs the graph ran on
    assert enc["calibration"] == {"dataset": "synthetic", "split": None, "frames": 8}
    got = pair.encode(img)
    assert got.shape == whole.shape and np.linalg.norm(got - whole) / np.linalg.norm(whole) < 0.2
