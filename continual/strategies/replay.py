"""Data replay: keep p raw trajectories per category and mix them into every later stage's training."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar

from tensordict import TensorDict

from agents.batches import SizedBatches, TrajectoryBatches
from agents.hyperparams import PAPER
from agents.policy import NavPolicy

from .base import (
    MixedBatches,
    StageData,
    Strategy,
    StrategyError,
    sample_per_category,
    trajectory_category,
)


class ReplayStrategy(Strategy):
    """Experience replay of demonstrations ("DP" in the paper's tables, p = 80 per category).

    `after_stage` draws up to `per_category` trajectories of each category present in the stage (uniformly,
    seeded) and stores copies of them with every key the stage gave (the cached backbone features, not
    pixels: that is what training consumes). `training_batches` of later stages interleaves one epoch of the
    stage's own batches with one epoch over the stored trajectories (shuffled, collated `B` at a time), so
    training sees the union of the current data and the memory. `memory_bytes()` is the stored tensors' size.

    Keyword Args:
        per_category (int): p, trajectories kept per category. Defaults to `PAPER.replay_per_category` (80).
        seed (int): seeds the trajectory draw and the batch order.
    """

    name: ClassVar[str] = "replay"
    memory_kind: ClassVar[str | None] = "raw_replay"

    def __init__(self, *, per_category: int = PAPER.replay_per_category, seed: int = 0) -> None:
        super().__init__(seed=seed)
        if per_category < 1:
            raise StrategyError(f"replay per_category must be >= 1, got {per_category}")
        self.per_category = per_category
        self.memory: list[TensorDict] = []

    def training_batches(self, stage_data: StageData, batch_size: int) -> SizedBatches:
        current = stage_data.batches(batch_size)
        if not self.memory:
            return current
        stored = TrajectoryBatches(self.memory, batch_size, generator=self.generator)
        return MixedBatches([current, stored], generator=self.generator)

    def finish_stage(self, stage_index: int, policy: NavPolicy, stage_data: StageData) -> None:
        self.memory.extend(sample_per_category(stage_data.iter_trajectories(), self.per_category,
                                               generator=self.generator))

    def stored_per_category(self) -> dict[int, int]:
        """Number of stored trajectories of each category id."""
        counts: dict[int, int] = {}
        for trajectory in self.memory:
            category = trajectory_category(trajectory)
            counts[category] = counts.get(category, 0) + 1
        return dict(sorted(counts.items()))

    def memory_bytes(self) -> int:
        return sum(int(trajectory.bytes()) for trajectory in self.memory)

    def extra_state(self) -> dict[str, Any]:
        return {"memory": [trajectory.to_dict() for trajectory in self.memory],
                "memory_lengths": [int(trajectory.batch_size[0]) for trajectory in self.memory]}

    def load_extra_state(self, state: Mapping[str, Any]) -> None:
        self.memory = [TensorDict(entries, batch_size=[length])
                       for entries, length in zip(state["memory"], state["memory_lengths"], strict=True)]
