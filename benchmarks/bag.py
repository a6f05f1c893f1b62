"""The bag path against the dataset path, side by side in one process (a benchmark, never a test).

    python -m benchmarks.bag --model default --threads 2 --frames 20 --repeats 3 [--json OUT.json]

On one scene (a synthetic one written here at the default's training size, 900x1600, unless --data
and --scene name another), each repeat runs, interleaved, with a fresh Session each:
- dataset: runtime.dataset keyframes, cv2.imread of each JPEG, then Session.step;
- bag: the same scene as an MCAP (sparse4d-bag from-nuscenes) through what sparse4d-run --bag runs
  (runtime.apps.bag_runner.run_bag: read, deserialise, synchronise, decode, poses, then Session.step);
- bag-prefetch: the same with the next frame read and decoded on a thread during Session.step
  (run_bag's prefetch=1, off in sparse4d-run; its input cost is the wait for the next frame);
- bag-reduce-N (and -prefetch): JPEGs decoded at 1/N (IMREAD_REDUCED_COLOR_N), N the largest power
  of two that keeps the images at least as large as the network input;
- bag-distorted: raw sensor_msgs/Image bgr8 with a plumb_bob distortion, undistorted by the reader.
It reports per contender the median input cost (everything before Session.step) and Session.step
per frame, the bag reader's own stages, what the bag path adds to the shipped default's frame (its
whole frame less the dataset path's Session.step; the target: decoding, synchronisation and
undistortion <= 10% of the frame), and, for the reduced decode,
its agreement with the full decode (confident detections matched within 0.5 m, same class).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks import CpuMeter, contention_note, cpu_line, environment, ms, table

DISTORTION = (-0.12, 0.03, 0.0, 0.0, 0.0)


def _parser() -> argparse.ArgumentParser:
    from runtime.apps import positive_int

    p = argparse.ArgumentParser(prog="python -m benchmarks.bag", description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default="default", help="model folder, or 'default' (the shipped model)")
    p.add_argument("--data", default=None, help="a nuScenes-layout dataset (default: a synthetic scene made here)")
    p.add_argument("--scene", default=None, help="scene of --data")
    p.add_argument("--frames", type=int, default=20, help="keyframes of the synthetic scene")
    p.add_argument("--image-size", default="900x1600", help="HxW of the synthetic scene's images")
    p.add_argument("--threads", type=positive_int, default=2, help="onnxruntime threads")
    p.add_argument("--repeats", type=int, default=3, help="passes over the scene per contender (interleaved)")
    p.add_argument("--no-distorted", action="store_true", help="leave out the raw-image undistortion contender")
    p.add_argument("--json", default=None, help="write the results here")
    return p


def _pass_dataset(engine, dataset, scene):
    import runtime

    rig = dataset.rig(scene, input_size=tuple(engine.image_size))
    session = runtime.Session(engine, rig=rig, bank=runtime.InstanceBankConfig(tracking="official"))
    load, step, results = [], [], []
    for kf in dataset.keyframes(scene):
        t0 = time.perf_counter()
        frame = kf.frame()
        t1 = time.perf_counter()
        results.append(session.step(frame))
        load.append(t1 - t0)
        step.append(time.perf_counter() - t1)
    return load, step, results, None


def _pass_bag(engine, bag, bag_rig, out_dir, reduce=1, prefetch=0):
    """One pass of sparse4d-run --bag (runtime.apps.bag_runner.run_bag, official tracking) into out_dir ->
    (input seconds, step seconds, the tracks.jsonl lines, the reader's stage ms per frame)."""
    from runtime.apps.bag_runner import TRACKS_FILE, run_bag
    from runtime.instance_bank import InstanceBankConfig

    run = run_bag(
        engine,
        bag,
        bag_rig,
        out_dir,
        bank=InstanceBankConfig(tracking="official"),
        decode_reduce=reduce,
        prefetch=prefetch,
    )
    stages = dict(run.stats["stage_ms_per_frame"])
    stages["open (pass 1, per frame)"] = 1000 * run.open_s / max(run.frames, 1)
    lines = [json.loads(x) for x in (Path(out_dir) / TRACKS_FILE).read_text().splitlines()]
    return run.read_s, run.step_s, lines, stages


def agreement(full, reduced, min_score=0.3, radius=0.5) -> dict:
    """Confident detections (score >= min_score) of `full` with a same-class detection of `reduced`
    within `radius` m, and the median |score difference| of those pairs (both: tracks.jsonl lines)."""
    matched, total, dscore = 0, 0, []
    for a, b in zip(full, reduced):
        b_boxes, b_labels, b_scores = (np.asarray(b[k], np.float64) for k in ("boxes", "labels", "scores"))
        for box, label, score in zip(a["boxes"], a["labels"], a["scores"]):
            if score < min_score:
                continue
            total += 1
            same = np.flatnonzero(b_labels == label)
            if same.size:
                d = np.linalg.norm(b_boxes.reshape(-1, 10)[same, :3] - np.asarray(box[:3]), axis=1)
                if d.min() < radius:
                    matched += 1
                    dscore.append(abs(float(b_scores[same[d.argmin()]]) - float(score)))
    return {
        "confident": total,
        "matched": matched,
        "share": matched / total if total else None,
        "median_score_diff": float(np.median(dscore)) if dscore else None,
    }


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    import runtime
    from runtime.apps import model_folder
    from runtime.apps.bag import from_nuscenes
    from runtime.bag import REDUCED
    from runtime.bag_rig import BagRig
    from runtime.dataset import NuScenesDataset

    model = model_folder(args.model)
    engine = runtime.Engine(model, threads=args.threads)
    work = Path(tempfile.mkdtemp(prefix="sparse4d-bag-bench-"))
    try:
        if args.data is None:
            from runtime.sim.dataset import write_dataset

            h, w = (int(v) for v in args.image_size.lower().split("x"))
            print(f"[bag-bench] writing a synthetic scene: {args.frames} frames, {h}x{w}", file=sys.stderr)
            write_dataset(work / "syn", 1, args.frames, seed=7, val_scenes=0, image_size=(h, w), progress=False)
            data = work / "syn"
        else:
            data = Path(args.data)
        dataset = NuScenesDataset(data)
        scene = args.scene or dataset.scenes[0].name
        bag, rig_path = from_nuscenes(data, scene, work / "scene.mcap")
        bag_rig = BagRig.from_json(rig_path)
        cam = dataset.rig(scene).cameras[0]
        reduce = max(
            r
            for r in REDUCED
            if -(-cam.image_size[0] // r) >= engine.image_size[0] and -(-cam.image_size[1] // r) >= engine.image_size[1]
        )
        contenders = {
            "dataset": lambda: _pass_dataset(engine, dataset, scene),
            "bag": lambda: _pass_bag(engine, bag, bag_rig, work / "bag"),
            "bag-prefetch": lambda: _pass_bag(engine, bag, bag_rig, work / "prefetch", prefetch=1),
        }
        if reduce > 1:
            contenders[f"bag-reduce-{reduce}"] = lambda: _pass_bag(engine, bag, bag_rig, work / "reduce", reduce)
            contenders[f"bag-reduce-{reduce}-prefetch"] = lambda: _pass_bag(
                engine, bag, bag_rig, work / "reduce-prefetch", reduce, prefetch=1
            )
        if not args.no_distorted:
            raw, raw_rig = from_nuscenes(data, scene, work / "raw.mcap", raw=True, distort=DISTORTION)
            raw_bag_rig = BagRig.from_json(raw_rig)
            contenders["bag-distorted"] = lambda: _pass_bag(engine, raw, raw_bag_rig, work / "distorted")
        samples: dict[str, dict[str, list]] = {k: {"load": [], "step": [], "stages": []} for k in contenders}
        last = {}
        meter = CpuMeter()
        for rep in range(args.repeats):
            for name, fn in contenders.items():
                load, step, results, stages = fn()
                samples[name]["load"] += load
                samples[name]["step"] += step
                if stages is not None:
                    samples[name]["stages"].append(stages)
                last[name] = results
            print(f"[bag-bench] repeat {rep + 1}/{args.repeats} done", file=sys.stderr)
        load_meter = meter.stop()
    finally:
        shutil.rmtree(work, ignore_errors=True)

    frame_ms = 1000 * float(np.median(samples["dataset"]["step"]))  # the shipped default's frame (Session.step)
    rows: list[list] = []
    report: dict[str, Any] = {"environment": environment(args.threads), "contenders": {}, "frame_ms": frame_ms}
    for name, s in samples.items():
        load_ms, step_ms = 1000 * float(np.median(s["load"])), 1000 * float(np.median(s["step"]))
        stages = {k: float(np.median([st[k] for st in s["stages"]])) for k in s["stages"][0]} if s["stages"] else {}
        report["contenders"][name] = {
            "input_ms": load_ms,
            "step_ms": step_ms,
            "input_share_of_frame": load_ms / frame_ms,
            "fps_end_to_end": 1000 / (load_ms + step_ms),
            "stages_ms": stages,
        }
        rows.append(
            [name, ms(load_ms), ms(step_ms), f"{100 * load_ms / frame_ms:.1f}%", f"{1000 / (load_ms + step_ms):.2f}"]
        )
    print(table(["contender", "input ms", "Session.step ms", "input / frame", "FPS end to end"], rows))
    for name, c in report["contenders"].items():
        if c["stages_ms"]:
            print(f"  {name}: " + ", ".join(f"{k} {v:.2f} ms" for k, v in c["stages_ms"].items()))
    if reduce > 1:
        agree = agreement(last["bag"], last[f"bag-reduce-{reduce}"])
        report["reduce_agreement"] = {"reduce": reduce, **agree}
        print(
            f"  decode at 1/{reduce}: {agree['matched']}/{agree['confident']} confident detections (score >= 0.3) "
            f"of the full decode matched within 0.5 m, median |score diff| {agree['median_score_diff']}"
        )
    for name in ("bag", "bag-prefetch"):
        # what the bag path adds to the default's frame: its whole frame less the dataset path's Session.step
        # (a prefetching reader moves the decoding into the step, so its wait alone would say nothing)
        c = report["contenders"][name]
        added = (c["input_ms"] + c["step_ms"] - frame_ms) / frame_ms
        c["added_share_of_frame"] = added
        print(
            f"  [{'PASS' if added <= 0.10 else 'MISS'}] {name} adds {100 * added:.1f}% to the default's frame "
            "(reading, sync, decoding, undistortion; target <= 10%)"
        )
    print(f"  {contention_note(load_meter, 'the run')}")
    print(f"  {cpu_line(report['environment'])}")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
