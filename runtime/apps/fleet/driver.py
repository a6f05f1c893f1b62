"""The fleet driver: one run's record (JobRecord), its job (FleetJob: a WorkSource, the record, OUT's plan),
run_job (the units of a source over the pool) and run_on_ray (the keyword form that builds the source)."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from runtime.backends import DEFAULT_MODE, Mode
from runtime.environment import run_environment
from runtime.instance_bank import InstanceBankConfig
from runtime.jsonio import write_json

from .. import UsageError
from ..cli import run_cli
from ..resume import Plan, prepare_out
from ..source import WorkSource, plan_lines, select
from .pool import FleetSummary, Pool, connect, probe
from .ship import model_files

PROG = "sparse4d-run"
FAILURES_FILE = "failures.json"
SUMMARY_FILE = "fleet_summary.json"


@dataclass(frozen=True)
class JobRecord:
    """The settings of one fleet run besides its units: the model, OUT, what every worker's Session and
    Engine are made with (bank: a runtime.InstanceBankConfig; mode, threads), and the pool (address,
    workers, max_retries)."""

    model_dir: Path
    out_dir: Path
    bank: InstanceBankConfig = field(default_factory=InstanceBankConfig)  # each worker's Session
    mode: Mode = DEFAULT_MODE  # each worker's Engine
    address: str | None = None  # None: a local Ray instance
    workers: int | None = None  # None: the cluster's CPUs // threads
    threads: int = 1  # onnxruntime threads per worker
    max_retries: int = 2

    def check(self) -> None:
        """UsageError naming the first bad pool setting."""
        if not isinstance(self.threads, int) or self.threads < 1:
            raise UsageError(f"--threads-per-worker: expected a positive int, got {self.threads!r}")
        if self.workers is not None and (not isinstance(self.workers, int) or self.workers < 1):
            raise UsageError(f"--workers: expected a positive int, got {self.workers!r}")
        if not isinstance(self.max_retries, int) or self.max_retries < 0:
            raise UsageError(f"--max-retries: expected an int >= 0, got {self.max_retries!r}")


@dataclass
class FleetJob:
    """One fleet run: its units (a runtime.apps.source.WorkSource), its record and OUT's plan."""

    source: WorkSource
    record: JobRecord
    plan: Plan

    @property
    def noun(self) -> str:
        return self.source.noun

    def worker_arguments(self, model_key: str, model_refs: dict) -> dict:
        """The keyword arguments of a worker.UnitWorker."""
        r = self.record
        return {
            "model_key": model_key,
            "model_refs": [model_refs],  # in a list, so Ray does not resolve every file at once
            "source": self.source.worker_source(),
            "threads": r.threads,
            "bank": r.bank,
            "mode": r.mode,
        }

    def write(self, name: str, result: Any) -> str | None:
        """Write a finished unit into OUT (atomically, its completion record last) -> where a damaged unit ended."""
        return self.source.write(self.record.out_dir, name, result, self.plan)


def run_job(
    source: WorkSource,
    record: JobRecord,
    *,
    progress: bool = True,
    monitor: Callable[[dict], None] | None = None,
    log=print,
) -> int:
    """Run the units of `source` (its names) not yet in OUT over a pool of Ray actors -> exit code (0 or 1;
    UsageError for bad input found before any work).

    progress: a tqdm bar (False: one line per unit); monitor(info) is called about every 0.2 s from the
    driver loop with {slot: {pid, host, scene (the unit)}} of the busy workers (the tests kill workers
    from it). Writes each unit's result (source.write), what the run ends with (source.merge),
    OUT/failures.json and OUT/fleet_summary.json. A damaged bag counts as failed, its frames kept.
    """
    t_start = time.perf_counter()
    try:
        import ray
    except ImportError:
        raise UsageError('--ray: Ray is not installed (pip install "sparse4d-edge[fleet]")') from None
    record.check()
    if record.address is not None and record.address != "auto" and not ray.is_initialized():
        probe(record.address)  # a wrong address fails before anything is read
    files, model_key = model_files(record.model_dir)
    if (
        record.mode.backend == "auto"
    ):  # tuned once here, so the workers of this machine read the cache, not tune at once
        from runtime.manifest import read_manifest
        from runtime.tune import tuning_for

        tuning_for(record.model_dir, read_manifest(record.model_dir), record.threads)
    names = source.names
    frames_of = {n: source.frames(n) for n in names}
    plan = prepare_out(record.out_dir, record.model_dir, source, record.bank, names, mode=record.mode)
    for line in plan_lines(source, record.out_dir, plan):
        log(f"[{PROG}] {line}")
    job = FleetJob(source, record, plan)
    todo = plan.todo
    summary = FleetSummary(
        units_total=len(names),
        units_skipped=len(names) - len(todo),
        threads_per_worker=record.threads,
        address=record.address,
        unit=source.noun,
    )
    failures: list[dict] = []
    if todo:
        started = connect(record.address)
        try:
            pool = Pool(ray, job, files, model_key, summary, log)
            failures = pool.failures
            pool.run(todo, frames_of, progress, monitor, t_start)
        finally:
            if started:
                ray.shutdown()
    for line in source.merge(record.out_dir, plan):
        log(f"[{PROG}] {line}")
    summary.failures = failures
    summary.wall_s = time.perf_counter() - t_start
    write_json(record.out_dir / FAILURES_FILE, failures)
    # the driver's CPU and versions; each worker's CPU is in its entry
    environment = run_environment(record.model_dir, record.threads, mode=record.mode)
    write_json(record.out_dir / SUMMARY_FILE, {**summary.to_json(), "environment": environment})
    for line in summary.lines():
        log(line)
    return 1 if failures else 0


def run_on_ray(
    model_dir,
    dataroot,
    out_dir,
    *,
    version: str | None = None,
    split: str | None = None,
    bank: InstanceBankConfig | None = None,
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
    """run_job for a caller with keywords (a script, the tests): the scenes of DATAROOT (version, split,
    `scenes` to keep) or, with bags (a runtime.apps.bag_runner.BagSet), those recordings -> the exit code,
    a UsageError as one line and 2 (runtime.apps.cli.run_cli). See run_job and JobRecord for the rest."""

    def source() -> WorkSource:
        if bags is not None:
            return bags if scenes is None else bags.only(select(bags.names, scenes, bags.noun))
        from runtime.apps.scenes import open_scenes

        return open_scenes(dataroot, version=version, split=split, only=scenes)

    record = JobRecord(
        model_dir=Path(model_dir),
        out_dir=Path(out_dir),
        bank=InstanceBankConfig() if bank is None else bank,
        mode=mode,
        address=address,
        workers=workers,
        threads=threads_per_worker,
        max_retries=max_retries,
    )
    return run_cli(PROG, lambda: run_job(source(), record, progress=progress, monitor=monitor, log=log))
