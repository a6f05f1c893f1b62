"""Data parallel training across processes (torch.distributed; gloo on CPU, nccl with GPUs).

The world comes from the environment that torchrun sets (RANK, WORLD_SIZE, LOCAL_RANK,
MASTER_ADDR, MASTER_PORT), or that `sparse4d-train --workers N` sets for the N processes it
spawns. Every rank runs the same global slot sampler and takes its own contiguous slots
(rank r of W with S slots: slots r·S/W .. (r+1)·S/W - 1), so it loads only its slots' scenes.

Equivalence with one process holding all slots (2 x 1 slot == 1 x 2 slots at step 1, without
denoising): gradients are averaged over the ranks, the loss normalisers (num_pos, the dn and
depth cell counts) are the mean over the ranks (as mmdet's reduce_mean), and BatchNorm takes its
statistics over the whole world (`WorldBatchNorm2d`, since torch's SyncBatchNorm needs a GPU).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import cast

import torch
import torch.distributed as dist
from torch import Tensor, nn


@dataclass(frozen=True)
class World:
    """This process's place: rank in [0, size), local_rank on its machine."""

    rank: int = 0
    size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def active(self) -> bool:
        return self.size > 1 and dist.is_available() and dist.is_initialized()

    def slots(self, num_slots: int) -> range:
        """The global slot indices of this rank (ValueError unless size divides num_slots)."""
        if num_slots % self.size:
            raise ValueError(f"--slots: expected a multiple of the world size {self.size}, got {num_slots}")
        per = num_slots // self.size
        return range(self.rank * per, (self.rank + 1) * per)


SINGLE = World()


def world_from_env() -> World:
    """World of RANK / WORLD_SIZE / LOCAL_RANK (one process when WORLD_SIZE is unset)."""
    size = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", str(rank)))
    if size < 1 or not 0 <= rank < size:
        raise ValueError(f"RANK/WORLD_SIZE: expected 0 <= RANK < WORLD_SIZE, got {rank} and {size}")
    return World(rank, size, local)


def init(world: World) -> None:
    """Join the process group (env:// rendezvous): nccl when this rank has a GPU, else gloo."""
    if world.size == 1 or dist.is_initialized():
        return
    if not dist.is_available() or not dist.is_gloo_available():
        raise ValueError("WORLD_SIZE > 1: this torch build has no torch.distributed gloo backend")
    backend = "nccl" if torch.cuda.is_available() and dist.is_nccl_available() else "gloo"
    dist.init_process_group(backend, init_method="env://", rank=world.rank, world_size=world.size)


def mean_over_world(value: float) -> float:
    """The mean of a per-rank number over the world (the value itself in one process)."""
    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        return value
    t = torch.tensor([value], dtype=torch.float64)
    dist.all_reduce(t)
    return float(t[0]) / dist.get_world_size()


def average_gradients(params: list[Tensor]) -> None:
    """All-reduce the gradients of `params` (None counts as zeros) and divide by the world size,
    in one flat buffer."""
    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        return
    grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
    flat = torch.cat([g.reshape(-1) for g in grads])
    dist.all_reduce(flat)
    flat /= dist.get_world_size()
    i = 0
    for p in params:
        n = p.numel()
        p.grad = flat[i : i + n].view_as(p).clone()
        i += n


def gather_objects(obj) -> list:
    """Every rank's `obj`, in rank order ([obj] in one process)."""
    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        return [obj]
    out: list = [None] * dist.get_world_size()
    dist.all_gather_object(out, obj)
    return out


class _AllReduceSum(torch.autograd.Function):
    """Sum over the ranks; the gradient of every rank's input is the sum of the output gradients."""

    @staticmethod
    def forward(ctx, x: Tensor) -> Tensor:
        y = x.clone()
        dist.all_reduce(y)
        return y

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:
        g = grad.clone()
        dist.all_reduce(g)
        return g


def all_reduce_sum(x: Tensor) -> Tensor:
    """Differentiable sum of `x` over the ranks."""
    return cast(Tensor, _AllReduceSum.apply(x))


class WorldBatchNorm2d(nn.BatchNorm2d):
    """BatchNorm2d whose training statistics are over the images of every rank (two passes:
    the mean, then the mean squared deviation), differentiable through the all-reduces.
    Same parameters and buffers as nn.BatchNorm2d, so checkpoints are interchangeable."""

    def forward(self, x: Tensor) -> Tensor:
        if not self.training:
            return super().forward(x)
        all_reduce = all_reduce_sum
        dims = (0, 2, 3)
        count = torch.tensor(float(x.shape[0] * x.shape[2] * x.shape[3]), dtype=x.dtype)
        count = all_reduce(count)
        mean = all_reduce(x.sum(dims)) / count
        var = all_reduce(((x - mean[None, :, None, None]) ** 2).sum(dims)) / count
        with torch.no_grad():
            assert self.running_mean is not None and self.running_var is not None
            assert self.num_batches_tracked is not None
            self.num_batches_tracked.add_(1)
            m = self.momentum if self.momentum is not None else 1.0 / float(self.num_batches_tracked)
            self.running_mean.mul_(1 - m).add_(mean.detach(), alpha=m)
            self.running_var.mul_(1 - m).add_(var.detach() * count / max(float(count) - 1, 1.0), alpha=m)
        inv = torch.rsqrt(var + self.eps)
        scale = inv * self.weight if self.weight is not None else inv
        y = (x - mean[None, :, None, None]) * scale[None, :, None, None]
        return y + self.bias[None, :, None, None] if self.bias is not None else y


def convert_batchnorm(module: nn.Module) -> nn.Module:
    """Turn every nn.BatchNorm2d of `module` into a WorldBatchNorm2d in place (state kept)."""
    for name, child in list(module.named_children()):
        if type(child) is nn.BatchNorm2d:
            new = WorldBatchNorm2d(child.num_features, child.eps, child.momentum, child.affine)
            new.load_state_dict(child.state_dict())
            setattr(module, name, new)
        else:
            convert_batchnorm(child)
    return module
