"""The shipped default's training weights (export/models/default.pth): they are the default model's
weights, and `sparse4d-train --init default` fine-tunes from them on a new synthetic split (its first
loss is the default's loss on that data, and a short fine-tune lowers the loss on the same batch)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="training needs the train extra (torch)")
pytest.importorskip("scipy", reason="training needs the train extra (scipy)")

from export.train import release  # noqa: E402
from test_train_init import _first_total, _train  # noqa: E402  (one home for the two run helpers)

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        not release.DEFAULT_WEIGHTS.is_file(), reason=f"{release.DEFAULT_WEIGHTS} is not shipped in this checkout"
    ),
]

SEED = 4


@pytest.fixture(scope="module")
def new_split(tmp_path_factory):
    """A synthetic split the default never saw (another seed, fewer scenes)."""
    from runtime.sim.dataset import write_dataset

    root = tmp_path_factory.mktemp("syn_new")
    write_dataset(root, scenes=2, frames_per_scene=4, seed=23, val_scenes=0, image_size=(225, 400), progress=False)
    return root


def test_the_weights_are_the_shipped_default_models():
    from export.checkpoint import load_checkpoint
    from export.config import Sparse4DConfig
    from export.engine import TorchEngine
    from export.model import build_model
    from runtime.default_model import default_model_dir
    from runtime.engine import Engine
    from runtime.manifest import read_manifest

    weights = torch.load(release.DEFAULT_WEIGHTS, weights_only=True)
    assert weights["weights_only"] is True and release.DEFAULT_WEIGHTS.stat().st_size <= release.MAX_WEIGHTS_BYTES
    # the default's own config (a test that shipped into a scratch folder once replaced these with micro's)
    manifest = read_manifest(default_model_dir())["config"]
    assert Sparse4DConfig.from_dict(weights["config"]) == Sparse4DConfig.from_dict(manifest)
    model = build_model(Sparse4DConfig.from_dict(weights["config"]))
    load_checkpoint(model, weights)
    ref, onnx = TorchEngine(model.eval()), Engine(default_model_dir())
    rng = np.random.default_rng(0)
    h, w = onnx.image_size
    img = rng.standard_normal((1, onnx.num_cams, 3, h, w)).astype(np.float32)
    feat_ref, feat = ref.encode(img), onnx.encode(img)
    assert np.abs(feat_ref - feat).max() < 1e-3
    proj = np.tile(np.eye(4, dtype=np.float32), (1, onnx.num_cams, 1, 1))
    proj[..., 0, 0] = proj[..., 1, 1] = w / 2
    wh = np.tile(np.array([[[w, h]]], np.float32), (1, onnx.num_cams, 1))
    a, b = ref.head_first(feat, proj, wh), onnx.head_first(feat, proj, wh)
    assert np.abs(a["classification"] - b["classification"]).max() < 1e-3


def test_fine_tuning_from_the_default_starts_from_its_loss_and_improves_on_it(new_split, tmp_path):
    common = ("--data", new_split, "--split", "all", "--config", "tiny", "--seed", SEED, "--threads", 1)
    assert _train(*common, "--out", tmp_path / "tuned", "--init", "default", "--iters", 30) == 0
    first = _first_total(tmp_path / "tuned")
    # the default's own loss on the same first batch: its weights, loaded by hand into a fresh run
    copy = tmp_path / "default.pth"
    shutil.copy(release.DEFAULT_WEIGHTS, copy)
    assert _train(*common, "--out", tmp_path / "default", "--init", copy, "--iters", 1) == 0
    assert _first_total(tmp_path / "default") == first
    # from scratch, the same batch costs far more: the default knows the synthetic street
    assert _train(*common, "--out", tmp_path / "scratch", "--iters", 1) == 0
    assert _first_total(tmp_path / "scratch") > 1.1 * first
    # after 30 iterations, the same first batch costs less
    assert _train(*common, "--out", tmp_path / "after", "--init", tmp_path / "tuned" / "latest.pth", "--iters", 1) == 0
    assert _first_total(tmp_path / "after") < first
