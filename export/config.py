"""The model configuration: one typed dataclass with the official R50 256x704 defaults,
and named presets (`PRESETS`, `preset(name)`).

Default values are those of the official config `sparse4dv3_temporal_r50_1x8_bs6_256x704.py`
(docs/model.md#sizes-and-notation). Image size, number of cameras, anchors, temporal instances and classes are
parameters, not constants.

Presets:
  "r50-256x704"  the official model (the dataclass defaults).
  "tiny"         this project's CPU model for the synthetic world: a half-width ResNet-18
                 (BasicBlocks 2-2-2-2, 32..256 channels), 128x352 input, FPN 128 ch on strides
                 8/16/32, embed 128, 4 DFA groups, 240 anchors / 160 temporal, 1 + 2 decoders.
  "micro"        the smoke-test model: 64x192, one BasicBlock per stage (16..128 ch), embed 64,
                 48 anchors / 32 temporal, 1 + 2 decoders.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

from runtime.errors import InputError

# The classifier order lives in the runtime (docs/model.md#sizes-and-notation).
from runtime.nuscenes_io import CLASS_NAMES  # noqa: F401

# The 7 fixed key points of SparseBox3DKeyPointsGenerator, as fractions of (w, l, h).
FIX_SCALE = (
    (0.0, 0.0, 0.0),
    (0.45, 0.0, 0.0),
    (-0.45, 0.0, 0.0),
    (0.0, 0.45, 0.0),
    (0.0, -0.45, 0.0),
    (0.0, 0.0, 0.45),
    (0.0, 0.0, -0.45),
)

# The deformable-aggregation implementations the head can use (docs/model.md#deformable-aggregation); the same words
# name the export modes (`sparse4d-export --deformable`, the manifest's "deformable"):
#   "custom":     the registered torch op `sparse4d::deformable_aggregation`
#                 (CUDA-kernel semantics; exported as the custom ONNX node);
#   "gridsample": F.grid_sample per level, as the official pure-torch path, which
#                 exports to standard ONNX ops.
DEFORMABLE_IMPLS = ("custom", "gridsample")
# The attention cores the head can export with (`sparse4d-export --attention`, the manifest's
# "attention"): "plain" MatMul/Softmax, or "fused" onnxruntime com.microsoft.MultiHeadAttention.
ATTENTION_IMPLS = ("plain", "fused")
BACKBONE_BLOCKS = ("bottleneck", "basic")


@dataclass(frozen=True)
class Sparse4DConfig:
    """Sparse4Dv3 (ResNet + FPN + head) at inference.

    The backbone is a torchvision-style ResNet: `backbone_block` ("bottleneck" for ResNet-50,
    "basic" for ResNet-18-style), `backbone_layers` blocks per stage, `backbone_widths` planes
    per stage; the stages listed in `backbone_out_stages` (0 = stride 4 .. 3 = stride 32) feed
    the FPN, so `strides` must be (4 * 2**i for i in backbone_out_stages).
    """

    name: str = "r50-256x704"
    image_size: tuple[int, int] = (256, 704)  # network input (H, W)
    num_cams: int = 6
    num_classes: int = 10
    class_names: tuple[str, ...] = CLASS_NAMES
    embed_dims: int = 256
    num_groups: int = 8
    strides: tuple[int, ...] = (4, 8, 16, 32)
    num_anchor: int = 900
    num_temp_instances: int = 600
    num_decoder: int = 6
    num_single_frame_decoder: int = 1
    num_learnable_pts: int = 6
    fix_scale: tuple[tuple[float, float, float], ...] = FIX_SCALE
    anchor_encoder_dims: tuple[int, int, int, int] = (128, 32, 32, 64)  # pos, size, yaw, vel
    ffn_dims: int = 1024
    num_heads: int = 8
    # Δt of the first-frame head (baked into head_first.onnx). The host-side constants of the
    # instance bank (decay, max interval, outputs) live in runtime.InstanceBankConfig only.
    default_time_interval: float = 0.5
    # Deformable aggregation: which implementation, and the border rule. strict_border=True
    # is the official CUDA kernel (a sample counts only if 0 < u < 1 and 0 < v < 1), which the
    # released checkpoint was trained with; False is the official pure-torch grid_sample path.
    deformable_impl: str = "custom"
    strict_border: bool = True
    backbone_block: str = "bottleneck"
    backbone_layers: tuple[int, int, int, int] = (3, 4, 6, 3)
    backbone_widths: tuple[int, int, int, int] = (64, 128, 256, 512)
    backbone_out_stages: tuple[int, ...] = (0, 1, 2, 3)

    def __post_init__(self):
        h, w = self.image_size
        if not (isinstance(h, int) and isinstance(w, int)) or h <= 0 or w <= 0:
            raise InputError("image_size", f"expected (H, W) positive ints, got {self.image_size!r}")
        s = max(self.strides)
        if h % s or w % s:
            raise InputError("image_size", f"H and W must be divisible by {s} (the coarsest stride), got {h}x{w}")
        if self.num_cams < 1:
            raise InputError("num_cams", f"expected >= 1, got {self.num_cams}")
        if len(self.class_names) != self.num_classes:
            raise InputError("class_names", f"expected {self.num_classes} names, got {len(self.class_names)}")
        if not 0 < self.num_temp_instances < self.num_anchor:
            raise InputError(
                "num_temp_instances", f"expected in (0, num_anchor={self.num_anchor}), got {self.num_temp_instances}"
            )
        if self.embed_dims % self.num_groups:
            raise InputError(None, f"embed_dims={self.embed_dims} must be divisible by num_groups={self.num_groups}")
        if self.deformable_impl not in DEFORMABLE_IMPLS:
            raise InputError("deformable_impl", f"expected one of {DEFORMABLE_IMPLS}, got {self.deformable_impl!r}")
        if self.backbone_block not in BACKBONE_BLOCKS:
            raise InputError("backbone_block", f"expected one of {BACKBONE_BLOCKS}, got {self.backbone_block!r}")
        if len(self.backbone_layers) != 4 or len(self.backbone_widths) != 4:
            raise InputError(
                "backbone_layers/backbone_widths",
                f"expected 4 stages each, got {self.backbone_layers!r} / {self.backbone_widths!r}",
            )
        want = tuple(4 * 2**i for i in self.backbone_out_stages)
        if tuple(self.strides) != want:
            raise InputError(
                "strides", f"expected {want} for backbone_out_stages={self.backbone_out_stages}, got {self.strides}"
            )
        if sum(self.anchor_encoder_dims) != self.embed_dims:
            raise InputError(
                "anchor_encoder_dims", f"expected a sum of embed_dims={self.embed_dims}, got {self.anchor_encoder_dims}"
            )
        if not 1 <= self.num_single_frame_decoder < self.num_decoder:
            raise InputError(
                "num_single_frame_decoder",
                f"expected in 1..num_decoder-1={self.num_decoder - 1}, got {self.num_single_frame_decoder}",
            )

    @property
    def backbone_channels(self) -> tuple[int, ...]:
        """Channels of the backbone stages that feed the FPN."""
        expansion = 4 if self.backbone_block == "bottleneck" else 1
        return tuple(self.backbone_widths[i] * expansion for i in self.backbone_out_stages)

    @property
    def num_levels(self) -> int:
        return len(self.strides)

    @property
    def num_pts(self) -> int:
        return len(self.fix_scale) + self.num_learnable_pts

    @property
    def feature_shapes(self) -> tuple[tuple[int, int], ...]:
        """(h, w) of each FPN level."""
        h, w = self.image_size
        return tuple((h // s, w // s) for s in self.strides)

    @property
    def num_feature_rows(self) -> int:
        """F of mc_ms_feat [bs, F, C]: cameras x sum of h*w over levels."""
        return self.num_cams * sum(h * w for h, w in self.feature_shapes)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> Sparse4DConfig:
        d = dict(d)
        for k in (
            "image_size",
            "class_names",
            "strides",
            "anchor_encoder_dims",
            "backbone_layers",
            "backbone_widths",
            "backbone_out_stages",
        ):
            if k in d:
                d[k] = tuple(d[k])
        if "fix_scale" in d:
            d["fix_scale"] = tuple(tuple(r) for r in d["fix_scale"])
        unknown = set(d) - {f.name for f in fields(cls)}
        if unknown:
            raise InputError("config", f"unknown field(s) {sorted(unknown)}")
        return cls(**d)


def _tiny() -> Sparse4DConfig:
    return Sparse4DConfig(
        name="tiny",
        image_size=(128, 352),
        embed_dims=128,
        num_groups=4,
        strides=(8, 16, 32),
        num_anchor=240,
        num_temp_instances=160,
        num_decoder=3,
        num_single_frame_decoder=1,
        anchor_encoder_dims=(64, 16, 16, 32),
        ffn_dims=512,
        num_heads=8,
        backbone_block="basic",
        backbone_layers=(2, 2, 2, 2),
        backbone_widths=(32, 64, 128, 256),
        backbone_out_stages=(1, 2, 3),
    )


def _micro() -> Sparse4DConfig:
    return Sparse4DConfig(
        name="micro",
        image_size=(64, 192),
        embed_dims=64,
        num_groups=4,
        strides=(8, 16, 32),
        num_anchor=48,
        num_temp_instances=32,
        num_decoder=3,
        num_single_frame_decoder=1,
        anchor_encoder_dims=(32, 8, 8, 16),
        ffn_dims=128,
        num_heads=4,
        backbone_block="basic",
        backbone_layers=(1, 1, 1, 1),
        backbone_widths=(16, 32, 64, 128),
        backbone_out_stages=(1, 2, 3),
    )


PRESETS = {"r50-256x704": Sparse4DConfig, "tiny": _tiny, "micro": _micro}
DEFAULT_PRESET = "r50-256x704"


def preset(name: str, **overrides) -> Sparse4DConfig:
    """The named preset (`PRESETS`), with field overrides (e.g. image_size, num_cams)."""
    if name not in PRESETS:
        raise InputError("config", f"expected one of {tuple(PRESETS)}, got {name!r}")
    cfg = PRESETS[name]()
    if overrides:
        d = cfg.to_dict()
        unknown = set(overrides) - set(d)
        if unknown:
            raise InputError("config overrides", f"unknown field(s) {sorted(unknown)}")
        d.update(overrides)
        cfg = Sparse4DConfig.from_dict(d)
    return cfg


def resolve_config(
    name: str | None = None, recorded: dict | None = None, image_size=None, num_cams: int | None = None
) -> Sparse4DConfig:
    """The model config of an export: the checkpoint's `recorded` config (a sparse4d-train
    checkpoint's), else the preset `name`, else the official default; image_size / num_cams
    override. A `name` that contradicts the recorded config is an error."""
    if recorded is not None:
        cfg = Sparse4DConfig.from_dict({**recorded, "deformable_impl": "custom"})
        if name is not None and name != cfg.name:
            raise InputError("--config", f"the checkpoint was trained with config {cfg.name!r}, got {name!r}")
    else:
        cfg = preset(name or DEFAULT_PRESET)
    overrides = {k: v for k, v in (("image_size", image_size), ("num_cams", num_cams)) if v is not None}
    if overrides:
        cfg = Sparse4DConfig.from_dict({**cfg.to_dict(), **overrides})
    return cfg
