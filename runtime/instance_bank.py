"""Host-side instance bank and tracking of Sparse4Dv3 (docs/model.md#the-instance-bank; its quirks:
docs/model.md#the-official-quirks).

The bank holds the state that links frames: the 600 cached instances of the previous frame
(features, anchors, decayed confidences), the previous timestamp and pose, the ids carried by
the cached instances and the id counter. It is numpy only and lives outside the head graphs.

Per frame::

    temporal = bank.get(timestamp, lidar2global)   # pure; None -> run head_first
    out = head_first(...) if temporal is None else head_temporal(..., temporal.cached_feature,
                                                    temporal.cached_anchor, temporal.mask,
                                                    temporal.time_interval)
    result = bank.commit(timestamp, lidar2global, temporal, instance_feature=..., anchor=...,
                         classification=..., quality=...)   # the only state change

A caller that steps frame after frame (runtime.Session) validates each frame's timestamp and pose
once: ``at = bank.frame(timestamp, lidar2global)`` gives them, checked, with ``at.temporal`` (what
``get`` returns), and ``bank.commit_frame(at, temporal, instance_feature=..., ...)`` commits
without checking them again.

A caller that runs head_first although the bank has a cache (to start afresh after a gap, say)
passes ``temporal=None, restart=True``: the commit then acts as ``reset()`` plus a first
frame, still atomically.

``get`` never changes the bank, and ``commit`` validates everything and computes the new state
before it replaces the old one in a single assignment, so a frame that fails anywhere leaves
the bank exactly as it was.

Two tracking policies (``InstanceBankConfig.tracking``), which differ only in which slots
receive a new id:

* ``"official"``: the released code (docs/model.md#track-ids-and-algorithm-1). Every slot
  without an id gets one, in ascending slot order, from the counter (``prev_id`` in the
  official code): 900 ids on the first frame, about 300 per frame after. Decoding keeps all
  ``num_output`` detections and, by default, the official misaligned ``cls_scores``
  (docs/model.md#the-misaligned-class-scores).
* ``"paper"`` (default): Algorithm 1 of the paper (Sparse4D v3, Sec. 3.4). A slot gets a new
  id only when it has none and its undecayed confidence is >= ``tracking_threshold``
  (T = 0.25); ids are compact (0, 1, 2, ... per issued track, from 0 after ``reset``). Cached
  slots keep their id, or stay empty (-1). The result holds only the detections with
  confidence >= T, sorted by the fused score, with aligned ``cls_scores``. Slots >=
  ``num_temp_instances`` never carry an id, so "i > N_t or id empty" of Algorithm 1 is
  "id empty" here.

In both policies the confidence decay and the top-k propagation are those of the official
``cache`` (docs/model.md#caching-and-confidence-decay, with S = ``confidence_decay``), and the
carried ids are dropped when the mask is False (gap > ``max_time_interval``,
docs/model.md#the-update-after-the-first-layer). Because an id is attached to one propagation
chain either way, both policies split the detections above T into the same tracks; only the
numbers differ.

Tie rule of every top-k: see ``runtime.decode`` (stable descending sort, lower slot first).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, NoReturn

import numpy as np

from .decode import (
    ANCHOR_CENTER,
    ANCHOR_COS_YAW,
    ANCHOR_DIM,
    ANCHOR_SIN_YAW,
    ANCHOR_SIZE,
    ANCHOR_VELOCITY,
    Detections,
    decode,
    sigmoid,
    topk_indices,
)
from .errors import InputError
from .validate import as_array, check_array, check_finite, check_pose, check_timestamp

TRACKING_POLICIES = ("paper", "official")
# The largest id counter a loaded state may hold: far beyond any drive (900 new ids a frame at
# 100 Hz for 10^7 years), and far enough below 2^63 that issuing ids can never overflow int64.
MAX_NEXT_ID = 2**62


@dataclass(frozen=True)
class InstanceBankConfig:
    """Sizes and constants of the bank (official values from the v3 config, docs/model.md#sizes-and-notation).

    - num_anchor:            N, instance slots of the head (900)
    - num_temp_instances:    N_t, instances cached and propagated to the next frame (600)
    - embed_dims:            C, feature width (256)
    - confidence_decay:      S, decay of a propagated instance's confidence per frame (0.6)
    - max_time_interval:     |dt| above this (seconds) sets mask False (2.0)
    - default_time_interval: the interval the head uses with no cache, dt == 0 or mask False (0.5)
    - num_output:            instances kept by the decoder, by class score (300)
    - tracking:              "paper" (Algorithm 1) or "official" (the released code's ids)
    - tracking_threshold:    T of Algorithm 1 (0.25), used by the "paper" policy only
    - aligned_cls_scores:    reorder the decoder's cls_scores with its boxes; None means True
                             for "paper" and False (the official misalignment) for "official"
    - duplicate_distance_m:  None (the model's output, as in the paper and the official code), or
                             one distance (m) per class index: the decoder then drops every box
                             within its class's distance of a more confident box of its class
                             (an opt-in deviation, docs/model.md#duplicate-suppression; build it
                             with runtime.duplicates.class_distances). Needs aligned cls_scores
    """

    num_anchor: int = 900
    num_temp_instances: int = 600
    embed_dims: int = 256
    confidence_decay: float = 0.6
    max_time_interval: float = 2.0
    default_time_interval: float = 0.5
    num_output: int = 300
    tracking: str = "paper"
    tracking_threshold: float = 0.25
    aligned_cls_scores: bool | None = None
    duplicate_distance_m: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        def fail(field: str, expected: str) -> NoReturn:
            raise ValueError(f"InstanceBankConfig.{field}: expected {expected}, got {getattr(self, field)!r}")

        if not (isinstance(self.num_anchor, int) and self.num_anchor > 0):
            fail("num_anchor", "a positive int")
        if not (isinstance(self.num_temp_instances, int) and 0 < self.num_temp_instances <= self.num_anchor):
            fail("num_temp_instances", f"an int in 1..num_anchor={self.num_anchor}")
        if not (isinstance(self.embed_dims, int) and self.embed_dims > 0):
            fail("embed_dims", "a positive int")
        if not (isinstance(self.num_output, int) and 0 < self.num_output <= self.num_anchor):
            fail("num_output", f"an int in 1..num_anchor={self.num_anchor}")
        if not 0.0 <= self.confidence_decay <= 1.0:
            fail("confidence_decay", "a value in [0, 1]")
        if not self.max_time_interval > 0:
            fail("max_time_interval", "a positive number of seconds")
        if not self.default_time_interval > 0:
            fail("default_time_interval", "a positive number of seconds")
        if self.tracking not in TRACKING_POLICIES:
            fail("tracking", f"one of {TRACKING_POLICIES}")
        if not 0.0 <= self.tracking_threshold <= 1.0:
            fail("tracking_threshold", "a value in [0, 1]")
        if self.duplicate_distance_m is not None:
            d = self.duplicate_distance_m
            if not (isinstance(d, tuple) and d and all(isinstance(v, (int, float)) and 0 < v < 1e3 for v in d)):
                fail("duplicate_distance_m", "None or a non-empty tuple of distances in (0, 1000) m, one per class")
            if not self.aligned:
                fail("duplicate_distance_m", "None with the official misaligned cls_scores")

    @property
    def id_threshold(self) -> float | None:
        """Confidence a slot needs to receive a new id: T for "paper", None (any) for "official"."""
        return self.tracking_threshold if self.tracking == "paper" else None

    @property
    def aligned(self) -> bool:
        """Whether the decoder's cls_scores are reordered with its boxes."""
        if self.aligned_cls_scores is None:
            return self.tracking == "paper"
        return bool(self.aligned_cls_scores)


@dataclass(frozen=True)
class TemporalInputs:
    """What ``head_temporal`` needs from the bank (fresh arrays the caller owns).

    cached_feature: [1, N_t, C] float32, the previous frame's final features of the cached instances
    cached_anchor:  [1, N_t, 11] float32, their anchors projected into the current frame
                    (docs/model.md#temporal-propagation, with the official swap of
                    docs/model.md#the-sincos-swap)
    mask:           [1] bool, |dt| <= max_time_interval
    time_interval:  [1] float32, dt if dt != 0 and mask, else default_time_interval
    """

    cached_feature: np.ndarray
    cached_anchor: np.ndarray
    mask: np.ndarray
    time_interval: np.ndarray


@dataclass(frozen=True)
class BankFrame:
    """One frame at the bank, made by ``InstanceBank.frame``: its timestamp (float64 seconds) and
    lidar2global ([4, 4] float64), validated once, and ``temporal``, what ``get`` returns for them."""

    timestamp: float
    lidar2global: np.ndarray
    temporal: TemporalInputs | None


@dataclass(frozen=True)
class BankCommit:
    """Outcome of ``InstanceBank.commit``.

    detections:  the decoded detections (all ``num_output`` for "official", those with
                 confidence >= T for "paper")
    instance_id: [N] int64, id of every head slot after assignment (-1 = none, "paper" only)
    cache_index: [N_t] int64, the slots cached for the next frame, by descending decayed
                 confidence (the official ``topk_cache_index``)
    """

    detections: Detections
    instance_id: np.ndarray
    cache_index: np.ndarray


@dataclass(frozen=True)
class _BankState:
    timestamp: float  # seconds, float64
    lidar2global: np.ndarray  # [4, 4] float64
    cached_feature: np.ndarray  # [N_t, C] float32
    cached_anchor: np.ndarray  # [N_t, 11] float32, previous frame's lidar coordinates
    confidence: np.ndarray  # [N_t] float32, decayed, sorted descending
    temp_confidence: np.ndarray  # [N] float32
    instance_id: np.ndarray  # [N] int64, ids of the cached instances padded with -1
    next_id: int  # the next id to issue (official prev_id)


def time_delta(timestamp_cur: float, timestamp_prev: float) -> np.float32:
    """dt = t_cur - t_prev, subtracted in float64 and then rounded to float32 (docs/model.md#temporal-propagation)."""
    dt: np.float32 = np.float32(np.float64(timestamp_cur) - np.float64(timestamp_prev))
    return dt


def relative_pose(lidar2global_cur: np.ndarray, lidar2global_prev: np.ndarray) -> np.ndarray:
    """T_prev2cur = inv(T_global_cur) @ T_global_prev, in float64, then float32 [4, 4]
    (docs/model.md#temporal-propagation)."""
    out: np.ndarray = (np.linalg.inv(lidar2global_cur) @ lidar2global_prev).astype(np.float32)
    return out


def project_anchors(anchor: np.ndarray, prev2cur: np.ndarray, dt: np.float32) -> np.ndarray:
    """Move anchors of the previous frame into the current one, as the official code does
    (docs/model.md#temporal-propagation).

    anchor:   [M, 11] float32 (x, y, z, log w, log l, log h, sin, cos, vx, vy, vz), previous frame
    prev2cur: [4, 4] float32, previous lidar frame -> current lidar frame (R = [:3, :3], t = [:3, 3])
    dt:       float32 seconds, t_cur - t_prev (the official code passes -dt and subtracts)

    returns [M, 11] float32: c' = R (c + vel dt) + t; sizes unchanged; vel' = R vel; and
    T[:2, :2] @ (cos, sin) written into slots (6, 7), i.e. slot ANCHOR_SIN_YAW receives cos' and
    slot ANCHOR_COS_YAW receives sin'. That swap is the official quirk of docs/model.md#the-sincos-swap
    ("TODO: Fix bug"): the
    released checkpoint was trained with it, so it is kept.
    """
    a = check_array("anchor", anchor, (None, ANCHOR_DIM), np.float32)
    T = check_array("prev2cur", prev2cur, (4, 4), np.float32)
    dt = np.float32(dt)
    rot, trans = T[:3, :3], T[:3, 3]
    vel = a[:, ANCHOR_VELOCITY]
    center = (a[:, ANCHOR_CENTER] + vel * dt) @ rot.T + trans
    heading = a[:, [ANCHOR_COS_YAW, ANCHOR_SIN_YAW]] @ T[:2, :2].T  # (cos', sin')
    return np.concatenate([center, a[:, ANCHOR_SIZE], heading, vel @ rot.T], axis=1)


def assign_instance_ids(
    carried_id: np.ndarray, confidence: np.ndarray, next_id: int, threshold: float | None
) -> tuple[np.ndarray, int]:
    """Give a new id to every slot without one (and, with a threshold, confidence >= threshold).

    carried_id: [N] int64, ids carried into the slots (-1 = none)
    confidence: [N] float32, undecayed sigmoid(max_c cls) of the final layer
    next_id:    first id to issue
    threshold:  None (official) or T (Algorithm 1), docs/model.md#track-ids-and-algorithm-1

    New ids are issued in ascending slot order. Returns (ids [N] int64, next free id).
    """
    ids = np.array(carried_id, dtype=np.int64)
    new = ids < 0
    if threshold is not None:
        new &= confidence >= np.float32(threshold)
    count = int(np.count_nonzero(new))
    ids[new] = np.arange(next_id, next_id + count, dtype=np.int64)
    return ids, next_id + count


def _read_only(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


class InstanceBank:
    """Temporal state of one camera rig (batch size 1). See the module docstring."""

    def __init__(self, config: InstanceBankConfig | None = None):
        self._config = config if config is not None else InstanceBankConfig()
        self._state: _BankState | None = None

    @property
    def config(self) -> InstanceBankConfig:
        return self._config

    @property
    def has_cache(self) -> bool:
        """False before the first frame and after ``reset()``: the next frame runs head_first."""
        return self._state is not None

    @property
    def timestamp(self) -> float | None:
        """Timestamp (seconds, float64) of the cached frame; None without a cache."""
        return None if self._state is None else self._state.timestamp

    @property
    def next_id(self) -> int:
        """The next track id to issue (the official ``prev_id``)."""
        return 0 if self._state is None else self._state.next_id

    def reset(self) -> None:
        """Forget everything, including the id counter (official ``reset``: prev_id = 0)."""
        self._state = None

    def _timing(self, st: _BankState, timestamp: float) -> tuple[np.float32, bool, np.float32]:
        dt = time_delta(timestamp, st.timestamp)
        mask = bool(abs(dt) <= np.float32(self._config.max_time_interval))
        interval = dt if (dt != 0 and mask) else np.float32(self._config.default_time_interval)
        return dt, mask, interval

    def get(self, timestamp: float, lidar2global: np.ndarray) -> TemporalInputs | None:
        """Temporal inputs of the frame at ``timestamp`` (docs/model.md#temporal-propagation), without
        changing the bank.

        The projection is done whatever the mask, as in the official code
        (docs/model.md#stale-attention-after-a-gap).

        Args:
            timestamp: seconds, a float (float64).
            lidar2global: [4, 4] float64, this frame's lidar -> global transform.

        Returns:
            The cache projected into this frame, for Engine.head_temporal; None when there is no cache (the first
            frame, after ``reset``): run head_first, whose graph uses time_interval = default_time_interval.

        Raises:
            runtime.InputError: a timestamp or pose that is refused (naming ``timestamp`` or ``lidar2global``).
        """
        return self.frame(timestamp, lidar2global).temporal

    def frame(self, timestamp: Any, lidar2global: Any) -> BankFrame:
        """The frame at ``timestamp`` (seconds: a float, or a float64 array of shape () or (1,)) and
        ``lidar2global`` ([4, 4] float64), both validated, with what ``get`` returns
        for it (``.temporal``); ``commit_frame`` takes it back. Never changes the bank.

        Raises:
            runtime.InputError: a timestamp or pose that is refused (naming ``timestamp`` or ``lidar2global``).
        """
        t = check_timestamp(timestamp)
        pose = check_pose("lidar2global", lidar2global)
        return BankFrame(timestamp=t, lidar2global=pose, temporal=self._temporal(t, pose))

    def _temporal(self, t: float, pose: np.ndarray) -> TemporalInputs | None:
        st = self._state
        if st is None:
            return None
        dt, mask, interval = self._timing(st, t)
        anchors = project_anchors(st.cached_anchor, relative_pose(pose, st.lidar2global), dt)
        return TemporalInputs(  # copies: writing into them cannot reach the bank
            cached_feature=st.cached_feature[None].copy(),
            cached_anchor=anchors[None],
            mask=np.array([mask], dtype=bool),
            time_interval=np.array([interval], dtype=np.float32),
        )

    def commit(
        self,
        timestamp: float,
        lidar2global: np.ndarray,
        temporal: TemporalInputs | None,
        *,
        instance_feature: np.ndarray,
        anchor: np.ndarray,
        classification: np.ndarray,
        quality: np.ndarray,
        restart: bool = False,
    ) -> BankCommit:
        """Cache the frame, assign ids (official or Algorithm 1) and decode (docs/model.md#caching-and-confidence-decay,
        docs/model.md#track-ids-and-algorithm-1, docs/model.md#decoding).

        All inputs are validated before anything changes; on any error the bank is unchanged.

        Args:
            timestamp: the value that was given to ``get`` for this frame.
            lidar2global: the value that was given to ``get`` for this frame.
            temporal: what ``get`` returned for this frame (None: the frame ran head_first).
            instance_feature: [1, N, C] float32, final features ([N, C] accepted).
            anchor: [1, N, 11] float32, final anchors.
            classification: [1, N, num_classes] float32, final class logits.
            quality: [1, N, 2] float32, final quality logits (centerness, yawness).
            restart: True when the frame ran head_first although the bank had a cache (the caller chose to start
                afresh, e.g. after a gap): the commit then acts as ``reset()`` followed by a first frame, ids from
                0. ``temporal`` must be None.

        Returns:
            The new state's decoded detections (``.detections``, a runtime.decode.Detections) and ids.

        Raises:
            runtime.InputError: an array, timestamp or pose that is refused (shape, dtype, finiteness), naming it.
            ValueError: a ``temporal`` that does not fit the bank's state (None while it holds a cache, given
                while it holds none or with restart=True, or got for another timestamp), naming ``temporal``.
        """
        at = BankFrame(check_timestamp(timestamp), check_pose("lidar2global", lidar2global), temporal)
        return self.commit_frame(
            at,
            temporal,
            instance_feature=instance_feature,
            anchor=anchor,
            classification=classification,
            quality=quality,
            restart=restart,
        )

    def commit_frame(
        self,
        at: BankFrame,
        temporal: TemporalInputs | None,
        *,
        instance_feature: np.ndarray,
        anchor: np.ndarray,
        classification: np.ndarray,
        quality: np.ndarray,
        restart: bool = False,
    ) -> BankCommit:
        """``commit`` for the frame ``at`` that ``frame`` returned (its timestamp and pose are not
        checked again); temporal: ``at.temporal``, or None when the frame ran head_first."""
        cfg = self._config
        n, nt = cfg.num_anchor, cfg.num_temp_instances
        t, pose = at.timestamp, at.lidar2global
        feat = check_array("instance_feature", instance_feature, (n, cfg.embed_dims), np.float32)
        anc = check_array("anchor", anchor, (n, ANCHOR_DIM), np.float32)
        cls = check_array("classification", classification, (n, None), np.float32)
        qual = check_array("quality", quality, (n, 2), np.float32)
        if restart and temporal is not None:
            raise ValueError("temporal: expected None with restart=True (the frame ran head_first), got TemporalInputs")
        st = None if restart else self._state
        mask = self._check_temporal(st, t, temporal)
        next_id = 0 if st is None else st.next_id

        confidence = sigmoid(cls.max(axis=1))  # [N], undecayed
        temp_confidence = confidence.copy()
        if st is not None:  # decay by slot position, even when mask is False (docs/model.md#decay-by-slot-position)
            decayed = st.confidence * np.float32(cfg.confidence_decay)
            temp_confidence[:nt] = np.maximum(decayed, temp_confidence[:nt])
        cache_index = topk_indices(temp_confidence, nt)

        carried = st.instance_id if (st is not None and mask) else np.full(n, -1, dtype=np.int64)
        ids, next_id = assign_instance_ids(carried, confidence, next_id, cfg.id_threshold)
        detections = decode(
            cls,
            qual,
            anc,
            ids,
            num_output=cfg.num_output,
            cls_threshold=cfg.id_threshold,
            aligned_cls_scores=cfg.aligned,
            duplicate_distance=None if cfg.duplicate_distance_m is None else np.array(cfg.duplicate_distance_m),
        )
        carried_next = np.full(n, -1, dtype=np.int64)
        carried_next[:nt] = ids[cache_index]
        new_state = _BankState(
            timestamp=t,
            lidar2global=_read_only(pose),
            cached_feature=_read_only(feat[cache_index]),
            cached_anchor=_read_only(anc[cache_index]),
            confidence=_read_only(temp_confidence[cache_index]),
            temp_confidence=_read_only(temp_confidence),
            instance_id=_read_only(carried_next),
            next_id=next_id,
        )
        self._state = new_state
        return BankCommit(detections=detections, instance_id=ids, cache_index=cache_index)

    def _check_temporal(self, st: _BankState | None, t: float, temporal: TemporalInputs | None) -> bool | None:
        """The frame's mask (None on a first frame); refuses temporal inputs that don't fit the bank."""
        if st is None:
            if temporal is not None:
                raise ValueError(
                    "temporal: expected None (the bank has no cache, the frame runs head_first), got TemporalInputs"
                )
            return None
        if temporal is None:
            raise ValueError(
                f"temporal: expected the TemporalInputs of bank.get() (the bank holds a cache from "
                f"t={st.timestamp!r}), got None; pass restart=True (or call reset() first) to run head_first"
            )
        _, mask, interval = self._timing(st, t)
        got_mask = np.asarray(temporal.mask).reshape(-1)
        got_interval = np.asarray(temporal.time_interval).reshape(-1)
        if got_mask.tolist() != [mask] or got_interval.tolist() != [float(interval)]:
            raise ValueError(
                f"temporal: expected mask [{mask}] and time_interval [{interval}] for timestamp {t!r}, "
                f"got mask {got_mask.tolist()} and time_interval {got_interval.tolist()} "
                f"(was get() called with another timestamp?)"
            )
        return mask

    # -- persistence ---------------------------------------------------------------------------

    def _state_shapes(self) -> dict[str, tuple[tuple[int, ...], np.dtype[Any]]]:
        c = self._config
        return {
            "has_cache": ((), np.dtype(bool)),
            "timestamp": ((), np.dtype(np.float64)),
            "lidar2global": ((4, 4), np.dtype(np.float64)),
            "cached_feature": ((c.num_temp_instances, c.embed_dims), np.dtype(np.float32)),
            "cached_anchor": ((c.num_temp_instances, ANCHOR_DIM), np.dtype(np.float32)),
            "confidence": ((c.num_temp_instances,), np.dtype(np.float32)),
            "temp_confidence": ((c.num_anchor,), np.dtype(np.float32)),
            "instance_id": ((c.num_anchor,), np.dtype(np.int64)),
            "next_id": ((), np.dtype(np.int64)),
        }

    def state_dict(self) -> dict[str, np.ndarray]:
        """The bank state as numpy arrays (scalars as 0-d arrays), for ``np.savez``.

        has_cache [] bool; timestamp [] float64; lidar2global [4, 4] float64;
        cached_feature [N_t, C] float32; cached_anchor [N_t, 11] float32 (previous frame's
        lidar coordinates, unprojected); confidence [N_t] float32; temp_confidence [N] float32;
        instance_id [N] int64 (carried ids, -1 padded); next_id [] int64.
        Without a cache every array has its usual shape, filled with zeros (ids with -1).
        """
        st = self._state
        if st is None:
            out = {k: np.zeros(shape, dtype) for k, (shape, dtype) in self._state_shapes().items()}
            out["instance_id"][:] = -1
            return out
        return {
            "has_cache": np.array(True),
            "timestamp": np.array(st.timestamp, dtype=np.float64),
            "lidar2global": st.lidar2global.copy(),
            "cached_feature": st.cached_feature.copy(),
            "cached_anchor": st.cached_anchor.copy(),
            "confidence": st.confidence.copy(),
            "temp_confidence": st.temp_confidence.copy(),
            "instance_id": st.instance_id.copy(),
            "next_id": np.array(st.next_id, dtype=np.int64),
        }

    def load_state_dict(self, state: Mapping[str, np.ndarray]) -> None:
        """Restore a state from ``state_dict()`` (or ``np.load`` of its ``np.savez``).

        Every array is checked before anything changes (on any error the bank is unchanged):
        the exact key set; dtype and shape; with has_cache False, the empty state; with a cache,
        a finite timestamp, a rigid lidar2global, finite features and anchors, confidences in
        [0, 1] (the cached ones non-increasing, as the top-k leaves them), carried ids unique,
        in -1..next_id-1 and -1 from slot N_t on, and 0 <= next_id <= MAX_NEXT_ID.
        Raises ``runtime.InputError`` naming the key.
        """
        if not isinstance(state, Mapping):
            raise InputError(None, f"expected a mapping of arrays (state_dict()), got {type(state).__name__}")
        shapes = self._state_shapes()
        keys = set(state.keys())
        if keys != set(shapes):
            missing, extra = sorted(set(shapes) - keys), sorted(map(str, keys - set(shapes)))
            raise InputError(
                str((missing or extra)[0]), f"expected keys {sorted(shapes)}, missing {missing}, unexpected {extra}"
            )
        arrays = {}
        for key, (shape, dtype) in shapes.items():
            a = as_array(key, state[key])
            if a.shape != shape or a.dtype != dtype:
                raise InputError(key, f"expected shape {shape} {dtype.name}, got {a.shape} {a.dtype}")
            arrays[key] = a
        if not bool(arrays["has_cache"]):
            empty = InstanceBank(self._config).state_dict()
            for key, a in arrays.items():
                if not np.array_equal(a, empty[key]):
                    raise InputError(key, "expected the empty state's value (zeros, ids -1) with has_cache False")
            self._state = None
            return
        for key in ("cached_feature", "cached_anchor", "confidence", "temp_confidence"):
            check_finite(key, arrays[key])
        for key in ("confidence", "temp_confidence"):
            a = arrays[key]
            if not ((a >= 0) & (a <= 1)).all():
                i = int(np.flatnonzero(~((a >= 0) & (a <= 1)))[0])
                raise InputError(key, f"expected confidences in [0, 1], got {a[i]!r} at [{i}]")
        conf = arrays["confidence"]
        if (np.diff(conf) > 0).any():
            i = int(np.flatnonzero(np.diff(conf) > 0)[0])
            raise InputError(
                "confidence",
                f"expected non-increasing values (the cache is sorted), got "
                f"{conf[i]!r} then {conf[i + 1]!r} at [{i}], [{i + 1}]",
            )
        next_id = int(arrays["next_id"])
        if not 0 <= next_id <= MAX_NEXT_ID:
            raise InputError("next_id", f"expected an int in 0..{MAX_NEXT_ID}, got {next_id}")
        ids = arrays["instance_id"]
        nt = self._config.num_temp_instances
        if np.any(ids < -1) or np.any(ids >= next_id) or np.any(ids[nt:] != -1):
            raise InputError(
                "instance_id",
                f"expected ids in -1..next_id-1={next_id - 1} with -1 "
                f"from slot {nt} on, got range {ids.min()}..{ids.max()} (next_id {next_id})",
            )
        carried = ids[ids >= 0]
        if np.unique(carried).size != carried.size:
            values, counts = np.unique(carried, return_counts=True)
            raise InputError(
                "instance_id",
                f"expected unique carried ids, got id {int(values[counts > 1][0])} {int(counts.max())} times",
            )
        timestamp = check_timestamp(arrays["timestamp"])
        pose = check_pose("lidar2global", arrays["lidar2global"])
        self._state = _BankState(
            timestamp=timestamp,
            lidar2global=_read_only(pose),
            cached_feature=_read_only(arrays["cached_feature"].copy()),
            cached_anchor=_read_only(arrays["cached_anchor"].copy()),
            confidence=_read_only(arrays["confidence"].copy()),
            temp_confidence=_read_only(arrays["temp_confidence"].copy()),
            instance_id=_read_only(ids.copy()),
            next_id=next_id,
        )
