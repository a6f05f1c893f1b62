"""The training loop of Sparse4Dv3 (docs/model.md#training): one iteration is

  sampler.step() -> B augmented frames (one per sequence slot; loaded ahead, see _SampleLoader)
  -> GridMask -> backbone + FPN ->
  depth branch -> head (instance bank of each slot, denoising groups) -> losses (summed) ->
  backward -> clip 25 -> AdamW -> LR for the next iteration (linear warm-up + cosine, per iteration)
  -> each slot's runtime InstanceBank caches the frame (detached), the dn groups are cached.

Instance bank: one `runtime.instance_bank.InstanceBank` per slot (numpy, the runtime's
projection, confidence decay and top-k); the head does the in-graph update. A slot that starts a
new group runs with mask False (as the official code does through |dt| > 2 s; forced here
because synthetic scenes may share timestamps), so its fresh instances are kept.

Initialisation (docs/model.md#initialisation-and-schedule): kaiming (torchvision) for the
backbone convs (no ImageNet weights here), Xavier for the FPN, Xavier for every >1-dim head
parameter except refine, DFA weights_fc = 0, cls bias -4.595, anchors by k-means over the
training GT. fix_scale policy: see TrainConfig.
"""

from __future__ import annotations

import math
import os
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from typing import Any, cast

import numpy as np
import torch
from torch import Tensor, nn

from runtime.atomic import atomic_path
from runtime.duplicates import class_distances
from runtime.errors import Sparse4DError
from runtime.instance_bank import InstanceBank, InstanceBankConfig, relative_pose, time_delta
from runtime.instance_bank import TemporalInputs as BankInputs

from ..backbone import flatten_feature_maps
from ..config import Sparse4DConfig
from ..head import DeformableFeatureAggregation, MultiheadAttention, Refinement, Scale, TemporalInputs
from ..model import Sparse4D
from .anchors import kmeans_anchors
from .data import NO_AUGMENT, AugmentConfig, TrainDataset, TrainSample
from .distributed import SINGLE, World, average_gradients, convert_batchnorm, gather_objects, mean_over_world
from .sampler import SequentialSlotSampler, split_groups

CHECKPOINT_FORMAT = "sparse4d-train"
CHECKPOINT_VERSION = 1
FIX_SCALE_POLICIES = ("config", "xavier")
BF16_SCOPES = ("off", "encoder", "all")


@dataclass(frozen=True)
class TrainConfig:
    """Training hyper-parameters (official values, docs/model.md#initialisation-and-schedule, unless the
    preset shrinks them).

    fix_scale_policy: "config" keeps the 7 fixed key points of the config (the design intent,
    docs/model.md#key-point-scales-from-the-checkpoint); "xavier" reproduces the official init bug
    (random, frozen).
    track_assignment: not in the official recipe (off by default). On a temporal frame, a
    propagated instance that the last layer matched to GT instance k at the previous frame, with
    a confidence >= track_threshold there (a detection that Algorithm 1 would give an id), is
    matched to k again in the temporal layers while k is in the frame, before the Hungarian
    step (``targets.match``), so the instance that tracks an object stays its positive.
    duplicate_negatives: not in the official recipe (0, off, by default). The weight of loss_dup
    (``losses.duplicate_negative_loss``): an unmatched query whose centre lies within the
    duplicate distance of a GT box of its class is pushed down without the focal loss's damping,
    so that a second box on an object learns to be a negative.
    """

    preset: str = "r50-256x704"
    num_slots: int = 6
    iters: int = 58600
    warmup_iters: int = 500
    lr: float = 6e-4
    weight_decay: float = 1e-3
    backbone_lr_mult: float = 0.5
    grad_clip: float = 25.0
    min_lr_ratio: float = 1e-3
    num_dn_groups: int = 5
    num_temp_dn_groups: int = 3
    max_dn_gt: int = 32
    depth_levels: int = 3
    gridmask_prob: float = 0.7
    skip_prob: float = 0.5
    reverse_prob: float = 0.1
    split_num: int = 2
    gt_range: float = 55.0
    fix_scale_policy: str = "config"
    quality_losses: bool = True
    track_assignment: bool = False
    track_threshold: float = InstanceBankConfig.tracking_threshold  # T of Algorithm 1, the runtime's default
    duplicate_negatives: float = 0.0
    bf16: str = "off"  # CPU bf16 autocast: "off", "encoder" (backbone + FPN) or "all" (the head too)
    checkpoint_every: int = 500
    keep_checkpoints: int = 3
    augment: AugmentConfig = field(default_factory=AugmentConfig)

    def __post_init__(self):
        if self.bf16 not in BF16_SCOPES:
            raise ValueError(f"bf16: expected one of {BF16_SCOPES}, got {self.bf16!r}")
        if self.fix_scale_policy not in FIX_SCALE_POLICIES:
            raise ValueError(f"fix_scale_policy: expected one of {FIX_SCALE_POLICIES}, got {self.fix_scale_policy!r}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        d = dict(d)
        aug = d.pop("augment", None)
        if aug is not None:
            kwargs: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in aug.items()}
            d["augment"] = AugmentConfig(**kwargs)
        return cls(**d)


TRAIN_PRESETS = {
    "r50-256x704": TrainConfig(),
    # The CPU recipe (docs/training.md#what-a-run-does): 2 slots, dn 3 groups / 2 temporal / 16 GT,
    # depth on the first 2 levels (strides 8, 16).
    "tiny": TrainConfig(
        preset="tiny",
        num_slots=2,
        iters=3000,
        warmup_iters=100,
        num_dn_groups=3,
        num_temp_dn_groups=2,
        max_dn_gt=16,
        depth_levels=2,
        checkpoint_every=100,
    ),
    "micro": TrainConfig(
        preset="micro",
        num_slots=2,
        iters=20,
        warmup_iters=2,
        num_dn_groups=3,
        num_temp_dn_groups=2,
        max_dn_gt=8,
        depth_levels=2,
        checkpoint_every=5,
    ),
}


def _to_dtype(v, dtype):
    """A head output (a tensor, None, or a list of them) in dtype."""
    if isinstance(v, list):
        return [_to_dtype(t, dtype) for t in v]
    return v.to(dtype) if isinstance(v, Tensor) and v.is_floating_point() else v


def overfit_config(tc: TrainConfig) -> TrainConfig:
    """The over-fit check's schedule (``sparse4d-train --overfit``, docs/training-overfit.md): the
    preset's warm-up, then a constant LR (no cosine), no image or BEV augmentation and no GridMask,
    so that one scene's frames are seen as they are and the model can learn them by heart."""
    return replace(
        tc,
        min_lr_ratio=1.0,
        gridmask_prob=0.0,
        augment=NO_AUGMENT,
    )


class DenseDepthNet(nn.Module):
    """Depth branch (docs/model.md#the-head-in-training): per level a 1x1 conv to 1 channel;
    depth = exp(conv(x)) · focal / 100."""

    def __init__(self, embed_dims: int, num_levels: int):
        super().__init__()
        self.depth_layers = nn.ModuleList(nn.Conv2d(embed_dims, 1, 1) for _ in range(num_levels))

    def forward(self, feature_maps: list[Tensor], focal: Tensor) -> list[Tensor]:
        """feature_maps: levels of [B*K, C, h, w]; focal [B*K] -> depths [B*K, 1, h, w]."""
        return [
            layer(x).exp() * focal[:, None, None, None] / 100.0 for layer, x in zip(self.depth_layers, feature_maps)
        ]


def lr_at(k: int, base: float, tc: TrainConfig) -> float:
    """LR of iteration k: cosine from base to base·min_lr_ratio over tc.iters, linear warm-up from 1/3."""
    floor = base * tc.min_lr_ratio
    lr = floor + 0.5 * (base - floor) * (1 + math.cos(math.pi * k / tc.iters))
    if k < tc.warmup_iters:
        lr *= 1 - (1 - k / tc.warmup_iters) * (2.0 / 3.0)
    return lr


def grid_mask(img: Tensor, rng: np.random.Generator, prob: float) -> Tensor:
    """GridMask (docs/model.md#data-and-augmentation) on img [B, K, 3, H, W]: one mask for the batch,
    stripes kept, squares zeroed.

    d ~ randint[2, d_max) with d_max = 255 · H / 256 (the official range scaled to the input height).
    """
    if rng.random() >= prob:
        return img
    h, w = img.shape[-2:]
    d_max = max(3, int(round(255 * h / 256)))
    d = int(rng.integers(2, d_max))
    length = min(max(int(d * 0.5 + 0.5), 1), d - 1)
    hh, ww = int(1.5 * h), int(1.5 * w)
    mask = np.ones((hh, ww), np.float32)
    st_h, st_w = int(rng.integers(d)), int(rng.integers(d))
    for i in range(hh // d):
        s = d * i + st_h
        mask[s : min(s + length, hh), :] = 0
    for i in range(ww // d):
        s = d * i + st_w
        mask[:, s : min(s + length, ww)] = 0
    mask = 1 - mask[(hh - h) // 2 : (hh - h) // 2 + h, (ww - w) // 2 : (ww - w) // 2 + w]
    return img * torch.from_numpy(np.ascontiguousarray(mask))


def init_weights(model: Sparse4D, depth: DenseDepthNet, anchors: np.ndarray, tc: TrainConfig, seed: int) -> None:
    """The init rules of docs/model.md#initialisation-and-schedule (deterministic for `seed`)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in model.img_backbone.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu", generator=g)
            elif isinstance(m, nn.BatchNorm2d):
                m.weight.fill_(1.0)
                m.bias.zero_()
        for m in model.img_neck.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.xavier_uniform_(m.weight, generator=g)
                assert m.bias is not None
                m.bias.zero_()
        for m in depth.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_uniform_(m.weight, a=math.sqrt(5), generator=g)
                assert m.bias is not None
                m.bias.zero_()
        head = model.head
        for m in head.modules():  # torch-default init of the remaining Linears, from the seeded generator
            if isinstance(m, nn.Linear):
                nn.init.kaiming_uniform_(m.weight, a=math.sqrt(5), generator=g)
                if m.bias is not None:
                    bound = 1 / math.sqrt(m.weight.shape[1])
                    m.bias.uniform_(-bound, bound, generator=g)
            elif isinstance(m, nn.LayerNorm):
                m.weight.fill_(1.0)
                m.bias.zero_()
        for op, layer in zip(head.order, head.layers):
            if op == "refine":
                continue
            for name, p in layer.named_parameters():
                if p.dim() > 1 and not (name.endswith("fix_scale") and tc.fix_scale_policy == "config"):
                    nn.init.xavier_uniform_(p, generator=g)
            if op in ("temp_gnn", "gnn"):
                attn = cast(MultiheadAttention, layer).attn
                cast(Tensor, attn.in_proj_bias).zero_()
                attn.out_proj.bias.zero_()
            if op == "deformable":
                dfa = cast(DeformableFeatureAggregation, layer)
                dfa.weights_fc.weight.zero_()
                dfa.weights_fc.bias.zero_()
                nn.init.xavier_uniform_(dfa.output_proj.weight, generator=g)
                dfa.output_proj.bias.zero_()
                nn.init.xavier_uniform_(dfa.kps_generator.learnable_fc.weight, generator=g)
                dfa.kps_generator.learnable_fc.bias.zero_()
        for op, layer in zip(head.order, head.layers):
            if op == "refine":
                refine = cast(Refinement, layer)
                cast(nn.Linear, refine.cls_layers[-1]).bias.fill_(-math.log((1 - 0.01) / 0.01))
                cast(Scale, refine.layers[-1]).scale.fill_(1.0)
        head.instance_bank.anchor.copy_(torch.from_numpy(anchors))
        head.instance_bank.instance_feature.zero_()


def param_groups(model: Sparse4D, depth: DenseDepthNet, tc: TrainConfig) -> list[dict]:
    """AdamW groups: `img_backbone` at lr x backbone_lr_mult, the rest at lr; wd on every parameter."""
    backbone = [p for p in model.img_backbone.parameters() if p.requires_grad]
    ids = {id(p) for p in backbone}
    rest = [p for p in list(model.parameters()) + list(depth.parameters()) if p.requires_grad and id(p) not in ids]
    return [
        {"params": backbone, "lr": tc.lr * tc.backbone_lr_mult, "base_lr": tc.lr * tc.backbone_lr_mult},
        {"params": rest, "lr": tc.lr, "base_lr": tc.lr},
    ]


def loss_families(losses: dict[str, Tensor]) -> dict[str, float]:
    """Sum of the per-layer terms by family: cls, box, cns, yns, cls_dn, box_dn, dup, depth."""
    out: dict[str, float] = {}
    for k, v in losses.items():
        fam = k[len("loss_") :]
        fam = fam.rsplit("_", 1)[0] if fam[-1].isdigit() else fam
        fam = {"dense_depth": "depth"}.get(fam, fam)
        out[fam] = out.get(fam, 0.0) + float(v.detach())
    return out


class TrainError(Sparse4DError, ValueError):
    """Bad training input (a checkpoint of another config, an unusable run folder): one line."""


def _np_to_torch(obj):
    """Nested numpy arrays -> tensors (so checkpoints load with torch.load(weights_only=True))."""
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind in "US":
            return {"__str_array__": obj.tolist()}
        return torch.from_numpy(obj.copy(order="C"))
    if isinstance(obj, dict):
        return {k: _np_to_torch(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_np_to_torch(v) for v in obj)
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def _torch_to_np(obj):
    if isinstance(obj, torch.Tensor):
        return obj.numpy().copy()
    if isinstance(obj, dict):
        if set(obj) == {"__str_array__"}:
            return np.array(obj["__str_array__"])
        return {k: _torch_to_np(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_torch_to_np(v) for v in obj)
    return obj


class Trainer:
    """One training run: model, depth branch, optimiser, sampler, per-slot banks, dn state.

    cfg: the model preset (its config is recorded in every checkpoint); tc: the training
    hyper-parameters; data: the TrainDataset; seed drives the init, k-means, sampler and all
    training randomness. world: this process's rank in data parallel training (export.train.
    distributed): it runs the global sampler of tc.num_slots slots and trains its own slots.
    """

    def __init__(
        self,
        cfg: Sparse4DConfig,
        tc: TrainConfig,
        data: TrainDataset,
        seed: int = 0,
        anchors: np.ndarray | None = None,
        world: World = SINGLE,
        prefetch: bool = True,
    ):
        from .targets import ClassRules

        if cfg.deformable_impl != "gridsample":
            # differentiable pure-torch path (docs/model.md#the-head-in-training)
            cfg = replace(cfg, deformable_impl="gridsample")
        self.cfg, self.tc, self.data, self.seed = cfg, tc, data, seed
        self.world = world
        self.slots = world.slots(tc.num_slots)  # this rank's global slot indices
        num_local = len(self.slots)
        torch.manual_seed(seed)
        self.model = Sparse4D(cfg)
        for m in self.model.modules():  # the strict-border grid_sample path, valid samples only
            if isinstance(m, DeformableFeatureAggregation):
                m.sparse_sampling = True
        self.depth = DenseDepthNet(cfg.embed_dims, min(tc.depth_levels, cfg.num_levels))
        if anchors is None:
            anchors = kmeans_anchors(data.all_gt_boxes(), cfg.num_anchor, seed=seed, max_range=tc.gt_range)
        init_weights(self.model, self.depth, anchors, tc, seed)
        if world.size > 1:  # BatchNorm statistics over every rank's images
            convert_batchnorm(self.model)
        # Channels-last convolutions: oneDNN runs the backbone and FPN steps ~15% faster on CPU.
        self.model.img_backbone.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
        self.model.img_neck.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
        self.model.train()
        self.depth.train()
        self.optimizer = torch.optim.AdamW(
            param_groups(self.model, self.depth, tc),
            lr=tc.lr,
            betas=(0.9, 0.999),
            eps=1e-8,
            weight_decay=tc.weight_decay,
            foreach=True,
        )
        groups = split_groups(data.scene_lengths, tc.split_num)
        self.sampler = SequentialSlotSampler(
            groups,
            tc.num_slots,
            seed=seed,
            skip_prob=tc.skip_prob,
            reverse_prob=tc.reverse_prob,
            augment=tc.augment.draw,
        )
        bank_cfg = InstanceBankConfig(
            num_anchor=cfg.num_anchor,
            num_temp_instances=cfg.num_temp_instances,
            embed_dims=cfg.embed_dims,
            num_output=min(300, cfg.num_anchor),
            tracking="official",
        )
        self.banks = [InstanceBank(bank_cfg) for _ in range(num_local)]
        # Track assignment: per slot, the GT instance id each cached instance was matched to
        # at the last layer of the previous frame (-1: none) [num_temp_instances].
        self.track_ids = [np.full(cfg.num_temp_instances, -1, np.int64) for _ in range(num_local)]
        self.rules = ClassRules.from_class_names(cfg.class_names)
        self.duplicate_negatives = (
            (tc.duplicate_negatives, torch.tensor(class_distances(cfg.class_names), dtype=torch.float64))
            if tc.duplicate_negatives > 0
            else None
        )
        self.dn = None
        if tc.num_dn_groups > 0:
            from .denoising import DenoisingSampler  # H7's module

            self.dn = DenoisingSampler(
                num_groups=tc.num_dn_groups, num_temp_groups=tc.num_temp_dn_groups, max_dn_gt=tc.max_dn_gt
            )
        self.loader = _SampleLoader(data, self.sampler, self.slots, prefetch)
        # dn noise and group draws (each rank its own stream; rank 0 that of a single process)
        self.generator = torch.Generator().manual_seed(seed + 1 + 7919 * world.rank)
        self.np_rng = np.random.default_rng(seed + 2)  # GridMask
        self.iteration = 0
        h, w = cfg.image_size
        self.image_wh = (
            torch.tensor([w, h], dtype=torch.get_default_dtype()).expand(num_local, cfg.num_cams, 2).contiguous()
        )
        self._set_lr()

    # -- one iteration ----------------------------------------------------------------------

    def _set_lr(self) -> None:
        for g in self.optimizer.param_groups:
            g["lr"] = lr_at(self.iteration, g["base_lr"], self.tc)

    def _temporal(self, samples: list[TrainSample], new_group: list[bool]):
        """Per-slot bank.get, batched: TemporalInputs (torch) or None on the very first iteration,
        the raw per-slot bank outputs, the time intervals [B] and the masks [B] bool."""
        raw = [
            bank.get(s.timestamp, s.lidar2global) if bank.has_cache else None for bank, s in zip(self.banks, samples)
        ]
        dflt = np.float32(self.cfg.default_time_interval)
        if all(r is None for r in raw):
            return None, raw, torch.full((len(samples),), float(dflt)), torch.zeros(len(samples), dtype=torch.bool)
        if any(r is None for r in raw):
            raise RuntimeError("instance banks out of step: some slots have a cache and others not")
        got = cast(list[BankInputs], raw)
        mask = np.array([bool(r.mask[0]) and not ng for r, ng in zip(got, new_group)])
        interval = np.array([r.time_interval[0] if m else dflt for r, m in zip(got, mask)], np.float32)
        temporal = TemporalInputs(
            cached_feature=torch.from_numpy(np.concatenate([r.cached_feature for r in got])),
            cached_anchor=torch.from_numpy(np.concatenate([r.cached_anchor for r in got])),
            mask=torch.from_numpy(mask),
        )
        return temporal, raw, torch.from_numpy(interval), torch.from_numpy(mask)

    def track_pairs(self, samples: list[TrainSample], mask: Tensor) -> list[tuple[np.ndarray, np.ndarray] | None]:
        """Per slot, the (query, GT) pairs of the track assignment: cached instance s (query s of
        the temporal layers) with the GT whose instance id it was matched to at the previous
        frame, if that GT is in this frame; None where the slot has no temporal input."""
        pairs: list[tuple[np.ndarray, np.ndarray] | None] = []
        for b, s in enumerate(samples):
            if not bool(mask[b]):
                pairs.append(None)
                continue
            ids = self.track_ids[b]
            where = {int(k): j for j, k in enumerate(s.gt_ids)}
            q = [i for i, k in enumerate(ids) if k >= 0 and int(k) in where]
            pairs.append((np.array(q, np.int64), np.array([where[int(ids[i])] for i in q], np.int64)))
        return pairs

    def step(self) -> dict[str, float]:
        """Run one iteration; returns the loss families, the total and the LR."""
        from .losses import dense_depth_loss, sparse4d_losses
        from .targets import encode_box_target

        cfg, tc = self.cfg, self.tc
        t0 = time.perf_counter()
        picks, samples = self.loader.step()
        t_data = time.perf_counter() - t0  # with prefetch: the wait for the frames loaded ahead
        B = len(samples)
        dtype = self.image_wh.dtype  # float32; float64 under torch.set_default_dtype (the DDP test)
        img = torch.from_numpy(np.stack([s.img for s in samples])).to(dtype)
        img = grid_mask(img, self.np_rng, tc.gridmask_prob)
        proj = torch.from_numpy(np.stack([s.projection_mat for s in samples])).to(dtype)
        gt_boxes = [torch.from_numpy(s.gt_boxes).to(dtype) for s in samples]
        gt_labels = [torch.from_numpy(s.gt_labels) for s in samples]
        gt_ids = [torch.from_numpy(s.gt_ids) for s in samples]
        gt_code = [encode_box_target(b) for b in gt_boxes]

        temporal, raw, interval, mask = self._temporal(samples, [p.new_group for p in picks])
        interval = interval.to(dtype)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=tc.bf16 != "off"):
            maps = self.model.feature_maps(img)  # L x [B, K, C, h, w]
        maps = [m.to(dtype) for m in maps]  # the depth branch and the head take fp32 maps (bf16: "all" re-casts)
        feat = flatten_feature_maps(maps)
        nd = len(self.depth.depth_layers)
        focal = torch.from_numpy(np.stack([s.focal for s in samples])).reshape(-1).to(dtype)
        depth_pred = self.depth([m.flatten(0, 1) for m in maps[:nd]], focal)

        dn = self.dn_queries(gt_labels, gt_code, gt_ids, samples, raw, mask)
        if self.world.size > 1 and mean_over_world(float(dn is None)) > 0:
            dn = None  # a rank without GT has no dn groups: every rank skips them (same collectives)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=tc.bf16 == "all"):
            out = self.model.head(
                feat,
                proj,
                self.image_wh[:B],
                interval,
                temporal,
                dn_anchor=None if dn is None else dn.anchor,
                attn_mask=None if dn is None else dn.attn_mask,
                after_first_refine=None if dn is None else dn.after_first_refine,
                all_layers=True,
            )
        if tc.bf16 == "all":  # the losses, the matching and the banks in fp32
            out = {k: _to_dtype(v, dtype) for k, v in out.items()}
        layer_targets: list = []
        losses = sparse4d_losses(
            out["predictions"],
            out["classifications"],
            out["qualities"],
            gt_labels,
            gt_code,
            num_queries=cfg.num_anchor,
            dn=None if dn is None else dn.targets,
            dn_temporal=None if dn is None else dn.temporal_targets,
            rules=self.rules,
            track_pairs=self.track_pairs(samples, mask) if tc.track_assignment else None,
            first_temporal_layer=cfg.num_single_frame_decoder,
            targets_out=layer_targets,
            duplicate_negatives=self.duplicate_negatives,
        )
        if not tc.quality_losses:  # ablation: no centerness / yawness supervision
            losses = {k: v for k, v in losses.items() if not k.startswith(("loss_cns_", "loss_yns_"))}
        if nd and samples[0].depth:
            gts = [torch.from_numpy(np.stack([s.depth[i] for s in samples])) for i in range(nd)]
            losses["loss_dense_depth"] = dense_depth_loss(depth_pred, gts)
        total = cast(Tensor, sum(losses.values()))  # losses is never empty
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        if self.world.size > 1:  # the gradient of the mean over the ranks (DDP's averaging)
            average_gradients([p for g in self.optimizer.param_groups for p in g["params"]])
        params = [p for g in self.optimizer.param_groups for p in g["params"] if p.grad is not None]
        grad_norm = float(torch.nn.utils.clip_grad_norm_(params, tc.grad_clip))
        if math.isfinite(grad_norm):
            self.optimizer.step()
        # caches for the next iteration (detached)
        n = cfg.num_anchor
        with torch.no_grad():
            f_all, a_all = out["instance_feature"].detach().float(), out["anchor"].detach().float()
            cls_last, q_last = out["classifications"][-1].detach().float(), out["qualities"][-1].detach().float()
            last_gt = layer_targets[-1].gt_index  # [B, N], the last layer's matches
            for b, (bank, s) in enumerate(zip(self.banks, samples)):
                committed = bank.commit(
                    s.timestamp,
                    s.lidar2global,
                    raw[b],
                    instance_feature=f_all[b : b + 1, :n].numpy(),
                    anchor=a_all[b : b + 1, :n].numpy(),
                    classification=cls_last[b : b + 1, :n].numpy(),
                    quality=q_last[b : b + 1, :n].numpy(),
                )
                if tc.track_assignment:
                    gi = last_gt[b].numpy()
                    confident = torch.sigmoid(cls_last[b, :n].max(-1).values).numpy() >= tc.track_threshold
                    tracked = (gi >= 0) & confident
                    matched_id = np.where(tracked, s.gt_ids[np.maximum(gi, 0)] if s.gt_ids.size else -1, -1)
                    self.track_ids[b] = matched_id[committed.cache_index].astype(np.int64)
            if dn is not None:
                self.dn_cache(f_all[:, n:], a_all[:, n:], dn, samples)
        self.iteration += 1
        self._set_lr()
        fam = loss_families(losses)
        fam["total"] = float(total.detach())
        if self.world.size > 1:  # the log shows the mean over the ranks
            keys = sorted(fam)
            vals = torch.tensor([fam[k] for k in keys], dtype=torch.float64)
            torch.distributed.all_reduce(vals)
            fam = {k: float(v) / self.world.size for k, v in zip(keys, vals)}
        fam["lr"] = self.optimizer.param_groups[1]["lr"]
        fam["grad_norm"] = grad_norm
        fam["num_gt"] = float(sum(len(b) for b in gt_boxes))
        fam["temporal"] = float(mask.float().mean())
        fam["data_s"] = t_data
        fam["step_s"] = time.perf_counter() - t0
        self.last_losses = {k: float(v.detach()) for k, v in losses.items()}
        return fam

    def close(self) -> None:
        """Stop the loader's thread (a pending load finishes first)."""
        self.loader.close()

    # -- checkpoints -------------------------------------------------------------------------

    def model_state_dict(self) -> dict[str, Tensor]:
        """The official key layout: img_backbone.*, img_neck.*, head.*, depth_branch.* (training only)."""
        sd = {k: v.detach().clone() for k, v in self.model.state_dict().items()}
        sd.update({f"depth_branch.{k}": v.detach().clone() for k, v in self.depth.state_dict().items()})
        return sd

    def checkpoint(self) -> dict:
        """Everything --resume needs to continue bit for bit, plus what sparse4d-export reads
        (`state_dict`, `config`). In data parallel training every rank must call it (the banks,
        track ids, dn caches and dn generators of all ranks are gathered); banks and track ids
        are stored per global slot, so any world size that divides the slots can resume."""
        banks = [b for part in gather_objects([_np_to_torch(b.state_dict()) for b in self.banks]) for b in part]
        track = [t for part in gather_objects([torch.from_numpy(t.copy()) for t in self.track_ids]) for t in part]
        dn_ranks = gather_objects(None if self.dn is None else _np_to_torch(self.dn.state_dict()))
        gen_ranks = gather_objects(self.generator.get_state())
        return {
            "format": CHECKPOINT_FORMAT,
            "version": CHECKPOINT_VERSION,
            "config": replace(self.cfg, deformable_impl="custom").to_dict(),
            "train_config": self.tc.to_dict(),
            "seed": self.seed,
            "iteration": self.iteration,
            "state_dict": self.model_state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "rng": {
                "torch": torch.get_rng_state(),
                "generator": gen_ranks[0],
                "generator_ranks": gen_ranks,
                "numpy": _np_to_torch(self.np_rng.bit_generator.state),
            },
            "sampler": _np_to_torch(self.sampler.state_dict()),
            "banks": banks,
            "track_ids": track,
            "dn": dn_ranks[0],
            "dn_ranks": dn_ranks,
            "world_size": self.world.size,
        }

    def save(self, path) -> None:
        """Atomic write (runtime.atomic: tmp file + os.replace); every rank calls it, rank 0 writes."""
        ckpt = self.checkpoint()
        if self.world.is_main:
            with atomic_path(path) as tmp:
                torch.save(ckpt, tmp)

    def load(self, ckpt: dict) -> None:
        """Restore a `checkpoint()` of the same config (TrainError naming the field otherwise)."""
        if ckpt.get("weights_only"):
            raise TrainError(
                "checkpoint: weights only (no optimizer or sampler state): start from it with --init, not --resume"
            )
        check_same_config(ckpt, self.cfg)
        sd = ckpt["state_dict"]
        self.model.load_state_dict({k: v for k, v in sd.items() if not k.startswith("depth_branch.")})
        self.depth.load_state_dict(
            {k[len("depth_branch.") :]: v for k, v in sd.items() if k.startswith("depth_branch.")}
        )
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.iteration = int(ckpt["iteration"])
        torch.set_rng_state(ckpt["rng"]["torch"])
        same_world = int(ckpt.get("world_size", 1)) == self.world.size
        gens = ckpt["rng"].get("generator_ranks") or [ckpt["rng"]["generator"]]
        if same_world or self.world.is_main:
            self.generator.set_state(gens[self.world.rank] if same_world else gens[0])
        self.np_rng.bit_generator.state = _torch_to_np(ckpt["rng"]["numpy"])
        self.sampler.load_state_dict(_torch_to_np(ckpt["sampler"]))
        if len(ckpt["banks"]) != self.tc.num_slots:
            raise TrainError(f"checkpoint: expected {self.tc.num_slots} slot banks, got {len(ckpt['banks'])}")
        for bank, st in zip(self.banks, ckpt["banks"][self.slots.start : self.slots.stop]):
            bank.load_state_dict(_torch_to_np(st))
        track = ckpt.get("track_ids", [])  # absent in checkpoints of older runs
        for b, t in enumerate(track[self.slots.start : self.slots.stop]):
            self.track_ids[b] = t.numpy().astype(np.int64).copy()
        # the dn cache spans a rank's slots: kept at the same world size, else dropped (the
        # temporal dn groups restart, as at a new group)
        dn_state = (ckpt.get("dn_ranks") or [ckpt.get("dn")])[self.world.rank] if same_world else None
        if self.dn is not None and dn_state is not None:
            self.dn.load_state_dict(_torch_to_np(dn_state))
        self._set_lr()

    # -- denoising glue ----------------------------------------------------------------------

    def dn_queries(self, gt_labels, gt_code, gt_ids, samples, raw, mask) -> _DnFrame | None:
        """This frame's dn groups (docs/model.md#denoising): the cache projected into each slot's frame first (the
        runtime's relative_pose / time_delta / project_anchors), then fresh noisy groups."""
        if self.dn is None:
            return None
        prev2cur: list[np.ndarray | None] = []
        dts: list[float | None] = []
        for bank, s in zip(self.banks, samples):
            if bank.has_cache:
                st = bank.state_dict()
                prev2cur.append(relative_pose(s.lidar2global, st["lidar2global"]))
                dts.append(float(time_delta(s.timestamp, float(st["timestamp"]))))  # float32-exact
            else:
                prev2cur.append(None)
                dts.append(None)
        self.dn.project_cache(prev2cur, dts)
        batch = self.dn.get_dn_anchors(gt_labels, gt_code, gt_ids, self.generator)
        if batch is None:
            return None
        return _DnFrame(self.dn, batch, self.cfg.num_anchor, None if all(r is None for r in raw) else mask)

    def dn_cache(self, f_dn: Tensor, a_dn: Tensor, frame: _DnFrame, samples) -> None:
        assert self.dn is not None  # a _DnFrame exists only with a sampler
        self.dn.cache_dn(frame.batch, frame.temporal_targets, f_dn, a_dn, self.generator)


class _SampleLoader:
    """The frames of each iteration, the next iteration's loaded ahead in one thread.

    With prefetch, load(picks) returns this iteration's samples and then starts loading the
    next iteration's: it peeks at the sampler's next step (state saved and restored, so the
    sampler, its checkpoints and --resume are unchanged) and loads those frames in a thread
    while the model trains. JPEG decoding and OpenCV release the GIL, so on a spare core the
    loading leaves the step. The step uses the loaded frames only when the sampler's picks
    equal the ones peeked (always, unless someone else moved the sampler), else it loads them
    itself; a loading error is raised in the step. The thread never loads while the step does
    (load waits for it first), so TrainDataset needs no locks, and the samples are the same
    with or without prefetch, bit for bit.
    """

    def __init__(self, data: TrainDataset, sampler: SequentialSlotSampler, slots: range, prefetch: bool):
        self.data, self.sampler, self.slots = data, sampler, slots
        self.pool = ThreadPoolExecutor(1, thread_name_prefix="sparse4d-data") if prefetch else None
        self.pending: tuple[list, Future] | None = None

    def _picks(self) -> list:
        """The sampler's next step, this process's slots."""
        return self.sampler.step()[self.slots.start : self.slots.stop]

    def _load_all(self, keys: list) -> list[TrainSample]:
        return [self.data.load(index, aug) for index, aug in keys]

    def step(self) -> tuple[list, list[TrainSample]]:
        """One iteration: the sampler's picks and their samples."""
        picks = self._picks()
        return picks, self.load(picks)

    def wait(self) -> None:
        """Finish the pending load (its frames stay for the next step; its error is raised there)."""
        if self.pending is not None:
            self.pending[1].exception()

    def load(self, picks: list) -> list[TrainSample]:
        keys = [(p.index, p.aug) for p in picks]
        pending, self.pending = self.pending, None
        samples = None
        if pending is not None:
            ahead = pending[1].result()  # waited for even when unused: no two loads at once
            if pending[0] == keys:
                samples = ahead
        if samples is None:
            samples = self._load_all(keys)
        if self.pool is not None:
            state = self.sampler.state_dict()
            nxt = [(p.index, p.aug) for p in self._picks()]
            self.sampler.load_state_dict(state)
            self.pending = (nxt, self.pool.submit(self._load_all, nxt))
        return samples

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)
            self.pool, self.pending = None, None


class _DnFrame:
    """The dn state of one frame, as the head needs it: anchor, attn_mask, after_first_refine."""

    def __init__(self, sampler, batch, num_anchor: int, mask: Tensor | None):
        self.sampler, self.batch, self.mask = sampler, batch, mask
        self.anchor = batch.anchor
        self.attn_mask = batch.attn_mask(num_anchor)
        self.targets = batch.targets
        self.temporal_targets = batch.targets

    def after_first_refine(self, f: Tensor, a: Tensor):
        f, a, self.temporal_targets = self.sampler.update_dn(f, a, self.batch, self.mask)
        return f, a


def check_same_config(ckpt: dict, cfg: Sparse4DConfig) -> None:
    """TrainError unless the checkpoint's model config equals cfg (ignoring deformable_impl)."""
    got = ckpt.get("config")
    if not isinstance(got, dict):
        raise TrainError("checkpoint: no 'config' record (not written by sparse4d-train)")
    want = replace(cfg, deformable_impl="custom").to_dict()
    got = Sparse4DConfig.from_dict({**got, "deformable_impl": "custom"}).to_dict()
    diff = [k for k in want if want[k] != got.get(k)]
    if diff:
        k = diff[0]
        raise TrainError(
            f"checkpoint: config {got.get('name')!r} does not match {cfg.name!r}: "
            f"{k} expected {want[k]!r}, got {got.get(k)!r}"
        )


def read_checkpoint(path) -> dict:
    """A sparse4d-train checkpoint (TrainError if it is not one)."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise TrainError(f"checkpoint: no such file {path!r}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - re-raised as one line
        raise TrainError(f"checkpoint: cannot read {path!r} ({exc.__class__.__name__})") from exc
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise TrainError(f"checkpoint: {path!r} is not a {CHECKPOINT_FORMAT} checkpoint")
    return ckpt
