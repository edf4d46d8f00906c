"""Joint training (the upper bound): stage k trains on the data of stages 0 .. k at once."""

from __future__ import annotations

from typing import ClassVar

from agents.batches import SizedBatches

from .base import MixedBatches, StageData, Strategy, StrategyError


class JointStrategy(Strategy):
    """Each stage trains on the union of all stages' data so far, continuing from the previous weights.

    `training_batches` interleaves, in a random order, one epoch of `stage_data.batches(B)` with one epoch of
    `previous.batches(B)` for every earlier stage in `stage_data.previous` (a `CumulativeStageData`), so an
    epoch is an epoch of the union. The data stays where the runner keeps it (the demo folders on disk): the
    strategy stores nothing, so `memory_bytes()` is 0.
    """

    name: ClassVar[str] = "joint"
    uses_previous_stages: ClassVar[bool] = True

    def training_batches(self, stage_data: StageData, batch_size: int) -> SizedBatches:
        previous = getattr(stage_data, "previous", None)
        if previous is None:
            raise StrategyError("joint needs stage_data.previous (the StageData of the earlier stages, oldest first)")
        sources = [stage.batches(batch_size) for stage in previous] + [stage_data.batches(batch_size)]
        return MixedBatches(sources, generator=self.generator)
