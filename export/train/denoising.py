"""Temporal instance denoising of Sparse4Dv3 (docs/model.md#denoising; its losses: docs/model.md#losses).

Per frame, with G = ``num_groups``, Gt = ``num_temp_groups``, M = the batch's padded GT count
(at most ``max_dn_gt``) and R = 2M rows per group, D = G·R dn queries are appended after the N
learnable ones::

    dn = sampler.get_dn_anchors(gt_labels, gt_code, gt_ids, generator)   # None without GT
    attn_mask = dn.attn_mask(N)                                         # [N+D, N+D], True = may NOT attend
    ...head layer 1 on cat(anchors, dn.anchor), cat(zeros features)...
    f, a, dn_temporal = sampler.update_dn(f, a, dn, bank_mask)           # right after the first refine
    ...layers 2..L...
    losses: layer 0 on dn.targets, layers 1.. on dn_temporal (losses.sparse4d_losses)
    sampler.cache_dn(dn, dn_temporal, f[:, N:], a[:, N:], generator)     # final-layer dn rows, detached
    next frame: sampler.project_cache(prev2cur, dt)                      # the runtime's project_anchors

Row layout per sample, group-major: [g0: M positive rows, M negative rows | g1: ... | ...].
Labels: 0..C-1 a class, -1 padding (or, after re-targeting, an object that vanished), -3 an
unmatched dn row (a negative). ``valid`` rows take part in the loss: label >= 0, or -3 with a
real source GT. Row k and row M+k of a group have GT k as their source.

Noise is added in the encoded box space: positives gt + σ U(-1, 1), negatives
gt + σ s U(1, 2) with a random sign s per element, σ = (2, 2, 2, 0.5 x 7); sin and cos are
noised separately and not renormalised; vz is 0. Which rows are positive is decided by a
per-group Hungarian matching with the box-only cost 0.25 Σ w |anchor - gt|,
w = (2, 2, 2, 0.5, 0.5, 0.5, 0, 0, 0, 0), padded GT columns included (docs/model.md#denoising).

All randomness comes from the ``torch.Generator`` passed in (CPU), so a run is reproducible.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from torch import Tensor

from runtime.instance_bank import project_anchors

from .targets import CODE_DIM, REG_COST_WEIGHTS, box_cost

ANCHOR_DIM = 11
DN_NOISE_SCALE = (2.0, 2.0, 2.0, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5)
LABEL_PAD = -1  # padding GT / vanished object: a valid-or-not background target
LABEL_UNMATCHED = -3  # a dn row the per-group matching left unmatched: a negative


@dataclass
class DnTargets:
    """Targets of the D dn rows of every sample.

    cls_target [B, D] int64 (0..C-1, -1, -3); box_target [B, D, 10]; valid [B, D] bool
    (rows with a loss); ids [B, D] int64 (GT instance id, -1 none).
    """

    cls_target: Tensor
    box_target: Tensor
    valid: Tensor
    ids: Tensor


@dataclass
class DnBatch:
    """The dn queries of one frame: anchor [B, D, 11] (noisy GT codes, vz = 0), their fresh
    targets, and the layout (D = num_groups x rows_per_group, rows_per_group = 2 num_gt)."""

    anchor: Tensor
    targets: DnTargets
    num_groups: int
    num_gt: int
    has_ids: bool

    @property
    def rows_per_group(self) -> int:
        return 2 * self.num_gt

    @property
    def num_rows(self) -> int:
        return self.num_groups * self.rows_per_group

    def attn_mask(self, num_queries: int) -> Tensor:
        """[N+D, N+D] bool, True = may NOT attend: normal <-> normal allowed, normal <-> dn
        forbidden both ways, dn -> dn only inside its own group (padding rows included)."""
        return attention_mask(num_queries, self.num_groups, self.rows_per_group, self.anchor.device)


def attention_mask(num_queries: int, num_groups: int, rows_per_group: int, device=None) -> Tensor:
    """The attention mask (docs/model.md#denoising) for N = ``num_queries`` normal queries followed by
    G groups of R rows."""
    group = torch.cat(
        [
            torch.full((num_queries,), -1, dtype=torch.int64, device=device),
            torch.arange(num_groups, device=device).repeat_interleave(rows_per_group),
        ]
    )
    return group[:, None] != group[None, :]


@dataclass
class DnCache:
    """The Gt temporal groups carried to the next frame, detached.

    feature [B, Gt, R', C]; anchor [B, Gt, R', 11] (projected into the current frame by
    ``project_cache``); cls_target, valid, ids [B, Gt, R'].
    """

    feature: Tensor
    anchor: Tensor
    cls_target: Tensor
    valid: Tensor
    ids: Tensor

    @property
    def batch_size(self) -> int:
        return self.feature.shape[0]


class DenoisingSampler:
    """Builds the dn groups of each frame and carries Gt of them to the next (TGT
    ``get_dn_anchors`` / ``update_dn`` / ``cache_dn``).

    num_groups: G >= 1; num_temp_groups: Gt in [0, G] (0 disables temporal dn; the official
    -1 is accepted as 0); max_dn_gt: GT kept per sample (the first ones, in annotation order);
    noise_scale: σ, 10 values in the box code space.
    """

    def __init__(
        self,
        num_groups: int = 5,
        num_temp_groups: int = 3,
        max_dn_gt: int = 32,
        noise_scale: Sequence[float] = DN_NOISE_SCALE,
    ):
        num_temp_groups = max(num_temp_groups, 0)
        if num_groups < 1:
            raise ValueError(f"num_groups: expected >= 1, got {num_groups}")
        if num_temp_groups > num_groups:
            raise ValueError(f"num_temp_groups: expected <= num_groups={num_groups}, got {num_temp_groups}")
        if max_dn_gt < 1:
            raise ValueError(f"max_dn_gt: expected >= 1, got {max_dn_gt}")
        if len(noise_scale) != CODE_DIM:
            raise ValueError(f"noise_scale: expected {CODE_DIM} values, got {len(noise_scale)}")
        self.num_groups = num_groups
        self.num_temp_groups = num_temp_groups
        self.max_dn_gt = max_dn_gt
        self.noise_scale = tuple(float(s) for s in noise_scale)
        self.cache: DnCache | None = None

    # -- fresh groups ---------------------------------------------------------------------
    def get_dn_anchors(
        self,
        gt_labels: Sequence[Tensor],
        gt_code: Sequence[Tensor],
        gt_ids: Sequence[Tensor] | None,
        generator: torch.Generator,
    ) -> DnBatch | None:
        """Noisy GT groups and their targets (docs/model.md#denoising).

        gt_labels: B tensors [Ng_b] int64; gt_code: B tensors [Ng_b, 10] (``encode_box_target``);
        gt_ids: B tensors [Ng_b] int64 of stable instance ids, or None (then no temporal dn);
        generator: a CPU torch.Generator. Returns None when no sample has GT.
        """
        B = len(gt_labels)
        if len(gt_code) != B or (gt_ids is not None and len(gt_ids) != B):
            raise ValueError(
                f"get_dn_anchors: expected {B} per-sample gt_code and gt_ids, got {len(gt_code)} and "
                f"{None if gt_ids is None else len(gt_ids)}"
            )
        for b in range(B):
            n = gt_labels[b].shape[0]
            if (
                gt_labels[b].ndim != 1
                or gt_code[b].shape != (n, CODE_DIM)
                or (gt_ids is not None and gt_ids[b].shape != (n,))
            ):
                raise ValueError(
                    f"gt[{b}]: expected labels [Ng], code [Ng, {CODE_DIM}], ids [Ng], got "
                    f"{tuple(gt_labels[b].shape)}, {tuple(gt_code[b].shape)}, "
                    f"{None if gt_ids is None else tuple(gt_ids[b].shape)}"
                )
        kept = [min(int(gt_labels[b].shape[0]), self.max_dn_gt) for b in range(B)]
        M = max(kept, default=0)
        if M == 0:
            return None
        G, R = self.num_groups, 2 * M
        device = gt_code[0].device
        code = torch.zeros(B, M, CODE_DIM)
        labels = torch.full((B, M), LABEL_PAD, dtype=torch.int64)
        ids = torch.full((B, M), -1, dtype=torch.int64)
        real = torch.zeros(B, M, dtype=torch.bool)
        for b in range(B):
            k = kept[b]
            code[b, :k] = torch.nan_to_num(gt_code[b][:k].detach().float().cpu())
            labels[b, :k] = gt_labels[b][:k].cpu()
            if gt_ids is not None:
                ids[b, :k] = gt_ids[b][:k].cpu()
            real[b, :k] = True
        sigma = torch.tensor(self.noise_scale)
        gt = code.expand(G, B, M, CODE_DIM)
        pos = gt + sigma * (torch.rand(G, B, M, CODE_DIM, generator=generator) * 2 - 1)
        magnitude = torch.rand(G, B, M, CODE_DIM, generator=generator) + 1
        sign = torch.where(torch.rand(G, B, M, CODE_DIM, generator=generator) > 0.5, 1.0, -1.0)
        neg = gt + sigma * sign * magnitude
        anchor = torch.cat([pos, neg], dim=2)  # [G, B, R, 10]

        cls_t = torch.full((G, B, R), LABEL_UNMATCHED, dtype=torch.int64)
        box_t = torch.zeros(G, B, R, CODE_DIM)
        id_t = torch.full((G, B, R), -1, dtype=torch.int64)
        w = torch.tensor(REG_COST_WEIGHTS)
        for g in range(G):
            for b in range(B):
                cost = box_cost(anchor[g, b], code[b], w).double().numpy()  # [R, M], pads included
                rows, cols = (torch.from_numpy(x.astype(np.int64)) for x in linear_sum_assignment(cost))
                cls_t[g, b, rows] = labels[b, cols]
                box_t[g, b, rows] = code[b, cols]
                id_t[g, b, rows] = ids[b, cols]
        source_real = real.repeat(1, 2)[None]  # row k and M+k <- GT k
        valid = (cls_t >= 0) | ((cls_t == LABEL_UNMATCHED) & source_real)

        def per_sample(x: Tensor) -> Tensor:  # [G, B, R, ...] -> [B, G*R, ...]
            return x.transpose(0, 1).reshape(B, G * R, *x.shape[3:]).to(device)

        anchor11 = torch.cat([anchor, torch.zeros(G, B, R, ANCHOR_DIM - CODE_DIM)], dim=-1)
        targets = DnTargets(per_sample(cls_t), per_sample(box_t), per_sample(valid), per_sample(id_t))
        return DnBatch(per_sample(anchor11), targets, G, M, has_ids=gt_ids is not None)

    # -- temporal groups ------------------------------------------------------------------
    def _check_cache(self, batch_size: int) -> DnCache | None:
        if self.cache is not None and self.cache.batch_size != batch_size:
            self.cache = None  # batch size changed: drop
        return self.cache

    def project_cache(self, prev2cur: Sequence[np.ndarray | None], dt: Sequence[float | None]) -> None:
        """Move the cached dn anchors into the current frame with the runtime's
        ``project_anchors`` (the official sin/cos swap included), per sample, whatever the mask.

        prev2cur: B float32 [4, 4] (previous lidar -> current lidar, ``relative_pose``) or None
        (sample without a previous frame: left as it is); dt: B float32 seconds (``time_delta``).
        """
        cache = self._check_cache(len(prev2cur))
        if cache is None:
            return
        if len(dt) != len(prev2cur):
            raise ValueError(f"dt: expected {len(prev2cur)} values, got {len(dt)}")
        B, Gt, Rc, _ = cache.anchor.shape
        rows = []
        for b in range(B):
            a = cache.anchor[b]
            if prev2cur[b] is not None:
                moved = project_anchors(
                    a.reshape(Gt * Rc, ANCHOR_DIM).cpu().numpy().astype(np.float32),
                    np.asarray(prev2cur[b], dtype=np.float32),
                    np.float32(dt[b]),
                )
                a = torch.from_numpy(moved).reshape(Gt, Rc, ANCHOR_DIM).to(a)
            rows.append(a)
        cache.anchor = torch.stack(rows)

    def update_dn(
        self, feature: Tensor, anchor: Tensor, dn: DnBatch, mask: Tensor | None
    ) -> tuple[Tensor, Tensor, DnTargets]:
        """Substitute the cached groups for fresh groups 0..Gt-1 after layer 1 (docs/model.md#denoising).

        feature [B, N+D, C], anchor [B, N+D, 11] after the first refine (and the bank update);
        dn: this frame's ``get_dn_anchors``; mask [B] bool (the bank's |Δt| <= 2 s) or None
        (bank just reset: the cache is dropped). Returns (feature, anchor, temporal targets);
        unchanged inputs and ``dn.targets`` where nothing is substituted.
        """
        B, total, C = feature.shape
        D, G, R, Gt = dn.num_rows, dn.num_groups, dn.rows_per_group, self.num_temp_groups
        if anchor.shape != (B, total, ANCHOR_DIM) or total < D:
            raise ValueError(
                f"update_dn: expected anchor [{B}, {total}, {ANCHOR_DIM}] with >= {D} dn rows, "
                f"got {tuple(anchor.shape)}"
            )
        if mask is None:
            self.cache = None
        cache = self._check_cache(B)
        if cache is None or Gt == 0 or not dn.has_ids:
            return feature, anchor, dn.targets
        N = total - D
        assert mask is not None  # a None mask dropped the cache above
        t = dn.targets
        cur_ids = t.ids.reshape(B, G, R)[:, :Gt]  # [B, Gt, R]
        cur_box = t.box_target.reshape(B, G, R, CODE_DIM)[:, :Gt]
        hit = (cache.ids.to(cur_ids.device)[..., :, None] == cur_ids[..., None, :]).to(cur_box.dtype)  # [B, Gt, R', R]
        box_tmp = torch.einsum("bgij,bgjd->bgid", hit, cur_box)  # sum of matched targets
        cached_cls = cache.cls_target.to(cur_ids.device)
        cls_tmp = torch.where(hit.sum(-1) > 0, cached_cls, torch.full_like(cached_cls, LABEL_PAD))
        dev = feature.device
        temporal = [
            cache.feature.to(feature),
            cache.anchor.to(anchor),
            cls_tmp.to(dev),
            box_tmp.to(dev),
            cache.valid.to(dev),
            cache.ids.to(dev),
        ]
        temporal = [_fit_rows(x, R) for x in temporal]  # R' -> R
        m = mask.to(device=feature.device, dtype=torch.bool)
        fresh = [
            feature[:, N:].reshape(B, G, R, C),
            anchor[:, N:].reshape(B, G, R, ANCHOR_DIM),
            t.cls_target.reshape(B, G, R),
            t.box_target.reshape(B, G, R, CODE_DIM),
            t.valid.reshape(B, G, R),
            t.ids.reshape(B, G, R),
        ]
        merged = []
        for new, old in zip(temporal, fresh):
            sel = torch.where(m.reshape(B, *([1] * (new.ndim - 1))), new, old[:, :Gt])
            merged.append(torch.cat([sel, old[:, Gt:]], dim=1).reshape(B, D, *old.shape[3:]))
        f_dn, a_dn, cls_m, box_m, valid_m, ids_m = merged
        return (
            torch.cat([feature[:, :N], f_dn], dim=1),
            torch.cat([anchor[:, :N], a_dn], dim=1),
            DnTargets(cls_m, box_m, valid_m, ids_m),
        )

    def cache_dn(
        self, dn: DnBatch, targets: DnTargets, feature_dn: Tensor, anchor_dn: Tensor, generator: torch.Generator
    ) -> None:
        """Keep Gt random groups (ascending order) of this frame's final dn rows for the next
        frame: feature_dn [B, D, C] and anchor_dn [B, D, 11] after the last refine,
        detached; ``targets`` the temporal targets (``update_dn``'s), whose class, valid and id
        are carried. A no-op when temporal dn is off or the GT had no ids."""
        Gt, G, R = self.num_temp_groups, dn.num_groups, dn.rows_per_group
        if Gt == 0 or not dn.has_ids:
            self.cache = None
            return
        B, D = feature_dn.shape[:2]
        if D != dn.num_rows or anchor_dn.shape != (B, D, ANCHOR_DIM):
            raise ValueError(
                f"cache_dn: expected feature_dn [B, {dn.num_rows}, C] and anchor_dn [B, {dn.num_rows}, "
                f"{ANCHOR_DIM}], got {tuple(feature_dn.shape)} and {tuple(anchor_dn.shape)}"
            )
        keep = torch.randperm(G, generator=generator) < Gt
        groups = torch.nonzero(keep).flatten().to(feature_dn.device)  # ascending

        def pick(x: Tensor) -> Tensor:
            return x.detach().reshape(B, G, R, *x.shape[2:]).index_select(1, groups.to(x.device)).clone()

        self.cache = DnCache(
            pick(feature_dn), pick(anchor_dn), pick(targets.cls_target), pick(targets.valid), pick(targets.ids)
        )

    # -- state ----------------------------------------------------------------------------
    def reset(self) -> None:
        self.cache = None

    def state_dict(self) -> dict[str, Tensor]:
        """The cache as CPU tensors ({} without one), for checkpoints and ``--resume``."""
        if self.cache is None:
            return {}
        return {f.name: getattr(self.cache, f.name).detach().cpu().clone() for f in fields(DnCache)}

    def load_state_dict(self, state: dict[str, Tensor]) -> None:
        if not state:
            self.cache = None
            return
        names = [f.name for f in fields(DnCache)]
        missing = [n for n in names if n not in state]
        if missing:
            raise ValueError(f"denoising state: expected keys {names}, missing {missing}")
        self.cache = DnCache(*(torch.as_tensor(state[n]).clone() for n in names))


def _fit_rows(x: Tensor, rows: int) -> Tensor:
    """[B, Gt, R', ...] -> [B, Gt, rows, ...]: truncate, or pad at the end with zeros (False)."""
    have = x.shape[2]
    if have >= rows:
        return x[:, :, :rows]
    pad = torch.zeros(*x.shape[:2], rows - have, *x.shape[3:], dtype=x.dtype, device=x.device)
    return torch.cat([x, pad], dim=2)
