"""Sequential sampling in slots (docs/model.md#sequence-sampling, the official `GroupInBatchSampler`).

Each scene is cut into `split_num` contiguous sub-sequences ("groups"). One infinite stream of
group ids is the concatenation of seeded permutations of all groups; slot g of S takes stream
elements g, g + S, g + 2S, ... Per step and slot:

1. skip := U(0, 1) < skip_prob and more than one frame is left in the slot's buffer;
2. if the buffer is empty: load the next group's frames in temporal order, reverse them with
   probability `reverse_prob`, and draw one augmentation config for the whole group;
3. if skip, drop the next frame; 4. emit the next frame with the group's augmentation.

All draws come from one numpy Generator owned by the sampler, so `state_dict()` /
`load_state_dict()` resume the exact sequence.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SlotSample:
    """One emitted frame: index into the dataset's frame list, the group's augmentation config,
    and whether this frame starts a new group in its slot (the instance bank must not carry over)."""

    index: int
    aug: dict
    new_group: bool
    group: int


def split_groups(scene_lengths: list[int], split_num: int = 2) -> list[list[int]]:
    """Frame indices (global, scenes concatenated in order) of each group: every scene of n frames
    gives min(split_num, n) contiguous pieces of lengths ceil-first (ceil(n/2), n - ceil(n/2) for 2)."""
    groups, start = [], 0
    for n in scene_lengths:
        parts = max(1, min(split_num, n))
        bounds = [start]
        left, pieces = n, parts
        for _ in range(parts):
            size = math.ceil(left / pieces)
            bounds.append(bounds[-1] + size)
            left -= size
            pieces -= 1
        groups += [list(range(bounds[i], bounds[i + 1])) for i in range(parts)]
        start += n
    return groups


class SequentialSlotSampler:
    """`num_slots` independent sequence slots over `groups` (lists of frame indices).

    augment(rng) -> dict draws one augmentation config (None: an empty dict).
    """

    def __init__(
        self,
        groups: list[list[int]],
        num_slots: int,
        seed: int = 0,
        skip_prob: float = 0.5,
        reverse_prob: float = 0.1,
        augment=None,
    ):
        if num_slots < 1:
            raise ValueError(f"num_slots: expected >= 1, got {num_slots}")
        if len(groups) < num_slots:
            raise ValueError(
                f"groups: expected at least num_slots={num_slots} groups (sub-sequences), got {len(groups)}"
            )
        self.groups = [list(g) for g in groups]
        self.num_slots = num_slots
        self.skip_prob, self.reverse_prob = skip_prob, reverse_prob
        self.augment = augment
        self.rng = np.random.default_rng(seed)
        self.stream: list[int] = []
        self.taken = [0] * num_slots  # stream elements consumed per slot
        self.buffers: list[list[int]] = [[] for _ in range(num_slots)]
        self.augs: list[dict] = [{} for _ in range(num_slots)]
        self.current_group = [-1] * num_slots

    def _stream_at(self, pos: int) -> int:
        while len(self.stream) <= pos:
            self.stream += [int(v) for v in self.rng.permutation(len(self.groups))]
        return self.stream[pos]

    def step(self) -> list[SlotSample]:
        """One training iteration: one frame per slot."""
        out = []
        for g in range(self.num_slots):
            skip = bool(self.rng.random() < self.skip_prob) and len(self.buffers[g]) > 1
            new_group = False
            if not self.buffers[g]:
                gid = self._stream_at(g + self.num_slots * self.taken[g])
                self.taken[g] += 1
                frames = list(self.groups[gid])
                if self.rng.random() < self.reverse_prob:
                    frames.reverse()
                self.buffers[g] = frames
                self.augs[g] = self.augment(self.rng) if self.augment is not None else {}
                self.current_group[g] = gid
                new_group = True
            if skip:
                self.buffers[g].pop(0)
            out.append(SlotSample(self.buffers[g].pop(0), dict(self.augs[g]), new_group, self.current_group[g]))
        return out

    def state_dict(self) -> dict:
        return {
            "rng": copy.deepcopy(self.rng.bit_generator.state),
            "stream": list(self.stream),
            "taken": list(self.taken),
            "buffers": [list(b) for b in self.buffers],
            "augs": copy.deepcopy(self.augs),
            "current_group": list(self.current_group),
        }

    def load_state_dict(self, state: dict) -> None:
        if len(state["buffers"]) != self.num_slots:
            raise ValueError(f"sampler state: expected {self.num_slots} slots, got {len(state['buffers'])}")
        self.rng.bit_generator.state = copy.deepcopy(state["rng"])
        self.stream = list(state["stream"])
        self.taken = list(state["taken"])
        self.buffers = [list(b) for b in state["buffers"]]
        self.augs = copy.deepcopy(state["augs"])
        self.current_group = list(state["current_group"])
