"""Model merging: after each stage from the second on, weights = 0.7 current + 0.3 previous (paper App. B)."""

from __future__ import annotations

from typing import ClassVar

import torch

from agents.hyperparams import PAPER
from agents.policy import NavPolicy
from agents.weight_average import WeightAverageError, average_state_dicts

from .base import StageData, Strategy, StrategyError


def merge_state_dicts(current: dict[str, torch.Tensor], previous: dict[str, torch.Tensor], *,
                      current_weight: float = PAPER.merge_current, previous_weight: float = PAPER.merge_previous
                      ) -> dict[str, torch.Tensor]:
    """`current_weight * current + previous_weight * previous` for every floating-point entry (computed in
    float32 at least, cast back); integer and boolean entries keep the current value. The arithmetic is
    `agents.weight_average.average_state_dicts` (the stage-1 model soups use it too)."""
    try:
        return average_state_dicts([current, previous], [current_weight, previous_weight])
    except WeightAverageError as e:
        raise StrategyError(f"merge: {e}") from None


class MergeStrategy(Strategy):
    """Linear interpolation of the model after stage k with the model after stage k-1 (k >= 1).

    `before_stage` keeps a CPU copy of the incoming weights (the previous stage's model); `after_stage`
    loads `current * policy + previous * copy` into the policy and drops the copy. Buffers that are not
    floating point (ids, counters) keep the current value.

    Keyword Args:
        current (float): weight of the model just trained. Defaults to `PAPER.merge_current` (0.7).
        previous (float): weight of the previous stage's model. Defaults to `PAPER.merge_previous` (0.3).
        seed (int): unused (no randomness); kept for a uniform interface.
    """

    name: ClassVar[str] = "merge"

    def __init__(self, *, current: float = PAPER.merge_current, previous: float = PAPER.merge_previous,
                 seed: int = 0) -> None:
        super().__init__(seed=seed)
        if abs(current + previous - 1.0) > 1e-9:
            raise StrategyError(f"merge weights must sum to 1, got current={current} + previous={previous}")
        self.current = current
        self.previous = previous
        self._snapshot: dict[str, torch.Tensor] | None = None

    def prepare_stage(self, stage_index: int, policy: NavPolicy, stage_data: StageData) -> None:
        self._snapshot = None
        if stage_index >= 1:
            self._snapshot = {k: v.detach().to("cpu", copy=True) for k, v in policy.state_dict().items()}
            self._model_bytes = sum(v.numel() * v.element_size() for v in self._snapshot.values())

    def finish_stage(self, stage_index: int, policy: NavPolicy, stage_data: StageData) -> None:
        if self._snapshot is None:
            return
        merged = merge_state_dicts(policy.state_dict(), self._snapshot, current_weight=self.current,
                                   previous_weight=self.previous)
        policy.load_state_dict(merged)
        self._snapshot = None
