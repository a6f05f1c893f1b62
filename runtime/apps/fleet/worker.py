"""The fleet's Ray actor: one Engine, whole units of work (scenes or bags) of a runtime.apps.source.WorkSource."""

from __future__ import annotations

import os
import socket
import time
import traceback
from typing import Any, cast

from runtime.backends import DEFAULT_MODE, Mode
from runtime.cpuinfo import cpu_info
from runtime.environment import peak_rss_mb
from runtime.errors import Sparse4DError
from runtime.instance_bank import InstanceBankConfig

from .. import UsageError, first_line
from ..source import check_cameras
from .ship import materialise_model


def bug_traceback(exc: BaseException) -> str | None:
    """The formatted traceback of an exception that is not of the runtime.errors family (a bug), else None."""
    if isinstance(exc, Sparse4DError):
        return None
    return "".join(traceback.format_exception(type(exc), exc, exc.__traceback__)).rstrip()


class UnitWorker:
    """One Ray actor: one Engine, whole units of work. Wrapped with ray.remote by the pool.

    model_key, model_refs: the shipped model (runtime.apps.fleet.ship; the refs {name: object ref}
    wrapped in a list so Ray does not resolve them all at once); source: what the worker opens on its
    node (a WorkSource's worker_source(): open() -> the WorkSource, `what` the setting an error names).

    Construction never raises: an error (model that does not load, dataset path missing on this
    node, a model with another camera count) is kept and returned by `ready()`, so the driver can
    report it in one line; one that is not of the runtime.errors family (a bug) comes with its
    traceback, which the driver prints.
    """

    def __init__(
        self,
        *,
        model_key: str,
        model_refs: list,
        source: Any,
        threads: int,
        bank: InstanceBankConfig,
        mode: Mode = DEFAULT_MODE,
    ):
        import ray

        self.pid = os.getpid()
        self.node = ray.get_runtime_context().get_node_id()
        self.host = socket.gethostname()
        cpu = cpu_info()
        self.cpu = f"{cpu['model']} ({cpu['isa_class']}, {cpu['cores']} cores)"
        self.bank = bank
        self.error: str | None = None
        self.traceback: str | None = None
        try:
            refs = dict(model_refs[0])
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
        try:
            self.source = source.open()
        except Exception as e:  # noqa: BLE001 - reported to the driver: one line, and a bug's traceback
            self.error = f"{source.what}: cannot open {source} on node {self.host}: {type(e).__name__}: {first_line(e)}"
            self.traceback = bug_traceback(e)
            return
        try:
            check_cameras(self.engine, self.source)
        except UsageError as e:
            self.error = str(e)

    def ready(self) -> dict:
        """{pid, node, host, cpu, error (None when the worker can run units), traceback (of an error that
        is a bug, else None)}."""
        return {
            "pid": self.pid,
            "node": self.node,
            "host": self.host,
            "cpu": self.cpu,
            "error": self.error,
            "traceback": self.traceback,
        }

    def run(self, name: str) -> dict:
        """Run one whole unit -> {result (the source's: scenes.SceneResult, or a bag's BagResult with the
        lines of its tracks.jsonl), busy_s, pid, peak_rss_mb}."""
        if self.error is not None:
            raise RuntimeError(self.error)
        t0 = time.perf_counter()
        self.current = (name, 0)

        def on_frame(i, _seconds):
            self.current = (name, i + 1)

        result = self.source.run(self.engine, name, bank=self.bank, on_frame=on_frame)
        return {"result": result, "busy_s": time.perf_counter() - t0, "pid": self.pid, "peak_rss_mb": peak_rss_mb()}

    def progress(self) -> tuple[str, int] | None:
        """(unit, frames done in it) of the unit being run; answered while `run` works (2 threads)."""
        return getattr(self, "current", None)
