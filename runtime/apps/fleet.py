"""The Ray path of `sparse4d-run --ray [ADDRESS]`: the scenes of a dataset over a pool of Ray actors.

    sparse4d-run --data DIR --model MODEL --out OUT --ray              # a local Ray instance sized to the machine
    sparse4d-run --data DIR --model MODEL --out OUT --ray auto         # join the cluster this node belongs to
    sparse4d-run --data DIR --model MODEL --out OUT --ray ray://HEAD:10001 --workers 16 --threads-per-worker 2

Sparse4D is temporal, so the unit of work is a scene. Each actor (`SceneWorker`) loads one
`runtime.Engine` once and runs whole scenes with `scenes.run_scene` (a fresh Session per scene, in
temporal order). The driver prepares OUT with `resume.prepare_out` (which also finds the scenes
finished before, skipped, and says why each other result there is run again), writes each returned
scene with `scenes.write_scene_result` (atomic, with its completion record) and ends with
`scenes.merge_results` (runtime.apps.scenes): outputs and resumption are those of the single-process
path, and so are the bytes.

- The model folder travels through the object store (one object per file of the manifest), is
  written once per node under $SPARSE4D_FLEET_CACHE (default: <node temp dir>/sparse4d-fleet),
  keyed by the manifest's sha256, and each file is checked against the manifest's sha256.
  Worker nodes need no shared filesystem for it. The cache may be deleted when no run starts.
- The dataset is read by the workers from DATAROOT, a path every node must see.
- Faults: a worker that dies (killed, out of memory, node lost) costs the scene it was running;
  the scene goes back to the queue for another actor, up to `max_retries` retries, and the dead
  actor is replaced. An exception raised by the scene itself (a corrupt image) is deterministic:
  it is not retried but reported by name in OUT/failures.json and the summary (with the
  worker's traceback where the exception is not of the runtime.errors family: a bug); the rest
  of the run completes and the exit code is 1.
- Exit codes: 0 all scenes done, 1 some scene failed, 2 bad input found before any work
  (the address, the model folder, the dataset path on a worker).

Ray is imported only here, only when `--ray` is given (`pip install "sparse4d-edge[fleet]"`).
"""

from __future__ import annotations

import hashlib
import json
import os
import socket
import sys
import tempfile
import time
import traceback
from collections import deque
from collections.abc import Callable
from contextlib import suppress
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, cast

from runtime.backends import DEFAULT_MODE, Mode
from runtime.cpuinfo import cpu_info
from runtime.environment import peak_rss_mb, run_environment
from runtime.errors import InputError, MissingFile, Sparse4DError
from runtime.jsonio import atomic_dir, read_json, write_json
from runtime.manifest import manifest_path, read_manifest, sha256_of, verify_files
from runtime.progress import progress_bar

from . import UsageError, first_line, plural
from . import scenes as scene_files
from .cli import run_cli
from .resume import Plan, prepare_out, rerun_lines

PROG = "sparse4d-run"
FAILURES_FILE = "failures.json"
SUMMARY_FILE = "fleet_summary.json"
READY_TIMEOUT_S = 300.0  # how long the driver waits for the first worker to start
MODEL_CACHE_ENV = "SPARSE4D_FLEET_CACHE"  # where a node keeps shipped models: <root>/model-<sha256[:16]>
MODEL_CACHE = "sparse4d-fleet"  # the default root, under the node's temp dir


# -- model shipping ------------------------------------------------------------------------------


def model_files(model_dir, check: bool = True) -> tuple[dict[str, Path], str]:
    """The files of an exported model folder -> ({relative name: path}, key).

    The names are manifest.json and every file its "files" table lists; key is the sha256 of
    manifest.json (which records the sha256 of every other file), so equal keys mean equal models.
    The manifest is validated by the runtime's own `read_manifest` (names inside the folder, the
    files present); check: also verify each file against its sha256 (`verify_files`), so a damaged
    file is refused before Ray starts (InputError naming the file).
    """
    model_dir = Path(model_dir)
    manifest_file = manifest_path(model_dir, "model_dir", UsageError)
    try:
        manifest = read_manifest(model_dir)
        if check:
            verify_files(model_dir, manifest)
    except InputError as e:
        raise UsageError(f"model_dir: {e}") from None
    files = {"manifest.json": manifest_file, **{name: model_dir / name for name in manifest["files"]}}
    return files, sha256_of(manifest_file)


def _sha256_bytes(data) -> str:
    return hashlib.sha256(data).hexdigest()


def materialise_model(key: str, fetch: Callable[[str], bytes], names: list[str], root=None) -> Path:
    """Write the shipped model once per node: <root>/model-<key[:16]>/.

    root: default $SPARSE4D_FLEET_CACHE, else <the node's temp dir>/sparse4d-fleet.

    fetch(name) returns the bytes of one file. Every file but manifest.json is checked against
    the sha256 the manifest lists (ValueError naming the file on mismatch). The folder appears
    atomically (written beside it, then renamed), so concurrent actors on one node are safe.
    """
    root = Path(root or os.environ.get(MODEL_CACHE_ENV) or Path(tempfile.gettempdir()) / MODEL_CACHE)
    target = root / f"model-{key[:16]}"
    if (target / "manifest.json").is_file():
        return target
    with atomic_dir(target, replace=False) as tmp:  # another actor of this node may finish first: its folder is kept
        manifest_bytes = fetch("manifest.json")
        if _sha256_bytes(manifest_bytes) != key:
            raise ValueError(
                f"manifest.json: expected sha256 {key}, got {_sha256_bytes(manifest_bytes)} after transfer"
            )
        expected = json.loads(manifest_bytes)["files"]
        for name in names:
            if name == "manifest.json":
                continue
            data = fetch(name)
            got = _sha256_bytes(data)
            if got != expected[name]:
                raise ValueError(f"model_dir: {name}: expected sha256 {expected[name]} (manifest.json), got {got}")
            (tmp / name).parent.mkdir(parents=True, exist_ok=True)
            (tmp / name).write_bytes(data)
            del data
        (tmp / "manifest.json").write_bytes(manifest_bytes)  # last: its presence marks a complete folder
    return target


def bug_traceback(exc: BaseException) -> str | None:
    """The formatted traceback of an exception that is not of the runtime.errors family (a bug), else None."""
    if isinstance(exc, Sparse4DError):
        return None
    return "".join(traceback.format_exception(type(exc), exc, exc.__traceback__)).rstrip()


# -- the actor -----------------------------------------------------------------------------------


class SceneWorker:
    """One Ray actor: one Engine, whole scenes. Wrapped with ray.remote by `run_on_ray`.

    Construction never raises: an error (model that does not load, dataset path missing on this
    node) is kept and returned by `ready()`, so the driver can report it in one line; one that is
    not of the runtime.errors family (a bug) comes with its traceback, which the driver prints.
    """

    def __init__(
        self,
        model_key: str,
        model_refs: list,
        dataroot: str,
        version: str | None,
        split: str | None,
        threads: int,
        tracking: str,
        mode: Mode = DEFAULT_MODE,
        bag_rig: dict | None = None,
    ):
        import ray

        self.pid = os.getpid()
        self.node = ray.get_runtime_context().get_node_id()
        self.host = socket.gethostname()
        cpu = cpu_info()
        self.cpu = f"{cpu['model']} ({cpu['isa_class']}, {cpu['cores']} cores)"
        self.tracking = tracking
        self.error = None
        self.traceback: str | None = None
        try:
            refs = dict(model_refs[0])  # wrapped in a list so Ray does not resolve them all at once
            model_dir = materialise_model(model_key, lambda name: cast(bytes, ray.get(refs[name])), list(refs))
            try:
                import cv2

                cv2.setNumThreads(threads)
            except ImportError:
                pass
            import runtime

            self.engine = runtime.Engine(model_dir, threads=threads, mode=mode)
        except Exception as e:  # noqa: BLE001 - reported to the driver: one line, and a bug's traceback
            self.error = f"model_dir: does not load on node {self.host}: {type(e).__name__}: {first_line(e)}"
            self.traceback = bug_traceback(e)
            return
        if bag_rig is not None:  # recordings: each unit of work names its bag
            from runtime.bag_rig import BagRig

            self.bag_rig: BagRig | None = BagRig.from_dict(bag_rig)
            if self.engine.num_cams != len(self.bag_rig.cameras):
                self.error = (
                    f"--bag-rig: the model takes {plural(self.engine.num_cams, 'camera')}, the bag rig names "
                    f"{len(self.bag_rig.cameras)}"
                )
            return
        self.bag_rig = None
        try:
            if not Path(dataroot).is_dir():
                raise MissingFile(f"no such directory {dataroot!r}")
            from runtime.dataset import NuScenesDataset

            self.dataset = NuScenesDataset(dataroot, version=version, split=split)
        except Exception as e:  # noqa: BLE001 - reported to the driver: one line, and a bug's traceback
            self.error = f"dataroot: cannot open {dataroot} on node {self.host}: {type(e).__name__}: {first_line(e)}"
            self.traceback = bug_traceback(e)
            return
        if self.engine.num_cams != len(self.dataset.camera_channels):
            self.error = (
                f"--model: the model takes {plural(self.engine.num_cams, 'camera')}, the dataset has "
                f"{len(self.dataset.camera_channels)} ({self.dataset.camera_channels})"
            )

    def ready(self) -> dict:
        """{pid, node, host, cpu, error (None when the worker can run scenes), traceback (of an error that
        is a bug, else None)}."""
        return {
            "pid": self.pid,
            "node": self.node,
            "host": self.host,
            "cpu": self.cpu,
            "error": self.error,
            "traceback": self.traceback,
        }

    def run(self, unit) -> dict:
        """Run one whole scene (unit: its name) or recording (unit: (name, bag path, decode_reduce)) ->
        {result (scenes.SceneResult, or the bag's {tracks, summary}), busy_s, pid, peak_rss_mb}."""
        if self.error is not None:
            raise RuntimeError(self.error)
        t0 = time.perf_counter()
        scene_name = unit[0] if isinstance(unit, (tuple, list)) else unit
        self.current = (scene_name, 0)

        def on_frame(i, _seconds):
            self.current = (scene_name, i + 1)

        result: Any
        if self.bag_rig is not None:
            from runtime.apps.bag import BAG_SUMMARY_FILE, TRACKS_FILE, run_bag

            with tempfile.TemporaryDirectory(prefix="sparse4d-bag-") as tmp:
                run_bag(
                    self.engine,
                    unit[1],
                    self.bag_rig,
                    tmp,
                    tracking=self.tracking,
                    on_frame=on_frame,
                    decode_reduce=unit[2],
                )
                result = {
                    "tracks": (Path(tmp) / TRACKS_FILE).read_text(),
                    "summary": read_json(Path(tmp) / BAG_SUMMARY_FILE, strict=False),
                }
        else:
            result = scene_files.run_scene(
                self.engine, self.dataset, scene_name, tracking=self.tracking, on_frame=on_frame
            )
        return {"result": result, "busy_s": time.perf_counter() - t0, "pid": self.pid, "peak_rss_mb": peak_rss_mb()}

    def progress(self) -> tuple[str, int] | None:
        """(scene, frames done in it) of the scene being run; answered while `run` works (2 threads)."""
        return getattr(self, "current", None)


# -- accounting ----------------------------------------------------------------------------------


@dataclass
class WorkerStats:
    """What one pool slot did; a slot whose actor died is refilled by a new actor (restarts)."""

    slot: int
    host: str = ""
    node: str = ""
    pids: list = field(default_factory=list)
    scenes: int = 0
    frames: int = 0
    busy_s: float = 0.0
    restarts: int = 0
    peak_rss_mb: float | None = None  # the largest of its actors' peak resident memory
    cpu: str = ""  # the CPU of its node: model (ISA class, cores)


@dataclass
class FleetSummary:
    """The run as the summary and OUT/fleet_summary.json report it."""

    scenes_total: int
    scenes_skipped: int  # finished by an earlier run
    scenes_done: int = 0
    frames_done: int = 0
    wall_s: float = 0.0
    startup_s: float = 0.0  # connecting to Ray and starting the actors (model shipped and loaded)
    pool_s: float = 0.0  # first scene sent -> last result in: the pool's working time
    retries: int = 0
    workers: list = field(default_factory=list)  # [WorkerStats]
    failures: list = field(default_factory=list)  # [{scene, error, attempts}]
    overhead_s_per_scene: float | None = None  # driver round trip minus the actor's busy time, mean
    threads_per_worker: int = 1
    address: str | None = None
    unit: str = "scene"  # what a unit of work is: "scene" (a dataset) or "bag" (recordings)

    @property
    def fps(self) -> float:
        """Frames per second over the pool while it worked (startup and merging excluded)."""
        return self.frames_done / self.pool_s if self.pool_s > 0 else 0.0

    def to_json(self) -> dict:
        d = asdict(self)
        d["fps"] = self.fps
        return d

    def lines(self) -> list[str]:
        unit = self.unit
        head = (
            f"[fleet] {plural(self.scenes_done, unit)}, {plural(self.frames_done, 'frame')} in {self.wall_s:.1f} s "
            f"({self.startup_s:.1f} s starting Ray and the workers, then {self.fps:.2f} frames/s over "
            f"{plural(len(self.workers), 'worker')} x {plural(self.threads_per_worker, 'thread')}); "
            f"{self.scenes_skipped} skipped (done before), {plural(self.retries, 'retry', 'retries')}, "
            f"{len(self.failures)} failed"
        )
        if self.scenes_done == 0 and not self.failures and self.scenes_skipped == self.scenes_total:
            what = f"the {unit} was" if self.scenes_total == 1 else f"all {self.scenes_total} {unit}s were"
            merged = {"scene": "; merged them" if self.scenes_total > 1 else "; merged it"}.get(unit, "")
            head = f"[fleet] {what} finished by an earlier run{merged}"
        out = [head]
        for w in self.workers:
            w = w if isinstance(w, WorkerStats) else WorkerStats(**w)
            fps = w.frames / w.busy_s if w.busy_s > 0 else 0.0
            out.append(
                f"[fleet]   worker {w.slot} on {w.host or '?'}: {plural(w.scenes, unit)}, {plural(w.frames, 'frame')}, "
                f"busy {w.busy_s:.1f} s ({fps:.2f} frames/s busy), restarts {w.restarts}"
                + (f", peak RSS {w.peak_rss_mb:.0f} MiB" if w.peak_rss_mb else "")
            )
        if self.overhead_s_per_scene is not None:
            out.append(
                f"[fleet] Ray overhead per {unit} (round trip minus busy time, mean): "
                f"{1000 * self.overhead_s_per_scene:.1f} ms"
            )
        for f in self.failures:
            out.append(f"[fleet] FAILED {f['scene']} after {plural(f['attempts'], 'attempt')}: {f['error']}")
        return out


# -- connecting ----------------------------------------------------------------------------------


def _probe(address: str, timeout: float = 5.0) -> None:
    """TCP-connect to host:port of `address` (ray://host:port or host:port); UsageError if it fails."""
    hostport = address.removeprefix("ray://")
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit():
        raise UsageError(f"--ray: expected auto, HOST:PORT or ray://HOST:PORT, got {address!r}")
    try:
        with socket.create_connection((host, int(port)), timeout=timeout):
            pass
    except OSError as e:
        raise UsageError(f"--ray: cannot reach a Ray cluster at {address} ({e})") from None


def connect(address: str | None, num_cpus: int | None = None) -> bool:
    """Start or join Ray -> True when this call started it (and must shut it down).

    address None: a local instance sized to the machine; "auto": the cluster of this node;
    "HOST:PORT" / "ray://HOST:PORT": that cluster (probed first, so a wrong address fails fast).
    """
    import ray

    if ray.is_initialized():
        return False
    kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": True, "configure_logging": False}
    if address is None:
        ray.init(num_cpus=num_cpus, **kwargs)
        return True
    try:
        ray.init(address=address, **kwargs)
    except (ConnectionError, RuntimeError, ValueError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise UsageError(f"--ray: cannot join the Ray cluster at {address} ({first})") from None
    return True


# -- the driver ----------------------------------------------------------------------------------


def _is_worker_loss(err) -> bool:
    """True for failures of the worker rather than of the scene (retry them elsewhere)."""
    import ray.exceptions as rex

    if isinstance(err, rex.RayTaskError) and not isinstance(err, rex.RayActorError):
        return False  # the scene's own code raised: deterministic
    return isinstance(err, rex.RayError)


def _error_line(err) -> str:
    """The last line of a Ray task error (the scene's own exception), or the error's first line."""
    import ray.exceptions as rex

    cause = getattr(err, "cause", None) if isinstance(err, rex.RayTaskError) else None
    if cause is not None:
        return f"{type(cause).__name__}: {cause}".splitlines()[0]
    text = str(err).strip().splitlines()
    return text[-1] if text else type(err).__name__


class _Progress:
    """One bar for the whole run: frames (with frames/s over the pool), scenes, retries, failures.

    The frames of running scenes are counted as the workers report them (`frames_seen`) and taken
    off again when a scene's worker dies (`scene_lost`). bar False (or no tqdm): one line per
    ended scene instead.
    """

    def __init__(self, total_frames: int, total_scenes: int, bar: bool, unit: str = "scene"):
        self.total_scenes, self.scenes, self.frames, self.t0 = total_scenes, 0, 0, time.perf_counter()
        self.unit = unit
        self.credited: dict[str, int] = {}  # scene -> frames of it on the bar so far
        self.bar = progress_bar(total_frames, f"{unit}s 0/{total_scenes}", wanted=bar, dynamic_ncols=True)

    def frames_seen(self, scene: str, n: int) -> None:
        delta = n - self.credited.get(scene, 0)
        if self.bar is not None and delta > 0:
            self.credited[scene] = n
            self.bar.update(delta)

    def scene_lost(self, scene: str) -> None:
        n = self.credited.pop(scene, 0)
        if self.bar is not None and n:
            self.bar.update(-n)

    def update(self, scene: str, frames: int, retries: int, failed: int, ok: bool = True) -> None:
        """A scene ended: `frames` frames written (ok) or the scene failed (its frames leave the total)."""
        self.scenes += 1
        self.frames += frames if ok else 0
        credited = self.credited.pop(scene, 0)
        if self.bar is not None:
            self.bar.set_description(f"{self.unit}s {self.scenes}/{self.total_scenes}", refresh=False)
            self.bar.set_postfix(retries=retries, failed=failed, refresh=False)
            if not ok:
                self.bar.total -= frames
            self.bar.update((frames if ok else 0) - credited)
        else:
            dt = time.perf_counter() - self.t0
            print(
                f"[fleet] {self.unit}s {self.scenes}/{self.total_scenes}, {plural(self.frames, 'frame')}, "
                f"{self.frames / max(dt, 1e-9):.2f} frames/s, retries {retries}, failed {failed}",
                file=sys.stderr,
            )

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def run_on_ray(
    model_dir,
    dataroot,
    out_dir,
    *,
    version: str | None = None,
    split: str | None = None,
    tracking: str = "paper",
    mode: Mode = DEFAULT_MODE,
    address: str | None = None,
    workers: int | None = None,
    threads_per_worker: int = 1,
    max_retries: int = 2,
    scenes: list[str] | None = None,
    progress: bool = True,
    monitor: Callable[[dict], None] | None = None,
    log=print,
    bags=None,
) -> int:
    """Run the scenes of DATAROOT not yet in OUT over a pool of Ray actors -> exit code (0, 1 or 2).

    workers: pool size (default: the cluster's CPUs // threads_per_worker); max_retries: how many
    times a scene whose worker died is run again; mode: the runtime.backends.Mode of each worker's
    runtime.Engine (DEFAULT_MODE: onnxruntime, the model folder's precision); scenes: restrict to these names; progress: a
    tqdm bar (False: one line per scene). monitor(info)
    is called about every 0.2 s from the driver loop with {slot: {pid, host, scene}} of the busy
    workers (the tests kill workers from it). Writes OUT/scenes/*.json (scenes.write_scene_result),
    the merged submissions (scenes.merge_results), OUT/failures.json and OUT/fleet_summary.json.
    bags: a runtime.apps.bag.BagSet in place of the dataset: each recording is one unit of work and
    writes OUT/<name>/tracks.jsonl and summary.json (a damaged bag counts as failed, its frames kept).
    """
    job = FleetJob(
        model_dir=Path(model_dir),
        dataroot=str(dataroot),
        out_dir=Path(out_dir),
        version=version,
        split=split,
        tracking=tracking,
        mode=mode,
        address=address,
        workers=workers,
        threads=threads_per_worker,
        max_retries=max_retries,
        bags=bags,
    )
    return run_cli(PROG, lambda: _run(job, only=scenes, progress=progress, monitor=monitor, log=log))


@dataclass
class FleetJob:
    """The settings of one fleet run: what every worker is started with, and the driver's pool."""

    model_dir: Path
    dataroot: str  # a path every node sees (made absolute by `_run`)
    out_dir: Path
    version: str | None
    split: str | None  # a split name or a JSON file of scene names (made absolute by `_run`)
    tracking: str
    mode: Mode  # each worker's Engine
    address: str | None
    workers: int | None
    threads: int  # onnxruntime threads per worker
    max_retries: int
    bags: Any = None  # a runtime.apps.bag.BagSet: recordings in place of the dataset
    plan: Plan | None = None  # OUT's runtime.apps.resume.Plan (set by the driver before any unit runs)

    @property
    def noun(self) -> str:
        return "scene" if self.bags is None else "bag"

    def check(self) -> None:
        """UsageError naming the first bad pool setting."""
        if not isinstance(self.threads, int) or self.threads < 1:
            raise UsageError(f"--threads-per-worker: expected a positive int, got {self.threads!r}")
        if self.workers is not None and (not isinstance(self.workers, int) or self.workers < 1):
            raise UsageError(f"--workers: expected a positive int, got {self.workers!r}")
        if not isinstance(self.max_retries, int) or self.max_retries < 0:
            raise UsageError(f"--max-retries: expected an int >= 0, got {self.max_retries!r}")

    def worker_args(self, model_key: str, model_refs: dict) -> tuple:
        """The arguments of `SceneWorker`."""
        return (
            model_key,
            [model_refs],
            self.dataroot,
            self.version,
            self.split,
            self.threads,
            self.tracking,
            self.mode,
            None if self.bags is None else self.bags.bag_rig.to_dict(),
        )

    def unit(self, name: str):
        """What a worker's run() takes for the unit `name`: the scene name, or (name, bag path, decode_reduce)."""
        return name if self.bags is None else (name, self.bags.paths[name], self.bags.decode_reduce)

    def write(self, name: str, result) -> str | None:
        """Write a finished unit into OUT (atomically, its completion record last); returns the damage of
        a bag, if any."""
        assert self.plan is not None, "the driver plans OUT before any unit runs"
        if self.bags is None:
            scene_files.write_scene_result(self.out_dir, name, result, self.plan.record(name))
            return None
        from runtime.apps.bag import TRACKS_FILE, write_submissions
        from runtime.atomic import write_text_atomic

        out = self.bags.out_of(self.out_dir, name)
        out.mkdir(parents=True, exist_ok=True)
        write_text_atomic(out / TRACKS_FILE, result["tracks"])
        # the nuScenes submissions come from tracks.jsonl, as on the single-process path (before the record)
        write_submissions(out, out / TRACKS_FILE, self.bags.bag_rig)
        damage = result["summary"].get("damaged")
        self.bags.write_summary(self.out_dir, name, result["summary"], self.plan.record(name, damage=damage))
        return damage


def _run(job: FleetJob, *, only, progress, monitor, log) -> int:
    t_start = time.perf_counter()
    try:
        import ray
    except ImportError:
        raise UsageError('--ray: Ray is not installed (pip install "sparse4d-edge[fleet]")') from None
    job.check()
    if job.address is not None and job.address != "auto" and not ray.is_initialized():
        _probe(job.address)  # a wrong address fails before anything is read
    files, model_key = model_files(job.model_dir)
    if job.mode.backend == "auto":  # tuned once here, so the workers of this machine read the cache, not tune at once
        from runtime.manifest import read_manifest
        from runtime.tune import tuning_for

        tuning_for(job.model_dir, read_manifest(job.model_dir), job.threads)
    if job.bags is not None:
        return _run_bags(
            ray, job, files, model_key, only=only, progress=progress, monitor=monitor, log=log, t_start=t_start
        )
    job.dataroot = str(Path(job.dataroot).resolve())
    if job.split is not None and job.split.endswith(".json") and Path(job.split).is_file():
        job.split = str(Path(job.split).resolve())  # a scene-list file: the workers open it too

    from runtime.dataset import NuScenesDataset

    try:
        dataset = NuScenesDataset(job.dataroot, version=job.version, split=job.split)
    except (FileNotFoundError, ValueError) as e:
        raise UsageError(f"dataroot: {e}") from None
    frames_of = {s.name: len(s.sample_tokens) for s in dataset.scenes}
    names = [s.name for s in dataset.scenes]
    if only is not None:
        unknown = sorted(set(only) - set(names))
        if unknown:
            raise UsageError(f"--scenes: not in the dataset: {', '.join(unknown)}")
        names = [n for n in names if n in set(only)]
    # as the single-process path
    units = scene_files.DatasetScenes(dataset)
    plan = job.plan = prepare_out(job.out_dir, job.model_dir, units, job.tracking, names, mode=job.mode)
    for line in rerun_lines(plan, units):
        log(f"[{PROG}] {line}")

    def merge() -> None:
        merged = scene_files.merge_results(job.out_dir, dataset, plan.settings)
        for name, why in merged["stale"].items():
            log(f"[{PROG}] {name}: not merged: {why} (run it again with --scenes {name})")

    return _pool_and_summary(
        ray,
        job,
        names,
        plan.done,
        frames_of,
        files,
        model_key,
        progress,
        monitor,
        log,
        t_start,
        merge=merge,
    )


def _run_bags(ray, job: FleetJob, files, model_key, *, only, progress, monitor, log, t_start) -> int:
    """The recordings of job.bags over the pool (as _run does for the scenes of a dataset)."""
    bags = job.bags
    names = [n for n in bags.names if only is None or n in set(only)]
    frames_of = {n: bags.anchors(n) for n in names}
    job.plan = prepare_out(job.out_dir, job.model_dir, bags, job.tracking, names, mode=job.mode)
    from runtime.apps.bag import TRACKS_FILE

    for name in names:
        if name in job.plan.done:
            log(f"[{PROG}] {bags.paths[name]}: done before ({bags.out_of(job.out_dir, name) / TRACKS_FILE}), skipped")
    for line in rerun_lines(job.plan, bags):
        log(f"[{PROG}] {line}")
    return _pool_and_summary(
        ray, job, names, job.plan.done, frames_of, files, model_key, progress, monitor, log, t_start
    )


def _pool_and_summary(
    ray, job: FleetJob, names, done_before, frames_of, files, model_key, progress, monitor, log, t_start, merge=None
) -> int:
    """Run the units of `names` not in done_before over the pool, merge (the dataset's submissions), and
    write OUT/failures.json and OUT/fleet_summary.json -> the exit code (1 when some unit failed)."""
    todo = [n for n in names if n not in done_before]
    summary = FleetSummary(
        scenes_total=len(names),
        scenes_skipped=len(names) - len(todo),
        threads_per_worker=job.threads,
        address=job.address,
        unit=job.noun,
    )
    failures: list[dict] = []
    started = False
    if todo:
        started = connect(job.address)
        try:
            pool = _Pool(ray, job, files, model_key, summary, log)
            failures = pool.failures
            pool.run(todo, frames_of, progress, monitor, t_start)
        finally:
            if started:
                ray.shutdown()
    if merge is not None:
        merge()
    out_dir = job.out_dir
    summary.failures = failures
    summary.wall_s = time.perf_counter() - t_start
    write_json(out_dir / FAILURES_FILE, failures)
    environment = run_environment(
        job.model_dir, job.threads, mode=job.mode
    )  # the driver's CPU and versions; each worker's CPU is in its entry
    write_json(out_dir / SUMMARY_FILE, {**summary.to_json(), "environment": environment})
    for line in summary.lines():
        log(line)
    return 1 if failures else 0


class _Pool:
    """The driver's pool of SceneWorker actors, one per slot: `run` starts them, feeds them the units one
    at a time until each is written or failed, and kills them at the end. A slot whose actor dies gets a
    new one; `_start` is the one place an actor is started and `_started` the one place its ready()
    answer is taken in. What happened is in `summary` (FleetSummary) and `failures` ([{scene, error,
    attempts}])."""

    def __init__(self, ray, job: FleetJob, files: dict[str, Path], model_key: str, summary: FleetSummary, log):
        self.ray, self.job, self.summary, self.log = ray, job, summary, log
        self.files, self.model_key = files, model_key
        self.failures: list[dict] = []
        self.cpus = int(ray.cluster_resources().get("CPU", 0))
        self.actors: dict[int, Any] = {}  # slot -> Ray actor handle (its methods are resolved at run time)
        self.starting: dict = {}  # ready ref -> slot
        self.idle: list[int] = []  # the slots with a started actor and no unit
        self.stats: list[WorkerStats] = []

    def size(self, units: int) -> int:
        """The pool's actors: --workers, else the cluster's CPUs // --threads-per-worker, at most `units`.
        UsageError when a local instance has too few CPUs for what was asked."""
        job, cpus = self.job, self.cpus
        n = job.workers if job.workers is not None else max(1, cpus // job.threads)
        if job.address is None and n * job.threads > cpus:
            raise UsageError(
                f"--workers {n} x --threads-per-worker {job.threads}: needs {plural(n * job.threads, 'CPU')}, "
                f"the local Ray instance has {cpus}"
            )
        return min(n, units)

    def run(self, todo: list[str], frames_of: dict[str, int], progress: bool, monitor, t_start: float) -> None:
        """Start the actors, feed them the units of `todo` until every one is written or failed."""
        job, ray, cpus = self.job, self.ray, self.cpus
        n = self.size(len(todo))
        self.log(
            f"[fleet] {plural(len(todo), job.noun)} ({plural(sum(frames_of[s] for s in todo), 'frame')}) over "
            f"{plural(n, 'worker')} x {plural(job.threads, 'thread')} on "
            f"{'a local Ray instance' if job.address is None else job.address} ({plural(cpus, 'CPU')})"
        )
        # One object per file, so a worker holds one file at a time; the list keeps Ray from resolving them.
        self.refs = {name: ray.put(path.read_bytes()) for name, path in self.files.items()}
        # max_concurrency 2: `progress` is answered while `run` works (the driver sends one scene at a time).
        self.actor_class = ray.remote(SceneWorker).options(
            num_cpus=job.threads, max_restarts=0, max_task_retries=0, max_concurrency=2, scheduling_strategy="SPREAD"
        )
        self.stats = [WorkerStats(slot=i) for i in range(n)]
        self.frames_of = frames_of
        try:
            for i in range(n):
                self._start(i)
            self._wait_for_the_first(n)
            t_pool = time.perf_counter()
            self.summary.startup_s = t_pool - t_start
            self.queue = deque(todo)
            self.attempts = {s: 0 for s in todo}
            self.inflight: dict = {}  # run ref -> (slot, scene, t_submit)
            self.overheads: list[float] = []
            self.bar = _Progress(sum(frames_of[s] for s in todo), len(todo), progress, job.noun)
            self.asked: dict = {}  # progress ref -> slot
            self.last_ask = 0.0
            try:
                self._feed(monitor)
            finally:
                self.bar.close()
                self.summary.pool_s = time.perf_counter() - t_pool
                self.summary.workers = self.stats
                self.summary.overhead_s_per_scene = (
                    sum(self.overheads) / len(self.overheads) if self.overheads else None
                )
        finally:
            for a in self.actors.values():
                with suppress(Exception):
                    ray.kill(a)

    def _start(self, slot: int) -> None:
        """Start a SceneWorker for `slot`; its ready() answer is awaited in `starting`."""
        actor = self.actor_class.remote(*self.job.worker_args(self.model_key, self.refs))
        self.actors[slot] = actor
        self.starting[actor.ready.remote()] = slot

    def _started(self, ref) -> tuple[int, str | None, bool]:
        """Take in the ready() answer `ref` -> (slot, why it cannot run scenes or None, whether its actor
        raised). A worker that can run scenes is recorded (host, node, CPU, pid) and idle."""
        slot = self.starting.pop(ref)
        try:
            info = self.ray.get(ref)
        except self.ray.exceptions.RayError as e:
            return slot, _error_line(e), True
        if info["error"]:
            if info.get("traceback"):
                print(f"[fleet] worker {slot}: {info['traceback']}", file=sys.stderr)
            return slot, info["error"], False
        w = self.stats[slot]
        w.host, w.node, w.cpu = info["host"], info["node"], info.get("cpu", "")
        w.pids.append(info["pid"])
        self.idle.append(slot)
        return slot, None, False

    def _wait_for_the_first(self, n: int) -> None:
        """Up front: the workers the cluster can place now must start (or say why they cannot) before any
        scene is sent; the others (an autoscaling cluster) join the pool when they come up."""
        ray, cpus, threads = self.ray, self.cpus, self.job.threads
        deadline = time.perf_counter() + READY_TIMEOUT_S
        placeable = max(1, min(n, cpus // threads))
        while self.starting and len(self.idle) < placeable:
            done, _ = ray.wait(list(self.starting), num_returns=1, timeout=max(0.0, deadline - time.perf_counter()))
            if not done:
                break
            slot, why, raised = self._started(done[0])
            if why is not None:
                raise UsageError(f"worker {slot} did not start: {why}" if raised else why)
        if not self.idle:
            raise UsageError(
                f"no worker started within {READY_TIMEOUT_S:.0f} s (the cluster has {plural(cpus, 'CPU')}, "
                f"each worker asks for {threads})"
            )
        if self.starting:
            self.log(
                f"[fleet] {len(self.starting)} of {plural(n, 'worker')} not started yet (the cluster has "
                f"{plural(cpus, 'CPU')}); "
                f"going on with {len(self.idle)}, the others join when they start"
            )

    def _feed(self, monitor) -> None:
        """Send the queued units to the idle workers and take in what comes back, until none is left."""
        ray = self.ray
        while self.queue or self.inflight:
            while self.queue and self.idle:
                slot, scene = self.idle.pop(0), self.queue.popleft()
                self.attempts[scene] += 1
                self.inflight[self.actors[slot].run.remote(self.job.unit(scene))] = (slot, scene, time.perf_counter())
            if not self.inflight and not self.starting:
                for scene in self.queue:
                    self._fail(
                        {"scene": scene, "error": "no live worker left to run it", "attempts": self.attempts[scene]}
                    )
                break
            if monitor is not None:
                monitor(
                    {
                        slot: {"pid": self.stats[slot].pids[-1], "host": self.stats[slot].host, "scene": scene}
                        for slot, scene, _ in self.inflight.values()
                    }
                )
            if self.bar.bar is not None:
                self._poll_progress()
            done, _ = ray.wait(list(self.inflight) + list(self.starting), num_returns=1, timeout=0.2)
            for ref in done:
                if ref in self.starting:  # a replacement actor came up (or did not)
                    slot, why, _raised = self._started(ref)
                    if why is not None:
                        self.log(f"[fleet] worker {slot} could not start: {why}")
                else:
                    self._finished(ref)

    def _fail(self, failure: dict) -> None:
        """Record the failure {scene, error, attempts} of a unit (its frames leave the bar's total)."""
        self.failures.append(failure)
        scene = failure["scene"]
        self.bar.update(scene, self.frames_of[scene], self.summary.retries, len(self.failures), ok=False)

    def _finished(self, ref) -> None:
        """Take in the answer of a worker's run(): write the unit, or retry / fail it."""
        slot, scene, t_submit = self.inflight.pop(ref)
        try:
            payload = self.ray.get(ref)
        except self.ray.exceptions.RayError as e:
            if _is_worker_loss(e):
                self._lost(slot, scene, _error_line(e))
            else:  # the scene's own code raised: deterministic, not retried
                failure = {"scene": scene, "error": _error_line(e), "attempts": self.attempts[scene]}
                if not isinstance(getattr(e, "cause", None), Sparse4DError):
                    failure["traceback"] = str(e).strip()  # a bug: Ray's text holds the worker's traceback
                self._fail(failure)
                self.idle.append(slot)
            return
        damage = self.job.write(scene, payload["result"])
        if damage is not None:
            self.failures.append(
                {"scene": scene, "error": f"damaged bag {damage}; the frames before it are kept", "attempts": 1}
            )
        frames = self.frames_of[scene]
        w = self.stats[slot]
        w.scenes, w.frames, w.busy_s = w.scenes + 1, w.frames + frames, w.busy_s + payload["busy_s"]
        if payload["peak_rss_mb"] is not None:
            w.peak_rss_mb = max(w.peak_rss_mb or 0.0, payload["peak_rss_mb"])
        self.overheads.append(time.perf_counter() - t_submit - payload["busy_s"])
        self.summary.scenes_done += 1
        self.summary.frames_done += frames
        self.idle.append(slot)
        self.bar.update(scene, frames, self.summary.retries, len(self.failures))

    def _lost(self, slot: int, scene: str, why: str) -> None:
        """The worker of `slot` is gone: retry `scene` elsewhere (up to --max-retries), refill the slot."""
        attempts, max_retries = self.attempts[scene], self.job.max_retries
        self.bar.scene_lost(scene)
        if attempts <= max_retries:
            self.summary.retries += 1
            self.queue.appendleft(scene)
            self.log(
                f"[fleet] worker {slot} (pid {self.stats[slot].pids[-1]}) lost during {scene}; "
                f"retrying it (attempt {attempts + 1} of {max_retries + 1})"
            )
        else:
            self._fail(
                {
                    "scene": scene,
                    "attempts": attempts,
                    "error": f"its worker died on each of its {plural(attempts, 'attempt')} (last: {why})",
                }
            )
        with suppress(Exception):  # already dead
            self.ray.kill(self.actors[slot])
        self.stats[slot].restarts += 1
        self._start(slot)

    def _poll_progress(self) -> None:
        """Ask the busy workers, about once a second, how far their scenes are (never blocks)."""
        ray = self.ray
        if self.asked:
            answered, _ = ray.wait(list(self.asked), num_returns=len(self.asked), timeout=0)
            for ref in answered:
                self.asked.pop(ref)
                with suppress(ray.exceptions.RayError):
                    got = ray.get(ref)
                    if got is not None and got[0] in {sc for _s, sc, _t in self.inflight.values()}:
                        self.bar.frames_seen(*got)
        if time.perf_counter() - self.last_ask >= 1.0 and not self.asked:
            self.last_ask = time.perf_counter()
            for slot, _scene, _t in self.inflight.values():
                self.asked[self.actors[slot].progress.remote()] = slot
