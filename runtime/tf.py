"""A tf tree over time: the poses of a ROS recording (/tf, /tf_static, or odometry), looked up
at any stamp, in float64, with no ROS install.

    tf = TransformBuffer()
    tf.add("base_link", "CAM_FRONT", q_wxyz, t_xyz)                 # static edge (/tf_static)
    tf.add("map", "base_link", q_wxyz, t_xyz, stamp_ns=...)         # one sample of a moving edge (/tf)
    cam2ego = tf.lookup("base_link", "CAM_FRONT")                   # [4, 4]: p_base_link = M @ p_cam
    ego2global = tf.lookup("map", "base_link", stamp_ns)            # interpolated at that stamp

Conventions are ROS's: an edge parent <- child holds the child's pose in the parent frame (a
TransformStamped with header.frame_id = parent, child_frame_id = child), so ``lookup(target,
source)`` maps source coordinates into the target frame. Stamps are integer nanoseconds; a
moving edge is interpolated between its two neighbouring samples (translation linearly,
rotation by slerp) and a stamp equal to a sample gives that sample's matrix exactly, built by
the same ``runtime.geometry.pose_matrix`` as the nuScenes reader, so a recording made from a
nuScenes-layout dataset gives that reader's poses bit for bit.

Errors: ``TfError`` names both frames when no chain connects them; ``PoseOutOfRange`` (a
TfError) when a moving edge of the chain has no samples around the stamp (its recorded range is
in the message). A frame that changes parent is refused (tf is a tree).
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from .errors import Sparse4DError
from .geometry import pose_matrix, rigid_inverse, slerp


class TfError(Sparse4DError, ValueError):
    """No transform between two frames (the message names both)."""


class PoseOutOfRange(TfError):
    """The stamp lies outside the recorded range of a moving edge."""


@dataclass
class _Edge:
    """parent <- child: one static pose, or samples sorted by stamp (quaternions w, x, y, z)."""

    parent: str
    static: np.ndarray | None = None
    stamps: list[int] = field(default_factory=list)
    rotations: list[np.ndarray] = field(default_factory=list)
    translations: list[np.ndarray] = field(default_factory=list)

    def at(self, child: str, stamp_ns: int | None) -> np.ndarray:
        if self.static is not None:
            return self.static
        if stamp_ns is None:
            raise TfError(f"{self.parent} <- {child}: a moving transform (/tf) needs a stamp")
        if not self.stamps:
            raise PoseOutOfRange(f"{self.parent} <- {child}: no pose at stamp {stamp_ns} ns, no sample since the reset")
        first, last = self.stamps[0], self.stamps[-1]
        if not first <= stamp_ns <= last:
            raise PoseOutOfRange(
                f"{self.parent} <- {child}: no pose at stamp {stamp_ns} ns, the recorded range is "
                f"[{first}, {last}] ns ({(stamp_ns - (first if stamp_ns < first else last)) * 1e-9:+.3f} s outside)"
            )
        i = bisect.bisect_left(self.stamps, stamp_ns)
        if self.stamps[i] == stamp_ns:
            return pose_matrix(self.rotations[i], self.translations[i])
        t0, t1 = self.stamps[i - 1], self.stamps[i]
        a = (stamp_ns - t0) / (t1 - t0)
        q = slerp(self.rotations[i - 1], self.rotations[i], a)
        t = self.translations[i - 1] + a * (self.translations[i] - self.translations[i - 1])
        return pose_matrix(q, t)


class TransformBuffer:
    """The tf tree of a recording: static edges and time-sampled moving edges (see the module doc)."""

    def __init__(self) -> None:
        self._edges: dict[str, _Edge] = {}  # child -> its edge to the parent

    @property
    def frames(self) -> list[str]:
        """Every frame id named by an edge, sorted."""
        names = set(self._edges) | {e.parent for e in self._edges.values()}
        return sorted(names)

    def add(
        self, parent: str, child: str, rotation_wxyz: ArrayLike, translation: ArrayLike, stamp_ns: int | None = None
    ) -> None:
        """Add the pose of `child` in `parent`: a static edge when stamp_ns is None, else one sample.

        rotation_wxyz [4], translation [3] (float64). Samples may come in any order. ValueError for a
        frame that already has another parent, for a static edge given samples (or the reverse),
        and for a non-finite or zero quaternion.
        """
        if not parent or not child or parent == child:
            raise TfError(f"expected two different non-empty frame ids, got {parent!r} <- {child!r}")
        q = np.asarray(rotation_wxyz, dtype=np.float64).reshape(4)
        t = np.asarray(translation, dtype=np.float64).reshape(3)
        if not (np.isfinite(q).all() and np.isfinite(t).all()) or not np.linalg.norm(q) > 0:
            raise TfError(f"{parent} <- {child}: expected a finite pose with a non-zero quaternion, got {q}, {t}")
        edge = self._edges.get(child)
        if edge is None:
            edge = self._edges[child] = _Edge(parent)
        elif edge.parent != parent:
            raise TfError(f"frame {child!r} has two parents, {edge.parent!r} and {parent!r} (tf must be a tree)")
        if stamp_ns is None:
            if edge.stamps:
                raise TfError(f"{parent} <- {child}: a static transform for an edge that /tf moves")
            edge.static = pose_matrix(q, t)
            return
        if edge.static is not None:
            raise TfError(f"{parent} <- {child}: a /tf sample for an edge that /tf_static fixed")
        stamp_ns = int(stamp_ns)
        i = bisect.bisect_left(edge.stamps, stamp_ns)
        if i < len(edge.stamps) and edge.stamps[i] == stamp_ns:  # a repeated stamp: the later message wins
            edge.rotations[i], edge.translations[i] = q, t
            return
        edge.stamps.insert(i, stamp_ns)
        edge.rotations.insert(i, q)
        edge.translations.insert(i, t)

    def _path_to_root(self, frame: str) -> list[str]:
        path = [frame]
        while path[-1] in self._edges:
            path.append(self._edges[path[-1]].parent)
            if len(path) > len(self._edges) + 1:  # unreachable for a tree; guards a corrupted one
                raise TfError(f"the tf tree has a cycle through {frame!r}")
        return path

    def _compose(self, chain: list[str], stamp_ns: int | None) -> np.ndarray | None:
        """root <- chain[0] over the edges of chain (None for a chain of one frame: the identity)."""
        m = None
        for child in chain[:-1]:
            e = self._edges[child].at(child, stamp_ns)
            m = e if m is None else e @ m
        return m

    def lookup(self, target: str, source: str, stamp_ns: int | None = None) -> np.ndarray:
        """[4, 4] float64 mapping `source` coordinates into `target` at stamp_ns (ns; None: static only)."""
        if target == source:
            return np.eye(4)
        up_s, up_t = self._path_to_root(source), self._path_to_root(target)
        common = next((f for f in up_s if f in set(up_t)), None)
        if common is None:
            raise TfError(
                f"no tf chain connects {target!r} and {source!r} ({target!r} is under {up_t[-1]!r}, {source!r} "
                f"under {up_s[-1]!r}; frames: {self.frames[:12]})"
            )
        m_s = self._compose(up_s[: up_s.index(common) + 1], stamp_ns)  # common <- source
        m_t = self._compose(up_t[: up_t.index(common) + 1], stamp_ns)  # common <- target
        if m_t is None:
            assert m_s is not None
            return m_s
        inv_t = rigid_inverse(m_t)
        return inv_t if m_s is None else inv_t @ m_s

    def forget_before(self, stamp_ns: int) -> int:
        """Drop the samples of every moving edge older than stamp_ns, keeping the last one before it
        (so stamps from stamp_ns on still interpolate): a live tf tree stays bounded. Returns how many."""
        dropped = 0
        for e in self._edges.values():
            i = bisect.bisect_left(e.stamps, int(stamp_ns)) - 1  # keep sample i, the last before the stamp
            if i > 0:
                del e.stamps[:i], e.rotations[:i], e.translations[:i]
                dropped += i
        return dropped

    def clear_moving(self) -> None:
        """Drop every sample of the moving edges (the static ones stay): a source whose time went back."""
        for e in self._edges.values():
            if e.static is None:
                e.stamps.clear()
                e.rotations.clear()
                e.translations.clear()

    def moving_range(self, target: str, source: str) -> tuple[int, int] | None:
        """[first, last] stamps (ns) at which every moving edge between the frames has samples, or None
        when the chain is static or one of its moving edges has no sample (since clear_moving)."""
        up_s, up_t = self._path_to_root(source), self._path_to_root(target)
        lo, hi = None, None
        for child in set(up_s[:-1]) ^ set(up_t[:-1]):
            e = self._edges[child]
            if e.static is None:
                if not e.stamps:
                    return None
                lo = e.stamps[0] if lo is None else max(lo, e.stamps[0])
                hi = e.stamps[-1] if hi is None else min(hi, e.stamps[-1])
        return None if lo is None or hi is None else (lo, hi)
