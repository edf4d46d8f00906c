"""Training batches of whole trajectories: right-padded `[B, T]` TensorDicts with `mask`, one shuffled epoch at
a time (what `agents.bc.train_bc` reads)."""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from typing import Protocol

import torch
from tensordict import TensorDict, TensorDictBase

from .random_start import random_offset, restart_trajectory


class SizedBatches(Protocol):
    """One epoch of `[B, T]` training batches that knows its length (`train_bc(epochs=...)` needs `len`)."""

    def __len__(self) -> int: ...

    def __iter__(self) -> Iterator[TensorDictBase]: ...


def collate_trajectories(trajectories: Sequence[TensorDictBase]) -> TensorDict:
    """Right-pad trajectories (`[L_i]` TensorDicts with the same keys, nested ones included) into a `[B, T]`
    batch plus `mask` (bool, valid steps); padding is zero."""
    if not trajectories:
        raise ValueError("collate_trajectories needs at least one trajectory")
    lengths = torch.tensor([int(t.batch_size[0]) for t in trajectories])
    width = int(lengths.max())
    batch = TensorDict({}, batch_size=[len(trajectories), width])
    for key in trajectories[0].keys(include_nested=True, leaves_only=True):
        if key == "mask":
            continue
        first = trajectories[0].get(key)
        out = first.new_zeros((len(trajectories), width, *first.shape[1:]))
        for row, trajectory in enumerate(trajectories):
            value = trajectory.get(key)
            out[row, : value.shape[0]] = value
        batch.set(key, out)
    batch.set("mask", torch.arange(width).unsqueeze(0) < lengths.unsqueeze(1))
    return batch


class TrajectoryBatches:
    """One epoch over a list of trajectories: shuffled by `generator`, collated `batch_size` at a time.

    `random_start` > 0: each trajectory, with that probability, starts at a random frame instead of its first
    (`agents.random_start.restart_trajectory`: pose re-expressed from there), drawn anew every epoch.

    `length_buckets` = m > 0: the shuffled order is cut into groups of m batches, each group sorted by length
    before it is split into batches, and the batches of the epoch shuffled again. Why: a batch is padded to
    its longest trajectory, so with long-tailed lengths (the searching expert's: mean 82, up to 330 steps)
    random batches are mostly padding; bucketing keeps the epoch a random pass over every trajectory while
    padding little. 0 (the default) keeps plain shuffled batches.
    """

    def __init__(self, trajectories: Sequence[TensorDictBase], batch_size: int, *,
                 generator: torch.Generator | None = None, random_start: float = 0.0,
                 length_buckets: int = 0) -> None:
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if length_buckets < 0:
            raise ValueError(f"length_buckets must be >= 0, got {length_buckets}")
        if not 0.0 <= random_start <= 1.0:
            raise ValueError(f"random_start must be in [0, 1], got {random_start}")
        self.trajectories = trajectories
        self.batch_size = batch_size
        self.generator = generator
        self.random_start = float(random_start)
        self.length_buckets = int(length_buckets)

    def __len__(self) -> int:
        return math.ceil(len(self.trajectories) / self.batch_size)

    def _pick(self, i: int) -> TensorDictBase:
        trajectory = self.trajectories[i]
        if self.random_start <= 0.0 or float(torch.rand((), generator=self.generator)) >= self.random_start:
            return trajectory
        return restart_trajectory(trajectory, random_offset(int(trajectory.batch_size[0]), self.generator))

    def _batch_indices(self) -> list[list[int]]:
        order = torch.randperm(len(self.trajectories), generator=self.generator).tolist()
        if self.length_buckets <= 0:
            return [order[s: s + self.batch_size] for s in range(0, len(order), self.batch_size)]
        group = self.batch_size * self.length_buckets
        batches = []
        for g in range(0, len(order), group):
            chunk = sorted(order[g: g + group], key=lambda i: int(self.trajectories[i].batch_size[0]))
            batches += [chunk[s: s + self.batch_size] for s in range(0, len(chunk), self.batch_size)]
        return [batches[k] for k in torch.randperm(len(batches), generator=self.generator).tolist()]

    def __iter__(self) -> Iterator[TensorDict]:
        for indices in self._batch_indices():
            yield collate_trajectories([self._pick(i) for i in indices])
