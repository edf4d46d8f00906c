"""A stage's cached features as training data: what `train_bc` and the continual strategies read.

Has what the strategies' `StageData` protocol asks (and `CumulativeStageData` through `previous`), on an
`agents.feature_cache.FeatureCache`: whole trajectories, right-padded into `[B, T]` batches with `mask`,
reshuffled every epoch from a seeded generator.
"""

from __future__ import annotations

from collections.abc import Collection, Iterator, Sequence

import torch
from tensordict import TensorDict, TensorDictBase

from agents.feature_cache import FeatureCache

from .batches import TrajectoryBatches

DROP_KEYS = ("step",)


class FeatureStageData:
    """The trajectories of one cached stage (`with_bev`: keep the BEV maps, for the bev arch).

    `extra`: more caches whose trajectories train alongside the stage's own (the labelled on-policy states of
    `agents.dagger`); `cache` stays the stage's demonstrations (what replay-size accounting reads).
    `traj_ids`: keep only the stage's trajectories with these ids (a held-out split; `extra` is kept whole).
    """

    def __init__(self, cache: FeatureCache, *, with_bev: bool = False, previous: Sequence[FeatureStageData] = (),
                 seed: int = 0, max_len: int | None = None, random_start: float = 0.0, length_buckets: int = 0,
                 extra: Sequence[FeatureCache] = (), traj_ids: Collection[int] | None = None):
        for c in (cache, *extra):
            if with_bev and not c.meta.get("with_bev"):
                raise ValueError(f"feature cache {c.directory} was built without BEV maps")
        self.cache = cache
        self.with_bev = with_bev
        self.previous = list(previous)
        self.max_len = max_len
        self.random_start = random_start  # see TrajectoryBatches: only this stage's own batches are cropped
        self.length_buckets = length_buckets  # see TrajectoryBatches
        self.generator = torch.Generator().manual_seed(seed)
        self._has_extra = bool(extra)
        self._options = dict(with_bev=with_bev, seed=seed, max_len=max_len, random_start=random_start,
                             length_buckets=length_buckets)
        keep = None if traj_ids is None else set(traj_ids)
        own = [i for i, t in enumerate(cache.trajectories) if keep is None or t["traj_id"] in keep]
        self._trajectories = [self._load(cache, i) for i in own]
        self._trajectories += [self._load(c, i) for c in extra for i in range(len(c))]

    def _load(self, cache: FeatureCache, i: int) -> TensorDict:
        td = cache.trajectory(i)
        out = {}
        for key in td.keys():
            if key in DROP_KEYS or (key == "bev_map" and not self.with_bev):
                continue
            value = td.get(key).as_subclass(torch.Tensor).clone()
            out[key] = value.float() if value.dtype == torch.float16 else value
        n = td.shape[0] if self.max_len is None else min(td.shape[0], self.max_len)
        return TensorDict(out, batch_size=[td.shape[0]])[:n]

    def subset(self, traj_ids: Collection[int]) -> FeatureStageData:
        """The same stage's trajectories with these ids only, with the same options (a held-out split)."""
        if self.previous or self._has_extra:
            raise ValueError("subset() takes a stage's own demonstrations only (no previous stages or extra caches)")
        return FeatureStageData(self.cache, traj_ids=traj_ids, **self._options)

    def __len__(self) -> int:
        return len(self._trajectories)

    def frames(self) -> int:
        return sum(int(t.shape[0]) for t in self._trajectories)

    def iter_trajectories(self) -> Iterator[TensorDictBase]:
        return iter(self._trajectories)

    def batches(self, batch_size: int) -> TrajectoryBatches:
        return TrajectoryBatches(self._trajectories, batch_size, generator=self.generator,
                                 random_start=self.random_start, length_buckets=self.length_buckets)
