"""Data replay: keep p raw trajectories per category and mix them into every later stage's training."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar

from tensordict import TensorDict, TensorDictBase

from agents.batches import SizedBatches, TrajectoryBatches
from agents.hyperparams import PAPER
from agents.policy import NavPolicy

from .base import (
    MixedBatches,
    StageData,
    Strategy,
    StrategyError,
    detached_copy,
    sample_positions_per_category,
    trajectory_category,
)


class ReplayStrategy(Strategy):
    """Experience replay of demonstrations ("DP" in the paper's tables, p = 80 per category).

    `after_stage` draws up to `per_category` trajectories of each category present in the stage (uniformly,
    seeded) and stores copies of them with every key the stage gave (the cached backbone features, not
    pixels: that is what training consumes). `training_batches` of later stages interleaves one epoch of the
    stage's own batches with one epoch over the stored trajectories (shuffled, collated `B` at a time), so
    training sees the union of the current data and the memory. `memory_bytes()` is the stored tensors' size.

    Its checkpoint keeps which trajectories are stored (stage, position in that stage's trajectories, traj_id,
    length, category), not their tensors (550 MB on `small`, too large to carry to another machine,
    `continual.progress_commit`): a loaded strategy copies them again out of `stage_data.previous` at the next
    `before_stage` (or `training_batches`), checking each one's traj_id, length and category, so a resumed run
    trains on the same trajectories (with their features as encoded on the machine it resumes on: a cache
    encoded elsewhere may differ in low bits, as for every stage's own data). A checkpoint of the earlier format
    (the tensors themselves) still loads.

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
        self.memory_refs: list[list[int]] | None = []
        """per stored trajectory [stage index, position, traj_id, length, category] (None: loaded from a
        checkpoint of the earlier format, which has only the tensors)"""
        self._pending: list[list[int]] = []  # refs loaded from a checkpoint, not yet copied out of the stage data
        self._pending_bytes = 0

    def needs_finished_stage_data(self) -> bool:
        """Its checkpoint names the stored trajectories instead of holding them: a resumed run copies them
        again out of the finished stages' data (`_restore_memory`)."""
        return True

    def prepare_stage(self, stage_index: int, policy: NavPolicy, stage_data: StageData) -> None:
        self._restore_memory(stage_data)

    def training_batches(self, stage_data: StageData, batch_size: int) -> SizedBatches:
        self._restore_memory(stage_data)
        current = stage_data.batches(batch_size)
        if not self.memory:
            return current
        stored = TrajectoryBatches(self.memory, batch_size, generator=self.generator)
        return MixedBatches([current, stored], generator=self.generator)

    def finish_stage(self, stage_index: int, policy: NavPolicy, stage_data: StageData) -> None:
        self._restore_memory(stage_data)
        for position, trajectory in sample_positions_per_category(stage_data.iter_trajectories(), self.per_category,
                                                                  generator=self.generator):
            self.memory.append(trajectory)
            if self.memory_refs is not None:
                self.memory_refs.append([stage_index, position, *_identity(trajectory)])

    def stored_per_category(self) -> dict[int, int]:
        """Number of stored trajectories of each category id."""
        counts: dict[int, int] = {}
        categories = [ref[4] for ref in self._pending] or [trajectory_category(t) for t in self.memory]
        for category in categories:
            counts[category] = counts.get(category, 0) + 1
        return dict(sorted(counts.items()))

    def memory_bytes(self) -> int:
        if self._pending:
            return self._pending_bytes
        return sum(int(trajectory.bytes()) for trajectory in self.memory)

    def extra_state(self) -> dict[str, Any]:
        if self._pending:
            return {"memory_refs": [list(ref) for ref in self._pending], "memory_bytes": self._pending_bytes}
        if self.memory_refs is None:  # loaded from the earlier format: its tensors are all there is
            return {"memory": [trajectory.to_dict() for trajectory in self.memory],
                    "memory_lengths": [int(trajectory.batch_size[0]) for trajectory in self.memory]}
        return {"memory_refs": [list(ref) for ref in self.memory_refs], "memory_bytes": self.memory_bytes()}

    def load_extra_state(self, state: Mapping[str, Any]) -> None:
        if "memory" in state:  # the earlier format: the stored trajectories' tensors
            self.memory = [TensorDict(entries, batch_size=[length])
                           for entries, length in zip(state["memory"], state["memory_lengths"], strict=True)]
            self.memory_refs, self._pending, self._pending_bytes = None, [], 0
            return
        self.memory, self.memory_refs = [], []
        self._pending = [[int(v) for v in ref] for ref in state["memory_refs"]]
        self._pending_bytes = int(state["memory_bytes"])

    def _restore_memory(self, stage_data: StageData) -> None:
        """Copy the trajectories a loaded checkpoint refers to out of `stage_data.previous` (once)."""
        if not self._pending:
            return
        previous = getattr(stage_data, "previous", None)
        if previous is None:
            raise StrategyError("replay: this checkpoint refers to earlier stages' trajectories; give stage data "
                                "with `previous` (the earlier stages' data, `CumulativeStageData`)")
        if len(previous) != len(self.completed):  # a reference's stage index is its place in `previous`
            raise StrategyError(f"replay: the stage data's `previous` holds {len(previous)} stages, but this "
                                f"checkpoint completed {len(self.completed)}: one entry per earlier stage, in order")
        stages: dict[int, list] = {}
        memory = []
        for stage_index, position, traj_id, length, category in self._pending:
            if stage_index >= len(previous):
                raise StrategyError(f"replay: the checkpoint refers to stage {stage_index}, but the stage data has "
                                    f"{len(previous)} earlier stages")
            if stage_index not in stages:
                stages[stage_index] = list(previous[stage_index].iter_trajectories())
            trajectories = stages[stage_index]
            found = trajectories[position] if position < len(trajectories) else None
            if found is None or _identity(found) != (traj_id, length, category):
                raise StrategyError(f"replay: stage {stage_index}'s trajectory {position} is not the one the "
                                    f"checkpoint stored (traj_id {traj_id}, {length} steps, category {category}): "
                                    "the earlier stages' data differ from the ones it was drawn from")
            memory.append(detached_copy(found))
        self.memory, self.memory_refs, self._pending, self._pending_bytes = memory, self._pending, [], 0


def _identity(trajectory: TensorDictBase) -> tuple[int, int, int]:
    """(traj_id, length, category) of a trajectory: what a checkpoint's reference is checked against."""
    traj_id = int(trajectory.get("traj_id").reshape(-1)[0]) if "traj_id" in trajectory.keys() else -1
    return traj_id, int(trajectory.batch_size[0]), trajectory_category(trajectory)
