"""Accuracy and speed of each backend/precision mode, side by side in one process.

    python benchmarks/precision.py [--work DIR] [--threads N] [--modes LIST] [--calibration DATA_DIR]
                                   [--timing-model DIR] [--frames N] [--json OUT]
                                   [--metrics-model DIR --data DATA_DIR [--split val] [--record]]

Modes (runtime.backends.MODES: the encoder's backend + precision; the heads run fp32 on
onnxruntime with the custom op, except in the "+bf16heads" modes):

    ort-fp32           onnxruntime fp32 (the exact path, the reference of every ratio and error)
    ov-fp32            OpenVINO fp32 encoder (inference precision hint f32)
    ov-bf16            OpenVINO bf16 encoder (AMX / AVX-512 BF16)
    ort-int8           onnxruntime on the static QDQ int8 encoder (export.precision, calibrated)
    ov-int8            OpenVINO on the same int8 file
    ov-bf16+bf16heads  ov-bf16, and both heads in bf16 on OpenVINO (the deformable aggregation fp32,
                       through the same kernel as an OpenVINO custom op)
    ov-int8+bf16heads  ov-int8, and the heads as above

1. Accuracy, on the golden weights (official R50 layout, ../shared/golden set A, 64x192,
   exported once into --work): per frame, the relative L2 error of the encoder's feature maps
   (all FPN levels) and of the first-frame head outputs against ort-fp32, and the golden
   parity criteria of tests/test_golden_parity.py for an official-tracking Session run free
   over the 4 frames (instance ids in common with the official CUDA-semantics outputs of 300,
   largest box and score error over them). With a "+bf16heads" mode, also the bf16 heads alone
   (fp32 features and bank): their relative errors and the share of fp32's top-100 kept.
2. Speed (with --timing-model DIR, an fp32 export, e.g. the R50 6x256x704 one): the encoder
   alone and Session.step on synthetic frames, every mode loaded in this process with the same
   thread count, the modes interleaved rep by rep (order rotating); ratios are medians of the
   paired per-rep ratios t_ort-fp32 / t_mode.
3. Metrics (with --metrics-model DIR, a trained model such as runtime.default_model_dir(), and
   --data, a nuScenes-layout dataset with a held-out split): per mode, sparse4d-run over the
   split (paper tracking) and sparse4d-eval: mAP, NDS and AMOTA, and their losses against
   ort-fp32. The same model is timed as in 2 (--frames reps). With --record, each reduced
   mode's losses and frame speedup are written into the model's manifest
   (export.precision.record_metrics, candidate=<mode>), where runtime.Engine(mode=AUTO)
   reads them: the fastest mode within runtime.backends.ACCURACY_BOUNDS runs. An int8 mode
   needs an int8 folder: the model itself when its encoder is int8, else its int8 twin in
   --work (then nothing int8 is recorded into the model, which has no int8 file).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import shutil
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # `python benchmarks/precision.py` from a checkout
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np

from benchmarks import cpu_line, environment
from runtime.apps import UsageError, positive_int
from runtime.apps.cli import run_cli
from runtime.backends import CANDIDATES, MODES, recorded_mode
from runtime.boxes import BOX_YAW

REFERENCE = "ort-fp32"
GOLDEN = Path(__file__).resolve().parents[2] / "shared" / "golden"


def model_metrics(
    model_dir: Path,
    data: str,
    split: str,
    names,
    threads: int,
    work: Path,
    calibration=None,
    progress=print,
    calibration_split: str | None = None,
) -> dict:
    """Per mode: mAP, NDS, AMOTA of sparse4d-run + sparse4d-eval on (data, split), the losses against
    ort-fp32 (fp32 metric minus the mode's), and the model folder each mode ran."""
    from runtime.apps import backend_argv
    from runtime.apps import eval as eval_app
    from runtime.apps import run as run_app
    from runtime.dataset import NuScenesDataset
    from runtime.manifest import read_manifest

    int8_dir = model_dir if recorded_mode(read_manifest(model_dir), "encoder") == "int8" else None
    dataset = NuScenesDataset(data, split=split)
    out: dict[str, dict] = {}
    for n in [REFERENCE] + [m for m in names if m != REFERENCE]:
        folder = model_dir
        if MODES[n].precision == "int8":
            int8_dir = int8_dir or int8_folder(
                work / "metrics_fp32", calibration, 8, progress, source=model_dir, split=calibration_split
            )
            folder = int8_dir
        run_dir = work / "metrics" / n
        progress(f"[metrics] {n}: sparse4d-run over {data} split {split} -> {run_dir}")
        argv = ["--data", data, "--split", split, "--model", str(folder), "--out", str(run_dir), "--no-bar"]
        argv += ["--threads", str(threads), *backend_argv(MODES[n])]
        if run_app.main(argv) != 0:
            raise RuntimeError(f"sparse4d-run failed for mode {n}")
        m = eval_app.evaluate(
            dataset, run_dir / "results_nusc.json", run_dir / "tracking_nusc.json", run_dir / "eval", plots=False
        )
        out[n] = {
            "model_dir": str(folder),
            "mAP": m.get("detection", {}).get("mAP"),
            "NDS": m.get("detection", {}).get("NDS"),
            "AMOTA": m.get("tracking", {}).get("AMOTA"),
        }
        progress(f"[metrics] {n}: mAP {out[n]['mAP']:.4f} NDS {out[n]['NDS']:.4f} AMOTA {out[n]['AMOTA']}")
    ref = out[REFERENCE]
    for r in out.values():
        r["map_loss"] = ref["mAP"] - r["mAP"]
        amota = [v if isinstance(v, (int, float)) and np.isfinite(v) else 0.0 for v in (ref["AMOTA"], r["AMOTA"])]
        r["amota_loss"] = amota[0] - amota[1]
    return out


def record_candidates(model_dir: Path, metrics: dict, speed_res: dict, source: str, progress=print) -> list[str]:
    """Write each reduced mode's measured losses and frame speedup into model_dir's manifest; the int8
    modes only when they ran model_dir itself. Returns the recorded names."""
    from export.precision import record_metrics

    done = []
    for n, r in metrics.items():
        if n not in CANDIDATES or n not in speed_res or Path(r["model_dir"]) != model_dir:
            continue
        record_metrics(
            model_dir,
            "encoder",
            r["map_loss"],
            r["amota_loss"],
            source=source,
            candidate=n,
            frame_speedup=speed_res[n]["frame_speedup"],
        )
        done.append(n)
        progress(f"[record] {model_dir}/manifest.json: encoder {n} measured")
    return done


def rel(a, b) -> float:
    b64 = np.asarray(b, np.float64)
    return float(np.linalg.norm(np.asarray(a, np.float64) - b64) / max(np.linalg.norm(b64), 1e-30))


def golden_export(work: Path, progress=print) -> Path:
    """The golden weights (set A, 64x192, custom op) exported by sparse4d-export into work/golden_A."""
    out = work / "golden_A"
    if (out / "manifest.json").exists():
        return out
    import torch

    from export.cli import main as export_main

    spec = importlib.util.spec_from_file_location("golden_weights", GOLDEN / "golden_weights.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    ckpt = work / "golden_checkpoint.pth"
    torch.save({"meta": {}, "state_dict": {k: torch.from_numpy(v) for k, v in mod.golden_state_dict().items()}}, ckpt)
    meta = json.loads((GOLDEN / "A" / "meta.json").read_text())
    h, w = meta["sets"]["A"]["final_dim"]
    progress(f"[golden] exporting the golden weights at {h}x{w} into {out}")
    if export_main(["--checkpoint", str(ckpt), "--image-size", f"{h}x{w}", "--out", str(out), "--no-verify"]) != 0:
        raise RuntimeError("sparse4d-export of the golden weights failed")
    return out


def int8_folder(
    fp32_dir: Path, calibration, frames: int, progress=print, source: Path | None = None, split: str | None = None
) -> Path:
    """fp32_dir's int8 twin (fp32_dir + "-int8"), made by export.precision once (calibrated on `split`
    of the calibration dataset, or all of it); `source`: copy that fp32 folder to fp32_dir first
    (when fp32_dir is not there yet)."""
    from export.precision import apply_precision

    out = fp32_dir.parent / (fp32_dir.name + "-int8")
    if (out / "encoder.int8.onnx").exists():
        return out
    if source is not None and not (fp32_dir / "manifest.json").exists():
        shutil.copytree(source, fp32_dir)
    shutil.rmtree(out, ignore_errors=True)
    shutil.copytree(fp32_dir, out)
    apply_precision(out, "int8", calibration, frames, progress=progress, calibration_split=split)
    return out


def load_modes(fp32_dir: Path, int8_dir: Path, names, threads: int) -> dict:
    from runtime import Engine

    return {
        n: Engine(int8_dir if MODES[n].precision == "int8" else fp32_dir, threads=threads, mode=MODES[n], verify=False)
        for n in names
    }


def golden_frame(k: int):
    """Golden set A frame k: (its arrays, the network input [1, 6, 3, H, W], the runtime.Frame)."""
    import runtime
    from runtime.preprocess import Preprocessor

    with np.load(GOLDEN / "A" / f"frame_{k}.npz") as z:
        f = {key: z[key] for key in ("img_uint8", "projection_mat", "image_wh", "timestamp", "T_global")}
    img = Preprocessor(6, tuple(f["img_uint8"].shape[1:3]))(list(f["img_uint8"])).copy()
    frame = runtime.Frame(
        images=list(f["img_uint8"]),
        lidar2img=f["projection_mat"][0].astype(np.float64),
        timestamp=float(f["timestamp"][0]),
        lidar2global=f["T_global"],
    )
    return f, img, frame


def accuracy(engines: dict, progress=print) -> dict:
    """Per mode: FPN / head relative errors vs ort-fp32 and the golden parity criteria (set A)."""
    import runtime

    frames = []
    for k in range(4):
        with np.load(GOLDEN / "A" / f"frame_{k}_cudasem.npz") as c:
            frames.append(
                (*golden_frame(k), {key: c[key] for key in ("res_instance_ids", "res_boxes_3d", "res_scores_3d")})
            )
    ref = engines[REFERENCE]
    out = {}
    for name, engine in engines.items():
        fpn: list[float] = []
        head: dict[str, float] = {}
        parity: list[dict] = []
        session = runtime.Session(engine, bank=runtime.InstanceBankConfig(tracking="official"))
        for k, (f, img, frame, cuda) in enumerate(frames):
            feat, feat_ref = engine.encode(img), ref.encode(img)
            fpn.append(rel(feat, feat_ref))
            if k == 0:
                got = engine.head_first(feat, f["projection_mat"], f["image_wh"])
                want = ref.head_first(feat_ref, f["projection_mat"], f["image_wh"])
                head = {key: rel(got[key], want[key]) for key in want}
            r = session.step(frame)
            common, ia, ib = np.intersect1d(r.track_ids, cuda["res_instance_ids"], return_indices=True)
            d = np.abs(r.boxes[ia] - cuda["res_boxes_3d"][ib])
            dyaw = d[:, BOX_YAW]
            d[:, BOX_YAW] = np.minimum(dyaw, 2 * np.pi - dyaw)
            parity.append(
                {
                    "ids_in_common": int(len(common)),
                    "of": int(len(cuda["res_instance_ids"])),
                    "max_box_err": float(d.max()) if len(common) else None,
                    "max_score_err": float(np.abs(r.scores[ia] - cuda["res_scores_3d"][ib]).max())
                    if len(common)
                    else None,
                }
            )
        out[name] = {"fpn_rel_l2": fpn, "head_first_rel_l2": head, "parity": parity}
        progress(
            f"[accuracy] {name:17s} FPN rel L2 max {max(fpn):.3%}, head classification {head['classification']:.3%}, "
            f"ids in common (min over frames) {min(p['ids_in_common'] for p in parity)}/300, "
            f"max box err {max(p['max_box_err'] or 0 for p in parity):.3g}, "
            f"max score err {max(p['max_score_err'] or 0 for p in parity):.3g}"
        )
    return out


def head_accuracy(model_dir: Path, threads: int, progress=print) -> dict:
    """The heads alone in bf16 on OpenVINO (Engine(mode=Mode("onnxruntime", None, "bf16")), the deformable aggregation
    fp32), against onnxruntime fp32, on golden frame 0 and (temporal head) frame 1, both fed with the
    fp32 features and the fp32 bank: relative errors, the share of fp32's top-100 instances (by score)
    kept in the mode's top 100, and for the temporal head the errors of its cached-instance rows alone."""
    import runtime

    ref = runtime.Engine(model_dir, threads=threads, verify=False)
    engine = runtime.Engine(model_dir, threads=threads, verify=False, mode=runtime.Mode("onnxruntime", None, "bf16"))
    res = {}
    session_ref = runtime.Session(ref, bank=runtime.InstanceBankConfig(tracking="official"))
    for k in range(2):
        f, img, frame = golden_frame(k)
        feat = ref.encode(img)
        if k == 0:
            got = engine.head_first(feat, f["projection_mat"], f["image_wh"])
            want = ref.head_first(feat, f["projection_mat"], f["image_wh"])
        else:
            t = session_ref.bank.get(float(f["timestamp"][0]), f["T_global"])
            assert t is not None, "the bank has a cache after frame 0"
            args = (
                feat,
                f["projection_mat"],
                f["image_wh"],
                t.cached_feature,
                t.cached_anchor,
                t.mask,
                t.time_interval,
            )
            got, want = engine.head_temporal(*args), ref.head_temporal(*args)
        graph = "head_first" if k == 0 else "head_temporal"
        top_w = np.argsort(-want["classification"][0].max(-1))[:100]
        top_g = np.argsort(-got["classification"][0].max(-1))[:100]
        entry: dict = {key: rel(got[key], want[key]) for key in want}
        entry["top100_kept"] = len(np.intersect1d(top_w, top_g)) / 100
        if k > 0:  # the temporal head's first rows are the cached instances, slot for slot (the rest: selected)
            rows = slice(0, ref.num_temp_instances)
            entry["cached_rows"] = {key: rel(got[key][:, rows], want[key][:, rows]) for key in want}
        res[graph] = entry
        session_ref.step(frame)
        cached = res[graph].get("cached_rows")
        progress(
            f"[heads] bf16 {graph}: classification {res[graph]['classification']:.3%}, "
            f"anchor {res[graph]['anchor']:.3%}, top-100 kept {res[graph]['top100_kept']:.0%}"
            + (
                f"; cached rows: classification {cached['classification']:.3%}, anchor {cached['anchor']:.3%}"
                if cached
                else ""
            )
        )
    return res


def speed(engines: dict, reps: int, progress=print) -> dict:
    """Encoder alone and Session.step, modes interleaved; median paired ratios vs ort-fp32."""
    import runtime
    from runtime.rig import nuscenes_default_rig
    from runtime.sim.world import synthetic_sequence

    e0 = engines[REFERENCE]
    rig = nuscenes_default_rig(input_size=e0.image_size)
    seq = [f.to_frame() for f in synthetic_sequence(rig, num_frames=reps + 2, dt=0.5, seed=0)]
    img = rig.preprocessor()(list(seq[0].images)).copy()
    names = list(engines)
    sessions = {n: runtime.Session(e, rig=rig) for n, e in engines.items()}
    for n in names:  # warm-up: one encoder call, a first and a temporal frame
        engines[n].encode(img)
        sessions[n].step(seq[0])
        sessions[n].step(seq[1])
    enc: dict[str, list[float]] = {n: [] for n in names}
    frame: dict[str, list[float]] = {n: [] for n in names}
    for i in range(reps):
        order = names[i % len(names) :] + names[: i % len(names)]
        for n in order:
            t = time.perf_counter()
            engines[n].encode(img)
            enc[n].append(time.perf_counter() - t)
        for n in order:
            t = time.perf_counter()
            sessions[n].step(seq[2 + i])
            frame[n].append(time.perf_counter() - t)
        progress(
            f"[speed] rep {i + 1}/{reps}: "
            + ", ".join(f"{n} enc {enc[n][-1]:.3f} s frame {frame[n][-1]:.3f} s" for n in names)
        )
    out = {}
    for n in names:
        out[n] = {
            "encoder_s": float(np.median(enc[n])),
            "frame_s": float(np.median(frame[n])),
            "encoder_speedup": float(np.median(np.array(enc[REFERENCE]) / np.array(enc[n]))),
            "frame_speedup": float(np.median(np.array(frame[REFERENCE]) / np.array(frame[n]))),
        }
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="benchmarks/precision.py", description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--work", default="precision_work", metavar="DIR", help="exports and int8 twins (default ./precision_work)"
    )
    p.add_argument(
        "--threads", type=positive_int, default=os.cpu_count() or 1, help="threads of every mode (default all cores)"
    )
    p.add_argument("--modes", default=",".join(MODES), help=f"comma list from {','.join(MODES)} (default all)")
    p.add_argument(
        "--calibration",
        default=None,
        metavar="DATA_DIR",
        help="nuScenes-layout dataset for the int8 calibration (default: a small synthetic one)",
    )
    p.add_argument("--calibration-frames", type=int, default=8, metavar="N")
    p.add_argument(
        "--calibration-split",
        default=None,
        metavar="SPLIT",
        help="calibrate on this split of --calibration (e.g. train; default every scene)",
    )
    p.add_argument("--no-accuracy", action="store_true", help="skip the golden-weight accuracy part")
    p.add_argument("--timing-model", default=None, metavar="DIR", help="fp32 export to time (default: no timing)")
    p.add_argument("--frames", type=int, default=4, metavar="N", help="timed reps per mode (default 4)")
    p.add_argument("--json", default=None, metavar="OUT", help="write the results as JSON")
    p.add_argument(
        "--metrics-model", default=None, metavar="DIR", help="trained model: mAP/NDS/AMOTA per mode on --data --split"
    )
    p.add_argument("--data", default=None, metavar="DATA_DIR", help="dataset of --metrics-model (nuScenes layout)")
    p.add_argument("--split", default="val", help="held-out split of --data (default val)")
    p.add_argument(
        "--record",
        action="store_true",
        help="write each mode's measured losses and speedup into --metrics-model's manifest (for backend auto)",
    )
    args = p.parse_args(argv)
    return run_cli("benchmarks/precision.py", lambda: _main(args))


def _main(args) -> int:
    if args.metrics_model and not args.data:
        raise UsageError("--metrics-model needs --data DATA_DIR")
    names = [n.strip() for n in args.modes.split(",") if n.strip()]
    bad = [n for n in names if n not in MODES]
    if bad or REFERENCE not in names:
        raise UsageError(f"--modes: expected names from {list(MODES)} including {REFERENCE}, got {args.modes!r}")
    from runtime.backends import openvino_available

    if not openvino_available():
        names = [n for n in names if MODES[n].backend != "openvino" and MODES[n].head_precision == "fp32"]
        print("[modes] openvino is not installed: OpenVINO modes left out", flush=True)
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    progress = lambda m: print(m, flush=True)  # noqa: E731
    res = {
        "threads": args.threads,
        "modes": names,
        "command": " ".join(sys.argv),
        "environment": environment(args.threads),
    }
    progress(cpu_line(res["environment"]))
    if not args.no_accuracy:
        g = golden_export(work, progress)
        g8 = int8_folder(g, args.calibration, args.calibration_frames, progress, split=args.calibration_split)
        res["accuracy"] = accuracy(load_modes(g, g8, names, args.threads), progress)
        if any(MODES[n].head_precision == "bf16" for n in names):
            res["heads_bf16"] = head_accuracy(g, args.threads, progress)
    if args.timing_model:
        t = Path(args.timing_model)
        t8 = int8_folder(t, args.calibration, args.calibration_frames, progress, split=args.calibration_split)
        res["speed"] = speed(load_modes(t, t8, names, args.threads), args.frames, progress)
        for n, s in res["speed"].items():
            progress(
                f"[speed] {n:17s} encoder {s['encoder_s']:.3f} s ({s['encoder_speedup']:.2f}x), "
                f"frame {s['frame_s']:.3f} s ({s['frame_speedup']:.2f}x)"
            )
    if args.metrics_model:
        mdir = Path(args.metrics_model).resolve()
        res["metrics"] = model_metrics(
            mdir, args.data, args.split, names, args.threads, work, args.calibration, progress, args.calibration_split
        )
        m8 = Path(res["metrics"].get("ort-int8", res["metrics"].get("ov-int8", {})).get("model_dir", mdir))
        res["metrics_speed"] = speed(load_modes(mdir, m8, names, args.threads), args.frames, progress)
        for n, r in res["metrics"].items():
            sp = res["metrics_speed"][n]
            progress(
                f"[metrics] {n:17s} mAP {r['mAP']:.4f} (loss {r['map_loss']:+.4f}) NDS {r['NDS']:.4f} "
                f"AMOTA {r['AMOTA']} (loss {r['amota_loss']:+.4f}); encoder {sp['encoder_speedup']:.2f}x, "
                f"frame {sp['frame_speedup']:.2f}x"
            )
        if args.record:
            source = (
                f"benchmarks/precision.py --metrics-model: sparse4d-eval on {Path(args.data).name} split {args.split}"
            )
            res["recorded"] = record_candidates(mdir, res["metrics"], res["metrics_speed"], source, progress)
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
