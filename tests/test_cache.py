"""export.cache: the spec key, the manifest match, reuse and the replace guard."""

import shutil
from dataclasses import replace

import pytest

from export.cache import CacheError, ModelSpec, ensure_model, manifest_mismatch, replaceable
from export.config import Sparse4DConfig

SMALL = Sparse4DConfig(image_size=(64, 192))


def test_key_tells_seed_deformable_and_config_apart_but_not_equal_specs():
    base = ModelSpec.untrained(SMALL, seed=0)
    assert base.key == ModelSpec.untrained(Sparse4DConfig(image_size=(64, 192)), seed=0).key
    others = [
        ModelSpec.untrained(SMALL, seed=1),
        ModelSpec.untrained(SMALL, seed=0, deformable="gridsample"),
        ModelSpec.untrained(Sparse4DConfig(image_size=(128, 384)), seed=0),
        ModelSpec.untrained(SMALL, seed=0, opset=19),
    ]
    assert len({base.key, *(s.key for s in others)}) == 5
    assert len(base.key) == 16 and int(base.key, 16) >= 0


def test_key_of_a_checkpoint_is_its_content_not_its_path(tmp_path):
    (tmp_path / "a.pth").write_bytes(b"weights")
    (tmp_path / "b.pth").write_bytes(b"weights")
    (tmp_path / "c.pth").write_bytes(b"other weights")
    a, b, c = (ModelSpec.from_checkpoint(SMALL, tmp_path / n) for n in ("a.pth", "b.pth", "c.pth"))
    assert a.key == b.key != c.key
    assert a.key != ModelSpec.untrained(SMALL).key


def test_empty_folder_is_not_a_match(tmp_path):
    assert manifest_mismatch(tmp_path, ModelSpec.untrained(SMALL)) == "no manifest.json"


def test_folder_with_other_files_is_never_replaced(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(CacheError, match="not a model folder the cache may replace .*notes.txt"):
        replaceable(tmp_path)
    replaceable(tmp_path / "absent")  # nothing there: fine


def same_code(spec: ModelSpec) -> ModelSpec:
    """spec with the export-code digest of small_model_dir's export (the sources may change while a suite runs)."""
    from conftest import SMALL_MODEL_SPEC

    return replace(spec, code=SMALL_MODEL_SPEC[0].code)


def test_cached_model_matches_its_spec_and_tells_other_specs_apart(small_model_dir, tmp_path):
    assert manifest_mismatch(small_model_dir, same_code(ModelSpec.untrained(SMALL, seed=0))) is None
    assert manifest_mismatch(small_model_dir, same_code(ModelSpec.untrained(SMALL, seed=1))) == "other weights"
    assert (
        manifest_mismatch(small_model_dir, same_code(ModelSpec.untrained(Sparse4DConfig(image_size=(128, 384)))))
        == "another model configuration"
    )
    assert (
        manifest_mismatch(small_model_dir, same_code(ModelSpec.untrained(SMALL, deformable="gridsample")))
        == "another deformable mode or opset"
    )
    assert (
        manifest_mismatch(small_model_dir, replace(ModelSpec.untrained(SMALL), code="0" * 64))
        == "exported by other export code"
    )
    (tmp_path / "fake.pth").write_bytes(b"not a real checkpoint")
    assert (
        manifest_mismatch(small_model_dir, same_code(ModelSpec.from_checkpoint(SMALL, tmp_path / "fake.pth")))
        == "another checkpoint"
    )


def test_the_session_export_printed_its_progress(small_model_dir):
    from conftest import SMALL_MODEL_LOG

    if SMALL_MODEL_LOG[0].startswith("[cache] reusing"):
        pytest.skip("small_model_dir was exported by an earlier run ($SPARSE4D_TEST_MODEL_CACHE)")
    assert any(line.startswith("[export] exporting untrained weights at 64x192, 6 cameras") for line in SMALL_MODEL_LOG)
    assert any(line.startswith("[export] encoder.onnx") for line in SMALL_MODEL_LOG)
    assert SMALL_MODEL_LOG[-1].startswith(f"[export] model ready in {small_model_dir}")


def test_ensure_model_reuses_a_matching_folder_without_exporting(small_model_dir):
    lines = []
    model_dir, exported = ensure_model(
        same_code(ModelSpec.untrained(SMALL, seed=0)), small_model_dir, progress=lines.append
    )
    assert (model_dir, exported) == (small_model_dir, False)
    assert lines == [f"[cache] reusing the exported model in {small_model_dir}"]


def test_a_changed_weights_file_is_not_a_match(small_model_dir, tmp_path):
    copy = tmp_path / "model"
    shutil.copytree(small_model_dir, copy)
    data = next(p for p in sorted(copy.glob("*.onnx.data")))
    raw = bytearray(data.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    data.write_bytes(bytes(raw))
    assert (
        manifest_mismatch(copy, same_code(ModelSpec.untrained(SMALL, seed=0)))
        == "a graph or weights file missing or changed"
    )
