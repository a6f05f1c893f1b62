"""The fleet driver's pool: connecting to Ray, the pool of UnitWorker actors (fed one unit at a time,
a dead actor replaced, its unit retried), the accounts (WorkerStats, FleetSummary) and the progress bar."""

from __future__ import annotations

import socket
import sys
import time
from collections import deque
from contextlib import suppress
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from runtime.errors import Sparse4DError
from runtime.progress import progress_bar

from .. import UsageError, plural
from .worker import UnitWorker

if TYPE_CHECKING:
    from .driver import FleetJob

READY_TIMEOUT_S = 300.0  # how long the driver waits for the first worker to start


# -- accounting ----------------------------------------------------------------------------------


@dataclass
class WorkerStats:
    """What one pool slot did; a slot whose actor died is refilled by a new actor (restarts)."""

    slot: int
    host: str = ""
    node: str = ""
    pids: list = field(default_factory=list)
    units: int = 0
    frames: int = 0
    busy_s: float = 0.0
    restarts: int = 0
    peak_rss_mb: float | None = None  # the largest of its actors' peak resident memory
    cpu: str = ""  # the CPU of its node: model (ISA class, cores)


@dataclass
class FleetSummary:
    """The run as the summary and OUT/fleet_summary.json report it."""

    units_total: int
    units_skipped: int  # finished by an earlier run
    units_done: int = 0
    frames_done: int = 0
    wall_s: float = 0.0
    startup_s: float = 0.0  # connecting to Ray and starting the actors (model shipped and loaded)
    pool_s: float = 0.0  # first scene sent -> last result in: the pool's working time
    retries: int = 0
    workers: list = field(default_factory=list)  # [WorkerStats]
    failures: list = field(default_factory=list)  # [{unit, error, attempts}]
    overhead_s_per_unit: float | None = None  # driver round trip minus the actor's busy time, mean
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
            f"[fleet] {plural(self.units_done, unit)}, {plural(self.frames_done, 'frame')} in {self.wall_s:.1f} s "
            f"({self.startup_s:.1f} s starting Ray and the workers, then {self.fps:.2f} frames/s over "
            f"{plural(len(self.workers), 'worker')} x {plural(self.threads_per_worker, 'thread')}); "
            f"{self.units_skipped} skipped (done before), {plural(self.retries, 'retry', 'retries')}, "
            f"{len(self.failures)} failed"
        )
        if self.units_done == 0 and not self.failures and self.units_skipped == self.units_total:
            what = f"the {unit} was" if self.units_total == 1 else f"all {self.units_total} {unit}s were"
            merged = {"scene": "; merged them" if self.units_total > 1 else "; merged it"}.get(unit, "")
            head = f"[fleet] {what} finished by an earlier run{merged}"
        out = [head]
        for w in self.workers:
            w = w if isinstance(w, WorkerStats) else WorkerStats(**w)
            fps = w.frames / w.busy_s if w.busy_s > 0 else 0.0
            out.append(
                f"[fleet]   worker {w.slot} on {w.host or '?'}: {plural(w.units, unit)}, {plural(w.frames, 'frame')}, "
                f"busy {w.busy_s:.1f} s ({fps:.2f} frames/s busy), restarts {w.restarts}"
                + (f", peak RSS {w.peak_rss_mb:.0f} MiB" if w.peak_rss_mb else "")
            )
        if self.overhead_s_per_unit is not None:
            out.append(
                f"[fleet] Ray overhead per {unit} (round trip minus busy time, mean): "
                f"{1000 * self.overhead_s_per_unit:.1f} ms"
            )
        for f in self.failures:
            out.append(f"[fleet] FAILED {f['unit']} after {plural(f['attempts'], 'attempt')}: {f['error']}")
        return out


# -- connecting ----------------------------------------------------------------------------------


def probe(address: str, timeout: float = 5.0) -> None:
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
    """True for failures of the worker rather than of the unit (retry them elsewhere)."""
    import ray.exceptions as rex

    if isinstance(err, rex.RayTaskError) and not isinstance(err, rex.RayActorError):
        return False  # the unit's own code raised: deterministic
    return isinstance(err, rex.RayError)


def _error_line(err) -> str:
    """The last line of a Ray task error (the unit's own exception), or the error's first line."""
    import ray.exceptions as rex

    cause = getattr(err, "cause", None) if isinstance(err, rex.RayTaskError) else None
    if cause is not None:
        return f"{type(cause).__name__}: {cause}".splitlines()[0]
    text = str(err).strip().splitlines()
    return text[-1] if text else type(err).__name__


class _Progress:
    """One bar for the whole run: frames (with frames/s over the pool), units, retries, failures.

    The frames of running units are counted as the workers report them (`frames_seen`) and taken
    off again when a unit's worker dies (`unit_lost`). bar False (or no tqdm): one line per
    ended unit instead.
    """

    def __init__(self, total_frames: int, total_units: int, bar: bool, unit: str = "scene"):
        self.total_units, self.units, self.frames, self.t0 = total_units, 0, 0, time.perf_counter()
        self.unit = unit
        self.credited: dict[str, int] = {}  # unit -> frames of it on the bar so far
        self.bar = progress_bar(total_frames, f"{unit}s 0/{total_units}", wanted=bar, dynamic_ncols=True)

    def frames_seen(self, unit: str, n: int) -> None:
        delta = n - self.credited.get(unit, 0)
        if self.bar is not None and delta > 0:
            self.credited[unit] = n
            self.bar.update(delta)

    def unit_lost(self, unit: str) -> None:
        n = self.credited.pop(unit, 0)
        if self.bar is not None and n:
            self.bar.update(-n)

    def update(self, unit: str, frames: int, retries: int, failed: int, ok: bool = True) -> None:
        """A unit ended: `frames` frames written (ok) or the unit failed (its frames leave the total)."""
        self.units += 1
        self.frames += frames if ok else 0
        credited = self.credited.pop(unit, 0)
        if self.bar is not None:
            self.bar.set_description(f"{self.unit}s {self.units}/{self.total_units}", refresh=False)
            self.bar.set_postfix(retries=retries, failed=failed, refresh=False)
            if not ok:
                self.bar.total -= frames
            self.bar.update((frames if ok else 0) - credited)
        else:
            dt = time.perf_counter() - self.t0
            print(
                f"[fleet] {self.unit}s {self.units}/{self.total_units}, {plural(self.frames, 'frame')}, "
                f"{self.frames / max(dt, 1e-9):.2f} frames/s, retries {retries}, failed {failed}",
                file=sys.stderr,
            )

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


class Pool:
    """The driver's pool of UnitWorker actors, one per slot: `run` starts them, feeds them the units one
    at a time until each is written or failed, and kills them at the end. A slot whose actor dies gets a
    new one; `_start` is the one place an actor is started and `_started` the one place its ready()
    answer is taken in. What happened is in `summary` (FleetSummary) and `failures` ([{scene (the unit), error,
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
        n = job.record.workers if job.record.workers is not None else max(1, cpus // job.record.threads)
        if job.record.address is None and n * job.record.threads > cpus:
            raise UsageError(
                f"--workers {n} x --threads-per-worker {job.record.threads}: needs {plural(n * job.record.threads, 'CPU')}, "
                f"the local Ray instance has {cpus}"
            )
        return min(n, units)

    def run(self, todo: list[str], frames_of: dict[str, int], progress: bool, monitor, t_start: float) -> None:
        """Start the actors, feed them the units of `todo` until every one is written or failed."""
        job, ray, cpus = self.job, self.ray, self.cpus
        n = self.size(len(todo))
        self.log(
            f"[fleet] {plural(len(todo), job.noun)} ({plural(sum(frames_of[s] for s in todo), 'frame')}) over "
            f"{plural(n, 'worker')} x {plural(job.record.threads, 'thread')} on "
            f"{'a local Ray instance' if job.record.address is None else job.record.address} ({plural(cpus, 'CPU')})"
        )
        # One object per file, so a worker holds one file at a time; the list keeps Ray from resolving them.
        self.refs = {name: ray.put(path.read_bytes()) for name, path in self.files.items()}
        # max_concurrency 2: `progress` is answered while `run` works (the driver sends one unit at a time).
        self.actor_class = ray.remote(UnitWorker).options(
            num_cpus=job.record.threads,
            max_restarts=0,
            max_task_retries=0,
            max_concurrency=2,
            scheduling_strategy="SPREAD",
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
            self.inflight: dict = {}  # run ref -> (slot, unit, t_submit)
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
                self.summary.overhead_s_per_unit = sum(self.overheads) / len(self.overheads) if self.overheads else None
        finally:
            for a in self.actors.values():
                with suppress(Exception):
                    ray.kill(a)

    def _start(self, slot: int) -> None:
        """Start a UnitWorker for `slot`; its ready() answer is awaited in `starting`."""
        actor = self.actor_class.remote(**self.job.worker_arguments(self.model_key, self.refs))
        self.actors[slot] = actor
        self.starting[actor.ready.remote()] = slot

    def _started(self, ref) -> tuple[int, str | None, bool]:
        """Take in the ready() answer `ref` -> (slot, why it cannot run units or None, whether its actor
        raised). A worker that can run units is recorded (host, node, CPU, pid) and idle."""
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
        unit is sent; the others (an autoscaling cluster) join the pool when they come up."""
        ray, cpus, threads = self.ray, self.cpus, self.job.record.threads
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
                slot, unit = self.idle.pop(0), self.queue.popleft()
                self.attempts[unit] += 1
                self.inflight[self.actors[slot].run.remote(unit)] = (slot, unit, time.perf_counter())
            if not self.inflight and not self.starting:
                for unit in self.queue:
                    self._fail(
                        {"unit": unit, "error": "no live worker left to run it", "attempts": self.attempts[unit]}
                    )
                break
            if monitor is not None:
                monitor(
                    {
                        slot: {"pid": self.stats[slot].pids[-1], "host": self.stats[slot].host, "unit": unit}
                        for slot, unit, _ in self.inflight.values()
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
        """Record the failure {unit, error, attempts} of a unit (its frames leave the bar's total)."""
        self.failures.append(failure)
        unit = failure["unit"]
        self.bar.update(unit, self.frames_of[unit], self.summary.retries, len(self.failures), ok=False)

    def _finished(self, ref) -> None:
        """Take in the answer of a worker's run(): write the unit, or retry / fail it."""
        slot, unit, t_submit = self.inflight.pop(ref)
        try:
            payload = self.ray.get(ref)
        except self.ray.exceptions.RayError as e:
            if _is_worker_loss(e):
                self._lost(slot, unit, _error_line(e))
            else:  # the unit's own code raised: deterministic, not retried
                failure = {"unit": unit, "error": _error_line(e), "attempts": self.attempts[unit]}
                if not isinstance(getattr(e, "cause", None), Sparse4DError):
                    failure["traceback"] = str(e).strip()  # a bug: Ray's text holds the worker's traceback
                self._fail(failure)
                self.idle.append(slot)
            return
        damage = self.job.write(unit, payload["result"])
        if damage is not None:
            self.failures.append(
                {"unit": unit, "error": f"damaged bag {damage}; the frames before it are kept", "attempts": 1}
            )
        frames = self.frames_of[unit]
        w = self.stats[slot]
        w.units, w.frames, w.busy_s = w.units + 1, w.frames + frames, w.busy_s + payload["busy_s"]
        if payload["peak_rss_mb"] is not None:
            w.peak_rss_mb = max(w.peak_rss_mb or 0.0, payload["peak_rss_mb"])
        self.overheads.append(time.perf_counter() - t_submit - payload["busy_s"])
        self.summary.units_done += 1
        self.summary.frames_done += frames
        self.idle.append(slot)
        self.bar.update(unit, frames, self.summary.retries, len(self.failures))

    def _lost(self, slot: int, unit: str, why: str) -> None:
        """The worker of `slot` is gone: retry `unit` elsewhere (up to --max-retries), refill the slot."""
        attempts, max_retries = self.attempts[unit], self.job.record.max_retries
        self.bar.unit_lost(unit)
        if attempts <= max_retries:
            self.summary.retries += 1
            self.queue.appendleft(unit)
            self.log(
                f"[fleet] worker {slot} (pid {self.stats[slot].pids[-1]}) lost during {unit}; "
                f"retrying it (attempt {attempts + 1} of {max_retries + 1})"
            )
        else:
            self._fail(
                {
                    "unit": unit,
                    "attempts": attempts,
                    "error": f"its worker died on each of its {plural(attempts, 'attempt')} (last: {why})",
                }
            )
        with suppress(Exception):  # already dead
            self.ray.kill(self.actors[slot])
        self.stats[slot].restarts += 1
        self._start(slot)

    def _poll_progress(self) -> None:
        """Ask the busy workers, about once a second, how far their units are (never blocks)."""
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
            for slot, _unit, _t in self.inflight.values():
                self.asked[self.actors[slot].progress.remote()] = slot
