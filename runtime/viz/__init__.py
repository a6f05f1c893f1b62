"""Viewers out: the frames of a run as an MCAP file for Foxglove, a live Foxglove WebSocket, and a rerun .rrd.

An optional part of the runtime (`pip install 'sparse4d-edge[viz]'`): `import runtime` never imports it,
and foxglove-sdk / rerun-sdk are imported inside the functions that need them.

    from runtime.viz import ViewFrame, open_recorders

    with open_recorders(mcap="run.mcap", rerun="run.rrd") as viewers:      # or foxglove=("127.0.0.1", 8765)
        for ...:
            result = session.step(frame)
            viewers.add(ViewFrame.from_result(result, rig, frame.images, lidar2img=frame.lidar2img))

Every recorder has add(frame: ViewFrame) and close() (the file is renamed onto its path) and abort()
(nothing is left at the path); leaving the `with` by an exception aborts. The channels, frames and
entities are listed in runtime.viz.foxglove_out and runtime.viz.rerun_out; docs/viewers.md says how to
open the files.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from types import TracebackType

from runtime.errors import MissingExtra as ExtraError
from runtime.protocols import StrPath
from runtime.viz.foxglove_out import FoxgloveLog, FoxgloveServer, McapRecorder
from runtime.viz.frame import ChannelNames, ViewFrame, stamp_ns_of
from runtime.viz.rerun_out import RerunRecorder

EXTRA = "pip install 'sparse4d-edge[viz]'"
# output -> (module imported, distribution named in the message)
NEEDS = {
    "mcap": ("foxglove", "foxglove-sdk"),
    "foxglove": ("foxglove", "foxglove-sdk"),
    "rerun": ("rerun", "rerun-sdk"),
}

__all__ = [
    "EXTRA",
    "ChannelNames",
    "FoxgloveLog",
    "FoxgloveServer",
    "McapRecorder",
    "MissingExtra",
    "Recorders",
    "RerunRecorder",
    "ViewFrame",
    "open_recorders",
    "require",
    "stamp_ns_of",
]


class MissingExtra(ExtraError):
    """An output whose package (the viz extra) is not installed (a runtime.errors.MissingExtra, an ImportError);
    `output` names it ("mcap", "rerun", ...)."""

    def __init__(self, output: str, distribution: str):
        super().__init__(f"needs the viz extra ({distribution} is not installed): {EXTRA}")
        self.output = output
        self.distribution = distribution


def require(output: str) -> None:
    """Import what `output` ("mcap", "foxglove" or "rerun") needs; MissingExtra when it is not installed."""
    module, distribution = NEEDS[output]
    try:
        importlib.import_module(module)
    except ImportError:
        raise MissingExtra(output, distribution) from None


class Recorders(list):
    """The open recorders, as a list: add() feeds each, close() finishes each, abort() drops each."""

    def add(self, frame: ViewFrame) -> None:
        for r in self:
            r.add(frame)

    def close(self) -> None:
        """Close every recorder (all are tried; the first error is raised after)."""
        error: BaseException | None = None
        for r in self:
            try:
                r.close()
            except BaseException as exc:  # noqa: BLE001 - finish (or remove) every file, then report
                error = error or exc
        if error is not None:
            self.abort()
            raise error

    def abort(self) -> None:
        for r in self:
            r.abort()

    def use_names(self, names: ChannelNames) -> None:
        """Give every recorder these topics and frame ids (before the first frame: e.g. once a recording's own
        names are known, after the recorders were opened to check the extras)."""
        for r in self:
            r.names = names

    def __enter__(self) -> Recorders:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.abort() if exc_type is not None else self.close()


def open_recorders(
    mcap: StrPath | None = None,
    rerun: StrPath | None = None,
    foxglove: tuple[str, int] | None = None,
    names: ChannelNames | None = None,
) -> Recorders:
    """Open the outputs asked for: an MCAP file at `mcap`, a .rrd at `rerun`, a Foxglove WebSocket server on
    `foxglove` = (host, port). Every package is checked first (MissingExtra, nothing opened); if one output
    fails to open, the ones already open are aborted."""
    wanted = {"mcap": mcap, "rerun": rerun, "foxglove": foxglove}
    for output, value in wanted.items():
        if value is not None:
            require(output)
    out = Recorders()
    try:
        if mcap is not None:
            out.append(McapRecorder(Path(mcap), names))
        if rerun is not None:
            out.append(RerunRecorder(Path(rerun), names))
        if foxglove is not None:
            out.append(FoxgloveServer(foxglove[0], int(foxglove[1]), names))
    except BaseException:
        out.abort()
        raise
    return out
