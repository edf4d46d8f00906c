"""Experiment presets: how many houses, episodes and demonstrations each scale uses.

`tiny` is for tests, CI and `make demo` (minutes); `small` is the CPU benchmark (about an hour per run);
`small_x3` is `small` with three times the train houses and demonstrations (same eval episodes);
`paper` mirrors the paper's proportions (HM3D: ~12k demonstrations per category) for a GPU.
How long each preset trains (epochs, batch size, step cap, replay budget) is `agents.hyperparams.SCHEDULES`,
under the same names: the simulator package knows nothing of training.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from .constants import NAV
from .scenes.generator import HouseConfig


@dataclass(frozen=True)
class Preset:
    name: str
    train_houses: int
    eval_houses: int
    demos_per_category: int  # expert trajectories per category per stage (train houses)
    eval_episodes_per_category: int  # evaluation episodes per category (unseen eval houses)
    geodesic_range_m: tuple[float, float]  # start distance to the goal region
    house: HouseConfig = field(default_factory=HouseConfig)
    image_size: int = 128
    pretrain_houses: int = 8
    library: str = "sh3d"  # furniture: Sweet Home 3D models (procedural where missing) or "procedural"
    eval_max_steps: int = NAV.max_episode_steps  # actions per evaluation episode at most
    # DART noise of the demonstrations (probability of a random movement action; labels stay the expert's).
    # small: 0.2, because on 600 demonstrations plain BC stops early off its own path (README, issue-5 bar).
    demo_noise: float = 0.0


TINY_HOUSE = HouseConfig(min_rooms=4, max_rooms=4, width_m=(7.0, 9.0), depth_m=(6.0, 8.0), min_room_m=2.6)

PRESETS: dict[str, Preset] = {
    "tiny": Preset("tiny", train_houses=3, eval_houses=2, demos_per_category=8, eval_episodes_per_category=3,
                   geodesic_range_m=(1.0, 5.0), house=TINY_HOUSE, pretrain_houses=2, eval_max_steps=100),
    "small": Preset("small", train_houses=120, eval_houses=10, demos_per_category=400,
                    eval_episodes_per_category=25, geodesic_range_m=(1.5, 10.0), pretrain_houses=24,
                    demo_noise=0.2),
    # `small` with three times the train houses and demonstrations (issue 7's "more demonstrations" lever);
    # its eval and val episodes are `small`'s (they depend on neither), so SR compares directly
    "small_x3": Preset("small_x3", train_houses=360, eval_houses=10, demos_per_category=1200,
                       eval_episodes_per_category=25, geodesic_range_m=(1.5, 10.0), pretrain_houses=24,
                       demo_noise=0.2),
    "paper": Preset("paper", train_houses=800, eval_houses=20, demos_per_category=2000,
                    eval_episodes_per_category=200, geodesic_range_m=(1.5, 20.0), pretrain_houses=100,
                    house=HouseConfig(min_rooms=5, max_rooms=8, width_m=(10.0, 16.0), depth_m=(8.0, 12.0))),
}


class PresetError(ValueError):
    pass


def get_preset(name: str) -> Preset:
    if name not in PRESETS:
        raise PresetError(f"unknown preset {name!r} (expected one of: {', '.join(PRESETS)})")
    return PRESETS[name]
