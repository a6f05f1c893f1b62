"""The frame assembler: camera messages in arrival order -> synchronised sets, one per anchor-camera
message, for recorded input (runtime.bag) and live input (a ROS 2 callback, a camera SDK) alike.

    sync = FrameAssembler(["CAM_FRONT", "CAM_BACK"], anchor="CAM_FRONT", max_skew_s=0.05)
    sync.push("CAM_BACK", stamp_ns, jpeg_bytes)      # from any thread, in arrival order
    sync.push("CAM_FRONT", stamp_ns, jpeg_bytes)
    synced = sync.pop(timeout=1.0)                   # a SyncedSet, or None (timeout / closed and empty)

The policy:
- every message of the anchor camera starts one set, stamped with the anchor's header stamp;
- each other camera contributes its message nearest to that stamp within ``max_skew_s`` (ties go
  to the earlier one), or None (the Session masks a missing camera). A set is complete once each
  other camera has a message stamped at or after the anchor (stamps rise per camera, so nothing
  nearer can come: a live set is handed out as soon as its last camera arrives), or once any camera
  is ``max_wait_s`` past the anchor (a silent camera does not stall the stream), or at ``close()``;
- complete sets wait in a queue of at most ``max_queue``; when inference is slower than the
  anchor rate, a new set pushes out the oldest waiting one and ``stats.dropped`` counts it, so the
  queue and the latency stay bounded instead of growing;
- a camera whose stamps go backwards (a replayed or restarted source) starts afresh: its buffer is
  cleared, and for the anchor camera every pending set is completed first (``stats.stamp_resets``).

Payloads are opaque (undecoded bytes, say): decoding is the consumer's work, so a dropped set
costs nothing. All methods are thread-safe.

This is not message_filters' ApproximateTime policy, which Autoware's camera BEVDet node
(autoware_tensorrt_bevdet) uses over its six image topics. ApproximateTime has no anchor: it
hands out a set only when every topic has contributed a message (a silent camera stops the
output), picks the sets whose stamps span the least time (with no bound on that span unless one
is set) and uses each message in one set at most. The assembler instead makes one set per anchor
message; takes for each other camera the message nearest the anchor within ``max_skew_s``, or
none (the Session masks that camera, so a silent camera holds a set back by ``max_wait_s`` at
most); may give the same message of another camera to two consecutive sets when it is the
nearest to both anchors; and bounds the queue of complete sets by dropping the oldest.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from time import monotonic
from typing import Any


@dataclass
class Message:
    """One camera message: camera name, header stamp (integer ns) and its payload."""

    camera: str
    stamp_ns: int
    payload: Any
    arrived: float = 0.0  # time.monotonic() at push
    seq: int = -1  # an anchor message's position among the anchor messages (0, 1, ...); -1 for the others


@dataclass
class SyncedSet:
    """One synchronised capture: the anchor's stamp and one Message (or None) per camera, in the
    assembler's camera order."""

    stamp_ns: int
    messages: list[Message | None]
    arrived: float = 0.0  # time.monotonic() at which the anchor message was pushed
    seq: int = 0  # the anchor message's position among the anchor messages pushed (0, 1, ...)
    behind: int = 0  # set by pop(): anchor messages pushed after this one by then (how many frames old it is)


@dataclass
class SyncStats:
    """Counts since the assembler was made.

    emitted: sets handed out by pop(); dropped: complete sets pushed out of a full queue;
    missing: per camera, emitted or dropped sets that lacked it; late: messages older than
    every set still open (discarded); overflow: messages pushed out of a full camera buffer;
    stamp_resets: times a camera's stamps went backwards (the anchor's: `anchor_resets`).
    """

    emitted: int = 0
    dropped: int = 0
    late: int = 0
    overflow: int = 0
    stamp_resets: int = 0
    anchor_resets: int = 0
    missing: dict[str, int] = field(default_factory=dict)
    max_queue_seen: int = 0


class FrameAssembler:
    """Synchronises camera messages into SyncedSets (policy in the module docstring)."""

    def __init__(
        self,
        cameras: Sequence[str],
        anchor: str,
        max_skew_s: float,
        max_wait_s: float | None = None,
        max_queue: int = 2,
        buffer: int = 64,
    ):
        cameras = list(cameras)
        if not cameras or len(set(cameras)) != len(cameras):
            raise ValueError(f"cameras: expected unique camera names, got {cameras}")
        if anchor not in cameras:
            raise ValueError(f"anchor: expected one of the cameras {cameras}, got {anchor!r}")
        if not 0 <= max_skew_s < 10:
            raise ValueError(f"max_skew_s: expected seconds in [0, 10), got {max_skew_s}")
        max_wait_s = max(4 * max_skew_s, 0.2) if max_wait_s is None else max_wait_s
        if not max_skew_s <= max_wait_s < 60:
            raise ValueError(f"max_wait_s: expected seconds in [max_skew_s, 60), got {max_wait_s}")
        if max_queue < 1 or buffer < 1:
            raise ValueError(f"max_queue and buffer: expected >= 1, got {max_queue} and {buffer}")
        self.cameras, self.anchor = cameras, anchor
        self.skew_ns, self.wait_ns = round(max_skew_s * 1e9), round(max_wait_s * 1e9)
        self.max_queue, self.buffer = max_queue, buffer
        self.stats = SyncStats(missing=dict.fromkeys(cameras, 0))
        self._index = {c: i for i, c in enumerate(cameras)}
        self._buffers: dict[str, deque[Message]] = {c: deque() for c in cameras}
        self._newest: dict[str, int | None] = dict.fromkeys(cameras)
        self._pending: deque[Message] = deque()  # anchor messages whose set is still open
        self._queue: deque[SyncedSet] = deque()
        self._anchors = 0  # anchor messages pushed
        self._floor: int | None = None  # messages stamped before this can serve no open or future set
        self._closed = False
        self._cond = threading.Condition()

    # -- producer side -------------------------------------------------------------------------

    def push(self, camera: str, stamp_ns: int, payload: Any) -> None:
        """Add one message (arrival order). ValueError for an unknown camera or after close()."""
        if camera not in self._index:
            raise ValueError(f"camera: expected one of {self.cameras}, got {camera!r}")
        stamp_ns = int(stamp_ns)
        with self._cond:
            if self._closed:
                raise ValueError("push: the assembler is closed")
            newest = self._newest[camera]
            if newest is not None and stamp_ns < newest:
                self.stats.stamp_resets += 1
                self._buffers[camera].clear()
                if camera == self.anchor:
                    self.stats.anchor_resets += 1
                    self._complete(force_all=True)
                    for buf in self._buffers.values():
                        buf.clear()
                    self._floor = None
                    self._newest = dict.fromkeys(self.cameras)
            self._newest[camera] = stamp_ns
            msg = Message(camera, stamp_ns, payload, monotonic(), self._anchors if camera == self.anchor else -1)
            if camera == self.anchor:
                self._anchors += 1
            if self._floor is not None and stamp_ns < self._floor and camera != self.anchor:
                self.stats.late += 1
            else:
                buf = self._buffers[camera]
                buf.append(msg)
                if len(buf) > self.buffer:
                    buf.popleft()
                    self.stats.overflow += 1
                if camera == self.anchor:
                    self._pending.append(msg)
            self._complete(force_all=False)
            self._cond.notify_all()

    def flush(self) -> None:
        """Complete every open set with what it has now, and go on taking messages: a live stream that
        went quiet (the last anchor of a stream otherwise waits for messages that never come)."""
        with self._cond:
            self._complete(force_all=True)
            self._cond.notify_all()

    def close(self) -> None:
        """End of stream: every open set is completed with what it has; pop() then drains the queue."""
        with self._cond:
            self._complete(force_all=True)
            self._closed = True
            self._cond.notify_all()

    # -- consumer side -------------------------------------------------------------------------

    def pop(self, timeout: float | None = None) -> SyncedSet | None:
        """The oldest complete set, waiting up to `timeout` seconds (None: until one comes or close());
        None on timeout or when closed and drained."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._queue or self._closed, timeout=timeout):
                return None
            if not self._queue:
                return None
            self.stats.emitted += 1
            synced = self._queue.popleft()
            synced.behind = self._anchors - 1 - synced.seq
            return synced

    def __len__(self) -> int:
        with self._cond:
            return len(self._queue)

    @property
    def open_sets(self) -> int:
        """Anchor messages whose set is not complete yet."""
        with self._cond:
            return len(self._pending)

    # -- the policy ----------------------------------------------------------------------------

    def _ready(self, ta: int) -> bool:
        newest = [s for s in self._newest.values() if s is not None]
        if newest and max(newest) - ta >= self.wait_ns:
            return True
        return all(
            c == self.anchor or (self._newest[c] is not None and self._newest[c] >= ta)  # type: ignore[operator]
            for c in self.cameras
        )

    def _nearest(self, camera: str, ta: int) -> Message | None:
        best = None
        for m in self._buffers[camera]:
            d = abs(m.stamp_ns - ta)
            if d <= self.skew_ns and (best is None or d < abs(best.stamp_ns - ta)):
                best = m
        return best

    def _complete(self, force_all: bool) -> None:
        """Complete the open sets that are ready, oldest first (all of them when force_all)."""
        while self._pending and (force_all or self._ready(self._pending[0].stamp_ns)):
            anchor = self._pending.popleft()
            ta = anchor.stamp_ns
            msgs = [anchor if c == self.anchor else self._nearest(c, ta) for c in self.cameras]
            for c, m in zip(self.cameras, msgs):
                if m is None:
                    self.stats.missing[c] += 1
            self._queue.append(SyncedSet(ta, msgs, anchor.arrived, anchor.seq))
            if len(self._queue) > self.max_queue:
                self._queue.popleft()
                self.stats.dropped += 1
            self.stats.max_queue_seen = max(self.stats.max_queue_seen, len(self._queue))
            # Later sets have later anchors: what lies before ta - skew serves none of them.
            self._floor = ta - self.skew_ns
            for buf in self._buffers.values():
                while buf and buf[0].stamp_ns < self._floor:
                    buf.popleft()
