"""Model folders: runtime.Engine validates manifest.json as a whole before opening any graph,
keeps every file inside the folder, checks the SHA-256 of every file (.data included), wraps
onnxruntime's load errors and refuses a graph whose inputs/outputs are not its manifest entry's.
Every refusal is a runtime.InputError naming the file and the field.

The fast tests use a tiny hand-made folder (graphs of Identity nodes on initializers, stored as
external .data like a real export, with the real graph input/output names at tiny sizes); the
slow ones use the real 64x192 export.
"""

from __future__ import annotations

import json
import os
import random
import shutil
from pathlib import Path

import numpy as np
import pytest

onnx = pytest.importorskip("onnx", reason="building the test graphs needs onnx (export extra)")
from onnx import TensorProto, helper, numpy_helper

import runtime
from runtime.engine import HEAD_OUTPUTS
from runtime.manifest import VERIFY_ENV, expected_io, read_manifest, sha256_of, update_manifest

TINY = {
    "format": "sparse4d-edge-model",
    "version": 2,
    "image_size": [32, 64],
    "num_cams": 2,
    "num_feature_rows": 6,
    "class_names": ["car", "truck", "bus"],
    "num_anchor": 5,
    "num_temp_instances": 3,
    "deformable": "gridsample",
    "config": {"embed_dims": 8},
    "opset": 18,
}
TYPES = {"float32": TensorProto.FLOAT, "bool": TensorProto.BOOL}


def _graph(name: str, io: dict, seed: int) -> onnx.ModelProto:
    """Inputs and outputs as `io` says; each output an Identity of a random initializer."""
    rng = np.random.default_rng(seed)
    inputs = [helper.make_tensor_value_info(n, TYPES[d], s) for n, (s, d) in io["inputs"].items()]
    outputs = [helper.make_tensor_value_info(n, TYPES[d], s) for n, (s, d) in io["outputs"].items()]
    inits = [
        numpy_helper.from_array(rng.standard_normal(s).astype(np.float32), f"{n}_value")
        for n, (s, _) in io["outputs"].items()
    ]
    nodes = [helper.make_node("Identity", [f"{n}_value"], [n]) for n in io["outputs"]]
    g = helper.make_graph(nodes, name, inputs, outputs, initializer=inits)
    return helper.make_model(g, ir_version=8, opset_imports=[helper.make_opsetid("", 18)])


def write_tiny_model(out: Path) -> Path:
    """A complete version-2 model folder at tiny sizes, hashes and all."""
    out.mkdir(parents=True, exist_ok=True)
    m = json.loads(json.dumps(TINY))
    m["graphs"] = {
        name: {"outputs": {"feature": {"shape": [1, 6, 8], "dtype": "float32"}}}
        for name in ("encoder", "head_first", "head_temporal")
    }
    io = expected_io(m)
    graphs, files = {}, {}
    for i, (name, spec) in enumerate(io.items()):
        path = out / f"{name}.onnx"
        onnx.save_model(
            _graph(name, spec, i),
            str(path),
            save_as_external_data=True,
            all_tensors_to_one_file=True,
            location=f"{name}.onnx.data",
            size_threshold=0,
        )
        for f in (path.name, path.name + ".data"):
            files[f] = sha256_of(out / f)
        graphs[name] = {
            "file": path.name,
            "external_data": path.name + ".data",
            "sha256": files[path.name],
            "inputs": {n: {"shape": s, "dtype": d} for n, (s, d) in spec["inputs"].items()},
            "outputs": {n: {"shape": s, "dtype": d} for n, (s, d) in spec["outputs"].items()},
            "uses_custom_op": False,
        }
    m.update(graphs=graphs, files=files)
    (out / "manifest.json").write_text(json.dumps(m, indent=1))
    return out


@pytest.fixture(scope="module")
def tiny_source(tmp_path_factory) -> Path:
    return write_tiny_model(tmp_path_factory.mktemp("tiny") / "model")


@pytest.fixture
def tiny(tiny_source, tmp_path) -> Path:
    dst = tmp_path / "model"
    shutil.copytree(tiny_source, dst)
    return dst


def manifest(d: Path) -> dict:
    return json.loads((d / "manifest.json").read_text())


def write_manifest(d: Path, m) -> None:
    (d / "manifest.json").write_text(json.dumps(m))


def refused(d: Path, file: str, field: str | None, words: str, **kw) -> runtime.InputError:
    with pytest.raises(runtime.InputError) as err:
        runtime.Engine(d, **kw)
    e = err.value
    assert e.file == str(d / file) and str(e).startswith(f"{d / file}: "), str(e)
    assert e.field == field and words in str(e), str(e)
    return e


def test_the_tiny_folder_loads_and_runs(tiny):
    e = runtime.Engine(tiny)
    assert (e.num_cams, e.num_anchor, e.embed_dims) == (2, 5, 8)
    out = e.head_first(
        np.zeros((1, 6, 8), np.float32), np.zeros((1, 2, 4, 4), np.float32), np.zeros((1, 2, 2), np.float32)
    )
    assert list(out) == list(HEAD_OUTPUTS) and out["classification"].shape == (1, 5, 3)


# --------------------------------------------------------------- the reproducers of issue 13


@pytest.mark.parametrize(
    "edit, field, words",
    [
        (lambda m: [m], None, "expected a JSON object, got list"),
        (lambda m: {k: v for k, v in m.items() if k != "graphs"}, "graphs", "expected this key, missing"),
        (lambda m: m["graphs"]["encoder"].update(file=7) or m, "graphs.encoder.file", "expected a string, got 7"),
        (lambda m: m["graphs"]["encoder"].update(file=None) or m, "graphs.encoder.file", "expected a string, got None"),
        (lambda m: m.update(version=1) or m, "version", "re-export it"),
        (lambda m: m.update(version=True) or m, "version", "expected one of [2]"),
        (lambda m: m.update(version=3) or m, "version", "expected one of [2]"),
        (lambda m: m.update(format="other") or m, "format", "expected 'sparse4d-edge-model'"),
        (lambda m: m.pop("files") and m, "files", "expected this key, missing"),
        (lambda m: m["files"].update({"encoder.onnx": "x" * 64}) or m, "files['encoder.onnx']", "64 lowercase hex"),
        (lambda m: m.update(num_cams=3) or m, "graphs.encoder.inputs.img", "expected shape [1, 3, 3, 32, 64] float32"),
        (lambda m: m.update(class_names=["car"]) or m, "graphs.head_first.outputs.classification", "[1, 5, 1]"),
        (lambda m: m.update(num_temp_instances=9) or m, "num_temp_instances", "expected <= num_anchor = 5"),
        (
            lambda m: m["graphs"]["head_first"]["outputs"].pop("quality") and m,
            "graphs.head_first.outputs",
            "expected ['instance_feature', 'anchor', 'classification', 'quality']",
        ),
        (
            lambda m: m["graphs"]["head_first"].update(uses_custom_op=True) or m,
            "graphs.head_first.uses_custom_op",
            "expected false with deformable = 'gridsample'",
        ),
        (lambda m: m["graphs"].update(extra={}) or m, "graphs.extra", "unknown key"),
        (lambda m: m.update(image_size=[32, True]) or m, "image_size[1]", "expected an integer, got True"),
        (lambda m: m.update(encoder_cameras=3) or m, "encoder_cameras", "expected a divisor of num_cams = 2"),
        (lambda m: m.update(encoder_cameras=0) or m, "encoder_cameras", ">= 1"),
        (lambda m: m.update(encoder_cameras=1) or m, "graphs.encoder.inputs.img", "expected shape [1, 1, 3, 32, 64]"),
    ],
)
def test_bad_manifests_are_refused_before_any_graph_opens(tiny, edit, field, words):
    write_manifest(tiny, edit(manifest(tiny)))
    (tiny / "encoder.onnx").write_bytes(b"not onnx")  # never opened: the manifest is refused first
    refused(tiny, "manifest.json", field, words)


@pytest.mark.parametrize("name", ["../../elsewhere/encoder.onnx", "/etc/passwd", "..", "sub/encoder.onnx"])
def test_a_file_outside_the_folder_is_refused(tiny, name):
    m = manifest(tiny)
    m["graphs"]["encoder"]["file"] = name
    m["files"][name] = m["files"]["encoder.onnx"]
    write_manifest(tiny, m)
    refused(tiny, "manifest.json", "graphs.encoder.file", "a file name inside the model folder")


def test_a_files_entry_outside_the_folder_is_refused(tiny):
    m = manifest(tiny)
    m["files"]["../outside.data"] = "0" * 64
    write_manifest(tiny, m)
    refused(tiny, "manifest.json", "files['../outside.data']", "a file name inside the model folder")


def test_a_symlink_leading_out_of_the_folder_is_refused(tiny, tmp_path):
    outside = tmp_path / "outside.onnx.data"
    shutil.move(tiny / "encoder.onnx.data", outside)
    os.symlink(outside, tiny / "encoder.onnx.data")
    refused(tiny, "manifest.json", "graphs.encoder.external_data", "leading to")


def test_a_missing_listed_file_is_refused(tiny):
    (tiny / "head_temporal.onnx.data").unlink()
    refused(tiny, "manifest.json", "graphs.head_temporal.external_data", "missing")


def test_a_one_bit_flip_in_a_data_file_is_refused_naming_the_file(tiny):
    data = bytearray((tiny / "head_first.onnx.data").read_bytes())
    data[len(data) // 2] ^= 0x01
    (tiny / "head_first.onnx.data").write_bytes(bytes(data))
    e = refused(tiny, "head_first.onnx.data", "files['head_first.onnx.data']", "differs from manifest.json's")
    assert "verify=False" in str(e) and VERIFY_ENV in str(e)


def test_the_integrity_check_can_be_turned_off(tiny, monkeypatch):
    data = bytearray((tiny / "head_first.onnx.data").read_bytes())
    data[len(data) // 2] ^= 0x01
    (tiny / "head_first.onnx.data").write_bytes(bytes(data))
    runtime.Engine(tiny, verify=False)  # the weights changed, the graph is still well formed
    monkeypatch.setenv(VERIFY_ENV, "0")
    runtime.Engine(tiny)
    monkeypatch.setenv(VERIFY_ENV, "1")
    with pytest.raises(runtime.InputError):
        runtime.Engine(tiny)


@pytest.mark.parametrize("what", ["empty", "truncated"])
@pytest.mark.parametrize("file", ["encoder.onnx", "encoder.onnx.data"])
def test_truncated_or_empty_files_are_refused(tiny, what, file):
    data = (tiny / file).read_bytes()
    (tiny / file).write_bytes(b"" if what == "empty" else data[: len(data) // 2])
    refused(tiny, file, f"files[{file!r}]", "differs")
    e = refused(
        tiny,
        file if file.endswith(".onnx") else "encoder.onnx",
        "graphs.encoder.file",
        "onnxruntime could not load it",
        verify=False,
    )
    assert "\n" not in str(e)


def test_a_swapped_graph_is_refused_at_load(tiny):
    shutil.copy(tiny / "head_first.onnx", tiny / "encoder.onnx")
    refused(tiny, "encoder.onnx", "files['encoder.onnx']", "differs")
    # Also when the manifest's hashes were updated to match (a re-hashed, mixed-up folder).
    m = manifest(tiny)
    m["files"]["encoder.onnx"] = m["graphs"]["encoder"]["sha256"] = sha256_of(tiny / "encoder.onnx")
    write_manifest(tiny, m)
    refused(tiny, "encoder.onnx", "graphs.encoder.inputs", "another graph")


def test_a_folder_without_manifest_is_not_found_and_bad_json_is_refused(tmp_path):
    with pytest.raises(FileNotFoundError, match="no manifest.json"):
        runtime.Engine(tmp_path)
    (tmp_path / "manifest.json").write_bytes(b'{"format": "sparse4d-edge-model", "format": 1}')
    refused(tmp_path, "manifest.json", None, "unique keys")


# ------------------------------------------------- writing: runtime.manifest.update_manifest


def _listing(d: Path) -> dict[str, bytes]:
    return {f.name: f.read_bytes() for f in sorted(d.iterdir())}


def test_update_manifest_writes_the_one_format_and_keeps_every_other_key(tiny):
    before = manifest(tiny)
    note = update_manifest(tiny, lambda m: m.update(note={"by": "test"}) or "done")
    assert note == "done"
    text = (tiny / "manifest.json").read_text()
    assert text == json.dumps({**before, "note": {"by": "test"}}, indent=2) + "\n"
    assert text.startswith('{\n  "format": "sparse4d-edge-model",\n') and text.endswith("}\n")
    assert read_manifest(tiny)["note"] == {"by": "test"}
    runtime.Engine(tiny)


def test_update_manifest_refuses_a_nan_naming_the_field_and_writes_nothing(tiny):
    before = _listing(tiny)
    with pytest.raises(runtime.InputError) as err:
        update_manifest(tiny, lambda m: m.update(verify={"max_abs_diff": {"head_first.anchor": float("nan")}}))
    assert (
        err.value.file == str(tiny / "manifest.json") and err.value.field == "verify.max_abs_diff['head_first.anchor']"
    )
    assert "expected a finite number, got NaN or Infinity" in str(err.value)
    with pytest.raises(runtime.InputError, match=r"precision\[1\]: expected a finite number"):
        update_manifest(tiny, lambda m: m.update(precision=[0.5, float("inf")]), validate=False)
    assert _listing(tiny) == before  # no temporary file left either


def test_update_manifest_refuses_a_change_the_runtime_would_refuse_and_writes_nothing(tiny):
    before = _listing(tiny)
    with pytest.raises(runtime.InputError) as err:
        update_manifest(tiny, lambda m: m["graphs"]["encoder"].update(file="../encoder.onnx"))
    assert err.value.file == str(tiny / "manifest.json") and err.value.field == "graphs.encoder.file"
    with pytest.raises(runtime.InputError, match="training: expected an object"):
        update_manifest(tiny, lambda m: m.update(training="trained"))

    def fails(m):
        m["num_cams"] = 3
        raise RuntimeError("changed my mind")

    with pytest.raises(RuntimeError, match="changed my mind"):
        update_manifest(tiny, fails)
    assert _listing(tiny) == before


def test_update_manifest_without_validation_reads_strict_json_only(tmp_path):
    (tmp_path / "manifest.json").write_text('{"graphs": {}}')
    update_manifest(tmp_path, lambda m: m.update(precision={}), validate=False)
    assert json.loads((tmp_path / "manifest.json").read_text()) == {"graphs": {}, "precision": {}}
    with pytest.raises(runtime.InputError, match="manifest.json: format: expected 'sparse4d-edge-model', got None"):
        update_manifest(tmp_path, lambda m: None)  # validated by default: not a model folder's manifest
    (tmp_path / "manifest.json").write_text('{"a": NaN}')
    with pytest.raises(runtime.InputError) as err:
        update_manifest(tmp_path, lambda m: None, validate=False)
    assert err.value.file == str(tmp_path / "manifest.json")
    with pytest.raises(FileNotFoundError):
        update_manifest(tmp_path / "nowhere", lambda m: None, validate=False)


# ----------------------------------------------------------------------------- fuzz

ODD = [None, True, 0, -1, 2**40, int("9" * 300), 0.5, 1e308, "", "x", "../x", "/abs", "a/b", [], [1], {}, {"a": 1}]


def _mutate_manifest(rng: random.Random, m: dict) -> bytes:
    def paths(node, prefix=()):
        yield prefix
        if isinstance(node, dict):
            for k, v in node.items():
                yield from paths(v, prefix + (k,))
        elif isinstance(node, list):
            for i, v in enumerate(node):
                yield from paths(v, prefix + (i,))

    m = json.loads(json.dumps(m))
    if rng.random() < 0.25:  # bytes of the JSON text
        data = bytearray(json.dumps(m).encode())
        for _ in range(rng.randint(1, 3)):
            i = rng.randrange(len(data))
            data[i] = rng.randrange(256) if rng.random() < 0.5 else data[i] ^ (1 << rng.randrange(8))
        return bytes(data)
    path = rng.choice([p for p in paths(m) if p])
    parent = m
    for k in path[:-1]:
        parent = parent[k]
    if rng.random() < 0.8:
        parent[path[-1]] = json.loads(json.dumps(rng.choice(ODD)))
    else:
        del parent[path[-1]]
    return json.dumps(m).encode()


def _fuzz(tiny_source: Path, tmp_path: Path, seed: int, cases: int) -> dict:
    rng = random.Random(seed)
    good = manifest(tiny_source)
    outcomes = {"refused": 0, "loaded": 0}
    for case in range(cases):
        d = tmp_path / f"case{case}"
        shutil.copytree(tiny_source, d)
        verify = True
        if case % 3 < 2:
            (d / "manifest.json").write_bytes(_mutate_manifest(rng, good))
        else:  # the bytes of a graph or weights file, with or without the hash check
            f = d / rng.choice(sorted(good["files"]))
            data = bytearray(f.read_bytes())
            for _ in range(rng.randint(1, 4)):
                i = rng.randrange(len(data)) if data else 0
                op = rng.random()
                if op < 0.5 and data:
                    data[i] ^= 1 << rng.randrange(8)
                elif op < 0.75:
                    data = data[:i]
                else:
                    data[i:i] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 32)))
            f.write_bytes(bytes(data))
            verify = rng.random() < 0.5
        try:
            runtime.Engine(d, verify=verify)
        except runtime.InputError as exc:
            assert exc.file is not None and Path(exc.file).parent == d, (case, str(exc))
            outcomes["refused"] += 1
        except Exception as exc:  # noqa: BLE001 - the point of the test
            pytest.fail(f"case {case} (seed {seed}): {type(exc).__name__} escaped runtime.Engine: {exc}")
        else:
            outcomes["loaded"] += 1
        shutil.rmtree(d)
    return outcomes


def test_fuzzed_model_folders_give_input_error(tiny_source, tmp_path):
    outcomes = _fuzz(tiny_source, tmp_path, seed=13, cases=200)
    assert outcomes["refused"] >= 130, outcomes


@pytest.mark.slow
def test_fuzzed_model_folders_many_seeds(tiny_source, tmp_path):
    for seed in range(5):
        _fuzz(tiny_source, tmp_path, seed=3000 + seed, cases=400)


# ------------------------------------------------------------------ the real export (slow)


def _linked_copy(src: Path, dst: Path) -> Path:
    """A copy of the export made of hard links (the big files are not copied); a file is replaced,
    never written in place, before it is changed."""
    dst.mkdir()
    for f in src.iterdir():
        os.link(f, dst / f.name)
    return dst


def _replace(path: Path, data: bytes) -> None:
    path.unlink()
    path.write_bytes(data)


def test_real_export_records_every_file_and_refuses_a_flipped_data_bit(small_model_dir, tmp_path):
    m = manifest(small_model_dir)
    assert m["version"] == 2
    assert sorted(m["files"]) == sorted(p.name for p in small_model_dir.iterdir() if p.name != "manifest.json")
    for name, digest in m["files"].items():
        assert sha256_of(small_model_dir / name) == digest
    d = _linked_copy(small_model_dir, tmp_path / "m")
    data = bytearray((d / "encoder.onnx.data").read_bytes())
    data[12345] ^= 0x04
    _replace(d / "encoder.onnx.data", bytes(data))
    refused(d, "encoder.onnx.data", "files['encoder.onnx.data']", "differs")


def test_real_export_with_a_swapped_graph_fails_at_load(small_model_dir, tmp_path):
    d = _linked_copy(small_model_dir, tmp_path / "m")
    for f in ("head_temporal.onnx", "head_temporal.onnx.data"):
        (d / f).unlink()
        os.link(small_model_dir / f.replace("head_temporal", "head_first"), d / f)
    # head_first.onnx names head_first.onnx.data inside, so this folder is self-consistent bytes-wise
    refused(d, "head_temporal.onnx", "files['head_temporal.onnx']", "differs")
    refused(d, "head_temporal.onnx", "graphs.head_temporal.inputs", "another graph", verify=False)


def test_real_export_of_the_old_manifest_version_is_refused_with_a_re_export_hint(small_model_dir, tmp_path):
    d = _linked_copy(small_model_dir, tmp_path / "m")
    m = manifest(d)
    m["version"] = 1
    del m["files"]
    (d / "manifest.json").unlink()
    write_manifest(d, m)
    refused(d, "manifest.json", "version", "re-export it")
