"""Training iterations per second of the trainer's precision options, side by side in one run.

    python benchmarks/train_speed.py [--data DIR] [--config tiny] [--contenders fp32,bf16-encoder,bf16-all]
                                     [--iters 12] [--warmup 2] [--threads 1] [--json OUT.json]

Each contender is its own Trainer with the same seed on the same data, so all of them see the
same batches, augmentations and dn draws. Their steps are interleaved (one iteration of each in
turn), so that a change in the machine's load falls on all of them alike, and each ratio is the
median of the per-iteration ratios against fp32 (benchmarks.speedup). The losses of iteration 1
come from the same weights and inputs, so their difference is the precision's own; the later
ones drift apart as the weights do. Without --data a small synthetic set is drawn (as
train_profile.py draws it).

Contenders: fp32, the reference, is the trainer as it was before these options: fp32, each
iteration's frames loaded in the step. bf16-encoder (TrainConfig.bf16) is CPU bf16 autocast over
the backbone and FPN; bf16-all, over the head too (the losses, matching and instance banks stay
fp32). bf16 needs a CPU with AVX-512 BF16 or AMX to be fast; elsewhere oneDNN emulates it.
prefetch (sparse4d-train --prefetch on; its auto turns it on where a core is spare) loads the next iteration's
frames in a thread during the step; bf16-all+prefetch is both. A prefetching contender's
iteration time includes the wait for its frames after its step (the time the next step would
wait), so that its loading never runs during another contender's step.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks import contender_list, cpu_line, environment, speedup, summarize, table  # noqa: E402
from benchmarks.train_profile import training_data  # noqa: E402

# name -> (TrainConfig.bf16, prefetch)
CONTENDERS = {
    "fp32": ("off", False),
    "bf16-encoder": ("encoder", False),
    "bf16-all": ("all", False),
    "prefetch": ("off", True),
    "bf16-all+prefetch": ("all", True),
}
TERMS = ("total", "cls", "box", "cns", "yns", "cls_dn", "box_dn", "depth")


def main(argv=None) -> int:
    from runtime.apps import positive_int

    p = argparse.ArgumentParser(prog="train_speed", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", help="a nuScenes-layout data set (default: a small synthetic one, drawn now)")
    p.add_argument("--config", default="tiny", help="model preset (default tiny)")
    p.add_argument(
        "--contenders",
        type=lambda text: contender_list(text, CONTENDERS, required="fp32"),
        default=tuple(CONTENDERS),
        help=f"comma list of {', '.join(CONTENDERS)} (default all; fp32 is the reference)",
    )
    p.add_argument("--iters", type=int, default=12, help="timed iterations per contender (default 12)")
    p.add_argument("--warmup", type=int, default=2, help="untimed iterations first (default 2)")
    p.add_argument("--threads", type=positive_int, default=1, help="torch threads (default 1, sparse4d-train's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", help="also write the figures here")
    args = p.parse_args(argv)
    names = args.contenders

    import torch

    from export.train.trainer import Trainer

    torch.set_num_threads(args.threads)
    env = environment(args.threads)
    with tempfile.TemporaryDirectory(prefix="train_speed-") as tmp:
        cfg, tc, data = training_data(args.data, args.config, tmp)
        trainers = {
            n: Trainer(cfg, replace(tc, bf16=CONTENDERS[n][0]), data, seed=args.seed, prefetch=CONTENDERS[n][1])
            for n in names
        }
        step_s: dict[str, list[float]] = {n: [] for n in names}
        losses: dict[str, list[dict]] = {n: [] for n in names}
        for k in range(args.warmup + args.iters):
            for n, trainer in trainers.items():
                t0 = time.perf_counter()
                fam = trainer.step()
                trainer.loader.wait()  # the rest of its loading, before the next contender steps
                dt = time.perf_counter() - t0
                losses[n].append({t: fam[t] for t in TERMS if t in fam})
                if k >= args.warmup:
                    step_s[n].append(dt)
            print(f"[train_speed] iteration {k + 1}/{args.warmup + args.iters}", file=sys.stderr, flush=True)
        for trainer in trainers.values():
            trainer.close()
    result = {"environment": env, "config": args.config, "slots": tc.num_slots, "iters": args.iters, "contenders": {}}
    rows = []
    for n in names:
        s = summarize(step_s[n])
        ratio = speedup(step_s["fp32"], step_s[n])["paired_median"]
        first = {t: losses[n][0][t] - losses["fp32"][0][t] for t in losses[n][0]}
        rel = abs(first["total"]) / abs(losses["fp32"][0]["total"])
        result["contenders"][n] = {
            "step": s,
            "its_per_s": 1e3 / s["median_ms"],
            "vs_fp32": ratio,
            "iteration_1_losses": losses[n][0],
            "iteration_1_total_rel_diff": rel,
            "losses": losses[n],
        }
        rows.append((n, f"{s['median_ms']:.0f}", f"{1e3 / s['median_ms']:.2f}", f"{ratio:.2f}x", f"{rel:.2e}"))
    print(cpu_line(env))
    print(f"{args.config}, {tc.num_slots} slots, {args.iters} interleaved iterations after {args.warmup} warm-up")
    print(table(("contender", "step ms (median)", "it/s", "vs fp32 (paired)", "iteration-1 total, rel. diff"), rows))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
