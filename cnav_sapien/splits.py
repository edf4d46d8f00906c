"""Continual ObjectNav category splits (paper appendix A) and the disjoint seed ranges of houses.

Why here: stages, categories and which houses are train / eval / pretraining are the benchmark's
definition; every component (episodes, demos, runner, evaluation) asks this module.
"""

from __future__ import annotations

from .constants import CATEGORIES

SPLITS: dict[str, tuple[tuple[str, ...], ...]] = {
    "hm3d": (("bed", "chair", "plant"), ("toilet",), ("tv_monitor",), ("sofa",)),
    "mp3d": (
        ("bed", "cabinet", "chair", "chest_of_drawers", "cushion", "picture", "plant", "sink", "sofa", "stool",
         "table", "toilet"),
        ("shower", "towel", "tv_monitor"),
        ("bathtub", "counter", "fireplace"),
        ("clothes", "gym_equipment", "seating"),
    ),
}
NUM_STAGES = 4

# House seed ranges: [start, stop). Disjoint, so evaluation is in unseen houses and the backbones are
# pretrained on houses that neither training nor evaluation ever use. "val" houses are unseen too but
# furnished with the *train* furniture models: choosing settings there never looks at the eval houses, and
# comparing val with eval separates "new house" from "new furniture model" failures. "val_unseen" houses
# are unseen and furnished with the *eval* houses' furniture models (UNSEEN_MODEL_RANGES): the eval houses'
# distribution without their houses or episodes, for choosing settings that depend on recognising unseen
# models (a stop gate tuned on "val" trusts the goal detector more than it deserves on eval houses). The
# price: a choice made there has seen the eval models (never their houses); training never sees them.
HOUSE_SEED_RANGES: dict[str, tuple[int, int]] = {
    "train": (0, 100_000),
    "eval": (1_000_000, 1_100_000),
    "pretrain": (2_000_000, 2_100_000),
    "val": (3_000_000, 3_100_000),
    "val_unseen": (4_000_000, 4_100_000),
}
UNSEEN_MODEL_RANGES = ("eval", "val_unseen")  # furnished with the furniture models training never sees


class SplitError(ValueError):
    """A bad split name, stage or category; the message says what is allowed."""


def check_split(split: str) -> str:
    if split not in SPLITS:
        raise SplitError(f"unknown split {split!r} (expected one of: {', '.join(SPLITS)})")
    return split


def check_stage(stage: int) -> int:
    if not isinstance(stage, int) or not 1 <= stage <= NUM_STAGES:
        raise SplitError(f"unknown stage {stage!r} (expected one of: 1, 2, 3, 4)")
    return stage


def check_category(category: str) -> str:
    if category not in CATEGORIES:
        raise SplitError(f"unknown category {category!r} (expected one of: {', '.join(CATEGORIES)})")
    return category


def check_house_range(name: str) -> str:
    if name not in HOUSE_SEED_RANGES:
        raise SplitError(f"unknown house seed range {name!r} (expected one of: {', '.join(HOUSE_SEED_RANGES)})")
    return name


def stage_categories(split: str, stage: int) -> tuple[str, ...]:
    """The new categories introduced at `stage` (1-based)."""
    return SPLITS[check_split(split)][check_stage(stage) - 1]


def seen_categories(split: str, stage: int, order: tuple[int, ...] = (1, 2, 3, 4)) -> tuple[str, ...]:
    """All categories seen up to and including `stage` when stages are learned in `order`."""
    check_stage_order(order)
    upto = order[: order.index(check_stage(stage)) + 1]
    return tuple(c for s in upto for c in stage_categories(split, s))


def split_categories(split: str) -> tuple[str, ...]:
    return tuple(c for stage in SPLITS[check_split(split)] for c in stage)


def check_stage_order(order: tuple[int, ...] | list[int]) -> tuple[int, ...]:
    order = tuple(order)
    if sorted(order) != list(range(1, NUM_STAGES + 1)):
        raise SplitError(f"stage order {list(order)} is not a permutation of [1, 2, 3, 4]")
    return order


def house_seed(range_name: str, index: int) -> int:
    """The seed of the `index`-th house of a range; refuses indices past the range's end."""
    start, stop = HOUSE_SEED_RANGES[check_house_range(range_name)]
    if not 0 <= index < stop - start:
        raise SplitError(f"house index {index} outside the {range_name!r} range (0 .. {stop - start - 1})")
    return start + index


def house_range_of(seed: int) -> str:
    for name, (start, stop) in HOUSE_SEED_RANGES.items():
        if start <= seed < stop:
            return name
    raise SplitError(f"house seed {seed} is in no known range ({HOUSE_SEED_RANGES})")


for _split in SPLITS.values():
    _flat = [c for stage in _split for c in stage]
    assert len(_flat) == len(set(_flat)) and set(_flat) <= set(CATEGORIES)
