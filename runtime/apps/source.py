"""One unit of work of sparse4d-run: a scene of a dataset or a recording, behind one interface.

    source = DatasetScenes(dataset, names)            # runtime.apps.scenes
    source = BagSet(bag_rig_json, paths, single=...)  # runtime.apps.bag_runner
    check_cameras(engine, source)                     # the model's cameras against the input's
    result = source.run(engine, name, bank=...)       # one fresh Session (InstanceBankConfig) over one unit
    source.write(OUT, name, result, plan)             # its result, with its completion record

The single-process loop (runtime.apps.run) and the Ray pool (runtime.apps.fleet) both loop over a
WorkSource; neither knows which kind it is. The helpers below are the pieces the two kinds share:
the camera-count check, the `--scenes` selection, the per-frame timing loop, the frame rates of a
run and the list form of a Session Result's arrays.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, TypeVar

import numpy as np

from runtime.apps import UsageError, plural
from runtime.apps.resume import Plan, Units

T = TypeVar("T")
R = TypeVar("R")


class WorkSource(Units, Protocol):
    """The units of work of one run (and the resume.Units of their results).

    names: the units of this run, in order; cameras, camera_flag, camera_owner: the input's camera
    names, the flag that names them and how a message says so ("the dataset has"); frames(name):
    the frames a unit is expected to have (progress); run: one unit through a fresh runtime.Session
    of the bank settings `bank` (a runtime.InstanceBankConfig) -> its result (picklable: the Ray worker returns it); write: the result into OUT with its
    completion record (plan.record), returns where a damaged unit ended (None when clean);
    result_path: the file a "done before" line names (None: such units are only counted); lines: the console lines of a
    finished unit; describe(): the input in a few words, for the run's first line (None: no such line); worker_source(): what a Ray worker opens
    (open() -> the WorkSource on that node); merge: what a run ends with once every unit is written
    (a dataset's submissions), -> its console lines; finish: the end of a single-process run (the
    merged submissions and run_summary.json, or several bags' summary.json) -> (notes for stderr,
    what was written for stdout, exit code).
    """

    names: list[str]
    cameras: list[str]
    camera_flag: str
    camera_owner: str

    def frames(self, name: str) -> int: ...

    def run(
        self,
        engine: Any,
        name: str,
        *,
        bank: Any,
        on_frame: Callable[[int, float], None] | None = None,
        on_open: Callable[[], None] | None = None,
        viewers: Any = (),
    ) -> Any: ...

    def write(
        self, out_dir: Path, name: str, result: Any, plan: Plan, environment: dict | None = None
    ) -> str | None: ...

    def result_path(self, out_dir: Path, name: str) -> Path | None: ...

    def lines(self, out_dir: Path, name: str, result: Any) -> list[str]: ...

    def describe(self) -> str | None: ...

    def worker_source(self) -> Any: ...

    def merge(self, out_dir: Path, plan: Plan) -> list[str]: ...

    def finish(self, out_dir: Path, plan: Plan, results: dict, totals: dict) -> tuple[list[str], list[str], int]: ...


def check_cameras(engine: Any, source: WorkSource) -> None:
    """UsageError naming source.camera_flag when the model takes another number of cameras than the input has."""
    if engine.num_cams != len(source.cameras):
        raise UsageError(
            f"{source.camera_flag}: the model takes {plural(engine.num_cams, 'camera')}, {source.camera_owner} "
            f"{len(source.cameras)} ({source.cameras})"
        )


def select(names: list[str], only: Iterable[str] | None, noun: str) -> list[str]:
    """The names of `names` that `only` (--scenes) keeps, in their order; UsageError naming the first unknown one."""
    if only is None:
        return list(names)
    wanted = list(only)
    unknown = [n for n in wanted if n not in names]
    if unknown:
        raise UsageError(f"--scenes: {unknown[0]!r} is not a {noun} of this run ({noun}s: {names})")
    return [n for n in names if n in set(wanted)]


def plan_lines(source: WorkSource, out_dir: Path, plan: Plan) -> list[str]:
    """The console lines of a plan: "LABEL: done before (PATH), skipped" (where the source names a
    result_path) and "LABEL: WHY, rerun", in unit order."""
    out = []
    for name in plan.names:
        path = source.result_path(out_dir, name) if name in plan.done else None
        if path is not None:
            out.append(f"{source.label(name)}: done before ({path}), skipped")
        elif name in plan.rerun:
            out.append(f"{source.label(name)}: {plan.rerun[name]}, rerun")
    return out


@dataclass
class FrameClock:
    """Seconds per frame of one unit: read_s (reading and decoding the inputs), step_s (Session.step)."""

    read_s: list[float] = field(default_factory=list)
    step_s: list[float] = field(default_factory=list)

    def run(
        self, items: Iterable[T], step: Callable[[T], R], on_frame: Callable[[int, float], None] | None = None
    ) -> Iterator[tuple[T, R]]:
        """Yield (item, step(item)) for each item, timing the next(items) as reading and step as stepping;
        on_frame(index, seconds) once the caller has taken each pair in (outside the timings)."""
        it = iter(items)
        while True:
            t0 = time.perf_counter()
            item = next(it, None)
            t1 = time.perf_counter()
            if item is None:
                return
            out = step(item)
            t2 = time.perf_counter()
            self.read_s.append(t1 - t0)
            self.step_s.append(t2 - t1)
            yield item, out
            if on_frame is not None:
                on_frame(len(self.step_s) - 1, t2 - t0)


def rates(read_s: list[float], step_s: list[float]) -> dict:
    """{fps_end_to_end (reading + Session.step), fps_session_step} of a run's frames (None without frames)."""
    n, read, step = len(step_s), sum(read_s), sum(step_s)
    return {
        "fps_end_to_end": n / (read + step) if n and read + step > 0 else None,
        "fps_session_step": n / step if n and step > 0 else None,
    }


def floats(a: Any) -> list:
    """An array as nested lists of float64 (a result file's form)."""
    return np.asarray(a, dtype=np.float64).tolist()


def ints(a: Any) -> list:
    """An array as a list of int64 (class ids, track ids)."""
    return np.asarray(a, dtype=np.int64).tolist()


def detections_of(d: dict) -> Any:
    """The runtime.decode.Detections of a stored result (boxes [N, 10], scores, cls_scores,
    labels: the class ids, track_ids): the inverse of floats/ints."""
    from runtime.decode import Detections

    return Detections(
        boxes=np.asarray(d["boxes"], np.float64).reshape(-1, 10),
        scores=np.asarray(d["scores"], np.float64),
        cls_scores=np.asarray(d["cls_scores"], np.float64),
        labels=np.asarray(d["labels"], np.int64),
        track_ids=np.asarray(d["track_ids"], np.int64),
    )
