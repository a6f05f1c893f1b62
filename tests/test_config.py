"""Model presets (export.config) and how sparse4d-export picks its config."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch", reason="the presets build torch models (export extra)")

import export  # noqa: E402
from export.config import PRESETS, Sparse4DConfig, preset, resolve_config  # noqa: E402


def test_official_preset_is_the_dataclass_default():
    assert preset("r50-256x704") == Sparse4DConfig()
    cfg = Sparse4DConfig()
    assert (cfg.name, cfg.image_size, cfg.embed_dims, cfg.num_anchor, cfg.num_temp_instances) == (
        "r50-256x704",
        (256, 704),
        256,
        900,
        600,
    )
    assert cfg.backbone_channels == (256, 512, 1024, 2048)


def test_tiny_preset_values():
    cfg = preset("tiny")
    assert cfg.image_size == (128, 352) and cfg.strides == (8, 16, 32)
    assert cfg.embed_dims == 128 and cfg.num_groups == 4
    assert (cfg.num_anchor, cfg.num_temp_instances) == (240, 160)  # 2:1 as the official 600:300
    assert (cfg.num_decoder, cfg.num_single_frame_decoder) == (3, 1)
    assert cfg.backbone_block == "basic" and cfg.backbone_channels == (64, 128, 256)
    assert cfg.feature_shapes == ((16, 44), (8, 22), (4, 11))


def test_official_model_keeps_the_checkpoint_keys_of_resnet50():
    keys = set(export.build_model(Sparse4DConfig(image_size=(64, 192))).state_dict())
    assert "img_backbone.layer4.2.conv3.weight" in keys
    assert "img_backbone.layer1.0.downsample.0.weight" in keys
    assert "img_neck.lateral_convs.3.conv.weight" in keys


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_builds_and_runs_a_frame(name):
    cfg = preset(name, image_size=(64, 192)) if name == "r50-256x704" else preset(name)
    model = export.build_model(cfg)
    h, w = cfg.image_size
    with torch.no_grad():
        feat = model.encode(torch.zeros(1, cfg.num_cams, 3, h, w))
        assert feat.shape == (1, cfg.num_feature_rows, cfg.embed_dims)
        pm = torch.eye(4).expand(1, cfg.num_cams, 4, 4)
        out = model.head(
            feat, pm, torch.tensor([w, h], dtype=torch.float32).expand(1, cfg.num_cams, 2), torch.tensor([0.5])
        )
    assert out["anchor"].shape == (1, cfg.num_anchor, 11)
    assert out["instance_feature"].shape == (1, cfg.num_anchor, cfg.embed_dims)


def test_round_trip_through_dict_keeps_every_field():
    for name in PRESETS:
        cfg = preset(name)
        assert Sparse4DConfig.from_dict(cfg.to_dict()) == cfg


def test_unknown_preset_and_bad_fields_are_named():
    with pytest.raises(ValueError, match="config: expected one of"):
        preset("r101")
    with pytest.raises(ValueError, match="unknown field"):
        preset("tiny", num_anchors=10)
    with pytest.raises(ValueError, match="strides"):
        preset("tiny", strides=(4, 8, 16))
    with pytest.raises(ValueError, match="anchor_encoder_dims"):
        preset("tiny", embed_dims=256)


def test_export_config_comes_from_the_checkpoint_record():
    recorded = preset("micro").to_dict()
    assert resolve_config(None, recorded) == preset("micro")
    assert resolve_config("micro", recorded) == preset("micro")
    with pytest.raises(ValueError, match="trained with config 'micro', got 'tiny'"):
        resolve_config("tiny", recorded)


def test_export_config_without_record_is_the_named_preset_or_the_official_one():
    assert resolve_config(None, None) == Sparse4DConfig()
    assert resolve_config("tiny", None) == preset("tiny")
    assert resolve_config(None, None, (64, 192), 2).image_size == (64, 192)
