"""ObjectNav episodes: (house, start pose, goal category), generated from seeds and stored as JSON.

An episode is a small typed record like habitat-lab's `ObjectGoalNavEpisode`. Episodes of a stage sample,
for each of the stage's categories, houses of the chosen seed range ("train" for demonstrations, "eval" for
evaluation in unseen houses) that contain the category, and a navigable start whose geodesic distance to
the goal region lies in the preset's range. Files: `data/episodes/<preset>/<split>/<range>/stage_<k>.json`.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .assets import data_root
from .fileio import atomic_write_bytes
from .presets import Preset, get_preset
from .scenes.cache import load_house
from .splits import check_house_range, house_seed, stage_categories

EPISODES_VERSION = 1
# the preset fields episodes depend on (training fields such as epochs do not regenerate episodes)
EPISODE_PRESET_FIELDS = ("name", "train_houses", "eval_houses", "pretrain_houses", "demos_per_category",
                         "eval_episodes_per_category", "geodesic_range_m", "house", "library")


class EpisodeError(ValueError):
    pass


@dataclass(frozen=True)
class Episode:
    episode_id: str
    house_seed: int
    start_x: float
    start_y: float
    start_yaw: float
    goal_category: str
    geodesic_distance: float
    split: str
    stage: int
    house_range: str

    def to_json(self) -> dict:
        return asdict(self)


def house_seeds(preset: Preset, house_range: str) -> list[int]:
    n = {"train": preset.train_houses, "eval": preset.eval_houses, "pretrain": preset.pretrain_houses,
         "val": preset.eval_houses, "val_unseen": preset.eval_houses}[
        check_house_range(house_range)]
    return [house_seed(house_range, i) for i in range(n)]


def sample_start(house, category: str, rng: np.random.Generator, dist_range: tuple[float, float],
                 tries: int = 200) -> tuple[float, float, float, float] | None:
    """A navigable start (x, y, yaw, geodesic distance) with distance in range, or None."""
    field = house.geo.distance_field(category)
    lo, hi = dist_range
    cand = np.argwhere(np.isfinite(field) & (field >= lo) & (field <= hi))
    if len(cand) == 0:
        return None
    for _ in range(tries):
        i, j = cand[int(rng.integers(len(cand)))]
        x, y = house.geo.grid.to_world(int(i), int(j))
        yaw = float(rng.integers(12)) * math.pi / 6
        return round(x, 4), round(y, 4), yaw, float(field[i, j])
    return None


def generate_episodes(split: str, stage: int, house_range: str, preset: Preset, per_category: int,
                      seed: int = 0, library: str = "procedural", skip_missing: bool = False) -> list[Episode]:
    """`per_category` episodes for each new category of `stage`, deterministic in all arguments
    (`skip_missing`: leave out categories no house of the range holds, instead of refusing)."""
    seeds = house_seeds(preset, house_range)
    # every house of the range, generated once here: sampling cycles through the houses holding a category,
    # and with more of them than `load_house`'s cache holds (120 train houses of `small`, a cache of 64) each
    # draw regenerated its house (~1.5 s): 400 draws per category made episode generation the longest part
    # of a fresh machine's first collection
    houses = {s: load_house(s, preset.house, library) for s in seeds}
    episodes: list[Episode] = []
    for category in stage_categories(split, stage):
        rng = np.random.default_rng([EPISODES_VERSION, seed, stage, sum(map(ord, category)),
                                     sum(map(ord, house_range))])
        with_cat = [s for s in seeds if category in houses[s].spec.categories()]
        if not with_cat and skip_missing:
            continue
        if not with_cat:
            raise EpisodeError(f"no {house_range} house of preset {preset.name!r} contains a {category!r}; "
                               f"raise the preset's number of houses")
        order = rng.permutation(len(with_cat))
        k = 0
        while sum(e.goal_category == category for e in episodes) < per_category:
            if k > 50 * per_category:
                raise EpisodeError(f"could not sample {per_category} {category!r} episodes in range "
                                   f"{preset.geodesic_range_m}")
            s = with_cat[order[k % len(with_cat)]]
            k += 1
            start = sample_start(houses[s], category, rng, preset.geodesic_range_m)
            if start is None:
                continue
            n = sum(e.goal_category == category for e in episodes)
            episodes.append(Episode(
                episode_id=f"{split}-{house_range}-s{stage}-{category}-{n:05d}", house_seed=s, start_x=start[0],
                start_y=start[1], start_yaw=start[2], goal_category=category, geodesic_distance=round(start[3], 4),
                split=split, stage=stage, house_range=house_range,
            ))
    # group by house so an env reconfigures as rarely as possible
    return sorted(episodes, key=lambda e: (e.house_seed, e.episode_id))


def episodes_path(split: str, stage: int, house_range: str, preset: str, library: str,
                  root: Path | None = None) -> Path:
    return (root or data_root()) / "episodes" / preset / library / split / house_range / f"stage_{stage}.json"


def content_version(preset: Preset | None = None) -> dict:
    """What episodes depend on (code versions and the preset's fields): files written under other versions
    are regenerated, never reused."""
    from dataclasses import asdict

    from .assets import stable_hash
    from .geodesic import GEODESIC_VERSION
    from .scenes.generator import GENERATOR_VERSION

    fields = None if preset is None else {k: v for k, v in asdict(preset).items() if k in EPISODE_PRESET_FIELDS}
    return {"episodes": EPISODES_VERSION, "generator": GENERATOR_VERSION, "geodesic": GEODESIC_VERSION,
            "preset": None if fields is None else stable_hash(fields)}


def save_episodes(path: Path, episodes: list[Episode], preset: Preset | None = None) -> None:
    atomic_write_bytes(path, json.dumps({"version": EPISODES_VERSION, "content_version": content_version(preset),
                                         "episodes": [e.to_json() for e in episodes]}, indent=1).encode())


def load_episode_file(path: str | Path) -> list[Episode]:
    path = Path(path)
    try:
        data = json.loads(path.read_text())
        if data.get("version") != EPISODES_VERSION:
            raise EpisodeError(f"{path}: episode file version {data.get('version')!r} (expected {EPISODES_VERSION})")
        return [Episode(**e) for e in data["episodes"]]
    except FileNotFoundError:
        raise EpisodeError(f"no episode file at {path}") from None
    except (json.JSONDecodeError, KeyError, TypeError, AttributeError) as e:
        raise EpisodeError(f"{path} is not a valid episode file ({type(e).__name__}: {e})") from None


def get_episodes(split: str, stage: int, house_range: str, preset: str, library: str | None = None,
                 root: Path | None = None) -> list[Episode]:
    """Episodes of one stage, generated on first use and then read from their JSON file."""
    p = get_preset(preset)
    library = library or p.library
    path = episodes_path(split, stage, house_range, preset, library, root)
    if path.exists():
        try:
            stored = json.loads(path.read_text()).get("content_version")
        except (json.JSONDecodeError, AttributeError):
            stored = None
        if stored == content_version(p):
            return load_episode_file(path)
        print(f"note: {path} was generated by another version of the house generator or preset; regenerating it",
              file=sys.stderr)
    per_cat = p.demos_per_category if house_range == "train" else p.eval_episodes_per_category
    episodes = generate_episodes(split, stage, house_range, p, per_cat, library=library)
    save_episodes(path, episodes, p)
    return episodes
