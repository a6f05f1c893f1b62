"""The heads' attention core: plain MatMul/Softmax, or onnxruntime's fused MultiHeadAttention
(`sparse4d-export --attention fused`, issue 11)."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="the attention core is torch-side (export extra)")


def _attention_inputs(seed=0, nq=7, nk=5, d=16):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(2, n, d, generator=g) for n in (nq, nk, nk)]


def test_plain_core_matches_torch_multihead_attention():
    """scaled_dot_product_attention + the out projection = nn.MultiheadAttention (weights shared)."""
    from export.head import MultiheadAttention

    torch.manual_seed(0)
    m = MultiheadAttention(16, 4).eval()
    q, k, v = _attention_inputs()
    mask = torch.zeros(7, 5, dtype=torch.bool)
    mask[0, 1:] = True  # query 0 sees key 0 only
    mask[3, :2] = True
    ours = m(q, k, v, attn_mask=mask)
    ref, _ = m.attn(q, k, v, attn_mask=mask, need_weights=False)
    torch.testing.assert_close(ours, q + ref, rtol=1e-5, atol=1e-6)


def test_fused_op_equals_the_plain_core_in_eager():
    from export.ops import multi_head_attention, scaled_dot_product_attention

    q, k, v = _attention_inputs(1)
    assert torch.equal(multi_head_attention(q, k, v, 4), scaled_dot_product_attention(q, k, v, 4))


def test_fused_layer_refuses_a_mask():
    from export.head import MultiheadAttention

    m = MultiheadAttention(16, 4)
    m.fused = True
    q, k, v = _attention_inputs()
    with pytest.raises(ValueError, match="attn_mask"):
        m(q, k, v, attn_mask=torch.zeros(7, 5, dtype=torch.bool))


def test_attention_mode_sets_and_restores_every_layer():
    from export.config import preset
    from export.head import MultiheadAttention
    from export.model import Sparse4D
    from export.onnx_export import attention_mode

    model = Sparse4D(preset("micro"))
    layers = [m for m in model.modules() if isinstance(m, MultiheadAttention)]
    assert layers
    with attention_mode(model, "fused"):
        assert all(m.fused for m in layers)
    assert not any(m.fused for m in layers)


def test_model_spec_key_depends_on_the_attention_core():
    from export.cache import ModelSpec
    from export.config import preset

    cfg = preset("micro")
    plain, fused = ModelSpec.untrained(cfg), ModelSpec.untrained(cfg, attention="fused")
    assert plain.key != fused.key
    assert ModelSpec.untrained(cfg, attention="plain").key == plain.key


def test_export_refuses_an_unknown_attention_core(tmp_path):
    from export.config import preset
    from export.model import Sparse4D
    from export.onnx_export import export_model

    with pytest.raises(ValueError, match="attention: expected one of"):
        export_model(Sparse4D(preset("micro")), tmp_path, attention="flash")


@pytest.mark.slow
def test_fused_export_runs_in_the_engine_close_to_plain_and_thread_invariant(exported_model):
    import onnx

    from export.onnx_export import GRAPH_INPUTS, example_inputs
    from runtime import Engine

    args = ("--random-init", "--config", "micro", "--seed", "3")
    plain_dir = exported_model(*args)
    fused_dir = exported_model(*args, "--attention", "fused")
    manifest = json.loads((fused_dir / "manifest.json").read_text())
    assert manifest["attention"] == "fused"
    assert json.loads((plain_dir / "manifest.json").read_text())["attention"] == "plain"
    for graph in ("head_first", "head_temporal"):
        nodes = onnx.load(str(fused_dir / f"{graph}.onnx"), load_external_data=False).graph.node
        mha = [n for n in nodes if n.op_type == "MultiHeadAttention"]
        assert mha and all(n.domain == "com.microsoft" for n in mha)
        plain_nodes = onnx.load(str(plain_dir / f"{graph}.onnx"), load_external_data=False).graph.node
        assert not any(n.op_type == "MultiHeadAttention" for n in plain_nodes)

    from export.config import preset

    x = example_inputs(preset("micro"))
    outs = {}
    for name, d, threads in (("plain", plain_dir, 1), ("fused1", fused_dir, 1), ("fused2", fused_dir, 2)):
        eng = Engine(d, threads=threads)
        outs[name] = {
            "first": eng.head_first(*(x[k] for k in GRAPH_INPUTS["head_first"])),
            "temporal": eng.head_temporal(*(x[k] for k in GRAPH_INPUTS["head_temporal"])),
        }
    for graph in ("first", "temporal"):
        for key, ref in outs["plain"][graph].items():
            np.testing.assert_allclose(outs["fused1"][graph][key], ref, rtol=0, atol=1e-4, err_msg=f"{graph} {key}")
            assert np.array_equal(outs["fused1"][graph][key], outs["fused2"][graph][key]), f"{graph} {key}"
