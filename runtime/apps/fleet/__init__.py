"""The Ray path of `sparse4d-run --ray [ADDRESS]`: the units of work of a run (the scenes of a dataset,
or recordings) over a pool of Ray actors.

    sparse4d-run --data DIR --model MODEL --out OUT --ray              # a local Ray instance sized to the machine
    sparse4d-run --data DIR --model MODEL --out OUT --ray auto         # join the cluster this node belongs to
    sparse4d-run --data DIR --model MODEL --out OUT --ray ray://HEAD:10001 --workers 16 --threads-per-worker 2

Sparse4D is temporal, so the unit of work is a scene (or a bag): one runtime.apps.source.WorkSource.
Each actor (`worker.UnitWorker`) loads one `runtime.Engine` once, opens the source on its node and
runs whole units with its `run` (a fresh Session per unit, in temporal order), returning the result
(a scene's samples, a bag's lines of tracks.jsonl). The driver prepares OUT with
`resume.prepare_out` (which also finds the units finished before, skipped, and says why each other
result there is run again), writes each returned result with the source's `write` (atomic, with its
completion record) and ends with its `merge` (a dataset's submissions): outputs and resumption are
those of the single-process path, and so are the bytes.

The package: `ship` (the model through the object store), `worker` (the actor), `pool` (connecting,
the pool, its accounts and progress) and `driver` (FleetJob, run_job, run_on_ray).

- The model folder travels through the object store (one object per file of the manifest), is
  written once per node under $SPARSE4D_FLEET_CACHE (default: <node temp dir>/sparse4d-fleet),
  keyed by the manifest's sha256, and each file is checked against the manifest's sha256.
  Worker nodes need no shared filesystem for it. The cache may be deleted when no run starts.
- The dataset is read by the workers from DATAROOT, a path every node must see.
- Faults: a worker that dies (killed, out of memory, node lost) costs the unit it was running;
  the unit goes back to the queue for another actor, up to `max_retries` retries, and the dead
  actor is replaced. An exception raised by the unit itself (a corrupt image) is deterministic:
  it is not retried but reported by name in OUT/failures.json and the summary (with the
  worker's traceback where the exception is not of the runtime.errors family: a bug); the rest
  of the run completes and the exit code is 1.
- Exit codes: 0 all units done, 1 some unit failed (or a bag was damaged), 2 bad input found before any work
  (the address, the model folder, the dataset path on a worker).

Ray is imported only here, only when `--ray` is given (`pip install "sparse4d-edge[fleet]"`).
"""

from .driver import FAILURES_FILE, PROG, SUMMARY_FILE, FleetJob, JobRecord, run_job, run_on_ray
from .pool import READY_TIMEOUT_S, FleetSummary, WorkerStats, connect
from .ship import MODEL_CACHE, MODEL_CACHE_ENV, materialise_model, model_files
from .worker import UnitWorker, bug_traceback

__all__ = [
    "FAILURES_FILE",
    "MODEL_CACHE",
    "MODEL_CACHE_ENV",
    "PROG",
    "READY_TIMEOUT_S",
    "SUMMARY_FILE",
    "FleetJob",
    "FleetSummary",
    "JobRecord",
    "UnitWorker",
    "WorkerStats",
    "bug_traceback",
    "connect",
    "materialise_model",
    "model_files",
    "run_job",
    "run_on_ray",
]
