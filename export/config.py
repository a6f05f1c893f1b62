"""The model configuration: one typed dataclass with the official R50 256x704 defaults.

Values are those of the official config `sparse4dv3_temporal_r50_1x8_bs6_256x704.py`
(spec §1). Image size, number of cameras, anchors, temporal instances and classes are
parameters, not constants.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

CLASS_NAMES = (
    "car", "truck", "construction_vehicle", "bus", "trailer",
    "barrier", "motorcycle", "bicycle", "pedestrian", "traffic_cone",
)

# The 7 fixed key points of SparseBox3DKeyPointsGenerator, as fractions of (w, l, h).
FIX_SCALE = (
    (0.0, 0.0, 0.0), (0.45, 0.0, 0.0), (-0.45, 0.0, 0.0),
    (0.0, 0.45, 0.0), (0.0, -0.45, 0.0), (0.0, 0.0, 0.45), (0.0, 0.0, -0.45),
)

# The deformable-aggregation implementations the head can use (spec §4.5, §7):
#   "op":          the registered torch op `sparse4d::deformable_aggregation`
#                  (CUDA-kernel semantics; exported as the custom ONNX node);
#   "grid_sample": F.grid_sample per level, as the official pure-torch path, which
#                  exports to standard ONNX ops.
DEFORMABLE_IMPLS = ("op", "grid_sample")


@dataclass(frozen=True)
class Sparse4DConfig:
    """Sparse4Dv3 (ResNet-50 + FPN + head) at inference."""

    image_size: tuple[int, int] = (256, 704)   # network input (H, W)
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
    deformable_impl: str = "op"
    strict_border: bool = True

    def __post_init__(self):
        h, w = self.image_size
        if not (isinstance(h, int) and isinstance(w, int)) or h <= 0 or w <= 0:
            raise ValueError(f"image_size: expected (H, W) positive ints, got {self.image_size!r}")
        s = max(self.strides)
        if h % s or w % s:
            raise ValueError(f"image_size: H and W must be divisible by {s} (the coarsest stride), got {h}x{w}")
        if self.num_cams < 1:
            raise ValueError(f"num_cams: expected >= 1, got {self.num_cams}")
        if len(self.class_names) != self.num_classes:
            raise ValueError(f"class_names: expected {self.num_classes} names, got {len(self.class_names)}")
        if not 0 < self.num_temp_instances < self.num_anchor:
            raise ValueError(f"num_temp_instances: expected in (0, num_anchor={self.num_anchor}), got {self.num_temp_instances}")
        if self.embed_dims % self.num_groups:
            raise ValueError(f"embed_dims={self.embed_dims} must be divisible by num_groups={self.num_groups}")
        if self.deformable_impl not in DEFORMABLE_IMPLS:
            raise ValueError(f"deformable_impl: expected one of {DEFORMABLE_IMPLS}, got {self.deformable_impl!r}")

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
    def from_dict(cls, d: dict) -> "Sparse4DConfig":
        d = dict(d)
        for k in ("image_size", "class_names", "strides", "anchor_encoder_dims"):
            if k in d:
                d[k] = tuple(d[k])
        if "fix_scale" in d:
            d["fix_scale"] = tuple(tuple(r) for r in d["fix_scale"])
        return cls(**d)
