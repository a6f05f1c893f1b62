"""Where one training iteration's time goes: explicit timers around each stage of Trainer.step.

    python benchmarks/train_profile.py [--data DIR] [--config tiny] [--iters 10] [--warmup 2] [--threads 2]

Without --data it draws a small synthetic data set (sparse4d-synth's world at its default
900x1600 camera size, as the shipped model's training data) into a temporary folder. The
stages are timed by wrapping the functions and modules that Trainer.step calls (nothing in the
trainer changes): data loading and augmentation (TrainDataset.load), GridMask, backbone, FPN,
depth branch, head forward (with the deformable aggregation and the dn update inside it),
matching (targets.assign: costs + Hungarian), losses (without the matching), backward,
gradient clipping, optimiser; "other" is the rest (dn queries and cache, instance banks,
bookkeeping). Prints the mean milliseconds per iteration and the share of the step.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

# stage -> the stage it is nested in (its time is also inside the parent)
NESTED = {"aggregation": "head forward", "dn update": "head forward", "hungarian": "matching"}
ORDER = (
    "data loading + augmentation",
    "gridmask",
    "backbone",
    "FPN",
    "depth branch",
    "head forward",
    "aggregation",
    "dn update",
    "matching",
    "hungarian",
    "losses (w/o matching)",
    "backward",
    "grad clip",
    "optimiser",
    "other",
)


class Timers:
    def __init__(self):
        self.total: dict[str, float] = defaultdict(float)
        self.on = False

    def wrap(self, name: str, fn):
        def timed(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                if self.on:
                    self.total[name] += time.perf_counter() - t0

        return timed

    def hook(self, name: str, module) -> None:
        starts: list[float] = []

        def pre(_m, _inp):
            starts.append(time.perf_counter())

        def post(_m, _inp, _out):
            t0 = starts.pop()
            if self.on:
                self.total[name] += time.perf_counter() - t0

        module.register_forward_pre_hook(pre)
        module.register_forward_hook(post)


def instrument(trainer, timers: Timers) -> None:
    import torch

    from export.head import DeformableFeatureAggregation
    from export.train import losses, targets
    from export.train import trainer as trainer_mod

    trainer.data.load = timers.wrap("data loading + augmentation", trainer.data.load)
    trainer_mod.grid_mask = timers.wrap("gridmask", trainer_mod.grid_mask)
    timers.hook("backbone", trainer.model.img_backbone)
    timers.hook("FPN", trainer.model.img_neck)
    timers.hook("depth branch", trainer.depth)
    timers.hook("head forward", trainer.model.head)
    for m in trainer.model.head.modules():
        if isinstance(m, DeformableFeatureAggregation):
            timers.hook("aggregation", m)
    if trainer.dn is not None:
        trainer.dn.update_dn = timers.wrap("dn update", trainer.dn.update_dn)
    losses.assign = timers.wrap("matching", losses.assign)
    targets.linear_sum_assignment = timers.wrap("hungarian", targets.linear_sum_assignment)
    losses.sparse4d_losses = timers.wrap("losses+matching", losses.sparse4d_losses)
    losses.dense_depth_loss = timers.wrap("depth loss", losses.dense_depth_loss)
    torch.Tensor.backward = timers.wrap("backward", torch.Tensor.backward)  # type: ignore[method-assign]
    torch.nn.utils.clip_grad_norm_ = timers.wrap("grad clip", torch.nn.utils.clip_grad_norm_)
    trainer.optimizer.step = timers.wrap("optimiser", trainer.optimizer.step)


def table(timers: Timers, iters: int, step_s: float) -> list[tuple[str, float, float]]:
    t = {k: v / iters for k, v in timers.total.items()}
    t["losses (w/o matching)"] = t.pop("losses+matching", 0.0) - t.get("matching", 0.0) + t.pop("depth loss", 0.0)
    top = sum(v for k, v in t.items() if k not in NESTED)
    t["other"] = max(step_s - top, 0.0)
    return [(k, t.get(k, 0.0) * 1e3, 100 * t.get(k, 0.0) / step_s) for k in ORDER]


def cpu_line() -> str:
    from runtime.cpuinfo import cpu_info

    cpu = cpu_info()
    have = [f for f in ("avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile") if f in cpu["flags"]]
    return f"{cpu['model']}; flags: {' '.join(have) or 'none of avx2/avx512/amx'}; {os.cpu_count()} cores"


def training_data(data_dir, config: str, tmp, say=None):
    """(model preset, train preset, TrainDataset of the train split) for a benchmark: data_dir, or a
    small synthetic set drawn into tmp (4 scenes x 6 frames at 900x1600, 3 of them train)."""
    from export.config import preset
    from export.train.data import TrainDataset
    from export.train.trainer import TRAIN_PRESETS

    if data_dir is None:
        from runtime.sim.dataset import write_dataset

        data_dir = os.path.join(tmp, "syn")
        t0 = time.perf_counter()
        write_dataset(data_dir, scenes=4, frames_per_scene=6, seed=2, val_scenes=1, progress=False)
        if say is not None:
            say(f"[data] drew {data_dir} (3 train scenes x 6 frames) in {time.perf_counter() - t0:.0f} s")
    cfg, tc = preset(config), TRAIN_PRESETS[config]
    data = TrainDataset(
        data_dir,
        split="train",
        input_size=cfg.image_size,
        depth_strides=cfg.strides[: min(tc.depth_levels, cfg.num_levels)],
        gt_range=tc.gt_range,
    )
    return cfg, tc, data


def main(argv=None) -> int:
    from runtime.apps import positive_int

    p = argparse.ArgumentParser(prog="train_profile", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", help="a nuScenes-layout data set (default: a small synthetic one, drawn now)")
    p.add_argument("--config", default="tiny")
    p.add_argument("--iters", type=int, default=10)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--threads", type=positive_int, default=2)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)

    import torch

    from export.train.trainer import Trainer

    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory(prefix="train_profile-") as tmp:
        cfg, tc, data = training_data(args.data, args.config, tmp, say=print)
        trainer = Trainer(cfg, tc, data, seed=args.seed, prefetch=False)  # the loading timed in the step
        timers = Timers()
        instrument(trainer, timers)
        for _ in range(args.warmup):
            trainer.step()
        load0 = os.getloadavg()[0]
        timers.on = True
        t0 = time.perf_counter()
        for _ in range(args.iters):
            trainer.step()
        step_s = (time.perf_counter() - t0) / args.iters
        timers.on = False
        load1 = os.getloadavg()[0]
    print(f"CPU: {cpu_line()}")
    print(
        f"{args.config}, {tc.num_slots} slots, {args.threads} threads, {args.iters} iterations after "
        f"{args.warmup} warm-up; load average (1 min) {load0:.2f} before, {load1:.2f} after"
    )
    print("\n| stage | ms / iteration | share of the step |\n|---|---:|---:|")
    for name, ms, pct in table(timers, args.iters, step_s):
        label = f"  {name} (inside {NESTED[name]})" if name in NESTED else name
        print(f"| {label} | {ms:.1f} | {pct:.1f}% |")
    print(f"| **step** | **{step_s * 1e3:.1f}** | 100% |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
