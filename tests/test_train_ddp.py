"""Data parallel training (export.train.distributed): 2 processes x 1 slot give the gradients of
1 process x 2 slots at step 1 (micro config, no denoising: its noise draws are per process), and
a run resumes from either world size (2 workers -> 1 and 1 -> 2).

The gradient comparison runs in float64. In float32 the step-1 gradient of this model is not
defined to 1e-6 even in one process: 1 and 2 torch threads of the same process differ by ~1.5%
in the global gradient norm and up to ~18% in anchor_encoder.size_fc (all k-means anchors share
one size, so that gradient is a sum that nearly cancels), which says nothing about DDP. In
float64 the two worlds agree to ~3e-9 (docs/training-distributed.md)."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

torch = pytest.importorskip("torch", reason="training needs the train extra (torch)")
pytest.importorskip("scipy", reason="training needs the train extra (scipy)")
dist = torch.distributed
if not (dist.is_available() and dist.is_gloo_available()):
    pytest.skip("this torch build has no torch.distributed gloo backend", allow_module_level=True)

ROOT = Path(__file__).resolve().parents[1]
SEED = 3

# One step of the micro trainer (2 slots in all, no dn) in this world; the gradients to argv[2].
STEP = textwrap.dedent(
    """
    import sys
    from dataclasses import replace
    import torch
    from export.config import preset
    from export.train.data import TrainDataset
    from export.train.distributed import init, world_from_env
    from export.train.trainer import TRAIN_PRESETS, Trainer

    torch.set_num_threads(1)
    torch.set_default_dtype(torch.float64)
    world = world_from_env()
    init(world)
    cfg = preset("micro")
    tc = replace(TRAIN_PRESETS["micro"], num_slots=2, num_dn_groups=0)
    data = TrainDataset(sys.argv[1], split="train", input_size=cfg.image_size,
                        depth_strides=cfg.strides[:2], gt_range=tc.gt_range)
    trainer = Trainer(cfg, tc, data, seed=SEED, world=world)
    fam = trainer.step()
    named = [*trainer.model.named_parameters(), *(("depth." + k, v) for k, v in trainer.depth.named_parameters())]
    if world.rank == 0:
        torch.save({"grads": {k: p.grad.clone() for k, p in named if p.grad is not None},
                    "total": fam["total"], "fam": fam, "slots": list(trainer.slots)}, sys.argv[2])
    """
).replace("SEED", str(SEED))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from runtime.sim.dataset import write_dataset

    root = tmp_path_factory.mktemp("ddp") / "syn"
    write_dataset(root, scenes=3, frames_per_scene=4, seed=1, val_scenes=1, image_size=(90, 160), progress=False)
    return root


def _env(rank: int, size: int, port: int) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK")}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    if size > 1:
        env.update(RANK=str(rank), WORLD_SIZE=str(size), LOCAL_RANK=str(rank))
        env.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    return env


def _step(data: Path, out: Path, size: int) -> dict:
    from export.train.cli import _free_port

    port = _free_port()
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", STEP, str(data), str(out)],
            cwd=ROOT,
            env=_env(r, size, port),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for r in range(size)
    ]
    for p in procs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err[-2000:]
    return torch.load(out, weights_only=True)


def test_two_processes_of_one_slot_give_the_gradients_of_one_process_of_two_slots(dataset, tmp_path):
    one = _step(dataset, tmp_path / "one.pth", 1)
    two = _step(dataset, tmp_path / "two.pth", 2)
    assert one["slots"] == [0, 1] and two["slots"] == [0]
    assert set(one["grads"]) == set(two["grads"]) and len(one["grads"]) > 50
    assert abs(one["total"] - two["total"]) <= 1e-6 * abs(one["total"])  # the logged mean over ranks
    backbone = [k for k in one["grads"] if k.startswith("img_backbone.") and "bn" in k]
    assert backbone  # the BatchNorm statistics are over both ranks, or these would differ
    for k, g1 in one["grads"].items():
        g2 = two["grads"][k]
        norm = float(g1.norm())
        if norm == 0.0:
            assert float(g2.norm()) == 0.0, k
            continue
        rel = float((g1 - g2).norm()) / norm
        assert rel <= 1e-6, f"{k}: relative gradient difference {rel:.3g}"


def _train(*argv) -> int:
    from export.train.cli import main

    return main([str(a) for a in argv])


def _iterations(run: Path) -> list[int]:
    with (run / "log.csv").open() as f:
        return [int(r["iteration"]) for r in csv.DictReader(f)]


@pytest.mark.parametrize("first,second", [(2, 1), (1, 2)])
def test_a_run_resumes_from_another_world_size(dataset, tmp_path, first, second):
    run = tmp_path / "run"
    base = ("--data", dataset, "--config", "micro", "--out", run, "--seed", SEED, "--quiet", "--checkpoint-every", 2)
    assert _train(*base, "--iters", 2, "--workers", first) == 0
    ckpt = torch.load(run / "latest.pth", weights_only=True)
    assert ckpt["iteration"] == 2 and ckpt["world_size"] == first and len(ckpt["banks"]) == 2
    assert _train(*base, "--iters", 4, "--workers", second, "--resume") == 0
    ckpt = torch.load(run / "latest.pth", weights_only=True)
    assert ckpt["iteration"] == 4 and ckpt["world_size"] == second and len(ckpt["banks"]) == 2
    assert _iterations(run) == [1, 2, 3, 4]
    info = json.loads((run / "run.json").read_text())
    assert [(s["start_iteration"], s["end_iteration"], s["world_size"]) for s in info["sessions"]] == [
        (0, 2, first),
        (2, 4, second),
    ]
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["iter_000002.pth", "iter_000004.pth"]


def test_workers_must_divide_the_slots(dataset, tmp_path, capsys):
    rc = _train("--data", dataset, "--config", "micro", "--out", tmp_path / "r", "--workers", 3, "--quiet")
    assert rc == 2
    assert (
        capsys.readouterr().err.strip() == "sparse4d-train: error: --workers: 3 does not divide the 2 slots (--slots)"
    )
    assert not (tmp_path / "r").exists()
