"""runtime.InferenceEngine: runtime.Engine and export.TorchEngine both satisfy it, member by member."""

import inspect

import pytest

from runtime import InferenceEngine
from runtime.engine import Engine

METHODS = ("encode", "head_first", "head_temporal")
PROPERTIES = ("num_cams", "image_size", "class_names", "num_anchor", "num_temp_instances", "embed_dims")


def signature(fn) -> list[tuple[str, object]]:
    return [(p.name, p.default) for p in inspect.signature(fn).parameters.values()]


def check_satisfies(cls) -> None:
    for name in PROPERTIES:
        assert isinstance(inspect.getattr_static(cls, name), property), f"{cls.__name__}.{name} is not a property"
    for name in METHODS:
        assert signature(getattr(cls, name)) == signature(getattr(InferenceEngine, name)), f"{cls.__name__}.{name}"


def test_protocol_lists_what_the_session_uses():
    members = {n for n in dir(InferenceEngine) if not n.startswith("_")}
    assert members == set(METHODS) | set(PROPERTIES)


def test_onnxruntime_engine_satisfies_the_protocol():
    check_satisfies(Engine)


def test_torch_engine_satisfies_the_protocol():
    pytest.importorskip("torch", reason="export.TorchEngine needs the export extra (torch)")
    import export

    check_satisfies(export.TorchEngine)
    engine = export.TorchEngine(export.build_model(export.Sparse4DConfig(image_size=(64, 192))))
    assert isinstance(engine, InferenceEngine)


def test_an_object_missing_a_graph_is_not_an_engine():
    class NoTemporalHead:
        num_cams, image_size, class_names, num_anchor, num_temp_instances, embed_dims = 6, (64, 192), (), 900, 600, 256

        def encode(self, img): ...

        def head_first(self, feature, projection_mat, image_wh, camera_mask=None): ...

    assert not isinstance(NoTemporalHead(), InferenceEngine)


def test_loaded_engine_is_an_instance(small_model_dir):
    assert isinstance(Engine(small_model_dir, threads=1), InferenceEngine)
