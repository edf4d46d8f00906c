"""Which episodes an evaluation plays: the stages and categories, checked against the split, the episodes of
the chosen house range in file order, and the per-episode seed."""

from __future__ import annotations

import zlib
from collections.abc import Sequence

from cnav_sapien.episodes import Episode, get_episodes
from cnav_sapien.splits import NUM_STAGES, check_category, check_split, split_categories, stage_categories

from .records import EvaluationError

# unseen houses: where training and DAgger runs score their policies (the benchmark's eval, or a validation range)
UNSEEN_HOUSE_RANGES = ("eval", "val", "val_unseen")
# what a policy may be evaluated on (train: a check of fitting; pretrain houses: backbones only)
EVAL_HOUSE_RANGES = (*UNSEEN_HOUSE_RANGES, "train")



def resolve_stages(split: str, categories: Sequence[str] | None, stages: Sequence[int] | None
                   ) -> tuple[list[int], list[str]]:
    """The stages to read episodes from and the categories to evaluate, checked against the split.

    categories None: every category of `stages` (all four stages when both are None); stages None: the
    stages that introduce the given categories.
    """
    check_split(split)
    if stages is not None:
        stages = sorted({int(s) for s in stages})
        bad = [s for s in stages if not 1 <= s <= NUM_STAGES]
        if bad or not stages:
            raise EvaluationError(f"unknown stage {bad[0] if bad else stages!r} (expected some of: 1, 2, 3, 4)")
    if categories is None:
        stages = stages or list(range(1, NUM_STAGES + 1))
        return stages, [c for s in stages for c in stage_categories(split, s)]
    categories = list(dict.fromkeys(categories))
    if not categories:
        raise EvaluationError("no categories to evaluate")
    in_split = split_categories(split)
    for c in categories:
        check_category(c)
        if c not in in_split:
            raise EvaluationError(f"category {c!r} is not in split {split!r} (expected some of: {', '.join(in_split)})")
    holding = [s for s in range(1, NUM_STAGES + 1) if set(stage_categories(split, s)) & set(categories)]
    if stages is None:
        stages = holding
    else:
        offered = [c for s in stages for c in stage_categories(split, s)]
        missing = [c for c in categories if c not in offered]
        if missing:
            raise EvaluationError(f"category {missing[0]!r} is not introduced by stages {stages} of {split!r} "
                                  f"(those have: {', '.join(offered)})")
    order = [c for s in stages for c in stage_categories(split, s) if c in categories]
    return list(stages), order


def eval_episodes(split: str, preset: str, stages: Sequence[int], categories: Sequence[str], *,
                  library: str | None = None, episodes_limit: int | None = None,
                  house_range: str = "eval") -> list[Episode]:
    """Episodes of `categories` in the eval (unseen) houses of `stages`, in file order; with `episodes_limit`
    the first that many of each category. `house_range="train"`: the demonstration episodes of the train
    houses instead (a check of fitting, never a benchmark number); `"val"`: unseen validation houses with the
    train furniture models (for choosing settings without looking at the eval houses); `"val_unseen"`: unseen
    validation houses with the eval houses' furniture models (`cnav_sapien.splits`)."""
    if episodes_limit is not None and episodes_limit < 1:
        raise EvaluationError(f"episodes_limit {episodes_limit} must be >= 1")
    wanted = set(categories)
    out: list[Episode] = []
    counts: dict[str, int] = {}
    for stage in stages:
        for e in get_episodes(split, stage, house_range, preset, library=library):
            if e.goal_category not in wanted:
                continue
            if episodes_limit is not None and counts.get(e.goal_category, 0) >= episodes_limit:
                continue
            counts[e.goal_category] = counts.get(e.goal_category, 0) + 1
            out.append(e)
    if not out:
        raise EvaluationError(f"no eval episodes for categories {list(categories)} in stages {list(stages)}")
    return out


def episode_seed(seed: int, episode_id: str) -> int:
    """The per-episode seed handed to stochastic policies (`episode_seed` key): independent of batching."""
    return zlib.crc32(f"{seed}:{episode_id}".encode())
