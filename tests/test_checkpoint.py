"""Checkpoint loading: official key names, clear errors naming the key, training-only keys ignored."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch", reason="checkpoint loading needs the export extra (torch)")

import export
from export.checkpoint import CheckpointError

SMALL = export.Sparse4DConfig(image_size=(64, 192))


def random_state_dict(model) -> dict:
    g = torch.Generator().manual_seed(0)
    return {
        k: (torch.randn(v.shape, generator=g) if v.is_floating_point() else v.clone())
        for k, v in model.state_dict().items()
    }


@pytest.fixture(scope="module")
def model_and_sd():
    model = export.build_model(SMALL)
    return model, random_state_dict(model)


def test_state_dict_keys_are_the_official_ones(model_and_sd):
    from golden import SHARED

    tsv = SHARED / "spec" / "state_dict_keys.tsv"
    if not tsv.is_file():
        pytest.skip(f"{tsv} absent (the spec is read from ../shared in place)")
    rows = [line.rstrip("\n").split("\t") for line in tsv.read_text().splitlines()[1:]]
    official = {k: tuple(eval(shape)) for k, shape, *_ in rows if not k.startswith("depth_branch.")}
    ours = {k: tuple(v.shape) for k, v in export.build_model().state_dict().items()}
    assert ours == official


def test_loads_mmcv_checkpoint_with_training_only_keys(tmp_path, model_and_sd):
    model, sd = model_and_sd
    path = tmp_path / "ckpt.pth"
    full = dict(sd, **{"depth_branch.depth_layers.0.weight": torch.zeros(1, 256, 1, 1)})
    torch.save({"meta": {"epoch": 100}, "state_dict": full}, path)
    report = export.load_checkpoint(model, path)
    assert report.ok and report.ignored == ["depth_branch.depth_layers.0.weight"]
    key = "head.layers.0.kps_generator.fix_scale"
    torch.testing.assert_close(model.state_dict()[key], sd[key], rtol=0, atol=0)
    torch.testing.assert_close(model.head.instance_bank.instance_feature, sd["head.instance_bank.instance_feature"])


def test_loads_dict_of_numpy_arrays(model_and_sd):
    model, sd = model_and_sd
    report = export.load_checkpoint(model, {k: v.numpy() for k, v in sd.items()})
    assert report.ok
    torch.testing.assert_close(model.head.fc_after.weight, sd["head.fc_after.weight"])


@pytest.mark.parametrize(
    "change, pattern",
    [
        ("remove", r"missing key 'head.layers.7.weights_fc.bias'"),
        ("extra", r"unexpected key 'head.layers.99.foo'"),
        ("shape", r"shape mismatch for 'head.anchor_encoder.pos_fc.0.weight': expected \(128, 3\), got \(128, 4\)"),
    ],
)
def test_bad_checkpoint_names_the_key(model_and_sd, change, pattern):
    model, sd = model_and_sd
    sd = dict(sd)
    if change == "remove":
        del sd["head.layers.7.weights_fc.bias"]
    elif change == "extra":
        sd["head.layers.99.foo"] = torch.zeros(3)
    else:
        sd["head.anchor_encoder.pos_fc.0.weight"] = torch.zeros(128, 4)
    with pytest.raises(CheckpointError, match=pattern):
        export.load_checkpoint(model, sd)
    report = export.load_checkpoint(model, sd, strict=False)
    assert not report.ok and any(pattern.replace("\\", "") in p for p in report.problems())


def test_missing_file_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such file"):
        export.load_checkpoint(export.build_model(SMALL), tmp_path / "nope.pth")
